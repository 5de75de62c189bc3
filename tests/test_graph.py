"""The GTSAM factor graph: linear cross-check, accuracy, faults, calibration, causality."""

import gtsam
import numpy as np
import pytest
from conftest import small_shot

from magfilter.estimators import run_method
from magfilter.estimators.graph import EVIDENCE_TOL, X, _motion_factor, optimise
from magfilter.evaluate import array_region, track_errors
from magfilter.io import write_shot, write_track


def _kalman_rts(x0, p0, f, q, h, r, zs):
    """Textbook linear Kalman filter and RTS smoother (the independent reference)."""
    n = len(zs)
    xf, pf, xp, pp = [], [], [], []
    x, p = x0, p0
    for k in range(n):
        if k:
            x, p = f @ x, f @ p @ f.T + q
        xp.append(x)
        pp.append(p)
        s = h @ p @ h.T + r
        kg = p @ h.T @ np.linalg.inv(s)
        x = x + kg @ (zs[k] - h @ x)
        p = (np.eye(len(x)) - kg @ h) @ p
        xf.append(x)
        pf.append(p)
    xs, ps = [None] * n, [None] * n
    xs[-1], ps[-1] = xf[-1], pf[-1]
    for k in range(n - 2, -1, -1):
        c = pf[k] @ f.T @ np.linalg.inv(pp[k + 1])
        xs[k] = xf[k] + c @ (xs[k + 1] - xp[k + 1])
        ps[k] = pf[k] + c @ (ps[k + 1] - pp[k + 1]) @ c.T
    return np.array(xs), np.array(ps)


def test_batch_graph_equals_rts_on_a_linear_gaussian_model():
    rng = np.random.default_rng(0)
    n = 60
    f = np.eye(12)
    f[0:3, 3:6] = f[6:9, 9:12] = 0.1 * np.eye(3)
    q = 0.01 * np.eye(12) + 0.001
    h = rng.normal(size=(7, 12))
    r = np.diag(rng.uniform(0.5, 2.0, 7))
    x0, p0 = np.zeros(12), np.eye(12)
    xs_true = [rng.multivariate_normal(x0, p0)]
    for _ in range(n - 1):
        xs_true.append(f @ xs_true[-1] + rng.multivariate_normal(np.zeros(12), q))
    zs = [h @ x + rng.multivariate_normal(np.zeros(7), r) for x in xs_true]
    xr, pr = _kalman_rts(x0, p0, f, q, h, r, zs)

    g = gtsam.NonlinearFactorGraph()
    g.add(gtsam.PriorFactorVector(X(0), x0, gtsam.noiseModel.Gaussian.Covariance(p0)))
    for k in range(n):
        if k:
            g.add(_motion_factor(k - 1, f, q))

        def err(this, values, H, k=k):
            if H is not None:
                H[0] = h
            return h @ values.atVector(X(k)) - zs[k]

        g.add(gtsam.CustomFactor(gtsam.noiseModel.Gaussian.Covariance(r), [X(k)], err))
    vals = gtsam.Values()
    for k in range(n):
        vals.insert(X(k), np.full(12, 5.0))
    vals, info = optimise(g, vals, [(X(k), 12) for k in range(n)])
    marg = gtsam.Marginals(g, vals)
    xg = np.array([vals.atVector(X(k)) for k in range(n)])
    pg = np.array([marg.marginalCovariance(X(k)) for k in range(n)])
    assert np.max(np.abs(xg - xr)) < 1e-8 * np.abs(xr).max()
    assert np.max(np.abs(pg - pr)) < 1e-8 * np.abs(pr).max()
    assert info["iterations"] <= 6


@pytest.fixture(scope="module")
def sand(sand_shot):
    return sand_shot


@pytest.fixture(scope="module")
def sand_rts(sand_track):
    return sand_track("rts")


@pytest.fixture(scope="module")
def sand_graph(sand_track):
    """The graph's default track of ``sand`` (``sand_track``'s: its arrays read-only, its dicts each test's own)."""
    return sand_track("graph")


def held_noise(tr) -> dict:
    """The configuration holding the graph's process noise at what the default graph ``tr`` chose by maximum
    marginal likelihood (its drag-law white acceleration and moment noise): the graphs below skip the
    likelihood walks (each several graph solves; test_graph_matches_rts_and_passes_the_contract checks the
    walks) and compare the robust loss or the calibration alone, on the clean shot's noise."""
    assert "maximum marginal likelihood" in tr.info["auto_drag_q_accel"], tr.info["auto_drag_q_accel"]
    return {"graph": {"drag_q_select": "fixed", "q_dipole_select": "fixed", "drag_q_accel": tr.info["q_accel"]},
            "model": {"q_dipole": tr.info["q_dipole"]}}


def test_graph_matches_rts_and_passes_the_contract(sand, sand_rts, sand_graph, tmp_path, checker):
    tr = sand_graph
    g, r = track_errors(sand, tr), track_errors(sand, sand_rts)
    assert g["n_valid"] == g["n_region"]
    assert g["pos_rmse_mm"] < 1.15 * r["pos_rmse_mm"]
    assert tr.info["iterations"] >= 1 and tr.info["final_error"] <= tr.info["initial_error"]
    # a point dipole with the drag law as its motion model: auto chooses the
    # moment's noise by the likelihood too (it used to keep the configured
    # 1e10 on every point dipole; benchmarks/results/mechanics.md)
    assert "drag_c2" in tr.info and "maximum marginal likelihood" in tr.info["auto_q_dipole"]
    assert tr.info["q_dipole_tried"].size >= 2 and np.all(tr.info["q_dipole_log_evidence"] <= EVIDENCE_TOL)
    write_shot(sand, tmp_path / "s.h5")
    write_track(tr, tmp_path / "t.h5")
    assert checker(tmp_path / "s.h5", tmp_path / "t.h5").returncode == 0


def test_robust_graph_resists_dead_coil_spikes_and_gaps(sand, sand_graph):
    """Two graphs of the faulted shot, the noise held at the clean graph's (:func:`held_noise`)."""
    clean = track_errors(sand, sand_graph)["pos_rmse_mm"]
    held = held_noise(sand_graph)
    shot = small_shot("sand_target", noise=0.001)
    box = np.flatnonzero(array_region(shot))
    rng = np.random.default_rng(2)
    shot.voltage[:, 4] = 0.0                                      # a dead channel
    burst = rng.choice(box[:-3], 4, replace=False)[:, None] + np.arange(3)       # 3-sample bursts:
    shot.voltage[burst.ravel(), 13] += 80 * shot.noise_std[13]                   # not one-sample spikes
    shot.voltage[box[20]:box[40], 20:23] = np.nan                 # a gap in one sensor
    robust = track_errors(shot, run_method(shot, "graph", held))["pos_rmse_mm"]
    plain = track_errors(shot, run_method(shot, "graph", {**held, "graph": {**held["graph"], "robust": "none"}}))
    plain = plain["pos_rmse_mm"]
    assert robust < 2.0 * clean
    assert robust < plain


def test_self_calibration_recovers_offsets_and_gains(sand_graph):
    """Two graphs of the shot with gain and offset errors, the noise held at the clean graph's
    (:func:`held_noise`)."""
    held = held_noise(sand_graph)
    shot = small_shot("sand_target", noise=0.001)
    rng = np.random.default_rng(4)
    c = len(shot.coils)
    gains = 1 + rng.uniform(-0.05, 0.05, c)
    offsets = rng.normal(0.0, 5.0, c) * shot.noise_std
    shot.voltage = shot.voltage * gains + offsets
    plain = run_method(shot, "graph", held)
    cal = run_method(shot, "graph", {**held, "graph": {**held["graph"], "calibrate": True}})
    est = cal.info["gain_estimate"]
    # a common factor of every gain is the moment's magnitude over again (the
    # voltages see only their product, which the gain prior alone pins): the
    # data determine the gains relative to each other
    rel, true_rel = est / np.mean(est), gains / np.mean(gains)
    assert np.sqrt(np.mean((rel - true_rel) ** 2)) < 0.3 * np.sqrt(np.mean((true_rel - 1) ** 2))
    m_est = np.linalg.norm(cal.state[:, 6:9], axis=1) * np.mean(est)
    m_true = np.linalg.norm(shot.truth[:, 6:9], axis=1) * np.mean(gains)
    k = np.flatnonzero(cal.valid)
    assert np.median(np.abs(m_est[k] / m_true[k] - 1)) < 0.3 * np.sqrt(np.mean((gains - 1) ** 2))
    # the pre-trigger offsets remove most of each offset; the graph's estimate is what is left
    from magfilter.preprocess import analyse_channels

    left = offsets - analyse_channels(shot).offset
    assert np.all(np.abs(cal.info["offset_estimate_V"] - left) < 4 * cal.info["offset_std_V"] + 1e-12)
    assert track_errors(shot, cal)["pos_rmse_mm"] < track_errors(shot, plain)["pos_rmse_mm"]


def test_fixed_lag_is_causal_with_its_lag(sand):
    lag = 2e-4
    # the channel polarity check reads the whole record: off for a strict causality test
    cfg = {"graph": {"lag": lag}, "health": {"polarity_check": False}}
    a = run_method(sand, "fixedlag", cfg)
    shot = small_shot("sand_target", noise=0.001)
    k = int(np.flatnonzero(array_region(shot))[60])
    shot.voltage[k:] += 5 * shot.noise_std          # change every sample from k on
    b = run_method(shot, "fixedlag", cfg)
    dt = np.median(np.diff(shot.time))
    before = np.flatnonzero(a.valid & (shot.time < shot.time[k] - lag - dt))
    after = np.flatnonzero(a.valid & (shot.time > shot.time[k]))
    assert np.array_equal(a.state[before], b.state[before])
    assert not np.allclose(a.state[after], b.state[after])
    e = track_errors(sand, a)
    assert e["n_valid"] == e["n_region"]


def test_poncelet_acceleration_jacobians_match_finite_differences():
    from magfilter.estimators.graph import poncelet_acceleration

    v, c = np.array([700.0, 12.0, -30.0]), np.array([3e4, 0.47])
    a, dv, dc = poncelet_acceleration(v, c)
    s = np.linalg.norm(v)
    assert np.allclose(a, -(c[0] + c[1] * s * s) * v / s)
    for i in range(3):
        h = np.zeros(3)
        h[i] = 1e-3
        num = (poncelet_acceleration(v + h, c)[0] - poncelet_acceleration(v - h, c)[0]) / 2e-3
        assert np.allclose(dv[:, i], num, rtol=1e-7, atol=1e-9 * np.abs(a).max())
    for i, step in enumerate((1.0, 1e-5)):
        h = np.zeros(2)
        h[i] = step
        num = (poncelet_acceleration(v, c + h)[0] - poncelet_acceleration(v, c - h)[0]) / (2 * step)
        assert np.allclose(dc[:, i], num, rtol=1e-8)


def test_drag_motion_factor_jacobians_and_zero_drag_limit():
    """The drag factor's whitened Jacobians against central differences of its
    whitened error, and with c = 0 it is the constant-velocity factor."""
    from magfilter.estimators.graph import DRAG, DRAG_SCALE, _drag_motion_factor, _scaled_dynamics

    rng = np.random.default_rng(3)
    dt = 1e-5
    sa = np.r_[np.full(3, 1e-4), np.full(3, 0.5), np.full(3, 1e-3), np.full(3, 5.0)] * rng.uniform(0.5, 2, 12)
    sb = sa * rng.uniform(0.8, 1.2, 12)
    f, q = _scaled_dynamics(dt, 1e6, 1e10, sa, sb)
    fac = _drag_motion_factor(0, f, q, dt, 0.7, sa, sb)
    x0 = np.r_[0.1, 0.0, 0.0, 700.0, 5.0, -3.0, 2.0, 0.1, 0.0, 0.0, 10.0, 0.0]
    vals = gtsam.Values()
    vals.insert(X(0), x0 / sa)
    vals.insert(X(1), (x0 + np.r_[700 * dt, 0, 0, -2.0, 0, 0, np.zeros(6)]) / sb)
    vals.insert(DRAG, np.array([3e4, 0.47]) / DRAG_SCALE)
    a, _ = fac.linearize(vals).jacobian()
    col = 0
    for key, dim in ((X(0), 12), (X(1), 12), (DRAG, 2)):
        for i in range(dim):
            up, dn = gtsam.Values(vals), gtsam.Values(vals)
            h = np.zeros(dim)
            h[i] = 1e-4
            up.update(key, vals.atVector(key) + h)
            dn.update(key, vals.atVector(key) - h)
            num = (fac.whitenedError(up) - fac.whitenedError(dn)) / 2e-4
            assert np.allclose(a[:, col], num, rtol=1e-5, atol=1e-6 * (np.abs(a).max() + 1))
            col += 1
    vals.update(DRAG, np.zeros(2))
    plain = _motion_factor(0, f, q)
    assert np.allclose(fac.whitenedError(vals), plain.whitenedError(vals), atol=1e-12)


def test_inside_fractions_at_the_planes_and_at_rest():
    from magfilter.estimators.graph import inside_fractions

    x = np.array([-0.6, -0.5, -0.4, 0.0, 0.4, 0.5, 0.6])
    speed = np.array([700, 700, 690, 600, 500, 480, 480.0])
    frac = inside_fractions(x, speed, -0.45, 0.45, 10.0)
    assert np.allclose(frac, [0.0, 0.5, 1.0, 1.0, 0.5, 0.0])
    speed[3:] = 0.0        # at rest from sample 3: no law
    assert np.allclose(inside_fractions(x, speed, -0.45, 0.45, 10.0), [0.0, 0.5, 0.0, 0.0, 0.0, 0.0])


def test_pretrigger_offsets_are_variables_with_their_prior():
    """The pre-trigger mean of n samples is off by about 1/sqrt(n) noise
    deviations: the graph's offset variables (prior that wide) estimate what
    is left, inside their bands, and are tighter than the prior."""
    from magfilter.preprocess import analyse_channels

    shot = small_shot("sand_target", noise=0.001, seed=5)
    tr = run_method(shot, "graph")
    ch = analyse_channels(shot)
    assert "pre-trigger's prior" in tr.info["auto_calibration"]
    left = -ch.offset                       # the simulated offsets are 0
    est, sd = tr.info["offset_estimate_V"], tr.info["offset_std_V"]
    prior = ch.noise_pretrigger / np.sqrt(ch.n_pretrigger)
    assert np.all(sd < prior) and np.all(sd > 0)
    assert np.all(np.abs(est - left) < 4 * sd)
    # and they are the better estimate of the offsets than the pre-trigger's own
    assert np.sqrt(np.mean((est - left) ** 2)) < np.sqrt(np.mean(left ** 2))
    fixed = run_method(shot, "graph", {"graph": {"pretrigger_offsets": "fixed"}})
    assert "offset_estimate_V" not in fixed.info


def test_jerk_dynamics_is_the_exact_white_jerk_discretisation():
    """F and Q of the white-jerk model against Van Loan's matrix exponential of
    the continuous (p, v, a) system, in scaled states; the moment block is the
    filters' own."""
    from scipy.linalg import expm

    from magfilter.estimators.graph import ACC_SCALE, jerk_dynamics
    from magfilter.models import scaled_dynamics

    rng = np.random.default_rng(4)
    dt, qj, qd = 2e-5, 3e12, 1e10
    sa = np.r_[np.full(3, 1e-4), np.full(3, 0.5), np.full(3, 1e-3), np.full(3, 5.0)] * rng.uniform(0.5, 2, 12)
    sb = sa * rng.uniform(0.8, 1.2, 12)
    f, q = jerk_dynamics(dt, qj, qd, sa, sb)
    ac = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [0.0, 0.0, 0.0]])
    gq = np.zeros((3, 3))
    gq[2, 2] = qj
    vl = expm(np.block([[-ac, gq], [np.zeros((3, 3)), ac.T]]) * dt)
    f_si = vl[3:, 3:].T
    q_si = f_si @ vl[:3, 3:]
    for i in range(3):
        idx = [i, 3 + i, 12 + i]
        s_a = np.array([sa[i], sa[3 + i], ACC_SCALE])
        s_b = np.array([sb[i], sb[3 + i], ACC_SCALE])
        np.testing.assert_allclose(f[np.ix_(idx, idx)], f_si * s_a[None] / s_b[:, None], rtol=1e-10)
        np.testing.assert_allclose(q[np.ix_(idx, idx)], q_si / np.outer(s_b, s_b), rtol=1e-8)
    f12, q12 = scaled_dynamics(dt, 0.0, qd, sa, sb)
    np.testing.assert_array_equal(f[6:12, 6:12], f12[6:12, 6:12])
    np.testing.assert_array_equal(q[6:12, 6:12], q12[6:12, 6:12])
    assert np.all(np.linalg.eigvalsh(q) > 0)


def test_white_jerk_graph_estimates_the_deceleration_with_bands():
    """``[graph] motion = "white_jerk"``: the acceleration is the graph's own
    variable, written as the track's acceleration with its marginal std; inside
    the target its mean is the law's within 10 % and the truth lies within its
    band on most interior samples (it cannot follow the jumps at the planes)."""
    from magfilter.scenario import load_scenario, simulate

    sc = load_scenario("sand_poncelet")
    shot = simulate(sc, noise=0.001, seed=3)
    tr = run_method(shot, "graph", {"graph": {"motion": "white_jerk", "q_jerk": 1e13,
                                              "q_dipole_select": "likelihood"}})
    assert "acceleration variables" in tr.info["auto_acceleration_window"]
    assert tr.info["q_jerk"] == 1e13 and tr.info["auto_drag_model"].startswith("none")
    # the noise walks do not run with white jerk, and the track says so (they
    # used to be skipped silently)
    assert "q_dipole_select = likelihood is not applied" in tr.info["auto_q_dipole"]
    assert "not applied" in tr.info["auto_drag_q_accel"] and "q_dipole_tried" not in tr.info
    assert tr.info["q_dipole"] == 1e10
    x = shot.truth
    s = np.linalg.norm(x[:, 3:6], axis=1)
    inside = np.flatnonzero((x[:, 0] > sc.entry_x) & (x[:, 0] < sc.exit_x) & tr.valid)
    inner = inside[10:-10]
    truth = -(sc.c0 + sc.drag * s[inner] ** 2)
    a, sd = tr.acceleration[inner, 0], tr.acceleration_std[inner, 0]
    assert np.all(np.isfinite(sd)) and np.all(sd > 0)
    assert abs(np.mean(a) / np.mean(truth) - 1) < 0.1
    assert np.mean(np.abs(a - truth) < 1.96 * sd) > 0.8
    with pytest.raises(Exception, match="two motion models"):
        run_method(shot, "graph", {"graph": {"motion": "white_jerk", "drag_model": "poncelet"}})


def _chain_graph(zs, r, x0, p0, times, q, scale):
    """A linear chain of the graph's own motion factors (scaled states) with
    every state measured directly (noise ``r``, SI), its prior ``(x0, p0)``."""
    from magfilter.estimators.graph import _scaled_dynamics

    ss = np.outer(scale, scale)
    g = gtsam.NonlinearFactorGraph()
    g.add(gtsam.PriorFactorVector(X(0), x0 / scale, gtsam.noiseModel.Gaussian.Covariance(p0 / ss)))
    for k in range(len(zs)):
        if k:
            f, qq = _scaled_dynamics(times[k] - times[k - 1], *q, scale, scale)
            g.add(_motion_factor(k - 1, f, qq))
        g.add(gtsam.PriorFactorVector(X(k), zs[k] / scale, gtsam.noiseModel.Gaussian.Covariance(r / ss)))
    vals = gtsam.Values()
    for k in range(len(zs)):
        vals.insert(X(k), zs[k] / scale)
    vals, _ = optimise(g, vals, [(X(k), 12) for k in range(len(zs))])
    return g, vals


def _dense_loglik(f, qq, zs, r, x0, p0, scale):
    """The log likelihood of a linear chain's measurements ``zs`` (one
    12-vector a step, noise ``r``, start ``x0``, ``p0``), with the step's
    transition ``f`` and process noise ``qq``, from the dense joint
    covariance (the reference for the graph's evidence)."""
    n = len(zs)
    d = np.diag(1.0 / scale)
    fs, qs, ps, rs = d @ f @ np.linalg.inv(d), d @ qq @ d, d @ p0 @ d, d @ r @ d
    t = np.zeros((12 * n, 12 * n))
    for k in range(n):
        for j in range(k + 1):
            t[12 * k:12 * k + 12, 12 * j:12 * j + 12] = np.linalg.matrix_power(fs, k - j)
    blocks = np.zeros((12 * n, 12 * n))
    blocks[:12, :12] = ps
    for k in range(1, n):
        blocks[12 * k:12 * k + 12, 12 * k:12 * k + 12] = qs
    cov = t @ blocks @ t.T + np.kron(np.eye(n), rs)
    mean = np.concatenate([np.linalg.matrix_power(fs, k) @ (x0 / scale) for k in range(n)])
    res = np.concatenate(zs) / np.tile(scale, n) - mean
    return -0.5 * (np.linalg.slogdet(cov)[1] + res @ np.linalg.solve(cov, res))


def _simulated_chain(n, q, seed):
    from magfilter.models import scaled_dynamics, state_scale

    rng = np.random.default_rng(seed)
    dt = 1e-5
    times = np.arange(n) * dt
    x0 = np.r_[0.0, 0.0, 0.0, 500.0, 2.0, -1.0, 2.0, 0.1, 0.0, 0.0, 50.0, 0.0]
    p0 = np.diag(np.r_[np.full(3, 1e-6), np.full(3, 1.0), np.full(3, 1e-4), np.full(3, 1e2)])
    r = np.diag(np.r_[np.full(3, 1e-6 ** 2), np.full(3, 0.5 ** 2), np.full(3, 1e-5 ** 2), np.full(3, 10.0 ** 2)])
    f, qq = scaled_dynamics(dt, *q)
    xs = [x0 + rng.multivariate_normal(np.zeros(12), p0)]
    for _ in range(n - 1):
        xs.append(f @ xs[-1] + rng.multivariate_normal(np.zeros(12), qq))
    zs = [x + rng.multivariate_normal(np.zeros(12), r) for x in xs]
    return times, zs, r, x0, p0, state_scale(x0)


def test_log_evidence_differences_equal_the_dense_marginal_likelihood():
    """On a linear-Gaussian chain the Laplace evidence is exact: its changes
    with the process noise equal those of the dense Gaussian likelihood of
    all the measurements (the constant it leaves out does not depend on q)."""
    from magfilter.estimators.graph import log_evidence
    from magfilter.models import scaled_dynamics

    n = 20
    times, zs, r, x0, p0, scale = _simulated_chain(n, (1e5, 1e9), 1)

    def dense(q):
        return _dense_loglik(*scaled_dynamics(1e-5, *q), zs, r, x0, p0, scale)

    qs = [(1e5, 1e9), (1e4, 1e9), (1e7, 1e9), (1e5, 1e8), (1e5, 1e11)]
    ev = [log_evidence(*_chain_graph(zs, r, x0, p0, times, q, scale), times, q) for q in qs]
    ref = [dense(q) for q in qs]
    got, want = np.array(ev) - ev[0], np.array(ref) - ref[0]
    assert np.max(np.abs(want)) > 5.0            # the values of q are told apart
    assert np.allclose(got, want, rtol=1e-6, atol=1e-4)


def test_select_noise_finds_the_process_noise_that_made_the_data():
    """Maximum marginal likelihood over decades picks the white acceleration
    and the moment's noise a chain was simulated with, walking up or down
    from where it starts."""
    from magfilter.estimators.graph import log_evidence, select_noise

    times, zs, r, x0, p0, scale = _simulated_chain(300, (1e5, 1e9), 2)

    def at(which, other):
        def solve_at(q, warm):
            qq = (q, other) if which == 0 else (other, q)
            return log_evidence(*_chain_graph(zs, r, x0, p0, times, qq, scale), times, qq), qq
        return solve_at

    for start, walked in ((1e3, [1e3, 1e2, 1e4, 1e5, 1e6]), (1e7, [1e7, 1e6, 1e5, 1e4])):
        q, tried, best = select_noise(at(0, 1e9), start, 1.0, 1e8)
        assert q == pytest.approx(1e5) and best == (q, 1e9)
        assert [t for t, _ in tried] == pytest.approx(walked)
    q, _, _ = select_noise(at(1, 1e5), 1e11, 1e6, 1e14)
    assert q == pytest.approx(1e9)


def test_select_noise_walks_to_the_peak_and_stops_at_the_bound():
    from magfilter.estimators.graph import select_noise

    calls = []

    def peak(at):
        def solve_at(q, warm):
            calls.append(q)
            return -(np.log10(q) - at) ** 2, q
        return solve_at

    assert select_noise(peak(3.0), 1.0, 1e-2, 1e6)[0] == pytest.approx(1e3)
    assert select_noise(peak(3.0), 1e6, 1e-2, 1e6)[0] == pytest.approx(1e3)
    calls.clear()
    q, tried, _ = select_noise(peak(-5.0), 1e2, 1.0, 1e6)
    assert q == pytest.approx(1.0) and min(calls) == pytest.approx(1.0)   # never below the bound
    assert [t for t, _ in tried] == pytest.approx([1e2, 1e1, 1.0])
    # a configured value outside the grid starts the walk at the nearest bound
    # (it used to stay where it was, reported as the likelihood's choice)
    assert select_noise(peak(3.0), 1e-5, 1e-2, 1e6)[0] == pytest.approx(1e3)
    assert select_noise(peak(3.0), 1e9, 1e-2, 1e6)[0] == pytest.approx(1e3)


def test_select_noise_warm_starts_from_the_best_accepted_value():
    """Every solve after the first is handed the result of the best value
    accepted so far, never that of a value the walk rejected (it used to
    warm-start from the last value tried)."""
    from magfilter.estimators.graph import select_noise

    seen = []

    def solve_at(q, warm):
        seen.append((q, warm))
        return -(np.log10(q) - 3.0) ** 2, q

    q, tried, best = select_noise(solve_at, 1.0, 1e-2, 1e6)
    assert q == pytest.approx(1e3) and best == q
    # tried: 1 (start), 0.1 (rejected), 10, 100, 1000, 1e4 (rejected)
    assert [t for t, _ in seen] == pytest.approx([1.0, 0.1, 10.0, 100.0, 1e3, 1e4])
    assert [w for _, w in seen] == [None, 1.0, 1.0, 10.0, 100.0, 1e3]


def test_select_noise_refines_between_the_decades():
    """With ``refine`` the walk's bracket is narrowed by parabolic steps in
    log q: a maximum between two decades is found within 0.05 decades (the
    grid alone returns the nearest decade, 0.4 decades off), and at a bound
    (no bracket) nothing more is solved."""
    from magfilter.estimators.graph import select_noise

    def peak(at):
        def solve_at(q, warm):
            x = np.log10(q) - at
            return -x ** 2 - 0.3 * x ** 3 * (x < 0), q      # not a parabola below the peak
        return solve_at

    assert select_noise(peak(7.6), 1e10, 1e6, 1e14)[0] == pytest.approx(1e8)
    q, tried, best = select_noise(peak(7.6), 1e10, 1e6, 1e14, refine=2)
    assert abs(np.log10(q) - 7.6) < 0.05 and best == q and len(tried) <= 6
    q, tried, _ = select_noise(peak(5.0), 1e8, 1e6, 1e14, refine=2)
    assert q == pytest.approx(1e6) and len(tried) == 3


def test_select_noise_refined_on_a_chain_between_decades():
    """On a simulated chain whose white acceleration lies between two
    decades (3e5), the refined choice is nearer the truth than the decade
    grid's."""
    from magfilter.estimators.graph import log_evidence, select_noise

    times, zs, r, x0, p0, scale = _simulated_chain(300, (3e5, 1e9), 4)

    def solve_at(q, warm):
        qq = (q, 1e9)
        return log_evidence(*_chain_graph(zs, r, x0, p0, times, qq, scale), times, qq), qq

    grid = select_noise(solve_at, 1e3, 1.0, 1e8)[0]
    fine = select_noise(solve_at, 1e3, 1.0, 1e8, refine=2)[0]
    assert abs(np.log10(fine / 3e5)) < abs(np.log10(grid / 3e5)) and abs(np.log10(fine / 3e5)) < 0.25


def test_drag_factor_position_is_second_order_exact():
    """The drag factor's position step integrates an acceleration linear over
    the interval exactly, so on Poncelet's closed form (c0 = 0) its position
    residual falls as dt^4 (the trapezoid's fell as dt^3)."""
    from magfilter.estimators.graph import DRAG, DRAG_SCALE, _drag_motion_factor, _scaled_dynamics

    v0, c2 = 760.0, 0.47
    one = np.ones(12)

    def residual(dt):
        t = np.array([0.0, dt])
        v = v0 / (1 + c2 * v0 * t)
        x = np.log1p(c2 * v0 * t) / c2
        f, q = _scaled_dynamics(dt, 1e6, 1e10, one, one)
        fac = _drag_motion_factor(0, f, q, dt, 1.0, one, one)
        vals = gtsam.Values()
        for k in range(2):
            vals.insert(X(k), np.r_[x[k], 0, 0, v[k], 0, 0, 2.0, 0, 0, 0, 0, 0])
        vals.insert(DRAG, np.array([0.0, c2]) / DRAG_SCALE)
        return fac.unwhitenedError(vals)

    big, small = residual(2e-5), residual(1e-5)
    assert abs(big[0]) / abs(small[0]) > 14.0
    assert abs(big[3]) / abs(small[3]) > 7.0       # the velocity's trapezoid: third order


def _axis_chain(n, q_axes, q_dipole, seed):
    """:func:`_simulated_chain` with one white-acceleration density per axis."""
    from magfilter.estimators.graph import _scaled_dynamics

    times, _, r, x0, p0, scale = _simulated_chain(2, (1e5, q_dipole), seed)
    rng = np.random.default_rng(seed)
    f, qq = _scaled_dynamics(times[1] - times[0], np.asarray(q_axes, float), q_dipole, None, None)
    xs = [x0 + rng.multivariate_normal(np.zeros(12), p0)]
    for _ in range(n - 1):
        xs.append(f @ xs[-1] + rng.multivariate_normal(np.zeros(12), qq))
    zs = [x + rng.multivariate_normal(np.zeros(12), r) for x in xs]
    return np.arange(n) * (times[1] - times[0]), zs, r, x0, p0, scale


def test_per_axis_q_accel_is_each_axis_block_and_its_evidence_is_exact():
    """``[graph] q_accel_select = axis``'s motion noise: axis i's (position,
    velocity) block is the scalar model's at ``q_accel[i]``, the moment's
    untouched, and the Laplace evidence's changes with the per-axis values
    equal those of the dense Gaussian likelihood (as for one value)."""
    from magfilter.estimators.graph import _scaled_dynamics, log_evidence, motion_log_det
    from magfilter.models import scaled_dynamics

    sa, sb = np.linspace(0.5, 2.0, 12), np.linspace(1.5, 0.7, 12)
    f3, q3 = _scaled_dynamics(2e-5, np.array([1e3, 1e6, 1e8]), 1e9, sa, sb)
    for i, qa in enumerate((1e3, 1e6, 1e8)):
        f1, q1 = scaled_dynamics(2e-5, qa, 1e9, sa, sb)
        idx = np.ix_([i, i + 3], [i, i + 3])
        assert np.allclose(q3[idx], q1[idx], rtol=1e-12) and np.allclose(f3, f1)
    assert np.allclose(q3[6:, 6:], q1[6:, 6:], rtol=1e-12)
    times = np.arange(5) * 2e-5
    assert motion_log_det(times, np.full(3, 1e5), 1e9) == pytest.approx(motion_log_det(times, 1e5, 1e9), rel=1e-12)

    n = 20
    times, zs, r, x0, p0, scale = _axis_chain(n, (1e7, 1e4, 1e5), 1e9, 3)

    def dense(q):
        return _dense_loglik(*_scaled_dynamics(1e-5, q[0], q[1], None, None), zs, r, x0, p0, scale)

    qs = [(np.array(v, float), 1e9) for v in ((1e5, 1e5, 1e5), (1e7, 1e4, 1e5), (1e3, 1e5, 1e8), (1e6, 1e6, 1e4))]
    ev = [log_evidence(*_chain_graph(zs, r, x0, p0, times, q, scale), times, q) for q in qs]
    ref = [dense(q) for q in qs]
    got, want = np.array(ev) - ev[0], np.array(ref) - ref[0]
    assert np.max(np.abs(want)) > 5.0
    assert np.allclose(got, want, rtol=1e-6, atol=1e-4)


def test_per_axis_walk_finds_each_axis_white_acceleration():
    """One walk per axis (as ``_choose_noise`` does for ``q_accel_select =
    axis``) finds the three densities a chain was simulated with, decades
    apart, to within half a decade."""
    from magfilter.estimators.graph import log_evidence, select_noise

    truth = np.array([1e7, 1e3, 1e5])
    times, zs, r, x0, p0, scale = _axis_chain(400, truth, 1e9, 4)
    qa = np.full(3, 1e5)
    for axis in range(3):
        def solve_at(q, warm, axis=axis):
            qq = (np.where(np.arange(3) == axis, q, qa), 1e9)
            return log_evidence(*_chain_graph(zs, r, x0, p0, times, qq, scale), times, qq), None
        qa[axis] = select_noise(solve_at, qa[axis], 1.0, 1e9, refine=2)[0]
    assert np.all(np.abs(np.log10(qa / truth)) < 0.5), qa


def test_graph_chooses_each_axis_white_acceleration_and_says_so():
    """``[graph] q_accel_select = axis`` on a free flight (straight_yaw,
    no drag law): one walk per axis from the configured 1e6, each axis's
    value the best of what it tried, the three in ``q_accel_axes`` (their
    geometric mean in ``q_accel``) and the choice in ``auto_q_accel`` and
    ``auto_q``; on this straight pass the data ask for far less than 1e6."""
    shot = small_shot("straight_yaw", noise=0.001, rate=20_000.0, seed=1)
    tr = run_method(shot, "graph", {"graph": {"q_accel_select": "axis"}, "seed": {"workers": 1}})
    qa = tr.info["q_accel_axes"]
    assert qa.shape == (3,) and np.all(qa < 1e5) and np.all(qa >= 1e1)
    assert tr.info["q_accel"] == pytest.approx(float(np.exp(np.mean(np.log(qa)))))
    for axis, q in zip("xyz", qa):
        tried, ev = tr.info[f"q_accel_tried_{axis}"], tr.info[f"q_accel_log_evidence_{axis}"]
        assert tried[0] == pytest.approx(1e6)           # each axis walks from the configured value
        assert q in tried and np.all(ev <= EVIDENCE_TOL) and tried.size >= 2
    assert "per axis" in tr.info["auto_q_accel"] and "q_accel_select = axis" in tr.info["auto_q"]
    assert track_errors(shot, tr)["n_valid"] > 0
