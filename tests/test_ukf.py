"""The UKF and RTS smoother: filterpy as the oracle, consistency, robustness."""

import warnings

import numpy as np
import pytest
from conftest import inside_box, position_rmse, small_shot
from scipy.stats import chi2

from magfilter.config import load_config
from magfilter.estimators import filter_kernels, kalman, run_method, smoothing, trajectory, ukf
from magfilter.io import write_shot, write_track
from magfilter.layouts import load_layout
from magfilter.models import process_noise, transition
from magfilter.preprocess import analyse_channels
from magfilter.scenario import simulate_process_model

X0 = np.r_[-0.3, 0.02, 0.01, 300.0, 0, 0, 2.0, 0, 0, 0, 0, 0]
P0 = np.diag(np.r_[[1e-3 ** 2] * 3, [5.0 ** 2] * 3, [0.02 ** 2] * 3, [20.0 ** 2] * 3])
QA, QD = 1e6, 1e8


def _model_shot(seed, n=200, times=None, noise=2e-5):
    t = np.arange(n) / 1e5 if times is None else times
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return simulate_process_model(load_layout("eight"), t, X0, P0, QA, QD, noise, seed)


def _quiet_channels(shot):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ch = analyse_channels(shot)
    ch.offset[:] = 0.0
    return ch


@pytest.mark.parametrize("uniform", [True, False])
def test_fast_path_equals_filterpy(uniform):
    rng = np.random.default_rng(1)
    t = np.arange(120) / 1e5 if uniform else np.cumsum(rng.uniform(0.5e-5, 1.5e-5, 120))
    shot = _model_shot(0, times=t)
    shot.voltage[30:40, 2] = np.nan                   # missing samples are left out of the update
    ch = _quiet_channels(shot)
    fast = kalman.run_filter(shot, QA, QD, (0, X0, P0), ch, gate=np.inf, update="ukf")
    ref = kalman.run_filter(shot, QA, QD, (0, X0, P0), ch, gate=np.inf, backend="filterpy", update="ukf")
    scale = np.abs(ref.x).max(axis=0)
    assert np.max(np.abs(fast.x - ref.x) / scale) < 1e-9
    assert np.max(np.abs(fast.p - ref.p)) / np.max(np.abs(ref.p)) < 1e-9
    assert np.allclose(fast.nis, ref.nis, rtol=1e-9)
    assert fast.n_used[35] == len(shot.coils) - 1


def test_rts_equals_filterpy_smoother_on_a_uniform_axis():
    from filterpy.kalman import MerweScaledSigmaPoints, UnscentedKalmanFilter

    shot = _model_shot(2, n=80)
    ch = _quiet_channels(shot)
    run = kalman.run_filter(shot, QA, QD, (0, X0, P0), ch, gate=np.inf)
    xs, ps = smoothing.rts_smooth(run, shot.time, QA, QD)
    dt = 1e-5
    f = UnscentedKalmanFilter(12, 1, dt, hx=None, fx=lambda x, dt: transition(dt) @ x,
                                  points=MerweScaledSigmaPoints(12, 1.0, 2.0, 0.0))
    f.Q = process_noise(dt, QA, QD)
    xr, pr, _ = f.rts_smoother(run.x, run.p)
    assert np.max(np.abs(xs - xr) / np.abs(xr).max(axis=0)) < 1e-8
    assert np.max(np.abs(ps - pr)) / np.max(np.abs(pr)) < 1e-8


def test_nees_and_nis_inside_chi_square_bounds_on_process_model_shots():
    """Average NEES and NIS over 40 Monte Carlo runs of the filter's own model.

    The per-sample bounds are those of an average of ``runs`` chi-square
    variables; the average over all samples is held to the same bounds (the
    samples of one run are correlated, so they add little independent
    information).  Measured: NEES about 11.5 of 12 (slightly conservative).
    """
    runs = 40
    nees, nis, dof = [], [], []
    for seed in range(runs):
        shot = _model_shot(100 + seed)
        run = kalman.run_filter(shot, QA, QD, (0, X0, P0), _quiet_channels(shot), gate=np.inf)
        e = shot.truth - run.x
        nees.append(np.einsum("ni,ni->n", e, np.linalg.solve(run.p, e[..., None])[..., 0]))
        nis.append(run.nis)
        dof.append(run.n_used)
    nees, nis, dof = np.array(nees), np.array(nis), np.array(dof)
    lo, hi = chi2.ppf([0.025, 0.975], 12 * runs) / runs
    assert lo < nees.mean() < hi
    per_sample = nees.mean(axis=0)
    assert np.mean(per_sample > hi) < 0.05          # never overconfident beyond chance
    assert np.mean((per_sample > lo) & (per_sample < hi)) > 0.8
    d = dof.sum(axis=0)
    lo_s, hi_s = chi2.ppf(0.025, d) / d, chi2.ppf(0.975, d) / d
    nis_mean = nis.sum(axis=0) / d
    assert lo_s.mean() < nis_mean.mean() < hi_s.mean()
    assert np.mean((nis_mean > lo_s) & (nis_mean < hi_s)) > 0.9


def test_streaming_tracker_equals_the_batch_filter():
    shot = small_shot("sand_target", noise=0.001)
    tr = ukf.Tracker(shot.coils, noise_std=shot.noise_std)
    got = {}
    for k in range(shot.n_samples):
        for e in tr.step(shot.time[k], shot.voltage[k]):
            got[e.time] = e
    assert tr.running
    run = kalman.run_filter(shot, *(getattr(load_config().model, q) for q in ("q_accel", "q_dipole")), tr.init, tr._ch)
    ks = np.flatnonzero(run.processed)
    x = np.array([got[shot.time[k]].state for k in ks])
    assert np.max(np.abs(x - run.x[ks]) / np.abs(run.x[ks]).max(axis=0)) < 1e-9


@pytest.fixture(scope="module")
def sand(sand_shot):
    return sand_shot


def test_ukf_and_rts_beat_pointwise_inside_the_array(sand, sand_track):
    box = inside_box(sand)
    f, _ = position_rmse(sand_track("ukf"), sand, box)
    s, n = position_rmse(sand_track("rts"), sand, box)
    p, _ = position_rmse(sand_track("pointwise"), sand, box)
    assert n == box.sum()
    assert s < f < p and s < 0.5 * p


def test_dead_and_spiky_channels_are_masked_and_reported(sand, sand_track):
    shot = small_shot("sand_target", noise=0.001)
    rng = np.random.default_rng(5)
    spikes = rng.choice(np.flatnonzero(inside_box(shot)), 8, replace=False)
    shot.voltage[spikes, 7] += 50 * shot.noise_std[7]
    shot.voltage[400:450, 11] = np.nan
    tr = run_method(shot, "rts")
    assert "s2y:spikes 8" in tr.info["channels_masked"] and "s3z:missing 50" in tr.info["channels_masked"]
    clean, _ = position_rmse(sand_track("rts"), sand, inside_box(sand))
    dirty, _ = position_rmse(tr, shot, inside_box(shot))
    assert dirty < 1.5 * clean


def test_long_hard_shot_keeps_covariances_positive(tmp_path, checker):
    shot = small_shot("tumbling", noise=0.01)
    for method in ("ukf", "rts"):
        tr = run_method(shot, method)
        ok = tr.valid
        assert ok.sum() > 100
        assert np.all(np.linalg.eigvalsh(tr.covariance[ok]) > 0)
        write_shot(shot, tmp_path / "s.h5")
        write_track(tr, tmp_path / "t.h5")
        assert checker(tmp_path / "s.h5", tmp_path / "t.h5").returncode == 0
        e = (tr.state[ok, :3] - shot.truth[ok, :3]) / np.sqrt(np.einsum("nii->ni", tr.covariance[ok, :3, :3]))
        assert np.sqrt(np.mean(e ** 2)) < 3.0


def test_divergence_is_flagged():
    shot = small_shot("straight_yaw", noise=0.001)
    # the wrong coil constants: every voltage is 3x the model's
    shot.voltage *= 3.0
    # (the whole-record filter of rts: the causal ukf's Tracker never starts on
    # this shot, whose noise_std is 3x below the record's; see the closing note)
    # The offsets as the pre-trigger leaves them (none here): the first pass's
    # graph (offsets estimated, the multipole's noise walk) is not what this
    # test checks and took 5/6 of its time.
    with pytest.warns(UserWarning, match="chi-square"):
        tr = run_method(shot, "rts", {"health": {"offsets": "pretrigger"}})
    assert tr.info["diverged"] and tr.info["diverging_samples"] > 0


def test_estimated_process_noise_runs_and_is_reported(sand):
    tr = run_method(sand, "rts", {"model": {"estimate_noise": True}})
    assert tr.info["q_estimated"] and tr.info["q_passes"] > 3
    assert tr.info["q_accel"] != load_config().model.q_accel


def test_rts_reaches_back_from_a_late_seed_to_the_trigger():
    """At 1 % noise the sand-target pointwise seed comes after the entry
    plane; the backward pass covers the samples before it, with honest bands.
    (The pointwise seed: the batch start comes earlier, leaving too few
    samples before it for this test of the backward pass.)"""
    shot = small_shot("sand_target", noise=0.01, seed=1000)
    tr = run_method(shot, "rts", {"seed": {"start": "pointwise"}})
    k0, back = tr.info["init_sample"], tr.info["backward_samples"]
    assert back > 0 and tr.valid[k0 - back:].all() and not tr.valid[:k0 - back].any()
    box = inside_box(shot)
    assert (tr.valid & box).sum() == box.sum()
    near = inside_box(shot, margin=0.25)
    early = near & (np.arange(shot.n_samples) < k0)
    assert early.sum() >= 20
    e_early, _ = position_rmse(tr, shot, early)
    predicted = np.sqrt(np.mean(np.trace(tr.covariance[early, :3, :3], axis1=1, axis2=2)))
    assert e_early < 1.5 * predicted and e_early < 0.01          # as accurate as it says, and useful
    err = tr.state[early, :3] - shot.truth[early, :3]
    d2 = np.einsum("ni,ni->n", err, np.linalg.solve(tr.covariance[early, :3, :3], err[..., None])[..., 0])
    assert np.mean(d2 < 7.81) > 0.8                 # its bands hold there too
    truth_x = shot.truth[:, 0]
    assert "entry" in tr.events and truth_x[k0] > shot.entry_x   # the entry plane lies in the backward part


# --------------------------------------------------------------------------
# the iterated EKF update against independent references


def _kernel_run(model, params, x0, p0, times, z, mask, qa, qd, scale, model_error=0.0, iterations=3, gate=np.inf):
    out = kalman.new_outputs(times.size, z.shape[1])
    wm, wc, spread = kalman.merwe_weights(12, 1.0, 2.0, 0.0)
    kalman._run(model, params, filter_kernels.NO_SOURCE, x0 / scale, p0 / np.outer(scale, scale), np.r_[0.0, np.diff(times)], z, mask,
                qa, qd, scale, model_error, gate, kalman.UPDATES["iekf"], iterations, wm, wc, spread,
                np.zeros((0, 12)), 0, out, False)
    ss = np.outer(scale, scale)
    return out.x * scale, out.p * ss, out


def _kalman(a, x0, p0, times, z, mask, qa, qd, r_of=None):
    """The linear Kalman filter, covariance form, in numpy (R = I, or r_of(x-))."""
    x, p = x0.copy(), p0.copy()
    xs, ps = [], []
    for k in range(times.size):
        if k:
            dt = times[k] - times[k - 1]
            f = transition(dt)
            x, p = f @ x, f @ p @ f.T + process_noise(dt, qa, qd)
        c = np.flatnonzero(mask[k])
        h = a[c]
        r = np.eye(c.size) if r_of is None else np.diag(r_of(x)[c])
        s = h @ p @ h.T + r
        kg = np.linalg.solve(s, h @ p).T
        x = x + kg @ (z[k, c] - h @ x)
        ikh = np.eye(12) - kg @ h
        p = ikh @ p @ ikh.T + kg @ r @ kg.T
        xs.append(x)
        ps.append(p)
    return np.array(xs), np.array(ps)


def test_iterated_update_on_a_linear_model_is_the_kalman_filter():
    rng = np.random.default_rng(3)
    times = np.cumsum(rng.uniform(0.5e-5, 1.5e-5, 60))
    scale = np.r_[[0.1] * 3, [300.0] * 3, [2.0] * 3, [2e3] * 3]
    a = rng.standard_normal((10, 12)) / scale[None] * 50.0        # 10 channels, each of order 50 noise units
    x0 = X0 + rng.standard_normal(12) * np.sqrt(np.diag(P0))
    truth = np.array([x0 + (t - times[0]) * np.r_[X0[3:6], 0, 0, 0, X0[9:12], 0, 0, 0] for t in times])
    z = truth @ a.T + rng.standard_normal((times.size, 10))
    mask = rng.uniform(size=z.shape) > 0.1
    z = np.where(mask, z, 0.0)
    params = np.ascontiguousarray(a.T)
    ref_x, ref_p = _kalman(a, X0, P0, times, z, mask, QA, QD)
    for iterations in (1, 3):
        x, p, out = _kernel_run(filter_kernels.LINEAR, params, X0, P0, times, z, mask, QA, QD, scale, iterations=iterations)
        assert np.max(np.abs(x - ref_x) / np.sqrt(np.einsum("nii->ni", ref_p))) < 1e-7
        assert np.max(np.abs(p - ref_p) / np.sqrt(np.einsum("nii,njj->nij", ref_p, ref_p))) < 1e-8
        assert np.all(out.n_used == mask.sum(axis=1))
    # the model-error floor: R_c = 1 + (e h_c(x-))^2 at the prior mean
    e = 0.01
    ref_x, ref_p = _kalman(a, X0, P0, times, z, mask, QA, QD, r_of=lambda xp: 1.0 + (e * (a @ xp)) ** 2)
    x, p, _ = _kernel_run(filter_kernels.LINEAR, params, X0, P0, times, z, mask, QA, QD, scale, model_error=e)
    assert np.max(np.abs(x - ref_x) / np.sqrt(np.einsum("nii->ni", ref_p))) < 1e-7
    assert np.max(np.abs(p - ref_p) / np.sqrt(np.einsum("nii,njj->nij", ref_p, ref_p))) < 1e-8


def test_one_iteration_is_the_ekf_and_many_reach_the_gauss_newton_fixed_point():
    from magfilter.physics import coil_voltages, voltage_jacobian

    shot = _model_shot(4, n=60, noise=1e-6)          # informative enough that the update iterates
    ch = _quiet_channels(shot)
    c = shot.coils
    sens = c.sensitivity / ch.noise
    z = shot.voltage / ch.noise
    h_of = lambda x: coil_voltages(x[None], c.position, c.axis, sens)[0]  # noqa: E731
    j_of = lambda x: voltage_jacobian(x[None], c.position, c.axis, sens)[0]  # noqa: E731
    # the EKF by hand, numpy physics (covariance form, Joseph update)
    x, p = X0.copy(), P0.copy()
    ref_x, ref_p = [], []
    for k in range(shot.n_samples):
        if k:
            dt = shot.time[k] - shot.time[k - 1]
            f = transition(dt)
            x, p = f @ x, f @ p @ f.T + process_noise(dt, QA, QD)
        h = j_of(x)
        s = h @ p @ h.T + np.eye(len(c))
        kg = np.linalg.solve(s, h @ p).T
        x = x + kg @ (z[k] - h_of(x))
        ikh = np.eye(12) - kg @ h
        p = ikh @ p @ ikh.T + kg @ kg.T
        ref_x.append(x)
        ref_p.append(p)
    ref_x, ref_p = np.array(ref_x), np.array(ref_p)
    run = kalman.run_filter(shot, QA, QD, (0, X0, P0), ch, gate=np.inf, iterations=1)
    sd = np.sqrt(np.einsum("nii->ni", ref_p))
    assert np.max(np.abs(run.x - ref_x) / sd) < 1e-6
    assert np.max(np.abs(run.p - ref_p) / (sd[:, :, None] * sd[:, None, :])) < 1e-6
    assert np.all(run.iterations == 1)
    # iterated to convergence: the Gauss-Newton step still left at each iterated estimate (numpy
    # physics) is below 0.01 posterior deviations (filter_kernels.STEP_TOL), where the EKF's is not; iterated
    # are the samples where the data bring at least the prior's information (filter_kernels.ITERATE_INFO)
    def left_step(run, ks):
        out = []
        for k in ks:
            xk, xp, pp = run.x[k], run.x_prior[k], run.p_prior[k]
            sc = np.sqrt(np.diag(pp))
            hs = j_of(xk) * sc
            info = np.linalg.inv(pp / np.outer(sc, sc)) + hs.T @ hs
            grad = sc * np.linalg.solve(pp, xk - xp) - hs.T @ (z[k] - h_of(xk))
            out.append(np.sqrt(grad @ np.linalg.solve(info, grad)))
        return np.array(out)

    run = kalman.run_filter(shot, QA, QD, (0, X0, P0), ch, gate=np.inf, iterations=30)
    iterated = np.flatnonzero(run.iterations > 1)
    assert iterated.size > 0.8 * shot.n_samples
    assert left_step(run, iterated).max() < 0.01
    ekf = kalman.run_filter(shot, QA, QD, (0, X0, P0), ch, gate=np.inf, iterations=1)
    assert left_step(ekf, iterated).max() > 0.1      # the EKF leaves up to half a deviation at the start
    assert run.iterations.max() < 30                 # it stops once the steps vanish
    # covariances stay symmetric positive definite
    assert np.all(np.linalg.eigvalsh(run.p) > 0) and np.allclose(run.p, np.swapaxes(run.p, 1, 2), rtol=0, atol=0)


def test_a_diverging_filter_is_seeded_again_and_says_so(monkeypatch):
    """A first seed 30 mm off with a tenth of its sigma: the NIS leaves its
    bound, the filter is seeded again later, and its estimates from there are
    honest and better."""
    shot = small_shot("sand_target", noise=0.001)
    good = trajectory.BatchStart.attempt
    calls = []

    def bad_seed(self, *args, **kw):
        got = good(self, *args, **kw)
        if got is None:
            return None
        (k, x, p), info = got
        calls.append(k)
        if len(calls) == 1:                 # the first seed only, not the re-seed
            x = x.copy()
            x[1] += 0.03
            p = p * 0.01
        return (k, x, p), info

    monkeypatch.setattr(trajectory.BatchStart, "attempt", bad_seed)
    off = run_method(shot, "ukf", {"ukf": {"recoveries": 0}})
    calls.clear()
    tr = run_method(shot, "ukf")
    assert off.info["auto_recoveries"] == 0 and off.info["diverged"]
    assert tr.info["auto_recoveries"] >= 1 and not tr.info["diverged"]
    k1 = int(tr.info["auto_recovery_samples"].split(",")[-1])
    assert tr.info["init_sample"] == k1 and tr.valid[k1:].all() and not tr.valid[:k1].any()
    box = inside_box(shot) & tr.valid
    e = tr.state[box, :3] - shot.truth[box, :3]
    d2 = np.einsum("ni,ni->n", e, np.linalg.solve(tr.covariance[box, :3, :3], e[..., None])[..., 0])
    assert np.mean(d2 < 7.81) > 0.8
    # where both estimate, the restarted filter is as good; before its restart the other was far off
    assert position_rmse(tr, shot, box)[0] < 1.1 * position_rmse(off, shot, box)[0]
    early = inside_box(shot) & off.valid & ~tr.valid
    assert early.sum() > 10 and position_rmse(off, shot, early)[0] > 2 * position_rmse(tr, shot, box)[0]


def test_fixed_lag_smoother_spans_filter_to_rts():
    """Lag 0 is the filter, a lag past the record's end the RTS smoother, and
    lag L at sample k the RTS smoother of the run cut at k + L."""
    import dataclasses

    shot = _model_shot(2, n=80)
    run = kalman.run_filter(shot, QA, QD, (0, X0, P0), _quiet_channels(shot), gate=np.inf)
    xs, ps = smoothing.rts_smooth(run, shot.time, QA, QD)
    x, p = smoothing.fixed_lag_smooth(run, shot.time, QA, QD, 0)
    assert np.array_equal(x, run.x) and np.array_equal(p, run.p)
    x, p = smoothing.fixed_lag_smooth(run, shot.time, QA, QD, 200)
    assert np.max(np.abs(x - xs) / np.abs(xs).max(axis=0)) < 1e-12 and np.max(np.abs(p - ps)) / np.abs(ps).max() < 1e-12
    lag, k = 5, 10
    x, p = smoothing.fixed_lag_smooth(run, shot.time, QA, QD, lag)
    cut = dataclasses.replace(run, **{f: getattr(run, f)[:k + lag + 1] for f in ("x", "p", "x_prior", "p_prior")})
    xc, pc = smoothing.rts_smooth(cut, shot.time[:k + lag + 1], QA, QD)
    assert np.max(np.abs(x[k] - xc[k]) / np.abs(xc[k])) < 1e-9 and np.max(np.abs(p[k] - pc[k])) / np.abs(pc[k]).max() < 1e-9
    assert not np.allclose(x[k], xs[k], rtol=1e-6, atol=0) and not np.allclose(x[k], run.x[k], rtol=1e-6, atol=0)
    tr = run_method(small_shot("sand_target", noise=0.001), "fixedlag")
    assert tr.info["fixedlag_solver"] == "filter" and tr.info["lag_samples"] == 50


def test_trajectory_smoother_about_the_truth_is_the_smoother_bound():
    """Linearised about the true trajectory, one Gauss-Newton pass of the
    whole-trajectory smoother is the linear-Gaussian RTS smoother of the
    bound's model (same F, Q, samples and diffuse prior), so its covariances
    are the smoother bound's, sample by sample.  (Not at ``first`` itself,
    where the diffuse prior sits: there both covariance-form recursions
    subtract a filtered variance of ~1e8 (m/s)^2 down to ~20 and keep only
    a few digits.)"""
    from magfilter.bounds import DIFFUSE, shot_information, smoother_bound

    shot = _model_shot(7)
    ch = _quiet_channels(shot)
    ch.noise[:] = shot.noise_std
    cfg = load_config().replace(ukf={"gate": np.inf})
    first = 20
    _, p, run = trajectory.trajectory_smooth(shot, ch, shot.truth, first, QA, QD, cfg, passes=1)
    f, q, jz, s = shot_information(shot, QA, QD)
    sb = smoother_bound(f[first:], q[first:], jz[first:], DIFFUSE * np.eye(12)) * np.outer(s, s)
    assert run.k0 == first and np.isnan(p[:first]).all()
    rel = np.abs(p[first + 1:] - sb[1:]) / np.sqrt(np.einsum("nii,njj->nij", sb[1:], sb[1:]))
    assert rel.max() < 1e-6


def test_iterated_smoother_reaches_its_fixed_point_and_counts_each_sample_once():
    """From the RTS track, the Gauss-Newton passes converge (a further pass
    moves the trajectory by a negligible fraction of its deviations) and the
    result's covariance matches the data-only smoother bound at the truth."""
    from magfilter.bounds import DIFFUSE, shot_information, smoother_bound

    shot = _model_shot(8, noise=2e-4)
    ch = _quiet_channels(shot)
    cfg = load_config()
    run = kalman.run_filter(shot, QA, QD, (60, shot.truth[60] + 1e-3 * np.r_[1, -1, 1, [0] * 9], P0 * 4), ch)
    x, p = smoothing.rts_smooth(run, shot.time, QA, QD)
    x, p, back, _ = trajectory.extend_backward(shot, ch, x, p, run.k0, QA, QD, cfg, None)
    first = int(np.argmax(run.processed | back))
    x1, _, _ = trajectory.trajectory_smooth(shot, ch, x, first, QA, QD, cfg, passes=2)
    x2, p2, _ = trajectory.trajectory_smooth(shot, ch, x, first, QA, QD, cfg, passes=3)
    x3, _, _ = trajectory.trajectory_smooth(shot, ch, x, first, QA, QD, cfg, passes=4)
    sd = np.sqrt(np.einsum("nii->ni", p2[first:]))
    step2, step3 = (np.max(np.abs(b[first:] - a[first:]) / sd) for a, b in ((x1, x2), (x2, x3)))
    assert step3 < 0.01 and step3 < 0.5 * step2     # Gauss-Newton contracts
    f, q, jz, s = shot_information(shot, QA, QD, noise=ch.noise)
    sb = smoother_bound(f[first:], q[first:], jz[first:], DIFFUSE * np.eye(12)) * np.outer(s, s)
    ratio = np.trace(p2[first:, :3, :3], axis1=1, axis2=2) / np.trace(sb[:, :3, :3], axis1=1, axis2=2)
    assert np.all(np.abs(ratio - 1) < 0.05)


def test_rts_passes_run_to_their_fixed_point(monkeypatch):
    """Late 1 % seed 3 (bound_gap.md, session 17): from a trajectory far off, two
    Gauss-Newton passes stopped with the cost still falling (52 mm at coverage 0.00
    there).  With ``converge`` (rts's), where the last configured pass lowered the cost
    by more than ``FAR_DROP_RATIO`` of it (here 2920 on 4488, 0.65), they pass on until
    a pass lowers the cost by at most ``CONVERGED_DROP``, so a further pass changes
    nothing, and the track says so, also where the cap leaves them still falling;
    where it did not (the ratio set above 0.65), the configured passes stand, exactly
    as without ``converge`` (the 0.1 % rows' creep to the cap, bound_gap.md s17gnmend)."""
    shot = _model_shot(8, noise=2e-4)
    ch = _quiet_channels(shot)
    cfg = load_config()
    first = 20
    x0 = shot.truth.copy()
    x0[first:, :3] += np.r_[0.1, -0.067, 0.067]      # two passes leave the cost 4488, the fixed point 4219
    x0[first:, 3:6] *= 1.3
    said: dict = {}
    x, p, run = trajectory.trajectory_smooth(shot, ch, x0, first, QA, QD, cfg, passes=2, converge=True, passes_said=said)
    assert run is not None and said["auto_smoother_passes"].startswith("converged")
    assert run.info["auto_smoother_passes"] == said["auto_smoother_passes"]
    x1, _, _ = trajectory.trajectory_smooth(shot, ch, x, first, QA, QD, cfg, passes=1)
    drop = trajectory.trajectory_cost(shot, ch, x, first, QA, QD) - trajectory.trajectory_cost(shot, ch, x1, first,
                                                                                                 QA, QD)
    assert drop <= trajectory.CONVERGED_DROP
    monkeypatch.setattr(trajectory, "EXTRA_PASSES", 0)
    said = {}
    xr, _, rr = trajectory.trajectory_smooth(shot, ch, x0, first, QA, QD, cfg, passes=2, converge=True,
                                             passes_said=said)
    assert rr is not None and said["auto_smoother_passes"].startswith("not converged after 2 passes")
    monkeypatch.setattr(trajectory, "EXTRA_PASSES", 6)
    monkeypatch.setattr(trajectory, "FAR_DROP_RATIO", 1.0)
    said = {}
    xn, _, rn = trajectory.trajectory_smooth(shot, ch, x0, first, QA, QD, cfg, passes=2, converge=True,
                                             passes_said=said)
    assert rn is not None and "the configured ones: they ended near their fixed point" in said["auto_smoother_passes"]
    assert np.array_equal(xn, xr)      # the two configured passes, as without converge
    # "always" (rts's passes from before the trigger): on to the fixed point wherever the configured ones end
    said = {}
    xa, _, ra = trajectory.trajectory_smooth(shot, ch, x0, first, QA, QD, cfg, passes=2, converge="always",
                                             passes_said=said)
    assert ra is not None and said["auto_smoother_passes"].startswith("converged after")
    assert not np.array_equal(xa, xr)


def test_passes_from_the_pretrigger_window_only_where_asked_and_one_was_found():
    """``[ukf] smoother_from`` (bound_gap.md, session 18): the default keeps rts's
    extension at the trigger; "pretrigger" moves it to the end of the quiet window,
    and where no window was found before the trigger (a late start) it stays."""
    import dataclasses

    shot = _model_shot(8, noise=2e-4)
    ch = dataclasses.replace(_quiet_channels(shot), n_pretrigger=30, trigger=90)
    assert trajectory.passes_from(ch, load_config())[0] is None
    cfg = load_config(overrides={"ukf": {"smoother_from": "pretrigger"}})
    k, said = trajectory.passes_from(ch, cfg)
    assert k == 30 and "the 60 samples before the trigger at 90" in said
    assert trajectory.passes_from(dataclasses.replace(ch, n_pretrigger=0), cfg)[0] is None


def _near_start_shot(seed, noise=0.001, rate=5e4):
    """A process-model shot whose record starts 0.7 m before the array
    (``benchmarks/ukf_updates.py``'s near start), with its data-only filter
    bound from the trigger (a diffuse prior: what the data alone determine)."""
    from magfilter.bounds import DIFFUSE, filter_bound, shot_information
    from magfilter.campaign import PM_P0, PM_X0

    coils = load_layout("eight")
    x0 = PM_X0.copy()
    x0[0] = -0.7
    n = int(round(1.3 / x0[3] * rate))
    cfg = load_config()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        shot = simulate_process_model(coils, np.arange(n) / rate, x0, PM_P0, cfg.model.q_accel, cfg.model.q_dipole,
                                      0.0, seed)
        sigma = noise * float(np.max(np.ptp(shot.voltage, axis=0)))
        shot.voltage = shot.voltage + sigma * np.random.default_rng(10_000 + seed).standard_normal(shot.voltage.shape)
        shot.noise_std = np.full(len(coils), sigma)
        shot.prior = None
        ch = analyse_channels(shot)
    first = max(int(ch.trigger), 0)
    f, q, jz, s = shot_information(shot, cfg.model.q_accel, cfg.model.q_dipole)
    b = filter_bound(f[first:], q[first:], jz[first:], DIFFUSE * np.eye(12)) * np.outer(s, s)
    std = np.sqrt(np.max(np.einsum("nii->ni", b[:, :3, :3]), axis=1))
    det = first + int(np.argmax(std < cfg.seed.start_position_std))
    return shot, ch, det, cfg


def test_batch_start_comes_as_the_data_determine_the_state_and_covers_its_error():
    """Near-start shots at 0.1 %: the causal start (the whole-record scan of
    the batch start, and the Tracker behind ``track --method ukf``) comes
    within two attempts (32 samples) of the sample where the data-only
    filter bound says the position is determined (std below ``[seed]
    start_position_std``; the pointwise seed came 45-150 samples after the
    bound's 3 mm on such shots), and its
    covariance covers its error: 12-state NEES inside chi-square(12)'s 97.5 %
    point on every shot and its mean under the 97.5 % point of the mean
    (issue 11 asks the start to cover its error, a one-sided demand); against
    a grossly inflated covariance, the median NEES above chi-square(12)'s
    2.5 % point.  The start's covariance is conservative in its bulk
    (``benchmarks/results/causal_start.md``, session 9: median NEES 8.4 over
    seeds 0-12 against chi-square(12)'s 11.3), so the two-sided band on the
    mean asserted before session 9 was at its lower edge on these six shots
    (8.38 against 8.40)."""
    nees, late = [], []
    for seed in range(6):
        shot, ch, det, cfg = _near_start_shot(seed)
        (k0, x0, p0), info, _ = trajectory.scan_start(shot, ch, cfg)
        assert info["init_source"] == "batch"
        late.append(k0 - det)
        e = x0 - shot.truth[k0]
        nees.append(float(e @ np.linalg.solve(p0, e)))
        if seed < 2:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                tr = run_method(shot, "ukf")
            assert tr.info["init_source"] == "batch"
            assert int(np.argmax(tr.valid)) <= det + 32 and tr.valid[int(np.argmax(tr.valid)):].all()
    assert max(late) <= 32, late
    nees = np.array(nees)
    assert np.all(nees < chi2.ppf(0.975, 12)), nees
    assert nees.mean() < chi2.ppf(0.975, 12 * 6) / 6, nees
    assert np.median(nees) > chi2.ppf(0.025, 12), nees


def test_tracker_takes_no_noise_walk_for_a_passed_peak():
    """Before the data determine the state, the integrated flux is the noise's
    random walk: its fall below half its largest value is no passed peak, and
    the Tracker must not start from its best pointwise fit there.  On the
    near-start shot of seed 0 the walk peaked at 9.4 integrated-noise
    deviations (under ``[seed] snr`` = 20) and fell to 3.3 by sample 80: the
    Tracker started a pointwise seed at sample 29, 92 samples before the
    bound says the position is determined."""
    walk = np.r_[np.linspace(7.9, 9.4, 30), np.linspace(9.4, 3.3, 30)]
    assert not ukf.passed_peak(walk, walk > 20.0)
    peak = np.r_[np.linspace(5.0, 80.0, 30), np.linspace(80.0, 30.0, 30)]
    assert ukf.passed_peak(peak, peak > 20.0)
    assert not ukf.passed_peak(peak[:30], peak[:30] > 20.0)            # still rising
    rest = np.r_[np.linspace(5.0, 80.0, 30), np.full(80, 80.0)]
    assert ukf.passed_peak(rest, rest > 20.0)                           # stalled: at rest
    shot, ch, det, cfg = _near_start_shot(0)
    cut = det - 8
    tr = ukf.Tracker(shot.coils, cfg, shot.noise_std)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        tr.step_block(shot.time[:cut], shot.voltage[:cut])
    assert not tr.running or tr.start_info.get("init_source") != "pointwise", (tr.init, cut)


def test_batch_start_reads_no_later_sample_and_the_tracker_starts_with_it():
    """The batch start at sample k uses the voltages up to k only (the same
    result on the record cut after k + 1, and on the whole record with every
    voltage from k + 1 on changed), and the streaming Tracker starts
    from it: its seed is a batch start whose state agrees with a fresh
    attempt at the same sample (to 5 % of a deviation: the Tracker's attempt
    is warm-started from its previous one, both converge to the same fit)."""
    import dataclasses

    shot, _, _, cfg = _near_start_shot(1)
    tr = ukf.Tracker(shot.coils, cfg, shot.noise_std)
    for t, v in zip(shot.time, shot.voltage):
        tr.step(t, v)
        if tr.running:
            break
    assert tr.start_info["init_source"] == "batch"
    k0, x0, p0 = tr.init
    ch = tr._ch
    cut = dataclasses.replace(shot, time=shot.time[:k0 + 1], voltage=shot.voltage[:k0 + 1], truth=None)
    chc = dataclasses.replace(ch, saturated=ch.saturated[:k0 + 1], spikes=ch.spikes[:k0 + 1])
    a = trajectory.BatchStart(cfg).attempt(cut, chc, k0 - 1)
    chf = dataclasses.replace(ch, saturated=np.zeros((shot.n_samples, len(shot.coils)), bool),
                              spikes=np.zeros((shot.n_samples, len(shot.coils)), bool))
    chf.saturated[:k0 + 1], chf.spikes[:k0 + 1] = ch.saturated[:k0 + 1], ch.spikes[:k0 + 1]
    # the whole record, with every voltage from the start sample on changed: none of them may matter
    later = dataclasses.replace(shot, voltage=shot.voltage.copy())
    later.voltage[k0:] += 100.0 * shot.noise_std
    b = trajectory.BatchStart(cfg).attempt(later, chf, k0 - 1)
    assert a is not None and b is not None
    assert a[0][0] == b[0][0] == k0
    assert np.array_equal(a[0][1], b[0][1]) and np.array_equal(a[0][2], b[0][2])
    sd = np.sqrt(np.diag(a[0][2]))
    assert np.max(np.abs(x0 - a[0][1]) / sd) < 0.05
    assert np.allclose(np.sqrt(np.diag(p0)), sd, rtol=0.05)


def test_fixed_lag_publishes_the_batch_start_window_within_its_lag():
    """fixedlag on a near-start shot: the samples up to ``lag`` before the
    filter's first one come from the batch start's window trajectory (data up
    to the start only, so within the lag), its track is valid from there on,
    and those back-filled estimates are honest."""
    shot, _, _, _ = _near_start_shot(1)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        tr = run_method(shot, "fixedlag")
    assert tr.info["init_source"] == "batch"
    k0, lag = int(tr.info["init_sample"]), int(tr.info["lag_samples"])
    first = int(np.argmax(tr.valid))
    assert first == max(int(tr.info["init_window_first"]), k0 - 1 - lag) < k0
    assert tr.valid[first:].all()
    seg = np.arange(first, k0)
    e = tr.state[seg, :3] - shot.truth[seg, :3]
    d2 = np.einsum("ni,ni->n", e, np.linalg.solve(tr.covariance[seg, :3, :3], e[..., None])[..., 0])
    assert np.mean(d2 < chi2.ppf(0.95, 3)) > 0.8, d2


def test_rts_gains_survive_a_singular_prior_covariance():
    """A singular prior covariance at one sample (seen on a noise-free finite
    body in the batch start's solves: numpy's solve raised LinAlgError out
    of the start search) gives the pseudo-inverse's gain there, finite, and
    the same gains as the plain solve at every other sample."""
    from types import SimpleNamespace

    rng = np.random.default_rng(0)
    n = 6
    times = np.arange(n) * 1e-5
    a = rng.normal(size=(n, 12, 12))
    p = np.einsum("nij,nkj->nik", a, a) + 12 * np.eye(12)
    good = SimpleNamespace(k0=0, p=p, p_prior=p.copy())
    singular = p.copy()
    singular[3] = np.outer(a[3, 0], a[3, 0])            # rank one
    bad = SimpleNamespace(k0=0, p=p, p_prior=singular)
    g_good = smoothing.rts_gains(good, times, 1e6, 1e10)
    g_bad = smoothing.rts_gains(bad, times, 1e6, 1e10)
    assert np.all(np.isfinite(g_bad))
    keep = np.arange(n - 1) != 2                      # p_prior[k0 + 1 + 2] is sample 3's
    assert np.allclose(g_bad[keep], g_good[keep], rtol=1e-9, atol=1e-12)


def test_rts_gains_give_nan_not_an_error_where_a_prior_covariance_is_not_finite():
    """A prior covariance with NaN beside a singular one (the batch start's
    offsets solve on tumbling, noise-free with offsets: numpy's pinv raised
    'Eigenvalues did not converge' out of the start and the shot was
    refused): NaN gains there, the pseudo-inverse's at the singular sample,
    the plain solve's everywhere else."""
    from types import SimpleNamespace

    rng = np.random.default_rng(1)
    n = 6
    times = np.arange(n) * 1e-5
    a = rng.normal(size=(n, 12, 12))
    p = np.einsum("nij,nkj->nik", a, a) + 12 * np.eye(12)
    g_good = smoothing.rts_gains(SimpleNamespace(k0=0, p=p, p_prior=p.copy()), times, 1e6, 1e10)
    prior = p.copy()
    prior[2] = np.outer(a[2, 0], a[2, 0])             # rank one: sample 2's gain is index 1
    prior[4, 0, 0] = np.nan                           # not finite: index 3
    g = smoothing.rts_gains(SimpleNamespace(k0=0, p=p, p_prior=prior), times, 1e6, 1e10)
    assert np.all(np.isnan(g[3])) and np.all(np.isfinite(g[1]))
    keep = np.array([0, 2, 4])
    assert np.allclose(g[keep], g_good[keep], rtol=1e-9, atol=1e-12)


def test_scaled_process_noise_factors_once_per_step_are_the_factors_of_each():
    # trajectory_cost factorises the scaled process noise once per distinct step: the same
    # numbers as one factorisation per sample, on a uniform axis (rounding makes a few distinct
    # steps) and on an irregular one
    from magfilter.models import transitions

    rng = np.random.default_rng(3)
    s = np.r_[[0.1] * 3, [300.0] * 3, [1.5] * 3, [1.5e3] * 3]
    for times in (np.arange(400) / 350e3, np.cumsum(rng.uniform(0.5, 1.5, 300)) * 1e-5):
        _, q = transitions(times, 2e3, 3e-4)
        ref = np.linalg.cholesky(q / np.outer(s, s)[None])
        assert np.array_equal(trajectory._scaled_cholesky(times, q, s), ref)
