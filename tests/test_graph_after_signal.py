"""The graph after the signal's cut: its track continues as the RTS pass's, with honest bands (issue #11)."""

import re
import warnings

import numpy as np
from conftest import joint_correlation_min_eigenvalue, sand_target_late_true_offsets, spy_chains

from magfilter.config import as_config
from magfilter.estimators import graph
from magfilter.evaluate import array_region, track_errors


def test_graph_track_continues_after_the_last_strong_sample(monkeypatch):
    """sand_target started 0.7 m out without a pre-trigger, 1 % noise
    (hard_records' late start, seed 0), the offsets as a first pass's (the
    true ones, zero: the first pass is left out for speed).  With ``[graph]
    signal_cut = "strong"`` the graph ends at the last sample some channel
    sees over ``STRONG`` deviations, inside the array; before the mend the samples after it were invalid (valid
    110 of the array's 164, no exit event, the mechanics "stopped inside"
    at a 4 m depth).  Now the track there is the RTS pass's: valid on
    every array sample, the exit event present, the projectile passing
    through, and the bands honest on the continued part.  The mechanics'
    chain is a covariance across the cut: joined through the RTS gain the
    joint (x_202, x_203)'s correlation had a least eigenvalue of -0.187."""
    shot, ch = sand_target_late_true_offsets()
    assert ch.cut_after_signal
    chains = spy_chains(monkeypatch)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        tr = graph.track(shot, as_config({"seed": {"workers": 1}, "graph": {"signal_cut": "strong"}}), ch=ch,
                         ch_info={"auto_offsets": "the true offsets, as a first pass's"})
    said = tr.info["auto_graph_after_signal"]
    assert said.startswith("the RTS pass's from sample") and "signal_cut = strong" in said, said
    end = int(re.search(r"from sample (\d+)", said).group(1))
    region = array_region(shot)
    assert end == tr.info["graph_samples"] + np.argmax(tr.valid)     # the graph's own samples end there
    assert end < np.flatnonzero(region)[-1]                             # the cut is inside the array
    e = track_errors(shot, tr)
    assert e["n_valid"] == e["n_region"], e
    assert {"entry", "exit"} <= set(tr.events), tr.events
    assert tr.mechanics["stopped_inside"] == 0 and tr.mechanics["fit_status"] == "ok", tr.mechanics
    tail = np.flatnonzero(region & tr.valid & (np.arange(shot.n_samples) >= end))
    err = tr.state[tail, :3] - shot.truth[tail, :3]
    nees = np.einsum("ni,ni->n", err, np.linalg.solve(tr.covariance[tail, :3, :3], err[:, :, None])[:, :, 0])
    assert tail.size > 40 and np.mean(nees < 7.815) >= 0.9, np.mean(nees < 7.815)   # chi2(3) 95 %
    assert np.max(np.linalg.norm(err, axis=1)) < 5e-3
    assert e["pos_rmse_mm"] < 3.0 and e["pos_coverage95"] >= 0.9, e
    for i, j in ((end - 1, end), (end - 1, end + 1), (end - 2, end - 1), (end, end + 1)):
        assert joint_correlation_min_eigenvalue(chains[-1], i, j) > -1e-9, (i, j)


def test_after_signal_tail_fills_from_the_cut_to_the_rts_tracks_end():
    """Without a cut nothing is filled; with one, the samples from the cut to
    ``stop`` (or to the RTS track's first non-finite sample) are the RTS
    pass's."""
    n = 10
    x, p = np.zeros((n, 12)), np.zeros((n, 12, 12))
    xr, pr = np.ones((n, 12)), np.ones((n, 12, 12))
    stop, said = graph.after_signal_tail(x, p, xr, pr, None, n)
    assert stop == 0 and said.startswith("the graph's") and np.all(x == 0)
    xr[8] = np.nan
    stop, _ = graph.after_signal_tail(x, p, xr, pr, 4, n)
    assert stop == 8
    np.testing.assert_array_equal(x[:, 0], [0, 0, 0, 0, 1, 1, 1, 1, 0, 0])
    np.testing.assert_array_equal(p[:, 0, 0], [0, 0, 0, 0, 1, 1, 1, 1, 0, 0])
