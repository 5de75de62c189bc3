"""Posterior Cramér-Rao bounds: equal to the Kalman filter's and the RTS
smoother's covariances on a linear-Gaussian model (filterpy as the
reference), equal to the dense inverse of the trajectory information, and
sane on a shot."""

import numpy as np
import pytest
from conftest import small_shot
from filterpy.kalman import KalmanFilter, rts_smoother

from magfilter.bounds import (
    DIFFUSE,
    bounds,
    filter_bound,
    fixed_lag_bound,
    offset_bounds,
    shot_information,
    smoother_bound,
    with_offsets,
)
from magfilter.models import transitions


def _linear_model(rng, n=40, m=5, unit=1e-3):
    times = np.cumsum(rng.uniform(0.5, 1.5, n)) * unit
    f, q = transitions(times, 3.0, 7.0)
    hs = rng.normal(size=(n, m, 12))
    r = np.diag(rng.uniform(0.5, 2.0, m))
    p0 = np.diag(rng.uniform(0.5, 2.0, 12))
    jz = np.einsum("nci,cd,ndj->nij", hs, np.linalg.inv(r), hs)
    return f, q, hs, r, p0, jz


def test_filter_and_smoother_bounds_equal_kalman_and_rts_covariances():
    rng = np.random.default_rng(3)
    f, q, hs, r, p0, jz = _linear_model(rng)
    n = hs.shape[0]
    kf = KalmanFilter(dim_x=12, dim_z=r.shape[0])
    kf.x, kf.P, kf.R = np.zeros(12), p0.copy(), r
    xs, ps, fs, qs = [], [], [], []
    for k in range(n):
        if k:
            kf.predict(F=f[k - 1], Q=q[k - 1])
        kf.update(np.zeros(r.shape[0]), H=hs[k])
        xs.append(kf.x.copy())
        ps.append(kf.P.copy())
    # filterpy's rts_smoother applies Fs[k], Qs[k] for the step k -> k+1
    fs = np.concatenate([f, np.eye(12)[None]])
    qs = np.concatenate([q, np.eye(12)[None]])
    _, p_rts, _, _ = rts_smoother(np.array(xs), np.array(ps), fs, qs)
    fb = filter_bound(f, q, jz, p0)
    sb = smoother_bound(f, q, jz, p0)
    assert np.max(np.abs(fb - np.array(ps))) < 1e-9 * np.max(np.abs(ps))
    assert np.max(np.abs(sb - p_rts)) < 1e-9 * np.max(np.abs(p_rts))


def _add_motion_information(big: np.ndarray, f: np.ndarray, q: np.ndarray, n: int) -> None:
    """Add the motion model's information (steps ``x_{k+1} = F_k x_k + w``,
    ``w ~ N(0, Q_k)``, k < n - 1) to the dense information ``big`` of the n stacked states."""
    for k in range(n - 1):
        qi = np.linalg.inv(q[k])
        a, b = slice(12 * k, 12 * k + 12), slice(12 * k + 12, 12 * k + 24)
        big[a, a] += f[k].T @ qi @ f[k]
        big[b, b] += qi
        big[a, b] -= f[k].T @ qi
        big[b, a] -= qi @ f[k]


@pytest.mark.parametrize("at", [0, 5])
def test_smoother_bound_is_the_inverse_of_the_trajectory_information(at):
    rng = np.random.default_rng(4)
    # steps of ~1 s keep Q well conditioned, so that the dense inverse is accurate
    f, q, hs, r, p0, jz = _linear_model(rng, n=12, unit=1.0)
    n = jz.shape[0]
    big = np.zeros((12 * n, 12 * n))
    for k in range(n):
        big[12 * k:12 * k + 12, 12 * k:12 * k + 12] += jz[k]
    big[12 * at:12 * at + 12, 12 * at:12 * at + 12] += np.linalg.inv(p0)   # the prior on sample `at`
    if at:
        big[:12, :12] += np.eye(12) / DIFFUSE
    _add_motion_information(big, f, q, n)
    dense = np.linalg.inv(big)
    sb = smoother_bound(f, q, jz, p0, at)
    for k in range(n):
        blk = dense[12 * k:12 * k + 12, 12 * k:12 * k + 12]
        # relative to the block's largest entry: the diffuse start (at > 0) costs digits
        # in the covariance-form recursion (about 5e-10 here, see DIFFUSE)
        assert np.max(np.abs(sb[k] - blk)) < 1e-8 * np.abs(blk).max()


def test_bounds_on_a_shot_are_ordered_and_positive():
    shot = small_shot("sand_target", noise=0.001, rate=2e4)
    k0 = int(np.argmax(np.linalg.norm(shot.truth[:, :3], axis=1) < 1.0))
    p0 = np.diag(np.r_[[1e-6] * 3, [1.0] * 3, [1e-2] * 3, [10.0] * 3])
    filt, smooth = bounds(shot, 1e6, 1e10, p0, k0)
    assert np.all(np.isnan(filt[:k0])) and np.all(np.isfinite(filt[k0:]))
    assert np.all(np.linalg.eigvalsh(smooth[k0:]) > 0)
    d = filt[k0:, :3, :3] - smooth[k0:, :3, :3]
    assert np.all(np.linalg.eigvalsh(d) > -1e-9 * np.abs(filt[k0:, :3, :3]).max())
    # the smoother's bound at the last sample is the filter's
    assert np.allclose(smooth[-1], filt[-1], rtol=1e-6, atol=0)
    # the bound tightens as more noise-free information arrives
    half = small_shot("sand_target", noise=0.001, rate=2e4)
    half.noise_std = half.noise_std * 0.5
    f2, s2 = bounds(half, 1e6, 1e10, p0, k0)
    inside = np.linalg.norm(shot.truth[:, :3], axis=1) < 0.3
    assert np.all(np.trace(s2[inside, :3, :3], axis1=1, axis2=2) < np.trace(smooth[inside, :3, :3], axis1=1, axis2=2))


def test_fixed_lag_bound_is_the_smoother_bound_of_the_cut_trajectory():
    rng = np.random.default_rng(5)
    f, q, _, _, p0, jz = _linear_model(rng, n=30)
    lag = 4
    fl = fixed_lag_bound(f, q, jz, p0, lag)
    for k in (0, 7, 25, 29):
        end = min(k + lag, 29)
        cut = smoother_bound(f[:end], q[:end], jz[:end + 1], p0)
        assert np.allclose(fl[k], cut[k], rtol=1e-9, atol=1e-12 * np.abs(cut[k]).max())
    assert np.allclose(fixed_lag_bound(f, q, jz, p0, 0), filter_bound(f, q, jz, p0))
    assert np.allclose(fixed_lag_bound(f, q, jz, p0, 40), smoother_bound(f, q, jz, p0))


def test_bounds_with_unknown_offsets_are_the_inverse_of_the_joint_information():
    """with_offsets: the trajectory and C constant offsets (prior 0 +- var),
    against the dense inverse of their joint information; a prior that pins
    the offsets gives the bound with them known."""
    rng = np.random.default_rng(5)
    n, c = 10, 3
    f, q, _, _, p0, _ = _linear_model(rng, n=n, unit=1.0)
    present = rng.uniform(size=(n, c)) > 0.2
    hw = rng.normal(size=(n, c, 12)) * present[..., None]
    jz = np.einsum("nci,ncj->nij", hw, hw)
    var = np.array([0.5, 0.02, 2.0])
    fa, qa, ja, pa = with_offsets(f, q, jz, hw, present, p0, var)
    m = 12 * n + c
    big = np.zeros((m, m))
    u = slice(12 * n, m)
    big[u, u] += np.diag(1.0 / var)
    big[:12, :12] += np.linalg.inv(p0)
    for k in range(n):
        a = slice(12 * k, 12 * k + 12)
        big[a, a] += jz[k]
        big[a, u] += hw[k].T
        big[u, a] += hw[k]
        big[u, u] += np.diag(present[k].astype(float))
    _add_motion_information(big, f, q, n)
    dense = np.linalg.inv(big)
    sb = smoother_bound(fa, qa, ja, pa)
    for k in range(n):
        blk = dense[12 * k:12 * k + 12, 12 * k:12 * k + 12]
        assert np.max(np.abs(sb[k, :12, :12] - blk)) < 1e-8 * np.abs(blk).max()
    assert np.max(np.abs(sb[0, 12:, 12:] - dense[u, u])) < 1e-8 * np.abs(dense[u, u]).max()
    # the filter's bound at the last sample is the smoother's
    assert np.allclose(filter_bound(fa, qa, ja, pa)[-1], sb[-1], rtol=1e-8, atol=1e-12)
    # unknown offsets loosen the bound; pinned ones give the bound with them known
    plain = smoother_bound(f, q, jz, p0)
    assert np.all(np.trace(sb[:, :3, :3], axis1=1, axis2=2) > np.trace(plain[:, :3, :3], axis1=1, axis2=2))
    pinned = smoother_bound(*with_offsets(f, q, jz, hw, present, p0, np.full(c, 1e-12)))[:, :12, :12]
    assert np.max(np.abs(pinned - plain)) < 1e-6 * np.abs(plain).max()


def test_offset_bounds_on_a_shot_lie_above_the_known_offsets_bounds():
    shot = small_shot("sand_target", noise=0.001, rate=2e4)
    k0 = int(np.argmax(np.linalg.norm(shot.truth[:, :3], axis=1) < 1.0))
    ob = offset_bounds(shot, 1e6, 1e10, shot.noise_std / np.sqrt(50.0), k0, lag=10)
    pinned = offset_bounds(shot, 1e6, 1e10, shot.noise_std * 1e-6, k0)
    f, q, jz, s = shot_information(shot, 1e6, 1e10)
    known = smoother_bound(f[k0:], q[k0:], jz[k0:], DIFFUSE * np.eye(12)) * np.outer(s, s)
    assert np.all(np.isnan(ob["smoother"][:k0])) and set(ob) == {"filter", "smoother", "fixedlag"}

    def tr(b):
        return np.trace(b[:, :3, :3], axis1=1, axis2=2)

    assert np.allclose(tr(pinned["smoother"][k0:]), tr(known), rtol=1e-6, atol=0)
    assert np.all(tr(ob["smoother"][k0:]) > tr(known) * (1 + 1e-6))
    # the fixed-lag bound lies between the smoother's and the filter's
    assert np.all(tr(ob["fixedlag"][k0:]) >= tr(ob["smoother"][k0:]) * (1 - 1e-9))
    assert np.all(tr(ob["fixedlag"][k0:]) <= tr(ob["filter"][k0:]) * (1 + 1e-9))
