"""The causal check of a batch start's offsets (:class:`magfilter.estimators.offset_states.CausalStartCheck`), the
running filter's (``magfilter stream``): it reads no sample after the one it is made at; where a look fails the
running posterior becomes the one the widened prior gives (exact on a linear-Gaussian model); a start several of
its std off fails and the filter covers from there on; a right one passes and nothing changes; the Tracker makes
the looks at the same samples fed one by one or in blocks, and its track and the stream's summary say what they
found (or that no check is made)."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from conftest import LATE_K0, LATE_SIG, late_figures, late_start

from magfilter.estimators import filter_kernels, kalman, offset_states, ukf
from magfilter.measurement import Observations
from magfilter.models import state_scale
from magfilter.physics import measurement_params

K0, SIG = LATE_K0, LATE_SIG      # where the causal batch start starts on this record; the start's offsets' std


def test_the_widened_prior_posterior_is_the_filter_run_again():
    """A linear-Gaussian model (4 states, 3 constant offsets correlated with them, 20 measurements): the
    posterior turned by ``prior_widened_posterior`` equals the posterior from the widened prior
    (``widened_offsets_prior``'s: the states given the offsets as before) to rounding."""
    rng = np.random.default_rng(1)
    n, c = 4, 3
    na = n + c
    h = rng.normal(size=(20, na))
    a = rng.normal(size=(na, na)) * 0.3
    p0 = 0.5 * np.eye(na) + a @ a.T
    m0, z = rng.normal(size=na), rng.normal(size=20)
    idx = np.arange(n, na)

    def post(m, p):
        k = p @ h.T @ np.linalg.inv(h @ p @ h.T + np.eye(20))
        return m + k @ (z - h @ m), (np.eye(na) - k @ h) @ p

    f2 = 3.7
    b, x = p0[np.ix_(idx, idx)], p0[:n, idx]
    pw = p0.copy()
    pw[:n, :n] += (f2 - 1.0) * x @ np.linalg.solve(b, x.T)
    pw[np.ix_(idx, idx)], pw[:n, idx], pw[idx, :n] = f2 * b, f2 * x, f2 * x.T
    yw, paw = post(m0, pw)
    y, pa = post(m0, p0)
    y2, pa2 = offset_states.prior_widened_posterior(y, pa, idx, m0[idx], b, f2)
    np.testing.assert_allclose(y2, yw, rtol=0, atol=1e-12)
    np.testing.assert_allclose(pa2, paw, rtol=0, atol=1e-12)
    assert not np.allclose(y2, y) and np.all(np.diag(pa2) >= np.diag(pa) - 1e-15)


def test_look_levels_sum_to_the_checks_level():
    """Look ``j``'s level ``(1 - START_CHECK_PROB) / ((j + 1)(j + 2))``: all looks together at most the
    whole-record check's level (a right start fails some look with at most that probability)."""
    levels = np.array([offset_states.causal_check_level(j) for j in range(100_000)])
    assert np.all(np.diff(levels) < 0)
    assert levels.sum() <= 1.0 - offset_states.START_CHECK_PROB
    assert levels.sum() > 0.9999 * (1.0 - offset_states.START_CHECK_PROB)


def _run(shot, fch, init, y0, pa0, check: bool):
    """The filter with the offsets as states from ``(y0, pa0)`` at K0 to the record's end (``offsets_run``,
    as the Tracker's backlog), stopped at each causal look (``check``) and going on from what it returns;
    the kinematic posteriors (SI) and the check."""
    cfg = ukf.as_config({})
    o = kalman.filter_options(cfg)
    z, mask = Observations(shot.coils, fch).whiten(shot.voltage)
    coils = shot.coils
    params = measurement_params(coils.position, coils.axis, coils.sensitivity / fch.noise)
    n, c = z.shape
    sc = state_scale(init[1])
    x, p = np.full((n, 12), np.nan), np.full((n, 12, 12), np.nan)
    rej, nis, used = np.zeros((n, c), bool), np.full(n, np.nan), np.zeros(n, np.int64)
    y, pa = np.array(y0, float), np.array(pa0, float)
    chk = offset_states.CausalStartCheck(K0, y0, pa0, np.ones(c, bool), K0)
    a = K0
    while a < n:
        b = min(chk.due, n) if check else n
        dts = np.r_[np.nan if a == K0 else shot.time[a] - shot.time[a - 1], np.diff(shot.time[a:b])]
        offset_states.offsets_run(filter_kernels.DIPOLE, params, filter_kernels.NO_SOURCE, dts, z[a:b], mask[a:b], y, pa, sc,
                                  float(cfg.model.q_accel), float(cfg.model.q_dipole), offset_states.OFFSET_STATES_WALK,
                                  float(o["model_error"]), float(o["gate"]), int(o["iterations"]), True, x[a:b], p[a:b],
                                  rej[a:b], nis[a:b], used[a:b])
        if check and b == chk.due:
            got = chk.look(y, pa)
            if got is not None:
                y[...], pa[...] = got
        a = b
    return x, p, chk


def test_a_start_several_std_off_fails_a_look_and_the_filter_covers_after_it(late_shot):
    shot, ch = late_shot
    c = len(shot.coils)
    signs = np.where(np.random.default_rng(3).random(c) < 0.5, -1.0, 1.0)
    fch, init, _, y0, pa0 = late_start(shot, ch, 5.0 * SIG * signs)      # 5 std off on every coil
    x0, p0, _ = _run(shot, fch, init, y0, pa0, check=False)
    x1, p1, chk = _run(shot, fch, init, y0, pa0, check=True)
    failed = [r for r in chk.looks if "widened" in r]
    assert failed and failed[0]["p"] < failed[0]["level"] and chk.f2 > 2.0 ** 2, chk.looks
    at = failed[0]["sample"]
    # before the look the two runs are the same filter; the past is not filtered again
    np.testing.assert_array_equal(x1[K0:at], x0[K0:at])
    rmse0, cov0 = late_figures(shot, x0, p0, at)
    rmse1, cov1 = late_figures(shot, x1, p1, at)
    # (the look at sample 207, 64 after the start: 0.82 mm at 0.58 after it without the check, 0.67 mm at 0.80 with)
    assert cov0 < 0.65 and cov1 >= 0.75 and rmse1 < 0.9 * rmse0, (at, rmse0, cov0, rmse1, cov1)


def test_a_start_drawn_from_its_prior_passes_every_look(late_shot):
    shot, ch = late_shot
    c = len(shot.coils)
    fch, init, _, y0, pa0 = late_start(shot, ch, SIG * np.random.default_rng(4).normal(size=c))
    x0, p0, _ = _run(shot, fch, init, y0, pa0, check=False)
    x1, p1, chk = _run(shot, fch, init, y0, pa0, check=True)
    assert len(chk.looks) >= 4 and all(r["dof"] > 0 and r["p"] >= r["level"] for r in chk.looks), chk.looks
    assert chk.f2 == 1.0 and chk.said().startswith("passed so far")
    np.testing.assert_array_equal(x1, x0)
    np.testing.assert_array_equal(p1, p0)


def _tracker_stream(shot, cfg, block: int | None):
    """The running Tracker (a stream's: no record after the start) over the shot, sample by sample
    (``block`` None) or in blocks; each sample's last estimate (state, covariance) and the Tracker."""
    tr = ukf.Tracker(shot.coils, cfg, shot.noise_std)
    last: dict = {}
    if block is None:
        for t, v in zip(shot.time, shot.voltage):
            for est in tr.step(float(t), v):
                last[est.index] = (est.state.copy(), est.covariance.copy())
    else:
        for a in range(0, shot.n_samples, block):
            est = tr.step_block(shot.time[a:a + block], shot.voltage[a:a + block])
            for i, k in enumerate(est.index):
                last[int(k)] = (est.state[i].copy(), est.covariance[i].copy())
    return last, tr


def test_the_running_tracker_looks_at_the_same_samples_one_by_one_and_in_blocks(late_shot, monkeypatch):
    """A running Tracker with ``[ukf] offset_states = "on"`` (a stream's: ``offline`` False, no
    ``lookahead``) on straight_yaw late: its batch start's offsets are looked at 64 x 2^j samples after the
    start; with the looks' level raised to 0.5 (so that this right start fails one: the hook's action) the
    Tracker fed sample by sample and in blocks of 37 (looks inside blocks) publishes the same estimates to
    the bit, the track says the check failed and where, and from that look on the estimates differ from the
    Tracker's without the check (before it, equal)."""
    shot, _ = late_shot
    cfg = ukf.as_config({"seed": {"workers": 1}, "ukf": {"offset_states": "on"}})
    monkeypatch.setattr(offset_states, "causal_check_level", lambda j: 0.5)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        one, tr1 = _tracker_stream(shot, cfg, None)
        blk, tr2 = _tracker_stream(shot, cfg, 37)
        off, _ = _tracker_stream(shot, cfg.replace(ukf={"start_offsets_check": "off"}), 37)
    assert tr1._aug is not None and tr1._causal is not None and tr1.lookahead is None
    said = tr2.start_info["auto_start_offsets_check"]
    assert said.startswith("failed: causal") and tr2.start_info["start_offsets_widened"] > 1.0, said
    assert said == tr1.start_info["auto_start_offsets_check"]
    ks = sorted(one)
    assert sorted(blk) == ks
    for k in ks:
        np.testing.assert_array_equal(one[k][0], blk[k][0])
        np.testing.assert_array_equal(one[k][1], blk[k][1])
    at = next(r["sample"] for r in tr2._causal.looks if "widened" in r)
    before, after = [k for k in ks if k < at], [k for k in ks if k >= at]
    assert before and after
    assert all(np.array_equal(off[k][0], blk[k][0]) for k in before)
    assert not np.array_equal(off[after[0]][0], blk[after[0]][0])


@pytest.mark.parametrize("states", ["on", "auto"])
def test_the_stream_says_what_it_checked(late_shot, states):
    """``magfilter stream``'s summary carries the start's check: with the offsets as states (``on``) the
    causal check's looks (a right start: passed); by default (``auto``: the offsets not states in a running
    Tracker) that none is made."""
    from magfilter.stream import replay, run_stream

    shot, _ = late_shot
    lines: list[str] = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        st = run_stream(shot.coils, replay(shot, 0.0, block=64), lines.append,
                        config={"seed": {"workers": 1}, "ukf": {"offset_states": states}}, noise_std=shot.noise_std)
    said = st.summary().split("the start's offsets check: ")[1]
    if states == "on":
        assert said.startswith("passed so far: causal") and "4 look(s)" in said, said
    else:
        assert said == "not made: the offsets are not states of the filter (auto_offset_states)", said
