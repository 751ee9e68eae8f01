"""Frame-level telemetry of a run: the store in the run directory (:mod:`.store`)."""

from .store import (FIELDS, LATENCY_STAGES, EpisodeWriter, TelemetryError, TelemetryReader, TelemetryStore,
                    telemetry_dir)

__all__ = ["FIELDS", "LATENCY_STAGES", "EpisodeWriter", "TelemetryError", "TelemetryReader", "TelemetryStore",
           "telemetry_dir"]
