"""The DC offsets as states of the causal filter (``[ukf] offset_states``):
the augmented update against independent references (filterpy's extended
Kalman filter with the 12 + C state; batch least squares on a linear toy;
the 12-state running filter where the offsets are exact), and the track's
decision attrs."""

from __future__ import annotations

import dataclasses
import warnings
from types import SimpleNamespace

import numpy as np
import pytest
from conftest import small_shot

from magfilter.estimators import filter_kernels, kalman, offset_states, ukf
from magfilter.models import process_noise, state_scale, transition
from magfilter.physics import coil_voltages, measurement_params
from magfilter.preprocess import analyse_channels


def _stretch(n: int = 30, coils: tuple = (0, 3, 7, 11)):
    """A short stretch of straight_yaw (0.1 % noise) inside the array on a few coils:
    times, the coils' whitened voltages with known offsets added, the truth there."""
    shot = small_shot("straight_yaw", noise=0.001, seed=0)
    speed_x = shot.truth[:, 0]
    mid = int(np.argmin(np.abs(speed_x - np.median(shot.coils.position[:, 0]))))
    ks = np.arange(mid - n // 2, mid - n // 2 + n)
    c = np.array(coils)
    pos, axis = shot.coils.position[c], shot.coils.axis[c]
    noise = np.full(c.size, 0.001 * np.max(np.ptp(shot.voltage, axis=0)))
    sens = shot.coils.sensitivity[c] / noise
    rng = np.random.default_rng(5)
    off = rng.normal(0.0, 2.0, c.size)                    # whitened true offsets
    z = coil_voltages(shot.truth[ks], pos, axis, sens) + off + rng.normal(0.0, 1.0, (n, c.size))
    return shot.time[ks], z, shot.truth[ks], pos, axis, sens, off


def _prior(x_true: np.ndarray, c: int, rng) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    sd = np.r_[[2e-3] * 3, [2.0] * 3, [0.05] * 3, [5.0] * 3]
    x0 = x_true + rng.normal(0.0, 0.3, 12) * sd
    p = np.diag(np.r_[sd ** 2, np.full(c, 3.0 ** 2)])
    p[:12, 12] = p[12, :12] = 0.2 * sd * 3.0               # a correlated start, as the batch start's
    return x0, p, sd


def test_offset_states_match_filterpy_ekf():
    """The compiled augmented update (covariance form, scaled states) over 30
    samples and 4 coils equals filterpy's ``ExtendedKalmanFilter`` on the
    16-dimensional state (Joseph form; the dipole's Jacobian by central
    differences of :func:`magfilter.physics.coil_voltages`, the offsets'
    the identity) to 1e-7 of each quantity's scale."""
    from filterpy.kalman import ExtendedKalmanFilter

    t, z, truth, pos, axis, sens, _ = _stretch()
    n, c = z.shape
    rng = np.random.default_rng(1)
    x0, pa0, sd = _prior(truth[0], c, rng)
    qa, qd = 1e3, 1e-2

    def hx(y):
        return coil_voltages(y[None, :12], pos, axis, sens)[0] + y[12:]

    def hjac(y):
        jac = np.zeros((c, 12 + c))
        for j in range(12):
            d = np.zeros(12 + c)
            d[j] = 1e-5 * sd[j]
            jac[:, j] = (hx(y + d) - hx(y - d)) / (2 * d[j])
        jac[:, 12:] = np.eye(c)
        return jac

    ekf = ExtendedKalmanFilter(12 + c, c)
    ekf.x = np.r_[x0, np.zeros(c)].copy()
    ekf.P = pa0.copy()
    ekf.R = np.eye(c)
    ref_x, ref_p = [], []
    for k in range(n):
        if k:
            dt = t[k] - t[k - 1]
            ekf.F = np.eye(12 + c)
            ekf.F[:12, :12] = transition(dt)
            ekf.Q = np.zeros((12 + c, 12 + c))
            ekf.Q[:12, :12] = process_noise(dt, qa, qd)
            ekf.predict()
        ekf.update(z[k], hjac, hx)
        ref_x.append(ekf.x.copy())
        ref_p.append(ekf.P.copy())

    sc = state_scale(x0)
    sa = np.r_[sc, np.ones(c)]
    y = np.r_[x0, np.zeros(c)] / sa
    pa = pa0 / np.outer(sa, sa)
    params = measurement_params(pos, axis, sens)
    dts = np.r_[np.nan, np.diff(t)]
    xs, ps = np.empty((n, 12)), np.empty((n, 12, 12))
    rej, nis, used = np.zeros((n, c), bool), np.empty(n), np.empty(n, np.int64)
    offset_states.offsets_run(filter_kernels.DIPOLE, params, filter_kernels.NO_SOURCE, dts, z, np.ones((n, c), bool), y, pa, sc, qa, qd,
                              0.0, 0.0, np.inf, 1, False, xs, ps, rej, nis, used)
    assert np.all(used == c) and not rej.any()
    rx, rp = np.array(ref_x), np.array(ref_p)
    assert np.allclose(xs, rx[:, :12], rtol=0, atol=1e-7 * sd)
    assert np.allclose(ps / np.outer(sd, sd), rp[:, :12, :12] / np.outer(sd, sd), rtol=0, atol=1e-7)
    assert np.allclose(y[12:], rx[-1, 12:], rtol=0, atol=1e-7)
    assert np.allclose((pa * np.outer(sa, sa))[:, 12:], rp[-1][:, 12:], rtol=0,
                       atol=1e-7 * np.sqrt(np.outer(np.diag(rp[-1]), np.ones(c))))


def test_offset_states_linear_toy_is_batch_least_squares():
    """On the linear model ``z_k = A x_k + b + v_k`` without process noise,
    the filter with the offsets as states ends where batch least squares
    over all samples does (state, offsets and their covariance, 1e-8 of
    their scale), and the offsets estimated lie within 4 std of the truth."""
    rng = np.random.default_rng(3)
    c, n, dt = 8, 200, 2e-3
    a = rng.normal(0.0, 1.0, (c, 12))
    sc = np.r_[[1e-2] * 3, [10.0] * 3, [0.1] * 3, [10.0] * 3]
    a /= sc[None]                                    # each state's unit move of order one volt
    x_true = rng.normal(0.0, 1.0, 12) * sc
    b_true = rng.normal(0.0, 3.0, c)
    fk = [transition(k * dt) for k in range(n)]
    z = np.array([a @ fk[k] @ x_true + b_true for k in range(n)]) + rng.normal(0.0, 1.0, (n, c))
    p0 = np.diag(np.r_[(10 * sc) ** 2, np.full(c, 10.0 ** 2)])
    m0 = np.zeros(12 + c)

    # batch least squares with the prior: unknowns (x at sample 0, b)
    rows = np.vstack([np.hstack([a @ fk[k], np.eye(c)]) for k in range(n)])
    info = rows.T @ rows + np.linalg.inv(p0)
    cov = np.linalg.inv(info)
    theta = cov @ (rows.T @ z.ravel() + np.linalg.solve(p0, m0))
    fa = np.eye(12 + c)
    fa[:12, :12] = fk[n - 1]
    want_x, want_p = fa @ theta, fa @ cov @ fa.T

    sa = np.r_[sc, np.ones(c)]
    y = m0 / sa
    pa = p0 / np.outer(sa, sa)
    xs, ps = np.empty((n, 12)), np.empty((n, 12, 12))
    rej, nis, used = np.zeros((n, c), bool), np.empty(n), np.empty(n, np.int64)
    offset_states.offsets_run(filter_kernels.LINEAR, np.ascontiguousarray(a.T), filter_kernels.NO_SOURCE,
                              np.r_[np.nan, np.full(n - 1, dt)], z, np.ones((n, c), bool), y, pa, sc, 0.0, 0.0, 0.0,
                              0.0, np.inf, 1, False, xs, ps, rej, nis, used)
    got_x, got_p = y * sa, pa * np.outer(sa, sa)
    sd = np.sqrt(np.diag(want_p))
    assert np.allclose(got_x, want_x, rtol=0, atol=1e-8 * sd)
    assert np.allclose(got_p / np.outer(sd, sd), want_p / np.outer(sd, sd), rtol=0, atol=1e-8)
    assert np.all(np.abs(got_x[12:] - b_true) < 4 * sd[12:])


def test_exact_offsets_are_the_running_filter():
    """With no offsets' error (``P_bb = 0``, ``P_xb = 0``) the augmented filter
    over straight_yaw at 25 kHz (24 coils, from the truth at the array's
    entry, conditional gate on) is the 12-state running filter
    (:func:`kalman.run_filter`, iterated update, one step): states within 1e-9
    of their std, covariances 1e-9, the same channels used."""
    shot = small_shot("straight_yaw", noise=0.01, rate=25e3, seed=2)
    ch = analyse_channels(shot)
    k0 = int(np.argmax(shot.truth[:, 0] > shot.coils.position[:, 0].min() - 0.3))
    sd = np.r_[[2e-3] * 3, [2.0] * 3, [0.05] * 3, [5.0] * 3]
    p0 = np.diag(sd ** 2)
    init = (k0, shot.truth[k0] + 0.5 * sd, p0)
    from magfilter.measurement import Observations

    zm = Observations(shot.coils, ch).whiten(shot.voltage)
    kw = dict(update="iekf", iterations=1, gate=6.0, model_error=0.0)
    old = kalman.run_filter(shot, 1e3, 1e-2, init, ch, zmask=zm, outlier_gate=True, **kw)
    c = len(shot.coils)
    y0 = np.r_[init[1] / state_scale(init[1]), np.zeros(c)]
    pa0 = np.zeros((12 + c, 12 + c))
    pa0[:12, :12] = p0 / np.outer(state_scale(init[1]), state_scale(init[1]))
    new, (y, pa, _) = offset_states.offsets_filter(shot, 1e3, 1e-2, init, ch, zm, y0, pa0, 0.0, 6.0, 1)
    ks = slice(k0, None)
    assert np.array_equal(old.n_used[ks], new.n_used[ks]) and np.array_equal(old.rejected[ks], new.rejected[ks])
    assert np.allclose(new.x[ks] / sd, old.x[ks] / sd, rtol=0, atol=1e-9)
    assert np.allclose(new.p[ks] / np.outer(sd, sd), old.p[ks] / np.outer(sd, sd), rtol=0, atol=1e-9)
    assert np.allclose(new.nis[ks], old.nis[ks], rtol=1e-9, equal_nan=True)
    assert np.all(y[12:] == 0.0) and np.all(pa[12:, 12:] == 0.0)


@pytest.mark.parametrize("mode", ["auto", "off"])
def test_track_says_offset_states(mode):
    """straight_yaw late (no pre-trigger) with per-coil offsets, 0.1 %: ``auto``
    carries the offsets as states in ``track --method ukf`` (the batch start
    estimated them) and says so; ``off`` does not."""
    from magfilter.estimators import run_method
    from magfilter.scenario import load_scenario, simulate

    sc = dataclasses.replace(load_scenario("straight_yaw"), start_distance=0.7, pretrigger=0, offsets=0.002)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        shot = simulate(sc, noise=0.001, seed=sc.seed)
        tr = run_method(shot, "ukf", {"ukf": {"offset_states": mode}, "seed": {"workers": 1}})
    said = tr.info["auto_offset_states"]
    if mode == "auto":
        assert said.startswith("on (auto)") and "offset_states_V" in tr.info
        # no consider term on this path, and the track says so (not the exact path's term)
        assert tr.info["auto_consider_offsets"].startswith("none: the offsets are states")
        # the offsets it ends with: near the simulated ones on the coils it saw (each within 5 std)
        err = tr.info["offset_states_V"] - shot.attrs["fault_offsets_V"]
        std = tr.info["offset_states_std_V"]
        assert np.all(np.isfinite(err)) and np.mean(np.abs(err) < 5 * std) >= 0.9
        # the start's offsets checked against the record after it (start_check): a right start passes
        assert tr.info["auto_start_offsets_check"].startswith("passed") and tr.info["start_offsets_widened"] == 1.0
    else:
        assert said.startswith("off ([ukf] offset_states = off)") and "offset_states_V" not in tr.info
        assert tr.info["auto_consider_offsets"].startswith("every offsets' estimate's error")


def test_offset_states_are_the_same_sample_by_sample_and_in_blocks():
    """The running Tracker with the offsets as states (``offline``: ``auto``'s rule of
    :func:`ukf.causal_run`), fed sample by sample through :meth:`Tracker.step`, publishes what
    the whole-record run (blocks, :func:`offset_states.offsets_block`) does, to the bit."""
    from magfilter.scenario import load_scenario, simulate

    sc = dataclasses.replace(load_scenario("straight_yaw"), start_distance=0.7, pretrigger=0, offsets=0.002)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        shot = simulate(sc, noise=0.001, seed=sc.seed)
        cfg = ukf.as_config({"seed": {"workers": 1}})
        run, tr = ukf.causal_run(shot, cfg)
        one = ukf.Tracker(shot.coils, cfg, shot.noise_std)
        one.offline = True
        last: dict = {}
        for t, v in zip(shot.time, shot.voltage):
            for est in one.step(float(t), v):
                last[est.index] = (est.state, est.covariance)
    assert tr._aug is not None and one._aug is not None and one._cons is None
    ks = np.flatnonzero(run.processed)
    np.testing.assert_array_equal(np.stack([last[k][0] for k in ks]), run.x[ks])
    np.testing.assert_array_equal(np.stack([last[k][1] for k in ks]), run.p[ks])


def test_a_batch_start_gives_the_offsets_prior_its_fit_covariance():
    """A batch start's offsets' covariance, and its response in the state's,
    enter the augmented prior times ``OFFSET_STATES_INFLATION`` squared,
    whether or not the start was a wide one (``init_offsets_wide``: the
    whole-record run's start check widens where the data say so, session
    14, not the prior); the prior is positive definite."""
    rng = np.random.default_rng(5)
    c = 4
    x0 = np.array([0.0, 0.0, -0.5, 0.0, 0.0, 800.0, 0.0, 0.0, 2.0, 0.0, 0.0, 0.0])
    sc = state_scale(x0)
    a = rng.normal(size=(12, 12))
    b = rng.normal(size=(c, c))
    cov = b @ b.T + c * np.eye(c)
    resp = rng.normal(size=(12, c)) * sc[:, None] * 1e-3
    # the start's covariance holds its offsets' response (as a batch start's does)
    p0 = (a @ a.T + 12 * np.eye(12)) * np.outer(sc, sc) * 1e-6 + resp @ cov @ resp.T
    ch = SimpleNamespace(offset_kind="batch start", noise=np.ones(c), offset_std=None)
    info = {"init_offsets_cov": cov, "init_offsets_response": resp}
    f2 = offset_states.OFFSET_STATES_INFLATION ** 2
    _, prior = offset_states.offset_states_prior(ch, info, (0, x0, p0), 10.0)
    _, wide = offset_states.offset_states_prior(ch, dict(info, init_offsets_wide=True), (0, x0, p0), 10.0)
    np.testing.assert_allclose(prior[12:, 12:], f2 * cov, rtol=1e-12)
    np.testing.assert_allclose(prior[:12, 12:], f2 * (resp / sc[:, None]) @ cov, rtol=1e-12)
    np.testing.assert_array_equal(wide, prior)
    assert np.all(np.linalg.eigvalsh(prior) > 0)


def test_a_reseed_keeps_the_offsets_the_states_learnt():
    """A re-seed after a run with the offsets as states restarts from the
    offsets the states had learnt at the divergence, not from its start's
    (review 13 finding 2): straight_yaw late with offsets, 0.1 %, a
    divergence flagged at sample 300 as the watch flags one
    (``Tracker._diverged``); the re-seeded filter's offsets are the learnt
    ones, nearer the simulated ones (0.06 noise deviations rms) than the
    start's (0.32)."""
    from magfilter.scenario import load_scenario, simulate

    sc = dataclasses.replace(load_scenario("straight_yaw"), start_distance=0.7, pretrigger=0, offsets=0.002)
    k = 300
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        shot = simulate(sc, noise=0.001, seed=sc.seed)
        tr = ukf.Tracker(shot.coils, ukf.as_config({"seed": {"workers": 1}}), shot.noise_std)
        tr.offline = True
        tr.step_block(shot.time[:k], shot.voltage[:k])
        assert tr._aug is not None and not tr.recoveries
        start, noise, learnt = tr._ch.offset.copy(), tr._ch.noise.copy(), tr.offset_states()
        tr._diverged(k - 1)
        tr.step_block(shot.time[k:], shot.voltage[k:])
    assert tr.recoveries and tr.recoveries[0] >= k
    np.testing.assert_array_equal(tr._ch.offset, learnt[0])

    def rms(off):
        return float(np.sqrt(np.mean(((off - shot.attrs["fault_offsets_V"]) / noise) ** 2)))

    assert rms(learnt[0]) < 0.5 * rms(start)


def test_on_refuses_a_start_whose_prior_would_not_cover(late_shot):
    """``[ukf] offset_states = on`` carries the offsets as states only from a start whose prior covers
    them (:func:`offset_states.on_start_refused`): from a batch start's estimates (joint covariance) and
    from a quiet pre-trigger's mean, but not where none are in force (a pointwise seed on a record
    without a pre-trigger: complex_manoeuvre late 0.1 % offsets seed 3 started at sample 72 and was
    3.46 mm at coverage 0.03) nor where their std was widened past the pre-trigger mean's (the far field
    held in the window), nor from the first pass's (their std a stand-in, not their error's: refused by
    kind, here with a std that would pass the ratio rule); those starts run as ``off`` and the track says
    why."""
    shot, ch = late_shot
    c = len(shot.coils)
    noise = np.asarray(shot.noise_std, float)
    batch = ch.with_offsets(np.zeros(c), 0.1 * noise, "batch start", "test")
    info = {"init_offsets_V": np.zeros(c), "init_offsets_cov": 0.01 * np.eye(c)}
    pre = dataclasses.replace(ch, n_pretrigger=25, noise=noise).with_offsets(np.zeros(c), noise / 5.0,
                                                                            "pretrigger", "test")
    wide = pre.with_offsets(np.zeros(c), noise, "pretrigger less far field", "test")
    none = ch.with_offsets(np.zeros(c), None, "none", "test")
    first = pre.with_offsets(np.zeros(c), noise / 5.0, "first pass", "test")
    for kept in (batch, pre):
        on, said = offset_states.offset_states_decision("on", kept, info, True)
        assert on and said.startswith("on ([ukf] offset_states = on)"), said
    for refused, why in ((none, "no offsets are in force"), (wide, "up to 5x a quiet pre-trigger mean's"),
                         (first, "the offsets are the first pass's, their std one sample's noise")):
        for offline in (True, False):
            on, said = offset_states.offset_states_decision("on", refused, {}, offline)
            assert not on and said.startswith("off for this start ([ukf] offset_states = on refused"), said
            assert why in said, said


def test_on_on_a_late_one_percent_record_is_not_a_confident_wrong_answer():
    """straight_yaw late (no pre-trigger, 0.7 m out), per-coil offsets, 1 % noise (hard_records' shot,
    seed 0): the batch start took the offsets (the first 21 samples' mean less the far field, their std
    widened to the far field held there, about one noise deviation) as exact and is 20 mm off at
    position NEES 85; with ``offset_states = on`` and the states started from it the track was 11.1 mm
    at 95 % coverage 0.26.  Refused there, the start runs as ``auto``'s (8.06 mm at 0.875, deterministic
    on this seeded shot).  The bounds are margins about that figure, not a goal: 0.875 is ``auto``'s own
    coverage on this record, itself under the project's 0.90 (not mended here), and the test guards only
    against the confident wrong answer (0.26) coming back; do not read 0.8 as the target."""
    from magfilter.estimators import run_method
    from magfilter.evaluate import track_errors
    from magfilter.scenario import load_scenario, simulate

    sc = dataclasses.replace(load_scenario("straight_yaw"), start_distance=0.7, pretrigger=0, offsets=0.002)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        shot = simulate(sc, noise=0.01, seed=sc.seed)
        tr = run_method(shot, "ukf", {"ukf": {"offset_states": "on"}, "seed": {"workers": 1}})
    said = tr.info["auto_offset_states"]
    assert said.startswith("off for this start ([ukf] offset_states = on refused"), said
    e = track_errors(shot, tr)
    assert e["pos_coverage95"] > 0.8 and e["pos_rmse_mm"] < 9.5, e


def test_a_reseed_keeps_why_on_was_refused_at_the_first_start():
    """The track's ``auto_offset_states`` after a re-seed says the re-seed's decision and, where ``on`` was
    refused at an earlier start, that refusal too (the published samples from that start to the divergence
    are that start's): straight_yaw late 1 % offsets, ``on``, the first start (sample 127) refused (the std
    widened to the far field held in the window), a divergence flagged at sample 200 as the watch flags one
    (``Tracker._diverged``), the re-seed at 264 (refused too, for its own ratio); before, the track said
    only the re-seed's words and the first start's reason was lost."""
    from magfilter.scenario import load_scenario, simulate

    sc = dataclasses.replace(load_scenario("straight_yaw"), start_distance=0.7, pretrigger=0, offsets=0.002)
    k = 200
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        shot = simulate(sc, noise=0.01, seed=sc.seed)
        tr = ukf.Tracker(shot.coils, ukf.as_config({"ukf": {"offset_states": "on"}, "seed": {"workers": 1}}),
                         shot.noise_std)
        tr.offline = True
        tr.step_block(shot.time[:k], shot.voltage[:k])
        first, k0 = tr.start_info["auto_offset_states"], tr.init[0]
        assert first.startswith("off for this start ([ukf] offset_states = on refused: the offsets' std is up to")
        assert not tr.recoveries
        tr._diverged(k - 1)
        tr.step_block(shot.time[k:], shot.voltage[k:])
    assert tr.recoveries and tr.recoveries[0] >= k
    said = tr.start_info["auto_offset_states"]
    why = first.split("refused: ")[1].split(", so the states' bands")[0]
    assert f"(this from the re-seed at sample {tr.init[0]}); earlier, the start at sample {k0} ran as off " \
           f"([ukf] offset_states = on refused there: {why})" in said, said
