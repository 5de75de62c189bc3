"""Plausibility checks: results that run to the end but are probably wrong.

Each check compares something the file says (its noise level, its channel
gains, its units, its nose sign) with what the data and the track say, and
returns a warning that names the likely cause and, where it is certain, the
fix.  :func:`annotate` runs them all on a finished track (it is called once,
from :func:`magfilter.estimators.run_method`), warns, and records each
warning in the track's attributes as ``warning_<check>`` (and the list of
checks run as ``auto_plausibility``), so that ``magfilter info`` and the
report show them.  :func:`undetermined_cause` says why no sample of a shot
gives a position fit.
"""

from __future__ import annotations

import warnings

import numpy as np

from .config import Config, SeedConfig, as_config
from .data import Shot, Track

CHECKS = ("time_unit", "noise", "drift", "residuals", "gain", "moment", "speed", "nose_sign", "valid")
"""The checks :func:`annotate` runs, in order (the ``warning_<name>`` attrs)."""

RATE_RANGE = (1e3, 1e9)
"""Plausible sampling rates of a coil record, Hz."""
MOMENT_RANGE = (1e-4, 1e3)
"""Plausible dipole moments of a magnetised projectile, A m^2."""
SPEED_RANGE = (1.0, 1e4)
"""Plausible projectile speeds, m/s."""
GAIN_FACTOR = 3.0
"""A channel reading more than this factor above or below the array fit is flagged."""
NOISE_FACTOR = 3.0
"""A stated noise level this factor below the record's own is flagged."""
VOLTAGE_FIT_METHODS = ("ukf", "rts", "graph", "fixedlag")
"""Methods whose state is fitted to the voltages themselves (the baselines fit
the integrated field; their velocities and dipole rates are local
derivatives, so their predicted voltages are no test of the noise level)."""
AOA_STD = 5.0
"""deg: the angle of attack is judged only where its standard deviation is below this."""
NEAR_FACTOR = 100.0
"""A sensor peaking this factor above the others' median sits on the shot line."""
DRIFT_FACTOR = 3.0
"""Quiet samples spread this factor above their white noise: a drift or hum."""


def _units_hint(factor: float) -> str:
    """``"about 1e3 (mV read as V?)"`` for a factor near a power of ten."""
    known = {3: "mV read as V", 6: "uV read as V", -3: "kV read as V, or a gain 1000x too large"}
    p = int(np.round(np.log10(factor))) if factor > 0 and np.isfinite(factor) else 0
    return f"about 1e{p}" + (f" ({known[p]}?)" if p in known else "")


def time_unit_warning(time: np.ndarray) -> str | None:
    """A warning when the sampling rate says the time is not in seconds."""
    t = np.asarray(time, float)
    if t.size < 2:
        return None
    dt = np.median(np.diff(t))
    if not (np.isfinite(dt) and dt > 0):
        return None
    rate = 1.0 / dt
    if RATE_RANGE[0] <= rate <= RATE_RANGE[1]:
        return None
    if rate < RATE_RANGE[0]:
        unit = next((u for u, f in (("ms", 1e-3), ("us", 1e-6), ("ns", 1e-9)) if rate / f >= RATE_RANGE[0]), "ns")
        return (f"time: sampling rate {rate:.3g} Hz is implausibly low for a coil record (expected "
                f"{RATE_RANGE[0]:g} Hz to {RATE_RANGE[1]:g} Hz): the time is probably in {unit}, or sample "
                "numbers, read as seconds (on import give --time-units)")
    return (f"time: sampling rate {rate:.3g} Hz is implausibly high: the time is probably in seconds read "
            "as a smaller unit (check --time-units)")


def noise_warning(shot: Shot, ch) -> str | None:
    """The file's ``noise_std`` against the record's own noise (robust first
    differences over the whole record, and the pre-trigger estimate)."""
    if shot.noise_std is None:
        return None
    stated = np.asarray(shot.noise_std, float)
    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        d = np.diff(shot.voltage, axis=0)
        own = 1.4826 * np.nanmedian(np.abs(d - np.nanmedian(d, axis=0)), axis=0) / np.sqrt(2.0)
        if ch is not None and ch.n_pretrigger:
            own = np.fmin(own, np.asarray(ch.noise_pretrigger, float))
        ratio = own / stated
    low = np.isfinite(own) & (own > 0) & ((stated == 0) | (ratio > NOISE_FACTOR))
    if not low.any():
        return None
    names = [shot.coils.name[c] for c in np.flatnonzero(low)]
    zero = bool(np.all(stated[low] == 0))
    what = "is 0" if zero else f"is {np.nanmedian(ratio[low]):.3g}x smaller than the record's own noise"
    return (f"noise_std {what} on {len(names)} channel(s) ({', '.join(names[:6])}{'...' if len(names) > 6 else ''}; "
            f"the record says {np.nanmedian(own[low]) * 1e6:.3g} uV): the bands are too narrow; fix /noise_std "
            "or remove it (the noise is then measured from the pre-trigger samples)")


def noise_gain_ratio(shot: Shot, ch) -> np.ndarray:
    """(C,) each channel's pre-trigger noise against the array's median,
    both as recorded and divided by its stated gain (noise added after the
    amplifier, or before it), whichever is closer to 1: about 1 for like
    coils; far from 1 both ways, the gain is not what the layout says (NaN
    where unknown)."""
    c = len(shot.coils)
    if ch is None or not ch.n_pretrigger:
        return np.full(c, np.nan)
    out = []
    with np.errstate(all="ignore"):
        for per in (np.asarray(ch.noise_pretrigger, float),
                    np.asarray(ch.noise_pretrigger, float) / np.abs(shot.coils.gain)):
            dead = np.zeros(c, bool) if ch.dead is None else np.asarray(ch.dead, bool)
            per = np.where(np.isfinite(per) & (per > 0) & ~dead, per, np.nan)
            if np.isfinite(per).sum() < 3:
                return np.full(c, np.nan)
            out.append(per / np.nanmedian(per))
        a, b = out
        return np.where(np.abs(np.log(a)) < np.abs(np.log(b)), a, b)


def gain_noise_warning(shot: Shot, ch) -> str | None:
    """Channels whose noise, for their stated gain, is :data:`GAIN_FACTOR`
    or more away from the array's median: a gain or range slip."""
    r = noise_gain_ratio(shot, ch)
    off = np.isfinite(r) & ((r > GAIN_FACTOR) | (r < 1 / GAIN_FACTOR))
    if not off.any():
        return None
    items = [f"{shot.coils.name[c]} x{r[c]:.3g}" for c in np.flatnonzero(off)]
    return ("channel noise for its stated gain, against the array's median: " + ", ".join(items)
            + ": that channel's gain or input range is probably not what the layout says")


def drift_ratio(shot: Shot, ch, tail: bool = False) -> tuple[float, float]:
    """How far the quiet parts of the record (the pre-trigger samples and,
    with ``tail``, the last tenth, where a far projectile may still be seen)
    spread beyond white noise: the median over channels of ``std /
    first-difference noise`` (about 1 for white noise), and the spread in
    volts; the larger of the windows.  A spread below a thousandth of the
    median channel peak does not count (a noise-free record's rounding)."""
    n = shot.n_samples
    k = max(16, n // 10)
    windows = ([shot.voltage[-k:]] if tail else []) + (
        [shot.voltage[:ch.n_pretrigger]] if ch is not None and ch.n_pretrigger >= 16 else [])
    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        floor = 1e-3 * float(np.nanmedian(np.nanmax(np.abs(shot.voltage - np.nanmedian(shot.voltage, axis=0)),
                                                    axis=0)))
    skip = ch.whole_channel() if ch is not None else np.zeros(len(shot.coils), bool)
    best = (np.nan, np.nan)
    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        for w in windows:
            if w.shape[0] < 16 or n < 4 * k:
                continue
            d = np.diff(w, axis=0)
            white = 1.4826 * np.nanmedian(np.abs(d - np.nanmedian(d, axis=0)), axis=0) / np.sqrt(2.0)
            spread = np.nanstd(w, axis=0)
            r = spread / white
            ok = np.isfinite(r) & ~skip
            if (ok.sum() >= 3 and np.median(spread[ok]) > floor
                    and not np.median(r[ok]) <= (best[0] if np.isfinite(best[0]) else 0)):
                best = (float(np.median(r[ok])), float(np.median(spread[ok])))
    return best


def drift_warning(shot: Shot, ch, factor: float | None = None, tail: bool = False) -> str | None:
    """The quiet parts of the record against white noise (:func:`drift_ratio`):
    a spread ``factor`` (default :data:`DRIFT_FACTOR`) above it is a slow
    drift or hum (mains pick-up), which the estimators' constant offsets do
    not remove and the integrated field accumulates."""
    ratio, spread = drift_ratio(shot, ch, tail)
    if not ratio > (DRIFT_FACTOR if factor is None else factor):
        return None
    return (f"drift: the quiet samples ({'before the trigger, at the end' if tail else 'before the trigger'}) vary by {spread * 1e6:.3g} uV rms, "
            f"{ratio:.3g}x their white noise: a slow drift or hum (mains pick-up?) that constant offsets do "
            "not remove; high-pass filter the record (or fix the grounding) before tracking")


def gain_suspects(shot: Shot, ch) -> tuple[np.ndarray, str | None]:
    """(C,) channels to leave out for a gain or range slip (their noise is
    :data:`GAIN_FACTOR` or more from the array's both as recorded and for
    the stated gain, :func:`noise_gain_ratio`), and the warning naming them."""
    r = noise_gain_ratio(shot, ch)
    off = np.isfinite(r) & ((r > GAIN_FACTOR) | (r < 1 / GAIN_FACTOR))
    if not off.any():
        return off, None
    items = [f"{shot.coils.name[c]} x{r[c]:.3g}" for c in np.flatnonzero(off)]
    return off, ("channels whose noise, for their stated gain, is far from the array's (a gain or input-range "
                 "slip: fix the layout's gain for them) left out: " + ", ".join(items))


def shot_warnings(shot: Shot, ch) -> list[str]:
    """The checks a shot alone allows (for ``magfilter info``): its time
    unit, its stated noise level and each channel's noise for its gain."""
    return [w for w in (time_unit_warning(shot.time), noise_warning(shot, ch), drift_warning(shot, ch),
                        gain_noise_warning(shot, ch)) if w]


def _judged(track: Track, shot: Shot, ch) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None:
    """Measured (offset removed) and predicted voltages on the valid samples,
    the noise per channel and the channels to judge."""
    from .physics import coil_voltages

    ok = track.valid & np.all(np.isfinite(track.state), axis=1)
    if ok.sum() < 3:
        return None
    c = shot.coils
    pred = coil_voltages(np.ascontiguousarray(track.state[ok]), c.position, c.axis, c.sensitivity)
    meas = shot.voltage[ok] - (0.0 if ch is None else ch.offset)
    use = np.isfinite(meas) & np.isfinite(pred)
    if ch is not None:
        use &= ch.usable(shot.voltage)[ok]
    noise = np.asarray(ch.noise if ch is not None else np.nanstd(meas, axis=0), float)
    return meas, pred, noise, use


def gain_warning(shot: Shot, track: Track, ch, masked: set[str]) -> str | None:
    """Each channel's voltage regressed on the track's prediction: a slope far
    from the array's median (a factor :data:`GAIN_FACTOR`, significantly) is
    a gain or unit slip on that channel, like a flipped one."""
    got = _judged(track, shot, ch)
    if got is None:
        return None
    meas, pred, noise, use = got
    p = np.where(use, pred, 0.0)
    m = np.where(use, meas, 0.0)
    den = np.sum(p * p, axis=0)
    with np.errstate(all="ignore"):
        slope = np.sum(p * m, axis=0) / den
        sig = noise / np.sqrt(den)        # the slope's standard deviation
    names = shot.coils.name
    keep = np.isfinite(slope) & np.array([n not in masked for n in names])
    good = keep & (np.sqrt(den) > 5 * noise)       # channels that set the array's reference
    judge = keep                                    # a loud channel's noise is loud too: its slope is
    #                                                 judged by its significance alone
    if good.sum() < 3:
        return None
    ref = float(np.median(slope[good]))
    if not ref > 0:
        return None
    rel = slope / ref
    off = judge & ((rel > GAIN_FACTOR) | (np.abs(rel) < 1 / GAIN_FACTOR)) & (np.abs(slope - ref) > 5 * sig)
    off |= judge & (rel < -1 / GAIN_FACTOR) & (np.abs(slope - ref) > 5 * sig)
    if not off.any():
        return None
    items = [f"{names[c]} x{rel[c]:.3g}" for c in np.flatnonzero(off)]
    return ("channel gain against the array fit: " + ", ".join(items) + ": a gain, range or unit slip on "
            "that channel (an amplifier setting, mV vs V); set its gain in the layout to the factor shown, "
            "or leave the channel out")


def residual_warning(shot: Shot, track: Track, ch) -> str | None:
    """The track's voltage residuals against the noise level it assumed."""
    got = _judged(track, shot, ch)
    if got is None:
        return None
    meas, pred, noise, use = got
    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        r = np.where(use, (meas - pred) / noise, np.nan)
        rms = np.sqrt(np.nanmean(r ** 2, axis=0))
    rms = rms[np.isfinite(rms)]
    if rms.size < 3:
        return None
    med = float(np.median(rms))
    if med <= 10.0:
        return None
    src = "the file's /noise_std" if shot.noise_std is not None else "the pre-trigger estimate"
    return (f"residuals: the voltage residuals are {med:.3g}x the noise level the track assumed ({src}): "
            "the noise level is too small, or the model does not fit (wrong layout, units or magnet model); "
            "the bands are too narrow")


def _determined(track: Track, limit: float = 0.01) -> np.ndarray:
    """Valid samples whose position is known to ``limit`` metres (all valid
    ones when fewer than three are)."""
    with np.errstate(invalid="ignore"):
        pstd = np.sqrt(np.max(np.einsum("nii->ni", track.covariance[:, :3, :3]), axis=1))
    ok = track.valid & (pstd < limit)
    return ok if ok.sum() >= 3 else track.valid


def _outside(track: Track, cols: slice, bounds: tuple[float, float]) -> float | None:
    """The median norm of state columns ``cols`` over the determined samples,
    when it is outside ``bounds`` (else None)."""
    ok = _determined(track)
    if not ok.any():
        return None
    val = float(np.median(np.linalg.norm(track.state[ok, cols], axis=1)))
    return None if (bounds[0] <= val <= bounds[1] or not np.isfinite(val)) else val


def moment_warning(track: Track) -> str | None:
    """The fitted dipole moment against the physical range of a magnet."""
    mag = _outside(track, slice(6, 9), MOMENT_RANGE)
    if mag is None:
        return None
    lo, hi = MOMENT_RANGE
    return (f"moment: the fitted dipole moment is {mag:.3g} A m^2, outside the physical range {lo:g} to {hi:g} "
            f"A m^2, {_units_hint(mag / 1.0)}: the voltages are probably not in volts (give --units or the "
            "layout's [record] units on import), or the coils' gains, turns or areas are off")


def speed_warning(track: Track) -> str | None:
    """The fitted speed against the physical range of a projectile.

    The unit is judged where the projectile moves, since one that comes to
    rest inside a target is a legitimate record: the time is too small a
    unit when even the largest speed of the determined samples is below
    :data:`SPEED_RANGE`, too large a unit when the median speed of the
    determined samples moving at the range's lower end or faster is above it.
    """
    ok = _determined(track)
    speed = np.linalg.norm(track.state[ok, 3:6], axis=1)
    speed = speed[np.isfinite(speed)]
    if speed.size == 0:
        return None
    lo, hi = SPEED_RANGE
    moving = speed[speed >= lo]
    if speed.max() < lo:
        v = float(speed.max())
    elif float(np.median(moving)) > hi:
        v = float(np.median(moving))
    else:
        return None
    cause = ("the time is probably in a smaller unit read as seconds (ms, us: give --time-units)" if v < lo
             else "the time is probably in seconds read as a smaller unit, or the coil positions are not in metres")
    return f"speed: the fitted speed is {v:.3g} m/s, outside {lo:g} to {hi:g} m/s: {cause}"


def nose_warning(shot: Shot, track: Track) -> str | None:
    """``nose_sign`` against the angle of attack: a projectile flying tail
    first (median angle of attack above 120 deg where it is determined to
    :data:`AOA_STD`) means the magnet is the other way round."""
    aoa = np.asarray(track.angles.get("angle_of_attack", []), float)
    std = np.asarray(track.angles_std.get("angle_of_attack", []), float)
    if aoa.shape != track.valid.shape or std.shape != aoa.shape:
        return None
    ok = track.valid & np.isfinite(aoa) & (std < AOA_STD)   # only where the angle is determined
    if ok.sum() < 3:
        return None
    med = float(np.median(aoa[ok]))
    if med <= 120.0:
        return None
    ns = float(shot.nose_sign)
    return (f"nose_sign: the median angle of attack is {med:.0f} deg with nose_sign {ns:+g}: the magnet is "
            f"reversed; set nose_sign = {-ns:+g} (the shot's nose_sign attribute, import --nose-sign, or the "
            "scenario's nose_sign)")


def undetermined_cause(shot: Shot, ch, sc: SeedConfig, best_position: np.ndarray | None = None) -> str:
    """Why no sample gives a determined position fit, the first failing
    condition: too few channels, everything masked, too few usable at any
    sample, the signal never above the noise, a sensor on the line, or the
    projectile too far from the coils.

    Parameters
    ----------
    sc : dict
        The ``[seed]`` configuration table.
    best_position : (3,) array, optional
        The position of the best (though undetermined) fit.
    """
    from .estimators.fluxfit import determined_samples, flux_problem

    c = len(shot.coils)
    need = int(sc.min_channels)
    if c < need:
        return f"the layout has {c} channels, a position fit needs at least {need} (min_channels)"
    usable = ch.usable(shot.voltage)
    if not usable.any():
        return "every sample of every channel is missing or masked (NaN, dead, clipped or flipped channels)"
    most = int(usable.sum(axis=1).max())
    if most < need:
        out = [shot.coils.name[k] for k in np.flatnonzero(~usable.any(axis=0))]
        return (f"at most {most} channels are usable at any sample, fewer than min_channels = {need}"
                + (f" (left out: {', '.join(out[:8])})" if out else ""))
    sensors = shot.coils.sensor
    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        peak = np.nanmax(np.abs(shot.voltage - ch.offset), axis=0)   # spikes included: a pass next
        #                                                             to a coil is one
        ids = np.unique(sensors)
        per = np.array([np.nanmax(peak[sensors == s]) for s in ids])
    if ids.size >= 3 and np.isfinite(per).sum() >= 3:
        top = int(np.nanargmax(per))
        rest = float(np.nanmedian(np.delete(per, top)))
        if rest > 0 and per[top] > NEAR_FACTOR * rest:
            names = [shot.coils.name[i] for i in np.flatnonzero(sensors == ids[top])]
            return (f"sensor {'/'.join(names)} peaks at {per[top] / rest:.3g}x the other sensors' median: the "
                    "projectile passes right next to it, its field swamps the others' (and a noise level set "
                    "from the largest peak drowns them): leave that sensor out")
    pb = flux_problem(shot, ch)
    ok, snr = determined_samples(pb, sc)
    peak = float(np.nanmax(snr)) if np.isfinite(snr).any() else 0.0
    if peak <= sc.snr:
        return (f"the signal never rises above {sc.snr:g} times the noise (peak {peak:.3g}): the noise level "
                f"({np.median(ch.noise) * 1e6:.3g} uV median) is too high for the signal, or the projectile "
                "never comes close to the coils")
    if best_position is not None and np.all(np.isfinite(best_position)):
        d = np.linalg.norm(shot.coils.position - best_position, axis=1)
        k = int(np.argmin(d))
        if d[k] < 0.02:
            return (f"the fitted line passes {d[k] * 1e3:.3g} mm from sensor {shot.coils.name[k]}, whose field "
                    "then swamps the others' (a point dipole model fails there): leave that sensor out")
    drift = drift_warning(shot, ch, factor=1.5, tail=True)     # failing already: a weaker sign will do
    if drift:
        return drift.replace("drift: ", "", 1)
    return "the projectile never comes close enough to the coils for a determined fit"


FILTER_METHODS = ("ukf", "rts", "fixedlag", "graph")
"""Methods whose measurement variance has the ``[model] model_error`` floor
and whose motion model has the process noise q."""


def _decisions(track: Track, cfg: Config | dict | None) -> dict[str, str]:
    """The model-error floor and the process noise a track used, as
    ``auto_model_error`` and ``auto_q`` (issue 11's "say what was decided"),
    where the estimator did not record them itself."""
    cfg = as_config(cfg)
    out: dict[str, str] = {}
    if "auto_model_error" not in track.info:
        me = float(cfg.model.model_error)
        out["auto_model_error"] = (f"{me:g} of each channel's predicted voltage ([model] model_error)"
                                   if track.method in FILTER_METHODS else "none (not in this method's model)")
    if track.method in FILTER_METHODS and "auto_q" not in track.info:
        qa = track.info.get("q_accel", cfg.model.q_accel)
        qd = track.info.get("q_dipole", cfg.model.q_dipole)
        how = ("estimated from the shot ([model] estimate_noise)" if cfg.model.estimate_noise
               else "the configured value ([model] q_accel, q_dipole)")
        out["auto_q"] = f"q_accel {float(qa):.3g} m^2/s^3, q_dipole {float(qd):.3g} A^2 m^4/s^3: {how}"
    return out


def annotate(shot: Shot, track: Track, cfg: Config | dict | None = None) -> Track:
    """Run every check on a finished track: warn, and record each warning
    as ``track.info["warning_<check>"]`` and the checks run as
    ``auto_plausibility``; record the model-error floor and q used
    (:func:`_decisions`).  Returns the track."""
    from .preprocess import analyse_channels

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            ch = analyse_channels(shot)
        except (ValueError, FloatingPointError, np.linalg.LinAlgError):
            ch = None
    masked = set()
    for item in str(track.info.get("channels_masked", "")).split(","):
        name, _, why = item.partition(":")
        if why.startswith(("flipped", "dead")):
            masked.add(name)
    found = {
        "time_unit": time_unit_warning(shot.time),
        "noise": noise_warning(shot, ch),
        "drift": drift_warning(shot, ch),
        "moment": moment_warning(track),
        "speed": speed_warning(track),
        "nose_sign": None,
        "valid": None,
    }
    if found["time_unit"]:
        found["moment"] = None      # it follows from the time unit; its units hint would mislead
    if not (found["time_unit"] or found["moment"] or found["speed"]):
        # per-channel and angle judgements mean nothing under a record-wide units slip
        if track.method in VOLTAGE_FIT_METHODS:
            found["residuals"] = residual_warning(shot, track, ch)
        found["gain"] = gain_warning(shot, track, ch, masked)
    if not found.get("gain") and ch is not None:
        found["gain"] = gain_suspects(shot, ch)[1]     # the channels left out before the fit
        found["nose_sign"] = nose_warning(shot, track)
    if not track.valid.any():
        try:
            cause = undetermined_cause(shot, ch, as_config(cfg).seed) if ch is not None else None
        except (ValueError, KeyError, IndexError, FloatingPointError, np.linalg.LinAlgError):
            cause = None
        found["valid"] = "no sample of the track is valid" + (f": {cause}" if cause else "")
    track.info["auto_plausibility"] = ",".join(CHECKS)
    track.info.update(_decisions(track, cfg))
    from .preprocess import MagfilterWarning

    for name in CHECKS:
        text = found.get(name)
        if text:
            track.info[f"warning_{name}"] = text
            warnings.warn(f"{shot.source}: {text}", MagfilterWarning, stacklevel=2)
    return track
