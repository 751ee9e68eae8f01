"""The embedded AO simulator: atmosphere + DM + Shack-Hartmann + delay + calibration.

:class:`AOSystem` implements the pipeline contract (:mod:`po4ao.pipeline`) for a
batch of independent systems that share one geometry.  Every frame it

1. advances the frozen-flow atmosphere by one frame period,
2. applies the DM command that was sent ``total_delay`` frames earlier,
3. measures the residual OPD with a geometric Shack-Hartmann (mean phase difference
   across each subaperture, photon and read-out noise),
4. projects the slopes to DM space, ``o = -C_m Δw`` with ``C_m = (D P_m)^†``.

The calibration (KL basis, push-pull interaction matrix, modal reconstructor) and the
delay ring are :mod:`po4ao.calibration`'s, shared with every other plant; the simulator's
use of them (its methods ``recalibrate``, ``calibration_state``, ...) is
:class:`po4ao.sim.system_calibration.SystemCalibration`, a base of :class:`AOSystem`.

Units: OPD in nm; slopes are the mean OPD difference across a subaperture (nm);
commands and observations in normalised DM units (±1 = full stroke).
"""

from __future__ import annotations

import math
import warnings

import numpy as np
import torch

from ..calibration import DelayLine, delay_clock
from ..geometry import circular_actuator_mask
from ..pipeline import PipelineError
from .atmosphere import FrozenFlowAtmosphere
from .kernels import load as load_kernels
from .kernels import resolve as resolve_kernel
from .scenarios import Scenario
from .system_calibration import SystemCalibration
from .vibration import Vibration

__all__ = ["AOSystem", "slope_noise_rad"]


def slope_noise_rad(photons: float, read_noise_e: float, n_det_px: int, fwhm_px: float) -> float:
    """RMS noise (rad) of the phase difference across a subaperture, per axis.

    Centroiding noise of a diffraction-limited spot (Rousset 1999): photon noise
    ``π²/(2 N)`` and read-out noise ``(π²/3) (σ_e/N)² (N_s²/N_D)²`` (rad²), with N
    photons per subaperture, N_s² pixels and a spot of N_D pixels FWHM.
    """
    ph = math.pi**2 / (2 * photons)
    ron = (math.pi**2 / 3) * (read_noise_e / photons) ** 2 * (n_det_px**2 / fwhm_px) ** 2
    return math.sqrt(ph + ron)


def _gaussian_if(d: np.ndarray, pitch: float, coupling: float) -> np.ndarray:
    """1-D Gaussian influence profile; equals ``coupling`` at one pitch."""
    return np.exp(math.log(coupling) * (d / pitch) ** 2)


_IF_FLOOR = 1e-12
"""Influence values below this fraction of the peak are set to zero in the per-frame DM operators.

The Gaussian tails fall to float32 subnormals (< 1.2e-38) a few pitches away, and products with
subnormal operands or results take a microcode assist on x86: ~15x slower DM phase for the
ghost-like DM.  A value of 1e-12 of the peak (~4.8 pitches at 30 % coupling) changes the OPD by at
most 1e-12 x the largest command x stroke per actuator, far below float32 rounding (6e-8)."""


def _flush_tails(f: np.ndarray) -> np.ndarray:
    """``f`` with the entries below :data:`_IF_FLOOR` of its largest magnitude set to zero."""
    f = np.array(f, dtype=np.float64)
    f[np.abs(f) < _IF_FLOOR * np.abs(f).max()] = 0.0
    return f


class AOSystem(SystemCalibration):
    """Batched single-conjugate AO loop implementing the pipeline contract.

    Parameters
    ----------
    scenario : Scenario
        Physical parameters (see :mod:`po4ao.sim.scenarios`).
    batch : int
        Number of independent systems simulated together (shared geometry and
        calibration, independent turbulence and noise).
    device : str or torch.device
        Torch device for the per-frame work (``"cpu"``, ``"cuda:0"``, ...).
    dtype : torch.dtype
        Floating point type of the per-frame work.
    identical_batch : bool
        Give every system of the batch the same turbulence (noise stays independent):
        side-by-side comparisons such as gain scans.
    disturbance : object, optional
        Replaces the frozen-flow atmosphere: any object with ``reset(generator)`` and
        ``phase(t_s, wind_scale) -> (batch, n_px, n_px)`` OPD in nm (e.g. replayed
        first-stage residuals of a cascade).
    calibration : dict, optional
        :meth:`calibration_state` of a system of the same scenario: skips the calibration.

    Attributes
    ----------
    grid : ActuatorGrid
        Actuator geometry, frame rate, stroke and KL modes.
    total_delay : int
        Frames between a command and the first measurement that sees it.
    """

    def __init__(
        self,
        scenario: Scenario,
        batch: int = 1,
        device="cpu",
        dtype=torch.float32,
        identical_batch: bool = False,
        disturbance=None,
        calibration: dict | None = None,
        kernel: str = "auto",
    ):
        if batch < 1:
            raise ValueError(f"batch must be >= 1, got {batch}")
        kernel = resolve_kernel(kernel)
        if scenario.wfs.kind != "shack-hartmann":
            raise PipelineError(
                f"wfs.kind={scenario.wfs.kind!r}: the embedded simulator has only a Shack-Hartmann "
                "(use --backend oopao for a pyramid)"
            )
        self.scenario = scenario
        self.batch = int(batch)
        self.device = torch.device(device)
        self.dtype = dtype
        sc = scenario
        self.n_act = sc.dm.n_act
        self.n_sub = self.n_act - 1
        self.p = sc.wfs.px_per_subap
        self.n_px = self.n_sub * self.p
        self.D = sc.telescope.diameter_m
        self.pitch = self.D / self.n_sub
        self.dx = self.D / self.n_px
        self.frame_rate = sc.loop.frame_rate_hz
        self.total_delay = sc.loop.total_delay
        self.stroke = sc.dm.stroke_nm
        radius = sc.dm.mask_radius_pitch or None
        self.act_mask = circular_actuator_mask(self.n_act, radius)

        # pupil on the phase grid
        c = (np.arange(self.n_px) + 0.5) * self.dx - self.D / 2
        self._px_coord = c
        yy, xx = np.meshgrid(c, c, indexing="ij")
        rr = np.hypot(xx, yy)
        pupil = (rr <= self.D / 2) & (rr >= sc.telescope.obstruction * self.D / 2)
        self.pupil = pupil
        self._pupil_w = torch.from_numpy(pupil.ravel() / pupil.sum()).to(self.device, dtype)

        # Shack-Hartmann: valid subapertures and in-pupil pixel pairs
        p, ns = self.p, self.n_sub
        illum = pupil.reshape(ns, p, ns, p).mean(axis=(1, 3))
        self.subap_mask = illum >= sc.wfs.min_illumination
        # The masked mean of in-pupil pixel differences inside a subaperture is a fixed linear
        # form of its pixels: kernel K[axis, i, r, j, c] (telescoped differences), so the
        # slopes are one product and one sum over the subaperture pixels.
        mx = (pupil[:, 1:] & pupil[:, :-1]).astype(float)  # pairs (c, c+1) both in the pupil
        my = (pupil[1:, :] & pupil[:-1, :]).astype(float)
        mx = np.concatenate([mx, np.zeros((self.n_px, 1))], 1).reshape(ns, p, ns, p)
        my = np.concatenate([my, np.zeros((1, self.n_px))], 0).reshape(ns, p, ns, p)
        mx[..., -1] = 0.0  # pairs crossing into the next subaperture
        my[:, -1] = 0.0
        cx = mx.sum(axis=(1, 3))
        cy = my.sum(axis=(1, 3))
        kx = np.zeros_like(mx)
        kx[..., 1:] += mx[..., :-1]
        kx[..., :-1] -= mx[..., :-1]
        ky = np.zeros_like(my)
        ky[:, 1:] += my[:, :-1]
        ky[:, :-1] -= my[:, :-1]
        # mean pixel difference x p = OPD difference across the subaperture width
        kx *= (p / np.maximum(cx, 1))[:, None, :, None]
        ky *= (p / np.maximum(cy, 1))[:, None, :, None]
        sub_idx = np.flatnonzero(self.subap_mask.ravel())
        self._slope_kernel = torch.from_numpy(np.stack([kx, ky])).to(self.device, dtype)  # (2, ns, p, ns, p)
        self._slope_idx = torch.from_numpy(np.concatenate([sub_idx, sub_idx + ns * ns])).to(self.device)
        self.n_subaps = len(sub_idx)
        self.n_slopes = 2 * self.n_subaps
        # The same linear form as one sparse (n_slopes, pixels) matrix (16 pixels per slope at
        # most): one product per frame, for images of rows of n_px (``_slope_op``) and, inside
        # a frame, of rows padded to n_px + 1 (``_slope_op_pad``, see _measure).
        k = np.stack([kx, ky])
        ax, i, r, j, c = np.nonzero(k)
        row_of = np.full(2 * ns * ns, -1)
        row_of[np.concatenate([sub_idx, sub_idx + ns * ns])] = np.arange(self.n_slopes)
        rows = row_of[(ax * ns + i) * ns + j]
        keep = rows >= 0
        rows, vals, y, x = rows[keep], k[ax, i, r, j, c][keep], (i * p + r)[keep], (j * p + c)[keep]
        self._slope_op = self._sparse_rows(rows, y * self.n_px + x, vals, self.n_px * self.n_px)
        self._slope_op_pad = self._sparse_rows(rows, y * (self.n_px + 1) + x, vals, self.n_px * (self.n_px + 1))
        w_pad = np.zeros((self.n_px, self.n_px + 1))
        w_pad[:, : self.n_px] = pupil / pupil.sum()
        self._pupil_w_pad = torch.from_numpy(w_pad.ravel()).to(self.device, dtype)

        # noise (nm OPD difference per axis)
        w = sc.wfs
        self.photons_per_subap = w.photons_per_frame / self.n_subaps
        n_pix = w.detector_px_per_subap**2
        self.snr = self.photons_per_subap / math.sqrt(self.photons_per_subap + n_pix * w.read_noise_e**2)
        sig_rad = slope_noise_rad(self.photons_per_subap, w.read_noise_e, w.detector_px_per_subap, w.spot_fwhm_px)
        self.noise_nm = sig_rad * w.wavelength_nm / (2 * math.pi) if w.noise else 0.0

        # DM operator (built for the current misregistration)
        self._act_idx = torch.from_numpy(np.flatnonzero(self.act_mask.ravel())).to(self.device)
        self._mask_t = torch.from_numpy(self.act_mask).to(self.device, dtype)
        self.misregistration = (0.0, 0.0, 0.0)
        self.set_misregistration(sc.dm.shift_x_pitch, sc.dm.shift_y_pitch, sc.dm.rotation_deg)

        a = sc.atmosphere
        self.wind_scale = a.wind_scale
        self.atmosphere = (
            (
                FrozenFlowAtmosphere(
                    self.batch,
                    self.n_px,
                    self.dx,
                    a.r0_m,
                    a.L0_m,
                    a.cn2_fractions,
                    a.wind_speed_mps,
                    a.wind_dir_deg,
                    a.screen_size_m,
                    dtype,
                    self.device,
                    identical_batch=identical_batch,
                    screens=a.screens,
                    kernel=kernel,
                )
                if a.enabled
                else None
            )
            if disturbance is None
            else disturbance
        )

        if calibration is None:
            self._calibrate()
        else:
            self._apply_calibration(calibration)
        self._delay = DelayLine(self.total_delay, (self.batch, self.n_act, self.n_act), dtype=dtype, device=self.device)
        self._gen = None
        self._x = None
        # the compiled measurement (po4ao.sim.kernels) for float32 on the CPU, separable DM frames
        use = kernel == "numba" and self.device.type == "cpu" and dtype == torch.float32
        self.kernel = "numba" if use else "torch"
        self._kern = load_kernels() if use else None
        self._metrics = None  # (batch, 3) float32 metrics of the last compiled frame
        if use:  # numpy views of the operators (the reconstructor and DM ones refreshed when replaced)
            op = self._slope_op_pad
            self._np_ops = {
                "csr": (op.crow_indices().numpy(), op.col_indices().numpy(), op.values().numpy()),
                "w": self._pupil_w_pad.numpy(),
                "rec_src": None,
                "dm_src": None,
                "k_strehl": (2 * math.pi / sc.science.wavelength_nm) ** 2,
                "no_slopes": np.zeros((0, 0), dtype=np.float32),
            }
            self._no_noise = np.zeros((self.batch, self.n_slopes), dtype=np.float32)
        vib = getattr(sc, "vibration", None)  # vibration lines (po4ao.sim.vibration), added to the disturbance
        self.vibration = Vibration.from_system(self, vib, identical_batch) if vib is not None and vib.lines else None

    # ------------------------------------------------------------------ geometry
    def actuator_positions(self, shift_x=0.0, shift_y=0.0, rotation_deg=0.0) -> tuple[np.ndarray, np.ndarray]:
        """Actuator centres (m) on the pupil, ``(n_act, n_act)`` arrays x and y."""
        c = (np.arange(self.n_act) - (self.n_act - 1) / 2) * self.pitch
        y, x = np.meshgrid(c, c, indexing="ij")
        th = math.radians(rotation_deg)
        xr = math.cos(th) * x - math.sin(th) * y + shift_x * self.pitch
        yr = math.sin(th) * x + math.cos(th) * y + shift_y * self.pitch
        return xr, yr

    def influence_matrix(
        self, px_coord: np.ndarray | None = None, shift_x=0.0, shift_y=0.0, rotation_deg=0.0
    ) -> np.ndarray:
        """Dense influence functions ``(n_pix², n_valid)``, OPD (nm) per unit command."""
        c = self._px_coord if px_coord is None else px_coord
        xa, ya = self.actuator_positions(shift_x, shift_y, rotation_deg)
        xa, ya = xa[self.act_mask], ya[self.act_mask]
        gx = _gaussian_if(c[:, None] - xa[None, :], self.pitch, self.scenario.dm.coupling)  # (n, n_valid)
        gy = _gaussian_if(c[:, None] - ya[None, :], self.pitch, self.scenario.dm.coupling)
        return self.stroke * (gy[:, None, :] * gx[None, :, :]).reshape(len(c) ** 2, -1)

    def set_misregistration(
        self, shift_x_pitch: float = 0.0, shift_y_pitch: float = 0.0, rotation_deg: float = 0.0
    ) -> None:
        """Move the DM relative to the pupil and WFS; takes effect at the next frame.

        The calibration (interaction matrix, reconstructor) is *not* redone, exactly as
        when a real DM drifts after calibration.
        """
        c = self._px_coord
        if rotation_deg == 0.0:
            # axis-aligned grid: influence functions are separable, DM phase = Gy V Gx^T
            xa = (np.arange(self.n_act) - (self.n_act - 1) / 2 + shift_x_pitch) * self.pitch
            ya = (np.arange(self.n_act) - (self.n_act - 1) / 2 + shift_y_pitch) * self.pitch
            cpl = self.scenario.dm.coupling
            gx = _flush_tails(_gaussian_if(c[:, None] - xa[None, :], self.pitch, cpl) * self.stroke)
            gy = _flush_tails(_gaussian_if(c[:, None] - ya[None, :], self.pitch, cpl))
            self._gx = torch.from_numpy(gx).to(self.device, self.dtype)
            self._gy = torch.from_numpy(gy).to(self.device, self.dtype)
            self._gxT = self._gx.T.contiguous()
            self._gxT_pad = torch.cat([self._gxT, self._gxT.new_zeros(self.n_act, 1)], 1)  # rows padded to n_px + 1
            self._dense_if = self._dense_if_pad = None
        else:
            f = _flush_tails(self.influence_matrix(None, shift_x_pitch, shift_y_pitch, rotation_deg))
            self._dense_if = torch.from_numpy(f.T.copy()).to(self.device, self.dtype)  # (n_valid, n_pix²)
            pad = self._dense_if.new_zeros(len(self._act_idx), self.n_px, self.n_px + 1)
            pad[..., : self.n_px] = self._dense_if.view(-1, self.n_px, self.n_px)
            self._dense_if_pad = pad.view(len(self._act_idx), -1)  # rows padded to n_px + 1
        self.misregistration = (float(shift_x_pitch), float(shift_y_pitch), float(rotation_deg))

    def dm_phase(self, command: torch.Tensor) -> torch.Tensor:
        """DM OPD (nm) ``(B, n_px, n_px)`` for command images ``(B, n_act, n_act)``."""
        if self._dense_if is None:
            return torch.matmul(torch.matmul(self._gy, command), self._gxT)
        v = command.flatten(1)[:, self._act_idx]
        return (v @ self._dense_if).view(-1, self.n_px, self.n_px)

    def reconstruct(self, slopes: torch.Tensor) -> torch.Tensor:
        """Observation images ``o = -C_m Δw`` ``(B, n_act, n_act)`` for slopes ``(B, n_slopes)`` (nm)."""
        if slopes.dim() != 2:
            return (slopes @ self._rec_img).view(-1, self.n_act, self.n_act)
        # torch.mm, not matmul: the same product without the dispatch (every call counts at ~2 000 frames/s)
        return torch.mm(slopes, self._rec_img).view(slopes.shape[0], self.n_act, self.n_act)

    @property
    def command_mask(self) -> torch.Tensor:
        """``(n_act, n_act)`` valid-actuator mask as a float tensor on the simulator's device."""
        return self._mask_t

    def slopes(self, opd: torch.Tensor) -> torch.Tensor:
        """Geometric Shack-Hartmann slopes of ``opd`` (B, n_px, n_px) -> (B, n_slopes) nm."""
        return torch.mm(self._slope_op, opd.reshape(opd.shape[0], -1).T).T

    def _sparse_rows(self, rows, cols, vals, n_cols: int) -> torch.Tensor:
        """``(n_slopes, n_cols)`` sparse CSR matrix of the given entries, on the device."""
        m = torch.sparse_coo_tensor(
            torch.from_numpy(np.stack([rows, cols])),
            torch.from_numpy(np.asarray(vals, dtype=np.float64)),
            (self.n_slopes, n_cols),
            check_invariants=True,
        ).coalesce()
        with warnings.catch_warnings():  # "sparse CSR support is in beta": matrix-vector products are all we use
            warnings.simplefilter("ignore", UserWarning)
            return m.to(self.dtype).to_sparse_csr().to(self.device)

    @staticmethod
    def pupil_px(scenario: Scenario) -> int:
        """Pupil pixels across the phase grid for ``scenario`` (the grid a disturbance must use)."""
        return (scenario.dm.n_act - 1) * scenario.wfs.px_per_subap

    t = delay_clock()

    # ------------------------------------------------------------------ pipeline
    def reset(self, seed: int | None = 0) -> torch.Tensor:
        """Start a new run: new turbulence and noise from ``seed``, flat DM, t = 0.

        Returns
        -------
        torch.Tensor
            ``(batch, n_act, n_act)`` first observation o_0.
        """
        seed = 0 if seed is None else int(seed)
        self._seed = seed
        g = torch.Generator().manual_seed(seed)
        if self.atmosphere is not None:
            self.atmosphere.reset(g)
        self._gen = torch.Generator(device=self.device).manual_seed(seed + 7919)
        return self._measure(self._delay.reset())

    def step(self, command: torch.Tensor) -> torch.Tensor:
        """Send DM command v_t (``(batch, n_act, n_act)``); return the next observation o_{t+1}.

        The command is clipped to the stroke (±1) and zeroed outside the valid mask.
        """
        if self._gen is None:
            raise PipelineError("step() called before reset(seed)")
        shape = self._delay.shape
        if tuple(command.shape) != shape:
            if tuple(command.shape) == shape[1:] and self.batch == 1:
                command = command.unsqueeze(0)
            else:
                raise PipelineError(f"command has shape {tuple(command.shape)}, expected {shape} (batch, n_act, n_act)")
        return self._measure(self._delay.push(command, clip=1.0, mask=self._mask_t))

    def _measure(self, applied: torch.Tensor) -> torch.Tensor:
        # One frame in a few products, on images whose rows are padded to n_px + 1 pixels (the
        # frozen-flow atmosphere sums its bilinear corners straight into that layout; the pad
        # column holds finite filler that every operator below weighs by zero):
        # res = atm - DM(v), slopes + noise = one sparse product, o = one product.
        b, n = self.batch, self.n_px
        x = torch.empty((2, b, n, n + 1), device=self.device, dtype=self.dtype)  # [residual, disturbance]
        res, atm = x[0], x[1]
        if isinstance(self.atmosphere, FrozenFlowAtmosphere):
            self.atmosphere.phase(self.t / self.frame_rate, self.wind_scale, out=atm)
        elif self.atmosphere is not None:
            atm[..., :n] = self.atmosphere.phase(self.t / self.frame_rate, self.wind_scale)
            atm[..., n] = 0.0
        else:
            atm.zero_()
        if self.vibration is not None:
            atm[..., :n] += self.vibration.opd(self.t, self._seed)
        if self._kern is not None and self._dense_if_pad is None:
            return self._measure_compiled(applied, x)
        self._metrics = None
        if self._dense_if_pad is None:
            if b == 1:  # 2-D products: no batched dispatch for one system
                torch.addmm(atm[0], torch.mm(self._gy, applied[0]), self._gxT_pad, alpha=-1, out=res[0])
            else:
                gv = torch.matmul(self._gy, applied)  # (B, n_px, n_act); then atm - gv Gx^T, padded rows
                torch.baddbmm(atm, gv, self._gxT_pad.expand(b, -1, -1), alpha=-1, out=res)
        else:
            v = applied.flatten(1)[:, self._act_idx]
            torch.addmm(atm.view(b, -1), v, self._dense_if_pad, alpha=-1, out=res.view(b, -1))
        if b == 1:  # the sparse matrix-vector product is ~4x faster than the matrix-matrix one
            s = torch.mv(self._slope_op_pad, res.view(-1)).view(1, -1)
        else:
            s = torch.mm(self._slope_op_pad, res.view(b, -1).T).T  # (B, n_slopes)
        if self.noise_nm > 0:
            s.add_(
                torch.randn((b, self.n_slopes), generator=self._gen, device=self.device, dtype=self.dtype),
                alpha=self.noise_nm,
            )
        self._x = x
        return self.reconstruct(s)

    def _measure_compiled(self, applied: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        """The rest of :meth:`_measure` in one compiled call (:mod:`po4ao.sim.kernels`).

        The same products (atm - DM(v), sparse slopes, noise, reconstruction) and the same
        random stream; the metrics come from float64 pupil moments.
        """
        b = self.batch
        xf = x.view(2, b, -1).numpy()
        noise = (
            torch.randn((b, self.n_slopes), generator=self._gen, dtype=self.dtype).numpy()
            if self.noise_nm > 0
            else self._no_noise
        )  # the torch path's draw
        obs = torch.empty((b, self.n_act, self.n_act), dtype=self.dtype)
        met = np.empty((b, 3), dtype=np.float32)
        c = self._np_ops
        if c["rec_src"] is not self._rec_img:  # recalibrated: the reconstructor's non-zero columns again
            r = self._rec_img.numpy()
            cols = np.flatnonzero(np.abs(r).sum(axis=0) > 0)
            c.update(rec_src=self._rec_img, rec=np.ascontiguousarray(r[:, cols]), rec_cols=cols)
        if c["dm_src"] is not self._gy:  # a new (separable) misregistration
            c.update(dm_src=self._gy, gy=self._gy.numpy(), gxt=self._gxT_pad.numpy())
        crow, col, val = c["csr"]
        # a batch reconstructs in one product (the 1.6 MB reconstructor read once, not per system)
        s = torch.empty((b, self.n_slopes), dtype=self.dtype) if b > 1 else None
        self._kern.measure_frame(
            xf[1],
            applied.contiguous().numpy(),
            c["gy"],
            c["gxt"],
            crow,
            col,
            val,
            noise,
            float(self.noise_nm),
            c["rec"],
            c["rec_cols"],
            c["w"],
            c["k_strehl"],
            xf[0],
            obs.view(b, -1).numpy(),
            c["no_slopes"] if s is None else s.numpy(),
            met,
        )
        self._x = x
        self._metrics = met
        if s is not None:
            torch.mm(s, self._rec_img, out=obs.view(b, -1))
        return obs

    @property
    def _last(self) -> tuple[torch.Tensor, torch.Tensor] | None:
        """``(residual, disturbance)`` OPD (nm) of the last measured frame, ``(batch, n_px, n_px)`` views
        (None before the first frame); each frame has its own buffer, so earlier views stay valid."""
        if self._x is None:
            return None
        n = self.n_px
        return self._x[0, ..., :n], self._x[1, ..., :n]

    def metrics(self) -> dict[str, torch.Tensor]:
        """Metrics of the last measured frame, each ``(batch,)``.

        ``residual_rms_nm`` and ``open_loop_rms_nm`` are the piston-removed OPD RMS over
        the pupil with and without the DM; ``strehl`` is the Maréchal estimate
        ``exp(-(2π σ/λ_sci)²)`` at the science wavelength.
        """
        b = self.batch
        lam = self.scenario.science.wavelength_nm
        if self._metrics is not None:  # computed by the compiled frame
            m = torch.from_numpy(self._metrics)
            return {"residual_rms_nm": m[:, 0], "open_loop_rms_nm": m[:, 1], "strehl": m[:, 2]}
        x = self._x.view(2 * b, -1)  # residual and disturbance rows (padded): one pass for both
        w = self._pupil_w_pad
        mean = torch.mv(x, w)
        var = torch.addcmul(torch.mv(x * x, w), mean, mean, value=-1).clamp_(min=0)
        rms = var.sqrt()
        strehl = torch.exp(var[:b] * -((2 * math.pi / lam) ** 2))
        return {"residual_rms_nm": rms[:b], "open_loop_rms_nm": rms[b:], "strehl": strehl}

    def describe(self) -> dict:
        """Physical summary of the system (for logs and run directories)."""
        return {
            "n_act": self.n_act,
            "n_valid_act": self.grid.n_valid,
            "n_subaps": self.n_subaps,
            "n_modes": self.n_modes,
            "pitch_m": self.pitch,
            "pupil_px": self.n_px,
            "frame_rate_hz": self.frame_rate,
            "total_delay_frames": self.total_delay,
            "photons_per_subap": self.photons_per_subap,
            "snr_per_subap": self.snr,
            "slope_noise_nm": self.noise_nm,
            "misregistration": self.misregistration,
            "kernel": self.kernel,
        }

    # ------------------------------------------------------------- checkpoints
    def get_state(self) -> dict:
        """Everything needed to continue this run bit-identically after :meth:`set_state`.

        Periodic turbulence screens are not stored (they are redrawn from the seed);
        extruded ones are, with their generator (``"atmosphere"``, ~1 MB per layer and system).
        """
        delay = self._delay.get_state()
        d = {
            "seed": self._seed,
            "t": delay["t"],
            "ring": delay["ring"],
            "noise_generator": self._gen.get_state(),
            "misregistration": self.misregistration,
        }
        atm = getattr(self.atmosphere, "get_state", None)
        if callable(atm) and (a := atm()) is not None:
            d["atmosphere"] = a
        return d

    def set_state(self, state: dict) -> None:
        """Restore a state from :meth:`get_state` (same scenario and batch)."""
        self.reset(state["seed"])
        if "atmosphere" in state:
            self.atmosphere.set_state(state["atmosphere"])
        self._delay.set_state(state)
        self._gen.set_state(state["noise_generator"])
        self.set_misregistration(*state["misregistration"])
