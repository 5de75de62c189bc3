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

The raw voltages need no constant of integration, but they carry each
coil's DC offset.  When no quiet pre-trigger measured the offsets, they are
unknowns of the fit (:func:`joint_offsets`): Gauss-Newton over the
well-determined samples with every sample's 12 parameters eliminated, then
every sample refitted (Levenberg-Marquardt from the joint solution) with
the offsets fixed.  ``auto_offsets`` says which was done.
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


def _fit_lm(pb: _Problem, k: int, x0: np.ndarray) -> tuple[np.ndarray, np.ndarray, float, int]:
    """Levenberg-Marquardt alone from ``x0`` (a warm start)."""
    from scipy.optimize import least_squares

    scale = state_scale(x0)
    fit = least_squares(lambda u: _residual(u, scale, pb, k), x0 / scale, jac=lambda u: _jac(u, scale, pb, k),
                        method="lm", xtol=1e-12, ftol=1e-12)
    cost = float(2 * fit.cost)
    return fit.x * scale, ls_covariance(_jac(fit.x, scale, pb, k), cost, 12) * np.outer(scale, scale), cost, 2


def _fit_run(index: np.ndarray, pb: _Problem, starts: np.ndarray | None = None
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Fit a run of consecutive samples, each from the previous one's
    solution propagated; with ``starts`` ((N, 12), finite rows), LM alone
    from there."""
    x = np.full((index.size, 12), np.nan)
    cov = np.full((index.size, 12, 12), np.nan)
    cost = np.full(index.size, np.nan)
    which = np.zeros(index.size, int)
    prev = None
    with np.errstate(all="ignore"):
        for i, k in enumerate(index):
            if starts is not None and np.all(np.isfinite(starts[k])):
                xi, ci, fi, wi = _fit_lm(pb, k, starts[k])
                x[i], cov[i], cost[i], which[i] = xi, ci, fi, wi
                prev = xi
                continue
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


def joint_offsets(pb: _Problem, x: np.ndarray, idx: np.ndarray, prior: float, iterations: int = 15
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Per-coil offsets (in noise deviations) jointly with the samples' fits.

    Gauss-Newton (damped) on the whitened residuals of the samples ``idx``
    with the unknowns ``x_k`` (12 each) and one offset ``o_c`` per coil
    (``z - o`` is the offset-corrected whitened voltage, prior ``0 +-
    prior``); each sample's block is eliminated (Schur complement), so the
    solve is a ``C``-square system.

    Returns
    -------
    o : (C,) array
        Offsets to subtract from the whitened voltages.
    x : (len(idx), 12) array
        The jointly fitted states.
    """
    c = pb.sens.size
    o = np.zeros(c)
    xs = x[idx].copy()

    def rows(k: int, xk: np.ndarray, oo: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        use = pb.usable[k:k + 2]
        v, _ = _model(xk, pb, k)
        return (v - pb.z[k:k + 2] + oo[None])[use], np.nonzero(use)[1], use

    def cost(xx: np.ndarray, oo: np.ndarray) -> float:
        return float(sum(np.sum(rows(k, xx[i], oo)[0] ** 2) for i, k in enumerate(idx)) + np.sum((oo / prior) ** 2))

    cur = cost(xs, o)
    lam = 1e-6
    for _ in range(iterations):
        s_mat = np.eye(c) / prior ** 2
        rhs = o / prior ** 2
        blocks = []
        for i, k in enumerate(idx):
            e, chan, _ = rows(k, xs[i], o)
            sc = state_scale(xs[i])
            a = _jac(xs[i] / sc, sc, pb, k)
            d = np.zeros((e.size, c))
            d[np.arange(e.size), chan] = 1.0
            ata = a.T @ a
            inv = np.linalg.pinv(ata + lam * np.mean(np.diag(ata)) * np.eye(12))
            atd, ate = a.T @ d, a.T @ e
            s_mat += d.T @ d - atd.T @ inv @ atd
            rhs += d.T @ e - atd.T @ inv @ ate
            blocks.append((inv, atd, ate, sc))
        do = -np.linalg.solve(s_mat + 1e-12 * np.trace(s_mat) / c * np.eye(c), rhs)
        dx = np.array([-(inv @ (ate + atd @ do)) * sc for inv, atd, ate, sc in blocks])
        new = cost(xs + dx, o + do)
        if not new < cur:
            lam *= 100.0
            if lam > 1e6:
                break
            continue
        rel = (cur - new) / max(cur, 1e-300)
        xs, o, cur, lam = xs + dx, o + do, new, max(lam / 10.0, 1e-9)
        if rel < 1e-9:
            break
    return o, xs


JOINT_POSITION_STD = 0.005
"""Samples whose first fit has a position std below this (m) enter the joint offset solve ..."""

JOINT_MISFIT = 3.0
"""... if their reduced chi-square is at most this many times the median of those."""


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
    if ch.offsets_exact:
        offsets = "pretrigger"
    else:
        with np.errstate(invalid="ignore"):
            pstd = np.sqrt(np.max(np.einsum("nii->ni", cov[:, :3, :3]), axis=1))
        dof = np.maximum(pb.usable[:-1].sum(axis=1) + pb.usable[1:].sum(axis=1) - 12, 1)
        red = np.r_[cost[:-1] / dof, np.nan]
        fine = np.all(np.isfinite(x), axis=1) & (pstd < JOINT_POSITION_STD)
        # and fits as good as most: where the two-sample model itself is wrong
        # (drag in a sand bed) the offsets would absorb its error (measured on
        # noise-free sand_target: air velocity error 0.08 m/s with those
        # samples, the test's 0.01 without)
        fine &= red <= JOINT_MISFIT * np.nanmedian(red[fine]) if fine.any() else fine
        good = np.flatnonzero(fine)
        if good.size >= 8:
            o, xj = joint_offsets(pb, x, good, float(cfg.graph.offset_prior))
            pb.z = np.where(usable, pb.z - o[None], 0.0)
            starts = x.copy()
            starts[good] = xj
            for idx, (xi, ci, fi, wi) in run_chunks(functools.partial(_fit_run, pb=pb, starts=starts), fit_idx,
                                                    int(sc.chunk), int(sc.workers), progress,
                                                    "two-sample refit (joint offsets)"):
                x[idx], cov[idx], cost[idx], which[idx] = xi, ci, fi, wi
            offsets = (f"unknowns of the fit, jointly over {good.size} samples (largest "
                       f"{float(np.max(np.abs(o))):.3g} noise deviations)")
        else:
            offsets = f"none: only {good.size} well-determined samples for the joint solve"
    lo, hi = fluxfit.grown_box(shot)
    with np.errstate(invalid="ignore"):
        pstd = np.sqrt(np.einsum("nii->ni", cov[:, :3, :3]))
        valid = (np.all(np.isfinite(x), axis=1)
                 & np.all((x[:, :3] >= lo) & (x[:, :3] <= hi), axis=1)
                 & (np.max(pstd, axis=1) < sc.max_position_std))
    info = {"nm_selected": int((which == 1).sum()), "lm_selected": int((which == 2).sum()),
            "fitted_samples": int(fit_idx.size), "pretrigger_samples": ch.n_pretrigger,
            "median_cost": float(np.nanmedian(cost)) if fit_idx.size else np.nan, "auto_offsets": offsets}
    return make_track(shot, NAME, x, cov, valid, info, ch)
