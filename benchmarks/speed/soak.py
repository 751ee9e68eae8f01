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
    ap.add_argument("--json-out", default=None)
    a = ap.parse_args(argv)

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
    with EmulatorProcess(a.scenario, over, seed=11, hz=a.hz, idle_timeout_s=None) as emu:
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
        plant.close()
    wall = time.time() - t0
    po_rows = [r for r in rows if r["phase"] != "warmup"]
    frames = sum(T for _ in rows)
    out = {
        "frames": frames,
        "hz": a.hz,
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
