"""``python -m magfilter`` is the ``magfilter`` command."""

from .cli import run

run()
