"""The value of each of po4ao's deviations from the paper's method, one at a time (issue 9, item 4).

The ``cpu`` preset differs from the method as published (``cpu-paper``) in named options
(:mod:`po4ao.learning.config`).  For each deviation this script runs the ``cpu`` preset
with that one option put back to the paper's value, on the same training seeds, in sync
mode, and evaluates each final policy frozen on held-out seeds (``po4ao evaluate``), beside
the ``cpu`` preset itself in the same run (``--only ... cpu-paper`` adds the paper's method,
every deviation reverted, which ``run_all --only heldout_seeds_paper`` measures on its own)::

    python benchmarks/studies/deviations.py --seeds 4 5 6 --heldout 2000 2001 --jobs 2 [--only skip head ...]

A variant below ``cpu`` says what that deviation buys.  Runs are independent processes
(one thread each), ``--jobs`` at a time; ~5-6 minutes per run on the 2-core machine.
Prints a markdown table (mean ± sample std over the training seeds; guard trips and
divergent episodes summed) stamped with date, machine, commit and load, then one JSON line.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # benchmarks/_common.py
from _common import ms as _ms  # noqa: E402
from _common import po4ao as _po4ao

VARIANTS = {
    # name: (preset, overrides, what it is)
    "cpu": ("cpu", [], "po4ao's method (all deviations)"),
    "skip": ("cpu", ["nn.policy_skip=false"], "no integrator skip: a plain CNN followed by P_m"),
    "head": ("cpu", ["nn.policy_head=clamp", "nn.policy_bound=0.08"], "hard clamp ±0.08 instead of the tanh bound 0.1"),
    "rollout": ("cpu", ["nn.rollout=member0"], "rollouts scored on ensemble member 0, not the mean"),
    "inputs": ("cpu", ["nn.input_scaling=false"], "raw inputs, not divided by the warm-up RMS"),
    "optim": ("cpu", ["training.lr_policy=1e-3", "training.grad_clip=0"], "policy Adam 1e-3, no gradient clipping"),
    # the two halves of "optim", apart (which of them makes the frozen policy unsafe on tuning seed 2)
    "lr": ("cpu", ["training.lr_policy=1e-3"], "policy Adam 1e-3, gradient clipping kept"),
    "noclip": ("cpu", ["training.grad_clip=0"], "no gradient clipping, policy Adam 5e-4 kept"),
    # the paper's rate early (faster learning), a quarter of it by the last round (a steadier final policy)
    "lrdecay": (
        "cpu",
        ["training.lr_policy=1e-3", "training.lr_policy_final=2.5e-4"],
        "policy Adam 1e-3 falling linearly to 2.5e-4 over the run, clipping kept",
    ),
    # the failure case above with the fast divergence guard on (a 10-frame mean above 2x the integrator)
    "inputs-fast": (
        "cpu",
        ["nn.input_scaling=false", "realtime.guard_fast_factor=2"],
        "raw inputs, with the fast guard (10-frame mean > 2x the integrator)",
    ),
    "replay": ("cpu", ["replay.replay_episodes=20"], "replay of the last 20 episodes, not the whole run"),
    # a candidate, not a deviation: the command leak that stopped the frozen k = 32 vibration decay
    "leak98": ("cpu", ["integrator.leak=0.98"], "command leak 0.98 instead of 0.99 (integrator and PO4AO)"),
    "cpu-paper": ("cpu-paper", [], "the paper's method (every deviation reverted)"),
}


def _one(variant: str, seed: int, args) -> dict:
    preset, overrides, _ = VARIANTS[variant]
    out = Path(args.out) / variant / f"seed{seed}"
    sets = [a for o in overrides for a in ("--set", o)]
    s = _po4ao(
        "run",
        "--scenario",
        args.scenario,
        "--extra-delay",
        args.extra_delay,
        "--preset",
        preset,
        "--seed",
        seed,
        "--out",
        out,
        "--overwrite",
        *sets,
    )
    e = _po4ao("evaluate", out, "--seeds", *args.heldout, "--frames", args.frames)
    row = {
        "variant": variant,
        "seed": seed,
        "ratio": s["ratio"],
        "rms_ratio": s.get("rms_ratio"),
        "first": s.get("first_episode_ratio"),
        "frozen": e["ratio_mean"],
        "frozen_min_block": min(r["min_block_ratio"] for r in e["per_seed"]),
        "frozen_rms": e["rms_ratio_mean"],
        "guard_trips": int(s.get("guard_trips") or 0),
        "divergent": len(s.get("divergent_episodes") or []),
        "peak": s.get("peak_ratio_max"),
        "divergent_peaks": s.get("divergent_peak_ratios"),
        "wall_s": s["wall_s"],
    }
    print(json.dumps(row), file=sys.stderr, flush=True)
    return row


def _peaks(rs: list[dict]) -> str:
    """The worst 10-frame stretch of any PO4AO episode over the runs ÷ the integrator's level, and
    each divergent episode's (what a fast guard would have seen; n/a from older summaries)."""
    p = [r["peak"] for r in rs if r.get("peak") is not None]
    if not p:
        return "n/a"
    d = [x for r in rs for x in (r.get("divergent_peaks") or []) if x is not None]
    return f"{max(p):.2f}" + (f" ({', '.join(f'{x:.2f}' for x in d)})" if d else "")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[4, 5, 6], help="training seeds")
    ap.add_argument("--heldout", type=int, nargs="+", default=[2000, 2001], help="held-out evaluation seeds")
    ap.add_argument("--frames", type=int, default=3000, help="frames per held-out seed")
    ap.add_argument("--scenario", default="ghost-like")
    ap.add_argument("--extra-delay", type=int, default=1)
    ap.add_argument("--only", nargs="+", choices=list(VARIANTS), help="variants to run (default all)")
    ap.add_argument("--jobs", type=int, default=2, help="runs at a time")
    ap.add_argument("--out", default="/tmp/po4ao-deviations")
    args = ap.parse_args(argv)
    # by default the deviations one by one; cpu-paper (run_all heldout_seeds_paper), the halves of
    # "optim", the decaying rate, the fast guard and the leak candidate only with --only
    opt_in = ("cpu-paper", "lr", "noclip", "lrdecay", "inputs-fast", "leak98")
    names = args.only or [v for v in VARIANTS if v not in opt_in]
    load0, t0 = os.getloadavg()[0], time.time()
    tasks = [(v, s) for v in names for s in args.seeds]
    with ThreadPoolExecutor(max_workers=max(1, args.jobs)) as pool:  # each task runs its own processes
        rows = list(pool.map(lambda t: _one(t[0], t[1], args), tasks))
    commit = subprocess.run(
        ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, cwd=Path(__file__).parent
    ).stdout.strip()
    print(
        f"{args.scenario} +{args.extra_delay} frame(s), sync mode, training seeds {args.seeds}, frozen evaluation "
        f"on held-out seeds {args.heldout} x {args.frames} frames; {args.jobs} runs at a time, one thread each. "
        f"{time.strftime('%Y-%m-%d')}, {platform.machine()} {os.cpu_count()} cores, commit {commit}, "
        f"load {load0:.1f} -> {os.getloadavg()[0]:.1f}, {time.time() - t0:.0f} s.\n"
    )
    print(
        "| variant | what differs from `cpu` | ratio while training | frozen held-out ratio | worst frozen block "
        "| true-residual ratio (training) | first PO4AO episode | guard trips | divergent episodes "
        "| worst 10-frame stretch ÷ integrator (of the divergent episodes) |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|")
    for v in names:
        rs = [r for r in rows if r["variant"] == v]
        print(
            f"| {v} | {VARIANTS[v][2]} | {_ms(r['ratio'] for r in rs)} | {_ms(r['frozen'] for r in rs)} | "
            f"{min(r['frozen_min_block'] for r in rs):.2f} | {_ms(r['rms_ratio'] for r in rs)} | "
            f"{_ms(r['first'] for r in rs)} | {sum(r['guard_trips'] for r in rs)} | "
            f"{sum(r['divergent'] for r in rs)} | {_peaks(rs)} |"
        )
    print(
        "\nPer seed (ratio while training / frozen): "
        + "; ".join(
            f"{v}: " + ", ".join(f"{r['seed']} {r['ratio']:.2f}/{r['frozen']:.2f}" for r in rows if r["variant"] == v)
            for v in names
        )
    )
    print(json.dumps({"rows": rows, "seeds": args.seeds, "heldout": args.heldout, "commit": commit}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
