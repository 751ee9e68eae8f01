"""The frame-level telemetry store of a run directory: its on-disk layout, a writer and a reader.

Layout (``RUN/telemetry/``)::

    index.json          what is committed: metadata and one entry per episode
    ep000012/           a zarr (v3) group per episode, frames along axis 0
        obs             float32 (F, B, n, n)  o_{t+1}, normalised units (the paper's observation)
        action          float32 (F, B, n, n)  a_t, the controller's action
        command         float32 (F, B, n, n)  v_t, the DM command written (after leak and clip)
        obs_sq          float32 (F, B)        ||o_{t+1}||^2
        residual_rms_nm float32 (F, B)        the plant's true residual (when it reports it)
        open_loop_rms_nm, strehl              likewise
        t_ns            int64   (F,)          wall clock (``time.time_ns``) when o_{t+1} was read
        latency_ns      int64   (F, 8)        the loop's stage stamps (perf_counter_ns, columns
                                              :data:`LATENCY_STAGES`), when the loop was timed
        policy_version  int32   (F,)          weights in use; -1 = no policy (warm-up, integrator)
        guard           int8    (F,)          1 where the divergence guard's fallback was in control

``F`` is the episode's capacity (its planned frames) and ``B`` the batch of systems (1 on a
bench).  Only the first ``frames`` rows that ``index.json`` lists as committed are valid: the
writer writes a chunk, then replaces the index atomically, so a reader (the live monitor, in
another process) never sees a half-written chunk and a crash loses at most the chunk in
flight.  An episode written again after a resume gets a new group (``ep000012.r1``); the one
it replaces is kept and marked ``superseded``.  Fields are optional except ``obs``: a reader
asks :meth:`TelemetryReader.fields` what an episode holds.

Each episode entry also says its ``stream`` (``"main"``: PO4AO's episodes, warm-up included;
``"reference"``: the main job's integrator reference, groups ``reference-ep000003``), and
may say ``decimated`` (only the per-frame scalars: ``telemetry.decimate``; ``obs_sq``
replaces ``obs`` as the required field) and ``dropped_frames``/``dropped_chunks`` (chunks
the writer thread could not keep up with: their rows are committed as fill values, NaN
for floats, 0 for integers, so frame numbers stay aligned).  ``index.json``'s ``meta``
holds the run constants (``n_act``, ``batch``, ``mask``, ``frame_s``, ``delay_frames``,
``plant``, ``integrator_gain``, ``leak``, ``units``, ...); ``meta["basis"]`` names a file
``basis.npy`` (``(n_valid, m)``, the plant's modal basis, columns = modes, rows = the valid
actuators in ``mask`` order), read with :meth:`TelemetryReader.array`.

zarr is an optional dependency (``pip install 'po4ao[telemetry]'``), imported when a store is
opened.
"""

from __future__ import annotations

import json
import os
import shutil
import time
from pathlib import Path

import numpy as np

__all__ = [
    "FORMAT",
    "VERSION",
    "LATENCY_STAGES",
    "FIELDS",
    "TelemetryError",
    "TelemetryStore",
    "EpisodeWriter",
    "TelemetryReader",
    "telemetry_dir",
]

FORMAT, VERSION = "po4ao-telemetry", 1
# columns of latency_ns: the stamps of po4ao.agent.timing.LatencyRecorder, in its order
LATENCY_STAGES = ("available", "start", "inference", "command", "state", "save", "after_write", "after_write_end")
# name -> (trailing shape kind, dtype); "frame" = per frame, "system" = (B,), "grid" = (B, n, n)
FIELDS = {
    "obs": ("grid", "float32"),
    "action": ("grid", "float32"),
    "command": ("grid", "float32"),
    "obs_sq": ("system", "float32"),
    "residual_rms_nm": ("system", "float32"),
    "open_loop_rms_nm": ("system", "float32"),
    "strehl": ("system", "float32"),
    "t_ns": ("frame", "int64"),
    "latency_ns": ("stages", "int64"),
    "policy_version": ("frame", "int32"),
    "guard": ("frame", "int8"),
}
INDEX = "index.json"


class TelemetryError(RuntimeError):
    """A telemetry store that cannot be read or written (names the file)."""


def telemetry_dir(run_dir) -> Path:
    return Path(run_dir) / "telemetry"


def _zarr():
    try:
        import zarr
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise TelemetryError("telemetry needs zarr: pip install 'po4ao[telemetry]'") from e
    return zarr


def _write_json_atomic(path: Path, obj: dict) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w") as f:
        json.dump(obj, f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def _read_index(path: Path) -> dict:
    try:
        d = json.loads(path.read_text())
    except FileNotFoundError:
        raise
    except (OSError, ValueError) as e:
        raise TelemetryError(f"{path}: not a readable telemetry index ({e})") from e
    if d.get("format") != FORMAT:
        raise TelemetryError(f"{path}: format {d.get('format')!r}, expected {FORMAT!r}")
    if int(d.get("version", 0)) > VERSION:
        raise TelemetryError(f"{path}: version {d.get('version')} is newer than this po4ao reads ({VERSION})")
    return d


class TelemetryStore:
    """Writes a run's telemetry (one writer: the run's telemetry thread).

    Parameters
    ----------
    run_dir : path
        The run directory; the store is ``run_dir/telemetry``.
    meta : dict, optional
        Run metadata merged into the index (``n_act``, ``batch``, ``mask``, ``frame_s``, ...).
    """

    def __init__(self, run_dir, meta: dict | None = None):
        self.root = telemetry_dir(run_dir)
        self.root.mkdir(parents=True, exist_ok=True)
        self.index_path = self.root / INDEX
        try:
            self.index = _read_index(self.index_path)
        except FileNotFoundError:
            self.index = {"format": FORMAT, "version": VERSION, "meta": {}, "episodes": [], "evicted": []}
        self.index["meta"].update(meta or {})
        self.index["meta"].setdefault("latency_stages", list(LATENCY_STAGES))
        self.commit()

    def commit(self) -> None:
        self.index["updated_unix"] = time.time()
        _write_json_atomic(self.index_path, self.index)

    def begin_episode(
        self,
        episode: int,
        phase: str,
        capacity: int,
        batch: int,
        n_act: int,
        fields,
        first_frame: int = 0,
        policy_version: int | None = None,
        chunk_frames: int = 100,
        stream: str = "main",
        decimated: bool = False,
    ) -> EpisodeWriter:
        """Create the group of a new episode with arrays for ``fields`` (names of :data:`FIELDS`).

        ``stream`` names the sequence the episode belongs to (``"main"``: PO4AO's episodes,
        warm-up included; ``"reference"``: the integrator reference of the main job): an
        episode supersedes an earlier one of the same number in the same stream only.
        ``decimated``: the episode keeps only its per-frame scalars (``telemetry.decimate``),
        so ``obs`` may be missing (``obs_sq`` is then required).
        """
        unknown = [f for f in fields if f not in FIELDS]
        need = "obs_sq" if decimated else "obs"
        if unknown or need not in fields:
            raise TelemetryError(
                f"telemetry fields {sorted(fields)}: unknown {unknown}"
                if unknown
                else f"telemetry fields must include {need!r}"
            )
        for e in self.index["episodes"]:  # a resumed run writes this episode again: keep the old one
            if e["episode"] == episode and e.get("stream", "main") == stream and not e.get("superseded"):
                e["superseded"] = True
        taken = {e["group"] for e in self.index["episodes"]}
        base = f"ep{episode:06d}" if stream == "main" else f"{stream}-ep{episode:06d}"
        group, r = base, 0
        while group in taken or (self.root / group).exists():
            r += 1
            group = f"{base}.r{r}"
        zarr = _zarr()
        g = zarr.open_group(str(self.root / group), mode="w")
        chunk = max(1, min(int(chunk_frames), int(capacity)))
        tails = {"frame": (), "system": (batch,), "grid": (batch, n_act, n_act), "stages": (len(LATENCY_STAGES),)}
        arrays = {}
        for name in fields:
            kind, dtype = FIELDS[name]
            tail = tails[kind]
            fill = np.nan if dtype.startswith("float") else 0
            # the grids stored raw: float32 residuals are noise-like (zstd saved ~8 % of the bytes) and the
            # writer shares the control machine's cores; the small columns keep zarr's default codec
            extra = {"compressors": None} if kind == "grid" else {}
            arrays[name] = g.create_array(
                name, shape=(capacity, *tail), chunks=(chunk, *tail), dtype=dtype, fill_value=fill, **extra
            )
        entry = {
            "episode": int(episode),
            "phase": str(phase),
            "group": group,
            "capacity": int(capacity),
            "frames": 0,
            "first_frame": int(first_frame),
            "policy_version": policy_version,
            "complete": False,
            "t_start_unix": time.time(),
            "fields": sorted(fields),
            "batch": int(batch),
            "n_act": int(n_act),
            "stream": str(stream),
        }
        if decimated:
            entry["decimated"] = True
        self.index["episodes"].append(entry)
        self.commit()
        return EpisodeWriter(self, entry, arrays)

    def bytes_on_disk(self) -> int:
        return sum(p.stat().st_size for p in self.root.rglob("*") if p.is_file())

    def group_bytes(self, group: str) -> int:
        """Bytes of one episode group on disk."""
        return sum(p.stat().st_size for p in (self.root / group).rglob("*") if p.is_file())

    def supersede_from(self, episode: int, stream: str = "main") -> list[str]:
        """Mark the episodes ``>= episode`` of ``stream`` superseded (a resume re-runs them); returns their groups.

        A run resumed from the checkpoint of episode ``N`` runs ``N, N+1, ...`` again; what a
        crash left of them (committed frames of episodes after the checkpoint) stays on disk
        but is no longer listed by :meth:`TelemetryReader.episodes`.
        """
        out = []
        for e in self.index["episodes"]:
            if e.get("stream", "main") == stream and e["episode"] >= int(episode) and not e.get("superseded"):
                e["superseded"] = True
                out.append(e["group"])
        if out:
            self.commit()
        return out

    def save_array(self, name: str, array) -> str:
        """Save a run constant (e.g. the modal basis) as ``telemetry/NAME.npy``; returns the file name."""
        fn = f"{name}.npy"
        tmp = self.root / (fn + ".tmp.npy")
        np.save(tmp, np.asarray(array))
        os.replace(tmp, self.root / fn)
        return fn

    def evict(self, group: str) -> None:
        """Delete an episode's frames (the disk bound); the index keeps a line saying so."""
        eps = self.index["episodes"]
        for i, e in enumerate(eps):
            if e["group"] == group:
                self.index["evicted"].append({k: e[k] for k in ("episode", "phase", "group", "frames")})
                del eps[i]
                break
        else:
            raise TelemetryError(f"{self.root}: no episode group {group!r}")
        self.commit()  # the index stops listing it before its files go
        shutil.rmtree(self.root / group, ignore_errors=True)


def _set_all(items) -> None:
    """``array[sel] = value`` for each ``(array, sel, value)``: concurrently through zarr's async API
    (the fields' chunks are encoded and stored together, about half the time of one after the other),
    one after the other where that API is not there."""
    try:
        import asyncio

        from zarr.core.sync import sync

        coros = [arr._async_array.setitem(sel, v) for arr, sel, v in items]
    except (ImportError, AttributeError):  # another zarr: the public, sequential way
        for arr, sel, v in items:
            arr[sel] = v
        return

    async def _all():
        await asyncio.gather(*coros)

    sync(_all())


class EpisodeWriter:
    """Writes one episode's frames in order; :meth:`write` commits what it wrote."""

    def __init__(self, store: TelemetryStore, entry: dict, arrays: dict):
        self.store, self.entry, self.arrays = store, entry, arrays

    @property
    def frames(self) -> int:
        return self.entry["frames"]

    def write(self, data: dict, commit: bool = True) -> None:
        """Append ``data`` (name -> array with ``n`` frames along axis 0) at the committed end."""
        n = {len(v) for v in data.values()}
        if len(n) != 1:
            raise TelemetryError(f"telemetry chunk with unequal frame counts {sorted(n)} ({sorted(data)})")
        n = n.pop()
        a = self.entry["frames"]
        if a + n > self.entry["capacity"]:
            raise TelemetryError(f"episode {self.entry['episode']}: {a + n} frames > capacity {self.entry['capacity']}")
        for name in data:
            if name not in self.arrays:
                raise TelemetryError(f"episode {self.entry['episode']}: field {name!r} was not declared")
        _set_all([(self.arrays[name], slice(a, a + n), np.asarray(v)) for name, v in data.items()])
        self.entry["frames"] = a + n
        if commit:
            self.store.commit()

    def close(self, complete: bool = True, **extra) -> None:
        """End the episode (``complete`` False: stopped early); ``extra`` goes into its index entry."""
        self.entry["complete"] = bool(complete)
        self.entry["t_end_unix"] = time.time()
        self.entry.update(extra)
        self.store.commit()


class TelemetryReader:
    """Reads a run's telemetry, also while the run writes it (call :meth:`refresh`).

    Parameters
    ----------
    run_dir : path
        The run directory.
    """

    def __init__(self, run_dir):
        self.root = telemetry_dir(run_dir)
        self.index_path = self.root / INDEX
        self._groups: dict = {}
        self.index = None
        self.refresh()

    @property
    def exists(self) -> bool:
        return self.index is not None

    def refresh(self) -> bool:
        """Re-read the index; True when something changed."""
        try:
            st = self.index_path.stat()
            new = _read_index(self.index_path)
        except FileNotFoundError:
            changed, self.index = self.index is not None, None
            return changed
        changed = new != self.index
        self.index = new
        self._mtime = st.st_mtime_ns
        return changed

    @property
    def meta(self) -> dict:
        return dict(self.index["meta"]) if self.index else {}

    def episodes(self, superseded: bool = False, stream: str | None = None) -> list[dict]:
        """Index entries, oldest first (without episodes written again after a resume).

        ``stream``: only that stream's (``"main"``, ``"reference"``); default all.
        """
        if not self.index:
            return []
        return [
            dict(e)
            for e in self.index["episodes"]
            if (superseded or not e.get("superseded")) and (stream is None or e.get("stream", "main") == stream)
        ]

    def array(self, name: str) -> np.ndarray | None:
        """A run constant saved with :meth:`TelemetryStore.save_array` (e.g. ``meta["basis"]``), or None."""
        p = self.root / f"{name}.npy"
        return np.load(p) if p.exists() else None

    def _entry(self, episode) -> dict:
        if isinstance(episode, dict):
            return episode
        eps = self.episodes()  # a number means the main stream's episode when there is one
        for e in [e for e in reversed(eps) if e.get("stream", "main") == "main"] + list(reversed(eps)):
            if e["episode"] == int(episode):
                return e
        raise TelemetryError(f"{self.root}: no telemetry for episode {episode}")

    def fields(self, episode) -> list[str]:
        return list(self._entry(episode)["fields"])

    def read(self, episode, field: str, start: int = 0, stop: int | None = None) -> np.ndarray:
        """Committed frames ``[start, stop)`` of ``field`` in ``episode`` (number or index entry)."""
        e = self._entry(episode)
        if field not in e["fields"]:
            raise TelemetryError(f"{self.root}: episode {e['episode']} has no field {field!r} (has {e['fields']})")
        n = e["frames"]
        stop = n if stop is None else min(int(stop), n)
        start = max(0, min(int(start), stop))
        g = self._groups.get(e["group"])
        if g is None:
            try:
                g = _zarr().open_group(str(self.root / e["group"]), mode="r")
            except Exception as exc:  # zarr raises several types for a missing/corrupt group
                raise TelemetryError(f"{self.root / e['group']}: unreadable telemetry group ({exc})") from exc
            self._groups[e["group"]] = g
        return np.asarray(g[field][start:stop])

    def tail(self, field: str, n: int, phases=None) -> np.ndarray:
        """The last ``n`` committed frames of ``field`` across episodes (newest last)."""
        parts, left = [], int(n)
        for e in reversed(self.episodes()):
            if left <= 0:
                break
            if (phases is not None and e["phase"] not in phases) or field not in e["fields"] or not e["frames"]:
                continue
            k = min(left, e["frames"])
            parts.append(self.read(e, field, e["frames"] - k))
            left -= k
        if not parts:
            return np.zeros((0,))
        return np.concatenate(parts[::-1], axis=0)

    @property
    def frames_total(self) -> int:
        return sum(e["frames"] for e in self.episodes())
