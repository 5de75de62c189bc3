"""Oscilloscope records to shot files: LeCroy, Tektronix, Keysight, Rigol.

The files are parsed by RigolWFM (the ``magfilter[scopes]`` extra), which
reads LeCroy ``.trc``, Tektronix ``.isf``/``.wfm``, Agilent/Keysight ``.bin``
and Rigol ``.wfm``/``.bin`` records.  For LeCroy and Tektronix ISF files the
calibration is applied here in float64 from the header fields RigolWFM parses
(its adapters round the volts to float32):

- LeCroy (LECROY_2_3 template): ``V = VERTICAL_GAIN * adc - VERTICAL_OFFSET``,
  ``t = HORIZ_OFFSET + k * HORIZ_INTERVAL``, units ``VERTUNIT``/``HORUNIT``;
- Tektronix ISF: ``V = YZERO + YMULT * (adc - YOFF)``,
  ``t = XZERO + (k - PT_OFF) * XINCR``, units ``YUNIT``/``XUNIT``; the curve
  is exactly the byte count its ``#<n><count>`` block header states.

Tektronix ``.wfm`` files go through tm_data_types (Tektronix's own reader,
float64 calibration) when it is installed and reads them, else RigolWFM.
Other formats take RigolWFM's volts and time axis as they are (Keysight
``.bin`` stores float32 volts and float64 time origin and increment).

Several files make one shot.  Every channel is named ``stem:CHn`` (the file
name without its suffix, the scope channel); a file with one channel is also
``stem``.  A layout's ``record`` entries name these.  The channels' time bases
must agree: one sample interval (the records may drift apart by at most 1 %
of a sample over their length), and trigger offsets that differ by a whole
number of samples (to 1 % of a sample).  Records of different lengths or
offsets are cut to their common span, and the shot says so in its attrs.
"""

from __future__ import annotations

import contextlib
import io
import re
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .data import MagfilterError

SCOPE_SUFFIXES = ("trc", "isf", "wfm", "bin")
TOL = 0.01
"""Allowed time-base mismatch, in samples."""


@dataclass
class ScopeChannel:
    """One scope channel: its name, time base and calibrated samples."""

    name: str
    t0: float
    dt: float
    volts: np.ndarray
    unit: str | None
    source: str


def _reader():
    try:
        import RigolWFM.wfm as wfm
    except ImportError:
        raise MagfilterError("import", "scopes", "oscilloscope records need RigolWFM: "
                                                 "pip install 'magfilter[scopes]'") from None
    return wfm


def _text(raw: bytes) -> str:
    return raw.split(b"\x00")[0].decode("ascii", errors="replace").strip()


def _lecroy(path: Path) -> list[ScopeChannel]:
    """A LeCroy LECROY_2_3 ``.trc`` record through RigolWFM's parser, calibrated in float64."""
    from kaitaistruct import KaitaiStream
    from RigolWFM import lecroy, lecroy_2_3_be_trc, lecroy_2_3_le_trc

    src = str(path)
    data = path.read_bytes()
    try:
        pos = lecroy._find_wavedesc(data)
    except ValueError:
        raise MagfilterError(src, "WAVEDESC", "not found: not a LeCroy record") from None
    payload = data[pos:]
    if len(payload) < 346:
        raise MagfilterError(src, "WAVEDESC", f"has {len(payload)} bytes, the LECROY_2_3 template 346")
    template = _text(payload[16:32])
    if template != "LECROY_2_3":
        # older templates: RigolWFM's own calibration (float32)
        return _generic(path, "LeCroy")
    little = payload[34] == 1
    cls = lecroy_2_3_le_trc.Lecroy23LeTrc if little else lecroy_2_3_be_trc.Lecroy23BeTrc
    try:
        rec = cls(KaitaiStream(io.BytesIO(payload)))
        wd = rec.wavedesc
        raw = rec.wave_array_1
    except Exception as e:  # kaitai raises EOFError / ValidationError on truncated files
        raise MagfilterError(src, "WAVEDESC", f"cannot be parsed ({e.__class__.__name__}: {e})") from None
    comm = int(getattr(wd.comm_type, "value", wd.comm_type))
    width = 2 if comm == 1 else 1
    n = int(wd.wave_array_count)
    if len(raw) < n * width:
        raise MagfilterError(src, "WAVE_ARRAY_1", f"has {len(raw) // width} samples, WAVE_ARRAY_COUNT says {n}")
    adc = np.frombuffer(raw[:n * width], dtype=np.dtype(("<" if little else ">") + ("i2" if width == 2 else "i1")))
    volts = float(wd.vertical_gain) * adc.astype(np.float64) - float(wd.vertical_offset)
    hunit = _text(wd.hor_unit) or "s"
    if hunit.lower() not in ("s", "sec", "second", "seconds"):
        raise MagfilterError(src, "HORUNIT", f"is {hunit!r}: a time record in seconds is needed")
    source = int(getattr(wd.wave_source, "value", wd.wave_source))
    name = f"CH{source + 1}" if 0 <= source <= 3 else _text(wd.trace_label) or "CH"
    return [ScopeChannel(name, float(wd.horiz_offset), float(wd.horiz_interval), volts,
                         _text(wd.vert_unit) or None, src)]


_ISF_SHORT = {"BYT_N": "BYT_NR", "BIT_N": "BIT_NR", "ENC": "ENCDG", "BN_F": "BN_FMT", "BYT_O": "BYT_OR",
              "WFI": "WFID", "NR_P": "NR_PT", "PT_F": "PT_FMT", "XUN": "XUNIT", "XIN": "XINCR", "XZE": "XZERO",
              "PT_O": "PT_OFF", "YUN": "YUNIT", "YMU": "YMULT", "YOF": "YOFF", "YZE": "YZERO"}


def _isf_fields(text: str) -> dict[str, str]:
    """``KEY VALUE;`` pairs of an ISF header, long key names, lower case."""
    out = {}
    for part in text.split(";"):
        part = re.sub(r"^(:?[A-Za-z]+:)+", "", part.strip())
        if not part:
            continue
        key, _, val = part.partition(" ")
        key = key.upper()
        out[_ISF_SHORT.get(key, key).lower()] = val.strip()
    return out


def _isf(path: Path) -> list[ScopeChannel]:
    """A Tektronix ``.isf`` record through RigolWFM's parser, calibrated in float64."""
    from kaitaistruct import KaitaiStream
    from RigolWFM import tektronix_internal_isf

    src = str(path)
    try:
        rec = tektronix_internal_isf.TektronixInternalIsf(KaitaiStream(io.BytesIO(path.read_bytes())))
        fields = _isf_fields(rec.header_text)
        count = int(rec.byte_count_str)
        curve = bytes(rec.curve_data)
    except Exception as e:
        raise MagfilterError(src, "header", f"not a Tektronix ISF record ({e.__class__.__name__}: {e})") from None

    def num(key: str, default: float | None = None) -> float:
        if key not in fields:
            if default is None:
                raise MagfilterError(src, key.upper(), "missing from the header")
            return default
        try:
            return float(fields[key])
        except ValueError:
            raise MagfilterError(src, key.upper(), f"{fields[key]!r} is not a number") from None

    if fields.get("pt_fmt", "Y").strip('"').upper() != "Y":
        raise MagfilterError(src, "PT_FMT", f"is {fields['pt_fmt']!r}: only sampled records (Y) are supported")
    if fields.get("encdg", "BIN").strip('"').upper() not in ("BIN", "BINARY"):
        raise MagfilterError(src, "ENCDG", f"is {fields['encdg']!r}: only binary curves are supported")
    width = int(num("byt_nr", 2))
    if width not in (1, 2):
        raise MagfilterError(src, "BYT_NR", f"is {width}: 1 or 2 bytes per sample are supported")
    if len(curve) < count:
        raise MagfilterError(src, "CURVE", f"has {len(curve)} bytes, its block header says {count}")
    order = ">" if fields.get("byt_or", "MSB").strip('"').upper() == "MSB" else "<"
    fmt = fields.get("bn_fmt", "RI").strip('"').upper()
    kind = "u" if fmt == "RP" else "i"
    adc = np.frombuffer(curve[:count - count % width], dtype=np.dtype(f"{order}{kind}{width}"))
    n = int(num("nr_pt", adc.size))
    if adc.size < n:
        raise MagfilterError(src, "CURVE", f"has {adc.size} samples, NR_PT says {n}")
    adc = adc[:n]
    volts = num("yzero", 0.0) + num("ymult") * (adc.astype(np.float64) - num("yoff", 0.0))
    xunit = fields.get("xunit", '"s"').strip('"').strip()
    if xunit.lower() not in ("s", ""):
        raise MagfilterError(src, "XUNIT", f"is {xunit!r}: a time record in seconds is needed")
    wfid = fields.get("wfid", "").strip('"')
    ch = wfid.split(",")[0].strip().upper().replace(" ", "") if wfid.upper().startswith("CH") else "CH1"
    xincr = num("xincr")
    return [ScopeChannel(ch, num("xzero", 0.0) - num("pt_off", 0.0) * xincr, xincr, volts,
                         fields.get("yunit", "").strip('"').strip() or None, src)]


def _tek_wfm(path: Path) -> list[ScopeChannel] | None:
    """A Tektronix ``.wfm`` through tm_data_types (Tektronix's reader, float64
    calibration), when it is installed and reads the file; else None."""
    try:
        import tm_data_types as tm
    except ImportError:
        return None
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            w = tm.read_file(str(path))
        v = np.asarray(w.normalized_vertical_values, float)
        t = np.asarray(w.normalized_horizontal_values, float)
    except Exception:  # not a file tm_data_types reads (older WFM#001/#002, or not Tektronix): RigolWFM tries
        return None
    if v.ndim != 1 or v.size < 2 or t.shape != v.shape:
        return None
    name = str(getattr(w, "source_name", "") or "CH1").upper().replace(" ", "")
    xunit = str(getattr(w, "x_axis_units", "s") or "s")
    if xunit.lower() != "s":
        raise MagfilterError(str(path), "x_axis_units", f"is {xunit!r}: a time record in seconds is needed")
    return [ScopeChannel(name if name.startswith("CH") else "CH1", float(t[0]), float(w.x_axis_spacing), v,
                         str(getattr(w, "y_axis_units", "") or "") or None, str(path))]


def _generic(path: Path, model: str = "auto") -> list[ScopeChannel]:
    """Any format RigolWFM reads, its calibration as it gives it."""
    wfm = _reader()
    src = str(path)
    try:
        # RigolWFM prints its own notes to stderr; keep the one-line error contract
        with warnings.catch_warnings(), contextlib.redirect_stderr(io.StringIO()):
            warnings.simplefilter("ignore")
            w = wfm.Wfm.from_file(src, model)
    except Exception as e:  # RigolWFM raises its own errors, ValueError, EOFError, struct.error...
        raise MagfilterError(src, "", f"not a readable oscilloscope record ({e.__class__.__name__}: "
                                      f"{str(e).splitlines()[0] if str(e) else ''})") from None
    out = []
    for ch in w.channels:
        t = np.asarray(ch.times, float)
        v = np.asarray(ch.volts, float)
        if t.size < 2 or t.size != v.size:
            raise MagfilterError(src, f"CH{ch.channel_number}", f"has {v.size} samples and {t.size} times")
        unit = getattr(ch.unit, "name", None)
        out.append(ScopeChannel(f"CH{ch.channel_number}", float(t[0]), float((t[-1] - t[0]) / (t.size - 1)), v,
                                None if unit is None else unit.upper(), src))
    if not out:
        raise MagfilterError(src, "channels", "the record has no enabled channel")
    return out


def read_scope(path: str | Path, model: str = "auto") -> list[ScopeChannel]:
    """The channels of one oscilloscope record.

    Parameters
    ----------
    path : str or Path
        ``.trc``, ``.isf``, ``.wfm`` or ``.bin``.
    model : str
        RigolWFM's scope family (``auto`` detects it from the file).
    """
    p = Path(path)
    if not p.is_file():
        raise MagfilterError(str(p), "", "no such file")
    _reader()
    head = p.read_bytes()[:4096]
    if p.suffix.lower() == ".isf" or head.lstrip().startswith((b":WFMP", b":WFMO", b"WFMP", b"WFMO", b"BYT_N")):
        return _isf(p)
    if b"WAVEDESC" in head:
        return _lecroy(p)
    if p.suffix.lower() == ".wfm" and model == "auto" and head[2:10] in (b":WFM#003", b":WFM#002", b":WFM#001"):
        tek = _tek_wfm(p)
        if tek is not None:
            return tek
    return _generic(p, model)


def named_channels(paths: list[Path], chans: list[list[ScopeChannel]]) -> dict[str, ScopeChannel]:
    stems = [p.stem for p in paths]
    if len(set(stems)) != len(stems):
        dup = sorted({s for s in stems if stems.count(s) > 1})
        raise MagfilterError(str(paths[0]), "records", f"file stem(s) {', '.join(dup)} given twice")
    out: dict[str, ScopeChannel] = {}
    for p, cs in zip(paths, chans):
        for c in cs:
            out[f"{p.stem}:{c.name}"] = c
    return out


def align(channels: dict[str, ScopeChannel]) -> tuple[np.ndarray, dict[str, np.ndarray], str]:
    """One time axis for channels of possibly different offsets and lengths.

    Returns
    -------
    time : (N,) array, s
    columns : dict name -> (N,) volts (as the file states, before unit conversion)
    note : str
        What was checked and cut, for the shot's attrs.

    Raises
    ------
    MagfilterError
        When the sample intervals differ or the trigger offsets are not a
        whole number of samples apart.
    """
    names = list(channels)
    ref = channels[names[0]]
    dt = ref.dt
    if not (np.isfinite(dt) and dt > 0):
        raise MagfilterError(ref.source, names[0], f"sample interval {dt!r} is not positive")
    shifts = {}
    for nm in names:
        c = channels[nm]
        drift = abs(c.dt - dt) * max(c.volts.size, ref.volts.size) / dt
        if drift > TOL:
            raise MagfilterError(c.source, nm, f"sample interval {c.dt:.10g} s differs from {names[0]}'s "
                                               f"{dt:.10g} s ({drift:.3g} samples over the record)")
        s = (c.t0 - ref.t0) / dt
        if abs(s - round(s)) > TOL:
            raise MagfilterError(c.source, nm, f"trigger offset {c.t0:.10g} s is {s:.4f} samples from "
                                               f"{names[0]}'s {ref.t0:.10g} s: not aligned to a sample")
        shifts[nm] = int(round(s))
    start = max(shifts.values())
    stop = min(shifts[nm] + channels[nm].volts.size for nm in names)
    if stop - start < 2:
        raise MagfilterError(ref.source, "time", "the records do not overlap in time (fewer than 2 common samples)")
    cols = {nm: channels[nm].volts[start - shifts[nm]:stop - shifts[nm]] for nm in names}
    cut = [nm for nm in names if shifts[nm] != start or shifts[nm] + channels[nm].volts.size != stop]
    note = (f"{len(names)} channels, sample interval {dt:.10g} s, trigger offsets aligned"
            + (f"; cut to the common span of {stop - start} samples ({', '.join(cut)} longer)" if cut else ""))
    return ref.t0 + dt * np.arange(start, stop), cols, note
