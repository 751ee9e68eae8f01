"""Data-driven linear predictive control and the modal-gain integrator.

The strongest *linear* competitors of PO4AO (issue 11):

* :class:`LinearPredictiveController` — pseudo-open-loop (POL) reconstruction of the
  KL coefficients of the disturbance, a ridge-regularised MIMO predictor of them at the
  command's landing time from the last ``n`` POL frames (batch LMMSE / empirical
  orthogonal functions, Guyon & Males 2017), and the command that cancels the
  prediction.
* :class:`ModalIntegratorController` — the leaky integrator with one gain per KL mode,
  the gains optimised on POL telemetry (Gendron & Léna 1994, here by replaying each
  mode's closed loop on the telemetry: :func:`optimise_modal_gains`).

Notation (the contract of :mod:`po4ao.pipeline`; every quantity is per system of the
batch).  ``o_t`` is the observation (command units), ``v_t`` the DM command sent after
``o_t``, ``d`` the plant's total delay (the command ``v_t`` is first seen by ``o_{t+d}``;
:func:`identify_delay` measures it with a poke), ``M`` the first ``m`` KL modes as command
vectors ``(n_valid, m)`` and ``B = M^†`` ``(m, n_valid)``.  The KL modes of
:mod:`po4ao.calibration` are normalised to 1 nm RMS of phase, so modal coefficients are
in nm.

**POL reconstruction.**  The plant is linear, and by the sign convention ``o_t`` is the
command change that cancels the residual: with ``v_{t-d}`` on the DM, the disturbance's
command equivalent is ``w_t = o_t + v_{t-d}`` (``o_t = w_t - v_{t-d}`` + noise).  Its KL
coefficients are ``c_t = B o_t + z_{t-d}`` with ``z_s = B v_s`` the coefficients of the
command actually applied (after the stroke clip).  ``c_t`` does not depend on the
controller.

**Control law.**  ``v_t`` lands at ``o_{t+d} = w_{t+d} - v_t``, so ``E‖o_{t+d}‖²`` is
smallest for ``v_t = M ĉ_{t+d}``, ``ĉ_{t+d} = W x_t`` the linear prediction from
``x_t = [c_{t-n+1}, ..., c_t]``.  The loop integrates ``v_t = clip(l v_{t-1} + a_t)``,
hence the action ``a_t = M W x_t - l v_{t-1}`` (``v_{t-1}`` the controller's bit-exact
mirror of the loop's command), and the loop's command is ``clip(M ĉ_{t+d})``.

Per frame: one ``(n·m) x m`` matrix-vector product (the prediction) plus the two thin
projections ``B o_t``, ``M ĉ`` and ``B v_t``, into preallocated buffers (no allocation).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import torch

from ..config import ConfigError
from ..geometry import ActuatorGrid
from ..pipeline import check_n_modes
from ..pipeline_check import check_pipeline
from .history import CommandIntegrator
from .ridge import DEFAULT_RIDGE, Moments, as_runs, held_out_error, positive_int, ridge_solve, split_runs

__all__ = [
    "DEFAULT_RIDGE",
    "modal_basis",
    "identify_delay",
    "PseudoOpenLoop",
    "PolRecorder",
    "LinearPredictor",
    "fit_predictor",
    "fit_local_predictor",
    "LinearPredictiveController",
]


def modal_basis(grid: ActuatorGrid, n_modes: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The controlled modes ``M`` and their pseudo-inverse ``B = M^†`` (float64, CPU).

    Parameters
    ----------
    grid : ActuatorGrid
        The plant's grid; without KL modes (``grid.modes is None``) the basis is zonal,
        the identity on the ``n_valid`` actuators.
    n_modes : int
        Modes controlled, ``1 <= n_modes <= grid.n_modes_available`` (the plant's
        ``control.n_modes``: the modes its reconstructor sees).

    Returns
    -------
    modes : torch.Tensor
        ``(n_valid, m)`` command vectors (normalised command units per unit coefficient).
    pinv : torch.Tensor
        ``(m, n_valid)``: command vector -> modal coefficients (nm of phase for KL modes).
    """
    rank = check_n_modes(grid, n_modes)
    if grid.modes is None:
        eye = torch.eye(grid.n_valid, dtype=torch.float64)
        return eye, eye.clone()
    m = grid.modes[:, :rank].detach().cpu().double()
    return m, torch.linalg.pinv(m)


def identify_delay(plant, **kwargs) -> int:
    """The plant's total delay in frames, measured by a poke (:func:`po4ao.pipeline_check.check_pipeline`).

    ``d`` such that the command sent after ``o_t`` is first seen by ``o_{t+d}``.  The
    check resets the plant; ``kwargs`` go to :func:`~po4ao.pipeline_check.check_pipeline`.
    """
    return int(check_pipeline(plant, **kwargs).delay_frames)


class PseudoOpenLoop:
    """Per-frame POL modal coefficients ``c_t = B o_t + z_{t-d}`` from the loop's telemetry.

    It keeps a bit-exact mirror of the loop's command integrator
    (``v_t = clip(l v_{t-1} + a_t)`` on the mask) and a ring of the last ``d`` applied
    command coefficients ``z_s = B v_s``.  Call :meth:`observe` with ``o_t`` and then
    :meth:`commit` with the action ``a_t`` sent to the loop, once per frame, starting right
    after the loop's reset (flat DM).  Several controllers may share one instance (e.g. a
    telemetry recorder, then a predictor, in one continuous loop).

    Parameters
    ----------
    grid : ActuatorGrid
        The plant's grid.
    n_modes : int
        Modes ``m`` reconstructed (the plant's ``control.n_modes``).
    delay : int
        The plant's total delay ``d >= 1`` in frames (given, or :func:`identify_delay`).
    batch : int
        Independent systems.
    leak, clip : float
        The loop's leak ``l`` and stroke clip (``ControlLoop(leak=...)``; 1.0 = full stroke).
    device, dtype
        Where the per-frame work runs.

    Attributes
    ----------
    coefficients : torch.Tensor
        ``(batch, m)`` ``c_t`` of the last :meth:`observe` (nm of phase for KL modes; a reused buffer).
    command : torch.Tensor
        ``(batch, n_act, n_act)`` the mirror of the loop's last command ``v_{t-1}``.
    """

    def __init__(
        self,
        grid: ActuatorGrid,
        n_modes: int,
        delay: int,
        batch: int = 1,
        leak: float = 0.99,
        clip: float = 1.0,
        device="cpu",
        dtype=torch.float32,
    ):
        self.grid = grid
        self.delay = positive_int(delay, "delay")
        self.batch = positive_int(batch, "batch")
        modes, pinv = modal_basis(grid, n_modes)
        self.n_modes = int(modes.shape[1])
        self.device = torch.device(device)
        self.dtype = dtype
        self.modes = modes.to(self.device, dtype)  # M (n_valid, m)
        self.pinv = pinv.to(self.device, dtype)  # B (m, n_valid)
        self._pinv_T = self.pinv.T.contiguous()  # (n_valid, m)
        self._idx = grid.index.to(self.device)
        self._mirror = CommandIntegrator(grid.mask, self.batch, leak, clip, device=self.device, dtype=dtype)
        self.leak = self._mirror.leak
        self._vec = torch.zeros((self.batch, grid.n_valid), device=self.device, dtype=dtype)
        self._z = torch.zeros((self.delay, self.batch, self.n_modes), device=self.device, dtype=dtype)
        self.coefficients = torch.zeros((self.batch, self.n_modes), device=self.device, dtype=dtype)
        self.t = 0

    @property
    def command(self) -> torch.Tensor:
        return self._mirror.command

    def reset(self) -> None:
        """Flat DM, empty delay ring, ``t = 0`` (call with the loop's reset)."""
        self._mirror.reset()
        self._z.zero_()
        self.coefficients.zero_()
        self.t = 0

    def observe(self, obs: torch.Tensor) -> torch.Tensor:
        """``c_t`` ``(batch, m)`` for ``o_t`` ``(batch, n_act, n_act)``; a reused buffer."""
        torch.index_select(obs.reshape(self.batch, -1), 1, self._idx, out=self._vec)
        torch.mm(self._vec, self._pinv_T, out=self.coefficients)
        self.coefficients.add_(self._z[self.t % self.delay])  # z_{t-d}: written d frames ago
        return self.coefficients

    def commit(self, action: torch.Tensor) -> None:
        """Record the action ``a_t`` ``(batch, n_act, n_act)`` the loop integrates this frame."""
        v = self._mirror.update(action)  # the same operations as the loop's CommandIntegrator
        torch.index_select(v.view(self.batch, -1), 1, self._idx, out=self._vec)
        torch.mm(self._vec, self._pinv_T, out=self._z[self.t % self.delay])  # z_t, read back at t + d
        self.t += 1


class PolRecorder:
    """A controller wrapper that records the POL coefficients of every frame (telemetry).

    ``act(history)`` computes ``c_t`` from ``o_t``, stores it, asks ``inner`` for the
    action and commits it.  Frames beyond ``capacity`` are dropped (``full`` turns True).

    Parameters
    ----------
    inner : Controller
        The controller that drives the loop (e.g. an integrator with modal noise).
    pol : PseudoOpenLoop
        POL estimator with the loop's leak and the plant's delay.
    capacity : int
        Frames stored, preallocated: :attr:`buffer` ``(capacity, batch, m)``.
    """

    def __init__(self, inner, pol: PseudoOpenLoop, capacity: int):
        self.inner = inner
        self.pol = pol
        self.buffer = torch.zeros(
            (positive_int(capacity, "capacity"), pol.batch, pol.n_modes), device=pol.device, dtype=pol.dtype
        )
        self.n = 0

    @property
    def full(self) -> bool:
        return self.n >= self.buffer.shape[0]

    def reset(self) -> None:
        """Empty the buffer and reset the POL estimator (with the loop's reset)."""
        self.pol.reset()
        self.n = 0

    def pol_runs(self) -> torch.Tensor:
        """The recorded ``c_t`` as ``(batch, frames, m)`` (one run per system), a copy."""
        return self.buffer[: self.n].transpose(0, 1).clone()

    def act(self, history) -> torch.Tensor:
        c = self.pol.observe(history.latest_obs)
        if self.n < self.buffer.shape[0]:
            self.buffer[self.n].copy_(c)
            self.n += 1
        a = self.inner.act(history)
        self.pol.commit(a)
        return a


# ------------------------------------------------------------------------------ the fit
@dataclass
class LinearPredictor:
    """A fitted linear predictor ``ĉ_{t+d} = W [c_{t-n+1}, ..., c_t]``.

    Attributes
    ----------
    weights_T : torch.Tensor
        ``(n·m, m)`` ``W^T``, float32; feature ``k·m + i`` is mode ``i`` of frame
        ``t - n + 1 + k`` (oldest first).
    history, delay, n_modes : int
        ``n`` past POL frames, the prediction horizon ``d`` (frames), ``m`` modes.
    ridge : torch.Tensor
        ``(m,)`` relative ridge chosen for each predicted mode on the held-out frames.
    val_error : torch.Tensor
        ``(m,)`` held-out mean squared prediction error per mode (nm²) at the chosen ridge.
    val_energy : torch.Tensor
        ``(m,)`` held-out mean square of the predicted coefficient (nm²): ``val_error /
        val_energy`` is the fraction left unpredicted.
    persistence_error : torch.Tensor
        ``(m,)`` held-out error of the naive predictor ``ĉ_{t+d} = c_t`` (nm²).
    fit_s : float
        Wall time of the fit (lagged Gram matrices, ridge grid, final solve).
    n_windows : int
        Training windows of the final solve.
    """

    weights_T: torch.Tensor
    history: int
    delay: int
    n_modes: int
    ridge: torch.Tensor
    val_error: torch.Tensor
    val_energy: torch.Tensor
    persistence_error: torch.Tensor
    fit_s: float
    n_windows: int
    info: dict = field(default_factory=dict)

    def predict(self, pol: torch.Tensor) -> torch.Tensor:
        """Offline predictions for a POL run ``(T, m)``: ``(T - n + 1, m)``, row ``j`` predicts ``c_{j+n-1+d}``."""
        n, m = self.history, self.n_modes
        x = pol.unfold(0, n, 1).transpose(1, 2).reshape(-1, n * m)
        return x.to(self.weights_T.dtype) @ self.weights_T.to(pol.device)


def fit_predictor(pol, history: int, delay: int, ridge=DEFAULT_RIDGE, val_fraction: float = 0.2) -> LinearPredictor:
    """Fit the ridge MIMO predictor of ``c_{t+d}`` from ``[c_{t-n+1} ... c_t]`` on POL telemetry.

    Least squares through the lagged Gram matrices of each run (windows never cross a
    run).  The ridge is standardised (``λ`` times each feature's own energy) and chosen
    *per predicted mode* from ``ridge`` on held-out frames; the final solve then uses
    every run.  Held out: the last run when there are several (a different turbulence
    seed), else the last ``val_fraction`` of the only run.  With a single ``ridge`` value
    nothing is held out: one solve on every window (the fast refit), and the reported
    errors are in-sample.

    Cost: ``(n + d) · frames · m²`` for the Gram matrices, then one ``(n·m)³/3``
    Cholesky per ridge value tried and per distinct value kept (float64).

    Parameters
    ----------
    pol : torch.Tensor or sequence of torch.Tensor
        POL coefficients ``(runs, frames, m)`` or a list of ``(frames_r, m)`` runs (e.g.
        :meth:`PolRecorder.pol_runs` of runs on the training seeds).
    history : int
        ``n >= 1`` past POL frames per prediction.
    delay : int
        Prediction horizon ``d >= 1`` (the plant's total delay).
    ridge : sequence of float
        Relative ridge grid (> 0).
    val_fraction : float
        Held-out fraction of a single run.

    Returns
    -------
    LinearPredictor

    Raises
    ------
    po4ao.config.ConfigError
        ``history`` or ``delay`` < 1, an empty or non-positive ``ridge``, or too few
        frames (key ``train_frames``): the fit needs at least as many training windows
        as features ``n·m``.
    """
    t0 = time.perf_counter()
    n = positive_int(history, "history")
    d = positive_int(delay, "delay")
    ridge = tuple(float(x) for x in ridge)
    if not ridge or any(not (x > 0 and math.isfinite(x)) for x in ridge):
        raise ConfigError("ridge", f"must be a non-empty sequence of finite values > 0, got {ridge}")
    runs = as_runs(pol)
    m = runs[0].shape[1]
    length = n + d
    single = len(ridge) == 1  # nothing to choose: one solve on every window (a refit), nothing held out
    fit_runs, val_runs = split_runs(runs, single, val_fraction)
    windows = sum(max(r.shape[0] - length + 1, 0) for r in fit_runs)
    val_windows = sum(max(r.shape[0] - length + 1, 0) for r in val_runs)
    frames = sum(r.shape[0] for r in runs)
    if windows < n * m or (val_windows < 1 and not single):
        raise ConfigError(
            "train_frames",
            f"{frames} POL frames in {len(runs)} run(s) give {windows} training and "
            f"{val_windows} held-out windows of {length} frames (history={n} + delay={d}); the fit "
            f"needs at least history x n_modes = {n * m} training windows and one held-out window: "
            "record more frames, or lower history",
        )
    fit, val = Moments(n, m), Moments(n, m)
    for r in fit_runs:
        fit.add(r, d)
    for r in val_runs:
        val.add(r, d)
    if single:
        best = torch.zeros(m, dtype=torch.long)
    else:
        errors = torch.stack([held_out_error(ridge_solve(fit, lam), val) for lam in ridge])  # (n_ridge, m)
        best = errors.argmin(0)
    lam_t = torch.tensor(ridge, dtype=torch.float64)[best]
    total = fit
    total.merge(val)  # the final solve uses every run
    val.gram = val.cross = None  # only its energies are still needed
    wt = torch.zeros((n * m, m), dtype=torch.float64)
    for k in sorted(set(best.tolist())):
        cols = best == k
        wt[:, cols] = ridge_solve(total, ridge[k])[:, cols]
    if single:  # no frame was held out: the errors are in-sample, over every window
        scored = total
        val_err = held_out_error(wt, total) / total.windows
    else:
        scored = val
        val_err = errors.gather(0, best[None])[0] / val.windows
    return LinearPredictor(
        weights_T=wt.float().contiguous(),
        history=n,
        delay=d,
        n_modes=m,
        ridge=lam_t,
        val_error=val_err,
        val_energy=scored.energy / scored.windows,
        persistence_error=scored.persist / scored.windows,
        fit_s=time.perf_counter() - t0,
        n_windows=total.windows,
        info={
            "ridge_grid": list(ridge),
            "ridge_counts": [int((best == k).sum()) for k in range(len(ridge))],
            "held_out_windows": 0 if single else scored.windows,
            "held_out": "none (one ridge value: in-sample errors)"
            if single
            else "last run"
            if len(runs) >= 2
            else "tail of the run",
        },
    )


def fit_local_predictor(
    pol, grid: ActuatorGrid, history: int, delay: int, radius: int = 2, ridge=DEFAULT_RIDGE, val_fraction: float = 0.2
) -> LinearPredictor:
    """The spatially-local, translation-invariant variant: one small filter for every actuator.

    The zonal POL ``w_t = M c_t`` (an image on the actuator grid, zero outside the mask)
    is predicted at each actuator from its ``(2r+1)²`` neighbourhood over the last ``n``
    frames with one filter ``K`` ``(n, 2r+1, 2r+1)`` shared by all actuators (frozen flow
    is a translation): ``ŵ_{t+d} = Σ_j K_j ⋆ w_{t-n+1+j}``.  Only ``n (2r+1)²`` weights, so it
    needs far fewer frames than the MIMO fit (every actuator of every frame is a sample).
    The result is returned in the MIMO form, ``W_j = B (K_j ⋆ M)``, so
    :class:`LinearPredictiveController` runs it unchanged.

    Parameters
    ----------
    pol : torch.Tensor or sequence
        Modal POL runs as for :func:`fit_predictor` (``m`` = the modes of ``grid`` used).
    grid : ActuatorGrid
        The plant's grid (mask and modes).
    history, delay : int
        ``n`` and ``d``.
    radius : int
        ``r >= 0``: neighbourhood half-width (actuator pitches).
    ridge, val_fraction
        As for :func:`fit_predictor` (one ridge for the filter, chosen on held-out frames).

    Returns
    -------
    LinearPredictor
        ``info["kernel"]`` holds the filter ``(n, 2r+1, 2r+1)``; the errors are per
        actuator (command units²) and have one entry.
    """
    t0 = time.perf_counter()
    n = positive_int(history, "history")
    d = positive_int(delay, "delay")
    r = positive_int(radius, "radius", minimum=0)
    ridge = tuple(float(x) for x in ridge)
    if not ridge or any(not (x > 0 and math.isfinite(x)) for x in ridge):
        raise ConfigError("ridge", f"must be a non-empty sequence of finite values > 0, got {ridge}")
    runs = as_runs(pol)
    m = runs[0].shape[1]
    modes, pinv = modal_basis(grid, m)
    k = 2 * r + 1
    f = k * k
    idx = grid.index

    def patches(c):  # (T, m) -> (T, n_valid, k²): the neighbourhood of each valid actuator
        img = grid.to_image(c @ modes.T)[:, None]  # (T, 1, H, W)
        u = torch.nn.functional.unfold(img, k, padding=r)  # (T, k², H·W)
        return u[:, :, idx].transpose(1, 2).contiguous()

    single = len(ridge) == 1
    fit_runs, val_runs = split_runs(runs, single, val_fraction)
    length = n + d
    frames = sum(max(x.shape[0] - length + 1, 0) for x in fit_runs)
    if frames * grid.n_valid < n * f or (not single and sum(max(x.shape[0] - length + 1, 0) for x in val_runs) < 1):
        raise ConfigError(
            "train_frames",
            f"too few POL frames for history={n} + delay={d} (at least one window in every training and held-out run)",
        )
    centre = torch.tensor([r * k + r])
    fit, val = Moments(n, f, centre), Moments(n, f, centre)
    for x in fit_runs:
        fit.add(patches(x), d)
    for x in val_runs:
        val.add(patches(x), d)
    if single:
        best = 0
    else:
        errors = torch.stack([held_out_error(ridge_solve(fit, lam), val) for lam in ridge])[:, 0]
        best = int(errors.argmin())
    fit.merge(val)
    kernel = ridge_solve(fit, ridge[best])[:, 0]  # (n·k²,)
    scored = fit if single else val
    err = (held_out_error(kernel[:, None], fit) / fit.windows) if single else errors[best : best + 1] / val.windows
    # the MIMO form: W_j = B (K_j ⋆ M), block j of W^T is (K_j ⋆ M)^T B^T
    kern = kernel.view(n, 1, 1, k, k)
    mimg = grid.to_image(modes.T)[:, None]  # (m, 1, H, W)
    wt = torch.zeros((n * m, m), dtype=torch.float64)
    for j in range(n):
        zm = torch.nn.functional.conv2d(mimg, kern[j], padding=r)[:, 0].flatten(1)[:, idx]  # (K_j ⋆ M)^T (m, n_valid)
        wt[j * m : (j + 1) * m] = zm @ pinv.T
    return LinearPredictor(
        weights_T=wt.float().contiguous(),
        history=n,
        delay=d,
        n_modes=m,
        ridge=torch.full((m,), ridge[best]),
        val_error=err,
        val_energy=scored.energy / scored.windows,
        persistence_error=scored.persist / scored.windows,
        fit_s=time.perf_counter() - t0,
        n_windows=fit.windows,
        info={
            "variant": "local",
            "radius": r,
            "ridge_grid": list(ridge),
            "ridge": ridge[best],
            "kernel": kernel.view(n, k, k).float(),
            "held_out": "none" if single else "last run" if len(runs) >= 2 else "tail of the run",
        },
    )


# ------------------------------------------------------------------------ the controller
class LinearPredictiveController:
    """Command the predicted POL: ``a_t = M W x_t - l v_{t-1}`` (module docstring).

    Parameters
    ----------
    predictor : LinearPredictor
        Fitted weights (``n_modes`` and ``delay`` must match ``pol``).
    pol : PseudoOpenLoop
        POL estimator (the plant's delay, the loop's leak and clip).
    record : int
        Optional POL telemetry buffer (frames) for :meth:`refit` (batch EOF per episode);
        0 = none.

    Notes
    -----
    Call :meth:`reset` with the loop's reset.  ``act`` allocates nothing; the returned
    action is a reused buffer ``(batch, n_act, n_act)``.
    """

    def __init__(self, predictor: LinearPredictor, pol: PseudoOpenLoop, record: int = 0):
        if predictor.n_modes != pol.n_modes:
            raise ConfigError("n_modes", f"predictor has {predictor.n_modes} modes, the POL estimator {pol.n_modes}")
        if predictor.delay != pol.delay:
            raise ConfigError(
                "delay",
                f"predictor predicts {predictor.delay} frames ahead, the plant's delay (POL estimator) is {pol.delay}",
            )
        self.pol = pol
        self.grid = pol.grid
        b, m, dev, dt = pol.batch, pol.n_modes, pol.device, pol.dtype
        self._modes_T = pol.modes.T.contiguous()  # (m, n_valid)
        self._idx = pol._idx
        self._pred = torch.zeros((b, m), device=dev, dtype=dt)
        self._vvec = torch.zeros((b, self.grid.n_valid), device=dev, dtype=dt)
        self._target = torch.zeros((b, self.grid.n_act**2), device=dev, dtype=dt)
        self._action = torch.zeros((b,) + self.grid.shape, device=dev, dtype=dt)
        self._recorder = PolRecorder(None, pol, record) if record else None
        self.set_predictor(predictor)

    def set_predictor(self, predictor: LinearPredictor) -> None:
        """Swap the weights (a refit), keeping the POL history if the length is unchanged."""
        if predictor.n_modes != self.pol.n_modes or predictor.delay != self.pol.delay:
            raise ConfigError("predictor", "a new predictor must keep n_modes and delay")
        n, m = predictor.history, predictor.n_modes
        if getattr(self, "predictor", None) is None or self.predictor.history != n:
            self._ring = torch.zeros((self.pol.batch, 2 * n, m), device=self.pol.device, dtype=self.pol.dtype)
            self._p = 0
        self.predictor = predictor
        self._w_T = predictor.weights_T.to(self.pol.device, self.pol.dtype).contiguous()

    def reset(self) -> None:
        """Clear the POL history and the command mirror (call with the loop's reset)."""
        self.pol.reset()
        self._ring.zero_()
        self._p = 0
        if self._recorder is not None:
            self._recorder.n = 0

    def act(self, history) -> torch.Tensor:
        n, b = self.predictor.history, self.pol.batch
        c = self.pol.observe(history.latest_obs)
        if self._recorder is not None and not self._recorder.full:
            self._recorder.buffer[self._recorder.n].copy_(c)
            self._recorder.n += 1
        self._ring[:, self._p].copy_(c)  # double-written ring: the window is one contiguous slice
        self._ring[:, self._p + n].copy_(c)
        self._p = (self._p + 1) % n
        x = self._ring[:, self._p : self._p + n].reshape(b, -1)  # oldest first, a view
        torch.mm(x, self._w_T, out=self._pred)  # ĉ_{t+d}
        torch.mm(self._pred, self._modes_T, out=self._vvec)
        self._target.index_copy_(1, self._idx, self._vvec)  # M ĉ as an image, zero outside the mask
        torch.add(self._target.view_as(self._action), self.pol.command, alpha=-self.pol.leak, out=self._action)
        self.pol.commit(self._action)
        return self._action

    def recorded(self) -> torch.Tensor:
        """POL telemetry recorded since the last reset, ``(batch, frames, m)``."""
        if self._recorder is None:
            raise ConfigError("record", "this controller records no telemetry (record=0)")
        return self._recorder.pol_runs()

    def refit(self, ridge=DEFAULT_RIDGE, history: int | None = None) -> LinearPredictor:
        """Refit the predictor on the recorded telemetry (batch EOF) and use it from the next frame."""
        runs = self.recorded()
        p = fit_predictor(runs, self.predictor.history if history is None else history, self.pol.delay, ridge)
        self.set_predictor(p)
        return p


# ------------------------------------------------------------------- modal-gain integrator
