"""The live monitor: a local web page on a run directory, served by its own process.

``po4ao monitor RUN_DIR`` (or ``po4ao run ... --monitor``).  :mod:`po4ao.monitor.data` reads the
run directory (read-only) into panels, :mod:`po4ao.monitor.server` serves them with the page in
``static/``.  Needs the ``monitor`` extra (starlette, uvicorn).  See docs/monitor.md.
"""

__all__ = ["DEFAULT_PORT"]

DEFAULT_PORT = 8765
