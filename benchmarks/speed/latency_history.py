"""Control-step latency with and without the precomputed history part of the first layer (issue 12).

For each policy size (the ``paper`` and ``cpu`` presets' filters) and history length k, two
:class:`po4ao.agent.inference.PolicyController` on the same policy run side by side,
interleaved frame by frame (the order alternates every frame), on the ghost-like grid
(24x24 actuators, its modal projector), one thread:

``full``         ``incremental=False``: ``history.state()`` and the full forward every frame;
``incremental``  the default: one 1-channel convolution of o_t + the partial sum precomputed by
                 ``after_write`` once the command is written, then the remaining layers;
``catch_up``     the default controller in a loop that never calls ``after_write`` (today's
                 ``ControlLoop``): the partial sum is computed inside ``act`` every frame.

Per frame, in the order of :class:`po4ao.loop.ControlLoop` (the plant is a stream of
precomputed observations, so both variants see the same history)::

    measurement o_t available                                   ─┐
    history.push_action(a_{t-1}); history.push_obs(o_t)          │ critical path
    a_t = controller.act(history)                                │ (measurement -> command)
    v_t = clip(l v_{t-1} + a_t); copy to a host command buffer  ─┘
    controller.after_write(history, a_t)                        ── after-write (precompute)

Prints a markdown table (µs: p50 / p99 / p99.9 of each, and the ratios full / incremental of the
critical path) and one JSON line.  The machine is shared: compare the ratios, not the absolute
numbers::

    python benchmarks/speed/latency_history.py [--frames 3000] [--histories 4 8 16 32 64]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # benchmarks/_common.py
from _common import ControlStep, grid_and_projector, machine, make_policy, percentiles_us  # noqa: E402


def bench_pair(grid, projector, k: int, filters: int, frames: int, warmup: int, seed: int = 0) -> dict:
    """Both variants on one (k, filters), interleaved; latencies in µs."""
    from po4ao.agent.inference import PolicyController

    pol = make_policy(grid, projector, k, filters, seed, init="last")
    g = torch.Generator().manual_seed(seed + 1)
    mask = grid.mask.to(torch.float32)
    stream = torch.randn((256, 1) + tuple(grid.shape), generator=g) * 0.05 * mask
    variants = [
        ControlStep(PolicyController(pol, incremental=False), grid, k, stream[0], frames, name="full"),
        ControlStep(PolicyController(pol), grid, k, stream[0], frames, name="incremental"),
        ControlStep(PolicyController(pol), grid, k, stream[0], frames, after_write=False, name="catch_up"),
    ]
    assert variants[1].ctrl.incremental is not None and variants[0].ctrl.incremental is None
    err = scale = 0.0
    with torch.inference_mode():
        for j in range(warmup + frames):
            i, rec = j - warmup, j >= warmup
            obs = stream[j % len(stream)]
            order = variants[j % 3 :] + variants[: j % 3]  # rotate which variant runs first
            acts = {v.name: v.frame(i, obs, rec) for v in order}
            err = max(err, float((acts["incremental"] - acts["full"]).abs().max()))
            assert torch.equal(acts["incremental"], acts["catch_up"])  # when, not what
            scale = max(scale, float(acts["full"].abs().max()))
    inc = variants[1].ctrl.incremental
    assert inc.caught_up == 1 and variants[2].ctrl.incremental.precomputed == 0
    row = {
        "k": k,
        "filters": filters,
        "frames": frames,
        "precomputed_frames": inc.precomputed,
        "caught_up_frames": inc.caught_up,
        "max_rel_diff": err / max(scale, 1e-30),
    }
    for v in variants:
        row[v.name] = {"critical_us": percentiles_us(v.ns[:, 0]), "after_write_us": percentiles_us(v.ns[:, 1])}
    f, n = row["full"]["critical_us"], row["incremental"]["critical_us"]
    row["ratio_full_over_incremental"] = {q: f[q] / n[q] for q in ("p50", "p99", "p999")}
    row["ratio_catch_up_over_full_p50"] = row["catch_up"]["critical_us"]["p50"] / f["p50"]
    return row


def format_table(out: dict) -> str:
    """Markdown table of the rows."""
    lines = [
        f"control step on {out['scenario']} ({out['grid'][0]}x{out['grid'][1]} actuators, {out['n_valid']} valid), "
        f"1 thread, {out['frames']} frames per variant, interleaved; load {out['loadavg_before'][0]:.2f} -> "
        f"{out['loadavg_after'][0]:.2f}; {out['processor']}, torch {out['torch']}, {out['date']}",
        "",
        "| preset (filters) | k | full p50 / p99 / p99.9 µs | incremental critical p50 / p99 / p99.9 µs "
        "| after-write p50 / p99 µs | full / incr. p50 | p99 | p99.9 | catch-up p50 µs (/ full) |",
        "|---|---:|---|---|---|---:|---:|---:|---|",
    ]
    for r in out["rows"]:
        f, n, w = r["full"]["critical_us"], r["incremental"]["critical_us"], r["incremental"]["after_write_us"]
        q = r["ratio_full_over_incremental"]
        lines.append(
            f"| {r['preset']} ({r['filters']}) | {r['k']} | {f['p50']:.0f} / {f['p99']:.0f} / {f['p999']:.0f} "
            f"| {n['p50']:.0f} / {n['p99']:.0f} / {n['p999']:.0f} | {w['p50']:.0f} / {w['p99']:.0f} "
            f"| {q['p50']:.2f} | {q['p99']:.2f} | {q['p999']:.2f} "
            f"| {r['catch_up']['critical_us']['p50']:.0f} ({r['ratio_catch_up_over_full_p50']:.2f}) |"
        )
    return "\n".join(lines)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=3000, help="timed frames per variant and row")
    ap.add_argument("--warmup", type=int, default=200)
    ap.add_argument("--histories", type=int, nargs="+", default=[4, 8, 16, 32, 64])
    ap.add_argument("--presets", nargs="+", default=["paper", "cpu"])
    ap.add_argument("--scenario", default="ghost-like")
    args = ap.parse_args(argv)

    from po4ao.learning.config import get_preset

    torch.set_num_threads(1)
    grid, projector = grid_and_projector(args.scenario)
    load_before = os.getloadavg()
    t0 = time.perf_counter()
    rows = []
    for preset in args.presets:
        filters = get_preset(preset).nn.filters
        for k in args.histories:
            row = {"preset": preset, **bench_pair(grid, projector, k, filters, args.frames, args.warmup)}
            rows.append(row)
            inc = row["incremental"]
            print(
                f"# {preset} k={k}: full {row['full']['critical_us']['p50']:.0f} us, incremental "
                f"{inc['critical_us']['p50']:.0f} us (+{inc['after_write_us']['p50']:.0f} after write), "
                f"max rel diff {row['max_rel_diff']:.1e}",
                flush=True,
            )
    out = {
        "benchmark": "latency_history",
        "scenario": args.scenario,
        "grid": list(grid.shape),
        "n_valid": grid.n_valid,
        "frames": args.frames,
        "warmup": args.warmup,
        **machine(load_before, t0),
        "rows": rows,
    }
    print(format_table(out))
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
