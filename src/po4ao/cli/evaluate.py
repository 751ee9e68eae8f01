"""``po4ao evaluate``: a trained policy on held-out seeds, frozen or still learning."""

from __future__ import annotations

import sys

from . import emit_json, frames0_int, frames_int, nonneg_int, pitch_float, pos_int, seed_int

__all__ = ["add_parser"]


def cmd_evaluate(args) -> int:
    from ..jobs.evaluate import evaluate

    out = evaluate(
        args.run_dir,
        args.seeds,
        frames=args.frames,
        block=args.block,
        train=args.train,
        log=lambda m: print(m, file=sys.stderr),
        handover=args.handover,
        misregistration=args.misregistration,
        guard=args.guard,
    )

    def f(v, fmt=".3g"):
        return "n/a" if v is None else format(v, fmt)

    print(
        f"{out['mode']} policy of {out['run_dir']} on seeds {out['seeds']} ({out['frames']} frames each"
        f"{', after ' + str(out['handover']) + ' integrator frames' if out['handover'] else ''}): "
        f"ratio {f(out['ratio_mean'])} ± {f(out['ratio_std'])}, worst {out['block']}-frame block "
        f"{f(out['min_block_ratio_mean'])}, true-residual ratio {f(out['rms_ratio_mean'])}",
        file=sys.stderr,
    )
    print(f"result: {out['result_file']}", file=sys.stderr)
    if args.json:
        emit_json(out)
    return 0


def add_parser(sub, bench) -> None:
    """Register ``evaluate``."""
    p = sub.add_parser(
        "evaluate",
        help="a run's policy vs its best-gain integrator on held-out seeds, per block",
        description="Each evaluation writes its own result file in the run directory, named by what "
        "was evaluated (evaluate-MODE-seedsS-Nf[-handoverH][-shiftX][-K].json); the run "
        "directory is locked while it runs.",
    )
    p.add_argument("run_dir", help="run directory (config.toml + checkpoint.pt)")
    p.add_argument(
        "--seeds",
        type=seed_int,
        nargs="+",
        default=[1000, 1001, 1002],
        help="turbulence/noise seeds, not the training seed (default 1000 1001 1002)",
    )
    p.add_argument("--frames", type=frames_int, default=10000, help="frames per seed (default 10000)")
    p.add_argument("--block", type=pos_int, default=500, help="frames per reported block (default 500)")
    p.add_argument(
        "--handover",
        type=frames0_int,
        default=0,
        metavar="N",
        help="close the loop with the integrator for N frames, then hand it to the policy; "
        "only the frames after it are scored, for both controllers (default 0: both "
        "start from a flat DM)",
    )
    p.add_argument(
        "--misregistration",
        type=pitch_float,
        default=0.0,
        metavar="PITCH",
        help="shift the DM along x by this fraction of the actuator pitch after calibration, for "
        "both controllers (a DM that drifted after training; default 0)",
    )
    p.add_argument(
        "--guard",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="a guard setting for this evaluation only (realtime.guard*, realtime.path_guard*), e.g. "
        "realtime.guard_min_gain=1.1; repeatable, recorded in the result",
    )
    p.add_argument("--train", action="store_true", help="keep learning from the checkpoint (default: frozen)")
    p.add_argument("--threads", type=nonneg_int, default=1, help="torch CPU threads (default 1; 0 = torch default)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_evaluate)
