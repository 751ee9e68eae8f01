"""The embedded simulator as a bench behind ImageStreamIO streams (``po4ao bench-emulator``).

It behaves like an RTC and its bench: it creates three streams in a stream directory,

``<prefix>_residual``
    float32 residual in DM space (``(n_valid,)`` vector or ``(n_act, n_act)`` image), the
    observation of :class:`po4ao.sim.AOSystem`, one frame per simulator step;
``<prefix>_dm``
    float32 DM command of the same format, written by the controller;
``<prefix>_metrics``
    float64 row :data:`po4ao.rtc.bench.METRIC_COLUMNS` of the residual frame with the
    same ``cnt0``, written just before it (true residual nm, Strehl, compute time, CRC32),

publishes ``o_0`` of ``reset(seed)``, then per DM command steps the simulator and
publishes the next residual (lockstep).  With a frame clock (``hz``) it steps every
``1/hz`` s instead, with the newest command received before the frame's deadline; a
frame without a new command keeps the previous one on the DM and counts as late.
"""

from __future__ import annotations

import time
import zlib

import numpy as np
import torch

from .bench import METRIC_COLUMNS, write_bench
from .isio import IsioStream, shm_dir
from .stream import FrameReader

__all__ = ["run_emulator", "stream_names"]


def stream_names(prefix: str) -> dict:
    """``{"residual", "dm", "metrics"}`` -> stream name for ``prefix``."""
    return {k: f"{prefix}_{k}" for k in ("residual", "dm", "metrics")}


def run_emulator(scenario, *, seed: int = 0, directory=None, prefix: str = "po4ao", fmt: str = "vector",
                 hz: float | None = None, frames: int | None = None, idle_timeout_s: float | None = None,
                 bench_path=None, device="cpu", stop=None, log=None, spin_us: float = 0.0) -> dict:
    """Serve ``scenario`` on streams until stopped; returns the counters.

    Parameters
    ----------
    scenario : po4ao.sim.Scenario
    seed : int
        ``reset(seed)`` of the simulator (same seed, same commands: the in-process run).
    directory : str, optional
        Stream directory (default :func:`po4ao.rtc.isio.shm_dir`).
    prefix : str
        Stream name prefix.
    fmt : {"vector", "image"}
        Format of the residual and DM streams.
    hz : float, optional
        Frame clock; None steps once per DM command (lockstep).
    frames : int, optional
        Stop after this many steps.
    idle_timeout_s : float, optional
        Stop when no DM command arrived for this long (lockstep), a safety net.
    bench_path : str, optional
        Write a bench file describing these streams there (mask and KL modes as .npy).
    stop : callable, optional
        ``stop() -> bool`` polled every 0.1 s at most.
    log : callable, optional
        Progress messages.
    spin_us : float
        Busy-poll the DM stream this long before sleeping on its semaphore (lockstep);
        also written into the bench file for the controller's side.

    Returns
    -------
    dict
        ``frames`` (steps), ``late_frames``, ``dm_dropped``, ``dm_out_of_order``, ``wall_s``.
    """
    from ..sim.system import AOSystem

    log = log or (lambda m: None)
    stop = stop or (lambda: False)
    if fmt not in ("vector", "image"):
        raise ValueError(f"format {fmt!r}: expected 'vector' or 'image'")
    plant = AOSystem(scenario, batch=1, device=device)
    grid = plant.grid
    mask = grid.mask.numpy()
    index = np.flatnonzero(mask.ravel())
    n, nv = grid.n_act, grid.n_valid
    shape = (nv,) if fmt == "vector" else (n, n)
    names = stream_names(prefix)
    directory = shm_dir(directory)
    metrics = IsioStream.create(names["metrics"], (len(METRIC_COLUMNS),), np.float64, directory)
    residual = IsioStream.create(names["residual"], shape, np.float32, directory, n_keywords=4)
    dm = IsioStream.create(names["dm"], shape, np.float32, directory, n_keywords=2)
    residual.set_keyword("NACT", n, "actuators across")
    residual.set_keyword("NVALID", nv, "valid actuators")
    residual.set_keyword("FORMAT", fmt)
    residual.set_keyword("DELAY", int(plant.total_delay), "frames (emulator)")
    streams = (metrics, residual, dm)
    try:
        if bench_path is not None:
            modes = None if grid.modes is None else grid.modes.detach().cpu().double().numpy()
            write_bench(bench_path, residual=names["residual"], dm=names["dm"], metrics=names["metrics"],
                        directory=directory, mask=mask, modes=modes, frame_rate_hz=grid.frame_rate_hz,
                        stroke_nm=grid.stroke_nm, pitch_m=grid.pitch_m, residual_format=fmt, dm_format=fmt,
                        spin_us=spin_us)
        reader = FrameReader(dm, spin_s=spin_us * 1e-6)
        row = np.zeros(len(METRIC_COLUMNS))
        out = np.zeros(shape, np.float32)
        cmd = torch.zeros((1, n, n), dtype=torch.float32)
        cmd_flat = cmd.view(-1).numpy()
        late = 0

        def publish(o, t0):
            flat = o.detach().cpu().numpy().reshape(-1)
            out.reshape(-1)[:] = flat[index] if fmt == "vector" else flat
            m = plant.metrics()
            row[:] = (residual.cnt0 + 1, float(m["residual_rms_nm"][0]), float(m["open_loop_rms_nm"][0]),
                      float(m["strehl"][0]), 0.0, zlib.crc32(out.tobytes()), late, reader.stats.dropped)
            row[4] = time.perf_counter() - t0  # the bench's own work: command in -> frame ready (no stream I/O)
            metrics.write(row)
            residual.write(out)

        publish(plant.reset(seed), time.perf_counter())
        log(f"bench-emulator: {scenario.name}, {n}x{n} actuators ({nv} valid), {fmt} streams in {directory}, "
            + (f"clock {hz:g} Hz" if hz else "lockstep"))
        t_start = time.perf_counter()
        period = 1.0 / hz if hz else None
        k = 0
        last_cmd = time.monotonic()
        while frames is None or k < frames:
            if stop():
                break
            if period is None:
                try:
                    f = reader.next(0.1)
                except TimeoutError:
                    if idle_timeout_s is not None and time.monotonic() - last_cmd > idle_timeout_s:
                        log(f"bench-emulator: no DM command for {idle_timeout_s:g} s, stopping")
                        break
                    continue
                last_cmd = time.monotonic()
                data = f.data
            else:
                deadline = t_start + (k + 1) * period
                left = deadline - time.perf_counter()
                if left > 0:
                    time.sleep(left)
                if dm.cnt0 != reader.last_cnt0:
                    data = reader.next(0.0).data
                else:
                    data = None
                    late += 1
            t0 = time.perf_counter()
            if data is not None:
                if fmt == "vector":
                    cmd_flat[index] = data
                else:
                    cmd_flat[:] = data.reshape(-1)
            with torch.no_grad():
                o = plant.step(cmd.clone())
            publish(o, t0)
            k += 1
        wall = time.perf_counter() - t_start
        st = reader.stats
        return {"frames": k, "late_frames": late, "dm_dropped": st.dropped, "dm_out_of_order": st.out_of_order,
                "wall_s": wall}
    finally:
        for s in streams:
            s.destroy()
