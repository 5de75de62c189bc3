"""Errors of a track against a simulated shot's truth (for tests, benchmarks
and the demo)."""

from __future__ import annotations

import numpy as np

from .angles import derived_angles, plane_events, wrap
from .data import Shot, Track


def array_region(shot: Shot) -> np.ndarray:
    """(N,) bool: samples whose true position lies inside the coils' bounding box."""
    pos = shot.coils.position
    return np.all((shot.truth[:, :3] >= pos.min(axis=0)) & (shot.truth[:, :3] <= pos.max(axis=0)), axis=1)


def track_errors(shot: Shot, track: Track, region: np.ndarray | None = None) -> dict[str, float]:
    """Error statistics over the valid samples of ``region`` (default: inside the array).

    Returns
    -------
    dict with
        ``n_region``, ``n_valid``; ``pos_rmse_mm``; ``att_rmse_deg`` (attitude up
        and right together); ``<angle>_rmse_deg`` for each angle; the AFRL
        report's Table 1 and 2 quantities ``x_avg_mm``, ``x_max_mm``,
        ``x_ssq_mm2`` (and z), ``mx_avg``, ``mx_max``, ``mx_ssq`` (and mz, A m^2);
        ``pos_coverage95`` (fraction of samples whose 3-D position error lies
        inside the 95 % ellipsoid).
    """
    region = array_region(shot) if region is None else region
    ok = region & track.valid
    out: dict[str, float] = {"n_region": int(region.sum()), "n_valid": int(ok.sum())}
    if not ok.any():
        return out
    e = track.state[ok] - shot.truth[ok]
    out["pos_rmse_mm"] = 1e3 * float(np.sqrt(np.mean(np.sum(e[:, :3] ** 2, axis=1))))
    ta = derived_angles(shot.truth[ok], shot.nose_sign)
    errs = {k: wrap(track.angles[k][ok] - ta[k]) for k in ta}
    for k, v in errs.items():
        out[f"{k}_rmse_deg"] = float(np.sqrt(np.mean(v ** 2)))
    out["att_rmse_deg"] = float(np.sqrt(np.mean(np.r_[errs["attitude_up"], errs["attitude_right"]] ** 2)))
    for name, col, unit in (("x", 0, 1e3), ("z", 2, 1e3), ("mx", 6, 1.0), ("mz", 8, 1.0)):
        a = np.abs(e[:, col]) * unit
        out[f"{name}_avg"], out[f"{name}_max"], out[f"{name}_ssq"] = float(a.mean()), float(a.max()), float(np.sum(a ** 2))
    pc = track.covariance[ok][:, :3, :3]
    try:
        d2 = np.einsum("ni,ni->n", e[:, :3], np.linalg.solve(pc, e[:, :3, None])[..., 0])
        out["pos_coverage95"] = float(np.mean(d2 < 7.8147))
    except np.linalg.LinAlgError:
        out["pos_coverage95"] = float("nan")
    return out


def truth_events(shot: Shot) -> dict[str, dict]:
    """The true crossing of the shot's target planes and the angles there."""
    n = shot.n_samples
    truth = Track(shot.time, shot.truth, np.zeros((n, 12, 12)), np.ones(n, bool), "truth")
    return plane_events(truth, {"entry": shot.entry_x, "exit": shot.exit_x}, shot.nose_sign)
