"""The physics of magfilter: every equation of the forward model is in this file.

A point dipole at position ``p`` with moment ``m`` produces, at a point ``r``
with ``d = r - p`` and ``r = |d|``, the field (CONTRACT.md)

    B(d) = K (3 d (m.d) / r^5 - m / r^3),     K = mu0 / 4 pi = 1e-7 T m / A.

Its gradient with respect to ``d`` is the symmetric, trace-free matrix

    G_ij = K [3 (d_ij (m.d) + d_i m_j + m_i d_j) / r^5 - 15 d_i d_j (m.d) / r^7].

A coil at ``c`` with unit normal ``a`` and sensitivity ``s = gain turns area``
reads ``V = -s d/dt (a.B)``.  With ``d = c - p`` the time derivative follows
from the 12-state ``(p, v, m, mdot)`` alone:

    d/dt (a.B) = -a.G v + a.B(mdot)  =  K (-T1 + T2),
    T1 = 3 ((a.v)(m.d) + (a.d)(m.v) + (a.m)(v.d)) / r^5 - 15 (a.d)(v.d)(m.d) / r^7,
    T2 = 3 (a.d)(mdot.d) / r^5 - (a.mdot) / r^3,

so ``V = s K (T1 - T2)``.  The Jacobian of ``V`` with respect to the state is
written out in :func:`voltage_jacobian`.

Two implementations are given: vectorised numpy functions (the readable
reference, any number of states and coils), and compiled numba kernels with
the same maths for the estimators' hot paths (25 sigma points x 30 coils).
``benchmarks/physics_speed.py`` measures both.
"""

from __future__ import annotations

import numpy as np
from numba import njit

K_MU0 = 1e-7
"""mu0 / (4 pi) in T m / A, exactly as CONTRACT.md fixes it."""


def _split(state: np.ndarray) -> tuple[np.ndarray, ...]:
    s = np.asarray(state, dtype=float)
    return s[..., 0:3], s[..., 3:6], s[..., 6:9], s[..., 9:12]


def dipole_field(points: np.ndarray, position: np.ndarray, moment: np.ndarray) -> np.ndarray:
    """Field of point dipoles at observation points.

    Parameters
    ----------
    points : (C, 3) array, m
        Observation points.
    position : (N, 3) array, m
        Dipole positions.
    moment : (N, 3) array, A m^2
        Dipole moments.

    Returns
    -------
    (N, C, 3) array, T
    """
    d = np.asarray(points, float)[None] - np.asarray(position, float)[:, None]
    m = np.asarray(moment, float)[:, None]
    r2 = np.sum(d * d, -1, keepdims=True)
    r = np.sqrt(r2)
    md = np.sum(m * d, -1, keepdims=True)
    return K_MU0 * (3.0 * d * md / (r2 * r2 * r) - m / (r2 * r))


def field_gradient(points: np.ndarray, position: np.ndarray, moment: np.ndarray) -> np.ndarray:
    """Gradient ``dB_i / dr_j`` of the dipole field at the observation points.

    Parameters
    ----------
    points : (C, 3) array, m
    position : (N, 3) array, m
    moment : (N, 3) array, A m^2

    Returns
    -------
    (N, C, 3, 3) array, T / m
        Symmetric and trace-free in its last two axes.
    """
    d = np.asarray(points, float)[None] - np.asarray(position, float)[:, None]
    m = np.asarray(moment, float)[:, None]
    r2 = np.sum(d * d, -1)[..., None, None]
    r5 = r2 * r2 * np.sqrt(r2)
    md = np.sum(m * d, -1)[..., None, None]
    eye = np.eye(3)
    outer_dm = d[..., :, None] * m[..., None, :]
    outer_dd = d[..., :, None] * d[..., None, :]
    return K_MU0 * (3.0 * (eye * md + outer_dm + np.swapaxes(outer_dm, -1, -2)) / r5
                    - 15.0 * outer_dd * md / (r5 * r2))


def field_rate(state: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Time derivative of the field at fixed points, from the 12-state.

    ``dB/dt = -G v + B(mdot)``: the dipole's motion and its rotation.

    Parameters
    ----------
    state : (N, 12) array
        CONTRACT.md state rows ``(p, v, m, mdot)``.
    points : (C, 3) array, m

    Returns
    -------
    (N, C, 3) array, T / s
    """
    p, v, m, md = _split(np.atleast_2d(state))
    g = field_gradient(points, p, m)
    return -np.einsum("ncij,nj->nci", g, v) + dipole_field(points, p, md)


def coil_voltages(state: np.ndarray, position: np.ndarray, axis: np.ndarray,
                  sensitivity: np.ndarray) -> np.ndarray:
    """Coil voltages ``V_c = -s_c a_c . dB/dt(c)``.

    Parameters
    ----------
    state : (N, 12) array
    position : (C, 3) array, m
        Coil centres.
    axis : (C, 3) array
        Unit coil normals.
    sensitivity : (C,) array, m^2
        ``gain * turns * area`` of each coil.

    Returns
    -------
    (N, C) array, V
    """
    rate = field_rate(state, position)
    return -np.asarray(sensitivity, float) * np.sum(rate * np.asarray(axis, float), -1)


def coil_flux_density(position_dipole: np.ndarray, moment: np.ndarray, position: np.ndarray,
                      axis: np.ndarray) -> np.ndarray:
    """Field component along each coil axis, ``a_c . B(c)`` (what integrating
    ``-V / s`` recovers).

    Parameters
    ----------
    position_dipole : (N, 3) array, m
    moment : (N, 3) array, A m^2
    position : (C, 3) array, m
    axis : (C, 3) array

    Returns
    -------
    (N, C) array, T
    """
    return np.sum(dipole_field(position, position_dipole, moment) * np.asarray(axis, float), -1)


def flux_density_jacobian(position_dipole: np.ndarray, moment: np.ndarray, position: np.ndarray,
                          axis: np.ndarray) -> np.ndarray:
    """Jacobian of :func:`coil_flux_density` with respect to ``(p, m)``.

    ``d(a.B)/dp = -G a`` (G symmetric) and ``d(a.B)/dm = B(a)`` (reciprocity).

    Returns
    -------
    (N, C, 6) array, columns ``(px, py, pz, mx, my, mz)``, T / m and T / (A m^2)
    """
    a = np.asarray(axis, float)
    g = field_gradient(position, position_dipole, moment)
    # reciprocity: a.B(m; d) = m.B(a; d), the field of a unit dipole along a
    d = np.asarray(position, float)[None] - np.asarray(position_dipole, float)[:, None]
    r2 = np.sum(d * d, -1, keepdims=True)
    r = np.sqrt(r2)
    ad = np.sum(a[None] * d, -1, keepdims=True)
    dm = K_MU0 * (3.0 * d * ad / (r2 * r2 * r) - a[None] / (r2 * r))
    return np.concatenate([-np.einsum("ncij,cj->nci", g, a), dm], axis=-1)


def voltage_jacobian(state: np.ndarray, position: np.ndarray, axis: np.ndarray,
                     sensitivity: np.ndarray) -> np.ndarray:
    """Analytic Jacobian of :func:`coil_voltages` with respect to the 12-state.

    With ``V = s K (T1 - T2)`` (module docstring) and ``d = c - p``:

    - ``dV/dp = -s K (dT1/dd - dT2/dd)``,
    - ``dV/dv = s K (3 ((m.d) a + (a.d) m + (a.m) d) / r^5 - 15 (a.d)(m.d) d / r^7)``,
    - ``dV/dm = s K (3 ((a.v) d + (a.d) v + (v.d) a) / r^5 - 15 (a.d)(v.d) d / r^7)``,
    - ``dV/dmdot = -s K (3 (a.d) d / r^5 - a / r^3)``.

    Parameters
    ----------
    state : (N, 12) array
    position, axis : (C, 3) arrays
    sensitivity : (C,) array, m^2

    Returns
    -------
    (N, C, 12) array
    """
    p, v, m, mdot = (x[:, None] for x in _split(np.atleast_2d(state)))
    a = np.asarray(axis, float)[None]
    d = np.asarray(position, float)[None] - p
    r2 = np.sum(d * d, -1, keepdims=True)
    r = np.sqrt(r2)
    r3 = r2 * r
    r5 = r3 * r2
    r7 = r5 * r2
    r9 = r7 * r2
    dot = lambda x, y: np.sum(x * y, -1, keepdims=True)  # noqa: E731
    al, be, ga, de = dot(a, d), dot(m, d), dot(v, d), dot(mdot, d)
    av, am, mv, amd = dot(a, v), dot(a, m), dot(m, v), dot(a, mdot)
    s3 = av * be + al * mv + am * ga
    dt1 = (3.0 * (av * m + mv * a + am * v) / r5 - 15.0 * s3 * d / r7
           - 15.0 * (ga * be * a + al * be * v + al * ga * m) / r7 + 105.0 * al * ga * be * d / r9)
    dt2 = 3.0 * (de * a + al * mdot) / r5 - 15.0 * al * de * d / r7 + 3.0 * amd * d / r5
    jv = 3.0 * (be * a + al * m + am * d) / r5 - 15.0 * al * be * d / r7
    jm = 3.0 * (av * d + al * v + ga * a) / r5 - 15.0 * al * ga * d / r7
    jmd = -(3.0 * al * d / r5 - a / r3)
    s = (K_MU0 * np.asarray(sensitivity, float))[None, :, None]
    return s * np.concatenate([-(dt1 - dt2), jv, jm, jmd], axis=-1)


# --------------------------------------------------------------------------
# Compiled kernels: the same equations, one loop, no temporaries.


_JIT = dict(cache=True, fastmath=True, error_model="numpy")
"""Kernels may reassociate sums (fastmath) and never check for division by
zero (error_model numpy): this lets LLVM vectorise the loop over coils."""


@njit(**_JIT)
def voltages_kernel(states: np.ndarray, position_t: np.ndarray, axis_t: np.ndarray,
                    sensitivity: np.ndarray, out: np.ndarray) -> None:
    """Compiled :func:`coil_voltages`.

    Parameters
    ----------
    states : (N, 12) array
    position_t, axis_t : (3, C) C-contiguous arrays
        Coil centres and axes, transposed (one row per component) so that
        the loop over coils runs over contiguous memory.
    sensitivity : (C,) array
    out : (N, C) array
        Receives the voltages, V.
    """
    n = states.shape[0]
    c = position_t.shape[1]
    for i in range(n):
        px, py, pz = states[i, 0], states[i, 1], states[i, 2]
        vx, vy, vz = states[i, 3], states[i, 4], states[i, 5]
        mx, my, mz = states[i, 6], states[i, 7], states[i, 8]
        nx, ny, nz = states[i, 9], states[i, 10], states[i, 11]
        mv = mx * vx + my * vy + mz * vz
        for k in range(c):
            dx = position_t[0, k] - px
            dy = position_t[1, k] - py
            dz = position_t[2, k] - pz
            ax, ay, az = axis_t[0, k], axis_t[1, k], axis_t[2, k]
            r2 = dx * dx + dy * dy + dz * dz
            ir2 = 1.0 / r2
            ir3 = ir2 / np.sqrt(r2)
            ir5 = ir3 * ir2
            al = ax * dx + ay * dy + az * dz
            be = mx * dx + my * dy + mz * dz
            ga = vx * dx + vy * dy + vz * dz
            de = nx * dx + ny * dy + nz * dz
            av = ax * vx + ay * vy + az * vz
            am = ax * mx + ay * my + az * mz
            amd = ax * nx + ay * ny + az * nz
            t1 = 3.0 * (av * be + al * mv + am * ga) * ir5 - 15.0 * al * ga * be * ir5 * ir2
            t2 = 3.0 * al * de * ir5 - amd * ir3
            out[i, k] = K_MU0 * sensitivity[k] * (t1 - t2)


@njit(**_JIT)
def jacobian_kernel(states: np.ndarray, position_t: np.ndarray, axis_t: np.ndarray,
                    sensitivity: np.ndarray, out: np.ndarray) -> None:
    """Compiled :func:`voltage_jacobian`: writes the (N, C, 12) Jacobian into
    ``out``; arguments as :func:`voltages_kernel`."""
    n = states.shape[0]
    c = position_t.shape[1]
    d = np.empty(3)
    a = np.empty(3)
    for i in range(n):
        p = states[i, 0:3]
        v = states[i, 3:6]
        m = states[i, 6:9]
        md = states[i, 9:12]
        for k in range(c):
            for j in range(3):
                d[j] = position_t[j, k] - p[j]
                a[j] = axis_t[j, k]
            r2 = d[0] * d[0] + d[1] * d[1] + d[2] * d[2]
            ir2 = 1.0 / r2
            ir3 = ir2 / np.sqrt(r2)
            ir5 = ir3 * ir2
            ir7 = ir5 * ir2
            ir9 = ir7 * ir2
            al = a[0] * d[0] + a[1] * d[1] + a[2] * d[2]
            be = m[0] * d[0] + m[1] * d[1] + m[2] * d[2]
            ga = v[0] * d[0] + v[1] * d[1] + v[2] * d[2]
            de = md[0] * d[0] + md[1] * d[1] + md[2] * d[2]
            av = a[0] * v[0] + a[1] * v[1] + a[2] * v[2]
            am = a[0] * m[0] + a[1] * m[1] + a[2] * m[2]
            mv = m[0] * v[0] + m[1] * v[1] + m[2] * v[2]
            amd = a[0] * md[0] + a[1] * md[1] + a[2] * md[2]
            s3 = av * be + al * mv + am * ga
            s = K_MU0 * sensitivity[k]
            for j in range(3):
                dt1 = (3.0 * (av * m[j] + mv * a[j] + am * v[j]) * ir5 - 15.0 * s3 * d[j] * ir7
                       - 15.0 * (ga * be * a[j] + al * be * v[j] + al * ga * m[j]) * ir7
                       + 105.0 * al * ga * be * d[j] * ir9)
                dt2 = 3.0 * (de * a[j] + al * md[j]) * ir5 - 15.0 * al * de * d[j] * ir7 + 3.0 * amd * d[j] * ir5
                out[i, k, j] = -s * (dt1 - dt2)
                out[i, k, 3 + j] = s * (3.0 * (be * a[j] + al * m[j] + am * d[j]) * ir5 - 15.0 * al * be * d[j] * ir7)
                out[i, k, 6 + j] = s * (3.0 * (av * d[j] + al * v[j] + ga * a[j]) * ir5 - 15.0 * al * ga * d[j] * ir7)
                out[i, k, 9 + j] = -s * (3.0 * al * d[j] * ir5 - a[j] * ir3)


@njit(**_JIT)
def dipole_measurement(state: np.ndarray, params: np.ndarray, h: np.ndarray, jac: np.ndarray) -> None:
    """Voltages and their Jacobian for one state, in one pass over the coils:
    the filters' measurement function (the same maths as
    :func:`voltages_kernel` and :func:`jacobian_kernel`).

    Parameters
    ----------
    state : (12,) array
    params : (7, C) C-contiguous array
        Rows: coil centre x, y, z, axis x, y, z, sensitivity (what
        :func:`measurement_params` packs).  Other source models take the
        same call with their own rows.
    h : (C,) array
        Receives the voltages, V.
    jac : (C, 12) array
        Receives ``dV_c / dx_j``.
    """
    c = params.shape[1]
    px, py, pz = state[0], state[1], state[2]
    v = state[3:6]
    m = state[6:9]
    md = state[9:12]
    mv = m[0] * v[0] + m[1] * v[1] + m[2] * v[2]
    for k in range(c):
        d0, d1, d2 = params[0, k] - px, params[1, k] - py, params[2, k] - pz
        a0, a1, a2 = params[3, k], params[4, k], params[5, k]
        r2 = d0 * d0 + d1 * d1 + d2 * d2
        ir2 = 1.0 / r2
        ir3 = ir2 / np.sqrt(r2)
        ir5 = ir3 * ir2
        ir7 = ir5 * ir2
        ir9 = ir7 * ir2
        al = a0 * d0 + a1 * d1 + a2 * d2
        be = m[0] * d0 + m[1] * d1 + m[2] * d2
        ga = v[0] * d0 + v[1] * d1 + v[2] * d2
        de = md[0] * d0 + md[1] * d1 + md[2] * d2
        av = a0 * v[0] + a1 * v[1] + a2 * v[2]
        am = a0 * m[0] + a1 * m[1] + a2 * m[2]
        amd = a0 * md[0] + a1 * md[1] + a2 * md[2]
        s3 = av * be + al * mv + am * ga
        s = K_MU0 * params[6, k]
        h[k] = s * (3.0 * s3 * ir5 - 15.0 * al * ga * be * ir7 - 3.0 * al * de * ir5 + amd * ir3)
        for j in range(3):
            dj = d0 if j == 0 else (d1 if j == 1 else d2)
            aj = a0 if j == 0 else (a1 if j == 1 else a2)
            dt1 = (3.0 * (av * m[j] + mv * aj + am * v[j]) * ir5 - 15.0 * s3 * dj * ir7
                   - 15.0 * (ga * be * aj + al * be * v[j] + al * ga * m[j]) * ir7
                   + 105.0 * al * ga * be * dj * ir9)
            dt2 = 3.0 * (de * aj + al * md[j]) * ir5 - 15.0 * al * de * dj * ir7 + 3.0 * amd * dj * ir5
            jac[k, j] = -s * (dt1 - dt2)
            jac[k, 3 + j] = s * (3.0 * (be * aj + al * m[j] + am * dj) * ir5 - 15.0 * al * be * dj * ir7)
            jac[k, 6 + j] = s * (3.0 * (av * dj + al * v[j] + ga * aj) * ir5 - 15.0 * al * ga * dj * ir7)
            jac[k, 9 + j] = -s * (3.0 * al * dj * ir5 - aj * ir3)


def measurement_params(position: np.ndarray, axis: np.ndarray, sensitivity: np.ndarray) -> np.ndarray:
    """(7, C) coil parameters of :func:`dipole_measurement`."""
    return np.ascontiguousarray(np.vstack([np.asarray(position, float).T, np.asarray(axis, float).T,
                                           np.asarray(sensitivity, float)[None]]))


def voltages_fast(states: np.ndarray, position: np.ndarray, axis: np.ndarray,
                  sensitivity: np.ndarray) -> np.ndarray:
    """Compiled coil voltages, (N, 12) states -> (N, C) volts."""
    states = np.ascontiguousarray(np.atleast_2d(states), dtype=float)
    out = np.empty((states.shape[0], position.shape[0]))
    voltages_kernel(states, np.ascontiguousarray(np.asarray(position, float).T),
                    np.ascontiguousarray(np.asarray(axis, float).T), np.asarray(sensitivity, float), out)
    return out


def jacobian_fast(states: np.ndarray, position: np.ndarray, axis: np.ndarray,
                  sensitivity: np.ndarray) -> np.ndarray:
    """Compiled voltage Jacobian, (N, 12) states -> (N, C, 12)."""
    states = np.ascontiguousarray(np.atleast_2d(states), dtype=float)
    out = np.empty((states.shape[0], position.shape[0], 12))
    jacobian_kernel(states, np.ascontiguousarray(np.asarray(position, float).T),
                    np.ascontiguousarray(np.asarray(axis, float).T), np.asarray(sensitivity, float), out)
    return out


@njit(**_JIT)
def flux_kernel(position_dipole: np.ndarray, moment: np.ndarray, position: np.ndarray,
                axis: np.ndarray, out: np.ndarray) -> None:
    """Compiled :func:`coil_flux_density` for one dipole: writes (C,) teslas into ``out``."""
    for k in range(position.shape[0]):
        dx = position[k, 0] - position_dipole[0]
        dy = position[k, 1] - position_dipole[1]
        dz = position[k, 2] - position_dipole[2]
        r2 = dx * dx + dy * dy + dz * dz
        ir3 = 1.0 / (r2 * np.sqrt(r2))
        md = moment[0] * dx + moment[1] * dy + moment[2] * dz
        ad = axis[k, 0] * dx + axis[k, 1] * dy + axis[k, 2] * dz
        am = axis[k, 0] * moment[0] + axis[k, 1] * moment[1] + axis[k, 2] * moment[2]
        out[k] = K_MU0 * (3.0 * ad * md / r2 - am) * ir3
