"""What one fit of the state-space law costs, part by part, side by side (issue 11).

On synthetic telemetry of the ghost-like size (``--modes`` 300 KL modes, ``--episodes`` 60 of
500 frames, the main job's buffers when the path is refitted at the end), per state history k
and POL levels: the Gram matrix formed from the windows (the dense ``X^T X``, timed on a few
episodes and scaled, and the lagged assembly the fit uses, on all of them; both on one thread),
then one ridge solve (float64 Cholesky, factored over the Gram matrix's own other triangle), and the whole :func:`fit_state_linear` (the ridge
values tried, then one solve per value kept).  The data are random, so the ridge counts (and the
number of solves) are those of noise, not of turbulence::

    python benchmarks/speed/state_linear_fit_cost.py [--k 16 24 32] [--levels 4] [--modes 300] [--episodes 60]

With ``--run RUN_DIR`` (a ``po4ao run`` with ``nn.linear_path_levels``), the
last fit instead, on the telemetry the run's checkpoint holds (its warm-up and replay
buffers), twice: the ridge grid tried from the largest value down with the early stop (the
default), and the whole grid; their times, solves and the largest weight difference::

    python benchmarks/speed/state_linear_fit_cost.py --run RUN_DIR

Prints a markdown table and a JSON line.
"""

from __future__ import annotations

import argparse
import json
import time

import torch

from po4ao.control.state_linear import (
    _channels,
    _Dense,
    _features,
    _Lagged,
    _layout,
    _restore_triangle,
    _solve_in_place,
    _targets,
    fit_state_linear,
)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--k", type=int, nargs="+", default=[16, 24, 32])
    ap.add_argument("--levels", type=int, default=4)
    ap.add_argument("--modes", type=int, default=300)
    ap.add_argument("--episodes", type=int, default=60)
    ap.add_argument("--length", type=int, default=500)
    ap.add_argument("--dense-episodes", type=int, default=3, help="episodes the dense Gram is timed on (then scaled)")
    ap.add_argument("--delay", type=int, default=2)
    ap.add_argument("--run", default=None, help="a run directory: refit its checkpoint's telemetry (see above)")
    args = ap.parse_args()
    torch.set_num_threads(1)
    if args.run:
        return _refit(args)
    g = torch.Generator().manual_seed(0)
    m, d, n = args.modes, args.delay, args.length

    def series(rows):
        return torch.randn(rows, m, generator=g, dtype=torch.float64)

    runs = [(series(n + 1), series(n), series(n + 1)) for _ in range(args.episodes)]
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
        _restore_triangle(mo.gram, torch.diagonal(mo.gram).clone())
        _solve_in_place(mo, 1e-3)
        t_solve = time.perf_counter() - t0
        del lag, mo
        fit = fit_state_linear(runs, k, delay=d, levels=lv, leak=0.99)
        rows.append(
            {
                "k": k,
                "levels": lv,
                "features": f,
                "dense_gram_s": t_dense,
                "lagged_gram_s": t_lag,
                "gram_speedup": t_dense / t_lag,
                "ridge_solve_s": t_solve,
                "fit_s": fit.fit_s,
                "solves": fit.info["ridge_tried"] + sum(1 for c in fit.info["ridge_counts"] if c),
            }
        )
        print(json.dumps(rows[-1]), flush=True)
    print(f"\n{args.episodes} synthetic episodes x {n} frames, {m} modes, delay {d}, one thread.\n")
    print(
        "| k | levels | features | Gram, dense (scaled) | Gram, lagged | dense ÷ lagged | one ridge solve "
        "| whole fit (solves) |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['k']} | {r['levels']} | {r['features']} | {r['dense_gram_s']:.1f} s | "
            f"{r['lagged_gram_s']:.1f} s | "
            f"{r['gram_speedup']:.1f} | {r['ridge_solve_s']:.1f} s | {r['fit_s']:.0f} s ({r['solves']}) |"
        )
    print(json.dumps({"rows": rows}))
    return 0


def _refit(args) -> int:
    """The run's last fit again, early-stopped and whole-grid, on its checkpoint's buffers."""
    from po4ao.backends import make_plant
    from po4ao.config import load_toml
    from po4ao.control.linear import modal_basis
    from po4ao.control.state_linear import modal_runs
    from po4ao.jobs.main import RunConfig
    from po4ao.learning.replay import EpisodeBuffer
    from po4ao.runs import RunDir, load_checkpoint_file

    rd = RunDir(args.run, create=False)
    cfg = load_toml(RunConfig, rd.config_path)
    ck = load_checkpoint_file(rd.checkpoint_path)
    last = ck["trainer"]["linear_fit"]
    if not last or not last.get("levels"):
        raise SystemExit(f"{args.run}: the checkpoint has no level-path fit (nn.linear_path_levels)")
    plant = make_plant(cfg.scenario, "embedded")
    bufs = []
    for key in ("warmup_buffer", "replay_buffer"):
        d = ck[key]
        b = EpisodeBuffer(d["capacity"], d["T"], d["shape"], d["k"], commands="cmd" in d)
        b.load_state_dict(d, key)
        bufs.append(b)
    n_modes = int(ck["n_modes"])
    modes = modal_basis(plant.grid, n_modes)[0].float()
    runs = modal_runs(bufs, torch.linalg.pinv(modes.double()), plant.grid.mask)
    k = bufs[0].k
    leak = cfg.po4ao.integrator.leak
    res = {}
    for name, full in (("descent", False), ("whole grid", True)):
        f = fit_state_linear(runs, k, last["delay"], levels=last["levels"], leak=leak, full_grid=full)
        res[name] = f
        print(
            json.dumps(
                {
                    "variant": name,
                    "fit_s": f.fit_s,
                    "ridge_tried": f.info["ridge_tried"],
                    "ridge_counts": f.info["ridge_counts"],
                }
            ),
            flush=True,
        )
    a, b = res["descent"], res["whole grid"]
    diff = float((a.weight - b.weight).abs().max() / b.weight.abs().max())
    print(f"\n{args.run}: {len(runs)} episodes, k = {k}, {last['levels']} levels, {n_modes} modes, one thread.\n")
    print("| ridge grid | fit s | values tried | solves | ridge counts |")
    print("|---|---|---|---|---|")
    for name, f in res.items():
        print(
            f"| {name} | {f.fit_s:.0f} | {f.info['ridge_tried']} | "
            f"{f.info['ridge_tried'] + sum(1 for c in f.info['ridge_counts'] if c)} | {f.info['ridge_counts']} |"
        )
    print(f"\nLargest weight difference ÷ largest weight: {diff:.1e}")
    print(json.dumps({"run": str(args.run), "fit_s": {n: f.fit_s for n, f in res.items()}, "weight_rel_diff": diff}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
