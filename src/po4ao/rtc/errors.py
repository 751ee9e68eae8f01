"""The stream errors and the layout check, shared by the stream interface and both ports.

A module of their own so that :mod:`po4ao.rtc.stream` (which opens either port) and the
ports (:mod:`po4ao.rtc.isio`, :mod:`po4ao.rtc.dao`, :mod:`po4ao.rtc._mapped`, which raise
them) import them without importing each other; :mod:`po4ao.rtc.stream` re-exports them.
"""

from __future__ import annotations

import numpy as np

__all__ = ["StreamError", "StreamNotFound", "StreamMismatch", "StreamTimeout", "check_layout"]


class StreamError(RuntimeError):
    """A shared-memory stream is unusable; the message names the stream and its file."""


class StreamNotFound(StreamError, FileNotFoundError):
    """The stream's file does not exist."""


class StreamMismatch(StreamError, ValueError):
    """The stream exists but its shape or datatype is not the expected one."""


class StreamTimeout(StreamError, TimeoutError):
    """No new frame within the timeout (the writer went silent)."""


def check_layout(stream, shape=None, dtype=None) -> None:
    """Raise :class:`StreamMismatch` (expected vs found) if ``stream`` is not ``shape``/``dtype``.

    Parameters
    ----------
    stream : a stream of either port
    shape : tuple of int, optional
        Expected numpy shape of a frame; a 1-D expectation ``(n,)`` also accepts any shape
        with ``n`` elements whose other axes are 1 (``(1, n)`` or ``(n, 1)``).
    dtype : numpy dtype-like, optional
    """
    if dtype is not None and np.dtype(dtype) != stream.dtype:
        raise StreamMismatch(
            f"stream {stream.name!r} ({stream.path}): datatype {stream.dtype} found, {np.dtype(dtype)} expected"
        )
    if shape is not None:
        shape = tuple(int(s) for s in shape)
        found = tuple(stream.shape)
        squeezed = tuple(s for s in found if s != 1) or (1,)
        ok = found == shape or (len(shape) == 1 and squeezed == shape)
        if not ok:
            raise StreamMismatch(f"stream {stream.name!r} ({stream.path}): shape {found} found, {shape} expected")
