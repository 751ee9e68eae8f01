"""po4ao.rtc.dao: the daoBase layout, named semaphores, two processes, faults, the bench key.

The tests against daoBase's own C library run when ``PO4AO_DAO_LIB`` names a built ``libdao.so``
(``scripts/dao_interop.sh`` builds one and runs the full bit-exact exchange); they skip otherwise.
"""

from __future__ import annotations

import ctypes
import itertools
import json
import os
import shutil
import struct
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from _stream_helpers import child, reaped, receive, signed, wait_file

from po4ao.config import ConfigError
from po4ao.geometry import circular_actuator_mask
from po4ao.rtc import dao
from po4ao.rtc.bench import load_bench, write_bench
from po4ao.rtc.dao import DaoStream
from po4ao.rtc.plant import RTCPlant
from po4ao.rtc.stream import (
    FrameReader,
    Stream,
    StreamError,
    StreamMismatch,
    StreamNotFound,
    StreamTimeout,
    create_stream,
    open_stream,
)

_ids = itertools.count()


@pytest.fixture
def shm():
    """A short stream directory (the metadata holds the path: 79 bytes at most) and a unique name
    prefix (DAO semaphores are global); both cleaned up."""
    d = Path(tempfile.mkdtemp(prefix="daot", dir="/tmp"))
    prefix = f"t{os.getpid()}x{next(_ids)}"
    yield d, prefix
    shutil.rmtree(d, ignore_errors=True)
    for f in Path("/dev/shm").glob(f"sem.{prefix}*"):
        f.unlink(missing_ok=True)


# ------------------------------------------------------------------------------------------ layout
# IMAGE_METADATA of daoBase (include/dao.h, x86_64 Linux, DATA_PACKED off), by hand from the C declaration
# order and natural alignment: name char[80]; naxis u8 -> 80; size u32[3] aligned 4 -> 84; nelement u64 ->
# 96; atype u8 -> 104; creation_time, last_access double -> 112, 120; atime union{timespec, 2 x int64} ->
# 128; shared, status, logflag u8 -> 144, 145, 146; sem u16 -> 148; "uint64_t : 0" aligns to 8: cnt0,
# cnt1, cnt2 u64 -> 152, 160, 168; write u8 -> 176; NBkw u16 -> 178; lastPos, lastNb, packetNb,
# packetTotal u32 -> 180 .. 192; lastNbArray u64[512] -> 200 (4096 bytes) -> 4296; the FIFO generation
# adds fifo_size, fifo_last_written u32 -> 4296, 4300: sizeof 4304 (4296 before it).  Checked against
# offsetof() of both generations' compiled headers by scripts/dao_interop.sh.
DAO_OFFSETS = {
    "name": 0,
    "naxis": 80,
    "size": 84,
    "nelement": 96,
    "atype": 104,
    "creation_time": 112,
    "last_access": 120,
    "atime": 128,
    "shared": 144,
    "status": 145,
    "logflag": 146,
    "sem": 148,
    "cnt0": 152,
    "cnt1": 160,
    "cnt2": 168,
    "write": 176,
    "NBkw": 178,
    "lastPos": 180,
    "lastNb": 184,
    "packetNb": 188,
    "packetTotal": 192,
    "lastNbArray": 200,
}


def test_metadata_field_offsets_match_the_c_struct():
    assert {k: o for k, (o, _) in dao.MD_FIELDS.items()} == DAO_OFFSETS
    assert {k: o for k, (o, _) in dao.FIFO_FIELDS.items()} == {"fifo_size": 4296, "fifo_last_written": 4300}
    assert dao.MD_SIZE == 4304 and dao.MD_SIZE_CLASSIC == 4296
    # IMAGE_KEYWORD: name char[16]; type char -> 16; value union{int64, double, char[16]} aligned 8 -> 24;
    # comment char[80] -> 40: sizeof 120
    assert {k: o for k, (o, _) in dao.KW_FIELDS.items()} == {"name": 0, "type": 16, "value": 24, "comment": 40}
    assert dao.KW_SIZE == 120
    assert {k: v.str for k, v in dao.DATATYPES.items()} == {
        1: "|u1",
        2: "|i1",
        3: "<u2",
        4: "<i2",
        5: "<u4",
        6: "<i4",
        7: "<u8",
        8: "<i8",
        9: "<f4",
        10: "<f8",
        11: "<c8",
        12: "<c16",
    }


def test_file_layout_blocks():
    # 6x7 float32 (168 bytes), FIFO of 3, 2 keywords
    lay = dao.layout(168, 3, 2)
    assert (lay["data"], lay["keywords"], lay["total"]) == (3 * 4304, 3 * 4304 + 3 * 168, 3 * 4304 + 504 + 240)
    lay = dao.layout(168, 1, 2, "classic")
    assert (lay["data"], lay["keywords"], lay["total"]) == (4296, 4296 + 168, 4296 + 168 + 240)
    assert dao.stream_path("x") == "/tmp/x.im.shm" and dao.stream_path("x", "/d") == "/d/x.im.shm"
    assert dao.stream_path("/a/b.im.shm") == "/a/b.im.shm"
    assert dao.semaphore_names("/tmp/res.im.shm", 2) == (["/res_sem00", "/res_sem01"], "/res_semlog")


def test_create_writes_the_header_at_the_c_offsets(shm):
    d, pre = shm
    s = DaoStream.create(f"{pre}h", (6, 7), np.float32, d, n_keywords=2)
    path = d / f"{pre}h.im.shm"
    raw = path.read_bytes()
    u = lambda off, fmt: np.frombuffer(raw, fmt, 1, off)[0]  # noqa: E731
    assert len(raw) == dao.layout(168, 1, 2)["total"] == 4304 + 168 + 240
    assert raw[: len(str(path)) + 1] == str(path).encode() + b"\0"  # the name is the file's path
    assert u(80, "u1") == 2 and list(np.frombuffer(raw, "u4", 3, 84)) == [6, 7, 0]
    assert u(96, "u8") == 42 and u(104, "u1") == 9 and u(144, "u1") == 1 and u(148, "u2") == 10
    assert abs(u(112, "f8") - time.time()) < 5 and u(152, "u8") == 0 and u(176, "u1") == 0 and u(178, "u2") == 2
    assert (u(4296, "u4"), u(4300, "u4")) == (1, 0)
    assert all(raw[4304 + 168 + 120 * i + 16] == ord("N") for i in range(2))
    names = sorted(p.name for p in Path("/dev/shm").glob(f"sem.{pre}h_*"))
    assert names == [f"sem.{pre}h_sem{i:02d}" for i in range(10)] + [f"sem.{pre}h_semlog"]
    frame = np.arange(42, dtype=np.float32).reshape(6, 7)
    assert s.write(frame) == 1
    raw = path.read_bytes()
    assert u(152, "u8") == 1 and u(176, "u1") == 0
    assert np.array_equal(np.frombuffer(raw, "f4", 42, 4304), frame.ravel())  # row-major, shape == size
    assert abs(u(136, "i8") * 1e-9 - time.time()) < 5  # atime.tsfixed.secondlong: ns, CLOCK_REALTIME
    h = s.header()
    assert (h["naxis"], h["size"], h["atype"], h["cnt0"], h["sem"], h["fifo_size"]) == (2, [6, 7, 0], 9, 1, 10, 1)
    assert isinstance(s, Stream)
    s.destroy()
    assert not path.exists() and not list(Path("/dev/shm").glob(f"sem.{pre}h_*"))


def test_one_dimensional_streams_are_n_by_1_and_accept_a_vector(shm):
    d, pre = shm
    s = DaoStream.create(f"{pre}v", (5,), np.float64, d)
    assert s.shape == (5, 1) and s.header()["size"] == [5, 1, 0]
    r = DaoStream.open(f"{pre}v", d, shape=(5,), dtype=np.float64)  # (n,) expected: (n, 1) accepted
    s.write(np.arange(5.0))
    assert np.array_equal(r.read()[0].ravel(), np.arange(5.0))
    r.close()
    s.destroy()


def test_fifo_and_classic_generations_roundtrip(shm):
    d, pre = shm
    f = DaoStream.create(f"{pre}f", (3, 2), np.int16, d, fifo_size=4)
    c = DaoStream.create(f"{pre}c", (3, 2), np.int16, d, generation="classic")
    assert os.path.getsize(f.path) == 4 * 4304 + 4 * 12 and os.path.getsize(c.path) == 4296 + 12
    rf, rc = DaoStream.open(f"{pre}f", d), DaoStream.open(f"{pre}c", d)
    assert (rf.generation, rf.fifo_size, rc.generation, rc.fifo_size) == ("fifo", 4, "classic", 1)
    for k in range(1, 7):
        f.write(np.full((3, 2), k))
        c.write(np.full((3, 2), k))
        (a, ca), (b, cb) = rf.read(), rc.read()
        assert ca == cb == k and np.all(a == k) and np.all(b == k)
    last = rf.header()["fifo_last_written"]
    assert last == 5 % 4  # slots 0, 1, 2, 3, 0, 1
    raw = Path(f.path).read_bytes()
    cnts = [np.frombuffer(raw, "u8", 1, 4304 * i + 152)[0] for i in range(4)]
    assert cnts == [5, 6, 3, 4]  # every slot carries its own counter
    for s in (rf, rc):
        s.close()
    f.destroy()
    c.destroy()


def test_fifo_reader_is_not_fooled_by_the_c_writers_order(shm):
    # daoBase moves fifo_last_written before the slot's cnt0: the newest slot briefly shows an old counter
    d, pre = shm
    s = DaoStream.create(f"{pre}o", (4,), np.float32, d, fifo_size=3)
    for k in range(1, 4):
        s.write(np.full(4, k))
    mm = s._mm
    struct.pack_into("<I", mm, 4300, 0)  # as daoBase: slot 0 now "newest", its cnt0 still 1 (frame 4 in flight)
    s._slots[0][:] = 4
    assert s.cnt0 == 3 and np.all(s.read()[0] == 3)  # the previous complete frame, counter monotonic
    struct.pack_into("<Q", mm, 152, 4)
    assert s.cnt0 == 4 and np.all(s.read()[0] == 4)
    s.destroy()


def test_fifo_counter_never_goes_back_while_a_write_is_being_published(shm):
    # This client's writer stores a slot's cnt0 before it moves fifo_last_written.  A reader
    # that read the pointer just before the writer lapped the FIFO finds the new count in the
    # pointer's slot; the next read, with the pointer not moved yet, must not report the older
    # frame (a FrameReader then saw one cnt0 twice: CI, 2026-12-18, free-running writer, depth 4).
    d, pre = shm
    s = DaoStream.create(f"{pre}p", (4,), np.float32, d, fifo_size=3)
    for k in range(1, 4):
        s.write(np.full(4, k))  # slots 0, 1, 2; the pointer on slot 2
    mm = s._mm
    assert s.header()["fifo_last_written"] == 2
    s._slots[0][:] = 4  # frame 4 written into slot 0 and its counter stored; the pointer still on 2
    struct.pack_into("<Q", mm, 152, 4)
    assert s.cnt0 == 4 and np.all(s.read()[0] == 4)
    struct.pack_into("<I", mm, 4300, 0)  # published
    assert s.cnt0 == 4 and np.all(s.read()[0] == 4)
    s.destroy()


# ------------------------------------------------------------------------------------------ errors
def test_missing_stream_names_stream_and_directory(shm):
    d, pre = shm
    with pytest.raises(StreamNotFound, match=rf"'{pre}nope'.*{d}/{pre}nope\.im\.shm in directory {d}"):
        DaoStream.open(f"{pre}nope", d)
    with pytest.raises(StreamNotFound, match="directory does not exist"):
        DaoStream.open(f"{pre}nope", d / "missing")
    with pytest.raises(StreamNotFound, match=f"'{pre}nope'"):
        open_stream("dao", f"{pre}nope", d)


def test_wrong_shape_or_dtype_says_expected_and_found(shm):
    d, pre = shm
    s = DaoStream.create(f"{pre}m", (4, 3), np.float32, d)
    with pytest.raises(StreamMismatch, match=r"shape \(4, 3\) found, \(12,\) expected"):
        DaoStream.open(f"{pre}m", d, shape=(12,))
    with pytest.raises(StreamMismatch, match="datatype float32 found, float64 expected"):
        DaoStream.open(f"{pre}m", d, dtype=np.float64)
    s.destroy()


def test_foreign_file_or_missing_semaphores_are_rejected(shm):
    d, pre = shm
    s = DaoStream.create(f"{pre}x", (4,), np.float32, d)
    p = Path(s.path)
    raw = p.read_bytes()
    s.close()
    p.write_bytes(raw + b"\0" * 8)  # neither generation's size
    with pytest.raises(StreamError, match=rf"file of {len(raw) + 8} bytes.*needs {len(raw)}.*or {len(raw) - 8}"):
        DaoStream.open(f"{pre}x", d)
    p.write_bytes(b"\0" * 100)
    with pytest.raises(StreamError, match="too small"):
        DaoStream.open(f"{pre}x", d)
    p.write_bytes(raw)
    (Path("/dev/shm") / f"sem.{pre}x_sem03").unlink()
    with pytest.raises(StreamError, match=rf"semaphore /{pre}x_sem03 \(3 of 10\) cannot be opened"):
        DaoStream.open(f"{pre}x", d)


def test_wait_times_out_and_names_the_silent_stream(shm):
    d, pre = shm
    s = DaoStream.create(f"{pre}t", (3,), np.float32, d)
    fr = FrameReader(DaoStream.open(f"{pre}t", d))
    t0 = time.monotonic()
    with pytest.raises(
        StreamTimeout,
        match=rf"stream '{pre}t' \({d}/{pre}t\.im\.shm\) went silent: no new frame "
        r"for 0\.[23]\d* s \(last cnt0 0\)",
    ):
        fr.next(0.25)
    assert 0.24 < time.monotonic() - t0 < 2 and fr.stats.timeouts == 1
    s.write(np.ones(3))
    assert fr.next(0.5).cnt0 == 1
    fr.stream.close()
    s.destroy()


def test_wait_releases_the_gil(shm):
    import threading

    d, pre = shm
    s = DaoStream.create(f"{pre}g", (3,), np.float32, d)
    fr = FrameReader(DaoStream.open(f"{pre}g", d), poll_s=1.0)
    ticks = []
    th = threading.Thread(target=lambda: [ticks.append(time.monotonic()) or time.sleep(0.01) for _ in range(20)])
    th.start()
    with pytest.raises(StreamTimeout):
        fr.next(0.3)
    th.join()
    assert len(ticks) == 20  # the other thread ran while this one slept on the semaphore
    fr.stream.close()
    s.destroy()


def test_semaphore_choice(shm):
    d, pre = shm
    s = DaoStream.create(f"{pre}s", (2,), np.float32, d, n_sem=3)
    r = DaoStream.open(f"{pre}s", d)
    assert r.n_sem == 3
    assert r.claim_semaphore() is r.semaphore(2) and r.claim_semaphore() is r.semaphore(1)
    assert r.claim_semaphore(2) is r.semaphore(2)
    with pytest.raises(StreamError, match="semaphore 5 requested, the stream has 3"):
        r.claim_semaphore(5)
    s.write(np.zeros(2))
    s.write(np.zeros(2))
    assert [r.semaphore(i).value() for i in range(3)] == [1, 1, 1]  # daoBase's SEMAPHORE_MAXVAL: 1
    r.close()
    s.destroy()


def test_reader_that_fell_behind_drains_posts_and_counts_dropped_frames(shm):
    d, pre = shm
    s = DaoStream.create(f"{pre}b", (4,), np.float64, d)
    fr = FrameReader(DaoStream.open(f"{pre}b", d))
    for k in range(1, 8):
        s.write(np.full(4, k))
    f = fr.next(1.0)
    assert (f.cnt0, f.dropped, float(f.data[0, 0])) == (7, 6, 7.0)  # the newest frame, the others counted
    assert fr._sem.value() == 0  # no stale post left for a burst of old frames
    with pytest.raises(StreamTimeout):
        fr.next(0.05)
    s.write(np.full(4, 8))
    f = fr.next(1.0)
    assert (f.cnt0, f.dropped) == (8, 0)
    assert (fr.stats.frames, fr.stats.dropped, fr.stats.out_of_order) == (2, 6, 0)
    fr.stream.close()
    s.destroy()


def test_stream_recreated_while_open(shm):
    d, pre = shm
    s = DaoStream.create(f"{pre}r", (4,), np.float32, d)
    r = DaoStream.open(f"{pre}r", d)
    fr = FrameReader(r, poll_s=0.02)
    s.write(np.ones(4))
    assert fr.next(1.0).cnt0 == 1
    s.close()
    ino = os.stat(s.path).st_ino
    s = DaoStream.create(f"{pre}r", (4,), np.float32, d)  # re-created in place, as daoBase does
    assert os.stat(s.path).st_ino == ino and r.is_stale()  # same inode, new creation_time
    s.write(np.full(4, 2))
    f = fr.next(2.0)
    assert f.cnt0 == 1 and float(f.data[0, 0]) == 2 and fr.stats.relinked == 1
    # daoBase's own re-creation (the file rewritten through write()): detected too
    raw = bytearray(Path(s.path).read_bytes())
    struct.pack_into("<d", raw, 112, time.time() + 1)
    with open(s.path, "r+b") as fh:
        fh.write(raw)
    assert r.is_stale()
    r.reopen()
    assert not r.is_stale()
    s.close()
    DaoStream.create(f"{pre}r", (5,), np.float32, d).close()
    with pytest.raises(StreamMismatch, match=r"shape \(5, 1\) found, \(4, 1\) expected"):
        r.reopen()
    DaoStream.open(f"{pre}r", d).destroy()


# ------------------------------------------------------------------------------------------ two processes
PINGPONG_WRITER = """
import sys, numpy as np
from po4ao.rtc.dao import DaoStream
from po4ao.rtc.stream import FrameReader
d, pre, n, size, depth = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4]), int(sys.argv[5])
data = DaoStream.create(pre + "frames", (size,), np.float64, d, fifo_size=depth)
ack = FrameReader(DaoStream.open(pre + "ack", d, shape=(1,)), fresh=False)
frame = np.empty(size)
for k in range(1, n + 1):
    frame[:] = k
    frame[0] = -k
    data.write(frame)
    a = ack.next(5.0)
    assert int(a.data.ravel()[0]) == k, (int(a.data.ravel()[0]), k)
print("done", ack.stats.dropped)
"""


@pytest.mark.parametrize("depth", [1, 3])
def test_two_processes_lockstep_nothing_lost_or_torn(shm, depth):
    d, pre = shm
    n, size = 3000, 512
    ack = DaoStream.create(pre + "ack", (1,), np.float64, d)
    with reaped(child(PINGPONG_WRITER, d, pre, n, size, depth)) as p:
        wait_file(d / f"{pre}frames.im.shm", p)
        fr = FrameReader(DaoStream.open(pre + "frames", d, shape=(size,), dtype=np.float64), fresh=False)
        got, torn = receive(fr, n, 10.0, signed, answer=lambda f: ack.write(np.array([f.cnt0], np.float64)))
        out, err = p.communicate(timeout=30)
    assert p.returncode == 0, err
    assert (got, torn, fr.stats.dropped, fr.stats.out_of_order, fr.last_cnt0) == (n, 0, 0, 0, n)
    assert out.split() == ["done", "0"]
    fr.stream.destroy()
    ack.destroy()


FREE_WRITER = """
import sys, numpy as np
from po4ao.rtc.dao import DaoStream
d, name, n, size = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4])
s = DaoStream.open(name, d)
frame = np.empty(size)
for k in range(1, n + 1):
    frame[:] = k
    s.write(frame)
"""


@pytest.mark.parametrize("depth", [1, 4])
def test_two_processes_free_running_every_frame_accounted_for(shm, depth):
    d, pre = shm
    n, size = 5000, 4096  # large frames: copies long enough for the writer to overlap them
    s = DaoStream.create(pre + "free", (size,), np.float64, d, fifo_size=depth)
    fr = FrameReader(s)
    with reaped(child(FREE_WRITER, d, pre + "free", n, size)) as p:
        _, torn = receive(fr, n, 20.0)  # cnt0 increasing
        assert p.wait(30) == 0, p.stderr.read()
    st = fr.stats
    assert torn == 0 and st.out_of_order == 0
    assert st.frames + st.dropped == n  # every frame either handed out or counted as dropped
    s.destroy()


# ------------------------------------------------------------------------------------------ the bench
def test_bench_port_dao_and_semaphore_key(shm, tmp_path):
    mask = circular_actuator_mask(6)
    p = write_bench(tmp_path / "b.toml", residual="r", dm="d", mask=mask, port="dao", semaphore=4)
    b = load_bench(p)
    assert (b.port, b.semaphore) == ("dao", 4)
    assert load_bench(write_bench(tmp_path / "c.toml", residual="r", dm="d", mask=mask)).port == "isio"
    text = p.read_text()
    for bad, key in (
        (text.replace('port = "dao"', 'port = "zmq"'), "streams.port"),
        (text.replace("semaphore = 4", "semaphore = -1"), "streams.semaphore"),
        (text.replace("semaphore = 4", 'semaphore = "a"'), "streams.semaphore"),
    ):
        p.write_text(bad)
        with pytest.raises(ConfigError) as e:
            load_bench(p)
        assert e.value.key == key and str(p) in str(e.value)


def test_rtc_plant_over_dao_streams(shm, tmp_path):
    d, pre = shm
    mask = circular_actuator_mask(6)
    idx = np.flatnonzero(mask.ravel())
    res = create_stream("dao", pre + "res", (32,), np.float32, d)
    dm = create_stream("dao", pre + "dm", (32,), np.float32, d)
    path = write_bench(
        tmp_path / "bench.toml",
        residual=pre + "res",
        dm=pre + "dm",
        mask=mask,
        directory=str(d),
        timeout_s=0.2,
        port="dao",
        semaphore=3,
    )
    res.write(np.arange(32, dtype=np.float32))
    p = RTCPlant(bench=path)
    assert p.reader._sem is p.residual.semaphore(3)
    o0 = p.reset(0)
    assert np.array_equal(o0.numpy().reshape(-1)[idx], np.arange(32))
    cmd = torch.zeros(1, 6, 6)
    cmd.view(-1)[idx] = torch.linspace(-0.5, 0.5, 32)
    p.write_command(cmd)
    res.write(np.full(32, 0.25, np.float32))  # the RTC's next frame, once the command is written
    o1 = p.read_observation()
    assert np.array_equal(dm.read()[0].ravel(), cmd.view(-1)[idx].numpy()) and dm.cnt0 == 1
    assert torch.all(o1.view(-1)[idx] == 0.25)
    with pytest.raises(StreamTimeout, match=rf"'{pre}res'.*went silent"):
        p.step(cmd)
    assert p.describe()["residual"] == f"{d}/{pre}res.im.shm"
    p.close()
    os.unlink(dm.path)
    with pytest.raises(StreamNotFound, match=rf"'{pre}dm'.*{d}"):
        RTCPlant(bench=path)
    res.destroy()
    dm.close()


# ------------------------------------------------------------------------------------------ the C library
def _c_library():
    path = os.environ.get("PO4AO_DAO_LIB")
    return path if path and os.path.exists(path) else None


needs_c = pytest.mark.skipif(
    _c_library() is None, reason="libdao.so not given (set PO4AO_DAO_LIB; scripts/dao_interop.sh builds one)"
)

C_SIDE = """
import ctypes, json, sys, time
lib = ctypes.CDLL(sys.argv[1])
mode, path, n = sys.argv[2], sys.argv[3], int(sys.argv[4])
img = ctypes.create_string_buffer(4096)          # IMAGE (168 bytes on x86_64)
md = lambda: ctypes.c_void_p.from_buffer(img, 104).value
arr = lambda: ctypes.c_void_p.from_buffer(img, 112).value
lib.daoShmGetCounter.restype = ctypes.c_uint64
class TS(ctypes.Structure):
    _fields_ = [("s", ctypes.c_long), ("ns", ctypes.c_long)]
if mode == "writer":                              # C creates 6x7 float32 and writes frames, value = k
    size = (ctypes.c_uint32 * 2)(6, 7)
    assert lib.daoShmImageCreate(img, path.encode(), 2, size, 9, 1, 0) == 0
    print("ready", flush=True)
    sys.stdin.readline()
    buf = (ctypes.c_float * 42)()
    for k in range(1, n + 1):
        for i in range(42):
            buf[i] = k + i / 64
        lib.daoShmImage2Shm(buf, 42, img)
        time.sleep(0.002)
    sys.stdin.readline()
    lib.daoShmCloseShm(img)
else:                                             # C opens our stream and reads frames on semaphore 0
    assert lib.daoShmShm2Img(path.encode(), img) == 0
    print("ready", flush=True)
    got = []
    while not got or got[-1][0] < n:             # a frame written while we were busy is skipped, not queued
        t = time.clock_gettime(time.CLOCK_REALTIME) + 5
        ts = TS(int(t), int((t % 1) * 1e9))
        if lib.daoShmWaitForSemaphoreTimeout(img, 0, ctypes.byref(ts)) != 0:
            break
        vals = (ctypes.c_float * 5).from_address(arr())
        got.append([lib.daoShmGetCounter(img)] + list(vals))
    print(json.dumps(got), flush=True)
    lib.daoShmCloseShm(img)
"""


def _fifo_library(path) -> bool:
    return hasattr(ctypes.CDLL(path), "daoShmImageCreate_FIFO")


@needs_c
def test_c_writer_our_reader(shm):
    d, pre = shm
    n, path = 100, d / f"{pre}c.im.shm"
    with reaped(child(C_SIDE, _c_library(), "writer", path, n, stdin=True)) as p:
        assert p.stdout.readline().strip() == "ready", p.stderr.read()
        s = DaoStream.open(str(path), shape=(6, 7), dtype=np.float32)
        assert s.generation == ("fifo" if _fifo_library(_c_library()) else "classic")
        h = s.header()
        assert (h["name"], h["size"], h["naxis"], h["sem"]) == (str(path), [6, 7, 0], 2, 10)
        fr = FrameReader(s, semaphore=9)
        p.stdin.write("go\n")
        p.stdin.flush()
        ramp = (np.arange(42) / 64).astype(np.float32).reshape(6, 7)
        _, bad = receive(fr, n, 5.0, lambda f: np.array_equal(f.data, np.float32(f.cnt0) + ramp))  # cnt0 increasing
        assert bad == 0  # frame k is k + ramp, bit for bit
        assert fr.stats.frames + fr.stats.dropped == n and fr.stats.frames > n // 2
        assert abs(s.atime - time.time()) < 5
        s.close()
        p.stdin.write("end\n")
        p.stdin.flush()
        assert p.wait(10) == 0, p.stderr.read()


@needs_c
def test_our_writer_c_reader(shm):
    d, pre = shm
    n = 50
    gen = "fifo" if _fifo_library(_c_library()) else "classic"
    s = DaoStream.create(pre + "py", (5,), np.float32, d, generation=gen)
    with reaped(child(C_SIDE, _c_library(), "reader", s.path, n)) as p:
        assert p.stdout.readline().strip() == "ready", p.stderr.read()
        for k in range(1, n + 1):
            s.write(np.arange(5, dtype=np.float32) + k)
            time.sleep(0.003)
        got = json.loads(p.stdout.readline())
        assert p.wait(10) == 0, p.stderr.read()
    cnts = [g[0] for g in got]
    assert cnts[-1] == n and all(b > a for a, b in zip(cnts, cnts[1:])) and len(cnts) > n // 2
    assert all(g[1:] == [g[0] + i for i in range(5)] for g in got)  # each frame whole, with its counter
    s.destroy()


@needs_c
def test_c_reader_holding_the_mapping_sees_the_stream_recreated_in_place(shm):
    d, pre = shm
    n = 40
    gen = "fifo" if _fifo_library(_c_library()) else "classic"
    s = DaoStream.create(pre + "rc", (5,), np.float32, d, generation=gen)
    ino = os.stat(s.path).st_ino
    with reaped(child(C_SIDE, _c_library(), "reader", s.path, n)) as p:
        assert p.stdout.readline().strip() == "ready", p.stderr.read()
        for k in range(1, 11):
            s.write(np.arange(5, dtype=np.float32) + k)
            time.sleep(0.003)
        s.close()
        s = DaoStream.create(pre + "rc", (5,), np.float32, d, generation=gen)  # in place: the C mapping stays valid
        assert os.stat(s.path).st_ino == ino
        for k in range(1, n + 1):
            s.write(np.arange(5, dtype=np.float32) + 100 + k)
            time.sleep(0.003)
        got = json.loads(p.stdout.readline())
        assert p.wait(10) == 0, p.stderr.read()
    cnts = [g[0] for g in got]
    # the counter restarted once, then reached the new stream's n (a daoBase reader woken late may read a
    # counter twice: equal neighbours are no restart)
    restart = [i for i in range(1, len(cnts)) if cnts[i] < cnts[i - 1]]
    assert len(restart) == 1 and cnts[-1] == n, cnts
    before, after = got[: restart[0]], got[restart[0] :]
    assert all(g[1:] == [g[0] + i for i in range(5)] for g in before)
    assert all(g[1:] == [g[0] + 100 + i for i in range(5)] for g in after)  # each frame whole, the new stream's
    s.destroy()
