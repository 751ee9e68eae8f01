"""PO4AO through shared memory against the bench emulator, beside the same job in process (issue 13).

For each seed: ``po4ao run`` in process on ``tiny`` (+1 frame, the quick preset, sync mode),
then the same job with ``--backend rtc`` against ``po4ao bench-emulator`` (ISIO streams, its own
process, lockstep).  The first seed runs through shared memory twice: a live plant cannot be
re-seeded, but with the emulator in lockstep the same seed must give the same numbers.  Prints a
markdown table and a JSON line::

    python benchmarks/rtc_po4ao.py [--seeds 0 1 2 3 4] [--episodes 10] [--set KEY=VALUE ...]

``--set`` passes PO4AO overrides to every job (e.g. ``realtime.guard_fast_factor=2``: does the
fast divergence guard trip through shared memory, where a tight guard once starved PO4AO?).

Each job takes ~20-40 s on the 2-core machine.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
from pathlib import Path

_SET = ["--scenario", "tiny", "--set", "loop.extra_delay_frames=1", "--quick", "--heldout-frames", "0"]


def _run(args, out: Path) -> dict:
    p = subprocess.run(
        [sys.executable, "-m", "po4ao.cli", "run", *args, "--out", str(out), "--json", "--overwrite"],
        capture_output=True,
        text=True,
        env=dict(os.environ, OMP_NUM_THREADS="1"),
    )
    if p.returncode != 0:
        raise SystemExit(f"po4ao run {' '.join(args)} failed:\n{p.stderr[-3000:]}")
    return json.loads(p.stdout.strip().splitlines()[-1])


def _shm(seed: int, episodes: int, out: Path, extra: list[str]) -> dict:
    from po4ao.rtc.emulator import EmulatorProcess

    with EmulatorProcess("tiny", ["loop.extra_delay_frames=1"], seed=seed, idle_timeout_s=900) as emu:
        return _run(
            [
                "--backend",
                "rtc",
                "--bench",
                str(emu.bench),
                *_SET,
                "--episodes",
                str(episodes),
                "--seed",
                str(seed),
                *extra,
            ],
            out,
        )


def _var_ratio(s: dict) -> float:
    return (s["integrator_residual_rms_nm"] / s["po4ao_residual_rms_nm"]) ** 2


def _peak(s: dict) -> str:
    p = s.get("peak_ratio_max")
    return "n/a" if p is None else f"{p:.2f}"


def _ms(v) -> str:
    m = sum(v) / len(v)
    sd = math.sqrt(sum((x - m) ** 2 for x in v) / (len(v) - 1)) if len(v) > 1 else 0.0
    return f"{m:.3f} ± {sd:.3f}"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--out", default=None, help="run directories (default: a temporary directory)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="PO4AO override of every job")
    args = ap.parse_args()
    extra = [a for o in args.set for a in ("--set", o)]
    root = Path(args.out or tempfile.mkdtemp(prefix="po4ao-rtc-po4ao-"))
    rows = []
    for i, seed in enumerate(args.seeds):
        ip = _run([*_SET, "--episodes", str(args.episodes), "--seed", str(seed), *extra], root / f"inproc{seed}")
        shm = [_shm(seed, args.episodes, root / f"shm{seed}_{k}", extra) for k in range(2 if i == 0 else 1)]
        rows.append({"seed": seed, "inproc": ip, "shm": shm})
    print(
        "PO4AO on `tiny` (+1 frame, 2 frames total delay), quick preset, sync mode, "
        f"{args.episodes} PO4AO episodes of 300 frames after 4 warm-up episodes; ratio = best-gain integrator ‖o‖² "
        "/ PO4AO ‖o‖² over the last 2 episodes (training, not frozen); true-residual ratio = variance ratio of "
        "the residual in nm (through shared memory: from the emulator's metrics stream). Through shared memory "
        "the integrator reference runs as its own episodes on the live turbulence."
        + (f" Overrides: {', '.join(args.set)}." if args.set else "")
        + "\n"
    )
    print(
        "| seed | in process: ratio / true residual | shared memory: ratio / true residual | guard trips "
        "(in process; shm) | worst 10-frame stretch ÷ integrator (in process; shm) |"
    )
    print("|---|---|---|---|---|")
    for r in rows:
        ip = r["inproc"]
        shm = " ; ".join(f"{s['ratio']:.3f} / {_var_ratio(s):.3f}" for s in r["shm"])
        trips = f"{ip.get('guard_trips', 0)}; " + ", ".join(str(s.get("guard_trips", 0)) for s in r["shm"])
        peaks = "; ".join(_peak(s) for s in [ip, *r["shm"]])
        print(f"| {r['seed']} | {ip['ratio']:.3f} / {_var_ratio(ip):.3f} | {shm} | {trips} | {peaks} |")
    ip_r = [r["inproc"]["ratio"] for r in rows]
    shm_r = [r["shm"][0]["ratio"] for r in rows]
    print(f"| mean ± std | {_ms(ip_r)} | {_ms(shm_r)} | | |")
    rep = rows[0]["shm"]
    same = len(rep) > 1 and rep[0]["ratio"] == rep[1]["ratio"] and rep[0]["po4ao_residual"] == rep[1]["po4ao_residual"]
    print(
        f"\nSeed {rows[0]['seed']} through shared memory twice: "
        + (
            "identical ‖o‖² (bit for bit)."
            if same
            else f"**different** ({rep[0]['ratio']:.4f} vs {rep[1]['ratio']:.4f}): not reproducible."
        )
    )
    print(json.dumps({"seeds": args.seeds, "inproc_ratio": ip_r, "shm_ratio": shm_r, "shm_reproducible": same}))
    return 0 if same and min(shm_r) >= 1.4 else 1


if __name__ == "__main__":
    sys.exit(main())
