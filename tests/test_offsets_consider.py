"""The offsets' error as a Schmidt consider term (ukf_updates.md, session 12).

A pre-trigger's mean of n samples is off by noise / sqrt(n), the same on every
sample; the filters take it as exact, so their published covariances add the
estimates' response to it (:func:`magfilter.estimators.kalman.consider_path`,
``Tracker._consider``)."""

import dataclasses

import numpy as np
from conftest import small_shot

from magfilter.config import load_config
from magfilter.estimators import filter_kernels, kalman, run_method, smoothing, trajectory, ukf


def _shot():
    return small_shot("straight_yaw", noise=0.01, rate=2e4)


def test_the_consider_sensitivity_is_the_filter_s_response_to_an_offset_error():
    """consider_path's S is the whole-record filter's response to a constant
    offset error: a finite difference (the coil's voltage shifted by 0.05
    noise deviations from the run's first sample, the same start) agrees to
    a few per cent where the projectile is seen (measured: median 1-2 %, the
    position at the last seen sample 6-11 %, on the three most sensitive coils;
    without the term the error would be 100 %).  The fixed-lag smoother at
    lag 0 adds exactly ``S sigma S^T``, and at a lag widens its covariances."""
    shot, cfg = _shot(), load_config()
    run, qa, qd, ch = trajectory.filter_shot(shot, cfg)
    fch = ch.with_offset_noise()
    # (from no sensitivity at the start: the finite difference below holds the start fixed)
    got = kalman.consider_path(run, shot, fch, float(cfg.model.model_error), start=np.zeros((12, len(shot.coils))))
    assert got is not None
    s, sig2 = got
    k0 = run.k0
    # the pre-trigger's mean: variance 1 / n of the noise, whitened by the noise carrying it
    assert np.allclose(sig2, 1.0 / (ch.n_pretrigger + 1.0), rtol=0.05)
    seen = trajectory.seen_samples(shot, fch)[k0:]
    assert seen.sum() >= 5
    c, fd = _offset_response(shot, run, qa, qd, fch, kalman.filter_options(cfg), s)
    scale = np.abs(fd[seen]).max(axis=0)
    err = np.abs(fd + s[:, :, c])[seen] / scale
    assert np.median(err) < 0.05, np.median(err)
    last = np.flatnonzero(seen)[-1]
    assert np.linalg.norm(fd[last, :3] + s[last, :3, c]) < 0.2 * np.linalg.norm(fd[last, :3])
    # the fixed-lag smoother: lag 0 is the filter plus S sigma S^T; a lag of 10 widens
    x0, p0 = smoothing.fixed_lag_smooth(run, shot.time, qa, qd, 0)
    x1, p1 = smoothing.fixed_lag_smooth(run, shot.time, qa, qd, 0, got)
    add = np.einsum("nic,c,njc->nij", s, sig2, s)
    assert np.array_equal(x0, x1, equal_nan=True)
    assert np.allclose(p1[k0:] - p0[k0:], add, rtol=1e-9, atol=1e-12 * np.abs(add).max())
    x10, p10 = smoothing.fixed_lag_smooth(run, shot.time, qa, qd, 10)
    y10, q10 = smoothing.fixed_lag_smooth(run, shot.time, qa, qd, 10, got)
    assert np.array_equal(x10, y10, equal_nan=True)
    wide = np.linalg.eigvalsh(q10[k0:] - p10[k0:])
    assert wide.min() > -1e-12 * np.abs(p10[k0:]).max() and wide.max() > 0


def test_the_start_s_offsets_sensitivity_is_its_pass_s_response_to_an_offset():
    """``kalman.offsets_sensitivity`` (the batch start's error through the
    offsets it was fitted about, ``[ukf] consider_start = "window"``) is a
    linearised pass's response to its offsets: about a fixed linearisation
    (one Gauss-Newton step from the run's own states, no gate) the pass is
    linear in the data, so the state at its last sample moves by the
    sensitivity times a change of one coil's offset, to rounding (measured:
    1e-7 of the response; per whitened unit instead of per volt it would be
    off by the noise, ~1e4)."""
    shot, cfg = _shot(), load_config()
    run, qa, qd, ch = trajectory.filter_shot(shot, cfg)
    fch = ch.with_offset_noise()
    k0, me = run.k0, float(cfg.model.model_error)
    end = k0 + 80
    part = dataclasses.replace(shot, time=shot.time[:end], voltage=shot.voltage[:end])
    xl = run.x[:end]
    init = (k0, run.x_prior[k0], run.p_prior[k0])
    opts = dict(kalman.filter_options(cfg), gate=np.inf, iterations=1, linearise_at=xl)
    base = kalman.run_filter(part, qa, qd, init, fch, **opts)
    sens = kalman.offsets_sensitivity(base, part, fch, kalman.whiten(part, fch)[1], xl, me)
    assert sens is not None and sens.shape == (12, len(shot.coils))
    c = int(np.argmax(np.abs(sens[:3]).sum(axis=0)))
    d = 0.05 * fch.noise[c]
    off = fch.offset.copy()
    off[c] += d
    moved = kalman.run_filter(part, qa, qd, init, dataclasses.replace(fch, offset=off), **opts)
    fd = (moved.x[-1] - base.x[-1]) / d
    assert np.linalg.norm(fd[:3]) > 0
    assert np.allclose(fd, sens[:, c], rtol=1e-4, atol=1e-4 * np.abs(fd).max()), (fd[:3], sens[:3, c])


def test_the_consider_term_starts_from_the_batch_start_s_own_offsets_error():
    """``[ukf] consider_start = "window"`` (the default): a batch start fitted
    about the pre-trigger's offsets taken as exact hands its sensitivity to
    them to the run (``start_sensitivity``, not a track attribute), and
    fixedlag's and ukf's published covariances carry it (``"zero"``, as
    before: from none): the states are the same to the bit, the position
    covariance at the start wider by the start's own part (later the two
    parts of the sensitivity may also cancel: the difference need not be
    positive semi-definite); ``auto_consider_start`` says which rule ran.
    A run that publishes no consider term (``consider`` False: rts's, the
    graph's) neither makes the window's pass nor says it."""
    shot, cfg = _shot(), load_config()
    run = trajectory.filter_shot(shot, cfg, consider=True)[0]
    assert run.info.get("init_source") == "batch" and run.start_sensitivity is not None
    assert "init_offsets_sensitivity" not in run.info
    bare = trajectory.filter_shot(shot, cfg)[0]
    assert bare.start_sensitivity is None and "auto_consider_start" not in bare.info
    assert "init_offsets_sensitivity" not in bare.info
    zero = load_config(overrides={"ukf": {"consider_start": "zero"}})
    assert trajectory.filter_shot(shot, zero, consider=True)[0].start_sensitivity is None
    for m in ("fixedlag", "ukf"):
        a, b = run_method(shot, m, zero), run_method(shot, m, cfg)
        assert np.array_equal(a.state, b.state, equal_nan=True) and np.array_equal(a.valid, b.valid)
        assert "init_offsets_sensitivity" not in b.info
        assert "consider_start = window" in b.info["auto_consider_start"], m
        assert "consider_start = zero" in a.info["auto_consider_start"], m
        k = int(b.info["init_sample"])
        d = b.covariance[k, :3, :3] - a.covariance[k, :3, :3]
        assert np.trace(d) > 0.01 * np.trace(a.covariance[k, :3, :3]), m


def test_the_causal_filter_publishes_the_pre_trigger_offsets_error():
    """``[ukf] consider_offsets = "all"`` (``"auto"``'s choice for ``track``): the causal filter's
    published covariances carry the pre-trigger's offsets' error; the
    estimates are the filter's as before (``"start"``: the older rule, the
    pre-trigger's offsets taken as exact).  On this shot (39 pre-trigger
    samples) the position variance at the track's end is 8 % wider."""
    shot = _shot()
    cfg = {"seed": {"workers": 1}}
    new = run_method(shot, "ukf", cfg)
    assert "consider_offsets = all" in new.info["auto_consider_offsets"]
    old = run_method(shot, "ukf", dict(cfg, ukf={"consider_offsets": "start"}))
    ok = new.valid & np.isfinite(new.state[:, 0])
    assert ok.sum() > 100 and np.array_equal(ok, old.valid & np.isfinite(old.state[:, 0]))
    assert np.array_equal(new.state[ok], old.state[ok])
    d = new.covariance[ok] - old.covariance[ok]
    eig = np.linalg.eigvalsh(d)
    assert eig.min() > -1e-12 * np.abs(old.covariance[ok]).max()
    pos = np.trace(new.covariance[ok, :3, :3], axis1=1, axis2=2) / np.trace(old.covariance[ok, :3, :3], axis1=1,
                                                                             axis2=2)
    assert np.mean(pos[-50:]) > 1.03, np.mean(pos[-50:])


def _reference_widening(run, shot, fch, used, me: float, k0: int) -> np.ndarray:
    """The published covariances of a filter run from ``k0`` with the
    offsets' consider term, by a plain numpy recursion over the channels
    ``used`` (N, C): ``S = F S`` between samples, ``S <- S - K (H S) - K E``
    with ``K = P H^T R^-1`` from the posterior and the Jacobian at the
    prior mean, ``P + S Sigma S^T``."""

    c = len(shot.coils)
    params = ukf.measurement_params(shot.coils.position, shot.coils.axis, shot.coils.sensitivity / fch.noise)
    ks = np.arange(k0, shot.n_samples)
    h, jac = np.empty((ks.size, c)), np.empty((ks.size, c, 12))
    kalman._jacobians(filter_kernels.DIPOLE, params, filter_kernels.NO_SOURCE, np.ascontiguousarray(run.x_prior[ks]), h, jac,
                      np.zeros((0, c, 0)))
    sig2 = (fch.offset_std / fch.noise) ** 2
    path = _sensitivity_path(shot, run, ks, h, jac, used, me)
    return run.p[ks] + np.einsum("mic,c,mjc->mij", path, sig2, path)


def _offset_response(shot, run, qa: float, qd: float, fch, opts: dict, s: np.ndarray) -> tuple[int, np.ndarray]:
    """The whole-record filter's response to a constant offset error, by a
    finite difference: the coil ``S`` (M, 12, C) is most sensitive to, its
    voltage shifted by 0.05 noise deviations from the run's first sample on
    (the same start; the unshifted run must be ``run`` itself).  Returns the
    coil and the response (M, 12): a higher voltage, an offset estimate too
    low, so it is ``-S[:, :, c]`` to first order."""
    k0 = run.k0
    init = (k0, run.x_prior[k0], run.p_prior[k0])
    base = kalman.run_filter(shot, qa, qd, init, fch, **opts)
    assert np.array_equal(base.x[k0:], run.x[k0:])
    c = int(np.argmax(np.abs(s[-1]).sum(axis=0)))
    d = 0.05
    v = shot.voltage.copy()
    v[k0:, c] += d * fch.noise[c]
    moved = kalman.run_filter(dataclasses.replace(shot, voltage=v), qa, qd, init, fch, **opts)
    return c, (moved.x[k0:] - base.x[k0:]) / d


def _sensitivity_path(shot, run, ks: np.ndarray, h: np.ndarray, jac: np.ndarray, used: np.ndarray,
                      me: float) -> np.ndarray:
    """The consider sensitivity S_k (M, 12, C) over the samples ``ks`` by the
    plain recursion: carried by the transition, then ``S - K (H S) - K E_u``
    with the gain from ``run.p`` and the Jacobian ``jac`` at each sample's
    used channels (model error ``me`` on the predicted voltage ``h``)."""
    from magfilter.models import transition

    s = np.zeros((12, h.shape[1]))
    out = np.empty((ks.size, 12, h.shape[1]))
    for i, k in enumerate(ks):
        if i:
            s = transition(float(shot.time[k] - shot.time[k - 1])) @ s
        u = used[k]
        gain = (run.p[k] @ jac[i, u].T) / (1.0 + (me * h[i, u]) ** 2)[None]
        s = s - gain @ (jac[i, u] @ s)
        s[:, u] -= gain
        out[i] = s
    return out


def test_the_consider_term_leaves_out_the_clipped_samples_the_update_left_out():
    """Two channels held at their rails for 12 samples from their peaks
    (one in each array, while the filter runs): the causal whitening leaves
    10 of each out of the updates, and
    the running Tracker's published covariances (``consider_offsets =
    "all"``) are its filter's from its seed plus the consider term over the
    channels each update used (a numpy recursion, above), to 1e-9 of the
    std.  Counted as used (the clipped samples in the gain, review 12
    finding 3), the term differs by far more."""
    from magfilter.measurement import Observations

    shot = small_shot("straight_yaw", noise=0.01, seed=1)
    v = shot.voltage.copy()
    peaks = np.argmax(np.abs(v), axis=0)                 # coil 0 near the first array's, 14 the second's
    for c in (0, 14):
        v[peaks[c]:peaks[c] + 12, c] = v[peaks[c], c]
    faulty = dataclasses.replace(shot, voltage=v)
    # (the reference recursion starts from zero: consider_start = "zero"; the start's own part is the
    # test of the window's sensitivity above)
    cfg = load_config().replace(ukf={"consider_offsets": "all", "consider_start": "zero"})
    tr = ukf.Tracker(faulty.coils, cfg, faulty.noise_std)
    est = tr.step_block(faulty.time, v)
    last = {int(k): j for j, k in enumerate(est.index)}
    k0 = tr.init[0]
    assert not tr.recoveries and "init_offsets_response" not in tr.start_info and k0 < peaks[0] - 20
    fch = tr._ch
    assert fch.offset_noise
    zm = Observations(faulty.coils, fch).whiten(v)
    for c in (0, 14):
        assert not zm[1][peaks[c] + 2:peaks[c] + 12, c].any() and zm[1][peaks[c]:peaks[c] + 2, c].all()
    o = dict(kalman.filter_options(cfg), backend="fast")
    run = kalman.run_filter(faulty, float(cfg.model.q_accel), float(cfg.model.q_dipole), tr.init, fch, **o, zmask=zm,
                            outlier_gate=True)
    ks = np.arange(k0, faulty.n_samples)
    got = np.stack([est.covariance[last[k]] for k in ks])
    me = float(cfg.model.model_error)
    used = zm[1] & ~run.rejected & np.isfinite(run.nis)[:, None]
    ref = _reference_widening(run, faulty, fch, used, me, k0)
    sd = np.sqrt(np.einsum("nii->ni", ref))
    assert np.max(np.abs(np.stack([est.state[last[k]] for k in ks]) - run.x[ks]) / sd) < 1e-9
    norm = sd[:, :, None] * sd[:, None, :]
    assert np.max(np.abs(got - ref) / norm) < 1e-9
    wrong = _reference_widening(run, faulty, fch, np.isfinite(v) & ~fch.whole_channel()[None] & ~run.rejected,
                                me, k0)
    assert np.max(np.abs(wrong - ref) / norm) > 1e-6


def test_the_whole_record_ukf_path_publishes_the_offsets_error():
    """``track --method ukf`` on a shot the causal Tracker does not run
    (``[model] estimate_noise``: the whole-record filter) adds the offsets'
    consider term too (:func:`~magfilter.estimators.kalman.consider_path`, as
    fixedlag): the same estimates, covariances wider by a positive
    semi-definite term, none with ``consider_offsets = "start"``."""
    shot = _shot()
    cfg = {"seed": {"workers": 1}, "model": {"estimate_noise": True}}
    new = run_method(shot, "ukf", cfg)
    assert new.info["auto_start"].startswith("whole record")
    assert "whole record" in new.info["auto_consider_offsets"]
    old = run_method(shot, "ukf", dict(cfg, ukf={"consider_offsets": "start"}))
    assert old.info["auto_consider_offsets"].startswith("not applied")
    ok = new.valid & np.isfinite(new.state[:, 0])
    assert ok.sum() > 100 and np.array_equal(ok, old.valid & np.isfinite(old.state[:, 0]))
    assert np.array_equal(new.state[ok], old.state[ok])
    d = new.covariance[ok] - old.covariance[ok]
    eig = np.linalg.eigvalsh(d)
    assert eig.min() > -1e-12 * np.abs(old.covariance[ok]).max() and eig.max(axis=1).min() >= 0
    pos = np.trace(new.covariance[ok, :3, :3], axis1=1, axis2=2) / np.trace(old.covariance[ok, :3, :3], axis1=1,
                                                                             axis2=2)
    assert np.mean(pos[-50:]) > 1.01, np.mean(pos[-50:])


def test_the_consider_term_on_a_finite_source():
    """With a source other than the point dipole (here the filter's fixed
    axial multipole, ``[model] shape``), consider_path carries the term too
    (:func:`~magfilter.estimators.kalman._consider_run_model`, that source's
    Jacobian; before session 14 it gave none there): its S is a numpy
    recursion's with the source's Jacobian (1e-9; the point dipole's
    Jacobian in its place differs by 0.6 % of a row's largest value), the
    filter's response to a constant offset error (the finite difference of
    the test above), and the whole-record ukf's published covariances say so."""

    shot = _shot()
    cfg = load_config().replace(model={"source": "multipole", "shape": [2e-3, 3e-5]})
    me = float(cfg.model.model_error)
    run, qa, qd, ch = trajectory.filter_shot(shot, cfg)
    assert run.source is not None
    fch = ch.with_offset_noise()
    # (from no sensitivity at the start, as the reference recursion and the finite difference)
    zero = np.zeros((12, len(shot.coils)))
    got = kalman.consider_path(run, shot, fch, me, start=zero)
    assert got is not None
    s, sig2 = got
    k0 = run.k0
    ks = np.arange(k0, shot.n_samples)
    h, jac, _ = kalman.measurement_jacobians(shot, fch, run.x_prior[ks], run.source)
    used = kalman.whiten(shot, fch)[1] & ~run.rejected & np.isfinite(run.nis)[:, None]
    ref = _sensitivity_path(shot, run, ks, h, jac, used, me)
    row = np.abs(ref).max(axis=(0, 2))
    assert np.max(np.abs(s - ref).max(axis=(0, 2)) / row) < 1e-9
    dip = kalman.consider_path(dataclasses.replace(run, source=None), shot, fch, me, start=zero)[0]
    assert np.max(np.abs(dip - ref).max(axis=(0, 2)) / row) > 3e-3
    # the filter's response to an offset error
    seen = trajectory.seen_samples(shot, fch)[k0:]
    c, fd = _offset_response(shot, run, qa, qd, fch, dict(kalman.filter_options(cfg), source=run.source), s)
    err = np.abs(fd + s[:, :, c])[seen] / np.abs(fd[seen]).max(axis=0)
    assert np.median(err) < 0.05, np.median(err)
    tr = ukf.track(shot, cfg, method="ukf")
    assert tr.info["auto_consider_offsets"].startswith("every offsets'"), tr.info["auto_consider_offsets"]
