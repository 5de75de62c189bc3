"""A track that comes to rest inside the target: from
:data:`magfilter.estimators.trajectory.REST_KEPT` after the stop rts's passes hold
the state at rest and take the samples as the offsets' measurement (``[ukf]
smoother_rest = "hold"``, the default) or leave them out (``"cut"``), where a
magnet at rest induces nothing but noise (benchmarks/results/mechanics.md,
sessions 12-13)."""

import warnings

import numpy as np
import pytest
from conftest import sand_stop_shot

from magfilter import mechanics as mech
from magfilter.estimators import run_method


def _track(n: int, stop: int, exit_speed: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """A straight track at 500 m/s along x from -1 m, decelerating at a
    constant rate from sample 40 to ``exit_speed`` at ``stop`` and steady
    after, samples 10 us apart; velocity std 2 m/s."""
    dt = 1e-5
    v = np.full(n, 500.0)
    k = np.arange(n)
    v[40:stop] = 500.0 - (500.0 - exit_speed) * (k[40:stop] - 40) / (stop - 40)
    v[stop:] = exit_speed
    x = np.zeros((n, 12))
    x[:, 3] = v
    x[:, 0] = -1.0 + np.r_[0.0, np.cumsum(v[:-1]) * dt]
    p = np.broadcast_to(np.eye(12) * 4.0, (n, 12, 12)).copy()
    return x, p


@pytest.fixture(scope="module")
def sand_stop_tracks():
    """The eight-sensor sand_stop at 1 %, seed 2 (:func:`conftest.sand_stop_shot`)
    and its rts tracks with the samples at rest cut (``[ukf] smoother_rest =
    "cut"``) and held (the default), each computed once for this module's
    tests; returns the shot, the scenario, the true stop, the cut and the
    held track."""
    cut, sc, stop = sand_stop_shot(2)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        left = run_method(cut, "rts", {"ukf": {"smoother_rest": "cut"}}, progress=False)
        held = run_method(cut, "rts", None, progress=False)                 # the default: hold
    return cut, sc, stop, left, held


def test_rest_start_is_the_first_sample_whose_velocity_is_consistent_with_zero():
    """The stop on a decelerating track: the first sample after the entry
    plane whose velocity is within chi-square 11.34 of zero (speed 6.7 m/s at
    std 2); None where the track leaves through the exit plane, has no
    target, or never comes to rest."""
    n, stop = 400, 240
    x, p = _track(n, stop)
    valid = np.ones(n, bool)
    k = mech.rest_start(x, p, valid, -0.9, 5.0)
    speed = x[:, 3]
    assert k is not None and speed[k] < 2.0 * np.sqrt(mech.REST_CHI2) and speed[k - 1] >= 2.0 * np.sqrt(mech.REST_CHI2)
    assert stop - 5 <= k <= stop
    # a velocity at rest, but before the entry plane: not the stop
    early = x.copy()
    early[10, 3:6] = 0.0
    assert mech.rest_start(early, p, valid, -0.9, 5.0) == k
    assert mech.rest_start(x, p, valid, -0.9, x[200, 0]) is None        # through the exit plane
    assert mech.rest_start(x, p, valid, None, None) is None
    x2, p2 = _track(n, stop, exit_speed=100.0)                           # slowed, never at rest
    assert mech.rest_start(x2, p2, valid, -0.9, 5.0) is None
    # a velocity block that is not positive definite (indefinite, or singular) is no rest
    bad = p.copy()
    bad[100, 3, 3] = -1.0                    # 500 m/s with a negative variance: d2 < 0 before
    bad[101, 3:6, 3:6] = 0.0                 # singular: LinAlgError before
    assert mech.rest_start(x, bad, valid, -0.9, 5.0) == k


def test_rts_leaves_out_the_record_at_rest_and_the_depth_is_honest(sand_stop_tracks):
    """Eight-sensor sand_stop at 1 %, seed 2, the record cut 8 ms after the
    true stop (so the run is short).  With the samples at rest in the passes
    (``[ukf] smoother_rest = "keep"``, before session 12) the law's depth was
    0.7680 +- 0.0015 m for 0.7636 (2.9 std long; the whole record: 5.4 std):
    the smoother fitted their noise with a track drifting towards the
    sensors.  With ``"cut"`` they are left out from 1 ms after the track comes
    to rest (0.7654 +- 0.0016, 1.1 std), and the depth is within 2 std."""
    cut, sc, stop, tr, _ = sand_stop_tracks
    m = tr.mechanics
    truth = mech.penetration_depth(np.array([float(np.linalg.norm(sc.velocity)), sc.c0, sc.drag]), np.zeros((3, 3)))[0]
    assert m["stopped_inside"] == 1
    assert abs(m["penetration_depth"] - truth) < 2.0 * m["penetration_depth_std"]
    assert abs(m["c0"] - sc.c0) < 2.5 * m["c0_std"] and abs(m["c2"] - sc.drag) < 2.5 * m["c2_std"]
    # where the passes stopped: about REST_KEPT after the stop
    from magfilter.estimators.trajectory import REST_KEPT

    text = tr.info["auto_smoother_rest"]
    assert "left out of the passes" in text, text
    first_out = int(text.split("samples from ")[1].split(" ")[0])
    rate = 1.0 / float(np.median(np.diff(cut.time)))
    assert stop <= first_out <= stop + int(round((REST_KEPT + 2e-4) * rate))
    # the samples left out are the motion model's prediction alone: not valid, as in the graph's track
    assert tr.valid[first_out - 1] and not tr.valid[first_out:].any()


def test_rest_model_holds_the_track_and_its_samples_measure_the_offsets(sand_stop_tracks):
    """The rest model (``[ukf] smoother_rest = "hold"``) on the same shot:
    from the sample where the cut would begin the track is held at rest
    (velocity 0, the position and moment constant, still valid), and the
    samples at rest, where a magnet induces nothing, measure the coils'
    offsets: their posterior std is smaller than the cut's, which has only
    the pre-trigger and the moving samples; the law's depth within 2 std."""
    _, sc, _, left, held = sand_stop_tracks
    text = held.info["auto_smoother_rest"]
    assert "held at rest from sample" in text, text
    k = int(text.split("held at rest from sample ")[1].split(" ")[0])
    assert k == int(left.info["auto_smoother_rest"].split("samples from ")[1].split(" ")[0])
    assert held.valid[k:].all()
    assert np.max(np.abs(held.state[k:, 3:6])) < 1e-2                     # m/s
    assert np.max(np.ptp(held.state[k:, :3], axis=0)) < 1e-6              # m
    assert np.max(np.ptp(held.state[k:, 6:9], axis=0)) < 1e-6 * np.linalg.norm(held.state[k, 6:9])
    ratio = held.info["smoother_offset_std_V"] / left.info["smoother_offset_std_V"]
    assert np.all(ratio < 0.8), ratio
    m = held.mechanics
    truth = mech.penetration_depth(np.array([float(np.linalg.norm(sc.velocity)), sc.c0, sc.drag]), np.zeros((3, 3)))[0]
    assert m["stopped_inside"] == 1
    assert abs(m["penetration_depth"] - truth) < 2.0 * m["penetration_depth_std"]


def test_track_depth_is_the_last_valid_sample_at_rest_and_nan_while_moving():
    """``mechanics.track_depth``: the x of the track's last valid sample from
    the entry plane with that coordinate's std where the track ends at rest
    (velocity within chi-square 11.34 of zero); NaN where the last valid
    sample still moves (a record cut before the stop) or lies before the
    entry plane."""
    from magfilter.data import Track

    n, stop = 400, 240
    x, p = _track(n, stop)
    p[:, 0, 0] = 2.5e-7
    valid = np.ones(n, bool)
    tr = Track(time=np.arange(n) * 1e-5, state=x, covariance=p, valid=valid, method="rts")
    d, sd = mech.track_depth(tr, -0.9)
    assert d == pytest.approx(x[-1, 0] + 0.9) and sd == pytest.approx(5e-4)
    tr.valid = np.arange(n) < stop - 20                                  # ends moving at ~40 m/s
    assert np.isnan(mech.track_depth(tr, -0.9)).all()
    tr.valid = np.ones(n, bool)
    assert np.isnan(mech.track_depth(tr, x[-1, 0] + 0.1)).all()         # at rest before the entry plane
    tr.valid = np.zeros(n, bool)
    assert np.isnan(mech.track_depth(tr, -0.9)).all()


def test_mechanics_carries_the_held_tracks_depth_into_the_file_and_info(sand_stop_tracks, tmp_path):
    """The held track's own depth is written to ``/mechanics`` as
    ``track_depth`` / ``track_depth_std`` (the held position from the entry
    plane), read back from the file, within 3 std of the law's truth and
    printed by ``info``."""
    from magfilter.io import read_track, write_track
    from magfilter.report import describe_track

    _, sc, _, _, held = sand_stop_tracks
    m = held.mechanics
    last = int(np.flatnonzero(held.valid)[-1])
    assert m["track_depth"] == pytest.approx(held.state[last, 0] - sc.entry_x)
    assert m["track_depth_std"] == pytest.approx(np.sqrt(held.covariance[last, 0, 0]))
    truth = mech.penetration_depth(np.array([float(np.linalg.norm(sc.velocity)), sc.c0, sc.drag]), np.zeros((3, 3)))[0]
    assert abs(m["track_depth"] - truth) < 3.0 * m["track_depth_std"]
    write_track(held, tmp_path / "t.h5")
    back = read_track(tmp_path / "t.h5").mechanics
    assert back["track_depth"] == m["track_depth"] and back["track_depth_std"] == m["track_depth_std"]
    assert "track's depth at rest" in describe_track(held)
