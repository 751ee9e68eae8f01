"""Calibration of a plant: KL basis, push-pull interaction matrix, modal reconstructor, delay line.

The one place where the calibration physics is written; every plant (the embedded
simulator :class:`po4ao.sim.AOSystem`, the OOPAO backend
:class:`po4ao.backends.oopao.OOPAOPlant`, a plugin backend) calls it with its own
influence functions and its own WFS:

* :func:`kl_modes_von_karman` — Karhunen-Loève modes of the DM under Von Kármán
  turbulence (piston removed), as command vectors.
* :func:`push_pull` — zonal interaction matrix ``D`` from a callable that measures the
  WFS signals of a batch of command vectors (no turbulence, no noise).
* :func:`modal_reconstructor` — ``C_m = (D P_m)^†`` on the first ``control.n_modes`` KL
  modes, through an orthonormal basis: ``C_m = Q (D Q)^†``.
* :class:`DelayLine` — the ring buffer that applies a command ``total_delay`` frames
  after it was sent.

Units: influence functions in nm of OPD per unit normalised command; commands in
normalised DM units (±1 = full stroke); WFS signals in the plant's own units (the
interaction matrix is signals per unit command).

Layering: this module is shared ground.  It imports :mod:`po4ao.geometry`,
:mod:`po4ao.config`, :mod:`po4ao.pipeline` (for the error type) and the pure statistics
of :mod:`po4ao.turbulence`, never a plant, a backend, a controller or the loop.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch

from .config import ConfigError
from .geometry import kl_basis
from .pipeline import PipelineError
from .turbulence import von_karman_covariance

__all__ = [
    "delay_clock",
    "CalibrationError",
    "piston_removed_covariance",
    "kl_modes_von_karman",
    "push_pull",
    "modal_reconstructor",
    "DelayLine",
]


class CalibrationError(ConfigError, PipelineError):
    """A calibration cannot be built from the configuration (e.g. ``control.n_modes`` out of range).

    Both a :class:`~po4ao.config.ConfigError` (``key`` names the field) and a
    :class:`~po4ao.pipeline.PipelineError` (what the plants raised before).
    """


# ---------------------------------------------------------------------------- KL basis
def piston_removed_covariance(pixel_xy_m: np.ndarray, r0_m: float, L0_m: float) -> np.ndarray:
    """Von Kármán phase covariance of sample points with the piston (their mean) removed.

    ``Q C Q`` with ``Q = I - 1/N``, computed as a column-mean then a row-mean subtraction.

    Parameters
    ----------
    pixel_xy_m : ndarray
        ``(n_pts, 2)`` float64 positions ``(x, y)`` (m).
    r0_m, L0_m : float
        Fried parameter at 500 nm and outer scale (m).

    Returns
    -------
    ndarray
        ``(n_pts, n_pts)`` float64 covariance (rad² at 500 nm).
    """
    pts = pixel_xy_m
    dist = np.sqrt(((pts[:, None, :] - pts[None, :, :]) ** 2).sum(-1))
    cov = von_karman_covariance(dist, r0_m, L0_m)
    cov = cov - cov.mean(0, keepdims=True)
    return cov - cov.mean(1, keepdims=True)  # piston removed: Q C Q


def kl_modes_von_karman(
    influence_nm: np.ndarray, pixel_xy_m: np.ndarray, r0_m: float, L0_m: float, n_valid: int | None = None
) -> tuple[torch.Tensor, np.ndarray]:
    """KL modes of the DM under piston-removed Von Kármán turbulence.

    Builds the Von Kármán phase covariance of the sample points with the piston removed
    (:func:`piston_removed_covariance`), solves the KL problem
    with :func:`po4ao.geometry.kl_basis` and keeps ``min(n_modes_found, n_valid - 1)``
    modes (piston is not a turbulent mode the loop controls).

    Parameters
    ----------
    influence_nm : ndarray
        ``(n_pts, n_valid)`` float64 influence functions sampled at the points, OPD (nm)
        per unit normalised command.
    pixel_xy_m : ndarray
        ``(n_pts, 2)`` float64 sample positions ``(x, y)`` in the pupil (m).
    r0_m, L0_m : float
        Fried parameter at 500 nm and outer scale (m).
    n_valid : int, optional
        Valid actuators; default ``influence_nm.shape[1]``.

    Returns
    -------
    modes : torch.Tensor
        ``(n_valid, n_keep)`` float64 command vectors, orthonormal in the phase metric
        ``F^T F / n_pts``, by decreasing variance.
    variances : ndarray
        ``(n_keep,)`` float64 modal variances (rad² at 500 nm, covariance units).
    """
    f = influence_nm
    nv = f.shape[1] if n_valid is None else n_valid
    modes, var = kl_basis(f, piston_removed_covariance(pixel_xy_m, r0_m, L0_m))
    n_keep = min(modes.shape[1], nv - 1)
    return torch.from_numpy(modes[:, :n_keep]).to(torch.float64), var[:n_keep]


# ------------------------------------------------------------------ interaction matrix
def push_pull(
    measure: Callable, n_valid: int, amplitude: float, chunk: int | None = None, dtype=torch.float32, device="cpu"
) -> torch.Tensor:
    """Push-pull zonal interaction matrix ``D = (s(+a e_i) - s(-a e_i)) / 2a``.

    Parameters
    ----------
    measure : callable
        ``measure(commands) -> signals``: ``commands`` is a ``(k, n_valid)`` tensor of
        command vectors (normalised units, ``dtype`` on ``device``), ``signals`` the
        ``(k, n_signals)`` WFS signals they produce without turbulence or noise, as a
        torch tensor or a NumPy array (the difference is taken in that library and
        its dtype).  The callable applies the plant's sign convention (po4ao: the WFS
        sees the residual, i.e. minus the DM).
    n_valid : int
        Valid actuators (columns of ``D``).
    amplitude : float
        Poke amplitude (normalised command units).
    chunk : int, optional
        Pokes measured per call (all ``n_valid`` at once if None).
    dtype, device
        Of the command tensors given to ``measure``.

    Returns
    -------
    torch.Tensor
        ``(n_signals, n_valid)`` float64 on the CPU, signals per unit command.  It is
        the transpose of the ``(n_valid, n_signals)`` one-row-per-poke array (a view:
        call ``.contiguous()`` for a row-major copy).
    """
    n_valid = int(n_valid)
    step = n_valid if chunk is None else int(chunk)
    rows = []
    for i0 in range(0, n_valid, step):
        k = min(n_valid, i0 + step) - i0
        pokes = torch.zeros((k, n_valid), device=device, dtype=dtype)
        pokes[torch.arange(k), torch.arange(i0, i0 + k)] = amplitude
        s_push = measure(pokes)
        s_pull = measure(-pokes)
        rows.append((s_push - s_pull) / (2 * amplitude))  # (k, n_signals)
    if isinstance(rows[0], np.ndarray):
        d = torch.from_numpy(rows[0] if len(rows) == 1 else np.concatenate(rows, axis=0))
    else:
        d = rows[0] if len(rows) == 1 else torch.cat(rows, dim=0)
    return d.T.double().cpu()


# ------------------------------------------------------------------------ reconstructor
def modal_reconstructor(interaction_matrix: torch.Tensor, modes: torch.Tensor, n_modes: int) -> torch.Tensor:
    """Modal reconstructor ``C_m = (D P_m)^† = Q (D Q)^†`` on the first ``n_modes`` modes.

    ``Q`` is the orthonormal basis (QR) of the first ``n_modes`` columns of ``modes``;
    the projection of the slopes on controlled modes only is ``o = -C_m s``.

    Parameters
    ----------
    interaction_matrix : torch.Tensor
        ``(n_signals, n_valid)`` float64, signals per unit command (:func:`push_pull`).
    modes : torch.Tensor
        ``(n_valid, n_available)`` float64 command vectors (:func:`kl_modes_von_karman`).
    n_modes : int
        Controlled modes, ``control.n_modes``; ``1 <= n_modes <= n_available``.

    Returns
    -------
    torch.Tensor
        ``(n_valid, n_signals)`` float64 on the CPU: command per unit signal.

    Raises
    ------
    CalibrationError
        ``n_modes`` out of range (``key == "control.n_modes"``).
    """
    m = n_modes
    n_avail = int(modes.shape[1])
    if m > n_avail:
        raise CalibrationError(
            "control.n_modes",
            f"{m} modes requested, but the DM supports only {n_avail} KL modes (1 <= control.n_modes <= {n_avail})",
        )
    if m < 1:
        raise CalibrationError("control.n_modes", f"{m} modes requested: at least one mode must be controlled")
    q, _ = torch.linalg.qr(modes.to(torch.float64)[:, :m])
    dq = interaction_matrix.to(torch.float64) @ q
    return q @ torch.linalg.pinv(dq)


# --------------------------------------------------------------------------- delay line
class DelayLine:
    """Ring buffer of DM commands: what the command sent at step ``t`` does at ``t + total_delay``.

    Step ``t`` (``t = 0, 1, ...``) writes the command ``v_t`` into slot ``t % d`` and
    advances to ``t + 1``; the measurement at time ``t + 1`` sees slot ``(t + 1) % d``,
    i.e. ``v_{t + 1 - d}``.  The command sent at step ``t`` is therefore first seen by
    the measurement at ``t + d`` (``d = total_delay >= 1``), and exactly one frame
    (before that the flat, zero, DM of the reset).

    Parameters
    ----------
    total_delay : int
        ``d >= 1`` frames between a command and the first measurement that sees it.
    shape : tuple of int
        Shape of one command (e.g. ``(batch, n_act, n_act)`` or ``(n_valid,)``).
    dtype, device
        Storage of the buffer.

    Attributes
    ----------
    buffer : torch.Tensor
        ``(total_delay,) + shape`` stored commands.
    t : int
        Steps since the last :meth:`reset`.
    """

    def __init__(self, total_delay: int, shape, dtype=torch.float32, device="cpu"):
        d = int(total_delay)
        if d < 1:
            raise ValueError(f"total_delay must be >= 1, got {total_delay}")
        self.total_delay = d
        self.shape = tuple(shape)
        self.buffer = torch.zeros((d,) + self.shape, device=device, dtype=dtype)
        self.t = 0

    @property
    def applied(self) -> torch.Tensor:
        """The command on the DM for the measurement at time ``t`` (a view of a slot)."""
        return self.buffer[self.t % self.total_delay]

    def reset(self) -> torch.Tensor:
        """Flat DM, ``t = 0``; returns :attr:`applied` (zeros)."""
        self.t = 0
        self.buffer.zero_()
        return self.buffer[0]

    def push(self, command: torch.Tensor, clip: float | None = 1.0, mask: torch.Tensor | None = None) -> torch.Tensor:
        """Send ``command`` (shape :attr:`shape`); advance one frame; return :attr:`applied`.

        The command is clipped to ``[-clip, clip]`` (unless ``clip`` is None) into its
        slot, then multiplied by ``mask`` (if given).  The returned tensor is a view of a
        slot: read it before the next :meth:`push` (or clone it).
        """
        slot = self.buffer[self.t % self.total_delay]
        command = command.to(slot.device, slot.dtype)
        if clip is None:
            slot.copy_(command)
        else:
            torch.clamp(command, -clip, clip, out=slot)
        if mask is not None:
            slot.mul_(mask)
        self.t += 1
        return self.buffer[self.t % self.total_delay]

    def get_state(self) -> dict:
        """``{"t": int, "ring": CPU copy of the buffer}``."""
        return {"t": self.t, "ring": self.buffer.cpu().clone()}

    def set_state(self, state: dict) -> None:
        """Restore :meth:`get_state` (same delay and shape)."""
        self.t = int(state["t"])
        self.buffer.copy_(state["ring"])


def delay_clock(attr: str = "_delay") -> property:
    """A plant's ``t`` (frames since the last reset) backed by its :class:`DelayLine` ``attr``."""

    def get(self) -> int:
        return getattr(self, attr).t

    def put(self, value: int) -> None:
        getattr(self, attr).t = int(value)

    return property(get, put, doc="Frames since the last reset (the delay line's clock).")
