"""Nothing lost, nothing silent: run directories, interrupts, safe loading, clear errors (issue 10)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from po4ao.config import ConfigError
from po4ao.jobs.main import RunConfig, RunSpec, run_job
from po4ao.learning.config import get_preset
from po4ao.pipeline import PipelineError
from po4ao.pipeline_check import check_pipeline
from po4ao.runs import CheckpointError, RunDir, RunDirError, atomic_torch_save, load_checkpoint_file
from po4ao.sim import AOSystem, get_scenario

QUIET = dict(progress=False, log=lambda m: None)
SMALL = [
    "rl.warmup_episodes=2",
    "replay.warmup_buffer_episodes=2",
    "rl.episode_length=60",
    "mdp.n_history=2",
    "nn.filters=8",
    "nn.ensemble_size=2",
    "training.batch_size=8",
    "training.warmup_dynamics_steps=10",
    "training.warmup_policy_steps=5",
    "training.dynamics_steps=3",
    "training.policy_steps=2",
    "integrator.scan_frames=100",
]
CLI_SMALL = [a for kv in SMALL for a in ("--set", kv)]


def _interruptible():
    """In the child: SIGINT as a terminal's Ctrl-C delivers it, even when the test runner was started in the
    background (a shell starts background jobs with SIGINT ignored, and Python then keeps it ignored)."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _cfg(episodes=2, seed=0, extra=(), **po):
    over = [f"rl.episodes={episodes}"] + [f"{k}={v}" for k, v in po.items()]
    return RunConfig(
        run=RunSpec(scenario="tiny", seed=seed, checkpoint_every=1),
        po4ao=get_preset("tiny", over),
        scenario=get_scenario("tiny", ["loop.extra_delay_frames=1", *extra]),
    )


def po4ao(*args, timeout=180, **kw):
    env = dict(os.environ, OMP_NUM_THREADS="1")
    return subprocess.run(
        [sys.executable, "-m", "po4ao.cli", *map(str, args)],
        capture_output=True,
        text=True,
        timeout=timeout,
        env=env,
        **kw,
    )


def one_clear_line(p, code=2, *needles):
    assert p.returncode == code, (p.returncode, p.stderr[-2000:])
    assert "Traceback" not in p.stderr, p.stderr[-3000:]
    err = [ln for ln in p.stderr.splitlines() if ln.startswith("po4ao")]
    assert err, p.stderr[-2000:]
    for n in needles:
        assert n in p.stderr, (n, p.stderr[-2000:])


def _snapshot(d: Path) -> dict:
    return {f.name: f.read_bytes() for f in sorted(d.iterdir()) if f.is_file() and f.name != ".lock"}


# ------------------------------------------------------------------ data loss, wrong results
def test_a_run_directory_is_never_overwritten_silently(tmp_path):
    run_job(_cfg(episodes=1), tmp_path / "r", **QUIET)
    before = _snapshot(tmp_path / "r")
    with pytest.raises(RunDirError, match="already holds a run.*--resume.*--overwrite"):
        run_job(_cfg(episodes=1, seed=1), tmp_path / "r", **QUIET)
    assert _snapshot(tmp_path / "r") == before
    s = run_job(_cfg(episodes=1, seed=1), tmp_path / "r", overwrite=True, **QUIET)
    assert s["seed"] == 1


def test_the_integrator_reference_is_keyed_on_what_it_depends_on(tmp_path):
    """A cached integrator.json of another seed or wind is never reused (it gave ratio 0.21 for 1.69)."""
    run_job(_cfg(episodes=1), tmp_path / "r", **QUIET)
    ref0 = json.loads((tmp_path / "r" / "integrator.json").read_text())
    cfg = _cfg(episodes=1, seed=5, extra=["atmosphere.wind_scale=0.5"], **{"integrator.gain": ref0["gain"]})
    (tmp_path / "r" / "checkpoint.pt").unlink()
    (tmp_path / "r" / "metrics.jsonl").unlink()
    run_job(cfg, tmp_path / "r", overwrite=True, **QUIET)
    ref1 = json.loads((tmp_path / "r" / "integrator.json").read_text())
    assert ref1["key"] != ref0["key"] and ref1["mean_obs_sq"] != ref0["mean_obs_sq"]


def test_config_file_applies_every_section(tmp_path):
    run_job(_cfg(episodes=1), tmp_path / "a", **QUIET)
    text = (tmp_path / "a" / "config.toml").read_text()
    text = text.replace("seed = 0", "seed = 4").replace("wind_scale = 1.0", "wind_scale = 0.5")
    (tmp_path / "edited.toml").write_text(text)
    p = po4ao("run", "--config", tmp_path / "edited.toml", "--out", tmp_path / "b", "--json")
    assert p.returncode == 0, p.stderr[-2000:]
    s = json.loads(p.stdout.strip().splitlines()[-1])
    assert s["seed"] == 4 and s["scenario"] == "tiny"
    saved = (tmp_path / "b" / "config.toml").read_text()
    assert "seed = 4" in saved and "wind_scale = 0.5" in saved


@pytest.mark.parametrize(
    "args,needles",
    [
        (["--checkpoint-every", "0"], ["--checkpoint-every"]),
        (["--checkpoint-every", "-3"], ["--checkpoint-every"]),
        (["--threads", "-1"], ["--threads"]),
        (["--seed", "100000000000000000000"], ["--seed"]),
        (["--seed", "1e20"], ["--seed"]),
        (["--episodes", "-1"], ["--episodes"]),
        (["--device", "cuda"], ["device.inference", "CUDA"]),
        (["--set", "integrator.gain=nan"], ["integrator.gain"]),
        (["--set", "no_section.key=1"], ["no_section"]),
        (["--backend", "no_such_module:Plant"], ["no_such_module"]),
        (["--config", "/"], ["directory"]),
        (["--preset", "cpu", "--config", "x.toml"], ["--config"]),
    ],
)
def test_bad_run_arguments_are_one_clear_line(tmp_path, args, needles):
    p = po4ao("run", "--scenario", "tiny", "--out", tmp_path / "r", *CLI_SMALL, *args)
    assert p.returncode == 2, (p.returncode, p.stderr[-2000:])
    assert "Traceback" not in p.stderr, p.stderr[-3000:]
    for n in needles:
        assert n in p.stderr, (n, p.stderr[-1500:])
    assert not (tmp_path / "r" / "checkpoint.pt").exists()


@pytest.mark.parametrize(
    "args,code,needles",
    [
        (["--gain", "-1"], 2, ["--gain"]),
        (["--gain", "nan"], 2, ["--gain"]),
        (["--leak", "0"], 2, ["--leak"]),
        (["--frames", str(2**63)], 2, ["--frames"]),
        (["--frames", "1e12"], 2, ["--frames"]),
        (["--frames", "0"], 2, ["--frames"]),
        (["--tune-gain", "--extra-delay", "100", "--scan-frames", "200"], 1, ["no gain", "closes"]),
    ],
)
def test_bad_integrator_arguments_are_one_clear_line(args, code, needles):
    p = po4ao("integrator", "--scenario", "tiny", "--frames", "50", *args)
    assert p.returncode == code, (p.returncode, p.stderr[-2000:])
    assert "Traceback" not in p.stderr
    for n in needles:
        assert n in p.stderr, (n, p.stderr[-1500:])


def test_a_diverged_integrator_is_reported_as_such_never_as_a_baseline(tmp_path):
    p = po4ao("integrator", "--scenario", "tiny", "--frames", "300", "--gain", "1e9", "--json")
    assert p.returncode == 0 and "did not close" in p.stderr
    assert json.loads(p.stdout.strip().splitlines()[-1])["loop_closed"] is False
    with pytest.raises(RuntimeError, match="does not close the loop"):
        run_job(_cfg(episodes=1, **{"integrator.gain": 1e9}), tmp_path / "r", **QUIET)
    assert not (tmp_path / "r" / "checkpoint.pt").exists()


def test_resume_below_the_episodes_done_changes_nothing(tmp_path):
    run_job(_cfg(episodes=3), tmp_path / "r", **QUIET)
    before = _snapshot(tmp_path / "r")
    with pytest.raises(ConfigError, match="rl.episodes.*nothing was changed"):
        run_job(_cfg(episodes=1), tmp_path / "r", resume=True, **QUIET)
    assert _snapshot(tmp_path / "r") == before


def test_resume_refuses_what_it_cannot_honour(tmp_path):
    run_job(_cfg(episodes=1), tmp_path / "r", **QUIET)
    for flag in (["--seed", "3"], ["--scenario", "ghost-like"], ["--set", "atmosphere.wind_scale=2.0"]):
        p = po4ao("run", "--resume", tmp_path / "r", *flag)
        one_clear_line(p, 2, flag[0], "--resume")


def test_two_processes_on_one_run_directory(tmp_path):
    run_job(_cfg(episodes=1), tmp_path / "r", **QUIET)
    holder = RunDir(tmp_path / "r", create=False)
    holder.lock("a test holding it")
    try:
        with pytest.raises(RunDirError, match=f"in use by PID {os.getpid()}.*a test holding it"):
            run_job(_cfg(episodes=2), tmp_path / "r", resume=True, **QUIET)
        p = po4ao("run", "--resume", tmp_path / "r", "--episodes", "2")
        one_clear_line(p, 2, "in use by PID")
    finally:
        holder.unlock()
    run_job(_cfg(episodes=2), tmp_path / "r", resume=True, **QUIET)  # free again
    rows = (tmp_path / "r" / "metrics.jsonl").read_text().splitlines()
    assert [json.loads(r)["episode"] for r in rows] == [0, 1, 2, 3]  # no duplicated rows


def test_a_torn_last_metrics_line_does_not_block_resume(tmp_path):
    run_job(_cfg(episodes=1), tmp_path / "r", **QUIET)
    with open(tmp_path / "r" / "metrics.jsonl", "a") as f:
        f.write('{"episode": 3, "phase": "po4a')  # a crash in the middle of an append
    s = run_job(_cfg(episodes=2), tmp_path / "r", resume=True, **QUIET)
    assert s["episodes"] == 4
    rows = [json.loads(x) for x in (tmp_path / "r" / "metrics.jsonl").read_text().splitlines()]
    assert [r["episode"] for r in rows] == [0, 1, 2, 3]
    (tmp_path / "r" / "metrics.jsonl").write_text('{"episode": 0}\nnot json\n{"episode": 2}\n')
    with pytest.raises(CheckpointError, match="metrics.jsonl: line 2"):
        RunDir(tmp_path / "r", create=False).read_metrics(tolerate_torn_tail=True)


# ------------------------------------------------------------------------------- security
class _Evil:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def test_a_crafted_checkpoint_runs_no_code(tmp_path):
    marker = tmp_path / "pwned"
    run_job(_cfg(episodes=1), tmp_path / "r", **QUIET)
    torch.save({"version": 2, "payload": _Evil(marker)}, tmp_path / "r" / "checkpoint.pt")
    with pytest.raises(CheckpointError, match="unsafe"):
        load_checkpoint_file(tmp_path / "r" / "checkpoint.pt")
    for args in (
        ["run", "--resume", tmp_path / "r"],
        ["export-onnx", tmp_path / "r"],
        ["run", "--scenario", "tiny", "--pretrained", tmp_path / "r", "--out", tmp_path / "p", *CLI_SMALL],
    ):
        p = po4ao(*args)
        one_clear_line(p, 2, "unsafe")
    assert not marker.exists()


# ------------------------------------------------------------------- checkpoints, messages
def test_checkpoint_problems_are_named(tmp_path):
    run_job(_cfg(episodes=1), tmp_path / "r", **QUIET)
    ck = tmp_path / "r" / "checkpoint.pt"
    good = torch.load(ck, weights_only=True)
    bad = dict(good)
    del bad["loop"]
    torch.save(bad, ck)
    with pytest.raises(CheckpointError, match="'loop'"):
        run_job(_cfg(episodes=2), tmp_path / "r", resume=True, **QUIET)
    nan = {
        **good,
        "trainer": {**good["trainer"], "policy": {k: v.clone() for k, v in good["trainer"]["policy"].items()}},
    }
    nan["trainer"]["policy"]["conv1.weight"].fill_(float("nan"))
    torch.save(nan, ck)
    with pytest.raises(CheckpointError, match="non-finite.*conv1.weight"):
        run_job(_cfg(episodes=2), tmp_path / "r", resume=True, **QUIET)
    torch.save(good, ck)
    other = _cfg(episodes=1, extra=["loop.extra_delay_frames=2"])
    with pytest.raises(CheckpointError, match="plant_delay_frames: checkpoint 2 vs run 3"):
        run_job(other, tmp_path / "p", pretrained=tmp_path / "r", **QUIET)
    (tmp_path / "r" / "config.toml").write_bytes(b"\xff\xfe not utf-8")
    p = po4ao("run", "--resume", tmp_path / "r")
    one_clear_line(p, 2, "config.toml", "UTF-8")


def test_mistyped_paths_are_errors_not_new_directories(tmp_path):
    for args in (
        ["run", "--resume", tmp_path / "nope"],
        ["export-onnx", tmp_path / "nope2"],
        ["run", "--scenario", "tiny", "--pretrained", tmp_path / "nope3", "--out", tmp_path / "o", *CLI_SMALL],
    ):
        p = po4ao(*args)
        one_clear_line(p, 2)
    assert not any((tmp_path / n).exists() for n in ("nope", "nope2", "nope3"))
    (tmp_path / "afile").write_text("x")
    one_clear_line(po4ao("run", "--scenario", "tiny", "--out", tmp_path / "afile", *CLI_SMALL), 2, "not a directory")


def test_temporaries_are_cleaned_and_files_follow_the_umask(tmp_path):
    run_job(_cfg(episodes=1), tmp_path / "r", **QUIET)
    stale = tmp_path / "r" / ".checkpoint.pt.abc123.tmp"
    stale.write_bytes(b"half a checkpoint")
    run_job(_cfg(episodes=2), tmp_path / "r", resume=True, **QUIET)
    assert not stale.exists()
    old = os.umask(0o022)
    try:
        atomic_torch_save({"a": torch.zeros(1)}, tmp_path / "m.pt")
    finally:
        os.umask(old)
    assert (tmp_path / "m.pt").stat().st_mode & 0o777 == 0o644


# ------------------------------------------------------------------------ faults
_KILL_WRITER = """
import sys, torch
from po4ao.runs import atomic_torch_save
i = 0
while True:
    i += 1
    atomic_torch_save({"i": i, "x": torch.full((4_000_000,), float(i))}, sys.argv[1])
    print(i, flush=True)
"""


def test_sigkill_during_a_checkpoint_write_leaves_the_previous_one(tmp_path):
    path = tmp_path / "checkpoint.pt"
    p = subprocess.Popen([sys.executable, "-c", _KILL_WRITER, str(path)], stdout=subprocess.PIPE, text=True)
    try:
        assert p.stdout.readline().strip() == "1"  # one complete file on disk
        time.sleep(0.15)  # somewhere inside a later write
    finally:
        p.kill()
        p.wait()
    d = load_checkpoint_file(path)
    assert d["i"] >= 1 and float(d["x"][0]) == d["i"] and float(d["x"][-1]) == d["i"]  # complete, not torn
    RunDir(tmp_path, create=False).clean_temporaries()
    assert not list(tmp_path.glob(".*.tmp"))


_FULL_DISK = """
import resource, signal, sys, torch
from po4ao.runs import atomic_torch_save
atomic_torch_save({"good": torch.zeros(10)}, sys.argv[1])
signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
resource.setrlimit(resource.RLIMIT_FSIZE, (200_000, 200_000))  # a disk that fills up
try:
    atomic_torch_save({"big": torch.zeros(1_000_000)}, sys.argv[1])
except OSError as e:
    print("OSError", e)
"""


def test_a_full_disk_during_a_checkpoint_write(tmp_path):
    path = tmp_path / "checkpoint.pt"
    p = subprocess.run([sys.executable, "-c", _FULL_DISK, str(path)], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    assert p.stdout.startswith("OSError") and "checkpoint.pt" in p.stdout and "intact" in p.stdout
    assert f"no space left on device writing {path}" in p.stdout, p.stdout  # not torch's internal text
    assert "inline_container" not in p.stdout and "enforce fail" not in p.stdout, p.stdout
    assert torch.equal(load_checkpoint_file(path)["good"], torch.zeros(10))
    assert not list(tmp_path.glob(".*.tmp"))


def _interrupt(tmp_path, wait_for: str, extra=(), name="r"):
    """Start a tiny run, send SIGINT once ``wait_for`` appears on stderr; return (returncode, stderr)."""
    out = tmp_path / name
    cmd = [
        sys.executable,
        "-m",
        "po4ao.cli",
        "run",
        "--scenario",
        "tiny",
        "--extra-delay",
        "1",
        "--out",
        str(out),
        "--checkpoint-every",
        "50",
        *CLI_SMALL,
        *extra,
    ]
    env = dict(os.environ, OMP_NUM_THREADS="1")
    p = subprocess.Popen(
        cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, preexec_fn=_interruptible
    )
    seen = []
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            line = p.stderr.readline()
            if not line:
                break
            seen.append(line)
            if wait_for in line:
                p.send_signal(signal.SIGINT)
                break
        _, err = p.communicate(timeout=120)
    finally:
        if p.poll() is None:
            p.kill()
    return p.returncode, "".join(seen) + err, out


@pytest.mark.parametrize("mode", ["sync", "thread"])
@pytest.mark.parametrize(
    "phase,wait_for,extra",
    [
        ("gain scan", "gain scan on", ["--set", "integrator.scan_frames=20000"]),
        ("integrator reference", "best integrator gain", ["--episodes", "3000"]),
        ("warm-up", "episode 1/", ["--episodes", "3"]),
        ("po4ao", "episode 3/", ["--episodes", "40"]),
    ],
)
def test_ctrl_c_in_every_phase_leaves_a_resumable_directory(tmp_path, mode, phase, wait_for, extra):
    if mode == "thread" and phase in ("gain scan", "integrator reference"):
        pytest.skip("the training mode plays no part before PO4AO starts")
    code, err, out = _interrupt(tmp_path, wait_for, [*extra, "--parallel", mode])
    assert code == 130, err[-3000:]
    assert "Traceback" not in err
    if phase == "gain scan" and "before this run wrote anything" in err:
        # the interrupt came before the first plant was built: the directory is as it was (no run to resume)
        assert not (out / "config.toml").exists()
        return
    assert "resume" in err
    assert (out / "config.toml").is_file()
    n_rows = len((out / "metrics.jsonl").read_text().splitlines()) if (out / "metrics.jsonl").exists() else 0
    if phase in ("warm-up", "po4ao"):
        ck = load_checkpoint_file(out / "checkpoint.pt")
        assert ck["episode"] == n_rows >= 1  # the episode in progress was finished and checkpointed
    p = po4ao(
        "run",
        "--resume",
        out,
        "--episodes",
        "1" if phase != "po4ao" else str(max(1, n_rows - 1)),
        "--json",
        timeout=300,
    )
    assert p.returncode == 0, p.stderr[-3000:]
    s = json.loads(p.stdout.strip().splitlines()[-1])
    rows = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r["episode"] for r in rows] == list(range(len(rows))) and s["episodes"] == len(rows)


def _ignore_sigint():
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def test_a_run_started_with_sigint_ignored_keeps_it_ignored(tmp_path):
    """``nohup po4ao run ... &`` starts the run with SIGINT ignored: a SIGINT during training neither stops
    it after the episode nor aborts it; the run ends normally."""
    out = tmp_path / "r"
    cmd = [
        sys.executable,
        "-m",
        "po4ao.cli",
        "run",
        "--scenario",
        "tiny",
        "--extra-delay",
        "1",
        "--out",
        str(out),
        "--heldout-frames",
        "0",
        *CLI_SMALL,
        "--episodes",
        "2",
    ]
    p = subprocess.Popen(
        cmd,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=dict(os.environ, OMP_NUM_THREADS="1"),
        preexec_fn=_ignore_sigint,
    )
    seen, sent = [], 0
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            line = p.stderr.readline()
            if not line:
                break
            seen.append(line)
            if "episode 1/" in line or "episode 2/" in line:  # in the warm-up, twice (the second one would abort)
                p.send_signal(signal.SIGINT)
                sent += 1
                if sent == 2:
                    break
        _, err = p.communicate(timeout=120)
    finally:
        if p.poll() is None:
            p.kill()
    err = "".join(seen) + err
    assert sent == 2, err[-2000:]
    assert p.returncode == 0, err[-3000:]
    assert "stopping after this episode" not in err and "interrupted" not in err, err[-2000:]
    rows = (out / "metrics.jsonl").read_text().splitlines()
    assert len(rows) == 4 and (out / "summary.json").is_file()  # 2 warm-up + 2 PO4AO episodes, all of them


# ---------------------------------------------------------------- plants: NaN, exceptions
class _NaNAfter:
    """The tiny simulator, returning NaN from frame ``n`` on."""

    def __init__(self, n):
        self.p = AOSystem(get_scenario("tiny"))
        self.grid, self.batch, self.n, self.t = self.p.grid, 1, n, 0

    def reset(self, seed=0):
        self.t = 0
        return self.p.reset(seed)

    def step(self, v):
        self.t += 1
        o = self.p.step(v)
        return o * float("nan") if self.t >= self.n else o


def test_nan_from_the_plant_stops_the_loop_at_once():
    from po4ao.control.integrator import IntegratorController
    from po4ao.loop import ControlLoop

    loop = ControlLoop(_NaNAfter(50))
    loop.reset(0)
    with pytest.raises(PipelineError, match="non-finite observation at frame 50"):
        loop.run(IntegratorController(0.4), 500)
    assert loop.t == 50
    with pytest.raises(PipelineError, match="step"):
        check_pipeline(_NaNAfter(30))  # after the 5 plain steps: caught by the push


def test_check_pipeline_wraps_plant_exceptions_and_warns_on_an_ignored_seed():
    class Raises(_NaNAfter):
        def step(self, v):
            raise ZeroDivisionError("inside the plant")

    with pytest.raises(PipelineError, match="raised ZeroDivisionError.*inside the plant"):
        check_pipeline(Raises(10**9))

    class IgnoresSeed(_NaNAfter):
        def reset(self, seed=0):
            return super().reset(0)

    with pytest.warns(UserWarning, match="ignores its seed"):
        check_pipeline(IgnoresSeed(10**9))


# ------------------------------------------------------------- the battery's findings (tests/_bad_input_battery.py)
def _main(argv, capsys) -> tuple[int, str]:
    """``po4ao ARGV`` in this process: (exit status, stderr); argparse errors are SystemExit(2)."""
    from po4ao.cli import main

    capsys.readouterr()
    try:
        code = main([str(a) for a in argv])
    except SystemExit as e:
        code = e.code
    return code, capsys.readouterr().err


def _one_line(code, err, want, *needles):
    assert code == want, (code, err[-1500:])
    assert "Traceback" not in err
    lines = [ln for ln in err.splitlines() if ln.startswith("po4ao") and "error:" in ln]
    assert len(lines) == 1, err[-1500:]
    for n in needles:
        assert n in lines[0], (n, lines[0])


@pytest.mark.parametrize(
    "argv,needles",
    [
        (["integrator", "--device", "cuda"], ["--device", "CUDA"]),
        (["integrator", "--device", "tpu"], ["--device", "'tpu' is not a device"]),
        (["integrator", "--backend", "no_such_module:Plant"], ["--backend", "no_such_module"]),
        (["integrator", "--set", 'wfs.kind="pyramid"'], ["wfs.kind", "Shack-Hartmann"]),
        (["integrator", "--set", "loop.extra_delay_frames=1000000000"], ["loop.extra_delay_frames", "0..10000"]),
        (["bench", "sim", "--device", "cuda"], ["--device", "CUDA"]),
        (["bench", "train", "--device", "cuda"], ["--device", "CUDA"]),
        (["bench", "latency", "--frames", "0"], ["--frames"]),
        (["bench", "latency", "--history", "0"], ["--history"]),
        (["bench", "latency", "--filters", "0"], ["--filters"]),
        (["bench", "latency", "--train-steps", "-1"], ["--train-steps"]),
        (["bench", "latency", "--threads", "-1"], ["--threads"]),
        (["bench", "latency", "--device", "cuda"], ["--device", "CUDA"]),
        (["validate-sim", "--reduced", "--frames", "0"], ["--frames"]),
        (["validate-sim", "--reduced", "--seed", "-1"], ["--seed"]),
        (["rtc", "check", "--bench", "b.toml", "--poke", "nan"], ["--poke"]),
        (["rtc", "check", "--bench", "b.toml", "--cycles", "0"], ["--cycles"]),
        (["rtc", "check", "--bench", "b.toml", "--max-delay", "-1"], ["--max-delay"]),
        (["rtc", "selftest", "--frames", "-5"], ["--frames"]),
        (["rtc", "selftest", "--gain", "nan"], ["--gain"]),
        (["rtc", "selftest", "--seed", "-1"], ["--seed"]),
        (["rtc", "selftest", "--spin-us", "-1"], ["--spin-us"]),
        (["bench-emulator", "--frames", "-1"], ["--frames"]),
        (["bench-emulator", "--hz", "-1"], ["--hz"]),
        (["bench-emulator", "--idle-timeout", "nan"], ["--idle-timeout"]),
        (["bench-emulator", "--prefix", "a/b"], ["--prefix"]),
        (["bench-emulator", "--spin-us", "-1"], ["--spin-us"]),
        (["evaluate", "some_run", "--threads", "-1"], ["--threads"]),  # was exit 1 from torch, the flag not named
        (["evaluate", "some_run", "--misregistration", "nan"], ["--misregistration"]),
        (["evaluate", "some_run", "--seeds", "-1"], ["--seeds"]),
        (["linear", "--train-seeds", "-1", "2"], ["--train-seeds"]),  # accepted
        (["linear", "--tune-seed", "-1"], ["--tune-seed"]),  # accepted
        (["linear", "--eval-seed", "-1"], ["--eval-seed"]),  # accepted
        (["linear", "--history", "0"], ["--history"]),
        (["linear", "--train-frames", "0"], ["--train-frames"]),
        (["linear", "--frames", "-5"], ["--frames"]),
        (["linear", "--scan-frames", "0"], ["--scan-frames"]),
        (["linear", "--leak", "1.5"], ["--leak"]),
        (["linear", "--noise", "-0.1"], ["--noise"]),
        (["linear", "--delay", "0"], ["--delay"]),
        (["linear", "--ridge", "0"], ["--ridge"]),
        (["linear", "--local-radius", "-1"], ["--local-radius"]),
        (["linear", "--misregistration", "inf"], ["--misregistration"]),
        (["linear", "--refit-frames", "-1"], ["--refit-frames"]),
        (["linear", "--threads", "-1"], ["--threads"]),
        (["run", "--heldout-seeds", "-1"], ["--heldout-seeds"]),
    ],
)
def test_every_command_checks_its_arguments(capsys, argv, needles):
    """Before the battery: tracebacks (CUDA assertion, zero-size tensors), allocation failures, runs accepting
    negative frame counts or clocks, exit 1 for bad input."""
    if argv[0] in ("integrator", "bench") and argv[1] != "latency":
        argv = (
            argv[:2] + ["--scenario", "tiny", "--frames", "50"] + argv[2:]
            if argv[0] == "bench"
            else argv[:1] + ["--scenario", "tiny", "--frames", "50"] + argv[1:]
        )
    if argv[:2] == ["bench", "train"]:
        argv = [a for a in argv if a != "--frames" and a != "50"]
    code, err = _main(argv, capsys)
    _one_line(code, err, 2, *needles)


def test_a_bench_file_that_is_not_text_is_named(tmp_path, capsys):
    (tmp_path / "b.toml").write_bytes(b"\xff\xfe")
    code, err = _main(["rtc", "check", "--bench", tmp_path / "b.toml"], capsys)
    _one_line(code, err, 2, "--bench", "b.toml", "UTF-8")
    code, err = _main(["rtc", "check", "--bench", tmp_path], capsys)
    _one_line(code, err, 2, "--bench", "directory")


@pytest.mark.parametrize(
    "args,needles",
    [
        (
            ["--train-device", "cuda"],
            ["device.training", "CUDA"],
        ),  # was accepted: only --device set the training device
        (
            ["--set", "rl.episode_length=1000000000"],
            ["does not fit", "rl.episode_length"],
        ),  # was an allocator error, exit 1
        (["--set", "replay.replay_episodes=100000000"], ["does not fit", "replay.replay_episodes"]),
    ],
)
def test_a_run_that_cannot_work_is_refused_up_front(tmp_path, capsys, args, needles):
    code, err = _main(["run", "--scenario", "tiny", "--out", tmp_path / "r", *CLI_SMALL, *args], capsys)
    _one_line(code, err, 2, *needles)
    assert not (tmp_path / "r" / "config.toml").exists()


@pytest.mark.parametrize("refusal", ["bench-file", "raising-factory", "memory"])
@pytest.mark.parametrize("where", ["new", "existing"])
def test_a_refused_run_leaves_out_as_it_found_it(tmp_path, capsys, monkeypatch, refusal, where):
    """A bad bench file, a plant factory that raises or a budget that does not fit: ``--out`` keeps what it
    held (nothing of this run: no config.toml, no .lock, no new directory), so the corrected command runs."""
    (tmp_path / "b.toml").write_text("garbage = [\n")
    (tmp_path / "refusing_plant.py").write_text(
        "def factory(scenario, **kw):\n    raise ValueError('no such camera')\n"
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    args = {
        "bench-file": ["--backend", "rtc", "--bench", tmp_path / "b.toml"],
        "raising-factory": ["--backend", "refusing_plant:factory"],
        "memory": ["--set", "replay.replay_episodes=100000000"],
    }[refusal]
    out = tmp_path / "runs" / "r" if where == "new" else tmp_path / "mine"
    if where == "existing":
        out.mkdir()
        (out / "notes.txt").write_text("mine")
    code, err = _main(["run", "--scenario", "tiny", "--preset", "tiny", "--out", out, *args], capsys)
    assert code == 2, err
    if where == "new":
        assert not (tmp_path / "runs").exists(), list((tmp_path / "runs").rglob("*"))
    else:
        assert sorted(f.name for f in out.iterdir()) == ["notes.txt"]
        assert (out / "notes.txt").read_text() == "mine"
    sys.modules.pop("refusing_plant", None)


def test_overwrite_keeps_the_run_when_the_plant_cannot_be_built(base_run, tmp_path, capsys, monkeypatch):
    (tmp_path / "refusing_plant2.py").write_text("def factory(scenario, **kw):\n    raise ValueError('no camera')\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    d = _copy(base_run, tmp_path / "r")
    before = _snapshot(d)
    code, err = _main(
        [
            "run",
            "--scenario",
            "tiny",
            "--preset",
            "tiny",
            "--out",
            d,
            "--overwrite",
            "--backend",
            "refusing_plant2:factory",
        ],
        capsys,
    )
    assert code == 2 and "no camera" in err, err
    assert _snapshot(d) == before
    sys.modules.pop("refusing_plant2", None)


def test_a_config_file_seed_out_of_range_is_named(tmp_path, capsys):
    run_job(_cfg(episodes=1), tmp_path / "a", **QUIET)
    for seed in ("-1", "9223372036854775807"):
        (tmp_path / "c.toml").write_text(
            (tmp_path / "a" / "config.toml").read_text().replace("seed = 0", f"seed = {seed}")
        )
        code, err = _main(["run", "--config", tmp_path / "c.toml", "--out", tmp_path / "b"], capsys)
        _one_line(code, err, 2, "run.seed", "c.toml")


@pytest.fixture(scope="module")
def base_run(tmp_path_factory):
    """One finished tiny run (2 warm-up + 1 PO4AO episodes, a checkpoint every episode) for the cases to copy."""
    d = tmp_path_factory.mktemp("base") / "r"
    run_job(_cfg(episodes=1), d, **QUIET)
    return d


def _copy(base: Path, to: Path) -> Path:
    import shutil

    shutil.copytree(base, to, ignore=shutil.ignore_patterns(".lock"))
    return to


def _set_episode(v):
    def f(d: Path):
        ck = torch.load(d / "checkpoint.pt", weights_only=True)
        ck["episode"] = v
        torch.save(ck, d / "checkpoint.pt")

    return f


def _metrics(edit):
    def f(d: Path):
        p = d / "metrics.jsonl"
        if edit is None:
            p.unlink()
        else:
            p.write_bytes(edit(p.read_bytes()))

    return f


@pytest.mark.parametrize(
    "damage,error,match",
    [
        (_set_episode("three"), CheckpointError, "'episode' is 'three'.*nothing was changed"),
        (_set_episode(-4), CheckpointError, "'episode' is -4"),  # was resumed, rewriting the whole directory
        (
            _metrics(None),
            CheckpointError,
            "metrics.jsonl: the checkpoint is at episode 3 but the file holds 0 of its 3",
        ),
        (_metrics(lambda b: b.split(b"\n", 1)[0] + b"\n"), CheckpointError, "holds 1 of its 3 rows"),
        (
            _metrics(lambda b: b.replace(b"\n", b"\nnot json\n", 1)),
            CheckpointError,
            "metrics.jsonl: line 2 is not JSON",
        ),
        (_metrics(lambda b: b"\xff\xfe\n" + b), CheckpointError, "metrics.jsonl: line 1 is not UTF-8"),
    ],
)
def test_a_damaged_run_directory_is_named_and_left_as_it_was(base_run, tmp_path, damage, error, match):
    """The metrics used to be read after config.toml was rewritten; a missing or short file was resumed into a
    summary over the wrong episodes."""
    d = _copy(base_run, tmp_path / "r")
    damage(d)
    before = _snapshot(d)
    with pytest.raises(error, match=match):
        run_job(_cfg(episodes=2), d, resume=True, **QUIET)
    assert _snapshot(d) == before


@pytest.mark.parametrize("content", [b"{not json", b"[]", b"\xff\xfe", "short"])
def test_a_damaged_integrator_cache_is_recomputed(base_run, tmp_path, content):
    """integrator.json is a cache: unreadable (was an error), not an object (was a raw AttributeError) or with the
    right key but too few episodes (was an IndexError) -> recomputed."""
    d = _copy(base_run, tmp_path / "r")
    good = json.loads((d / "integrator.json").read_text())
    if content == "short":
        content = json.dumps({**good, "mean_obs_sq": good["mean_obs_sq"][:1]}).encode()
    (d / "integrator.json").write_bytes(content)
    seen = []
    s = run_job(_cfg(episodes=1), d, resume=True, progress=False, log=seen.append)
    assert any("recomputing the integrator reference" in m for m in seen), seen
    new = json.loads((d / "integrator.json").read_text())
    assert {k: v for k, v in new.items() if k != "fps"} == {k: v for k, v in good.items() if k != "fps"}
    assert s["episodes"] == 3 and s["ratio"] > 0


def test_random_bytes_are_a_corrupt_checkpoint_not_an_unsafe_one(tmp_path):
    import random

    (tmp_path / "checkpoint.pt").write_bytes(random.Random(0).randbytes(4096))
    with pytest.raises(CheckpointError, match="corrupt or unreadable") as e:
        load_checkpoint_file(tmp_path / "checkpoint.pt")
    assert "unsafe" not in str(e.value) and "Please file an issue" not in str(e.value)
    (tmp_path / "d.pt").mkdir()
    with pytest.raises(CheckpointError, match="is a directory"):
        load_checkpoint_file(tmp_path / "d.pt")


def test_a_pretrained_run_resumes_comparing_the_same_episodes(base_run, tmp_path):
    """A --pretrained run resumed used to compare its episodes with the integrator's episodes W.. from a warm
    start (first-episode ratio 4.93 became 0.76), and reported a warm-up it never ran."""
    s1 = run_job(_cfg(episodes=1), tmp_path / "p", pretrained=base_run, **QUIET)
    saved = (tmp_path / "p" / "config.toml").read_text()
    assert f'pretrained = "{base_run.resolve()}"' in saved
    s2 = run_job(_cfg(episodes=2), tmp_path / "p", resume=True, **QUIET)
    rows = [json.loads(x) for x in (tmp_path / "p" / "metrics.jsonl").read_text().splitlines()]
    assert [r["episode"] for r in rows] == [2, 3]
    assert s2["warmup_episodes"] == 0 and s2["first_episode_ratio"] == s1["first_episode_ratio"]


def test_overwrite_loses_nothing_to_bad_input(base_run, tmp_path):
    d = _copy(base_run, tmp_path / "r")
    before = _snapshot(d)
    with pytest.raises(ConfigError, match="device.inference"):
        run_job(_cfg(episodes=1, **{"device.inference": '"tpu"'}), d, overwrite=True, **QUIET)
    with pytest.raises(ConfigError, match="the run directory itself"):
        run_job(_cfg(episodes=1), d, overwrite=True, pretrained=d, **QUIET)
    assert _snapshot(d) == before


def test_a_second_evaluation_never_overwrites_the_first_and_a_held_lock_is_named(base_run, tmp_path, capsys):
    """Two evaluations of one run (other seeds, the same ones again) each keep their result file; an
    evaluation of a run directory in use (a run still training there) is refused, naming the holder."""
    from po4ao.jobs.evaluate import evaluate

    d = _copy(base_run, tmp_path / "r")
    a = evaluate(d, [7], frames=60, block=30)
    b = evaluate(d, [8], frames=60, block=30, handover=20)
    c = evaluate(d, [7], frames=60, block=30)
    files = {a["result_file"], b["result_file"], c["result_file"]}
    assert len(files) == 3 and all(Path(f).parent == d for f in files), files
    assert "seeds7" in a["result_file"] and "seeds8" in b["result_file"] and "handover20" in b["result_file"]
    assert json.loads(Path(a["result_file"]).read_text())["seeds"] == [7]
    assert json.loads(Path(b["result_file"]).read_text())["seeds"] == [8]
    assert json.loads(Path(c["result_file"]).read_text())["seeds"] == [7]
    held = RunDir(d, create=False)
    held.lock("po4ao run")
    try:
        before = sorted(p.name for p in d.iterdir())
        code, err = _main(["evaluate", d, "--seeds", "9", "--frames", "60", "--block", "30"], capsys)
        _one_line(code, err, 2, str(d), "in use by", "po4ao run")
        assert sorted(p.name for p in d.iterdir()) == before
    finally:
        held.unlock()


@pytest.mark.parametrize("gain", [None, 0.3])  # scanned, or given (the integrator reference sees it first)
def test_a_plant_without_signal_is_named_not_the_gains(tmp_path, gain):
    """A plant whose observations are all zero: the error says the plant gives no signal, not that no gain
    closes the loop or that the integrator is no baseline."""
    import po4ao

    sys.path.insert(0, str(Path(__file__).parents[1] / "examples"))
    try:
        from numpy_plant import NumpyPlant as _P
    finally:
        sys.path.pop(0)
    over = {} if gain is None else {"integrator.gain": gain}
    with pytest.raises(RuntimeError, match="gives no signal") as e:
        po4ao.run(
            _P(rms=0.0, noise=0.0),
            preset="tiny",
            out=tmp_path / "r",
            validate=False,
            progress=False,
            log=lambda m: None,
            **over,
        )
    assert "does not close" not in str(e.value) and "no gain of" not in str(e.value)


@pytest.mark.parametrize(
    "item,needle",
    [
        ("=5", "the key before '=' is empty"),
        (" =5", "the key before '=' is empty"),
        ("rl.=5", "empty part"),
        ("rl..episodes=5", "empty part"),
    ],
)
@pytest.mark.parametrize("cmd", ["run", "integrator"])
def test_set_with_an_empty_key_says_so(tmp_path, capsys, cmd, item, needle):
    code, err = _main(
        [cmd, "--scenario", "tiny", "--set", item]
        + (["--preset", "tiny", "--out", tmp_path / "r"] if cmd == "run" else ["--frames", "10"]),
        capsys,
    )
    _one_line(code, err, 2, needle, repr(item))
    assert not (tmp_path / "r").exists()


@pytest.mark.parametrize(
    "argv",
    [
        ["integrator", "--scenario", "tiny", "--frames", "10", "--backend", "oopao"],
        ["run", "--scenario", "tiny", "--preset", "tiny", "--backend", "oopao"],
        ["linear", "--scenario", "tiny", "--frames", "10", "--backend", "oopao"],
        ["validate-sim", "--reduced"],
    ],
)
def test_a_missing_oopao_is_bad_input_exit_2(tmp_path, capsys, monkeypatch, argv):
    """docs/reliability.md: an uninstalled backend is bad input (2), named with how to install it."""
    monkeypatch.setitem(sys.modules, "OOPAO", None)  # as if OOPAO were not installed
    if argv[0] == "run":
        argv = argv + ["--out", tmp_path / "r"]
    code, err = _main(argv, capsys)
    _one_line(code, err, 2, "OOPAO", "not installed", "pip install 'po4ao[oopao]'")
    assert not (tmp_path / "r").exists()


def test_export_names_a_policy_without_its_mask(base_run, tmp_path):
    from po4ao.jobs.export import export_onnx

    d = _copy(base_run, tmp_path / "r")
    ck = torch.load(d / "checkpoint.pt", weights_only=True)
    del ck["trainer"]["policy"]["mask"]
    torch.save(ck, d / "checkpoint.pt")
    with pytest.raises(CheckpointError, match="checkpoint.pt: the trainer policy has no valid 'mask'"):
        export_onnx(d)


@pytest.mark.parametrize(
    "kw,match",
    [
        (dict(n_modes=0), "control.n_modes: must be between 1 and"),  # 0 meant "all modes" silently
        (dict(seed=-1), "seed: must be in 0..2"),  # was accepted
        (dict(seed="abc"), "seed: must be an integer"),  # was int()'s bare ValueError
    ],
)
def test_po4ao_run_names_bad_arguments(tmp_path, kw, match):
    import po4ao

    with pytest.raises(ConfigError, match=match):
        po4ao.run(
            _NaNAfter(10**9),
            out=tmp_path / "r",
            validate=False,
            progress=False,
            log=lambda m: None,
            **{k: json.loads(v) for k, v in [kv.split("=") for kv in SMALL]},
            **kw,
        )
    assert not (tmp_path / "r" / "config.toml").exists()


def test_messages_say_what_is_expected(base_run, tmp_path, capsys):
    """An unknown section lists the valid ones (an absent optional one says so); an OSError names the file without
    "[Errno N]"; a file in the way of --write-bench or --resume is named as a file."""
    from po4ao.sim import get_scenario

    with pytest.raises(ConfigError, match=r"nosuch: unknown section \(valid sections: atmosphere, cascade, control"):
        get_scenario("tiny", ["nosuch.x=1"])
    with pytest.raises(ConfigError, match="no 'cascade' section \\(it is not set\\)"):
        get_scenario("tiny", ["cascade.n_act=5"])
    code, err = _main(["export-onnx", base_run, "--out", tmp_path / "nodir" / "p.onnx"], capsys)
    _one_line(code, err, 2, "nodir/p.onnx: No such file or directory")
    (tmp_path / "afile").write_text("x")
    code, err = _main(["bench-emulator", "--scenario", "tiny", "--write-bench", tmp_path / "afile" / "b.toml"], capsys)
    _one_line(code, err, 2, "--write-bench", "afile is a file")
    code, err = _main(["run", "--resume", tmp_path / "afile"], capsys)
    _one_line(code, err, 2, "afile: is not a directory")


def test_make_plant_checks_its_arguments():
    import po4ao

    with pytest.raises(ValueError, match="scenario: expected a po4ao Scenario"):
        po4ao.make_plant("tiny")
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="device: 'cuda' requested but CUDA is not available"):
            po4ao.make_plant(get_scenario("tiny"), device="cuda")
