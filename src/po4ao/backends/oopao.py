"""OOPAO plant: the same :class:`~po4ao.sim.Scenario` simulated with OOPAO.

`OOPAO <https://github.com/cheritier/OOPAO>`_ (``pip install 'po4ao[oopao]'``, module
``OOPAO``) is an independent end-to-end AO simulator: Fourier-optics Shack-Hartmann
(diffractive spots and centre of gravity) or modulated pyramid, infinite frozen-flow
phase screens (Assémat et al. 2006), Gaussian influence functions with its own
misregistration model, and a detector with photon and read-out noise.  This module
wraps it in the pipeline contract (:mod:`po4ao.pipeline`) so that any controller can
be cross-checked against the embedded simulator (``po4ao validate-sim``).

Mapping of the scenario fields
------------------------------
* telescope: ``diameter_m``, ``obstruction``; pupil sampling ``(n_act - 1) *
  wfs.px_per_subap`` pixels (Shack-Hartmann) or ``(n_act - 1) *
  wfs.pyramid_px_per_subap`` (pyramid, 2 by default for speed).
* atmosphere: r0 at 500 nm (OOPAO also defines r0 at 500 nm), L0, Cn² fractions
  (OOPAO ``fractionalR0``), wind speeds x ``wind_scale`` and directions (po4ao: 0° =
  +x, counter-clockwise; OOPAO: ``vX = v sin θ``, ``vY = v cos θ``, so θ_OOPAO = 90° -
  θ), all layers at the ground (altitudes only matter off axis).
* DM: ``n_act`` x ``n_act`` Fried geometry (OOPAO ``nSubap = n_act - 1``), Gaussian
  influence functions with ``coupling``; the valid actuators are po4ao's circular
  mask (OOPAO ``actuator_selection`` radius), so the command images match the
  embedded simulator's.  Misregistration: an OOPAO ``MisRegistration`` (shifts in
  metres = pitch fraction x pitch, rotation in degrees) applied to a second DM after
  calibration (the calibration DM is centred, as on the embedded simulator).
* WFS: ``wfs.kind`` ``"shack-hartmann"`` (diffractive OOPAO Shack-Hartmann, n_act - 1
  lenslets, ``min_illumination`` as light ratio) or ``"pyramid"`` (modulation
  ``wfs.modulation_lambda_over_d`` λ/D, slopes maps); sensing wavelength
  ``wfs.wavelength_nm``; ``photons_per_frame`` photons per frame over the pupil,
  photon noise and ``read_noise_e`` e- per pixel when ``wfs.noise``.
* calibration: :mod:`po4ao.calibration`, as for the embedded simulator — KL basis of
  the DM (:func:`~po4ao.calibration.kl_modes_von_karman` on OOPAO's own influence
  functions), push-pull zonal interaction matrix of amplitude
  ``control.poke_amplitude`` measured with OOPAO's WFS, modal reconstructor
  ``C_m = (D P_m)^†`` with ``control.n_modes`` modes, ``o = -C_m s``.
* loop: ``frame_rate_hz`` (OOPAO ``samplingTime``), ``total_delay`` frames in a
  :class:`~po4ao.calibration.DelayLine` exactly as :class:`po4ao.sim.AOSystem`.

batch is always 1 and the plant runs on the CPU (NumPy); observations are float32
torch tensors on ``device``.
"""

from __future__ import annotations

import contextlib
import io
import math
import os

import numpy as np
import torch

from ..calibration import DelayLine, delay_clock, kl_modes_von_karman, modal_reconstructor, push_pull
from ..geometry import ActuatorGrid, circular_actuator_mask
from ..pipeline import PipelineError

__all__ = ["OOPAOPlant", "import_oopao"]


def import_oopao():
    """Import OOPAO with po4ao's settings (32-bit, NumPy backend), silently.

    Sets ``OOPAO_PRECISION=32`` (unless already set) and ``OOPAO_BACKEND=cpu`` before the
    first import; OOPAO fixes both for the whole process at that point.
    """
    os.environ.setdefault("OOPAO_PRECISION", "32")
    os.environ["OOPAO_BACKEND"] = "cpu"
    with _quiet():
        import OOPAO  # noqa: F401
        from OOPAO.Atmosphere import Atmosphere
        from OOPAO.DeformableMirror import DeformableMirror
        from OOPAO.MisRegistration import MisRegistration
        from OOPAO.Pyramid import Pyramid
        from OOPAO.ShackHartmann import ShackHartmann
        from OOPAO.Source import Source
        from OOPAO.Telescope import Telescope
    return {
        "Atmosphere": Atmosphere,
        "DeformableMirror": DeformableMirror,
        "MisRegistration": MisRegistration,
        "Pyramid": Pyramid,
        "ShackHartmann": ShackHartmann,
        "Source": Source,
        "Telescope": Telescope,
    }


@contextlib.contextmanager
def _quiet():
    """Swallow OOPAO's prints (banner, object tables, progress) on stdout and stderr."""
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf), contextlib.redirect_stderr(buf):
        import warnings

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            yield buf


class OOPAOPlant:
    """Single-system pipeline around an OOPAO simulation of ``scenario``.

    Parameters
    ----------
    scenario : po4ao.sim.Scenario
        Physical parameters; see the module docstring for the mapping.
    device : str or torch.device
        Device of the returned observations (the simulation itself is NumPy on the CPU).
    geometric_sh : bool
        Use OOPAO's geometric Shack-Hartmann instead of the diffractive one.
    disturbance : object, optional
        Replaces the OOPAO atmosphere: ``reset(generator)`` and ``phase(t_s, wind_scale)
        -> (1, n_px, n_px)`` OPD in nm on this plant's pupil grid (``self.n_px``).

    Attributes
    ----------
    grid : ActuatorGrid
        Same geometry as the embedded simulator (valid mask, pitch, rate, stroke, KL modes).
    total_delay : int
        Frames between a command and the first measurement that sees it.
    """

    batch = 1
    disturbance_device = "cpu"
    """Where :func:`po4ao.backends.make_plant` puts a disturbance for this plant (NumPy simulation)."""

    @staticmethod
    def pupil_px(scenario) -> int:
        """Pupil pixels across the phase grid for ``scenario`` (the grid a disturbance must use)."""
        p = scenario.wfs.pyramid_px_per_subap if scenario.wfs.kind == "pyramid" else scenario.wfs.px_per_subap
        return (scenario.dm.n_act - 1) * p

    def __init__(self, scenario, device="cpu", geometric_sh: bool = False, disturbance=None):
        self.scenario = sc = scenario
        self.device = torch.device(device)
        kind = getattr(sc.wfs, "kind", "shack-hartmann")
        if kind not in ("shack-hartmann", "pyramid"):
            raise PipelineError(f"wfs.kind={kind!r}: the OOPAO backend offers 'shack-hartmann' and 'pyramid'")
        self.kind = kind
        self.n_act = sc.dm.n_act
        self.n_sub = self.n_act - 1
        if kind == "pyramid":
            self.p = int(getattr(sc.wfs, "pyramid_px_per_subap", 2))
        else:
            self.p = sc.wfs.px_per_subap
        self.n_px = self.n_sub * self.p
        self.D = sc.telescope.diameter_m
        self.pitch = self.D / self.n_sub
        self.frame_rate = sc.loop.frame_rate_hz
        self.total_delay = sc.loop.total_delay
        self.stroke = sc.dm.stroke_nm
        self.stroke_m = self.stroke * 1e-9
        radius = sc.dm.mask_radius_pitch or (self.n_act / 2 + 0.5)
        self.act_mask = circular_actuator_mask(self.n_act, radius)
        self._act_idx = np.flatnonzero(self.act_mask.ravel())
        self._act_idx_t = torch.from_numpy(self._act_idx)
        self.geometric_sh = geometric_sh
        self.disturbance = disturbance
        self._oo = import_oopao()
        with _quiet():
            self._build(radius)
            self._calibrate()
            self.set_misregistration(sc.dm.shift_x_pitch, sc.dm.shift_y_pitch, sc.dm.rotation_deg)
        self._delay = DelayLine(self.total_delay, (self.grid.n_valid,), dtype=torch.float32, device="cpu")
        self._started = False
        self._last = None

    # ------------------------------------------------------------------ building
    def _build(self, radius_pitch: float) -> None:
        oo, sc = self._oo, self.scenario
        self.tel = oo["Telescope"](
            resolution=self.n_px,
            diameter=self.D,
            samplingTime=1.0 / self.frame_rate,
            centralObstruction=sc.telescope.obstruction,
        )
        self.ngs = oo["Source"](optBand="I", magnitude=0, display_properties=False)
        self.ngs.wavelength = sc.wfs.wavelength_nm * 1e-9
        pupil = np.asarray(self.tel.pupil, dtype=bool)
        self.pupil = pupil
        area = pupil.sum() * self.tel.pixelSize**2
        # photons per m² per s so that photons_per_frame land on the pupil in one frame
        self.ngs.nPhoton = sc.wfs.photons_per_frame / (area * self.tel.samplingTime)
        self.ngs * self.tel

        a = sc.atmosphere
        self.atm = None
        if a.enabled and self.disturbance is None:
            speeds = [float(v) * a.wind_scale for v in a.wind_speed_mps]
            dirs = [90.0 - float(d) for d in a.wind_dir_deg]
            self.atm = oo["Atmosphere"](
                telescope=self.tel,
                r0=a.r0_m,
                L0=a.L0_m,
                windSpeed=speeds,
                fractionalR0=list(a.cn2_fractions),
                windDirection=dirs,
                altitude=[0.0] * len(a.cn2_fractions),
            )
            self.atm.initializeAtmosphere(self.tel)

        # DM: po4ao's circular valid-actuator mask, centred DM for the calibration
        r_out = radius_pitch * self.pitch * (1 + 1e-6)
        self._dm_kwargs = dict(
            telescope=self.tel,
            nSubap=self.n_sub,
            mechCoupling=sc.dm.coupling,
            actuator_selection=[-1.0, r_out],
            print_dm_properties=False,
        )
        self.dm_calib = oo["DeformableMirror"](**self._dm_kwargs)
        if int(self.dm_calib.nValidAct) != int(self.act_mask.sum()):
            raise PipelineError(
                f"OOPAO selected {self.dm_calib.nValidAct} valid actuators, po4ao's mask has "
                f"{int(self.act_mask.sum())} (dm.mask_radius_pitch)"
            )
        self.dm = self.dm_calib

        w = sc.wfs
        if self.kind == "pyramid":
            self.wfs = oo["Pyramid"](
                nSubap=self.n_sub,
                telescope=self.tel,
                modulation=float(getattr(w, "modulation_lambda_over_d", 4.0)),
                lightRatio=0.5,
                n_pix_separation=2,
                psfCentering=False,
                postProcessing="slopesMaps",
            )
            self.wfs.compute_focal_plane = False
        else:
            self.wfs = oo["ShackHartmann"](
                nSubap=self.n_sub, telescope=self.tel, lightRatio=w.min_illumination, is_geometric=self.geometric_sh
            )
        self.wfs.nJobs = 1
        self.n_signals = int(self.wfs.nSignal) if hasattr(self.wfs, "nSignal") else None

    def _measure_signal(self, coefs_m: np.ndarray | None, atm: bool) -> np.ndarray:
        """WFS signal for DM coefficients (m), with or without the atmosphere (no noise control)."""
        if atm and self.atm is not None:
            self.ngs**self.atm * self.tel
        else:
            self.ngs**self.tel
        if coefs_m is not None:
            self.dm.coefs = coefs_m
            self.ngs * self.dm
        self.ngs * self.wfs
        return np.array(self.wfs.signal, dtype=np.float64)

    # --------------------------------------------------------------- calibration
    def _calibrate(self) -> None:
        """KL basis, push-pull interaction matrix and reconstructor (:mod:`po4ao.calibration`)."""
        sc = self.scenario
        modes_if = np.asarray(self.dm_calib.modes, dtype=np.float64)  # (n_px², n_valid), 1 m per unit coef
        nv = modes_if.shape[1]
        # KL modes from the Von Kármán covariance on a ~2 px/subaperture grid
        step = max(1, self.p // 2)
        f2d = modes_if.reshape(self.n_px, self.n_px, nv)[step // 2 :: step, step // 2 :: step]
        nk = f2d.shape[0]
        c = (np.arange(self.n_px) + 0.5) * self.D / self.n_px - self.D / 2
        ck = c[step // 2 :: step]
        yy, xx = np.meshgrid(ck, ck, indexing="ij")
        pk = self.pupil[step // 2 :: step, step // 2 :: step].ravel()
        f = f2d.reshape(nk * nk, nv)[pk] * self.stroke  # nm per unit command
        pts = np.stack([xx.ravel()[pk], yy.ravel()[pk]], 1)
        modes_t, self.kl_variances = kl_modes_von_karman(f, pts, sc.atmosphere.r0_m, sc.atmosphere.L0_m, nv)

        # push-pull zonal interaction matrix, no turbulence, no noise; residual = -DM (po4ao sign)
        self.wfs.cam.photonNoise = False
        self.wfs.cam.readoutNoise = 0
        d = push_pull(self._calibration_signals, nv, sc.control.poke_amplitude, chunk=64, dtype=torch.float64)
        self.dm.coefs = 0
        self.interaction_matrix = d.contiguous()  # (n_signals, n_valid)
        self.n_signals = d.shape[0]
        m = sc.control.n_modes
        self.reconstructor = modal_reconstructor(self.interaction_matrix, modes_t, m)  # (n_valid, n_signals)
        self._rec_neg = (-self.reconstructor).numpy().astype(np.float32)
        self.grid = ActuatorGrid(
            mask=torch.from_numpy(self.act_mask),
            pitch_m=self.pitch,
            frame_rate_hz=self.frame_rate,
            stroke_nm=self.stroke,
            modes=modes_t.to(torch.float32),
        )
        self.n_modes = m

        # noise for the closed loop
        w = sc.wfs
        self.wfs.cam.photonNoise = bool(w.noise)
        self.wfs.cam.readoutNoise = float(w.read_noise_e) if w.noise else 0

    def _calibration_signals(self, commands: torch.Tensor) -> np.ndarray:
        """Noiseless WFS signals ``(k, n_signals)`` of the residual ``-DM(v)``, command vectors ``(k, n_valid)``."""
        k = commands.shape[0]
        coefs = np.ascontiguousarray((-(commands.numpy().T * self.stroke_m)).astype(np.float32))  # m, (n_valid, k)
        return self._measure_signal(coefs, atm=False).reshape(-1, k).T

    def set_misregistration(
        self, shift_x_pitch: float = 0.0, shift_y_pitch: float = 0.0, rotation_deg: float = 0.0
    ) -> None:
        """Move the DM relative to the pupil and WFS (OOPAO ``MisRegistration``); no recalibration."""
        if shift_x_pitch == 0 and shift_y_pitch == 0 and rotation_deg == 0:
            self.dm = self.dm_calib
        else:
            mr = self._oo["MisRegistration"]()
            mr.shiftX = float(shift_x_pitch) * self.pitch
            mr.shiftY = float(shift_y_pitch) * self.pitch
            mr.rotationAngle = float(rotation_deg)
            with _quiet():
                self.dm = self._oo["DeformableMirror"](misReg=mr, **self._dm_kwargs)
        self.misregistration = (float(shift_x_pitch), float(shift_y_pitch), float(rotation_deg))

    t = delay_clock()

    # ------------------------------------------------------------------ pipeline
    def reset(self, seed: int | None = 0) -> torch.Tensor:
        """New turbulence and noise from ``seed``, flat DM, t = 0; returns o_0 ``(1, n_act, n_act)``."""
        seed = 0 if seed is None else int(seed)
        with _quiet():
            if self.atm is not None:
                self.atm.generateNewPhaseScreen(seed)
            if self.disturbance is not None:
                self.disturbance.reset(torch.Generator().manual_seed(seed))
        self.wfs.cam.random_state_photon_noise = np.random.RandomState(seed + 7919)
        self.wfs.cam.random_state_readout_noise = np.random.RandomState(seed + 104729)
        self._started = True
        return self._measure(self._delay.reset().numpy())

    def step(self, command: torch.Tensor) -> torch.Tensor:
        """Send DM command v_t ``(1, n_act, n_act)``; return o_{t+1}. Clipped to ±1, masked."""
        if not self._started:
            raise PipelineError("step() called before reset(seed)")
        c = command.detach()
        if c.shape == (self.n_act, self.n_act):
            c = c.unsqueeze(0)
        if tuple(c.shape) != (1, self.n_act, self.n_act):
            raise PipelineError(f"command has shape {tuple(command.shape)}, expected (1, {self.n_act}, {self.n_act})")
        v = c.to("cpu", torch.float32).reshape(-1)[self._act_idx_t]
        applied = self._delay.push(v, clip=1.0)
        with _quiet():
            if self.atm is not None:
                self.atm.update()
        return self._measure(applied.numpy())

    def _measure(self, applied: np.ndarray) -> torch.Tensor:
        with _quiet():
            if self.disturbance is not None:
                opd = self.disturbance.phase(self.t / self.frame_rate, self.scenario.atmosphere.wind_scale)
                opd = opd.reshape(self.n_px, self.n_px).to("cpu", torch.float32).numpy() * 1e-9
                self.ngs**self.tel
                self.ngs.OPD_no_pupil = self.ngs.OPD_no_pupil + opd  # also sets ngs.OPD (pupil mask)
            elif self.atm is not None:
                self.ngs**self.atm * self.tel
            else:
                self.ngs**self.tel
            atm_opd = np.array(self.ngs.OPD, dtype=np.float64)
            self.dm.coefs = (-self.stroke_m * applied).astype(np.float32)
            self.ngs * self.dm * self.wfs
            res_opd = np.array(self.ngs.OPD, dtype=np.float64)
            s = np.asarray(self.wfs.signal, dtype=np.float32)
        self._last = (res_opd, atm_opd)
        o = np.zeros(self.n_act * self.n_act, dtype=np.float32)
        o[self._act_idx] = self._rec_neg @ s
        return torch.from_numpy(o).view(1, self.n_act, self.n_act).to(self.device)

    def metrics(self) -> dict[str, torch.Tensor]:
        """``residual_rms_nm``, ``open_loop_rms_nm`` (piston-removed pupil RMS) and Maréchal ``strehl``."""
        res, atm = self._last
        out = {}
        for name, x in (("residual_rms_nm", res), ("open_loop_rms_nm", atm)):
            out[name] = torch.tensor([float(np.std(x[self.pupil]) * 1e9)], dtype=torch.float32)
        k = 2 * math.pi / self.scenario.science.wavelength_nm
        out["strehl"] = torch.exp(-((k * out["residual_rms_nm"]) ** 2))
        return out

    def describe(self) -> dict:
        """Physical summary of the system."""
        return {
            "backend": "oopao",
            "wfs": self.kind,
            "n_act": self.n_act,
            "n_valid_act": self.grid.n_valid,
            "n_signals": self.n_signals,
            "n_modes": self.n_modes,
            "pitch_m": self.pitch,
            "pupil_px": self.n_px,
            "frame_rate_hz": self.frame_rate,
            "total_delay_frames": self.total_delay,
            "misregistration": self.misregistration,
        }
