"""rts after the signal's cut: the track follows the data, not the motion model's prediction (issue #11)."""

import dataclasses
import warnings

import numpy as np

from magfilter.config import as_config
from magfilter.estimators import ukf
from magfilter.evaluate import array_region, track_errors
from magfilter.health import channels_of
from magfilter.scenario import load_scenario, simulate


def test_rts_follows_the_sand_after_the_last_strong_sample():
    """sand_target started 0.7 m out without a pre-trigger, 1 % noise
    (hard_records' late start, seed 0), the offsets as a first pass's (the
    true ones, zero: the graph's first pass is left out for speed): the last
    sample some channel sees over ``STRONG`` deviations is inside the array,
    before the projectile's deceleration in the sand ends.  The passes leave
    the samples after it out; before the mend the track there was the motion
    model's prediction, off by up to 39 mm inside the array (RMSE 12 mm at
    coverage 0.66 with the graph's offsets); the first RTS pass's track
    follows the data (1.9 mm, 0.96)."""
    sc = dataclasses.replace(load_scenario("sand_target"), start_distance=0.7, pretrigger=0)
    cfg = as_config({"seed": {"workers": 1}})
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        shot = simulate(sc, noise=0.01, seed=sc.seed)
        ch = channels_of(shot, cfg)
        ch = dataclasses.replace(ch, offset=np.zeros_like(ch.noise), offset_kind="first pass",
                                 offset_source="first pass (the true offsets)")
        assert ch.cut_after_signal
        tr = ukf.track(shot, cfg, method="rts", ch=ch, ch_info={"auto_offsets": "the true offsets, as a first pass's"})
    assert tr.info["auto_smoother_after_signal"].startswith("the first RTS pass's from sample")
    region = array_region(shot)
    e = track_errors(shot, tr)
    assert e["n_valid"] == e["n_region"]
    err = 1e3 * np.linalg.norm(tr.state[region, :3] - shot.truth[region, :3], axis=1)
    assert np.max(err) < 8.0, np.max(err)
    assert e["pos_rmse_mm"] < 3.0 and e["pos_coverage95"] >= 0.9, e


def test_after_signal_keeps_the_passes_track_where_they_kept_the_tail():
    """Without a cut the passes' track is returned as it is; with one, only
    the samples from the cut to the rest cut are the first pass's."""
    n = 10
    x, p = np.zeros((n, 12)), np.zeros((n, 12, 12))
    xr, pr = np.ones((n, 12)), np.ones((n, 12, 12))
    xa, pa, said = ukf.after_signal(x, p, xr, pr, None)
    assert xa is x and pa is p and said.startswith("the passes'")
    xb, pb, _ = ukf.after_signal(x, p, xr, pr, 4, rest=7)
    np.testing.assert_array_equal(xb[:, 0], [0, 0, 0, 0, 1, 1, 1, 0, 0, 0])
    np.testing.assert_array_equal(pb[:, 0, 0], [0, 0, 0, 0, 1, 1, 1, 0, 0, 0])
    assert np.all(x == 0)
