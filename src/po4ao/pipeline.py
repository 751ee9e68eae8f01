"""The pipeline contract: the one seam between a controller and a plant.

Anything that can be controlled — the embedded simulator, OOPAO, a real RTC over
shared memory, a user's own numpy model (``examples/numpy_plant.py``,
``docs/plants.md``) — implements:

``grid``
    :class:`~po4ao.geometry.ActuatorGrid`: valid mask (n_act x n_act), vector <-> image
    maps, frame rate, stroke, and (optionally) the KL modes.  Without modes
    (``grid.modes is None``) the controller falls back to zonal control.
``batch``
    Number of independent systems stepped together (1 for real hardware).
``reset(seed) -> o_0``
    Start a run; returns the first observation ``(batch, n_act, n_act)``.
``step(v_t) -> o_{t+1}``
    Apply the full DM command image ``(batch, n_act, n_act)`` and return the next
    observation.
``metrics() -> dict`` (optional)
    Diagnostics of the frame returned by the last ``step()``; see :data:`METRIC_KEYS`.
``reproducible`` (optional class attribute, default True)
    False for a plant that cannot replay its disturbance (hardware).

Observations ``o_t`` are the WFS measurement projected to DM space, as an image on
the actuator grid, zero outside the valid mask.  Commands and observations are in
normalised DM units: ±1 is the full actuator stroke.

**Sign convention (the only place it is stated):** ``o_t`` is the DM command change
that would cancel the measured residual, so a positive integrator gain corrects:
``v_t = l v_{t-1} + g o_t``.  Equivalently: pushing the DM command by ``+δ·m`` (a
mode ``m``) moves the observation by about ``-δ·m`` once the plant's delay has
passed.  :func:`po4ao.pipeline_check.check_pipeline` measures this with a small push.

**The command passed to step() is the caller's.**  The loop passes a fresh tensor
each frame (a copy of its command integrator), but a plant must not rely on a
reference to it across frames: copy what you keep (a delay ring holding
``command`` or ``command.numpy()`` — a view — is the classic bug), and do not modify
it in place.  :func:`check_pipeline` catches a plant that keeps a reference.

**reset(seed).**  ``reset(seed)`` with an int must be reproducible for a simulator:
same seed, same commands -> bit-identical observations (turbulence and noise).
``reset(None)`` means "no seed requested": the plant picks its own state (fresh
entropy, the live turbulence on hardware that cannot be re-seeded, or a fixed
default).  A plant that cannot replay its disturbance declares
``reproducible = False``; check_pipeline then skips the checks that need replay and
measures the push response against the live disturbance.

Loop delay, noise and misregistration are properties of the plant, unknown to the
controller.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Protocol, runtime_checkable

import torch

from .config import ConfigError, as_int
from .geometry import ActuatorGrid

__all__ = [
    "Pipeline",
    "PipelineError",
    "RegistrationError",
    "METRIC_KEYS",
    "ORIENTATIONS",
    "check_observation",
    "check_metrics",
    "check_n_modes",
    "apply_orientation",
]


METRIC_KEYS: dict[str, str] = {
    "residual_rms_nm": "RMS of the residual wavefront over the pupil (nm), closed loop",
    "open_loop_rms_nm": "RMS of the disturbance alone, without the DM (nm)",
    "strehl": "Strehl ratio at the science wavelength (0..1)",
}
"""Known keys of ``metrics()``, each a float tensor ``(batch,)`` for the last frame.

``metrics()`` is optional and every key is individually optional: a plant returns the
ones it can measure (hardware often has none, or only ``residual_rms_nm`` from a
science camera).  Other keys are allowed and validated the same way.
"""


class PipelineError(RuntimeError):
    """A pipeline broke the contract (wrong shape, dtype, NaN, sign, ...)."""


class RegistrationError(PipelineError):
    """The DM is mis-oriented or shifted, or does not respond (raised by :func:`check_pipeline`).

    Attributes
    ----------
    orientation : str
        What the probe found: one of :data:`ORIENTATIONS` other than ``"ok"``, or
        ``"no response"``.
    report : po4ao.pipeline_check.PipelineReport
        What was measured up to the failure (``report.orientation``,
        ``report.orientation_scores``), for a caller that prints or records it.
    """

    def __init__(self, message: str, orientation: str, report):
        super().__init__(message)
        self.orientation = orientation
        self.report = report


MIN_ORIENTATION_COSINE = 0.3
"""A mis-orientation is reported only when the probe's echo in that orientation has at least this
cosine with the response (the right orientation of a linear plant scores ~0.5 on ``tiny``)."""

ORIENTATIONS: tuple[str, ...] = (
    "ok",
    "transposed",
    "anti_transposed",
    "flip_x",
    "flip_y",
    "rot90",
    "rot180",
    "rot270",
    "shift +1 x",
    "shift -1 x",
    "shift +1 y",
    "shift -1 y",
)
"""What a DM can do to the command image, as named by :func:`check_pipeline` (``report.orientation``).

``x`` is the column index (the last axis of the ``(n_act, n_act)`` image), ``y`` the row
index.  ``flip_x`` reverses the columns, ``flip_y`` the rows; ``rot90`` is
``torch.rot90(v, 1, (-2, -1))`` (``numpy.rot90``: counter-clockwise with row 0 at the
top), ``rot270`` its inverse; ``transposed`` swaps rows and columns, ``anti_transposed``
mirrors about the other diagonal; ``shift +1 x`` moves the command one actuator towards
larger column indices.  :func:`apply_orientation` applies one.
"""

INVERSE_ORIENTATION = {
    "rot90": "rot270",
    "rot270": "rot90",
    "shift +1 x": "shift -1 x",
    "shift -1 x": "shift +1 x",
    "shift +1 y": "shift -1 y",
    "shift -1 y": "shift +1 y",
}  # the others are their own inverse

ORIENTATION_WORDS = {
    "transposed": "transposed (rows and columns swapped)",
    "anti_transposed": "mirrored about the anti-diagonal",
    "flip_x": "flipped along x (columns reversed)",
    "flip_y": "flipped along y (rows reversed)",
    "rot90": "rotated by 90° (torch.rot90(v, 1, (-2, -1)))",
    "rot180": "rotated by 180°",
    "rot270": "rotated by 270° (torch.rot90(v, 3, (-2, -1)))",
    "shift +1 x": "shifted by +1 actuator along x (towards larger column indices)",
    "shift -1 x": "shifted by -1 actuator along x (towards smaller column indices)",
    "shift +1 y": "shifted by +1 actuator along y (towards larger row indices)",
    "shift -1 y": "shifted by -1 actuator along y (towards smaller row indices)",
}


def _shift(img: torch.Tensor, d: int, dim: int) -> torch.Tensor:
    n = img.shape[dim]
    out = torch.zeros_like(img)
    if d > 0:
        out.narrow(dim, d, n - d).copy_(img.narrow(dim, 0, n - d))
    else:
        out.narrow(dim, 0, n + d).copy_(img.narrow(dim, -d, n + d))
    return out


def apply_orientation(img: torch.Tensor, orientation: str) -> torch.Tensor:
    """``img`` ``(..., n_act, n_act)`` as a DM with this orientation error applies it.

    Parameters
    ----------
    img : torch.Tensor
        ``(..., n_act, n_act)`` command image (any units).
    orientation : str
        One of :data:`ORIENTATIONS`.  A shift fills the vacated row or column with zeros
        (the actuators pushed off the grid are lost); mask the result if needed.

    Returns
    -------
    torch.Tensor
        A new tensor of the same shape.  To undo an orientation found by
        :func:`check_pipeline`, apply its inverse (``rot90`` <-> ``rot270``, ``shift +1 x``
        <-> ``shift -1 x``, ...; the others are their own inverse).
    """
    t = {
        "ok": lambda x: x.clone(),
        "transposed": lambda x: x.transpose(-2, -1).clone(),
        "anti_transposed": lambda x: torch.rot90(x, 2, (-2, -1)).transpose(-2, -1).clone(),
        "flip_x": lambda x: x.flip(-1),
        "flip_y": lambda x: x.flip(-2),
        "rot90": lambda x: torch.rot90(x, 1, (-2, -1)),
        "rot180": lambda x: torch.rot90(x, 2, (-2, -1)),
        "rot270": lambda x: torch.rot90(x, 3, (-2, -1)),
        "shift +1 x": lambda x: _shift(x, 1, -1),
        "shift -1 x": lambda x: _shift(x, -1, -1),
        "shift +1 y": lambda x: _shift(x, 1, -2),
        "shift -1 y": lambda x: _shift(x, -1, -2),
    }
    if orientation not in t:
        raise ValueError(f"orientation {orientation!r}: expected one of {', '.join(ORIENTATIONS)}")
    if img.shape[-1] != img.shape[-2]:
        raise ValueError(f"image has shape {tuple(img.shape[-2:])}: expected a square (n_act, n_act) image")
    return t[orientation](img)


@runtime_checkable
class Pipeline(Protocol):
    """Structural type of every plant.

    Attributes
    ----------
    grid : ActuatorGrid
        Actuator geometry; ``grid.modes`` may be None (zonal control).
    batch : int
        Independent systems stepped together (1 for hardware).

    Notes
    -----
    Optional members, not part of the structural check:

    ``metrics() -> dict[str, torch.Tensor]``
        Float ``(batch,)`` tensors for the frame returned by the last ``step()``; any
        subset of :data:`METRIC_KEYS` (plus keys of your own).
    ``reproducible : bool``
        Class attribute, True when absent.  False for hardware that cannot replay
        turbulence: :func:`check_pipeline` skips the replay checks.

    Units and sign: normalised DM units (±1 = full stroke); ``o_t`` is the command
    change that cancels the residual (see the module docstring).
    """

    grid: ActuatorGrid
    batch: int

    def reset(self, seed: int | None = 0) -> torch.Tensor:
        """Start a run and return ``o_0``, ``(batch, n_act, n_act)`` float.

        ``seed`` an int: reproducible (a simulator must give bit-identical runs for
        the same seed and commands).  ``seed`` None: the plant chooses (fresh entropy,
        live turbulence, or a default seed).
        """
        ...

    def step(self, command: torch.Tensor) -> torch.Tensor:
        """Apply ``command`` ``(batch, n_act, n_act)`` and return ``o_{t+1}``.

        ``command`` belongs to the caller: copy what you keep across frames, never
        modify it in place.
        """
        ...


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


def check_metrics(m, batch: int, what: str = "metrics()") -> tuple[str, ...]:
    """Raise :class:`PipelineError` unless ``m`` is a valid ``metrics()`` result.

    Every key present (known or not) must map to a finite floating torch tensor of
    shape ``(batch,)``.  Returns the keys.
    """
    if not isinstance(m, Mapping):
        raise PipelineError(f"{what} must return a dict of (batch,) tensors, got {type(m).__name__}")
    for k, v in m.items():
        if not isinstance(k, str):
            raise PipelineError(f"{what} key {k!r} must be a str (known keys: {', '.join(METRIC_KEYS)})")
        if not isinstance(v, torch.Tensor):
            raise PipelineError(f"{what}[{k!r}] must be a torch.Tensor of shape ({batch},), got {type(v).__name__}")
        if tuple(v.shape) != (batch,):
            raise PipelineError(f"{what}[{k!r}] has shape {tuple(v.shape)}, expected ({batch},) (batch,)")
        if not v.dtype.is_floating_point:
            raise PipelineError(f"{what}[{k!r}] has dtype {v.dtype}, expected a floating point dtype")
        if not bool(torch.isfinite(v).all()):
            raise PipelineError(f"{what}[{k!r}] contains NaN/Inf values")
    return tuple(m.keys())


def check_n_modes(grid: ActuatorGrid, n_modes) -> int:
    """Validate ``control.n_modes`` against ``grid``; return the rank of the projector it gives.

    Parameters
    ----------
    grid : ActuatorGrid
        The plant's grid.
    n_modes : int
        Requested number of KL modes, ``1 <= n_modes <= grid.n_modes_available``.

    Returns
    -------
    int
        ``n_modes`` with KL modes; ``grid.n_valid`` for a grid without modes (the
        zonal fallback of :meth:`ActuatorGrid.projector` keeps every actuator).

    Raises
    ------
    po4ao.config.ConfigError
        (a ValueError) naming ``control.n_modes``.
    """
    available = grid.n_modes_available
    what = "KL modes" if grid.modes is not None else "valid actuators (zonal control: grid.modes is None)"
    n = as_int(n_modes, "control.n_modes", f"must be an int, got {n_modes!r}")
    if not 1 <= n <= available:
        raise ConfigError(
            "control.n_modes", f"must be between 1 and {available} (the {what} of this plant's grid), got {n}"
        )
    return n if grid.modes is not None else grid.n_valid
