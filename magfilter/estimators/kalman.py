"""The causal filter over a record on the raw coil voltages: the iterated EKF and UKF updates (sigma points,
outlier gate, Gauss-Newton steps in the prior's square-root coordinates), the compiled loop over the samples
(:func:`run_filter`; filterpy's class as the reference path), the measurement model of a shot
(:func:`source_model`), the measurement Jacobians along a track, and the offsets' consider term
(:func:`consider_path`, and its compiled kernels the running step calls).

Built on :mod:`magfilter.estimators.filter_kernels`; used by the batch start and the whole-trajectory
smoother (:mod:`magfilter.estimators.trajectory`) and by the ``ukf`` estimator and its running
:class:`~magfilter.estimators.ukf.Tracker` (:mod:`magfilter.estimators.ukf`).
"""

from __future__ import annotations

import math
from collections import namedtuple

import numpy as np
from numba import njit

from .. import kernel_cache
from ..config import Config
from ..data import Shot
from ..measurement import Observations
from ..models import dynamics_kernel, process_noise, state_scale, transition
from ..physics import Measurement, disc_order, measurement_params
from ..preprocess import analyse_channels
from .filter_kernels import (
    DIPOLE,
    ITERATE_INFO,
    JIT,
    LEVERAGE_TOL,
    NO_SOURCE,
    SOURCE,
    STEP_TOL,
    FilterRun,
    Source,
    chol_repair,
    cholesky,
    forward,
    forward_rows,
    kernel_source,
    measure,
    measure_states,
)


def merwe_weights(n: int, alpha: float, beta: float, kappa: float) -> tuple[np.ndarray, np.ndarray, float]:
    """Van der Merwe scaled sigma-point weights (filterpy's ``MerweScaledSigmaPoints``).

    Returns
    -------
    wm, wc : (2n+1,) arrays
    c : float
        ``n + lambda``, the squared spread.
    """
    lam = alpha ** 2 * (n + kappa) - n
    c = n + lam
    wm = np.full(2 * n + 1, 0.5 / c)
    wc = wm.copy()
    wm[0] = lam / c
    wc[0] = lam / c + (1.0 - alpha ** 2 + beta)
    return wm, wc, c


# --------------------------------------------------------------------------
# compiled kernels: one sample's steps (predict, sigma points, the two
# measurement updates) and the loop over samples that chains them


UPDATES = {"iekf": 0, "ukf": 1}
"""``[ukf] update`` -> kernel code: Gauss-Newton iterated EKF, or the plain UKF."""


Outputs = namedtuple("Outputs", "x p x_prior p_prior nis n_used loglik rejected iterations repairs")
"""What the compiled filter writes, per sample (scaled state): posterior and
prior means and covariances, NIS, channels used, log-likelihood, gated
channels (N, C), measurement evaluations of the iterated update, and the
count of covariance repairs (1,)."""


Work = namedtuple("Work", "lo um mm h jac at r rw use si xi u u_prev b g sig sig_si hz hu zw xw ls jt")
"""Scratch arrays of one sample's update, allocated once per filter pass."""


@njit(cache=True)
def _work(nc: int) -> Work:
    n, nsig = 12, 25
    return Work(np.empty((n, n)), np.empty((n, n)), np.empty((n, n)), np.empty(nc), np.empty((nc, n)),
                np.empty((n, nc)), np.empty(nc), np.empty(nc), np.empty(nc, np.int64), np.empty(n), np.empty(n),
                np.empty(n), np.zeros(n), np.empty(n), np.empty(n), np.empty((nsig, n)), np.empty((nsig, n)),
                np.empty((nsig, nc)), np.empty((nsig, nc)), np.empty((nsig, nc)), np.empty((nsig, n)),
                np.empty((nc, nc)), np.empty((n, nc)))


def new_outputs(n: int, c: int) -> Outputs:
    """Outputs for ``n`` samples and ``c`` channels."""
    return Outputs(np.zeros((n, 12)), np.zeros((n, 12, 12)), np.zeros((n, 12)), np.zeros((n, 12, 12)),
                   np.full(n, np.nan), np.zeros(n, np.int64), np.full(n, np.nan), np.zeros((n, c), bool),
                   np.zeros(n, np.int64), np.zeros(1, np.int64))


@njit(**JIT)
def _predict(x: np.ndarray, p: np.ndarray, f: np.ndarray, q: np.ndarray, xo: np.ndarray, po: np.ndarray,
             tmp: np.ndarray) -> None:
    """``xo = F x``, ``po = F P F^T + Q`` (lower triangle mirrored), skipping
    the zeros of F (two entries a row at most; each row scanned for them in
    place, so that the call allocates nothing)."""
    n = x.shape[0]
    for i in range(n):
        s = 0.0
        for k in range(n):
            if f[i, k] != 0.0:
                s += f[i, k] * x[k]
        xo[i] = s
        for j in range(n):
            tmp[i, j] = 0.0
        for k in range(n):
            fik = f[i, k]
            if fik != 0.0:
                for j in range(n):
                    tmp[i, j] += fik * p[k, j]
    for j in range(n):
        for i in range(j, n):
            po[i, j] = q[i, j]
        for k in range(n):
            fjk = f[j, k]
            if fjk != 0.0:
                for i in range(j, n):
                    po[i, j] += tmp[i, k] * fjk
        for i in range(j + 1, n):
            po[j, i] = po[i, j]


@njit(**JIT)
def _sigma_points(x: np.ndarray, lo: np.ndarray, sq: float, sig: np.ndarray) -> None:
    """Van der Merwe sigma points as rows, as filterpy: ``x``, ``x + sq L[:, i]``,
    ``x - sq L[:, i]``."""
    n = x.shape[0]
    for j in range(n):
        sig[0, j] = x[j]
    for i in range(n):
        for j in range(n):
            sig[1 + i, j] = x[j] + sq * lo[j, i]
            sig[1 + n + i, j] = x[j] - sq * lo[j, i]


@njit(**JIT)
def ukf_update(model, params, src, zk, maskk, x, p, scale, model_error, gate, wm, wc, spread, xo, po, rej, ws):
    """The plain UKF update of one sample (module docstring): writes the
    posterior into ``xo, po`` and the gated channels into ``rej``; returns
    ``(nis, channels used, log-likelihood, repairs)``."""
    n_s = x.shape[0]
    nsig = 2 * n_s + 1
    nc = zk.shape[0]
    lo, sig, sig_si, hz, hu, zw, xw, zp, ls, use, y = (
        ws.lo, ws.sig, ws.sig_si, ws.hz, ws.hu, ws.zw, ws.xw, ws.r, ws.ls, ws.use, ws.rw)
    for i in range(n_s):
        xo[i] = x[i]
        for j in range(n_s):
            po[i, j] = p[i, j]
    repairs = chol_repair(po, lo)
    _sigma_points(x, lo, math.sqrt(spread), sig)
    for i in range(nsig):
        for j in range(n_s):
            sig_si[i, j] = sig[i, j] * scale[j]
            xw[i, j] = wc[i] * (sig[i, j] - x[j])
    measure_states(model, sig_si, params, src, hz)
    m = 0
    for c in range(nc):
        if maskk[c]:
            use[m] = c
            m += 1
    accepted = False
    s_mat = np.empty((0, 0))
    while m > 0:
        hm = hu[:, :m]
        for i in range(nsig):
            for a in range(m):
                hm[i, a] = hz[i, use[a]]
        for a in range(m):
            zp[a] = 0.0
        for i in range(nsig):
            for a in range(m):
                zp[a] += wm[i] * hm[i, a]
        for i in range(nsig):
            for a in range(m):
                hm[i, a] -= zp[a]
                zw[i, a] = wc[i] * hm[i, a]
        s_mat = np.ascontiguousarray(zw[:, :m]).T @ np.ascontiguousarray(hm)
        worst = -1
        worst_v = gate
        for a in range(m):
            s_mat[a, a] += 1.0 + (model_error * zp[a]) ** 2
            y[a] = zk[use[a]] - zp[a]
            v = abs(y[a]) / math.sqrt(s_mat[a, a])
            if v > worst_v:
                worst_v = v
                worst = a
        if worst >= 0:
            # per-channel gate on the normalised innovation: drop the worst, redo
            rej[use[worst]] = True
            for a in range(worst, m - 1):
                use[a] = use[a + 1]
            m -= 1
            continue
        accepted = True
        break
    if not accepted or not cholesky(s_mat, ls):
        return np.nan, m, np.nan, repairs + (1 if accepted else 0)
    # with S = L L^T and B = L^-1 Pxz^T:  K y = B^T (L^-1 y),  K S K^T = B^T B
    bt = np.ascontiguousarray(hu[:, :m]).T @ xw
    for i in range(m):
        for kk in range(i):
            f = ls[i, kk]
            for r in range(n_s):
                bt[i, r] -= f * bt[kk, r]
        f = 1.0 / ls[i, i]
        for r in range(n_s):
            bt[i, r] *= f
    w = np.empty(m)
    forward(ls, y[:m], w)
    val = 0.0
    logdet = 0.0
    for i in range(m):
        val += w[i] * w[i]
        logdet += 2.0 * math.log(ls[i, i])
    xn = x + bt.T @ w
    pn = po - bt.T @ bt
    for i in range(n_s):
        xo[i] = xn[i]
        for j in range(n_s):
            po[i, j] = 0.5 * (pn[i, j] + pn[j, i])
    return val, m, -0.5 * (val + logdet + m * math.log(2.0 * math.pi)), repairs


@njit(**JIT)
def whitened_hl(jac: np.ndarray, lo: np.ndarray, use: np.ndarray, rw: np.ndarray, m: int, at: np.ndarray,
                jt: np.ndarray) -> None:
    """``at[:, q] = rw_q (H L)_{use_q}``: the whitened Jacobian rows of the
    used channels times the prior's Cholesky factor, transposed (12, m);
    ``jt`` (12, C) is scratch (the used rows gathered, so that the inner
    loops run over contiguous memory)."""
    n = lo.shape[0]
    for q in range(m):
        c = use[q]
        for i in range(n):
            jt[i, q] = rw[q] * jac[c, i]
    for j in range(n):
        for q in range(m):
            at[j, q] = 0.0
    for i in range(n):
        for j in range(i + 1):
            lij = lo[i, j]
            for q in range(m):
                at[j, q] += lij * jt[i, q]


@njit(**JIT)
def normal_equations(at: np.ndarray, r: np.ndarray, m: int, mm: np.ndarray, b: np.ndarray) -> None:
    """``M = I + A^T A`` into ``mm`` (12, 12) and ``b = A^T r`` into ``b``
    (12,), from the first ``m`` columns of ``at`` (``A^T``, 12 x C) and
    ``r``: the Gauss-Newton normal equations of the iterated update, and
    the conditional gate's Woodbury form."""
    n = 12
    for i in range(n):
        s = 0.0
        for q in range(m):
            s += at[i, q] * r[q]
        b[i] = s
        for j in range(i + 1):
            s = 1.0 if i == j else 0.0
            for q in range(m):
                s += at[i, q] * at[j, q]
            mm[i, j] = s
            mm[j, i] = s


@njit(**JIT)
def gate_outliers(at, use, rw, zk, h, u, m, gate, rej, ws):
    """The conditional gate: channels ``use[:m]`` (``at`` their columns of
    ``A = R^-1/2 H L``, ``rw`` their ``R^-1/2``) whose innovation,
    predicted from the other channels of the sample, lies more than ``gate``
    of its deviation away are left out (``rej``), the worst first, one at a
    time, until none is; returns the channels kept (compacted in ``use``,
    ``rw``, ``at``) and whether ``ws.mm``, ``ws.um``, ``ws.b`` and ``ws.g``
    hold ``M``, its Cholesky factor, ``A^T e`` and ``U^-1 A^T e`` of those
    channels (the update's first Gauss-Newton step then reuses them).

    With ``S = I + A A^T`` (whitened) and ``e`` the innovation, the
    leave-one-out residual of channel ``q`` is ``(S^-1 e)_q / (S^-1)_qq``,
    with variance ``1 / (S^-1)_qq``; by Woodbury ``S^-1 = I - A M^-1 A^T``,
    ``M = I + A^T A = U U^T``, so its standardised value is ``(e_q - w_q .
    U^-1 A^T e) / sqrt(1 - |w_q|^2)``, ``w_q = U^-1 a_q``.  The
    per-channel gate on ``S_qq`` alone passes a one-sample spike of 50
    deviations on a coil near the projectile, whose marginal innovation
    spread is tens of deviations (the position's uncertainty times the
    field's steep gradient), although the sample's other channels pin it to
    a few (:class:`~.ukf.Tracker`: spikes are not decidable causally); a channel
    of leverage ``|w_q|^2`` near one (no other channel predicts it) is not
    tested.
    """
    n = 12
    mm, um, b, g = ws.mm, ws.um, ws.b, ws.g
    w, lev, proj = ws.jt, ws.hz[0], ws.hz[1]
    e = ws.r
    fresh = False
    moved = False
    for j in range(n):
        moved = moved or u[j] != 0.0
    while m > 1:
        # e_q = rw_q (z - h)_q + (A u)_q, summed over the state in order, all channels at once
        # (A u = 0 from the prior mean, u = 0: adding its zeros leaves e as it is, so they are not)
        for q in range(m):
            c = use[q]
            e[q] = rw[q] * (zk[c] - h[c])
        if moved:
            for j in range(n):
                uj = u[j]
                for q in range(m):
                    e[q] += at[j, q] * uj
        normal_equations(at, e, m, mm, b)
        if not cholesky(mm, um):
            break
        forward(um, b, g)
        # every channel's t_q^2 <= e' S^-1 e = |e|^2 - |g|^2 (Cauchy-Schwarz in S^-1's inner
        # product): a sample whose whole NIS is inside the gate has no channel beyond it, and
        # the per-channel solves are spared (most samples)
        nis = 0.0
        for q in range(m):
            nis += e[q] * e[q]
        for i in range(n):
            nis -= g[i] * g[i]
        if nis <= 0.999999 * gate * gate:
            fresh = True
            break
        # w_q = U^-1 a_q of every channel at once (W = U^-1 A^T, row by row: each entry the
        # forward substitution of forward, over contiguous channels), then |w_q|^2 and w_q . g
        for i in range(n):
            for q in range(m):
                w[i, q] = at[i, q]
        forward_rows(um, w, m)
        for q in range(m):
            lev[q] = 0.0
            proj[q] = 0.0
        for i in range(n):
            gi = g[i]
            for q in range(m):
                lev[q] += w[i, q] * w[i, q]
                proj[q] += w[i, q] * gi
        worst = -1
        top = gate
        for q in range(m):
            d = 1.0 - lev[q]
            if d < LEVERAGE_TOL:
                continue
            t = abs(e[q] - proj[q]) / math.sqrt(d)
            if t > top:
                top = t
                worst = q
        if worst < 0:
            fresh = True
            break
        rej[use[worst]] = True
        for q in range(worst, m - 1):
            use[q] = use[q + 1]
            rw[q] = rw[q + 1]
            for j in range(n):
                at[j, q] = at[j, q + 1]
        m -= 1
    return m, fresh


@njit(**JIT)
def iekf_update(model, params, src, zk, maskk, xp, pp, scale, model_error, gate, n_iter, x_start, xo, po, rej, ws,
                loo=False):
    """Gauss-Newton iterated EKF update of one sample (module docstring).

    In the prior's square-root coordinates ``x = xp + L u`` (``P- = L L^T``)
    the posterior mode minimises ``|u|^2 + |R^-1/2 (z - h(xp + L u))|^2``;
    each Gauss-Newton step, with ``A = R^-1/2 H L`` at the current iterate
    and ``r = R^-1/2 (z - h) + A u``, is ``u <- M^-1 A^T r``,
    ``M = I + A^T A``; a step that raises the cost is halved (up to three
    times).  The posterior covariance is ``L M^-1 L^T`` from the last
    linearisation, formed as ``B^T B`` with ``B = U^-1 L^T`` (``M = U U^T``):
    symmetric positive definite by construction, and equal to the Joseph
    form ``(I - K H) P- (I - K H)^T + K R K^T`` with ``K = P- H^T S^-1``.
    The gate and the NIS use the first linearisation (at ``x_start``, the
    prior mean in the filter): ``S = R^1/2 (I + A A^T) R^1/2``, so
    ``y^T S^-1 y = |r|^2 - |U^-1 A^T r|^2`` and ``log det S = log det M +
    sum log R_c``.  ``R_c = 1 + (model_error h_c)^2`` at ``x_start``
    (whitened units).  ``ws`` is the :data:`Work` space.  Returns ``(nis, channels used, log-likelihood,
    measurement evaluations, repairs)``.
    """
    n = 12
    nc = zk.shape[0]
    lo, um, mm, h, jac, at, r, rw, use, si, xi, u, u_prev, b, g = (
        ws.lo, ws.um, ws.mm, ws.h, ws.jac, ws.at, ws.r, ws.rw, ws.use, ws.si, ws.xi, ws.u, ws.u_prev, ws.b, ws.g)
    for i in range(n):
        for j in range(n):
            po[i, j] = pp[i, j]
    repairs = chol_repair(po, lo)
    moved = False
    for j in range(n):
        xi[j] = x_start[j]
        g[j] = xi[j] - xp[j]
        moved = moved or g[j] != 0.0
    if moved:
        forward(lo, g, u)
    else:                               # from the prior mean (the filter): u = 0, no solve
        for j in range(n):
            u[j] = 0.0
    measure(model, xi, scale, params, src, si, h, jac)
    evals = 1
    # gate, on the linearisation about the start point: y_c = z_c - h_c + (H L u)_c,
    # S_cc = |(H L)_c|^2 + R_c
    m = np.int64(0)   # int64, not a literal: the kernels it is passed to compile once
    for c in range(nc):
        if maskk[c]:
            use[m] = c
            rw[m] = 1.0
            m += 1
    whitened_hl(jac, lo, use, rw, m, at, ws.jt)
    # y and S_cc of all channels at once (r, b as scratch), summed over the state in order
    yv, sv = r, ws.ls[0]
    for q in range(m):
        c = use[q]
        yv[q] = zk[c] - h[c]
        sv[q] = 1.0 + (model_error * h[c]) ** 2
    for j in range(n):
        uj = u[j]
        if moved:
            for q in range(m):
                a = at[j, q]
                yv[q] += a * uj
                sv[q] += a * a
        else:                           # u = 0 (from the prior mean): A u adds zeros to y
            for q in range(m):
                a = at[j, q]
                sv[q] += a * a
    kept = np.int64(0)
    for q in range(m):
        c = use[q]
        rc = 1.0 + (model_error * h[c]) ** 2
        y = yv[q]
        s_cc = sv[q]
        if abs(y) > gate * math.sqrt(s_cc):
            rej[c] = True
            continue
        f = 1.0 / math.sqrt(rc)
        use[kept] = c
        rw[kept] = f
        if f != 1.0 or kept != q:       # (a column kept in place unscaled: nothing to write)
            for j in range(n):
                at[j, kept] = f * at[j, q]
        kept += 1
    m = kept
    fresh = False
    if loo:
        m, fresh = gate_outliers(at, use, rw, zk, h, u, m, gate, rej, ws)
    if m == 0:
        for j in range(n):
            xo[j] = xp[j]
        return np.nan, 0, np.nan, evals, repairs
    nis = np.nan
    loglik = np.nan
    cost_prev = np.inf
    halvings = 0
    it = 0
    while True:
        # A = R^-1/2 H L (stored transposed), r = R^-1/2 (z - h) + A u, cost |u|^2 + |R^-1/2 (z - h)|^2
        if it > 0:
            whitened_hl(jac, lo, use, rw, m, at, ws.jt)
        cost = 0.0
        for j in range(n):
            cost += u[j] * u[j]
        for q in range(m):
            e = rw[q] * (zk[use[q]] - h[use[q]])
            cost += e * e
            r[q] = e
        if it > 0 or moved:             # (the first step from the prior mean: u = 0, A u adds zeros)
            for j in range(n):
                uj = u[j]
                for q in range(m):
                    r[q] += at[j, q] * uj
        if it > 0 and cost > cost_prev and halvings < 3:
            halvings += 1
            for j in range(n):
                u[j] = 0.5 * (u[j] + u_prev[j])
            for i in range(n):
                s = xp[i]
                for j in range(i + 1):
                    s += lo[i, j] * u[j]
                xi[i] = s
            measure(model, xi, scale, params, src, si, h, jac)
            evals += 1
            continue
        # M = I + A^T A, b = A^T r, u_new = M^-1 b (on the first step the conditional gate's
        # last factorisation where it was of these channels at this point: the same sums)
        if not (it == 0 and fresh):
            normal_equations(at, r, m, mm, b)
            cholesky(mm, um)
            forward(um, b, g)           # g = U^-1 A^T r
        if it == 0:
            info = -float(n)
            for i in range(n):
                info += mm[i, i]
            if info < ITERATE_INFO:
                n_iter = 1              # weak data: the prior's linearisation is the update
            rr = 0.0
            gg = 0.0
            logdet = 0.0
            for q in range(m):
                rr += r[q] * r[q]
                if rw[q] != 1.0:        # log 1 = 0: no model error, no call
                    logdet -= 2.0 * math.log(rw[q])
            for j in range(n):
                gg += g[j] * g[j]
                logdet += 2.0 * math.log(um[j, j])
            nis = rr - gg
            loglik = -0.5 * (nis + logdet + m * math.log(2.0 * math.pi))
        # back substitution U^T u = g; the step's length in posterior deviations, |U^T (u - u_prev)|^2
        for j in range(n):
            u_prev[j] = u[j]
        for i in range(n - 1, -1, -1):
            s = g[i]
            for k in range(i + 1, n):
                s -= um[k, i] * u[k]
            u[i] = s / um[i, i]
        step = 0.0
        for i in range(n):
            s = 0.0
            for k in range(i, n):
                s += um[k, i] * (u[k] - u_prev[k])
            step += s * s
        for i in range(n):
            s = xp[i]
            for j in range(i + 1):
                s += lo[i, j] * u[j]
            xi[i] = s
        it += 1
        cost_prev = cost
        halvings = 0
        if it >= n_iter or step < STEP_TOL:
            break
        measure(model, xi, scale, params, src, si, h, jac)
        evals += 1
    # posterior: x = xp + L u, P = B^T B with U B = L^T (from the last M); B solved
    # row by row for all columns at once, P summed as rank-one rows of B (each
    # entry the same sums, in the same order, as a column-by-column solve)
    for j in range(n):
        xo[j] = xi[j]
    for i in range(n):
        for col in range(n):
            mm[i, col] = lo[col, i]     # row i of L^T
    forward_rows(um, mm, np.int64(n))  # mm = B (n as int64, as forward_rows' other callers pass)
    for i in range(n):
        for j in range(n):
            po[i, j] = 0.0
    for k in range(n):
        for i in range(n):
            bki = mm[k, i]
            for j in range(i + 1):
                po[i, j] += bki * mm[k, j]
    for i in range(n):
        for j in range(i):
            po[j, i] = po[i, j]
    return nis, m, loglik, evals, repairs


@njit(**JIT)
def _jacobians(model: int, params: np.ndarray, src: Source, states: np.ndarray, h: np.ndarray, jac: np.ndarray,
               jp: np.ndarray) -> None:
    """The iterated update's measurement and Jacobian (:func:`measure`) at
    many SI states (N, 12): ``h`` (N, C), ``dh/dx`` (N, C, 12) and, for the
    ``SOURCE`` model of a multipole, ``dh/dc_l`` into ``jp`` (N, C, P) (else
    untouched)."""
    one = np.ones(12)
    si = np.empty(12)
    want = model == SOURCE and jp.shape[0] == states.shape[0]
    for i in range(states.shape[0]):
        measure(model, states[i], one, params, src, si, h[i], jac[i])
        if want:
            for c in range(jp.shape[1]):
                for q in range(jp.shape[2]):
                    jp[i, c, q] = src.jp[0, c, q]


@njit(**JIT)
def _run(model, params, src, x0, p0, dts, z, zmask, q_accel, q_dipole, scale, model_error, gate, update, n_iter,
         wm, wc, spread, x_lin, k_start, out, loo=False):
    """The whole filter over N samples (scaled state): predict (F, Q of
    :func:`magfilter.models.dynamics_kernel`) and update, sample by sample.

    model, params, src : measurement model, its (P, C) parameters and its
        :data:`Source` (:func:`measure`)
    x0, p0 : scaled prior mean and covariance at sample 0 (before its update)
    dts : (N,) step before each sample (dts[0] unused)
    z : (N, C) whitened measurements; zmask : (N, C) bool, usable
    update : :data:`UPDATES` code; n_iter : Gauss-Newton steps of the iterated update
    wm, wc, spread : sigma-point weights of the UKF update
    x_lin : (N, 12) start points of the iterated update (an iterated
        smoother's previous pass; a NaN row means the prior mean), or (0, 12)
    k_start : first sample to process (a streaming step: 1, with sample 0
        holding the previous posterior)
    out : :class:`Outputs` of N samples
    loo : the conditional gate of the iterated update (:func:`gate_outliers`)
    """
    nsamp = z.shape[0]
    fm = np.empty((12, 12))
    qm = np.empty((12, 12))
    tmp = np.empty((12, 12))
    relin = x_lin.shape[0] == nsamp
    ws = _work(z.shape[1])
    for k in range(k_start, nsamp):
        if k == 0:
            for i in range(12):
                out.x_prior[0, i] = x0[i]
                for j in range(12):
                    out.p_prior[0, i, j] = 0.5 * (p0[i, j] + p0[j, i])
        else:
            dynamics_kernel(dts[k], q_accel, q_dipole, scale, scale, fm, qm)
            _predict(out.x[k - 1], out.p[k - 1], fm, qm, out.x_prior[k], out.p_prior[k], tmp)
        if update == 1:
            nis, m, ll, rep = ukf_update(model, params, src, z[k], zmask[k], out.x_prior[k], out.p_prior[k], scale,
                                         model_error, gate, wm, wc, spread, out.x[k], out.p[k], out.rejected[k],
                                         ws)
            ev = 1
        else:
            start = x_lin[k] if relin and np.isfinite(x_lin[k, 0]) else out.x_prior[k]
            nis, m, ll, ev, rep = iekf_update(model, params, src, z[k], zmask[k], out.x_prior[k], out.p_prior[k],
                                              scale, model_error, gate, n_iter, start, out.x[k], out.p[k],
                                              out.rejected[k], ws, loo)
        out.nis[k] = nis
        out.n_used[k] = m
        out.loglik[k] = ll
        out.iterations[k] = ev
        out.repairs[0] += rep


def source_model(shot: Shot, cfg: Config, positions: np.ndarray | None = None,
                 velocity: np.ndarray | None = None) -> tuple[Measurement | None, dict]:
    """The measurement model the filter uses, and what was chosen (track attrs).

    ``[model] source``: ``dipole``, ``cylinder`` (the shot's
    ``magnet_length`` and ``magnet_diameter``), ``multipole`` (the fixed
    coefficients ``[model] shape = [c_2, c_3, ...]``, e.g. the graph's
    estimates: the filter does not estimate them; without them, all zero:
    the dipole), or ``auto``: the cylinder
    when the shot gives the magnet's size, else the multipole when
    ``[model] shape`` is given, else the dipole.  Coils are disc-averaged
    whenever the shot gives ``/coils/radius``, the quadrature order from its
    measured error (:func:`magfilter.physics.disc_order`, 1e-7) at the
    closest approach: of ``positions`` (M, 3), or of the straight line from
    ``positions`` (3,) along ``velocity`` (the seed), at least two radii.

    Returns
    -------
    source : Measurement or None
        None: the point dipole over point coils (the fast path).
    info : dict
        ``source_model``, ``auto_source_model`` and, for disc coils,
        ``auto_disc_order`` and ``auto_disc_order_error``.
    """
    from ..data import MagfilterError

    asked = cfg.model.source
    shape = cfg.model.shape
    if not (isinstance(shape, (list, tuple)) and len(shape) <= 4 and all(isinstance(v, (int, float)) for v in shape)):
        raise MagfilterError("config", "model.shape", "must be a list of at most 4 numbers (c_2 .. c_5)")
    name, why = asked, "[model] source"
    if asked == "auto":
        if shot.magnet is not None:
            name, why = "cylinder", "the shot's magnet_length and magnet_diameter"
        elif len(shape):
            name, why = "multipole", "[model] shape given"
        else:
            name, why = "dipole", "no magnet size in the shot"
    if name == "cylinder" and shot.magnet is None:
        raise MagfilterError(shot.source, "attr magnet_length",
                             "[model] source = 'cylinder' needs the shot's magnet_length and magnet_diameter")
    if name == "multipole" and not len(shape):
        # the filter does not estimate shape coefficients: all zero, the dipole (the graph's start);
        # rts's smoother estimates them (shape_unknowns)
        name, why = "dipole", "multipole without [model] shape: the filter's coefficients 0"
    info = {"source_model": name, "auto_source_model": f"{name} ({why})"}
    radius = shot.coils.radius
    if radius is not None and not np.any(radius > 0):
        radius = None
    if name == "dipole" and radius is None:
        return None, info
    spec = {"cylinder": shot.magnet, "multipole": list(shape), "dipole": None}[name]
    if name == "multipole":
        info["source_shape"] = ",".join(f"{v:.6g}" for v in shape)
    order = 1
    if radius is not None:
        rmax = float(np.max(radius))
        dmin = 0.2
        cp = shot.coils.position
        if positions is not None and velocity is not None and np.all(np.isfinite(np.r_[positions, velocity])):
            d = cp - positions
            vn = np.linalg.norm(velocity)
            if vn > 0:
                d = d - np.outer(d @ (velocity / vn), velocity / vn)
            dmin = float(np.min(np.linalg.norm(d, axis=1)))
        elif positions is not None:
            pos = np.atleast_2d(positions)
            pos = pos[np.all(np.isfinite(pos), axis=1)]
            if pos.size:
                dmin = float(np.min(np.linalg.norm(pos[:, None] - cp[None], axis=2)))
        order, err = disc_order(rmax, max(dmin, 2.0 * rmax), tol=1e-7)
        info.update(auto_disc_order=order, auto_disc_order_error=err)
    return Measurement(shot.coils.position, shot.coils.axis, shot.coils.sensitivity, name, spec, radius, order), info


def whiten(shot: Shot, ch) -> tuple[np.ndarray, np.ndarray]:
    return Observations(shot.coils, ch).record(shot.voltage)


def filter_options(cfg: Config) -> dict:
    """The keyword arguments of :func:`run_filter` that a config sets
    (``[ukf]`` and ``[model] model_error``)."""
    u = cfg.ukf
    return {"alpha": u.alpha, "beta": u.beta, "kappa": u.kappa, "gate": u.gate,
            "backend": u.backend, "update": u.update,
            "iterations": int(u.iterations), "model_error": float(cfg.model.model_error)}


def run_filter(shot: Shot, q_accel: float, q_dipole: float, init: tuple[int, np.ndarray, np.ndarray],
               ch=None, alpha: float = 1.0, beta: float = 2.0, kappa: float = 0.0, gate: float = 6.0,
               backend: str = "fast", update: str = "iekf", iterations: int = 1, model_error: float = 0.0,
               linearise_at: np.ndarray | None = None, source: Measurement | None = None,
               zmask: tuple | None = None, outlier_gate: bool = False) -> FilterRun:
    """Run the filter over a shot from an initial state.

    Parameters
    ----------
    shot : Shot
    q_accel, q_dipole : float
        Process-noise spectral densities.
    init : (k0, x0, p0)
        First processed sample and the prior there (before its update).
    ch : Channels, optional
        Offsets and noise (default: :func:`analyse_channels`).
    alpha, beta, kappa : float
        Sigma-point parameters (``update = "ukf"``).
    gate : float
        Per-channel innovation gate, in standard deviations (``inf`` for none).
    backend : {'fast', 'filterpy'}
        ``filterpy`` runs filterpy's UKF (the reference of ``update = "ukf"``).
    update : {'iekf', 'ukf'}
        Gauss-Newton iterated EKF on the analytic Jacobian, or the plain UKF.
    iterations : int
        Gauss-Newton steps of the iterated update (at most; it stops when a
        step is below 1e-6 prior standard deviations).
    model_error : float
        Relative model error: channel variance ``sigma^2 + (model_error V)^2``.
    linearise_at : (N, 12) array, optional
        SI states to start each iterated update from (an iterated smoother's
        previous pass) instead of the prior mean.
    source : Measurement, optional
        The source model and coils (volts, :func:`source_model`); None: the
        point dipole over point coils (the fast path).
    zmask : (z, mask), optional
        Whitened voltages and usable samples (N, C) to filter instead of
        ``ch``'s (the causal :class:`Observations`', in :class:`~.ukf.Tracker`).
    outlier_gate : bool
        Also the conditional gate (:func:`gate_outliers`; ``update =
        "iekf"``): the causal :class:`~.ukf.Tracker`'s, whose masks cannot find
        spikes; the offline filters mask them from the channel analysis.
    """
    if update not in UPDATES:
        raise ValueError(f"unknown update {update!r} (known: {', '.join(UPDATES)})")
    ch = analyse_channels(shot) if ch is None else ch
    k0, x0, p0 = init
    z, mask = whiten(shot, ch) if zmask is None else zmask
    n, c = z.shape
    coils = shot.coils
    sens = coils.sensitivity / ch.noise
    wm, wc, spread = merwe_weights(12, alpha, beta, kappa)
    scale = state_scale(x0)
    dts = np.r_[0.0, np.diff(shot.time)][k0:]
    full = new_outputs(n, c)              # every sample; the kernel fills k0.. (views, scaled in place)
    for a in (full.x, full.p, full.x_prior, full.p_prior):
        a[:k0] = np.nan
    out = Outputs(*(a[k0:] if a.shape[0] == n else a for a in full))
    if backend == "fast":
        xl = np.zeros((0, 12)) if linearise_at is None else np.ascontiguousarray(linearise_at[k0:] / scale)
        if source is None:
            model, params, src = DIPOLE, measurement_params(coils.position, coils.axis, sens), NO_SOURCE
        else:
            model, params, src = kernel_source(source, ch.noise)
        _run(model, params, src, x0 / scale, p0 / np.outer(scale, scale),
             dts, np.ascontiguousarray(z[k0:]), np.ascontiguousarray(mask[k0:]), float(q_accel), float(q_dipole),
             scale, float(model_error), float(gate), UPDATES[update], int(iterations), wm, wc, spread, xl, 0, out,
             bool(outlier_gate))
        ss = np.outer(scale, scale)
        for a, f in ((out.x, scale), (out.x_prior, scale), (out.p, ss), (out.p_prior, ss)):
            a *= f
    elif backend == "filterpy":
        if update != "ukf" or model_error or source is not None:
            raise ValueError("the filterpy backend is the plain UKF of the point dipole without model error")
        _run_filterpy(shot, z[k0:], mask[k0:], sens, q_accel, q_dipole, x0, p0, dts, alpha, beta, kappa,
                      out.x, out.p, out.x_prior, out.p_prior, out.nis, out.n_used)
    else:
        raise ValueError(f"unknown backend {backend!r}")
    processed = np.zeros(n, bool)
    processed[k0:] = True
    return FilterRun(full.x, full.p, full.x_prior, full.p_prior, full.nis, full.n_used.astype(float), full.loglik,
                     full.rejected, processed, k0, int(full.repairs[0]), iterations=full.iterations.astype(float))


def _run_filterpy(shot, z, mask, sens, q_accel, q_dipole, x0, p0, dts, alpha, beta, kappa,
                  xs, ps, xpr, ppr, nis, nused) -> None:
    """The reference: filterpy's UKF, one sample at a time, no gating."""
    from filterpy.kalman import MerweScaledSigmaPoints, UnscentedKalmanFilter

    from ..physics import coil_voltages

    coils = shot.coils
    pts = MerweScaledSigmaPoints(12, alpha=alpha, beta=beta, kappa=kappa)
    ukf = UnscentedKalmanFilter(12, z.shape[1], 1.0, hx=None, fx=lambda x, dt: transition(dt) @ x, points=pts)
    ukf.x, ukf.P = x0.copy(), p0.copy()
    for k in range(z.shape[0]):
        if k > 0:
            ukf.Q = process_noise(dts[k], q_accel, q_dipole)
            ukf.predict(dt=dts[k])
        else:
            ukf.sigmas_f = ukf.points_fn.sigma_points(ukf.x, ukf.P)
        xpr[k], ppr[k] = ukf.x, ukf.P
        cols = np.flatnonzero(mask[k])
        hx = lambda s, cols=cols: coil_voltages(s[None], coils.position[cols], coils.axis[cols], sens[cols])[0]  # noqa: E731
        ukf.update(z[k, cols], R=np.eye(cols.size), hx=hx)
        xs[k], ps[k] = ukf.x, ukf.P
        nis[k] = float(ukf.y @ ukf.SI @ ukf.y)
        nused[k] = cols.size


def whitened_kernel(shot: Shot, ch, source: Measurement | None) -> tuple:
    """The compiled measurement model, its parameters and source arrays for
    voltages whitened by ``ch``'s noise (``source`` None: the point dipole),
    as :func:`measure` and :func:`~.filter_kernels.measure_states` take them.

    Parameters
    ----------
    shot : Shot
    ch : Channels
        The channel analysis (its ``noise`` whitens).
    source : Measurement or None

    Returns
    -------
    model, params, src
    """
    if source is None:
        coils = shot.coils
        return DIPOLE, measurement_params(coils.position, coils.axis, coils.sensitivity / ch.noise), NO_SOURCE
    return kernel_source(source, ch.noise)


def measurement_jacobians(shot: Shot, ch, x: np.ndarray, source: Measurement | None
                          ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The filter's whitened measurement model at SI states (M, 12), as its
    iterated update evaluates it (:func:`measure`): voltages (M, C), their
    Jacobian ``dh/dx`` (M, C, 12), and the multipole's ``dh/dc_l`` (M, C, P)
    (P = 0 for any other source)."""
    coils = shot.coils
    model, params, src = whitened_kernel(shot, ch, source)
    xs = np.ascontiguousarray(x, dtype=float)
    m, c = xs.shape[0], coils.position.shape[0]
    h, jac = np.empty((m, c)), np.empty((m, c, 12))
    npar = source.n_params if source is not None else 0
    jp = np.zeros((m, c, npar))
    _jacobians(model, params, src, xs, h, jac, jp if npar else np.zeros((0, c, 0)))
    return h, jac, jp


def consider_path(run: FilterRun, shot: Shot, fch, model_error: float, start: np.ndarray | None = None
                  ) -> tuple[np.ndarray, np.ndarray] | None:
    """The sensitivity of a filter run's estimates to the error of the
    offsets it took as exact (the Schmidt consider term of
    :meth:`~.ukf.Tracker._consider`, for a whole-record run): ``S`` (N - k0, 12, C),
    SI state per whitened offset unit, from ``start`` at ``k0`` (zero where
    not given), and the offsets' whitened variances (C,), or None where no
    offsets' std is in force (``fch.offset_noise`` False).  The Jacobian is
    the run's source's: the point dipole's (:func:`consider_run`) or a
    finite source's (finite magnet, disc coils: :func:`_consider_run_model`).
    Each update counts the channels it used (the whitening's mask less the
    gated ones) and its linearisation at the prior mean (``run.x_prior``),
    as the running step does (:func:`~.ukf.causal_block`).

    Parameters
    ----------
    run : FilterRun
        A pass of :func:`run_filter` over ``shot`` with the channels ``fch``.
    shot : Shot
    fch : Channels
        The channels the run filtered with (:meth:`~magfilter.preprocess.Channels.with_offset_noise`).
    model_error : float
        ``[model] model_error``.
    start : (12, C) array, optional
        The start's own sensitivity to the same offsets (its prior at
        ``k0``, SI state per volt); default the run's
        ``start_sensitivity`` (a batch start fitted about them,
        :func:`offsets_sensitivity`), else zero.
    """
    if not fch.offset_noise or run.k0 >= shot.n_samples:
        return None
    ks = np.arange(run.k0, shot.n_samples)
    x = np.ascontiguousarray(run.x[ks], dtype=float)
    if not np.all(np.isfinite(x)):
        return None
    # the channels each update used: the whitening's mask (saturated, spikes, dead channels) less the
    # gated ones, on samples with an update; linearised at the prior mean, as the update
    used = whiten(shot, fch)[1][ks] & ~run.rejected[ks] & np.isfinite(run.nis[ks])[:, None]
    xl = np.ascontiguousarray(run.x_prior[ks], dtype=float)
    if not np.all(np.isfinite(xl)):
        return None
    sig2 = np.ascontiguousarray((fch.offset_std / fch.noise) ** 2, dtype=float)
    start = run.start_sensitivity if start is None else start
    path = sensitivity_path(run, shot, fch.noise, used, xl, sig2, model_error,
                            None if start is None else start * fch.noise[None], run.source)
    return path, sig2


def sensitivity_path(run: FilterRun, shot: Shot, noise: np.ndarray, used: np.ndarray, xl: np.ndarray,
                     sig2: np.ndarray, model_error: float, start: np.ndarray | None = None,
                     source: Measurement | None = None) -> np.ndarray:
    """The consider sensitivity of ``run``'s posteriors from ``run.k0`` on
    (M samples) to the offsets (:func:`consider_path`,
    :func:`offsets_sensitivity`); the run's own covariances are not changed.

    Parameters
    ----------
    run : FilterRun
        The filter pass (its ``k0`` and posterior covariances ``p``).
    shot : Shot
        The shot (its times and coils).
    noise : (C,) array
        The channels' noise (V) the offsets are whitened by.
    used : (M, C) bool array
        The channels each update used.
    xl : (M, 12) array
        The states (SI) the updates' Jacobians are taken at.
    sig2 : (C,) array
        The whitened variances, for the kernel only.
    model_error : float
        ``[model] model_error``.
    start : (12, C) array, optional
        The sensitivity at ``k0`` (SI state per whitened offset); zero where None.
    source : Measurement, optional
        The source model whose Jacobian is used (None: the point dipole's).

    Returns
    -------
    (M, 12, C) array
        The sensitivity at each sample from ``k0``, SI state per whitened offset.
    """
    ks = np.arange(run.k0, run.k0 + used.shape[0])
    c = len(shot.coils)
    if source is None:
        model, params, src = DIPOLE, measurement_params(shot.coils.position, shot.coils.axis,
                                                        shot.coils.sensitivity / noise), None
    else:
        model, params, src = kernel_source(source, noise)
    path = np.empty((ks.size, 12, c))
    s0 = np.zeros((12, c)) if start is None else np.ascontiguousarray(start, dtype=float)
    args = (np.ascontiguousarray(shot.time[ks], dtype=float), np.nan, s0, np.ascontiguousarray(xl, dtype=float))
    rest = (np.ascontiguousarray(used), np.array(run.p[ks], dtype=float), np.ascontiguousarray(sig2, dtype=float),
            float(model_error), path)
    if src is None:
        consider_run(*args, params, *rest)
    else:
        _consider_run_model(*args, model, params, src, *rest)
    return path


def offsets_sensitivity(run: FilterRun, shot: Shot, ch, used: np.ndarray, x: np.ndarray,
                        model_error: float, source: Measurement | None = None) -> np.ndarray | None:
    """(12, C): the sensitivity of a linear pass's state at its last sample
    to the offsets its data were whitened with (SI state per volt), or None
    where it is not finite: the Schmidt recursion of :func:`consider_path`
    over ``run``, a pass of :func:`run_filter` whose every update was
    linearised at ``x`` (N, 12; one Gauss-Newton step, ``linearise_at``), on
    the channels it used (``used`` (N, C), less the gated ones, from
    ``run.k0``), the Jacobians at ``x`` too: about a fixed linearisation the
    pass is linear in the data, so this is its exact response.  A batch
    start's window pass about its solution
    (:func:`~.trajectory.window_offsets_sensitivity`): the fit takes the
    offsets as exact, so its covariance lacks this part; the filters'
    consider term starts from it (``init_offsets_sensitivity``).

    Parameters
    ----------
    run : FilterRun
    shot : Shot
        The window's samples (up to its last).
    ch : Channels
        The channels the fit whitened with.
    used : (N, C) bool array
    x : (N, 12) array
    model_error : float
    source : Measurement, optional
        The fit's source model (None: the point dipole).
    """
    k0 = run.k0
    use = np.asarray(used, bool)[k0:] & ~run.rejected[k0:]
    xl = np.asarray(x, float)[k0:]
    if not (xl.shape[0] and np.all(np.isfinite(xl)) and np.all(np.isfinite(run.p[k0:]))):
        return None
    s = sensitivity_path(run, shot, ch.noise, use, xl, np.zeros(len(shot.coils)), model_error, None,
                         source)[-1] / ch.noise[None]
    return s if np.all(np.isfinite(s)) else None


@njit(cache=True)
def consider_predict(dt: float, s: np.ndarray) -> None:
    """The consider sensitivity ``s`` (12, C) through the transition over
    ``dt`` (:func:`~magfilter.models.dynamics_kernel`'s F, SI), in place:
    the position and moment rows gain ``dt`` times their rates' (F's only
    off-diagonal entries)."""
    for a in (0, 1, 2, 6, 7, 8):
        for col in range(s.shape[1]):
            s[a, col] += dt * s[a + 3, col]


@njit(cache=True)
def consider_update(s: np.ndarray, t: np.ndarray, hu: np.ndarray, hw: np.ndarray, kt: np.ndarray,
                    kh: np.ndarray, add: np.ndarray, idx: np.ndarray, nu: int, p: np.ndarray,
                    sig2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One sample's consider update (:func:`consider_run`, :func:`~.ukf.causal_block`):
    over the ``nu`` channels the update used (``idx[:nu]``, their Jacobian
    rows ``hu[:nu]`` (SI) and ``hw[:nu]`` = ``R^-1`` times them), the gain
    ``K = P H^T R^-1`` from the posterior ``p`` (12, 12, SI) and ``S <- (I -
    K H) S - K E``; then ``S diag(sig2) S^T`` added to ``p`` in place.
    ``K H`` (12 x 12) is formed first: 144 (m + C) products, not 24 m C.
    Returns ``(S, scratch)`` (the two (12, C) buffers ``s``, ``t``, swapped
    where the update wrote the other one)."""
    c = s.shape[1]
    if nu > 0:
        np.dot(hw[:nu], p, kt[:nu])           # K^T = R^-1 H P (P symmetric)
        np.dot(kt[:nu].T, hu[:nu], kh)
        np.dot(kh, s, t)
        for r in range(12):
            for col in range(c):
                t[r, col] = s[r, col] - t[r, col]
        for a in range(nu):
            col = idx[a]
            for r in range(12):
                t[r, col] -= kt[a, r]
        s, t = t, s
    for r in range(12):
        for col in range(c):
            t[r, col] = s[r, col] * sig2[col]
    np.dot(t, s.T, add)
    for r in range(12):
        for j in range(12):
            p[r, j] += 0.5 * (add[r, j] + add[j, r])
    return s, t


@njit(**JIT)
def consider_update_sqrt(s: np.ndarray, t: np.ndarray, lo: np.ndarray, um: np.ndarray, at: np.ndarray,
                         rw: np.ndarray, use: np.ndarray, m: int, scale: np.ndarray, p: np.ndarray,
                         sig2: np.ndarray) -> None:
    """:func:`consider_update` of an iterated update, through its own square-root
    factors (:func:`~.ukf.causal_block`): ``S <- (I - K H) S - K E`` and ``S diag(sig2) S^T``
    added to ``p`` (12, 12, SI), in place on ``s`` (12, C, SI; ``t`` (12, C) scratch).

    In the update's scaled states (``D = diag(scale)``), with the prior ``P- = L L^T``
    (``lo``), ``A = R^-1/2 H L`` (``at`` = its first ``m`` columns transposed, for the
    channels ``use[:m]`` with ``R^-1/2`` = ``rw``) and ``M = I + A^T A = U U^T`` (``um``),
    the posterior is ``P = L M^-1 L^T``, so ``K = P H^T R^-1 = L M^-1 A^T R^-1/2`` and
    ``I - K H = L M^-1 L^-1``::

        S <- D L U^-T U^-1 (L^-1 D^-1 S - A^T R^-1/2 E)

    four triangular passes over 12 x C (``78 C`` products each) and ``S Sigma S^T``'s
    lower triangle (``78 C``): about 11,700 products a sample at 30 coils against
    :func:`consider_update`'s 17,300 (``K^T``, ``K H``, ``(K H) S``, ``S Sigma S^T``
    in full).  The same maths as :func:`consider_update` on the posterior ``L M^-1
    L^T`` of these factors, equal to it to rounding (the triangular solves' rounding
    scaled by the conditions of ``L`` and ``U``)."""
    n = 12
    c = s.shape[1]
    for i in range(n):
        f = 1.0 / scale[i]
        for col in range(c):
            t[i, col] = s[i, col] * f
    forward_rows(lo, t, c)                 # L^-1 D^-1 S
    for a in range(m):
        col = use[a]
        f = rw[a]
        for i in range(n):
            t[i, col] -= f * at[i, a]       # - A^T R^-1/2 E
    forward_rows(um, t, c)                 # U^-1 (.)
    for i in range(n - 1, -1, -1):          # U^-T (.): back substitution, row by row
        for k in range(i + 1, n):
            f = um[k, i]
            for col in range(c):
                t[i, col] -= f * t[k, col]
        d = 1.0 / um[i, i]
        for col in range(c):
            t[i, col] *= d
    for i in range(n - 1, -1, -1):          # S = D L (.), bottom row first (in place in t)
        for col in range(c):
            t[i, col] *= lo[i, i]
        for k in range(i):
            f = lo[i, k]
            for col in range(c):
                t[i, col] += f * t[k, col]
    for i in range(n):
        f = scale[i]
        for col in range(c):
            s[i, col] = t[i, col] * f
    for i in range(n):                      # P += S Sigma S^T, lower triangle mirrored
        for col in range(c):
            t[i, col] = s[i, col] * sig2[col]
    for i in range(n):
        for j in range(i + 1):
            a = 0.0
            for col in range(c):
                a += t[i, col] * s[j, col]
            p[i, j] += a
            if j != i:
                p[j, i] += a


@njit(cache=True)
def consider_run(times: np.ndarray, t_prev: float, sens: np.ndarray, x: np.ndarray, params: np.ndarray,
                 used: np.ndarray, p: np.ndarray, sig2: np.ndarray, me: float, path: np.ndarray) -> np.ndarray:
    """The loop of :meth:`~.ukf.Tracker._consider`, compiled: over the samples
    ``i`` of ``p`` (M, 12, 12: the posteriors, SI; widened in place), the
    consider sensitivity ``sens`` (12, C) carried by the transition from
    the sample before (at ``t_prev``; none for ``i = 0`` if ``t_prev`` is
    NaN), then through the update on the channels it used (``used[i]``:
    the whitening's usable mask, less the gated channels, on samples whose
    update was made): the gain from ``p[i]`` and the point dipole's
    Jacobian ``H`` at ``x[i]``, the update's linearisation point (its
    prior mean; SI, whitened ``params``; model error ``me`` on the
    predicted voltage there), and ``S diag(sig2) S^T`` added to ``p[i]``
    (:func:`consider_update`, which :func:`~.ukf.causal_block` runs in the
    running step with the update's own Jacobian); each sample's sensitivity
    also into ``path[i]`` where ``path`` is (M, 12, C) (:func:`consider_path`;
    else (0, 12, C)).  Returns the last sensitivity."""
    e0 = np.empty(0)                # the DIPOLE model's unused Source, made here (a namedtuple argument
    src = Source(np.int64(0), e0.reshape((1, 0)), e0.reshape((0, 1, 3)), e0.reshape((0, 1)),  # costs us to unbox)
                 e0.reshape((0, 3)), e0, e0.reshape((1, 0, 0)), e0, e0.reshape((0, 12)))
    return _consider_run_model(times, t_prev, sens, x, DIPOLE, params, src, used, p, sig2, me, path)


@njit(cache=True)
def _consider_run_model(times: np.ndarray, t_prev: float, sens: np.ndarray, x: np.ndarray, model: int,
                        params: np.ndarray, src: Source, used: np.ndarray, p: np.ndarray, sig2: np.ndarray,
                        me: float, path: np.ndarray) -> np.ndarray:
    """:func:`consider_run` with the measurement model ``(model, params,
    src)`` of :func:`kernel_source` (a finite magnet, disc coils) in place of
    the point dipole's: the Jacobian at ``x[i]`` is that source's, as its
    filter's update uses (:func:`consider_path`).  Returns the last
    sensitivity; ``path`` as :func:`consider_run`'s."""
    m, c = p.shape[0], sens.shape[1]
    keep = path.shape[0] == m
    one, si = np.ones(12), np.empty(12)
    s = sens.copy()
    t = np.empty((12, c))
    h, jac = np.empty(c), np.empty((c, 12))
    kt, hu, hw = np.empty((c, 12)), np.empty((c, 12)), np.empty((c, 12))
    kh, add = np.empty((12, 12)), np.empty((12, 12))
    idx = np.empty(c, np.int64)
    for i in range(m):
        if i > 0 or t_prev == t_prev:
            consider_predict(times[i] - (times[i - 1] if i > 0 else t_prev), s)
        measure(model, x[i], one, params, src, si, h, jac)
        nu = np.int64(0)   # int64, not a literal: the kernels it is passed to compile once
        for col in range(c):
            if used[i, col]:
                idx[nu] = col
                w = 1.0 / (1.0 + (me * h[col]) ** 2)
                for j in range(12):
                    hu[nu, j] = jac[col, j]
                    hw[nu, j] = w * jac[col, j]
                nu += 1
        s, t = consider_update(s, t, hu, hw, kt, kh, add, idx, nu, p[i], sig2)
        if keep:
            path[i] = s
    return s


kernel_cache.refresh(__name__)   # numba keys this module's cache on its own source only: drop it where its callees changed
