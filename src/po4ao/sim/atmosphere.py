"""Von Kármán phase screens and multi-layer frozen-flow turbulence.

All phases are optical path differences in nm.  The Fried parameter is given at
500 nm; because OPD is achromatic the screens are valid at every wavelength.  The
Von Kármán PSD, covariance and structure function are defined in
:mod:`po4ao.turbulence` and re-exported here.
"""

from __future__ import annotations

import math

import numpy as np
import torch

# the pure statistics live in po4ao.turbulence (shared with the calibration); re-exported here
from ..turbulence import von_karman_covariance, von_karman_psd, von_karman_structure_function

__all__ = [
    "von_karman_psd",
    "von_karman_structure_function",
    "von_karman_covariance",
    "fft_phase_screens",
    "FrozenFlowAtmosphere",
]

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


class FrozenFlowAtmosphere:
    """Layers of periodic Von Kármán screens translated by the wind (Taylor hypothesis).

    The phase in the pupil at time ``t`` is ``Σ_l screen_l(x - v_l t)``, sampled with
    bilinear interpolation for sub-pixel translations; the screens are periodic so the
    flow never runs out (the period is ``screen_size_m``).

    Parameters
    ----------
    batch : int
        Independent systems (each gets its own screens).
    n_px : int
        Pupil-plane grid side (pixels).
    dx : float
        Pixel size (m).
    r0, L0 : float
        Fried parameter at 500 nm and outer scale (m).
    cn2_fractions, wind_speed_mps, wind_dir_deg : sequence of float
        Per-layer turbulence fraction, speed (m/s) and direction (degrees).
    screen_size_m : float
        Side of each periodic screen (m); rounded up to an even pixel count.
    dtype, device
        Storage of the screens.
    identical_batch : bool
        Draw one set of screens and give it to every system of the batch.
    """

    def __init__(self, batch, n_px, dx, r0, L0, cn2_fractions, wind_speed_mps, wind_dir_deg,
                 screen_size_m, dtype=torch.float32, device="cpu", identical_batch=False):
        self.identical_batch = bool(identical_batch)
        self.batch = int(batch)
        self.n_px = int(n_px)
        self.dx = float(dx)
        self.r0 = float(r0)
        self.L0 = float(L0)
        self.fractions = np.asarray(cn2_fractions, dtype=float)
        speeds = np.asarray(wind_speed_mps, dtype=float)
        ang = np.deg2rad(np.asarray(wind_dir_deg, dtype=float))
        self.velocity = np.stack([speeds * np.cos(ang), speeds * np.sin(ang)], axis=1)  # (L, 2) m/s (x, y)
        self.n_layers = len(self.fractions)
        size = max(int(math.ceil(screen_size_m / dx)), self.n_px + 2)
        self.size = size + (size % 2)
        self.dtype = dtype
        self.device = torch.device(device)
        self.pad = self.size + self.n_px + 1
        self.screens = None
        self._np_screens = None

    def reset(self, generator: torch.Generator) -> None:
        """Draw new screens for every system and layer from ``generator``."""
        # identical systems share one set of screens: memory does not grow with the batch
        nb = 1 if self.identical_batch else self.batch
        scr = fft_phase_screens(nb * self.n_layers, self.size, self.dx, self.r0, self.L0, generator)
        scr = scr.view(nb, self.n_layers, self.size, self.size)
        scr = scr * torch.from_numpy(np.sqrt(self.fractions)).view(1, -1, 1, 1)  # r0_l = r0 f_l^{-3/5}
        # pad by wrapping so that any window of n_px+1 pixels starting inside [0, size) is contiguous
        idx = torch.arange(self.pad) % self.size
        scr = scr[:, :, idx][:, :, :, idx]
        self.screens = scr.to(self.dtype).to(self.device).contiguous()  # (B, L, pad, pad)
        if self.device.type == "cpu":
            self._np_screens = self.screens.numpy()
            self._win = torch.empty((nb, self.n_layers, self.n_px + 1, self.n_px + 1), dtype=self.dtype)
            self._np_win = self._win.numpy()

    def phase(self, t: float, wind_scale: float = 1.0) -> torch.Tensor:
        """Pupil-plane OPD (nm) at time ``t`` (s), ``(batch, n_px, n_px)``."""
        if self.screens is None:
            raise RuntimeError("atmosphere.reset(generator) must be called first")
        shift = -self.velocity * (t * wind_scale) / self.dx  # (L, 2) px; content moves along +v
        start = np.mod(shift, self.size)
        i0 = np.minimum(np.floor(start).astype(np.int64), self.size - 1)
        fx, fy = (start - i0).T
        n, n1 = self.n_px, self.n_px + 1
        # One (n+1)^2 window per layer is copied; a single (4, L) @ (L, N) product applies
        # the bilinear weights of the four corners and sums the layers; the corners are
        # then shifted flat slices of its four rows.
        w = np.stack([(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy], axis=0)  # (4, L)
        if self._np_screens is not None:  # CPU: numpy slicing into a preallocated buffer is cheapest
            np.stack([self._np_screens[:, l, y : y + n1, x : x + n1] for l, (x, y) in enumerate(i0)],
                     axis=1, out=self._np_win)
            win = self._win
        else:
            win = torch.stack([self.screens[:, l, y : y + n1, x : x + n1] for l, (x, y) in enumerate(i0)], dim=1)
        nb = win.shape[0]  # 1 when the systems share their screens
        r = torch.matmul(torch.from_numpy(w).to(self.device, self.dtype), win.view(nb, self.n_layers, n1 * n1))
        span = n1 * (n - 1) + n
        out = r[:, 0, :span] + r[:, 1, 1 : 1 + span]
        out += r[:, 2, n1 : n1 + span]
        out += r[:, 3, n1 + 1 : n1 + 1 + span]
        out = torch.as_strided(out, (nb, n, n), (span, n1, 1))
        return out.expand(self.batch, n, n) if nb != self.batch else out
