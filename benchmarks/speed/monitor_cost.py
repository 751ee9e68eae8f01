"""What a connected live monitor costs the control step (issue 29, item 2).

The loop: :class:`po4ao.loop.ControlLoop` on the ghost-like grid (24x24) with a policy
(:class:`po4ao.agent.inference.PolicyController`, k = 4, 16 filters) and a plant that answers
instantly (``po4ao.jobs.bench_latency.StubPlant``), its control step timed by
:class:`po4ao.agent.timing.LatencyRecorder` (end to end: measurement available -> command written).
Two arms (three with ``--telemetry-arm``), run in interleaved blocks (A B B A ..., the same frames
per block), pooled per arm:

``bare``     no telemetry, no monitor;
``telemetry`` (``--telemetry-arm``) telemetry recorded, no monitor: what of ``watched`` is the writer's;
``burn``     (``--burn-arm``) no telemetry, a process busy-looping in Python on the other cores: what
             *any* work beside the loop costs it on this machine (vCPUs that share a physical core,
             memory bandwidth), the floor under ``telemetry`` and ``watched``;
``watched``  telemetry (see below) + a ``po4ao monitor`` process on the run directory and a client
             process asking for its panels (``--client``):

``--client page`` (the default) asks what the page asks (``static/monitor.js``): every second
``episodes?since=``, ``frames?since=`` (the cursors its last answers gave) and ``maps`` at once, then
``status``; in a second loop, every second, ``modes``, ``psd``, ``latency`` and ``camera`` at once.
``--client heavy`` asks every panel at 2 Hz with ``since=0`` (every poll re-reads the newest 6000
frames, more than a page ever asks): a worst case.

The monitor and its client are started fresh for each ``watched`` block and stopped after it, so
the ``bare`` blocks run with neither process alive; a block is timed once the client has had two
answers of every panel (the monitor's start-up, about 2.5 s of CPU: imports and first reads, is
not what a connected monitor costs; before 2026-12-24 it fell into the ~1.3 s watched blocks and
was most of the "46 % of a core" measured then).  Target: p99(watched) <= max(1.05 p99(bare),
p99(bare) + 20 µs).

``--pin``: the control loop on one core, the telemetry writer, the monitor and its client on the
others (``realtime.pin_cores = "auto"``: :class:`po4ao.agent.timing.CorePinning`), as a bench
operator runs it (``taskset -c 1 po4ao monitor RUN``, docs/monitor.md).

Telemetry: in the ``watched`` arm the loop's tap feeds the recorder of ``po4ao run --telemetry``
(:func:`make_recorder`: a process writer niced +10, every field, ``when_behind = "drop"``) into the
run directory the monitor serves (its metrics rows are synthetic, tests/_monitor_synth.py; its
telemetry is the loop's own, written while the monitor reads it).

    PYTHONPATH=src python benchmarks/speed/monitor_cost.py [--blocks 6] [--frames 3000] [--client page|heavy] [--pin]
        [--telemetry-arm] [--burn-arm]

Prints the table and one JSON line (date, CPU, commit, load average).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]  # the repository (benchmarks/speed/..)
sys.path.insert(0, str(HERE.parent))  # benchmarks/_common.py
sys.path.insert(0, str(ROOT / "tests"))

CLIENT_HEAVY = r"""
import json, sys, time, urllib.request
base, period = sys.argv[1], float(sys.argv[2])
panels = ["status", "episodes?since=0", "frames?since=0", "maps", "modes", "psd", "latency", "camera"]
n = 0
while True:
    t0 = time.monotonic()
    for p in panels:
        try:
            urllib.request.urlopen(base + "api/" + p, timeout=10).read()
        except Exception as e:
            print("client error", p, e, file=sys.stderr, flush=True)
    n += 1
    if n == 2:
        print("ready", flush=True)
    time.sleep(max(0.0, period - (time.monotonic() - t0)))
"""
# what static/monitor.js does: two loops of PERIOD_MS (1 s; 5 s once the run has a summary), each
# asking its panels at once (Promise.all); the cursors of episodes and frames are the last answers' next
CLIENT_PAGE = r"""
import json, sys, threading, time, urllib.request
from concurrent.futures import ThreadPoolExecutor
base, period = sys.argv[1], float(sys.argv[2])
pool = ThreadPoolExecutor(8)
state = {"ep": 0, "fr": 0, "finished": False, "ticks": 0, "slow": 0}

def get(panel, **params):
    q = "&".join(f"{k}={v}" for k, v in params.items())
    try:
        return json.loads(urllib.request.urlopen(base + "api/" + panel + ("?" + q if q else ""), timeout=10).read())
    except Exception as e:
        print("client error", panel, e, file=sys.stderr, flush=True)
        return {}

def tick():
    while True:
        t0 = time.monotonic()
        ep, fr, _ = pool.map(lambda a: get(*a[:1], **a[1]),
                             [("episodes", {"since": state["ep"]}), ("frames", {"since": state["fr"]}), ("maps", {})])
        state["ep"], state["fr"] = ep.get("next", state["ep"]), fr.get("next", state["fr"])
        state["finished"] = bool(get("status").get("finished"))
        state["ticks"] += 1
        time.sleep(max(0.0, period * (5 if state["finished"] else 1) - (time.monotonic() - t0)))

def slow():
    while True:
        t0 = time.monotonic()
        list(pool.map(get, ["modes", "psd", "latency", "camera"]))
        state["slow"] += 1
        time.sleep(max(0.0, period * (5 if state["finished"] else 1) - (time.monotonic() - t0)))

threading.Thread(target=tick, daemon=True).start()
threading.Thread(target=slow, daemon=True).start()
while min(state["ticks"], state["slow"]) < 2:
    time.sleep(0.05)
print("ready", flush=True)
while True:
    time.sleep(3600)
"""
CLIENTS = {"page": (CLIENT_PAGE, 1.0), "heavy": (CLIENT_HEAVY, 2.0)}  # script, default polls per second


def make_recorder(run_dir, grid, meta: dict | None = None, cores=None):
    """The telemetry recorder of ``po4ao run --telemetry`` (process writer, niced +10) writing into ``run_dir``.

    ``cores``: the writer's cores (``realtime.pin_cores``'s training cores; None: not pinned).
    """
    from po4ao.telemetry import Telemetry, TelemetryConfig

    cfg = TelemetryConfig(enabled=True, when_behind="drop", writer="process")
    return Telemetry(run_dir, cfg, 1, grid.n_act, meta=meta or {}, nice=10, clock="free", cores=cores)


def start_watch(run_dir, poll_hz: float | None = None, client: str = "page", cores=None, settle_s: float = 0.5):
    """(monitor process, client process) on ``run_dir``, once the client has had two answers of every panel.

    The monitor is niced +19 as ``po4ao run --monitor`` starts it, the client too; ``cores``: both
    on those cores (``--pin``: never the control core).  Its start-up (imports, the first reads: about
    2.5 s of CPU) is over before the caller times anything.
    """
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT / "src"), os.environ.get("PYTHONPATH", "")]))

    def pre():
        os.nice(19)
        if cores:
            os.sched_setaffinity(0, set(cores))

    mon = subprocess.Popen(
        [sys.executable, "-m", "po4ao.monitor", str(run_dir), "--port", "0"],
        env=env,
        stdout=subprocess.PIPE,
        text=True,
        preexec_fn=pre,
    )
    line = mon.stdout.readline()
    url = line.split(" at ", 1)[1].strip()
    script, hz = CLIENTS[client]
    cli = subprocess.Popen(
        [sys.executable, "-c", script, url, str(1.0 / (poll_hz or hz))],
        env=env,
        stdout=subprocess.PIPE,
        text=True,
        preexec_fn=pre,
    )
    if cli.stdout.readline().strip() != "ready":
        stop(mon, cli)
        raise RuntimeError("the monitor's client did not get its first answers")
    time.sleep(settle_s)
    return mon, cli


def start_burner(cores=None) -> subprocess.Popen:
    """A process busy-looping in Python on ``cores`` (all when None), until stopped."""
    pre = None
    if cores:
        cs = set(cores)

        def pre():
            os.sched_setaffinity(0, cs)

    p = subprocess.Popen([sys.executable, "-c", "while True: pass"], preexec_fn=pre)
    time.sleep(0.2)  # running before the block starts
    return p


def cpu_s(pid: int) -> float:
    """CPU seconds (user + system) used so far by process ``pid`` (Linux /proc)."""
    try:
        f = open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()
        return (int(f[11]) + int(f[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return float("nan")


def stop(*procs):
    for p in procs:
        p.terminate()
    for p in procs:
        try:
            p.wait(5)
        except subprocess.TimeoutExpired:
            p.kill()


def git_commit() -> str:
    try:
        return subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True, check=True
        ).stdout.strip()
    except Exception:
        return "unknown"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--blocks", type=int, default=6, help="blocks per arm (interleaved)")
    ap.add_argument("--frames", type=int, default=3000, help="timed frames per block")
    ap.add_argument("--client", choices=sorted(CLIENTS), default="page", help="what the client asks (see above)")
    ap.add_argument("--poll-hz", type=float, default=None, help="the client's polls per second (page 1, heavy 2)")
    ap.add_argument(
        "--telemetry-arm",
        action="store_true",
        help="a third arm: telemetry recorded, no monitor (what of the watched arm's cost is the writer's)",
    )
    ap.add_argument(
        "--burn-arm",
        action="store_true",
        help="another arm: no telemetry, a busy-looping process on the other cores (what any work beside the "
        "loop costs it on this machine, e.g. vCPUs that share a physical core)",
    )
    ap.add_argument(
        "--pin",
        action="store_true",
        help="the loop on one core; the writer, the monitor and its client on the others (realtime.pin_cores = auto)",
    )
    args = ap.parse_args(argv)

    from _common import grid_and_projector, machine, machine_summary, make_policy
    from _monitor_synth import write_run

    from po4ao.agent.inference import PolicyController
    from po4ao.agent.timing import CorePinning, LatencyRecorder
    from po4ao.jobs.bench_latency import StubPlant
    from po4ao.learning.replay import EpisodeBuffer
    from po4ao.loop import ControlLoop

    pin = CorePinning("auto") if args.pin else CorePinning("off")
    pin.pin_control()  # before torch's thread pool exists (this thread: the loop's)
    torch.set_num_threads(1)
    t0, load0 = time.perf_counter(), os.getloadavg()
    tmp = Path(tempfile.mkdtemp(prefix="po4ao-monitor-cost-"))
    # a live run (no summary.json: the page polls every second, not every 5 s)
    run_dir = write_run(tmp / "run", episodes=20, frames_per_ep=500, telemetry=False, finished=False)
    grid, projector = grid_and_projector("ghost-like")
    recorder = make_recorder(
        run_dir, grid, {"n_act": grid.n_act, "batch": 1, "mask": grid.mask.int().tolist()}, cores=pin.training
    )
    k = 4
    ctrl = PolicyController(make_policy(grid, projector, k, 16), torch.device("cpu"))
    plant = StubPlant(grid)
    loop = ControlLoop(plant, k=k, device=torch.device("cpu"))
    buf = EpisodeBuffer(2, max(args.frames, 500), grid.shape, k)  # (500: the warm-up below)
    loop.reset(0)
    buf.begin_episode(loop.latest_obs)
    loop.run(ctrl, 500, recorder=buf, metrics=False)  # warm-up
    buf.end_episode()

    episodes = iter(range(10**6))

    def block(b: int, record: bool):
        rec = LatencyRecorder(args.frames)
        buf.begin_episode(loop.latest_obs)
        if record:
            recorder.begin_episode(next(episodes), "po4ao", args.frames, loop.t)
        loop.run(ctrl, args.frames, recorder=buf, metrics=False, stamper=rec, tap=recorder.tap if record else None)
        if record:
            recorder.end_episode()
        buf.end_episode()
        return rec, None

    from po4ao.agent.timing import latency_stats

    arms = ("bare", "telemetry", "watched") if args.telemetry_arm else ("bare", "watched")
    if args.burn_arm:
        arms = arms + ("burn",)
    e2e = {arm: [] for arm in arms}
    cpu = {"monitor": 0.0, "client": 0.0, "wall": 0.0}
    for b in range(args.blocks):
        for arm in arms if b % 2 == 0 else arms[::-1]:
            procs = start_watch(run_dir, args.poll_hz, args.client, pin.training) if arm == "watched" else ()
            burner = start_burner(pin.training) if arm == "burn" else None
            c0 = [cpu_s(p.pid) for p in procs]
            t_b = time.perf_counter()
            try:
                rec, _ = block(b, arm != "bare")
            finally:
                if procs:
                    c1 = [cpu_s(p.pid) for p in procs]
                    cpu["wall"] += time.perf_counter() - t_b
                    cpu["monitor"] += c1[0] - c0[0]
                    cpu["client"] += c1[1] - c0[1]
                    stop(*procs)
                if burner is not None:
                    stop(burner)
            e2e[arm].append(_end_to_end_us(rec))
            s = latency_stats(rec)
            print(f"block {b} {arm:>7}: p50 {s['p50_us']:.0f} us, p99 {s['p99_us']:.0f} us", file=sys.stderr)
    tel_stats = recorder.close()
    rows = {}
    for arm, parts in e2e.items():
        x = np.concatenate(parts)
        rows[arm] = {
            "frames": int(len(x)),
            "p50_us": float(np.percentile(x, 50)),
            "p99_us": float(np.percentile(x, 99)),
            "p999_us": float(np.percentile(x, 99.9)),
        }
    a, w = rows["bare"], rows["watched"]
    allowed = max(1.05 * a["p99_us"], a["p99_us"] + 20.0)
    print(
        f"\nmonitor cost, {time.strftime('%Y-%m-%d %H:%M')}, commit {git_commit()}, "
        f"{machine_summary()}, load {os.getloadavg()[0]:.1f}, "
        f"client {args.client}, {pin.describe()}"
    )
    print("| arm | frames | p50 µs | p99 µs | p99.9 µs |\n|---|---|---|---|---|")
    for arm, r in rows.items():
        print(f"| {arm} | {r['frames']} | {r['p50_us']:.1f} | {r['p99_us']:.1f} | {r['p999_us']:.1f} |")
    ok = w["p99_us"] <= allowed
    share = {k: cpu[k] / cpu["wall"] if cpu["wall"] else float("nan") for k in ("monitor", "client")}
    print(
        f"during the watched blocks the monitor used {100 * share['monitor']:.1f} % of a core, the client "
        f"{100 * share['client']:.1f} %"
    )
    print(
        f"p99 watched / bare = {w['p99_us'] / a['p99_us']:.3f} (allowed <= {allowed:.1f} µs): "
        f"{'met' if ok else 'NOT met'}; telemetry recorder on in the watched arm"
    )
    if "burn" in rows:
        print(
            f"p99 with a busy process beside the loop / bare = {rows['burn']['p99_us'] / a['p99_us']:.3f}, "
            f"p50 {rows['burn']['p50_us'] / a['p50_us']:.3f} (no telemetry: what any work on the other cores costs)"
        )
    if "telemetry" in rows:
        t = rows["telemetry"]
        print(
            f"p99 telemetry alone / bare = {t['p99_us'] / a['p99_us']:.3f}, "
            f"watched / telemetry alone = {w['p99_us'] / t['p99_us']:.3f} (the monitor's own share)"
        )
    print(
        json.dumps(
            {
                "bench": "monitor_cost",
                "rows": rows,
                "p99_ratio": w["p99_us"] / a["p99_us"],
                "p99_allowed_us": allowed,
                "met": ok,
                "blocks": args.blocks,
                "frames_per_block": args.frames,
                "client": args.client,
                "poll_hz": args.poll_hz or CLIENTS[args.client][1],
                "pinning": pin.describe(),
                "telemetry": tel_stats,
                "monitor_core_share": share["monitor"],
                "client_core_share": share["client"],
                "commit": git_commit(),
                "machine": machine_summary(),
                **machine(load0, t0),
            }
        )
    )
    return 0


def _end_to_end_us(rec) -> np.ndarray:
    """Per-frame end-to-end latency (µs) of a :class:`LatencyRecorder`: command written − available."""
    from po4ao.agent.timing import AVAIL, CMD

    ns = rec.ns[: rec.n].astype(np.float64)  # as latency_stats: command of frame i - measurement of frame i-1
    e2e = ns[1:, CMD] - ns[:-1, AVAIL]
    return e2e[rec.e2e_valid[1 : rec.n]] / 1e3


if __name__ == "__main__":
    sys.exit(main())
