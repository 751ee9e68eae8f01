"""The frozen policy engaged on a loop the integrator closed (issue 9's 10 000-frame target).

Trains the main job (``po4ao run --scenario S --preset P --extra-delay D --seed N
--heldout-frames 0``), then evaluates its final policy frozen (``po4ao evaluate --handover H``)
on held-out seeds for each hand-over H, and prints the ratio and the per-block ratios as a
markdown table (and a JSON line)::

    python benchmarks/studies/handover.py [--seed 0] [--heldout 5000 5001] [--frames 10000]
        [--block 1000] [--handovers 0 50 200]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # benchmarks/_common.py
from _common import commit as _commit  # noqa: E402
from _common import po4ao as _po4ao


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="ghost-like")
    ap.add_argument("--preset", default="cpu")
    ap.add_argument("--extra-delay", type=int, default=1)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--heldout", type=int, nargs="+", default=[5000, 5001])
    ap.add_argument("--frames", type=int, default=10000)
    ap.add_argument("--block", type=int, default=1000)
    ap.add_argument("--handovers", type=int, nargs="+", default=[0, 50, 200])
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    out = Path(args.out or tempfile.mkdtemp(prefix="po4ao-handover-")) / "run"
    load0, t0 = os.getloadavg()[0], time.time()
    s = _po4ao(
        "run",
        "--scenario",
        args.scenario,
        "--preset",
        args.preset,
        "--extra-delay",
        args.extra_delay,
        "--seed",
        args.seed,
        "--heldout-frames",
        0,
        "--out",
        out,
        "--overwrite",
    )
    rows = []
    for h in args.handovers:
        e = _po4ao(
            "evaluate", out, "--seeds", *args.heldout, "--frames", args.frames, "--block", args.block, "--handover", h
        )
        for r in e["per_seed"]:
            rows.append(
                {
                    "handover": h,
                    "seed": r["seed"],
                    "ratio": r["ratio"],
                    "blocks": r["block_ratios"],
                    "min_block": r["min_block_ratio"],
                    "rms_ratio": r.get("rms_ratio"),
                }
            )
        print(json.dumps(rows[-1]), file=sys.stderr, flush=True)
    commit = _commit()
    print(
        f"`po4ao run --scenario {args.scenario} --preset {args.preset} --extra-delay {args.extra_delay} --seed "
        f"{args.seed}` (sync; ratio {s['ratio']:.3f} while training), its final policy frozen on held-out seeds "
        f"{args.heldout} x {args.frames} frames after an integrator hand-over of H frames (`po4ao evaluate "
        f"--handover H`; both controllers scored on the same frames after it). "
        f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime(t0))}, {platform.machine()} {os.cpu_count()} cores, "
        f"commit {commit}, load {load0:.1f} -> {os.getloadavg()[0]:.1f}, {time.time() - t0:.0f} s.\n"
    )
    print(f"| hand-over H | seed | ratio | worst {args.block}-frame block | per block | true-residual variance ratio |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        rms = "n/a" if r["rms_ratio"] is None else f"{r['rms_ratio']:.2f}"
        print(
            f"| {r['handover']}{' (flat DM)' if r['handover'] == 0 else ''} | {r['seed']} | {r['ratio']:.3f} | "
            f"{r['min_block']:.2f} | {', '.join(f'{x:.2f}' for x in r['blocks'])} | {rms} |"
        )
    print(json.dumps({"train_ratio": s["ratio"], "rows": rows}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
