"""The filter's source-model path (filter_kernels.SOURCE): the compiled measurement
against physics' and the graph's, its Jacobian against finite differences,
and rts on a finite magnet against the same motion with a point dipole."""

import dataclasses
import warnings

import numpy as np
import pytest

from magfilter.config import load_config
from magfilter.estimators import filter_kernels, kalman, run_method, trajectory
from magfilter.evaluate import track_errors
from magfilter.health import channels_of
from magfilter.models import state_scale
from magfilter.scenario import load_scenario, simulate


def _shot(name="afrl_projectile", magnet=True, noise=0.001, rate=25e3):
    sc = dataclasses.replace(load_scenario(name), sample_rate=rate)
    if not magnet:
        sc = dataclasses.replace(sc, magnet=None, magnet_uniform=False)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return simulate(sc, noise=noise)


@pytest.fixture(scope="module")
def finite():
    return _shot()


def _states(shot, n=25):
    rng = np.random.default_rng(3)
    k = rng.integers(shot.n_samples // 4, 3 * shot.n_samples // 4, n)
    return np.ascontiguousarray(shot.truth[k] * (1 + 0.05 * rng.normal(size=(n, 12))))


@pytest.mark.parametrize("model", ["cylinder", "multipole", "dipole"])
def test_kernel_voltages_equal_physics_and_graph(finite, model):
    """The UKF's sigma-point call and the iterated update's call give the
    voltages of physics.Measurement, and of the graph's own measurement model
    (same source, same disc quadrature), for the same states."""
    gtsam_graph = pytest.importorskip("magfilter.estimators.graph")
    cfg = load_config(overrides={"model": {"source": model, "shape": [0.0, 0.005, 0.0, 2e-5]}})
    ch = channels_of(finite, cfg)
    states = _states(finite)
    me, info = kalman.source_model(finite, cfg, finite.truth[:, :3])
    assert me is not None and me.model == model and info["auto_disc_order"] >= 1
    code, params, src = filter_kernels.kernel_source(me, ch.noise)
    assert code == (filter_kernels.DISC_DIPOLE if model == "dipole" else filter_kernels.SOURCE)
    out = np.empty((states.shape[0], len(finite.coils)))
    filter_kernels.measure_states(code, states, params, src, out)
    ref = me.voltages(states) / ch.noise
    assert np.max(np.abs(out - ref)) <= 1e-12 * np.max(np.abs(ref))
    if model != "multipole":          # the graph estimates the multipole's shape (zero at its start)
        gme, _ = gtsam_graph._source(finite, cfg, ch, finite.truth[:, :3])
        assert gme.order == me.order
        g = gme.voltages(states)
        assert np.max(np.abs(out - g)) <= 1e-12 * np.max(np.abs(g))
    # the iterated update's call, one scaled state at a time
    scale = state_scale(states[0])
    h, jac, si = np.empty(out.shape[1]), np.empty((out.shape[1], 12)), np.empty(12)
    for i in range(3):
        filter_kernels.measure(code, states[i] / scale, scale, params, src, si, h, jac)
        assert np.max(np.abs(h - ref[i])) <= 1e-12 * np.max(np.abs(ref[i]))


@pytest.mark.parametrize("model", ["cylinder", "multipole", "dipole"])
def test_iekf_jacobian_against_finite_differences(finite, model):
    cfg = load_config(overrides={"model": {"source": model, "shape": [0.001, 0.005, 1e-4, 2e-5]}})
    ch = channels_of(finite, cfg)
    me, _ = kalman.source_model(finite, cfg, finite.truth[:, :3])
    code, params, src = filter_kernels.kernel_source(me, ch.noise)
    x = _states(finite, 2)[1]
    scale = state_scale(x)
    xs = x / scale
    c = len(finite.coils)
    h, jac, si = np.empty(c), np.empty((c, 12)), np.empty(12)
    filter_kernels.measure(code, xs, scale, params, src, si, h, jac)
    fd = np.empty((c, 12))
    hp, hm, jd = np.empty(c), np.empty(c), np.empty((c, 12))
    for j in range(12):
        e = np.zeros(12)
        e[j] = 1e-5
        filter_kernels.measure(code, xs + e, scale, params, src, si, hp, jd)
        filter_kernels.measure(code, xs - e, scale, params, src, si, hm, jd)
        fd[:, j] = (hp - hm) / 2e-5
    assert np.max(np.abs(jac - fd)) <= 1e-6 * np.max(np.abs(jac))


def test_measurement_jacobians_against_finite_differences(finite):
    """The whitened model's Jacobians that the smoother's linear pass uses
    (kalman.measurement_jacobians): ``dh/dx`` equals the iterated update's own
    (_measure), and the multipole's ``dh/dc_l`` equals central differences
    of the voltages in each coefficient."""
    cfg = load_config(overrides={"model": {"source": "multipole", "shape": [0.0, 0.005, 1e-4, 2e-5]}})
    ch = channels_of(finite, cfg)
    me, _ = kalman.source_model(finite, cfg, finite.truth[:, :3])
    xs = _states(finite, 4)
    h, jac, jp = kalman.measurement_jacobians(finite, ch, xs, me)
    code, params, src = filter_kernels.kernel_source(me, ch.noise)
    c = len(finite.coils)
    h1, j1, si = np.empty(c), np.empty((c, 12)), np.empty(12)
    for i in range(xs.shape[0]):
        filter_kernels.measure(code, xs[i], np.ones(12), params, src, si, h1, j1)
        # to rounding, not bit for bit: the kernels compiled with fastmath until
        # session 14 (the full suite's xdist workers met a last-bit difference
        # between _measure inlined in _jacobians and called on its own); the
        # tolerance is kept for inlining's own freedom
        np.testing.assert_allclose(h1, h[i], rtol=0, atol=1e-13 * np.max(np.abs(h1)))
        np.testing.assert_allclose(j1, jac[i], rtol=0, atol=1e-13 * np.max(np.abs(j1)))
    assert jp.shape == (4, c, 4)
    for q in range(4):
        step = np.zeros(4)
        step[q] = 1e-4 * 10.0 ** -q
        hp = kalman.measurement_jacobians(finite, ch, xs, me.with_shape(np.asarray(cfg.model.shape) + step))[0]
        hm = kalman.measurement_jacobians(finite, ch, xs, me.with_shape(np.asarray(cfg.model.shape) - step))[0]
        fd = (hp - hm) / (2 * step[q])
        assert np.max(np.abs(jp[:, :, q] - fd)) <= 1e-6 * np.max(np.abs(fd))


def test_disc_dipole_path_is_the_source_kernel_path(finite):
    """The point dipole over disc coils filters the same through its real
    per-point kernel (DISC_DIPOLE) as through source_kernel (SOURCE), in
    both updates."""
    cfg = load_config(overrides={"model": {"source": "dipole"}})
    ch = channels_of(finite, cfg)
    from magfilter.estimators.seed import initial_state

    k0, x0, p0 = initial_state(finite, cfg, ch)[:3]
    me, _ = kalman.source_model(finite, cfg, finite.truth[:, :3])
    code, params, src = filter_kernels.kernel_source(me, ch.noise)
    z, mask = kalman.whiten(finite, ch)
    z, mask = np.ascontiguousarray(z[k0:]), np.ascontiguousarray(mask[k0:])
    scale = state_scale(x0)
    dts = np.r_[0.0, np.diff(finite.time)][k0:]
    wm, wc, spread = kalman.merwe_weights(12, 1.0, 2.0, 0.0)
    for update in (0, 1):
        runs = []
        for model, prm in ((code, params), (filter_kernels.SOURCE, np.zeros((1, 0)))):
            out = kalman.new_outputs(z.shape[0], z.shape[1])
            kalman._run(model, prm, src, x0 / scale, p0 / np.outer(scale, scale), dts, z, mask, 1e6, 1e10, scale,
                        0.0, 6.0, update, 1, wm, wc, spread, np.zeros((0, 12)), 0, out, False)
            runs.append(out)
        a, b = runs
        assert np.allclose(a.x, b.x, rtol=1e-8, atol=1e-10)
        assert np.allclose(a.p, b.p, rtol=1e-6, atol=1e-14)


def test_rts_on_a_finite_magnet_with_its_size(finite):
    """50 x 150 mm cylinder, 0.1 % noise, size in the shot: rts within 1.2x
    of the same motion with a point dipole, with honest bands."""
    point = _shot(magnet=False)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ref = track_errors(point, run_method(point, "rts", {"model": {"source": "dipole"}}))
        tr = run_method(finite, "rts")
    e = track_errors(finite, tr)
    assert "cylinder" in tr.info["auto_source_model"] and tr.info["source_model"] == "cylinder"
    assert tr.info["auto_disc_order"] >= 1
    assert e["pos_rmse_mm"] < 1.2 * ref["pos_rmse_mm"]
    assert e["pos_coverage95"] >= 0.85


def _unsized(shot):
    return dataclasses.replace(shot, attrs={k: v for k, v in shot.attrs.items() if "magnet" not in k})


def test_rts_estimates_a_finite_magnet_s_shape_when_its_size_is_unknown(finite):
    """50 x 150 mm cylinder, 0.1 % noise, size not in the shot: with the
    default ``auto`` the score test at the dipole's solution asks for the
    multipole, the smoother estimates c_3..c_5 with the track, and rts is
    within 1.2x of the same motion with a point dipole, with honest bands;
    c_3 is the body's (L^2/4 - 3 D^2/16) within 2 % and its std; on the
    point-dipole shot the test keeps the dipole."""
    point = _shot(magnet=False)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        tp = run_method(point, "rts")
        tr = run_method(_unsized(finite), "rts")
    ref, e = track_errors(point, tp), track_errors(finite, tr)
    assert tp.info["source_model"] == "dipole" and tp.info["auto_source_model"].startswith("dipole (score test")
    assert tp.info["auto_source_score"] < tp.info["auto_source_threshold"]
    assert tr.info["source_model"] == "multipole" and tr.info["auto_source_model"].startswith("multipole (score")
    assert tr.info["auto_source_score"] > tr.info["auto_source_threshold"]
    assert e["pos_rmse_mm"] < 1.2 * ref["pos_rmse_mm"]
    assert e["pos_coverage95"] >= 0.9
    c3 = 0.15 ** 2 / 4 - 3 * 0.05 ** 2 / 16
    assert abs(tr.info["shape_c3"] - c3) < 0.02 * c3
    assert 0 < tr.info["shape_c3_std"] < 0.02 * c3
    assert abs(tr.info["shape_c3"] - c3) < 4 * tr.info["shape_c3_std"] + 2e-3 * c3


def test_the_shape_unknowns_are_eliminated_exactly(finite):
    """At the joint solution of the trajectory and the shape coefficients,
    a pass with the shape fixed at its estimate (taken as exact) does not
    move the trajectory (by a small fraction of its deviations), and its
    covariance is smaller: the profile over the shape is the joint solve.
    (On the record cut to where some coil sees over 5 % of the peak voltage,
    so that no sample is weak and both solve the same samples: the weak set
    is decided from each call's starting trajectory.)"""
    from magfilter.physics import SHAPE_SCALE, shape_vector

    cfg = load_config()
    ch = channels_of(finite, cfg)
    co = finite.coils
    seen = np.flatnonzero(np.max(np.abs(finite.voltage), axis=1) > 0.05 * np.max(np.abs(finite.voltage)))
    first, end = int(seen[0]), int(seen[-1]) + 1
    finite = dataclasses.replace(finite, time=finite.time[:end], voltage=finite.voltage[:end],
                                 truth=finite.truth[:end])
    disc = kalman.source_model(finite, load_config(overrides={"model": {"source": "dipole"}}),
                               finite.truth[:, :3])[0]
    assert disc is not None and co.radius is not None
    x0 = finite.truth.copy()
    xv, pv, run = trajectory.trajectory_smooth(finite, ch, x0, first, 1e6, 1e10, cfg, disc, passes=6, shape=disc)
    assert run.info["source_model"] == "multipole"
    est = np.array([run.info[f"shape_c{o}"] for o in (3, 4, 5)])
    fixed = disc.as_multipole(shape_vector(est / SHAPE_SCALE))
    xf, pf, again = trajectory.trajectory_smooth(finite, ch, xv, first, 1e6, 1e10, cfg, fixed, passes=1)
    assert again is not None
    sd = np.sqrt(np.einsum("nii->ni", pf[first:, :3, :3]))
    assert np.max(np.abs(xf[first:, :3] - xv[first:, :3]) / sd) < 0.05
    extra = np.einsum("nii->n", pv[first:, :3, :3]) / np.einsum("nii->n", pf[first:, :3, :3])
    assert np.all(extra >= 1 - 1e-6) and extra.max() > 1.01


def test_a_multipole_pass_that_does_not_lower_the_cost_is_not_reported(finite, monkeypatch):
    """Where no multipole pass of the smoother is accepted (here forced: its
    shape columns scaled 1e-3, so its steps are 1e3 times too long and every
    step of the line search raises the cost), the track keeps the dipole's solution and says so: it is not
    labelled multipole with zero coefficients of NaN std."""
    true_jacobians = kalman.measurement_jacobians

    def wrong(*args, **kw):
        h, jac, jp = true_jacobians(*args, **kw)
        return h, jac, 1e-3 * jp

    monkeypatch.setattr(kalman, "measurement_jacobians", wrong)
    monkeypatch.setattr(trajectory, "measurement_jacobians", wrong)
    cfg = load_config(overrides={"model": {"source": "multipole"}})
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        tr = run_method(_unsized(finite), "rts", cfg)
    assert tr.info["source_model"] == "dipole"
    assert "shape_c3" not in tr.info
    assert tr.info["auto_source_model"].startswith("dipole (no pass of the smoother lowered the cost")


def test_a_score_test_the_passes_do_not_confirm_keeps_the_dipole():
    """A point-dipole shot whose record starts 0.7 m before the array, with
    no pre-trigger (straight_yaw, 0.1 %): the score test at the dipole's
    solution asks for the multipole (its linearisation: score in the
    thousands), but the multipole's passes lower the cost by less than the
    test's threshold.  The dipole's solution stays, the track says why, and
    its bands cover (taken, the multipole moved the track 0.18 -> 0.76 mm at
    coverage 0.17)."""
    sc = dataclasses.replace(load_scenario("straight_yaw"), start_distance=0.7, pretrigger=0)
    shot = simulate(sc, noise=0.001, seed=sc.seed)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        tr = run_method(shot, "rts", {"seed": {"workers": 1}})
    e = track_errors(shot, tr)
    assert tr.info["auto_source_score"] > tr.info["auto_source_threshold"]
    assert tr.info["source_model"] == "dipole" and "shape_c3" not in tr.info
    assert tr.info["auto_source_model"].startswith("dipole (the score test asked for the multipole")
    assert e["pos_rmse_mm"] < 0.25 and e["pos_coverage95"] >= 0.9
