"""Channel preparation shared by every estimator: pre-trigger window, DC
offsets, noise levels, and the integrated field of each coil."""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np

from .data import Shot

MIN_PRETRIGGER = 16
"""Fewest pre-trigger samples from which offsets and noise are estimated."""

NOISE_FLOOR = 1e-9
"""Noise level assumed for noise-free records, relative to the largest voltage."""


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
    """

    n_pretrigger: int
    offset: np.ndarray
    noise: np.ndarray
    noise_pretrigger: np.ndarray
    trigger: int
    dead: np.ndarray = None  # type: ignore[assignment]

    def usable(self, voltage: np.ndarray) -> np.ndarray:
        """(N, C) bool: samples present on channels that are not dead."""
        return np.isfinite(voltage) & ~self.dead[None]


def _robust_std(x: np.ndarray, axis: int = 0) -> np.ndarray:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        med = np.nanmedian(x, axis=axis, keepdims=True)
        return 1.4826 * np.nanmedian(np.abs(x - med), axis=axis)


def _diff_noise(x: np.ndarray, floor: float) -> np.ndarray:
    """White-noise std per channel from first differences, floored."""
    nz = _robust_std(np.diff(x, axis=0)) / np.sqrt(2.0)
    return np.where(np.isfinite(nz) & (nz > floor), nz, floor)


def _dead(v: np.ndarray) -> np.ndarray:
    """Channels whose record never changes while some other channel does."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        change = np.nanmax(np.abs(np.diff(v, axis=0)), axis=0)
    change = np.nan_to_num(change)
    return change <= 1e-12 * max(float(change.max()), 1e-300)


def analyse_channels(shot: Shot, threshold: float = 8.0) -> Channels:
    """Pre-trigger window, offsets, noise and dead channels (see below)."""
    ch = _analyse(shot, threshold)
    ch.dead = _dead(shot.voltage)
    if ch.dead.any():
        names = ", ".join(shot.coils.name[c] for c in np.flatnonzero(ch.dead))
        warnings.warn(f"{shot.source}: flat (dead) channels left out: {names}", MagfilterWarning, stacklevel=2)
    return ch


def _analyse(shot: Shot, threshold: float) -> Channels:
    """Find the pre-trigger window and estimate offsets and noise from it.

    The noise comes from first differences (``std(diff) / sqrt 2``, robust),
    which the slow rise of the signal hardly touches.  The trigger is the
    first sample where any channel departs from its offset by ``threshold``
    noise deviations for two samples running.  The pre-trigger window is the
    first third of the samples before the trigger (the signal rises as
    ``r^-4``: there it is ~1/80 of the trigger level), and each offset is the
    mean of its samples within four noise deviations of their median.  With
    fewer than :data:`MIN_PRETRIGGER` samples a warning is given and the
    offsets are zero.  A noise-free (simulated) record is recognised by its
    vanishing second differences: no offsets, noise at :data:`NOISE_FLOOR`.
    """
    v = shot.voltage
    n, c = v.shape
    vmax = float(np.nanmax(np.abs(v))) if np.isfinite(v).any() else 1.0
    floor = NOISE_FLOOR * vmax or 1e-30
    head = v[: max(MIN_PRETRIGGER, n // 20)]
    given = None if shot.noise_std is None else np.maximum(np.asarray(shot.noise_std, float), floor)
    curv = np.nan_to_num(_robust_std(np.diff(head, 2, axis=0)))
    if given is None and np.all(curv <= 1e-6 * vmax):
        quiet = np.full(c, floor)
        return Channels(head.shape[0], np.zeros(c), quiet, quiet, 0)
    noise_head = _diff_noise(head, floor)
    scale = noise_head if given is None else given
    offset0 = np.nan_to_num(np.nanmedian(head, axis=0))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        dev = np.nanmax(np.abs(v - offset0) / scale, axis=1)
    hot = np.nan_to_num(dev, nan=0.0) > threshold
    both = hot[:-1] & hot[1:]
    trigger = int(np.argmax(both)) if both.any() else n
    n_pre = int(trigger // 3)
    if n_pre < MIN_PRETRIGGER:
        warnings.warn(f"{shot.source}: only {n_pre} pre-trigger samples (need {MIN_PRETRIGGER}): "
                      "DC offsets are taken as zero", MagfilterWarning, stacklevel=2)
        return Channels(0, np.zeros(c), scale, noise_head, trigger)
    pre = v[:n_pre]
    noise_pre = _diff_noise(pre, floor)
    med = np.nanmedian(pre, axis=0)
    clip = np.abs(pre - med) <= 4.0 * noise_pre
    with np.errstate(invalid="ignore", divide="ignore"):
        offset = np.nansum(np.where(clip, pre, 0.0), axis=0) / clip.sum(axis=0)
    offset = np.where(np.isfinite(offset), offset, 0.0)
    return Channels(n_pre, offset, noise_pre if given is None else given, noise_pre, trigger)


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
    v = bridge_nans(shot.voltage, shot.time, shot.source) - ch.offset
    dt = np.diff(shot.time)
    inc = 0.5 * (v[1:] + v[:-1]) * dt[:, None]
    flux = np.vstack([np.zeros((1, v.shape[1])), np.cumsum(inc, axis=0)]) / (-shot.coils.sensitivity)
    if b0 is not None:
        flux = flux + np.asarray(b0, float)[None]
    steps = np.maximum(np.concatenate([[0.0], np.cumsum(dt ** 2)]), np.median(dt) ** 2)
    # the offset estimate's own error integrates to a ramp
    elapsed2 = (shot.time - shot.time[0]) ** 2 / max(ch.n_pretrigger, 1)
    var = (steps + elapsed2)[:, None] * (ch.noise / shot.coils.sensitivity)[None] ** 2
    return flux, var
