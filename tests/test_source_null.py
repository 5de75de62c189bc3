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


def test_measured_nulls_tell_a_weak_body_from_a_point_dipole():
    """The graph's score on 20 records simulated at the dipole's solution
    (a scratch script re-running the whole graph per draw; session 12).
    afrl_nosed at 25 kHz, 1 %, seed 3 (a true multipole the Bayes/c3 rule
    refuses): score 30.3, one-step c3 4.49 deviations; its null is small
    (mean 2.8).  1 % far seed 16 (a point dipole): score 24.4, its null
    mean 12.9 (chi^2_5: 5).  Against chi^2_5's 20.5 both pass; against
    their own nulls only the body does."""
    nosed = np.array([1.966, 0.424, 7.013, 3.567, 4.149, 4.855, 1.347, 0.837, 1.441, 1.355, 3.094, 3.551,
                      4.272, 2.067, 2.948, 1.435, 1.864, 0.896, 7.403, 1.316])
    nosed_c3 = np.array([-0.929, 0.071, 0.566, 0.605, -0.964, -1.204, -0.462, -0.551, -0.385, -0.297, -0.626,
                         -1.561, 1.085, 0.686, 0.864, -0.851, -0.882, 0.658, 1.055, -0.15])
    seed16 = np.array([20.279, 9.176, 6.613, 13.471, np.nan, 15.89, 11.0, 19.041, 7.758, 10.172, 16.271,
                       10.565, 22.875, 11.99, 10.896, 8.221])
    assert null_threshold(nosed)[0] < 30.34
    assert abs(null_deviation(4.49, nosed_c3)) > SOURCE_NULL_C3
    assert null_threshold(seed16)[0] > 24.41 > chi2.ppf(SHAPE_TEST_PROBABILITY, 5)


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
