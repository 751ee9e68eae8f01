"""``RTCPlant``: the pipeline contract over two shared-memory streams of a real RTC.

Per ``step(v_t)`` (= ``write_command(v_t)`` then ``read_observation()``, the contract's
optional split: the loop runs the policy's precompute in between): the command image
``v_t`` (normalised units) goes to the DM stream
(as the valid-actuator vector or the image, times ``format.dm_scale``; its change
since the last step with ``format.commands = "delta"``), then the plant waits for the
first residual frame written after the command and returns it as
``o_{t+1} = sign * residual_scale * residual`` on the actuator grid (frames the bench
published while the loop was paused or behind are passed over and counted,
``reader.stats.stale``: handing one out would add a frame of delay that depends on timing).  The bench runs on its own clock: the plant cannot
replay turbulence, so it declares ``reproducible = False`` and ``reset(seed)`` only
returns the current residual (the seed is not used).

Faults it stops at (each error names the stream and its file): a residual frame with NaN/Inf
or beyond ``format.max_abs_residual`` (:class:`po4ao.pipeline.PipelineError`, with the
frame's ``cnt0`` and the value); a residual stream silent for ``streams.timeout_s``
(:class:`~po4ao.rtc.stream.StreamTimeout`); a DM (or metrics) stream removed that does not
come back within ``streams.timeout_s`` (:class:`~po4ao.rtc.stream.StreamNotFound`; checked
every :data:`DM_CHECK_S` at most).  Streams re-created by the RTC are re-opened.
"""

from __future__ import annotations

import os
import time
import zlib
from dataclasses import dataclass

import numpy as np
import torch

from ..geometry import ActuatorGrid
from ..pipeline import PipelineError
from .bench import METRIC_COLUMNS, Bench, load_bench
from .stream import PORTS, FrameReader, StreamMismatch, StreamNotFound, open_stream

__all__ = ["RTCPlant", "PlantStats", "DM_CHECK_S", "DM_CHECK_STEPS"]

DM_CHECK_S = 0.1
"""Longest time (s) between two checks that the DM and metrics streams are still the files
mapped (:meth:`RTCPlant._relink_dm`; also after each residual relink).  Per frame it costs a
float comparison; the check itself (``is_stale()``: an ``os.stat``, 1.9 µs; DAO also an open and
a ``pread``, 4.8 µs, timeit on a shared 2-core x86) is too much for every frame at kHz rates.  A
removed DM stream takes po4ao's commands into the removed file for this long at most."""

DM_CHECK_STEPS = 32
"""Most commands written between two such checks (a fast lockstep bench takes thousands a
second, so a time bound alone would let a short run end unchecked): at most 4.8 / 32 = 0.15 µs
a frame."""


@dataclass
class PlantStats:
    """Counters of an :class:`RTCPlant` since it was built.

    Attributes
    ----------
    steps : int
        ``step()`` calls.
    torn : int
        Residual frames whose bytes did not match the CRC the bench sent with them
        (metrics stream column ``crc32``; counted only when the row is that frame's).
    """

    steps: int = 0
    torn: int = 0


class RTCPlant:
    """A real AO bench (or ``po4ao bench-emulator``) behind shared-memory streams (ISIO or DAO).

    Parameters
    ----------
    scenario : optional
        Ignored (the bench file describes the bench); accepted so that
        ``make_plant(scenario, "rtc", bench=...)`` works like every backend.
    bench : str, os.PathLike or Bench
        The bench file (``--bench``), see :mod:`po4ao.rtc.bench`.
    device : str or torch.device
        Device of the returned observations.
    record_timing : int
        Keep the per-frame timing of the first ``record_timing`` steps
        (:attr:`step_s`, :attr:`bench_s`) and the time stamps of the first
        ``record_timing`` frames after :meth:`clear_timing` (:meth:`latency_us`).

    Attributes
    ----------
    grid : ActuatorGrid
        From the bench file: mask, KL modes (or None: zonal), frame rate, stroke, pitch.
    batch : int
        1.
    reproducible : bool
        False: a bench cannot replay its turbulence.
    clock : {"free", "lockstep"}
        ``streams.clock`` of the bench file: ``"free"`` (the default, a real RTC) runs on its
        own camera clock, so po4ao keeps the loop closed while it trains
        (:class:`po4ao.loop.LoopBridge`); ``"lockstep"`` waits for each command.
    step_s : numpy.ndarray
        ``(record_timing,)`` seconds from the start of the DM write to the next
        residual frame read, per step (work done between :meth:`write_command` and
        :meth:`read_observation` included).
    bench_s : numpy.ndarray
        ``(record_timing,)`` the bench's own compute time for that frame (metrics column
        ``sim_step_s``; NaN without it): ``step_s - bench_s`` is the shared-memory overhead.
    stats : PlantStats
        Steps and torn frames; the reader's counters are ``reader.stats``.

    Raises
    ------
    ValueError
        No bench file.
    po4ao.rtc.stream.StreamNotFound, StreamMismatch
        A stream is missing or not the shape and datatype the bench file implies.
    """

    reproducible = False
    batch = 1
    copies_command = True  # write_command copies the command into the DM buffer: the loop need not copy it

    def __init__(self, scenario=None, bench=None, device="cpu", record_timing: int = 0):
        if bench is None:
            raise ValueError(
                "backend 'rtc' needs a bench file: --bench bench.toml (make_plant(..., bench=...); see docs/rtc.md)"
            )
        b = bench if isinstance(bench, Bench) else load_bench(bench)
        if b.port not in PORTS:
            raise ValueError(f"bench {b.path}: streams.port {b.port!r} is not supported ({', '.join(PORTS)})")
        self.bench = b
        self.clock = b.clock
        self.device = torch.device(device)
        modes = None if b.modes is None else torch.from_numpy(b.modes).to(torch.float32)
        self.grid = ActuatorGrid(
            mask=torch.from_numpy(b.mask),
            pitch_m=b.pitch_m,
            frame_rate_hz=b.frame_rate_hz,
            stroke_nm=b.stroke_nm,
            modes=modes,
        )
        n, nv = self.grid.n_act, self.grid.n_valid
        self._index = np.flatnonzero(b.mask.ravel())
        self._streams: list = []
        res_shape = (nv,) if b.residual_format == "vector" else (n, n)
        dm_shape = (nv,) if b.dm_format == "vector" else (n, n)
        self.residual = self._open(b.residual, res_shape)
        self.dm = self._open(b.dm, dm_shape)
        self.metrics_stream = self._open(b.metrics, None) if b.metrics else None
        self.reader = FrameReader(self.residual, semaphore=b.semaphore, spin_s=b.spin_us * 1e-6)
        # the reader copies each frame into _pad[:m]; _pad[m] stays 0, so one gather through _inv
        # (valid pixel -> its element, others -> m) makes the observation image (_observation)
        m = nv if b.residual_format == "vector" else n * n
        self._pad = np.zeros(m + 1, self.residual.dtype)
        self._frame = self._pad[:m].reshape(self.residual.shape)
        inv = np.full(n * n, m, np.intp)
        inv[self._index] = np.arange(nv) if b.residual_format == "vector" else self._index
        self._inv = inv.reshape((1, n, n))
        # range check of each observation (format.max_abs_residual, normalised units; 0: off, but NaN/Inf
        # always refused: no finite float32 exceeds float32's max)
        self._max_abs = float(b.max_abs_residual) if b.max_abs_residual > 0 else float(np.finfo(np.float32).max)
        self._abs = np.empty((1, n, n), np.float32)
        self._t_dm_check = 0.0  # perf_counter after which the next write checks the DM stream (DM_CHECK_S)
        self._writes_unchecked = 0  # commands written since the last check (DM_CHECK_STEPS)
        self._gone: str | None = None  # the message of a DM/metrics stream found removed for good
        self._crc_due: int | None = None  # CRC the bench sent with the frame in _frame (checked off the path)
        self._out = np.zeros(self.dm.shape, self.dm.dtype)
        self._out_flat = self._out.reshape(-1)
        self._cmd_dtype = torch.float64 if self.dm.dtype == np.float64 else torch.float32
        self._prev = np.zeros(nv, np.float64)
        self._scale = float(b.sign * b.residual_scale)
        # flat buffers over the streams' shapes: DAO stores a vector as (n, 1)
        ms = self.metrics_stream
        self._row = np.full(int(np.prod(ms.shape)) if ms else 0, np.nan)
        self._row_frame = self._row.reshape(ms.shape) if ms else self._row
        self._row_ok = False
        self._stats = PlantStats()
        self.step_s = np.full(int(record_timing), np.nan)
        self.bench_s = np.full(int(record_timing), np.nan)
        self._t_write: float | None = None  # perf_counter of the last write_command (step_s)
        self._cnt0_at_write: int | None = None  # residual cnt0 when the last command was written
        # time stamps (ns, the streams' clock) for latency_us(): per command and per observation read
        n_rec = int(record_timing)
        self._clock = self.residual.clock
        self._lat = np.full((3, n_rec), np.nan)  # end to end, write, read (ns)
        self._n_cmd = self._n_read = 0
        self._pending_ns: int | None = None  # residual writer's stamp of the last observation handed out
        self._late_commands = 0  # commands written after the bench had already published the next frame
        self._t_last_frame: float | None = None  # perf_counter of the last frame handed out (frame intervals)
        self._intervals = [0, 0.0, 0.0]  # count, sum (s), sum of squares (s^2) of the intervals between frames

    def _open(self, name: str, shape):
        s = open_stream(self.bench.port, name, self.bench.directory, shape=shape)
        self._streams.append(s)
        if s.dtype.kind != "f":
            s.close()
            raise StreamMismatch(
                f"stream {name!r} ({s.path}): datatype {s.dtype} found, float32 or float64 expected "
                f"(bench file {self.bench.path})"
            )
        return s

    # ------------------------------------------------------------------ contract
    def reset(self, seed: int | None = None) -> torch.Tensor:
        """The current residual frame (waiting for the first one if the stream has none yet).

        ``seed`` is not used: a bench cannot be re-seeded.  The command state of
        ``format.commands = "delta"`` is zeroed (po4ao's, not the DM's).
        """
        self._prev[:] = 0
        self._relink_dm()
        self._check_torn()
        f = self.reader.latest(self.bench.timeout_s, out=self._frame)
        self._read_metrics(f)
        if self._lat.shape[1]:
            self._pending_ns = self._frame_stamp(f.cnt0)
        return self._observation(f.cnt0)

    def step(self, command: torch.Tensor) -> torch.Tensor:
        """Write ``command`` ``(1, n_act, n_act)`` to the DM stream, return the next residual.

        The same as :meth:`write_command` then :meth:`read_observation` (the contract's
        optional split, which :class:`po4ao.loop.ControlLoop` uses to run the policy's
        precompute between the two).

        Raises
        ------
        po4ao.rtc.stream.StreamTimeout
            No residual frame within ``streams.timeout_s`` (names the stream).
        po4ao.pipeline.PipelineError
            The residual frame holds NaN/Inf or a value beyond ``format.max_abs_residual``.
        po4ao.rtc.stream.StreamNotFound
            The DM stream was removed and did not come back within ``streams.timeout_s``.
        """
        self.write_command(command)
        return self.read_observation()

    def write_command(self, command: torch.Tensor) -> None:
        """Write ``command`` ``(1, n_act, n_act)`` to the DM stream (first half of :meth:`step`).

        Raises
        ------
        po4ao.rtc.stream.StreamNotFound
            The DM (or metrics) stream was removed and did not come back within
            ``streams.timeout_s`` (checked every :data:`DM_CHECK_S` at most; once it has
            been found removed, at once and without writing).
        """
        b = self.bench
        timed = self._lat.shape[1] > 0
        if timed:
            t_w = time.clock_gettime_ns(self._clock)
        if command.requires_grad:
            command = command.detach()
        if command.device.type != "cpu" or command.dtype != self._cmd_dtype:
            command = command.to("cpu", self._cmd_dtype)
        v = command.numpy().reshape(-1)  # a view of a fresh tensor (or of the caller's): only read here
        self._t_write = time.perf_counter()
        if b.dm_format == "vector":
            if b.commands == "delta":
                vec = v[self._index]
                d = vec - self._prev
                self._prev[:] = vec
                self._out_flat[:] = d
            else:  # the common case (a gather and a copy: faster than numpy's take with out=)
                self._out_flat[:] = v[self._index]
            if b.dm_scale != 1.0:
                self._out_flat *= b.dm_scale
        else:
            if b.commands == "delta":
                vec = v[self._index]
                d = vec - self._prev
                self._prev[:] = vec
                self._out_flat[:] = 0
                self._out_flat[self._index] = d
            else:
                self._out_flat[:] = v
            if b.dm_scale != 1.0:
                self._out *= b.dm_scale
        self._writes_unchecked += 1
        if self._gone is not None or self._t_write >= self._t_dm_check or self._writes_unchecked >= DM_CHECK_STEPS:
            self._t_dm_check = self._t_write + DM_CHECK_S  # still the DM file mapped? (in time and in commands)
            self._writes_unchecked = 0
            self._relink_dm()
        # the frame the bench has now: read_observation() returns a newer one, a measurement taken
        # after this command, however long the loop paused since the last read (issue 13)
        self._cnt0_at_write = self.residual.cnt0
        if self.reader.last_cnt0 is not None and self._cnt0_at_write != self.reader.last_cnt0:
            self._late_commands += 1  # a newer frame came before this command: it is applied a frame late
        self.dm.write(self._out)
        if timed:
            j = self._n_cmd
            if j < self._lat.shape[1]:
                t_dm = self.dm.last_write_ns
                self._lat[1, j] = t_dm - t_w
                if self._pending_ns is not None:
                    self._lat[0, j] = t_dm - self._pending_ns
                self._n_cmd = j + 1
            self._pending_ns = None

    def read_observation(self) -> torch.Tensor:
        """Wait for the first residual frame written after the last command; return it (second half of :meth:`step`).

        Raises
        ------
        po4ao.rtc.stream.StreamTimeout
            No residual frame within ``streams.timeout_s`` (names the stream).
        po4ao.pipeline.PipelineError
            The frame holds NaN/Inf or a value beyond ``format.max_abs_residual`` (names the
            stream, the frame's ``cnt0``, the value and the actuator).
        po4ao.rtc.stream.StreamNotFound
            The residual stream was re-created and the DM or metrics stream not.
        """
        b = self.bench
        st = self._stats
        i = st.steps
        t0 = self._t_write if self._t_write is not None else time.perf_counter()
        self._t_write = None
        self._check_torn()  # the previous frame's CRC, while the bench computes this one
        relinks = self.reader.stats.relinked
        if self._cnt0_at_write is not None:
            self.reader.skip_to(self._cnt0_at_write)
            self._cnt0_at_write = None
        f = self.reader.next(b.timeout_s, out=self._frame)
        dt = f.t_ready - t0
        if self._t_last_frame is not None:
            iv = self._intervals
            gap = f.t_ready - self._t_last_frame
            iv[0] += 1
            iv[1] += gap
            iv[2] += gap * gap
        self._t_last_frame = f.t_ready
        if self.reader.stats.relinked != relinks:  # the RTC re-created its streams: the DM and metrics too?
            self._relink_dm()
        self._read_metrics(f)
        if i < self.step_s.shape[0]:
            self.step_s[i] = dt
            if self._row_ok and self._row.shape[0] > 4:
                self.bench_s[i] = self._row[4]
        st.steps += 1
        o = self._observation(f.cnt0)
        if self._lat.shape[1]:
            t_w = self._frame_stamp(f.cnt0)
            j = self._n_read
            if j < self._lat.shape[1] and t_w is not None:
                self._lat[2, j] = time.clock_gettime_ns(self._clock) - t_w
                self._n_read = j + 1
            self._pending_ns = t_w
        return o

    def metrics(self) -> dict[str, torch.Tensor]:
        """The metrics stream's row for the last frame: ``residual_rms_nm``, ``open_loop_rms_nm``,
        ``strehl`` (the columns it has), each ``(1,)``; ``{}`` without a metrics stream."""
        t = torch.from_numpy(self._row.astype(np.float32))  # one fresh tensor per call, the keys views of it
        if self.device.type != "cpu":
            t = t.to(self.device)
        keys = ("residual_rms_nm", "open_loop_rms_nm", "strehl")
        return {k: t[j + 1 : j + 2] for j, k in enumerate(keys) if j + 1 < t.shape[0]}

    # ------------------------------------------------------------------ public counters
    @property
    def stats(self) -> PlantStats:
        """Steps and torn frames (the last frame's CRC checked first)."""
        self._check_torn()
        return self._stats

    def frame_counters(self) -> dict[str, float]:
        """Cumulative frame accounting since the plant was built (the contract's optional ``frame_counters``).

        The loop's caller takes differences of two calls (per episode, see
        :class:`po4ao.agent.PO4AOAgent`).

        Returns
        -------
        dict of float
            ``stale_frames``: residual frames passed over because they were written before
            the last command (po4ao paused or behind); ``dropped_frames``: residual frames
            never read (``cnt0`` gaps); ``late_commands``: commands written after the bench
            had already published the next frame (applied a frame late);
            ``torn_frames``, ``timeouts``; ``frame_intervals``, ``frame_interval_sum_s``,
            ``frame_interval_sumsq_s2``: the intervals between consecutive frames handed
            out (mean and jitter).  With the emulator's metrics columns:
            ``late_frames`` (frames the DM kept the previous command) and
            ``dropped_commands`` (DM commands the bench never applied).
        """
        st = self.reader.stats
        iv = self._intervals
        out = {
            "stale_frames": st.stale,
            "dropped_frames": st.dropped,
            "late_commands": self._late_commands,
            "torn_frames": self.stats.torn,
            "timeouts": st.timeouts,
            "frame_intervals": iv[0],
            "frame_interval_sum_s": iv[1],
            "frame_interval_sumsq_s2": iv[2],
        }
        r = self._row
        if r.shape[0] > 7 and np.isfinite(r[6]) and np.isfinite(r[7]):
            out["late_frames"] = float(r[6])
            out["dropped_commands"] = float(r[7])
        return out

    @property
    def last_cnt0(self) -> int | None:
        """``cnt0`` of the last residual frame handed out (None before the first one)."""
        return self.reader.last_cnt0

    def metrics_row(self) -> dict[str, float]:
        """The metrics stream's last row, column name -> value (:data:`po4ao.rtc.bench.METRIC_COLUMNS`,
        the columns the stream has; extra ones as ``col<i>``); ``{}`` without a metrics stream.

        ``po4ao bench-emulator`` fills every column: ``late_frames`` (frames the DM kept the
        previous command) and ``dm_dropped`` (DM commands the emulator skipped) are its
        counters since it started.  :attr:`metrics_row_current` says whether the row is the
        last frame's.
        """
        r = self._row
        return {(METRIC_COLUMNS[j] if j < len(METRIC_COLUMNS) else f"col{j}"): float(r[j]) for j in range(r.shape[0])}

    @property
    def metrics_row_current(self) -> bool:
        """The metrics row read with the last frame carries that frame's ``cnt0`` (it describes it)."""
        return self._row_ok

    # ------------------------------------------------------------------ latency
    def clear_timing(self) -> None:
        """Restart :meth:`latency_us` (e.g. after a warm-up, or after the caller paused between frames:
        the next command's end to end is not recorded, as its residual frame is not this run's)."""
        self._lat[:] = np.nan
        self._n_cmd = self._n_read = 0
        self._pending_ns = None

    def latency_us(self) -> dict[str, np.ndarray]:
        """Per-frame latency (µs) since the plant was built or :meth:`clear_timing`, from the streams' time stamps.

        Needs ``record_timing > 0`` (that many frames are kept).

        Returns
        -------
        dict of numpy.ndarray
            ``end_to_end``: per command, from the residual frame it was computed from
            being written by the RTC (the residual stream's ``writetime``/``atime``) to
            the command written to the DM stream (the DM stream's time stamp), the
            paper's Table 4 definition; NaN for a command without its frame (the first one
            after :meth:`clear_timing`).  ``write``: per command, from :meth:`write_command`
            called to the DM stream written.  ``read``: per residual frame, from written by
            the RTC to the observation returned by :meth:`read_observation` (wake-up,
            copy, metrics row, conversion).
        """
        nc, nr = self._n_cmd, self._n_read
        return {
            "end_to_end": self._lat[0, :nc] / 1e3,
            "write": self._lat[1, :nc] / 1e3,
            "read": self._lat[2, :nr] / 1e3,
        }

    # ------------------------------------------------------------------ helpers
    def _frame_stamp(self, cnt0: int) -> int | None:
        """The residual writer's stamp of frame ``cnt0`` (None if a newer frame replaced it meanwhile)."""
        t = self.residual.frame_time_ns()
        return t if self.residual.cnt0 == cnt0 else None

    def _observation(self, cnt0: int) -> torch.Tensor:
        """The observation image of the frame ``cnt0`` the reader copied into ``_pad``, range-checked."""
        img = self._pad.take(self._inv)  # valid pixels from the frame, the others the zero at _pad[m]
        if self._scale != 1.0 or img.dtype != np.float32:
            img = np.multiply(img, self._scale, dtype=np.float32)
        # max |o| over the valid actuators (the others are 0): about 2 µs per frame (1.9 µs on an 8x8 grid,
        # 2.2 µs on 80x80, timeit on a shared 2-core x86); NaN propagates through max and fails the comparison
        if not np.abs(img, out=self._abs).max() <= self._max_abs:
            self._out_of_range(img, cnt0)
        o = torch.from_numpy(img)  # (1, n_act, n_act), a fresh array (numpy's take: faster than with out=)
        return o if self.device.type == "cpu" else o.to(self.device)

    def _out_of_range(self, img: np.ndarray, cnt0: int) -> None:
        """Raise the PipelineError of a residual frame with NaN/Inf or beyond ``format.max_abs_residual``."""
        b, flat = self.bench, img.reshape(-1)
        bad = ~np.isfinite(flat)
        j = int(np.flatnonzero(bad)[0]) if bad.any() else int(np.argmax(np.abs(flat)))
        v = float(flat[j])
        where = f"actuator (row {j // self.grid.n_act}, column {j % self.grid.n_act})"
        s = self.residual
        if bad.any():
            what = f"non-finite observation in frame cnt0 {cnt0} ({v} at {where}, {int(bad.sum())} values in all)"
        else:
            what = (
                f"observation beyond format.max_abs_residual = {self._max_abs:g} in frame cnt0 {cnt0} ({v:.4g} "
                f"normalised units, {v / b.sign / b.residual_scale:.4g} in stream units, at {where}; 0 "
                "disables the check)"
            )
        raise PipelineError(f"residual stream {s.name!r} ({s.path}): {what}: the loop stopped (bench file {b.path})")

    def _read_metrics(self, f) -> None:
        ms = self.metrics_stream
        if ms is None:
            return
        ms.read(self._row_frame)
        r = self._row
        self._row_ok = bool(r.shape[0] > 0 and r[0] == f.cnt0)
        # the frame's CRC is compared later (_check_torn: before the next wait, or when the
        # counters are read), off the measurement-to-command path
        self._crc_due = int(r[5]) if self._row_ok and r.shape[0] > 5 else None

    def _check_torn(self) -> None:
        """Compare the frame in ``_frame`` with the CRC the bench sent with it (once)."""
        due, self._crc_due = self._crc_due, None
        if due is not None and zlib.crc32(self._frame) != due:
            self._stats.torn += 1

    def _relink_dm(self) -> None:
        """Re-open the DM and metrics streams if the RTC re-created them; raise if one stays removed.

        The old mapping is kept until the new file is there.  A removed stream that does not
        come back within ``streams.timeout_s`` raises :class:`StreamNotFound` naming it; after
        that, each call looks once more and raises at once if it is still missing (the
        safe-state command on the way out says the DM could not be set, instead of waiting
        again or writing into the removed file).
        """
        timeout = 0.0 if self._gone else self.bench.timeout_s
        for s, role in ((self.dm, "DM"), (self.metrics_stream, "metrics")):
            if s is None or not s.is_stale():
                continue
            t_end = time.monotonic() + timeout
            while not os.path.exists(s.path):
                if time.monotonic() >= t_end:
                    self._gone = self._gone or (
                        f"{role} stream {s.name!r} ({s.path}) was removed while po4ao was running and did not "
                        f"come back within streams.timeout_s = {self.bench.timeout_s:g} s (bench file "
                        f"{self.bench.path}): the RTC stopped or re-created it elsewhere"
                    )
                    raise StreamNotFound(self._gone)
                time.sleep(0.01)
            s.reopen(timeout_s=self.bench.timeout_s)
        self._gone = None

    @property
    def total_delay(self) -> int | None:
        """``grid.delay_frames`` of the bench file (as ``po4ao rtc check`` measured it); None when absent."""
        return self.bench.delay_frames

    def describe(self) -> dict:
        """Bench file, streams and counters (for logs and run directories)."""
        st = self.reader.stats
        return {
            "bench": self.bench.path,
            "residual": self.residual.path,
            "dm": self.dm.path,
            "metrics": self.metrics_stream.path if self.metrics_stream else None,
            "n_act": self.grid.n_act,
            "n_valid_act": self.grid.n_valid,
            "n_modes": None if self.grid.modes is None else int(self.grid.modes.shape[1]),
            "frames": st.frames,
            "dropped": st.dropped,
            "stale": st.stale,
            "out_of_order": st.out_of_order,
            "torn": self.stats.torn,
            "timeouts": st.timeouts,
            "relinked": st.relinked,
            "pid": os.getpid(),
        }

    def close(self) -> None:
        """Unmap the streams (they stay: they belong to the RTC)."""
        for s in self._streams:
            s.close()
        self._streams = []

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
