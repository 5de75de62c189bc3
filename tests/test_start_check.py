"""The check of the batch start's offsets against the record after it
(:func:`magfilter.estimators.ukf.start_offsets_checked`): a start whose offsets are several
of their std off fails it, and the filter from the widened prior covers the
truth where the narrow one did not; a start whose offsets are drawn from
their own prior passes, and its prior is kept."""

from __future__ import annotations

import dataclasses
import warnings

import numpy as np
import pytest
from scipy.stats import chi2

from magfilter.estimators import ukf
from magfilter.preprocess import analyse_channels
from magfilter.scenario import load_scenario, simulate

K0 = 143          # where the causal batch start starts on this record (straight_yaw late)
SIG = 0.1         # the start's offsets' std, noise deviations


@pytest.fixture(scope="module")
def late_shot():
    """straight_yaw late (0.7 m before the first plane, no pre-trigger), per-coil offsets, 0.1 % noise."""
    sc = dataclasses.replace(load_scenario("straight_yaw"), start_distance=0.7, pretrigger=0, offsets=0.002)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        shot = simulate(sc, noise=0.001, seed=sc.seed)
        ch = analyse_channels(shot)
    return shot, ch


def _start(shot, ch, error: np.ndarray):
    """A batch start at K0: the true state, its offsets the simulated ones plus ``error``
    (noise deviations), their covariance ``SIG**2`` (uncorrelated with the state)."""
    c = len(shot.coils)
    noise = np.asarray(shot.noise_std, float)
    off = np.asarray(shot.attrs["fault_offsets_V"], float) + error * noise
    fch = dataclasses.replace(ch, noise=noise).with_offsets(off, SIG * noise, "batch start", "test")
    sd = np.r_[[1e-3] * 3, [1.0] * 3, [0.02] * 3, [2.0] * 3]
    init = (K0, shot.truth[K0].copy(), np.diag(sd ** 2))
    info = {"init_offsets_cov": SIG ** 2 * np.eye(c), "init_offsets_response": np.zeros((12, c))}
    y0, pa0 = ukf.offset_states_prior(fch, info, init, 10.0)
    return fch, init, info, y0, pa0


def _check(shot, fch, init, info, y0, pa0):
    cfg = ukf.as_config({})
    o = ukf.filter_options(cfg)
    return ukf.start_offsets_checked(shot, fch, K0, init, y0, pa0, info, float(cfg.model.q_accel),
                                             float(cfg.model.q_dipole), float(o["model_error"]), float(o["gate"]),
                                             int(o["iterations"]))


def _figures(shot, fch, init, y0, pa):
    """Position RMSE (m) and 95 % coverage, over the samples inside the array (from the start on), of the
    filter with the offsets as states from ``(y0, pa)``."""
    cfg = ukf.as_config({})
    o = ukf.filter_options(cfg)
    zm = ukf.Observations(shot.coils, fch).whiten(shot.voltage)
    run, _ = ukf.offsets_filter(shot, float(cfg.model.q_accel), float(cfg.model.q_dipole), init, fch, zm, y0, pa,
                                float(o["model_error"]), float(o["gate"]), int(o["iterations"]))
    lo, hi = shot.coils.position.min(axis=0), shot.coils.position.max(axis=0)
    inside = np.all((shot.truth[:, :3] >= lo) & (shot.truth[:, :3] <= hi), axis=1)
    ks = np.flatnonzero(inside)
    ks = ks[ks >= K0]
    e = run.x[ks, :3] - shot.truth[ks, :3]
    nees = np.einsum("ni,nij,nj->n", e, np.linalg.inv(run.p[ks, :3, :3]), e)
    return float(np.sqrt(np.mean(np.sum(e ** 2, axis=1)))), float(np.mean(nees < chi2.ppf(0.95, 3)))


def test_a_start_several_std_off_fails_and_the_widened_prior_covers(late_shot):
    shot, ch = late_shot
    c = len(shot.coils)
    signs = np.where(np.random.default_rng(3).random(c) < 0.5, -1.0, 1.0)
    fch, init, info, y0, pa0 = _start(shot, ch, 5.0 * SIG * signs)      # 5 std off on every coil
    pa, figures, said = _check(shot, fch, init, info, y0, pa0)
    assert said.startswith("failed") and figures["start_offsets_check_p"] < 1e-3
    assert figures["start_offsets_widened"] > 2.0 and figures["start_offsets_check_p_after"] > 1e-3
    rmse0, cov0 = _figures(shot, fch, init, y0, pa0)
    rmse1, cov1 = _figures(shot, fch, init, y0, pa)
    # (0.84 mm at 0.40 from the narrow prior, 0.58 mm at 0.90 from the widened one)
    assert cov0 < 0.6 and cov1 >= 0.85 and rmse1 < 0.8 * rmse0, (rmse0, cov0, rmse1, cov1)


def test_a_start_drawn_from_its_prior_passes(late_shot):
    shot, ch = late_shot
    c = len(shot.coils)
    fch, init, info, y0, pa0 = _start(shot, ch, SIG * np.random.default_rng(4).normal(size=c))
    pa, figures, said = _check(shot, fch, init, info, y0, pa0)
    assert said.startswith("passed") and figures["start_offsets_widened"] == 1.0
    assert figures["start_offsets_check_p"] > 1e-3 and pa is pa0
