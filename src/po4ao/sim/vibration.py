"""Vibration lines: a sinusoidal disturbance of one pupil-plane mode (tip, tilt, a KL mode).

Telescopes and benches vibrate: the paper's history experiment shows a spike at 16 Hz in
the temporal PSD of mode #1 (tip).  :class:`Vibration` adds such lines to the disturbance
OPD of the embedded simulator (:class:`po4ao.sim.AOSystem` adds it to the atmosphere, so
the WFS, the metrics and the science camera all see it).

Model (configured by :class:`po4ao.sim.scenarios.VibrationConfig`)::

    opd_t(x) = c_t · m(x)                       m: the mode, unit RMS over the pupil, piston removed (nm/nm)
    c_t      = Σ_l √2 a_l sin(φ_{l,t})          a_l: RMS amplitude of line l on the pupil (nm)
    φ_{l,t+1} = φ_{l,t} + 2π (f_l + δf_{l,t}) / frame_rate
    δf_{l,t+1} = ρ δf_{l,t} + √(1-ρ²) σ_l ξ_t   ρ = exp(-1 / (frame_rate τ)), σ_l = jitter_hz, ξ ~ N(0, 1)

The frequency jitter is a random walk pulled back to the line frequency with correlation time
``τ = jitter_time_s`` (an Ornstein-Uhlenbeck process, stationary RMS ``jitter_hz``); without
jitter the phase is the closed form ``φ_0 + 2π f t / frame_rate`` (no accumulated rounding).

Randomness: the initial phases (when a line gives none) and the jitter are drawn from the run
seed through their own stream (``numpy.random.SeedSequence([seed, STREAM])``), so the same
seed gives the same vibration whatever the noise and turbulence settings, and a run resumed at
frame t sees the same vibration as an uninterrupted one (the coefficients are a function of
``(seed, t)`` only).
"""

from __future__ import annotations

import math

import numpy as np
import torch

from .scenarios import VibrationConfig

__all__ = ["Vibration", "mode_shape", "STREAM"]

STREAM = 0x56494252
"""Second word of the seed sequence of the vibration stream (independent of noise and turbulence)."""

_CHUNK = 4096
"""Frames of jittered phase generated at a time."""

_BLOCK = 512
"""Frames of coefficients :meth:`Vibration.opd` moves to the device at a time."""


def _unit_rms(shape: np.ndarray, pupil: np.ndarray, what: str) -> np.ndarray:
    """``shape`` with its pupil mean removed and unit RMS over ``pupil``, zero outside."""
    v = shape[pupil]
    v = v - v.mean()
    rms = float(np.sqrt(np.mean(v * v)))
    if not rms > 0:
        raise ValueError(f"vibration mode {what} is flat over the pupil (zero RMS after piston removal)")
    out = np.zeros(shape.shape, dtype=np.float64)
    out[pupil] = v / rms
    return out


def mode_shape(system, config: VibrationConfig) -> np.ndarray:
    """The vibrating mode of ``config`` on ``system``'s phase grid.

    Parameters
    ----------
    system : AOSystem
        Gives the pupil grid (``pupil``, ``_px_coord``) and, for ``mode = "kl"``, the KL modes
        of its actuator grid and its DM (``grid``, ``dm_phase``; the shape of the *centred* DM
        at construction: a vibration does not move with a later misregistration).
    config : VibrationConfig
        ``mode`` ("tip": OPD ∝ x, "tilt": ∝ y, "kl": KL mode ``kl_index``).

    Returns
    -------
    ndarray
        ``(n_px, n_px)`` float64, unit RMS over the pupil, zero mean over it, zero outside.
    """
    pupil = np.asarray(system.pupil, dtype=bool)
    c = np.asarray(system._px_coord, dtype=np.float64)
    yy, xx = np.meshgrid(c, c, indexing="ij")
    if config.mode == "tip":
        return _unit_rms(xx, pupil, "tip")
    if config.mode == "tilt":
        return _unit_rms(yy, pupil, "tilt")
    modes = system.grid.modes
    if config.kl_index >= modes.shape[1]:
        raise ValueError(f"vibration.kl_index={config.kl_index}: the system has {modes.shape[1]} KL modes")
    img = system.grid.to_image(modes[:, config.kl_index].to(system.dtype).to(system.device))
    saved = system.misregistration
    if saved != (0.0, 0.0, 0.0):
        system.set_misregistration(0.0, 0.0, 0.0)
    try:
        opd = system.dm_phase(img.unsqueeze(0))[0].double().cpu().numpy()
    finally:
        if saved != (0.0, 0.0, 0.0):
            system.set_misregistration(*saved)
    return _unit_rms(opd, pupil, f"kl_index={config.kl_index}")


class Vibration:
    """Vibration disturbance of one mode for a batch of systems.

    Parameters
    ----------
    config : VibrationConfig
        The lines and the mode (validated by the scenario).
    shape : array_like
        ``(n_px, n_px)`` mode in OPD per unit coefficient (nm/nm), normally unit RMS over the
        pupil (:func:`mode_shape`); any pupil-plane mode may be given.
    frame_rate_hz : float
        Frame rate of the loop (Hz): frame t is at time ``t / frame_rate_hz``.
    batch : int
        Independent systems; each gets its own random phases and jitter.
    identical_batch : bool
        Give every system of the batch the same vibration (as its turbulence).
    dtype, device
        Of the OPD returned by :meth:`opd`.

    Examples
    --------
    >>> vib = Vibration.from_system(system, scenario.vibration)   # doctest: +SKIP
    >>> c = vib.coefficients(seed=0, t0=0, n=3500)                 # (3500, batch) nm  # doctest: +SKIP
    """

    def __init__(
        self,
        config: VibrationConfig,
        shape,
        frame_rate_hz: float,
        batch: int = 1,
        identical_batch: bool = False,
        dtype=torch.float32,
        device="cpu",
    ):
        if frame_rate_hz <= 0:
            raise ValueError(f"frame_rate_hz must be > 0, got {frame_rate_hz}")
        self.config = config
        self.frame_rate = float(frame_rate_hz)
        self.batch = int(batch)
        self.identical_batch = bool(identical_batch)
        lines = [tuple(float(v) for v in line) for line in config.lines]
        self.freq = np.array([ln[0] for ln in lines], dtype=np.float64)
        self.amp = np.array([ln[1] for ln in lines], dtype=np.float64)
        self.jitter = np.array([ln[2] if len(ln) > 2 else 0.0 for ln in lines], dtype=np.float64)
        self.phase0 = [math.radians(ln[3]) if len(ln) > 3 else None for ln in lines]
        self.n_lines = len(lines)
        self.shape = torch.as_tensor(np.asarray(shape, dtype=np.float64), dtype=dtype, device=device)
        self.rho = math.exp(-1.0 / (self.frame_rate * config.jitter_time_s))
        self._seed = None
        self._phi = None  # initial phases of the run self._seed (lines without jitter)
        self._chunk = None  # (first frame, (K, B) coefficients, state after the chunk)
        self._block = None  # (seed, first frame, (_BLOCK, B) coefficients on the device)

    @classmethod
    def from_system(cls, system, config: VibrationConfig, identical_batch: bool = False) -> Vibration:
        """The vibration of ``config`` on ``system``'s grid, frame rate, batch, dtype and device."""
        return cls(
            config,
            mode_shape(system, config),
            system.frame_rate,
            system.batch,
            identical_batch=identical_batch,
            dtype=system.dtype,
            device=system.device,
        )

    @property
    def rms_nm(self) -> float:
        """Expected RMS (nm) of the mode coefficient: ``sqrt(Σ a_l²)``."""
        return float(np.sqrt(np.sum(self.amp**2)))

    # ------------------------------------------------------------------ coefficients
    def _start(self, seed: int):
        """Initial phases ``(B, L)``, the jitter generator and the initial jitter ``(B, L)``."""
        rng = np.random.default_rng(np.random.SeedSequence([int(seed) & 0xFFFFFFFFFFFFFFFF, STREAM]))
        nb = 1 if self.identical_batch else self.batch
        phi = rng.uniform(0.0, 2 * math.pi, (nb, self.n_lines))  # always drawn: a stable stream
        for i, p in enumerate(self.phase0):
            if p is not None:
                phi[:, i] = p
        df = rng.standard_normal((nb, self.n_lines)) * self.jitter  # stationary start
        return phi, df, rng

    def _next_chunk(self, phi, df, rng):
        """Coefficients of ``_CHUNK`` frames ``(K, nb)`` from the state; returns them and the next state."""
        from scipy.signal import lfilter

        k = _CHUNK
        nb = phi.shape[0]
        dt = 1.0 / self.frame_rate
        xi = rng.standard_normal((k, nb, self.n_lines))
        if np.any(self.jitter > 0):
            # δf_{t+1} = ρ δf_t + √(1-ρ²) σ ξ_t, frames t+1 .. t+k
            s = math.sqrt(1 - self.rho**2) * self.jitter
            nxt, _ = lfilter([1.0], [1.0, -self.rho], xi * s, axis=0, zi=(self.rho * df)[None])
            dfs = np.concatenate([df[None], nxt[:-1]], 0)  # δf at frames t .. t+k-1
            df_next = nxt[-1]
        else:
            dfs = np.zeros_like(xi)
            df_next = df
        inc = 2 * math.pi * (self.freq + dfs) * dt  # phase advance from each frame to the next
        phis = phi[None] + np.concatenate([np.zeros((1, nb, self.n_lines)), np.cumsum(inc[:-1], 0)], 0)
        phi_next = np.mod(phis[-1] + inc[-1], 2 * math.pi)
        coef = (math.sqrt(2) * self.amp * np.sin(phis)).sum(-1)  # (K, nb)
        return coef, (phi_next, df_next, rng)

    def _jittered(self, seed: int, t0: int, n: int) -> np.ndarray:
        """Coefficients ``(n, nb)`` of frames ``t0 .. t0+n-1`` with frequency jitter (sequential state)."""
        if self._seed != seed or self._chunk is None or t0 < self._chunk[0]:
            phi, df, rng = self._start(seed)
            self._seed = seed
            coef, state = self._next_chunk(phi, df, rng)
            self._chunk = (0, coef, state)
        out = []
        t, end = t0, t0 + n
        while t < end:
            first, coef, state = self._chunk
            if t >= first + len(coef):
                coef, state = self._next_chunk(*state)
                self._chunk = (first + len(self._chunk[1]), coef, state)
                continue
            stop = min(end, first + len(coef))
            out.append(coef[t - first : stop - first])
            t = stop
        return np.concatenate(out, 0)

    def coefficients(self, seed: int, t0: int = 0, n: int = 1) -> np.ndarray:
        """Mode coefficients (nm RMS-normalised mode units) of frames ``t0 .. t0+n-1``.

        Parameters
        ----------
        seed : int
            The run seed (:meth:`AOSystem.reset`).
        t0 : int
            First frame (frames since the reset).
        n : int
            Number of frames.

        Returns
        -------
        ndarray
            ``(n, batch)`` float64: the OPD of frame t is ``coef[t - t0, b] * shape``.
        """
        seed = int(seed)
        if self.n_lines == 0:
            return np.zeros((n, self.batch))
        if np.any(self.jitter > 0):
            c = self._jittered(int(seed), int(t0), int(n))
        else:
            if self._seed != seed or self._phi is None:
                self._phi, self._seed, self._chunk = self._start(int(seed))[0], seed, None
            phi = self._phi
            t = np.arange(t0, t0 + n, dtype=np.float64)[:, None, None]
            phase = phi[None] + np.mod(2 * math.pi * self.freq * t / self.frame_rate, 2 * math.pi)
            c = (math.sqrt(2) * self.amp * np.sin(phase)).sum(-1)
        if c.shape[1] != self.batch:
            c = np.repeat(c, self.batch, axis=1)
        return c

    def opd(self, t: int, seed: int) -> torch.Tensor:
        """Vibration OPD (nm) of frame ``t`` of the run seeded ``seed``: ``(batch, n_px, n_px)``.

        The coefficients are computed ``_BLOCK`` frames at a time and kept on the device (one
        transfer per block, not per frame).
        """
        t, seed = int(t), int(seed)
        blk = self._block
        if blk is None or blk[0] != seed or not blk[1] <= t < blk[1] + len(blk[2]):
            c = self.coefficients(seed, t, _BLOCK)
            blk = self._block = (seed, t, torch.as_tensor(c, dtype=self.shape.dtype, device=self.shape.device))
        return blk[2][t - blk[1]][:, None, None] * self.shape
