"""The run directory's schema (``config.toml``: :class:`RunConfig`) and its one loader.

Every reader of a run directory (``po4ao run --resume``, ``po4ao evaluate``, ``po4ao
export-onnx``) opens it with :func:`open_run`, so none of them imports the main job.
The files themselves (locks, atomic writes, metrics, checkpoints) are
:class:`po4ao.runs.RunDir`'s.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

from ..config import check, load_toml, to_dict
from ..learning.config import PO4AOConfig
from ..runs import CheckpointError, RunDir
from ..sim.scenarios import Scenario

__all__ = [
    "RunSpec",
    "RunConfig",
    "MAX_SEED",
    "CONFIG_HEADER",
    "split_overrides",
    "read_config",
    "open_run",
    "gain_scan_case",
    "resumable_episode",
    "reference_problem",
    "reference_key",
    "first_missing",
    "leave_as_found",
]

MAX_SEED = 2**62
"""Largest seed (the noise and sampling generators use offsets of it, which must stay in int64)."""

CONFIG_HEADER = "po4ao run configuration (resolved); edit and pass to --config, or resume with --resume"
"""First line of every run directory's config.toml."""


@dataclass
class RunSpec:
    """What is run, beyond the hyper-parameters and the physics."""

    scenario: str = "ghost-like"
    """Scenario preset the physics started from."""
    backend: str = "embedded"
    """Plant backend: embedded | oopao | package.module:Factory | an entry point of group po4ao.backends
    ("python": a plant object given to ``po4ao.run``, which only Python can rebuild)."""
    bench: str = ""
    """Bench description file passed to backends that take one ("" for none)."""
    backend_args: list[str] = field(default_factory=list)
    """More keyword arguments of the backend's factory, ``KEY=VALUE`` with TOML values (``--backend-arg``)."""
    seed: int = 0
    """Seed of the plant (turbulence, noise) and of PO4AO (networks, sampling, exploration)."""
    checkpoint_every: int = 5
    """Episodes between checkpoints (a checkpoint is also written at the end)."""
    pretrained: str = ""
    """Run directory whose trained models and buffers started this run ("" for none: a warm-up)."""
    heldout_frames: int = 0
    """Frames per held-out seed on which the final policy, frozen, is compared with the integrator
    after training (0: none; ``po4ao run`` and ``po4ao.run`` use 5000)."""
    heldout_seeds: list[int] = field(default_factory=list)
    """Held-out turbulence/noise seeds ([] = seed + 1000 and seed + 1001)."""
    n_modes: int = 0
    """Modes the policy controls when they are not ``scenario.control.n_modes`` (a plant object, a
    plugin backend: written by the job; 0 = the scenario's)."""
    gain_scan_seed: int = -1
    """Seed of the gain scan that found ``po4ao.integrator.gain`` (-1: the gain was given, not scanned).
    A new run whose seed or case differs from the scan's scans again."""
    gain_scan_case: str = ""
    """Hash of the rest of what that scan depended on (:func:`gain_scan_case`: physics, plant, leak,
    scan frames)."""

    def validate(self, key: str) -> None:
        check(bool(self.backend), f"{key}.backend", "must name a backend")
        from ..backends import parse_backend_args

        parse_backend_args(self.backend_args, f"{key}.backend_args")
        check(0 <= self.heldout_frames <= 10**7, f"{key}.heldout_frames", "must be in 0..10**7")
        check(
            all(0 <= x <= MAX_SEED and x != self.seed for x in self.heldout_seeds),
            f"{key}.heldout_seeds",
            "must be seeds in 0..2**62 other than the training seed",
        )
        check(self.checkpoint_every >= 1, f"{key}.checkpoint_every", "must be >= 1")
        check(0 <= self.seed <= MAX_SEED, f"{key}.seed", f"must be in 0..2**62, got {self.seed}")
        check(self.n_modes >= 0, f"{key}.n_modes", f"must be >= 0, got {self.n_modes}")
        check(
            -1 <= self.gain_scan_seed <= MAX_SEED,
            f"{key}.gain_scan_seed",
            f"must be -1 (not scanned) or a seed in 0..2**62, got {self.gain_scan_seed}",
        )


@dataclass
class RunConfig:
    """Everything a run directory's config.toml holds."""

    run: RunSpec = field(default_factory=RunSpec)
    po4ao: PO4AOConfig = field(default_factory=PO4AOConfig)
    scenario: Scenario = field(default_factory=Scenario)


def gain_scan_case(cfg: RunConfig, plant_label: str) -> str:
    """Everything a gain scan's result depends on besides its seed, hashed.

    The physics (the whole scenario), the plant (backend, bench file, ``plant_label``), the
    integrator's leak and the scan's frames per gain; not the devices, the threads or the
    PO4AO settings, which do not move the best gain.
    """
    d = {
        "scenario": to_dict(cfg.scenario),
        "backend": cfg.run.backend,
        "bench": cfg.run.bench,
        "plant": plant_label,
        "leak": cfg.po4ao.integrator.leak,
        "frames": cfg.po4ao.integrator.scan_frames,
        "version": 1,
    }
    if cfg.run.backend_args:  # only when given: the hashes of runs without them are unchanged
        d["backend_args"] = list(cfg.run.backend_args)
    return hashlib.sha256(json.dumps(d, sort_keys=True, default=str).encode()).hexdigest()[:16]


def split_overrides(items: list[str]) -> tuple[list[str], list[str]]:
    """Route ``section.key=value`` items to the scenario or to the PO4AO config.

    The section names are read from the two dataclasses (no hand-kept list);
    ``scenario.`` and ``po4ao.`` prefixes are also accepted.  An unknown section stays
    with the PO4AO config, whose loader names it in its error.
    """
    scen_sections = {f.name for f in dataclasses.fields(Scenario)}
    scen, po = [], []
    for it in items:
        key = it.split("=", 1)[0].strip()
        head, _, rest = key.partition(".")
        if head == "scenario":
            scen.append(it.split(".", 1)[1])
        elif head == "po4ao":
            po.append(it.split(".", 1)[1])
        elif head in scen_sections:
            scen.append(it)
        else:
            po.append(it)
    return scen, po


def read_config(path: str | Path) -> RunConfig:
    """A :class:`RunConfig` from a TOML file (a run's config.toml, or one written by hand), validated.

    Raises
    ------
    po4ao.config.ConfigError
        The file is missing or not TOML, or a key is unknown or invalid (the message names
        the file and the dotted key).
    """
    return load_toml(RunConfig, path)


def open_run(run_dir: str | Path) -> tuple[RunDir, RunConfig]:
    """Open an existing run directory and load its configuration.

    Returns
    -------
    (RunDir, RunConfig)
        The directory (not locked, nothing created) and its config.toml.

    Raises
    ------
    po4ao.runs.RunDirError
        ``run_dir`` is not a directory.
    po4ao.runs.CheckpointError
        It has no config.toml, so it is not a run directory.
    po4ao.config.ConfigError
        The config.toml is invalid (the message names the file and the key).
    """
    rd = RunDir(run_dir, create=False)
    if not rd.config_path.exists():
        raise CheckpointError(f"{rd.config_path}: no config.toml, {rd.path} is not a run directory")
    return rd, read_config(rd.config_path)


def resumable_episode(rd: RunDir, cfg: RunConfig, pretrained: bool) -> int | None:
    """The episode a run directory's checkpoint is at, checked against its config and metrics.

    Returns None where there is no checkpoint yet (the run starts from the beginning).

    Raises
    ------
    po4ao.runs.CheckpointError
        The checkpoint's ``episode`` is not a count of episodes done, or metrics.jsonl does not
        hold exactly the episodes before it (nothing in the directory was changed).
    po4ao.config.ConfigError
        ``rl.episodes`` asks for fewer episodes than the checkpoint has done.
    """
    from ..config import ConfigError
    from ..runs import load_checkpoint_file

    if not rd.checkpoint_path.exists():
        return None
    rl = cfg.po4ao.rl
    ck_episode = load_checkpoint_file(rd.checkpoint_path).get("episode", 0)
    total = rl.warmup_episodes + rl.episodes
    first = rl.warmup_episodes if pretrained else 0
    if isinstance(ck_episode, bool) or not isinstance(ck_episode, int) or ck_episode < first:
        raise CheckpointError(
            f"{rd.checkpoint_path}: 'episode' is {ck_episode!r}, not a count of episodes "
            f"done (an integer >= {first}); nothing was changed"
        )
    if ck_episode > total:
        raise ConfigError(
            "rl.episodes",
            f"{rl.episodes} PO4AO episodes asked, but the checkpoint "
            f"in {rd.path} is at episode {ck_episode} ({ck_episode - rl.warmup_episodes} "
            f"PO4AO episodes done): give --episodes >= "
            f"{ck_episode - rl.warmup_episodes}; nothing was changed",
        )
    # the metrics must hold every episode the checkpoint has done (rows after it are dropped)
    rows = rd.read_metrics(tolerate_torn_tail=True)
    want = list(range(first, ck_episode))
    have = [r.get("episode") if isinstance(r, dict) else None for r in rows[: len(want)]]
    if have != want:
        raise CheckpointError(
            f"{rd.metrics_path}: the checkpoint is at episode {ck_episode} but the file holds "
            + (
                f"{len(rows)} of its {len(want)} rows"
                if len(rows) < len(want)
                else f"episodes {_span(have)} where {_span(want)} belong"
            )
            + " (restore the file, or start a new run); nothing was changed"
        )
    return ck_episode


def _span(eps: list) -> str:
    if not eps:
        return "none"
    return f"{eps[0]}..{eps[-1]}" if eps == list(range(eps[0], eps[0] + len(eps))) else str(eps[:6])[:-1] + ", ...]"


def reference_problem(d, key: str, n_ref: int) -> str | None:
    """Why a cached integrator.json cannot be used for this run (None: it can).

    ``key`` is the hash of everything the reference depends on; ``n_ref`` its episodes.
    """
    if not isinstance(d, dict):
        return f"is not a JSON object (a {type(d).__name__})"
    if d.get("key") != key:
        return None if "key" not in d else "belongs to another configuration (its key differs)"
    for name in ("mean_obs_sq", "cum_obs_sq"):
        v = d.get(name)
        if (
            not isinstance(v, list)
            or len(v) != n_ref
            or not all(isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in v)
        ):
            return f"has no valid {name!r} ({n_ref} finite numbers expected)"
    for name in ("residual_rms_nm", "strehl"):
        if name in d and (not isinstance(d[name], list) or len(d[name]) != n_ref):
            return f"has a malformed {name!r}"
    return None


def reference_key(cfg: RunConfig, label: str, gain: float, n_ref: int, first_episode: int) -> str:
    """Everything the integrator reference depends on, hashed (a cached integrator.json must match it)."""
    d = {
        "scenario": to_dict(cfg.scenario),
        "backend": cfg.run.backend,
        "bench": cfg.run.bench,
        "plant": label,
        "seed": cfg.run.seed,
        "gain": gain,
        "leak": cfg.po4ao.integrator.leak,
        "episodes": n_ref,
        "episode_length": cfg.po4ao.rl.episode_length,
        "first_episode": first_episode,
        "device": cfg.po4ao.device.inference,
        "version": 1,
    }
    if cfg.run.backend_args:
        d["backend_args"] = list(cfg.run.backend_args)
    return hashlib.sha256(json.dumps(d, sort_keys=True, default=str).encode()).hexdigest()[:20]


def first_missing(path: Path) -> Path | None:
    """The topmost of ``path`` and its parents that does not exist (what ``mkdir(parents=True)`` creates), or None."""
    missing = None
    for p in (path, *path.parents):
        if p.exists():
            break
        missing = p
    return missing


def leave_as_found(out: Path, before: set, created: Path | None) -> None:
    """Remove the files a refused run created in ``out`` (never one that was there), then the directories it made."""
    if out.is_dir():
        for f in out.iterdir():
            if f.name not in before and not f.is_dir():
                try:
                    f.unlink()
                except OSError:
                    pass
    if created is not None:
        for d in (out, *out.parents):
            try:
                d.rmdir()  # only if empty
            except OSError:
                break
            if d == created:
                break
