"""The main job as RESULTS.md reports it: ``po4ao run`` with wall time and maximum RSS.

Runs ``po4ao run --scenario S --preset P --extra-delay D --seed N --json`` in a child
process (held-out frozen evaluation included, the command's default), measures the child's
maximum resident set size (``resource.getrusage``), and prints a markdown table of the
summary (both metrics, both controllers, held-out ratio, first episode, guard trips,
mode) and the JSON summary as the last line::

    python benchmarks/studies/main_job.py [--scenario ghost-like] [--preset cpu] [--extra-delay 1] [--seed 0]
        [--out DIR] [--set KEY=VALUE ...] [--po4ao-arg=--parallel --po4ao-arg=process ...] [--no-numba]

``--no-numba`` runs the child with ``PO4AO_NO_NUMBA=1``: the simulator's torch/numpy path instead
of its compiled frame (docs/simulator.md); the kernel used is printed with the table.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="ghost-like")
    ap.add_argument("--preset", default="cpu")
    ap.add_argument("--extra-delay", type=int, default=1)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=None, help="run directory (default: a temporary one)")
    ap.add_argument("--set", dest="overrides", action="append", default=[])
    ap.add_argument("--po4ao-arg", dest="extra", action="append", default=[], help="passed to po4ao run")
    ap.add_argument("--no-numba", action="store_true", help="the simulator's torch path (PO4AO_NO_NUMBA=1)")
    args = ap.parse_args(argv)
    out = args.out or tempfile.mkdtemp(prefix="po4ao-main-job-")
    cmd = [
        sys.executable,
        "-m",
        "po4ao.cli",
        "run",
        "--scenario",
        args.scenario,
        "--preset",
        args.preset,
        "--extra-delay",
        str(args.extra_delay),
        "--seed",
        str(args.seed),
        "--out",
        out,
        "--overwrite",
        "--json",
        *[a for o in args.overrides for a in ("--set", o)],
        *args.extra,
    ]
    load0, t0 = os.getloadavg()[0], time.time()
    env = dict(os.environ, OMP_NUM_THREADS="1", **({"PO4AO_NO_NUMBA": "1"} if args.no_numba else {}))
    kernel = subprocess.run(
        [sys.executable, "-c", "from po4ao.sim.kernels import resolve; print(resolve('auto'))"],
        capture_output=True,
        text=True,
        env=env,
    ).stdout.strip()
    p = subprocess.run(cmd, capture_output=True, text=True, env=env)
    wall = time.time() - t0
    if p.returncode != 0:
        print(p.stderr[-3000:], file=sys.stderr)
        return p.returncode
    s = json.loads(p.stdout.strip().splitlines()[-1])
    rss_mb = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024  # kB on Linux
    commit = subprocess.run(
        ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, cwd=Path(__file__).parent
    ).stdout.strip()
    print(
        f"`po4ao run --scenario {args.scenario} --preset {args.preset} --extra-delay {args.extra_delay} "
        f"--seed {args.seed}{''.join(' --set ' + o for o in args.overrides)}{''.join(' ' + a for a in args.extra)}`"
        f" ({s.get('mode', '?')} mode, simulator kernel {kernel}). "
        f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, "
        f"{platform.machine()} {os.cpu_count()} cores, commit {commit}, load {load0:.1f} -> "
        f"{os.getloadavg()[0]:.1f}.\n"
    )
    g = s.get("integrator_gain")
    print(
        f"| | best-gain integrator (g = {g:.2f}) | PO4AO ({args.preset}) |"
        if g is not None
        else f"| | best-gain integrator | PO4AO ({args.preset}) |"
    )
    print("|---|---|---|")
    print(f"| mean ‖o‖² per frame, last 20% of episodes | {s['integrator_residual']:.4g} | {s['po4ao_residual']:.4g} |")
    if "po4ao_residual_rms_nm" in s:
        print(f"| residual RMS (nm) | {s['integrator_residual_rms_nm']:.1f} | {s['po4ao_residual_rms_nm']:.1f} |")
    if "po4ao_strehl" in s:
        print(f"| Strehl (Maréchal, science band) | {s['integrator_strehl']:.3f} | {s['po4ao_strehl']:.3f} |")
    print()
    print(
        f"- ratio integrator / PO4AO (‖o‖², training seed) **{s['ratio']:.3f}**; true-residual variance "
        f"ratio {s.get('rms_ratio', float('nan')):.3f}"
    )
    if s.get("heldout_ratio") is not None:
        print(
            f"- frozen held-out ratio {s['heldout_ratio']:.3f} on seeds {s.get('heldout_seeds')} "
            f"(worst block {s.get('heldout_min_block_ratio', float('nan')):.2f}; true-residual "
            f"{s.get('heldout_rms_ratio', float('nan')):.3f})"
        )
    print(
        f"- first PO4AO episode ratio {s.get('first_episode_ratio', float('nan')):.2f}; guard trips "
        f"{s.get('guard_trips')}"
    )
    print(f"- wall time {wall:.0f} s; maximum RSS {rss_mb:.0f} MB")
    s.update({"wall_s_measured": wall, "max_rss_mb": rss_mb, "commit": commit, "sim_kernel": kernel})
    print(json.dumps(s))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
