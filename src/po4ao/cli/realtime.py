"""``po4ao bench latency`` and ``po4ao export-onnx``."""

from __future__ import annotations

import sys

from . import ConfigError, device_arg, emit_json, frames_int, nonneg_float, nonneg_int, pos_int

__all__ = ["add_parser"]


def cmd_bench_latency(args) -> int:
    import torch

    from ..jobs.bench_latency import HISTORIES, bench_latency, format_table

    if args.threads:
        torch.set_num_threads(args.threads)
    if args.backend == "rtc":
        return _bench_latency_rtc(args)
    if args.bench or args.port or args.markdown or args.spin_us or args.overrides:
        raise ConfigError("--backend", "--bench, --port, --set, --spin-us and --markdown need --backend rtc")
    hist = args.history or list(HISTORIES)
    out = bench_latency(
        device=args.device,
        frames=args.frames,
        histories=hist,
        filters=args.filters,
        compile=args.compile,
        train_steps=args.train_steps,
        train_device=args.train_device,
        integrator=not args.no_integrator,
        log=lambda m: print(m, file=sys.stderr),
    )
    print(format_table(out), file=sys.stderr)
    if args.json:
        emit_json(out)
    return 0


def _bench_latency_rtc(args) -> int:
    from pathlib import Path

    from ..jobs.bench_latency import bench_latency_rtc, format_rtc_markdown

    if args.device != "cpu":
        raise ConfigError("--device", f"{args.device}: the latency through shared memory is measured on the CPU")
    if args.bench is not None and not Path(args.bench).is_file():
        raise ConfigError("--bench", f"{args.bench}: no such bench file")
    out = bench_latency_rtc(
        bench=args.bench,
        scenario=args.scenario,
        overrides=args.overrides,
        port=args.port or "isio",
        frames=args.frames,
        histories=args.history or [4, 16, 32],
        filters=args.filters,
        compile=args.compile,
        integrator=not args.no_integrator,
        spin_us=args.spin_us,
        log=lambda m: print(m, file=sys.stderr),
    )
    md = format_rtc_markdown(out)
    print(md)  # stdout: the table (benchmarks/run_all.py keeps it); the JSON line, if asked, comes last
    if args.markdown:
        Path(args.markdown).write_text(md + "\n")
    if args.json:
        emit_json(out)
    return 0


def cmd_export_onnx(args) -> int:
    from ..jobs.export import export_onnx

    path, info = export_onnx(args.run_dir, args.out)
    print(
        f"wrote {path} (input state (batch, {info['channels']}, {info['grid'][0]}, {info['grid'][1]}) "
        f"-> action (batch, {info['grid'][0]}, {info['grid'][1]}))",
        file=sys.stderr,
    )
    if args.json:
        emit_json(info)
    return 0


def add_parser(sub, bench) -> None:
    """Register ``export-onnx`` on ``sub`` and ``latency`` on the ``bench`` sub-parsers."""
    b = bench.add_parser("latency", help="control-loop latency table (paper Tables 3-4): integrator and k=4..128")
    b.add_argument("--device", default="cpu", type=device_arg, help="inference device (cpu, cuda:0, ...)")
    b.add_argument(
        "--train-device",
        default=None,
        type=device_arg,
        help="training device for the training-time column (default --device)",
    )
    b.add_argument("--frames", type=frames_int, default=10000, help="timed frames per row (default 10000)")
    b.add_argument(
        "--history", type=pos_int, action="append", default=None, help="history length(s) k (default 4..128)"
    )
    b.add_argument("--filters", type=pos_int, default=64, help="filters per layer (default 64)")
    b.add_argument("--compile", default="none", choices=["none", "script", "compile"], help="inference path")
    b.add_argument(
        "--train-steps",
        type=nonneg_int,
        default=1,
        help="timed gradient steps of each kind for the training column (0 skips it; default 1)",
    )
    b.add_argument("--no-integrator", action="store_true", help="skip the integrator row")
    b.add_argument("--threads", type=nonneg_int, default=1, help="torch CPU threads (default 1; 0 = torch default)")
    b.add_argument(
        "--backend",
        default="inprocess",
        choices=["inprocess", "rtc"],
        help="inprocess (default): the loop with an instant stub plant; rtc: through shared memory "
        "against po4ao bench-emulator (or --bench), beside the in-process rows",
    )
    b.add_argument(
        "--bench",
        default=None,
        metavar="FILE",
        help="--backend rtc: bench file of a running RTC (default: start an emulator)",
    )
    b.add_argument(
        "--scenario", default="ghost-like", help="--backend rtc: the emulator's scenario (default ghost-like)"
    )
    b.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="--backend rtc: scenario override for the emulator",
    )
    b.add_argument("--port", default=None, choices=["isio", "dao"], help="--backend rtc: stream format (default isio)")
    b.add_argument(
        "--spin-us",
        type=nonneg_float,
        default=0.0,
        help="--backend rtc: busy-poll before sleeping on a semaphore, both sides (default 0)",
    )
    b.add_argument("--markdown", default=None, metavar="FILE", help="--backend rtc: also write the table there")
    b.add_argument("--json", action="store_true")
    b.set_defaults(func=cmd_bench_latency)

    e = sub.add_parser("export-onnx", help="write a run's policy (with its modal filter) as ONNX")
    e.add_argument("run_dir", help="run directory (config.toml + checkpoint.pt)")
    e.add_argument("--out", default=None, help="output file (default RUN_DIR/policy.onnx)")
    e.add_argument("--json", action="store_true")
    e.set_defaults(func=cmd_export_onnx)
