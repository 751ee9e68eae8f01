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
def _single_layer(
    speed, direction_deg, n_px=32, dx=0.1, size_m=12.8, batch=1, identical=False, seed=0, screens="periodic"
):
    atm = FrozenFlowAtmosphere(
        batch,
        n_px,
        dx,
        0.1,
        5.0,
        (1.0,),
        (speed,),
        (direction_deg,),
        size_m,
        dtype=torch.float64,
        identical_batch=identical,
        screens=screens,
    )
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
    expected = (
        (1 - fx) * (1 - fy) * r(scr, 2, 1)
        + fx * (1 - fy) * r(scr, 3, 1)
        + (1 - fx) * fy * r(scr, 2, 2)
        + fx * fy * r(scr, 3, 2)
    )[:n, :n]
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
    atm = FrozenFlowAtmosphere(
        4, 16, 0.1, 0.1, 5.0, (0.8, 0.2), (10.0, 10.0), (0.0, 90.0), 25.6, dtype=torch.float64, screens="periodic"
    )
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


@pytest.mark.parametrize("screens", ["periodic", "extruded"])
def test_identical_batch_gives_identical_screens(screens):
    same = _single_layer(10.0, 20.0, batch=3, identical=True, screens=screens)
    p = same.phase(0.123)
    assert torch.equal(p[0], p[1]) and torch.equal(p[0], p[2])
    diff = _single_layer(10.0, 20.0, batch=3, identical=False, screens=screens)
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


# ------------------------------------------------------------------ extruded (never repeating) screens
# Defaults of the ghost-like system: 8 m pupil on 92 px, r0 = 15 cm, L0 = 30 m, 350 Hz.
GL_DX, GL_R0, GL_L0, GL_RATE = 8.0 / 92, 0.15, 30.0, 350.0


def _extruded(batch, px_per_frame, n_px=92, dx=GL_DX, seed=1, layers=None):
    """One layer moving by ``px_per_frame = (sx, sy)`` pupil pixels per 350 Hz frame."""
    sx, sy = px_per_frame
    speed, ang = math.hypot(sx, sy) * dx * GL_RATE, math.degrees(math.atan2(sy, sx))
    atm = FrozenFlowAtmosphere(
        batch, n_px, dx, GL_R0, GL_L0, (1.0,), (speed,), (ang,), 64.0, dtype=torch.float64, screens="extruded"
    )
    atm.reset(torch.Generator().manual_seed(seed))
    return atm


@pytest.mark.parametrize("px_per_frame", [(1, 0), (-2, 1)])
def test_extruded_screen_structure_function_vs_von_karman(px_per_frame):
    """After 2+ screen widths of extrusion the screen is all extruded content; its structure
    function along and across the flow matches Von Kármán within 10 % from 1 px to the
    pupil size, at the default outer scale (L0 = 30 m, ~4 pupils) and pupil sampling."""
    atm = _extruded(128, px_per_frame)
    n = atm.n_ext
    frames = 2 * n // max(abs(px_per_frame[0]), abs(px_per_frame[1])) + 5
    acc = {sep: [] for sep in (1, 3, 10, 30, 60, 80)}
    for k in range(frames + 4 * 40):
        atm.phase(k / GL_RATE)
        if k >= frames and (k - frames) % 40 == 0:
            scr = atm.screen()[0][:, 0].numpy() / NM_PER_RAD_500  # (B, n, n) rad
            for sep in acc:
                acc[sep].append(
                    (((scr[:, :, sep:] - scr[:, :, :-sep]) ** 2).mean(), ((scr[:, sep:] - scr[:, :-sep]) ** 2).mean())
                )
    assert (np.abs(atm._corner[0]) > 2 * n).any()  # the first (FFT) screen has long left
    for sep, v in acc.items():
        theory = float(von_karman_structure_function(sep * GL_DX, GL_R0, GL_L0))
        along_x, along_y = np.mean(v, axis=0) / theory
        assert along_x == pytest.approx(1.0, abs=0.10), (sep, along_x)
        assert along_y == pytest.approx(1.0, abs=0.10), (sep, along_y)


@pytest.mark.parametrize("px_per_frame", [(1, 0), (0, -1), (2, 1), (-1.5, 0.7)])
def test_extruded_flow_is_a_translation(px_per_frame):
    """Frozen flow: the phase k frames later is the earlier phase moved by k v / dx, on the overlap."""
    atm = _extruded(2, px_per_frame, n_px=40)
    for k in range(300):  # far into the extruded part
        atm.phase(k / GL_RATE)
    p0 = atm.phase(300 / GL_RATE).numpy()
    sx, sy = px_per_frame
    for k in (2, 6):
        dx_px, dy_px = sx * k, sy * k
        p = atm.phase((300 + k) / GL_RATE).numpy()
        if float(dx_px).is_integer() and float(dy_px).is_integer():
            ix, iy = int(dx_px), int(dy_px)
            n = p.shape[-1]
            a = p[:, max(iy, 0) : n + min(iy, 0), max(ix, 0) : n + min(ix, 0)]
            b = p0[:, max(-iy, 0) : n + min(-iy, 0), max(-ix, 0) : n + min(-ix, 0)]
            np.testing.assert_allclose(a, b, rtol=0, atol=1e-9)
        else:  # sub-pixel: bilinear interpolation of the current screen at the wind position
            scr, corner = atm.screen()
            shift = -np.array([sx, sy]) * (300 + k)  # window start (content px) at this time
            x0, y0 = np.floor(shift).astype(int) - corner[0]
            fx, fy = shift - np.floor(shift)
            s = scr[:, 0].numpy()
            n = p.shape[-1]
            w = lambda ox, oy: s[:, y0 + oy : y0 + oy + n, x0 + ox : x0 + ox + n]  # noqa: E731
            expected = (
                (1 - fx) * (1 - fy) * w(0, 0) + fx * (1 - fy) * w(1, 0) + (1 - fx) * fy * w(0, 1) + fx * fy * w(1, 1)
            )
            np.testing.assert_allclose(p, expected, rtol=0, atol=1e-9)


def test_extruded_temporal_cross_correlation_peaks_at_the_wind_shift():
    """Cross-correlating two phases τ apart (gradients, to whiten) peaks at v τ / dx pixels."""
    sx, sy = 1.3, -0.6  # px per frame
    atm = _extruded(4, (sx, sy), n_px=64)
    for k in range(200):
        atm.phase(k / GL_RATE)
    lag = 10
    a = np.diff(atm.phase(200 / GL_RATE).numpy(), axis=2)
    b = np.diff(atm.phase((200 + lag) / GL_RATE).numpy(), axis=2)
    a, b = a - a.mean(axis=(1, 2), keepdims=True), b - b.mean(axis=(1, 2), keepdims=True)
    xc = np.fft.ifft2(np.conj(np.fft.fft2(a)) * np.fft.fft2(b)).real.sum(0)
    iy, ix = np.unravel_index(np.argmax(xc), xc.shape)
    iy, ix = (
        (iy + xc.shape[0] // 2) % xc.shape[0] - xc.shape[0] // 2,
        (ix + xc.shape[1] // 2) % xc.shape[1] - xc.shape[1] // 2,
    )
    assert (ix, iy) == (round(sx * lag), round(sy * lag))  # content moves along +v


def test_extruded_turbulence_never_repeats_in_1e5_frames():
    """No frame of 10⁵ comes back: the best match of a frame's phase gradient among all frames
    more than a screen crossing away stays far from a repeat.  The periodic screen, run the
    same way, repeats exactly (correlation 1) — the check can fail."""

    def best_match(screens, frames):
        atm = FrozenFlowAtmosphere(
            1, 16, 0.1, 0.15, 30.0, (1.0,), (0.1 * GL_RATE,), (0.0,), 6.4, dtype=torch.float64, screens=screens
        )
        atm.reset(torch.Generator().manual_seed(4))
        anchors, best, chunk = None, 0.0, []
        for k in range(frames):
            g = np.diff(atm.phase(k / GL_RATE)[0].numpy(), axis=1).ravel()  # 1 px per frame along x
            g = (g - g.mean()) / np.linalg.norm(g - g.mean())
            if k < 8:
                anchors = g[None] if anchors is None else np.vstack([anchors, g])
            chunk.append(g)
            if len(chunk) == 2000 or k == frames - 1:
                c = np.abs(np.stack(chunk) @ anchors.T)  # (frames, anchors)
                frame = np.arange(k - len(chunk) + 1, k + 1)[:, None]
                far = frame - np.arange(8)[None] > 3 * 16  # more than 3 windows of flow apart
                best = max(best, float(c[far].max(initial=0.0)))
                chunk = []
        return best

    assert best_match("periodic", 200) > 0.999  # period: 64 px = 64 frames
    assert best_match("extruded", 100_000) < 0.6


def test_extruded_atmosphere_state_round_trip_is_bit_identical():
    sc = get_scenario("tiny")
    s = AOSystem(sc, batch=2)
    s.reset(3)
    zero = torch.zeros((2, sc.dm.n_act, sc.dm.n_act))
    for _ in range(100):
        s.step(zero)
    state = s.get_state()
    assert "atmosphere" in state
    ref = [s.step(zero).clone() for _ in range(200)]
    s2 = AOSystem(sc, batch=2)
    s2.set_state(state)
    got = [s2.step(zero).clone() for _ in range(200)]
    assert all(torch.equal(a, b) for a, b in zip(ref, got))
    # same seed, same turbulence; another seed, another one
    s.reset(3)
    s2.reset(3)
    assert torch.equal(s.step(zero), s2.step(zero))
    s2.reset(4)
    assert not torch.equal(s.step(zero), s2.step(zero))


def test_extruded_long_jump_and_variance_stay_von_karman():
    """A jump of many screens (e.g. phase(t) far ahead) gives fresh turbulence of the right variance."""
    atm = _extruded(64, (1, 0), n_px=40)
    v0 = atm.phase(0.0).numpy().var(axis=(1, 2)).mean()
    p = atm.phase(1e4).numpy()  # 3.5 million px of flow
    assert np.isfinite(p).all()
    assert p.var(axis=(1, 2)).mean() == pytest.approx(v0, rel=0.3)
    pts = np.stack(np.meshgrid(np.arange(40), np.arange(40)), -1).reshape(-1, 2) * GL_DX
    d = np.sqrt(((pts[:, None] - pts[None]) ** 2).sum(-1))
    theory = 0.5 * von_karman_structure_function(d, GL_R0, GL_L0).mean() * NM_PER_RAD_500**2
    assert p.var(axis=(1, 2)).mean() == pytest.approx(theory, rel=0.2)


def test_atmosphere_screens_config_is_validated():
    from po4ao.config import ConfigError

    with pytest.raises(ConfigError, match="atmosphere.screens"):
        get_scenario("tiny", ["atmosphere.screens=frozen"])
    assert get_scenario("ghost-like").atmosphere.screens == "extruded"
    with pytest.raises(ValueError, match="screens"):
        FrozenFlowAtmosphere(1, 8, 0.1, 0.1, 5.0, (1.0,), (1.0,), (0.0,), 3.2, screens="tiled")


def _reference_frame(atm, screens, corner, target, noise):
    """One frame of extrusion, line by line in float64, from the operator's definition.

    ``screens`` (L, n, n) and ``corner`` (L, 2) are the screens before the frame; each layer
    takes its column steps, then its row steps; the lines draw their white noise in round-major
    order (round r, then the layers that have an r-th step), as the simulator does.
    """
    op, n = atm.operator, atm.n_ext
    a, b = op.A, op.B
    plans = []
    for l in range(atm.n_layers):
        dx, dy = (target[l] - corner[l]).tolist()
        plans.append([(0, int(np.sign(dx)))] * abs(dx) + [(1, int(np.sign(dy)))] * abs(dy))
    s = [screens[l].astype(np.float64).copy() for l in range(atm.n_layers)]
    row = 0
    for r in range(max(len(p) for p in plans)):
        for l, plan in enumerate(plans):
            if r >= len(plan):
                continue
            axis, step = plan[r]
            scr = s[l] if axis == 0 else s[l].T  # a new column of scr (x = columns)
            along = n - op.depth if step > 0 else op.depth - 1
            new = a @ scr[op.pos, along] + math.sqrt(atm.fractions[l]) * (b @ noise[row])
            row += 1
            scr = (
                np.concatenate([scr[:, 1:], new[:, None]], 1)
                if step > 0
                else np.concatenate([new[:, None], scr[:, :-1]], 1)
            )
            s[l] = scr if axis == 0 else scr.T
    return np.stack(s), row


@pytest.mark.parametrize("batch", [1, 3])
def test_extrusion_matches_the_line_by_line_reference(batch):
    """The batched extrusion (per round one gather of stencils and innovation noise, one product
    with [A B]ᵀ and one scatter; the noise of the whole frame drawn at once) is the operator's
    definition applied line by line, to float32 rounding, for the ghost-like layers (up to ~3.4
    lines per frame, all four edges), for every system of a batch (the last one checked)."""
    a = get_scenario("ghost-like").atmosphere
    atm = FrozenFlowAtmosphere(
        batch,
        40,
        GL_DX,
        a.r0_m,
        a.L0_m,
        a.cn2_fractions,
        a.wind_speed_mps,
        a.wind_dir_deg,
        64.0,
        dtype=torch.float64,
        screens="extruded",
    )
    atm.reset(torch.Generator().manual_seed(4))
    for k in range(40):  # past the first buffer moves of the fast layers
        atm.phase(k / GL_RATE)
    for k in range(40, 140):
        scr, corner = atm.screen()
        scr = scr[-1].numpy().copy()
        state = atm._rngs[-1].bit_generator.state
        shift = -atm.velocity * (k / GL_RATE) / atm.dx
        target = np.floor(shift).astype(np.int64) - atm.guard
        atm.phase(k / GL_RATE)
        total = int(np.abs(target - corner).sum())
        rng = np.random.Generator(np.random.PCG64())
        rng.bit_generator.state = state
        noise = rng.standard_normal((total, atm.n_ext), dtype=np.float32).astype(np.float64)
        ref, used = _reference_frame(atm, scr, corner, target, noise)
        got, got_corner = atm.screen()
        assert used == total and np.array_equal(got_corner, target)
        np.testing.assert_allclose(got[-1].numpy(), ref, rtol=0, atol=2e-5 * np.abs(ref).max())
        # and the next frame continues from the simulator's own screens (no drift builds up)


def test_phase_out_buffer_and_padded_rows():
    """``phase(t, out=)`` writes the OPD into the first n_px columns of padded rows and returns that
    view; without ``out`` the same numbers come back."""
    atm = _extruded(2, (1.3, -0.6), n_px=40)
    for k in range(50):
        atm.phase(k / GL_RATE)
    ref = atm.phase(50 / GL_RATE).clone()
    out = torch.full((2, 40, 41), float("nan"), dtype=torch.float64)
    got = atm.phase(50 / GL_RATE, out=out)
    assert got.data_ptr() == out.data_ptr() and got.shape == (2, 40, 40)
    assert torch.equal(got, ref) and torch.isfinite(out).all()
