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

The run-time sections, :class:`RealtimeConfig` and :class:`SafetyConfig` (with
:func:`parse_pin_cores`), live in :mod:`po4ao.learning.config_realtime` and are re-exported here.
"""

from __future__ import annotations

import importlib.resources
import tomllib
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from typing import Any, Literal

from ..config import ConfigError, apply_overrides, apply_values, check
from ..telemetry.config import TelemetryConfig
from .config_realtime import RealtimeConfig, SafetyConfig, parse_pin_cores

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
    the CNN learns a correction to it).  With ``linear_path_fit_episodes``, only from the first
    fit on (the fitted law learning through the model's rollouts) and not while a change has
    taken the path off; without a fit, from the start.  Not a default: trained from zero
    before its fit, it drove a `cpu-path` run on ghost-like to divergence
    (docs/notes/2026-12-25-trainable-path.md)."""
    linear_path_levels: int = 0
    """With ``linear_path`` and ``linear_path_fit_episodes``: the fitted law also uses the
    pseudo-open-loop *levels* ``p_s = o_s + v_{s-d}`` of the last N frames, not only their
    increments (:mod:`po4ao.control.state_linear`), so the path also reads the DM command
    v_{t-1} (which the replay buffers then record too: memory as for the observations).
    At most ``k - d + 2``; 0: increments only."""
    linear_path_fallback: str = "snapshot"
    """With ``linear_path``: the CNN-only policy that the path supervisor hands control to
    (:mod:`po4ao.agent.path_guard`).  ``"snapshot"``: the policy as it was before the path's
    first fit; ``"trained"``: that policy trained on beside the path's policy, one step on the
    same windows after each of its policy steps (about 1.8x the policy steps' time once the
    path is on), so that the fallback is as trained as the run."""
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
            self.linear_path_fallback in ("snapshot", "trained"),
            f"{key}.linear_path_fallback",
            f"must be 'snapshot' or 'trained', got {self.linear_path_fallback!r}",
        )
        check(
            self.linear_path or self.linear_path_fallback == "snapshot",
            f"{key}.linear_path_fallback",
            "'trained' needs nn.linear_path = true",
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
