"""A plant on its own clock (a bench): the loop is kept closed between episodes, every frame is accounted for.

A real RTC does not wait while po4ao trains.  These tests use a *free-running* plant: the
embedded simulator behind a thread that steps it every ``period`` seconds whatever the
controller does, with the newest command it received (a command that comes after a frame's
deadline is applied a frame late, and a frame without a new command keeps the previous one:
late), like ``po4ao bench-emulator --hz``; and the emulator itself, in its own process.
"""

from __future__ import annotations

import functools
import json
import math
import threading
import time

import pytest
import torch
from _trainers import SlowTrainer

from po4ao.agent import PO4AOAgent
from po4ao.control.integrator import IntegratorController
from po4ao.learning.config import get_preset
from po4ao.loop import ControlLoop, LoopBridge, plant_clock
from po4ao.pipeline import PipelineError
from po4ao.sim import AOSystem, get_scenario


class ClockedPlant:
    """The tiny simulator stepped by its own clock thread every ``period`` s (a bench in miniature).

    ``step(v)`` hands ``v`` to the clock and waits for the next frame the clock publishes.
    The counters say what a bench would: frames the DM kept the previous command (late),
    frames the controller never read (dropped).
    """

    clock = "free"
    reproducible = False
    batch = 1

    def __init__(self, period: float = 0.002, fail_at: int | None = None):
        sc = get_scenario("tiny", ["loop.extra_delay_frames=1"])
        self.sim = AOSystem(sc, batch=1)
        self.grid = self.sim.grid
        self.n_modes = sc.control.n_modes
        self.total_delay = sc.loop.total_delay
        self.period = period
        self.fail_at = fail_at
        self._cv = threading.Condition()
        self._cmd = torch.zeros((1,) + tuple(self.grid.shape))
        self._new_cmd = False
        self._obs = None
        self._n = 0  # frames published
        self._read = 0  # frame number last handed out
        self.late = 0
        self.steps_during: list[float] = []  # time of each controller step
        self._stop = False
        self._thread = None

    def _tick(self):
        t_next = time.perf_counter()
        while not self._stop:
            t_next += self.period
            time.sleep(max(0.0, t_next - time.perf_counter()))
            with self._cv:
                if not self._new_cmd:
                    self.late += 1
                self._new_cmd = False
                cmd = self._cmd.clone()
            o = self.sim.step(cmd)
            with self._cv:
                self._obs = o
                self._n += 1
                self._cv.notify_all()

    def reset(self, seed=None):
        if self._thread is None:
            self._obs = self.sim.reset(0)
            self._thread = threading.Thread(target=self._tick, daemon=True)
            self._thread.start()
        with self._cv:
            self._read = self._n
            return self._obs.clone()

    def step(self, command):
        self.steps_during.append(time.perf_counter())
        with self._cv:
            self._cmd = command.clone()
            self._new_cmd = True
            n0 = self._n
            if not self._cv.wait_for(lambda: self._n > n0, timeout=2.0):
                raise TimeoutError("the clocked plant published no frame within 2 s")
            self._read = self._n
            o = self._obs.clone()
        if self.fail_at is not None and len(self.steps_during) >= self.fail_at:
            raise ConnectionError("residual stream gone")
        return o

    def metrics(self):
        return self.sim.metrics()

    def frame_counters(self):
        with self._cv:
            return {"late_frames": float(self.late), "dropped_frames": float(self._n - len(self.steps_during))}

    def close(self):
        self._stop = True
        if self._thread is not None:
            self._thread.join()


@pytest.fixture
def clocked():
    plants = []

    def make(**kw):
        p = ClockedPlant(**kw)
        plants.append(p)
        return p

    yield make
    for p in plants:
        p.close()


def test_plant_clock_attribute():
    sc = get_scenario("tiny")
    assert plant_clock(AOSystem(sc)) == "lockstep"  # a simulator waits for its command

    class Odd:
        clock = "sometimes"

    with pytest.raises(PipelineError, match="clock"):
        plant_clock(Odd())


def test_bridge_keeps_the_loop_running_while_the_caller_works(clocked):
    plant = clocked()
    loop = ControlLoop(plant, k=3)
    loop.reset(0)
    with LoopBridge(loop, IntegratorController(0.5), min_frames=5) as b:
        time.sleep(0.3)  # a "training round": the bench keeps running
    # at 500 Hz, 0.3 s is ~150 frames; the bridge ran most of them (a loaded machine loses some)
    assert b.frames >= 40, b.stats()
    assert b.stats()["bridge_frames"] == b.frames and b.mean_obs_sq > 0
    assert math.isfinite(b.residual_rms_nm)
    t = plant.steps_during
    assert max(b - a for a, b in zip(t, t[1:])) < 0.2  # never left open for long


def test_bridge_runs_its_minimum_frames_and_is_a_noop_when_disabled(clocked):
    plant = clocked()
    loop = ControlLoop(plant, k=3)
    loop.reset(0)
    with LoopBridge(loop, IntegratorController(0.5), min_frames=7) as b:
        pass  # an instant boundary still refills the history
    assert b.frames >= 7
    t0 = loop.t
    with LoopBridge(loop, IntegratorController(0.5), min_frames=7, enabled=False) as off:
        time.sleep(0.05)
    assert loop.t == t0 and off.stats() == {}


def test_bridge_hands_a_plant_error_to_the_caller(clocked):
    plant = clocked(fail_at=4)
    loop = ControlLoop(plant, k=1)
    loop.reset(0)
    with pytest.raises(ConnectionError, match="residual stream"):
        with LoopBridge(loop, IntegratorController(0.5), min_frames=2):
            time.sleep(0.2)


def _po(**kw):
    # the tiny preset (its integrator.scan_frames = 100, against cpu's 1000 in the copy this replaced, is read by
    # the main job's gain scan only, which an agent built here never runs)
    return get_preset("tiny", [f"{k}={v}" for k, v in kw.items()])


def test_sync_training_on_a_free_running_plant_keeps_the_loop_closed(clocked):
    """The sync round (slowed to >= 0.5 s) runs while the integrator closes the loop; the next episode's
    history is fresh; late frames and the jitter are counted per episode; the fast guard is on."""
    plant = clocked()
    agent = PO4AOAgent(
        _po(), plant, plant.n_modes, 0.5, seed=0, trainer_factory=functools.partial(SlowTrainer, sleep_s=0.1)
    )
    assert agent.free_running and agent.guard.fast_factor == agent.rt.guard_free_fast_factor > 1
    agent.reset()
    rows = agent.run()
    assert [r["phase"] for r in rows] == ["warmup"] * 2 + ["po4ao"] * 3
    k_min = 2 + 1 + plant.total_delay
    for prev, r in zip(rows, rows[1:]):
        assert r["bridge_frames"] >= k_min, r  # every boundary was bridged, the history refilled
        assert r["bridge_s"] >= prev.get("train_s", 0.0) * 0.9, (prev, r)  # ... for the whole training round
        assert math.isfinite(r["bridge_mean_obs_sq"])
    for r in rows:
        assert {"late_frames", "dropped_frames", "late_fraction"} <= r.keys(), r
        assert 0 <= r["late_fraction"] <= 1
    # no gap between two controller steps as long as a training round (>= 0.5 s a round)
    t = plant.steps_during
    assert max(b - a for a, b in zip(t, t[1:])) < 0.2


def test_every_episode_boundary_is_bridged_end_to_end(clocked):
    """From an episode's last frame to the next one's first, the integrator holds the loop: the row's
    bookkeeping, the training round and the checkpoint all run while the bridge does; the DM waits only for
    the hand-over itself (``handover_s``)."""
    plant = clocked()
    agent = PO4AOAgent(_po(), plant, plant.n_modes, 0.5, seed=0)
    live = []
    for name in ("_finish", "take_newest_weights", "_pretrain"):
        f = getattr(agent, name)

        def spy(*a, _f=f, _n=name, **kw):
            live.append((_n, agent._live_bridge is not None and agent._live_bridge.running))
            return _f(*a, **kw)

        setattr(agent, name, spy)
    episode_done = agent.training.episode_done
    agent.training.episode_done = lambda *a, **kw: (
        live.append(("episode_done", agent._live_bridge is not None and agent._live_bridge.running)),
        episode_done(*a, **kw),
    )[1]
    agent.reset()
    rows = agent.run()
    assert {n for n, _ in live} == {"_finish", "take_newest_weights", "_pretrain", "episode_done"}
    assert all(on for _, on in live), live
    assert agent._live_bridge is None  # stopped when run() returns: the loop is the caller's again
    for r in rows[1:]:
        assert r["bridge_frames"] >= 2 + 1 + plant.total_delay and 0 <= r["handover_s"] < 0.5, r


def test_the_job_holds_a_bench_loop_closed_while_it_builds_the_agent(clocked, tmp_path, monkeypatch):
    """Between the gain scan and the integrator reference the job builds PO4AO's agent (2 s on a first run:
    torch's optimiser imports): on a free-running plant the best-gain integrator holds the loop meanwhile."""
    import gc

    from po4ao.jobs import main as job_main
    from po4ao.jobs.main import RunConfig, RunSpec, run_job

    built, frozen = [], []

    class SlowAgent(job_main.PO4AOAgent):
        def __init__(self, *a, **kw):
            built.append(time.perf_counter())
            time.sleep(0.6)  # a slow build, as the first one of a process is
            super().__init__(*a, **kw)
            built.append(time.perf_counter())
            frozen.append(gc.get_freeze_count())

    monkeypatch.setattr(job_main, "PO4AOAgent", SlowAgent)
    plant = clocked()
    over = ["rl.episodes=1", "rl.warmup_episodes=2", "replay.warmup_buffer_episodes=2", "rl.episode_length=60"]
    cfg = RunConfig(
        run=RunSpec(scenario="tiny", seed=0),
        po4ao=get_preset("tiny", over + ["integrator.scan_frames=50"]),
        scenario=get_scenario("tiny", ["loop.extra_delay_frames=1"]),
    )
    logs = []
    run_job(cfg, tmp_path / "run", progress=False, log=logs.append, plant=plant)
    assert any("keeps the loop closed until the integrator reference" in m for m in logs), logs
    t = [x for x in plant.steps_during if built[0] - 0.05 <= x <= built[1] + 0.05]
    assert len(t) > 50 and t[0] - built[0] < 0.05 and built[1] - t[-1] < 0.05, (built, t[:3], t[-3:])
    assert max(b - a for a, b in zip(t, t[1:])) < 0.1  # the 0.6 s build was bridged, with no gap of note
    # the heap was frozen before the bench's first frame (full collections hold the GIL), and is not after the job
    assert frozen[0] > 0 and gc.get_freeze_count() == 0


def test_the_guard_hands_over_when_po4ao_does_not_keep_up(clocked):
    """A policy that takes 2.5 frame periods per frame (a hook sleeping 5 ms on a 2 ms bench): most of
    the bench's frames are late, the late rule trips the guard within its window, and says why."""
    plant = clocked()
    slow = {"on": False}

    def lag(t, o):
        if slow["on"]:
            slow.setdefault("first_t", t)  # the first frame of the first policy episode
            time.sleep(0.005)

    logs = []
    # only the late rule (and the slow rule's 50 frames) may trip: the late frames also raise ‖o‖², and the
    # fast rule could otherwise trip first on a loaded machine
    agent = PO4AOAgent(
        _po(**{"realtime.guard_late_window": 20, "realtime.guard_free_fast_factor": 0}),
        plant,
        plant.n_modes,
        0.5,
        seed=0,
        frame_hooks=[lag],
        log=logs.append,
    )
    agent.reset()
    agent.run(episodes=2)  # the warm-up, on time
    slow["on"] = True
    rows = agent.run(episodes=3)
    r = rows[-1]
    assert r["phase"] == "po4ao" and r["late_fraction"] > 0.3, r
    assert r["guard_late_trip"] == r["guard_trip_frames"][0] and r["guard_tripped"]
    assert r["guard_trip_frames"][0] - slow["first_t"] <= 2 * 20 + 1  # within the first two windows of the episode
    assert any("does not keep up" in m for m in logs)


def test_lockstep_plant_is_never_bridged():
    sc = get_scenario("tiny", ["loop.extra_delay_frames=1"])
    agent = PO4AOAgent(_po(), AOSystem(sc), sc.control.n_modes, 0.5, seed=0)
    assert not agent.free_running and agent.guard.fast_factor == 0
    agent.reset()
    rows = agent.run()
    assert not any("bridge_frames" in r or "late_frames" in r for r in rows)


def test_keep_closed_off_leaves_the_dm_frozen_while_training(clocked):
    plant = clocked()
    agent = PO4AOAgent(
        _po(**{"realtime.keep_closed": "false"}),
        plant,
        plant.n_modes,
        0.5,
        seed=0,
        trainer_factory=functools.partial(SlowTrainer, sleep_s=0.1),
    )
    agent.reset()
    rows = agent.run()
    assert not any("bridge_frames" in r for r in rows)
    t = plant.steps_during
    assert max(b - a for a, b in zip(t, t[1:])) >= 0.2  # the measured alternative: the loop open while training


def test_job_against_the_clocked_emulator_accounts_for_every_frame(tmp_path, capsys):
    """``po4ao run --backend rtc`` against ``po4ao bench-emulator --hz 250`` in its own process: late, dropped
    and stale frames per episode and in the summary, the loop bridged between episodes, the true residual
    leading the summary."""
    from po4ao.cli import main
    from po4ao.rtc.emulator import EmulatorProcess

    with EmulatorProcess("tiny", ["loop.extra_delay_frames=1"], seed=2, hz=250, idle_timeout_s=600) as emu:
        assert 'clock = "free"' in emu.bench.read_text()
        args = [
            "run",
            "--backend",
            "rtc",
            "--bench",
            str(emu.bench),
            "--scenario",
            "tiny",
            "--preset",
            "tiny",
            "--heldout-frames",
            "0",
            "--seed",
            "1",
            "--out",
            str(tmp_path / "run"),
            "--json",
        ]
        for o in ["rl.episode_length=100", "integrator.gain=0.4"]:  # a given gain: no scan
            args += ["--set", o]
        assert main(args) == 0, emu.log_text()[-2000:]
    s = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    rows = [json.loads(line) for line in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    for r in rows:
        assert {
            "late_frames",
            "dropped_commands",
            "late_commands",
            "stale_frames",
            "late_fraction",
            "frame_jitter_us",
            "frame_interval_us",
        } <= r.keys(), r
        assert 2000 < r["frame_interval_us"] < 40000  # the bench's 4 ms clock, as po4ao saw it
    assert all(r["bridge_frames"] >= 2 + 1 + 2 for r in rows[1:])
    assert s["headline_metric"] == "true_residual" and "late_fraction" in s and s["bridge_frames"] > 0
    assert "late_frames" in s and "dropped_commands" in s and "stale_frames" in s


# ------------------------------------------------------------------------------ safe stop and start
def test_noise_gain_matches_the_open_loop_sum_and_grows_with_the_gain():
    from po4ao.control.integrator import noise_gain

    # g = 0: the noise integrates with the leak alone, o_t = -l^(t-d): sum l^2t = 1 / (1 - l^2)
    assert noise_gain(0.0, 0.9, 2) == pytest.approx(1 / (1 - 0.81), rel=1e-6)
    # too low a gain lets the noise accumulate, too high a gain rings: a minimum near g = 0.5 at d = 2
    g = [noise_gain(x, 0.99, 2) for x in (0.2, 0.5, 0.8)]
    assert g[0] > g[1] < g[2]
    # with 2 frames of delay the roots of z^2 - l z + g are complex with |z|^2 = g: unstable beyond g = 1
    assert math.isfinite(noise_gain(0.98, 0.99, 2)) and math.isinf(noise_gain(1.02, 0.99, 2))


def test_warmup_excess_prediction_matches_the_simulator():
    """The printed expectation (σ² n_valid × noise gain) against the measured warm-up excess on tiny."""
    from po4ao.backends import make_plant

    sc = get_scenario("tiny", ["loop.extra_delay_frames=1"])
    po = _po(**{"rl.warmup_episodes": 1, "replay.warmup_buffer_episodes": 1, "rl.episode_length": 1500})
    plant = make_plant(sc, "embedded", batch=1)
    ref = ControlLoop(plant, leak=po.integrator.leak)
    ref.reset(4)
    base = float(ref.run(IntegratorController(0.5), 1500).obs_sq[300:].double().mean())
    agent = PO4AOAgent(po, plant, sc.control.n_modes, 0.5, seed=0)
    agent.set_guard_reference(base)
    ex = agent.warmup_excess()
    agent.loop.reset(4)
    agent.noise.sigma = ex["sigma_first"]
    noisy = float(agent.loop.run(agent.integrator, 1500).obs_sq[300:].double().mean())
    measured = (noisy - base) / base
    assert measured == pytest.approx(ex["ratio_first"] - 1, rel=0.35), (measured, ex)


def test_warmup_max_ratio_lowers_the_noise():
    sc = get_scenario("tiny", ["loop.extra_delay_frames=1"])
    agent = PO4AOAgent(_po(**{"safety.warmup_max_ratio": 1.2}), AOSystem(sc), sc.control.n_modes, 0.5, seed=0)
    agent.set_guard_reference(1e-4)  # a quiet loop: the paper's 2% noise would be many times its level
    ex = agent.warmup_excess()
    assert ex["ratio_first"] == pytest.approx(1.2, rel=1e-6) and ex["ratio_last"] <= 1.2 + 1e-9


@pytest.mark.parametrize("how", ["zero", "hold"])
def test_the_bench_dm_is_left_safe_when_the_job_fails(tmp_path, how):
    """A NaN residual frame mid-run stops the job (exit 1); with safety.dm_on_exit = zero the DM stream then
    holds a zero command, with hold po4ao's last one."""
    import numpy as np
    from test_rtc_e2e import FaultyEmulator, _small_run

    from po4ao.cli import main
    from po4ao.rtc.bench import load_bench
    from po4ao.rtc.stream import open_stream

    (tmp_path / "shm").mkdir()
    with FaultyEmulator("tiny", faults={500: "nan"}, directory=tmp_path / "shm", seed=1, idle_timeout_s=60) as emu:
        args = _small_run(emu.bench, tmp_path / "run") + ["--set", f"safety.dm_on_exit={how}"]
        assert main(args) == 1
        b = load_bench(emu.bench)
        dm = open_stream(b.port, b.dm, b.directory)
        v, _ = dm.read()
        dm.close()
    if how == "zero":
        assert not np.any(v)
    else:
        assert np.any(v)


def test_bench_file_delay_frames_and_clock_are_read_and_checked(tmp_path):
    from po4ao.config import ConfigError
    from po4ao.geometry import circular_actuator_mask
    from po4ao.rtc.bench import load_bench, write_bench

    p = write_bench(tmp_path / "b.toml", residual="r", dm="d", mask=circular_actuator_mask(6))
    assert load_bench(p).delay_frames is None and load_bench(p).clock == "free"
    text = p.read_text().replace("[grid]\n", "[grid]\ndelay_frames = 3\n")
    p.write_text(text)
    assert load_bench(p).delay_frames == 3
    p.write_text(text.replace("delay_frames = 3", "delay_frames = 0"))
    with pytest.raises(ConfigError, match="grid.delay_frames"):
        load_bench(p)
    p.write_text(text.replace('clock = "free"', 'clock = "sometimes"'))
    with pytest.raises(ConfigError, match="streams.clock"):
        load_bench(p)
