"""``po4ao integrator`` and ``po4ao bench sim``."""

from __future__ import annotations

import math
import sys
import time

from . import (
    add_scenario_args,
    check_backend_arg,
    emit_json,
    frames_int,
    nonneg_float,
    pos_int,
    progress_bar,
    scenario_from_args,
)

__all__ = ["add_parser", "DEFAULT_GAIN"]

DEFAULT_GAIN = 0.4
"""Gain of ``po4ao integrator`` without ``--gain`` or ``--tune-gain``."""


def leak_float(text: str) -> float:
    import argparse

    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not 0 < v <= 1:
        raise argparse.ArgumentTypeError(f"{text!r}: the leak must be in (0, 1]")
    return v


def tune_gain(
    scenario, backend: str, frames: int, seed: int, device="cpu", leak: float = 0.99, bench=None, options=None
):
    """Best-gain integrator for ``scenario`` (batched when the backend allows)."""
    from ..backends import make_plant
    from ..jobs.gain_scan import gain_scan

    def make(b):
        return make_plant(
            scenario,
            backend,
            batch=b if backend == "embedded" else 1,
            device=device,
            identical_batch=True,
            bench=bench,
            options=options,
        )

    scan = gain_scan(make, frames=frames, seed=seed, leak=leak)
    if not math.isfinite(min(scan.residual_var)):
        raise RuntimeError(
            f"gain scan on {scenario.name}: no gain of {scan.gains[0]:g}..{scan.gains[-1]:g} closes the "
            "loop (every one diverged or left the residual >= 90% of open loop)"
        )
    return scan


# ----------------------------------------------------------------------------- integrator
def cmd_integrator(args) -> int:
    from ..backends import BACKENDS, make_plant, parse_backend_args
    from ..control.integrator import IntegratorController
    from ..loop import ControlLoop

    sc = scenario_from_args(args)
    check_backend_arg(args.backend, sc)
    options = parse_backend_args(args.backend_args)
    t0 = time.perf_counter()
    scan = None
    if args.tune_gain:
        scan = tune_gain(sc, args.backend, args.scan_frames, args.seed, args.device, args.leak, args.bench, options)
        gain = scan.best_gain
        print(
            f"gain scan: best gain {gain:.2f} over {len(scan.gains)} gains x {args.scan_frames} frames", file=sys.stderr
        )
    else:
        gain = args.gain
    plant = make_plant(sc, args.backend, batch=1, device=args.device, bench=args.bench, options=options)
    loop = ControlLoop(plant, leak=args.leak)
    loop.reset(args.seed)
    bar = progress_bar(args.frames, "integrator")
    res = loop.run(IntegratorController(gain), args.frames, progress=bar)
    if bar is not None:
        bar.close()
    s = res.summary()
    from ..jobs.gain_scan import loop_closed

    closed = bool(loop_closed(res)[0])
    builtin = args.backend in BACKENDS  # a plugin plant has its own name and delay, not the scenario's
    name = sc.name if builtin else args.backend
    delay = sc.loop.total_delay if builtin else getattr(plant, "total_delay", None)
    out = {
        "scenario": name,
        "backend": args.backend,
        "frames": args.frames,
        "gain": gain,
        "leak": args.leak,
        "total_delay_frames": delay,
        "seed": args.seed,
        "residual_var": s["residual_var"],
        "residual_rms_nm": s.get("residual_rms_nm"),
        "open_loop_rms_nm": s.get("open_loop_rms_nm"),
        "strehl": s.get("strehl"),
        "loop_closed": closed,
        "science_wavelength_nm": sc.science.wavelength_nm,
        "loop_frames_per_s": args.frames / res.wall_s,
        "wall_s": time.perf_counter() - t0,
    }
    if scan is not None:
        out["gain_scan"] = {"gains": scan.gains, "residual_var": scan.residual_var}

    def f(key, fmt):
        return "n/a" if out.get(key) is None else format(out[key], fmt)

    print(
        f"{name}: gain {gain:.2f}, delay {delay} frames, residual "
        f"{f('residual_rms_nm', '.1f')} nm RMS (open loop {f('open_loop_rms_nm', '.1f')} nm), "
        f"Strehl {f('strehl', '.3f')} at {sc.science.wavelength_nm:.0f} nm, <|o|^2> {out['residual_var']:.4g}",
        file=sys.stderr,
    )
    if not closed:
        print(
            f"po4ao: warning: the loop did not close with gain {gain:g} (diverged or residual >= 90% of open "
            "loop): this run is no baseline",
            file=sys.stderr,
        )
    if args.json:
        emit_json(out)
    return 0


# ------------------------------------------------------------------------------ bench sim
def cmd_bench_sim(args) -> int:
    from ..backends import parse_backend_args
    from ..jobs.bench_sim import bench_sim

    sc = scenario_from_args(args)
    check_backend_arg(args.backend, sc)
    out = bench_sim(
        sc,
        batch=args.batch,
        frames=args.frames,
        device=args.device,
        backend=args.backend,
        options=parse_backend_args(args.backend_args),
    )
    for k, v in out.items():
        print(f"{k:>24}: {v}", file=sys.stderr)
    if args.json:
        emit_json(out)
    return 0


def add_parser(sub, bench) -> None:
    """Register ``integrator`` on ``sub`` and ``sim`` on the ``bench`` sub-parsers."""
    p = sub.add_parser("integrator", help="run the leaky integrator on a scenario")
    add_scenario_args(p)
    p.add_argument("--frames", type=frames_int, default=3000, help="closed-loop frames (default 3000)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--gain", type=nonneg_float, default=DEFAULT_GAIN, help=f"integrator gain (default {DEFAULT_GAIN})")
    g.add_argument("--tune-gain", action="store_true", help="scan gains and use the best one")
    p.add_argument("--scan-frames", type=frames_int, default=1000, help="frames per gain in the scan (default 1000)")
    p.add_argument(
        "--leak", type=leak_float, default=0.99, help="integrator leak l in v_t = l v_(t-1) + g o_t (default 0.99)"
    )
    p.set_defaults(func=cmd_integrator)

    bs = bench.add_parser("sim", help="simulator frames per second, one system and batched")
    add_scenario_args(bs)
    bs.add_argument("--batch", type=pos_int, default=8, help="systems in the batched measurement (default 8)")
    bs.add_argument("--frames", type=frames_int, default=2000, help="frames per measurement (default 2000)")
    bs.set_defaults(func=cmd_bench_sim)
