"""The offsets' error as a Schmidt consider term (ukf_updates.md, session 12).

A pre-trigger's mean of n samples is off by noise / sqrt(n), the same on every
sample; the filters take it as exact, so their published covariances add the
estimates' response to it (:func:`magfilter.estimators.ukf.consider_path`,
``Tracker._consider``)."""

import dataclasses

import numpy as np
from conftest import small_shot

from magfilter.config import load_config
from magfilter.estimators import run_method, ukf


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
    run, qa, qd, ch = ukf.filter_shot(shot, cfg)
    fch = ch.with_offset_noise()
    got = ukf.consider_path(run, shot, fch, float(cfg.model.model_error))
    assert got is not None
    s, sig2 = got
    k0 = run.k0
    # the pre-trigger's mean: variance 1 / n of the noise, whitened by the noise carrying it
    assert np.allclose(sig2, 1.0 / (ch.n_pretrigger + 1.0), rtol=0.05)
    seen = ukf.seen_samples(shot, fch)[k0:]
    assert seen.sum() >= 5
    init = (k0, run.x_prior[k0], run.p_prior[k0])
    opts = ukf.filter_options(cfg)
    base = ukf.run_filter(shot, qa, qd, init, fch, **opts)
    assert np.array_equal(base.x[k0:], run.x[k0:])
    c = int(np.argmax(np.abs(s[-1]).sum(axis=0)))
    d = 0.05
    v = shot.voltage.copy()
    v[k0:, c] += d * fch.noise[c]
    moved = ukf.run_filter(dataclasses.replace(shot, voltage=v), qa, qd, init, fch, **opts)
    fd = (moved.x[k0:] - base.x[k0:]) / d              # a higher voltage: an offset estimate too low
    scale = np.abs(fd[seen]).max(axis=0)
    err = np.abs(fd + s[:, :, c])[seen] / scale
    assert np.median(err) < 0.05, np.median(err)
    last = np.flatnonzero(seen)[-1]
    assert np.linalg.norm(fd[last, :3] + s[last, :3, c]) < 0.2 * np.linalg.norm(fd[last, :3])
    # the fixed-lag smoother: lag 0 is the filter plus S sigma S^T; a lag of 10 widens
    x0, p0 = ukf.fixed_lag_smooth(run, shot.time, qa, qd, 0)
    x1, p1 = ukf.fixed_lag_smooth(run, shot.time, qa, qd, 0, got)
    add = np.einsum("nic,c,njc->nij", s, sig2, s)
    assert np.array_equal(x0, x1, equal_nan=True)
    assert np.allclose(p1[k0:] - p0[k0:], add, rtol=1e-9, atol=1e-12 * np.abs(add).max())
    x10, p10 = ukf.fixed_lag_smooth(run, shot.time, qa, qd, 10)
    y10, q10 = ukf.fixed_lag_smooth(run, shot.time, qa, qd, 10, got)
    assert np.array_equal(x10, y10, equal_nan=True)
    wide = np.linalg.eigvalsh(q10[k0:] - p10[k0:])
    assert wide.min() > -1e-12 * np.abs(p10[k0:]).max() and wide.max() > 0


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
