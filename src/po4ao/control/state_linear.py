"""The best linear controller in PO4AO's own state, fitted on replay data (issue 11).

PO4AO's policy sees only the state ``s_t = (o_{t-k} .. o_t, a_{t-k} .. a_{t-1})`` (no DM
command, no delay).  This module fits the linear map from that state to the action that
minimises ``E‖o_{t+d}‖²``, from the loop's own telemetry, and writes it as one dense
matrix on the modal coefficients of the ``2k + 1`` state channels: the policy's
``nn.linear_path`` (:class:`po4ao.learning.models.Policy`) and :class:`StateLinearController`
run it.

**The target.**  With the loop's convention (``o_t`` is the command change that cancels the
residual, ``v_t = l v_{t-1} + a_t``, ``o_{t+d} = w_{t+d} - v_t`` + noise), the action that
would have zeroed ``o_{t+d}`` is ``a*_t = a_t + o_{t+d}``: exact, whatever controller
produced the data and whatever the leak (``v_t - a_t = l v_{t-1}`` does not depend on
``a_t``).

**The form.**  A plain regression of ``a*_t`` on the state is ill-posed in closed loop:
under an integrator, ``a_{t-j} ≈ g o_{t-j}``, and the weights it finds split the two
arbitrarily and close an unstable loop (tried: ghost-like +1 diverged within 300 frames).
We fit instead the structured law

``a_t = o_t - Σ_{j=1}^{d-1} a_{t-j} + Σ_{h<H} K_h Δ_{t-H+1+h}``,  ``Δ_s = o_s - o_{s-1} + a_{s-d}``,

with ``H = k - d + 1``.  The first two terms would cancel ``o_{t+d}`` if the disturbance
stopped changing (they move the command by what is left after the commands already in
flight land); ``Δ_s`` is the disturbance's increment ``w_s - w_{s-1}`` up to the leak's
``(1 - l) v_{s-d-1}``, so the ``K_h`` (ridge, chosen per mode on held-out episodes)
predict the increment ``w_{t+d} - w_t`` from the past ones: a pseudo-open-loop predictor
whose features barely depend on the controller, hence a closed loop that stays stable.

**The delay** ``d`` is identified from the same data (:func:`identify_delay_from_data`):
the response of ``o_{t+1} - o_t`` to the past actions is ``-1`` at lag ``d - 1`` and ``0``
elsewhere.  PO4AO keeps needing no delay given.

**Levels** (``levels = N > 0``).  The ``Δ_s`` carry the disturbance's increments only; its
*level* ``w_s`` is what the MIMO predictor (:mod:`po4ao.control.linear`) also sees, and
for a stationary disturbance it predicts the next increment too (the levels' mean
reversion).  The level is the pseudo-open-loop measurement ``p_s = o_s + v_{s-d}``, which
needs the DM command: with ``levels`` the law adds ``Σ_{i<N} L_i p_{t-N+1+i}`` (the most
recent ``N`` frames, ``N <= k - d + 2``), and since the loop's command obeys
``v_s = l v_{s-1} + a_s``, every ``v_{s-d}`` is ``v_{t-1}`` and the state's actions
rolled back: the law stays one dense matrix, on the state's coefficients and those of
``v_{t-1}`` (one extra block).  Exact up to the command's clipping at full stroke.

Everything is in the first ``m`` KL modes (coefficients ``B x``, ``B = M^†``; the action
``M u``).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import torch

from ..config import ConfigError
from .lagged_moments import _Dense, _Lagged, _restore_triangle, _solve_in_place  # noqa: F401 (tests import them here)
from .ridge import DEFAULT_RIDGE

RIDGE_STOP_RTOL = 1e-6
"""Relative held-out gain below which a smaller ridge counts as no gain (the descent stops):
modes whose error is flat in ``λ`` (no signal to fit) otherwise keep the descent going."""

__all__ = [
    "RIDGE_STOP_RTOL",
    "StateLinearFit",
    "modal_runs",
    "identify_delay_from_data",
    "fit_state_linear",
    "StateLinearController",
]


@dataclass
class StateLinearFit:
    """A fitted state-space linear controller.

    Attributes
    ----------
    weight : torch.Tensor
        ``((2k+1)·m, m)`` float32 (``((2k+2)·m, m)`` with ``levels``): row ``c·m + i`` is
        mode ``i`` of state channel ``c`` (the :class:`~po4ao.control.state.StateLayout`
        order; with ``levels``, channel ``2k+1`` is the DM command ``v_{t-1}``), column ``j``
        the action's mode ``j``: ``u = C_flat @ weight``, ``a_t = M u``.
    k, delay, n_modes : int
        History of the state, the delay identified (or given), modes ``m``.
    ridge : torch.Tensor
        ``(m,)`` relative ridge chosen per action mode.
    val_error, val_energy, base_error : torch.Tensor
        ``(m,)`` held-out mean squares per mode (command units²): the fitted law's error on
        ``a*_t``, the energy of ``a*_t``, and the error of the law without the predictor
        (``K = 0``).
    fit_s : float
        Wall time of the fit.
    n_windows : int
        Windows of the final solve.
    levels : int
        POL levels in the law (0: increments only).
    leak : float
        The loop's leak the level terms assume (unused without levels).
    """

    weight: torch.Tensor
    k: int
    delay: int
    n_modes: int
    ridge: torch.Tensor
    val_error: torch.Tensor
    val_energy: torch.Tensor
    base_error: torch.Tensor
    fit_s: float
    n_windows: int
    info: dict = field(default_factory=dict)
    levels: int = 0
    leak: float = 1.0


def modal_runs(
    buffers, pinv: torch.Tensor, mask: torch.Tensor, first_episode=None
) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """The complete episodes of replay buffers as modal runs.

    Parameters
    ----------
    buffers : sequence of :class:`~po4ao.learning.replay.EpisodeBuffer`
    pinv : ``(m, n_valid)`` analysis matrix ``B``.
    mask : ``(H, W)`` valid actuators.
    first_episode : sequence of int or None, optional
        Per buffer, the first episode number (:meth:`EpisodeBuffer.episode_index`) to use;
        older episodes are left out (None: all).

    Returns
    -------
    list of (obs, act) or (obs, act, cmd)
        ``(L + 1, m)`` coefficients of ``o_0 .. o_L`` and ``(L, m)`` of ``a_0 .. a_{L-1}``
        (float64), one pair per complete episode, oldest episode first; with buffers that
        record the DM command, also ``(L + 1, m)`` of ``v_{-1} .. v_{L-1}`` (row ``i``: the
        command the loop held when it computed ``a_i``).
    """
    b = pinv.detach().cpu().double()
    flat = mask.flatten().bool()
    runs = []
    for i, buf in enumerate(buffers):
        slots = [int(s) for s in torch.nonzero(buf.complete).squeeze(1)]
        first = None if first_episode is None else first_episode[i]
        if first is not None:
            slots = [s for s in slots if buf.episode_index(s) >= first]
        # oldest first: slot order of the ring from the next write position
        start = int(buf.count) % buf.capacity
        slots.sort(key=lambda s: (s - start) % buf.capacity)
        for s in slots:
            n = int(buf.lengths[s])
            o = buf.obs[s, : n + 1].reshape(n + 1, -1)[:, flat].double() @ b.T
            a = buf.act[s, :n].reshape(n, -1)[:, flat].double() @ b.T
            if getattr(buf, "cmd", None) is not None:
                runs.append((o, a, buf.cmd[s, : n + 1].reshape(n + 1, -1)[:, flat].double() @ b.T))
            else:
                runs.append((o, a))
    return runs


def identify_delay_from_data(runs, max_delay: int = 8) -> int:
    """The loop's total delay ``d`` from closed-loop telemetry.

    ``o_{t+1} - o_t`` is regressed on ``a_t .. a_{t-J+1}`` and, as controls,
    ``o_t .. o_{t-J+1}`` (``J = max_delay``; one scalar coefficient per regressor, pooled
    over modes and frames).  The plant gives a coefficient near ``-1`` at action lag
    ``d - 1`` (the command sent after ``o_{t-d+1}`` lands).  Without the observations as
    controls the feedback biases the answer: on ``tiny`` at 1 frame of delay an
    integrator's own actions gave ``-0.35`` at lag 0; with them ``-0.89`` (and ``-0.88`` at
    the right lag for 2 and 3 frames, every other lag above ``-0.3``).  The policy's
    trainer uses the delay the plant reports where there is one and this where not.

    Parameters
    ----------
    runs : list of (obs, act)
        :func:`modal_runs`.
    max_delay : int
        Largest delay considered.

    Returns
    -------
    int
        ``d = 1 + argmin`` of the action coefficients.

    Raises
    ------
    po4ao.config.ConfigError
        (key ``delay``) if no action coefficient is below ``-0.5`` (too little data, an
        open loop, or a plant that does not respond to the command).
    """
    J = int(max_delay)
    xtx = torch.zeros((2 * J, 2 * J), dtype=torch.float64)
    xty = torch.zeros(2 * J, dtype=torch.float64)
    for o, a, *_ in runs:
        n = a.shape[0]
        if n <= J:
            continue
        dy = o[J : n + 1] - o[J - 1 : n]  # o_{t+1} - o_t for t = J-1 .. n-1: (n - J + 1, m)
        lags = torch.stack([a[J - 1 - j : n - j] for j in range(J)] + [o[J - 1 - j : n - j] for j in range(J)])
        flat = lags.reshape(2 * J, -1)
        xtx += flat @ flat.T
        xty += flat @ dy.reshape(-1)
    if float(torch.diagonal(xtx).min()) <= 0:
        raise ConfigError(
            "delay",
            f"no telemetry to identify the delay from (episodes longer than {J} frames "
            "with non-zero actions are needed)",
        )
    beta = torch.linalg.lstsq(xtx, xty[:, None]).solution[:J, 0]
    j = int(beta.argmin())
    if float(beta[j]) > -0.5:
        raise ConfigError(
            "delay",
            "the delay could not be identified from the telemetry: the response of "
            f"o_(t+1) - o_t to a_(t-j), j = 0..{J - 1}, is {[round(float(x), 3) for x in beta]}"
            " with no lag near -1; give the plant's delay",
        )
    return j + 1


def _features(
    o: torch.Tensor, a: torch.Tensor, k: int, d: int, v: torch.Tensor | None = None, levels: int = 0
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Windows of one run: features ``(N, (H + levels)·m)``, predictor target ``(N, m)``, full target ``a*`` ``(N, m)``.

    Window ``t = k .. L - d`` (``L`` actions): ``Δ_s`` for ``s = t-H+1 .. t`` oldest first,
    then (``levels = N``) ``p_s = o_s + v_{s-d}`` for ``s = t-N+1 .. t`` (``v``: the run's
    commands, row ``i`` = ``v_{i-1}``); ``y_t = a*_t - base_t`` with
    ``base_t = o_t - Σ_{j=1}^{d-1} a_{t-j}``.
    """
    L, m = a.shape
    h = k - d + 1
    last = L - d
    if last < k:
        f = (h + levels) * m
        return o.new_zeros((0, f)), o.new_zeros((0, m)), o.new_zeros((0, m))
    delta = o[d : L + 1] - o[d - 1 : L] + a[0 : L - d + 1]  # Δ_s for s = d .. L
    # windows t = k .. last use Δ_{t-h+1 .. t}: rows t-h+1-d .. t-d of delta
    x = delta[: last - d + 1].unfold(0, h, 1).transpose(1, 2).reshape(-1, h * m)
    if levels:
        pol = o[d - 1 : L + 1] + v[: L - d + 2]  # p_s for s = d-1 .. L (row s-d+1)
        # windows t = k .. last use p_{t-N+1 .. t}: rows t-N+2-d .. t-d+1
        xp = pol[k - levels + 2 - d : last - d + 2].unfold(0, levels, 1).transpose(1, 2).reshape(-1, levels * m)
        x = torch.cat([x, xp], dim=1)
    y, star = _targets(o, a, k, d)
    return x, y, star


def _targets(o: torch.Tensor, a: torch.Tensor, k: int, d: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Per window ``t = k .. L - d``: the predictor's target ``a*_t - base_t`` and ``a*_t``, ``(N, m)`` each."""
    t = torch.arange(k, max(k, a.shape[0] - d + 1))
    base = o[t].clone()
    for j in range(1, d):
        base -= a[t - j]
    star = a[t] + o[t + d]
    return star - base, star


def _layout(k: int, d: int, levels: int = 0) -> list[tuple[int, int]]:
    """Feature block ``c`` of window ``w`` is ``series[i][o + w]`` for ``(i, o) = layout[c]``
    (:func:`_channels`'s series; the block order of :func:`_features`)."""
    return [(0, i) for i in range(k - d + 1)] + [(1, k - levels + 2 - d + i) for i in range(levels)]


def _channels(
    o: torch.Tensor, a: torch.Tensor, k: int, d: int, v: torch.Tensor | None = None, levels: int = 0
) -> tuple[list[torch.Tensor], int]:
    """The windows of :func:`_features` as lagged copies of (:func:`_layout`) the series
    ``Δ_s`` for ``s = d .. L`` and, with ``levels``, ``p_s`` for ``s = d-1 .. L`` (each
    ``(rows, m)``), without forming them.  Returns the series and the number of windows.
    """
    L = a.shape[0]
    series = [o[d : L + 1] - o[d - 1 : L] + a[0 : L - d + 1]]
    if levels:
        series.append(o[d - 1 : L + 1] + v[: L - d + 2])
    return series, max(L - d - k + 1, 0)


def _dense_weight(kh: torch.Tensor, k: int, d: int, m: int, levels: int = 0, leak: float = 1.0) -> torch.Tensor:
    """The structured law as one ``((2k+1)·m, m)`` matrix on the state's modal coefficients
    (``((2k+2)·m, m)`` with ``levels``: the last block acts on ``v_{t-1}``)."""
    h = k - d + 1
    w = torch.zeros((2 * k + 1 + (1 if levels else 0), m, m), dtype=torch.float64)
    blocks = kh[: h * m].reshape(h, m, m)
    eye = torch.eye(m, dtype=torch.float64)
    for i in range(h):  # Δ_s = o_s - o_{s-1} + a_{s-d}: channels d+i, d+i-1, k+1+i
        w[d + i] += blocks[i]
        w[d + i - 1] -= blocks[i]
        w[k + 1 + i] += blocks[i]
    w[k] += eye  # o_t
    for j in range(1, d):
        w[2 * k + 1 - j] -= eye  # a_{t-j}
    if levels:
        lb = kh[h * m :].reshape(levels, m, m)
        for i in range(levels):  # p_s = o_s + v_q, q = s - d, s = t-N+1+i (times relative to t = 0)
            s_, q = i + 1 - levels, i + 1 - levels - d
            w[k + s_] += lb[i]
            # v_q = l^-(t-1-q) v_{t-1} - Σ_{j=q+1}^{t-1} l^(q-j) a_j
            w[2 * k + 1] += leak ** -(-1 - q) * lb[i]
            for j in range(q + 1, 0):
                w[j + 2 * k + 1] -= leak ** (q - j) * lb[i]
    return w.reshape(-1, m)


def fit_state_linear(
    runs,
    k: int,
    delay: int | None = None,
    ridge=DEFAULT_RIDGE,
    val_every: int = 5,
    max_delay: int = 8,
    levels: int = 0,
    leak: float = 0.99,
    full_grid: bool = False,
    consume: bool = False,
) -> StateLinearFit:
    """Fit the structured state-space law of the module docstring on modal runs.

    Parameters
    ----------
    runs : list of (obs, act)
        :func:`modal_runs` (episodes of ``L`` frames; windows never cross an episode).
    k : int
        The state's history length (the policy's ``mdp.n_history``).
    delay : int, optional
        The loop's total delay; None identifies it from ``runs``.
    ridge : sequence of float
        Relative ridge grid (``λ`` times each feature's own energy, > 0), chosen per action
        mode on the held-out episodes.  Tried from the largest down, stopping at the first
        value that improves no mode's error by more than :data:`RIDGE_STOP_RTOL` (each value
        is one float64 Cholesky of the ``(H + N) m``-feature system, the fit's main cost):
        wherever a mode's held-out error is unimodal in ``λ``, the whole grid's choice or one
        within that tolerance of its error.
    val_every : int
        Every ``val_every``-th episode is held out to choose the ridge (the final solve uses all).
    max_delay : int
        Largest delay :func:`identify_delay_from_data` considers.
    levels : int
        POL levels ``N`` in the law (module docstring); ``0 <= N <= k - d + 2``.  Needs
        runs with commands.
    leak : float
        The loop's leak (``integrator.leak``), for the levels' command roll-back.
    full_grid : bool
        Try every ridge value (no early stop).
    consume : bool
        Release each run's tensors once its lagged series are built: a list ``runs`` is emptied
        (the caller keeps nothing it passed).  The fit's peak memory is then lower by the runs'
        own size (``3 (L + 1) m`` float64 per episode: ~0.2 GB for 60 episodes at ghost-like's
        300 modes); the result is the same.

    Returns
    -------
    StateLinearFit

    Raises
    ------
    po4ao.config.ConfigError
        ``delay`` not in ``1..k`` (key ``delay``), an unidentifiable delay, fewer training
        windows than features ``(k - d + 1 + N)·m`` (key ``train_frames``), ``levels`` out of
        range or runs without commands (key ``nn.linear_path_levels``), an empty or
        non-positive ridge grid (key ``ridge``).
    """
    t0 = time.perf_counter()
    given, runs = runs, list(runs)
    if consume and isinstance(given, list):
        given.clear()  # from here on only this function holds the runs
    n_runs = len(runs)
    if not runs:
        raise ConfigError("train_frames", "no complete episode to fit the state-space linear controller on")
    d = identify_delay_from_data(runs, max_delay) if delay is None else int(delay)
    if not 1 <= d <= k:
        raise ConfigError("delay", f"the state-space law needs 1 <= delay <= k = {k}, got {d}")
    m = runs[0][1].shape[1]
    h = k - d + 1
    levels = int(levels)
    if not 0 <= levels <= k - d + 2:
        raise ConfigError(
            "nn.linear_path_levels", f"must be in 0..k - d + 2 = {k - d + 2} (k = {k}, delay {d}), got {levels}"
        )
    if levels and any(len(r) < 3 for r in runs):
        raise ConfigError(
            "nn.linear_path_levels",
            "the POL levels need the DM commands: runs from buffers that record them (EpisodeBuffer(commands=True))",
        )
    f = (h + levels) * m
    # the held-out episodes keep their windows (no Gram matrix of their own: their errors are computed from
    # them, and their moments are added into the fit's for the final solve)
    fit, held = _Lagged(_layout(k, d, levels), m), _Lagged(_layout(k, d, levels), m, gram=False)
    for i in range(n_runs):
        o, a, *v = runs[i]
        if consume:
            runs[i] = None  # its series and targets are new tensors: the run itself goes
        series, nw = _channels(o, a, k, d, v[0] if levels else None, levels)
        (held if i % val_every == val_every - 1 else fit).add(series, nw, *_targets(o, a, k, d))
        del o, a, v
    fit, val = fit.dense(), held.moments
    _restore_triangle(fit.gram, torch.diagonal(fit.gram).clone())  # exactly symmetric (GEMM rounding aside)
    if fit.windows < f or val.windows < 1:
        raise ConfigError(
            "train_frames",
            f"{n_runs} episode(s) give {fit.windows} training and {val.windows} "
            f"held-out windows; the fit needs at least (k - d + 1 + levels) x m = {f} "
            f"training windows (k = {k}, d = {d}, levels = {levels}, m = {m}) and one "
            "held-out episode",
        )
    ridge = tuple(sorted(float(x) for x in ridge))
    if not ridge or ridge[0] <= 0:
        raise ConfigError("ridge", f"the ridge grid must be non-empty and positive, got {list(ridge)}")
    errors = torch.full((len(ridge), m), float("inf"), dtype=torch.float64)  # (n_ridge, m); inf: not tried
    for j in reversed(range(len(ridge))):  # largest first: the cheap end of the trade-off
        errors[j] = held.held_out_error(_solve_in_place(fit, ridge[j]))
        if not full_grid and j < len(ridge) - 1:
            prev = errors[j + 1 :].min(0).values
            if not bool((errors[j] < prev * (1 - RIDGE_STOP_RTOL)).any()):
                break  # no mode gained from less ridge: every mode is past its optimum (unimodal in λ)
    tried = int(torch.isfinite(errors[:, 0]).sum())
    best = errors.argmin(0)
    nv, val_star, val_energy = val.windows, val.star.clone(), val.energy.clone()
    held.dense(into=fit)  # the final solve uses every episode; peak memory stays one (f, f) float64 array
    del held
    kh = torch.zeros((f, m), dtype=torch.float64)
    for j in sorted(set(best.tolist())):
        cols = best == j
        kh[:, cols] = _solve_in_place(fit, ridge[j])[:, cols]
    return StateLinearFit(
        weight=_dense_weight(kh, k, d, m, levels, leak).float().contiguous(),
        k=int(k),
        delay=d,
        n_modes=m,
        ridge=torch.tensor(ridge, dtype=torch.float64)[best],
        val_error=errors.gather(0, best[None])[0] / nv,
        val_energy=val_star / nv,
        base_error=val_energy / nv,  # with K = 0 the error is y itself
        fit_s=time.perf_counter() - t0,
        n_windows=fit.windows,
        info={
            "episodes": n_runs,
            "held_out_windows": nv,
            "ridge_grid": list(ridge),
            "ridge_tried": tried,
            "ridge_counts": [int((best == j).sum()) for j in range(len(ridge))],
        },
        levels=levels,
        leak=float(leak),
    )


class StateLinearController:
    """Run a :class:`StateLinearFit` as a controller: ``a_t = M (C(s_t) @ W)``.

    Parameters
    ----------
    fit : StateLinearFit
    modes : ``(n_valid, m)`` the controlled modes ``M`` (command vectors).
    mask : ``(H, W)`` valid actuators.

    Notes
    -----
    The loop's history must have the fit's ``k`` (``ControlLoop(plant, k=fit.k)``), and with
    levels the loop's leak the fit assumed; levels read the DM command the loop attaches to
    the history (``history.command``).
    """

    def __init__(self, fit: StateLinearFit, modes: torch.Tensor, mask: torch.Tensor):
        self.fit = fit
        self._idx = torch.nonzero(mask.flatten()).squeeze(1)
        self._pinv_T = torch.linalg.pinv(modes.double()).T.float().contiguous()  # (n_valid, m)
        self._modes_T = modes.T.float().contiguous()
        self._w = fit.weight
        self._out = None

    def act(self, history) -> torch.Tensor:
        s = history.state()  # (B, 2k+1, H, W)
        if s.shape[1] != 2 * self.fit.k + 1:
            raise ConfigError("k", f"the loop's history has {(s.shape[1] - 1) // 2} frames, the fit {self.fit.k}")
        b = s.shape[0]
        if self.fit.levels:
            if history.command is None:
                raise ConfigError(
                    "levels", "the fit uses POL levels: the history needs the DM command (run it in a ControlLoop)"
                )
            s = torch.cat([s, history.command.unsqueeze(1)], dim=1)
        c = s.flatten(2).index_select(2, self._idx) @ self._pinv_T  # (B, 2k+1(+1), m)
        u = (c.reshape(b, -1) @ self._w) @ self._modes_T  # (B, n_valid)
        if self._out is None or self._out.shape[0] != b:
            self._out = s.new_zeros((b, s.shape[2] * s.shape[3]))
        self._out.index_copy_(1, self._idx, u)
        return self._out.view(b, s.shape[2], s.shape[3])
