"""Compiled per-sample helpers of the causal filter (:meth:`magfilter.estimators.ukf.Tracker.step`).

Once the filter runs, one sample is one compiled call,
:func:`magfilter.estimators.ukf.causal_step`, and a block of samples one call
of :func:`magfilter.estimators.ukf.causal_block` (the step is the block over
one sample), which chains, sample by sample,

1. the causal whitening and masks of :meth:`magfilter.measurement.Observations.whiten`
   for one sample (:func:`whiten_one`: running extremes, clipped runs,
   whitened voltages, usable mask);
2. the predict (:func:`cv_predict`) and measurement update of the filter
   kernel (the body of :func:`magfilter.estimators.kalman._run` for one sample);
3. the posterior in SI units, and the divergence watch of the trailing NIS
   window (:func:`watch_push`, the test of
   :func:`magfilter.estimators.trajectory.first_divergence` applied causally).

Python is left with the rare events (the start, a re-seed).  The step's
arguments are plain arrays and numbers: numba's dispatcher unboxes those in
tens of nanoseconds each, against microseconds for a namedtuple of arrays,
so the state lives in two flat buffers (:func:`new_state`, named by
:data:`StepState`) and the kernel's scratch is carved out of them inside the
call (:func:`take`).  Nothing here is ``fastmath`` (no kernel of the
package is: :data:`magfilter.physics._JIT`): the masks compare with NaN and
the sums are added in the order of the code they replaced, so the results
are the same.  This module imports nothing from the package
(the step that needs the filter kernel lives beside it, in ``ukf``).
numba's cache checks only the caller's file: after editing this module,
touch ``ukf.py`` (or clear ``__pycache__``), or its cached kernels keep the
old :func:`cv_predict` inlined.
"""

from __future__ import annotations

from collections import namedtuple

import numpy as np
from numba import njit
from numba.core import cgutils
from numba.extending import intrinsic

N_STATE = 12
N_SIGMA = 2 * N_STATE + 1

StepState = namedtuple("StepState", "offset noise hi lo last params x p scale wm wc consts ring_nis ring_dof bound "
                                    "whole clipped ring_ok count")
"""The running filter's state, as views of the two flat buffers of
:func:`new_state` (float64 ``F`` and int64 ``I``): the
:class:`~magfilter.measurement.Observations` (``offset``, ``noise``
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


@intrinsic
def borrowed(typingctx, arr):
    """A view of ``arr`` (the whole of it) that holds no reference to its
    memory: numba's reference counting of every view taken of it, and of a
    namedtuple of such views (a :data:`~.kalman.Work` space: one count per
    array each time it is assigned or passed), is then a test of a null
    pointer instead of an atomic add.  For the running step's buffers and
    output rows, which its caller holds for the whole call
    (:func:`magfilter.estimators.ukf.causal_block`): about 90 counts up and
    as many down a sample at 30 coils, ~0.5-1 us of its ~6-9 us
    (benchmarks/results/ukf_speed.md, session 19).  Only for arrays that
    outlive every view of them, and never returned to Python (its views
    would not keep the memory alive).  The data, shape and strides are the
    array's: the arithmetic on them is the same."""
    def codegen(context, builder, sig, args):
        src = context.make_array(sig.args[0])(context, builder, args[0])
        out = context.make_array(sig.return_type)(context, builder, args[0])
        out.meminfo = cgutils.get_null_value(src.meminfo.type)
        return out._getvalue()
    return arr(arr), codegen


@njit(cache=True)
def take(buf: np.ndarray, at: int, size: int) -> tuple[np.ndarray, int]:
    """``buf[at:at + size]`` and the next offset (carving a flat buffer)."""
    return buf[at:at + size], at + size


@njit(cache=True)
def state_views(fbuf: np.ndarray, ibuf: np.ndarray) -> tuple[StepState, int]:
    """The named views of the buffers of :func:`new_state`, and where the
    float scratch begins."""
    nc, w1, nb = ibuf[0], ibuf[1], ibuf[2]
    at = np.int64(0)              # not a literal: take compiles once (int64 offsets, sizes)
    offset, at = take(fbuf, at, nc)
    noise, at = take(fbuf, at, nc)
    hi, at = take(fbuf, at, nc)
    lo, at = take(fbuf, at, nc)
    last, at = take(fbuf, at, 2 * nc)
    params, at = take(fbuf, at, 7 * nc)
    x, at = take(fbuf, at, np.int64(N_STATE))
    p, at = take(fbuf, at, N_STATE * N_STATE)
    scale, at = take(fbuf, at, np.int64(N_STATE))
    wm, at = take(fbuf, at, np.int64(N_SIGMA))
    wc, at = take(fbuf, at, np.int64(N_SIGMA))
    consts, at = take(fbuf, at, np.int64(5))
    ring_nis, at = take(fbuf, at, w1)
    ring_dof, at = take(fbuf, at, w1)
    bound, at = take(fbuf, at, nb)
    it = np.int64(_HEAD)
    whole, it = take(ibuf, it, nc)
    clipped, it = take(ibuf, it, nc)
    ring_ok, it = take(ibuf, it, w1)
    count, it = take(ibuf, it, np.int64(1))
    return StepState(offset, noise, hi, lo, last.reshape((2, nc)), params.reshape((7, nc)), x,
                     p.reshape((N_STATE, N_STATE)), scale, wm, wc, consts, ring_nis, ring_dof, bound, whole,
                     clipped, ring_ok, count), at


@njit(cache=True)
def views(fbuf: np.ndarray, ibuf: np.ndarray) -> StepState:
    """:data:`StepState`: the named parts of the buffers of :func:`new_state`."""
    return state_views(fbuf, ibuf)[0]


@njit(cache=True, error_model="numpy")
def cv_predict(dt: float, q_accel: float, q_dipole: float, scale: np.ndarray, x: np.ndarray, p: np.ndarray,
               xo: np.ndarray, po: np.ndarray, tmp: np.ndarray) -> None:
    """The running filter's predict over ``dt`` in scaled states (``x /
    scale`` before and after): ``xo = F x``, ``po = F P F^T + Q`` (12,),
    (12, 12), with ``tmp`` (12, 12) scratch.

    :func:`magfilter.models.dynamics_kernel` followed by
    :func:`magfilter.estimators.kalman._predict` (and its flags), without
    forming F and Q or scanning F for its zeros: F is the identity plus a
    step from each position (and dipole) to its rate, two entries a row at
    most, and Q has three entries per pair in its lower triangle; each
    entry is the same products added to Q's entry in the same order.  The
    covariance is theirs to the bit; the mean's two-term sums may round
    differently (the compiler fuses a multiply-add in one and not the
    other): one unit in the last place, on a few components in a hundred
    random steps."""
    d2, d3 = dt * dt / 2.0, dt * dt * dt / 3.0
    for i in range(12):
        fii = scale[i] / scale[i]
        pair = i < 3 or 6 <= i < 9
        fib = dt * scale[i + 3] / scale[i] if pair else 0.0
        s = fii * x[i]
        if fib != 0.0:
            s += fib * x[i + 3]
        xo[i] = s
        for j in range(12):
            tmp[i, j] = fii * p[i, j]
        if fib != 0.0:
            for j in range(12):
                tmp[i, j] += fib * p[i + 3, j]
    for j in range(12):
        fjj = scale[j] / scale[j]
        pair = j < 3 or 6 <= j < 9
        fjb = dt * scale[j + 3] / scale[j] if pair else 0.0
        for i in range(j, 12):                   # Q's lower triangle, column j
            po[i, j] = 0.0
        qq = q_accel if j < 6 else q_dipole
        if pair:
            po[j, j] = qq * d3 / (scale[j] * scale[j])
            po[j + 3, j] = qq * d2 / (scale[j] * scale[j + 3])
        else:
            po[j, j] = qq * dt / (scale[j] * scale[j])
        for i in range(j, 12):
            po[i, j] += tmp[i, j] * fjj
        if fjb != 0.0:
            for i in range(j, 12):
                po[i, j] += tmp[i, j + 3] * fjb
    for j in range(12):
        for i in range(j + 1, 12):
            po[j, i] = po[i, j]


@njit(cache=True)
def whiten_one(v: np.ndarray, offset: np.ndarray, noise: np.ndarray, whole: np.ndarray, hi: np.ndarray,
               lo: np.ndarray, last: np.ndarray, clipped: np.ndarray, z: np.ndarray, mask: np.ndarray) -> None:
    """One sample of :meth:`~magfilter.measurement.Observations.whiten`:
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
