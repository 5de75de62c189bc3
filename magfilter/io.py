"""HDF5 shot and track files, exactly as CONTRACT.md (version 1) lays them out.

Reading validates every dataset and attribute and raises
:class:`~magfilter.data.MagfilterError` naming the file, the field and the
problem.  Writing goes to a temporary file in the destination folder that is
renamed over the destination only once complete, so an existing file is never
left half-written and an interrupted run leaves nothing behind.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path
from typing import Iterator

import h5py
import numpy as np

from .data import ANGLE_NAMES, CoilArray, MagfilterError, Shot, Track

FORMAT_VERSION = 1


@contextlib.contextmanager
def _atomic(path: str | Path, open_temporary) -> Iterator:
    """Open a temporary file beside ``path`` with ``open_temporary(name)``;
    rename it to ``path`` once the block completes, delete it otherwise."""
    dest = Path(path)
    folder = dest.parent if str(dest.parent) else Path(".")
    if not folder.is_dir():
        raise MagfilterError(str(dest), "", f"output folder {str(folder)!r} does not exist")
    fd, tmp = tempfile.mkstemp(prefix=f".{dest.name}.", suffix=".part", dir=folder)
    os.close(fd)
    try:
        with open_temporary(tmp) as f:
            yield f
        mask = os.umask(0)
        os.umask(mask)
        os.chmod(tmp, 0o666 & ~mask)   # mkstemp's 0600 would hide the result from the group
        os.replace(tmp, dest)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


def atomic_h5(path: str | Path) -> contextlib.AbstractContextManager[h5py.File]:
    """A new HDF5 file at ``path``, there only once complete."""
    return _atomic(path, lambda tmp: h5py.File(tmp, "w"))


def atomic_text(path: str | Path) -> contextlib.AbstractContextManager:
    """A new text file at ``path``, there only once complete."""
    return _atomic(path, lambda tmp: open(tmp, "w", encoding="utf-8"))


def _open(path: str | Path) -> h5py.File:
    p = Path(path)
    if not p.exists():
        raise MagfilterError(str(p), "", "no such file")
    try:
        return h5py.File(p, "r")
    except OSError:
        raise MagfilterError(str(p), "", "not a readable HDF5 file (truncated or not HDF5)") from None


def _dataset(f: h5py.File, src: str, name: str, shape: tuple, kind: str = "f",
             required: bool = True) -> np.ndarray | None:
    """Read dataset ``name`` checking its shape (None = any length) and kind."""
    if name not in f:
        if required:
            raise MagfilterError(src, name, "missing")
        return None
    obj = f[name]
    if not isinstance(obj, h5py.Dataset):
        raise MagfilterError(src, name, "is a group, expected a dataset")
    try:
        a = obj[()]
    except (OSError, TypeError, ValueError) as e:
        raise MagfilterError(src, name, f"cannot be read ({e})") from None
    a = np.asarray(a)
    if a.ndim != len(shape) or any(s is not None and s != n for s, n in zip(shape, a.shape)):
        want = "(" + ", ".join("N" if s is None else str(s) for s in shape) + ")"
        raise MagfilterError(src, name, f"has shape {a.shape}, expected {want}")
    if kind == "f":
        if a.dtype.kind not in "fiu":
            raise MagfilterError(src, name, f"has dtype {a.dtype}, expected float64")
        a = a.astype(np.float64)
    elif kind == "i":
        if a.dtype.kind not in "iu":
            raise MagfilterError(src, name, f"has dtype {a.dtype}, expected int64")
        a = a.astype(np.int64)
    elif kind == "b":
        if a.dtype.kind != "b":
            raise MagfilterError(src, name, f"has dtype {a.dtype}, expected bool")
    return a


def _attr_float(f: h5py.File, src: str, name: str) -> float | None:
    if name not in f.attrs:
        return None
    try:
        v = float(np.asarray(f.attrs[name]).item())
    except (TypeError, ValueError):
        raise MagfilterError(src, f"attr {name}", "is not a number") from None
    if not np.isfinite(v):
        raise MagfilterError(src, f"attr {name}", "is not finite")
    return v


def _check_header(f: h5py.File, src: str, fmt: str) -> None:
    got = f.attrs.get("format")
    if isinstance(got, bytes):
        got = got.decode(errors="replace")
    if not isinstance(got, str) or got != fmt:
        raise MagfilterError(src, "attr format", f"is {got!r}, expected {fmt!r}")
    ver = f.attrs.get("version")
    try:
        ok = ver is not None and int(np.asarray(ver).item()) == FORMAT_VERSION
    except (TypeError, ValueError):
        ok = False
    if not ok:
        raise MagfilterError(src, "attr version", f"is {ver!r}, expected {FORMAT_VERSION}")


def read_shot(path: str | Path) -> Shot:
    """Read and validate a shot file.

    Raises
    ------
    MagfilterError
        For any departure from the contract.
    """
    src = str(path)
    with _open(path) as f:
        _check_header(f, src, "magfilter-shot")
        t = _dataset(f, src, "time", (None,))
        if t.shape[0] < 2:
            raise MagfilterError(src, "time", f"has {t.shape[0]} samples, need at least 2")
        if not np.all(np.isfinite(t)):
            raise MagfilterError(src, "time", "has non-finite values")
        if np.any(np.diff(t) <= 0):
            raise MagfilterError(src, "time", "is not strictly increasing")
        n = t.shape[0]
        if "coils" not in f or not isinstance(f["coils"], h5py.Group):
            raise MagfilterError(src, "coils", "missing group")
        v = _dataset(f, src, "voltage", (None, None))
        if v.shape[0] != n:
            raise MagfilterError(src, "voltage", f"has {v.shape[0]} samples, time has {n}")
        c = v.shape[1]
        if c == 0:
            raise MagfilterError(src, "voltage", "has no channels")
        pos = _dataset(f, src, "coils/position", (None, 3))
        if pos.shape[0] != c:
            raise MagfilterError(src, "voltage", f"has {c} channels, coils/position has {pos.shape[0]} coils")
        axis = _dataset(f, src, "coils/axis", (c, 3))
        turns = _dataset(f, src, "coils/turns", (c,))
        area = _dataset(f, src, "coils/area", (c,))
        gain = _dataset(f, src, "coils/gain", (c,), required=False)
        sensor = _dataset(f, src, "coils/sensor", (c,), kind="i", required=False)
        radius = _dataset(f, src, "coils/radius", (c,), required=False)
        names = None
        if "coils/name" in f:
            raw = f["coils/name"][()]
            names = [x.decode() if isinstance(x, bytes) else str(x) for x in np.atleast_1d(raw)]
        try:
            coils = CoilArray.create(pos, axis, turns, area, gain, sensor, names, source=src, radius=radius)
        except MagfilterError as e:
            raise MagfilterError(src, f"coils/{e.field}", e.problem) from None
        if np.isinf(v).any():
            raise MagfilterError(src, "voltage", "has infinite values (NaN marks a missing sample)")
        noise = _dataset(f, src, "noise_std", (c,), required=False)
        if noise is not None and (not np.all(np.isfinite(noise)) or np.any(noise < 0)):
            raise MagfilterError(src, "noise_std", "must be finite and non-negative")
        truth = _dataset(f, src, "truth/state", (n, 12), required=False)
        if truth is not None and not np.all(np.isfinite(truth)):
            raise MagfilterError(src, "truth/state", "has non-finite values")
        nose = _attr_float(f, src, "nose_sign")
        if nose is not None and nose not in (1.0, -1.0):
            raise MagfilterError(src, "attr nose_sign", f"is {nose}, expected +1 or -1")
        for key in ("magnet_length", "magnet_diameter"):
            size = _attr_float(f, src, key)
            if size is not None and not size > 0:
                raise MagfilterError(src, f"attr {key}", f"is {size}, expected a positive length (m)")
        entry, exit_ = _attr_float(f, src, "entry_x"), _attr_float(f, src, "exit_x")
        if entry is not None and exit_ is not None and not exit_ > entry:
            raise MagfilterError(src, "attr exit_x", "must be greater than entry_x")
        extra = {k: (f.attrs[k].decode() if isinstance(f.attrs[k], bytes) else f.attrs[k])
                 for k in f.attrs if k not in ("format", "version", "nose_sign", "entry_x", "exit_x")}
    return Shot(t, v, coils, 1.0 if nose is None else nose, entry, exit_, noise, truth,
                source=Path(src).name, attrs=extra)


def write_shot(shot: Shot, path: str | Path) -> None:
    """Write a shot file (atomically).

    Raises
    ------
    ValueError
        When the arrays do not fit together (nothing is written then).
    """
    n, c = np.shape(shot.voltage)
    if np.shape(shot.time) != (n,) or len(shot.coils) != c:
        raise ValueError(f"shot has time {np.shape(shot.time)}, voltage {(n, c)} and {len(shot.coils)} coils")
    if shot.truth is not None and np.shape(shot.truth) != (n, 12):
        raise ValueError(f"shot truth has shape {np.shape(shot.truth)}, expected {(n, 12)}")
    with atomic_h5(path) as f:
        f.attrs["format"] = "magfilter-shot"
        f.attrs["version"] = FORMAT_VERSION
        f.attrs["nose_sign"] = float(shot.nose_sign)
        if shot.entry_x is not None:
            f.attrs["entry_x"] = float(shot.entry_x)
        if shot.exit_x is not None:
            f.attrs["exit_x"] = float(shot.exit_x)
        for k, val in shot.attrs.items():
            f.attrs[k] = val
        f["time"] = np.asarray(shot.time, np.float64)
        f["voltage"] = np.asarray(shot.voltage, np.float64)
        g = f.create_group("coils")
        c = shot.coils
        g["position"], g["axis"] = c.position, c.axis
        g["turns"], g["area"], g["gain"] = c.turns, c.area, c.gain
        g["sensor"] = c.sensor.astype(np.int64)
        g["name"] = np.array(c.name, dtype=h5py.string_dtype())
        if c.radius is not None:
            g["radius"] = np.asarray(c.radius, np.float64)
        if shot.noise_std is not None:
            f["noise_std"] = np.asarray(shot.noise_std, np.float64)
        if shot.truth is not None:
            f["truth/state"] = np.asarray(shot.truth, np.float64)


def _attr_value(v):
    if isinstance(v, (list, tuple)):
        return np.asarray(v)
    return v


def write_track(track: Track, path: str | Path) -> None:
    """Write a track file (atomically).  ``track.info`` becomes root attributes."""
    n = track.time.shape[0]
    for name, a, shape in (("state", track.state, (n, 12)), ("covariance", track.covariance, (n, 12, 12)),
                           ("valid", track.valid, (n,))):
        if np.shape(a) != shape:
            raise ValueError(f"track {name} has shape {np.shape(a)}, expected {shape}")
    with atomic_h5(path) as f:
        f.attrs["format"] = "magfilter-track"
        f.attrs["version"] = FORMAT_VERSION
        f.attrs["method"] = track.method
        f.attrs["shot"] = track.shot
        for k, val in track.info.items():
            f.attrs[k] = _attr_value(val)
        f["time"] = np.asarray(track.time, np.float64)
        f["state"] = np.asarray(track.state, np.float64)
        f["covariance"] = np.asarray(track.covariance, np.float64)
        f["valid"] = np.asarray(track.valid, bool)
        for nm in ANGLE_NAMES:
            f[f"angles/{nm}"] = np.asarray(track.angles[nm], np.float64)
            f[f"angles/{nm}_std"] = np.asarray(track.angles_std[nm], np.float64)
        for ev, attrs in track.events.items():
            g = f.create_group(f"events/{ev}")
            for k, val in attrs.items():
                g.attrs[k] = val
        if track.acceleration is not None:
            f["acceleration"] = np.asarray(track.acceleration, np.float64)
            f["acceleration_std"] = np.asarray(track.acceleration_std, np.float64)
        if track.mechanics:
            g = f.create_group("mechanics")
            for k, val in track.mechanics.items():
                g.attrs[k] = val


def read_track(path: str | Path) -> Track:
    """Read and validate a track file."""
    src = str(path)
    with _open(path) as f:
        _check_header(f, src, "magfilter-track")
        t = _dataset(f, src, "time", (None,))
        n = t.shape[0]
        x = _dataset(f, src, "state", (n, 12))
        p = _dataset(f, src, "covariance", (n, 12, 12))
        ok = _dataset(f, src, "valid", (n,), kind="b")
        ang, std = {}, {}
        for nm in ANGLE_NAMES:
            ang[nm] = _dataset(f, src, f"angles/{nm}", (n,))
            std[nm] = _dataset(f, src, f"angles/{nm}_std", (n,))
        events = {}
        if "events" in f:
            for ev in f["events"]:
                events[ev] = {k: float(np.asarray(val).item()) for k, val in f[f"events/{ev}"].attrs.items()}
        acc = _dataset(f, src, "acceleration", (n, 3), required=False)
        acc_std = _dataset(f, src, "acceleration_std", (n, 3), required=acc is not None)
        mech = {}
        if "mechanics" in f:
            mech = {k: (v.decode() if isinstance(v, bytes) else v.item() if hasattr(v, "item") else v)
                    for k, v in f["mechanics"].attrs.items()}
        info = {k: f.attrs[k] for k in f.attrs if k not in ("format", "version", "method", "shot")}
        method = f.attrs.get("method", "")
        shot = f.attrs.get("shot", "")
    dec = lambda s: s.decode() if isinstance(s, bytes) else str(s)  # noqa: E731
    return Track(t, x, p, ok.astype(bool), dec(method), dec(shot), ang, std, events, info, acc, acc_std, mech)


def is_track_file(path: str | Path) -> bool:
    """True when ``path`` is an HDF5 file whose format attribute says track."""
    with _open(path) as f:
        fmt = f.attrs.get("format")
    fmt = fmt.decode(errors="replace") if isinstance(fmt, bytes) else fmt
    return isinstance(fmt, str) and fmt == "magfilter-track"
