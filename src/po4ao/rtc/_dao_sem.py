"""The named POSIX semaphores of a DAO stream: their names, opening, creation and removal.

daoBase wakes a stream's readers with named semaphores (``sem_open``; on Linux the files
``/dev/shm/sem.<local>_semNN``), ``<local>`` being the stream file's name up to its first
``.``: ``<local>_sem00`` ... ``<local>_semNN`` (``md.sem`` of them, :data:`NB_SEM` by
default) and ``<local>_semlog``.  The stream itself, and how writers post and readers
claim these semaphores, is :mod:`po4ao.rtc.dao`, which re-exports the public names here.
"""

from __future__ import annotations

import ctypes
import errno
import os

from ._posix import Libc, Semaphore
from .errors import StreamError

__all__ = [
    "NB_SEM",
    "SEM_MAXVAL",
    "SEM_MODE",
    "local_name",
    "semaphore_names",
    "open_semaphores",
    "create_semaphores",
    "unlink_semaphores",
]

NB_SEM = 10
"""Semaphores daoBase creates per stream."""
SEM_MAXVAL = 1
"""daoBase's ``SEMAPHORE_MAXVAL``: a writer posts a semaphore only while its value is below it."""
SEM_MODE = 0o644
"""Permission bits of the named semaphores daoBase creates."""

_O_CREAT = getattr(os, "O_CREAT", 0o100)
_SEM_FAILED = ctypes.c_void_p(-1).value


def local_name(path: str) -> str:
    """The semaphores' stem: the file name up to its first ``.``."""
    base = os.path.basename(path)
    stem = base.split(".")[0]
    if not stem:
        raise ValueError(f"DAO stream file {path!r}: its name must not start with '.' (expected <name>.im.shm)")
    return stem


def semaphore_names(path: str, n_sem: int = NB_SEM) -> tuple[list[str], str]:
    """The ``sem_open`` names of a stream's semaphores and of its log semaphore."""
    stem = local_name(path)
    return [f"/{stem}_sem{i:02d}" for i in range(n_sem)], f"/{stem}_semlog"


def _sem_open(libc: Libc, name: str, create: bool, mode: int = SEM_MODE):
    """``sem_open`` (``create``: ``O_CREAT``) -> (handle or None, errno)."""
    flags = _O_CREAT if create else 0
    addr = libc.sem_open(name.encode(), flags, mode, 0)
    if addr in (None, 0, _SEM_FAILED):
        return None, ctypes.get_errno()
    return addr, 0


def _sem_create(libc: Libc, stream: str, name: str, mode: int, force_mode: bool):
    """Open named semaphore ``name``, creating it if missing; a new one (or any, with
    ``force_mode``) gets the permission bits ``mode``, not narrowed by the umask."""
    addr = libc.sem_open(name.encode(), _O_CREAT | os.O_EXCL, mode, 0)
    created = addr not in (None, 0, _SEM_FAILED)
    if not created:
        err = ctypes.get_errno()
        if err == errno.EEXIST:  # reused as it is, like daoBase's sem_open(O_CREAT)
            addr, err = _sem_open(libc, name, create=False)
        if addr in (None, 0, _SEM_FAILED):
            raise StreamError(f"DAO stream {stream!r}: cannot create semaphore {name}: {os.strerror(err)}")
    if created or force_mode:
        f = f"/dev/shm/sem.{name[1:]}"  # glibc's named semaphores (Linux); elsewhere the mode stays sem_open's
        try:
            os.chmod(f, mode)
        except FileNotFoundError:
            pass
        except OSError as e:
            libc.sem_close(addr)
            raise StreamError(
                f"DAO stream {stream!r}: cannot set the mode of semaphore {name} ({f}) to {mode:o}: {e.strerror}"
            ) from e
    return addr


def open_semaphores(libc: Libc, stream: str, path: str, n_sem: int) -> tuple[list[int], int | None]:
    """Open the semaphores of an existing stream, as a reader or writer of it does.

    Parameters
    ----------
    libc : Libc
    stream : str
        Stream name (for the messages).
    path : str
        The stream file (its name gives the semaphores' names, :func:`semaphore_names`).
    n_sem : int
        Semaphores of the stream (``md[0].sem``).

    Returns
    -------
    addrs : list of int
        The ``sem_open`` handles of semaphores 0 to ``n_sem - 1``.
    semlog : int or None
        The handle of the log semaphore; None if it is missing (optional, like daoBase's reader).

    Raises
    ------
    StreamError
        One of the ``n_sem`` semaphores cannot be opened (those opened before are closed).
    """
    names, logname = semaphore_names(path, n_sem)
    addrs = []
    for i, nm in enumerate(names):
        a, err = _sem_open(libc, nm, create=False)
        if a is None:
            for b in addrs:
                libc.sem_close(b)
            raise StreamError(
                f"DAO stream {stream!r} ({path}): semaphore {nm} ({i} of {n_sem}) "
                f"cannot be opened: {os.strerror(err)} (on Linux: /dev/shm/sem.{nm[1:]}; was the "
                "stream created on this machine, by a running writer?)"
            )
        addrs.append(a)
    semlog, _ = _sem_open(libc, logname, create=False)
    return addrs, semlog


def create_semaphores(stream: str, path: str, n_sem: int, mode: int | None) -> None:
    """Open or create a new stream's ``n_sem`` semaphores and its log semaphore, emptied,
    and remove those numbered ``n_sem`` to 99, as ``daoShmImageCreate`` does.

    Parameters
    ----------
    stream : str
        Stream name (for the messages).
    path : str
        The stream file.
    n_sem : int
        Semaphores to keep (0 to 99).
    mode : int, optional
        Permission bits of the semaphores, also set on those reused (default: :data:`SEM_MODE`,
        on new ones only).

    Raises
    ------
    StreamError
        A semaphore cannot be created, or its mode set.
    """
    libc = Libc()
    sem_mode = SEM_MODE if mode is None else int(mode)
    names, logname = semaphore_names(path, 99)
    for i, nm in enumerate(names + [logname]):
        if i < n_sem or nm == logname:
            a = _sem_create(libc, stream, nm, sem_mode, mode is not None)
            Semaphore(libc, a, nm).drain()
            libc.sem_close(a)
        else:
            libc.sem_unlink(nm.encode())  # readers of daoBase count semaphores until one is missing


def unlink_semaphores(libc: Libc, path: str, n_sem: int) -> None:
    """Remove a stream's ``n_sem`` semaphores and its log semaphore (the stream destroyed)."""
    names, logname = semaphore_names(path, n_sem)
    for nm in names + [logname]:
        libc.sem_unlink(nm.encode())
