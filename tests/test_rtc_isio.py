"""po4ao.rtc.isio: the ImageStreamIO v2.00 layout, the semaphore protocol, two processes, faults.

The interoperability tests against the real C library run when ``PO4AO_ISIO_LIB`` names a
built ``libImageStreamIO.so`` (or one is on the loader path); they skip otherwise.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import json
import os
import time
from pathlib import Path

import numpy as np
import pytest
from _stream_helpers import child, reaped, receive, signed, wait_file

from po4ao.rtc import isio
from po4ao.rtc.isio import IsioStream
from po4ao.rtc.stream import FrameReader, StreamError, StreamMismatch, StreamNotFound, StreamTimeout


@pytest.fixture
def shm(tmp_path, monkeypatch):
    d = tmp_path / "shm"
    d.mkdir()
    monkeypatch.setenv("MILK_SHM_DIR", str(d))
    return d


def _child(code: str, *args, shm, stdin=False):
    """The other process, on the same stream directory."""
    return child(code, *args, env={"MILK_SHM_DIR": shm}, stdin=stdin)


# ------------------------------------------------------------------------------------------ layout
# IMAGE_METADATA of ImageStreamIO v2.00 (ImageStruct.h, x86_64, without DAO_COMPAT), by hand from the C
# declaration order and alignment rules (and checked against offsetof() of the compiled header).
V200_OFFSETS = {
    "version": 0,
    "name": 32,
    "naxis": 112,
    "size": 116,
    "nelement": 128,
    "datatype": 136,
    "imagetype": 144,
    "creationtime": 152,
    "lastaccesstime": 168,
    "atime": 184,
    "writetime": 200,
    "creatorPID": 216,
    "ownerPID": 220,
    "shared": 224,
    "inode": 232,
    "location": 240,
    "status": 241,
    "flag": 248,
    "logflag": 256,
    "sem": 258,
    "NBproctrace": 260,
    "cnt0": 264,
    "cnt1": 272,
    "cnt2": 280,
    "write": 288,
    "NBkw": 290,
    "CBsize": 292,
    "CBindex": 296,
    "CBcycle": 304,
    "imdatamemsize": 312,
    "cudaMemHandle": 320,
}


def test_metadata_field_offsets_match_v200():
    assert {k: o for k, (o, _) in isio.MD_FIELDS.items()} == V200_OFFSETS
    assert isio.MD_SIZE == 384 and isio.KW_SIZE == 128
    assert {k: o for k, (o, _) in isio.KW_FIELDS.items()} == {
        "name": 0,
        "type": 16,
        "value": 24,
        "cnt": 40,
        "comment": 48,
    }


def test_file_layout_blocks():
    # 6x7 float32 (168 bytes), 10 semaphores, 3 keywords, 10 proctrace entries
    lay = isio.layout(168, 10, 3)
    assert lay["data"] == 384
    assert lay["keywords"] == 384 + 168
    assert lay["semaphores"] == 552 + 3 * 128
    assert lay["semlog"] == 936 + 320
    assert lay["semReadPID"] == 1256 + 32
    assert lay["semWritePID"] == 1288 + 40
    assert lay["semctrl"] == 1328 + 40 and lay["semstatus"] == 1368 + 40
    assert lay["proctrace"] == 1408 + 40
    assert lay["total"] == 1448 + 640
    assert isio.layout(5)["keywords"] == 384 + 8  # blocks rounded up to 8 bytes


def test_create_writes_the_header_at_the_v200_offsets(shm):
    s = IsioStream.create("hdr", (6, 7), np.float32, n_keywords=3)
    raw = Path(shm / "hdr.im.shm").read_bytes()
    assert len(raw) == isio.layout(168, 10, 3)["total"]
    u = lambda off, fmt: np.frombuffer(raw, fmt, 1, off)[0]  # noqa: E731
    assert raw[:5] == b"2.00\0" and raw[32:36] == b"hdr\0"
    assert u(112, "u1") == 2 and list(np.frombuffer(raw, "u4", 3, 116)) == [7, 6, 0]
    assert u(128, "u8") == 42 and u(136, "u1") == 9 and u(224, "u1") == 1 and u(240, "i1") == -1
    assert u(216, "i4") == os.getpid() and u(232, "u8") == os.stat(shm / "hdr.im.shm").st_ino
    assert u(258, "u2") == 10 and u(260, "u2") == 10 and u(290, "u2") == 3 and u(312, "u8") == 168
    lay = isio.layout(168, 10, 3)
    assert list(np.frombuffer(raw, "i4", 10, lay["semReadPID"])) == [-1] * 10
    assert all(raw[lay["keywords"] + 128 * i + 16] == ord("N") for i in range(3))
    s.write(np.full((6, 7), 2.5, np.float32))
    raw = Path(shm / "hdr.im.shm").read_bytes()
    assert u(264, "u8") == 1 and u(288, "u1") == 0
    assert np.all(np.frombuffer(raw, "f4", 42, 384) == 2.5)
    wt = np.frombuffer(raw, "i8", 2, 200)
    assert abs(wt[0] + wt[1] * 1e-9 - time.clock_gettime(time.CLOCK_TAI)) < 5
    assert list(np.frombuffer(raw, "i4", 10, lay["semWritePID"])) == [os.getpid()] * 10
    h = s.header()
    assert (h["name"], h["size"], h["datatype"], h["cnt0"], h["write"], h["creatorPID"]) == (
        "hdr",
        [7, 6, 0],
        9,
        1,
        0,
        os.getpid(),
    )
    s.destroy()
    assert not (shm / "hdr.im.shm").exists()


def test_keywords_roundtrip(shm):
    s = IsioStream.create("kw", (4,), np.float64, n_keywords=3)
    s.set_keyword("NVALID", 12, "valid actuators")
    s.set_keyword("GAIN", 0.25)
    s.set_keyword("FORMAT", "vector")
    s.set_keyword("NVALID", 13)
    r = IsioStream.open("kw")
    assert r.keywords() == {"NVALID": (13, ""), "GAIN": (0.25, ""), "FORMAT": ("vector", "")}
    with pytest.raises(StreamError, match="no free keyword slot"):
        s.set_keyword("EXTRA", 1)
    r.close()
    s.destroy()


def test_default_directory_rule(tmp_path, monkeypatch):
    monkeypatch.setenv("MILK_SHM_DIR", str(tmp_path))
    assert isio.shm_dir() == str(tmp_path)
    monkeypatch.setenv("MILK_SHM_DIR", str(tmp_path / "missing"))
    assert isio.shm_dir() in ("/milk/shm", "/tmp")
    assert isio.stream_path("a", tmp_path) == str(tmp_path / "a.im.shm")


# ------------------------------------------------------------------------------------------ errors
def test_missing_stream_names_stream_and_directory(shm):
    with pytest.raises(StreamNotFound, match=r"'nope'.*" + str(shm)):
        IsioStream.open("nope")


def test_wrong_shape_or_dtype_says_expected_and_found(shm):
    s = IsioStream.create("dm", (5,), np.float32)
    with pytest.raises(StreamMismatch, match=r"shape \(5,\) found, \(6,\) expected"):
        IsioStream.open("dm", shape=(6,))
    with pytest.raises(StreamMismatch, match="datatype float32 found, float64 expected"):
        IsioStream.open("dm", dtype=np.float64)
    IsioStream.open("dm", shape=(5,), dtype=np.float32).close()
    s.destroy()


def test_truncated_or_foreign_file_is_rejected(shm):
    (shm / "bad.im.shm").write_bytes(b"\0" * 100)
    with pytest.raises(StreamError, match="too small"):
        IsioStream.open("bad")
    s = IsioStream.create("short", (8,), np.float32)
    with open(shm / "short.im.shm", "r+b") as f:
        f.truncate(os.path.getsize(shm / "short.im.shm") - 8)
    with pytest.raises(StreamError, match="layout"):
        IsioStream.open("short")
    s.close()


# ------------------------------------------------------------------------------------------ semaphores
def test_wait_times_out_and_reader_names_the_silent_stream(shm):
    s = IsioStream.create("quiet", (3,), np.float32)
    r = IsioStream.open("quiet")
    sem = r.claim_semaphore()
    t0 = time.perf_counter()
    assert sem.wait(0.05) is False
    assert 0.04 < time.perf_counter() - t0 < 1.0
    fr = FrameReader(r)
    with pytest.raises(StreamTimeout, match=r"'quiet'.*went silent.*no new frame for 0\.1"):
        fr.next(0.1)
    s.write(np.ones(3))
    f = fr.next(0.5)
    assert f.cnt0 == 1 and np.all(f.data == 1)
    r.close()
    s.destroy()


def test_claims_distinct_semaphores_and_reuses_dead_slots(shm):
    s = IsioStream.create("claims", (2,), np.float32, n_sem=3)
    r1, r2 = IsioStream.open("claims"), IsioStream.open("claims")
    a, b = r1.claim_semaphore(), r2.claim_semaphore()
    assert a.label != b.label
    s._read_pid[2] = 2**22 + 12345  # a PID that does not exist: free again
    c = r1.claim_semaphore()
    assert c.label.endswith("[2]")
    with pytest.raises(StreamError, match="all 3 semaphores are claimed"):
        r2.claim_semaphore()
    s.write(np.zeros(2))
    assert a.value() == b.value() == c.value() == 1
    for x in (r1, r2):
        x.close()
    assert list(s._read_pid) == [0, 0, 0]
    s.destroy()


def test_reader_that_fell_behind_drains_posts_and_counts_dropped_frames(shm):
    s = IsioStream.create("burst", (4,), np.float32)
    fr = FrameReader(IsioStream.open("burst"))
    s.write(np.full(4, 1.0))
    assert fr.next(0.5).cnt0 == 1
    for k in range(2, 30):  # the writer runs ahead; posts saturate at SEMAPHORE_MAXVAL
        s.write(np.full(4, float(k)))
    f = fr.next(0.5)
    assert (f.cnt0, f.dropped, float(f.data[0])) == (29, 27, 29.0)
    assert fr.stats.dropped == 27 and fr.stats.frames == 2
    with pytest.raises(StreamTimeout):  # no stale frame left behind in a burst
        fr.next(0.05)
    fr.stream.close()
    s.destroy()


def test_stream_recreated_while_open(shm):
    s = IsioStream.create("re", (4,), np.float32)
    fr = FrameReader(IsioStream.open("re"), poll_s=0.02)
    s.write(np.full(4, 1.0))
    assert fr.next(0.5).cnt0 == 1
    s.close()
    s2 = IsioStream.create("re", (4,), np.float32)  # the RTC restarts: new file, counter from 0
    assert fr.stream.is_stale()
    s2.write(np.full(4, 7.0))
    f = fr.next(1.0)
    assert (f.cnt0, float(f.data[0]), fr.stats.relinked) == (1, 7.0, 1)
    s2.write(np.full(4, 8.0))
    assert float(fr.next(0.5).data[0]) == 8.0
    s2.close()
    s3 = IsioStream.create("re", (5,), np.float32)  # re-created with another shape: a clear error
    with pytest.raises(StreamMismatch, match=r"shape \(5,\) found, \(4,\) expected"):
        fr.next(0.5)
    s3.destroy()


# ------------------------------------------------------------------------------------------ two processes
PINGPONG_WRITER = """
import sys, numpy as np
from po4ao.rtc.isio import IsioStream
from po4ao.rtc.stream import FrameReader
n, size = int(sys.argv[1]), int(sys.argv[2])
data = IsioStream.create("frames", (size,), np.float64)
ack = FrameReader(IsioStream.open("ack"), fresh=False)
frame = np.empty(size)
for k in range(1, n + 1):
    frame[:] = k                      # every element carries the frame number: a torn copy mixes two
    frame[0] = -k
    data.write(frame)
    a = ack.next(5.0)
    assert int(a.data[0]) == k, (int(a.data[0]), k)
print("done", ack.stats.dropped)
"""


def test_two_processes_10000_frames_lockstep_nothing_lost_or_torn(shm):
    n, size = 10_000, 512
    ack = IsioStream.create("ack", (1,), np.float64)
    with reaped(_child(PINGPONG_WRITER, n, size, shm=shm)) as p:
        wait_file(shm / "frames.im.shm", p)
        fr = FrameReader(IsioStream.open("frames", shape=(size,), dtype=np.float64), fresh=False)
        got, torn = receive(fr, n, 10.0, signed, answer=lambda f: ack.write(np.array([f.cnt0], np.float64)))
        out, err = p.communicate(timeout=30)
    assert p.returncode == 0, err
    assert (got, torn, fr.stats.dropped, fr.stats.out_of_order, fr.last_cnt0) == (n, 0, 0, 0, n)
    assert out.split() == ["done", "0"]
    fr.stream.close()
    ack.destroy()


FREE_WRITER = """
import sys, numpy as np
from po4ao.rtc.isio import IsioStream
n, size = int(sys.argv[1]), int(sys.argv[2])
s = IsioStream.open("free")
frame = np.empty(size)
for k in range(1, n + 1):
    frame[:] = k
    s.write(frame)
"""


def test_two_processes_10000_frames_free_running_every_frame_accounted_for(shm):
    n, size = 10_000, 4096  # large frames: copies long enough for a writer to overlap them
    s = IsioStream.create("free", (size,), np.float64)
    fr = FrameReader(s)
    with reaped(_child(FREE_WRITER, n, size, shm=shm)) as p:
        _, torn = receive(fr, n, 20.0)  # cnt0 increasing
        assert p.wait(30) == 0, p.stderr.read()
    st = fr.stats
    assert torn == 0 and st.out_of_order == 0
    assert st.frames + st.dropped == n  # every frame either handed out or counted as dropped
    s.destroy()


# ------------------------------------------------------------------------------------------ the C library
def _c_library():
    path = os.environ.get("PO4AO_ISIO_LIB") or ctypes.util.find_library("ImageStreamIO")
    return path if path and (os.path.exists(path) or not os.path.isabs(path)) else None


needs_c = pytest.mark.skipif(_c_library() is None, reason="libImageStreamIO not found (set PO4AO_ISIO_LIB)")

C_SIDE = """
import ctypes, json, sys
lib = ctypes.CDLL(sys.argv[1])
mode, name, n = sys.argv[2], sys.argv[3], int(sys.argv[4])
img = ctypes.create_string_buffer(4096)         # IMAGE (248 bytes on x86_64)
md = lambda: ctypes.c_void_p.from_buffer(img, 120).value
arr = lambda: ctypes.c_void_p.from_buffer(img, 128).value
cnt0 = lambda: ctypes.c_uint64.from_address(md() + 264).value
class TS(ctypes.Structure):
    _fields_ = [("s", ctypes.c_long), ("ns", ctypes.c_long)]
if mode == "writer":                             # C creates, writes 6x7 float32 frames, value = k
    size = (ctypes.c_uint32 * 3)(7, 6, 0)
    assert lib.ImageStreamIO_createIm(img, name.encode(), 2, size, 9, 1, 2, 0) == 0
    print("ready", flush=True)
    sys.stdin.readline()
    import time
    for k in range(1, n + 1):
        ctypes.c_uint8.from_address(md() + 288).value = 1
        buf = (ctypes.c_float * 42).from_address(arr())
        for i in range(42):
            buf[i] = k
        lib.ImageStreamIO_UpdateIm(img)
        time.sleep(0.002)
    sys.stdin.readline()
    lib.ImageStreamIO_destroyIm(img)
else:                                            # C opens our stream and reads n frames on a semaphore,
    assert lib.ImageStreamIO_openIm(img, name.encode()) == 0   # each answered on stdout (lockstep)
    lib.ImageStreamIO_getsemwaitindex.restype = ctypes.c_int
    idx = lib.ImageStreamIO_getsemwaitindex(img, 3)
    lib.ImageStreamIO_semflush(img, ctypes.c_long(idx))
    print("ready", idx, flush=True)
    import time
    for _ in range(n):
        t = time.clock_gettime(time.CLOCK_REALTIME) + 5
        ts = TS(int(t), int((t % 1) * 1e9))
        if lib.ImageStreamIO_semtimedwait(img, idx, ctypes.byref(ts)) != 0:
            break
        vals = (ctypes.c_float * 5).from_address(arr())
        print(json.dumps([cnt0()] + list(vals)), flush=True)
    print("done", flush=True)
    lib.ImageStreamIO_closeIm(img)
"""


@needs_c
def test_c_writer_our_reader(shm):
    n = 100
    with reaped(_child(C_SIDE, _c_library(), "writer", "cstream", n, shm=shm, stdin=True)) as p:
        assert p.stdout.readline().strip() == "ready", p.stderr.read()
        s = IsioStream.open("cstream", shape=(6, 7), dtype=np.float32)
        h = s.header()
        assert (h["name"], h["size"], h["naxis"], h["NBkw"], h["sem"], h["creatorPID"]) == (
            "cstream",
            [7, 6, 0],
            2,
            2,
            10,
            p.pid,
        )
        fr = FrameReader(s)
        p.stdin.write("go\n")
        p.stdin.flush()
        _, bad = receive(fr, n, 5.0)  # cnt0 increasing
        assert bad == 0  # every value of a frame is its cnt0
        assert fr.stats.frames + fr.stats.dropped == n and fr.stats.frames > n // 2
        assert abs(s.writetime - time.clock_gettime(time.CLOCK_TAI)) < 5
        s.close()
        p.stdin.write("end\n")
        p.stdin.flush()
        assert p.wait(10) == 0, p.stderr.read()
    assert not (shm / "cstream.im.shm").exists()


@needs_c
def test_our_writer_c_reader(shm):
    n = 50
    s = IsioStream.create("pystream", (5,), np.float32, n_keywords=1)
    with reaped(_child(C_SIDE, _c_library(), "reader", "pystream", n, shm=shm)) as p:
        line = p.stdout.readline().split()
        assert line[0] == "ready", p.stderr.read()
        assert s._read_pid[int(line[1])] == p.pid  # the C reader claimed a slot in our file
        got = []
        for k in range(1, n + 1):  # lockstep: the next frame once the C reader has answered this one
            s.write(np.full(5, k, np.float32))
            got.append(json.loads(p.stdout.readline()))
        assert p.stdout.readline().strip() == "done"
        assert p.wait(10) == 0, p.stderr.read()
    assert len(got) == n
    assert [g[0] for g in got] == list(range(1, n + 1))
    assert all(g[1:] == [g[0]] * 5 for g in got)
    s.destroy()


def test_a_dropped_reader_frees_its_semaphore_slot(shm):
    s = IsioStream.create("gc", (2,), np.float32, n_sem=2)
    for _ in range(5):  # more readers than slots, each dropped without close(): the slots come back
        r = IsioStream.open("gc")
        r.claim_semaphore()
        del r
    assert list(s._read_pid) == [0, -1]  # slot 0 claimed and freed five times, slot 1 never needed
    s.destroy()
