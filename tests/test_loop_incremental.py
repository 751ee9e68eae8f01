"""The real ControlLoop drives the incremental control step: after_write, the plant split, timing, pinning."""

from __future__ import annotations

import os
import threading
import time

import numpy as np
import pytest
import torch

from po4ao.agent.inference import PolicyController
from po4ao.agent.safety import DivergenceGuard, GuardedController
from po4ao.agent.timing import CorePinning, LatencyRecorder
from po4ao.agent.training import ParallelTraining, TrainingSpec
from po4ao.backends import make_plant
from po4ao.config import ConfigError, apply_overrides
from po4ao.control.integrator import IntegratorController
from po4ao.geometry import circular_actuator_mask
from po4ao.learning.config import get_preset
from po4ao.learning.models import Policy
from po4ao.learning.replay import EpisodeBuffer
from po4ao.loop import ControlLoop
from po4ao.sim import get_scenario

#: float32 tolerance of the split first layer, relative to the action scale (tests/test_incremental_policy.py)
RTOL_SCALE = 1e-5
K = 3


def _plant():
    return make_plant(get_scenario("tiny", ["loop.extra_delay_frames=1"]), "embedded", batch=1)


def _policy(grid, k: int = K, seed: int = 0) -> Policy:
    """A policy that does something (last layer not zero), initialised from its own generator."""
    g = torch.Generator().manual_seed(seed)
    pol = Policy(grid.mask, k, grid.projector(get_scenario("tiny").control.n_modes), 8, 0.2, 0.4)
    with torch.no_grad():
        for conv in (pol.conv1, pol.conv2, pol.conv3):
            bound = 1.0 / (conv.in_channels * 9) ** 0.5
            conv.weight.uniform_(-bound, bound, generator=g)
            conv.bias.normal_(0, 0.01, generator=g)
        pol.conv3.weight.mul_(0.1)
    pol.set_scales(0.05, 0.02)
    return pol


class _Shadow:
    """Wraps a controller; checks every action against the full forward on the same history."""

    def __init__(self, ctrl, ref: torch.nn.Module):
        self.ctrl, self.ref = ctrl, ref
        self.err = self.scale = 0.0
        self.actions: list[torch.Tensor] = []
        self.calls: list[str] = []
        if hasattr(ctrl, "after_write"):
            self.after_write = self._after_write

    def act(self, history):
        a = self.ctrl.act(history)
        full = self.ref(history.state().clone())
        self.err = max(self.err, float((a - full).abs().max()))
        self.scale = max(self.scale, float(full.abs().max()))
        self.actions.append(a.clone())
        self.calls.append("act")
        return a

    def _after_write(self, history, action):
        self.calls.append("after_write")
        self.ctrl.after_write(history, action)


def test_the_control_loop_uses_the_precomputed_path_and_keeps_the_actions():
    acts = {}
    for incremental in (True, False):
        plant = _plant()
        pol = _policy(plant.grid)
        ctrl = PolicyController(pol, incremental=incremental)
        shadow = _Shadow(ctrl, pol)
        loop = ControlLoop(plant, k=K)
        loop.reset(0)
        loop.run(shadow, 120)
        loop.reset(1)  # the loop's reset between episodes: one frame catches up, then precomputed again
        loop.run(shadow, 80)
        assert shadow.err <= RTOL_SCALE * shadow.scale and shadow.scale > 1e-3
        acts[incremental] = torch.stack(shadow.actions)
        if incremental:
            inc = ctrl.incremental
            assert inc.precomputed + inc.caught_up == 200
            assert inc.caught_up == 2  # the first frame after each reset
            assert inc.precomputed >= 0.9 * 200
            assert shadow.calls[:4] == ["act", "after_write", "act", "after_write"]
        else:
            assert "after_write" in shadow.calls  # a no-op on the full forward, still called
    # the two closed loops see the same turbulence: same actions up to float32 rounding
    scale = float(acts[False].abs().max())
    assert float((acts[True][:40] - acts[False][:40]).abs().max()) <= 1e-4 * scale


def test_guarded_controller_forwards_after_write_and_falls_back():
    plant = _plant()
    pol = _policy(plant.grid)
    ctrl = PolicyController(pol)
    guard = DivergenceGuard(reference=1.0, factor=10.0, frames=5)
    guarded = GuardedController(ctrl, IntegratorController(0.4), guard)
    shadow = _Shadow(ctrl, pol)
    guarded.policy = shadow  # the guard's policy, checked against the full forward
    loop = ControlLoop(plant, k=K)
    loop.reset(0)
    loop.run(guarded, 60, frame_hook=guard.frame_hook)
    assert not guard.tripped
    assert ctrl.incremental.precomputed == 59 and ctrl.incremental.caught_up == 1
    assert shadow.err <= RTOL_SCALE * shadow.scale
    guard.tripped = True  # the integrator takes over: the policy neither acts nor precomputes
    n = len(shadow.calls)
    loop.run(guarded, 10)
    assert len(shadow.calls) == n
    guard.rearm()
    ctrl.load(pol.state_dict())  # re-armed at an accepted swap: the partial is recomputed once
    loop.run(guarded, 20)
    assert ctrl.incremental.caught_up == 2 and ctrl.incremental.precomputed == 59 + 19
    assert shadow.err <= RTOL_SCALE * shadow.scale


class _SplitPlant:
    """An in-process plant with the optional write_command/read_observation split."""

    def __init__(self, inner, log: list):
        self.inner, self.log = inner, log
        self.grid, self.batch = inner.grid, inner.batch
        self._cmd = None

    def reset(self, seed=None):
        return self.inner.reset(seed)

    def step(self, command):
        raise AssertionError("the loop must use the split")

    def write_command(self, command):
        self.log.append("write")
        self._cmd = command

    def read_observation(self):
        self.log.append("read")
        return self.inner.step(self._cmd)


def test_a_split_plant_gets_the_precompute_between_write_and_read_with_the_same_result():
    log: list = []
    obs = {}
    for split in (True, False):
        plant = _SplitPlant(_plant(), log) if split else _plant()
        pol = _policy(plant.grid)
        ctrl = PolicyController(pol)
        aw = ctrl.after_write

        def after_write(history, action, aw=aw):
            log.append("after_write")
            aw(history, action)

        ctrl.after_write = after_write
        loop = ControlLoop(plant, k=K)
        loop.reset(0)
        obs[split] = loop.run(ctrl, 30).obs_sq
        assert ctrl.incremental.precomputed == 29
        if split:
            assert log[:6] == ["write", "after_write", "read"] * 2
    assert torch.equal(obs[True], obs[False])  # the split changes when, not what


def test_rtc_plant_split_writes_the_dm_before_the_precompute(tmp_path, monkeypatch):
    from po4ao.rtc.bench import write_bench
    from po4ao.rtc.isio import IsioStream
    from po4ao.rtc.plant import RTCPlant

    shm = tmp_path / "shm"
    shm.mkdir()
    monkeypatch.setenv("MILK_SHM_DIR", str(shm))
    mask = circular_actuator_mask(6)
    nv = int(mask.sum())
    res = IsioStream.create("res", (nv,), np.float32, shm)
    dm = IsioStream.create("dm", (nv,), np.float32, shm)
    path = write_bench(tmp_path / "bench.toml", residual="res", dm="dm", mask=mask, directory=str(shm), timeout_s=0.5)
    g = torch.Generator().manual_seed(3)
    res.write((torch.randn(nv, generator=g) * 0.05).numpy())
    plant = RTCPlant(bench=path)
    pol = Policy(plant.grid.mask, 2, plant.grid.projector(nv), 4, 0.2, 0.3)
    pol.set_scales(0.05, 0.02)
    ctrl = PolicyController(pol)
    seen = []
    aw = ctrl.after_write

    def after_write(history, action):
        seen.append(int(dm.cnt0))  # the command of this frame is on the DM stream already
        aw(history, action)
        res.write((torch.randn(nv, generator=g) * 0.05).numpy())  # the RTC's next frame arrives

    ctrl.after_write = after_write
    loop = ControlLoop(plant, k=2)
    loop.reset(None)
    loop.run(ctrl, 12, metrics=False)
    assert seen == list(range(1, 13))
    assert ctrl.incremental.precomputed == 11 and plant.stats.steps == 12
    # step is write_command + read_observation; a frame written before the command is not its measurement
    res.write(np.full(nv, 1.0, np.float32))
    plant.write_command(torch.zeros(1, 6, 6))
    res.write(np.zeros(nv, np.float32))
    assert float(plant.read_observation().abs().sum()) == 0 and int(dm.cnt0) == 13
    plant.close()


class _SlowPrecompute:
    """A controller whose after_write takes a known time."""

    def __init__(self, inner, sleep_s: float):
        self.inner, self.sleep_s = inner, sleep_s

    def act(self, history):
        return self.inner.act(history)

    def after_write(self, history, action):
        t = time.perf_counter() + self.sleep_s
        while time.perf_counter() < t:
            pass


@pytest.mark.parametrize("split", [False, True])
def test_stamper_reports_after_write_apart_from_the_critical_path(split):
    plant = _SplitPlant(_plant(), []) if split else _plant()
    ctrl = _SlowPrecompute(IntegratorController(0.4), 0.003)
    loop = ControlLoop(plant, k=K)
    loop.reset(0)
    rec = LatencyRecorder(40)
    loop.run(ctrl, 40, stamper=rec)
    st = rec.stats()
    assert st["after_write_p50_us"] >= 3000
    assert st["p50_us"] < st["after_write_p50_us"]  # measurement -> command does not contain it
    rec.clear()
    loop.run(IntegratorController(0.4), 10, stamper=rec)
    assert rec.stats()["after_write_us"] == 0  # no after_write: nothing stamped


# ------------------------------------------------------------------------------------------ core pinning
def test_pin_cores_option_is_validated_with_clear_errors():
    cfg = get_preset("quick")
    for bad in ("0", "0:0", "x:1", "0:1,1", "-1:2", "on"):
        with pytest.raises(ConfigError) as e:
            apply_overrides(cfg, [f'realtime.pin_cores="{bad}"'])
        assert e.value.key == "realtime.pin_cores"
    assert apply_overrides(cfg, ['realtime.pin_cores="0:1"']).realtime.pin_cores == "0:1"
    assert cfg.realtime.pin_cores == "auto"
    with pytest.raises(ValueError, match=r"realtime.pin_cores.*\[7\] not available.*\[0, 1\]"):
        CorePinning("0:7", available={0, 1})
    with pytest.raises(ValueError, match="realtime.pin_cores"):
        CorePinning("1:1")


def test_pinning_is_a_no_op_on_one_core_and_off():
    for spec, avail in (("auto", {0}), ("off", {0, 1, 2}), ("auto", set())):
        p = CorePinning(spec, available=avail)
        assert not p.active and p.training is None
        p.pin_control()
        p.pin_training()
        p.restore()
        assert not p.pinned
    p = CorePinning("auto", available={2, 3, 5})
    assert (p.control, p.training) == (2, (3, 5))


@pytest.mark.skipif(
    not hasattr(os, "sched_setaffinity") or len(os.sched_getaffinity(0)) < 2,
    reason="needs 2 cores and os.sched_setaffinity",
)
def test_pinning_applies_to_the_calling_thread_only_and_is_restored():
    before = os.sched_getaffinity(0)
    p = CorePinning("auto")
    out = {}

    def control():
        p.pin_control()
        out["control"] = os.sched_getaffinity(0)
        p.restore()
        out["restored"] = os.sched_getaffinity(0)

    def training():
        p.pin_training()
        out["training"] = os.sched_getaffinity(0)

    for fn in (control, training):
        t = threading.Thread(target=fn)
        t.start()
        t.join()
    assert out["control"] == {p.control} and out["training"] == set(p.training)
    assert out["restored"] == before and os.sched_getaffinity(0) == before


@pytest.mark.skipif(
    not hasattr(os, "sched_setaffinity") or len(os.sched_getaffinity(0)) < 2,
    reason="needs 2 cores and os.sched_setaffinity",
)
def test_parallel_training_pins_the_loop_and_the_worker_and_restores():
    cfg = get_preset("quick")
    plant = _plant()
    grid = plant.grid
    k, T = cfg.mdp.n_history, cfg.rl.episode_length
    warm, replay = EpisodeBuffer(2, T, grid.shape, k), EpisodeBuffer(2, T, grid.shape, k)
    spec = TrainingSpec(cfg=cfg, mask=grid.mask.clone(), projector=grid.projector(4).clone(), skip_gain=0.4, seed=0)
    before = os.sched_getaffinity(0)
    tr = ParallelTraining("thread", spec, warm, replay)
    assert tr.pinning.active
    seen = {}
    tr._start(pretrain=False)  # the worker trains nothing until an episode completes
    try:
        seen["loop"] = os.sched_getaffinity(0)
        deadline = time.monotonic() + 10
        tid = None
        while tid is None and time.monotonic() < deadline:
            tid = getattr(tr.worker._handle, "native_id", None)
        time.sleep(0.05)
        seen["worker"] = os.sched_getaffinity(tid)
    finally:
        tr.stop()
    assert seen["loop"] == {tr.pinning.control} and seen["worker"] == set(tr.pinning.training)
    assert os.sched_getaffinity(0) == before
