"""``po4ao bench train``: seconds per gradient step, grouped ensemble vs a loop over members.

Also per preset: the policy step with the reference rollout (``policy_step_reference_s``,
state shifted and both networks re-run per step) against the default split rollout, and
both steps under the bfloat16 autocast option (``*_bf16_s``).  The whole cpu-preset round
with sampling, side by side and with a second core busy: ``benchmarks/speed/train_round.py``.
"""

from __future__ import annotations

import time
import types

import torch
import torch.nn.functional as F

from ..learning.config import get_preset
from ..learning.models import EnsembleDynamics
from ..learning.replay import Batch
from ..learning.trainer import Trainer
from ..sim import AOSystem, get_scenario
from .bench_sim import machine_info

__all__ = ["bench_train", "ensemble_forward_loop"]


def ensemble_forward_loop(dyn: EnsembleDynamics, state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
    """``dyn(state, action)`` with a Python loop over the members (the comparison point).

    Uses member ``i``'s slice of every grouped convolution; shows what evaluating the
    ensemble as one grouped convolution saves.
    """
    x = torch.cat([dyn._normalise_state(state), (action / dyn.act_scale).unsqueeze(-3)], dim=-3)
    s, f = dyn.leaky_slope, dyn.filters
    outs = []
    for i in range(dyn.members):
        xi = (x if x.ndim == 4 else x[:, i]).contiguous(memory_format=torch.channels_last)
        y = F.leaky_relu(
            F.conv2d(xi, dyn.conv1.weight[i * f : (i + 1) * f], dyn.conv1.bias[i * f : (i + 1) * f], padding=1), s
        )
        y = F.leaky_relu(
            F.conv2d(y, dyn.conv2.weight[i * f : (i + 1) * f], dyn.conv2.bias[i * f : (i + 1) * f], padding=1), s
        )
        outs.append(F.conv2d(y, dyn.conv3.weight[i : i + 1], dyn.conv3.bias[i : i + 1], padding=1))
    y = torch.cat(outs, 1) * dyn.obs_scale
    if dyn.predict_delta:
        o_t = dyn.layout.latest_obs(state)
        y = y + (o_t.unsqueeze(1) if o_t.ndim == 3 else o_t)
    return y * dyn.mask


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
        batch = Batch(
            (
                states,
                torch.randn((bs * m,) + grid.shape, generator=g) * 0.02 * mask,
                torch.randn((bs * m,) + grid.shape, generator=g) * 0.05 * mask,
            )
        )
        row = {
            "preset": name,
            "n_history": k,
            "filters": cfg.nn.filters,
            "ensemble_size": m,
            "batch_size": bs,
            "horizon": cfg.mdp.horizon,
            "device": device,
        }
        for impl in ("grouped", "loop"):
            # the loop variant replaces this instance's forward for the timing only (the trainer
            # then takes its reference paths, which call forward)
            if impl == "loop":
                tr.dynamics.forward = types.MethodType(ensemble_forward_loop, tr.dynamics)
            d = _time(lambda: tr.dynamics_step(batch), steps)
            p = _time(lambda: tr.policy_step(states[:bs]), steps)
            suffix = "" if impl == "grouped" else "_loop"
            row[f"dynamics_step{suffix}_s"] = d
            row[f"policy_step{suffix}_s"] = p
        del tr.dynamics.forward  # the class's forward again
        tr.fast_rollout = False  # the rollout as it was: shift the state, re-run both networks per step
        row["policy_step_reference_s"] = _time(lambda: tr.policy_step(states[:bs]), steps)
        tr.fast_rollout = True
        tr.precision = "bf16"  # the bfloat16 autocast option (Trainer(precision="bf16"))
        row["dynamics_step_bf16_s"] = _time(lambda: tr.dynamics_step(batch), steps)
        row["policy_step_bf16_s"] = _time(lambda: tr.policy_step(states[:bs]), steps)
        tr.precision = "fp32"
        row["split_rollout_speedup"] = row["policy_step_reference_s"] / row["policy_step_s"]
        row["train_s_per_episode_bf16"] = (
            cfg.training.dynamics_steps * row["dynamics_step_bf16_s"]
            + cfg.training.policy_steps * row["policy_step_bf16_s"]
        )
        row["ensemble_speedup"] = row["dynamics_step_loop_s"] / row["dynamics_step_s"]
        row["policy_ensemble_speedup"] = row["policy_step_loop_s"] / row["policy_step_s"]
        row["train_s_per_episode"] = (
            cfg.training.dynamics_steps * row["dynamics_step_s"] + cfg.training.policy_steps * row["policy_step_s"]
        )
        rows.append(row)
    return {"scenario": scenario_name, "steps": steps, "rows": rows, **machine_info()}
