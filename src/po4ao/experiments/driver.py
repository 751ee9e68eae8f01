"""``po4ao experiment NAME|all``: plan, run, report; and ``--plot-only`` from the saved results.

:func:`run_experiment` plans one experiment (:func:`~po4ao.experiments.protocol.plan_experiment`),
runs its cells (:func:`~po4ao.experiments.runner.run_cells`) and writes its report
(:func:`report`: the experiment's own tables and figures, plus what every experiment's report
shares).  :func:`run_all` does every registered experiment with one pool or Ray session and one
combined report (:mod:`po4ao.experiments.combined`); :func:`plot_only` redraws a finished one.

Output directory::

    config.json            options, resolved budgets, seeds, the plan (cells, parameters, dependencies, keys)
    cells/<cell>/          one directory per cell: a run directory of the main job or an integrator's; cell.json
    metrics.jsonl          every episode of every controller of every cell, one line each
    psf/*.fits             long-exposure PSFs (ScienceCamera.save_fits; headers name the cell)
    figures/*.png, *.pdf   the paper's figures
    results.md, results.json, results.csv   the table, one row per cell (mean ± spread over seeds
                           with several seeds), and the paper's numbers beside ours
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import shutil
import sys
import time
from pathlib import Path

from ..config import ConfigError
from .cells import Cell, load_cell
from .planning import options_for, plan_experiment
from .protocol import ExperimentOptions, check
from .registry import get_experiment, names
from .rows import CellResult, last_fraction
from .runner import RayOptions, run_cells
from .tables import fmt, write_csv

__all__ = ["run_experiment", "run_all", "plot_only", "report", "cell_entries", "experiment_names"]

_OURS = ("config.json", "metrics.jsonl", "results.md", "results.json", "results.csv", "cells", "figures", "psf")
_OURS_ALL = ("config.json", "report.md", "report.json", "results.csv", "figures")
_ENTRY_KEYS = ("ratio", "rms_ratio", "integrator_residual", "po4ao_residual")


def experiment_names() -> tuple[str, ...]:
    """The registered experiments, in the order ``all`` runs them."""
    return names()


def _log(log):
    return log or (lambda m: print(m, file=sys.stderr, flush=True))


# ---------------------------------------------------------------------- the report every experiment shares
def _metrics_lines(name: str, cells: list[Cell], results: dict[str, CellResult]) -> list[str]:
    out = []
    for c in cells:
        for ctrl, rows in (results[c.name].controllers or {}).items():
            for row in rows:
                out.append(
                    json.dumps(
                        {
                            "experiment": name,
                            "cell": c.name,
                            **c.params,
                            "controller": ctrl,
                            "seed": c.seed,
                            **row.to_json(),
                        }
                    )
                )
    return out


def cell_entries(name: str, meta: dict, cells: list[Cell], results: dict[str, CellResult]) -> list[dict]:
    """One entry per cell: ``experiment``, ``cell``, ``kind``, its parameters, ``seed``, ``ratio``,
    ``rms_ratio``, ``integrator_residual``, ``po4ao_residual``, ``wall_s`` (``--json``'s ``cells``).

    A PO4AO cell: the main job's numbers (last 20% of the PO4AO episodes, the integrator on the
    same frames).  An integrator cell: its own ‖o‖² as ``integrator_residual``.  The experiment
    may rewrite them (:meth:`~po4ao.experiments.protocol.Experiment.entries`).
    """
    out = []
    for c in cells:
        r = results[c.name]
        s = r.summary or {}
        e = {
            "experiment": name,
            "cell": c.name,
            "kind": c.kind,
            **c.params,
            "seed": c.seed,
            **{k: s.get(k) for k in _ENTRY_KEYS},
            "wall_s": r.wall_s,
        }
        if c.kind == "integrator":
            e["integrator_residual"] = last_fraction([x.mean_obs_sq for x in r.episodes()])
        out.append(e)
    return get_experiment(name).entries(meta, cells, results, out)


def report(name: str, meta: dict, cells: list[Cell], results: dict[str, CellResult], out: Path) -> dict:
    """Write ``metrics.jsonl``, the figures (PNG + PDF), ``results.md`` and ``results.csv``; return the
    summary (``results.json``; ``cells``: :func:`cell_entries`)."""
    from ..runs import atomic_write_text

    exp = get_experiment(name)
    out = Path(out)
    (out / "figures").mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "metrics.jsonl", "\n".join(_metrics_lines(name, cells, results)) + "\n")
    r = exp.report(meta, cells, results, out)
    md = r.pop("markdown")
    md += ["", "## Figures (PDF beside each PNG)", ""]
    md += [f"![{k}]({Path(v).relative_to(out)})" for k, v in r["figures"].items()]
    md += ["", "## Cells", "", "| cell | kind | seconds | directory |", "|---|---|---|---|"]
    md += [
        f"| {c.name} | {c.kind} | {fmt(results[c.name].wall_s, '{:.1f}')} | {Path(c.dir).relative_to(out)} |"
        for c in cells
    ]
    atomic_write_text(out / "results.md", "\n".join(md) + "\n")
    write_csv(out / "results.csv", r["rows"])
    return {
        "experiment": name,
        "scenario": meta["scenario"],
        "preset": meta["preset"],
        "budget": meta.get("budget"),
        "training_seeds": meta["training_seeds"],
        "heldout_seeds": meta.get("heldout_seeds"),
        "paper": {"section": exp.section, "quotes": [{"key": k, "quote": q, "value": v} for k, q, v in exp.quotes]},
        **r,
        "cells": cell_entries(name, meta, cells, results),
        "table": str(out / "results.md"),
        "csv": str(out / "results.csv"),
    }


# ---------------------------------------------------------------------- directories
def _prepare_dir(out: Path, name: str, ours, overwrite: bool, resume: bool, log) -> None:
    """Refuse a non-empty ``out`` unless ``overwrite`` (remove ``ours`` there) or ``resume`` (same experiment)."""
    from ..runs import RunDirError

    if out.exists() and not out.is_dir():
        raise RunDirError(f"{out} exists and is not a directory")
    if out.exists() and any(out.iterdir()):
        if overwrite:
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
    check(jobs >= 1, "jobs", f"must be >= 1, got {jobs}")
    if overwrite and resume:
        raise ConfigError("--overwrite", "--overwrite and --resume exclude each other")
    if ray is not None:
        check(ray.cpus_per_cell > 0, "cpus_per_cell", f"must be > 0, got {ray.cpus_per_cell}")
        check(ray.gpus_per_cell >= 0, "gpus_per_cell", f"must be >= 0, got {ray.gpus_per_cell}")
        from . import runner

        if not runner.ray_available():
            raise ConfigError("--ray", "needs Ray, which is not installed: pip install 'po4ao[ray]'")


def _write_config(out: Path, meta: dict, command: str | None) -> None:
    from ..runs import atomic_write_text, json_safe

    out.mkdir(parents=True, exist_ok=True)
    meta["command"] = command
    meta["started"] = time.strftime("%Y-%m-%d %H:%M:%S")
    atomic_write_text(out / "config.json", json.dumps(json_safe(meta), indent=1, default=str))


def _finish(name: str, meta: dict, cells: list[Cell], results: dict, out: Path, **extra) -> dict:
    """Report one experiment; write results.json; return the summary."""
    from ..runs import atomic_write_text, json_safe

    summary = report(name, meta, cells, results, out)
    summary.update(out=str(out), dir=str(out), **extra)
    atomic_write_text(out / "results.json", json.dumps(json_safe(summary), indent=1))
    return summary


def _finish_all(subs: dict, out: Path, **extra) -> dict:
    from ..runs import atomic_write_text, json_safe
    from .combined import report_all

    summary = report_all(subs, out)
    summary.update(experiment="all", dir=str(out), out=str(out), n_cells=len(summary["cells"]), **extra)
    atomic_write_text(out / "report.json", json.dumps(json_safe(summary), indent=1))
    return summary


@contextlib.contextmanager
def _resume_hint_on_interrupt(name: str, out: Path, log):
    """On Ctrl-C / SIGTERM: say what is kept and the command that goes on (then the interrupt goes on up)."""
    try:
        yield
    except KeyboardInterrupt:
        log(
            f"interrupted: the finished cells are kept in {out}; po4ao experiment {name} --resume --out {out} "
            "(the same options) runs the others, an interrupted cell from scratch"
        )
        raise


# ---------------------------------------------------------------------- the commands
def run_experiment(
    name: str,
    opts: ExperimentOptions,
    out: str | Path,
    jobs: int = 1,
    overwrite: bool = False,
    resume: bool = False,
    log=None,
    command: str | None = None,
    ray: RayOptions | None = None,
) -> dict:
    """Plan, run and report one experiment in directory ``out``; returns the summary (results.json).

    ``name`` may be ``all``: every experiment, in ``out/<name>/``, and one report (:func:`run_all`).
    ``out`` must be new or empty, unless ``overwrite`` (po4ao's experiment files there are
    removed first) or ``resume`` (finished cells of the same plan are kept).  ``ray``: the cells
    run as Ray tasks, their files gathered back into ``out``.
    """
    if name == "all":
        return run_all(opts, out, jobs=jobs, overwrite=overwrite, resume=resume, log=log, command=command, ray=ray)
    log = _log(log)
    _check_run(jobs, overwrite, resume, ray)
    meta, cells = plan_experiment(name, opts, out)
    out = Path(out)
    _prepare_dir(out, name, _OURS, overwrite, resume, log)
    _write_config(out, meta, command)
    t0 = time.perf_counter()
    with _resume_hint_on_interrupt(name, out, log):
        results = {n: r for (_, n), r in run_cells(cells, jobs=jobs, resume=resume, log=log, ray=ray).items()}
    wall = time.perf_counter() - t0
    return _finish(
        name,
        meta,
        cells,
        results,
        out,
        wall_s=wall,
        n_cells=len(cells),
        jobs=jobs,
        ray=None if ray is None else (ray.address or "local"),
    )


def run_all(
    opts: ExperimentOptions,
    out: str | Path,
    jobs: int = 1,
    overwrite: bool = False,
    resume: bool = False,
    log=None,
    command: str | None = None,
    ray: RayOptions | None = None,
) -> dict:
    """``po4ao experiment all``: every experiment in ``out/<name>/`` (one pool or Ray session for all
    their cells), then one report (``report.md``, ``report.json``, ``results.csv``, ``figures/``)
    with each of our results beside the paper's numbers.

    Every option is passed to the experiments it applies to (``--delays`` to ``delay``, ...).
    """
    log = _log(log)
    _check_run(jobs, overwrite, resume, ray)
    out = Path(out)
    names = experiment_names()
    plans = {n: plan_experiment(n, options_for(n, opts), out / n) for n in names}  # every option checked first
    _prepare_dir(out, "all", (*_OURS_ALL, *names), overwrite, resume, log)
    for n in names:
        _prepare_dir(out / n, n, _OURS, overwrite, resume, log)
    _write_config(out, {"experiment": "all", "experiments": list(names), "options": dataclasses.asdict(opts)}, command)
    for n, (meta, _) in plans.items():
        _write_config(out / n, meta, command)
    t0 = time.perf_counter()
    with _resume_hint_on_interrupt("all", out, log):
        results = run_cells([c for n in names for c in plans[n][1]], jobs=jobs, resume=resume, log=log, ray=ray)
    wall = time.perf_counter() - t0
    subs = {}
    ray_name = None if ray is None else (ray.address or "local")
    for n, (meta, cells) in plans.items():
        res = {c.name: results[(c.experiment, c.name)] for c in cells}
        subs[n] = _finish(
            n,
            meta,
            cells,
            res,
            out / n,
            wall_s=sum(r.wall_s or 0 for r in res.values()),
            n_cells=len(cells),
            jobs=jobs,
            ray=ray_name,
        )
    return _finish_all(subs, out, wall_s=wall, jobs=jobs, ray=ray_name)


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
        subs = {n: plot_only(n, out / n, log) for n in meta.get("experiments", experiment_names())}
        return _finish_all(
            subs, out, wall_s=old.get("wall_s"), jobs=old.get("jobs"), ray=old.get("ray"), plot_only=True
        )
    o = dict(meta["options"])
    if o.get("late_episodes") is not None:
        o["late_episodes"] = tuple(o["late_episodes"])
    fields = {f.name for f in dataclasses.fields(ExperimentOptions)}
    _, cells = plan_experiment(name, ExperimentOptions(**{k: v for k, v in o.items() if k in fields}), out)
    keys = {c["name"]: c["key"] for c in meta.get("cells", [])}
    results, missing = {}, []
    for c in cells:
        r = load_cell(Path(c.dir) / "cell.json", keys.get(c.name, c.key))
        if r is None:
            missing.append(c.name)
        else:
            results[c.name] = r
    if missing:
        raise RunDirError(
            f"{out}: no finished results for cell(s) {', '.join(missing)}; "
            f"run `po4ao experiment {name} --resume --out {out}` first"
        )
    return _finish(
        name,
        meta,
        cells,
        results,
        out,
        wall_s=old.get("wall_s"),
        n_cells=len(cells),
        jobs=old.get("jobs"),
        ray=old.get("ray"),
        plot_only=True,
    )
