"""The graph's source test against its parametric-bootstrap null: where the
score exceeds chi^2's SOURCE_NULL_SCREEN quantile, records simulated at the
dipole's solution measure the score's null on the shot's own motion, and
the multipole is chosen only where its score and its one-step c3 both stand
out of that null (``graph._null_test``); below the screen the dipole stays
and no draw is made."""

import warnings

import numpy as np
import pytest
from conftest import seed16_far_shot
from scipy.stats import chi2

from magfilter.estimators import common, run_method
from magfilter.estimators import graph as graph_mod
from magfilter.estimators.common import (
    SOURCE_NULL_C3,
    SOURCE_NULL_DRAWS,
    SOURCE_NULL_SCREEN,
    null_c3_level,
    null_deviation,
    null_p,
    null_threshold,
)
from magfilter.estimators.graph import TEST_PROBABILITY


def test_the_null_quantile_is_that_of_the_matched_scaled_chi_square():
    """Draws of 3 chi^2_6: the moment match finds g = 3, h = 6, their 0.999
    quantile and the tail probability there; too few finite draws, or none
    spread, give no threshold (the multipole is not chosen) and no p."""
    draws = 3.0 * np.random.default_rng(3).chisquare(6, 20_000)
    thr, g, h = null_threshold(draws)
    assert g == pytest.approx(3.0, rel=0.05) and h == pytest.approx(6.0, rel=0.05)
    assert thr == pytest.approx(3.0 * chi2.ppf(TEST_PROBABILITY, 6), rel=0.05)
    assert null_p(thr, g, h) == pytest.approx(1.0 - TEST_PROBABILITY, rel=1e-6)
    assert null_p(3.0 * 6.0, 3.0, 6.0) == pytest.approx(chi2.sf(6.0, 6))
    assert np.isnan(null_p(5.0, float("nan"), float("nan")))
    assert null_threshold(np.array([np.nan, 2.0, np.nan]))[0] == np.inf
    assert null_threshold(np.array([2.0, 2.0, 2.0]))[0] == np.inf
    assert null_deviation(5.0, np.array([0.0, 2.0])) == pytest.approx(5.0 / np.sqrt(2.0) - 1.0 / np.sqrt(2.0))
    assert null_deviation(5.0, np.array([1.0])) == 0.0


def test_the_c3_level_gives_its_nominal_false_alarm_rate():
    """A normal value against B normal draws of its own law: |its null
    deviation| passes null_c3_level(B) at the nominal 1e-3 (200,000 seeded
    trials at B = 24 and B = 5: within 4 binomial sigmas of 200); the
    normal quantile (3.29, session 13's level) fires far more often at B = 24
    (its rate is 3.8e-3)."""
    rng = np.random.default_rng(11)
    for b in (5, 24):
        x = rng.standard_normal((200_000, b + 1))
        dev = np.array([null_deviation(v, d) for v, d in zip(x[:2000, 0], x[:2000, 1:])])
        fast = (x[:, 0] - x[:, 1:].mean(axis=1)) / x[:, 1:].std(axis=1, ddof=1)
        assert np.allclose(dev, fast[:2000], rtol=1e-12, atol=1e-12)
        hits = int(np.sum(np.abs(fast) > null_c3_level(b)))
        assert abs(hits - 200) < 4.0 * np.sqrt(200.0), (b, hits)
    assert np.sum(np.abs(fast) > float(np.sqrt(chi2.ppf(0.999, 1)))) > 200 + 8.0 * np.sqrt(200.0)
    assert null_c3_level(SOURCE_NULL_DRAWS) == SOURCE_NULL_C3
    assert null_c3_level(1) == np.inf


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


def _test_attrs(score: float, c3_z: float) -> dict:
    return {"auto_source_model": "multipole", "auto_source_score": score,
            "auto_source_threshold": float(chi2.ppf(TEST_PROBABILITY, 5)),
            "auto_source_shape_c3": 2e-3 * c3_z, "auto_source_shape_c3_std": 2e-3}


@pytest.mark.parametrize("score, score_scale, c3_std, kept",
                         [(24.4, 0.3, 0.05, True), (24.4, 0.3, 1.0, False), (24.4, 5.0, 0.05, False),
                          (15.0, 0.3, 0.05, True), (9.0, 0.3, 0.05, None)],
                         ids=["both-stand-out", "c3-within-null", "score-within-null",
                              "under-chi2-quantile-over-screen", "under-screen"])
def test_the_null_decides_where_the_score_passes_the_screen(score, score_scale, c3_std, kept):
    """The decision itself: a score over the screen (chi2_5's 0.9 quantile,
    9.24) runs the null, whose 0.999 quantile and c3 deviations decide,
    also for a score under chi^2's own 0.999 quantile (20.5); under the
    screen no draw is made (kept None: the null is not called)."""
    null, calls = _fake_null(score_scale, c3_std)
    keep, info = graph_mod._null_test(_test_attrs(score, 0.6), 5, null)
    assert info["auto_source_null_screen"] == pytest.approx(chi2.ppf(SOURCE_NULL_SCREEN, 5))
    if kept is None:
        assert not keep and not calls and "auto_source_null_threshold" not in info
        assert info["auto_source_model"].startswith(f"dipole (score test of the multipole's shape coefficients at "
                                                    f"the dipole's solution: {score:.4g} <= ")
        assert info["auto_source_model"].endswith("its bootstrap null not run)")
        return
    assert len(calls) == 1 and keep == kept
    draws = null()
    thr, g, h = null_threshold(draws[:, 0], TEST_PROBABILITY)
    c3 = null_deviation(0.6, draws[:, 1])
    assert info["auto_source_null_threshold"] == pytest.approx(thr)
    assert info["auto_source_null_p"] == pytest.approx(null_p(score, g, h))
    assert info["auto_source_null_c3_z"] == pytest.approx(c3)
    assert info["auto_source_null_draws"] == SOURCE_NULL_DRAWS - 1
    assert (score > thr) == (score_scale < 1.0) and (abs(c3) > null_c3_level(SOURCE_NULL_DRAWS - 1)) == (c3_std < 0.1)
    text = info["auto_source_model"]
    assert f"statistic {score:.4g} (chi2_5's 0.999 quantile 20.52) against its parametric-bootstrap null " \
           f"({SOURCE_NULL_DRAWS - 1} draws at the dipole's solution" in text
    assert f"its {TEST_PROBABILITY:g} quantile {thr:.4g}, p " in text and f"the one-step c3 {c3:.3g} of " in text
    assert text.startswith("multipole (") and text.endswith("both stand out)") if kept else \
        text.startswith("dipole (") and text.endswith("do not both stand out)")


@pytest.mark.parametrize("screen, kept", [(SOURCE_NULL_SCREEN, True), (1.0 - 1e-9, False)],
                         ids=["null-keeps", "under-screen"])
def test_the_graph_takes_the_multipole_the_null_asks_for(monkeypatch, screen, kept):
    """1 % far seed 16's graph (score 24.4, one-step c3 0.6 of its std) with
    its bootstrap replaced by a narrow null (score 0.3 chi^2_5; c3 std 0.05):
    the multipole's passes run and it is the track's source, though rts's
    Bayes/c3 rule would refuse it (recorded beside); with the screen above
    the score (chi2_5's 1 - 1e-9 quantile, 47) no draw is made and the
    dipole stays."""
    null, calls = _fake_null(0.3, 0.05)
    monkeypatch.setattr(graph_mod, "score_null", null)
    monkeypatch.setattr(common, "SOURCE_NULL_SCREEN", screen)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        tr = run_method(seed16_far_shot(), "graph", {"seed": {"workers": 1}})
    info = tr.info
    assert len(calls) == int(kept)
    if kept:
        assert info["source_model"] == "multipole" and "shape_c3" in info
        assert info["auto_source_model"].startswith("multipole (the score test's statistic 24.")
        # the rule's figures are written, not obeyed: rts's rule refuses this multipole
        assert abs(info["auto_source_c3_z"]) < 5.0 and "auto_source_cost_drop" in info
    else:
        assert info["source_model"] == "dipole" and "shape_c3" not in info and "auto_source_cost_drop" not in info
        assert info["auto_source_model"].endswith("its bootstrap null not run)")


def test_the_graph_measures_the_null_and_keeps_a_point_dipole(seed16_graph):
    """1 % far seed 16 (a point dipole, the graph's score 24.4 > chi2_5's
    0.999 quantile 20.5): the bootstrap runs, its null is inflated as the
    shot's score is (mean well over chi^2_5's 5), the score is below the
    null's 0.999 quantile (p over 0.001), the dipole stays and the track
    says so."""
    info = seed16_graph[1].info
    assert info["auto_source_null_draws"] >= SOURCE_NULL_DRAWS - 2
    assert info["auto_source_null_mean"] > 2.0 * 5.0
    assert info["auto_source_score"] < info["auto_source_null_threshold"]
    assert info["auto_source_null_p"] > 1.0 - TEST_PROBABILITY
    assert info["source_model"] == "dipole" and "shape_c3" not in info
    assert "parametric-bootstrap null" in info["auto_source_model"]


def test_each_null_draw_takes_its_weights_once_and_holds_them_through_its_solve(monkeypatch):
    """``graph.score_null``: each draw's robust / model-error weights come from
    its own residuals at the dipole's solution (``reweight`` called once, on
    the draw's data) and the solve holds them (``optimise`` without
    ``reweight``): refreshed at every step, the draws crept as a fixed-point
    iteration where the model-error floor dominates the noise (a late
    noise-free complex_manoeuvre: 24-30 iterations a draw).  The shot's data
    and weights are put back afterwards."""
    import gtsam

    n, c, draws = 4, 3, 5

    class Model:
        calibrate = gains = False
        model_error = 0.01
        n_shape = 2

        def __init__(self):
            self.z = np.arange(n * c, dtype=float).reshape(n, c)
            self.weights = np.full((n, c), 0.5)

        def predict(self, k, x, jac):
            return x[:c].copy(), None

    model, tmodel = Model(), Model()
    z0, w0 = model.z.copy(), model.weights.copy()
    values = gtsam.Values()
    for k in range(n):
        values.insert(graph_mod.X(k), np.full(12, float(k + 1)))
    seen, solves = [], []

    def reweight(v):
        seen.append(model.z.copy())
        model.weights[:] = 1.0
        return 0

    def optimise(graph, v, keys, rw=None, max_iterations=30, *args, **kw):
        solves.append((rw, model.weights.copy()))
        return v, {}

    monkeypatch.setattr(graph_mod, "optimise", optimise)
    monkeypatch.setattr(graph_mod, "score_test", lambda g, v: ("dipole", {
        "auto_source_score": 1.0, "auto_source_shape_c3": 0.5, "auto_source_shape_c3_std": 1.0}))
    out = graph_mod.score_null(model, None, values, [], reweight, tmodel, None, 0, n, 30, draws)
    assert out.shape == (draws, 2) and np.all(out == [1.0, 0.5])
    assert len(seen) == draws and len(solves) == draws
    assert all(rw is None and np.all(w == 1.0) for rw, w in solves)
    # each reweight saw its own draw: the dipole's prediction plus noise, not the shot's data
    assert all(not np.array_equal(s, z0) for s in seen) and not np.array_equal(seen[0], seen[1])
    assert np.array_equal(model.z, z0) and np.array_equal(model.weights, w0)
