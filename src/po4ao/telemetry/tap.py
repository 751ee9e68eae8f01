"""Recording telemetry from the control loop without making it wait.

Two halves, one queue between them:

* :class:`TelemetryTap` runs on the control thread, inside :meth:`po4ao.loop.ControlLoop.run`.
  Per frame it only copies ``a_t``, ``v_t`` and ``o_t`` into a preallocated chunk (on the
  loop's device; a CUDA loop copies the chunk to the host once per chunk) and notes the
  read time and the guard state.  It is called *after* the command is written, in the time
  the plant takes to deliver the next measurement, so none of it lies between a
  measurement and the command computed from it (the end-to-end latency).  ``‖o‖²``, the
  plant metrics and the latency stamps the loop keeps anyway are copied once per chunk.
  A full chunk (or one older than ``flush_s``) goes on the queue; the tap takes the next
  free chunk of the ring without waiting: when none is free (the writer is behind) the
  next chunk is *dropped* (its frames written as fill values, counted in the index as
  ``dropped_chunks``/``dropped_frames``) instead of stalling the loop.
* :class:`TelemetryWriter` is a daemon thread at a lower priority (``nice``, Linux) that
  takes the chunks off the queue, writes them with
  :meth:`po4ao.telemetry.store.EpisodeWriter.write`, commits the index at most every
  ``flush_s`` (so a live monitor sees frames within about a second), evicts old episodes
  beyond the disk bound and returns the chunks to the ring.

:class:`Telemetry` holds both and is what the job and the agent use.
"""

from __future__ import annotations

import os
import queue
import threading
import time

import numpy as np
import torch

from .store import FIELDS, LATENCY_STAGES, TelemetryStore

__all__ = ["Telemetry", "TelemetryTap", "TelemetryWriter", "GRID_FIELDS", "METRIC_FIELDS"]

GRID_FIELDS = ("obs", "action", "command")
METRIC_FIELDS = ("residual_rms_nm", "open_loop_rms_nm", "strehl")
_time_ns = time.time_ns


class _Chunk:
    """One preallocated chunk: numpy arrays ``(C, ...)`` per field and torch views of the grids."""

    __slots__ = ("arrays", "views")

    def __init__(self, C: int, batch: int, n_act: int):
        tails = {"frame": (), "system": (batch,), "grid": (batch, n_act, n_act), "stages": (len(LATENCY_STAGES),)}
        self.arrays = {name: np.zeros((C, *tails[kind]), dtype=dtype) for name, (kind, dtype) in FIELDS.items()}
        self.views = {name: torch.from_numpy(self.arrays[name]) for name in GRID_FIELDS}


class TelemetryWriter(threading.Thread):
    """The writer thread: queue -> :class:`TelemetryStore`, with the disk bound.

    Parameters
    ----------
    store : TelemetryStore
        The run's store (only this thread writes it once started).
    free : queue.SimpleQueue
        Where written chunks go back to (the tap's ring).
    flush_s : float
        Longest time between two index commits while frames arrive (s).
    keep_episodes, max_gb : int, float
        The disk bound (``telemetry.keep_episodes``, ``telemetry.max_gb``; 0: none).
    nice : int
        Niceness added to this thread (Linux; 0: unchanged).
    log : callable
        ``log(message)`` for a write error (telemetry then stops; the run goes on).
    """

    def __init__(self, store: TelemetryStore, free, flush_s: float = 0.5, keep_episodes: int = 0,
                 max_gb: float = 0.0, nice: int = 10, log=None):
        super().__init__(name="po4ao-telemetry", daemon=True)
        self.store, self.free = store, free
        self.q: queue.SimpleQueue = queue.SimpleQueue()
        self.flush_s, self.keep, self.max_bytes = float(flush_s), int(keep_episodes), float(max_gb) * 1e9
        self.nice, self.log = int(nice), log or (lambda msg: None)
        self.w = None  # the episode being written
        self.error: BaseException | None = None
        self.evicted = 0

    def _lower_priority(self) -> None:
        if self.nice > 0 and hasattr(os, "setpriority"):
            try:  # Linux: this thread only; the control thread keeps its priority
                tid = threading.get_native_id()
                os.setpriority(os.PRIO_PROCESS, tid, min(19, os.getpriority(os.PRIO_PROCESS, tid) + self.nice))
            except OSError:
                pass

    def run(self) -> None:
        self._lower_priority()
        pending, last = False, time.monotonic()
        while True:
            try:
                msg = self.q.get(timeout=self.flush_s if pending else None)
            except queue.Empty:
                msg = None
            try:
                if msg is not None:
                    stop = self._handle(msg)
                    pending = pending or msg[0] in ("data", "skip")
                    if stop:
                        return
                if pending and (msg is None or self.q.empty() or time.monotonic() - last >= self.flush_s):
                    if self.error is None:
                        self.store.commit()
                    pending, last = False, time.monotonic()
            except BaseException as e:  # noqa: BLE001 - telemetry must never stop the run
                if self.error is None:
                    self.error = e
                    self.log(f"telemetry: writing {self.store.root} failed ({type(e).__name__}: {e}); "
                             "no more telemetry this run")
                self.w = None

    def _handle(self, msg) -> bool:
        kind = msg[0]
        if kind == "data":
            _, chunk, n = msg
            try:
                if self.w is not None and self.error is None:
                    self.w.write({k: chunk.arrays[k][:n] for k in self.w.arrays}, commit=False)
            finally:
                self.free.put(chunk)  # always back to the ring, whatever happened
        elif kind == "skip":
            if self.w is not None and self.error is None:
                e = self.w.entry
                e["frames"] = min(e["capacity"], e["frames"] + msg[1])  # the rows keep their fill values
                e["dropped_frames"] = e.get("dropped_frames", 0) + msg[1]
                e["dropped_chunks"] = e.get("dropped_chunks", 0) + 1
                meta = self.store.index
                meta["dropped_chunks"] = meta.get("dropped_chunks", 0) + 1
        elif kind == "begin":
            if self.error is None:
                self.w = self.store.begin_episode(**msg[1])
                self._bound()
        elif kind == "close":
            if self.w is not None and self.error is None:
                self.w.close(complete=msg[1], **msg[2])
                self.w.entry["bytes"] = self.store.group_bytes(self.w.entry["group"])
                self.w = None
                self._bound()
                self.store.commit()
        elif kind == "sync":
            if self.error is None:
                self.store.commit()
            msg[1].set()
        elif kind == "stop":
            if self.error is None:
                self.store.commit()
            msg[1].set()
            return True
        return False

    def _bound(self) -> None:
        """Evict the oldest episodes beyond ``keep_episodes`` or ``max_gb``, never the one being written (or the newest)."""
        st = self.store
        current = self.w.entry["group"] if self.w is not None else None
        eps = st.index["episodes"]
        keep = {current, eps[-1]["group"] if eps else None}  # the episode being written, or the newest

        def oldest():
            for e in eps:
                if e["group"] not in keep:
                    return e
            return None

        if self.keep > 0:
            while len(st.index["episodes"]) > self.keep and (e := oldest()) is not None:
                st.evict(e["group"])
                self.evicted += 1
        if self.max_bytes > 0:
            def total():
                return sum(e.get("bytes", 0) for e in st.index["episodes"]
                           if e["group"] != current) + (st.group_bytes(current) if current else 0)

            while total() > self.max_bytes and (e := oldest()) is not None:
                st.evict(e["group"])
                self.evicted += 1


class TelemetryTap:
    """The control thread's half: copies each frame into a preallocated chunk (see the module docstring).

    Parameters
    ----------
    writer : TelemetryWriter
        Where full chunks go (its queue).
    free : queue.SimpleQueue
        The ring of free chunks (``ring_chunks`` of them, filled here).
    batch, n_act : int
        Systems and actuator grid side.
    chunk_frames, ring_chunks : int
        Frames per chunk; chunks preallocated.
    flush_s : float
        A partial chunk older than this is handed over (s).
    fields : sequence of str, optional
        Fields to record (default: all available).
    wait_s : float
        When no chunk is free: wait up to this long for one (0: drop at once, the real-time
        rule; :class:`Telemetry` waits only for a lockstep plant, ``telemetry.when_behind``).
    """

    def __init__(self, writer: TelemetryWriter, free, batch: int, n_act: int, chunk_frames: int = 100,
                 ring_chunks: int = 16, flush_s: float = 0.5, fields=None, wait_s: float = 0.0):
        self.writer, self.q, self.free = writer, writer.q, free
        self.C, self.batch, self.n_act = int(chunk_frames), int(batch), int(n_act)
        self.flush_ns = int(flush_s * 1e9)
        self.want = set(fields) if fields else set(FIELDS)
        for _ in range(int(ring_chunks)):
            free.put(_Chunk(self.C, self.batch, self.n_act))
        self._drop = _Chunk(self.C, self.batch, self.n_act)  # scratch for the frames of a dropped chunk
        self._stage: dict = {}  # device -> staging tensors of the grids (a loop not on the CPU)
        self.on = False  # an episode is open
        self.dropped_chunks = self.dropped_frames = self.frames = self.waits = 0
        self.wait_s = float(wait_s)
        self.cur = None

    # ----------------------------------------------------------------- episodes (between runs)
    def begin_episode(self, episode: int, phase: str, frames: int, first_frame: int, policy_version: int = -1,
                      guard=None, stream: str = "main", decimated: bool = False) -> None:
        """Open an episode of ``frames`` planned frames (the next :meth:`ControlLoop.run` calls record into it)."""
        if self.on:
            self.end_episode(complete=False)
        self.spec = {"episode": int(episode), "phase": str(phase), "capacity": int(frames), "batch": self.batch,
                     "n_act": self.n_act, "first_frame": int(first_frame),
                     "policy_version": None if policy_version is None or policy_version < 0 else int(policy_version),
                     "chunk_frames": self.C, "stream": stream, "decimated": bool(decimated)}
        self.version = -1 if policy_version is None else int(policy_version)
        self.guard = guard
        self.grids = not decimated and bool(self.want & set(GRID_FIELDS))
        self.capacity = int(frames)
        self.ep_rows = 0  # rows handed over in this episode (sealed chunks)
        self.begun = False  # the writer got the "begin" (sent with the first chunk, when the fields are known)
        self.latency = False
        self._mkeys: set = set()  # the plant metrics seen in this episode
        self.cur = self._take()
        self.j = self.done = 0
        self.t0 = _time_ns()
        self.fm = None
        self.on = True

    def end_episode(self, complete: bool = True, **extra) -> None:
        """Hand over the partial chunk and close the episode in the store."""
        if not self.on:
            return
        self.on = False
        if self.done:
            self._seal(None)
        if self.begun:
            self.q.put(("close", bool(complete), extra))
        if self.cur is not None and self.cur is not self._drop:
            self.free.put(self.cur)
        self.cur = None

    # ----------------------------------------------------------------- called by ControlLoop.run
    def run_begin(self, loop, fm, stamper) -> bool:
        """A run of ``loop`` starts (its per-frame metrics ``fm``, its ``stamper``); False: nothing to record."""
        if not self.on:
            return False
        self.fm, self.stamper = fm, stamper
        self.st0 = stamper.n if stamper is not None else 0
        self.sc_run, self.sc_slot = 0, self.done  # next run row whose scalars to copy, and its chunk slot
        self.latency = self.latency or stamper is not None
        dev = loop.device
        if dev.type == "cpu":
            self._dev = None
        else:  # copies on the device, one host copy per chunk (no synchronisation per frame)
            if dev not in self._stage:
                shape = (self.C, self.batch, self.n_act, self.n_act)
                self._stage[dev] = {k: torch.zeros(shape, device=dev) for k in GRID_FIELDS}
            self._dev = self._stage[dev]
        self._bind()
        return True

    def _bind(self) -> None:
        g = self._dev if self._dev is not None else self.cur.views
        self._o, self._a, self._v = g["obs"], g["action"], g["command"]
        self._t = self.cur.arrays["t_ns"]
        self._g = self.cur.arrays["guard"]

    def frame(self, i: int, a, v, prev_obs, t_prev: int) -> None:
        """Frame ``i`` of the run, after its command was written: row of ``a``/``v``; the previous row's obs ``prev_obs`` (o_i) read at ``t_prev`` (ns)."""
        j = self.j
        if i:
            # the previous row is complete now: its observation is the history's newest
            if self.grids:
                self._o[j - 1].copy_(prev_obs)
            self._t[j - 1] = t_prev
            self.done = j
            if j == self.C or t_prev - self.t0 >= self.flush_ns:
                self._seal(i)
                j = 0
        if j >= self.C:  # the episode ran past its planned frames: nothing more to record
            return
        if self.grids:
            self._a[j].copy_(a)
            self._v[j].copy_(v)
        g = self.guard
        if g is not None:
            self._g[j] = g.tripped
        self.j = j + 1

    def run_end(self, n: int, last_obs, t_last: int) -> None:
        """The run stopped after ``n`` complete frames (the last one's obs is ``last_obs``, read at ``t_last``)."""
        if not self.on or self.fm is None:
            return
        if n and self.j:
            if self.grids:
                self._o[self.j - 1].copy_(last_obs)
            self._t[self.j - 1] = t_last
            self.done = self.j
        self._copy_scalars(n)
        self.j = self.done  # a row begun but never completed (the run raised mid-frame) is dropped
        if self.done:
            self._seal(n)  # the loop may pause now (training, a bridge): the monitor gets every frame so far
        self.fm = None

    # ----------------------------------------------------------------- chunks
    def _take(self):
        try:
            return self.free.get_nowait()
        except queue.Empty:
            pass
        if self.wait_s > 0 and self.writer.is_alive() and self.writer.error is None:
            try:  # a lockstep plant (a simulator) waits for the loop anyway: lose nothing
                self.waits += 1
                return self.free.get(timeout=self.wait_s)
            except queue.Empty:
                pass
        return self._drop  # the writer is behind: this chunk will be dropped, the loop does not wait

    def _copy_scalars(self, upto: int) -> None:
        """The scalars the loop keeps per run (‖o‖², metrics, latency stamps) of run rows ``[sc_run, upto)``."""
        fm, a = self.fm, self.sc_run
        n = upto - a
        if fm is None or n <= 0:
            return
        s = self.sc_slot
        self.sc_run, self.sc_slot = upto, s + n
        self._mkeys.update(fm.cols or ())
        if self.cur is self._drop:
            return
        arr = self.cur.arrays
        arr["obs_sq"][s:s + n] = fm.obs_sq[a:upto].cpu().numpy()
        for k, col in (fm.cols or {}).items():
            arr[k][s:s + n] = col[a:upto].cpu().numpy()
        st = self.stamper
        if st is not None:
            r0, r1 = self.st0 + a, min(self.st0 + upto, st.n)
            lat = arr["latency_ns"]
            lat[s:s + n] = 0
            if r1 > r0:
                lat[s:s + r1 - r0] = st.ns[r0:r1]

    def _fields(self) -> list[str]:
        have = {"obs_sq", "t_ns", "policy_version", "guard"} | self._mkeys
        if self.grids:
            have |= set(GRID_FIELDS)
        if self.latency:
            have.add("latency_ns")
        return sorted(have & self.want)

    def _seal(self, i_run) -> None:
        """Hand over the ``done`` complete rows of the current chunk; take the next chunk."""
        n = self.done
        if i_run is not None:
            self._copy_scalars(i_run)
        chunk = self.cur
        if n > self.capacity - self.ep_rows:
            n = self.capacity - self.ep_rows
        if n > 0:
            if not self.begun:
                self.q.put(("begin", {**self.spec, "fields": self._fields()}))
                self.begun = True
            if chunk is self._drop:
                self.q.put(("skip", n))
                self.dropped_chunks += 1
                self.dropped_frames += n
            else:
                if self._dev is not None and self.grids:
                    for k in GRID_FIELDS:
                        chunk.views[k][:n].copy_(self._dev[k][:n])
                chunk.arrays["policy_version"][:n] = self.version
                if self.guard is None:
                    chunk.arrays["guard"][:n] = 0
                self.q.put(("data", chunk, n))
                chunk = None
            self.ep_rows += n
            self.frames += n
        if chunk is not None and chunk is not self._drop:  # nothing handed over: keep it
            self.cur = chunk
        else:
            self.cur = self._take()
        self.j = self.done = 0
        self.sc_slot = 0
        self.t0 = _time_ns()
        if self.fm is not None:
            self._bind()


class Telemetry:
    """A run's telemetry: the store, the writer thread and the control thread's tap.

    Parameters
    ----------
    run_dir : path
        The run directory (the store is ``run_dir/telemetry``; an existing one is appended to).
    cfg : po4ao.telemetry.config.TelemetryConfig
        ``chunk_frames``, ``flush_s``, ``ring_chunks``, ``keep_episodes``, ``max_gb``, ``decimate``, ``fields``.
    batch, n_act : int
        Systems and actuator grid side.
    meta : dict, optional
        Run constants for the index (``mask``, ``frame_s``, ``delay_frames``, ...).
    basis : array, optional
        ``(n_valid, m)`` modal basis saved once as ``basis.npy`` (``meta["basis"]``).
    nice : int
        Niceness of the writer thread.
    log : callable, optional
        ``log(message)``.
    clock : {"free", "lockstep"}
        The plant's clock (:func:`po4ao.loop.plant_clock`): with ``telemetry.when_behind =
        "auto"`` a lockstep plant (a simulator, which waits for the loop anyway) makes the tap
        wait for a free chunk instead of dropping one; a free-running plant (a bench) never waits.
    """

    def __init__(self, run_dir, cfg, batch: int, n_act: int, meta: dict | None = None, basis=None, nice: int = 10,
                 log=None, clock: str = "free"):
        self.cfg = cfg
        self.log = log or (lambda msg: None)
        self.store = TelemetryStore(run_dir, meta)
        if basis is not None:
            self.store.index["meta"]["basis"] = self.store.save_array("basis", basis)
            self.store.commit()
        free: queue.SimpleQueue = queue.SimpleQueue()
        self.writer = TelemetryWriter(self.store, free, cfg.flush_s, cfg.keep_episodes, cfg.max_gb, nice, self.log)
        wait = cfg.when_behind == "wait" or (cfg.when_behind == "auto" and clock == "lockstep")
        self.when_behind = "wait" if wait else "drop"
        self.store.index["meta"]["when_behind"] = self.when_behind
        self.tap = TelemetryTap(self.writer, free, batch, n_act, cfg.chunk_frames, cfg.ring_chunks, cfg.flush_s,
                                cfg.fields or None, wait_s=10.0 if wait else 0.0)
        self.writer.start()
        self.closed = False

    def begin_episode(self, episode: int, phase: str, frames: int, first_frame: int, policy_version: int = -1,
                      guard=None, stream: str = "main") -> None:
        """Open an episode (``telemetry.decimate``: only every k-th of the main stream keeps its grids)."""
        k = self.cfg.decimate
        self.tap.begin_episode(episode, phase, frames, first_frame, policy_version, guard, stream,
                               decimated=k > 1 and episode % k != 0)

    def end_episode(self, complete: bool = True, **extra) -> None:
        self.tap.end_episode(complete, **extra)

    def resume_from(self, episode: int) -> None:
        """A resumed run re-runs the main stream from ``episode``: what a crash left of those is superseded."""
        self.sync()
        self.store.supersede_from(episode)

    def sync(self, timeout: float = 30.0) -> bool:
        """Wait until the writer has written everything handed over so far (not for the control thread)."""
        if not self.writer.is_alive():
            return False
        ev = threading.Event()
        self.writer.q.put(("sync", ev))
        return ev.wait(timeout)

    def stats(self) -> dict:
        return {"telemetry_frames": self.tap.frames, "telemetry_dropped_chunks": self.tap.dropped_chunks,
                "telemetry_dropped_frames": self.tap.dropped_frames, "telemetry_evicted": self.writer.evicted,
                "telemetry_waits": self.tap.waits, "telemetry_when_behind": self.when_behind,
                "telemetry_error": None if self.writer.error is None else str(self.writer.error)}

    def close(self, timeout: float = 60.0) -> dict:
        """End an open episode (as incomplete), write what is queued, stop the writer; returns :meth:`stats`."""
        if self.closed:
            return self.stats()
        self.closed = True
        self.tap.end_episode(complete=False)
        if self.writer.is_alive():
            ev = threading.Event()
            self.writer.q.put(("stop", ev))
            if not ev.wait(timeout):
                self.log(f"telemetry: the writer did not finish within {timeout:g} s; the last chunks may be missing")
        if self.writer.error is not None:
            self.log(f"telemetry: {self.writer.error}")
        return self.stats()

    def __enter__(self) -> "Telemetry":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
