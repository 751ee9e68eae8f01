"""Frame-level telemetry of a run (docs/telemetry.md).

* :mod:`.store`: the on-disk layout in ``RUN/telemetry``, its writer and reader (the live monitor's);
* :mod:`.tap`: the control thread's tap and the writer thread (:class:`Telemetry`);
* :mod:`.config`: the ``[telemetry]`` section;
* :mod:`.export`: ``po4ao telemetry info`` and ``export`` (AOT FITS through ``aotpy``, npz, FITS).
"""

from .config import TelemetryConfig
from .store import FIELDS, LATENCY_STAGES, EpisodeWriter, TelemetryError, TelemetryReader, TelemetryStore, telemetry_dir
from .tap import Telemetry, TelemetryTap

__all__ = [
    "FIELDS",
    "LATENCY_STAGES",
    "EpisodeWriter",
    "TelemetryError",
    "TelemetryReader",
    "TelemetryStore",
    "telemetry_dir",
    "Telemetry",
    "TelemetryTap",
    "TelemetryConfig",
]
