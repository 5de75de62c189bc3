"""Products for people: text summaries of shots and tracks."""

from __future__ import annotations

import numpy as np

from .data import ANGLE_NAMES, Shot, Track
from .preprocess import analyse_channels


def describe_shot(shot: Shot) -> str:
    """A readable summary of a shot: samples, rate, coils, peak voltages,
    pre-trigger noise, target planes and whether truth is present."""
    import warnings

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        ch = analyse_channels(shot)
    v = shot.voltage
    n, c = v.shape
    peak = np.nanmax(np.abs(v - ch.offset), axis=0)
    missing = (~np.isfinite(v)).sum(axis=0)
    lines = [f"shot {shot.source}",
             f"  samples      {n} over {(shot.time[-1] - shot.time[0]) * 1e3:.3f} ms "
             f"at {shot.sample_rate / 1e3:.4g} kHz",
             f"  coils        {c} on {len(np.unique(shot.coils.sensor))} sensors",
             f"  pre-trigger  {ch.n_pretrigger} samples (signal rises at sample {ch.trigger})",
             f"  peak |V|     {np.nanmax(peak) * 1e3:.4g} mV (channel {shot.coils.name[int(np.nanargmax(peak))]}),"
             f" smallest channel peak {np.nanmin(peak) * 1e3:.4g} mV",
             f"  noise        {np.nanmedian(ch.noise_pretrigger) * 1e6:.4g} uV median per channel from the "
             f"pre-trigger samples (range {np.nanmin(ch.noise_pretrigger) * 1e6:.3g}-"
             f"{np.nanmax(ch.noise_pretrigger) * 1e6:.3g} uV)"
             + ("" if shot.noise_std is None else
                f"; /noise_std says {np.median(shot.noise_std) * 1e6:.4g} uV"),
             f"  missing      {int(missing.sum())} NaN samples in {int((missing > 0).sum())} channels",
             "  target       " + (f"entry_x {shot.entry_x:g} m, exit_x {shot.exit_x:g} m"
                                  if shot.entry_x is not None else "none"),
             f"  nose_sign    {shot.nose_sign:+g}",
             f"  truth        {'present' if shot.truth is not None else 'absent'}"]
    for w in caught:
        lines.append(f"  warning      {w.message}")
    lines += channel_health(shot, ch)
    return "\n".join(lines)


def _longest_run(bad: np.ndarray) -> np.ndarray:
    """(C,) longest run of True down each column."""
    run = np.zeros(bad.shape[1], int)
    best = np.zeros(bad.shape[1], int)
    for row in bad:
        run = np.where(row, run + 1, 0)
        best = np.maximum(best, run)
    return best


def channel_health(shot: Shot, ch) -> list[str]:
    """The per-channel health table: offset and noise from the pre-trigger,
    peak, clipped samples, spikes, missing samples (longest run) and flags:
    ``DEAD`` (flat), ``FLIPPED`` (sign against the array-wide fit),
    ``OFFSET`` (DC offset above three noise deviations; removed)."""
    v = shot.voltage
    peak = np.nanmax(np.abs(v - ch.offset), axis=0)
    nan = ~np.isfinite(v)
    nan_run = _longest_run(nan)
    rows = ["  channel health (offsets are removed; flagged samples and channels are masked)",
            f"    {'coil':<8}{'offset uV':>11}{'noise uV':>10}{'peak mV':>10}{'clipped':>9}{'spikes':>8}"
            f"{'NaN (run)':>12}  flags"]
    for c, name in enumerate(shot.coils.name):
        flags = [f for f, on in (("DEAD", ch.dead[c]), ("FLIPPED", ch.flipped[c]),
                                 ("OFFSET", abs(ch.offset[c]) > 3 * ch.noise_pretrigger[c] and ch.n_pretrigger),
                                 ("CLIPPED", ch.saturated[:, c].any()),
                                 ("SPIKES", ch.spikes[:, c].any()), ("GAPS", nan[:, c].any())) if on]
        rows.append(f"    {name:<8}{ch.offset[c] * 1e6:>11.3g}{ch.noise_pretrigger[c] * 1e6:>10.3g}"
                    f"{peak[c] * 1e3:>10.4g}{int(ch.saturated[:, c].sum()):>9}{int(ch.spikes[:, c].sum()):>8}"
                    f"{f'{int(nan[:, c].sum())} ({int(nan_run[c])})':>12}  {' '.join(flags)}")
    return rows


def describe_track(track: Track) -> str:
    """A readable summary of a track: method, valid span, and events."""
    ok = track.valid
    lines = [f"track of {track.shot} by {track.method}",
             f"  samples      {ok.size}, {int(ok.sum())} valid"]
    if ok.any():
        t = track.time[ok]
        lines.append(f"  valid span   {t[0] * 1e3:.3f} to {t[-1] * 1e3:.3f} ms")
        pstd = np.sqrt(np.einsum("nii->ni", track.covariance[ok][:, :3, :3])) * 1e3
        lines.append(f"  position std median {np.median(pstd):.3g} mm")
    for k, v in track.info.items():
        if np.ndim(v) == 0:
            lines.append(f"  {k:<12} {v}")
    for ev, a in track.events.items():
        lines.append(f"  {ev} at t = {a['time'] * 1e3:.4f} ms")
        for nm in ANGLE_NAMES:
            lines.append(f"    {nm:<16} {a[nm]:8.3f} +- {1.96 * a[nm + '_std']:.3f} deg (95 %)")
    return "\n".join(lines)
