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
from collections.abc import Iterator
from pathlib import Path

import h5py
import numpy as np

from .data import ANGLE_NAMES, CoilArray, MagfilterError, Shot, Track

FORMAT_VERSION = 1


_TEMP_TAIL = 16   # mkstemp's ".XXXXXXXX.part" after the (shortened) name


def _name_max(folder: Path) -> int:
    try:
        return int(os.pathconf(folder, "PC_NAME_MAX"))
    except (OSError, ValueError):
        return 255


def _temp_prefix(dest: Path) -> str:
    """``.NAME.`` shortened so that the temporary name fits the folder's
    file-name limit (a long but legal ``--out`` still works)."""
    room = _name_max(dest.parent if str(dest.parent) else Path(".")) - _TEMP_TAIL - 2
    name = os.fsencode(dest.name)[:max(room, 1)].decode(errors="ignore") or "out"
    return f".{name}."


def _same_file(a: Path, b: Path) -> bool:
    try:
        if a.resolve() == b.resolve():
            return True
        return a.exists() and b.exists() and os.path.samefile(a, b)
    except (OSError, RuntimeError):
        return False


def check_output(path: str | Path, inputs=(), folder: bool = False, option: str = "--out") -> None:
    """Refuse an output target before any computation starts.

    Refused: a missing or unwritable folder, a target that exists but is not
    a regular file (a FIFO, a device, a socket) or, for a file, is a folder;
    a target that is one of ``inputs`` (or, for an output folder, one that
    contains an input, as the whole folder is replaced); a name longer than
    the file system allows.

    Raises
    ------
    MagfilterError
        Naming the target and the reason.
    """
    dest = Path(path)
    src = str(path)
    parent = dest.parent if str(dest.parent) else Path(".")
    if not str(dest.name) or dest.name in (".", ".."):
        raise MagfilterError(src, option, "names no file")
    if not parent.is_dir():
        raise MagfilterError(src, option, f"output folder {str(parent)!r} does not exist")
    if len(os.fsencode(dest.name)) > _name_max(parent):
        raise MagfilterError(src, option, f"the name is longer than the file system allows "
                                          f"({_name_max(parent)} bytes)")
    for inp in inputs:
        if inp is None:
            continue
        ip = Path(inp)
        if _same_file(dest, ip):
            raise MagfilterError(src, option, f"is the input {str(inp)!r}: write the output elsewhere")
        if folder and ip.exists():
            with contextlib.suppress(OSError, RuntimeError):
                if dest.resolve() in ip.resolve().parents:
                    raise MagfilterError(src, option, f"contains the input {str(inp)!r}, and the whole "
                                                      "folder is replaced: write the output elsewhere")
    if os.path.lexists(dest):
        try:
            st = os.stat(dest)
        except OSError as e:
            raise MagfilterError(src, option, f"cannot be examined ({e.strerror})") from None
        import stat as _stat

        if folder:
            if not _stat.S_ISDIR(st.st_mode):
                raise MagfilterError(src, option, "exists and is not a folder")
            stray = [q.name for q in dest.iterdir() if q.name != REPORT_PAGE and q.suffix != ".png"]
            if stray:
                raise MagfilterError(src, option, f"is a folder holding other files ({stray[0]!r}...); "
                                                  "the report replaces the whole folder: give a new or "
                                                  "report-only folder")
        elif _stat.S_ISDIR(st.st_mode):
            raise MagfilterError(src, option, "is an existing folder, expected a file name")
        elif not _stat.S_ISREG(st.st_mode):
            raise MagfilterError(src, option, "exists and is not a regular file (a FIFO, device or socket "
                                              "is never replaced)")
    try:
        fd, probe = tempfile.mkstemp(prefix=_temp_prefix(dest), suffix=".part", dir=parent)
    except OSError as e:
        raise MagfilterError(src, option, f"cannot write in folder {str(parent)!r} ({e.strerror})") from None
    os.close(fd)
    with contextlib.suppress(OSError):
        os.unlink(probe)


REPORT_PAGE = "report.html"


def _publish_mode(tmp: str, mode: int = 0o666) -> None:
    mask = os.umask(0)
    os.umask(mask)
    os.chmod(tmp, mode & ~mask)   # mkstemp's 0600 would hide the result from the group


@contextlib.contextmanager
def atomic_file(path: str | Path, open_temporary) -> Iterator:
    """Open a temporary file beside ``path`` with ``open_temporary(name)``;
    rename it to ``path`` once the block completes, delete it otherwise
    (errors, signals turned into exceptions, a full disk).  A write error
    becomes a :class:`MagfilterError` naming the target."""
    dest = Path(path)
    check_output(dest)
    folder = dest.parent if str(dest.parent) else Path(".")
    fd, tmp = tempfile.mkstemp(prefix=_temp_prefix(dest), suffix=".part", dir=folder)
    os.close(fd)
    try:
        try:
            with open_temporary(tmp) as f:
                yield f
            _publish_mode(tmp)
            os.replace(tmp, dest)
        except OSError as e:
            why = e.strerror or str(e).splitlines()[0] if str(e) else e.__class__.__name__
            raise MagfilterError(str(dest), "", f"cannot be written ({why}); nothing was written") from None
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


def _exchange(a: Path, b: Path) -> bool:
    """Swap two paths in one step (Linux ``renameat2(RENAME_EXCHANGE)``);
    False where the system cannot, and nothing is changed then."""
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        fn = libc.renameat2
    except (OSError, AttributeError):
        return False
    at_fdcwd, rename_exchange = -100, 2
    return fn(at_fdcwd, os.fsencode(str(a)), at_fdcwd, os.fsencode(str(b)), rename_exchange) == 0


@contextlib.contextmanager
def atomic_folder(path: str | Path) -> Iterator[Path]:
    """A new folder at ``path``, filled in the block under a temporary name
    and swapped in whole (an existing folder is replaced only then; a
    failure or signal leaves the old one as it was and no temporary)."""
    import shutil

    dest = Path(path)
    check_output(dest, folder=True)
    parent = dest.parent if str(dest.parent) else Path(".")
    tmp = Path(tempfile.mkdtemp(prefix=_temp_prefix(dest), suffix=".part", dir=parent))
    old = None
    try:
        yield tmp
        _publish_mode(str(tmp), 0o777)
        for q in tmp.iterdir():
            _publish_mode(str(q))
        if dest.exists() and _exchange(tmp, dest):
            shutil.rmtree(tmp, ignore_errors=True)       # tmp now holds the old folder
            return
        if dest.exists():
            old = Path(tempfile.mkdtemp(prefix=_temp_prefix(dest), suffix=".old", dir=parent))
            os.replace(dest, old / "x")
        os.replace(tmp, dest)
    except BaseException as e:
        if old is not None and (old / "x").exists() and not dest.exists():
            with contextlib.suppress(OSError):
                os.replace(old / "x", dest)          # the old folder back, as it was
        shutil.rmtree(tmp, ignore_errors=True)
        if isinstance(e, OSError):
            raise MagfilterError(str(dest), "", f"cannot be written ({e.strerror or e}); "
                                                "nothing was written") from None
        raise
    finally:
        if old is not None and dest.exists():
            shutil.rmtree(old, ignore_errors=True)


def atomic_h5(path: str | Path) -> contextlib.AbstractContextManager[h5py.File]:
    """A new HDF5 file at ``path``, there only once complete."""
    return atomic_file(path, _h5_writer)


@contextlib.contextmanager
def _h5_writer(tmp: str) -> Iterator[h5py.File]:
    """HDF5 through a Python file object: a failed write (full disk, file
    size limit) is a plain OSError here, where HDF5's own driver can crash
    the process on the close that follows."""
    with open(tmp, "w+b") as fh, h5py.File(fh, "w") as f:
        yield f


def atomic_binary(path: str | Path) -> contextlib.AbstractContextManager:
    """A new binary file at ``path`` (a figure), there only once complete."""
    return atomic_file(path, lambda tmp: open(tmp, "wb"))


def atomic_text(path: str | Path) -> contextlib.AbstractContextManager:
    """A new text file at ``path``, there only once complete."""
    return atomic_file(path, lambda tmp: open(tmp, "w", encoding="utf-8"))


def open_h5(path: str | Path) -> h5py.File:
    """Open an HDF5 file read-only; a missing, non-regular (a FIFO would
    block) or unreadable file is a :class:`MagfilterError`."""
    import stat as _stat

    p = Path(path)
    try:
        st = os.stat(p)
    except FileNotFoundError:
        raise MagfilterError(str(p), "", "no such file") from None
    except OSError as e:
        raise MagfilterError(str(p), "", f"cannot be examined ({e.strerror})") from None
    if _stat.S_ISDIR(st.st_mode):
        raise MagfilterError(str(p), "", "is a folder, expected an HDF5 file")
    if not _stat.S_ISREG(st.st_mode):
        raise MagfilterError(str(p), "", "is not a regular file (a FIFO, device or socket); give the file itself")
    try:
        return h5py.File(p, "r")
    except (OSError, ValueError, UnicodeDecodeError):
        raise MagfilterError(str(p), "", "not a readable HDF5 file (truncated or not HDF5)") from None


_LOOKUP_ERRORS = (KeyError, RuntimeError, OSError, ValueError, TypeError)


def h5_lookup(f: h5py.File, src: str, name: str):
    """The object at ``name`` (a path inside the file), following soft links
    only inside the file: an external link, a dangling or looping link is
    a :class:`MagfilterError`; ``None`` when the path does not exist."""
    node = f
    done = []
    for part in name.strip("/").split("/"):
        here = "/".join(done + [part])
        try:
            if not isinstance(node, h5py.Group) or part not in node:
                link = node.get(part, getlink=True) if isinstance(node, h5py.Group) else None
                if link is None:
                    return None
            else:
                link = node.get(part, getlink=True)
            if isinstance(link, h5py.ExternalLink):
                raise MagfilterError(src, here, f"is an external link to {link.filename!r}: links out of "
                                                "the file are not followed")
            obj = node.get(part)
        except MagfilterError:
            raise
        except UnicodeDecodeError:
            raise MagfilterError(src, here, "has a name with undecodable (non-UTF-8) bytes") from None
        except _LOOKUP_ERRORS:
            obj = None
        if obj is None:
            if isinstance(link, h5py.SoftLink):
                raise MagfilterError(src, here, f"is a dangling or looping link (to {link.path!r})")
            return None
        node = obj
        done.append(part)
    return node


def available_memory() -> int:
    try:
        with open("/proc/meminfo") as fh:
            for ln in fh:
                if ln.startswith("MemAvailable:"):
                    return int(ln.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return int(os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"))
    except (OSError, ValueError, AttributeError):
        return 1 << 40


def read_dataset(f: h5py.File, src: str, name: str, shape: tuple, kind: str = "f",
             required: bool = True) -> np.ndarray | None:
    """Read dataset ``name`` checking its shape (None = any length) and kind.

    The shape, type, storage (no external or virtual data) and size (against
    the memory available) are checked from the metadata before reading, and
    the data are read straight into the result's dtype (no second copy)."""
    obj = h5_lookup(f, src, name)
    if obj is None:
        if required:
            raise MagfilterError(src, name, "missing")
        return None
    if not isinstance(obj, h5py.Dataset):
        raise MagfilterError(src, name, "is a group, expected a dataset")
    try:
        dshape, dtype = obj.shape, obj.dtype
        outside = bool(obj.external) or bool(getattr(obj, "is_virtual", False))
    except _LOOKUP_ERRORS as e:
        raise MagfilterError(src, name, f"cannot be read ({_one_line(e)})") from None
    if outside:
        raise MagfilterError(src, name, "keeps its data outside the file (external or virtual dataset): "
                                        "not followed")
    if dshape is None:
        raise MagfilterError(src, name, "is empty (no dataspace)")
    if len(dshape) != len(shape) or any(s is not None and s != n for s, n in zip(shape, dshape)):
        want = "(" + ", ".join("N" if s is None else str(s) for s in shape) + ")"
        raise MagfilterError(src, name, f"has shape {dshape}, expected {want}")
    target = {"f": np.float64, "i": np.int64, "b": np.bool_}[kind]
    if kind == "f" and dtype.kind not in "fiu":
        raise MagfilterError(src, name, f"has dtype {dtype}, expected float64")
    if kind == "i" and dtype.kind not in "iu":
        raise MagfilterError(src, name, f"has dtype {dtype}, expected int64")
    if kind == "b" and dtype.kind != "b":
        raise MagfilterError(src, name, f"has dtype {dtype}, expected bool")
    need = int(np.prod(dshape, dtype=float) * np.dtype(target).itemsize)
    avail = available_memory()
    if need > avail // 2:
        raise MagfilterError(src, name, f"declares shape {dshape} ({need / 1e9:.3g} GB), more than half "
                                        f"the memory available ({avail / 1e9:.3g} GB)")
    try:
        if kind == "b":
            a = np.asarray(obj[()], bool)
        else:
            a = np.empty(dshape, target)
            if a.size:
                obj.read_direct(a)   # HDF5 converts the type while reading
    except (_LOOKUP_ERRORS + (MemoryError,)) as e:
        raise MagfilterError(src, name, f"cannot be read ({_one_line(e)})") from None
    return a


def _one_line(e: BaseException) -> str:
    text = str(e).strip().splitlines()
    return text[0][:200] if text else e.__class__.__name__


def decode_text(v, src: str, where: str) -> str:
    """A string attribute or dataset element; undecodable bytes are an error."""
    if isinstance(v, np.ndarray) and v.ndim == 0:
        v = v.item()
    if isinstance(v, (bytes, np.bytes_)):
        try:
            return bytes(v).decode("utf-8")
        except UnicodeDecodeError:
            raise MagfilterError(src, where, "has undecodable (non-UTF-8) bytes") from None
    return str(v)


def read_attrs(obj, src: str, where: str) -> dict:
    """All attributes of ``obj``, strings decoded; an attribute that cannot be
    read or decoded is a :class:`MagfilterError` naming it."""
    out = {}
    try:
        keys = list(obj.attrs.keys())
    except UnicodeDecodeError:
        raise MagfilterError(src, f"{where}attrs", "an attribute name has undecodable (non-UTF-8) bytes") from None
    except _LOOKUP_ERRORS as e:
        raise MagfilterError(src, f"{where}attrs", f"cannot be read ({_one_line(e)})") from None
    for k in keys:
        try:
            v = obj.attrs[k]
        except UnicodeDecodeError:
            raise MagfilterError(src, f"{where}attr {k}", "has undecodable (non-UTF-8) bytes") from None
        except _LOOKUP_ERRORS as e:
            raise MagfilterError(src, f"{where}attr {k}", f"cannot be read ({_one_line(e)})") from None
        if isinstance(v, (bytes, np.bytes_)) or (isinstance(v, np.ndarray) and v.ndim == 0
                                                   and v.dtype.kind in "SO"):
            v = decode_text(v, src, f"{where}attr {k}")
        elif isinstance(v, np.ndarray) and v.dtype.kind in "SO":
            v = np.array([decode_text(x, src, f"{where}attr {k}") for x in v.ravel()], dtype=object)
        out[k] = v
    return out


def _attr_float(attrs: dict, src: str, name: str, where: str = "", finite: bool = True) -> float | None:
    if name not in attrs:
        return None
    try:
        raw = np.asarray(attrs[name])
        if raw.dtype.kind not in "fiub" or raw.size != 1:
            raise TypeError
        v = float(raw.item())
    except (TypeError, ValueError):
        raise MagfilterError(src, f"{where}attr {name}", f"is {_short(attrs[name])}, not a number") from None
    if finite and not np.isfinite(v):
        raise MagfilterError(src, f"{where}attr {name}", "is not finite")
    return v


def _short(v) -> str:
    if isinstance(v, np.generic):
        v = v.item()
    text = repr(v)
    return text if len(text) <= 60 else text[:57] + "..."


def _check_header(attrs: dict, src: str, fmt: str) -> None:
    got = attrs.get("format")
    if not isinstance(got, str) or got != fmt:
        raise MagfilterError(src, "attr format", f"is {_short(got)}, expected {fmt!r}")
    ver = attrs.get("version")
    raw = np.asarray(ver) if ver is not None else None
    ok = (raw is not None and raw.size == 1 and raw.dtype.kind in "iuf"
          and float(raw.item()) == FORMAT_VERSION)
    if not ok:
        raise MagfilterError(src, "attr version", f"is {_short(ver)}, expected {FORMAT_VERSION} "
                                                  "(this reader knows version 1 only)")


def read_shot(path: str | Path) -> Shot:
    """Read and validate a shot file.

    Raises
    ------
    MagfilterError
        For any departure from the contract.
    """
    src = str(path)
    with open_h5(path) as f:
        attrs = read_attrs(f, src, "")
        _check_header(attrs, src, "magfilter-shot")
        tobj = h5_lookup(f, src, "time")
        if isinstance(tobj, h5py.Dataset) and tobj.dtype.kind in "iu":
            raise MagfilterError(src, "time", f"is {tobj.dtype} (integer counts: nanoseconds or sample "
                                              "numbers?), expected float64 seconds; convert it to seconds")
        t = read_dataset(f, src, "time", (None,))
        if t.shape[0] < 2:
            raise MagfilterError(src, "time", f"has {t.shape[0]} samples, need at least 2")
        if not np.all(np.isfinite(t)):
            raise MagfilterError(src, "time", "has non-finite values")
        if np.any(np.diff(t) <= 0):
            raise MagfilterError(src, "time", "is not strictly increasing")
        n = t.shape[0]
        if not isinstance(h5_lookup(f, src, "coils"), h5py.Group):
            raise MagfilterError(src, "coils", "missing group")
        v = read_dataset(f, src, "voltage", (None, None))
        if v.shape[0] != n:
            raise MagfilterError(src, "voltage", f"has {v.shape[0]} samples, time has {n}")
        c = v.shape[1]
        if c == 0:
            raise MagfilterError(src, "voltage", "has no channels")
        pos = read_dataset(f, src, "coils/position", (None, 3))
        if pos.shape[0] != c:
            raise MagfilterError(src, "voltage", f"has {c} channels, coils/position has {pos.shape[0]} coils")
        axis = read_dataset(f, src, "coils/axis", (c, 3))
        turns = read_dataset(f, src, "coils/turns", (c,))
        area = read_dataset(f, src, "coils/area", (c,))
        gain = read_dataset(f, src, "coils/gain", (c,), required=False)
        sensor = read_dataset(f, src, "coils/sensor", (c,), kind="i", required=False)
        radius = read_dataset(f, src, "coils/radius", (c,), required=False)
        names = None
        nobj = h5_lookup(f, src, "coils/name")
        if nobj is not None:
            if not isinstance(nobj, h5py.Dataset) or nobj.shape != (c,) or nobj.dtype.kind not in "SOU":
                raise MagfilterError(src, "coils/name", f"expected ({c},) strings")
            try:
                raw = nobj[()]
            except _LOOKUP_ERRORS as e:
                raise MagfilterError(src, "coils/name", f"cannot be read ({_one_line(e)})") from None
            names = [decode_text(x, src, "coils/name") for x in np.atleast_1d(raw)]
        try:
            coils = CoilArray.create(pos, axis, turns, area, gain, sensor, names, source=src, radius=radius)
        except MagfilterError as e:
            raise MagfilterError(src, f"coils/{e.field}", e.problem) from None
        if np.isinf(v).any():
            raise MagfilterError(src, "voltage", "has infinite values (NaN marks a missing sample)")
        noise = read_dataset(f, src, "noise_std", (c,), required=False)
        if noise is not None and (not np.all(np.isfinite(noise)) or np.any(noise < 0)):
            raise MagfilterError(src, "noise_std", "must be finite and non-negative")
        truth = read_dataset(f, src, "truth/state", (n, 12), required=False)
        if truth is not None and not np.all(np.isfinite(truth)):
            raise MagfilterError(src, "truth/state", "has non-finite values")
        nose = _attr_float(attrs, src, "nose_sign")
        if nose is not None and nose not in (1.0, -1.0):
            raise MagfilterError(src, "attr nose_sign", f"is {nose}, expected +1 or -1")
        for key in ("magnet_length", "magnet_diameter"):
            size = _attr_float(attrs, src, key)
            if size is not None and not size > 0:
                raise MagfilterError(src, f"attr {key}", f"is {size}, expected a positive length (m)")
        entry, exit_ = _attr_float(attrs, src, "entry_x"), _attr_float(attrs, src, "exit_x")
        if entry is not None and exit_ is not None and not exit_ > entry:
            raise MagfilterError(src, "attr exit_x", "must be greater than entry_x")
        extra = {k: v for k, v in attrs.items() if k not in ("format", "version", "nose_sign", "entry_x", "exit_x")}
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
    # never write what read_shot would refuse
    if not np.all(np.isfinite(shot.time)) or np.any(np.diff(shot.time) <= 0):
        raise MagfilterError(str(path), "time", "would not be finite and strictly increasing: nothing written")
    if np.isinf(shot.voltage).any():
        raise MagfilterError(str(path), "voltage", "would have infinite values: nothing written")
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
    with open_h5(path) as f:
        attrs = read_attrs(f, src, "")
        _check_header(attrs, src, "magfilter-track")
        t = read_dataset(f, src, "time", (None,))
        n = t.shape[0]
        x = read_dataset(f, src, "state", (n, 12))
        p = read_dataset(f, src, "covariance", (n, 12, 12))
        ok = read_dataset(f, src, "valid", (n,), kind="b")
        ang, std = {}, {}
        for nm in ANGLE_NAMES:
            ang[nm] = read_dataset(f, src, f"angles/{nm}", (n,))
            std[nm] = read_dataset(f, src, f"angles/{nm}_std", (n,))
        events = {}
        evg = h5_lookup(f, src, "events")
        if evg is not None:
            if not isinstance(evg, h5py.Group):
                raise MagfilterError(src, "events", "is a dataset, expected a group")
            try:
                evnames = list(evg.keys())
            except UnicodeDecodeError:
                raise MagfilterError(src, "events", "has a member name with undecodable bytes") from None
            for ev in evnames:
                g = h5_lookup(f, src, f"events/{ev}")
                if not isinstance(g, h5py.Group):
                    raise MagfilterError(src, f"events/{ev}", "expected a group")
                ea = read_attrs(g, src, f"events/{ev}: ")
                need = ("time",) + tuple(x for nm in ANGLE_NAMES for x in (nm, nm + "_std"))
                lack = [k for k in need if k not in ea]
                if lack:
                    raise MagfilterError(src, f"events/{ev}", f"lacks attribute(s) {', '.join(lack[:4])}")
                events[ev] = {k: _attr_float(ea, src, k, f"events/{ev}: ", finite=False) for k in ea}
        acc = read_dataset(f, src, "acceleration", (n, 3), required=False)
        acc_std = read_dataset(f, src, "acceleration_std", (n, 3), required=acc is not None)
        mech = {}
        mg = h5_lookup(f, src, "mechanics")
        if mg is not None:
            if not isinstance(mg, h5py.Group):
                raise MagfilterError(src, "mechanics", "is a dataset, expected a group")
            mech = {k: (v.item() if hasattr(v, "item") else v) for k, v in read_attrs(mg, src, "mechanics: ").items()}
        info = {k: v for k, v in attrs.items() if k not in ("format", "version", "method", "shot")}
        method = decode_text(attrs.get("method", ""), src, "attr method")
        shot = decode_text(attrs.get("shot", ""), src, "attr shot")
    return Track(t, x, p, ok.astype(bool), method, shot, ang, std, events, info, acc, acc_std, mech)


def is_track_file(path: str | Path) -> bool:
    """True when ``path`` is an HDF5 file whose format attribute says track."""
    with open_h5(path) as f:
        try:
            fmt = f.attrs.get("format")
        except _LOOKUP_ERRORS + (UnicodeDecodeError,):
            return False
    fmt = fmt.decode(errors="replace") if isinstance(fmt, (bytes, np.bytes_)) else fmt
    return isinstance(fmt, str) and fmt == "magfilter-track"
