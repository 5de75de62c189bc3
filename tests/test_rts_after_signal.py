"""rts after the signal's cut: the track follows the data, not the motion model's prediction (issue #11)."""

import re
import warnings

import numpy as np
from conftest import joint_correlation_min_eigenvalue, sand_target_late_true_offsets, spy_chains

from magfilter.config import as_config
from magfilter.estimators import trajectory, ukf
from magfilter.evaluate import array_region, track_errors


def test_rts_follows_the_sand_after_the_last_strong_sample(monkeypatch):
    """sand_target started 0.7 m out without a pre-trigger, 1 % noise
    (hard_records' late start, seed 0), the offsets as a first pass's (the
    true ones, zero: the graph's first pass is left out for speed): the last
    sample some channel sees over ``STRONG`` deviations is inside the array,
    before the projectile's deceleration in the sand ends.  The passes leave
    the samples after it out; before the mend the track there was the motion
    model's prediction, off by up to 39 mm inside the array (RMSE 12 mm at
    coverage 0.66 with the graph's offsets); the first RTS pass's track
    follows the data (1.9 mm, 0.96).  The mechanics' chain is a covariance
    there: with the passes' gains beside the first pass's covariances the
    speeds' correlation had eigenvalues down to -0.971 and the mechanics
    refused their fit."""
    shot, ch = sand_target_late_true_offsets()
    assert ch.cut_after_signal
    chains = spy_chains(monkeypatch)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        tr = ukf.track(shot, as_config({"seed": {"workers": 1}}), method="rts", ch=ch,
                       ch_info={"auto_offsets": "the true offsets, as a first pass's"})
    said = tr.info["auto_smoother_after_signal"]
    assert said.startswith("the first RTS pass's from sample"), said
    end = int(re.search(r"from sample (\d+)", said).group(1))
    assert tr.mechanics["fit_status"] == "ok", tr.mechanics["fit_status"]
    for i, j in ((end - 1, end), (end, end + 1), (end + 20, end + 21)):
        assert joint_correlation_min_eigenvalue(chains[-1], i, j) > -1e-9, (i, j)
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
    xa, pa, said = trajectory.after_signal(x, p, xr, pr, None)
    assert xa is x and pa is p and said.startswith("the passes'")
    xb, pb, _ = trajectory.after_signal(x, p, xr, pr, 4, rest=7)
    np.testing.assert_array_equal(xb[:, 0], [0, 0, 0, 0, 1, 1, 1, 0, 0, 0])
    np.testing.assert_array_equal(pb[:, 0, 0], [0, 0, 0, 0, 1, 1, 1, 0, 0, 0])
    assert np.all(x == 0)
