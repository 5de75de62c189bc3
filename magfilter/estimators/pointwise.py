"""The AFRL report's preferred method: a 6-parameter fit per sample to the
integrated field.

1. Integrate each coil's voltage (trapezoid) to the field along its axis,
   after removing the DC offset estimated from the pre-trigger samples
   (:func:`magfilter.preprocess.integrate_flux`).
2. At every sample, fit position ``p`` and moment ``m`` to the C field values:
   Nelder-Mead first (scipy's, the report's ``fminsearch``), then
   Levenberg-Marquardt from its result (the report's ``nlinfit``), keeping the
   one with the lower sum of squares.  Each sample starts from the previous
   one; the first of a run starts from a grid search along the array in which
   ``m`` is solved linearly for each candidate ``p``.
3. Velocity and dipole rate come from a local quadratic derivative of the
   fitted sequence; the covariance of ``(p, m)`` is ``(J^T W J)^-1`` from the LM
   Jacobian with ``W`` the integrated-noise variance, scaled by the reduced
   chi-square where that exceeds one.

Samples where the fit is not determined are ``valid = False``: fewer than
``min_channels`` usable channels, no signal above ``snr`` times the integrated
noise or
below ``min_relative_signal`` of the shot's strongest field, a fitted position outside the array's bounding box grown by half its
size, or a position standard deviation above ``max_position_std``.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from ..data import Shot, Track
from ..physics import coil_flux_density, flux_density_jacobian, flux_kernel
from ..preprocess import integrate_flux
from .common import (
    block_covariance,
    channel_report,
    channels_of,
    load_config,
    local_derivative,
    ls_covariance,
    make_track,
    nm_then_lm,
    run_chunks,
)

NAME = "pointwise"


@dataclass
class _Problem:
    flux: np.ndarray
    sigma: np.ndarray
    usable: np.ndarray
    position: np.ndarray
    axis: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    pscale: float
    mscale: float


def flux_problem(shot: Shot, ch, b0: np.ndarray | None = None) -> _Problem:
    """The integrated-field fit problem of a shot: flux, its noise, usable
    samples, coil geometry and the grid-search box (the coils' bounding box
    shrunk by a tenth of its size on each side)."""
    flux, var = integrate_flux(shot, ch, b0)
    pos = shot.coils.position
    lo, hi = pos.min(axis=0), pos.max(axis=0)
    span = hi - lo
    return _Problem(flux, np.sqrt(var), ch.usable(shot.voltage), np.ascontiguousarray(pos),
                    np.ascontiguousarray(shot.coils.axis), lo + 0.1 * span, hi - 0.1 * span, 0.1, 1.0)


def determined_samples(pb: _Problem, sc: dict) -> tuple[np.ndarray, np.ndarray]:
    """Samples where the field says something: at least ``min_channels``
    usable channels, some channel above ``snr`` times its integrated noise, and
    the strongest channel above ``min_relative_signal`` of the shot's peak.

    Returns
    -------
    mask : (N,) bool array
    snr : (N,) array
        Largest channel signal-to-noise ratio at each sample.
    """
    snr = np.nanmax(np.where(pb.usable, np.abs(pb.flux) / pb.sigma, 0.0), axis=1)
    strength = np.nanmax(np.where(pb.usable, np.abs(pb.flux), 0.0), axis=1)
    enough = pb.usable.sum(axis=1) >= sc["min_channels"]
    return enough & (snr > sc["snr"]) & (strength > sc["min_relative_signal"] * np.nanmax(strength)), snr


def grown_box(shot: Shot) -> tuple[np.ndarray, np.ndarray]:
    """The coils' bounding box grown by half its size on each side: fitted
    positions outside it are not determined."""
    pos = shot.coils.position
    lo, hi = pos.min(axis=0), pos.max(axis=0)
    return lo - 0.5 * (hi - lo), hi + 0.5 * (hi - lo)


def _flux_at(theta: np.ndarray, pb: _Problem, out: np.ndarray | None = None) -> np.ndarray:
    """Field along every coil axis for scaled fit parameters ``theta``."""
    out = np.empty(pb.position.shape[0]) if out is None else out
    flux_kernel(theta[:3] * pb.pscale, theta[3:] * pb.mscale, pb.position, pb.axis, out)
    return out


def _residual(theta: np.ndarray, pb: _Problem, k: int, cols: np.ndarray, out: np.ndarray) -> np.ndarray:
    _flux_at(theta, pb, out)
    return (out[cols] - pb.flux[k, cols]) / pb.sigma[k, cols]


def _jac(theta: np.ndarray, pb: _Problem, k: int, cols: np.ndarray) -> np.ndarray:
    p = theta[None, :3] * pb.pscale
    m = theta[None, 3:] * pb.mscale
    j = flux_density_jacobian(p, m, pb.position[cols], pb.axis[cols])[0]
    return j * np.r_[[pb.pscale] * 3, [pb.mscale] * 3][None] / pb.sigma[k, cols][:, None]


def _grid_start(pb: _Problem, k: int, cols: np.ndarray) -> np.ndarray:
    """Best grid position with the moment solved by weighted linear least squares."""
    ext = 0.4 * (pb.hi[0] - pb.lo[0])
    gx = np.linspace(pb.lo[0] - ext, pb.hi[0] + ext, 31)
    gy = np.linspace(pb.lo[1], pb.hi[1], 5)
    gz = np.linspace(pb.lo[2], pb.hi[2], 5)
    cand = np.stack(np.meshgrid(gx, gy, gz, indexing="ij"), -1).reshape(-1, 3)
    w = 1.0 / pb.sigma[k, cols]
    best, best_cost = None, np.inf
    for p in cand:
        a = flux_density_jacobian(p[None], np.zeros((1, 3)), pb.position[cols], pb.axis[cols])[0, :, 3:]
        aw = a * w[:, None]
        bw = pb.flux[k, cols] * w
        m, *_ = np.linalg.lstsq(aw, bw, rcond=None)
        cost = np.sum((aw @ m - bw) ** 2)
        if cost < best_cost:
            best, best_cost = np.r_[p / pb.pscale, m / pb.mscale], cost
    return best


def _fit_one(pb: _Problem, k: int, x0: np.ndarray, lm_only: bool = False
             ) -> tuple[np.ndarray, np.ndarray, float, int]:
    """NM then LM from ``x0`` (scaled); the lower sum of squares wins
    (``lm_only``: LM alone, for warm-started refits).

    Returns scaled parameters, their (6, 6) covariance in SI, the sum of
    squares (whitened), and which won (1 = NM, 2 = LM, as in the report).
    """
    cols = np.flatnonzero(pb.usable[k])
    buf = np.empty(pb.position.shape[0])
    if lm_only:
        from scipy.optimize import least_squares

        fit = least_squares(lambda th: _residual(th, pb, k, cols, buf), x0, jac=lambda th: _jac(th, pb, k, cols),
                            method="lm", xtol=1e-12, ftol=1e-12)
        cost, x, which = float(2 * fit.cost), fit.x, 2
    else:
        cost, x, which = nm_then_lm(lambda th: _residual(th, pb, k, cols, buf), lambda th: _jac(th, pb, k, cols),
                                    x0, np.r_[[0.005] * 3, [0.02] * 3])
    scale = np.r_[[pb.pscale] * 3, [pb.mscale] * 3]
    return x, ls_covariance(_jac(x, pb, k, cols), cost, 6) * np.outer(scale, scale), cost, which


def _fit_run(index: np.ndarray, pb: _Problem, starts: np.ndarray | None = None, lm_only: bool = False
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Fit a run of consecutive samples, each warm-started from the previous
    (or from ``starts[k]``, SI units, where given and finite)."""
    x = np.full((index.size, 6), np.nan)
    cov = np.full((index.size, 6, 6), np.nan)
    cost = np.full(index.size, np.nan)
    which = np.zeros(index.size, int)
    prev = None
    unit = np.r_[[pb.pscale] * 3, [pb.mscale] * 3]
    with np.errstate(all="ignore"):
        for i, k in enumerate(index):
            if starts is not None and np.all(np.isfinite(starts[k])):
                prev = starts[k] / unit
            x0 = _grid_start(pb, k, np.flatnonzero(pb.usable[k])) if prev is None else prev
            xi, ci, fi, wi = _fit_one(pb, k, x0, lm_only and prev is not None)
            dof = max(int(pb.usable[k].sum()) - 6, 1)
            if prev is not None and fi > 25.0 * dof:
                # lost track: restart from the grid and keep the better
                xg, cg, fg, wg = _fit_one(pb, k, _grid_start(pb, k, np.flatnonzero(pb.usable[k])))
                if fg < fi:
                    xi, ci, fi, wi = xg, cg, fg, wg
            x[i], cov[i], cost[i], which[i] = xi * unit, ci, fi, wi
            prev = xi
    return x, cov, cost, which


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


TAIL_SAMPLES = 8
"""Samples on each side of the fitted span that enter the joint solve with
the field of the extrapolated trajectory (:func:`_tail_rows`)."""

TAIL_MODEL_ERROR = 0.3
"""Relative error taken for the field of the extrapolated trajectory."""


def _tail_rows(shot: Shot, pb: _Problem, pm: np.ndarray, ok: np.ndarray, sigma: np.ndarray, n_line: int = 40
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Samples outside the fitted span, with the field the trajectory
    extrapolated to them predicts, for the joint solve of the constants.

    Inside the array only, the field's constant ``b0_c`` and the ramp
    ``beta_c t`` of an unmeasured offset are nearly degenerate with the
    per-sample fits (measured on straight_yaw started 0.7 m out: the ramp
    came out at five noise deviations of offset, with none in the record,
    and pointwise 8.4 mm against 0.51 mm without the ramp).  Before and
    after the array the field is small and the extrapolation good enough:
    there the integrated field pins ``b0 + beta t`` directly.  Each side
    takes :data:`TAIL_SAMPLES` samples spread over those between the
    record's end and the fitted span whose extrapolated position is outside
    the coils' bounding box grown by half its size (:func:`grown_box`), the
    field from a straight line (constant moment)
    through the ``n_line`` nearest fits, with a relative model error of
    :data:`TAIL_MODEL_ERROR` beside the integrated noise.

    Returns
    -------
    k : (T,) int array
        The samples.
    field : (T, C) array
        Predicted field along each coil axis.
    w : (T, C) array
        Weights (1/std), zero where a channel is not usable.
    """
    idx = np.flatnonzero(ok & np.all(np.isfinite(pm), axis=1))
    ks, fields = [], []
    if idx.size < 3:
        return np.zeros(0, int), np.zeros((0, pb.flux.shape[1])), np.zeros((0, pb.flux.shape[1]))
    n = shot.n_samples
    lo, hi = grown_box(shot)
    for near, span in ((idx[:n_line], np.arange(0, idx[0])), (idx[-n_line:], np.arange(idx[-1] + 1, n))):
        if span.size == 0 or near.size < 3:
            continue
        t = shot.time[near] - shot.time[0]
        coef, *_ = np.linalg.lstsq(np.vander(t, 2), pm[near, :3], rcond=None)
        line = (shot.time[span] - shot.time[0])[:, None] * coef[0][None] + coef[1][None]
        span = span[np.any((line < lo) | (line > hi), axis=1)]      # outside the grown box only
        if span.size == 0:
            continue
        pick = np.unique(span[np.linspace(0, span.size - 1, min(TAIL_SAMPLES, span.size)).round().astype(int)])
        p = (shot.time[pick] - shot.time[0])[:, None] * coef[0][None] + coef[1][None]
        m = np.broadcast_to(np.median(pm[near, 3:], axis=0), p.shape)
        ks.append(pick)
        fields.append(coil_flux_density(p, np.ascontiguousarray(m), shot.coils.position, shot.coils.axis))
    if not ks:
        return np.zeros(0, int), np.zeros((0, pb.flux.shape[1])), np.zeros((0, pb.flux.shape[1]))
    k, field = np.concatenate(ks), np.concatenate(fields)
    std = np.sqrt(sigma[k] ** 2 + (TAIL_MODEL_ERROR * field) ** 2)
    w = np.where(pb.usable[k] & np.isfinite(pb.flux[k]), 1.0 / std, 0.0)
    return k, field, w


def coil_constants(shot: Shot, pb: _Problem, pm: np.ndarray, ok: np.ndarray, slope: bool,
                   iterations: int = 20, tail: bool = True, sigma: np.ndarray | None = None
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-coil constants of the integrated field, jointly with the fits.

    The integrated field is the coil's field less its value ``b0_c`` at the
    record's first sample and, where the DC offsets were not measured, less
    a ramp ``beta_c (t - t_0)`` (an offset error ``s_c beta_c`` integrates to
    it).  Over the samples ``ok``, Gauss-Newton solves for every sample's
    ``(p, m)`` and the constants together, minimising the whitened misfit of
    ``field(p_k, m_k) = flux_k + b0 + beta t_k``: each sample's 6 unknowns are
    eliminated (Schur complement), leaving a ``C`` (or ``2C``) system for
    the constants, so the cost is linear in the samples.  The constants are
    unknowns of the fit, not an extrapolation from its ends; with ``tail``,
    samples before and after the fitted span add the field of the
    extrapolated trajectory as observations of the constants alone
    (:func:`_tail_rows`: without them the ramp is nearly degenerate with
    the fits).  ``sigma`` ((N, C), default ``pb.sigma``) weights the
    misfit: with the ramp an unknown, the integrated noise without the
    offset-error ramp (:func:`_walk_sigma` from the start), or the late
    samples are weighted as if the ramp were not being fitted.

    Returns
    -------
    b0, beta : (C,) arrays (T, T/s); beta is zero unless ``slope``.
    pm : (N, 6) array, the jointly fitted ``(p, m)`` (NaN outside ``ok``).
    """
    c = pb.flux.shape[1]
    g = np.zeros(2 * c if slope else c)
    idx = np.flatnonzero(ok & np.all(np.isfinite(pm), axis=1))
    out = np.full_like(pm, np.nan)
    if idx.size < 8:
        return g[:c], np.zeros(c), out
    x = pm[idx].copy()
    t = shot.time[idx] - shot.time[0]
    sigma = pb.sigma if sigma is None else sigma
    w = np.where(pb.usable[idx], 1.0 / sigma[idx], 0.0)                      # (K, C)
    d = np.zeros((idx.size, c, g.size))                                       # d(model)/d(g), whitened
    d[:, np.arange(c), np.arange(c)] = -w
    if slope:
        d[:, np.arange(c), c + np.arange(c)] = -w * t[:, None]
    eye6 = np.eye(6)
    # rows that see the constants only: samples outside the fitted span
    tk, tfield, tw = _tail_rows(shot, pb, pm, ok, sigma) if tail else (np.zeros(0, int), None, None)
    td = np.zeros((tk.size, c, g.size))
    if tk.size:
        td[:, np.arange(c), np.arange(c)] = -tw
        if slope:
            td[:, np.arange(c), c + np.arange(c)] = -tw * (shot.time[tk] - shot.time[0])[:, None]
        tdtd = np.einsum("kcg,kch->gh", td, td)

    def tail_misfit(gg: np.ndarray) -> np.ndarray:
        if not tk.size:
            return np.zeros((0, c))
        tgt = pb.flux[tk] + gg[None, :c] + (gg[None, c:] * (shot.time[tk] - shot.time[0])[:, None] if slope else 0.0)
        return np.nan_to_num((tfield - tgt) * tw)

    def misfit(xx: np.ndarray, gg: np.ndarray) -> np.ndarray:
        pred = coil_flux_density(xx[:, :3], xx[:, 3:], shot.coils.position, shot.coils.axis)
        tgt = pb.flux[idx] + gg[None, :c] + (gg[None, c:] * t[:, None] if slope else 0.0)
        return np.nan_to_num((pred - tgt) * w)

    def total(xx: np.ndarray, gg: np.ndarray) -> float:
        return float(np.sum(misfit(xx, gg) ** 2) + np.sum(tail_misfit(gg) ** 2))

    cost = total(x, g)
    lam = 1e-6
    for _ in range(iterations):
        e = misfit(x, g)
        a = flux_density_jacobian(x[:, :3], x[:, 3:], shot.coils.position, shot.coils.axis) * w[:, :, None]
        a = np.nan_to_num(a)
        ata = np.einsum("kci,kcj->kij", a, a)
        scale = np.einsum("kii->ki", ata).mean(axis=1)[:, None, None]
        inv = np.linalg.inv(ata + lam * scale * eye6)
        atd = np.einsum("kci,kcg->kig", a, d)
        ate = np.einsum("kci,kc->ki", a, e)
        dtd = np.einsum("kcg,kch->gh", d, d)
        dte = np.einsum("kcg,kc->g", d, e)
        if tk.size:
            dtd = dtd + tdtd
            dte = dte + np.einsum("kcg,kc->g", td, tail_misfit(g))
        s_mat = dtd - np.einsum("kig,kij,kjh->gh", atd, inv, atd)
        rhs = dte - np.einsum("kig,kij,kj->g", atd, inv, ate)
        s_mat += 1e-9 * np.trace(s_mat) / g.size * np.eye(g.size)
        dg = -np.linalg.solve(s_mat, rhs)
        dx = -np.einsum("kij,kj->ki", inv, ate + np.einsum("kig,g->ki", atd, dg))
        new_cost = total(x + dx, g + dg)
        if not new_cost < cost:
            lam *= 100.0
            continue
        x, g, lam = x + dx, g + dg, max(lam / 10.0, 1e-9)
        rel = (cost - new_cost) / max(cost, 1e-300)
        cost = new_cost
        if rel < 1e-9:
            break
    out[idx] = x
    return g[:c], (g[c:] if slope else np.zeros(c)), out


def _walk_sigma(shot: Shot, ch, t_ref: float, n_offset: int) -> np.ndarray:
    """(N, C) std of the integrated noise once the constants are fitted:
    a random walk from ``t_ref`` (the fitted samples' median time), where the
    constants pin it, not from the record's start; plus the ramp of the
    offset error (its estimate from ``n_offset`` samples), from ``t_ref``
    too (cf. :func:`magfilter.preprocess.integrate_flux`); ``n_offset = 0``:
    no ramp term (the ramp is an unknown of the fit)."""
    dt = float(np.median(np.diff(shot.time)))
    lag = np.abs(shot.time - t_ref)
    var = np.maximum(lag * dt, dt ** 2) + (lag ** 2 / n_offset if n_offset > 0 else 0.0)
    return np.sqrt(var)[:, None] * (ch.noise / shot.coils.sensitivity)[None]


CONSTANTS_POSITION_STD = 0.005
"""First fits that enter the joint solve for the constants: position std below this (m)."""

JOINT_ROUNDS = 1
"""Joint solves of the constants (each followed by the per-sample refits)
after the first pointwise fit."""


def fit_pointwise(shot: Shot, config: dict | None = None, progress: bool = False
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict]:
    """Per-sample (p, m) fits and their covariances.

    Returns
    -------
    pm : (N, 6) array
        Fitted position (m) and moment (A m^2); NaN where not fitted.
    cov : (N, 6, 6) array
    valid : (N,) bool array
    info : dict
        ``nm_selected``, ``lm_selected`` counts, ``channels_masked``, ``offsets``...
    """
    cfg = load_config(overrides=config) if config is None or "seed" not in config else config
    sc = cfg["seed"]
    ch = channels_of(shot, cfg)
    pb = flux_problem(shot, ch)
    flux, usable = pb.flux, pb.usable
    cand, snr = determined_samples(pb, sc)
    fit_idx = np.flatnonzero(cand)
    enough = usable.sum(axis=1) >= sc["min_channels"]
    n = shot.n_samples
    pm = np.full((n, 6), np.nan)
    cov = np.full((n, 6, 6), np.nan)
    cost = np.full(n, np.nan)
    which = np.zeros(n, int)
    b0 = np.zeros(len(shot.coils))
    if fit_idx.size:
        # moment scale from a first fit at the strongest sample
        kmax = int(fit_idx[np.argmax(snr[fit_idx])])
        x0 = _grid_start(pb, kmax, np.flatnonzero(usable[kmax]))
        pb.mscale = max(float(np.linalg.norm(x0[3:])), 1e-12)
        slope = not ch.offsets_measured
        rounds = [None] + (["joint"] * JOINT_ROUNDS if sc["far_field_correction"] else [])
        ramp = np.zeros(len(shot.coils))
        for r, pas in enumerate(rounds):
            starts = None
            if pas == "joint":
                with np.errstate(invalid="ignore"):
                    pstd = np.sqrt(np.max(np.einsum("nii->ni", cov[:, :3, :3]), axis=1))
                # only well-determined first fits: loose ones lead the joint
                # solve to another minimum (measured: 11.6 mm inside the array
                # with the 2 cm limit, 0.52 mm with 5 mm, on straight_yaw
                # started 0.7 m out, 50 kHz, 0.1 % noise)
                good = np.all(np.isfinite(pm), axis=1) & (pstd < CONSTANTS_POSITION_STD)
                walk = _walk_sigma(shot, ch, float(shot.time[0]), 0) if slope else None
                # the far samples only with the ramp an unknown: with measured offsets
                # the integrated field still drifts by the offset estimate's error, and
                # pinning b0 at the record's ends then costs accuracy (measured on
                # straight_yaw far 0.1 %: 0.43 mm without them, 1.43 mm with them)
                b0, ramp, joint = coil_constants(shot, pb, pm, good, slope, sigma=walk, tail=slope)
                pb.flux = flux + b0[None] + ramp[None] * (shot.time - shot.time[0])[:, None]
                if good.sum() >= 8:
                    pb.sigma = _walk_sigma(shot, ch, float(np.median(shot.time[good])),
                                           max(ch.n_pretrigger, ch.offset_samples, int(good.sum())))
                starts = np.where(np.isfinite(joint), joint, pm)
            last = r == len(rounds) - 1
            results = run_chunks(functools.partial(_fit_run, pb=pb, starts=starts, lm_only=pas is not None and not last),
                                 fit_idx, int(sc["chunk"]), int(sc["workers"]), progress,
                                 "pointwise fit" + (f" (joint constants, round {r})" if pas else ""))
            for idx, (x, c, f, w) in results:
                pm[idx], cov[idx], cost[idx], which[idx] = x, c, f, w
    grow_lo, grow_hi = grown_box(shot)
    with np.errstate(invalid="ignore"):
        pstd = np.sqrt(np.einsum("nii->ni", cov[:, :3, :3]))
        valid = (np.all(np.isfinite(pm), axis=1) & enough
                 & np.all((pm[:, :3] >= grow_lo) & (pm[:, :3] <= grow_hi), axis=1)
                 & (np.max(pstd, axis=1) < sc["max_position_std"]))
    info = {"nm_selected": int((which == 1).sum()), "lm_selected": int((which == 2).sum()),
            "fitted_samples": int(fit_idx.size), "pretrigger_samples": ch.n_pretrigger,
            "far_field_b0_max": float(np.max(np.abs(b0))),
            "auto_integration_constants": ("per-coil field at the start" + (" and offset ramp" if not
                                           ch.offsets_measured else "") + f", jointly over the fits "
                                           f"({JOINT_ROUNDS} rounds)") if sc["far_field_correction"] else "off",
            **ch.auto_attrs(),
            "median_cost": float(np.nanmedian(cost)) if fit_idx.size else np.nan, **channel_report(shot, ch)}
    return pm, cov, valid, info


def track(shot: Shot, config: dict | None = None, progress: bool = False) -> Track:
    """Run the pointwise baseline on a shot.

    Parameters
    ----------
    shot : Shot
    config : dict, optional
        As :func:`magfilter.estimators.common.load_config` returns.
    progress : bool
        Show a progress bar.
    """
    cfg = config or load_config()
    pm, cov6, ok, info = fit_pointwise(shot, cfg, progress)
    half = int(cfg["seed"]["derivative_half_width"])
    dp, dpv, okp = local_derivative(shot.time, pm[:, :3], cov6[:, :3, :3], ok, half)
    dm, dmv, okm = local_derivative(shot.time, pm[:, 3:], cov6[:, 3:, 3:], ok, half)
    n = shot.n_samples
    state = np.concatenate([pm[:, :3], dp, pm[:, 3:], dm], axis=1)
    cov = block_covariance([(slice(3, 6), dpv), (slice(9, 12), dmv)], n)
    idx = np.r_[0:3, 6:9]
    cov[:, idx[:, None], idx[None, :]] = cov6
    return make_track(shot, NAME, state, cov, ok & okp & okm, info)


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


def polarity_check(shot: Shot, ch, n_fits: int = 8, limit: float = -0.3, among: np.ndarray | None = None
                   ) -> tuple[np.ndarray, np.ndarray]:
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

    Returns
    -------
    flipped : (C,) bool array
    slope : (C,) array
        NaN where not judged (or where no sample is determined).
    """
    from scipy.optimize import least_squares

    from .common import DEFAULTS

    c = len(shot.coils)
    slope = np.full(c, np.nan)
    if ch.flipped is None:
        ch.flipped = np.zeros(c, bool)
    if ch.n_pretrigger == 0:
        return np.zeros(c, bool), slope
    pb = flux_problem(shot, ch)
    pb.usable &= np.cumsum(~ch.usable(shot.voltage), axis=0) <= 2
    sc = DEFAULTS["seed"]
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
            if cols.size < sc["min_channels"] + 3:
                continue
            x_all = _fit_one(pb, k, _grid_start(pb, k, cols))[0]
            for s in np.unique(sensors[cols]):
                out = cols[sensors[cols] == s]
                keep = cols[sensors[cols] != s]
                fit = least_squares(lambda th: _residual(th, pb, k, keep, buf), x_all,
                                    jac=lambda th: _jac(th, pb, k, keep), method="lm")
                pred = _flux_at(fit.x, pb)[out] / pb.sigma[k, out]
                num[out] += pred * pb.flux[k, out] / pb.sigma[k, out]
                den[out] += pred ** 2
        seen = np.sqrt(den) > 5.0
        slope = np.where(seen, num / den, np.nan)
    return np.nan_to_num(slope, nan=1.0) < limit, slope


def determined_at(shot: Shot, ch, k: int, sc: dict) -> bool:
    """Whether one cold fit at sample ``k`` is good enough to seed from
    (:func:`initial_state`'s test: at least ``min_channels`` usable channels,
    position std below ``init_position_std``, inside the grown box)."""
    pb = flux_problem(shot, ch)
    cols = np.flatnonzero(pb.usable[k])
    if cols.size < sc["min_channels"]:
        return False
    lo, hi = grown_box(shot)
    with np.errstate(all="ignore"):
        x, c, _, _ = _fit_one(pb, k, _grid_start(pb, k, cols))
        p = x[:3] * pb.pscale
        std = float(np.max(np.sqrt(np.diag(c)[:3])))
    return bool(np.all(p >= lo) and np.all(p <= hi) and std < sc["init_position_std"])


def initial_state(shot: Shot, config: dict | None = None, ch=None, stride: int = 32,
                  inflate: float = 4.0, fallback: bool = True) -> tuple[int, np.ndarray, np.ndarray, dict]:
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
        As :func:`magfilter.estimators.common.load_config` returns.
    ch : Channels, optional
        The shot's channel analysis, if the caller has it already.
    fallback : bool
        Take the best fit found when none reaches ``init_position_std``
        (False: a causal caller, whose record may not have reached its good
        samples yet).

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
    cfg = config or load_config()
    sc = cfg["seed"]
    window = int(sc["init_window"])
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
        if usable[k].sum() < sc["min_channels"]:
            return None
        x, c, _, _ = _fit_one(pb, k, _grid_start(pb, k, np.flatnonzero(usable[k])))
        fits += 1
        p = x[:3] * pb.pscale
        with np.errstate(invalid="ignore"):
            std = float(np.max(np.sqrt(np.diag(c)[:3])))
            inside = bool(np.all(p >= lo) and np.all(p <= hi))
        if inside and std < best[0]:
            best[:] = [std, k, x]
        return x if (inside and std < limit) else None

    # coarse steps from the trigger, then bisection back to the first sample
    # whose fit is good enough to start from (init_position_std); if none is,
    # the best fit found, provided it is determined at all (max_position_std)
    limit = sc["init_position_std"]
    start = None
    prev = max(ch.trigger, 0)
    for k in range(prev, n - window - 1, stride):
        x = determined(k, limit)
        if x is not None:
            start = (k, x)
            break
        prev = k
    if start is None and fallback and best[0] < sc["max_position_std"]:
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
    pm, cov6 = _fit_run(idx, pb, starts=seeds)[:2]
    # remove the far-field integration constant and refit
    pb.flux = flux + _far_field(shot, np.where(np.arange(n)[:, None] >= k, np.nan, 0.0) + _spread(pm, idx, n),
                                _spread(cov6, idx, n), idx, np.inf)[None]
    seeds[idx] = pm
    pm, cov6 = _fit_run(idx, pb, starts=seeds)[:2]
    fits += 2 * window
    k0 = k + window
    t = shot.time[idx]
    var6 = np.einsum("nii->ni", cov6)
    p0, v0, pvar, vvar = _line_fit(t, pm[:, :3], var6[:, :3], shot.time[k0])
    m0, md0, mvar, mdvar = _line_fit(t, pm[:, 3:], var6[:, 3:], shot.time[k0])
    x0 = np.r_[p0, v0, m0, md0]
    p_init = np.diag(np.r_[pvar, vvar, mvar, mdvar]) * inflate
    return k0, x0, p_init, {"init_sample": int(k0), "init_fits": int(fits)}
