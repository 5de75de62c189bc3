"""Scenarios: TOML descriptions of a shot, turned into an exact truth 12-state
and simulated coil voltages.

A scenario file::

    name = "sand_target"
    description = "..."
    layout = "ten"              # built-in name or a layout file (relative to this file)
    sample_rate = 100e3         # Hz
    duration = 0.02             # s, from t = 0
    noise = 0.001               # default noise level (fraction of max peak-to-peak)
    seed = 1
    nose_sign = 1
    [target]                    # optional: the sand bed between two planes
    entry_x = -0.45             # m
    exit_x = 0.45
    drag = 0.47                 # 1/m: ds/dt = -(c0 + drag s^2) between the planes
    c0 = 0.0                    # m/s^2, optional (Poncelet's constant term; may stop it inside)
    [trajectory]
    start = [-3.8, 0.0, 0.0]    # position at t = 0, m
    velocity = [760, 0, 0]      # m/s at t = 0; the straight line's direction
    [[trajectory.wiggle]]       # p += amplitude sin(2 pi frequency t + phase)
    amplitude = [0, 0.01, 0]    # m
    frequency = 150             # Hz
    phase = 0                   # deg
    [moment]
    magnitude = 2.0             # A m^2
    [[moment.tilt]]             # tilt of the nose from +x, deg: a sum of terms
    kind = "sine"               # constant | linear | sine | logistic | depth
    amplitude = 5
    frequency = 400
    [[moment.roll]]             # plane of the tilt, deg from +y toward +z
    kind = "constant"
    value = 90
    [record]                    # optional: where the record starts
    start_distance = 0.7        # m before the first coil plane at the record's first sample
    pretrigger = 0              # samples recorded before that point (along the same motion)
    [faults]                    # optional: a record that is not ideal
    offsets = 0.002             # per-coil DC offsets, std as a fraction of the max peak-to-peak
    gain_error = 0.0            # per-coil relative gain error, std
    dead = ["s2y"]              # coils that read a constant (their offset)
    spikes = 20                 # one-sample spikes on random coils and samples
    spike_height = 0.05         # their height, fraction of the max peak-to-peak (random sign)
    nan_gap = 20                # one run of this many missing samples on one coil, inside the array
    [magnet]                    # optional: a finite body instead of a point dipole
    length = 0.15               # m: a uniform, axially magnetised cylinder
    diameter = 0.05             # (written to the shot as magnet_length/diameter)
    [[magnet.segment]]          # or a non-uniform body: coaxial cylinders
    length = 0.05               # m
    diameter = 0.05             # m
    offset = 0.05               # m, centre ahead of the position along the nose
    strength = 0.6              # share of |m| (normalised to sum to 1)

Voltages come from the exact cylinder field of :mod:`magfilter.physics`
(with a ``[magnet]``) averaged over each coil's disc (when the layout gives a
coil ``radius``), or from the point dipole at the coil centres.

The nose axis is ``u = (cos tilt, sin tilt cos roll, sin tilt sin roll)`` and
``m = nose_sign * magnitude * u``.  Every term has an analytic time
derivative, so the truth dipole rate is exact.

Terms: ``constant`` (value), ``linear`` (rate deg/s, t0), ``sine`` (amplitude,
frequency, phase, growth 1/s: amplitude e^(growth t)), ``logistic`` (start,
end, t0, width: a smooth step), ``depth`` (value reached at the exit plane,
growing as the square of the penetration depth, held after exit).

``[record] start_distance`` moves the record's start, not the motion: the
record begins (after ``pretrigger`` earlier samples) when the projectile is
that far before the first coil plane, the truth is the same function of the
scenario's time, and the record's time axis starts at 0.  ``[faults]`` are
drawn from the shot's seed (a generator of their own, so a fault never
changes the noise) and recorded in the shot's attrs (``fault_*``).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .config import check_keys, read_toml, resolve, vector
from .data import CoilArray, MagfilterError, Shot
from .layouts import load_layout
from .physics import coil_voltages

_TERM_KEYS = {"kind": str, "value": float, "rate": float, "t0": float, "amplitude": float,
              "frequency": float, "phase": float, "growth": float, "start": float, "end": float,
              "width": float}
_TERM_KINDS = {"constant": ("value",), "linear": ("rate",), "sine": ("amplitude", "frequency"),
               "logistic": ("start", "end", "t0", "width"), "depth": ("value",)}


@dataclass(frozen=True)
class Scenario:
    """A parsed, validated scenario (see the module docstring)."""

    name: str
    source: str
    layout: str
    sample_rate: float
    duration: float
    noise: float
    seed: int
    nose_sign: float
    start: np.ndarray
    velocity: np.ndarray
    wiggles: tuple
    magnitude: float
    tilt: tuple
    roll: tuple
    entry_x: float | None = None
    exit_x: float | None = None
    drag: float = 0.0
    magnet: np.ndarray | None = None
    """Rows ``(length, diameter, offset, fraction)`` of coaxial cylinders, or None."""
    magnet_uniform: bool = False
    c0: float = 0.0
    start_distance: float | None = None
    pretrigger: int = 0
    offsets: float = 0.0
    gain_error: float = 0.0
    dead: tuple = ()
    spikes: int = 0
    spike_height: float = 0.05
    nan_gap: int = 0


_RECORD_KEYS = {"start_distance": float, "pretrigger": int}
_FAULT_KEYS = {"offsets": float, "gain_error": float, "dead": list, "spikes": int, "spike_height": float,
               "nan_gap": int}


def _record_options(d: dict, src: str) -> dict:
    """The ``[record]`` and ``[faults]`` tables, checked."""
    out: dict = {}
    rec, flt = d.get("record", {}), d.get("faults", {})
    check_keys(rec, _RECORD_KEYS, src, "record")
    check_keys(flt, _FAULT_KEYS, src, "faults")
    out.update(rec)
    out.update(flt)
    return check_record_options(out, src)


def check_record_options(opts: dict, src: str) -> dict:
    """Validate record/fault options (from a scenario's tables or the
    command line); returns them with ``dead`` as a tuple."""
    for key in ("pretrigger", "spikes", "nan_gap"):
        if key in opts and opts[key] < 0:
            raise MagfilterError(src, key, f"must not be negative, got {opts[key]}")
    for key in ("offsets", "gain_error", "spike_height"):
        if key in opts and not opts[key] >= 0:
            raise MagfilterError(src, key, f"must not be negative, got {opts[key]}")
    if "start_distance" in opts and not np.isfinite(opts["start_distance"]):
        raise MagfilterError(src, "start_distance", "must be a finite distance in metres")
    if "dead" in opts:
        if not all(isinstance(n, str) for n in opts["dead"]):
            raise MagfilterError(src, "dead", "must be a list of coil names")
        opts["dead"] = tuple(opts["dead"])
    return opts


def load_scenario(name_or_path: str | Path) -> Scenario:
    """Read and validate a scenario file (or a built-in scenario name)."""
    path = resolve(name_or_path, "scenarios")
    src = str(path)
    d = read_toml(path)
    check_keys(d, {"name": str, "description": str, "layout": str, "sample_rate": float,
                   "duration": float, "noise": float, "seed": int, "nose_sign": int,
                   "target": dict, "trajectory": dict, "moment": dict, "magnet": dict,
                   "record": dict, "faults": dict}, src, "",
               required=("sample_rate", "duration", "trajectory", "moment"))
    for key in ("sample_rate", "duration"):
        if not d[key] > 0:
            raise MagfilterError(src, key, f"must be positive, got {d[key]}")
    if d.get("noise", 0.0) < 0:
        raise MagfilterError(src, "noise", "must not be negative")
    if not 0 <= d.get("seed", 0) < 2 ** 63:
        raise MagfilterError(src, "seed", f"is {d['seed']}, allowed range [0, 2**63-1]")
    if d.get("nose_sign", 1) not in (1, -1):
        raise MagfilterError(src, "nose_sign", "must be +1 or -1")
    n = d["sample_rate"] * d["duration"]
    if n < 10 or n > 5e7:
        raise MagfilterError(src, "sample_rate", f"sample_rate * duration gives {n:.0f} samples "
                                                 "(10 to 5e7 allowed)")
    tr = d["trajectory"]
    check_keys(tr, {"start": list, "velocity": list, "wiggle": list}, src, "trajectory",
               required=("start", "velocity"))
    v0 = np.array(vector(tr["velocity"], src, "trajectory.velocity"))
    if not np.linalg.norm(v0) > 0:
        raise MagfilterError(src, "trajectory.velocity", "must be non-zero")
    wig = []
    for i, w in enumerate(tr.get("wiggle", [])):
        check_keys(w, {"amplitude": list, "frequency": float, "phase": float}, src,
                   f"trajectory.wiggle[{i}]", required=("amplitude", "frequency"))
        wig.append((np.array(vector(w["amplitude"], src, f"trajectory.wiggle[{i}].amplitude")),
                    float(w["frequency"]), np.radians(w.get("phase", 0.0))))
    mo = d["moment"]
    check_keys(mo, {"magnitude": float, "tilt": list, "roll": list}, src, "moment",
               required=("magnitude",))
    if not mo["magnitude"] > 0:
        raise MagfilterError(src, "moment.magnitude", "must be positive")

    def terms(key: str) -> tuple:
        out = []
        for i, t in enumerate(mo.get(key, [])):
            where = f"moment.{key}[{i}]"
            check_keys(t, _TERM_KEYS, src, where, required=("kind",))
            if t["kind"] not in _TERM_KINDS:
                raise MagfilterError(src, f"{where}.kind", f"unknown kind {t['kind']!r} "
                                                           f"(known: {', '.join(_TERM_KINDS)})")
            for req in _TERM_KINDS[t["kind"]]:
                if req not in t:
                    raise MagfilterError(src, f"{where}.{req}", f"is required for kind {t['kind']!r}")
            if t["kind"] == "logistic" and not t["width"] > 0:
                raise MagfilterError(src, f"{where}.width", "must be positive")
            out.append(dict(t))
        return tuple(out)

    tg = d.get("target")
    entry = exit_ = None
    drag = c0 = 0.0
    if tg is not None:
        check_keys(tg, {"entry_x": float, "exit_x": float, "drag": float, "c0": float}, src, "target",
                   required=("entry_x", "exit_x"))
        entry, exit_, drag = float(tg["entry_x"]), float(tg["exit_x"]), float(tg.get("drag", 0.0))
        c0 = float(tg.get("c0", 0.0))
        if c0 < 0:
            raise MagfilterError(src, "target.c0", "must not be negative")
        if not exit_ > entry:
            raise MagfilterError(src, "target.exit_x", "must be greater than entry_x")
        if drag < 0:
            raise MagfilterError(src, "target.drag", "must not be negative")
        if (drag > 0 or c0 > 0) and not v0[0] > 0:
            raise MagfilterError(src, "trajectory.velocity", "must point toward +x with a target")
    magnet, uniform = _magnet(d.get("magnet"), src)
    layout = d.get("layout", "eight")
    lp = Path(layout)
    if lp.suffix == ".toml" and not lp.is_absolute():
        layout = str(path.parent / lp)
    return Scenario(d.get("name", path.stem), src, layout, float(d["sample_rate"]), float(d["duration"]),
                    float(d.get("noise", 0.0)), int(d.get("seed", 0)), float(d.get("nose_sign", 1)),
                    np.array(vector(tr["start"], src, "trajectory.start")), v0, tuple(wig),
                    float(mo["magnitude"]), terms("tilt"), terms("roll"), entry, exit_, drag, magnet, uniform, c0,
                    **_record_options(d, src))


def _magnet(mg: dict | None, src: str) -> tuple[np.ndarray | None, bool]:
    """The ``[magnet]`` table as cylinder rows, and whether it is one uniform body."""
    if mg is None:
        return None, False
    check_keys(mg, {"length": float, "diameter": float, "segment": list}, src, "magnet")
    if "segment" in mg:
        if "length" in mg or "diameter" in mg:
            raise MagfilterError(src, "magnet", "give length and diameter or segments, not both")
        rows = []
        for i, sg in enumerate(mg["segment"]):
            where = f"magnet.segment[{i}]"
            check_keys(sg, {"length": float, "diameter": float, "offset": float, "strength": float}, src, where,
                       required=("length", "diameter", "strength"))
            rows.append([float(sg["length"]), float(sg["diameter"]), float(sg.get("offset", 0.0)),
                         float(sg["strength"])])
        rows = np.array(rows).reshape(-1, 4)
        if rows.shape[0] == 0:
            raise MagfilterError(src, "magnet.segment", "needs at least one segment")
        if not rows[:, 3].sum() > 0:
            raise MagfilterError(src, "magnet.segment", "strengths must sum to a positive number")
        rows[:, 3] /= rows[:, 3].sum()
        uniform = False
    else:
        for key in ("length", "diameter"):
            if key not in mg:
                raise MagfilterError(src, f"magnet.{key}", "is required (or give [[magnet.segment]])")
        rows = np.array([[float(mg["length"]), float(mg["diameter"]), 0.0, 1.0]])
        uniform = True
    for i, r in enumerate(rows):
        if not (r[0] > 0 and r[1] > 0):
            raise MagfilterError(src, "magnet", f"length and diameter must be positive (row {i})")
    return rows, uniform


def _poncelet(s0: float, c0: float, c2: float, tau: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distance and speed ``tau`` s after entry at ``s0`` under ds/dt = -(c0 + c2 s^2),
    held at rest once the speed reaches zero (only when ``c0 > 0``)."""
    if c0 == 0.0:
        return np.log1p(c2 * s0 * tau) / c2, s0 / (1.0 + c2 * s0 * tau)
    if c2 == 0.0:
        ts = np.minimum(tau, s0 / c0)
        return s0 * ts - 0.5 * c0 * ts ** 2, s0 - c0 * ts
    a, w = np.sqrt(c0 / c2), np.sqrt(c0 * c2)
    th0 = np.arctan(s0 / a)
    th = th0 - w * np.minimum(tau, th0 / w)
    return np.log(np.cos(th) / np.cos(th0)) / c2, a * np.tan(th)


def _along_track(sc: Scenario, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distance along the straight line and speed: constant, then Poncelet drag
    ds/dt = -(c0 + drag s^2) between the target planes (at rest where it stops
    inside), then constant again."""
    s0 = float(np.linalg.norm(sc.velocity))
    e = sc.velocity / s0
    if sc.entry_x is None or (sc.drag == 0.0 and sc.c0 == 0.0):
        return s0 * t, np.full_like(t, s0)
    d_in = (sc.entry_x - sc.start[0]) / e[0]
    length = (sc.exit_x - sc.entry_x) / e[0]
    t_in = d_in / s0
    c0, k = sc.c0, sc.drag
    # time to cross the bed (inf where it stops inside)
    if c0 == 0.0:
        tau_out = np.expm1(k * length) / (k * s0)
    elif k == 0.0:
        disc = s0 ** 2 - 2.0 * c0 * length
        tau_out = (s0 - np.sqrt(disc)) / c0 if disc > 0 else np.inf
    else:
        a, w = np.sqrt(c0 / k), np.sqrt(c0 * k)
        th0 = np.arctan(s0 / a)
        cth = np.cos(th0) * np.exp(k * length)
        tau_out = (th0 - np.arccos(cth)) / w if cth < 1.0 else np.inf
    s_out = float(_poncelet(s0, c0, k, np.array([tau_out]))[1][0]) if np.isfinite(tau_out) else 0.0
    tau = t - t_in
    inside = (tau > 0) & (tau <= tau_out)
    after = tau > tau_out
    dist = np.where(tau <= 0, s0 * t, 0.0)
    speed = np.where(tau <= 0, s0, 0.0)
    ti = np.where(inside, tau, 0.0)
    d_i, s_i = _poncelet(s0, c0, k, ti)
    dist = np.where(inside, d_in + d_i, dist)
    speed = np.where(inside, s_i, speed)
    if np.isfinite(tau_out):
        dist = np.where(after, d_in + length + s_out * (tau - tau_out), dist)
        speed = np.where(after, s_out, speed)
    return dist, speed


def _terms(terms: tuple, t: np.ndarray, x: np.ndarray, vx: np.ndarray,
           sc: Scenario) -> tuple[np.ndarray, np.ndarray]:
    """Sum of angle terms (deg) and its time derivative (deg/s)."""
    val = np.zeros_like(t)
    rate = np.zeros_like(t)
    for term in terms:
        kind = term["kind"]
        if kind == "constant":
            val += term["value"]
        elif kind == "linear":
            val += term["rate"] * (t - term.get("t0", 0.0))
            rate += term["rate"]
        elif kind == "sine":
            w = 2 * np.pi * term["frequency"]
            ph = np.radians(term.get("phase", 0.0))
            g = term.get("growth", 0.0)
            env = term["amplitude"] * np.exp(g * t)
            val += env * np.sin(w * t + ph)
            rate += env * (g * np.sin(w * t + ph) + w * np.cos(w * t + ph))
        elif kind == "logistic":
            z = (t - term["t0"]) / term["width"]
            sig = 0.5 * (1.0 + np.tanh(0.5 * z))
            span = term["end"] - term["start"]
            val += term["start"] + span * sig
            rate += span * sig * (1.0 - sig) / term["width"]
        elif kind == "depth":
            if sc.entry_x is None:
                raise MagfilterError(sc.source, "moment", "a 'depth' term needs a [target]")
            span = sc.exit_x - sc.entry_x
            xi = (x - sc.entry_x) / span
            inside = (xi > 0) & (xi < 1)
            val += term["value"] * np.clip(xi, 0.0, 1.0) ** 2
            rate += np.where(inside, 2.0 * term["value"] * xi * vx / span, 0.0)
    return val, rate


def truth_state(sc: Scenario, t: np.ndarray) -> np.ndarray:
    """The exact 12-state of a scenario at times ``t``.

    Returns
    -------
    (N, 12) array
    """
    t = np.asarray(t, float)
    dist, speed = _along_track(sc, t)
    e = sc.velocity / np.linalg.norm(sc.velocity)
    pos = sc.start + dist[:, None] * e
    vel = speed[:, None] * e
    for amp, f, ph in sc.wiggles:
        w = 2 * np.pi * f
        pos = pos + amp * np.sin(w * t + ph)[:, None]
        vel = vel + amp * (w * np.cos(w * t + ph))[:, None]
    tilt, tilt_rate = (np.radians(a) for a in _terms(sc.tilt, t, pos[:, 0], vel[:, 0], sc))
    roll, roll_rate = (np.radians(a) for a in _terms(sc.roll, t, pos[:, 0], vel[:, 0], sc))
    ct, st, cr, sr = np.cos(tilt), np.sin(tilt), np.cos(roll), np.sin(roll)
    u = np.stack([ct, st * cr, st * sr], axis=1)
    du = np.stack([-st * tilt_rate,
                   ct * cr * tilt_rate - st * sr * roll_rate,
                   ct * sr * tilt_rate + st * cr * roll_rate], axis=1)
    k = sc.nose_sign * sc.magnitude
    return np.concatenate([pos, vel, k * u, k * du], axis=1)


def simulate(sc: Scenario, coils: CoilArray | None = None, noise: float | None = None,
             seed: int | None = None) -> Shot:
    """Simulate a shot: exact truth, clean voltages, and white Gaussian noise of
    standard deviation ``noise * max_c(peak-to-peak of V_c)`` on every channel.

    Parameters
    ----------
    sc : Scenario
    coils : CoilArray, optional
        Overrides the scenario's layout.
    noise : float, optional
        Overrides the scenario's noise level.
    seed : int, optional
        Overrides the scenario's seed.
    """
    coils = load_layout(sc.layout) if coils is None else coils
    noise = sc.noise if noise is None else float(noise)
    if noise < 0:
        raise MagfilterError("--noise", "", "must not be negative")
    seed = sc.seed if seed is None else int(seed)
    t_true = record_times(sc, coils)
    n = t_true.size
    t = np.arange(n) / sc.sample_rate
    truth = truth_state(sc, t_true)
    dmin = np.min(np.linalg.norm(truth[:, None, :3] - coils.position[None], axis=2))
    if dmin < 1e-3:
        raise MagfilterError(sc.source, "trajectory", f"passes within {dmin * 1e3:.2f} mm of a coil")
    attrs = {}
    if sc.magnet is None and coils.radius is None:
        clean = coil_voltages(truth, coils.position, coils.axis, coils.sensitivity)
    else:
        from .physics import Measurement, disc_order

        order = disc_order(float(np.max(coils.radius)), float(dmin), tol=1e-9)[0] if coils.radius is not None else 1
        me = Measurement(coils.position, coils.axis, coils.sensitivity,
                         "dipole" if sc.magnet is None else "cylinder", sc.magnet, coils.radius, order)
        clean = me.voltages(truth)
        if sc.magnet is not None and sc.magnet_uniform:
            attrs.update(magnet_length=float(sc.magnet[0, 0]), magnet_diameter=float(sc.magnet[0, 1]))
        elif sc.magnet is not None:
            attrs["truth_magnet"] = "coaxial cylinders (length, diameter, offset, fraction of |m|): " + \
                "; ".join(", ".join(f"{v:g}" for v in r) for r in sc.magnet)
        if coils.radius is not None:
            attrs["truth_disc_order"] = order
    ref = float(np.max(np.ptp(clean, axis=0)))
    std = noise * ref
    rng = np.random.default_rng(seed)
    volt = clean + std * rng.standard_normal(clean.shape) if std > 0 else clean
    attrs = {"scenario": sc.name, "layout": Path(sc.layout).stem, "noise": noise, "seed": seed, **attrs}
    if sc.entry_x is not None:
        attrs.update({"truth_c0": sc.c0, "truth_c2": sc.drag})     # the drag law inside the target
    if sc.start_distance is not None or sc.pretrigger:
        attrs["record_start_distance"] = float(coils.position[:, 0].min() - truth[sc.pretrigger, 0])
        attrs["record_pretrigger"] = int(sc.pretrigger)
    volt = _apply_faults(sc, coils, truth, clean, volt, ref, seed, attrs)
    return Shot(t, volt, coils, sc.nose_sign, sc.entry_x, sc.exit_x,
                np.full(len(coils), std) if std > 0 else None, truth, source=sc.name, attrs=attrs)


def record_times(sc: Scenario, coils: CoilArray) -> np.ndarray:
    """The scenario times of the record's samples.

    Without ``start_distance`` the record runs from ``-pretrigger`` samples to
    ``duration``; with it, it starts ``pretrigger`` samples before the time the
    projectile is ``start_distance`` before the first coil plane (the smallest
    coil x), and ends at ``duration`` as before.
    """
    from scipy.optimize import brentq

    fs = sc.sample_rate
    t_s = 0.0
    if sc.start_distance is not None:
        target = float(coils.position[:, 0].min()) - sc.start_distance

        def gap(tt: float) -> float:
            return float(truth_state(sc, np.array([tt]))[0, 0]) - target

        guess = (target - sc.start[0]) / sc.velocity[0] if sc.velocity[0] > 0 else np.nan
        if not np.isfinite(guess):
            raise MagfilterError(sc.source, "record.start_distance", "needs a velocity toward +x")
        lo, hi = guess - 1e-3, guess + 1e-3
        for _ in range(60):
            if gap(lo) < 0 < gap(hi):
                break
            lo, hi = lo - (hi - lo), hi + (hi - lo)
        else:
            raise MagfilterError(sc.source, "record.start_distance", "the projectile never gets there")
        t_s = brentq(gap, lo, hi, xtol=1e-12)
    first = t_s - sc.pretrigger / fs
    n = int(round((sc.duration - first) * fs))
    if n < 10 or n > 5e7:
        raise MagfilterError(sc.source, "record", f"the record has {n} samples (10 to 5e7 allowed): "
                                                  "start_distance or pretrigger leave too little of it")
    return first + np.arange(n) / fs


def _apply_faults(sc: Scenario, coils: CoilArray, truth: np.ndarray, clean: np.ndarray, volt: np.ndarray,
                  ref: float, seed: int, attrs: dict) -> np.ndarray:
    """Gains, offsets, dead coils, spikes and a NaN gap (``[faults]``), drawn
    from a generator of their own; what was drawn goes into ``attrs``."""
    c = len(coils)
    names = list(coils.name)
    if not (sc.offsets or sc.gain_error or sc.dead or sc.spikes or sc.nan_gap):
        return volt
    rng = np.random.default_rng([seed, 0xFA17])
    gains = 1.0 + sc.gain_error * rng.standard_normal(c)
    offsets = sc.offsets * ref * rng.standard_normal(c)
    volt = volt + (gains - 1.0) * clean + offsets
    dead = []
    for nm in sc.dead:
        if nm not in names:
            raise MagfilterError(sc.source, "faults.dead", f"no coil named {nm!r} (coils: {', '.join(names)})")
        dead.append(names.index(nm))
    volt[:, dead] = offsets[dead]
    live = np.setdiff1d(np.arange(c), dead)
    lo, hi = coils.position[:, 0].min(), coils.position[:, 0].max()
    near = np.flatnonzero((truth[:, 0] > lo - 0.5 * (hi - lo)) & (truth[:, 0] < hi + 0.5 * (hi - lo)))
    if near.size == 0:
        near = np.arange(volt.shape[0])
    spikes = np.zeros((0, 2), int)
    if sc.spikes and live.size:
        ks = rng.choice(near, size=sc.spikes, replace=near.size < sc.spikes)
        cs = rng.choice(live, size=sc.spikes)
        volt[ks, cs] += sc.spike_height * ref * rng.choice([-1.0, 1.0], size=sc.spikes)
        spikes = np.stack([ks, cs], axis=1)
    if sc.nan_gap and live.size:
        inside = np.flatnonzero((truth[:, 0] >= lo) & (truth[:, 0] <= hi))
        inside = inside if inside.size else near
        k = int(rng.choice(inside))
        cg = int(rng.choice(live))
        k = min(k, volt.shape[0] - sc.nan_gap)
        volt[k:k + sc.nan_gap, cg] = np.nan
        attrs["fault_nan_gap"] = f"{names[cg]}:{k}-{k + sc.nan_gap - 1}"
    attrs["fault_offsets_V"] = offsets
    attrs["fault_gains"] = gains
    attrs["fault_dead"] = ",".join(names[i] for i in dead)
    attrs["fault_spikes"] = int(spikes.shape[0])
    return volt


def simulate_process_model(coils: CoilArray, times: np.ndarray, x0: np.ndarray, p0: np.ndarray,
                           q_accel: float, q_dipole: float, noise_std: float, seed: int = 0) -> Shot:
    """A shot drawn from the filters' own model: the initial state from
    ``N(x0, p0)``, then ``x_{k+1} = F x_k + w_k`` with ``w_k ~ N(0, Q_k)``, and
    voltages with white noise of ``noise_std`` volts (for consistency tests).
    """
    from .models import process_noise, transition

    rng = np.random.default_rng(seed)
    n = times.size
    x = np.empty((n, 12))
    x[0] = rng.multivariate_normal(x0, p0)
    for k in range(1, n):
        dt = times[k] - times[k - 1]
        x[k] = transition(dt) @ x[k - 1] + rng.multivariate_normal(np.zeros(12), process_noise(dt, q_accel, q_dipole))
    clean = coil_voltages(x, coils.position, coils.axis, coils.sensitivity)
    volt = clean + noise_std * rng.standard_normal(clean.shape)
    return Shot(np.asarray(times, float), volt, coils, 1.0, None, None, np.full(len(coils), noise_std), x,
                source=f"process-model-{seed}", attrs={"scenario": "process_model", "seed": seed},
                prior=(np.asarray(x0, float), np.asarray(p0, float)))
