"""Records that are not ideal: where the record starts, its pre-trigger,
DC offsets, gain errors, dead coils, spikes, NaN gaps and zero noise."""

from __future__ import annotations

import dataclasses
import types
import warnings

import numpy as np
import pytest
from conftest import refused, run_cli

from magfilter.io import read_shot
from magfilter.scenario import load_scenario, simulate


def _sim(name="straight_yaw", noise=None, **opts):
    sc = dataclasses.replace(load_scenario(name), **opts)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return simulate(sc, noise=noise)


def test_a_late_start_is_the_same_motion_cut_later():
    far = _sim()
    late = _sim(start_distance=0.7)
    k = far.n_samples - late.n_samples
    first_plane = far.coils.position[:, 0].min()
    assert first_plane - late.truth[0, 0] == pytest.approx(0.7, abs=1e-9)
    np.testing.assert_allclose(late.truth, far.truth[k:], rtol=0, atol=1e-9)
    assert late.time[0] == 0.0 and late.attrs["record_start_distance"] == pytest.approx(0.7)


def test_pretrigger_samples_come_before_the_start_point_along_the_same_motion():
    sh = _sim(start_distance=0.7, pretrigger=40)
    fs = 1.0 / np.median(np.diff(sh.time))
    first_plane = sh.coils.position[:, 0].min()
    assert first_plane - sh.truth[40, 0] == pytest.approx(0.7, abs=1e-9)
    assert sh.truth[40, 0] - sh.truth[0, 0] == pytest.approx(40 / fs * 500.0, rel=1e-9)


def test_faults_are_what_the_options_ask_for_and_recorded():
    clean = _sim(noise=0.0, start_distance=0.7)
    sh = _sim(noise=0.0, start_distance=0.7, offsets=0.002, gain_error=0.05, dead=("s2y",), spikes=20,
              spike_height=0.05, nan_gap=20)
    ref = np.max(np.ptp(clean.voltage, axis=0))
    names = list(sh.coils.name)
    d = names.index("s2y")
    off = sh.attrs["fault_offsets_V"]
    assert np.ptp(sh.voltage[:, d]) == 0.0 and sh.voltage[0, d] == off[d]
    assert np.isnan(sh.voltage).sum() == 20
    gap_coil = names.index(sh.attrs["fault_nan_gap"].split(":")[0])
    assert np.isnan(sh.voltage[:, gap_coil]).sum() == 20
    live = [c for c in range(len(names)) if c != d]
    resid = sh.voltage[:, live] - (clean.voltage[:, live] * sh.attrs["fault_gains"][live] + off[live])
    big = np.abs(np.nan_to_num(resid)) > 1e-9 * ref
    assert big.sum() == 20 and sh.attrs["fault_spikes"] == 20     # the spikes, nothing else
    assert np.allclose(np.abs(resid[big]), 0.05 * ref)
    assert 0.0005 * ref < np.std(off) < 0.005 * ref
    assert sh.noise_std is None


def test_faults_do_not_change_the_noise_draw():
    a = _sim(noise=0.001, start_distance=0.7)
    b = _sim(noise=0.001, start_distance=0.7, offsets=0.002)
    np.testing.assert_allclose(b.voltage - b.attrs["fault_offsets_V"], a.voltage, rtol=0, atol=1e-15)


def test_simulate_command_line_options(tmp_path):
    out = tmp_path / "shot.h5"
    r = run_cli("simulate", "straight_yaw", "--out", out, "--start-distance", "0.7", "--pretrigger", "0",
                "--offsets", "0.002", "--dead", "s2y", "--spikes", "5", "--nan-gap", "10", "--noise", "0")
    assert r.returncode == 0, r.stderr
    sh = read_shot(out)
    assert sh.attrs["fault_dead"] == "s2y" and np.isnan(sh.voltage).sum() == 10
    assert sh.coils.position[:, 0].min() - sh.truth[0, 0] == pytest.approx(0.7)


def test_bad_record_options_are_refused(tmp_path):
    out = tmp_path / "shot.h5"
    assert "no coil named 'zz'" in refused("simulate", "straight_yaw", "--out", out, "--dead", "zz")
    assert "pretrigger" in refused("simulate", "straight_yaw", "--out", out, "--pretrigger", "-3")
    assert "record" in refused("simulate", "straight_yaw", "--out", out, "--start-distance", "-20")
    assert not out.exists()


def test_scenario_tables_are_checked(tmp_path):
    src = (load_scenario("straight_yaw").source)
    text = open(src).read()
    p = tmp_path / "s.toml"
    p.write_text(text + "\n[record]\nstart_distance = 0.7\n[faults]\noffsets = 0.002\nspikes = 3\n")
    sc = load_scenario(p)
    assert sc.start_distance == 0.7 and sc.offsets == 0.002 and sc.spikes == 3
    p.write_text(text + "\n[faults]\nofsets = 0.002\n")
    from magfilter.data import MagfilterError
    with pytest.raises(MagfilterError, match="ofsets"):
        load_scenario(p)


def test_a_shot_the_data_do_not_determine_gives_an_invalid_track_not_a_refusal(tmp_path):
    shot, track = tmp_path / "shot.h5", tmp_path / "track.h5"
    assert run_cli("simulate", "straight_yaw", "--out", shot, "--noise", "5", "--layout", "six").returncode == 0
    r = run_cli("track", shot, "--method", "ukf", "--out", track, "--quiet")
    assert r.returncode == 0, r.stderr
    assert "every sample invalid" in r.stderr and "Traceback" not in r.stderr
    from magfilter.io import read_track
    tr = read_track(track)
    assert not tr.valid.any() and "auto_undetermined" in tr.info
    assert "auto_undetermined" in run_cli("info", track).stdout


def _channels(shot):
    from magfilter.preprocess import analyse_channels

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return analyse_channels(shot)


def test_a_noise_free_pretrigger_measures_offsets_with_the_far_field_in_their_std():
    # noise-free: the far field 3.5 m out is all the pre-trigger holds; judged
    # against the noise floor it is quiet, and the offsets' std covers the far
    # field's bias of the mean (the true offsets are 0)
    ch = _channels(_sim(noise=0.0))
    assert ch.n_pretrigger >= 16 and ch.offset_source == "pretrigger" and "floor" in ch.noise_source
    assert np.all(ch.offset_std >= ch.noise) and np.all(np.abs(ch.offset) <= 3 * ch.offset_std)
    assert np.abs(ch.offset).max() > 0.3 * ch.noise.max()       # the bias is there: the std is not for show
    # with a far field rising through the window (0.5 m before the array) it is not quiet
    ch = _channels(_sim(noise=0.0, start_distance=0.5))
    assert ch.n_pretrigger == 0
    # the same start with noise: quiet at that noise, offsets measured to noise / sqrt(n)
    sh = _sim(noise=0.001)
    sh.noise_std = None
    ch = _channels(sh)
    assert ch.n_pretrigger >= 16 and ch.offset_source == "pretrigger" and ch.noise_source == "pretrigger"
    np.testing.assert_allclose(ch.offset_std, ch.noise / np.sqrt(ch.n_pretrigger))


def test_fixedlag_on_a_noise_free_far_record_keeps_honest_bands():
    # the pre-trigger 3.5 m out holds the far field, which biases the offsets
    # it measures at the noise floor by up to 1.6 floor deviations (the true
    # offsets are 0); fixedlag takes offsets as exact: with the biased ones
    # 0.145 mm at coverage 0.24 (session 5), with the first pass's 4e-5 mm
    from magfilter.estimators import run_method
    from magfilter.evaluate import track_errors

    shot = _sim(noise=0.0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        tr = run_method(shot, "fixedlag", {"seed": {"workers": 1}})
    e = track_errors(shot, tr)
    assert e["n_valid"] >= 0.95 * e["n_region"]
    assert e["pos_coverage95"] >= 0.9 and e["pos_rmse_mm"] < 0.01
    assert tr.info["auto_offsets_source"].startswith("first pass") and tr.info["auto_offsets_kind"] == "first pass"
    # the first pass's std, not the pre-trigger's it replaced
    assert "offsets' std carried in the measurement noise (first pass's" in tr.info["auto_offset_noise"]


def test_the_offsets_std_joins_the_noise_of_the_filters_that_take_them_as_exact():
    sh = _sim(noise=0.001)
    sh.noise_std = None
    ch = _channels(sh)
    f = ch.with_offset_noise()
    np.testing.assert_allclose(f.noise, ch.noise * np.sqrt(1.0 + 1.0 / ch.n_pretrigger))
    assert f.offset_noise and not ch.offset_noise and f.with_offset_noise() is f
    assert np.array_equal(f.offset, ch.offset) and np.array_equal(f.noise_pretrigger, ch.noise_pretrigger)
    late = _channels(_sim(noise=0.001, start_distance=0.7))     # not measured: nothing to carry
    assert late.with_offset_noise() is late


def test_without_pretrigger_or_noise_std_the_noise_comes_from_the_data():
    sh = _sim(noise=0.001, start_distance=0.7)
    true = sh.noise_std.copy()
    sh.noise_std = None
    ch = _channels(sh)
    assert ch.n_pretrigger == 0 and ch.noise_source == "data"
    np.testing.assert_allclose(ch.noise, true, rtol=0.15)
    ch0 = _channels(_sim(noise=0.0, start_distance=0.7))     # noise-free: the floor
    assert ch0.noise_source == "data+floor" and np.all(ch0.noise > 0)


def test_quantised_records_get_the_quantisation_floor():
    from magfilter.preprocess import quantisation_step

    sh = _sim(noise=0.0, start_distance=0.7)
    q = 1e-3 * np.max(np.abs(sh.voltage))
    v = np.round(sh.voltage / q) * q
    assert np.allclose(quantisation_step(v), q, rtol=1e-6)
    assert not quantisation_step(sh.voltage).any()


def test_decisions_are_in_the_track_and_info(tmp_path):
    shot, track = tmp_path / "shot.h5", tmp_path / "track.h5"
    assert run_cli("simulate", "straight_yaw", "--out", shot, "--start-distance", "0.7", "--offsets", "0.002",
                   "--layout", "six").returncode == 0
    r = run_cli("track", shot, "--method", "graph", "--out", track, "--quiet")
    assert r.returncode == 0, r.stderr
    text = run_cli("info", track).stdout
    for key in ("auto_noise_source", "auto_noise_median_V", "auto_offsets_source", "auto_calibration",
                "auto_model_error", "auto_q"):
        assert key in text
    assert "offsets: variables" in text


def test_joint_integration_constants_recover_the_field_at_a_late_start():
    from magfilter.config import load_config
    from magfilter.estimators import fluxfit
    from magfilter.estimators import pointwise as pw
    from magfilter.health import channels_of
    from magfilter.physics import coil_flux_density

    sh = _sim(noise=0.001, start_distance=0.7, sample_rate=50e3)
    cfg = load_config()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ch = channels_of(sh, cfg)
    pb = fluxfit.flux_problem(sh, ch)
    true_b0 = coil_flux_density(sh.truth[:1, :3], sh.truth[:1, 6:9], sh.coils.position, sh.coils.axis)[0]
    assert np.abs(true_b0).max() > 0.05 * np.nanmax(np.abs(pb.flux))     # a late start: b0 is not small
    det, _ = fluxfit.determined_samples(pb, cfg.seed)
    start = np.concatenate([sh.truth[:, :3] + 0.002, sh.truth[:, 6:9]], axis=1)   # 2 mm off
    b0, beta, joint = pw.coil_constants(sh, pb, start, det, False)
    assert np.abs(b0 - true_b0).max() < 0.05 * np.abs(true_b0).max()
    inside = det & np.all((sh.truth[:, :3] >= sh.coils.position.min(0))
                          & (sh.truth[:, :3] <= sh.coils.position.max(0)), axis=1)
    assert np.sqrt(np.mean(np.sum((joint[inside, :3] - sh.truth[inside, :3]) ** 2, axis=1))) < 1e-3



def test_joint_constants_with_an_unmeasured_offset_ramp_are_pinned_by_the_far_samples():
    """No pre-trigger, so the offsets are not measured and each coil's ramp is
    an unknown too: the samples outside the array (the tail rows) pin it; the
    in-array samples alone leave it nearly degenerate with the fits."""
    from magfilter.config import load_config
    from magfilter.estimators import fluxfit
    from magfilter.estimators import pointwise as pw
    from magfilter.health import channels_of
    from magfilter.physics import coil_flux_density

    sh = _sim(noise=0.001, start_distance=0.7, pretrigger=0, sample_rate=50e3)
    cfg = load_config()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ch = channels_of(sh, cfg)
    assert not ch.offsets_measured
    pb = fluxfit.flux_problem(sh, ch)
    true_b0 = coil_flux_density(sh.truth[:1, :3], sh.truth[:1, 6:9], sh.coils.position, sh.coils.axis)[0]
    det, _ = fluxfit.determined_samples(pb, cfg.seed)
    inside = np.all((sh.truth[:, :3] >= sh.coils.position.min(0)) & (sh.truth[:, :3] <= sh.coils.position.max(0)),
                    axis=1)
    ok = det & inside
    start = np.concatenate([sh.truth[:, :3] + 0.002, sh.truth[:, 6:9]], axis=1)
    walk = pw._walk_sigma(sh, ch, float(sh.time[0]), 0)
    span = float(sh.time[-1] - sh.time[0])
    ramp_noise = float(np.max(walk[-1]))            # one integrated-noise deviation at the record's end

    def errors(tail):
        b0, beta, joint = pw.coil_constants(sh, pb, start, ok, True, tail=tail, sigma=walk)
        rms = np.sqrt(np.mean(np.sum((joint[ok, :3] - sh.truth[ok, :3]) ** 2, axis=1)))
        return np.abs(b0 - true_b0).max() / np.abs(true_b0).max(), np.abs(beta).max() * span / ramp_noise, rms

    b0_err, ramp, rms = errors(True)
    assert b0_err < 0.05 and ramp < 5.0 and rms < 1e-3
    assert errors(False)[1] > 2 * ramp      # without the far samples the ramp wanders


def test_graph_calibrate_values_are_checked():
    from magfilter.config import load_config
    from magfilter.data import MagfilterError

    for ok in (True, False, "auto", "offsets", "test"):
        assert load_config(overrides={"graph": {"calibrate": ok}}).graph.calibrate == ok
    with pytest.raises(MagfilterError, match="calibrate"):
        load_config(overrides={"graph": {"calibrate": "maybe"}})
    with pytest.raises(MagfilterError, match="model_error"):
        load_config(overrides={"model": {"model_error": -0.1}})


def _far_noise_free():
    """straight_yaw far start, noise-free (the pre-trigger's offsets at the
    noise floor, biased by the far field; the true offsets are 0), its
    channels and a start near the array: the true state and a small
    covariance."""
    shot = _sim(noise=0.0)
    ch = _channels(shot)
    k0 = int(np.argmax(shot.truth[:, 0] > shot.coils.position[:, 0].min() - 0.7))
    p0 = np.diag(np.r_[[1e-3 ** 2] * 3, [1.0 ** 2] * 3, [1e-3 ** 2] * 3, [1.0] * 3])
    return shot, ch, k0, p0


def test_the_far_field_correction_replaces_the_offsets_std_it_was_made_of():
    # the pre-trigger's std at the noise floor is its far field's trend (at
    # least the floor); once the far field is taken out, that std is the
    # corrected estimate's (the start's covariance through the prediction),
    # not the pre-trigger's added again, and it still covers the error
    from magfilter.preprocess import far_field_offsets

    shot, ch, k0, p0 = _far_noise_free()
    assert ch.offset_kind == "pretrigger" and np.all(ch.offset_std >= ch.noise)
    got = far_field_offsets(shot, ch, k0, shot.truth[k0], p0)
    assert got.offset_kind == "pretrigger less far field" and got.far_field_V is not None
    # (the z coils keep much of their far field: the 400 Hz yaw in the window is not the start's
    # constant moment; the trend left in the window keeps their std near the pre-trigger's)
    assert np.median(got.offset_std / ch.offset_std) < 0.3
    assert np.all(np.abs(got.offset) <= 3 * got.offset_std)       # the true offsets are 0
    assert np.median(np.abs(got.offset) / np.abs(ch.offset)) < 0.1
    np.testing.assert_allclose(got.with_offset_noise().noise, np.hypot(ch.noise, got.offset_std))
    # without the start's covariance the pre-trigger's std is kept (it bounds the corrected mean's error)
    assert np.array_equal(far_field_offsets(shot, ch, k0, shot.truth[k0]).offset_std, ch.offset_std)
    # done once: the corrected offsets are not corrected again
    assert far_field_offsets(shot, got, k0, shot.truth[k0], p0) is got


def test_every_route_into_the_offsets_replaces_their_std_and_kind_together():
    from magfilter.estimators.trajectory import start_offsets

    shot, ch, k0, p0 = _far_noise_free()
    c = ch.offset.size
    fp = ch.with_offsets(ch.offset + 1e-9, np.full(c, 2e-9), "first pass", "first pass (test)")
    assert fp.offsets_from_data and fp.offsets_measured and not fp.offsets_exact
    np.testing.assert_allclose(fp.with_offset_noise().noise, np.hypot(ch.noise, 2e-9))  # not the pre-trigger's
    inflated = ch.with_offset_noise()
    assert inflated.offset_noise
    bs = start_offsets(inflated, {"init_offsets_V": np.zeros(c), "init_offsets_std_V": np.full(c, 3e-9),
                                  "init_window_first": 5})
    assert bs.offset_kind == "batch start" and not bs.offset_noise
    np.testing.assert_allclose(bs.noise, ch.noise)                 # the old std out of the noise again
    np.testing.assert_allclose(bs.with_offset_noise().noise, np.hypot(ch.noise, 3e-9))
    with pytest.raises(ValueError):
        ch.with_offsets(ch.offset, None, "guess", "?")


def test_the_late_sample_cut_is_one_rule_for_rts_and_the_graph():
    shot, ch, k0, p0 = _far_noise_free()
    noisy = _channels(_sim(noise=0.001))
    assert ch.noise_floored and ch.cut_after_signal                 # noise-free: the floor
    assert not noisy.noise_floored and not noisy.cut_after_signal   # a pre-trigger's offsets, noisy
    c = noisy.offset.size
    assert noisy.with_offsets(noisy.offset, np.ones(c), "first pass", "fp").cut_after_signal
    assert dataclasses.replace(noisy, first_pass_failed=True).cut_after_signal
    late = _channels(_sim(noise=0.001, start_distance=0.7))
    assert late.offset_kind == "none" and not late.cut_after_signal
    assert late.noise_floored == ("+floor" in late.noise_source)


def test_rts_cuts_the_tail_of_a_noise_free_record_as_the_graph_does():
    # rts's smoother cut the tail only where no pre-trigger measured the
    # offsets; on a noise-free far record (a pre-trigger at the noise floor)
    # the graph cut it and rts did not
    from magfilter.config import load_config
    from magfilter.estimators import trajectory

    shot, ch, k0, p0 = _far_noise_free()
    cfg = load_config()
    ch = dataclasses.replace(ch, noise=np.maximum(ch.noise, 1e-3 * np.abs(shot.voltage).max()))
    with np.errstate(invalid="ignore"):
        strong = np.flatnonzero(np.nanmax(np.abs((shot.voltage - ch.offset) / ch.noise), axis=1) > trajectory.STRONG)
    assert strong[-1] < shot.n_samples - 50                       # a tail after the signal
    x, p, run = trajectory.trajectory_smooth(shot, ch, shot.truth, k0, 1e6, 1e10, cfg, passes=1)
    assert run is not None and not np.any(run.n_used[strong[-1] + 1:])
    assert np.any(run.n_used[k0:strong[-1] + 1])


def test_first_pass_rejected_says_the_far_field_corrected_pretrigger_offsets_are_in_force(monkeypatch):
    # where the first pass's offsets do not raise the likelihood, the
    # offsets in force are the pre-trigger's less the far field (which the
    # comparison scored), and auto_offsets says so (it said "none")
    from magfilter.config import load_config
    from magfilter.estimators import graph, offsets

    shot, ch, k0, p0 = _far_noise_free()
    seen = {}

    def fake_batch(sh, cfg, progress=False, ch=None, ch_info=None):
        seen["ch"] = ch
        return types.SimpleNamespace(info={"offset_estimate_V": 50.0 * ch.noise, "offset_std_V": ch.noise})

    monkeypatch.setattr(graph, "batch", fake_batch)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        got, info = offsets.first_pass_offsets(shot, ch, load_config())
    assert seen["ch"].offset_kind == "pretrigger less far field"   # the graph starts from those
    assert got.offset_kind == "pretrigger less far field" and got.far_field_V is not None
    assert info["auto_offsets"].startswith("pretrigger less far field in force: the first-pass offsets did not")


def test_the_filters_auto_attrs_are_words_and_scalars():
    # auto_offsets_far_field_V was an array among them, carrying data to the first pass
    from magfilter.estimators import run_method

    shot = _sim(noise=0.001)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        tr = run_method(shot, "rts", {"seed": {"workers": 1}})
    auto = {k: v for k, v in tr.info.items() if k.startswith("auto_")}
    assert auto and all(np.ndim(v) == 0 for v in auto.values()), [k for k, v in auto.items() if np.ndim(v)]
    assert tr.info["auto_offsets_kind"] == "pretrigger less far field"
    assert tr.info["auto_offsets_far_field"].startswith("the far field in the")


def test_far_field_said_gives_the_reason_it_did_nothing():
    from magfilter.estimators.trajectory import far_field_said
    from magfilter.preprocess import far_field_offsets

    shot, ch, k0, p0 = _far_noise_free()
    late = _channels(_sim(noise=0.001, start_distance=0.7))
    assert "no pre-trigger measured" in far_field_said(late)
    fp = ch.with_offsets(ch.offset, ch.noise, "first pass", "first pass (test)")
    assert "not in force (first pass" in far_field_said(far_field_offsets(shot, fp, k0, shot.truth[k0], p0))
    inside = far_field_offsets(shot, ch, ch.n_pretrigger - 1, shot.truth[0], p0)
    assert "inside the pre-trigger" in far_field_said(inside)


def test_the_causal_filter_takes_the_far_field_corrected_offsets_std_from_its_start(monkeypatch):
    # the Tracker's far-field correction is given its start's covariance, as
    # filter_shot's is: the std in force is the corrected estimate's, not the
    # pre-trigger's (made of the far field's trend) carried over (was: 5x
    # larger here, the pre-trigger's)
    import magfilter.preprocess as pre
    from magfilter.config import load_config
    from magfilter.estimators import ukf

    calls, real = [], pre.far_field_offsets

    def spy(shot, ch, k0, x0, p0=None):
        calls.append((ch, k0, p0, real(shot, ch, k0, x0, p0)))
        return calls[-1][-1]

    monkeypatch.setattr(pre, "far_field_offsets", spy)
    shot = _far_noise_free()[0]
    _, tr = ukf.causal_run(shot, load_config())
    assert tr.running and calls
    ch, k0, p0, got = calls[-1]
    assert k0 == tr.init[0] and p0 is not None and np.array_equal(p0, tr.init[2])
    assert got.offset_kind == "pretrigger less far field" and tr._ch.offset_kind == got.offset_kind
    assert np.median(got.offset_std / ch.offset_std) < 0.3
    np.testing.assert_array_equal(tr._ch.offset_std, got.offset_std)
    np.testing.assert_allclose(tr._ch.noise, np.hypot(ch.noise, got.offset_std), rtol=1e-12)


def test_a_pretrigger_holding_the_far_field_gets_the_first_pass():
    """tumbling started 0.7 m out has 28-29 samples that pass the quiet test
    while they hold ~3 noise deviations of far field: the first pass runs
    there (its offsets within 0.5 deviations rms of the true ones, the
    window's raw mean ~2.8 off), and a far start keeps its pre-trigger."""
    from magfilter.config import as_config
    from magfilter.estimators.offsets import shot_channels
    from magfilter.preprocess import analyse_channels

    cfg = as_config({"seed": {"workers": 1}})
    sc = dataclasses.replace(load_scenario("tumbling"), start_distance=0.7, pretrigger=0, offsets=0.002)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        shot = simulate(sc, noise=0.001, seed=sc.seed)
        raw = analyse_channels(shot)
        ch, info = shot_channels(shot, cfg)
    true = np.asarray(shot.attrs["fault_offsets_V"], float)
    assert raw.offset_kind == "pretrigger"
    assert np.sqrt(np.mean(((raw.offset - true) / shot.noise_std) ** 2)) > 2.0
    assert ch.offset_kind == "first pass" and "holding the far field" in ch.offset_source
    assert np.sqrt(np.mean(((ch.offset - true) / shot.noise_std) ** 2)) < 0.5
    far = dataclasses.replace(load_scenario("tumbling"), offsets=0.002)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        chf, _ = shot_channels(simulate(far, noise=0.001, seed=far.seed), cfg)
    assert chf.offset_kind == "pretrigger"


def test_the_causal_filter_on_a_pretrigger_holding_the_far_field():
    """tumbling started 0.7 m out: the Tracker's 22-sample pre-trigger holds
    up to ~7 noise deviations of far field.  Its start is fitted again about
    the offsets less the far field predicted from it, and the corrected
    offsets keep a std of at least that far field (in the noise and the
    published covariances): their error 0.45 deviations rms here (1.34 when
    corrected from the first fit's start, the filter then re-seeded three
    times).  A far start's pre-trigger is left as it was."""
    from magfilter.config import as_config
    from magfilter.estimators import ukf

    cfg = as_config({"seed": {"workers": 1}})
    sc = dataclasses.replace(load_scenario("tumbling"), start_distance=0.7, pretrigger=0, offsets=0.002)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        shot = simulate(sc, noise=0.001, seed=sc.seed)
        _, tr = ukf.causal_run(shot, cfg)
    ch = tr._ch
    err = (ch.offset - np.asarray(shot.attrs["fault_offsets_V"], float)) / shot.noise_std
    assert ch.offset_kind == "pretrigger less far field" and "std at least the far field" in ch.offset_source
    assert np.max(np.abs(ch.far_field_V) / shot.noise_std) > 1.0
    assert np.all(ch.offset_std >= np.abs(ch.far_field_V))
    assert np.sqrt(np.mean(err ** 2)) < 0.7
    assert "fitted" in tr.start_info["auto_init"] and "time(s) more" in tr.start_info["auto_init"]
    assert tr._cons is not None and tr.recoveries == []
    far = dataclasses.replace(load_scenario("tumbling"), offsets=0.002)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        _, trf = ukf.causal_run(simulate(far, noise=0.001, seed=far.seed), cfg)
    assert trf._ch.offset_kind == "pretrigger less far field" and "std at least" not in trf._ch.offset_source
    assert "time(s) more" not in trf.start_info["auto_init"]
    # its consider term is the pre-trigger mean's error alone ([ukf] consider_offsets = "all"; session 12)
    assert trf._cons is not None and np.allclose(trf._cons[2], (trf._ch.offset_std / trf._ch.noise) ** 2)


@pytest.fixture(scope="module")
def tumbling_late_1pc():
    """tumbling started 0.7 m out at 1 %, seed 1 (session 18's far-field refit shot) and its channels."""
    from magfilter.config import as_config
    from magfilter.health import channels_of

    sc = dataclasses.replace(load_scenario("tumbling"), start_distance=0.7, pretrigger=0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        shot = simulate(sc, noise=0.01, seed=sc.seed + 1000)
        ch = channels_of(shot, as_config({"seed": {"workers": 1}}))
    return shot, ch


def test_the_whole_record_start_is_refitted_about_offsets_less_a_far_field_below_one_samples_noise(tumbling_late_1pc):
    """tumbling started 0.7 m out at 1 %, seed 1: the 58-sample "pre-trigger"
    holds up to 0.75 noise deviations of far field (under one sample's
    noise, so no first pass, but ~6 of the mean's own error), and the
    whole-record batch start fitted about that mean was 17 mm off at a 3 mm
    std (position NEES 57; fixedlag coverage 0.77).  With the opt-in
    ``[seed] far_refit = "mean"``, refitted about the offsets less the far
    field, it covers its error; the default keeps aca9062's start (no
    refit: the far field is under one sample's noise).  (The batch scan
    alone, twice, ~8 s CPU: the one shot where the rule decides.)"""
    from magfilter.config import as_config
    from magfilter.estimators import trajectory

    shot, ch = tumbling_late_1pc
    assert ch.offset_kind == "pretrigger" and ch.offsets_exact
    for rule in ("mean", "sample"):
        cfg = as_config({"seed": {"workers": 1, "far_refit": rule}})
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            (k0, x0, p0), info, _ = trajectory.scan_start(shot, ch, cfg)
        e = x0[:3] - shot.truth[k0, :3]
        nees = e @ np.linalg.solve(p0[:3, :3], e)
        assert f'far_refit = "{rule}"' in info["auto_far_refit"]
        if rule == "mean":
            assert nees < 9.35                                 # chi-square(3)'s 97.5 % point
            assert "time(s) more" in info["auto_init"] and "of its mean's error" in info["auto_init"]
            assert "earlier accepted attempt(s) refused" in info["auto_init"]     # the refit at 288 (below)
        else:
            assert nees > 9.35 and "time(s) more" not in info["auto_init"]


def _before_first_accepted(shot, ch, cfg):
    """The default rule's whole-record search (:func:`~magfilter.estimators.trajectory.scan_start`'s
    attempts) just before its first accepted attempt: a copy of the :class:`BatchStart`, that attempt's
    sample and the window's first sample."""
    import copy

    from magfilter.estimators import trajectory

    w, first = int(cfg.seed.init_window), max(int(ch.trigger), 0)
    search = trajectory.BatchStart(cfg)
    for end in range(first + 2 * w - 1, shot.n_samples - 1, int(cfg.seed.start_stride)):
        before = copy.deepcopy(search)
        if search.attempt(shot, ch, end, first) is not None:
            return before, end, first
    raise AssertionError("no accepted attempt")


def test_the_mean_rule_refuses_a_moving_refit_not_accepted_and_keeps_the_first_fit_under_far_field_shift(
        tumbling_late_1pc, monkeypatch):
    """``[seed] far_refit = "mean"`` on the shot above, at the default rule's
    first accepted whole-record attempt (sample 288; each from a copy of the
    search just before it, the rule swapped in): the refit about the
    offsets less the far field moves the start by more than its std and is
    not accepted (no determined window once the offsets are corrected), so
    the attempt is refused and counted; with :data:`FAR_FIELD_SHIFT` above
    that move, the first fit is kept, the default rule's to the bit.  (Three
    attempts, ~2 s CPU.)"""
    import copy

    from magfilter.config import as_config
    from magfilter.estimators import trajectory

    shot, ch = tumbling_late_1pc
    sample = as_config({"seed": {"workers": 1}})
    mean = as_config({"seed": {"workers": 1, "far_refit": "mean"}})
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        before, end, first = _before_first_accepted(shot, ch, sample)

        def search(cfg):
            got = copy.deepcopy(before)
            got.cfg = cfg
            return got

        sampled = search(sample)
        base = sampled.attempt(shot, ch, end, first)
        assert sampled._tried is None           # the mean rule's shift: not formed under the default
        refusing = search(mean)
        assert base is not None and refusing.attempt(shot, ch, end, first) is None
        assert refusing.far_refused == 1 and refusing._tried is not None
        monkeypatch.setattr(trajectory, "FAR_FIELD_SHIFT", 1e9)
        kept = search(mean)
        got = kept.attempt(shot, ch, end, first)
    assert got is not None and kept.far_refused == 0 and "time(s) more" not in got[1]["auto_init"]
    assert np.array_equal(got[0][1], base[0][1]) and np.array_equal(got[0][2], base[0][2])
    assert got[1]["auto_init"] == base[1]["auto_init"]


def test_a_failed_pointwise_seed_is_no_evidence_for_the_first_pass_offsets(monkeypatch):
    # process-model campaign, 1 % noise, 0.7 m out, seed 21: the analysed
    # (zero) offsets' pointwise seed failed, so their score was -inf and the
    # first pass's offsets were kept on a +inf gain although they were wrong
    # (rts 34x its bound); both are now scored from the filters' own start
    from magfilter.config import load_config
    from magfilter.data import MagfilterError
    from magfilter.estimators import graph, offsets, seed, trajectory

    shot = _sim(noise=0.001, start_distance=0.7)
    ch = _channels(shot)
    assert ch.offset_kind == "none"            # the true offsets are 0
    k0 = int(np.argmax(shot.truth[:, 0] > shot.coils.position[:, 0].min()))
    p0 = np.diag(np.r_[[1e-3 ** 2] * 3, [1.0 ** 2] * 3, [1e-3 ** 2] * 3, [1.0] * 3])

    def pointwise(sh, cfg, c, *a, **k):
        if c.offset_kind == "none":
            raise MagfilterError("test", "seed", "no pointwise seed")
        return k0, shot.truth[k0], p0, {}

    monkeypatch.setattr(graph, "batch", lambda sh, cfg, progress=False, ch=None, ch_info=None: types.SimpleNamespace(
        info={"offset_estimate_V": 30.0 * ch.noise, "offset_std_V": ch.noise}))
    monkeypatch.setattr(seed, "initial_state", pointwise)
    monkeypatch.setattr(trajectory, "start_state", lambda sh, c, cfg, source=None: (k0, shot.truth[k0], p0, {}, None))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        got, info = offsets.first_pass_offsets(shot, ch, load_config())
    assert got.offset_kind == "none", info["auto_offsets"]
    assert "scored from the filters' own starts" in info["auto_offsets"]


def test_a_wrong_far_field_correction_is_no_rival_the_first_pass_need_only_beat(monkeypatch):
    # late 1 % process-model seed 3: the far field predicted in the window
    # from a start 3.6 ms later was 6-14 noise deviations where the window
    # held ~1; the window was called held, the first pass's offsets (1.40
    # deviations rms off) beat only those corrected ones (12.5 off) and were
    # kept, though the raw window's (0.40 off) were better: the raw ones are
    # now a rival too, and stay where they score higher
    from magfilter import preprocess
    from magfilter.config import load_config
    from magfilter.estimators import graph, offsets, trajectory

    shot = _sim(noise=0.001)                   # far start: the raw pre-trigger's offsets are right (true 0)
    ch = _channels(shot)
    assert ch.offset_kind == "pretrigger" and ch.offsets_exact
    k0 = int(np.argmax(shot.truth[:, 0] > shot.coils.position[:, 0].min() - 0.7))
    p0 = np.diag(np.r_[[1e-3 ** 2] * 3, [1.0 ** 2] * 3, [1e-3 ** 2] * 3, [1.0] * 3])

    def wrong_far_field(sh, c, *a, **k):
        ff = 10.0 * c.noise
        return c.with_offsets(c.offset - ff, c.offset_std, "pretrigger less far field", "a wrong far field",
                              far_field_V=ff)

    monkeypatch.setattr(preprocess, "far_field_offsets", wrong_far_field)
    monkeypatch.setattr(trajectory, "start_state", lambda sh, c, cfg, source=None: (k0, shot.truth[k0], p0, {}, None))
    # the first pass's offsets: 3 deviations off the truth, 7 better than the corrected ones
    monkeypatch.setattr(graph, "batch", lambda sh, cfg, progress=False, ch=None, ch_info=None: types.SimpleNamespace(
        info={"offset_estimate_V": 7.0 * ch.noise, "offset_std_V": 0.5 * ch.noise}))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        got, info = offsets.first_pass_offsets(shot, ch, load_config())
    assert got.offset_kind == "pretrigger", info["auto_offsets"]
    np.testing.assert_allclose(got.offset, ch.offset)
