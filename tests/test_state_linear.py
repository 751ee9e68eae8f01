"""The state-space linear controller and the policy's linear path (issue 11)."""

import pytest
import torch

from po4ao.backends import make_plant
from po4ao.config import ConfigError
from po4ao.control.integrator import IntegratorController, ModalNoise
from po4ao.control.linear import modal_basis
from po4ao.control.state_linear import (StateLinearController, _features, fit_state_linear,
                                        identify_delay_from_data, modal_runs)
from po4ao.learning.models import Policy
from po4ao.learning.replay import EpisodeBuffer
from po4ao.loop import ControlLoop
from po4ao.sim import get_scenario

K = 8


def _telemetry(extra: int, episodes: int = 12, length: int = 300, gain: float = 0.4, seed: int = 1):
    """Integrator + modal-noise episodes of ``tiny`` (+extra frames) in a replay buffer."""
    plant = make_plant(get_scenario("tiny", [f"loop.extra_delay_frames={extra}"]), "embedded")
    grid = plant.grid
    m = int(plant.n_modes)  # the modes its reconstructor sees: the others never respond to a command
    buf = EpisodeBuffer(episodes, length, grid.shape, K)
    loop = ControlLoop(plant, k=K, leak=0.99)
    loop.reset(seed)
    noise = ModalNoise(grid, m, 1, seed=seed)
    noise.sigma = 0.005
    ctl = IntegratorController(gain, noise)
    for _ in range(episodes):
        buf.begin_episode(loop.latest_obs[0])
        loop.run(ctl, length, recorder=buf, metrics=False)
        buf.end_episode()
    return plant, buf, m


@pytest.mark.parametrize("extra", [0, 1, 2])
def test_delay_is_identified_from_closed_loop_telemetry(extra):
    plant, buf, m = _telemetry(extra, episodes=4)
    runs = modal_runs([buf], modal_basis(plant.grid, m)[1], plant.grid.mask)
    assert len(runs) == 4 and runs[0][0].shape == (301, m) and runs[0][1].shape == (300, m)
    assert identify_delay_from_data(runs) == plant.total_delay == 1 + extra


def test_delay_identification_refuses_data_without_a_response():
    g = torch.Generator().manual_seed(0)
    runs = [(torch.randn(201, 5, generator=g, dtype=torch.float64), torch.randn(200, 5, generator=g,
                                                                                 dtype=torch.float64))]
    with pytest.raises(ConfigError, match="delay"):
        identify_delay_from_data(runs)


def test_dense_weight_is_the_structured_law_on_the_state():
    """C(s_t) @ W equals o_t - sum a_(t-j) + sum_h K_h Δ_(t-H+1+h) on windows built by the replay buffer."""
    g = torch.Generator().manual_seed(3)
    m, d, length = 4, 2, 60
    buf = EpisodeBuffer(6, length, (2, 2), K)
    for _ in range(6):
        buf.begin_episode(torch.randn(2, 2, generator=g))
        for _ in range(length):
            buf.append(torch.randn(2, 2, generator=g), torch.randn(2, 2, generator=g))
        buf.end_episode()
    eye = torch.eye(m, dtype=torch.float64)
    runs = modal_runs([buf], eye, torch.ones(2, 2, dtype=torch.bool))
    fit = fit_state_linear(runs, K, delay=d, ridge=(1e-3,))
    h = K - d + 1
    assert fit.weight.shape == ((2 * K + 1) * m, m) and fit.delay == d
    o, a = runs[0]
    x, y, star = _features(o, a, K, d)
    # the predictor's blocks, back from the dense matrix: rows of channel d + i minus what o_{s-1} shares
    w = fit.weight.double().reshape(2 * K + 1, m, m)
    kh = torch.cat([w[K + 1 + i] for i in range(h)])  # the a_{s-d} channels carry K_h alone
    e, t = torch.zeros(5, dtype=torch.long), torch.arange(K, K + 5)
    states, _, _ = buf.windows(e, t)
    c = states.double().flatten(2)  # identity basis: coefficients = pixels
    direct = (c.flatten(1) @ w.reshape(-1, m))
    law = (star - y)[:5] + x[:5] @ kh  # base + K·Δ
    torch.testing.assert_close(direct, law, rtol=1e-5, atol=1e-5)


def test_state_linear_controller_beats_the_integrator_and_matches_the_policy_path():
    """Fitted on integrator telemetry of tiny +1, the law beats the best-gain integrator on a
    held-out seed; the policy's linear path (CNN output and skip at zero) is the same controller."""
    plant, buf, m = _telemetry(1, episodes=12)
    grid = plant.grid
    modes, pinv = modal_basis(grid, m)
    fit = fit_state_linear(modal_runs([buf], pinv, grid.mask), K)
    assert fit.delay == 2
    assert float(fit.val_error.sum()) < 0.8 * float(fit.base_error.sum())  # the predictor predicts

    def score(ctl):
        loop = ControlLoop(plant, k=K, leak=0.99)
        loop.reset(77)
        return float(loop.run(ctl, 1500).residual_var_per_system(300)[0])

    best_int = min(score(IntegratorController(g)) for g in (0.3, 0.4, 0.5, 0.6))
    lin = StateLinearController(fit, modes.float(), grid.mask)
    assert score(lin) < 0.9 * best_int

    pol = Policy(grid.mask, K, grid.projector(m), filters=4, bound=0.05, skip_gain=0.0,
                 modes=modes.float(), linear_path=True)
    assert pol.lin_weight.abs().sum() == 0
    from po4ao.agent.slot import FlatLayout

    lay = FlatLayout(pol)  # the swap-time norm check leaves the fitted path out, the CNN in
    o = lay.offsets[lay.names.index("lin_weight")]
    assert not lay.param_mask[o: o + pol.lin_weight.numel()].any()
    assert lay.param_mask[lay.offsets[lay.names.index("conv1.weight")]]
    with torch.no_grad():
        pol.lin_weight.copy_(fit.weight)
        pol.conv3.weight.zero_()
        pol.conv3.bias.zero_()
        pol.set_scales(0.37, 0.021)  # the path works in command units whatever the input scales
    states, _, _ = buf.windows(torch.tensor([3, 5]), torch.tensor([K + 10, 200]))

    class _H:
        def __init__(self, s):
            self._s = s

        def state(self):
            return self._s

    torch.testing.assert_close(pol(states), lin.act(_H(states)).clone(), rtol=1e-4, atol=1e-6)


def test_fit_needs_enough_windows():
    plant, buf, m = _telemetry(0, episodes=2, length=60)
    runs = modal_runs([buf], modal_basis(plant.grid, m)[1], plant.grid.mask)
    with pytest.raises(ConfigError, match="train_frames"):
        fit_state_linear(runs, K, delay=1)
    with pytest.raises(ConfigError, match="delay"):
        fit_state_linear(runs, K, delay=K + 1)


@pytest.mark.parametrize("mode", ["sync", "thread"])
def test_main_job_fits_the_linear_path_once_and_a_checkpoint_keeps_it(tmp_path, mode):
    """nn.linear_path_fit_episodes: the trainer fits the path on the replay data after that many
    episodes (the plant's delay), in the loop's thread or a training thread; the swap passes the
    norm check, and the run directory rebuilds the same policy."""
    from po4ao.jobs.export import policy_from_run
    from po4ao.jobs.main import RunConfig, RunSpec, run_job
    from po4ao.learning.config import get_preset

    cfg = RunConfig(run=RunSpec(scenario="tiny", seed=2, heldout_frames=0),
                    po4ao=get_preset("quick", [f"rl.episodes={3 if mode == 'sync' else 6}", "nn.linear_path=true",
                                               "nn.linear_path_fit_episodes=2", f"realtime.mode={mode}"]),
                    scenario=get_scenario("tiny", ["loop.extra_delay_frames=1"]))
    out = run_job(cfg, tmp_path / "run", progress=False, log=lambda m: None)
    assert out["ratio"] > 1.0, out
    ck = torch.load(tmp_path / "run" / "checkpoint.pt", weights_only=False)
    info = ck["trainer"]["linear_fit"]
    assert info["delay"] == 2 and info["delay_from"] == "plant"
    assert info["at_round"] == 1 or mode != "sync"  # a training thread may merge rounds
    assert info["held_out_error"] < info["held_out_base_error"]
    assert ck["realtime"]["swaps"]["rejected"] == 0  # the fit's one-off jump passes the norm check
    rebuilt, _ = policy_from_run(tmp_path / "run")
    saved = ck["trainer"]["policy"]["lin_weight"]
    assert saved.abs().max() > 0
    torch.testing.assert_close(rebuilt.lin_weight.detach(), saved)
    with pytest.raises(ConfigError, match="linear_path_fit_episodes"):
        get_preset("quick", ["nn.linear_path_fit_episodes=2"])  # without nn.linear_path
    with pytest.raises(ConfigError, match="linear_path_fit_episodes.*never"):
        get_preset("quick", ["nn.linear_path=true", "nn.linear_path_fit_episodes=13"])  # 12 episodes
