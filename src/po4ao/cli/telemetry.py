"""``po4ao telemetry info|export``: read a run's frame-level telemetry (``po4ao run --telemetry``)."""

from __future__ import annotations

import sys

from . import emit_json

__all__ = ["add_parser"]


def _mb(n: int) -> str:
    return f"{n / 1e6:.1f} MB"


def cmd_info(args) -> int:
    from ..telemetry.export import telemetry_info

    d = telemetry_info(args.run_dir)
    print(
        f"{d['path']}: {d['episodes']} episodes, {d['frames']} frames, {_mb(d['bytes'])}"
        f" ({d['superseded']} superseded, {d['evicted']} evicted, {d['incomplete']} incomplete, "
        f"{d['dropped_chunks']} chunks / {d['dropped_frames']} frames dropped)",
        file=sys.stderr,
    )
    for k, p in sorted(d["phases"].items()):
        print(f"  {k:<22} episodes {p['first']}..{p['last']} ({p['episodes']}), {p['frames']} frames", file=sys.stderr)
    print(f"  fields: {', '.join(d['fields'])}", file=sys.stderr)
    if args.json:
        emit_json(d)
    return 0


def cmd_export(args) -> int:
    from ..telemetry.export import export

    d = export(args.run_dir, args.format, args.out, episodes=args.episodes, phase=args.phase, stream=args.stream)
    print(
        f"{d['out']}: {d['format']}, episodes {d['first_episode']}..{d['last_episode']} ({d['episodes']}), "
        f"{d['frames']} frames, {_mb(d['bytes'])}",
        file=sys.stderr,
    )
    if args.json:
        emit_json(d)
    return 0


def add_parser(sub, bench) -> None:
    """Register ``telemetry info`` and ``telemetry export``."""
    from ..telemetry.export import FORMATS

    p = sub.add_parser("telemetry", help="a run's frame-level telemetry (po4ao run --telemetry): info, export")
    tsub = p.add_subparsers(dest="telemetry_cmd", required=True)
    i = tsub.add_parser("info", help="episodes, frames and bytes of a run's telemetry")
    i.add_argument("run_dir", metavar="RUN_DIR")
    i.add_argument("--json", action="store_true")
    i.set_defaults(func=cmd_info)
    e = tsub.add_parser("export", help="telemetry as an AOT FITS file (aotpy), npz or plain FITS arrays")
    e.add_argument("run_dir", metavar="RUN_DIR")
    e.add_argument(
        "--format",
        required=True,
        choices=list(FORMATS),
        help="aot: ESO's Adaptive Optics Telemetry standard (read back with aotpy); npz: arrays + meta "
        "json; fits: one HDU per field",
    )
    e.add_argument("--out", required=True, metavar="FILE")
    e.add_argument(
        "--episodes", default=None, metavar="A:B", help="episodes A..B-1 (A:, :B, or one number; default all)"
    )
    e.add_argument("--phase", default=None, help="only this phase (warmup, po4ao, integrator)")
    e.add_argument(
        "--stream",
        default="main",
        choices=["main", "reference", "bridge", "eval", "handover", "gain_scan"],
        help="PO4AO's episodes (main, the default), the integrator reference's, the integrator's holding a "
        "bench's loop between episodes (bridge), the held-out evaluation's (eval: integrator and frozen "
        "policy per seed), the integrator's hand-over before each of those (handover), or a bench's gain "
        "scan (gain_scan: one episode per gain)",
    )
    e.add_argument("--json", action="store_true")
    e.set_defaults(func=cmd_export)
