"""Per-mode integrator gains optimised on pseudo-open-loop telemetry (Gendron & Léna 1994).

:func:`optimise_modal_gains` replays POL telemetry through one integrator per KL mode and picks
each mode's best gain; :class:`ModalIntegratorController` runs them (the modal-gain integrator
baseline).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import torch

from ..config import ConfigError
from ..geometry import ActuatorGrid
from .linear import modal_basis
from .ridge import as_runs, positive_int

__all__ = ["DEFAULT_MODAL_GAINS", "ModalGains", "optimise_modal_gains", "ModalIntegratorController"]

DEFAULT_MODAL_GAINS = tuple(round(0.05 * i, 2) for i in range(1, 39))
"""Per-mode gain grid of :func:`optimise_modal_gains` (0.05 ... 1.9)."""


@dataclass
class ModalGains:
    """Per-mode integrator gains from :func:`optimise_modal_gains`.

    Attributes
    ----------
    gains : torch.Tensor
        ``(m,)`` the best gain of each mode.
    grid : torch.Tensor
        ``(n_gains,)`` the gains tried.
    residual : torch.Tensor
        ``(n_gains, m)`` mean squared measured residual per mode (nm²) for each gain.
    single_gain : float
        The best gain common to all modes on the same replay (the single-gain integrator).
    fit_s : float
        Wall time.
    """

    gains: torch.Tensor
    grid: torch.Tensor
    residual: torch.Tensor
    single_gain: float
    fit_s: float


def optimise_modal_gains(
    pol, delay: int, leak: float = 0.99, gains=DEFAULT_MODAL_GAINS, settle: int = 200
) -> ModalGains:
    """Optimise one integrator gain per mode on POL telemetry (Gendron & Léna 1994).

    For a linear sensor the modal closed loop is exactly replayable on the POL
    coefficients: with ``y_t = c_t - z_{t-d}`` (the measured modal residual, noise
    included) and ``z_t = l z_{t-1} + g y_t``, every gain of the grid and every mode run side
    by side (a tensor ``(runs, n_gains, m)``).  The gain of each mode minimises its mean
    ``y²`` after ``settle`` frames, i.e. its residual variance plus the (constant) noise:
    the criterion of Gendron & Léna, evaluated in the time domain instead of from PSDs.

    Parameters
    ----------
    pol : torch.Tensor or sequence
        POL runs ``(runs, frames, m)`` or a list of ``(frames, m)`` (truncated to the shortest).
    delay : int
        The plant's total delay ``d``.
    leak : float
        The loop's leak.
    gains : sequence of float
        Gain grid.
    settle : int
        Frames discarded at the start of each replay.
    """
    t0 = time.perf_counter()
    d = positive_int(delay, "delay")
    runs = as_runs(pol)
    t_n = min(r.shape[0] for r in runs)
    if t_n <= settle + 1:
        raise ConfigError(
            "train_frames",
            f"the shortest POL run has {t_n} frames; the gain replay needs more than settle={settle} + 1",
        )
    c = torch.stack([r[:t_n] for r in runs]).float()  # (R, T, m)
    g = torch.tensor([float(x) for x in gains], dtype=torch.float32)
    if g.numel() == 0 or bool((g <= 0).any()):
        raise ConfigError("modal_gains", f"must be a non-empty sequence of gains > 0, got {tuple(gains)}")
    r_n, m = c.shape[0], c.shape[2]
    z = torch.zeros((d, r_n, g.numel(), m))
    acc = torch.zeros((r_n, g.numel(), m), dtype=torch.float64)
    y = torch.zeros((r_n, g.numel(), m))
    gv = g.view(1, -1, 1)
    l = float(leak)
    for t in range(t_n):
        zd = z[t % d]  # z_{t-d}
        torch.sub(c[:, t, None, :], zd, out=y)
        if t >= settle:
            acc += y.double() ** 2
        prev = z[(t - 1) % d]
        torch.addcmul(prev * l, gv, y, out=zd)  # z_t overwrites z_{t-d}'s slot
    res = acc.sum(0) / (r_n * (t_n - settle))  # (n_gains, m)
    res = torch.where(torch.isfinite(res), res, torch.full_like(res, float("inf")))
    best = res.argmin(0)
    single = float(g[int(res.sum(1).argmin())])
    return ModalGains(gains=g[best].clone(), grid=g, residual=res, single_gain=single, fit_s=time.perf_counter() - t0)


class ModalIntegratorController:
    """Leaky integrator with one gain per KL mode: ``a_t = M diag(g) B o_t``.

    Parameters
    ----------
    grid : ActuatorGrid
        The plant's grid.
    gains : torch.Tensor
        ``(m,)`` per-mode gains (:attr:`ModalGains.gains`); ``m`` = the modes controlled.
    batch : int
        Independent systems.

    Notes
    -----
    One ``(n_valid x n_valid)`` matrix-vector product per frame, into reused buffers.
    """

    def __init__(self, grid: ActuatorGrid, gains: torch.Tensor, batch: int = 1, device="cpu", dtype=torch.float32):
        gains = torch.as_tensor(gains, dtype=torch.float64).flatten()
        modes, pinv = modal_basis(grid, int(gains.numel()))
        self.grid = grid
        self.batch = positive_int(batch, "batch")
        self.gains = gains
        dev = torch.device(device)
        self._k_T = ((modes * gains) @ pinv).T.contiguous().to(dev, dtype)  # (M diag(g) B)^T
        self._idx = grid.index.to(dev)
        self._vec = torch.zeros((self.batch, grid.n_valid), device=dev, dtype=dtype)
        self._out = torch.zeros((self.batch, grid.n_valid), device=dev, dtype=dtype)
        self._action = torch.zeros((self.batch, grid.n_act**2), device=dev, dtype=dtype)

    def reset(self) -> None:
        """Stateless (for symmetry with the other controllers)."""

    def act(self, history) -> torch.Tensor:
        torch.index_select(history.latest_obs.reshape(self.batch, -1), 1, self._idx, out=self._vec)
        torch.mm(self._vec, self._k_T, out=self._out)
        self._action.index_copy_(1, self._idx, self._out)
        return self._action.view((self.batch,) + self.grid.shape)
