"""``po4ao linear``: the linear predictive controller and the modal-gain integrator vs the best-gain integrator."""

from __future__ import annotations

import sys

from . import (
    add_scenario_args,
    check_backend_arg,
    emit_json,
    frames0_int,
    frames_int,
    nonneg_float,
    nonneg_int,
    pitch_float,
    pos_float,
    pos_int,
    progress_bar,
    scenario_from_args,
    seed_int,
)
from .integrator import leak_float

__all__ = ["add_parser"]


def cmd_linear(args) -> int:
    from ..backends import parse_backend_args
    from ..control.linear import DEFAULT_RIDGE
    from ..jobs.linear import LinearSpec, run_linear

    scenario = scenario_from_args(args)
    check_backend_arg(args.backend, scenario)  # an unknown or uninstalled backend: bad input, before any work
    options = parse_backend_args(args.backend_args)
    spec = LinearSpec(
        scenario=scenario,
        backend=args.backend,
        history=args.history,
        train_frames=args.train_frames,
        train_seeds=tuple(args.train_seeds),
        tune_seed=args.tune_seed,
        eval_seed=args.seed if args.eval_seed is None else args.eval_seed,
        frames=args.frames,
        scan_frames=args.scan_frames,
        leak=args.leak,
        noise_sigma=args.noise,
        delay=args.delay,
        ridge=tuple(args.ridge) if args.ridge else DEFAULT_RIDGE,
        modal=not args.no_modal,
        local_radius=args.local_radius,
        device=args.device,
        bench=args.bench,
        backend_options=options,
        mimo=not args.no_mimo,
        misregistration=tuple(args.misregistration or ()),
        refit_frames=args.refit_frames,
    )
    out = run_linear(
        spec, log=lambda s: print(s, file=sys.stderr), progress=lambda total, desc: progress_bar(total, desc)
    )

    def f(key, fmt):
        return "n/a" if out.get(key) is None else format(out[key], fmt)

    print(
        f"{out['scenario']}: delay {out['delay_frames']} frames, held-out seed {out['eval_seed']}: "
        f"integrator (g {out['integrator_gain']:.2f}) / linear = {f('ratio', '.2f')} in <|o|^2>, "
        f"{f('rms_ratio', '.2f')} in residual variance ({f('integrator_rms_nm', '.1f')} -> "
        f"{f('linear_rms_nm', '.1f')} nm); modal integrator {f('modal_ratio', '.2f')}; fit {f('fit_s', '.1f')} s"
        + (f"; local {f('local_ratio', '.2f')}" if "local_ratio" in out else ""),
        file=sys.stderr,
    )
    if args.json:
        emit_json(out)
    return 0


def add_parser(sub, bench) -> None:
    """Register ``linear`` on ``sub``."""
    p = sub.add_parser(
        "linear",
        help="data-driven linear predictive control and the modal-gain integrator "
        "vs the best-gain integrator, on a held-out seed",
    )
    add_scenario_args(p)
    p.add_argument("--history", type=pos_int, default=24, help="past POL frames per prediction (default 24)")
    p.add_argument(
        "--train-frames",
        type=frames_int,
        default=25000,
        help="telemetry frames in all, split over the training seeds (default 25000)",
    )
    p.add_argument(
        "--train-seeds",
        type=seed_int,
        nargs="+",
        default=[1, 2, 3, 4],
        metavar="SEED",
        help="turbulence seeds of the telemetry; the last one holds out the ridge choice (default 1 2 3 4)",
    )
    p.add_argument("--tune-seed", type=seed_int, default=5, help="seed of the integrator gain scan (default 5)")
    p.add_argument("--eval-seed", type=seed_int, default=None, help="held-out seed of the comparison (default: --seed)")
    p.add_argument(
        "--frames", type=frames_int, default=5000, help="frames per controller on the eval seed (default 5000)"
    )
    p.add_argument("--scan-frames", type=frames_int, default=1000, help="frames per gain in the scan (default 1000)")
    p.add_argument("--leak", type=leak_float, default=0.99, help="loop leak l in v_t = l v_(t-1) + a_t (default 0.99)")
    p.add_argument(
        "--noise",
        type=nonneg_float,
        default=0.005,
        help="modal noise of the telemetry integrator, RMS per actuator (default 0.005)",
    )
    p.add_argument("--delay", type=pos_int, default=None, help="total delay in frames (default: measured by a poke)")
    p.add_argument(
        "--ridge",
        type=pos_float,
        nargs="+",
        default=None,
        metavar="LAMBDA",
        help="relative ridge grid, chosen per mode on held-out frames (default 1e-5 1e-4 1e-3 1e-2 1e-1)",
    )
    p.add_argument("--no-modal", action="store_true", help="skip the modal-gain integrator")
    p.add_argument(
        "--local-radius",
        type=nonneg_int,
        default=None,
        metavar="R",
        help="also fit and run the spatially-local predictor (one shared filter over a (2R+1)^2 "
        "neighbourhood of actuators)",
    )
    p.add_argument(
        "--no-mimo",
        action="store_true",
        help="skip the full MIMO predictor (with --local-radius: the local one only, e.g. with too "
        "few telemetry frames for the MIMO fit)",
    )
    p.add_argument(
        "--misregistration",
        type=pitch_float,
        nargs="+",
        default=None,
        metavar="PITCH",
        help="also evaluate every controller with the DM shifted along x by these fractions of "
        "the actuator pitch, calibrated, tuned and fitted centred (e.g. 0.1333 0.2667 0.4: "
        "40, 80, 120 µm of GHOST's 300 µm pitch)",
    )
    p.add_argument(
        "--refit-frames",
        type=frames0_int,
        default=0,
        metavar="N",
        help="with --misregistration and --local-radius: also re-fit the local predictor at each "
        "shift on N frames of integrator telemetry taken there (default 0: no re-fit)",
    )
    p.set_defaults(func=cmd_linear)
