"""The one measurement object (:class:`magfilter.measurement.Observations`):
its whole-record view is the channel analysis' whitening and mask, which
the graph and the two-sample baseline filter with; its causal view is the
streaming filter's."""

from __future__ import annotations

import warnings

import numpy as np
from conftest import small_shot

from magfilter.measurement import Observations
from magfilter.preprocess import analyse_channels


def _faulty():
    shot = small_shot("sand_target", noise=0.001)
    v = shot.voltage.copy()
    v[40, 2] += 50 * np.nanstd(v[:, 2])          # a spike
    v[60:70, 5] = np.nan                          # a gap
    v[:, 7] = np.clip(v[:, 7], None, 0.5 * np.nanmax(v[:, 7]))   # a clipped channel
    shot.voltage = v
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return shot, analyse_channels(shot)


def test_the_whole_record_view_is_the_channel_analysis():
    shot, ch = _faulty()
    obs = Observations(shot.coils, ch)
    z, mask = obs.record(shot.voltage)
    want = ch.usable(shot.voltage)
    assert np.array_equal(mask, want) and not mask.all()
    ref = (shot.voltage - ch.offset) / ch.noise
    np.testing.assert_array_equal(z[mask], ref[mask])
    assert np.all(z[~mask] == 0.0)
    np.testing.assert_array_equal(obs.sensitivity, shot.coils.sensitivity / ch.noise)
    np.testing.assert_array_equal(obs.position_t, shot.coils.position.T)
    assert obs.position_t.flags.c_contiguous and obs.axis_t.flags.c_contiguous


def test_the_causal_view_knows_no_later_sample():
    shot, ch = _faulty()
    z, mask = Observations(shot.coils, ch).whiten(shot.voltage)
    again = Observations(shot.coils, ch)                 # block by block: the same masks
    parts = [again.whiten(shot.voltage[i:i + 7]) for i in range(0, shot.n_samples, 7)]
    assert np.array_equal(np.vstack([m for _, m in parts]), mask)
    np.testing.assert_array_equal(np.vstack([p for p, _ in parts]), z)
    whole = Observations(shot.coils, ch).record(shot.voltage)[1]
    assert not mask[60:70, 5].any() and not whole[60:70, 5].any()         # missing: masked in both
    assert mask[40, 2] and not whole[40, 2]              # the spike: only the whole record can tell


def _quantisation_step_per_channel(v: np.ndarray) -> np.ndarray:
    """The digitiser-step test one channel at a time (as preprocess wrote it before session 9)."""
    out = np.zeros(v.shape[1])
    for c in range(v.shape[1]):
        d = np.abs(np.diff(v[:, c]))
        d = d[np.isfinite(d) & (d > 0)]
        if d.size < 16:
            continue
        q = float(d.min())
        r = d / q
        if np.mean(np.abs(r - np.round(r)) < 1e-3) > 0.99 and np.median(r) < 1e4:
            out[c] = q
    return out


def test_fast_median_and_quantisation_step_equal_their_references():
    # the channel analysis's faster forms: np.median where every value is finite, every channel's
    # grid test at once; the same numbers (sign of zero included) on random, NaN-holed, flat,
    # quantised and jumping records
    from magfilter.preprocess import _nanmedian, quantisation_step

    rng = np.random.default_rng(1)
    for t in range(600):
        n, c = int(rng.integers(1, 80)), int(rng.integers(1, 6))
        x = rng.normal(size=(n, c)) * 10.0 ** float(rng.integers(-8, 8))
        if t % 3 == 0:
            x = np.round(x * 7) / 7
        if t % 5 == 0:
            x[rng.random(x.shape) < 0.05] = np.nan
        if t % 7 == 0:
            x[:, 0] = 3.0
        if t % 11 == 0:
            x[rng.random(x.shape) < 0.5] = -0.0
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            for keep in (False, True):
                a, b = _nanmedian(x, 0, keep), np.nanmedian(x, axis=0, keepdims=keep)
                assert np.array_equal(a, b, equal_nan=True) and np.array_equal(np.signbit(a), np.signbit(b))
            v = np.round(x / 0.01) * 0.01 if t % 2 == 0 else x.copy()
            if t % 13 == 0:
                v[::9] *= 1e5
            assert np.array_equal(quantisation_step(v), _quantisation_step_per_channel(v))
