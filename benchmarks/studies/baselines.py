"""Every baseline at every delay: the best-gain, modal-gain integrators and the MIMO and local linear predictors.

For each extra delay and held-out seed, ``po4ao linear --scenario S --extra-delay D --eval-seed
SEED --local-radius R`` (telemetry of seeds 1-4, the integrator gain scanned on seed 5, every
controller scored on the held-out seed after 200 settling frames); with ``--po4ao-seeds``, also
PO4AO (``--preset``) trained on each of those seeds at that delay and evaluated frozen on the same
held-out seeds after a 200-frame integrator hand-over (``po4ao evaluate --handover 200``: the
frames ``linear`` scores).  Ratios are each controller's best-gain integrator's mean ‖o‖² per frame
over the controller's; nm is the true residual RMS.  Prints one row per delay and controller (mean
± spread over the held-out seeds, and PO4AO's training seeds) and a JSON line::

    python benchmarks/studies/baselines.py [--scenario ghost-like] [--delays 0 1 2] [--heldout 3000 3001]
        [--local-radius 2] [--po4ao-seeds 4 5 6] [--po4ao-delays 0 2] [--preset cpu] [--frames 5000] [--out DIR]

On ghost-like ~4 min per ``linear`` run and ~5 min per PO4AO run on the 2-core machine (sync mode:
the ratios do not depend on the load).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # benchmarks/_common.py
from _common import commit as _commit  # noqa: E402
from _common import machine_summary
from _common import po4ao as _po4ao

CONTROLLERS = (  # label, ratio key, nm key of `po4ao linear --json`
    ("modal-gain integrator", "modal_ratio", "modal_integrator_rms_nm"),
    ("MIMO linear predictor", "ratio", "linear_rms_nm"),
    ("local linear predictor", "local_ratio", "local_rms_nm"),
)


def _ms(v: list[float]) -> tuple[float, float]:
    return statistics.fmean(v), statistics.stdev(v) if len(v) > 1 else 0.0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="ghost-like")
    ap.add_argument("--delays", type=int, nargs="+", default=[0, 1, 2], help="extra delays (frames)")
    ap.add_argument("--heldout", type=int, nargs="+", default=[3000, 3001], help="held-out evaluation seeds")
    ap.add_argument("--local-radius", type=int, default=2)
    ap.add_argument("--po4ao-seeds", type=int, nargs="*", default=[], help="PO4AO training seeds (none: skip it)")
    ap.add_argument("--po4ao-delays", type=int, nargs="*", default=None, help="PO4AO at these delays only")
    ap.add_argument("--preset", default="cpu")
    ap.add_argument("--frames", type=int, default=5000, help="scored frames per controller and held-out seed")
    ap.add_argument("--out", default=None, help="folder of PO4AO's runs (default: a temporary one)")
    ap.add_argument("--set", dest="overrides", action="append", default=[], help="passed to every command")
    args = ap.parse_args(argv)
    # po4ao linear trains on seeds 1-4 and tunes its gain on 5; PO4AO's training seeds are also no held-out seed
    if set(args.heldout) & ({1, 2, 3, 4, 5} | set(args.po4ao_seeds)):
        ap.error("--heldout: a training or tuning seed (1-5, --po4ao-seeds) is no held-out seed")
    sets = [a for o in args.overrides for a in ("--set", o)]
    out = Path(args.out or tempfile.mkdtemp(prefix="po4ao-baselines-"))
    t0, rows = time.time(), []
    for d in args.delays:
        for seed in args.heldout:
            r = _po4ao(
                "linear",
                "--scenario",
                args.scenario,
                "--extra-delay",
                d,
                "--eval-seed",
                seed,
                "--frames",
                args.frames,
                "--local-radius",
                args.local_radius,
                *sets,
            )
            rows.append(
                {
                    "delay": d,
                    "seed": seed,
                    "controller": "best-gain integrator",
                    "ratio": 1.0,
                    "nm": r["integrator_rms_nm"],
                    "integrator_nm": r["integrator_rms_nm"],
                    "gain": r["integrator_gain"],
                }
            )
            for label, rk, nk in CONTROLLERS:
                if r.get(rk) is not None:
                    rows.append(
                        {
                            "delay": d,
                            "seed": seed,
                            "controller": label,
                            "ratio": r[rk],
                            "nm": r[nk],
                            "integrator_nm": r["integrator_rms_nm"],
                        }
                    )
        for ts in args.po4ao_seeds if args.po4ao_delays is None or d in args.po4ao_delays else []:
            run = out / f"{args.preset}-d{d}-s{ts}"
            _po4ao(
                "run",
                "--scenario",
                args.scenario,
                "--preset",
                args.preset,
                "--extra-delay",
                d,
                "--seed",
                ts,
                "--heldout-frames",
                0,
                "--out",
                run,
                "--overwrite",
                *sets,
            )
            ev = _po4ao("evaluate", run, "--seeds", *args.heldout, "--frames", args.frames, "--handover", 200)
            for e in ev["per_seed"]:
                rows.append(
                    {
                        "delay": d,
                        "seed": e["seed"],
                        "training_seed": ts,
                        "controller": f"PO4AO `{args.preset}`",
                        "ratio": e["ratio"],
                        "nm": e["po4ao_residual_rms_nm"],
                        "integrator_nm": e["integrator_residual_rms_nm"],
                    }
                )
    summary = []
    for d in args.delays:
        for label in dict.fromkeys(r["controller"] for r in rows if r["delay"] == d):
            sel = [r for r in rows if r["delay"] == d and r["controller"] == label]
            ratio, nm, inm = (
                _ms([r["ratio"] for r in sel]),
                _ms([r["nm"] for r in sel]),
                [r["integrator_nm"] for r in sel],
            )
            summary.append(
                {
                    "delay": d,
                    "controller": label,
                    "ratio": ratio,
                    "nm": nm,
                    "integrator_nm": statistics.fmean(inm),
                    "heldout": sorted({r["seed"] for r in sel}),
                    "training_seeds": sorted({r["training_seed"] for r in sel if "training_seed" in r}),
                    "gain": [r["gain"] for r in sel if "gain" in r],
                }
            )
    print(
        f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, commit {_commit()}, {machine_summary()}, "
        f"{time.time() - t0:.0f} s, sync mode, {args.scenario}, held-out seeds "
        f"{' '.join(map(str, args.heldout))}, {args.frames} scored frames per controller"
        + (f"; PO4AO `{args.preset}` training seeds {' '.join(map(str, args.po4ao_seeds))}" if args.po4ao_seeds else "")
        + "\n"
    )
    print("| extra delay | controller | ratio (‖o‖², mean ± spread) | true residual nm | integrator nm |")
    print("|---|---|---|---|---|")
    for s in summary:
        g = f" (g {'/'.join(f'{x:.2f}' for x in s['gain'])})" if s["gain"] else ""
        print(
            f"| +{s['delay']} | {s['controller']}{g} | {s['ratio'][0]:.2f} ± {s['ratio'][1]:.2f} | "
            f"{s['nm'][0]:.1f} ± {s['nm'][1]:.1f} | {s['integrator_nm']:.1f} |"
        )
    print(
        json.dumps(
            {
                "scenario": args.scenario,
                "preset": args.preset,
                "rows": rows,
                "summary": summary,
                "commit": _commit(),
                "cpu": machine_summary(),
            }
        )
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
