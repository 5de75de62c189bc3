"""The AFRL report's 12-parameter method: position, velocity, moment and dipole
rate fitted at every sample to the raw voltages of two consecutive samples.

At sample k the parameters are the state ``x`` at ``t_k``; the model predicts
the voltages at ``t_k`` from ``x`` and at ``t_{k+1}`` from ``F(dt) x`` (constant
velocity and dipole rate over the step).  The 2C whitened residuals are
minimised by Nelder-Mead (scipy), then Levenberg-Marquardt from its result,
keeping the lower sum of squares, as the report did.  Each sample starts from
the previous sample's solution propagated by ``F``; the first of a run starts
from the pointwise grid search for ``(p, m)`` on the integrated field, with
``(v, mdot)`` then solved linearly (the voltages are linear in them for fixed
``p, m``).  The covariance is ``(J^T J)^-1`` of the whitened LM Jacobian,
scaled by the reduced chi-square where that exceeds one.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from ..config import Config, as_config
from ..data import Shot, Track
from ..health import channels_of
from ..measurement import Observations
from ..models import state_scale, transition
from ..physics import jacobian_kernel, voltages_kernel
from . import fluxfit
from .common import ls_covariance, make_track, nm_then_lm, run_chunks

NAME = "twosample"


@dataclass
class _Problem:
    z: np.ndarray          # (N, C) whitened voltages
    usable: np.ndarray     # (N, C)
    time: np.ndarray
    position_t: np.ndarray
    axis_t: np.ndarray
    sens: np.ndarray       # whitened sensitivity
    seed: fluxfit.FluxProblem


def _model(x: np.ndarray, pb: _Problem, k: int) -> tuple[np.ndarray, np.ndarray]:
    f = transition(pb.time[k + 1] - pb.time[k])
    states = np.vstack([x, f @ x])
    out = np.empty((2, pb.sens.size))
    voltages_kernel(states, pb.position_t, pb.axis_t, pb.sens, out)
    return out, f


def _residual(u: np.ndarray, scale: np.ndarray, pb: _Problem, k: int) -> np.ndarray:
    v, _ = _model(u * scale, pb, k)
    use = pb.usable[k:k + 2]
    return (v - pb.z[k:k + 2])[use]


def _jac(u: np.ndarray, scale: np.ndarray, pb: _Problem, k: int) -> np.ndarray:
    x = u * scale
    f = transition(pb.time[k + 1] - pb.time[k])
    states = np.vstack([x, f @ x])
    j = np.empty((2, pb.sens.size, 12))
    jacobian_kernel(states, pb.position_t, pb.axis_t, pb.sens, j)
    j[1] = j[1] @ f
    use = pb.usable[k:k + 2]
    return j[use] * scale[None]


def _cold_start(pb: _Problem, k: int) -> np.ndarray:
    """(p, m) from the integrated-field grid search and fit, then (v, mdot)
    by linear least squares on the two samples' voltages."""
    sp = pb.seed
    cols = np.flatnonzero(sp.usable[k])
    pm, _, _, _ = fluxfit.fit_one(sp, k, fluxfit.grid_start(sp, k, cols))
    p, m = pm[:3] * sp.pscale, pm[3:] * sp.mscale
    x = np.r_[p, 0, 0, 0, m, 0, 0, 0]
    a = _jac(x, np.ones(12), pb, k)[:, np.r_[3:6, 9:12]]
    b = -_residual(x, np.ones(12), pb, k)
    sol, *_ = np.linalg.lstsq(a, b, rcond=None)
    x[3:6], x[9:12] = sol[:3], sol[3:]
    return x


def _fit_one(pb: _Problem, k: int, x0: np.ndarray) -> tuple[np.ndarray, np.ndarray, float, int]:
    scale = state_scale(x0)
    u0 = x0 / scale
    cost, u, which = nm_then_lm(lambda u: _residual(u, scale, pb, k), lambda u: _jac(u, scale, pb, k), u0,
                                np.r_[[0.005] * 3, [0.02] * 3, [0.02] * 3, [0.05] * 3])
    cov = ls_covariance(_jac(u, scale, pb, k), cost, 12) * np.outer(scale, scale)
    return u * scale, cov, cost, which


def _fit_run(index: np.ndarray, pb: _Problem) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    x = np.full((index.size, 12), np.nan)
    cov = np.full((index.size, 12, 12), np.nan)
    cost = np.full(index.size, np.nan)
    which = np.zeros(index.size, int)
    prev = None
    with np.errstate(all="ignore"):
        for i, k in enumerate(index):
            x0 = _cold_start(pb, k) if prev is None else transition(pb.time[k] - pb.time[k - 1]) @ prev
            xi, ci, fi, wi = _fit_one(pb, k, x0)
            dof = max(int(pb.usable[k:k + 2].sum()) - 12, 1)
            if prev is not None and fi > 25.0 * dof:
                xg, cg, fg, wg = _fit_one(pb, k, _cold_start(pb, k))
                if fg < fi:
                    xi, ci, fi, wi = xg, cg, fg, wg
            x[i], cov[i], cost[i], which[i] = xi, ci, fi, wi
            prev = xi
    return x, cov, cost, which


def track(shot: Shot, config: Config | dict | None = None, progress: bool = False) -> Track:
    """Run the two-sample 12-parameter baseline on a shot."""
    cfg = as_config(config)
    sc = cfg.seed
    ch = channels_of(shot, cfg)
    seed = fluxfit.flux_problem(shot, ch)
    obs = Observations(shot.coils, ch)               # the shot's one measurement object
    z, usable = obs.record(shot.voltage)
    pb = _Problem(z, usable, shot.time, obs.position_t, obs.axis_t, obs.sensitivity, seed)
    cand, _ = fluxfit.determined_samples(seed, sc)
    cand[-1] = False
    fit_idx = np.flatnonzero(cand)
    n = shot.n_samples
    x = np.full((n, 12), np.nan)
    cov = np.full((n, 12, 12), np.nan)
    cost = np.full(n, np.nan)
    which = np.zeros(n, int)
    for idx, (xi, ci, fi, wi) in run_chunks(functools.partial(_fit_run, pb=pb), fit_idx, int(sc.chunk),
                                            int(sc.workers), progress, "two-sample fit"):
        x[idx], cov[idx], cost[idx], which[idx] = xi, ci, fi, wi
    lo, hi = fluxfit.grown_box(shot)
    with np.errstate(invalid="ignore"):
        pstd = np.sqrt(np.einsum("nii->ni", cov[:, :3, :3]))
        valid = (np.all(np.isfinite(x), axis=1)
                 & np.all((x[:, :3] >= lo) & (x[:, :3] <= hi), axis=1)
                 & (np.max(pstd, axis=1) < sc.max_position_std))
    info = {"nm_selected": int((which == 1).sum()), "lm_selected": int((which == 2).sum()),
            "fitted_samples": int(fit_idx.size), "pretrigger_samples": ch.n_pretrigger,
            "median_cost": float(np.nanmedian(cost)) if fit_idx.size else np.nan}
    return make_track(shot, NAME, x, cov, valid, info, ch)
