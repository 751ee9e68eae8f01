"""CPU backends for the policy's critical path, and core pinning with training alongside (issue 12).

Part 1, backends.  What remains on the critical path with the incremental first layer
(:class:`po4ao.agent.inference.IncrementalStep`) is one step ``(o_t, P_t) -> a_t``: the
1-channel convolution of o_t, ``+ P_t`` and :meth:`po4ao.learning.models.Policy.head`.  The
same step, one thread, on the ghost-like grid (24x24 actuators, its modal projector), run
side by side (interleaved frame by frame, the order rotating) with:

``eager``            today's path (channels-last weights and activations)
``eager_nchw``       the same module in the default contiguous layout
``script_freeze``    ``torch.jit.trace`` + ``torch.jit.freeze`` (weights become constants)
``compile``          ``torch.compile`` (inductor); its compile time is reported
``onnxruntime``      the step exported to ONNX, ONNX Runtime CPU, 1 thread, sequential
``no_mkldnn``        eager with ``torch.backends.mkldnn.enabled = False`` (ATen's own convolution)
``flush_denormal``   eager with ``torch.set_flush_denormal(True)``

and the largest difference from ``eager`` relative to the action scale.

Part 2, core pinning.  The whole control step of the loop (history push, incremental act,
command update; then ``after_write``) with the fastest robust backend, alone and with a
training process busy (gradient steps of a policy-sized CNN, 1 thread), each unpinned and
pinned (control thread on one core, the trainer on the other, ``os.sched_setaffinity``), the
phases repeated in reverse order and pooled.

Prints a markdown table and one JSON line.  The machine is shared: the load average is
printed; compare rows of one run::

    python benchmarks/speed/forward_backends.py [--frames 2000] [--presets paper cpu]
"""

from __future__ import annotations

import argparse
import io
import json
import multiprocessing as mp
import os
import sys
import time
import warnings

import numpy as np
import torch
import torch.nn.functional as F

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # benchmarks/_common.py
from _common import ControlStep, grid_and_projector, machine, make_policy, percentiles_us  # noqa: E402


def _policy(grid, projector, k: int, filters: int, seed: int = 0):
    return make_policy(grid, projector, k, filters, seed, init="all").eval().requires_grad_(False)


class Step(torch.nn.Module):
    """``(o_t (B, H, W), P_t (B, filters, H, W)) -> a_t``: the incremental critical path."""

    def __init__(self, policy, channels_last: bool = True):
        super().__init__()
        self.policy = policy
        w_latest, _, _ = policy.split_first_layer()
        fmt = torch.channels_last if channels_last else torch.contiguous_format
        self.register_buffer("w_latest", w_latest.contiguous(memory_format=fmt))
        self.stride, self.padding = policy.conv1.stride, policy.conv1.padding

    def forward(self, o: torch.Tensor, partial: torch.Tensor) -> torch.Tensor:
        z = F.conv2d(o.unsqueeze(1), self.w_latest, None, self.stride, self.padding)
        return self.policy.head(z + partial, o)


def _settings(mkldnn: bool = True, denormal: bool = False):
    def enter():
        torch.backends.mkldnn.enabled = mkldnn
        torch.set_flush_denormal(denormal)

    return enter


def _reset_settings():
    torch.backends.mkldnn.enabled = True
    torch.set_flush_denormal(False)


def build_backends(policy, o, partial, log=print, compile: bool = True) -> list[dict]:
    """Each backend: name, fn(o, partial) -> a, settings to enter, build time; unavailable ones noted."""
    import copy

    out = []
    step_cl = Step(policy)
    out.append({"name": "eager", "fn": step_cl, "enter": _settings(), "build_s": 0.0})
    pol_nchw = copy.deepcopy(policy).to(memory_format=torch.contiguous_format)
    out.append(
        {
            "name": "eager_nchw",
            "fn": Step(pol_nchw, channels_last=False),
            "enter": _settings(),
            "build_s": 0.0,
            "partial_nchw": True,
        }
    )

    t0 = time.perf_counter()
    try:
        with torch.no_grad():
            tr = torch.jit.trace(Step(copy.deepcopy(policy)), (o, partial), check_trace=False)
            fr = torch.jit.freeze(tr.eval())
            for _ in range(3):  # the profiling executor specialises on the first runs
                fr(o, partial)
        out.append({"name": "script_freeze", "fn": fr, "enter": _settings(), "build_s": time.perf_counter() - t0})
    except Exception as e:
        out.append({"name": "script_freeze", "unavailable": f"{type(e).__name__}: {e}"})

    t0 = time.perf_counter()
    try:
        if not compile:
            raise RuntimeError("skipped (--no-compile)")
        cand = torch.compile(Step(copy.deepcopy(policy)), dynamic=False)
        with torch.no_grad():
            cand(o, partial)
        out.append({"name": "compile", "fn": cand, "enter": _settings(), "build_s": time.perf_counter() - t0})
    except Exception as e:
        why = str(e) if not compile else f"{type(e).__name__}: {str(e)[:200]}"
        out.append({"name": "compile", "unavailable": why, "build_s": time.perf_counter() - t0})
    log(f"# compile: {out[-1].get('build_s', 0):.1f} s {out[-1].get('unavailable', '')}")

    t0 = time.perf_counter()
    try:
        import onnxruntime as ort

        buf = io.BytesIO()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            torch.onnx.export(
                Step(copy.deepcopy(policy)),
                (o, partial),
                buf,
                input_names=["o", "partial"],
                output_names=["action"],
                opset_version=17,
                dynamo=False,
            )
        so = ort.SessionOptions()
        so.intra_op_num_threads = 1
        so.inter_op_num_threads = 1
        so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        sess = ort.InferenceSession(buf.getvalue(), so, providers=["CPUExecutionProvider"])

        def run_ort(o_, p_, sess=sess):
            return torch.from_numpy(sess.run(None, {"o": o_.numpy(), "partial": p_.contiguous().numpy()})[0])

        run_ort(o, partial)
        out.append({"name": "onnxruntime", "fn": run_ort, "enter": _settings(), "build_s": time.perf_counter() - t0})
    except Exception as e:
        out.append({"name": "onnxruntime", "unavailable": f"{type(e).__name__}: {str(e)[:200]}"})

    out.append({"name": "no_mkldnn", "fn": step_cl, "enter": _settings(mkldnn=False), "build_s": 0.0})
    out.append({"name": "flush_denormal", "fn": step_cl, "enter": _settings(denormal=True), "build_s": 0.0})
    return out


def bench_backends(
    grid, projector, k: int, filters: int, frames: int, warmup: int, log=print, compile: bool = True
) -> list[dict]:
    pol = _policy(grid, projector, k, filters)
    g = torch.Generator().manual_seed(1)
    mask = grid.mask.to(torch.float32)
    shape = (1,) + tuple(grid.shape)
    stream = torch.randn((64,) + shape, generator=g) * 0.05 * mask
    known = (torch.randn((64, 2 * k) + tuple(grid.shape), generator=g) * 0.05 * mask).contiguous(
        memory_format=torch.channels_last
    )
    _, w_known, bias = pol.split_first_layer()
    with torch.no_grad():
        partials = [pol.first_layer_part(known[i : i + 1], w_known, bias) for i in range(64)]
    partials_nchw = [p.contiguous() for p in partials]
    with torch.no_grad():
        backends = build_backends(pol, stream[0], partials[0], log, compile)
    live = [b for b in backends if "fn" in b]
    ns = {b["name"]: np.zeros(frames, np.int64) for b in live}
    err = {b["name"]: 0.0 for b in live}
    scale = 0.0
    pc = time.perf_counter_ns
    with torch.inference_mode():
        for j in range(warmup + frames):
            i = j - warmup
            o = stream[j % 64]
            ref = None
            order = live[j % len(live) :] + live[: j % len(live)]
            acts = {}
            for b in order:
                p = (partials_nchw if b.get("partial_nchw") else partials)[j % 64]
                b["enter"]()
                t0 = pc()
                a = b["fn"](o, p)
                t1 = pc()
                _reset_settings()
                acts[b["name"]] = a
                if i >= 0:
                    ns[b["name"]][i] = t1 - t0
            ref = acts["eager"]
            scale = max(scale, float(ref.abs().max()))
            for n, a in acts.items():
                err[n] = max(err[n], float((a - ref).abs().max()))
    rows = []
    for b in backends:
        r = {"backend": b["name"], "k": k, "filters": filters, "build_s": b.get("build_s")}
        if "fn" in b:
            r.update(percentiles_us(ns[b["name"]]))
            r["max_rel_diff"] = err[b["name"]] / max(scale, 1e-30)
        else:
            r["unavailable"] = b["unavailable"]
        rows.append(r)
    e50 = next(r["p50"] for r in rows if r["backend"] == "eager")
    for r in rows:
        if "p50" in r:
            r["speedup_p50"] = e50 / r["p50"]
    return rows


# ------------------------------------------------------------------------------------------ pinning
def _trainer_proc(filters: int, k: int, n: int, core, ready, stop) -> None:
    """A training process: gradient steps of a policy-sized CNN, 1 thread, until ``stop``."""
    if core is not None:
        os.sched_setaffinity(0, {core})
    torch.set_num_threads(1)
    net = torch.nn.Sequential(
        torch.nn.Conv2d(2 * k + 1, filters, 3, padding=1),
        torch.nn.LeakyReLU(),
        torch.nn.Conv2d(filters, filters, 3, padding=1),
        torch.nn.LeakyReLU(),
        torch.nn.Conv2d(filters, 1, 3, padding=1),
    )
    opt = torch.optim.Adam(net.parameters(), 1e-3)
    x = torch.randn(16, 2 * k + 1, n, n)
    y = torch.randn(16, 1, n, n)
    ready.set()
    while not stop.is_set():
        opt.zero_grad()
        F.mse_loss(net(x), y).backward()
        opt.step()


def _control_phase(grid, pol, k: int, frames: int, warmup: int, stream) -> tuple[np.ndarray, np.ndarray]:
    """The loop's control step: push, act, command update (critical) | after_write."""
    from po4ao.agent.inference import PolicyController

    ctrl = PolicyController(pol)
    step = ControlStep(ctrl, grid, k, stream[0], frames)
    with torch.inference_mode():
        for j in range(warmup + frames):
            step.frame(j - warmup, stream[j % len(stream)], j >= warmup)
    assert ctrl.incremental.caught_up == 1
    return step.ns[:, 0].copy(), step.ns[:, 1].copy()


def bench_pinning(grid, projector, k: int, filters: int, frames: int, warmup: int, log=print) -> list[dict]:
    cores = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
    if len(cores) < 2:
        log("# pinning: fewer than 2 cores, skipped")
        return []
    pol = _policy(grid, projector, k, filters)
    g = torch.Generator().manual_seed(2)
    stream = torch.randn((64, 1) + tuple(grid.shape), generator=g) * 0.05 * grid.mask.to(torch.float32)
    ctx = mp.get_context("spawn")
    phases = [("alone", False, False), ("alone", True, False), ("training", False, True), ("training", True, True)]
    pooled = {p: ([], []) for p in phases}
    original = set(os.sched_getaffinity(0))
    for rnd in range(2):
        for ph in phases if rnd == 0 else phases[::-1]:
            _, pinned, train = ph
            proc = stop = None
            if train:
                ready, stop = ctx.Event(), ctx.Event()
                proc = ctx.Process(
                    target=_trainer_proc,
                    args=(filters, k, grid.shape[0], cores[1] if pinned else None, ready, stop),
                    daemon=True,
                )
                proc.start()
                ready.wait(60)
                time.sleep(0.3)
            try:
                if pinned:
                    os.sched_setaffinity(0, {cores[0]})
                crit, aw = _control_phase(grid, pol, k, frames, warmup, stream)
            finally:
                os.sched_setaffinity(0, original)
                if proc is not None:
                    stop.set()
                    proc.join(10)
                    if proc.is_alive():
                        proc.terminate()
            pooled[ph][0].append(crit)
            pooled[ph][1].append(aw)
            log(f"# pinning round {rnd} {ph}: critical p50 {np.median(crit) / 1e3:.0f} us")
    rows = []
    for (name, pinned, train), (c, a) in pooled.items():
        rows.append(
            {
                "phase": name,
                "pinned": pinned,
                "k": k,
                "filters": filters,
                "frames": int(sum(map(len, c))),
                "critical_us": percentiles_us(np.concatenate(c)),
                "after_write_us": percentiles_us(np.concatenate(a)),
            }
        )
    return rows


def format_tables(out: dict) -> str:
    la, lb = out["loadavg_before"], out["loadavg_after"]
    lines = [
        f"critical path (o_t, P_t) -> a_t, {out['scenario']} {out['grid'][0]}x{out['grid'][1]}, 1 thread, "
        f"{out['frames']} frames per backend, interleaved; load average {la[0]:.2f} -> {lb[0]:.2f} "
        f"on {out['cpu_count']} cores; {out['processor']}, torch {out['torch']}, {out['date']}",
        "",
        "| preset (k, filters) | backend | p50 µs | p99 µs | p99.9 µs | speed-up p50 | max rel diff | build s |",
        "|---|---|---:|---:|---:|---:|---:|---:|",
    ]
    for r in out["backends"]:
        head = f"| {r['preset']} ({r['k']}, {r['filters']}) | {r['backend']} "
        if "unavailable" in r:
            lines.append(head + f"| unavailable: {r['unavailable'][:60]} | | | | | |")
        else:
            bs = "" if r["build_s"] is None else f"{r['build_s']:.1f}"
            lines.append(
                head + f"| {r['p50']:.0f} | {r['p99']:.0f} | {r['p999']:.0f} | {r['speedup_p50']:.2f} "
                f"| {r['max_rel_diff']:.1e} | {bs} |"
            )
    if out["pinning"]:
        lines += [
            "",
            "control step (push + incremental act + command update), with and without a training process "
            "on the other core",
            "",
            "| preset (k, filters) | phase | pinned | critical p50 / p99 / p99.9 µs | after-write p50 / p99 µs |",
            "|---|---|---|---|---|",
        ]
        for r in out["pinning"]:
            c, a = r["critical_us"], r["after_write_us"]
            lines.append(
                f"| {r['preset']} ({r['k']}, {r['filters']}) | {r['phase']} | {'yes' if r['pinned'] else 'no'} "
                f"| {c['p50']:.0f} / {c['p99']:.0f} / {c['p999']:.0f} | {a['p50']:.0f} / {a['p99']:.0f} |"
            )
    return "\n".join(lines)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=2000, help="timed frames per backend (and per pinning phase)")
    ap.add_argument("--warmup", type=int, default=100)
    ap.add_argument("--presets", nargs="+", default=["paper", "cpu"])
    ap.add_argument("--scenario", default="ghost-like")
    ap.add_argument("--no-pinning", action="store_true")
    ap.add_argument("--no-compile", action="store_true", help="skip torch.compile (slow to compile)")
    args = ap.parse_args(argv)

    from po4ao.learning.config import get_preset

    torch.set_num_threads(1)
    grid, projector = grid_and_projector(args.scenario)
    load_before = os.getloadavg()
    t0 = time.perf_counter()
    back, pin = [], []
    for preset in args.presets:
        cfg = get_preset(preset)
        k, filters = cfg.mdp.n_history, cfg.nn.filters
        for r in bench_backends(grid, projector, k, filters, args.frames, args.warmup, compile=not args.no_compile):
            back.append({"preset": preset, **r})
        if not args.no_pinning:
            for r in bench_pinning(grid, projector, k, filters, args.frames // 2, args.warmup):
                pin.append({"preset": preset, **r})
    out = {
        "benchmark": "forward_backends",
        "scenario": args.scenario,
        "grid": list(grid.shape),
        "frames": args.frames,
        **machine(load_before, t0),
        "backends": back,
        "pinning": pin,
    }
    print(format_tables(out))
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
