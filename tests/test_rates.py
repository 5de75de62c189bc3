"""More data never hurts (issue 12 item 5): the same motion sampled 4x
faster, with the same per-sample noise, is tracked no worse, with offsets
and noise decided from the data (the shot carries no ``noise_std``)."""

from __future__ import annotations

import dataclasses
import warnings

import numpy as np
import pytest

from magfilter.estimators import run_method
from magfilter.evaluate import track_errors
from magfilter.scenario import load_scenario, simulate

RATE = 25e3


def _shot(rate: float, noise: float = 0.001):
    """straight_yaw's motion at ``rate``, white noise of ``noise`` times the
    base rate's largest peak-to-peak (the same per sample at every rate; the
    draw's seed is the rate), no ``noise_std``."""
    base = load_scenario("straight_yaw")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ref = simulate(dataclasses.replace(base, sample_rate=RATE), noise=0.0)
        shot = simulate(dataclasses.replace(base, sample_rate=rate), noise=0.0)
    sigma = noise * float(np.max(np.ptp(ref.voltage, axis=0)))
    shot.voltage = shot.voltage + sigma * np.random.default_rng(int(rate)).standard_normal(shot.voltage.shape)
    shot.noise_std = None
    return shot


def _scores(shot, method: str) -> dict:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        tr = run_method(shot, method, {"seed": {"workers": 1}})
    return track_errors(shot, tr)


@pytest.mark.parametrize("method", ["ukf", "fixedlag"])
def test_four_times_the_rate_is_not_worse(method):
    slow, fast = _shot(RATE), _shot(4 * RATE)
    assert fast.n_samples > 3.9 * slow.n_samples
    a, b = _scores(slow, method), _scores(fast, method)
    for e in (a, b):
        assert e["n_valid"] >= 0.9 * e["n_region"]
    assert b["pos_rmse_mm"] <= a["pos_rmse_mm"], (a["pos_rmse_mm"], b["pos_rmse_mm"])
    # (bands: ukf 0.92 -> 0.87; fixedlag 1.00 -> 0.63, not yet honest at the
    # higher rate: benchmarks/results/ukf_rates.md)
    if method == "ukf":
        assert b["pos_coverage95"] >= 0.85
