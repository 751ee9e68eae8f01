"""``po4ao run`` (the main job) and ``po4ao bench train``."""

from __future__ import annotations

import argparse
import json
import sys
import textwrap
import time

from ..config import ConfigError, apply_overrides, validate
from ..jobs.main import RunConfig, RunSpec, run_job, split_overrides
from ..jobs.rundir import open_run, read_config
from ..learning.config import PRESETS, get_preset
from . import add_scenario_args, device_arg, emit_json, nonneg_float, nonneg_int, pos_int, seed_int

__all__ = ["add_parser"]


RESUME_FLAGS = (
    "episodes",
    "parallel",
    "realtime",
    "latency",
    "compile",
    "threads",
    "telemetry",
    "json",
    "monitor",
    "monitor_port",
    "monitor_host",
)
"""What ``--resume`` may change; every other flag is refused (the run's config.toml holds the rest)."""

_NOT_WITH_RESUME = (
    ("scenario", "--scenario"),
    ("seed", "--seed"),
    ("overrides", "--set"),
    ("extra_delay", "--extra-delay"),
    ("config", "--config"),
    ("preset", "--preset"),
    ("quick", "--quick"),
    ("backend", "--backend"),
    ("bench", "--bench"),
    ("backend_args", "--backend-arg"),
    ("out", "--out"),
    ("pretrained", "--pretrained"),
    ("overwrite", "--overwrite"),
    ("checkpoint_every", "--checkpoint-every"),
    ("device", "--device"),
    ("train_device", "--train-device"),
    ("heldout_frames", "--heldout-frames"),
    ("heldout_seeds", "--heldout-seeds"),
)


def build_run_config(args) -> RunConfig:
    """RunConfig from the CLI: preset or ``--config`` file, then ``--set`` overrides, then explicit flags.

    A ``--config`` file (e.g. a run's config.toml) supplies every section — ``[run]``
    (seed, backend, ...), ``[po4ao]`` and ``[scenario]``; flags given explicitly override it.
    A gain the file's run scanned is scanned again where the seed or the case differ
    (:meth:`po4ao.jobs.main.MainJob.best_gain`), unless ``--set integrator.gain=G`` gives it.
    """
    from ..sim.scenarios import get_scenario

    scen_over, po_over = split_overrides(args.overrides)
    if args.extra_delay is not None:
        scen_over.append(f"loop.extra_delay_frames={args.extra_delay}")
    if args.config:
        if args.preset is not None or args.quick:
            raise ConfigError(
                "preset", "--preset/--quick and --config exclude each other (the file holds the hyper-parameters)"
            )
        base = read_config(args.config)
        scenario = (
            get_scenario(args.scenario, scen_over) if args.scenario else apply_overrides(base.scenario, scen_over)
        )
        po = apply_overrides(base.po4ao, po_over)
        spec = base.run
        if any(o.split("=", 1)[0].strip().removeprefix("po4ao.") == "integrator.gain" for o in args.overrides):
            spec.gain_scan_seed, spec.gain_scan_case = -1, ""  # a gain given on the command line is kept as given
        if args.scenario:
            spec.scenario = args.scenario
    else:
        scenario = get_scenario(args.scenario or "ghost-like", scen_over)
        po = get_preset("quick" if args.quick else (args.preset or "cpu"), po_over)
        spec = RunSpec(scenario=args.scenario or "ghost-like")
    if args.seed is not None:
        spec.seed = args.seed
    if args.backend is not None:
        spec.backend = args.backend
    if args.bench is not None:
        spec.bench = args.bench
    if args.backend_args:
        spec.backend_args = list(args.backend_args)
    if args.checkpoint_every is not None:
        spec.checkpoint_every = args.checkpoint_every
    if args.heldout_frames is not None or not args.config:
        spec.heldout_frames = 5000 if args.heldout_frames is None else args.heldout_frames
    if args.heldout_seeds is not None:
        spec.heldout_seeds = list(args.heldout_seeds)
    if args.episodes is not None:
        po = apply_overrides(po, [f"rl.episodes={args.episodes}"])
    po = apply_overrides(po, [f"device.threads={args.threads}"])
    if args.device:
        po = apply_overrides(po, [f"device.inference={json.dumps(args.device)}"])
    if args.device or args.train_device:
        po = apply_overrides(po, [f"device.training={json.dumps(args.train_device or args.device)}"])
    po = apply_overrides(po, _realtime_overrides(args))
    cfg = RunConfig(run=spec, po4ao=po, scenario=scenario)
    validate(cfg)
    return cfg


def _realtime_overrides(args) -> list[str]:
    """``--parallel``, ``--realtime``, ``--latency``, ``--compile`` as ``realtime.*`` overrides, ``--telemetry``."""
    over = []
    if getattr(args, "parallel", None):
        over.append(f'realtime.mode="{args.parallel}"')
    if getattr(args, "realtime", None) is not None:
        over.append(f"realtime.hz={float(args.realtime)}")
    if getattr(args, "latency", False):
        over.append("realtime.latency=true")
    if getattr(args, "compile", None):
        over.append(f'realtime.compile="{args.compile}"')
    if getattr(args, "telemetry", False):
        over.append("telemetry.enabled=true")
    return over


def cmd_run(args) -> int:
    if args.resume:
        given = [flag for name, flag in _NOT_WITH_RESUME if getattr(args, name, None) not in (None, False, [])]
        if given:
            raise ConfigError(
                "resume",
                f"--resume continues the run as its config.toml says; {', '.join(given)} "
                "cannot change it (allowed: --episodes, --parallel, --realtime, --latency, "
                "--compile, --threads, --telemetry)",
            )
        cfg = None
        rt_over = _realtime_overrides(args)
        if args.episodes is not None or rt_over:
            _, cfg = open_run(args.resume)
            if args.episodes is not None:
                cfg.po4ao = apply_overrides(cfg.po4ao, [f"rl.episodes={args.episodes}"])
            cfg.po4ao = apply_overrides(cfg.po4ao, rt_over)
        out = args.resume
    else:
        cfg = build_run_config(args)
        out = args.out or f"runs/{time.strftime('%Y%m%d-%H%M%S')}-{cfg.scenario.name}-{cfg.po4ao.preset}"
    monitor = None
    if getattr(args, "monitor", False):
        monitor = start_monitor(out, args.monitor_port, args.monitor_host, cores=_off_control_cores(cfg))
    try:
        summary = run_job(
            cfg,
            out,
            resume=bool(args.resume),
            pretrained=args.pretrained,
            progress=True,
            overwrite=bool(getattr(args, "overwrite", False)),
        )
    finally:
        if monitor is not None:
            stop_monitor(monitor)
    if summary.get("interrupted"):
        if summary.get("resumable", True):
            print(
                f"interrupted ({summary.get('phase')}) after episode {summary['episodes_done']}; resume with: "
                f"po4ao run --resume {summary['run_dir']}",
                file=sys.stderr,
            )
        if args.json:
            emit_json(summary)
        return 130
    keys = (
        "integrator_gain",
        "integrator_residual",
        "po4ao_residual",
        "ratio",
        "frames_to_beat_integrator",
        "frames_to_90pct",
        "wall_s",
    )
    print("\n".join(f"{k:>26}: {summary.get(k)}" for k in keys), file=sys.stderr)
    print(f"run directory: {summary['run_dir']} (summary.md, learning_curve.png)", file=sys.stderr)
    if args.json:
        emit_json(summary)
    return 0


def _off_control_cores(cfg):
    """The cores other than the control core when the run pins its loop (``realtime.mode`` not sync), or None."""
    if cfg is None or cfg.po4ao.realtime.mode == "sync":
        return None
    from ..agent.timing import CorePinning

    return CorePinning(cfg.po4ao.realtime.pin_cores).training


def start_monitor(run_dir, port: int, host: str, timeout_s: float = 20.0, cores=None):
    """Start ``po4ao monitor run_dir`` as its own process (nice 19: the loop keeps the CPU) and print its URL.

    The monitor reads what the loop writes; the loop never waits for it.  ``cores``: where the
    monitor may run (the training cores of ``realtime.pin_cores``: never the control core).
    Returns the process (or None when it could not start: the run goes on without it, with a
    warning).
    """
    import os
    import subprocess
    import threading

    cmd = [sys.executable, "-m", "po4ao.monitor", str(run_dir), "--port", str(port), "--host", host]  # no torch import

    def lower_priority():  # in the child, before exec
        try:
            os.nice(19)
            if cores:
                os.sched_setaffinity(0, cores)
        except (OSError, AttributeError):
            pass

    try:
        proc = subprocess.Popen(
            cmd,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            bufsize=1,
            preexec_fn=lower_priority if os.name == "posix" else None,
        )
    except OSError as e:
        print(f"warning: the monitor did not start ({e}); the run goes on without it", file=sys.stderr)
        return None
    first, stopping = threading.Event(), threading.Event()
    proc.stopping = stopping

    def relay():  # the monitor's lines go to our stderr (its URL first)
        for line in proc.stdout:
            print(line.rstrip("\n"), file=sys.stderr, flush=True)
            if "http://" in line:
                first.set()
        first.set()
        rc = proc.wait()
        if rc not in (0, -15) and not stopping.is_set():  # not our terminate(): say so, the run goes on
            print(
                f"warning: the monitor exited with status {rc}; the run goes on without it", file=sys.stderr, flush=True
            )

    threading.Thread(target=relay, daemon=True).start()
    if not first.wait(timeout_s) or proc.poll() not in (None, 0):
        print(
            f"warning: the monitor did not announce its URL (exit {proc.poll()}); the run goes on without it",
            file=sys.stderr,
        )
    return proc


def stop_monitor(proc, timeout_s: float = 5.0) -> None:
    """End the monitor process started by :func:`start_monitor` (SIGTERM, then SIGKILL)."""
    import subprocess
    import threading

    getattr(proc, "stopping", threading.Event()).set()
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout_s)


def cmd_bench_train(args) -> int:
    from ..jobs.bench_train import bench_train

    out = bench_train(presets=args.preset, steps=args.steps, scenario_name=args.scenario, device=args.device)
    for row in out["rows"]:
        print(
            f"{row['preset']:>6}: dynamics {row['dynamics_step_s'] * 1e3:8.1f} ms/step "
            f"(loop {row['dynamics_step_loop_s'] * 1e3:8.1f}, speedup {row['ensemble_speedup']:.2f}x), "
            f"policy {row['policy_step_s'] * 1e3:8.1f} ms/step",
            file=sys.stderr,
        )
    if args.json:
        emit_json(out)
    return 0


def presets_epilog() -> str:
    """The presets, one line each (name and the file's ``description``), for a parser's epilog."""
    width = max(len(n) for n in PRESETS)
    lines = [
        textwrap.fill(p.description, 100, initial_indent=f"  {n:<{width}}  ", subsequent_indent=" " * (width + 4))
        for n, p in PRESETS.items()
    ]
    return (
        "PO4AO presets (--preset NAME; the files src/po4ao/presets/NAME.toml; cpu is the default, --quick is "
        "quick):\n" + "\n".join(lines)
    )


def add_parser(sub, bench) -> None:
    """Register ``run`` and ``bench train``."""
    # the raw formatter keeps the epilog's one line per preset (this parser has no description to rewrap)
    p = sub.add_parser(
        "run",
        help="the main job: best-gain integrator, then PO4AO, same scenario and seed",
        epilog=presets_epilog(),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_scenario_args(p, typed_device=False)  # the configuration names device.inference/.training in its error
    # None = not given: a --config file or the run being resumed supplies these
    p.set_defaults(device=None, scenario=None, seed=None, backend=None)
    p.add_argument(
        "--preset",
        default=None,
        choices=list(PRESETS),
        help="PO4AO hyper-parameters, one of the presets listed below (default cpu)",
    )
    p.add_argument("--config", default=None, help="TOML file with a RunConfig (e.g. a run's config.toml)")
    p.add_argument("--episodes", type=nonneg_int, default=None, help="PO4AO episodes after the warm-up")
    p.add_argument(
        "--out",
        default=None,
        help="run directory (default runs/<time>-<scenario>-<preset>); "
        "a directory holding a run is refused unless --overwrite",
    )
    p.add_argument("--overwrite", action="store_true", help="replace the run in --out")
    p.add_argument(
        "--heldout-frames",
        type=nonneg_int,
        default=None,
        help="after training, the final policy frozen vs the integrator on held-out seeds, frames per "
        "seed (default 5000; 0 skips)",
    )
    p.add_argument(
        "--heldout-seeds",
        type=seed_int,
        nargs="+",
        default=None,
        metavar="SEED",
        help="held-out seeds (default: seed + 1000, seed + 1001)",
    )
    p.add_argument(
        "--quick",
        action="store_true",
        help="smoke-level budget (preset quick; 25-80 s on 2 CPU cores with --scenario tiny): shows the "
        "job runs end to end, not a result",
    )
    p.add_argument("--resume", default=None, metavar="RUN_DIR", help="continue a run from its last checkpoint")
    p.add_argument(
        "--pretrained", default=None, metavar="RUN_DIR", help="start from a run's models and buffers, no warm-up"
    )
    p.add_argument("--train-device", default=None, help="training device (default: --device)")
    p.add_argument("--checkpoint-every", type=pos_int, default=None, help="episodes between checkpoints (default 5)")
    p.add_argument(
        "--parallel",
        default=None,
        choices=["sync", "thread", "process"],
        help="training between episodes (sync, the default) or in parallel with control (thread, process)",
    )
    p.add_argument(
        "--realtime",
        type=nonneg_float,
        default=None,
        metavar="HZ",
        help="pace the simulated loop at HZ frames per second (GHOST: 350) and report whether each "
        "training round fits in its episode",
    )
    p.add_argument("--latency", action="store_true", help="record per-frame latency and report it per episode")
    p.add_argument(
        "--compile",
        default=None,
        choices=["none", "script", "compile"],
        help="inference path: eager, TorchScript trace or torch.compile",
    )
    p.add_argument(
        "--telemetry",
        action="store_true",
        help="record every frame of every episode into RUN_DIR/telemetry (the [telemetry] section: "
        "--set telemetry.max_gb=..., keep_episodes, decimate; read with po4ao telemetry)",
    )
    p.add_argument(
        "--monitor",
        action="store_true",
        help="serve the live monitor of this run (po4ao monitor RUN_DIR, its own process) while it runs; "
        "the URL is printed",
    )
    p.add_argument(
        "--monitor-port", type=nonneg_int, default=8765, help="the monitor's port (default 8765; 0 = any free)"
    )
    p.add_argument(
        "--monitor-host",
        default="127.0.0.1",
        help="the monitor's interface (default 127.0.0.1; another one prints a URL with a token)",
    )
    p.set_defaults(func=cmd_run)

    b = bench.add_parser("train", help="seconds per dynamics and policy step, grouped ensemble vs member loop")
    b.add_argument("--preset", action="append", default=None, help="preset(s) to measure (default: paper and cpu)")
    b.add_argument("--steps", type=pos_int, default=5, help="timed steps per measurement (default 5)")
    b.add_argument("--scenario", default="ghost-like")
    b.add_argument("--device", default="cpu", type=device_arg, help="torch device (default cpu)")
    b.add_argument("--threads", type=nonneg_int, default=1, help="torch CPU threads (default 1; 0 = torch default)")
    b.add_argument("--json", action="store_true")
    b.set_defaults(func=cmd_bench_train)
