"""A long soak through shared memory: PO4AO (training in its own process) against the free-running emulator.

``po4ao bench-emulator --hz RATE`` runs in its own process; PO4AO controls it through ISIO streams
with ``realtime.mode = process`` and per-frame latency stamps, for ``--frames`` frames.  Each
episode records the control step's latency percentiles, the frame accounting (late, dropped,
stale, torn) and the resident memory of the three processes (control, training worker,
emulator).  The verdict compares the first tenth of the run with the last::

    python benchmarks/speed/soak.py [--frames 1000000] [--hz 1000] [--scenario tiny] [--episode-length 1000]
        [--json-out FILE]

Targets (issue 26 item 8): 0 torn frames and none lost in transport, each process's RSS flat (< 5 %
drift from the first tenth to the last), the control step's p99.9 in the last tenth within 10 % of
the first.  Frames po4ao did not read because it was late count as ``dropped_frames`` and appear
beside the late fraction; they are not transport losses.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import statistics
import subprocess
import sys
import time


def rss_mb(pid: int | None) -> float | None:
    """Resident set size of ``pid`` (MB), from /proc; None if it is gone."""
    if pid is None:
        return None
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024
    except OSError:
        return None
    return None


def pin_process(pid: int | None, spec: str) -> set[int] | None:
    """Pin every thread of process ``pid`` to the cores ``spec`` names (see ``--emulator-cores``); the set, or None."""
    if pid is None or spec == "any" or not hasattr(os, "sched_setaffinity"):
        return None
    allowed = sorted(os.sched_getaffinity(0))
    cores = set(allowed[1:]) if spec == "training" else {int(c) for c in spec.split(",")}
    if not cores:
        return None
    for tid in os.listdir(f"/proc/{pid}/task"):
        try:
            os.sched_setaffinity(int(tid), cores)
        except OSError:
            pass  # a thread that ended meanwhile
    return cores


def cpu_mhz() -> float | None:
    """Mean current clock of the CPUs (MHz) from /proc/cpuinfo; None where it is not reported."""
    try:
        with open("/proc/cpuinfo") as f:
            v = [float(line.split(":")[1]) for line in f if line.startswith("cpu MHz")]
    except (OSError, ValueError):
        return None
    return sum(v) / len(v) if v else None


def _fmt(v, digits: int = 0) -> str:
    return "" if v is None else f"{v:.{digits}f}"


def report(out: dict, rows: list[dict], a) -> str:
    """The markdown block of RESULTS.md: first tenth vs last, the whole run's counts, blocks of a tenth."""
    n_warm = out["frames"] // a.episode_length - len(rows)
    lines = [
        f"PO4AO (`{a.preset}` preset, `realtime.mode = process`, latency stamps on) on `{a.scenario}` "
        f"+{a.extra_delay} frame against `po4ao bench-emulator --hz {a.hz:g}` (ISIO streams, the reader "
        f"busy-polling {a.spin_us:g} µs before it sleeps; emulator on "
        f"cores {out['emulator_cores']}, the control loop on the first core, `realtime.pin_cores = auto`), "
        f"{out['frames']:,} frames ({n_warm} warm-up + {len(rows)} PO4AO episodes of {a.episode_length} frames), "
        f"{out['wall_s']:.0f} s; first tenth vs last tenth of the PO4AO episodes (medians of the per-episode values).",
        "",
        "| | first tenth | last tenth | drift | target |",
        "|---|---|---|---|---|",
    ]
    tm = out["torn_frames"] == 0 and out["out_of_order"] == 0
    lines.append(
        f"| torn / out-of-order frames, stream timeouts | | | {out['torn_frames']} / {out['out_of_order']} / "
        f"{out['timeouts']} | 0 — **{'met' if tm else 'not met'}** |"
    )
    for key, what, target in (
        ("rss_control_mb", "RSS, control process (MB)", 0.05),
        ("rss_worker_mb", "RSS, training worker (MB)", 0.05),
        ("rss_emulator_mb", "RSS, emulator (MB)", 0.05),
        ("latency_p50_us", "control step p50 (µs)", None),
        ("latency_p99_us", "control step p99 (µs)", None),
        ("latency_p999_us", "control step p99.9 (µs)", 0.10),
        ("late_fraction", "late frames (fraction of the bench's)", None),
    ):
        first, last, d = out.get(f"{key}_first_tenth"), out.get(f"{key}_last_tenth"), out.get(f"{key}_drift")
        digits = 3 if key == "late_fraction" else 0
        if target is None:
            verdict = ""
        elif key.startswith("rss"):
            verdict = f"< {target:.0%} — **{'met' if d is not None and abs(d) < target else 'not met'}**"
        else:
            verdict = f"within {target:.0%} — **{'met' if d is not None and d <= target else 'not met'}**"
        lines.append(
            f"| {what} | {_fmt(first, digits)} | {_fmt(last, digits)} | {'' if d is None else f'{d:+.1%}'} | {verdict} |"
        )
    bench = out["frames"]
    lines += [
        "",
        f"Over the whole run: {out['late_frames']} late frames ({out['late_frames'] / bench:.2%} of the episodes' frames), "
        f"{out['dropped_frames']} residual frames not read and {out['stale_frames']} passed over (po4ao late), "
        f"{out['dropped_commands']} DM commands the bench never applied, {out['guard_trips']} guard trips. "
        f"The bench's own counters over all its {out['bench_frames']} frames (the integrator's level and the "
        f"set-up included): {out['bench_late_frames']} late "
        f"({out['bench_late_frames'] / max(out['bench_frames'], 1):.2%}), "
        f"{out['bench_dropped_commands']} commands never applied.",
        "",
        "Per tenth of the PO4AO episodes (medians; load: 1-minute load average; MHz: mean `cpu MHz` of /proc/cpuinfo):",
        "",
        "| episodes | p50 (µs) | p99.9 (µs) | inference (µs) | training round (s) | late | guard trips | load | MHz |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    n = max(1, len(rows) // 10)
    for i in range(0, len(rows), n):
        part = rows[i : i + n]

        def med(k, part=part):
            v = [r[k] for r in part if isinstance(r.get(k), (int, float)) and math.isfinite(r[k])]
            return statistics.median(v) if v else None

        trips = sum(len(r.get("guard_trip_frames", [])) for r in part)
        late = med("late_fraction")
        lines.append(
            f"| {part[0]['episode']}-{part[-1]['episode']} | {_fmt(med('latency_p50_us'))} | "
            f"{_fmt(med('latency_p999_us'))} | {_fmt(med('latency_inference_us'))} | {_fmt(med('train_s'), 2)} | "
            f"{'' if late is None else f'{late:.2%}'} | {trips} | {_fmt(med('load_1min'), 1)} | "
            f"{_fmt(med('cpu_mhz'))} |"
        )
    return "\n".join(lines)


def _tenth(rows: list[dict], key: str, last: bool) -> float | None:
    n = max(1, len(rows) // 10)
    part = rows[-n:] if last else rows[:n]
    v = [r[key] for r in part if r.get(key) is not None and math.isfinite(r[key])]
    return statistics.median(v) if v else None


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=1_000_000)
    ap.add_argument("--hz", type=float, default=1000.0)
    ap.add_argument("--scenario", default="tiny")
    ap.add_argument("--extra-delay", type=int, default=1)
    ap.add_argument("--episode-length", type=int, default=1000)
    ap.add_argument("--preset", default="cpu")
    ap.add_argument("--gain", type=float, default=0.5)
    ap.add_argument(
        "--emulator-cores",
        default="any",
        help="cores of the emulator process (every thread): 'any' (left to the scheduler, the default), "
        "'training' (all but the control core, which it then shares with the training worker: on the 2-core "
        "VM of 2026-12-25 that made 13 %% of the frames late against 8 %%, the worker's round 1.18 s against "
        "0.46 s) or a list like '1' or '1,2'",
    )
    ap.add_argument(
        "--spin-us",
        type=float,
        default=0.0,
        help="the bench file's streams.spin_us: the controller's reader busy-polls the residual this long (µs) "
        "before sleeping on its semaphore (default 0; 2000 at 500 Hz on the 2-core VM of 2026-12-25 cut the "
        "late frames from 5.4 %% to 2.5 %%: an idle core that sleeps wakes late)",
    )
    ap.add_argument("--json-out", default=None)
    a = ap.parse_args(argv)
    if a.spin_us < 0:
        ap.error(f"--spin-us: {a.spin_us}: expected a number >= 0 (microseconds)")

    import torch

    from po4ao.agent import PO4AOAgent
    from po4ao.control.integrator import IntegratorController
    from po4ao.learning.config import get_preset
    from po4ao.loop import ControlLoop
    from po4ao.rtc.emulator import EmulatorProcess
    from po4ao.rtc.plant import RTCPlant

    torch.set_num_threads(1)
    T = a.episode_length
    episodes = max(2, a.frames // T)
    po = get_preset(
        a.preset,
        [f"rl.episode_length={T}", f"rl.episodes={episodes}", "realtime.mode=process", "realtime.latency=true"],
    )
    over = [f"loop.extra_delay_frames={a.extra_delay}"]
    rows: list[dict] = []
    t0 = time.time()
    with EmulatorProcess(a.scenario, over, seed=11, hz=a.hz, idle_timeout_s=None, spin_us=a.spin_us) as emu:
        emu_cores = pin_process(emu.proc.pid if emu.proc is not None else None, a.emulator_cores)
        plant = RTCPlant(bench=emu.bench)
        # the guard's level: the integrator's own mean ‖o‖² on the live bench (3 000 frames, the first 500 settling)
        ref = ControlLoop(plant, leak=po.integrator.leak)
        ref.reset(None)
        level = float(ref.run(IntegratorController(a.gain), 3000).obs_sq[500:].double().mean())
        agent = PO4AOAgent(
            po, plant, plant.grid.n_modes_available, a.gain, seed=0, log=lambda m: print(m, file=sys.stderr, flush=True)
        )
        agent.set_guard_reference(level)
        agent.reset()

        def on_episode(r):
            r = dict(r)
            r["rss_control_mb"] = rss_mb(os.getpid())
            r["rss_worker_mb"] = rss_mb(getattr(agent.training, "worker_pid", None) or _worker_pid(agent))
            r["rss_emulator_mb"] = rss_mb(emu.proc.pid if emu.proc is not None else None)
            r["load_1min"] = os.getloadavg()[0]
            r["cpu_mhz"] = cpu_mhz()
            rows.append(r)
            if len(rows) % 50 == 0 or len(rows) <= 2:
                print(
                    f"episode {r['episode']}: p99.9 {r.get('latency_p999_us')} us, late {r.get('late_fraction')}, "
                    f"RSS {r['rss_control_mb']:.0f}/{r['rss_worker_mb'] or 0:.0f}/{r['rss_emulator_mb'] or 0:.0f} MB",
                    file=sys.stderr,
                    flush=True,
                )

        agent.run(checkpoint_every=0, on_episode=on_episode)
        st = plant.describe()
        bench_row = plant.metrics_row()  # the emulator's own counters since it started (every frame it ran)
        plant.close()
    wall = time.time() - t0
    po_rows = [r for r in rows if r["phase"] != "warmup"]
    frames = sum(T for _ in rows)
    out = {
        "frames": frames,
        "hz": a.hz,
        "spin_us": a.spin_us,
        "scenario": a.scenario,
        "episode_length": T,
        "wall_s": wall,
        "torn_frames": st["torn"],
        "out_of_order": st["out_of_order"],
        "timeouts": st["timeouts"],
        "dropped_frames": sum(r.get("dropped_frames", 0) for r in rows),
        "stale_frames": sum(r.get("stale_frames", 0) for r in rows),
        "late_frames": sum(r.get("late_frames", 0) for r in rows),
        "dropped_commands": sum(r.get("dropped_commands", 0) for r in rows),
        "guard_trips": sum(len(r.get("guard_trip_frames", [])) for r in rows),
        "emulator_cores": sorted(emu_cores) if emu_cores else "any",
        # the bench's own totals, from its first frame to its last (the gain level and the set-up included):
        # frames no episode row covers count here too
        "bench_frames": int(bench_row.get("cnt0", 0)),
        "bench_late_frames": int(bench_row.get("late_frames", 0)),
        "bench_dropped_commands": int(bench_row.get("dm_dropped", 0)),
    }
    for key in (
        "rss_control_mb",
        "rss_worker_mb",
        "rss_emulator_mb",
        "latency_p999_us",
        "latency_p99_us",
        "latency_p50_us",
        "late_fraction",
    ):
        first, last = _tenth(po_rows, key, False), _tenth(po_rows, key, True)
        out[f"{key}_first_tenth"], out[f"{key}_last_tenth"] = first, last
        if first:
            out[f"{key}_drift"] = last / first - 1
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    out.update(commit=commit, date=time.strftime("%Y-%m-%d"), machine=f"{platform.machine()} {os.cpu_count()} cores")
    print(report(out, po_rows, a))
    print(json.dumps(out))
    if a.json_out:
        with open(a.json_out, "w") as f:
            json.dump({"summary": out, "episodes": rows}, f)
    ok = (
        out["torn_frames"] == 0
        and out["out_of_order"] == 0
        and all(abs(out.get(f"{k}_drift", 0)) < 0.05 for k in ("rss_control_mb", "rss_worker_mb", "rss_emulator_mb"))
        and out.get("latency_p999_us_drift", 0) <= 0.10
    )
    print(
        "soak " + ("PASSED" if ok else "FAILED") + f": {frames} frames at {a.hz:g} Hz in {wall:.0f} s", file=sys.stderr
    )
    return 0 if ok else 1


def _worker_pid(agent) -> int | None:
    w = getattr(agent.training, "worker", None)
    return getattr(w, "pid", None) if w is not None else None


if __name__ == "__main__":
    sys.exit(main())
