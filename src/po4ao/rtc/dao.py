"""A pure-Python client of DAO shared-memory streams (Durham-Adaptive-Optics/daoBase).

Byte-compatible with daoBase's ``IMAGE_METADATA`` for x86_64/aarch64 Linux built
without ``DATA_PACKED`` (its default), written from the header layout and the
documented behaviour of ``dao.h``/``dao.c``, not from its code.  Two generations of
the file layout are read and written:

``"fifo"`` (daoBase from 2026-02, ``daoShmImageCreate_FIFO``; the default)
    ``fifo_size`` metadata records of :data:`MD_SIZE` = 4304 bytes, then
    ``fifo_size`` frames, then the keywords.  ``md[0].fifo_size`` and
    ``md[0].fifo_last_written`` (the slot of the newest frame) live in the first record;
    every slot has its own ``cnt0``, ``write`` and ``atime``.
``"classic"`` (daoBase before the FIFO: one record of :data:`MD_SIZE_CLASSIC` = 4296 bytes)
    metadata, one frame, the keywords.

The generation of an existing file is recognised from its size (the two differ by 8
bytes per slot); anything else is rejected with the sizes found and expected.

File.  A DAO stream is named by its *path*: by convention ``/tmp/<name>.im.shm``
(:data:`DEFAULT_DIR`; :func:`stream_path`), and the metadata's ``name`` holds that path
(79 bytes at most).

Semaphores.  Named POSIX semaphores (``sem_open``, on Linux the files
``/dev/shm/sem.<local>_semNN``), ``<local>`` being the file name up to its first ``.``:
``<local>_sem00`` ... ``<local>_sem09`` (``md.sem`` of them, 10 by default) and
``<local>_semlog``.  Two stream files with the same ``<local>`` in two directories
share their semaphores.  A writer posts a semaphore only while its value is below 1
(``SEMAPHORE_MAXVAL``): at most one post is ever queued, so a reader that fell behind
finds one post and the newest frame, and counts what it skipped from the ``cnt0`` gap.
There is no claim table in the file (unlike ISIO's ``semReadPID``): readers of one
stream must agree on distinct semaphore indices (``streams.semaphore`` of the bench
file); by default a reader here takes the highest index (9), daoBase's own Python
reader the lowest (0).  Their names, opening, creation and removal: :mod:`po4ao.rtc._dao_sem`.

Protocol of one write (daoBase's ``daoShmImage2Shm``): slot ``i = (last + 1) %
fifo_size``; ``write[i] = 1``, copy the frame, ``write[i] = 0``, ``fifo_last_written =
i``, ``atime[i]`` (its second int64: nanoseconds since the epoch, ``CLOCK_REALTIME``),
``cnt0[i] = cnt0[last] + 1``, post every semaphore below 1, then ``semlog``.  This
client's writer stores ``cnt0`` and ``atime`` *before* clearing ``write`` and moving
``fifo_last_written`` (same final state, and a reader that checks ``write`` and ``cnt0``
around its copy can never accept a torn frame; a daoBase reader, which takes
``md[fifo_last_written].cnt0``, never finds the new slot with its previous count);
daoBase's order leaves a window of a few instructions (after ``write`` is cleared,
before ``cnt0`` moves) in which a reader whose copy spanned the writer's whole copy
cannot tell.  Each of these fields is one plain store of its new value (never zeroed on
the way: another process polling ``cnt0``, ``atime`` or ``fifo_last_written`` sees the
old value or the new one).

Creation, as ``daoShmImageCreate``: an existing file of the same layout (size, shape,
datatype, slots, semaphores, keywords) is rewritten in place, so a process holding its
mapping (and woken by the same named semaphores) sees the new stream's frames; another
layout makes a new file.  Files are created ``0600`` and semaphores ``0644``, daoBase's
modes, unless ``create(mode=...)``.

Shape.  A frame of ``naxis`` axes has numpy shape ``tuple(size[:naxis])`` (row-major),
the convention of daoBase's Python binding (``size = data.shape``); ISIO stores the
reverse.  daoBase's C reader refuses ``size[1] = 0``, so a 1-D stream is created as
``daoShmInit1D`` does: ``naxis = 2``, ``size = (n, 1)``, numpy shape ``(n, 1)``.
"""

from __future__ import annotations

import ctypes
import math
import os
import struct
import time

import numpy as np

from ._dao_sem import (
    NB_SEM,
    SEM_MAXVAL,
    SEM_MODE,
    create_semaphores,
    local_name,  # noqa: F401  (re-exported: po4ao.rtc.dao.local_name)
    open_semaphores,
    semaphore_names,
    unlink_semaphores,
)
from ._mapped import COMMON_DATATYPES, MappedStream, struct_dtype
from ._posix import FAST_SEMVALUE, Semaphore
from .errors import StreamError

__all__ = [
    "DaoStream",
    "stream_path",
    "semaphore_names",
    "layout",
    "MD_FIELDS",
    "FIFO_FIELDS",
    "KW_FIELDS",
    "MD_SIZE",
    "MD_SIZE_CLASSIC",
    "KW_SIZE",
    "DATATYPES",
    "DEFAULT_DIR",
    "NB_SEM",
    "SEM_MAXVAL",
    "FILE_MODE",
    "SEM_MODE",
]

DEFAULT_DIR = "/tmp"
MD_SIZE = 4304
"""``sizeof(IMAGE_METADATA)`` of daoBase with the FIFO members (x86_64/aarch64 Linux, not packed)."""
MD_SIZE_CLASSIC = 4296
"""``sizeof(IMAGE_METADATA)`` of daoBase before the FIFO members."""
KW_SIZE = 120
NAME_LEN = 80

MD_FIELDS: dict[str, tuple[int, str]] = {
    "name": (0, "S80"),
    "naxis": (80, "u1"),
    "size": (84, "3u4"),
    "nelement": (96, "u8"),
    "atype": (104, "u1"),
    "creation_time": (112, "f8"),
    "last_access": (120, "f8"),
    "atime": (128, "2i8"),
    "shared": (144, "u1"),
    "status": (145, "u1"),
    "logflag": (146, "u1"),
    "sem": (148, "u2"),
    "cnt0": (152, "u8"),
    "cnt1": (160, "u8"),
    "cnt2": (168, "u8"),
    "write": (176, "u1"),
    "NBkw": (178, "u2"),
    "lastPos": (180, "u4"),
    "lastNb": (184, "u4"),
    "packetNb": (188, "u4"),
    "packetTotal": (192, "u4"),
    "lastNbArray": (200, "512u8"),
}
"""``IMAGE_METADATA`` field -> (byte offset, numpy dtype), common to both generations."""

FIFO_FIELDS: dict[str, tuple[int, str]] = {"fifo_size": (4296, "u4"), "fifo_last_written": (4300, "u4")}
"""The FIFO members (``"fifo"`` generation only; meaningful in the first record)."""

KW_FIELDS: dict[str, tuple[int, str]] = {
    "name": (0, "S16"),
    "type": (16, "S1"),
    "value": (24, "S16"),
    "comment": (40, "S80"),
}
"""``IMAGE_KEYWORD`` field -> (byte offset, numpy dtype); ``value`` is a union (int64, double, char[16])."""

DATATYPES: dict[int, np.dtype] = dict(COMMON_DATATYPES)
"""DAO ``_DATATYPE_*`` code -> numpy dtype."""

_OFF_ATIME_NS = MD_FIELDS["atime"][0] + 8  # tsfixed.secondlong
_OFF_FIFO_SIZE, _OFF_LAST = FIFO_FIELDS["fifo_size"][0], FIFO_FIELDS["fifo_last_written"][0]
_OFF_CTIME = MD_FIELDS["creation_time"][0]

_MD_DTYPE = struct_dtype(MD_FIELDS, MD_SIZE_CLASSIC)
_KW_DTYPE = struct_dtype(KW_FIELDS, KW_SIZE)


def stream_path(name: str, directory: str | os.PathLike | None = None) -> str:
    """``<directory>/<name>.im.shm`` (``directory`` default ``/tmp``); a ``name`` that is
    already a path ending in ``.im.shm`` is returned as it is."""
    if name.endswith(".im.shm") and os.sep in name:
        return name
    return os.path.join(os.fspath(directory) if directory is not None else DEFAULT_DIR, f"{name}.im.shm")


def layout(nbytes_frame: int, fifo_size: int = 1, nb_kw: int = 0, generation: str = "fifo") -> dict:
    """Byte offset of each block of a stream file and ``"total"`` (the file size).

    Parameters
    ----------
    nbytes_frame : int
        Bytes of one frame (``nelement`` times the datatype's size).
    fifo_size : int
        Frames kept (``"fifo"`` generation; 1 for ``"classic"``).
    nb_kw : int
        Keyword slots (``NBkw``).
    generation : {"fifo", "classic"}
    """
    if generation not in ("fifo", "classic"):
        raise ValueError(f"DAO layout generation {generation!r}: expected 'fifo' or 'classic'")
    md = MD_SIZE if generation == "fifo" else MD_SIZE_CLASSIC
    f = int(fifo_size) if generation == "fifo" else 1
    out = {"metadata": 0, "md_size": md, "data": f * md}
    out["keywords"] = out["data"] + f * int(nbytes_frame)
    out["total"] = out["keywords"] + KW_SIZE * int(nb_kw)
    return out


FILE_MODE = 0o600
"""Permission bits of the stream files daoBase creates."""


def _layout_key(buf, generation: str) -> tuple:
    """What fixes a stream file's layout, from its first metadata record (in-place re-creation)."""
    md = np.ndarray((), _MD_DTYPE, buffer=buf, offset=0)
    key = (
        int(md["naxis"]),
        tuple(int(x) for x in md["size"]),
        int(md["nelement"]),
        int(md["atype"]),
        int(md["NBkw"]),
        int(md["sem"]),
    )
    del md  # no view of the mapping outlives the call
    if generation == "fifo":
        key += (struct.unpack_from("<I", buf, _OFF_FIFO_SIZE)[0],)
    return key


class DaoStream(MappedStream):
    """One DAO stream, mapped into this process, behind the interface of :mod:`po4ao.rtc.stream`.

    Build with :meth:`open` (an existing stream) or :meth:`create`.

    Attributes
    ----------
    name : str
        Stream name (the file name without ``.im.shm``).
    path : str
        The file.
    shape : tuple of int
        Numpy shape of a frame, ``tuple(size[:naxis])``.
    dtype : numpy.dtype
    generation : str
        ``"fifo"`` or ``"classic"``.
    fifo_size : int
        Frames kept in the file (1 for ``"classic"``).
    n_sem : int
        Semaphores (``md[0].sem``).
    clock : int
        ``time.CLOCK_REALTIME``: the clock of the time stamps (``atime``, :meth:`frame_time_ns`).
    last_write_ns : int or None
        Time stamp (ns, :attr:`clock`) of this object's last :meth:`write`.
    """

    clock = time.CLOCK_REALTIME
    _LABEL, _FORMAT, _ENCODING, _DATATYPES = "DAO stream", "DAO", "utf-8", DATATYPES
    _NOT_FOUND_HINT = "the stream directory the RTC's"
    _MD_SIZE = _MIN_FILE_SIZE = MD_SIZE_CLASSIC
    _OFF_CNT0, _OFF_WRITE = MD_FIELDS["cnt0"][0], MD_FIELDS["write"][0]
    _VIEWS = MappedStream._VIEWS + ("_atimev", "_lastv")
    _FILE_MODE = FILE_MODE
    _sem_addrs: list[int] | tuple = ()  # sem_open handles, closed on unmap
    _semlog_addr = None

    # ------------------------------------------------------------------ mapping
    def _attach(self, mm, st) -> None:
        md = np.ndarray((), _MD_DTYPE, buffer=mm, offset=0)
        naxis, size, code = int(md["naxis"]), [int(s) for s in md["size"]], int(md["atype"])
        nel, nkw, nsem = int(md["nelement"]), int(md["NBkw"]), int(md["sem"])
        ctime = float(md["creation_time"])
        del md
        if code not in DATATYPES:
            raise self._error(f"unknown DAO datatype {code} (or the stream is still being created)")
        if not 1 <= naxis <= 3 or min(size[:naxis]) < 1:
            raise self._error(f"naxis={naxis}, size={size}: expected 1 to 3 positive axes")
        shape = tuple(size[:naxis])
        if int(np.prod(shape)) != nel:
            raise self._error(f"nelement {nel} is not the product of size {shape}")
        dt = DATATYPES[code]
        nbytes = nel * dt.itemsize
        classic = layout(nbytes, 1, nkw, "classic")
        fifo_size = struct.unpack_from("<I", mm, _OFF_FIFO_SIZE)[0] if st.st_size >= MD_SIZE else 0
        fifo = layout(nbytes, max(fifo_size, 1), nkw, "fifo")
        if fifo_size >= 1 and st.st_size == fifo["total"]:
            generation, lay = "fifo", fifo
        elif st.st_size == classic["total"]:
            generation, lay, fifo_size = "classic", classic, 1
        else:
            raise self._error(
                f"file of {st.st_size} bytes: the DAO layout of its metadata needs {fifo['total']} "
                f"({fifo_size} x {MD_SIZE}-byte records with the FIFO) or {classic['total']} (one {MD_SIZE_CLASSIC}-"
                "byte record, before the FIFO); not an x86_64 Linux daoBase stream (packed, or another version?)"
            )
        self._size, self._ctime = st.st_size, ctime
        self.shape, self.dtype, self.generation, self.fifo_size = shape, dt, generation, int(fifo_size)
        self.layout, self.n_sem, self._nkw = lay, nsem, nkw
        self._mdsz = lay["md_size"]
        self._md = np.ndarray((), _MD_DTYPE, buffer=mm, offset=0)
        self._slots = list(np.ndarray((self.fifo_size,) + shape, dt, buffer=mm, offset=lay["data"]))
        self.data = self._slots[0]
        self._kw = np.ndarray((nkw,), _KW_DTYPE, buffer=mm, offset=lay["keywords"])
        # each slot's atime.tsfixed.secondlong and the newest-slot index, whole aligned words
        self._atimev = [ctypes.c_int64.from_buffer(mm, k * self._mdsz + _OFF_ATIME_NS) for k in range(self.fifo_size)]
        self._lastv = ctypes.c_uint32.from_buffer(mm, _OFF_LAST) if generation == "fifo" else None
        self._open_semaphores()

    def _open_semaphores(self) -> None:
        names, logname = semaphore_names(self.path, self.n_sem)
        self._sem_addrs, self._semlog_addr = open_semaphores(self._libc, self.name, self.path, self.n_sem)
        addrs = self._sem_addrs
        self._sems = [Semaphore(self._libc, a, f"{self.name}.sem[{i}] ({names[i]})") for i, a in enumerate(addrs)]
        self._semlog = (
            None
            if self._semlog_addr is None
            else Semaphore(self._libc, self._semlog_addr, f"{self.name}.semlog ({logname})")
        )
        all_addrs = addrs + ([self._semlog_addr] if self._semlog_addr is not None else [])
        self._semvals = [ctypes.c_uint32.from_address(a) for a in all_addrs] if FAST_SEMVALUE else None

    def _unmap(self) -> None:
        libc = self._libc
        for a in self._sem_addrs:
            libc.sem_close(a)
        if self._semlog_addr is not None:
            libc.sem_close(self._semlog_addr)
        self._sem_addrs, self._semlog_addr = [], None
        super()._unmap()

    # ---------------------------------------------------------------- builders
    @classmethod
    def open(cls, name: str, directory: str | os.PathLike | None = None, shape=None, dtype=None) -> DaoStream:
        """Map the existing stream ``name``.

        Parameters
        ----------
        name : str
            Stream name (file ``<directory>/<name>.im.shm``), or the file's path.
        directory : str, optional
            Stream directory (default ``/tmp``).
        shape, dtype : optional
            Expected frame shape and datatype; a mismatch raises (expected vs found).  An
            expected ``(n,)`` accepts daoBase's 1-D form ``(n, 1)``.

        Raises
        ------
        StreamNotFound
            No such file (names the stream and the directory).
        StreamMismatch
            Wrong shape or datatype.
        StreamError
            Not a DAO stream this client supports, or its semaphores are missing.
        """
        return cls._open_checked(stream_path(name, directory), _display_name(name), shape, dtype)

    @staticmethod
    def _frame_shape(shape: tuple) -> tuple:
        # daoBase's C reader refuses size[1] = 0: a 1-D stream is (n, 1), as daoShmInit1D makes it
        return (shape[0], 1) if len(shape) == 1 else shape

    @classmethod
    def create(
        cls,
        name: str,
        shape,
        dtype=np.float32,
        directory: str | os.PathLike | None = None,
        n_sem: int = NB_SEM,
        n_keywords: int = 0,
        fifo_size: int = 1,
        generation: str = "fifo",
        mode: int | None = None,
    ) -> DaoStream:
        """Create (or replace) stream ``name`` like ``daoShmImageCreate_FIFO``.

        The semaphores are opened or created and emptied (those numbered ``n_sem`` to 99
        removed, as daoBase does).  An existing file of the same layout (size, shape,
        datatype, ``fifo_size``, ``n_sem``, ``n_keywords``) is rewritten in place, as daoBase
        does, so that a process holding its mapping sees the new frames; but never
        truncated (touching a mapping past a truncated file's end is a SIGBUS) and with every ``write`` flag set
        while it changes.  Otherwise the file is written under a temporary name and renamed
        into place, so no reader maps a half-initialised file.  ``cnt0 = 0``; the newest
        slot is the last one.

        Parameters
        ----------
        shape : tuple of int
            Numpy shape of a frame (1 to 3 axes); a 1-D ``(n,)`` is stored as ``(n, 1)``.
        dtype : numpy dtype-like
            One of :data:`DATATYPES`.
        n_sem, n_keywords : int
            Semaphores (daoBase creates 10) and keyword slots.
        fifo_size : int
            Frames kept (``"fifo"`` generation).
        generation : {"fifo", "classic"}
            File layout (``"classic"``: daoBase before its FIFO).
        mode : int, optional
            Permission bits of the file and of the semaphores (default: daoBase's, ``0o600``
            for the file and ``0o644`` for the semaphores; ``0o666`` lets processes of other
            users open the stream).  Set after creation, so the umask does not narrow
            them; given, they are also set on an existing file or semaphore it reuses.
        """
        shape, dt, code = cls._new_frame(name, shape, dtype)
        if generation == "classic" and fifo_size != 1:
            raise ValueError(f"DAO stream {name!r}: the classic layout keeps one frame (fifo_size {fifo_size})")
        if fifo_size < 1 or not 0 <= n_sem <= 99:
            raise ValueError(f"DAO stream {name!r}: fifo_size {fifo_size} must be >= 1 and n_sem {n_sem} in 0..99")
        path = stream_path(name, directory)
        if len(path.encode()) >= NAME_LEN:
            raise ValueError(f"DAO stream path {path!r} is longer than {NAME_LEN - 1} bytes (the metadata holds it)")
        cls._check_directory(name, path)
        create_semaphores(name, path, n_sem, mode)
        nel = int(np.prod(shape))
        lay = layout(nel * dt.itemsize, fifo_size, n_keywords, generation)
        md_size = lay["md_size"]

        def fill(mm, ino):
            now = time.clock_gettime(time.CLOCK_REALTIME)
            for i in range(fifo_size):
                md = np.ndarray((), _MD_DTYPE, buffer=mm, offset=i * md_size)
                md["name"] = path.encode()
                md["naxis"] = len(shape)
                md["size"] = list(shape) + [0] * (3 - len(shape))
                md["nelement"], md["atype"], md["NBkw"] = nel, code, n_keywords
                md["creation_time"] = md["last_access"] = now
                md["shared"], md["sem"] = 1, (n_sem if i == 0 else 0)
            if generation == "fifo":
                struct.pack_into("<II", mm, _OFF_FIFO_SIZE, fifo_size, fifo_size - 1)
            kw = np.ndarray((n_keywords,), _KW_DTYPE, buffer=mm, offset=lay["keywords"])
            kw["type"] = b"N"

        cls._create_file(
            name,
            path,
            lay["total"],
            fill,
            mode,
            layout_of=lambda buf: _layout_key(buf, generation),
            write_flags=[k * md_size + MD_FIELDS["write"][0] for k in range(fifo_size)],
        )
        return cls(path, _display_name(name), owner=True)

    # ---------------------------------------------------------------- metadata
    def _newest(self) -> tuple[int, int]:
        """(slot, cnt0) of the newest complete frame."""
        cnt0v = self._cnt0v
        if len(cnt0v) == 1:
            return 0, cnt0v[0].value
        # The slot with the highest cnt0, not fifo_last_written: a slot's cnt0 is stored only
        # once its frame is complete (by daoBase after the pointer, by this client before
        # it) and never decreases, so the maximum read slot by slot never goes back in time.
        # Reading the pointer first and then its slot's cnt0 can: a writer that laps the FIFO
        # between the two reads leaves a count newer than the pointer, which a later read
        # (still at the old pointer) undercuts (seen as a repeated cnt0 by a FrameReader).
        cs = [v.value for v in cnt0v]
        c = max(cs)
        return cs.index(c), c

    @property
    def cnt0(self) -> int:
        """Frames written (``cnt0`` of the newest slot)."""
        return self._newest()[1]

    @property
    def atime(self) -> float:
        """Time stamp of the newest frame (s since the epoch, ``CLOCK_REALTIME``)."""
        return self.frame_time_ns() * 1e-9

    def frame_time_ns(self) -> int:
        """Time stamp of the newest frame in ns of :attr:`clock` (``CLOCK_REALTIME``): when its writer wrote it."""
        return self._atimev[self._newest()[0]].value

    @property
    def creation_time(self) -> float:
        """``md.creation_time`` (s since the epoch)."""
        return float(self._md["creation_time"])

    def header(self) -> dict:
        """Every field of the first metadata record as a plain Python value (names as in
        ``IMAGE_METADATA``; ``lastNbArray`` left out), plus the FIFO members when present."""
        out = self._header_fields([k for k in MD_FIELDS if k != "lastNbArray"])
        if self.generation == "fifo":
            out["fifo_size"], out["fifo_last_written"] = struct.unpack_from("<II", self._mm, _OFF_FIFO_SIZE)
        return out

    # --------------------------------------------------------------- frames
    def _next_slot(self) -> tuple[int, int]:
        last = self._lastv.value % self.fifo_size
        return (last + 1) % self.fifo_size, last

    def _stamp(self, slot: int, atime: float | None) -> int:
        # atime.tsfixed.secondlong: ns since the epoch
        ns = time.clock_gettime_ns(time.CLOCK_REALTIME) if atime is None else int(round(atime * 1e9))
        self._atimev[slot].value = ns
        return ns

    def _published(self, slot: int) -> None:
        self._lastv.value = slot

    def write(self, frame, atime: float | None = None) -> int:
        """Write one frame into the next slot and notify readers, like ``daoShmImage2Shm``.

        Parameters
        ----------
        frame : array-like
            Values of the frame's shape (or as many values: a vector fills an ``(n, 1)``
            stream), cast to the stream's dtype.
        atime : float, optional
            Time stamp to store (s since the epoch); default: now (``CLOCK_REALTIME``).

        Returns
        -------
        int
            The new ``cnt0``.
        """
        arr = np.asarray(frame)
        if arr.shape != self.shape and arr.size == math.prod(self.shape):
            arr = arr.reshape(self.shape)
        return super().write(arr, atime)

    def post(self) -> None:
        """Post every semaphore whose value is below 1 (daoBase's ``SEMAPHORE_MAXVAL``), then semlog."""
        sems = self._sems + ([self._semlog] if self._semlog is not None else [])
        vals = self._semvals
        for j, s in enumerate(sems):
            v = vals[j].value if vals is not None else s.value()
            if v < SEM_MAXVAL:
                s.post()

    def claim_semaphore(self, index: int | None = None) -> Semaphore:
        """The semaphore a reader waits on, flushed.

        DAO keeps no record of which reader uses which semaphore: readers of one stream
        (in any process) must use distinct indices.  ``index`` if given; otherwise the
        highest index not yet handed out by this object (9, then 8, ...).

        Raises
        ------
        StreamError
            ``index`` out of range, or every semaphore already handed out.
        """
        self._check()
        if index is not None:
            if not 0 <= int(index) < self.n_sem:
                raise StreamError(
                    f"DAO stream {self.name!r} ({self.path}): semaphore {index} requested, the stream "
                    f"has {self.n_sem} (0..{self.n_sem - 1})"
                )
            i = int(index)
        else:
            free = [j for j in range(self.n_sem - 1, -1, -1) if j not in self._claimed]
            if not free:
                raise StreamError(
                    f"DAO stream {self.name!r} ({self.path}): all {self.n_sem} semaphores already "
                    "handed out to readers of this process"
                )
            i = free[0]
        return self._claim(i)

    # --------------------------------------------------------------- lifecycle
    def is_stale(self) -> bool:
        """True if the file at ``path`` is not the mapped stream any more: removed, replaced
        (another inode or size), or re-created in place (daoBase truncates and rewrites the
        same file: its ``creation_time`` changed; read through the file, not the mapping)."""
        try:
            fd = os.open(self.path, os.O_RDONLY)
        except FileNotFoundError:
            return True
        try:
            st = os.fstat(fd)
            if st.st_ino != self._inode or st.st_size != self._size:
                return True
            raw = os.pread(fd, 8, _OFF_CTIME)
        finally:
            os.close(fd)
        return len(raw) == 8 and struct.unpack("<d", raw)[0] != self._ctime

    def _unlinked(self, path: str) -> None:
        unlink_semaphores(self._libc, path, getattr(self, "n_sem", NB_SEM))

    def _repr_extra(self) -> str:
        return f", generation={self.generation!r}, fifo_size={self.fifo_size}"


def _display_name(name: str) -> str:
    if name.endswith(".im.shm"):
        return os.path.basename(name)[: -len(".im.shm")]
    return name
