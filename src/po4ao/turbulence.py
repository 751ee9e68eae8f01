"""Von Kármán turbulence statistics: pure functions of separation / spatial frequency.

Shared ground for the plants (the embedded simulator's phase screens,
:mod:`po4ao.sim.atmosphere`) and the calibration (the KL basis,
:mod:`po4ao.calibration`); it imports nothing from po4ao.  Phases are in rad at
500 nm, the wavelength at which the Fried parameter ``r0`` is given.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.special import gamma, kv

__all__ = ["von_karman_psd", "von_karman_covariance", "von_karman_structure_function"]


def von_karman_psd(f: np.ndarray, r0: float, L0: float) -> np.ndarray:
    """Phase power spectral density (rad² m² at 500 nm) at spatial frequency ``f`` (1/m)."""
    return 0.0229 * r0 ** (-5 / 3) * (f**2 + 1 / L0**2) ** (-11 / 6)


def von_karman_covariance(r: np.ndarray, r0: float, L0: float) -> np.ndarray:
    """Phase covariance (rad² at 500 nm) at separation ``r`` (m).

    Parameters
    ----------
    r : array_like
        Separations (m), any shape.
    r0, L0 : float
        Fried parameter at 500 nm and outer scale (m).

    Returns
    -------
    ndarray
        Covariance, same shape as ``r``, float64; the variance at ``r = 0``.
    """
    r = np.asarray(r, dtype=float)
    c0 = (L0 / r0) ** (5 / 3) * gamma(11 / 6) / (2 ** (5 / 6) * math.pi ** (8 / 3)) * (24 / 5 * gamma(6 / 5)) ** (5 / 6)
    x = 2 * math.pi * np.maximum(r, 1e-12) / L0
    cov = c0 * x ** (5 / 6) * kv(5 / 6, x)
    var = c0 * gamma(5 / 6) * 2 ** (-1 / 6)  # limit of x^{5/6} K_{5/6}(x) at x -> 0
    return np.where(r < 1e-12, var, cov)


def von_karman_structure_function(r: np.ndarray, r0: float, L0: float) -> np.ndarray:
    """Phase structure function D(r) = 2 (C(0) - C(r)) in rad² at 500 nm."""
    return 2 * (von_karman_covariance(0.0, r0, L0) - von_karman_covariance(r, r0, L0))
