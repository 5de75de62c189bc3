"""The fixed-lag smoother's samples before the filter's start (the batch
start's window, ``FilterRun.lead``) get the data up to their lag, as every
other sample does: on a linear-Gaussian model the result is the exact
fixed-lag smoother of one Kalman filter over window and record."""

import numpy as np

from magfilter.campaign import PM_X0
from magfilter.config import ModelConfig
from magfilter.estimators import filter_kernels, smoothing
from magfilter.models import state_scale, transitions


def _kalman(times, z, h, r, lo, x0, p0, qa, qd):
    """Kalman filter from ``lo``: filtered and predicted means and covariances (NaN before ``lo``)."""
    f, q = transitions(times, qa, qd)
    n = times.size
    out = [np.full((n, 12), np.nan), np.full((n, 12, 12), np.nan), np.full((n, 12), np.nan),
           np.full((n, 12, 12), np.nan)]
    x, p = x0.copy(), p0.copy()
    for k in range(lo, n):
        if k > lo:
            x, p = f[k - 1] @ x, f[k - 1] @ p @ f[k - 1].T + q[k - 1]
        out[2][k], out[3][k] = x, p
        g = np.linalg.solve(h @ p @ h.T + r, h @ p).T
        x = x + g @ (z[k] - h @ x)
        p = p - g @ h @ p
        p = 0.5 * (p + p.T)
        out[0][k], out[1][k] = x, p
    return out, f


def _run(xf, pf, xp, pp, k0):
    n = xf.shape[0]
    z = np.zeros((n, 1))
    return filter_kernels.FilterRun(xf, pf, xp, pp, z[:, 0], z[:, 0], z[:, 0], np.zeros((1, 1), int),
                                    np.arange(n) >= k0, k0)


def _rts_back(xf, pf, xp, pp, f, e, j):
    """The RTS smoother's estimate at ``j`` from the data up to ``e``."""
    xs, ps = xf[e].copy(), pf[e].copy()
    for i in range(e - 1, j - 1, -1):
        g = np.linalg.solve(pp[i + 1], f[i] @ pf[i]).T
        xs = xf[i] + g @ (xs - xp[i + 1])
        ps = pf[i] + g @ (ps - pp[i + 1]) @ g.T
    return xs, ps


def test_the_window_samples_get_the_data_up_to_their_lag():
    rng = np.random.default_rng(3)
    n, lo, k0, lag = 70, 4, 34, 9
    times = np.arange(n) / 5e4
    m = ModelConfig()
    qa, qd = float(m.q_accel), float(m.q_dipole)
    s = state_scale(PM_X0)
    h = rng.standard_normal((6, 12)) / s[None]
    r = 0.05 * np.eye(6)
    x0, p0 = PM_X0.copy(), np.diag((3 * s) ** 2)
    z = rng.standard_normal((n, 6))
    (xf, pf, xp, pp), f = _kalman(times, z, h, r, lo, x0, p0, qa, qd)
    # the batch start: the window lo .. k0 - 1 smoothed on its own data, its RTS gains
    wrun = _run(xf[:k0], pf[:k0], xp[:k0], pp[:k0], lo)
    win = [_rts_back(xf, pf, xp, pp, f, k0 - 1, j) for j in range(lo, k0)]
    xl, pl = np.array([w[0] for w in win]), np.array([w[1] for w in win])
    run = _run(np.where(np.arange(n)[:, None] >= k0, xf, np.nan),
               np.where(np.arange(n)[:, None, None] >= k0, pf, np.nan), xp, pp, k0)
    run.lead = (lo, xl, pl, smoothing.window_gains(wrun, times[:k0], qa, qd, lo))
    x, p = smoothing.fixed_lag_smooth(run, times, qa, qd, lag)
    for j in range(k0 - 1 - lag, k0 + 3):
        xs, ps = _rts_back(xf, pf, xp, pp, f, min(j + lag, n - 1), j)
        assert np.allclose(x[j] / s, xs / s, rtol=0, atol=1e-7), j
        assert np.allclose(p[j] / np.outer(s, s), ps / np.outer(s, s), rtol=0, atol=1e-7), j
    # before the lag: nothing published; the window's samples moved (the data after k0 reach them)
    assert np.all(np.isnan(x[:k0 - 1 - lag]))
    assert np.max(np.abs((x[k0 - 3] - xl[k0 - 3 - lo]) / s)) > 1e-3
