"""``po4ao monitor RUN_DIR``: the live monitor of a run (a local, read-only web page).

The command lives in :mod:`po4ao.monitor.cli` (``python -m po4ao.monitor`` runs it without
importing torch; ``po4ao run --monitor`` starts it that way).
"""

from __future__ import annotations

__all__ = ["add_parser"]


def add_parser(sub, bench) -> None:
    from ..monitor.cli import configure

    configure(
        sub.add_parser(
            "monitor", help="live web page of a run directory (local, read-only; also replays a finished run)"
        )
    )
