"""The whole-trajectory smoother with the coils' offsets as shot-level
unknowns (``[ukf] smoother_offsets = "variables"``)."""

import dataclasses
import warnings

import numpy as np
from scipy.stats import chi2

from magfilter.config import load_config
from magfilter.estimators import ukf
from magfilter.layouts import load_layout
from magfilter.preprocess import analyse_channels
from magfilter.scenario import simulate_process_model

X0 = np.r_[-0.3, 0.02, 0.01, 300.0, 0, 0, 2.0, 0, 0, 0, 0, 0]
P0 = np.diag(np.r_[[1e-3 ** 2] * 3, [5.0 ** 2] * 3, [0.02 ** 2] * 3, [20.0 ** 2] * 3])
QA, QD = 1e6, 1e8
N_PRE = 10


def _shot_and_channels(seed: int, offset_error: np.ndarray | None = None):
    """A process-model shot (true offsets 0) and its channels, told that a
    pre-trigger of N_PRE samples measured offsets that are off by
    ``offset_error`` noise deviations (default: drawn with the mean's
    ``1/sqrt(N_PRE)`` std)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        shot = simulate_process_model(load_layout("eight"), np.arange(220) / 1e5, X0, P0, QA, QD, 2e-5, seed)
        ch = analyse_channels(shot)
    c = shot.coils.position.shape[0]
    ch.noise[:] = shot.noise_std
    err = np.random.default_rng(100 + seed).normal(0, 1 / np.sqrt(N_PRE), c) if offset_error is None else offset_error
    ch = dataclasses.replace(ch, n_pretrigger=N_PRE, offset=err * ch.noise, offset_source="pretrigger",
                             offset_std=None)
    return shot, ch, err


def test_offset_unknowns_are_eliminated_exactly():
    """The joint solve is the smoother's answer with the estimated offsets
    put into the channels: one pass linearised about the truth with the
    offsets as unknowns equals (to a small fraction of the deviations) one
    pass with the channels' offsets corrected by the estimates, taken as
    exact; and its covariance is larger by the offsets' share."""
    shot, ch, _ = _shot_and_channels(3)
    cfg = load_config().replace(ukf={"gate": np.inf})
    first = 20
    xv, pv, run = ukf.trajectory_smooth(shot, ch, shot.truth, first, QA, QD, cfg, passes=1, offsets=True)
    d = run.info["smoother_offset_V"]
    assert np.all(np.isfinite(d)) and run.info["auto_smoother_offsets"].startswith("variables")
    fixed = dataclasses.replace(ch, offset=ch.offset + d)
    xf, pf, _ = ukf.trajectory_smooth(shot, fixed, shot.truth, first, QA, QD, cfg, passes=1)
    sd = np.sqrt(np.einsum("nii->ni", pf[first:]))
    assert np.max(np.abs(xv[first:] - xf[first:]) / sd) < 0.02
    extra = np.einsum("nii->n", pv[first:, :3, :3]) / np.einsum("nii->n", pf[first:, :3, :3])
    assert np.all(extra >= 1 - 1e-9) and extra.max() > 1.01


def _smooth_both(shot, ch):
    """The RTS track, then two Gauss-Newton passes with the offsets as
    unknowns and two with them fixed."""
    cfg = load_config()
    run = ukf.run_filter(shot, QA, QD, (60, shot.truth[60] + 1e-3 * np.r_[1, -1, 1, [0] * 9], P0 * 4), ch)
    x, p = ukf.rts_smooth(run, shot.time, QA, QD)
    x, p, back, _ = ukf.extend_backward(shot, ch, x, p, run.k0, QA, QD, cfg, None)
    first = int(np.argmax(run.processed | back))
    xv, pv, again = ukf.trajectory_smooth(shot, ch, x, first, QA, QD, cfg, passes=2, p=p, offsets=True)
    xf, pf, _ = ukf.trajectory_smooth(shot, ch, x, first, QA, QD, cfg, passes=2, p=p)
    return first, (xv, pv, again), (xf, pf)


def _nees_coverage(shot, first, x, p):
    e = x[first:, :3] - shot.truth[first:, :3]
    nees = np.einsum("ni,nij,nj->n", e, np.linalg.inv(p[first:, :3, :3]), e)
    return float(np.mean(nees < chi2.ppf(0.95, 3)))


def test_offset_estimates_are_consistent():
    """Offsets off by errors drawn from the pre-trigger mean's distribution
    (the prior): the estimates of the correction are within their
    posterior std (chi-square over the coils), the data tell more than the
    prior, and the position bands cover."""
    shot, ch, err = _shot_and_channels(5)
    first, (xv, pv, again), _ = _smooth_both(shot, ch)
    est = again.info["smoother_offset_V"] / ch.noise
    std = again.info["smoother_offset_std_V"] / ch.noise
    assert float(np.sum(((est + err) / std) ** 2)) < chi2.ppf(0.999, err.size)    # the correction is -err
    assert np.all(std < 0.5 / np.sqrt(N_PRE))
    assert _nees_coverage(shot, first, xv, pv) > 0.9


def test_offset_unknowns_beat_offsets_taken_as_exact():
    """Offsets off by 3 of the prior's deviations, alternating in sign:
    with the offsets as unknowns the trajectory is closer to the truth and
    its bands cover better than with the offsets taken as exact."""
    c = load_layout("eight").position.shape[0]
    shot, ch, _ = _shot_and_channels(4, 3.0 / np.sqrt(N_PRE) * np.where(np.arange(c) % 2, 1.0, -1.0))
    first, (xv, pv, _), (xf, pf) = _smooth_both(shot, ch)
    rm = lambda a: float(np.sqrt(np.mean(np.sum((a[first:, :3] - shot.truth[first:, :3]) ** 2, axis=1))))  # noqa: E731
    assert rm(xv) < 0.8 * rm(xf)
    assert _nees_coverage(shot, first, xv, pv) > _nees_coverage(shot, first, xf, pf) + 0.1


def test_track_reports_the_smoother_offsets():
    """``rts`` with the default configuration runs the offsets as unknowns and
    says so in the track; ``[ukf] smoother_offsets = "fixed"`` does not."""
    from conftest import small_shot

    from magfilter.estimators import run_method

    shot = small_shot("straight_yaw", noise=0.001, rate=50e3)
    tr = run_method(shot, "rts")
    assert tr.info["auto_smoother_offsets"].startswith("variables of the smoother")
    assert np.asarray(tr.info["smoother_offset_std_V"]).shape == (shot.coils.position.shape[0],)
    fixed = run_method(shot, "rts", {"ukf": {"smoother_offsets": "fixed"}})
    assert "auto_smoother_offsets" not in fixed.info


def test_the_offsets_prior_follows_what_measured_them():
    """A pre-trigger: its mean's 1/sqrt(n); the first pass: the wide
    ``[ukf] offset_prior``; a first pass that failed: the same about zero;
    neither (the first pass found no offsets): none, the offsets stay."""
    shot, ch, _ = _shot_and_channels(1)
    cfg = load_config().replace(ukf={"offset_prior": 7.0})
    sig, _ = ukf.smoother_offset_prior(ch, cfg)
    # the window's own noise over sqrt(n) (Channels.offset_prior, the graph's too)
    np.testing.assert_allclose(sig, np.maximum(ch.noise_pretrigger / ch.noise, 1e-3) / np.sqrt(N_PRE))
    none = dataclasses.replace(ch, n_pretrigger=0, offset_source="none: only 0 pre-trigger samples (need 16)")
    assert ukf.smoother_offset_prior(none, cfg)[0] is None
    for flag in ("offsets_from_data", "first_pass_failed"):
        sig, why = ukf.smoother_offset_prior(dataclasses.replace(none, **{flag: True}), cfg)
        np.testing.assert_allclose(sig, 7.0)
    x, _, run = ukf.trajectory_smooth(shot, none, shot.truth, 20, QA, QD, cfg, passes=1, offsets=True)
    assert run.info["auto_smoother_offsets"].startswith("none") and np.isnan(run.info["smoother_offset_V"]).all()
