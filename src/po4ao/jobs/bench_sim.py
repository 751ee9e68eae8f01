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

__all__ = ["bench_sim", "machine_info", "loop_fps"]


def machine_info() -> dict:
    """Machine description recorded with every benchmark."""
    return {
        "machine": platform.machine(), "processor": platform.processor() or platform.machine(),
        "cpu_threads": torch.get_num_threads(), "torch": torch.__version__,
        "date": time.strftime("%Y-%m-%d"),
    }


def loop_fps(plant, frames: int, seed: int = 0, gain: float = 0.3, warmup: int = 50) -> float:
    """Closed-loop frames per second (integrator, metrics recorded) on ``plant``."""
    loop = ControlLoop(plant)
    loop.reset(seed)
    ctrl = IntegratorController(gain)
    loop.run(ctrl, warmup)
    res = loop.run(ctrl, frames)
    return frames / res.wall_s


def bench_sim(scenario, batch: int = 8, frames: int = 2000, device="cpu", backend: str = "embedded") -> dict:
    """Frames per second of one system, of a batch, and of OOPAO on the matching system.

    Every number comes from the same process, one after the other, so ratios are
    meaningful on a noisy machine.
    """
    out = {"scenario": scenario.name, "backend": backend, "frames": frames, **machine_info()}
    one = make_plant(scenario, backend, batch=1, device=device)
    out["frames_per_s"] = loop_fps(one, frames)
    if backend == "embedded":
        many = make_plant(scenario, backend, batch=batch, device=device)
        fps_b = loop_fps(many, max(frames // batch, 100))
        out["batch"] = batch
        out["total_frames_per_s"] = fps_b * batch
        out["batch_gain"] = out["total_frames_per_s"] / out["frames_per_s"]
        if importlib.util.find_spec("OOPAO") is None:
            out["oopao_frames_per_s"] = None
        else:
            with contextlib.redirect_stdout(io.StringIO()):
                ref = make_plant(scenario, "oopao", batch=1, device="cpu")
            n = max(100, frames // 10)
            out["oopao_frames_per_s"] = loop_fps(ref, n, warmup=10)
            out["speedup"] = out["frames_per_s"] / out["oopao_frames_per_s"]
    return out
