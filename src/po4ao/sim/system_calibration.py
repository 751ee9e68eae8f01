"""The calibration of the embedded simulator's :class:`~po4ao.sim.system.AOSystem`.

:class:`SystemCalibration`, a base of :class:`~po4ao.sim.system.AOSystem`, holds what the
simulator calibrates: the KL basis from the Von Kármán covariance on the simulator's own
influence functions, the push-pull interaction matrix measured with its noiseless WFS on the
centred DM, the modal reconstructor; the re-calibration of a misregistered DM; the
calibration as CPU tensors, and applied from them (the cascade's cached first stage).  The
methods themselves are :mod:`po4ao.calibration`'s, shared with every other plant; this module
only supplies the simulator's geometry and WFS to them.
"""

from __future__ import annotations

import numpy as np
import torch

from ..calibration import kl_modes_von_karman, modal_reconstructor, push_pull
from ..geometry import ActuatorGrid

__all__ = ["SystemCalibration"]


class SystemCalibration:
    """The calibration methods of :class:`~po4ao.sim.system.AOSystem` (a mixin; not built on its own).

    They read the system's geometry (``scenario``, ``act_mask``, ``n_act``, ``n_sub``, ``D``,
    ``pitch``, ``n_slopes``, ``device``, ``dtype``, ...) and its DM and WFS
    (:meth:`~po4ao.sim.system.AOSystem.set_misregistration`, ``dm_phase``, ``slopes``,
    ``influence_matrix``), and set ``kl_variances``, ``interaction_matrix``, ``reconstructor``
    and ``grid``.
    """

    def _calibrate(self) -> None:
        """KL basis, push-pull interaction matrix and modal reconstructor (centred DM).

        See :mod:`po4ao.calibration`; this method only supplies the simulator's influence
        functions (KL sampling grid) and its noiseless WFS.
        """
        sc = self.scenario
        saved = self.misregistration
        # KL modes from the Von Kármán covariance on a 2 px/subaperture grid
        f, pts = self.kl_sample_points()
        nv = int(self.act_mask.sum())
        modes_t, self.kl_variances = kl_modes_von_karman(f, pts, sc.atmosphere.r0_m, sc.atmosphere.L0_m, nv)

        # push-pull interaction matrix on the calibration (centred) DM, no turbulence, no noise;
        # the WFS sees the residual, i.e. minus the DM
        self.set_misregistration(0.0, 0.0, 0.0)
        self.interaction_matrix = push_pull(
            self._calibration_slopes, nv, sc.control.poke_amplitude, dtype=self.dtype, device=self.device
        )  # (n_slopes, n_valid)
        self.set_misregistration(*saved)

        m = sc.control.n_modes
        reconstructor = modal_reconstructor(self.interaction_matrix, modes_t, m)
        self._apply_calibration(
            {
                "modes": modes_t,
                "kl_variances": self.kl_variances,
                "interaction_matrix": self.interaction_matrix,
                "reconstructor": reconstructor,
            }
        )

    def recalibrate(self) -> None:
        """Re-measure the interaction matrix and reconstructor with the DM where it is now.

        A misregistration (:meth:`set_misregistration`) leaves the calibration of the centred
        DM in place, as when a real DM drifts; this is the operator's re-calibration: a new
        push-pull interaction matrix (no turbulence, no noise) and modal reconstructor.  The
        KL modes and their number stay those of the centred calibration (the paper keeps the
        number of modes the same), so a policy's modal filter still applies.
        """
        nv = self.grid.n_valid
        d = push_pull(
            self._calibration_slopes, nv, self.scenario.control.poke_amplitude, dtype=self.dtype, device=self.device
        )
        rec = modal_reconstructor(d, self.grid.modes.double(), self.n_modes).to(self.device, self.dtype)
        self.interaction_matrix = d
        self.reconstructor = rec
        self._rec_img[:, self._act_idx] = -rec.T  # in place: the grid and everything holding it stay valid
        if getattr(self, "_np_ops", None) is not None:  # the compiled frame's copy of it is now stale
            self._np_ops["rec_src"] = None

    def calibration_state(self) -> dict:
        """The calibration (KL modes, interaction matrix, reconstructor) as CPU tensors.

        Handing it to a new :class:`AOSystem` of the same scenario as ``calibration=``
        skips the calibration (e.g. the cascade's first stage, cached on disk).
        """
        return {
            "modes": self.grid.modes.cpu(),
            "kl_variances": torch.as_tensor(self.kl_variances).cpu(),
            "interaction_matrix": self.interaction_matrix.cpu(),
            "reconstructor": self.reconstructor.cpu(),
        }

    def _apply_calibration(self, cal: dict) -> None:
        sc = self.scenario
        modes_t = cal["modes"]
        nv = int(self.act_mask.sum())
        if modes_t.shape[0] != nv or tuple(cal["reconstructor"].shape) != (nv, self.n_slopes):
            raise ValueError(
                f"calibration: modes {tuple(modes_t.shape)} / reconstructor "
                f"{tuple(cal['reconstructor'].shape)} do not fit {nv} valid actuators and "
                f"{self.n_slopes} slopes"
            )
        self.kl_variances = cal["kl_variances"]
        self.interaction_matrix = cal["interaction_matrix"].to(self.device)  # kept in its own (float64) precision
        self.reconstructor = cal["reconstructor"].to(self.device, self.dtype)  # C_m (n_valid, n_slopes)
        # o = -C_m Δw (Δw sees atmosphere minus DM); columns scattered onto the full actuator
        # image so that one product gives the observation image, zero outside the mask.
        rec_img = torch.zeros((self.n_slopes, self.n_act * self.n_act), device=self.device, dtype=self.dtype)
        rec_img[:, self._act_idx] = -self.reconstructor.T
        self._rec_img = rec_img
        self.grid = ActuatorGrid(
            mask=torch.from_numpy(self.act_mask),
            pitch_m=self.pitch,
            frame_rate_hz=self.frame_rate,
            stroke_nm=self.stroke,
            modes=modes_t.to(torch.float32),
        )
        self.n_modes = sc.control.n_modes

    def kl_sample_points(self) -> tuple[np.ndarray, np.ndarray]:
        """Where the KL basis is computed: a 2 px/subaperture grid over the (unobstructed) pupil disc.

        Returns
        -------
        influence_nm : ndarray
            ``(n_pts, n_valid)`` float64 influence functions of the centred DM, OPD (nm)
            per unit command, at the sample points.
        pixel_xy_m : ndarray
            ``(n_pts, 2)`` float64 sample positions ``(x, y)`` (m).
        """
        n_kl = self.n_sub * 2
        dxk = self.D / n_kl
        ck = (np.arange(n_kl) + 0.5) * dxk - self.D / 2
        yy, xx = np.meshgrid(ck, ck, indexing="ij")
        pk = (np.hypot(xx, yy) <= self.D / 2).ravel()
        f = self.influence_matrix(ck)[pk]
        pts = np.stack([xx.ravel()[pk], yy.ravel()[pk]], 1)
        return f, pts

    def _calibration_slopes(self, commands: torch.Tensor) -> torch.Tensor:
        """Noiseless slopes ``(k, n_slopes)`` of the residual ``-DM(v)`` for command vectors ``(k, n_valid)``."""
        img = torch.zeros((commands.shape[0], self.n_act * self.n_act), device=self.device, dtype=self.dtype)
        img[:, self._act_idx] = commands
        return self.slopes(-self.dm_phase(img.view(-1, self.n_act, self.n_act)))
