"""The whole-trajectory smoother with the coils' offsets as shot-level
unknowns (``[ukf] smoother_offsets = "variables"``)."""

import dataclasses
import warnings

import numpy as np
from scipy.stats import chi2

from magfilter.config import load_config
from magfilter.estimators import kalman, smoothing, trajectory, ukf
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
                             offset_kind="pretrigger", offset_std=None)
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
    xv, pv, run = trajectory.trajectory_smooth(shot, ch, shot.truth, first, QA, QD, cfg, passes=1, offsets=True)
    d = run.info["smoother_offset_V"]
    assert np.all(np.isfinite(d)) and run.info["auto_smoother_offsets"].startswith("variables")
    fixed = dataclasses.replace(ch, offset=ch.offset + d)
    xf, pf, _ = trajectory.trajectory_smooth(shot, fixed, shot.truth, first, QA, QD, cfg, passes=1)
    sd = np.sqrt(np.einsum("nii->ni", pf[first:]))
    assert np.max(np.abs(xv[first:] - xf[first:]) / sd) < 0.02
    extra = np.einsum("nii->n", pv[first:, :3, :3]) / np.einsum("nii->n", pf[first:, :3, :3])
    assert np.all(extra >= 1 - 1e-9) and extra.max() > 1.01


def _smooth_both(shot, ch):
    """The RTS track, then two Gauss-Newton passes with the offsets as
    unknowns and two with them fixed."""
    cfg = load_config()
    run = kalman.run_filter(shot, QA, QD, (60, shot.truth[60] + 1e-3 * np.r_[1, -1, 1, [0] * 9], P0 * 4), ch)
    x, p = smoothing.rts_smooth(run, shot.time, QA, QD)
    x, p, back, _ = trajectory.extend_backward(shot, ch, x, p, run.k0, QA, QD, cfg, None)
    first = int(np.argmax(run.processed | back))
    xv, pv, again = trajectory.trajectory_smooth(shot, ch, x, first, QA, QD, cfg, passes=2, p=p, offsets=True)
    xf, pf, _ = trajectory.trajectory_smooth(shot, ch, x, first, QA, QD, cfg, passes=2, p=p)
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
    sig, _ = trajectory.smoother_offset_prior(ch, cfg)
    # the window's own noise over sqrt(n) (Channels.offset_prior, the graph's too)
    np.testing.assert_allclose(sig, np.maximum(ch.noise_pretrigger / ch.noise, 1e-3) / np.sqrt(N_PRE))
    none = dataclasses.replace(ch, n_pretrigger=0, offset_source="none: only 0 pre-trigger samples (need 16)",
                               offset_kind="none")
    assert trajectory.smoother_offset_prior(none, cfg)[0] is None
    for flag in ({"offset_kind": "first pass"}, {"offset_kind": "batch start"}, {"first_pass_failed": True}):
        sig, why = trajectory.smoother_offset_prior(dataclasses.replace(none, **flag), cfg)
        np.testing.assert_allclose(sig, 7.0)
    x, _, run = trajectory.trajectory_smooth(shot, none, shot.truth, 20, QA, QD, cfg, passes=1, offsets=True)
    assert run.info["auto_smoother_offsets"].startswith("none") and np.isnan(run.info["smoother_offset_V"]).all()


def _response_both(shot, ch, source=None, shape_columns=None):
    """The offsets' (and a source's extra columns') response of one
    Gauss-Newton pass: by the linear pass (:func:`smoothing.parameter_response`)
    and by the form it replaced, one gate-free smoother run per column with
    the measurements lowered by that column (the difference of two runs)."""
    from magfilter.bounds import DIFFUSE

    cfg = load_config()
    run0 = kalman.run_filter(shot, QA, QD, (60, shot.truth[60] + 1e-3 * np.r_[1, -1, 1, [0] * 9], P0 * 4), ch,
                             source=source)
    x, _ = smoothing.rts_smooth(run0, shot.time, QA, QD)
    first = 60
    opts = dict(kalman.filter_options(cfg), update="iekf", iterations=1)
    z, mask = kalman.whiten(shot, ch)
    p0 = DIFFUSE * np.diag(ukf.state_scale(x[first + 10]) ** 2)
    base = kalman.run_filter(shot, QA, QD, (first, x[first].copy(), p0), ch, **opts, linearise_at=x,
                             source=source, zmask=(z, mask))
    xn = smoothing.rts_smooth(base, shot.time, QA, QD)[0]
    used = (mask & ~base.rejected)[first:]
    m, nc = used.shape
    cols = np.zeros((m, nc, nc))
    cols[:, np.arange(nc), np.arange(nc)] = 1.0
    if shape_columns is not None:
        cols = np.concatenate([cols, shape_columns(x[first:])], axis=2)
    old = np.zeros((m, 12, cols.shape[2]))
    for j in range(cols.shape[2]):
        zc = z.copy()
        zc[first:] -= cols[:, :, j]
        rc = kalman.run_filter(shot, QA, QD, (first, x[first].copy(), p0), ch, **dict(opts, gate=np.inf),
                               linearise_at=x, source=source, zmask=(zc, np.r_[mask[:first], used]))
        old[:, :, j] = smoothing.rts_smooth(rc, shot.time, QA, QD)[0][first:] - xn[first:]
    _, jac, _ = kalman.measurement_jacobians(shot, ch, x[first:], source)
    new = smoothing.parameter_response(base, shot.time, QA, QD, jac, used.astype(float), cols)
    return old, new


def test_the_offsets_response_in_one_linear_pass_equals_one_run_per_coil():
    """The linear pass's response equals the form it replaced (a filter and
    smoother run per coil) to rounding: the two-run difference's own
    cancellation, ~1e-16 of the state over the response (measured 1e-9 at
    most); a response that skipped the RTS gains or a coil's gain would be
    off by order one."""
    shot, ch, _ = _shot_and_channels(3)
    old, new = _response_both(shot, ch)
    scale = np.abs(old).max(axis=0)                # (12, C): each state component's response to each coil
    assert scale.min() > 0
    assert np.max(np.abs(new - old) / scale) < 1e-7


def test_a_source_s_shape_response_equals_the_runs_it_stands_for():
    """The same with a multipole over disc coils and the shape coefficients'
    Jacobian columns (physics.source_kernel's dh/dc_l): the linear pass is
    generic over shot-level parameters of the measurement model."""
    from magfilter.physics import SHAPE_ORDERS, SHAPE_SCALE, Measurement, shape_vector

    shot, ch, _ = _shot_and_channels(4)
    co = shot.coils
    me = Measurement(co.position, co.axis, co.sensitivity, "multipole", shape_vector([1.0, 0.5, 1.0]),
                     np.full(co.position.shape[0], 0.0126), 2)

    def columns(xl):
        return kalman.measurement_jacobians(shot, ch, xl, me)[2][:, :, SHAPE_ORDERS - 2] * SHAPE_SCALE

    old, new = _response_both(shot, ch, me, columns)
    scale = np.abs(old).max(axis=0)
    assert scale.min() > 0
    assert np.max(np.abs(new - old) / scale) < 1e-7


def test_a_tail_that_contradicts_the_pre_trigger_is_left_out():
    """Offsets a pre-trigger measured, estimated again by the smoother: a
    record's tail after the signal (below ``trajectory.TAIL_SEEN`` deviations) that
    agrees with the pre-trigger is kept; one whose voltages are one noise
    deviation higher (a far field the model does not predict) would pull the
    offsets, so it is left out, and the smoother's offsets and track are
    those of the passes without the tail (complex_manoeuvre far 0.1 %, rts
    0.325 mm at coverage 0.80 with the tail against 0.180 at 1.00 without)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        x0 = np.r_[0.0, 0.02, 0.01, 300.0, 0, 0, 2.0, 0, 0, 0, 0, 0]
        shot = simulate_process_model(load_layout("eight"), np.arange(600) / 1e5, x0, P0, QA, QD, 1e-4, 3)
        ch = analyse_channels(shot)
    ch.noise[:] = shot.noise_std
    err = np.random.default_rng(7).normal(0, 1 / np.sqrt(N_PRE), ch.noise.size)
    ch = dataclasses.replace(ch, n_pretrigger=N_PRE, offset=err * ch.noise, offset_source="pretrigger",
                             offset_kind="pretrigger", offset_std=None)
    assert not ch.cut_after_signal
    z, mask = kalman.whiten(shot, ch)
    seen = np.flatnonzero(np.max(np.abs(np.where(mask, z, 0.0)), axis=1) > trajectory.TAIL_SEEN)
    tail = seen[-1] + 1
    assert shot.n_samples - tail > 30                   # the shot has a weak tail after the signal
    stepped = dataclasses.replace(shot, voltage=shot.voltage.copy())
    # one noise deviation more (where that keeps the sample below TAIL_SEEN, so the tail starts where it did)
    stepped.voltage[tail:] += ch.noise * (z[tail:] < trajectory.TAIL_SEEN - 1)
    cfg = load_config()
    first = 5
    (xa, pa, ra), (xb, _, rb), (xc, _, rc) = [
        trajectory.trajectory_smooth(s, ch, s.truth, first, QA, QD, cfg, passes=2, offsets=True, tail=t)
        for s, t in ((shot, "test"), (stepped, "test"), (shot, "cut"))]
    assert ra.info["auto_smoother_tail"].startswith("kept")
    assert rb.info["auto_smoother_tail"].startswith("left out")
    np.testing.assert_allclose(rb.info["smoother_offset_V"], rc.info["smoother_offset_V"], rtol=0,
                               atol=1e-3 * ch.noise.min())
    sd = np.sqrt(np.einsum("nii->ni", pa[first:tail, :3, :3]))
    assert np.max(np.abs(xb[first:tail, :3] - xc[first:tail, :3]) / sd) < 1e-3
    # the kept tail informs the offsets: the track with it is not the one without
    assert np.max(np.abs(ra.info["smoother_offset_V"] - rc.info["smoother_offset_V"]) / ch.noise) > 1e-2
