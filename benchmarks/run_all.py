"""Regenerate benchmarks/RESULTS.md from the code: every table between run_all markers.

Each benchmark below is a script (or po4ao command) that measures side by side and
prints markdown (and a JSON line last).  ``run_all`` runs the selected ones, and replaces
the block of each in RESULTS.md::

    <!-- BEGIN run_all:NAME -->
    ... generated: stamp (date, commit, machine, load, wall time) + the script's markdown ...
    <!-- END run_all:NAME -->

Prose outside the markers is kept.  A block missing from the file is appended under a new
heading.  A benchmark that fails leaves its old block in place, marked as not regenerated
at this commit, and makes ``run_all`` exit non-zero.  The whole set takes about two hours
on the 2-core machine; ``--only`` selects::

    python benchmarks/run_all.py --list
    python benchmarks/run_all.py --only turbulence_cost latency_history
    python benchmarks/run_all.py            # everything
"""

from __future__ import annotations

import argparse
import os
import platform
import re
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
PY = sys.executable


def _po4ao(*args: str) -> list[str]:
    return [PY, "-m", "po4ao.cli", *args]


def _script(name: str, *args: str) -> list[str]:
    return [PY, str(HERE / name), *args]


STEPS_3X_LRDECAY = ("training.dynamics_steps=90,training.policy_steps=45,training.warmup_dynamics_steps=900,"
                    "training.warmup_policy_steps=450,training.lr_policy=1e-3,training.lr_policy_final=2.5e-4")


BENCHMARKS: dict[str, tuple[list[str], float, str]] = {
    # name: (command, minutes on the 2-core machine, what it measures)
    "main_job": (_script("main_job.py"), 6, "the main job on ghost-like, cpu preset, +1 frame, seed 0 (sync)"),
    "main_job_realtime": (_script("main_job.py", "--po4ao-arg=--parallel", "--po4ao-arg=process",
                                  "--po4ao-arg=--realtime", "--po4ao-arg=350"), 7,
                          "the same job with training in a process, paced at 350 Hz"),
    "heldout_seeds": (_script("heldout_seeds.py", "--seeds", "4", "5", "6", "--heldout", "2000", "2001",
                              "--out", "/tmp/po4ao-run-all-heldout"), 25,
                      "three training seeds, each frozen on two held-out seeds"),
    "heldout_seeds_tiny": (_script("heldout_seeds.py", "--scenario", "tiny", "--seeds", "4", "5", "6", "--heldout",
                                   "2000", "2001", "--out", "/tmp/po4ao-run-all-heldout-tiny"), 10,
                           "the same on tiny (first PO4AO episode, frozen held-out ratio)"),
    "heldout_seeds_3x": (_script("heldout_seeds.py", "--seeds", "4", "5", "6", "--heldout", "2000", "2001",
                                 "--set", "training.dynamics_steps=90", "--set", "training.policy_steps=45",
                                 "--set", "training.warmup_dynamics_steps=900", "--set", "training.warmup_policy_steps=450",
                                 "--out", "/tmp/po4ao-run-all-heldout-3x"), 45,
                         "the cpu preset with 3x the gradient steps per round, same seeds as heldout_seeds"),
    "heldout_seeds_paper": (_script("heldout_seeds.py", "--preset", "cpu-paper", "--seeds", "4", "5", "6",
                                    "--heldout", "2000", "2001", "--out", "/tmp/po4ao-run-all-heldout-paper"), 25,
                            "the paper's method (cpu-paper) on the same three training seeds and held-out seeds"),
    "deviations": (_script("deviations.py", "--seeds", "4", "5", "6", "--heldout", "2000", "2001", "--jobs", "2",
                           "--out", "/tmp/po4ao-run-all-deviations"), 65,
                   "each of po4ao's deviations from the paper's method reverted alone, cpu preset, seeds 4-6"),
    "linear_gap": (_script("linear_gap.py"), 20, "PO4AO (cpu, cpu with 3x steps) vs the linear predictor, tiny, held-out seeds"),
    "linear_frames": (_script("linear_frames.py"), 10, "the linear predictor's ratio against its telemetry frames, ghost-like"),
    "paper_method": (_script("main_job.py", "--preset", "cpu-paper"), 6,
                     "the paper's method at cpu size (ablation of po4ao's deviations), seed 0"),
    "cascade": (_script("main_job.py", "--scenario", "ghost-cascade"), 15,
                "PO4AO on the paper's two-stage setting, live first stage"),
    "cascade_seeds": (_script("heldout_seeds.py", "--scenario", "ghost-cascade", "--seeds", "4", "5", "6",
                              "--heldout", "2000", "2001", "--out", "/tmp/po4ao-run-all-cascade"), 25,
                      "PO4AO on ghost-cascade (+1 frame), three training seeds, each frozen on two held-out seeds"),
    "cascade_seeds_noise": (_script("heldout_seeds.py", "--scenario", "ghost-cascade", "--seeds", "4", "5", "6",
                                    "--heldout", "2000", "2001", "--set", "rl.warmup_noise_reference=integrator",
                                    "--set", "rl.warmup_noise_initial_pct=47", "--set", "rl.warmup_noise_min_pct=23",
                                    "--out", "/tmp/po4ao-run-all-cascade-noise"), 25,
                            "the same with the warm-up noise relative to the integrator's residual (ghost-like's "
                            "2 % -> 1 % of stroke is 47 % -> 23 % of it)"),
    "turbulence_cost": (_script("turbulence_cost.py", "--cascade"), 3,
                        "simulator frames/s, extruded vs periodic screens, live vs replayed cascade"),
    "sim_speed": (_script("sim_speed.py"), 5, "simulator frames/s, one system and batched"),
    "latency_history": (_script("latency_history.py"), 3, "control step with/without the history precompute"),
    "forward_backends": (_script("forward_backends.py"), 3, "CPU forward backends and core pinning"),
    "train_round": (_script("train_round.py"), 8,
                    "the cpu preset's training round (fp32, bf16), alone and beside a busy core, "
                    "and its arithmetic floor"),
    "main_job_kernels": (_script("main_job.py", "--seed", "6"), 6,
                         "the cpu main job with the simulator's compiled frame (compare main_job_torch_kernel)"),
    "main_job_torch_kernel": (_script("main_job.py", "--seed", "6", "--no-numba"), 6,
                              "the same job on the simulator's torch path"),
    "bench_latency_rtc": (_po4ao("bench", "latency", "--backend", "rtc"), 5,
                          "end-to-end latency through shared memory vs in process"),
    "shm_floor": (_script("shm_floor.py"), 1, "process-to-process wake-up: pipe and ISIO ping-pong (the overhead's floor)"),
    "rtc_po4ao": (_script("rtc_po4ao.py"), 5, "PO4AO through shared memory vs in process on tiny, five seeds"),
    "free_running": (_script("free_running.py", "--scenario", "ghost-like", "--rates", "200", "350", "500",
                             "--modes", "sync", "process", "--seeds", "0", "1", "2"), 30,
                     "PO4AO against the emulator on its own clock (200/350/500 Hz, sync and process) vs lockstep, "
                     "ghost-like +1, quick preset, three seeds (run it alone: the late fraction depends on the load)"),
    "soak": (_script("soak.py", "--frames", "1000000", "--hz", "1000"), 20,
             "1 000 000 frames through shared memory, process training, free-running emulator at 1 kHz: "
             "lost/torn frames, each process's RSS and the control step's p99.9, first tenth vs last"),
    "bad_input_battery": (_script("bad_input_battery.py"), 10, "every bad input: one clear error, nothing lost"),
    "handover": (_script("handover.py"), 20,
                 "the frozen policy engaged after an integrator hand-over, 10 000 frames on two unseen seeds"),
    "linear_sweep": (_script("linear_gap.py", "--scenario", "ghost-like", "--seeds", "0", "--heldout", "1000",
                             "--handover", "200", "--variant", "cpu=", "--variant", "cpu, 32 filters=nn.filters=32",
                             "--variant", "cpu, k 32=mdp.n_history=32", "--variant", "cpu, horizon 8=mdp.horizon=8",
                             "--variant", "cpu, ensemble 5=nn.ensemble_size=5",
                             "--variant", "cpu, 3x steps + lr decay=" + STEPS_3X_LRDECAY), 60,
                     "one change at a time against the linear predictor, ghost-like, tuning seed 0"),
    "frozen_drift": (_script("frozen_drift.py", "/tmp/po4ao-run-all-vib32", "--train",
                             "--scenario ghost-like-vibration --preset cpu --extra-delay 1 --seed 0 "
                             "--set mdp.n_history=32"), 12,
                     "the frozen k = 32 vibration policy per block at leaks 0.99/0.98/0.95, by KL-mode group"),
    "state_linear": (_script("state_linear.py", "--k", "16", "24", "32"), 10,
                     "the best linear controller in PO4AO's state alone, on the MIMO predictor's telemetry, ghost-like +1"),
    "state_linear_levels": (_script("state_linear.py", "--k", "16", "32", "--levels", "0", "4"), 15,
                            "the same law with 4 pseudo-open-loop levels (it then reads the DM command)"),
    "linear_path": (_script("linear_gap.py", "--scenario", "ghost-like", "--seeds", "4", "5", "6", "--heldout", "3000",
                            "3001", "--handover", "200", "--variant",
                            "linear path k32 fit30=mdp.n_history=32,nn.linear_path=true,nn.linear_path_fit_episodes=30"),
                    45, "PO4AO with its linear path fitted after 30 episodes vs the MIMO predictor, held-out seeds"),
    "linear_path_levels": (_script("linear_gap.py", "--scenario", "ghost-like", "--seeds", "4", "5", "6", "--heldout",
                                   "3000", "3001", "--handover", "200", "--variant",
                                   "linear path k32 fit30 levels4=mdp.n_history=32,nn.linear_path=true,"
                                   "nn.linear_path_fit_episodes=30,nn.linear_path_levels=4"),
                           50, "the same with 4 pseudo-open-loop levels in the path's law (it reads the DM command)"),
    "linear_path_refit": (_script("linear_gap.py", "--scenario", "ghost-like", "--seeds", "4", "5", "6", "--heldout",
                                  "3002", "3003", "--handover", "200", "--variant",
                                  "linear path k32 fit30 refit10 levels4=mdp.n_history=32,nn.linear_path=true,"
                                  "nn.linear_path_fit_episodes=30,nn.linear_path_refit_episodes=10,"
                                  "nn.linear_path_levels=4"),
                          100, "the level path refitted after 40 and 50 episodes, on held-out seeds 3002/3003"),
    "state_linear_fit_cost": (_script("state_linear_fit_cost.py"), 12,
                              "one fit of the state-space law, part by part (dense vs lagged Gram, a ridge solve)"),
    "cpu_path": (_script("linear_gap.py", "--scenario", "ghost-like", "--preset", "cpu-path", "--seeds", "4", "5", "6",
                         "--heldout", "3004", "3005", "--handover", "200", "--variant", "cpu-path="),
                 60, "the cpu-path preset (k = 24, level path refitted) vs the MIMO predictor, held-out seeds 3004/3005"),
    "main_job_cpu_path": (_script("main_job.py", "--preset", "cpu-path", "--seed", "6"), 15,
                          "the main job with the cpu-path preset (run it alone: its fits use both cores)"),
    "linear_gap_faint": (_script("linear_gap.py", "--scenario", "ghost-like-faint", "--seeds", "4", "--heldout", "3000",
                                 "--variant", "cpu, 130 episodes=rl.episodes=130"), 25,
                         "PO4AO vs the linear predictor at low flux (ghost-like-faint)"),
    "linear_gap_pyramid": (_script("linear_gap.py", "--scenario", "ghost-like", "--backend", "oopao", "--set",
                                   "wfs.kind=pyramid", "--seeds", "4", "--heldout", "3000", "--handover", "200",
                                   "--variant", "cpu="), 45,
                           "PO4AO vs the linear predictor on OOPAO's pyramid WFS"),
    "misregistration_linear": (_script("misregistration_linear.py"), 35,
                               "PO4AO (frozen and still learning) vs the linear predictors and integrators, DM "
                               "shifted after calibration"),
    "linear_frames_local": (_script("linear_frames.py", "--local-radius", "2", "--no-mimo", "--frames-list", "1000",
                                    "2500", "5000", "25000"), 8,
                            "the local linear predictor's ratio against its telemetry frames, ghost-like"),
    "deviations_tuning": (_script("deviations.py", "--only", "cpu", "optim", "lr", "noclip", "lrdecay", "leak98",
                                  "--seeds", "0", "2", "--heldout", "1000", "1001", "--jobs", "2",
                                  "--out", "/tmp/po4ao-run-all-deviations-tuning"), 40,
                          "the optimiser, the decaying rate and the leak candidate on the tuning seeds 0 and 2"),
    "experiment_delay": (_script("experiment.py", "delay", "--", "--jobs", "2"), 15, "the paper's delay experiment"),
    "experiment_flux": (_script("experiment.py", "flux", "--", "--jobs", "2"), 10, "the paper's low-flux experiment"),
    "experiment_history": (_script("experiment.py", "history", "--", "--jobs", "2"), 30,
                           "the paper's history-length experiment"),
    "experiment_misregistration": (_script("experiment.py", "misregistration"), 40,
                                   "the paper's misregistration experiment"),
    "experiment_misregistration_fast": (_script("experiment.py", "misregistration", "--", "--set",
                                                "realtime.guard_fast_factor=2", "--set", "realtime.guard_follow=true"),
                                        40, "the same with the fast guard at 2x and a level that follows the system"),
}


def _commit() -> str:
    r = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, cwd=HERE)
    # RESULTS.md itself is what run_all rewrites between benchmarks: not a change to the measured code
    dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no", "--", ":/",
                            ":(top,exclude)benchmarks/RESULTS.md"],
                           capture_output=True, text=True, cwd=HERE).stdout.strip()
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


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", nargs="+", default=None, metavar="NAME", help="benchmarks to run (default: all)")
    ap.add_argument("--list", action="store_true", help="list the benchmarks and exit")
    ap.add_argument("--results", default=str(HERE / "RESULTS.md"), help="file to update")
    args = ap.parse_args(argv)
    if args.list:
        for name, (cmd, minutes, what) in BENCHMARKS.items():
            print(f"{name:20s} ~{minutes:>3.0f} min  {what}")
        return 0
    names = args.only or list(BENCHMARKS)
    unknown = [n for n in names if n not in BENCHMARKS]
    if unknown:
        print(f"run_all: error: unknown benchmark(s) {', '.join(unknown)} (known: {', '.join(BENCHMARKS)})",
              file=sys.stderr)
        return 2
    path = Path(args.results)
    failed = []
    for name in names:
        cmd, _, what = BENCHMARKS[name]
        commit, load0, t0 = _commit(), os.getloadavg()[0], time.time()
        print(f"run_all: {name}: {what} ...", file=sys.stderr, flush=True)
        p = subprocess.run(cmd, capture_output=True, text=True, cwd=HERE.parent,
                           env=dict(os.environ, OMP_NUM_THREADS="1"))
        wall = time.time() - t0
        text = path.read_text() if path.exists() else "# Benchmark results\n"
        if p.returncode != 0:
            failed.append(name)
            text = mark_failed(text, name, commit, f"exit status {p.returncode}")
            print(p.stderr[-2000:], file=sys.stderr)
        else:
            stamp = (f"*Regenerated by `benchmarks/run_all.py --only {name}` on "
                     f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, commit {commit}, "
                     f"{platform.machine()} {os.cpu_count()} cores, load {load0:.1f} -> {os.getloadavg()[0]:.1f}, "
                     f"{wall:.0f} s: {what}.*")
            text = replace_block(text, name, f"{stamp}\n\n{_markdown(p.stdout)}")
        path.write_text(text)
    if failed:
        print(f"run_all: error: failed: {', '.join(failed)}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
