"""``python -m po4ao`` (the same as the ``po4ao`` command)."""

import sys

from .cli import main

sys.exit(main())
