"""The cut after the signal: after the strong samples, or no earlier than the RTS track's exit (issue #11)."""

from types import SimpleNamespace

import numpy as np
import pytest

from magfilter.estimators import trajectory


def _line(n: int = 40, exit_at: int = 20, std: float = 0.01):
    """A shot-like object with four coils on the unit square's corners
    (z = 0) and a track moving along x through it, inside the box on
    samples 10..exit_at - 1, with a position std ``std``."""
    coils = SimpleNamespace(position=np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]]))
    x = np.zeros((n, 12))
    x[:, 0] = (np.arange(n) - 9.5) / (exit_at - 10)
    x[:, 1] = 0.5
    p = np.broadcast_to(np.eye(12) * std ** 2, (n, 12, 12)).copy()
    return SimpleNamespace(coils=coils), x, p


def test_strong_rule_cuts_after_the_last_strong_sample():
    shot, x, p = _line()
    level = np.zeros(40)
    level[12:15] = trajectory.STRONG + 1
    level[15:30] = trajectory.TAIL_SEEN + 1
    cut, said = trajectory.signal_cut(shot, level, 0, x, p, rule="strong")
    assert cut == 15 and said.startswith("signal_cut = strong"), said
    assert trajectory.signal_cut(shot, level, 0, x, p)[0] == 15                  # the function's default
    assert trajectory.signal_cut(shot, level, 15, x, p, rule="strong")[0] is None   # no strong sample after first
    assert trajectory.signal_cut(shot, np.zeros(40), 0, x, p, rule="left")[0] is None
    with pytest.raises(ValueError):
        trajectory.signal_cut(shot, level, 0, x, p, rule="Left")


@pytest.mark.parametrize("std, seen_end, expected", [
    (1e-6, 30, 20),      # the track's exit (samples 10-19 inside)
    (0.01, 18, 18),      # the exit capped by the last sample over TAIL_SEEN
    (0.2, 30, 24),       # two 0.2 m deviations still reach the box on samples 20-23
])
def test_left_rule_moves_the_cut_to_the_tracks_exit(monkeypatch, std, seen_end, expected):
    monkeypatch.setattr(trajectory, "LEFT_STD", 2.0)
    shot, x, p = _line(std=std)
    level = np.zeros(40)
    level[12:15] = trajectory.STRONG + 1
    level[15:seen_end] = trajectory.TAIL_SEEN + 1
    cut, said = trajectory.signal_cut(shot, level, 0, x, p, rule="left")
    assert cut == expected and said.endswith(f"cut at sample {expected}"), said
    assert trajectory.signal_cut(shot, level, 0, rule="left")[0] == 15        # no covariance: the strong samples' cut
    assert trajectory.signal_cut(shot, level, 0, x, rule="left")[0] == 15


def test_left_rule_never_cuts_before_the_strong_samples_end():
    shot, x, p = _line()
    level = np.zeros(40)
    level[12:25] = trajectory.STRONG + 1                                      # strong after the exit (20)
    assert trajectory.signal_cut(shot, level, 0, x, p, rule="left")[0] == 25
    p[:] = np.nan                                                      # no covariance: no exit found
    level[25:] = 0.0
    level[12:15] = trajectory.STRONG + 1
    level[15:25] = 0.0
    assert trajectory.signal_cut(shot, level, 0, x, p, rule="left")[0] == 15


def test_graph_by_default_keeps_the_array_samples_to_the_rts_tracks_exit():
    """sand_target started 0.7 m out without a pre-trigger, 1 % noise, the
    true offsets as a first pass's (conftest): the last sample over
    ``STRONG`` deviations is inside the array (sample 203 of the array's
    93-256; test_graph_after_signal checks the graph ends there with
    ``[graph] signal_cut = "strong"``).  By default (``"left"``) the graph
    keeps the samples up to the RTS track's exit: its own samples reach the
    array's end, with every array sample valid and honest bands.  The
    decision text names the rule and the exit, which lies where the true
    track leaves the coils' box (the RTS track and its covariance are the
    ones signal_cut reads: without the covariance the cut stays at 203)."""
    import re
    import warnings

    from conftest import sand_target_late_true_offsets

    from magfilter.config import as_config
    from magfilter.estimators import graph
    from magfilter.evaluate import array_region, track_errors

    shot, ch = sand_target_late_true_offsets()
    region = np.flatnonzero(array_region(shot))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        tr = graph.track(shot, as_config({"seed": {"workers": 1}}), ch=ch,
                         ch_info={"auto_offsets": "the true offsets, as a first pass's"})
    said = tr.info["auto_graph_after_signal"]
    m = re.search(r"from sample (\d+)", said)
    assert m is not None and int(m.group(1)) >= region[-1], said
    assert int(m.group(1)) == tr.info["graph_samples"] + np.argmax(tr.valid)
    assert "signal_cut = left" in said and f"cut at sample {m.group(1)}" in said, said
    pos = shot.coils.position
    inside = np.all((shot.truth[:, :3] >= pos.min(axis=0)) & (shot.truth[:, :3] <= pos.max(axis=0)), axis=1)
    exit_ = int(re.search(r"leaves the coils' box \(\S+ std\) at sample (\d+)", said).group(1))
    assert 0 <= exit_ - (np.flatnonzero(inside)[-1] + 1) <= 3, (exit_, np.flatnonzero(inside)[-1])
    e = track_errors(shot, tr)
    assert e["n_valid"] == e["n_region"] and e["pos_coverage95"] >= 0.9, e
