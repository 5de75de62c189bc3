"""The source test's parametric-bootstrap null: where the Bayes factor and
c3 rule (``ukf.multipole_earns_place``) refuse a multipole the score test
asked for, records simulated at the dipole's solution measure the score's
null on the shot's own motion, and the multipole is kept where its score
and its one-step c3 both stand out of that null."""

import warnings

import numpy as np
import pytest
from scipy.stats import chi2
from test_source_selection import _seed16_far

from magfilter.estimators import graph as graph_mod
from magfilter.estimators import run_method
from magfilter.estimators.ukf import (
    SHAPE_TEST_PROBABILITY,
    SOURCE_NULL_C3,
    SOURCE_NULL_DRAWS,
    null_deviation,
    null_threshold,
)


def test_the_null_quantile_is_that_of_the_matched_scaled_chi_square():
    """Draws of 3 chi^2_6: the moment match finds g = 3, h = 6 and their
    0.999 quantile; too few finite draws, or none spread, give no
    threshold (the multipole is not kept)."""
    draws = 3.0 * np.random.default_rng(3).chisquare(6, 20_000)
    thr, g, h = null_threshold(draws)
    assert g == pytest.approx(3.0, rel=0.05) and h == pytest.approx(6.0, rel=0.05)
    assert thr == pytest.approx(3.0 * chi2.ppf(SHAPE_TEST_PROBABILITY, 6), rel=0.05)
    assert null_threshold(np.array([np.nan, 2.0, np.nan]))[0] == np.inf
    assert null_threshold(np.array([2.0, 2.0, 2.0]))[0] == np.inf
    assert null_deviation(5.0, np.array([0.0, 2.0])) == pytest.approx(5.0 / np.sqrt(2.0) - 1.0 / np.sqrt(2.0))
    assert null_deviation(5.0, np.array([1.0])) == 0.0


def _fake_null(score_scale: float, c3_std: float):
    """A stand-in for ``graph.score_null``: SOURCE_NULL_DRAWS seeded draws,
    the score ``score_scale chi^2_5`` and the one-step c3 normal with std
    ``c3_std`` about 0, one draw failed (NaN); the calls are recorded."""
    calls = []

    def null(*args, **kwargs):
        calls.append(args)
        rng = np.random.default_rng(7)
        out = np.column_stack([score_scale * rng.chisquare(5, SOURCE_NULL_DRAWS),
                               c3_std * rng.standard_normal(SOURCE_NULL_DRAWS)])
        out[0] = np.nan
        return out

    return null, calls


@pytest.mark.parametrize("score_scale, c3_std, kept", [(0.3, 0.05, True), (0.3, 1.0, False), (5.0, 0.05, False)],
                         ids=["both-stand-out", "c3-within-null", "score-within-null"])
def test_the_graph_keeps_the_multipole_only_where_score_and_c3_both_stand_out_of_the_null(monkeypatch, score_scale,
                                                                                           c3_std, kept):
    """1 % far seed 16's graph (score 24.4 > 20.5, refused by the Bayes/c3
    rule, one-step c3 0.6 of its std) with its bootstrap replaced by a given
    null: a narrow one (score 0.3 chi^2_5, 0.999 quantile about 6; c3 std
    0.05, so 0.6 is > 3.29 of its deviations) rescues the multipole and the
    track says why; a null the c3 or the score lies within keeps the
    dipole."""
    null, calls = _fake_null(score_scale, c3_std)
    monkeypatch.setattr(graph_mod, "score_null", null)
    shot = _seed16_far()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        tr = run_method(shot, "graph", {"seed": {"workers": 1}})
    info = tr.info
    assert len(calls) == 1
    draws = null()
    thr = null_threshold(draws[:, 0], SHAPE_TEST_PROBABILITY)[0]
    c3 = null_deviation(info["auto_source_shape_c3"] / info["auto_source_shape_c3_std"], draws[:, 1])
    assert info["auto_source_null_threshold"] == pytest.approx(thr)
    assert info["auto_source_null_c3_z"] == pytest.approx(c3)
    assert info["auto_source_null_draws"] == SOURCE_NULL_DRAWS - 1
    assert (info["auto_source_score"] > thr) == (score_scale < 1.0)
    assert (abs(c3) > SOURCE_NULL_C3) == (c3_std < 0.1)
    text = info["auto_source_model"]
    if kept:
        assert info["source_model"] == "multipole" and "shape_c3" in info
        assert text.startswith("multipole (score test ")
        assert f"but the score exceeds {thr:.4g}, the {SHAPE_TEST_PROBABILITY:g} quantile of its parametric-" \
               f"bootstrap null ({SOURCE_NULL_DRAWS - 1} draws at the dipole's solution" in text
        assert f"its one-step c3 is {c3:.3g} of the null's deviations" in text
    else:
        assert info["source_model"] == "dipole" and "shape_c3" not in info
        assert text.startswith("dipole (the score test asked for the multipole")
        assert f"(its {SHAPE_TEST_PROBABILITY:g} quantile {thr:.4g}) and the one-step c3 {c3:.3g} null " \
               "deviations" in text and text.endswith("do not both stand out: the dipole's solution kept)")


def test_the_graph_measures_the_null_where_the_rule_refuses_and_keeps_a_point_dipole():
    """1 % far seed 16 (a point dipole, the graph's score 24.4 > 20.5, the
    rule refuses: c3 0.6 deviations): the bootstrap runs, its null is
    inflated as the shot's score is (mean well over chi^2_5's 5), the
    score is below the null's 0.999 quantile, the dipole stays and the
    track says so."""
    shot = _seed16_far()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        tr = run_method(shot, "graph", {"seed": {"workers": 1}})
    info = tr.info
    assert info["auto_source_null_draws"] >= SOURCE_NULL_DRAWS - 2
    assert info["auto_source_null_mean"] > 2.0 * 5.0
    assert info["auto_source_score"] < info["auto_source_null_threshold"]
    assert info["source_model"] == "dipole" and "shape_c3" not in info
    assert "parametric-bootstrap null" in info["auto_source_model"]
