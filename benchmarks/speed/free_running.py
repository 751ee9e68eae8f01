"""PO4AO against the bench emulator on its own clock: sync and process training, several rates and seeds.

For each seed: ``po4ao run --backend rtc`` against ``po4ao bench-emulator`` in lockstep (the
reference: the bench waits for po4ao), then against the emulator free-running at each rate
(``--hz``), in sync mode (the integrator keeps the loop closed while a round trains) and with
``--parallel process``.  Each job's own best-gain integrator runs on the same bench at the same
rate.  Prints a markdown table (mean ± standard deviation over seeds) and one JSON line (every job's row; the
same rows on stderr as the jobs end)::

    python benchmarks/speed/free_running.py [--scenario ghost-like] [--rates 200 350 500] [--seeds 0 1 2]
        [--modes sync process] [--preset quick] [--json-out FILE]

Columns: the true-residual variance ratio integrator / PO4AO (what leads), the ‖o‖² ratio, PO4AO's
and the integrator's RMS residual (nm), the late fraction of PO4AO's frames (the emulator's count:
frames the DM kept the previous command), DM commands dropped, guard trips, the worst 10-frame
peak over the integrator's level, the gain relative to the same seed's lockstep run, and the
machine's 1-minute load average around the jobs (a free-running result needs the cores it runs on).

A free-running result depends on the machine's load: run it alone.  ~2 min per job at 200 Hz
with ``--preset quick`` on the 2-core machine.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

KEYS = (
    "rms_ratio",
    "ratio",
    "po4ao_residual_rms_nm",
    "integrator_residual_rms_nm",
    "late_fraction",
    "dropped_commands",
    "guard_trips",
    "peak_ratio_max",
    "wall_s",
)


def _job(bench: Path, out: Path, scenario_over: list[str], preset: str, seed: int, mode: str) -> dict:
    args = [
        sys.executable,
        "-m",
        "po4ao.cli",
        "run",
        "--backend",
        "rtc",
        "--bench",
        str(bench),
        "--preset",
        preset,
        "--heldout-frames",
        "0",
        "--seed",
        str(seed),
        "--out",
        str(out),
        "--json",
        "--overwrite",
    ]
    for o in scenario_over:
        args += ["--set", o]
    if mode != "sync":
        args += ["--parallel", mode]
    p = subprocess.run(args, capture_output=True, text=True, env=dict(os.environ, OMP_NUM_THREADS="1"))
    if p.returncode != 0:
        return {"error": p.stderr.strip().splitlines()[-1] if p.stderr.strip() else f"exit {p.returncode}"}
    return json.loads(p.stdout.strip().splitlines()[-1])


def one(scenario: str, over: list[str], preset: str, seed: int, hz: float | None, mode: str, work: Path) -> dict:
    from po4ao.rtc.emulator import EmulatorProcess

    tag = f"{'lockstep' if hz is None else f'{hz:g}Hz'}-{mode}-s{seed}"
    load0 = os.getloadavg()[0]
    with EmulatorProcess(
        scenario,
        over,
        seed=seed,
        hz=hz,
        idle_timeout_s=None if hz else 900,
        directory=tempfile.mkdtemp(prefix="po4ao-fr-"),
    ) as emu:
        s = _job(emu.bench, work / tag, over, preset, seed, mode)
    row = {"clock": "lockstep" if hz is None else hz, "mode": mode, "seed": seed}
    row.update({k: s.get(k) for k in KEYS})
    row["load"] = [round(load0, 2), round(os.getloadavg()[0], 2)]  # 1-min load average before and after
    if "error" in s:
        row["error"] = s["error"]
    return row


def _ms(v: list[float]) -> str:
    v = [x for x in v if x is not None and math.isfinite(x)]
    if not v:
        return "n/a"
    m = sum(v) / len(v)
    sd = math.sqrt(sum((x - m) ** 2 for x in v) / (len(v) - 1)) if len(v) > 1 else 0.0
    return f"{m:.3g} ± {sd:.2g}" if abs(m) < 10 else f"{m:.1f} ± {sd:.1f}"


def table(rows: list[dict]) -> str:
    lock = {r["seed"]: r for r in rows if r["clock"] == "lockstep"}
    groups: dict = {}
    for r in rows:
        groups.setdefault((str(r["clock"]), r["mode"]), []).append(r)
    out = [
        "| bench clock | training | seeds | true-residual var. ratio | ‖o‖² ratio | PO4AO nm | integrator nm "
        "| late fraction | DM commands dropped | guard trips | worst peak / integrator | gain vs lockstep | load |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for (clock, mode), g in groups.items():
        ok = [r for r in g if "error" not in r and r.get("rms_ratio")]
        rel = [
            r["rms_ratio"] / lock[r["seed"]]["rms_ratio"]
            for r in ok
            if clock != "lockstep" and r["seed"] in lock and lock[r["seed"]].get("rms_ratio")
        ]
        err = len(g) - len(ok)
        label = clock if clock == "lockstep" else f"{float(clock):g} Hz"
        out.append(
            f"| {label} | {mode} | {len(ok)}"
            + (f" ({err} failed)" if err else "")
            + f" | {_ms([r['rms_ratio'] for r in ok])} | {_ms([r['ratio'] for r in ok])} "
            f"| {_ms([r['po4ao_residual_rms_nm'] for r in ok])} | {_ms([r['integrator_residual_rms_nm'] for r in ok])} "
            f"| {_ms([r.get('late_fraction') for r in ok])} | {_ms([r.get('dropped_commands') for r in ok])} "
            f"| {sum(r.get('guard_trips') or 0 for r in ok)} | {_ms([r.get('peak_ratio_max') for r in ok])} "
            f"| {_ms(rel) if rel else '—'} "
            f"| {min(min(r['load']) for r in g):.1f}-{max(max(r['load']) for r in g):.1f} |"
        )
    return "\n".join(out)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="ghost-like")
    ap.add_argument("--extra-delay", type=int, default=1)
    ap.add_argument("--rates", type=float, nargs="+", default=[200.0, 350.0, 500.0])
    ap.add_argument("--modes", nargs="+", default=["sync", "process"], choices=["sync", "thread", "process"])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--preset", default="quick")
    ap.add_argument("--json-out", default=None, help="append one JSON line per job to this file")
    a = ap.parse_args(argv)
    over = [f"loop.extra_delay_frames={a.extra_delay}"]
    work = Path(tempfile.mkdtemp(prefix="po4ao-free-running-"))
    rows = []
    t0 = time.time()
    for seed in a.seeds:
        plan = [(None, "sync")] + [(hz, m) for hz in a.rates for m in a.modes]
        for hz, mode in plan:
            r = one(a.scenario, over, a.preset, seed, hz, mode, work)
            rows.append(r)
            print(json.dumps(r), file=sys.stderr, flush=True)  # progress; the table and one JSON line at the end
            if a.json_out:
                with open(a.json_out, "a") as f:
                    f.write(json.dumps(r) + "\n")
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    print(
        f"\n{a.scenario} +{a.extra_delay} frame, preset {a.preset}, seeds {a.seeds}; commit {commit}, "
        f"{time.strftime('%Y-%m-%d')}, {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
        f"{time.time() - t0:.0f} s\n"
    )
    print(table(rows))
    print(json.dumps({"bench": "free_running", "commit": commit, "rows": rows}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
