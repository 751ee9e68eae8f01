"""Misregistration: PO4AO against the linear predictors and the integrators, DM shifted after calibration (issue 11).

Every controller is calibrated, tuned, fitted or trained on the centred DM; then, on one held-out
seed, the DM is shifted along x by each shift (fractions of the actuator pitch; GHOST's 300 µm
pitch: 40, 80, 120 µm) and every controller is scored again on the same frames:

* ``po4ao linear --misregistration ...``: best-gain integrator, modal-gain integrator, the ridge
  MIMO predictor (25 000 frames of seeds 1-4) and, with ``--local-radius``, the local predictor,
  fixed after their fits (scored on frames 200-5000), and the local predictor re-fitted at each
  shift on ``--refit-frames`` frames of integrator telemetry taken there (``--refit-frames``);
* ``po4ao run --extra-delay D --seed N`` (the experiment's pre-training: cpu preset, centred), then
  ``po4ao evaluate --misregistration S --handover 200 --frames 4800``: its final policy **frozen**
  (the same 4 800 frames), and ``--train --frames F``: PO4AO **still learning** on the shifted DM
  for ``F`` frames (ratio per 1 000-frame block; the frames differ from the others').

Prints markdown tables and a JSON line::

    python benchmarks/studies/misregistration_linear.py [--extra-delay 0] [--seed 0] [--eval-seed 3000]
        [--shifts 0.13333 0.26667 0.4] [--train-frames 10000]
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


def _last_half(rms_blocks) -> float:
    """RMS over the second half of the blocks (from per-block RMS values)."""
    h = rms_blocks[len(rms_blocks) // 2 :]
    return (sum(v * v for v in h) / len(h)) ** 0.5


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="ghost-like")
    ap.add_argument("--preset", default="cpu")
    ap.add_argument("--extra-delay", type=int, default=0, help="the misregistration experiment's +0 frames")
    ap.add_argument("--seed", type=int, default=0, help="PO4AO training seed")
    ap.add_argument("--eval-seed", type=int, default=3000)
    ap.add_argument("--shifts", type=float, nargs="+", default=[0.13333, 0.26667, 0.4])
    ap.add_argument("--pitch-um", type=float, default=300.0, help="for the µm column only")
    ap.add_argument("--local-radius", type=int, default=2)
    ap.add_argument("--train-frames", type=int, default=10000, help="frames of PO4AO still learning per shift")
    ap.add_argument(
        "--refit-frames",
        type=int,
        default=1000,
        help="integrator telemetry frames at each shift for the re-fitted local predictor (0: none)",
    )
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    out = Path(args.out or tempfile.mkdtemp(prefix="po4ao-misreg-linear-"))
    shifts = [0.0] + [s for s in args.shifts if s != 0.0]
    load0, t0 = os.getloadavg()[0], time.time()

    lin = _po4ao(
        "linear",
        "--scenario",
        args.scenario,
        "--extra-delay",
        args.extra_delay,
        "--eval-seed",
        args.eval_seed,
        "--local-radius",
        args.local_radius,
        "--misregistration",
        *shifts,
        *(["--refit-frames", args.refit_frames] if args.refit_frames else []),
    )
    run = out / "run"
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
        run,
        "--overwrite",
    )
    frozen, train = {}, {}
    for sh in shifts:
        e = _po4ao(
            "evaluate",
            run,
            "--seeds",
            args.eval_seed,
            "--frames",
            4800,
            "--handover",
            200,
            "--block",
            800,
            "--misregistration",
            sh,
        )
        frozen[sh] = e["per_seed"][0]
        if sh != 0.0 and args.train_frames:
            e = _po4ao(
                "evaluate",
                run,
                "--train",
                "--seeds",
                args.eval_seed,
                "--frames",
                args.train_frames,
                "--handover",
                200,
                "--block",
                1000,
                "--misregistration",
                sh,
            )
            train[sh] = e["per_seed"][0]
        print(f"shift {sh}: done", file=sys.stderr, flush=True)

    by = {r["shift_x_pitch"]: r for r in lin["misregistration"]}

    def nm(v):
        return "n/a" if v is None else (f"**{v:.1f}**" if v > 1000 else f"{v:.1f}")

    print(
        f"`{args.scenario}` +{args.extra_delay} frame(s) ({lin['delay_frames']} in all), held-out seed "
        f"{args.eval_seed}; DM shifted along x after calibration, tuning, fits and training (`po4ao linear "
        f"--misregistration`, `po4ao evaluate --misregistration`). PO4AO: `--preset {args.preset} --seed "
        f"{args.seed}` (ratio {s['ratio']:.3f} while training, centred). "
        f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime(t0))}, {platform.machine()} {os.cpu_count()} cores, "
        f"commit {_commit()}, load {load0:.1f} -> {os.getloadavg()[0]:.1f}, {time.time() - t0:.0f} s.\n"
    )
    print(
        "True residual RMS (nm) on the same frames; PO4AO still learning: its own frames, all of them / "
        "the second half. Values above 1 000 nm are a diverged loop.\n"
    )
    print(
        "| shift (pitch, µm) | integrator (centred) | modal integrator | linear MIMO | local predictor "
        f"| local re-fitted at the shift ({args.refit_frames} frames) | PO4AO frozen | PO4AO still learning |"
    )
    print("|---|---|---|---|---|---|---|---|")
    rows = []
    for sh in shifts:
        r, f, t = by[sh], frozen[sh], train.get(sh)
        row = {
            "shift_x_pitch": sh,
            "shift_um": sh * args.pitch_um,
            "integrator_rms_nm": r["integrator_rms_nm"],
            "modal_rms_nm": r.get("modal_integrator_rms_nm"),
            "linear_rms_nm": r.get("linear_rms_nm"),
            "local_rms_nm": r.get("local_rms_nm"),
            "local_refit_rms_nm": r.get("local_refit_rms_nm"),
            "po4ao_frozen_rms_nm": f.get("po4ao_residual_rms_nm"),
            "po4ao_frozen_integrator_rms_nm": f.get("integrator_residual_rms_nm"),
            "po4ao_frozen_ratio": f["ratio"],
            "po4ao_train_rms_nm": t.get("po4ao_residual_rms_nm") if t else None,
            "po4ao_train_rms_last_nm": _last_half(t["po4ao_rms_blocks"]) if t else None,
            "po4ao_train_blocks": t["block_ratios"] if t else None,
        }
        rows.append(row)
        print(
            f"| {sh:.3f} ({sh * args.pitch_um:.0f}) | {nm(row['integrator_rms_nm'])} | {nm(row['modal_rms_nm'])} | "
            f"{nm(row['linear_rms_nm'])} | {nm(row['local_rms_nm'])} | {nm(row['local_refit_rms_nm'])} | "
            f"{nm(row['po4ao_frozen_rms_nm'])} | "
            f"{nm(row['po4ao_train_rms_nm']) + ' / ' + nm(row['po4ao_train_rms_last_nm']) if t else '-'} |"
        )
    if train:
        print(
            "\nPO4AO still learning on the shifted DM, per 1 000-frame block: integrator ÷ PO4AO ‖o‖², and "
            "PO4AO's true residual RMS (the integrator's in brackets).\n"
        )
        print("| shift (µm) | ‖o‖² ratio per block | true residual per block, nm |")
        print("|---|---|---|")
        for sh, t in train.items():
            print(
                f"| {sh * args.pitch_um:.0f} | {', '.join(f'{x:.2f}' for x in t['block_ratios'])} | "
                + ", ".join(f"{p:.0f} ({i:.0f})" for p, i in zip(t["po4ao_rms_blocks"], t["integrator_rms_blocks"]))
                + " |"
            )
    print(json.dumps({"train_ratio": s["ratio"], "delay_frames": lin["delay_frames"], "rows": rows}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
