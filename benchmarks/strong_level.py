"""The cut after the signal (``trajectory.STRONG`` noise deviations) at other levels.

Runs one method on hard_records' late-start shots with ``trajectory.STRONG`` set to
each level in turn (the module constant rts's passes and the graph read at
call time) and prints RMSE, coverage, valid fraction and events over the
samples inside the array (:func:`magfilter.evaluate.track_errors`), one
line per shot and level.

Usage: ``python benchmarks/strong_level.py LEVELS METHODS CELL...`` with
LEVELS like ``20,10``, METHODS like ``graph,rts`` and each CELL
``scenario:faults:noise:seed`` (the late start) or
``scenario:faults:noise:seed:start`` (a start of ``hard_records.STARTS``), e.g.
``python benchmarks/strong_level.py 20,10 graph sand_target:clean:0.01:0``.
"""

import sys
import time
import warnings
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))

import hard_records as hr

from magfilter.estimators import run_method, trajectory
from magfilter.evaluate import track_errors


def main() -> None:
    warnings.simplefilter("ignore")
    levels = [float(v) for v in sys.argv[1].split(",")]
    methods = sys.argv[2].split(",")
    default = trajectory.STRONG
    for label, shot in hr.cell_shots(sys.argv[3:]):
        for m in methods:
            for level in levels:
                trajectory.STRONG = level
                t0 = time.perf_counter()
                tr = run_method(shot, m, {"seed": {"workers": 1}})
                e = track_errors(shot, tr)
                print(f"{label} {m} STRONG {level:g}: rmse {e['pos_rmse_mm']:.3f} "
                      f"cov {e['pos_coverage95']:.3f} valid {e['n_valid']}/{e['n_region']} "
                      f"events {','.join(sorted(tr.events))} {time.perf_counter() - t0:.0f}s", flush=True)
            trajectory.STRONG = default


if __name__ == "__main__":
    main()
