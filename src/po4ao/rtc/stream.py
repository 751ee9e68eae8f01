"""The stream interface shared by the ISIO and DAO ports, and the frame reader.

A *stream* is one shared-memory array with a frame counter (``cnt0``) and
semaphores posted by its writer on every update.  Both ports
(:class:`po4ao.rtc.isio.IsioStream`, :class:`po4ao.rtc.dao.DaoStream`, built on the
logic they share in :mod:`po4ao.rtc._mapped`) provide:

``name``, ``path``, ``shape``, ``dtype``
    Identity; ``shape`` is the numpy shape of one frame (row-major).
``cnt0``
    Frames written so far (monotonic for one writer).
``clock``, ``frame_time_ns()``, ``last_write_ns``
    The writers' time stamps (ISIO ``writetime`` in ``CLOCK_TAI``, DAO ``atime`` in
    ``CLOCK_REALTIME``): of the current frame, and of this object's last write.
``read(out=None) -> (array, cnt0)``
    A tear-free copy of the current frame and the counter it belongs to.
``write(array) -> cnt0``
    Write a frame, bump ``cnt0`` and post every semaphore.
``claim_semaphore(index=None) -> Semaphore``
    A semaphore for this reader (flushed).
``is_stale() -> bool``, ``reopen()``, ``close()``
    The file was replaced (the stream re-created by its writer); map the new one.

:class:`Stream` states this as a typing protocol; :func:`open_stream` opens a stream of
either port by name (``PORTS``), as the bench file's ``streams.port`` asks.

:class:`FrameReader` turns a stream into "the next frame": it waits on the claimed
semaphore with a timeout, drains posts that queued while the caller was busy, reads
the newest frame only, and counts the frames it skipped from the ``cnt0`` gap.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from .errors import StreamError, StreamMismatch, StreamNotFound, StreamTimeout, check_layout

__all__ = [
    "StreamError",
    "StreamNotFound",
    "StreamMismatch",
    "StreamTimeout",
    "Frame",
    "FrameReader",
    "ReaderStats",
    "check_layout",
    "Stream",
    "open_stream",
    "create_stream",
    "PORTS",
]

PORTS = ("isio", "dao")
"""Shared-memory stream formats: ImageStreamIO v2.00 (:mod:`po4ao.rtc.isio`) and DAO (:mod:`po4ao.rtc.dao`)."""


@runtime_checkable
class Stream(Protocol):
    """One shared-memory frame stream, the interface both ports implement.

    Built by the port's ``open(name, directory=None, shape=None, dtype=None)`` (raises
    :class:`StreamNotFound` naming the stream and the directory, :class:`StreamMismatch`
    with expected vs found) or ``create(name, shape, dtype, directory=None, ..., mode=None)``
    (``mode``: the file's permission bits, default the C library's: ISIO ``0o666``, DAO
    ``0o600``).
    """

    name: str
    path: str
    shape: tuple
    dtype: np.dtype
    clock: int
    """The ``time.clock_gettime`` clock of the writers' time stamps (ISIO ``CLOCK_TAI``, DAO ``CLOCK_REALTIME``)."""
    last_write_ns: int | None
    """Time stamp (ns, :attr:`clock`) this object stored with its last :meth:`write`."""

    @property
    def cnt0(self) -> int:
        """Frames written so far (monotonic for one writer)."""

    def frame_time_ns(self) -> int:
        """The writer's time stamp of the current frame (ns, :attr:`clock`): when it was written."""

    def read(self, out: np.ndarray | None = None) -> tuple[np.ndarray, int]:
        """A tear-free copy of the current frame and its ``cnt0``."""

    def write(self, frame) -> int:
        """Write a frame, bump ``cnt0``, post the readers' semaphores; returns the new ``cnt0``."""

    def claim_semaphore(self, index: int | None = None):
        """A flushed semaphore for one reader (``wait(timeout_s)`` with the GIL released, ``drain()``)."""

    def is_stale(self) -> bool:
        """The file at ``path`` is not the mapped stream any more."""

    def reopen(self, timeout_s: float = 2.0) -> None:
        """Map the stream now at ``path`` (same shape and dtype, else :class:`StreamMismatch`)."""

    def close(self) -> None:
        """Unmap (the stream itself stays)."""


def _port(port: str):
    if port == "isio":
        from .isio import IsioStream

        return IsioStream
    if port == "dao":
        from .dao import DaoStream

        return DaoStream
    raise ValueError(f"stream port {port!r}: expected one of {', '.join(PORTS)}")


def open_stream(port: str, name: str, directory: str | os.PathLike | None = None, shape=None, dtype=None):
    """Open stream ``name`` of ``port`` (``"isio"`` or ``"dao"``), checking ``shape``/``dtype`` if given.

    ``directory`` None: the port's default (ISIO: ``$MILK_SHM_DIR``, ``/milk/shm`` or ``/tmp``;
    DAO: ``/tmp``).
    """
    return _port(port).open(name, directory, shape=shape, dtype=dtype)


def create_stream(port: str, name: str, shape, dtype=np.float32, directory: str | os.PathLike | None = None, **kw):
    """Create (or replace) stream ``name`` of ``port``; ``kw`` go to the port's ``create``
    (``n_sem``, ``n_keywords``, ``mode``; DAO: ``fifo_size``, ``generation``)."""
    return _port(port).create(name, shape, dtype, directory, **kw)


@dataclass
class Frame:
    """One frame handed out by :class:`FrameReader`.

    Attributes
    ----------
    data : numpy.ndarray
        The frame (the reader's own buffer, overwritten by the next read: copy to keep).
    cnt0 : int
        The stream counter of this frame.
    dropped : int
        Frames written since the previous one handed out that were skipped.
    t_ready : float
        ``time.perf_counter()`` when the frame had been read.
    """

    data: np.ndarray
    cnt0: int
    dropped: int
    t_ready: float


@dataclass
class ReaderStats:
    """Counters of a :class:`FrameReader`.

    Attributes
    ----------
    frames : int
        Frames handed out.
    dropped : int
        Frames skipped (cnt0 gaps: the reader fell behind and took only the newest).
    out_of_order : int
        Frames whose cnt0 was not above the previous one (writer restarted or re-created).
    drained : int
        Stale semaphore posts taken without a new frame behind them.
    timeouts : int
        Waits that ran out.
    relinked : int
        Times the stream file was replaced and re-opened.
    stale : int
        Frames passed over by :meth:`FrameReader.skip_to`: written before the caller's
        command, so not a measurement of it (the caller was paused or behind).
    """

    frames: int = 0
    dropped: int = 0
    out_of_order: int = 0
    drained: int = 0
    timeouts: int = 0
    relinked: int = 0
    stale: int = 0


class FrameReader:
    """Hand out each new frame of a stream once, newest first.

    Parameters
    ----------
    stream : a stream of either port
        Opened stream; the reader claims a semaphore of it.
    semaphore : int, optional
        Preferred semaphore index (ISIO: the first free one by default).
    poll_s : float
        Longest single semaphore wait: between two, the reader checks whether the
        stream file was re-created and re-opens it (the writer posts on the new file).
    fresh : bool
        True: the frames written before the reader existed count as seen (the first
        :meth:`next` waits for a new one); False: the current frame, if any, is the
        first one handed out.
    spin_s : float
        Busy-poll ``cnt0`` this long before sleeping on the semaphore: saves the
        scheduler's wake-up latency at the price of a core (0: never spin).
    """

    def __init__(
        self, stream, semaphore: int | None = None, poll_s: float = 0.05, fresh: bool = True, spin_s: float = 0.0
    ):
        self.stream = stream
        self._sem_index = semaphore
        self.poll_s = float(poll_s)
        self._sem = stream.claim_semaphore(semaphore)
        self._buf = np.empty(stream.shape, stream.dtype)
        self.last_cnt0: int | None = stream.cnt0 if fresh else 0
        self.stats = ReaderStats()
        self.spin_s = float(spin_s)

    def skip_to(self, cnt0: int) -> int:
        """Pass over the frames up to ``cnt0`` not handed out yet (counted as ``stale``); returns how many.

        A controller calls it with the stream's ``cnt0`` read just before it wrote a
        command, so that the next :meth:`next` returns a frame written after the command,
        never one the bench published while the controller was paused or behind (which
        would add a frame of delay that depends on timing).  No effect after a relink
        or when ``cnt0`` is not ahead of the last frame handed out.
        """
        last = self.last_cnt0
        cnt0 = int(cnt0)
        if last is None or cnt0 <= last or cnt0 > self.stream.cnt0:  # re-created meanwhile: nothing to skip
            return 0
        self.stats.stale += cnt0 - last
        self.last_cnt0 = cnt0
        return cnt0 - last

    def latest(self, timeout_s: float | None, out: np.ndarray | None = None) -> Frame:
        """The current frame (waiting only if none was ever written), marked as seen.

        ``out``: where to copy it (the stream's frame shape; default the reader's buffer).
        """
        if self.stream.cnt0 == 0:
            return self.next(timeout_s, out)
        self._sem.drain()
        data, c = self.stream.read(self._buf if out is None else out)
        self.last_cnt0 = c
        self.stats.frames += 1
        return Frame(data, c, 0, time.perf_counter())

    def _relink(self) -> bool:
        if not self.stream.is_stale():
            return False
        self.stream.reopen()
        self._sem = self.stream.claim_semaphore(self._sem_index)
        self._buf = np.empty(self.stream.shape, self.stream.dtype)
        self.last_cnt0 = None
        self.stats.relinked += 1
        return True

    def next(self, timeout_s: float | None, out: np.ndarray | None = None) -> Frame:
        """Wait for a frame newer than the last one handed out.

        Posts left from frames already handed out are drained *before* the wait, so that
        nothing but the copy stands between a new frame and its return.

        Parameters
        ----------
        timeout_s : float or None
            Longest wait (s); None waits forever.
        out : numpy.ndarray, optional
            Where to copy the frame (the stream's frame shape and dtype; default the
            reader's own buffer).

        Raises
        ------
        StreamTimeout
            No new frame within ``timeout_s`` (names the stream and the wait).
        """
        st = self.stream
        t0 = time.perf_counter()
        deadline = None if timeout_s is None else t0 + timeout_s
        last = self.last_cnt0
        n = self._sem.drain()  # posts of frames already handed out (or of the newest, read below)
        if st.cnt0 == last:
            self.stats.drained += n
        if self.spin_s > 0 and last is not None:
            t_end = t0 + self.spin_s
            while st.cnt0 == last and time.perf_counter() < t_end:
                pass
        while True:
            c = st.cnt0
            if c != last and not (last is None and c == 0):  # None: after a relink, any written frame
                break
            left = self.poll_s if deadline is None else min(self.poll_s, deadline - time.perf_counter())
            if left <= 0:
                self.stats.timeouts += 1
                pid = getattr(st, "creator_pid", None)
                raise StreamTimeout(
                    f"stream {st.name!r} ({st.path}) went silent: no new frame for "
                    f"{time.perf_counter() - t0:.3g} s (last cnt0 {last}"
                    + (f", writer PID {pid})" if pid is not None else ")")
                )
            if not self._sem.wait(left):
                if self._relink():
                    last = None
                continue
            if st.cnt0 == last:  # a post left over from a frame already read
                self.stats.drained += 1
        data, c = st.read(self._buf if out is None else out)  # the newest frame; its post stays for the next drain
        dropped = 0
        if last is not None:
            if c <= last:
                self.stats.out_of_order += 1
            else:
                dropped = c - last - 1
        self.stats.dropped += dropped
        self.stats.frames += 1
        self.last_cnt0 = c
        return Frame(data, c, dropped, time.perf_counter())

    def close(self) -> None:
        """Forget the stream (the stream object itself is closed by its owner)."""
        self._sem = None
