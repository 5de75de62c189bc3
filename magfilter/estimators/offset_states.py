"""The causal filter with each coil's DC offset as a state (``[ukf] offset_states``) and the batch start's
offsets check: on the record after the start (:func:`start_offsets_checked`, the whole-record
run) or causally at looks after it (:class:`CausalStartCheck`, a running Tracker).

The :class:`magfilter.estimators.ukf.Tracker` runs it where :func:`offset_states_decision` says so; its
kernels are built on :mod:`magfilter.estimators.filter_kernels`.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit
from scipy.linalg import eigh
from scipy.stats import chi2

from .. import kernel_cache
from ..data import Shot
from ..measurement import Observations
from ..models import state_scale
from ..physics import measurement_params
from .causal_kernel import cv_predict, state_views, watch_push, whiten_one
from .filter_kernels import (
    DIPOLE,
    ITERATE_INFO,
    JIT,
    LEVERAGE_TOL,
    NO_SOURCE,
    STEP_TOL,
    FilterRun,
    Source,
    cholesky,
    forward,
    forward_rows,
    measure,
)

# The causal filter with each coil's DC offset as a state ([ukf] offset_states): the augmented state y = (x, b),
# 12 scaled kinematic states and C whitened offsets' corrections, updated by the Kalman update of the voltages, which
# are linear in the offsets (_offsets_update). The Tracker runs it where offset_states_decision says so: the backlog
# at a start by offsets_filter (offsets_run, from offset_states_prior), then the running samples by offsets_block,
# the twin of causal_block with the augmented predict and update in place of the 12-state step.


def offset_states_update_said(update: str) -> str:
    """What the track's ``auto_offset_states`` adds where the offsets are
    states: the augmented update (:func:`offsets_filter`,
    :func:`offsets_block`) is always the iterated EKF's, whatever
    ``[ukf] update`` says.

    Parameters
    ----------
    update : str
        ``[ukf] update`` (``"ukf"`` or ``"iekf"``).

    Returns
    -------
    str
    """
    return ("; the augmented update is the iterated EKF's" + ("" if update != "ukf" else
                                                              " ([ukf] update = ukf not used on this path)"))


# --------------------------------------------------------------------------
# DC offsets as states of the running filter ([ukf] offset_states)

@njit(**JIT)
def _offsets_predict(dt: float, q_accel: float, q_dipole: float, walk: float, scale: np.ndarray, y: np.ndarray,
                     pa: np.ndarray, x12: np.ndarray, p12: np.ndarray, xo: np.ndarray, po: np.ndarray,
                     tmp: np.ndarray) -> None:
    """The augmented state's predict over ``dt``, in place: the kinematic
    block by :func:`~magfilter.estimators.causal_kernel.cv_predict` (the
    running filter's, scaled states), its cross block with the offsets
    ``P_xb <- F P_xb``, the offsets constant (``P_bb`` plus ``walk dt`` on
    its diagonal: a random walk of ``walk`` whitened units squared a
    second).  ``x12``, ``p12``, ``xo``, ``po``, ``tmp`` are (12,) and
    (12, 12) scratch."""
    na = y.shape[0]
    for i in range(12):
        x12[i] = y[i]
        for j in range(12):
            p12[i, j] = pa[i, j]
    cv_predict(dt, q_accel, q_dipole, scale, x12, p12, xo, po, tmp)
    for i in range(12):
        y[i] = xo[i]
        for j in range(12):
            pa[i, j] = po[i, j]
    for i in range(12):
        if i < 3 or 6 <= i < 9:
            fib = dt * scale[i + 3] / scale[i]
            for c in range(12, na):
                pa[i, c] += fib * pa[i + 3, c]
    for i in range(12):
        for c in range(12, na):
            pa[c, i] = pa[i, c]
    if walk > 0.0:
        for c in range(12, na):
            pa[c, c] += walk * dt


@njit(**JIT)
def _aug_gain(pa: np.ndarray, jac: np.ndarray, use: np.ndarray, m: int, gm: np.ndarray) -> None:
    """``G = P H_a^T`` (12 + C, m) of the augmented update over the channels
    ``use[:m]``: ``H_a`` is the point dipole's Jacobian ``jac`` (C, 12) in
    the 12 states and the identity in the offsets."""
    na = pa.shape[0]
    for q in range(m):
        c = use[q]
        for i in range(na):
            s = pa[i, 12 + c]
            for j in range(12):
                s += pa[i, j] * jac[c, j]
            gm[i, q] = s


@njit(**JIT)
def _aug_innovation_cov(gm: np.ndarray, jac: np.ndarray, use: np.ndarray, rr: np.ndarray, m: int,
                        sm: np.ndarray) -> None:
    """``S = H_a G + R`` (m, m) of the augmented update from :func:`_aug_gain`'s
    ``G`` over the channels ``use[:m]`` (``R = diag rr``)."""
    for q in range(m):
        c = use[q]
        for r in range(m):
            s = gm[12 + c, r]
            for j in range(12):
                s += jac[c, j] * gm[j, r]
            sm[q, r] = s
        sm[q, q] += rr[q]


@njit(**JIT)
def _offsets_update(model, params, src, zk, maskk, y, pa, scale, model_error, gate, n_iter, loo, rej, h, jac,
                    si, use, rr, ee, gm, sm, ls, bm, w, yp, xl):
    """The measurement update of the augmented state ``y = (x, b)`` (12
    scaled kinematic states and C whitened offsets' corrections), in place:
    ``z = h(x) + b + v``, ``v ~ N(0, R)``, ``R_c = 1 + (model_error h_c)^2``.
    The voltages are linear in the offsets (``dz/db = I`` on the used
    channels), so the update is the Kalman update of the augmented state
    with the Jacobian ``H_a = [H, E]`` (``H`` the point dipole's at the
    linearisation, ``E`` the used channels' rows of the identity), in
    covariance form: ``G = P H_a^T`` (12 + C, m), ``S = H_a G + R``
    (m, m), ``B = L_S^-1 G^T``, ``y += B^T L_S^-1 e``, ``P -= B^T B``;
    at most ``n_iter`` Gauss-Newton (iterated EKF) steps ``y_(i+1) = y- + K_i
    (z - g(y_i) - H_a,i (y- - y_i))``, ``g(y) = h(x) + E b``, while the first
    step's information ``trace(H_a P H_a^T R^-1)`` is at least
    :data:`~.filter_kernels.ITERATE_INFO` and the last step is above :data:`~.filter_kernels.STEP_TOL`
    (squared, in posterior deviations of each component).  With ``P_bb = 0``
    and ``P_xb = 0`` it is the running filter's iterated update
    (:func:`~.kalman.iekf_update`) in another factorisation.

    The gates are the running filter's, on the augmented innovation
    covariance: a channel whose ``|e_c| / sqrt(S_cc)`` exceeds ``gate`` is
    left out (all at once), then, with ``loo``, the conditional gate of
    :func:`~.kalman.gate_outliers` (the worst leave-one-out residual ``|(S^-1 e)_q| /
    sqrt((S^-1)_qq)`` beyond ``gate`` left out, one at a time, channels of
    ``R_q (S^-1)_qq`` below :data:`~.filter_kernels.LEVERAGE_TOL` not tested; none once the
    whole NIS is inside the gate).  Scratch: ``h`` (C,), ``jac`` (C, 12),
    ``si`` (12,), ``use`` (C,) int, ``rr``, ``ee`` (C,), ``gm`` (12 + C, C),
    ``sm``, ``ls`` (C, C), ``bm`` (C, 12 + C), ``w`` (C,), ``yp``, ``xl``
    (12 + C,).  Returns ``(nis, channels used, repairs)``."""
    na = y.shape[0]
    nc = zk.shape[0]
    for j in range(na):
        yp[j] = y[j]
        xl[j] = y[j]
    measure(model, xl[:12], scale, params, src, si, h, jac)
    m = np.int64(0)   # int64, not a literal: the kernels it is passed to compile once
    for c in range(nc):
        if maskk[c]:
            use[m] = c
            m += 1
    # G = P H_a^T and S = H_a G + R over the usable channels, innovations e = z - h - b
    for q in range(m):
        c = use[q]
        rr[q] = 1.0 + (model_error * h[c]) ** 2
        ee[q] = zk[c] - h[c] - yp[12 + c]
    _aug_gain(pa, jac, use, m, gm)
    _aug_innovation_cov(gm, jac, use, rr, m, sm)
    # the per-channel gate, all channels at once
    kept = np.int64(0)
    for q in range(m):
        if abs(ee[q]) > gate * math.sqrt(sm[q, q]):
            rej[use[q]] = True
            continue
        if kept != q:
            use[kept] = use[q]
            rr[kept] = rr[q]
            ee[kept] = ee[q]
            for i in range(na):
                gm[i, kept] = gm[i, q]
        kept += 1
    if kept != m:
        _aug_innovation_cov(gm, jac, use, rr, kept, sm)
        m = kept
    repairs = 0
    while True:
        if m == 0:
            return np.nan, 0, repairs
        sq = sm[:m, :m]
        lq = ls[:m, :m]
        if not cholesky(sq, lq):
            return np.nan, m, repairs + 1
        forward(lq, ee[:m], w[:m])
        nis = 0.0
        for q in range(m):
            nis += w[q] * w[q]
        if not loo or m <= 1 or nis <= 0.999999 * gate * gate:
            break
        # the leave-one-out residuals: a = S^-1 e = L^-T w, (S^-1)_qq = |column q of L^-1|^2
        for q in range(m):               # bm[:m, :m] = L^-1, column by column
            for r in range(m):
                bm[r, q] = 1.0 if r == q else 0.0
        forward_rows(lq, bm[:m, :m], m)
        worst = -1
        top = gate
        for q in range(m):
            a = 0.0
            dq = 0.0
            for r in range(q, m):
                a += bm[r, q] * w[r]
                dq += bm[r, q] * bm[r, q]
            if rr[q] * dq < LEVERAGE_TOL:
                continue
            t = abs(a) / math.sqrt(dq)
            if t > top:
                top = t
                worst = q
        if worst < 0:
            break
        rej[use[worst]] = True
        for q in range(worst, m - 1):
            use[q] = use[q + 1]
            rr[q] = rr[q + 1]
            ee[q] = ee[q + 1]
            for i in range(na):
                gm[i, q] = gm[i, q + 1]
            for r in range(worst):
                sm[q, r] = sm[q + 1, r]
                sm[r, q] = sm[r, q + 1]
            for r in range(worst, m - 1):
                sm[q, r] = sm[q + 1, r + 1]
        m -= 1
    info = 0.0
    for q in range(m):
        info += (sm[q, q] - rr[q]) / rr[q]
    steps = n_iter if info >= ITERATE_INFO else 1
    it = 0
    while True:
        # B = L_S^-1 G^T (m, 12 + C); the step y = y- + B^T L_S^-1 e
        for q in range(m):
            for i in range(na):
                bm[q, i] = gm[i, q]
        forward_rows(lq, bm[:m], na)
        forward(lq, ee[:m], w[:m])
        for i in range(na):
            s = yp[i]
            for q in range(m):
                s += bm[q, i] * w[q]
            xl[i] = s
        it += 1
        if it >= steps:
            break
        # relinearise at the new iterate: e = z - g(y_i) - H_a (y- - y_i), G and S from the prior
        step = 0.0
        for i in range(na):
            d = xl[i] - y[i]
            v = pa[i, i]
            for q in range(m):
                v -= bm[q, i] * bm[q, i]
            step += d * d / v if v > 0.0 else 0.0
            y[i] = xl[i]
        if step < STEP_TOL:
            break
        measure(model, xl[:12], scale, params, src, si, h, jac)
        for q in range(m):
            c = use[q]
            rr[q] = 1.0 + (model_error * h[c]) ** 2
            s = zk[c] - h[c] - xl[12 + c]
            for j in range(12):
                s -= jac[c, j] * (yp[j] - xl[j])
            ee[q] = s - (yp[12 + c] - xl[12 + c])
        _aug_gain(pa, jac, use, m, gm)
        _aug_innovation_cov(gm, jac, use, rr, m, sm)
        if not cholesky(sm[:m, :m], lq):
            repairs += 1
            break
    for i in range(na):
        y[i] = xl[i]
    # P = P- - B^T B (lower triangle, mirrored)
    for i in range(na):
        for j in range(i + 1):
            s = 0.0
            for q in range(m):
                s += bm[q, i] * bm[q, j]
            v = pa[i, j] - s
            pa[i, j] = v
            pa[j, i] = v
    return nis, m, repairs


@njit(cache=True)
def _aug_work(nc: int, na: int) -> tuple:
    """The scratch of :func:`_offsets_update` and :func:`_offsets_predict`
    for ``nc`` channels and ``na = 12 + nc`` augmented states, in their
    argument order: ``h``, ``jac``, ``si``, ``use``, ``rr``, ``ee``, ``w``,
    ``gm``, ``sm``, ``ls``, ``bm``, ``yp``, ``xl``, then the predict's
    ``x12``, ``xo``, ``p12``, ``po``, ``tmp``."""
    h, jac, si = np.empty(nc), np.empty((nc, 12)), np.empty(12)
    use = np.empty(nc, np.int64)
    rr, ee, w = np.empty(nc), np.empty(nc), np.empty(nc)
    gm, sm, ls, bm = np.empty((na, nc)), np.empty((nc, nc)), np.empty((nc, nc)), np.empty((nc, na))
    yp, xl = np.empty(na), np.empty(na)
    x12, xo = np.empty(12), np.empty(12)
    p12, po, tmp = np.empty((12, 12)), np.empty((12, 12)), np.empty((12, 12))
    return h, jac, si, use, rr, ee, w, gm, sm, ls, bm, yp, xl, x12, xo, p12, po, tmp


@njit(cache=True)
def offsets_run(model, params, src, dts, z, mask, y, pa, scale, q_accel, q_dipole, walk, model_error, gate, n_iter,
                loo, xs, ps, rej, nis, used) -> int:
    """The filter with the offsets as states over samples already whitened
    (``z``, ``mask`` (M, C), as :meth:`~magfilter.measurement.Observations.whiten`
    gives them): sample ``k`` predicted over ``dts[k]`` (none where NaN:
    ``y``, ``pa`` are then that sample's prior) and updated
    (:func:`_offsets_predict`, :func:`_offsets_update`); the augmented mean
    ``y`` (12 + C,) and covariance ``pa`` (scaled states, whitened offsets)
    in place, the kinematic posterior (SI) into ``xs`` (M, 12), ``ps`` (M,
    12, 12), the gated channels, NIS and channels used into ``rej``, ``nis``,
    ``used``.  The :class:`~.ukf.Tracker`'s backlog at a start, and the tests'
    (any measurement model of :func:`~.ukf._measure`).  Returns the repairs."""
    nc = z.shape[1]
    na = y.shape[0]
    h, jac, si, use, rr, ee, w, gm, sm, ls, bm, yp, xl, x12, xo, p12, po, tmp = _aug_work(nc, na)
    rep = 0
    for k in range(z.shape[0]):
        if dts[k] == dts[k]:
            _offsets_predict(dts[k], q_accel, q_dipole, walk, scale, y, pa, x12, p12, xo, po, tmp)
        for c in range(nc):
            rej[k, c] = False
        nk, mk, r = _offsets_update(model, params, src, z[k], mask[k], y, pa, scale, model_error, gate, n_iter,
                                    loo, rej[k], h, jac, si, use, rr, ee, gm, sm, ls, bm, w, yp, xl)
        nis[k] = nk
        used[k] = mk
        rep += r
        for i in range(12):
            xs[k, i] = y[i] * scale[i]
            for j in range(12):
                ps[k, i, j] = pa[i, j] * (scale[i] * scale[j])
    return rep


@njit(cache=True)
def offsets_block(times: np.ndarray, t_prev: float, v: np.ndarray, armed: bool, fbuf: np.ndarray, ibuf: np.ndarray,
                  y: np.ndarray, pa: np.ndarray, walk: float, xb: np.ndarray, pb: np.ndarray, rb: np.ndarray,
                  nisb: np.ndarray, usedb: np.ndarray, row0: int) -> tuple[int, int, bool]:
    """:func:`~.ukf.causal_block` with the offsets as states (``[ukf]
    offset_states``): per sample the causal whitening of the compiled
    step's state (``fbuf``, ``ibuf``: the Observations, point dipole, the
    divergence watch), then :func:`_offsets_predict` and
    :func:`_offsets_update` (with the conditional gate) on the augmented
    mean ``y`` and covariance ``pa`` (in place) instead of the 12-state
    step; the same outputs and returns as :func:`~.ukf.causal_block`.  The
    published covariance is the kinematic block of the augmented one: it
    carries the offsets' error, so no consider term is added on this path.
    Not real time at 30 coils (the update is O((12 + C) C^2) a sample)."""
    st, _ = state_views(fbuf, ibuf)
    nc = st.offset.shape[0]
    na = y.shape[0]
    n_iter = ibuf[4]
    q_accel, q_dipole, model_error, gate = st.consts[0], st.consts[1], st.consts[2], st.consts[3]
    scale = st.scale
    z, mask = np.empty(nc), np.empty(nc, np.bool_)
    h, jac, si, use, rr, ee, w, gm, sm, ls, bm, yp, xl, x12, xo, p12, po, tmp = _aug_work(nc, na)
    e0 = z[:0]
    src = Source(np.int64(0), e0.reshape((1, 0)), e0.reshape((0, 1, 3)), e0.reshape((0, 1)), e0.reshape((0, 3)),
                 e0, e0.reshape((1, 0, 0)), e0, e0.reshape((0, 12)))
    rep = 0
    for i0 in range(times.shape[0]):
        row = row0 + i0
        whiten_one(v[i0], st.offset, st.noise, st.whole, st.hi, st.lo, st.last, st.clipped, z, mask)
        dt = times[i0] - (t_prev if i0 == 0 else times[i0 - 1])
        _offsets_predict(dt, q_accel, q_dipole, walk, scale, y, pa, x12, p12, xo, po, tmp)
        rej = rb[row]
        for c in range(nc):
            rej[c] = False
        nis, m, r = _offsets_update(DIPOLE, st.params, src, z, mask, y, pa, scale, model_error, gate, n_iter, True,
                                    rej, h, jac, si, use, rr, ee, gm, sm, ls, bm, w, yp, xl)
        x_si = xb[row]
        p_si = pb[row]
        for i in range(12):
            st.x[i] = y[i]
            x_si[i] = y[i] * scale[i]
        for i in range(12):
            for j in range(12):
                st.p[i, j] = pa[i, j]
                p_si[i, j] = pa[i, j] * (scale[i] * scale[j])
        nisb[i0] = nis
        usedb[i0] = m
        rep += r
        if watch_push(nis, float(m), st.ring_nis, st.ring_dof, st.ring_ok, st.count, armed, st.bound):
            return i0 + 1, rep, True
    return times.shape[0], rep, False


OFFSET_STATES_INFLATION = 1.0
"""The factor on the std of the batch start's offsets (its joint
Gauss-Newton covariance with the state) that the filter with the offsets as
states starts from (:func:`offset_states_prior`); where the offsets are
taken as exact the start's std is widened by :data:`~.trajectory.START_OFFSETS_INFLATION`
instead."""

OFFSET_STATES_WALK = 0.0
"""Random walk of the offsets as states, whitened units squared a second
(0: constant offsets, as every other estimator here takes them)."""


ON_START_STD = 2.0
"""With ``[ukf] offset_states = on``, the largest ratio of the offsets'
std in force to a quiet pre-trigger mean's ``noise / sqrt(n)`` (every
coil) at which a start that took them as exact may carry them as states
(:func:`on_start_refused`).  The far field's prediction adds about 1e-5
of it (median over the coils) on the far records (straight_yaw,
complex_manoeuvre 1 %); the late records' far field held in the window
(``Tracker._start`` widens the std to it) makes it 12.5-13.8 on the
largest coil on straight_yaw late 1 % (seeds 0-2) and 5.4-6.7 on
sand_target late 1 % (seeds 0-1); 2 is set between the two, not fitted."""


def on_start_refused(ch) -> str:
    """Why ``[ukf] offset_states = on`` may not carry the offsets as states
    from this start (``""``: it may).

    The states' prior (:func:`offset_states_prior`) is the start's joint
    covariance with the offsets where a batch start estimated them;
    otherwise the start's state covariance, computed with the offsets in
    force taken as exact, beside the offsets' own std, uncorrelated.  That
    is honest only where their error is too small to move the start: a
    quiet pre-trigger's mean (std within :data:`ON_START_STD` of ``noise /
    sqrt(n)``), or the offsets a filter with them as states had learnt (a
    re-seed's, :meth:`~.ukf.Tracker._reseed_channels`).  Where none are in
    force (a pointwise seed on a record without a pre-trigger, its constant
    of integration unknown: complex_manoeuvre late 0.1 % offsets seed 3,
    3.46 mm at coverage 0.03, started at sample 72 and never diverged) or
    their std was widened past the pre-trigger mean's (the far field held
    in the window: straight_yaw late 1 %, seeds 0-1, 8.3-11.1 mm at coverage
    0.26-0.45, the start 16-20 mm off at position NEES 44-85), the states'
    bands do not cover.

    The first pass's offsets (``offset_kind`` ``first pass``,
    :func:`~magfilter.estimators.offsets.first_pass_offsets`) are refused
    too, though no start reaches this with them today: the first pass reads
    the whole record (the batch graph), so it runs only for the
    whole-record methods (:func:`~magfilter.estimators.offsets.needs_first_pass`:
    rts, graph, fixedlag, and ukf where it is not causal), none of which
    carries the offsets as states; the :class:`~magfilter.estimators.ukf.Tracker`
    (the only caller, through :func:`offset_states_decision`; also
    :func:`~magfilter.estimators.ukf.causal_run`, ``track --method ukf``)
    makes its own channels (a pre-trigger's mean, less its far field; the
    batch start's estimates; a re-seed's learnt ones; or none).  Were they
    handed to it, the ratio rule would not apply: their std
    (:func:`~magfilter.estimators.offsets.first_pass_std`) is a stand-in of
    one sample's noise, set so that the seed is not over-confident, not the
    std of their error (the graph's own is over-confident), and the start's
    covariance would take them as exact with no response to them computed;
    whether such a prior covers is not measured, so the start runs as
    ``off``, as ``auto`` does with them.

    Parameters
    ----------
    ch : Channels
        The channels the start runs with (``offset_kind``, ``offset_std``,
        ``n_pretrigger``, ``noise``).

    Returns
    -------
    str
        Empty, or the reason in words.
    """
    kind = str(ch.offset_kind)
    if kind == "batch start":
        return ""                  # a batch start's joint estimate, or a re-seed's learnt offsets
    if kind == "none" or ch.offset is None:
        return ("no offsets are in force (none measured or estimated) and the start's covariance leaves their "
                "error out")
    if kind == "first pass":
        return ("the offsets are the first pass's, their std one sample's noise (not their error's), and the "
                "start's covariance takes them as exact")
    if not kind.startswith("pretrigger") or ch.n_pretrigger < 1:
        return f"the offsets are the {kind}'s and the start's covariance takes them as exact"
    if ch.offset_std is None:
        return ""
    ratio = float(np.max(np.asarray(ch.offset_std, float) * math.sqrt(ch.n_pretrigger) / ch.noise))
    if ratio > ON_START_STD:
        return (f"the offsets' std is up to {ratio:.3g}x a quiet pre-trigger mean's (the far field held in the "
                "window), and the start's covariance takes them as exact")
    return ""


ON_REFUSED = "off for this start ([ukf] offset_states = on refused: "
"""How the track's ``auto_offset_states`` begins where ``on`` was refused at
a start (:func:`offset_states_decision`); the reason follows, up to
:data:`ON_REFUSED_END`."""

ON_REFUSED_END = ", so the states' bands would not cover"

EARLIER_START = "; earlier, the start at sample "
"""Where the track's ``auto_offset_states`` after a re-seed goes on with an
earlier start's refusal (:func:`reseed_states_said`)."""


def reseed_states_said(before: str, now: str, k_before: int, k_now: int) -> str:
    """The track's ``auto_offset_states`` after a re-seed at sample
    ``k_now``: the re-seed's decision ``now`` and, where ``on`` was refused
    at an earlier start, why (the previous start's words ``before``, that
    start at sample ``k_before``, and the refusals ``before`` carried on
    from starts before it): the published samples from that start to the
    divergence are its (:func:`~.ukf.recovered_samples`), and the re-seed's
    words alone lose the reason (straight_yaw late 1 % offsets, ``on``:
    refused at 127, a re-seed at 264).

    Parameters
    ----------
    before, now : str
        The previous start's and the re-seed's ``auto_offset_states``.
    k_before, k_now : int
        Their samples.

    Returns
    -------
    str
        ``now`` where no start before it was refused; else ``now (this from
        the re-seed at sample k_now); earlier, the start at sample k_before
        ran as off ([ukf] offset_states = on refused there: why)``, the
        earlier refusals after it.
    """
    head, sep, rest = before.partition(EARLIER_START)
    earlier = sep + rest
    if head.startswith(ON_REFUSED):
        why = head[len(ON_REFUSED):].split(ON_REFUSED_END)[0]
        earlier = f"{EARLIER_START}{k_before} ran as off ([ukf] offset_states = on refused there: {why})" + earlier
    if not earlier:
        return now
    return f"{now} (this from the re-seed at sample {k_now}){earlier}"


def offset_states_decision(mode: str, ch, info: dict, offline: bool) -> tuple[bool, str]:
    """Whether the causal filter carries the offsets as states (``[ukf]
    offset_states``), and why, in words (the track's ``auto_offset_states``).

    ``on``: on, except from a start whose prior would not cover
    (:func:`on_start_refused`): that start runs with the offsets taken as
    exact, their std in the noise, as ``auto`` does there, and the track
    says why; a later start (a re-seed after a divergence, from a batch
    start that estimated the offsets) carries them as states again
    (complex_manoeuvre late 0.1 % offsets seed 3: the pointwise start at
    sample 72 diverges and re-seeds at 234).

    ``auto``: on in ``track --method ukf``'s whole-record run
    (``offline``, :func:`~.ukf.causal_run`) where the offsets in force are the
    batch start's estimates (no pre-trigger measured them: their error is
    the late record's systematic, hard_records_notes.md session 13); off
    where a pre-trigger's mean is in force, and off in a running
    :class:`~.ukf.Tracker` (``magfilter stream``: the augmented update,
    O((12 + C) C^2) a sample, is not real time at 30 coils).

    Parameters
    ----------
    mode : {'auto', 'on', 'off'}
    ch : Channels
        The channels the start runs with (``offset_kind``).
    info : dict
        The start's info (``init_offsets_V`` where the batch start estimated the offsets).
    offline : bool
        Whether the Tracker is :func:`~.ukf.causal_run`'s.

    Returns
    -------
    (bool, str)
    """
    kind = str(ch.offset_kind)
    batch = kind == "batch start" and "init_offsets_V" in info
    if mode == "on":
        why = on_start_refused(ch)
        if why:
            return False, (f"{ON_REFUSED}{why}{ON_REFUSED_END}); the offsets taken as exact, their error in the "
                           "noise; a later start from a batch start's estimates carries them as states")
        return True, f"on ([ukf] offset_states = on): each coil's offset a state of the filter, from the {kind}'s"
    if mode == "off":
        return False, "off ([ukf] offset_states = off): the offsets taken as exact, their error in the noise"
    if not offline:
        return False, ("off (auto, running Tracker: the augmented update is not real time at 30 coils); the "
                       "offsets taken as exact, their error in the noise")
    if batch and ch.noise_floored:
        # hard_records late, noise 0, seed 0 (s13figs, 245ce19): RMSE 0.11-0.85x off's but coverage
        # complex_manoeuvre offsets 0.53 -> 0.13, straight_yaw all 1.00 -> 0.00: the bands are the product
        return False, ("off (auto): the offsets are the batch start's estimates, but the noise is at its floor (a "
                       "noise-free record, where the states' bands are not honest); the offsets taken as exact, "
                       "their error in the noise")
    if batch:
        return True, ("on (auto): the offsets are the batch start's estimates (no pre-trigger measured them); "
                      "each coil's offset a state of the filter from the start's joint covariance, no consider term")
    return False, f"off (auto): the offsets are the {kind}'s, taken as exact, their error in the noise"


def offset_states_prior(ch, info: dict, init: tuple, offset_prior: float) -> tuple[np.ndarray, np.ndarray]:
    """The augmented prior ``(y0, P0)`` of the filter with the offsets as
    states at the start ``init = (k0, x0, p0)``: scaled states
    (:func:`~magfilter.models.state_scale` of ``x0``) and the offsets'
    corrections in whitened units (mean 0: the offsets in force are the
    estimate).

    After a batch start that estimated the offsets (``offset_kind`` ``batch
    start``) its joint posterior: ``P_bb`` the fit's offsets' covariance
    (``init_offsets_cov``, times :data:`OFFSET_STATES_INFLATION` squared),
    ``P_xb = R P_bb`` with ``R`` the start state's response to them
    (``init_offsets_response``; the fit's mean conditional on the offsets
    moves by ``R`` per unit), ``P_xx = p0`` (which carries ``R P_bb R^T``
    already; the inflation's excess is added); a coil the fit had no
    sample of gets ``offset_prior`` deviations.  Otherwise the offsets'
    ``offset_std`` (a pre-trigger's mean: ``noise / sqrt(n)``), or
    ``offset_prior`` deviations where there is none, uncorrelated with the
    state.

    Parameters
    ----------
    ch : Channels
        The channels the filter runs with (no offset noise).
    info : dict
        The start's info.
    init : (k0, x0, p0)
    offset_prior : float
        ``[ukf] offset_prior``, noise deviations.

    Returns
    -------
    y0 : (12 + C,) array
    p0 : (12 + C, 12 + C) array
    """
    _, x0, p0 = init
    sc = state_scale(x0)
    c = ch.noise.size
    pa = np.zeros((12 + c, 12 + c))
    pa[:12, :12] = p0 / np.outer(sc, sc)
    if ch.offset_kind == "batch start" and "init_offsets_cov" in info:
        # a wide start (Tracker._passed_batch) is no longer widened blindly: the whole-record run checks the
        # start's offsets against the record after it and widens where they fail (start_check, session 14)
        f2 = OFFSET_STATES_INFLATION ** 2
        cov = np.asarray(info["init_offsets_cov"], float)
        r = np.asarray(info["init_offsets_response"], float) / sc[:, None]
        pbb = f2 * cov
        none = np.diag(cov) <= 0.0
        pbb[none, :] = 0.0
        pbb[:, none] = 0.0
        pbb[none, none] = offset_prior ** 2
        pxb = r @ (f2 * cov)
        pa[:12, :12] += (f2 - 1.0) * (r @ cov @ r.T)
        pa[:12, 12:] = pxb
        pa[12:, :12] = pxb.T
        pa[12:, 12:] = pbb
    else:
        std = np.full(c, float(offset_prior))
        if ch.offset_std is not None:
            got = np.isfinite(ch.offset_std)
            std[got] = np.asarray(ch.offset_std, float)[got] / ch.noise[got]
        pa[12:, 12:] = np.diag(std ** 2)
    pa = 0.5 * (pa + pa.T)
    return np.r_[x0 / sc, np.zeros(c)], pa


def offsets_filter(shot: Shot, q_accel: float, q_dipole: float, init: tuple, ch, zmask: tuple, y0: np.ndarray,
                   p0: np.ndarray, model_error: float, gate: float, iterations: int
                   ) -> tuple[FilterRun, tuple[np.ndarray, np.ndarray, float]]:
    """The filter with the offsets as states over a shot from ``init``
    (:func:`offsets_run`, point dipole, conditional gate): the
    :class:`~.ukf.Tracker`'s backlog at a start.

    Parameters
    ----------
    shot : Shot
    q_accel, q_dipole : float
    init : (k0, x0, p0)
        First sample and its prior (the kinematic part of ``y0``, ``p0``).
    ch : Channels
        Offsets and noise the voltages are whitened with (``zmask``'s).
    zmask : (z, mask)
        Whitened voltages and usable samples, (N, C) each.
    y0, p0 : arrays
        The augmented prior at ``k0`` (:func:`offset_states_prior`).
    model_error, gate : float
    iterations : int
        Gauss-Newton steps of the update.

    Returns
    -------
    run : FilterRun
        Kinematic posteriors (SI) from ``k0``; priors and log-likelihood NaN.
    state : (y, P, walk)
        The augmented posterior at the last sample, and the offsets' walk
        (:data:`OFFSET_STATES_WALK`): the running state.
    """
    k0, x0, _ = init
    z, mask = zmask
    n, c = z.shape
    sc = state_scale(x0)
    coils = shot.coils
    params = measurement_params(coils.position, coils.axis, coils.sensitivity / ch.noise)
    dts = np.r_[np.nan, np.diff(shot.time[k0:])]
    x = np.full((n, 12), np.nan)
    p = np.full((n, 12, 12), np.nan)
    rej = np.zeros((n, c), bool)
    nis = np.full(n, np.nan)
    used = np.zeros(n, np.int64)
    y, pa = np.array(y0, float), np.ascontiguousarray(p0, dtype=float).copy()
    rep = offsets_run(DIPOLE, params, NO_SOURCE, dts, np.ascontiguousarray(z[k0:]), np.ascontiguousarray(mask[k0:]),
                      y, pa, sc, float(q_accel), float(q_dipole), OFFSET_STATES_WALK, float(model_error),
                      float(gate), int(iterations), True, x[k0:], p[k0:], rej[k0:], nis[k0:], used[k0:])
    processed = np.zeros(n, bool)
    processed[k0:] = True
    run = FilterRun(x, p, np.full_like(x, np.nan), np.full_like(p, np.nan), nis, used.astype(float),
                    np.full(n, np.nan), rej, processed, k0, int(rep))
    return run, (y, pa, OFFSET_STATES_WALK)


# The batch start's offsets checked against the record after it (start_offsets_checked). Where the causal filter
# carries the DC offsets as states from a batch start (offset_states_decision: track --method ukf's whole-record run
# on a record without a pre-trigger), the offsets' prior is the start's fit's covariance, which at a weak signal can
# be far too narrow (complex_manoeuvre late 0.1 %, seed 3: the start's offsets 3.4 of the fit's std off). The
# innovations do not show it (NIS / dof 0.57-0.99 over 8-512 samples; the state takes up what the offsets' error does
# to the voltages while the projectile is far); what the record says about the offsets does: a consistent filter's
# offsets at the record's end b_1 differ from the start's b_0 with covariance P_0 - P_1, so T = d^T (P_0 - P_1)^-1 d
# is chi-square (offsets_update_stat). Where it fails (START_CHECK_PROB) the offsets' prior is widened by T / dof and
# tested again (at most START_CHECK_ROUNDS times). The test reads the whole record after the start (the Tracker's
# lookahead): the whole-record run's, not a running stream's.


START_CHECK_PROB = 0.999
"""The test's level: the start's offsets' prior fails where ``T`` exceeds
this quantile of its chi-square (straight_yaw and sand_target late 0.1 %,
offsets and all, seeds 0-2: tails 0.12-0.99; the complex_manoeuvre rows
under 0.90 coverage: 2e-5 and below)."""

START_CHECK_LEARNT = 0.05
"""The test's directions: those of the offsets in which the record took at
least this fraction of the prior's variance (elsewhere ``P_0 - P_1`` is
too small to divide by, and the data say nothing)."""

START_CHECK_ROUNDS = 4
"""At most this many widenings of a failing prior (each by the test's
``T / dof`` on the prior before)."""


@njit(cache=True)
def _offsets_after(params, src, dts, z, mask, y, pa, scale, q_accel, q_dipole, walk, model_error, gate,
                   n_iter) -> None:
    """The filter with the offsets as states over ``z``, ``mask`` (M, C)
    from the prior ``y``, ``pa`` (in place: the posterior at the last
    sample), predict over ``dts`` (none where NaN) and update as
    :func:`~magfilter.estimators.ukf.offsets_run` does (the conditional
    gate), without its outputs."""
    nc = z.shape[1]
    h, jac, si, use, rr, ee, w, gm, sm, ls, bm, yp, xl, x12, xo, p12, po, tmp = _aug_work(nc, y.shape[0])
    rej = np.zeros(nc, np.bool_)
    for k in range(z.shape[0]):
        if dts[k] == dts[k]:
            _offsets_predict(dts[k], q_accel, q_dipole, walk, scale, y, pa, x12, p12, xo, po, tmp)
        for c in range(nc):
            rej[c] = False
        _offsets_update(DIPOLE, params, src, z[k], mask[k], y, pa, scale, model_error, gate, n_iter, True, rej, h,
                        jac, si, use, rr, ee, gm, sm, ls, bm, w, yp, xl)


def offsets_update_stat(d: np.ndarray, p0: np.ndarray, p1: np.ndarray,
                        learnt: float = START_CHECK_LEARNT) -> tuple[float, int]:
    """The offsets' update ``d = b_1 - b_0`` (C,) against its covariance
    ``p0 - p1`` (the prior's less the posterior's), in the directions where
    the data took at least ``learnt`` of the prior's variance (the
    generalised eigenproblem ``(p0 - p1) v = lam p0 v``, ``lam >= learnt``;
    coils of zero prior variance left out): ``T`` and those directions'
    count (0, and ``T`` NaN, where there is none, or where ``d`` or ``p1``
    is not finite)."""
    on = np.diag(p0) > 0.0
    if not on.any() or not (np.all(np.isfinite(d)) and np.all(np.isfinite(p1))):
        return float("nan"), 0       # (also where the check's filter run did not stay finite)
    a, b = p0[np.ix_(on, on)], p1[np.ix_(on, on)]
    lam, v = eigh(0.5 * ((a - b) + (a - b).T), 0.5 * (a + a.T))
    keep = lam >= learnt
    if not keep.any():
        return float("nan"), 0
    u = v[:, keep].T @ d[on]          # (v^T p0 v = I: each component's variance under p0 - p1 is its lam)
    return float(np.sum(u * u / lam[keep])), int(keep.sum())


def offsets_test(shot, fch, k0: int, y0: np.ndarray, pa0: np.ndarray, scale: np.ndarray, q_accel: float,
                 q_dipole: float, walk: float, model_error: float, gate: float, iterations: int) -> dict:
    """:func:`offsets_update_stat` of the filter with the offsets as states
    run from its prior ``y0``, ``pa0`` (scaled by ``scale``, as
    :func:`~magfilter.estimators.ukf.offsets_filter` runs it) at sample
    ``k0`` to the record's end, on the record's causal whitening from its
    first sample (a Tracker's masks are those of the whole record).

    Returns
    -------
    dict
        ``stat`` (``T``), ``dof``, ``p`` (its chi-square tail; NaN where
        there is no direction to test), ``samples`` (after the start).
    """
    z, mask = Observations(shot.coils, fch).whiten(shot.voltage)
    coils = shot.coils
    params = measurement_params(coils.position, coils.axis, coils.sensitivity / fch.noise)
    dts = np.r_[np.nan, np.diff(shot.time[k0:])]
    y, pa = np.array(y0, float), np.ascontiguousarray(pa0, dtype=float).copy()
    _offsets_after(params, NO_SOURCE, dts, np.ascontiguousarray(z[k0:]), np.ascontiguousarray(mask[k0:]), y, pa,
                   np.asarray(scale, float), float(q_accel), float(q_dipole), float(walk), float(model_error),
                   float(gate), int(iterations))
    stat, dof = offsets_update_stat(y[12:] - np.asarray(y0, float)[12:], np.asarray(pa0)[12:, 12:], pa[12:, 12:])
    return {"stat": stat, "dof": dof, "p": float(chi2.sf(stat, dof)) if dof else float("nan"),
            "samples": int(shot.n_samples - k0)}


def widened_offsets_prior(pa0: np.ndarray, known: np.ndarray, f2: float) -> np.ndarray:
    """The augmented prior covariance ``pa0`` (12 scaled states, then the
    C whitened offsets: :func:`~magfilter.estimators.ukf.offset_states_prior`)
    with the offsets of the coils ``known`` (C,) bool widened ``f2`` times in
    variance: ``P_bb`` and ``P_xb`` times ``f2``, ``P_xx`` plus ``(f2 - 1)
    P_xb P_bb^-1 P_bx``, so that the state given the offsets is as before and
    only the offsets' spread (and what it moves of the state) is wider.  The
    other coils (no sample in the start's fit: their own prior) are kept."""
    idx = 12 + np.flatnonzero(known)
    out = np.array(pa0, float)
    if idx.size == 0 or f2 <= 1.0:
        return out
    b = out[np.ix_(idx, idx)]
    x = out[:12, idx]
    out[:12, :12] += (f2 - 1.0) * (x @ np.linalg.solve(b, x.T))
    out[np.ix_(idx, idx)] = f2 * b
    out[:12, idx] = f2 * x
    out[idx, :12] = f2 * x.T
    return 0.5 * (out + out.T)


def start_offsets_checked(record, fch, k0: int, init: tuple, y0: np.ndarray, pa0: np.ndarray, info: dict,
                          q_accel: float, q_dipole: float, model_error: float, gate: float, iterations: int
                          ) -> tuple[np.ndarray, dict, str]:
    """The check of the batch start's offsets (the module's docstring) at
    the start ``init`` (record sample ``k0``) on ``record``: where
    :func:`offsets_test` fails at :data:`START_CHECK_PROB`, the offsets'
    prior is widened by its ``T / dof`` (:func:`widened_offsets_prior`) and
    tested again, at most :data:`START_CHECK_ROUNDS` times.

    Returns
    -------
    pa : array
        The prior covariance to start from (``pa0`` where the check passes or is not made).
    figures : dict
        The track's ``start_offsets_check_*`` attrs: the first test's ``T``,
        ``dof``, ``p``, the last one's ``p`` and the widening (std factor; 1
        where none); empty where the check is not made.
    said : str
        The decision in words (the track's ``auto_start_offsets_check``).
    """
    if "init_offsets_cov" not in info:
        return pa0, {}, "not made: the offsets in force are not a batch start's estimates"
    scale = state_scale(init[1])
    known = np.diag(np.asarray(info["init_offsets_cov"], float)) > 0.0

    def test(pa: np.ndarray) -> dict:
        return offsets_test(record, fch, k0, y0, pa, scale, q_accel, q_dipole, OFFSET_STATES_WALK, model_error,
                            gate, iterations)

    level = 1.0 - float(START_CHECK_PROB)
    first = last = test(pa0)
    if not first["dof"]:
        return pa0, {}, (f"not made: the {first['samples']} samples after the start took less than "
                         f"{START_CHECK_LEARNT:g} of the offsets' prior variance in every direction (or the "
                         "check's filter run did not stay finite)")
    said = (f"the offsets' update over the {first['samples']} samples after the start against its covariance, "
            f"T = {first['stat']:.1f} on {first['dof']} directions (chi-square tail p = {first['p']:.2g}, level "
            f"{level:g})")
    pa, f2, rounds = pa0, 1.0, 0
    while last["p"] < level and rounds < START_CHECK_ROUNDS:
        f2 *= max(last["stat"] / last["dof"], 1.0)
        pa = widened_offsets_prior(pa0, known, f2)
        last = test(pa)
        rounds += 1
    figures = {"start_offsets_check_T": first["stat"], "start_offsets_check_dof": first["dof"],
               "start_offsets_check_p": first["p"], "start_offsets_check_p_after": last["p"],
               "start_offsets_widened": float(np.sqrt(f2))}
    if not rounds:
        return pa0, figures, "passed: " + said + "; the start's offsets' prior kept"
    return pa, figures, ("failed: " + said + f"; the offsets' prior widened {np.sqrt(f2):.3g}x in std ({rounds} "
                         f"round(s) of T / dof; then p = {last['p']:.2g}) and the filter run from the start on it "
                         "(the check reads the record after the start: whole-record run only)")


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


kernel_cache.refresh(__name__)   # numba keys this module's cache on its own source only: drop it where its callees changed
