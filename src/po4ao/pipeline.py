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
passed.  :func:`check_pipeline` measures this with a small push.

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

import warnings
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from typing import Protocol, runtime_checkable

import torch

from .config import ConfigError, as_int
from .geometry import ActuatorGrid

__all__ = ["Pipeline", "PipelineError", "PipelineReport", "METRIC_KEYS", "check_pipeline", "check_observation",
           "check_metrics", "check_n_modes"]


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
        raise ConfigError("control.n_modes", f"must be between 1 and {available} (the {what} of this plant's grid), "
                                             f"got {n}")
    return n if grid.modes is not None else grid.n_valid


@dataclass(frozen=True)
class PipelineReport:
    """What :func:`check_pipeline` measured.

    Attributes
    ----------
    delay_frames : int or None
        Frames from sending a command to seeing it: the command sent with the ``k``-th
        ``step()`` call is seen by the observation of call ``k + delay_frames - 1``
        (1 = the same call's observation; the embedded simulator's default).  The
        first frame where the response reaches half its final value.
    sign : int or None
        +1: the push came back with the sign of the convention (a wrong sign raises).
    gain : float or None
        Response of the observation to the push, projected on the pushed pattern, in
        units of the push (1.0 = a perfect sensor; < 1 e.g. optical gain).
    correlation : float or None
        Cosine between the response and the ideal ``-push`` (1.0 = nothing leaks into
        other actuators); low values point at misregistration or a wrong mask.
    poke : str or None
        What was pushed (``"KL mode 0"`` or ``"actuator (row, col)"``); None if skipped.
    poke_amplitude : float
        Peak command of the push (normalised units).
    response : tuple of float
        Per-frame response in units of ``gain`` (batch mean): ``response[k - 1]`` for
        the observation of the ``k``-th step with the push held (reproducible plants), or
        per frame after the push-pull switch (non-reproducible plants; the frames
        before the delay then read ``-gain``).
    reproducible : bool
        The plant's ``reproducible`` attribute (True when absent).
    metric_keys : tuple of str
        Keys returned by ``metrics()`` (empty without ``metrics()``).
    n_modes_available : int
        Largest valid ``control.n_modes`` (KL modes, or valid actuators when zonal).
    checks : tuple of str
        Checks that ran.
    skipped : tuple of str
        ``"check: reason"`` for checks that did not run.
    warnings : tuple of str
        Non-fatal findings (also emitted with :func:`warnings.warn`).
    """

    delay_frames: int | None = None
    sign: int | None = None
    gain: float | None = None
    correlation: float | None = None
    poke: str | None = None
    poke_amplitude: float = 0.0
    response: tuple[float, ...] = ()
    reproducible: bool = True
    metric_keys: tuple[str, ...] = ()
    n_modes_available: int = 0
    checks: tuple[str, ...] = ()
    skipped: tuple[str, ...] = ()
    warnings: tuple[str, ...] = field(default=())

    def to_dict(self) -> dict:
        """Plain dict (JSON-serialisable)."""
        d = asdict(self)
        return {k: list(v) if isinstance(v, tuple) else v for k, v in d.items()}

    def __str__(self) -> str:
        lines = ["pipeline OK: " + ", ".join(self.checks)]
        if self.poke is not None:
            lines.append(f"  push of {self.poke} ({self.poke_amplitude:g} peak): delay {self.delay_frames} frame(s), "
                         f"sign OK, gain {self.gain:.3g}, correlation {self.correlation:.3g}")
        lines.append(f"  metrics: {', '.join(self.metric_keys) or 'none'}; "
                     f"control.n_modes <= {self.n_modes_available}; reproducible: {self.reproducible}")
        lines += [f"  skipped {s}" for s in self.skipped]
        lines += [f"  warning: {w}" for w in self.warnings]
        return "\n".join(lines)


def _poke_pattern(grid: ActuatorGrid) -> tuple[torch.Tensor, str]:
    """``(n_act, n_act)`` float64 image with peak |1|: KL mode 0, or the central valid actuator."""
    if grid.modes is not None and grid.modes.shape[1] > 0:
        img = grid.to_image(grid.modes[:, 0].detach().cpu().double())
        name = "KL mode 0"
    else:
        c = (grid.n_act - 1) / 2
        rows, cols = grid.index // grid.n_act, grid.index % grid.n_act
        j = int(torch.argmin((rows - c) ** 2 + (cols - c) ** 2))
        img = torch.zeros(grid.shape, dtype=torch.float64)
        img[rows[j], cols[j]] = 1.0
        name = f"actuator ({int(rows[j])}, {int(cols[j])})"
    peak = float(img.abs().max())
    if peak == 0:
        raise PipelineError("grid.modes[:, 0] is all zero: cannot push KL mode 0")
    return img / peak, name


def check_pipeline(p, n_steps: int = 5, seed: int = 123, *, poke: float | None = 0.05, max_delay: int = 10,
                   min_gain: float = 0.05, cycles: int = 16, soak: int = 200) -> PipelineReport:
    """Validate any pipeline implementation against the contract, and measure it.

    Checks, in order:

    1. ``grid`` (an :class:`ActuatorGrid`, modes ``(n_valid, n_modes)``), ``batch``,
       callable ``reset``/``step``;
    2. observations of ``reset(seed)``, ``reset(None)`` and ``step`` (flat and random
       commands, and a ``soak`` of consecutive steps after one reset): shape, dtype,
       finite, zero outside the mask; ``metrics()`` after each step when the plant has
       one (:func:`check_metrics`);
    3. ``reset(seed)`` is reproducible (same seed and commands, identical observations);
    4. the plant does not keep a reference to the command: the same run with one
       command buffer reused and overwritten after every ``step()`` must give the same
       observations as with fresh tensors;
    5. the push: a small push of KL mode 0 (or of the central actuator when
       ``grid.modes`` is None) held on the DM must come back in the observation with
       the sign of the convention, ``Δo ≈ -gain · push``, after the plant's delay.
       ``Δo`` is the difference to a reference run without the push on the same seed.

    For a plant with ``reproducible = False`` (hardware), checks 3 and 4 are skipped
    (with a warning) and the push is measured against the live disturbance: after a
    settling block at ``+poke``, a ``-poke`` block then ``cycles`` cycles of ``+poke``
    then ``-poke``, each held ``max_delay + 3`` frames; the response is half the
    difference, frame by frame, between each ``+`` block and the mean of the two ``-``
    blocks around it (a linear drift of the disturbance cancels), averaged over
    cycles, and must exceed three standard errors.  Frames before the delay then read
    ``-gain``, the delay is where the response turns positive.

    Parameters
    ----------
    p : Pipeline
        The plant.
    n_steps : int
        Steps of each reproducibility run (the reference check uses at least 8).
    seed : int
        Seed of every run.
    poke : float or None
        Peak command of the push (normalised units); None or 0 skips check 5.
    max_delay : int
        Longest delay (frames) searched for.
    min_gain : float
        Below this |gain| the push counts as "no response".
    cycles : int
        Push-pull cycles for non-reproducible plants.
    soak : int
        Consecutive steps after one reset whose observations are all checked (a NaN
        that appears only after a while); 0 skips it.

    Returns
    -------
    PipelineReport
        Measured delay, sign, gain and what ran.

    Raises
    ------
    PipelineError
        With a message saying what is wrong.
    """
    grid = getattr(p, "grid", None)
    if not isinstance(grid, ActuatorGrid):
        raise PipelineError(f"pipeline.grid must be an ActuatorGrid, got {type(grid).__name__}")
    batch = getattr(p, "batch", None)
    if not isinstance(batch, int) or isinstance(batch, bool) or batch < 1:
        raise PipelineError(f"pipeline.batch must be a positive int, got {batch!r}")
    for name in ("reset", "step"):
        if not callable(getattr(p, name, None)):
            raise PipelineError(f"pipeline has no callable {name}()")
    if grid.modes is not None:
        if grid.modes.ndim != 2 or grid.modes.shape[0] != grid.n_valid:
            raise PipelineError(f"grid.modes has shape {tuple(grid.modes.shape)}, expected (n_valid={grid.n_valid}, n_modes)")
    reproducible = bool(getattr(p, "reproducible", True))
    metrics_fn = getattr(p, "metrics", None)
    has_metrics = callable(metrics_fn)
    checks, skipped, notes = ["grid", "observations"], [], []
    metric_keys: dict[str, None] = {}

    def warn(msg):
        notes.append(msg)
        warnings.warn(msg, stacklevel=3)

    def do_step(cmd, i, what="step()"):
        o = p.step(cmd)
        check_observation(o, grid, batch, f"{what} observation {i + 1}")
        if has_metrics:
            for k in check_metrics(metrics_fn(), batch, f"metrics() after {what} {i + 1}"):
                metric_keys[k] = None
        return o

    def run(seed_, steps, reuse=False, cmd_seed=None):
        gen = torch.Generator().manual_seed(seed_ if cmd_seed is None else cmd_seed)
        o = p.reset(seed_)
        check_observation(o, grid, batch, "reset() observation")
        obs = [o.detach().cpu().clone()]
        mask = grid.mask.to(o.device)
        zero = torch.zeros((batch,) + grid.shape, dtype=o.dtype, device=o.device)
        buf = torch.zeros_like(zero)
        for i in range(steps):
            if i % 2 == 0:
                cmd = zero
            else:
                cmd = 0.01 * torch.randn((batch,) + grid.shape, generator=gen).to(o.device, o.dtype)
                cmd = cmd * mask
            if reuse:  # one buffer, overwritten after every step: exposes a plant that keeps a reference
                buf.copy_(cmd)
                o = do_step(buf, i)
                buf.mul_(-7.0).add_(0.0137 * mask)
            else:
                kept = cmd.clone()
                o = do_step(cmd, i)
                if not torch.equal(cmd, kept) and not any("in place" in n for n in notes):
                    warn("step() modified the command tensor in place; the contract says it must not")
            obs.append(o.detach().cpu().clone())
        return torch.stack(obs)

    try:
        with torch.no_grad():
            a = run(seed, n_steps)
            if soak > 0:
                run(seed, int(soak))
            if has_metrics:
                checks.append("metrics")
            if reproducible:
                b = run(seed, n_steps)
                if not torch.equal(a, b):
                    diff = float((a - b).abs().max())
                    raise PipelineError(f"reset({seed}) is not reproducible: two runs differ by up to {diff:.3g}")
                checks.append("reproducible")
                c = run(seed + 1, n_steps, cmd_seed=seed)  # same commands, another plant seed
                if torch.equal(a, c):
                    warn(f"reset({seed}) and reset({seed + 1}) give identical observations: if the plant has "
                         "turbulence or noise, reset ignores its seed, and 'unseen seeds' would be the same "
                         "turbulence")
                n_alias = max(n_steps, 8)
                fresh = a if n_alias == n_steps else run(seed, n_alias)
                reused = run(seed, n_alias, reuse=True)
                if not torch.equal(fresh, reused):
                    k = int((fresh != reused).flatten(1).any(1).nonzero()[0])
                    raise PipelineError(
                        "step() keeps a reference to the command tensor instead of a copy: overwriting the caller's "
                        f"tensor after step() changed observation {k} (a delay ring must store command.clone() or "
                        "command.numpy().copy() — command.numpy() alone is a view)")
                checks.append("command copy")
            else:
                for what in ("reproducible", "command copy"):
                    skipped.append(f"{what}: the plant declares reproducible = False")
                warn("reproducible = False: skipped the reproducibility and command-copy checks (they need replay)")

            try:
                o_none = p.reset(None)
            except Exception as e:
                raise PipelineError(f"reset(None) raised {type(e).__name__}: {e}; by the contract reset(None) means "
                                    "'no seed requested', the plant picks its own seed or state") from e
            check_observation(o_none, grid, batch, "reset(None) observation")

            res = dict(delay_frames=None, sign=None, gain=None, correlation=None, poke=None, response=())
            if poke:
                res = _measure_push(p, grid, batch, seed, float(poke), int(max_delay), float(min_gain), int(cycles),
                                    reproducible, do_step)
                checks.append("push")
            else:
                skipped.append("push: poke=None")
    except PipelineError:
        raise
    except Exception as e:  # the plant itself failed: say so, with what it raised
        raise PipelineError(f"the plant raised {type(e).__name__} during check_pipeline: {e}") from e

    return PipelineReport(poke_amplitude=float(poke or 0.0), reproducible=reproducible,
                          metric_keys=tuple(metric_keys), n_modes_available=grid.n_modes_available,
                          checks=tuple(checks), skipped=tuple(skipped), warnings=tuple(notes), **res)


def _measure_push(p, grid, batch, seed, poke, max_delay, min_gain, cycles, reproducible, do_step) -> dict:
    """Check 5 of :func:`check_pipeline`; returns the report fields of the push."""
    pattern, name = _poke_pattern(grid)
    length = max_delay + 3  # frames per block: the last 3 are past any delay searched for
    norm = float((pattern * pattern).sum())

    def project(o):  # (batch,) coefficient of the observation on the pattern, in push units
        return (o.detach().cpu().double() * pattern).sum((-2, -1)) / (poke * norm)

    def hold(level, frames, dtype, device, label):
        img = (level * poke * pattern).to(device, dtype)
        out = []
        for i in range(frames):
            out.append(do_step(img.expand((batch,) + grid.shape).clone(), i, label).detach().cpu().double())
        return torch.stack(out)  # (frames, batch, n_act, n_act)

    o0 = p.reset(seed)
    dt, dev = o0.dtype, o0.device
    if reproducible:
        ref = hold(0.0, length, dt, dev, "reference step()")
        p.reset(seed)
        pushed = hold(1.0, length, dt, dev, "pushed step()")
        delta = pushed - ref  # (frames, batch, n, n)
        d = -torch.stack([project(x) for x in delta])  # (frames, batch): +gain once the push is seen
        steady = d[-3:].mean(0)  # (batch,)
        noise = torch.zeros_like(steady)
        late = delta[-3:].mean(0)
    else:
        hold(1.0, length, dt, dev, "settling step()")
        minus = [hold(-1.0, length, dt, dev, "pulled step()")]
        plus = []
        for _ in range(cycles):
            plus.append(hold(1.0, length, dt, dev, "pushed step()"))
            minus.append(hold(-1.0, length, dt, dev, "pulled step()"))
        # each + block against the mean of the - blocks around it: a linear drift of the disturbance cancels
        m = torch.stack(minus)
        half = (torch.stack(plus) - (m[:-1] + m[1:]) / 2) / 2  # (cycles, frames, batch, n, n)
        per = -torch.stack([torch.stack([project(x) for x in c]) for c in half])  # (cycles, frames, batch)
        d = per.mean(0)
        # fit a step -gain -> +gain at frame D to every frame: |gain_D| is largest at the true delay
        ks = torch.arange(1, length + 1, dtype=torch.float64)
        steps = (ks[None, :] >= ks[:, None]).double() * 2 - 1  # (D, frames): -1 before frame D, +1 from it
        fits = torch.einsum("dk,ckb->dcb", steps, per) / length  # (D, cycles, batch)
        best = int(fits.mean((1, 2)).abs().argmax())
        steady = fits[best].mean(0)
        noise = fits[best].std(0) / cycles ** 0.5 if cycles > 1 else torch.zeros_like(steady)
        late = torch.einsum("k,ckbij->bij", steps[best], half) / (cycles * length)

    gain_b = steady  # (batch,)
    where = f"a push of {name} by {poke:g} (peak, normalised units)"
    weak = (gain_b.abs() < min_gain) | (gain_b.abs() <= 3 * noise)
    if bool(weak.any()):
        b = int(weak.nonzero()[0])
        raise PipelineError(
            f"no response to {where} within {max_delay} frames: observation moved by "
            f"{float(-gain_b[b]) + 0.0:+.3g}·push on system {b} (|gain| < {min_gain:g}{' or < 3 standard errors' if not reproducible else ''}); "
            "does step() apply the command to the DM, and does the observation see the DM?"
            + ("" if reproducible else " (live disturbance: raise poke= or cycles=, or stop the turbulence)"))
    if bool((gain_b < 0).any()):
        b = int((gain_b < 0).nonzero()[0])
        raise PipelineError(
            f"observation sign is inverted: {where} moved the observation by {float(-gain_b[b]):+.3g}·push on "
            f"system {b}; by the convention of po4ao.pipeline o_t is the command change that cancels the residual, "
            "so pushing the DM by +δ·m must move the observation by -δ·m (negate the plant's observation)")
    dm = d.mean(1)
    if reproducible:  # 0 before the delay, gain after it: the first frame at half the final value
        g = float(dm[-3:].mean())
        seen = dm >= 0.5 * g
        k = int(seen.nonzero()[0]) + 1 if bool(seen.any()) else None
    else:
        g, k = float(gain_b.mean()), best + 1
    if k is None or k > max_delay:
        raise PipelineError(f"no response to {where} within max_delay={max_delay} frames (it first reaches half its "
                            f"final value at frame {k}); raise max_delay if the plant's delay is longer")
    ideal = -pattern
    corr = (late * ideal).sum((-2, -1)) / (late.flatten(-2).norm(dim=-1) * ideal.norm()).clamp_min(1e-300)
    return dict(delay_frames=k, sign=1, gain=g, correlation=float(corr.mean()), poke=name,
                response=tuple(float(x) / g for x in dm))
