"""The ``[po4ao.telemetry]`` section of a run's configuration (``--set telemetry.KEY=VALUE``)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from ..config import check
from .store import FIELDS

__all__ = ["TelemetryConfig"]


@dataclass
class TelemetryConfig:
    """Frame-level telemetry of a run, written off the control thread (docs/telemetry.md)."""

    enabled: bool = False
    """Record every frame of every episode (warm-up, integrator reference and PO4AO) into
    ``RUN/telemetry`` (``po4ao run --telemetry``)."""
    chunk_frames: int = 100
    """Frames per chunk: the unit the control thread hands to the writer thread, and what a
    crash can lose at most."""
    flush_s: float = 0.5
    """A partial chunk is handed over after this many seconds, so a live monitor sees frames
    within about a second even on a slow loop."""
    ring_chunks: int = 16
    """Chunks preallocated between the control thread and the writer: when all are waiting to
    be written, the next chunks are dropped (counted as ``dropped_chunks``), the loop never waits."""
    when_behind: str = "auto"
    """What the control thread does when every chunk of the ring waits for the writer:
    ``"drop"`` the next chunk (the loop never waits: a bench), ``"wait"`` for a free chunk (up to
    10 s, then drop), ``"auto"``: wait on a lockstep plant (a simulator, which waits for the loop
    anyway, so nothing is lost), drop on a free-running one (a bench, ``--backend rtc``)."""
    writer: str = "process"
    """Where the writer runs: ``"process"`` (a child process at a lower priority, the chunks in
    shared memory: its zarr and Python work never hold the control process's GIL) or
    ``"thread"`` (a daemon thread of the run's process: nothing to start, the GIL shared)."""
    keep_episodes: int = 0
    """Keep only the newest N episodes' frames of each stream (``main``, ``reference``, ``bridge``,
    ``eval``: a ring; older groups are evicted, the index says so); 0: no count bound (a run's
    worth, within ``max_gb``)."""
    max_gb: float = 2.0
    """Bound on the store's size on disk (GB = 1e9 bytes): the oldest episodes are evicted beyond
    it, never the one being written; 0: no bound."""
    decimate: int = 1
    """Record the grids (``obs``, ``action``, ``command``) of every k-th episode only; the others
    keep their per-frame scalars (‖o‖², metrics, time, latency, version, guard).  1: all."""
    fields: list[str] = field(default_factory=list)
    """Fields to record (names of :data:`po4ao.telemetry.store.FIELDS`); [] = all the plant and
    the loop provide.  ``obs`` (or ``obs_sq``) must be among them."""

    def validate(self, key: str) -> None:
        check(
            1 <= self.chunk_frames <= 100_000, f"{key}.chunk_frames", f"must be in 1..100000, got {self.chunk_frames}"
        )
        check(math.isfinite(self.flush_s) and self.flush_s > 0, f"{key}.flush_s", f"must be > 0 s, got {self.flush_s}")
        check(2 <= self.ring_chunks <= 4096, f"{key}.ring_chunks", f"must be in 2..4096, got {self.ring_chunks}")
        check(
            self.when_behind in ("auto", "drop", "wait"),
            f"{key}.when_behind",
            f"must be 'auto', 'drop' or 'wait', got {self.when_behind!r}",
        )
        check(
            self.writer in ("process", "thread"), f"{key}.writer", f"must be 'process' or 'thread', got {self.writer!r}"
        )
        check(
            self.keep_episodes >= 0,
            f"{key}.keep_episodes",
            f"must be >= 0 (0: no count bound), got {self.keep_episodes}",
        )
        check(
            math.isfinite(self.max_gb) and self.max_gb >= 0,
            f"{key}.max_gb",
            f"must be >= 0 GB (0: no bound), got {self.max_gb}",
        )
        check(self.decimate >= 1, f"{key}.decimate", f"must be >= 1 (1: every episode), got {self.decimate}")
        unknown = [f for f in self.fields if f not in FIELDS]
        check(not unknown, f"{key}.fields", f"unknown field(s) {unknown} (known: {', '.join(FIELDS)})")
        check(
            not self.fields or "obs" in self.fields or "obs_sq" in self.fields,
            f"{key}.fields",
            "must include 'obs' or 'obs_sq'",
        )
