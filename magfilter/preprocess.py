"""Channel preparation shared by every estimator: pre-trigger window, DC
offsets, noise levels, and the integrated field of each coil."""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np

from .data import Shot

MIN_PRETRIGGER = 16
"""Fewest pre-trigger samples from which offsets and noise are estimated."""

NOISE_FLOOR = 1e-4
"""Least noise level assumed, relative to the largest channel peak-to-peak
(so that noise-free records track: their estimated noise is this floor, or
the record's quantisation step over sqrt 12 where that is larger)."""

QUIET_LEVEL = 5.0
"""A pre-trigger window is quiet when no channel's trend across it (the
difference of the means of its two halves) nor its spread about its mean
exceeds this many standard deviations of what noise alone gives."""


OFFSET_KINDS = ("pretrigger", "pretrigger less far field", "first pass", "batch start", "none")
"""The estimates of the DC offsets that can be in force (``Channels.offset_kind``)."""


class MagfilterWarning(UserWarning):
    """Something about the data that the user should know (masked channels,
    bridged gaps, missing pre-trigger)."""


@dataclass
class Channels:
    """What the pre-trigger samples say about each channel.

    Attributes
    ----------
    n_pretrigger : int
        Samples before the signal rises that offsets and noise come from
        (0 when too few to use).
    offset : (C,) array, V
        DC offset (clipped mean of the pre-trigger samples; 0 when unknown).
    noise : (C,) array, V
        White-noise standard deviation used by the estimators: the shot's
        ``noise_std`` when it has one, else ``noise_pretrigger``.
    noise_pretrigger : (C,) array, V
        The estimate from the pre-trigger samples (first differences).
    trigger : int
        First sample where some channel rises above its noise.
    dead : (C,) bool array
        Flat channels (no sample-to-sample change at all while others see
        noise or signal): estimators leave them out.
    saturated : (N, C) bool array
        Samples in clipped runs at a channel's rails.
    spikes : (N, C) bool array
        Isolated one-sample outliers.
    flipped : (C,) bool array
        Channels whose sign disagrees with the array-wide fit
        (:func:`magfilter.health.polarity_check`; all False
        when not checked).
    noise_source : str
        ``given`` (the shot's ``noise_std``), ``pretrigger``, ``data`` (the
        whole record's fourth differences, see :func:`data_noise`); with
        ``+floor`` where the floor (:data:`NOISE_FLOOR`) applied.
    offset_source : str
        What the offsets in force are, in words (the ``auto_offsets_source``
        track attr): ``pretrigger`` (a quiet pre-trigger measured them), or
        why not (``none: too few pre-trigger samples``, ``none: the
        pre-trigger holds signal``), or the estimate that replaced them.
    offset_kind : str
        Which estimate of the offsets is in force, the one record every
        route into ``offset`` sets together with ``offset_std``
        (:meth:`with_offsets`): ``pretrigger`` (the window's clipped mean),
        ``pretrigger less far field`` (:func:`far_field_offsets`), ``first
        pass`` (:func:`magfilter.estimators.offsets.first_pass_offsets`),
        ``batch start`` (:func:`magfilter.estimators.trajectory.start_offsets`) or
        ``none`` (zero: nothing measured them).
    offset_samples : int
        Samples an estimate of the offsets from the data counts as (the
        integrated field's offset ramp; 0: one sample).
    offset_std : (C,) array, V, or None
        Std of the offsets in force (of ``offset_kind``'s estimate); None
        where none is in force (``none``).  A pre-trigger's:
        ``noise / sqrt(n)``, on channels whose noise is below the floor
        (:data:`NOISE_FLOOR`) ``max(noise, 2 * trend)`` instead (trend: the
        difference of the means of the window's halves), where a far field
        rising through the window, not the noise, is the error of the mean
        (noise-free records); the other estimates' are theirs (see
        :func:`far_field_offsets`, :func:`magfilter.estimators.offsets.first_pass_offsets`,
        :func:`magfilter.estimators.trajectory.start_offsets`).
    offset_noise : bool
        True on the copy :meth:`with_offset_noise` makes (``noise`` then
        carries ``offset_std``).
    noise_floored : bool
        Some channel's noise is the floor (:data:`NOISE_FLOOR`; the
        ``+floor`` of ``noise_source``), decided where the noise is.
    first_pass_failed : bool
        The first pass was tried and failed (the offsets are as analysed).
    far_field_V : (C,) array, V, or None
        The projectile's far field in the pre-trigger window (its mean),
        predicted from the filter's start and taken out of ``offset``
        (:func:`far_field_offsets`); None: not done.
    """

    n_pretrigger: int
    offset: np.ndarray
    noise: np.ndarray
    noise_pretrigger: np.ndarray
    trigger: int
    dead: np.ndarray = None  # type: ignore[assignment]
    saturated: np.ndarray = None  # type: ignore[assignment]
    spikes: np.ndarray = None  # type: ignore[assignment]
    flipped: np.ndarray = None  # type: ignore[assignment]
    noise_source: str = "pretrigger"
    offset_source: str = "pretrigger"
    offset_kind: str = "pretrigger"
    offset_samples: int = 0
    offset_std: np.ndarray | None = None
    offset_noise: bool = False
    noise_floored: bool = False
    first_pass_failed: bool = False
    far_field_V: np.ndarray | None = None

    @property
    def offsets_measured(self) -> bool:
        """True when a quiet pre-trigger measured the DC offsets (whether or
        not a later estimate replaced them: ``offset_kind``)."""
        return self.n_pretrigger > 0

    @property
    def offsets_from_data(self) -> bool:
        """True when the offsets in force were estimated from the data (the
        first pass's or the batch start's: ``offset_kind``), not a
        pre-trigger's."""
        return self.offset_kind in ("first pass", "batch start")

    @property
    def cut_after_signal(self) -> bool:
        """Whether the smoothers (rts's :func:`~magfilter.estimators.trajectory.trajectory_smooth`,
        the graph) leave out the samples after the last one where some
        channel sees the projectile: where some channel's noise is the floor
        (a noise-free record: the floor keeps the position std small long
        after the signal is gone), or where the offsets are the data's (the
        first pass's, the batch start's) or the first pass failed (the
        smoother estimates them about zero): after the exit the weak far
        field is confounded with them (measured on straight_yaw started
        0.7 m out with offsets: graph 0.52 mm with the cut, 1.37 mm
        without).  Not on a noisy record whose offsets a pre-trigger
        measured, where the cut loses information (the gains of
        test_self_calibration 0.0066 -> 0.0096 rms with it)."""
        return self.noise_floored or self.offsets_from_data or self.first_pass_failed

    @property
    def offsets_exact(self) -> bool:
        """True when a quiet pre-trigger measured the offsets in force to its
        mean's ``noise / sqrt(n)``; False also where it measured them at the
        noise floor (a noise-free record), where the far field in the window
        biases the mean by more (``offset_std``): the baselines then fit the
        offsets' ramp as they do where none were measured."""
        if not self.offsets_measured or not self.offset_kind.startswith("pretrigger"):
            return False
        return self.offset_std is None or bool(np.all(self.offset_std <= 1.0001 * self.noise
                                                      / np.sqrt(self.n_pretrigger)))

    def with_offsets(self, offset: np.ndarray, std: np.ndarray | None, kind: str, source: str,
                     **fields) -> Channels:
        """A copy with another estimate of the offsets in force: the one
        route every estimate takes into ``offset``, which replaces the
        offsets, their std, ``offset_kind`` and ``offset_source`` together.
        On a copy that carries the old std in its noise
        (:meth:`with_offset_noise`) the noise is the analysed one again.

        Parameters
        ----------
        offset : (C,) array, V
        std : (C,) array, V, or None
            The estimate's std (None: none in force).
        kind : str
            ``offset_kind``.
        source : str
            ``offset_source``.
        **fields
            Other fields the same route sets (``far_field_V``,
            ``first_pass_failed``).
        """
        import dataclasses

        if kind not in OFFSET_KINDS:
            raise ValueError(f"unknown offset kind {kind!r}")
        noise = self.noise
        if self.offset_noise:
            noise = np.sqrt(np.maximum(noise ** 2 - self.offset_std ** 2, 0.0))
        return dataclasses.replace(self, offset=np.asarray(offset, float), noise=noise, offset_noise=False,
                                   offset_std=None if std is None else np.asarray(std, float), offset_kind=kind,
                                   offset_source=source, **fields)

    def offset_prior(self, wide: float) -> tuple[np.ndarray | None, str]:
        """Prior std (C,), in noise deviations (``noise``), of each offset's
        error about ``offset``, for the estimators that take the offsets as
        unknowns (the graph's offset variables, rts's smoother offsets), and
        where it comes from.

        - the data's estimates (``offsets_from_data``: the first pass's,
          the batch start's): ``wide`` (the first pass's own std is
          over-confident: measured on straight_yaw late with offsets, seed
          0, rts 0.376 mm at coverage 0.68 with it as the prior, 0.203 at
          1.00 with the wide one);
        - a pre-trigger's mean of n samples (``offset_kind`` ``pretrigger``,
          also less the far field): the larger of ``offset_std`` (the far
          field's bias where the noise is at its floor, or the error of its
          prediction) and the window's own noise over sqrt n
          (``noise_pretrigger``, which a given ``noise_std`` may differ
          from), at least 1e-3 / sqrt n;
        - the first pass failed: ``wide`` about zero;
        - else None: nothing measured the offsets and the data did not ask
          for them (the offsets stay as they are).

        Parameters
        ----------
        wide : float
            The wide prior std, noise deviations (``[ukf] offset_prior``,
            ``[graph] offset_prior``).
        """
        c = self.offset.shape[0]
        if self.offsets_from_data:
            return np.full(c, float(wide)), f"+-{wide:g} noise deviations about the {self.offset_source}"
        if self.offset_kind.startswith("pretrigger") and self.offsets_measured:
            n = float(self.n_pretrigger)
            with np.errstate(invalid="ignore", divide="ignore"):
                ratio = np.nan_to_num(self.noise_pretrigger / self.noise, nan=1.0, posinf=1.0)
            sig = np.maximum(ratio, 1e-3) / np.sqrt(n)
            why = f"pre-trigger mean of {self.n_pretrigger} samples"
            if self.offset_kind != "pretrigger":
                why += " less its far field"
            if self.offset_std is not None:
                base = self.noise
                if self.offset_noise:
                    base = np.sqrt(np.maximum(base ** 2 - self.offset_std ** 2, 1e-300))
                wider = self.offset_std / base > 1.0000001 * sig
                sig = np.maximum(sig, self.offset_std / base)
                if wider.any():
                    why += (f" (the far field's bias on the {int(wider.sum())} channels at the noise floor)"
                            if self.offset_kind == "pretrigger" else
                            f" (its std on {int(wider.sum())} channels)")
            return sig, why
        if self.first_pass_failed:
            return np.full(c, float(wide)), f"+-{wide:g} noise deviations about zero (the first pass failed)"
        return None, f"none (offsets {self.offset_source})"

    def with_offset_noise(self) -> Channels:
        """A copy whose ``noise`` carries the std of the offsets in force,
        for the filters that take the offsets as exact (ukf, fixedlag and
        rts's first pass).

        Each channel's measurement variance becomes
        ``noise^2 + offset_std^2``: the offset estimate's error, the same on
        every sample, is added to the white noise of each.  ``offset_std``
        is that of the one estimate in force (``offset_kind``: the
        pre-trigger's, the pre-trigger's less its far field, the first
        pass's or the batch start's), never one that estimate replaced.  On
        a noisy record with a pre-trigger it is ``noise^2 (1 + 1/n)``, a rise
        of at most 3 %; on a noise-free one, where the far field rising
        through the pre-trigger biases the offsets, it keeps the bands
        honest (fixedlag, straight_yaw far clean, noise 0: coverage 0.24
        with the offsets taken as exact).  Unchanged (``self``) where no
        estimate is in force (or it gave no std) or the copy already
        carries it.

        Returns
        -------
        Channels
        """
        if self.offset_noise or self.offset_std is None or self.offset_kind == "none":
            return self
        import dataclasses

        return dataclasses.replace(self, noise=np.hypot(self.noise, self.offset_std), offset_noise=True)

    def auto_attrs(self) -> dict:
        """The track attrs stating what the channel analysis decided."""
        return {"auto_noise_source": self.noise_source, "auto_noise_median_V": float(np.median(self.noise)),
                "auto_offsets_source": self.offset_source, "auto_offsets_kind": self.offset_kind,
                "auto_offsets_std_median_V": (float(np.median(self.offset_std)) if self.offset_std is not None
                                              else float("nan")),
                "auto_pretrigger_samples": int(self.n_pretrigger)}

    def usable(self, voltage: np.ndarray) -> np.ndarray:
        """(N, C) bool: samples present, not clipped, not spikes, on channels
        that are neither dead nor flipped."""
        ok = np.isfinite(voltage) & ~self.whole_channel()[None]
        if self.saturated is not None:
            n = min(ok.shape[0], self.saturated.shape[0])   # a stream outgrows its analysis
            ok[:n] &= ~(self.saturated[:n] | self.spikes[:n])
        return ok

    def whole_channel(self) -> np.ndarray:
        """(C,) bool: channels left out entirely (dead or flipped)."""
        out = np.zeros(self.offset.shape, bool)
        for flags in (self.dead, self.flipped):
            if flags is not None:
                out |= flags
        return out

    def masked_counts(self, voltage: np.ndarray) -> dict[str, np.ndarray]:
        """(C,) counts of the samples each reason masks: ``missing``, ``dead``,
        ``saturated``, ``spikes``, ``flipped``."""
        n = voltage.shape[0]
        return {"missing": (~np.isfinite(voltage)).sum(axis=0), "dead": n * self.dead,
                "saturated": self.saturated.sum(axis=0), "spikes": self.spikes.sum(axis=0),
                "flipped": n * self.flipped}


def _nanmedian(x: np.ndarray, axis: int = 0, keepdims: bool = False) -> np.ndarray:
    """``np.nanmedian``, by ``np.median`` where every value is finite (the
    same numbers to the bit, several times faster on (N, C) arrays: numpy's
    nanmedian of a short axis goes through masked arrays)."""
    if x.shape[axis] > 0 and np.isfinite(x).all():
        return np.median(x, axis=axis, keepdims=keepdims)
    return np.nanmedian(x, axis=axis, keepdims=keepdims)


def _robust_std(x: np.ndarray, axis: int = 0) -> np.ndarray:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        med = _nanmedian(x, axis=axis, keepdims=True)
        return 1.4826 * _nanmedian(np.abs(x - med), axis=axis)


def _diff_noise(x: np.ndarray, floor: float, nz: np.ndarray | None = None) -> np.ndarray:
    """White-noise std per channel from first differences, floored (``nz``:
    the unfloored std, :func:`_diff_std`, when the caller has it)."""
    nz = _diff_std(x) if nz is None else nz
    return np.where(np.isfinite(nz) & (nz > floor), nz, floor)


def _diff_std(x: np.ndarray) -> np.ndarray:
    """The robust std of the first differences per channel over sqrt 2 (unfloored)."""
    return _robust_std(np.diff(x, axis=0)) / np.sqrt(2.0)


def _dead(v: np.ndarray) -> np.ndarray:
    """Channels whose record never changes while some other channel does."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        change = np.nanmax(np.abs(np.diff(v, axis=0)), axis=0)
    change = np.nan_to_num(change)
    return change <= 1e-12 * max(float(change.max()), 1e-300)


def _clipped(v: np.ndarray, run: int = 3) -> np.ndarray:
    """(N, C) bool: runs of ``run`` or more samples sitting exactly at a
    channel's largest or smallest value (a digitiser's rail)."""
    out = np.zeros(v.shape, bool)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        hi, lo = np.nanmax(v, axis=0), np.nanmin(v, axis=0)
    tol = 1e-9 * np.nan_to_num(hi - lo)
    for rail in (np.abs(v - hi) <= tol, np.abs(v - lo) <= tol):
        for c in np.flatnonzero(rail.sum(axis=0) >= run):
            x = np.r_[0, rail[:, c].astype(np.int8), 0]
            starts, ends = np.flatnonzero(np.diff(x) == 1), np.flatnonzero(np.diff(x) == -1)
            for a, b in zip(starts, ends):
                if b - a >= run:
                    out[a:b, c] = True
    return out


_D4 = np.array([1.0, -4.0, 6.0, -4.0, 1.0])


def _spikes(v: np.ndarray, noise: np.ndarray, level: float = 8.0) -> np.ndarray:
    """(N, C) bool: one-sample outliers.

    A spike of height A at sample k makes the fourth difference
    ``A (1, -4, 6, -4, 1)`` centred on k, while a smooth signal's fourth
    difference is small.  Where the fourth difference exceeds ``level`` times
    that of white noise (``sqrt(70)`` noise deviations), the samples around
    are fitted, by least squares, as a sum of such patterns (one unknown
    height per sample of the cluster, so that spikes two or three samples
    apart are told apart).  A height is a spike when its pattern exceeds the
    same level, its neighbours' heights are below a third of it (a step
    gives a run of equal heights), and the patterns explain the cluster's
    fourth differences to a quarter of their size.
    """
    n, c = v.shape
    out = np.zeros(v.shape, bool)
    if n < 9:
        return out
    d4 = np.zeros(v.shape)
    d4[2:-2] = np.nan_to_num(np.diff(v, 4, axis=0))      # centred on each sample
    thr = level * np.sqrt(70.0) * noise
    for ch in np.flatnonzero((np.abs(d4) > thr[None]).any(axis=0)):
        hot = np.flatnonzero(np.abs(d4[:, ch]) > thr[ch])
        for cluster in np.split(hot, np.flatnonzero(np.diff(hot) > 4) + 1):
            cand = np.arange(max(cluster[0], 2), min(cluster[-1], n - 3) + 1)
            obs = np.arange(max(cand[0] - 2, 2), min(cand[-1] + 2, n - 3) + 1)
            off = obs[:, None] - cand[None, :] + 2
            m = np.where((off >= 0) & (off <= 4), _D4[np.clip(off, 0, 4)], 0.0)
            y = d4[obs, ch]
            h, *_ = np.linalg.lstsq(m, y, rcond=None)
            if np.linalg.norm(m @ h - y) > 0.25 * np.linalg.norm(y):
                continue
            big = 6.0 * np.abs(h) > thr[ch]
            nb = np.maximum(np.abs(np.r_[0.0, h[:-1]]), np.abs(np.r_[h[1:], 0.0]))
            out[cand[big & (nb < np.abs(h) / 3.0)], ch] = True
    return out


def analyse_channels(shot: Shot, threshold: float = 8.0) -> Channels:
    """Pre-trigger window, offsets, noise (see :func:`_analyse`), and the
    channels' health: dead channels, clipped runs and spikes.  Warns with what
    is masked.  Flipped channels need an array-wide dipole fit, so the check
    lives with the fit (:func:`magfilter.health.polarity_check`;
    :func:`magfilter.health.channels_of` runs both)."""
    ch = _analyse(shot, threshold)
    v = shot.voltage
    ch.dead = _dead(v)
    ch.saturated = _clipped(v) & ~ch.dead[None]
    ch.spikes = _spikes(v, ch.noise_pretrigger) & ~ch.dead[None]
    ch.flipped = np.zeros(v.shape[1], bool)
    names = shot.coils.name
    if ch.dead.any():
        warnings.warn(f"{shot.source}: flat (dead) channels left out: "
                      f"{', '.join(names[c] for c in np.flatnonzero(ch.dead))}", MagfilterWarning, stacklevel=2)
    for what, mask in (("clipped samples at the rails", ch.saturated), ("spikes", ch.spikes)):
        if mask.any():
            cnt = mask.sum(axis=0)
            warnings.warn(f"{shot.source}: masked {what}: "
                          + ", ".join(f"{names[c]}:{cnt[c]}" for c in np.flatnonzero(cnt)),
                          MagfilterWarning, stacklevel=2)
    return ch


def data_noise(v: np.ndarray) -> np.ndarray:
    """White-noise standard deviation of each channel from the whole record:
    the robust scale (MAD) of its fourth differences over ``sqrt 70`` (the
    fourth difference of white noise has variance ``70 sigma^2``; that of a
    signal sampled well above its bandwidth is far smaller, and the MAD
    ignores the minority of samples where it is not)."""
    return _robust_std(np.diff(v, 4, axis=0)) / np.sqrt(70.0)


def quantisation_step(v: np.ndarray) -> np.ndarray:
    """(C,) the digitiser step of each channel where its samples sit on a
    grid (every difference a whole multiple of the smallest one), else 0."""
    out = np.zeros(v.shape[1])
    d = np.abs(np.diff(v, axis=0))
    use = np.isfinite(d) & (d > 0)
    size = use.sum(axis=0)
    # every channel's test at once (the same numbers as one channel at a time); the median only
    # where the grid test passes
    with np.errstate(invalid="ignore", divide="ignore"):
        q = np.min(np.where(use, d, np.inf), axis=0) if d.shape[0] else np.full(d.shape[1], np.inf)
        r = d / q[None]
        on = (np.abs(r - np.round(r)) < 1e-3) & use
        frac = on.sum(axis=0) / np.maximum(size, 1)
    for c in np.flatnonzero((size >= 16) & (frac > 0.99)):
        if np.median(r[use[:, c], c]) < 1e4:
            out[c] = q[c]
    return out


def quiet(x: np.ndarray, noise: np.ndarray, level: float = QUIET_LEVEL) -> bool:
    """Whether a window of samples holds nothing but noise (and offsets):
    on every channel, the difference of the means of its two halves and the
    excess of its spread over the noise stay below ``level`` standard
    deviations of what white noise gives (a far-field signal rising through
    the window fails the first; any other signal the second)."""
    n = x.shape[0]
    if n < 4:
        return False
    h = n // 2
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        trend = (np.nanmean(x[n - h:], axis=0) - np.nanmean(x[:h], axis=0)) / (noise * np.sqrt(2.0 / h))
        chi = np.nansum(((x - np.nanmean(x, axis=0)) / noise) ** 2, axis=0)
    spread = (chi - (n - 1)) / np.sqrt(2.0 * (n - 1))
    return bool(np.all(np.nan_to_num(np.abs(trend)) < level) and np.all(np.nan_to_num(spread) < level))


def _analyse(shot: Shot, threshold: float) -> Channels:
    """Find the pre-trigger window, judge it, and estimate offsets and noise.

    Noise: the shot's ``noise_std`` when it has one; else from a quiet
    pre-trigger (first differences, ``std(diff) / sqrt 2``, robust); else
    from the whole record (:func:`data_noise`).  Every level is floored at
    :data:`NOISE_FLOOR` of the largest peak-to-peak or the quantisation
    step over sqrt 12, so noise-free records get a finite, small noise.

    The trigger is the first sample where any channel departs from its
    offset by ``threshold`` noise deviations for two samples running.  The
    pre-trigger window is the first third of the samples before the trigger
    (the signal rises as ``r^-4``: there it is ~1/80 of the trigger level);
    it is judged by :func:`quiet` and halved while it holds signal (a far
    field already present, e.g. at a high sampling rate), and each offset is
    the mean of its samples within four noise deviations of their median.
    With fewer than :data:`MIN_PRETRIGGER` quiet samples a warning is given
    and the offsets are zero: not measured (``offset_source`` says why).
    """
    v = shot.voltage
    n, c = v.shape
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        ptp = np.nan_to_num(np.nanmax(v, axis=0) - np.nanmin(v, axis=0))
    floor = np.maximum(NOISE_FLOOR * float(ptp.max()), quantisation_step(v) / np.sqrt(12.0))
    floor = np.where(floor > 0, floor, 1e-30)
    given = None if shot.noise_std is None else np.asarray(shot.noise_std, float)

    def whole_noise() -> tuple[np.ndarray, np.ndarray]:
        # the whole record's noise (data_noise) and where the floor sets it: only where it is used
        # (no given noise, or no pre-trigger to measure one)
        nd = np.nan_to_num(data_noise(v), nan=0.0)
        return np.maximum(nd, floor), nd < floor

    head = v[: max(MIN_PRETRIGGER, n // 20)]
    if given is not None:
        scale = np.maximum(given, floor)
    else:
        whole, floored = whole_noise()
        scale = np.minimum(_diff_noise(head, floor), whole)
    scale = np.maximum(scale, floor)
    offset0 = np.nan_to_num(_nanmedian(head, axis=0))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        dev = np.nanmax(np.abs(v - offset0) / scale, axis=1)
    hot = np.nan_to_num(dev, nan=0.0) > threshold
    both = hot[:-1] & hot[1:]
    trigger = int(np.argmax(both)) if both.any() else n
    n_pre = int(trigger // 3)

    def noise_said(base: str, fl: np.ndarray) -> dict:
        # the noise's source and whether the floor set some channel's level, decided together
        return {"noise_source": base + ("+floor" if np.any(fl) else ""), "noise_floored": bool(np.any(fl))}

    def without(why: str) -> Channels:
        warnings.warn(f"{shot.source}: {why}: DC offsets are not measured (taken as zero, or estimated from "
                      "the data by the estimators that can)", MagfilterWarning, stacklevel=3)
        if given is not None:
            return Channels(0, np.zeros(c), np.maximum(given, floor), whole_noise()[0], trigger,
                            **noise_said("given", given < floor),
                            offset_source=f"none: {why}", offset_kind="none")
        return Channels(0, np.zeros(c), whole, whole, trigger, **noise_said("data", floored),
                        offset_source=f"none: {why}", offset_kind="none")

    if n_pre < MIN_PRETRIGGER:
        return without(f"only {n_pre} pre-trigger samples (need {MIN_PRETRIGGER})")
    # judged against the noise the estimators will use (floored): on a
    # noise-free record the far field is always there, and judged against the
    # noise actually there (none) no pre-trigger was ever quiet, so offsets
    # went unmeasured (straight_yaw noise-free with offsets: rts 1.8 mm,
    # coverage 0); where the floor sets the level, the window's trend goes
    # into the offsets' std (offset_std) instead
    while n_pre >= MIN_PRETRIGGER and not quiet(v[:n_pre], _diff_noise(v[:n_pre], floor)
                                                if given is None else np.maximum(given, floor)):
        n_pre //= 2
    if n_pre < MIN_PRETRIGGER:
        return without("the pre-trigger holds signal (the projectile's far field)")
    pre = v[:n_pre]
    nz_pre = _diff_std(pre)
    noise_pre = _diff_noise(pre, floor, nz_pre)
    med = _nanmedian(pre, axis=0)
    clip = np.abs(pre - med) <= 4.0 * noise_pre
    with np.errstate(invalid="ignore", divide="ignore"):
        offset = np.nansum(np.where(clip, pre, 0.0), axis=0) / clip.sum(axis=0)
    offset = np.where(np.isfinite(offset), offset, 0.0)
    noise = np.maximum(given, floor) if given is not None else noise_pre
    below = _diff_noise(pre, 0.0, nz_pre) < floor if given is None else given < floor
    std = np.where(below, np.maximum(noise, 2.0 * _trend(pre)), noise / np.sqrt(n_pre))
    if given is not None:
        return Channels(n_pre, offset, noise, noise_pre, trigger, **noise_said("given", given < floor), offset_std=std)
    return Channels(n_pre, offset, noise_pre, noise_pre, trigger,
                    **noise_said("pretrigger", noise_pre <= floor * 1.0000001), offset_std=std)


def _trend(x: np.ndarray) -> np.ndarray:
    """(C,) the difference of the means of a window's two halves, absolute."""
    h = x.shape[0] // 2
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return np.nan_to_num(np.abs(np.nanmean(x[x.shape[0] - h:], axis=0) - np.nanmean(x[:h], axis=0)))


def far_field_offsets(shot: Shot, ch: Channels, k0: int, x0: np.ndarray, p0: np.ndarray | None = None) -> Channels:
    """The pre-trigger's offsets less the projectile's far field in its
    window, predicted from the filter's start, with the std of that
    estimate.

    A pre-trigger window holds the far field of the approaching projectile
    as well as the offsets, and its mean takes that field for offset: a
    bias the same on every sample, which the filters that take the offsets
    as exact cannot average down, and which grows against the mean's
    ``noise / sqrt(n)`` as the sampling rate rises (issue 12 item 5: the
    sand-target shot at 250 kHz, fixedlag 0.185 mm at coverage 0.67 with
    the pre-trigger's offsets, 0.124 mm at 1.00 with the true ones).  Once
    the start ``(k0, x0)`` is known, the dipole's voltages over the window
    follow from it, carried back at constant velocity and moment (the field
    there is far and weak: its direction changes little), and their mean is
    subtracted from the offsets.  Causal given the start: it reads the
    samples up to ``k0`` only.

    The corrected estimate's std (``offset_std``, replacing the
    pre-trigger's, which on channels at the noise floor was made of the far
    field's trend this removes): with ``p0``, the mean's white-noise error
    ``noise / sqrt(n)`` and the predicted far field's, ``p0`` carried
    through it (linearised, central differences), in quadrature; on the
    channels at the noise floor at least twice the trend left in the window
    once the prediction is taken out (the prediction's own shape error).
    Without ``p0`` the pre-trigger's std is kept (it bounds the error of
    the corrected mean too).

    Parameters
    ----------
    shot : Shot
    ch : Channels
    k0 : int
        The start's sample.
    x0 : (12,) array
        The start's state there (SI).
    p0 : (12, 12) array, optional
        Its covariance.

    Returns
    -------
    Channels
        A copy with the corrected offsets (``offset_kind`` ``pretrigger
        less far field``), their std and ``far_field_V`` (C,), the mean far
        field removed; ``ch`` itself where the pre-trigger's offsets are not
        the ones in force (none measured, or another estimate replaced them,
        or this was done already), or the start is not finite or lies inside
        the window.
    """
    from .physics import coil_voltages_compiled

    n = int(ch.n_pretrigger)
    x0 = np.asarray(x0, float)
    if (not ch.offsets_measured or ch.offset_kind != "pretrigger" or not np.all(np.isfinite(x0)) or k0 < n):
        return ch
    dt = shot.time[:n] - shot.time[k0]
    co = shot.coils

    def window(x: np.ndarray) -> np.ndarray:
        states = np.zeros((n, 12))
        states[:, :3] = x[:3] + dt[:, None] * x[3:6]
        states[:, 3:6] = x[3:6]
        states[:, 6:9] = x[6:9]
        with np.errstate(all="ignore"):
            return coil_voltages_compiled(states, co.position, co.axis, co.sensitivity)

    samples = window(x0)
    far = np.mean(samples, axis=0)
    if not np.all(np.isfinite(far)):
        return ch
    std = ch.offset_std
    if p0 is not None and std is not None:
        p0 = np.asarray(p0, float)
        jac = np.zeros((far.size, 12))
        for i in range(12):
            h = 1e-3 * np.sqrt(p0[i, i]) if np.isfinite(p0[i, i]) and p0[i, i] > 0 else 0.0
            if h > 0:
                e = np.zeros(12)
                e[i] = h
                jac[:, i] = (np.mean(window(x0 + e), axis=0) - np.mean(window(x0 - e), axis=0)) / (2 * h)
        ok = np.all(np.isfinite(p0)) and np.all(np.isfinite(jac))
        var = np.einsum("ci,ij,cj->c", jac, p0, jac) if ok else np.full(far.size, np.inf)
        white = ch.noise / np.sqrt(n)
        floored = std > 1.0001 * white          # the pre-trigger's std was its far field's trend
        pred = np.sqrt(np.maximum(var, 0.0))
        pred = np.where(floored, np.maximum(pred, 2.0 * _trend(shot.voltage[:n] - samples)), pred)
        new = np.hypot(white, pred)
        std = np.where(np.isfinite(new), new, std)
    return ch.with_offsets(ch.offset - far, std, "pretrigger less far field",
                           f"{ch.offset_source} less the projectile's far field in it (predicted from the start "
                           f"at sample {int(k0)})", far_field_V=far)


FAR_FIELD_HELD = 1.0
"""The far field (in one sample's noise, :func:`far_field_held`) above which
a pre-trigger window is no quiet pre-trigger for the filters that take its
offsets as exact (the rule of the first pass and of the causal start)."""


def far_field_held(ch: Channels, per_mean: bool = False) -> float:
    """The far field a pre-trigger window held, as predicted by
    :func:`far_field_offsets` (``ch.far_field_V``), in one sample's noise
    (``per_mean``: in the window mean's own error ``noise / sqrt(n)``, n
    the pre-trigger's samples): the largest over the coils (0 where none
    was predicted).

    Above :data:`FAR_FIELD_HELD` the window is no quiet pre-trigger for the filters that take
    its offsets as exact: a record started near the array, whose "quiet"
    window :func:`quiet` passes because a nearly constant level has neither
    trend nor spread (tumbling started 0.7 m out, 0.1 %: 22-29 samples
    holding 6.5-7.2 noise deviations of far field on the worst coil).  The
    whole-record filters then estimate the offsets by a first pass
    (:func:`~magfilter.estimators.offsets.first_pass_offsets`); the causal
    filter (:class:`~magfilter.estimators.ukf.Tracker`), which has no pass
    over the record, keeps the corrected offsets with a std of at least the
    far field taken out, carried in its noise and published covariances.

    Parameters
    ----------
    ch : Channels
        After :func:`far_field_offsets`.
    per_mean : bool
        In the mean's error (``[seed] far_refit = "mean"``,
        :meth:`~magfilter.estimators.trajectory.BatchStart._far_field_refit`).

    Returns
    -------
    float
    """
    if ch.far_field_V is None:
        return 0.0
    scale = np.sqrt(max(int(ch.n_pretrigger), 1)) if per_mean else 1.0
    return float(np.max(np.abs(np.nan_to_num(ch.far_field_V)) / ch.noise) * scale)


def bridge_nans(v: np.ndarray, t: np.ndarray, source: str = "shot") -> np.ndarray:
    """Linear interpolation across NaN samples of each channel (for integration),
    with a warning naming the channels bridged."""
    bad = ~np.isfinite(v)
    if not bad.any():
        return v
    out = v.copy()
    cols = np.flatnonzero(bad.any(axis=0))
    for c in cols:
        ok = ~bad[:, c]
        out[:, c] = np.interp(t, t[ok], v[ok, c]) if ok.sum() >= 2 else 0.0
    warnings.warn(f"{source}: bridged {int(bad.sum())} missing samples in {cols.size} channel(s) "
                  f"by interpolation before integrating", MagfilterWarning, stacklevel=2)
    return out


def integrate_flux(shot: Shot, ch: Channels, b0: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Integrated field along each coil axis, ``a.B = -(1/s) int (V - offset) dt``.

    The field is taken as ``b0`` (zero by default) at the start of the record,
    where the projectile is far away.  (Starting later, at the trigger, would
    cut the integrated noise of a long pre-trigger, but the field there is a
    few per cent of its peak: far worse.)  Integration is by the trapezoid
    rule.

    Parameters
    ----------
    b0 : (C,) array, optional
        Field along each axis at the first sample, T.

    Returns
    -------
    flux : (N, C) array, T
    var : (N, C) array, T^2
        Variance of the integrated white noise (a random walk from the start)
        plus that of the offset estimate's error integrated to a ramp.
    """
    bad = np.isfinite(shot.voltage) & ~ch.usable(shot.voltage) & ~ch.whole_channel()[None]
    v = bridge_nans(np.where(bad, np.nan, shot.voltage), shot.time, shot.source) - ch.offset
    dt = np.diff(shot.time)
    inc = 0.5 * (v[1:] + v[:-1]) * dt[:, None]
    flux = np.vstack([np.zeros((1, v.shape[1])), np.cumsum(inc, axis=0)]) / (-shot.coils.sensitivity)
    if b0 is not None:
        flux = flux + np.asarray(b0, float)[None]
    steps = np.maximum(np.concatenate([[0.0], np.cumsum(dt ** 2)]), np.median(dt) ** 2)
    # the offset estimate's own error integrates to a ramp
    elapsed2 = (shot.time - shot.time[0]) ** 2
    var = (steps[:, None] * ch.noise[None] ** 2
           + elapsed2[:, None] * (ch.noise[None] ** 2 / max(ch.n_pretrigger, ch.offset_samples, 1)
                                  if ch.offset_std is None else ch.offset_std[None] ** 2)
           ) / shot.coils.sensitivity[None] ** 2
    return flux, var
