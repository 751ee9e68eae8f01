"""``po4ao experiment NAME``: the paper's experiments (delay, flux, history, misregistration), one command each."""

from __future__ import annotations

import argparse
import shlex
import sys
import time
from pathlib import Path

from . import device_arg, emit_json, nonneg_int, pos_float, pos_int, seed_int

__all__ = ["add_parser"]


def _list_of(conv, what: str, name: str):
    def parse(text: str):
        items = [t for t in text.replace(",", " ").split() if t]
        if not items:
            raise argparse.ArgumentTypeError(f"{text!r} is not a list of {what}")
        out = []
        for t in items:
            try:
                out.append(conv(t))
            except (TypeError, ValueError, argparse.ArgumentTypeError):
                raise argparse.ArgumentTypeError(f"{t!r} in {text!r} is not {what}") from None
        return out

    parse.__name__ = name
    return parse


def _nonneg_float(text: str) -> float:
    import math

    v = float(text)
    if not (math.isfinite(v) and v >= 0):
        raise ValueError(text)
    return v


def _episode_range(text: str) -> tuple[int, int]:
    a, sep, b = text.partition(":")
    try:
        first, last = int(a), int(b if sep else a)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not FIRST:LAST (1-based episodes, inclusive)") from None
    if first < 1 or last < first:
        raise argparse.ArgumentTypeError(f"{text!r} is not FIRST:LAST with 1 <= FIRST <= LAST")
    return first, last


_episode_range.__name__ = "episode range"


def cmd_experiment(args) -> int:
    from ..experiments.driver import plot_only, run_experiment
    from ..experiments.protocol import ExperimentOptions
    from ..experiments.runner import RayOptions

    log = lambda m: print(m, file=sys.stderr, flush=True)
    if args.plot_only is not None:
        summary = plot_only(args.name, args.plot_only, log=log)
        what = "redrawn from the saved results"
    else:
        opts = ExperimentOptions(
            scenario=args.scenario,
            preset=args.preset,
            quick=args.quick,
            smoke=args.smoke,
            seeds=list(args.seeds),
            episodes=args.episodes,
            warmup=args.warmup,
            episode_length=args.episode_length,
            extra_delay=args.extra_delay,
            delays=args.delays,
            history=args.history,
            shifts_um=args.shifts_um,
            pitch_um=args.pitch_um,
            pretrain_episodes=args.pretrain_episodes,
            late_episodes=args.late_episodes,
            heldout_frames=args.heldout_frames,
            camera_every=args.camera_every,
            overrides=list(args.overrides),
            device=args.device,
            threads=args.threads,
        )
        ray = None
        if args.ray is not None:
            cuda = str(args.device).startswith("cuda")
            ray = RayOptions(
                address=args.ray or None,
                cpus_per_cell=args.cpus_per_cell if args.cpus_per_cell is not None else float(max(1, args.threads)),
                gpus_per_cell=args.gpus_per_cell if args.gpus_per_cell is not None else (1.0 if cuda else 0.0),
                local_cpus=None if args.jobs <= 1 else args.jobs,
            )
        elif args.cpus_per_cell is not None or args.gpus_per_cell is not None:
            from ..config import ConfigError

            raise ConfigError(
                "--cpus-per-cell" if args.cpus_per_cell is not None else "--gpus-per-cell",
                "applies with --ray only (cells on the local pool: --jobs, --threads)",
            )
        out = args.out or f"runs/experiment-{args.name}-{time.strftime('%Y%m%d-%H%M%S')}"
        command = "po4ao " + " ".join(shlex.quote(a) for a in sys.argv[1:]) if sys.argv[1:] else None
        summary = run_experiment(
            args.name,
            opts,
            out,
            jobs=args.jobs,
            overwrite=args.overwrite,
            resume=args.resume,
            command=command,
            ray=ray,
            log=log,
        )
        what = f"{summary['wall_s']:.1f} s"
    try:  # the report at the end: the paper beside ours
        md = Path(summary["table"]).read_text()
        part = md.split("## The paper beside ours", 1)[1].split("\n## ", 1)[0]
        print("\nThe paper beside ours" + part.rstrip() + "\n", file=sys.stderr)
    except (OSError, IndexError):
        pass
    figs = ", ".join(summary["figures"].values())
    print(
        f"experiment {args.name}: {len(summary['cells'])} cells, {what}; table {summary['table']}; "
        f"CSV {summary['csv']}; figures {figs or 'none'}"
        + (" (each experiment's in its directory)" if args.name == "all" else ""),
        file=sys.stderr,
    )
    if args.json:
        emit_json(summary)
    return 0


def _nonneg_float_arg(text: str) -> float:
    try:
        return _nonneg_float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number >= 0") from None


_nonneg_float_arg.__name__ = "number >= 0"


def add_parser(sub, bench) -> None:
    """Register ``experiment``."""
    from ..experiments.registry import names
    from ..learning.config import PRESETS

    EXPERIMENTS = names()

    p = sub.add_parser(
        "experiment",
        help="one of the paper's experiments: figures, table, the paper's numbers",
        description="Run one of the paper's experiments as independent cells (controller "
        "configuration x seed) and write its figures (PNG), PSFs (FITS), a results "
        "table (markdown + JSON) with the paper's statements beside ours. "
        "See docs/experiments.md.",
    )
    p.add_argument(
        "name",
        choices=(*EXPERIMENTS, "all"),
        metavar="NAME",
        help=f"one of: {', '.join(EXPERIMENTS)}, or all (every experiment and one report beside the paper's numbers)",
    )
    p.add_argument(
        "--scenario",
        default=None,
        help="scenario preset (default: delay/misregistration ghost-like, flux ghost-like-faint, "
        "history ghost-like-vibration)",
    )
    p.add_argument(
        "--preset",
        default="cpu",
        choices=list(PRESETS),
        help="PO4AO hyper-parameters: a preset of po4ao run --help (default cpu)",
    )
    p.add_argument(
        "--quick",
        action="store_true",
        help="a budget of minutes in which PO4AO leads its best-gain integrator: the quick preset (4 "
        "warm-up + 12 episodes of 300 frames), history k = 4,8,16, 1000 held-out frames",
    )
    p.add_argument(
        "--smoke",
        action="store_true",
        help="smoke budget: the quick preset cut to 100-frame episodes, 2 warm-up and a few episodes; it "
        "checks that every piece runs (on --scenario tiny well under a minute), not the method",
    )
    p.add_argument(
        "--seeds",
        type=seed_int,
        nargs="+",
        default=[0],
        metavar="SEED",
        help="training seeds, one cell per configuration and seed (default 0)",
    )
    p.add_argument(
        "--episodes",
        type=pos_int,
        default=None,
        help="PO4AO episodes after the warm-up (default: the preset's; flux 140 with the warm-up; "
        "misregistration: the whole schedule, 320)",
    )
    p.add_argument("--warmup", type=pos_int, default=None, help="warm-up episodes (default: the preset's)")
    p.add_argument("--episode-length", type=pos_int, default=None, help="frames per episode (default: the preset's)")
    p.add_argument(
        "--extra-delay",
        type=nonneg_int,
        default=None,
        help="extra loop delay in frames (flux and history: default 1, as in the paper; misregistration: 0)",
    )
    p.add_argument(
        "--delays",
        type=_list_of(nonneg_int, "frame counts >= 0", "delays"),
        default=None,
        metavar="D,D,...",
        help="delay: extra delays (default 0,1,2)",
    )
    p.add_argument(
        "--history",
        type=_list_of(pos_int, "history lengths >= 1", "history"),
        default=None,
        metavar="K,K,...",
        help="history: history lengths k (default 4,8,16,32,64,128)",
    )
    p.add_argument(
        "--shifts-um",
        type=_list_of(_nonneg_float, "shifts in µm >= 0", "shifts"),
        default=None,
        metavar="U,U,...",
        help="misregistration: cumulative DM shifts in µm (default 40,80,120)",
    )
    p.add_argument(
        "--pitch-um",
        type=pos_float,
        default=None,
        help="misregistration: the actuator pitch the shifts are fractions of (default 300 µm, GHOST)",
    )
    p.add_argument(
        "--pretrain-episodes",
        type=pos_int,
        default=None,
        help="misregistration: PO4AO episodes of the centred pre-training (default: the preset's)",
    )
    p.add_argument(
        "--late-episodes",
        type=_episode_range,
        default=None,
        metavar="FIRST:LAST",
        help="1-based episodes (warm-up included) of the science-camera exposure (delay, flux; default "
        "the last 6) or of the PSD (history; default the last 10)",
    )
    p.add_argument(
        "--heldout-frames",
        type=nonneg_int,
        default=None,
        help="frames per held-out seed of the frozen evaluation (default 5000, --quick 1000, --smoke 100; 0 skips)",
    )
    p.add_argument(
        "--camera-every",
        type=pos_int,
        default=None,
        help="image one frame in N of the exposure (default 1, --quick and --smoke 2)",
    )
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a scenario or PO4AO setting, e.g. --set science.wavelength_nm=770 (repeatable)",
    )
    p.add_argument("--out", default=None, help="output directory (default runs/experiment-NAME-<time>)")
    p.add_argument("--overwrite", action="store_true", help="replace the experiment in --out")
    p.add_argument("--resume", action="store_true", help="keep the finished cells in --out, run the others")
    p.add_argument(
        "--jobs",
        type=pos_int,
        default=1,
        help="cells run side by side in worker processes (default 1; with --ray and no address: the "
        "CPUs of the local Ray instance)",
    )
    p.add_argument(
        "--ray",
        nargs="?",
        const="",
        default=None,
        metavar="ADDRESS",
        help="run the cells as Ray tasks (pip install 'po4ao[ray]'): on the cluster at ADDRESS "
        "(ray.init(address=...), e.g. auto or ray://host:10001), or on a local instance without "
        "one; results and figures come back into --out",
    )
    p.add_argument(
        "--cpus-per-cell",
        type=_nonneg_float_arg,
        default=None,
        help="with --ray: CPUs each cell asks for (default --threads)",
    )
    p.add_argument(
        "--gpus-per-cell",
        type=_nonneg_float_arg,
        default=None,
        help="with --ray: GPUs each cell on a CUDA --device asks for (default 1; fractions share a GPU)",
    )
    p.add_argument(
        "--plot-only",
        default=None,
        metavar="DIR",
        help="run nothing: redraw the figures and rewrite the tables of the finished experiment in DIR "
        "from its saved results",
    )
    p.add_argument(
        "--device", default="cpu", type=device_arg, help="torch device of the simulator, inference and training"
    )
    p.add_argument("--threads", type=nonneg_int, default=1, help="torch CPU threads per cell (default 1)")
    p.add_argument("--json", action="store_true", help="print the summary as the last stdout line")
    p.set_defaults(func=cmd_experiment)
