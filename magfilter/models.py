"""Process and measurement models shared by the filters and the factor graph.

Process model: on each axis, position and velocity follow continuous white-
noise acceleration of spectral density ``q_accel`` (m^2/s^3), and moment and
dipole rate follow white-noise second derivative of density ``q_dipole``
(A^2 m^4/s^3).  Exactly discretised over a step ``dt``:

    F = [[1, dt], [0, 1]],    Q = q [[dt^3/3, dt^2/2], [dt^2/2, dt]]

per pair ``(p_i, v_i)`` and ``(m_i, mdot_i)``, so a non-uniform time axis is
handled step by step.  These two matrices are written once, in the compiled
:func:`dynamics_kernel`; everything else (the numpy helpers below, the
filters' compiled predict step, the factor graph's motion factors, the
bounds) takes them from there.

Measurement model: all coil voltages, ``z_c = V_c(x) + offset_c + noise``,
:func:`magfilter.physics.coil_voltages`, white noise of std ``sigma_c``,
plus an optional model-error floor: the variance of channel c is
``sigma_c^2 + (model_error * |V_c(x)|)^2`` (``[model] model_error``).
"""

from __future__ import annotations

import numpy as np
from numba import njit

POS, VEL, MOM, RATE = slice(0, 3), slice(3, 6), slice(6, 9), slice(9, 12)

Q_DIPOLE_POINT_FLOOR = 1e8
"""The lowest moment process noise (A^2 m^4/s^3) a noise walk may choose for a
point dipole, shared by the factor graph's grid (``graph.Q_DIPOLE_RANGE``) and
rts's walk where a track stops inside the target (``trajectory.RTS_Q_DIPOLE_FLOOR``).
Measured on straight_yaw at 1 %: below it the evidence takes a periodic yaw
for a steadier moment than it is (benchmarks/results/graph_noise.md)."""


@njit(cache=True)
def dynamics_kernel(dt: float, q_accel: float, q_dipole: float, scale_a: np.ndarray, scale_b: np.ndarray,
                    f: np.ndarray, q: np.ndarray) -> None:
    """F and Q of one step, in scaled states: from ``a = x_k / scale_a`` to
    ``b = x_{k+1} / scale_b`` (pass ones for SI units).

    Writes ``F_ij = F^SI_ij scale_a_j / scale_b_i`` into ``f`` and
    ``Q_ij = Q^SI_ij / (scale_b_i scale_b_j)`` into ``q``, both (12, 12).
    """
    for i in range(12):
        for j in range(12):
            f[i, j] = 0.0
            q[i, j] = 0.0
        f[i, i] = scale_a[i] / scale_b[i]
    d2, d3 = dt * dt / 2.0, dt * dt * dt / 3.0
    for i in range(3):
        for a, qq in ((i, q_accel), (6 + i, q_dipole)):
            b = a + 3
            f[a, b] = dt * scale_a[b] / scale_b[a]
            q[a, a] = qq * d3 / (scale_b[a] * scale_b[a])
            q[a, b] = qq * d2 / (scale_b[a] * scale_b[b])
            q[b, a] = q[a, b]
            q[b, b] = qq * dt / (scale_b[b] * scale_b[b])


def scaled_dynamics(dt: float, q_accel: float, q_dipole: float, scale_a: np.ndarray | None = None,
                    scale_b: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(12, 12) F and Q over ``dt`` seconds (:func:`dynamics_kernel`; SI
    units when the scales are omitted)."""
    one = np.ones(12)
    sa = one if scale_a is None else np.asarray(scale_a, float)
    sb = sa if scale_b is None else np.asarray(scale_b, float)
    f, q = np.empty((12, 12)), np.empty((12, 12))
    dynamics_kernel(float(dt), float(q_accel), float(q_dipole), sa, sb, f, q)
    return f, q


def transition(dt: float) -> np.ndarray:
    """(12, 12) state transition over ``dt`` seconds."""
    return scaled_dynamics(dt, 0.0, 0.0)[0]


def process_noise(dt: float, q_accel: float, q_dipole: float) -> np.ndarray:
    """(12, 12) exactly discretised process noise over ``dt`` seconds."""
    return scaled_dynamics(dt, q_accel, q_dipole)[1]


@njit(cache=True)
def _transitions_kernel(dts: np.ndarray, q_accel: float, q_dipole: float, fs: np.ndarray, qs: np.ndarray) -> None:
    """:func:`dynamics_kernel` (SI units) of every step ``dts`` into ``fs``, ``qs`` (M, 12, 12)."""
    one = np.ones(12)
    for k in range(dts.shape[0]):
        dynamics_kernel(dts[k], q_accel, q_dipole, one, one, fs[k], qs[k])


def transitions(times: np.ndarray, q_accel: float, q_dipole: float) -> tuple[np.ndarray, np.ndarray]:
    """Per-step F and Q for a time axis: (N-1, 12, 12) each, step k -> k+1
    (one compiled loop over :func:`dynamics_kernel`)."""
    dts = np.ascontiguousarray(np.diff(np.asarray(times, float)))
    fs, qs = np.empty((dts.size, 12, 12)), np.empty((dts.size, 12, 12))
    _transitions_kernel(dts, float(q_accel), float(q_dipole), fs, qs)
    return fs, qs


def state_scale(x: np.ndarray) -> np.ndarray:
    """(12,) scale of each state component, for conditioning: 0.1 m, the
    speed, the moment magnitude and ``|m| * 1000 / s`` (a turn in ~6 ms)."""
    x = np.asarray(x, float)
    speed = max(float(np.linalg.norm(x[VEL])), 10.0)
    mom = max(float(np.linalg.norm(x[MOM])), 1e-6)
    return np.r_[[0.1] * 3, [speed] * 3, [mom] * 3, [mom * 1e3] * 3]
