"""Records from lab digitisers to shot files: CSV, NI TDMS and other tools' HDF5.

Every importer finds, for each coil of the layout, its record channel by
name (the layout's ``record`` names, by default the coil names), converts
the voltages to volts and the time to seconds, and returns a
:class:`~magfilter.data.Shot` whose coils carry the layout's gains and
polarities.  Units come from, in this order: the caller (``units=``), the
record itself (a CSV header ``s0x [mV]``, a TDMS channel's ``unit_string``,
an HDF5 dataset's ``units`` attribute), the layout's ``[record] units``;
otherwise volts, with a warning.  Record channels no coil uses are ignored
with a warning; a coil without a channel is an error.  Records are opened
read-only.
"""

from __future__ import annotations

import contextlib
import csv
import logging
import re
import warnings
from pathlib import Path

import numpy as np

from .data import MagfilterError, Shot
from .layouts import load_layout_record
from .preprocess import MagfilterWarning

VOLT = {"v": 1.0, "mv": 1e-3, "uv": 1e-6, "µv": 1e-6, "μv": 1e-6, "kv": 1e3}
SECOND = {"s": 1.0, "ms": 1e-3, "us": 1e-6, "µs": 1e-6, "μs": 1e-6, "ns": 1e-9}
TIME_NAMES = ("time", "t", "time_s", "seconds")
FORMATS = ("csv", "tdms", "h5")


@contextlib.contextmanager
def _captured_log(name: str):
    """Collect a library logger's messages (one line each) instead of letting
    them reach stderr on their own."""
    said: list[str] = []

    class Keep(logging.Handler):
        def emit(self, record: logging.LogRecord) -> None:
            said.append(" ".join(record.getMessage().split()))

    handler = Keep(logging.WARNING)
    logging.getLogger(name)
    names = [k for k in logging.root.manager.loggerDict if k == name or k.startswith(name + ".")]
    saved = {}
    for k in names:                      # npTDMS gives its module loggers their own stderr handlers
        log = logging.getLogger(k)
        saved[k] = (log.handlers[:], log.propagate)
        log.handlers = [handler]
        log.propagate = False
    try:
        yield said
    finally:
        for k, (handlers, prop) in saved.items():
            log = logging.getLogger(k)
            log.handlers, log.propagate = handlers, prop


def _fits_memory(path: str | Path, factor: float) -> None:
    """Refuse a record whose reading would need more than half the memory
    available (about ``factor`` times its size)."""
    from .io import available_memory

    size = Path(path).stat().st_size
    avail = available_memory()
    if size * factor > avail / 2:
        raise MagfilterError(str(path), "", f"is {size / 1e9:.3g} GB: reading it needs about {factor:g}x that, "
                                            f"more than half the memory available ({avail / 1e9:.3g} GB)")


def _factor(unit: str | None, table: dict, src: str, field: str) -> float | None:
    if unit is None or unit == "":
        return None
    key = unit.strip().lower().replace("volts", "v").replace("volt", "v")
    if key not in table:
        raise MagfilterError(src, field, f"unknown unit {unit!r} (known: {', '.join(sorted(table))})")
    return table[key]


def _split_unit(header: str) -> tuple[str, str | None]:
    """``"s0x [mV]"`` or ``"s0x (mV)"`` -> ``("s0x", "mV")``."""
    m = re.fullmatch(r"\s*(.*?)\s*[\[(]\s*([^\])]*?)\s*[\])]\s*", header)
    return (m.group(1), m.group(2)) if m else (header.strip(), None)


def _assemble(src: str, layout: str | Path, time: np.ndarray, columns: dict[str, np.ndarray],
              units: dict[str, str | None], unit_option: str | None, planes: dict) -> Shot:
    """Map record channels to the layout's coils and build the shot."""
    coils, names, record = load_layout_record(layout)
    missing = [r for r in names if r not in columns]
    if missing:
        raise MagfilterError(src, "channels", f"no record channel for layout coil(s) {', '.join(missing)} "
                                              f"(record has: {', '.join(columns) or 'none'})")
    extra = [k for k in columns if k not in names]
    if extra:
        warnings.warn(f"{src}: record channels not in the layout, ignored: {', '.join(extra)}",
                      MagfilterWarning, stacklevel=3)
    fallback = _factor(record.get("units"), VOLT, str(layout), "record.units")
    option = _factor(unit_option, VOLT, src, "--units")
    volts = np.empty((time.size, len(names)))
    unstated = []
    for c, r in enumerate(names):
        f = option or _factor(units.get(r), VOLT, src, f"{r} units") or fallback
        if f is None:
            unstated.append(r)
            f = 1.0
        try:
            col = np.asarray(columns[r], float)
        except (TypeError, ValueError):
            raise MagfilterError(src, r, "holds values that are not numbers") from None
        if np.isinf(col).any():
            raise MagfilterError(src, r, f"has infinite values (first at sample {int(np.argmax(np.isinf(col)))}); "
                                         "leave a missing sample empty or NaN")
        if col.shape != time.shape:
            raise MagfilterError(src, r, f"has {col.size} samples, the time axis {time.size}")
        volts[:, c] = col * f
    if unstated:
        warnings.warn(f"{src}: no voltage unit stated for {len(unstated)} channel(s): taken as volts "
                      "(give --units or [record] units in the layout)", MagfilterWarning, stacklevel=3)
    if time.size < 2:
        raise MagfilterError(src, "time", f"has {time.size} samples, need at least 2")
    if not np.all(np.isfinite(time)):
        raise MagfilterError(src, "time", f"has non-finite values (first at sample {int(np.argmin(np.isfinite(time)))})")
    if not np.all(np.diff(time) > 0):
        raise MagfilterError(src, "time", f"is not strictly increasing (first at sample "
                                          f"{int(np.argmax(np.diff(time) <= 0)) + 1})")
    from .plausibility import time_unit_warning

    why = time_unit_warning(time)
    if why:
        warnings.warn(f"{src}: {why}", MagfilterWarning, stacklevel=3)
    shot = Shot(time, volts, coils, source=Path(src).name,
                attrs={"imported_from": Path(src).name, "layout": Path(str(layout)).stem}, **planes)
    return shot


def _time_factor(unit: str | None, src: str) -> float:
    return _factor(unit, SECOND, src, "time unit") or 1.0


def read_csv(path: str | Path, time_units: str | None = None) -> tuple[np.ndarray, dict, dict]:
    """Time (s), columns by name, and their stated units from a CSV record.

    Lines starting with ``#`` before the header are skipped; the delimiter
    (comma, semicolon or tab) is sniffed; an empty cell is a missing sample.
    """
    src = str(path)
    _fits_memory(path, 8)        # the text, its lines and cells, and the numbers
    try:
        text = Path(path).read_text(encoding="utf-8-sig")
    except UnicodeDecodeError as e:
        raise MagfilterError(src, "", f"is not UTF-8 text (undecodable byte at offset {e.start}); "
                                      "re-export the record as UTF-8") from None
    except OSError as e:
        raise MagfilterError(src, "", f"cannot be read as text ({e.strerror or e.__class__.__name__})") from None
    if "\0" in text:
        line = text[:text.index("\0")].count("\n") + 1
        raise MagfilterError(src, f"line {line}", "has a NUL byte (a binary file, or a corrupted record)")
    numbered = [(i + 1, ln) for i, ln in enumerate(text.splitlines())
                if ln.strip() and not ln.lstrip().startswith("#")]
    if not numbered:
        raise MagfilterError(src, "header", "the file has no header line")
    lineno = [i for i, _ in numbered]
    delim = max(",;\t", key=numbered[0][1].count)
    reader = csv.reader([ln for _, ln in numbered], delimiter=delim, strict=True)
    try:
        rows = list(reader)
    except csv.Error as e:
        raise MagfilterError(src, f"line {lineno[min(reader.line_num, len(lineno)) - 1]}",
                             f"is not valid CSV ({e})") from None
    header = [_split_unit(h) for h in rows[0]]
    if len(header) < 2:
        raise MagfilterError(src, "header", "needs a time column and at least one coil column")
    tname, tunit = header[0]
    if tname.lower() not in TIME_NAMES:
        raise MagfilterError(src, "header", f"first column {rows[0][0]!r} is not a time column "
                                            f"(expected one of {', '.join(TIME_NAMES)})")
    names = [h[0] for h in header[1:]]
    if len(set(names)) != len(names):
        raise MagfilterError(src, "header", "repeats a column name")
    data = np.full((len(rows) - 1, len(header)), np.nan)
    for i, row in enumerate(rows[1:]):
        if len(row) != len(header):
            raise MagfilterError(src, f"line {lineno[i + 1]}", f"has {len(row)} fields, the header {len(header)}")
        for j, cell in enumerate(row):
            cell = cell.strip()
            if cell and cell.lower() != "nan":
                try:
                    data[i, j] = float(cell)
                except ValueError:
                    raise MagfilterError(src, f"line {lineno[i + 1]}, column {rows[0][j]!r}",
                                         f"{cell[:40]!r} is not a number") from None
                if not np.isfinite(data[i, j]):
                    raise MagfilterError(src, f"line {lineno[i + 1]}, column {rows[0][j]!r}",
                                         f"{cell[:40]!r} is not finite (leave a missing sample empty)")
    time = data[:, 0] * _time_factor(time_units or tunit, src)
    return time, {n: data[:, j + 1] for j, n in enumerate(names)}, {n: h[1] for n, h in zip(names, header[1:])}


def read_tdms(path: str | Path, group: str | None = None) -> tuple[np.ndarray, dict, dict]:
    """Time (s), channels by name and their ``unit_string`` from an NI TDMS
    file; time from the channels' ``wf_start_offset`` and ``wf_increment``."""
    from nptdms import TdmsFile

    src = str(path)
    _fits_memory(path, 3)
    with _captured_log("nptdms") as said:
        try:
            f = TdmsFile.read(path)
        except Exception as e:  # npTDMS raises plain ValueError/KeyError/struct.error on bad files
            raise MagfilterError(src, "", f"not a readable TDMS file ({e.__class__.__name__}: "
                                          f"{' '.join(str(e).split())[:200]})") from None
    if said:
        warnings.warn(f"{src}: npTDMS says: {said[0]}" + (f" (and {len(said) - 1} more)" if len(said) > 1 else ""),
                      MagfilterWarning, stacklevel=2)
    groups = f.groups()
    if group is not None:
        groups = [g for g in groups if g.name == group]
        if not groups:
            raise MagfilterError(src, "group", f"no group {group!r} (has: {', '.join(g.name for g in f.groups())})")
    columns, units, steps = {}, {}, {}
    for g in groups:
        for ch in g.channels():
            if ch.name in columns:
                raise MagfilterError(src, ch.name, "appears in more than one group: give --group")
            where = f"{g.name}/{ch.name}"
            try:
                data = ch[:]
            except Exception as e:  # npTDMS: struct/Value errors on damaged data
                raise MagfilterError(src, where, f"cannot be read ({e.__class__.__name__})") from None
            if np.asarray(data).dtype.kind not in "fiu":
                raise MagfilterError(src, where, f"holds {np.asarray(data).dtype} data, expected numbers")
            columns[ch.name] = data
            unit = ch.properties.get("unit_string")
            units[ch.name] = None if unit is None else str(unit)
            if "wf_increment" not in ch.properties:
                raise MagfilterError(src, where, "has no wf_increment property (no time axis)")
            try:
                st = (float(ch.properties.get("wf_start_offset", 0.0)), float(ch.properties["wf_increment"]))
            except (TypeError, ValueError):
                raise MagfilterError(src, where, "wf_start_offset / wf_increment are not numbers") from None
            if not (np.all(np.isfinite(st)) and st[1] > 0):
                raise MagfilterError(src, f"{where} wf_increment", f"is {st[1]!r}, must be a positive finite number")
            steps[ch.name] = st
    if not columns:
        raise MagfilterError(src, "", "has no channels")
    first = next(iter(steps.values()))
    for name, st in steps.items():
        if not np.allclose(st, first, rtol=1e-9, atol=0.0):
            raise MagfilterError(src, name, f"time axis (offset, increment) {st} differs from the others' {first}")
    n = max(len(c) for c in columns.values())
    return first[0] + first[1] * np.arange(n), columns, units


def read_h5(path: str | Path, voltage: str, time: str | None = None, sample_rate: float | None = None,
            time_units: str | None = None) -> tuple[np.ndarray, dict, dict]:
    """Time (s), channels and units from another tool's HDF5 file.

    ``voltage`` is the path of a group with one 1-D dataset per channel, or
    of a 2-D (N, K) dataset whose ``channels`` (or ``names``) attribute names
    its columns.  Time is the dataset ``time`` (its ``units`` attribute, else
    ``time_units``), or ``sample_rate`` (Hz) from t = 0.
    """
    import h5py

    from .io import decode_text, h5_lookup, open_h5, read_attrs, read_dataset

    src = str(path)
    f = open_h5(path)

    def attr_str(obj, where, *keys):
        at = read_attrs(obj, src, f"{where}: ")
        for k in keys:
            if k in at:
                return decode_text(at[k], src, f"{where}: attr {k}")
        return None

    with f:
        obj = h5_lookup(f, src, voltage)
        if obj is None:
            raise MagfilterError(src, voltage, "missing (the --voltage-dataset path)")
        columns, units = {}, {}
        if isinstance(obj, h5py.Group):
            try:
                members = list(obj.keys())
            except UnicodeDecodeError:
                raise MagfilterError(src, voltage, "has a member name with undecodable (non-UTF-8) bytes") from None
            for name in members:
                ds = h5_lookup(f, src, f"{voltage}/{name}")
                if isinstance(ds, h5py.Dataset) and ds.ndim == 1:
                    columns[name] = read_dataset(f, src, f"{voltage}/{name}", (None,))
                    units[name] = attr_str(ds, f"{voltage}/{name}", "units", "unit")
        else:
            if obj.ndim != 2:
                raise MagfilterError(src, voltage, f"has shape {obj.shape}, expected (N, channels)")
            at = read_attrs(obj, src, f"{voltage}: ")
            names = at.get("channels", at.get("names"))
            if names is None or np.ndim(names) != 1 or len(names) != obj.shape[1]:
                raise MagfilterError(src, voltage, f"needs a 'channels' attribute naming its {obj.shape[1]} columns")
            data = read_dataset(f, src, voltage, (None, obj.shape[1]))
            unit = attr_str(obj, voltage, "units", "unit")
            for j, nm in enumerate(names):
                nm = decode_text(nm, src, f"{voltage}: attr channels")
                columns[nm], units[nm] = data[:, j], unit
        n = max((len(c) for c in columns.values()), default=0)
        if time is not None:
            tobj = h5_lookup(f, src, time)
            if not isinstance(tobj, h5py.Dataset):
                raise MagfilterError(src, time, "missing (the --time-dataset path)")
            unit = time_units or attr_str(tobj, time, "units", "unit")
            if tobj.dtype.kind in "iu" and unit is None:
                raise MagfilterError(src, time, f"is {tobj.dtype} with no unit (nanosecond counts? sample "
                                                "numbers?): give --time-units (e.g. ns) or --sample-rate")
            t = read_dataset(f, src, time, (None,)) * _time_factor(unit, src)
        elif sample_rate is not None:
            if not (np.isfinite(sample_rate) and sample_rate > 0):
                raise MagfilterError(src, "--sample-rate", "must be a positive finite number")
            t = np.arange(n) / sample_rate
        else:
            raise MagfilterError(src, "time", "give --time-dataset or --sample-rate")
    return t, columns, units


def import_record(path: str | Path, layout: str | Path, fmt: str | None = None, units: str | None = None,
                  time_units: str | None = None, group: str | None = None, voltage_dataset: str | None = None,
                  time_dataset: str | None = None, sample_rate: float | None = None,
                  entry_x: float | None = None, exit_x: float | None = None, nose_sign: float = 1.0) -> Shot:
    """Read a digitiser record and map it onto a layout's coils.

    Parameters
    ----------
    path : str or Path
        The record: ``.csv``, ``.tdms`` or ``.h5``/``.hdf5`` (or say ``fmt``).
    layout : str or Path
        Built-in layout name or TOML file, with the record mapping.
    units, time_units : str, optional
        Voltage and time units of the record where it does not state them
        (``V``, ``mV``, ``uV``; ``s``, ``ms``, ``us``).
    group : str, optional
        TDMS group to read (default: all).
    voltage_dataset, time_dataset, sample_rate
        HDF5 only: see :func:`read_h5`.
    entry_x, exit_x, nose_sign
        The target planes and nose direction to record in the shot.
    """
    src = str(path)
    if not Path(path).exists():
        raise MagfilterError(src, "", "no such file")
    if not Path(path).is_file():
        raise MagfilterError(src, "", "is not a regular file (a folder, FIFO or device); give the record itself")
    suffix = Path(path).suffix.lower().lstrip(".")
    if (fmt or suffix) in ("scope", "trc", "isf", "wfm", "bin"):
        return import_scopes([path], layout, units, entry_x, exit_x, nose_sign)
    fmt = fmt or {"csv": "csv", "txt": "csv", "tdms": "tdms", "h5": "h5", "hdf5": "h5"}.get(suffix)
    if fmt not in FORMATS:
        raise MagfilterError(src, "", f"cannot tell the record format from {suffix!r}: give --format "
                                      f"({', '.join(FORMATS)})")
    if fmt == "csv":
        t, cols, un = read_csv(path, time_units)
    elif fmt == "tdms":
        t, cols, un = read_tdms(path, group)
    else:
        if voltage_dataset is None:
            raise MagfilterError(src, "--voltage-dataset", "is required for HDF5 records")
        t, cols, un = read_h5(path, voltage_dataset, time_dataset, sample_rate, time_units)
    planes = {"entry_x": entry_x, "exit_x": exit_x, "nose_sign": float(nose_sign)}
    return _assemble(src, layout, t, cols, un, units, planes)


def write_csv(path: str | Path, time: np.ndarray, columns: dict[str, np.ndarray], units: str = "V") -> None:
    """Write a record the way :func:`read_csv` reads it (for examples and tests)."""
    names = list(columns)
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["time [s]"] + [f"{n} [{units}]" for n in names])
        for i, ti in enumerate(time):
            w.writerow([repr(float(ti))] + ["" if not np.isfinite(columns[n][i]) else repr(float(columns[n][i]))
                                            for n in names])


def import_scopes(paths: list[str | Path], layout: str | Path, units: str | None = None,
                  entry_x: float | None = None, exit_x: float | None = None, nose_sign: float = 1.0,
                  model: str = "auto") -> Shot:
    """Several oscilloscope records, one shot (:mod:`magfilter.scopes` reads them).

    Parameters
    ----------
    paths : list of str or Path
        The records.
    layout : str or Path
        Layout whose ``record`` entries name ``stem`` or ``stem:CHn``.
    units : str, optional
        Voltage unit where a record does not state it.
    """
    from .scopes import align, named_channels, read_scope

    ps = [Path(p) for p in paths]
    chans = [read_scope(p, model) for p in ps]
    named = named_channels(ps, chans)
    _, wanted, _ = load_layout_record(layout)
    single = {p.stem: f"{p.stem}:{cs[0].name}" for p, cs in zip(ps, chans) if len(cs) == 1}
    picked: dict = {}
    for r in wanted:
        key = r if r in named else single.get(r)
        if key is not None:
            picked[r] = named[key]
    used = {id(c) for c in picked.values()}
    extra = [k for k, c in named.items() if id(c) not in used]
    if not picked:
        raise MagfilterError(str(ps[0]), "channels", f"no record channel for any layout coil "
                                                     f"(records have: {', '.join(named)})")
    time, cols, note = align(picked)
    unit_of = {r: c.unit for r, c in picked.items()}
    src = str(ps[0]) if len(ps) == 1 else f"{ps[0]} (+{len(ps) - 1} records)"
    planes = {"entry_x": entry_x, "exit_x": exit_x, "nose_sign": float(nose_sign)}
    for r, c in picked.items():
        _factor(c.unit, VOLT, c.source, f"{r} unit")
    shot = _assemble(src, layout, time, cols, unit_of, units, planes)
    if extra:
        from .preprocess import MagfilterWarning

        warnings.warn(f"{src}: record channels not in the layout, ignored: {', '.join(extra)}",
                      MagfilterWarning, stacklevel=2)
    shot.attrs["imported_from"] = ",".join(p.name for p in ps)
    shot.attrs["auto_scope_timebase"] = note
    return shot
