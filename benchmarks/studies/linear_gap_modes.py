"""Where PO4AO's ‖o‖² gap to the linear predictor lies, by KL-mode group (issue 11 diagnosis).

For one held-out seed, the best-gain integrator, the ridge MIMO linear predictor (24 frames, fitted
as ``po4ao linear`` does on telemetry of seeds 1-4 at the run's integrator gain) and the frozen
final policy of each PO4AO run directory are run on the same frames; ``o_t`` (DM-space residual,
valid actuators) is projected on the run's KL modes and its mean square per mode accumulated.  The
integrator and the predictor start from a flat DM and are scored after
:func:`po4ao.loop.settle_frames`; each policy takes over after the same number of integrator frames,
so every controller is scored on the same frames.  Prints a markdown table (mean ‖o‖² per frame
carried by each mode group, and PO4AO ÷ linear per group) and one JSON line::

    python benchmarks/studies/linear_gap_modes.py RUN_DIR [RUN_DIR ...] [--seed 1000] [--frames 5000]

The runs must share one scenario (ghost-like +1 frame: ~5 min for the fit and ~1 min per controller
on the 2-core machine).
"""

from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402

import torch  # noqa: E402

GROUPS = ((0, 2), (2, 10), (10, 50), (50, 150), (150, 300))


class ModalRecorder:
    """``recorder`` of :meth:`po4ao.loop.ControlLoop.run`: per-mode sum of squared KL coefficients of
    ``o_{t+1}`` for frames ``t >= skip`` (``pinv`` ``(m, n_valid)``: coefficients from the valid pixels)."""

    def __init__(self, pinv: torch.Tensor, idx: torch.Tensor, skip: int):
        self.pinv, self.idx, self.skip = pinv.double(), idx, skip
        self.sum = torch.zeros(pinv.shape[0], dtype=torch.float64)
        self.total = 0.0
        self.n = self.t = 0

    def append(self, a, o) -> None:
        if self.t >= self.skip:
            v = o.reshape(o.shape[0], -1)[0, self.idx].double()
            self.sum += (self.pinv @ v) ** 2
            self.total += float(v.pow(2).sum())
            self.n += 1
        self.t += 1

    def per_mode(self) -> torch.Tensor:
        return self.sum / max(self.n, 1)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", help="PO4AO run directories (same scenario)")
    ap.add_argument("--seed", type=int, default=1000, help="held-out seed (default 1000, a tuning seed)")
    ap.add_argument("--frames", type=int, default=5000, help="frames per controller, settling included")
    ap.add_argument("--history", type=int, default=24)
    ap.add_argument("--train-frames", type=int, default=25000)
    ap.add_argument("--local-radius", type=int, default=2, help="also the local predictor (-1: not)")
    args = ap.parse_args()
    torch.set_num_threads(1)

    from po4ao.agent.inference import PolicyController
    from po4ao.backends import make_plant
    from po4ao.config import load_toml
    from po4ao.control.integrator import IntegratorController
    from po4ao.control.linear import (
        DEFAULT_RIDGE,
        LinearPredictiveController,
        PseudoOpenLoop,
        fit_local_predictor,
        fit_predictor,
        identify_delay,
        modal_basis,
    )
    from po4ao.jobs.evaluate import _run_after_handover
    from po4ao.jobs.export import policy_from_run
    from po4ao.jobs.linear import collect_telemetry
    from po4ao.jobs.main import RunConfig
    from po4ao.loop import settle_frames

    cfgs = [load_toml(RunConfig, os.path.join(r, "config.toml")) for r in args.runs]
    cfg = cfgs[0]
    plant = make_plant(cfg.scenario, "embedded", batch=1)
    n_modes = int(plant.n_modes)
    gain, leak = cfg.po4ao.integrator.gain, cfg.po4ao.integrator.leak
    skip = settle_frames(args.frames)
    _, pinv = modal_basis(plant.grid, n_modes)
    idx = torch.nonzero(plant.grid.mask.reshape(-1)).reshape(-1)

    t0 = time.perf_counter()
    delay = identify_delay(plant)
    seeds = (1, 2, 3, 4)
    runs = collect_telemetry(plant, gain, seeds, args.train_frames // len(seeds), n_modes, delay, leak)
    pred = fit_predictor(runs, args.history, delay, DEFAULT_RIDGE)
    local = (
        fit_local_predictor(runs, plant.grid, args.history, delay, args.local_radius, DEFAULT_RIDGE)
        if args.local_radius >= 0
        else None
    )
    del runs
    print(f"delay {delay}, telemetry + fit {time.perf_counter() - t0:.0f} s", file=sys.stderr, flush=True)

    def score(ctrl, k=1, handover=0):
        rec = ModalRecorder(pinv, idx, skip - handover)
        if callable(getattr(ctrl, "reset", None)):
            ctrl.reset()
        _run_after_handover(
            plant, ctrl, k, leak, args.seed, args.frames - handover, gain, handover, recorder=rec, metrics=False
        )
        return rec

    res = {
        "integrator": score(IntegratorController(gain)),
        "linear": score(LinearPredictiveController(pred, PseudoOpenLoop(plant.grid, n_modes, delay, 1, leak))),
    }
    if local is not None:
        res["local"] = score(LinearPredictiveController(local, PseudoOpenLoop(plant.grid, n_modes, delay, 1, leak)))
    for r, c in zip(args.runs, cfgs):
        policy, _ = policy_from_run(r)
        label = os.path.basename(os.path.normpath(r))
        if label in res or sum(os.path.basename(os.path.normpath(x)) == label for x in args.runs) > 1:
            label = os.path.join(os.path.basename(os.path.dirname(os.path.normpath(r))), label)
        res[label] = score(PolicyController(policy, "cpu"), c.po4ao.mdp.n_history, skip)
        print(f"{r}: scored", file=sys.stderr, flush=True)

    names = list(res)
    first = 2  # the controllers compared with the linear predictor: all but the integrator and itself
    groups = [(a, min(b, n_modes)) for a, b in GROUPS if a < n_modes]
    print(
        f"Held-out seed {args.seed}, frames {skip}-{args.frames}, {cfg.scenario.name} (delay {delay} frames): "
        "mean square per frame of the KL coefficients of o_t (nm² of phase) summed over each mode group, "
        "and each controller ÷ linear per group; the last row is ‖o‖² per frame (command units, all valid actuators) "
        "and its ratio.\n"
    )
    print("| KL modes | " + " | ".join(names) + " | " + " | ".join(f"{n} ÷ linear" for n in names[first:]) + " |")
    print("|---" * (1 + len(names) + len(names) - 2) + "|")
    rows = []
    for a, b in groups + [(0, n_modes)]:
        v = {n: float(res[n].per_mode()[a:b].sum()) for n in names}
        rows.append({"modes": [a, b], **v})
        print(
            f"| {a + 1}-{b} | "
            + " | ".join(f"{v[n]:.0f}" for n in names)
            + " | "
            + " | ".join(f"{v[n] / v['linear']:.2f}" for n in names[first:])
            + " |"
        )
    tot = {n: res[n].total / max(res[n].n, 1) for n in names}
    print(
        "| ‖o‖² | "
        + " | ".join(f"{tot[n]:.4f}" for n in names)
        + " | "
        + " | ".join(f"{tot[n] / tot['linear']:.2f}" for n in names[first:])
        + " |"
    )
    print(
        json.dumps(
            {
                "seed": args.seed,
                "frames": args.frames,
                "skip": skip,
                "delay": delay,
                "groups": rows,
                "obs_sq": tot,
                "ratio_to_integrator": {n: tot["integrator"] / tot[n] for n in names},
            }
        )
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
