"""Tracks out to the tools analysts use: CSV, CF netCDF (through xarray),
and plain-JSON summaries for scripts (``magfilter info --json``).

The netCDF file follows the CF conventions (1.8) for one trajectory
(``featureType = "trajectory"``, a ``trajectory`` variable with
``cf_role = "trajectory_id"``, every variable along the ``obs`` dimension)
with units on every variable.  CF standard names are given where one
exists (``time``); the state has none (positions in the array frame,
dipole moments), so those carry a ``long_name``.  The record has no absolute
clock, so ``time`` is in seconds from the record's own zero (its trigger),
not from an epoch.
"""

from __future__ import annotations

import contextlib
from pathlib import Path

import numpy as np

from .data import ANGLE_NAMES, STATE_NAMES, STATE_UNITS, Shot, Track, track_to_xarray


def write_netcdf(track: Track, path: str | Path) -> None:
    """The track as a CF netCDF-4 file (h5netcdf engine, else netCDF4)."""
    ds = track_to_xarray(track)
    try:
        import h5netcdf  # noqa: F401
        engine = "h5netcdf"
    except ImportError:
        engine = "netcdf4"
    from .io import atomic_file

    with atomic_file(path, contextlib.nullcontext) as tmp:     # the temporary's name; renamed once complete
        ds.to_netcdf(tmp, engine=engine)


def write_csv(track: Track, path: str | Path) -> None:
    """One row per sample: time, valid, the state, its standard deviations,
    the angles and theirs; units in the header (``px [m]``)."""
    from .io import atomic_text

    std = np.sqrt(np.clip(np.einsum("nii->ni", track.covariance), 0.0, None))
    cols = [("time", "s", track.time), ("valid", "1", track.valid.astype(int))]
    cols += [(nm, u, track.state[:, j]) for j, (nm, u) in enumerate(zip(STATE_NAMES, STATE_UNITS))]
    cols += [(nm + "_std", u, std[:, j]) for j, (nm, u) in enumerate(zip(STATE_NAMES, STATE_UNITS))]
    for nm in ANGLE_NAMES:
        if nm in track.angles:
            cols += [(nm, "deg", track.angles[nm]), (nm + "_std", "deg", track.angles_std[nm])]
    with atomic_text(path) as fh:
        fh.write(",".join(f"{nm} [{u}]" for nm, u, _ in cols) + "\n")
        for i in range(track.time.shape[0]):
            fh.write(",".join("" if not np.isfinite(c[i]) else repr(float(c[i])) if nm != "valid" else str(int(c[i]))
                              for nm, _, c in cols) + "\n")


def _plain(v):
    if isinstance(v, bytes):
        return v.decode(errors="replace")
    if isinstance(v, (np.integer, np.bool_)):
        return v.item()
    if isinstance(v, (float, np.floating)):
        f = float(v)
        return f if np.isfinite(f) else None
    if isinstance(v, np.ndarray):
        return [_plain(x) for x in v.tolist()]
    if isinstance(v, (list, tuple)):
        return [_plain(x) for x in v]
    return v


def shot_summary(shot: Shot, path: str) -> dict:
    """Plain-JSON facts of a shot file, with the channel analysis the
    estimators use (per channel: offset, noise, peak, masked samples, flags)."""
    import warnings

    from .health import channels_of

    v = shot.voltage
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        ch = channels_of(shot)
    peak = np.nanmax(np.abs(v - ch.offset), axis=0)
    health = [{"name": nm, "offset_v": float(ch.offset[c]), "noise_v": float(ch.noise[c]),
               "noise_pretrigger_v": _plain(ch.noise_pretrigger[c]), "peak_v": _plain(peak[c]),
               "clipped_samples": int(ch.saturated[:, c].sum()), "spike_samples": int(ch.spikes[:, c].sum()),
               "missing_samples": int((~np.isfinite(v[:, c])).sum()),
               "dead": bool(ch.dead[c]), "flipped": bool(ch.flipped[c])} for c, nm in enumerate(shot.coils.name)]
    return {"file": str(path), "kind": "shot", "samples": int(shot.n_samples), "channels": int(v.shape[1]),
            "sample_rate_hz": float(shot.sample_rate), "t_start_s": float(shot.time[0]),
            "t_end_s": float(shot.time[-1]), "coils": list(shot.coils.name),
            "missing_samples": int((~np.isfinite(v)).sum()), "nose_sign": float(shot.nose_sign),
            "entry_x": shot.entry_x, "exit_x": shot.exit_x, "truth": shot.truth is not None,
            "attrs": {k: _plain(a) for k, a in shot.attrs.items()},
            "pretrigger_samples": int(ch.n_pretrigger), "trigger_sample": int(ch.trigger),
            "channel_health": health, "warnings": [str(w.message) for w in caught]}


def track_summary(track: Track, path: str) -> dict:
    """Plain-JSON facts of a track file, every ``info`` attr (``auto_*`` included) and the events."""
    ok = track.valid
    out = {"file": str(path), "kind": "track", "method": track.method, "shot": track.shot,
           "samples": int(ok.size), "valid": int(ok.sum()),
           "valid_from_s": float(track.time[ok][0]) if ok.any() else None,
           "valid_to_s": float(track.time[ok][-1]) if ok.any() else None,
           "attrs": {k: _plain(a) for k, a in track.info.items()},
           "events": {ev: {k: _plain(x) for k, x in a.items()} for ev, a in track.events.items()}}
    return out
