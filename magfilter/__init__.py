"""magfilter: track a magnetised projectile through an opaque target from the
voltages it induces in an array of fixed induction (B-dot) coils.

Layout: :mod:`magfilter.physics` (every equation) -> :mod:`magfilter.models`
(process and measurement models) -> :mod:`magfilter.estimators` (one file
each: shot in, track out) -> :mod:`magfilter.angles`, :mod:`magfilter.report`
(products).  Data types live in :mod:`magfilter.data`, files in
:mod:`magfilter.io`, the command line in :mod:`magfilter.cli`.
"""

from .data import CoilArray, MagfilterError, Shot, Track
from .estimators import METHODS, run_method
from .io import read_shot, read_track, write_shot, write_track
from .layouts import load_layout
from .scenario import load_scenario, simulate

__all__ = ["METHODS", "CoilArray", "MagfilterError", "Shot", "Track", "load_layout", "load_scenario", "read_shot",
           "read_track", "run_method", "simulate", "write_shot", "write_track"]
__version__ = "0.2.0"
