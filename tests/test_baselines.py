"""The AFRL report's three estimators, against truth on noise-free shots."""


import warnings

import numpy as np
import pytest
from conftest import inside_box, position_rmse, small_shot

from magfilter.estimators import run_method
from magfilter.io import write_shot, write_track
from magfilter.preprocess import MagfilterWarning, analyse_channels


@pytest.fixture(scope="module")
def manoeuvre():
    return small_shot("complex_manoeuvre", noise=0.0, rate=5e3)


@pytest.fixture(scope="module")
def pointwise_track(manoeuvre):
    return run_method(manoeuvre, "pointwise")


def test_pointwise_noise_free_well_under_a_millimetre(manoeuvre, pointwise_track):
    rmse, n = position_rmse(pointwise_track, manoeuvre, inside_box(manoeuvre))
    assert n == inside_box(manoeuvre).sum()
    assert rmse < 0.5e-3  # 5 kHz: trapezoid integration error dominates (0.08 mm at 50 kHz)
    # far from the array the fit is not determined: those samples are invalid, not garbage
    far = np.min(np.linalg.norm(manoeuvre.truth[:, None, :3] - manoeuvre.coils.position[None], axis=2), axis=1) > 2.0
    assert not pointwise_track.valid[far].any()


def test_pointwise_covariance_is_honest_with_noise(sand_shot, sand_track):
    shot, tr = sand_shot, sand_track("pointwise")
    ok = tr.valid & inside_box(shot)
    e = tr.state[ok, :3] - shot.truth[ok, :3]
    z = e / np.sqrt(np.einsum("nii->ni", tr.covariance[ok, :3, :3]))
    assert ok.sum() > 100
    assert 0.3 < np.sqrt(np.mean(z ** 2)) < 3.0


def test_twosample_noise_free():
    shot = small_shot("sand_target", noise=0.0)
    tr = run_method(shot, "twosample")
    rmse, n = position_rmse(tr, shot, inside_box(shot))
    assert n > 0.9 * inside_box(shot).sum()
    assert rmse < 1e-3
    ok = tr.valid & inside_box(shot)
    v_err = np.abs(tr.state[ok, 3] - shot.truth[ok, 3])
    idx = np.flatnonzero(ok)
    air = shot.truth[idx + 1, 0] < shot.entry_x      # both samples of the pair before the bed
    # constant velocity over a step is exact in the air; in the sand, drag
    # (about 2.7e5 m/s^2) biases the two-sample model by metres per second
    assert np.max(v_err[air]) < 0.01
    assert np.median(v_err[~air]) < 20.0


def test_polynomial_noise_free_on_a_smooth_shot():
    shot = small_shot("sand_target", noise=0.0)
    tr = run_method(shot, "polynomial")
    rmse, n = position_rmse(tr, shot, inside_box(shot))
    assert n == inside_box(shot).sum()
    assert rmse < 5e-3
    assert tr.info["success"]


def test_baseline_tracks_pass_the_contract_check(tmp_path, checker, manoeuvre, pointwise_track):
    write_shot(manoeuvre, tmp_path / "s.h5")
    write_track(pointwise_track, tmp_path / "t.h5")
    out = checker(tmp_path / "s.h5", tmp_path / "t.h5")
    assert out.returncode == 0, out.stdout


def test_missing_samples_are_skipped_and_few_channels_invalid():
    shot = small_shot("sand_target", noise=0.001)
    k = np.flatnonzero(inside_box(shot))[len(np.flatnonzero(inside_box(shot))) // 2]
    shot.voltage[k - 5:k + 5, :3] = np.nan          # a gap in three channels
    shot.voltage[k + 20, 5:] = np.nan                # only five channels left at one sample
    with pytest.warns(MagfilterWarning, match="bridged"):
        tr = run_method(shot, "pointwise")
    assert tr.valid[k - 5:k + 5].all()
    assert not tr.valid[k + 20]
    assert "s0x:missing" in tr.info["channels_masked"]


def test_short_pretrigger_warns_and_uses_zero_offsets():
    shot = small_shot("sand_target", noise=0.001)
    cut = int(np.argmax(np.linalg.norm(shot.truth[:, :3], axis=1) < 1.2))
    shot.time, shot.voltage, shot.truth = shot.time[cut:], shot.voltage[cut:], shot.truth[cut:]
    with pytest.warns(MagfilterWarning, match="pre-trigger"):
        ch = analyse_channels(shot)
    assert np.all(ch.offset == 0)


def test_a_shot_with_nothing_determined_gives_an_all_invalid_track():
    shot = small_shot("sand_target", noise=0.001)
    shot.voltage = shot.voltage * 1e-4 + 1e-3 * np.nanmax(np.abs(shot.voltage)) * \
        np.random.default_rng(0).standard_normal(shot.voltage.shape)       # signal buried in noise
    shot.noise_std = None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        tr = run_method(shot, "pointwise")
    assert not tr.valid.any() and tr.state.shape == (shot.n_samples, 12)


def test_twosample_offsets_are_unknowns_of_a_joint_fit_when_not_measured():
    """No pre-trigger: the per-coil DC offsets are estimated jointly over the
    samples, each sample's 12 parameters eliminated; from the true states,
    the joint solve recovers the true offsets (drawn at ~2 noise deviations)."""
    import dataclasses

    from magfilter.config import load_config
    from magfilter.estimators import twosample
    from magfilter.estimators.fluxfit import flux_problem
    from magfilter.health import channels_of
    from magfilter.scenario import load_scenario, simulate

    sc = dataclasses.replace(load_scenario("straight_yaw"), sample_rate=25e3, start_distance=0.7, pretrigger=0,
                             offsets=0.002)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        shot = simulate(sc, noise=0.001)
        ch = channels_of(shot, load_config())
    assert not ch.offsets_measured
    seed = flux_problem(shot, ch)
    coils = shot.coils
    z = (shot.voltage - ch.offset) / ch.noise
    pb = twosample._Problem(np.where(seed.usable, z, 0.0), seed.usable, shot.time,
                            np.ascontiguousarray(coils.position.T), np.ascontiguousarray(coils.axis.T),
                            coils.sensitivity / ch.noise, seed)
    idx = np.flatnonzero(inside_box(shot))[:-1]
    o, xj = twosample.joint_offsets(pb, shot.truth.copy(), idx, 10.0)
    true = (np.asarray(shot.attrs["fault_offsets_V"]) - ch.offset) / ch.noise
    assert np.sqrt(np.mean(true ** 2)) > 1.0                     # offsets the fit must see
    assert np.sqrt(np.mean((o - true) ** 2)) < 0.3 * np.sqrt(np.mean(true ** 2))
    assert np.sqrt(np.mean(np.sum((xj[:, :3] - shot.truth[idx, :3]) ** 2, axis=1))) < 2e-3


def test_compiled_grid_start_equals_the_numpy_search(manoeuvre):
    """The compiled grid search (moment by weighted least squares at each of
    the 775 candidate positions) against the same search written with
    numpy's ``lstsq`` on the analytic Jacobian's moment columns, on samples
    across a shot and with a channel left out."""
    from magfilter.config import load_config
    from magfilter.estimators import fluxfit
    from magfilter.health import channels_of
    from magfilter.physics import flux_density_jacobian

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ch = channels_of(manoeuvre, load_config())
    pb = fluxfit.flux_problem(manoeuvre, ch)
    det, _ = fluxfit.determined_samples(pb, load_config().seed)
    cand = fluxfit.grid_candidates(pb)
    assert cand.shape == (775, 3)
    for k in np.flatnonzero(det)[:: max(int(det.sum()) // 6, 1)]:
        for cols in (np.flatnonzero(pb.usable[k]), np.flatnonzero(pb.usable[k])[1:]):
            w = 1.0 / pb.sigma[k, cols]
            best, best_cost = None, np.inf
            for p in cand:
                a = flux_density_jacobian(p[None], np.zeros((1, 3)), pb.position[cols], pb.axis[cols])[0, :, 3:]
                m, *_ = np.linalg.lstsq(a * w[:, None], pb.flux[k, cols] * w, rcond=None)
                cost = np.sum((a @ m - pb.flux[k, cols]) ** 2 * w ** 2)
                if cost < best_cost:
                    best, best_cost = np.r_[p / pb.pscale, m / pb.mscale], cost
            got = fluxfit.grid_start(pb, int(k), cols)
            np.testing.assert_allclose(got, best, rtol=1e-9, atol=1e-12 * np.abs(best).max())
