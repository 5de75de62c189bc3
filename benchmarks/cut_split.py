"""The graph's track after the signal's cut, split at the cut.

On hard_records' late-start shots (``hard_records.make_shot``), runs the
graph twice inside one shared channel analysis (the first run pays for the
channel analysis and the first pass, the factor graph with the offsets as
variables; the second takes them shared, as a method after rts does in a
hard_records job) and prints the wall time of each, the RMSE and 95 %
coverage over the array's samples (:func:`magfilter.evaluate.track_errors`),
and the same over the graph's own samples (before the cut) and the tail
(from it: the RTS pass's, ``auto_graph_after_signal``), with the per-sample
position NEES against chi2(3)'s 95 % quantile.

Usage: ``python benchmarks/cut_split.py CELL...`` with each CELL
``scenario:faults:noise:seed`` (the late start), e.g.
``python benchmarks/cut_split.py sand_target:clean:0.01:0``.
"""

import os
import re
import sys
import time
import warnings
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
import hard_records as hr

from magfilter.estimators import run_method
from magfilter.evaluate import array_region, track_errors

CHI2_3_95 = 7.815


def score(shot, tr) -> list[str]:
    """The whole array's figures, then the graph's own part's and the tail's."""
    e = track_errors(shot, tr)
    end = int(re.search(r"from sample (\d+)", tr.info["auto_graph_after_signal"]).group(1))
    region, k = array_region(shot), np.arange(shot.n_samples)
    out = [f"whole array {e['pos_rmse_mm']:.3f} mm / {e['pos_coverage95']:.2f} ({e['n_valid']}/{e['n_region']})"]
    for name, m in (("own (before the cut)", region & tr.valid & (k < end)),
                    ("tail (from the cut)", region & tr.valid & (k >= end))):
        err = tr.state[m, :3] - shot.truth[m, :3]
        nees = np.einsum("ni,ni->n", err, np.linalg.solve(tr.covariance[m, :3, :3], err[:, :, None])[:, :, 0])
        out.append(f"  {name} from sample {end}: {m.sum()} samples, RMSE "
                   f"{1e3 * np.sqrt(np.mean(np.sum(err ** 2, axis=1))):.3f} mm, coverage {np.mean(nees < CHI2_3_95):.2f}, "
                   f"max {1e3 * np.max(np.linalg.norm(err, axis=1)):.2f} mm")
    return out


def main() -> None:
    warnings.simplefilter("ignore")
    for cell in sys.argv[1:]:
        scen, fault, noise, seed = cell.split(":")
        shot = hr.make_shot(scen, "late", fault, float(noise), int(seed))
        with hr._SharedFilter(), hr._SharedChannels():
            for rep, how in enumerate(("the channel analysis and first pass in it", "shared channel analysis")):
                t0 = time.perf_counter()
                tr = run_method(shot, "graph", {"seed": {"workers": 1}})
                secs = time.perf_counter() - t0
                lines = score(shot, tr)
                print(f"{cell} graph run {rep + 1} ({how}): {secs:.1f} s wall, load {os.getloadavg()[0]:.1f}; "
                      + "\n".join(lines), flush=True)


if __name__ == "__main__":
    main()
