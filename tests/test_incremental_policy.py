"""The incremental control step (history part of the first layer precomputed) equals the full forward."""

from __future__ import annotations

import pytest
import torch

from po4ao.agent.inference import IncrementalStep, PolicyController
from po4ao.backends import make_plant
from po4ao.control.history import CommandIntegrator, History
from po4ao.learning.models import Policy
from po4ao.loop import ControlLoop
from po4ao.sim import get_scenario

#: float32 tolerance of the split first layer, relative to the action scale of the run
RTOL_SCALE = 1e-5


def _mask(n: int = 8) -> torch.Tensor:
    m = torch.ones(n, n)
    m[0, 0] = m[0, -1] = m[-1, 0] = m[-1, -1] = 0
    return m


def _policy(k: int, mask: torch.Tensor, filters: int = 8, skip: float | None = 0.3, seed: int = 0) -> Policy:
    """A trained-looking policy: every layer at torch's default scale (last one not zero), random
    biases, non-trivial input scales and a rank-n/2 modal projector."""
    n = int(mask.sum())
    g = torch.Generator().manual_seed(seed)
    q, _ = torch.linalg.qr(torch.randn(n, n, generator=g))
    proj = q[:, : n // 2] @ q[:, : n // 2].T
    pol = Policy(mask, k, proj, filters, 0.2, skip)
    with torch.no_grad():
        for conv in (pol.conv1, pol.conv2, pol.conv3):
            bound = 1.0 / (conv.in_channels * 9) ** 0.5  # torch's default init, from our generator
            conv.weight.uniform_(-bound, bound, generator=g)
            conv.bias.normal_(0, 0.05, generator=g)
    pol.set_scales(0.05, 0.02)
    return pol


class _Frames:
    """Observations of a fake plant, and the frame order of ControlLoop with ``after_write``."""

    def __init__(self, mask: torch.Tensor, batch: int, seed: int = 1):
        self.mask, self.batch = mask, batch
        self.g = torch.Generator().manual_seed(seed)

    def obs(self) -> torch.Tensor:
        return torch.randn((self.batch,) + tuple(self.mask.shape), generator=self.g) * 0.05 * self.mask


def _drive(
    ctrl: PolicyController,
    ref: torch.nn.Module,
    hist: History,
    frames: _Frames,
    n: int,
    after_write: bool = True,
    events: dict | None = None,
) -> float:
    """Run ``n`` frames; returns max |a_inc - a_full| / max |a_full| over the frames."""
    cmd = CommandIntegrator(frames.mask, frames.batch, 0.99)
    err, scale = 0.0, 0.0
    events = events or {}
    with torch.inference_mode():
        for t in range(n):
            if t in events:
                events[t]()
            a = ctrl.act(hist).clone()
            full = ref(hist.state().clone())
            err = max(err, float((a - full).abs().max()))
            scale = max(scale, float(full.abs().max()))
            cmd.update(a)
            if after_write:
                ctrl.after_write(hist, a)
            hist.push_action(a)
            hist.push_obs(frames.obs())
    assert scale > 1e-3  # the policy does something
    return err / scale


@pytest.mark.parametrize("k", [1, 2, 4, 7, 16])
@pytest.mark.parametrize("skip", [0.3, None])
@pytest.mark.parametrize("batch", [1, 3])
def test_incremental_equals_full_forward_over_many_frames(k, skip, batch):
    mask = _mask()
    pol = _policy(k, mask, skip=skip)
    ctrl = PolicyController(pol)
    assert ctrl.incremental is not None and ctrl.backend == "eager+incremental"
    frames = _Frames(mask, batch)
    hist = History(batch, mask.shape, k)
    hist.reset(frames.obs())
    n = 3 * (k + 1) + 5  # the rings wrap around several times
    assert _drive(ctrl, pol, hist, frames, n) <= RTOL_SCALE
    inc = ctrl.incremental
    assert inc.caught_up == 1 and inc.precomputed == n - 1  # only the first frame had no precompute


@pytest.mark.parametrize("k", [32, 64])
def test_incremental_equals_full_forward_at_paper_size(k):
    mask = _mask(24)
    pol = _policy(k, mask, filters=64)
    ctrl = PolicyController(pol)
    frames = _Frames(mask, 1)
    hist = History(1, mask.shape, k)
    hist.reset(frames.obs())
    assert _drive(ctrl, pol, hist, frames, 2 * (k + 1) + 3) <= RTOL_SCALE
    assert ctrl.incremental.caught_up == 1


def test_reset_set_state_and_new_weights_invalidate_the_partial():
    k, mask = 4, _mask()
    pol = _policy(k, mask)
    ctrl = PolicyController(pol)
    frames = _Frames(mask, 1)
    hist = History(1, mask.shape, k)
    hist.reset(frames.obs())
    snap = {}
    other = _policy(k, mask, seed=5)
    other.set_scales(0.03, 0.04)

    def new_weights():
        ctrl.load(other.state_dict())
        ref_holder[0] = other

    ref_holder = [pol]

    class Ref(torch.nn.Module):  # the reference follows the installed weights
        def forward(self, s):
            return ref_holder[0](s)

    # k(k+1) - 1 = 19: a reset right after frame 19 leaves the ring pointers where one frame would
    events = {
        20: lambda: hist.reset(frames.obs()),
        23: lambda: snap.update(s=hist.get_state()),
        30: lambda: hist.set_state(snap["s"]),
        35: lambda: hist.reset(None),
        41: new_weights,
    }
    for t in range(42, 90, 7):
        events[t] = (lambda: hist.reset(frames.obs())) if t % 2 else (lambda: hist.set_state(hist.get_state()))
    assert _drive(ctrl, Ref(), hist, frames, 100, events=events) <= RTOL_SCALE
    inc = ctrl.incremental
    assert inc.caught_up == 1 + len(events) - 1 and inc.precomputed == 100 - inc.caught_up  # get_state writes nothing


def test_precomputed_and_caught_up_actions_are_bit_identical():
    """Whether the loop calls after_write changes when the work is done, not the action."""
    k, mask = 8, _mask()
    pol = _policy(k, mask)
    a_ctrl, b_ctrl = PolicyController(pol), PolicyController(pol)
    frames = _Frames(mask, 2)
    hist = History(2, mask.shape, k)
    hist.reset(frames.obs())
    with torch.inference_mode():
        for _ in range(25):
            a = a_ctrl.act(hist).clone()
            b = b_ctrl.act(hist)
            assert torch.equal(a, b)
            a_ctrl.after_write(hist, a)
            hist.push_action(a)
            hist.push_obs(frames.obs())
    assert a_ctrl.incremental.precomputed == 24 and b_ctrl.incremental.caught_up == 25


def test_a_different_pushed_action_is_detected():
    k, mask = 3, _mask()
    pol = _policy(k, mask)
    ctrl = PolicyController(pol)
    frames = _Frames(mask, 1)
    hist = History(1, mask.shape, k)
    hist.reset(frames.obs())
    with torch.inference_mode():
        for t in range(12):
            a = ctrl.act(hist).clone()
            torch.testing.assert_close(a, pol(hist.state()), atol=RTOL_SCALE * 0.2, rtol=0)
            ctrl.after_write(hist, a)
            hist.push_action(a * 0.5 if t % 3 == 0 else a)  # e.g. a guard's fallback action
            hist.push_obs(frames.obs())
    assert ctrl.incremental.caught_up == 1 + 4


def test_history_built_in_inference_mode_falls_back_to_catching_up():
    k, mask = 2, _mask()
    pol = _policy(k, mask)
    ctrl = PolicyController(pol)
    frames = _Frames(mask, 1)
    with torch.inference_mode():
        hist = History(1, mask.shape, k)  # inference tensors: no version counters
        hist.reset(frames.obs())
    assert _drive(ctrl, pol, hist, frames, 10) <= RTOL_SCALE
    assert ctrl.incremental.precomputed == 0 and ctrl.incremental.caught_up == 10


def test_full_forward_where_the_structure_does_not_allow_the_split():
    mask = _mask()
    pol = _policy(2, mask)

    class OtherHead(Policy):
        def forward(self, state):
            return super().forward(state) * 0.5

    exotic = OtherHead(mask, 2, torch.eye(int(mask.sum())), 8)
    assert not IncrementalStep.supports(exotic)
    assert PolicyController(exotic).incremental is None
    assert not IncrementalStep.supports(torch.nn.Conv2d(5, 1, 3))
    assert PolicyController(pol, incremental=False).incremental is None
    ctrl = PolicyController(pol, compile="script")
    assert ctrl.incremental is None
    hist = History(1, mask.shape, 2)
    hist.reset(_Frames(mask, 1).obs())
    with torch.inference_mode():
        ctrl.after_write(hist, torch.zeros(1, 8, 8))  # a no-op on the full forward
        torch.testing.assert_close(ctrl.act(hist), pol(hist.state()))


def test_in_the_control_loop_with_a_saved_and_loaded_policy(tmp_path):
    sc = get_scenario("tiny", ["loop.extra_delay_frames=1"])
    k = 3
    results = []
    for incremental in (True, False):
        plant = make_plant(sc, "embedded", batch=1)
        grid = plant.grid
        if incremental:
            pol = Policy(grid.mask, k, grid.projector(sc.control.n_modes), 8, 0.2, 0.4)
            with torch.no_grad():
                pol.conv3.weight.normal_(0, 0.01, generator=torch.Generator().manual_seed(0))
            pol.set_scales(0.05, 0.02)
            torch.save(pol.state_dict(), tmp_path / "policy.pt")
        loaded = Policy(grid.mask, k, grid.projector(sc.control.n_modes), 8, 0.2, 0.0)
        loaded.load_state_dict(torch.load(tmp_path / "policy.pt", weights_only=True))
        ctrl = PolicyController(loaded, incremental=incremental)
        assert (ctrl.incremental is not None) is incremental
        loop = ControlLoop(plant, k=k)
        loop.reset(0)
        res = loop.run(ctrl, 150)
        loop.reset(1)  # the loop's reset between episodes
        res2 = loop.run(ctrl, 50)
        results.append(torch.cat([res.obs_sq, res2.obs_sq]))
    inc, full = results
    assert bool(torch.isfinite(inc).all())
    torch.testing.assert_close(inc, full, rtol=1e-4, atol=1e-9)
