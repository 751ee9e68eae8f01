"""The baseline: leaky integrator a_t = g o_t, optional modal exploration noise, gain scan."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ..geometry import ActuatorGrid
from .history import History

__all__ = ["IntegratorController", "ModalNoise", "GainScanResult", "gain_scan", "DEFAULT_GAINS"]

DEFAULT_GAINS = tuple(round(g, 2) for g in np.arange(0.1, 1.91, 0.1))
"""Coarse grid of the gain scan; refined by ±0.05 around the best value."""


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
        p = grid.projector(n_modes).to(device=device, dtype=dtype)
        self._proj_T = (p * (grid.n_valid / n_modes) ** 0.5).T.contiguous()
        self._gen = torch.Generator(device=device).manual_seed(seed)
        self._xi = torch.zeros((batch, grid.n_valid), device=device, dtype=dtype)
        self.sigma = 0.0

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


@dataclass
class GainScanResult:
    """Outcome of :func:`gain_scan`."""

    best_gain: float
    gains: list[float]
    residual_var: list[float]
    """Mean ‖o‖² per frame after settling, one per gain."""


def gain_scan(make_plant, gains=DEFAULT_GAINS, frames: int = 1000, seed: int = 0, leak: float = 0.99,
              refine: bool = True, progress=None) -> GainScanResult:
    """Find the integrator gain with the lowest mean ‖o‖² for a fixed frame budget and seed.

    Parameters
    ----------
    make_plant : callable
        ``make_plant(batch) -> pipeline``; when the pipeline supports ``batch > 1`` all
        gains of one pass run side by side (same turbulence when the plant shares it
        across the batch, see :class:`po4ao.sim.AOSystem`).  A plant whose ``batch``
        differs from the request is run one gain at a time.
    gains : sequence of float
        Coarse grid.
    frames : int
        Frames per gain (the first 20%, at most 200, are discarded as settling).
    refine : bool
        Also try ±0.05 around the best coarse gain.

    Notes
    -----
    When the plant reports ``metrics()``, a gain whose true residual RMS is not below
    90% of the open-loop RMS is scored ``inf``: a diverged loop saturates the DM, and a
    diffractive sensor (OOPAO's Shack-Hartmann at long delays) then *under*-reports the
    residual, so ‖o‖² alone can pick a diverging gain.
    """
    from ..loop import run_loop, settle_frames

    def score(res):
        v = res.residual_var_per_system()
        if res.residual_rms_nm is not None:
            s0 = settle_frames(res.frames)
            rms = res.residual_rms_nm[s0:].double().pow(2).mean(0).sqrt()
            ol = res.open_loop_rms_nm[s0:].double().pow(2).mean(0).sqrt()
            v = torch.where(rms < 0.9 * ol, v, torch.full_like(v, float("inf")))
        return v.tolist()

    def evaluate(gs):
        gs = [float(g) for g in gs]
        plant = make_plant(len(gs))
        if plant.batch == len(gs):
            ctrl = IntegratorController(torch.tensor(gs))
            return score(run_loop(plant, ctrl, frames, seed=seed, leak=leak, progress=progress))
        return [score(run_loop(plant, IntegratorController(g), frames, seed=seed, leak=leak, progress=progress))[0]
                for g in gs]

    tried = dict(zip([float(g) for g in gains], evaluate(gains)))
    if refine:
        best = min(tried, key=tried.get)
        extra = [g for g in (round(best - 0.05, 3), round(best + 0.05, 3)) if g > 0 and g not in tried]
        if extra:
            tried.update(zip(extra, evaluate(extra)))
    gs = sorted(tried)
    best = min(tried, key=tried.get)
    return GainScanResult(best_gain=best, gains=gs, residual_var=[tried[g] for g in gs])
