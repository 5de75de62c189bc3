"""Derived angles (CONTRACT.md), their standard deviations, and target-plane events.

All angles are in degrees.  Standard deviations come from linearised
propagation of the state covariance through the analytic Jacobian of each
angle (:func:`angle_jacobian`).  The two angles that are magnitudes of a
2-vector (angle of attack, obliquity) have no derivative at zero; where the
angle is smaller than three times the spread of that 2-vector, the standard
deviation is the RMS of the spread instead (the Rayleigh scale).
"""

from __future__ import annotations

import numpy as np

from .data import ANGLE_NAMES, Track

_DEG = 180.0 / np.pi


def wrap(a: np.ndarray) -> np.ndarray:
    """Wrap angle differences (deg) to (-180, 180]."""
    w = (np.asarray(a, float) + 180.0) % 360.0 - 180.0
    return np.where(w == -180.0, 180.0, w)


def derived_angles(state: np.ndarray, nose_sign: float = 1.0) -> dict[str, np.ndarray]:
    """The six CONTRACT.md angles of each state.

    Parameters
    ----------
    state : (N, 12) array
    nose_sign : float
        +1 when the nose points along +m.

    Returns
    -------
    dict name -> (N,) array, deg
    """
    state = np.atleast_2d(state)
    v, m = state[:, 3:6], state[:, 6:9]
    u = nose_sign * m / np.linalg.norm(m, axis=1, keepdims=True)
    w = v / np.linalg.norm(v, axis=1, keepdims=True)
    up = np.degrees(np.arctan2(u[:, 1], u[:, 0]))
    right = np.degrees(np.arctan2(u[:, 2], u[:, 0]))
    return {
        "attitude_up": up,
        "attitude_right": right,
        "pitch": wrap(up - np.degrees(np.arctan2(w[:, 1], w[:, 0]))),
        "yaw": wrap(right - np.degrees(np.arctan2(w[:, 2], w[:, 0]))),
        "angle_of_attack": np.degrees(np.arccos(np.clip(np.sum(u * w, 1), -1.0, 1.0))),
        "obliquity": np.degrees(np.arccos(np.clip(w[:, 0], -1.0, 1.0))),
    }


def _atan2_grad(y: np.ndarray, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    r2 = x * x + y * y
    return -y / r2, x / r2


def _angle_between_grad(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Gradient of acos(a.b / |a||b|) with respect to a, b (rad per unit)."""
    na, nb = np.linalg.norm(a, axis=1, keepdims=True), np.linalg.norm(b, axis=1, keepdims=True)
    ua, ub = a / na, b / nb
    c = np.clip(np.sum(ua * ub, 1, keepdims=True), -1.0, 1.0)
    s = np.sqrt(np.maximum(1.0 - c * c, 1e-300))
    ga = -(ub - c * ua) / (na * s)
    gb = -(ua - c * ub) / (nb * s)
    return ga, gb


def angle_jacobian(state: np.ndarray, nose_sign: float = 1.0) -> np.ndarray:
    """Jacobian of the six angles with respect to the 12-state.

    Returns
    -------
    (N, 6, 12) array, deg per state unit, rows in ``ANGLE_NAMES`` order
    """
    state = np.atleast_2d(state)
    n = state.shape[0]
    v, m = state[:, 3:6], state[:, 6:9]
    jac = np.zeros((n, 6, 12))
    # atan2 is invariant to a common positive scale; nose_sign flips both
    # arguments, which leaves the gradient of atan2(s y, s x) unchanged.
    gx, gy = _atan2_grad(m[:, 1], m[:, 0])
    jac[:, 0, 6], jac[:, 0, 7] = gx, gy
    gx, gz = _atan2_grad(m[:, 2], m[:, 0])
    jac[:, 1, 6], jac[:, 1, 8] = gx, gz
    wx, wy = _atan2_grad(v[:, 1], v[:, 0])
    jac[:, 2, 6:9] = jac[:, 0, 6:9]
    jac[:, 2, 3], jac[:, 2, 4] = -wx, -wy
    wx, wz = _atan2_grad(v[:, 2], v[:, 0])
    jac[:, 3, 6:9] = jac[:, 1, 6:9]
    jac[:, 3, 3], jac[:, 3, 5] = -wx, -wz
    gm, gv = _angle_between_grad(nose_sign * m, v)
    jac[:, 4, 6:9] = nose_sign * gm
    jac[:, 4, 3:6] = gv
    ex = np.broadcast_to(np.array([1.0, 0.0, 0.0]), v.shape)
    gv, _ = _angle_between_grad(v, ex)
    jac[:, 5, 3:6] = gv
    return jac * _DEG


def angle_std(state: np.ndarray, covariance: np.ndarray, nose_sign: float = 1.0) -> dict[str, np.ndarray]:
    """Linearised standard deviations of the six angles.

    Parameters
    ----------
    state : (N, 12) array
    covariance : (N, 12, 12) array
    nose_sign : float

    Returns
    -------
    dict name -> (N,) array, deg
    """
    state = np.atleast_2d(state)
    jac = angle_jacobian(state, nose_sign)
    var = np.einsum("nai,nij,naj->na", jac, covariance, jac)
    std = np.sqrt(np.maximum(var, 0.0))
    ang = derived_angles(state, nose_sign)
    # magnitude angles near zero: RMS of the perpendicular spread instead
    v, m = state[:, 3:6], state[:, 6:9]
    for row, name, a, b, pa, pb in ((4, "angle_of_attack", nose_sign * m, v, slice(6, 9), slice(3, 6)),
                                    (5, "obliquity", v, np.broadcast_to([1.0, 0.0, 0.0], v.shape),
                                     slice(3, 6), None)):
        ua = a / np.linalg.norm(a, axis=1, keepdims=True)
        na = np.linalg.norm(a, axis=1)
        proj = np.eye(3)[None] - ua[:, :, None] * ua[:, None, :]
        spread = np.einsum("nij,njk,nkl->nil", proj, covariance[:, pa, pa], proj)
        tr = np.trace(spread, axis1=1, axis2=2) / na ** 2
        if pb is not None:
            nb = np.linalg.norm(b, axis=1)
            ub = b / nb[:, None]
            projb = np.eye(3)[None] - ub[:, :, None] * ub[:, None, :]
            tr = tr + np.trace(np.einsum("nij,njk,nkl->nil", projb, covariance[:, pb, pb], projb),
                               axis1=1, axis2=2) / nb ** 2
        rms = np.sqrt(np.maximum(tr, 0.0)) * _DEG
        small = np.radians(ang[name]) * _DEG < 3.0 * rms
        std[:, row] = np.where(small, rms, std[:, row])
    return {nm: std[:, i] for i, nm in enumerate(ANGLE_NAMES)}


def plane_events(track: Track, planes: dict[str, float], nose_sign: float = 1.0) -> dict[str, dict]:
    """Crossing of target planes ``x = X`` and the angles there.

    The crossing time is interpolated between the two valid samples that
    bracket ``X``: ``t* = t_k + (X - px_k) / vx_k``.  Each angle at ``t*`` is
    ``theta_k + theta_dot (t* - t_k)`` with ``theta_dot`` from the track, so its
    variance includes the crossing-time uncertainty through
    ``d theta* / d px = -theta_dot / vx``.

    Returns
    -------
    dict event name -> dict with ``time``, ``time_std``, each angle and its ``_std``
        Only for planes the valid track crosses.
    """
    out: dict[str, dict] = {}
    x, p, t, ok = track.state, track.covariance, track.time, track.valid
    for name, X in planes.items():
        if X is None:
            continue
        idx = np.flatnonzero(ok[:-1] & ok[1:] & (x[:-1, 0] <= X) & (x[1:, 0] > X))
        if idx.size == 0:
            continue
        k = int(idx[0])
        vx = x[k, 3]
        if not vx > 0:
            continue
        dt = (X - x[k, 0]) / vx
        tstar = t[k] + dt
        a0 = derived_angles(x[k:k + 2], nose_sign)
        jac = angle_jacobian(x[k:k + 1], nose_sign)[0]
        ev = {"time": float(tstar), "time_std": float(np.sqrt(max(p[k, 0, 0], 0.0)) / vx)}
        h = t[k + 1] - t[k]
        for i, nm in enumerate(ANGLE_NAMES):
            rate = wrap(a0[nm][1] - a0[nm][0]) / h
            g = jac[i].copy()
            g[0] -= rate / vx
            ev[nm] = float(a0[nm][0] + rate * dt)
            ev[nm + "_std"] = float(np.sqrt(max(g @ p[k] @ g, 0.0)))
        out[name] = ev
    return out


def finish_track(track: Track, nose_sign: float, planes: dict[str, float] | None = None) -> Track:
    """Fill a track's angles, their standard deviations and its events.

    Invalid samples get NaN angles.  Covariances are symmetrised first.
    """
    track.covariance = 0.5 * (track.covariance + np.swapaxes(track.covariance, 1, 2))
    n = track.state.shape[0]
    ok = track.valid
    ang = {nm: np.full(n, np.nan) for nm in ANGLE_NAMES}
    std = {nm: np.full(n, np.nan) for nm in ANGLE_NAMES}
    if ok.any():
        a = derived_angles(track.state[ok], nose_sign)
        s = angle_std(track.state[ok], track.covariance[ok], nose_sign)
        for nm in ANGLE_NAMES:
            ang[nm][ok], std[nm][ok] = a[nm], s[nm]
    track.angles, track.angles_std = ang, std
    track.events = plane_events(track, planes or {}, nose_sign)
    return track
