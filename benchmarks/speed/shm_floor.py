"""The floor of the shared-memory overhead on this machine: process-to-process wake-up (issue 13).

``po4ao bench latency --backend rtc`` measures the end to end through shared memory against the
emulator; its overhead over the in-process loop is at least one wake-up of the control process
by another process.  This script measures that floor without po4ao's loop, side by side in one
run, as half the round trip of a ping-pong between two processes:

``pipe``
    one byte through an ``os.pipe`` each way (the kernel's wake-up of a blocked reader);
``isio``
    a frame of the ghost-like residual's size (484 float32) through two ImageStreamIO streams
    each way, ``IsioStream.write`` and ``FrameReader.next`` (po4ao's port: semaphores, the
    tear-free copy, the drain);
``isio-spin``
    the same with both readers busy-polling ``cnt0`` (``spin_s``): no scheduler wake-up, but
    it needs a free core per side.

::

    python benchmarks/speed/shm_floor.py [--frames 5000]

Prints a markdown table (µs, one way) and a JSON line.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

import numpy as np

N = 484  # ghost-like valid actuators


def _child(kind: str, directory: str, frames: int, rfd: int, wfd: int) -> None:
    if kind == "pipe":
        for _ in range(frames):
            os.write(wfd, os.read(rfd, 1))
        return
    from po4ao.rtc.isio import IsioStream
    from po4ao.rtc.stream import FrameReader

    ping = IsioStream.open("ping", directory)
    pong = IsioStream.open("pong", directory)
    reader = FrameReader(ping, spin_s=0.01 if kind == "isio-spin" else 0.0)
    os.write(wfd, b"r")  # ready
    for _ in range(frames):
        pong.write(reader.next(5.0).data)


def _run(kind: str, frames: int) -> np.ndarray:
    """Round-trip times (ns) of ``frames`` ping-pongs."""
    a_r, a_w = os.pipe()  # parent -> child
    b_r, b_w = os.pipe()  # child -> parent
    d = tempfile.mkdtemp(prefix="po4ao-floor-")
    streams = []
    if kind != "pipe":
        from po4ao.rtc.isio import IsioStream
        from po4ao.rtc.stream import FrameReader

        streams = [IsioStream.create("ping", (N,), np.float32, d), IsioStream.create("pong", (N,), np.float32, d)]
    child = subprocess.Popen(
        [sys.executable, __file__, "--child", kind, d, str(frames), str(a_r), str(b_w)],
        pass_fds=(a_r, b_w),
        env=dict(os.environ),
    )
    os.close(a_r)
    os.close(b_w)
    rt = np.empty(frames, np.int64)
    try:
        if kind == "pipe":
            for i in range(frames):
                t0 = time.perf_counter_ns()
                os.write(a_w, b"x")
                os.read(b_r, 1)
                rt[i] = time.perf_counter_ns() - t0
        else:
            ping, pong = streams
            assert os.read(b_r, 1) == b"r"
            reader = FrameReader(pong, spin_s=0.01 if kind == "isio-spin" else 0.0)
            frame = np.random.default_rng(0).standard_normal(N).astype(np.float32)
            for i in range(frames):
                t0 = time.perf_counter_ns()
                ping.write(frame)
                reader.next(5.0)
                rt[i] = time.perf_counter_ns() - t0
    finally:
        child.wait(30)
        for s in streams:
            s.destroy()
        os.close(a_w)
        os.close(b_r)
    return rt


def main() -> int:
    if len(sys.argv) > 1 and sys.argv[1] == "--child":
        _child(sys.argv[2], sys.argv[3], int(sys.argv[4]), int(sys.argv[5]), int(sys.argv[6]))
        return 0
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=5000)
    args = ap.parse_args()
    load0 = os.getloadavg()[0]
    out = {}
    for kind in ("pipe", "isio", "isio-spin"):
        rt = _run(kind, args.frames)[100:] / 2e3  # one way, µs; the first 100 warm the caches
        out[kind] = {
            "p50_us": float(np.percentile(rt, 50)),
            "p99_us": float(np.percentile(rt, 99)),
            "p99.9_us": float(np.percentile(rt, 99.9)),
        }
    print(
        f"One-way process-to-process latency, half of a ping-pong's round trip ({args.frames} round trips per "
        f"row, the first 100 dropped), {os.cpu_count()} cores, load {load0:.2f} -> {os.getloadavg()[0]:.2f}:\n"
    )
    print("| path | p50 µs | p99 µs | p99.9 µs |")
    print("|---|---|---|---|")
    for kind, r in out.items():
        print(f"| {kind} | {r['p50_us']:.1f} | {r['p99_us']:.1f} | {r['p99.9_us']:.1f} |")
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
