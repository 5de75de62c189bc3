"""One shot's measurement, built once from (coils, channel analysis) and
used by every estimator that works on the voltages: the filters (ukf, rts,
fixedlag and the streaming :class:`~magfilter.estimators.ukf.Tracker`), the
factor graph and the two-sample baseline.

It holds the whitening (``z = (V - offset) / noise``), the coil geometry in
the compiled kernels' layouts, and two masks of the usable samples: the
whole record's (:meth:`Observations.record`, the channel analysis' own
``usable``: clipped runs and spikes found with the samples after them) for
the offline estimators, and the causal one (:meth:`Observations.whiten`)
for the streaming filter.
"""

from __future__ import annotations

import numpy as np

from .physics import measurement_params


class Observations:
    """One shot's measurement, built once from (coils, channel analysis):
    whitened voltages ``z = (V - offset) / noise``, the usable-sample mask,
    and the kernels' measurement parameters (coil positions, axes,
    sensitivities over noise).

    The mask of :meth:`whiten` (the streaming filter's) is causal: a sample's mask depends on that sample and the ones
    before it only, so a stream and a whole record mask the same samples.
    What a causal analysis decides, and what it cannot:

    - missing (NaN) samples: masked;
    - dead and flipped channels: decided once, on the samples up to the
      filter's seed (the Tracker's analysis of what it has seen, and the
      polarity check on the seed's window, ``[health] polarity_check``), and
      left out from then on; a channel that dies later is not recognised
      (the innovation gate catches what it gets wrong);
    - clipped samples: the third and later samples of a run of equal values
      at the channel's running extreme (a digitiser's rail); the first two
      of a run cannot be told from signal until the third arrives, and are
      used;
    - spikes: not decidable causally (the fourth-difference test needs the
      two samples after one); left to the per-channel innovation gate.

    :meth:`whiten` is stateful (the running extremes and the last two
    samples): feed it the record in order, in blocks of any size (the
    running stream's one-sample step is the compiled
    :func:`~magfilter.estimators.causal_kernel.whiten_one`, tested equal to it).
    :meth:`record` is the whole record's view (the offline estimators'):
    the channel analysis' own mask, with the clipped runs and spikes it
    found using the samples after them.

    Attributes
    ----------
    offset, noise : (C,) arrays
        The channels' DC offsets and noise std (V).
    params : (7, C) array
        Coil positions, axes and sensitivities over noise, as the compiled
        measurement kernels take them (:func:`magfilter.physics.measurement_params`).
    position_t, axis_t : (3, C) arrays
        Coil positions (m) and unit axes, transposed and contiguous (the
        voltage kernels' layout).
    sensitivity : (C,) array
        Coil sensitivities over noise: the whitened voltage per unit of the
        field's rate.
    """

    def __init__(self, coils, ch):
        self.ch = ch
        self.offset = np.asarray(ch.offset, float)
        self.noise = np.asarray(ch.noise, float)
        self.whole = ch.whole_channel()
        self.params = measurement_params(coils.position, coils.axis, coils.sensitivity / self.noise)
        self.position_t = np.ascontiguousarray(coils.position.T)
        self.axis_t = np.ascontiguousarray(coils.axis.T)
        self.sensitivity = coils.sensitivity / ch.noise
        c = self.offset.shape[0]
        self._hi = np.full(c, -np.inf)
        self._lo = np.full(c, np.inf)
        self._last = np.full((2, c), np.nan)
        self.clipped = np.zeros(c, np.int64)

    def whiten(self, voltage: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Whitened voltages (0 where masked) and the usable mask of the next
        samples, (M, C) each."""
        v = np.atleast_2d(np.asarray(voltage, float))
        with np.errstate(invalid="ignore"):
            hi = np.fmax.accumulate(np.vstack([self._hi[None], v]), axis=0)[1:]
            lo = np.fmin.accumulate(np.vstack([self._lo[None], v]), axis=0)[1:]
            span = np.nan_to_num(hi - lo, nan=0.0, posinf=0.0)
            tol = 1e-9 * span
            ext = np.concatenate([self._last, v])
            same = (np.abs(ext[2:] - ext[1:-1]) <= tol) & (np.abs(ext[2:] - ext[:-2]) <= tol)
            rail = (np.abs(v - hi) <= tol) | (np.abs(v - lo) <= tol)
        clip = same & rail & ~self.whole[None]
        self._hi, self._lo, self._last = hi[-1], lo[-1], ext[-2:]
        self.clipped += clip.sum(axis=0)
        z = (v - self.offset) / self.noise
        mask = np.isfinite(z) & ~self.whole[None] & ~clip
        return np.where(mask, z, 0.0), mask

    def record(self, voltage: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The whole record's whitened voltages (0 where masked) and usable
        mask, (N, C) each, from the channel analysis (``Channels.usable``)."""
        z = (voltage - self.ch.offset) / self.ch.noise
        mask = self.ch.usable(voltage)
        return np.where(mask, z, 0.0), mask
