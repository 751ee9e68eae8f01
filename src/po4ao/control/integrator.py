"""The baseline: leaky integrator a_t = g o_t and modal exploration noise.

The gain scan that tunes it is an experiment, in :mod:`po4ao.jobs.gain_scan`.
"""

from __future__ import annotations

import torch

from ..geometry import ActuatorGrid
from ..pipeline import check_n_modes
from .history import History

__all__ = ["IntegratorController", "ModalNoise"]


class ModalNoise:
    """Gaussian exploration noise restricted to the controlled KL modes: σ · P_m ξ.

    ``P_m ξ`` is rescaled by ``sqrt(n_valid / m)`` so that ``sigma`` is the RMS per
    actuator in normalised units (1 = full stroke); the paper quotes it in % of the
    maximum stroke.
    """

    def __init__(self, grid: ActuatorGrid, n_modes: int, batch: int, seed: int = 0, device="cpu",
                 dtype=torch.float32):
        self.grid = grid
        self.batch = batch
        rank = check_n_modes(grid, n_modes)  # n_modes, or n_valid for a zonal grid
        p = grid.projector(n_modes).to(device=device, dtype=dtype)
        self._proj_T = (p * (grid.n_valid / rank) ** 0.5).T.contiguous()
        self._gen = torch.Generator(device=device).manual_seed(seed)
        self._xi = torch.zeros((batch, grid.n_valid), device=device, dtype=dtype)
        self.sigma = 0.0

    def get_state(self) -> dict:
        """Generator state and σ (checkpoints)."""
        return {"generator": self._gen.get_state(), "sigma": self.sigma}

    def set_state(self, d: dict) -> None:
        self._gen.set_state(d["generator"])
        self.sigma = float(d["sigma"])

    def sample(self) -> torch.Tensor:
        """One noise image ``(batch, n_act, n_act)`` of RMS ``sigma`` per actuator."""
        self._xi.normal_(generator=self._gen)
        return self.grid.to_image((self._xi @ self._proj_T) * self.sigma)


class IntegratorController:
    """Leaky-integrator action a_t = g o_t (+ optional modal noise).

    Parameters
    ----------
    gain : float or torch.Tensor
        Scalar, or ``(batch,)`` for one gain per system (gain scans).
    noise : ModalNoise, optional
        Exploration noise added to the action (warm-up).
    """

    def __init__(self, gain, noise: ModalNoise | None = None):
        self.gain = gain
        self.noise = noise
        self._g = None

    def act(self, history: History) -> torch.Tensor:
        o = history.latest_obs
        if isinstance(self.gain, torch.Tensor):
            if self._g is None or self._g.device != o.device:
                self._g = self.gain.to(o.device, o.dtype).view(-1, 1, 1)
            a = o * self._g
        else:
            a = o * float(self.gain)
        if self.noise is not None and self.noise.sigma > 0:
            a = a + self.noise.sample()
        return a
