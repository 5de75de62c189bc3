"""Causal filter on the raw coil voltages (iterated EKF or UKF), and its RTS smoother.

Predict (the process model is linear)::

    x- = F x,   P- = F P F^T + Q          (magfilter.models.dynamics_kernel)

Two measurement updates (``[ukf] update``), on whitened voltages
``z = (V - offset) / sigma`` with ``R = I`` (plus the model-error floor
``(model_error h_c)^2`` of ``[model] model_error``):

- ``iekf`` (default): Gauss-Newton iterated EKF on the analytic Jacobian of
  :func:`magfilter.physics.dipole_measurement` (one compiled call for the
  voltages and their Jacobian).  The posterior mode of
  ``|x - x-|^2_{P-} + |z - h(x)|^2_R`` is found by Gauss-Newton in the
  prior's square-root coordinates (:func:`_iekf_update`), at most
  ``[ukf] iterations`` steps (default 1, the EKF: iterating measured no
  better, and worse on the complex manoeuvre at 1 % noise), stopping when a
  step is below 0.01 posterior deviations; the covariance is ``L M^-1 L^T`` from the last linearisation,
  a product form that stays symmetric positive definite (the Joseph form's
  value).  With one step it is the EKF; where the data bring less than the
  prior's information it does not iterate (:data:`ITERATE_INFO`).
- ``ukf``: filterpy's ``UnscentedKalmanFilter`` (van der Merwe scaled sigma
  points), the reference this path is tested against::

    Z_i = h(X_i),  zp = sum Wm_i Z_i,  S = sum Wc_i (Z_i - zp)(Z_i - zp)^T + I
    Pxz = sum Wc_i (X_i - x-)(Z_i - zp)^T,  K = Pxz S^-1,
    x = x- + K (z - zp),  P = P- - K S K^T

The measurement model is the shot's (:func:`source_model`, ``[model]
source``; the track's ``auto_source_model`` says which): the point dipole
over point coils (the fast path), the point dipole over disc coils (the real
dipole kernel at each coil's quadrature points), or a finite body (the exact
cylinder of the shot's ``magnet_length`` and ``magnet_diameter``, or a
multipole with the fixed coefficients ``[model] shape``) through
:func:`magfilter.physics.source_kernel`.

Channels that are missing (NaN) or whose normalised innovation
``|y_c| / sqrt(S_cc)`` at the prior exceeds ``gate`` are left out of that
update and reported.  The state is scaled (:func:`magfilter.models.state_scale`)
so that its components are of order one; covariances are symmetric by
construction and repaired with diagonal jitter if a Cholesky factorisation
fails.

The fast path is a compiled loop over the samples (numba) that chains small
compiled steps (:func:`_predict`, :func:`_sigma_points`, :func:`_ukf_update`,
:func:`_iekf_update`) writing into one :data:`Outputs` structure; the
streaming :class:`Tracker` calls the same loop one sample at a time.  The
reference path drives filterpy's own class one sample at a time
(``backend = "filterpy"``, plain UKF).

The filters start as soon as the data determine the state (``[seed] start
= "batch"``, :class:`BatchStart`): a short Gauss-Newton solve of the
trajectory over the samples so far, accepted once its chi-square-scaled
posterior puts the position std below ``[seed] start_position_std``; the
filter then starts after the window with that mean and covariance (causal:
only past samples).  The pointwise seed
(:func:`~magfilter.estimators.seed.initial_state`) is the fallback
(``init_source`` and ``auto_init`` say which started it).  A filter whose
innovations leave their chi-square bound is seeded again later by the same
batch start over a window from there (:func:`filter_shot`,
``auto_recoveries``).

The RTS smoother uses each step's own F and Q (filterpy 2.0.0's
``rts_smoother`` ignores its ``Qs`` argument, filterpy issue #287).  The
first RTS pass runs from the filter's seed, and the samples before the seed
are filled in by a filter run backward (:func:`extend_backward`); with
``[ukf] smoother_passes = p > 1`` (default 3) that trajectory is then
refined by ``p - 1`` Gauss-Newton passes over the whole trajectory from a
diffuse prior (:func:`trajectory_smooth`, an iterated smoother), which
counts every sample once and conditions every estimate on the whole
record.
"""

from __future__ import annotations

import math
import sys
import types
import warnings
from collections import namedtuple
from dataclasses import dataclass

import numpy as np
from numba import njit
from scipy.stats import chi2

from ..config import Config, as_config
from ..data import Shot, Track
from ..health import channels_of
from ..measurement import Observations
from ..models import Q_DIPOLE_POINT_FLOOR, dynamics_kernel, process_noise, state_scale, transition, transitions
from ..physics import (
    SHAPE_ORDERS,
    SHAPE_PRIOR,
    SHAPE_SCALE,
    Measurement,
    c3_floor,
    dipole_measurement,
    disc_order,
    measurement_params,
    shape_vector,
)
from ..preprocess import analyse_channels
from .causal_kernel import cv_predict, new_state, state_views, take, views, watch_push, watch_run, whiten_one
from .common import make_track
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
from .offset_states import (
    START_CHECK_PROB,
    START_CHECK_ROUNDS,
    offset_states_decision,
    offset_states_prior,
    offset_states_update_said,
    offsets_block,
    offsets_filter,
    offsets_update_stat,
    start_offsets_checked,
    widened_offsets_prior,
)
from .seed import initial_state
from .smoothing import parameter_response, rts_covariance, rts_gains, rts_smooth, window_gains

NAME = "ukf"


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
def _ukf_update(model, params, src, zk, maskk, x, p, scale, model_error, gate, wm, wc, spread, xo, po, rej, ws):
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
def _whitened_hl(jac: np.ndarray, lo: np.ndarray, use: np.ndarray, rw: np.ndarray, m: int, at: np.ndarray,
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
def _normal_equations(at: np.ndarray, r: np.ndarray, m: int, mm: np.ndarray, b: np.ndarray) -> None:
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
def _outlier_gate(at, use, rw, zk, h, u, m, gate, rej, ws):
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
    a few (:class:`Tracker`: spikes are not decidable causally); a channel
    of leverage ``|w_q|^2`` near one (no other channel predicts it) is not
    tested.
    """
    n = 12
    mm, um, b, g = ws.mm, ws.um, ws.b, ws.g
    w, lev, proj = ws.jt, ws.hz[0], ws.hz[1]
    e = ws.r
    fresh = False
    while m > 1:
        # e_q = rw_q (z - h)_q + (A u)_q, summed over the state in order, all channels at once
        for q in range(m):
            c = use[q]
            e[q] = rw[q] * (zk[c] - h[c])
        for j in range(n):
            uj = u[j]
            for q in range(m):
                e[q] += at[j, q] * uj
        _normal_equations(at, e, m, mm, b)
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
def _iekf_update(model, params, src, zk, maskk, xp, pp, scale, model_error, gate, n_iter, x_start, xo, po, rej, ws,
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
    m = 0
    for c in range(nc):
        if maskk[c]:
            use[m] = c
            rw[m] = 1.0
            m += 1
    _whitened_hl(jac, lo, use, rw, m, at, ws.jt)
    # y and S_cc of all channels at once (r, b as scratch), summed over the state in order
    yv, sv = r, ws.ls[0]
    for q in range(m):
        c = use[q]
        yv[q] = zk[c] - h[c]
        sv[q] = 1.0 + (model_error * h[c]) ** 2
    for j in range(n):
        uj = u[j]
        for q in range(m):
            a = at[j, q]
            yv[q] += a * uj
            sv[q] += a * a
    kept = 0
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
        m, fresh = _outlier_gate(at, use, rw, zk, h, u, m, gate, rej, ws)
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
            _whitened_hl(jac, lo, use, rw, m, at, ws.jt)
        cost = 0.0
        for j in range(n):
            cost += u[j] * u[j]
        for q in range(m):
            e = rw[q] * (zk[use[q]] - h[use[q]])
            cost += e * e
            r[q] = e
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
            _normal_equations(at, r, m, mm, b)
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
    forward_rows(um, mm, n)            # mm = B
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
    loo : the conditional gate of the iterated update (:func:`_outlier_gate`)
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
            nis, m, ll, rep = _ukf_update(model, params, src, z[k], zmask[k], out.x_prior[k], out.p_prior[k], scale,
                                          model_error, gate, wm, wc, spread, out.x[k], out.p[k], out.rejected[k],
                                          ws)
            ev = 1
        else:
            start = x_lin[k] if relin and np.isfinite(x_lin[k, 0]) else out.x_prior[k]
            nis, m, ll, ev, rep = _iekf_update(model, params, src, z[k], zmask[k], out.x_prior[k], out.p_prior[k],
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


def _whiten(shot: Shot, ch) -> tuple[np.ndarray, np.ndarray]:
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
        ``ch``'s (the causal :class:`Observations`', in :class:`Tracker`).
    outlier_gate : bool
        Also the conditional gate (:func:`_outlier_gate`; ``update =
        "iekf"``): the causal :class:`Tracker`'s, whose masks cannot find
        spikes; the offline filters mask them from the channel analysis.
    """
    if update not in UPDATES:
        raise ValueError(f"unknown update {update!r} (known: {', '.join(UPDATES)})")
    ch = analyse_channels(shot) if ch is None else ch
    k0, x0, p0 = init
    z, mask = _whiten(shot, ch) if zmask is None else zmask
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


def measurement_jacobians(shot: Shot, ch, x: np.ndarray, source: Measurement | None
                          ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The filter's whitened measurement model at SI states (M, 12), as its
    iterated update evaluates it (:func:`measure`): voltages (M, C), their
    Jacobian ``dh/dx`` (M, C, 12), and the multipole's ``dh/dc_l`` (M, C, P)
    (P = 0 for any other source)."""
    coils = shot.coils
    if source is None:
        model, params, src = DIPOLE, measurement_params(coils.position, coils.axis, coils.sensitivity / ch.noise), \
            NO_SOURCE
    else:
        model, params, src = kernel_source(source, ch.noise)
    xs = np.ascontiguousarray(x, dtype=float)
    m, c = xs.shape[0], coils.position.shape[0]
    h, jac = np.empty((m, c)), np.empty((m, c, 12))
    npar = source.n_params if source is not None else 0
    jp = np.zeros((m, c, npar))
    _jacobians(model, params, src, xs, h, jac, jp if npar else np.zeros((0, c, 0)))
    return h, jac, jp


def consider_path(run: FilterRun, shot: Shot, fch, model_error: float) -> tuple[np.ndarray, np.ndarray] | None:
    """The sensitivity of a filter run's estimates to the error of the
    offsets it took as exact (the Schmidt consider term of
    :meth:`Tracker._consider`, for a whole-record run): ``S`` (N - k0, 12, C),
    SI state per whitened offset unit, from zero at ``k0``, and the offsets'
    whitened variances (C,), or None where no offsets' std is in force
    (``fch.offset_noise`` False).  The Jacobian is the run's source's: the
    point dipole's (:func:`_consider_run`) or a finite source's (finite
    magnet, disc coils: :func:`_consider_run_model`).  Each update
    counts the channels it used (the whitening's mask less the gated ones)
    and its linearisation at the prior mean (``run.x_prior``), as the
    running step does (:func:`causal_block`).

    Parameters
    ----------
    run : FilterRun
        A pass of :func:`run_filter` over ``shot`` with the channels ``fch``.
    shot : Shot
    fch : Channels
        The channels the run filtered with (:meth:`~magfilter.preprocess.Channels.with_offset_noise`).
    model_error : float
        ``[model] model_error``.
    """
    if not fch.offset_noise or run.k0 >= shot.n_samples:
        return None
    ks = np.arange(run.k0, shot.n_samples)
    c = len(shot.coils)
    x = np.ascontiguousarray(run.x[ks], dtype=float)
    if not np.all(np.isfinite(x)):
        return None
    if run.source is None:
        model, params, src = DIPOLE, measurement_params(shot.coils.position, shot.coils.axis,
                                                        shot.coils.sensitivity / fch.noise), None
    else:
        model, params, src = kernel_source(run.source, fch.noise)
    # the channels each update used: the whitening's mask (saturated, spikes, dead channels) less the
    # gated ones, on samples with an update; linearised at the prior mean, as the update
    used = _whiten(shot, fch)[1][ks] & ~run.rejected[ks] & np.isfinite(run.nis[ks])[:, None]
    xl = np.ascontiguousarray(run.x_prior[ks], dtype=float)
    if not np.all(np.isfinite(xl)):
        return None
    path = np.empty((ks.size, 12, c))
    sig2 = np.ascontiguousarray((fch.offset_std / fch.noise) ** 2, dtype=float)
    args = (np.ascontiguousarray(shot.time[ks], dtype=float), np.nan, np.zeros((12, c)), xl)
    rest = (np.ascontiguousarray(used), np.ascontiguousarray(run.p[ks], dtype=float), sig2, float(model_error), path)
    if src is None:
        _consider_run(*args, params, *rest)
    else:
        _consider_run_model(*args, model, params, src, *rest)
    return path, sig2


STRONG = 20.0
"""Whitened voltage above which a sample counts as seeing the projectile
(:func:`trajectory_smooth`'s cut of the record's tail)."""

SIGNAL_CUTS = ("strong", "left")
"""Where the smoothers may cut the record after the signal (where
:attr:`Channels.cut_after_signal <magfilter.preprocess.Channels.cut_after_signal>`
says so), the ``[ukf] signal_cut`` (rts) and ``[graph] signal_cut`` options:
``"strong"``, after the last sample over :data:`STRONG` deviations;
``"left"``, at the later of that sample and the one where the RTS track has
left the array (:func:`signal_cut`)."""

LEFT_STD = 2.0
"""Position deviations by which the RTS track must lie outside the coils'
bounding box (on some axis) to count as having left the array
(:func:`signal_cut`, rule ``"left"``)."""


def signal_cut(shot: Shot, level: np.ndarray, first: int, x: np.ndarray | None = None,
               p: np.ndarray | None = None, rule: str = "strong") -> tuple[int | None, str]:
    """The first sample the cut after the signal leaves out, and why.

    With ``rule`` ``"strong"`` (or no covariance given) it is the
    sample after the last one from ``first`` on whose whitened voltage
    exceeds :data:`STRONG` on some channel.  With ``"left"`` it is moved
    later, to the sample after the last one where the track ``x``, ``p``
    (the RTS pass's) may still be inside the coils' bounding box (its
    position within :data:`LEFT_STD` deviations of it on every axis), but
    no later than the sample after the last one over :data:`TAIL_SEEN`
    deviations: where the strong samples end inside the array (1 % noise on
    sand_target and tumbling late), the samples up to the exit are kept;
    elsewhere the cut is unchanged.

    Parameters
    ----------
    shot : Shot
    level : (N,) array
        Largest whitened voltage over the channels, per sample.
    first : int
        First sample of the smoothed track.
    x, p : (N, 12), (N, 12, 12) arrays, optional
        The RTS track and its covariance (NaN where it has none).
    rule : {"strong", "left"}
        The ``signal_cut`` option (:data:`SIGNAL_CUTS`).

    Returns
    -------
    cut : int or None
        None where no sample after ``first`` exceeds :data:`STRONG`.
    said : str
        The rule and where it cut (for the track's after-signal text).
    """
    if rule not in SIGNAL_CUTS:
        raise ValueError(f"signal_cut {rule!r} is not one of {SIGNAL_CUTS}")
    strong = np.flatnonzero(level > STRONG)
    if not strong.size or strong[-1] + 1 <= first:
        return None, f"signal_cut = {rule}: no sample over {STRONG:g} deviations after sample {first}"
    cut = int(strong[-1]) + 1
    said = f"signal_cut = {rule}: the last sample over {STRONG:g} deviations is {cut - 1}"
    if rule != "left":
        return cut, said
    if x is None or p is None:
        return cut, said + "; no covariance of the RTS track given: cut after it"
    pos = shot.coils.position
    with np.errstate(invalid="ignore"):
        sd = np.sqrt(np.abs(np.einsum("nii->ni", p[:, :3, :3])))
        inside = np.all((x[:, :3] + LEFT_STD * sd >= pos.min(axis=0))
                        & (x[:, :3] - LEFT_STD * sd <= pos.max(axis=0)), axis=1)
    inside[:first] = False
    seen = np.flatnonzero(level > TAIL_SEEN)
    k = np.flatnonzero(inside)
    if not k.size:
        return cut, said + "; the RTS track is never within the coils' box: cut after it"
    exit_, cap = int(k[-1]) + 1, int(seen[-1]) + 1
    left = max(cut, min(exit_, cap))
    return left, said + (f"; the RTS track leaves the coils' box ({LEFT_STD:g} std) at sample {exit_}, the last "
                         f"sample over {TAIL_SEEN:g} deviations is {cap - 1}: cut at sample {left}")


TAIL_SEEN = 5.0
"""Whitened voltage above which a sample counts as seeing the projectile
where :func:`trajectory_smooth` cuts the tail because, kept, it pulled
offsets a pre-trigger measured (:func:`tail_contradicts`): lower than
``STRONG``, so that a record whose signal stays at 6-16 deviations after
its strongest samples keeps them (tests/test_smoother_offsets.py's
process-model shots); the far field after the exit falls below it (at 3
complex_manoeuvre far keeps its tail's bias: 0.333 mm at coverage 0.79)."""

EXTRA_PASSES = 6
"""Gauss-Newton passes :func:`trajectory_smooth` adds at most, with the
offsets as unknowns on a record whose noise is at its floor (noise-free),
while the last pass moved an offset by more than half its posterior
deviation.  Measured on straight_yaw far clean: noise-free, 2 passes 0.049
mm at coverage 0.90, 8 passes 0.015 mm at 1.00 (the pre-trigger's far field
biased its offsets by ~1 floor deviation); at 0.1 % the extra passes moved
the offsets as much but the RMSE by 0.05 % (0.2083 -> 0.2082 mm) at three
times the CPU, so they are not run there."""

WEAK = 0.3
"""Model voltage (noise deviations) below which, on every channel, a sample
is left out of the trajectory smoother's Gauss-Newton passes."""


def _whitened_voltages(shot: Shot, ch, x: np.ndarray, source: Measurement | None) -> np.ndarray:
    """Whitened model voltages (N, C) of SI states (N, 12), by the filter's
    measurement model (``source``; None: the point dipole)."""
    coils = shot.coils
    if source is None:
        model, params, src = DIPOLE, measurement_params(coils.position, coils.axis, coils.sensitivity / ch.noise), \
            NO_SOURCE
    else:
        model, params, src = kernel_source(source, ch.noise)
    xs = np.ascontiguousarray(x, dtype=float)
    h = np.empty((xs.shape[0], coils.position.shape[0]))
    measure_states(model, xs, params, src, h)
    return h


def trajectory_cost(shot: Shot, ch, x: np.ndarray, first: int, q_accel: float, q_dipole: float,
                    source: Measurement | None = None, zmask: tuple | None = None) -> float:
    """Negative log-likelihood (up to a constant, times 2) of a trajectory
    from sample ``first``: the whitened residuals of the usable channels
    (``zmask``'s, default the channel analysis's) plus the process-noise
    terms ``|Q_k^-1/2 (x_{k+1} - F_k x_k)|^2`` (in the state's scaled
    coordinates); the cost :func:`trajectory_smooth`'s Gauss-Newton passes
    lower."""
    z, mask = _whiten(shot, ch) if zmask is None else zmask
    xs = np.ascontiguousarray(x[first:], dtype=float)
    h = _whitened_voltages(shot, ch, xs, source)
    meas = float(np.sum(np.where(mask[first:], (z[first:] - h) ** 2, 0.0)))
    s = state_scale(xs[int(np.argmax(np.linalg.norm(xs[:, 6:9], axis=1)))])
    f, q = transitions(shot.time[first:], q_accel, q_dipole)
    r = (xs[1:] - np.einsum("nij,nj->ni", f, xs[:-1])) / s
    lq = _scaled_cholesky(shot.time[first:], q, s)
    w = np.linalg.solve(lq, r[..., None])[..., 0]
    return meas + float(np.sum(w ** 2))


def _scaled_cholesky(times: np.ndarray, q: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Cholesky factors of the scaled process noise ``q_k / (s s^T)`` of the
    steps of ``times`` (``q`` from :func:`transitions`), factorised once per
    distinct step (equal steps give equal matrices, so equal factors: the
    same numbers as factorising each, at a fraction of the cost on a
    uniform time axis)."""
    if q.shape[0] != len(times) - 1:
        raise ValueError(f"{q.shape[0]} process-noise matrices for {len(times) - 1} steps")
    _, first, inverse = np.unique(np.diff(np.asarray(times, float)), return_index=True, return_inverse=True)
    return np.linalg.cholesky(q[first] / np.outer(s, s)[None])[inverse.reshape(-1)]


def _process_whitened(xs: np.ndarray, f: np.ndarray, lq: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Whitened process residuals ``L_q^-1 (x_{k+1} - F_k x_k) / s`` of a
    trajectory (M, 12): (M-1, 12) (``lq`` the Cholesky factors of the scaled
    process noise, ``s`` the state scale)."""
    r = (xs[1:] - np.einsum("nij,nj->ni", f, xs[:-1])) / s
    return np.linalg.solve(lq, r[..., None])[..., 0]


def smoother_offset_prior(ch, cfg: Config) -> tuple[np.ndarray | None, str]:
    """Prior std (C,), in noise deviations, of each coil's offset correction
    as an unknown of :func:`trajectory_smooth`, and where it comes from:
    :meth:`Channels.offset_prior <magfilter.preprocess.Channels.offset_prior>`
    with the wide ``[ukf] offset_prior`` (the graph's offset variables take
    the same, with ``[graph] offset_prior``).  (Measured,
    ``smoother_offsets.md``: the smoother's offsets alone, with the wide
    prior about zero, lose to the first pass on late starts, and on late
    starts with zero offsets they cost 0.178 -> 0.212 mm.)

    Parameters
    ----------
    ch : Channels
    cfg : Config
    """
    return ch.offset_prior(float(cfg.ukf.offset_prior))


def trajectory_smooth(shot: Shot, ch, x: np.ndarray, first: int, q_accel: float, q_dipole: float, cfg: Config,
                      source: Measurement | None = None, passes: int = 2, p: np.ndarray | None = None,
                      offsets: bool = False, shape: Measurement | None = None, shape_test: bool = False,
                      offset_prior: np.ndarray | None = None, rest: int | None = None, tail: str = "test",
                      rest_model: str = "cut") -> tuple[np.ndarray, np.ndarray, FilterRun | None]:
    """Gauss-Newton on the whole trajectory from sample ``first``: each pass
    linearises every measurement about the current trajectory ``x`` and runs
    the linear Kalman filter and RTS smoother from a diffuse prior at
    ``first`` (:data:`magfilter.bounds.DIFFUSE` state scales squared, so
    the seed's covariance is not counted on top of the samples it was fitted
    from), which is one Gauss-Newton step towards the maximum-likelihood
    trajectory; ``passes`` such steps.  A step that raises
    :func:`trajectory_cost` is halved (up to three times) and, if it still
    does, the passes stop there (with the last accepted trajectory).
    Samples where the starting trajectory's model voltage is below 0.3 noise
    deviation (:data:`WEAK`) on every channel are left out (they carry next to no
    information, and linearised about a trajectory far from the truth, as in
    a record's long tail after the array, they would pull it away).

    With ``offsets``, every coil's constant offset correction ``u_c`` (noise
    deviations, on top of the channels' offsets) is a shot-level unknown of
    the same Gauss-Newton step, with the prior 0 +- :func:`smoother_offset_prior`
    (a pre-trigger mean's ``1/sqrt(n)``, or the wide ``[ukf] offset_prior``
    about the first pass's estimates; none, and the offsets stay fixed, where
    neither estimated them).
    The linearised problem is linear in the trajectory and the offsets
    jointly, so they are eliminated exactly: the smoother's answer is
    affine in the measurements, ``X(u + d) = X(u) + S d``, with the response
    ``S`` (N, 12, C) from one linear pass with a C-column right-hand side
    over the pass's own gains (:func:`parameter_response`; the base run's
    gated channels left out; it equals one gate-free smoother run per coil
    with that coil's measurements lowered by one deviation, to rounding,
    which it replaced); the profile cost in ``d``
    (measurement residuals ``r - (I + H S) d``, ``H S`` by the secant of
    the model voltages from the new trajectory along the response, process residuals and the prior) is a C-unknown least
    squares, whose inverse normal matrix is the offsets' posterior
    covariance ``Sigma``; the position covariance then carries it,
    ``P + S Sigma S^T``.  While a pass moves an offset by more than half
    its posterior deviation on a noise-free record (noise at its floor), up
    to :data:`EXTRA_PASSES` more passes are run.
    The offsets that the data leave uncertain are
    thus neither taken as exact (the pre-trigger's mean of ~100 samples has
    a 0.1-deviation error, enough to make the bands over-confident on a
    long array) nor left out.

    With ``shape`` (a :class:`~magfilter.physics.Measurement` of the coils),
    the axial multipole's shape coefficients ``c_3, c_4, c_5``
    (:data:`~magfilter.physics.SHAPE_ORDERS`, scaled by ``SHAPE_SCALE``,
    prior 0 +- ``SHAPE_PRIOR``, ``c_2 = 0``: the position is the body's
    magnetic centre) are shot-level unknowns of the same passes, by the same
    elimination: their Jacobian columns are the multipole's terms
    (:func:`measurement_jacobians`), re-linearised every pass, and the
    passes use the multipole with the current coefficients; up to
    :data:`EXTRA_PASSES` more passes while a coefficient moves by more than
    half its posterior deviation.  With ``shape_test`` the passes use
    ``source`` (the dipole) and then the score test of the multipole at
    their solution decides (:func:`_shape_score`); if it asks for the
    multipole, the test's step is the first of ``passes`` more with the
    shape estimated.

    Parameters
    ----------
    shot : Shot
    ch : Channels
    x : (N, 12) array
        Starting trajectory (finite from ``first`` on), e.g. the RTS track.
    first : int
        First sample of the smoothed trajectory.
    q_accel, q_dipole : float
    cfg : Config
    source : Measurement, optional
        The filter's measurement model.
    passes : int
    p : (N, 12, 12) array, optional
        Covariance of ``x``, returned when no step is accepted.
    offsets : bool
        Estimate the coils' offsets jointly (``[ukf] smoother_offsets =
        "variables"`` in :func:`track`).
    shape : Measurement, optional
        The coils (and quadrature) of the multipole whose shape
        coefficients are estimated jointly.
    shape_test : bool
        Estimate them only if the score test at the dipole's solution asks
        for the multipole (``[model] source = "auto"``).
    offset_prior : (C,) array, optional
        With ``offsets``: the offsets' prior std (noise deviations) instead
        of :func:`smoother_offset_prior`'s (the causal batch start's, where
        nothing measured them: :class:`BatchStart`).
    rest : int, optional
        Samples from ``rest`` on are left out of the Kalman passes, as the
        weak ones are: the projectile at rest (:func:`rest_cut`).
    rest_model : {"cut", "hold"}
        With ``rest``: ``"cut"`` leaves those samples out altogether (the
        track there is the motion model's prediction); ``"hold"`` is the
        rest model (:func:`hold_at_rest`): from ``rest`` on the state is
        held (velocity and moment rate pinned at zero by a pseudo-measurement
        at ``rest``), and as a magnet at rest induces nothing, the samples'
        voltages measure the coils' offsets alone (:func:`rest_offsets`),
        which enter the offsets' elimination and the cost; where the offsets
        are not unknowns (``offsets`` false, or no column to estimate) those
        samples are left out altogether.  The cost that accepts or halves a
        pass (its ``total``) counts the samples at rest but not the
        pseudo-measurement's own term, so a pass's cost comparison does not
        see the hold (harmless while its std, :data:`REST_PSEUDO_STD`, is
        1e-4 of the scale).
    tail : {"test", "cut"}
        Where the offsets are unknowns and a pre-trigger measured them: with
        ``"test"`` the passes take the whole record, and are made again with
        ``"cut"`` (the record's tail after the signal left out, below
        :data:`TAIL_SEEN` deviations) where the offsets they give contradict
        the pre-trigger's (:func:`tail_contradicts`).

    Returns
    -------
    x, p : (N, 12), (N, 12, 12) arrays
        NaN before ``first``.
    run : FilterRun or None
        The last accepted pass's forward run (linearised about the previous
        trajectory); None if no step was accepted.  With ``offsets``, its
        ``info`` holds ``auto_smoother_offsets`` (what was done),
        ``smoother_offset_V`` and ``smoother_offset_std_V`` (C,) (the
        corrections added to the channels' offsets, and their posterior
        std; NaN for coils without usable samples).  With ``shape``:
        ``shape_c3`` .. ``shape_c5`` and their ``_std`` (m^(l-1)) and
        ``source_model`` when the shape was estimated; with ``shape_test``
        the test's ``auto_source_model``, ``auto_source_score``,
        ``auto_source_threshold`` and its one-step estimates.  Where the
        tail is tested, ``auto_smoother_tail`` says what was done and
        ``smoother_tail_chi2`` the offsets' statistic with the tail.
    """
    from ..bounds import DIFFUSE

    opts = dict(filter_options(cfg), update="iekf", iterations=1)
    p = np.full((shot.n_samples, 12, 12), np.nan) if p is None else p
    run = None
    z, mask = _whiten(shot, ch)
    weak = np.ones(shot.n_samples, bool)
    weak[first:] = np.max(np.abs(_whitened_voltages(shot, ch, x[first:], source)), axis=1) < WEAK
    if rest is not None:
        weak[rest:] = True               # at rest: noise only (rest_cut)
    held = rest is not None and rest_model == "hold"
    if held:
        # the rest model: the samples at rest measure the offsets (h = 0 there), the state is held
        rest_n, rest_sum, rest_sq = rest_offsets(z, mask, rest)
        x = held_start(x, rest)
    mask = mask & ~weak[:, None]
    nc = z.shape[1]
    sig, why = smoother_offset_prior(ch, cfg)
    if offset_prior is not None:
        sig, why = np.asarray(offset_prior, float), "the caller's"
    x_in, p_in = x, p
    # the tail is tested where the offsets are unknowns with a pre-trigger's prior (not the caller's)
    tested_tail = offsets and sig is not None and offset_prior is None and not ch.cut_after_signal
    if tested_tail and tail == "test":
        seen = np.flatnonzero(np.max(np.abs(np.where(mask, z, 0.0)), axis=1) > TAIL_SEEN)
        tested_tail = bool(seen.size) and seen[-1] + 1 > first and bool(mask[seen[-1] + 1:].any())
    tail_cut = 0
    signal_end = None                    # the first sample the cut after the signal leaves out
    cut_said = None                      # signal_cut's rule and where it cut
    if ch.cut_after_signal or (tested_tail and tail == "cut"):
        # the graph's rule (Channels.cut_after_signal: offsets not a pre-trigger's, or noise at the
        # floor): after the last sample where some channel sees the projectile (STRONG deviations),
        # the weak far field is confounded with the offsets, so those samples are left out
        # (measured on complex_manoeuvre late with offsets).  Where a pre-trigger measured them the
        # tail is left out (below TAIL_SEEN) only where, kept, it contradicted them (tail_contradicts)
        zmax = np.max(np.abs(np.where(mask, z, 0.0)), axis=1)
        if ch.cut_after_signal:
            # STRONG, or the RTS track's exit from the array where later (signal_cut)
            end, cut_said = signal_cut(shot, zmax, first, x_in, p_in, rule=cfg.ukf.signal_cut)
        else:
            strong = np.flatnonzero(zmax > TAIL_SEEN)
            end = int(strong[-1]) + 1 if strong.size and strong[-1] + 1 > first else None
        if end is not None:
            tail_cut = int(np.sum(mask[end:].any(axis=1)))
            signal_end = end if ch.cut_after_signal and tail_cut else None
            mask = mask.copy()
            mask[end:] = False
    cols = np.flatnonzero(mask[first:].any(axis=0)) if offsets and sig is not None else np.zeros(0, int)
    u = np.zeros(nc)
    u_std = np.full(nc, np.nan)
    ns = SHAPE_ORDERS.size if shape is not None else 0
    cs = np.zeros(ns)                   # the scaled shape coefficients (c / SHAPE_SCALE)
    cs_cov = np.full((ns, ns), np.nan)
    estimating = shape is not None and not shape_test
    test_info: dict = {}

    def src_of(ct: np.ndarray) -> Measurement | None:
        return shape.as_multipole(shape_vector(ct)) if estimating else source

    def total(xt: np.ndarray, ut: np.ndarray, ct: np.ndarray) -> float:
        return (trajectory_cost(shot, ch, xt, first, q_accel, q_dipole, src_of(ct), (z - ut[None], mask))
                + (float(np.sum((ut[cols] / sig[cols]) ** 2)) if cols.size else 0.0)
                + (float(np.sum((ct / SHAPE_PRIOR) ** 2)) if estimating else 0.0)
                + (float(np.sum(rest_sq - 2.0 * ut * rest_sum + rest_n * ut ** 2)) if held else 0.0))

    cost = total(x, u, cs)
    if cols.size or ns:
        f, q = transitions(shot.time[first:], q_accel, q_dipole)
        me = float(cfg.model.model_error)

    def gauss_newton(x: np.ndarray, u: np.ndarray, ct: np.ndarray, with_shape: bool) -> tuple:
        """One pass about ``x``: the smoother, then the shot-level unknowns
        (the offsets of ``cols``, and the shape with ``with_shape``)
        eliminated by their response; the proposal ``(x, p, u, c, u_std,
        shape covariance, run)``, its covariance ``p`` a function (made only
        for the accepted pass: no step reads it)."""
        s = state_scale(x[first + int(np.argmax(np.linalg.norm(x[first:, 6:9], axis=1)))])
        p0 = DIFFUSE * np.diag(s ** 2)
        zu = z - u[None]
        src = src_of(ct)
        again = run_filter(shot, q_accel, q_dipole, (first, x[first].copy(), p0), ch, **opts,
                           linearise_at=x, source=src, zmask=(zu, mask))
        pseudo = hold_at_rest(again, rest, s) if held else None
        gains = rts_gains(again, shot.time, q_accel, q_dipole)
        xn = rts_smooth(again, shot.time, q_accel, q_dipole, gains, covariance=False)[0]
        consider = None                  # the unknowns' part of the covariance (response, covariance)
        nu = cols.size
        npar = nu + (ns if with_shape else 0)
        un, cn, sd, ccov = u, ct, u_std, None
        if npar and np.all(np.isfinite(xn[first:])):
            used = (mask & ~again.rejected)[first:]
            xl = x[first:]
            m = xl.shape[0]
            hx, hj, jpl = measurement_jacobians(shot, ch, xl, src)
            rinv = 1.0 / (1.0 + (me * hx) ** 2)
            w = np.where(used, np.sqrt(rinv), 0.0)
            # the unknowns' Jacobian columns dh/dtheta: an offset raises its own coil's voltage by
            # one deviation; a shape coefficient adds its multipole term (physics.source_kernel)
            mp = shape.as_multipole(shape_vector(ct)) if with_shape else None

            def columns(jp: np.ndarray) -> np.ndarray:
                jc = np.zeros((m, nc, npar))
                jc[:, cols, np.arange(nu)] = 1.0
                if with_shape:
                    jc[:, :, nu:] = jp[:, :, SHAPE_ORDERS - 2] * SHAPE_SCALE
                return jc

            if with_shape and not estimating:           # the test's step: the passes' source is the dipole
                jpl = measurement_jacobians(shot, ch, xl, mp)[2]
            # the response S = dX/dtheta: one linear pass with the pass's own gains (the smoother
            # is linear in the measurements about this linearisation)
            if pseudo is None:
                resp = parameter_response(again, shot.time, q_accel, q_dipole, hj, np.where(used, rinv, 0.0),
                                          columns(jpl), gains)
            else:
                # the rest model's pseudo-measurement is one more update of the linear pass
                resp = parameter_response(again, shot.time, q_accel, q_dipole,
                                          *with_pseudo_rows(hj, np.where(used, rinv, 0.0), columns(jpl),
                                                            rest - first, pseudo), gains)
            if offset_prior is not None:     # the causal start's: dX/du at the window's end (Tracker._consider)
                again.info["offset_response_end"] = resp[-1, :, :nu].copy()
            lq = _scaled_cholesky(shot.time[first:], q, s)
            p0r = _process_whitened(xn[first:], f, lq, s).ravel()
            pm = np.stack([_process_whitened(resp[:, :, j], f, lq, s).ravel() for j in range(npar)], axis=1)
            if estimating:
                # the multipole's passes: H S_j + dh/dtheta_j by the Jacobians at the new trajectory
                # (one evaluation; the offsets' secant below costs one per coil, and the multipole over
                # disc coils takes ~2.5 ms a state)
                h0, hn, jpn = measurement_jacobians(shot, ch, xn[first:], src)
                b = (w[..., None] * (np.einsum("ncj,njp->ncp", hn, resp) + columns(jpn))).reshape(-1, npar)
            else:
                # H S_j by the secant of the model voltages from the new trajectory along the whole
                # response (for the offsets: measured against the central difference about x, the
                # linearisation the pass solved: straight_yaw far 0.1 %, seed 0, 0.208 mm at coverage
                # 0.87 against 0.219 at 0.81; on complex_manoeuvre late both 0.221 once the record's
                # tail is cut, which was what inflated the offsets' information there)
                h0 = _whitened_voltages(shot, ch, xn[first:], src)
                b = np.empty((h0.size, npar))
                jpn = measurement_jacobians(shot, ch, xn[first:], mp)[2] if with_shape else None
                for j in range(npar):
                    if j < nu:
                        hm = _whitened_voltages(shot, ch, xn[first:] + resp[:, :, j], src) - h0
                        hm[:, cols[j]] += 1.0
                    else:
                        # linear in the coefficient: the secant along a small step of its response,
                        # plus its own term
                        xs = xn[first:] + SHAPE_STEP * resp[:, :, j]
                        hm = ((_whitened_voltages(shot, ch, xs, src) - h0) / SHAPE_STEP
                              + jpn[:, :, SHAPE_ORDERS[j - nu] - 2] * SHAPE_SCALE[j - nu])
                    b[:, j] = (w * hm).ravel()
            r0 = (w * (zu[first:] - h0)).ravel()
            theta = np.r_[u[cols], ct if with_shape else np.zeros(0)]
            prior = np.r_[sig[cols] if nu else np.zeros(0), np.full(npar - nu, SHAPE_PRIOR)]
            info = b.T @ b + pm.T @ pm + np.diag(1.0 / prior ** 2)
            grad = b.T @ r0 - pm.T @ p0r - theta / prior ** 2
            if held and nu:
                # the samples at rest: z_c = u_c + noise on every coil (a held magnet induces nothing)
                info[np.arange(nu), np.arange(nu)] += rest_n[cols]
                grad[:nu] += rest_sum[cols] - rest_n[cols] * u[cols]
            try:
                cov = np.linalg.inv(info)
                d = cov @ grad
            except np.linalg.LinAlgError:
                cov = None
            if cov is not None and np.all(np.isfinite(d)):
                un = u.copy()
                un[cols] += d[:nu]
                sd = np.full(nc, np.nan)
                sd[cols] = np.sqrt(np.diag(cov))[:nu]
                if with_shape:
                    cn, ccov = ct + d[nu:], cov[nu:, nu:]
                xn = xn.copy()
                xn[first:] += np.einsum("nij,j->ni", resp, d)
                consider = (resp, cov)

        def pn() -> np.ndarray:
            out = rts_covariance(again, gains)
            if consider is not None:
                out[first:] += np.einsum("nic,cd,njd->nij", consider[0], consider[1], consider[0])
            return out

        again.consider = consider       # the joint posterior's low-rank part (mechanics.rts_chain)

        return xn, pn, un, cn, sd, ccov, again

    done, moved, floored = 0, False, bool(cols.size) and ch.noise_floored
    target, pending, tested, shape_taken = int(passes), None, False, False
    dipole: tuple | None = None           # the dipole's solution while the multipole is tried
    while True:
        if pending is None:
            if not (done < target or (moved and done < target + EXTRA_PASSES)):
                if not (shape_test and not tested):
                    break
                # does the shot need more than a dipole? the score test of the multipole at the
                # dipole's solution: one Gauss-Newton step of the shape with its covariance
                tested = True
                prop = gauss_newton(x, u, cs, True)
                choice, test_info = _shape_score(prop[3], prop[5])
                if choice != "multipole":
                    break
                estimating = True
                cost = total(x, u, cs)
                dipole = (x, p, run, cost, u, u_std, done)    # kept unless the multipole earns its place
                pending, target, moved = prop, done + int(passes), False
                continue
            prop = gauss_newton(x, u, cs, estimating)
        else:
            prop, pending = pending, None
        done += 1
        xn, pn, un, cn, sd, ccov, again = prop
        step, accepted = 1.0, False
        for _ in range(4):
            xt = x.copy()
            xt[first:] = x[first:] + step * (xn[first:] - x[first:])
            ut = u + step * (un - u)
            ct = cs + step * (cn - cs)
            c = total(xt, ut, ct)
            if np.isfinite(c) and c <= cost:
                accepted = True
                break
            step *= 0.5
        if not accepted:
            if estimating and shape_test and not shape_taken:
                # the test chose the multipole, but its first pass did not lower the cost: the
                # dipole's solution stays, and the track says so
                estimating = False
                test_info["auto_source_model"] += "; its first pass did not lower the cost: the dipole's solution kept"
                break
            if shape_test and not tested:
                # no further pass of the dipole lowers the cost: on to the test
                target, moved = done, False
                continue
            break
        shape_taken = shape_taken or estimating
        # the offsets (on a noise-free record) or the shape still moving by half a posterior
        # deviation: not converged, pass again
        moved = floored and bool(np.nanmax(np.abs(ut - u)[cols] / sd[cols]) > 0.5)
        if estimating and ccov is not None:
            moved = moved or bool(np.max(np.abs(ct - cs) / np.sqrt(np.diag(ccov))) > 0.5)
            cs_cov = ccov
        x, p, run, cost, u, u_std, cs = xt, pn, again, c, ut, sd, ct
    if shape_taken and dipole is not None:
        drop = dipole[3] - cost
        test_info["auto_source_cost_drop"] = drop
        lead = float(cs[0] / np.sqrt(cs_cov[0, 0])) if cs_cov[0, 0] > 0 else 0.0
        floor = c3_floor_z(float(cs[0] * SHAPE_SCALE[0]), float(np.sqrt(max(cs_cov[0, 0], 0.0)) * SHAPE_SCALE[0]))
        keep, log_bf, occam, limit = multipole_earns_place(drop, cs_cov, SHAPE_PRIOR, lead, floor_z=floor)
        test_info.update(auto_source_log_bayes_factor=log_bf, auto_source_occam=occam,
                         auto_source_drop_limit=limit, auto_source_c3_z=lead, auto_source_c3_floor_z=floor)
        if not keep:
            # the score test is a linearisation at the dipole's solution and, on a short or
            # noisy record, not chi^2 under the dipole (its process-noise prior leaves a part of
            # the motion in the residuals, which the shape coefficients absorb: 1 % far seed 16,
            # score 22.7, cost drop 18.0, the multipole's track 23.4 mm at coverage 0 against the
            # dipole's 7.3 mm at 1.00); the passes measure what the multipole gives, and it must
            # earn its place by the Bayes factor (multipole_earns_place), so the dipole's
            # solution stays, and the track says so
            shape_taken = False
            test_info["auto_source_model"] = dipole_kept(
                test_info["auto_source_score"], test_info["auto_source_threshold"],
                "at its passes' solution " + shortfall(drop, limit, occam, lead, floor))
            x, p, run, cost, u, u_std, done = dipole
    tail_info: dict = {}
    if tested_tail and run is not None and tail == "test":
        contradicts, stat, limit = tail_contradicts(u[cols], u_std[cols], sig[cols])
        said = f"chi2 {stat:.4g} {'>' if contradicts else '<='} {limit:.4g} over {cols.size} coils"
        if contradicts:
            # the weak far field after the signal, which the point dipole's chain predicts least
            # well, pulled the offsets from the pre-trigger's: complex_manoeuvre far 0.1 %, offsets
            # measured to 0.05 noise deviations moved by up to 0.41, rts 0.325 / 0.372 / 0.373 mm at
            # coverage 0.80 / 0.59 / 0.55 on seeds 0-2; with the tail cut 0.180 / 0.222 / 0.122 at
            # 1.00 / 0.96 / 1.00.  Cut wherever a pre-trigger measured them, it cost afrl_projectile
            # with its size unknown, 25 kHz, 0.301 -> 0.316 mm and complex_manoeuvre far 1 % seed 0
            # 0.944 -> 1.061 (hard_records_notes.md sessions 11-12)
            xc, pc, again = trajectory_smooth(shot, ch, x_in, first, q_accel, q_dipole, cfg, source, passes, p_in,
                                              offsets, shape, shape_test, offset_prior, rest=rest,
                                              tail="cut", rest_model=rest_model)
            if again is not None:
                cut = again.info.pop("smoother_tail_samples_cut", 0)
                again.info.update(smoother_tail_chi2=stat, auto_smoother_tail=(
                    f"left out ({cut} samples after the last one over {TAIL_SEEN:g} deviations): with it the "
                    f"offsets contradicted the pre-trigger's ({said})"))
                return xc, pc, again
            tail_info["auto_smoother_tail"] = (f"kept: the offsets contradicted the pre-trigger's ({said}), but "
                                               "no pass without the tail lowered its cost")
        else:
            tail_info["auto_smoother_tail"] = f"kept (the offsets it gives agree with the pre-trigger's: {said})"
        tail_info["smoother_tail_chi2"] = stat
    if tail == "cut":
        tail_info["smoother_tail_samples_cut"] = tail_cut
    if callable(p):
        p = p()                          # the accepted pass's covariance
    if run is not None:
        run.info.update(tail_info)
        if signal_end is not None:
            run.info["smoother_signal_end"] = signal_end
            run.info["smoother_signal_cut"] = cut_said
    if run is not None and offsets:
        run.info.update({
            "auto_smoother_offsets": (f"variables of the smoother ({cols.size} coils, prior: {why}; {done} passes)"
                                      if cols.size else why if sig is None
                                      else "none (no coil with usable samples)"),
            "smoother_offset_V": np.where(np.isin(np.arange(nc), cols), u * ch.noise, np.nan),
            "smoother_offset_std_V": u_std * ch.noise})
    if run is not None and shape is not None:
        run.info.update(test_info)
        if shape_taken:
            run.info["source_model"] = "multipole"
            run.info["smoother_shape_passes"] = done
            c_est, c_std = shape_vector(cs)[SHAPE_ORDERS - 2], np.sqrt(np.diag(cs_cov)) * SHAPE_SCALE
            for i, order in enumerate(SHAPE_ORDERS):
                run.info[f"shape_c{order}"], run.info[f"shape_c{order}_std"] = float(c_est[i]), float(c_std[i])
    return x, p, run


TAIL_PROBABILITY = 0.999
"""Quantile of chi-square (one degree of freedom a coil) over which the
offsets the smoother's passes give with the record's tail contradict the
pre-trigger's (:func:`tail_contradicts`)."""


def after_signal(x: np.ndarray, p: np.ndarray, x_rts: np.ndarray, p_rts: np.ndarray, end: int | None,
                 rest: int | None = None) -> tuple[np.ndarray, np.ndarray, str]:
    """rts's track after the last sample where some channel sees the
    projectile strongly: where the Gauss-Newton passes left those samples
    out (:attr:`Channels.cut_after_signal <magfilter.preprocess.Channels.cut_after_signal>`:
    offsets no pre-trigger measured), their trajectory there is the motion
    model's prediction from sample ``end - 1`` alone, which does not follow a
    deceleration after it (sand_target late 1 %: the last strong sample is
    inside the array, and the prediction was off by 39 mm at its end and
    1.3 m at the record's, at coverage 0.66).  The first RTS pass (``x_rts``,
    ``p_rts``) took those samples with the first pass's offsets, whose error
    its measurement noise carries: from ``end`` on (up to ``rest``, where
    the rest model holds the state) the track is that pass's.

    Parameters
    ----------
    x, p : (N, 12), (N, 12, 12) arrays
        The passes' track.
    x_rts, p_rts : (N, 12), (N, 12, 12) arrays
        The first RTS pass's track (finite where ``x`` is).
    end : int or None
        The first sample the passes left out after the signal (their
        ``smoother_signal_end``); None where they kept the tail.
    rest : int, optional
        The rest cut's sample.

    Returns
    -------
    x, p : arrays
        The track, copies where changed.
    said : str
        The ``auto_smoother_after_signal`` text.
    """
    if end is None:
        return x, p, "the passes' (no cut after the signal)"
    stop = x.shape[0] if rest is None else max(int(rest), end)
    x, p = x.copy(), p.copy()
    x[end:stop], p[end:stop] = x_rts[end:stop], p_rts[end:stop]
    return x, p, (f"the first RTS pass's from sample {end} to {stop} (the passes left out the samples after the "
                  "signal, [ukf] signal_cut: their track there is the motion model's prediction)")


def tail_contradicts(shift: np.ndarray, post_std: np.ndarray, prior_std: np.ndarray) -> tuple[bool, float, float]:
    """Whether the offsets' corrections the smoother estimated (``shift``,
    noise deviations, about the pre-trigger's measurement, whose std is
    ``prior_std``) contradict that measurement.

    Where both are right, each correction is the difference of two
    estimates of one offset, the posterior's (std ``post_std``) nested in
    the prior's, so its variance is ``prior_std**2 - post_std**2``; the sum
    of the squared standardised corrections is chi-square with one degree
    of freedom a coil (those whose posterior is narrower than the prior).

    Returns
    -------
    contradicts : bool
        The sum over the :data:`TAIL_PROBABILITY` quantile.
    stat, limit : float
        The sum and the quantile.
    """
    var = prior_std ** 2 - post_std ** 2
    use = np.isfinite(shift) & np.isfinite(var) & (var > 0)
    if not use.any():
        return False, 0.0, float("inf")
    stat = float(np.sum(shift[use] ** 2 / var[use]))
    limit = float(chi2.ppf(TAIL_PROBABILITY, int(use.sum())))
    return stat > limit, stat, limit


SHAPE_STEP = 1e-3
"""Step (scaled shape units, :data:`magfilter.physics.SHAPE_SCALE`) of the
secant along a shape coefficient's response in :func:`trajectory_smooth`:
small, so the column is the Gauss-Newton tangent at the new trajectory."""

SHAPE_LEAD_DEVIATIONS = 5.0
"""How many posterior deviations from 0 the multipole's leading shape
coefficient ``c_3`` must be (:func:`multipole_earns_place`).  Not a
chi-square quantile: on point-dipole process-model shots the tests'
statistics are not chi-square (1 % far, 200 shots, rts: 5 of 122 over
the 0.999 quantile, seed 16's motion 12 of 40 noise draws), and there
the multipole's c_3 reached 3.8 and 4.6 deviations (seeds 68 and 127;
seed 68's multipole 2.80x the bound at coverage 0, the dipole's 1.57x at
1.00); the finite AFRL bodies at 1 % have 8.3-9.6 (the nosed body, rts,
seeds 3, 5, 7) to 17-25 (the uniform 200 and 150 mm bodies)."""

SHAPE_BAYES_FACTOR = 1000.0
"""The Bayes factor the multipole must reach against the dipole once its
passes have run (:func:`multipole_earns_place`; "decisive" on Jeffreys'
scale).  Under the dipole the exact Bayes factor, averaged over the
prior, reaches ``K`` with probability at most ``1/K``; its Laplace
approximation on one motion need not (1 % far seed 16: the graph's
``2 ln B`` is 28.6 on a point dipole), hence the c_3 requirement
(:data:`SHAPE_LEAD_DEVIATIONS`)."""


def multipole_earns_place(drop: float, shape_cov: np.ndarray, prior_std: float, lead_z: float,
                          factor: float = SHAPE_BAYES_FACTOR,
                          floor_z: float = np.inf) -> tuple[bool, float, float, float]:
    """Whether the multipole replaces the dipole once its passes have run:
    its Bayes factor against the dipole (Laplace approximation at the two
    solutions) exceeds ``factor``, its leading shape coefficient ``c_3`` is
    determined, and ``c_3`` is one a projectile can have.

    ``2 ln B = drop - ln det(P0 S^-1)``: the cost drop (-2 log posterior,
    the dipole's minus the multipole's) less the shape coefficients' Occam
    term, the log ratio of their prior covariance ``P0 = prior_std^2 I`` to
    their posterior ``S`` (the trajectory's own term, the same model on both
    sides, is left out).  A fixed chi-square threshold on the drop ignores
    how little the data determine the shape: on a short 1 % record two of
    the three coefficients are barely narrower than their prior.

    ``c_3`` (the body's axial spread, ``L^2/4 - 3 D^2/16`` for a uniform
    cylinder) is the multipole's leading term: a finite body shows itself
    there first (the AFRL bodies at 1 %: 8-25 deviations; c_4 and c_5 0-3),
    and a body whose c_3 vanishes (``L ~ 0.87 D``) is squat, with higher
    terms smaller still.  On the process-model shots where the score test
    misjudges a point dipole the drop comes from c_4 (a fore-aft
    asymmetry) with c_3 undetermined, the shape absorbing a part of the
    motion that the process-noise prior leaves in the residuals; so ``c_3``
    must differ from 0 by more than :data:`SHAPE_LEAD_DEVIATIONS`.

    Nor may ``c_3`` lie more than :data:`SHAPE_LEAD_DEVIATIONS` below
    :func:`magfilter.physics.c3_floor`, the least ``c_3`` of a body that fits
    through the gun's bore: a shape no projectile can have is no evidence
    for a body, but for a misfit of the dipole's solution that the shape
    coefficients absorb (eight-sensor sand_stop, a point dipole, at 1 %:
    seed 0's multipole at the configured q_dipole has ``c_3 = -7.3e-3
    m^2``, ``-3 D^2/8`` of a body 140 mm wide, 9.7 deviations from 0 with
    a cost drop of 182, gained in the samples after the projectile came to
    rest; its track's c2 error was 42.6 % RMS over seeds 0-4, the dipole's
    5.0 %).

    Parameters
    ----------
    drop : float
        Cost of the dipole's solution minus the multipole's.
    shape_cov : (k, k) array
        Posterior covariance of the scaled shape coefficients.
    prior_std : float
        Their prior std (the same units).
    lead_z : float
        ``c_3`` over its posterior std.
    factor : float
        The Bayes factor to reach.
    floor_z : float
        ``c_3`` less :func:`magfilter.physics.c3_floor`, over its posterior
        std (default: no floor).

    Returns
    -------
    keep : bool
    log_bf : float
        ``2 ln B``.
    occam : float
        ``ln det(P0 S^-1)``.
    limit : float
        The drop the multipole needed: ``occam + 2 ln factor``.
    """
    cov = np.asarray(shape_cov, float)
    sign, logdet = np.linalg.slogdet(cov) if np.all(np.isfinite(cov)) else (0.0, np.nan)
    if not sign > 0:
        return False, float("nan"), float("nan"), float("nan")
    occam = float(cov.shape[0] * np.log(prior_std ** 2) - logdet)
    limit = occam + 2.0 * float(np.log(factor))
    log_bf = float(drop) - occam
    return (bool(drop > limit and abs(float(lead_z)) > SHAPE_LEAD_DEVIATIONS
                 and not float(floor_z) < -SHAPE_LEAD_DEVIATIONS), log_bf, occam, limit)


def c3_floor_z(c3: float, c3_std: float) -> float:
    """``c_3`` (m^2) less :func:`magfilter.physics.c3_floor`, over its std
    (``floor_z`` of :func:`multipole_earns_place`; +inf without a std)."""
    return float((c3 - c3_floor()) / c3_std) if c3_std > 0 else float("inf")


def below_floor(floor_z: float) -> str:
    """What the track says where ``c_3`` lies ``-floor_z`` deviations below
    :func:`magfilter.physics.c3_floor` (:func:`shortfall`'s clause)."""
    return (f"c3 is {-floor_z:.3g} deviations below {c3_floor():.3g} m^2, the least of a body that fits "
            "through the gun's bore (physics.c3_floor)")


def shortfall(drop: float, limit: float, occam: float, lead_z: float, floor_z: float = np.inf) -> str:
    """What the multipole missed where :func:`multipole_earns_place` refused
    it, for the track's ``auto_source_model`` (``limit`` and ``occam`` are
    NaN where the shape's covariance was not finite and positive definite)."""
    out = []
    if float(floor_z) < -SHAPE_LEAD_DEVIATIONS:
        out.append(below_floor(floor_z))
    if not np.isfinite(limit):
        out.append(f"the Bayes factor could not be computed (the cost fell by {drop:.4g}, but the shape's "
                   "posterior covariance is not finite and positive definite)")
    elif not drop > limit:
        out.append(f"the cost fell by only {drop:.4g}, not more than {limit:.4g} (the shape's Occam term "
                   f"{occam:.4g} + 2 ln {SHAPE_BAYES_FACTOR:g})")
    if not abs(lead_z) > SHAPE_LEAD_DEVIATIONS:
        out.append(f"c3 is {lead_z:.3g} deviations from 0, not more than {SHAPE_LEAD_DEVIATIONS:g}")
    return " and ".join(out)


def dipole_kept(score: float, threshold: float, why: str) -> str:
    """The track's ``auto_source_model`` where the score test asked for the
    multipole (``score`` over ``threshold``) and ``why`` (what the multipole
    missed, e.g. :func:`shortfall`'s text) kept the dipole: rts's and the
    graph's."""
    return (f"dipole (the score test asked for the multipole ({score:.4g} > {threshold:.4g}), but {why}: "
            "the dipole's solution kept)")


SHAPE_TEST_PROBABILITY = 0.999
"""The source-model test's level (as the graph's): the multipole replaces
the dipole when the score statistic exceeds this quantile of chi^2 with one
degree of freedom per shape coefficient."""


def _shape_score(step: np.ndarray, cov: np.ndarray | None) -> tuple[str, dict]:
    """The score test of the multipole from one Gauss-Newton step ``step``
    of the scaled shape coefficients at the dipole's solution, and its
    covariance: ``step' cov^-1 step``, chi^2 with one degree of freedom per
    coefficient under the dipole; the choice and the track attrs."""
    if cov is None or not np.all(np.isfinite(cov)):
        return "dipole", {"auto_source_model": "dipole (the score test of the multipole could not be solved)"}
    stat = float(step @ np.linalg.solve(cov, step))
    limit = float(chi2.ppf(SHAPE_TEST_PROBABILITY, step.size))
    choice = "multipole" if stat > limit else "dipole"
    info = {"auto_source_model": f"{choice} (score test of the multipole's shape coefficients at the dipole's "
                                 f"solution: {stat:.4g} {'>' if stat > limit else '<='} {limit:.4g}, chi2_"
                                 f"{step.size} {SHAPE_TEST_PROBABILITY:g})",
            "auto_source_score": stat, "auto_source_threshold": limit}
    std = np.sqrt(np.diag(cov)) * SHAPE_SCALE
    for i, order in enumerate(SHAPE_ORDERS):
        info[f"auto_source_shape_c{order}"] = float(step[i] * SHAPE_SCALE[i])
        info[f"auto_source_shape_c{order}_std"] = float(std[i])
    return choice, info


REVERSE = np.r_[[1.0] * 3, [-1.0] * 3, [1.0] * 3, [-1.0] * 3]
"""Time reversal of the state: position and moment stay, their rates change sign."""


def extend_backward(shot: Shot, ch, x: np.ndarray, p: np.ndarray, k0: int, q_accel: float, q_dipole: float,
                    cfg: Config, source: Measurement | str | None = "auto"
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict]:
    """Smoothed estimates before the filter's first sample, by a UKF run
    backward in time from the smoothed state at ``k0`` down to the trigger.

    Reversing time keeps position and moment, flips velocity and dipole rate,
    and flips the sign of every voltage (``V`` is linear in the rates); the
    same filter then runs on the reversed record, starting from the smoothed
    estimate at ``k0`` predicted one step back (so no sample is used twice).
    The estimate at ``k < k0`` is then conditioned on the samples from ``k`` to
    the end: all but the weak ones before ``k``, where the projectile is
    farther away.  ``source`` is the filter's measurement model
    (:func:`source_model`; ``"auto"``: chosen from ``cfg`` and the smoothed
    positions).

    Returns
    -------
    x, p : the smoothed arrays with samples ``trigger .. k0-1`` filled in
    extended : (N,) bool array, the samples filled in
    info : dict, ``backward_samples`` and ``backward_gated``
    """
    import dataclasses

    from ..models import process_noise, transition

    n = shot.n_samples
    start = max(int(ch.trigger), 0)
    extended = np.zeros(n, bool)
    if k0 - start < 1:
        return x, p, extended, {"backward_samples": 0}
    if isinstance(source, str):
        source = source_model(shot, cfg, x[k0:, :3])[0]
    rev = slice(None, start - 1 if start > 0 else None, -1)        # samples n-1 .. start
    rshot = Shot(-shot.time[rev], -shot.voltage[rev], shot.coils, noise_std=shot.noise_std, source=shot.source)
    rch = dataclasses.replace(ch, offset=-ch.offset, saturated=ch.saturated[rev], spikes=ch.spikes[rev])
    kr = n - 1 - k0
    dt = float(shot.time[k0] - shot.time[k0 - 1])
    f = transition(dt)
    xr = REVERSE * x[k0]
    pr = REVERSE[:, None] * p[k0] * REVERSE[None]
    run = run_filter(rshot, q_accel, q_dipole, (kr + 1, f @ xr, f @ pr @ f.T + process_noise(dt, q_accel, q_dipole)),
                     rch, **filter_options(cfg), source=source)
    x, p = x.copy(), p.copy()
    idx = np.arange(kr + 1, rshot.n_samples)
    orig = n - 1 - idx
    x[orig] = REVERSE * run.x[idx]
    p[orig] = REVERSE[:, None] * run.p[idx] * REVERSE[None]
    extended[orig] = True
    return x, p, extended, {"backward_samples": int(idx.size), "backward_gated": int(run.rejected.sum())}


def divergence_flags(run: FilterRun, window: int, prob: float = 0.999) -> np.ndarray:
    """Samples where the windowed NIS sum exceeds its chi-square bound (at
    probability ``prob``): innovations larger than the filter expects, a
    diverging filter.  (NIS below its bound means a conservative filter, for
    example a process noise larger than the shot needs; that is reported as
    ``mean_nis_per_channel``, not flagged.)

    Returns
    -------
    (N,) bool array
    """
    nis = np.nan_to_num(run.nis, nan=0.0)
    dof = run.n_used.astype(float)
    ok = run.processed & (dof > 0)
    flags = np.zeros(nis.size, bool)
    if ok.sum() < window:
        return flags
    cs_n = np.convolve(np.where(ok, nis, 0.0), np.ones(window), "same")
    cs_d = np.convolve(np.where(ok, dof, 0.0), np.ones(window), "same")
    hi = chi2.ppf(prob, np.maximum(cs_d, 1))
    full = np.convolve(ok.astype(float), np.ones(window), "same") >= window
    return full & (cs_n > hi)


def seen_samples(shot: Shot, ch) -> np.ndarray:
    """(N,) bool: the samples where some channel exceeds 20 noise deviations
    (the projectile is seen; the long flight far from the array says little
    about the motion inside it)."""
    return np.nan_to_num(np.nanmax(np.abs((shot.voltage - ch.offset) / ch.noise), axis=1)) > 20.0


def innovation_loglik(run: FilterRun, seen: np.ndarray, gate: float) -> float:
    """The filter's log-likelihood, a sum of ``log N(y; 0, S)`` over the
    ``seen`` samples, less ``gate^2 / 2`` per gated channel value (a
    rejected channel removes its term: the gate must not buy likelihood)."""
    return float(np.nansum(run.loglik[seen]) - 0.5 * gate ** 2 * float(run.rejected.sum()))


RTS_Q_DIPOLE_FLOOR = Q_DIPOLE_POINT_FLOOR
"""The lowest ``q_dipole`` (A^2 m^4/s^3) rts's walk tries where its track
stops inside the target: the graph's floor for a point dipole
(:data:`magfilter.estimators.graph.Q_DIPOLE_RANGE`, measured on
straight_yaw, graph_noise.md)."""


def stops_inside(shot: Shot, run: FilterRun, q_accel: float, q_dipole: float) -> bool:
    """Whether the RTS pass of ``run`` comes to rest between the target
    planes: its smoothed means cross the entry plane, not the exit plane,
    and have at least 8 samples inside after the entry (as
    :func:`magfilter.mechanics.drag_law`'s ``stopped_inside``, without its
    covariances and fit, which before session 12 were computed here and
    again by :func:`track`)."""
    from .. import mechanics as mech

    if shot.entry_x is None or shot.exit_x is None:
        return False
    xs = rts_smooth(run, shot.time, q_accel, q_dipole, covariance=False)[0]
    valid = run.processed & np.all(np.isfinite(xs), axis=1)
    ent = mech.crossings(xs[:, 0], valid, shot.entry_x)
    if ent.size == 0 or mech.crossings(xs[:, 0], valid, shot.exit_x).size:
        return False
    inside = valid & (xs[:, 0] > shot.entry_x) & (xs[:, 0] < shot.exit_x) & (np.arange(shot.n_samples) > ent[0])
    return int(inside.sum()) >= 8


REST_KEPT = 1e-3
"""Time (s) after a track comes to rest inside the target
(:func:`magfilter.mechanics.rest_start`) that rts's passes keep moving
freely; from there ``[ukf] smoother_rest = "hold"`` (the default since
session 13) holds the state at rest (velocity and moment rate 0,
:func:`hold_at_rest`) and takes the later samples as the offsets'
measurement (:func:`rest_offsets`), ``"cut"`` leaves them out.  The rule:
a magnet at rest induces nothing, so those samples can tell only the
offsets; left in a moving model, their fit biased the state.  Against the
cut (sand_stop 1 %, rts, seeds 0-19) the hold's depth error RMS is 1.34 ->
0.91 mm (eight sensors) and 2.08 -> 1.53 mm (ten), the ten-sensor depth
coverage 85 -> 100 % and c0's 90 -> 95 %; at 0.1 % (seeds 0-9) 0.12 -> 0.10
and 0.18 -> 0.15 mm; the graph likewise (benchmarks/results/mechanics.md,
session 13).  A magnet at rest
induces no voltage: those samples are noise, and their fit moved the state
the voltages do not see there (sand_stop at 1 %, eight sensors, seed 4:
the position 20 mm = 12 std past the stop, a coil's offset 13 std; ten
sensors, seed 0: the moment 0.45 A m^2 = 8.5 std high) and the drag law's
depth with it (7.2 std long; ten sensors -3.6 std).  Cut 1 ms after the
stop: +1.9 and -2.2 std; over seeds 0-19 at 1 % the depth's 95 % interval
covers the truth 100 % (eight) and 85 % (ten), c0's 95 % and 90 %
(benchmarks/results/mechanics.md, session 12).  Measured against 0.5 and
2 ms (session 15, rts, sand_stop 1 %, seeds 0-9, hold): c0, c2 and the
entry speed barely move (z RMS within 0.08), the law's depth error RMS is
1.14 / 1.17 / 1.30 mm (eight sensors) and 1.65 / 1.71 / 1.74 mm (ten) for
0.5 / 1 / 2 ms; the held track's own depth 1.35 / 1.40 / 1.90 and 1.68 /
2.63 / 3.56 mm, its std 1.22 / 1.34 / 1.58 and 1.97 / 2.34 / 3.13 mm:
shorter is better for the held position; not yet taken (10 seeds, the
graph not run at 0.5 ms)."""


def rest_cut(shot: Shot, x: np.ndarray, p: np.ndarray, valid: np.ndarray, what: str = "the passes",
             model: str = "cut") -> tuple[int | None, str]:
    """The first sample rts's passes (and the graph) leave out where the
    track comes to rest inside the target (:data:`REST_KEPT` after
    :func:`magfilter.mechanics.rest_start`), None where it does not; and the
    ``auto_smoother_rest`` text (``what`` names who leaves them out;
    ``model`` the ``[ukf] smoother_rest`` value: ``"hold"``, the rest model,
    holds the track at rest from there and takes those samples' voltages
    as the offsets' measurement, :func:`trajectory_smooth`)."""
    from .. import mechanics as mech

    k = mech.rest_start(x, p, valid, shot.entry_x, shot.exit_x)
    if k is None:
        return None, "all samples kept (the track does not come to rest inside the target)"
    cut = int(np.searchsorted(shot.time, shot.time[k] + REST_KEPT * (1.0 - 1e-9)))
    if cut >= shot.n_samples:
        return None, (f"all samples kept (at rest from {1e3 * shot.time[k]:.4g} ms, less than "
                      f"{1e3 * REST_KEPT:g} ms before the record ends)")
    if model == "hold":
        return cut, (f"held at rest from sample {cut} ({1e3 * shot.time[cut]:.4g} ms) in {what} (velocity and moment "
                     f"rate 0; those samples' voltages measure the offsets where they are unknowns, else "
                     f"are left out): the track is at rest from "
                     f"{1e3 * shot.time[k]:.4g} ms (sample {k}), {1e3 * REST_KEPT:g} ms moving freely; [ukf] "
                     f"smoother_rest = hold")
    return cut, (f"samples from {cut} ({1e3 * shot.time[cut]:.4g} ms) left out of {what}: the track is at rest "
                 f"from {1e3 * shot.time[k]:.4g} ms (sample {k}), {1e3 * REST_KEPT:g} ms kept; [ukf] smoother_rest "
                 f"= cut")


REST_PSEUDO_STD = 1e-4
"""Std of the rest model's zero-velocity and zero moment-rate
pseudo-measurement (:func:`hold_at_rest`), in units of the state's scale
(:func:`magfilter.models.state_scale`: at least 10 m/s, ``|m| 1000/s``)."""

AT_REST = np.r_[3:6, 9:12]
"""The state components a magnet at rest holds at zero: velocity and moment rate."""


def rest_offsets(z: np.ndarray, mask: np.ndarray, rest: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """What the samples at rest (from ``rest`` on) say about each coil's
    offset correction ``u_c`` (whitened units) under the rest model: a
    magnet at rest induces nothing, so ``z_kc = u_c + noise``.  Returns the
    count, sum and sum of squares of the usable whitened voltages per coil
    (C,) each: their cost is ``sum_k (z_kc - u_c)^2 = sq - 2 u sum + n u^2``."""
    use = mask[rest:]
    zr = np.where(use, z[rest:], 0.0)
    return use.sum(axis=0).astype(float), zr.sum(axis=0), (zr ** 2).sum(axis=0)


def held_start(x: np.ndarray, rest: int) -> np.ndarray:
    """A trajectory held at rest from sample ``rest`` on: the state there
    with zero velocity and moment rate (the rest model's start for
    :func:`trajectory_smooth`'s passes)."""
    out = x.copy()
    hold = x[rest].copy()
    hold[AT_REST] = 0.0
    out[rest:] = hold
    return out


def hold_at_rest(run: FilterRun, rest: int, scale: np.ndarray) -> np.ndarray:
    """The rest model in a filter run (in place): at sample ``rest`` the
    pseudo-measurement ``v = 0, dm/dt = 0`` (std :data:`REST_PSEUDO_STD`
    of ``scale``), and from there on the state held (each later prior and
    posterior the same), so that the RTS smoother ends on a projectile at
    rest; the samples at rest must be masked in the run (their voltages
    measure only the offsets: :func:`rest_offsets`).

    Returns
    -------
    (6, 12) array
        The pseudo-measurement's whitened Jacobian (per SI unit of the state),
        for :func:`with_pseudo_rows`.
    """
    k = int(rest)
    hs = np.zeros((AT_REST.size, 12))
    hs[np.arange(AT_REST.size), AT_REST] = 1.0 / REST_PSEUDO_STD      # scaled coordinates
    xs, ps = run.x[k] / scale, run.p[k] / np.outer(scale, scale)
    gain = np.linalg.solve(hs @ ps @ hs.T + np.eye(AT_REST.size), hs @ ps).T
    a = np.eye(12) - gain @ hs
    xn = (xs - gain @ (hs @ xs)) * scale
    pn = (a @ ps @ a.T + gain @ gain.T) * np.outer(scale, scale)
    pn = 0.5 * (pn + pn.T)
    run.x[k:], run.p[k:] = xn, pn
    run.x_prior[k + 1:], run.p_prior[k + 1:] = xn, pn
    return hs / scale[None, :]


def with_pseudo_rows(jac: np.ndarray, weight: np.ndarray, columns: np.ndarray, k: int, rows: np.ndarray
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`parameter_response`'s ``jac``, ``weight`` and ``columns``
    with the rest model's pseudo-measurement (``rows``, (R, 12) whitened,
    from :func:`hold_at_rest`) as R more channels at sample ``k`` (of the
    response's samples), where no shot parameter enters."""
    m, c, _ = jac.shape
    r = rows.shape[0]
    ja = np.zeros((m, c + r, 12))
    ja[:, :c] = jac
    ja[k, c:] = rows
    wa = np.zeros((m, c + r))
    wa[:, :c] = weight
    wa[k, c:] = 1.0
    ca = np.zeros((m, c + r, columns.shape[2]))
    ca[:, :c] = columns
    return ja, wa, ca


def stop_q_dipole(shot: Shot, cfg: Config, ch=None, ch_info: dict | None = None,
                  first: tuple[float, float] | None = None) -> tuple[float, dict, tuple | None]:
    """``[ukf] q_dipole_select = "auto"`` where rts's track stops inside the
    target: ``q_dipole`` by the filter's innovation likelihood
    (:func:`innovation_loglik`), decades down from ``[model] q_dipole`` while
    it rises, not below :data:`RTS_Q_DIPOLE_FLOOR`.  Near rest the voltages
    fix only the product of moment and speed, and a loose moment trades its
    magnitude for the speed (benchmarks/results/mechanics.md, session 9).

    Parameters
    ----------
    shot : Shot
    cfg : Config
    ch, ch_info
        As :func:`filter_shot`'s.
    first : (float, float), optional
        The configured value's log likelihood, already known (not run again).

    Returns
    -------
    q_dipole : float
    info : dict
        ``auto_q_dipole`` (what was tried, log likelihood against the chosen),
        ``q_dipole_tried`` and ``q_dipole_log_likelihood`` (arrays).
    result : tuple or None
        :func:`filter_shot`'s return at the chosen value (None where that is
        ``first``'s, which this function did not run).
    """
    q = float(cfg.model.q_dipole)
    tried: list[tuple[float, float]] = [first] if first is not None else []
    runs: dict[float, tuple] = {}
    if first is not None:
        q /= 10.0
    while q >= RTS_Q_DIPOLE_FLOOR * (1.0 - 1e-9):
        got = filter_shot(shot, cfg.replace(model={"q_dipole": q}), False, ch, ch_info)
        tried.append((q, innovation_loglik(got[0], seen_samples(shot, got[3].with_offset_noise()),
                                           float(cfg.ukf.gate))))
        if tried[-1][1] > max((e for _, e in tried[:-1]), default=-np.inf):
            runs = {q: got}              # only the best run so far is kept (a run holds the whole record)
        if len(tried) > 1 and not tried[-1][1] > tried[-2][1]:
            break
        q /= 10.0
    best = max(tried, key=lambda t: t[1])
    rows = ", ".join(f"{t:.2g}: {e - best[1]:+.1f}" for t, e in sorted(tried))
    return best[0], {"auto_q_dipole": (f"{best[0]:.3g} A^2 m^4/s^3 (the track stops inside the target: maximum "
                                       f"innovation likelihood, decades down from the configured "
                                       f"{tried[0][0]:.3g}, not below {RTS_Q_DIPOLE_FLOOR:.3g}; log likelihood "
                                       f"against the chosen: {rows}; q_dipole_select = auto)"),
                     "q_dipole_tried": np.array([t for t, _ in tried]),
                     "q_dipole_log_likelihood": np.array([e - best[1] for _, e in tried])}, runs.get(best[0])


def estimate_process_noise(shot: Shot, init: tuple, ch, cfg: Config, progress: bool = False,
                           source: Measurement | None = None) -> tuple[float, float, dict]:
    """Maximum innovation likelihood for ``(q_accel, q_dipole)``.

    A Nelder-Mead search over ``log10 q`` of the filter's log-likelihood
    (a sum of ``log N(y; 0, S)`` over the samples where some channel exceeds
    20 noise deviations), started from the configured values.  Each
    evaluation is one fast filter pass.
    """
    from scipy.optimize import minimize
    from tqdm import tqdm

    u = cfg.ukf
    opts = filter_options(cfg)
    bar = tqdm(desc="estimating q", unit="pass", disable=not progress, leave=False)

    # only samples where the projectile is seen: the long flight far from the
    # array says little about the motion inside it and would pull q down
    seen = seen_samples(shot, ch)

    def negll(lq: np.ndarray) -> float:
        bar.update(1)
        ll = innovation_loglik(run_filter(shot, 10 ** lq[0], 10 ** lq[1], init, ch, **opts, source=source),
                               seen, u.gate)
        return -ll if np.isfinite(ll) else 1e300

    x0 = np.log10([cfg.model.q_accel, cfg.model.q_dipole])
    res = minimize(negll, x0, method="Nelder-Mead",
                   options={"xatol": 0.05, "fatol": 0.5, "maxfev": 80, "initial_simplex":
                            np.array([x0, x0 + [1.0, 0.0], x0 + [0.0, 1.0]])})
    bar.close()
    qa, qd = 10 ** res.x
    return float(qa), float(qd), {"q_estimated": True, "q_passes": int(res.nfev)}


RECOVER_PROB = 1.0 - 1e-9
"""The chi-square probability a trailing NIS window must exceed for a re-seed
(far beyond :func:`divergence_flags`' 0.999: a re-seed costs a pointwise
seed, and a filter a little outside its bounds for a few samples, as at a
high sampling rate with biased offsets, is flagged but not lost)."""


def _window_divergence(ok: np.ndarray, nis: np.ndarray, used: np.ndarray, window: int, prob: float) -> int | None:
    """The first sample whose trailing ``window`` samples (all of them
    ``ok``) have a NIS sum above its chi-square bound at ``prob`` (degrees
    of freedom: the channels ``used``); None if there is none.

    Parameters
    ----------
    ok : (N,) bool array
        The samples that count (processed, some channel used, NIS finite).
    nis, used : (N,) arrays
    window : int
    prob : float
    """
    if ok.sum() < window:
        return None
    cn, cd, cc = np.cumsum(np.where(ok, nis, 0.0)), np.cumsum(np.where(ok, used, 0.0)), np.cumsum(ok)
    k = np.arange(window, ok.size)
    bad = (cc[k] - cc[k - window] >= window) & (cn[k] - cn[k - window]
                                                > chi2.ppf(prob, np.maximum(cd[k] - cd[k - window], 1)))
    return int(k[np.argmax(bad)]) if bad.any() else None


def first_divergence(run: FilterRun, window: int, prob: float = 0.999) -> int | None:
    """The first sample whose trailing window of ``window`` processed samples
    has a NIS sum above its chi-square bound (at ``prob``): the causal form of
    :func:`divergence_flags`.  None if there is none."""
    ok = run.processed & (run.n_used > 0) & np.isfinite(run.nis)
    return _window_divergence(ok, run.nis, run.n_used, window, prob)


def reseed(shot: Shot, ch, cfg: Config, start: int, source: Measurement | None = None
           ) -> tuple[int, np.ndarray, np.ndarray] | None:
    """A new seed at or after sample ``start``: with ``[seed] start =
    "batch"`` the batch start over a window sliding on from ``start``
    (:func:`scan_start`, the samples from ``start`` on only), else (or when
    it finds none) the pointwise seed of
    :func:`~magfilter.estimators.seed.initial_state` with its search
    starting there (the whole record's channels and flux); None if neither
    finds one."""
    import dataclasses

    from ..data import MagfilterError

    after = dataclasses.replace(ch, trigger=int(start))
    if cfg.seed.start == "batch":
        got = scan_start(shot, after, cfg, source)
        if got is not None:
            return got[0]
    try:
        k, x, p, _ = initial_state(shot, cfg, after)
    except MagfilterError:
        return None
    return k, x, p


OFFSET_START_STD = 1.0 / 3.0
"""The batch start with the offsets as unknowns (:class:`BatchStart`) is
accepted only below this fraction of ``[seed] start_position_std``: the
filter then takes its offsets as exact, and a start at 3 mm has offsets
off by 2-4 of their std (straight_yaw late with offsets, 0.1 %, seed 0)."""

START_OFFSETS_INFLATION = 3.0
"""The factor on the std of the offsets the batch start estimates (:class:`BatchStart`
with ``offsets``, where nothing measured them) that the :class:`Tracker`'s
filter carries (in its noise, and in the published covariances through
:meth:`Tracker._consider`).  The fit's Gauss-Newton covariance is right
locally (a half-deviation step of one offset raises the profile cost as
its curvature says, to 1 %) but not along the valley where the far
field's range, the moment's magnitude and the offsets trade: on
complex_manoeuvre late with offsets, 0.1 %, seeds 0-2, the accepted
start's offsets were 1.9-2.5 of their std off (rms over the 24 coils, up
to 5.7), the same over noise draws (5 draws on seed 0: bias 1-2.4 noise
deviations on the near coils, spread 0.1-0.2), and the fit with the true
offsets costs only 28 more (-2 log posterior) than the estimate, against
a Mahalanobis distance over 50; 1.1-1.4 on straight_yaw late (seeds 1,
2).  The filter took them as exact within that std: 1.95-2.62 mm at
coverage 0-0.37, and re-seeded after the array (hard_records_notes.md,
session 12).  Held out (seeds 3-5, 43d0691) the factor does not
generalise: complex_manoeuvre's ratio was 3.38 / 1.26 / 1.12 (x3: 1.13 /
0.42 / 0.37), its late offsets/all rows 3.19 / 2.82 mm at coverage 0.74 /
0.28 on seed 3 and 1.00 on seeds 4-5, and straight_yaw / sand_target
(ratio 0.60-1.36) at 1.00 on every held-out row.  Where the filter carries
the offsets as states (``[ukf] offset_states``; ``auto``'s choice for
``track``'s whole-record run on these records) the factor does not apply:
that filter starts from the fit's joint covariance
(:data:`OFFSET_STATES_INFLATION`) and corrects the offsets as the array's
samples arrive; it stays for the running Tracker (stream) and ``off``."""

FAR_FIELD_REFITS = 4
"""Refits of the causal start about the pre-trigger's offsets less the far
field predicted from the previous fit (:meth:`BatchStart._far_field_refit`)."""

START_PROB = 0.999
"""The batch start's fit is consistent when its cost (whitened residuals and
process-noise terms) stays below the chi-square bound at this probability."""


def _cv_fill(times: np.ndarray, x: np.ndarray, lo: int, hi: int) -> np.ndarray:
    """``x`` (N, 12) with its NaN rows in ``lo .. hi`` filled by the
    constant-velocity transition from the nearest finite row (backward before
    the finite stretch, forward after it)."""
    out = x.copy()
    fin = np.flatnonzero(np.all(np.isfinite(x[lo:hi + 1]), axis=1)) + lo
    a, b = int(fin[0]), int(fin[-1])
    for k in range(lo, a):
        out[k] = transition(float(times[k] - times[a])) @ x[a]
    for k in range(b + 1, hi + 1):
        out[k] = transition(float(times[k] - times[b])) @ x[b]
    return out


class BatchStart:
    """The causal start as soon as the data determine the state: a short
    batch Gauss-Newton solve of the trajectory over the samples so far
    (:meth:`attempt`), made again as samples arrive.

    Each attempt solves the window ``first .. end`` (from the channel
    analysis's trigger, or the sample a re-seed is sought from; at most
    ``[seed] start_window`` samples: a sliding window after that) by
    :func:`trajectory_smooth` on the record cut after ``end`` (``[seed]
    start_passes`` Gauss-Newton passes, each the linear filter and RTS
    smoother about the previous trajectory from a diffuse prior, with the
    process noise).  Multi-start: first from the last consistent attempt's
    trajectory carried on at constant velocity (the growing window); only
    when that solve is not consistent (or there is none), from the
    constant-velocity trajectories through straight lines of pointwise fits
    at the window's end (:class:`~magfilter.estimators.seed.LineGuesses`:
    :func:`~magfilter.estimators.seed.line_guess` over ``init_window`` and
    twice as many samples, its warm fits compiled, on one fit problem per
    attempt); the lowest cost wins.  The state at ``end`` is
    the filtered estimate there, its covariance the Gauss-Newton posterior
    scaled by the reduced chi-square of the fit (the cost over the strong
    samples' channels, less 12) where above one.  Accepted when that cost is
    below its chi-square bound at :data:`START_PROB`, the position std below
    ``[seed] start_position_std`` (3 mm; 1 cm starts earlier, with a
    seed coverage below 0.9: ``ukf_updates.md``) and the position inside
    the grown coil box.
    The filter starts at ``end + 1`` from the prediction there, so no sample
    is used twice.  Only samples up to ``end`` are read: the start is causal
    given the channel analysis ``ch`` it is handed (the Tracker's is of the
    samples so far; :func:`scan_start`'s, from :func:`filter_shot`, is the
    whole record's: its trigger, noise and offsets read every sample).

    With ``offsets`` (the :class:`Tracker`'s), on channels whose offsets
    neither a pre-trigger nor the data measured: an attempt whose fit with
    the offsets taken as zero is not consistent is solved again with every
    coil's offset an unknown of the fit (:func:`trajectory_smooth`'s, prior
    0 +- ``[ukf] offset_prior`` deviations), accepted only below
    :data:`OFFSET_START_STD` of the position std limit; the accepted
    start's info then holds ``init_offsets_V`` and ``init_offsets_std_V``
    (scaled as the covariance, and by :data:`START_OFFSETS_INFLATION`), which the Tracker's filter takes as its
    offsets (:func:`start_offsets`).  A fit consistent with zero offsets
    keeps them zero (straight_yaw late clean: the start and the track are
    unchanged).

    Attempts are capped on records where no window is determined: after
    ``[seed] start_attempts`` consecutive attempts not accepted, the gap to
    the next attempt doubles with each further failure (from twice ``[seed]
    start_stride`` on), so a search over N samples makes about
    ``start_attempts + log2 N`` attempts; calls inside a gap return None at
    once (:attr:`skipped`).  The accepted start's info then says so
    (``auto_start_cap``, :meth:`cap_note`).

    Attributes
    ----------
    attempts : int
        Attempts made (calls skipped by the cap, or with too short a window, not counted).
    failed, skipped : int
        Consecutive attempts not accepted; calls skipped by the cap.
    capped_at : int or None
        The attempt sample at which the cap first acted.
    solves : int
        Batch solves made (one to three an attempt).
    guesses : :class:`~magfilter.estimators.seed.LineGuesses`
        The line guesses, with their fit counts.
    trajectory : (x, lo, end) or None
        The last consistent solve (the next attempt's warm start).
    lead : (lo, x, p, gains) or None
        The accepted attempt's smoothed window trajectory and its RTS gains (:attr:`FilterRun.lead`).
    """

    def __init__(self, cfg: Config, source: Measurement | None = None, offsets: bool = False):
        from .seed import LineGuesses

        self.cfg = cfg
        self.source = source
        self.offsets = bool(offsets)
        self.attempts = 0
        self.solves = 0
        self.failed = 0
        self.skipped = 0
        self.capped_at: int | None = None
        self._next: int | None = None
        self.guesses = LineGuesses()
        self.trajectory: tuple[np.ndarray, int, int] | None = None
        self.lead: tuple | None = None
        self._box: tuple[np.ndarray, np.ndarray] | None = None

    def attempt(self, shot: Shot, ch, end: int, first: int | None = None
                ) -> tuple[tuple[int, np.ndarray, np.ndarray], dict] | None:
        """One attempt at sample ``end`` (``first``: the window's first
        sample, default the trigger).

        Returns
        -------
        ((k0, x0, p0), info) or None
            ``k0 = end + 1`` and the prior there; info: ``init_sample``,
            ``init_source`` ("batch"), ``init_window_first``, ``init_chi2``
            (reduced chi-square), ``init_position_std_m``, and
            ``auto_start_cap`` if the attempt cap acted in this search.  None
            when not accepted (or skipped by the cap).
        """
        from .fluxfit import grown_box

        sc = self.cfg.seed
        w = int(sc.init_window)
        lo = max(int(ch.trigger) if first is None else int(first), 0, end + 1 - int(sc.start_window))
        if end - lo + 1 < 2 * w or end + 1 >= shot.n_samples:
            return None
        if self._next is not None and end < self._next:
            self.skipped += 1
            return None
        self.attempts += 1
        if self._box is None:
            self._box = grown_box(shot)
        got = self._solve_at(shot, ch, end, lo)
        if got is None and self.offsets and not ch.offsets_measured and not ch.offsets_from_data:
            # the offsets taken as zero give no consistent fit: try them as unknowns of the fit
            got = self._solve_at(shot, ch, end, lo, offsets=True)
        if (got is not None and self.offsets and self.cfg.health.offsets == "auto" and ch.offset_kind == "pretrigger"
                and ch.offsets_exact):
            got = self._far_field_refit(shot, ch, end, lo, got)
        cap = int(sc.start_attempts)
        if got is not None:
            if self.capped_at is not None:
                got[1]["auto_start_cap"] = self.cap_note()
            self.failed, self._next = 0, None
            return got
        self.failed += 1
        if cap > 0 and self.failed >= cap:
            self._next = end + int(sc.start_stride) * 2 ** (self.failed - cap + 1)
            if self.capped_at is None:
                self.capped_at = end
        return None

    def rebase(self, shift: int) -> None:
        """The records' sample ``shift`` becomes sample 0 (a :class:`Tracker`
        whose ring dropped ``shift`` samples during a re-seed's search): the
        warm start's trajectory and the cap's next attempt are moved with it
        (the warm start is dropped once its window has left)."""
        if self._next is not None:
            self._next -= shift
        if self.trajectory is not None:
            x, lo, end = self.trajectory
            self.trajectory = (x[shift:], lo - shift, end - shift) if lo >= shift else None

    def _far_field_refit(self, shot: Shot, ch, end: int, lo: int, got: tuple) -> tuple:
        """The accepted start ``got`` fitted again about the pre-trigger's
        offsets less the far field its window held as predicted from it
        (:func:`~magfilter.preprocess.far_field_offsets`), where that far
        field exceeds one sample's noise on some coil
        (:func:`~magfilter.preprocess.far_field_held`), again while it moves
        by more than a tenth of a noise deviation (at most
        :data:`FAR_FIELD_REFITS` times); the last consistent fit is returned.  The fit made about offsets biased by the
        far field is biased itself, and so is the far field predicted from
        it (tumbling late 0.1 %: corrected offsets off by 1.0-1.3 noise
        deviations rms from the first fit's start, 0.2 from the true start)."""
        from ..preprocess import FAR_FIELD_HELD, far_field_held, far_field_offsets

        cff = far_field_offsets(shot, ch, got[0][0], got[0][1])
        if far_field_held(cff) <= FAR_FIELD_HELD:
            return got
        refits = 0
        for _ in range(FAR_FIELD_REFITS):
            again = self._solve_at(shot, cff, end, lo)
            if again is None:
                break
            got, refits = again, refits + 1
            new = far_field_offsets(shot, ch, got[0][0], got[0][1])
            if new.far_field_V is None:          # no far field predicted from this fit: keep the last
                break
            moved = float(np.max(np.abs(new.far_field_V - cff.far_field_V) / ch.noise))
            cff = new
            if moved <= 0.1:
                break
        if refits:
            got[1]["auto_init"] += (f"; fitted {refits} time(s) more about the {int(ch.n_pretrigger)}-sample "
                                    f"pre-trigger's offsets less the far field its window held (up to "
                                    f"{far_field_held(cff):.3g} noise deviations), predicted from the fit before")
        return got

    def cap_note(self) -> str:
        """What the attempt cap did (``auto_start_cap`` in the track), or "" if it never acted."""
        if self.capped_at is None:
            return ""
        return (f"batch start: {int(self.cfg.seed.start_attempts)} attempts without a determined window by sample "
                f"{self.capped_at} ([seed] start_attempts), then the gap to each next attempt doubled; "
                f"{self.attempts} attempts made, {self.skipped} skipped")

    def _solve_at(self, shot: Shot, ch, end: int, lo: int, offsets: bool = False
                  ) -> tuple[tuple[int, np.ndarray, np.ndarray], dict] | None:
        """The attempt at ``end`` over the window from ``lo`` (:meth:`attempt`)."""
        import dataclasses

        from .fluxfit import flux_problem

        cfg, source = self.cfg, self.source
        sc = cfg.seed
        w = int(sc.init_window)
        m = end + 1
        ps = Shot(shot.time[:m], shot.voltage[:m], shot.coils, noise_std=shot.noise_std, source=shot.source)
        pch = dataclasses.replace(ch, saturated=ch.saturated[:m], spikes=ch.spikes[:m])
        qa, qd = float(cfg.model.q_accel), float(cfg.model.q_dipole)
        z, mask = _whiten(ps, pch)
        nc = z.shape[1]
        # no pre-trigger measured the offsets (nor the data, before): unknowns of the solve
        est = offsets
        prior = np.full(nc, float(cfg.ukf.offset_prior)) if est else None

        def solve(xs: np.ndarray) -> tuple | None:
            """The batch solve from ``xs``: (cost, dof, x, p, offsets, their std) if consistent, else None."""
            self.solves += 1
            with np.errstate(all="ignore"):
                x, p, run = trajectory_smooth(ps, pch, xs, lo, qa, qd, cfg, source, int(sc.start_passes),
                                              offsets=est, offset_prior=prior)
                if run is None or not np.all(np.isfinite(x[lo:])):
                    return None
                off = np.zeros(nc)
                off_std = np.zeros(nc)
                resp = np.zeros((12, nc))
                ocov = np.zeros((nc, nc))
                if est:
                    got = np.isfinite(run.info["smoother_offset_V"])
                    off[got] = run.info["smoother_offset_V"][got]
                    off_std[got] = run.info["smoother_offset_std_V"][got]
                    if "offset_response_end" in run.info:
                        resp[:, got] = run.info["offset_response_end"]
                    # their joint covariance (whitened; the offsets as states of the filter take it)
                    ig = np.flatnonzero(got)
                    if run.consider is not None and run.consider[1].shape[0] >= ig.size:
                        ocov[np.ix_(ig, ig)] = run.consider[1][:ig.size, :ig.size]
                    else:
                        ocov[ig, ig] = (off_std[ig] / pch.noise[ig]) ** 2
                strong = np.zeros(m, bool)
                strong[lo:] = np.max(np.abs(_whitened_voltages(ps, pch, x[lo:], source)), axis=1) >= WEAK
                use = mask & strong[:, None]
                cost = trajectory_cost(ps, pch, x, lo, qa, qd, source, (z - off[None] / pch.noise, use))
            dof = int(use.sum()) - 12 - (int(np.sum(off_std > 0)) if est else 0)
            ok = dof >= 1 and np.isfinite(cost) and cost <= chi2.ppf(START_PROB, dof)
            return (cost, dof, x, p, off, off_std, resp, ocov, run) if ok else None

        best = None
        if self.trajectory is not None:
            xp, lp, ep = self.trajectory
            if lp <= end and ep >= lo:
                xs = np.full((m, 12), np.nan)
                a, b = max(lo, lp), min(end, ep)
                xs[a:b + 1] = xp[a:b + 1]
                best = solve(_cv_fill(ps.time, xs, lo, end))
        if best is None:
            # no consistent warm solve: the straight lines of pointwise fits
            pb = flux_problem(ps, pch)
            for g in self.guesses(ps, pb, end, w, sc):
                xs = np.full((m, 12), np.nan)
                xs[end] = g
                got = solve(_cv_fill(ps.time, xs, lo, end))
                if got is not None and (best is None or got[0] < best[0]):
                    best = got
        if best is None:
            return None
        cost, dof, x, p, off, off_std, resp, ocov, last = best
        self.trajectory = (x, lo, end)
        red = cost / dof
        pe = p[end] * max(1.0, red)
        std = float(np.sqrt(np.max(np.diag(pe)[:3])))
        box = self._box
        limit = sc.start_position_std * (OFFSET_START_STD if est else 1.0)
        if not (std < limit and np.all(x[end, :3] >= box[0]) and np.all(x[end, :3] <= box[1])):
            return None
        self.lead = (lo, x[lo:m].copy(), p[lo:m] * max(1.0, red), window_gains(last, ps.time, qa, qd, lo))
        dt = float(shot.time[end + 1] - shot.time[end])
        f = transition(dt)
        x0 = f @ x[end]
        p0 = f @ pe @ f.T + process_noise(dt, qa, qd)
        info = {"init_sample": m, "init_source": "batch", "init_window_first": lo, "init_chi2": float(red),
                "init_position_std_m": std,
                "auto_init": f"batch start at sample {m}: a Gauss-Newton trajectory fit of samples {lo}-{end} "
                             f"(chi2/dof {red:.3g}{', covariance scaled by it' if red > 1 else ''}, position std "
                             f"{std * 1e3:.3g} mm < [seed] start_position_std"
                             + (f"; the {int(np.sum(off_std > 0))} coils' DC offsets unknowns of the fit, no "
                                "pre-trigger measured them)" if est else ")")}
        if est:
            # their std scaled as the state's covariance is
            # and the start's error through them (dx/du, whitened offsets), carried to the first sample
            # (widened by START_OFFSETS_INFLATION: the fit's covariance is right only locally)
            info.update({"init_offsets_V": off,
                         "init_offsets_std_V": START_OFFSETS_INFLATION * off_std * np.sqrt(max(1.0, red)),
                         "init_offsets_response": f @ resp,
                         "init_offsets_cov": ocov * max(1.0, red)})
        return (m, x0, 0.5 * (p0 + p0.T)), info


def start_offsets(ch, info: dict):
    """The channels with the batch start's offset estimates (``info``'s
    ``init_offsets_V`` and ``init_offsets_std_V``, from
    :meth:`BatchStart.attempt` with ``offsets``) added to their offsets:
    the offsets in force become the batch start's (``offset_kind`` ``batch
    start``), with the estimates' std as ``offset_std`` (which
    :meth:`~magfilter.preprocess.Channels.with_offset_noise` then carries
    in the noise), replacing whatever std the channels had.  The causal
    filter takes them as exact from its start on, as it takes a
    pre-trigger's.

    Parameters
    ----------
    ch : Channels
    info : dict

    Returns
    -------
    Channels
    """
    return ch.with_offsets(ch.offset + np.asarray(info["init_offsets_V"], float),
                           np.asarray(info["init_offsets_std_V"], float), "batch start",
                           f"batch start (unknowns of its fit from sample {info['init_window_first']}; "
                           f"{ch.offset_source})")


def scan_start(shot: Shot, ch, cfg: Config, source: Measurement | None = None, note: dict | None = None
               ) -> tuple[tuple[int, np.ndarray, np.ndarray], dict, tuple] | None:
    """The whole-record form of the causal start: :meth:`BatchStart.attempt` at
    every ``[seed] start_stride``-th sample from the trigger on, the first
    accepted (each attempt's voltages are the samples before it only; the
    channel analysis ``ch`` is the caller's, the whole record's from
    :func:`filter_shot`), with its :attr:`BatchStart.lead`; or None.  The
    attempts are capped as :class:`BatchStart` says; ``note`` (a dict), if
    given, receives ``auto_start_cap`` when the cap acted and none was
    accepted."""
    w = int(cfg.seed.init_window)
    first = max(int(ch.trigger), 0)
    search = BatchStart(cfg, source)
    for end in range(first + 2 * w - 1, shot.n_samples - 1, int(cfg.seed.start_stride)):
        got = search.attempt(shot, ch, end, first)
        if got is not None:
            return (*got, search.lead)
    if note is not None and search.cap_note():
        note["auto_start_cap"] = search.cap_note()
    return None


def start_state(shot: Shot, ch, cfg: Config, source: Measurement | None = None
                ) -> tuple[int, np.ndarray, np.ndarray, dict, tuple | None]:
    """The filters' start on a whole record: the shot's prior, else (``[seed]
    start = "batch"``) :func:`scan_start`, else the pointwise seed
    (:func:`~magfilter.estimators.seed.initial_state`; ``init_source``
    "pointwise", also when the batch start found none; ``auto_start_cap``
    when the batch start's attempts were capped).  Returns ``k0, x0,
    p0, info`` and the batch start's window trajectory
    (:attr:`FilterRun.lead`; None for the others)."""
    note: dict = {}
    if shot.prior is None and cfg.seed.start == "batch":
        got = scan_start(shot, ch, cfg, source, note)
        if got is not None:
            return (*got[0], got[1], got[2])
    k0, x0, p0, info = initial_state(shot, cfg, ch)
    info["init_source"] = "prior" if shot.prior is not None else "pointwise"
    info["auto_init"] = _pointwise_why(k0, shot.prior is not None, cfg.seed.start)
    info.update(note)
    return k0, x0, p0, info, None


def _pointwise_why(k0: int, prior: bool, mode: str) -> str:
    if prior:
        return "the shot's prior at sample 0"
    return f"pointwise seed at sample {k0} (" + ("[seed] start = pointwise)" if mode == "pointwise" else
                                                 "no batch start was determined before it)")


def offset_noise_said(ch, fch) -> str:
    """What :meth:`~magfilter.preprocess.Channels.with_offset_noise` did to
    the filter's measurement noise (the ``auto_offset_noise`` track attr).

    Parameters
    ----------
    ch, fch : Channels
        The channel analysis and the copy the filter runs with.
    """
    if not fch.offset_noise:
        return ("no offsets in force (none measured or estimated): noise as analysed"
                if ch.offset_kind == "none" else "noise as analysed (the offsets' estimate gave no std)")
    rise = fch.noise / np.sqrt(np.maximum(fch.noise ** 2 - fch.offset_std ** 2, 1e-300))
    return (f"the offsets' std carried in the measurement noise ({fch.offset_kind}'s; noise "
            f"x{np.median(rise):.3g} median, x{np.max(rise):.3g} largest)")


def far_field_said(ch) -> str:
    """What :func:`~magfilter.preprocess.far_field_offsets` did, or why it
    did nothing (the ``auto_offsets_far_field`` track attr).

    Parameters
    ----------
    ch : Channels
        The channels the filter runs with (after
        :func:`~magfilter.preprocess.far_field_offsets`).
    """
    if ch.far_field_V is None:
        if not ch.offsets_measured:
            why = "no pre-trigger measured offsets"
        elif ch.offset_kind != "pretrigger":
            why = f"the pre-trigger's offsets are not in force ({ch.offset_kind}: {ch.offset_source})"
        else:
            why = "the start is not finite, lies inside the pre-trigger or predicts no finite field there"
        return f"not removed ({why})"
    rel = np.abs(ch.far_field_V) / ch.offset_std
    return (f"the far field in the {ch.n_pretrigger}-sample pre-trigger, predicted from the start, taken out "
            f"of the offsets (median {np.median(rel):.3g}, largest {np.max(rel):.3g} of the corrected offsets' "
            f"std)")


def filter_shot(shot: Shot, cfg: Config, progress: bool = False, ch=None, ch_info: dict | None = None
                ) -> tuple[FilterRun, float, float, object]:
    """Initialise (:func:`start_state`: the batch start as soon as the data
    determine the state, else the pointwise seed), optionally estimate q,
    and run the filter.

    Divergence recovery (``[ukf] recoveries`` times at most): when the NIS of
    a trailing ``divergence_window`` leaves its chi-square bound at
    :data:`RECOVER_PROB`, the
    filter is seeded again from the record after that window
    (:func:`reseed`) and rerun from there, unless the new run diverges too
    within two windows of its seed (then the model is wrong, not the seed:
    miscalibrated gains, say, and the first run is kept); the samples before the new seed
    are then not the causal filter's (the smoother's backward pass covers
    them).  ``auto_recoveries`` counts the restarts, ``auto_recovery_samples``
    lists where they began.

    ``ch`` is the channel analysis to filter with, decided above the
    estimators (:func:`magfilter.estimators.offsets.shot_channels`: with the
    offsets a pre-trigger did not measure), ``ch_info`` what it decided
    (track attrs); default: :func:`~magfilter.health.channels_of`, offsets
    from the pre-trigger only.

    The filter takes the offsets as exact: it runs with
    :meth:`~magfilter.preprocess.Channels.with_offset_noise` (their std in
    each channel's noise; ``auto_offset_noise`` says so).

    Returns the run, the q values used, and the channel analysis (without
    the offsets' std in its noise).
    """
    ch = channels_of(shot, cfg) if ch is None else ch
    k0, x0, p0, info, lead = start_state(shot, ch, cfg, source_model(shot, cfg)[0])
    info.update(ch_info or {})
    source, sinfo = source_model(shot, cfg, x0[:3], x0[3:6])
    info.update(sinfo)
    qa, qd = float(cfg.model.q_accel), float(cfg.model.q_dipole)
    from ..preprocess import far_field_offsets

    # the filter takes the offsets as exact: less the far field in the pre-trigger, their std in the noise
    ch = far_field_offsets(shot, ch, k0, x0, p0)
    fch = ch.with_offset_noise()
    info["auto_offset_noise"] = offset_noise_said(ch, fch)
    info["auto_offsets_far_field"] = far_field_said(ch)
    if cfg.model.estimate_noise:
        qa, qd, qinfo = estimate_process_noise(shot, (k0, x0, p0), fch, cfg, progress, source)
        info.update(qinfo)
    opts = filter_options(cfg)
    opts["source"] = source
    run = run_filter(shot, qa, qd, (k0, x0, p0), fch, **opts)
    run.lead = lead
    window = int(cfg.ukf.divergence_window)
    starts = []
    for _ in range(int(cfg.ukf.recoveries)):
        j = first_divergence(run, window, RECOVER_PROB)
        if j is None:
            break
        seed = reseed(shot, ch, cfg, max(j, run.k0 + 1), source)
        if seed is None or seed[0] >= shot.n_samples - 1:
            break
        again = run_filter(shot, qa, qd, seed, fch, **opts)
        j2 = first_divergence(again, window, RECOVER_PROB)
        if j2 is not None and j2 < again.k0 + 2 * window:
            break                   # it diverges again at once: the model, not the seed, is wrong
        starts.append(seed[0])
        run = again                 # (its lead is not kept: the samples before the re-seed are the old run's)
    info["auto_recoveries"] = len(starts)
    info["auto_recovery_samples"] = ",".join(map(str, starts))
    if starts:
        info["init_sample"] = run.k0
    run.info.update(info)
    run.source = source
    return run, qa, qd, ch


def shape_unknowns(shot: Shot, cfg: Config, source: Measurement | None) -> tuple[Measurement | None, bool]:
    """Whether rts's smoother takes the multipole's shape coefficients as
    unknowns (:func:`trajectory_smooth`'s ``shape``, ``shape_test``):
    ``[model] source = "multipole"`` without ``[model] shape`` estimates
    them; ``"auto"`` on a shot without a magnet size (and no ``[model]
    shape``) lets the score test at the dipole's solution decide; else none.
    The coils are ``source``'s (disc-averaged where the shot gives their
    radius), else point coils."""
    name = cfg.model.source
    if len(cfg.model.shape) or name not in ("multipole", "auto") or (name == "auto" and shot.magnet is not None):
        return None, False
    if source is None:
        co = shot.coils
        source = Measurement(co.position, co.axis, co.sensitivity, "dipole", None, None, 1)
    return source, name == "auto"


def causal(shot: Shot, cfg: Config) -> bool:
    """Whether ``ukf`` runs the causal :class:`Tracker` procedure on this
    shot (see :func:`track`): no prior, no ``[model] estimate_noise``, and
    the point dipole over point coils."""
    point = (shot.coils.radius is None and shot.magnet is None and cfg.model.source in ("auto", "dipole")
             and not cfg.model.shape)
    return shot.prior is None and not cfg.model.estimate_noise and point


def _whole_record_consider(run: FilterRun, shot: Shot, ch, cfg: Config, info: dict) -> np.ndarray:
    """The whole-record ukf path's published covariances (:func:`track`: a
    shot with a prior, ``[model] estimate_noise``, a finite source): the
    run's, with the offsets' consider term added (:func:`consider_path`,
    as fixedlag's) unless ``[ukf] consider_offsets = "start"``; ``info``
    gets ``auto_consider_offsets`` saying whether it was."""
    cons = None
    if cfg.ukf.consider_offsets != "start":
        cons = consider_path(run, shot, ch.with_offset_noise(), float(cfg.model.model_error))
    if cons is None:
        info["auto_consider_offsets"] = ("not applied: " + ("[ukf] consider_offsets = start"
                                                            if cfg.ukf.consider_offsets == "start" else
                                                            "no offsets' std in force"))
        return run.p
    sens, sig2 = cons
    p = run.p.copy()
    p[run.k0:] += np.einsum("nic,c,njc->nij", sens, sig2, sens)
    info["auto_consider_offsets"] = ("every offsets' estimate's error in the published covariances "
                                     "(consider_path, whole record)")
    return p


def track(shot: Shot, config: Config | dict | None = None, progress: bool = False, method: str = "ukf", ch=None,
          ch_info: dict | None = None) -> Track:
    """Causal filter (``method="ukf"``, the configured update) or filter + RTS smoother (``"rts"``).

    ``ukf`` is :func:`causal_run` (the streaming :class:`Tracker`'s seed,
    masks and recovery, so that ``magfilter stream`` equals it), except for a
    shot with a prior or with ``[model] estimate_noise`` (whole-record
    decisions) or one whose source model is not the point dipole over point
    coils (the Tracker has only that); ``auto_start`` says which.  ``rts`` keeps the whole-record
    seed and channel analysis of :func:`filter_shot` (it is offline), with
    the channels ``ch`` (and what decided them, ``ch_info``) the caller
    hands down (:mod:`magfilter.estimators.offsets`)."""
    cfg = as_config(config)
    ch_arg = ch
    if method == "ukf" and causal(shot, cfg):
        # the causal filter is the stream's procedure (Tracker), run over the record
        run, tracker = causal_run(shot, cfg)
        qa, qd, ch = float(cfg.model.q_accel), float(cfg.model.q_dipole), tracker._ch
    else:
        run, qa, qd, ch = filter_shot(shot, cfg, progress, ch, ch_info)
        if method == "rts":
            walk = cfg.ukf.q_dipole_select == "auto"
            qinfo = {"auto_q_dipole": f"{qd:.3g} A^2 m^4/s^3 (q_dipole_select = {cfg.ukf.q_dipole_select}"
                                      + (": not walked, [model] estimate_noise chose it)" if walk
                                         and cfg.model.estimate_noise
                                         else ": the first RTS pass does not stop inside the target)" if walk
                                         else ")")}
            # with estimate_noise every candidate would estimate q again: the walk is its own choice of q
            if walk and not cfg.model.estimate_noise and stops_inside(shot, run, qa, qd):
                # near rest a loose moment trades its magnitude for the speed: q_dipole by the likelihood
                configured = (qd, innovation_loglik(run, seen_samples(shot, ch.with_offset_noise()),
                                                    float(cfg.ukf.gate)))
                q, qinfo, chosen = stop_q_dipole(shot, cfg, ch_arg, ch_info, configured)
                if chosen is not None:
                    # the walk's own filter run at the chosen value (not run again)
                    cfg = cfg.replace(model={"q_dipole": q})
                    run, qa, qd, ch = chosen
        if method == "ukf":
            run.info["auto_start"] = ("whole record: " + ("the shot's prior" if shot.prior is not None
                                                         else "estimate_noise needs the whole record"
                                                         if cfg.model.estimate_noise
                                                         else "the source model (finite magnet or disc coils) "
                                                              "is not in the streaming Tracker"))
    valid = run.processed
    extra: dict = {}
    if method == "rts":
        x, p = rts_smooth(run, shot.time, qa, qd)
        passes = int(cfg.ukf.smoother_passes)
        chain_run, tail = run, None
        if shot.prior is None:
            x, p, back, extra = extend_backward(shot, ch, x, p, run.k0, qa, qd, cfg, run.source)
            valid = valid | back
            first = int(np.argmax(valid)) if valid.any() else run.k0
            if passes > 1 and np.all(np.isfinite(x[first:])):
                # iterated smoother: Gauss-Newton on the whole trajectory, from a diffuse prior
                rest_model = cfg.ukf.smoother_rest
                rest, extra["auto_smoother_rest"] = (rest_cut(shot, x, p, valid, model=rest_model)
                                                     if rest_model in ("cut", "hold")
                                                     else (None, "all samples kept ([ukf] smoother_rest = keep)"))
                if rest is not None and rest <= first + 1:
                    rest, extra["auto_smoother_rest"] = None, (f"all samples kept (the rest cut, sample {rest}, "
                                                               f"is not after the passes' first sample {first})")
                shape, test = shape_unknowns(shot, cfg, run.source)
                x_rts, p_rts = x, p
                x, p, again = trajectory_smooth(shot, ch, x, first, qa, qd, cfg, run.source, passes - 1, p,
                                                offsets=cfg.ukf.smoother_offsets == "variables", shape=shape,
                                                shape_test=test, rest=rest, rest_model=rest_model)
                if again is not None:
                    chain_run = again
                    extra.update(again.info)
                    valid = again.processed.copy()
                    signal_end = extra.pop("smoother_signal_end", None)
                    cut_said = extra.pop("smoother_signal_cut", None)
                    x, p, extra["auto_smoother_after_signal"] = after_signal(x, p, x_rts, p_rts, signal_end, rest)
                    if cut_said is not None:
                        extra["auto_smoother_after_signal"] += f" ({cut_said})"
                    if signal_end is not None:
                        # the mechanics' chain: the first RTS pass's from the cut on (after_signal's samples)
                        tail = (x_rts, p_rts, signal_end, x.shape[0] if rest is None else max(int(rest), signal_end))
                if rest is not None and rest_model == "cut":
                    # the samples left out at rest are the motion model's prediction alone (its position
                    # std grows to ~1 m in 15 ms): not the data's estimate, as in the graph's track
                    valid = valid.copy()
                    valid[rest:] = False
                if shape is not None and not test and "smoother_shape_passes" in extra:
                    extra["auto_source_model"] = ("multipole ([model] source without [model] shape: c_"
                                                  + ", c_".join(map(str, SHAPE_ORDERS))
                                                  + " estimated by the smoother, the filter's pass a dipole)")
                elif shape is not None and "smoother_shape_passes" not in extra:
                    extra.setdefault("auto_source_model", "dipole (no pass of the smoother lowered the cost: the "
                                                          "filter's dipole solution kept)")
        else:
            for _ in range(passes - 1):
                # with the shot's prior: re-linearise every update about the smoothed trajectory
                again = run_filter(shot, qa, qd, (run.k0, run.x_prior[run.k0], run.p_prior[run.k0]), ch,
                                   **filter_options(cfg), linearise_at=x, source=run.source)
                x, p = rts_smooth(again, shot.time, qa, qd)
        extra["smoother_passes"] = passes
    else:
        x, p = run.x, run.p
        if not causal(shot, cfg):
            p = _whole_record_consider(run, shot, ch, cfg, extra)
    div = divergence_flags(run, int(cfg.ukf.divergence_window))
    rejected = run.rejected.sum(axis=0)
    info = dict(run.info)
    info.update({"update": filter_options(cfg)["update"],
                 "mean_evaluations": (float(np.mean(run.iterations[run.processed]))
                                      if run.processed.any() and run.iterations is not None else float("nan"))})
    info.update({"q_accel": qa, "q_dipole": qd, "covariance_repairs": run.repairs,
                 "diverging_samples": int(div.sum()), "diverged": bool(div.any()),
                 "channels_gated": ",".join(f"{shot.coils.name[c]}:{int(rejected[c])}"
                                            for c in np.flatnonzero(rejected)),
                 "mean_nis_per_channel": float(np.nansum(run.nis) / max(np.sum(run.n_used), 1))})
    if div.any():
        warnings.warn(f"{shot.source}: the filter's innovations left their chi-square bounds on "
                      f"{int(div.sum())} samples (flagged in the track's diverging_samples)", stacklevel=2)
    info.update(extra)
    tr = make_track(shot, method, x, p, valid, info, ch)
    if method == "rts":
        from ..mechanics import attach, rts_chain, with_tail

        chain = rts_chain(chain_run, shot.time, tr.state, tr.covariance)
        if tail is not None:
            # the passes' gains with the first pass's spliced covariances were no covariance (sand_target
            # late 1 %, true offsets: the speeds' correlation down to -0.971, the mechanics refused)
            x_rts, p_rts, end, stop = tail
            chain = with_tail(chain, rts_chain(run, shot.time, x_rts, p_rts), end, stop)
        attach(tr, shot, chain)
        tr.info.update(qinfo)
    return tr


@dataclass
class Estimate:
    """One causal estimate: state (12,), covariance (12, 12), and whether the
    filter is running yet (False while it waits for the signal to rise);
    ``index`` is the sample's index in the stream, ``rejected`` (C,) the
    channels the gate left out."""

    time: float
    state: np.ndarray
    covariance: np.ndarray
    valid: bool
    nis: float = float("nan")
    channels_used: int = 0
    index: int = -1
    rejected: np.ndarray | None = None


def _inline_copy(kernel, scope: dict | None = None):
    """A compiled kernel's own Python source compiled again to be inlined
    into the compiled function that calls it (numba's IR inlining,
    ``inline="always"``): the same statements, so the same arithmetic (no
    fastmath), without the call, whose cost is mostly taking and letting go
    of a reference to each array argument (tens of them with a
    :data:`Work` or :data:`Source`).  Its global names are looked up in
    ``scope`` (default: its own module's), so that the kernels it calls can
    be inlined copies too.  Not cached on its own: it is compiled only as a
    part of its caller (cached with it).  The inlined statements take the
    caller's compile options (``error_model`` among them): a caller of
    kernels compiled with ``error_model="numpy"`` must be compiled so too.

    Parameters
    ----------
    kernel : numba dispatcher
    scope : dict, optional

    Returns
    -------
    numba dispatcher
    """
    f = kernel.py_func
    g = f.__globals__ if scope is None else scope
    return njit(cache=False, fastmath=False, error_model="numpy", inline="always")(
        types.FunctionType(f.__code__, g, f.__name__, f.__defaults__, f.__closure__))


def _inline_kernels(kernels: tuple) -> dict:
    """Inlined copies (:func:`_inline_copy`) of ``kernels``, each compiled
    against its *own* module's global names (whatever module defines it),
    with every name there that refers to one of ``kernels`` bound to that
    kernel's inlined copy instead: so a copy's calls to the others are
    inlined too, and each copy reads the constants and helpers its module
    gives it.  The copies are compiled when their caller first is, by then
    every scope holds every copy.

    :func:`causal_block` calls the copies of the iterated update, its
    per-sample kernels (and physics' ``dipole_measurement``) and of
    :func:`~magfilter.estimators.causal_kernel.whiten_one`, ``cv_predict``
    and ``watch_push``: inlining them into the running step took about
    1.1 us a sample off its ~8.5 us at 100 kHz, 30 coils, results equal to
    the bit (benchmarks/results/stream.md, session 15).  :func:`causal_block`
    is compiled with ``error_model="numpy"``, as the update's kernels are;
    of the inlined ones compiled without it, ``watch_push`` divides by
    nothing and ``whiten_one``'s one division, by a channel's noise, now
    gives inf where the noise is 0 (the channel masked, as
    :meth:`Observations.whiten` does) instead of raising
    ``ZeroDivisionError``; causal_block's own divisions are by at least 1
    and by the (positive) state scale.

    Parameters
    ----------
    kernels : tuple of numba dispatchers

    Returns
    -------
    dict
        Each kernel (the dispatcher) to its inlined copy.
    """
    scopes = [dict(k.py_func.__globals__) for k in kernels]
    copies = {id(k): _inline_copy(k, g) for k, g in zip(kernels, scopes)}
    for g in scopes:
        g.update({name: copies[id(f)] for name, f in g.items() if id(f) in copies})
    return {k: copies[id(k)] for k in kernels}


_INLINED = _inline_kernels((dipole_measurement, measure, _whitened_hl, _normal_equations, cholesky, chol_repair,
                            forward, forward_rows, _outlier_gate, _iekf_update, whiten_one, cv_predict,
                            watch_push))
"""The inlined copies :func:`causal_block` calls (:func:`_inline_kernels`)."""
_iekf_update_inline = _INLINED[_iekf_update]
_whiten_one_inline = _INLINED[whiten_one]
_cv_predict_inline = _INLINED[cv_predict]
_watch_push_inline = _INLINED[watch_push]


@njit(cache=True)
def causal_step(dt: float, v: np.ndarray, armed: bool, fbuf: np.ndarray, ibuf: np.ndarray, xb: np.ndarray,
                pb: np.ndarray, rb: np.ndarray, row: int, csens: np.ndarray, csig2: np.ndarray,
                con: bool) -> tuple[float, int, int, bool]:
    """One sample of the running causal filter (point dipole, point coils),
    :meth:`Tracker.step`'s one compiled call (:func:`causal_block` over this
    one sample, so that step and block are the same code): whitening and masks
    (:func:`~magfilter.estimators.causal_kernel.whiten_one`), predict and
    measurement update (the body of :func:`_run` for one sample), the
    posterior in SI units, and the divergence watch
    (:func:`~magfilter.estimators.causal_kernel.watch_push`).

    Parameters
    ----------
    dt : float
        Time since the previous sample, s.
    v : (C,) float64
        The sample's voltages, V.
    armed : bool
        Whether a divergence may be flagged (the Tracker is not already
        seeking a re-seed and has recoveries left).
    fbuf, ibuf
        The state of :func:`~magfilter.estimators.causal_kernel.new_state`, updated in
        place: the Observations' running extremes, last samples and clipped
        counts, the posterior, the watch's rings; and the scratch.
    xb, pb, rb : (B, 12), (B, 12, 12), (B, C) bool
        Output blocks: row ``row`` receives the posterior mean and
        covariance (SI) and the channels the gate left out.
    row : int
    csens, csig2, con
        The offsets' consider term (:func:`causal_block`).

    Returns
    -------
    nis : float
    used : int
        Channels in the update.
    repairs : int
        Covariance repairs.
    diverged : bool
        The trailing NIS window left its bound.
    """
    nisb = np.empty(1)
    usedb = np.empty(1, np.int64)
    _, rep, div = causal_block(np.full(1, dt), 0.0, v.reshape((1, v.shape[0])), armed, fbuf, ibuf, xb, pb, rb, nisb,
                               usedb, row, csens, csig2, con)
    return nisb[0], usedb[0], rep, div


@njit(cache=True)
def _carve(fbuf: np.ndarray, ibuf: np.ndarray):
    """The named views of :func:`causal_step`'s buffers (state, the kernel's
    :data:`Work` space and the step's own scratch) and a mask buffer: made
    once per call of :func:`causal_step`, or once per block
    (:func:`causal_block`)."""
    n, s = 12, 25
    st, at = state_views(fbuf, ibuf)
    nc = st.offset.shape[0]
    flo, at = take(fbuf, at, n * n)
    fum, at = take(fbuf, at, n * n)
    fmm, at = take(fbuf, at, n * n)
    ff, at = take(fbuf, at, n * n)
    fq, at = take(fbuf, at, n * n)
    fpp, at = take(fbuf, at, n * n)
    fpo, at = take(fbuf, at, n * n)
    xp, at = take(fbuf, at, n)
    xo, at = take(fbuf, at, n)
    ftmp, at = take(fbuf, at, n * n)
    h, at = take(fbuf, at, nc)
    fjac, at = take(fbuf, at, nc * n)
    fat, at = take(fbuf, at, n * nc)
    r, at = take(fbuf, at, nc)
    rw, at = take(fbuf, at, nc)
    si, at = take(fbuf, at, n)
    xi, at = take(fbuf, at, n)
    u, at = take(fbuf, at, n)
    u_prev, at = take(fbuf, at, n)
    b, at = take(fbuf, at, n)
    g, at = take(fbuf, at, n)
    fsig, at = take(fbuf, at, s * n)
    fsig_si, at = take(fbuf, at, s * n)
    fhz, at = take(fbuf, at, s * nc)
    fhu, at = take(fbuf, at, s * nc)
    fzw, at = take(fbuf, at, s * nc)
    fxw, at = take(fbuf, at, s * n)
    fls, at = take(fbuf, at, nc * nc)
    fjt, at = take(fbuf, at, n * nc)
    z, at = take(fbuf, at, nc)
    use = ibuf[ibuf.shape[0] - nc:]
    ws = Work(flo.reshape((n, n)), fum.reshape((n, n)), fmm.reshape((n, n)), h, fjac.reshape((nc, n)),
              fat.reshape((n, nc)), r, rw, use, si, xi, u, u_prev, b, g, fsig.reshape((s, n)),
              fsig_si.reshape((s, n)), fhz.reshape((s, nc)), fhu.reshape((s, nc)), fzw.reshape((s, nc)),
              fxw.reshape((s, n)), fls.reshape((nc, nc)), fjt.reshape((n, nc)))
    e0 = fbuf[:0]
    src = Source(np.int64(0), e0.reshape((1, 0)), e0.reshape((0, 1, 3)), e0.reshape((0, 1)), e0.reshape((0, 3)),
                 e0, e0.reshape((1, 0, 0)), e0, e0.reshape((0, 12)))
    return ((st, ws, src, ff.reshape((n, n)), fq.reshape((n, n)), fpp.reshape((n, n)), fpo.reshape((n, n)), xp, xo,
             ftmp.reshape((n, n)), z, ibuf[3], ibuf[4]), np.zeros(nc, np.bool_))


@njit(cache=True, error_model="numpy")   # the inlined kernels' own (_inline_copy)
def causal_block(times: np.ndarray, t_prev: float, v: np.ndarray, armed: bool, fbuf: np.ndarray, ibuf: np.ndarray,
                 xb: np.ndarray, pb: np.ndarray, rb: np.ndarray, nisb: np.ndarray, usedb: np.ndarray,
                 row0: int, csens: np.ndarray, csig2: np.ndarray, con: bool) -> tuple[int, int, bool]:
    """The running causal filter over a block of samples in one call
    (:meth:`Tracker.step_block`; :func:`causal_step` is this over one
    sample, so the two are the same code): sample ``i`` (time ``times[i]``,
    time step from the previous sample's, ``t_prev`` for the first;
    voltages ``v[i]``) writes row ``row0 + i`` of the output
    blocks ``xb``, ``pb``, ``rb`` and its NIS and channels used into
    ``nisb[i]``, ``usedb[i]``.  The buffers' views are made once for the
    block and the sample's work is written out in the loop (a call per
    sample with the views as arguments costs about a microsecond).  Stops
    after the first sample whose divergence watch fires (the Tracker then
    seeks a re-seed, in Python).

    With ``con`` the published covariances (``pb``, not the filter's own)
    carry the offsets' consider term (:meth:`Tracker._consider`): the
    sensitivity ``csens`` (12, C, SI per whitened offset unit; updated in
    place, the last sample's on return) through each sample's transition and
    update (:func:`_consider_update`; an iterated update's through its own
    factors, :func:`_consider_update_sqrt`), on the channels the update used (the
    whitening's usable mask less the gated channels; none where it made no
    update) with its own Jacobian and ``R`` (the iterated update's last
    linearisation: at the prior mean with ``iterations = 1``; the plain
    UKF's at the prior mean), and ``S diag(csig2) S^T`` added.  With
    ``iterations = 1`` (the default) this is :func:`_consider_run` over the
    same samples, to rounding; with more, the running step uses the
    iterated update's last linearisation where the start's backlog
    (:meth:`Tracker._consider`) and fixedlag's :func:`consider_path` use the
    prior mean.  Without ``con`` its scratch is zero-size (``csens`` and
    ``csig2`` are then unused: :meth:`Tracker._consider_args` passes
    zero-size arrays).

    Returns
    -------
    done : int
        Samples processed (all of them unless the watch fired).
    repairs : int
        Covariance repairs over those samples.
    diverged : bool
        Whether the last processed sample's watch fired.
    """
    views_, mask = _carve(fbuf, ibuf)
    st, ws, src, _fm, _qm, pp, po, xp, xo, tmp, z, update, n_iter = views_
    n = 12
    nc = st.offset.shape[0]
    q_accel, q_dipole, model_error, gate, spread = st.consts[0], st.consts[1], st.consts[2], st.consts[3], \
        st.consts[4]
    x, p, scale = st.x, st.p, st.scale
    rep = 0
    # the consider term's scratch: zero-size without the term (the same types either way)
    cc, ck = (nc, 12) if con else (0, 0)
    cs = csens.copy()
    ct, hu, hw, kt = np.empty((12, cc)), np.empty((cc, 12)), np.empty((cc, 12)), np.empty((cc, 12))
    kh, add, idx = np.empty((ck, ck)), np.empty((ck, ck)), np.empty(cc, np.int64)
    jac, use, rw = ws.jac, ws.use, ws.rw
    for i0 in range(times.shape[0]):
        row = row0 + i0
        _whiten_one_inline(v[i0], st.offset, st.noise, st.whole, st.hi, st.lo, st.last, st.clipped, z, mask)
        dt = times[i0] - (t_prev if i0 == 0 else times[i0 - 1])
        _cv_predict_inline(dt, q_accel, q_dipole, scale, x, p, xp, pp, tmp)
        rej = rb[row]
        for c in range(nc):
            rej[c] = False
        if update == 1:
            nis, m, _ll, r = _ukf_update(DIPOLE, st.params, src, z, mask, xp, pp, scale, model_error, gate,
                                         st.wm, st.wc, spread, xo, po, rej, ws)
        else:
            nis, m, _ll, _ev, r = _iekf_update_inline(DIPOLE, st.params, src, z, mask, xp, pp, scale, model_error,
                                                      gate, n_iter, xp, xo, po, rej, ws, True)
        x_si = xb[row]
        p_si = pb[row]
        for i in range(n):
            x[i] = xo[i]
            x_si[i] = xo[i] * scale[i]
        for i in range(n):
            for j in range(n):
                p[i, j] = po[i, j]
                p_si[i, j] = po[i, j] * (scale[i] * scale[j])
        nisb[i0] = nis
        usedb[i0] = m
        rep += r
        if con:
            _consider_predict(dt, cs)
            nu = 0
            if update != 1 and m > 0 and nis == nis:
                # the iterated update: through its own factors L, U and A (no gain formed)
                _consider_update_sqrt(cs, ct, ws.lo, ws.um, ws.at, rw, use, m, scale, p_si, csig2)
                nu = -1
            elif m > 0 and nis == nis:
                if update == 1:         # the plain UKF: its Jacobian at the prior mean
                    measure(DIPOLE, xp, scale, st.params, src, ws.si, ws.h, jac)
                for a in range(m):
                    col = use[a]
                    idx[a] = col
                    if update == 1:
                        w = 1.0 / (1.0 + (model_error * ws.h[col]) ** 2)
                    else:
                        w = rw[a] * rw[a]
                    for j in range(n):
                        hu[a, j] = jac[col, j] / scale[j]
                        hw[a, j] = w * hu[a, j]
                nu = m
            if nu >= 0:
                cs, ct = _consider_update(cs, ct, hu, hw, kt, kh, add, idx, nu, p_si, csig2)
        if _watch_push_inline(nis, float(m), st.ring_nis, st.ring_dof, st.ring_ok, st.count, armed, st.bound):
            if con:
                csens[...] = cs
            return i0 + 1, rep, True
    if con:
        csens[...] = cs
    return times.shape[0], rep, False


@dataclass
class Estimates:
    """A run of causal estimates as arrays (:meth:`Tracker.step_block`): the
    fields of :class:`Estimate`, one row per estimate, in the order
    :meth:`Tracker.step` would have returned them."""

    time: np.ndarray
    state: np.ndarray
    covariance: np.ndarray
    valid: np.ndarray
    nis: np.ndarray
    channels_used: np.ndarray
    index: np.ndarray
    rejected: np.ndarray

    def __len__(self) -> int:
        return int(self.time.shape[0])

    def take(self, rows: slice | np.ndarray) -> Estimates:
        """The estimates of ``rows`` (a slice, a boolean mask or indices), every field alike.

        Parameters
        ----------
        rows : slice or (n,) bool array or array of int
            Which rows to keep, as numpy indexing reads them.

        Returns
        -------
        Estimates
            Views of these arrays for a slice, copies otherwise.
        """
        return Estimates(self.time[rows], self.state[rows], self.covariance[rows], self.valid[rows],
                         self.nis[rows], self.channels_used[rows], self.index[rows], self.rejected[rows])

    def listed(self) -> list[Estimate]:
        """The rows as a list of :class:`Estimate` (what :meth:`Tracker.step` returns); state,
        covariance and gated channels are views of these arrays."""
        return [Estimate(float(self.time[i]), self.state[i], self.covariance[i], bool(self.valid[i]),
                         float(self.nis[i]), int(self.channels_used[i]), int(self.index[i]), self.rejected[i])
                for i in range(len(self))]

    @classmethod
    def of(cls, ests: list[Estimate], c: int) -> Estimates:
        """The arrays of a list of :class:`Estimate` (``c`` channels)."""
        n = len(ests)
        if n == 0:
            return cls(np.empty(0), np.empty((0, 12)), np.empty((0, 12, 12)), np.empty(0, bool), np.empty(0),
                       np.empty(0, np.int64), np.empty(0, np.int64), np.empty((0, c), bool))
        return cls(np.array([e.time for e in ests], float), np.array([e.state for e in ests], float),
                   np.array([e.covariance for e in ests], float), np.array([e.valid for e in ests], bool),
                   np.array([e.nis for e in ests], float), np.array([e.channels_used for e in ests], np.int64),
                   np.array([e.index for e in ests], np.int64),
                   np.array([np.zeros(c, bool) if e.rejected is None else e.rejected for e in ests], bool))

    @classmethod
    def join(cls, parts: list[Estimates], c: int) -> Estimates:
        """The parts one after the other."""
        parts = [q for q in parts if len(q)]
        if len(parts) == 1:
            return parts[0]
        if not parts:
            return cls.of([], c)
        return cls(*(np.concatenate([getattr(q, f) for q in parts]) for f in
                     ("time", "state", "covariance", "valid", "nis", "channels_used", "index", "rejected")))


BLOCK = 256
"""Rows of the output blocks (posterior means, covariances, gated channels)
the running :class:`Tracker` allocates at a time; each estimate's arrays are
views of one row."""

ROWS = 1024
"""Rows of the chunks :meth:`Tracker.step_block` hands its running
estimates out of (views of the next free rows: no allocation per call)."""


def _refs(arrays: tuple) -> list[int]:
    """``sys.getrefcount`` of each of ``arrays`` (a tuple that holds them),
    as :meth:`Tracker._rows` reads it of a chunk's arrays.

    Parameters
    ----------
    arrays : tuple of numpy.ndarray

    Returns
    -------
    list of int
    """
    return [sys.getrefcount(a) for a in arrays]


def _free_refs() -> int | None:
    """The count :func:`_refs` gives an array nothing but its tuple holds,
    measured on fresh arrays held so (the way a :class:`Tracker` holds its
    chunks), or None where the count does not tell a held array from a free
    one on this interpreter: unless the count is the same for both arrays, a
    view of one (and a view of that view: numpy's views hold the array that
    owns the memory) raises it by one each and letting them go brings it
    back, no chunk is ever taken again.  The counts are an implementation's
    (CPython's borrowed references, free-threaded builds), hence measured
    here, not assumed; where one under-counted, a chunk still held would be
    handed out again.

    Returns
    -------
    int or None
    """
    held = (np.empty(2), np.empty(2))
    free = _refs(held)
    one = held[1][:1]
    two = one[:1]
    seen = [_refs(held)]
    del two
    seen.append(_refs(held))
    del one
    seen.append(_refs(held))
    f = free[0]
    return f if free == [f, f] and seen == [[f, f + 2], [f, f + 1], [f, f]] else None


FREE_REFS = _free_refs()
"""What :func:`_refs` gives an array only its chunk's tuple holds
(:func:`_free_refs`); None: chunks are never taken again."""

HISTORY_SLACK = 4096
"""Samples the :class:`Tracker`'s ring holds beyond ``history``: the
oldest leave it that many at a time (one call folds them), not on every
call."""

EARLY_LEVEL = 10.0
"""Noise deviations some channel must exceed for the :class:`Tracker` to try
the batch start (``start_level`` is the pointwise seed's); also before its
pre-trigger samples are complete (a record that starts with the signal up).
The batch start's own covariance then decides."""

HISTORY = 1 << 17
"""Samples a running :class:`Tracker` holds at least (its ``history``;
up to :data:`HISTORY_SLACK` more): the latest ones, in a ring, for a
re-seed after a divergence (whose search reads them: the batch start's
window, the integrated flux of the pointwise fits); older ones leave the
ring, their running extremes folded into the whitening's state.  131072
samples: 1.3 s at 100 kHz, longer than any record here (0.08 s at most), so
that a record's re-seeds see all of it.  34 MB at 30 coils."""

STALL = 64
"""Samples over which an integrated signal growing by less than 1 % counts
as stalled (:class:`Tracker`'s seed may then take its best fit so far)."""


@njit(cache=True)
def _consider_predict(dt: float, s: np.ndarray) -> None:
    """The consider sensitivity ``s`` (12, C) through the transition over
    ``dt`` (:func:`~magfilter.models.dynamics_kernel`'s F, SI), in place:
    the position and moment rows gain ``dt`` times their rates' (F's only
    off-diagonal entries)."""
    for a in (0, 1, 2, 6, 7, 8):
        for col in range(s.shape[1]):
            s[a, col] += dt * s[a + 3, col]


@njit(cache=True)
def _consider_update(s: np.ndarray, t: np.ndarray, hu: np.ndarray, hw: np.ndarray, kt: np.ndarray,
                     kh: np.ndarray, add: np.ndarray, idx: np.ndarray, nu: int, p: np.ndarray,
                     sig2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One sample's consider update (:func:`_consider_run`, :func:`causal_block`):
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
def _consider_update_sqrt(s: np.ndarray, t: np.ndarray, lo: np.ndarray, um: np.ndarray, at: np.ndarray,
                          rw: np.ndarray, use: np.ndarray, m: int, scale: np.ndarray, p: np.ndarray,
                          sig2: np.ndarray) -> None:
    """:func:`_consider_update` of an iterated update, through its own square-root
    factors (:func:`causal_block`): ``S <- (I - K H) S - K E`` and ``S diag(sig2) S^T``
    added to ``p`` (12, 12, SI), in place on ``s`` (12, C, SI; ``t`` (12, C) scratch).

    In the update's scaled states (``D = diag(scale)``), with the prior ``P- = L L^T``
    (``lo``), ``A = R^-1/2 H L`` (``at`` = its first ``m`` columns transposed, for the
    channels ``use[:m]`` with ``R^-1/2`` = ``rw``) and ``M = I + A^T A = U U^T`` (``um``),
    the posterior is ``P = L M^-1 L^T``, so ``K = P H^T R^-1 = L M^-1 A^T R^-1/2`` and
    ``I - K H = L M^-1 L^-1``::

        S <- D L U^-T U^-1 (L^-1 D^-1 S - A^T R^-1/2 E)

    four triangular passes over 12 x C (``78 C`` products each) and ``S Sigma S^T``'s
    lower triangle (``78 C``): about 11,700 products a sample at 30 coils against
    :func:`_consider_update`'s 17,300 (``K^T``, ``K H``, ``(K H) S``, ``S Sigma S^T``
    in full).  The same maths as :func:`_consider_update` on the posterior ``L M^-1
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
def _consider_run(times: np.ndarray, t_prev: float, sens: np.ndarray, x: np.ndarray, params: np.ndarray,
                  used: np.ndarray, p: np.ndarray, sig2: np.ndarray, me: float, path: np.ndarray) -> np.ndarray:
    """The loop of :meth:`Tracker._consider`, compiled: over the samples
    ``i`` of ``p`` (M, 12, 12: the posteriors, SI; widened in place), the
    consider sensitivity ``sens`` (12, C) carried by the transition from
    the sample before (at ``t_prev``; none for ``i = 0`` if ``t_prev`` is
    NaN), then through the update on the channels it used (``used[i]``:
    the whitening's usable mask, less the gated channels, on samples whose
    update was made): the gain from ``p[i]`` and the point dipole's
    Jacobian ``H`` at ``x[i]``, the update's linearisation point (its
    prior mean; SI, whitened ``params``; model error ``me`` on the
    predicted voltage there), and ``S diag(sig2) S^T`` added to ``p[i]``
    (:func:`_consider_update`, which :func:`causal_block` runs in the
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
    """:func:`_consider_run` with the measurement model ``(model, params,
    src)`` of :func:`kernel_source` (a finite magnet, disc coils) in place of
    the point dipole's: the Jacobian at ``x[i]`` is that source's, as its
    filter's update uses (:func:`consider_path`).  Returns the last
    sensitivity; ``path`` as :func:`_consider_run`'s."""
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
            _consider_predict(times[i] - (times[i - 1] if i > 0 else t_prev), s)
        measure(model, x[i], one, params, src, si, h, jac)
        nu = 0
        for col in range(c):
            if used[i, col]:
                idx[nu] = col
                w = 1.0 / (1.0 + (me * h[col]) ** 2)
                for j in range(12):
                    hu[nu, j] = jac[col, j]
                    hw[nu, j] = w * jac[col, j]
                nu += 1
        s, t = _consider_update(s, t, hu, hw, kt, kh, add, idx, nu, p[i], sig2)
        if keep:
            path[i] = s
    return s


@njit(cache=True)
def _fold_rows(v: np.ndarray, offset: np.ndarray, noise: np.ndarray, whole: np.ndarray, hi: np.ndarray,
               lo: np.ndarray, last: np.ndarray, clipped: np.ndarray) -> None:
    """The samples ``v`` (M, C) through the causal whitening's state (running
    extremes ``hi``, ``lo``, last two samples ``last``, clipped counts; in
    place, :func:`~magfilter.estimators.causal_kernel.whiten_one` sample by
    sample), their whitened values dropped: what :class:`Tracker` keeps of
    the samples that leave its ring."""
    z = np.empty(v.shape[1])
    mask = np.empty(v.shape[1], np.bool_)
    for i in range(v.shape[0]):
        whiten_one(v[i], offset, noise, whole, hi, lo, last, clipped, z, mask)


def passed_peak(snr: np.ndarray, determined: np.ndarray) -> bool:
    """Whether the signal so far has passed its peak or stopped growing (a
    projectile at rest), so that the best pointwise fit so far may start the
    filter when none reaches ``init_position_std``: later samples will not be
    better determined.

    Parameters
    ----------
    snr : (N,) array
        Largest channel's integrated signal-to-noise ratio at each sample
        since the trigger (:func:`magfilter.estimators.fluxfit.determined_samples`).
    determined : (N,) bool array
        Its mask of samples where the field says something.

    Returns
    -------
    bool
        True once the ratio has fallen below half its largest value, or grown
        by less than 1 % over the last :data:`STALL` samples, and only if some
        sample was determined: before that the integrated flux is the noise's
        random walk, whose rises and falls say nothing of the projectile's
        passage (a walk that peaked at 9.4 and fell to 3.3 once started a
        pointwise seed 92 samples before the data determined the state).
    """
    if snr.size == 0 or not np.any(determined):
        return False
    top = np.max(snr)
    return bool(snr[-1] < 0.5 * top or (snr.size > STALL and np.max(snr[-STALL:]) <= 1.01 * np.max(snr[:-STALL])))


class Tracker:
    """Streaming filter (the configured update): feed samples as they arrive,
    get causal estimates.  ``magfilter track --method ukf`` is this procedure
    run over the record (:func:`causal_run`), so the two agree to rounding.

    The first ``pretrigger`` samples fix the level the start waits for.
    Samples are buffered until the start can start the filter: with
    ``[seed] start = "batch"`` (default) the batch start at the last sample
    but one (:meth:`BatchStart.attempt` on the samples seen so far, with
    their channel analysis and, if ``[health] polarity_check``, the polarity
    check on them), tried also before the pre-trigger is complete on a
    record whose signal is up already (some channel above
    :data:`EARLY_LEVEL` noise deviations); the pointwise seed below only
    once the signal has passed its peak or stalled (on a record without a
    pre-trigger, first the batch start accepted up to ``[seed]
    max_position_std``: :meth:`_passed_batch`).  With ``"pointwise"``:
    the pointwise seed (:func:`magfilter.estimators.seed.initial_state`);
    attempts are made every
    ``retry`` samples once some channel exceeds ``start_level`` noise
    deviations (and from then on, whatever the level), provided that,
    while the signal still rises, one cold fit at the latest usable sample is
    good enough to seed from (:meth:`_probe`): cheap tests before the
    seed's fits.  The seed takes the best fit found when none reaches
    ``init_position_std`` only once the signal has passed its peak (below
    half its largest integrated signal-to-noise ratio so far) or stopped
    growing (by less than 1 % over :data:`STALL` samples), and only once some
    sample was determined (:func:`passed_peak`): before that,
    a later sample may be better determined, and the best so far may be a
    confident wrong fit.  The buffer is then filtered at once and every later
    sample costs one compiled update.  The masks are :class:`Observations`'.

    The running filter's update has the conditional gate as well as the
    per-channel one (:func:`_outlier_gate`): spikes, which the causal masks
    cannot find, are left out where the sample's other channels contradict
    them.  A record without a pre-trigger gets its offsets from the batch
    start's fit when zero offsets do not fit (:class:`BatchStart` with
    ``offsets``; ``auto_offsets_source`` says so); the filter takes them as
    exact, and the covariances it publishes carry their error
    (:meth:`_consider`); or, with ``[ukf] offset_states`` on (``auto``: in
    :func:`causal_run` where the offsets are the batch start's), it carries
    each coil's offset as a state it updates (:func:`offsets_block`: the
    augmented Kalman update, the offsets linear in the voltages), from the
    start's joint covariance (:func:`offset_states_prior`), with no offset
    noise and no consider term (the augmented covariance carries their
    error).  A quiet pre-trigger whose far field, predicted
    from the start, exceeds one sample's noise on some coil
    (:func:`~magfilter.preprocess.far_field_held`, the rule of
    :func:`~magfilter.estimators.offsets.first_pass_offsets`) keeps its
    corrected offsets with a std of at least the far field taken out, in
    the noise and in the published covariances the same way; its batch
    start is fitted again about those offsets until the far field predicted
    from it settles (:meth:`BatchStart._far_field_refit`).

    Divergence recovery (``[ukf] recoveries`` times at most): when the NIS of
    the trailing ``divergence_window`` processed samples leaves its
    chi-square bound at :data:`RECOVER_PROB`, the running filter goes on
    while a new start is sought (every ``retry`` samples, the batch start
    over the samples from that one on) from that sample on;
    when one is found the filter restarts from it and the estimates since
    its first sample are published again.

    Parameters
    ----------
    coils : CoilArray
    config : dict, optional
        As :func:`magfilter.config.load_config` returns (or a dict of overrides).
    noise_std : (C,) array, optional
        Known channel noise, V.
    pretrigger : int
        Samples of the quiet record start used for offsets and noise of the
        start level.
    retry : int
        Samples between attempts to start the filter.
    start_level : float
        Attempts begin once some channel exceeds this many noise deviations.
    history : int
        Samples held once the filter runs (:data:`HISTORY`): the latest
        ones (at least ``history``, up to :data:`HISTORY_SLACK` more), in a
        ring, so that memory stays flat however long
        the stream (the running filter needs only the last sample; a re-seed
        searches the samples it holds, the integrated flux of its pointwise
        fits starts at the oldest).  Until the first start every sample is
        held (the start's channel analysis and integrated flux read them
        all from the record's first).  The samples that leave the ring pass
        through the causal whitening's state first (running extremes, last
        samples, clipped counts: :func:`_fold_rows`), so that a re-seed's
        masks are those of the whole record; the pre-trigger's samples are
        kept apart for its far-field correction.  On a record of at most
        ``history`` samples nothing leaves: the result is that of a Tracker
        holding every sample, to the bit.

    Attributes
    ----------
    init : (k0, x0, p0)
        The seed the filter started from (once running; the latest re-seed).
    recoveries : list of int
        First samples of the re-seeded runs.
    attempts : int
        Seed attempts made (batch-start attempts and pointwise seeds; calls the
        batch start's cap skipped, or made with too short a window, are not counted).
    probes : int
        One-fit tests made before an attempt (:meth:`_probe`).
    offline : bool
        Set by :func:`causal_run` (the whole-record run): ``[ukf]
        offset_states = "auto"`` then carries the offsets as states where
        the batch start estimated them (:func:`offset_states_decision`);
        False (a running stream): never.
    lookahead : Shot or None
        Set by :func:`causal_run` to the record: a start whose offsets
        become states is checked against the record after it
        (:func:`start_offsets_checked`,
        the track's ``auto_start_offsets_check``); None (a running stream):
        the causal check instead (:class:`CausalStartCheck`, at looks 64 x
        2^j samples after the start; also with ``[ukf] start_offsets_check
        = "causal"``; none with ``"off"``).
    start_checks : list of (int, dict)
        Each checked start's sample and the check's figures (a causal
        check's: the latest look's, :meth:`CausalStartCheck.figures`).
    """

    def __init__(self, coils, config: Config | dict | None = None, noise_std: np.ndarray | None = None,
                 pretrigger: int = 200, retry: int = 16, start_level: float = 50.0, history: int = HISTORY):
        if int(history) < 4 * int(retry) or int(history) < 64:
            raise ValueError(f"Tracker: history {history} is too short (at least 64 samples and 4 retry)")
        self.coils = coils
        self.history = int(history)
        self.cfg = as_config(config)
        self.noise_std = noise_std
        self.pretrigger = int(pretrigger)
        self.retry = int(retry)
        self.start_level = float(start_level)
        self.init = None
        self.recoveries: list[int] = []
        self.attempts = 0
        self.probes = 0
        self.repairs = 0
        self.flipped = np.zeros(len(coils), bool)
        self._quiet = None
        self._n = 0                              # samples so far: times _t[:_n], voltages _v[:_n]
        self._t = np.empty(1024)
        self._v = np.empty((1024, len(coils)))
        # once running, a ring of history + HISTORY_SLACK samples: sample k at k % _cap, those from _b to _n held
        self._cap: int | None = None
        self._b = 0
        self._t_last = float("nan")              # the last sample's time
        self._snap: tuple | None = None          # the whitening's state after sample _b - 1
        self._head: tuple | None = None          # the pre-trigger's times and voltages (a re-seed's far field)
        self._state: tuple[np.ndarray, np.ndarray] | None = None
        self._ch = None
        self.meas: Observations | None = None
        self._last_try = -10 ** 9
        self._seek: int | None = None            # diverged: a re-seed is sought from this sample
        self._learnt: tuple | None = None        # the offsets as states' estimates there (_reseed_channels)
        self._search: tuple[int, BatchStart, int] | None = None  # the batch start's search (its window start, oldest)
        self._cold: tuple[tuple, dict] | None = None  # a re-seed's pointwise cold fits, by sample (initial_state)
        self.start_info: dict = {}               # what the latest start decided (track attrs)
        self._cons: list | None = None           # the start's offsets' consider term (_consider)
        # the step's consider arguments where no term is in force (zero-size, unused): made once, not
        # on every sample
        self._no_cons = (np.zeros((12, 0)), np.zeros(0), False)
        self._opts = filter_options(self.cfg)
        o = self._opts
        self._w = merwe_weights(12, o["alpha"], o["beta"], o["kappa"])
        self._qa, self._qd = float(self.cfg.model.q_accel), float(self.cfg.model.q_dipole)
        self._window = int(self.cfg.ukf.divergence_window)
        self._max_rec = int(self.cfg.ukf.recoveries)
        self._scale: np.ndarray | None = None
        self._bound: np.ndarray | None = None    # chi-square bound of the divergence watch by degrees of freedom
        self._kernel = None                      # the compiled step, its state buffers and output blocks
        self._F = self._I = None
        self._st = None
        self._blk: tuple = ()
        self._row = 0
        self._chunk: tuple = ()                  # step_block's output rows (_rows)
        self._chunk_at = ROWS
        self._spare: tuple = ()                  # the chunk before it (_rows: reused once nothing holds it)
        self.offline = False                     # causal_run's whole-record run ([ukf] offset_states = auto)
        self._aug: tuple | None = None           # the offsets as states: augmented mean and covariance
        self.lookahead: Shot | None = None       # causal_run's record: the start's offsets checked on it
        self.start_checks: list[tuple[int, dict]] = []   # (start sample, the check's figures) of each start checked
        self._causal: CausalStartCheck | None = None    # the causal check of the running start's offsets

    @property
    def running(self) -> bool:
        """True once the filter has started."""
        return self._state is not None

    @property
    def samples(self) -> int:
        """Samples fed so far."""
        return self._n

    @property
    def oldest(self) -> int:
        """The oldest sample held (0 until the ring has been filled once; see ``history``)."""
        return self._b

    def _keep(self, times: np.ndarray | float, voltages: np.ndarray) -> None:
        """Append samples (a float time and a (C,) row, or (n,) times and
        (n, C) rows) to the history: arrays grown by doubling until the
        first start (no object per sample), then the ring (:meth:`_ring_keep`)."""
        n = self._n
        one = isinstance(times, float)
        if self._cap is not None:
            self._ring_keep(np.full(1, times) if one else times, voltages.reshape(1, -1) if one else voltages)
            return
        end = n + 1 if one else n + len(times)
        if end > self._t.shape[0]:
            size = max(2 * self._t.shape[0], end)
            t, v = np.empty(size), np.empty((size, self._v.shape[1]))
            t[:n], v[:n] = self._t[:n], self._v[:n]
            self._t, self._v = t, v
        if one:
            self._t[n] = times
            self._v[n] = voltages
        else:
            self._t[n:end] = times
            self._v[n:end] = voltages
        self._n = end
        if end:
            self._t_last = float(self._t[end - 1])

    def _ring(self, a: int, b: int) -> list[slice]:
        """The ring's slices holding samples ``a .. b - 1`` (held ones), in order."""
        if b <= a:
            return []
        cap = self._cap
        i = a % cap
        if b - a <= cap - i:
            return [slice(i, i + b - a)]
        return [slice(i, cap), slice(0, b - a - (cap - i))]

    def _fold(self, v: np.ndarray) -> None:
        """Samples leaving the ring: through the whitening's state (:func:`_fold_rows`)."""
        if v.shape[0]:
            m = self.meas
            _fold_rows(np.ascontiguousarray(v), m.offset, m.noise, m.whole, *self._snap)

    def _ring_keep(self, ts: np.ndarray, vs: np.ndarray) -> None:
        """Append samples to the ring; those they push out (the oldest held)
        are folded into the whitening's state first."""
        n, m, cap = self._n, ts.shape[0], self._cap
        end = n + m
        i = n % cap
        if end - self._b <= cap and i + m <= cap:    # room, no wrap: the common case
            self._t[i:i + m] = ts
            self._v[i:i + m] = vs
            self._n = end
            self._t_last = float(ts[-1])
            return
        b = self._b if end - self._b <= cap else max(self._b, end - self.history)
        if b > self._b:
            for sl in self._ring(self._b, min(b, n)):
                self._fold(self._v[sl])
            if b > n:
                self._fold(vs[:b - n])
            self._b = b
        j = max(b - n, 0)
        at = j
        for sl in self._ring(n + j, end):
            w = sl.stop - sl.start
            self._t[sl] = ts[at:at + w]
            self._v[sl] = vs[at:at + w]
            at += w
        self._n = end
        self._t_last = float(ts[-1])

    def _to_ring(self) -> None:
        """At the first start: the samples so far into the ring (the latest
        ``history`` of them; the older ones folded into the whitening's state), and the
        pre-trigger's samples kept apart."""
        n, cap, c = self._n, self.history + HISTORY_SLACK, len(self.coils)
        npre = min(int(self._ch.n_pretrigger), n)
        self._head = (self._t[:npre].copy(), self._v[:npre].copy())
        self._snap = (np.full(c, -np.inf), np.full(c, np.inf), np.full((2, c), np.nan), np.zeros(c, np.int64))
        t, v = self._t, self._v
        self._t, self._v, self._cap = np.empty(cap), np.empty((cap, c)), cap
        b = max(n - self.history, 0)
        self._fold(v[:b])
        self._b = self._n = b
        self._ring_keep(t[b:n], v[b:n])

    def _shot(self) -> Shot:
        """The samples held, as a shot (from sample :attr:`oldest`: index ``k`` is sample ``oldest + k``)."""
        n = self._n
        if self._cap is None:
            t, v = self._t[:n].copy(), self._v[:n].copy()
        else:
            parts = self._ring(self._b, n)
            t = np.concatenate([self._t[sl] for sl in parts])
            v = np.concatenate([self._v[sl] for sl in parts])
        return Shot(t, v, self.coils, noise_std=self.noise_std, source="stream")

    def _seed(self, shot: Shot, ch):
        """The start ``((k0, x0, p0), info)`` on ``shot`` (the samples so far), or None: with
        ``[seed] start = "batch"`` the batch start at the last sample but one
        (:class:`BatchStart`, one search per window start, warm from its
        previous attempt), which :func:`scan_start` makes on a whole record;
        else, or once the signal has passed its peak or stalled with no batch
        start accepted, the pointwise seed (on a record without a
        pre-trigger, first :meth:`_passed_batch`)."""
        from ..data import MagfilterError
        from .fluxfit import determined_samples, flux_problem

        first = max(int(ch.trigger), 0)
        note: dict = {}
        if self.cfg.seed.start == "batch":
            first_at = first + self._b               # the window's first sample, in the stream
            if self._search is None or self._search[0] != first_at:
                self._search = (first_at, BatchStart(self.cfg, offsets=True), self._b)
            elif self._search[2] != self._b:         # samples left the ring during the search
                self._search[1].rebase(self._b - self._search[2])
                self._search = (first_at, self._search[1], self._b)
            search = self._search[1]
            made = search.attempts
            got = search.attempt(shot, ch, shot.n_samples - 2, first)
            self.attempts += search.attempts - made
            if got is not None:
                return got
            if search.cap_note():
                note["auto_start_cap"] = search.cap_note()
                if self._seek is not None:
                    # a re-seed search capped while the filter runs on: said in the track
                    self.start_info = dict(self.start_info, **note)
        with np.errstate(all="ignore"):
            determined, snr = determined_samples(flux_problem(shot, ch), self.cfg.seed)
        if snr.size <= first:
            return None
        passed = passed_peak(snr[first:], determined[first:])
        if self.cfg.seed.start == "batch" and not passed:
            return None
        if not passed:
            self.probes += 1
            if not self._probe(shot, ch):
                return None
        self.attempts += 1
        # a re-seed keeps its channel analysis: its cold fits carry over to the next try
        if self._seek is None:
            cold = None
        else:
            if self._cold is None or self._cold[0] != (self._seek, self._b):
                self._cold = ((self._seek, self._b), {})
            cold = self._cold[1]
        try:
            k0, x0, p0, info = initial_state(shot, self.cfg, ch, fallback=passed, cold=cold)
        except MagfilterError:
            return None
        if passed and self.cfg.seed.start == "batch" and not ch.n_pretrigger:
            got = self._passed_batch(shot, ch, first)
            if got is not None:
                got[1].update(note)
                return got
        return (k0, x0, p0), dict(info, init_source="pointwise",
                                  auto_init=_pointwise_why(k0, False, self.cfg.seed.start), **note)

    def _passed_batch(self, shot: Shot, ch, first: int) -> tuple[tuple[int, np.ndarray, np.ndarray], dict] | None:
        """Where the pointwise fallback would start the filter (the signal
        passed its peak with no batch start accepted) on a record without a
        pre-trigger: the batch start at the last sample but one accepted up
        to ``[seed] max_position_std`` (the fallback's own limit) instead
        of ``start_position_std``, warm from the search's last consistent
        solve; ``((k0, x0, p0), info)`` or None (then the pointwise seed, as
        before).  Only in its place: where no pointwise seed is determined
        the Tracker waits as before (a wide batch start with the offsets
        unknown, accepted there, made complex_manoeuvre late 0.1 % with
        every fault, seed 2, 2.76 mm at coverage 0.72 against 1.49 at 1.00).

        The pointwise seed integrates the field from the record's first
        sample, which it takes as zero less a far field extrapolated from
        its own fits; without a pre-trigger that sample is near the array,
        and the seed's covariance leaves the constant's error out (process
        model 0.7 m start, 0.1 %, seed 16: the seed 74 mm off along x at 8
        of its deviations, position NEES 68; fed the true constant, 2 mm at
        NEES 1).  The batch solve fits the voltages, which hold no such
        constant, and its covariance is the solve's (the same shot: 2 mm at
        a position std of 3.4 mm, rejected by the 3 mm limit only).
        """
        import dataclasses

        sc = self.cfg.seed
        cfg = dataclasses.replace(self.cfg, seed=dataclasses.replace(sc, start_position_std=float(sc.max_position_std)))
        wide = BatchStart(cfg, offsets=True)
        if self._search is not None:
            wide.trajectory = self._search[1].trajectory
        got = wide.attempt(shot, ch, shot.n_samples - 2, first)
        self.attempts += wide.attempts
        if got is None:
            return None
        said = got[1]["auto_init"].replace("< [seed] start_position_std", "< [seed] max_position_std")
        # (its offsets' covariance as the fit's: where it is too narrow for the offsets as states, the check
        # of the start's offsets widens it, start_offsets_checked)
        got[1]["auto_init"] = (said + "; the signal had passed its peak with no start below [seed] start_position_std"
                               ", and without a pre-trigger the pointwise seed's constant of integration is not known")
        return got

    def _probe(self, shot: Shot, ch) -> bool:
        """The cheap test before a full seed: one cold fit at the latest
        sample a seed could start from (``init_window`` + 1 before the end).
        While the signal rises, an earlier sample is not better determined:
        if this one is not (position std below ``init_position_std``, inside
        the grown box) the seed's scan would find none."""
        from .seed import determined_at

        k = shot.n_samples - int(self.cfg.seed.init_window) - 2
        return k >= max(ch.trigger, 0) and determined_at(shot, ch, k, self.cfg.seed)

    def _try_start(self) -> Estimates | None:
        """A start (or, while a re-seed is sought, a re-seed) on the samples
        held: the backlog's estimates from its first sample, or None."""
        import dataclasses

        shot = self._shot()
        if self._seek is None:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                ch = analyse_channels(shot)
            early = shot.n_samples < self.pretrigger
            if ch.trigger >= shot.n_samples - 1 or (ch.n_pretrigger == 0 and self.cfg.seed.start != "batch"):
                return None
            if early:
                # before the pre-trigger is complete, only on a record whose signal is up already
                with np.errstate(invalid="ignore"):
                    level = np.nanmax(np.abs(shot.voltage - ch.offset) / ch.noise)
                if not level > EARLY_LEVEL:
                    return None
            got = self._seed(shot, ch)
            if got is None:
                return None
            init, info = got
            if self.cfg.health.polarity_check:
                from ..health import polarity_check

                # judged on the seed's window only (the fits there are determined; earlier,
                # weaker samples of a prefix give slopes of either sign)
                among = np.zeros(shot.n_samples, bool)
                among[max(init[0] - int(self.cfg.seed.init_window), 0):] = True
                flipped = polarity_check(shot, ch, among=among, seed=self.cfg.seed)[0]
                if flipped.any():
                    ch.flipped = flipped
                    got = self._seed(shot, ch)
                    if got is None:
                        return None
                    init, info = got
                self.flipped = ch.flipped
        else:
            b = self._b                          # the shot held starts at sample b
            base = self._reseed_channels()
            ch = dataclasses.replace(base, trigger=max(self._seek, b) - b)
            if b and ch.saturated is not None:
                ch = dataclasses.replace(ch, saturated=ch.saturated[b:], spikes=ch.spikes[b:])
            got = self._seed(shot, ch)
            if got is None or got[0][0] > shot.n_samples - 1:
                return None
            init, info = got
            ch = base
            self.recoveries.append(int(init[0]) + b)
            self._seek = None
            self.start_info = info
            return self._start(shot, ch, init, b)
        self.start_info = info
        return self._start(shot, ch, init)

    def _reseed_channels(self):
        """The channels a re-seed fits and restarts with: the running
        filter's, and after a run with the offsets as states, with the
        offsets it had learnt at the divergence in force (:meth:`offset_states`
        then; their std its covariance's), not its start's, which a re-seed
        would otherwise take as exact (review 13 finding 2: straight_yaw late
        with offsets, 0.1 %, a re-seed at sample 407 restarted on offsets
        0.32 noise deviations rms off where the states had them to 0.055).
        Only samples before the re-seed's window (which begins at the
        divergence) informed them: no sample counts twice.  Their kind stays
        ``batch start`` (estimates from the data: the re-seed's batch start
        does not fit them again, and ``auto`` takes them as exact, their std
        in the noise; ``on`` carries them as states again, uncorrelated)."""
        if self._learnt is None:
            return self._ch
        off, std = self._learnt
        return self._ch.with_offsets(off, std, "batch start", f"the offsets as states' estimates at the divergence "
                                     f"(sample {self._seek}), from {self._ch.offset_source}")

    def _start(self, shot: Shot, ch, init, base: int = 0) -> Estimates:
        """Start (or restart) the filter from ``init`` on ``shot`` (the
        samples held, from sample ``base`` on: ``init[0]`` is the shot's
        index); returns the backlog's estimates, from the start's first
        sample to the last one held, as arrays."""
        self.init = (int(init[0]) + base, init[1], init[2])
        from ..preprocess import FAR_FIELD_HELD, far_field_held, far_field_offsets

        # the filter takes the offsets as exact: less the far field in the pre-trigger (or the batch
        # start's estimates where none measured them), their std in the noise
        exact = ch.offset_kind == "pretrigger" and ch.offsets_exact
        if base == 0:
            ch = far_field_offsets(shot, ch, init[0], init[1], init[2])   # the start's covariance: the std
        else:
            # the pre-trigger has left the ring: its samples kept apart, and the start's time
            ht, hv = self._head
            k0 = int(init[0]) + base
            if k0 >= ht.size:
                ht, hv = np.r_[ht, shot.time[init[0]]], np.vstack([hv, shot.voltage[init[0]]])
            hs = Shot(ht, hv, self.coils, noise_std=self.noise_std, source="stream")
            ch = far_field_offsets(hs, ch, min(k0, self._head[0].size), init[1], init[2])
        if "init_offsets_V" in self.start_info and not ch.offsets_from_data:
            ch = start_offsets(ch, self.start_info)
            self._cons = []
        elif ch.far_field_V is not None and ch.offset_std is not None and self.cfg.health.offsets == "auto" \
                and exact and far_field_held(ch) > FAR_FIELD_HELD:
            # a quiet pre-trigger that held the far field above one sample's noise on some coil (the rule
            # of offsets.first_pass_offsets, which the causal start cannot follow: no first pass over the
            # record): the corrected offsets' error is bounded by the whole correction, not by the
            # prediction's std (tumbling late 0.1 %: 1.0-1.3 noise deviations rms, up to 2.9, against a
            # std of 0.22), and the published covariances carry it (_consider)
            ch = ch.with_offsets(ch.offset, np.maximum(ch.offset_std, np.abs(ch.far_field_V)), ch.offset_kind,
                                 f"{ch.offset_source}; std at least the far field taken out (the window held "
                                 f"up to {far_field_held(ch):.3g} noise deviations)", far_field_V=ch.far_field_V)
            self._cons = []
        aug, aug_why = offset_states_decision(self.cfg.ukf.offset_states, ch, self.start_info, self.offline)
        self.start_info["auto_offset_states"] = aug_why + (offset_states_update_said(self._opts["update"]) if aug
                                                           else "")
        # (the channels the filter runs with; with the offsets as states their error is a state, not noise)
        fch = self._ch = ch if aug else ch.with_offset_noise()
        if fch.offset_noise and self.cfg.ukf.consider_offsets == "all":    # ("auto": start, as stream runs)
            # any offsets' estimate with a std (also the pre-trigger's mean, n samples: noise / sqrt n, the
            # same error on every sample, which the std in each sample's noise does not represent): its
            # error in the published covariances (ukf 1 % far seed 1, 20 draws: coverage 0.88 -> 0.93, NEES
            # 14.5 -> 12.8; ukf_updates.md session 12)
            self._cons = []
        if self._cons is not None:
            # from this start on: its offsets' error, whitened by the filter's noise, and no effect yet
            s0 = np.zeros((12, len(self.coils)))
            if "init_offsets_response" in self.start_info:
                # the start's own error through the offsets (its covariance has that part too: left in)
                s0 = self.start_info["init_offsets_response"] * (fch.noise / ch.noise)[None]
            self._cons = [np.nan, np.array(s0, dtype=float),
                          np.ascontiguousarray((fch.offset_std / fch.noise) ** 2, dtype=float),
                          measurement_params(self.coils.position, self.coils.axis, self.coils.sensitivity / fch.noise),
                          np.zeros((0, 12, len(self.coils))), float(self._opts["model_error"])]
        if aug:
            self._cons = None                    # the offsets are states: their error is in the covariance
        self.start_info["auto_offset_noise"] = offset_noise_said(ch, fch)
        self.start_info["auto_offsets_far_field"] = far_field_said(ch)
        self.meas = m = Observations(self.coils, fch)
        if base:
            # the whitening's state after the samples that left the ring
            m._hi, m._lo, m._last, m.clipped = (a.copy() for a in self._snap)
        zm = m.whiten(shot.voltage)
        o = dict(self._opts, backend="fast")
        if aug:
            y0, pa0 = offset_states_prior(fch, self.start_info, init, float(self.cfg.ukf.offset_prior))
            mode = self.cfg.ukf.start_offsets_check
            if self.lookahead is not None and mode == "auto":
                pa0 = self._check_start_offsets(fch, init, base, y0, pa0)
            run, self._aug = offsets_filter(shot, self._qa, self._qd, init, fch, zm, y0, pa0,
                                            float(o["model_error"]), float(o["gate"]), int(o["iterations"]))
            self._causal = self._causal_check(int(init[0]) + base, y0, pa0, mode)
        else:
            self._aug = self._causal = None
            self.start_info["auto_start_offsets_check"] = ("not made: the offsets are not states of the filter "
                                                           "(auto_offset_states)")
            run = run_filter(shot, self._qa, self._qd, init, fch, **o, zmask=zm, outlier_gate=True)
        self.repairs += run.repairs
        self._state = (run.x[-1], run.p[-1])
        sc = self._scale = state_scale(init[1])
        c = len(self.coils)
        # the compiled step's state (:data:`~magfilter.estimators.causal_kernel.StepState`): the
        # Observations, the last posterior (scaled), the divergence watch; the Observations then
        # keep their running state in it
        o = self._opts
        self._F, self._I = new_state(c, self._window, UPDATES[o["update"]], int(o["iterations"]))
        st = views(self._F, self._I)
        wm, wc, spread = self._w
        for name, value in (("offset", m.offset), ("noise", m.noise), ("hi", m._hi), ("lo", m._lo),
                            ("last", m._last), ("params", m.params), ("x", run.x[-1] / sc),
                            ("p", run.p[-1] / np.outer(sc, sc)), ("scale", sc), ("wm", wm), ("wc", wc),
                            ("consts", (self._qa, self._qd, o["model_error"], o["gate"], spread)),
                            ("whole", m.whole), ("clipped", m.clipped)):
            getattr(st, name)[...] = value
        if self._bound is None or self._bound.size != st.bound.size:
            self._bound = chi2.ppf(RECOVER_PROB, np.maximum(np.arange(st.bound.size), 1))
        st.bound[:] = self._bound
        m._hi, m._lo, m._last, m.clipped = st.hi, st.lo, st.last, st.clipped
        self._st = st
        self._kernel = causal_step if self._aug is None else self._offsets_step
        self._row = BLOCK
        ks = np.arange(run.k0, shot.n_samples)
        pk = run.p[run.k0:]
        # the channels each update used: the whitening's usable mask (clipped runs, rails, missing and
        # whole channels out) less the gated ones, on samples with an update
        used = zm[1][ks] & ~run.rejected[ks] & np.isfinite(run.nis[ks])[:, None]
        self._consider(shot.time[ks], run.x_prior[ks], pk, used)
        nis = np.ascontiguousarray(run.nis[ks], dtype=float)
        dof = np.ascontiguousarray(run.n_used[ks], dtype=float)
        out = Estimates(shot.time[ks], run.x[ks], pk, np.ones(ks.size, bool), nis, run.n_used[ks].astype(np.int64),
                        ks + base, run.rejected[ks])
        first = watch_run(nis, dof, st.ring_nis, st.ring_dof, st.ring_ok, st.count, self._armed(), st.bound)
        if self._cap is None:
            self._to_ring()
        if first >= 0:
            self._diverged(int(ks[first]) + base)
        if self._causal is not None and self._causal.due == self._n:
            self._causal_look()
        return out

    def _causal_check(self, k0: int, y0: np.ndarray, pa0: np.ndarray, mode: str) -> CausalStartCheck | None:
        """The causal check of the start's offsets (:class:`CausalStartCheck`) where the Tracker has no record
        after the start (a running stream; ``[ukf] start_offsets_check = "causal"``: always), or None; the
        track's ``auto_start_offsets_check`` says which."""
        if mode == "off":
            self.start_info["auto_start_offsets_check"] = "not made ([ukf] start_offsets_check = off)"
            return None
        if self.lookahead is not None and mode == "auto":
            return None                          # (the record after the start was read: start_offsets_checked)
        if "init_offsets_cov" not in self.start_info:
            self.start_info["auto_start_offsets_check"] = ("not made: the offsets in force are not a batch start's "
                                                           "estimates")
            return None
        known = np.diag(np.asarray(self.start_info["init_offsets_cov"], float)) > 0.0
        chk = CausalStartCheck(k0, y0, pa0, known, self._n)
        self.start_checks.append((k0, {}))
        self.start_info["auto_start_offsets_check"] = chk.said()
        return chk

    def _causal_look(self) -> None:
        """The causal check's look due now (the running offsets as states); where it fails, the running
        posterior becomes the widened prior's (:meth:`CausalStartCheck.look`), and the track says so."""
        chk = self._causal
        got = chk.look(self._aug[0], self._aug[1])
        if got is not None:
            y, pa = self._aug[0], self._aug[1]
            y[...], pa[...] = got
            sc = self._scale
            self._st.x[...] = y[:12]
            self._st.p[...] = pa[:12, :12]
            self._state = (y[:12] * sc, pa[:12, :12] * np.outer(sc, sc))
            r = chk.looks[-1]
            warnings.warn(f"Tracker: the start's offsets failed the causal check at sample {r['sample']} (p = "
                          f"{r['p']:.2g} < {r['level']:.2g}): the offsets' prior widened {r['widened']:.3g}x in std "
                          "from here on (auto_start_offsets_check)", stacklevel=3)
        figures = chk.figures()
        self.start_checks[-1] = (chk.k0, figures)
        self.start_info.update(figures, auto_start_offsets_check=chk.said())

    def _check_start_offsets(self, fch, init, base: int, y0: np.ndarray, pa0: np.ndarray) -> np.ndarray:
        """The start's offsets against the samples after it (:func:`start_offsets_checked`); returns
        the augmented prior covariance to start from (``pa0``, or widened where the check fails)."""
        k0 = int(init[0]) + base
        pa, figures, said = start_offsets_checked(self.lookahead, fch, k0, init, y0, pa0, self.start_info,
                                                  self._qa, self._qd, float(self._opts["model_error"]),
                                                  float(self._opts["gate"]), int(self._opts["iterations"]))
        self.start_checks.append((k0, figures))
        self.start_info.update(figures, auto_start_offsets_check=said)
        return pa

    def _consider(self, times: np.ndarray, x: np.ndarray, p: np.ndarray, used: np.ndarray) -> None:
        """Add to the published covariances ``p`` (M, 12, 12), in place, the
        error of the offsets in force (the pre-trigger's mean, less its far
        field, or the batch start's estimates, :func:`start_offsets`; with
        ``[ukf] consider_offsets = "all"``, else only the last two): a
        Schmidt (consider) term ``S Sigma S^T``.

        The filter takes those offsets as exact, so their error ``e``
        (whitened, ``Sigma`` diagonal from their std) is the same on every
        sample and enters each update through the gain: the state's error
        carries ``S e`` with ``S_k = (I - K_k H_k) F_k S_(k-1) - K_k E_k``
        (``E_k`` the channels the update used: the whitening's usable mask
        less the gated channels; ``K_k = P_k H_k^T R_k^-1`` from the
        posterior and the update's Jacobian, at its prior mean), from zero at
        the start.  The filter's own covariance (its next prior, the gate
        and the NIS) is unchanged; only what it publishes is widened.  This
        is the start's backlog (:func:`_consider_run`, compiled); the
        running step carries the term itself, on the same sensitivity
        (:func:`causal_block`).

        Parameters
        ----------
        times : (M,) array
        x : (M, 12) array
            The updates' linearisation points (their prior means, SI) of samples ``ks`` (M,), in order.
        p : (M, 12, 12) array
            Their posterior covariances (SI), widened in place.
        used : (M, C) bool array
            The channels each update used (none on a sample without one).
        """
        if self._cons is None or len(times) == 0:
            return
        t_prev, sens, sig2, params, no_path, me = self._cons
        pc = np.ascontiguousarray(p)
        out = _consider_run(times, t_prev, sens, np.ascontiguousarray(x, dtype=float), params,
                            np.ascontiguousarray(used), pc, sig2, me, no_path)
        if pc is not p:
            p[...] = pc
        sens[...] = out                          # (the running step's sensitivity: the same array)
        self._cons[0] = times[-1]

    def _consider_args(self) -> tuple[np.ndarray, np.ndarray, bool]:
        """The running step's consider arguments (:func:`causal_block`): the
        sensitivity (updated in place), the offsets' whitened variances and
        whether the term is in force."""
        if self._cons is None:
            return self._no_cons
        return self._cons[1], self._cons[2], True

    def _offsets_step(self, dt: float, v: np.ndarray, armed: bool, fbuf: np.ndarray, ibuf: np.ndarray,
                      xb: np.ndarray, pb: np.ndarray, rb: np.ndarray, row: int,
                      *consider: object) -> tuple[float, int, int, bool]:
        """:func:`causal_step` with the offsets as states (:func:`offsets_block` over one sample;
        ``consider``, :meth:`_consider_args`'s, is unused: no consider term on this path)."""

        nisb, usedb = np.empty(1), np.empty(1, np.int64)
        _, rep, div = offsets_block(np.full(1, dt), 0.0, v.reshape(1, -1), armed, fbuf, ibuf, *self._aug, xb, pb,
                                    rb, nisb, usedb, row)
        return float(nisb[0]), int(usedb[0]), rep, div

    def offset_states(self) -> tuple[np.ndarray, np.ndarray] | None:
        """The offsets the filter carries as states (``[ukf] offset_states``):
        their estimates and std (C,), V, at the latest sample; None where it
        takes them as exact."""
        if self._aug is None:
            return None
        y, pa = self._aug[0], self._aug[1]
        c = len(self.coils)
        d = y[12:]
        return (self._ch.offset + d * self._ch.noise,
                np.sqrt(np.maximum(np.diag(pa)[12:], 0.0)) * self._ch.noise[:c])

    def _armed(self) -> bool:
        """Whether the divergence watch may flag a divergence now."""
        return self._seek is None and len(self.recoveries) < self._max_rec

    def _diverged(self, k: int) -> None:
        """The trailing NIS window left its chi-square bound at sample ``k``
        (:func:`first_divergence`'s test, causally): seek a re-seed from the
        next sample on."""
        self._seek = max(k, self.init[0] + 1)
        self._learnt = self.offset_states()
        self._last_try = -10 ** 9

    def step(self, t: float, voltages: np.ndarray) -> list[Estimate]:
        """Add one sample; returns the estimates that became available: none
        while waiting, the whole backlog when the filter starts (or restarts
        after a divergence), then one per sample.

        Once running, a sample is one compiled call
        (:func:`causal_step`: whitening
        and masks, predict and update, the divergence watch)."""
        v = np.ascontiguousarray(voltages, dtype=float)
        if not self.running:
            got = self._wait_one(float(t), v)
            return [] if got is None else got.listed()
        t = float(t)
        k = self._n
        dt = t - self._t_last
        self._keep(t, v)
        r = self._row
        if r == BLOCK:                           # output rows for the next samples
            c = len(self.coils)
            self._blk = (np.empty((BLOCK, 12)), np.empty((BLOCK, 12, 12)), np.empty((BLOCK, c), bool))
            r = 0
        xb, pb, rb = self._blk
        nis, used, rep, div = self._kernel(dt, v, self._armed(), self._F, self._I, xb, pb, rb, r,
                                           *self._consider_args())
        self._row = r + 1
        self.repairs += rep
        x, p = xb[r], pb[r]
        self._state = (x, p)
        est = [Estimate(t, x, p, True, nis, used, k, rb[r])]
        if self._causal is not None and self._causal.due == self._n:
            self._causal_look()
        if div:
            self._diverged(k)
        if self._seek is not None and k + 1 - self._last_try >= self.retry:
            self._last_try = k + 1
            again = self._try_start()
            if again is not None:
                return again.listed()
        return est

    def _wait_one(self, t: float, v: np.ndarray) -> Estimates | None:
        """One sample while the filter waits for its start (:meth:`step`):
        kept; the pre-trigger's analysis at its last sample; a start tried
        when due.  Returns the backlog's estimates if the filter started."""
        self._keep(t, v)
        n = self._n
        if n == self.pretrigger:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                self._quiet = analyse_channels(self._shot())
        if n > self.pretrigger and n - self._last_try >= self.retry:
            q = self._quiet
            with np.errstate(invalid="ignore"):
                level = EARLY_LEVEL if self.cfg.seed.start == "batch" else self.start_level
                armed = self._last_try > 0 or np.nanmax(np.abs(v - q.offset) / q.noise) > level
            if armed:                            # once begun, attempts go on (the signal may fall again)
                self._last_try = n
                return self._try_start()
        elif n < self.pretrigger and n % self.retry == 0 and self.cfg.seed.start == "batch":
            tried = self.attempts                # a record that starts with the signal up (_try_start decides)
            out = self._try_start()
            if self.attempts > tried:
                self._last_try = n
            return out
        return None

    def _rows(self, ts: np.ndarray, k0: int) -> Estimates:
        """Output rows for the running estimates of samples ``k0 ..`` at
        times ``ts``: views of the next free rows of a chunk of
        :data:`ROWS` (a fresh chunk when too few are left; rows are never
        handed out twice, so what a call returned stays as it was), or
        arrays of their own for a block longer than a chunk.

        The chunk before the current one is taken again, instead of a fresh
        one, when nothing else holds any of its arrays (no view of its rows
        is left: every estimate handed out of it has been let go, so none can
        change): their reference counts are the one :data:`FREE_REFS`
        measured at start-up on arrays held alike (never, where that
        measurement did not tell held from free); a fresh chunk's pages cost
        about 0.4 us a sample at 30 coils (the operating system's first
        touch of 1.2 MB every :data:`ROWS` samples)."""
        m, c = ts.shape[0], len(self.coils)
        if m > ROWS:
            return Estimates(ts, np.empty((m, 12)), np.empty((m, 12, 12)), np.ones(m, bool), np.empty(m),
                             np.empty(m, np.int64), np.arange(k0, k0 + m), np.empty((m, c), bool))
        a = self._chunk_at
        if a + m > ROWS or not self._chunk:
            old, spare = self._chunk, self._spare
            # only the tuple holds each array (the count measured at start-up, FREE_REFS): no view is left
            if spare and FREE_REFS is not None and all(n == FREE_REFS for n in _refs(spare)):
                spare[2][:] = True               # (valid: as np.ones gives it)
                self._chunk = spare
            else:
                self._chunk = (np.empty((ROWS, 12)), np.empty((ROWS, 12, 12)), np.ones(ROWS, bool),
                               np.empty(ROWS), np.empty(ROWS, np.int64), np.empty((ROWS, c), bool))
            self._spare = old
            a = 0
        self._chunk_at = a + m
        x, p, ok, nis, used, rej = self._chunk
        b = a + m
        return Estimates(ts, x[a:b], p[a:b], ok[a:b], nis[a:b], used[a:b], np.arange(k0, k0 + m), rej[a:b])

    def wait_block(self, times: np.ndarray, voltages: np.ndarray) -> int:
        """While the filter waits for its start: keep the samples of a block
        up to the first one whose :meth:`step` would do more than keep it
        (the pre-trigger's analysis, or a try at the start); returns how many
        were kept (all of them if none would).  The same decisions as
        :meth:`step` sample by sample (the level test on the whole block at
        once), so that a stream waiting for the signal costs a copy per
        sample, not a call.  0 once running."""
        if self.running:
            return 0
        t = np.asarray(times, dtype=float).reshape(-1)
        v = np.asarray(voltages, dtype=float).reshape(t.shape[0], -1)
        m, done = t.shape[0], 0
        pre, retry = self.pretrigger, self.retry
        batch = self.cfg.seed.start == "batch"
        while done < m:
            n0, rest = self._n, m - done             # the next sample makes n0 + 1 samples
            if n0 + 1 < pre:
                take = min(rest, pre - 1 - n0)       # the samples before the pre-trigger's last
                stop = False
                if batch:                            # a try at each multiple of retry (_wait_one)
                    nxt = (n0 // retry + 1) * retry
                    if nxt - n0 <= take:
                        take, stop = nxt - n0 - 1, True
                self._keep(t[done:done + take], v[done:done + take])
                done += take
                if stop:
                    return done
                continue
            if n0 + 1 == pre:                        # the pre-trigger's analysis: _wait_one
                return done
            s0 = max(self._last_try + retry - (n0 + 1), 0)   # the first sample a try is due at
            stop = rest
            if s0 < rest:
                if self._last_try > 0:
                    stop = s0
                else:
                    q = self._quiet
                    level = EARLY_LEVEL if batch else self.start_level
                    with np.errstate(invalid="ignore"), warnings.catch_warnings():
                        warnings.simplefilter("ignore", RuntimeWarning)
                        over = np.flatnonzero(np.nanmax(np.abs(v[done + s0:] - q.offset) / q.noise, axis=1) > level)
                    if over.size:
                        stop = s0 + int(over[0])
            self._keep(t[done:done + stop], v[done:done + stop])
            return done + stop
        return done

    def step_block(self, times: np.ndarray, voltages: np.ndarray) -> Estimates:
        """Add a block of samples (``times`` (n,), ``voltages`` (n, C)); returns
        the estimates that became available, as arrays: exactly what
        :meth:`step` called on each sample in turn would return, one list
        after the other (the same arithmetic, so equal to the bit).

        While the filter runs (and seeks no re-seed) the samples go through
        the compiled step in one call (:func:`causal_block`), until a
        divergence; while it waits for its start they are kept a stretch at
        a time (:meth:`wait_block`) up to each sample that tries it; a
        re-seed's search goes sample by sample through :meth:`step`."""
        times = np.asarray(times, dtype=float).reshape(-1)
        v = np.ascontiguousarray(voltages, dtype=float)
        n, c = times.shape[0], len(self.coils)
        if v.shape != (n, c):
            raise ValueError(f"step_block: voltages of shape {v.shape}, expected ({n}, {c})")
        parts: list[Estimates] = []
        i = 0
        while i < n:
            if not self.running:
                i += self.wait_block(times[i:], v[i:])
                if i < n:
                    got = self._wait_one(float(times[i]), v[i])
                    if got is not None:
                        parts.append(got)
                    i += 1
                continue
            if self._seek is not None:
                parts.append(Estimates.of(self.step(times[i], v[i]), c))
                i += 1
                continue
            ts = times[i:] if i else times
            k0 = self._n
            if self._causal is not None and self._causal.due - k0 < ts.shape[0]:
                # (up to the causal check's look: the same samples as step's; at least one sample, so that
                # a look already due can never empty the block or cut it from its end)
                ts = ts[:max(self._causal.due - k0, 1)]
            m = ts.shape[0]
            blk = self._rows(ts, k0)
            vi = v[i:i + m]
            if self._aug is None:
                done, rep, div = causal_block(ts, self._t_last, vi, self._armed(), self._F, self._I, blk.state,
                                              blk.covariance, blk.rejected, blk.nis, blk.channels_used, 0,
                                              *self._consider_args())
            else:

                done, rep, div = offsets_block(ts, self._t_last, vi, self._armed(), self._F, self._I, *self._aug,
                                               blk.state, blk.covariance, blk.rejected, blk.nis,
                                               blk.channels_used, 0)
            if done < m:                         # the divergence watch fired inside the block
                blk = blk.take(slice(0, done))
            self._keep(blk.time, vi[:done])
            self.repairs += rep
            self._state = (blk.state[done - 1], blk.covariance[done - 1])
            i += done
            if self._causal is not None and self._causal.due == self._n:
                self._causal_look()
            if div:
                k = k0 + done - 1
                self._diverged(k)
                if self._seek is not None and k + 1 - self._last_try >= self.retry:
                    self._last_try = k + 1
                    again = self._try_start()
                    if again is not None:        # the last sample's estimate is in the new backlog
                        parts.append(blk.take(slice(0, done - 1)))
                        parts.append(again)
                        continue
            parts.append(blk)
        if not parts:
            return Estimates.of([], c)
        return parts[0] if len(parts) == 1 else Estimates.join(parts, c)

    def run(self, shot: Shot) -> Track:
        """The batch call: the whole shot at once (same as ``magfilter track --method ukf``)."""
        return track(shot, self.cfg, method="ukf")


def recovered_samples(index: np.ndarray, running: np.ndarray, nis: np.ndarray, used: np.ndarray,
                      restarts: list[int], n: int, window: int) -> np.ndarray:
    """(N,) bool: the samples whose last published causal estimate is the
    filter's (:func:`causal_run`'s ``processed``).

    Every sample with a running estimate counts, except, before each
    re-seed, those from the first sample of the trailing NIS window that
    left its bound (:func:`first_divergence`'s test on that run's
    estimates, at :data:`RECOVER_PROB`) up to the re-seed: the diverged
    filter's.  The estimates before that window were the filter's while its
    innovations stayed inside their bounds, and are kept (they were counted
    invalid from the first start to the latest re-seed).  A run whose
    divergence is not found again is left out whole.

    Parameters
    ----------
    index : (M,) int array
        The samples that have a last published estimate.
    running : (M,) bool array
        Whether that estimate is the running filter's.
    nis, used : (N,) arrays
        Each sample's NIS and channels used (of its last estimate).
    restarts : list of int
        The re-seeds' first samples, in order.
    n : int
        Samples in the record.
    window : int
        ``[ukf] divergence_window``.
    """
    from itertools import pairwise

    out = np.zeros(n, bool)
    out[index[running]] = True
    if not out.any():
        return out
    starts = [int(np.argmax(out))] + list(restarts)
    for a, b in pairwise(starts):
        seg = np.zeros(n, bool)
        seg[a:b] = out[a:b]
        ok = seg & (used > 0) & np.isfinite(nis)
        j = _window_divergence(ok, nis, used, window, RECOVER_PROB)
        first = None if j is None else int(np.flatnonzero(ok[:j + 1])[-window])
        out[a if first is None else first:b] = False
    return out


def causal_run(shot: Shot, cfg: Config) -> tuple[FilterRun, Tracker]:
    """The causal filter over a whole record: the shot fed through
    :meth:`Tracker.step_block` (the same as :meth:`Tracker.step` sample by
    sample, to the bit), each sample's last estimate kept
    (a re-seed replaces the estimates from its first sample on; the
    diverged filter's before it are not processed, the earlier ones are:
    :func:`recovered_samples`).  Returns the run (priors not kept: NaN) and the tracker."""
    n, c = shot.n_samples, len(shot.coils)
    x = np.full((n, 12), np.nan)
    p = np.full((n, 12, 12), np.nan)
    nis = np.full(n, np.nan)
    used = np.zeros(n)
    rej = np.zeros((n, c), bool)
    if cfg.ukf.consider_offsets == "auto":
        # offline, the consider term's cost is not a budget (a running stream's is: the Tracker's "auto"
        # is "start")
        cfg = cfg.replace(ukf={"consider_offsets": "all"})
    tr = Tracker(shot.coils, cfg, shot.noise_std)
    tr.offline = True                                # ([ukf] offset_states = auto: offline's rule)
    tr.lookahead = shot                              # (the start's offsets checked on the samples after it)
    est = tr.step_block(shot.time, shot.voltage)     # = Tracker.step sample by sample, to the bit
    # the last estimate of each sample (a restart publishes its samples again)
    last = est.index.size - 1 - np.unique(est.index[::-1], return_index=True)[1]
    k = est.index[last]
    x[k], p[k], nis[k], used[k], rej[k] = (est.state[last], est.covariance[last], est.nis[last],
                                           est.channels_used[last], est.rejected[last])
    if not tr.running:
        # a valid shot is never refused: the whole-record seed says why (its
        # UndeterminedShot names the failing condition), else the record ended first
        from .common import UndeterminedShot

        initial_state(shot, cfg, channels_of(shot, cfg))
        raise UndeterminedShot(shot.source, "voltage", "the causal filter never started: no sample before the "
                                                       "record's end gave a determined position fit")
    k0 = tr.init[0]
    processed = recovered_samples(k, est.valid[last], nis, used, [int(r) for r in tr.recoveries], n,
                                  int(cfg.ukf.divergence_window))
    run = FilterRun(x, p, np.full_like(x, np.nan), np.full_like(p, np.nan), nis, used, np.full(n, np.nan), rej,
                    processed, k0, tr.repairs)
    run.info.update({"init_sample": int(k0), "init_attempts": tr.attempts, "init_probes": tr.probes,
                     "auto_recoveries": len(tr.recoveries),
                     "auto_recovery_samples": ",".join(map(str, tr.recoveries)),
                     "auto_start": f"causal: seeded at sample {tr.init[0]} from the samples before it (tries every "
                                   f"{tr.retry} samples above "
                                   f"{EARLY_LEVEL if cfg.seed.start == 'batch' else tr.start_level:g} noise deviations"
                                   + (", also before the pre-trigger is complete)" if cfg.seed.start == "batch"
                                      else ")"),
                     "causal_clipped_samples": int(tr.meas.clipped.sum()),
                     "auto_consider_offsets": consider_said(tr, cfg.ukf.consider_offsets)})
    run.info.update({k: v for k, v in tr.start_info.items() if k not in ("init_sample", "init_offsets_cov")})
    got = tr.offset_states()
    if got is not None:
        run.info.update(offset_states_V=got[0], offset_states_std_V=got[1])
    return run, tr


def consider_said(tr: Tracker, mode: str) -> str:
    """What the published covariances of the Tracker's last start carry of
    the offsets' error (the track's ``auto_consider_offsets``).

    Parameters
    ----------
    tr : Tracker
        After its run: its offsets as states (``_aug``) or its consider term
        (``_cons``, None where none is in force).
    mode : str
        ``[ukf] consider_offsets`` as the run used it (``"all"`` or ``"start"``).

    Returns
    -------
    str
    """
    if tr._aug is not None:
        return ("none: the offsets are states of the filter (their error in its covariance; "
                "auto_offset_states)")
    if tr._cons is None:
        return ("none: no offsets' estimate with a std in force" if mode == "all" else
                "none: no batch start's or far-field-corrected offsets in force (the pre-trigger's mean "
                "taken as exact, its std in the noise)") + f" ([ukf] consider_offsets = {mode})"
    return ("every offsets' estimate's error in the published covariances, the pre-trigger's mean too "
            "([ukf] consider_offsets = all)" if mode == "all" else
            "only the batch start's and the far-field-corrected offsets' error in the published covariances "
            "([ukf] consider_offsets = start)")


# The same check made causally (a running Tracker: magfilter stream, with the offsets as states). A stream has no
# record after the start to read, so the statistic of offsets_update_stat is taken on the running filter's own
# offsets at looks j = 0, 1, ... made once CAUSAL_CHECK_FIRST * 2**j samples have been filtered after the start
# (the same samples whether fed one by one or in blocks: step and step_block stop at a look), each at its own level
# (causal_check_level: the levels sum to 1 - START_CHECK_PROB, so the chance that a right start ever fails is at most
# that, however long the stream). Where a look fails, the past is not filtered again (the samples have been
# published); the running posterior is turned into the one the filter would have from the widened prior
# (prior_widened_posterior: exact for constant offsets on a linear-Gaussian model), and the filter goes on from it.


CAUSAL_CHECK_FIRST = 64
"""Samples filtered after the start before the causal check's first look;
look ``j`` is made after ``CAUSAL_CHECK_FIRST * 2**j`` (64, 128, 256, ...)."""


def causal_check_level(j: int) -> float:
    """The tail level of the causal check's look ``j`` (0, 1, ...):
    ``(1 - START_CHECK_PROB) / ((j + 1) (j + 2))``; the levels of all looks
    sum to ``1 - START_CHECK_PROB`` (a union bound: a right start fails some
    look with at most that probability)."""
    return (1.0 - float(START_CHECK_PROB)) / ((j + 1.0) * (j + 2.0))


def prior_widened_posterior(y: np.ndarray, pa: np.ndarray, idx: np.ndarray, b0: np.ndarray, p0: np.ndarray,
                            f2: float) -> tuple[np.ndarray, np.ndarray]:
    """The augmented posterior ``(y, pa)`` of a filter whose states ``idx``
    (constant offsets) had the prior ``N(b0, p0)``, turned into the
    posterior from the prior ``N(b0, f2 p0)`` with the rest given them as
    before (:func:`widened_offsets_prior`'s): the posterior times the ratio
    of the two priors, a function of those states alone, so the other
    states given them are kept, and their own marginal takes the update
    ``P' = (P^-1 - (1 - 1/f2) p0^-1)^-1``, ``b' - b0 = P' P^-1 (b - b0)``.
    Exact for a linear-Gaussian model with constant offsets (the filter
    run again from the widened prior); in ``p0``'s whitened eigenbasis of
    ``P`` (eigenvalues ``a``), ``a' = 1 / max(1/a - 1 + 1/f2, 1/f2)``.

    Returns
    -------
    y, pa : arrays
        New arrays (the inputs are not changed).
    """
    y, pa = np.array(y, float), np.array(pa, float)
    if idx.size == 0 or f2 <= 1.0:
        return y, pa
    rest = np.setdiff1d(np.arange(y.size), idx)
    low = np.linalg.cholesky(0.5 * (p0 + p0.T))
    li = np.linalg.inv(low)
    pbb = pa[np.ix_(idx, idx)]
    a, v = np.linalg.eigh(li @ (0.5 * (pbb + pbb.T)) @ li.T)
    a = np.maximum(a, 1e-300)
    c = 1.0 - 1.0 / f2
    a2 = 1.0 / np.maximum(1.0 / a - c, 1.0 / f2)
    w = v.T @ (li @ (y[idx] - b0))
    m = pa[np.ix_(rest, idx)] @ li.T @ v      # P_xb in the whitened eigenbasis
    g = (a2 - a) / (a * a)
    y[rest] += m @ (g * w)
    y[idx] = b0 + low @ (v @ (a2 / a * w))
    pa[np.ix_(rest, rest)] += (m * g) @ m.T
    pxb = (m * (a2 / a)) @ v.T @ low.T
    pa[np.ix_(rest, idx)] = pxb
    pa[np.ix_(idx, rest)] = pxb.T
    pa[np.ix_(idx, idx)] = low @ (v * a2) @ v.T @ low.T
    return y, 0.5 * (pa + pa.T)


class CausalStartCheck:
    """The causal check of a batch start's offsets (the comment above) for
    a filter with the offsets as states started at sample ``k0`` from the
    augmented prior ``(y0, pa0)``; the coils ``known`` (the start's fit saw
    them) are the ones widened.

    Attributes
    ----------
    due : int
        The sample count (samples fed to the Tracker) at which the next look is made.
    looks : list of dict
        Each look made: ``sample`` (the count), ``stat``, ``dof``, ``p``, ``level``, and where it failed
        ``widened`` (std factor of that look) and ``p_after``.
    f2 : float
        The offsets' prior's widening so far, in variance (1: none).
    """

    def __init__(self, k0: int, y0: np.ndarray, pa0: np.ndarray, known: np.ndarray, n: int):
        self.k0 = int(k0)
        self.b0 = np.array(y0[12:], float)
        self.pa0 = np.array(pa0, float)
        self.known = np.asarray(known, bool)
        self.f2 = 1.0
        self.looks: list[dict] = []
        self.j = 0
        while self.k0 + CAUSAL_CHECK_FIRST * 2 ** self.j < n:
            self.j += 1                          # (looks the backlog has passed are not made: their level unspent)
        self.due = self.k0 + CAUSAL_CHECK_FIRST * 2 ** self.j

    def _prior_bb(self) -> np.ndarray:
        return widened_offsets_prior(self.pa0, self.known, self.f2)[12:, 12:]

    def look(self, y: np.ndarray, pa: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """The look due now, on the running augmented posterior ``(y, pa)``;
        returns the posterior to go on from where it fails (widened by
        ``T / dof`` until it passes, at most :data:`START_CHECK_ROUNDS`
        times), else None; the next look is then due."""
        level = causal_check_level(self.j)
        p0 = self._prior_bb()
        stat, dof = offsets_update_stat(y[12:] - self.b0, p0, pa[12:, 12:])
        p = float(chi2.sf(stat, dof)) if dof else float("nan")
        rec = {"sample": self.due, "stat": stat, "dof": dof, "p": p, "level": level}
        self.looks.append(rec)
        self.j += 1
        self.due = self.k0 + CAUSAL_CHECK_FIRST * 2 ** self.j
        if not dof or not p < level:
            return None
        idx = 12 + np.flatnonzero(self.known)
        f0, last = self.f2, (stat, dof, p)
        for _ in range(START_CHECK_ROUNDS):
            if not last[2] < level:
                break
            f_old = self.f2
            self.f2 *= max(last[0] / last[1], 1.0)
            y, pa = prior_widened_posterior(y, pa, idx, self.b0[idx - 12], self._prior_bb_old(f_old, idx),
                                            self.f2 / f_old)
            s2, d2 = offsets_update_stat(y[12:] - self.b0, self._prior_bb(), pa[12:, 12:])
            last = (s2, d2, float(chi2.sf(s2, d2)) if d2 else float("nan"))
            if not d2:
                break
        rec.update(widened=float(np.sqrt(self.f2 / f0)), p_after=last[2])
        return y, pa

    def _prior_bb_old(self, f2: float, idx: np.ndarray) -> np.ndarray:
        """The known coils' offsets' prior covariance at widening ``f2``."""
        return widened_offsets_prior(self.pa0, self.known, f2)[np.ix_(idx, idx)]

    def figures(self) -> dict:
        """The track's ``start_offsets_check_*`` attrs: the first failed look's
        (else the latest look's) ``T``, ``dof``, ``p``, its ``p`` after the
        widening, and the widening so far (std factor); empty before the first look."""
        if not self.looks:
            return {}
        r = next((r for r in self.looks if "widened" in r), self.looks[-1])
        return {"start_offsets_check_T": r["stat"], "start_offsets_check_dof": r["dof"],
                "start_offsets_check_p": r["p"], "start_offsets_check_p_after": r.get("p_after", r["p"]),
                "start_offsets_widened": float(np.sqrt(self.f2))}

    def said(self) -> str:
        """The check so far in words (the track's ``auto_start_offsets_check``)."""
        head = (f"causal (a running filter has no record after its start to read): the offsets' update against its "
                f"covariance at looks after {CAUSAL_CHECK_FIRST} x 2^j samples after the start (sample {self.k0}), "
                f"look j at level {1.0 - float(START_CHECK_PROB):g} / ((j + 1)(j + 2)); ")
        if not self.looks:
            return head + f"no look made yet (the first at sample {self.due})"
        fails = [r for r in self.looks if "widened" in r]
        last = self.looks[-1]
        tail = (f"latest look at sample {last['sample']}: T = {last['stat']:.1f} on {last['dof']} directions, "
                f"p = {last['p']:.2g} (level {last['level']:.2g})" if last["dof"] else
                f"latest look at sample {last['sample']}: no direction learnt yet")
        if not fails:
            return "passed so far: " + head + f"{len(self.looks)} look(s), " + tail + "; the start's prior kept"
        f = fails[0]
        return ("failed: " + head + f"at sample {f['sample']} T = {f['stat']:.1f} on {f['dof']} directions, p = "
                f"{f['p']:.2g} < {f['level']:.2g}: the filter's posterior turned into the one from the offsets' "
                f"prior widened {np.sqrt(self.f2):.3g}x in std in all (then p = {fails[-1]['p_after']:.2g}); the "
                f"estimates published before are not filtered again; {len(fails)} of {len(self.looks)} look(s) "
                f"failed, " + tail)
