"""Run directories: resolved config, per-episode metrics, atomic checkpoints, resume.

Layout of a run directory::

    config.toml        resolved PO4AO config + scenario (written at start)
    metrics.jsonl      one JSON object per episode (appended, flushed)
    checkpoint.pt      models, optimisers, buffers, RNG and loop state (atomic)
    learning_curve.png the paper's Fig. 4 for this run
    summary.json/.md   final comparison with the best-gain integrator
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path

import torch

__all__ = ["atomic_write_text", "atomic_torch_save", "load_checkpoint_file", "CheckpointError", "RunDir"]


class CheckpointError(RuntimeError):
    """A checkpoint is missing, corrupt or does not match this run."""


def _atomic(path: Path, write) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)  # readers see the old file or the new one, never half of one
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def atomic_write_text(path: str | Path, text: str) -> None:
    """Write ``text`` to ``path`` atomically."""
    _atomic(Path(path), lambda f: f.write(text.encode()))


def atomic_torch_save(obj, path: str | Path) -> None:
    """``torch.save`` to ``path`` atomically (temporary file + rename)."""
    _atomic(Path(path), lambda f: torch.save(obj, f))


def load_checkpoint_file(path: str | Path) -> dict:
    """Load a torch checkpoint, turning every failure into a :class:`CheckpointError` naming the file."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: checkpoint not found")
    try:
        obj = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as e:  # truncated, not a torch file, unpickling error...
        raise CheckpointError(f"{path}: corrupt or unreadable checkpoint ({type(e).__name__}: {e})") from None
    if not isinstance(obj, dict):
        raise CheckpointError(f"{path}: not a po4ao checkpoint (got {type(obj).__name__})")
    return obj


class RunDir:
    """A run directory (created if missing)."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.path.mkdir(parents=True, exist_ok=True)

    @property
    def config_path(self) -> Path:
        return self.path / "config.toml"

    @property
    def metrics_path(self) -> Path:
        return self.path / "metrics.jsonl"

    @property
    def checkpoint_path(self) -> Path:
        return self.path / "checkpoint.pt"

    def write_config(self, text: str) -> None:
        atomic_write_text(self.config_path, text)

    def append_metrics(self, row: dict) -> None:
        """Append one JSON line and flush (a crash loses at most the current episode)."""
        with open(self.metrics_path, "a") as f:
            f.write(json.dumps(row) + "\n")
            f.flush()

    def read_metrics(self) -> list[dict]:
        if not self.metrics_path.exists():
            return []
        rows = []
        for i, line in enumerate(self.metrics_path.read_text().splitlines()):
            if line.strip():
                try:
                    rows.append(json.loads(line))
                except json.JSONDecodeError as e:
                    raise CheckpointError(f"{self.metrics_path}: line {i + 1} is not JSON ({e})") from None
        return rows

    def truncate_metrics(self, n_rows: int) -> None:
        """Keep the first ``n_rows`` rows (resume drops rows written after the last checkpoint)."""
        rows = self.read_metrics()[:n_rows]
        atomic_write_text(self.metrics_path, "".join(json.dumps(r) + "\n" for r in rows))

    def save_checkpoint(self, state: dict) -> None:
        atomic_torch_save(state, self.checkpoint_path)

    def load_checkpoint(self) -> dict:
        return load_checkpoint_file(self.checkpoint_path)
