"""POSIX semaphores (``sem_t`` living in shared memory) through ctypes.

ImageStreamIO v2 and DAO keep their semaphores in memory shared between processes:
ISIO as unnamed process-shared ``sem_t`` inside the stream file, DAO as named
semaphores (``sem_open``).  Both are driven through the same libc calls, which
ctypes makes with the GIL released, so a thread blocked in :meth:`Semaphore.wait`
does not stall the other Python threads (the training thread).

Nothing is loaded at import time: :class:`Libc` opens the C library when built.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import errno
import os
import platform
import time

__all__ = ["Libc", "Semaphore", "SEM_T_SIZE", "FAST_SEMVALUE"]

SEM_T_SIZE = 32
"""``sizeof(sem_t)`` on x86_64 glibc (and aarch64): the stride of ISIO's semaphore array."""

FAST_SEMVALUE = (
    platform.system() == "Linux" and platform.machine() in ("x86_64", "aarch64") and platform.libc_ver()[0] == "glibc"
)
"""A semaphore's value can be read from memory: glibc's ``sem_t`` with 64-bit atomics keeps it
in the low 32 bits of its first word (x86_64, aarch64).  Writers read every value before each
post this way instead of one ``sem_getvalue`` call per semaphore."""


class _Timespec(ctypes.Structure):
    _fields_ = [("tv_sec", ctypes.c_long), ("tv_nsec", ctypes.c_long)]


class Libc:
    """The semaphore functions of the C library (glibc >= 2.34: libc; older: libpthread).

    Raises
    ------
    OSError
        No C library with ``sem_timedwait`` can be loaded (not Linux/glibc).
    """

    def __init__(self):
        names = ["libc.so.6", ctypes.util.find_library("c"), "libpthread.so.0", ctypes.util.find_library("pthread")]
        lib = None
        for name in names:
            if not name:
                continue
            try:
                cand = ctypes.CDLL(name, use_errno=True)
                cand.sem_timedwait  # noqa: B018 - probe
                lib = cand
                break
            except (OSError, AttributeError):
                continue
        if lib is None:
            raise OSError(
                "po4ao.rtc needs POSIX semaphores: no C library with sem_timedwait "
                f"(tried {', '.join(n for n in names if n)})"
            )
        vp = ctypes.c_void_p
        for name, args, res in (
            ("sem_init", [vp, ctypes.c_int, ctypes.c_uint], ctypes.c_int),
            ("sem_destroy", [vp], ctypes.c_int),
            ("sem_post", [vp], ctypes.c_int),
            ("sem_wait", [vp], ctypes.c_int),
            ("sem_trywait", [vp], ctypes.c_int),
            ("sem_timedwait", [vp, ctypes.POINTER(_Timespec)], ctypes.c_int),
            ("sem_getvalue", [vp, ctypes.POINTER(ctypes.c_int)], ctypes.c_int),
            ("sem_open", [ctypes.c_char_p, ctypes.c_int, ctypes.c_uint, ctypes.c_uint], vp),
            ("sem_close", [vp], ctypes.c_int),
            ("sem_unlink", [ctypes.c_char_p], ctypes.c_int),
        ):
            f = getattr(lib, name)
            f.argtypes, f.restype = args, res
            setattr(self, name, f)
        self.lib = lib


class Semaphore:
    """A POSIX semaphore at a fixed address (in a mapped stream file, or from ``sem_open``).

    Parameters
    ----------
    libc : Libc
        The loaded C library.
    address : int
        Address of the ``sem_t``; it must stay mapped while this object is used.
    label : str
        Used in error messages (stream and index).
    """

    __slots__ = ("_libc", "_addr", "label", "_ts", "_val")

    def __init__(self, libc: Libc, address: int, label: str = "semaphore"):
        self._libc, self._addr, self.label = libc, ctypes.c_void_p(address), label
        self._ts = _Timespec()
        self._val = ctypes.c_int(0)

    def _raise(self, what: str):
        e = ctypes.get_errno()
        raise OSError(e, f"{what} on {self.label}: {os.strerror(e)}")

    def init(self, value: int = 0, shared: bool = True) -> None:
        """``sem_init(sem, pshared, value)`` (only the creator of an ISIO stream does this)."""
        if self._libc.sem_init(self._addr, 1 if shared else 0, int(value)) != 0:
            self._raise("sem_init")

    def destroy(self) -> None:
        """``sem_destroy``."""
        self._libc.sem_destroy(self._addr)

    def post(self) -> None:
        """``sem_post``."""
        if self._libc.sem_post(self._addr) != 0:
            self._raise("sem_post")

    def value(self) -> int:
        """``sem_getvalue``: queued posts (>= 0)."""
        if self._libc.sem_getvalue(self._addr, ctypes.byref(self._val)) != 0:
            self._raise("sem_getvalue")
        return max(0, int(self._val.value))

    def trywait(self) -> bool:
        """``sem_trywait``: True if a post was taken, False if there was none."""
        if self._libc.sem_trywait(self._addr) == 0:
            return True
        e = ctypes.get_errno()
        if e in (errno.EAGAIN, errno.EINTR):
            return False
        self._raise("sem_trywait")

    def drain(self) -> int:
        """Take every queued post; returns how many."""
        n = 0
        while self.trywait():
            n += 1
        return n

    def wait(self, timeout_s: float | None) -> bool:
        """Wait for a post at most ``timeout_s`` seconds (None: forever).

        ``sem_timedwait`` against ``CLOCK_REALTIME``, with the GIL released; a signal
        (EINTR) resumes the wait towards the same deadline.

        Returns
        -------
        bool
            True if a post was taken, False on timeout.
        """
        lib = self._libc
        if timeout_s is None:
            while lib.sem_wait(self._addr) != 0:
                if ctypes.get_errno() != errno.EINTR:
                    self._raise("sem_wait")
            return True
        deadline = time.clock_gettime(time.CLOCK_REALTIME) + max(0.0, float(timeout_s))
        sec = int(deadline)
        self._ts.tv_sec, self._ts.tv_nsec = sec, min(999_999_999, int((deadline - sec) * 1e9))
        while True:
            if lib.sem_timedwait(self._addr, ctypes.byref(self._ts)) == 0:
                return True
            e = ctypes.get_errno()
            if e == errno.ETIMEDOUT:
                return False
            if e != errno.EINTR:
                self._raise("sem_timedwait")
