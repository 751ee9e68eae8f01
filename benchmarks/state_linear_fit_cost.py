"""What one fit of the state-space law costs, part by part, side by side (issue 11).

On synthetic telemetry of the ghost-like size (``--modes`` 300 KL modes, ``--episodes`` 60 of
500 frames, the main job's buffers when the path is refitted at the end), per state history k
and POL levels: the Gram matrix formed from the windows (the dense ``X^T X``, timed on a few
episodes and scaled, and the lagged assembly the fit uses, on all of them; both on one thread),
then one ridge solve (float64 Cholesky), and the whole :func:`fit_state_linear` (5 ridge values
tried, then one solve per value kept).  The data are random, so the ridge counts (and the
number of final solves) are those of noise, not of turbulence::

    python benchmarks/state_linear_fit_cost.py [--k 16 24 32] [--levels 4] [--modes 300] [--episodes 60]

Prints a markdown table and a JSON line.
"""

from __future__ import annotations

import argparse
import json
import time

import torch

from po4ao.control.linear import _ridge_solve
from po4ao.control.state_linear import _channels, _Dense, _features, _Lagged, _layout, _targets, fit_state_linear


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--k", type=int, nargs="+", default=[16, 24, 32])
    ap.add_argument("--levels", type=int, default=4)
    ap.add_argument("--modes", type=int, default=300)
    ap.add_argument("--episodes", type=int, default=60)
    ap.add_argument("--length", type=int, default=500)
    ap.add_argument("--dense-episodes", type=int, default=3, help="episodes the dense Gram is timed on (then scaled)")
    ap.add_argument("--delay", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(1)
    g = torch.Generator().manual_seed(0)
    m, d, n = args.modes, args.delay, args.length
    runs = [(torch.randn(n + 1, m, generator=g, dtype=torch.float64), torch.randn(n, m, generator=g, dtype=torch.float64),
             torch.randn(n + 1, m, generator=g, dtype=torch.float64)) for _ in range(args.episodes)]
    rows = []
    for k in args.k:
        lv = args.levels
        lay = _layout(k, d, lv)
        f = len(lay) * m
        t0 = time.perf_counter()
        dense = _Dense(f, m)
        for o, a, v in runs[: args.dense_episodes]:
            dense.add(*_features(o, a, k, d, v, lv))
        t_dense = (time.perf_counter() - t0) * args.episodes / args.dense_episodes
        del dense
        t0 = time.perf_counter()
        lag = _Lagged(lay, m)
        for o, a, v in runs:
            lag.add(*_channels(o, a, k, d, v, lv), *_targets(o, a, k, d))
        mo = lag.dense()
        t_lag = time.perf_counter() - t0
        t0 = time.perf_counter()
        _ridge_solve(mo, 1e-3)
        t_solve = time.perf_counter() - t0
        del lag, mo
        fit = fit_state_linear(runs, k, delay=d, levels=lv, leak=0.99)
        rows.append({"k": k, "levels": lv, "features": f, "dense_gram_s": t_dense, "lagged_gram_s": t_lag,
                     "gram_speedup": t_dense / t_lag, "ridge_solve_s": t_solve, "fit_s": fit.fit_s,
                     "solves": 5 + sum(1 for c in fit.info["ridge_counts"] if c)})
        print(json.dumps(rows[-1]), flush=True)
    print(f"\n{args.episodes} synthetic episodes x {n} frames, {m} modes, delay {d}, one thread.\n")
    print("| k | levels | features | Gram, dense (scaled) | Gram, lagged | dense ÷ lagged | one ridge solve | whole fit (solves) |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['k']} | {r['levels']} | {r['features']} | {r['dense_gram_s']:.1f} s | {r['lagged_gram_s']:.1f} s | "
              f"{r['gram_speedup']:.1f} | {r['ridge_solve_s']:.1f} s | {r['fit_s']:.0f} s ({r['solves']}) |")
    print(json.dumps({"rows": rows}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
