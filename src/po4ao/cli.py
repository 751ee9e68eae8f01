"""``po4ao`` command line.

Each group of sub-commands lives in a module with ``add_parser(sub, bench)`` (the
top-level and the ``bench`` sub-parsers); each parser sets
``func(args) -> int``.  With ``--json`` the last line on stdout is one JSON object;
progress bars and logs go to stderr.
"""

from __future__ import annotations

import argparse
import importlib
import json
import math
import sys
import time

from .config import ConfigError

__all__ = ["main", "emit_json", "progress_bar", "scenario_from_args", "add_scenario_args"]

COMMAND_MODULES = (
    "po4ao.cli",  # integrator, bench sim
    "po4ao.learning.cli",  # run, bench train
    "po4ao.validate",  # validate-sim
    "po4ao.realtime.cli",  # bench latency, export-onnx
)


def emit_json(obj: dict) -> None:
    """Print ``obj`` as the last stdout line (non-finite floats become null)."""

    def clean(v):
        if isinstance(v, float) and not math.isfinite(v):
            return None
        if isinstance(v, dict):
            return {k: clean(x) for k, x in v.items()}
        if isinstance(v, (list, tuple)):
            return [clean(x) for x in v]
        return v

    sys.stdout.write(json.dumps(clean(obj)) + "\n")
    sys.stdout.flush()


def progress_bar(total: int, desc: str, enabled: bool = True):
    """A tqdm bar on stderr (shown on terminals only), or None."""
    if not enabled:
        return None
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit="frame", file=sys.stderr, disable=None, leave=False)


def add_scenario_args(p: argparse.ArgumentParser, backend: bool = True) -> None:
    """Arguments shared by every command that builds a plant."""
    p.add_argument("--scenario", default="ghost-like", help="scenario preset (default: ghost-like)")
    p.add_argument("--extra-delay", type=int, default=None, help="extra loop delay in frames (unknown to the controller)")
    p.add_argument("--seed", type=int, default=0, help="random seed (turbulence, noise, networks)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a scenario field, e.g. --set atmosphere.wind_scale=0.5 (repeatable)")
    if backend:
        p.add_argument("--backend", default="embedded", choices=["embedded", "oopao"], help="plant backend")
    p.add_argument("--device", default="cpu", help="torch device of the simulator and controller")
    p.add_argument("--threads", type=int, default=1,
                   help="torch CPU threads (default 1: the loop's tensors are small, and a thread pool "
                        "competing with other processes for the cores slows it down by orders of magnitude; 0 = torch default)")
    p.add_argument("--json", action="store_true", help="print a JSON summary as the last stdout line")


def scenario_from_args(args):
    """Scenario preset + ``--set`` overrides + ``--extra-delay``."""
    from .sim.scenarios import get_scenario

    overrides = list(getattr(args, "overrides", []) or [])
    if getattr(args, "extra_delay", None) is not None:
        overrides.append(f"loop.extra_delay_frames={args.extra_delay}")
    return get_scenario(args.scenario, overrides)


def tune_gain(scenario, backend: str, frames: int, seed: int, device="cpu", quiet: bool = False):
    """Best-gain integrator for ``scenario`` (batched when the backend allows)."""
    from .backends import make_plant
    from .control.integrator import gain_scan

    def make(b):
        return make_plant(scenario, backend, batch=b if backend == "embedded" else 1, device=device,
                          identical_batch=True)

    return gain_scan(make, frames=frames, seed=seed, leak=scenario.control.leak)


# ----------------------------------------------------------------------------- integrator
def cmd_integrator(args) -> int:
    from .backends import make_plant
    from .control.integrator import IntegratorController
    from .loop import ControlLoop

    sc = scenario_from_args(args)
    t0 = time.perf_counter()
    scan = None
    if args.tune_gain:
        scan = tune_gain(sc, args.backend, args.scan_frames, args.seed, args.device)
        gain = scan.best_gain
        print(f"gain scan: best gain {gain:.2f} over {len(scan.gains)} gains x {args.scan_frames} frames",
              file=sys.stderr)
    else:
        gain = sc.control.gain if args.gain is None else args.gain
    plant = make_plant(sc, args.backend, batch=1, device=args.device)
    loop = ControlLoop(plant, leak=sc.control.leak)
    loop.reset(args.seed)
    bar = progress_bar(args.frames, "integrator")
    res = loop.run(IntegratorController(gain), args.frames, progress=bar)
    if bar is not None:
        bar.close()
    s = res.summary()
    out = {
        "scenario": sc.name, "backend": args.backend, "frames": args.frames, "gain": gain,
        "total_delay_frames": sc.loop.total_delay, "seed": args.seed,
        "residual_var": s["residual_var"], "residual_rms_nm": s.get("residual_rms_nm"),
        "open_loop_rms_nm": s.get("open_loop_rms_nm"), "strehl": s.get("strehl"),
        "science_wavelength_nm": sc.science.wavelength_nm,
        "loop_frames_per_s": args.frames / res.wall_s, "wall_s": time.perf_counter() - t0,
    }
    if scan is not None:
        out["gain_scan"] = {"gains": scan.gains, "residual_var": scan.residual_var}
    print(f"{sc.name}: gain {gain:.2f}, delay {sc.loop.total_delay} frames, residual "
          f"{out['residual_rms_nm']:.1f} nm RMS (open loop {out['open_loop_rms_nm']:.1f} nm), "
          f"Strehl {out['strehl']:.3f} at {sc.science.wavelength_nm:.0f} nm, <|o|^2> {out['residual_var']:.4g}",
          file=sys.stderr)
    if args.json:
        emit_json(out)
    return 0


# ------------------------------------------------------------------------------ bench sim
def cmd_bench_sim(args) -> int:
    from .bench import bench_sim

    sc = scenario_from_args(args)
    out = bench_sim(sc, batch=args.batch, frames=args.frames, device=args.device, backend=args.backend)
    for k, v in out.items():
        print(f"{k:>24}: {v}", file=sys.stderr)
    if args.json:
        emit_json(out)
    return 0


def add_parser(sub, bench) -> None:
    """Register ``integrator`` on ``sub`` and ``sim`` on the ``bench`` sub-parsers."""
    p = sub.add_parser("integrator", help="run the leaky integrator on a scenario")
    add_scenario_args(p)
    p.add_argument("--frames", type=int, default=3000, help="closed-loop frames (default 3000)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--gain", type=float, default=None, help="integrator gain (default: the scenario's)")
    g.add_argument("--tune-gain", action="store_true", help="scan gains and use the best one")
    p.add_argument("--scan-frames", type=int, default=1000, help="frames per gain in the scan (default 1000)")
    p.set_defaults(func=cmd_integrator)

    bs = bench.add_parser("sim", help="simulator frames per second, one system and batched")
    add_scenario_args(bs)
    bs.add_argument("--batch", type=int, default=8, help="systems in the batched measurement (default 8)")
    bs.add_argument("--frames", type=int, default=2000, help="frames per measurement (default 2000)")
    bs.set_defaults(func=cmd_bench_sim)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="po4ao", description="Policy Optimization for Adaptive Optics")
    sub = parser.add_subparsers(dest="command", required=True)
    bench = sub.add_parser("bench", help="benchmarks (sim, train, latency)").add_subparsers(dest="bench", required=True)
    for name in COMMAND_MODULES:
        importlib.import_module(name).add_parser(sub, bench)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if getattr(args, "threads", 0):
        import torch

        torch.set_num_threads(args.threads)
    try:
        return int(args.func(args) or 0)
    except ConfigError as e:
        print(f"po4ao: configuration error: {e}", file=sys.stderr)
        return 2
    except (FileNotFoundError, ValueError, RuntimeError) as e:
        print(f"po4ao: error: {e}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
