"""Records that are not ideal: where the record starts, its pre-trigger,
DC offsets, gain errors, dead coils, spikes, NaN gaps and zero noise."""

from __future__ import annotations

import dataclasses
import warnings

import numpy as np
import pytest

from magfilter.io import read_shot
from magfilter.scenario import load_scenario, simulate

from conftest import refused, run_cli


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
