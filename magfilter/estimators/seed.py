"""The filters' seed: the initial 12-state from pointwise fits of the
integrated field once the signal rises (:func:`initial_state`), and the
one-fit test of whether a sample can seed (:func:`determined_at`)."""

from __future__ import annotations

import numpy as np

from ..config import Config, SeedConfig, as_config
from ..data import Shot
from ..health import channels_of
from ..physics import coil_flux_density
from .fluxfit import fit_lm, fit_one, fit_run, flux_problem, grid_start, grown_box


def _far_field(shot: Shot, pm: np.ndarray, cov: np.ndarray, fit_idx: np.ndarray, max_std: float,
               n_early: int = 40) -> np.ndarray:
    """Field along each coil axis at the first sample, from the earliest fits
    extrapolated back along a straight line at constant moment.

    Integration takes the field as zero at the record's start; a projectile
    3.5 m from the nearest coil still gives about 1e-3 of the peak field
    there, which biases every fit by a fraction of a millimetre.  This
    estimate removes the bias in a second pass.
    """
    with np.errstate(invalid="ignore"):
        pstd = np.sqrt(np.max(np.einsum("nii->ni", cov[fit_idx, :3, :3]), axis=1))
    ok = fit_idx[np.all(np.isfinite(pm[fit_idx]), axis=1) & (pstd < max_std)][:n_early]
    if ok.size < 3:
        return np.zeros(len(shot.coils))
    t = shot.time[ok] - shot.time[0]
    a = np.vander(t, 2)
    coef, *_ = np.linalg.lstsq(a, pm[ok, :3], rcond=None)
    p0 = coef[1]
    m0 = np.median(pm[ok, 3:], axis=0)
    return coil_flux_density(p0[None], m0[None], shot.coils.position, shot.coils.axis)[0]


def _line_fit(t: np.ndarray, y: np.ndarray, var: np.ndarray, t0: float
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Weighted straight line per component: value and slope at ``t0`` with
    their variances, inflated by the reduced chi-square where above one."""
    a = np.vander(t - t0, 2, increasing=True)
    val, slope, vv, vs = (np.zeros(y.shape[1]) for _ in range(4))
    for j in range(y.shape[1]):
        w = 1.0 / var[:, j]
        ata = a.T @ (a * w[:, None])
        cinv = np.linalg.inv(ata)
        coef = cinv @ (a.T @ (w * y[:, j]))
        chi2 = float(np.sum(w * (a @ coef - y[:, j]) ** 2)) / max(y.shape[0] - 2, 1)
        cinv = cinv * max(1.0, chi2)
        val[j], slope[j], vv[j], vs[j] = coef[0], coef[1], cinv[0, 0], cinv[1, 1]
    return val, slope, vv, vs


def _spread(a: np.ndarray, idx: np.ndarray, n: int) -> np.ndarray:
    out = np.full((n,) + a.shape[1:], np.nan)
    out[idx] = a
    return out


def determined_at(shot: Shot, ch, k: int, sc: SeedConfig) -> bool:
    """Whether one cold fit at sample ``k`` is good enough to seed from
    (:func:`initial_state`'s test: at least ``min_channels`` usable channels,
    position std below ``init_position_std``, inside the grown box)."""
    pb = flux_problem(shot, ch)
    cols = np.flatnonzero(pb.usable[k])
    if cols.size < sc.min_channels:
        return False
    lo, hi = grown_box(shot)
    with np.errstate(all="ignore"):
        x, c, _, _ = fit_one(pb, k, grid_start(pb, k, cols))
        p = x[:3] * pb.pscale
        std = float(np.max(np.sqrt(np.diag(c)[:3])))
    return bool(np.all(p >= lo) and np.all(p <= hi) and std < sc.init_position_std)


def initial_state(shot: Shot, config: Config | dict | None = None, ch=None, stride: int = 32,
                  inflate: float = 4.0, fallback: bool = True, cold: dict | None = None
                  ) -> tuple[int, np.ndarray, np.ndarray, dict]:
    """Initial 12-state for the filters, from pointwise fits once the signal rises
    (or the shot's own ``prior`` at its first sample, when it has one).

    From the trigger on, every ``stride``-th sample is fitted cold until a fit
    is good enough to start from (position std below ``init_position_std``,
    inside the grown box; failing that, the best fit found if its std is below
    ``max_position_std``), and bisection finds the first such sample; then
    ``init_window`` consecutive samples are fitted warm (twice: the second time with the
    far-field integration constant removed), and a straight
    line through their positions and moments gives position, velocity, moment
    and dipole rate at the next sample ``k0``.  The covariance is the line
    fit's, times ``inflate``.  The filter starts at ``k0``, so no sample's
    voltage is used twice.

    Parameters
    ----------
    shot : Shot
    config : dict, optional
        As :func:`magfilter.config.load_config` returns (or a dict of overrides).
    ch : Channels, optional
        The shot's channel analysis, if the caller has it already.
    fallback : bool
        Take the best fit found when none reaches ``init_position_std``
        (False: a causal caller, whose record may not have reached its good
        samples yet).
    cold : dict, optional
        The cold fits of earlier calls, by sample (filled in here): a caller
        that calls again on a longer prefix of the same record with the same
        ``ch`` (a sample's integrated field depends on the samples up to it
        only) skips the samples already fitted.

    Returns
    -------
    k0 : int
        First sample the filter processes.
    x0 : (12,) array
        State at ``time[k0]``.
    p0 : (12, 12) array
    info : dict
        ``init_sample``, ``init_fits``.

    Raises
    ------
    MagfilterError
        When no sample of the shot gives a determined fit.
    """
    from .common import UndeterminedShot

    if shot.prior is not None:
        return 0, shot.prior[0].copy(), shot.prior[1].copy(), {"init_sample": 0, "init_fits": 0}
    cfg = as_config(config)
    sc = cfg.seed
    window = int(sc.init_window)
    ch = channels_of(shot, cfg) if ch is None else ch
    pb = flux_problem(shot, ch)
    flux, usable = pb.flux, pb.usable
    lo, hi = grown_box(shot)
    n = shot.n_samples
    unit = np.r_[[0.1] * 3, [1.0] * 3]
    fits = 0

    best: list = [np.inf, None, None]

    def determined(k: int, limit: float) -> np.ndarray | None:
        nonlocal fits
        if usable[k].sum() < sc.min_channels:
            return None
        if cold is not None and k in cold:
            x, std, inside = cold[k]
        else:
            x, c, _, _ = fit_one(pb, k, grid_start(pb, k, np.flatnonzero(usable[k])))
            fits += 1
            p = x[:3] * pb.pscale
            with np.errstate(invalid="ignore"):
                std = float(np.max(np.sqrt(np.diag(c)[:3])))
                inside = bool(np.all(p >= lo) and np.all(p <= hi))
            if cold is not None:
                cold[k] = (x, std, inside)
        if inside and std < best[0]:
            best[:] = [std, k, x]
        return x if (inside and std < limit) else None

    # coarse steps from the trigger, then bisection back to the first sample
    # whose fit is good enough to start from (init_position_std); if none is,
    # the best fit found, provided it is determined at all (max_position_std)
    limit = sc.init_position_std
    start = None
    prev = max(ch.trigger, 0)
    for k in range(prev, n - window - 1, stride):
        x = determined(k, limit)
        if x is not None:
            start = (k, x)
            break
        prev = k
    if start is None and fallback and best[0] < sc.max_position_std:
        limit = best[0] * 1.0001
        start = (best[1], best[2])
        prev = max(best[1] - stride, ch.trigger, 0)
    if start is None:
        from ..plausibility import undetermined_cause

        near = None if best[2] is None else best[2][:3] * pb.pscale
        raise UndeterminedShot(shot.source, "voltage", "no sample gives a determined position fit: "
                             + undetermined_cause(shot, ch, sc, near))
    lo_k, hi_k = prev, start[0]
    while hi_k - lo_k > 1:
        mid = (lo_k + hi_k) // 2
        x = determined(mid, limit)
        if x is None:
            lo_k = mid
        else:
            hi_k, start = mid, (mid, x)
    k, x = start
    idx = np.arange(k, k + window)
    seeds = np.full((n, 6), np.nan)
    seeds[k] = x * unit
    pm, cov6 = fit_run(idx, pb, starts=seeds)[:2]
    # remove the far-field integration constant and refit
    pb.flux = flux + _far_field(shot, np.where(np.arange(n)[:, None] >= k, np.nan, 0.0) + _spread(pm, idx, n),
                                _spread(cov6, idx, n), idx, np.inf)[None]
    seeds[idx] = pm
    pm, cov6 = fit_run(idx, pb, starts=seeds)[:2]
    fits += 2 * window
    k0 = k + window
    t = shot.time[idx]
    var6 = np.einsum("nii->ni", cov6)
    p0, v0, pvar, vvar = _line_fit(t, pm[:, :3], var6[:, :3], shot.time[k0])
    m0, md0, mvar, mdvar = _line_fit(t, pm[:, 3:], var6[:, 3:], shot.time[k0])
    x0 = np.r_[p0, v0, m0, md0]
    p_init = np.diag(np.r_[pvar, vvar, mvar, mdvar]) * inflate
    return k0, x0, p_init, {"init_sample": int(k0), "init_fits": int(fits)}


def line_guess(shot: Shot, ch, end: int, window: int, sc: SeedConfig) -> np.ndarray | None:
    """A rough 12-state at sample ``end`` from the samples up to it only:
    the pointwise fits of the ``window`` samples ending there (the first
    cold, from :func:`~magfilter.estimators.fluxfit.grid_start`, the others
    warm) and a straight line through their positions and moments (no
    determination test: the start of a batch solve, which decides).

    Returns
    -------
    (12,) array or None
        None when the window's first sample has fewer than ``min_channels``
        usable channels or no finite grid start.
    """
    pb = flux_problem(shot, ch)
    k = end - window + 1
    if k < 0:
        return None
    cols = np.flatnonzero(pb.usable[k])
    if cols.size < sc.min_channels:
        return None
    with np.errstate(all="ignore"):
        g = grid_start(pb, k, cols)
        if g is None:
            return None
        x = fit_one(pb, k, g)[0]
        seeds = np.full((shot.n_samples, 6), np.nan)
        seeds[k] = x * np.r_[[pb.pscale] * 3, [pb.mscale] * 3]
        idx = np.arange(k, end + 1)
        pm, cov6 = fit_run(idx, pb, starts=seeds)[:2]
    return _line_state(shot, idx, pm, cov6, end)


def _line_state(shot: Shot, idx: np.ndarray, pm: np.ndarray, cov6: np.ndarray, end: int) -> np.ndarray | None:
    """The straight line through a run of pointwise fits (SI ``pm``, (n, 6)
    covariances ``cov6``) as a 12-state at sample ``end``; None with fewer
    than three finite fits."""
    var6 = np.einsum("nii->ni", cov6)
    ok = np.all(np.isfinite(pm), axis=1) & np.all(np.isfinite(var6) & (var6 > 0), axis=1)
    if ok.sum() < 3:
        return None
    t = shot.time[idx[ok]]
    p0, v0 = _line_fit(t, pm[ok, :3], var6[ok, :3], shot.time[end])[:2]
    m0, md0 = _line_fit(t, pm[ok, 3:], var6[ok, 3:], shot.time[end])[:2]
    out = np.r_[p0, v0, m0, md0]
    return out if np.all(np.isfinite(out)) else None


class LineGuesses:
    """The batch start's straight-line guesses, made cheaply: what
    :func:`line_guess` gives over ``w`` and ``2 w`` samples, with the
    warm-started fits compiled.

    Each window's first sample is fitted cold, as :func:`line_guess` does
    (the grid start, then Nelder-Mead and LM,
    :func:`~magfilter.estimators.fluxfit.fit_one`); the others by the
    compiled Levenberg-Marquardt alone
    (:func:`~magfilter.estimators.fluxfit.fit_lm`), each warm-started from
    the previous sample's fit, with Nelder-Mead then LM from the same start
    only where it fails (no finite fit).  Unlike
    :func:`~magfilter.estimators.fluxfit.fit_run`, a warm fit whose sum of
    squares is high is not restarted from the grid: the window's own cold
    start is the independent start (on the 350 kHz sand_target record such
    restarts, on most warm fits, found the same minimum).  A straight line
    through each window's fits (:func:`_line_fit`) gives its guess.

    Attributes
    ----------
    fits, lm_failures, grid_starts : int
        Pointwise fits made, warm fits where LM failed (Nelder-Mead then
        LM instead), and grid starts, over all calls.
    """

    def __init__(self) -> None:
        self.fits = self.lm_failures = self.grid_starts = 0

    def _fit(self, pb, k: int, x0: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
        self.fits += 1
        x, c, f, ok = fit_lm(pb, k, x0)
        if ok:
            return x, c, f
        self.lm_failures += 1
        x, c, f, _ = fit_one(pb, k, x0)
        return x, c, f

    def _run(self, pb, idx: np.ndarray, x0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Warm fits of the samples ``idx``, the first from ``x0`` (scaled), each
        next from the previous finite one; SI fits and their covariances."""
        unit = np.r_[[pb.pscale] * 3, [pb.mscale] * 3]
        pm = np.full((idx.size, 6), np.nan)
        cov = np.full((idx.size, 6, 6), np.nan)
        prev = x0
        for i, k in enumerate(idx):
            x, c, _ = self._fit(pb, int(k), prev)
            pm[i], cov[i] = x * unit, c
            if np.all(np.isfinite(x)):
                prev = x
        return pm, cov

    def _cold(self, pb, k: int) -> tuple[np.ndarray, np.ndarray, float] | None:
        """Sample ``k``'s cold fit: the grid start, then Nelder-Mead and LM
        (:func:`~magfilter.estimators.fluxfit.fit_one`, as :func:`line_guess`)."""
        self.grid_starts += 1
        g = grid_start(pb, k, np.flatnonzero(pb.usable[k]))
        if g is None:
            return None
        self.fits += 1
        x, c, f, _ = fit_one(pb, k, g)
        return x, c, f

    def __call__(self, shot: Shot, pb, end: int, w: int, sc: SeedConfig) -> list[np.ndarray]:
        """The guesses (12-states at sample ``end``) on ``shot`` (the record
        cut after ``end``) with its fit problem ``pb``: the ``w`` line, then
        the ``2 w`` line; a window is left out where it starts before the
        record, its first sample has fewer than ``min_channels`` usable
        channels or no finite grid start, or it has under three finite fits."""
        out: list[np.ndarray] = []
        unit = np.r_[[pb.pscale] * 3, [pb.mscale] * 3]
        with np.errstate(all="ignore"):
            for win in (w, 2 * w):
                k = end - win + 1
                if k < 0 or int(pb.usable[k].sum()) < sc.min_channels:
                    continue
                cold = self._cold(pb, k)
                if cold is None:
                    continue
                idx = np.arange(k + 1, end + 1)
                pm, cov = self._run(pb, idx, cold[0])
                g = _line_state(shot, np.r_[k, idx], np.vstack([cold[0] * unit, pm]),
                                np.concatenate([cold[1][None], cov]), end)
                if g is not None:
                    out.append(g)
        return out
