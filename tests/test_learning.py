"""PO4AO core: models, replay windows, training behaviour, config errors."""

import math

import pytest
import torch

from po4ao.config import ConfigError
from po4ao.control.state import StateLayout
from po4ao.geometry import circular_actuator_mask, modal_projector
from po4ao.jobs.bench_train import ensemble_forward_loop
from po4ao.learning.config import get_preset
from po4ao.learning.models import EnsembleDynamics, Policy
from po4ao.learning.replay import EpisodeBuffer, ReplayMixture
from po4ao.learning.trainer import Trainer


def _mask(n=8):
    return torch.from_numpy(circular_actuator_mask(n))


def _projector(mask, m=10, seed=0):
    g = torch.Generator().manual_seed(seed)
    modes = torch.randn(int(mask.sum()), m, generator=g)
    return modal_projector(modes)


def test_dynamics_ensemble_shapes_and_mask():
    mask = _mask()
    k, m = 3, 4
    dyn = EnsembleDynamics(mask, k, members=m, filters=8)
    s = torch.randn(5, 2 * k + 1, 8, 8)
    a = torch.randn(5, 8, 8)
    out = dyn(s, a)
    assert out.shape == (5, m, 8, 8)
    assert torch.all(out[..., ~mask] == 0)
    # per-member inputs give member m exactly what the shared input gives it
    per = dyn(s.unsqueeze(1).expand(-1, m, -1, -1, -1), a.unsqueeze(1).expand(-1, m, -1, -1))
    torch.testing.assert_close(per, out)
    # the grouped convolution equals a loop over members
    torch.testing.assert_close(ensemble_forward_loop(dyn, s, a), out, rtol=1e-5, atol=1e-6)


def test_ensemble_members_are_independent():
    mask = _mask()
    dyn = EnsembleDynamics(mask, 2, members=3, filters=4)
    s = torch.randn(2, 5, 8, 8)
    a = torch.randn(2, 8, 8)
    before = dyn(s, a).detach()
    with torch.no_grad():  # change member 1 only (channel group 1 of every layer)
        dyn.conv1.weight[4:8] += 1.0
    after = dyn(s, a).detach()
    assert torch.equal(before[:, 0], after[:, 0]) and torch.equal(before[:, 2], after[:, 2])
    assert not torch.equal(before[:, 1], after[:, 1])


def test_policy_output_is_modal_bounded_and_starts_as_integrator():
    mask = _mask()
    p = _projector(mask, 10)
    k = 3
    pol = Policy(mask, k, p, filters=8, bound=0.05, skip_gain=0.5)
    s = torch.randn(6, 2 * k + 1, 8, 8) * 0.01 * mask
    a = pol(s)
    assert a.shape == (6, 8, 8)
    assert torch.all(a[..., ~mask] == 0)
    vec = a[..., mask]
    torch.testing.assert_close(vec @ p, vec, rtol=1e-4, atol=1e-6)  # in the span of the KL modes
    # untrained: a = P_m b tanh(g o_t / b), the integrator for small o_t
    o_t = s[:, k][..., mask]
    expected = (0.05 * torch.tanh(0.5 * o_t / 0.05)) @ p
    torch.testing.assert_close(vec, expected, rtol=1e-4, atol=1e-6)
    # bounded before the filter whatever the input
    big = pol(torch.randn(2, 2 * k + 1, 8, 8) * 100 * mask)
    q = torch.linalg.norm(p, 2)
    assert big[..., mask].abs().max() <= 0.05 * q * mask.sum().sqrt() + 1e-5


def test_shift_state_moves_history():
    k = 2
    s = torch.arange(5.0).view(1, 5, 1, 1).expand(1, 5, 2, 2).clone()  # o: 0,1,2 a: 3,4
    o = torch.full((1, 2, 2), 10.0)
    a = torch.full((1, 2, 2), 20.0)
    n = StateLayout(k).shift(s, o, a)
    assert n[0, :, 0, 0].tolist() == [1, 2, 10, 4, 20]


def _filled_buffer(T=20, k=3, episodes=3, cap=5):
    buf = EpisodeBuffer(cap, T, (2, 2), k)
    for e in range(episodes):
        # value = episode * 1000 + frame: windows reveal where they come from
        buf.begin_episode(torch.full((2, 2), e * 1000.0))
        for t in range(T):
            buf.append(torch.full((2, 2), e * 1000.0 + t + 0.5), torch.full((2, 2), e * 1000.0 + t + 1))
        buf.end_episode()
    return buf


def test_windows_never_cross_episode_boundaries():
    k, T = 3, 20
    buf = _filled_buffer(T, k, episodes=4, cap=3)  # the first episode was overwritten
    g = torch.Generator().manual_seed(0)
    b = buf.sample(2000, g)
    obs = b.states[:, : k + 1, 0, 0]
    acts = b.states[:, k + 1 :, 0, 0]
    ep = torch.div(obs[:, 0], 1000, rounding_mode="floor")
    for x in (obs, acts, b.actions[:, None, 0, 0], b.next_obs[:, None, 0, 0]):
        assert torch.all(torch.div(x, 1000, rounding_mode="floor") == ep[:, None])
    assert set(ep.long().tolist()) == {1, 2, 3}
    # contiguous: o_{t-k..t}, a_{t-k..t-1}, a_t, o_{t+1}
    t = obs[:, -1] - ep * 1000
    assert torch.all(torch.diff(obs, dim=1) == 1)
    assert torch.all(acts[:, -1] == obs[:, -1] - 0.5)
    assert torch.all(b.actions[:, 0, 0] == obs[:, -1] + 0.5)
    assert torch.all(b.next_obs[:, 0, 0] == obs[:, -1] + 1)
    assert t.min() >= k and t.max() <= T - 1
    assert t.min() == k and t.max() == T - 1  # every valid end frame is reachable


def test_incomplete_episode_is_not_sampled_and_mixture_fraction():
    k, T = 2, 10
    warm = _filled_buffer(T, k, episodes=2, cap=2)
    rep = EpisodeBuffer(4, T, (2, 2), k)
    mix = ReplayMixture(warm, rep, 0.2)
    g = torch.Generator().manual_seed(1)
    assert mix.sample(50, g).states.shape == (50, 2 * k + 1, 2, 2)  # replay empty: warm-up only
    rep.begin_episode(torch.full((2, 2), 5000.0))
    for t in range(T):
        rep.append(torch.full((2, 2), 5000.0 + t + 0.5), torch.full((2, 2), 5000.0 + t + 1))
    with pytest.raises(RuntimeError):
        rep.sample(1, g)  # not complete yet
    rep.end_episode()
    b = mix.sample(4000, g)
    frac = float((b.states[:, 0, 0, 0] < 5000).double().mean())
    assert 0.17 < frac < 0.23


def test_buffer_save_load_round_trip(tmp_path):
    buf = _filled_buffer()
    buf.save(tmp_path / "b.pt")
    other = EpisodeBuffer(5, 20, (2, 2), 3)
    other.load(tmp_path / "b.pt")
    for key in ("obs", "act", "lengths", "complete"):
        assert torch.equal(getattr(buf, key), getattr(other, key))
    wrong = EpisodeBuffer(5, 30, (2, 2), 3)
    with pytest.raises(ValueError, match="T=20"):
        wrong.load(tmp_path / "b.pt")


def _tiny_cfg(**over):
    items = [
        "mdp.n_history=2",
        "nn.filters=8",
        "nn.ensemble_size=2",
        "training.batch_size=16",
        "rl.episode_length=50",
    ] + [f"{k}={v}" for k, v in over.items()]
    return get_preset("cpu", items)


def test_dynamics_learns_a_known_linear_system():
    """o_{t+1} = 0.9 o_t - a_t (a delay-free AO loop on frozen noise): loss falls > 10x."""
    mask = _mask()
    cfg = _tiny_cfg(**{"training.lr_dynamics": 3e-3, "nn.predict_delta": "false"})
    tr = Trainer(cfg, mask, _projector(mask), skip_gain=0.0, seed=0)
    tr.set_scales(1.0, 1.0)
    g = torch.Generator().manual_seed(0)
    k = cfg.mdp.n_history

    def batch(n):
        s = torch.randn(n, 2 * k + 1, 8, 8, generator=g) * mask
        a = torch.randn(n, 8, 8, generator=g) * mask
        return (s, a, (0.9 * s[:, k] - a) * mask)

    first = sum(tr.dynamics_step(batch(32)) for _ in range(5)) / 5
    for _ in range(400):
        tr.dynamics_step(batch(32))
    last = sum(tr.dynamics_step(batch(32)) for _ in range(5)) / 5
    assert last < first / 10, (first, last)


def test_policy_step_updates_only_the_policy():
    mask = _mask()
    cfg = _tiny_cfg()
    tr = Trainer(cfg, mask, _projector(mask), skip_gain=0.3, seed=0)
    k = cfg.mdp.n_history
    dyn_before = {n: p.detach().clone() for n, p in tr.dynamics.named_parameters()}
    pol_before = {n: p.detach().clone() for n, p in tr.policy.named_parameters()}
    states = torch.randn(8, 2 * k + 1, 8, 8) * mask
    tr.policy_step(states)
    assert all(p.grad is None for p in tr.dynamics.parameters())
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in tr.policy.parameters())
    assert all(torch.equal(dyn_before[n], p) for n, p in tr.dynamics.named_parameters())
    assert any(not torch.equal(pol_before[n], p) for n, p in tr.policy.named_parameters())
    assert all(p.requires_grad for p in tr.dynamics.parameters())  # re-enabled afterwards


class _LinearEnsemble(torch.nn.Module):
    """Member m predicts ô_{t+1} = c_m o_t + a_t (o_t read from the state image)."""

    def __init__(self, k, coefs, obs_scale):
        super().__init__()
        self.k = k
        self.c = torch.nn.Parameter(torch.tensor(coefs, dtype=torch.float64))
        self.members = len(coefs)
        self.obs_scale = obs_scale

    def forward(self, state, action):
        o = state[..., self.k, :, :]
        if action.dim() == state.dim() - 1 and state.dim() == 5:  # per-member inputs (B, M, ...)
            return self.c.view(-1, 1, 1) * o + action
        return self.c.view(-1, 1, 1) * o.unsqueeze(1) + action.unsqueeze(1)


class _GainPolicy(torch.nn.Module):
    """a_t = θ o_t."""

    def __init__(self, k, theta):
        super().__init__()
        self.k = k
        self.theta = torch.nn.Parameter(torch.tensor(theta, dtype=torch.float64))

    def forward(self, state):
        return self.theta * state[..., self.k, :, :]


def _closed_form(mode, coefs, theta, horizon, alpha):
    """Σ_h (‖ô_{h+1}‖² + α‖a_h‖²) / ‖o_0‖² for o' = (c + θ) o, a = θ o, by hand.

    mean: the mean member is propagated and scored; member0: the mean is propagated but
    member 0's prediction is scored; members: every member follows (and is scored on) its
    own trajectory, the scores averaged.
    """
    cbar = sum(coefs) / len(coefs)
    r = cbar + theta
    if mode == "mean":
        return sum(r ** (2 * h + 2) + alpha * theta**2 * r ** (2 * h) for h in range(horizon))
    if mode == "member0":
        return sum(((coefs[0] + theta) ** 2 + alpha * theta**2) * r ** (2 * h) for h in range(horizon))
    return sum(
        sum((c + theta) ** (2 * h + 2) + alpha * theta**2 * (c + theta) ** (2 * h) for h in range(horizon))
        for c in coefs
    ) / len(coefs)


@pytest.mark.parametrize("mode", ["mean", "member0", "members"])
def test_rollout_loss_matches_the_closed_form_of_a_linear_ensemble(mode):
    """A linear ensemble (o' = c_m o + a) and policy (a = θ o): the rollout loss, its gradient and
    the first Adam step equal what the documented scoring of each mode gives by hand."""
    mask = _mask()
    cfg = _tiny_cfg(**{"nn.rollout": f'"{mode}"'})
    k, horizon, alpha = cfg.mdp.n_history, cfg.mdp.horizon, cfg.rl.reward_alpha
    coefs, theta, scale = (0.5, 0.9, 1.4), -0.3, 2.0
    tr = Trainer(cfg, mask, _projector(mask), seed=0)
    tr.dynamics = _LinearEnsemble(k, coefs, scale)
    tr.policy = _GainPolicy(k, theta)
    tr.opt_policy = torch.optim.Adam(tr.policy.parameters(), lr=cfg.training.lr_policy)
    states = torch.randn(6, 2 * k + 1, 8, 8, generator=torch.Generator().manual_seed(2), dtype=torch.float64) * mask
    x2 = float(states[:, k].pow(2).sum(dim=(-2, -1)).mean())  # mean ‖o_t‖² over the batch
    norm = x2 / (float(mask.sum()) * scale**2)

    th = torch.tensor(theta, dtype=torch.float64, requires_grad=True)
    want = _closed_form(mode, coefs, th, horizon, alpha) * norm
    (want_grad,) = torch.autograd.grad(want, th)
    want = float(want.detach())
    loss = tr.rollout_loss(states)
    (grad,) = torch.autograd.grad(loss, tr.policy.theta)
    assert float(loss.detach()) == pytest.approx(want, rel=1e-9)
    assert float(grad) == pytest.approx(float(want_grad), rel=1e-9)
    # the three modes give different numbers on this ensemble (the scoring is not a no-op)
    others = {m: float(_closed_form(m, coefs, theta, horizon, alpha)) for m in ("mean", "member0", "members")}
    assert len({round(v, 6) for v in others.values()}) == 3, others

    # one policy step: the dynamics gets no gradient, θ moves by lr against the gradient (Adam's first step)
    before = tr.policy.theta.detach().clone()
    reported = tr.policy_step(states)
    assert reported == pytest.approx(want, rel=1e-9)
    assert tr.dynamics.c.grad is None
    step = float(tr.policy.theta.detach() - before)
    assert step == pytest.approx(-cfg.training.lr_policy * math.copysign(1.0, float(want_grad)), rel=1e-3)
    assert float(tr.rollout_loss(states).detach()) < want


@pytest.mark.parametrize("mode", ["mean", "member0", "members"])
def test_rollout_modes_agree_on_identical_members_and_train_the_policy(mode):
    """Real networks: with identical ensemble members every mode gives the same loss; with distinct
    members the ensemble-aware modes differ from member 0 alone; and a few policy steps on one
    fixed batch lower the mode's own loss."""
    mask = _mask()
    losses = {}
    for m in ("mean", "member0", "members"):
        cfg = _tiny_cfg(**{"nn.rollout": f'"{m}"'})
        tr = Trainer(cfg, mask, _projector(mask), skip_gain=0.3, seed=0)
        with torch.no_grad():  # make the policy act, and every member a copy of member 0
            tr.policy.conv3.weight.normal_(0, 0.05, generator=torch.Generator().manual_seed(1))
            dyn = tr.dynamics
            for conv in (dyn.conv1, dyn.conv2, dyn.conv3):
                per = conv.weight.shape[0] // dyn.members
                for i in range(1, dyn.members):
                    conv.weight[i * per : (i + 1) * per] = conv.weight[:per]
                    conv.bias[i * per : (i + 1) * per] = conv.bias[:per]
        states = torch.randn(4, 5, 8, 8, generator=torch.Generator().manual_seed(2)) * mask
        losses[m] = float(tr.rollout_loss(states).detach())
    assert losses[mode] == pytest.approx(losses["mean"], rel=1e-5)
    cfg = _tiny_cfg(**{"nn.rollout": f'"{mode}"', "training.lr_policy": 3e-3})
    tr = Trainer(cfg, mask, _projector(mask), skip_gain=0.3, seed=0)  # distinct members
    tr.set_scales(0.05, 0.02)
    with torch.no_grad():
        tr.policy.conv3.weight.normal_(0, 0.05, generator=torch.Generator().manual_seed(1))
    states = torch.randn(16, 5, 8, 8, generator=torch.Generator().manual_seed(2)) * mask * 0.05
    own = float(tr.rollout_loss(states).detach())
    tr.cfg.nn.rollout = "member0"
    m0 = float(tr.rollout_loss(states).detach())
    tr.cfg.nn.rollout = mode
    if mode == "member0":
        assert own == m0
    else:
        assert own != pytest.approx(m0, rel=1e-3)
    steps = [tr.policy_step(states) for _ in range(31)]
    assert steps[0] == pytest.approx(own, rel=1e-6)  # the step reports the loss before its update
    # measured 0.90 (mean), 0.91 (member0), 0.93 (members) after 30 steps at lr 3e-3
    assert steps[-1] < 0.97 * steps[0], steps
    assert all(b <= a * (1 + 1e-4) for a, b in zip(steps, steps[1:])), steps


def test_config_errors_name_the_key():
    with pytest.raises(ConfigError) as e:
        get_preset("cpu", ["mdp.n_history=0"])
    assert e.value.key == "mdp.n_history"
    with pytest.raises(ConfigError) as e:
        get_preset("cpu", ["rl.no_such_key=3"])
    assert e.value.key == "rl.no_such_key"
    with pytest.raises(ConfigError) as e:
        get_preset("cpu", ["replay.warmup_fraction=1.5"])
    assert e.value.key == "replay.warmup_fraction"
    with pytest.raises(ConfigError) as e:
        get_preset("cpu", ['nn.rollout="best"'])
    assert e.value.key == "nn.rollout"
    with pytest.raises(ConfigError) as e:
        get_preset("cpu", ["training.batch_size=abc"])
    assert e.value.key == "training.batch_size"
    with pytest.raises(ConfigError) as e:
        get_preset("nope")
    assert e.value.key == "preset"


def test_paper_preset_is_the_published_method_and_full_is_ours_at_table_1_size():
    paper, full, cpu, cpu_paper = (get_preset(n) for n in ("paper", "full", "cpu", "cpu-paper"))
    # the published method: plain CNN + P_m, reference head and rollout scoring, raw inputs, Adam 1e-3
    assert (
        paper.nn.policy_skip,
        paper.nn.policy_head,
        paper.nn.policy_bound,
        paper.nn.rollout,
        paper.nn.input_scaling,
        paper.nn.predict_delta,
    ) == (False, "clamp", 0.08, "member0", False, False)
    assert (paper.training.lr_policy, paper.training.grad_clip) == (1e-3, 0.0)
    # ours at Table 1 size differs from it only in the named deviations
    assert (full.nn.policy_skip, full.nn.policy_head, full.nn.rollout, full.nn.input_scaling) == (
        True,
        "tanh",
        "mean",
        True,
    )
    for a, b in ((paper, full), (cpu_paper, cpu)):
        assert (a.mdp, a.rl, a.nn.filters, a.nn.ensemble_size) == (b.mdp, b.rl, b.nn.filters, b.nn.ensemble_size)
        assert a.training.batch_size == b.training.batch_size
    assert cpu_paper.replay.replay_episodes == 20 and cpu.replay.replay_episodes == 50


def test_policy_heads_bound_the_output_smoothly_or_hard():
    mask = torch.ones(5, 5, dtype=torch.bool)
    proj = torch.eye(25)
    state = torch.randn(4, 2 * 3 + 1, 5, 5)

    def policy(head, bound):
        torch.manual_seed(0)
        p = Policy(mask, 3, proj, filters=4, bound=bound, skip_gain=None, head=head)
        with torch.no_grad():
            p.conv3.weight.mul_(20.0)  # drive the CNN past the bound
        return p

    with torch.no_grad():
        raw = policy("clamp", 1e6)(state)  # the unbounded CNN output
        assert float(raw.abs().max()) > 0.1
        torch.testing.assert_close(policy("clamp", 0.05)(state), raw.clamp(-0.05, 0.05))
        torch.testing.assert_close(policy("tanh", 0.05)(state), 0.05 * torch.tanh(raw / 0.05))
    with pytest.raises(ValueError, match="head"):
        Policy(mask, 3, proj, filters=4, head="sigmoid")
    with pytest.raises(ConfigError, match="nn.policy_head"):
        get_preset("cpu", ["nn.policy_head=sigmoid"])


def test_raw_inputs_keep_unit_scales():
    c = get_preset("quick", ["nn.input_scaling=false"])
    mask = torch.ones(4, 4, dtype=torch.bool)
    tr = Trainer(c, mask, torch.eye(16))
    buf = EpisodeBuffer(2, 20, (4, 4), c.mdp.n_history)
    for _ in range(2):
        buf.begin_episode(torch.randn(4, 4) * 7)
        for _ in range(20):
            buf.append(torch.randn(4, 4) * 3, torch.randn(4, 4) * 7)
        buf.end_episode()
    tr.fit_scales(buf)
    assert float(tr.policy.obs_scale) == 1.0 and float(tr.dynamics.act_scale) == 1.0


def test_paper_preset_is_table_1():
    c = get_preset("paper")
    assert (
        c.rl.episode_length,
        c.rl.warmup_episodes,
        c.rl.warmup_noise_initial_pct,
        c.rl.warmup_noise_min_pct,
        c.rl.reward_alpha,
    ) == (500, 20, 2.0, 1.0, 0.1)
    assert (
        c.training.warmup_dynamics_steps,
        c.training.warmup_policy_steps,
        c.training.dynamics_steps,
        c.training.policy_steps,
        c.training.batch_size,
    ) == (300, 150, 30, 15, 32)
    assert (c.mdp.n_history, c.mdp.horizon) == (32, 4)
    assert (c.replay.replay_episodes, c.replay.warmup_buffer_episodes, c.replay.warmup_fraction) == (20, 20, 0.2)
    assert c.nn.filters == 64


def test_policy_learning_rate_schedule_falls_linearly_and_survives_a_checkpoint():
    mask = _mask()
    cfg = _tiny_cfg(**{"rl.episodes": 5, "training.lr_policy": 1e-3, "training.lr_policy_final": 2e-4})
    tr = Trainer(cfg, mask, _projector(mask), seed=0)
    seen = []
    tr.train_round = lambda data, kd, kp, stop=None: seen.append(tr.opt_policy.param_groups[0]["lr"]) or {}
    for _ in range(3):
        tr.episode_round(None)
    assert seen == pytest.approx([1e-3, 8e-4, 6e-4])  # one step of (1e-3 - 2e-4) / 4 per round
    assert tr.policy_lr(4) == pytest.approx(2e-4) and tr.policy_lr(40) == pytest.approx(2e-4)  # then held
    again = Trainer(cfg, mask, _projector(mask), seed=0)
    again.load_state_dict(tr.state_dict())
    assert again.rounds == 3 and again.policy_lr(again.rounds) == pytest.approx(4e-4)
    const = Trainer(_tiny_cfg(), mask, _projector(mask), seed=0)  # default: constant
    assert const.policy_lr(0) == const.policy_lr(99) == const.cfg.training.lr_policy
    with pytest.raises(ConfigError, match="lr_policy_final"):
        _tiny_cfg(**{"training.lr_policy_final": -1})


def _tiny_run_with(tmp_path, option: str, param: str):
    """A short tiny run with ``option``: the rebuilt policy's ``param``, the checkpoint's, and k."""
    from po4ao.jobs.export import policy_from_run
    from po4ao.jobs.main import RunConfig, RunSpec, run_job
    from po4ao.sim import get_scenario

    cfg = RunConfig(
        run=RunSpec(scenario="tiny", seed=2, heldout_frames=0),
        po4ao=get_preset("quick", ["rl.episodes=3", option]),
        scenario=get_scenario("tiny", ["loop.extra_delay_frames=1"]),
    )
    out = run_job(cfg, tmp_path / "run", progress=False, log=lambda m: None)
    assert out["ratio"] > 1.0, out
    rebuilt, _ = policy_from_run(tmp_path / "run")
    ck = torch.load(tmp_path / "run" / "checkpoint.pt", weights_only=False)
    return getattr(rebuilt, param).detach(), ck["trainer"]["policy"][param], cfg.po4ao.mdp.n_history


def test_modal_gain_filter_starts_as_the_projector_and_weights_each_mode(tmp_path):
    """nn.modal_gain: M diag(g) M^+ equals P_m at g = 1; a zero gain removes exactly its mode;
    the gains train, and a checkpoint rebuilds the same policy."""
    mask = _mask()
    g = torch.Generator().manual_seed(1)
    modes = torch.randn(int(mask.sum()), 10, generator=g)
    p = modal_projector(modes)
    torch.manual_seed(0)
    plain = Policy(mask, 3, p, filters=8, bound=0.05, skip_gain=0.5)
    torch.manual_seed(0)
    pol = Policy(mask, 3, p, filters=8, bound=0.05, skip_gain=0.5, modes=modes, mode_gain=True)
    s = torch.randn(6, 7, 8, 8) * 0.01 * mask
    torch.testing.assert_close(pol(s), plain(s), rtol=1e-4, atol=1e-7)
    assert Policy(mask, 3, p, modes=modes).mode_gain is None  # modes alone change nothing
    with torch.no_grad():
        pol.mode_gain[4] = 0.0
    coef = pol(s)[..., mask] @ torch.linalg.pinv(modes).T
    assert coef[:, 4].abs().max() < 1e-6 * coef.abs().max()
    with pytest.raises(ValueError, match="modes"):
        Policy(mask, 3, p, modes=modes[:5], mode_gain=True)
    with pytest.raises(ValueError, match="modes"):
        Policy(mask, 3, p, mode_gain=True)

    gains, saved, _ = _tiny_run_with(tmp_path, "nn.modal_gain=true", "mode_gain")
    assert gains.shape == (20,) and (gains - 1).abs().max() > 1e-3  # trained away from 1
    torch.testing.assert_close(gains, saved)


def test_modal_arx_path_starts_at_zero_trains_and_survives_a_checkpoint(tmp_path):
    """nn.modal_arx: a per-mode linear path over the state, zero at the start (the policy is
    unchanged), trained by the policy step; the control step falls back to the full forward."""
    from po4ao.agent.inference import IncrementalStep

    mask = _mask()
    modes = torch.randn(int(mask.sum()), 10, generator=torch.Generator().manual_seed(2))
    p = modal_projector(modes)
    torch.manual_seed(0)
    plain = Policy(mask, 3, p, filters=8, bound=0.05, skip_gain=0.5)
    torch.manual_seed(0)
    pol = Policy(mask, 3, p, filters=8, bound=0.05, skip_gain=0.5, modes=modes, mode_gain=False, arx=True)
    s = torch.randn(6, 7, 8, 8) * 0.01 * mask
    torch.testing.assert_close(pol(s), plain(s), rtol=1e-4, atol=1e-7)
    assert pol.arx_weight.shape == (7, 10) and pol.mode_gain is None
    assert not IncrementalStep.supports(pol) and IncrementalStep.supports(plain)
    pol(s).pow(2).sum().backward()
    assert pol.arx_weight.grad.abs().sum() > 0
    with pytest.raises(ValueError, match="modes"):
        Policy(mask, 3, p, arx=True)

    w, saved, k = _tiny_run_with(tmp_path, "nn.modal_arx=true", "arx_weight")
    assert w.shape == (2 * k + 1, 20) and w.abs().max() > 0  # trained away from zero
    torch.testing.assert_close(w, saved)
