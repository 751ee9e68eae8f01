"""End to end through shared memory: the main job against ``po4ao bench-emulator`` in its own process,
faults through the port (a silent writer, the emulator killed, NaN in the residual, streams re-created),
the latency benchmark ``po4ao bench latency --backend rtc``, the DAO port of the emulator and the selftest."""

from __future__ import annotations

import json
import math
import os
import sys
import threading
import time

import numpy as np
import pytest

from po4ao.cli import main
from po4ao.control.integrator import IntegratorController
from po4ao.geometry import circular_actuator_mask
from po4ao.loop import ControlLoop
from po4ao.pipeline import PipelineError
from po4ao.rtc.bench import write_bench
from po4ao.rtc.emulator import EmulatorProcess
from po4ao.rtc.plant import RTCPlant
from po4ao.rtc.stream import FrameReader, StreamTimeout, create_stream

# the emulator's simulator with a fault at residual frame t (o_t; o_0 is the reset frame), in the child
# process only: "nan" returns o_t full of NaN, "stall" blocks before o_t (the streams stay, nothing more
# is written; SIGTERM then ends it at once)
_FAULTY_CHILD = r"""
import json, signal, sys, time
import torch
from po4ao.sim import system

faults = {int(k): v for k, v in json.loads(sys.argv[1]).items()}
step, n = system.AOSystem.step, [0]


def faulty_step(self, command):
    o = step(self, command)
    n[0] += 1
    kind = faults.get(n[0])
    if kind == "nan":
        print(f"fault nan at frame {n[0]}", file=sys.stderr, flush=True)
        return torch.full_like(o, float("nan"))
    if kind == "stall":
        print(f"fault stall at frame {n[0]}", file=sys.stderr, flush=True)
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
        while True:
            time.sleep(1)
    return o


system.AOSystem.step = faulty_step
from po4ao.cli import main
sys.exit(main(sys.argv[2:]))
"""


class FaultyEmulator(EmulatorProcess):
    """``po4ao bench-emulator`` whose simulator fails at given frames (``faults``: frame -> "nan" | "stall")."""

    def __init__(self, *args, faults, **kw):
        super().__init__(*args, **kw)
        self.faults = dict(faults)

    def command(self):
        cmd = super().command()
        return [sys.executable, "-c", _FAULTY_CHILD, json.dumps(self.faults)] + cmd[cmd.index("bench-emulator") :]


def _last_json(capsys) -> dict:
    return json.loads(capsys.readouterr().out.strip().splitlines()[-1])


def _rows(d):
    return [json.loads(x) for x in (d / "metrics.jsonl").read_text().splitlines()]


# ------------------------------------------------------------------------------------------ PO4AO vs integrator
def test_po4ao_through_shared_memory_beats_the_integrator_on_tiny(tmp_path, capsys):
    """``po4ao run --backend rtc --bench`` against the emulator (tiny, 2 frames delay, quick preset): PO4AO's
    ‖o‖² and its true residual (the emulator's metrics stream) beat the best-gain integrator, as in-process
    (tests/test_job.py: ‖o‖² ratio >= 1.5, true-residual variance ratio >= 1.15)."""
    with EmulatorProcess("tiny", ["loop.extra_delay_frames=1"], seed=3, idle_timeout_s=900) as emu:
        rc = main(
            [
                "run",
                "--backend",
                "rtc",
                "--bench",
                str(emu.bench),
                "--scenario",
                "tiny",
                "--set",
                "loop.extra_delay_frames=1",
                "--quick",
                "--episodes",
                "10",
                "--seed",
                "3",
                "--heldout-frames",
                "0",
                "--out",
                str(tmp_path / "run"),
                "--json",
            ]
        )
        assert rc == 0, emu.log_text()[-2000:]
        s = _last_json(capsys)
    assert s["backend"] == "rtc" and s["turbulence_replayed"] is False
    # the integrator reference ran as its own episodes on the live (continuing) turbulence.  Seed 3 gives
    # ratio 1.886 run after run since frames written before a command are never its measurement (issue 13:
    # before, a stale frame could add one frame of delay at random and the loop diverged); in-process 1.88; ~40 s
    assert s["ratio"] >= 1.4, s
    assert (s["integrator_residual_rms_nm"] / s["po4ao_residual_rms_nm"]) ** 2 >= 1.1, s
    rows = _rows(tmp_path / "run")
    assert [r["phase"] for r in rows] == ["warmup"] * 4 + ["po4ao"] * 10
    assert all(math.isfinite(r["residual_rms_nm"]) for r in rows)  # scored from the metrics stream


def test_a_bench_run_is_labelled_by_its_bench_not_the_scenario(tmp_path, capsys):
    """The logs, summary and figure title of a bench run name the bench file and say the delay is unknown
    (not "gain scan on ghost-like (rtc, ...)", "delay None frames", "rtc (rtc)")."""
    with EmulatorProcess("tiny", seed=1, idle_timeout_s=300) as emu:
        args = [
            a if a != "integrator.gain=0.4" else "integrator.gain=0" for a in _small_run(emu.bench, tmp_path / "run")
        ]
        rc = main(args + ["--set", "integrator.scan_frames=50", "--json"])  # gain 0: the gain scan runs
        assert rc == 0, emu.log_text()[-2000:]
    cap = capsys.readouterr()
    s = json.loads(cap.out.strip().splitlines()[-1])
    name = f"bench {emu.bench.name}"
    assert s["scenario"] == name and s["backend"] == "rtc" and s["total_delay_frames"] is None
    assert f"gain scan on {name} (rtc, 50 frames per gain)" in cap.err and "ghost-like" not in cap.err
    md = (tmp_path / "run" / "summary.md").read_text()
    assert md.startswith(f"# PO4AO vs best-gain integrator: {name} (rtc)")
    assert "Total delay unknown (po4ao rtc check measures it)" in md and "None frames" not in md


# ------------------------------------------------------------------------------------------ faults, main job
_SMALL = ["integrator.gain=0.4"]  # on the tiny preset; a given gain: no scan
# frames the job consumes before PO4AO's 2nd episode: integrator reference 5 x 60, warm-up 2 x 60, PO4AO 1 x 60
_MID_EPISODE_4 = 5 * 60 + 2 * 60 + 60 + 30


def _small_run(bench, out) -> list[str]:
    args = [
        "run",
        "--backend",
        "rtc",
        "--bench",
        str(bench),
        "--scenario",
        "tiny",
        "--preset",
        "tiny",
        "--heldout-frames",
        "0",
        "--checkpoint-every",
        "1",
        "--seed",
        "1",
        "--out",
        str(out),
    ]
    for o in _SMALL:
        args += ["--set", o]
    return args


def _snapshot(run) -> dict:
    return {p.name: p.read_bytes() for p in run.iterdir() if p.is_file()}


@pytest.mark.parametrize("fault", ["silent", "killed", "nan"])
def test_a_fault_mid_episode_stops_the_job_cleanly_and_the_run_resumes(tmp_path, capsys, fault):
    """The writer goes silent / the emulator is killed / a residual frame is NaN in the middle of PO4AO's
    4th episode: the job stops with a message naming the stream and how long it was silent (or the
    non-finite frame), every file of the run directory is intact, and ``--resume`` against a restarted
    bench finishes the run from the last checkpoint."""
    shm = tmp_path / "shm"
    shm.mkdir()
    run = tmp_path / "run"
    kind = "nan" if fault == "nan" else "stall"
    emu = FaultyEmulator("tiny", directory=shm, faults={_MID_EPISODE_4: kind}, idle_timeout_s=300)
    try:
        emu.start()
        if fault == "killed":  # kill the emulator once it is mid-episode (stalled at the fault frame)
            import threading

            def killer():
                t0 = time.monotonic()
                while "fault stall" not in emu.log_text() and time.monotonic() - t0 < 300:
                    time.sleep(0.02)
                emu.kill()

            threading.Thread(target=killer, daemon=True).start()
        t0 = time.monotonic()
        rc = main(_small_run(emu.bench, run))
        err = capsys.readouterr().err
        # a failure while running (1): NaN, or a silent stream (a StreamTimeout, reported as a failure, not bad input)
        assert rc == 1, err
        if fault == "nan":  # the plant refuses the frame, naming the stream (before the loop's own check)
            assert "'po4ao_residual'" in err and "non-finite observation in frame cnt0" in err, err
            assert "the loop stopped" in err, err
        else:
            line = next(x for x in err.splitlines() if x.startswith("po4ao: error"))
            assert "'po4ao_residual'" in line and str(shm) in line and "went silent: no new frame for 1" in line, line
            assert time.monotonic() - t0 < 300
        if fault == "killed":
            assert not emu.alive
    finally:
        emu.stop()
    # the run directory: the episodes before the fault, complete, and a checkpoint of the last one
    rows = _rows(run)
    assert [r["phase"] for r in rows] == ["warmup", "warmup", "po4ao"], rows
    files = _snapshot(run)
    assert {"config.toml", "metrics.jsonl", "checkpoint.pt", "integrator.json"} <= set(files)
    assert not any(n.endswith(".tmp") for n in files), sorted(files)
    # a new bench (new streams under the same names): the run continues from its checkpoint
    with EmulatorProcess("tiny", directory=shm, seed=5, idle_timeout_s=300):
        assert main(["run", "--resume", str(run), "--json"]) == 0
        s = _last_json(capsys)
    rows2 = _rows(run)
    assert [r["phase"] for r in rows2] == ["warmup", "warmup", "po4ao", "po4ao", "po4ao"]
    assert rows2[:3] == rows  # nothing before the fault was rewritten
    assert s["episodes"] == 5 and (run / "summary.json").is_file()
    assert (run / "integrator.json").read_bytes() == files["integrator.json"]  # the reference was kept


# ------------------------------------------------------------------------------------------ faults, the plant
def test_nan_in_the_residual_stops_the_loop_at_that_frame(tmp_path):
    with FaultyEmulator("tiny", faults={7: "nan"}) as emu:
        p = RTCPlant(bench=emu.bench)
        loop = ControlLoop(p)
        loop.reset(None)
        # o_7 is the stream's frame cnt0 8 (o_0 is cnt0 1); the plant refuses it: the loop's frame 7 never ran
        with pytest.raises(
            PipelineError,
            match=r"'po4ao_residual'.*non-finite observation in frame cnt0 8 \(nan at "
            r"actuator .*the loop stopped",
        ):
            loop.run(IntegratorController(0.4), 20)
        assert loop.t == 6 and p.stats.torn == 0
        p.close()


def test_writer_that_stops_names_the_stream_and_the_silence(tmp_path):
    with FaultyEmulator("tiny", faults={5: "stall"}) as emu:
        p = RTCPlant(bench=emu.bench)
        p.bench.timeout_s = 0.4
        loop = ControlLoop(p)
        loop.reset(None)
        t0 = time.monotonic()
        with pytest.raises(
            StreamTimeout,
            match=r"'po4ao_residual'.*went silent: no new frame for 0\.4.* s "
            r"\(last cnt0 5, writer PID \d+\)",
        ):
            loop.run(IntegratorController(0.4), 20)
        assert time.monotonic() - t0 < 5 and loop.t == 4 and p.reader.stats.timeouts == 1
        p.close()


@pytest.mark.parametrize("port", ["isio", "dao"])
def test_streams_recreated_by_the_rtc_mid_episode(tmp_path, port):
    """The RTC re-creates its residual and DM streams (cnt0 from 0) at frame 30 of a closed loop: ISIO as new
    files under the same names, which the plant re-opens; DAO in place (same file, as daoBase does); either
    way the loop goes on, no frame lost, none twice."""
    import tempfile
    from pathlib import Path

    shm = Path(tempfile.mkdtemp(prefix="po4ao-", dir="/tmp"))  # short: a DAO stream's path fits in 79 bytes
    mask = circular_actuator_mask(6)
    nv = int(mask.sum())
    first = int(np.flatnonzero(mask.ravel())[0])
    pre = f"rc{os.getpid()}"  # DAO semaphores are named after the streams

    def make():
        return (
            create_stream(port, f"{pre}_res", (nv,), np.float32, shm),
            create_stream(port, f"{pre}_dm", (nv,), np.float32, shm),
        )

    res, dm = make()
    bench = write_bench(
        tmp_path / "bench.toml",
        residual=f"{pre}_res",
        dm=f"{pre}_dm",
        mask=mask,
        directory=str(shm),
        port=port,
        timeout_s=5.0,
    )
    res.write(np.zeros(nv, np.float32))  # o_0
    reader = FrameReader(dm)
    errors = []

    def rtc(res, dm, reader):  # lockstep: o_t = t / 100 on every actuator, after command t - 1
        try:
            for t in range(1, 81):
                reader.next(10.0)
                if t == 30:
                    old = (res, dm)
                    res, dm = make()
                    reader = FrameReader(dm)
                    for s in old:
                        s.close()
                res.write(np.full(nv, t / 100, np.float32))
        except Exception as e:  # reported by the test
            errors.append(e)
        finally:
            for s in (res, dm):
                s.destroy()

    th = threading.Thread(target=rtc, args=(res, dm, reader), daemon=True)
    p = RTCPlant(bench=bench)
    th.start()
    seen = []
    loop = ControlLoop(p)
    loop.reset(None)
    loop.run(IntegratorController(0.1), 80, frame_hook=lambda t, o: seen.append(round(float(o.view(-1)[first]) * 100)))
    th.join(20)
    assert not errors, errors
    assert seen == list(range(1, 81))  # every frame once, in order, across the re-creation
    st = p.reader.stats
    if port == "isio":  # a new file, as the C library makes it: the reader re-opens it
        assert (st.relinked, st.dropped, st.out_of_order, st.timeouts) == (1, 0, 0, 0)
    else:  # daoBase rewrites a stream of the same layout in place (same inode): its counter restarts; the
        # reader sees either the new creation time first (a re-open) or the counter going back (out of order)
        assert (st.relinked + st.out_of_order, st.dropped, st.timeouts) == (1, 0, 0), st
    assert p.last_cnt0 == 80 - 30 + 1  # the new residual stream's counter
    # frames 31..80 answer commands written to the new DM stream: the plant re-opened it too
    p.close()
    import shutil

    shutil.rmtree(shm, ignore_errors=True)


# ------------------------------------------------------------------------------------------ relative paths
def test_write_bench_makes_a_relative_stream_directory_absolute(tmp_path, monkeypatch):
    from po4ao.rtc.bench import load_bench

    monkeypatch.chdir(tmp_path)
    mask = circular_actuator_mask(6)
    write_bench("D/bench.toml", residual="r", dm="d", mask=mask, directory="D")
    assert load_bench(tmp_path / "D" / "bench.toml").directory == str(tmp_path / "D")  # not D/D
    write_bench("E/bench.toml", residual="r", dm="d", mask=mask, directory="/milk/shm")
    assert load_bench("E/bench.toml").directory == "/milk/shm"


def test_bench_emulator_with_a_relative_dir_writes_a_bench_file_its_readers_follow(tmp_path):
    """``po4ao bench-emulator --dir D --write-bench D/bench.toml`` (D relative): the plant, from another
    current directory, finds the streams in D, not in D/D."""
    import subprocess
    from pathlib import Path

    from po4ao.rtc.isio import IsioStream

    src = str(Path(__file__).resolve().parents[1] / "src")
    env = dict(os.environ, PYTHONPATH=src + os.pathsep + os.environ.get("PYTHONPATH", ""))
    (tmp_path / "D").mkdir()
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "po4ao.cli",
            "bench-emulator",
            "--scenario",
            "tiny",
            "--dir",
            "D",
            "--write-bench",
            "D/bench.toml",
            "--idle-timeout",
            "20",
            "--prefix",
            "rel",
        ],
        cwd=tmp_path,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    bench = tmp_path / "D" / "bench.toml"
    try:
        t0 = time.monotonic()
        while not bench.exists():
            assert proc.poll() is None, proc.stderr.read()
            assert time.monotonic() - t0 < 60, "emulator did not start"
            time.sleep(0.02)
        with IsioStream.open("rel_residual", tmp_path / "D") as s:
            while s.cnt0 < 1:
                assert time.monotonic() - t0 < 60, "emulator wrote no frame"
                time.sleep(0.02)
        with RTCPlant(bench=bench) as p:
            assert p.residual.path.startswith(str(tmp_path / "D" / "rel_residual"))
            o = p.reset(None)
            assert p.step(o * 0).shape == o.shape
    finally:
        proc.terminate()
        proc.wait(10)


# ------------------------------------------------------------------------------------------ the DAO port
def test_selftest_over_dao_streams(capsys):
    rc = main(["rtc", "selftest", "--frames", "300", "--port", "dao", "--json"])
    out = _last_json(capsys)
    assert rc == 0
    assert (out["port"], out["frames"], out["lost"], out["torn"], out["out_of_order"], out["bit_identical"]) == (
        "dao",
        300,
        0,
        0,
        0,
        True,
    )


def test_rtc_check_against_a_dao_emulator(capsys):
    with EmulatorProcess("tiny", port="dao") as emu:
        assert 'port = "dao"' in emu.bench.read_text()
        assert main(["rtc", "check", "--bench", str(emu.bench), "--cycles", "8", "--json"]) == 0
        rep = _last_json(capsys)["report"]
        assert rep["sign"] == 1 and rep["delay_frames"] == 1 and rep["orientation"] == "ok"


# ------------------------------------------------------------------------------------------ latency
def test_bench_latency_rtc_against_the_emulator(tmp_path, capsys):
    md = tmp_path / "lat.md"
    assert (
        main(
            [
                "bench",
                "latency",
                "--backend",
                "rtc",
                "--scenario",
                "tiny",
                "--frames",
                "200",
                "--history",
                "2",
                "--filters",
                "8",
                "--markdown",
                str(md),
                "--json",
            ]
        )
        == 0
    )
    out = _last_json(capsys)
    assert out["backend"] == "rtc" and out["emulator"] and out["port"] == "isio"
    assert [(r["controller"], r["history"]) for r in out["rows_shm"]] == [("integrator", None), ("cnn", 2)]
    assert [(r["controller"], r["history"]) for r in out["rows_inprocess"]] == [("integrator", None), ("cnn", 2)]
    assert out["streams"]["dropped"] == 0 and out["streams"]["torn"] == 0
    for r in out["rows_shm"]:
        # one first command per episode has no end to end (the episode boundary); 200 frames = 1 episode
        assert r["frames"] == 200 and r["e2e_frames"] == 199
        assert 0 < r["read_p50_us"] and 0 < r["write_p50_us"] and 0 < r["inference_p50_us"]
        # the end to end contains every stage of the critical path
        assert r["mean_us"] >= r["read_us"] + r["write_us"] + r["inference_us"]
        assert r["p50_us"] <= r["p99_us"] <= r["max_us"] and r["jitter_us"] > 0
    text = md.read_text()
    assert "| integrator | - | shm |" in text and "| cnn | 2 | in-process |" in text
    assert "load" in text
