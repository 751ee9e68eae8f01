"""Equivalence of the optimized training paths with the reference computations (no timings)."""

import pytest
import torch

from po4ao.control.state import StateLayout
from po4ao.geometry import circular_actuator_mask, modal_projector
from po4ao.learning.config import get_preset
from po4ao.learning.replay import EpisodeBuffer, ReplayMixture
from po4ao.learning.trainer import Trainer


def _mask(n=8):
    return torch.from_numpy(circular_actuator_mask(n))


def _projector(mask, m=10, seed=0):
    g = torch.Generator().manual_seed(seed)
    return modal_projector(torch.randn(int(mask.sum()), m, generator=g))


def _cfg(**over):
    items = [
        "mdp.n_history=4",
        "mdp.horizon=4",
        "nn.filters=8",
        "nn.ensemble_size=3",
        "training.batch_size=8",
        "rl.episode_length=40",
    ] + [f"{k}={v}" for k, v in over.items()]
    return get_preset("cpu", items)


def _acting_trainer(cfg, mask, dtype=torch.float32, **kw):
    tr = Trainer(cfg, mask, _projector(mask), skip_gain=0.3, seed=0, **kw)
    tr.set_scales(0.05, 0.02)
    with torch.no_grad():  # a policy whose CNN acts (the last layer starts at zero)
        tr.policy.conv3.weight.normal_(0, 0.05, generator=torch.Generator().manual_seed(1))
    tr.policy.to(dtype)
    tr.dynamics.to(dtype)
    return tr


def _filled(capacity, n, k, t_len=40, seed=0):
    buf = EpisodeBuffer(capacity, t_len, (8, 8), k)
    g = torch.Generator().manual_seed(seed)
    for _ in range(n):
        buf.begin_episode(torch.randn(8, 8, generator=g))
        for _ in range(t_len):
            buf.append(torch.randn(8, 8, generator=g), torch.randn(8, 8, generator=g))
        buf.end_episode()
    return buf


def test_sampler_gathers_the_reference_windows():
    """The row gather returns exactly StateLayout.windows' tensors, and sample() the same
    windows for the same generator as the reference gather."""
    k = 4
    buf = _filled(5, 4, k)
    g = torch.Generator().manual_seed(3)
    e, t = buf.window_indices(64, g)
    ref = StateLayout(k).windows(buf.obs, buf.act, e, t)
    new = buf.windows(e, t)
    assert all(torch.equal(a, b) and a.shape == b.shape for a, b in zip(ref, new))
    mix = ReplayMixture(_filled(3, 3, k, seed=1), buf, 0.3)
    got = mix.sample(48, torch.Generator().manual_seed(5))
    for b in (mix.warmup, mix.replay):  # the reference gather on the same draws
        b.windows = lambda e, t, b=b: StateLayout(k).windows(b.obs, b.act, e, t)
    want = mix.sample(48, torch.Generator().manual_seed(5))
    assert all(torch.equal(a, b) for a, b in zip(got, want))


@pytest.mark.parametrize("mode", ["mean", "member0"])
@pytest.mark.parametrize("delta", ["false", "true"])
def test_split_rollout_equals_the_reference_rollout(mode, delta):
    """Split first layers = shift-and-re-evaluate: 1e-12 in float64, float rounding in float32."""
    mask = _mask()
    cfg = _cfg(**{"nn.rollout": f'"{mode}"', "nn.predict_delta": delta})
    for dtype, rel in ((torch.float64, 1e-12), (torch.float32, 1e-5)):
        tr = _acting_trainer(cfg, mask, dtype)
        states = (torch.randn(6, 9, 8, 8, generator=torch.Generator().manual_seed(2)) * 0.05 * mask).to(dtype)
        assert tr._split_applies(states)
        params = list(tr.policy.parameters())
        ref = tr.rollout_loss_reference(states)
        g_ref = torch.autograd.grad(ref, params)
        new = tr.rollout_loss(states)
        g_new = torch.autograd.grad(new, params)
        assert float(new.detach()) == pytest.approx(float(ref.detach()), rel=rel)
        for a, b in zip(g_ref, g_new):
            assert float((a - b).norm()) <= rel * float(a.norm()) + 1e-30


def test_a_trainable_path_with_a_fit_learns_only_from_the_fit_on_and_a_checkpoint_keeps_that():
    """nn.linear_path_trainable with a fit: the path stays zero (out of the optimiser) until the fitted law is
    in the policy, then learns; a reset after a change takes it out again; load_state_dict restores either."""
    mask = _mask()
    n = int(mask.sum())
    modes = torch.linalg.qr(torch.randn(n, 10, generator=torch.Generator().manual_seed(6), dtype=torch.float64))[0]
    over = {"nn.linear_path": "true", "nn.linear_path_trainable": "true", "nn.linear_path_fit_episodes": "2"}

    def trainer():
        return Trainer(_cfg(**over), mask, modal_projector(modes.float()), seed=0, modes=modes.float())

    def in_optimiser(tr):
        return any(p is tr.policy.lin_weight for grp in tr.opt_policy.param_groups for p in grp["params"])

    tr = trainer()
    assert not tr.policy.lin_weight.requires_grad and not in_optimiser(tr)  # before the fit
    with torch.no_grad():  # what fit_linear_path does with the fitted law
        tr.policy.lin_weight.normal_(0, 0.02, generator=torch.Generator().manual_seed(1))
        tr.policy.lin_fits.add_(1)
    tr._path_grad()
    tr.opt_policy = tr._policy_optimiser()
    assert tr.policy.lin_weight.requires_grad and in_optimiser(tr)
    fresh = trainer()
    fresh.load_state_dict(tr.state_dict())  # a resume after the fit: the optimiser's state fits its parameters
    assert fresh.policy.lin_weight.requires_grad and in_optimiser(fresh)
    with torch.no_grad():  # a change took the path off (reset_path_after_change: the pre-fit policy)
        tr.policy.lin_weight.zero_()
        tr.policy.lin_fits.zero_()
    tr._path_grad()
    assert not tr.policy.lin_weight.requires_grad
    over["nn.linear_path_fit_episodes"] = "0"  # no fit: the path trains from the start, as before
    assert trainer().policy.lin_weight.requires_grad


@pytest.mark.parametrize("levels", [0, 3])
def test_split_rollout_with_the_linear_path_equals_the_reference(levels):
    """nn.linear_path (and its DM-command levels): the coefficients rolled like the channels equal the
    reference's per-step projections, loss and gradients (the path's weight made trainable to check its
    gradient too)."""
    mask = _mask()
    n = int(mask.sum())
    modes = torch.linalg.qr(torch.randn(n, 10, generator=torch.Generator().manual_seed(6), dtype=torch.float64))[0]
    over = {
        "nn.linear_path": "true",
        "nn.linear_path_levels": str(levels),
        "nn.linear_path_trainable": "true",
        "nn.linear_path_fit_episodes": "2",
    }
    for dtype, rel in ((torch.float64, 1e-12), (torch.float32, 2e-5)):
        tr = Trainer(_cfg(**over), mask, modal_projector(modes.float()), skip_gain=0.3, seed=0, modes=modes.float())
        tr.set_scales(0.05, 0.02)
        g = torch.Generator().manual_seed(1)
        with torch.no_grad():
            tr.policy.conv3.weight.normal_(0, 0.05, generator=g)
            tr.policy.lin_weight.normal_(0, 0.02, generator=g)
            tr.policy.lin_fits.add_(1)  # as after the fit: from there on a trainable path learns
        tr._path_grad()
        tr.policy.to(dtype)
        tr.dynamics.to(dtype)
        g = torch.Generator().manual_seed(2)
        states = (torch.randn(6, 9, 8, 8, generator=g, dtype=torch.float64) * 0.05 * mask).to(dtype)
        commands = (torch.randn(6, 8, 8, generator=g, dtype=torch.float64) * 0.1 * mask).to(dtype) if levels else None
        assert tr._split_applies(states, commands)
        if levels:
            assert not tr._split_applies(states)  # a path that reads the command needs the commands
        params = [p for p in tr.policy.parameters() if p.requires_grad]
        assert any(p is tr.policy.lin_weight for p in params)
        ref = tr.rollout_loss_reference(states, commands)
        g_ref = torch.autograd.grad(ref, params)
        new = tr.rollout_loss(states, commands)
        g_new = torch.autograd.grad(new, params)
        assert float(new.detach()) == pytest.approx(float(ref.detach()), rel=rel)
        for a, b in zip(g_ref, g_new):
            assert float((a - b).norm()) <= rel * float(a.norm()) + 1e-30


def test_split_rollout_with_the_horizon_at_the_history_length():
    """H = k + 1 (the last step's state holds one data observation, o_t, and no data action)."""
    mask = _mask()
    cfg = _cfg(**{"mdp.n_history": 3, "mdp.horizon": 4})
    tr = _acting_trainer(cfg, mask, torch.float64)
    states = torch.randn(4, 7, 8, 8, generator=torch.Generator().manual_seed(4), dtype=torch.float64) * 0.05 * mask
    assert tr._split_applies(states)
    want = float(tr.rollout_loss_reference(states).detach())
    assert float(tr.rollout_loss(states).detach()) == pytest.approx(want, rel=1e-12)
    tr.cfg.mdp.horizon = 5  # beyond k + 1: the reference path
    assert not tr._split_applies(states)


def test_policy_steps_follow_the_reference_trajectory():
    """Default trainer vs fast_rollout=False: the same policy after a few steps (float rounding)."""
    mask = _mask()
    cfg = _cfg(**{"training.lr_policy": 3e-3})
    states = torch.randn(8, 9, 8, 8, generator=torch.Generator().manual_seed(2)) * 0.05 * mask
    fast, ref = _acting_trainer(cfg, mask), _acting_trainer(cfg, mask, fast_rollout=False)
    lf = [fast.policy_step(states) for _ in range(5)]
    lr = [ref.policy_step(states) for _ in range(5)]
    assert lf == pytest.approx(lr, rel=1e-5)
    for a, b in zip(fast.policy.parameters(), ref.policy.parameters()):
        assert torch.allclose(a, b, rtol=1e-4, atol=1e-6)


def test_members_mode_and_custom_networks_use_the_reference():
    mask = _mask()
    tr = _acting_trainer(_cfg(**{"nn.rollout": '"members"'}), mask)
    states = torch.randn(4, 9, 8, 8) * mask
    assert not tr._split_applies(states)
    tr = _acting_trainer(_cfg(), mask, fast_rollout=False)
    tr.cfg.nn.rollout = "mean"
    assert tr._split_applies(states)  # applies, but the trainer was asked for the reference
    assert torch.equal(tr.rollout_loss(states), tr.rollout_loss_reference(states))


def test_bf16_option_trains_close_to_fp32(monkeypatch):
    """precision="bf16": the losses within bf16 rounding of fp32's; float32 weights and losses."""
    import po4ao.learning.trainer as trainer_mod

    monkeypatch.setattr(trainer_mod, "cpu_has_native_bf16", lambda: True)  # the slow-CPU warning: its own test
    mask = _mask()
    cfg = _cfg()
    states = torch.randn(8, 9, 8, 8, generator=torch.Generator().manual_seed(2)) * 0.05 * mask
    a, b = _acting_trainer(cfg, mask), _acting_trainer(cfg, mask, precision="bf16")
    assert b.precision == "bf16" and a.precision == "fp32"
    la, lb = a.policy_step(states), b.policy_step(states)
    assert lb == pytest.approx(la, rel=3e-2)
    buf = _filled(3, 3, 4)
    batch = buf.sample(24, torch.Generator().manual_seed(0))
    da, db = a.dynamics_step(batch), b.dynamics_step(batch)
    assert db == pytest.approx(da, rel=3e-2)
    assert all(p.dtype == torch.float32 for p in b.policy.parameters())
    with pytest.raises(ValueError, match="precision"):
        Trainer(cfg, mask, _projector(mask), precision="fp16")


def test_bf16_on_a_cpu_without_native_bfloat16_warns(monkeypatch):
    """oneDNN emulates bf16 where the CPU lacks it (~10x slower): the trainer says so, and fp32 stays quiet."""
    import warnings

    import po4ao.learning.trainer as trainer_mod

    assert isinstance(trainer_mod.cpu_has_native_bf16(), bool)  # the real probe answers on any CPU
    mask, cfg = _mask(), _cfg()
    monkeypatch.setattr(trainer_mod, "cpu_has_native_bf16", lambda: False)
    with pytest.warns(RuntimeWarning, match="without native bfloat16"):
        Trainer(cfg, mask, _projector(mask), precision="bf16")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        Trainer(cfg, mask, _projector(mask), precision="fp32")
    monkeypatch.setattr(trainer_mod, "cpu_has_native_bf16", lambda: True)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        Trainer(cfg, mask, _projector(mask), precision="bf16")


def test_train_round_follows_the_reference_round():
    """A whole round, default vs fast_rollout=False: the dynamics bit-identical (same draws, same
    sums), the policy within float rounding."""
    mask = _mask()
    cfg = _cfg(**{"training.dynamics_steps": 4, "training.policy_steps": 3})
    data = ReplayMixture(_filled(3, 3, 4, seed=1), _filled(5, 4, 4), 0.3)
    fast, ref = _acting_trainer(cfg, mask), _acting_trainer(cfg, mask, fast_rollout=False)
    sf, sr = fast.episode_round(data), ref.episode_round(data)
    assert sf["dynamics_loss"] == sr["dynamics_loss"]
    assert sf["policy_loss"] == pytest.approx(sr["policy_loss"], rel=1e-5)
    assert all(torch.equal(p, q) for p, q in zip(fast.dynamics.parameters(), ref.dynamics.parameters()))
    for p, q in zip(fast.policy.parameters(), ref.policy.parameters()):
        assert torch.allclose(p, q, rtol=1e-4, atol=1e-6)
    assert torch.equal(fast.generator.get_state(), ref.generator.get_state())
