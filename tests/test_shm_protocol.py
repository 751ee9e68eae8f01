"""The shared-memory write protocol as another process sees it (ISIO and DAO ports).

- A free-running po4ao writer, polled from another process (a Python poller reading the raw
  header through ctypes, and a C poller when a C compiler is present): ``cnt0`` and the time
  stamps are never 0 after the first write and never go back; DAO's ``fifo_last_written``
  never sends a reader to an older slot.
- Re-creation: DAO rewrites a stream of the same layout in place (same inode; a mapping
  taken before sees the new frames), as daoBase does; another layout, and ISIO (as
  ImageStreamIO does), make a new file.
- File and semaphore modes: the C libraries' (ISIO 0666, DAO 0600 / semaphores 0644), or
  ``mode``, whatever the umask.
"""

from __future__ import annotations

import itertools
import json
import mmap
import os
import shutil
import stat
import subprocess
import sys
import tempfile
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest
from _stream_helpers import reaped

from po4ao.rtc import dao
from po4ao.rtc.dao import DaoStream
from po4ao.rtc.isio import IsioStream
from po4ao.rtc.stream import FrameReader

_ids = itertools.count()
POLL_S = 0.3  # each poller polls at least this long once it has seen the first frame,
MIN_CHANGES = 300  # and until it has seen this many frames go by (a loaded machine runs the two in turns),
CAP_S = 15  # but never longer


@pytest.fixture
def shm():
    """A short stream directory and a unique name prefix (DAO semaphores are global); both cleaned up."""
    d = Path(tempfile.mkdtemp(prefix="shmp", dir="/tmp"))
    prefix = f"p{os.getpid()}x{next(_ids)}"
    yield d, prefix
    shutil.rmtree(d, ignore_errors=True)
    for f in Path("/dev/shm").glob(f"sem.{prefix}*"):
        f.unlink(missing_ok=True)


@contextmanager
def umask(mask: int):
    old = os.umask(mask)
    try:
        yield
    finally:
        os.umask(old)


def _mode(path) -> int:
    return stat.S_IMODE(os.stat(path).st_mode)


# ------------------------------------------------------------------------------------------ the pollers
# Header offsets (x86_64): ISIO cnt0 264, write 288, writetime 200 (tv_sec) / 208 (tv_nsec), atime 184;
# DAO record k at k * 4304: cnt0 152, write 176, atime ns 136; md[0].fifo_last_written 4300.
# Every raw read checks that cnt0 and the time stamps are not 0 once a frame was written, and
# that cnt0 does not go back; a *validated* read (ISIO, DAO depth 1: write clear and cnt0
# unchanged around it; DAO FIFO: fifo_last_written unchanged around the slot's loads) checks that
# the time stamp (and the FIFO's cnt0, taken as daoBase's readers do: md[fifo_last_written].cnt0)
# does not go back either.

PY_POLLER = r"""
import ctypes, json, mmap, sys, time
path, kind, depth, dur, need, cap = (sys.argv[1], sys.argv[2], int(sys.argv[3]), float(sys.argv[4]),
                                     int(sys.argv[5]), float(sys.argv[6]))
f = open(path, "r+b")
mm = mmap.mmap(f.fileno(), 0)
u8 = lambda o: ctypes.c_uint8.from_buffer(mm, o)
u32 = lambda o: ctypes.c_uint32.from_buffer(mm, o)
u64 = lambda o: ctypes.c_uint64.from_buffer(mm, o)
i64 = lambda o: ctypes.c_int64.from_buffer(mm, o)
n = dict(reads=0, valid=0, changes=0, zero_cnt0=0, back_cnt0=0, zero_time=0, back_time=0, bad_slot=0)
last = t_prev = 0
started, t_end, t_cap = False, 0.0, time.monotonic() + cap
if kind == "isio" or depth == 1:
    o = dict(isio=(288, 264, 200, 184), dao=(176, 152, 136, None))[kind]
    w, c, ts, ta = u8(o[0]), u64(o[1]), i64(o[2]), (i64(o[3]) if o[3] else None)
    tn = i64(o[2] + 8) if kind == "isio" else None
    while True:
        w1 = w.value; c1 = c.value; t1 = ts.value
        t2 = tn.value if tn is not None else 0
        a1 = ta.value if ta is not None else 1
        c2 = c.value; w2 = w.value
        n["reads"] += 1
        if not started and c1:
            started, t_end = True, time.monotonic() + dur
        if started:
            n["zero_cnt0"] += c1 == 0 or c2 == 0
            n["zero_time"] += t1 == 0 or a1 == 0
            n["back_cnt0"] += c1 < last or c2 < c1
            n["changes"] += c2 != last
            last = c2
            if not w1 and not w2 and c1 == c2:
                n["valid"] += 1
                t = t1 * 1_000_000_000 + t2 if tn is not None else t1
                n["back_time"] += t < t_prev
                t_prev = t
        if n["reads"] % 1024 == 0:
            t = time.monotonic()
            if t > t_cap or (started and t > t_end and n["changes"] >= need):
                break
else:
    p = u32(4300)
    cs = [u64(k * 4304 + 152) for k in range(depth)]
    ts = [i64(k * 4304 + 136) for k in range(depth)]
    while True:
        p1 = p.value
        if p1 >= depth:
            n["bad_slot"] += 1
            p1 = 0
        c1 = cs[p1].value; t1 = ts[p1].value
        p2 = p.value
        n["reads"] += 1
        if not started and c1:
            started, t_end = True, time.monotonic() + dur
        if started:
            n["zero_cnt0"] += c1 == 0
            n["zero_time"] += t1 == 0
            if p1 == p2:
                n["valid"] += 1
                n["back_cnt0"] += c1 < last
                n["back_time"] += t1 < t_prev
                n["changes"] += c1 != last
                last, t_prev = c1, t1
        if n["reads"] % 1024 == 0:
            t = time.monotonic()
            if t > t_cap or (started and t > t_end and n["changes"] >= need):
                break
n["last_cnt0"], n["started"] = last, started
print(json.dumps(n), flush=True)
"""

C_POLLER = r"""
#include <fcntl.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/mman.h>
#include <sys/stat.h>
#include <time.h>
#include <unistd.h>

#define LD(T, off) __atomic_load_n((const T *)(b + (off)), __ATOMIC_ACQUIRE)

static double now(void) {
    struct timespec t;
    clock_gettime(CLOCK_MONOTONIC, &t);
    return t.tv_sec + 1e-9 * t.tv_nsec;
}

int main(int argc, char **argv) {
    if (argc != 7) return 2;
    int fd = open(argv[1], O_RDONLY);
    struct stat st;
    if (fd < 0 || fstat(fd, &st)) { perror(argv[1]); return 2; }
    const char *b = mmap(NULL, st.st_size, PROT_READ, MAP_SHARED, fd, 0);
    if (b == MAP_FAILED) { perror("mmap"); return 2; }
    int isio = !strcmp(argv[2], "isio");
    long depth = atol(argv[3]);
    double dur = atof(argv[4]), t_end = 0, t_cap = now() + atof(argv[6]);
    unsigned long long need = strtoull(argv[5], NULL, 10);
    unsigned long long reads = 0, valid = 0, changes = 0, zero_cnt = 0, back_cnt = 0, zero_time = 0,
                       back_time = 0, bad_slot = 0;
    uint64_t last = 0;
    long long t_prev = 0;
    int started = 0;
    for (;;) {
        uint64_t c1, c2;
        long long t;
        int ok, tzero;
        if (isio || depth == 1) {
            long ow = isio ? 288 : 176, oc = isio ? 264 : 152;
            uint8_t w1 = LD(uint8_t, ow);
            c1 = LD(uint64_t, oc);
            if (isio) {
                long long ts = LD(int64_t, 200), tn = LD(int64_t, 208), as = LD(int64_t, 184);
                t = ts * 1000000000LL + tn;
                tzero = ts == 0 || as == 0;
            } else {
                t = LD(int64_t, 136);
                tzero = t == 0;
            }
            c2 = LD(uint64_t, oc);
            uint8_t w2 = LD(uint8_t, ow);
            ok = !w1 && !w2 && c1 == c2;
        } else {
            uint32_t p1 = LD(uint32_t, 4300);
            if (p1 >= (uint32_t)depth) { bad_slot++; p1 = 0; }
            c1 = c2 = LD(uint64_t, p1 * 4304L + 152);
            t = LD(int64_t, p1 * 4304L + 136);
            uint32_t p2 = LD(uint32_t, 4300);
            tzero = t == 0;
            ok = p1 == p2;
        }
        reads++;
        if (!started && c1) { started = 1; t_end = now() + dur; }
        if (started) {
            zero_cnt += c1 == 0 || c2 == 0;
            zero_time += tzero;
            if (isio || depth == 1) {
                back_cnt += c1 < last || c2 < c1;
                changes += c2 != last;
                last = c2;
            }
            if (ok) {
                valid++;
                back_time += t < t_prev;
                t_prev = t;
                if (!(isio || depth == 1)) {
                    back_cnt += c1 < last;
                    changes += c1 != last;
                    last = c1;
                }
            }
        }
        if ((reads & 0xffff) == 0) {
            double t = now();
            if (t > t_cap || (started && t > t_end && changes >= need)) break;
        }
    }
    printf("{\"reads\": %llu, \"valid\": %llu, \"changes\": %llu, \"zero_cnt0\": %llu, \"back_cnt0\": %llu, "
           "\"zero_time\": %llu, \"back_time\": %llu, \"bad_slot\": %llu, \"last_cnt0\": %llu, \"started\": %s}\n",
           reads, valid, changes, zero_cnt, back_cnt, zero_time, back_time, bad_slot, (unsigned long long)last,
           started ? "true" : "false");
    return 0;
}
"""


@pytest.fixture(scope="module")
def c_poller(tmp_path_factory):
    cc = shutil.which("cc") or shutil.which("gcc")
    if cc is None:
        pytest.skip("no C compiler (cc): the C poller is not built")
    d = tmp_path_factory.mktemp("poller")
    (d / "poller.c").write_text(C_POLLER)
    r = subprocess.run(
        [cc, "-O2", "-std=gnu99", "-o", str(d / "poller"), str(d / "poller.c")], capture_output=True, text=True
    )
    assert r.returncode == 0, r.stderr
    return str(d / "poller")


def _stream(port: str, depth: int, d: Path, pre: str):
    if port == "isio":
        return IsioStream.create(pre, (256,), np.float32, d)
    return DaoStream.create(pre + "w", (256,), np.float32, d, fifo_size=depth)


def _poll_while_writing(stream, cmd: list[str]) -> tuple[dict, int]:
    """Write frames as fast as this process can until the poller ``cmd`` exits; (its counts, frames written)."""
    frame = np.zeros(stream.shape, stream.dtype)
    n = 0
    with reaped(subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)) as p:
        t_give_up = time.monotonic() + CAP_S + 30
        while p.poll() is None and time.monotonic() < t_give_up:
            n += 1
            frame[:] = n
            stream.write(frame)
        out, err = p.communicate(timeout=10)
    assert p.returncode == 0, err
    return json.loads(out), n


CASES = [("isio", 1), ("dao", 1), ("dao", 3)]


def _limits() -> list[str]:
    return [str(POLL_S), str(MIN_CHANGES), str(CAP_S)]


def _check(got: dict, n: int) -> None:
    assert got["started"] and got["valid"] > 0
    # the poll overlapped the writes: it saw many frames go by, the last one at most the last written
    assert got["changes"] >= MIN_CHANGES and 0 < got["last_cnt0"] <= n, (got, n)
    bad = {k: got[k] for k in ("zero_cnt0", "back_cnt0", "zero_time", "back_time", "bad_slot")}
    assert not any(bad.values()), (bad, got, n)


@pytest.mark.parametrize("port,depth", CASES, ids=[f"{p}-depth{d}" for p, d in CASES])
def test_python_poller_never_sees_a_zero_or_backward_header(shm, port, depth):
    d, pre = shm
    s = _stream(port, depth, d, pre)
    got, n = _poll_while_writing(s, [sys.executable, "-c", PY_POLLER, s.path, port, str(depth), *_limits()])
    _check(got, n)
    assert s.cnt0 == n
    s.destroy()


@pytest.mark.parametrize("port,depth", CASES, ids=[f"{p}-depth{d}" for p, d in CASES])
def test_c_poller_never_sees_a_zero_or_backward_header(shm, c_poller, port, depth):
    d, pre = shm
    s = _stream(port, depth, d, pre)
    got, n = _poll_while_writing(s, [c_poller, s.path, port, str(depth), *_limits()])
    _check(got, n)
    s.destroy()


# ------------------------------------------------------------------------------------------ re-creation
def _masked(path: str, fifo_size: int, md_size: int) -> bytes:
    """A DAO file's bytes without its creation_time/last_access (of every record)."""
    b = bytearray(Path(path).read_bytes())
    for k in range(fifo_size):
        b[k * md_size + 112 : k * md_size + 128] = bytes(16)
    return bytes(b)


def test_dao_recreated_in_place_an_old_mapping_sees_the_new_frames(shm):
    d, pre = shm
    s1 = DaoStream.create(pre + "ip", (4, 6), np.float32, d, fifo_size=3, n_keywords=2)
    path = s1.path
    ino = os.stat(path).st_ino
    for k in range(1, 6):
        s1.write(np.full((4, 6), k))
    s1.close()
    r = DaoStream.open(path)  # a reader holding the mapping of the first stream
    fr = FrameReader(r, poll_s=10.0)  # never re-opens while the test runs: the old mapping must do
    with open(path, "rb") as fh:  # and a raw mapping, as a C process holding it
        raw = mmap.mmap(fh.fileno(), 0, prot=mmap.PROT_READ)

    s2 = DaoStream.create(pre + "ip", (4, 6), np.float32, d, fifo_size=3, n_keywords=2)
    assert os.stat(path).st_ino == ino and s2._inode == ino  # the same file
    assert r.is_stale()  # new creation_time: a reader that checks knows it was re-created
    s1.destroy()  # a stale object removes nothing: the stream is not the one it created
    assert os.path.exists(path)
    assert r.cnt0 == 0 and not r.writing  # the re-created stream, seen through the old mapping

    s2.write(np.full((4, 6), 7.0))
    data, c = r.read()
    assert c == 1 and np.all(data == 7.0)
    last = int.from_bytes(raw[4300:4304], "little")
    assert last == 0 and int.from_bytes(raw[152:160], "little") == 1  # md[fifo_last_written].cnt0
    f = fr.next(1.0)  # woken by the shared semaphore; the counter restarted
    assert (f.cnt0, float(f.data[0, 0]), fr.stats.out_of_order) == (1, 7.0, 1)
    s2.write(np.full((4, 6), 8.0))
    f = fr.next(1.0)
    assert (f.cnt0, float(f.data[0, 0]), f.dropped) == (2, 8.0, 0)
    r.close()
    raw.close()

    # the file rewritten in place is the file a fresh create makes
    s2.close()
    DaoStream.create(pre + "ip", (4, 6), np.float32, d, fifo_size=3, n_keywords=2).close()
    in_place = _masked(path, 3, dao.MD_SIZE)
    assert os.stat(path).st_ino == ino
    os.unlink(path)
    s3 = DaoStream.create(pre + "ip", (4, 6), np.float32, d, fifo_size=3, n_keywords=2)
    assert _masked(path, 3, dao.MD_SIZE) == in_place
    s3.destroy()


@pytest.mark.parametrize(
    "other",
    [dict(shape=(6, 4)), dict(shape=(4, 7)), dict(fifo_size=2), dict(n_sem=4), dict(dtype=np.int32)],
    ids=["transposed", "bigger", "fifo", "sem", "dtype"],
)
def test_dao_another_layout_makes_a_new_file(shm, other):
    d, pre = shm
    kw = dict(shape=(4, 6), dtype=np.float32, fifo_size=3, n_sem=10)
    s1 = DaoStream.create(pre + "nl", kw["shape"], kw["dtype"], d, fifo_size=kw["fifo_size"], n_sem=kw["n_sem"])
    s1.write(np.ones((4, 6)))
    kw.update(other)
    s2 = DaoStream.create(pre + "nl", kw["shape"], kw["dtype"], d, fifo_size=kw["fifo_size"], n_sem=kw["n_sem"])
    assert s2._inode != s1._inode and s1.is_stale()
    assert s1.cnt0 == 1 and s1.read()[1] == 1  # the old mapping is untouched
    s1.close()
    s2.destroy()


def test_isio_recreated_as_a_new_file_like_imagestreamio(shm, monkeypatch):
    d, _ = shm
    monkeypatch.setenv("MILK_SHM_DIR", str(d))
    s1 = IsioStream.create("rc", (5,), np.float32)
    s1.write(np.ones(5))
    s2 = IsioStream.create("rc", (5,), np.float32)  # ImageStreamIO_createIm unlinks the old file
    assert s2._inode != s1._inode and s1.is_stale() and s1.cnt0 == 1 and s2.cnt0 == 0
    s1.destroy()  # stale: removes nothing
    assert os.path.exists(s2.path)
    s2.destroy()


# ------------------------------------------------------------------------------------------ modes
def test_isio_files_are_0666_whatever_the_umask_or_mode(shm, monkeypatch):
    d, _ = shm
    monkeypatch.setenv("MILK_SHM_DIR", str(d))
    with umask(0o077):
        s = IsioStream.create("md", (3,), np.float32)
        assert _mode(s.path) == 0o666
        s2 = IsioStream.create("md2", (3,), np.float32, mode=0o640)
        assert _mode(s2.path) == 0o640
    s.destroy()
    s2.destroy()


def test_dao_files_0600_semaphores_0644_whatever_the_umask_or_mode(shm):
    d, pre = shm
    sems = lambda stem: sorted(Path("/dev/shm").glob(f"sem.{stem}_sem*"))  # noqa: E731
    with umask(0o077):
        s = DaoStream.create(pre + "m", (3,), np.float32, d, n_sem=3)
        assert _mode(s.path) == 0o600
        files = sems(pre + "m")
        if files:  # glibc: named semaphores are files in /dev/shm
            assert len(files) == 4 and {_mode(f) for f in files} == {0o644}  # sem00..02 and semlog
        s.close()
        # re-created in place: the file keeps its mode unless one is given, then file and semaphores get it
        os.chmod(s.path, 0o640)
        DaoStream.create(pre + "m", (3,), np.float32, d, n_sem=3).close()
        assert _mode(s.path) == 0o640
        s = DaoStream.create(pre + "m", (3,), np.float32, d, n_sem=3, mode=0o666)
        assert _mode(s.path) == 0o666 and s._inode == os.stat(s.path).st_ino
        assert {_mode(f) for f in sems(pre + "m")} <= {0o666}
        s2 = DaoStream.create(pre + "m2", (3,), np.float32, d, mode=0o660)
        assert _mode(s2.path) == 0o660
        assert {_mode(f) for f in sems(pre + "m2")} <= {0o660}
    s.destroy()
    s2.destroy()
