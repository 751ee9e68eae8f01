"""Actuator geometry: the valid-actuator mask, vector <-> image maps and the KL modal basis.

Conventions
-----------
* The DM has ``n_act x n_act`` actuators on a square grid of pitch ``pitch_m`` in a
  Fried geometry with the ``n_act - 1`` subapertures across the pupil: the outermost
  actuators sit on the pupil edge.
* An *image* is a tensor ``(..., n_act, n_act)`` that is zero outside the valid mask;
  a *vector* is ``(..., n_valid)``, the valid actuators in row-major order.
* Commands are in normalised DM units (±1 = full stroke); see :mod:`po4ao.pipeline`.
"""

from __future__ import annotations

import operator
from dataclasses import dataclass, field

import numpy as np
import torch

__all__ = ["ActuatorGrid", "circular_actuator_mask", "modal_projector", "kl_basis"]


def circular_actuator_mask(n_act: int, radius_pitch: float | None = None) -> np.ndarray:
    """Boolean ``(n_act, n_act)`` mask of actuators within ``radius_pitch`` of the centre.

    The default radius, ``n_act / 2 + 0.5`` pitches, keeps the actuators whose
    influence reaches into the pupil: for ``n_act = 24`` it gives 484 valid actuators,
    close to the 492 of the BMC DM-492 used on GHOST.
    """
    if radius_pitch is None:
        radius_pitch = n_act / 2 + 0.5
    c = (n_act - 1) / 2
    y, x = np.mgrid[0:n_act, 0:n_act]
    return (x - c) ** 2 + (y - c) ** 2 <= radius_pitch**2


@dataclass
class ActuatorGrid:
    """Actuator geometry shared by every pipeline.

    Parameters
    ----------
    mask : torch.Tensor
        ``(n_act, n_act)`` bool, True on valid actuators.
    pitch_m : float
        Actuator pitch projected on the pupil (m).
    frame_rate_hz : float
        Loop frame rate (Hz).
    stroke_nm : float
        Optical path difference (nm) produced by a unit normalised command on one
        actuator; used only to convert command units to physical units.
    modes : torch.Tensor or None
        ``(n_valid, n_modes)`` KL modes as command vectors (columns), ordered by
        decreasing turbulence variance; None if the pipeline provides no modal basis
        (then :meth:`projector` falls back to zonal control, the identity on the
        valid actuators).
    """

    mask: torch.Tensor
    pitch_m: float = 1.0
    frame_rate_hz: float = 1000.0
    stroke_nm: float = 1.0
    modes: torch.Tensor | None = None
    _index: torch.Tensor = field(init=False, repr=False)

    def __post_init__(self):
        self.mask = torch.as_tensor(self.mask, dtype=torch.bool)
        if self.mask.ndim != 2 or self.mask.shape[0] != self.mask.shape[1]:
            raise ValueError(f"grid.mask must be a square 2-D boolean array, got shape {tuple(self.mask.shape)}")
        if not self.mask.any():
            raise ValueError("grid.mask has no valid actuator")
        self._index = torch.nonzero(self.mask.flatten(), as_tuple=False).squeeze(1)

    @property
    def n_act(self) -> int:
        """Actuators across the grid."""
        return int(self.mask.shape[0])

    @property
    def shape(self) -> tuple[int, int]:
        """Image shape ``(n_act, n_act)``."""
        return tuple(self.mask.shape)

    @property
    def n_valid(self) -> int:
        """Number of valid actuators."""
        return int(self._index.numel())

    @property
    def index(self) -> torch.Tensor:
        """Flat (row-major) indices of the valid actuators, ``(n_valid,)`` int64."""
        return self._index

    def to_image(self, vec: torch.Tensor) -> torch.Tensor:
        """``(..., n_valid)`` vector -> ``(..., n_act, n_act)`` image, zero outside the mask."""
        if vec.shape[-1] != self.n_valid:
            raise ValueError(f"vector has {vec.shape[-1]} entries, grid has {self.n_valid} valid actuators")
        out = vec.new_zeros(vec.shape[:-1] + (self.n_act * self.n_act,))
        out[..., self._index.to(vec.device)] = vec
        return out.view(vec.shape[:-1] + self.shape)

    def to_vector(self, img: torch.Tensor) -> torch.Tensor:
        """``(..., n_act, n_act)`` image -> ``(..., n_valid)`` vector of valid actuators."""
        if tuple(img.shape[-2:]) != self.shape:
            raise ValueError(f"image has shape {tuple(img.shape[-2:])}, grid is {self.shape}")
        return img.flatten(-2)[..., self._index.to(img.device)]

    @property
    def n_modes_available(self) -> int:
        """Modes a projector can keep: ``modes.shape[1]``, or ``n_valid`` (zonal) when ``modes`` is None."""
        return self.n_valid if self.modes is None else int(self.modes.shape[1])

    def projector(self, n_modes: int | None = None) -> torch.Tensor:
        """Modal projector P_m = B_m^† B_m on command vectors, ``(n_valid, n_valid)``.

        Parameters
        ----------
        n_modes : int, optional
            Number of KL modes kept, ``1 <= n_modes <= n_modes_available``; all if None.

        Returns
        -------
        torch.Tensor
            With KL modes: the projector on the first ``n_modes`` of them (rank
            ``n_modes``).  **Zonal fallback** when ``modes`` is None (a plant that
            provides no modal basis): the identity on the valid actuators, i.e. all
            ``n_valid`` actuators are kept as "modes" whatever ``n_modes`` is (a zonal
            basis has no variance ordering to truncate); ``n_modes`` is still validated
            against ``n_valid``, and must be given explicitly.

        Raises
        ------
        ValueError
            ``n_modes`` is not an int in ``[1, n_modes_available]``, or it is None on a
            grid without modes.
        """
        available = self.n_modes_available
        if n_modes is not None:
            if isinstance(n_modes, bool):
                raise ValueError(f"n_modes must be an int, got {n_modes!r}")
            try:
                n_modes = operator.index(n_modes)
            except TypeError:
                raise ValueError(f"n_modes must be an int, got {n_modes!r}") from None
            if not 1 <= n_modes <= available:
                what = "KL modes" if self.modes is not None else "valid actuators (zonal, grid.modes is None)"
                raise ValueError(f"n_modes must be between 1 and {available} (the {what} of this grid), got {n_modes}")
        if self.modes is None:
            if n_modes is None:
                raise ValueError(
                    "this grid has no modal basis (grid.modes is None): pass n_modes "
                    f"(1..{available}) for the zonal fallback, the identity on the valid actuators"
                )
            return torch.eye(self.n_valid)
        m = self.modes if n_modes is None else self.modes[:, :n_modes]
        return modal_projector(m)


def modal_projector(modes: torch.Tensor) -> torch.Tensor:
    """Orthogonal projector onto the span of ``modes`` in command space.

    With ``B_m = modes^†`` (command -> modal coefficients) this is ``P_m = B_m^† B_m``;
    computed through an orthonormal basis for numerical stability.

    Parameters
    ----------
    modes : torch.Tensor
        ``(n_valid, m)`` command vectors, linearly independent.

    Returns
    -------
    torch.Tensor
        ``(n_valid, n_valid)`` symmetric, idempotent, rank ``m``.
    """
    q, _ = torch.linalg.qr(modes.double())
    return (q @ q.T).to(modes.dtype)


def kl_basis(influence: np.ndarray, covariance: np.ndarray, rel_cutoff: float = 1e-6) -> tuple[np.ndarray, np.ndarray]:
    """Karhunen-Loève modes of the turbulence seen through the DM.

    The KL modes are the DM command patterns whose phases are orthonormal over the
    pupil and statistically uncorrelated under the turbulence covariance.  With
    influence matrix ``F`` (pupil pixels x actuators) and pixel covariance ``C`` of
    the piston-removed phase this solves the generalised eigenproblem
    ``(F^T C F) b = λ (F^T F) b`` by whitening the geometric metric ``G = F^T F / N``.

    Parameters
    ----------
    influence : ndarray
        ``(n_pix, n_act)`` DM influence functions sampled on the pupil pixels.
    covariance : ndarray
        ``(n_pix, n_pix)`` covariance of the piston-removed turbulent phase on the same pixels.
    rel_cutoff : float
        Metric eigenvalues below ``rel_cutoff * max`` are dropped (unseen DM modes).

    Returns
    -------
    modes : ndarray
        ``(n_act, n_modes)`` command vectors, normalised so that
        ``modes.T @ G @ modes = I``, sorted by decreasing variance.
    variances : ndarray
        ``(n_modes,)`` modal variances (units of ``covariance``).
    """
    n_pix = influence.shape[0]
    g = influence.T @ influence / n_pix
    s, u = np.linalg.eigh(g)
    keep = s > rel_cutoff * s.max()
    w = u[:, keep] / np.sqrt(s[keep])
    cf = influence.T @ covariance @ influence / n_pix**2
    ct = w.T @ cf @ w
    lam, v = np.linalg.eigh((ct + ct.T) / 2)
    order = np.argsort(lam)[::-1]
    return w @ v[:, order], lam[order]
