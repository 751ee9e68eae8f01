"""``po4ao.run(plant, ...)``: the main job on a plant object the user built."""

from __future__ import annotations

import json
import time
from pathlib import Path

from ..config import as_int, check
from ..learning.config import get_preset
from ..pipeline_check import check_pipeline
from .rundir import MAX_SEED, RunConfig, RunSpec

__all__ = ["run"]


def run(
    plant,
    preset: str = "cpu",
    out: str | Path | None = None,
    seed: int = 0,
    n_modes: int | None = None,
    resume: bool = False,
    overwrite: bool = False,
    validate: bool = True,
    progress: bool = True,
    log=None,
    heldout_frames: int = 5000,
    heldout_seeds: list[int] | None = None,
    **overrides,
) -> dict:
    """Run the main job (gain scan, integrator reference, PO4AO, held-out evaluation) on a plant object.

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
        Run :func:`po4ao.pipeline_check.check_pipeline` on the plant first.
    heldout_frames : int
        Frames per held-out seed on which the final policy, frozen, is compared with the
        integrator after training, as ``po4ao run`` does (0 skips; a plant with
        ``reproducible = False`` is never evaluated so).
    heldout_seeds : list of int, optional
        The held-out seeds (default ``seed + 1000`` and ``seed + 1001``).
    **overrides
        PO4AO settings as dotted keys, e.g. ``**{"rl.episodes": 20, "realtime.mode": "thread"}``.

    Returns
    -------
    dict
        The summary, same keys as ``po4ao run --json``; ``scenario`` is the plant's class
        name, ``backend`` is ``"python"`` and ``total_delay_frames`` the plant's
        ``total_delay`` attribute (None if absent).  Evaluate the run again later with
        :func:`po4ao.evaluate` ``(out, seeds, plant=plant)``.
    """
    seed = as_int(seed, "seed", f"must be an integer in 0..2**62, got {seed!r}")
    check(0 <= seed <= MAX_SEED, "seed", f"must be in 0..2**62, got {seed}")
    heldout_frames = as_int(heldout_frames, "heldout_frames", f"must be an integer >= 0, got {heldout_frames!r}")
    items = [f"{k}={_toml_value(v)}" for k, v in overrides.items()]
    po = get_preset(preset, items)  # bad settings are named before the plant is exercised
    po.validate("po4ao")
    spec = RunSpec(
        scenario=type(plant).__name__,
        backend="python",
        seed=seed,
        heldout_frames=heldout_frames,
        heldout_seeds=[as_int(s, "heldout_seeds", f"must be integer seeds, got {s!r}") for s in (heldout_seeds or [])],
    )
    spec.validate("run")
    if validate:
        check_pipeline(plant)
    cfg = RunConfig(run=spec, po4ao=po)
    if out is None:
        out = f"runs/{time.strftime('%Y%m%d-%H%M%S')}-{type(plant).__name__}-{po.preset}"
    from .main import run_job  # the job imports this module: at call time

    return run_job(
        cfg, out, resume=resume, progress=progress, log=log, plant=plant, n_modes=n_modes, overwrite=overwrite
    )


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return json.dumps(v)
    return repr(v)
