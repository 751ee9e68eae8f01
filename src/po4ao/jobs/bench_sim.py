"""Side-by-side benchmarks of the simulator (``po4ao bench sim``)."""

from __future__ import annotations

import contextlib
import importlib.util
import io
import platform
import time

import torch

from ..backends import make_plant
from ..control.integrator import IntegratorController
from ..loop import ControlLoop

__all__ = ["bench_sim", "machine_info", "loop_fps", "loop_wall_s"]


def machine_info() -> dict:
    """Machine description recorded with every benchmark."""
    return {
        "machine": platform.machine(),
        "processor": platform.processor() or platform.machine(),
        "cpu_threads": torch.get_num_threads(),
        "torch": torch.__version__,
        "date": time.strftime("%Y-%m-%d"),
    }


def loop_wall_s(plant, frames: int, seed: int = 0, gain: float = 0.3, warmup: int = 50) -> float:
    """Seconds of ``frames`` closed-loop frames (integrator, metrics recorded) on ``plant``, after ``warmup``."""
    loop = ControlLoop(plant)
    loop.reset(seed)
    ctrl = IntegratorController(gain)
    loop.run(ctrl, warmup)
    return loop.run(ctrl, frames).wall_s


def loop_fps(plant, frames: int, seed: int = 0, gain: float = 0.3, warmup: int = 50) -> float:
    """Closed-loop frames per second (integrator, metrics recorded) on ``plant``."""
    return frames / loop_wall_s(plant, frames, seed, gain, warmup)


def bench_sim(
    scenario, batch: int = 8, frames: int = 2000, device="cpu", backend: str = "embedded", options: dict | None = None
) -> dict:
    """Frames per second of one system, of a batch, and of OOPAO on the matching system.

    Every number comes from the same process, one after the other, so ratios are
    meaningful on a noisy machine.
    """
    out = {"scenario": scenario.name, "backend": backend, "frames": frames, **machine_info()}
    one = make_plant(scenario, backend, batch=1, device=device, options=options)
    out["kernel"] = getattr(one, "kernel", None)  # the embedded simulator's frame: numba or torch
    out["wall_s"] = loop_wall_s(one, frames)
    out["frames_per_s"] = frames / out["wall_s"]
    if backend == "embedded":
        many = make_plant(scenario, backend, batch=batch, device=device, options=options)
        out["batch"] = batch
        out["batch_frames"] = max(frames // batch, 100)  # loop frames, each steps every system of the batch
        out["batch_wall_s"] = loop_wall_s(many, out["batch_frames"])
        fps_b = out["batch_frames"] / out["batch_wall_s"]
        out["total_frames_per_s"] = fps_b * batch
        out["batch_gain"] = out["total_frames_per_s"] / out["frames_per_s"]
        if importlib.util.find_spec("OOPAO") is None:
            out["oopao_frames_per_s"] = None
        else:
            with contextlib.redirect_stdout(io.StringIO()):
                ref = make_plant(scenario, "oopao", batch=1, device="cpu")
            out["oopao_frames"] = max(100, frames // 10)
            out["oopao_wall_s"] = loop_wall_s(ref, out["oopao_frames"], warmup=10)
            out["oopao_frames_per_s"] = out["oopao_frames"] / out["oopao_wall_s"]
            out["speedup"] = out["frames_per_s"] / out["oopao_frames_per_s"]
    return out
