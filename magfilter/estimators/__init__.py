"""Estimators: one file each, one interface ``track(shot, config, progress) -> Track``."""

from __future__ import annotations

import importlib
import logging
import time
from pathlib import Path

from ..config import Config, as_config
from ..data import Shot, Track
from .common import UndeterminedShot, undetermined_track

log = logging.getLogger(__name__)

METHODS = {
    "pointwise": "pointwise",
    "twosample": "twosample",
    "polynomial": "polynomial",
    "ukf": "ukf",
    "rts": "ukf",
    "graph": "graph",
    "fixedlag": "graph",
}
"""Command-line method name -> module in this package."""


def run_method(shot: Shot, method: str, config: str | Path | dict | Config | None = None,
               progress: bool = False) -> Track:
    """Track a shot with a named method.

    Parameters
    ----------
    shot : Shot
    method : str
        One of :data:`METHODS`.
    config : path, dict, Config or None
        A TOML config file, a dict of overrides (``{"model": {"q_accel": ...}}``)
        or a :class:`~magfilter.config.Config`.
    progress : bool
    """
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r} (known: {', '.join(sorted(METHODS))})")
    cfg = as_config(config)
    mod = importlib.import_module(f".{METHODS[method]}", __name__)
    log.debug("%s: %s on %d samples x %d coils", shot.source, method, shot.n_samples, len(shot.coils))
    t0 = time.perf_counter()
    try:
        if METHODS[method] in ("ukf", "graph"):
            # the offsets a pre-trigger did not measure are decided here, once,
            # and the channels handed down (the first pass runs the graph)
            from .offsets import needs_first_pass, shot_channels

            ch, ch_info = shot_channels(shot, cfg) if needs_first_pass(shot, cfg, method) else (None, None)
            track = mod.track(shot, cfg, progress, method=method, ch=ch, ch_info=ch_info)
        else:
            track = mod.track(shot, cfg, progress)
    except UndeterminedShot as e:      # a valid shot the data do not determine: say so, do not refuse
        track = undetermined_track(shot, method, e.problem)
    log.debug("%s: %s took %.2f s, %d of %d samples valid", shot.source, method, time.perf_counter() - t0,
              int(track.valid.sum()), track.valid.size)
    from ..plausibility import annotate

    return annotate(shot, track, cfg)
