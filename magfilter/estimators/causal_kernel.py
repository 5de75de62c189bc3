"""Compiled per-sample work of the causal filter (:meth:`magfilter.estimators.ukf.Tracker.step`).

Once the filter runs, one sample is one compiled call, :func:`causal_step`:

1. the causal whitening and masks of :meth:`magfilter.estimators.ukf.Observations.whiten`
   for one sample (:func:`whiten_one`: running extremes, clipped runs,
   whitened voltages, usable mask);
2. the predict and measurement update of the filter kernel (the body of
   :func:`magfilter.estimators.ukf._run` for one sample: ``dynamics_kernel``,
   ``_predict``, then ``_iekf_update`` or ``_ukf_update``);
3. the posterior in SI units, and the divergence watch of the trailing NIS
   window (:func:`watch_push`, the test of
   :func:`magfilter.estimators.ukf.first_divergence` applied causally).

Python is left with the rare events (the start, a re-seed).  The arguments
are plain arrays and numbers: numba's dispatcher unboxes those in tens of
nanoseconds each, against microseconds for a namedtuple of arrays, so the
kernel's scratch (:data:`magfilter.estimators.ukf.Work`) and the unused
:data:`magfilter.estimators.ukf.Source` are carved out of two flat buffers
(:func:`new_state`) inside the call; the outputs go to rows of blocks the
caller allocates once per many samples.  Nothing here is ``fastmath``: the
masks compare with NaN and the sums are added in the order the Python code
they replace adds them, so the results are the same.
"""

from __future__ import annotations

from collections import namedtuple

import numpy as np
from numba import njit

from ..models import dynamics_kernel
from .ukf import DIPOLE, Source, Work, _iekf_update, _predict, _ukf_update

N_STATE = 12
N_SIGMA = 2 * N_STATE + 1

StepState = namedtuple("StepState", "offset noise hi lo last params x p scale wm wc consts ring_nis ring_dof bound "
                                    "whole clipped ring_ok count")
"""The running filter's state, as views of the two flat buffers of
:func:`new_state` (float64 ``F`` and int64 ``I``): the
:class:`~magfilter.estimators.ukf.Observations` (``offset``, ``noise``
(C,); running extremes ``hi``, ``lo`` (C,), last samples ``last`` (2, C),
``whole`` channels (C,) 0/1 and ``clipped`` counts (C,)); the measurement
parameters ``params`` (7, C); the posterior ``x`` (12,), ``p`` (12, 12) in
scaled states and the ``scale`` (12,); sigma-point weights ``wm``, ``wc``
(25,); ``consts`` (q_accel, q_dipole, model_error, gate, spread); the
divergence watch's rings ``ring_nis``, ``ring_dof``, ``ring_ok`` (window +
1), filled ``count`` (1,), and its chi-square ``bound`` by degrees of
freedom (window C + 1,)."""

_HEAD = 5
"""int64 header of ``I``: channels, window + 1, bound length, update code, Gauss-Newton steps."""


def _sizes(nc: int, w1: int, nb: int) -> tuple[int, int]:
    n, s = N_STATE, N_SIGMA
    state = 6 * nc + 7 * nc + n + n * n + n + 2 * s + 5 + 2 * w1 + nb
    work = (3 * n * n + 2 * n * n            # lo um mm; F, Q
            + 2 * n * n + 2 * n + n * n       # prior and posterior covariance and mean; predict's scratch
            + nc + 2 * nc * n + 2 * nc        # h jac at r rw
            + 6 * n                           # si xi u u_prev b g
            + 2 * s * n + 3 * s * nc + s * n + nc * nc + n * nc  # sig sig_si hz hu zw xw ls jt
            + nc)                             # z, the whitened sample
    return state + work, _HEAD + 3 * nc + w1 + 1


def new_state(nc: int, window: int, update: int, n_iter: int) -> tuple[np.ndarray, np.ndarray]:
    """Zeroed buffers ``(F, I)`` of the compiled step for ``nc`` channels, a
    divergence window of ``window`` samples, the kernel's ``update`` code and
    ``n_iter`` Gauss-Newton steps; :func:`views` names their parts."""
    w1 = window + 1
    nb = window * nc + 1
    nf, ni = _sizes(nc, w1, nb)
    ibuf = np.zeros(ni, np.int64)
    ibuf[:_HEAD] = nc, w1, nb, update, n_iter
    return np.zeros(nf), ibuf


@njit(cache=True)
def _take(buf: np.ndarray, at: int, size: int) -> tuple[np.ndarray, int]:
    return buf[at:at + size], at + size


@njit(cache=True)
def _state(fbuf: np.ndarray, ibuf: np.ndarray) -> tuple[StepState, int]:
    """The named views of the buffers, and where the float scratch begins."""
    nc, w1, nb = ibuf[0], ibuf[1], ibuf[2]
    at = 0
    offset, at = _take(fbuf, at, nc)
    noise, at = _take(fbuf, at, nc)
    hi, at = _take(fbuf, at, nc)
    lo, at = _take(fbuf, at, nc)
    last, at = _take(fbuf, at, 2 * nc)
    params, at = _take(fbuf, at, 7 * nc)
    x, at = _take(fbuf, at, N_STATE)
    p, at = _take(fbuf, at, N_STATE * N_STATE)
    scale, at = _take(fbuf, at, N_STATE)
    wm, at = _take(fbuf, at, N_SIGMA)
    wc, at = _take(fbuf, at, N_SIGMA)
    consts, at = _take(fbuf, at, 5)
    ring_nis, at = _take(fbuf, at, w1)
    ring_dof, at = _take(fbuf, at, w1)
    bound, at = _take(fbuf, at, nb)
    it = _HEAD
    whole, it = _take(ibuf, it, nc)
    clipped, it = _take(ibuf, it, nc)
    ring_ok, it = _take(ibuf, it, w1)
    count, it = _take(ibuf, it, 1)
    return StepState(offset, noise, hi, lo, last.reshape((2, nc)), params.reshape((7, nc)), x,
                     p.reshape((N_STATE, N_STATE)), scale, wm, wc, consts, ring_nis, ring_dof, bound, whole,
                     clipped, ring_ok, count), at


@njit(cache=True)
def views(fbuf: np.ndarray, ibuf: np.ndarray) -> StepState:
    """:data:`StepState`: the named parts of the buffers of :func:`new_state`."""
    return _state(fbuf, ibuf)[0]


@njit(cache=True)
def whiten_one(v: np.ndarray, offset: np.ndarray, noise: np.ndarray, whole: np.ndarray, hi: np.ndarray,
               lo: np.ndarray, last: np.ndarray, clipped: np.ndarray, z: np.ndarray, mask: np.ndarray) -> None:
    """One sample of :meth:`~magfilter.estimators.ukf.Observations.whiten`:
    updates the running extremes ``hi``, ``lo`` (C,), the last two samples
    ``last`` (2, C) and the clipped counts (C,) in place, and writes the
    whitened voltages (0 where masked) into ``z`` and the usable mask into
    ``mask`` (C,).

    As the numpy code: ``hi = fmax(hi, v)``, ``lo = fmin(lo, v)`` (NaN
    ignored); ``span = hi - lo`` with NaN and +inf taken as 0 and -inf as
    the most negative float; a sample is clipped when it equals (within
    ``1e-9 span``) the two before it and a running extreme, on a channel not
    left out whole."""
    big = np.finfo(np.float64).max
    for i in range(v.shape[0]):
        x = v[i]
        h = hi[i]
        if not (h >= x or x != x):        # np.fmax(h, x)
            h = x
        lw = lo[i]
        if not (lw <= x or x != x):       # np.fmin(lw, x)
            lw = x
        span = h - lw
        if span != span or span == np.inf:
            span = 0.0
        elif span == -np.inf:
            span = -big
        tol = 1e-9 * span
        same = abs(x - last[1, i]) <= tol and abs(x - last[0, i]) <= tol
        rail = abs(x - h) <= tol or abs(x - lw) <= tol
        clip = same and rail and not whole[i]
        hi[i] = h
        lo[i] = lw
        last[0, i] = last[1, i]
        last[1, i] = x
        if clip:
            clipped[i] += 1
        zi = (x - offset[i]) / noise[i]
        ok = np.isfinite(zi) and not whole[i] and not clip
        z[i] = zi if ok else 0.0
        mask[i] = ok


@njit(cache=True)
def watch_push(nis: float, dof: float, ring_nis: np.ndarray, ring_dof: np.ndarray, ring_ok: np.ndarray,
               count: np.ndarray, armed: bool, bound: np.ndarray) -> bool:
    """Push one processed sample's NIS and degrees of freedom into the
    trailing window (rings of ``window + 1``, oldest first, ``count[0]``
    filled) and test it: True when ``armed``, the last ``window`` samples
    all had an update, and the sum of their NIS exceeds ``bound[d]``, ``d``
    the sum of their degrees of freedom (the Tracker's former
    ``_watch``: the same sums, in the same order)."""
    w1 = ring_nis.shape[0]
    ok = dof > 0 and np.isfinite(nis)
    n = count[0]
    if n == w1:
        for i in range(w1 - 1):
            ring_nis[i] = ring_nis[i + 1]
            ring_dof[i] = ring_dof[i + 1]
            ring_ok[i] = ring_ok[i + 1]
        n -= 1
    ring_nis[n] = nis if ok else 0.0
    ring_dof[n] = dof if ok else 0.0
    ring_ok[n] = ok
    count[0] = n + 1
    if not armed or count[0] < w1:
        return False
    for i in range(1, w1):
        if not ring_ok[i]:
            return False
    d = 0.0
    s = 0.0
    for i in range(1, w1):
        d += ring_dof[i]
    for i in range(1, w1):
        s += ring_nis[i]
    return s > bound[int(round(d))]


@njit(cache=True)
def watch_run(nis: np.ndarray, dof: np.ndarray, ring_nis: np.ndarray, ring_dof: np.ndarray, ring_ok: np.ndarray,
              count: np.ndarray, armed: bool, bound: np.ndarray) -> int:
    """:func:`watch_push` over a run of samples (the backlog the filter
    starts with); returns the index of the first that leaves the bound, -1
    if none (after it the watch is disarmed, as the Tracker is then
    seeking a re-seed)."""
    first = -1
    for k in range(nis.shape[0]):
        if watch_push(nis[k], dof[k], ring_nis, ring_dof, ring_ok, count, armed and first < 0, bound):
            first = k
    return first




@njit(cache=True)
def causal_step(dt: float, v: np.ndarray, armed: bool, fbuf: np.ndarray, ibuf: np.ndarray, xb: np.ndarray,
                pb: np.ndarray, rb: np.ndarray, row: int) -> tuple[float, int, int, bool]:
    """One sample of the running causal filter (point dipole, point coils):
    whitening and masks (:func:`whiten_one`), predict and measurement update
    (the body of :func:`magfilter.estimators.ukf._run` for one sample), the
    posterior in SI units, and the divergence watch (:func:`watch_push`).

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
        The state of :func:`new_state` (:data:`StepState`), updated in
        place: the Observations' running extremes, last samples and clipped
        counts, the posterior, the watch's rings; and the scratch.
    xb, pb, rb : (B, 12), (B, 12, 12), (B, C) bool
        Output blocks: row ``row`` receives the posterior mean and
        covariance (SI) and the channels the gate left out.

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
    n, s = N_STATE, N_SIGMA
    st, at = _state(fbuf, ibuf)
    nc = st.offset.shape[0]
    flo, at = _take(fbuf, at, n * n)
    fum, at = _take(fbuf, at, n * n)
    fmm, at = _take(fbuf, at, n * n)
    ff, at = _take(fbuf, at, n * n)
    fq, at = _take(fbuf, at, n * n)
    fpp, at = _take(fbuf, at, n * n)
    fpo, at = _take(fbuf, at, n * n)
    xp, at = _take(fbuf, at, n)
    xo, at = _take(fbuf, at, n)
    ftmp, at = _take(fbuf, at, n * n)
    h, at = _take(fbuf, at, nc)
    fjac, at = _take(fbuf, at, nc * n)
    fat, at = _take(fbuf, at, n * nc)
    r, at = _take(fbuf, at, nc)
    rw, at = _take(fbuf, at, nc)
    si, at = _take(fbuf, at, n)
    xi, at = _take(fbuf, at, n)
    u, at = _take(fbuf, at, n)
    u_prev, at = _take(fbuf, at, n)
    b, at = _take(fbuf, at, n)
    g, at = _take(fbuf, at, n)
    fsig, at = _take(fbuf, at, s * n)
    fsig_si, at = _take(fbuf, at, s * n)
    fhz, at = _take(fbuf, at, s * nc)
    fhu, at = _take(fbuf, at, s * nc)
    fzw, at = _take(fbuf, at, s * nc)
    fxw, at = _take(fbuf, at, s * n)
    fls, at = _take(fbuf, at, nc * nc)
    fjt, at = _take(fbuf, at, n * nc)
    z, at = _take(fbuf, at, nc)
    use = ibuf[ibuf.shape[0] - nc:]
    ws = Work(flo.reshape((n, n)), fum.reshape((n, n)), fmm.reshape((n, n)), h, fjac.reshape((nc, n)),
              fat.reshape((n, nc)), r, rw, use, si, xi, u, u_prev, b, g, fsig.reshape((s, n)),
              fsig_si.reshape((s, n)), fhz.reshape((s, nc)), fhu.reshape((s, nc)), fzw.reshape((s, nc)),
              fxw.reshape((s, n)), fls.reshape((nc, nc)), fjt.reshape((n, nc)))
    e0 = fbuf[:0]
    src = Source(np.int64(0), e0.reshape((1, 0)), e0.reshape((0, 1, 3)), e0.reshape((0, 1)), e0.reshape((0, 3)),
                 e0, e0.reshape((1, 0, 0)), e0, e0.reshape((0, 12)))
    q_accel, q_dipole, model_error, gate, spread = st.consts[0], st.consts[1], st.consts[2], st.consts[3], \
        st.consts[4]
    update, n_iter = ibuf[3], ibuf[4]
    mask = np.zeros(nc, np.bool_)
    whiten_one(v, st.offset, st.noise, st.whole, st.hi, st.lo, st.last, st.clipped, z, mask)
    fm = ff.reshape((n, n))
    qm = fq.reshape((n, n))
    pp = fpp.reshape((n, n))
    po = fpo.reshape((n, n))
    dynamics_kernel(dt, q_accel, q_dipole, st.scale, st.scale, fm, qm)
    _predict(st.x, st.p, fm, qm, xp, pp, ftmp.reshape((n, n)))
    rej = rb[row]
    for c in range(nc):
        rej[c] = False
    if update == 1:
        nis, m, _ll, rep = _ukf_update(DIPOLE, st.params, src, z, mask, xp, pp, st.scale, model_error, gate,
                                       st.wm, st.wc, spread, xo, po, rej, ws)
    else:
        nis, m, _ll, _ev, rep = _iekf_update(DIPOLE, st.params, src, z, mask, xp, pp, st.scale, model_error, gate,
                                             n_iter, xp, xo, po, rej, ws)
    x, p, scale = st.x, st.p, st.scale
    x_si = xb[row]
    p_si = pb[row]
    for i in range(n):
        x[i] = xo[i]
        x_si[i] = xo[i] * scale[i]
    for i in range(n):
        for j in range(n):
            p[i, j] = po[i, j]
            p_si[i, j] = po[i, j] * (scale[i] * scale[j])
    diverged = watch_push(nis, float(m), st.ring_nis, st.ring_dof, st.ring_ok, st.count, armed, st.bound)
    return nis, m, rep, diverged
