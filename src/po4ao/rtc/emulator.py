"""The embedded simulator as a bench behind shared-memory streams (``po4ao bench-emulator``).

It behaves like an RTC and its bench: it creates three streams (ImageStreamIO, or DAO with
``port="dao"``) in a stream directory,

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

The bench file it writes (``bench_path``) holds the scenario's controlled KL modes
(``control.n_modes`` of them: the modal basis the bench's reconstructor uses).

:class:`EmulatorProcess` starts ``po4ao bench-emulator`` as a separate process on a
(temporary) stream directory and waits for its first frame: the selftest, the latency
benchmark through shared memory and the tests use it.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import zlib
from pathlib import Path

import numpy as np
import torch

from .bench import METRIC_COLUMNS, write_bench
from .stream import PORTS, FrameReader, StreamError, create_stream, open_stream

__all__ = ["run_emulator", "stream_names", "EmulatorProcess"]


def stream_names(prefix: str) -> dict:
    """``{"residual", "dm", "metrics"}`` -> stream name for ``prefix``."""
    return {k: f"{prefix}_{k}" for k in ("residual", "dm", "metrics")}


def run_emulator(
    scenario,
    *,
    seed: int = 0,
    directory=None,
    prefix: str = "po4ao",
    fmt: str = "vector",
    hz: float | None = None,
    frames: int | None = None,
    idle_timeout_s: float | None = None,
    bench_path=None,
    device="cpu",
    stop=None,
    log=None,
    spin_us: float = 0.0,
    port: str = "isio",
) -> dict:
    """Serve ``scenario`` on streams until stopped; returns the counters.

    Parameters
    ----------
    scenario : po4ao.sim.Scenario
    seed : int
        ``reset(seed)`` of the simulator (same seed, same commands: the in-process run).
    directory : str, optional
        Stream directory (default: the port's, :func:`po4ao.rtc.isio.shm_dir` or ``/tmp``).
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
    port : {"isio", "dao"}
        Stream format (``streams.port`` of the bench file).  DAO semaphores are named after
        the stream (``/dev/shm/sem.<prefix>_residual_sem00`` ...): two DAO emulators need
        distinct prefixes, whatever their directories.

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
    if port not in PORTS:
        raise ValueError(f"port {port!r}: expected one of {', '.join(PORTS)}")
    plant = AOSystem(scenario, batch=1, device=device)
    grid = plant.grid
    mask = grid.mask.numpy()
    index = np.flatnonzero(mask.ravel())
    n, nv = grid.n_act, grid.n_valid
    shape = (nv,) if fmt == "vector" else (n, n)
    names = stream_names(prefix)
    if port == "isio":
        from .isio import shm_dir

        directory = shm_dir(directory)
    else:
        from .dao import DEFAULT_DIR

        directory = str(directory) if directory is not None else DEFAULT_DIR
    streams = []

    def create_all():
        m = create_stream(port, names["metrics"], (len(METRIC_COLUMNS),), np.float64, directory)
        streams.append(m)
        d = create_stream(port, names["dm"], shape, np.float32, directory, n_keywords=2)
        streams.append(d)
        r = create_stream(port, names["residual"], shape, np.float32, directory, n_keywords=4)
        streams.append(r)
        if port == "isio":  # DAO keywords are read-only here
            r.set_keyword("NACT", n, "actuators across")
            r.set_keyword("NVALID", nv, "valid actuators")
            r.set_keyword("FORMAT", fmt)
            r.set_keyword("DELAY", int(plant.total_delay), "frames (emulator)")
        return m, r, d, FrameReader(d, spin_s=spin_us * 1e-6)

    try:
        metrics, residual, dm, reader = create_all()
        if bench_path is not None:
            modes = None
            if grid.modes is not None:  # the controlled modes: the bench's reconstructor sees no others
                modes = (
                    grid.modes.detach()
                    .cpu()
                    .double()
                    .numpy()[:, : min(int(scenario.control.n_modes), grid.modes.shape[1])]
                )
            write_bench(
                bench_path,
                residual=names["residual"],
                dm=names["dm"],
                metrics=names["metrics"],
                directory=directory,
                mask=mask,
                modes=modes,
                frame_rate_hz=grid.frame_rate_hz,
                stroke_nm=grid.stroke_nm,
                pitch_m=grid.pitch_m,
                residual_format=fmt,
                dm_format=fmt,
                spin_us=spin_us,
                port=port,
                clock="free" if hz else "lockstep",
            )
        row = np.zeros(len(METRIC_COLUMNS))
        out = np.zeros(shape, np.float32)
        cmd = torch.zeros((1, n, n), dtype=torch.float32)
        cmd_flat = cmd.view(-1).numpy()
        late = 0

        def publish(o, t0):
            flat = o.detach().cpu().numpy().reshape(-1)
            out.reshape(-1)[:] = flat[index] if fmt == "vector" else flat
            m = plant.metrics()
            row[:] = (
                residual.cnt0 + 1,
                float(m["residual_rms_nm"][0]),
                float(m["open_loop_rms_nm"][0]),
                float(m["strehl"][0]),
                0.0,
                zlib.crc32(out.tobytes()),
                late,
                reader.stats.dropped,
            )
            row[4] = time.perf_counter() - t0  # the bench's own work: command in -> frame ready (no stream I/O)
            metrics.write(row)
            residual.write(out)

        publish(plant.reset(seed), time.perf_counter())
        log(
            f"bench-emulator: {scenario.name}, {n}x{n} actuators ({nv} valid), {fmt} {port} streams in {directory}, "
            + (f"clock {hz:g} Hz" if hz else "lockstep")
        )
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
                data = f.data.reshape(-1) if fmt == "vector" else f.data
            else:
                deadline = t_start + (k + 1) * period
                left = deadline - time.perf_counter()
                if left > 0:
                    time.sleep(left)
                if dm.cnt0 != reader.last_cnt0:
                    data = reader.next(0.0).data
                    data = data.reshape(-1) if fmt == "vector" else data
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
        return {
            "frames": k,
            "late_frames": late,
            "dm_dropped": st.dropped,
            "dm_out_of_order": st.out_of_order,
            "wall_s": wall,
        }
    finally:
        for s in streams:
            s.destroy()


class EmulatorProcess:
    """``po4ao bench-emulator`` in a separate process, on a stream directory of its own.

    Parameters
    ----------
    scenario : str
        Scenario name; ``overrides`` are its ``--set KEY=VALUE`` items.
    directory : str, optional
        Stream directory (default: a new temporary one, removed by :meth:`stop`).
    port : {"isio", "dao"}
    prefix : str, optional
        Stream name prefix (default ``po4ao``; with DAO, whose semaphore names are global,
        ``po4ao<pid>x<n>`` so that concurrent emulators never share them).
    fmt, hz, spin_us, seed, frames, idle_timeout_s, threads
        As ``po4ao bench-emulator`` (``--format``, ``--hz`` ...).

    Use as a context manager, or :meth:`start` then :meth:`stop`::

        with EmulatorProcess("tiny") as emu:
            plant = RTCPlant(bench=emu.bench)

    Attributes
    ----------
    bench : pathlib.Path
        The bench file the emulator wrote (valid once :meth:`start` returned).
    directory : pathlib.Path
        The stream directory.
    proc : subprocess.Popen or None
    """

    _count = 0

    def __init__(
        self,
        scenario: str = "tiny",
        overrides=(),
        *,
        seed: int = 0,
        directory=None,
        port: str = "isio",
        prefix: str | None = None,
        fmt: str = "vector",
        hz: float | None = None,
        spin_us: float = 0.0,
        frames: int | None = None,
        idle_timeout_s: float | None = 60.0,
        threads: int = 1,
        startup_timeout_s: float = 120.0,
    ):
        if port not in PORTS:
            raise ValueError(f"port {port!r}: expected one of {', '.join(PORTS)}")
        EmulatorProcess._count += 1
        self.scenario, self.overrides, self.seed, self.port, self.fmt = scenario, list(overrides), seed, port, fmt
        self.prefix = prefix or ("po4ao" if port == "isio" else f"po4ao{os.getpid()}x{EmulatorProcess._count}")
        self.hz, self.spin_us, self.frames, self.idle_timeout_s, self.threads = (
            hz,
            spin_us,
            frames,
            idle_timeout_s,
            threads,
        )
        self.startup_timeout_s = float(startup_timeout_s)
        self._own_dir = directory is None
        self.directory = Path(tempfile.mkdtemp(prefix="po4ao-emu-")) if directory is None else Path(directory)
        self.bench = self.directory / f"{self.prefix}_bench.toml"
        self.log_path = self.directory / f"{self.prefix}_emulator.log"
        self.names = stream_names(self.prefix)
        self.proc: subprocess.Popen | None = None
        self._log = None

    def command(self) -> list[str]:
        """The ``po4ao bench-emulator`` command line."""
        cmd = [
            sys.executable,
            "-m",
            "po4ao.cli",
            "bench-emulator",
            "--scenario",
            self.scenario,
            "--seed",
            str(self.seed),
            "--dir",
            str(self.directory),
            "--write-bench",
            str(self.bench),
            "--format",
            self.fmt,
            "--threads",
            str(self.threads),
            "--spin-us",
            str(self.spin_us),
            "--prefix",
            self.prefix,
            "--port",
            self.port,
        ]
        if self.hz:
            cmd += ["--hz", str(self.hz)]
        if self.frames is not None:
            cmd += ["--frames", str(self.frames)]
        if self.idle_timeout_s is not None:
            cmd += ["--idle-timeout", str(self.idle_timeout_s)]
        return cmd + [a for o in self.overrides for a in ("--set", o)]

    def start(self) -> Path:
        """:meth:`launch` then :meth:`wait_ready`; returns the bench file."""
        self.launch()
        return self.wait_ready()

    def launch(self) -> None:
        """Start the process (returns at once; :meth:`wait_ready` waits for its first frame)."""
        src = str(Path(__file__).resolve().parents[2])  # the po4ao the caller runs, installed or not
        env = dict(os.environ, PYTHONPATH=src + os.pathsep + os.environ.get("PYTHONPATH", ""))
        self.bench.unlink(missing_ok=True)  # a previous emulator's: ready means this one wrote it
        self._log = open(self.log_path, "w")
        self.proc = subprocess.Popen(self.command(), stdout=subprocess.DEVNULL, stderr=self._log, env=env)
        self._t_launch = time.monotonic()

    def wait_ready(self) -> Path:
        """Wait for the emulator's bench file and first residual frame; returns the bench file.

        Raises
        ------
        RuntimeError
            The emulator exited (its log in the message) or published nothing within
            ``startup_timeout_s`` of :meth:`launch`.
        """
        t0 = self._t_launch
        while True:
            if self.proc.poll() is not None:
                raise RuntimeError(f"bench-emulator exited with code {self.proc.returncode}: {self.log_text()[-2000:]}")
            if self.bench.exists():
                try:
                    s = open_stream(self.port, self.names["residual"], self.directory)
                    try:
                        if s.cnt0 >= 1:
                            return self.bench
                    finally:
                        s.close()
                except (FileNotFoundError, StreamError):
                    pass
            if time.monotonic() - t0 > self.startup_timeout_s:
                self.stop()
                raise RuntimeError(
                    f"bench-emulator did not publish its first frame within {self.startup_timeout_s:g} s: "
                    f"{self.log_text()[-2000:]}"
                )
            time.sleep(0.02)

    @property
    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def log_text(self) -> str:
        """What the emulator wrote to stderr so far."""
        if self._log is not None:
            self._log.flush()
        try:
            return self.log_path.read_text()
        except FileNotFoundError:
            return ""

    def kill(self) -> None:
        """SIGKILL: the bench dies without cleaning up (its streams stay)."""
        if self.alive:
            self.proc.kill()
            self.proc.wait(10)

    def stop(self, timeout_s: float = 10.0) -> int | None:
        """SIGTERM (the emulator removes its streams), SIGKILL after ``timeout_s``; remove a temporary directory.

        Returns the exit code (None if it was never started)."""
        rc = None
        if self.proc is not None:
            if self.proc.poll() is None:
                self.proc.send_signal(signal.SIGTERM)
                try:
                    self.proc.wait(timeout_s)
                except subprocess.TimeoutExpired:
                    self.proc.kill()
                    self.proc.wait(5)
            rc = self.proc.returncode
        if self._log is not None:
            self._log.close()
            self._log = None
        if self.port == "dao":  # a killed emulator leaves its named semaphores behind
            from ._posix import Libc
            from .dao import semaphore_names, stream_path

            libc = Libc()
            for nm in self.names.values():
                sems, logname = semaphore_names(stream_path(nm, self.directory), 10)
                for sem in sems + [logname]:
                    libc.sem_unlink(sem.encode())
        if self._own_dir:
            shutil.rmtree(self.directory, ignore_errors=True)
        return rc

    def __enter__(self):
        self.start()
        return self

    def __exit__(self, *exc):
        self.stop()
