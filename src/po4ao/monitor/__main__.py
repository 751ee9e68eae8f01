"""``python -m po4ao.monitor RUN_DIR`` (the same as ``po4ao monitor``, without importing torch)."""

import signal
import sys

from .cli import main

signal.signal(signal.SIGTERM, lambda *_: sys.exit(0))  # terminate() by po4ao run --monitor: a clean exit
sys.exit(main())
