"""The best linear controller in PO4AO's own state, alone, on integrator telemetry (issue 11).

:func:`po4ao.control.state_linear.fit_state_linear` (the law the policy's ``nn.linear_path``
starts from) fitted on the telemetry ``po4ao linear`` fits its MIMO predictor on: the
best-gain integrator plus modal noise (RMS 0.005) on seeds 1-4, episodes of 500 frames, the
state's history ``k`` (``--k``, one fit per value; default 16, the ``cpu`` preset's, 24 and
32).  Each is then run as a controller
(:class:`~po4ao.control.state_linear.StateLinearController`) on the held-out seed and scored
after 200 frames against the integrator, as ``po4ao linear`` scores its controllers.  Prints a
markdown table and a JSON line::

    python benchmarks/studies/state_linear.py [--scenario ghost-like] [--extra-delay 1] [--eval-seed 3000] [--k 16 24 32]
        [--levels 0 1]

``--levels N ...``: the law also with the last N pseudo-open-loop levels (0: increments only,
the default), one fit per (k, N); the telemetry then records the DM command.

The integrator gain is taken from ``--gain`` (default: a gain scan on seed 5, as ``po4ao
linear``).  About 2, 3 and 4 min per k (16, 24, 32) on ghost-like on the 2-core VM.
"""

from __future__ import annotations

import argparse
import json
import platform
import subprocess
import sys
import time
from pathlib import Path

import torch


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="ghost-like")
    ap.add_argument("--extra-delay", type=int, default=1)
    ap.add_argument("--eval-seed", type=int, default=3000)
    ap.add_argument("--k", type=int, nargs="+", default=[16, 24, 32], help="state histories (default 16 24 32)")
    ap.add_argument("--train-seeds", type=int, nargs="+", default=[1, 2, 3, 4])
    ap.add_argument("--episodes-per-seed", type=int, default=12, help="500-frame episodes per seed (default 12)")
    ap.add_argument("--gain", type=float, default=None, help="integrator gain (default: scan on seed 5)")
    ap.add_argument("--frames", type=int, default=5000)
    ap.add_argument("--leak", type=float, default=0.99, help="loop leak of telemetry and evaluation (default 0.99)")
    ap.add_argument("--levels", type=int, nargs="+", default=[0], help="POL levels in the law (default 0)")
    args = ap.parse_args()

    from po4ao.backends import make_plant
    from po4ao.control.integrator import IntegratorController, ModalNoise
    from po4ao.control.linear import modal_basis
    from po4ao.control.state_linear import StateLinearController, fit_state_linear, modal_runs
    from po4ao.jobs.gain_scan import gain_scan
    from po4ao.learning.replay import EpisodeBuffer
    from po4ao.loop import ControlLoop
    from po4ao.sim import get_scenario

    t_all = time.perf_counter()
    sc = get_scenario(args.scenario, [f"loop.extra_delay_frames={args.extra_delay}"])
    plant = make_plant(sc, "embedded")
    grid, length = plant.grid, 500
    m = int(plant.n_modes)
    gain = args.gain
    if gain is None:
        gain = gain_scan(
            lambda b: make_plant(sc, "embedded", batch=b, identical_batch=True), frames=1000, seed=5, leak=args.leak
        ).best_gain
    modes, pinv = modal_basis(grid, m)
    buf = EpisodeBuffer(
        len(args.train_seeds) * args.episodes_per_seed, length, grid.shape, 1, commands=max(args.levels) > 0
    )
    t0 = time.perf_counter()
    for seed in args.train_seeds:
        loop = ControlLoop(plant, leak=args.leak)  # the integrator needs no history; the fits read the episodes
        loop.reset(seed)
        noise = ModalNoise(grid, m, 1, seed=seed)
        noise.sigma = 0.005
        ctl = IntegratorController(gain, noise)
        for _ in range(args.episodes_per_seed):
            buf.begin_episode(loop.latest_obs[0], loop.command.command[0])
            loop.run(ctl, length, recorder=buf, metrics=False)
            buf.end_episode()
    telemetry_s = time.perf_counter() - t0
    runs = modal_runs([buf], pinv, grid.mask)

    def score(ctl, k):
        loop = ControlLoop(plant, k=k, leak=args.leak)
        loop.reset(args.eval_seed)
        r = loop.run(ctl, args.frames)
        return (
            float(r.residual_var_per_system(200)[0]),
            float(r.residual_rms_nm[200:, 0].double().pow(2).mean().sqrt()),
        )

    oi, ri = score(IntegratorController(gain), 1)
    rows = []
    for k in args.k:
        for nl in args.levels:
            fit = fit_state_linear(runs, k, levels=nl, leak=args.leak)
            ol, rl = score(StateLinearController(fit, modes.float(), grid.mask), k)
            rows.append(
                {
                    "k": k,
                    "levels": nl,
                    "delay": fit.delay,
                    "fit_s": round(fit.fit_s, 1),
                    "features": (k - fit.delay + 1 + nl) * m,
                    "ridge_counts": fit.info["ridge_counts"],
                    "val_error_rel": float(fit.val_error.sum() / fit.base_error.sum()),
                    "state_linear_residual": ol,
                    "ratio": oi / ol,
                    "state_linear_rms_nm": rl,
                    "rms_ratio": (ri / rl) ** 2,
                }
            )
            print(json.dumps(rows[-1]), file=sys.stderr, flush=True)
    commit = subprocess.run(
        ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, cwd=Path(__file__).parent
    ).stdout.strip()
    n_frames = len(args.train_seeds) * args.episodes_per_seed * length
    print(
        f"The state-space linear law alone ({args.scenario} +{args.extra_delay}, {n_frames} frames of integrator "
        f"(g {gain:.2f}) + noise telemetry on seeds {' '.join(map(str, args.train_seeds))}, held-out seed "
        f"{args.eval_seed}, frames 200-{args.frames}, leak {args.leak}; ratio = integrator ÷ law, ‖o‖² (true-residual variance)):\n"
    )
    print("| state history k | POL levels | features | fit s | held-out fit error ÷ K = 0 | ratio | residual RMS |")
    print("|---|---|---|---|---|---|---|")
    print(f"| (best-gain integrator) | - | - | - | - | 1 | {ri:.1f} nm |")
    for r in rows:
        print(
            f"| {r['k']} | {r['levels']} | {r['features']} | {r['fit_s']} | {r['val_error_rel']:.4f} | "
            f"{r['ratio']:.2f} ({r['rms_ratio']:.2f}) | {r['state_linear_rms_nm']:.1f} nm |"
        )
    print(
        json.dumps(
            {
                "scenario": args.scenario,
                "extra_delay": args.extra_delay,
                "n_modes": m,
                "train_seeds": args.train_seeds,
                "train_frames": n_frames,
                "eval_seed": args.eval_seed,
                "gain": gain,
                "leak": args.leak,
                "telemetry_s": round(telemetry_s, 1),
                "integrator_residual": oi,
                "integrator_rms_nm": ri,
                "rows": rows,
                "wall_s": round(time.perf_counter() - t_all, 1),
                "commit": commit,
                "machine": platform.processor() or platform.machine(),
                "threads": torch.get_num_threads(),
            }
        )
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
