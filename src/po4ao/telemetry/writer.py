"""The writer half of the telemetry recorder: the ring of chunks, the channels, the writer.

:class:`Ring` holds preallocated chunks (in shared memory for a writer process); the tap
(:mod:`po4ao.telemetry.tap`) fills one and hands its index over a channel
(:class:`ThreadChannel` or :class:`ProcessChannel`: two one-way pipes); :func:`serve` around
:class:`WriterCore` writes chunks into the store, commits the index at most every ``flush_s``,
evicts old episodes beyond the disk bound and hands the chunks back.  The process writer is
started with ``python -c`` (:func:`writer_main`: numpy and zarr, never torch), at a lower
priority and off the control core.
"""

from __future__ import annotations

import os
import queue
import select
import signal
import sys
import threading
import time

import numpy as np

from .store import FIELDS, LATENCY_STAGES, TelemetryStore

__all__ = [
    "GRID_FIELDS",
    "METRIC_FIELDS",
    "Ring",
    "WriterCore",
    "ThreadChannel",
    "ProcessChannel",
    "serve",
    "writer_main",
    "reap",
    "chunk_layout",
    "pin_writer",
]


GRID_FIELDS = ("obs", "action", "command")
METRIC_FIELDS = ("residual_rms_nm", "open_loop_rms_nm", "strehl")


def chunk_layout(C: int, batch: int, n_act: int) -> tuple[list, int]:
    """``[(field, shape, dtype, offset)]`` of one chunk and its size in bytes (8-byte aligned fields)."""
    tails = {"frame": (), "system": (batch,), "grid": (batch, n_act, n_act), "stages": (len(LATENCY_STAGES),)}
    out, off = [], 0
    for name, (kind, dtype) in FIELDS.items():
        shape = (C, *tails[kind])
        out.append((name, shape, dtype, off))
        off += -(-int(np.prod(shape)) * np.dtype(dtype).itemsize // 8) * 8
    return out, off


class Ring:
    """``count`` chunks of ``C`` frames in one buffer (shared memory for a writer process).

    ``chunks[i]`` is ``{field: numpy array (C, ...)}`` over the buffer; the same layout in
    both processes, so a chunk travels as its index.
    """

    def __init__(self, C: int, batch: int, n_act: int, count: int, shared: bool = False, name: str | None = None):
        self.args = (C, batch, n_act, count)
        layout, size = chunk_layout(C, batch, n_act)
        self.shm = None
        if shared or name is not None:
            from multiprocessing import shared_memory

            self.shm = shared_memory.SharedMemory(name=name, create=name is None, size=max(1, size * count))
            buf = self.shm.buf
        else:
            buf = bytearray(max(1, size * count))
        self.name = self.shm.name if self.shm is not None else None
        self.chunks = [
            {f: np.ndarray(shape, dtype, buffer=buf, offset=i * size + off) for f, shape, dtype, off in layout}
            for i in range(count)
        ]

    def close(self, unlink: bool = False) -> None:
        if self.shm is not None:
            self.chunks = []
            try:
                self.shm.close()
            except (OSError, BufferError):  # views still alive somewhere: the mapping goes with them
                pass
            if unlink:
                try:
                    self.shm.unlink()
                except OSError:
                    pass


class WriterCore:
    """The writer's work: messages -> :class:`TelemetryStore`, with the disk bound (one writer: this).

    Messages (tuples): ``("begin", spec)``, ``("data", chunk_index, n)``, ``("skip", n, chunks)``,
    ``("close", complete, extra)``, ``("supersede", episode, stream)``, ``("meta", dict)``, ``("sync", token)``,
    ``("stop",)``.
    Replies through ``reply``: ``("free", chunk_index)``, ``("synced", token)``, ``("stopped", stats)``.
    """

    def __init__(
        self,
        store: TelemetryStore,
        ring: Ring,
        reply,
        keep_episodes: int = 0,
        max_gb: float = 0.0,
        log=None,
        delay_s: float = 0.0,
    ):
        self.store, self.ring, self._reply = store, ring, reply
        self.keep, self.max_bytes = int(keep_episodes), float(max_gb) * 1e9
        self.log = log or (lambda msg: None)
        self.delay_s = float(delay_s)  # tests: a writer slower than the loop
        self.w = None  # the episode being written
        self.error: str | None = None
        self.evicted = 0

    def reply(self, msg) -> None:
        """Answer the control side; if it is gone (a second Ctrl-C), go on writing what it sent."""
        try:
            self._reply(msg)
        except (OSError, EOFError, ValueError):
            pass

    def handle(self, msg) -> bool:
        """Do one message; True after ``stop``."""
        kind = msg[0]
        try:
            if kind == "data":
                _, i, n = msg
                try:
                    if self.w is not None and self.error is None:
                        if self.delay_s:
                            time.sleep(self.delay_s)
                        chunk = self.ring.chunks[i]
                        self.w.write({k: chunk[k][:n] for k in self.w.arrays}, commit=False)
                finally:
                    self.reply(("free", i))  # always back to the ring, whatever happened
            elif self.error is not None:
                pass
            elif kind == "skip":
                if self.w is not None:
                    e = self.w.entry
                    e["frames"] = min(e["capacity"], e["frames"] + msg[1])  # the rows keep their fill values
                    e["dropped_frames"] = e.get("dropped_frames", 0) + msg[1]
                    e["dropped_chunks"] = e.get("dropped_chunks", 0) + msg[2]
                    self.store.index["dropped_chunks"] = self.store.index.get("dropped_chunks", 0) + msg[2]
            elif kind == "begin":
                self.w = self.store.begin_episode(**msg[1])
                self._bound()
            elif kind == "close":
                if self.w is not None:
                    self.w.close(complete=msg[1], **msg[2])
                    self.w.entry["bytes"] = self.store.group_bytes(self.w.entry["group"])
                    self.w = None
                    self._bound()
                    self.store.commit()
            elif kind == "supersede":
                self.store.supersede_from(msg[1], msg[2] if len(msg) > 2 else "main")
            elif kind == "meta":  # a run constant known only once the store was open (the scanned gain)
                self.store.index["meta"].update(msg[1])
                self.store.commit()
        except Exception as e:  # noqa: BLE001 - telemetry must never stop the run
            self.error = f"{type(e).__name__}: {e}"
            self.w = None
            self.log(f"telemetry: writing {self.store.root} failed ({self.error}); no more telemetry this run")
        if kind == "sync":
            self.commit()
            self.reply(("synced", msg[1]))
        elif kind == "stop":
            self.commit()
            self.reply(("stopped", {"evicted": self.evicted, "error": self.error}))
            return True
        return False

    def commit(self) -> None:
        if self.error is None:
            try:
                self.store.commit()
            except Exception as e:  # noqa: BLE001
                self.error = f"{type(e).__name__}: {e}"
                self.log(f"telemetry: committing {self.store.index_path} failed ({self.error})")

    def _bound(self) -> None:
        """Evict the oldest episodes beyond ``keep_episodes`` or ``max_gb``, never the one being written (or the newest)."""
        st = self.store
        current = self.w.entry["group"] if self.w is not None else None
        eps = st.index["episodes"]
        keep = {current, eps[-1]["group"] if eps else None}

        def oldest():
            for e in eps:
                if e["group"] not in keep:
                    return e
            return None

        if self.keep > 0:  # per stream: the bridges between episodes do not halve the main episodes kept
            for stream in sorted({e.get("stream", "main") for e in eps}):
                mine = [e for e in eps if e.get("stream", "main") == stream]
                for e in [e for e in mine if e["group"] not in keep][: max(0, len(mine) - self.keep)]:
                    st.evict(e["group"])
                    self.evicted += 1
        if self.max_bytes > 0:

            def total():
                return sum(e.get("bytes", 0) for e in eps if e["group"] != current) + (
                    st.group_bytes(current) if current else 0
                )

            while total() > self.max_bytes and (e := oldest()) is not None:
                st.evict(e["group"])
                self.evicted += 1


def serve(core: WriterCore, get, flush_s: float) -> None:
    """The writer's loop: ``get(timeout)`` -> message or None (timeout; EOFError: the control side is gone)."""
    pending, last = False, time.monotonic()
    while True:
        try:
            msg = get(flush_s if pending else None)
        except EOFError:  # the run's process went away: keep what was written
            core.commit()
            return
        if msg is not None:
            if core.handle(msg):
                return
            pending = pending or msg[0] in ("data", "skip")
        if pending and (msg is None or time.monotonic() - last >= flush_s):
            core.commit()
            pending, last = False, time.monotonic()


def pin_writer(cores) -> None:
    """The calling thread (a process's main thread: the process) on ``cores`` (off the control core)."""
    if cores and hasattr(os, "sched_setaffinity"):
        try:
            os.sched_setaffinity(0, set(cores))
        except OSError:
            pass


def writer_main(argv=None) -> None:
    """The writer process's entry: ``python -c '...; writer_main()' JSON`` (imports numpy and zarr, never torch)."""
    import json
    from multiprocessing.connection import Connection

    a = json.loads((argv or sys.argv)[1])
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C reaches the process group: the run stops us
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    if a["nice"] > 0 and hasattr(os, "nice"):
        try:
            os.nice(a["nice"])
        except OSError:
            pass
    pin_writer(a.get("cores"))
    conn_in, conn_out = Connection(a["fd_in"], writable=False), Connection(a["fd_out"], readable=False)
    ring = Ring(*a["ring"], name=a["shm"])
    try:  # this process's resource tracker must not unlink the run's segment when we exit
        from multiprocessing import resource_tracker

        resource_tracker.unregister(ring.shm._name, "shared_memory")
    except Exception:  # noqa: BLE001 - only a warning at exit otherwise
        pass
    store = TelemetryStore(a["run_dir"])
    core = WriterCore(
        store,
        ring,
        conn_out.send,
        a["keep"],
        a["max_gb"],
        lambda m: print(m, file=sys.stderr, flush=True),
        a["delay_s"],
    )

    def get(timeout):
        if timeout is not None and not conn_in.poll(timeout):
            return None
        return conn_in.recv()

    try:
        serve(core, get, a["flush_s"])
    finally:
        ring.close()


class ThreadChannel:
    """The writer in a daemon thread of this process (``telemetry.writer = "thread"``)."""

    def __init__(self, store, ring, keep, max_gb, flush_s, nice, delay_s, cores, log):
        self.q: queue.SimpleQueue = queue.SimpleQueue()
        self.back: queue.SimpleQueue = queue.SimpleQueue()
        self.core = WriterCore(store, ring, self.back.put, keep, max_gb, log, delay_s)
        self.nice = nice

        def get(timeout):
            try:
                return self.q.get(timeout=timeout)
            except queue.Empty:
                return None

        def run():
            if nice > 0 and hasattr(os, "setpriority"):
                try:  # Linux: this thread only; the control thread keeps its priority
                    tid = threading.get_native_id()
                    os.setpriority(os.PRIO_PROCESS, tid, min(19, os.getpriority(os.PRIO_PROCESS, tid) + nice))
                except OSError:
                    pass
            pin_writer(cores)
            serve(self.core, get, flush_s)

        self.thread = threading.Thread(target=run, name="po4ao-telemetry", daemon=True)
        self.thread.start()

    def try_send(self, msg) -> bool:
        self.q.put(msg)
        return True

    def poll(self):
        try:
            return self.back.get_nowait()
        except queue.Empty:
            return None

    def recv(self, timeout):
        try:
            return self.back.get(timeout=timeout)
        except queue.Empty:
            return None

    def alive(self) -> bool:
        return self.thread.is_alive()

    def join(self, timeout) -> None:
        self.thread.join(timeout)


class ProcessChannel:
    """The writer in a child process (``telemetry.writer = "process"``): two pipes, the ring in shared memory.

    The child is started as ``python -c`` (not :mod:`multiprocessing`'s spawn, which would
    import the user's main script again: ``po4ao.run(plant)`` from a script without a
    ``__main__`` guard must work).  It exits when told to, or when its pipe closes (this
    process died).
    """

    def __init__(self, run_dir, ring, keep, max_gb, flush_s, nice, delay_s, cores):
        import json
        import subprocess
        import weakref
        from multiprocessing.connection import Connection
        from pathlib import Path

        r_in, w_in = os.pipe()
        r_out, w_out = os.pipe()
        args = {
            "run_dir": str(run_dir),
            "ring": list(ring.args),
            "shm": ring.name,
            "keep": keep,
            "max_gb": max_gb,
            "flush_s": flush_s,
            "nice": nice,
            "delay_s": delay_s,
            "fd_in": r_in,
            "fd_out": w_out,
            "cores": list(cores) if cores else None,
        }
        env = dict(os.environ)
        root = str(Path(__file__).resolve().parents[2])  # where this po4ao is imported from
        env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
        self.proc = subprocess.Popen(
            [sys.executable, "-c", "from po4ao.telemetry.writer import writer_main; writer_main()", json.dumps(args)],
            pass_fds=(r_in, w_out),
            env=env,
            stdin=subprocess.DEVNULL,
        )
        os.close(r_in)
        os.close(w_out)
        self.w_in, self.r_out = Connection(w_in, readable=False), Connection(r_out, writable=False)
        self._fd = w_in
        # a Telemetry never closed (an embedding program's bug): the child still goes away with us
        self._finalizer = weakref.finalize(self, reap, self.proc, self.w_in, self.r_out)

    def try_send(self, msg) -> bool:
        """Send if the pipe takes it now (a message < PIPE_BUF bytes is written whole or not at all)."""
        if not select.select([], [self._fd], [], 0)[1]:
            return False
        try:
            self.w_in.send(msg)
        except OSError:  # the writer is gone: the message is lost, not the run
            return True
        return True

    def poll(self):
        try:
            return self.r_out.recv() if self.r_out.poll(0) else None
        except (EOFError, OSError):
            return None

    def recv(self, timeout):
        try:
            return self.r_out.recv() if self.r_out.poll(timeout) else None
        except (EOFError, OSError):
            return None

    def alive(self) -> bool:
        return self.proc.poll() is None

    def join(self, timeout) -> None:
        self._finalizer.detach()
        reap(self.proc, self.w_in, self.r_out, timeout)


def reap(proc, w_in, r_out, timeout: float = 5.0) -> None:
    for c in (w_in, r_out):
        try:
            c.close()
        except OSError:
            pass
    try:
        proc.wait(timeout)
    except Exception:  # noqa: BLE001 - subprocess.TimeoutExpired
        proc.kill()
        proc.wait(5)
