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
import operator
import time
from dataclasses import dataclass, field

import torch

from ..config import ConfigError
from ..geometry import ActuatorGrid
from ..pipeline import check_n_modes
from ..pipeline_check import check_pipeline
from .history import CommandIntegrator

__all__ = [
    "DEFAULT_RIDGE", "DEFAULT_MODAL_GAINS", "modal_basis", "identify_delay", "PseudoOpenLoop", "PolRecorder",
    "LinearPredictor", "fit_predictor", "fit_local_predictor", "LinearPredictiveController", "ModalGains",
    "optimise_modal_gains", "ModalIntegratorController",
]

DEFAULT_RIDGE = (1e-5, 1e-4, 1e-3, 1e-2, 1e-1)
"""Relative ridge grid: ``λ`` times each feature's own energy (a standardised ridge).

Chosen per mode on held-out frames.  On ghost-like (24 frames x 300 modes) every value
of 1e-5..1e-2 is picked by some modes, and at +2 frames 71 modes picked 1e-2, the top
of the grid then, hence 1e-1."""

DEFAULT_MODAL_GAINS = tuple(round(0.05 * i, 2) for i in range(1, 39))
"""Per-mode gain grid of :func:`optimise_modal_gains` (0.05 ... 1.9)."""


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


def _positive_int(value, key: str, minimum: int = 1) -> int:
    """``value`` as an int ``>= minimum``, else :class:`ConfigError` naming ``key``."""
    try:
        v = operator.index(value) if not isinstance(value, bool) else None
    except TypeError:
        v = None
    if v is None or v < minimum:
        raise ConfigError(key, f"must be an int >= {minimum}, got {value!r}")
    return int(v)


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

    def __init__(self, grid: ActuatorGrid, n_modes: int, delay: int, batch: int = 1, leak: float = 0.99,
                 clip: float = 1.0, device="cpu", dtype=torch.float32):
        self.grid = grid
        self.delay = _positive_int(delay, "delay")
        self.batch = _positive_int(batch, "batch")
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
        self.buffer = torch.zeros((_positive_int(capacity, "capacity"), pol.batch, pol.n_modes),
                                  device=pol.device, dtype=pol.dtype)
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


def _as_runs(pol) -> list[torch.Tensor]:
    if isinstance(pol, torch.Tensor):
        pol = [pol] if pol.ndim == 2 else list(pol.unbind(0))
    runs = [torch.as_tensor(r).detach().cpu().double() for r in pol]
    if not runs or any(r.ndim != 2 for r in runs) or len({r.shape[1] for r in runs}) != 1:
        raise ConfigError("pol", "expects (runs, frames, m) or a list of (frames, m) POL runs with the same m, got "
                          + ", ".join(str(tuple(r.shape)) for r in runs))
    return runs


class _Moments:
    """Sufficient statistics of windowed least squares: feature Gram, cross terms, target energy.

    For a POL run ``c`` ``(T, R, f)`` (``R`` rows of ``f`` features per frame: ``R = 1``,
    ``f = m`` modes for the MIMO predictor; ``R`` actuators and ``f`` patch pixels for the
    local one) and windows of ``L = n + d`` frames starting at ``s = 0 .. S - 1``
    (``S = T - L + 1``), the lagged blocks ``G_ij = Σ_s c_{s+i}^T c_{s+j}`` give the feature
    Gram (``i, j < n``), the cross terms with the targets (columns ``target`` of frame
    ``L - 1``) and the target energy.  Along each diagonal ``j - i = k`` only the first
    block is a GEMM; the others follow from the shift recursion
    ``G_ij = G_{i-1,j-1} - c_{i-1}^T c_{j-1} + c_{S+i-1}^T c_{S+j-1}``, so the cost is
    ``L · S · R · f²`` instead of ``L² · S · R · f²``, with one block in memory at a time.
    """

    def __init__(self, n: int, f: int, target=None):
        self.n, self.f = n, f
        self.target = torch.arange(f) if target is None else torch.as_tensor(target).flatten()
        q = int(self.target.numel())
        self.gram = torch.zeros((n * f, n * f), dtype=torch.float64)
        self.cross = torch.zeros((n * f, q), dtype=torch.float64)
        self.energy = torch.zeros(q, dtype=torch.float64)  # Σ y²
        self.persist = torch.zeros(q, dtype=torch.float64)  # Σ (y - c_t)²
        self.windows = 0

    def add(self, c: torch.Tensor, d: int) -> None:
        if c.ndim == 2:
            c = c[:, None, :]
        n, f, tg = self.n, self.f, self.target
        length = n + d
        s_n = c.shape[0] - length + 1
        if s_n < 1:
            return
        rows = c.shape[1]
        flat = c.reshape(-1, f)
        xx = xy = yy = None
        for k in range(length):
            blk = flat[: s_n * rows].T @ flat[k * rows: (k + s_n) * rows]
            for i in range(length - k):
                j = i + k
                if i > 0:
                    blk.addmm_(c[i - 1].T, c[j - 1], alpha=-1.0).addmm_(c[s_n + i - 1].T, c[s_n + j - 1])
                if j < n:
                    self.gram[i * f:(i + 1) * f, j * f:(j + 1) * f] += blk
                    if k:
                        self.gram[j * f:(j + 1) * f, i * f:(i + 1) * f] += blk.T
                elif j == length - 1 and i < n:
                    self.cross[i * f:(i + 1) * f] += blk[:, tg]
                if k == 0 and i == n - 1:
                    xx = torch.diagonal(blk)[tg].clone()
                if k == 0 and i == length - 1:
                    yy = torch.diagonal(blk)[tg].clone()
                if k == d and i == n - 1:
                    xy = torch.diagonal(blk)[tg].clone()
        self.energy += yy
        self.persist += yy + xx - 2 * xy
        self.windows += s_n * rows

    def merge(self, other: "_Moments") -> None:
        """Add ``other``'s statistics in place."""
        self.gram += other.gram
        self.cross += other.cross
        self.energy += other.energy
        self.persist += other.persist
        self.windows += other.windows



def _split_runs(runs, single: bool, val_fraction: float):
    """(fit runs, validation runs): the last training seed held out to choose the ridge (the end
    of the only run when there is one); nothing held out for a single ridge value (a refit)."""
    if single:
        return runs, []
    if len(runs) >= 2:
        return runs[:-1], runs[-1:]
    cut = int(round(runs[0].shape[0] * (1 - val_fraction)))
    return [runs[0][:cut]], [runs[0][cut:]]

def _ridge_solve(mo: _Moments, lam: float, work: torch.Tensor | None = None) -> torch.Tensor:
    """``W^T`` ``(n·m, m)`` of the standardised ridge ``(G + λ diag(G)) W^T = X^T Y``.

    The ridge is added to ``G``'s diagonal in place and the diagonal restored afterwards
    (bit for bit), so the only ``(f, f)`` allocation is the Cholesky factor; pass ``work``
    (``(f, f)`` float64) to reuse one across solves.
    """
    g = mo.gram
    dg = torch.diagonal(g)
    d0 = dg.clone()
    out = (work if work is not None else torch.empty_like(g), torch.empty((), dtype=torch.int32))
    try:
        dg += lam * d0.clamp_min(1e-300)
        chol, info = torch.linalg.cholesky_ex(g, out=out)
        if int(info) != 0:  # not positive definite in floating point: add a relative jitter
            dg += 1e-10 * float(dg.mean())
            chol = torch.linalg.cholesky(g, out=out[0])
    finally:
        dg.copy_(d0)
    return torch.cholesky_solve(mo.cross, chol)


def _held_out_error(wt: torch.Tensor, val: _Moments) -> torch.Tensor:
    """Per-mode Σ (y - W x)² on the held-out windows, from their moments alone."""
    return val.energy - 2 * (wt * val.cross).sum(0) + (wt * (val.gram @ wt)).sum(0)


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
    n = _positive_int(history, "history")
    d = _positive_int(delay, "delay")
    ridge = tuple(float(x) for x in ridge)
    if not ridge or any(not (x > 0 and math.isfinite(x)) for x in ridge):
        raise ConfigError("ridge", f"must be a non-empty sequence of finite values > 0, got {ridge}")
    runs = _as_runs(pol)
    m = runs[0].shape[1]
    length = n + d
    single = len(ridge) == 1  # nothing to choose: one solve on every window (a refit), nothing held out
    fit_runs, val_runs = _split_runs(runs, single, val_fraction)
    windows = sum(max(r.shape[0] - length + 1, 0) for r in fit_runs)
    val_windows = sum(max(r.shape[0] - length + 1, 0) for r in val_runs)
    frames = sum(r.shape[0] for r in runs)
    if windows < n * m or (val_windows < 1 and not single):
        raise ConfigError("train_frames", f"{frames} POL frames in {len(runs)} run(s) give {windows} training and "
                          f"{val_windows} held-out windows of {length} frames (history={n} + delay={d}); the fit "
                          f"needs at least history x n_modes = {n * m} training windows and one held-out window: "
                          "record more frames, or lower history")
    fit, val = _Moments(n, m), _Moments(n, m)
    for r in fit_runs:
        fit.add(r, d)
    for r in val_runs:
        val.add(r, d)
    if single:
        best = torch.zeros(m, dtype=torch.long)
    else:
        errors = torch.stack([_held_out_error(_ridge_solve(fit, lam), val) for lam in ridge])  # (n_ridge, m)
        best = errors.argmin(0)
    lam_t = torch.tensor(ridge, dtype=torch.float64)[best]
    total = fit
    total.merge(val)  # the final solve uses every run
    val.gram = val.cross = None  # only its energies are still needed
    wt = torch.zeros((n * m, m), dtype=torch.float64)
    for k in sorted(set(best.tolist())):
        cols = best == k
        wt[:, cols] = _ridge_solve(total, ridge[k])[:, cols]
    if single:  # no frame was held out: the errors are in-sample, over every window
        scored = total
        val_err = _held_out_error(wt, total) / total.windows
    else:
        scored = val
        val_err = errors.gather(0, best[None])[0] / val.windows
    return LinearPredictor(
        weights_T=wt.float().contiguous(), history=n, delay=d, n_modes=m, ridge=lam_t,
        val_error=val_err, val_energy=scored.energy / scored.windows,
        persistence_error=scored.persist / scored.windows, fit_s=time.perf_counter() - t0, n_windows=total.windows,
        info={"ridge_grid": list(ridge), "ridge_counts": [int((best == k).sum()) for k in range(len(ridge))],
              "held_out_windows": 0 if single else scored.windows,
              "held_out": "none (one ridge value: in-sample errors)" if single
              else "last run" if len(runs) >= 2 else "tail of the run"})


def fit_local_predictor(pol, grid: ActuatorGrid, history: int, delay: int, radius: int = 2,
                        ridge=DEFAULT_RIDGE, val_fraction: float = 0.2) -> LinearPredictor:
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
    n = _positive_int(history, "history")
    d = _positive_int(delay, "delay")
    r = _positive_int(radius, "radius", minimum=0)
    ridge = tuple(float(x) for x in ridge)
    if not ridge or any(not (x > 0 and math.isfinite(x)) for x in ridge):
        raise ConfigError("ridge", f"must be a non-empty sequence of finite values > 0, got {ridge}")
    runs = _as_runs(pol)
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
    fit_runs, val_runs = _split_runs(runs, single, val_fraction)
    length = n + d
    frames = sum(max(x.shape[0] - length + 1, 0) for x in fit_runs)
    if frames * grid.n_valid < n * f or (not single and sum(max(x.shape[0] - length + 1, 0) for x in val_runs) < 1):
        raise ConfigError("train_frames", f"too few POL frames for history={n} + delay={d} (at least one window in "
                                          "every training and held-out run)")
    centre = torch.tensor([r * k + r])
    fit, val = _Moments(n, f, centre), _Moments(n, f, centre)
    for x in fit_runs:
        fit.add(patches(x), d)
    for x in val_runs:
        val.add(patches(x), d)
    if single:
        best = 0
    else:
        errors = torch.stack([_held_out_error(_ridge_solve(fit, lam), val) for lam in ridge])[:, 0]
        best = int(errors.argmin())
    fit.merge(val)
    kernel = _ridge_solve(fit, ridge[best])[:, 0]  # (n·k²,)
    scored = fit if single else val
    err = (_held_out_error(kernel[:, None], fit) / fit.windows) if single else errors[best:best + 1] / val.windows
    # the MIMO form: W_j = B (K_j ⋆ M), block j of W^T is (K_j ⋆ M)^T B^T
    kern = kernel.view(n, 1, 1, k, k)
    mimg = grid.to_image(modes.T)[:, None]  # (m, 1, H, W)
    wt = torch.zeros((n * m, m), dtype=torch.float64)
    for j in range(n):
        zm = torch.nn.functional.conv2d(mimg, kern[j], padding=r)[:, 0].flatten(1)[:, idx]  # (K_j ⋆ M)^T (m, n_valid)
        wt[j * m:(j + 1) * m] = zm @ pinv.T
    return LinearPredictor(
        weights_T=wt.float().contiguous(), history=n, delay=d, n_modes=m, ridge=torch.full((m,), ridge[best]),
        val_error=err, val_energy=scored.energy / scored.windows, persistence_error=scored.persist / scored.windows,
        fit_s=time.perf_counter() - t0, n_windows=fit.windows,
        info={"variant": "local", "radius": r, "ridge_grid": list(ridge), "ridge": ridge[best],
              "kernel": kernel.view(n, k, k).float(), "held_out": "none" if single else "last run"
              if len(runs) >= 2 else "tail of the run"})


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
            raise ConfigError("delay", f"predictor predicts {predictor.delay} frames ahead, the plant's delay "
                                       f"(POL estimator) is {pol.delay}")
        self.pol = pol
        self.grid = pol.grid
        b, m, dev, dt = pol.batch, pol.n_modes, pol.device, pol.dtype
        self._modes_T = pol.modes.T.contiguous()  # (m, n_valid)
        self._idx = pol._idx
        self._pred = torch.zeros((b, m), device=dev, dtype=dt)
        self._vvec = torch.zeros((b, self.grid.n_valid), device=dev, dtype=dt)
        self._target = torch.zeros((b, self.grid.n_act ** 2), device=dev, dtype=dt)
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
        x = self._ring[:, self._p: self._p + n].reshape(b, -1)  # oldest first, a view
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
@dataclass
class ModalGains:
    """Per-mode integrator gains from :func:`optimise_modal_gains`.

    Attributes
    ----------
    gains : torch.Tensor
        ``(m,)`` the best gain of each mode.
    grid : torch.Tensor
        ``(n_gains,)`` the gains tried.
    residual : torch.Tensor
        ``(n_gains, m)`` mean squared measured residual per mode (nm²) for each gain.
    single_gain : float
        The best gain common to all modes on the same replay (the single-gain integrator).
    fit_s : float
        Wall time.
    """

    gains: torch.Tensor
    grid: torch.Tensor
    residual: torch.Tensor
    single_gain: float
    fit_s: float


def optimise_modal_gains(pol, delay: int, leak: float = 0.99, gains=DEFAULT_MODAL_GAINS,
                         settle: int = 200) -> ModalGains:
    """Optimise one integrator gain per mode on POL telemetry (Gendron & Léna 1994).

    For a linear sensor the modal closed loop is exactly replayable on the POL
    coefficients: with ``y_t = c_t - z_{t-d}`` (the measured modal residual, noise
    included) and ``z_t = l z_{t-1} + g y_t``, every gain of the grid and every mode run side
    by side (a tensor ``(runs, n_gains, m)``).  The gain of each mode minimises its mean
    ``y²`` after ``settle`` frames, i.e. its residual variance plus the (constant) noise:
    the criterion of Gendron & Léna, evaluated in the time domain instead of from PSDs.

    Parameters
    ----------
    pol : torch.Tensor or sequence
        POL runs ``(runs, frames, m)`` or a list of ``(frames, m)`` (truncated to the shortest).
    delay : int
        The plant's total delay ``d``.
    leak : float
        The loop's leak.
    gains : sequence of float
        Gain grid.
    settle : int
        Frames discarded at the start of each replay.
    """
    t0 = time.perf_counter()
    d = _positive_int(delay, "delay")
    runs = _as_runs(pol)
    t_n = min(r.shape[0] for r in runs)
    if t_n <= settle + 1:
        raise ConfigError("train_frames", f"the shortest POL run has {t_n} frames; the gain replay needs more than "
                          f"settle={settle} + 1")
    c = torch.stack([r[:t_n] for r in runs]).float()  # (R, T, m)
    g = torch.tensor([float(x) for x in gains], dtype=torch.float32)
    if g.numel() == 0 or bool((g <= 0).any()):
        raise ConfigError("modal_gains", f"must be a non-empty sequence of gains > 0, got {tuple(gains)}")
    r_n, m = c.shape[0], c.shape[2]
    z = torch.zeros((d, r_n, g.numel(), m))
    acc = torch.zeros((r_n, g.numel(), m), dtype=torch.float64)
    y = torch.zeros((r_n, g.numel(), m))
    gv = g.view(1, -1, 1)
    l = float(leak)
    for t in range(t_n):
        zd = z[t % d]  # z_{t-d}
        torch.sub(c[:, t, None, :], zd, out=y)
        if t >= settle:
            acc += y.double() ** 2
        prev = z[(t - 1) % d]
        torch.addcmul(prev * l, gv, y, out=zd)  # z_t overwrites z_{t-d}'s slot
    res = acc.sum(0) / (r_n * (t_n - settle))  # (n_gains, m)
    res = torch.where(torch.isfinite(res), res, torch.full_like(res, float("inf")))
    best = res.argmin(0)
    single = float(g[int(res.sum(1).argmin())])
    return ModalGains(gains=g[best].clone(), grid=g, residual=res, single_gain=single, fit_s=time.perf_counter() - t0)


class ModalIntegratorController:
    """Leaky integrator with one gain per KL mode: ``a_t = M diag(g) B o_t``.

    Parameters
    ----------
    grid : ActuatorGrid
        The plant's grid.
    gains : torch.Tensor
        ``(m,)`` per-mode gains (:attr:`ModalGains.gains`); ``m`` = the modes controlled.
    batch : int
        Independent systems.

    Notes
    -----
    One ``(n_valid x n_valid)`` matrix-vector product per frame, into reused buffers.
    """

    def __init__(self, grid: ActuatorGrid, gains: torch.Tensor, batch: int = 1, device="cpu", dtype=torch.float32):
        gains = torch.as_tensor(gains, dtype=torch.float64).flatten()
        modes, pinv = modal_basis(grid, int(gains.numel()))
        self.grid = grid
        self.batch = _positive_int(batch, "batch")
        self.gains = gains
        dev = torch.device(device)
        self._k_T = ((modes * gains) @ pinv).T.contiguous().to(dev, dtype)  # (M diag(g) B)^T
        self._idx = grid.index.to(dev)
        self._vec = torch.zeros((self.batch, grid.n_valid), device=dev, dtype=dtype)
        self._out = torch.zeros((self.batch, grid.n_valid), device=dev, dtype=dtype)
        self._action = torch.zeros((self.batch, grid.n_act ** 2), device=dev, dtype=dtype)

    def reset(self) -> None:
        """Stateless (for symmetry with the other controllers)."""

    def act(self, history) -> torch.Tensor:
        torch.index_select(history.latest_obs.reshape(self.batch, -1), 1, self._idx, out=self._vec)
        torch.mm(self._vec, self._k_T, out=self._out)
        self._action.index_copy_(1, self._idx, self._out)
        return self._action.view((self.batch,) + self.grid.shape)
