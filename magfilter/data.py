"""Data types: coil arrays, shots and tracks (arrays, never objects per sample)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

import numpy as np

ANGLE_NAMES = ("attitude_up", "attitude_right", "pitch", "yaw", "angle_of_attack", "obliquity")
STATE_NAMES = ("px", "py", "pz", "vx", "vy", "vz", "mx", "my", "mz", "mdx", "mdy", "mdz")


class MagfilterError(ValueError):
    """Bad input: names the file, the field and what is wrong (one line)."""

    def __init__(self, source: str, fieldname: str, problem: str):
        self.source, self.field, self.problem = str(source), fieldname, problem
        super().__init__(f"{self.source}: {fieldname}: {problem}" if fieldname else f"{self.source}: {problem}")


@dataclass(frozen=True)
class CoilArray:
    """Fixed induction coils.

    Attributes
    ----------
    position : (C, 3) array, m
        Coil centres in the array frame.
    axis : (C, 3) array
        Unit normals.
    turns : (C,) array
    area : (C,) array, m^2
    gain : (C,) array
        Amplifier gain, 1 by default.
    sensor : (C,) int array
        Index of the triaxial sensor each coil belongs to.
    name : tuple of str
        Channel names (matched to record headers on import).
    radius : (C,) array or None, m
        Winding radii (CONTRACT.md ``/coils/radius``): the coil reads the mean
        of ``B . axis`` over the disc of that radius; None: point coils.
    """

    position: np.ndarray
    axis: np.ndarray
    turns: np.ndarray
    area: np.ndarray
    gain: np.ndarray
    sensor: np.ndarray
    name: tuple[str, ...]
    radius: np.ndarray | None = None

    @classmethod
    def create(cls, position: Any, axis: Any, turns: Any, area: Any, gain: Any = None,
               sensor: Any = None, name: Any = None, source: str = "coil array",
               radius: Any = None) -> CoilArray:
        """Build and validate a coil array; scalars broadcast over the coils.

        Raises
        ------
        MagfilterError
            Non-unit axes, non-positive turns or area, negative radius,
            duplicate coils, bad shapes.
        """
        pos = np.asarray(position, float)
        if pos.ndim != 2 or pos.shape[1] != 3 or pos.shape[0] == 0:
            raise MagfilterError(source, "position", f"expected shape (C, 3) with C >= 1, got {pos.shape}")
        c = pos.shape[0]

        def vec(v: Any, nm: str, default: float | None = None) -> np.ndarray:
            if v is None:
                v = default
            a = np.broadcast_to(np.asarray(v, float), (c,)) if np.ndim(v) == 0 else np.asarray(v, float)
            if a.shape != (c,):
                raise MagfilterError(source, nm, f"expected {c} values, got shape {a.shape}")
            if not np.all(np.isfinite(a)):
                raise MagfilterError(source, nm, "has non-finite values")
            return np.array(a)

        ax = np.asarray(axis, float)
        if ax.shape != (c, 3):
            raise MagfilterError(source, "axis", f"expected shape ({c}, 3), got {ax.shape}")
        if not np.all(np.isfinite(pos)) or not np.all(np.isfinite(ax)):
            raise MagfilterError(source, "position/axis", "has non-finite values")
        if np.max(np.abs(np.linalg.norm(ax, axis=1) - 1.0)) > 1e-9:
            raise MagfilterError(source, "axis", "rows are not unit vectors")
        tu, ar, ga = vec(turns, "turns"), vec(area, "area"), vec(gain, "gain", 1.0)
        ra = None if radius is None else vec(radius, "radius")
        if ra is not None and np.any(ra < 0):
            raise MagfilterError(source, "radius", "must not be negative")
        for nm, v in (("turns", tu), ("area", ar)):
            if np.any(v <= 0):
                raise MagfilterError(source, nm, "must be positive")
        if np.any(ga == 0):
            raise MagfilterError(source, "gain", "must be non-zero")
        se = np.arange(c) // 3 if sensor is None else np.asarray(sensor)
        if se.shape != (c,) or not np.issubdtype(se.dtype, np.integer):
            raise MagfilterError(source, "sensor", f"expected {c} integers")
        names = tuple(f"c{i:02d}" for i in range(c)) if name is None else tuple(str(n) for n in name)
        if len(names) != c or len(set(names)) != c:
            raise MagfilterError(source, "name", f"expected {c} distinct names")
        for i in range(c):
            for j in range(i):
                if np.allclose(pos[i], pos[j], atol=1e-9) and abs(ax[i] @ ax[j]) > 1 - 1e-9:
                    raise MagfilterError(source, "position/axis",
                                         f"coils {names[j]} and {names[i]} share one place and one axis")
        return cls(pos, ax, tu, ar, ga, se.astype(np.int64), names, ra)

    def __len__(self) -> int:
        return self.position.shape[0]

    @property
    def sensitivity(self) -> np.ndarray:
        """(C,) ``gain * turns * area``, m^2: volts per (T/s) along the axis."""
        return self.gain * self.turns * self.area

    def subset(self, index: Any) -> CoilArray:
        """The coils selected by ``index`` (a mask or indices)."""
        idx = np.arange(len(self))[index]
        return dataclasses.replace(self, position=self.position[idx], axis=self.axis[idx],
                                   turns=self.turns[idx], area=self.area[idx], gain=self.gain[idx],
                                   sensor=self.sensor[idx], name=tuple(self.name[i] for i in idx),
                                   radius=None if self.radius is None else self.radius[idx])


@dataclass
class Shot:
    """One recorded (or simulated) shot.

    Attributes
    ----------
    time : (N,) array, s, strictly increasing
    voltage : (N, C) array, V; NaN marks a missing sample
    coils : CoilArray
    nose_sign : float, +1 or -1
    entry_x, exit_x : float or None, m
        Target planes (normal to x).
    noise_std : (C,) array or None, V
    truth : (N, 12) array or None
        The true state of a simulated shot.
    source : str
        Where it came from (file name), for messages.
    attrs : dict
        Other metadata (scenario name, layout, noise level, seed).
    prior : (x0, p0) or None
        Known prior of the state at the first sample (shots drawn from the
        process model, in memory only): the filters start there instead of
        from a pointwise seed.
    """

    time: np.ndarray
    voltage: np.ndarray
    coils: CoilArray
    nose_sign: float = 1.0
    entry_x: float | None = None
    exit_x: float | None = None
    noise_std: np.ndarray | None = None
    truth: np.ndarray | None = None
    source: str = "shot"
    attrs: dict = field(default_factory=dict)
    prior: tuple[np.ndarray, np.ndarray] | None = None

    @property
    def n_samples(self) -> int:
        return self.time.shape[0]

    @property
    def magnet(self) -> tuple[float, float] | None:
        """``(magnet_length, magnet_diameter)``, m (CONTRACT.md root attrs: a
        uniformly, axially magnetised cylinder centred on the state's
        position), or None when the shot does not say."""
        if "magnet_length" not in self.attrs or "magnet_diameter" not in self.attrs:
            return None
        return float(self.attrs["magnet_length"]), float(self.attrs["magnet_diameter"])

    @property
    def sample_rate(self) -> float:
        """Median sampling rate, Hz."""
        return 1.0 / float(np.median(np.diff(self.time))) if self.n_samples > 1 else float("nan")


@dataclass
class Track:
    """An estimate of the 12-state at every sample of a shot.

    Attributes
    ----------
    time : (N,) array, s
    state : (N, 12) array
    covariance : (N, 12, 12) array
    valid : (N,) bool array
    method : str
    shot : str
        Source shot file name.
    angles, angles_std : dict name -> (N,) array, deg
    events : dict 'entry'/'exit' -> dict of attributes
    info : dict
        Diagnostics (iterations, cost, channels used, divergence flags...),
        written as attributes of the track file.
    acceleration, acceleration_std : (N, 3) arrays, m/s^2, optional
        Estimate of dv/dt and its std (:mod:`magfilter.mechanics`).
    mechanics : dict
        The ``/mechanics`` attrs (Poncelet drag law), empty when not fitted.
    """

    time: np.ndarray
    state: np.ndarray
    covariance: np.ndarray
    valid: np.ndarray
    method: str
    shot: str = ""
    angles: dict = field(default_factory=dict)
    angles_std: dict = field(default_factory=dict)
    events: dict = field(default_factory=dict)
    info: dict = field(default_factory=dict)
    acceleration: np.ndarray | None = None
    acceleration_std: np.ndarray | None = None
    mechanics: dict = field(default_factory=dict)

    def to_xarray(self):
        """The track as a CF trajectory :class:`xarray.Dataset` (:func:`track_to_xarray`)."""
        return track_to_xarray(self)


STATE_UNITS = ("m",) * 3 + ("m s-1",) * 3 + ("A m2",) * 3 + ("A m2 s-1",) * 3
STATE_LONG = ("dipole position x (down-range)", "dipole position y (up)", "dipole position z (cross-range)",
              "velocity x", "velocity y", "velocity z", "dipole moment x", "dipole moment y", "dipole moment z",
              "dipole moment rate x", "dipole moment rate y", "dipole moment rate z")


def netcdf_attr(v):
    """A netCDF-storable attribute value (None when it has none)."""
    if isinstance(v, bytes):
        return v.decode(errors="replace")
    if isinstance(v, (bool, np.bool_)):
        return int(v)
    if isinstance(v, (str, int, float, np.integer, np.floating)):
        return v
    a = np.asarray(v)
    return a if a.dtype.kind in "iuf" and a.ndim == 1 else str(v)


def track_to_xarray(track: Track):
    """The track as a CF trajectory :class:`xarray.Dataset` (the conventions: :mod:`magfilter.export`)."""
    try:
        import xarray as xr
    except ImportError:
        raise MagfilterError("export", "xarray", "needs xarray: pip install 'magfilter[export]'") from None
    n = track.time.shape[0]
    std = np.sqrt(np.clip(np.einsum("nii->ni", track.covariance), 0.0, None))
    data = {"trajectory": ((), np.int32(0), {"cf_role": "trajectory_id", "long_name": "shot"}),
            "valid": ("obs", track.valid.astype(np.int8),
                      {"long_name": "estimate defined", "flag_values": np.array([0, 1], np.int8),
                       "flag_meanings": "undefined defined"}),
            "covariance": (("obs", "state", "state_"), np.asarray(track.covariance, float),
                           {"long_name": "state covariance (units: products of the state components' units)"})}
    for j, (nm, unit, long) in enumerate(zip(STATE_NAMES, STATE_UNITS, STATE_LONG)):
        data[nm] = ("obs", track.state[:, j], {"units": unit, "long_name": long})
        data[nm + "_std"] = ("obs", std[:, j], {"units": unit, "long_name": f"standard deviation of {long}"})
    for nm in ANGLE_NAMES:
        if nm in track.angles:
            data[nm] = ("obs", np.asarray(track.angles[nm], float),
                        {"units": "degree", "long_name": nm.replace("_", " ")})
            data[nm + "_std"] = ("obs", np.asarray(track.angles_std[nm], float),
                                 {"units": "degree", "long_name": f"standard deviation of {nm.replace('_', ' ')}"})
    coords = {"time": ("obs", np.asarray(track.time, float),
                       {"standard_name": "time", "units": "s", "axis": "T",
                        "long_name": "time from the record's zero (its trigger); the record has no absolute clock"}),
              "state": ("state", np.array(STATE_NAMES)), "state_": ("state_", np.array(STATE_NAMES))}
    attrs = {"Conventions": "CF-1.8", "featureType": "trajectory",
             "title": f"magfilter track of {track.shot} by {track.method}", "source": "magfilter",
             "method": track.method, "shot": track.shot,
             "frame": "x down-range along the shot line, y up, z cross-range to the right (right-handed), m"}
    for k, v in track.info.items():
        a = netcdf_attr(v)
        if a is not None:
            attrs[k] = a
    for ev, ea in track.events.items():
        for k, v in ea.items():
            attrs[f"event_{ev}_{k}"] = float(v)
    ds = xr.Dataset({k: xr.Variable(*v) for k, v in data.items()}, coords=coords, attrs=attrs)
    assert ds.sizes["obs"] == n
    return ds
