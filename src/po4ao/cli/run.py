"""``po4ao run`` (the main job) and ``po4ao bench train``."""

from __future__ import annotations

import sys
import time
from pathlib import Path

from ..config import apply_overrides, load_toml
from ..jobs.main import RunConfig, RunSpec, run_job, split_overrides
from ..learning.config import get_preset
from . import add_scenario_args, emit_json, scenario_from_args

__all__ = ["add_parser"]


def build_run_config(args) -> RunConfig:
    """RunConfig from the CLI: preset (or --config file) + --set overrides + flags."""
    scen_over, po_over = split_overrides(args.overrides)
    args_s = type("A", (), {"scenario": args.scenario, "overrides": scen_over, "extra_delay": args.extra_delay})
    scenario = scenario_from_args(args_s)
    if args.config:
        base = load_toml(RunConfig, args.config)
        po = apply_overrides(base.po4ao, po_over)
    else:
        preset = "quick" if args.quick else args.preset
        po = get_preset(preset, po_over)
    if args.episodes is not None:
        po = apply_overrides(po, [f"rl.episodes={args.episodes}"])
    po = apply_overrides(po, [f"device.threads={args.threads}"])
    if args.device:
        po = apply_overrides(po, [f"device.inference=\"{args.device}\"", f"device.training=\"{args.train_device or args.device}\""])
    po = apply_overrides(po, _realtime_overrides(args))
    spec = RunSpec(scenario=args.scenario, backend=args.backend, bench=args.bench or "", seed=args.seed,
                   checkpoint_every=args.checkpoint_every)
    return RunConfig(run=spec, po4ao=po, scenario=scenario)


def _realtime_overrides(args) -> list[str]:
    """``--parallel``, ``--realtime``, ``--latency``, ``--compile`` as ``realtime.*`` overrides."""
    over = []
    if getattr(args, "parallel", None):
        over.append(f'realtime.mode="{args.parallel}"')
    if getattr(args, "realtime", None) is not None:
        over.append(f"realtime.hz={float(args.realtime)}")
    if getattr(args, "latency", False):
        over.append("realtime.latency=true")
    if getattr(args, "compile", None):
        over.append(f'realtime.compile="{args.compile}"')
    return over


def cmd_run(args) -> int:
    if args.resume:
        cfg = None
        rt_over = _realtime_overrides(args)
        if args.episodes is not None or rt_over:
            cfg = load_toml(RunConfig, Path(args.resume) / "config.toml")
            if args.episodes is not None:
                cfg.po4ao = apply_overrides(cfg.po4ao, [f"rl.episodes={args.episodes}"])
            cfg.po4ao = apply_overrides(cfg.po4ao, rt_over)
        out = args.resume
    else:
        cfg = build_run_config(args)
        out = args.out or f"runs/{time.strftime('%Y%m%d-%H%M%S')}-{cfg.scenario.name}-{cfg.po4ao.preset}"
    summary = run_job(cfg, out, resume=bool(args.resume), pretrained=args.pretrained, progress=True)
    if summary.get("interrupted"):
        print(f"interrupted after episode {summary['episodes_done']}; resume with: po4ao run --resume "
              f"{summary['run_dir']}", file=sys.stderr)
        if args.json:
            emit_json(summary)
        return 130
    keys = ("integrator_gain", "integrator_residual", "po4ao_residual", "ratio", "frames_to_beat_integrator",
            "frames_to_90pct", "wall_s")
    print("\n".join(f"{k:>26}: {summary.get(k)}" for k in keys), file=sys.stderr)
    print(f"run directory: {summary['run_dir']} (summary.md, learning_curve.png)", file=sys.stderr)
    if args.json:
        emit_json(summary)
    return 0


def cmd_bench_train(args) -> int:
    from ..jobs.bench_train import bench_train

    out = bench_train(presets=args.preset, steps=args.steps, scenario_name=args.scenario, device=args.device)
    for row in out["rows"]:
        print(f"{row['preset']:>6}: dynamics {row['dynamics_step_s'] * 1e3:8.1f} ms/step "
              f"(loop {row['dynamics_step_loop_s'] * 1e3:8.1f}, speedup {row['ensemble_speedup']:.2f}x), "
              f"policy {row['policy_step_s'] * 1e3:8.1f} ms/step", file=sys.stderr)
    if args.json:
        emit_json(out)
    return 0


def add_parser(sub, bench) -> None:
    """Register ``run`` and ``bench train``."""
    p = sub.add_parser("run", help="the main job: best-gain integrator, then PO4AO, same scenario and seed")
    add_scenario_args(p)
    p.set_defaults(device=None)
    p.add_argument("--preset", default="cpu", choices=["cpu", "paper", "quick"], help="PO4AO hyper-parameters (default cpu)")
    p.add_argument("--config", default=None, help="TOML file with a RunConfig (e.g. a run's config.toml)")
    p.add_argument("--episodes", type=int, default=None, help="PO4AO episodes after the warm-up")
    p.add_argument("--out", default=None, help="run directory (default runs/<time>-<scenario>-<preset>)")
    p.add_argument("--quick", action="store_true", help="small budget (preset quick): a few minutes")
    p.add_argument("--resume", default=None, metavar="RUN_DIR", help="continue a run from its last checkpoint")
    p.add_argument("--pretrained", default=None, metavar="RUN_DIR", help="start from a run's models and buffers, no warm-up")
    p.add_argument("--train-device", default=None, help="training device (default: --device)")
    p.add_argument("--checkpoint-every", type=int, default=5, help="episodes between checkpoints (default 5)")
    p.add_argument("--parallel", default=None, choices=["sync", "thread", "process"],
                   help="training between episodes (sync, the default) or in parallel with control (thread, process)")
    p.add_argument("--realtime", type=float, default=None, metavar="HZ",
                   help="pace the simulated loop at HZ frames per second (GHOST: 350) and report whether each "
                        "training round fits in its episode")
    p.add_argument("--latency", action="store_true", help="record per-frame latency and report it per episode")
    p.add_argument("--compile", default=None, choices=["none", "script", "compile"],
                   help="inference path: eager, TorchScript trace or torch.compile")
    p.set_defaults(func=cmd_run)

    b = bench.add_parser("train", help="seconds per dynamics and policy step, grouped ensemble vs member loop")
    b.add_argument("--preset", action="append", default=None, help="preset(s) to measure (default: paper and cpu)")
    b.add_argument("--steps", type=int, default=5, help="timed steps per measurement (default 5)")
    b.add_argument("--scenario", default="ghost-like")
    b.add_argument("--device", default="cpu")
    b.add_argument("--threads", type=int, default=1, help="torch CPU threads (default 1; 0 = torch default)")
    b.add_argument("--json", action="store_true")
    b.set_defaults(func=cmd_bench_train)
