"""Coil-array layouts: TOML files of triaxial sensors or individual coils.

A layout file::

    name = "eight"
    description = "..."
    [box]                      # observation volume, centred on the origin, m
    length = 1.0               # along x
    height = 0.5               # along y
    width = 0.5                # along z
    [coil]                     # constants shared by every coil
    turns = 500
    area = 2.0e-4              # m^2
    gain = 1.0
    radius = 0.0126            # m, optional: winding radius; the coil reads the
                               # mean field over its disc (omitted: point coils)
    [record]                   # how a digitiser's record maps to the coils
    units = "mV"               # the record's voltage unit, where it does not say
    [[sensor]]                 # a triaxial sensor: coils along x, y, z
    position = [-0.5, -0.25, -0.25]
    record = ["ai0", "ai1", "ai2"]   # record channel of each coil (default: coil names)
    polarity = [1, 1, -1]      # per coil; -1: wired backwards
    gain = 10.0                # amplifier gain, record volts per coil volt (or one per coil)
    [[channel]]                # or single coils (any axis, own constants)
    name = "c30"
    record = "Dev1/ai30"
    position = [...]
    axis = [1, 0, 0]
    polarity = -1

Sensor coils are named ``s<i>x``, ``s<i>y``, ``s<i>z``.  Gain and polarity
enter the physics (the record is ``gain * polarity`` times the coil's EMF),
so a shot keeps the record's voltages as they are.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .config import check_keys, read_toml, resolve, vector
from .data import CoilArray, MagfilterError

BUILTIN_LAYOUTS = ("six", "eight", "ten", "twelve")

_COIL_KEYS = {"turns": float, "area": float, "gain": float, "radius": float}


def load_layout(name_or_path: str | Path) -> CoilArray:
    """Load a built-in layout by name or a user TOML layout file.

    Returns
    -------
    CoilArray
        With ``gain`` including each channel's polarity.
    """
    return load_layout_record(name_or_path)[0]


def load_layout_record(name_or_path: str | Path) -> tuple[CoilArray, list[str], dict]:
    """A layout with its record mapping (see the module docstring).

    Returns
    -------
    coils : CoilArray
    record_names : list of str
        The record channel that feeds each coil.
    record : dict
        The ``[record]`` table (``units``).
    """
    path = resolve(name_or_path, "layouts")
    src = str(path)
    doc = read_toml(path)
    check_keys(doc, {"name": str, "description": str, "box": dict, "coil": dict, "record": dict,
                     "sensor": list, "channel": list}, src, "")
    record = doc.get("record", {})
    check_keys(record, {"units": str}, src, "record")
    rec: list[str] = []
    if "box" in doc:
        check_keys(doc["box"], {"length": float, "height": float, "width": float}, src, "box")
    shared = doc.get("coil", {})
    check_keys(shared, _COIL_KEYS, src, "coil")
    pos, ax, tu, ar, ga, se, nm, rad = [], [], [], [], [], [], [], []

    def const(tab: dict, key: str, where: str) -> float:
        if key in tab:
            return float(tab[key])
        if key in shared:
            return float(shared[key])
        if key == "gain":
            return 1.0
        if key == "radius":
            return 0.0
        raise MagfilterError(src, f"{where}.{key}", "is required (here or in [coil])")

    def polarity(value, where: str) -> int:
        if value not in (1, -1):
            raise MagfilterError(src, f"{where}.polarity", "must be +1 or -1")
        return int(value)

    for i, s in enumerate(doc.get("sensor", [])):
        where = f"sensor[{i}]"
        check_keys(s, {"position": list, "record": list, "polarity": list, **_COIL_KEYS,
                       "gain": (float, list)}, src, where, required=("position",))
        p = vector(s["position"], src, f"{where}.position")
        names = s.get("record", [f"s{i}{a}" for a in "xyz"])
        pols = s.get("polarity", [1, 1, 1])
        gains = s.get("gain")
        gains = vector(gains, src, f"{where}.gain") if isinstance(gains, list) else [None] * 3
        for key, val in (("record", names), ("polarity", pols)):
            if len(val) != 3:
                raise MagfilterError(src, f"{where}.{key}", f"needs 3 entries (x, y, z), has {len(val)}")
        for j, a in enumerate("xyz"):
            pos.append(p)
            ax.append(np.eye(3)[j])
            tu.append(const(s, "turns", where))
            ar.append(const(s, "area", where))
            gain = const(s, "gain", where) if gains[j] is None else float(gains[j])
            ga.append(polarity(pols[j], where) * gain)
            rad.append(const(s, "radius", where))
            se.append(i)
            nm.append(f"s{i}{a}")
            rec.append(str(names[j]))
    base = len(doc.get("sensor", []))
    for i, ch in enumerate(doc.get("channel", [])):
        where = f"channel[{i}]"
        check_keys(ch, {"name": str, "record": str, "position": list, "axis": list, "sensor": int,
                        "polarity": int, **_COIL_KEYS}, src, where, required=("position", "axis"))
        a = np.array(vector(ch["axis"], src, f"{where}.axis"))
        if not np.linalg.norm(a) > 0:
            raise MagfilterError(src, f"{where}.axis", "must be non-zero")
        pol = polarity(ch.get("polarity", 1), where)
        pos.append(vector(ch["position"], src, f"{where}.position"))
        ax.append(a / np.linalg.norm(a))
        tu.append(const(ch, "turns", where))
        ar.append(const(ch, "area", where))
        ga.append(pol * const(ch, "gain", where))
        rad.append(const(ch, "radius", where))
        se.append(ch.get("sensor", base + i))
        nm.append(ch.get("name", f"c{base + i:02d}"))
        rec.append(ch.get("record", nm[-1]))
    if not pos:
        raise MagfilterError(src, "sensor", "the layout has no sensor and no channel")
    if len(set(rec)) != len(rec):
        dup = sorted({r for r in rec if rec.count(r) > 1})
        raise MagfilterError(src, "record", f"record channel(s) {', '.join(dup)} feed more than one coil")
    coils = CoilArray.create(np.array(pos), np.array(ax), tu, ar, ga, np.array(se, dtype=np.int64), nm,
                             source=src, radius=np.array(rad) if any(r > 0 for r in rad) else None)
    return coils, rec, record


def layout_box(name_or_path: str | Path) -> tuple[float, float, float] | None:
    """The ``[box]`` size (length, height, width) of a layout, m, if it has one."""
    doc = read_toml(resolve(name_or_path, "layouts"))
    b = doc.get("box")
    return None if b is None else (float(b["length"]), float(b["height"]), float(b["width"]))
