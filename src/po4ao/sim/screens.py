"""Von Kármán phase screens: periodic FFT screens and the line-by-line extrusion operator.

The two generators behind the layer screens of :class:`po4ao.sim.atmosphere.FrozenFlowAtmosphere`
(``AtmosphereConfig.screens``): :func:`fft_phase_screens` (``"periodic"``, and the starting
screens of ``"extruded"``) and :class:`ExtrusionOperator` (``"extruded"``: a new line drawn
conditioned on the screen's edge).  Both re-exported by :mod:`po4ao.sim.atmosphere`.  OPD in
nm, the Fried parameter at 500 nm.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from ..turbulence import von_karman_covariance, von_karman_psd

__all__ = ["fft_phase_screens", "ExtrusionOperator"]

_RAD_TO_NM_500 = 500.0 / (2 * math.pi)  # rad of phase at 500 nm -> nm of OPD


def fft_phase_screens(
    n_screens: int, n_px: int, dx: float, r0: float, L0: float, generator: torch.Generator
) -> torch.Tensor:
    """Periodic Von Kármán phase screens by FFT filtering of white noise.

    Parameters
    ----------
    n_screens : int
        Number of independent screens.
    n_px : int
        Screen side (pixels).
    dx : float
        Pixel size (m).
    r0, L0 : float
        Fried parameter at 500 nm and outer scale (m).
    generator : torch.Generator
        Source of randomness (seeded by the caller).

    Returns
    -------
    torch.Tensor
        ``(n_screens, n_px, n_px)`` float64 OPD screens (nm), piston-free, periodic.
    """
    fx = np.fft.fftfreq(n_px, d=dx)
    f2 = fx[None, :] ** 2 + fx[:, None] ** 2
    df = 1.0 / (n_px * dx)
    amp = np.sqrt(von_karman_psd(np.sqrt(f2), r0, L0)) * df
    amp[0, 0] = 0.0  # no piston
    amp_t = torch.from_numpy(amp)
    noise = torch.randn((n_screens, n_px, n_px, 2), generator=generator, dtype=torch.float64)
    c = torch.complex(noise[..., 0], noise[..., 1]) * amp_t
    screens = torch.fft.ifft2(c).real * (n_px * n_px)
    return screens * _RAD_TO_NM_500


class ExtrusionOperator:
    """Conditional-Gaussian extrusion of a Von Kármán screen by one line (after Assémat et al. 2006).

    A new line ``x`` (``n`` points next to the screen's edge) is drawn from its exact
    Von Kármán distribution conditioned on a *stencil* ``z`` of existing points:
    ``x = A z + B w`` with ``A = C_xz C_zz⁻¹``, ``B Bᵀ = C_xx - A C_zx`` and white ``w``.
    The stencil is our choice: the two lines next to the edge in full, and lines at
    distances 4, 8, 16, ... pixels subsampled every ``d/2`` pixels (plus the last point),
    which keeps the low spatial frequencies of the extruded screen within a few per cent
    of Von Kármán (tests/test_atmosphere.py measures it).

    Covariances are isotropic, so one operator serves all four edges (mirror the stencil
    for the opposite edge, transpose it for columns), and it is independent of the
    turbulence strength up to the factor ``sqrt(fraction)`` on ``B``.

    Parameters
    ----------
    n : int
        Line length (screen side, pixels).
    dx : float
        Pixel size (m).
    r0, L0 : float
        Fried parameter at 500 nm and outer scale (m) of the whole atmosphere.

    Attributes
    ----------
    depth : ndarray
        ``(n_z,)`` int distance (lines, ≥ 1) of each stencil point from the new line.
    pos : ndarray
        ``(n_z,)`` int position of each stencil point along the line.
    A : ndarray
        ``(n, n_z)`` float64 conditional-mean operator.
    B : ndarray
        ``(n, n)`` float64 innovation operator, nm of OPD for a layer holding all of the turbulence.
    """

    def __init__(self, n: int, dx: float, r0: float, L0: float):
        self.n = n = int(n)
        depth, pos = [], []
        for d in (1, 2):
            depth += [d] * n
            pos += list(range(n))
        d = 4
        while d <= n:
            xs = sorted(set(range(0, n, max(1, d // 2))) | {n - 1})
            depth += [d] * len(xs)
            pos += xs
            d *= 2
        self.depth = np.asarray(depth, dtype=np.int64)
        self.pos = np.asarray(pos, dtype=np.int64)
        z = np.stack([-self.depth, self.pos], 1).astype(float)
        x = np.stack([np.zeros(n), np.arange(n)], 1)

        def cov(a, b):
            return von_karman_covariance(np.hypot(*(a[:, None] - b[None]).transpose(2, 0, 1)) * dx, r0, L0)

        czz, cxz, cxx = cov(z, z), cov(x, z), cov(x, x)
        # pseudo-inverse by eigen-decomposition: C_zz is close to singular (points 1 px apart)
        lam, v = np.linalg.eigh(czz)
        keep = lam > lam.max() * 1e-13
        self.A = (cxz @ v[:, keep] / lam[keep]) @ v[:, keep].T
        bb = cxx - self.A @ cxz.T
        lb, vb = np.linalg.eigh(0.5 * (bb + bb.T))
        self.B = vb * np.sqrt(np.clip(lb, 0.0, None)) * _RAD_TO_NM_500
