"""The main job: best-gain integrator, then PO4AO, on the same scenario, seed and frames.

:func:`run_job` is what ``po4ao run`` executes; it is a library function so tests and
experiments call it directly.
"""

from __future__ import annotations

import json
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import torch

from ..backends import make_plant
from ..config import ConfigError, check, load_toml, to_toml
from ..control.integrator import IntegratorController, gain_scan
from ..loop import ControlLoop
from ..runs import CheckpointError, RunDir, atomic_write_text
from ..sim.scenarios import Scenario
from .agent import PO4AOAgent
from .config import PO4AOConfig

__all__ = ["RunSpec", "RunConfig", "run_job", "summarise"]

SCENARIO_SECTIONS = ("telescope", "atmosphere", "dm", "wfs", "loop", "control", "science")


@dataclass
class RunSpec:
    """What is run, beyond the hyper-parameters and the physics."""

    scenario: str = "ghost-like"
    """Scenario preset the physics started from."""
    backend: str = "embedded"
    """Plant backend (embedded | oopao)."""
    seed: int = 0
    """Seed of the plant (turbulence, noise) and of PO4AO (networks, sampling, exploration)."""
    integrator_gain: float = 0.0
    """Resolved best integrator gain (0 before the gain scan)."""
    checkpoint_every: int = 5
    """Episodes between checkpoints (a checkpoint is also written at the end)."""

    def validate(self, key: str) -> None:
        check(self.backend in ("embedded", "oopao"), f"{key}.backend", f"unknown backend {self.backend!r}")
        check(self.checkpoint_every >= 1, f"{key}.checkpoint_every", "must be >= 1")


@dataclass
class RunConfig:
    """Everything a run directory's config.toml holds."""

    run: RunSpec = field(default_factory=RunSpec)
    po4ao: PO4AOConfig = field(default_factory=PO4AOConfig)
    scenario: Scenario = field(default_factory=Scenario)


def _integrator_reference(scenario, backend, gain, seed, episodes, T, device, progress):
    """Per-episode cumulative and mean ‖o‖² of the best-gain integrator over ``episodes`` x ``T`` frames."""
    plant = make_plant(scenario, backend, batch=1, device=device)
    loop = ControlLoop(plant, leak=scenario.control.leak)
    loop.reset(seed)
    res = loop.run(IntegratorController(gain), episodes * T, progress=progress)
    s = res.obs_sq[:, 0].double().view(episodes, T)
    out = {"gain": gain, "episodes": episodes, "episode_length": T, "cum_obs_sq": s.sum(1).tolist(),
           "mean_obs_sq": s.mean(1).tolist(), "fps": res.frames / res.wall_s}
    if res.residual_rms_nm is not None:
        r = res.residual_rms_nm[:, 0].double().view(episodes, T)
        out["residual_rms_nm"] = r.pow(2).mean(1).sqrt().tolist()
        out["strehl"] = res.strehl[:, 0].double().view(episodes, T).mean(1).tolist()
    return out


def summarise(rows: list[dict], ref: dict, warmup_episodes: int, first_episode: int = 0) -> dict:
    """Compare PO4AO episodes with the integrator on the same episodes.

    ``po4ao_residual`` and ``integrator_residual`` are mean ‖o‖² per frame over the last
    20% of the PO4AO episodes; ``frames_to_beat_integrator`` is the frame count (warm-up
    included) at the end of the first PO4AO episode below the integrator on the same
    turbulence; ``frames_to_90pct`` the same for 90% of the final gain.
    """
    po = [r for r in rows if r["phase"] in ("po4ao", "integrator")]
    if not po:
        return {"po4ao_episodes": 0}
    iv = ref["mean_obs_sq"]

    def ref_of(r):
        return iv[r["episode"] - first_episode]

    n_last = max(1, math.ceil(0.2 * len(po)))
    last = po[-n_last:]
    po_res = sum(r["mean_obs_sq"] for r in last) / n_last
    int_res = sum(ref_of(r) for r in last) / n_last
    final_gain = int_res - po_res
    beat = next((r["frames_total"] for r in po if r["mean_obs_sq"] < ref_of(r)), None)
    p90 = None
    if final_gain > 0:
        p90 = next((r["frames_total"] for r in po if ref_of(r) - r["mean_obs_sq"] >= 0.9 * final_gain), None)
    first = po[0]
    out = {
        "po4ao_episodes": len(po), "last_episodes_scored": n_last,
        "integrator_residual": int_res, "po4ao_residual": po_res,
        "ratio": int_res / po_res if po_res > 0 else float("inf"),
        "first_episode_ratio": ref_of(first) / first["mean_obs_sq"] if first["mean_obs_sq"] > 0 else None,
        "frames_to_beat_integrator": beat, "frames_to_90pct": p90,
        "train_s_per_episode": sum(r.get("train_s", 0.0) for r in po) / len(po),
    }
    if "residual_rms_nm" in last[0] and "residual_rms_nm" in ref:
        out["po4ao_residual_rms_nm"] = math.sqrt(sum(r["residual_rms_nm"] ** 2 for r in last) / n_last)
        out["integrator_residual_rms_nm"] = math.sqrt(
            sum(ref["residual_rms_nm"][r["episode"] - first_episode] ** 2 for r in last) / n_last)
        out["po4ao_strehl"] = sum(r["strehl"] for r in last) / n_last
        out["integrator_strehl"] = sum(ref["strehl"][r["episode"] - first_episode] for r in last) / n_last
    return out


def _progress(total, desc, enabled):
    if not enabled:
        return None
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit="frame", file=sys.stderr, disable=None, leave=False)


def run_job(cfg: RunConfig | None, out: str | Path, resume: bool = False, pretrained: str | Path | None = None,
            progress: bool = True, log=None) -> dict:
    """Run (or resume) the main job in run directory ``out``; returns the summary.

    Parameters
    ----------
    cfg : RunConfig or None
        Configuration of a new run; None with ``resume=True`` reads ``out/config.toml``.
    out : path
        Run directory.
    resume : bool
        Continue the run in ``out`` from its last checkpoint (bit-identical on the
        embedded simulator).
    pretrained : path, optional
        Run directory whose trained models and buffers start this run; no warm-up.
    """
    log = log or (lambda msg: print(msg, file=sys.stderr))
    t_start = time.perf_counter()
    rd = RunDir(out)
    if resume:
        if not rd.config_path.exists():
            raise CheckpointError(f"{rd.config_path}: no config.toml, {out} is not a run directory")
        saved = load_toml(RunConfig, rd.config_path)
        if cfg is not None and cfg.po4ao.rl.episodes != saved.po4ao.rl.episodes:
            saved.po4ao.rl.episodes = cfg.po4ao.rl.episodes  # extending a run is allowed
        if cfg is not None:
            saved.po4ao.realtime = cfg.po4ao.realtime  # so is changing how it runs (parallel, pacing)
        cfg = saved
    if cfg is None:
        raise ConfigError("config", "a new run needs a configuration")
    if cfg.po4ao.device.threads:
        torch.set_num_threads(cfg.po4ao.device.threads)
    sc, pc, spec = cfg.scenario, cfg.po4ao, cfg.run
    T = pc.rl.episode_length
    dev = pc.device.inference

    # 1. best-gain integrator for this exact case
    if spec.integrator_gain <= 0:
        if pc.integrator.gain > 0:
            spec.integrator_gain = pc.integrator.gain
        else:
            log(f"gain scan on {sc.name} ({spec.backend}, {pc.integrator.scan_frames} frames per gain)...")
            make = (lambda b: make_plant(sc, spec.backend, batch=b if spec.backend == "embedded" else 1,
                                         device=dev, identical_batch=True))
            scan = gain_scan(make, frames=pc.integrator.scan_frames, seed=spec.seed, leak=sc.control.leak)
            spec.integrator_gain = scan.best_gain
            atomic_write_text(rd.path / "gain_scan.json", json.dumps(
                {"gains": scan.gains, "residual_var": scan.residual_var, "best_gain": scan.best_gain}))
            log(f"best integrator gain {scan.best_gain:.2f}")
    header = "po4ao run configuration (resolved); edit and pass to --config, or resume with --resume"
    rd.write_config(to_toml(cfg, header=header))
    first_episode = pc.rl.warmup_episodes if pretrained else 0
    n_ref = pc.rl.warmup_episodes + pc.rl.episodes - first_episode

    # 2. integrator reference on the same turbulence (same seed, same frames)
    ref_path = rd.path / "integrator.json"
    ref = json.loads(ref_path.read_text()) if ref_path.exists() else None
    if ref is None or ref.get("episodes") != n_ref or ref.get("gain") != spec.integrator_gain:
        bar = _progress(n_ref * T, "integrator", progress)
        ref = _integrator_reference(sc, spec.backend, spec.integrator_gain, spec.seed, n_ref, T, dev, bar)
        if bar is not None:
            bar.close()
        atomic_write_text(ref_path, json.dumps(ref))

    # 3. PO4AO
    plant = make_plant(sc, spec.backend, batch=1, device=dev)
    rt = pc.realtime
    if rt.mode != "sync" or rt.hz > 0 or rt.latency:
        from ..realtime.agent import RealtimeAgent

        level = sum(ref["mean_obs_sq"]) / len(ref["mean_obs_sq"])  # the best-gain integrator's ‖o‖² level
        agent = RealtimeAgent(pc, plant, sc.control.n_modes, spec.integrator_gain, seed=spec.seed, run_dir=rd,
                              log=log, guard_reference=level)
        log(f"real-time agent: training {rt.mode}, pacing {rt.hz or 'off'} Hz, guard "
            f"{'on' if rt.guard else 'off'}, inference {pc.device.inference}, training {pc.device.training}")
    else:
        agent = PO4AOAgent(pc, plant, sc.control.n_modes, spec.integrator_gain, seed=spec.seed, run_dir=rd, log=log)
    if resume and rd.checkpoint_path.exists():
        agent.load_checkpoint(rd.checkpoint_path, resume=True)
        rd.truncate_metrics(agent.episode - first_episode if pretrained else agent.episode)
        log(f"resumed {out} at episode {agent.episode}")
    else:
        if resume:
            log(f"{out}: no checkpoint yet, starting from the beginning")
        if rd.metrics_path.exists():
            rd.metrics_path.unlink()
        agent.reset()
        if pretrained:
            src = RunDir(pretrained).checkpoint_path
            agent.load_checkpoint(src, resume=False)
            log(f"starting from the models and buffers of {pretrained} (no warm-up)")
    total_frames = agent.total_episodes * T
    bar = _progress(total_frames, "po4ao", progress)
    if bar is not None:
        bar.update(agent.episode * T)

    def on_episode(r):
        e = r["episode"]
        ir = ref["mean_obs_sq"][e - first_episode]
        log(f"episode {e + 1}/{agent.total_episodes} [{r['phase']}] <|o|^2> {r['mean_obs_sq']:.4g} "
            f"(integrator {ir:.4g}, ratio {ir / r['mean_obs_sq']:.2f}) "
            f"control {r['control_s']:.1f}s train {r.get('train_s', 0.0):.1f}s")

    agent.run(checkpoint_every=spec.checkpoint_every, progress=bar, on_episode=on_episode)
    if bar is not None:
        bar.close()
    if getattr(agent, "interrupted", False):
        log(f"interrupted: checkpoint of episode {agent.episode} in {rd.path}; continue with --resume {rd.path}")
        return {"interrupted": True, "run_dir": str(rd.path), "episodes_done": agent.episode,
                "wall_s": time.perf_counter() - t_start}

    # 4. summary, figure
    rows = rd.read_metrics()
    summary = summarise(rows, ref, pc.rl.warmup_episodes, first_episode)
    from ..plots import learning_curve

    po_cum = [r["cum_obs_sq"] for r in rows]
    fig = learning_curve(po_cum, ref["cum_obs_sq"], 0 if pretrained else pc.rl.warmup_episodes,
                         rd.path / "learning_curve.png",
                         title=f"{sc.name}, delay {sc.loop.total_delay} frames, preset {pc.preset}", episode_length=T)
    summary.update({
        "run_dir": str(rd.path), "scenario": sc.name, "backend": spec.backend, "preset": pc.preset,
        "seed": spec.seed, "total_delay_frames": sc.loop.total_delay, "episode_length": T,
        "warmup_episodes": 0 if pretrained else pc.rl.warmup_episodes, "episodes": len(rows),
        "integrator_gain": spec.integrator_gain, "figure": str(fig),
        "wall_s": time.perf_counter() - t_start,
    })
    atomic_write_text(rd.path / "summary.json", json.dumps(summary, indent=2))
    atomic_write_text(rd.path / "summary.md", _summary_md(summary))
    return summary


def _summary_md(s: dict) -> str:
    def f(v, fmt="{:.4g}"):
        return "n/a" if v is None else fmt.format(v)

    lines = [
        f"# PO4AO vs best-gain integrator: {s['scenario']} ({s['backend']}), preset {s['preset']}",
        "",
        f"Total delay {s['total_delay_frames']} frames, seed {s['seed']}, {s['episodes']} episodes of "
        f"{s['episode_length']} frames ({s['warmup_episodes']} warm-up).",
        "",
        "| | integrator (gain {:.2f}) | PO4AO |".format(s["integrator_gain"]),
        "|---|---|---|",
        f"| mean ‖o‖² per frame (last {s.get('last_episodes_scored')} episodes) | "
        f"{f(s.get('integrator_residual'))} | {f(s.get('po4ao_residual'))} |",
    ]
    if "po4ao_residual_rms_nm" in s:
        lines += [
            f"| residual RMS (nm) | {f(s['integrator_residual_rms_nm'], '{:.1f}')} | {f(s['po4ao_residual_rms_nm'], '{:.1f}')} |",
            f"| Strehl (Maréchal) | {f(s['integrator_strehl'], '{:.3f}')} | {f(s['po4ao_strehl'], '{:.3f}')} |",
        ]
    lines += [
        "",
        f"- ratio integrator / PO4AO: **{f(s.get('ratio'), '{:.2f}')}**",
        f"- frames to beat the integrator: {s.get('frames_to_beat_integrator')}",
        f"- frames to 90% of the final gain: {s.get('frames_to_90pct')}",
        f"- training time per episode: {f(s.get('train_s_per_episode'), '{:.2f}')} s; wall time {s['wall_s']:.0f} s",
        "",
        "![learning curve](learning_curve.png)",
        "",
    ]
    return "\n".join(lines)
