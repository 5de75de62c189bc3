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

import numpy as np

from ..config import Config, as_config
from ..data import Shot, Track
from ..health import channels_of
from ..physics import coil_flux_density, flux_density_jacobian
from .common import block_covariance, channel_report, local_derivative, make_track, run_chunks
from .fluxfit import FluxProblem, determined_samples, fit_run, flux_problem, grid_start, grown_box

NAME = "pointwise"


TAIL_SAMPLES = 8
"""Samples on each side of the fitted span that enter the joint solve with
the field of the extrapolated trajectory (:func:`_tail_rows`)."""

TAIL_MODEL_ERROR = 0.3
"""Relative error taken for the field of the extrapolated trajectory."""


def _tail_rows(shot: Shot, pb: FluxProblem, pm: np.ndarray, ok: np.ndarray, sigma: np.ndarray, n_line: int = 40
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


def coil_constants(shot: Shot, pb: FluxProblem, pm: np.ndarray, ok: np.ndarray, slope: bool,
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


def fit_pointwise(shot: Shot, config: Config | dict | None = None, progress: bool = False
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
    cfg = as_config(config)
    sc = cfg.seed
    ch = channels_of(shot, cfg)
    pb = flux_problem(shot, ch)
    flux, usable = pb.flux, pb.usable
    cand, snr = determined_samples(pb, sc)
    fit_idx = np.flatnonzero(cand)
    enough = usable.sum(axis=1) >= sc.min_channels
    n = shot.n_samples
    pm = np.full((n, 6), np.nan)
    cov = np.full((n, 6, 6), np.nan)
    cost = np.full(n, np.nan)
    which = np.zeros(n, int)
    b0 = np.zeros(len(shot.coils))
    if fit_idx.size:
        # moment scale from a first fit at the strongest sample
        kmax = int(fit_idx[np.argmax(snr[fit_idx])])
        x0 = grid_start(pb, kmax, np.flatnonzero(usable[kmax]))
        pb.mscale = max(float(np.linalg.norm(x0[3:])), 1e-12)
        slope = not ch.offsets_exact
        rounds = [None] + (["joint"] * JOINT_ROUNDS if sc.far_field_correction else [])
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
            results = run_chunks(functools.partial(fit_run, pb=pb, starts=starts, lm_only=pas is not None and not last),
                                 fit_idx, int(sc.chunk), int(sc.workers), progress,
                                 "pointwise fit" + (f" (joint constants, round {r})" if pas else ""))
            for idx, (x, c, f, w) in results:
                pm[idx], cov[idx], cost[idx], which[idx] = x, c, f, w
    grow_lo, grow_hi = grown_box(shot)
    with np.errstate(invalid="ignore"):
        pstd = np.sqrt(np.einsum("nii->ni", cov[:, :3, :3]))
        valid = (np.all(np.isfinite(pm), axis=1) & enough
                 & np.all((pm[:, :3] >= grow_lo) & (pm[:, :3] <= grow_hi), axis=1)
                 & (np.max(pstd, axis=1) < sc.max_position_std))
    info = {"nm_selected": int((which == 1).sum()), "lm_selected": int((which == 2).sum()),
            "fitted_samples": int(fit_idx.size), "pretrigger_samples": ch.n_pretrigger,
            "far_field_b0_max": float(np.max(np.abs(b0))),
            "auto_integration_constants": ("per-coil field at the start" + (" and offset ramp" if not
                                           ch.offsets_exact else "") + f", jointly over the fits "
                                           f"({JOINT_ROUNDS} rounds)") if sc.far_field_correction else "off",
            **ch.auto_attrs(),
            "median_cost": float(np.nanmedian(cost)) if fit_idx.size else np.nan, **channel_report(shot, ch)}
    return pm, cov, valid, info


def track(shot: Shot, config: Config | dict | None = None, progress: bool = False) -> Track:
    """Run the pointwise baseline on a shot.

    Parameters
    ----------
    shot : Shot
    config : dict, optional
        As :func:`magfilter.config.load_config` returns (or a dict of overrides).
    progress : bool
        Show a progress bar.
    """
    cfg = as_config(config)
    pm, cov6, ok, info = fit_pointwise(shot, cfg, progress)
    half = int(cfg.seed.derivative_half_width)
    dp, dpv, okp = local_derivative(shot.time, pm[:, :3], cov6[:, :3, :3], ok, half)
    dm, dmv, okm = local_derivative(shot.time, pm[:, 3:], cov6[:, 3:, 3:], ok, half)
    n = shot.n_samples
    state = np.concatenate([pm[:, :3], dp, pm[:, 3:], dm], axis=1)
    cov = block_covariance([(slice(3, 6), dpv), (slice(9, 12), dmv)], n)
    idx = np.r_[0:3, 6:9]
    cov[:, idx[:, None], idx[None, :]] = cov6
    return make_track(shot, NAME, state, cov, ok & okp & okm, info)
