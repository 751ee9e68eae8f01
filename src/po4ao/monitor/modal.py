"""The monitor's modal maths: a KL-like basis, tip/tilt ramps, per-mode variance and tip/tilt PSDs.

Pure functions of telemetry frames (numpy arrays), so :class:`po4ao.monitor.data.RunData` keeps
only the reading and caching; each is what one panel of the monitor shows.
"""

from __future__ import annotations

import numpy as np

__all__ = ["kl_like_basis", "tiptilt_ramps", "mode_variance", "tiptilt_psd"]


def kl_like_basis(frames: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Eigenvectors of the frames' covariance over the valid actuators, largest variance first.

    Parameters
    ----------
    frames : numpy.ndarray
        ``(T, n, n)`` residual frames (normalised DM units), T >= 2.
    mask : numpy.ndarray
        ``(n, n)`` bool valid actuators.

    Returns
    -------
    numpy.ndarray
        ``(n_valid, n_valid)`` orthonormal columns: a KL basis of the residual as seen by the loop.
    """
    v = frames[:, mask].astype(np.float64)
    v = v - v.mean(axis=0)
    _, vec = np.linalg.eigh(v.T @ v / len(v))
    return vec[:, ::-1]


def tiptilt_ramps(mask: np.ndarray) -> np.ndarray:
    """``(n_valid, 2)`` zero-mean, unit-RMS x and y ramps over the valid actuators (tip and tilt)."""
    n = mask.shape[0]
    yy, xx = np.mgrid[0:n, 0:n].astype(float)
    cols = []
    for g in (xx, yy):
        v = g[mask] - g[mask].mean()
        cols.append(v / np.sqrt(np.mean(v**2)))
    return np.stack(cols, 1)


def mode_variance(frames: np.ndarray, mask: np.ndarray, pinv: np.ndarray) -> np.ndarray:
    """Variance over time of each modal coefficient, ``(m,)``, for ``(T, n, n)`` frames.

    ``pinv`` is the ``(m, n_valid)`` pseudo-inverse of the modal basis (coefficients = pinv @ o).
    """
    c = frames[:, mask] @ pinv.T
    return np.var(c, axis=0)


def tiptilt_psd(frames: np.ndarray, mask: np.ndarray, tt: np.ndarray, fs: float) -> tuple[np.ndarray, np.ndarray]:
    """Welch PSD of the tip and tilt coefficients of ``(T, n, n)`` frames, T >= 16.

    Parameters
    ----------
    tt : numpy.ndarray
        ``(n_valid, 2)`` tip and tilt vectors.
    fs : float
        Frame rate (Hz; 1 when unknown, frequencies then in cycles per frame).

    Returns
    -------
    f : numpy.ndarray
        ``(n_f,)`` frequencies.
    p : numpy.ndarray
        ``(n_f, 2)`` one-sided PSD of tip and tilt (units² per unit of ``f``).
    """
    from scipy.signal import welch

    c = frames[:, mask] @ np.linalg.pinv(tt).T
    nper = int(min(256, 2 ** int(np.log2(len(frames)))))
    return welch(c, fs=fs, nperseg=nper, axis=0)
