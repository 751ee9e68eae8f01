"""Von Kármán phase screens and frozen flow, checked against turbulence theory."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.integrate import quad

from po4ao.sim import AOSystem, get_scenario
from po4ao.sim.atmosphere import (
    FrozenFlowAtmosphere,
    fft_phase_screens,
    von_karman_covariance,
    von_karman_psd,
    von_karman_structure_function,
)

NM_PER_RAD_500 = 500.0 / (2 * math.pi)


# ----------------------------------------------------------------------- theory functions
def test_von_karman_variance_matches_closed_form():
    """σ² = 0.0858 (L0/r0)^{5/3} rad² (e.g. Conan 2000 / Sasiela), independent of the code's constants."""
    for r0, L0 in [(0.1, 5.0), (0.15, 30.0), (0.12, 20.0)]:
        var = float(von_karman_covariance(0.0, r0, L0))
        assert var == pytest.approx(0.0858 * (L0 / r0) ** (5 / 3), rel=0.01)


def test_von_karman_variance_is_integral_of_psd():
    r0, L0 = 0.1, 5.0
    integral = quad(lambda f: 2 * math.pi * f * von_karman_psd(f, r0, L0), 0, np.inf, limit=500)[0]
    assert float(von_karman_covariance(0.0, r0, L0)) == pytest.approx(integral, rel=1e-3)


@pytest.mark.parametrize("L0", [1e4, 100.0, 10.0])
@pytest.mark.parametrize("r", [0.01, 0.03, 0.1])
def test_structure_function_small_separation_expansion(r, L0):
    """For r << L0: D(r) = 6.88 (r/r0)^{5/3} [1 - 1.485 (r/L0)^{1/3} + O((r/L0)^2)] (Kolmogorov + outer-scale term)."""
    r0 = 0.1
    d = float(von_karman_structure_function(r, r0, L0))
    assert d == pytest.approx(6.88 * (r / r0) ** (5 / 3) * (1 - 1.485 * (r / L0) ** (1 / 3)), rel=3e-3)
    # a shorter outer scale lowers the structure function
    assert float(von_karman_structure_function(r, r0, L0 / 10)) < d


def test_structure_function_saturates_at_twice_variance():
    r0, L0 = 0.1, 5.0
    d = float(von_karman_structure_function(20 * L0, r0, L0))
    assert d == pytest.approx(2 * float(von_karman_covariance(0.0, r0, L0)), rel=1e-3)


# ------------------------------------------------------------------------ FFT screens
@pytest.fixture(scope="module")
def screens_rad():
    """16 screens, 256² px of 10 cm (25.6 m = 5 L0), r0 = 10 cm, L0 = 5 m; phase in rad at 500 nm."""
    g = torch.Generator().manual_seed(1)
    s = fft_phase_screens(16, 256, 0.1, 0.1, 5.0, g)
    assert s.shape == (16, 256, 256) and s.dtype == torch.float64
    return s.numpy() / NM_PER_RAD_500


@pytest.mark.parametrize("sep_px", [3, 5, 10, 20, 40])
def test_screen_structure_function_vs_theory(screens_rad, sep_px):
    s = screens_rad
    dx, r0, L0 = 0.1, 0.1, 5.0
    # periodic screens: np.roll gives every pair at this separation, along x and along y
    dphi_x = s - np.roll(s, sep_px, axis=2)
    dphi_y = s - np.roll(s, sep_px, axis=1)
    measured = 0.5 * ((dphi_x**2).mean() + (dphi_y**2).mean())
    theory = float(von_karman_structure_function(sep_px * dx, r0, L0))
    assert measured == pytest.approx(theory, rel=0.10)


def test_screen_variance_vs_theory(screens_rad):
    """The screen variance matches the finite-L0 variance (the screen is 5 L0 wide)."""
    var = screens_rad.var(axis=(1, 2)).mean()
    assert var == pytest.approx(float(von_karman_covariance(0.0, 0.1, 5.0)), rel=0.10)
    # and it is far below what an infinite outer scale would give for this screen size
    assert var < 0.5 * 0.0858 * (25.6 / 0.1) ** (5 / 3)


def test_screens_are_piston_free_and_scale_with_r0():
    g1 = torch.Generator().manual_seed(3)
    g2 = torch.Generator().manual_seed(3)
    a = fft_phase_screens(2, 64, 0.1, 0.1, 5.0, g1)
    b = fft_phase_screens(2, 64, 0.1, 0.2, 5.0, g2)
    assert a.mean(dim=(1, 2)).abs().max() < 1e-9 * a.abs().max()
    # same white noise: the screen scales as r0^{-5/6}
    ratio = (a / b)[a.abs() > 1e-6 * a.abs().max()]
    assert torch.allclose(ratio, torch.full_like(ratio, 2 ** (5 / 6)), rtol=1e-9)


def test_screens_seeded_determinism():
    def draw(seed):
        return fft_phase_screens(3, 64, 0.1, 0.1, 5.0, torch.Generator().manual_seed(seed))

    a, b, c = draw(5), draw(5), draw(6)
    assert torch.equal(a, b)
    assert not torch.allclose(a, c)
    # the screens of one draw are independent of each other
    assert not torch.allclose(a[0], a[1])


# ------------------------------------------------------------------------ frozen flow
def _single_layer(speed, direction_deg, n_px=32, dx=0.1, size_m=12.8, batch=1, identical=False, seed=0):
    atm = FrozenFlowAtmosphere(batch, n_px, dx, 0.1, 5.0, (1.0,), (speed,), (direction_deg,), size_m,
                               dtype=torch.float64, identical_batch=identical)
    atm.reset(torch.Generator().manual_seed(seed))
    return atm


def _base_screen(atm):
    """The periodic screen of system 0, layer 0 (size x size), as numpy."""
    return atm.screens[0, 0, : atm.size, : atm.size].numpy()


def test_frozen_flow_phase_at_t0_is_the_screen():
    atm = _single_layer(10.0, 0.0)
    scr = _base_screen(atm)
    np.testing.assert_allclose(atm.phase(0.0)[0].numpy(), scr[: atm.n_px, : atm.n_px], rtol=0, atol=1e-9)


@pytest.mark.parametrize("direction,axis", [(0.0, 1), (90.0, 0)])
def test_frozen_flow_integer_pixel_translation(direction, axis):
    """Wind along +x (0°) moves the pattern to larger column index, along +y (90°) to larger row index."""
    v, dx = 10.0, 0.1
    atm = _single_layer(v, direction, dx=dx)
    scr = _base_screen(atm)
    n = atm.n_px
    for shift_px in (1, 3, 7):
        t = shift_px * dx / v
        got = atm.phase(t)[0].numpy()
        expected = np.roll(scr, shift_px, axis=axis)[:n, :n]
        np.testing.assert_allclose(got, expected, rtol=0, atol=1e-8)
        # equivalently: phase(t) shifted back by v t equals phase(0)
        p0 = atm.phase(0.0)[0].numpy()
        if axis == 1:
            np.testing.assert_allclose(got[:, shift_px:], p0[:, : n - shift_px], atol=1e-8)
        else:
            np.testing.assert_allclose(got[shift_px:, :], p0[: n - shift_px, :], atol=1e-8)


def test_frozen_flow_subpixel_is_bilinear_interpolation():
    v, dx = 10.0, 0.1
    # 0.3 px along x
    atm = _single_layer(v, 0.0, dx=dx)
    scr = _base_screen(atm)
    n = atm.n_px
    t = 0.3 * dx / v
    expected = (0.7 * scr + 0.3 * np.roll(scr, 1, axis=1))[:n, :n]
    np.testing.assert_allclose(atm.phase(t)[0].numpy(), expected, atol=1e-8)
    # diagonal: (2.25, 1.6) px along (x, y)
    sx, sy = 2.25, 1.6
    speed, ang = math.hypot(sx, sy) * dx / 0.01, math.degrees(math.atan2(sy, sx))
    atm = _single_layer(speed, ang, dx=dx)
    scr = _base_screen(atm)
    fx, fy = sx - 2, sy - 1
    r = lambda a, kx, ky: np.roll(np.roll(a, ky, axis=0), kx, axis=1)  # noqa: E731
    expected = ((1 - fx) * (1 - fy) * r(scr, 2, 1) + fx * (1 - fy) * r(scr, 3, 1)
                + (1 - fx) * fy * r(scr, 2, 2) + fx * fy * r(scr, 3, 2))[:n, :n]
    np.testing.assert_allclose(atm.phase(0.01)[0].numpy(), expected, atol=1e-8)


def test_frozen_flow_is_periodic_and_wind_scale_is_time_scale():
    v, dx = 10.0, 0.1
    atm = _single_layer(v, 30.0, dx=dx)
    period = atm.size * dx  # metres; the screen wraps around
    # along 30° the pattern repeats when both displacement components are multiples of the period
    # -> test along x only with a second atmosphere
    atm_x = _single_layer(v, 0.0, dx=dx)
    np.testing.assert_allclose(atm_x.phase(period / v).numpy(), atm_x.phase(0.0).numpy(), atol=1e-8)
    np.testing.assert_allclose(atm.phase(0.37, wind_scale=2.0).numpy(), atm.phase(0.74).numpy(), atol=1e-9)
    # wind_scale=0 freezes the flow
    np.testing.assert_allclose(atm.phase(5.0, wind_scale=0.0).numpy(), atm.phase(0.0).numpy(), atol=0)


def test_layer_fractions_scale_layer_variance():
    """Layer l has r0_l = r0 f_l^{-3/5}: its variance is f_l times the total."""
    atm = FrozenFlowAtmosphere(4, 16, 0.1, 0.1, 5.0, (0.8, 0.2), (10.0, 10.0), (0.0, 90.0), 25.6,
                               dtype=torch.float64)
    atm.reset(torch.Generator().manual_seed(2))
    scr = atm.screens[:, :, : atm.size, : atm.size] / NM_PER_RAD_500
    var = scr.var(dim=(2, 3)).mean(0).numpy()
    total = float(von_karman_covariance(0.0, 0.1, 5.0))
    assert var[0] == pytest.approx(0.8 * total, rel=0.15)
    assert var[1] == pytest.approx(0.2 * total, rel=0.15)


def test_atmosphere_requires_reset():
    atm = FrozenFlowAtmosphere(1, 8, 0.1, 0.1, 5.0, (1.0,), (1.0,), (0.0,), 3.2)
    with pytest.raises(RuntimeError, match="reset"):
        atm.phase(0.0)


def test_identical_batch_gives_identical_screens():
    same = _single_layer(10.0, 20.0, batch=3, identical=True)
    p = same.phase(0.123)
    assert torch.equal(p[0], p[1]) and torch.equal(p[0], p[2])
    diff = _single_layer(10.0, 20.0, batch=3, identical=False)
    q = diff.phase(0.123)
    assert not torch.allclose(q[0], q[1]) and not torch.allclose(q[1], q[2])


def test_aosystem_identical_batch_shares_turbulence_not_noise():
    sc = get_scenario("tiny")
    s = AOSystem(sc, batch=3, identical_batch=True)
    o = s.reset(0)
    zero = torch.zeros_like(o)
    o = s.step(zero)
    m = s.metrics()
    res, atm = s._last
    assert torch.equal(atm[0], atm[1]) and torch.equal(atm[0], atm[2])
    torch.testing.assert_close(m["open_loop_rms_nm"][0], m["open_loop_rms_nm"][1], rtol=1e-6, atol=0)
    assert not torch.equal(o[0], o[1])  # independent WFS noise
    s_nonoise = AOSystem(get_scenario("tiny", ["wfs.noise=false"]), batch=3, identical_batch=True)
    o = s_nonoise.reset(0)
    o = s_nonoise.step(zero)
    assert torch.equal(o[0], o[1]) and torch.equal(o[0], o[2])


def test_aosystem_open_loop_variance_vs_theory():
    """Piston-removed pupil variance of the simulated turbulence vs ½ <D(|x - x'|)> over the pupil.

    For a stationary phase, the piston-removed variance averaged over the pupil is exactly
    half the pupil-averaged structure function; this is independent of the simulator.
    """
    sc = get_scenario("tiny")
    s = AOSystem(sc, batch=16)
    pup = s.pupil
    pts = np.stack(np.nonzero(pup), 1) * s.dx
    d = np.sqrt(((pts[:, None] - pts[None]) ** 2).sum(-1))
    a = sc.atmosphere
    theory = 0.5 * von_karman_structure_function(d, a.r0_m, a.L0_m).mean() * NM_PER_RAD_500**2
    var = []
    for seed in range(3):
        s.reset(seed)
        for t in (0.0, 0.4, 0.8):  # ~6-10 m of wind between samples
            ph = s.atmosphere.phase(t).double().numpy()[:, pup]
            var.append(ph.var(axis=1))
    var = np.concatenate(var)
    assert var.mean() == pytest.approx(theory, rel=0.15)
