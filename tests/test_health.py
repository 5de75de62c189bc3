"""Channel health: every injected fault is flagged, clean shots are not, and
the estimators mask what it finds and say so."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from conftest import SCENARIOS, run_cli, small_shot

from magfilter.estimators import run_method
from magfilter.evaluate import array_region, track_errors
from magfilter.health import channels_of
from magfilter.io import write_shot

DEAD, SPIKY, OFFSET, CLIPPED, FLIPPED, GAPPY = 4, 13, 7, 17, 25, 20


def faulty_sand_shot():
    """The sand-target shot with one of each fault on its own channel."""
    shot = small_shot("sand_target", noise=0.001, seed=3)
    box = np.flatnonzero(array_region(shot))
    rng = np.random.default_rng(1)
    v, sd = shot.voltage, shot.noise_std
    v[:, DEAD] = 0.0
    spikes = np.sort(rng.choice(box, 10, replace=False))
    v[spikes, SPIKY] += 80 * sd[SPIKY] * rng.choice([-1, 1], 10)
    v[:, OFFSET] += 20 * sd[OFFSET]
    rail = 0.6 * np.abs(v[:, CLIPPED]).max()
    clipped = np.abs(v[:, CLIPPED]) >= rail
    v[:, CLIPPED] = np.clip(v[:, CLIPPED], -rail, rail)
    v[:, FLIPPED] *= -1
    v[box[30]:box[40], GAPPY] = np.nan
    return shot, spikes, clipped


def quiet_analysis(shot):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return channels_of(shot)


def test_every_injected_fault_is_flagged_and_nothing_else():
    shot, spikes, clipped = faulty_sand_shot()
    ch = quiet_analysis(shot)
    assert np.flatnonzero(ch.dead).tolist() == [DEAD]
    assert np.flatnonzero(ch.flipped).tolist() == [FLIPPED]
    assert np.flatnonzero(ch.spikes[:, SPIKY]).tolist() == spikes.tolist()
    assert np.flatnonzero(ch.spikes.any(axis=0)).tolist() == [SPIKY]
    assert np.array_equal(ch.saturated[:, CLIPPED], clipped)
    assert np.flatnonzero(ch.saturated.any(axis=0)).tolist() == [CLIPPED]
    big = np.abs(ch.offset) > 3 * ch.noise_pretrigger
    assert np.flatnonzero(big).tolist() == [OFFSET]
    assert abs(ch.offset[OFFSET] - 20 * shot.noise_std[OFFSET]) < 3 * shot.noise_std[OFFSET]


@pytest.mark.parametrize("name", SCENARIOS)
@pytest.mark.parametrize("noise", [0.0, 0.001, 0.01])
def test_clean_shots_raise_no_flag(name, noise):
    ch = quiet_analysis(small_shot(name, noise=noise, seed=7))
    assert not (ch.dead.any() or ch.flipped.any() or ch.spikes.any() or ch.saturated.any())


def test_spikes_two_samples_apart_are_told_apart():
    shot = small_shot("sand_target", noise=0.001, seed=3)
    k = int(np.flatnonzero(array_region(shot))[50])
    shot.voltage[[k, k + 2, k + 5], 3] += 60 * shot.noise_std[3]
    ch = quiet_analysis(shot)
    assert np.flatnonzero(ch.spikes[:, 3]).tolist() == [k, k + 2, k + 5]


def test_a_step_is_not_a_spike():
    shot = small_shot("sand_target", noise=0.001, seed=3)
    k = int(np.flatnonzero(array_region(shot))[50])
    shot.voltage[k:, 3] += 200 * shot.noise_std[3]
    assert not quiet_analysis(shot).spikes.any()


def test_info_reports_each_fault(tmp_path):
    shot, _, _ = faulty_sand_shot()
    write_shot(shot, tmp_path / "faulty.h5")
    r = run_cli("info", tmp_path / "faulty.h5")
    assert r.returncode == 0, r.stderr
    rows = {line.split()[0]: line for line in r.stdout.splitlines() if line.startswith("    s")}
    names = shot.coils.name
    for c, flag in ((DEAD, "DEAD"), (FLIPPED, "FLIPPED"), (SPIKY, "SPIKES"), (OFFSET, "OFFSET"),
                    (CLIPPED, "CLIPPED"), (GAPPY, "GAPS")):
        assert rows[names[c]].rstrip().endswith(flag), rows[names[c]]
    assert sum(len(line.split()) > 8 for line in rows.values()) == 6   # no other channel flagged


def test_estimators_mask_what_health_finds_and_record_it():
    shot, spikes, clipped = faulty_sand_shot()
    names = shot.coils.name
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        tr = run_method(shot, "rts")
        clean = run_method(small_shot("sand_target", noise=0.001, seed=3), "rts")
    used = tr.info["channels_used"].split(",")
    assert names[DEAD] not in used and names[FLIPPED] not in used and len(used) == len(names) - 2
    masked = tr.info["channels_masked"]
    for part in (f"{names[DEAD]}:dead", f"{names[FLIPPED]}:flipped", f"{names[SPIKY]}:spikes 10",
                 f"{names[CLIPPED]}:saturated {int(clipped.sum())}", f"{names[GAPPY]}:missing"):
        assert part in masked
    e = track_errors(shot, tr)
    assert e["n_valid"] == e["n_region"]
    assert e["pos_rmse_mm"] < 1.5 * track_errors(shot, clean)["pos_rmse_mm"]
