"""Run directories: resolved config, per-episode metrics, atomic checkpoints, locks, resume.

Layout of a run directory::

    config.toml        resolved PO4AO config + scenario (written at start, updated when resolved)
    metrics.jsonl      one JSON object per episode (appended, flushed)
    checkpoint.pt      models, optimisers, buffers, RNG and loop state (atomic)
    gain_scan.json     the integrator gain scan
    integrator.json    the best-gain integrator on the same turbulence (keyed on what it depends on)
    learning_curve.png the paper's Fig. 4 for this run
    summary.json/.md   final comparison with the best-gain integrator
    .lock              held (``flock``) by the process running in the directory: who and since when

Guarantees (docs/reliability.md): files are replaced atomically (temporary file, fsync,
rename) with the umask's permissions; checkpoints load with ``torch.load(weights_only=True)``
(no code runs from a crafted file); a directory is used by one process at a time; a torn
last metrics line (a crash mid-append) is dropped on resume.
"""

from __future__ import annotations

import errno
import json
import math
import os
import socket
import tempfile
import time
from pathlib import Path

import torch

__all__ = [
    "atomic_write_text",
    "atomic_torch_save",
    "load_checkpoint_file",
    "CheckpointError",
    "RunDir",
    "RunDirError",
    "RUN_FILES",
    "json_safe",
]

RUN_FILES = (
    "config.toml",
    "metrics.jsonl",
    "checkpoint.pt",
    "gain_scan.json",
    "integrator.json",
    "learning_curve.png",
    "summary.json",
    "summary.md",
)
"""Files po4ao writes in a run directory (``--overwrite`` removes exactly these)."""


class CheckpointError(RuntimeError):
    """A checkpoint is missing, corrupt, unsafe or does not match this run."""


class RunDirError(RuntimeError):
    """A run directory cannot be used as asked (not empty, missing, locked, not writable)."""


def _umask() -> int:
    m = os.umask(0)
    os.umask(m)
    return m


def _atomic(path: Path, write) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600; a result file is as readable as any other
        os.replace(tmp, path)  # readers see the old file or the new one, never half of one
    except BaseException as e:
        Path(tmp).unlink(missing_ok=True)
        if isinstance(e, (KeyboardInterrupt, SystemExit)):
            raise
        if isinstance(e, OSError):
            if e.errno == errno.ENOSPC:
                raise OSError(e.errno, f"no space left on device writing {path}; the previous file is intact") from None
            if e.errno == errno.EFBIG:
                raise OSError(
                    e.errno, f"file too large writing {path} (a file-size limit); the previous file is intact"
                ) from None
            raise OSError(
                e.errno, f"{path}: could not write ({e.strerror or e}); the previous file is intact"
            ) from None
        if isinstance(e, RuntimeError) and _torch_write_failure(e):
            # torch.save reports a full disk (or a file-size limit) as a RuntimeError of its own, whose text
            # ("[enforce fail at inline_container.cc:...] unexpected pos ...") says nothing to a user
            raise OSError(
                errno.ENOSPC,
                f"no space left on device writing {path} (or a file-size limit reached); the previous file is intact",
            ) from None
        raise OSError(f"{path}: could not write ({type(e).__name__}: {e}); the previous file is intact") from None


def _torch_write_failure(e: RuntimeError) -> bool:
    """``e`` is torch's serializer failing to write its file (what a full disk looks like from ``torch.save``)."""
    text = str(e)
    return any(m in text for m in ("inline_container", "unexpected pos", "PytorchStreamWriter", "file write failed"))


def atomic_write_text(path: str | Path, text: str) -> None:
    """Write ``text`` to ``path`` atomically."""
    _atomic(Path(path), lambda f: f.write(text.encode()))


def atomic_torch_save(obj, path: str | Path) -> None:
    """``torch.save`` to ``path`` atomically (temporary file + rename)."""
    _atomic(Path(path), lambda f: torch.save(obj, f))


def load_checkpoint_file(path: str | Path) -> dict:
    """Load a torch checkpoint safely (``weights_only=True``); every failure is a :class:`CheckpointError`.

    Only tensors and plain containers/numbers/strings load: a file that needs arbitrary
    unpickling (e.g. crafted to run code) is refused.
    """
    path = Path(path)
    if path.is_dir():
        raise CheckpointError(f"{path}: is a directory, not a checkpoint file")
    if not path.is_file():
        raise CheckpointError(f"{path}: checkpoint not found")
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # truncated, not a torch file, or it needs unsafe unpickling
        text = str(e)
        # the safe unpickler names the global it refused ("unsupported GLOBAL posix.system ..."); anything
        # else (random bytes, a truncated file, an empty one) is damage, not an attack
        lines = [ln.strip() for ln in text.splitlines() if ln.strip()]
        glob = next((ln for ln in lines if "GLOBAL" in ln or "Unsupported global" in ln), None)
        if glob is not None:
            what, msg = "unsafe checkpoint (it needs arbitrary code to load; refused, nothing ran)", glob
        else:
            what = "corrupt or unreadable checkpoint (truncated, or not a torch file)"
            boiler = (
                "Weights only load failed",
                "Please file an issue",
                "Check the documentation",
                "Re-running",
                "In PyTorch 2.6",
            )
            msg = next((ln for ln in lines if not ln.startswith(boiler)), lines[0] if lines else "")
            msg = msg or type(e).__name__
        raise CheckpointError(f"{path}: {what} ({type(e).__name__}: {msg[:200]})") from None
    if not isinstance(obj, dict):
        raise CheckpointError(f"{path}: not a po4ao checkpoint (got {type(obj).__name__})")
    return obj


class RunDir:
    """A run directory.

    Parameters
    ----------
    path : str or Path
    create : bool
        Create the directory if missing (a new run); False for reading an existing one
        (``--resume``, ``--pretrained``, ``export-onnx``): a mistyped path is an error, not
        a new empty directory.
    """

    def __init__(self, path: str | Path, create: bool = True):
        self.path = Path(path)
        if self.path.exists() and not self.path.is_dir():
            raise RunDirError(f"{self.path}: exists and is not a directory")
        if create:
            try:
                self.path.mkdir(parents=True, exist_ok=True)
            except OSError as e:
                raise RunDirError(f"{self.path}: cannot create the run directory ({e.strerror or e})") from None
        elif not self.path.is_dir():
            raise RunDirError(f"{self.path}: no such run directory")
        self._lock_fd: int | None = None

    @property
    def config_path(self) -> Path:
        return self.path / "config.toml"

    @property
    def metrics_path(self) -> Path:
        return self.path / "metrics.jsonl"

    @property
    def checkpoint_path(self) -> Path:
        return self.path / "checkpoint.pt"

    @property
    def lock_path(self) -> Path:
        return self.path / ".lock"

    # ------------------------------------------------------------------ state
    def po4ao_files(self) -> list[Path]:
        """po4ao's files present in the directory."""
        return [self.path / f for f in RUN_FILES if (self.path / f).exists()]

    def clear(self) -> None:
        """Remove po4ao's files (``--overwrite``); anything else in the directory stays."""
        for f in self.po4ao_files():
            f.unlink()

    def clean_temporaries(self) -> list[Path]:
        """Remove ``.<file>.*.tmp`` left by a process killed mid-write (call with the lock held)."""
        gone = []
        for f in self.path.glob(".*.tmp"):
            try:
                f.unlink()
                gone.append(f)
            except OSError:
                pass
        return gone

    # ------------------------------------------------------------------ lock
    def lock(self, what: str = "po4ao run") -> None:
        """Take the directory's lock (non-blocking); :class:`RunDirError` names the holder."""
        import fcntl

        fd = os.open(self.lock_path, os.O_RDWR | os.O_CREAT, 0o666 & ~_umask())
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 4096, 0).decode(errors="replace").strip() or "another process"
            os.close(fd)
            raise RunDirError(f"{self.path} is in use by {holder}; wait for it to finish or stop it") from None
        info = f"PID {os.getpid()} on {socket.gethostname()} ({what}, since {time.strftime('%Y-%m-%d %H:%M:%S')})"
        os.ftruncate(fd, 0)
        os.pwrite(fd, info.encode(), 0)
        self._lock_fd = fd

    def unlock(self) -> None:
        if self._lock_fd is not None:
            import fcntl

            try:
                os.ftruncate(self._lock_fd, 0)
                fcntl.flock(self._lock_fd, fcntl.LOCK_UN)
            finally:
                os.close(self._lock_fd)
                self._lock_fd = None

    # ------------------------------------------------------------------ files
    def write_config(self, text: str) -> None:
        atomic_write_text(self.config_path, text)

    def append_metrics(self, row: dict) -> None:
        """Append one JSON line and flush (a crash loses at most the current episode)."""
        line = json.dumps(json_safe(row), allow_nan=False)
        try:
            with open(self.metrics_path, "a") as f:
                f.write(line + "\n")
                f.flush()
        except OSError as e:  # a full disk: name the file (a torn last line is dropped on resume)
            what = "no space left on device" if e.errno == errno.ENOSPC else (e.strerror or str(e))
            raise OSError(e.errno, f"{what} writing {self.metrics_path}") from None

    def read_metrics(self, tolerate_torn_tail: bool = False) -> list[dict]:
        """The metrics rows.

        A last line without its newline (a crash in the middle of an append) is dropped when
        ``tolerate_torn_tail`` (resume: that row lies after the checkpoint anyway); any other
        unreadable line is a :class:`CheckpointError` naming the file and the line.
        """
        if not self.metrics_path.exists():
            return []
        raw = self.metrics_path.read_bytes()
        try:
            text = raw.decode()
        except UnicodeDecodeError as e:
            try:
                if not tolerate_torn_tail:
                    raise
                text = raw[: raw.rfind(b"\n") + 1].decode(errors="strict")  # only a torn last line may be bad
            except UnicodeDecodeError:
                line = raw[: e.start].count(b"\n") + 1
                raise CheckpointError(
                    f"{self.metrics_path}: line {line} is not UTF-8 text ({e.reason} at byte {e.start})"
                ) from None
        lines = text.split("\n")
        torn = lines[-1] != ""
        rows = []
        for i, line in enumerate(lines):
            if not line.strip():
                continue
            try:
                rows.append(json.loads(line))
            except json.JSONDecodeError as e:
                if torn and i == len(lines) - 1 and tolerate_torn_tail:
                    break
                raise CheckpointError(f"{self.metrics_path}: line {i + 1} is not JSON ({e})") from None
        return rows

    def truncate_metrics(self, n_rows: int) -> None:
        """Keep the first ``n_rows`` rows (resume drops rows written after the last checkpoint)."""
        rows = self.read_metrics(tolerate_torn_tail=True)[:n_rows]
        atomic_write_text(self.metrics_path, "".join(json.dumps(r) + "\n" for r in rows))

    def read_json(self, name: str):
        """A JSON file of the directory, or None when absent; unreadable is a CheckpointError naming it."""
        p = self.path / name
        if not p.exists():
            return None
        try:
            return json.loads(p.read_text())
        except (UnicodeDecodeError, json.JSONDecodeError) as e:
            raise CheckpointError(f"{p}: unreadable JSON ({e})") from None
        except IsADirectoryError:
            raise CheckpointError(f"{p}: is a directory, not a JSON file") from None

    def read_cache(self, name: str, valid) -> tuple[dict | None, str | None]:
        """A cached JSON artefact (``integrator.json``): ``(content, None)`` when present and ``valid(content)``
        holds, else ``(None, why)`` (``why`` None when the file is simply absent).  A cache is never an error:
        an unreadable, stale or malformed one is recomputed."""
        p = self.path / name
        if not p.exists():
            return None, None
        try:
            d = json.loads(p.read_bytes().decode())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
            return None, f"{p} is unreadable ({type(e).__name__}: {str(e)[:120]})"
        problem = valid(d)
        return (d, None) if problem is None else (None, f"{p} {problem}")

    def save_checkpoint(self, state: dict) -> None:
        atomic_torch_save(state, self.checkpoint_path)

    def load_checkpoint(self) -> dict:
        return load_checkpoint_file(self.checkpoint_path)


def json_safe(v):
    """``v`` with every non-finite float replaced by None (JSON has no NaN/Inf), recursively."""
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if isinstance(v, dict):
        return {k: json_safe(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [json_safe(x) for x in v]
    return v
