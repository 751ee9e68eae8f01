"""JSON for the monitor: values made JSON-safe, and the rows of a growing JSON-lines file.

The monitor answers every panel in JSON, where NaN and infinity are not numbers: they become
``null``.  :class:`JsonlTail` follows a run's metrics.jsonl as the run appends to it.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

__all__ = ["JsonlTail"]


def _finite(x):
    """A float for JSON (None for NaN/inf), recursively through lists."""
    if isinstance(x, (list, tuple)):
        return [_finite(v) for v in x]
    try:
        f = float(x)
    except (TypeError, ValueError):
        return None
    return f if math.isfinite(f) else None


def _arr(a, digits: int = 6) -> list:
    """An array as nested lists with NaN/inf -> None, rounded to ``digits`` significant digits."""
    a = np.asarray(a, dtype=float)
    flat = [float(f"{v:.{digits}g}") if math.isfinite(v) else None for v in a.ravel().tolist()]
    if a.ndim <= 1:
        return flat
    step = a.shape[-1]
    rows = [flat[i : i + step] for i in range(0, len(flat), step)]
    for d in reversed(a.shape[1:-1]):
        rows = [rows[i : i + d] for i in range(0, len(rows), d)]
    return rows


class JsonlTail:
    """Rows of a growing JSON-lines file, read incrementally.

    A last line without its newline is not parsed until the newline arrives; a line that does
    not parse is skipped (counted in :attr:`bad_lines`); a file that got shorter than what was
    read (the run was started again with ``--overwrite``) is read again from the start.
    """

    def __init__(self, path):
        self.path = Path(path)
        self.rows: list[dict] = []
        self.offset = 0
        self.bad_lines = 0
        self._partial = b""
        self._ino = None

    def poll(self) -> bool:
        """Read what was appended; True when rows were added (or the file was replaced)."""
        try:
            st = self.path.stat()
        except FileNotFoundError:
            if self.rows or self.offset:
                self.__init__(self.path)
                return True
            return False
        replaced = self._ino is not None and (st.st_ino != self._ino or st.st_size < self.offset)
        if replaced:
            self.rows, self.offset, self._partial, self.bad_lines = [], 0, b"", 0
        self._ino = st.st_ino
        if st.st_size == self.offset:
            return replaced
        with open(self.path, "rb") as f:
            f.seek(self.offset)
            data = f.read(st.st_size - self.offset)
        self.offset += len(data)
        data = self._partial + data
        *lines, self._partial = data.split(b"\n")
        added = False
        for line in lines:
            if not line.strip():
                continue
            try:
                row = json.loads(line)
            except ValueError:
                self.bad_lines += 1
                continue
            if isinstance(row, dict):
                self.rows.append(row)
                added = True
        return added or replaced


def _finite_rows(rows):
    return [{k: (_finite(v) if isinstance(v, float) else v) for k, v in r.items()} for r in rows]
