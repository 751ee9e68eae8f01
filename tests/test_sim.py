"""The embedded AO simulator: delay, sign convention, closed-loop physics, noise, metrics."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from po4ao.control.integrator import IntegratorController
from po4ao.loop import ControlLoop, run_loop
from po4ao.pipeline import PipelineError
from po4ao.sim import AOSystem, get_scenario

QUIET = ["atmosphere.enabled=false", "wfs.noise=false"]


def tiny(overrides=(), batch=1, **kw):
    return AOSystem(get_scenario("tiny", list(overrides)), batch=batch, **kw)


def mode_image(system, j, amplitude):
    """Command image of KL mode j (phase RMS ``amplitude`` nm over the pupil)."""
    g = system.grid
    return g.to_image(g.modes[:, j] * amplitude).unsqueeze(0).expand(system.batch, -1, -1).contiguous()


def rms_after_settling(res, settle=120):
    return float(res.residual_rms_nm[settle:].double().pow(2).mean().sqrt())


# -------------------------------------------------------------------- quiet plant, delay
def test_flat_dm_no_turbulence_no_noise_gives_zero_observation():
    s = tiny(QUIET, batch=2)
    o = s.reset(0)
    assert torch.equal(o, torch.zeros_like(o))
    for _ in range(3):
        o = s.step(torch.zeros_like(o))
        assert torch.equal(o, torch.zeros_like(o))
    m = s.metrics()
    assert torch.equal(m["residual_rms_nm"], torch.zeros(2))
    assert torch.equal(m["strehl"], torch.ones(2))


@pytest.mark.parametrize("delay,extra", [(1, 0), (2, 0), (1, 1), (1, 2), (3, 0)])
def test_delay_impulse_response(delay, extra):
    """A command sent once is seen, exactly once, by the observation of the d-th step() after it."""
    d = delay + extra
    s = tiny(QUIET + [f"loop.delay_frames={delay}", f"loop.extra_delay_frames={extra}"])
    assert s.total_delay == d
    o = s.reset(0)
    poke = mode_image(s, 3, 20.0)  # a controlled KL mode, 20 nm RMS
    zero = torch.zeros_like(poke)
    seen = []
    for k in range(1, d + 4):
        o = s.step(poke if k == 1 else zero)
        seen.append(float(o.abs().max()))
        if k == d:
            # sign convention: o is the command change that cancels the residual -> -poke
            torch.testing.assert_close(o, -poke, rtol=0, atol=2e-3 * float(poke.abs().max()))
    assert [x > 0 for x in seen] == [k == d for k in range(1, d + 4)]


def test_single_actuator_poke_sign_convention():
    """A poke is sensed as (close to) minus its modal projection: a positive gain corrects."""
    s = tiny(QUIET)
    s.reset(0)
    g = s.grid
    p = g.projector(s.n_modes).double()
    for k in (0, g.n_valid // 3, g.n_valid // 2):
        v = torch.zeros(g.n_valid)
        v[k] = 0.05
        o = g.to_vector(s.step(g.to_image(v).unsqueeze(0))[0]).double()
        pv = p @ v.double()
        assert float(o @ v.double()) < 0
        assert float(torch.nn.functional.cosine_similarity(o, -pv, dim=0)) > 0.7


def test_turbulence_made_by_the_dm_is_observed_as_its_correction():
    """If the 'turbulence' is exactly a DM shape u, the observation is +u (for u in the controlled modes)."""
    s = tiny(QUIET)
    u = mode_image(s, 5, 30.0)

    class DmShapedDisturbance:
        def reset(self, generator):
            pass

        def phase(self, t, wind_scale=1.0):
            return s.dm_phase(u)

    s.atmosphere = DmShapedDisturbance()
    o = s.reset(0)
    torch.testing.assert_close(o, u, rtol=0, atol=2e-3 * float(u.abs().max()))
    # applying the observed correction (integrator gain 1) flattens the wavefront
    o = s.step(o)
    assert float(o.abs().max()) < 2e-3 * float(u.abs().max())
    assert float(s.metrics()["residual_rms_nm"][0]) < 0.05 * 30.0


def test_step_before_reset_and_bad_command_shape():
    s = tiny(QUIET)
    with pytest.raises(PipelineError, match="reset"):
        s.step(torch.zeros(1, 8, 8))
    s.reset(0)
    with pytest.raises(PipelineError, match="shape"):
        s.step(torch.zeros(2, 8, 8))
    # an unbatched command is accepted for batch 1
    assert s.step(torch.zeros(8, 8)).shape == (1, 8, 8)


def test_commands_are_clipped_and_masked():
    s = tiny(QUIET)
    s.reset(0)
    big = torch.full((1, 8, 8), 5.0)
    s.step(big)
    unit = torch.ones(1, 8, 8) * s.grid.mask
    ref = tiny(QUIET)
    ref.reset(0)
    ref.step(unit)
    torch.testing.assert_close(s.metrics()["residual_rms_nm"], ref.metrics()["residual_rms_nm"])


# ---------------------------------------------------------------- closed-loop stability
class KickThenIntegrate:
    """First action: a kick; then the integrator a_t = g o_t."""

    def __init__(self, kick, gain):
        self.kick, self.gain, self.first = kick, gain, True

    def act(self, history):
        if self.first:
            self.first = False
            return self.kick.clone()
        return self.gain * history.latest_obs


@pytest.mark.parametrize("d,g", [(1, 0.5), (1, 1.9), (1, 2.1), (2, 0.9), (2, 1.1), (3, 0.55), (3, 0.7)])
def test_integrator_stability_follows_delay_theory(d, g):
    """Pure integrator with d frames delay: characteristic polynomial z^d - z^{d-1} + g.

    Stable iff all roots are inside the unit circle: g < 2 (d=1), g < 1 (d=2),
    g < (√5-1)/2 (d=3).  The modal amplitude must decay/grow at the dominant root's rate.
    """
    s = tiny(QUIET + [f"loop.delay_frames={d}"])
    kick = mode_image(s, 2, 10.0)
    loop = ControlLoop(s, leak=1.0)
    loop.reset(0)
    res = loop.run(KickThenIntegrate(kick, g), 40 + d)
    norm = res.obs_sq[:, 0].double().sqrt().numpy()
    poly = np.zeros(d + 1)
    poly[0] += 1.0
    poly[1] -= 1.0
    poly[d] += g
    rho = max(abs(np.roots(poly)))
    critical = {1: 2.0, 2: 1.0, 3: (math.sqrt(5) - 1) / 2}[d]
    assert (rho < 1) == (g < critical)
    # growth/decay rate over 30 frames (peaks of the oscillation: use a max over one window)
    early = norm[d : d + 6].max()
    late = norm[d + 30 : d + 36].max()
    rate = (late / early) ** (1 / 30)
    assert rate == pytest.approx(rho, rel=0.03)


# ------------------------------------------------------------------- closed-loop physics
def test_loop_closes():
    s = tiny()
    res = run_loop(s, IntegratorController(0.4), 500)
    ol = float(res.open_loop_rms_nm.double().pow(2).mean().sqrt())
    cl = rms_after_settling(res)
    assert cl < 0.35 * ol
    assert float(res.strehl[120:].mean()) > 0.5
    # no correction: the residual is the open-loop turbulence
    res0 = run_loop(tiny(), IntegratorController(0.0), 50)
    torch.testing.assert_close(res0.residual_rms_nm, res0.open_loop_rms_nm, rtol=1e-5, atol=1e-3)


def test_servo_lag_grows_with_delay():
    r = []
    for d in (1, 2, 3):
        s = tiny(["wfs.noise=false", f"loop.delay_frames={d}"], batch=2)
        r.append(rms_after_settling(run_loop(s, IntegratorController(0.3), 500)))
    assert r[0] * 1.02 < r[1] and r[1] * 1.02 < r[2], r


def test_servo_lag_grows_with_wind_speed():
    r = []
    for w in (1.0, 2.0, 4.0):
        s = tiny(["wfs.noise=false", f"atmosphere.wind_scale={w}"], batch=2)
        r.append(rms_after_settling(run_loop(s, IntegratorController(0.4), 500)))
    assert r[0] * 1.15 < r[1] and r[1] * 1.15 < r[2], r


def test_residual_grows_as_flux_falls():
    r = []
    for ph in (1e5, 1e3, 2e2):
        s = tiny([f"wfs.photons_per_frame={ph}", "wfs.read_noise_e=1.0"], batch=2)
        r.append(rms_after_settling(run_loop(s, IntegratorController(0.3), 500)))
    assert r[0] < r[1] and r[1] * 1.1 < r[2], r


def _noise_only_obs_power(photons, read_noise, frames=150):
    s = tiny(
        ["atmosphere.enabled=false", f"wfs.photons_per_frame={photons}", f"wfs.read_noise_e={read_noise}"], batch=4
    )
    o = s.reset(0)
    z = torch.zeros_like(o)
    acc = []
    for _ in range(frames):
        o = s.step(z)
        acc.append(o.double().pow(2).sum(dim=(1, 2)))
    return float(torch.stack(acc).mean()), s


def test_photon_noise_scales_as_one_over_flux():
    p_lo, _ = _noise_only_obs_power(1e4, 0.0)
    p_hi, _ = _noise_only_obs_power(1e5, 0.0)
    assert p_lo / p_hi == pytest.approx(10.0, rel=0.1)


def test_read_noise_scales_as_one_over_flux_squared():
    # 30 and 300 photons per subaperture with 10 e- read noise: read-noise limited
    p_lo, s = _noise_only_obs_power(30 * 37, 10.0)
    p_hi, _ = _noise_only_obs_power(300 * 37, 10.0)
    assert s.n_subaps == 37
    assert p_lo / p_hi > 80  # photon-limited would be 10


def _noise_slopes(photons, read_noise, frames=300, batch=4):
    """Slopes (frames, batch, n_slopes) nm and observations of a flat DM without turbulence.

    With no turbulence and a flat DM the noiseless slopes are zero: what the simulator
    hands to its reconstructor is the WFS noise alone (captured at that call).  The torch
    kernel: the compiled frame does not call ``reconstruct`` (it draws the same noise,
    tests/test_sim_kernels.py).
    """
    s = tiny(
        ["atmosphere.enabled=false", f"wfs.photons_per_frame={photons}", f"wfs.read_noise_e={read_noise}"],
        batch=batch,
        kernel="torch",
    )
    captured = []
    reconstruct = s.reconstruct

    def spy(slopes):
        captured.append(slopes.detach().double().clone())
        return reconstruct(slopes)

    s.reconstruct = spy
    o = s.reset(0)
    z = torch.zeros_like(o)
    obs = [s.step(z).double() for _ in range(frames)]
    return torch.stack(captured[1:]), torch.stack(obs), s


def _valid_subapertures(n_sub, min_illumination, f=64):
    """Subapertures of an n_sub x n_sub Fried grid with >= min_illumination of their area in the pupil disc."""
    c = (np.arange(n_sub * f) + 0.5) / f - n_sub / 2
    yy, xx = np.meshgrid(c, c, indexing="ij")
    inside = (np.hypot(xx, yy) <= n_sub / 2).reshape(n_sub, f, n_sub, f).mean(axis=(1, 3))
    return int((inside >= min_illumination).sum())


def _rad2_to_nm2(var_rad2, wavelength_nm):
    return var_rad2 * (wavelength_nm / (2 * math.pi)) ** 2


def test_photon_noise_on_the_slopes_matches_rousset():
    """Measured slope noise = Rousset's photon noise of a diffraction-limited spot.

    Rousset (1999, in Roddier, *Adaptive Optics in Astronomy*, ch. 5): the phase difference
    across a subaperture measured by the centre of gravity of N photons has variance
    σ² = π²/(2 N) (N_T/N_D)² rad², N_T/N_D = 1 for a diffraction-limited spot; the slope is
    that phase difference as OPD, λ_WFS/(2π) nm per rad, per axis.  (A Gaussian-spot
    derivation, Thomas et al. 2006, gives π²/(2 ln 2 N): 1/ln 2 = 1.44x more.)
    """
    photons = 1e4
    sl, obs, s = _noise_slopes(photons, 0.0)
    w = s.scenario.wfs
    n_sub = _valid_subapertures(s.scenario.dm.n_act - 1, w.min_illumination)
    assert n_sub == s.n_subaps == 37
    n = photons / n_sub  # photons per subaperture and frame
    expected = _rad2_to_nm2(math.pi**2 / (2 * n), w.wavelength_nm)
    x, y = sl[..., :n_sub], sl[..., n_sub:]
    count = x.numel()
    tol = 4 * math.sqrt(2 / count)  # 4 sigma of a variance estimate (~2.7 %)
    assert float(x.pow(2).mean()) == pytest.approx(expected, rel=tol)
    assert float(y.pow(2).mean()) == pytest.approx(expected, rel=tol)
    # white, zero-mean noise: no bias, no correlation frame to frame, between neighbouring
    # subapertures, between the axes, or between the systems of the batch
    sd = math.sqrt(expected)
    assert abs(float(sl.mean())) < 4 * sd / math.sqrt(sl.numel())
    lim = 4 / math.sqrt(count)

    def corr(a, b):
        return float((a * b).mean() / math.sqrt(float(a.pow(2).mean() * b.pow(2).mean())))

    assert abs(corr(sl[1:], sl[:-1])) < lim
    assert abs(corr(x[..., 1:], x[..., :-1])) < lim
    assert abs(corr(x, y)) < lim
    assert abs(corr(sl[:, 0], sl[:, 1])) < 2 * lim
    # propagated through o = -C_m s: E‖o‖² = σ² ‖C_m‖_F², and o is exactly that reconstruction
    rec = s.reconstructor.double()
    torch.testing.assert_close(obs[..., s.grid.mask], -(sl @ rec.T), rtol=1e-4, atol=1e-6 * sd)
    power = float(obs.pow(2).sum(dim=(-2, -1)).mean())
    assert power == pytest.approx(expected * float(rec.pow(2).sum()), rel=0.03)


def test_read_noise_matches_the_centre_of_gravity_variance():
    """Measured slope noise = photon noise + the read noise of a centre of gravity, derived here.

    The centre of gravity over an N_s x N_s window, x_c = Σ x_i I_i / N, with independent read
    noise σ_e on every pixel, fluctuates by var(x_c) = σ_e² Σ x_i² / N² (pixel²); a spot of
    N_D pixels FWHM is λ/d wide, so x pixels are a phase difference 2π x / N_D across the
    subaperture.  Σ x_i² is summed over the pixel centres (Rousset's N_s⁴/12 is its continuum
    limit, 2.8 % more for N_s = 6).
    """
    photons_per_subap, read_e = 300.0, 3.0
    sl, _, s = _noise_slopes(photons_per_subap * 37, read_e)
    w = s.scenario.wfs
    ns, nd = w.detector_px_per_subap, w.spot_fwhm_px
    xi = np.arange(ns) - (ns - 1) / 2
    sum_x2 = ns * float((xi**2).sum())  # Σ over the window of x_i² (x along the slope axis)
    ron_rad2 = (2 * math.pi / nd) ** 2 * read_e**2 * sum_x2 / photons_per_subap**2
    photon_rad2 = math.pi**2 / (2 * photons_per_subap)
    assert ron_rad2 > 5 * photon_rad2  # read-noise dominated
    expected = _rad2_to_nm2(ron_rad2 + photon_rad2, w.wavelength_nm)
    measured = float(sl.pow(2).mean())
    assert measured == pytest.approx(expected, rel=0.05), (measured, expected)
    # 4x the read noise: the read-noise term 16x, the photon term unchanged
    sl4, _, _ = _noise_slopes(photons_per_subap * 37, 4 * read_e, frames=100)
    expected4 = _rad2_to_nm2(16 * ron_rad2 + photon_rad2, w.wavelength_nm)
    assert float(sl4.pow(2).mean()) == pytest.approx(expected4, rel=0.05)


def test_misregistration_degrades_the_centred_calibration():
    """Shifting the DM by 0.4 pitch after calibration makes the same integrator worse."""
    base = tiny(["wfs.noise=false"], batch=2)
    mis = tiny(["wfs.noise=false"], batch=2)
    mis.set_misregistration(0.4, 0.0)
    assert mis.misregistration == (0.4, 0.0, 0.0)
    torch.testing.assert_close(mis.interaction_matrix, base.interaction_matrix)  # calibration not redone
    r0 = rms_after_settling(run_loop(base, IntegratorController(0.6), 500))
    r1 = rms_after_settling(run_loop(mis, IntegratorController(0.6), 500))
    assert r1 > 1.03 * r0, (r0, r1)
    # the modal response is no longer the identity
    q = tiny(QUIET)
    q.set_misregistration(0.4, 0.0)
    q.reset(0)
    poke = mode_image(q, 3, 20.0)
    o = q.step(poke)
    assert float((o + poke).norm()) > 0.05 * float(poke.norm())


def test_misregistration_by_one_pitch_translates_the_dm_phase():
    s = tiny(QUIET)
    v = torch.zeros(1, 8, 8)
    v[0, 3, 3] = 0.1
    base = s.dm_phase(v)[0]
    s.set_misregistration(1.0, 0.0)
    shifted = s.dm_phase(v)[0]
    p = s.p  # pixels per pitch
    torch.testing.assert_close(shifted[:, p:], base[:, :-p], rtol=0, atol=1e-4 * float(base.abs().max()))
    s.set_misregistration(0.0, 1.0)
    torch.testing.assert_close(s.dm_phase(v)[0][p:, :], base[:-p, :], rtol=0, atol=1e-4 * float(base.abs().max()))
    s.set_misregistration(0.0, 0.0)
    torch.testing.assert_close(s.dm_phase(v)[0], base, rtol=0, atol=0)


def test_rotated_dm_path_agrees_with_separable_path():
    """The dense (rotation) influence path and the separable path agree at ~zero rotation."""
    s = tiny(QUIET)
    v = torch.randn(2, 8, 8) * 0.01 * s.grid.mask
    s.set_misregistration(0.2, -0.1, 0.0)
    a = s.dm_phase(v)
    s.set_misregistration(0.2, -0.1, 1e-9)
    b = s.dm_phase(v)
    torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-3)
    # a real rotation about the centre: the central actuator stays put, a corner one moves
    s.set_misregistration(0.0, 0.0, 90.0)
    c = s.dm_phase(v.transpose(1, 2).flip(1))  # rotate the command back by 90°
    s.set_misregistration(0.0, 0.0, 0.0)
    torch.testing.assert_close(c, s.dm_phase(v), rtol=1e-4, atol=1e-3 * float(c.abs().max()))


# -------------------------------------------------------------------- batch, determinism
def test_batch_systems_are_independent_and_element0_reproduces_batch1():
    sc = ["wfs.noise=false"]
    many = tiny(sc, batch=3)
    one = tiny(sc, batch=1)
    om, o1 = many.reset(4), one.reset(4)
    assert not torch.allclose(om[0], om[1]) and not torch.allclose(om[1], om[2])
    torch.testing.assert_close(om[:1], o1, rtol=1e-4, atol=1e-5)
    cm = torch.zeros_like(om)
    c1 = torch.zeros_like(o1)
    for _ in range(5):
        cm = cm + 0.3 * om
        c1 = c1 + 0.3 * o1
        om, o1 = many.step(cm), one.step(c1)
    torch.testing.assert_close(om[:1], o1, rtol=1e-3, atol=1e-4)


def test_reset_is_reproducible_and_seed_dependent():
    s = tiny(batch=2)

    def run(seed):
        o = s.reset(seed)
        out = [o.clone()]
        for _ in range(5):
            o = s.step(0.3 * o)
            out.append(o.clone())
        return torch.stack(out)

    a, b, c = run(11), run(11), run(12)
    assert torch.equal(a, b)
    assert not torch.allclose(a, c)


# ------------------------------------------------------------------------------- metrics
def test_metrics_shapes_units_and_marechal():
    s = tiny(batch=3)
    o = s.reset(0)
    for _ in range(10):
        o = s.step(0.4 * o)
    m = s.metrics()
    assert set(m) >= {"residual_rms_nm", "open_loop_rms_nm", "strehl"}
    for v in m.values():
        assert v.shape == (3,)
        assert torch.isfinite(v).all()
    assert ((m["strehl"] > 0) & (m["strehl"] <= 1)).all()
    lam = s.scenario.science.wavelength_nm
    torch.testing.assert_close(m["strehl"], torch.exp(-((2 * math.pi * m["residual_rms_nm"] / lam) ** 2)))
    # tiny: 2 m pupil, r0 = 12 cm -> several hundred nm open loop
    assert ((m["open_loop_rms_nm"] > 200) & (m["open_loop_rms_nm"] < 1500)).all()


def test_residual_rms_is_piston_removed_pupil_rms_of_dm_phase():
    """With no turbulence the residual is -DM phase; check against the dense influence matrix."""
    s = tiny(QUIET)  # total delay 1: the command of step() is applied to the measurement it returns
    s.reset(0)
    gen = torch.Generator().manual_seed(0)
    v = torch.randn(s.grid.n_valid, generator=gen, dtype=torch.float64) * 0.02
    s.step(s.grid.to_image(v.float()).unsqueeze(0))
    m = s.metrics()
    phase = (s.influence_matrix() @ v.numpy()).reshape(s.n_px, s.n_px)[s.pupil]
    expected = phase.std()  # population std = piston-removed RMS over the pupil
    assert float(m["residual_rms_nm"][0]) == pytest.approx(expected, rel=1e-4)
    assert float(m["open_loop_rms_nm"][0]) == 0.0
    lam = s.scenario.science.wavelength_nm
    assert float(m["strehl"][0]) == pytest.approx(math.exp(-((2 * math.pi * expected / lam) ** 2)), rel=1e-4)
    s.step(torch.zeros(1, 8, 8))
    assert float(s.metrics()["residual_rms_nm"][0]) == 0.0  # flat DM again


def test_open_loop_metric_is_the_pupil_rms_of_the_atmosphere():
    s = tiny(batch=2)
    s.reset(3)
    z = torch.zeros(2, 8, 8)
    for _ in range(7):
        s.step(z)
    atm = s.atmosphere.phase(7 / s.frame_rate).double().numpy()[:, s.pupil]
    np.testing.assert_allclose(s.metrics()["open_loop_rms_nm"].numpy(), atm.std(axis=1), rtol=1e-4)


def test_describe_reports_physical_summary():
    s = tiny()
    d = s.describe()
    assert d["n_act"] == 8 and d["n_valid_act"] == s.grid.n_valid and d["n_modes"] == 20
    assert d["pitch_m"] == pytest.approx(2.0 / 7)
    assert d["frame_rate_hz"] == 500.0 and d["total_delay_frames"] == 1
    assert d["photons_per_subap"] == pytest.approx(1e6 / s.n_subaps)


@pytest.mark.parametrize("batch", [1, 3])
def test_frame_is_the_sum_of_its_parts(batch):
    """One frame, recomputed from the public pieces: residual = disturbance - DM(applied command),
    slopes = the subaperture kernel (the definition) of the residual, o = reconstruct(slopes), and
    the metrics are the piston-removed pupil RMS in float64 (tolerances: float32 rounding)."""
    s = AOSystem(get_scenario("ghost-like", ["wfs.noise=false"]), batch=batch)
    s.reset(0)
    g = torch.Generator().manual_seed(2)
    for _ in range(3):
        cmd = 0.3 * torch.randn((batch,) + tuple(s.grid.shape), generator=g)
        o = s.step(cmd)
    applied = cmd.clamp(-1, 1) * s.command_mask  # total delay 1: the command just sent
    res, atm = s._last
    scale = float(atm.abs().max())
    torch.testing.assert_close(res, atm - s.dm_phase(applied), rtol=0, atol=2e-6 * scale)
    r = res.reshape(batch, 1, s.n_sub, s.p, s.n_sub, s.p)
    kernel = (r * s._slope_kernel).sum(-1).sum(3).reshape(batch, -1)[:, s._slope_idx]
    sl = s.slopes(res)
    torch.testing.assert_close(sl, kernel, rtol=0, atol=1e-5 * float(kernel.abs().max()))
    ref_o = s.reconstruct(kernel)
    torch.testing.assert_close(o, ref_o, rtol=0, atol=1e-5 * float(ref_o.abs().max()))
    m = s.metrics()
    pup = torch.from_numpy(s.pupil)
    for key, x in (("residual_rms_nm", res), ("open_loop_rms_nm", atm)):
        want = x.double()[:, pup].std(dim=1, correction=0)
        torch.testing.assert_close(m[key].double(), want, rtol=2e-4, atol=0)
    k2 = (2 * math.pi / s.scenario.science.wavelength_nm) ** 2
    torch.testing.assert_close(
        m["strehl"].double(), torch.exp(-k2 * m["residual_rms_nm"].double() ** 2), rtol=1e-5, atol=0
    )


def test_dm_operators_hold_no_subnormal_floats():
    """The influence tails are cut at 1e-12 of the peak: float32 subnormals (100x slower products
    on x86) never enter the per-frame DM operators."""
    tiny_f32 = torch.finfo(torch.float32).tiny
    for ov in ([], ["dm.rotation_deg=2.0"]):
        s = AOSystem(get_scenario("ghost-like", ov))
        for op in (s._gx, s._gy, s._gxT_pad) if s._dense_if is None else (s._dense_if, s._dense_if_pad):
            assert not ((op != 0) & (op.abs() < tiny_f32)).any()
