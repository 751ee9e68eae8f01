"""Regenerate benchmarks/RESULTS.md from the code: every block between run_all markers, and its front table.

Each benchmark below is a script (``benchmarks/speed/``, ``benchmarks/studies/``) or po4ao command
that measures side by side and prints markdown (and a JSON line last).  ``run_all`` runs the
selected ones, and replaces the block of each in RESULTS.md::

    <!-- BEGIN run_all:NAME -->
    ... generated: stamp (date, commit, machine, load, wall time) + the script's markdown ...
    <!-- END run_all:NAME -->

and writes ``benchmarks/records/NAME.json`` (date, commit, machine, mode, seeds, wall time and the
script's JSON line).  Prose outside the markers is kept.  A block missing from the file is
appended under a new heading.  A benchmark that fails leaves its old block in place, marked as not
regenerated at this commit, and makes ``run_all`` exit non-zero.

``--front-page`` measures nothing: it rebuilds the table at the top of RESULTS.md (between
``<!-- BEGIN front_page -->`` markers) from the records' ``front`` rows (:func:`front_table`).

**Cost.** Every entry of :data:`BENCHMARKS` has a block in RESULTS.md, and its minutes are that
block's recorded wall time (one, ``free_running``, is twice its block's half: see
:data:`ESTIMATED`).  The whole set takes **about 542 minutes (9.0 hours)** on the 2-core machine
(the sum of the entries, checked by tests/test_run_all.py).  :data:`CANDIDATES` (25 entries, about
645 minutes estimated) have never produced a block and are not run by a plain ``run_all``;
``--only NAME`` runs one.  ``--only`` selects::

    python benchmarks/run_all.py --list
    python benchmarks/run_all.py --only heldout_seeds_tiny shm_floor
    python benchmarks/run_all.py --front-page   # the front table from benchmarks/records/, no measurement
    python benchmarks/run_all.py --front-rows   # every entry behind the front table at one commit, then the table
    python benchmarks/run_all.py                # every entry of BENCHMARKS
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import re
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
PY = sys.executable
RECORDS = HERE / "records"
sys.path.insert(0, str(HERE))  # _common.py
from _common import machine_summary  # noqa: E402


def _po4ao(*args: str) -> list[str]:
    return [PY, "-m", "po4ao.cli", *args]


def _script(path: str, *args: str) -> list[str]:
    """``python benchmarks/PATH ARGS`` (PATH: ``speed/x.py``, ``studies/x.py``, ``experiment.py``)."""
    return [PY, str(HERE / path), *args]


def _path_vs_predictor(
    variant: str, heldout: tuple[str, str] = ("3000", "3001"), preset: str | None = None
) -> list[str]:
    """``studies/linear_gap.py``: PO4AO's ``variant`` vs the linear predictor on ghost-like, training
    seeds 4-6, the held-out seeds ``heldout``, a 200-frame hand-over (``preset``: ``--preset``)."""
    return _script(
        "studies/linear_gap.py",
        "--scenario",
        "ghost-like",
        *(("--preset", preset) if preset else ()),
        "--seeds",
        "4",
        "5",
        "6",
        "--heldout",
        *heldout,
        "--handover",
        "200",
        "--variant",
        variant,
    )


STEPS_3X_LRDECAY = (
    "training.dynamics_steps=90,training.policy_steps=45,training.warmup_dynamics_steps=900,"
    "training.warmup_policy_steps=450,training.lr_policy=1e-3,training.lr_policy_final=2.5e-4"
)


BENCHMARKS: dict[str, tuple[list[str], float, str]] = {
    # name: (command, minutes on the 2-core machine, what it measures); the minutes are the wall time
    # its block in RESULTS.md records (rounded up; see ESTIMATED for the one that is not)
    "main_job": (_script("studies/main_job.py"), 5, "the main job on ghost-like, cpu preset, +1 frame, seed 0 (sync)"),
    "main_job_realtime": (
        _script(
            "studies/main_job.py",
            "--po4ao-arg=--parallel",
            "--po4ao-arg=process",
            "--po4ao-arg=--realtime",
            "--po4ao-arg=350",
        ),
        4,
        "the same job with training in a process, paced at 350 Hz",
    ),
    "heldout_seeds": (
        _script(
            "studies/heldout_seeds.py",
            "--seeds",
            "4",
            "5",
            "6",
            "--heldout",
            "2000",
            "2001",
            "--out",
            "/tmp/po4ao-run-all-heldout",
        ),
        23,
        "three training seeds, each frozen on two held-out seeds",
    ),
    "heldout_seeds_tiny": (
        _script(
            "studies/heldout_seeds.py",
            "--scenario",
            "tiny",
            "--seeds",
            "4",
            "5",
            "6",
            "--heldout",
            "2000",
            "2001",
            "--out",
            "/tmp/po4ao-run-all-heldout-tiny",
        ),
        6,
        "the same on tiny (first PO4AO episode, frozen held-out ratio)",
    ),
    "heldout_seeds_3x": (
        _script(
            "studies/heldout_seeds.py",
            "--seeds",
            "4",
            "5",
            "6",
            "--heldout",
            "2000",
            "2001",
            "--set",
            "training.dynamics_steps=90",
            "--set",
            "training.policy_steps=45",
            "--set",
            "training.warmup_dynamics_steps=900",
            "--set",
            "training.warmup_policy_steps=450",
            "--out",
            "/tmp/po4ao-run-all-heldout-3x",
        ),
        32,
        "the cpu preset with 3x the gradient steps per round, same seeds as heldout_seeds",
    ),
    "heldout_seeds_paper": (
        _script(
            "studies/heldout_seeds.py",
            "--preset",
            "cpu-paper",
            "--seeds",
            "4",
            "5",
            "6",
            "--heldout",
            "2000",
            "2001",
            "--out",
            "/tmp/po4ao-run-all-heldout-paper",
        ),
        23,
        "the paper's method (cpu-paper) on the same three training seeds and held-out seeds",
    ),
    "deviations": (
        _script(
            "studies/deviations.py",
            "--seeds",
            "4",
            "5",
            "6",
            "--heldout",
            "2000",
            "2001",
            "--jobs",
            "2",
            "--out",
            "/tmp/po4ao-run-all-deviations",
        ),
        54,
        "each of po4ao's deviations from the paper's method reverted alone, cpu preset, seeds 4-6",
    ),
    "linear_gap": (
        _script("studies/linear_gap.py"),
        19,
        "PO4AO (cpu, cpu with 3x steps) vs the linear predictor, tiny, held-out seeds",
    ),
    "linear_frames": (
        _script("studies/linear_frames.py"),
        18,
        "the linear predictor's ratio against its telemetry frames, ghost-like",
    ),
    "paper_method": (
        _script("studies/main_job.py", "--preset", "cpu-paper"),
        5,
        "the paper's method at cpu size (ablation of po4ao's deviations), seed 0",
    ),
    "cascade": (
        _script("studies/main_job.py", "--scenario", "ghost-cascade"),
        8,
        "PO4AO on the paper's two-stage setting, live first stage",
    ),
    "cascade_seeds": (
        _script(
            "studies/heldout_seeds.py",
            "--scenario",
            "ghost-cascade",
            "--seeds",
            "4",
            "5",
            "6",
            "--heldout",
            "2000",
            "2001",
            "--out",
            "/tmp/po4ao-run-all-cascade",
        ),
        35,
        "PO4AO on ghost-cascade (+1 frame), three training seeds, each frozen on two held-out seeds",
    ),
    "cascade_seeds_noise": (
        _script(
            "studies/heldout_seeds.py",
            "--scenario",
            "ghost-cascade",
            "--seeds",
            "4",
            "5",
            "6",
            "--heldout",
            "2000",
            "2001",
            "--set",
            "rl.warmup_noise_reference=integrator",
            "--set",
            "rl.warmup_noise_initial_pct=47",
            "--set",
            "rl.warmup_noise_min_pct=23",
            "--out",
            "/tmp/po4ao-run-all-cascade-noise",
        ),
        33,
        "the same with the warm-up noise relative to the integrator's residual (ghost-like's "
        "2 % -> 1 % of stroke is 47 % -> 23 % of it)",
    ),
    "bench_latency_rtc": (
        _po4ao("bench", "latency", "--backend", "rtc"),
        2,
        "end-to-end latency through shared memory vs in process",
    ),
    "shm_floor": (
        _script("speed/shm_floor.py"),
        1,
        "process-to-process wake-up: pipe and ISIO ping-pong (the overhead's floor)",
    ),
    "rtc_po4ao": (_script("speed/rtc_po4ao.py"), 10, "PO4AO through shared memory vs in process on tiny, five seeds"),
    "free_running": (
        _script(
            "speed/free_running.py",
            "--scenario",
            "ghost-like",
            "--rates",
            "200",
            "350",
            "500",
            "--modes",
            "sync",
            "process",
            "--seeds",
            "0",
            "1",
            "2",
        ),
        32,
        "PO4AO against the emulator on its own clock (200/350/500 Hz, sync and process) vs lockstep, "
        "ghost-like +1, quick preset, three seeds (run it alone: the late fraction depends on the load)",
    ),
    "soak": (
        _script("speed/soak.py", "--frames", "1000000", "--hz", "1000"),
        18,
        "1 000 000 frames through shared memory, process training, free-running emulator at 1 kHz: "
        "lost/torn frames, each process's RSS and the control step's p99.9, first tenth vs last",
    ),
    "soak_500hz_spin": (
        _script("speed/soak.py", "--frames", "1000000", "--hz", "500", "--spin-us", "2000"),
        36,
        "the soak at 500 Hz with the reader busy-polling 2 ms before it sleeps (1 000 000 frames, 33 min of "
        "bench clock): lost/torn frames, RSS and p99.9 drift, late frames (run it alone)",
    ),
    "main_job_cpu_path": (
        _script("studies/main_job.py", "--preset", "cpu-path", "--seed", "6"),
        8,
        "the main job with the cpu-path preset (run it alone: its fits use both cores)",
    ),
    "gain_floor": (
        _script("studies/gain_floor.py"),
        18,
        "the guard's gain floor with the DM shifted 0/80/120 µm after training: cpu, training seeds 4/5/6, "
        "held-out 3006/3007, frozen, with the floor off and at 1.1",
    ),
    "gain_floor_cpu_path": (
        _script("studies/gain_floor.py", "--preset", "cpu-path", "--out", "/tmp/po4ao-gain-floor-cpu-path"),
        40,
        "the gain floor with the DM shifted 0/80/120 µm after training, as gain_floor, for cpu-path (its path "
        "supervisor on): training seeds 4/5/6, held-out 3006/3007, frozen (run it alone: its fits use both cores)",
    ),
    "job_memory": (
        _script("speed/job_memory.py"),
        11,
        "the main job's RSS phase by phase (gain scan, agent, warm-up, episodes, fits, held-out) for cpu and "
        "cpu-path, and the floor of a po4ao process (torch, the simulator); run it alone",
    ),
    "cpu_path_misregistration": (
        _script(
            "studies/path_supervisor.py",
            *("--presets", "cpu-path", "--seed", "6", "--heldout", "3004", "3005"),
            *("--shifts", "0.27", "0.405", "--train-shift", "0.27", "0.405", "--out", "/tmp/po4ao-run-all-path-sup"),
        ),
        10,
        "cpu-path behind its path supervisor with the DM shifted 80/120 µm after training, frozen (held-out "
        "3004/3005) and still learning (3004), training seed 6 (run it alone: its fits use both cores)",
    ),
    "state_linear_fit_memory": (
        _script("speed/state_linear_fit_memory.py"),
        2,
        "the peak memory of one fit of the state-space law at the ghost-like size (8 100 features), in units "
        "of its Gram matrix",
    ),
    "linear_gap_pyramid": (
        _script(
            "studies/linear_gap.py",
            "--scenario",
            "ghost-like",
            "--backend",
            "oopao",
            "--set",
            "wfs.kind=pyramid",
            "--seeds",
            "4",
            "--heldout",
            "3000",
            "--handover",
            "200",
            "--variant",
            "cpu=",
        ),
        45,
        "PO4AO vs the linear predictor on OOPAO's pyramid WFS",
    ),
    "misregistration_linear": (
        _script("studies/misregistration_linear.py"),
        21,
        "PO4AO (frozen and still learning) vs the linear predictors and integrators, DM shifted after calibration",
    ),
    "linear_frames_local": (
        _script(
            "studies/linear_frames.py",
            "--local-radius",
            "2",
            "--no-mimo",
            "--frames-list",
            "1000",
            "2500",
            "5000",
            "25000",
        ),
        8,
        "the local linear predictor's ratio against its telemetry frames, ghost-like",
    ),
    "experiment_misregistration": (
        _script("experiment.py", "misregistration", "--", "--seeds", "0", "1", "--jobs", "2"),
        15,
        "the paper's misregistration experiment, training seeds 0 and 1",
    ),
}

# Entries whose block was never produced: estimated minutes (by the entry's own parameters against the
# measured entries it resembles), never run by a plain ``run_all``.  ``--only NAME`` runs one and appends
# its block; then it moves to BENCHMARKS with the block's wall time (tests/test_run_all.py checks both).
CANDIDATES: dict[str, tuple[list[str], float, str]] = {
    "baselines_every_delay": (
        _script(
            "studies/baselines.py",
            *("--delays", "0", "1", "2", "--heldout", "3000", "3001", "--local-radius", "2"),
            *("--po4ao-seeds", "4", "5", "6", "--po4ao-delays", "0", "2"),
        ),
        70,
        "every baseline at every delay (best-gain and modal-gain integrators, MIMO and local linear predictors; "
        "cpu at +0/+2, training seeds 4-6), ghost-like, held-out seeds 3000/3001",
    ),
    "soak_700hz_spin": (
        _script("speed/soak.py", "--frames", "200000", "--hz", "700", "--spin-us", "1400"),
        6,
        "200 000 frames at 700 Hz with the reader busy-polling 1.4 ms: whether this machine holds a rate "
        "above 500 Hz (late frames, unapplied commands, guard trips; run it alone)",
    ),
    "turbulence_cost": (
        _script("speed/turbulence_cost.py", "--cascade"),
        3,
        "simulator frames/s, extruded vs periodic screens, live vs replayed cascade",
    ),
    "sim_speed": (_script("speed/sim_speed.py"), 5, "simulator frames/s, one system and batched"),
    "latency_history": (_script("speed/latency_history.py"), 3, "control step with/without the history precompute"),
    "forward_backends": (_script("speed/forward_backends.py"), 3, "CPU forward backends and core pinning"),
    "train_round": (
        _script("speed/train_round.py"),
        8,
        "the cpu preset's training round (fp32, bf16), alone and beside a busy core, and its arithmetic floor",
    ),
    "main_job_kernels": (
        _script("studies/main_job.py", "--seed", "6"),
        6,
        "the cpu main job with the simulator's compiled frame (compare main_job_torch_kernel)",
    ),
    "main_job_torch_kernel": (
        _script("studies/main_job.py", "--seed", "6", "--no-numba"),
        6,
        "the same job on the simulator's torch path",
    ),
    "handover": (
        _script("studies/handover.py"),
        20,
        "the frozen policy engaged after an integrator hand-over, 10 000 frames on two unseen seeds",
    ),
    "linear_sweep": (
        _script(
            "studies/linear_gap.py",
            "--scenario",
            "ghost-like",
            "--seeds",
            "0",
            "--heldout",
            "1000",
            "--handover",
            "200",
            "--variant",
            "cpu=",
            "--variant",
            "cpu, 32 filters=nn.filters=32",
            "--variant",
            "cpu, k 32=mdp.n_history=32",
            "--variant",
            "cpu, horizon 8=mdp.horizon=8",
            "--variant",
            "cpu, ensemble 5=nn.ensemble_size=5",
            "--variant",
            "cpu, 3x steps + lr decay=" + STEPS_3X_LRDECAY,
        ),
        60,
        "one change at a time against the linear predictor, ghost-like, tuning seed 0",
    ),
    "frozen_drift": (
        _script(
            "studies/frozen_drift.py",
            "/tmp/po4ao-run-all-vib32",
            "--train",
            "--scenario ghost-like-vibration --preset cpu --extra-delay 1 --seed 0 --set mdp.n_history=32",
        ),
        12,
        "the frozen k = 32 vibration policy per block at leaks 0.99/0.98/0.95, by KL-mode group",
    ),
    "state_linear": (
        _script("studies/state_linear.py", "--k", "16", "24", "32"),
        10,
        "the best linear controller in PO4AO's state alone, on the MIMO predictor's telemetry, ghost-like +1",
    ),
    "state_linear_levels": (
        _script("studies/state_linear.py", "--k", "16", "32", "--levels", "0", "4"),
        15,
        "the same law with 4 pseudo-open-loop levels (it then reads the DM command)",
    ),
    "linear_path": (
        _path_vs_predictor(
            "linear path k32 fit30=mdp.n_history=32,nn.linear_path=true,nn.linear_path_fit_episodes=30",
        ),
        45,
        "PO4AO with its linear path fitted after 30 episodes vs the MIMO predictor, held-out seeds",
    ),
    "linear_path_levels": (
        _path_vs_predictor(
            "linear path k32 fit30 levels4=mdp.n_history=32,nn.linear_path=true,"
            "nn.linear_path_fit_episodes=30,nn.linear_path_levels=4",
        ),
        50,
        "the same with 4 pseudo-open-loop levels in the path's law (it reads the DM command)",
    ),
    "linear_path_refit": (
        _path_vs_predictor(
            "linear path k32 fit30 refit10 levels4=mdp.n_history=32,nn.linear_path=true,"
            "nn.linear_path_fit_episodes=30,nn.linear_path_refit_episodes=10,"
            "nn.linear_path_levels=4",
            heldout=("3002", "3003"),
        ),
        100,
        "the level path refitted after 40 and 50 episodes, on held-out seeds 3002/3003",
    ),
    "state_linear_fit_cost": (
        _script("speed/state_linear_fit_cost.py"),
        9,
        "one fit of the state-space law, part by part (dense vs lagged Gram, a ridge solve)",
    ),
    "cpu_path": (
        _path_vs_predictor("cpu-path=", heldout=("3004", "3005"), preset="cpu-path"),
        60,
        "the cpu-path preset (k = 24, level path refitted) vs the MIMO predictor, held-out seeds 3004/3005",
    ),
    "linear_gap_faint": (
        _script(
            "studies/linear_gap.py",
            "--scenario",
            "ghost-like-faint",
            "--seeds",
            "4",
            "--heldout",
            "3000",
            "--variant",
            "cpu, 130 episodes=rl.episodes=130",
        ),
        21,
        "PO4AO vs the linear predictor at low flux (ghost-like-faint)",
    ),
    "deviations_tuning": (
        _script(
            "studies/deviations.py",
            "--only",
            "cpu",
            "optim",
            "lr",
            "noclip",
            "lrdecay",
            "leak98",
            "--seeds",
            "0",
            "2",
            "--heldout",
            "1000",
            "1001",
            "--jobs",
            "2",
            "--out",
            "/tmp/po4ao-run-all-deviations-tuning",
        ),
        40,
        "the optimiser, the decaying rate and the leak candidate on the tuning seeds 0 and 2",
    ),
    "experiment_delay": (_script("experiment.py", "delay", "--", "--jobs", "2"), 15, "the paper's delay experiment"),
    "experiment_flux": (_script("experiment.py", "flux", "--", "--jobs", "2"), 10, "the paper's low-flux experiment"),
    "experiment_history": (
        _script("experiment.py", "history", "--", "--jobs", "2"),
        28,
        "the paper's history-length experiment",
    ),
    "experiment_misregistration_fast": (
        _script(
            "experiment.py",
            "misregistration",
            "--",
            "--set",
            "realtime.guard_fast_factor=2",
            "--set",
            "realtime.guard_follow=true",
        ),
        40,
        "the same with the fast guard at 2x and a level that follows the system",
    ),
}


# Entries whose minutes are not their block's wall time, and why.
ESTIMATED = {
    "free_running": "its block holds the process rows only (936 s); the sync rows took as long (RESULTS.md), "
    "so the entry is estimated at twice that",
}


def _commit() -> str:
    r = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, cwd=HERE)
    # RESULTS.md itself is what run_all rewrites between benchmarks: not a change to the measured code
    dirty = subprocess.run(
        ["git", "status", "--porcelain", "--untracked-files=no", "--", ":/", ":(top,exclude)benchmarks/RESULTS.md"],
        capture_output=True,
        text=True,
        cwd=HERE,
    ).stdout.strip()
    return r.stdout.strip() + ("+dirty" if dirty else "")


def _markdown(stdout: str) -> str:
    """The script's output without a trailing JSON line."""
    lines = stdout.rstrip().splitlines()
    if lines and lines[-1].lstrip().startswith("{"):
        lines = lines[:-1]
    return "\n".join(lines).strip()


def replace_block(text: str, name: str, body: str) -> str:
    """``text`` with the run_all block ``name`` replaced by ``body`` (appended if missing)."""
    begin, end = f"<!-- BEGIN run_all:{name} -->", f"<!-- END run_all:{name} -->"
    block = f"{begin}\n{body}\n{end}"
    pat = re.compile(re.escape(begin) + r".*?" + re.escape(end), re.S)
    if pat.search(text):
        return pat.sub(lambda _: block, text, count=1)
    return text.rstrip() + f"\n\n## {name} (`benchmarks/run_all.py`)\n\n{block}\n"


def mark_failed(text: str, name: str, commit: str, why: str) -> str:
    """Prefix the old block ``name`` with a line saying it was not regenerated at ``commit``."""
    begin = f"<!-- BEGIN run_all:{name} -->"
    note = f"> **Not regenerated at {commit}** ({why}); the numbers below are from an older commit."
    if begin not in text:
        return replace_block(text, name, note)
    return text.replace(begin, f"{begin}\n{note}", 1)


def block_wall_s(text: str, name: str) -> float | None:
    """The wall time (s) the stamp of block ``name`` records; None without a block or a stamp."""
    m = re.search(re.escape(f"<!-- BEGIN run_all:{name} -->") + r"\n(.*?)\n", text)
    if not m:
        return None
    w = re.search(r", ([\d ]+) s[:.]", m.group(1))
    return float(w.group(1).replace(" ", "")) if w else None


def has_block(text: str, name: str) -> bool:
    """Block ``name`` is in ``text`` and holds more than whitespace."""
    m = re.search(
        re.escape(f"<!-- BEGIN run_all:{name} -->") + r"(.*?)" + re.escape(f"<!-- END run_all:{name} -->"), text, re.S
    )
    return bool(m and m.group(1).strip())


def _arg_values(cmd: list[str], *flags: str) -> list[str]:
    """The values after any of ``flags`` in ``cmd`` (up to the next ``--option``)."""
    out, take = [], False
    for a in cmd:
        if a in flags:
            take = True
        elif a.startswith("--"):
            take = False
        elif take:
            out.append(a)
    return out


def _mode(cmd: list[str]) -> str:
    """sync, parallel (process/thread training) or paced (``--realtime HZ``), from the command line."""
    joined = " ".join(cmd)
    if "--realtime" in joined:
        return "paced"
    return "parallel" if "--parallel" in joined or "process" in _arg_values(cmd, "--modes") else "sync"


# Entries whose JSON line gives front-table rows (studies/heldout_seeds.py's, plain preset); the other records'
# rows are transcribed and stay as they are when their entry is re-measured (marked so).
FRONT_FROM_JSON = {
    "heldout_seeds",
    "cascade_seeds",
    "gain_floor",
    "gain_floor_cpu_path",
    "baselines_every_delay",
    "cpu_path_misregistration",
}


def _trips(rows: list[dict]) -> str | None:
    """The divergence guard's trips over a study's runs (``guard_trips``: each run's trip frames), e.g. "2 in 6 runs"."""
    if not rows or any("guard_trips" not in r for r in rows):
        return None
    n = sum(len(r["guard_trips"] or []) for r in rows)
    return f"{n} in {len(rows)} run{'s' if len(rows) > 1 else ''}"


def _gain_floor_rows(values: dict) -> list[dict]:
    """studies/gain_floor.py's rows: per shift (> 0), its preset frozen with the gain floor on, and at 120 µm off."""
    rows, out = values.get("rows") or [], []
    preset = values.get("preset", "cpu")  # blocks before the study's --preset were all `cpu`
    for shift in sorted({r["shift_pitch"] for r in rows}):
        for arm in ("on", "off"):
            sel = [r for r in rows if r["shift_pitch"] == shift and r["arm"] == arm]
            if not sel or shift == 0 or (arm == "off" and shift < 0.4):
                continue
            ratio = [r["ratio"] for r in sel]
            m = sum(ratio) / len(ratio)
            sd = math.sqrt(sum((x - m) ** 2 for x in ratio) / (len(ratio) - 1)) if len(ratio) > 1 else 0.0
            nm = [r["po4ao_nm"] for r in sel]
            worse = sum(r["po4ao_nm"] > r["integrator_nm"] for r in sel)
            g = sel[0]["min_gain"]
            out.append(
                {
                    "scenario": f"misregistration {round(shift * 30) * 10} µm, +1",  # 0.27, 0.405 pitch: 80, 120
                    "controller": f"PO4AO `{preset}`"
                    + (" + path supervisor" if preset == "cpu-path" else "")
                    + (f" (gain floor {g:g}, the default)" if arm == "on" else ", gain floor off"),
                    "training": None,
                    "frozen": [m, sd],
                    "nm": f"{min(nm):.1f}-{max(nm):.1f} ({worse} of {len(sel)} worse than the integrator)",
                    "integrator_nm": f"{min(r['integrator_nm'] for r in sel):.1f}-"
                    f"{max(r['integrator_nm'] for r in sel):.1f}",
                    "seeds": f"{'/'.join(sorted({str(r['training_seed']) for r in sel}))} / "
                    f"{'/'.join(sorted({str(r['seed']) for r in sel}))}",
                    "trips": _trips(sel),
                    "link": "../docs/notes/2026-12-25-gain-floor.md"
                    if preset == "cpu"
                    else "../docs/notes/2026-12-25-cpu-path-seeds-memory.md",
                }
            )
    return out


def _baselines_rows(values: dict) -> list[dict]:
    """studies/baselines.py's rows: per delay, each baseline (and PO4AO) frozen on the held-out seeds."""
    out = []
    for s in values.get("summary") or []:
        if s["controller"] == "best-gain integrator":
            continue  # every row's integrator, in brackets
        out.append(
            {
                "scenario": f"{values['scenario']} +{s['delay']}",
                "controller": s["controller"],
                "training": None,
                "frozen": s["ratio"],
                "nm": round(s["nm"][0], 1),
                "integrator_nm": round(s["integrator_nm"], 1),
                "seeds": f"{'/'.join(map(str, s['training_seeds'])) or '—'} / {'/'.join(map(str, s['heldout']))}",
                "link": "../docs/notes/2026-12-14-linear-gap.md#every-baseline-at-every-delay-current-code-held-out-seed-3000",
            }
        )
    return out


def _path_supervisor_rows(values: dict) -> list[dict]:
    """studies/path_supervisor.py's rows: per preset and shift (> 0), still learning (one training seed; the
    frozen policies' rows are gain_floor_cpu_path's, over three training seeds, and stay in the block only)."""
    rows, out = values.get("rows") or [], []
    learning = [r for r in rows if r["shift_pitch"] > 0 and r["mode"] == "learning"]
    for key in dict.fromkeys((r["preset"], r["shift_pitch"], r["mode"]) for r in learning):
        sel = [r for r in rows if (r["preset"], r["shift_pitch"], r["mode"]) == key]
        preset, shift, mode = key
        ratio = [r["ratio"] for r in sel]
        m = sum(ratio) / len(ratio)
        sd = math.sqrt(sum((x - m) ** 2 for x in ratio) / (len(ratio) - 1)) if len(ratio) > 1 else 0.0
        learning = mode == "learning"
        nm = ", ".join(f"{r['po4ao_nm']:.1f}" for r in sel)
        out.append(
            {
                "scenario": f"misregistration {round(shift * 30) * 10} µm, +1",
                "controller": f"PO4AO `{preset}`"
                + (" + path supervisor" if "path" in preset else "")
                + (", still learning" if learning else ""),
                # one seed: its value, not a spread of zero
                "training": (m if len(sel) == 1 else [m, sd]) if learning else None,
                "frozen": None if learning else (m if len(sel) == 1 else [m, sd]),
                "nm": nm
                + (f" (worst 500-frame block {max(r['worst_block_nm'] for r in sel):.1f})" if learning else ""),
                "integrator_nm": ", ".join(f"{r['integrator_nm']:.1f}" for r in sel),
                "seeds": f"{values.get('seed', '?')} / {'/'.join(str(r['seed']) for r in sel)}",
                "trips": _trips(sel),
                "link": "../docs/notes/2026-12-24-path-supervisor.md",
            }
        )
    return out


def _front_rows(name: str, values: dict | None) -> list[dict]:
    """Front-table rows of a measured entry's JSON line (heldout_seeds' three-seed tables), else none."""
    if name.startswith("gain_floor"):
        return _gain_floor_rows(values or {})
    if name == "baselines_every_delay":
        return _baselines_rows(values or {})
    if name == "cpu_path_misregistration":
        return _path_supervisor_rows(values or {})
    if (
        name not in FRONT_FROM_JSON
        or not values
        or "rows" not in values
        or "preset" not in values
        or values.get("overrides")
    ):
        return []
    rows = values["rows"]

    def ms(key):
        v = [r[key] for r in rows if r.get(key) is not None]
        if not v:
            return None
        m = sum(v) / len(v)
        return [m, math.sqrt(sum((x - m) ** 2 for x in v) / (len(v) - 1)) if len(v) > 1 else 0.0]

    nm = ms("po_nm")
    return [
        {
            "scenario": f"{values['scenario']} +{values['extra_delay']}",
            "controller": f"PO4AO `{values['preset']}`",
            "training": ms("ratio"),
            "frozen": ms("frozen"),
            "nm": None if nm is None else round(nm[0], 1),
            "integrator_nm": (lambda v: None if v is None else round(v[0], 1))(ms("int_nm")),
            "seeds": f"{'/'.join(str(r['seed']) for r in rows)} / {'/'.join(map(str, values['heldout']))}",
        }
    ]


def write_record(name: str, cmd: list[str], stdout: str, commit: str, wall: float, records: Path = RECORDS) -> Path:
    """``records/NAME.json`` of one measured run: stamp, mode, seeds, the script's JSON line, front rows."""
    last = (stdout.rstrip().splitlines() or [""])[-1].strip()
    try:
        values = json.loads(last) if last.startswith("{") else None
    except ValueError:
        values = None
    path = records / f"{name}.json"
    front = _front_rows(name, values)
    if not front and path.exists():  # no extractor for this script: the old rows stay, shown as transcribed
        old = json.loads(path.read_text())
        front = [
            dict(
                r,
                transcribed=True,
                commit=r.get("commit", old.get("commit")),
                machine=r.get("machine", old.get("machine_short", old.get("machine"))),
            )
            for r in old.get("front", [])
        ]
    rec = {
        "name": name,
        "provenance": "measured",
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "commit": commit,
        "machine": machine_summary(),
        # the front table's column: the CPU model's last word ("EPYC", "Xeon"), the flags are in `machine`
        "machine_short": machine_summary().split(",")[0].split()[-1],
        "mode": _mode(cmd),
        "seeds": _arg_values(cmd, "--seed", "--seeds"),
        "heldout": _arg_values(cmd, "--heldout"),
        "wall_s": round(wall, 1),
        "command": " ".join(c.replace(str(HERE.parent) + "/", "") for c in cmd[1:]),
        "link": f"#{name}",
        "values": values,
        "front": front,
    }
    records.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(rec, indent=1) + "\n")
    return path


# The front table's order; a row of another scenario or controller goes after these, in file order.
SCENARIOS = [
    "ghost-like +0",
    "ghost-like +1",
    "ghost-like +2",
    "ghost-like-faint +1",
    "OOPAO pyramid +1",
    "misregistration 80 µm, +0",
    "misregistration 80 µm, +1",
    "misregistration 120 µm, +1",
    "ghost-like-vibration +1",
    "ghost-cascade +1",
    "tiny +1",
]
CONTROLLERS = [
    "modal-gain integrator",
    "MIMO linear predictor",
    "local linear predictor",
    "PO4AO `cpu`",
    "PO4AO `cpu-path`",
]


def _cell(v) -> str:
    """A number as the table prints it: ratios with 2 decimals, 3 with a spread, nm with 1; text as is."""
    if v is None:
        return "—"
    if isinstance(v, (list, tuple)):
        return f"{v[0]:.3f} ± {v[1]:.3f}"
    if isinstance(v, (int, float)):
        return f"{v:.2f}" if abs(v) < 100 else f"{v:.1f}"
    return str(v)


def _nm(v) -> str:
    return f"{v:.1f}" if isinstance(v, (int, float)) else _cell(v)


def front_table(records: Path = RECORDS) -> str:
    """The front table (markdown) from the ``front`` rows of every ``records/*.json``; no measurement.

    One row per (scenario, controller) of a record; a transcribed record's rows carry a † on the
    commit.  Ratios are each controller's best-gain integrator ÷ the controller, of the mean
    ‖o‖² per frame; "—" is not measured.
    """
    rows = []
    for path in sorted(records.glob("*.json")):
        rec = json.loads(path.read_text())
        front = rec.get("front", [])
        if rec.get("provenance") == "measured" and rec.get("values") and front:
            # a measured record's rows drawn by this commit's extractor from its stored values (a column added
            # since shows in every row it can); the record's own rows where there is none
            front = _front_rows(rec["name"], rec["values"]) or front
        for r in front:
            rows.append((rec, r))

    def key(item):
        _, r = item
        sc = SCENARIOS.index(r["scenario"]) if r["scenario"] in SCENARIOS else len(SCENARIOS)
        ctl = next((i for i, c in enumerate(CONTROLLERS) if r["controller"].startswith(c)), len(CONTROLLERS))
        return sc, ctl

    rows.sort(key=key)  # stable: file order within a key
    out = [
        "| scenario (+extra delay) | controller | ratio while training | frozen held-out ratio | residual nm "
        "(integrator) | guard trips | seeds (training / held-out) | commit | machine |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    last = None
    for rec, r in rows:
        scen = r["scenario"] if r["scenario"] != last else ""
        last = r["scenario"]
        nm = _nm(r.get("nm")) + (f" ({_nm(r['integrator_nm'])})" if r.get("integrator_nm") is not None else "")
        mark = "†" if rec.get("provenance") == "transcribed" or r.get("transcribed") else ""
        ctl = f"[{r['controller']}]({r['link']})" if r.get("link") else r["controller"]
        out.append(
            f"| {scen} | {ctl} | {_cell(r.get('training'))} | {_cell(r.get('frozen'))} | {nm} | "
            f"{r.get('trips') or '—'} | {r.get('seeds', '—')} | {r.get('commit', rec.get('commit', '—'))}{mark} | "
            f"{r.get('machine', rec.get('machine_short', rec.get('machine', '—')))} |"
        )
    if any(rec.get("provenance") == "transcribed" or r.get("transcribed") for rec, r in rows):
        out.append("")
        out.append(
            "† transcribed from a dated measurement: its record (`benchmarks/records/NAME.json`) names the "
            "section and commit; `python benchmarks/run_all.py --only NAME` re-measures it, and `--front-rows` every "
            "row of this table at one commit (`--front-rows --list`: which entries, how long)."
        )
    return "\n".join(out)


def replace_front_page(text: str, table: str) -> str:
    """``text`` with the front_page block replaced by ``table`` (inserted after the title if missing)."""
    begin, end = "<!-- BEGIN front_page -->", "<!-- END front_page -->"
    block = f"{begin}\n{table}\n{end}"
    pat = re.compile(re.escape(begin) + r".*?" + re.escape(end), re.S)
    if pat.search(text):
        return pat.sub(lambda _: block, text, count=1)
    head, _, rest = text.partition("\n")
    return f"{head}\n\n{block}\n{rest}"


def front_entries(records: Path = RECORDS) -> list[str]:
    """The entries behind the front table: every ``records/NAME.json`` with front rows, by name (file order)."""
    return [p.stem for p in sorted(records.glob("*.json")) if json.loads(p.read_text()).get("front")]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--only",
        nargs="+",
        default=None,
        metavar="NAME",
        help="benchmarks to run (default: every entry of BENCHMARKS; a CANDIDATES entry only by name)",
    )
    ap.add_argument("--list", action="store_true", help="list the benchmarks and exit")
    ap.add_argument(
        "--front-page",
        action="store_true",
        help="rebuild the front table of RESULTS.md from benchmarks/records/ (no measurement) and exit",
    )
    ap.add_argument(
        "--front-rows",
        action="store_true",
        help="re-measure every entry behind the front table (front_entries) at this one commit, then rebuild "
        "the table; with --list: only say which and how long",
    )
    ap.add_argument("--results", default=str(HERE / "RESULTS.md"), help="file to update")
    ap.add_argument("--records", default=str(RECORDS), help="folder of the JSON records")
    args = ap.parse_args(argv)
    known = {**BENCHMARKS, **CANDIDATES}
    if args.front_rows:
        if args.only:
            ap.error("--front-rows and --only: choose one")
        args.only = front_entries(Path(args.records))
        minutes = sum(known[n][1] for n in args.only if n in known)
        print(
            f"run_all: the front table's {len(args.only)} entries, about {minutes:.0f} minutes "
            f"({minutes / 60:.1f} h) on the 2-core machine: {' '.join(args.only)}",
            file=sys.stderr,
        )
        if args.list:
            return 0
    if args.list:
        for name, (cmd, minutes, what) in BENCHMARKS.items():
            est = " (estimated)" if name in ESTIMATED else ""
            print(f"{name:32s} ~{minutes:>3.0f} min{est}  {what}")
        print(f"{'total':32s} ~{sum(m for _, m, _ in BENCHMARKS.values()):>3.0f} min")
        print("\ncandidates (never produced a block; estimated; run only with --only NAME):")
        for name, (cmd, minutes, what) in CANDIDATES.items():
            print(f"{name:32s} ~{minutes:>3.0f} min (estimated)  {what}")
        return 0
    path = Path(args.results)
    if args.front_page:
        text = path.read_text() if path.exists() else "# Benchmark results\n"
        path.write_text(replace_front_page(text, front_table(Path(args.records))))
        return 0
    names = args.only or list(BENCHMARKS)
    unknown = [n for n in names if n not in known]
    if unknown:
        print(f"run_all: error: unknown benchmark(s) {', '.join(unknown)} (known: {', '.join(known)})", file=sys.stderr)
        return 2
    failed = []
    for name in names:
        cmd, _, what = known[name]
        commit, load0, t0 = _commit(), os.getloadavg()[0], time.time()
        print(f"run_all: {name}: {what} ...", file=sys.stderr, flush=True)
        p = subprocess.run(
            cmd, capture_output=True, text=True, cwd=HERE.parent, env=dict(os.environ, OMP_NUM_THREADS="1")
        )
        wall = time.time() - t0
        text = path.read_text() if path.exists() else "# Benchmark results\n"
        if p.returncode != 0:
            failed.append(name)
            text = mark_failed(text, name, commit, f"exit status {p.returncode}")
            print(p.stderr[-2000:], file=sys.stderr)
        else:
            stamp = (
                f"*Regenerated by `benchmarks/run_all.py --only {name}` on "
                f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, commit {commit}, "
                f"{platform.machine()} {machine_summary()}, load {load0:.1f} -> {os.getloadavg()[0]:.1f}, "
                f"{wall:.0f} s: {what}.*"
            )
            text = replace_block(text, name, f"{stamp}\n\n{_markdown(p.stdout)}")
            write_record(name, cmd, p.stdout, commit, wall, Path(args.records))
        path.write_text(text)
    if args.front_rows:  # the table from the records just written (a failed entry's row stays as it was)
        path.write_text(replace_front_page(path.read_text(), front_table(Path(args.records))))
    if failed:
        print(f"run_all: error: failed: {', '.join(failed)}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
