"""Channel health beside :mod:`magfilter.preprocess`: the polarity check
(a whole-record check of each channel's sign against the array-wide dipole
fit) and :func:`channels_of`, the channel analysis every estimator uses."""

from __future__ import annotations

import numpy as np

from .config import Config, SeedConfig, as_config
from .data import Shot
from .estimators.fluxfit import (
    FluxProblem,
    determined_samples,
    fit_one,
    flux_at,
    flux_problem,
    grid_start,
    jacobian,
    lm_kernel,
    residual,
)
from .preprocess import MagfilterWarning, analyse_channels


def channels_of(shot: Shot, cfg: Config | dict | None = None):
    """The shot's channel analysis and health
    (:func:`magfilter.preprocess.analyse_channels`); if ``[health]
    gain_check`` says so (default), channels with a gain or range slip
    (:func:`magfilter.plausibility.gain_suspects`) left out like flipped
    ones; and, if ``[health] polarity_check`` says so (default), the flipped channels
    (:func:`polarity_check` with the ``[seed]`` settings: a whole-record
    check, to turn off where strict causality matters more than a miswired
    channel), with a warning naming them."""
    import warnings

    cfg = as_config(cfg)
    ch = analyse_channels(shot)
    if cfg.health.gain_check:
        from .plausibility import gain_suspects

        ch.flipped, why = gain_suspects(shot, ch)     # left out like a flipped channel
        if why:
            warnings.warn(f"{shot.source}: {why}", MagfilterWarning, stacklevel=2)
    if cfg.health.polarity_check:
        before = np.zeros(len(shot.coils), bool) if ch.flipped is None else ch.flipped.copy()
        new = polarity_check(shot, ch, seed=cfg.seed)[0] & ~before
        ch.flipped = before | new
        if new.any():
            names = ", ".join(shot.coils.name[c] for c in np.flatnonzero(new))
            warnings.warn(f"{shot.source}: channels whose sign disagrees with the array-wide fit (fix the "
                          f"layout's polarity) left out: {names}", MagfilterWarning, stacklevel=2)
    return ch


def polarity_check(shot: Shot, ch, n_fits: int = 8, limit: float = -0.3, among: np.ndarray | None = None,
                   seed: SeedConfig | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Channels whose sign disagrees with the array-wide fit.

    The integrated field is fitted (the pointwise dipole fit) at ``n_fits``
    samples spread over the determined part of the shot (the strongest of
    each of ``n_fits`` equal runs).  At each, every sensor in turn is left
    out and the fit redone from the all-sensor fit (Levenberg-Marquardt), so
    that a channel's predicted field never depends on the channel itself.
    Each channel's measured field is regressed on its prediction (weighted by
    the integrated noise): the slope is about +1, or -1 for a channel wired
    backwards; a slope below ``limit`` flags it.  Channels the fits predict
    less than five noise deviations on are not judged, nor a channel after
    more than two of its samples have been missing or masked (the bridged
    integral is no longer its field).  Without a pre-trigger record (the
    projectile near the coils from the start: the integrated field's
    constant unknown) nothing is judged.  ``among`` ((N,) bool), if given,
    restricts the fits to those samples (the causal filter's seed window).
    ``seed`` is the configuration's ``[seed]`` section (default: the
    defaults): its ``min_channels``, ``snr`` and ``min_relative_signal``
    decide which samples are determined.

    Returns
    -------
    flipped : (C,) bool array
    slope : (C,) array
        NaN where not judged (or where no sample is determined).
    """
    c = len(shot.coils)
    slope = np.full(c, np.nan)
    if ch.flipped is None:
        ch.flipped = np.zeros(c, bool)
    if ch.n_pretrigger == 0:
        return np.zeros(c, bool), slope
    pb = flux_problem(shot, ch)
    pb.usable &= np.cumsum(~ch.usable(shot.voltage), axis=0) <= 2
    sc = SeedConfig() if seed is None else seed
    ok, snr = determined_samples(pb, sc)
    if among is not None:
        ok &= among
    idx = np.flatnonzero(ok)
    if idx.size < 3:
        return np.zeros(c, bool), slope
    pick = [r[np.argmax(snr[r])] for r in np.array_split(idx, min(n_fits, idx.size)) if r.size]
    sensors = shot.coils.sensor
    buf = np.empty(c)
    num, den = np.zeros(c), np.zeros(c)
    with np.errstate(all="ignore"):
        for k in pick:
            cols = np.flatnonzero(pb.usable[k])
            if cols.size < sc.min_channels + 3:
                continue
            x_all = fit_one(pb, k, grid_start(pb, k, cols))[0]
            for s in np.unique(sensors[cols]):
                out = cols[sensors[cols] == s]
                keep = cols[sensors[cols] != s]
                pred = flux_at(_left_out_fit(pb, k, keep, x_all, buf), pb)[out] / pb.sigma[k, out]
                num[out] += pred * pb.flux[k, out] / pb.sigma[k, out]
                den[out] += pred ** 2
        seen = np.sqrt(den) > 5.0
        slope = np.where(seen, num / den, np.nan)
    return np.nan_to_num(slope, nan=1.0) < limit, slope


def _left_out_fit(pb: FluxProblem, k: int, keep: np.ndarray, x0: np.ndarray, buf: np.ndarray) -> np.ndarray:
    """Sample ``k``'s fit on the channels ``keep`` from the all-sensor fit
    ``x0`` (scaled): the compiled Levenberg-Marquardt
    (:func:`~magfilter.estimators.fluxfit.lm_kernel`), or scipy's where that
    gives no finite fit.  Returns the scaled parameters."""
    x, it = x0, -1
    try:
        x, _, it = lm_kernel(np.asarray(x0, float), np.ascontiguousarray(pb.position[keep]),
                             np.ascontiguousarray(pb.axis[keep]), np.ascontiguousarray(pb.flux[k, keep]),
                             np.ascontiguousarray(pb.sigma[k, keep]), float(pb.pscale), float(pb.mscale), 100,
                             np.empty((keep.size, 6)))
    except (np.linalg.LinAlgError, ZeroDivisionError, ValueError):     # a singular step
        it = -1
    if it >= 0 and np.all(np.isfinite(x)):
        return x
    from scipy.optimize import least_squares

    return least_squares(lambda th: residual(th, pb, k, keep, buf), x0, jac=lambda th: jacobian(th, pb, k, keep),
                         method="lm").x
