"""``po4ao bench-emulator``, ``po4ao rtc selftest`` and ``po4ao rtc check``.

The selftest's orchestration lives here for now (an emulator process, the integrator
through shared memory and in-process, the comparison); it belongs in ``jobs/``.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from . import add_scenario_args, emit_json, scenario_from_args

__all__ = ["add_parser", "selftest"]


# ------------------------------------------------------------------------------ bench-emulator
def cmd_bench_emulator(args) -> int:
    from ..rtc.emulator import run_emulator

    sc = scenario_from_args(args)
    stopping = []

    def on_signal(signum, frame):
        stopping.append(signum)

    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, on_signal)
    out = run_emulator(sc, seed=args.seed, directory=args.dir, prefix=args.prefix, fmt=args.format, hz=args.hz,
                       frames=args.frames, idle_timeout_s=args.idle_timeout, bench_path=args.write_bench,
                       device=args.device, stop=lambda: bool(stopping), log=lambda m: print(m, file=sys.stderr),
                       spin_us=args.spin_us)
    print(f"bench-emulator: {out['frames']} frames, {out['late_frames']} late, {out['dm_dropped']} DM commands "
          f"dropped, {out['wall_s']:.2f} s", file=sys.stderr)
    if args.json:
        emit_json(out)
    return 0


# ------------------------------------------------------------------------------ selftest
def _percentile_us(x, q):
    import numpy as np

    x = x[np.isfinite(x)]
    return float(np.percentile(x, q) * 1e6) if x.size else None


def selftest(frames: int = 2000, scenario: str = "tiny", overrides=(), seed: int = 0, gain: float = 0.4,
             leak: float = 0.99, fmt: str = "vector", spin_us: float = 0.0, startup_timeout_s: float = 120.0,
             log=None) -> dict:
    """Run the integrator through an emulator process and in-process on the same seed; compare.

    Returns
    -------
    dict
        ``frames``, ``lost`` (residual frames skipped + DM commands the emulator skipped),
        ``torn`` (frames whose CRC did not match), ``out_of_order``, ``bit_identical``
        (observations and metrics, every frame), ``overhead_p50_us``/``overhead_p99_us``
        (per frame: time from the DM write to the residual read, minus the emulator's
        simulator step), ``inprocess_frame_us``/``shm_frame_us`` (loop wall time per frame).
    """
    import numpy as np
    import torch

    from ..control.integrator import IntegratorController
    from ..loop import ControlLoop
    from ..rtc.isio import IsioStream
    from ..rtc.plant import RTCPlant
    from ..sim.scenarios import get_scenario
    from ..sim.system import AOSystem

    log = log or (lambda m: None)
    sc = get_scenario(scenario, list(overrides))
    tmp = Path(tempfile.mkdtemp(prefix="po4ao-rtc-selftest-"))
    bench = tmp / "bench.toml"
    cmd = [sys.executable, "-m", "po4ao.cli", "bench-emulator", "--scenario", scenario, "--seed", str(seed),
           "--dir", str(tmp), "--write-bench", str(bench), "--format", fmt, "--idle-timeout", "30",
           "--threads", "1", "--spin-us", str(spin_us)] + [a for o in overrides for a in ("--set", o)]
    errlog = open(tmp / "emulator.log", "w")
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=errlog, env=dict(os.environ))
    plant = None
    try:
        def record(store):
            def hook(t, o):
                store[t % frames].copy_(o[0])
            return hook

        # in-process reference (built while the emulator starts)
        ref_plant = AOSystem(sc)
        shape = ref_plant.grid.shape
        ref_obs = torch.zeros((frames,) + tuple(shape))
        loop = ControlLoop(ref_plant, leak=leak)
        ref_o0 = loop.reset(seed).clone()
        ref = loop.run(IntegratorController(gain), frames, frame_hook=record(ref_obs))
        log(f"in-process: {frames} frames, {ref.wall_s / frames * 1e6:.0f} us/frame")

        t0 = time.monotonic()
        while True:
            if proc.poll() is not None:
                errlog.flush()
                raise RuntimeError(f"bench-emulator exited with code {proc.returncode}: "
                                   f"{(tmp / 'emulator.log').read_text()[-2000:]}")
            if bench.exists():
                try:
                    with IsioStream.open("po4ao_residual", tmp) as s:
                        if s.cnt0 >= 1:
                            break
                except (FileNotFoundError, RuntimeError):
                    pass
            if time.monotonic() - t0 > startup_timeout_s:
                raise RuntimeError(f"bench-emulator did not publish its first frame within {startup_timeout_s:g} s")
            time.sleep(0.02)
        plant = RTCPlant(bench=str(bench), record_timing=frames)
        plant.bench.timeout_s = 10.0
        shm_obs = torch.zeros_like(ref_obs)
        loop2 = ControlLoop(plant, leak=leak)
        o0 = loop2.reset(seed).clone()
        res = loop2.run(IntegratorController(gain), frames, frame_hook=record(shm_obs))
        log(f"shared memory: {frames} frames, {res.wall_s / frames * 1e6:.0f} us/frame")
        same = bool(torch.equal(o0, ref_o0) and torch.equal(shm_obs, ref_obs) and torch.equal(res.obs_sq, ref.obs_sq)
                    and all(torch.equal(getattr(res, k), getattr(ref, k))
                            for k in ("residual_rms_nm", "open_loop_rms_nm", "strehl")))
        over = plant.step_s - plant.bench_s
        row = plant._row
        st = plant.reader.stats
        out = {
            "frames": frames, "lost": int(st.dropped + int(row[7])), "torn": int(plant.stats.torn),
            "out_of_order": int(st.out_of_order), "bit_identical": same,
            "overhead_p50_us": _percentile_us(over, 50), "overhead_p99_us": _percentile_us(over, 99),
            "inprocess_frame_us": ref.wall_s / frames * 1e6, "shm_frame_us": res.wall_s / frames * 1e6,
            "scenario": scenario, "seed": seed, "gain": gain, "format": fmt, "spin_us": spin_us,
            "residual_var_inprocess": ref.summary()["residual_var"], "residual_var_shm": res.summary()["residual_var"],
        }
        return out
    finally:
        if plant is not None:
            plant.close()
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(5)
        errlog.close()
        shutil.rmtree(tmp, ignore_errors=True)


def cmd_selftest(args) -> int:
    out = selftest(frames=args.frames, scenario=args.scenario, overrides=args.overrides, seed=args.seed,
                   gain=args.gain, fmt=args.format, spin_us=args.spin_us, log=lambda m: print(m, file=sys.stderr))
    keys = ("frames", "lost", "torn", "out_of_order", "bit_identical", "overhead_p50_us", "overhead_p99_us")
    for k in keys:
        v = out[k]
        print(f"{k:>16}: {v:.1f}" if isinstance(v, float) else f"{k:>16}: {v}", file=sys.stderr)
    if args.json:
        emit_json(out)
    ok = out["bit_identical"] and out["lost"] == 0 and out["torn"] == 0 and out["out_of_order"] == 0
    return 0 if ok else 1


# ------------------------------------------------------------------------------ check
def cmd_check(args) -> int:
    import warnings

    from ..pipeline import check_pipeline
    from ..rtc.plant import RTCPlant

    with RTCPlant(bench=args.bench) as plant:
        o = plant.reset(None)
        t0 = time.perf_counter()
        c0 = plant.residual.cnt0
        print(f"bench {args.bench}: residual {plant.residual.path} (cnt0 {c0}, {plant.residual.shape} "
              f"{plant.residual.dtype}), DM {plant.dm.path}; |o_0| = {float(o.norm()):.4g}", file=sys.stderr)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            rep = check_pipeline(plant, poke=args.poke, max_delay=args.max_delay, cycles=args.cycles)
        wall = time.perf_counter() - t0
        d = plant.describe()
    print(rep, file=sys.stderr)
    frames = d["frames"]
    print(f"  {frames} frames in {wall:.2f} s ({frames / wall:.0f} frames/s), dropped {d['dropped']}, "
          f"out of order {d['out_of_order']}, torn {d['torn']}", file=sys.stderr)
    if args.json:
        emit_json({"report": rep.to_dict(), "streams": d, "wall_s": wall})
    return 0


def add_parser(sub, bench) -> None:
    """Register ``bench-emulator`` and ``rtc {selftest, check}`` on ``sub``."""
    e = sub.add_parser("bench-emulator", help="the embedded simulator as a bench behind ImageStreamIO streams")
    add_scenario_args(e, backend=False)
    e.add_argument("--dir", default=None, help="stream directory (default: $MILK_SHM_DIR, /milk/shm, /tmp)")
    e.add_argument("--prefix", default="po4ao", help="stream names PREFIX_residual, PREFIX_dm, PREFIX_metrics")
    e.add_argument("--format", default="vector", choices=["vector", "image"], help="residual and DM stream format")
    e.add_argument("--hz", type=float, default=None, help="frame clock (default: lockstep, one frame per command)")
    e.add_argument("--frames", type=int, default=None, help="stop after this many frames")
    e.add_argument("--idle-timeout", type=float, default=None, help="stop after this many seconds without a command")
    e.add_argument("--write-bench", default=None, metavar="FILE", help="write a bench file for these streams")
    e.add_argument("--spin-us", type=float, default=0.0,
                   help="busy-poll for a command this long before sleeping (and streams.spin_us of the bench file)")
    e.set_defaults(func=cmd_bench_emulator)

    r = sub.add_parser("rtc", help="real-time-controller port: selftest, check").add_subparsers(dest="rtc",
                                                                                                 required=True)
    s = r.add_parser("selftest", help="integrator through an emulator process vs in-process: lost, torn, bit-identical")
    s.add_argument("--frames", type=int, default=2000, help="frames (default 2000)")
    s.add_argument("--scenario", default="tiny", help="scenario of the emulator (default tiny)")
    s.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--gain", type=float, default=0.4, help="integrator gain (default 0.4)")
    s.add_argument("--format", default="vector", choices=["vector", "image"])
    s.add_argument("--spin-us", type=float, default=0.0, help="busy-poll before sleeping, both sides (default 0)")
    s.add_argument("--threads", type=int, default=1)
    s.add_argument("--json", action="store_true")
    s.set_defaults(func=cmd_selftest)

    c = r.add_parser("check", help="read frames from a bench, push a mode: sign and delay (check_pipeline)")
    c.add_argument("--bench", required=True, metavar="FILE", help="bench file (docs/rtc.md)")
    c.add_argument("--poke", type=float, default=0.05, help="push amplitude, peak, normalised units (default 0.05)")
    c.add_argument("--max-delay", type=int, default=10, help="longest delay searched for (frames)")
    c.add_argument("--cycles", type=int, default=16, help="push-pull cycles (default 16)")
    c.add_argument("--threads", type=int, default=1)
    c.add_argument("--json", action="store_true")
    c.set_defaults(func=cmd_check)
