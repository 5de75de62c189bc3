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
