"""Provenance for the benchmark tables: the commit of the code measured."""

from __future__ import annotations

import subprocess
from pathlib import Path


def commit(path: str | Path | None = None) -> str:
    """Short hash of HEAD of the git tree holding ``path`` (default: the
    ``magfilter`` package imported, so a run with another tree on
    ``PYTHONPATH`` records that tree's commit); ``"unknown"`` outside a git
    checkout."""
    if path is None:
        import magfilter

        path = Path(magfilter.__file__).parent
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                              cwd=path, check=True).stdout.strip() or "unknown"
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
