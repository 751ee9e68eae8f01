"""The pipeline contract's validator: :func:`check_pipeline` measures a plant against :mod:`po4ao.pipeline`.

Shapes, dtypes, finiteness, reproducibility, the command's ownership, the sign, delay and
gain of the DM's response to a small push, and the DM's orientation (a pseudo-random probe:
transposed, flipped, rotated or shifted by one actuator), on any plant: the embedded
simulator, OOPAO, a real RTC over shared memory or a user's model.
"""

from __future__ import annotations

import warnings
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field

import torch

from .geometry import ActuatorGrid
from .pipeline import (
    INVERSE_ORIENTATION,
    MIN_ORIENTATION_COSINE,
    ORIENTATION_WORDS,
    ORIENTATIONS,
    PipelineError,
    RegistrationError,
    apply_orientation,
    check_metrics,
    check_observation,
)

__all__ = ["PipelineReport", "check_pipeline"]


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
    orientation : str or None
        What the orientation probe found: ``"ok"``; one of :data:`ORIENTATIONS` (then
        :func:`check_pipeline` raises :class:`RegistrationError`, whose ``report`` has
        it); ``"no response"`` (neither the push nor the probe came back: raised too);
        ``"undetermined"`` (the push came back, the probe did not decide: a warning);
        None when the probe did not run.
    orientation_scores : dict of str to float
        Cosine between the probe's response and the probe as each orientation of
        :data:`ORIENTATIONS` would apply it (1 = that orientation explains the
        response exactly; a sign inversion gives -1); empty when the probe did not run.
    probe : str or None
        What the orientation probe pushed.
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
    orientation: str | None = None
    orientation_scores: dict[str, float] = field(default_factory=dict)
    probe: str | None = None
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
            lines.append(
                f"  push of {self.poke} ({self.poke_amplitude:g} peak): delay {self.delay_frames} frame(s), "
                f"sign OK, gain {self.gain:.3g}, correlation {self.correlation:.3g}"
            )
        if self.orientation is not None:
            lines.append(
                f"  orientation {self.orientation} (probe of {self.probe}): {_score_text(self.orientation_scores)}"
            )
        lines.append(
            f"  metrics: {', '.join(self.metric_keys) or 'none'}; "
            f"control.n_modes <= {self.n_modes_available}; reproducible: {self.reproducible}"
        )
        lines += [f"  skipped {s}" for s in self.skipped]
        lines += [f"  warning: {w}" for w in self.warnings]
        return "\n".join(lines)


def _score_text(scores: Mapping[str, float], n: int = 3) -> str:
    """``"ok 0.98, shift +1 x 0.31, ..."``: the ``n`` orientations that explain the probe best."""
    best = sorted(scores, key=lambda k: -abs(scores[k]))[:n]
    return ", ".join(f"{k} {scores[k]:.2f}" for k in best) if best else "no scores"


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


def check_pipeline(
    p,
    n_steps: int = 5,
    seed: int = 123,
    *,
    poke: float | None = 0.05,
    max_delay: int = 10,
    min_gain: float = 0.05,
    cycles: int = 16,
    soak: int = 200,
    orientation: bool = True,
) -> PipelineReport:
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
       ``Δo`` is the difference to a reference run without the push on the same seed;
    6. the orientation probe: ``±poke`` with a fixed pseudo-random sign on every valid
       actuator (corners and off-diagonal ones included), held like the push; its
       response is compared with the probe as a transposed, flipped (x or y), rotated
       (90/180/270°) or one-actuator-shifted (±x, ±y) DM would apply it
       (:data:`ORIENTATIONS`).  A DM that is any of these raises
       :class:`RegistrationError` naming it (``report.orientation``); a DM that answers
       neither the push nor the probe raises it with ``"no response"``.  A single
       central actuator or KL mode cannot tell these apart: a transposed DM passes it,
       and a flipped or shifted one looks like no response.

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
    orientation : bool
        Run the orientation probe (check 6; one more run of ``max_delay + 3`` frames, or
        as many push-pull cycles again on a non-reproducible plant).  It needs the push:
        with ``poke`` None it does not run either.

    Returns
    -------
    PipelineReport
        Measured delay, sign, gain and what ran.

    Raises
    ------
    PipelineError
        With a message saying what is wrong.
    RegistrationError
        (a PipelineError) The DM is transposed, flipped, rotated or shifted, or answers
        neither the push nor the probe; ``.orientation`` names it, ``.report`` has what
        was measured.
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
            raise PipelineError(
                f"grid.modes has shape {tuple(grid.modes.shape)}, expected (n_valid={grid.n_valid}, n_modes)"
            )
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
                    warn(
                        f"reset({seed}) and reset({seed + 1}) give identical observations: if the plant has "
                        "turbulence or noise, reset ignores its seed, and 'unseen seeds' would be the same "
                        "turbulence"
                    )
                n_alias = max(n_steps, 8)
                fresh = a if n_alias == n_steps else run(seed, n_alias)
                reused = run(seed, n_alias, reuse=True)
                if not torch.equal(fresh, reused):
                    k = int((fresh != reused).flatten(1).any(1).nonzero()[0])
                    raise PipelineError(
                        "step() keeps a reference to the command tensor instead of a copy: overwriting the caller's "
                        f"tensor after step() changed observation {k} (a delay ring must store command.clone() or "
                        "command.numpy().copy() — command.numpy() alone is a view)"
                    )
                checks.append("command copy")
            else:
                for what in ("reproducible", "command copy"):
                    skipped.append(f"{what}: the plant declares reproducible = False")
                warn("reproducible = False: skipped the reproducibility and command-copy checks (they need replay)")

            try:
                o_none = p.reset(None)
            except Exception as e:
                raise PipelineError(
                    f"reset(None) raised {type(e).__name__}: {e}; by the contract reset(None) means "
                    "'no seed requested', the plant picks its own seed or state"
                ) from e
            check_observation(o_none, grid, batch, "reset(None) observation")

            res = dict(delay_frames=None, sign=None, gain=None, correlation=None, poke=None, response=())
            failure = None
            if poke:
                res, failure = _measure_push(
                    p,
                    grid,
                    batch,
                    seed,
                    float(poke),
                    int(max_delay),
                    float(min_gain),
                    int(cycles),
                    reproducible,
                    do_step,
                    bool(orientation),
                )
                checks.append("push")
                if orientation:
                    checks.append("orientation")
                else:
                    skipped.append("orientation: orientation=False")
                if res["orientation"] == "undetermined" and failure is None:
                    warn(
                        f"the orientation probe did not decide ({_score_text(res['orientation_scores'])}): the "
                        "response is weak, or between two orientations (a misregistration of a fraction of an "
                        "actuator?)"
                    )
            else:
                skipped += ["push: poke=None", "orientation: poke=None"]
    except PipelineError:
        raise
    except Exception as e:  # the plant itself failed: say so, with what it raised
        raise PipelineError(f"the plant raised {type(e).__name__} during check_pipeline: {e}") from e

    if failure is not None:  # checks lists what passed
        checks = [c for c in checks if c not in ("push", "orientation")]
    report = PipelineReport(
        poke_amplitude=float(poke or 0.0),
        reproducible=reproducible,
        metric_keys=tuple(metric_keys),
        n_modes_available=grid.n_modes_available,
        checks=tuple(checks),
        skipped=tuple(skipped),
        warnings=tuple(notes),
        **res,
    )
    if failure is not None:
        raise RegistrationError(failure[0], failure[1], report)
    return report


def _probe_pattern(grid: ActuatorGrid, tries: int = 16) -> torch.Tensor:
    """``(n_act, n_act)`` float64 ±1 on the valid actuators, 0 outside: the orientation probe.

    A pseudo-random sign per valid actuator (corners and off-diagonal ones included), the
    most distinguishable of ``tries`` fixed draws: each is scored by how far its
    response through a broad symmetric kernel (a DM's neighbour coupling and a
    reconstructor's smoothing) correlates better with the pattern itself than with any
    other orientation or shift of it (:data:`ORIENTATIONS`).  Deterministic.
    """
    mask = grid.mask.cpu()
    maskd = mask.double()
    kernel = torch.tensor([[0.25, 0.5, 0.25], [0.5, 1.0, 0.5], [0.25, 0.5, 0.25]], dtype=torch.float64)
    best, best_margin = None, -float("inf")
    for i in range(tries):
        gen = torch.Generator().manual_seed(1 + i)
        v = torch.randint(0, 2, (grid.n_valid,), generator=gen).double() * 2 - 1
        img = grid.to_image(v)
        blurred = torch.nn.functional.conv2d(img[None, None], kernel[None, None], padding=1)[0, 0] * maskd
        s = _scores(blurred, img, maskd)
        margin = s["ok"] - max(abs(s[k]) for k in ORIENTATIONS[1:])
        if margin > best_margin:
            best, best_margin = img, margin
    return best


def _scores(response: torch.Tensor, pattern: torch.Tensor, maskd: torch.Tensor) -> dict[str, float]:
    """Cosine between ``response`` ``(n, n)`` and ``pattern`` as each orientation would apply it (masked)."""
    rn = float(response.norm())
    out = {}
    for name in ORIENTATIONS:
        t = apply_orientation(pattern, name) * maskd
        out[name] = float((response * t).sum()) / max(rn * float(t.norm()), 1e-300)
    return out


def _measure_push(
    p, grid, batch, seed, poke, max_delay, min_gain, cycles, reproducible, do_step, orientation
) -> tuple[dict, tuple[str, str] | None]:
    """Check 5 of :func:`check_pipeline` and the orientation probe.

    Returns the report fields, and ``(message, orientation)`` when the DM is
    mis-oriented, shifted or does not respond (the caller raises
    :class:`RegistrationError` with the report); a wrong sign or a delay past
    ``max_delay`` raise :class:`PipelineError` here.
    """
    pattern, name = _poke_pattern(grid)
    length = max_delay + 3  # frames per block: the last 3 are past any delay searched for
    maskd = grid.mask.cpu().double()
    probe_img = _probe_pattern(grid) if orientation else None

    def project(o, pat):  # (batch,) coefficient of the observation on the pattern, in push units
        return (o.detach().cpu().double() * pat).sum((-2, -1)) / (poke * float((pat * pat).sum()))

    def hold(pat, level, frames, dtype, device, label):
        img = (level * poke * pat).to(device, dtype)
        out = []
        for i in range(frames):
            out.append(do_step(img.expand((batch,) + grid.shape).clone(), i, label).detach().cpu().double())
        return torch.stack(out)  # (frames, batch, n_act, n_act)

    # fit of a step -gain -> +gain at frame D to every frame (live plants): |gain_D| peaks at the true delay
    ks = torch.arange(1, length + 1, dtype=torch.float64)
    steps = (ks[None, :] >= ks[:, None]).double() * 2 - 1  # (D, frames): -1 before frame D, +1 from it

    def live(pat, what):  # push-pull blocks on the live disturbance: (cycles, frames, batch, n, n)
        hold(pat, 1.0, length, dt, dev, f"settling {what} step()")
        minus = [hold(pat, -1.0, length, dt, dev, f"pulled {what} step()")]
        plus = []
        for _ in range(cycles):
            plus.append(hold(pat, 1.0, length, dt, dev, f"pushed {what} step()"))
            minus.append(hold(pat, -1.0, length, dt, dev, f"pulled {what} step()"))
        # each + block against the mean of the - blocks around it: a linear drift of the disturbance cancels
        m = torch.stack(minus)
        return (torch.stack(plus) - (m[:-1] + m[1:]) / 2) / 2

    o0 = p.reset(seed)
    dt, dev = o0.dtype, o0.device
    if reproducible:
        ref = hold(pattern, 0.0, length, dt, dev, "reference step()")
        p.reset(seed)
        pushed = hold(pattern, 1.0, length, dt, dev, "pushed step()")
        delta = pushed - ref  # (frames, batch, n, n)
        d = -torch.stack([project(x, pattern) for x in delta])  # (frames, batch): +gain once the push is seen
        steady = d[-3:].mean(0)  # (batch,)
        noise = torch.zeros_like(steady)
        late = delta[-3:].mean(0)
        best = None
    else:
        half = live(pattern, "push")  # (cycles, frames, batch, n, n)
        per = -torch.stack([torch.stack([project(x, pattern) for x in c]) for c in half])  # (cycles, frames, batch)
        d = per.mean(0)
        fits = torch.einsum("dk,ckb->dcb", steps, per) / length  # (D, cycles, batch)
        best = int(fits.mean((1, 2)).abs().argmax())
        steady = fits[best].mean(0)
        noise = fits[best].std(0) / cycles**0.5 if cycles > 1 else torch.zeros_like(steady)
        late = torch.einsum("k,ckbij->bij", steps[best], half) / (cycles * length)

    gain_b = steady  # (batch,)
    weak = (gain_b.abs() < min_gain) | (gain_b.abs() <= 3 * noise)

    # the orientation probe: which orientation of the probe pattern the DM applied
    found, scores, probe_gain, probe_ok = None, {}, 0.0, False
    if orientation:
        if reproducible:
            p.reset(seed)
            probed = hold(probe_img, 1.0, length, dt, dev, "probe step()")
            resp = -(probed - ref)[-3:].mean(0).mean(0) / poke  # (n, n), batch mean, in units of the probe
            per_cycle = None
        else:
            half_p = live(probe_img, "probe")
            # its own delay, where its response has the most energy (whatever the orientation; the push's
            # delay is noise when a mis-oriented DM missed the push)
            late_d = torch.einsum("dk,ckbij->dij", steps, half_p)
            bp = int((late_d**2).sum((-2, -1)).argmax())
            per_cycle = -torch.einsum("k,ckbij->cij", steps[bp], half_p) / (length * batch * poke)  # (cycles, n, n)
            resp = per_cycle.mean(0)
        scores = _scores(resp, probe_img, maskd)
        found = max(ORIENTATIONS, key=lambda k: abs(scores[k]))
        t = apply_orientation(probe_img, found) * maskd
        norm_t = float((t * t).sum())
        probe_gain = float((resp * t).sum()) / norm_t
        probe_ok = abs(probe_gain) >= min_gain
        if per_cycle is not None and cycles > 1:
            g_c = (per_cycle * t).sum((-2, -1)) / norm_t
            probe_ok = probe_ok and abs(probe_gain) > 3 * float(g_c.std()) / cycles**0.5
        runner = max((k for k in ORIENTATIONS if k != found), key=lambda k: abs(scores[k]))
        if (
            probe_ok
            and found != "ok"
            and (abs(scores[found]) - abs(scores[runner]) < 0.05 or abs(scores[found]) < MIN_ORIENTATION_COSINE)
        ):
            # between two orientations (a sub-actuator misregistration?), or too faint an echo of the probe
            # (a nonlinear sensor, e.g. OOPAO's pyramid: 'shift +1 y' 0.25 against 'ok' 0.19): not a verdict
            found = "undetermined"
        elif not probe_ok:
            found = "no response" if bool(weak.any()) else "undetermined"
    probe_text = f"±{poke:g} pseudo-random signs on all {grid.n_valid} valid actuators" if orientation else None
    fields = dict(orientation=found, orientation_scores=scores, probe=probe_text)

    where = f"a push of {name} by {poke:g} (peak, normalised units)"
    if found in ORIENTATIONS and found != "ok":
        inv = INVERSE_ORIENTATION.get(found, found)
        sign = " and the observation's sign inverted" if scores[found] < 0 else ""
        msg = (
            f"DM orientation: the DM applies the command {ORIENTATION_WORDS[found]}{sign}: the probe "
            f"({probe_text}) came back as {found!r} (cosine {scores[found]:+.2f}; as sent, 'ok' "
            f"{scores['ok']:+.2f}; gain {abs(probe_gain):.3g}); "
            + (f"the push of {name} was not seen, " if bool(weak.any()) else "")
            + "fix the actuator map between po4ao's (n_act, n_act) command image and the DM "
            f"(apply_orientation(command, {inv!r}) undoes it) or the bench's mask/ordering"
        )
        return dict(delay_frames=None, sign=None, gain=None, correlation=None, poke=name, response=(), **fields), (
            msg,
            found,
        )
    if bool(weak.any()):
        b = int(weak.nonzero()[0])
        probe_note = {
            "no response": "; the orientation probe saw no response either",
            "ok": "; the orientation probe did come back, in the right orientation",
            "undetermined": "; the orientation probe did not decide",
        }.get(found, "")
        msg = (
            f"no response to {where} within {max_delay} frames: observation moved by "
            f"{float(-gain_b[b]) + 0.0:+.3g}·push on system {b} (|gain| < {min_gain:g}"
            f"{' or < 3 standard errors' if not reproducible else ''}){probe_note}; "
            "does step() apply the command to the DM, and does the observation see the DM?"
            + ("" if reproducible else " (live disturbance: raise poke= or cycles=, or stop the turbulence)")
        )
        return dict(delay_frames=None, sign=None, gain=None, correlation=None, poke=name, response=(), **fields), (
            msg,
            "no response",
        )
    if bool((gain_b < 0).any()):
        b = int((gain_b < 0).nonzero()[0])
        raise PipelineError(
            f"observation sign is inverted: {where} moved the observation by {float(-gain_b[b]):+.3g}·push on "
            f"system {b}; by the convention of po4ao.pipeline o_t is the command change that cancels the residual, "
            "so pushing the DM by +δ·m must move the observation by -δ·m (negate the plant's observation)"
        )
    dm = d.mean(1)
    if reproducible:  # 0 before the delay, gain after it: the first frame at half the final value
        g = float(dm[-3:].mean())
        seen = dm >= 0.5 * g
        k = int(seen.nonzero()[0]) + 1 if bool(seen.any()) else None
    else:
        g, k = float(gain_b.mean()), best + 1
    if k is None or k > max_delay:
        raise PipelineError(
            f"no response to {where} within max_delay={max_delay} frames (it first reaches half its "
            f"final value at frame {k}); raise max_delay if the plant's delay is longer"
        )
    ideal = -pattern
    corr = (late * ideal).sum((-2, -1)) / (late.flatten(-2).norm(dim=-1) * ideal.norm()).clamp_min(1e-300)
    return dict(
        delay_frames=k,
        sign=1,
        gain=g,
        correlation=float(corr.mean()),
        poke=name,
        response=tuple(float(x) / g for x in dm),
        **fields,
    ), None
