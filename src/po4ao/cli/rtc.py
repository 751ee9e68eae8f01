"""``po4ao bench-emulator``, ``po4ao rtc selftest`` and ``po4ao rtc check``.

Parsing and printing only: the emulator is :func:`po4ao.rtc.emulator.run_emulator`, the
selftest :func:`po4ao.jobs.rtc_selftest.selftest` (``po4ao bench latency --backend rtc``
is wired in :mod:`po4ao.cli.realtime`).
"""

from __future__ import annotations

import signal
import sys
import time

from . import (
    ConfigError,
    add_scenario_args,
    emit_json,
    frames_int,
    nonneg_float,
    nonneg_int,
    pos_float,
    pos_int,
    scenario_from_args,
    seed_int,
)

__all__ = ["add_parser"]


# ------------------------------------------------------------------------------ bench-emulator
def _check_bench_file(path: str) -> None:
    """``--bench FILE`` must be a readable UTF-8 file (the bench loader then names the keys)."""
    from pathlib import Path

    p = Path(path)
    if not p.exists():
        raise ConfigError("--bench", f"{p}: no such bench file")
    if not p.is_file():
        raise ConfigError("--bench", f"{p}: is a directory, not a bench file")
    try:
        p.read_text()
    except UnicodeDecodeError as e:
        raise ConfigError("--bench", f"{p}: not UTF-8 text ({e})") from None


def _stream_prefix(text: str) -> str:
    import argparse
    import re

    if not re.fullmatch(r"[A-Za-z0-9_.-]+", text or ""):
        raise argparse.ArgumentTypeError(f"{text!r} is not a stream name prefix (letters, digits, '_', '.', '-')")
    return text


def cmd_bench_emulator(args) -> int:
    from ..rtc.emulator import run_emulator

    sc = scenario_from_args(args)
    if args.write_bench:
        from pathlib import Path

        blocker = next((d for d in Path(args.write_bench).absolute().parents if d.exists() and not d.is_dir()), None)
        if blocker is not None:
            raise ConfigError("--write-bench", f"{args.write_bench}: {blocker} is a file, not a directory")
    stopping = []

    def on_signal(signum, frame):
        stopping.append(signum)

    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, on_signal)
    out = run_emulator(
        sc,
        seed=args.seed,
        directory=args.dir,
        prefix=args.prefix,
        fmt=args.format,
        hz=args.hz,
        frames=args.frames,
        idle_timeout_s=args.idle_timeout,
        bench_path=args.write_bench,
        device=args.device,
        stop=lambda: bool(stopping),
        log=lambda m: print(m, file=sys.stderr),
        spin_us=args.spin_us,
        port=args.port,
    )
    print(
        f"bench-emulator: {out['frames']} frames, {out['late_frames']} late, {out['dm_dropped']} DM commands "
        f"dropped, {out['wall_s']:.2f} s",
        file=sys.stderr,
    )
    if args.json:
        emit_json(out)
    return 0


# ------------------------------------------------------------------------------ selftest
def cmd_selftest(args) -> int:
    from ..jobs.rtc_selftest import selftest

    out = selftest(
        frames=args.frames,
        scenario=args.scenario,
        overrides=args.overrides,
        seed=args.seed,
        gain=args.gain,
        fmt=args.format,
        spin_us=args.spin_us,
        port=args.port,
        log=lambda m: print(m, file=sys.stderr),
    )
    keys = ("frames", "lost", "torn", "out_of_order", "bit_identical", "overhead_p50_us", "overhead_p99_us")
    for k in keys:
        v = out[k]
        print(f"{k:>16}: {v:.1f}" if isinstance(v, float) else f"{k:>16}: {v}", file=sys.stderr)
    if args.json:
        emit_json(out)
    ok = out["bit_identical"] and out["lost"] == 0 and out["torn"] == 0 and out["out_of_order"] == 0
    return 0 if ok else 1


# ------------------------------------------------------------------------------ check
def cmd_check(args) -> int:
    import warnings

    from ..pipeline import RegistrationError
    from ..pipeline_check import check_pipeline
    from ..rtc.plant import RTCPlant

    _check_bench_file(args.bench)
    failed = None
    with RTCPlant(bench=args.bench) as plant:
        o = plant.reset(None)
        t0 = time.perf_counter()
        c0 = plant.residual.cnt0
        print(
            f"bench {args.bench}: residual {plant.residual.path} (cnt0 {c0}, {plant.residual.shape} "
            f"{plant.residual.dtype}), DM {plant.dm.path}; |o_0| = {float(o.norm()):.4g}",
            file=sys.stderr,
        )
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            try:
                rep = check_pipeline(plant, poke=args.poke, max_delay=args.max_delay, cycles=args.cycles)
            except RegistrationError as e:  # mis-oriented, shifted or deaf DM: the report still says what was seen
                failed, rep = e, e.report
        wall = time.perf_counter() - t0
        d = plant.describe()
    if failed is None:
        print(rep, file=sys.stderr)
        if rep.delay_frames is not None and plant.bench.delay_frames != rep.delay_frames:
            have = "has none" if plant.bench.delay_frames is None else f"says {plant.bench.delay_frames}"
            print(
                f"  the bench file {have}: add 'delay_frames = {rep.delay_frames}' to its [grid] section (labels, "
                "checkpoints and the warm-up's expected excess use it)",
                file=sys.stderr,
            )
    else:
        scores = ", ".join(
            f"{k} {v:+.2f}" for k, v in sorted(rep.orientation_scores.items(), key=lambda kv: -abs(kv[1]))[:4]
        )
        print(f"po4ao: plant error: {failed}", file=sys.stderr)
        print(f"  orientation: {rep.orientation} ({scores or 'no scores'})", file=sys.stderr)
    frames = d["frames"]
    print(
        f"  {frames} frames in {wall:.2f} s ({frames / wall:.0f} frames/s), dropped {d['dropped']}, "
        f"out of order {d['out_of_order']}, torn {d['torn']}",
        file=sys.stderr,
    )
    if args.json:
        out = {"report": rep.to_dict(), "streams": d, "wall_s": wall}
        if failed is not None:
            out["error"] = str(failed)
        emit_json(out)
    return 0 if failed is None else 1


def add_parser(sub, bench) -> None:
    """Register ``bench-emulator`` and ``rtc {selftest, check}`` on ``sub``."""
    e = sub.add_parser("bench-emulator", help="the embedded simulator as a bench behind ImageStreamIO (or DAO) streams")
    add_scenario_args(e, backend=False)
    e.add_argument(
        "--port",
        default="isio",
        choices=["isio", "dao"],
        help="stream format: isio (ImageStreamIO v2.00, default) or dao (daoBase)",
    )
    e.add_argument(
        "--dir", default=None, help="stream directory (default: isio $MILK_SHM_DIR, /milk/shm, /tmp; dao /tmp)"
    )
    e.add_argument(
        "--prefix", default="po4ao", type=_stream_prefix, help="stream names PREFIX_residual, PREFIX_dm, PREFIX_metrics"
    )
    e.add_argument("--format", default="vector", choices=["vector", "image"], help="residual and DM stream format")
    e.add_argument("--hz", type=pos_float, default=None, help="frame clock (default: lockstep, one frame per command)")
    e.add_argument("--frames", type=frames_int, default=None, help="stop after this many frames")
    e.add_argument(
        "--idle-timeout", type=pos_float, default=None, help="stop after this many seconds without a command"
    )
    e.add_argument("--write-bench", default=None, metavar="FILE", help="write a bench file for these streams")
    e.add_argument(
        "--spin-us",
        type=nonneg_float,
        default=0.0,
        help="busy-poll for a command this long before sleeping (and streams.spin_us of the bench file)",
    )
    e.set_defaults(func=cmd_bench_emulator)

    r = sub.add_parser("rtc", help="real-time-controller port: selftest, check").add_subparsers(
        dest="rtc", required=True
    )
    s = r.add_parser("selftest", help="integrator through an emulator process vs in-process: lost, torn, bit-identical")
    s.add_argument("--frames", type=frames_int, default=2000, help="frames (default 2000)")
    s.add_argument("--scenario", default="tiny", help="scenario of the emulator (default tiny)")
    s.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    s.add_argument("--seed", type=seed_int, default=0)
    s.add_argument("--gain", type=nonneg_float, default=0.4, help="integrator gain (default 0.4)")
    s.add_argument("--format", default="vector", choices=["vector", "image"])
    s.add_argument("--port", default="isio", choices=["isio", "dao"], help="stream format (default isio)")
    s.add_argument(
        "--spin-us", type=nonneg_float, default=0.0, help="busy-poll before sleeping, both sides (default 0)"
    )
    s.add_argument("--threads", type=nonneg_int, default=1)
    s.add_argument("--json", action="store_true")
    s.set_defaults(func=cmd_selftest)

    c = r.add_parser(
        "check",
        help="read frames from a bench, push a mode and an orientation probe: sign, delay, "
        "orientation (check_pipeline)",
    )
    c.add_argument("--bench", required=True, metavar="FILE", help="bench file (docs/rtc.md)")
    c.add_argument("--poke", type=pos_float, default=0.05, help="push amplitude, peak, normalised units (default 0.05)")
    c.add_argument("--max-delay", type=pos_int, default=10, help="longest delay searched for (frames)")
    c.add_argument("--cycles", type=pos_int, default=16, help="push-pull cycles (default 16)")
    c.add_argument("--threads", type=nonneg_int, default=1)
    c.add_argument("--json", action="store_true")
    c.set_defaults(func=cmd_check)
