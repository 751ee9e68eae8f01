"""How much telemetry the linear predictor needs: its ratio to the integrator against training frames (issue 11).

``po4ao linear --train-frames N`` for several N (telemetry of the integrator with noise on seeds
1-4, the last one holding out the ridge choice; gain scan on seed 5), each scored on the same
held-out seed.  PO4AO's counterpart is ``frames_to_beat_integrator`` of ``po4ao run`` (warm-up
included), reported by ``benchmarks/studies/heldout_seeds.py``.  With 24 past frames and 300 modes the fit
needs at least 24 x 300 = 7 200 training windows (80 % of the frames, 4 runs): below ~9 700
telemetry frames ``po4ao linear`` refuses to fit (ghost-like).  ``--local-radius R`` adds the
spatially-local predictor (one ``n x (2R+1)²`` filter shared by all actuators), and ``--no-mimo``
leaves the MIMO fit out, so the local one can be measured on fewer frames than the MIMO minimum.
Prints a markdown table and a JSON line::

    python benchmarks/studies/linear_frames.py [--scenario ghost-like] [--frames-list 10000 15000 25000]
    python benchmarks/studies/linear_frames.py --local-radius 2 --no-mimo --frames-list 1000 2500 5000 25000

On ghost-like each point takes ~1-2 min on the 2-core machine.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="ghost-like")
    ap.add_argument("--extra-delay", type=int, default=1)
    ap.add_argument("--eval-seed", type=int, default=3000)
    ap.add_argument("--frames-list", type=int, nargs="+", default=[10000, 12500, 15000, 20000, 25000])
    ap.add_argument("--local-radius", type=int, default=None, help="also the local predictor of this radius")
    ap.add_argument("--no-mimo", action="store_true", help="the local predictor only (needs --local-radius)")
    args = ap.parse_args()
    if args.no_mimo and args.local_radius is None:
        ap.error("--no-mimo needs --local-radius")
    extra = (["--local-radius", str(args.local_radius)] if args.local_radius is not None else []) + (
        ["--no-mimo"] if args.no_mimo else []
    )
    rows = []
    for n in args.frames_list:
        p = subprocess.run(
            [
                sys.executable,
                "-m",
                "po4ao.cli",
                "linear",
                "--scenario",
                args.scenario,
                "--extra-delay",
                str(args.extra_delay),
                "--eval-seed",
                str(args.eval_seed),
                "--train-frames",
                str(n),
                "--json",
                *extra,
            ],
            capture_output=True,
            text=True,
            env=dict(os.environ, OMP_NUM_THREADS="1"),
        )
        if p.returncode != 0:
            raise SystemExit(f"po4ao linear --train-frames {n} failed:\n{p.stderr[-3000:]}")
        r = json.loads(p.stdout.strip().splitlines()[-1])
        rows.append(r)
        print(f"{n} frames: ratio {r['ratio']}, local {r.get('local_ratio')}", file=sys.stderr, flush=True)
    flags = " ".join(extra)
    print(
        f"`po4ao linear --scenario {args.scenario} --extra-delay {args.extra_delay} --eval-seed {args.eval_seed} "
        f"--train-frames N{' ' + flags if flags else ''}` (24 past frames; telemetry split over seeds 1-4, the last "
        "holding out the ridge choice). Ratio = best-gain integrator ÷ predictor on the held-out seed, ‖o‖² "
        "(true-residual variance in brackets).\n"
    )
    cols = ([] if args.no_mimo else ["MIMO ratio", "MIMO residual RMS", "MIMO fit s"]) + (
        []
        if args.local_radius is None
        else [f"local (R = {args.local_radius}) ratio", "local residual RMS", "local fit s"]
    )
    print("| telemetry frames N | " + " | ".join(cols) + " | integrator RMS |")
    print("|---" * (len(cols) + 2) + "|")
    for r in rows:
        cells = []
        if not args.no_mimo:
            cells += [f"{r['ratio']:.3f} ({r['rms_ratio']:.3f})", f"{r['linear_rms_nm']:.1f} nm", f"{r['fit_s']:.1f}"]
        if args.local_radius is not None:
            cells += [
                f"{r['local_ratio']:.3f} ({r['local_rms_ratio']:.3f})",
                f"{r['local_rms_nm']:.1f} nm",
                f"{r['local_fit_s']:.1f}",
            ]
        print(f"| {r['train_frames']} | " + " | ".join(cells) + f" | {r['integrator_rms_nm']:.1f} nm |")
    print(
        json.dumps(
            {
                "scenario": args.scenario,
                "eval_seed": args.eval_seed,
                "local_radius": args.local_radius,
                "points": [
                    {
                        "train_frames": r["train_frames"],
                        "ratio": r["ratio"],
                        "rms_ratio": r["rms_ratio"],
                        "local_ratio": r.get("local_ratio"),
                        "local_rms_ratio": r.get("local_rms_ratio"),
                    }
                    for r in rows
                ],
            }
        )
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
