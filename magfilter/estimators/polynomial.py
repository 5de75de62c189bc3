"""The AFRL report's whole-shot model: x, y, z, mx, my, mz each a 4th-order
polynomial of time (30 parameters), fitted to all integrated-field samples
by chi-square minimisation.

The fit window is every sample where the field is determined (the
pointwise method's signal criteria).  Time is normalised to ``tau = (t - tc) / T``
over the window.  The fit starts from the pointwise seed (a straight line at
the seed's velocity and dipole rate) and runs scipy's trust-region
least squares with the analytic Jacobian.  The field at the record's start is
taken from the seed line extrapolated back (as in the pointwise method).

Chi-square here treats the integrated noise as independent between samples;
it is a random walk, so the covariance ``(J^T W J)^-1`` is scaled by the
reduced chi-square where that exceeds one, and mapped to each sample's state
(position and moment from the polynomials, velocity and dipole rate from
their derivatives).  The polynomials' own model error is then added, as
measured sample by sample from the misfit (:func:`_model_error`).
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import least_squares

from ..config import Config, as_config
from ..data import Shot, Track
from ..health import channels_of
from ..physics import coil_flux_density, flux_density_jacobian
from .common import UndeterminedShot, ls_covariance, make_track
from .fluxfit import determined_samples, flux_problem
from .seed import initial_state

NAME = "polynomial"
DEGREE = 4


def _basis(tau: np.ndarray, scale: float) -> tuple[np.ndarray, np.ndarray]:
    """(N, 5) powers of tau and (N, 5) their time derivatives."""
    pw = np.vander(tau, DEGREE + 1, increasing=True)
    d = np.zeros_like(pw)
    d[:, 1:] = pw[:, :-1] * np.arange(1, DEGREE + 1) / scale
    return pw, d


MISFIT_HALF_WIDTH = 5
"""Half width (samples) of the running mean of the misfit displacements."""


def _model_error(pm: np.ndarray, target: np.ndarray, w: np.ndarray, ok: np.ndarray, pos: np.ndarray,
                 axis: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The polynomials' model error, measured: at each sample, the
    Gauss-Newton step ``d_k`` in ``(p, m)`` that the sample's own residuals
    ask for (the pointwise fit's correction to the polynomial there).

    Four polynomials of time cannot follow a real flight: their error is
    systematic, correlated over the record, so the chi-square scaling of
    ``(J^T W J)^-1`` does not reach it (coverage was 0.00 everywhere on
    ``hard_records.md``).  The covariance added is the running mean of
    ``d d^T``'s diagonal over ``2 MISFIT_HALF_WIDTH + 1`` samples, for
    position and moment, and that of the time derivative of ``d`` for
    velocity and dipole rate; ``d`` also carries the sample's noise, so the band errs wide where
    the noise dominates.

    Returns
    -------
    cov : (K, 12, 12) array
    pos_std : (K,) array
        Largest position standard deviation added, m.
    """
    k = pm.shape[0]
    a = np.nan_to_num(flux_density_jacobian(pm[:, :3], pm[:, 3:], pos, axis) * w[:, :, None])
    r = np.nan_to_num((coil_flux_density(pm[:, :3], pm[:, 3:], pos, axis) - target) * w)
    a = np.where(ok[:, :, None], a, 0.0)
    r = np.where(ok, r, 0.0)
    ata = np.einsum("kci,kcj->kij", a, a)
    atr = np.einsum("kci,kc->ki", a, r)
    d = np.zeros((k, 6))
    for i in range(k):
        try:
            d[i] = -np.linalg.lstsq(ata[i], atr[i], rcond=1e-12)[0]
        except np.linalg.LinAlgError:
            d[i] = 0.0
    dd = np.gradient(d, t, axis=0) if k > 1 else np.zeros_like(d)
    h = MISFIT_HALF_WIDTH
    kernel = np.ones(2 * h + 1)

    cnt = np.convolve(np.ones(k), kernel, "same")[:, None]

    def running_square(x: np.ndarray) -> np.ndarray:
        """Running mean of ``x**2`` per component, (K, 6)."""
        return np.apply_along_axis(lambda col: np.convolve(col, kernel, "same"), 0, x * x) / cnt

    # the diagonal only: averaged outer products of a steady step are nearly
    # of rank one, and an error slightly off its direction falls far
    # outside (measured: coverage 0.06 with the full matrix)
    cd, cdd = (running_square(x)[:, :, None] * np.eye(6)[None] for x in (d, dd))
    cov = np.zeros((k, 12, 12))
    val, rate = np.r_[0:3, 6:9], np.r_[3:6, 9:12]
    cov[:, val[:, None], val[None, :]] = cd
    cov[:, rate[:, None], rate[None, :]] = cdd
    return cov, np.sqrt(np.max(np.einsum("kii->ki", cd[:, :3, :3]), axis=1))


def track(shot: Shot, config: Config | dict | None = None, progress: bool = False) -> Track:
    """Fit the whole-shot polynomial model."""
    cfg = as_config(config)
    sc = cfg.seed
    ch = channels_of(shot, cfg)
    k0, x0, _, info = initial_state(shot, cfg, ch)
    t_seed = shot.time[k0]
    p_start = x0[:3] + x0[3:6] * (shot.time[0] - t_seed)
    b0 = coil_flux_density(p_start[None], x0[6:9][None], shot.coils.position, shot.coils.axis)[0]
    pb = flux_problem(shot, ch, b0 if sc.far_field_correction else None)
    flux, usable = pb.flux, pb.usable
    win = np.flatnonzero(determined_samples(pb, sc)[0])
    if win.size < 2 * (DEGREE + 1):
        raise UndeterminedShot(shot.source, "voltage", f"only {win.size} samples determine the field")
    win = np.arange(win[0], win[-1] + 1)
    t = shot.time[win]
    tc, half = 0.5 * (t[0] + t[-1]), 0.5 * (t[-1] - t[0])
    pw, dpw = _basis((t - tc) / half, half)
    w = 1.0 / pb.sigma[win]
    ok = usable[win]
    pos, axis = shot.coils.position, shot.coils.axis

    # initial coefficients: the seed's straight line in p and m
    coef0 = np.zeros((DEGREE + 1, 6))
    for j, (val, rate) in enumerate(zip(np.r_[x0[:3], x0[6:9]], np.r_[x0[3:6], x0[9:12]])):
        coef0[0, j] = val + rate * (tc - t_seed)
        coef0[1, j] = rate * half
    cscale = np.abs(coef0).max(axis=0) + np.r_[[0.1] * 3, [1.0] * 3]

    def unpack(c: np.ndarray) -> np.ndarray:
        return c.reshape(DEGREE + 1, 6) * cscale

    def resid(c: np.ndarray) -> np.ndarray:
        pm = pw @ unpack(c)
        f = coil_flux_density(pm[:, :3], pm[:, 3:], pos, axis)
        return ((f - flux[win]) * w)[ok]

    def jac(c: np.ndarray) -> np.ndarray:
        pm = pw @ unpack(c)
        j = flux_density_jacobian(pm[:, :3], pm[:, 3:], pos, axis) * w[:, :, None]   # (N, C, 6)
        full = j[:, :, None, :] * pw[:, None, :, None] * cscale[None, None, None, :]  # (N, C, 5, 6)
        return full[ok].reshape(-1, (DEGREE + 1) * 6)

    # the integration constants (each coil's field at the record's start, and
    # the ramp of an offset no pre-trigger measured) are unknowns of the fit,
    # beside the 30 coefficients: the seed's extrapolated b0 only starts them
    slope = not ch.offsets_exact
    c = flux.shape[1]
    n_g = 2 * c if slope else c
    tt = (t - shot.time[0])[:, None]
    gscale = np.full(n_g, max(float(np.nanmax(np.abs(flux[win]))), 1e-30) * 1e-2)
    if slope:
        gscale[c:] /= max(float(tt[-1, 0]), 1e-30)
    ncoef = (DEGREE + 1) * 6
    gjac = np.zeros(ok.shape + (n_g,))
    gjac[:, np.arange(c), np.arange(c)] = -w * gscale[:c]
    if slope:
        gjac[:, np.arange(c), c + np.arange(c)] = -w * tt * gscale[c:]
    gjac = gjac[ok]

    def consts(u: np.ndarray) -> np.ndarray:
        g = u[ncoef:] * gscale
        return g[None, :c] + (g[None, c:] * tt if slope else 0.0)

    def resid_g(u: np.ndarray) -> np.ndarray:
        pm = pw @ unpack(u[:ncoef])
        f = coil_flux_density(pm[:, :3], pm[:, 3:], pos, axis)
        return ((f - flux[win] - consts(u)) * w)[ok]

    def jac_g(u: np.ndarray) -> np.ndarray:
        return np.hstack([jac(u[:ncoef]), gjac])

    res = least_squares(resid_g, np.r_[(coef0 / cscale).ravel(), np.zeros(n_g)], jac=jac_g, method="trf",
                        x_scale="jac", max_nfev=200, verbose=2 if progress else 0)
    g_fit = res.x[ncoef:] * gscale
    coef = unpack(res.x[:ncoef])
    dof = max(res.fun.size - res.x.size, 1)
    chi2 = float(2 * res.cost)
    # the coefficients' covariance with the constants' uncertainty in it
    ccov = ls_covariance(jac_g(res.x), chi2, res.x.size)[:ncoef, :ncoef]
    cs = np.tile(cscale, DEGREE + 1)
    ccov = ccov * np.outer(cs, cs)

    n = shot.n_samples
    state = np.full((n, 12), np.nan)
    cov = np.full((n, 12, 12), np.nan)
    pm, dpm = pw @ coef, dpw @ coef
    state[win] = np.concatenate([pm[:, :3], dpm[:, :3], pm[:, 3:], dpm[:, 3:]], axis=1)
    # state = A(t) vec(coef), vec row-major over (power, component)
    a = np.zeros((win.size, 12, coef.size))
    for j, col in enumerate((0, 1, 2, 6, 7, 8)):
        for d in range(DEGREE + 1):
            a[:, col, d * 6 + j] = pw[:, d]
            a[:, col + 3, d * 6 + j] = dpw[:, d]
    cov[win] = np.einsum("nip,pq,njq->nij", a, ccov, a)
    model_cov, model_std = _model_error(pm, flux[win] + consts(res.x), w, ok, pos, axis, shot.time[win])
    cov[win] += model_cov
    valid = np.zeros(n, bool)
    valid[win] = True
    info.update({"auto_integration_constants": "per-coil field at the start" + (" and offset ramp" if slope else "")
                 + " fitted with the polynomials", "integration_constant_max": float(np.max(np.abs(g_fit[:c] + b0)))
                 if sc.far_field_correction else float(np.max(np.abs(g_fit[:c])))})
    info["auto_model_error"] = (f"the polynomials' misfit, measured per sample (median position "
                                f"{1e3 * float(np.median(model_std)):.3g} mm), added to the covariance")
    info.update({"fit_samples": int(win.size), "chi2": chi2, "dof": int(dof), "nfev": int(res.nfev),
                 "success": bool(res.success)})
    return make_track(shot, NAME, state, cov, valid, info, ch)
