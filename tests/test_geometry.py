"""Actuator mask, vector <-> image maps, KL basis and modal projector."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg
import torch

from po4ao.calibration import piston_removed_covariance
from po4ao.geometry import ActuatorGrid, circular_actuator_mask, kl_basis, modal_projector
from po4ao.sim import AOSystem, get_scenario


def _count_disc(n_act, radius):
    """Independent count: actuators (i, j) with centre within radius (pitches) of the grid centre."""
    c = (n_act - 1) / 2
    return sum(1 for i in range(n_act) for j in range(n_act) if (i - c) ** 2 + (j - c) ** 2 <= radius**2)


# ---------------------------------------------------------------------------- mask
def test_mask_24_has_484_valid_actuators():
    m = circular_actuator_mask(24)
    assert m.shape == (24, 24) and m.dtype == bool
    assert int(m.sum()) == 484


@pytest.mark.parametrize("n_act", [8, 11, 16, 24])
def test_mask_count_and_symmetry(n_act):
    m = circular_actuator_mask(n_act)
    assert int(m.sum()) == _count_disc(n_act, n_act / 2 + 0.5)
    assert np.array_equal(m, m.T) and np.array_equal(m, m[::-1]) and np.array_equal(m, m[:, ::-1])
    # corners of the square grid are outside the disc, the central row is fully inside
    assert not m[0, 0] and m[n_act // 2].all()


def test_mask_custom_radius():
    assert int(circular_actuator_mask(24, 5.0).sum()) == _count_disc(24, 5.0)
    assert circular_actuator_mask(24, 5.0).sum() < circular_actuator_mask(24).sum()


# ----------------------------------------------------------------------- vector/image
@pytest.fixture
def grid8():
    return ActuatorGrid(mask=torch.from_numpy(circular_actuator_mask(8)), pitch_m=0.25, frame_rate_hz=500.0)


def test_vector_image_round_trip(grid8):
    g = grid8
    assert g.n_act == 8 and g.shape == (8, 8) and g.n_valid == int(circular_actuator_mask(8).sum())
    v = torch.randn(3, 2, g.n_valid)
    img = g.to_image(v)
    assert img.shape == (3, 2, 8, 8)
    assert torch.equal(img[..., ~g.mask], torch.zeros_like(img[..., ~g.mask]))
    assert torch.equal(g.to_vector(img), v)
    # row-major order of the valid actuators
    flat = np.flatnonzero(circular_actuator_mask(8).ravel())
    assert torch.equal(g.index, torch.from_numpy(flat))
    assert torch.equal(img.flatten(-2)[..., flat], v)
    # image -> vector -> image keeps the valid part and zeroes the rest
    full = torch.randn(4, 8, 8)
    back = g.to_image(g.to_vector(full))
    assert torch.equal(back, full * g.mask)


def test_vector_image_shape_errors(grid8):
    with pytest.raises(ValueError, match="valid actuators"):
        grid8.to_image(torch.zeros(grid8.n_valid + 1))
    with pytest.raises(ValueError, match="grid is"):
        grid8.to_vector(torch.zeros(7, 7))


def test_grid_rejects_bad_masks():
    with pytest.raises(ValueError, match="square"):
        ActuatorGrid(mask=torch.ones(4, 5, dtype=torch.bool))
    with pytest.raises(ValueError, match="no valid"):
        ActuatorGrid(mask=torch.zeros(4, 4, dtype=torch.bool))
    with pytest.raises(ValueError, match="no modal basis"):
        ActuatorGrid(mask=torch.ones(4, 4, dtype=torch.bool)).projector()


# -------------------------------------------------------------------------- KL basis
@pytest.fixture(scope="module")
def tiny_system():
    return AOSystem(get_scenario("tiny"))


@pytest.fixture(scope="module")
def kl_grid(tiny_system):
    """Influence functions and piston-removed Von Kármán covariance on the KL grid (po4ao.calibration)."""
    s = tiny_system
    f, pts = s.kl_sample_points()
    a = s.scenario.atmosphere
    return f, piston_removed_covariance(pts, a.r0_m, a.L0_m), pts


def test_kl_modes_orthonormal_in_phase_metric(tiny_system, kl_grid):
    f, _, _ = kl_grid
    modes = tiny_system.grid.modes.double().numpy()
    assert modes.shape == (tiny_system.grid.n_valid, tiny_system.grid.n_valid - 1)
    g = f.T @ f / f.shape[0]
    np.testing.assert_allclose(modes.T @ g @ modes, np.eye(modes.shape[1]), atol=1e-4)


def test_kl_modes_diagonalise_turbulence_covariance(tiny_system, kl_grid):
    """Modal coefficients of the turbulence are uncorrelated, with decreasing variance."""
    f, cov, _ = kl_grid
    modes = tiny_system.grid.modes.double().numpy()
    n = f.shape[0]
    phase_modes = f @ modes  # pupil phase of each KL mode
    cm = phase_modes.T @ cov @ phase_modes / n**2
    var = np.diag(cm)
    off = cm - np.diag(var)
    assert np.abs(off).max() < 1e-3 * var.max()
    np.testing.assert_allclose(var, tiny_system.kl_variances, rtol=1e-3, atol=1e-6 * var.max())
    assert np.all(np.diff(tiny_system.kl_variances) <= 1e-9 * var.max())
    assert tiny_system.kl_variances[-1] > 0


def test_first_kl_modes_are_tip_tilt(tiny_system, kl_grid):
    """The two most energetic turbulent modes are (nearly) the x and y tilts, with equal variance."""
    f, _, pts = kl_grid
    modes = tiny_system.grid.modes.double().numpy()
    var = tiny_system.kl_variances
    assert var[0] == pytest.approx(var[1], rel=1e-3)
    assert var[1] > 3 * var[2]
    tt = f @ modes[:, :2]
    for ramp in (pts[:, 0], pts[:, 1]):
        coef, *_ = np.linalg.lstsq(tt, ramp, rcond=None)
        captured = 1 - np.sum((tt @ coef - ramp) ** 2) / np.sum(ramp**2)
        assert captured > 0.97


def test_kl_basis_solves_generalised_eigenproblem():
    """Independent check with scipy's generalised symmetric eigensolver on a random problem."""
    rng = np.random.default_rng(0)
    f = rng.normal(size=(200, 12))
    a = rng.normal(size=(200, 200))
    cov = a @ a.T / 200
    modes, var = kl_basis(f, cov)
    n = f.shape[0]
    ref = scipy.linalg.eigh(f.T @ cov @ f / n**2, f.T @ f / n, eigvals_only=True)[::-1]
    np.testing.assert_allclose(var, ref, rtol=1e-8)
    np.testing.assert_allclose(modes.T @ (f.T @ f / n) @ modes, np.eye(12), atol=1e-10)


def test_kl_basis_drops_unseen_modes():
    """A DM mode with zero influence on the pupil is not a KL mode."""
    rng = np.random.default_rng(1)
    f = rng.normal(size=(100, 6))
    f[:, 5] = f[:, 0] + f[:, 1]  # rank 5
    modes, var = kl_basis(f, np.eye(100))
    assert modes.shape == (6, 5) and var.shape == (5,)


# ---------------------------------------------------------------------------- projector
@pytest.mark.parametrize("m", [1, 5, 20])
def test_projector_idempotent_symmetric_rank(tiny_system, m):
    grid = tiny_system.grid
    p = grid.projector(m).double()
    assert p.shape == (grid.n_valid, grid.n_valid)
    torch.testing.assert_close(p @ p, p, atol=1e-5, rtol=0)
    torch.testing.assert_close(p, p.T, atol=1e-6, rtol=0)
    assert int(torch.linalg.matrix_rank(p, atol=1e-3)) == m
    assert float(torch.trace(p)) == pytest.approx(m, abs=1e-4)
    # it leaves the first m modes unchanged and removes what is orthogonal to them
    b = grid.modes[:, :m].double()
    torch.testing.assert_close(p @ b, b, atol=1e-4, rtol=1e-4)


def test_modal_projector_on_known_subspace():
    e = torch.zeros(5, 2, dtype=torch.float64)
    e[0, 0] = 3.0
    e[1, 0] = 3.0
    e[2, 1] = -2.0
    p = modal_projector(e)
    expected = torch.zeros(5, 5, dtype=torch.float64)
    expected[:2, :2] = 0.5
    expected[2, 2] = 1.0
    torch.testing.assert_close(p, expected, atol=1e-12, rtol=0)
