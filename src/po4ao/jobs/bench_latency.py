"""``po4ao bench latency``: the paper's Tables 3-4 for this machine.

The controller path is measured through the real :class:`~po4ao.loop.ControlLoop` with
a plant stub that returns precomputed observations instantly, so the numbers are the
controller's: state update (history push), inference (policy forward), data saving
(replay-buffer append on the host) and end to end (measurement available -> command
written to a host buffer, everything in between included).  The integrator row runs
through the same loop (k = 1, same saving).  ``train_s_per_episode`` is one training
round with the paper's K_d = 30 / K_p = 15 steps (64 filters, ensemble 5, batch 32,
H = 4) for that k, measured with ``train_steps`` steps of each kind and scaled.
"""

from __future__ import annotations

import os
import time

import torch

from ..agent.inference import PolicyController
from ..agent.timing import LatencyRecorder, latency_stats
from ..control.integrator import IntegratorController
from ..learning.config import get_preset
from ..learning.models import Policy
from ..learning.replay import Batch, EpisodeBuffer
from ..learning.trainer import Trainer
from ..loop import ControlLoop
from .bench_sim import machine_info

__all__ = ["StubPlant", "bench_latency", "HISTORIES"]

HISTORIES = (4, 8, 16, 32, 64, 128)


class StubPlant:
    """A plant that answers instantly with precomputed observations (cycled)."""

    def __init__(self, grid, n: int = 64, device="cpu", seed: int = 0, scale: float = 0.05):
        self.grid = grid
        self.batch = 1
        self.device = torch.device(device)
        g = torch.Generator().manual_seed(seed)
        mask = grid.mask.to(torch.float32)
        self._obs = (torch.randn((n, 1) + tuple(grid.shape), generator=g) * scale * mask).to(self.device)
        self._i = 0

    def reset(self, seed: int | None = 0) -> torch.Tensor:
        self._i = 0
        return self._obs[0]

    def step(self, command: torch.Tensor) -> torch.Tensor:
        self._i = (self._i + 1) % self._obs.shape[0]
        return self._obs[self._i]


def _ghost_grid(scenario: str):
    from ..sim import AOSystem, get_scenario

    sc = get_scenario(scenario)
    plant = AOSystem(sc)
    return plant.grid, sc.control.n_modes


def _measure(loop: ControlLoop, ctrl, buffer: EpisodeBuffer, frames: int, episode: int, warmup: int) -> dict:
    loop.reset(0)
    buffer.begin_episode(loop.latest_obs)
    loop.run(ctrl, warmup, recorder=buffer, metrics=False)  # warm-up: allocator, kernels, trace
    buffer.end_episode()
    rec = LatencyRecorder(frames)
    left = frames
    while left > 0:
        n = min(episode, left)
        buffer.begin_episode(loop.latest_obs)
        loop.run(ctrl, n, recorder=buffer, metrics=False, stamper=rec)
        buffer.end_episode()
        left -= n
    return latency_stats(rec)


def _train_time(k: int, grid, projector, device: str, steps: int) -> dict:
    cfg = get_preset("paper", [f"mdp.n_history={k}", f'device.training="{device}"'])
    tr = Trainer(cfg, grid.mask, projector, skip_gain=0.3, seed=0)
    tr.set_scales(0.05, 0.02)
    g = torch.Generator().manual_seed(0)
    bs, m = cfg.training.batch_size, cfg.nn.ensemble_size
    mask = grid.mask.to(torch.float32)
    shape = tuple(grid.shape)
    states = torch.randn((bs * m, 2 * k + 1) + shape, generator=g) * 0.05 * mask
    batch = Batch((states, torch.randn((bs * m,) + shape, generator=g) * 0.02 * mask,
                   torch.randn((bs * m,) + shape, generator=g) * 0.05 * mask))

    def timed(fn):
        fn()  # first call: allocations, algorithm selection
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        for _ in range(steps):
            fn()
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        return (time.perf_counter() - t0) / steps

    d = timed(lambda: tr.dynamics_step(batch))
    p = timed(lambda: tr.policy_step(states[:bs]))
    kd, kp = cfg.training.dynamics_steps, cfg.training.policy_steps
    return {"dynamics_step_s": d, "policy_step_s": p, "train_s_per_episode": kd * d + kp * p}


def bench_latency(device: str = "cpu", frames: int = 10000, histories=HISTORIES, filters: int = 64,
                  compile: str = "none", train_steps: int = 1, train_device: str | None = None,
                  scenario: str = "ghost-like", episode_length: int = 500, warmup: int = 300,
                  integrator: bool = True, log=None) -> dict:
    """Latency table rows (integrator first, then each k); see the module docstring."""
    log = log or (lambda m: None)
    dev = torch.device(device)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise RuntimeError(f"device {device} requested but CUDA is not available")
    grid, n_modes = _ghost_grid(scenario)
    projector = grid.projector(n_modes)
    plant = StubPlant(grid, device=dev)
    rows = []
    load_before = os.getloadavg()
    if integrator:
        loop = ControlLoop(plant, k=1, device=dev)
        buf = EpisodeBuffer(2, episode_length, grid.shape, 1)
        st = _measure(loop, IntegratorController(0.5), buf, frames, episode_length, warmup)
        rows.append({"controller": "integrator", "history": None, **st, "train_s_per_episode": None})
        log(f"integrator: p50 {st['p50_us']:.0f} us, p99 {st['p99_us']:.0f} us")
    for k in histories:
        pol = Policy(grid.mask, k, projector, filters, 0.2, 0.3)
        with torch.no_grad():  # a trained-looking policy (the untrained one has a zero last layer)
            pol.conv3.weight.normal_(0, 0.01)
        ctrl = PolicyController(pol, dev, compile=compile)
        loop = ControlLoop(plant, k=k, device=dev)
        buf = EpisodeBuffer(2, episode_length, grid.shape, k)
        st = _measure(loop, ctrl, buf, frames, episode_length, warmup)
        row = {"controller": "cnn", "history": k, "filters": filters, "backend": ctrl.backend, **st}
        if train_steps > 0:
            row.update(_train_time(k, grid, projector, train_device or device, train_steps))
        else:
            row["train_s_per_episode"] = None
        rows.append(row)
        log(f"k={k}: p50 {st['p50_us']:.0f} us, p99 {st['p99_us']:.0f} us, inference {st['inference_us']:.0f} us"
            + (f", training {row['train_s_per_episode']:.2f} s/episode" if row.get("train_s_per_episode") else ""))
    return {
        "device": str(dev), "train_device": train_device or device, "frames": frames, "filters": filters,
        "grid": list(grid.shape), "n_valid": grid.n_valid, "compile": compile, "train_steps": train_steps,
        "train_note": (f"training time measured with {train_steps} dynamics + {train_steps} policy steps "
                       "(after one untimed step each), scaled to K_d=30, K_p=15" if train_steps else "not measured"),
        "loadavg_before": list(load_before), "loadavg_after": list(os.getloadavg()),
        "rows": rows, **machine_info(),
    }


def format_table(out: dict) -> str:
    """The rows as a text table like the paper's Tables 3-4 (µs; training in s)."""
    def f(v, fmt="{:8.0f}"):
        return f"{'-':>8}" if v is None else fmt.format(v)

    lines = [f"latency on {out['device']} ({out['frames']} frames per row, {out['filters']} filters, "
             f"{out['grid'][0]}x{out['grid'][1]} actuators, load {out['loadavg_before'][0]:.1f})",
             f"{'':>10} {'k':>4} {'p50':>8} {'p99':>8} {'p99.9':>8} {'max':>8} {'jitter':>8} "
             f"{'infer':>8} {'state':>8} {'save':>8} {'train s':>8}"]
    for r in out["rows"]:
        lines.append(f"{r['controller']:>10} {('-' if r['history'] is None else r['history']):>4} {f(r['p50_us'])} "
                     f"{f(r['p99_us'])} {f(r['p999_us'])} {f(r['max_us'])} {f(r['jitter_us'])} "
                     f"{f(r['inference_us'])} {f(r['state_us'])} {f(r['save_us'])} "
                     f"{f(r.get('train_s_per_episode'), '{:8.2f}')}")
    return "\n".join(lines)
