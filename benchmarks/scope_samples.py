"""Instrument-written oscilloscope records (the sample files of RigolWFM's
source distribution) read by magfilter.scopes, against RigolWFM's own reading.

Usage: python benchmarks/scope_samples.py FOLDER [--out benchmarks/results/scope_samples.md]
with FOLDER the ``tests/files`` folder of an unpacked RigolWFM sdist
(``pip download --no-binary :all: --no-deps RigolWFM``).  Prints a markdown
table: per file and channel, samples, sample interval, first time, unit, the
largest time difference (in samples) and the largest volt difference relative
to the signal's range.  Exits 0 with a note when FOLDER is absent.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("folder")
    ap.add_argument("--out")
    a = ap.parse_args()
    folder = Path(a.folder)
    if not folder.is_dir():
        print(f"{folder}: no sample folder; nothing to compare")
        return 0
    import RigolWFM
    import RigolWFM.wfm as wfm

    from magfilter.data import MagfilterError
    from magfilter.scopes import read_scope

    files = (sorted(folder.rglob("*.trc")) + sorted(folder.rglob("agilent*.bin")) + sorted(folder.rglob("*.isf"))
             + sorted(f for f in folder.rglob("*.bin") if not f.name.startswith("agilent"))
             + sorted(folder.rglob("*.wfm")))
    rows = [f"Instrument-written records from RigolWFM {getattr(RigolWFM, '__version__', '?')}'s sdist, "
            "read by magfilter.scopes against RigolWFM's `Wfm.from_file` (float32 volts). LeCroy and ISF "
            "files are calibrated by magfilter in float64 from the header; the other formats (Rigol, Siglent "
            "`.bin`) take RigolWFM's reading, so for them the table shows that they are read and their time base.",
            "",
            "| file | channel | samples | dt (s) | t0 (s) | unit | max time diff (samples) | max volt diff / range |",
            "|---|---|---|---|---|---|---|---|"]
    for f in files:
        try:
            theirs = wfm.Wfm.from_file(str(f)).channels
        except Exception as e:
            try:
                read_scope(f)
                ours_says = "read"
            except MagfilterError as m:
                ours_says = f"refused: {m.problem[:60]}"
            rows.append(f"| {f.name} | - | - | - | - | - | RigolWFM fails ({e.__class__.__name__}) | {ours_says} |")
            continue
        try:
            ours = read_scope(f)
        except MagfilterError as m:
            rows.append(f"| {f.name} | - | - | - | - | - | RigolWFM reads {len(theirs)} channels | "
                        f"refused: {m.problem[:60]} |")
            continue
        for o, t in zip(ours, theirs):
            tt = o.t0 + o.dt * np.arange(o.volts.size)
            dtime = np.max(np.abs(tt - t.times)) / o.dt
            rng = float(np.ptp(o.volts)) or 1.0
            dv = np.max(np.abs(o.volts - t.volts)) / rng
            rows.append(f"| {f.name} | {o.name} | {o.volts.size} | {o.dt:.10g} | {o.t0:.10g} | {o.unit} | "
                        f"{dtime:.2g} | {dv:.2g} |")
    text = "\n".join(rows)
    print(text)
    if a.out:
        Path(a.out).write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
