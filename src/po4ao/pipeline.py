"""The pipeline contract: the one seam between a controller and a plant.

Anything that can be controlled — the embedded simulator, OOPAO, a real RTC over
shared memory — implements:

``grid``
    :class:`~po4ao.geometry.ActuatorGrid`: valid mask (n_act x n_act), vector <-> image
    maps, frame rate, stroke, and (optionally) the KL modes.
``batch``
    Number of independent systems stepped together (1 for real hardware).
``reset(seed) -> o_0``
    Start a run; returns the first observation ``(batch, n_act, n_act)``.
``step(v_t) -> o_{t+1}``
    Apply the full DM command image ``(batch, n_act, n_act)`` and return the next
    observation.

Observations ``o_t`` are the WFS measurement projected to DM space, as an image on
the actuator grid, zero outside the valid mask.  Commands and observations are in
normalised DM units: ±1 is the full actuator stroke.

**Sign convention (the only place it is stated):** ``o_t`` is the DM command change
that would cancel the measured residual, so a positive integrator gain corrects:
``v_t = l v_{t-1} + g o_t``.

Loop delay, noise and misregistration are properties of the plant, unknown to the
controller.  A pipeline may also provide ``metrics() -> dict[str, Tensor(batch,)]``
(e.g. ``residual_rms_nm``, ``strehl``) for the last frame.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import torch

from .geometry import ActuatorGrid

__all__ = ["Pipeline", "PipelineError", "check_pipeline", "check_observation"]


class PipelineError(RuntimeError):
    """A pipeline broke the contract (wrong shape, dtype, NaN, ...)."""


@runtime_checkable
class Pipeline(Protocol):
    """Structural type of every plant; see the module docstring."""

    grid: ActuatorGrid
    batch: int

    def reset(self, seed: int | None = 0) -> torch.Tensor: ...

    def step(self, command: torch.Tensor) -> torch.Tensor: ...


def check_observation(obs, grid: ActuatorGrid, batch: int, what: str = "observation") -> None:
    """Raise :class:`PipelineError` unless ``obs`` is a valid observation for ``grid``.

    Checks: a floating torch tensor of shape ``(batch, n_act, n_act)``, all finite,
    zero outside the valid mask.
    """
    if not isinstance(obs, torch.Tensor):
        raise PipelineError(f"{what} must be a torch.Tensor, got {type(obs).__name__}")
    expected = (batch,) + grid.shape
    if tuple(obs.shape) != expected:
        raise PipelineError(f"{what} has shape {tuple(obs.shape)}, expected {expected} (batch, n_act, n_act)")
    if not obs.dtype.is_floating_point:
        raise PipelineError(f"{what} has dtype {obs.dtype}, expected a floating point dtype (float32)")
    finite = torch.isfinite(obs)
    if not bool(finite.all()):
        n_bad = int((~finite).sum())
        raise PipelineError(f"{what} contains {n_bad} NaN/Inf values")
    outside = obs[..., ~grid.mask.to(obs.device)]
    if outside.numel() and bool((outside != 0).any()):
        n_bad = int((outside != 0).sum())
        raise PipelineError(f"{what} has {n_bad} non-zero values outside the valid actuator mask")


def check_pipeline(p, n_steps: int = 5, seed: int = 123) -> None:
    """Validate any pipeline implementation against the contract.

    Checks the grid, observation shapes/dtypes/masks/finiteness for ``reset`` and
    ``step`` (flat and random commands), and that ``reset(seed)`` is reproducible.

    Raises
    ------
    PipelineError
        With a message saying what is wrong.
    """
    grid = getattr(p, "grid", None)
    if not isinstance(grid, ActuatorGrid):
        raise PipelineError(f"pipeline.grid must be an ActuatorGrid, got {type(grid).__name__}")
    batch = getattr(p, "batch", None)
    if not isinstance(batch, int) or batch < 1:
        raise PipelineError(f"pipeline.batch must be a positive int, got {batch!r}")
    for name in ("reset", "step"):
        if not callable(getattr(p, name, None)):
            raise PipelineError(f"pipeline has no callable {name}()")
    if grid.modes is not None:
        if grid.modes.ndim != 2 or grid.modes.shape[0] != grid.n_valid:
            raise PipelineError(f"grid.modes has shape {tuple(grid.modes.shape)}, expected (n_valid={grid.n_valid}, n_modes)")

    def run(seed_):
        gen = torch.Generator().manual_seed(seed_)
        o = p.reset(seed_)
        check_observation(o, grid, batch, "reset() observation")
        obs = [o.detach().cpu().clone()]
        zero = torch.zeros((batch,) + grid.shape, dtype=o.dtype, device=o.device)
        for i in range(n_steps):
            if i % 2 == 0:
                cmd = zero
            else:
                cmd = 0.01 * torch.randn((batch,) + grid.shape, generator=gen).to(o.device, o.dtype)
                cmd = cmd * grid.mask.to(o.device)
            o = p.step(cmd)
            check_observation(o, grid, batch, f"step() observation {i + 1}")
            obs.append(o.detach().cpu().clone())
        return torch.stack(obs)

    a = run(seed)
    b = run(seed)
    if not torch.equal(a, b):
        diff = float((a - b).abs().max())
        raise PipelineError(f"reset({seed}) is not reproducible: two runs differ by up to {diff:.3g}")
