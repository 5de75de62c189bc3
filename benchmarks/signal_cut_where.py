"""Where the cut after the signal falls on hard_records' late shots.

For each CELL (``scenario:faults:noise:seed``, the late start) prints the
record's length, the samples whose true position is inside the coils' box
(first, last + 1), the first sample after the last one whose largest
whitened voltage over the channels (the first-pass channels' offsets and
noise, as the graph whitens) exceeds 20, 10 and 5 deviations, and whether
the channels cut after the signal.

Usage: ``python benchmarks/signal_cut_where.py CELL...``, e.g.
``python benchmarks/signal_cut_where.py sand_target:clean:0.01:0``.
"""

import sys
import warnings
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))

import hard_records as hr
import numpy as np

from magfilter.config import load_config
from magfilter.estimators import offsets
from magfilter.evaluate import array_region


def main() -> None:
    warnings.simplefilter("ignore")
    for cell in sys.argv[1:]:
        scen, fault, noise, seed = cell.split(":")
        shot = hr.make_shot(scen, "late", fault, float(noise), int(seed))
        ch, _ = offsets.shot_channels(shot, load_config(None, {"seed": {"workers": 1}}))
        with np.errstate(invalid="ignore"):
            w = np.nan_to_num(np.nanmax(np.abs((shot.voltage - ch.offset) / ch.noise), axis=1))
        reg = np.flatnonzero(array_region(shot))
        last = {lv: int(np.flatnonzero(w > lv)[-1]) + 1 for lv in (20, 10, 5)}
        print(cell, "N", shot.n_samples, "region", reg[0], reg[-1] + 1, "cut20", last[20], "cut10", last[10],
              "cut5", last[5], "cut_after", ch.cut_after_signal, "peakdev", f"{w.max():.0f}", flush=True)


if __name__ == "__main__":
    main()
