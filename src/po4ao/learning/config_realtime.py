"""The run-time sections of the PO4AO config: ``[realtime]`` and ``[safety]``.

:class:`RealtimeConfig` (training in parallel with control, pacing, latency instrumentation,
the divergence guard and the path supervisor; docs/realtime.md) and :class:`SafetyConfig`
(what po4ao leaves on a bench's DM, the warm-up's bound; docs/rtc.md), with
:func:`parse_pin_cores`, the parser of ``realtime.pin_cores``.  Both are sections of
:class:`po4ao.learning.config.PO4AOConfig`, which re-exports every name here; the telemetry
section is :class:`po4ao.telemetry.config.TelemetryConfig`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

from ..config import ConfigError, check

__all__ = ["RealtimeConfig", "SafetyConfig", "parse_pin_cores"]


def parse_pin_cores(spec: str) -> tuple[int, tuple[int, ...]] | str:
    """``realtime.pin_cores`` parsed: ``"auto"``, ``"off"`` or ``(control core, training cores)``.

    Raises
    ------
    ValueError
        Not ``auto``, ``off`` or ``C:T[,T...]`` with distinct non-negative core numbers.
    """
    s = str(spec).strip().lower()
    if s in ("auto", "off"):
        return s
    form = f"must be 'auto', 'off' or 'CONTROL:TRAINING[,TRAINING...]' core numbers, e.g. '0:1', got {spec!r}"
    ctl, sep, rest = s.partition(":")
    if not sep:
        raise ValueError(form)
    try:
        c = int(ctl)
        t = tuple(int(x) for x in rest.split(","))
    except ValueError:
        raise ValueError(form) from None
    if c < 0 or min(t) < 0:
        raise ValueError(f"core numbers must be >= 0, got {spec!r}")
    if c in t or len(set(t)) != len(t):
        raise ValueError(f"the control core and the training cores must be distinct, got {spec!r}")
    return c, t


@dataclass
class RealtimeConfig:
    """Training in parallel with control, pacing, latency instrumentation and safety (docs/realtime.md)."""

    mode: Literal["sync", "thread", "process"] = "sync"
    """``sync``: train between episodes (reproducible, the default); ``thread``/``process``: a
    training worker trains while the loop runs and new weights are taken at episode boundaries."""
    hz: float = 0.0
    """Pace the loop at this frame rate (GHOST: 350 Hz); 0 runs as fast as possible."""
    worker_threads: int = 1
    """Torch CPU threads of the training worker process (0 = torch default)."""
    worker_nice: int = 10
    """Niceness added to the training worker (thread or process, Linux): when the cores are
    contended (a bench's own processes, a 2-core machine) the control loop is scheduled before
    the training, which only has to finish before the next episode boundary (0: unchanged)."""
    respawn: bool = True
    """Restart a dead training worker from its last snapshot (control never stops)."""
    max_respawns: int = 3
    """Worker restarts allowed in one run."""
    max_norm_factor: float = 10.0
    """Reject new policy weights whose parameter norm exceeds this factor x the current one (0 disables)."""
    guard: bool = True
    """Divergence guard: fall back to the integrator when the residual explodes (re-armed at the next accepted swap)."""
    guard_factor: float = 10.0
    """The guard trips when ‖o‖² exceeds this multiple of the integrator's level ..."""
    guard_frames: int = 50
    """... for this many consecutive frames.  (A tighter guard, 3x for 10 frames, tripped at the
    start of every PO4AO episode through shared memory on ``tiny``, where the early policies are
    worse than the integrator for their first frames, and starved PO4AO of its own data: ratio
    0.77 instead of 1.44.)"""
    guard_first_factor: float = 0.0
    """``guard_factor`` during the first PO4AO episode (the first trained policy on the loop,
    the dangerous one on a bench), e.g. 1.5: the integrator takes over as soon as the new policy
    does clearly worse than it; 0 uses ``guard_factor``."""
    guard_fast_factor: float = 0.0
    """A second, fast rule: the guard also trips when the mean ‖o‖² over the last
    ``guard_fast_frames`` frames exceeds this multiple of the integrator's level (0: off).
    It catches a divergence within ``guard_fast_frames`` frames of its crossing the level,
    where the slow rule needs ``guard_frames`` frames above ``guard_factor``."""
    guard_free_fast_factor: float = 5.0
    """``guard_fast_factor`` on a plant that runs on its own clock (a bench, ``clock = "free"``)
    when ``guard_fast_factor`` is 0: a bench does not wait for a controller that has gone
    wrong, so its short peaks are judged by default (0: off there too)."""
    guard_late_fraction: float = 0.3
    """On a plant that runs on its own clock and counts its frames (``frame_counters``), the
    guard also trips when more than this fraction of the bench's frames over the last
    ``guard_late_window`` frames came without a new command: po4ao does not keep up with the
    bench's rate, and the integrator, cheaper per frame, takes over until the next accepted
    swap (0: off)."""
    guard_late_window: int = 100
    """Frames of the late rule's window (the plant's counters are read once per window)."""
    keep_closed: bool = True
    """On a plant that runs on its own clock, keep the loop closed with the best-gain
    integrator from one episode's last frame to the next one's first (the bookkeeping, a
    training round, the pre-training, a checkpoint; :class:`po4ao.loop.LoopBridge`) and between
    the job's steps (after the gain scan while PO4AO's agent is built; after the last episode
    until the DM's safe state), and refill the history with fresh frames before the next policy
    episode.  False leaves the DM frozen on its last command meanwhile."""
    guard_min_gain: float = 1.1
    """A third rule of the guard, on the policy's value (0: off): it trips when the mean ‖o‖² over
    the last ``guard_min_gain_frames`` frames exceeds the integrator's level divided by this, i.e.
    when PO4AO's gain over the integrator has fallen below it (:class:`po4ao.agent.safety.DivergenceGuard`).
    With the DM shifted 120 µm after training, frozen policies at about the integrator's ‖o‖² (gain
    0.91-1.06) were 9-33 % *worse* than the integrator in true residual, and the other rules did not
    trip (docs/notes/2026-12-25-gain-floor.md)."""
    guard_min_gain_frames: int = 500
    """Window of ``guard_min_gain`` (frames, after ``guard_settle``): long, as it judges value, not a divergence."""
    guard_follow: bool = False
    """Let the guard's level follow the system: after a trip, the fallback integrator's own mean
    ‖o‖² on the episode's remaining frames (after ``guard_settle`` frames, when at least as many
    follow) becomes the level.  Without it the level stays the integrator's at calibration (the
    gain scan); on a system that drifted (misregistration, seeing) that level is stale, and a
    guard tighter than the integrator's current level would hand control to a worse
    controller.  Only integrator frames set it, so a diverging policy never raises its own
    threshold."""
    guard_settle: int = 50
    """Frames the loop needs to settle: the fast rule does not judge the first ``guard_settle``
    frames after a reset (the loop closing from a flat DM, where no controller is at the
    integrator's closed-loop level; the slow rule still does), and after a trip the fallback's
    frames count toward the followed level only after as many frames."""
    guard_fast_frames: int = 10
    """Window of the fast rule, and of the episode metric ``peak_obs_sq`` (the highest mean
    ‖o‖² over this many consecutive frames of the episode, whether or not the rule is on)."""
    path_guard_factor: float = 3.0
    """The path supervisor (:mod:`po4ao.agent.path_guard`, with ``nn.linear_path``): once the
    path's fitted law is on the loop, the policy of just before its first fit (CNN only) takes
    over when the mean ‖o‖² over ``path_guard_frames`` frames exceeds this multiple of that
    policy's own level; the replay data from then on refit the path (0: off)."""
    path_guard_frames: int = 10
    """Window of the path supervisor's rule (frames)."""
    path_refit_episodes: int = 5
    """After the path supervisor tripped: episodes of the new system's data the path's refit
    waits for (the CNN-only policy controls meanwhile)."""
    latency: bool = False
    """Record per-frame latency (state update, inference, saving, end to end) and report it per episode."""
    compile: Literal["none", "script", "compile"] = "none"
    """Inference path: eager, TorchScript trace, or torch.compile (falls back to eager if unavailable)."""
    cuda_graph: bool = True
    """Replay the policy as a CUDA graph when the inference device is CUDA."""
    pin_cores: str = "auto"
    """Core pinning with a training worker (``thread``/``process``): ``"auto"`` pins the control
    thread to the first core this process may use and the worker to the others when there are
    at least 2 (a no-op otherwise); ``"off"``; or ``"C:T[,T...]"``, e.g. ``"0:1"``: control on
    core C, the worker on cores T (:func:`po4ao.agent.timing.CorePinning`)."""

    def not_in_effect(self, inference_device: str = "cpu") -> list[str]:
        """Settings changed from their defaults that the chosen mode and device ignore.

        The worker settings (``worker_threads``, ``respawn``, ``max_respawns``, ``pin_cores``)
        apply to ``thread``/``process`` training only (``worker_threads`` to ``process``);
        ``cuda_graph`` to a CUDA inference device only.
        """
        d = RealtimeConfig()
        out = []
        if self.mode == "sync":
            out += [
                f for f in ("respawn", "max_respawns", "pin_cores", "worker_nice") if getattr(self, f) != getattr(d, f)
            ]
        if self.mode != "process" and self.worker_threads != d.worker_threads:
            out.append("worker_threads")
        if not str(inference_device).startswith("cuda") and self.cuda_graph != d.cuda_graph:
            out.append("cuda_graph")
        return [f"realtime.{f}" for f in out]

    def validate(self, key: str) -> None:
        try:
            parse_pin_cores(self.pin_cores)
        except ValueError as e:
            raise ConfigError(f"{key}.pin_cores", str(e)) from None
        check(
            self.path_guard_factor == 0 or self.path_guard_factor > 1,
            f"{key}.path_guard_factor",
            f"must be 0 (off) or > 1, got {self.path_guard_factor}",
        )
        check(self.path_guard_frames >= 1, f"{key}.path_guard_frames", f"must be >= 1, got {self.path_guard_frames}")
        check(
            self.path_refit_episodes >= 1, f"{key}.path_refit_episodes", f"must be >= 1, got {self.path_refit_episodes}"
        )
        check(
            self.mode in ("sync", "thread", "process"),
            f"{key}.mode",
            f"must be 'sync', 'thread' or 'process', got {self.mode!r}",
        )
        check(self.hz >= 0, f"{key}.hz", "must be >= 0")
        check(self.worker_threads >= 0, f"{key}.worker_threads", "must be >= 0")
        check(0 <= self.worker_nice <= 19, f"{key}.worker_nice", "must be in 0..19")
        check(self.max_respawns >= 0, f"{key}.max_respawns", "must be >= 0")
        check(self.max_norm_factor >= 0, f"{key}.max_norm_factor", "must be >= 0")
        check(self.guard_factor > 1, f"{key}.guard_factor", "must be > 1")
        check(self.guard_frames >= 1, f"{key}.guard_frames", "must be >= 1")
        check(
            self.guard_first_factor == 0 or self.guard_first_factor > 1,
            f"{key}.guard_first_factor",
            "must be 0 (same as guard_factor) or > 1",
        )
        check(
            self.guard_fast_factor == 0 or self.guard_fast_factor > 1,
            f"{key}.guard_fast_factor",
            "must be 0 (off) or > 1",
        )
        check(self.guard_fast_frames >= 1, f"{key}.guard_fast_frames", "must be >= 1")
        check(
            math.isfinite(self.guard_min_gain) and self.guard_min_gain >= 0,
            f"{key}.guard_min_gain",
            f"must be 0 (off) or > 0, got {self.guard_min_gain}",
        )
        check(self.guard_min_gain_frames >= 1, f"{key}.guard_min_gain_frames", "must be >= 1")
        check(
            self.guard_free_fast_factor == 0 or self.guard_free_fast_factor > 1,
            f"{key}.guard_free_fast_factor",
            "must be 0 (off) or > 1",
        )
        check(0 <= self.guard_late_fraction < 1, f"{key}.guard_late_fraction", "must be in [0, 1) (0: off)")
        check(self.guard_late_window >= 10, f"{key}.guard_late_window", "must be >= 10")
        check(self.guard_settle >= 0, f"{key}.guard_settle", "must be >= 0")
        check(
            self.compile in ("none", "script", "compile"),
            f"{key}.compile",
            f"must be 'none', 'script' or 'compile', got {self.compile!r}",
        )


@dataclass
class SafetyConfig:
    """What po4ao leaves on a bench's DM, and how far its warm-up may disturb the loop (docs/rtc.md)."""

    dm_on_exit: Literal["zero", "hold"] = "zero"
    """What the DM holds once po4ao stops controlling a plant that is not reproducible (a bench):
    at the end of a run, on Ctrl-C or SIGTERM, on an error and on a stream timeout.  ``"zero"``
    writes one zero command (the flat DM: the RTC's flat map is its own, the safest state a
    bench expects after its controller went away); ``"hold"`` leaves po4ao's last command on
    the DM (noise included, when it stopped in the warm-up)."""
    warmup_max_ratio: float = 0.0
    """Bound on the warm-up's expected mean ‖o‖², as a multiple of the best-gain integrator's
    level: the exploration noise σ of each warm-up episode is lowered so that the predicted
    level (integrator + the noise through the integrator loop,
    :func:`po4ao.control.integrator.noise_gain`) stays under it.  0: no bound (the paper's
    schedule; the expected excess is still printed)."""

    def validate(self, key: str) -> None:
        check(
            self.dm_on_exit in ("zero", "hold"),
            f"{key}.dm_on_exit",
            f"must be 'zero' or 'hold', got {self.dm_on_exit!r}",
        )
        check(
            self.warmup_max_ratio == 0 or self.warmup_max_ratio > 1,
            f"{key}.warmup_max_ratio",
            "must be 0 (no bound) or > 1",
        )
