"""Science camera (po4ao.sim.camera): PSF physics, coronagraphs, contrast curves, FITS files."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from po4ao.control.integrator import IntegratorController
from po4ao.loop import ControlLoop
from po4ao.sim import AOSystem, get_scenario
from po4ao.sim.camera import ScienceCamera, bench_limit, control_radius, open_loop, read_fits

LAM = 1650.0


def disc_pupil(n: int = 64) -> np.ndarray:
    """A pupil disc filling the n x n grid, pixel centres (the AOSystem convention)."""
    c = (np.arange(n) + 0.5) / n - 0.5
    return np.hypot(c[:, None], c[None, :]) <= 0.5


def smooth_phase_opd(n: int, rms_rad: float, seed: int, pupil: np.ndarray) -> torch.Tensor:
    """A smooth random OPD (nm) of ``rms_rad`` piston-removed RMS phase over the pupil at LAM."""
    rng = np.random.default_rng(seed)
    k = np.fft.fftfreq(n)
    filt = np.exp(-(k[:, None] ** 2 + k[None, :] ** 2) / (2 * 0.05**2))
    f = np.fft.ifft2(np.fft.fft2(rng.standard_normal((n, n))) * filt).real
    v = f[pupil]
    f = (f - v.mean()) / v.std() * rms_rad
    return torch.from_numpy(f * LAM / (2 * math.pi))[None]


def flat(n: int = 64, batch: int = 1) -> torch.Tensor:
    return torch.zeros((batch, n, n), dtype=torch.float64)


# ----------------------------------------------------------------------- PSF physics
@pytest.mark.parametrize("sampling", [3.0, 8.0])
def test_flat_wavefront_peak_on_axis_and_first_dark_ring(sampling):
    cam = ScienceCamera(disc_pupil(), LAM, sampling=sampling)
    cam.add(flat())
    img = cam.psf()[0]
    assert cam.sampling == pytest.approx(sampling)
    assert np.unravel_index(img.argmax(), img.shape) == (cam.centre, cam.centre)
    assert img[cam.centre, cam.centre] == pytest.approx(1.0, rel=1e-9)  # peak units
    # the first minimum of the azimuthal profile is the Airy dark ring at 1.22 λ/D
    r, c = cam.contrast_curve(bin_width=1 / sampling)
    first_min = r[np.flatnonzero((c[0, 1:-1] < c[0, :-2]) & (c[0, 1:-1] < c[0, 2:]))[0] + 1]
    assert abs(first_min - 1.22) <= 1 / sampling
    # and so does a cut along x, on pixel centres
    cut = img[cam.centre, cam.centre :]
    i = np.flatnonzero((cut[1:-1] < cut[:-2]) & (cut[1:-1] < cut[2:]))[0] + 1
    assert abs(i / cam.sampling - 1.22) <= 1 / sampling
    assert cut[i] < 0.02  # dark


@pytest.mark.parametrize("rms_rad", [0.1, 0.2, 0.3, 0.5])
def test_strehl_from_peak_ratio_follows_marechal(rms_rad):
    pupil = disc_pupil()
    cam = ScienceCamera(pupil, LAM)
    opd = smooth_phase_opd(64, rms_rad, seed=int(rms_rad * 10), pupil=pupil)
    cam.add(opd)
    marechal = math.exp(-(rms_rad**2))
    peak_ratio = cam.psf().max() / 1.0  # the reference peak is 1 in "peak" units
    assert peak_ratio == pytest.approx(marechal, rel=0.03)
    assert cam.strehl()[0] == pytest.approx(marechal, rel=0.03)  # on-axis value


def test_flux_is_conserved_parseval():
    pupil = disc_pupil()
    for coronagraph in ("none", "lyot", "perfect"):
        cam = ScienceCamera(pupil, LAM, coronagraph=coronagraph)
        opd = smooth_phase_opd(64, 1.0, seed=3, pupil=pupil)
        cam.add(opd)
        # each image holds the energy of the field in the last pupil plane
        cor, unmasked = cam.fields(opd)
        e_cor = float(cor.abs().square().sum()) / pupil.sum()
        e_un = float(unmasked.abs().square().sum()) / pupil.sum()
        assert cam.psf("flux").sum() == pytest.approx(e_cor, rel=1e-9)
        assert cam.unmasked_psf("flux").sum() == pytest.approx(e_un, rel=1e-9)
    # without a coronagraph all the light entering the pupil reaches the camera
    cam = ScienceCamera(pupil, LAM)
    cam.add(smooth_phase_opd(64, 2.0, seed=4, pupil=pupil))
    assert cam.psf("flux").sum() == pytest.approx(1.0, rel=1e-9)
    # the Lyot stop passes its area (0.85² of the pupil) of a flat wavefront
    cam = ScienceCamera(pupil, LAM, coronagraph="lyot")
    cam.add(flat())
    assert cam.unmasked_psf("flux").sum() == pytest.approx(0.85**2, rel=0.03)


def test_float32_input_gives_the_same_image():
    pupil = disc_pupil()
    opd = smooth_phase_opd(64, 0.5, seed=5, pupil=pupil)
    a, b = ScienceCamera(pupil, LAM, coronagraph="lyot"), ScienceCamera(pupil, LAM, coronagraph="lyot")
    a.add(opd)
    b.add(opd.float())
    np.testing.assert_allclose(b.psf(), a.psf(), atol=1e-6 * a.unmasked_psf().max())


# ----------------------------------------------------------------------- coronagraphs
def test_perfect_coronagraph_removes_a_flat_wavefront_and_keeps_the_incoherent_light():
    pupil = disc_pupil()
    cam = ScienceCamera(pupil, LAM, coronagraph="perfect")
    cam.add(flat())
    assert cam.psf().max() < 1e-20
    assert cam.unmasked_psf().max() == pytest.approx(1.0)
    # an aberrated wavefront keeps 1 - |<E>|² ≈ 1 - S of the flux
    opd = smooth_phase_opd(64, 0.3, seed=1, pupil=pupil)
    cam = ScienceCamera(pupil, LAM, coronagraph="perfect")
    cam.add(opd)
    s = cam.strehl()[0]
    assert cam.psf("flux").sum() == pytest.approx(1 - s, rel=1e-6)
    assert cam.psf()[0, cam.centre, cam.centre] < 1e-20  # nothing coherent left on axis


@pytest.mark.parametrize("mask_radius", [2.0, 4.0])
def test_lyot_coronagraph_rejects_the_on_axis_psf(mask_radius):
    cam = ScienceCamera(disc_pupil(), LAM, coronagraph="lyot", mask_radius_lambda_over_d=mask_radius)
    cam.add(flat())
    rejection = cam.unmasked_psf().max() / cam.psf().max()
    assert rejection > 300  # measured 1.1e3 (2 λ/D) and 2.1e3 (4 λ/D) on this 64 px pupil
    assert cam.unmasked_psf().max() == pytest.approx(1.0)  # the reference: same stop, no mask
    r, c = cam.contrast_curve()
    c = c[0]

    def band(lo, hi):
        return c[(r >= lo) & (r < hi)].mean()

    # outside the mask the azimuthal average falls with separation, octave by octave
    edge = mask_radius + 1.5
    bands = [band(edge, 2 * edge), band(2 * edge, 4 * edge), band(4 * edge, 30)]
    assert bands[0] > bands[1] > bands[2], bands
    # and stays below the non-coronagraphic profile
    ref = ScienceCamera(disc_pupil(), LAM)
    ref.add(flat())
    r0, c0 = ref.contrast_curve()
    out = r >= edge
    assert np.all(c[out] < c0[0][out])


def test_contrast_normalisation_conventions():
    pupil = disc_pupil()
    opd = smooth_phase_opd(64, 0.6, seed=2, pupil=pupil)
    cam = ScienceCamera(pupil, LAM)
    cam.add(opd)
    r, c = cam.contrast_curve()
    assert r[0] == 0 and c[0, 0] == pytest.approx(1.0, rel=0.05)  # own peak: ~1 at the centre
    r, cd = cam.contrast_curve(normalization="diffraction")
    np.testing.assert_allclose(cd / c, cam.psf().max())  # exposure peak / reference peak = S
    with pytest.raises(ValueError, match="normalization"):
        cam.contrast_curve(normalization="sky")


# ------------------------------------------------------------------ accumulation API
def test_every_and_batch():
    pupil = disc_pupil(32)
    cam = ScienceCamera(pupil, LAM, every=3)
    opd = torch.cat([flat(32), smooth_phase_opd(32, 1.0, 1, pupil)])  # two systems
    for _ in range(10):
        cam.add(opd)
    assert (cam.frames, cam.sampled) == (10, 4)  # frames 0, 3, 6, 9
    img = cam.psf()
    assert img.shape == (2, cam.N, cam.N)
    assert img[0].max() == pytest.approx(1.0) and img[1].max() < 0.6
    with pytest.raises(ValueError, match="batch changed"):
        cam.add(flat(32, batch=3))
    cam.clear()
    with pytest.raises(RuntimeError, match="no sampled frame"):
        cam.psf()


def test_field_crop_keeps_the_axis():
    cam = ScienceCamera(disc_pupil(), LAM, field_lambda_over_d=10.0)
    cam.add(flat())
    img = cam.psf()[0]
    assert img.shape == (61, 61) and cam.centre == 30
    assert img[30, 30] == pytest.approx(1.0)
    assert cam.contrast_curve()[0].max() <= 10.0


def test_bad_arguments():
    with pytest.raises(ValueError, match="coronagraph"):
        ScienceCamera(disc_pupil(), coronagraph="vortex")
    with pytest.raises(ValueError, match="Nyquist"):
        ScienceCamera(disc_pupil(), sampling=1.5)
    with pytest.raises(ValueError, match="every"):
        ScienceCamera(disc_pupil(), every=0)
    cam = ScienceCamera(disc_pupil())
    with pytest.raises(ValueError, match="pupil grid"):
        cam.add(flat(32))


# ----------------------------------------------------------------------------- FITS
def test_fits_round_trip(tmp_path):
    pupil = disc_pupil()
    cam = ScienceCamera(pupil, LAM, coronagraph="lyot", every=2, control_radius_lambda_over_d=11.5, frame_rate_hz=350.0)
    for k in range(5):
        cam.add(smooth_phase_opd(64, 0.4, seed=k, pupil=pupil))
    path = tmp_path / "psf.fits"
    cam.save_fits(
        path,
        {"SEED": 7, "scenario_name": "ghost-like", "GAIN": (0.5, "integrator gain")},
        controller="integrator",
        episodes=(20, 39),
    )
    back = read_fits(path)
    h = back["header"]
    assert h["WAVELEN"] == LAM and h["SAMPLING"] == pytest.approx(cam.sampling)
    assert (h["NFRAMES"], h["NSAMPLED"], h["EVERY"]) == (5, 3, 2)
    assert h["CORONAG"] == "lyot" and h["MASKRAD"] == 2.0 and h["LYOTSTOP"] == 0.85
    assert h["CTRLRAD"] == 11.5 and h["EXPTIME"] == pytest.approx(5 / 350)
    assert h["CONTROLR"] == "integrator" and (h["EPIFIRST"], h["EPILAST"]) == (20, 39)
    assert h["SEED"] == 7 and h["scenario_name"] == "ghost-like" and h["GAIN"] == 0.5
    assert h.comments["GAIN"] == "integrator gain"
    np.testing.assert_allclose(back["psf"], cam.psf()[0], rtol=1e-6)
    np.testing.assert_allclose(back["unmasked"], cam.unmasked_psf()[0], rtol=1e-6)
    r, c = cam.contrast_curve()
    np.testing.assert_allclose(back["radius"], r)
    np.testing.assert_allclose(back["contrast"], c)
    with pytest.raises(FileExistsError):
        cam.save_fits(path)
    cam.save_fits(path, overwrite=True)
    assert read_fits(path)["header"]["NSAMPLED"] == 3
    assert [p.name for p in tmp_path.iterdir()] == ["psf.fits"]  # no temporary file left


# ------------------------------------------------------------------ embedded simulator
def test_references_and_closed_loop_exposure_on_the_simulator():
    s = AOSystem(get_scenario("tiny"), batch=1)
    assert control_radius(s) == pytest.approx((s.n_act - 1) / 2)  # Fried geometry: D / (2 pitch)
    bench = bench_limit(s, coronagraph="lyot")
    assert bench.wavelength_nm == s.scenario.science.wavelength_nm == LAM
    assert bench.control_radius == 3.5 and bench.strehl()[0] == pytest.approx(1.0)
    ol = open_loop(s, 40, seed=1, coronagraph="lyot")
    assert ol.frames == 40 and ol.strehl()[0] < 0.3
    # closed loop: the camera's Strehl (PSF peak ratio) equals the mean Maréchal Strehl of the frames
    loop = ControlLoop(s, leak=0.99)
    loop.reset(0)
    loop.run(IntegratorController(0.5), 150)
    cam = ScienceCamera.for_system(s, coronagraph="lyot")
    full = ScienceCamera.for_system(s)
    marechal = []
    hook_lyot, hook_full = cam.frame_hook(s), full.frame_hook(s)

    def hook(t, o):
        hook_lyot(t, o)
        hook_full(t, o)
        marechal.append(float(s.metrics()["strehl"][0]))

    loop.run(IntegratorController(0.5), 200, frame_hook=hook)
    assert cam.frames == full.frames == 200
    assert 0.5 < full.strehl()[0] < 1.0
    assert full.strehl()[0] == pytest.approx(np.mean(marechal), rel=0.02)
    # the undersized Lyot stop sees less aberration than the full pupil: a higher Strehl
    assert full.strehl()[0] < cam.strehl()[0] < 1.0
    # contrast: bench limit < closed loop < open loop inside the control radius
    r, cl = cam.contrast_curve()
    _, b = bench.contrast_curve()
    _, o = ol.contrast_curve()
    inside = (r > 2.5) & (r < 3.5)
    assert np.all(b[0][inside] < cl[0][inside]) and np.all(cl[0][inside] < o[0][inside])
