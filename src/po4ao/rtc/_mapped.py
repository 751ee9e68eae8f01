"""What the ISIO and DAO ports share: one stream file mapped into this process.

Both formats keep the frame counter ``cnt0``, a ``write`` flag, time stamps and the frame
data in one file and wake their readers with POSIX semaphores; they differ in the header
layout, where the semaphores live and how readers claim them, the file's location and the
clock of the time stamps.  :class:`MappedStream` holds the logic that is the same:

- mapping the file and unmapping it (views first, so the mapping can close);
- creating a stream file under a temporary name, renamed into place when complete, with
  the C library's file mode (not narrowed by the umask), or rewriting an existing file of
  the same layout in place (DAO, as daoBase does);
- the tear-free copy (a sequence lock: ``write`` clear and ``cnt0`` unchanged around it)
  and the write protocol (set ``write``, copy, stamp, bump ``cnt0``, clear ``write``, post);
- the header words another process polls (``cnt0``, the time stamps, DAO's newest-slot
  index) are stored and loaded whole, through ctypes scalars over the mapping: never
  ``struct.pack_into``, which zeroes its destination before it writes the value (a C
  process polling ``cnt0`` would see 0 in between);
- handing a claimed semaphore to a reader; re-opening, closing and destroying; the keyword table.

A frame lives in a *slot*: ISIO has one, DAO's FIFO generation ``fifo_size`` of them,
each with its own metadata record (``write``, ``cnt0``, time stamp) ``_mdsz`` bytes after
the previous one.  A port sets the class attributes below, maps its header in
:meth:`MappedStream._attach` and implements :meth:`~MappedStream._stamp`, ``post``,
``claim_semaphore``, ``is_stale``, ``frame_time_ns``, ``header``, ``open`` and ``create``.
"""

from __future__ import annotations

import ctypes
import mmap
import os
import stat
import struct
import time

import numpy as np

from ._posix import Libc, Semaphore
from .errors import StreamError, StreamMismatch, StreamNotFound, check_layout

__all__ = ["MappedStream", "struct_dtype", "c_string", "COMMON_DATATYPES"]

_KEYWORD_TYPES = (b"L", b"D", b"S")

COMMON_DATATYPES: dict[int, np.dtype] = {
    code: np.dtype(t)
    for code, t in enumerate(("u1", "i1", "u2", "i2", "u4", "i4", "u8", "i8", "f4", "f8", "c8", "c16"), 1)
}
"""The ``_DATATYPE_*`` codes ISIO and DAO share (1 to 12: uint8 ... complex double) -> numpy dtype."""


def struct_dtype(fields: dict[str, tuple[int, str]], itemsize: int) -> np.dtype:
    """The numpy structured dtype of a C struct given as ``field -> (byte offset, numpy dtype)``."""
    return np.dtype(
        {
            "names": list(fields),
            "formats": [f for _, f in fields.values()],
            "offsets": [o for o, _ in fields.values()],
            "itemsize": itemsize,
        }
    )


def c_string(v, encoding: str) -> str:
    """A NUL-terminated ``char[]`` field as text."""
    return bytes(v).split(b"\0")[0].decode(encoding, "replace")


class MappedStream:
    """Base of :class:`~po4ao.rtc.isio.IsioStream` and :class:`~po4ao.rtc.dao.DaoStream`.

    Parameters
    ----------
    path : str
        The stream file.
    name : str
        Stream name (messages, ``repr``).
    owner : bool
        This object created the stream.
    """

    # set by each port ------------------------------------------------------------------
    _LABEL = "stream"
    """How messages name a stream of this port ("stream", "DAO stream")."""
    _FORMAT = ""
    """The format's name in messages ("ISIO", "DAO")."""
    _NOT_FOUND_HINT = ""
    """The end of the missing-file message: where the RTC's directory comes from."""
    _ENCODING = "ascii"
    """Text encoding of the header's and keywords' strings."""
    _DATATYPES: dict[int, np.dtype] = {}
    """Datatype code -> numpy dtype."""
    _MD_SIZE = 0
    """Bytes of the metadata (named when a file is too small)."""
    _MIN_FILE_SIZE = 0
    """Smaller files are rejected before they are mapped."""
    _OFF_CNT0 = _OFF_WRITE = 0
    """Offsets of ``cnt0`` (uint64) and ``write`` (uint8) in a slot's metadata record."""
    _VIEWS = ("_md", "data", "_slots", "_kw", "_sems", "_semlog", "_semvals", "_cnt0v")
    """Attributes holding views of the mapping or semaphores in it: dropped on unmap."""
    _FILE_MODE = 0o666
    """Permission bits of a new stream file (the C library's), unless ``create(mode=...)``."""
    _mdsz = 0
    """Bytes from one slot's metadata record to the next (one slot: unused)."""

    def __init__(self, path: str, name: str, owner: bool = False):
        self.path, self.name, self._owner = path, name, owner
        self.last_write_ns: int | None = None
        self._libc = Libc()
        self._mm = None
        self._claimed: list[int] = []
        self._map()

    # ------------------------------------------------------------------ mapping
    def _error(self, msg: str) -> StreamError:
        return StreamError(f"{self._LABEL} {self.name!r} ({self.path}): {msg}")

    def _map(self) -> None:
        """Map the file at ``path`` and let the port read its header (:meth:`_attach`)."""
        path = self.path
        try:
            fd = os.open(path, os.O_RDWR)
        except FileNotFoundError:
            d = os.path.dirname(path)
            hint = "" if os.path.isdir(d) else " (the directory does not exist)"
            raise StreamNotFound(
                f"{self._LABEL} {self.name!r} not found: no file {path} in directory {d}{hint}; "
                f"is the RTC running, and {self._NOT_FOUND_HINT}?"
            ) from None
        try:
            st = os.fstat(fd)
            if st.st_size < self._MIN_FILE_SIZE:
                raise self._error(
                    f"file of {st.st_size} bytes, too small for the {self._FORMAT} metadata ({self._MD_SIZE} bytes)"
                )
            self._mm = mmap.mmap(fd, st.st_size, mmap.MAP_SHARED, mmap.PROT_READ | mmap.PROT_WRITE)
        finally:
            os.close(fd)
        self._inode = st.st_ino
        try:
            self._attach(self._mm, st)
            # each slot's cnt0 as one aligned 8-byte word: a load or store never sees half of it
            self._cnt0v = [
                ctypes.c_uint64.from_buffer(self._mm, k * self._mdsz + self._OFF_CNT0) for k in range(len(self._slots))
            ]
        except BaseException:
            self._unmap()
            raise

    def _attach(self, mm: mmap.mmap, st: os.stat_result) -> None:
        """Check the header of the freshly mapped file and set the views (port-specific).

        Sets ``shape``, ``dtype``, ``n_sem``, ``layout``, ``data``, ``_slots`` (a list of
        each slot's frame view), ``_md``, ``_kw``, ``_sems``, ``_semlog``, ``_semvals``;
        raises :meth:`_error` for a file it does not support (the caller unmaps).
        """
        raise NotImplementedError

    def _unmap(self) -> None:
        for attr in self._VIEWS:
            if hasattr(self, attr):
                setattr(self, attr, None)
        mm = self._mm
        if mm is not None:
            self._mm = None
            try:
                mm.close()
            except BufferError:  # a caller still holds a view of .data: the mapping goes with it
                pass

    def _check(self) -> None:
        if self._mm is None:
            raise StreamError(f"{self._LABEL} {self.name!r} ({self.path}) is closed")

    # ---------------------------------------------------------------- builders
    @classmethod
    def _open_checked(cls, path: str, name: str, shape, dtype):
        """Map ``path``; a shape or datatype other than the expected one raises (and unmaps)."""
        s = cls(path, name)
        try:
            check_layout(s, shape, dtype)
        except StreamMismatch:
            s.close()
            raise
        return s

    @staticmethod
    def _frame_shape(shape: tuple) -> tuple:
        """The stored numpy shape of a frame asked for as ``shape`` (normalised to ints)."""
        return shape

    @classmethod
    def _new_frame(cls, name: str, shape, dtype) -> tuple[tuple, np.dtype, int]:
        """(shape, dtype, datatype code) of a stream to create, checked."""
        shape = cls._frame_shape(tuple(int(s) for s in np.atleast_1d(shape)))
        dt = np.dtype(dtype)
        codes = {v: k for k, v in cls._DATATYPES.items()}
        if dt not in codes:
            raise ValueError(
                f"{cls._LABEL} {name!r}: datatype {dt} has no {cls._FORMAT} code (supported: "
                f"{', '.join(str(d) for d in cls._DATATYPES.values())})"
            )
        if not 1 <= len(shape) <= 3 or min(shape) < 1:
            raise ValueError(f"{cls._LABEL} {name!r}: shape {shape} must have 1 to 3 positive axes")
        return shape, dt, codes[dt]

    @classmethod
    def _check_directory(cls, name: str, path: str) -> None:
        d = os.path.dirname(path)
        if not os.path.isdir(d):
            raise StreamNotFound(f"{cls._LABEL} {name!r}: directory {d} does not exist")

    @classmethod
    def _create_file(
        cls, name: str, path: str, nbytes: int, fill, mode: int | None = None, layout_of=None, write_flags=()
    ) -> None:
        """Write the stream file ``path`` of ``nbytes``: a new file, or the existing one rewritten in place.

        ``fill(buf, inode)`` writes the header into ``buf`` (a zeroed mapping or buffer of
        ``nbytes``; its views of ``buf`` must end with it).

        A new file is written under a temporary name and renamed to ``path``: the stream
        appears complete or not at all, and a stream re-created this way is a new inode
        (its readers see :meth:`is_stale` instead of a file truncated under them).  Its
        permission bits are ``mode`` (default :attr:`_FILE_MODE`), set with ``fchmod`` so that
        the umask cannot narrow them.

        ``layout_of(buf)``, given by a port whose C library re-creates a stream in the same
        file (daoBase), returns what fixes a file's layout (shape, datatype, slots ...).  An
        existing regular file at ``path`` of ``nbytes`` bytes and the same layout is then
        rewritten in place (see :meth:`_rewrite`): same inode, so that a process holding its
        mapping sees the new stream's frames; its mode is kept unless ``mode`` is given.
        ``write_flags``: the offsets of every slot's ``write`` flag.  Anything else (another
        size or layout) makes a new file.
        """
        if layout_of is not None and cls._rewrite(name, path, nbytes, fill, mode, layout_of, write_flags):
            return
        mode = cls._FILE_MODE if mode is None else int(mode)
        tmp = f"{path}.{os.getpid()}.creating"
        try:
            fd = os.open(tmp, os.O_RDWR | os.O_CREAT | os.O_EXCL | os.O_TRUNC, mode)
        except OSError as e:
            raise StreamError(f"{cls._LABEL} {name!r}: cannot create {tmp}: {e.strerror}") from e
        try:
            os.fchmod(fd, mode)  # the umask narrowed the mode given to open()
            os.ftruncate(fd, nbytes)
            ino = os.fstat(fd).st_ino
            with mmap.mmap(fd, nbytes, mmap.MAP_SHARED, mmap.PROT_READ | mmap.PROT_WRITE) as mm:
                fill(mm, ino)
                mm.flush()
            try:
                os.replace(tmp, path)
            except OSError as e:
                raise StreamError(f"{cls._LABEL} {name!r}: cannot replace {path}: {e.strerror}") from e
        except BaseException:
            os.close(fd)
            if os.path.exists(tmp):
                os.unlink(tmp)
            raise
        os.close(fd)

    @classmethod
    def _rewrite(cls, name: str, path: str, nbytes: int, fill, mode: int | None, layout_of, write_flags) -> bool:
        """Rewrite the stream file at ``path`` in place if it has ``nbytes`` and the layout being
        created; returns False (nothing touched) if not, or if there is no such file.

        Never truncated (a process touching a truncated mapping gets SIGBUS).  Every slot's
        ``write`` flag is set first, then only the 8-byte words that differ from the new
        stream's are stored, each whole and in file order (so that a field such as DAO's
        newest-slot index goes from its old value to its new one, never through another),
        then the flags are cleared: a reader checking the flags never takes a frame of the
        half-rewritten file.
        """
        try:
            fd = os.open(path, os.O_RDWR)
        except FileNotFoundError:
            return False
        except OSError as e:
            raise StreamError(f"{cls._LABEL} {name!r}: cannot open {path} to re-create it: {e.strerror}") from e
        try:
            st = os.fstat(fd)
            if not stat.S_ISREG(st.st_mode) or st.st_size != nbytes:
                return False
            new = bytearray(nbytes)
            fill(new, st.st_ino)
            with mmap.mmap(fd, nbytes, mmap.MAP_SHARED, mmap.PROT_READ | mmap.PROT_WRITE) as mm:
                try:
                    if layout_of(mm) != layout_of(new):
                        return False
                except (ValueError, IndexError, struct.error):
                    return False
                flags = [int(o) for o in write_flags]
                for o in flags:
                    mm[o] = 1
                    new[o] = 1  # the words holding a flag are stored with it still set
                n8 = nbytes // 8
                old64 = np.frombuffer(mm, np.uint64, n8)
                new64 = np.frombuffer(new, np.uint64, n8)
                diff = old64 != new64
                old64[diff] = new64[diff]  # aligned 8-byte copies, ascending
                del old64, new64, diff
                if nbytes % 8:
                    mm[n8 * 8 :] = new[n8 * 8 :]
                for o in flags:
                    mm[o] = 0
                mm.flush()
            if mode is not None:
                try:
                    os.fchmod(fd, int(mode))
                except OSError as e:
                    raise StreamError(
                        f"{cls._LABEL} {name!r}: rewritten in place, but cannot set the mode of "
                        f"{path} to {int(mode):o}: {e.strerror}"
                    ) from e
        finally:
            os.close(fd)
        return True

    # ---------------------------------------------------------------- metadata
    def _newest(self) -> tuple[int, int]:
        """(slot, cnt0) of the newest complete frame; a port with several slots overrides it."""
        return 0, self._cnt0v[0].value

    @property
    def cnt0(self) -> int:
        """Frames written (``cnt0`` of the newest frame)."""
        return self._cnt0v[0].value  # one slot (a FIFO port overrides it)

    @property
    def writing(self) -> bool:
        """``write`` of the newest frame: a writer is in the middle of a frame."""
        i = self._newest()[0]
        return bool(self._mm[i * self._mdsz + self._OFF_WRITE])

    def _header_fields(self, names, raw=()) -> dict:
        """Fields ``names`` of the (first) metadata record as plain Python values; ``raw``: kept as bytes."""
        self._check()
        out = {}
        for k in names:
            v = self._md[k]
            if v.dtype.kind == "S":
                out[k] = bytes(v) if k in raw else c_string(v, self._ENCODING)
            elif v.ndim:
                out[k] = [int(x) for x in v]
            elif v.dtype.kind == "f":
                out[k] = float(v)
            else:
                out[k] = int(v)
        return out

    def keywords(self) -> dict:
        """Keywords ``name -> (value, comment)``; types L (int), D (float), S (str); other slots (N: free) skipped."""
        enc, out = self._ENCODING, {}
        for kw in self._kw:
            t = bytes(kw["type"])
            if t not in _KEYWORD_TYPES:
                continue
            raw = np.frombuffer(bytes(kw["value"]).ljust(16, b"\0"), np.uint8)
            val = (
                int(raw[:8].view(np.int64)[0])
                if t == b"L"
                else float(raw[:8].view(np.float64)[0])
                if t == b"D"
                else raw.tobytes().split(b"\0")[0].decode(enc, "replace")
            )
            out[c_string(kw["name"], enc)] = (val, c_string(kw["comment"], enc))
        return out

    # --------------------------------------------------------------- frames
    def read(self, out: np.ndarray | None = None, retries: int = 10000) -> tuple[np.ndarray, int]:
        """A tear-free copy of the newest frame.

        The copy is retried while the frame's ``write`` flag is set or its ``cnt0`` changed
        during it (see :mod:`po4ao.rtc.dao` for the one window a daoBase writer leaves).

        Parameters
        ----------
        out : numpy.ndarray, optional
            Destination of the frame's shape and dtype (default: a new array).
        retries : int
            Attempts before giving up.

        Returns
        -------
        (numpy.ndarray, int)
            The frame and the ``cnt0`` it belongs to.

        Raises
        ------
        StreamError
            The writer kept the frame busy for all ``retries`` attempts: its ``write`` flag
            stayed set (the message says the writer died or stopped mid-write, and names
            its PID where the port records it) or the frame changed during every copy.
        """
        self._check()
        if out is None:
            out = np.empty(self.shape, self.dtype)
        mm, slots, cnt0v = self._mm, self._slots, self._cnt0v
        i, cv, ow = 0, cnt0v[0], self._OFF_WRITE
        # one slot, the common case, has fixed offsets: no call per attempt on a reader's critical path
        newest = None if len(slots) == 1 else self._newest
        t0 = time.monotonic()
        for k in range(retries):
            if newest is None:
                c = cv.value
            else:
                i, c = newest()
                cv, ow = cnt0v[i], i * self._mdsz + self._OFF_WRITE
            if mm[ow]:
                if k > 100:
                    time.sleep(0)
                continue
            np.copyto(out, slots[i])
            if not mm[ow] and cv.value == c:
                return out, c
        ms = (time.monotonic() - t0) * 1e3
        if mm[ow]:  # a live writer holds the flag for the copy of one frame (µs): this one died or hangs
            raise self._error(
                f"no complete frame: the write flag stayed set for {retries} reads ({ms:.3g} ms); its "
                f"writer died or stopped in the middle of a frame{self._writer_hint()}, so the frame "
                "in the file is incomplete (the writer's next complete write clears the flag)"
            )
        raise self._error(
            f"no consistent frame after {retries} reads ({ms:.3g} ms): the frame changed during "
            "every copy (a writer faster than this reader's copy)"
        )

    def _writer_hint(self) -> str:
        """``" (PID n, not running)"``: the last writer, where the port records it (ISIO ``semWritePID``)."""
        pids = getattr(self, "_write_pid", None)  # ISIO's view of semWritePID; DAO records no writer
        if pids is None:
            return ""
        live, dead = [], []
        for pid in sorted({int(x) for x in pids} - {0, -1}):
            try:
                os.kill(pid, 0)
                live.append(pid)
            except ProcessLookupError:
                dead.append(pid)
            except PermissionError:  # another user's process: alive
                live.append(pid)
        parts = [f"PID {pid}, not running" for pid in dead] + [f"PID {pid}, running" for pid in live]
        return f" (last writer {'; '.join(parts)})" if parts else ""

    def _next_slot(self) -> tuple[int, int]:
        """(slot to write, slot of the newest frame); only called with several slots."""
        raise NotImplementedError

    def _published(self, slot: int) -> None:
        """The frame in ``slot`` is complete (the FIFO's newest-slot index moves); only called with several slots."""
        raise NotImplementedError

    def _stamp(self, slot: int, atime: float | None) -> int:
        """Store the time stamps of the frame in ``slot`` (whole words, as the C library's plain
        stores); returns the one kept as :attr:`last_write_ns` (ns, :attr:`clock`)."""
        raise NotImplementedError

    def write(self, frame, atime: float | None = None) -> int:
        """Write one frame and notify readers.

        ``write`` is set, the frame copied, the time stamps stored, ``cnt0`` bumped, then
        ``write`` cleared and every semaphore posted (:meth:`post`): a reader that sees
        ``write`` clear and the same ``cnt0`` around its copy has a whole frame.  Each
        header word is one plain store of its new value (as the C library's assignments):
        another process polling ``cnt0`` or a time stamp sees the old value or the new one,
        never 0 or a mix.

        Parameters
        ----------
        frame : array-like
            Values of the frame's shape (cast to the stream's dtype).
        atime : float, optional
            Acquisition time (s, :attr:`clock`) to store; default: the write time.

        Returns
        -------
        int
            The new ``cnt0``.
        """
        mm = self._mm
        if mm is None:
            self._check()
        cnt0v = self._cnt0v
        if len(cnt0v) == 1:  # fixed offsets, as in read()
            i, single = 0, True
            cv = cv_last = cnt0v[0]
            ow = self._OFF_WRITE
        else:
            i, last = self._next_slot()
            single = False
            cv, cv_last = cnt0v[i], cnt0v[last]
            ow = i * self._mdsz + self._OFF_WRITE
        mm[ow] = 1
        np.copyto(self._slots[i], frame, casting="same_kind")
        self.last_write_ns = self._stamp(i, atime)
        c = cv_last.value + 1
        cv.value = c
        mm[ow] = 0
        if not single:
            self._published(i)
        self.post()
        return c

    def post(self) -> None:
        """Post the readers' semaphores (port-specific)."""
        raise NotImplementedError

    # --------------------------------------------------------------- semaphores
    def _claim(self, index: int) -> Semaphore:
        """Hand semaphore ``index`` to a reader, flushed of the posts queued before it."""
        self._claimed.append(index)
        sem = self._sems[index]
        sem.drain()
        return sem

    def semaphore(self, index: int) -> Semaphore:
        """Semaphore ``index`` (no claim)."""
        return self._sems[index]

    def _release_claims(self) -> None:
        self._claimed = []

    # --------------------------------------------------------------- lifecycle
    def reopen(self, timeout_s: float = 2.0) -> None:
        """Map the stream now at ``path`` (after :meth:`is_stale`); waits up to ``timeout_s`` for it to appear.

        Raises
        ------
        StreamMismatch
            The new stream has another shape or datatype.
        """
        shape, dtype = self.shape, self.dtype
        self._release_claims()
        self._unmap()
        t0 = time.monotonic()
        while True:
            try:
                self._map()
                break
            except StreamError:
                if time.monotonic() - t0 > timeout_s:
                    raise
                time.sleep(0.01)
        check_layout(self, shape, dtype)

    def close(self) -> None:
        """Release the claimed semaphores and unmap (the file stays, and DAO's named semaphores)."""
        if getattr(self, "_mm", None) is None:
            return
        self._release_claims()
        self._unmap()

    def _unlinked(self, path: str) -> None:
        """The stream file was removed by :meth:`destroy` (a port removes what else it owns)."""

    def destroy(self) -> None:
        """Close and remove the file if it is still the stream this object mapped (:meth:`is_stale`
        false), with what the port made alongside it (DAO: the named semaphores)."""
        path = self.path
        mine = getattr(self, "_inode", None) is not None and not self.is_stale()  # not a stream re-created since
        self.close()
        if mine:
            try:
                os.unlink(path)
                self._unlinked(path)
            except FileNotFoundError:
                pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def __del__(self):  # a plant dropped without close() (a gain scan builds several) frees its semaphores
        try:
            self.close()
        except Exception:
            pass

    def _repr_extra(self) -> str:
        return ""

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}({self.name!r}, shape={self.shape}, dtype={self.dtype}, "
            f"path={self.path!r}{self._repr_extra()})"
        )
