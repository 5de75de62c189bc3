"""The integrated-field dipole fit shared by the pointwise baseline, the
two-sample baseline, the filters' seed (:mod:`magfilter.estimators.seed`) and
the channel polarity check (:mod:`magfilter.health`): the fit problem of a
shot, the samples it determines, and one sample's Nelder-Mead then
Levenberg-Marquardt fit (the AFRL report's ``fminsearch`` then ``nlinfit``)
from a grid start, or a run of samples each warm-started from the previous."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from .. import kernel_cache
from ..config import SeedConfig
from ..data import Shot
from ..physics import K_MU0, flux_density_jacobian, flux_kernel
from ..preprocess import integrate_flux
from .common import ls_covariance, nm_then_lm


@dataclass
class FluxProblem:
    """One shot's integrated-field fit problem (:func:`flux_problem`).

    Attributes
    ----------
    flux, sigma : (N, C) arrays
        Integrated field along each coil axis (T) and its noise std (T).
    usable : (N, C) bool array
        Samples the channel analysis keeps.
    position, axis : (C, 3) arrays
        Coil positions (m) and unit axes.
    lo, hi : (3,) arrays
        The grid-search box (m).
    pscale, mscale : float
        Scales of the fit parameters: position (m) and moment (A m^2).
    """

    flux: np.ndarray
    sigma: np.ndarray
    usable: np.ndarray
    position: np.ndarray
    axis: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    pscale: float
    mscale: float


def flux_problem(shot: Shot, ch, b0: np.ndarray | None = None) -> FluxProblem:
    """The integrated-field fit problem of a shot: flux, its noise, usable
    samples, coil geometry and the grid-search box (the coils' bounding box
    shrunk by a tenth of its size on each side)."""
    flux, var = integrate_flux(shot, ch, b0)
    pos = shot.coils.position
    lo, hi = pos.min(axis=0), pos.max(axis=0)
    span = hi - lo
    return FluxProblem(flux, np.sqrt(var), ch.usable(shot.voltage), np.ascontiguousarray(pos),
                    np.ascontiguousarray(shot.coils.axis), lo + 0.1 * span, hi - 0.1 * span, 0.1, 1.0)


def determined_samples(pb: FluxProblem, sc: SeedConfig) -> tuple[np.ndarray, np.ndarray]:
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
    enough = pb.usable.sum(axis=1) >= sc.min_channels
    return enough & (snr > sc.snr) & (strength > sc.min_relative_signal * np.nanmax(strength)), snr


def grown_box(shot: Shot) -> tuple[np.ndarray, np.ndarray]:
    """The coils' bounding box grown by half its size on each side: fitted
    positions outside it are not determined."""
    pos = shot.coils.position
    lo, hi = pos.min(axis=0), pos.max(axis=0)
    return lo - 0.5 * (hi - lo), hi + 0.5 * (hi - lo)


def flux_at(theta: np.ndarray, pb: FluxProblem, out: np.ndarray | None = None) -> np.ndarray:
    """Field along every coil axis for scaled fit parameters ``theta``."""
    out = np.empty(pb.position.shape[0]) if out is None else out
    flux_kernel(theta[:3] * pb.pscale, theta[3:] * pb.mscale, pb.position, pb.axis, out)
    return out


def residual(theta: np.ndarray, pb: FluxProblem, k: int, cols: np.ndarray, out: np.ndarray) -> np.ndarray:
    """Whitened misfit of sample ``k``'s channels ``cols`` (``out``: a (C,) buffer)."""
    flux_at(theta, pb, out)
    return (out[cols] - pb.flux[k, cols]) / pb.sigma[k, cols]


def jacobian(theta: np.ndarray, pb: FluxProblem, k: int, cols: np.ndarray) -> np.ndarray:
    """Jacobian of :func:`residual` with respect to the scaled parameters."""
    p = theta[None, :3] * pb.pscale
    m = theta[None, 3:] * pb.mscale
    j = flux_density_jacobian(p, m, pb.position[cols], pb.axis[cols])[0]
    return j * np.r_[[pb.pscale] * 3, [pb.mscale] * 3][None] / pb.sigma[k, cols][:, None]


GRID_SHAPE = (31, 5, 5)
"""Grid-start candidates along x (the array's length, extended by 0.4 of it
on each side), y and z (inside the grid-search box)."""


def grid_candidates(pb: FluxProblem) -> np.ndarray:
    """The grid start's candidate positions, (775, 3) m."""
    ext = 0.4 * (pb.hi[0] - pb.lo[0])
    gx = np.linspace(pb.lo[0] - ext, pb.hi[0] + ext, GRID_SHAPE[0])
    gy = np.linspace(pb.lo[1], pb.hi[1], GRID_SHAPE[1])
    gz = np.linspace(pb.lo[2], pb.hi[2], GRID_SHAPE[2])
    return np.stack(np.meshgrid(gx, gy, gz, indexing="ij"), -1).reshape(-1, 3)


@njit(cache=True)
def _small_lstsq(a: np.ndarray, b: np.ndarray, rcond: float, q: np.ndarray, r: np.ndarray, qb: np.ndarray
                 ) -> np.ndarray:
    """The least-squares solution of ``a x = b`` for a (C, 3) ``a`` by
    modified Gram-Schmidt with one reorthogonalisation (``q``, ``r``, ``qb``:
    (C, 3), (3, 3), (3,) work arrays); where ``a`` is rank-deficient at
    ``rcond`` (a diagonal of ``r`` at or below ``rcond`` times the largest
    column norm), ``np.linalg.lstsq``'s minimum-norm solution instead.  A
    few times faster than LAPACK's SVD solver on 3 columns."""
    c, n = a.shape
    q[:, :] = a
    r[:, :] = 0.0
    big = 0.0
    for j in range(n):
        d = 0.0
        for k in range(c):
            d += a[k, j] * a[k, j]
        big = max(big, np.sqrt(d))
    for j in range(n):
        for _ in range(2):
            for i in range(j):
                d = 0.0
                for k in range(c):
                    d += q[k, i] * q[k, j]
                r[i, j] += d
                for k in range(c):
                    q[k, j] -= d * q[k, i]
        nrm = 0.0
        for k in range(c):
            nrm += q[k, j] * q[k, j]
        nrm = np.sqrt(nrm)
        if not nrm > rcond * big:
            return np.linalg.lstsq(a, b, rcond)[0]
        r[j, j] = nrm
        for k in range(c):
            q[k, j] /= nrm
    for j in range(n):
        d = 0.0
        for k in range(c):
            d += q[k, j] * b[k]
        qb[j] = d
    x = np.empty(n)
    for j in range(n - 1, -1, -1):
        d = qb[j]
        for i in range(j + 1, n):
            d -= r[j, i] * x[i]
        x[j] = d / r[j, j]
    return x


@njit(cache=True)
def grid_costs(cand: np.ndarray, position: np.ndarray, axis: np.ndarray, flux: np.ndarray,
               w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For each candidate position, the moment solving the weighted linear
    least squares of the field (linear in the moment: its columns are the
    field of unit moments; :func:`_small_lstsq`) and the sum of squares
    left; ``inf`` where the field is not finite (a candidate on a coil).

    Returns
    -------
    cost : (K,) array
    moment : (K, 3) array, A m^2
    """
    n, c = cand.shape[0], position.shape[0]
    cost = np.full(n, np.inf)
    moment = np.zeros((n, 3))
    a = np.empty((c, 3))
    col = np.empty(c)
    unit = np.zeros(3)
    wq, wr, wqb = np.empty((c, 3)), np.empty((3, 3)), np.empty(3)
    bw = flux * w
    rcond = np.finfo(np.float64).eps * max(c, 3)
    for i in range(n):
        ok = True
        for j in range(3):
            unit[:] = 0.0
            unit[j] = 1.0
            flux_kernel(cand[i], unit, position, axis, col)
            for r in range(c):
                a[r, j] = col[r] * w[r]
                ok = ok and np.isfinite(a[r, j])
        if not ok:
            continue
        m = _small_lstsq(a, bw, rcond, wq, wr, wqb)
        total = 0.0
        for r in range(c):
            e = a[r, 0] * m[0] + a[r, 1] * m[1] + a[r, 2] * m[2] - bw[r]
            total += e * e
        cost[i] = total
        moment[i] = m
    return cost, moment


def grid_start(pb: FluxProblem, k: int, cols: np.ndarray) -> np.ndarray | None:
    """Best grid position (:func:`grid_candidates`) with the moment solved by
    weighted linear least squares (:func:`grid_costs`), scaled; None if no
    candidate gives a finite fit."""
    cand = grid_candidates(pb)
    cost, moment = grid_costs(cand, np.ascontiguousarray(pb.position[cols]), np.ascontiguousarray(pb.axis[cols]),
                              np.ascontiguousarray(pb.flux[k, cols]), 1.0 / pb.sigma[k, cols])
    i = int(np.argmin(cost))
    if not np.isfinite(cost[i]):
        return None
    return np.r_[cand[i] / pb.pscale, moment[i] / pb.mscale]


NM_STEP = np.r_[[0.005] * 3, [0.02] * 3]
"""The Nelder-Mead simplex's initial steps (scaled parameters), as
:func:`~magfilter.estimators.common.nm_then_lm` is given them."""


PAIRWISE_BLOCK = 128
"""numpy's pairwise-summation block: a sum of at most this many terms is
one block of eight accumulators (:func:`_np_sum`)."""


@njit(cache=True)
def _np_sum(a: np.ndarray, n: int) -> float:
    """``np.sum(a[:n])`` to the bit for ``n <= PAIRWISE_BLOCK``: numpy's
    pairwise summation, which below that is one block of eight accumulators
    (sequential below eight terms)."""
    if n < 8:
        res = 0.0
        for i in range(n):
            res += a[i]
        return res
    r = a[:8].copy()
    i = 8
    while i < n - n % 8:
        for j in range(8):
            r[j] += a[i + j]
        i += 8
    res = ((r[0] + r[1]) + (r[2] + r[3])) + ((r[4] + r[5]) + (r[6] + r[7]))
    while i < n:
        res += a[i]
        i += 1
    return res


@njit(cache=True)
def _nm_cost(theta: np.ndarray, pscale: float, mscale: float, position: np.ndarray, axis: np.ndarray,
             flux: np.ndarray, sigma: np.ndarray, cols: np.ndarray, buf: np.ndarray, sq: np.ndarray) -> float:
    """Sum of squares of :func:`residual` (one sample's ``flux`` and ``sigma`` rows), as numpy computes it."""
    flux_kernel(theta[:3] * pscale, theta[3:] * mscale, position, axis, buf)
    for i in range(cols.size):
        c = cols[i]
        r = (buf[c] - flux[c]) / sigma[c]
        sq[i] = r * r
    return _np_sum(sq, cols.size)


@njit(cache=True)
def _sort_simplex(sim: np.ndarray, fsim: np.ndarray) -> bool:
    """Sort the vertices by cost, in place (insertion sort); False, leaving
    the order undefined, when two costs tie or one is NaN (numpy's argsort
    may then order them otherwise)."""
    n = fsim.size
    for i in range(n):
        if np.isnan(fsim[i]):
            return False
        for j in range(i):
            if fsim[i] == fsim[j]:
                return False
    for i in range(1, n):
        f = fsim[i]
        row = sim[i].copy()
        j = i - 1
        while j >= 0 and fsim[j] > f:
            fsim[j + 1] = fsim[j]
            sim[j + 1] = sim[j]
            j -= 1
        fsim[j + 1] = f
        sim[j + 1] = row
    return True


@njit(cache=True)
def nelder_mead_kernel(simplex: np.ndarray, maxfev: int, xatol: float, fatol: float, pscale: float, mscale: float,
                       position: np.ndarray, axis: np.ndarray, flux: np.ndarray, sigma: np.ndarray,
                       cols: np.ndarray) -> tuple[np.ndarray, float, bool]:
    """scipy's Nelder-Mead (``scipy.optimize.minimize(method="Nelder-Mead")``
    with ``initial_simplex``, ``xatol``, ``fatol``, ``maxiter = maxfev``, not
    adaptive, no bounds) of :func:`_nm_cost`, compiled: the same steps in the
    same floating-point order, so the same result to the bit.

    Returns the best vertex, its cost, and False where the result may
    differ from scipy's (two vertex costs tied or one was NaN at a sort):
    the caller then runs scipy's."""
    sim = simplex.copy()
    nv, n = sim.shape
    buf = np.empty(position.shape[0])
    sq = np.empty(cols.size)
    fsim = np.full(nv, np.inf)
    calls = 0
    for k in range(nv):
        if calls >= maxfev:
            break
        calls += 1
        fsim[k] = _nm_cost(sim[k], pscale, mscale, position, axis, flux, sigma, cols, buf, sq)
    if not _sort_simplex(sim, fsim):
        return sim[0].copy(), np.inf, False
    iterations = 1
    xbar = np.empty(n)
    while calls < maxfev and iterations < maxfev:
        conv = True
        for j in range(1, nv):
            for i in range(n):
                if not abs(sim[j, i] - sim[0, i]) <= xatol:
                    conv = False
        for j in range(1, nv):
            if not abs(fsim[0] - fsim[j]) <= fatol:
                conv = False
        if conv:
            break
        xbar[:] = sim[0]
        for j in range(1, nv - 1):
            xbar += sim[j]
        xbar /= n
        last = sim[nv - 1]
        calls += 1
        xr = 2.0 * xbar - last
        fxr = _nm_cost(xr, pscale, mscale, position, axis, flux, sigma, cols, buf, sq)
        stop = False
        if fxr < fsim[0]:
            if calls >= maxfev:
                stop = True
            else:
                calls += 1
                xe = 3.0 * xbar - 2.0 * last
                fxe = _nm_cost(xe, pscale, mscale, position, axis, flux, sigma, cols, buf, sq)
                if fxe < fxr:
                    sim[nv - 1] = xe
                    fsim[nv - 1] = fxe
                else:
                    sim[nv - 1] = xr
                    fsim[nv - 1] = fxr
        elif fxr < fsim[nv - 2]:
            sim[nv - 1] = xr
            fsim[nv - 1] = fxr
        else:
            shrink = False
            if fxr < fsim[nv - 1]:
                if calls >= maxfev:
                    stop = True
                else:
                    calls += 1
                    xc = 1.5 * xbar - 0.5 * last
                    fxc = _nm_cost(xc, pscale, mscale, position, axis, flux, sigma, cols, buf, sq)
                    if fxc <= fxr:
                        sim[nv - 1] = xc
                        fsim[nv - 1] = fxc
                    else:
                        shrink = True
            elif calls >= maxfev:
                stop = True
            else:
                calls += 1
                xcc = 0.5 * xbar + 0.5 * last
                fxcc = _nm_cost(xcc, pscale, mscale, position, axis, flux, sigma, cols, buf, sq)
                if fxcc < fsim[nv - 1]:
                    sim[nv - 1] = xcc
                    fsim[nv - 1] = fxcc
                else:
                    shrink = True
            if shrink:
                for j in range(1, nv):
                    sim[j] = sim[0] + 0.5 * (sim[j] - sim[0])
                    if calls >= maxfev:
                        stop = True
                        break
                    calls += 1
                    fsim[j] = _nm_cost(sim[j], pscale, mscale, position, axis, flux, sigma, cols, buf, sq)
        if not stop:
            iterations += 1
        if not _sort_simplex(sim, fsim):
            return sim[0].copy(), np.inf, False
    return sim[0].copy(), fsim[0], True


def nelder_mead(pb: FluxProblem, k: int, cols: np.ndarray, x0: np.ndarray) -> tuple[float, np.ndarray]:
    """Sample ``k``'s Nelder-Mead fit from the scaled ``x0`` as
    :func:`~magfilter.estimators.common.nm_then_lm` makes it (scipy's, with
    ``fminsearch``'s defaults and steps :data:`NM_STEP`), by the compiled
    copy :func:`nelder_mead_kernel`, or scipy's where that cannot promise
    the same result.  Returns the sum of squares and the scaled parameters."""
    x0 = np.asarray(x0, dtype=float)
    n = x0.size
    simplex = np.vstack([x0, x0 + np.diag(NM_STEP)])
    same = cols.size <= PAIRWISE_BLOCK
    if same:
        x, cost, same = nelder_mead_kernel(simplex, 200 * n, 1e-4, 1e-4, float(pb.pscale), float(pb.mscale),
                                           pb.position, pb.axis, np.ascontiguousarray(pb.flux[k]),
                                           np.ascontiguousarray(pb.sigma[k]),
                                           np.ascontiguousarray(cols, dtype=np.int64))
    if same:
        return float(cost), x
    from scipy.optimize import minimize

    buf = np.empty(pb.position.shape[0])
    nm = minimize(lambda th: float(np.sum(residual(th, pb, k, cols, buf) ** 2)), x0, method="Nelder-Mead",
                  options={"initial_simplex": simplex, "xatol": 1e-4, "fatol": 1e-4, "maxiter": 200 * n,
                           "maxfev": 200 * n})
    return float(nm.fun), nm.x


def fit_one(pb: FluxProblem, k: int, x0: np.ndarray, lm_only: bool = False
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

        fit = least_squares(lambda th: residual(th, pb, k, cols, buf), x0, jac=lambda th: jacobian(th, pb, k, cols),
                            method="lm", xtol=1e-12, ftol=1e-12)
        cost, x, which = float(2 * fit.cost), fit.x, 2
    else:
        # the report's fit, its Nelder-Mead compiled (:func:`nelder_mead`): the same result to the bit
        cost, x, which = nm_then_lm(lambda th: residual(th, pb, k, cols, buf), lambda th: jacobian(th, pb, k, cols),
                                    x0, NM_STEP, lambda th: nelder_mead(pb, k, cols, th))
    scale = np.r_[[pb.pscale] * 3, [pb.mscale] * 3]
    return x, ls_covariance(jacobian(x, pb, k, cols), cost, 6) * np.outer(scale, scale), cost, which


def fit_run(index: np.ndarray, pb: FluxProblem, starts: np.ndarray | None = None, lm_only: bool = False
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
            x0 = grid_start(pb, k, np.flatnonzero(pb.usable[k])) if prev is None else prev
            xi, ci, fi, wi = fit_one(pb, k, x0, lm_only and prev is not None)
            dof = max(int(pb.usable[k].sum()) - 6, 1)
            if prev is not None and fi > 25.0 * dof:
                # lost track: restart from the grid and keep the better
                xg, cg, fg, wg = fit_one(pb, k, grid_start(pb, k, np.flatnonzero(pb.usable[k])))
                if fg < fi:
                    xi, ci, fi, wi = xg, cg, fg, wg
            x[i], cov[i], cost[i], which[i] = xi * unit, ci, fi, wi
            prev = xi
    return x, cov, cost, which


@njit(cache=True, error_model="numpy")
def _whitened_fit(theta: np.ndarray, position: np.ndarray, axis: np.ndarray, flux: np.ndarray, sigma: np.ndarray,
                  pscale: float, mscale: float, res: np.ndarray, jac: np.ndarray) -> float:
    """Whitened residuals (into ``res``) and their Jacobian with respect to the
    scaled parameters (into ``jac``) of one sample's channels; the sum of
    squares.  ``f = K (3 (a.d)(m.d) / r^2 - a.m) / r^3`` with ``d`` the coil's
    offset from the dipole: ``df/dm = K (3 (a.d) d / r^2 - a) / r^3`` and
    ``df/dp = -df/dd``."""
    px, py, pz = theta[0] * pscale, theta[1] * pscale, theta[2] * pscale
    mx, my, mz = theta[3] * mscale, theta[4] * mscale, theta[5] * mscale
    total = 0.0
    for k in range(position.shape[0]):
        dx, dy, dz = position[k, 0] - px, position[k, 1] - py, position[k, 2] - pz
        ax, ay, az = axis[k, 0], axis[k, 1], axis[k, 2]
        s = dx * dx + dy * dy + dz * dz
        ir3 = 1.0 / (s * np.sqrt(s))
        ir5 = ir3 / s
        a_d = ax * dx + ay * dy + az * dz
        m_d = mx * dx + my * dy + mz * dz
        a_m = ax * mx + ay * my + az * mz
        w = 1.0 / sigma[k]
        res[k] = (K_MU0 * (3.0 * a_d * m_d * ir5 - a_m * ir3) - flux[k]) * w
        c1 = 3.0 * ir5
        c2 = -15.0 * a_d * m_d * ir5 / s + 3.0 * a_m * ir5
        # d f / d p = -(c1 (a m.d + m a.d) + c2 d) K
        jac[k, 0] = -K_MU0 * (c1 * (ax * m_d + mx * a_d) + c2 * dx) * pscale * w
        jac[k, 1] = -K_MU0 * (c1 * (ay * m_d + my * a_d) + c2 * dy) * pscale * w
        jac[k, 2] = -K_MU0 * (c1 * (az * m_d + mz * a_d) + c2 * dz) * pscale * w
        jac[k, 3] = K_MU0 * (3.0 * a_d * dx * ir5 - ax * ir3) * mscale * w
        jac[k, 4] = K_MU0 * (3.0 * a_d * dy * ir5 - ay * ir3) * mscale * w
        jac[k, 5] = K_MU0 * (3.0 * a_d * dz * ir5 - az * ir3) * mscale * w
        total += res[k] * res[k]
    return total


@njit(cache=True, error_model="numpy")
def lm_kernel(theta0: np.ndarray, position: np.ndarray, axis: np.ndarray, flux: np.ndarray, sigma: np.ndarray,
              pscale: float, mscale: float, max_iter: int, jac: np.ndarray) -> tuple[np.ndarray, float, int]:
    """Compiled Levenberg-Marquardt fit of one sample (Marquardt's scaling of
    the normal equations by their diagonal), from the scaled ``theta0``:
    the scaled parameters, their sum of squares (whitened) and the
    iterations taken (-1: no finite fit).  ``jac`` receives the Jacobian at
    the result.  Stops when a step lowers the sum of squares by less than
    1e-12 of it (or it is below 1e-300), or after ``max_iter`` iterations."""
    c = position.shape[0]
    res = np.empty(c)
    theta = theta0.copy()
    cost = _whitened_fit(theta, position, axis, flux, sigma, pscale, mscale, res, jac)
    if not np.isfinite(cost):
        return theta, cost, -1
    trial = np.empty(6)
    rt = np.empty(c)
    jt = np.empty((c, 6))
    lam = 1e-3
    it = 0
    while it < max_iter:
        it += 1
        h = jac.T @ jac
        g = jac.T @ res
        improved = False
        for _ in range(30):
            a = h.copy()
            for i in range(6):
                a[i, i] += lam * max(h[i, i], 1e-300)
            step = np.linalg.solve(a, -g)
            trial[:] = theta + step
            ct = _whitened_fit(trial, position, axis, flux, sigma, pscale, mscale, rt, jt)
            if np.isfinite(ct) and ct <= cost:
                improved = True
                break
            lam *= 10.0
        if not improved:
            break
        drop = cost - ct
        theta[:] = trial
        res[:] = rt
        jac[:, :] = jt
        cost = ct
        lam = max(lam * 0.1, 1e-12)
        if drop <= 1e-12 * cost or cost < 1e-300:
            break
    return theta, cost, it


def fit_lm(pb: FluxProblem, k: int, x0: np.ndarray, max_iter: int = 100
           ) -> tuple[np.ndarray, np.ndarray, float, bool]:
    """Sample ``k``'s fit by the compiled Levenberg-Marquardt (:func:`lm_kernel`)
    from the scaled ``x0``: scaled parameters, their (6, 6) covariance in SI
    (:func:`~magfilter.estimators.common.ls_covariance`), the sum of squares
    (whitened) and whether the fit is finite (False: the caller falls back
    to :func:`fit_one`)."""
    cols = np.flatnonzero(pb.usable[k])
    jac = np.empty((cols.size, 6))
    try:
        x, cost, it = lm_kernel(np.asarray(x0, float), np.ascontiguousarray(pb.position[cols]),
                                np.ascontiguousarray(pb.axis[cols]), np.ascontiguousarray(pb.flux[k, cols]),
                                np.ascontiguousarray(pb.sigma[k, cols]), float(pb.pscale), float(pb.mscale),
                                int(max_iter), jac)
    except (np.linalg.LinAlgError, ZeroDivisionError, ValueError):     # a singular step: no fit
        return np.asarray(x0, float), np.full((6, 6), np.nan), np.inf, False
    ok = it >= 0 and bool(np.isfinite(cost)) and bool(np.all(np.isfinite(x))) and bool(np.all(np.isfinite(jac)))
    if not ok:
        return x, np.full((6, 6), np.nan), float(cost), False
    scale = np.r_[[pb.pscale] * 3, [pb.mscale] * 3]
    return x, ls_covariance(jac, cost, 6) * np.outer(scale, scale), float(cost), True


kernel_cache.refresh(__name__)   # numba keys this module's cache on its own source only: drop it where its callees changed
