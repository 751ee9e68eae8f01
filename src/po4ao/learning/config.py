"""PO4AO hyper-parameters (Table 1 of the paper) as typed, documented dataclasses.

Presets (:data:`PRESETS`):

``paper``
    The method as published: exactly Table 1 (500-frame episodes, 20 warm-up episodes
    with 2% -> 1% noise, α = 0.1, 300/150 warm-up and 30/15 per-episode gradient steps,
    batch 32, k = 32, H = 4, 20/20-episode buffers, 20% warm-up sampling; 64 filters per
    layer, an ensemble of 5; sized for a GPU), a plain CNN policy followed by P_m, and
    where the text is silent the reference implementation's choices (jnousi/PO4AO): hard
    output limit ±0.08, rollouts scored on ensemble member 0, raw network inputs, Adam at
    1e-3 without gradient clipping.
``full``
    Table 1 sizes with po4ao's method (the defaults of :class:`PO4AOConfig`).  Its
    deviations from ``paper``, each a named option: ``nn.policy_skip`` (a learnable
    integrator skip, so the untrained policy is the tuned integrator), ``nn.policy_head``
    / ``nn.policy_bound`` (smooth tanh bound 0.1), ``nn.rollout = "mean"`` (rollouts on
    the ensemble mean), ``nn.input_scaling`` (inputs divided by the warm-up RMS),
    ``training.lr_policy = 5e-4`` with ``training.grad_clip = 1``.
``cpu-paper``
    The ``cpu`` sizes with the ``paper`` method (and Table 1's 20-episode replay
    buffer): ``cpu`` against ``cpu-paper`` on the same seeds is the value of po4ao's
    deviations on a CPU budget.
``cpu``
    Scaled so that the main job on ``ghost-like`` finishes within ~10 minutes on 2 CPU
    cores.  What changes and why: k = 16 history frames and 16 filters (the cost of
    a step scales with (2k+2) x filters + filters²: ~8x fewer FLOPs per sample than
    k = 32 / 64 filters; on ghost-like 32 filters learned no better than 16, while
    k = 16 beat k = 8); an ensemble of 3 instead of 5 and minibatches of 16 instead of
    32 (half the cost per step, more steps per second of wall time); 10 warm-up
    episodes instead of 20 (the noisy-integrator regime is still covered); 50
    episodes of 500 frames after the warm-up, all kept in the replay buffer (50 episodes
    instead of 20: with the last 20 only, the final policy of training seed 2 lost half
    its gain once frozen on held-out seeds, 1.84x against 3.16x with all of them; the
    reference implementation keeps 160).  Every other Table 1 value is kept.
``cpu-path``
    The ``cpu`` preset with the policy's linear path set to the best linear controller of its
    own replay data (issue 11): ``nn.linear_path`` fitted after 30 episodes, with 4
    pseudo-open-loop levels (the path then reads the DM command), refitted after 40 and 50
    (``nn.linear_path_refit_episodes = 10``), and k = 24 history frames, the law's history
    (at k = 16 it stays ~3 % behind the MIMO predictor in ‖o‖², at k = 32 each fit costs
    twice as much).  On ghost-like +1 frame it beats the MIMO predictor on held-out seeds,
    within the main job's ~10 minutes (benchmarks/RESULTS.md).  Not the default: the fitted
    law diverges under DM misregistration, as the linear predictors do, where ``cpu`` holds.
``quick``
    The ``cpu`` preset with a smaller budget (``--quick``): 4 warm-up and 12 PO4AO
    episodes of 300 frames, fewer gradient steps; a smoke-level run in a few minutes.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field
from typing import Literal

from ..config import ConfigError, apply_overrides, check, validate

__all__ = [
    "RLConfig", "TrainingConfig", "MDPConfig", "ReplayConfig", "IntegratorConfig", "NNConfig",
    "DeviceConfig", "RealtimeConfig", "PO4AOConfig", "PRESETS", "get_preset", "parse_pin_cores",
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
        check(0 <= self.warmup_noise_min_pct <= self.warmup_noise_initial_pct, f"{key}.warmup_noise_min_pct",
              "must be in [0, warmup_noise_initial_pct]")
        check(self.warmup_noise_reference in ("stroke", "integrator"), f"{key}.warmup_noise_reference",
              f"must be 'stroke' or 'integrator', got {self.warmup_noise_reference!r}")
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
    CPUs with AMX/AVX512-BF16 (benchmarks/train_round.py), a different trajectory beyond
    rounding (checked on ``tiny`` only: ratios within 0.2 %), so off by default.  Without
    native bfloat16 (e.g. AVX2 only) oneDNN emulates it, ~10x *slower*: the trainer warns."""

    def validate(self, key: str) -> None:
        for f in ("warmup_dynamics_steps", "warmup_policy_steps", "dynamics_steps", "policy_steps"):
            check(getattr(self, f) >= 0, f"{key}.{f}", "must be >= 0")
        check(self.batch_size >= 1, f"{key}.batch_size", f"must be >= 1, got {self.batch_size}")
        check(self.lr_dynamics > 0, f"{key}.lr_dynamics", "must be > 0")
        check(self.lr_policy > 0, f"{key}.lr_policy", "must be > 0")
        check(self.lr_policy_final >= 0, f"{key}.lr_policy_final", "must be >= 0 (0: constant lr_policy)")
        check(self.precision in ("fp32", "bf16"), f"{key}.precision",
              f"must be 'fp32' or 'bf16', got {self.precision!r}")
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
        check(0 <= self.warmup_fraction <= 1, f"{key}.warmup_fraction", f"must be in [0, 1], got {self.warmup_fraction}")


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
    (benchmarks/RESULTS.md, "Frozen policy on held-out seeds")."""

    def validate(self, key: str) -> None:
        check(self.filters >= 1, f"{key}.filters", f"must be >= 1, got {self.filters}")
        check(self.ensemble_size >= 1, f"{key}.ensemble_size", f"must be >= 1, got {self.ensemble_size}")
        check(0 <= self.leaky_slope < 1, f"{key}.leaky_slope", "must be in [0, 1)")
        check(self.policy_bound > 0, f"{key}.policy_bound", "must be > 0")
        check(self.policy_head in ("tanh", "clamp"), f"{key}.policy_head",
              f"must be 'tanh' or 'clamp', got {self.policy_head!r}")
        check(self.linear_path_fit_episodes >= 0, f"{key}.linear_path_fit_episodes",
              f"must be >= 0, got {self.linear_path_fit_episodes}")
        check(self.linear_path or self.linear_path_fit_episodes == 0, f"{key}.linear_path_fit_episodes",
              "needs nn.linear_path = true")
        check(self.linear_path_refit_episodes >= 0, f"{key}.linear_path_refit_episodes",
              f"must be >= 0, got {self.linear_path_refit_episodes}")
        check(self.linear_path_refit_episodes == 0 or self.linear_path_fit_episodes > 0,
              f"{key}.linear_path_refit_episodes", "needs nn.linear_path_fit_episodes > 0 (a first fit)")
        check(self.linear_path_levels >= 0, f"{key}.linear_path_levels", f"must be >= 0, got {self.linear_path_levels}")
        check(self.linear_path_levels == 0 or self.linear_path_fit_episodes > 0, f"{key}.linear_path_levels",
              "needs nn.linear_path = true and nn.linear_path_fit_episodes > 0 (the levels come from the fit)")
        check(self.linear_path_fit_threads >= 0, f"{key}.linear_path_fit_threads",
              f"must be >= 0, got {self.linear_path_fit_threads}")
        check(self.rollout in ("mean", "member0", "members"), f"{key}.rollout",
              f"must be 'mean', 'member0' or 'members', got {self.rollout!r}")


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
            check(v == "cpu" or v == "cuda" or v.startswith("cuda:") or v == "mps", f"{key}.{f}",
                  f"must be 'cpu', 'cuda', 'cuda:N' or 'mps', got {v!r}")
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
            out += [f for f in ("respawn", "max_respawns", "pin_cores") if getattr(self, f) != getattr(d, f)]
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
        check(self.mode in ("sync", "thread", "process"), f"{key}.mode",
              f"must be 'sync', 'thread' or 'process', got {self.mode!r}")
        check(self.hz >= 0, f"{key}.hz", "must be >= 0")
        check(self.worker_threads >= 0, f"{key}.worker_threads", "must be >= 0")
        check(self.max_respawns >= 0, f"{key}.max_respawns", "must be >= 0")
        check(self.max_norm_factor >= 0, f"{key}.max_norm_factor", "must be >= 0")
        check(self.guard_factor > 1, f"{key}.guard_factor", "must be > 1")
        check(self.guard_frames >= 1, f"{key}.guard_frames", "must be >= 1")
        check(self.guard_first_factor == 0 or self.guard_first_factor > 1, f"{key}.guard_first_factor",
              "must be 0 (same as guard_factor) or > 1")
        check(self.guard_fast_factor == 0 or self.guard_fast_factor > 1, f"{key}.guard_fast_factor",
              "must be 0 (off) or > 1")
        check(self.guard_fast_frames >= 1, f"{key}.guard_fast_frames", "must be >= 1")
        check(self.guard_free_fast_factor == 0 or self.guard_free_fast_factor > 1, f"{key}.guard_free_fast_factor",
              "must be 0 (off) or > 1")
        check(0 <= self.guard_late_fraction < 1, f"{key}.guard_late_fraction", "must be in [0, 1) (0: off)")
        check(self.guard_late_window >= 10, f"{key}.guard_late_window", "must be >= 10")
        check(self.guard_settle >= 0, f"{key}.guard_settle", "must be >= 0")
        check(self.compile in ("none", "script", "compile"), f"{key}.compile",
              f"must be 'none', 'script' or 'compile', got {self.compile!r}")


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
        check(self.dm_on_exit in ("zero", "hold"), f"{key}.dm_on_exit",
              f"must be 'zero' or 'hold', got {self.dm_on_exit!r}")
        check(self.warmup_max_ratio == 0 or self.warmup_max_ratio > 1, f"{key}.warmup_max_ratio",
              "must be 0 (no bound) or > 1")


@dataclass
class PO4AOConfig:
    """Every PO4AO setting; defaults are the paper's (Table 1)."""

    preset: str = "paper"
    """Name of the preset these values started from (informational)."""
    rl: RLConfig = field(default_factory=RLConfig)
    training: TrainingConfig = field(default_factory=TrainingConfig)
    mdp: MDPConfig = field(default_factory=MDPConfig)
    replay: ReplayConfig = field(default_factory=ReplayConfig)
    integrator: IntegratorConfig = field(default_factory=IntegratorConfig)
    nn: NNConfig = field(default_factory=NNConfig)
    device: DeviceConfig = field(default_factory=DeviceConfig)
    realtime: RealtimeConfig = field(default_factory=RealtimeConfig)
    safety: SafetyConfig = field(default_factory=SafetyConfig)

    def validate(self, key: str) -> None:
        check(self.mdp.n_history < self.rl.episode_length - 1, "mdp.n_history",
              f"must be shorter than the episode ({self.rl.episode_length} frames)")
        check(self.nn.linear_path_fit_episodes <= self.rl.episodes, "nn.linear_path_fit_episodes",
              f"must be <= rl.episodes = {self.rl.episodes}, or the fit never happens")
        check(self.nn.linear_path_levels <= self.mdp.n_history + 1, "nn.linear_path_levels",
              f"must be <= mdp.n_history + 1 = {self.mdp.n_history + 1} (at most k - d + 2 for a delay of d frames)")


def _paper_method(c: PO4AOConfig) -> PO4AOConfig:
    """The method as published, where po4ao's defaults deviate (each a named option)."""
    c.nn.policy_skip = False  # the paper: a plain CNN followed by P_m
    c.nn.policy_head = "clamp"  # reference implementation: hard limit ±0.08 (the text gives none)
    c.nn.policy_bound = 0.08
    c.nn.rollout = "member0"  # reference implementation: rollouts scored on member 0
    c.nn.input_scaling = False  # reference implementation: raw inputs
    c.nn.predict_delta = False  # the paper: the model predicts o_{t+1}
    c.training.lr_policy = 1e-3  # reference implementation: Adam 1e-3, no gradient clipping
    c.training.grad_clip = 0.0
    return c


def _paper() -> PO4AOConfig:
    return _paper_method(PO4AOConfig(preset="paper"))


def _full() -> PO4AOConfig:
    return PO4AOConfig(preset="full")


def _cpu_paper() -> PO4AOConfig:
    c = _paper_method(_cpu())
    c.preset = "cpu-paper"
    c.replay.replay_episodes = 20  # Table 1
    return c


def _cpu() -> PO4AOConfig:
    c = PO4AOConfig(preset="cpu")
    c.mdp.n_history = 16
    c.nn.filters = 16
    c.nn.ensemble_size = 3
    c.training.batch_size = 16
    c.rl.warmup_episodes = 10
    c.replay.warmup_buffer_episodes = 10
    c.rl.episodes = 50
    c.replay.replay_episodes = 50  # the whole run: a frozen policy then holds its gain (see the docstring)
    return c


def _cpu_path() -> PO4AOConfig:
    c = _cpu()
    c.preset = "cpu-path"
    c.mdp.n_history = 24  # the fitted law's history: at k = 16 it stays ~3 % behind the MIMO predictor
    c.nn.linear_path = True
    c.nn.linear_path_fit_episodes = 30
    c.nn.linear_path_refit_episodes = 10
    c.nn.linear_path_levels = 4
    c.nn.linear_path_fit_threads = 2  # sync mode: the loop waits for the fit, both cores serve it
    return c


def _quick() -> PO4AOConfig:
    c = _cpu()
    c.preset = "quick"
    c.rl.episode_length = 300
    c.rl.warmup_episodes = 4
    c.replay.warmup_buffer_episodes = 4
    c.rl.episodes = 12
    c.training.warmup_dynamics_steps = 200
    c.training.warmup_policy_steps = 100
    c.training.dynamics_steps = 20
    c.training.policy_steps = 10
    c.integrator.scan_frames = 500
    return c


PRESETS = {"paper": _paper, "full": _full, "cpu": _cpu, "cpu-paper": _cpu_paper, "cpu-path": _cpu_path,
           "quick": _quick}
"""Preset name -> factory of a fresh :class:`PO4AOConfig`."""


def get_preset(name: str, overrides: list[str] | None = None) -> PO4AOConfig:
    """Preset ``name`` with ``section.key=value`` overrides, validated."""
    if name not in PRESETS:
        raise ConfigError("preset", f"unknown preset {name!r} (known: {', '.join(PRESETS)})")
    c = PRESETS[name]()
    validate(c)
    return apply_overrides(c, overrides) if overrides else copy.deepcopy(c)
