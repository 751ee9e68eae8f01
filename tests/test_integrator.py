"""Integrator baseline: gain scan, History ring buffer, command integrator, modal noise."""

from __future__ import annotations

import pytest
import torch

from po4ao.control.history import CommandIntegrator, History
from po4ao.control.integrator import IntegratorController, ModalNoise
from po4ao.geometry import circular_actuator_mask
from po4ao.jobs.gain_scan import gain_scan
from po4ao.loop import ControlLoop, run_loop, settle_frames
from po4ao.sim import AOSystem, get_scenario


# ------------------------------------------------------------------------------ gain scan
@pytest.fixture(scope="module")
def scan():
    sc = get_scenario("tiny", ["loop.delay_frames=2"])
    return gain_scan(lambda b: AOSystem(sc, batch=b, identical_batch=True), frames=400, seed=1)


def test_gain_scan_best_gain_is_interior_minimum(scan):
    g, r = scan.gains, scan.residual_var
    assert g == sorted(g) and len(g) == len(r) >= 15
    i = g.index(scan.best_gain)
    assert 0 < i < len(g) - 1, scan
    assert r[i] == min(r)
    assert r[i] < r[i - 1] and r[i] < r[i + 1]
    # U shape: low gains lag, high gains (delay 2: unstable above g = 1) blow up
    assert r[0] > 1.3 * r[i]
    assert r[-1] > 10 * r[i]
    # the refinement added ±0.05 around the best coarse gain
    assert any(abs(x - round(x, 1)) > 1e-6 for x in g)


def test_gain_scan_best_gain_decreases_with_delay():
    """More delay -> less phase margin -> lower optimal gain (stability limit 2, 1, 0.62 for d = 1, 2, 3)."""
    best = []
    for d in (1, 3):
        sc = get_scenario("tiny", [f"loop.delay_frames={d}", "wfs.noise=false"])
        res = gain_scan(lambda b: AOSystem(sc, batch=b, identical_batch=True), frames=300, seed=0, refine=False)
        best.append(res.best_gain)
    assert best[0] > best[1]
    assert best[1] < 0.62


def test_gain_scan_runs_one_gain_at_a_time_for_unbatched_plants():
    sc = get_scenario("tiny")
    built = []

    def make(b):
        built.append(b)
        return AOSystem(sc, batch=1)

    res = gain_scan(make, gains=(0.2, 0.4, 0.6), frames=100, refine=False)
    assert res.gains == [0.2, 0.4, 0.6] and len(res.residual_var) == 3
    assert built == [3]
    # identical to running each gain on its own
    single = run_loop(AOSystem(sc, batch=1), IntegratorController(0.4), 100, seed=0)
    assert res.residual_var[1] == pytest.approx(float(single.residual_var_per_system()[0]), rel=1e-6)


def test_per_system_gains_match_scalar_gains():
    sc = get_scenario("tiny", ["wfs.noise=false"])
    multi = run_loop(AOSystem(sc, batch=2, identical_batch=True), IntegratorController(torch.tensor([0.2, 0.5])), 60)
    for j, g in enumerate((0.2, 0.5)):
        one = run_loop(AOSystem(sc, batch=1), IntegratorController(g), 60)
        torch.testing.assert_close(multi.obs_sq[:, j], one.obs_sq[:, 0], rtol=1e-3, atol=1e-7)


def test_settle_frames():
    assert settle_frames(100) == 20 and settle_frames(5000) == 200 and settle_frames(3) == 0


# -------------------------------------------------------------------------------- History
def _frame(value, batch=2, shape=(4, 4)):
    return torch.full((batch,) + shape, float(value))


def test_history_channel_order_is_oldest_first():
    k = 3
    h = History(2, (4, 4), k)
    assert h.channels == 2 * k + 1
    h.reset(_frame(0))
    for t in range(1, 8):  # action a_{t-1} then observation o_t
        h.push_action(_frame(100 + t - 1))
        h.push_obs(_frame(t))
        st = h.state()
        assert st.shape == (2, 2 * k + 1, 4, 4)
        got_obs = st[0, : k + 1, 0, 0].tolist()
        got_act = st[0, k + 1 :, 0, 0].tolist()
        # o_{t-k} ... o_t (zeros before the first frame), a_{t-k} ... a_{t-1}
        exp_obs = [float(t - k + i) if t - k + i >= 0 else 0.0 for i in range(k + 1)]
        exp_act = [float(100 + t - k + i) if t - k + i >= 0 else 0.0 for i in range(k)]
        assert got_obs == exp_obs, (t, got_obs)
        assert got_act == exp_act, (t, got_act)
        assert torch.equal(h.latest_obs, _frame(t))


def test_history_does_not_allocate_between_frames():
    h = History(2, (4, 4), 2)
    h.reset(_frame(0))
    st = h.state()
    ptr = st.data_ptr()
    win = h.obs_window()
    for t in range(10):
        h.push_action(_frame(t))
        h.push_obs(_frame(t))
        s = h.state()
        assert s.data_ptr() == ptr
    # the windows are views into the preallocated rings (no copy)
    assert h.obs_window().untyped_storage().data_ptr() == win.untyped_storage().data_ptr()


def test_history_reset_clears_and_rejects_k0():
    h = History(1, (3, 3), 2)
    h.push_obs(_frame(5, 1, (3, 3)))
    h.push_action(_frame(6, 1, (3, 3)))
    h.reset()
    assert torch.equal(h.state(), torch.zeros(1, 5, 3, 3))
    with pytest.raises(ValueError):
        History(1, (3, 3), 0)


# ----------------------------------------------------------------------- command integrator
def test_command_integrator_leak_clip_and_mask():
    mask = torch.from_numpy(circular_actuator_mask(6))
    ci = CommandIntegrator(mask, batch=2, leak=0.9, clip=0.5)
    a = torch.full((2, 6, 6), 0.1)
    v = ci.update(a)
    torch.testing.assert_close(v, 0.1 * mask.float().expand(2, -1, -1))
    v = ci.update(a)
    torch.testing.assert_close(v, (0.9 * 0.1 + 0.1) * mask.float().expand(2, -1, -1))
    # with zero action the command decays geometrically: v_n = l^n v_0
    v0 = v.clone()
    for _ in range(5):
        v = ci.update(torch.zeros_like(a))
    torch.testing.assert_close(v, 0.9**5 * v0)
    # clipping to ±clip
    v = ci.update(torch.full((2, 6, 6), 10.0))
    assert float(v.max()) == 0.5
    v = ci.update(torch.full((2, 6, 6), -10.0))
    assert float(v.min()) == -0.5
    assert torch.equal(v[:, ~mask], torch.zeros_like(v[:, ~mask]))
    ci.reset()
    assert torch.equal(ci.command, torch.zeros(2, 6, 6))
    with pytest.raises(ValueError):
        CommandIntegrator(mask, 1, leak=0.0)
    with pytest.raises(ValueError):
        CommandIntegrator(mask, 1, leak=1.5)


def test_leak_forgets_a_kick_in_closed_loop():
    """With gain 0 the loop command is pure leak: after n frames it is l^n of the kick."""
    s = AOSystem(get_scenario("tiny", ["atmosphere.enabled=false", "wfs.noise=false"]))
    loop = ControlLoop(s, leak=0.8)
    loop.reset(0)
    kick = s.grid.to_image(s.grid.modes[:, 4] * 10.0).unsqueeze(0)

    class Once:
        first = True

        def act(self, h):
            if self.first:
                self.first = False
                return kick.clone()
            return torch.zeros_like(kick)

    res = loop.run(Once(), 6)
    norms = res.obs_sq[:, 0].double().sqrt()
    torch.testing.assert_close(norms[1:] / norms[:-1], torch.full((5,), 0.8, dtype=torch.float64), rtol=1e-3, atol=0)


# --------------------------------------------------------------------------- modal noise
def test_modal_noise_is_in_the_controlled_modes_with_requested_rms():
    s = AOSystem(get_scenario("tiny"))
    g = s.grid
    n = ModalNoise(g, 10, batch=64, seed=3)
    n.sigma = 0.02
    x = torch.stack([g.to_vector(n.sample()) for _ in range(20)]).double()  # (20, 64, n_valid)
    rms = float(x.pow(2).mean().sqrt())
    assert rms == pytest.approx(0.02, rel=0.05)
    p = g.projector(10).double()
    flat = x.reshape(-1, g.n_valid)
    torch.testing.assert_close(flat @ p, flat, atol=1e-5, rtol=0)
    # seeded
    a, b = ModalNoise(g, 10, 2, seed=5), ModalNoise(g, 10, 2, seed=5)
    a.sigma = b.sigma = 0.1
    assert torch.equal(a.sample(), b.sample())


class _SaturatingSensor:
    """Wraps a plant; once the loop has diverged the sensor under-reports (like saturated spots)."""

    def __init__(self, plant):
        self.p = plant
        self.grid, self.batch = plant.grid, plant.batch

    def reset(self, seed=0):
        return self.p.reset(seed)

    def step(self, cmd):
        o = self.p.step(cmd)
        m = self.p.metrics()
        bad = (m["residual_rms_nm"] > m["open_loop_rms_nm"]).view(-1, 1, 1)
        return torch.where(bad, o * 1e-3, o)

    def metrics(self):
        return self.p.metrics()


def test_gain_scan_rejects_a_diverged_loop_that_the_sensor_under_reports():
    sc = get_scenario("tiny", ["loop.extra_delay_frames=2"])  # 3 frames: gains above ~0.6 diverge
    make = lambda b: _SaturatingSensor(AOSystem(sc, batch=b, identical_batch=True))  # noqa: E731
    r = gain_scan(make, gains=(0.2, 0.3, 1.5, 1.9), frames=400, refine=False)
    assert r.best_gain in (0.2, 0.3)
    assert r.residual_var[-1] == float("inf")
