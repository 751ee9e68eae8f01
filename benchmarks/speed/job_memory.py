"""Where the main job's memory goes: its resident set size phase by phase, for each preset.

Runs ``po4ao run --scenario S --preset P --extra-delay 1 --seed N`` (sync mode) in a child
process per preset and samples the child's RSS (``/proc/PID/status`` ``VmRSS``) every 20 ms
while it runs; its log lines, time-stamped as they arrive, cut the run into phases:

- **gain scan**: up to ``best integrator gain``;
- **agent + integrator reference**: up to the first warm-up line (PO4AO's agent built, its
  replay buffers allocated, the reference run);
- **warm-up**: the warm-up episodes and the pre-training after them;
- **PO4AO episodes**: every other training episode (their rounds);
- **linear-path fits**: the intervals that end with a ``linear path fitted`` line (the round
  that fits; ``cpu-path`` only);
- **held-out evaluation**: from ``held-out evaluation`` to the end.

Per phase the peak RSS and the RSS it started from; then the floor every po4ao process pays
before any of it, measured in fresh processes: Python with torch imported, then one
ghost-like simulator built (numba's compiled frame), each as RSS.  Prints a markdown table and
a JSON line::

    python benchmarks/speed/job_memory.py [--presets cpu cpu-path] [--scenario ghost-like] [--seed 6]

~4 min (``cpu``) + ~8 min (``cpu-path``) on the 2-core machine; run it alone (the fits use
both cores; RSS does not depend on the load, the wall times do).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # benchmarks/_common.py
from _common import commit as _commit  # noqa: E402
from _common import machine_summary

PHASES = ("gain scan", "agent + integrator reference", "warm-up", "PO4AO episodes", "linear-path fits", "held-out")


def _rss_mb(pid: int) -> float | None:
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS"):
                    return int(line.split()[1]) / 1024
    except (FileNotFoundError, ProcessLookupError):
        return None
    return None


def _floor(scenario: str) -> dict:
    """RSS (MB) of a fresh process with torch imported, and with one ``scenario`` plant built after it."""
    code = (
        "import sys\n"
        "def rss():\n"
        "    for l in open('/proc/self/status'):\n"
        "        if l.startswith('VmRSS'): return int(l.split()[1]) / 1024\n"
        "import torch\n"
        "a = rss()\n"
        "from po4ao.sim import AOSystem, get_scenario\n"
        f"p = AOSystem(get_scenario({scenario!r}, ['loop.extra_delay_frames=1']), batch=1)\n"
        "print(a, rss())\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    return {"python_torch_mb": float(out[0]), "with_simulator_mb": float(out[1])}


def _phase(line: str, state: dict) -> str:
    """The phase the interval ending with log ``line`` belongs to (``state`` carries what came before)."""
    if state.get("heldout"):
        return "held-out"
    if line.startswith("best integrator gain"):
        state["scanned"] = True
        return "gain scan"
    if not state.get("scanned"):
        return "gain scan"
    if line.startswith("warm-up:") and not state.get("warm"):
        state["warm"] = True
        return "agent + integrator reference"
    if not state.get("warm"):
        return "agent + integrator reference"
    if line.startswith("linear path fitted"):
        return "linear-path fits"
    if line.startswith("held-out evaluation"):
        state["heldout"] = True
        return "PO4AO episodes"
    if "[warmup]" in line or line.startswith("warm-up done"):
        return "warm-up"
    return "PO4AO episodes"


def measure(preset: str, scenario: str, seed: int) -> dict:
    out = tempfile.mkdtemp(prefix=f"po4ao-job-memory-{preset}-")
    cmd = [sys.executable, "-m", "po4ao.cli", "run", "--scenario", scenario, "--preset", preset]
    cmd += ["--extra-delay", "1", "--seed", str(seed), "--out", out, "--overwrite"]
    t0 = time.time()
    env = dict(os.environ, PYTHONUNBUFFERED="1")  # each log line when it is written: its time cuts the phases
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, bufsize=1, env=env)
    samples: list[tuple[float, float]] = []
    done = threading.Event()

    def sample():
        while not done.is_set():
            r = _rss_mb(p.pid)
            if r is not None:
                samples.append((time.time(), r))
            time.sleep(0.02)

    th = threading.Thread(target=sample, daemon=True)
    th.start()
    lines = [(time.time(), line.rstrip()) for line in p.stdout]
    p.wait()
    done.set()
    th.join()
    if p.returncode != 0:
        tail = "\n".join(x for _, x in lines[-30:])
        raise SystemExit(f"{' '.join(cmd)} failed ({p.returncode}):\n{tail}")
    cuts, state = [], {}
    for t, line in lines:
        cuts.append((t, _phase(line, state)))
    cuts.append((float("inf"), "held-out" if state.get("heldout") else "PO4AO episodes"))
    phases: dict[str, dict] = {}
    start = t0
    for t_end, name in cuts:
        sel = [r for t, r in samples if start <= t < t_end]
        if sel:
            ph = phases.setdefault(name, {"peak_mb": 0.0, "start_mb": sel[0], "intervals": 0})
            ph["peak_mb"] = max(ph["peak_mb"], max(sel))
            ph["intervals"] += 1
        start = t_end
    return {
        "preset": preset,
        "wall_s": time.time() - t0,
        "peak_mb": max(r for _, r in samples),
        "phases": phases,
        "samples": len(samples),
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--presets", nargs="+", default=["cpu", "cpu-path"])
    ap.add_argument("--scenario", default="ghost-like")
    ap.add_argument("--seed", type=int, default=6)
    args = ap.parse_args(argv)
    t0 = time.time()
    floor = _floor(args.scenario)
    runs = [measure(p, args.scenario, args.seed) for p in args.presets]
    print(
        f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, commit {_commit()}, {machine_summary()}, "
        f"{time.time() - t0:.0f} s: `po4ao run --scenario {args.scenario} --preset P --extra-delay 1 --seed "
        f"{args.seed}` (sync mode), the child's RSS sampled every 20 ms, cut into phases by its log lines.\n"
    )
    print("| phase | " + " | ".join(f"`{r['preset']}` peak MB (from)" for r in runs) + " |")
    print("|---|" + "---|" * len(runs))
    for name in PHASES:
        cells = []
        for r in runs:
            ph = r["phases"].get(name)
            cells.append("—" if ph is None else f"{ph['peak_mb']:.0f} ({ph['start_mb']:.0f})")
        if any(c != "—" for c in cells):
            print(f"| {name} | " + " | ".join(cells) + " |")
    print("| **the job's peak** | " + " | ".join(f"**{r['peak_mb']:.0f}**" for r in runs) + " |")
    print("| wall time (s) | " + " | ".join(f"{r['wall_s']:.0f}" for r in runs) + " |")
    print(
        f"\nThe floor of every po4ao process, fresh processes: Python with torch imported "
        f"{floor['python_torch_mb']:.0f} MB; with one {args.scenario} simulator built after it (numba's "
        f"compiled frame, the calibration) {floor['with_simulator_mb']:.0f} MB."
    )
    print(json.dumps({"floor": floor, "runs": runs, "commit": _commit(), "cpu": machine_summary()}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
