"""Bench faults, each with a defined outcome (issue 26, item 5), against ``po4ao bench-emulator``.

The fault matrix runs ``po4ao run --backend rtc`` (tiny, the small budget of tests/test_rtc_e2e.py)
with a fault in the middle of PO4AO's 2nd episode: the residual stream stalls past ``timeout_s``;
a NaN, +Inf or out-of-stroke residual frame; the DM stream removed.  Each: exit code 1, one
error line naming the stream, the DM holding a zero command afterwards (where the DM stream
still exists), a checkpoint, and ``po4ao run --resume`` against a restarted bench continuing
the run.  The RTC re-creating its streams mid-run is not a failure: the run goes on (exit 0),
no frame lost.  Then po4ao killed mid-write (SIGKILL at random moments): no reader is ever
handed a half command; and the plant-level checks behind them (fast, no emulator).
"""

from __future__ import annotations

import json
import os
import random
import shutil
import signal
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from _stream_helpers import child, reaped
from test_rtc_e2e import _MID_EPISODE_4, _rows, _small_run

from po4ao.cli import main
from po4ao.config import ConfigError
from po4ao.geometry import circular_actuator_mask
from po4ao.pipeline import PipelineError
from po4ao.rtc.bench import load_bench, write_bench
from po4ao.rtc.emulator import EmulatorProcess
from po4ao.rtc.isio import IsioStream
from po4ao.rtc.plant import DM_CHECK_S, RTCPlant
from po4ao.rtc.stream import FrameReader, StreamError, StreamNotFound, create_stream, open_stream

# the emulator's simulator with a fault at residual frame t (o_t; o_0 is the reset frame), in the child
# process only: "nan", "inf", "huge" (1e6 normalised units: 1e6 times the stroke) replace o_t; "stall"
# blocks before o_t (the streams stay; SIGTERM ends it at once); "recreate" re-creates the three streams
# as new files under the same names (as ImageStreamIO_createIm does) before o_t: the emulator's residual
# and metrics writers re-open them at once, its DM reader when it next waits in vain (as a reader of po4ao's)
_CHILD = r"""
import json, signal, sys, time
import torch
from po4ao.rtc import emulator
from po4ao.sim import system

plan = {int(k): v for k, v in json.loads(sys.argv[1]).items()}
step, n, made = system.AOSystem.step, [0], []
create = emulator.create_stream


def recording_create(port, name, shape, dtype, directory, **kw):
    s = create(port, name, shape, dtype, directory, **kw)
    made.append((s, (port, name, shape, dtype, directory), kw))
    return s


def faulty_step(self, command):
    o = step(self, command)
    n[0] += 1
    kind = plan.get(n[0])
    if kind is None:
        return o
    print(f"fault {kind} at frame {n[0]}", file=sys.stderr, flush=True)
    if kind in ("nan", "inf", "huge"):
        return torch.full_like(o, {"nan": float("nan"), "inf": float("inf"), "huge": 1e6}[kind])
    if kind == "stall":
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
        while True:
            time.sleep(1)
    if kind == "recreate":
        for s, args, kw in made:
            create(*args, **kw).close()  # a new file renamed over the old one (a new inode)
            if not s.name.endswith("_dm"):
                s.reopen()
    return o


emulator.create_stream = recording_create
system.AOSystem.step = faulty_step
from po4ao.cli import main
sys.exit(main(sys.argv[2:]))
"""


class FaultEmulator(EmulatorProcess):
    """``po4ao bench-emulator`` whose simulator misbehaves at given frames (``plan``: frame -> kind)."""

    def __init__(self, *args, plan, **kw):
        super().__init__(*args, **kw)
        self.plan = dict(plan)

    def command(self):
        cmd = super().command()
        return [sys.executable, "-c", _CHILD, json.dumps(self.plan)] + cmd[cmd.index("bench-emulator") :]


def _error_line(err: str) -> str:
    """The CLI's one error line (``po4ao: error: ...``, ``po4ao: plant error: ...``)."""
    return next(x for x in err.splitlines() if x.startswith(("po4ao: error:", "po4ao: plant error:")))


def _remove_dm_at(emu: EmulatorProcess, frame: int, done: list) -> threading.Thread:
    """A thread that removes the emulator's DM stream file once its residual stream reached ``frame``."""
    b = load_bench(emu.bench)

    def run():
        s = open_stream(b.port, b.residual, b.directory)
        try:
            t0 = time.monotonic()
            while s.cnt0 < frame and time.monotonic() - t0 < 300:
                time.sleep(0.002)
        finally:
            s.close()
        dm = open_stream(b.port, b.dm, b.directory)
        path = dm.path
        dm.close()
        os.unlink(path)
        done.append(path)

    th = threading.Thread(target=run, daemon=True)
    th.start()
    return th


# ------------------------------------------------------------------------------------------ the fault matrix
# fault -> (what the emulator does at _MID_EPISODE_4, the stream the error line names, words of that line)
_MATRIX = {
    "stall": ("stall", "po4ao_residual", "went silent: no new frame for 1"),
    "nan": ("nan", "po4ao_residual", "non-finite observation in frame cnt0"),
    "inf": ("inf", "po4ao_residual", "non-finite observation in frame cnt0"),
    "out_of_stroke": ("huge", "po4ao_residual", "beyond format.max_abs_residual = 100 in frame cnt0"),
    "dm_removed": (None, "po4ao_dm", "was removed while po4ao was running and did not come back within"),
}


@pytest.mark.parametrize("fault", list(_MATRIX))
def test_a_bench_fault_stops_the_run_safely_and_resume_continues(tmp_path, capsys, fault):
    kind, stream, words = _MATRIX[fault]
    shm = tmp_path / "shm"
    shm.mkdir()
    run = tmp_path / "run"
    emu = FaultEmulator("tiny", directory=shm, plan={_MID_EPISODE_4: kind} if kind else {}, idle_timeout_s=300)
    again = EmulatorProcess("tiny", directory=shm, seed=5, idle_timeout_s=300)  # the bench, restarted
    try:
        emu.start()
        removed: list = []
        if fault == "dm_removed":
            th = _remove_dm_at(emu, _MID_EPISODE_4, removed)
        t0 = time.monotonic()
        rc = main(_small_run(emu.bench, run))
        err = capsys.readouterr().err
        assert rc == 1, err  # a runtime fault is a failure, never "bad input" (2)
        line = _error_line(err)
        assert f"'{stream}'" in line and str(shm) in line and words in line, line
        assert time.monotonic() - t0 < 120
        stopped = next(x for x in err.splitlines() if x.startswith("po4ao stopped after"))
        assert f"'{stream}'" in stopped
        if fault == "dm_removed":
            th.join(10)
            assert removed and not os.path.exists(removed[0])
            # no DM stream to hold the safe state: the line says so (at once, without a second wait)
            assert stopped.endswith(
                "was removed while po4ao was running and did not come back within "
                "streams.timeout_s = 1 s (bench file " + str(emu.bench) + "): the RTC stopped "
                "or re-created it elsewhere): check the DM"
            ), stopped
            assert "could not set the DM to its safe state (StreamNotFound: DM stream 'po4ao_dm'" in stopped
        else:
            assert stopped.endswith("the DM was set to a zero command (safety.dm_on_exit = 'zero')"), stopped
            b = load_bench(emu.bench)
            dm = open_stream(b.port, b.dm, b.directory)
            v, c = dm.read()
            dm.close()
            assert c > 0 and not np.any(v), (c, v)  # the DM stream holds the zero command
        # the old bench killed (at once: its streams stay, the new one's replace them), the new one started
        # while the run directory is checked (an emulator's start and stop are most of this test's time)
        emu.kill()
        again.launch()
        # the episodes before the fault, complete, and a checkpoint of the last one (a removed DM stream is
        # noticed within DM_CHECK_S: at lockstep speed the episode in progress may have finished by then)
        rows = _rows(run)
        episodes = [(0, "warmup"), (1, "warmup"), (2, "po4ao"), (3, "po4ao"), (4, "po4ao")]
        assert [(r["episode"], r["phase"]) for r in rows] == episodes[: 3 if fault != "dm_removed" else len(rows)]
        assert len(rows) in (3, 4), rows
        assert (run / "checkpoint.pt").is_file() and not any(p.name.endswith(".tmp") for p in run.iterdir())
        again.wait_ready()
        assert main(["run", "--resume", str(run), "--json"]) == 0
    finally:
        for e in (emu, again):
            e.kill()
            e.stop()
    rows2 = _rows(run)
    assert rows2[: len(rows)] == rows  # nothing before the fault rewritten; the episodes continue without a gap
    assert [(r["episode"], r["phase"]) for r in rows2] == episodes, rows2
    assert (run / "summary.json").is_file()


def test_streams_recreated_by_the_rtc_during_a_run_the_run_goes_on(tmp_path, capsys):
    """The RTC re-creates its residual, DM and metrics streams (new files, cnt0 from 0) in the middle of
    PO4AO's 2nd episode: po4ao re-opens them and the run finishes (exit 0), no frame lost, none timed out."""
    shm = tmp_path / "shm"
    shm.mkdir()
    run = tmp_path / "run"
    emu = FaultEmulator("tiny", directory=shm, plan={_MID_EPISODE_4: "recreate"}, idle_timeout_s=300)
    try:
        emu.start()
        rc = main(_small_run(emu.bench, run) + ["--json"])
        cap = capsys.readouterr()
        assert rc == 0, cap.err
        assert "fault recreate at frame" in emu.log_text()
        b = load_bench(emu.bench)
        dm = open_stream(b.port, b.dm, b.directory)
        v, c = dm.read()
        dm.close()
    finally:
        emu.kill()
        emu.stop()
    # the re-created DM file got po4ao's commands since (a count from 0) and the zero command at the end
    assert 0 < c < 200 and not np.any(v), c
    rows = _rows(run)
    assert [(r["episode"], r["phase"]) for r in rows] == [(0, "warmup"), (1, "warmup")] + [
        (e, "po4ao") for e in (2, 3, 4)
    ]
    for r in rows:
        assert r.get("dropped_frames", 0) == 0 and r.get("timeouts", 0) == 0 and r.get("torn_frames", 0) == 0, r
    assert rows[3]["episode"] == 3 and json.loads(cap.out.strip().splitlines()[-1])["episodes"] == 5


# ------------------------------------------------------------------------------------------ killed mid-write
# po4ao's writer in a tight loop: frame k holds k in every element (k = the cnt0 it gets)
_WRITER = r"""
import sys
import numpy as np
from po4ao.rtc.stream import open_stream

s = open_stream(sys.argv[1], sys.argv[2], sys.argv[3])
buf = np.empty(s.shape, s.dtype)
print("writing", flush=True)
while True:
    buf.fill(s.cnt0 + 1)
    s.write(buf)
"""


@pytest.mark.parametrize("port,fifo", [("isio", 1), ("dao", 1), ("dao", 3)])
def test_po4ao_killed_mid_write_never_hands_a_reader_half_a_command(port, fifo):
    """A writer (po4ao's ISIO/DAO ``write``) SIGKILLed at random moments, restarted each time, while a reader
    in this process waits on the semaphore and ``cnt0`` as an RTC does: every frame it is handed is whole;
    after each kill the stream holds the last complete frame, or a frame with its write flag set that was
    never announced (cnt0 not moved, or moved with the flag still set: po4ao's read() refuses it, saying
    its writer died mid-write); the restarted writer completes the next frame."""
    d = Path(tempfile.mkdtemp(prefix="po4ao-kill-", dir="/tmp"))  # short: a DAO path fits in 79 bytes
    name = f"kw{os.getpid()}{port}{fifo}"
    n = 1 << 18  # 1 MiB of float32: the copy is most of a write, so kills land mid-write
    kw = {"fifo_size": fifo} if port == "dao" else {}
    s = create_stream(port, name, (n,), np.float32, d, **kw)
    reader = FrameReader(s)
    handed, refused, errors, stop = [], [], [], threading.Event()

    def rtc():  # waits on its semaphore like an RTC, checks each frame it is handed
        buf = np.empty(s.shape, s.dtype)
        while not stop.is_set():
            try:
                f = reader.next(0.2, out=buf)
            except TimeoutError:
                continue
            except StreamError as e:  # cnt0 moved but the flag stayed set: the writer died right there
                refused.append(str(e))
                reader.last_cnt0 = s.cnt0
                continue
            v = f.data.reshape(-1)
            if not (v[0] == f.cnt0 and np.all(v == v[0])):
                errors.append((f.cnt0, float(v.min()), float(v.max())))
            handed.append(f.cnt0)

    th = threading.Thread(target=rtc, daemon=True)
    th.start()
    rng = random.Random(26)
    outcomes = {"complete": 0, "flagged": 0, "mid_write": 0}  # mid_write: some slot's write flag left set
    flags = [k * s._mdsz + s._OFF_WRITE for k in range(fifo)]
    try:
        for k in range(40):
            with reaped(child(_WRITER, port, name, d)) as w:
                assert w.stdout.readline().strip() == "writing", w.stderr.read()
                c0 = s.cnt0
                while s.cnt0 < c0 + 3:  # a few frames written
                    time.sleep(0.0005)
                time.sleep(rng.uniform(0, 0.01))
                w.send_signal(signal.SIGKILL)
                w.wait(10)
            outcomes["mid_write"] += any(s._mm[o] for o in flags)
            if s.writing:  # killed mid-write: the flag says so, and the frame was never posted as new
                outcomes["flagged"] += 1
                with pytest.raises(
                    StreamError,
                    match=rf"'{name}'.*write flag stayed set.*writer died or stopped "
                    r"in the middle of a frame",
                ):
                    s.read(retries=50)
            else:  # the last complete frame
                outcomes["complete"] += 1
                v, c = s.read()
                assert v[0] == c and np.all(v == v[0]), (c, v.min(), v.max())
            if k >= 5 and outcomes["mid_write"] and outcomes["complete"]:
                break
        # a writer started after a kill mid-write completes a frame: readable again
        with reaped(child(_WRITER, port, name, d)) as w:
            assert w.stdout.readline().strip() == "writing"
            c0 = s.cnt0
            while s.cnt0 < c0 + 2:
                time.sleep(0.0005)
            w.kill()
            w.wait(10)
    finally:
        stop.set()
        th.join(5)
        reader.close()
        s.destroy()
        if port == "dao":
            from po4ao.rtc._posix import Libc
            from po4ao.rtc.dao import semaphore_names, stream_path

            sems, log = semaphore_names(stream_path(name, d))
            for sem in sems + [log]:
                Libc().sem_unlink(sem.encode())
        shutil.rmtree(d, ignore_errors=True)
    assert not errors, errors[:5]  # never a half frame handed out
    assert outcomes["mid_write"] >= 1 and outcomes["complete"] >= 1, outcomes  # the kills did land mid-write
    if fifo == 1:  # one slot: the half-written frame is the stream's, flagged
        assert outcomes["flagged"] == outcomes["mid_write"], outcomes
    # else the FIFO's newest complete slot stays the stream's frame (flagged only for a kill between the
    # new slot's cnt0 and its flag being cleared, a few instructions)
    # each once, in order (how many depends on how soon the kills land: a loaded CI machine hands out few)
    assert len(handed) >= 3 and all(np.diff(handed) > 0), (len(handed), handed[:20])
    for msg in refused:
        assert "writer died or stopped in the middle of a frame" in msg or "changed during every copy" in msg, msg


def test_a_writer_that_died_mid_write_is_named_by_read(tmp_path):
    """po4ao's read() of a frame whose write flag stays set (its writer SIGKILLed mid-write): a clear error
    naming the stream, its file and (ISIO's semWritePID) the dead writer's PID."""
    s = IsioStream.create("dead", (1 << 20,), np.float32, tmp_path)
    code = r"""
import sys, numpy as np
from po4ao.rtc.isio import IsioStream
s = IsioStream.open("dead", sys.argv[1])
s.write(np.ones(s.shape, s.dtype))     # a complete frame (posts: its PID in semWritePID)
print("one", flush=True)
sys.stdin.readline()
s._mm[s._OFF_WRITE] = 1                # the start of a write ...
s.data[: s.data.size // 2] = 2         # ... half the frame copied ...
print("half", flush=True)
sys.stdin.readline()                   # ... killed here
"""
    with reaped(child(code, tmp_path, stdin=True)) as w:
        assert w.stdout.readline().strip() == "one", w.stderr.read()
        pid = w.pid
        w.stdin.write("\n")
        w.stdin.flush()
        assert w.stdout.readline().strip() == "half"
        w.kill()
        w.wait(10)
    assert s.writing and s.cnt0 == 1  # never announced: cnt0 is the complete frame's
    with pytest.raises(
        StreamError,
        match=rf"stream 'dead' \({s.path}\): no complete frame: the write flag "
        rf"stayed set for 100 reads .*writer died or stopped in the middle of a "
        rf"frame \(last writer PID {pid}, not running\)",
    ):
        s.read(retries=100)
    s.write(np.full(s.shape, 3, s.dtype))  # the next writer completes a frame
    v, c = s.read()
    assert c == 2 and np.all(v == 3)
    s.destroy()


# ------------------------------------------------------------------------------------------ the plant's checks
@pytest.fixture
def bench(tmp_path):
    """An RTCPlant's two ISIO streams (32 valid actuators) and its bench file (``timeout_s`` 0.3)."""
    shm = tmp_path / "shm"
    shm.mkdir()
    mask = circular_actuator_mask(6)
    res = IsioStream.create("res", (32,), np.float32, shm)
    dm = IsioStream.create("dm", (32,), np.float32, shm)

    def make(**kw):
        return write_bench(
            tmp_path / "bench.toml", residual="res", dm="dm", mask=mask, directory=str(shm), timeout_s=0.3, **kw
        )

    yield res, dm, make, shm
    res.destroy()
    dm.destroy()


def test_an_out_of_stroke_frame_stops_the_plant_naming_stream_cnt0_and_value(bench):
    res, dm, make, shm = bench
    res.write(np.zeros(32, np.float32))
    p = RTCPlant(bench=make())
    assert p.bench.max_abs_residual == 100.0
    p.reset()
    cmd = torch.zeros(1, 6, 6)
    p.write_command(cmd)
    res.write(np.full(32, 99.0, np.float32))  # large but within the default bound: a frame like any
    assert float(p.read_observation().abs().max()) == 99.0
    p.write_command(cmd)
    frame = np.zeros(32, np.float32)
    frame[5] = -2.5e3
    res.write(frame)
    with pytest.raises(
        PipelineError,
        match=rf"residual stream 'res' \({shm}/res.im.shm\): observation beyond "
        r"format.max_abs_residual = 100 in frame cnt0 3 \(-2500 normalised units, "
        r"-2500 in stream units, at actuator \(row \d, column \d\)",
    ):
        p.read_observation()
    p.close()
    # 0 disables the range check; NaN/Inf are refused whatever the bound
    p = RTCPlant(bench=make(max_abs_residual=0))
    assert p.bench.max_abs_residual == 0
    p.reset()
    for value, ok in ((1e30, True), (np.inf, False), (np.nan, False)):
        p.write_command(cmd)
        res.write(np.full(32, value, np.float32))
        if ok:
            assert float(p.read_observation().max()) == np.float32(1e30)
        else:
            with pytest.raises(PipelineError, match=r"'res'.*non-finite observation in frame cnt0 \d+ \((inf|nan) at"):
                p.read_observation()
    p.close()


def test_max_abs_residual_is_in_normalised_units(bench):
    """The bound applies after ``sign * residual_scale``; the message gives both units."""
    res, dm, make, shm = bench
    path = make(max_abs_residual=10.0)
    path.write_text(path.read_text().replace("sign = 1", "sign = -1\nresidual_scale = 0.01"))
    res.write(np.zeros(32, np.float32))
    p = RTCPlant(bench=path)
    p.reset()
    p.write_command(torch.zeros(1, 6, 6))
    res.write(np.full(32, 999.0, np.float32))  # 9.99 normalised: inside
    assert float(p.read_observation().min()) == pytest.approx(-9.99)
    p.write_command(torch.zeros(1, 6, 6))
    res.write(np.full(32, 1500.0, np.float32))  # 15 normalised
    with pytest.raises(PipelineError, match=r"\(-15 normalised units, 1500 in stream units"):
        p.read_observation()
    p.close()


@pytest.mark.parametrize("bad", ["-1", "nan", '"big"', "true"])
def test_max_abs_residual_bad_values_name_the_key(bench, bad):
    path = bench[2]()
    path.write_text(path.read_text().replace("[format]", f"[format]\nmax_abs_residual = {bad}"))
    with pytest.raises(ConfigError) as e:
        load_bench(path)
    assert e.value.key == "format.max_abs_residual" and str(path) in str(e.value)


def test_a_removed_dm_stream_is_noticed_within_the_check_interval(bench):
    """The DM stream file removed: the plant notices at the first write DM_CHECK_S after its last check (not
    after 256 steps), waits streams.timeout_s for it to come back, then raises naming it."""
    res, dm, make, shm = bench
    res.write(np.zeros(32, np.float32))
    p = RTCPlant(bench=make())
    p.reset()
    cmd = torch.zeros(1, 6, 6)
    path = dm.path
    p.write_command(cmd)  # checked: the DM stream is there (the next check DM_CHECK_S later)
    res.write(np.zeros(32, np.float32))
    p.read_observation()
    os.unlink(path)
    p.write_command(cmd)  # within DM_CHECK_S of the last check: the removed file's mapping, not checked
    res.write(np.zeros(32, np.float32))
    p.read_observation()
    time.sleep(DM_CHECK_S * 1.5)
    t0 = time.monotonic()
    with pytest.raises(
        StreamNotFound,
        match=rf"DM stream 'dm' \({path}\) was removed while po4ao was running "
        r"and did not come back within streams.timeout_s = 0.3 s",
    ):
        p.write_command(cmd)
    assert 0.25 < time.monotonic() - t0 < 2
    t0 = time.monotonic()
    with pytest.raises(StreamNotFound, match="DM stream 'dm'"):  # the safe-state command: at once, not written
        p.write_command(cmd)
    assert time.monotonic() - t0 < 0.1
    p.close()


def test_a_dm_stream_that_comes_back_within_the_timeout_is_reopened(bench):
    res, dm, make, shm = bench
    res.write(np.zeros(32, np.float32))
    p = RTCPlant(bench=make())
    p.reset()
    os.unlink(dm.path)
    time.sleep(DM_CHECK_S * 1.5)
    threading.Timer(0.1, lambda: IsioStream.create("dm", (32,), np.float32, shm).close()).start()
    cmd = torch.zeros(1, 6, 6)
    cmd.view(-1)[np.flatnonzero(circular_actuator_mask(6).ravel())] = 0.5
    t0 = time.monotonic()
    p.write_command(cmd)  # waits for the DM stream, maps the new file, writes into it
    assert 0.05 < time.monotonic() - t0 < 0.3
    res.write(np.zeros(32, np.float32))
    p.read_observation()
    p.write_command(cmd)
    with IsioStream.open("dm", shm) as new:
        v, c = new.read()
    assert c == 2 and np.all(v == 0.5)  # po4ao's commands reached the re-created DM stream
    p.close()
