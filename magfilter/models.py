"""Process and measurement models shared by the filters and the factor graph.

Process model: on each axis, position and velocity follow continuous white-
noise acceleration of spectral density ``q_accel`` (m^2/s^3), and moment and
dipole rate follow white-noise second derivative of density ``q_dipole``
(A^2 m^4/s^3).  Exactly discretised over a step ``dt``:

    F = [[1, dt], [0, 1]],    Q = q [[dt^3/3, dt^2/2], [dt^2/2, dt]]

per pair ``(p_i, v_i)`` and ``(m_i, mdot_i)``, so a non-uniform time axis is
handled step by step.

Measurement model: all coil voltages, ``z_c = V_c(x) + offset_c + noise``,
:func:`magfilter.physics.coil_voltages`, white noise of std ``sigma_c``.
"""

from __future__ import annotations

import numpy as np

POS, VEL, MOM, RATE = slice(0, 3), slice(3, 6), slice(6, 9), slice(9, 12)


def transition(dt: float) -> np.ndarray:
    """(12, 12) state transition over ``dt`` seconds."""
    f = np.eye(12)
    f[POS, VEL] = dt * np.eye(3)
    f[MOM, RATE] = dt * np.eye(3)
    return f


def process_noise(dt: float, q_accel: float, q_dipole: float) -> np.ndarray:
    """(12, 12) exactly discretised process noise over ``dt`` seconds."""
    q = np.zeros((12, 12))
    blk = np.array([[dt ** 3 / 3.0, dt ** 2 / 2.0], [dt ** 2 / 2.0, dt]])
    for i in range(3):
        for qq, (a, b) in ((q_accel, (i, 3 + i)), (q_dipole, (6 + i, 9 + i))):
            idx = np.array([a, b])
            q[np.ix_(idx, idx)] = qq * blk
    return q


def transitions(times: np.ndarray, q_accel: float, q_dipole: float) -> tuple[np.ndarray, np.ndarray]:
    """Per-step F and Q for a time axis: (N-1, 12, 12) each, step k -> k+1."""
    dts = np.diff(np.asarray(times, float))
    return (np.stack([transition(d) for d in dts]) if dts.size else np.zeros((0, 12, 12)),
            np.stack([process_noise(d, q_accel, q_dipole) for d in dts]) if dts.size else np.zeros((0, 12, 12)))


def state_scale(x: np.ndarray) -> np.ndarray:
    """(12,) scale of each state component, for conditioning: 0.1 m, the
    speed, the moment magnitude and ``|m| * 1000 / s`` (a turn in ~6 ms)."""
    x = np.asarray(x, float)
    speed = max(float(np.linalg.norm(x[VEL])), 10.0)
    mom = max(float(np.linalg.norm(x[MOM])), 1e-6)
    return np.r_[[0.1] * 3, [speed] * 3, [mom] * 3, [mom * 1e3] * 3]
