"""The monitor's reads of a live telemetry store: committed chunks decoded once, kept in a bounded cache.

:class:`ChunkCache` answers :class:`po4ao.monitor.data.RunData`'s frame reads; a chunk laid out
as the store writes it (zarr v3, chunked along the frames, ``bytes`` [+ ``zstd``]) is decoded
straight from its file (:func:`_decode_chunk`), any other through
:meth:`po4ao.telemetry.store.TelemetryReader.read`.  Nothing here writes.
"""

from __future__ import annotations

import json
import threading
from collections import OrderedDict
from pathlib import Path

import numpy as np

__all__ = ["ChunkCache", "CACHE_BYTES"]

CACHE_BYTES = 128 << 20  # decoded telemetry rows the monitor keeps


class ChunkCache:
    """Decoded telemetry rows, one entry per (episode group, field, zarr chunk), bounded in bytes (LRU).

    What the writer committed never changes (it appends; a dropped chunk is committed as fill
    values; an episode written again gets a new group; a run written again starts its groups
    at another ``t_start_unix``), so the committed rows of a chunk, once decoded, answer every
    later read of them.  A chunk read while partly committed is kept with the rows it had and
    read again when a read needs more.  :meth:`read` answers what
    :meth:`po4ao.telemetry.store.TelemetryReader.read` answers (same values, dtype and shape).

    A chunk it does not hold is decoded from its file directly where the array is laid out as
    :class:`po4ao.telemetry.store.TelemetryStore` writes it (zarr v3, regular chunks along the
    frames only, the ``bytes`` codec with or without ``zstd``): about 30 µs a chunk, where a read
    through zarr costs about 0.6 ms a chunk plus 1 ms a call (at 2500 frames/s the page's reads
    of new frames were most of the monitor's CPU).  Any other layout, and any chunk that does
    not decode as expected, is read through zarr (:meth:`TelemetryReader.read`).

    Parameters
    ----------
    max_bytes : int
        The bound: least recently used chunks go first beyond it.
    """

    def __init__(self, max_bytes: int = CACHE_BYTES):
        self.max_bytes = int(max_bytes)
        self.bytes = 0
        self.hits = self.misses = 0  # chunks served from the cache / decoded
        self.direct = 0  # chunks decoded from their file (the rest of the misses: through zarr)
        self._chunks: OrderedDict = OrderedDict()
        self._layouts: dict = {}
        self._lock = threading.Lock()

    @staticmethod
    def _ident(e: dict) -> tuple:
        return (e["group"], e.get("t_start_unix"))

    def _layout(self, tel, e: dict, field: str):
        """How ``field``'s chunks lie on disk (a dict), False where only zarr reads them, None: unreadable.

        Read once per (group, field): the writer fixes an array's metadata when the episode begins.
        """
        key = (self._ident(e), field)
        if key in self._layouts:
            return self._layouts[key]
        d = tel.root / e["group"] / field
        try:
            meta = json.loads((d / "zarr.json").read_text())
        except (OSError, ValueError):
            return None  # not (yet) there: TelemetryReader.read says why
        lay = _direct_layout(meta, d)
        if lay is False:
            try:  # the chunk length through zarr, to keep the cache aligned on its chunks
                from ..telemetry.store import _zarr

                lay = {"size": int(_zarr().open_array(str(d), mode="r").chunks[0]), "zarr": True}
            except Exception:
                return None
        if len(self._layouts) > 4096:
            self._layouts.clear()
        self._layouts[key] = lay
        return lay

    def clear(self) -> None:
        with self._lock:
            self._chunks.clear()
            self.bytes = 0

    def read(self, tel, e: dict, field: str, start: int = 0, stop: int | None = None) -> np.ndarray:
        """Committed frames ``[start, stop)`` of ``field`` in episode entry ``e`` (``tel.read(e, field, start, stop)``)."""
        n = int(e["frames"])
        stop = n if stop is None else min(int(stop), n)
        start = max(0, min(int(start), stop))
        if field not in e["fields"] or start >= stop:
            return tel.read(e, field, start, stop)  # the reader's error, or its empty answer
        lay = self._layout(tel, e, field)
        if lay is None:
            return tel.read(e, field, start, stop)
        size = lay["size"]
        ident = self._ident(e)
        first, last = start // size, (stop - 1) // size
        parts, missing = {}, []
        with self._lock:
            for c in range(first, last + 1):
                got = self._chunks.get((ident, field, c))
                if got is not None and len(got) >= min(stop - c * size, size):
                    self._chunks.move_to_end((ident, field, c))
                    parts[c] = got
                else:
                    missing.append(c)
            self.hits += len(parts)
            self.misses += len(missing)
        fresh = {}
        if not lay.get("zarr"):
            try:
                for c in missing:
                    fresh[c] = _decode_chunk(lay, c)[: min(size, n - c * size)]
                self.direct += len(missing)
            except Exception:  # a chunk being replaced, a codec surprise: zarr reads them
                fresh = {}
        if missing and not fresh:  # one read through zarr, first missing chunk to the committed end of the last
            lo, hi = missing[0] * size, min((missing[-1] + 1) * size, n)
            block = tel.read(e, field, lo, hi)
            fresh = {c: block[c * size - lo : min((c + 1) * size, n) - lo] for c in range(missing[0], missing[-1] + 1)}
        with self._lock:
            for c, rows in fresh.items():
                rows = rows.copy()
                rows.flags.writeable = False
                parts[c] = rows
                self._put((ident, field, c), rows)
        out = [parts[c][max(start - c * size, 0) : stop - c * size] for c in range(first, last + 1)]
        return out[0] if len(out) == 1 else np.concatenate(out, axis=0)

    def _put(self, key, rows: np.ndarray) -> None:
        old = self._chunks.pop(key, None)
        if old is not None:
            self.bytes -= old.nbytes
        if rows.nbytes > self.max_bytes:
            return
        self._chunks[key] = rows
        self.bytes += rows.nbytes
        while self.bytes > self.max_bytes:
            _, v = self._chunks.popitem(last=False)
            self.bytes -= v.nbytes

    def tail(self, tel, field: str, n: int, phases=None) -> np.ndarray:
        """The last ``n`` committed frames of ``field`` across episodes, newest last (``tel.tail``)."""
        parts, left = [], int(n)
        for e in reversed(tel.episodes()):
            if left <= 0:
                break
            if (phases is not None and e["phase"] not in phases) or field not in e["fields"] or not e["frames"]:
                continue
            k = min(left, e["frames"])
            parts.append(self.read(tel, e, field, e["frames"] - k))
            left -= k
        if not parts:
            return np.zeros((0,))
        return np.concatenate(parts[::-1], axis=0)


def _direct_layout(meta: dict, d: Path):
    """The chunk layout of a zarr v3 array's metadata where :func:`_decode_chunk` reads it, else False."""
    try:
        if meta.get("zarr_format") != 3 or meta.get("node_type") != "array" or meta.get("storage_transformers"):
            return False
        grid, keys = meta["chunk_grid"], meta["chunk_key_encoding"]
        shape, chunk = list(meta["shape"]), list(grid["configuration"]["chunk_shape"])
        if grid["name"] != "regular" or keys["name"] != "default" or shape[1:] != chunk[1:] or chunk[0] < 1:
            return False  # chunked along the frames only, as the store writes
        codecs = meta["codecs"]
        names = [c["name"] for c in codecs]
        if names not in (["bytes"], ["bytes", "zstd"]):
            return False
        endian = (codecs[0].get("configuration") or {}).get("endian", "little")
        dtype = np.dtype(meta["data_type"]).newbyteorder("<" if endian == "little" else ">")
        if dtype.kind not in "fiub":
            return False
        fill = meta.get("fill_value")
        if dtype.kind == "f":
            fill = {"NaN": np.nan, "Infinity": np.inf, "-Infinity": -np.inf}.get(fill, fill)
            if isinstance(fill, str):
                return False  # a hex-coded fill: not written by the store
        sep = (keys.get("configuration") or {}).get("separator", "/")
    except (KeyError, TypeError, ValueError, IndexError):
        return False
    return {
        "size": int(chunk[0]),
        "tail": tuple(int(x) for x in chunk[1:]),
        "dtype": dtype,
        "fill": fill,
        "zstd": len(names) == 2,
        "dir": d,
        "sep": str(sep),
    }


def _decode_chunk(lay: dict, c: int) -> np.ndarray:
    """Chunk ``c`` of an array of layout ``lay`` (a chunk with no file: all fill, as zarr reads it)."""
    shape = (lay["size"], *lay["tail"])
    try:
        raw = (lay["dir"] / lay["sep"].join(["c", str(c)] + ["0"] * len(lay["tail"]))).read_bytes()
    except FileNotFoundError:
        return np.full(shape, lay["fill"], dtype=lay["dtype"].newbyteorder("="))
    if lay["zstd"]:
        from numcodecs.zstd import Zstd

        raw = Zstd().decode(raw)
    a = np.frombuffer(raw, dtype=lay["dtype"])
    if a.size != int(np.prod(shape)):
        raise ValueError(f"chunk {c}: {a.size} values, expected {shape}")
    return a.reshape(shape).astype(lay["dtype"].newbyteorder("="), copy=False)
