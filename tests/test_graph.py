"""The GTSAM factor graph: linear cross-check, accuracy, faults, calibration, causality."""

import gtsam
import numpy as np
import pytest
from conftest import small_shot

from magfilter.estimators import run_method
from magfilter.estimators.graph import X, _motion_factor, optimise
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
def sand():
    return small_shot("sand_target", noise=0.001)


@pytest.fixture(scope="module")
def sand_rts(sand):
    return run_method(sand, "rts")


def test_graph_matches_rts_and_passes_the_contract(sand, sand_rts, tmp_path, checker):
    tr = run_method(sand, "graph")
    g, r = track_errors(sand, tr), track_errors(sand, sand_rts)
    assert g["n_valid"] == g["n_region"]
    assert g["pos_rmse_mm"] < 1.15 * r["pos_rmse_mm"]
    assert tr.info["iterations"] >= 1 and tr.info["final_error"] <= tr.info["initial_error"]
    write_shot(sand, tmp_path / "s.h5")
    write_track(tr, tmp_path / "t.h5")
    assert checker(tmp_path / "s.h5", tmp_path / "t.h5").returncode == 0


def test_robust_graph_resists_dead_coil_spikes_and_gaps(sand):
    clean = track_errors(sand, run_method(sand, "graph"))["pos_rmse_mm"]
    shot = small_shot("sand_target", noise=0.001)
    box = np.flatnonzero(array_region(shot))
    rng = np.random.default_rng(2)
    shot.voltage[:, 4] = 0.0                                      # a dead channel
    burst = rng.choice(box[:-3], 4, replace=False)[:, None] + np.arange(3)       # 3-sample bursts:
    shot.voltage[burst.ravel(), 13] += 80 * shot.noise_std[13]                   # not one-sample spikes
    shot.voltage[box[20]:box[40], 20:23] = np.nan                 # a gap in one sensor
    robust = track_errors(shot, run_method(shot, "graph"))["pos_rmse_mm"]
    plain = track_errors(shot, run_method(shot, "graph", {"graph": {"robust": "none"}}))["pos_rmse_mm"]
    assert robust < 2.0 * clean
    assert robust < plain


def test_self_calibration_recovers_offsets_and_gains():
    shot = small_shot("sand_target", noise=0.001)
    rng = np.random.default_rng(4)
    c = len(shot.coils)
    gains = 1 + rng.uniform(-0.05, 0.05, c)
    offsets = rng.normal(0.0, 5.0, c) * shot.noise_std
    shot.voltage = shot.voltage * gains + offsets
    plain = run_method(shot, "graph")
    cal = run_method(shot, "graph", {"graph": {"calibrate": True}})
    est = cal.info["gain_estimate"]
    assert np.sqrt(np.mean((est - gains) ** 2)) < 0.3 * np.sqrt(np.mean((gains - 1) ** 2))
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
