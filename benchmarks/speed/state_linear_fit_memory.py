"""Peak memory of one fit of the state-space law (issue 28: the ``cpu-path`` preset within 1 GB).

One :func:`po4ao.control.state_linear.fit_state_linear` on synthetic telemetry of the ghost-like
size (``--modes`` 300 KL modes, ``--episodes`` 60 of 500 frames, k = 24, 4 POL levels, delay 2:
8 100 features), each case in a fresh process, so that the process's maximum resident set is the
fit's.  Two arms, side by side: the caller keeping its modal runs through the fit, and the
trainer's way (``consume=True``: each run released once its series are built).  Reported: the
resident set before the fit (torch, the telemetry) and its maximum during it, and the excess in
units of one ``(f, f)`` float64 matrix (the Gram matrix)::

    python benchmarks/speed/state_linear_fit_memory.py [--k 24] [--levels 4] [--modes 300] [--episodes 60]

Prints a markdown table and a JSON line.  Run it with ``PYTHONPATH`` on another checkout's
``src`` to measure that commit's fit the same way.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time


def _child(args) -> dict:
    import resource

    import torch

    from po4ao.control.state_linear import fit_state_linear

    torch.set_num_threads(1)
    g = torch.Generator().manual_seed(0)
    m, n = args.modes, args.length

    def series(rows):
        return torch.randn(rows, m, generator=g, dtype=torch.float64)

    runs = [(series(n + 1), series(n), series(n + 1)) for _ in range(args.episodes)]

    def rss_mb() -> float:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024
        return float("nan")

    before = rss_mb()
    t0 = time.perf_counter()
    fit = fit_state_linear(runs, args.k, delay=args.delay, levels=args.levels, leak=0.99, consume=args.consume)
    wall = time.perf_counter() - t0
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    f = (args.k - args.delay + 1 + args.levels) * m
    return {
        "k": args.k,
        "levels": args.levels,
        "modes": m,
        "features": f,
        "episodes": args.episodes,
        "rss_before_mb": before,
        "rss_peak_mb": peak,
        "fit_excess_mb": peak - before,
        "gram_mb": f * f * 8 / 2**20,
        "fit_s": wall,
        "ridge_tried": fit.info["ridge_tried"],
        "consume": bool(args.consume),
        "runs_mb": args.episodes * (3 * n + 2) * m * 8 / 2**20,
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--k", type=int, default=24)
    ap.add_argument("--levels", type=int, default=4)
    ap.add_argument("--modes", type=int, default=300)
    ap.add_argument("--episodes", type=int, default=60)
    ap.add_argument("--length", type=int, default=500)
    ap.add_argument("--delay", type=int, default=2)
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--consume", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        print(json.dumps(_child(args)))
        return 0
    rows = []
    for consume in (False, True):  # each arm in a fresh process: its maximum RSS is its own
        cmd = [sys.executable, __file__, "--child"] + (["--consume"] if consume else []) + sys.argv[1:]
        p = subprocess.run(cmd, capture_output=True, text=True, env=os.environ)
        if p.returncode:
            sys.stderr.write(p.stderr)
            return p.returncode
        rows.append(json.loads(p.stdout.strip().splitlines()[-1]))
    r = rows[0]
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    print(
        f"One fit_state_linear on {r['episodes']} synthetic episodes of {args.length} frames, {r['modes']} modes, "
        f"k = {r['k']}, {r['levels']} levels, delay {args.delay}: {r['features']} features "
        f"(one (f, f) float64 matrix = {r['gram_mb']:.0f} MB; the modal runs {r['runs_mb']:.0f} MB); one thread, "
        f"each arm in a fresh process; commit {commit}, {time.strftime('%Y-%m-%d %H:%M')}.\n"
    )
    print(
        "| the modal runs | RSS before the fit | maximum RSS | fit's excess | excess ÷ one (f, f) matrix | fit wall "
        "| ridge values tried |"
    )
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        what = (
            "released as their series are built (`consume=True`, the trainer)" if r["consume"] else "kept by the caller"
        )
        print(
            f"| {what} | {r['rss_before_mb']:.0f} MB | {r['rss_peak_mb']:.0f} MB | {r['fit_excess_mb']:.0f} MB | "
            f"{r['fit_excess_mb'] / r['gram_mb']:.2f} | {r['fit_s']:.0f} s | {r['ridge_tried']} |"
        )
    print(json.dumps({**rows[-1], "kept": rows[0], "commit": commit}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
