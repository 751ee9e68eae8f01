"""Real-time PO4AO: parallel training, hot swaps, safety, latency, ONNX, SIGINT."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
import torch
from _trainers import CrashOnceTrainer, NaNOnceTrainer, SlowTrainer

from po4ao.agent import PO4AOAgent
from po4ao.agent.inference import PolicyController
from po4ao.agent.safety import DivergenceGuard, GuardedController, check_weights
from po4ao.agent.slot import FlatLayout, WeightSlot
from po4ao.agent.timing import LatencyRecorder, Pacer, latency_stats
from po4ao.backends import make_plant
from po4ao.config import ConfigError
from po4ao.control.integrator import IntegratorController
from po4ao.jobs.main import RunConfig, RunSpec, run_job
from po4ao.learning.config import get_preset
from po4ao.learning.models import Policy
from po4ao.loop import ControlLoop
from po4ao.sim import get_scenario

QUIET = dict(progress=False, log=lambda m: None)


def _interruptible():
    """In the child: SIGINT as a terminal's Ctrl-C delivers it, even when the test runner was started in the
    background (a shell starts background jobs with SIGINT ignored, and Python then keeps it ignored)."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _po(T=60, warmup=2, episodes=4, **kw):
    over = [
        f"rl.episodes={episodes}",
        f"rl.warmup_episodes={warmup}",
        f"replay.warmup_buffer_episodes={warmup}",
        f"rl.episode_length={T}",
    ]
    over += [f"{k}={v}" for k, v in kw.items()]
    return get_preset("tiny", over)


def _agent(po, log=None, **kw):
    sc = get_scenario("tiny", ["loop.extra_delay_frames=1"])
    plant = make_plant(sc, "embedded", batch=1)
    agent = PO4AOAgent(po, plant, sc.control.n_modes, 0.5, seed=0, log=log or (lambda m: None), **kw)
    agent.reset()
    return agent


# ------------------------------------------------------------------------------ slot
def test_slot_reader_never_sees_a_torn_or_incomplete_version():
    n = 200_000
    slot = WeightSlot(n)
    out = torch.empty(n)
    assert slot.read(out) is None and slot.version == 0
    stop = threading.Event()

    def writer():
        v = 0
        src = torch.empty(n)
        while not stop.is_set():
            v += 1
            src.fill_(float(v))
            slot.write(src, v)

    th = threading.Thread(target=writer)
    th.start()
    seen = []
    try:
        t_end = time.monotonic() + 1.0
        while time.monotonic() < t_end:
            v = slot.read(out)
            if v is not None:
                lo, hi = float(out.min()), float(out.max())
                assert lo == hi == float(v), (v, lo, hi)  # one complete set, the one announced
                seen.append(v)
    finally:
        stop.set()
        th.join()
    assert len(seen) > 5 and seen == sorted(seen)
    # a writer that dies half-way: the previous complete version stays the readable one
    good = slot.version
    i = 1 - int(slot.meta[2])  # the buffer a writer fills next (not the latest)
    slot.meta[i] += 1  # a writer that dies half-way: sequence odd, half the new data written
    slot.buf[i, : n // 2] = -1.0
    assert slot.read(out) == good and float(out.min()) == float(out.max()) == float(good)
    slot.write(torch.full((n,), 7.0), good + 2)  # a new writer recovers the torn buffer
    assert slot.read(out, newer_than=good) == good + 2 and float(out.max()) == 7.0


def test_flat_layout_roundtrip_in_place():
    mask = torch.ones(8, 8, dtype=torch.bool)
    a = Policy(mask, 2, torch.eye(64), 8, 0.2, 0.3)
    b = Policy(mask, 2, torch.eye(64), 8, 0.2, 0.1)
    lay = FlatLayout(a)
    ptr = b.conv1.weight.data_ptr()
    lay.copy_into(b, lay.flatten(a))
    assert b.conv1.weight.data_ptr() == ptr  # in place: traced / captured graphs stay valid
    for (n1, t1), (n2, t2) in zip(a.state_dict().items(), b.state_dict().items()):
        assert torch.equal(t1, t2), n1
    assert lay.param_mask.sum() == sum(p.numel() for p in a.parameters())


def test_weight_checks_reject_nan_inf_and_exploding_norm():
    cur = torch.randn(100)
    pm = torch.ones(100, dtype=torch.bool)
    assert check_weights(cur * 1.5, cur, pm, 10.0) is None
    bad = cur.clone()
    bad[3] = float("nan")
    assert "non-finite" in check_weights(bad, cur, pm, 10.0)
    bad[3] = float("inf")
    assert "non-finite" in check_weights(bad, cur, pm, 10.0)
    assert "norm" in check_weights(cur * 50, cur, pm, 10.0)
    assert check_weights(cur * 50, cur, pm, 0.0) is None  # factor 0 disables the norm check


# ----------------------------------------------------------------- parallel agent
def test_frames_keep_flowing_while_the_trainer_is_slow():
    """A round takes >= 2.5 s (sleep hook); five 60-frame episodes run at full rate meanwhile."""
    po = _po(episodes=5, **{"realtime.mode": '"thread"'})
    agent = _agent(po, trainer_factory=SlowTrainer)
    rows = agent.run()
    warm, pol = rows[:2], rows[2:]
    assert [r["phase"] for r in pol] == ["po4ao"] * 5
    assert len(warm) == 2
    # The policy loop is slower than the warm-up integrator (it runs a CNN), so the floor is absolute:
    # a loop that waited for a 0.5 s training step could not exceed 120 frames/s.
    assert all(r["control_fps"] > 200 for r in pol), [r["control_fps"] for r in rows]
    assert sum(r["episode_s"] for r in pol) < 2.5  # less than one training round: nobody waited for it
    assert all(r["train_fit"] in (None, False) for r in pol)
    assert all(r["trainer_alive"] for r in pol)


def test_swaps_happen_only_at_episode_boundaries():
    po = _po(episodes=6, **{"realtime.mode": '"thread"', "realtime.hz": 600.0})
    versions = []
    agent = _agent(po, frame_hooks=[lambda t, o: versions.append((agent.episode, agent.controller.version))])
    n_po = []

    def after(row):  # on a loaded machine the worker may lag: let it finish the round on each episode
        if row["phase"] == "po4ao":
            n_po.append(row["episode"])
            _wait_for_round(agent, len(n_po))

    rows = agent.run(on_episode=after)
    per_ep = {}
    for e, v in versions:
        per_ep.setdefault(e, set()).add(v)
    assert all(len(vs) == 1 for vs in per_ep.values()), per_ep  # never mid-episode
    po_eps = [r["episode"] for r in rows if r["phase"] == "po4ao"]
    seq = [next(iter(per_ep[e])) for e in po_eps]
    assert seq == sorted(seq) and seq[-1] > seq[0], seq  # new versions were taken, in order
    swapped = [r for r in rows if "swapped_to" in r]
    assert swapped and all(r["swapped_to"] == r["policy_version"] for r in swapped if r["phase"] == "po4ao")
    assert any(r["train_fit"] for r in rows if r["phase"] == "po4ao")
    assert all(r["pacing_hz"] == 600.0 and "late_frames" in r for r in rows)


def _wait_for_round(agent, n=1, timeout=20.0):
    w = agent.training.worker
    deadline = time.monotonic() + timeout
    while w is not None and w.rounds < n and time.monotonic() < deadline:
        time.sleep(0.02)


def test_nan_weights_are_rejected_and_control_continues():
    po = _po(episodes=3, **{"realtime.mode": '"thread"'})
    logs = []
    agent = _agent(po, log=logs.append, trainer_factory=NaNOnceTrainer)
    v0 = []

    def after(row):  # after the first policy episode the worker trains round 1 (NaN): wait for it
        if row["phase"] == "po4ao":
            v0.append(agent.controller.version)
            _wait_for_round(agent, len(v0))

    rows = agent.run(on_episode=after)[3:]
    rejected = [r for r in rows if "swap_rejected" in r]
    assert rejected and "non-finite" in rejected[0]["swap_rejected"][0]
    assert rejected[0]["policy_version"] == v0[0]
    assert all(np.isfinite(r["mean_obs_sq"]) for r in rows)
    assert torch.isfinite(agent.controller.flat).all()
    assert any("rejected policy version" in m for m in logs)


def test_trainer_crash_in_a_thread_is_logged_and_respawned():
    po = _po(episodes=5, **{"realtime.mode": '"thread"', "realtime.hz": 400.0})
    logs = []
    CrashOnceTrainer.crashed = False
    agent = _agent(po, log=logs.append, trainer_factory=CrashOnceTrainer)
    rows = agent.run()
    fail = [r for r in rows if "trainer_failure" in r]
    assert fail and "injected trainer failure" in fail[0]["trainer_failure"]
    assert rows[-1]["trainer_respawns"] == 1 and rows[-1]["trainer_failures"] == 1
    assert len(rows) == 7 and all(np.isfinite(r["mean_obs_sq"]) for r in rows)
    assert any("training worker died" in m for m in logs)


def test_killed_trainer_process_leaves_control_running():
    """SIGKILL the worker process mid-round: episodes go on, the failure is recorded, a new worker starts."""
    import functools

    po = _po(episodes=5, **{"realtime.mode": '"process"'})
    agent = _agent(po, trainer_factory=functools.partial(SlowTrainer, sleep_s=0.2))
    killed = []

    def after(row):  # warm-up + 1 policy episode: the worker was spawned and notified; kill it mid-round
        if row["episode"] == 2:
            w = agent.training.worker
            deadline = time.monotonic() + 30
            while not w.busy and time.monotonic() < deadline:
                time.sleep(0.05)
            assert w.busy
            os.kill(w.pid, signal.SIGKILL)
            killed.append(w.pid)
            time.sleep(0.3)

    rows = agent.run(on_episode=after)
    assert killed
    fail = [r for r in rows if "trainer_failure" in r]
    assert fail, rows
    assert rows[-1]["trainer_failures"] == 1 and rows[-1]["trainer_respawns"] == 1
    assert all(np.isfinite(r["mean_obs_sq"]) for r in rows)
    assert len(rows) == 7


# ------------------------------------------------------------------------- guard
def test_divergence_guard_catches_an_unstable_policy():
    sc = get_scenario("tiny", ["loop.extra_delay_frames=1"])
    plant = make_plant(sc, "embedded", batch=1)
    grid = plant.grid
    loop = ControlLoop(plant, k=2)
    loop.reset(0)
    ref = loop.run(IntegratorController(0.5), 300).obs_sq[100:, 0].mean().item()
    bad = Policy(grid.mask, 2, grid.projector(sc.control.n_modes), 8, 0.2, skip_gain=-1.5)  # positive feedback
    pol = PolicyController(bad)
    guard = DivergenceGuard(ref, factor=10.0, frames=20)
    ctrl = GuardedController(pol, IntegratorController(0.5), guard)
    t0 = loop.t
    res = loop.run(ctrl, 400, frame_hook=guard.frame_hook)
    assert guard.tripped and len(guard.trips) == 1
    over = (res.obs_sq[:, 0] > guard.threshold).numpy()
    run = 0
    first_trip = None
    for i, o in enumerate(over):  # where 20 consecutive frames over the threshold end
        run = run + 1 if o else 0
        if run >= 20:
            first_trip = t0 + i + 1
            break
    assert guard.trips[0] == first_trip  # caught exactly after `frames` frames over the threshold
    assert first_trip - t0 < 150  # the unstable policy was caught early
    assert res.obs_sq[-100:, 0].mean() < guard.threshold  # the integrator brought it back
    guard.rearm()
    assert not guard.tripped


def _feed(guard, values, t0=0):
    """Frames of ‖o‖² = ``values`` (an observation of one entry of value sqrt(v))."""
    for i, v in enumerate(values):
        guard.frame_hook(t0 + i, torch.tensor([math.sqrt(v) if v == v else v]))


def test_guard_fast_rule_trips_when_the_window_mean_crosses_its_level():
    base, high = [1.0] * 100, [4.0] * 30
    slow_only = DivergenceGuard(1.0, factor=10.0, frames=50)
    _feed(slow_only, base + high)
    assert not slow_only.tripped  # 4x the integrator for 30 frames: not enough for the slow rule
    g = DivergenceGuard(1.0, factor=10.0, frames=50, fast_factor=3.0, fast_frames=10)
    _feed(g, base + [2.9] * 200)
    assert not g.tripped  # a mean below 3x never trips, however long
    g = DivergenceGuard(1.0, factor=10.0, frames=50, fast_factor=3.0, fast_frames=10)
    _feed(g, base + high)
    # mean of the last 10 frames = (10 + 3j) / 10 after j frames at 4: > 3 from j = 7 (frame 106)
    assert g.trips == [106] and g.tripped
    assert "mean over 10 frames > 3 x 1" in g.describe()
    assert g.explain(106) == "mean |o|^2 over 10 frames > 3 x 1" and slow_only.reasons == {}


def test_guard_fast_rule_lets_the_loop_close_after_a_reset():
    """The fast rule ignores loop frames t <= settle (the loop closing from a flat DM); the slow one does not."""
    g = DivergenceGuard(1.0, factor=10.0, frames=5, fast_factor=3.0, fast_frames=10, settle=50)
    _feed(g, [5.0] * 50, t0=1)  # frames 1..50 at 5x: the closing transient, not judged by the fast rule
    assert not g.tripped
    _feed(g, [5.0] * 10, t0=51)  # the first full window after the settling frames trips
    assert g.tripped and g.trips == [60]
    slow = DivergenceGuard(1.0, factor=2.0, frames=5, fast_factor=3.0, fast_frames=10, settle=50)
    _feed(slow, [5.0] * 5, t0=1)
    assert slow.trips == [5]  # the slow rule judges the settling frames too
    with pytest.raises(ValueError, match="settle"):
        DivergenceGuard(1.0, settle=-1)


def test_guard_fast_rule_nan_and_rearm():
    g = DivergenceGuard(1.0, factor=10.0, frames=50, fast_factor=3.0, fast_frames=10)
    _feed(g, [1.0] * 20 + [float("nan")])
    assert g.trips == [20]  # a non-finite frame: at once (the window was full)
    g.rearm()
    _feed(g, [100.0] * 9, t0=21)
    assert not g.tripped  # the window restarts at the rearm: a new policy's own 10 frames first
    _feed(g, [100.0], t0=30)
    assert g.trips == [20, 30]
    with pytest.raises(ValueError, match="fast_frames"):
        DivergenceGuard(1.0, fast_factor=3.0, fast_frames=0)


def test_guard_min_gain_rule_trips_when_the_policy_is_no_better_than_the_integrator():
    """``min_gain``: the mean ‖o‖² over the last ``min_gain_frames`` frames above ``reference / min_gain``
    trips (the policy's gain over the integrator fell below it); the window starts after ``settle``
    and at each rearm, and a non-finite frame counts as over."""
    g = DivergenceGuard(1.0, factor=10.0, frames=50, settle=20, min_gain=1.25, min_gain_frames=100)
    _feed(g, [5.0] * 20, t0=1)  # the loop closing after a reset: not judged
    _feed(g, [0.5] * 300, t0=21)  # gain 2: never trips
    assert not g.tripped
    _feed(g, [0.95] * 200, t0=321)  # gain 1.05 < 1.25 from frame 321 on
    # window mean = 0.5 + 0.45 j / 100 after j frames at 0.95: > 0.8 from j = 67 (frame 387)
    assert g.trips == [387]
    assert "mean over 100 frames > 1 / 1.25" in g.describe()
    assert g.explain(387).startswith("gain floor: mean |o|^2 over 100 frames > 1 / 1.25")
    g.rearm()
    _feed(g, [0.95] * 99, t0=521)
    assert g.trips == [387] and not g.tripped  # a new policy is judged on a full window of its own
    _feed(g, [0.95], t0=620)
    assert g.trips == [387, 620]
    long = DivergenceGuard(1.0, settle=0, min_gain=1.25, min_gain_frames=3)
    _feed(long, [0.1, float("nan")], t0=1)
    assert not long.tripped
    _feed(long, [0.1], t0=3)
    assert long.trips == [3]  # the NaN in the full window
    off = DivergenceGuard(1.0, settle=0)
    _feed(off, [0.99] * 2000, t0=1)
    assert not off.tripped and off.gain_threshold == math.inf
    with pytest.raises(ValueError, match="min_gain"):
        DivergenceGuard(1.0, min_gain=-1)
    with pytest.raises(ConfigError, match="realtime.guard_min_gain"):
        get_preset("cpu", ["realtime.guard_min_gain=-0.5"])


def test_guard_min_gain_rule_in_the_agent():
    """In the agent the rule judges each policy episode (the guard re-arms at each swap): a reference
    so low that no policy reaches the gain trips at the first full window, and the row says so."""
    po = _po(warmup=2, episodes=1, **{"realtime.guard_min_gain": 1.5, "realtime.guard_min_gain_frames": 30})
    agent = _agent(po)
    agent.set_guard_reference(1e-9)
    rows = agent.run(episodes=3)
    settle = po.realtime.guard_settle
    start = 2 * 60  # the policy episode's first loop frame is start + 1
    assert rows[2]["guard_trip_frames"] == [max(start, settle) + 30]
    assert rows[2]["guard_trip_reasons"] == ["gain floor"]  # which rule, in the episode's row
    assert "mean over 30 frames > 1e-09 / 1.5" in agent.guard.describe()


# ------------------------------------------------------------------- latency, pacing
def test_latency_recorder_and_pacer():
    sc = get_scenario("tiny")
    plant = make_plant(sc, "embedded", batch=1)
    loop = ControlLoop(plant, k=2)
    loop.reset(0)
    rec = LatencyRecorder(500)
    pacer = Pacer(1000.0)
    pacer.start()
    t0 = time.perf_counter()
    loop.run(IntegratorController(0.5), 200, frame_hook=pacer.frame_hook, stamper=rec)
    wall = time.perf_counter() - t0
    st = latency_stats(rec)
    assert st["frames"] == 200 and st["e2e_frames"] == 199
    for k in ("p50_us", "p99_us", "p999_us", "max_us", "jitter_us", "inference_us", "state_us", "save_us"):
        assert st[k] is not None and st[k] >= 0, k
    assert st["p50_us"] <= st["p99_us"] <= st["p999_us"] <= st["max_us"]
    assert wall >= 0.19  # 200 frames at 1 kHz


def test_bench_latency_cli_json():
    """The latency table's values, not only its keys: counts, order statistics, units."""
    t0 = time.perf_counter()
    p = subprocess.run(
        [
            sys.executable,
            "-m",
            "po4ao.cli",
            "bench",
            "latency",
            "--frames",
            "300",
            "--history",
            "4",
            "--train-steps",
            "0",
            "--json",
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    process_s = time.perf_counter() - t0
    assert p.returncode == 0, p.stderr
    out = json.loads(p.stdout.strip().splitlines()[-1])
    assert [r["history"] for r in out["rows"]] == [None, 4]
    assert out["grid"] == [24, 24] and out["filters"] == 64 and out["frames"] == 300
    timed_s = 0.0
    for r in out["rows"]:
        # every requested frame is stamped; end to end needs the previous frame's stamp, so the first
        # frame of each loop run (300 frames < the 500-frame episode: one run) has none
        assert r["frames"] == 300 and r["e2e_frames"] == 299, r
        assert 0 < r["p50_us"] <= r["p99_us"] <= r["p999_us"] <= r["max_us"], r
        assert 0 < r["mean_us"] <= r["max_us"]
        # a standard deviation is bounded by the range (Bhatia-Davis, the minimum is >= 0)
        assert 0 <= r["jitter_us"] ** 2 <= (r["max_us"] - r["mean_us"]) * r["mean_us"] + 1e-9, r
        for c in ("inference", "command", "state", "save"):
            assert 0 < r[f"{c}_p50_us"] <= r[f"{c}_p99_us"], (c, r)
            assert r[f"{c}_us"] > 0
        # end to end (measurement available -> command written) spans the state update and the save of the
        # previous frame and the inference and command update of this one, frame by frame
        parts = r["state_us"] + r["save_us"] + r["inference_us"] + r["command_us"]
        assert r["mean_us"] >= 0.95 * parts, (r["mean_us"], parts)
        assert r["train_s_per_episode"] is None  # --train-steps 0
        timed_s += r["frames"] * r["mean_us"] * 1e-6
    # units: microseconds.  The integrator frame takes ~35 us here, the k=4 CNN ~800 us (one core); in ns or
    # ms these bounds fail by 1000x, and the timed frames must fit in the process's own run time
    integ, cnn = out["rows"]
    assert 1 < integ["p50_us"] < 2e4 and 1 < cnn["p50_us"] < 2e5
    assert cnn["inference_p50_us"] > integ["inference_p50_us"]  # a CNN forward costs more than a gain
    assert timed_s < process_s


# --------------------------------------------------------------------- job, ONNX
def _run_cfg(**kw):
    return RunConfig(
        run=RunSpec(scenario="tiny", seed=0, checkpoint_every=1),
        po4ao=_po(**kw),
        scenario=get_scenario("tiny", ["loop.extra_delay_frames=1"]),
    )


def test_sync_realtime_job_reports_fit_and_onnx_parity(tmp_path):
    import onnxruntime as ort

    from po4ao.jobs.export import export_onnx, policy_from_run

    run = tmp_path / "r"
    s = run_job(_run_cfg(episodes=2, **{"realtime.hz": 3000.0, "realtime.latency": "true"}), run, **QUIET)
    rows = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    assert s["po4ao_episodes"] == 2
    po_rows = [r for r in rows if r["phase"] == "po4ao"]
    assert all(isinstance(r["train_fit"], bool) and r["episode_period_s"] == pytest.approx(60 / 3000) for r in po_rows)
    assert all(r["latency_p99_us"] > 0 for r in rows)
    path, info = export_onnx(run)
    pol, _ = policy_from_run(run)
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    x = torch.randn(4, info["channels"], *info["grid"]) * 0.05 * pol.mask
    ref = pol(x).detach().numpy()
    got = sess.run(None, {"state": x.numpy()})[0]
    assert np.abs(got - ref).max() <= 1e-5
    assert np.abs(ref).max() > 0


@pytest.mark.slow
def test_sigint_leaves_a_resumable_run_directory(tmp_path):
    """~30 s: a spawned worker, Ctrl-C, --resume, export-onnx of the resumed run."""
    out = tmp_path / "sig"
    base = [sys.executable, "-m", "po4ao.cli", "run"]
    cmd = base + [
        "--scenario",
        "tiny",
        "--quick",
        "--extra-delay",
        "1",
        "--parallel",
        "process",
        "--episodes",
        "500",
        "--checkpoint-every",
        "50",
        "--set",
        "rl.warmup_episodes=1",
        "--set",
        "replay.warmup_buffer_episodes=1",
        "--set",
        "rl.episode_length=40",
        "--set",
        "training.warmup_dynamics_steps=5",
        "--set",
        "training.warmup_policy_steps=2",
        "--set",
        "training.dynamics_steps=2",
        "--set",
        "training.policy_steps=1",
        "--set",
        "integrator.scan_frames=60",
        "--out",
        str(out),
    ]
    env = dict(os.environ, OMP_NUM_THREADS="1")
    p = subprocess.Popen(
        cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, preexec_fn=_interruptible
    )
    metrics = out / "metrics.jsonl"
    deadline = time.monotonic() + 120
    try:
        while time.monotonic() < deadline:
            if metrics.exists() and len(metrics.read_text().splitlines()) >= 4:
                break
            if p.poll() is not None:
                break
            time.sleep(0.1)
        assert p.poll() is None, p.communicate()[1]
        p.send_signal(signal.SIGINT)
        _, err = p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 130, err
    assert "resume with" in err
    rows = [json.loads(x) for x in metrics.read_text().splitlines()]
    ck = torch.load(out / "checkpoint.pt", weights_only=False)
    assert ck["episode"] == len(rows) and len(rows) < 501
    assert "realtime" in ck
    n = len(rows) + 2 - 1  # two more PO4AO episodes
    r = subprocess.run(
        base + ["--resume", str(out), "--episodes", str(n), "--json"],
        capture_output=True,
        text=True,
        timeout=120,
        env=env,
    )
    assert r.returncode == 0, r.stderr
    rows2 = [json.loads(x) for x in metrics.read_text().splitlines()]
    assert len(rows2) == len(rows) + 2 and [x["episode"] for x in rows2] == list(range(len(rows2)))
    s = json.loads(r.stdout.strip().splitlines()[-1])
    assert s["episodes"] == len(rows2)
    e = subprocess.run(
        base[:3] + ["export-onnx", str(out), "--out", str(tmp_path / "p.onnx")],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert e.returncode == 0, e.stderr
    assert (tmp_path / "p.onnx").stat().st_size > 0


def test_warmup_noise_relative_to_the_integrator():
    """rl.warmup_noise_reference: % of the stroke (paper) or of the integrator's observation RMS per actuator."""
    stroke = _agent(_po(warmup=3))
    assert stroke.warmup_sigma(0) == pytest.approx(0.02) and stroke.warmup_sigma(2) == pytest.approx(0.01)
    po = _po(
        warmup=3,
        **{
            "rl.warmup_noise_reference": '"integrator"',
            "rl.warmup_noise_initial_pct": 50.0,
            "rl.warmup_noise_min_pct": 25.0,
        },
    )
    rel = _agent(po)
    with pytest.raises(ValueError, match="warmup_noise_reference"):
        rel.warmup_sigma(0)  # no integrator level known yet
    level = 0.37  # mean ‖o‖² per frame of the integrator
    rel.set_guard_reference(level)
    rms = (level / rel.grid.n_valid) ** 0.5
    assert rel.warmup_sigma(0) == pytest.approx(0.5 * rms) and rel.warmup_sigma(2) == pytest.approx(0.25 * rms)
    # the noise the warm-up injects has that RMS per valid actuator
    rel.noise.sigma = rel.warmup_sigma(0)
    x = torch.stack([rel.noise.sample()[0][rel.grid.mask] for _ in range(400)])
    assert float(x.pow(2).mean().sqrt()) == pytest.approx(0.5 * rms, rel=0.05)
    with pytest.raises(ConfigError, match="rl.warmup_noise_reference"):
        get_preset("cpu", ['rl.warmup_noise_reference="residual"'])


def test_first_po4ao_episode_has_a_tight_guard():
    """The first trained policy on the loop trips the guard at guard_first_factor x the integrator's level."""
    from po4ao.jobs.summary import divergent_episodes as _divergent_episodes

    assert get_preset("cpu").realtime.guard_first_factor == 0  # off by default: same as guard_factor
    po = _po(
        warmup=2,
        episodes=2,
        **{"realtime.guard_factor": 3.0, "realtime.guard_frames": 10, "realtime.guard_first_factor": 1.5},
    )
    agent = _agent(po)
    agent.set_guard_reference(1e-9)  # any policy is "clearly worse" than this level: the guard must trip
    rows = agent.run(episodes=3)
    first = rows[2]
    assert first["phase"] != "warmup" and first.get("guard_trip_frames")
    assert first["guard_trip_frames"][0] < 2 * 60 + 10 + 2  # within guard_frames of the episode start
    assert first.get("guard_factor") == 1.5 and agent.guard.factor == 3.0  # restored after the episode
    assert _divergent_episodes(
        [
            {"episode": 0, "phase": "warmup", "mean_obs_sq": 1.0},
            {"episode": 1, "phase": "po4ao", "mean_obs_sq": 1.6},
            {"episode": 2, "phase": "po4ao", "mean_obs_sq": 2.0},
        ]
    ) == [1]


def test_fast_guard_rule_in_the_agent():
    """With the fast rule on, a policy worse than the level trips within guard_fast_frames frames."""
    po = _po(warmup=2, episodes=1, **{"realtime.guard_fast_factor": 2.0, "realtime.guard_fast_frames": 5})
    agent = _agent(po)
    agent.set_guard_reference(1e-9)
    rows = agent.run(episodes=3)
    first = rows[2]
    assert first["guard_trip_frames"] == [2 * 60 + 5]  # the episode's 5th frame (counts from 1): the first full window
    assert "mean over 5 frames > 2 x" in agent.guard.describe()


def test_guard_level_follows_the_fallback_integrator():
    """realtime.guard_follow: after a trip, the fallback integrator's mean ‖o‖² over the episode's
    settled remaining frames becomes the guard's level; without it the (stale) level stays."""
    kw = {"realtime.guard_fast_factor": 2.0, "realtime.guard_fast_frames": 5}
    assert get_preset("cpu").realtime.guard_follow is False
    stale = _agent(_po(warmup=2, episodes=1, **kw))
    stale.set_guard_reference(1e-9)
    stale.run(episodes=3)
    assert stale.guard.reference == 1e-9 and stale.guard.trips

    sq = []
    po = _po(warmup=2, episodes=1, **kw, **{"realtime.guard_follow": "true", "realtime.guard_settle": 10})
    agent = _agent(po, frame_hooks=[lambda t, o: sq.append(float(torch.sum(o * o)))])
    agent.set_guard_reference(1e-9)
    logs = []
    agent.log = logs.append
    rows = agent.run(episodes=3)
    ep = torch.tensor(sq[2 * 60 : 3 * 60], dtype=torch.float64)
    trip = rows[2]["guard_trip_frames"][0] - 2 * 60  # the fallback acts from the episode's frame `trip` on
    level = float(ep[trip + 10 :].mean())
    assert agent.guard.reference == pytest.approx(level, rel=1e-6)
    assert rows[2]["guard_reference_followed"] == pytest.approx(level, rel=1e-6)
    assert rows[2]["guard_reference"] == pytest.approx(level, rel=1e-6)
    # the integrator's level on this system, not the policy's: within the warm-up episodes' range
    warm = [r["mean_obs_sq"] for r in rows[:2]]
    assert 0.3 * min(warm) < level < 3 * max(warm)
    assert any("follows the fallback integrator" in m for m in logs)
    with pytest.raises(ConfigError, match="realtime.guard_settle"):
        get_preset("cpu", ["realtime.guard_settle=-1"])


def test_settings_not_in_effect_are_named():
    po = get_preset("cpu", ["realtime.respawn=false", "realtime.worker_threads=2", "realtime.cuda_graph=false"])
    assert po.realtime.not_in_effect("cpu") == ["realtime.respawn", "realtime.worker_threads", "realtime.cuda_graph"]
    assert po.realtime.not_in_effect("cuda:0") == ["realtime.respawn", "realtime.worker_threads"]
    proc = get_preset("cpu", ['realtime.mode="process"', "realtime.worker_threads=2"])
    assert proc.realtime.not_in_effect("cpu") == []
    assert get_preset("cpu").realtime.not_in_effect() == []


@pytest.mark.parametrize("mode", ["thread", "process"])
def test_the_training_worker_runs_niced(mode):
    """realtime.worker_nice: the worker (thread or process) lowers its own priority, the loop keeps its own."""
    mine = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())
    agent = _agent(_po(**{"realtime.mode": mode, "realtime.worker_nice": 7, "realtime.pin_cores": "off"}))
    seen = []

    def on_episode(row):  # while the run goes on: the worker of the pre-training and of the episodes
        w = agent.training.worker
        if w is not None and w._handle.is_alive():
            tid = w._handle.pid if mode == "process" else w._handle.native_id
            with open(f"/proc/{tid}/stat") as f:  # field 19: the task's nice value
                seen.append(int(f.read().rsplit(")", 1)[1].split()[16]))

    agent.run(episodes=agent.cfg.rl.warmup_episodes + 1, on_episode=on_episode)
    assert seen and all(n == min(19, mine + 7) for n in seen), (seen, mine)
    assert os.getpriority(os.PRIO_PROCESS, threading.get_native_id()) == mine
