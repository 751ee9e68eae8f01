"""The state-space linear controller and the policy's linear path (issue 11)."""

import pytest
import torch

from po4ao.backends import make_plant
from po4ao.config import ConfigError
from po4ao.control.integrator import IntegratorController, ModalNoise
from po4ao.control.linear import modal_basis
from po4ao.control.state_linear import (
    StateLinearController,
    _features,
    fit_state_linear,
    identify_delay_from_data,
    modal_runs,
)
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
    runs = [
        (torch.randn(201, 5, generator=g, dtype=torch.float64), torch.randn(200, 5, generator=g, dtype=torch.float64))
    ]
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
    direct = c.flatten(1) @ w.reshape(-1, m)
    law = (star - y)[:5] + x[:5] @ kh  # base + K·Δ
    torch.testing.assert_close(direct, law, rtol=1e-5, atol=1e-5)


def test_a_fit_that_consumes_its_runs_gives_the_same_law_and_empties_the_list():
    """consume=True (the trainer's way: each run released as its series are built) changes nothing but memory."""
    g = torch.Generator().manual_seed(5)
    m, length = 3, 80

    def run():
        return tuple(torch.randn(r, m, generator=g, dtype=torch.float64) for r in (length + 1, length, length + 1))

    runs = [run() for _ in range(7)]
    kept = fit_state_linear(list(runs), K, delay=2, levels=2)
    given = list(runs)
    gone = fit_state_linear(given, K, delay=2, levels=2, consume=True)
    assert given == [] and gone.info["episodes"] == kept.info["episodes"] == 7
    assert torch.equal(gone.weight, kept.weight) and torch.equal(gone.val_error, kept.val_error)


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

    pol = Policy(
        grid.mask, K, grid.projector(m), filters=4, bound=0.05, skip_gain=0.0, modes=modes.float(), linear_path=True
    )
    assert pol.lin_weight.abs().sum() == 0
    from po4ao.agent.slot import FlatLayout

    lay = FlatLayout(pol)  # the swap-time norm check leaves the fitted path out, the CNN in
    o = lay.offsets[lay.names.index("lin_weight")]
    assert not lay.param_mask[o : o + pol.lin_weight.numel()].any()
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

    cfg = RunConfig(
        run=RunSpec(scenario="tiny", seed=2, heldout_frames=0),
        po4ao=get_preset(
            "quick",
            [
                f"rl.episodes={3 if mode == 'sync' else 6}",
                "nn.linear_path=true",
                "nn.linear_path_fit_episodes=2",
                f"realtime.mode={mode}",
            ],
        ),
        scenario=get_scenario("tiny", ["loop.extra_delay_frames=1"]),
    )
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


def _command_buffer(g, m_side=2, episodes=6, length=60, leak=0.99):
    """Random episodes whose recorded commands obey the loop's v_t = l v_(t-1) + a_t."""
    buf = EpisodeBuffer(episodes, length, (m_side, m_side), K, commands=True)
    v = torch.zeros(m_side, m_side)
    for _ in range(episodes):
        buf.begin_episode(torch.randn(m_side, m_side, generator=g), v)
        for _ in range(length):
            a = 0.1 * torch.randn(m_side, m_side, generator=g)
            v = leak * v + a
            buf.append(a, torch.randn(m_side, m_side, generator=g), v)
        buf.end_episode()
    return buf


@pytest.mark.parametrize("levels", [1, 3, K])  # K = k - d + 2 with d = 2: the longest the roll-back allows
def test_dense_weight_with_levels_reads_the_command_and_rolls_it_back(levels):
    """With POL levels the dense matrix on (state, v_(t-1)) is base + K·Δ + L·p, p_s = o_s + v_(s-d):
    the command d frames back is v_(t-1) with the state's actions rolled back through the leak."""
    from po4ao.control.state_linear import _dense_weight

    g = torch.Generator().manual_seed(5)
    m, d, leak = 4, 2, 0.97
    buf = _command_buffer(g, leak=leak)
    runs = modal_runs([buf], torch.eye(m, dtype=torch.float64), torch.ones(2, 2, dtype=torch.bool))
    assert len(runs[0]) == 3 and runs[0][2].shape == (61, m)
    torch.testing.assert_close(
        runs[0][2][1:], leak * runs[0][2][:-1] + runs[0][1], rtol=1e-5, atol=1e-7
    )  # row i: v_(i-1)
    o, a, v = runs[1]
    x, y, star = _features(o, a, K, d, v, levels)
    h = K - d + 1
    assert x.shape[1] == (h + levels) * m
    kh = torch.randn((h + levels) * m, m, generator=g, dtype=torch.float64)
    w = _dense_weight(kh, K, d, m, levels, leak)
    assert w.shape == ((2 * K + 2) * m, m)
    e, t = torch.ones(6, dtype=torch.long), torch.arange(K, K + 6)
    states, _, _ = buf.windows(e, t)
    batch = buf.sample(3, torch.Generator().manual_seed(0))
    assert len(batch) == 4 and batch.commands.shape == (3, 2, 2)
    c = torch.cat([states, buf.cmd[e, t].unsqueeze(1)], dim=1).double().flatten(1)  # v_(t-1) at cmd[e, t]
    torch.testing.assert_close(c @ w, (star - y)[:6] + x[:6] @ kh, rtol=1e-5, atol=1e-6)  # float32 storage
    fit = fit_state_linear(runs, K, delay=d, ridge=(1e-3,), levels=levels, leak=leak)
    assert fit.levels == levels and fit.weight.shape == ((2 * K + 2) * m, m)
    with pytest.raises(ConfigError, match="linear_path_levels"):
        fit_state_linear(runs, K, delay=d, levels=K + 1)
    with pytest.raises(ConfigError, match="linear_path_levels"):
        fit_state_linear([r[:2] for r in runs], K, delay=d, levels=1)  # runs without commands


def test_command_buffer_round_trip_and_refusals(tmp_path):
    g = torch.Generator().manual_seed(1)
    buf = _command_buffer(g, episodes=2, length=20)
    path = tmp_path / "buf.pt"
    buf.save(path)
    again = EpisodeBuffer(2, 20, (2, 2), K, commands=True)
    again.load(path)
    assert torch.equal(again.cmd, buf.cmd)
    plain = EpisodeBuffer(2, 20, (2, 2), K)
    with pytest.raises(ValueError, match="commands"):
        plain.load(path)
    with pytest.raises(ValueError, match="command0"):
        again.begin_episode(torch.zeros(2, 2))
    again.begin_episode(torch.zeros(2, 2), torch.zeros(2, 2))
    with pytest.raises(ValueError, match="command"):
        again.append(torch.zeros(2, 2), torch.zeros(2, 2))
    assert buf.nbytes > plain.nbytes


def test_level_law_in_the_loop_equals_the_policy_path_reading_the_loop_command():
    """On tiny +1: the loop records the commands, the level law fits on them, and the policy's
    linear path (reading history.command through PolicyController) takes the same actions."""
    from po4ao.agent.inference import PolicyController

    plant = make_plant(get_scenario("tiny", ["loop.extra_delay_frames=1"]), "embedded")
    grid = plant.grid
    m = int(plant.n_modes)
    modes, pinv = modal_basis(grid, m)
    buf = EpisodeBuffer(10, 300, grid.shape, K, commands=True)
    loop = ControlLoop(plant, k=K, leak=0.99)
    loop.reset(1)
    noise = ModalNoise(grid, m, 1, seed=1)
    noise.sigma = 0.005
    ctl = IntegratorController(0.4, noise)
    for _ in range(10):
        buf.begin_episode(loop.latest_obs[0], loop.command.command[0])
        loop.run(ctl, 300, recorder=buf, metrics=False)
        buf.end_episode()
    runs = modal_runs([buf], pinv, grid.mask)
    v3, a3 = runs[3][2], runs[3][1]
    assert float((v3[1:] - 0.99 * v3[:-1] - a3).abs().max()) < 1e-5 * float(v3.abs().max())  # float32 storage
    fit = fit_state_linear(runs, K, levels=3, leak=0.99)
    assert fit.delay == 2 and float(fit.val_error.sum()) < float(fit.base_error.sum())
    lin = StateLinearController(fit, modes.float(), grid.mask)
    pol = Policy(
        grid.mask,
        K,
        grid.projector(m),
        filters=4,
        bound=0.05,
        skip_gain=0.0,
        modes=modes.float(),
        linear_path=True,
        linear_path_command=True,
    )
    assert pol.lin_weight.shape == ((2 * K + 2) * m, m)
    with torch.no_grad():
        pol.lin_weight.copy_(fit.weight)
        pol.conv3.weight.zero_()
        pol.conv3.bias.zero_()
    with pytest.raises(ValueError, match="command"):
        pol(torch.zeros(1, 2 * K + 1, *grid.shape))
    pc = PolicyController(pol)
    loops = []
    for c in (lin, pc):
        lp = ControlLoop(plant, k=K, leak=0.99)
        lp.reset(55)
        res = lp.run(c, 400)
        loops.append(res.residual_var_per_system(100))
    torch.testing.assert_close(loops[0], loops[1], rtol=1e-3, atol=0)
    assert torch.isfinite(loops[0]).all()


def test_main_job_with_levels_records_commands_and_exports_a_command_input(tmp_path, monkeypatch):
    """nn.linear_path_levels: buffers record the command, the fit uses the levels (and is redone
    with nn.linear_path_refit_episodes), the swap passes, and the exported ONNX policy has a second input (the command) matching the PyTorch forward."""
    import po4ao.control.state_linear as sl
    from po4ao.jobs.export import export_onnx, policy_from_run
    from po4ao.jobs.main import RunConfig, RunSpec, run_job
    from po4ao.learning.config import get_preset

    over = [
        "rl.episodes=3",
        "nn.linear_path=true",
        "nn.linear_path_fit_episodes=2",
        "nn.linear_path_levels=2",
        "nn.linear_path_refit_episodes=1",
        "nn.linear_path_fit_threads=2",
    ]
    cfg = RunConfig(
        run=RunSpec(scenario="tiny", seed=2, heldout_frames=0),
        po4ao=get_preset("quick", over),
        scenario=get_scenario("tiny", ["loop.extra_delay_frames=1"]),
    )
    threads, fit = [], sl.fit_state_linear

    def counting(*args, **kwargs):  # the fits run on nn.linear_path_fit_threads threads (sync mode)
        threads.append(torch.get_num_threads())
        return fit(*args, **kwargs)

    monkeypatch.setattr(sl, "fit_state_linear", counting)
    out = run_job(cfg, tmp_path / "run", progress=False, log=lambda m: None)
    assert out["ratio"] > 1.0, out
    assert threads == [2, 2] and torch.get_num_threads() == cfg.po4ao.device.threads  # restored after each fit
    ck = torch.load(tmp_path / "run" / "checkpoint.pt", weights_only=False)
    fit = ck["trainer"]["linear_fit"]
    assert fit["levels"] == 2 and fit["fits"] == 2 and fit["replay_episodes"] == 3  # fitted after 2, again after 3
    assert ck["realtime"]["swaps"]["rejected"] == 0
    pol, info = policy_from_run(tmp_path / "run")
    assert info["command_input"] and pol.lin_command
    ort = pytest.importorskip("onnxruntime")
    pytest.importorskip("onnx")
    path, _ = export_onnx(tmp_path / "run")
    sess = ort.InferenceSession(str(path))
    assert [i.name for i in sess.get_inputs()] == ["state", "command"]
    g = torch.Generator().manual_seed(0)
    s = 0.05 * torch.randn(2, 2 * pol.k + 1, *pol.mask.shape, generator=g)
    v = 0.1 * torch.randn(2, *pol.mask.shape, generator=g)
    got = sess.run(None, {"state": s.numpy(), "command": v.numpy()})[0]
    torch.testing.assert_close(torch.from_numpy(got), pol(s, v), rtol=1e-4, atol=1e-6)
    for bad, key in (
        (["nn.linear_path_levels=2"], "linear_path_levels"),
        (["nn.linear_path=true", "nn.linear_path_fit_episodes=2", "nn.linear_path_levels=-1"], "linear_path_levels"),
        (["nn.linear_path=true", "nn.linear_path_refit_episodes=5"], "linear_path_refit_episodes"),
        (["nn.linear_path_fit_threads=-1"], "linear_path_fit_threads"),
    ):
        with pytest.raises(ConfigError, match=key):
            get_preset("quick", bad)


@pytest.mark.parametrize("levels", [0, 2, K])
def test_lagged_moments_equal_the_dense_ones(levels):
    """The fit's moments from lagged series (one product per diagonal, then the frames entering and
    leaving each run's range) equal X^T X and X^T y of the windows :func:`_features` builds, to
    float64 rounding, over runs of different lengths (one too short for any window)."""
    from po4ao.control.state_linear import _channels, _Dense, _Lagged, _layout, _targets

    g = torch.Generator().manual_seed(9)
    m, d = 3, 2
    lagged = None
    for length in (50, 37, K, 61):
        o = torch.randn(length + 1, m, generator=g, dtype=torch.float64)
        a = torch.randn(length, m, generator=g, dtype=torch.float64)
        v = torch.randn(length + 1, m, generator=g, dtype=torch.float64)
        x, y, star = _features(o, a, K, d, v, levels)
        if lagged is None:
            dense, lagged = _Dense(x.shape[1], m), _Lagged(_layout(K, d, levels), m)
        dense.add(x, y, star)
        series, nw = _channels(o, a, K, d, v, levels)
        assert nw == x.shape[0] == (0 if length == K else length - d - K + 1)
        lagged.add(series, nw, *_targets(o, a, K, d))
    assert len(lagged.runs) == 3
    mo = lagged.dense()
    for name in ("gram", "cross", "energy", "star"):
        torch.testing.assert_close(getattr(mo, name), getattr(dense, name), rtol=1e-12, atol=1e-10)
    assert mo.windows == dense.windows


def test_in_place_ridge_solve_restores_the_gram_matrix_and_equals_the_dense_solve():
    """The fit's one (f, f) array: the ridge system is factored over one triangle of the Gram matrix
    itself and solved, and the matrix comes back bit for bit; the solution equals torch's dense
    solve to float64 rounding, for several ridge values in a row.  The held-out error computed from
    the held-out windows equals the moments' formula."""
    from po4ao.control.ridge import held_out_error
    from po4ao.control.state_linear import (
        _channels,
        _Dense,
        _Lagged,
        _layout,
        _restore_triangle,
        _solve_in_place,
        _targets,
    )

    g = torch.Generator().manual_seed(4)
    m, d, levels = 3, 2, 2
    lagged, held, dense_val = _Lagged(_layout(K, d, levels), m), _Lagged(_layout(K, d, levels), m, gram=False), None
    every = _Lagged(_layout(K, d, levels), m)  # all four runs, for the merged moments
    for i, length in enumerate((60, 45, 70, 52)):
        o = torch.randn(length + 1, m, generator=g, dtype=torch.float64)
        a = torch.randn(length, m, generator=g, dtype=torch.float64)
        v = torch.randn(length + 1, m, generator=g, dtype=torch.float64)
        series, nw = _channels(o, a, K, d, v, levels)
        (held if i == 3 else lagged).add(series, nw, *_targets(o, a, K, d))
        every.add(series, nw, *_targets(o, a, K, d))
        if i == 3:
            x, y, star = _features(o, a, K, d, v, levels)
            dense_val = _Dense(x.shape[1], m)
            dense_val.add(x, y, star)
    mo = lagged.dense()
    _restore_triangle(mo.gram, torch.diagonal(mo.gram).clone())
    before = mo.gram.clone()
    assert torch.equal(before, before.T)
    for lam in (1e-1, 1e-3, 1e-5):
        want = torch.linalg.solve(before + lam * torch.diag(torch.diagonal(before)), mo.cross)
        got = _solve_in_place(mo, lam)
        assert torch.equal(mo.gram, before)  # bit for bit
        torch.testing.assert_close(got, want, rtol=1e-9, atol=1e-12)
        torch.testing.assert_close(held.held_out_error(got), held_out_error(got, dense_val), rtol=1e-9, atol=1e-12)
    # the held-out moments added into the fit's, block by block, equal the dense moments of all windows
    n_fit = mo.windows
    assert held.dense(into=mo) is mo and mo.windows == n_fit + held.moments.windows
    ref = every.dense()
    for name in ("gram", "cross", "energy", "star"):
        torch.testing.assert_close(getattr(mo, name), getattr(ref, name), rtol=1e-12, atol=1e-10)


def test_ridge_descent_stops_early_and_chooses_as_the_whole_grid():
    """The grid is tried from the largest ridge down and stops at the first value no mode gains
    from.  On telemetry without anything to predict (noise: every mode wants a large ridge) it
    stops within the top half of the grid with the whole grid's choice; on closed-loop telemetry, where some
    modes gain down to the grid's bottom, it tries everything.  A bad grid is refused by name."""
    g = torch.Generator().manual_seed(2)
    noise = [
        (torch.randn(81, 4, generator=g, dtype=torch.float64), torch.randn(80, 4, generator=g, dtype=torch.float64))
        for _ in range(6)
    ]
    plant, buf, m = _telemetry(1, episodes=5, length=150)
    loop = modal_runs([buf], modal_basis(plant.grid, m)[1], plant.grid.mask)
    grid = (1e-6, 1e-5, 1e-4, 1e-3, 1e-2, 1e-1, 1.0, 10.0)
    tried = []
    for runs in (noise, loop):
        full = fit_state_linear(runs, K, delay=2, ridge=grid, full_grid=True)
        fast = fit_state_linear(runs, K, delay=2, ridge=grid)
        assert full.info["ridge_tried"] == len(grid)
        assert fast.info["ridge_counts"] == full.info["ridge_counts"]
        torch.testing.assert_close(fast.weight, full.weight)
        torch.testing.assert_close(fast.val_error, full.val_error)
        tried.append(fast.info["ridge_tried"])
    assert tried[0] <= len(grid) // 2 and tried[1] == len(grid)
    for bad in ((), (0.0, 1e-3), (-1e-3,)):
        with pytest.raises(ConfigError, match="ridge"):
            fit_state_linear(loop, K, delay=2, ridge=bad)


def test_cpu_path_preset_is_cpu_with_the_refitted_level_path():
    from po4ao.learning.config import get_preset

    path, cpu = get_preset("cpu-path"), get_preset("cpu")
    assert (
        path.nn.linear_path,
        path.nn.linear_path_fit_episodes,
        path.nn.linear_path_refit_episodes,
        path.nn.linear_path_levels,
        path.mdp.n_history,
        path.nn.linear_path_fit_threads,
    ) == (True, 30, 10, 4, 24, 2)
    assert (path.rl, path.training, path.replay, path.integrator) == (cpu.rl, cpu.training, cpu.replay, cpu.integrator)
    assert (path.nn.filters, path.nn.ensemble_size, path.mdp.horizon) == (
        cpu.nn.filters,
        cpu.nn.ensemble_size,
        cpu.mdp.horizon,
    )
    with pytest.raises(ConfigError, match="linear_path_levels"):
        get_preset("cpu-path", ["nn.linear_path_levels=26"])  # more than k + 1
