"""Planning an experiment: the options every experiment shares, checked once, then the experiment's own plan.

:func:`plan_experiment` validates seeds, budget and episode counts and the options an
experiment does not take, resolves the PO4AO config (``--preset``, ``--quick``, ``--smoke``, ``--set``)
and hands the experiment a :class:`~po4ao.experiments.protocol.Plan` to add its cells to;
then it gives every cell its content key.  Nothing runs, nothing is written.
"""

from __future__ import annotations

import copy
import dataclasses
import json
from pathlib import Path

from ..config import ConfigError
from .cells import Cell, content_key
from .protocol import (
    OPTIONAL,
    QUICK_HELDOUT,
    SMALL_CAMERA_EVERY,
    SMOKE_HELDOUT,
    SMOKE_OVERRIDES,
    Experiment,
    ExperimentOptions,
    Plan,
    check,
    flag,
)
from .registry import REGISTRY, get_experiment

__all__ = ["plan_experiment", "options_for", "applies"]


def applies(option: str) -> tuple[str, ...]:
    """The experiments that take ``option`` (one of :data:`OPTIONAL`)."""
    return tuple(n for n, e in REGISTRY.items() if option in e.takes)


def options_for(name: str, opts: ExperimentOptions) -> ExperimentOptions:
    """``opts`` as experiment ``name`` takes them: the options that do not apply to it dropped (for ``all``)."""
    o = copy.deepcopy(opts)
    for opt in OPTIONAL:
        if opt not in get_experiment(name).takes:
            setattr(o, opt, None)
    return o


def _budget(exp: Experiment, o: ExperimentOptions):
    """The PO4AO config (budget, device), the scenario overrides and the episode counts of the experiment."""
    from ..jobs.rundir import split_overrides
    from ..learning.config import get_preset

    for opt in OPTIONAL:
        names = applies(opt)
        if getattr(o, opt) is not None and exp.name not in names:
            raise ConfigError(
                flag(opt),
                f"applies to the {' and '.join(names)} experiment"
                f"{'s' if len(names) > 1 else ''} only, not to {exp.name!r}",
            )
    scen_over, po_over = split_overrides(list(o.overrides))
    if o.quick and o.smoke:
        raise ConfigError("--smoke", "--quick and --smoke exclude each other")
    items = list(SMOKE_OVERRIDES) if o.smoke else []
    items += po_over
    if o.warmup is not None:
        check(o.warmup >= 1, "warmup", f"must be >= 1, got {o.warmup}")
        items += [f"rl.warmup_episodes={o.warmup}", f"replay.warmup_buffer_episodes={o.warmup}"]
    if o.episode_length is not None:
        check(o.episode_length >= 10, "episode_length", f"must be >= 10 frames, got {o.episode_length}")
        items.append(f"rl.episode_length={o.episode_length}")
    items += [
        f"device.threads={o.threads}",
        f"device.inference={json.dumps(o.device)}",
        f"device.training={json.dumps(o.device)}",
    ]
    pc = get_preset("quick" if o.quick or o.smoke else o.preset, items)
    W = pc.rl.warmup_episodes
    if o.episodes is not None:
        E = o.episodes
    elif o.smoke:
        E = exp.smoke_episodes
    elif o.quick:
        E = exp.quick_episodes or pc.rl.episodes
    else:
        E = exp.episodes(pc, W)
    check(E >= 1, "episodes", f"must be >= 1, got {E}")
    pc.rl.episodes = E
    return pc, scen_over, W, E


def plan_experiment(name: str, opts: ExperimentOptions, out: str | Path) -> tuple[dict, list[Cell]]:
    """Validate the options and plan experiment ``name``: ``(meta, cells)`` (nothing runs, nothing is written).

    ``meta`` is what ``config.json`` records (options, resolved budget, seeds, the cells and
    their content keys).

    Raises
    ------
    ConfigError
        A bad option, its key the flag (``--history``, ``--late-episodes``, ...), or a bad
        ``--set`` override (its key the setting).
    """
    exp = get_experiment(name)
    o = opts
    check(bool(o.seeds), "seeds", "needs at least one seed")
    check(len(set(o.seeds)) == len(o.seeds), "seeds", f"repeats a seed: {o.seeds}")
    check(all(0 <= s <= 2**62 for s in o.seeds), "seeds", "seeds must be in 0..2**62")
    pc, scen_over, W, E = _budget(exp, o)
    heldout = (
        o.heldout_frames
        if o.heldout_frames is not None
        else (SMOKE_HELDOUT if o.smoke else QUICK_HELDOUT if o.quick else 5000)
    )
    every = o.camera_every if o.camera_every is not None else (SMALL_CAMERA_EVERY if o.quick or o.smoke else 1)
    check(every >= 1, "camera_every", f"must be >= 1, got {every}")
    scen_name = o.scenario or exp.scenario
    meta = {
        "experiment": name,
        "scenario": scen_name,
        "preset": pc.preset,
        "budget": "smoke" if o.smoke else "quick" if o.quick else "full",
        "episode_length": pc.rl.episode_length,
        "warmup_episodes": W,
        "episodes": E,
        "training_seeds": list(o.seeds),
        "options": dataclasses.asdict(o),
    }
    p = Plan(
        exp=exp,
        opts=o,
        pc=pc,
        scen_over=scen_over,
        W=W,
        E=E,
        scen_name=scen_name,
        out=Path(out),
        heldout=heldout,
        every=every,
        meta=meta,
    )
    exp.plan(p)
    keys: dict[str, str] = {}
    for c in p.cells:
        c.key = keys[c.name] = content_key(c, [keys[d] for d in c.deps])
    meta["heldout_seeds"] = (
        {
            "seeds": "training seed + 1000, + 1001",
            "frames": heldout,
            "what": "the final PO4AO policy, frozen, vs the best-gain integrator",
        }
        if exp.heldout and heldout > 0
        else None
    )
    meta["cells"] = [
        {"name": c.name, "kind": c.kind, "seed": c.seed, "params": c.params, "deps": c.deps, "key": c.key}
        for c in p.cells
    ]
    return meta, p.cells
