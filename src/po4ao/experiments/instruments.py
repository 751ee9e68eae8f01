"""The instruments of the experiments' cells, and the analysis of what they record.

Instruments act on the plant, never on the loop: :class:`InstrumentedPlant` counts the frames
since ``reset(seed)`` (frame ``f`` is the measurement after the ``f``-th command, so run episode
``j`` (0-based) holds frames ``j T + 1 .. (j + 1) T``), applies scheduled changes before the
frame they belong to, and shows every measured frame to its recorders (:class:`CameraRecorder`:
a science camera; :class:`ModeRecorder`: the tip coefficient for a temporal PSD).  The analysis:
:func:`tip_psd`, :func:`line_attenuation`, :func:`dark_hole_ratio` (contrast gain from two FITS
PSFs) and :func:`episode_series` (per-episode rows of per-frame series).
"""

from __future__ import annotations

import math

import numpy as np
import torch

from .rows import EpisodeRow

__all__ = [
    "InstrumentedPlant",
    "CameraRecorder",
    "ModeRecorder",
    "tip_psd",
    "line_attenuation",
    "dark_hole_ratio",
    "episode_series",
    "read_fits",
    "tip_shape",
]


# ---------------------------------------------------------------------- instruments
class InstrumentedPlant:
    """A plant with a frame counter, a schedule of changes and recorders (everything else is the plant's).

    Parameters
    ----------
    plant : AOSystem
        The embedded simulator (the recorders read its residual OPD).
    schedule : list of (frame, callable)
        ``callable(plant)`` is applied just before measuring frame ``frame`` (1-based, since the
        last ``reset``); frame 0 applies at ``reset``.
    recorders : list
        Objects with ``on_frame(frame, plant)``, called after every measured frame.
    """

    def __init__(self, plant, schedule=(), recorders=()):
        self.plant = plant
        self.schedule = sorted(schedule, key=lambda e: e[0])
        self.recorders = list(recorders)
        self.frame = 0

    def __getattr__(self, name):  # grid, batch, device, metrics, get_state, total_delay, ...
        if name == "plant":
            raise AttributeError(name)
        return getattr(self.plant, name)

    def _apply(self, frame: int) -> None:
        for f, change in self.schedule:
            if f == frame:
                change(self.plant)

    def reset(self, seed=0):
        self.frame = 0
        self._apply(0)
        o = self.plant.reset(seed)
        for r in self.recorders:
            r.on_frame(0, self.plant)
        return o

    def step(self, command):
        self.frame += 1
        self._apply(self.frame)
        o = self.plant.step(command)
        for r in self.recorders:
            r.on_frame(self.frame, self.plant)
        return o


class CameraRecorder:
    """Adds the residual of frames ``first..last`` (1-based, inclusive) to a science camera."""

    def __init__(self, camera, first: int, last: int):
        self.camera, self.first, self.last = camera, int(first), int(last)

    def on_frame(self, frame, plant):
        if self.first <= frame <= self.last:
            from ..sim.camera import residual_opd

            self.camera.add(residual_opd(plant))


class ModeRecorder:
    """The coefficient (nm RMS on the pupil) of one pupil mode in the residual and in the disturbance.

    ``shape`` is unit RMS over the pupil with zero mean (:func:`po4ao.sim.vibration.mode_shape`),
    so ``c = Σ_P opd · shape / Σ_P 1``.  Frames ``first..last`` (1-based, inclusive).
    """

    def __init__(self, system, shape: np.ndarray, first: int, last: int):
        pupil = np.asarray(system.pupil, dtype=bool)
        w = np.where(pupil, shape, 0.0) / pupil.sum()
        self.w = torch.as_tensor(w, dtype=torch.float64)
        self.first, self.last = int(first), int(last)
        self.residual: list[float] = []
        self.disturbance: list[float] = []

    def on_frame(self, frame, plant):
        if self.first <= frame <= self.last:
            res, dist = plant._last  # the residual and the disturbance OPD (nm) of the frame just measured
            self.residual.append(float((res[0].double().cpu() * self.w).sum()))
            self.disturbance.append(float((dist[0].double().cpu() * self.w).sum()))


# ---------------------------------------------------------------------- analysis
def tip_psd(x, frame_rate_hz: float) -> tuple[np.ndarray, np.ndarray]:
    """One-sided temporal PSD (nm²/Hz) of a coefficient series: Welch, Hann window, 50% overlap.

    Segments of up to 1024 frames (the largest power of two <= half the series), so a few
    segments are averaged even for short series.
    """
    from scipy.signal import welch

    x = np.asarray(x, dtype=np.float64)
    if x.size < 16:
        raise ValueError(f"{x.size} frames are too few for a PSD (16 at least)")
    nper = int(min(1024, 2 ** math.floor(math.log2(max(16, x.size // 2)))))
    f, p = welch(x, fs=frame_rate_hz, window="hann", nperseg=nper, noverlap=nper // 2, detrend="constant")
    return f, p


def line_attenuation(f, p_res, p_dist, f0: float) -> dict:
    """Attenuation (dB) of a line at ``f0``: band power of the residual over the disturbance's.

    The band is ``f0 ± max(1 Hz, 2 bins)``; ``spike_db`` is the residual's band level over its
    median level in the neighbouring bands (2 to 6 half-widths away): 0 dB means no spike left.
    """
    f = np.asarray(f)
    df = float(f[1] - f[0])
    hw = max(1.0, 2 * df)
    band = np.abs(f - f0) <= hw
    near = (np.abs(f - f0) >= 2 * hw) & (np.abs(f - f0) <= 6 * hw) & (f > 0)
    pr, pd = float(np.sum(p_res[band])), float(np.sum(p_dist[band]))
    out = {
        "frequency_hz": f0,
        "band_hz": [f0 - hw, f0 + hw],
        "attenuation_db": 10 * math.log10(pr / pd) if pr > 0 and pd > 0 else None,
    }
    if near.any() and pr > 0:
        floor = float(np.median(p_res[near]))
        out["spike_db"] = 10 * math.log10(float(np.mean(p_res[band])) / floor) if floor > 0 else None
    return out


def episode_series(obs_sq: torch.Tensor, T: int, rms=None, strehl=None) -> list[EpisodeRow]:
    """Per-episode rows of per-frame series (shape ``(frames,)``): mean and cumulative ‖o‖², residual
    RMS (nm, the root of the mean square), Strehl (mean); ``episode`` 1-based, ``phase`` empty."""
    n = int(obs_sq.shape[0]) // T
    s = obs_sq[: n * T].double().view(n, T)
    rows = [
        EpisodeRow(episode=j + 1, phase="", mean_obs_sq=float(s[j].mean()), cum_obs_sq=float(s[j].sum()))
        for j in range(n)
    ]
    if rms is not None:
        r = rms[: n * T].double().view(n, T)
        for j in range(n):
            rows[j].residual_rms_nm = float(r[j].pow(2).mean().sqrt())
    if strehl is not None:
        st = strehl[: n * T].double().view(n, T)
        for j in range(n):
            rows[j].strehl = float(st[j].mean())
    return rows


def tip_shape(system):
    """The tip mode along +x, unit RMS over the pupil, zero mean (what the vibration line drives)."""
    from ..sim.scenarios import VibrationConfig
    from ..sim.vibration import mode_shape

    return mode_shape(system, VibrationConfig(mode="tip"))


def read_fits(path) -> dict:
    """A PSF written by :meth:`po4ao.sim.camera.ScienceCamera.save_fits` (``psf``, ``header``, ``radius``, ``contrast``)."""
    from ..sim.camera import read_fits as _read

    return _read(path)


def dark_hole_ratio(int_fits: str, po_fits: str) -> dict | None:
    """Integrator contrast over PO4AO's in the dark hole (mask edge + 1 λ/D .. control radius).

    ``mean``: ratio of the mean contrasts over the region; ``min``/``max``: over its annuli.
    """
    a, b = read_fits(int_fits), read_fits(po_fits)
    h = a["header"]
    r = a["radius"]
    inner = float(h.get("MASKRAD", 0.0)) + 1.0
    outer = float(h.get("CTRLRAD", r.max()))
    sel = (r >= inner) & (r <= outer)
    if not sel.any():
        sel = (r >= float(h.get("MASKRAD", 0.0))) & (r <= outer)
    if not sel.any():
        return None
    ca, cb = a["contrast"][0][sel], b["contrast"][0][sel]
    ratio = ca / np.where(cb > 0, cb, np.nan)
    return {
        "mean": float(ca.mean() / cb.mean()) if cb.mean() > 0 else None,
        "min": float(np.nanmin(ratio)),
        "max": float(np.nanmax(ratio)),
        "region_lambda_over_d": [float(r[sel].min()), float(r[sel].max())],
    }
