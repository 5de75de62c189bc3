"""The source-model choice (``[model] source = "auto"``) on a point-dipole
shot where the score test asks for the multipole: rts's multipole must earn
its place by the Bayes factor, or the dipole's solution stays; the graph's
score must stand out of its bootstrap null (``test_source_null.py``)."""

import warnings

import numpy as np
import pytest
from conftest import seed16_far_shot

from magfilter.estimators import run_method
from magfilter.estimators.trajectory import SHAPE_BAYES_FACTOR, SHAPE_LEAD_DEVIATIONS, multipole_earns_place, shortfall
from magfilter.evaluate import track_errors
from magfilter.physics import SHAPE_PRIOR


def test_a_point_dipole_shot_the_score_test_misjudges_keeps_the_dipole_rts():
    """1 % far seed 16: rts's score test asks for the multipole (22.7 >
    16.27) and the multipole's solution lowers the cost by 18, more than the
    test's threshold; taken, it moved the track from 7.3 mm at coverage 1.00
    to 23.4 mm at coverage 0.  Its c3 is not determined (1.3 deviations) and
    its Bayes factor is short of SHAPE_BAYES_FACTOR: the dipole's solution
    stays, the track says why, and its bands cover."""
    shot = seed16_far_shot()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        tr = run_method(shot, "rts", {"seed": {"workers": 1}})
    e = track_errors(shot, tr)
    assert tr.info["auto_source_score"] > tr.info["auto_source_threshold"]
    assert tr.info["source_model"] == "dipole" and "shape_c3" not in tr.info
    assert tr.info["auto_source_model"].startswith("dipole (the score test asked for the multipole")
    assert tr.info["auto_source_model"].endswith(": the dipole's solution kept)")
    assert abs(tr.info["auto_source_c3_z"]) < SHAPE_LEAD_DEVIATIONS
    assert e["pos_rmse_mm"] < 10.0 and e["pos_coverage95"] >= 0.9


def test_a_point_dipole_shot_the_score_test_misjudges_keeps_the_dipole_graph(seed16_graph):
    """The same shot, the graph (score 24.4 > chi2_5's 0.999 quantile 20.5;
    taken, the multipole's track was 26.7 mm at coverage 0): the score does
    not stand out of its bootstrap null, so the multipole's passes never
    run, the dipole stays, the track says why, and its bands cover."""
    shot, tr = seed16_graph
    e = track_errors(shot, tr)
    assert tr.info["auto_source_score"] > tr.info["auto_source_threshold"]
    assert tr.info["source_model"] == "dipole" and "shape_c3" not in tr.info
    assert tr.info["auto_source_model"].startswith("dipole (the score test's statistic ")
    assert "auto_source_cost_drop" not in tr.info
    assert e["pos_rmse_mm"] < 10.0 and e["pos_coverage95"] >= 0.9


def test_the_multipole_must_reach_the_bayes_factor_with_its_c3_determined():
    """The Laplace Bayes factor: the drop less ln det(prior / posterior) of
    the shape.  Seed 16's rts figures (drop 18.0, c4 and c5 barely narrower
    than their prior, c3 1.3 deviations from 0) fall short on both counts; a
    finite magnet's (the nosed body at 1 %: drop in the hundreds, c3 about
    12 deviations) passes; the same drop with c3 undetermined does not (the
    drop bought by c4 alone, as on the 1 % far shots where the test
    misjudges a point dipole); a covariance that is not positive definite
    keeps the dipole."""
    seed16 = np.diag(np.r_[0.225, 2.19, 1.65] ** 2)
    keep, log_bf, occam, limit = multipole_earns_place(18.0, seed16, SHAPE_PRIOR, 1.28)
    assert not keep and occam == pytest.approx(2 * np.log(SHAPE_PRIOR ** 3 / (0.225 * 2.19 * 1.65)))
    assert limit == pytest.approx(occam + 2 * np.log(SHAPE_BAYES_FACTOR)) and log_bf == pytest.approx(18.0 - occam)
    finite = np.diag(np.r_[0.04, 0.2, 0.15] ** 2)
    assert multipole_earns_place(120.0, finite, SHAPE_PRIOR, 12.0)[0]
    assert not multipole_earns_place(120.0, finite, SHAPE_PRIOR, 2.0)[0]
    assert not multipole_earns_place(120.0, finite, SHAPE_PRIOR, -3.8)[0]      # seed 68's c3
    assert multipole_earns_place(120.0, finite, SHAPE_PRIOR, -9.8)[0]
    assert not multipole_earns_place(30.0, finite, SHAPE_PRIOR, 12.0)[0]
    assert not multipole_earns_place(1e3, np.diag([1.0, -1.0, 1.0]), SHAPE_PRIOR, 12.0)[0]
    assert not multipole_earns_place(1e3, np.full((3, 3), np.nan), SHAPE_PRIOR, 12.0)[0]
    # what the track then says: no "not more than nan", and the c3 clause where it applies
    _, _, occam, limit = multipole_earns_place(18.0, np.full((3, 3), np.nan), SHAPE_PRIOR, 12.0)
    said = shortfall(18.0, limit, occam, 12.0)
    assert "could not be computed" in said and "nan" not in said and "c3" not in said, said
    assert shortfall(18.0, limit, occam, 1.28).endswith("not more than 5"), shortfall(18.0, limit, occam, 1.28)
    assert "not more than 40 (" in shortfall(18.0, 40.0, 25.0, 12.0) and "c3" not in shortfall(18.0, 40.0, 25.0, 12.0)
