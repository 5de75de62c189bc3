"""The compiled predict and iterated update against the algebra they implement.

The kernels are written for speed (no allocation, all columns of a triangular
solve at once); these tests hold them to the textbook forms to rounding, one
sample at a time, on the priors of a real filter pass.
"""

import warnings

import numpy as np
from conftest import small_shot
from scipy.linalg import solve_triangular

from magfilter.config import as_config
from magfilter.estimators import filter_kernels, kalman
from magfilter.estimators.causal_kernel import cv_predict
from magfilter.estimators.seed import initial_state
from magfilter.models import dynamics_kernel, state_scale
from magfilter.physics import measurement_params
from magfilter.preprocess import analyse_channels


def _pass():
    shot = small_shot("sand_target")
    cfg = as_config(None)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ch = analyse_channels(shot)
        init = initial_state(shot, cfg)[:3]
    run = kalman.run_filter(shot, cfg.model.q_accel, cfg.model.q_dipole, init, ch)
    return shot, cfg, ch, init, run


def _rel(a, ref):
    sd = np.sqrt(np.abs(np.diag(ref)))
    return np.max(np.abs(a - ref) / np.outer(sd, sd))


def test_predict_is_f_p_ft_plus_q():
    shot, cfg, _, init, run = _pass()
    scale = state_scale(init[1])
    fm, qm = np.empty((12, 12)), np.empty((12, 12))
    xo, po, tmp = np.empty(12), np.empty((12, 12)), np.empty((12, 12))
    ks = np.arange(init[0] + 1, shot.n_samples, 37)
    assert ks.size > 5
    for k in ks:
        dt = shot.time[k] - shot.time[k - 1]
        dynamics_kernel(dt, cfg.model.q_accel, cfg.model.q_dipole, scale, scale, fm, qm)
        x, p = run.x[k - 1] / scale, run.p[k - 1] / np.outer(scale, scale)
        kalman._predict(x, p, fm, qm, xo, po, tmp)
        assert np.max(np.abs(xo - fm @ x) / np.sqrt(np.diag(fm @ p @ fm.T + qm))) < 1e-12
        ref = fm @ p @ fm.T + qm
        assert _rel(po, ref) < 1e-12
        assert np.array_equal(po, po.T)


def test_the_running_filters_predict_is_the_general_one():
    """causal_kernel.cv_predict (the structure of F and Q used, nothing formed) against
    dynamics_kernel + _predict: the covariance and the mean to a few ulp (equal to the bit
    on the development host; the kernels compiled without fastmath since session 14,
    the tolerance kept for a CPU whose libm differs), on a filter pass's posteriors and on steps of zero length."""
    shot, cfg, _, init, run = _pass()
    scale = state_scale(init[1])
    fm, qm, tmp = np.empty((12, 12)), np.empty((12, 12)), np.empty((12, 12))
    xo, po, xc, pc = np.empty(12), np.empty((12, 12)), np.empty(12), np.empty((12, 12))
    ks = np.arange(init[0] + 1, shot.n_samples, 7)
    assert ks.size > 20
    for k in ks:
        x, p = run.x[k - 1] / scale, run.p[k - 1] / np.outer(scale, scale)
        for dt in (shot.time[k] - shot.time[k - 1], 0.0):
            dynamics_kernel(dt, cfg.model.q_accel, cfg.model.q_dipole, scale, scale, fm, qm)
            kalman._predict(x, p, fm, qm, xo, po, tmp)
            cv_predict(dt, cfg.model.q_accel, cfg.model.q_dipole, scale, x, p, xc, pc, tmp)
            assert np.all(np.abs(pc - po) <= 4.0 * np.spacing(np.abs(po)))
            assert np.all(np.abs(xc - xo) <= 4.0 * np.spacing(np.abs(xo)))


def test_iterated_update_posterior_is_l_m_inverse_lt_and_the_joseph_form():
    shot, cfg, ch, init, run = _pass()
    scale = state_scale(init[1])
    sens = shot.coils.sensitivity / ch.noise
    params = measurement_params(shot.coils.position, shot.coils.axis, sens)
    z, usable = kalman.whiten(shot, ch)
    ws = kalman._work(z.shape[1])
    xo, po = np.empty(12), np.empty((12, 12))
    ks = np.arange(init[0], shot.n_samples, 41)
    assert ks.size > 5
    checked = 0
    for n_iter in (1, 3):
        for k in ks:
            xp = run.x_prior[k] / scale
            pp = run.p_prior[k] / np.outer(scale, scale)
            if not usable[k].all():
                continue
            checked += 1
            zk = np.ascontiguousarray(z[k])
            mk = np.ones(z.shape[1], bool)
            rej = np.zeros(z.shape[1], bool)
            kalman.iekf_update(filter_kernels.DIPOLE, params, filter_kernels.NO_SOURCE, zk, mk, xp, pp, scale, 0.0, np.inf, n_iter, xp,
                               xo, po, rej, ws)
            # the square-root form from the kernel's own factors: P = B^T B, U B = L^T
            b = solve_triangular(ws.um, ws.lo.T, lower=True)
            assert _rel(po, b.T @ b) < 1e-12
            assert np.array_equal(po, po.T)
            if n_iter == 1:
                # one step from the prior mean is the EKF: Joseph form on the Jacobian there
                h, jac = np.empty(z.shape[1]), np.empty((z.shape[1], 12))
                filter_kernels.measure(filter_kernels.DIPOLE, xp, scale, params, filter_kernels.NO_SOURCE, np.empty(12), h, jac)
                s = jac @ pp @ jac.T + np.eye(z.shape[1])
                kg = np.linalg.solve(s, jac @ pp).T
                ikh = np.eye(12) - kg @ jac
                ref_p = ikh @ pp @ ikh.T + kg @ kg.T
                ref_x = xp + kg @ (zk - h)
                assert np.max(np.abs(xo - ref_x) / np.sqrt(np.diag(ref_p))) < 1e-8
                assert _rel(po, ref_p) < 1e-8
    assert checked > 10
