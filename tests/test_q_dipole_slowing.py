"""``[ukf] q_dipole_select = "slowing"``: rts's q_dipole walk also where the
track slows inside the target (session 16; hard_records_notes.md)."""

from __future__ import annotations

import warnings

import numpy as np
from conftest import sand_target_late_true_offsets, small_shot

from magfilter.config import as_config
from magfilter.estimators import run_method, trajectory, ukf
from magfilter.estimators.smoothing import rts_smooth


def test_slowing_walks_q_dipole_where_the_track_slows_in_the_target():
    """sand_target (far start, 1 %, 50 kHz for speed) slows from ~760 to
    ~500 m/s between the target planes without stopping: ``auto`` keeps the
    configured q_dipole, ``slowing`` walks it down by the filter's
    innovation likelihood and says why; a shot without target planes
    (tumbling) never counts as slowing."""
    shot = small_shot("sand_target", noise=0.01, rate=50e3, seed=3)
    cfg = as_config({"seed": {"workers": 1}})
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        run, qa, qd, _ = trajectory.filter_shot(shot, cfg)
        assert not trajectory.stops_inside(shot, run, qa, qd)
        assert ukf.slows_inside(shot, run, qa, qd)
        tr = run_method(shot, "rts", {"seed": {"workers": 1}, "ukf": {"q_dipole_select": "slowing"}})
    said = tr.info["auto_q_dipole"]
    assert "the track slows inside the target: maximum innovation likelihood" in said, said
    assert "q_dipole_select = slowing" in said, said
    ll = dict(zip(tr.info["q_dipole_tried"], tr.info["q_dipole_log_likelihood"]))
    assert len(ll) >= 2 and ll[1e10] < 0 and ll[tr.info["q_dipole"]] == 0.0, ll
    assert trajectory.RTS_Q_DIPOLE_FLOOR <= tr.info["q_dipole"] < 1e10
    tumbling = small_shot("tumbling", noise=0.01, rate=50e3, seed=3)
    assert tumbling.entry_x is None and not ukf.slows_inside(tumbling, None, qa, qd)


def test_slowing_counts_a_late_start_that_begins_inside_the_target():
    """sand_target late (0.7 m out, no pre-trigger, 1 %; conftest's shot
    with the true offsets as a first pass's): the filter's first processed
    sample is already past the entry plane, so the RTS pass has no entry
    crossing; its first sample inside the target stands for the entry, and
    the track counts as slowing (it loses ~35 % of its speed by the exit
    plane) though it does not stop."""
    from magfilter import mechanics as mech

    shot, ch = sand_target_late_true_offsets()
    cfg = as_config({"seed": {"workers": 1}})
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        run, qa, qd, _ = trajectory.filter_shot(shot, cfg, ch=ch)
        xs = rts_smooth(run, shot.time, qa, qd, covariance=False)[0]
        valid = run.processed & np.all(np.isfinite(xs), axis=1)
        assert mech.crossings(xs[:, 0], valid, shot.entry_x).size == 0
        assert mech.crossings(xs[:, 0], valid, shot.exit_x).size > 0
        assert not trajectory.stops_inside(shot, run, qa, qd)
        assert ukf.slows_inside(shot, run, qa, qd)


def test_slowing_counts_a_track_that_crosses_the_entry_plane():
    """sand_target far start at 0.1 % (50 kHz, seed 3): the filter is
    processed from before the entry plane, so the RTS pass crosses it, and
    the speed there is the entry speed (the other branch of
    :func:`ukf.slows_inside`; the 1 % shots start inside the target)."""
    from magfilter import mechanics as mech

    shot = small_shot("sand_target", noise=0.001, rate=50e3, seed=3)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        run, qa, qd, _ = trajectory.filter_shot(shot, as_config({"seed": {"workers": 1}}))
        xs = rts_smooth(run, shot.time, qa, qd, covariance=False)[0]
        valid = run.processed & np.all(np.isfinite(xs), axis=1)
        assert mech.crossings(xs[:, 0], valid, shot.entry_x).size > 0
        assert not trajectory.stops_inside(shot, run, qa, qd)
        assert ukf.slows_inside(shot, run, qa, qd)
