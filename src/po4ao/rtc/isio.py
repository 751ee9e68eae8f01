"""A pure-Python ImageStreamIO (ISIO) v2.00 stream client: numpy + mmap + ctypes.

Byte-compatible with milk-org/ImageStreamIO v2.00 (``IMAGESTRUCT_VERSION "2.00"``)
built for x86_64 Linux without ``DAO_COMPAT``; written from its header layout and
its documented behaviour, not from its code.

File ``<dir>/<name>.im.shm`` (``<dir>``: ``$MILK_SHM_DIR`` if it is a directory, else
``/milk/shm`` if it exists, else ``/tmp``; :func:`shm_dir`), every block rounded up
to 8 bytes, in this order:

====================  ==========================================  ================
block                 contents                                    size (bytes)
====================  ==========================================  ================
metadata              ``IMAGE_METADATA`` (:data:`MD_FIELDS`)      384
data                  ``nelement`` values of ``datatype``          nelement * size
keywords              ``NBkw`` x ``IMAGE_KEYWORD``                 128 each
semaphores            ``sem`` x ``sem_t`` (unnamed, pshared)       32 each
semlog                one ``sem_t``                               32
semReadPID            ``sem`` x ``pid_t``                          4 each
semWritePID           ``sem`` x ``pid_t``                          4 each
semctrl, semstatus    ``sem`` x ``uint32`` each                    4 each
proctrace             ``NBproctrace`` x ``STREAM_PROC_TRACE``      64 each
(circular buffers)    only for CBsize > 0 / temporal cubes        (not supported)
====================  ==========================================  ================

Protocol.  A writer sets ``write = 1``, writes the data, then (``UpdateIm``) stamps
``writetime``/``atime`` (``CLOCK_TAI``), increments ``cnt0``, clears ``write`` and
posts each semaphore whose value is below 10 (``SEMAPHORE_MAXVAL``), recording its
PID in ``semWritePID``, then ``semlog`` likewise.  A reader claims one semaphore
(its PID in ``semReadPID``; a slot is free if its PID is 0, -1 or dead), flushes it
and waits on it; a copy is tear-free when ``write`` was 0 and ``cnt0`` unchanged
around it.  Data of a 2-D image ``size = (nx, ny)`` is row-major ``[y, x]``: numpy
shape ``(size[1], size[0])``.
"""

from __future__ import annotations

import ctypes
import mmap
import os
import platform
import struct
import time

import numpy as np

from ._posix import SEM_T_SIZE, Libc, Semaphore
from .stream import StreamError, StreamMismatch, StreamNotFound, check_layout

__all__ = ["IsioStream", "shm_dir", "stream_path", "MD_FIELDS", "MD_SIZE", "KW_SIZE", "DATATYPES", "VERSION",
           "layout"]

VERSION = "2.00"
DEFAULT_DIR = "/milk/shm"
MD_SIZE = 384
KW_SIZE = 128
PROCTRACE_SIZE = 64
NB_SEM = 10
NB_PROCTRACE = 10
SEM_MAXVAL = 10
MATH_DATA = 0x0002

MD_FIELDS: dict[str, tuple[int, str]] = {
    "version": (0, "S32"), "name": (32, "S80"), "naxis": (112, "u1"), "size": (116, "3u4"),
    "nelement": (128, "u8"), "datatype": (136, "u1"), "imagetype": (144, "u8"),
    "creationtime": (152, "2i8"), "lastaccesstime": (168, "2i8"), "atime": (184, "2i8"),
    "writetime": (200, "2i8"), "creatorPID": (216, "i4"), "ownerPID": (220, "i4"), "shared": (224, "u1"),
    "inode": (232, "u8"), "location": (240, "i1"), "status": (241, "u1"), "flag": (248, "u8"),
    "logflag": (256, "u1"), "sem": (258, "u2"), "NBproctrace": (260, "u2"), "cnt0": (264, "u8"),
    "cnt1": (272, "u8"), "cnt2": (280, "u8"), "write": (288, "u1"), "NBkw": (290, "u2"), "CBsize": (292, "u4"),
    "CBindex": (296, "u4"), "CBcycle": (304, "u8"), "imdatamemsize": (312, "u8"), "cudaMemHandle": (320, "S64"),
}
"""``IMAGE_METADATA`` field -> (byte offset, numpy dtype), x86_64 (``timespec`` = two int64)."""

KW_FIELDS: dict[str, tuple[int, str]] = {"name": (0, "S16"), "type": (16, "S1"), "value": (24, "S16"),
                                         "cnt": (40, "u8"), "comment": (48, "S80")}
"""``IMAGE_KEYWORD`` field -> (byte offset, numpy dtype); ``value`` is a union (int64, double, char[16])."""

DATATYPES: dict[int, np.dtype] = {1: np.dtype("u1"), 2: np.dtype("i1"), 3: np.dtype("u2"), 4: np.dtype("i2"),
                                  5: np.dtype("u4"), 6: np.dtype("i4"), 7: np.dtype("u8"), 8: np.dtype("i8"),
                                  9: np.dtype("f4"), 10: np.dtype("f8"), 11: np.dtype("c8"), 12: np.dtype("c16"),
                                  13: np.dtype("f2")}
"""ISIO ``_DATATYPE_*`` code -> numpy dtype."""

_OFF_ATIME, _OFF_CNT0, _OFF_WRITE = MD_FIELDS["atime"][0], MD_FIELDS["cnt0"][0], MD_FIELDS["write"][0]
_FAST_SEMVALUE = platform.system() == "Linux" and platform.machine() in ("x86_64", "aarch64") \
    and platform.libc_ver()[0] == "glibc"

_MD_DTYPE = np.dtype({"names": list(MD_FIELDS), "formats": [f for _, f in MD_FIELDS.values()],
                      "offsets": [o for o, _ in MD_FIELDS.values()], "itemsize": MD_SIZE})
_KW_DTYPE = np.dtype({"names": list(KW_FIELDS), "formats": [f for _, f in KW_FIELDS.values()],
                      "offsets": [o for o, _ in KW_FIELDS.values()], "itemsize": KW_SIZE})


def _r8(n: int) -> int:
    return (int(n) + 7) & ~7


def shm_dir(directory: str | os.PathLike | None = None) -> str:
    """The stream directory, chosen like ImageStreamIO: ``directory`` if given, else
    ``$MILK_SHM_DIR`` if it is a directory, else ``/milk/shm`` if it exists, else ``/tmp``."""
    if directory is not None:
        return os.fspath(directory)
    env = os.environ.get("MILK_SHM_DIR")
    if env and os.path.isdir(env):
        return env
    return DEFAULT_DIR if os.path.isdir(DEFAULT_DIR) else "/tmp"


def stream_path(name: str, directory: str | os.PathLike | None = None) -> str:
    """``<shm_dir>/<name>.im.shm``."""
    return os.path.join(shm_dir(directory), f"{name}.im.shm")


def layout(nbytes_data: int, nb_sem: int = NB_SEM, nb_kw: int = 0, nb_proctrace: int = NB_PROCTRACE) -> dict:
    """Byte offset of every block of a stream file, and ``"total"`` (the file size).

    Parameters
    ----------
    nbytes_data : int
        ``imdatamemsize`` (bytes of one frame).
    nb_sem, nb_kw, nb_proctrace : int
        ``sem``, ``NBkw``, ``NBproctrace`` of the metadata.
    """
    off, out = 0, {}
    for block, size in (("metadata", MD_SIZE), ("data", nbytes_data), ("keywords", KW_SIZE * nb_kw),
                        ("semaphores", SEM_T_SIZE * nb_sem), ("semlog", SEM_T_SIZE), ("semReadPID", 4 * nb_sem),
                        ("semWritePID", 4 * nb_sem), ("semctrl", 4 * nb_sem), ("semstatus", 4 * nb_sem),
                        ("proctrace", PROCTRACE_SIZE * nb_proctrace), ("cb_metadata", 0)):
        out[block] = off
        off += _r8(size)
    out["total"] = off
    return out


def _pid_alive(pid: int) -> bool:
    if pid <= 0:
        return False
    try:
        os.getpgid(pid)
        return True
    except OSError:
        return False


class IsioStream:
    """One ISIO v2.00 stream, mapped into this process.

    Build with :meth:`open` (an existing stream) or :meth:`create`.

    Attributes
    ----------
    name : str
        Stream name.
    path : str
        ``<dir>/<name>.im.shm``.
    shape : tuple of int
        Numpy shape of a frame, ``(size[0],)`` or ``(size[1], size[0])`` or
        ``(size[2], size[1], size[0])``.
    dtype : numpy.dtype
    data : numpy.ndarray
        The frame in shared memory (a live view; use :meth:`read` for a consistent copy).
    clock : int
        ``time.CLOCK_TAI``: the clock of the time stamps (``writetime``, :meth:`frame_time_ns`).
    last_write_ns : int or None
        ``writetime`` (ns, :attr:`clock`) of this object's last :meth:`write`.
    """

    clock = time.CLOCK_TAI

    def __init__(self, path: str, name: str, owner: bool = False):
        self.path, self.name, self._owner = path, name, owner
        self.last_write_ns: int | None = None
        self._libc = Libc()
        self._map()

    # ------------------------------------------------------------------ mapping
    def _map(self) -> None:
        path = self.path
        try:
            fd = os.open(path, os.O_RDWR)
        except FileNotFoundError:
            d = os.path.dirname(path)
            hint = "" if os.path.isdir(d) else " (the directory does not exist)"
            raise StreamNotFound(f"stream {self.name!r} not found: no file {path} in directory {d}{hint}; "
                                 "is the RTC running, and MILK_SHM_DIR the same as the RTC's?") from None
        try:
            st = os.fstat(fd)
            if st.st_size <= MD_SIZE:
                raise StreamError(f"stream {self.name!r} ({path}): file of {st.st_size} bytes, too small for the "
                                  f"ISIO metadata ({MD_SIZE} bytes)")
            self._mm = mmap.mmap(fd, st.st_size, mmap.MAP_SHARED, mmap.PROT_READ | mmap.PROT_WRITE)
        finally:
            os.close(fd)
        self._inode = st.st_ino
        self._md = np.ndarray((), _MD_DTYPE, buffer=self._mm, offset=0)
        md = self._md
        version = bytes(md["version"]).split(b"\0")[0].decode("ascii", "replace")
        if version != VERSION:
            self._unmap()
            raise StreamError(f"stream {self.name!r} ({path}): ISIO version {version!r} found, {VERSION!r} expected "
                              "(or the stream is still being created)")
        naxis, size, code = int(md["naxis"]), [int(s) for s in md["size"]], int(md["datatype"])
        if code not in DATATYPES:
            self._unmap()
            raise StreamError(f"stream {self.name!r} ({path}): unknown ISIO datatype {code}")
        if not 1 <= naxis <= 3 or int(md["location"]) != -1 or int(md["shared"]) != 1:
            self._unmap()
            raise StreamError(f"stream {self.name!r} ({path}): naxis={naxis}, location={int(md['location'])}, "
                              f"shared={int(md['shared'])}: only CPU shared-memory streams with 1-3 axes are supported")
        if int(md["CBsize"]) or (int(md["imagetype"]) & 0xF000F) == 0x20001:
            self._unmap()
            raise StreamError(f"stream {self.name!r} ({path}): circular-buffer streams are not supported")
        self.shape = tuple(reversed(size[:naxis]))
        self.dtype = DATATYPES[code]
        nsem, nkw, ntrace = int(md["sem"]), int(md["NBkw"]), int(md["NBproctrace"])
        lay = layout(int(md["imdatamemsize"]), nsem, nkw, ntrace)
        if lay["total"] != st.st_size or int(md["imdatamemsize"]) != self.dtype.itemsize * int(md["nelement"]):
            self._unmap()
            raise StreamError(f"stream {self.name!r} ({path}): file of {st.st_size} bytes, the ISIO v{VERSION} "
                              f"layout of its metadata needs {lay['total']} (not an x86_64 ImageStreamIO v2.00 "
                              "stream, or built with DAO_COMPAT / IMAGESTRUCT_WRITEHISTORY)")
        self.layout = lay
        self.n_sem = nsem
        mm = self._mm
        self.data = np.ndarray(self.shape, self.dtype, buffer=mm, offset=lay["data"])
        self._kw = np.ndarray((nkw,), _KW_DTYPE, buffer=mm, offset=lay["keywords"])
        self._read_pid = np.ndarray((nsem,), np.int32, buffer=mm, offset=lay["semReadPID"])
        self._write_pid = np.ndarray((nsem,), np.int32, buffer=mm, offset=lay["semWritePID"])
        self._anchor = ctypes.c_char.from_buffer(mm)  # base address for the semaphores
        base = ctypes.addressof(self._anchor)
        self._sems = [Semaphore(self._libc, base + lay["semaphores"] + SEM_T_SIZE * i, f"{self.name}.sem[{i}]")
                      for i in range(nsem)]
        self._semlog = Semaphore(self._libc, base + lay["semlog"], f"{self.name}.semlog")
        # sem_getvalue of every semaphore in one read: glibc's 64-bit-atomics sem_t keeps the value in the
        # low 32 bits of its first word (x86_64, aarch64); elsewhere each value comes from sem_getvalue
        self._semvals = (np.ndarray((nsem + 1,), np.uint32, buffer=mm, offset=lay["semaphores"], strides=(SEM_T_SIZE,))
                         if _FAST_SEMVALUE else None)
        self._claimed: list[int] = []
        self._pid = os.getpid()

    def _unmap(self) -> None:
        for attr in ("_md", "data", "_kw", "_read_pid", "_write_pid", "_anchor",
                     "_sems", "_semlog", "_semvals"):
            if hasattr(self, attr):
                setattr(self, attr, None)
        mm = getattr(self, "_mm", None)
        if mm is not None:
            self._mm = None
            try:
                mm.close()
            except BufferError:  # a caller still holds a view of .data: the mapping goes with it
                pass

    # ---------------------------------------------------------------- builders
    @classmethod
    def open(cls, name: str, directory: str | os.PathLike | None = None, shape=None, dtype=None) -> IsioStream:
        """Map the existing stream ``name``.

        Parameters
        ----------
        name : str
            Stream name (file ``<dir>/<name>.im.shm``).
        directory : str, optional
            Stream directory (default :func:`shm_dir`).
        shape, dtype : optional
            Expected frame shape and datatype; a mismatch raises (expected vs found).

        Raises
        ------
        StreamNotFound
            No such file (names the stream and the directory).
        StreamMismatch
            Wrong shape or datatype.
        StreamError
            Not an ISIO v2.00 stream this client supports.
        """
        s = cls(stream_path(name, directory), name)
        try:
            check_layout(s, shape, dtype)
        except StreamMismatch:
            s.close()
            raise
        return s

    @classmethod
    def create(cls, name: str, shape, dtype=np.float32, directory: str | os.PathLike | None = None,
               n_sem: int = NB_SEM, n_keywords: int = 0) -> IsioStream:
        """Create (or replace) stream ``name`` like ``ImageStreamIO_createIm``.

        An existing file of that name is unlinked first (readers holding it keep the old
        mapping until they re-open).  The data is zeroed, ``cnt0 = 0``, the semaphores
        initialised to 0 (process-shared) and the version written last.

        Parameters
        ----------
        shape : tuple of int
            Numpy shape of a frame (1 to 3 axes); ISIO ``size`` is its reverse.
        dtype : numpy dtype-like
            One of :data:`DATATYPES`.
        n_sem, n_keywords : int
            Semaphores (ISIO default 10) and keyword slots.
        """
        shape = tuple(int(s) for s in np.atleast_1d(shape))
        dt = np.dtype(dtype)
        codes = {v: k for k, v in DATATYPES.items()}
        if dt not in codes:
            raise ValueError(f"stream {name!r}: datatype {dt} has no ISIO code (supported: "
                             f"{', '.join(str(d) for d in DATATYPES.values())})")
        if not 1 <= len(shape) <= 3 or min(shape) < 1:
            raise ValueError(f"stream {name!r}: shape {shape} must have 1 to 3 positive axes")
        if len(name.encode()) >= 80:
            raise ValueError(f"stream name {name!r} is longer than 79 bytes")
        path = stream_path(name, directory)
        d = os.path.dirname(path)
        if not os.path.isdir(d):
            raise StreamNotFound(f"stream {name!r}: directory {d} does not exist")
        nel = int(np.prod(shape))
        lay = layout(nel * dt.itemsize, n_sem, n_keywords)
        tmp = f"{path}.{os.getpid()}.creating"
        fd = os.open(tmp, os.O_RDWR | os.O_CREAT | os.O_EXCL | os.O_TRUNC, 0o666)
        try:
            os.ftruncate(fd, lay["total"])
            ino = os.fstat(fd).st_ino
            with mmap.mmap(fd, lay["total"], mmap.MAP_SHARED, mmap.PROT_READ | mmap.PROT_WRITE) as mm:
                md = np.ndarray((), _MD_DTYPE, buffer=mm, offset=0)
                md["name"] = name.encode()
                md["naxis"] = len(shape)
                md["size"] = list(reversed(shape)) + [0] * (3 - len(shape))
                md["nelement"], md["datatype"], md["imagetype"] = nel, codes[dt], MATH_DATA
                now = _now_tai()
                md["creationtime"] = md["lastaccesstime"] = now
                md["creatorPID"], md["ownerPID"], md["shared"], md["inode"] = os.getpid(), 0, 1, ino
                md["location"], md["sem"], md["NBproctrace"], md["NBkw"] = -1, n_sem, NB_PROCTRACE, n_keywords
                md["imdatamemsize"] = nel * dt.itemsize
                np.ndarray((n_sem,), np.int32, buffer=mm, offset=lay["semReadPID"])[:] = -1
                np.ndarray((n_sem,), np.int32, buffer=mm, offset=lay["semWritePID"])[:] = -1
                trace = np.ndarray((NB_PROCTRACE, 16), np.int32, buffer=mm, offset=lay["proctrace"])
                trace[:, 12] = -1  # trigsemindex
                kw = np.ndarray((n_keywords,), _KW_DTYPE, buffer=mm, offset=lay["keywords"])
                kw["type"] = b"N"
                anchor = ctypes.c_char.from_buffer(mm)
                libc = Libc()
                base = ctypes.addressof(anchor)
                for i in range(n_sem):
                    Semaphore(libc, base + lay["semaphores"] + SEM_T_SIZE * i).init(0)
                del anchor, md, kw, trace
                mm[0:len(VERSION)] = VERSION.encode()  # last: the stream is usable from here
                mm.flush()
            os.replace(tmp, path)  # readers never see a half-initialised file
        except BaseException:
            os.close(fd)
            if os.path.exists(tmp):
                os.unlink(tmp)
            raise
        os.close(fd)
        return cls(path, name, owner=True)

    # ---------------------------------------------------------------- metadata
    def _check(self):
        if self._mm is None:
            raise StreamError(f"stream {self.name!r} ({self.path}) is closed")

    @property
    def cnt0(self) -> int:
        """Frames written (``md.cnt0``)."""
        return struct.unpack_from("<Q", self._mm, _OFF_CNT0)[0]

    @property
    def cnt1(self) -> int:
        """``md.cnt1`` (last slice written of a rolling cube; 0 otherwise)."""
        return int(self._md["cnt1"])

    @property
    def writing(self) -> bool:
        """``md.write``: a writer is in the middle of a frame."""
        return bool(self._mm[_OFF_WRITE])

    @property
    def writetime(self) -> float:
        """``md.writetime``: last write (s, ``CLOCK_TAI``)."""
        t = self._md["writetime"]
        return int(t[0]) + int(t[1]) * 1e-9

    def frame_time_ns(self) -> int:
        """``md.writetime`` of the current frame in ns of :attr:`clock` (``CLOCK_TAI``): when its writer wrote it."""
        s, n = struct.unpack_from("<qq", self._mm, _OFF_ATIME + 16)
        return s * 1_000_000_000 + n

    @property
    def creator_pid(self) -> int:
        """``md.creatorPID``."""
        return int(self._md["creatorPID"])

    @property
    def inode(self) -> int:
        """``md.inode`` (the file's inode at creation)."""
        return int(self._md["inode"])

    def header(self) -> dict:
        """Every metadata field as a plain Python value (names as in ``IMAGE_METADATA``)."""
        self._check()
        out = {}
        for k in MD_FIELDS:
            v = self._md[k]
            if v.dtype.kind == "S":
                out[k] = bytes(v).split(b"\0")[0].decode("ascii", "replace") if k != "cudaMemHandle" else bytes(v)
            elif v.ndim:
                out[k] = [int(x) for x in v]
            else:
                out[k] = int(v)
        return out

    def keywords(self) -> dict:
        """Keywords ``name -> (value, comment)``; types L (int), D (float), S (str); N slots are skipped."""
        out = {}
        for kw in self._kw:
            t = bytes(kw["type"])
            if t not in (b"L", b"D", b"S"):
                continue
            raw = np.frombuffer(bytes(kw["value"]).ljust(16, b"\0"), np.uint8)
            val = (int(raw[:8].view(np.int64)[0]) if t == b"L" else float(raw[:8].view(np.float64)[0]) if t == b"D"
                   else raw.tobytes().split(b"\0")[0].decode("ascii", "replace"))
            out[bytes(kw["name"]).split(b"\0")[0].decode("ascii", "replace")] = (
                val, bytes(kw["comment"]).split(b"\0")[0].decode("ascii", "replace"))
        return out

    def set_keyword(self, name: str, value, comment: str = "") -> None:
        """Write keyword ``name`` (int -> L, float -> D, str -> S; 15 characters at most) into
        its slot, or the first free one, and increment its ``cnt``."""
        self._check()
        key = name.encode()[:15]
        names = [bytes(k).split(b"\0")[0] for k in self._kw["name"]]
        types = [bytes(t) for t in self._kw["type"]]
        free = [i for i, t in enumerate(types) if t not in (b"L", b"D", b"S")]
        i = next((j for j, (n, t) in enumerate(zip(names, types)) if n == key and t in (b"L", b"D", b"S")),
                 free[0] if free else None)
        if i is None:
            raise StreamError(f"stream {self.name!r} ({self.path}): no free keyword slot for {name!r} "
                              f"({len(types)} slots)")
        if isinstance(value, bool) or isinstance(value, (int, np.integer)):
            t, raw = b"L", np.int64(value).tobytes()
        elif isinstance(value, (float, np.floating)):
            t, raw = b"D", np.float64(value).tobytes()
        else:
            t, raw = b"S", str(value).encode()[:15]
        kw = self._kw[i]
        kw["name"], kw["type"], kw["value"] = key, t, raw.ljust(16, b"\0")
        kw["comment"] = comment.encode()[:79]
        kw["cnt"] = int(kw["cnt"]) + 1

    # --------------------------------------------------------------- frames
    def read(self, out: np.ndarray | None = None, retries: int = 10000) -> tuple[np.ndarray, int]:
        """A tear-free copy of the current frame.

        The copy is retried while ``write`` is set or ``cnt0`` changed during it.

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
            The writer kept the frame busy for all ``retries`` attempts.
        """
        self._check()
        if out is None:
            out = np.empty(self.shape, self.dtype)
        mm, src, unpack = self._mm, self.data, struct.unpack_from
        for i in range(retries):
            c = unpack("<Q", mm, _OFF_CNT0)[0]
            if mm[_OFF_WRITE]:
                if i > 100:
                    time.sleep(0)
                continue
            np.copyto(out, src)
            if not mm[_OFF_WRITE] and unpack("<Q", mm, _OFF_CNT0)[0] == c:
                return out, c
        raise StreamError(f"stream {self.name!r} ({self.path}): no consistent frame after {retries} reads "
                          f"(write flag {mm[_OFF_WRITE]}): is a writer stuck mid-frame?")

    def write(self, frame, atime: float | None = None) -> int:
        """Write one frame and notify readers, like ``ImageStreamIO_UpdateIm``.

        Parameters
        ----------
        frame : array-like
            Values of the frame's shape (cast to the stream's dtype).
        atime : float, optional
            Acquisition time (s, ``CLOCK_TAI``) to store; default: the write time.

        Returns
        -------
        int
            The new ``cnt0``.
        """
        mm = self._mm
        if mm is None:
            self._check()
        mm[_OFF_WRITE] = 1
        np.copyto(self.data, frame, casting="same_kind")
        ns = time.clock_gettime_ns(time.CLOCK_TAI)
        s, n = divmod(ns, 1_000_000_000)
        a = (s, n) if atime is None else _split(atime)
        struct.pack_into("<qqqq", mm, _OFF_ATIME, a[0], a[1], s, n)  # atime, writetime (adjacent)
        self.last_write_ns = ns
        c = struct.unpack_from("<Q", mm, _OFF_CNT0)[0] + 1
        struct.pack_into("<Q", mm, _OFF_CNT0, c)
        mm[_OFF_WRITE] = 0
        self.post()
        return c

    def post(self) -> None:
        """Post every semaphore below ``SEMAPHORE_MAXVAL`` (recording this PID), then semlog."""
        pid = self._pid
        if self._semvals is not None:
            below = np.flatnonzero(self._semvals < SEM_MAXVAL).tolist()  # semlog is index n_sem
        else:
            below = [i for i, s in enumerate(self._sems + [self._semlog]) if s.value() < SEM_MAXVAL]
        n = self.n_sem
        for i in below:
            if i == n:
                self._semlog.post()
            else:
                self._sems[i].post()
                self._write_pid[i] = pid

    def claim_semaphore(self, index: int | None = None) -> Semaphore:
        """Claim a semaphore for this reader, like ``ImageStreamIO_getsemwaitindex``, and flush it.

        ``index`` if free, else the first free slot (free: ``semReadPID`` 0, -1 or a dead
        process).  Unlike the C library, which hands every reader of one process the
        slot already holding its PID, each reader object here gets its own slot, so two
        readers of one stream in one process do not take each other's posts.

        Raises
        ------
        StreamError
            Every semaphore is held by a live process.
        """
        self._check()
        pid, rp = self._pid, self._read_pid
        slots = []
        if index is not None and 0 <= index < self.n_sem and not _pid_alive(int(rp[index])):
            slots = [index]
        if not slots:
            slots = [i for i in range(self.n_sem) if not _pid_alive(int(rp[i])) and i not in self._claimed]
        if not slots:
            raise StreamError(f"stream {self.name!r} ({self.path}): all {self.n_sem} semaphores are claimed by live "
                              f"processes (semReadPID {list(map(int, rp))})")
        i = slots[0]
        rp[i] = pid
        self._claimed.append(i)
        sem = self._sems[i]
        sem.drain()
        return sem

    def semaphore(self, index: int) -> Semaphore:
        """Semaphore ``index`` (no claim)."""
        return self._sems[index]

    # --------------------------------------------------------------- lifecycle
    def is_stale(self) -> bool:
        """True if ``path`` now holds another file than the mapped one (the stream was
        re-created) or was removed."""
        try:
            return os.stat(self.path).st_ino != self._inode
        except FileNotFoundError:
            return True

    def reopen(self, timeout_s: float = 2.0) -> None:
        """Map the file now at ``path`` (after :meth:`is_stale`); waits up to ``timeout_s`` for it to appear.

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

    def _release_claims(self) -> None:
        if self._mm is not None and self._read_pid is not None:
            for i in self._claimed:
                if int(self._read_pid[i]) == self._pid:
                    self._read_pid[i] = 0
        self._claimed = []

    def close(self) -> None:
        """Release claimed semaphores and unmap (the file stays)."""
        if getattr(self, "_mm", None) is None:
            return
        self._release_claims()
        self._unmap()

    def destroy(self) -> None:
        """Close and remove the file (``ImageStreamIO_destroyIm``), if it is still ours."""
        path, ino = self.path, getattr(self, "_inode", None)
        self.close()
        try:
            if os.stat(path).st_ino == ino:
                os.unlink(path)
        except FileNotFoundError:
            pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def __del__(self):  # a plant dropped without close() (a gain scan builds several) frees its semaphore slots
        try:
            self.close()
        except Exception:
            pass

    def __repr__(self) -> str:
        return f"IsioStream({self.name!r}, shape={self.shape}, dtype={self.dtype}, path={self.path!r})"


def _split(t: float) -> list[int]:
    s = int(t)
    return [s, int(round((t - s) * 1e9))]


def _now_tai() -> list[int]:
    ns = time.clock_gettime_ns(time.CLOCK_TAI)
    return [ns // 1_000_000_000, ns % 1_000_000_000]
