"""The source-model choice (``[model] source = "auto"``) on a point-dipole
shot where the score test asks for the multipole: the multipole must earn
its place by the Bayes factor, or the dipole's solution stays."""

import warnings
from pathlib import Path

import numpy as np
import pytest

from magfilter.data import Shot
from magfilter.estimators import run_method
from magfilter.estimators.ukf import SHAPE_BAYES_FACTOR, SHAPE_LEAD_DEVIATIONS, multipole_earns_place, shortfall
from magfilter.evaluate import track_errors
from magfilter.layouts import load_layout
from magfilter.models import transition
from magfilter.physics import SHAPE_PRIOR, coil_voltages

DATA = Path(__file__).parent / "data" / "process_model_seed16_truth.npz"


def _seed16_far() -> Shot:
    """``benchmarks/ukf_updates.py``'s process-model shot, 1 % noise, record
    from 3.5 m, seed 16 (its motion stored: the process draw depends on the
    LAPACK build; the noise draw does not): eight sensors, 50 kHz, a point
    dipole, the straight noise-free approach before the process-model part."""
    rate = 5e4
    coils = load_layout("eight")
    x = np.load(DATA)["truth"]
    n_pre = int(round((3.5 - 0.7) / 300.0 * rate))
    pre = np.array([transition(-(n_pre - k) / rate) @ x[0] for k in range(n_pre)])
    truth = np.vstack([pre, x])
    clean = coil_voltages(truth, coils.position, coils.axis, coils.sensitivity)
    sigma = 0.01 * float(np.max(np.ptp(clean, axis=0)))
    volt = clean + sigma * np.random.default_rng(10_016).standard_normal(clean.shape)
    return Shot(np.arange(truth.shape[0]) / rate, volt, coils, 1.0, None, None, np.full(len(coils), sigma), truth,
                source="process-model-16-far", attrs={}, prior=None)


@pytest.mark.parametrize("method", ["rts", "graph"])
def test_a_point_dipole_shot_the_score_test_misjudges_keeps_the_dipole(method):
    """1 % far seed 16: the score test asks for the multipole (rts 22.7 >
    16.27, graph 24.4 > 20.5) and the multipole's solution lowers the cost by
    18 (graph 40), more than the test's threshold; taken, it moved the track
    from 7.3 mm at coverage 1.00 to 23.4 mm (graph 26.7) at coverage 0.  Its
    c3 is not determined (rts's Bayes factor is also short of
    SHAPE_BAYES_FACTOR): the dipole's solution stays, the track says why, and
    its bands cover."""
    shot = _seed16_far()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        tr = run_method(shot, method, {"seed": {"workers": 1}})
    e = track_errors(shot, tr)
    assert tr.info["auto_source_score"] > tr.info["auto_source_threshold"]
    assert tr.info["source_model"] == "dipole" and "shape_c3" not in tr.info
    assert tr.info["auto_source_model"].startswith("dipole (the score test asked for the multipole")
    # rts: both criteria fail (drop 18.0 <= 24.6, c3 1.3 deviations); the graph: c3 (0.6 deviations)
    assert abs(tr.info["auto_source_c3_z"]) < SHAPE_LEAD_DEVIATIONS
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
