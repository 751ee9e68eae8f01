"""The guard's gain floor (``realtime.guard_min_gain``) with the DM shifted after training, over training seeds.

Trains (or reuses) one run per training seed (``--preset``, default ``cpu``) on ghost-like +1 frame, then evaluates each
final policy frozen with ``po4ao evaluate`` on held-out seeds, the DM shifted by each ``--shifts``
fraction of the 300 µm actuator pitch after calibration and training (0.27 = 80 µm, 0.405 =
120 µm), twice: with the gain floor off (``realtime.guard_min_gain=0``) and at ``--min-gain``
(the default, 1.1).  Prints one row per policy, shift and held-out seed (‖o‖² ratio to the
best-gain integrator on the same shifted DM, both true residuals, the guard's trips), then per
shift and arm the true residual's mean ± spread over all policies and seeds, the worst, and how
many were worse than the integrator; a JSON line last::

    python benchmarks/studies/gain_floor.py [--seeds 4 5 6] [--heldout 3006 3007] [--shifts 0 0.27 0.405]
        [--min-gain 1.1] [--preset cpu] [--out /tmp/po4ao-gain-floor] [--reuse]

~27 min on the 2-core machine (three 4-5 min runs, then about 40 s per evaluation).  Sync mode:
the ratios do not depend on the machine's load.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # benchmarks/_common.py
from _common import commit as _commit  # noqa: E402
from _common import machine_summary


def _train(run: Path, seed: int, reuse: bool, preset: str) -> None:
    if reuse and (run / "summary.json").exists():
        return
    cmd = [sys.executable, "-m", "po4ao.cli", "run", "--scenario", "ghost-like", "--preset", preset]
    cmd += ["--extra-delay", "1", "--seed", str(seed), "--heldout-frames", "0", "--out", str(run), "--overwrite"]
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[4, 5, 6], help="training seeds")
    ap.add_argument("--heldout", type=int, nargs="+", default=[3006, 3007])
    ap.add_argument("--shifts", type=float, nargs="+", default=[0.0, 0.27, 0.405])
    ap.add_argument("--min-gain", type=float, default=1.1)
    ap.add_argument("--preset", default="cpu", help="the trained runs' preset")
    ap.add_argument("--frames", type=int, default=4800)
    ap.add_argument("--handover", type=int, default=200)
    ap.add_argument("--out", default="/tmp/po4ao-gain-floor")
    ap.add_argument("--reuse", action="store_true", help="reuse finished runs in --out")
    args = ap.parse_args(argv)
    if set(args.seeds) & set(args.heldout):
        ap.error("--heldout: a training seed is no held-out seed")

    from po4ao.jobs.evaluate import evaluate

    t0, rows = time.time(), []
    arms = {"off": 0.0, "on": args.min_gain}
    for seed in args.seeds:
        run = Path(args.out) / f"{args.preset}-s{seed}"
        _train(run, seed, args.reuse, args.preset)
        for shift in args.shifts:
            for arm, g in arms.items():
                out = evaluate(
                    run,
                    args.heldout,
                    frames=args.frames,
                    handover=args.handover,
                    misregistration=shift,
                    guard=[f"realtime.guard_min_gain={g}"],
                )
                for r in out["per_seed"]:
                    rows.append(
                        {
                            "training_seed": seed,
                            "shift_pitch": shift,
                            "arm": arm,
                            "min_gain": g,
                            "seed": r["seed"],
                            "ratio": r["ratio"],
                            "integrator_nm": r["integrator_residual_rms_nm"],
                            "po4ao_nm": r["po4ao_residual_rms_nm"],
                            "guard_trips": r.get("guard_trip_frames", []),
                        }
                    )
    print(
        f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, commit {_commit()}, {machine_summary()}, "
        f"{time.time() - t0:.0f} s, sync mode, `{args.preset}` preset, ghost-like +1 frame, training seeds "
        f"{' '.join(map(str, args.seeds))}, held-out seeds {' '.join(map(str, args.heldout))}, frozen, "
        f"{args.frames} frames after a {args.handover}-frame integrator hand-over\n"
    )
    print(
        "| shift | gain floor | training seed | held-out seed | ‖o‖² ratio | integrator nm | PO4AO nm | guard trips (frame) |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['shift_pitch'] * 300:.0f} µm | {r['min_gain'] or 'off'} | {r['training_seed']} | {r['seed']} | "
            f"{r['ratio']:.2f} | {r['integrator_nm']:.1f} | {r['po4ao_nm']:.1f} | {r['guard_trips'] or '-'} |"
        )
    print(
        "\n| shift | gain floor | PO4AO nm, mean ± spread | worst | integrator nm, mean | worse than the integrator |"
    )
    print("|---|---|---|---|---|---|")
    summary = []
    for shift in args.shifts:
        for arm, g in arms.items():
            sel = [r for r in rows if r["shift_pitch"] == shift and r["arm"] == arm]
            nm = [r["po4ao_nm"] for r in sel]
            worse = sum(r["po4ao_nm"] > r["integrator_nm"] for r in sel)
            s = {
                "shift_pitch": shift,
                "min_gain": g,
                "po4ao_nm_mean": statistics.fmean(nm),
                "po4ao_nm_std": statistics.stdev(nm) if len(nm) > 1 else 0.0,
                "po4ao_nm_worst": max(nm),
                "integrator_nm_mean": statistics.fmean(r["integrator_nm"] for r in sel),
                "worse": worse,
                "n": len(sel),
            }
            summary.append(s)
            print(
                f"| {shift * 300:.0f} µm | {g or 'off'} | {s['po4ao_nm_mean']:.1f} ± {s['po4ao_nm_std']:.1f} | "
                f"{s['po4ao_nm_worst']:.1f} | {s['integrator_nm_mean']:.1f} | {worse} of {len(sel)} |"
            )
    print(
        json.dumps(
            {"preset": args.preset, "rows": rows, "summary": summary, "commit": _commit(), "cpu": machine_summary()}
        )
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
