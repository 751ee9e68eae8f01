"""How long a bench's DM waits for po4ao during a whole main job, and what garbage collection costs it.

The main job (``po4ao.jobs.main.run_job``, the ``quick`` preset on ``tiny`` +1 frame unless told
otherwise) on a plant that runs on its own clock: the test suite's ``ClockedPlant``
(tests/test_free_running.py: the embedded simulator stepped by a thread every ``--period`` s,
the newest command applied, like ``po4ao bench-emulator --hz``).  Every DM write is
time-stamped; every full (generation 2) garbage collection is timed (``gc.callbacks``).

Two arms, each in a fresh process as ``po4ao run`` is (``--arms``; a warm process rarely runs a
full collection at all):

``freeze``    the job as it is (the heap frozen before the gain scan and after the agent is built,
              :func:`po4ao.jobs.resources.freeze_heap`);
``no-freeze`` the same job with that freeze replaced by a no-op.

Prints per arm: DM writes, the largest gaps between two writes (ms) and where they fell (the
job's last log line before), the write-interval p50/p99/p99.9, late frames (frames the clock
published without a new command), and the full collections (count, largest, total ms)::

    PYTHONPATH=src python benchmarks/speed/dm_gaps.py [--scenario tiny] [--preset quick] [--repeats 2]
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent.parent
sys.path.insert(0, str(HERE.parent))  # benchmarks/_common.py
sys.path.insert(0, str(ROOT / "tests"))  # the clocked plant

from _common import commit, machine_summary  # noqa: E402


def one_job(args, freeze: bool) -> dict:
    from test_free_running import ClockedPlant

    import po4ao.jobs.main as job_main
    from po4ao.jobs.main import RunConfig, RunSpec, run_job
    from po4ao.learning.config import get_preset
    from po4ao.sim import get_scenario

    real = job_main.freeze_heap
    if not freeze:
        job_main.freeze_heap = lambda collect: None
    plant = ClockedPlant(period=args.period)
    writes: list[float] = []
    step = plant.step

    def stamped(cmd):
        writes.append(time.perf_counter())
        return step(cmd)

    plant.step = stamped
    gcs: list[float] = []
    t_gc = {}

    def on_gc(phase, info):
        if info["generation"] != 2:
            return
        if phase == "start":
            t_gc["t"] = time.perf_counter()
        elif "t" in t_gc:
            gcs.append(time.perf_counter() - t_gc.pop("t"))

    over = [f"rl.episodes={args.episodes}", f"rl.episode_length={args.episode_length}"]
    cfg = RunConfig(
        run=RunSpec(scenario=args.scenario, seed=0, heldout_frames=0),
        po4ao=get_preset(args.preset, over),
        scenario=get_scenario(args.scenario, [f"loop.extra_delay_frames={args.extra_delay}"]),
    )
    logs: list[tuple[float, str]] = []
    gc.callbacks.append(on_gc)
    try:
        with tempfile.TemporaryDirectory() as d:
            run_job(
                cfg, Path(d) / "run", progress=False, log=lambda m: logs.append((time.perf_counter(), m)), plant=plant
            )
    finally:
        gc.callbacks.remove(on_gc)
        job_main.freeze_heap = real
        gc.unfreeze()  # the next arm starts from the same collector state
        plant.close()
    t = np.array(writes)
    d = np.diff(t)
    order = np.argsort(d)[::-1][: args.top]
    where = []
    for i in order:
        before = [m for tm, m in logs if tm <= t[i + 1]]
        where.append({"gap_ms": float(d[i] * 1e3), "after_log": before[-1][:80] if before else ""})
    return {
        "writes": int(len(t)),
        "late_frames": int(plant.late),
        "interval_ms": {q: float(np.percentile(d, p) * 1e3) for q, p in (("p50", 50), ("p99", 99), ("p999", 99.9))},
        "largest": where,
        "full_gc": {
            "count": len(gcs),
            "max_ms": float(max(gcs) * 1e3) if gcs else 0.0,
            "total_ms": float(sum(gcs) * 1e3),
        },
    }


def _pool(rs: list[dict], top: int) -> dict:
    """One arm's repeats together: sums of writes and late frames, the worst of the rest."""
    gaps = sorted((g for r in rs for g in r["largest"]), key=lambda g: -g["gap_ms"])[:top]
    return {
        "writes": sum(r["writes"] for r in rs),
        "late_frames": sum(r["late_frames"] for r in rs),
        "interval_ms": {q: max(r["interval_ms"][q] for r in rs) for q in ("p50", "p99", "p999")},
        "largest": gaps,
        "full_gc": {
            "count": sum(r["full_gc"]["count"] for r in rs),
            "max_ms": max(r["full_gc"]["max_ms"] for r in rs),
            "total_ms": sum(r["full_gc"]["total_ms"] for r in rs),
        },
        "repeats": len(rs),
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenario", default="tiny")
    ap.add_argument("--extra-delay", type=int, default=1)
    ap.add_argument("--preset", default="quick")
    ap.add_argument("--episodes", type=int, default=4)
    ap.add_argument("--episode-length", type=int, default=300)
    ap.add_argument("--period", type=float, default=0.002, help="the clock's frame period (s)")
    ap.add_argument("--arms", nargs="+", default=["freeze", "no-freeze"], choices=["freeze", "no-freeze"])
    ap.add_argument("--repeats", type=int, default=1, help="fresh processes per arm, alternating arms")
    ap.add_argument("--top", type=int, default=5)
    ap.add_argument("--child", default=None, help=argparse.SUPPRESS)  # one arm, in this process
    args = ap.parse_args(argv)
    import torch

    torch.set_num_threads(1)
    if args.child:
        print(json.dumps(one_job(args, args.child == "freeze")))
        return 0
    load0 = os.getloadavg()
    runs: dict[str, list[dict]] = {arm: [] for arm in args.arms}
    for _ in range(args.repeats):
        for arm in args.arms:
            cmd = [sys.executable, __file__, *(argv if argv is not None else sys.argv[1:]), "--child", arm]
            p = subprocess.run(cmd, capture_output=True, text=True, env=dict(os.environ, OMP_NUM_THREADS="1"))
            if p.returncode != 0:
                raise SystemExit(f"{arm} arm failed:\n{p.stderr[-3000:]}")
            runs[arm].append(json.loads(p.stdout.strip().splitlines()[-1]))
    out = {arm: _pool(rs, args.top) for arm, rs in runs.items()}
    print(f"## DM gaps over one main job ({time.strftime('%Y-%m-%d %H:%M')}, commit {commit()})\n")
    print(
        f"{machine_summary()}; load before {load0[0]:.2f}, after {os.getloadavg()[0]:.2f}; {args.scenario} "
        f"+{args.extra_delay}, preset {args.preset}, {args.episodes} episodes of {args.episode_length} frames, "
        f"clock period {args.period * 1e3:g} ms; {args.repeats} fresh process(es) per arm, alternating (the interval "
        "percentiles: the worst repeat's)\n"
    )
    print(
        "| arm | DM writes | late frames | interval p50 / p99 / p99.9 ms | largest gaps ms | full GCs | largest GC ms |"
    )
    print("|---|---|---|---|---|---|---|")
    for arm, r in out.items():
        iv = r["interval_ms"]
        gaps = ", ".join(f"{g['gap_ms']:.0f}" for g in r["largest"])
        print(
            f"| {arm} | {r['writes']} | {r['late_frames']} | {iv['p50']:.2f} / {iv['p99']:.2f} / {iv['p999']:.1f} "
            f"| {gaps} | {r['full_gc']['count']} | {r['full_gc']['max_ms']:.0f} |"
        )
    for arm, r in out.items():
        print(f"\n{arm}, the largest gaps:")
        for g in r["largest"]:
            print(f"- {g['gap_ms']:.1f} ms after: {g['after_log']}")
    print(json.dumps({"bench": "dm_gaps", "commit": commit(), "args": vars(args), "arms": out}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
