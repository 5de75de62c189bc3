"""``[ukf] q_dipole_select = "slowing"``: rts's q_dipole walk also where the
track slows inside the target (session 16; hard_records_notes.md)."""

from __future__ import annotations

import warnings

from conftest import small_shot

from magfilter.config import as_config
from magfilter.estimators import run_method, ukf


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
        run, qa, qd, _ = ukf.filter_shot(shot, cfg)
        assert not ukf.stops_inside(shot, run, qa, qd)
        assert ukf.slows_inside(shot, run, qa, qd)
        tr = run_method(shot, "rts", {"seed": {"workers": 1}, "ukf": {"q_dipole_select": "slowing"}})
    said = tr.info["auto_q_dipole"]
    assert "the track slows inside the target: maximum innovation likelihood" in said, said
    assert "q_dipole_select = slowing" in said, said
    ll = dict(zip(tr.info["q_dipole_tried"], tr.info["q_dipole_log_likelihood"]))
    assert len(ll) >= 2 and ll[1e10] < 0 and ll[tr.info["q_dipole"]] == 0.0, ll
    assert ukf.RTS_Q_DIPOLE_FLOOR <= tr.info["q_dipole"] < 1e10
    tumbling = small_shot("tumbling", noise=0.01, rate=50e3, seed=3)
    assert tumbling.entry_x is None and not ukf.slows_inside(tumbling, None, qa, qd)
