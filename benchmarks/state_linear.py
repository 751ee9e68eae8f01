"""The best linear controller in PO4AO's own state, alone, on integrator telemetry (issue 11).

:func:`po4ao.control.state_linear.fit_state_linear` (the law the policy's ``nn.linear_path``
starts from) fitted on the telemetry ``po4ao linear`` fits its MIMO predictor on: the
best-gain integrator plus modal noise (RMS 0.005) on seeds 1-4, episodes of 500 frames, the
state's history ``k`` (default 16, the ``cpu`` preset's).  It is then run as a controller
(:class:`~po4ao.control.state_linear.StateLinearController`) on the held-out seed and scored
after 200 frames against the integrator, as ``po4ao linear`` scores its controllers.  Prints one
JSON line::

    python benchmarks/state_linear.py [--scenario ghost-like] [--extra-delay 1] [--eval-seed 3000]

The integrator gain is taken from ``--gain`` (default: a gain scan on seed 5, as ``po4ao
linear``).  About 3 min on ghost-like on the 2-core VM.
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
    ap.add_argument("--k", type=int, default=16, help="state history (default 16, the cpu preset)")
    ap.add_argument("--train-seeds", type=int, nargs="+", default=[1, 2, 3, 4])
    ap.add_argument("--episodes-per-seed", type=int, default=12, help="500-frame episodes per seed (default 12)")
    ap.add_argument("--gain", type=float, default=None, help="integrator gain (default: scan on seed 5)")
    ap.add_argument("--frames", type=int, default=5000)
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
    grid, k, length = plant.grid, args.k, 500
    m = int(plant.n_modes)
    gain = args.gain
    if gain is None:
        gain = gain_scan(lambda b: make_plant(sc, "embedded", batch=b, identical_batch=True), frames=1000,
                         seed=5).best_gain
    modes, pinv = modal_basis(grid, m)
    buf = EpisodeBuffer(len(args.train_seeds) * args.episodes_per_seed, length, grid.shape, k)
    t0 = time.perf_counter()
    for seed in args.train_seeds:
        loop = ControlLoop(plant, k=k, leak=0.99)
        loop.reset(seed)
        noise = ModalNoise(grid, m, 1, seed=seed)
        noise.sigma = 0.005
        ctl = IntegratorController(gain, noise)
        for _ in range(args.episodes_per_seed):
            buf.begin_episode(loop.latest_obs[0])
            loop.run(ctl, length, recorder=buf, metrics=False)
            buf.end_episode()
    telemetry_s = time.perf_counter() - t0
    fit = fit_state_linear(modal_runs([buf], pinv, grid.mask), k)

    def score(ctl):
        loop = ControlLoop(plant, k=k, leak=0.99)
        loop.reset(args.eval_seed)
        r = loop.run(ctl, args.frames)
        return (float(r.residual_var_per_system(200)[0]),
                float(r.residual_rms_nm[200:, 0].double().pow(2).mean().sqrt()))

    oi, ri = score(IntegratorController(gain))
    ol, rl = score(StateLinearController(fit, modes.float(), grid.mask))
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                            cwd=Path(__file__).parent).stdout.strip()
    print(json.dumps({
        "scenario": args.scenario, "extra_delay": args.extra_delay, "k": k, "n_modes": m, "delay": fit.delay,
        "train_seeds": args.train_seeds, "train_frames": len(args.train_seeds) * args.episodes_per_seed * length,
        "eval_seed": args.eval_seed, "gain": gain, "telemetry_s": round(telemetry_s, 1), "fit_s": round(fit.fit_s, 1),
        "ridge_counts": fit.info["ridge_counts"], "integrator_residual": oi, "state_linear_residual": ol,
        "ratio": oi / ol, "integrator_rms_nm": ri, "state_linear_rms_nm": rl, "rms_ratio": (ri / rl) ** 2,
        "wall_s": round(time.perf_counter() - t_all, 1), "commit": commit, "machine": platform.processor() or
        platform.machine(), "threads": torch.get_num_threads()}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
