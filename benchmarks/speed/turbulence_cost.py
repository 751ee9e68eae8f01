"""What non-repeating turbulence costs: simulator frames/s, extruded vs periodic screens.

Runs the embedded simulator (one system, one thread, metrics on, open loop) with
``atmosphere.screens = "extruded"`` and ``"periodic"`` side by side, interleaved in
chunks so that a shared machine's load hits both alike, and, with ``--cascade``, the
``ghost-cascade`` second stage with the live first stage vs the replayed one.  Prints a
markdown table and a JSON line (frames/s and the ratio).

    python benchmarks/speed/turbulence_cost.py [--frames 3000] [--chunk 250] [--cascade]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import time

import torch


def _fps(plants: dict, frames: int, chunk: int) -> dict:
    zero = {k: torch.zeros((1,) + p.grid.shape) for k, p in plants.items()}
    for k, p in plants.items():  # warm-up: first extrusions, caches
        p.reset(0)
        for _ in range(50):
            p.step(zero[k])
    spent = {k: 0.0 for k in plants}
    done = 0
    with torch.inference_mode():
        while done < frames:
            for k, p in plants.items():
                t0 = time.perf_counter()
                for _ in range(chunk):
                    p.step(zero[k])
                    p.metrics()
                spent[k] += time.perf_counter() - t0
            done += chunk
    return {k: done / s for k, s in spent.items()}


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=3000)
    ap.add_argument("--chunk", type=int, default=250)
    ap.add_argument("--cascade", action="store_true", help="also ghost-cascade, live vs replayed first stage")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    from po4ao.backends import make_plant
    from po4ao.sim import get_scenario

    rows = []
    plants = {
        kind: make_plant(get_scenario("ghost-like", [f"atmosphere.screens={kind}"]))
        for kind in ("extruded", "periodic")
    }
    fps = _fps(plants, args.frames, args.chunk)
    rows.append(("ghost-like", "extruded", "periodic", fps["extruded"], fps["periodic"]))
    if args.cascade:
        plants = {m: make_plant(get_scenario("ghost-cascade", [f"cascade.mode={m}"])) for m in ("live", "replay")}
        fps = _fps(plants, args.frames // 2, args.chunk)
        rows.append(("ghost-cascade", "live first stage", "replayed", fps["live"], fps["replay"]))
    try:
        commit = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"],
            capture_output=True,
            text=True,
            cwd=os.path.dirname(os.path.abspath(__file__)),
        ).stdout.strip()
    except OSError:
        commit = ""
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(
        f"date {time.strftime('%Y-%m-%d')}, commit {commit}, {platform.machine()}, "
        f"{os.cpu_count()} CPUs, load {load:.1f}, torch {torch.__version__}, 1 thread"
    )
    print("| scenario | new | frames/s | old | frames/s | new / old |")
    print("|---|---|---|---|---|---|")
    out = {"date": time.strftime("%Y-%m-%d"), "commit": commit, "load": load, "rows": []}
    for sc, a, b, fa, fb in rows:
        print(f"| {sc} | {a} | {fa:.0f} | {b} | {fb:.0f} | {fa / fb:.2f} |")
        out["rows"].append({"scenario": sc, "new": a, "new_fps": fa, "old": b, "old_fps": fb, "ratio": fa / fb})
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
