"""The baseline: leaky integrator a_t = g o_t and modal exploration noise.

The gain scan that tunes it is an experiment, in :mod:`po4ao.jobs.gain_scan`.
"""

from __future__ import annotations

import torch

from ..geometry import ActuatorGrid
from ..pipeline import check_n_modes
from .history import History

__all__ = ["IntegratorController", "ModalNoise", "noise_gain"]


class ModalNoise:
    """Gaussian exploration noise restricted to the controlled KL modes: σ · P_m ξ.

    ``P_m ξ`` is rescaled by ``sqrt(n_valid / m)`` so that ``sigma`` is the RMS per
    actuator in normalised units (1 = full stroke); the paper quotes it in % of the
    maximum stroke.
    """

    def __init__(self, grid: ActuatorGrid, n_modes: int, batch: int, seed: int = 0, device="cpu", dtype=torch.float32):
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


def noise_gain(gain: float, leak: float, delay: int, frames: int = 2000) -> float:
    """Σ_t h_t², the power gain from noise added to the integrator's action to the observation.

    The scalar loop ``o_t = w_t - v_{t-d}``, ``v_t = l v_{t-1} + g o_t + n_t`` (sign
    convention of :mod:`po4ao.pipeline`, total delay ``d`` frames): white noise of RMS σ per
    actuator in the sensed modes adds ``σ² n_valid noise_gain`` to the mean ‖o‖² per frame.
    ``inf`` for a gain whose loop is unstable.

    Parameters
    ----------
    gain, leak : float
        The integrator's gain g and leak l.
    delay : int
        Total loop delay d in frames (>= 1).
    frames : int
        Length of the impulse response summed.
    """
    d = max(1, int(delay))
    # v_t = l v_{t-1} - g v_{t-d}: stable when every root of z^d - l z^(d-1) + g lies inside the unit circle
    import numpy as np

    poly = np.zeros(d + 1)
    poly[0], poly[1], poly[d] = 1.0, -leak, poly[d] + gain
    if np.max(np.abs(np.roots(poly))) >= 1.0:
        return float("inf")
    v = [0.0] * (frames + 1)
    total = 0.0
    for t in range(frames + 1):
        o = -v[t - d] if t >= d else 0.0
        total += o * o
        v[t] = (leak * v[t - 1] if t else 0.0) + gain * o + (1.0 if t == 0 else 0.0)
    return total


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
