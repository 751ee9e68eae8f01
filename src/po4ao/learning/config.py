"""PO4AO hyper-parameters (Table 1 of the paper) as typed, documented dataclasses.

The defaults of :class:`PO4AOConfig` are po4ao's method at Table 1 size (the ``full``
preset).  The presets are data: one TOML file each, ``src/po4ao/presets/NAME.toml``,
shipped with the package.  A file holds a one-line ``description``, the preset it
``extends`` (none: the defaults) and only the values that differ from it, as the
``[po4ao]`` section of a run's config.toml spells them; each file's comments say why.
:func:`get_preset` resolves the chain and applies each file's values through
:func:`po4ao.config.apply_values`, the path of ``--set``, so a bad value in a preset file is
refused as ``--set`` would refuse it, naming the dotted key and the file.  ``po4ao run
--help`` lists the presets: ``paper`` (the method as published), ``full``, ``cpu`` (the
default of ``po4ao run``), ``cpu-paper``, ``cpu-path``, ``quick`` (``--quick``) and ``tiny``
(tests and smoke runs).
"""

from __future__ import annotations

import importlib.resources
import tomllib
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from typing import Any, Literal

from ..config import ConfigError, apply_overrides, apply_values, check
from ..telemetry.config import TelemetryConfig

__all__ = [
    "RLConfig",
    "TrainingConfig",
    "MDPConfig",
    "ReplayConfig",
    "IntegratorConfig",
    "NNConfig",
    "DeviceConfig",
    "RealtimeConfig",
    "PO4AOConfig",
    "Preset",
    "PRESETS",
    "get_preset",
    "parse_pin_cores",
]


@dataclass
class RLConfig:
    """Reinforcement-learning parameters (Table 1)."""

    episode_length: int = 500
    """Frames per episode T; the policy is updated between episodes."""
    warmup_episodes: int = 20
    """Episodes of noisy integrator before training starts (W)."""
    warmup_noise_initial_pct: float = 2.0
    """Exploration noise RMS per actuator in the first warm-up episode (% of the reference)."""
    warmup_noise_min_pct: float = 1.0
    """Noise RMS in the last warm-up episode (% of the reference); σ falls linearly."""
    warmup_noise_reference: Literal["stroke", "integrator"] = "stroke"
    """What the warm-up noise percentages refer to: ``stroke``, the maximum DM stroke (the
    paper, Table 1), or ``integrator``, the best-gain integrator's closed-loop observation
    RMS per valid actuator, sqrt(‖o‖² / n_valid) (a system-relative level, as a bench
    operator would set it: a second stage behind a first one, e.g. ``ghost-cascade``,
    sees residuals far below 1 % of its stroke; on ``ghost-like`` the paper's 2 % -> 1 %
    of stroke is about 47 % -> 23 % of this reference)."""
    reward_alpha: float = 0.1
    """Action penalty α in r = -‖o_{t+1}‖² - α‖a_t‖²."""
    episodes: int = 100
    """PO4AO episodes after the warm-up."""

    def validate(self, key: str) -> None:
        check(self.episode_length >= 10, f"{key}.episode_length", f"must be >= 10, got {self.episode_length}")
        check(self.warmup_episodes >= 1, f"{key}.warmup_episodes", f"must be >= 1, got {self.warmup_episodes}")
        check(self.warmup_noise_initial_pct >= 0, f"{key}.warmup_noise_initial_pct", "must be >= 0")
        check(
            0 <= self.warmup_noise_min_pct <= self.warmup_noise_initial_pct,
            f"{key}.warmup_noise_min_pct",
            "must be in [0, warmup_noise_initial_pct]",
        )
        check(
            self.warmup_noise_reference in ("stroke", "integrator"),
            f"{key}.warmup_noise_reference",
            f"must be 'stroke' or 'integrator', got {self.warmup_noise_reference!r}",
        )
        check(self.reward_alpha >= 0, f"{key}.reward_alpha", "must be >= 0")
        check(self.episodes >= 0, f"{key}.episodes", "must be >= 0")


@dataclass
class TrainingConfig:
    """Gradient steps and optimiser settings (Table 1 + NN settings)."""

    warmup_dynamics_steps: int = 300
    """Dynamics gradient steps after the warm-up."""
    warmup_policy_steps: int = 150
    """Policy gradient steps after the warm-up."""
    dynamics_steps: int = 30
    """Dynamics gradient steps per episode (K_d)."""
    policy_steps: int = 15
    """Policy gradient steps per episode (K_p)."""
    batch_size: int = 32
    """Minibatch size B (windows per gradient step; per ensemble member for the dynamics)."""
    lr_dynamics: float = 1e-3
    """Adam learning rate of the dynamics ensemble."""
    lr_policy: float = 5e-4
    """Adam learning rate of the policy (on ghost-like, 1e-3 gave occasional divergent episodes)."""
    lr_policy_final: float = 0.0
    """Policy learning rate of the last PO4AO round: the rate falls linearly from
    ``lr_policy`` (the warm-up round and the first PO4AO round) to this over ``rl.episodes``
    rounds, and stays there; 0 keeps ``lr_policy`` throughout (the default)."""
    grad_clip: float = 1.0
    """Global gradient-norm clip (0 disables)."""
    precision: Literal["fp32", "bf16"] = "fp32"
    """Arithmetic of the training steps: ``bf16`` runs the forward and backward passes under
    bfloat16 autocast (weights, optimiser state and losses stay float32): ~2x faster rounds on
    CPUs with AMX/AVX512-BF16 (benchmarks/speed/train_round.py), a different trajectory beyond
    rounding (checked on ``tiny`` only: ratios within 0.2 %), so off by default.  Without
    native bfloat16 (e.g. AVX2 only) oneDNN emulates it, ~10x *slower*: the trainer warns."""

    def validate(self, key: str) -> None:
        for f in ("warmup_dynamics_steps", "warmup_policy_steps", "dynamics_steps", "policy_steps"):
            check(getattr(self, f) >= 0, f"{key}.{f}", "must be >= 0")
        check(self.batch_size >= 1, f"{key}.batch_size", f"must be >= 1, got {self.batch_size}")
        check(self.lr_dynamics > 0, f"{key}.lr_dynamics", "must be > 0")
        check(self.lr_policy > 0, f"{key}.lr_policy", "must be > 0")
        check(self.lr_policy_final >= 0, f"{key}.lr_policy_final", "must be >= 0 (0: constant lr_policy)")
        check(
            self.precision in ("fp32", "bf16"), f"{key}.precision", f"must be 'fp32' or 'bf16', got {self.precision!r}"
        )
        check(self.grad_clip >= 0, f"{key}.grad_clip", "must be >= 0")


@dataclass
class MDPConfig:
    """Markov decision process (Table 1)."""

    n_history: int = 32
    """History frames k: s_t = (o_t ... o_{t-k}, a_{t-1} ... a_{t-k})."""
    horizon: int = 4
    """Planning horizon H of the policy rollouts (frames)."""

    def validate(self, key: str) -> None:
        check(self.n_history >= 1, f"{key}.n_history", f"must be >= 1, got {self.n_history}")
        check(self.horizon >= 1, f"{key}.horizon", f"must be >= 1, got {self.horizon}")


@dataclass
class ReplayConfig:
    """Replay buffers (Table 1)."""

    replay_episodes: int = 20
    """Replay buffer size: the most recent episodes kept."""
    warmup_buffer_episodes: int = 20
    """Warm-up buffer size (episodes); fixed after the warm-up."""
    warmup_fraction: float = 0.2
    """Probability p_w that a training window comes from the warm-up buffer."""

    def validate(self, key: str) -> None:
        check(self.replay_episodes >= 1, f"{key}.replay_episodes", "must be >= 1")
        check(self.warmup_buffer_episodes >= 1, f"{key}.warmup_buffer_episodes", "must be >= 1")
        check(
            0 <= self.warmup_fraction <= 1, f"{key}.warmup_fraction", f"must be in [0, 1], got {self.warmup_fraction}"
        )


@dataclass
class IntegratorConfig:
    """The integrator of the run: the baseline, the warm-up controller, the guard's fallback.

    This section is the only home of the gain and the leak (the scenario holds physics only).
    """

    gain: float = 0.0
    """Integrator gain; 0 means: tune it with a gain scan on the same scenario and seed (the
    run directory's config.toml then holds the gain found)."""
    leak: float = 0.99
    """Leak l of the command integrator v_t = l v_{t-1} + a_t (the baseline's and PO4AO's)."""
    integrator_mode: bool = False
    """Collect data and train while the integrator keeps control (the reference's 'integrator' flag)."""
    scan_frames: int = 1000
    """Frames per gain in the gain scan."""

    def validate(self, key: str) -> None:
        check(self.gain >= 0, f"{key}.gain", "must be >= 0")
        check(0 < self.leak <= 1, f"{key}.leak", f"must be in (0, 1], got {self.leak}")
        check(self.scan_frames >= 50, f"{key}.scan_frames", "must be >= 50")


@dataclass
class NNConfig:
    """Neural-network settings."""

    filters: int = 64
    """Convolution filters per hidden layer (both networks)."""
    ensemble_size: int = 5
    """Members M of the dynamics ensemble (one grouped convolution, not a loop)."""
    leaky_slope: float = 0.01
    """Negative slope of the LeakyReLU activations."""
    policy_bound: float = 0.1
    """Bound on the policy output before the modal filter (normalised DM units per frame;
    ~5x the typical integrator action on ghost-like, limiting the damage of a bad update)."""
    policy_skip: bool = True
    """Add a learnable skip a += g o_t initialised to the integrator gain, so the untrained
    policy is the tuned integrator (set false for the paper's plain CNN)."""
    policy_head: Literal["tanh", "clamp"] = "tanh"
    """How ``policy_bound`` limits the output: ``tanh`` (smooth, b tanh(x/b)) or ``clamp``
    (hard, the reference implementation's)."""
    modal_gain: bool = False
    """A learnable gain per controlled KL mode in the policy's modal filter: P_m = M M^+
    becomes M diag(g) M^+, g initialised to 1 (so the untrained policy is unchanged).  The
    CNN is translation invariant; this lets the policy weight each mode, as the linear
    predictor's per-mode ridge and the modal-gain integrator do (issue 11)."""
    modal_arx: bool = False
    """A per-mode linear path over the whole state, added to the CNN's output before the
    bound: each controlled KL mode's coefficient of every state channel, weighted per mode
    and channel (``(2k+1) x m`` weights, zero at the start), a temporal filter per mode
    (issue 11).  The control step then runs the full forward (no history precompute)."""
    linear_path: bool = False
    """A dense linear map from the modal coefficients of every state channel to the action's
    (``((2k+1)·m) x m`` weights, zero at the start), added after the policy's bound
    (:class:`~po4ao.learning.models.Policy`).  The control step then runs the full forward
    (issue 11)."""
    linear_path_fit_episodes: int = 0
    """With ``linear_path``: once the replay buffer has received this many episodes, set the
    path to the best linear controller in the policy's state fitted on the warm-up and
    replay data (:func:`po4ao.control.state_linear.fit_state_linear`; the delay identified
    from the same data), and restart the CNN's correction from zero (its last layer and the
    skip).  0: never fit (the path only trains)."""
    linear_path_refit_episodes: int = 0
    """With ``linear_path_fit_episodes``: fit the path again every this many replay episodes
    after the first fit, on all the buffers hold then (the CNN's correction restarts each
    time); 0: fit once.  Later fits see the loop run by the fitted law itself, closer to the
    regime the law then controls."""
    linear_path_trainable: bool = False
    """Whether the policy's gradient steps also move the linear path (false: a fixed prior,
    the CNN learns a correction to it)."""
    linear_path_levels: int = 0
    """With ``linear_path`` and ``linear_path_fit_episodes``: the fitted law also uses the
    pseudo-open-loop *levels* ``p_s = o_s + v_{s-d}`` of the last N frames, not only their
    increments (:mod:`po4ao.control.state_linear`), so the path also reads the DM command
    v_{t-1} (which the replay buffers then record too: memory as for the observations).
    At most ``k - d + 2``; 0: increments only."""
    linear_path_fit_threads: int = 0
    """Torch CPU threads of each linear-path fit (its Gram products and Choleskys dominate
    the training time of a run that refits); 0: the run's own.  Applied in ``sync`` mode only,
    where the loop waits for the fit (the thread count is process-wide, so a parallel mode's
    control loop would share the fit's threads)."""
    input_scaling: bool = True
    """Divide the networks' inputs by the RMS of the warm-up observations and actions
    (false: raw inputs, as the reference implementation)."""
    rollout: Literal["mean", "member0", "members"] = "mean"
    """How the ensemble is used in policy rollouts: ``mean`` propagates and scores the
    ensemble mean; ``member0`` propagates the mean but scores member 0 (the reference
    implementation); ``members`` rolls every member out on its own and averages the
    rewards (M x the cost)."""
    predict_delta: bool = False
    """The dynamics network predicts o_{t+1} - o_t (then adds o_t back) instead of o_{t+1}.
    Off by default, as in the paper: on ghost-like (+1 frame, cpu preset, tuning seed 0) the
    Δo model gave a policy that only held its gain while being retrained every episode —
    frozen, it decayed to the integrator's ‖o‖² within ~1 000 frames on unseen seeds —
    while the direct model's frozen policy holds 3.2x flat over 5 000 frames
    (docs/notes/2026-12-13-history.md, "Frozen policy on held-out seeds")."""

    def validate(self, key: str) -> None:
        check(self.filters >= 1, f"{key}.filters", f"must be >= 1, got {self.filters}")
        check(self.ensemble_size >= 1, f"{key}.ensemble_size", f"must be >= 1, got {self.ensemble_size}")
        check(0 <= self.leaky_slope < 1, f"{key}.leaky_slope", "must be in [0, 1)")
        check(self.policy_bound > 0, f"{key}.policy_bound", "must be > 0")
        check(
            self.policy_head in ("tanh", "clamp"),
            f"{key}.policy_head",
            f"must be 'tanh' or 'clamp', got {self.policy_head!r}",
        )
        check(
            self.linear_path_fit_episodes >= 0,
            f"{key}.linear_path_fit_episodes",
            f"must be >= 0, got {self.linear_path_fit_episodes}",
        )
        check(
            self.linear_path or self.linear_path_fit_episodes == 0,
            f"{key}.linear_path_fit_episodes",
            "needs nn.linear_path = true",
        )
        check(
            self.linear_path_refit_episodes >= 0,
            f"{key}.linear_path_refit_episodes",
            f"must be >= 0, got {self.linear_path_refit_episodes}",
        )
        check(
            self.linear_path_refit_episodes == 0 or self.linear_path_fit_episodes > 0,
            f"{key}.linear_path_refit_episodes",
            "needs nn.linear_path_fit_episodes > 0 (a first fit)",
        )
        check(self.linear_path_levels >= 0, f"{key}.linear_path_levels", f"must be >= 0, got {self.linear_path_levels}")
        check(
            self.linear_path_levels == 0 or self.linear_path_fit_episodes > 0,
            f"{key}.linear_path_levels",
            "needs nn.linear_path = true and nn.linear_path_fit_episodes > 0 (the levels come from the fit)",
        )
        check(
            self.linear_path_fit_threads >= 0,
            f"{key}.linear_path_fit_threads",
            f"must be >= 0, got {self.linear_path_fit_threads}",
        )
        check(
            self.rollout in ("mean", "member0", "members"),
            f"{key}.rollout",
            f"must be 'mean', 'member0' or 'members', got {self.rollout!r}",
        )


@dataclass
class DeviceConfig:
    """Where inference and training run (set independently, like GHOST's two GPUs)."""

    inference: str = "cpu"
    """Torch device of the control loop and policy inference."""
    training: str = "cpu"
    """Torch device of the training."""
    threads: int = 1
    """Torch CPU threads of the control loop and synchronous training (0 = torch default).
    1 by default: the tensors are small, and a thread pool competing with any other
    process for the cores slowed the simulator 45x on the 2-core machine."""

    def validate(self, key: str) -> None:
        for f in ("inference", "training"):
            v = getattr(self, f)
            check(
                v == "cpu" or v == "cuda" or v.startswith("cuda:") or v == "mps",
                f"{key}.{f}",
                f"must be 'cpu', 'cuda', 'cuda:N' or 'mps', got {v!r}",
            )
        check(self.threads >= 0, f"{key}.threads", "must be >= 0")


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
    integrator while po4ao trains, pre-trains or saves a checkpoint between episodes
    (:class:`po4ao.loop.LoopBridge`), and refill the history with fresh frames before the
    next policy episode.  False leaves the DM frozen on its last command meanwhile."""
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


@dataclass
class PO4AOConfig:
    """Every PO4AO setting; the defaults are Table 1's sizes with po4ao's method (the ``full`` preset).

    The method as published differs in a few named options (the ``paper`` preset,
    ``src/po4ao/presets/paper.toml``).
    """

    preset: str = "full"
    """Name of the preset these values started from (informational; the bare defaults are ``full``)."""
    rl: RLConfig = field(default_factory=RLConfig)
    training: TrainingConfig = field(default_factory=TrainingConfig)
    mdp: MDPConfig = field(default_factory=MDPConfig)
    replay: ReplayConfig = field(default_factory=ReplayConfig)
    integrator: IntegratorConfig = field(default_factory=IntegratorConfig)
    nn: NNConfig = field(default_factory=NNConfig)
    device: DeviceConfig = field(default_factory=DeviceConfig)
    realtime: RealtimeConfig = field(default_factory=RealtimeConfig)
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    telemetry: TelemetryConfig = field(default_factory=TelemetryConfig)

    def validate(self, key: str) -> None:
        check(
            self.mdp.n_history < self.rl.episode_length - 1,
            "mdp.n_history",
            f"must be shorter than the episode ({self.rl.episode_length} frames)",
        )
        check(
            self.nn.linear_path_fit_episodes <= self.rl.episodes,
            "nn.linear_path_fit_episodes",
            f"must be <= rl.episodes = {self.rl.episodes}, or the fit never happens",
        )
        check(
            self.nn.linear_path_levels <= self.mdp.n_history + 1,
            "nn.linear_path_levels",
            f"must be <= mdp.n_history + 1 = {self.mdp.n_history + 1} (at most k - d + 2 for a delay of d frames)",
        )


@dataclass(frozen=True)
class Preset:
    """One preset file, ``src/po4ao/presets/NAME.toml``, as read (its chain not resolved).

    Calling it returns a fresh :class:`PO4AOConfig` of the preset, as the preset factories
    of earlier versions did.
    """

    name: str
    """The file's stem, the preset's name (``--preset NAME``)."""
    description: str
    """The file's one-line ``description``."""
    extends: str | None
    """The preset this one changes, or None: the defaults of :class:`PO4AOConfig`."""
    values: tuple[tuple[str, Any], ...]
    """The file's settings as ``(dotted key, value)`` pairs, in file order."""
    source: str
    """Where the file lies (named in every error about it)."""

    def __call__(self) -> PO4AOConfig:
        return get_preset(self.name)


def _preset_dir():
    # importlib.resources: the files ship as package data, so this also works installed (wheel, zip)
    return importlib.resources.files("po4ao").joinpath("presets")


def _flatten(table: dict, prefix: str = "") -> Iterator[tuple[str, Any]]:
    for k, v in table.items():
        key = f"{prefix}.{k}" if prefix else k
        if isinstance(v, dict):
            yield from _flatten(v, key)
        else:
            yield key, v


def _read_preset(name: str) -> Preset:
    f = _preset_dir().joinpath(f"{name}.toml")
    src = str(f)
    try:
        data = tomllib.loads(f.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(src, f"invalid TOML: {e}") from None
    desc = data.pop("description", None)
    check(
        isinstance(desc, str) and desc.strip() != "" and "\n" not in desc,
        "description",
        f"a preset file needs a one-line description string, got {desc!r} (in {src})",
    )
    extends = data.pop("extends", None)
    check(
        extends is None or isinstance(extends, str),
        "extends",
        f"must be the name of a preset, got {extends!r} (in {src})",
    )
    check("preset" not in data, "preset", f"is the file's name ({name}), not a setting (in {src})")
    return Preset(name, desc.strip(), extends, tuple(_flatten(data)), src)


class _PresetFiles(Mapping[str, Preset]):
    """Preset name -> :class:`Preset`, read from the package's files at each access.

    Nothing is cached and nothing is read at import: a file is parsed when it is looked up.
    Iteration is in name order.
    """

    def __iter__(self) -> Iterator[str]:
        return iter(sorted(f.name[: -len(".toml")] for f in _preset_dir().iterdir() if f.name.endswith(".toml")))

    def __len__(self) -> int:
        return len(list(iter(self)))

    def __contains__(self, name: object) -> bool:
        return isinstance(name, str) and name in list(iter(self))  # only the listed names: no path tricks

    def __getitem__(self, name: str) -> Preset:
        if name not in self:
            raise KeyError(name)
        return _read_preset(name)


PRESETS: Mapping[str, Preset] = _PresetFiles()
"""Preset name -> :class:`Preset` (``PRESETS[name]()`` is a fresh :class:`PO4AOConfig`)."""


def get_preset(name: str, overrides: list[str] | None = None) -> PO4AOConfig:
    """Preset ``name`` with ``section.key=value`` overrides, validated.

    Parameters
    ----------
    name : str
        A preset of :data:`PRESETS` (a file ``src/po4ao/presets/NAME.toml``).
    overrides : list of str, optional
        ``section.key=value`` items applied on top, as ``--set``.

    Returns
    -------
    PO4AOConfig
        A fresh configuration; ``preset`` is ``name``.

    Raises
    ------
    ConfigError
        For an unknown preset, an ``extends`` chain that is broken or runs in a circle, a bad
        key or value in a preset file (the dotted key and the file named) or in ``overrides``.
    """
    if name not in PRESETS:
        raise ConfigError("preset", f"unknown preset {name!r} (known: {', '.join(PRESETS)})")
    chain = [PRESETS[name]]  # the preset, its parent, ..., the root
    while chain[-1].extends is not None:
        parent, child = chain[-1].extends, chain[-1]
        if parent in [p.name for p in chain]:
            loop = " -> ".join(p.source for p in chain) + f" -> {PRESETS[parent].source}"
            raise ConfigError("extends", f"the presets extend each other in a circle: {loop}")
        if parent not in PRESETS:
            raise ConfigError("extends", f"unknown preset {parent!r} (known: {', '.join(PRESETS)}) (in {child.source})")
        chain.append(PRESETS[parent])
    c = PO4AOConfig()
    for p in reversed(chain):
        values = p.values + ((("preset", name),) if p is chain[0] else ())
        try:
            c = apply_values(c, values)  # --set's path: the same keys, types and validation
        except ConfigError as e:
            raise ConfigError(e.key, f"{e.message} (in {p.source})") from None
    return apply_overrides(c, overrides) if overrides else c
