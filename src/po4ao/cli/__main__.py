"""``python -m po4ao.cli``."""

import sys

from . import main

sys.exit(main())
