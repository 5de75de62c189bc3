"""The speed check judges the time unit where the projectile moves."""

import warnings

import numpy as np
import pytest

from magfilter.data import Track
from magfilter.plausibility import speed_warning
from magfilter.scenario import load_scenario, simulate


@pytest.fixture(scope="module")
def sand_stop_truth_track():
    """A track equal to sand_stop's truth (the projectile at rest inside the
    target for most of the record), its position known to 1 mm."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        shot = simulate(load_scenario("sand_stop"), noise=0.001, seed=0)
    n = len(shot.time)
    cov = np.broadcast_to(np.eye(12) * 1e-6, (n, 12, 12)).copy()
    return Track(shot.time, shot.truth.copy(), cov, np.ones(n, bool), "rts")


def _scaled(track, factor):
    """The track with its velocities times ``factor`` (the time unit read wrong)."""
    state = track.state.copy()
    state[:, 3:6] *= factor
    return Track(track.time * (1 / factor), state, track.covariance, track.valid, track.method)


def test_a_projectile_at_rest_inside_the_target_is_no_unit_mistake(sand_stop_truth_track):
    speed = np.linalg.norm(sand_stop_truth_track.state[:, 3:6], axis=1)
    assert np.median(speed) < 1.0 < speed.max()          # most samples at rest: the case guarded
    assert speed_warning(sand_stop_truth_track) is None


def test_time_in_ms_read_as_seconds_still_warns(sand_stop_truth_track):
    text = speed_warning(_scaled(sand_stop_truth_track, 1e-3))
    assert text is not None and "time is probably in a smaller unit read as seconds" in text, text


def test_time_in_seconds_read_as_ms_names_that_cause(sand_stop_truth_track):
    text = speed_warning(_scaled(sand_stop_truth_track, 1e3))
    assert text is not None and "time is probably in seconds read as a smaller unit" in text, text
