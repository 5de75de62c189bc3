"""Penetration mechanics: the joint posterior of the smoothers, acceleration
with its std, and the Poncelet fit, against independent references."""

from __future__ import annotations

import warnings
from types import SimpleNamespace

import numpy as np
import pytest
from conftest import sand_stop_shot

from magfilter import mechanics as mech
from magfilter.models import process_noise, transition


def _linear_problem(n: int = 14, seed: int = 0):
    """A linear-Gaussian 12-state problem: prior, the models' F and Q, and
    noisy linear measurements of the positions and moments."""
    rng = np.random.default_rng(seed)
    times = np.cumsum(np.r_[0.0, rng.uniform(0.8, 1.2, n - 1)]) * 0.01
    h = np.zeros((6, 12))
    h[:3, :3] = np.eye(3)
    h[3:, 6:9] = np.eye(3)
    r = np.diag(rng.uniform(0.5, 2.0, 6)) * 1e-4
    x0, p0 = np.zeros(12), np.eye(12) * 0.1
    qa, qd = 3.0, 2.0
    z = rng.standard_normal((n, 6)) * 0.01
    return times, h, r, x0, p0, qa, qd, z


def _kalman(times, h, r, x0, p0, qa, qd, z):
    """Textbook linear Kalman filter + RTS smoother (the reference path)."""
    n = times.size
    xs, ps, xp, pp = (np.zeros((n, 12)), np.zeros((n, 12, 12)), np.zeros((n, 12)), np.zeros((n, 12, 12)))
    x, p = x0.copy(), p0.copy()
    for k in range(n):
        if k:
            f = transition(times[k] - times[k - 1])
            x, p = f @ x, f @ p @ f.T + process_noise(times[k] - times[k - 1], qa, qd)
        xp[k], pp[k] = x, p
        s = h @ p @ h.T + r
        kg = p @ h.T @ np.linalg.inv(s)
        x = x + kg @ (z[k] - h @ x)
        p = (np.eye(12) - kg @ h) @ p
        xs[k], ps[k] = x, 0.5 * (p + p.T)
    run = SimpleNamespace(x=xs, p=ps, x_prior=xp, p_prior=pp, k0=0)
    from magfilter.estimators.smoothing import rts_smooth

    sx, sp = rts_smooth(run, times, qa, qd)
    return run, sx, sp


def _dense_posterior(times, h, r, x0, p0, qa, qd, z):
    """The joint posterior of all samples by one dense information matrix:
    the independent reference for every cross-covariance."""
    n = times.size
    info = np.zeros((12 * n, 12 * n))
    vec = np.zeros(12 * n)
    blk = lambda k: slice(12 * k, 12 * k + 12)  # noqa: E731
    pi = np.linalg.inv(p0)
    info[blk(0), blk(0)] += pi
    vec[blk(0)] += pi @ x0
    ri = np.linalg.inv(r)
    for k in range(n):
        info[blk(k), blk(k)] += h.T @ ri @ h
        vec[blk(k)] += h.T @ ri @ z[k]
        if k:
            f = transition(times[k] - times[k - 1])
            qi = np.linalg.inv(process_noise(times[k] - times[k - 1], qa, qd))
            a = np.hstack([-f, np.eye(12)])
            idx = np.r_[np.arange(12 * (k - 1), 12 * k), np.arange(12 * k, 12 * k + 12)]
            info[np.ix_(idx, idx)] += a.T @ qi @ a
    cov = np.linalg.inv(info)
    return cov @ vec, cov, info


def test_rts_chain_cross_covariances_equal_the_dense_posterior():
    prob = _linear_problem()
    run, sx, sp = _kalman(*prob)
    mean, cov, _ = _dense_posterior(*prob)
    n = prob[0].size
    np.testing.assert_allclose(sx.ravel(), mean, atol=1e-9)
    chain = mech.rts_chain(run, prob[0], sx, sp)
    cv = mech.lag_covariances(chain, n - 1, slice(0, 12))
    for lag in (0, 1, 3, n - 1):
        for i in range(0, n - lag, 3):
            ref = cov[12 * i:12 * i + 12, 12 * (i + lag):12 * (i + lag) + 12]
            np.testing.assert_allclose(cv[lag, i], ref, rtol=1e-6, atol=1e-9 * np.abs(ref).max())


def test_rts_smooth_mean_alone_and_its_covariance_apart_are_the_same_numbers():
    # trajectory_smooth smooths a pass's mean alone and its covariance only once the pass is
    # accepted: the same numbers as the joint recursion
    from magfilter.estimators.smoothing import rts_covariance, rts_gains, rts_smooth

    prob = _linear_problem()
    run, _, _ = _kalman(*prob)
    qa, qd = prob[5], prob[6]
    times = prob[0]
    # the joint recursion as rts_smooth wrote it before session 9 (the reference)
    g = rts_gains(run, times, qa, qd)
    xs, ps = run.x.copy(), run.p.copy()
    for k in range(times.shape[0] - 2, run.k0 - 1, -1):
        gain = g[k - run.k0]
        xs[k] = run.x[k] + gain @ (xs[k + 1] - run.x_prior[k + 1])
        pk = run.p[k] + gain @ (ps[k + 1] - run.p_prior[k + 1]) @ gain.T
        ps[k] = 0.5 * (pk + pk.T)
    x_only, none = rts_smooth(run, times, qa, qd, covariance=False)
    assert none is None and np.array_equal(x_only, xs)
    assert np.array_equal(rts_covariance(run, g), ps)
    x_both, p_both = rts_smooth(run, times, qa, qd)
    assert np.array_equal(x_both, xs) and np.array_equal(p_both, ps)


def test_backward_extension_chain_equals_the_dense_error_covariance():
    """A filter that starts late (sample k0) is smoothed forward and its
    samples before k0 filled in by a filter run backward from the smoothed
    state at k0 (``trajectory.extend_backward``).  The chain through both
    (``mechanics.rts_chain(..., backward=trajectory.backward_gains(...))``) gives
    every cross-covariance of the estimates' errors, built here by
    propagating each error explicitly (the backward run's ``e = (I - K H)
    (F e' + w) - K v`` from the smoothed errors, whose joint is the dense
    posterior) under time reversal's signs, across the junction at k0 and
    into the forward part.  Before session 16 the chain started at k0 and
    the drag law had no samples before it (a late start: none)."""
    from magfilter.estimators.trajectory import REVERSE, backward_gains

    times, h, r, _, _, qa, qd, z = _linear_problem(n=14, seed=5)
    n, k0 = times.size, 6
    rev = np.diag(REVERSE)
    # the forward part: smoothed from k0 (its dense posterior: the smoothed errors' joint)
    x0, p0 = np.zeros(12), np.eye(12) * 0.1
    sub, sx, sp = _kalman(times[k0:], h, r, x0, p0, qa, qd, z[k0:])
    _, c_fwd, _ = _dense_posterior(times[k0:], h, r, x0, p0, qa, qd, z[k0:])
    nan = np.full((k0, 12, 12), np.nan)
    fwd = SimpleNamespace(k0=k0, p=np.r_[nan, sub.p], p_prior=np.r_[nan, sub.p_prior])
    x, p = np.r_[np.zeros((k0, 12)), sx], np.r_[nan, sp]
    # the backward run: reversed time (samples n-1 .. 0), y = R x, z = H x = (H R) y
    rtime = -times[::-1]
    hr = h @ rev
    s0 = n - k0                              # reversed index of k0 - 1
    y, py = rev @ sx[0], rev @ sp[0] @ rev
    pb, pbp = np.full((n, 12, 12), np.nan), np.full((n, 12, 12), np.nan)
    dim = 12 * (n - k0) + 12 * k0 + 6 * k0
    err = np.zeros((n, 12, dim))             # each estimate's error (record's signs) in the base variables
    for k in range(k0, n):
        err[k][:, 12 * (k - k0):12 * (k - k0) + 12] = np.eye(12)
    base = [c_fwd]
    ey = rev @ err[k0]
    col = 12 * (n - k0)
    for j, s in enumerate(range(s0, n)):
        dt = rtime[s] - rtime[s - 1]
        f, q = transition(dt), process_noise(dt, qa, qd)
        y, py = f @ y, f @ py @ f.T + q
        pbp[s] = py
        kg = py @ hr.T @ np.linalg.inv(hr @ py @ hr.T + r)
        zk = z[n - 1 - s]
        y, py = y + kg @ (zk - hr @ y), (np.eye(12) - kg @ hr) @ py
        pb[s] = py = 0.5 * (py + py.T)
        w = np.zeros((12, dim))
        w[:, col + 12 * j:col + 12 * j + 12] = np.eye(12)
        v = np.zeros((6, dim))
        v[:, col + 12 * k0 + 6 * j:col + 12 * k0 + 6 * j + 6] = np.eye(6)
        ey = (np.eye(12) - kg @ hr) @ (f @ ey + w) - kg @ v
        err[n - 1 - s] = rev @ ey
        x[n - 1 - s], p[n - 1 - s] = rev @ y, rev @ py @ rev
    base += [process_noise(rtime[s] - rtime[s - 1], qa, qd) for s in range(s0, n)] + [r] * k0
    sigma = np.zeros((dim, dim))
    o = 0
    for b in base:
        sigma[o:o + b.shape[0], o:o + b.shape[0]] = b
        o += b.shape[0]
    flat = err.reshape(12 * n, dim)
    ref = flat @ sigma @ flat.T
    gain = backward_gains(SimpleNamespace(p=pb, p_prior=pbp), rtime, s0)
    assert gain.shape == (k0, 12, 12)
    chain = mech.rts_chain(fwd, times, x, p, backward=gain)
    assert chain.ok.all()
    np.testing.assert_allclose(chain.p[:k0], ref.reshape(n, 12, n, 12)[np.arange(k0), :, np.arange(k0)],
                               rtol=1e-6, atol=1e-9)
    cv = mech.lag_covariances(chain, n - 1, slice(0, 12))
    for lag in (1, 2, 5, n - 1):
        for i in range(0, n - lag):
            blk = ref[12 * i:12 * i + 12, 12 * (i + lag):12 * (i + lag) + 12]
            np.testing.assert_allclose(cv[lag, i], blk, rtol=1e-6, atol=1e-8 * np.abs(blk).max())
    # without the extension's gains the chain starts at the filter's
    assert not mech.rts_chain(fwd, times, x, p).ok[:k0].any()


def test_information_chain_equals_the_dense_inverse():
    prob = _linear_problem(seed=3)
    _, cov, info = _dense_posterior(*prob)
    n = prob[0].size
    diag = np.stack([info[12 * k:12 * k + 12, 12 * k:12 * k + 12] for k in range(n)])
    off = np.stack([info[12 * k:12 * k + 12, 12 * k + 12:12 * k + 24] for k in range(n - 1)])
    p, gain = mech.information_chain(diag, off)
    chain = mech.Chain(prob[0], np.zeros((n, 12)), p, gain, np.ones(n, bool))
    cv = mech.lag_covariances(chain, n - 1, slice(0, 12))
    for lag in (0, 1, 5):
        for i in range(0, n - lag, 4):
            ref = cov[12 * i:12 * i + 12, 12 * (i + lag):12 * (i + lag) + 12]
            np.testing.assert_allclose(cv[lag, i], ref, rtol=1e-6, atol=1e-9 * np.abs(ref).max())


def _dense_with_unknowns(times, h, r, x0, p0, qa, qd, z, e, sig_g):
    """The dense joint posterior of the states and shot-wide unknowns ``g``
    that enter every measurement as ``e @ g`` (offsets), prior ``0 +- sig_g``:
    the states' block of its inverse, and ``g``'s."""
    n, ng = times.size, e.shape[1]
    _, _, info_x = _dense_posterior(times, h, r, x0, p0, qa, qd, z)
    info = np.zeros((12 * n + ng, 12 * n + ng))
    info[:12 * n, :12 * n] = info_x
    ri = np.linalg.inv(r)
    info[12 * n:, 12 * n:] = np.diag(1.0 / sig_g ** 2) + n * e.T @ ri @ e
    for k in range(n):
        info[12 * k:12 * k + 12, 12 * n:] = h.T @ ri @ e
        info[12 * n:, 12 * k:12 * k + 12] = e.T @ ri @ h
    cov = np.linalg.inv(info)
    return cov[:12 * n, :12 * n], cov[12 * n:, 12 * n:]


def _speed_covariance(cv: np.ndarray, m: int) -> np.ndarray:
    """drag_law's joint covariance of the x velocities (flight along x)."""
    cov = np.empty((m, m))
    for lag in range(m):
        c = cv[lag, : m - lag, 0, 0]
        cov[np.arange(m - lag), np.arange(lag, m)] = c
        cov[np.arange(lag, m), np.arange(m - lag)] = c
    return cov


def test_rts_chain_with_shot_wide_unknowns_equals_the_dense_posterior():
    """trajectory_smooth's offsets (or shape) are shot-wide unknowns: its
    covariance is the RTS recursion's plus ``S sigma S^T`` (FilterRun.consider).
    The chain built from them gives every cross-covariance of the dense joint
    posterior, and the speeds' joint covariance is positive definite.  Before
    session 10 the chain paired those full marginals with the filter's gains
    alone: the cross-covariances missed the unknowns' part (and, on sand_stop
    eight seed 8, the speeds' covariance was indefinite)."""
    prob = _linear_problem(n=14, seed=4)
    times, h, r, x0, p0, qa, qd, z = prob
    n = times.size
    rng = np.random.default_rng(9)
    e = rng.standard_normal((6, 3)) * 1e-2
    sig_g = np.array([0.5, 1.0, 2.0])
    ref, sigma = _dense_with_unknowns(*prob, e, sig_g)
    run, sx, sp = _kalman(*prob)               # the pass conditional on the unknowns
    # the smoothed mean's response to g: the smoother of the data -e @ g, from a zero prior mean
    resp = np.stack([_kalman(times, h, r, np.zeros(12), p0, qa, qd, np.tile(-e[:, j], (n, 1)))[1]
                     for j in range(3)], axis=2)
    run.consider = (resp, sigma)
    full = sp + resp @ sigma @ np.swapaxes(resp, 1, 2)
    chain = mech.rts_chain(run, times, sx, full)
    cv = mech.lag_covariances(chain, n - 1, slice(0, 12))
    for lag in (0, 1, 4, n - 1):
        for i in range(0, n - lag, 3):
            blk = ref[12 * i:12 * i + 12, 12 * (i + lag):12 * (i + lag) + 12]
            np.testing.assert_allclose(cv[lag, i], blk, rtol=1e-6, atol=1e-8 * np.abs(blk).max())
    np.testing.assert_allclose(mech._cross_cov(chain, 2, 9), ref[24:36, 108:120], rtol=1e-6,
                               atol=1e-8 * np.abs(ref[24:36, 108:120]).max())
    vel = mech.lag_covariances(chain, n - 1)
    assert np.linalg.eigvalsh(_speed_covariance(vel, n)).min() > 0


def _assert_chain_is(chain, ref, g, key, scale, atol):
    """The chain's cross-covariances at lags 0, 1, 4 and n - 1 equal the
    dense joint ``ref`` (``atol`` relative to each block's largest), and its
    marginals gtsam's own (Bayes tree) marginals of the linear graph ``g``."""
    import gtsam

    n = chain.p.shape[0]
    cv = mech.lag_covariances(chain, n - 1, slice(0, 12))
    for lag in (0, 1, 4, n - 1):
        for i in range(0, n - lag, 3):
            blk = ref[12 * i:12 * i + 12, 12 * (i + lag):12 * (i + lag) + 12]
            np.testing.assert_allclose(cv[lag, i], blk, rtol=1e-6, atol=atol * np.abs(blk).max())
    bt = g.eliminateMultifrontal(function=gtsam.EliminateQR)
    for k in (0, 5, n - 1):
        np.testing.assert_allclose(chain.p[k], bt.marginalCovariance(key(k)) * np.outer(scale[k], scale[k]),
                                   rtol=1e-6, atol=1e-9 * np.abs(chain.p[k]).max())


def test_graph_chain_with_shot_wide_variables_equals_the_dense_posterior():
    """A gtsam linear graph with a shot-wide variable in every measurement
    factor (the graph's offsets, or the drag law in its motion factors): the
    chain carries its part by the Schur complement, so its cross-covariances
    and marginals are the dense joint posterior's (before session 10 the chain
    was conditional on it, and the graph's drag-law path paired the full
    marginals with the conditional gains)."""
    gtsam = pytest.importorskip("gtsam")
    times, h, r, x0, p0, qa, qd, z = prob = _linear_problem(n=10, seed=7)
    n = times.size
    rng = np.random.default_rng(10)
    e = rng.standard_normal((6, 2)) * 1e-2
    sig_g = np.array([0.3, 3.0])
    ref, _ = _dense_with_unknowns(*prob, e, sig_g)
    key = lambda k: gtsam.symbol("x", k)  # noqa: E731
    gkey = gtsam.symbol("o", 0)
    unit = lambda d: gtsam.noiseModel.Unit.Create(d)  # noqa: E731
    white = lambda c: np.linalg.cholesky(np.linalg.inv(c)).T  # noqa: E731
    scale = np.exp(np.random.default_rng(8).uniform(-3, 3, (n, 12)))
    g = gtsam.GaussianFactorGraph()
    w0 = white(p0)
    g.add(gtsam.JacobianFactor(key(0), w0 * scale[0], w0 @ x0, unit(12)))
    g.add(gtsam.JacobianFactor(gkey, np.diag(1.0 / sig_g), np.zeros(2), unit(2)))
    wr = white(r)
    for k in range(n):
        g.add(gtsam.JacobianFactor(key(k), wr @ h * scale[k], gkey, wr @ e, wr @ z[k], unit(6)))
        if k:
            f = transition(times[k] - times[k - 1])
            wq = white(process_noise(times[k] - times[k - 1], qa, qd))
            g.add(gtsam.JacobianFactor(key(k - 1), -wq @ f * scale[k - 1], key(k), wq * scale[k], np.zeros(12),
                                       unit(12)))
    chain = mech.graph_chain(g, key, 0, n, scale, times, np.zeros((n, 12)), {int(gkey): 2})
    _assert_chain_is(chain, ref, g, key, scale, 1e-8)
    assert np.linalg.eigvalsh(_speed_covariance(mech.lag_covariances(chain, n - 1), n)).min() > 0


def test_gls_fit_refuses_an_indefinite_covariance():
    """An indefinite 'covariance' is an assembly error: gls_fit raises (it
    used to clip the eigenvalues, which made near-zero intervals), drag_law
    warns and leaves the law's intervals NaN; a covariance singular to
    rounding is still fitted."""
    t = np.arange(40) * 2e-5
    th = np.array([760.0, 3e4, 0.47])
    s0 = mech.poncelet_speed(t, 0.0, *th)
    lag = np.abs(np.subtract.outer(np.arange(40), np.arange(40)))
    good = 0.05 ** 2 * 0.9 ** lag
    w, vec = np.linalg.eigh(good)
    bad = (vec * np.r_[-0.2 * w[-1], w[1:]]) @ vec.T
    with pytest.raises(mech.IndefiniteCovariance, match="indefinite"):
        mech.gls_fit(t, s0, bad, 0.0, th)
    # rank-deficient by one direction, negative only by rounding: fitted
    low = (vec * np.r_[-1e-13 * w[-1], w[1:]]) @ vec.T
    got, cov, _ = mech.gls_fit(t, s0, low, 0.0, th * 1.01)
    np.testing.assert_allclose(got, th, rtol=1e-6)
    # drag_law on a chain whose gains exceed what its marginals allow (|J| > 1: not a covariance)
    c0, c2 = 3e4, 0.47
    tt, x = _law_track(c0, c2)
    chain = _ar_chain(tt, x, 1.0, 0.9)
    chain.gain[:] = np.diag(np.r_[[0.9] * 3, [1.3] * 3, [0.9] * 6])
    valid = np.ones(tt.size, bool)
    with pytest.warns(RuntimeWarning, match="indefinite"):
        m, _ = mech.drag_law(chain, np.zeros((tt.size, 3)), valid, -0.45, 0.45)
    assert np.isnan(m["c0_std"]) and np.isnan(m["c2_std"]) and np.isnan(m["entry_speed_std"])
    # no value of the refused law either (it used to report the straight-line start as c0, c2, v0)
    assert np.isnan(m["c0"]) and np.isnan(m["c2"]) and np.isnan(m["entry_speed"]) and np.isnan(m["c0_c2_corr"])
    assert m["fit_status"].startswith("refused: ") and "indefinite" in m["fit_status"]
    # what the track itself says is kept
    assert m["exit_speed"] > 0 and np.isfinite(m["entry_speed_track"])


def test_refused_fit_writes_no_law_and_says_why(tmp_path):
    """A refused fit of a projectile that stops inside: no depth from a law
    that was not fitted, and the status survives the track file."""
    from magfilter.data import Track
    from magfilter.io import read_track, write_track

    c0, c2 = 1e5, 0.6
    chain, a, valid = _stop_chain(c0, c2)
    ok, _ = mech.drag_law(chain, a, valid, -0.45, 0.95)
    assert ok["fit_status"] == "ok" and np.isfinite(ok["penetration_depth"])
    chain.gain[:] = np.diag(np.r_[[0.9] * 3, [1.3] * 3, [0.9] * 6])
    with pytest.warns(RuntimeWarning, match="refused"):
        m, _ = mech.drag_law(chain, a, valid, -0.45, 0.95)
    assert m["stopped_inside"] == 1 and m["fit_status"].startswith("refused: ")
    assert np.isnan(m["penetration_depth"]) and np.isnan(m["penetration_depth_std"]) and np.isnan(m["c0"])
    from magfilter.data import ANGLE_NAMES

    t, x = chain.time, chain.x
    n = t.size
    tr = Track(method="rts", time=t, state=x, covariance=np.broadcast_to(np.eye(12), (n, 12, 12)).copy(),
               valid=valid, angles={a: np.zeros(n) for a in ANGLE_NAMES},
               angles_std={a: np.ones(n) for a in ANGLE_NAMES},
               mechanics=m)
    write_track(tr, tmp_path / "t.h5")
    back = read_track(tmp_path / "t.h5").mechanics
    assert back["fit_status"] == m["fit_status"] and np.isnan(back["c0"])
    # info says so, and prints no value of the law
    from magfilter.report import describe_mechanics

    lines = [ln.strip() for ln in describe_mechanics(tr)]
    assert any("refused" in ln for ln in lines)
    assert not any(ln.startswith(("c0 ", "c2 ", "entry speed", "penetration depth")) for ln in lines)
    # ... and nothing that contradicts it: no depth from the law, no NaN chi2/dof or correlation
    assert any(ln == "stopped inside the target (no exit crossing)" for ln in lines), lines
    assert not any("depth from the law" in ln or "nan" in ln for ln in lines), lines


def test_gls_fit_survives_a_start_whose_law_blows_up():
    """afrl_projectile seed 13 at 1 %: the graph's RTS chain starts 0.59 m
    inside the bed, its straight-line start accelerates the projectile
    (c2 < 0), and a trial step's law left every finite speed before the
    samples: least_squares raised "array must not contain infs or NaNs".
    The same geometry here (samples 0.9 ms after the entry, over 0.56 ms,
    speeds +- 5 m/s strongly correlated), from that start: a fit, or a refusal
    that says so, never a crash."""
    t = 0.9e-3 + np.arange(57) * 1e-5
    th = np.array([760.0, 0.0, 0.47])
    lag = np.abs(np.subtract.outer(np.arange(57), np.arange(57)))
    cov = 5.0 ** 2 * 0.9 ** lag
    # (the draw by Cholesky: the default SVD depends on the LAPACK build)
    s = mech.poncelet_speed(t, 0.0, *th) + np.random.default_rng(0).multivariate_normal(np.zeros(57), cov,
                                                                                       method="cholesky")
    # the trial law of that shot leaves every finite speed in 0.5 ms: inf, not an overflow
    assert np.isinf(mech.poncelet_speed(t, 0.0, 962.4, 2.0178e6, -2.2748)[-1])
    try:
        got, gcov, _ = mech.gls_fit(t, s, cov, 0.0, np.array([748.5, 4.74e5, -1.22]))
    except mech.UndeterminedLaw:
        return
    assert np.all(np.isfinite(got)) and np.all(np.isfinite(gcov))


def test_drag_law_refuses_a_law_extrapolated_to_the_entry():
    """The chain (the filter's pass) begins deep inside the target: the fitted
    samples start further after the entry crossing than they span, so the
    law's entry speed would be an extrapolation: refused, with NaN values."""
    c0, c2 = 0.0, 0.47
    t, x = _law_track(c0, c2)
    chain = _ar_chain(t, x, 1.0, 0.9)
    valid = np.ones(t.size, bool)
    a, _, _ = mech.acceleration(chain, valid)
    chain.ok[: int(np.argmax(x[:, 0] > 0.14))] = False
    with pytest.warns(RuntimeWarning, match="extrapolated"):
        m, _ = mech.drag_law(chain, a, valid, -0.45, 0.45)
    assert m["fit_status"].startswith("refused: ") and np.isnan(m["entry_speed"]) and np.isnan(m["c2"])
    # from 0.3 m before the exit on, the samples span longer than the gap: fitted
    chain.ok[:] = True
    chain.ok[: int(np.argmax(x[:, 0] > -0.15))] = False
    m, _ = mech.drag_law(chain, a, valid, -0.45, 0.45)
    assert m["fit_status"] == "ok" and m["c2"] == pytest.approx(c2, rel=1e-3)


def test_windowed_acceleration_variance_is_the_quadratic_form_of_the_joint():
    prob = _linear_problem(n=16, seed=5)
    run, sx, sp = _kalman(*prob)
    _, cov, _ = _dense_posterior(*prob)
    chain = mech.rts_chain(run, prob[0], sx, sp)
    hw = 3
    a, s = mech.windowed_acceleration(chain, hw)
    t = prob[0]
    for k in (0, 1, 7, 12, 15):
        idx = np.arange(max(k - hw, 0), min(k + hw, t.size - 1) + 1)
        # reference weights: the derivative at t_k of numpy's quadratic fit, one unit vector at a time
        w = np.array([np.polyval(np.polyder(np.polyfit(t[idx] - t[k], np.eye(idx.size)[j], 2)), 0.0)
                      for j in range(idx.size)])
        for c in range(3):
            rows = 12 * idx + 3 + c
            sub = cov[np.ix_(rows, rows)]
            assert s[k, c] == pytest.approx(np.sqrt(w @ sub @ w), rel=1e-6)
            assert a[k, c] == pytest.approx(w @ sx[idx, 3 + c], rel=1e-7, abs=1e-9)


def test_acceleration_windows_stop_at_the_target_planes():
    """A velocity that drops linearly between two planes: windows that do
    not cross a plane see a straight line, so the estimate is exact up to
    the planes, on both sides."""
    n = 80
    t = np.arange(n) * 1e-5
    x = np.zeros((n, 12))
    v = np.where(t < 30e-5, 700.0, 700.0 - 2e5 * (t - 30e-5))
    v = np.where(t > 60e-5, v[60], v)
    x[:, 3], x[:, 6] = v, 1.0
    x[:, 0] = np.where(np.arange(n) < 30, -1.0, np.where(np.arange(n) <= 60, 0.0, 1.0))
    chain = _ar_chain(t, x, 1.0, 0.9)
    a, s, h = mech.acceleration(chain, np.ones(n, bool), (-0.5, 0.5))
    np.testing.assert_allclose(a[30:61, 0], -2e5, rtol=1e-9)
    np.testing.assert_allclose(a[:30, 0], 0.0, atol=1e-6)
    np.testing.assert_allclose(a[61:, 0], 0.0, atol=1e-6)
    assert np.all(s[:, 0] > 0)


def test_acceleration_band_carries_the_window_bias():
    """A noise-free velocity with a cubic term: the long windows the ICI rule
    keeps (their intervals meet) are biased by it, and the chain's variance
    does not know; the band, with the window's step from the next smaller
    one, covers the truth (the chain's std alone covers none of these
    samples; mechanics.md, session 9, second part)."""
    n = 400
    t = np.arange(n) * 1e-5
    x = np.zeros((n, 12))
    c = 2e10
    x[:, 3], x[:, 6] = 500.0 - c * (t - t[-1] / 2) ** 3, 1.0
    true = -3 * c * (t - t[-1] / 2) ** 2
    chain = _ar_chain(t, x, 0.05, 0.9)
    a, s, h = mech.acceleration(chain, np.ones(n, bool))
    k = slice(40, n - 40)
    assert np.median(h[k]) >= 16
    assert np.mean(np.abs(a[k, 0] - true[k]) <= 1.96 * s[k, 0]) > 0.95
    # the chosen window's own std is smaller: the step is what covers
    hw = int(np.median(h[k]))
    _, s_h = mech.windowed_acceleration(chain, hw)
    sel = np.flatnonzero(h == hw)
    sel = sel[(sel >= 40) & (sel < n - 40)]
    assert np.all(s[sel, 0] >= s_h[sel, 0]) and np.mean(np.abs(a[sel, 0] - true[sel]) <= 1.96 * s_h[sel, 0]) < 0.5


def test_rts_q_dipole_select_auto_on_a_stop():
    """``[ukf] q_dipole_select = "auto"`` (the default since session 10): rts's
    track stops inside sand_stop's bed, so q_dipole is walked down by the
    filter's likelihood (it rises to the floor there, mechanics.md session 9);
    "fixed" keeps the configured."""
    from magfilter.estimators import run_method
    from magfilter.estimators.trajectory import RTS_Q_DIPOLE_FLOOR
    from magfilter.scenario import load_scenario, simulate

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        shot = simulate(load_scenario("sand_stop"), noise=0.001, seed=2)
        auto = run_method(shot, "rts", {"ukf": {"q_dipole_select": "auto"}})
        fixed = run_method(shot, "rts", {"ukf": {"q_dipole_select": "fixed"}})
    assert "maximum innovation likelihood" in auto.info["auto_q_dipole"]
    ll = dict(zip(auto.info["q_dipole_tried"], auto.info["q_dipole_log_likelihood"]))
    assert len(ll) >= 2 and ll[1e10] < 0            # the configured value's likelihood is below the chosen's
    assert RTS_Q_DIPOLE_FLOOR <= auto.info["q_dipole"] < 1e10
    assert fixed.info["q_dipole"] == 1e10 and "q_dipole_select = fixed" in fixed.info["auto_q_dipole"]
    # intervals, not a collapsed covariance (an indefinite chain gave c0 std 0.019 against ~170 m/s^2)
    assert auto.mechanics["stopped_inside"] == 1
    assert auto.mechanics["c0_std"] > 0.2 * fixed.mechanics["c0_std"]


def test_stop_walk_plateau_takes_the_least_wandering_moment_the_data_accept():
    """``[ukf] stop_walk = "plateau"`` (opt-in, session 19): on a stop at
    1 % the likelihood rises to ~1e6 and is flat below it; the plateau walk
    goes on below the rise walk's floor (1e8, the default's:
    test_rts_q_dipole_select_auto_on_a_stop) and takes the smallest value
    within STOP_Q_PLATEAU of the best (mechanics.md session 19).  One rts
    run of a short record, ~10 s CPU: the walk's extra filter runs are what
    is tested."""
    from magfilter.estimators import run_method
    from magfilter.estimators import trajectory as tj

    shot, _, _ = sand_stop_shot(10)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        plateau = run_method(shot, "rts", {"ukf": {"stop_walk": "plateau"}})
    q, said = plateau.info["q_dipole"], plateau.info["auto_q_dipole"]
    assert "smallest within 2 of the maximum innovation likelihood" in said and "stop_walk = plateau" in said
    assert tj.STOP_Q_DIPOLE_FLOOR <= q < tj.RTS_Q_DIPOLE_FLOOR
    ll = dict(zip(plateau.info["q_dipole_tried"], plateau.info["q_dipole_log_likelihood"]))
    assert ll[q] == 0.0 and max(ll.values()) <= tj.STOP_Q_PLATEAU          # within the margin of the best
    assert all(e < max(ll.values()) - tj.STOP_Q_PLATEAU for t, e in ll.items() if t < q)  # the smallest such
    assert plateau.mechanics["stopped_inside"] == 1 and np.isfinite(plateau.mechanics["penetration_depth_std"])


def test_poncelet_speed_matches_the_closed_form():
    v0, c0, c2 = 760.0, 3e4, 0.47
    t = np.linspace(0.0, 2e-3, 201)
    a, w = np.sqrt(c0 / c2), np.sqrt(c0 * c2)
    ref = a * np.tan(np.arctan(v0 / a) - w * t)
    np.testing.assert_allclose(mech.poncelet_speed(t, 0.0, v0, c0, c2), ref, rtol=1e-9)
    np.testing.assert_allclose(mech.poncelet_speed(t, 0.0, v0, 0.0, c2), v0 / (1 + c2 * v0 * t), rtol=1e-9)
    # stops and stays at rest
    ts = np.linspace(0.0, 0.01, 101)
    vs = mech.poncelet_speed(ts, 0.0, 500.0, 1e5, 0.6)
    assert vs[-1] == 0.0 and np.all(np.diff(vs) <= 0)


def test_penetration_depth_and_its_delta_method():
    th = np.array([500.0, 1e5, 0.6])
    d, sd = mech.penetration_depth(th, np.diag([1.0, 1e6, 1e-4]))
    assert d == pytest.approx(np.log(2.5) / 1.2, rel=1e-12)
    # the same depth by integrating the law: distance travelled until rest
    t = np.linspace(0.0, 0.005, 50001)
    v = mech.poncelet_speed(t, 0.0, *th, substeps=1)
    assert np.trapezoid(v, t) == pytest.approx(d, rel=1e-5)
    # delta method against a Monte Carlo of the parameters
    rng = np.random.default_rng(1)
    draws = rng.multivariate_normal(th, np.diag([1.0, 1e6, 1e-4]), 4000)
    mc = [mech.penetration_depth(x, np.eye(3))[0] for x in draws]
    assert sd == pytest.approx(np.std(mc), rel=0.08)


def _ar_chain(t: np.ndarray, x: np.ndarray, sigma_v: float, rho: float) -> mech.Chain:
    """A stationary chain: every marginal sigma^2 I (velocities sigma_v), J = rho I."""
    n = t.size
    sig = np.r_[[1e-4] * 3, [sigma_v] * 3, [1e-3] * 6]
    p = np.broadcast_to(np.diag(sig ** 2), (n, 12, 12)).copy()
    gain = np.broadcast_to(rho * np.eye(12), (n - 1, 12, 12)).copy()
    return mech.Chain(t, x, p, gain, np.ones(n, bool))


def _stop_chain(c0: float, c2: float) -> tuple:
    """A noise-free 500 m/s track under the law that stops inside a bed from
    -0.45 to 0.95 m: its chain, acceleration and valid mask."""
    t, x = _law_track(c0, c2, v0=500.0, exit_=0.95, n=500)
    chain = _ar_chain(t, x, 0.2, 0.9)
    valid = np.ones(t.size, bool)
    a, _, _ = mech.acceleration(chain, valid)
    return chain, a, valid


def _law_track(c0: float, c2: float, v0: float = 760.0, entry: float = -0.45, exit_: float = 0.45,
               dt: float = 1e-5, n: int = 320):
    """A noise-free straight-line trajectory with the law between the planes."""
    t = np.arange(n) * dt
    t_in = 40 * dt + 0.3 * dt
    x = np.zeros((n, 12))
    sp = np.full(n, v0)
    after = t > t_in
    sp[after] = mech.poncelet_speed(t[after], t_in, v0, c0, c2, substeps=16)
    # position: entry at t_in, then the integral of the speed (fine trapezoid)
    tf = np.linspace(t_in, t[-1], 40 * n)
    vf = mech.poncelet_speed(tf, t_in, v0, c0, c2, substeps=2)
    dist = np.r_[0.0, np.cumsum(0.5 * (vf[1:] + vf[:-1]) * np.diff(tf))]
    pos = np.where(after, entry + np.interp(t, tf, dist), entry - v0 * (t_in - t))
    inside = pos < exit_
    t_out = np.interp(exit_, entry + dist, tf)
    v_out = float(mech.poncelet_speed(np.array([t_out]), t_in, v0, c0, c2, 64)[0])
    out = ~inside
    sp[out] = v_out
    pos[out] = exit_ + v_out * (t[out] - t_out)
    x[:, 0], x[:, 3] = pos, sp
    x[:, 6] = 1.0
    return t, x


def test_noise_free_trajectory_recovers_c0_and_c2():
    c0, c2 = 3e4, 0.47
    t, x = _law_track(c0, c2)
    chain = _ar_chain(t, x, 1.0, 0.9)
    valid = np.ones(t.size, bool)
    a, s, _ = mech.acceleration(chain, valid)
    m, _ = mech.drag_law(chain, a, valid, -0.45, 0.45)
    assert m["model"] == "poncelet" and m["stopped_inside"] == 0
    assert m["c2"] == pytest.approx(c2, rel=1e-4)
    assert m["c0"] == pytest.approx(c0, rel=2e-3)
    assert m["entry_speed"] == pytest.approx(760.0, rel=1e-4)
    assert m["deflection"] == pytest.approx(0.0, abs=1e-9)
    assert -1 < m["c0_c2_corr"] < 0


def test_noise_free_stop_gives_the_law_depth():
    c0, c2 = 1e5, 0.6
    chain, a, valid = _stop_chain(c0, c2)
    m, _ = mech.drag_law(chain, a, valid, -0.45, 0.95)
    assert m["stopped_inside"] == 1 and np.isnan(m["exit_speed"])
    assert m["c2"] == pytest.approx(c2, rel=1e-3)
    assert m["penetration_depth"] == pytest.approx(np.log(2.5) / 1.2, rel=1e-3)


def test_gls_equals_the_linearised_closed_form_and_its_covariance():
    """Speeds from the law plus correlated Gaussian noise: the fit is the GLS
    solution (J^T C^-1 J)^-1 J^T C^-1 e of the linearised problem, with J by
    finite differences of the law, and the spread over draws is its covariance."""
    rng = np.random.default_rng(2)
    t = np.arange(60) * 2e-5
    th = np.array([760.0, 3e4, 0.47])
    s0 = mech.poncelet_speed(t, 0.0, *th)
    lag = np.abs(np.subtract.outer(np.arange(60), np.arange(60)))
    cov = 0.05 ** 2 * 0.9 ** lag       # small: the linearisation is then exact to 1 %
    jac = np.empty((60, 3))
    for i in range(3):
        e = np.zeros(3)
        e[i] = 1e-5 * th[i]
        jac[:, i] = (mech.poncelet_speed(t, 0.0, *(th + e)) - mech.poncelet_speed(t, 0.0, *(th - e))) / (2 * e[i])
    ci = np.linalg.inv(cov)
    ref_cov = np.linalg.inv(jac.T @ ci @ jac)
    est = []
    for _ in range(60):
        eps = rng.multivariate_normal(np.zeros(60), cov)
        got, gcov, chi2 = mech.gls_fit(t, s0 + eps, cov, 0.0, th * 1.02)
        lin = th + ref_cov @ jac.T @ ci @ eps
        assert np.all(np.abs(got - lin) <= 0.02 * np.sqrt(np.diag(ref_cov))), (got, lin)
        # the fit's Jacobian is taken at its estimate, the reference's at the truth
        np.testing.assert_allclose(gcov, ref_cov, rtol=1e-2)
        est.append(got)
    z = (np.array(est) - th) / np.sqrt(np.diag(ref_cov))
    assert np.all(np.abs(z.mean(axis=0)) < 0.5) and np.all(np.abs(z.std(axis=0) - 1) < 0.3)


def test_rts_track_writes_mechanics_that_read_back(tmp_path, request):
    from magfilter.estimators import run_method
    from magfilter.io import read_track, write_track
    from magfilter.report import describe_track
    from magfilter.scenario import load_scenario, simulate

    sc = load_scenario("sand_poncelet")
    shot = simulate(sc, noise=0.001, seed=11)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        tr = run_method(shot, "rts", None, progress=False)
    ok = tr.valid
    assert np.all(np.isfinite(tr.acceleration[ok])) and np.all(tr.acceleration_std[ok] >= 0)
    m = tr.mechanics
    for key in ("c0", "c0_std", "c2", "c2_std", "c0_c2_corr", "entry_speed", "entry_speed_std",
                "exit_speed", "exit_speed_std", "deflection", "deflection_std"):
        assert np.isfinite(m[key]), key
    assert abs(m["c2"] - 0.47) < 4 * m["c2_std"]
    assert abs(m["entry_speed"] - 760.0) < 4 * m["entry_speed_std"]
    from conftest import CHECKER

    checker = request.getfixturevalue("checker") if CHECKER.exists() else None
    path = tmp_path / "t.h5"
    write_track(tr, path)
    back = read_track(path)
    np.testing.assert_array_equal(back.acceleration, tr.acceleration)
    assert back.mechanics["c2"] == m["c2"] and back.mechanics["model"] == "poncelet"
    text = describe_track(back)
    assert "drag law" in text and "c2" in text
    from magfilter.io import write_shot

    write_shot(shot, tmp_path / "s.h5")
    if checker is not None:
        out = checker(tmp_path / "s.h5", path)
        assert out.returncode == 0, out.stdout + out.stderr


def test_graph_chain_from_gtsam_factors_equals_the_dense_posterior():
    """The same linear problem as gtsam Jacobian factors (whitened): the chain
    assembled from the linear graph matches the dense inverse, and its
    marginals match gtsam's own (Bayes tree) marginals."""
    gtsam = pytest.importorskip("gtsam")
    times, h, r, x0, p0, qa, qd, z = prob = _linear_problem(n=10, seed=7)
    _, cov, _ = _dense_posterior(*prob)
    n = times.size
    key = lambda k: gtsam.symbol("x", k)  # noqa: E731
    unit = lambda d: gtsam.noiseModel.Unit.Create(d)  # noqa: E731
    white = lambda c: np.linalg.cholesky(np.linalg.inv(c)).T  # noqa: E731  (W^T W = C^-1)
    # the variables are scaled states s_k = x_k / scale_k, as in the batch graph
    scale = np.exp(np.random.default_rng(8).uniform(-3, 3, (n, 12)))
    g = gtsam.GaussianFactorGraph()
    w0 = white(p0)
    g.add(gtsam.JacobianFactor(key(0), w0 * scale[0], w0 @ x0, unit(12)))
    wr = white(r)
    for k in range(n):
        g.add(gtsam.JacobianFactor(key(k), wr @ h * scale[k], wr @ z[k], unit(6)))
        if k:
            f = transition(times[k] - times[k - 1])
            wq = white(process_noise(times[k] - times[k - 1], qa, qd))
            g.add(gtsam.JacobianFactor(key(k - 1), -wq @ f * scale[k - 1], key(k), wq * scale[k], np.zeros(12),
                                       unit(12)))
    chain = mech.graph_chain(g, key, 0, n, scale, times, np.zeros((n, 12)))
    _assert_chain_is(chain, cov, g, key, scale, 1e-9)


def test_graph_with_the_drag_law_as_motion_model_recovers_it(tmp_path):
    """``[graph] drag_model = "poncelet"``: (c0, c2) are the graph's own
    variable; the truth lies inside their marginal bands, the law is the
    track's /mechanics and it reads back."""
    from magfilter.estimators import run_method
    from magfilter.io import read_track, write_track
    from magfilter.scenario import load_scenario, simulate

    sc = load_scenario("sand_poncelet")
    shot = simulate(sc, noise=0.001, seed=12)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        tr = run_method(shot, "graph", {"graph": {"drag_model": "poncelet", "drag_q_accel": 1e4,
                                                  "drag_q_select": "fixed"}})
    m = tr.mechanics
    assert m["model"] == "poncelet" and "drag-law variable" in tr.info["auto_mechanics"]
    # the status is the graph's law's, not the chain's fit of its speeds (which may be refused)
    assert m["fit_status"] == "ok (the graph's drag-law variable)"
    assert "poncelet inside the target" in tr.info["auto_drag_model"]
    assert tr.info["q_accel"] == 1e4 and "as configured" in tr.info["auto_drag_q_accel"]
    assert m["c0"] == tr.info["drag_c0"] and m["c2"] == tr.info["drag_c2"]
    assert 0 < m["c2_std"] < 0.1 * 0.47 and m["c0_std"] > 0
    assert abs(m["c2"] - sc.drag) < 4 * m["c2_std"]
    assert abs(m["c0"] - sc.c0) < 4 * m["c0_std"]
    assert -1 < m["c0_c2_corr"] < 0
    write_track(tr, tmp_path / "t.h5")
    assert read_track(tmp_path / "t.h5").mechanics["c2"] == m["c2"]


def test_graph_chain_with_acceleration_blocks_equals_the_dense_posterior():
    """The white-jerk model's chain: each sample's block is the state and the
    acceleration variable (two gtsam keys); the chain assembled from the linear
    graph matches the dense inverse, and the graph's QR marginal and joint
    marginal helpers match it too."""
    gtsam = pytest.importorskip("gtsam")
    from magfilter.estimators.graph import (
        ACC_SCALE,
        A,
        X,
        _jerk_motion_factor,
        jerk_dynamics,
        joint_marginal,
        marginal_qr,
    )

    rng = np.random.default_rng(11)
    n, d = 9, 15
    times = np.cumsum(np.r_[0.0, rng.uniform(0.8, 1.2, n - 1)]) * 1e-4
    scale = np.c_[np.exp(rng.uniform(-2, 2, (n, 12))), np.full((n, 3), ACC_SCALE)]
    h = np.zeros((6, d))
    h[:3, :3] = np.eye(3)
    h[3:, 6:9] = np.eye(3)
    r = np.diag(rng.uniform(0.5, 2.0, 6)) * 1e-6
    p0 = np.diag(np.r_[np.full(12, 0.1), np.full(3, 1e8)])
    z = rng.standard_normal((n, 6)) * 1e-3
    info = np.zeros((d * n, d * n))
    blk = lambda k: slice(d * k, d * k + d)  # noqa: E731
    white = lambda c: np.linalg.cholesky(np.linalg.inv(c)).T  # noqa: E731
    unit = lambda m: gtsam.noiseModel.Unit.Create(m)  # noqa: E731
    g = gtsam.GaussianFactorGraph()
    zero = gtsam.Values()
    for k in range(n):
        zero.insert(X(k), np.zeros(12))
        zero.insert(A(k), np.zeros(3))
    w0 = white(p0)
    g.add(gtsam.JacobianFactor(X(0), w0[:, :12] * scale[0, :12], A(0), w0[:, 12:] * ACC_SCALE, np.zeros(d), unit(d)))
    info[blk(0), blk(0)] += np.linalg.inv(p0)
    wr = white(r)
    ri = np.linalg.inv(r)
    for k in range(n):
        g.add(gtsam.JacobianFactor(X(k), wr @ h[:, :12] * scale[k, :12], wr @ z[k], unit(6)))
        info[blk(k), blk(k)] += h.T @ ri @ h
        if k:
            f, q = jerk_dynamics(times[k] - times[k - 1], 1e12, 1e4, np.ones(12), np.ones(12))
            # jerk_dynamics with unit state scales still scales the acceleration by ACC_SCALE
            sa = np.r_[np.ones(12), np.full(3, ACC_SCALE)]
            f_si = f * sa[:, None] / sa[None]
            q_si = q * np.outer(sa, sa)
            # the graph's own factor in the scaled variables, linearised (it is linear)
            fac = _jerk_motion_factor(k - 1, *jerk_dynamics(times[k] - times[k - 1], 1e12, 1e4, scale[k - 1, :12],
                                                            scale[k, :12]))
            g.push_back(fac.linearize(zero))
            qi = np.linalg.inv(q_si)
            blkm = np.hstack([-f_si, np.eye(d)])
            idx = np.r_[np.arange(d * (k - 1), d * k), np.arange(d * k, d * k + d)]
            info[np.ix_(idx, idx)] += blkm.T @ qi @ blkm
    cov = np.linalg.inv(info)
    dims = {int(A(k)): 3 for k in range(n)}
    chain = mech.graph_chain(g, X, 0, n, scale, times, np.zeros((n, d)), dims, aux_of=A)
    cv = mech.lag_covariances(chain, n - 1, slice(0, d))
    for lag in (0, 1, 3, n - 1):
        for i in range(0, n - lag, 2):
            ref = cov[d * i:d * i + d, d * (i + lag):d * (i + lag) + d]
            np.testing.assert_allclose(cv[lag, i], ref, rtol=1e-6, atol=1e-9 * np.abs(ref).max())
    bt = g.eliminateMultifrontal(function=gtsam.EliminateQR)
    for k in (0, 4, n - 1):
        ref = cov[d * k + 12:d * k + 15, d * k + 12:d * k + 15]
        np.testing.assert_allclose(marginal_qr(bt, A(k)) * ACC_SCALE ** 2, ref, rtol=1e-6)
    jm = joint_marginal(bt, [X(2), A(6)])
    sc = np.r_[scale[2, :12], np.full(3, ACC_SCALE)]
    ref = cov[np.ix_(np.r_[np.arange(d * 2, d * 2 + 12), np.arange(d * 6 + 12, d * 6 + 15)],
                     np.r_[np.arange(d * 2, d * 2 + 12), np.arange(d * 6 + 12, d * 6 + 15)])]
    np.testing.assert_allclose(jm * np.outer(sc, sc), ref, rtol=1e-6, atol=1e-9 * np.abs(ref).max())


def test_graph_default_drag_law_by_the_target_and_the_depth_from_its_joint():
    """``drag_model = "auto"`` (the default): the law is the graph's motion
    model on a shot through the target, not on one that stops inside (said in
    the track); with the law asked for on the stopping shot, the depth and its
    std come from the graph's entry velocity and (c0, c2), jointly, and cover
    the truth."""
    from magfilter.estimators import run_method
    from magfilter.estimators.graph import EVIDENCE_TOL
    from magfilter.scenario import load_scenario, simulate

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        sc = load_scenario("sand_poncelet")
        shot = simulate(sc, noise=0.001, seed=4)
        tr = run_method(shot, "graph")
        assert tr.info["auto_drag_model"].startswith("poncelet inside the target")
        assert tr.mechanics["c2"] == tr.info["drag_c2"]
        # the white acceleration left with the law, chosen by the likelihood and said
        assert "maximum marginal likelihood" in tr.info["auto_drag_q_accel"]
        ev = dict(zip(tr.info["drag_q_accel_tried"], tr.info["drag_q_accel_log_evidence"]))
        assert ev[tr.info["q_accel"]] == 0 and max(ev.values()) < EVIDENCE_TOL and len(ev) >= 3
        # q_dipole_select = auto: with the drag law as the motion model the moment's
        # noise is chosen by the likelihood too (mechanics.md, session 8)
        assert "maximum marginal likelihood" in tr.info["auto_q_dipole"] and tr.info["q_dipole"] < 1e10
        # inside the target the acceleration is the law's, its band covering the truth's
        k = np.flatnonzero(tr.valid & (shot.truth[:, 0] > sc.entry_x + 0.02) & (shot.truth[:, 0] < sc.exit_x - 0.02))
        assert "drag law at the graph's velocity" in tr.info["auto_acceleration_window"]
        s = np.linalg.norm(shot.truth[k, 3:6], axis=1)
        true_a = -(sc.c0 + sc.drag * s ** 2)
        assert np.mean(np.abs(tr.acceleration[k, 0] - true_a) <= 3 * tr.acceleration_std[k, 0]) > 0.9
        assert np.sqrt(np.mean((tr.acceleration[k, 0] - true_a) ** 2)) < 0.02 * np.mean(-true_a)
        sc = load_scenario("sand_stop")
        shot = simulate(sc, noise=0.001, seed=2)
        auto = run_method(shot, "graph")
        assert "stops inside" in auto.info["auto_drag_model"] and "drag_c2" not in auto.info
        # a track that stops inside: the moment's noise is chosen by the likelihood
        # (near rest a loose moment trades its magnitude for the speed; mechanics.md, session 9)
        assert "maximum marginal likelihood" in auto.info["auto_q_dipole"] and auto.info["q_dipole"] < 1e10
        # ... and the moment's magnitude over the last 20 samples before the stop
        # stays within 1 % of the truth (+1.4 to +1.9 % on 16 seeds at 1e10, +0.2 to +0.4 % at 1e8)
        k = np.flatnonzero(np.linalg.norm(shot.truth[:, 3:6], axis=1) > 0)[-1]
        mag = np.linalg.norm(auto.state[k - 20:k + 1, 6:9], axis=1) / np.linalg.norm(shot.truth[k - 20:k + 1, 6:9], axis=1)
        assert abs(np.mean(mag) - 1.0) < 0.01
        # the two noise walks pinned at what they choose on this shot (drag_q_accel
        # 1e3, q_dipole 1e8; the walks themselves are checked on sand_poncelet
        # above): the depth from the joint is what is checked here, and the
        # walks took 20 of this run's 34 s (depth and std equal to 4e-5 m)
        law = run_method(shot, "graph", {"model": {"q_dipole": 1e8},
                                         "graph": {"drag_model": "poncelet", "drag_q_select": "fixed",
                                                   "drag_q_accel": 1e3, "q_dipole_select": "fixed"}})
    m = law.mechanics
    assert m["stopped_inside"] == 1 and m["c2"] == law.info["drag_c2"]
    v0 = float(np.linalg.norm(sc.velocity))
    truth = mech.penetration_depth(np.array([v0, sc.c0, sc.drag]), np.zeros((3, 3)))[0]
    # the law's depth at the graph's own numbers, and a std wider than the one
    # that ignores the uncertainty of (c0, c2)
    d_own = mech.penetration_depth(np.array([m["entry_speed"], m["c0"], m["c2"]]), np.zeros((3, 3)))[0]
    assert m["penetration_depth"] == pytest.approx(d_own, rel=1e-12)
    only_speed = mech.penetration_depth(np.array([m["entry_speed"], m["c0"], m["c2"]]),
                                        np.diag([m["entry_speed_std"] ** 2, 0.0, 0.0]))[1]
    assert m["penetration_depth_std"] > only_speed
    assert abs(m["penetration_depth"] - truth) < 3 * m["penetration_depth_std"]
    assert m["penetration_depth_std"] < 0.02


def test_drag_law_is_physical_or_bounded(tmp_path):
    """:func:`mech.drag_law` reports a physical law (``mech.physical_law``):
    speeds that follow c0 = 3e5 m/s^2, c2 = -0.2 1/m (a law that still
    decelerates at these speeds) give a free fit with c2 < 0, so the law
    reported is the fit again with c0, c2 >= 0, c2 written as 0 at its bound
    and ``fit_status`` saying so and giving the free fit; so too a free fit
    that accelerates the projectile (refused outright before session 18, as
    ``physical=False`` still does; here the bounded fit is refused too, with
    both reasons); a physical law's fit is the free one, ``"ok"``."""
    t, x = _law_track(3e5, -0.2)
    chain = _ar_chain(t, x, 1.0, 0.9)
    valid = np.ones(t.size, bool)
    a, _, _ = mech.acceleration(chain, valid)
    m, facts = mech.drag_law(chain, a, valid, -0.45, 0.45)
    assert m["fit_status"].startswith("ok (with c0, c2 >= 0: c2 at its bound (0); the free fit's c0 = "), m
    assert "c2 = -0.2" in m["fit_status"] and "is not physical)" in m["fit_status"], m["fit_status"]
    assert m["c2"] == 0.0 and m["c0"] > 0.0 and m["c2_std"] > 0.0 and np.isfinite(m["entry_speed"])
    assert mech.physical_law(m["c0"], m["c0_std"], m["c2"])
    free, free_facts = mech.drag_law(chain, a, valid, -0.45, 0.45, physical=False)
    assert free["c2"] == pytest.approx(-0.2, rel=1e-3)
    # the facts beside the law (in memory only): the parameter at its bound, the free fit's values
    assert facts.bounded == ("c2",) and facts.free_fit["c2"] == free["c2"]
    assert facts.free_fit["c0_std"] == free["c0_std"]
    assert free_facts == mech.LawFacts() and free_facts.free_fit is None
    assert not {"bounded", "free_fit"} & set(m)
    # attach writes the law's dict (the status says it), and the file reads back
    from magfilter.data import ANGLE_NAMES, Track
    from magfilter.io import read_track, write_track

    n = t.size
    tr = mech.attach(Track(method="rts", time=t, state=chain.x, covariance=chain.p, valid=valid,
                           angles={nm: np.zeros(n) for nm in ANGLE_NAMES},
                           angles_std={nm: np.ones(n) for nm in ANGLE_NAMES}),
                     SimpleNamespace(entry_x=-0.45, exit_x=0.45), chain)
    assert tr.mechanics["fit_status"] == m["fit_status"] and not {"bounded", "free_fit"} & set(tr.mechanics)
    write_track(tr, tmp_path / "t.h5")
    assert read_track(tmp_path / "t.h5").mechanics["fit_status"] == m["fit_status"]
    # a law that accelerates the projectile (c0 = -2e5: faster inside): fitted again with c0, c2 >= 0,
    # which leaves no drag (c0 = c2 = 0, undetermined): refused with both reasons
    t, x = _law_track(-2e5, 0.2)
    chain = _ar_chain(t, x, 1.0, 0.9)
    a, _, _ = mech.acceleration(chain, valid)
    with pytest.warns(RuntimeWarning, match="with c0, c2 >= 0: "):
        m, _ = mech.drag_law(chain, a, valid, -0.45, 0.45)
    assert m["fit_status"].startswith("refused: the free fit is not physical: the law found (c0 = -2e+05"), m
    assert "accelerates the projectile" in m["fit_status"] and "; with c0, c2 >= 0: " in m["fit_status"]
    assert np.isnan(m["c0"]) and np.isnan(m["entry_speed"])
    with pytest.warns(RuntimeWarning, match="accelerates"):
        free = mech.drag_law(chain, a, valid, -0.45, 0.45, physical=False)[0]["fit_status"]
    assert free.startswith("refused: the law found") and "with c0, c2 >= 0" not in free
    t, x = _law_track(3e5, 0.2)
    chain = _ar_chain(t, x, 1.0, 0.9)
    a, _, _ = mech.acceleration(chain, valid)
    m, facts = mech.drag_law(chain, a, valid, -0.45, 0.45)
    assert m["fit_status"] == "ok" and m["c2"] == pytest.approx(0.2, rel=0.05), m
    assert facts == mech.LawFacts()


def test_graph_refuses_a_non_physical_drag_start():
    """The graph's drag variable starts from the RTS fit of the law
    (``graph._drag_setup``); a fit with c2 < 0 (seen on sand_target late 1 %
    all, seed 0: c0 = 2.9e5, c2 = -0.424) or c0 negative beyond its std is
    no physical start: the fit is made again with c0, c2 >= 0 and
    ``auto_drag_model`` says so.  Here the speeds follow c0 = 3e5 m/s^2,
    c2 = -0.2 1/m (a law that still decelerates at these speeds): the free
    fit finds it, the start is the bounded fit's (c2 at its bound 0)."""
    from types import SimpleNamespace

    from magfilter.estimators.graph import _drag_setup

    dt, c0, c2, entry, exit_ = 4e-5, 3e5, -0.2, -0.45, 0.45
    n = 120
    x, v = np.empty(n), np.empty(n)
    x[0], v[0] = -1.3, 1000.0
    for k in range(n - 1):
        xk, vk = x[k], v[k]
        for _ in range(100):
            a = -(c0 + c2 * vk ** 2) if entry < xk < exit_ else 0.0
            xk, vk = xk + vk * dt / 100, vk + a * dt / 100
        x[k + 1], v[k + 1] = xk, vk
    xs = np.zeros((n, 12))
    xs[:, 0], xs[:, 3], xs[:, 6] = x, v, 2.0
    ps = np.broadcast_to(np.eye(12) * 1e-8, (n, 12, 12)).copy()
    run = SimpleNamespace(k0=n - 1, p=ps, p_prior=ps * 2.0, consider=None)
    shot = SimpleNamespace(entry_x=entry, exit_x=exit_, n_samples=n, time=np.arange(n) * dt)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        frac, start, info = _drag_setup(shot, run, xs, ps, 0, n, back_gain=np.zeros((n - 1, 12, 12)))
    assert frac is not None, info
    text = info["auto_drag_model"]
    assert "c2 = -0.2" in text and "is not physical, refused" in text and "with c0, c2 >= 0" in text, text
    assert "c2 at its bound (0)" in text and "c0 = " in text, text        # not "c2 = 8.8e-26 +- 0.044"
    assert start[1] >= 0.0 and start[0] > 0.0, text
    assert mech.physical_law(start[0], 0.0, start[1])
    assert not mech.physical_law(-3.0, 1.0, 0.5)
    assert mech.physical_law(-0.5, 1.0, 0.5)     # negative within its std


def test_graph_c0_bound_factor_is_one_sided():
    """``[graph] drag_c0_bound = "hinge"``: the one-sided factor on the drag
    variable is flat (error and Jacobian 0) for c0 >= 0 and holds a
    solution the data pull to c0 < 0 within ``C0_BOUND_SIGMA^2`` times that
    pull of the bound (a prior at c0 = -0.5 +- 0.1, scaled: c0 rests at
    -0.5 s^2 / (s^2 + 0.01), c2 untouched)."""
    import gtsam

    from magfilter.estimators.graph import C0_BOUND_SIGMA, DRAG, _c0_bound_factor

    f = _c0_bound_factor()
    v = gtsam.Values()
    v.insert(DRAG, np.array([0.2, 1.0]))
    assert f.error(v) == 0.0
    assert np.all(f.linearize(v).jacobian()[0] == 0.0)
    v.update(DRAG, np.array([-0.2, 1.0]))
    assert f.error(v) == pytest.approx(0.5 * (0.2 / C0_BOUND_SIGMA) ** 2)
    g = gtsam.NonlinearFactorGraph()
    g.add(gtsam.PriorFactorVector(DRAG, np.array([-0.5, 1.0]), gtsam.noiseModel.Isotropic.Sigma(2, 0.1)))
    g.add(f)
    got = gtsam.LevenbergMarquardtOptimizer(g, v).optimize().atVector(DRAG)
    s2 = C0_BOUND_SIGMA ** 2
    assert got[0] == pytest.approx(-0.5 * s2 / (s2 + 0.01), rel=1e-3) and got[1] == pytest.approx(1.0)
