"""Embedded simulator speed: frames/s of ghost-like, one system on one core, metrics on; batched totals.

Measures the simulator alone (``step`` + ``metrics`` of :class:`po4ao.sim.AOSystem`, open
loop, a fixed non-zero command) on one thread (torch, and numpy's BLAS), optionally pinned
to one core:

* one ghost-like system with extruded screens (the default) and with periodic screens;
* the closed loop of ``po4ao bench sim`` (``ControlLoop`` + integrator, metrics recorded);
* batched total frames/s (systems x frames / s) for batch 1, 4, 16, 64 (extruded).

Each number is given as wall-clock frames/s and, in parentheses, frames per second of the
thread's CPU time (``time.thread_time``): on a shared, loaded machine the latter is what one
dedicated core would give (up to the cache the other processes take).

All cases run interleaved in chunks, so that a shared machine's load hits them alike.
By default the columns are the simulator's two kernels (``AOSystem(kernel=...)``: the
torch/numpy path and the compiled numba frame, :mod:`po4ao.sim.kernels`) and their ratio.
With ``--baseline DIR`` they are instead this package and another copy of it (``DIR``
holds a package directory ``po4ao_before``, e.g. a copy of ``src/po4ao`` of an earlier
commit, renamed), each with its default kernel, side by side in the same process.

    python benchmarks/speed/sim_speed.py [--frames 3000] [--batches 1 4 16 64] [--kernels torch numba]
                                   [--baseline DIR] [--pin CORE]
"""

from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):  # one core: before numpy loads
    os.environ.setdefault(_v, "1")

import argparse  # noqa: E402
import importlib  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402

import torch  # noqa: E402


def _kw(kernel):
    return {} if kernel is None else {"kernel": kernel}  # None: a package without the argument


def _plant_case(pkg, screens: str, batch: int, kernel=None):
    """``run(k)``: k frames of ``step`` + ``metrics`` of a ghost-like system of ``pkg``."""
    sim = importlib.import_module(f"{pkg}.sim")
    sc = sim.get_scenario("ghost-like", [f"atmosphere.screens={screens}"])
    p = sim.AOSystem(sc, batch=batch, **_kw(kernel))
    g = torch.Generator().manual_seed(5)
    cmd = (0.01 * torch.randn((batch,) + tuple(p.grid.shape), generator=g)) * p.command_mask
    p.reset(0)

    def run(k: int) -> None:
        for _ in range(k):
            p.step(cmd)
            p.metrics()

    return run


def _loop_case(pkg, kernel=None):
    """``run(k)``: k closed-loop frames (integrator, metrics recorded) as in ``po4ao bench sim``."""
    sim = importlib.import_module(f"{pkg}.sim")
    loop_mod = importlib.import_module(f"{pkg}.loop")
    integ = importlib.import_module(f"{pkg}.control.integrator")
    p = sim.AOSystem(sim.get_scenario("ghost-like"), batch=1, **_kw(kernel))
    loop = loop_mod.ControlLoop(p)
    loop.reset(0)
    ctrl = integ.IntegratorController(0.3)

    def run(k: int) -> None:
        loop.run(ctrl, k)

    return run


def measure(cases: dict, frames: dict, chunk_s: float = 0.15, warmup: int = 60) -> tuple[dict, dict]:
    """Frames/s of each case (``{name: run}``, ``frames[name]`` loop frames), interleaved in chunks.

    Returns wall-clock frames/s and CPU-time frames/s (frames per second of this thread's CPU
    time: what one dedicated core would give, less the cache sharing of a loaded machine).
    """
    chunk, spent, cpu, done = {}, {k: 0.0 for k in cases}, {k: 0.0 for k in cases}, {k: 0 for k in cases}
    with torch.inference_mode():
        for k, run in cases.items():  # warm-up (first extrusions, caches) and chunk size
            run(max(2, warmup // 4))
            t0 = time.perf_counter()
            run(max(2, warmup // 4))
            per = (time.perf_counter() - t0) / max(2, warmup // 4)
            chunk[k] = max(2, int(chunk_s / per))
        while any(done[k] < frames[k] for k in cases):
            for k, run in cases.items():
                if done[k] >= frames[k]:
                    continue
                c0, t0 = time.thread_time(), time.perf_counter()
                run(chunk[k])
                spent[k] += time.perf_counter() - t0
                cpu[k] += time.thread_time() - c0
                done[k] += chunk[k]
    return {k: done[k] / spent[k] for k in cases}, {k: done[k] / cpu[k] for k in cases}


def _commit() -> str:
    try:
        return subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"],
            capture_output=True,
            text=True,
            cwd=os.path.dirname(os.path.abspath(__file__)),
        ).stdout.strip()
    except OSError:
        return ""


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=2000, help="frames of each batch-1 case")
    ap.add_argument("--batches", type=int, nargs="*", default=[1, 4, 16, 64])
    ap.add_argument("--batch-frames", type=int, default=4000, help="system-frames of each batched case")
    ap.add_argument(
        "--baseline",
        default=None,
        metavar="DIR",
        help="directory holding a package po4ao_before to measure side by side",
    )
    ap.add_argument("--pin", type=int, default=None, metavar="CORE", help="pin the process to this core")
    ap.add_argument("--no-loop", action="store_true", help="skip the closed-loop (ControlLoop) case")
    ap.add_argument(
        "--kernels",
        nargs="+",
        default=["torch", "numba"],
        choices=["torch", "numba", "auto"],
        help="simulator kernels side by side (without --baseline; numba needs numba)",
    )
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    if args.pin is not None and hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {args.pin})
    # column -> (package, kernel): the kernels of this package side by side, or before/after a change
    pkgs = {k: ("po4ao", k) for k in args.kernels}
    if args.baseline:
        sys.path.insert(0, os.path.abspath(args.baseline))
        pkgs = {"before": ("po4ao_before", None), "after": ("po4ao", None)}

    # one system: extruded, periodic, closed loop
    cases, frames = {}, {}
    for tag, (pkg, kern) in pkgs.items():
        for screens in ("extruded", "periodic"):
            cases[(tag, f"ghost-like {screens}, step+metrics")] = _plant_case(pkg, screens, 1, kern)
            frames[(tag, f"ghost-like {screens}, step+metrics")] = args.frames
        if not args.no_loop:
            cases[(tag, "ghost-like extruded, closed loop (bench sim)")] = _loop_case(pkg, kern)
            frames[(tag, "ghost-like extruded, closed loop (bench sim)")] = args.frames
    one, one_cpu = measure(cases, frames)
    # batched totals (extruded)
    bcases, bframes = {}, {}
    for tag, (pkg, kern) in pkgs.items():
        for b in args.batches:
            bcases[(tag, b)] = _plant_case(pkg, "extruded", b, kern)
            bframes[(tag, b)] = max(200, args.batch_frames // b)
    bat, bat_cpu = measure(bcases, bframes)
    bat = {k: v * k[1] for k, v in bat.items()}  # total system-frames per second
    bat_cpu = {k: v * k[1] for k, v in bat_cpu.items()}

    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(
        f"date {time.strftime('%Y-%m-%d %H:%M')}, commit {_commit()}, {platform.machine()}, "
        f"{os.cpu_count()} CPUs, load {load:.1f}, torch {torch.__version__}, 1 thread"
        + (f", pinned to core {args.pin}" if args.pin is not None else "")
    )
    tags = list(pkgs)
    two = len(tags) == 2
    ratio_name = f"{tags[1]} / {tags[0]}" if two else ""

    def table(title, keys, wall, cpu, label):
        head = " | ".join(f"{t} {label} (CPU)" for t in tags) + (f" | {ratio_name} (CPU)" if two else "")
        print(f"\n| {title} | {head} |\n|---|" + "---|" * (len(tags) + two))
        for key in keys:
            vals = [f"{wall[(t, key)]:.0f} ({cpu[(t, key)]:.0f})" for t in tags]
            ratio = (
                (
                    f" | {wall[(tags[1], key)] / wall[(tags[0], key)]:.2f} "
                    f"({cpu[(tags[1], key)] / cpu[(tags[0], key)]:.2f})"
                )
                if two
                else ""
            )
            print(f"| {key} | " + " | ".join(vals) + ratio + " |")

    table("case (batch 1)", list(dict.fromkeys(name for _, name in one)), one, one_cpu, "frames/s")
    table("batch (extruded)", args.batches, bat, bat_cpu, "total frames/s")
    out = {
        "date": time.strftime("%Y-%m-%d"),
        "commit": _commit(),
        "load": load,
        "pin": args.pin,
        "one": [{"pkg": t, "case": n, "fps": v, "cpu_fps": one_cpu[(t, n)]} for (t, n), v in one.items()],
        "batch": [
            {"pkg": t, "batch": b, "total_fps": v, "cpu_total_fps": bat_cpu[(t, b)]} for (t, b), v in bat.items()
        ],
    }
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
