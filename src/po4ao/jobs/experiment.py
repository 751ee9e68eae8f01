"""The paper's four experiments, each one command: ``po4ao experiment delay|flux|history|misregistration|all``.

:func:`run_experiment` plans an experiment as independent *cells* (one controller
configuration on one seed, :func:`po4ao.jobs.experiment_cells.run_cell`), runs them one after
the other, in worker processes (``jobs``) or as Ray tasks (``ray``,
:mod:`po4ao.jobs.experiment_ray`), then draws the paper's figures and writes a results table
(markdown, CSV and JSON) with the paper's own statements beside ours.  ``all`` runs every
experiment (:func:`run_all`) and writes one report beside them; :func:`plot_only` redraws
the figures and tables of a finished experiment from its saved results.

========================  =====================================================================
``delay``                 extra delay 0, 1, 2 frames, same PO4AO hyper-parameters, each against
                          its own best-gain integrator: learning curves (Fig. 4), science-camera
                          PSFs with a Lyot coronagraph over a late episode range (Fig. 5),
                          contrast curves with the bench limit and the open loop (Fig. 6)
``flux``                  the faint source (``ghost-like-faint``), one extra frame, 140 episodes
                          with the warm-up: learning curve with the noise floor (turbulence off;
                          Fig. 7), PSFs (Fig. 8)
``history``               k = 4 ... 128 on ``ghost-like-vibration`` (+1 frame), one warm-up for
                          all: learning curves (Fig. 9), temporal PSD of the tip mode for the
                          integrator, the shortest and the longest history (Fig. 10), vibration
                          line attenuation (dB)
``misregistration``       calibrate, tune and pre-train centred; shift the DM by 40, 80, 120 µm
                          (pitch 300 µm) at 1/4, 2/4, 3/4 of 320 episodes with the loop closed:
                          PO4AO vs the integrator calibrated centred vs an integrator
                          re-calibrated and re-tuned at every shift (Fig. 11)
========================  =====================================================================

Output directory::

    config.json            options, resolved budgets, seeds, the plan (cells, parameters, dependencies)
    cells/<cell>/          one directory per cell: a run directory of the main job (config.toml,
                           metrics.jsonl, integrator.json, gain_scan.json, checkpoint.pt, ...) or
                           an integrator's (config.toml, metrics.jsonl, gain_scan.json), cell.json
    metrics.jsonl          every episode of every controller of every cell, one line each
    psf/*.fits             long-exposure PSFs (ScienceCamera.save_fits; headers name the cell)
    figures/*.png, *.pdf   the paper's figures
    results.md, results.json, results.csv   the table, one row per cell (mean ± spread over seeds
                           with several seeds), and the paper's numbers beside ours
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import json
import math
import shutil
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from ..config import ConfigError, to_dict
from .experiment_paper import PAPER

__all__ = ["EXPERIMENTS", "DEFAULT_SCENARIOS", "PAPER", "ExperimentOptions", "RayOptions", "plan_experiment",
           "run_experiment", "run_all", "run_cells", "plot_only", "options_for"]

EXPERIMENTS = ("delay", "flux", "history", "misregistration")
"""Experiment names (``po4ao experiment NAME``)."""

DEFAULT_SCENARIOS = {"delay": "ghost-like", "flux": "ghost-like-faint", "history": "ghost-like-vibration",
                     "misregistration": "ghost-like"}
"""The scenario each experiment runs on unless ``--scenario`` says otherwise."""

PAPER_EPISODES = {"flux": 140, "misregistration": 320}
"""Episode counts the paper gives (flux: including the warm-up; misregistration: the whole schedule)."""

QUICK_OVERRIDES = ("rl.episode_length=100", "rl.warmup_episodes=2", "replay.warmup_buffer_episodes=2",
                   "replay.replay_episodes=10", "training.warmup_dynamics_steps=20",
                   "training.warmup_policy_steps=10", "training.dynamics_steps=5", "training.policy_steps=3",
                   "integrator.scan_frames=100")
"""``--quick``: the ``quick`` preset cut to a smoke budget (on ``tiny`` each experiment takes well under a minute)."""
QUICK_EPISODES = {"delay": 3, "flux": 6, "history": 3, "misregistration": 8}
QUICK_HISTORY = (4, 8, 16)
QUICK_PRETRAIN = 3
QUICK_HELDOUT = 100
QUICK_CAMERA_EVERY = 2

APPLIES = {"delays": ("delay",), "history": ("history",), "shifts_um": ("misregistration",),
           "pitch_um": ("misregistration",), "pretrain_episodes": ("misregistration",),
           "extra_delay": ("flux", "history", "misregistration"), "late_episodes": ("delay", "flux", "history"),
           "camera_every": ("delay", "flux"), "heldout_frames": ("delay", "flux", "history")}
"""Which experiments each option applies to (an option given to another is an error naming it)."""


@dataclass
class ExperimentOptions:
    """Options of one experiment (each field is the ``po4ao experiment`` flag of the same name)."""

    scenario: str | None = None
    """Scenario preset (default :data:`DEFAULT_SCENARIOS`)."""
    preset: str = "cpu"
    """PO4AO hyper-parameters (learning preset)."""
    quick: bool = False
    """Smoke budget (:data:`QUICK_OVERRIDES`, short episode counts)."""
    seeds: list[int] = field(default_factory=lambda: [0])
    """Training seeds: turbulence, noise and networks; learning curves, PSFs and PSDs are on-line on them."""
    episodes: int | None = None
    """PO4AO episodes after the warm-up (misregistration: the whole schedule)."""
    warmup: int | None = None
    episode_length: int | None = None
    extra_delay: int | None = None
    delays: list[int] | None = None
    history: list[int] | None = None
    shifts_um: list[float] | None = None
    pitch_um: float | None = None
    pretrain_episodes: int | None = None
    late_episodes: tuple[int, int] | None = None
    """1-based run episodes (warm-up included), inclusive: the science camera's exposure / the PSD's frames."""
    heldout_frames: int | None = None
    camera_every: int | None = None
    overrides: list[str] = field(default_factory=list)
    device: str = "cpu"
    threads: int = 1


def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def _check(cond: bool, name: str, msg: str) -> None:
    if not cond:
        raise ConfigError(_flag(name), msg)


def _spec_key(spec: dict, dep_keys: list[str]) -> str:
    d = {k: v for k, v in spec.items() if k not in ("dir", "psf_dir", "key", "deps", "pretrained", "gain_from")}
    d = {k: to_dict(v) if dataclasses.is_dataclass(v) else v for k, v in d.items()}
    d["deps"] = dep_keys
    return hashlib.sha256(json.dumps(d, sort_keys=True, default=str).encode()).hexdigest()[:16]


# ---------------------------------------------------------------------- planning
def _budget(name: str, o: ExperimentOptions):
    """The PO4AO config (budget, device), the scenario overrides and the episode counts of the experiment."""
    from ..learning.config import get_preset
    from .rundir import split_overrides

    for opt, names in APPLIES.items():
        v = getattr(o, opt)
        if v is not None and name not in names:
            raise ConfigError(_flag(opt), f"applies to the {' and '.join(names)} experiment"
                                          f"{'s' if len(names) > 1 else ''} only, not to {name!r}")
    scen_over, po_over = split_overrides(list(o.overrides))
    items = list(QUICK_OVERRIDES) if o.quick else []
    items += po_over
    if o.warmup is not None:
        _check(o.warmup >= 1, "warmup", f"must be >= 1, got {o.warmup}")
        items += [f"rl.warmup_episodes={o.warmup}", f"replay.warmup_buffer_episodes={o.warmup}"]
    if o.episode_length is not None:
        _check(o.episode_length >= 10, "episode_length", f"must be >= 10 frames, got {o.episode_length}")
        items.append(f"rl.episode_length={o.episode_length}")
    items += [f"device.threads={o.threads}", f"device.inference={json.dumps(o.device)}",
              f"device.training={json.dumps(o.device)}"]
    pc = get_preset("quick" if o.quick else o.preset, items)
    W = pc.rl.warmup_episodes
    if o.episodes is not None:
        E = o.episodes
    elif o.quick:
        E = QUICK_EPISODES[name]
    elif name == "flux":
        E = max(1, PAPER_EPISODES["flux"] - W)
    elif name == "misregistration":
        E = PAPER_EPISODES["misregistration"]
    else:
        E = pc.rl.episodes
    _check(E >= 1, "episodes", f"must be >= 1, got {E}")
    pc.rl.episodes = E
    # replay buffer: at least the run (the cpu preset keeps the whole run; the paper keeps 20)
    return pc, scen_over, W, E


def _late(name: str, o: ExperimentOptions, total: int, po4ao_episodes: int, default_n: int) -> tuple[int, int]:
    """The late episode range: ``--late-episodes`` or the last ``default_n`` PO4AO episodes (never the warm-up)."""
    if o.late_episodes is None:
        n = min(default_n, po4ao_episodes)
        return (total - n + 1, total)
    a, b = (int(x) for x in o.late_episodes)
    _check(1 <= a <= b <= total, "late_episodes",
           f"{a}:{b} is not a range of the run's episodes 1..{total} (warm-up included; FIRST:LAST, inclusive)")
    return (a, b)


def _run_config(scenario, pc, seed: int, heldout_frames: int):
    from .rundir import RunConfig, RunSpec

    spec = RunSpec(scenario=scenario.name, seed=seed, heldout_frames=heldout_frames, checkpoint_every=10**6)
    return RunConfig(run=spec, po4ao=copy.deepcopy(pc), scenario=copy.deepcopy(scenario))


def plan_experiment(name: str, opts: ExperimentOptions, out: str | Path) -> tuple[dict, list[dict]]:
    """Validate the options and plan the experiment: ``(meta, cells)`` (nothing runs, nothing is written).

    Raises
    ------
    ConfigError
        A bad option, its key the flag (``--history``, ``--late-episodes``, ...), or a bad
        ``--set`` override (its key the setting).
    """
    from ..sim.scenarios import get_scenario

    if name not in EXPERIMENTS:
        raise ConfigError("name", f"unknown experiment {name!r} (known: {', '.join(EXPERIMENTS)})")
    o = opts
    _check(bool(o.seeds), "seeds", "needs at least one seed")
    _check(len(set(o.seeds)) == len(o.seeds), "seeds", f"repeats a seed: {o.seeds}")
    _check(all(0 <= s <= 2**62 for s in o.seeds), "seeds", "seeds must be in 0..2**62")
    pc, scen_over, W, E = _budget(name, o)
    T = pc.rl.episode_length
    scen_name = o.scenario or DEFAULT_SCENARIOS[name]
    out = Path(out)
    cells_dir, psf_dir = out / "cells", out / "psf"
    heldout = (o.heldout_frames if o.heldout_frames is not None else (QUICK_HELDOUT if o.quick else 5000))
    every = o.camera_every if o.camera_every is not None else (QUICK_CAMERA_EVERY if o.quick else 1)
    _check(every >= 1, "camera_every", f"must be >= 1, got {every}")
    extra = o.extra_delay

    def scenario(extra_delay, more=()):
        items = list(scen_over) + list(more)
        if extra_delay is not None:
            items.append(f"loop.extra_delay_frames={extra_delay}")
        return get_scenario(scen_name, items)

    cells: list[dict] = []

    def cell(kind, cname, cfg, seed, params, **kw):
        d = {"kind": kind, "name": cname, "dir": str(cells_dir / cname), "psf_dir": str(psf_dir), "cfg": cfg,
             "seed": seed, "experiment": name, "params": params, "deps": [], **kw}
        cells.append(d)
        return d

    meta = {"experiment": name, "scenario": scen_name, "preset": pc.preset, "episode_length": T,
            "warmup_episodes": W, "episodes": E, "training_seeds": list(o.seeds), "options": dataclasses.asdict(o)}
    camera = {"coronagraph": "lyot", "every": every}
    if name == "delay":
        delays = o.delays if o.delays is not None else [0, 1, 2]
        _check(bool(delays) and all(0 <= d <= 100 for d in delays), "delays", f"extra delays in 0..100 frames "
                                                                               f"expected, got {delays}")
        _check(len(set(delays)) == len(delays), "delays", f"repeats a delay: {delays}")
        late = _late(name, o, W + E, E, 6)
        meta.update(delays=list(delays), late_episodes=list(late), heldout_frames=heldout)
        for s in o.seeds:
            for d in delays:
                sc = scenario(d)
                cell("po4ao", f"delay{d}-seed{s}", _run_config(sc, pc, s, heldout), s,
                     {"extra_delay": d, "total_delay": sc.loop.total_delay}, camera=camera, late_episodes=late)
            sc = scenario(0)
            cell("references", f"references-seed{s}", _run_config(sc, pc, s, 0), s, {}, camera=camera,
                 frames=(late[1] - late[0] + 1) * T)
    elif name == "flux":
        extra = 1 if extra is None else extra
        late = _late(name, o, W + E, E, 6)
        meta.update(extra_delay=extra, late_episodes=list(late), heldout_frames=heldout)
        for s in o.seeds:
            sc = scenario(extra)
            cell("po4ao", f"faint-seed{s}", _run_config(sc, pc, s, heldout), s,
                 {"extra_delay": extra, "total_delay": sc.loop.total_delay}, camera=camera, late_episodes=late)
            quiet = scenario(extra, ["atmosphere.enabled=false"])
            cell("integrator", f"floor-open-loop-seed{s}", _run_config(quiet, pc, s, 0), s,
                 {"turbulence": False, "loop": "open"}, episodes=W + E, gain=0.0, controller="open loop")
            cell("integrator", f"floor-integrator-seed{s}", _run_config(quiet, pc, s, 0), s,
                 {"turbulence": False, "loop": "closed"}, episodes=W + E, scan_scenario=sc,
                 controller="integrator")
            cell("references", f"references-seed{s}", _run_config(sc, pc, s, 0), s, {}, camera=camera,
                 frames=(late[1] - late[0] + 1) * T)
    elif name == "history":
        extra = 1 if extra is None else extra
        ks = o.history if o.history is not None else (list(QUICK_HISTORY) if o.quick else [4, 8, 16, 32, 64, 128])
        _check(bool(ks) and all(k >= 1 for k in ks), "history", f"history lengths >= 1 expected, got {ks}")
        _check(len(set(ks)) == len(ks), "history", f"repeats a history length: {ks}")
        _check(max(ks) < T - 1, "history", f"k = {max(ks)} does not fit in an episode of {T} frames "
                                           f"(k < episode length - 1; see --episode-length)")
        late = _late(name, o, W + E, E, 10)
        sc = scenario(extra)
        lines = sc.vibration.lines
        f0 = float(lines[0][0]) if lines else 16.0
        meta.update(extra_delay=extra, history=list(ks), late_episodes=list(late), heldout_frames=heldout,
                    vibration_line_hz=f0, vibration_in_scenario=bool(lines))
        for s in o.seeds:
            for k in ks:
                pk = copy.deepcopy(pc)
                pk.mdp.n_history = k
                cell("po4ao", f"k{k}-seed{s}", _run_config(sc, pk, s, heldout), s,
                     {"history": k, "total_delay": sc.loop.total_delay}, psd={"line_hz": f0}, late_episodes=late)
    else:  # misregistration
        extra = 0 if extra is None else extra
        shifts_um = o.shifts_um if o.shifts_um is not None else [40.0, 80.0, 120.0]
        pitch = o.pitch_um if o.pitch_um is not None else 300.0
        _check(pitch > 0 and math.isfinite(pitch), "pitch_um", f"must be > 0, got {pitch}")
        _check(bool(shifts_um), "shifts_um", "needs at least one shift")
        _check(all(abs(u / pitch) <= 2 for u in shifts_um), "shifts_um",
               f"shifts must be within ±2 pitches ({2 * pitch:g} µm), got {shifts_um}")
        n_seg = len(shifts_um) + 1
        _check(E >= n_seg, "episodes", f"{E} episodes cannot hold {n_seg} segments (one per DM position)")
        pre = o.pretrain_episodes if o.pretrain_episodes is not None else (QUICK_PRETRAIN if o.quick
                                                                           else _pretrain_default(o))
        _check(pre >= 1, "pretrain_episodes", f"must be >= 1, got {pre}")
        starts = [round(E * i / n_seg) for i in range(n_seg)]
        sched = [(0, 0.0)] + [(starts[i + 1], u / pitch) for i, u in enumerate(shifts_um)]
        meta.update(extra_delay=extra, shifts_um=list(shifts_um), pitch_um=pitch,
                    schedule=[{"first_episode": ep + 1, "shift_pitch": s} for ep, s in sched],
                    pretrain_episodes=pre)
        misreg = {"shifts": sched, "roles": ["po4ao"]}
        sc = scenario(extra)
        for s in o.seeds:
            pp = copy.deepcopy(pc)
            pp.rl.episodes = pre
            pretrain = cell("po4ao", f"pretrain-seed{s}", _run_config(sc, pp, s, 0), s, {"phase": "pre-training"})
            po = cell("po4ao", f"po4ao-seed{s}", _run_config(sc, pc, s, 0), s,
                      {"configuration": "PO4AO, pre-trained centred"},
                      misregistration=misreg, pretrained=pretrain["dir"], gain_from=pretrain["dir"])
            po["deps"] = [pretrain["name"]]
            cell("integrator", f"integrator-centred-seed{s}", _run_config(sc, pc, s, 0), s,
                 {"configuration": "integrator, calibrated centred"}, episodes=E, misregistration=misreg,
                 controller="integrator (centred calibration)")
            cell("integrator", f"integrator-recalibrated-seed{s}", _run_config(sc, pc, s, 0), s,
                 {"configuration": "integrator, re-calibrated at each shift"}, episodes=E, misregistration=misreg,
                 recalibrate=True, controller="integrator (re-calibrated)")
    keys: dict[str, str] = {}
    for c in cells:
        c["key"] = keys[c["name"]] = _spec_key(c, [keys[d] for d in c["deps"]])
    meta["heldout_seeds"] = ({"seeds": "training seed + 1000, + 1001", "frames": heldout,
                              "what": "the final PO4AO policy, frozen, vs the best-gain integrator"}
                             if name in ("delay", "flux", "history") and heldout > 0 else None)
    meta["cells"] = [{"name": c["name"], "kind": c["kind"], "seed": c["seed"], "params": c["params"],
                      "deps": c["deps"], "key": c["key"]} for c in cells]
    return meta, cells


def _pretrain_default(o: ExperimentOptions) -> int:
    """Pre-training episodes of the misregistration experiment: the preset's own main-job budget."""
    from ..learning.config import get_preset

    return get_preset(o.preset).rl.episodes


# ---------------------------------------------------------------------- running
@dataclass
class RayOptions:
    """``--ray [ADDRESS]``: run the cells as Ray tasks (:mod:`po4ao.jobs.experiment_ray`)."""

    address: str | None = None
    """Cluster address for ``ray.init``; None starts a local instance."""
    cpus_per_cell: float = 1.0
    gpus_per_cell: float = 0.0
    """GPUs of a cell whose device is CUDA (cells on the CPU ask for none)."""
    local_cpus: int | None = None
    """CPUs of a local instance (None: Ray's choice, every core)."""


def _uid(c: dict) -> tuple[str, str]:
    return (c.get("experiment", ""), c["name"])


def _load_cell(path: Path, key: str | None = None) -> dict | None:
    """A finished cell's ``cell.json`` (with ``key``: only if it is the same cell), its paths re-based to
    where it is now (a moved or gathered directory)."""
    try:
        r = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(r, dict) or (key is not None and r.get("key") != key):
        return None
    cell_dir = path.parent
    psf = cell_dir.parent.parent / "psf"
    r["dir"] = str(cell_dir)
    if isinstance(r.get("fits"), dict):
        r["fits"] = {k: str(psf / Path(v).name) for k, v in r["fits"].items()}
    return r


def _progress_value(r: dict) -> tuple[float | None, str]:
    s = r.get("summary") or {}
    if s.get("ratio") is not None:
        return float(s["ratio"]), f"ratio {s['ratio']:.3g}"
    ctrls = r.get("controllers") or {}
    if r.get("kind") == "integrator" and ctrls:
        eps = next(iter(ctrls.values()))
        rms = [e.get("residual_rms_nm") for e in eps if e.get("residual_rms_nm") is not None]
        if rms:
            return None, f"residual RMS {rms[-1]:.1f} nm (last episode)"
    return None, "no ratio (reference cell)"


def _run_all_cells(cells: list[dict], jobs: int = 1, resume: bool = False, log=None,
                   ray: RayOptions | None = None) -> dict[tuple[str, str], dict]:
    """Run ``cells`` (of one or several experiments; dependencies first) and return ``{(experiment, name): result}``.

    One progress line per finished cell: ``[done/total] cell: ratio ... (so far: mean ratio ...)``.
    """
    from .experiment_cells import run_cell

    log = log or (lambda m: print(m, file=sys.stderr, flush=True))
    results: dict[tuple[str, str], dict] = {}
    total = len(cells)
    ratios: list[float] = []
    todo = []
    for c in cells:
        r = _load_cell(Path(c["dir"]) / "cell.json", c["key"]) if resume else None
        if r is not None:
            results[_uid(c)] = r
            log(f"[{c['name']}] finished before (--resume): kept")
        else:
            todo.append(c)

    def done(c, r):
        results[_uid(c)] = r
        v, what = _progress_value(r)
        if v is not None:
            ratios.append(v)
        sofar = f"mean ratio {sum(ratios) / len(ratios):.3g} over {len(ratios)} cell(s)" if ratios else "no ratio yet"
        exp = f"{c['experiment']} " if c.get("experiment") and len({x.get('experiment') for x in cells}) > 1 else ""
        log(f"[{len(results)}/{total}] {exp}{c['name']} done in {r.get('wall_s') or 0:.1f} s: {what} "
            f"(so far: {sofar})")

    if jobs <= 1 and ray is None:
        for c in todo:
            log(f"[{c['name']}] start")
            done(c, run_cell(c))
        return results
    pending = {_uid(c): c for c in todo}

    def ready():
        for u, c in list(pending.items()):
            if all((c.get("experiment", ""), d) in results for d in c["deps"]):
                del pending[u]
                yield c

    if ray is not None:
        from .experiment_ray import RayRunner

        runner = RayRunner(ray.address, ray.cpus_per_cell, ray.gpus_per_cell, ray.local_cpus, log=log)
        running = {}
        try:
            while pending or running:
                for c in ready():
                    log(f"[{c['name']}] start (Ray task)")
                    deps = [{"dir": results[(c.get("experiment", ""), d)]["dir"], "psf_dir": c["psf_dir"]}
                            for d in c["deps"]]
                    running[runner.submit(c, deps)] = c
                if not running:
                    raise RuntimeError(f"cells {sorted(n for _, n in pending)} wait for cells that never ran")
                for ref in runner.wait(list(running)):
                    done(running.pop(ref), runner.result(ref))
        finally:
            runner.close()
        return results
    import multiprocessing
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

    running = {}
    with ProcessPoolExecutor(max_workers=jobs, mp_context=multiprocessing.get_context("spawn")) as ex:
        while pending or running:
            for c in ready():
                log(f"[{c['name']}] start (worker)")
                running[ex.submit(run_cell, c)] = c
            if not running:
                raise RuntimeError(f"cells {sorted(n for _, n in pending)} wait for cells that never ran")
            finished, _ = wait(list(running), return_when=FIRST_COMPLETED)
            for fut in finished:
                done(running.pop(fut), fut.result())  # a failed cell raises here, naming its error
    return results


def run_cells(cells: list[dict], jobs: int = 1, resume: bool = False, log=None,
              ray: RayOptions | None = None) -> dict[str, dict]:
    """Run the cells of one experiment (dependencies first): one after the other, in ``jobs`` worker
    processes, or as Ray tasks (``ray``).

    With ``resume``, a cell whose directory holds a finished ``cell.json`` of the same key is
    taken as it is.  Returns ``{name: result}``.
    """
    return {n: r for (_, n), r in _run_all_cells(cells, jobs, resume, log, ray).items()}


_OURS = ("config.json", "metrics.jsonl", "results.md", "results.json", "results.csv", "cells", "figures", "psf")
_OURS_ALL = ("config.json", "report.md", "report.json", "results.csv", "figures", *EXPERIMENTS)


def _prepare_dir(out: Path, name: str, ours, overwrite: bool, resume: bool, log, dry: bool = False) -> None:
    """Refuse a non-empty ``out`` unless ``overwrite`` (remove ``ours`` there) or ``resume`` (same experiment)."""
    from ..runs import RunDirError

    if out.exists() and not out.is_dir():
        raise RunDirError(f"{out} exists and is not a directory")
    if out.exists() and any(out.iterdir()):
        if overwrite:
            if dry:
                return
            log(f"--overwrite: removing the experiment in {out}")
            for n in ours:
                p = out / n
                if p.is_dir():
                    shutil.rmtree(p)
                elif p.exists():
                    p.unlink()
        elif resume:
            old = out / "config.json"
            if old.exists():
                prev = json.loads(old.read_text())
                if prev.get("experiment") != name:
                    raise RunDirError(f"{out} holds the {prev.get('experiment')!r} experiment, not {name!r}")
        else:
            raise RunDirError(f"{out} is not empty; choose another --out, --overwrite it, or --resume it")


def _check_run(jobs, overwrite, resume, ray):
    _check(jobs >= 1, "jobs", f"must be >= 1, got {jobs}")
    if overwrite and resume:
        raise ConfigError("--overwrite", "--overwrite and --resume exclude each other")
    if ray is not None:
        _check(ray.cpus_per_cell > 0, "cpus_per_cell", f"must be > 0, got {ray.cpus_per_cell}")
        _check(ray.gpus_per_cell >= 0, "gpus_per_cell", f"must be >= 0, got {ray.gpus_per_cell}")
        from .experiment_ray import ray_available

        if not ray_available():
            raise ConfigError("--ray", "needs Ray, which is not installed: pip install 'po4ao[ray]'")


def _write_config(out: Path, meta: dict, command: str | None) -> None:
    from ..runs import atomic_write_text, json_safe

    out.mkdir(parents=True, exist_ok=True)
    meta["command"] = command
    meta["started"] = time.strftime("%Y-%m-%d %H:%M:%S")
    atomic_write_text(out / "config.json", json.dumps(json_safe(meta), indent=1, default=str))


def _finish(name: str, meta: dict, cells: list[dict], results: dict, out: Path, **extra) -> dict:
    """Report one experiment (figures, results.md/.csv/.json); returns the summary."""
    from ..runs import atomic_write_text, json_safe
    from . import experiment_report

    summary = experiment_report.report(name, meta, cells, results, out)
    summary.update(out=str(out), dir=str(out), **extra)
    atomic_write_text(out / "results.json", json.dumps(json_safe(summary), indent=1))
    return summary


def run_experiment(name: str, opts: ExperimentOptions, out: str | Path, jobs: int = 1, overwrite: bool = False,
                   resume: bool = False, log=None, command: str | None = None,
                   ray: RayOptions | None = None) -> dict:
    """Plan, run and report one experiment in directory ``out``; returns the summary (results.json).

    ``name`` may be ``all``: every experiment, in ``out/<name>/``, and one report (:func:`run_all`).
    ``out`` must be new or empty, unless ``overwrite`` (po4ao's experiment files there are
    removed first) or ``resume`` (finished cells of the same plan are kept).  ``ray``: the cells
    run as Ray tasks, their files gathered back into ``out``.
    """
    if name == "all":
        return run_all(opts, out, jobs=jobs, overwrite=overwrite, resume=resume, log=log, command=command, ray=ray)
    log = log or (lambda m: print(m, file=sys.stderr, flush=True))
    _check_run(jobs, overwrite, resume, ray)
    meta, cells = plan_experiment(name, opts, out)
    out = Path(out)
    _prepare_dir(out, name, _OURS, overwrite, resume, log)
    _write_config(out, meta, command)
    t0 = time.perf_counter()
    results = run_cells(cells, jobs=jobs, resume=resume, log=log, ray=ray)
    wall = time.perf_counter() - t0
    return _finish(name, meta, cells, results, out, wall_s=wall, n_cells=len(cells), jobs=jobs,
                   ray=None if ray is None else (ray.address or "local"))


def options_for(name: str, opts: ExperimentOptions) -> ExperimentOptions:
    """``opts`` as experiment ``name`` takes them: the options that do not apply to it dropped (for ``all``)."""
    o = copy.deepcopy(opts)
    for opt, names in APPLIES.items():
        if name not in names:
            setattr(o, opt, None)
    return o


def run_all(opts: ExperimentOptions, out: str | Path, jobs: int = 1, overwrite: bool = False, resume: bool = False,
            log=None, command: str | None = None, ray: RayOptions | None = None) -> dict:
    """``po4ao experiment all``: every experiment in ``out/<name>/`` (one pool or Ray session for all
    their cells), then one report (``report.md``, ``report.json``, ``results.csv``, ``figures/``)
    with each of our results beside the paper's numbers.

    Every option is passed to the experiments it applies to (``--delays`` to ``delay``, ...).
    """
    log = log or (lambda m: print(m, file=sys.stderr, flush=True))
    _check_run(jobs, overwrite, resume, ray)
    out = Path(out)
    plans = {n: plan_experiment(n, options_for(n, opts), out / n) for n in EXPERIMENTS}  # every option checked first
    _prepare_dir(out, "all", _OURS_ALL, overwrite, resume, log)
    for n in EXPERIMENTS:
        _prepare_dir(out / n, n, _OURS, overwrite, resume, log)
    _write_config(out, {"experiment": "all", "experiments": list(EXPERIMENTS), "options": dataclasses.asdict(opts)},
                  command)
    for n, (meta, _) in plans.items():
        _write_config(out / n, meta, command)
    t0 = time.perf_counter()
    every = [c for n in EXPERIMENTS for c in plans[n][1]]
    results = _run_all_cells(every, jobs=jobs, resume=resume, log=log, ray=ray)
    wall = time.perf_counter() - t0
    subs = {}
    for n, (meta, cells) in plans.items():
        res = {c["name"]: results[_uid(c)] for c in cells}
        subs[n] = _finish(n, meta, cells, res, out / n, wall_s=sum(r.get("wall_s") or 0 for r in res.values()),
                          n_cells=len(cells), jobs=jobs, ray=None if ray is None else (ray.address or "local"))
    return _finish_all(subs, out, wall_s=wall, jobs=jobs, ray=None if ray is None else (ray.address or "local"))


def _finish_all(subs: dict, out: Path, **extra) -> dict:
    from ..runs import atomic_write_text, json_safe
    from . import experiment_report

    summary = experiment_report.report_all(subs, out)
    summary.update(experiment="all", dir=str(out), out=str(out), n_cells=len(summary["cells"]), **extra)
    atomic_write_text(out / "report.json", json.dumps(json_safe(summary), indent=1))
    return summary


def plot_only(name: str, out: str | Path, log=None) -> dict:
    """``--plot-only DIR``: redraw the figures and rewrite the tables of a finished experiment from its saved results.

    Nothing runs: the plan is rebuilt from ``DIR/config.json`` and every cell's ``cell.json`` must
    be there with the plan's key (an unfinished experiment: ``--resume`` it first).
    """
    from ..runs import RunDirError

    out = Path(out)
    p = out / "config.json"
    if not p.exists():
        raise RunDirError(f"{out} holds no experiment (no config.json)")
    meta = json.loads(p.read_text())
    if meta.get("experiment") != name:
        raise RunDirError(f"{out} holds the {meta.get('experiment')!r} experiment, not {name!r}")
    old = {}
    for f in ("results.json", "report.json"):
        if (out / f).exists():
            try:
                old = json.loads((out / f).read_text())
            except ValueError:
                old = {}
    if name == "all":
        subs = {n: plot_only(n, out / n, log) for n in meta.get("experiments", EXPERIMENTS)}
        return _finish_all(subs, out, wall_s=old.get("wall_s"), jobs=old.get("jobs"), ray=old.get("ray"),
                           plot_only=True)
    o = dict(meta["options"])
    if o.get("late_episodes") is not None:
        o["late_episodes"] = tuple(o["late_episodes"])
    fields = {f.name for f in dataclasses.fields(ExperimentOptions)}
    _, cells = plan_experiment(name, ExperimentOptions(**{k: v for k, v in o.items() if k in fields}), out)
    keys = {c["name"]: c["key"] for c in meta.get("cells", [])}
    results, missing = {}, []
    for c in cells:
        r = _load_cell(Path(c["dir"]) / "cell.json", keys.get(c["name"], c["key"]))
        if r is None:
            missing.append(c["name"])
        else:
            results[c["name"]] = r
    if missing:
        raise RunDirError(f"{out}: no finished results for cell(s) {', '.join(missing)}; "
                          f"run `po4ao experiment {name} --resume --out {out}` first")
    return _finish(name, meta, cells, results, out, wall_s=old.get("wall_s"), n_cells=len(cells),
                   jobs=old.get("jobs"), ray=old.get("ray"), plot_only=True)
