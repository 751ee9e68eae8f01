"""PO4AO against the linear predictor on held-out seeds, and what the training budget buys (issue 11).

For each PO4AO variant and training seed: ``po4ao run`` (sync mode), then ``po4ao evaluate`` of the
final policy, frozen, on held-out seeds; beside it ``po4ao linear`` (ridge MIMO predictor on POL
telemetry of seeds 1-4, integrator gain scanned on seed 5) on the same held-out seeds.  The
comparison that does not depend on whose integrator gain is used is the absolute mean ‖o‖² per
frame: ``PO4AO ÷ linear`` (1 = equal, > 1 = the linear predictor is better).  Windows: ``linear``
drops 200 settling frames; ``evaluate`` scores all frames from a flat DM, or with ``--handover
200`` exactly the frames ``linear`` scores (the integrator closes the loop for 200 frames, then
the policy takes over; on tiny the difference in PO4AO's ratio is below 1 %).  Prints a markdown
table and a JSON line::

    python benchmarks/studies/linear_gap.py [--scenario tiny] [--seeds 4 5 6] [--heldout 3000 3001]
        [--handover 200] [--backend oopao] [--set wfs.kind=pyramid] [--variant NAME=KEY=VALUE,KEY=VALUE ...]

Default variants: the ``cpu`` preset, and the ``cpu`` preset with 3x the gradient steps of every
round.  On tiny each run takes ~1-2 min on the 2-core machine.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # benchmarks/_common.py
from _common import ms as _ms  # noqa: E402
from _common import po4ao as _po4ao

STEPS_3X = (
    "training.dynamics_steps=90,training.policy_steps=45,training.warmup_dynamics_steps=900,"
    "training.warmup_policy_steps=450"
)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="tiny")
    ap.add_argument("--extra-delay", type=int, default=1)
    ap.add_argument("--preset", default="cpu")
    ap.add_argument("--backend", default="embedded", help="plant backend of every run (e.g. oopao)")
    ap.add_argument(
        "--set",
        dest="sets",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="scenario override for both controllers, e.g. wfs.kind=pyramid (repeatable)",
    )
    ap.add_argument("--seeds", type=int, nargs="+", default=[4, 5, 6], help="PO4AO training seeds")
    ap.add_argument("--heldout", type=int, nargs="+", default=[3000, 3001], help="held-out evaluation seeds")
    ap.add_argument("--frames", type=int, default=5000)
    ap.add_argument(
        "--handover",
        type=int,
        default=0,
        help="integrator frames before the policy takes over in the frozen evaluation (200: the "
        "frames `po4ao linear` scores; default 0: all frames from a flat DM)",
    )
    ap.add_argument(
        "--variant",
        action="append",
        default=None,
        help="NAME=KEY=VALUE,KEY=VALUE (PO4AO overrides; repeatable); NAME= alone: the preset",
    )
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    variants = args.variant or [f"{args.preset}=", f"{args.preset}, 3x steps={STEPS_3X}"]
    root = Path(args.out or tempfile.mkdtemp(prefix="po4ao-linear-gap-"))
    scenario_sets = [a for o in args.sets for a in ("--set", o)]
    lin = {}
    for s in args.heldout:
        lin[s] = _po4ao(
            "linear",
            "--scenario",
            args.scenario,
            "--extra-delay",
            args.extra_delay,
            "--eval-seed",
            s,
            "--frames",
            args.frames,
            "--backend",
            args.backend,
            *scenario_sets,
        )
        print(f"linear, eval seed {s}: ratio {lin[s]['ratio']:.3f}", file=sys.stderr, flush=True)
    rows = []
    for v in variants:
        name, _, sets = v.partition("=")
        overrides = [x for x in sets.split(",") if x]
        for seed in args.seeds:
            out = root / f"{len(rows)}-seed{seed}"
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
                "--heldout-frames",
                0,
                "--out",
                out,
                "--overwrite",
                "--backend",
                args.backend,
                *scenario_sets,
                *[a for o in overrides for a in ("--set", o)],
            )
            e = _po4ao(
                "evaluate",
                out,
                "--seeds",
                *args.heldout,
                "--frames",
                args.frames - args.handover,
                "--handover",
                args.handover,
            )
            for r in e["per_seed"]:
                L = lin[r["seed"]]
                rows.append(
                    {
                        "variant": name,
                        "seed": seed,
                        "eval_seed": r["seed"],
                        "train_ratio": s["ratio"],
                        "frozen_ratio": r["ratio"],
                        "frozen_rms_ratio": r.get("rms_ratio"),
                        "po4ao_o2": r["po4ao_residual"],
                        "linear_o2": L["linear_residual"],
                        "vs_linear": r["po4ao_residual"] / L["linear_residual"],
                        "train_s": s["wall_s"],
                    }
                )
                print(json.dumps(rows[-1]), file=sys.stderr, flush=True)
    ho = (
        (
            f" (PO4AO scored after a {args.handover}-frame integrator hand-over: the frames the linear predictor "
            "is scored on)"
        )
        if args.handover
        else ""
    )
    plant = "".join(f", {o}" for o in args.sets) + (f", backend {args.backend}" if args.backend != "embedded" else "")
    print(
        f"`{args.scenario}`{plant} +{args.extra_delay} frame(s), sync mode; PO4AO training seeds {args.seeds}, frozen on "
        f"held-out seeds {args.heldout} x {args.frames} frames{ho}; linear predictor (`po4ao linear`, 24 frames, "
        "telemetry seeds 1-4) on the same held-out seeds. Ratios are best-gain integrator ÷ controller (‖o‖², "
        "and true-residual variance in brackets); **PO4AO ÷ linear** is the ratio of the two controllers' "
        "mean ‖o‖² (> 1: the linear predictor is better). Mean ± std over training x held-out seeds.\n"
    )
    print("| controller | ratio while training | frozen ratio (true residual) | PO4AO ÷ linear, ‖o‖² | run wall s |")
    print("|---|---|---|---|---|")
    lr = [lin[s]["ratio"] for s in args.heldout]
    lrms = [lin[s]["rms_ratio"] for s in args.heldout]
    print(f"| linear predictor | - | {_ms(lr)} ({_ms(lrms)}) | 1 | - |")
    for v in variants:
        name = v.partition("=")[0]
        rr = [r for r in rows if r["variant"] == name]
        print(
            f"| PO4AO, {name} | {_ms(r['train_ratio'] for r in rr)} | {_ms(r['frozen_ratio'] for r in rr)} "
            f"({_ms(r['frozen_rms_ratio'] for r in rr)}) | {_ms(r['vs_linear'] for r in rr)} | "
            f"{_ms(r['train_s'] for r in rr)} |"
        )
    print(json.dumps({"scenario": args.scenario, "rows": rows, "linear": {str(k): v["ratio"] for k, v in lin.items()}}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
