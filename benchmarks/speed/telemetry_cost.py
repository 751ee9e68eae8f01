"""What telemetry costs the control loop (issue 29): the control step with ``[telemetry]`` off vs on.

One :class:`po4ao.loop.ControlLoop` on the embedded simulator (``--scenario``, default ``tiny``;
``ghost-like`` for GHOST's 24x24 grid) with PO4AO's policy controller (``--controller policy``,
a policy of ``--filters`` filters and history ``--k`` as in ``benchmarks/_common.py``; or the
integrator), stamped by :class:`po4ao.agent.timing.LatencyRecorder`.  Blocks of ``--frames``
frames alternate A/B, B/A, ... between telemetry off and on (one
:class:`po4ao.telemetry.Telemetry` in a temporary directory, ``when_behind = "drop"``, the
real-time rule, all fields, a new episode per block) so that the machine's load falls on both
alike.  Reported, in µs:

``end_to_end``  measurement available -> command written (the loop's latency; the criterion:
                p99 on within +5 % or +20 µs of off);
``period``      start of one frame's inference to the next one's: the whole frame, the plant's
                step, the after-write precompute and the tap's copies included.

Prints a markdown table (date, CPU model and AVX-512 flags from ``lscpu``, commit, load) and one
JSON line::

    python benchmarks/speed/telemetry_cost.py [--scenario tiny] [--blocks 10] [--frames 2000]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # benchmarks/_common.py

from _common import machine, make_policy, percentiles_us  # noqa: E402


def _cpu() -> tuple[str, str]:
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, timeout=10).stdout
    except (OSError, subprocess.SubprocessError):
        return "unknown", "unknown"
    model = next((ln.split(":", 1)[1].strip() for ln in out.splitlines() if ln.startswith("Model name")), "unknown")
    flags = next((ln.split(":", 1)[1].split() for ln in out.splitlines() if ln.startswith("Flags")), [])
    avx = sorted(f for f in flags if f.startswith("avx512"))
    return model, " ".join(avx) if avx else "none"


def _commit() -> str:
    try:
        here = os.path.dirname(os.path.abspath(__file__))
        c = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, cwd=here, timeout=10
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            capture_output=True,
            text=True,
            cwd=here,
            timeout=10,
        ).stdout.strip()
        return c + ("+dirty" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def _e2e_and_period(st) -> tuple[np.ndarray, np.ndarray]:
    from po4ao.agent.timing import AVAIL, CMD, START

    ns = st.ns[: st.n].astype(np.int64)
    e2e = ns[1:, CMD] - ns[:-1, AVAIL]  # command of frame i - measurement of frame i-1 (latency_stats' rule)
    period = np.diff(ns[:, START])
    return e2e, period


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="tiny")
    ap.add_argument("--controller", default="policy", choices=["policy", "integrator"])
    ap.add_argument("--filters", type=int, default=32, help="policy filters (the cpu preset's: 32)")
    ap.add_argument("--k", type=int, default=8, help="policy history length")
    ap.add_argument("--blocks", type=int, default=10, help="blocks per variant (A/B, B/A, ...)")
    ap.add_argument("--frames", type=int, default=2000, help="frames per block")
    ap.add_argument("--chunk-frames", type=int, default=100)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--writer", default="process", choices=["process", "thread"], help="telemetry.writer")
    ap.add_argument(
        "--pin",
        action="store_true",
        help="the loop on one core, the writer on the others (realtime.pin_cores = auto, as with a training worker)",
    )
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)

    from po4ao.agent.inference import PolicyController
    from po4ao.agent.timing import CorePinning, LatencyRecorder
    from po4ao.control.integrator import IntegratorController
    from po4ao.loop import ControlLoop
    from po4ao.sim import AOSystem, get_scenario
    from po4ao.telemetry import Telemetry, TelemetryConfig

    pin = CorePinning("auto") if args.pin else CorePinning("off")
    pin.pin_control()
    load0, t0 = os.getloadavg(), time.perf_counter()
    sc = get_scenario(args.scenario)
    plant = AOSystem(sc, batch=1)
    grid = plant.grid
    k = args.k if args.controller == "policy" else 1
    loop = ControlLoop(plant, k=k, leak=0.99)
    loop.reset(0)
    if args.controller == "policy":
        pol = make_policy(grid, grid.projector(sc.control.n_modes), k, args.filters)
        ctrl = PolicyController(pol, "cpu")
    else:
        ctrl = IntegratorController(0.5)
    loop.run(ctrl, 200)  # warm the caches and the allocator
    st = LatencyRecorder(args.frames)
    res = {"off": ([], []), "on": ([], [])}
    with tempfile.TemporaryDirectory() as d:
        tel = Telemetry(
            d,
            TelemetryConfig(enabled=True, chunk_frames=args.chunk_frames, when_behind="drop", writer=args.writer),
            1,
            grid.n_act,
            clock="free",
            cores=pin.training,
        )
        for b in range(args.blocks):
            for variant in ("off", "on") if b % 2 == 0 else ("on", "off"):
                st.clear()
                if variant == "on":
                    tel.begin_episode(b, "bench", args.frames, loop.t)
                loop.run(ctrl, args.frames, stamper=st, tap=tel.tap if variant == "on" else None)
                if variant == "on":
                    tel.end_episode()
                e2e, period = _e2e_and_period(st)
                res[variant][0].append(e2e)
                res[variant][1].append(period)
        stats = tel.close()
        size = sum(os.path.getsize(os.path.join(r, f)) for r, _, fs in os.walk(d) for f in fs)
    out = {
        v: {"end_to_end": percentiles_us(np.concatenate(e)), "period": percentiles_us(np.concatenate(p))}
        for v, (e, p) in res.items()
    }
    model, avx = _cpu()
    off, on = out["off"]["end_to_end"], out["on"]["end_to_end"]
    p99_ok = on["p99"] <= max(off["p99"] * 1.05, off["p99"] + 20.0)
    info = {
        "scenario": args.scenario,
        "n_act": grid.n_act,
        "controller": args.controller,
        "filters": args.filters if args.controller == "policy" else None,
        "k": k,
        "blocks": args.blocks,
        "frames": args.frames,
        "chunk_frames": args.chunk_frames,
        "writer": args.writer,
        "pinning": pin.describe(),
        "telemetry": stats,
        "telemetry_bytes": size,
        "cpu": model,
        "avx512": avx,
        "commit": _commit(),
        **machine(load0, t0),
    }
    print(f"## Telemetry cost ({info['date']}, commit {info['commit']})\n")
    print(
        f"CPU: {model}; AVX-512: {avx}; threads {info['threads']}; load average before "
        f"{' '.join(f'{x:.2f}' for x in load0)}, after {' '.join(f'{x:.2f}' for x in info['loadavg_after'])}; "
        f"{args.scenario} ({grid.n_act}x{grid.n_act}), {args.controller} controller"
        + (f" ({args.filters} filters, k = {k})" if args.controller == "policy" else "")
        + f"; {args.blocks} x {args.frames} frames per variant, interleaved A/B, B/A; chunks of "
        f"{args.chunk_frames} frames, writer {args.writer}, {pin.describe()}, {stats['telemetry_dropped_chunks']} dropped, {size / 1e6:.1f} MB written\n"
    )
    print("| telemetry | end to end p50 | p99 | p99.9 | frame period p50 | p99 | p99.9 |")
    print("|---|---|---|---|---|---|---|")
    for v in ("off", "on"):
        e, p = out[v]["end_to_end"], out[v]["period"]
        print(
            f"| {v} | {e['p50']:.1f} | {e['p99']:.1f} | {e['p999']:.1f} | {p['p50']:.1f} | {p['p99']:.1f} | "
            f"{p['p999']:.1f} |"
        )
    print(
        f"\nµs. End-to-end p99 on - off: {on['p99'] - off['p99']:+.1f} µs ({on['p99'] / off['p99'] - 1:+.1%}): "
        f"{'within' if p99_ok else 'NOT within'} +5 % or +20 µs."
    )
    print(json.dumps({**info, "results": out, "p99_within_bound": p99_ok}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
