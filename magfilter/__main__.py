"""``python -m magfilter`` is the ``magfilter`` command."""

import sys

from .cli import main

sys.exit(main())
