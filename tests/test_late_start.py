"""The causal filter (ukf, the streaming Tracker) on records that are not
ideal: spikes it cannot mask causally, and a late start whose DC offsets no
pre-trigger measured (hard_records.md's failing ukf rows)."""

from __future__ import annotations

import dataclasses
import warnings

import numpy as np

from magfilter.data import Shot
from magfilter.estimators import filter_kernels, kalman, ukf
from magfilter.evaluate import track_errors
from magfilter.scenario import load_scenario, simulate

ALL = {"offsets": 0.002, "dead": ("s2y",), "spikes": 20, "spike_height": 0.05, "nan_gap": 20}
LATE = {"start_distance": 0.7, "pretrigger": 0}


def _shot(**opts):
    """hard_records.py's shot of seed 0 at 0.1 % noise."""
    sc = dataclasses.replace(load_scenario("straight_yaw"), **opts)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return simulate(sc, noise=0.001, seed=sc.seed)


def _ukf(shot):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        tr = ukf.track(shot, {"seed": {"workers": 1}}, method="ukf")
    return tr, track_errors(shot, tr)


def test_spikes_near_the_projectile_are_gated_not_taken_for_a_divergence():
    # far start, all faults: 50-deviation spikes on coils near the projectile passed the
    # per-channel gate (marginal innovation spread of tens of deviations), the NIS watch took
    # them for divergences and three re-seeds left the filter valid on 27 % of the array
    shot = _shot(**ALL)
    tr, e = _ukf(shot)
    assert tr.info["auto_recoveries"] == 0
    assert e["n_valid"] >= 0.95 * e["n_region"]
    assert e["pos_rmse_mm"] < 0.5 and e["pos_coverage95"] >= 0.9
    # the conditional gate, not the per-channel one, left the spikes out
    from magfilter.preprocess import analyse_channels

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        spikes = analyse_channels(shot).spikes
    k0 = tr.info["init_sample"]
    sp = np.argwhere(spikes[k0:]) + [k0, 0]
    run, tracker = ukf.causal_run(shot, ukf.as_config({"seed": {"workers": 1}}))
    assert np.all(run.rejected[sp[:, 0], sp[:, 1]])
    zm = ukf.Observations(shot.coils, tracker._ch).whiten(shot.voltage)
    marginal = kalman.run_filter(shot, tracker._qa, tracker._qd, tracker.init, tracker._ch,
                                 **dict(tracker._opts, backend="fast"), zmask=zm)
    assert not np.all(marginal.rejected[sp[:, 0], sp[:, 1]])


def test_a_late_start_without_pretrigger_estimates_the_offsets_in_its_start():
    # no pre-trigger, offsets of ~2 noise deviations: the batch start with the offsets taken
    # as zero was never consistent, the pointwise seeds diverged and the last re-seed came
    # after the array (valid on 0 % of it)
    shot = _shot(**LATE, offsets=0.002)
    tr, e = _ukf(shot)
    assert tr.info["init_source"] == "batch" and "DC offsets unknowns" in tr.info["auto_init"]
    assert e["n_valid"] >= 0.95 * e["n_region"]
    assert e["pos_rmse_mm"] < 1.0
    err = (np.asarray(tr.info["init_offsets_V"]) - shot.attrs["fault_offsets_V"]) / tr.info["init_offsets_std_V"]
    assert np.max(np.abs(err)) < 3.0
    # the offsets' error, the same on every sample, widens the published bands (consider term):
    # taken as white noise only, the coverage was 0.49
    assert e["pos_coverage95"] >= 0.9
    # without offsets the start takes them as zero, as before (the fit is consistent)
    clean = _shot(**LATE)
    tc, ec = _ukf(clean)
    assert "init_offsets_V" not in tc.info and ec["n_valid"] >= 0.95 * ec["n_region"]


def test_the_consider_term_is_the_same_sample_by_sample_and_in_blocks():
    shot = _shot(**LATE, offsets=0.002)
    # the consider term is the path of the offsets taken as exact (track's "auto" carries them as
    # states on this record: test_offset_states.py)
    cfg = ukf.as_config({"seed": {"workers": 1}, "ukf": {"offset_states": "off"}})
    run, _ = ukf.causal_run(shot, cfg)
    one = ukf.Tracker(shot.coils, cfg, shot.noise_std)
    last: dict = {}
    for t, v in zip(shot.time, shot.voltage):
        for est in one.step(float(t), v):
            last[est.index] = est.covariance
    ks = np.flatnonzero(run.processed)
    assert one._cons is not None
    np.testing.assert_array_equal(np.stack([last[k] for k in ks]), run.p[ks])


def _loo_reference(a: np.ndarray, e: np.ndarray, gate: float) -> set[int]:
    """The conditional gate by dense linear algebra: with ``S = I + A A^T``
    over the channels kept, channel ``q``'s standardised leave-one-out
    residual is ``(S^-1 e)_q / sqrt((S^-1)_qq)``; the worst beyond ``gate``
    is left out, until none is."""
    keep = list(range(e.size))
    out: set[int] = set()
    while len(keep) > 1:
        ak, ek = a[keep], e[keep]
        si = np.linalg.inv(np.eye(len(keep)) + ak @ ak.T)
        lev = np.einsum("qi,ij,qj->q", ak, np.linalg.inv(np.eye(a.shape[1]) + ak.T @ ak), ak)
        t = np.abs(si @ ek) / np.sqrt(np.diag(si))
        t[1 - lev < filter_kernels.LEVERAGE_TOL] = 0.0
        if t.max() <= gate:
            break
        worst = keep[int(np.argmax(t))]
        out.add(worst)
        keep.remove(worst)
    return out


def test_the_conditional_gate_equals_dense_leave_one_out():
    """``kalman.gate_outliers`` (Woodbury on the 12x12 information, and its
    early exit where the sample's whole NIS is inside the gate) leaves out
    the same channels as the dense leave-one-out reference, on samples
    drawn from the model with and without spikes."""
    rng = np.random.default_rng(7)
    nc, gate = 30, 6.0
    cases = 0
    for trial in range(40):
        a = rng.normal(scale=rng.choice([0.3, 3.0]), size=(nc, 12))
        e = np.linalg.cholesky(np.eye(nc) + a @ a.T) @ rng.normal(size=nc)
        for q in rng.choice(nc, size=trial % 4, replace=False):
            e[q] += rng.choice([-1, 1]) * rng.uniform(6, 60)
        ref = _loo_reference(a, e, gate)
        use = np.arange(nc, dtype=np.int64)
        rej = np.zeros(nc, bool)
        m, _ = kalman.gate_outliers(np.ascontiguousarray(a.T), use, np.ones(nc), e.copy(), np.zeros(nc), np.zeros(12),
                                    nc, gate, rej, kalman._work(nc))
        assert set(np.flatnonzero(rej)) == ref, trial
        assert m == nc - len(ref) and set(use[:m]) == set(range(nc)) - ref
        cases += bool(ref)
    assert cases >= 20          # spikes were found, not only passed


def test_a_reseed_keeps_the_estimates_before_the_diverged_window():
    # causal_run counted every sample before the latest start as invalid: a
    # re-seed after a false divergence threw the good estimates before it away
    n, w, c = 100, 10, 8
    rng = np.random.default_rng(0)
    used = np.full(n, float(c))
    nis = rng.chisquare(c, n)
    nis[50:60] = 1e4                       # the first run diverges at sample 50
    index = np.arange(10, n)
    out = ukf.recovered_samples(index, np.ones(index.size, bool), nis, used, [60], n, w)
    assert out[10:41].all() and not out[:10].any()
    assert not out[41:60].any()             # the window that left its bound, and on to the re-seed
    assert out[60:].all()
    # no re-seed: every running sample
    assert np.array_equal(ukf.recovered_samples(index, np.ones(index.size, bool), nis, used, [], n, w),
                          np.arange(n) >= 10)


def test_the_batch_start_s_offsets_carry_an_error_their_fit_s_covariance_misses():
    # complex_manoeuvre late with offsets, 0.1 %, hard_records.py's seed 0, its first 420 samples
    # (the batch start at 223, the array from 346): the start's offsets were 1.9 of their fit's
    # std off (rms over the coils, up to 4), the same over noise draws (the valley where the far
    # field's range, the moment's magnitude and the offsets trade), and the filter, taking them as
    # exact within that std, published bands that covered 0.2 of the array (1.95 mm)
    sc = dataclasses.replace(load_scenario("complex_manoeuvre"), **LATE, offsets=0.002)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        full = simulate(sc, noise=0.001, seed=sc.seed)
        shot = Shot(full.time[:420], full.voltage[:420], full.coils, noise_std=full.noise_std, source="head")
        tracker = ukf.Tracker(shot.coils, ukf.as_config({"seed": {"workers": 1}}), shot.noise_std)
        est = tracker.step_block(shot.time, shot.voltage)
    info = tracker.start_info
    assert info["init_source"] == "batch" and "init_offsets_V" in info
    err = (tracker._ch.offset - full.attrs["fault_offsets_V"]) / info["init_offsets_std_V"]
    assert np.sqrt(np.mean(err ** 2)) < 1.2
    last = est.index.size - 1 - np.unique(est.index[::-1], return_index=True)[1]
    k, x, p = est.index[last], est.state[last], est.covariance[last]
    e = x[:, :3] - full.truth[k, :3]
    d2 = np.einsum("ni,ni->n", e, np.linalg.solve(p[:, :3, :3], e[..., None])[..., 0])
    inside = k >= 346
    assert inside.sum() > 60 and np.mean(d2[inside] < 7.8147) >= 0.9
