"""``po4ao bench train``: seconds per gradient step, grouped ensemble vs a loop over members."""

from __future__ import annotations

import time

import torch

from ..bench import machine_info
from ..sim import AOSystem, get_scenario
from .config import get_preset
from .replay import Batch
from .trainer import Trainer

__all__ = ["bench_train"]


def _time(fn, steps: int) -> float:
    fn()  # warm-up (allocations, kernel selection)
    t0 = time.perf_counter()
    for _ in range(steps):
        fn()
    return (time.perf_counter() - t0) / steps


def bench_train(presets=None, steps: int = 5, scenario_name: str = "ghost-like", device="cpu") -> dict:
    """Time dynamics and policy steps per preset, with the grouped ensemble and with a member loop.

    Synthetic windows of the scenario's geometry are used (the cost does not depend on
    the data).  Both variants run in the same process, one after the other.
    """
    presets = presets or ["paper", "cpu"]
    plant = AOSystem(get_scenario(scenario_name))
    grid = plant.grid
    rows = []
    for name in presets:
        cfg = get_preset(name, [f'device.training="{device}"'])
        k = cfg.mdp.n_history
        tr = Trainer(cfg, grid.mask, grid.projector(plant.n_modes), skip_gain=0.3, seed=0)
        tr.set_scales(0.05, 0.02)
        g = torch.Generator().manual_seed(0)
        bs, m = cfg.training.batch_size, cfg.nn.ensemble_size
        mask = grid.mask.float()
        states = torch.randn((bs * m, 2 * k + 1) + grid.shape, generator=g) * 0.05 * mask
        batch = Batch((states, torch.randn((bs * m,) + grid.shape, generator=g) * 0.02 * mask,
                       torch.randn((bs * m,) + grid.shape, generator=g) * 0.05 * mask))
        row = {"preset": name, "n_history": k, "filters": cfg.nn.filters, "ensemble_size": m,
               "batch_size": bs, "horizon": cfg.mdp.horizon, "device": device}
        for impl in ("grouped", "loop"):
            tr.dynamics.member_loop = impl == "loop"
            d = _time(lambda: tr.dynamics_step(batch), steps)
            p = _time(lambda: tr.policy_step(states[:bs]), steps)
            suffix = "" if impl == "grouped" else "_loop"
            row[f"dynamics_step{suffix}_s"] = d
            row[f"policy_step{suffix}_s"] = p
        tr.dynamics.member_loop = False
        row["ensemble_speedup"] = row["dynamics_step_loop_s"] / row["dynamics_step_s"]
        row["policy_ensemble_speedup"] = row["policy_step_loop_s"] / row["policy_step_s"]
        row["train_s_per_episode"] = (cfg.training.dynamics_steps * row["dynamics_step_s"]
                                      + cfg.training.policy_steps * row["policy_step_s"])
        rows.append(row)
    return {"scenario": scenario_name, "steps": steps, "rows": rows, **machine_info()}
