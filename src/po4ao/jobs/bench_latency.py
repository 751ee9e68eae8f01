"""``po4ao bench latency``: the paper's Tables 3-4 for this machine.

The controller path is measured through the real :class:`~po4ao.loop.ControlLoop` with
a plant stub that returns precomputed observations instantly, so the numbers are the
controller's: state update (history push), inference (policy forward), data saving
(replay-buffer append on the host) and end to end (measurement available -> command
written to a host buffer, everything in between included).  The integrator row runs
through the same loop (k = 1, same saving).  ``train_s_per_episode`` is one training
round with the paper's K_d = 30 / K_p = 15 steps (64 filters, ensemble 5, batch 32,
H = 4) for that k, measured with ``train_steps`` steps of each kind and scaled.

``bench_latency_rtc`` (``po4ao bench latency --backend rtc``) measures the same loop
through shared memory, the paper's way (Table 4: from the residual written by the RTC to
the command written to the DM stream, both read from the streams' own time stamps),
against ``po4ao bench-emulator`` in its own process (or a bench given by its bench file),
with the per-stage split (read, state update, inference, save, write) and jitter, and
the in-process rows of the same grid measured in the same run beside it.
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

__all__ = ["StubPlant", "bench_latency", "bench_latency_rtc", "format_table", "format_rtc_markdown", "HISTORIES"]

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
    batch = Batch(
        (
            states,
            torch.randn((bs * m,) + shape, generator=g) * 0.02 * mask,
            torch.randn((bs * m,) + shape, generator=g) * 0.05 * mask,
        )
    )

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


def bench_latency(
    device: str = "cpu",
    frames: int = 10000,
    histories=HISTORIES,
    filters: int = 64,
    compile: str = "none",
    train_steps: int = 1,
    train_device: str | None = None,
    scenario: str = "ghost-like",
    episode_length: int = 500,
    warmup: int = 300,
    integrator: bool = True,
    log=None,
) -> dict:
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
        log(
            f"k={k}: p50 {st['p50_us']:.0f} us, p99 {st['p99_us']:.0f} us, inference {st['inference_us']:.0f} us"
            + (f", training {row['train_s_per_episode']:.2f} s/episode" if row.get("train_s_per_episode") else "")
        )
    return {
        "device": str(dev),
        "train_device": train_device or device,
        "frames": frames,
        "filters": filters,
        "grid": list(grid.shape),
        "n_valid": grid.n_valid,
        "compile": compile,
        "train_steps": train_steps,
        "train_note": (
            f"training time measured with {train_steps} dynamics + {train_steps} policy steps "
            "(after one untimed step each), scaled to K_d=30, K_p=15"
            if train_steps
            else "not measured"
        ),
        "loadavg_before": list(load_before),
        "loadavg_after": list(os.getloadavg()),
        "rows": rows,
        **machine_info(),
    }


def format_table(out: dict) -> str:
    """The rows as a text table like the paper's Tables 3-4 (µs; training in s)."""

    def f(v, fmt="{:8.0f}"):
        return f"{'-':>8}" if v is None else fmt.format(v)

    lines = [
        f"latency on {out['device']} ({out['frames']} frames per row, {out['filters']} filters, "
        f"{out['grid'][0]}x{out['grid'][1]} actuators, load {out['loadavg_before'][0]:.1f})",
        f"{'':>10} {'k':>4} {'p50':>8} {'p99':>8} {'p99.9':>8} {'max':>8} {'jitter':>8} "
        f"{'infer':>8} {'state':>8} {'save':>8} {'train s':>8}",
    ]
    for r in out["rows"]:
        lines.append(
            f"{r['controller']:>10} {('-' if r['history'] is None else r['history']):>4} {f(r['p50_us'])} "
            f"{f(r['p99_us'])} {f(r['p999_us'])} {f(r['max_us'])} {f(r['jitter_us'])} "
            f"{f(r['inference_us'])} {f(r['state_us'])} {f(r['save_us'])} "
            f"{f(r.get('train_s_per_episode'), '{:8.2f}')}"
        )
    return "\n".join(lines)


# ------------------------------------------------------------------------------ through shared memory
def _dist(x) -> dict:
    """p50/p99/p99.9/max/std/mean (µs) of the finite values of ``x``."""
    import numpy as np

    x = np.asarray(x, dtype=np.float64)
    x = x[np.isfinite(x)]
    if x.size == 0:
        return {
            "p50_us": None,
            "p99_us": None,
            "p999_us": None,
            "max_us": None,
            "jitter_us": None,
            "mean_us": None,
            "n": 0,
        }
    return {
        "p50_us": float(np.percentile(x, 50)),
        "p99_us": float(np.percentile(x, 99)),
        "p999_us": float(np.percentile(x, 99.9)),
        "max_us": float(x.max()),
        "jitter_us": float(x.std()),
        "mean_us": float(x.mean()),
        "n": int(x.size),
    }


def _measure_rtc(loop: ControlLoop, plant, ctrl, buffer: EpisodeBuffer, frames: int, episode: int, warmup: int) -> dict:
    """One row through shared memory: the loop's own stamps plus the plant's stream time stamps."""
    import numpy as np

    loop.reset(0)  # a live plant: the current frame
    buffer.begin_episode(loop.latest_obs)
    loop.run(ctrl, warmup, recorder=buffer, metrics=False)
    buffer.end_episode()
    rec = LatencyRecorder(frames)
    parts = {"end_to_end": [], "write": [], "read": []}
    left = frames
    while left > 0:
        n = min(episode, left)
        buffer.begin_episode(loop.latest_obs)
        plant.clear_timing()  # the episode boundary is not a frame: the first command has no end to end
        loop.run(ctrl, n, recorder=buffer, metrics=False, stamper=rec)
        for k, v in plant.latency_us().items():
            parts[k].append(v.copy())
        buffer.end_episode()
        left -= n
    loop_st = latency_stats(rec)
    cat = {k: np.concatenate(v) if v else np.zeros(0) for k, v in parts.items()}
    e2e = _dist(cat["end_to_end"])
    out = {"frames": int(loop_st["frames"]), "e2e_frames": e2e.pop("n"), **e2e}
    for k in ("read", "write"):
        d = _dist(cat[k])
        out[f"{k}_us"], out[f"{k}_p50_us"], out[f"{k}_p99_us"] = d["mean_us"], d["p50_us"], d["p99_us"]
    for k in ("inference", "command", "state", "save", "after_write"):
        for suffix in ("_us", "_p50_us", "_p99_us"):
            out[k + suffix] = loop_st[k + suffix]
    out["loop_p50_us"] = loop_st["p50_us"]  # the loop's part: observation returned -> command in host memory
    stages = sum(out[f"{k}_us"] or 0.0 for k in ("read", "state", "save", "inference", "command", "write"))
    out["other_us"] = (out["mean_us"] - stages) if out["mean_us"] is not None else None
    st = plant.reader.stats
    out.update({"dropped": int(st.dropped), "timeouts": int(st.timeouts), "torn": int(plant.stats.torn)})
    return out


def bench_latency_rtc(
    bench: str | None = None,
    scenario: str = "ghost-like",
    overrides=(),
    port: str = "isio",
    frames: int = 5000,
    histories=(4, 16, 32),
    filters: int = 64,
    compile: str = "none",
    episode_length: int = 500,
    warmup: int = 300,
    integrator: bool = True,
    spin_us: float = 0.0,
    seed: int = 0,
    inprocess: bool = True,
    log=None,
) -> dict:
    """Latency rows through shared memory (integrator, then each k) beside the in-process rows.

    Parameters
    ----------
    bench : str, optional
        Bench file of a running RTC; None starts ``po4ao bench-emulator`` (``scenario``,
        ``overrides``, ``port``, lockstep, ``spin_us``) on a temporary stream directory.
    inprocess : bool
        Also measure the in-process rows (:class:`StubPlant` on the same grid) in this run.

    Returns
    -------
    dict
        ``rows_shm`` and ``rows_inprocess`` (same controllers, same order), each row with
        ``p50_us`` ... ``jitter_us`` of the end to end and the per-stage means
        (``read_us``, ``state_us``, ``inference_us``, ``save_us``, ``write_us``; ``command_us``
        the integrator update and host copy; ``other_us`` the rest of the end to end:
        metrics, hooks, loop overhead), and the machine (load average before and after).
    """
    from ..rtc.emulator import EmulatorProcess
    from ..rtc.plant import RTCPlant

    log = log or (lambda m: None)
    load_before = os.getloadavg()
    emu = None
    capacity = max(int(episode_length), int(frames)) + 1
    plant = None
    try:
        if bench is None:
            emu = EmulatorProcess(scenario, overrides, seed=seed, port=port, spin_us=spin_us, idle_timeout_s=120)
            bench = str(emu.start())
            log(f"bench-emulator ({scenario}, {port}) in {emu.directory}")
        plant = RTCPlant(bench=bench, record_timing=capacity)
        plant.bench.timeout_s = max(plant.bench.timeout_s, 10.0)
        grid = plant.grid
        n_modes = grid.n_modes_available
        projector = grid.projector(n_modes)
        stub = StubPlant(grid)
        ctrls = []
        if integrator:
            ctrls.append(("integrator", None, lambda: IntegratorController(0.5)))
        for k in histories:

            def make(k=k):
                pol = Policy(grid.mask, k, projector, filters, 0.2, 0.3)
                with torch.no_grad():  # a trained-looking policy (the untrained one has a zero last layer)
                    pol.conv3.weight.normal_(0, 0.01, generator=torch.Generator().manual_seed(k))
                return PolicyController(pol, "cpu", compile=compile)

            ctrls.append(("cnn", k, make))
        rows_shm, rows_in = [], []
        for name, k, make in ctrls:
            kk = 1 if k is None else k
            ctrl = make()
            loop = ControlLoop(plant, k=kk, leak=0.99)
            buf = EpisodeBuffer(2, episode_length, grid.shape, kk)
            st = _measure_rtc(loop, plant, ctrl, buf, frames, episode_length, warmup)
            rows_shm.append({"controller": name, "history": k, **st})
            msg = (
                f"{name}{'' if k is None else f' k={k}'} (shm): end to end p50 {st['p50_us']:.0f} us, "
                f"p99 {st['p99_us']:.0f} us, jitter {st['jitter_us']:.0f} us"
            )
            if inprocess:
                ctrl = make()
                loop = ControlLoop(stub, k=kk, leak=0.99)
                buf = EpisodeBuffer(2, episode_length, grid.shape, kk)
                si = _measure(loop, ctrl, buf, frames, episode_length, warmup)
                rows_in.append({"controller": name, "history": k, **si})
                msg += f"; in-process p50 {si['p50_us']:.0f} us"
            log(msg)
        desc = plant.describe()
    finally:
        if plant is not None:
            plant.close()
        if emu is not None:
            emu.stop()
    return {
        "backend": "rtc",
        "port": port if emu is not None else plant.bench.port,
        "bench": None if emu else bench,
        "scenario": scenario if emu is not None else None,
        "emulator": emu is not None,
        "spin_us": spin_us,
        "frames": frames,
        "filters": filters,
        "compile": compile,
        "grid": list(grid.shape),
        "n_valid": grid.n_valid,
        "n_modes": n_modes,
        "histories": list(histories),
        "episode_length": episode_length,
        "warmup": warmup,
        "definition": "end to end: residual frame written by the RTC (its stream time stamp) -> command written "
        "to the DM stream (its time stamp); in-process: measurement returned by the plant -> "
        "command in host memory",
        "streams": {k: desc[k] for k in ("frames", "dropped", "out_of_order", "torn", "timeouts", "relinked")},
        "loadavg_before": list(load_before),
        "loadavg_after": list(os.getloadavg()),
        "rows_shm": rows_shm,
        "rows_inprocess": rows_in,
        **machine_info(),
    }


def format_rtc_markdown(out: dict) -> str:
    """Markdown table: each controller through shared memory and in-process, side by side (µs)."""

    def f(v, fmt="{:.0f}"):
        return "-" if v is None else fmt.format(v)

    where = (
        f"`po4ao bench-emulator` ({out['scenario']}, {out['port']}, lockstep, spin {out['spin_us']:g} µs)"
        if out["emulator"]
        else f"bench {out['bench']} ({out['port']})"
    )
    lines = [
        f"End-to-end latency through shared memory ({where}), {out['grid'][0]}x{out['grid'][1]} actuators "
        f"({out['n_valid']} valid), {out['filters']} filters, {out['frames']} frames per row, load "
        f"{out['loadavg_before'][0]:.2f} -> {out['loadavg_after'][0]:.2f}, {out.get('processor', '')}".rstrip(", "),
        "",
        "| controller | k | path | p50 | p99 | p99.9 | max | jitter (std) | read | state | inference | save "
        "| write | after write |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    inproc = {(r["controller"], r["history"]): r for r in out.get("rows_inprocess", [])}

    def stage(r, k):
        return f(r.get(f"{k}_p50_us")) if f"{k}_p50_us" in r else "-"

    for r in out["rows_shm"]:
        k = "-" if r["history"] is None else str(r["history"])
        rows = [("shm", r)]
        i = inproc.get((r["controller"], r["history"]))
        if i is not None:
            rows.append(("in-process", i))
        for path, x in rows:
            lines.append(
                f"| {r['controller']} | {k} | {path} | {f(x['p50_us'])} | {f(x['p99_us'])} | {f(x['p999_us'])} "
                f"| {f(x['max_us'])} | {f(x['jitter_us'])} | "
                + " | ".join(stage(x, s) for s in ("read", "state", "inference", "save", "write", "after_write"))
                + " |"
            )
        if i is not None and r["p50_us"] is not None and i["p50_us"] is not None:
            lines.append(
                f"| | | shm - in-process | {r['p50_us'] - i['p50_us']:+.0f} | {r['p99_us'] - i['p99_us']:+.0f} "
                "| | | | | | | | | |"
            )
    lines += [
        "",
        "µs. End to end through shared memory: residual written by the RTC (its stream time stamp) -> "
        "command written to the DM stream (its time stamp); in-process: measurement returned -> command "
        "in host memory. Stages are medians: read = residual written -> observation returned (wake-up, "
        "copy, conversion), state = history push, inference = policy forward, save = replay append, "
        "write = command to the DM stream (the command update, metrics and loop make the rest; means "
        "and p99 of every stage are in the JSON); after write = the policy's precompute for the next "
        "frame, after the DM write and before the wait (not in the end to end unless it outlasts the "
        "bench's frame). "
        f"Streams: {out['streams']['dropped']} dropped, {out['streams']['torn']} torn, "
        f"{out['streams']['timeouts']} timeouts.",
    ]
    return "\n".join(lines)
