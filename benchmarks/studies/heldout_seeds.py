"""PO4AO on several training seeds, each evaluated frozen on held-out seeds (issue 9).

For each training seed: ``po4ao run`` (sync mode, the given preset and scenario), then
``po4ao evaluate`` of its final policy, frozen, on held-out turbulence/noise seeds.  Prints a
markdown table (mean ± sample std over the training seeds) stamped with date, machine,
commit and load, for benchmarks/RESULTS.md::

    python benchmarks/studies/heldout_seeds.py --seeds 1 2 3 --heldout 2000 2001 --out /tmp/heldout \\
        [--scenario ghost-like] [--extra-delay 1] [--preset cpu] [--set KEY=VALUE ...]

Each run takes ~3-6 minutes on the 2-core machine (ghost-like, cpu preset).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # benchmarks/_common.py
from _common import commit as _commit  # noqa: E402
from _common import ms as _ms
from _common import po4ao as _po4ao


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3], help="training seeds")
    ap.add_argument("--heldout", type=int, nargs="+", default=[2000, 2001], help="held-out evaluation seeds")
    ap.add_argument("--frames", type=int, default=5000, help="frames per held-out seed")
    ap.add_argument("--scenario", default="ghost-like")
    ap.add_argument("--extra-delay", type=int, default=1)
    ap.add_argument("--preset", default="cpu")
    ap.add_argument("--set", dest="overrides", action="append", default=[])
    ap.add_argument("--out", default="/tmp/po4ao-heldout")
    args = ap.parse_args()
    load0 = os.getloadavg()[0]
    t0 = time.time()
    rows = []
    for seed in args.seeds:
        out = Path(args.out) / f"seed{seed}"
        s = _po4ao(
            "run",
            "--scenario",
            args.scenario,
            "--extra-delay",
            args.extra_delay,
            "--preset",
            args.preset,
            "--seed",
            seed,
            "--out",
            out,
            "--overwrite",
            *[a for o in args.overrides for a in ("--set", o)],
        )
        e = _po4ao("evaluate", out, "--seeds", *args.heldout, "--frames", args.frames)
        rms = (
            (s["integrator_residual_rms_nm"] / s["po4ao_residual_rms_nm"]) ** 2
            if "po4ao_residual_rms_nm" in s
            else None
        )
        rows.append(
            {
                "seed": seed,
                "ratio": s["ratio"],
                "rms_ratio": rms,
                "first": s.get("first_episode_ratio"),
                "po_nm": s.get("po4ao_residual_rms_nm"),
                "int_nm": s.get("integrator_residual_rms_nm"),
                "frozen": e["ratio_mean"],
                "frozen_min_block": min(r["min_block_ratio"] for r in e["per_seed"]),
                "frozen_rms": e["rms_ratio_mean"],
                "guard_trips": s.get("guard_trips"),
                "wall_s": s["wall_s"],
            }
        )
        print(json.dumps(rows[-1]), file=sys.stderr, flush=True)
    commit = _commit()
    print(
        f"{args.scenario} +{args.extra_delay} frame(s), preset {args.preset} {' '.join(args.overrides)}, sync mode; "
        f"training seeds {args.seeds}, frozen evaluation on held-out seeds {args.heldout} x {args.frames} frames. "
        f"{time.strftime('%Y-%m-%d')}, {platform.machine()} {os.cpu_count()} cores, commit {commit}, "
        f"load {load0:.1f} -> {os.getloadavg()[0]:.1f}, {time.time() - t0:.0f} s.\n"
    )
    print(
        "| training seed | ratio while training (last 20%) | true-residual variance ratio | first PO4AO episode "
        "ratio | frozen held-out ratio | worst 500-frame block, frozen | frozen true-residual ratio | guard trips |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['seed']} | {r['ratio']:.3f} | {r['rms_ratio']:.3f} ({r['po_nm']:.1f} vs {r['int_nm']:.1f} nm) | "
            f"{r['first']:.2f} | {r['frozen']:.3f} | {r['frozen_min_block']:.2f} | {r['frozen_rms']:.3f} | "
            f"{r['guard_trips']} |"
        )
    print(
        f"| **mean ± std** | **{_ms(r['ratio'] for r in rows)}** | {_ms(r['rms_ratio'] for r in rows)} | "
        f"{_ms(r['first'] for r in rows)} | **{_ms(r['frozen'] for r in rows)}** | "
        f"{_ms(r['frozen_min_block'] for r in rows)} | {_ms(r['frozen_rms'] for r in rows)} | |"
    )
    print(
        json.dumps(
            {
                "scenario": args.scenario,
                "extra_delay": args.extra_delay,
                "preset": args.preset,
                "overrides": args.overrides,
                "heldout": args.heldout,
                "frames": args.frames,
                "mode": "sync",
                "rows": rows,
            }
        )
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
