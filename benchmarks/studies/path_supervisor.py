"""A DM shifted after training: the policy with a fitted linear path, behind its path supervisor.

Trains (or reuses) one run per ``--preset`` on ghost-like +1 frame, then evaluates its final
policy with ``po4ao evaluate`` on held-out seeds, the DM shifted by each ``--shifts`` fraction
of the actuator pitch after calibration and training (frozen, and with ``--train`` still
learning): the ‖o‖² ratio to the best-gain integrator on the same shifted DM, both true
residuals, and where the guards tripped (the path supervisor's CNN-only fallback, the
divergence guard's integrator)::

    python benchmarks/studies/path_supervisor.py [--presets cpu-path cpu] [--seed 6]
        [--heldout 3004 3005] [--shifts 0 0.27 0.405] [--train-shift 0.27 ...] [--out /tmp/po4ao-path-sup]

Prints a markdown table and a JSON line.  ~25 min per preset on the 2-core machine (cpu-path:
a 10-20 min run, then 1 min per frozen shift and 5 min per still-learning seed).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # benchmarks/_common.py
from _common import commit as _commit  # noqa: E402
from _common import machine_summary


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--presets", nargs="+", default=["cpu-path", "cpu"])
    ap.add_argument("--seed", type=int, default=6)
    ap.add_argument("--heldout", type=int, nargs="+", default=[3004, 3005])
    ap.add_argument("--shifts", type=float, nargs="+", default=[0.0, 0.27, 0.405])
    ap.add_argument(
        "--train-shift",
        type=float,
        nargs="*",
        default=[0.27],
        help="shifts of the still-learning evaluation (on the first held-out seed; none: no such evaluation)",
    )
    ap.add_argument("--frames", type=int, default=4800)
    ap.add_argument("--handover", type=int, default=200)
    ap.add_argument("--out", default="/tmp/po4ao-path-sup")
    ap.add_argument("--reuse", action="store_true", help="reuse finished runs in --out")
    args = ap.parse_args(argv)

    from po4ao.jobs.evaluate import evaluate

    t0, rows = time.time(), []
    for preset in args.presets:
        run = Path(args.out) / f"{preset}-s{args.seed}"
        if not (args.reuse and (run / "summary.json").exists()):
            subprocess.run(
                [
                    sys.executable,
                    "-m",
                    "po4ao.cli",
                    "run",
                    "--scenario",
                    "ghost-like",
                    "--preset",
                    preset,
                    "--extra-delay",
                    "1",
                    "--seed",
                    str(args.seed),
                    "--heldout-frames",
                    "0",
                    "--out",
                    str(run),
                    "--overwrite",
                ],
                check=True,
                stdout=subprocess.DEVNULL,
            )
        cases = [(s, False) for s in args.shifts] + [(s, True) for s in args.train_shift if s >= 0]
        for shift, train in cases:
            seeds = args.heldout if not train else args.heldout[:1]
            out = evaluate(run, seeds, frames=args.frames, handover=args.handover, misregistration=shift, train=train)
            for r in out["per_seed"]:
                rows.append(
                    {
                        "preset": preset,
                        "shift_pitch": shift,
                        "mode": "learning" if train else "frozen",
                        "seed": r["seed"],
                        "ratio": r["ratio"],
                        "integrator_nm": r.get("integrator_residual_rms_nm"),
                        "po4ao_nm": r.get("po4ao_residual_rms_nm"),
                        "worst_block_nm": max(r.get("po4ao_rms_blocks") or [float("nan")]),
                        "path_trips": r.get("path_guard_trip_frames", []),
                        "guard_trips": r.get("guard_trip_frames", []),
                    }
                )
    print(
        f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, commit {_commit()}, {machine_summary()}, "
        f"{time.time() - t0:.0f} s, sync mode, training seed {args.seed}, ghost-like +1 frame\n"
    )
    print(
        "| preset | shift (pitch) | policy | held-out seed | ‖o‖² ratio | integrator nm | PO4AO nm | worst 500-frame block nm "
        "| path supervisor trips (frame) | integrator guard trips |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['preset']} | {r['shift_pitch']:g} | {r['mode']} | {r['seed']} | {r['ratio']:.2f} | "
            f"{r['integrator_nm']:.1f} | {r['po4ao_nm']:.1f} | {r['worst_block_nm']:.1f} | "
            f"{r['path_trips'] or '-'} | {r['guard_trips'] or '-'} |"
        )
    print(json.dumps({"seed": args.seed, "rows": rows, "commit": _commit(), "cpu": machine_summary()}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
