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
PID in ``semWritePID``, then ``semlog`` likewise; every header field is one plain store
of its new value (another process polling ``cnt0`` or ``writetime`` never reads 0).  A
reader claims one semaphore (its PID in ``semReadPID``; a slot is free if its PID is 0,
-1 or dead), flushes it and waits on it; a copy is tear-free when ``write`` was 0 and
``cnt0`` unchanged around it.  Data of a 2-D image ``size = (nx, ny)`` is row-major
``[y, x]``: numpy shape ``(size[1], size[0])``.
"""

from __future__ import annotations

import ctypes
import os
import time

import numpy as np

from ._mapped import COMMON_DATATYPES, MappedStream, c_string, struct_dtype
from ._posix import FAST_SEMVALUE, SEM_T_SIZE, Libc, Semaphore
from .errors import StreamError

__all__ = ["IsioStream", "shm_dir", "stream_path", "MD_FIELDS", "MD_SIZE", "KW_SIZE", "DATATYPES", "VERSION", "layout"]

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
    "version": (0, "S32"),
    "name": (32, "S80"),
    "naxis": (112, "u1"),
    "size": (116, "3u4"),
    "nelement": (128, "u8"),
    "datatype": (136, "u1"),
    "imagetype": (144, "u8"),
    "creationtime": (152, "2i8"),
    "lastaccesstime": (168, "2i8"),
    "atime": (184, "2i8"),
    "writetime": (200, "2i8"),
    "creatorPID": (216, "i4"),
    "ownerPID": (220, "i4"),
    "shared": (224, "u1"),
    "inode": (232, "u8"),
    "location": (240, "i1"),
    "status": (241, "u1"),
    "flag": (248, "u8"),
    "logflag": (256, "u1"),
    "sem": (258, "u2"),
    "NBproctrace": (260, "u2"),
    "cnt0": (264, "u8"),
    "cnt1": (272, "u8"),
    "cnt2": (280, "u8"),
    "write": (288, "u1"),
    "NBkw": (290, "u2"),
    "CBsize": (292, "u4"),
    "CBindex": (296, "u4"),
    "CBcycle": (304, "u8"),
    "imdatamemsize": (312, "u8"),
    "cudaMemHandle": (320, "S64"),
}
"""``IMAGE_METADATA`` field -> (byte offset, numpy dtype), x86_64 (``timespec`` = two int64)."""

KW_FIELDS: dict[str, tuple[int, str]] = {
    "name": (0, "S16"),
    "type": (16, "S1"),
    "value": (24, "S16"),
    "cnt": (40, "u8"),
    "comment": (48, "S80"),
}
"""``IMAGE_KEYWORD`` field -> (byte offset, numpy dtype); ``value`` is a union (int64, double, char[16])."""

DATATYPES: dict[int, np.dtype] = {**COMMON_DATATYPES, 13: np.dtype("f2")}
"""ISIO ``_DATATYPE_*`` code -> numpy dtype."""

_OFF_ATIME = MD_FIELDS["atime"][0]

_MD_DTYPE = struct_dtype(MD_FIELDS, MD_SIZE)
_KW_DTYPE = struct_dtype(KW_FIELDS, KW_SIZE)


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
    for block, size in (
        ("metadata", MD_SIZE),
        ("data", nbytes_data),
        ("keywords", KW_SIZE * nb_kw),
        ("semaphores", SEM_T_SIZE * nb_sem),
        ("semlog", SEM_T_SIZE),
        ("semReadPID", 4 * nb_sem),
        ("semWritePID", 4 * nb_sem),
        ("semctrl", 4 * nb_sem),
        ("semstatus", 4 * nb_sem),
        ("proctrace", PROCTRACE_SIZE * nb_proctrace),
        ("cb_metadata", 0),
    ):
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


class IsioStream(MappedStream):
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
    _FORMAT, _ENCODING, _DATATYPES = "ISIO", "ascii", DATATYPES
    _NOT_FOUND_HINT = "MILK_SHM_DIR the same as the RTC's"
    _MD_SIZE, _MIN_FILE_SIZE = MD_SIZE, MD_SIZE + 1  # metadata and at least one byte of data
    _OFF_CNT0, _OFF_WRITE = MD_FIELDS["cnt0"][0], MD_FIELDS["write"][0]
    _VIEWS = MappedStream._VIEWS + ("_read_pid", "_write_pid", "_anchor", "_times")
    _FILE_MODE = 0o666  # ImageStreamIO's FILEMODE (it clears its umask)

    # ------------------------------------------------------------------ mapping
    def _attach(self, mm, st) -> None:
        md = self._md = np.ndarray((), _MD_DTYPE, buffer=mm, offset=0)
        version = c_string(md["version"], "ascii")
        if version != VERSION:
            raise self._error(
                f"ISIO version {version!r} found, {VERSION!r} expected (or the stream is still being created)"
            )
        naxis, size, code = int(md["naxis"]), [int(s) for s in md["size"]], int(md["datatype"])
        if code not in DATATYPES:
            raise self._error(f"unknown ISIO datatype {code}")
        if not 1 <= naxis <= 3 or int(md["location"]) != -1 or int(md["shared"]) != 1:
            raise self._error(
                f"naxis={naxis}, location={int(md['location'])}, shared={int(md['shared'])}: "
                "only CPU shared-memory streams with 1-3 axes are supported"
            )
        if int(md["CBsize"]) or (int(md["imagetype"]) & 0xF000F) == 0x20001:
            raise self._error("circular-buffer streams are not supported")
        self.shape = tuple(reversed(size[:naxis]))
        self.dtype = DATATYPES[code]
        nsem, nkw, ntrace = int(md["sem"]), int(md["NBkw"]), int(md["NBproctrace"])
        lay = layout(int(md["imdatamemsize"]), nsem, nkw, ntrace)
        if lay["total"] != st.st_size or int(md["imdatamemsize"]) != self.dtype.itemsize * int(md["nelement"]):
            raise self._error(
                f"file of {st.st_size} bytes, the ISIO v{VERSION} layout of its metadata needs "
                f"{lay['total']} (not an x86_64 ImageStreamIO v2.00 stream, or built with DAO_COMPAT "
                "/ IMAGESTRUCT_WRITEHISTORY)"
            )
        self.layout = lay
        self.n_sem = nsem
        self.data = np.ndarray(self.shape, self.dtype, buffer=mm, offset=lay["data"])
        self._slots = [self.data]
        self._kw = np.ndarray((nkw,), _KW_DTYPE, buffer=mm, offset=lay["keywords"])
        self._read_pid = np.ndarray((nsem,), np.int32, buffer=mm, offset=lay["semReadPID"])
        self._write_pid = np.ndarray((nsem,), np.int32, buffer=mm, offset=lay["semWritePID"])
        # atime and writetime (adjacent timespecs): [atime.s, atime.ns, writetime.s, writetime.ns], whole words
        self._times = (ctypes.c_int64 * 4).from_buffer(mm, _OFF_ATIME)
        self._anchor = ctypes.c_char.from_buffer(mm)  # base address for the semaphores
        base = ctypes.addressof(self._anchor)
        self._sems = [
            Semaphore(self._libc, base + lay["semaphores"] + SEM_T_SIZE * i, f"{self.name}.sem[{i}]")
            for i in range(nsem)
        ]
        self._semlog = Semaphore(self._libc, base + lay["semlog"], f"{self.name}.semlog")
        # every value in one read (FAST_SEMVALUE), semlog's as the last
        self._semvals = (
            np.ndarray((nsem + 1,), np.uint32, buffer=mm, offset=lay["semaphores"], strides=(SEM_T_SIZE,))
            if FAST_SEMVALUE
            else None
        )
        self._pid = os.getpid()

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
        return cls._open_checked(stream_path(name, directory), name, shape, dtype)

    @classmethod
    def create(
        cls,
        name: str,
        shape,
        dtype=np.float32,
        directory: str | os.PathLike | None = None,
        n_sem: int = NB_SEM,
        n_keywords: int = 0,
        mode: int | None = None,
    ) -> IsioStream:
        """Create (or replace) stream ``name`` like ``ImageStreamIO_createIm``.

        An existing file of that name is replaced by a new file (a new inode), as
        ``ImageStreamIO_createIm`` does (it unlinks the old one), here atomically (the new
        file renamed over it); readers holding the old one keep its mapping until they see
        that its inode changed (:meth:`is_stale`, ``ImageStreamIO_check_image_inode``) and
        re-open.  The data is zeroed, ``cnt0 = 0``, the semaphores initialised to 0
        (process-shared) and the version written last.

        Parameters
        ----------
        shape : tuple of int
            Numpy shape of a frame (1 to 3 axes); ISIO ``size`` is its reverse.
        dtype : numpy dtype-like
            One of :data:`DATATYPES`.
        n_sem, n_keywords : int
            Semaphores (ISIO default 10) and keyword slots.
        mode : int, optional
            Permission bits of the file (default ``0o666``, ImageStreamIO's: processes of
            other users can open the stream); set after creation, so the umask does not
            narrow them.
        """
        shape, dt, code = cls._new_frame(name, shape, dtype)
        if len(name.encode()) >= 80:
            raise ValueError(f"stream name {name!r} is longer than 79 bytes")
        path = stream_path(name, directory)
        cls._check_directory(name, path)
        nel = int(np.prod(shape))
        lay = layout(nel * dt.itemsize, n_sem, n_keywords)

        def fill(mm, ino):
            md = np.ndarray((), _MD_DTYPE, buffer=mm, offset=0)
            md["name"] = name.encode()
            md["naxis"] = len(shape)
            md["size"] = list(reversed(shape)) + [0] * (3 - len(shape))
            md["nelement"], md["datatype"], md["imagetype"] = nel, code, MATH_DATA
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
            mm[0 : len(VERSION)] = VERSION.encode()  # last: the stream is usable from here

        cls._create_file(name, path, lay["total"], fill, mode)
        return cls(path, name, owner=True)

    # ---------------------------------------------------------------- metadata
    @property
    def cnt1(self) -> int:
        """``md.cnt1`` (last slice written of a rolling cube; 0 otherwise)."""
        return int(self._md["cnt1"])

    @property
    def writetime(self) -> float:
        """``md.writetime``: last write (s, ``CLOCK_TAI``)."""
        t = self._md["writetime"]
        return int(t[0]) + int(t[1]) * 1e-9

    def frame_time_ns(self) -> int:
        """``md.writetime`` of the current frame in ns of :attr:`clock` (``CLOCK_TAI``): when its writer wrote it."""
        t = self._times
        return t[2] * 1_000_000_000 + t[3]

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
        return self._header_fields(MD_FIELDS, raw=("cudaMemHandle",))

    def set_keyword(self, name: str, value, comment: str = "") -> None:
        """Write keyword ``name`` (int -> L, float -> D, str -> S; 15 characters at most) into
        its slot, or the first free one, and increment its ``cnt``."""
        self._check()
        key = name.encode()[:15]
        names = [bytes(k).split(b"\0")[0] for k in self._kw["name"]]
        types = [bytes(t) for t in self._kw["type"]]
        free = [i for i, t in enumerate(types) if t not in (b"L", b"D", b"S")]
        i = next(
            (j for j, (n, t) in enumerate(zip(names, types)) if n == key and t in (b"L", b"D", b"S")),
            free[0] if free else None,
        )
        if i is None:
            raise StreamError(
                f"stream {self.name!r} ({self.path}): no free keyword slot for {name!r} ({len(types)} slots)"
            )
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
    def _stamp(self, slot: int, atime: float | None) -> int:
        # writetime, then atime (CLOCK_TAI), as ImageStreamIO_UpdateIm: one store per word
        ns = time.clock_gettime_ns(time.CLOCK_TAI)
        s, n = divmod(ns, 1_000_000_000)
        t = self._times
        t[2] = s
        t[3] = n
        if atime is None:
            t[0] = s
            t[1] = n
        else:
            t[0], t[1] = _split(atime)
        return ns

    def post(self) -> None:
        """Post every semaphore below ``SEMAPHORE_MAXVAL`` (recording this PID), then semlog."""
        pid = self._pid
        if self._semvals is not None:  # one read of every value (semlog is index n_sem): cheaper than numpy's nonzero
            below = [i for i, v in enumerate(self._semvals.tolist()) if v < SEM_MAXVAL]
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
            raise StreamError(
                f"stream {self.name!r} ({self.path}): all {self.n_sem} semaphores are claimed by live "
                f"processes (semReadPID {list(map(int, rp))})"
            )
        i = slots[0]
        rp[i] = pid
        return self._claim(i)

    def _release_claims(self) -> None:
        if self._mm is not None and self._read_pid is not None:
            for i in self._claimed:
                if int(self._read_pid[i]) == self._pid:
                    self._read_pid[i] = 0
        self._claimed = []

    # --------------------------------------------------------------- lifecycle
    def is_stale(self) -> bool:
        """True if ``path`` now holds another file than the mapped one (the stream was
        re-created) or was removed."""
        try:
            return os.stat(self.path).st_ino != self._inode
        except FileNotFoundError:
            return True


def _split(t: float) -> list[int]:
    s = int(t)
    return [s, int(round((t - s) * 1e9))]


def _now_tai() -> list[int]:
    ns = time.clock_gettime_ns(time.CLOCK_TAI)
    return [ns // 1_000_000_000, ns % 1_000_000_000]
