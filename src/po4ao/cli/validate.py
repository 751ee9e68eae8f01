"""``po4ao validate-sim``."""

from __future__ import annotations

import sys

from . import emit_json, frames_int, seed32_int

__all__ = ["add_parser"]


def cmd_validate_sim(args) -> int:
    import importlib.util

    from ..jobs.validate import validate_sim

    if importlib.util.find_spec("OOPAO") is None:
        print(
            "po4ao: error: validate-sim needs OOPAO, which is not installed: pip install 'po4ao[oopao]'",
            file=sys.stderr,
        )
        return 2  # an uninstalled backend is bad input, as for --backend oopao
    from ..backends.oopao import import_oopao

    import_oopao()  # silent first import (OOPAO prints a banner)
    scenario = args.scenario or ("tiny" if args.reduced else "ghost-like")
    out = validate_sim(
        scenario,
        reduced=args.reduced,
        frames=args.frames,
        scan_frames=args.scan_frames,
        wfs=args.wfs,
        seed=args.seed,
        overrides=args.overrides,
        cases=args.cases,
    )
    if args.json:
        emit_json(out)
    return 0


def add_parser(sub, bench) -> None:
    """Register ``validate-sim`` on the top-level sub-parsers (``bench`` is unused)."""
    p = sub.add_parser("validate-sim", help="cross-validate the embedded simulator against OOPAO")
    p.add_argument("--scenario", default=None, help="scenario preset (default: ghost-like; tiny with --reduced)")
    p.add_argument("--reduced", action="store_true", help="small case set on a small scenario (CI)")
    p.add_argument(
        "--frames",
        type=frames_int,
        default=None,
        help="closed-loop frames with the best gain (default 500; 600 reduced)",
    )
    p.add_argument(
        "--scan-frames", type=frames_int, default=None, help="frames per gain of the scans (default 150; 200 reduced)"
    )
    p.add_argument("--wfs", choices=["both", "sh", "pyramid"], default="both", help="OOPAO sensors to validate")
    p.add_argument(
        "--case",
        dest="cases",
        action="append",
        default=None,
        metavar="NAME",
        help="run only this case (repeatable; see po4ao.jobs.validate.CASES)",
    )
    p.add_argument("--seed", type=seed32_int, default=0, help="random seed (0..2**32-1: OOPAO seeds numpy)")
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="extra scenario override applied to every case (repeatable)",
    )
    p.add_argument("--json", action="store_true", help="print a JSON summary as the last stdout line")
    p.set_defaults(func=cmd_validate_sim)
