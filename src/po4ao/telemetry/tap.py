"""Recording telemetry from the control loop without making it wait.

Two halves, a ring of preallocated chunks and two one-way channels between them:

* :class:`TelemetryTap` runs on the control thread, inside :meth:`po4ao.loop.ControlLoop.run`.
  Per frame it only copies ``a_t``, ``v_t`` and ``o_t`` into the current chunk (on the
  loop's device; a CUDA loop copies the chunk to the host once per chunk) and notes the
  read time and the guard state.  It is called *after* the command is written, in the time
  the plant takes to deliver the next measurement, so none of it lies between a
  measurement and the command computed from it (the end-to-end latency).  ``‖o‖²``, the
  plant metrics and the latency stamps the loop keeps anyway are copied once per chunk.
  A full chunk (or one older than ``flush_s``, or the last of a run) is handed over by its
  index; the tap takes the next free chunk without waiting: when none is free (the writer
  is behind) the next chunk is *dropped* (its rows written as fill values, counted in the
  index as ``dropped_chunks``/``dropped_frames``) instead of stalling the loop.  Only on a
  lockstep plant (a simulator, which waits for the loop anyway) does it wait for a chunk
  by default (``telemetry.when_behind``).  Messages that the channel cannot take at once
  wait in a local queue (the tap never blocks on a full pipe).
* The writer (:mod:`po4ao.telemetry.writer`: :func:`~po4ao.telemetry.writer.serve` around :class:`~po4ao.telemetry.writer.WriterCore`) writes the chunks with
  :meth:`po4ao.telemetry.store.EpisodeWriter.write`, commits the index at most every
  ``flush_s`` (so a live monitor sees frames within about a second), evicts old episodes
  beyond the disk bound and hands the chunks back.  ``telemetry.writer = "process"`` (the
  default) runs it in a child process at a lower priority, the ring in shared memory: zarr's
  compression and Python work never hold the control process's GIL (a thread would, for up
  to ``sys.getswitchinterval()`` = 5 ms at a time).  ``"thread"`` runs it in a daemon
  thread of this process (no child to start; the GIL is shared).

:class:`Telemetry` holds both and is what the job and the agent use.
"""

from __future__ import annotations

import collections
import time

from .store import FIELDS, TelemetryReader, TelemetryStore
from .writer import GRID_FIELDS, METRIC_FIELDS, ProcessChannel, Ring, ThreadChannel

__all__ = ["Telemetry", "TelemetryTap", "GRID_FIELDS", "METRIC_FIELDS"]

_time_ns = time.time_ns


class TelemetryTap:
    """The control thread's half: copies each frame into a preallocated chunk (see the module docstring).

    Parameters
    ----------
    channel : ThreadChannel or ProcessChannel
        To the writer.
    ring : Ring
        The chunks (all free at first).
    batch, n_act : int
        Systems and actuator grid side.
    flush_s : float
        A partial chunk older than this is handed over (s).
    fields : sequence of str, optional
        Fields to record (default: all available).
    wait_s : float
        When no chunk is free: wait up to this long for one (0: drop at once, the real-time
        rule; :class:`Telemetry` waits only for a lockstep plant, ``telemetry.when_behind``).
    """

    def __init__(
        self, channel, ring: Ring, batch: int, n_act: int, flush_s: float = 0.5, fields=None, wait_s: float = 0.0
    ):
        import torch

        self.chan, self.ring = channel, ring
        self.C, self.batch, self.n_act = ring.args[0], int(batch), int(n_act)
        self.flush_ns = int(flush_s * 1e9)
        self.want = set(fields) if fields else set(FIELDS)
        self.free = collections.deque(range(len(ring.chunks)))
        self.arrays = list(ring.chunks)
        drop = Ring(self.C, self.batch, self.n_act, 1).chunks[0]  # scratch for the rows of a dropped chunk
        self.arrays.append(drop)
        self.DROP = len(self.arrays) - 1
        self.views = [{k: torch.from_numpy(a[k]) for k in GRID_FIELDS} for a in self.arrays]
        self._stage: dict = {}  # device -> staging tensors of the grids (a loop not on the CPU)
        self.outbox: collections.deque = collections.deque()  # messages the channel could not take yet
        self.replies: list = []
        self.on = False  # an episode is open
        self.dropped_chunks = self.dropped_frames = self.frames = self.waits = 0
        self._skip = [0, 0]  # dropped rows and chunks not yet told to the writer
        self.wait_s = float(wait_s)
        self.cur = None
        self.fm = None

    # ----------------------------------------------------------------- the channel (never blocks)
    def _send(self, msg) -> None:
        self.outbox.append(msg)
        self._pump()

    def _pump(self) -> None:
        out = self.outbox
        while out and self.chan.try_send(out[0]):
            out.popleft()

    def _collect(self, m) -> None:
        if m[0] == "free":
            self.free.append(m[1])
        else:
            self.replies.append(m)

    def _drain(self) -> None:
        while (m := self.chan.poll()) is not None:
            self._collect(m)

    def _take(self) -> int:
        self._drain()
        if self.free:
            return self.free.popleft()
        if self.wait_s > 0 and self.chan.alive():
            # a lockstep plant (a simulator) waits for the loop anyway: lose nothing
            self.waits += 1
            deadline = time.monotonic() + self.wait_s
            while (left := deadline - time.monotonic()) > 0 and self.chan.alive():
                self._pump()  # what the writer waits for may still be in the outbox
                m = self.chan.recv(min(left, 0.05))
                if m is not None:
                    self._collect(m)
                    if self.free:
                        return self.free.popleft()
        return self.DROP  # the writer is behind: this chunk is dropped, the loop does not wait

    def _flush_skip(self) -> None:
        if self._skip[0]:
            self._send(("skip", self._skip[0], self._skip[1]))
            self._skip = [0, 0]

    # ----------------------------------------------------------------- episodes (between runs)
    def begin_episode(
        self,
        episode: int,
        phase: str,
        frames: int,
        first_frame: int,
        policy_version: int = -1,
        guard=None,
        stream: str = "main",
        decimated: bool = False,
    ) -> None:
        """Open an episode of ``frames`` planned frames (the next :meth:`ControlLoop.run` calls record into it)."""
        if self.on:
            self.end_episode(complete=False)
        self.spec = {
            "episode": int(episode),
            "phase": str(phase),
            "capacity": int(frames),
            "batch": self.batch,
            "n_act": self.n_act,
            "first_frame": int(first_frame),
            "policy_version": None if policy_version is None or policy_version < 0 else int(policy_version),
            "chunk_frames": self.C,
            "stream": stream,
            "decimated": bool(decimated),
        }
        self.version = -1 if policy_version is None else int(policy_version)
        self.guard = guard
        self.grids = not decimated and bool(self.want & set(GRID_FIELDS))
        self.capacity = int(frames)
        self.ep_rows = 0  # rows handed over in this episode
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
            self._flush_skip()
            self._send(("close", bool(complete), extra))
        if self.cur is not None and self.cur != self.DROP:
            self.free.appendleft(self.cur)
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
            import torch

            if dev not in self._stage:
                shape = (self.C, self.batch, self.n_act, self.n_act)
                self._stage[dev] = {k: torch.zeros(shape, device=dev) for k in GRID_FIELDS}
            self._dev = self._stage[dev]
        self._bind()
        return True

    def _bind(self) -> None:
        g = self._dev if self._dev is not None else self.views[self.cur]
        self._o, self._a, self._v = g["obs"], g["action"], g["command"]
        a = self.arrays[self.cur]
        self._t, self._g = a["t_ns"], a["guard"]

    def frame(self, i: int, a, v, prev_obs, t_prev: int) -> None:
        """Frame ``i`` of the run, after its command was written: the row of ``a``/``v``; the previous row's
        observation ``prev_obs`` (o_i, the history's newest) read at ``t_prev`` (ns)."""
        j = self.j
        if i:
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
        self.j = self.done  # a row begun but never completed (the run raised mid-frame) is not recorded
        if self.done:
            self._seal(n)  # the loop may pause now (training, a bridge): the monitor gets every frame so far
        self.fm = None

    # ----------------------------------------------------------------- chunks
    def _copy_scalars(self, upto: int) -> None:
        """The scalars the loop keeps per run (‖o‖², metrics, latency stamps) of run rows ``[sc_run, upto)``."""
        fm, a = self.fm, self.sc_run
        n = upto - a
        if fm is None or n <= 0:
            return
        s = self.sc_slot
        self.sc_run, self.sc_slot = upto, s + n
        self._mkeys.update(fm.cols or ())
        if self.cur == self.DROP:
            return
        arr = self.arrays[self.cur]
        arr["obs_sq"][s : s + n] = fm.obs_sq[a:upto].cpu().numpy()
        for k, col in (fm.cols or {}).items():
            arr[k][s : s + n] = col[a:upto].cpu().numpy()
        st = self.stamper
        if st is not None:
            r0, r1 = self.st0 + a, min(self.st0 + upto, st.n)
            lat = arr["latency_ns"]
            lat[s : s + n] = 0
            if r1 > r0:
                lat[s : s + r1 - r0] = st.ns[r0:r1]

    def _fields(self) -> list[str]:
        have = {"obs_sq", "t_ns", "policy_version", "guard"} | self._mkeys
        if self.grids:
            have |= set(GRID_FIELDS)
        if self.latency:
            have.add("latency_ns")
        return sorted(have & self.want)

    def _seal(self, i_run) -> None:
        """Hand over the ``done`` complete rows of the current chunk; take the next chunk."""
        if i_run is not None:
            self._copy_scalars(i_run)
        n = min(self.done, self.capacity - self.ep_rows)
        c = self.cur
        handed = False
        if n > 0:
            if not self.begun:
                fields = self._fields()  # an episode without obs (decimated, or not asked for) requires obs_sq
                self._send(
                    (
                        "begin",
                        {**self.spec, "fields": fields, "decimated": self.spec["decimated"] or "obs" not in fields},
                    )
                )
                self.begun = True
            if c == self.DROP:
                self._skip[0] += n
                self._skip[1] += 1
                self.dropped_chunks += 1
                self.dropped_frames += n
            else:
                arr = self.arrays[c]
                if self._dev is not None and self.grids:
                    for k in GRID_FIELDS:
                        self.views[c][k][:n].copy_(self._dev[k][:n])
                arr["policy_version"][:n] = self.version
                if self.guard is None:
                    arr["guard"][:n] = 0
                self._flush_skip()
                self._send(("data", c, n))
                handed = True
            self.ep_rows += n
            self.frames += n
        else:
            self._pump()
        if not handed and c != self.DROP:
            self.cur = c  # nothing handed over: keep it
        else:
            self.cur = self._take()
        self.j = self.done = 0
        self.sc_slot = 0
        self.t0 = _time_ns()
        if self.fm is not None:
            self._bind()


class Telemetry:
    """A run's telemetry: the store, the writer (a child process or a thread) and the control thread's tap.

    Parameters
    ----------
    run_dir : path
        The run directory (the store is ``run_dir/telemetry``; an existing one is appended to).
    cfg : po4ao.telemetry.config.TelemetryConfig
        ``chunk_frames``, ``flush_s``, ``ring_chunks``, ``keep_episodes``, ``max_gb``, ``decimate``,
        ``fields``, ``when_behind``, ``writer``.
    batch, n_act : int
        Systems and actuator grid side.
    meta : dict, optional
        Run constants for the index (``mask``, ``frame_s``, ``delay_frames``, ...).
    basis : array, optional
        ``(n_valid, m)`` modal basis saved once as ``basis.npy`` (``meta["basis"]``).
    nice : int
        Niceness of the writer (its process, or its thread on Linux).
    log : callable, optional
        ``log(message)``.
    clock : {"free", "lockstep"}
        The plant's clock (:func:`po4ao.loop.plant_clock`): with ``telemetry.when_behind =
        "auto"`` a lockstep plant (a simulator, which waits for the loop anyway) makes the tap
        wait for a free chunk instead of dropping one; a free-running plant (a bench) never waits.
    cores : sequence of int, optional
        Cores of the writer (the training cores of ``realtime.pin_cores``: never the control core).
    write_delay_s : float
        Tests only: the writer sleeps this long before each chunk (a slow disk).
    """

    def __init__(
        self,
        run_dir,
        cfg,
        batch: int,
        n_act: int,
        meta: dict | None = None,
        basis=None,
        nice: int = 10,
        log=None,
        clock: str = "free",
        cores=None,
        write_delay_s: float = 0.0,
    ):
        from .store import _zarr

        _zarr()  # no zarr: a clear error now, not a silent writer later
        self.cfg, self.run_dir = cfg, run_dir
        self.log = log or (lambda msg: None)
        wait = cfg.when_behind == "wait" or (cfg.when_behind == "auto" and clock == "lockstep")
        self.when_behind = "wait" if wait else "drop"
        store = TelemetryStore(run_dir, {**(meta or {}), "when_behind": self.when_behind, "writer": cfg.writer})
        if basis is not None:
            store.index["meta"]["basis"] = store.save_array("basis", basis)
            store.commit()
        self.root = store.root
        self.ring = Ring(cfg.chunk_frames, batch, n_act, cfg.ring_chunks, shared=cfg.writer == "process")
        args = (
            cfg.keep_episodes,
            cfg.max_gb,
            cfg.flush_s,
            int(nice),
            float(write_delay_s),
            tuple(cores) if cores else None,
        )
        if cfg.writer == "process":
            del store  # from now on only the writer process writes the index
            self.chan = ProcessChannel(run_dir, self.ring, *args)
        else:
            self.chan = ThreadChannel(store, self.ring, *args, self.log)
        self.tap = TelemetryTap(
            self.chan, self.ring, batch, n_act, cfg.flush_s, cfg.fields or None, wait_s=10.0 if wait else 0.0
        )
        self.closed = False
        self._stopped: dict = {}
        self._token = 0

    def begin_episode(
        self,
        episode: int,
        phase: str,
        frames: int,
        first_frame: int,
        policy_version: int = -1,
        guard=None,
        stream: str = "main",
    ) -> None:
        """Open an episode (``telemetry.decimate``: only every k-th keeps its grids)."""
        k = self.cfg.decimate
        self.tap.begin_episode(
            episode, phase, frames, first_frame, policy_version, guard, stream, decimated=k > 1 and episode % k != 0
        )

    def end_episode(self, complete: bool = True, **extra) -> None:
        self.tap.end_episode(complete, **extra)

    def resume_from(self, episode: int, stream: str = "main", wait: bool = True) -> None:
        """A resumed run re-runs ``stream`` from ``episode``: what a crash left of those is superseded.

        ``wait``: until the writer has done it (False: only handed over; the writer does it before
        any episode begun after this call, so a bench's loop need not wait for the disk).
        """
        self.tap._send(("supersede", int(episode), str(stream)))
        if wait:
            self.sync()

    def update_meta(self, **values) -> None:
        """Add run constants to the index's ``meta`` (one the store did not know when it opened: the scanned gain)."""
        self.tap._send(("meta", dict(values)))

    def _wait_reply(self, kind: str, timeout: float, token=None):
        deadline = time.monotonic() + timeout
        while (left := deadline - time.monotonic()) > 0:
            for i, m in enumerate(self.tap.replies):
                if m[0] == kind and (token is None or m[1] == token):
                    return self.tap.replies.pop(i)
            self.tap._pump()
            if not self.chan.alive() and not self.tap.outbox:
                m = self.chan.poll()
                if m is None:
                    return None
                self.tap._collect(m)
                continue
            m = self.chan.recv(min(left, 0.05))
            if m is not None:
                self.tap._collect(m)
        return None

    def sync(self, timeout: float = 30.0) -> bool:
        """Wait until the writer has written and committed everything handed over so far (not on the control path)."""
        if self.closed:
            return False
        self._token += 1
        self.tap._send(("sync", self._token))
        return self._wait_reply("synced", timeout, self._token) is not None

    def stats(self) -> dict:
        t = self.tap
        return {
            "telemetry_frames": t.frames,
            "telemetry_dropped_chunks": t.dropped_chunks,
            "telemetry_dropped_frames": t.dropped_frames,
            "telemetry_waits": t.waits,
            "telemetry_when_behind": self.when_behind,
            "telemetry_evicted": self._stopped.get("evicted"),
            "telemetry_error": self._stopped.get("error"),
        }

    def close(self, timeout: float = 60.0) -> dict:
        """End an open episode (as incomplete), write what is queued, stop the writer; returns :meth:`stats`.

        Interrupted itself (a second Ctrl-C), it lets a writer process finish on its own: the
        child writes what it was sent, sees its pipe close when this process exits, commits and
        exits.
        """
        if self.closed:
            return self.stats()
        self.closed = True
        try:
            self.tap.end_episode(complete=False)
            self.tap._flush_skip()
            self.tap._send(("stop",))
            m = self._wait_reply("stopped", timeout)
            if m is None:
                self.log(f"telemetry: the writer did not finish within {timeout:g} s; the last chunks may be missing")
            else:
                self._stopped = m[1]
                if m[1].get("error"):
                    self.log(f"telemetry: {m[1]['error']}")
                self.chan.join(10)
        finally:
            self.tap.views, self.tap.arrays, self.tap._o = [], [], None
            self.tap._a = self.tap._v = self.tap._t = self.tap._g = None
            self.ring.close(unlink=True)  # a child keeps its mapping until it exits
        return self.stats()

    def reader(self) -> TelemetryReader:
        return TelemetryReader(self.run_dir)

    def __enter__(self) -> Telemetry:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
