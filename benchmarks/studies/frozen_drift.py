"""Where a frozen policy's residual grows: per-block ‖o‖², by KL-mode group, at several command leaks.

A run's final policy, frozen, is engaged after an integrator hand-over (as ``po4ao evaluate
--handover``) on one seed, once per command-integrator leak; for each leak it prints the mean
‖o‖² per block of frames, and, for the first leak, how the residual splits over groups of KL
modes (the part of o_t in the span of each group, least-squares coefficients on the run's own
modal basis, which is not orthogonal in command space) and how much DM command each group
holds.  A decay of the frozen policy shows up as blocks that grow; the groups say which modes
grow, and the leaks whether the drift is of the integrated command (a larger leak damps it)::

    python benchmarks/studies/frozen_drift.py RUN_DIR [--seed 0] [--frames 4000] [--block 500]
        [--leaks 0.99 0.98 0.95] [--handover 50] [--groups 0 2 10 50 150 250 300]
        [--train "po4ao run arguments"]

``--train ARGS`` first trains the run (``po4ao run ARGS --out RUN_DIR --overwrite
--heldout-frames 0``), e.g. ``--train "--scenario ghost-like-vibration --preset cpu --extra-delay 1
--seed 0 --set mdp.n_history=32"`` (the history experiment's k = 32 cell).

Prints a markdown table and a JSON line.  One thread; ~1 min per 4 000 frames on ghost-like.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shlex
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # benchmarks/_common.py
from _common import commit as _commit  # noqa: E402
from _common import po4ao as _po4ao


def _run(cfg, policy, seed: int, frames: int, handover: int, leak: float, modes_pinv=None):
    from po4ao.agent.inference import PolicyController
    from po4ao.backends import make_plant
    from po4ao.control.integrator import IntegratorController
    from po4ao.loop import ControlLoop

    plant = make_plant(cfg.scenario, cfg.run.backend, batch=1, bench=cfg.run.bench or None)
    mask = plant.grid.mask
    loop = ControlLoop(plant, k=cfg.po4ao.mdp.n_history, leak=leak)
    loop.reset(seed)
    if handover:
        loop.run(IntegratorController(cfg.po4ao.integrator.gain), handover, metrics=False)
    coef, cmd = [], []

    class Rec:  # the loop calls append(action, o_{t+1}) after every frame
        def append(self, a, o):
            if modes_pinv is not None:
                coef.append(modes_pinv @ o[0][mask].double())
                cmd.append(modes_pinv @ loop.command.command[0][mask].double())

    r = loop.run(PolicyController(policy), frames, recorder=Rec())
    return r.obs_sq[:, 0].double(), (torch.stack(coef), torch.stack(cmd)) if coef else None


def main(argv=None) -> int:
    from po4ao.config import load_toml
    from po4ao.jobs.export import policy_from_run
    from po4ao.jobs.main import RunConfig

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run_dir")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--frames", type=int, default=4000)
    ap.add_argument("--block", type=int, default=500)
    ap.add_argument("--handover", type=int, default=50)
    ap.add_argument(
        "--leaks",
        type=float,
        nargs="+",
        default=None,
        help="command-integrator leaks (default: the run's, then 0.98 and 0.95)",
    )
    ap.add_argument(
        "--groups",
        type=int,
        nargs="+",
        default=[0, 2, 10, 50, 150, 250, 300],
        help="KL-mode group edges (the last group runs to the run's controlled modes)",
    )
    ap.add_argument("--train", default=None, metavar="ARGS", help="train the run first with these po4ao run arguments")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    if args.train:
        _po4ao("run", *shlex.split(args.train), "--out", args.run_dir, "--overwrite", "--heldout-frames", 0)
    cfg = load_toml(RunConfig, Path(args.run_dir) / "config.toml")
    policy, _ = policy_from_run(args.run_dir)
    leaks = args.leaks or [cfg.po4ao.integrator.leak, 0.98, 0.95]
    nb = args.frames // args.block
    n = nb * args.block
    rows, groups = [], None
    for i, leak in enumerate(leaks):
        modes_pinv = None
        if i == 0:
            from po4ao.backends import make_plant

            m = make_plant(cfg.scenario, cfg.run.backend, batch=1, bench=cfg.run.bench or None).grid.modes.double()
            modes_pinv = torch.linalg.pinv(m)  # (n_modes, n_valid)
        o2, rec = _run(cfg, policy, args.seed, args.frames, args.handover, leak, modes_pinv)
        rows.append({"leak": leak, "blocks": o2[:n].view(nb, args.block).mean(1).tolist()})
        if rec is not None:
            c, v = rec
            n_modes = min(cfg.scenario.control.n_modes, m.shape[1])
            edges = [e for e in args.groups if e < n_modes] + [n_modes]
            groups = []
            for lo, hi in zip(edges[:-1], edges[1:]):
                part = (c[:n, lo:hi] @ m[:, lo:hi].T).pow(2).sum(1).view(nb, args.block).mean(1)
                dm = (v[:n, lo:hi] @ m[:, lo:hi].T).pow(2).sum(1).view(nb, args.block).mean(1)
                groups.append({"modes": [lo, hi], "obs_sq_blocks": part.tolist(), "command_sq_blocks": dm.tolist()})
        print(json.dumps(rows[-1]), file=sys.stderr, flush=True)
    commit = _commit()
    print(
        f"Frozen final policy of `{args.run_dir}` (scenario `{cfg.scenario.name}`, k = {cfg.po4ao.mdp.n_history}, "
        f"trained at leak {cfg.po4ao.integrator.leak}), seed {args.seed}, engaged after {args.handover} integrator "
        f"frames; mean ‖o‖² per {args.block}-frame block. Commit {commit}, {platform.machine()} "
        f"{os.cpu_count()} cores, load {os.getloadavg()[0]:.1f}.\n"
    )
    print("| command leak | " + " | ".join(f"block {j + 1}" for j in range(nb)) + " |")
    print("|---|" + "---|" * nb)
    for r in rows:
        print(f"| {r['leak']:g} | " + " | ".join(f"{x:.3f}" for x in r["blocks"]) + " |")
    if groups:
        print(
            f"\nAt leak {leaks[0]:g}, the residual's part in each group of KL modes (‖o‖² of its span), "
            "first and last block, and the DM command's:\n"
        )
        print("| KL modes | ‖o‖², first block | ‖o‖², last block | last ÷ first | command², first | command², last |")
        print("|---|---|---|---|---|---|")
        for g in groups:
            a, b = g["obs_sq_blocks"][0], g["obs_sq_blocks"][-1]
            print(
                f"| {g['modes'][0]}-{g['modes'][1] - 1} | {a:.4f} | {b:.4f} | {b / a if a > 0 else float('nan'):.2f} | "
                f"{g['command_sq_blocks'][0]:.3g} | {g['command_sq_blocks'][-1]:.3g} |"
            )
    print(
        json.dumps(
            {"run_dir": str(args.run_dir), "seed": args.seed, "handover": args.handover, "rows": rows, "groups": groups}
        )
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
