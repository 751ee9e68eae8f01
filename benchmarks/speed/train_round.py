"""The cpu preset's training round (K_d dynamics + K_p policy steps) on ghost-like, one core.

Budget: one 500-frame episode at 350 Hz, 1.43 s (issue 12, deliverable 4).  The round of
:meth:`po4ao.learning.trainer.Trainer.episode_round` (sampling included) runs on windows of
a realistic replay: a full warm-up buffer (10 episodes) and a replay buffer of 20 episodes
of the cpu preset's sizes (50 slots, k = 16), filled with spatially smooth AR(1) data of
the ghost-like scales on the 24x24 grid (484 valid actuators).  The cost does not depend on
the values.

Variants, interleaved round by round in one process (each its own trainer, same seed):

* ``reference``: the code as it was: rollouts that shift the state and re-run both
  networks every step (``Trainer.fast_rollout = False``), windows gathered by
  ``StateLayout.windows`` (two-index advanced indexing);
* ``optimized``: the default (split first layers, row gather): equal within float rounding;
* ``optimized+bf16``: the same under bfloat16 autocast (``Trainer(precision="bf16")``), an
  option: the training trajectory changes beyond rounding.

It also counts the round's arithmetic (``torch.utils.flop_counter``) and measures this
core's fp32 peak (a 1024^3 float32 product): their ratio is the shortest fp32 round any
kernel could run, and the budget's GFLOP/s as a fraction of that peak says how far from
the hardware the target sits.

Two conditions: ``alone`` (one thread, pinned to core 0 where there are 2+ cores) and
``busy`` (a second process spins a control-like load, a small policy forward in a loop,
pinned to core 1).  Prints a markdown table (median seconds per round and per step) and
one JSON line.

    python benchmarks/speed/train_round.py [--rounds 5] [--conditions alone busy] [--variants ...]
"""

from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):  # one core, before numpy loads
    os.environ.setdefault(_v, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import multiprocessing as mp  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402
import types  # noqa: E402

import torch  # noqa: E402
import torch.nn.functional as F  # noqa: E402

BUDGET_S = 500 / 350.0
VARIANTS = ("reference", "optimized", "optimized+bf16")


def _smooth_ar1(
    buf, n_episodes: int, scale: float, act_scale: float, mask: torch.Tensor, seed: int, leak: float = 0.99
) -> None:
    """Fill ``n_episodes`` complete episodes with AR(1) (0.95), 3x3-smoothed images (and, for a
    buffer that records them, the commands the actions integrate to, ``v <- l v + a``)."""
    g = torch.Generator().manual_seed(seed)
    kern = torch.full((1, 1, 3, 3), 1.0 / 9.0)
    for _ in range(n_episodes):
        noise = torch.randn((buf.T + 1, 1) + buf.shape, generator=g)
        noise = F.conv2d(noise, kern, padding=1)[:, 0]
        obs = torch.empty_like(noise)
        obs[0] = noise[0]
        for t in range(1, buf.T + 1):
            obs[t] = 0.95 * obs[t - 1] + 0.31 * noise[t]
        obs = obs * scale * mask
        act = (0.3 * obs[1:] + 0.2 * scale * torch.randn((buf.T,) + buf.shape, generator=g)) * mask * act_scale / scale
        rec = buf.cmd is not None
        v = torch.zeros_like(obs[0])
        buf.begin_episode(obs[0], v if rec else None)
        for t in range(buf.T):
            v = leak * v + act[t]
            buf.append(act[t], obs[t + 1], v if rec else None)
        buf.end_episode()


def _busy(stop, core: int | None) -> None:
    """A control-like load on another core: a 16-filter policy forward on 24x24, in a loop."""
    torch.set_num_threads(1)
    if core is not None:
        os.sched_setaffinity(0, {core})
    x = torch.randn(1, 33, 24, 24).contiguous(memory_format=torch.channels_last)
    w1 = torch.randn(16, 33, 3, 3).contiguous(memory_format=torch.channels_last)
    w2 = torch.randn(16, 16, 3, 3).contiguous(memory_format=torch.channels_last)
    while not stop.is_set():
        for _ in range(100):
            F.conv2d(F.leaky_relu(F.conv2d(x, w1, padding=1)), w2, padding=1)


def _setup(cores: list[int], preset: str = "cpu"):
    from po4ao.control.linear import modal_basis
    from po4ao.learning.config import get_preset
    from po4ao.learning.replay import EpisodeBuffer, ReplayMixture
    from po4ao.sim import AOSystem, get_scenario

    plant = AOSystem(get_scenario("ghost-like"))
    grid = plant.grid
    cfg = get_preset(preset)
    k, t_len = cfg.mdp.n_history, cfg.rl.episode_length
    mask = grid.mask.float()
    rec = cfg.nn.linear_path_levels > 0  # a path that reads the DM command: buffers record it
    warm = EpisodeBuffer(cfg.replay.warmup_buffer_episodes, t_len, grid.shape, k, commands=rec)
    replay = EpisodeBuffer(cfg.replay.replay_episodes, t_len, grid.shape, k, commands=rec)
    _smooth_ar1(warm, cfg.replay.warmup_buffer_episodes, 0.05, 0.02, mask, 1, cfg.integrator.leak)
    _smooth_ar1(replay, 20, 0.05, 0.02, mask, 2, cfg.integrator.leak)
    modes = modal_basis(grid, plant.n_modes)[0].to(torch.float32) if cfg.nn.linear_path else None
    return (
        cfg,
        grid,
        grid.projector(plant.n_modes),
        warm,
        replay,
        ReplayMixture(warm, replay, cfg.replay.warmup_fraction),
        modes,
    )


def _trainers(cfg, grid, projector, warm, variants, modes=None):
    from po4ao.learning.trainer import Trainer

    out = {}
    for v in variants:
        tr = Trainer(
            cfg,
            grid.mask,
            projector,
            skip_gain=0.3,
            seed=0,
            modes=modes,
            fast_rollout=(v != "reference"),
            precision="bf16" if v.endswith("bf16") else "fp32",
        )
        tr.fit_scales(warm)
        if tr.policy.lin_weight is not None:  # a fitted-looking path (its cost does not depend on the values)
            with torch.no_grad():
                tr.policy.lin_weight.normal_(0, 1e-3, generator=torch.Generator().manual_seed(3))
        out[v] = tr
    return out


def _reference_sampling(buffers):
    """Make the buffers gather windows as before (``StateLayout.windows``); returns an undo."""
    for b in buffers:
        b.windows = types.MethodType(lambda self, e, t: self.layout.windows(self.obs, self.act, e, t), b)
    return lambda: [vars(b).pop("windows", None) for b in buffers]


def _accuracy(trainers, data) -> dict:
    """Rollout loss and gradient of each variant vs the reference on one batch, same weights."""
    ref = trainers.get("reference")
    if ref is None:
        return {}
    batch = data.sample(ref.cfg.training.batch_size, torch.Generator().manual_seed(7))
    states = batch.states
    commands = batch.commands if getattr(ref.policy, "lin_command", False) else None
    out = {}

    def lg(tr):
        tr.policy.zero_grad(set_to_none=True)
        with tr._autocast():
            loss = tr.rollout_loss(states, commands).float()
        grads = torch.autograd.grad(loss, [p for p in tr.policy.parameters() if p.requires_grad])
        return float(loss.detach()), torch.cat([g.flatten() for g in grads])

    l0, g0 = lg(ref)
    for v, tr in trainers.items():
        if v == "reference":
            continue
        tr.policy.load_state_dict(ref.policy.state_dict())
        tr.dynamics.load_state_dict(ref.dynamics.state_dict())
        lv, gv = lg(tr)
        out[v] = {
            "loss_rel_diff": abs(lv - l0) / abs(l0),
            "grad_rel_diff": float((gv - g0).norm() / g0.norm().clamp_min(1e-30)),
        }
    return out


def _sgemm_gflops(n: int = 1024, reps: int = 10) -> float:
    """This core's practical fp32 peak: a square float32 matrix product, one thread (median)."""
    a, b = torch.randn(n, n), torch.randn(n, n)
    ts = []
    for _ in range(reps + 2):
        t0 = time.perf_counter()
        a @ b
        ts.append(time.perf_counter() - t0)
    return 2 * n**3 / statistics.median(ts[2:]) / 1e9


def _round_flops(trainer, data) -> tuple[float, float]:
    """FLOPs of one dynamics step and one policy step (``torch.utils.flop_counter``: convolutions,
    products, their gradients; elementwise work uncounted)."""
    from torch.utils.flop_counter import FlopCounterMode

    bs, m = trainer.cfg.training.batch_size, trainer.dynamics.members
    batch = data.sample(bs * m, torch.Generator().manual_seed(11))
    with FlopCounterMode(display=False) as fc:
        trainer.dynamics_step(batch)
    fd = fc.get_total_flops()
    batch = data.sample(bs, torch.Generator().manual_seed(12))
    with FlopCounterMode(display=False) as fc:
        trainer.policy_step(batch.states, batch.commands if getattr(trainer.policy, "lin_command", False) else None)
    return float(fd), float(fc.get_total_flops())


def run(rounds: int, conditions, variants, preset: str = "cpu") -> dict:
    torch.set_num_threads(1)
    cores = sorted(os.sched_getaffinity(0))
    main_core = cores[0] if len(cores) >= 2 else None
    other_core = cores[1] if len(cores) >= 2 else None
    cfg, grid, projector, warm, replay, data, modes = _setup(cores, preset)
    trainers = _trainers(cfg, grid, projector, warm, variants, modes)
    accuracy = _accuracy(trainers, data)
    if main_core is not None:
        os.sched_setaffinity(0, {main_core})
    # the round's arithmetic against this core's peak: the least time any fp32 kernel could take
    kd, kp = cfg.training.dynamics_steps, cfg.training.policy_steps
    probe = _trainers(cfg, grid, projector, warm, ["optimized"], modes)["optimized"]
    fd, fp = _round_flops(probe, data)
    peak = _sgemm_gflops()
    floor = {
        "dynamics_step_gflop": fd / 1e9,
        "policy_step_gflop": fp / 1e9,
        "round_gflop": (kd * fd + kp * fp) / 1e9,
        "sgemm_gflops": peak,
        "round_floor_s": (kd * fd + kp * fp) / 1e9 / peak,
        "needed_gflops": (kd * fd + kp * fp) / 1e9 / BUDGET_S,
    }
    results = {}
    for cond in conditions:
        stop, proc = None, None
        if cond == "busy":
            ctx = mp.get_context("spawn")
            stop = ctx.Event()
            proc = ctx.Process(target=_busy, args=(stop, other_core), daemon=True)
            proc.start()
            time.sleep(1.0)
        try:
            times = {v: [] for v in variants}
            for r in range(rounds + 1):  # round 0 warms up (allocations, kernel selection)
                for v in variants:
                    undo = _reference_sampling([warm, replay]) if v == "reference" else None
                    try:
                        st = trainers[v].episode_round(data)
                    finally:
                        if undo:
                            undo()
                    if r:
                        times[v].append(st)
        finally:
            if proc is not None:
                stop.set()
                proc.join(5)
                if proc.is_alive():
                    proc.terminate()
        kd, kp = cfg.training.dynamics_steps, cfg.training.policy_steps
        for v, sts in times.items():
            med = lambda key: statistics.median(s[key] for s in sts)  # noqa: E731
            results[(cond, v)] = {
                "round_s": med("train_s"),
                "round_min_s": min(s["train_s"] for s in sts),
                "dynamics_step_ms": 1e3 * med("dynamics_s") / kd,
                "policy_step_ms": 1e3 * med("policy_s") / kp,
                "dynamics_loss": sts[-1]["dynamics_loss"],
                "policy_loss": sts[-1]["policy_loss"],
            }
    ref_of = {c: results.get((c, "reference"), {}).get("round_s") for c in conditions}
    rows = []
    for (cond, v), res in results.items():
        res.update(
            condition=cond,
            variant=v,
            speedup=(ref_of[cond] / res["round_s"]) if ref_of[cond] else None,
            fits_budget=res["round_s"] <= BUDGET_S,
        )
        rows.append(res)
    return {
        "benchmark": "train_round",
        "preset": preset,
        "scenario": "ghost-like",
        "rounds": rounds,
        "K_d": cfg.training.dynamics_steps,
        "K_p": cfg.training.policy_steps,
        "budget_s": BUDGET_S,
        "threads": torch.get_num_threads(),
        "pinned_core": main_core,
        "busy_core": other_core,
        "loadavg_before_after": None,
        "accuracy_vs_reference": accuracy,
        "rows": rows,
        "floor": floor,
        "torch": torch.__version__,
        "bf16_supported": bool(torch.ops.mkldnn._is_mkldnn_bf16_supported()),
    }


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--preset", default="cpu", help="cpu (default) or cpu-path (k = 24 and the fitted linear path)")
    ap.add_argument("--conditions", nargs="+", default=["alone", "busy"], choices=["alone", "busy"])
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    a = ap.parse_args(argv)
    load0 = os.getloadavg()
    out = run(a.rounds, a.conditions, a.variants, a.preset)
    out["loadavg_before_after"] = [round(load0[0], 2), round(os.getloadavg()[0], 2)]
    print(
        f"{out['preset']} preset round (K_d={out['K_d']} + K_p={out['K_p']}), ghost-like 24x24, 1 thread, "
        f"budget {BUDGET_S:.2f} s; load average {out['loadavg_before_after'][0]} -> {out['loadavg_before_after'][1]}"
    )
    print()
    print(
        "| condition | variant | round s (median) | round s (min) | dynamics step ms | policy step ms | vs reference | ≤ 1.43 s |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for r in out["rows"]:
        sp = f"{r['speedup']:.2f}x" if r["speedup"] else "-"
        print(
            f"| {r['condition']} | {r['variant']} | {r['round_s']:.3f} | {r['round_min_s']:.3f} | "
            f"{r['dynamics_step_ms']:.1f} | {r['policy_step_ms']:.1f} | {sp} | {'yes' if r['fits_budget'] else 'no'} |"
        )
    for v, acc in out["accuracy_vs_reference"].items():
        print(
            f"\n{v} vs reference (same weights, one batch): rollout loss rel. diff {acc['loss_rel_diff']:.2e}, "
            f"policy gradient rel. diff {acc['grad_rel_diff']:.2e}"
        )
    f = out["floor"]
    fp32 = [r for r in out["rows"] if r["variant"] == "optimized" and r["condition"] == "alone"]
    got = f" (the fp32 round alone: {f['round_gflop'] / fp32[0]['round_s']:.0f} GFLOP/s)" if fp32 else ""
    print(
        f"\nArithmetic: {f['round_gflop']:.1f} GFLOP per round (dynamics step {f['dynamics_step_gflop']:.2f}, "
        f"policy step {f['policy_step_gflop']:.2f}); this core's fp32 sgemm peak {f['sgemm_gflops']:.0f} GFLOP/s, "
        f"so no fp32 round is shorter than {f['round_floor_s']:.2f} s; the budget needs "
        f"{f['needed_gflops']:.0f} GFLOP/s sustained, "
        f"{f['needed_gflops'] / f['sgemm_gflops']:.0%} of that peak{got}."
    )
    print()
    print(json.dumps(out))


if __name__ == "__main__":
    main()
