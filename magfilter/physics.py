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
``benchmarks/physics_speed.py`` measures both.  One more compiled copy,
:func:`coil_voltages_compiled`, repeats the reference operation by operation
in numpy's order for the reference's callers that evaluate many states (the
far field of a pre-trigger window), so that their results do not move.

Beyond the point dipole (the second half of this file): finite bodies (an
axial multipole with shape coefficients; exact uniformly magnetised
cylinders, alone or coaxial) and finite coils (the mean over a disc by
quadrature), all through one compiled kernel, :func:`source_kernel`
(voltages and exact Jacobians), wrapped by :class:`Measurement`.
``benchmarks/finite_magnet.py`` measures their accuracy and cost.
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


@njit(cache=True, error_model="numpy")
def _reference_voltages(states: np.ndarray, position: np.ndarray, axis: np.ndarray, sensitivity: np.ndarray,
                        out: np.ndarray) -> None:
    """:func:`coil_voltages`'s arithmetic, operation by operation in numpy's
    order (no fastmath), one state and coil at a time: (N, C) into ``out``."""
    g = np.empty((3, 3))
    for k in range(states.shape[0]):
        p0, p1, p2 = states[k, 0], states[k, 1], states[k, 2]
        v, m, w = states[k, 3:6], states[k, 6:9], states[k, 9:12]
        for c in range(position.shape[0]):
            d = (position[c, 0] - p0, position[c, 1] - p1, position[c, 2] - p2)
            r2 = d[0] * d[0] + d[1] * d[1] + d[2] * d[2]
            r5 = r2 * r2 * np.sqrt(r2)
            md = m[0] * d[0] + m[1] * d[1] + m[2] * d[2]
            for i in range(3):                   # field_gradient
                for j in range(3):
                    e = md if i == j else 0.0 * md
                    g[i, j] = K_MU0 * (3.0 * (e + d[i] * m[j] + d[j] * m[i]) / r5
                                       - 15.0 * (d[i] * d[j]) * md / (r5 * r2))
            r = np.sqrt(r2)
            wd = w[0] * d[0] + w[1] * d[1] + w[2] * d[2]
            acc = 0.0
            for i in range(3):
                gv = (g[i, 0] * v[0] + g[i, 2] * v[2]) + g[i, 1] * v[1]     # numpy's einsum order
                b = K_MU0 * (3.0 * d[i] * wd / (r2 * r2 * r) - w[i] / (r2 * r))   # dipole_field of mdot
                t = (-gv + b) * axis[c, i]
                acc = t if i == 0 else acc + t
            out[k, c] = -sensitivity[c] * acc


def coil_voltages_compiled(state: np.ndarray, position: np.ndarray, axis: np.ndarray,
                           sensitivity: np.ndarray) -> np.ndarray:
    """:func:`coil_voltages` compiled: the same operations in numpy's order,
    so equal to it to the bit where numpy's einsum sums as its X86_V2 build
    does (where it was measured), and to a few ulps on a build that fuses or sums in
    four lanes (``tests/test_physics.py`` checks it), for
    the reference's callers that evaluate many states (the far field of a
    pre-trigger window, :func:`magfilter.preprocess.far_field_offsets`).

    Parameters
    ----------
    state : (N, 12) array
    position, axis : (C, 3) arrays
    sensitivity : (C,) array

    Returns
    -------
    (N, C) array, V
    """
    st = np.ascontiguousarray(np.atleast_2d(state), dtype=float)
    pos = np.ascontiguousarray(position, dtype=float)
    out = np.empty((st.shape[0], pos.shape[0]))
    _reference_voltages(st, pos, np.ascontiguousarray(axis, dtype=float),
                        np.ascontiguousarray(np.broadcast_to(np.asarray(sensitivity, float), pos.shape[:1])), out)
    return out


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


_JIT = dict(cache=True, fastmath=False, error_model="numpy")
"""Kernels never check for division by zero (error_model numpy).  No
fastmath (in no kernel of the package): with it a kernel's machine code
depended on whether its callees were compiled in the same process or loaded
from numba's on-disk cache (inlined and re-optimised with reassociation and
contraction), so two processes sharing the cache gave different tracks for
the same file and config (the stream test's start: 1e-14 relative)."""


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


# --------------------------------------------------------------------------
# Beyond the point dipole: finite bodies and finite coils.
#
# Every source here is axisymmetric about its axis ``u = m / |m|`` through the
# state's position ``p`` and linear in ``|m|``: ``B(d) = |m| F(d, u)`` with
# ``d = x - p``.  A kernel needs the field ``B`` and its spatial gradient
# ``G = dB/dd`` (symmetric: B is curl-free outside the body) at a point; the
# flux density ``f = a.B`` then has the exact gradient with respect to the
# 12-state's ``p`` and ``m``
#
#     df/dp = -G a,
#     df/dm = ((a.B) u + X x u) / |m|,   X = B x a - d x (G a),
#
# (the second from the body's rotation: turning ``u`` by ``w`` turns the field,
# ``dB = w x B - G (w x d)``; a change of ``|m|`` scales it).  The voltage is
# ``V = -s (df/dp . v + df/dm . mdot)`` (the coil reads ``-s d/dt (a.B)``), and
# its Jacobian with respect to ``(p, m)`` is ``-s H w`` with ``H`` the Hessian
# of ``f`` and ``w = (v, mdot)``: a complex step of the exact gradient along
# ``w`` gives it to machine precision, ``H w = Im grad f(x + i h w) / h``.  So
# the kernels below are written once, in complex arithmetic, and evaluate each
# source once per point: the real part is the voltage and its (v, mdot)
# columns, the imaginary part its (p, m) columns.
#
# Models (``model`` code, ``params``):
#
# - ``SOURCE_DIPOLE`` (0): the point dipole (params ignored).
# - ``SOURCE_MULTIPOLE`` (1): the axial multipole expansion of an axisymmetric
#   body, scalar potential ``psi = sum_l M_l P_l(cos theta) / r^(l+1)`` with
#   ``B = -K grad psi``, ``M_1 = |m|`` and ``M_l = |m| c_l`` for
#   ``l = 2 .. 1 + len(params)``: the shape coefficients ``c_l`` (m^(l-1)) are
#   lengths relative to |m| (``c_2``: how far the body's magnetic centre is
#   ahead of ``p``; ``c_3``: its axial spread, ``L^2/4 - 3 D^2/16`` for a
#   uniform cylinder).  Orders up to ``MAX_ORDER``.
# - ``SOURCE_CYLINDER`` (2): coaxial, uniformly axially magnetised cylinders,
#   ``params`` rows ``(length, diameter, offset, fraction)``: each centred at
#   ``p + offset u`` and carrying ``fraction`` of ``|m|`` (one row
#   ``(L, D, 0, 1)`` is the contract's uniform body).  The exact field is the
#   closed form of Derby and Olbert (Am. J. Phys. 78, 229, 2010) in Bulirsch's
#   complete elliptic integral ``cel``; its gradient comes from the end
#   current loops (``dB/dz`` of a uniform solenoid is the difference of the
#   fields of its two end loops).

SOURCE_DIPOLE, SOURCE_MULTIPOLE, SOURCE_CYLINDER = 0, 1, 2
SOURCE_CODES = {"dipole": SOURCE_DIPOLE, "multipole": SOURCE_MULTIPOLE, "cylinder": SOURCE_CYLINDER}
MAX_ORDER = 7
"""Highest axial multipole order the kernels evaluate."""

SHAPE_ORDERS = np.array([3, 4, 5])
"""The multipole orders whose shape coefficients rts takes as shot-level
unknowns when the body's size is not given (the graph estimates 3-7,
:data:`magfilter.estimators.graph.SHAPE_ORDERS`; these were measured with
the graph on afrl_projectile_long8 at 0.1 %, size unknown: orders 3-5
0.45 mm, 3-7 0.51 mm, 3, 5, 7 0.52 mm): ``c_2`` is held at 0, because it is twice the offset
of the body's magnetic centre from ``p`` along the axis, which moving ``p``
absorbs to first order (with it free the position along the axis is not
determined), so the estimated position is the magnetic centre."""
ORDER_SCALE = np.array([np.nan, np.nan, np.nan, 0.005, 1e-4, 3e-5, 2e-6, 1e-7])
"""Scale of the shape coefficient ``c_l`` of each order ``l`` (index ``l``,
3 to :data:`MAX_ORDER`; m^(l-1), about ``a^(l-1)`` for a body's length scale
``a`` of 50-75 mm): an estimator's unknown is ``c_l / ORDER_SCALE[l]``."""

SHAPE_SCALE = ORDER_SCALE[SHAPE_ORDERS]
"""Scale of the estimated shape coefficients ``c_3, c_4, c_5`` (m^2, m^3,
m^4): the unknown is ``c / SHAPE_SCALE``."""
SHAPE_PRIOR = 5.0
"""Prior standard deviation of the scaled shape coefficients (0.1 m, 0.025 m^2)."""

BORE_DIAMETER = 0.05
"""The widest body a shot's multipole may stand for, m: the AFRL gun fires
50 mm projectiles (issue 13), so a magnetised body that came out of it fits
in a 50 mm cylinder (:func:`c3_floor`)."""


def c3_floor(diameter: float = BORE_DIAMETER) -> float:
    """The least ``c_3`` (m^2) of a body within a cylinder of ``diameter``,
    magnetised along its axis in one sense: ``-3 D^2 / 8``.

    With ``psi`` the potential of the axial magnetisation ``M_z`` (A/m) and
    ``r^l P_l`` the solid harmonics, ``M_l = integral M_z d/dz (r^l P_l) dV
    = l integral M_z r^(l-1) P_(l-1) dV``, so ``c_3 = M_3 / M_1`` is the mean
    of ``3 z^2 - 3 rho^2 / 2`` over the body weighted by ``M_z`` (a uniform
    cylinder: ``L^2/4 - 3 D^2/16``, :func:`cylinder_multipole`).  With
    ``M_z >= 0`` and ``rho <= D/2`` the mean is at least ``-3/2 (D/2)^2``
    (all the magnetisation on the rim of one cross-section: a thin ring).
    A lower ``c_3`` needs magnetisation of both senses or a wider body."""
    return -0.375 * float(diameter) ** 2


def shape_vector(scaled: np.ndarray, orders: np.ndarray = SHAPE_ORDERS) -> np.ndarray:
    """Multipole coefficients ``c_2 .. c_max(orders)`` from the scaled
    unknowns of ``orders`` (default :data:`SHAPE_ORDERS`; scales
    :data:`ORDER_SCALE`; ``c_2`` and any order not estimated 0)."""
    out = np.zeros(int(orders.max()) - 1)
    out[orders - 2] = np.asarray(scaled, float) * ORDER_SCALE[orders]
    return out

_STEP = 1e-20
"""Complex step, in units of the state's rates (seconds)."""

_JITC = dict(cache=True, fastmath=False, error_model="numpy")
"""Complex kernels, no fastmath as :data:`_JIT` (the complex step is exact
in IEEE arithmetic; the tests check the Jacobians)."""


@njit(inline="always", **_JITC)
def _inv(z: complex) -> complex:
    """``1 / z`` to first order in ``Im z`` (exact for a complex step: the
    imaginary parts are of order 1e-20 relative), without the generic
    division's scaling."""
    a = 1.0 / z.real
    return complex(a, -z.imag * a * a)


@njit(inline="always", **_JITC)
def _sqrt(z: complex) -> complex:
    """``sqrt(z)`` for ``Re z > 0``, to first order in ``Im z`` (as :func:`_inv`)."""
    r = np.sqrt(z.real)
    return complex(r, 0.5 * z.imag / r)


@njit(**_JITC)
def cel(kc: complex, p: complex, c: complex, s: complex) -> complex:
    """Bulirsch's complete elliptic integral
    ``cel(kc, p, c, s) = int_0^(pi/2) (c cos^2 + s sin^2) / ((cos^2 + p sin^2) sqrt(cos^2 + kc^2 sin^2))``
    for ``p > 0`` (complex arguments near the real axis, for the complex step;
    the iteration stops on the real part, converging quadratically)."""
    k = kc
    em = 1.0 + 0j
    pp = _sqrt(p)
    ip = _inv(pp)
    ss = s * ip
    f = c
    cc = c + ss * ip
    g = k * ip
    ss = 2.0 * (ss + f * g)
    pp = g + pp
    g = em
    em = k + em
    kk = k
    for _ in range(60):
        if abs((g - k).real) <= g.real * 1e-9:
            break
        k = 2.0 * _sqrt(kk)
        kk = k * em
        f = cc
        ip = _inv(pp)
        cc = cc + ss * ip
        g = kk * ip
        ss = 2.0 * (ss + f * g)
        pp = g + pp
        g = em
        em = k + em
    return 0.5 * np.pi * (ss + cc * em) * _inv(em * (em + pp))


@njit(inline="always", **_JITC)
def _legendre_poly(order: int, z: complex, rr: complex):
    """``g = r^l P_l(z / r)`` as a polynomial of ``z`` and ``R = r^2``, with its
    partial derivatives ``g_z, g_R, g_zz, g_zR, g_RR``."""
    z2 = z * z
    z3 = z2 * z
    z4 = z2 * z2
    if order == 1:
        return z, 1.0 + 0j, 0j, 0j, 0j, 0j
    if order == 2:
        return (3 * z * z - rr)* 0.5, 3 * z, -0.5 + 0j, 3.0 + 0j, 0j, 0j
    if order == 3:
        return (5 * z3 - 3 * z * rr)* 0.5, (15 * z * z - 3 * rr)* 0.5, -1.5 * z, 15 * z, -1.5 + 0j, 0j
    if order == 4:
        return ((35 * z4 - 30 * z * z * rr + 3 * rr * rr)* 0.125, (140 * z3 - 60 * z * rr)* 0.125,
                (-30 * z * z + 6 * rr)* 0.125, (420 * z * z - 60 * rr)* 0.125, -7.5 * z, 0.75 + 0j)
    if order == 5:
        return ((63 * z4 * z - 70 * z3 * rr + 15 * z * rr * rr)* 0.125, (315 * z4 - 210 * z * z * rr + 15 * rr * rr)* 0.125,
                (-70 * z3 + 30 * z * rr)* 0.125, (1260 * z3 - 420 * z * rr)* 0.125, (-210 * z * z + 30 * rr)* 0.125,
                3.75 * z)
    r2 = rr * rr
    if order == 6:
        return ((231 * z4 * z2 - 315 * z4 * rr + 105 * z2 * r2 - 5 * r2 * rr) * 0.0625,
                (1386 * z4 * z - 1260 * z3 * rr + 210 * z * r2) * 0.0625,
                (-315 * z4 + 210 * z2 * rr - 15 * r2) * 0.0625,
                (6930 * z4 - 3780 * z2 * rr + 210 * r2) * 0.0625,
                (-1260 * z3 + 420 * z * rr) * 0.0625,
                (210 * z2 - 30 * rr) * 0.0625)
    return ((429 * z4 * z3 - 693 * z4 * z * rr + 315 * z3 * r2 - 35 * z * r2 * rr) * 0.0625,
            (3003 * z4 * z2 - 3465 * z4 * rr + 945 * z2 * r2 - 35 * r2 * rr) * 0.0625,
            (-693 * z4 * z + 630 * z3 * rr - 105 * z * r2) * 0.0625,
            (18018 * z4 * z - 13860 * z3 * rr + 1890 * z * r2) * 0.0625,
            (-3465 * z4 + 1890 * z2 * rr - 105 * r2) * 0.0625,
            (630 * z3 - 210 * z * rr) * 0.0625)


@njit(inline="always", **_JITC)
def _add_multipole(order: int, coef: complex, d, u, mabs: complex, a, b, ga) -> None:
    """Add the field and the gradient along ``a`` (``G a``) of the axial
    ``order``-pole ``M_l = coef |m|``."""
    z = u[0] * d[0] + u[1] * d[1] + u[2] * d[2]
    rr = d[0] * d[0] + d[1] * d[1] + d[2] * d[2]
    inv = _inv(rr)
    rk = _inv(_sqrt(rr))
    for _ in range(order):
        rk = rk * inv              # no complex powers: they go through log/exp and lose the step
    kk = order + 0.5
    q, qz, qr, qzz, qzr, qrr = _legendre_poly(order, z, rr)
    pz = qz * rk
    pr = (qr - kk * q * inv) * rk
    pzz = qzz * rk
    pzr = (qzr - kk * qz * inv) * rk
    prr = (qrr - 2 * kk * qr * inv + kk * (kk + 1) * q * inv * inv) * rk
    s = -K_MU0 * mabs * coef
    ua = u[0] * a[0] + u[1] * a[1] + u[2] * a[2]
    da = d[0] * a[0] + d[1] * a[1] + d[2] * a[2]
    cu = pzz * ua + 2 * pzr * da
    cd = 2 * pzr * ua + 4 * prr * da
    for i in range(3):
        b[i] += s * (pz * u[i] + 2 * pr * d[i])
        ga[i] += s * (cu * u[i] + cd * d[i] + 2 * pr * a[i])


@njit(**_JITC)
def _loop_field(radius: float, rho: complex, z: complex):
    """``(B_rho, B_z) * 2 pi / mu0`` of a unit-current loop of ``radius`` in the plane z = 0."""
    ap2 = (radius + rho) * (radius + rho) + z * z
    am2 = (radius - rho) * (radius - rho) + z * z
    iam2 = _inv(am2)
    kc = _sqrt(am2 * _inv(ap2))
    kell = cel(kc, 1.0 + 0j, 1.0 + 0j, 1.0 + 0j)
    eell = cel(kc, 1.0 + 0j, 1.0 + 0j, kc * kc)
    isq = _inv(_sqrt(ap2))
    bz = (kell + (radius * radius - rho * rho - z * z) * iam2 * eell) * isq
    br = z * _inv(rho) * isq * (-kell + (radius * radius + rho * rho + z * z) * iam2 * eell)
    return br, bz


@njit(**_JITC)
def _add_cylinder(length: float, diameter: float, offset: float, fraction: float, d, u, mabs: complex,
                  av, b, ga) -> None:
    """Add the exact field and gradient of a uniformly axially magnetised
    cylinder (Derby and Olbert's closed form)."""
    a = 0.5 * diameter
    hb = 0.5 * length
    dx = d[0] - offset * u[0]
    dy = d[1] - offset * u[1]
    dz = d[2] - offset * u[2]
    z = u[0] * dx + u[1] * dy + u[2] * dz
    ex = dx - z * u[0]
    ey = dy - z * u[1]
    ez = dz - z * u[2]
    rho = _sqrt(ex * ex + ey * ey + ez * ez)
    irho = _inv(rho)
    ex, ey, ez = ex * irho, ey * irho, ez * irho
    mag = mabs * (fraction / (np.pi * a * a * length))    # magnetisation, A/m
    b0 = 4.0 * K_MU0 * mag                              # mu0 M / pi
    zp, zm = z + hb, z - hb
    sp2 = zp * zp + (rho + a) * (rho + a)
    sm2 = zm * zm + (rho + a) * (rho + a)
    isp = _inv(_sqrt(sp2))
    ism = _inv(_sqrt(sm2))
    kp = _sqrt((zp * zp + (a - rho) * (a - rho)) * _inv(sp2))
    km = _sqrt((zm * zm + (a - rho) * (a - rho)) * _inv(sm2))
    iar = _inv(a + rho)
    gam = (a - rho) * iar
    one = 1.0 + 0j
    br = b0 * a * (isp * cel(kp, one, one, -one) - ism * cel(km, one, one, -one))
    bz = b0 * a * iar * (zp * isp * cel(kp, gam * gam, one, gam) - zm * ism * cel(km, gam * gam, one, gam))
    # gradient: d/dz of the solenoid is the difference of its two end loops
    lrp, lzp = _loop_field(a, rho, zp)
    lrm, lzm = _loop_field(a, rho, zm)
    s = 2.0 * K_MU0 * mag                               # mu0 M / (2 pi)
    gzz = s * (lzp - lzm)
    gzr = s * (lrp - lrm)
    gpp = br * irho
    grr = -gzz - gpp
    e = (ex, ey, ez)
    ua = u[0] * av[0] + u[1] * av[1] + u[2] * av[2]
    ea = ex * av[0] + ey * av[1] + ez * av[2]
    cu = (gzz - gpp) * ua + gzr * ea
    ce = gzr * ua + (grr - gpp) * ea
    for i in range(3):
        b[i] += br * e[i] + bz * u[i]
        ga[i] += cu * u[i] + ce * e[i] + gpp * av[i]


@njit(inline="always", **_JITC)
def _field_term(model: int, term: int, params, d, u, mabs: complex, a, b, ga) -> None:
    """Field ``b`` and gradient along ``a`` (``ga = G a``; both zeroed here) of
    one linear term of a source: the dipole (term 0), a multipole order
    ``term + 1`` with unit coefficient, or all cylinders together."""
    for i in range(3):
        b[i] = 0j
        ga[i] = 0j
    if model == SOURCE_CYLINDER:
        for r in range(params.shape[0]):
            _add_cylinder(params[r, 0], params[r, 1], params[r, 2], params[r, 3], d, u, mabs, a, b, ga)
    else:
        _add_multipole(term + 1, 1.0 + 0j, d, u, mabs, a, b, ga)


@njit(inline="always", **_JITC)
def _flux_gradient(model: int, term: int, params, x, a, p, m, d, u, b, g, out) -> None:
    """Exact gradient of ``f = a.B(x - p; m)`` with respect to ``(p, m)``
    (six complex values into ``out``), from the field and its gradient
    (``g``: a (3,) buffer for ``G a``)."""
    mabs = _sqrt(m[0] * m[0] + m[1] * m[1] + m[2] * m[2])
    imabs = _inv(mabs)
    for i in range(3):
        d[i] = x[i] - p[i]
        u[i] = m[i] * imabs
    _field_term(model, term, params, d, u, mabs, a, b, g)
    ga0, ga1, ga2 = g[0], g[1], g[2]
    ab = a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
    # X = B x a - d x (G a)
    x0 = b[1] * a[2] - b[2] * a[1] - (d[1] * ga2 - d[2] * ga1)
    x1 = b[2] * a[0] - b[0] * a[2] - (d[2] * ga0 - d[0] * ga2)
    x2 = b[0] * a[1] - b[1] * a[0] - (d[0] * ga1 - d[1] * ga0)
    out[0], out[1], out[2] = -ga0, -ga1, -ga2
    out[3] = (ab * u[0] + x1 * u[2] - x2 * u[1]) * imabs
    out[4] = (ab * u[1] + x2 * u[0] - x0 * u[2]) * imabs
    out[5] = (ab * u[2] + x0 * u[1] - x1 * u[0]) * imabs


@njit(**_JITC)
def source_kernel(states: np.ndarray, points: np.ndarray, weights: np.ndarray, axis: np.ndarray,
                  sensitivity: np.ndarray, model: int, params: np.ndarray, want_jacobian: bool,
                  out: np.ndarray, jac: np.ndarray, jac_params: np.ndarray) -> None:
    """Coil voltages (and their Jacobians) of any source model and coil quadrature.

    Parameters
    ----------
    states : (N, 12) array
        CONTRACT.md states ``(p, v, m, mdot)``.
    points : (C, Q, 3) array, m
        Each coil's quadrature points (``Q = 1``: the centre, a point coil);
        :func:`coil_points`.
    weights : (C, Q) array
        Quadrature weights, each row summing to 1.
    axis : (C, 3) array
        Unit coil normals.
    sensitivity : (C,) array, m^2
        ``gain * turns * area``.
    model : int
        ``SOURCE_DIPOLE``, ``SOURCE_MULTIPOLE`` or ``SOURCE_CYLINDER``.
    params : 2-D array
        Multipole: shape (1, P), the coefficients ``c_2 .. c_{P+1}``;
        cylinder: shape (S, 4), rows ``(length, diameter, offset, fraction)``;
        dipole: any (e.g. ``np.zeros((1, 0))``).
    want_jacobian : bool
        False: only ``out`` is written.
    out : (N, C) array
        Receives the voltages, V.
    jac : (N, C, 12) array
        Receives ``dV/dstate``.
    jac_params : (N, C, P) array
        Receives ``dV/dc_l`` of the multipole (untouched for other models).
    """
    n, c, nq = states.shape[0], points.shape[0], points.shape[1]
    nterm = 1 + params.shape[1] if model == SOURCE_MULTIPOLE else 1
    pc = np.empty(3, np.complex128)
    mc = np.empty(3, np.complex128)
    d = np.empty(3, np.complex128)
    u = np.empty(3, np.complex128)
    b = np.empty(3, np.complex128)
    g = np.empty(3, np.complex128)
    grad = np.empty(6, np.complex128)
    a = np.empty(3)
    x = np.empty(3)
    acc = np.empty(12)
    for i in range(n):
        h = _STEP if want_jacobian else 0.0
        for j in range(3):
            pc[j] = states[i, j] + 1j * h * states[i, 3 + j]
            mc[j] = states[i, 6 + j] + 1j * h * states[i, 9 + j]
        for k in range(c):
            for j in range(3):
                a[j] = axis[k, j]
            vsum = 0.0
            for j in range(12):
                acc[j] = 0.0
            for t in range(nterm):
                coef = 1.0 if t == 0 else params[0, t - 1]
                vt = 0.0
                for q in range(nq):
                    for j in range(3):
                        x[j] = points[k, q, j]
                    _flux_gradient(model, t, params, x, a, pc, mc, d, u, b, g, grad)
                    w = weights[k, q]
                    dfdt = 0.0
                    for j in range(3):
                        dfdt += grad[j].real * states[i, 3 + j] + grad[3 + j].real * states[i, 9 + j]
                    vt += w * dfdt
                    if want_jacobian:
                        for j in range(3):
                            acc[j] += coef * w * grad[j].imag / h
                            acc[3 + j] += coef * w * grad[j].real
                            acc[6 + j] += coef * w * grad[3 + j].imag / h
                            acc[9 + j] += coef * w * grad[3 + j].real
                vsum += coef * vt
                if want_jacobian and t > 0:
                    jac_params[i, k, t - 1] = -sensitivity[k] * vt
            out[i, k] = -sensitivity[k] * vsum
            if want_jacobian:
                for j in range(12):
                    jac[i, k, j] = -sensitivity[k] * acc[j]


@njit(**_JITC)
def source_field_kernel(points: np.ndarray, position: np.ndarray, moment: np.ndarray, model: int,
                        params: np.ndarray, out: np.ndarray) -> None:
    """Field ``B`` (T) of a source at ``points`` (P, 3) into ``out`` (P, 3), every term summed."""
    nterm = 1 + params.shape[1] if model == SOURCE_MULTIPOLE else 1
    d = np.empty(3, np.complex128)
    u = np.empty(3, np.complex128)
    b = np.empty(3, np.complex128)
    g = np.empty(3, np.complex128)
    e = np.empty(3)
    mabs = np.sqrt(moment[0] * moment[0] + moment[1] * moment[1] + moment[2] * moment[2]) + 0j
    for j in range(3):
        u[j] = moment[j] / mabs
        e[j] = 0.0
    for k in range(points.shape[0]):
        for j in range(3):
            d[j] = points[k, j] - position[j]
            out[k, j] = 0.0
        for t in range(nterm):
            coef = 1.0 if t == 0 else params[0, t - 1]
            _field_term(model, t, params, d, u, mabs, e, b, g)
            for j in range(3):
                out[k, j] += coef * b[j].real


# --------------------------------------------------------------------------
# Source specifications and coil quadrature (the Python side of the kernels).


def source_params(model: str, shape=None) -> tuple[int, np.ndarray]:
    """``(code, params)`` for :func:`source_kernel`.

    Parameters
    ----------
    model : {"dipole", "multipole", "cylinder"}
    shape : array-like
        Multipole: the coefficients ``(c_2, c_3, ...)`` (m, m^2, ...);
        cylinder: ``(length, diameter)`` of a uniform body, or rows
        ``(length, diameter, offset, fraction)`` of coaxial cylinders.
    """
    if model not in SOURCE_CODES:
        raise ValueError(f"unknown source model {model!r} (known: {', '.join(SOURCE_CODES)})")
    code = SOURCE_CODES[model]
    if code == SOURCE_DIPOLE:
        return code, np.zeros((1, 0))
    a = np.atleast_1d(np.asarray(shape, float))
    if code == SOURCE_MULTIPOLE:
        if a.ndim != 1 or a.size > MAX_ORDER - 1:
            raise ValueError(f"multipole coefficients: at most {MAX_ORDER - 1} values (c_2 .. c_{MAX_ORDER})")
        return code, a[None, :].copy()
    if a.ndim == 1:
        if a.size != 2:
            raise ValueError("cylinder shape: (length, diameter) or rows (length, diameter, offset, fraction)")
        a = np.array([[a[0], a[1], 0.0, 1.0]])
    if a.ndim != 2 or a.shape[1] != 4 or np.any(a[:, :2] <= 0):
        raise ValueError("cylinder rows must be (length > 0, diameter > 0, offset, fraction)")
    return code, np.ascontiguousarray(a)


def cylinder_multipole(length: float, diameter: float, order: int = 5) -> np.ndarray:
    """The exact axial multipole coefficients ``c_2 .. c_order`` (order up
    to ``MAX_ORDER``) of a uniform cylinder centred on ``p`` (its end faces
    are uniformly charged discs): odd orders only, ``c_3 = L^2/4 - 3 D^2/16``,
    ``c_5 = L^4/16 - 5 L^2 D^2/32 + 5 D^4/128``, and with ``h = L/2``,
    ``a = D/2``, ``c_7 = h^6 - 21/4 h^4 a^2 + 35/8 h^2 a^4 - 35/64 a^6``
    (a disc's own moments ``1, -a^2/4, a^4/8, -5 a^6/64`` moved to ``+-h``)."""
    lh, a = 0.5 * length, 0.5 * diameter
    full = {2: 0.0, 3: lh ** 2 - 0.75 * a * a, 4: 0.0,
            5: lh ** 4 - 2.5 * lh ** 2 * a * a + 0.625 * a ** 4, 6: 0.0,
            7: lh ** 6 - 5.25 * lh ** 4 * a ** 2 + 4.375 * lh ** 2 * a ** 4 - 35.0 / 64.0 * a ** 6}
    return np.array([full[k] for k in range(2, order + 1)])


def cylinders_multipole(rows, order: int = 5, centre: float = 0.0) -> np.ndarray:
    """Axial multipole coefficients ``c_2 .. c_order`` of coaxial uniform
    cylinders (rows ``(length, diameter, offset, fraction)``, as
    :func:`source_params`) about the point ``centre`` on the axis (m from
    ``p``).  Each cylinder's own moments (:func:`cylinder_multipole`) are
    moved by the axial translation of solid harmonics,
    ``M_l = sum_k C(l, k) s^(l-k) M_k(own)``.  ``c_2`` vanishes about the
    magnetic centre ``sum fraction * offset``."""
    from math import comb

    rows = np.atleast_2d(np.asarray(rows, float))
    out = np.zeros(order - 1)
    for length, diameter, offset, fraction in rows:
        own = np.r_[0.0, 1.0, cylinder_multipole(length, diameter, order)]   # c_0 .. c_order
        s = offset - centre
        for ll in range(2, order + 1):
            out[ll - 2] += fraction * sum(comb(ll, k) * s ** (ll - k) * own[k] for k in range(1, ll + 1))
    return out


def disc_rule(order: int) -> tuple[np.ndarray, np.ndarray]:
    """Quadrature of the mean over the unit disc: ``order`` Gauss-Legendre
    rings in ``s^2`` (uniform in area) times ``2 order + 2`` equally spaced
    angles (staggered ring to ring).  Exact for polynomials of degree
    ``2 order + 1`` in the plane.

    Returns
    -------
    xy : (Q, 2) array
        Points in the unit disc.
    w : (Q,) array
        Weights, summing to 1.
    """
    if order < 1:
        raise ValueError("disc quadrature order must be >= 1")
    t, wt = np.polynomial.legendre.leggauss(order)
    s = np.sqrt(0.5 * (t + 1.0))
    na = 2 * order + 2
    xy, w = [], []
    for i in range(order):
        ang = 2 * np.pi * (np.arange(na) + 0.5 * (i % 2)) / na
        xy.append(np.stack([s[i] * np.cos(ang), s[i] * np.sin(ang)], axis=1))
        w.append(np.full(na, 0.5 * wt[i] / na))
    return np.concatenate(xy), np.concatenate(w)


def _plane(axis: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors spanning the plane normal to each axis (C, 3)."""
    ref = np.where(np.abs(axis[:, :1]) < 0.9, np.array([[1.0, 0, 0]]), np.array([[0, 1.0, 0]]))
    e1 = np.cross(axis, ref)
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    return e1, np.cross(axis, e1)


def coil_points(position: np.ndarray, axis: np.ndarray, radius: np.ndarray | None,
                order: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Quadrature points and weights of every coil for :func:`source_kernel`.

    Parameters
    ----------
    position, axis : (C, 3) arrays
    radius : (C,) array or None, m
        Winding radii; None (or zeros): point coils (one point, the centre).
    order : int
        :func:`disc_rule` order for disc coils.

    Returns
    -------
    points : (C, Q, 3) array
    weights : (C, Q) array
    """
    pos = np.asarray(position, float)
    ax = np.asarray(axis, float)
    if radius is None or not np.any(np.asarray(radius) > 0):
        return np.ascontiguousarray(pos[:, None, :]), np.ones((pos.shape[0], 1))
    xy, w = disc_rule(order)
    e1, e2 = _plane(ax)
    r = np.asarray(radius, float)[:, None, None]
    pts = pos[:, None] + r * (xy[None, :, :1] * e1[:, None] + xy[None, :, 1:] * e2[:, None])
    return np.ascontiguousarray(pts), np.ascontiguousarray(np.broadcast_to(w, (pos.shape[0], w.size)))


def disc_order(radius: float, distance: float, tol: float = 1e-7, max_order: int = 8) -> tuple[int, float]:
    """The lowest :func:`disc_rule` order whose mean of a dipole's flux density
    over a disc of ``radius`` at ``distance`` (the closest approach) is within
    ``tol`` (relative to the largest flux density there) of order ``max_order``,
    over a set of dipole orientations and coil tilts.

    Returns
    -------
    order : int
    error : float
        That order's measured relative error.
    """
    if not radius > 0:
        return 1, 0.0
    rng = np.random.default_rng(0)
    m = rng.normal(size=(8, 3))
    m /= np.linalg.norm(m, axis=1, keepdims=True)
    ax = rng.normal(size=(8, 3))
    ax /= np.linalg.norm(ax, axis=1, keepdims=True)
    centre = np.tile([[distance, 0.0, 0.0]], (8, 1))

    def mean_flux(order: int) -> np.ndarray:
        pts, w = coil_points(centre, ax, np.full(8, radius), order)
        b = dipole_field(pts.reshape(-1, 3), np.zeros((8, 3)), m).reshape(8, 8, -1, 3)
        f = np.einsum("ncqj,cj->ncq", b, ax)
        return np.einsum("ncq,cq->nc", f, w)

    ref = mean_flux(max_order)
    scale = np.max(np.abs(ref))
    for k in range(1, max_order):
        err = float(np.max(np.abs(mean_flux(k) - ref)) / scale)
        if err <= tol:
            return k, err
    return max_order, 0.0


class Measurement:
    """A compiled measurement function: the voltages of a shot's coils (point
    or disc-averaged) for any source model, with Jacobians.

    Parameters
    ----------
    position, axis : (C, 3) arrays
    sensitivity : (C,) array, m^2
    model : {"dipole", "multipole", "cylinder"}
    shape : array-like, optional
        See :func:`source_params`.
    radius : (C,) array or None, m
        Coil winding radii (None: point coils).
    order : int, optional
        Disc quadrature order; default from :func:`disc_order` at 0.2 m.

    Attributes
    ----------
    points, weights, axis, sensitivity, code, params
        The arguments of :func:`source_kernel`, ready to pass.
    """

    def __init__(self, position, axis, sensitivity, model: str = "dipole", shape=None, radius=None,
                 order: int | None = None):
        self.axis = np.ascontiguousarray(np.asarray(axis, float))
        self.sensitivity = np.ascontiguousarray(np.asarray(sensitivity, float))
        if order is None:
            rmax = 0.0 if radius is None else float(np.max(radius))
            order = disc_order(rmax, 0.2)[0]
        self.order = int(order)
        self.points, self.weights = coil_points(position, axis, radius, self.order)
        self.code, self.params = source_params(model, shape)
        self.model = model

    @property
    def n_params(self) -> int:
        """Number of shape coefficients with a Jacobian (multipole only)."""
        return self.params.shape[1] if self.code == SOURCE_MULTIPOLE else 0

    def with_shape(self, shape) -> Measurement:
        """The same coils, new shape coefficients (cheap: no new quadrature)."""
        new = object.__new__(Measurement)
        new.__dict__.update(self.__dict__)
        new.code, new.params = source_params(self.model, shape)
        return new

    def as_multipole(self, shape) -> Measurement:
        """The same coils and quadrature, the multipole source with the
        coefficients ``shape`` (``c_2, c_3, ...``)."""
        new = object.__new__(Measurement)
        new.__dict__.update(self.__dict__)
        new.model = "multipole"
        new.code, new.params = source_params("multipole", shape)
        return new

    def voltages(self, states: np.ndarray) -> np.ndarray:
        """(N, 12) states -> (N, C) volts."""
        states = np.ascontiguousarray(np.atleast_2d(states), dtype=float)
        n, c = states.shape[0], self.points.shape[0]
        out = np.empty((n, c))
        source_kernel(states, self.points, self.weights, self.axis, self.sensitivity, self.code, self.params,
                      False, out, np.empty((0, 0, 12)), np.empty((0, 0, 0)))
        return out

    def jacobian(self, states: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(N, 12) states -> voltages (N, C), ``dV/dstate`` (N, C, 12) and
        ``dV/dshape`` (N, C, P)."""
        states = np.ascontiguousarray(np.atleast_2d(states), dtype=float)
        n, c = states.shape[0], self.points.shape[0]
        out, jac, jp = np.empty((n, c)), np.empty((n, c, 12)), np.zeros((n, c, self.n_params))
        source_kernel(states, self.points, self.weights, self.axis, self.sensitivity, self.code, self.params,
                      True, out, jac, jp)
        return out, jac, jp


def source_field(points: np.ndarray, position: np.ndarray, moment: np.ndarray, model: str = "dipole",
                 shape=None) -> np.ndarray:
    """Field (T) of one source at ``points`` (P, 3): (P, 3)."""
    code, params = source_params(model, shape)
    pts = np.ascontiguousarray(np.atleast_2d(np.asarray(points, float)))
    out = np.empty_like(pts)
    source_field_kernel(pts, np.asarray(position, float), np.asarray(moment, float), code, params, out)
    return out
