"""The main job: best-gain integrator, then PO4AO, on the same plant, seed and frames.

:func:`run_job` is what ``po4ao run`` executes; :func:`run` is the same job on a plant
object the user built (``po4ao.run(plant, ...)``).  Both are library functions, so tests
and experiments call them directly.
"""

from __future__ import annotations

import contextlib
import json
import math
import signal
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import torch

from ..agent import PO4AOAgent
from ..agent.agent import COUNTER_KEYS
from ..backends import BACKENDS, make_plant
from ..config import ConfigError, as_int, check, device_problem, load_toml, to_toml
from ..control.integrator import IntegratorController
from ..learning.config import PO4AOConfig, get_preset
from ..loop import ControlLoop, release_plant
from ..pipeline import check_n_modes, check_pipeline
from ..runs import CheckpointError, RunDir, atomic_write_text
from ..sim.scenarios import Scenario
from .gain_scan import gain_scan

__all__ = ["RunSpec", "RunConfig", "run_job", "run", "summarise", "split_overrides", "device_problem", "MAX_SEED"]

MAX_SEED = 2**62
"""Largest seed (the noise and sampling generators use offsets of it, which must stay in int64)."""


@dataclass
class RunSpec:
    """What is run, beyond the hyper-parameters and the physics."""

    scenario: str = "ghost-like"
    """Scenario preset the physics started from."""
    backend: str = "embedded"
    """Plant backend: embedded | oopao | package.module:Factory | an entry point of group po4ao.backends."""
    bench: str = ""
    """Bench description file passed to backends that take one ("" for none)."""
    seed: int = 0
    """Seed of the plant (turbulence, noise) and of PO4AO (networks, sampling, exploration)."""
    checkpoint_every: int = 5
    """Episodes between checkpoints (a checkpoint is also written at the end)."""
    pretrained: str = ""
    """Run directory whose trained models and buffers started this run ("" for none: a warm-up)."""
    heldout_frames: int = 0
    """Frames per held-out seed on which the final policy, frozen, is compared with the integrator
    after training (0: none; ``po4ao run`` uses 5000)."""
    heldout_seeds: list[int] = field(default_factory=list)
    """Held-out turbulence/noise seeds ([] = seed + 1000 and seed + 1001)."""

    def validate(self, key: str) -> None:
        check(bool(self.backend), f"{key}.backend", "must name a backend")
        check(0 <= self.heldout_frames <= 10**7, f"{key}.heldout_frames", "must be in 0..10**7")
        check(all(0 <= x <= MAX_SEED and x != self.seed for x in self.heldout_seeds), f"{key}.heldout_seeds",
              "must be seeds in 0..2**62 other than the training seed")
        check(self.checkpoint_every >= 1, f"{key}.checkpoint_every", "must be >= 1")
        check(0 <= self.seed <= MAX_SEED, f"{key}.seed", f"must be in 0..2**62, got {self.seed}")


@dataclass
class RunConfig:
    """Everything a run directory's config.toml holds."""

    run: RunSpec = field(default_factory=RunSpec)
    po4ao: PO4AOConfig = field(default_factory=PO4AOConfig)
    scenario: Scenario = field(default_factory=Scenario)


def split_overrides(items: list[str]) -> tuple[list[str], list[str]]:
    """Route ``section.key=value`` items to the scenario or to the PO4AO config.

    The section names are read from the two dataclasses (no hand-kept list);
    ``scenario.`` and ``po4ao.`` prefixes are also accepted.  An unknown section stays
    with the PO4AO config, whose loader names it in its error.
    """
    import dataclasses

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


def _integrator_reference(make, gain, leak, seed, episodes, T, progress):
    """Per-episode cumulative and mean ‖o‖² of the best-gain integrator over ``episodes`` x ``T`` frames."""
    plant = make(1)
    loop = ControlLoop(plant, leak=leak)
    loop.reset(seed)
    res = loop.run(IntegratorController(gain), episodes * T, progress=progress)
    from .gain_scan import loop_closed

    closed = bool(loop_closed(res)[0])
    s = res.obs_sq[:, 0].double().view(episodes, T)
    out = {"gain": gain, "episodes": episodes, "episode_length": T, "cum_obs_sq": s.sum(1).tolist(),
           "mean_obs_sq": s.mean(1).tolist(), "fps": res.frames / res.wall_s}
    if res.residual_rms_nm is not None:
        r = res.residual_rms_nm[:, 0].double().view(episodes, T)
        out["residual_rms_nm"] = r.pow(2).mean(1).sqrt().tolist()
    if res.strehl is not None:
        out["strehl"] = res.strehl[:, 0].double().view(episodes, T).mean(1).tolist()
    return out, closed


def summarise(rows: list[dict], ref: dict, warmup_episodes: int, first_episode: int = 0) -> dict:
    """Compare PO4AO episodes with the integrator on the same episodes.

    ``po4ao_residual`` and ``integrator_residual`` are mean ‖o‖² per frame over the last
    20% of the PO4AO episodes; ``frames_to_beat_integrator`` is the frame count (warm-up
    included) at the end of the first PO4AO episode below the integrator on the same
    turbulence; ``frames_to_90pct`` the same for 90% of the final gain.
    """
    po = [r for r in rows if r["phase"] in ("po4ao", "integrator")]
    if not po:
        return {"po4ao_episodes": 0}
    iv = ref["mean_obs_sq"]

    def ref_of(r):
        return iv[r["episode"] - first_episode]

    n_last = max(1, math.ceil(0.2 * len(po)))
    last = po[-n_last:]
    po_res = sum(r["mean_obs_sq"] for r in last) / n_last
    int_res = sum(ref_of(r) for r in last) / n_last
    final_gain = int_res - po_res
    beat = next((r["frames_total"] for r in po if r["mean_obs_sq"] < ref_of(r)), None)
    p90 = None
    if final_gain > 0:
        p90 = next((r["frames_total"] for r in po if ref_of(r) - r["mean_obs_sq"] >= 0.9 * final_gain), None)
    first = po[0]
    out = {
        "po4ao_episodes": len(po), "last_episodes_scored": n_last,
        "integrator_residual": int_res, "po4ao_residual": po_res,
        "ratio": int_res / po_res if po_res > 0 else float("inf"),
        "first_episode_ratio": ref_of(first) / first["mean_obs_sq"] if first["mean_obs_sq"] > 0 else None,
        "frames_to_beat_integrator": beat, "frames_to_90pct": p90,
        "train_s_per_episode": sum(r.get("train_s", 0.0) for r in po) / len(po),
    }
    if "residual_rms_nm" in last[0] and "residual_rms_nm" in ref:
        out["po4ao_residual_rms_nm"] = math.sqrt(sum(r["residual_rms_nm"] ** 2 for r in last) / n_last)
        out["integrator_residual_rms_nm"] = math.sqrt(
            sum(ref["residual_rms_nm"][r["episode"] - first_episode] ** 2 for r in last) / n_last)
    if "strehl" in last[0] and "strehl" in ref:
        out["po4ao_strehl"] = sum(r["strehl"] for r in last) / n_last
        out["integrator_strehl"] = sum(ref["strehl"][r["episode"] - first_episode] for r in last) / n_last
    return out


LATE_WARN = 0.05
"""Fraction of late PO4AO frames above which the job says the machine does not keep up."""


def headline(summary: dict) -> dict:
    """Which figure leads (the true residual wherever the plant reports it) and whether ‖o‖² disagrees with it.

    Returns ``headline_metric`` (``"true_residual"`` or ``"obs_sq"``), ``headline_ratio``
    (the integrator's residual variance over PO4AO's, or the ‖o‖² ratio) and, when the two
    ratios fall on opposite sides of 1 or differ by more than a factor 1.5,
    ``metrics_disagree``: a sentence saying so.
    """
    ratio, rms = summary.get("ratio"), summary.get("rms_ratio")
    if rms is None or ratio is None:
        return {"headline_metric": "obs_sq", "headline_ratio": ratio}
    out = {"headline_metric": "true_residual", "headline_ratio": rms}
    opposite = (ratio > 1) != (rms > 1)
    if opposite or max(ratio, rms) > 1.5 * min(ratio, rms):
        out["metrics_disagree"] = (f"the ‖o‖² ratio ({ratio:.2f}) and the true-residual variance ratio ({rms:.2f}) "
                                   + ("disagree on which controller is better" if opposite else
                                      "differ by more than 1.5x")
                                   + ": the WFS measurement is not the residual here (noise, aliasing, "
                                     "late frames, a misregistered DM); trust the true residual")
    return out


def frame_accounting(rows: list[dict]) -> dict:
    """Run totals of the per-episode frame accounting (a plant with ``frame_counters``), PO4AO episodes apart.

    Keys: each counter summed over all episodes, ``late_fraction`` (late PO4AO frames over
    PO4AO frames), ``bridge_frames`` (frames the integrator closed
    the loop between episodes) and ``frame_jitter_us`` (mean over episodes).
    """
    out: dict = {}
    for k in COUNTER_KEYS + ("bridge_frames",):
        if any(k in r for r in rows):
            out[k] = sum(int(r.get(k, 0)) for r in rows)
    po = [r for r in rows if r.get("phase") != "warmup" and "late_fraction" in r]
    if po:  # every episode has T frames: the mean of the fractions is the fraction of frames
        out["late_fraction"] = sum(r["late_fraction"] for r in po) / len(po)
    jit = [r["frame_jitter_us"] for r in rows if "frame_jitter_us" in r]
    if jit:
        out["frame_jitter_us"] = sum(jit) / len(jit)
    return out


def _divergent_episodes(rows: list[dict], factor: float = 1.5) -> list[int]:
    """PO4AO episodes whose mean ‖o‖² exceeds ``factor`` x the previous episode's (issue 9's definition)."""
    out = []
    for prev, r in zip(rows, rows[1:]):
        if r.get("phase") != "warmup" and prev.get("mean_obs_sq", 0) > 0 and \
                r.get("mean_obs_sq", 0) > factor * prev["mean_obs_sq"]:
            out.append(int(r["episode"]))
    return out


def _peak_ratio(rows: list[dict], episodes: set[int]) -> float | None:
    """Highest ``peak_obs_sq / guard_reference`` over ``episodes`` (None without the fields)."""
    vals = [r["peak_obs_sq"] / r["guard_reference"] for r in rows
            if r["episode"] in episodes and r.get("peak_obs_sq") is not None
            and 0 < r.get("guard_reference", 0) < math.inf]
    return max(vals) if vals else None


def _progress(total, desc, enabled):
    if not enabled:
        return None
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit="frame", file=sys.stderr, disable=None, leave=False)


def run_job(cfg: RunConfig | None, out: str | Path, resume: bool = False, pretrained: str | Path | None = None,
            progress: bool = True, log=None, plant=None, n_modes: int | None = None, overwrite: bool = False,
            plant_wrapper=None) -> dict:
    """Run (or resume) the main job in run directory ``out``; returns the summary.

    Parameters
    ----------
    cfg : RunConfig or None
        Configuration of a new run; None with ``resume=True`` reads ``out/config.toml``
        (with ``resume``, only ``rl.episodes`` and the ``realtime`` section of ``cfg`` are
        taken: extending a run and changing how it runs are allowed).
    out : path
        Run directory.  A new run refuses a directory that already holds one, unless
        ``overwrite`` (which removes po4ao's files there first).
    resume : bool
        Continue the run in ``out`` from its last checkpoint (bit-identical on the
        embedded simulator).  Nothing in the directory changes until the checkpoint has
        loaded and matches.
    pretrained : path, optional
        Run directory whose trained models and buffers start this run; no warm-up.
    plant : Pipeline, optional
        A plant object to control instead of building one from ``cfg.scenario`` and
        ``cfg.run.backend`` (batch 1; the gain scan, the integrator reference and PO4AO
        all run on it, each after ``reset(seed)``).
    n_modes : int, optional
        With ``plant``: the policy's controlled modes (default all of ``plant.grid``'s).
    overwrite : bool
        Replace the run in ``out`` (new runs only).
    plant_wrapper : callable, optional
        ``plant_wrapper(plant, role) -> plant`` applied to every plant the job uses, ``role``
        one of ``"gain scan"``, ``"po4ao"``, ``"integrator"`` (the reference) and ``"held-out"``:
        experiments (:mod:`po4ao.jobs.experiment`) instrument them (a science camera, a
        misregistration schedule) without another copy of the job.

    Returns
    -------
    dict
        The summary; ``{"interrupted": True, ...}`` after a Ctrl-C (the directory is
        resumable with ``resume=True``).

    Notes
    -----
    Steps: (1) the best integrator gain for this exact case (a gain scan unless
    ``po4ao.integrator.gain`` is set); (2) the integrator on the same turbulence (same
    seed, same frames) as the reference; (3) PO4AO (:class:`~po4ao.agent.PO4AOAgent`);
    (4) the summary and the learning-curve figure.  The directory is locked for the
    duration (a second process on it gets an error naming the holder).
    """
    log = log or (lambda msg: print(msg, file=sys.stderr))
    if resume and overwrite:
        raise ConfigError("overwrite", "--overwrite and --resume exclude each other")
    if resume and not Path(out).is_dir():
        what = "is not a directory" if Path(out).exists() else "no such directory"
        raise CheckpointError(f"{out}: {what}, so not a run directory to resume")
    rd = RunDir(out, create=not resume)
    rd.lock("po4ao run --resume" if resume else "po4ao run")
    # the (role, plant) pairs the job built, and safety.dm_on_exit once the config is read
    exit_state = {"plants": [], "how": "zero"}
    try:
        with _sigterm_interrupts():
            gone = rd.clean_temporaries()
            if gone:
                log(f"removed {len(gone)} temporary file(s) left by an interrupted write in {rd.path}")
            return _run_locked(rd, cfg, resume, pretrained, progress, log, plant, n_modes, overwrite,
                               plant_wrapper, exit_state)
    except BaseException as e:
        exit_state["error"] = e
        raise
    finally:
        try:
            _release(exit_state, log)
        finally:
            rd.unlock()


def _plant_label(plant, default: str) -> str:
    """A plugin plant's name for logs, titles and summaries: its ``name``, its bench file's, or ``default``."""
    name = getattr(plant, "name", None)
    if isinstance(name, str) and name:
        return name
    path = getattr(getattr(plant, "bench", None), "path", None)
    return f"bench {Path(path).name}" if path else default


def _delay_text(delay) -> str:
    """``"2 frames"``, or ``"unknown"`` for a plant that does not know its delay (a bench: po4ao rtc check)."""
    return f"{delay} frames" if delay is not None else "unknown (po4ao rtc check measures it)"


def _span(eps: list) -> str:
    if not eps:
        return "none"
    return f"{eps[0]}..{eps[-1]}" if eps == list(range(eps[0], eps[0] + len(eps))) else str(eps[:6])[:-1] + ", ...]"


def _reference_problem(d, key: str, n_ref: int) -> str | None:
    """Why a cached integrator.json cannot be used for this run (None: it can)."""
    if not isinstance(d, dict):
        return f"is not a JSON object (a {type(d).__name__})"
    if d.get("key") != key:
        return None if "key" not in d else "belongs to another configuration (its key differs)"
    for name in ("mean_obs_sq", "cum_obs_sq"):
        v = d.get(name)
        if not isinstance(v, list) or len(v) != n_ref or not all(
                isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in v):
            return f"has no valid {name!r} ({n_ref} finite numbers expected)"
    for name in ("residual_rms_nm", "strehl"):
        if name in d and (not isinstance(d[name], list) or len(d[name]) != n_ref):
            return f"has a malformed {name!r}"
    return None


def _check_memory(pc: PO4AOConfig, grid_shape: tuple, n_ref: int) -> None:
    """Refuse, before any work, a budget whose preallocated buffers cannot fit in this machine's memory."""
    import os

    try:
        ram = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        return
    px = math.prod(grid_shape)
    T = pc.rl.episode_length
    n_buf = pc.replay.replay_episodes + pc.replay.warmup_buffer_episodes
    buffers = n_buf * (2 * T + 1) * px * 4  # observations and actions, float32
    reference = n_ref * T * 4 * 4  # the integrator reference's per-frame metrics
    if buffers + reference <= ram:
        return
    gb = 1e9
    shape = "x".join(map(str, grid_shape))
    raise ConfigError("", f"the budget does not fit in this machine's {ram / gb:.3g} GB of memory: replay buffers of "
                          f"{pc.replay.replay_episodes} + {pc.replay.warmup_buffer_episodes} episodes "
                          f"(replay.replay_episodes, replay.warmup_buffer_episodes) x {T} frames (rl.episode_length) "
                          f"on a {shape} grid need {buffers / gb:.3g} GB, the integrator reference over {n_ref} "
                          f"episodes (rl.episodes + rl.warmup_episodes) {reference / gb:.3g} GB")


def check_plant_request(scenario: Scenario | None, backend: str, key: str = "run.backend") -> None:
    """Bad input before any work: an unknown or uninstalled backend, or a scenario the embedded one cannot run."""
    from ..backends import resolve_backend

    try:
        resolve_backend(backend)
    except (ValueError, RuntimeError) as e:
        raise ConfigError(key, str(e)) from None
    if scenario is not None and backend == "embedded" and scenario.wfs.kind != "shack-hartmann":
        raise ConfigError("wfs.kind", f"{scenario.wfs.kind!r}: the embedded simulator has only a Shack-Hartmann "
                                      "(use --backend oopao for a pyramid)")


def _reference_key(cfg: RunConfig, label: str, gain: float, n_ref: int, first_episode: int) -> str:
    """Everything the integrator reference depends on, hashed (a cached integrator.json must match it)."""
    import hashlib

    from ..config import to_dict

    d = {"scenario": to_dict(cfg.scenario), "backend": cfg.run.backend, "bench": cfg.run.bench, "plant": label,
         "seed": cfg.run.seed, "gain": gain, "leak": cfg.po4ao.integrator.leak, "episodes": n_ref,
         "episode_length": cfg.po4ao.rl.episode_length, "first_episode": first_episode,
         "device": cfg.po4ao.device.inference, "version": 1}
    return hashlib.sha256(json.dumps(d, sort_keys=True, default=str).encode()).hexdigest()[:20]


def _check_devices(pc: PO4AOConfig) -> None:
    for key, dev in (("device.inference", pc.device.inference), ("device.training", pc.device.training)):
        problem = device_problem(dev)
        if problem:
            raise ConfigError(key, problem)


@contextlib.contextmanager
def _sigterm_interrupts():
    """SIGTERM (kill, a service manager) interrupts the job like Ctrl-C, so its ``finally`` blocks run.

    Only in the main thread, and only where SIGTERM has its default action (an embedding
    program's own handler is kept).  The agent's episodes handle it more gently (the
    episode finishes, then a checkpoint).
    """
    if threading.current_thread() is not threading.main_thread() or \
            signal.getsignal(signal.SIGTERM) is not signal.SIG_DFL:
        yield
        return

    def on_term(signum, frame):
        raise KeyboardInterrupt("SIGTERM")

    signal.signal(signal.SIGTERM, on_term)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, signal.SIG_DFL)


def _release(exit_state: dict, log) -> None:
    """The DM of a bench in its safe state (``safety.dm_on_exit``) when the job ends, however it ends."""
    plants = exit_state["plants"]
    if not plants:
        return
    # every plant the job built for a bench writes the same DM stream; PO4AO's controlled it last (the
    # integrator reference's ran before it), and it followed any re-creation of the streams
    p = next((q for role, q in reversed(plants) if role == "po4ao"), plants[-1][1])
    err = exit_state.get("error")
    why = "" if err is None else f" after {type(err).__name__}" + (f": {err}" if str(err) else "")
    try:
        said = release_plant(p, exit_state["how"])
    except Exception as e:  # noqa: BLE001 - the DM stream itself may be what failed: say so, keep the first error
        log(f"po4ao stopped{why}; could not set the DM to its safe state ({type(e).__name__}: {e}): check the DM")
        return
    if said:
        log(f"po4ao stopped{why}: {said}")


def _run_locked(rd: RunDir, cfg, resume, pretrained, progress, log, plant, n_modes, overwrite,
                plant_wrapper=None, exit_state=None) -> dict:
    from ..config import validate as validate_config
    from ..runs import RunDirError, load_checkpoint_file

    t_start = time.perf_counter()
    header = "po4ao run configuration (resolved); edit and pass to --config, or resume with --resume"
    ck_episode = None
    if resume:
        if not rd.config_path.exists():
            raise CheckpointError(f"{rd.config_path}: no config.toml, {rd.path} is not a run directory")
        saved = load_toml(RunConfig, rd.config_path)
        if cfg is not None:
            saved.po4ao.rl.episodes = cfg.po4ao.rl.episodes  # extending a run is allowed
            saved.po4ao.realtime = cfg.po4ao.realtime  # so is changing how it runs (parallel, pacing)
        cfg = saved
        pretrained = cfg.run.pretrained or None  # a run that started from another run's models stays one
        if rd.checkpoint_path.exists():
            ck_episode = load_checkpoint_file(rd.checkpoint_path).get("episode", 0)
            total = cfg.po4ao.rl.warmup_episodes + cfg.po4ao.rl.episodes
            first = cfg.po4ao.rl.warmup_episodes if pretrained else 0
            if isinstance(ck_episode, bool) or not isinstance(ck_episode, int) or ck_episode < first:
                raise CheckpointError(f"{rd.checkpoint_path}: 'episode' is {ck_episode!r}, not a count of episodes "
                                      f"done (an integer >= {first}); nothing was changed")
            if ck_episode > total:
                raise ConfigError("rl.episodes", f"{cfg.po4ao.rl.episodes} PO4AO episodes asked, but the checkpoint "
                                  f"in {rd.path} is at episode {ck_episode} ({ck_episode - cfg.po4ao.rl.warmup_episodes} "
                                  f"PO4AO episodes done): give --episodes >= "
                                  f"{ck_episode - cfg.po4ao.rl.warmup_episodes}; nothing was changed")
            # the metrics must hold every episode the checkpoint has done (rows after it are dropped)
            rows = rd.read_metrics(tolerate_torn_tail=True)
            want = list(range(first, ck_episode))
            have = [r.get("episode") if isinstance(r, dict) else None for r in rows[:len(want)]]
            if have != want:
                raise CheckpointError(
                    f"{rd.metrics_path}: the checkpoint is at episode {ck_episode} but the file holds "
                    + (f"{len(rows)} of its {len(want)} rows" if len(rows) < len(want) else
                       f"episodes {_span(have)} where {_span(want)} belong")
                    + " (restore the file, or start a new run); nothing was changed")
    else:
        if cfg is None:
            raise ConfigError("config", "a new run needs a configuration")
        existing = rd.po4ao_files()
        if existing and not overwrite:
            raise RunDirError(f"{rd.path} already holds a run ({', '.join(f.name for f in existing)}); "
                              f"continue it with --resume {rd.path}, replace it with --overwrite, or choose "
                              "another --out")
        pretrained = pretrained or cfg.run.pretrained or None
        if pretrained:
            src = RunDir(pretrained, create=False)  # a mistyped path is an error, not a new directory
            if not src.checkpoint_path.exists():
                raise CheckpointError(f"{src.checkpoint_path}: checkpoint not found (--pretrained {pretrained})")
            if src.path.resolve() == rd.path.resolve():
                raise ConfigError("pretrained", f"{pretrained} is the run directory itself (--out): a run cannot "
                                                "start from the models it would replace")
            pretrained = str(src.path.resolve())
        cfg.run.pretrained = pretrained or ""
    validate_config(cfg)
    _check_devices(cfg.po4ao)
    if plant is None:  # an unknown or uninstalled backend is bad input: say so before any work
        check_plant_request(cfg.scenario, cfg.run.backend, "run.backend")
    if cfg.po4ao.device.threads:
        torch.set_num_threads(cfg.po4ao.device.threads)
    sc, pc, spec = cfg.scenario, cfg.po4ao, cfg.run
    T = pc.rl.episode_length
    dev = pc.device.inference
    leak = pc.integrator.leak
    if plant is not None:
        if plant.batch != 1:
            raise ValueError(f"plant.batch is {plant.batch}: po4ao.run controls one system (batch 1)")

        def make(batch, identical=False, role=None):
            return plant
        if n_modes is None:
            n_modes = plant.grid.n_modes_available
        else:
            check_n_modes(plant.grid, n_modes)  # 0, too many or not an int: named now, before any work
            n_modes = int(n_modes)
        label = type(plant).__name__
        delay = getattr(plant, "total_delay", None)
    else:
        def make(batch, identical=False, role=None):
            return make_plant(sc, spec.backend, batch=batch, device=dev, identical_batch=identical,
                              bench=spec.bench or None)
        n_modes = sc.control.n_modes
        # a plugin plant (a bench) is not the scenario: name it by its bench file until it is built
        builtin = spec.backend in BACKENDS
        label = sc.name if builtin else f"bench {Path(spec.bench).name}" if spec.bench else spec.backend
        delay = sc.loop.total_delay if builtin else None
    if plant_wrapper is not None:
        build = make

        def make(batch, identical=False, role=None):
            return plant_wrapper(build(batch, identical), role)
    if exit_state is not None:
        exit_state["how"] = pc.safety.dm_on_exit
        tracked = make

        def make(batch, identical=False, role=None):
            p = tracked(batch, identical, role)
            exit_state["plants"].append((role, p))
            return p
    first_episode = pc.rl.warmup_episodes if pretrained else 0
    n_ref = pc.rl.warmup_episodes + pc.rl.episodes - first_episode
    _check_memory(pc, tuple(plant.grid.shape) if plant is not None else (sc.dm.n_act, sc.dm.n_act), n_ref)
    if not resume:
        if overwrite and rd.po4ao_files():  # only now that everything checked: --overwrite never loses a run to bad input
            log(f"--overwrite: removing the run in {rd.path}")
            rd.clear()
        rd.write_config(to_toml(cfg, header=header))  # from now on the directory is resumable
    phase = "gain scan"
    try:
        # 1. best-gain integrator for this exact case
        if pc.integrator.gain <= 0:
            log(f"gain scan on {label} ({spec.backend if plant is None else 'user plant'}, "
                f"{pc.integrator.scan_frames} frames per gain)...")
            batched = plant is None and spec.backend == "embedded"  # all gains side by side, same turbulence
            scan = gain_scan(lambda b: make(b if batched else 1, identical=True, role="gain scan"),
                             frames=pc.integrator.scan_frames, seed=spec.seed, leak=leak)
            if not math.isfinite(min(scan.residual_var)):
                raise RuntimeError(f"gain scan on {label}: no gain of {scan.gains[0]:g}..{scan.gains[-1]:g} closes "
                                   "the loop (every one diverged or left the residual >= 90% of open loop); "
                                   "there is no integrator baseline for this case")
            pc.integrator.gain = scan.best_gain
            atomic_write_text(rd.path / "gain_scan.json", json.dumps(
                {"gains": scan.gains, "residual_var": [v if math.isfinite(v) else None for v in scan.residual_var],
                 "best_gain": scan.best_gain, "seed": spec.seed, "frames": pc.integrator.scan_frames}))
            log(f"best integrator gain {scan.best_gain:.2f}")
            if not resume:
                rd.write_config(to_toml(cfg, header=header))
        gain = pc.integrator.gain

        # PO4AO's agent, and on resume its checkpoint, before anything else in the directory changes
        po_plant = make(1, role="po4ao")
        if plant is None and spec.backend not in BACKENDS:
            # a plugin plant: the policy filters the modes its grid provides (the scenario is the built-in
            # simulators' physics)
            n_modes = po_plant.grid.n_modes_available
            label = _plant_label(po_plant, label)
            delay = getattr(po_plant, "total_delay", None)
        replayed = bool(getattr(po_plant, "reproducible", True))
        if not replayed:
            log("the plant is not reproducible (reproducible = False): the integrator reference ran on other "
                "turbulence than PO4AO; compare A-B-A-B blocks on the live turbulence instead (docs/plants.md)")
        agent = PO4AOAgent(pc, po_plant, n_modes, gain, seed=spec.seed, run_dir=rd, log=log,
                           plant_delay=delay)
        if resume and ck_episode is not None:
            agent.load_checkpoint(rd.checkpoint_path, resume=True)
            rd.write_config(to_toml(cfg, header=header))  # the resume works: record what changed
            rd.truncate_metrics(agent.episode - first_episode if pretrained else agent.episode)
            log(f"resumed {rd.path} at episode {agent.episode}")
        else:
            if resume:
                log(f"{rd.path}: no checkpoint yet, starting from the beginning")
            if rd.metrics_path.exists():
                rd.metrics_path.unlink()
            agent.reset()
            if pretrained:
                src = RunDir(pretrained, create=False).checkpoint_path
                agent.load_checkpoint(src, resume=False)
                log(f"starting from the models and buffers of {pretrained} (no warm-up)")

        # 2. integrator reference on the same turbulence (same seed, same frames)
        phase = "integrator reference"
        key = _reference_key(cfg, label, gain, n_ref, first_episode)
        ref, why = rd.read_cache("integrator.json", lambda d: _reference_problem(d, key, n_ref))
        if why:
            log(f"{why}: recomputing the integrator reference")
        if ref is None:
            bar = _progress(n_ref * T, "integrator", progress)
            ref, closed = _integrator_reference(lambda b: make(1, role="integrator"), gain, leak, spec.seed, n_ref,
                                                T, bar)
            resumed = resume and ck_episode is not None
            if plant is not None:  # one plant object: the reference ran on it after PO4AO's reset
                if resumed:
                    agent.load_checkpoint(rd.checkpoint_path, resume=True)
                else:
                    agent.reset()
            elif not replayed and not resumed:
                agent.reset()  # a live bench moved on meanwhile: PO4AO's history starts from its frame of now
            if bar is not None:
                bar.close()
            if not closed:
                raise RuntimeError(f"the integrator (gain {gain:g}, leak {leak:g}) does not close the loop on "
                                   f"{label}: it is no baseline, and a ratio against it would be meaningless "
                                   "(set integrator.gain=0 to scan for the best gain)")
            ref["key"] = key
            atomic_write_text(rd.path / "integrator.json", json.dumps(ref))
    except KeyboardInterrupt:
        log(f"interrupted during the {phase}; {rd.path} is resumable: po4ao run --resume {rd.path}")
        return {"interrupted": True, "phase": phase, "run_dir": str(rd.path), "episodes_done": 0,
                "wall_s": time.perf_counter() - t_start}

    # 3. PO4AO
    # the guard's reference: the integrator's ‖o‖² level over the warm-up's span (episode 0, the
    # loop closing from a flat DM, left out), the same however many episodes the run has
    span = ref["mean_obs_sq"][1:pc.rl.warmup_episodes + 1] or ref["mean_obs_sq"]
    agent.set_guard_reference(sum(span) / len(span))
    rt = pc.realtime
    ignored = rt.not_in_effect(pc.device.inference)
    if ignored:
        log(f"warning: {', '.join(ignored)} set but not in effect with realtime.mode = {rt.mode!r} "
            f"and inference on {pc.device.inference} (recorded in config.toml, ignored)")
    if rt.mode != "sync" or rt.hz > 0 or rt.latency:
        log(f"real-time: training {rt.mode}, pacing {rt.hz or 'off'} Hz, guard "
            f"{'on' if rt.guard else 'off'}, inference {pc.device.inference}, training {pc.device.training}")
    if agent.episode < pc.rl.warmup_episodes:
        ex = agent.warmup_excess()
        if "ratio_first" in ex:
            bound = pc.safety.warmup_max_ratio
            log(f"warm-up: exploration noise {100 * ex['sigma_first']:.2g}% -> {100 * ex['sigma_last']:.2g}% of the "
                f"stroke (RMS per actuator); expected mean |o|^2 {ex['ratio_first']:.2f}x -> {ex['ratio_last']:.2f}x "
                f"the integrator's" + (" (2 frames of delay assumed)" if ex["delay_assumed"] else "")
                + (f", bounded by safety.warmup_max_ratio = {bound:g}" if bound > 0 else
                   "; bound it with --set safety.warmup_max_ratio=R"))
    total_frames = agent.total_episodes * T
    bar = _progress(total_frames, "po4ao", progress)
    if bar is not None:
        bar.update(agent.episode * T)

    def on_episode(r):
        e = r["episode"]
        ir = ref["mean_obs_sq"][e - first_episode]
        ratio = f"{ir / r['mean_obs_sq']:.2f}" if r["mean_obs_sq"] > 0 else "inf"
        head = ""
        if "residual_rms_nm" in r and "residual_rms_nm" in ref:  # the true residual leads where the plant has it
            rn = ref["residual_rms_nm"][e - first_episode]
            head = f"residual {r['residual_rms_nm']:.1f} nm (integrator {rn:.1f} nm) "
        late = f" late {r['late_fraction']:.1%}" if "late_fraction" in r else ""
        log(f"episode {e + 1}/{agent.total_episodes} [{r['phase']}] {head}<|o|^2> {r['mean_obs_sq']:.4g} "
            f"(integrator {ir:.4g}, ratio {ratio}) "
            f"control {r['control_s']:.1f}s train {r.get('train_s') or 0.0:.1f}s{late}")

    agent.run(checkpoint_every=spec.checkpoint_every, progress=bar, on_episode=on_episode)
    if bar is not None:
        bar.close()
    if agent.interrupted:
        log(f"interrupted: checkpoint of episode {agent.episode} in {rd.path}; continue with --resume {rd.path}")
        return {"interrupted": True, "phase": "po4ao", "run_dir": str(rd.path), "episodes_done": agent.episode,
                "wall_s": time.perf_counter() - t_start}

    # 4. summary, figure
    rows = rd.read_metrics()
    summary = summarise(rows, ref, pc.rl.warmup_episodes, first_episode)
    from ..plots import learning_curve

    po_cum = [r["cum_obs_sq"] for r in rows]
    has_rms = all("residual_rms_nm" in r for r in rows) and "residual_rms_nm" in ref
    fig = learning_curve(po_cum, ref["cum_obs_sq"], 0 if pretrained else pc.rl.warmup_episodes,
                         rd.path / "learning_curve.png",
                         title=f"{label}, delay {f'{delay} frames' if delay is not None else 'unknown'}, "
                               f"preset {pc.preset}",
                         episode_length=T,
                         po4ao_rms_nm=[r["residual_rms_nm"] for r in rows] if has_rms else None,
                         integrator_rms_nm=ref["residual_rms_nm"] if has_rms else None)
    if "po4ao_residual_rms_nm" in summary:
        summary["rms_ratio"] = (summary["integrator_residual_rms_nm"] / summary["po4ao_residual_rms_nm"]) ** 2
    summary.update(headline(summary))
    if summary.get("metrics_disagree"):
        log(f"warning: {summary['metrics_disagree']}")
    summary.update(frame_accounting(rows))
    if summary.get("late_fraction", 0) > LATE_WARN:
        log(f"warning: {summary['late_fraction']:.1%} of PO4AO's frames were late on this plant (the bench applied "
            "the previous command): the machine does not keep up with its frame rate; lower the rate, use "
            "--parallel process, or a smaller policy (docs/rtc.md)")
    if spec.heldout_frames > 0 and replayed:
        from .evaluate import evaluate_frozen_policy, summarise_seeds

        seeds = list(spec.heldout_seeds) or [spec.seed + 1000, spec.seed + 1001]
        log(f"held-out evaluation: the final policy, frozen, on seeds {seeds} x {spec.heldout_frames} frames")
        agent.take_newest_weights()  # the last round's policy
        held = evaluate_frozen_policy(cfg, agent.controller.policy, lambda: make(1, role="held-out"), seeds,
                                      spec.heldout_frames,
                                      min(T, spec.heldout_frames), gain)
        hs = summarise_seeds(held)
        summary.update({"heldout_seeds": seeds, "heldout_frames": spec.heldout_frames,
                        "heldout_ratio": hs["ratio_mean"], "heldout_ratio_std": hs["ratio_std"],
                        "heldout_min_block_ratio": min(r["min_block_ratio"] for r in held),
                        "heldout_rms_ratio": hs["rms_ratio_mean"]})
    divergent = _divergent_episodes(rows)
    summary.update({
        "run_dir": str(rd.path), "scenario": label, "backend": spec.backend if plant is None else "python",
        "preset": pc.preset, "seed": spec.seed, "total_delay_frames": delay, "episode_length": T,
        "warmup_episodes": 0 if pretrained else pc.rl.warmup_episodes, "episodes": len(rows),
        "integrator_gain": gain, "figure": str(fig), "turbulence_replayed": replayed, "mode": rt.mode,
        "guard_trips": sum(len(r.get("guard_trip_frames", [])) for r in rows),
        "divergent_episodes": divergent,
        # the worst short stretch (realtime.guard_fast_frames frames) of any PO4AO episode, and of each
        # divergent one, in units of the guard's integrator level: what a fast guard would have seen
        "peak_ratio_max": _peak_ratio(rows, {r["episode"] for r in rows if r.get("phase") == "po4ao"}),
        "divergent_peak_ratios": [_peak_ratio(rows, {e}) for e in divergent],
        # the run's largest preallocation (issue 12): warm-up + replay episodes, float32 images
        "replay_buffers_mb": (agent.warmup_buffer.nbytes + agent.replay_buffer.nbytes) / 2**20,
        "wall_s": time.perf_counter() - t_start,
    })
    atomic_write_text(rd.path / "summary.json", json.dumps(summary, indent=2))
    atomic_write_text(rd.path / "summary.md", _summary_md(summary))
    return summary


def run(plant, preset: str = "cpu", out: str | Path | None = None, seed: int = 0, n_modes: int | None = None,
        resume: bool = False, overwrite: bool = False, validate: bool = True, progress: bool = True, log=None,
        **overrides) -> dict:
    """Run the main job (gain scan, integrator reference, PO4AO) on a plant object.

    Parameters
    ----------
    plant : Pipeline
        Any object implementing the pipeline contract (:mod:`po4ao.pipeline`), batch 1.
    preset : {"cpu", "cpu-paper", "cpu-path", "full", "paper", "quick", "tiny"}
        PO4AO hyper-parameters, a file ``src/po4ao/presets/NAME.toml`` (``po4ao run --help``
        lists them): ``cpu`` (the default: Table 1 scaled to 2 CPU cores), ``paper`` (the
        method as published, GPU-sized), ``full`` (po4ao's method at Table 1 size),
        ``cpu-paper`` (the paper's method at ``cpu`` size), ``cpu-path`` (``cpu`` with a
        refitted linear path), ``quick`` (a smoke-level budget) or ``tiny`` (the smallest
        budget, for tests).
    out : path, optional
        Run directory (default ``runs/<time>-<PlantClass>-<preset>``).
    seed : int
        Seed passed to ``plant.reset`` and of PO4AO's networks, sampling and noise.
    n_modes : int, optional
        Controlled modes of the policy's modal filter (default: all of ``plant.grid.modes``,
        zonal control when the grid has none).
    validate : bool
        Run :func:`po4ao.pipeline.check_pipeline` on the plant first.
    **overrides
        PO4AO settings as dotted keys, e.g. ``**{"rl.episodes": 20, "realtime.mode": "thread"}``.

    Returns
    -------
    dict
        The summary, same keys as ``po4ao run --json``; ``scenario`` is the plant's class
        name and ``total_delay_frames`` its ``total_delay`` attribute (None if absent).
    """
    seed = as_int(seed, "seed", f"must be an integer in 0..2**62, got {seed!r}")
    check(0 <= seed <= MAX_SEED, "seed", f"must be in 0..2**62, got {seed}")
    items = [f"{k}={_toml_value(v)}" for k, v in overrides.items()]
    po = get_preset(preset, items)  # bad settings are named before the plant is exercised
    po.validate("po4ao")
    if validate:
        check_pipeline(plant)
    cfg = RunConfig(run=RunSpec(scenario=type(plant).__name__, backend="python", seed=seed), po4ao=po)
    if out is None:
        out = f"runs/{time.strftime('%Y%m%d-%H%M%S')}-{type(plant).__name__}-{po.preset}"
    return run_job(cfg, out, resume=resume, progress=progress, log=log, plant=plant, n_modes=n_modes,
                   overwrite=overwrite)


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return json.dumps(v)
    return repr(v)


def _summary_md(s: dict) -> str:
    def f(v, fmt="{:.4g}"):
        return "n/a" if v is None else fmt.format(v)

    lines = [
        f"# PO4AO vs best-gain integrator: {s['scenario']} ({s['backend']}), preset {s['preset']}",
        "",
        f"Total delay {_delay_text(s['total_delay_frames'])}, seed {s['seed']}, {s['episodes']} episodes of "
        f"{s['episode_length']} frames ({s['warmup_episodes']} warm-up).",
        "",
        "| | integrator (gain {:.2f}) | PO4AO |".format(s["integrator_gain"]),
        "|---|---|---|",
        f"| mean ‖o‖² per frame (last {s.get('last_episodes_scored')} episodes) | "
        f"{f(s.get('integrator_residual'))} | {f(s.get('po4ao_residual'))} |",
    ]
    if "po4ao_residual_rms_nm" in s:
        lines.append(f"| residual RMS (nm) | {f(s['integrator_residual_rms_nm'], '{:.1f}')} | "
                     f"{f(s['po4ao_residual_rms_nm'], '{:.1f}')} |")
    if "po4ao_strehl" in s:
        lines.append(f"| Strehl (Maréchal) | {f(s['integrator_strehl'], '{:.3f}')} | {f(s['po4ao_strehl'], '{:.3f}')} |")
    lead = []
    if s.get("headline_metric") == "true_residual":
        lead.append(f"- true-residual variance ratio integrator / PO4AO: **{f(s.get('rms_ratio'), '{:.2f}')}** "
                    f"while training (mode {s.get('mode')})")
    if s.get("metrics_disagree"):
        lead.append(f"- **warning**: {s['metrics_disagree']}")
    if "late_fraction" in s or "bridge_frames" in s:
        lead.append(f"- frame accounting: late fraction of PO4AO frames {f(s.get('late_fraction'), '{:.1%}')}, "
                    f"late frames {s.get('late_frames', 'n/a')}, dropped DM commands {s.get('dropped_commands', 'n/a')}, "
                    f"stale frames {s.get('stale_frames', 'n/a')}, frame jitter "
                    f"{f(s.get('frame_jitter_us'), '{:.0f}')} µs; frames closed by the integrator between "
                    f"episodes {s.get('bridge_frames', 0)}")
    lines += [
        "",
        *lead,
        f"- ratio integrator / PO4AO (‖o‖²): **{f(s.get('ratio'), '{:.2f}')}** while training (mode {s.get('mode')})",
        *([f"- frozen final policy on held-out seeds {s['heldout_seeds']} ({s['heldout_frames']} frames each): "
           f"ratio {f(s.get('heldout_ratio'), '{:.2f}')} ± {f(s.get('heldout_ratio_std'), '{:.2f}')}, worst block "
           f"{f(s.get('heldout_min_block_ratio'), '{:.2f}')}, true-residual ratio "
           f"{f(s.get('heldout_rms_ratio'), '{:.2f}')}"] if "heldout_ratio" in s else []),
        f"- frames to beat the integrator: {s.get('frames_to_beat_integrator')}",
        f"- frames to 90% of the final gain: {s.get('frames_to_90pct')}",
        f"- first PO4AO episode ratio {f(s.get('first_episode_ratio'), '{:.2f}')}; guard trips "
        f"{s.get('guard_trips')}; divergent episodes (> 1.5x the previous one's ‖o‖²): "
        f"{s.get('divergent_episodes') or 'none'}; worst short stretch of a PO4AO episode "
        f"{f(s.get('peak_ratio_max'), '{:.2f}')}x the integrator's level",
        f"- training time per episode: {f(s.get('train_s_per_episode'), '{:.2f}')} s; wall time {s['wall_s']:.0f} s; "
        f"replay buffers {f(s.get('replay_buffers_mb'), '{:.0f}')} MB",
        "",
        "![learning curve](learning_curve.png)",
        "",
    ]
    return "\n".join(lines)
