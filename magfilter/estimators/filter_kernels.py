"""The compiled filter's shared low-level pieces: the measurement models (:data:`DIPOLE` ... and
:data:`Source`), the measurement and its Jacobian (:func:`measure`), the Cholesky and triangular-solve
kernels, the iterated update's tolerances, and the record a filter pass leaves (:class:`FilterRun`).

Used by the causal filter (:mod:`magfilter.estimators.ukf`) and the offsets-as-states filter
(:mod:`magfilter.estimators.offset_states`); it imports neither.
"""

from __future__ import annotations

import math
from collections import namedtuple
from dataclasses import dataclass, field

import numpy as np
from numba import njit

from .. import kernel_cache
from ..physics import SOURCE_DIPOLE, Measurement, dipole_measurement, measurement_params, source_kernel, voltages_kernel

DIPOLE, LINEAR, SOURCE, DISC_DIPOLE = 0, 1, 2, 3
"""Measurement models of :func:`measure`: the point dipole of
:func:`magfilter.physics.dipole_measurement` over point coils (the fast
path), ``h = A x`` (``params = A^T``, (12, C)), the linear model the tests
hold the iterated update to the Kalman filter with, and any source model of
:func:`magfilter.physics.source_kernel` (multipole, cylinder, disc coils),
described by a :data:`Source`; ``DISC_DIPOLE``, the point dipole over disc
coils, evaluates the real dipole kernel at every quadrature point (``params``
the (7, C Q) parameters of those points, weight times sensitivity) and sums
each coil's points (the same mean as :func:`magfilter.physics.source_kernel`,
without its complex step)."""

Source = namedtuple("Source", "code params points weights axis sensitivity jp hq jq")
"""The arguments of :func:`magfilter.physics.source_kernel` for the
``SOURCE`` model (whitened sensitivities), ``jp`` (1, C, P) scratch for
its shape Jacobian, and ``hq`` (C Q,), ``jq`` (C Q, 12) scratch of the
``DISC_DIPOLE`` model (:func:`kernel_source`)."""

NO_SOURCE = Source(0, np.zeros((1, 0)), np.zeros((0, 1, 3)), np.zeros((0, 1)), np.zeros((0, 3)), np.zeros(0),
                   np.zeros((1, 0, 0)), np.zeros(0), np.zeros((0, 12)))
"""The :data:`Source` the ``DIPOLE`` and ``LINEAR`` models pass (unused)."""


def kernel_source(me: Measurement, noise: np.ndarray) -> tuple[int, np.ndarray, Source]:
    """A :class:`~magfilter.physics.Measurement` (volts) as the kernel's
    ``(model, params, Source)`` of whitened voltages (sensitivity / channel
    noise): ``DISC_DIPOLE`` for the point dipole, else ``SOURCE``."""
    c, nq = me.points.shape[:2]
    sens = np.ascontiguousarray(me.sensitivity / noise)
    src = Source(int(me.code), np.ascontiguousarray(me.params), me.points, np.ascontiguousarray(me.weights),
                 me.axis, sens, np.zeros((1, c, me.params.shape[1])), np.zeros(c * nq), np.zeros((c * nq, 12)))
    if me.code != SOURCE_DIPOLE:
        return SOURCE, np.zeros((1, 0)), src
    params = measurement_params(me.points.reshape(-1, 3), np.repeat(me.axis, nq, axis=0),
                                (sens[:, None] * me.weights).ravel())
    return DISC_DIPOLE, params, src


JIT = dict(cache=True, fastmath=False, error_model="numpy")   # no fastmath: :data:`magfilter.physics._JIT`

ITERATE_INFO = 12.0
"""The update iterates only where the data bring at least the prior's
information (``trace(M) - 12``, with ``M = I + A^T A`` the posterior
information in prior-whitened coordinates, at least 12): then the posterior
is tighter than the prior and its mode may lie far, in posterior deviations,
from the prior mean the EKF linearises at.  With weaker data (a projectile
leaving the array at 1 % noise) the prior's linearisation is accurate to
within the posterior spread, and iterating only finds far modes where a
stalled state explains the noise and linearises a confident covariance
(measured on the tumbling shot: the iterated filter's error grew to 3 m with
a 7 mm sigma)."""

LEVERAGE_TOL = 1e-6
"""The conditional gate (:func:`_outlier_gate`) tests a channel only where
the sample's other channels predict it: ``1 - leverage`` at least this."""

STEP_TOL = 1e-4
"""The iterated update stops once a Gauss-Newton step is below this squared
length in posterior standard deviations (0.01 of one): further steps move
the estimate by far less than its uncertainty."""


@njit(cache=True)
def cholesky(a: np.ndarray, out: np.ndarray) -> bool:
    """Lower Cholesky factor of a symmetric matrix into ``out``; False if not PD."""
    n = a.shape[0]
    for j in range(n):
        s = a[j, j]
        for k in range(j):
            s -= out[j, k] * out[j, k]
        if not s > 0.0:
            return False
        d = math.sqrt(s)
        out[j, j] = d
        for i in range(j + 1, n):
            s = a[i, j]
            for k in range(j):
                s -= out[i, k] * out[j, k]
            out[i, j] = s / d
        for i in range(j):
            out[i, j] = 0.0
    return True


@njit(cache=True)
def chol_repair(p: np.ndarray, out: np.ndarray) -> int:
    """Cholesky with growing diagonal jitter; returns the number of repairs."""
    n = p.shape[0]
    if cholesky(p, out):
        return 0
    scale = 0.0
    for i in range(n):
        scale = max(scale, abs(p[i, i]))
    jit = 1e-12 * max(scale, 1e-300)
    tries = 0
    q = p.copy()
    while tries < 40:
        tries += 1
        for i in range(n):
            q[i, i] = p[i, i] + jit
        if cholesky(q, out):
            for i in range(n):
                p[i, i] = q[i, i]
            return tries
        jit *= 10.0
    return tries


@njit(**JIT)
def measure(model: int, state: np.ndarray, scale: np.ndarray, params: np.ndarray, src: Source,
            si: np.ndarray, h: np.ndarray, jac: np.ndarray) -> None:
    """Measurement and its Jacobian at a scaled state: ``h(state * scale)``
    into ``h`` (C,) and ``dh/dstate`` into ``jac`` (C, 12); ``si`` (12,) is
    scratch.  The one place a source model plugs into the iterated update."""
    for j in range(12):
        si[j] = state[j] * scale[j]
    if model == DIPOLE:
        dipole_measurement(si, params, h, jac)
    elif model == SOURCE:
        nc = h.shape[0]
        source_kernel(si.reshape((1, 12)), src.points, src.weights, src.axis, src.sensitivity, src.code,
                      src.params, np.bool_(True), h.reshape((1, nc)), jac.reshape((1, nc, 12)), src.jp)
    elif model == DISC_DIPOLE:
        nq = src.points.shape[1]
        dipole_measurement(si, params, src.hq, src.jq)
        for c in range(h.shape[0]):
            s = 0.0
            for j in range(12):
                jac[c, j] = 0.0
            for q in range(c * nq, (c + 1) * nq):
                s += src.hq[q]
                for j in range(12):
                    jac[c, j] += src.jq[q, j]
            h[c] = s
    else:
        for c in range(params.shape[1]):
            s = 0.0
            for j in range(12):
                jac[c, j] = params[j, c]
                s += params[j, c] * si[j]
            h[c] = s
    for c in range(h.shape[0]):
        for j in range(12):
            jac[c, j] *= scale[j]


@njit(**JIT)
def measure_states(model: int, states: np.ndarray, params: np.ndarray, src: Source, out: np.ndarray) -> None:
    """Measurement of many (SI) states, (N, 12) -> (N, C): the UKF's sigma points."""
    if model == DIPOLE:
        voltages_kernel(states, params[0:3], params[3:6], params[6], out)
    elif model == SOURCE:
        source_kernel(states, src.points, src.weights, src.axis, src.sensitivity, src.code, src.params, np.bool_(False),
                      out, src.jp, src.jp)
    elif model == DISC_DIPOLE:
        nq = src.points.shape[1]
        vq = np.empty((states.shape[0], params.shape[1]))
        voltages_kernel(states, params[0:3], params[3:6], params[6], vq)
        for i in range(states.shape[0]):
            for c in range(out.shape[1]):
                s = 0.0
                for q in range(c * nq, (c + 1) * nq):
                    s += vq[i, q]
                out[i, c] = s
    else:
        for i in range(states.shape[0]):
            for c in range(params.shape[1]):
                s = 0.0
                for j in range(12):
                    s += params[j, c] * states[i, j]
                out[i, c] = s


@njit(**JIT)
def forward(lo: np.ndarray, b: np.ndarray, out: np.ndarray) -> None:
    """Solve ``lo out = b`` (lower triangular, b a vector)."""
    n = b.shape[0]
    for i in range(n):
        s = b[i]
        for k in range(i):
            s -= lo[i, k] * out[k]
        out[i] = s / lo[i, i]


@njit(**JIT)
def forward_rows(um: np.ndarray, out: np.ndarray, cols: int) -> None:
    """Solve ``um W = out`` in place for the first ``cols`` columns of
    ``out`` (``um`` lower triangular, n x n), row by row for all columns at
    once: each entry the same sums, in the same order, as :func:`forward`
    column by column, over contiguous memory."""
    n = um.shape[0]
    for i in range(n):
        for k in range(i):
            f = um[i, k]
            for q in range(cols):
                out[i, q] -= f * out[k, q]
        d = um[i, i]
        for q in range(cols):
            out[i, q] /= d


# --------------------------------------------------------------------------


@dataclass
class FilterRun:
    """Everything a filter pass leaves behind (SI units, all samples).

    Samples before ``k0`` are not processed (``processed`` False).
    ``iterations`` counts the measurement evaluations of each iterated update.
    ``lead`` is ``(first, x, p, gains)``: the batch start's smoothed trajectory over
    its window ``first .. k0 - 1`` (each estimate conditioned on the samples up
    to ``k0 - 1``) and its last pass's RTS gains (:func:`window_gains`, or
    None), when the run started from it (:func:`fixed_lag_smooth` publishes
    those within the lag of ``k0 - 1``, given the data up to their lag by
    :func:`lead_fixed_lag` where the gains are at hand).  ``consider`` is
    ``(S, sigma)`` on a Gauss-Newton pass of :func:`trajectory_smooth` with
    shot-wide unknowns: their response ``S`` ((N - k0, 12, r), from ``k0``)
    and posterior covariance, which the smoothed covariance adds to the
    RTS recursion's (``P + S sigma S^T``; the joint posterior,
    :class:`magfilter.mechanics.Chain`, needs them apart).
    ``start_sensitivity`` (12, C): the batch start's sensitivity to the
    offsets it was fitted about, taken as exact (whitened by the channels'
    noise without the offsets' std; :func:`~.trajectory.consider_start`),
    where the run started from it and publishes the consider term
    (``filter_shot(..., consider=True)``: fixedlag, the whole-record ukf
    path; not rts, the graph).
    """

    x: np.ndarray
    p: np.ndarray
    x_prior: np.ndarray
    p_prior: np.ndarray
    nis: np.ndarray
    n_used: np.ndarray
    loglik: np.ndarray
    rejected: np.ndarray
    processed: np.ndarray
    k0: int
    repairs: int = 0
    info: dict = field(default_factory=dict)
    iterations: np.ndarray | None = None
    source: Measurement | None = None
    lead: tuple | None = None
    consider: tuple | None = None
    start_sensitivity: np.ndarray | None = None


kernel_cache.refresh(__name__)   # numba keys this module's cache on its own source only: drop it where its callees changed
