"""rts's q_dipole walk (``[ukf] q_dipole_select``) on hard_records' shots.

For each cell, rts with each SELECT in turn: ``auto`` (the default: the walk
where the first RTS pass stops inside the target), ``slowing`` (also where it
slows inside the target, :func:`magfilter.estimators.ukf.slows_inside`),
``fixed``, or ``forced`` (``auto`` with ``trajectory.stops_inside`` patched to say
yes: the walk on every shot).  Prints RMSE, coverage, valid fraction,
events and the q_dipole used over the samples inside the array, one line a
shot and choice, after a header with the library's commit and the load.

Usage: ``python benchmarks/q_dipole_walk.py SELECTS CELL...`` with SELECTS
like ``auto,slowing`` and each CELL ``scenario:faults:noise:seed[:start]``
(the late start unless given), e.g.
``python benchmarks/q_dipole_walk.py auto,forced sand_target:all:0.01:2``.
"""

import os
import sys
import time
import warnings
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))

import hard_records as hr
from provenance import commit

from magfilter.estimators import run_method, trajectory, ukf
from magfilter.evaluate import track_errors


def main() -> None:
    warnings.simplefilter("ignore")
    selects = sys.argv[1].split(",")
    stops = trajectory.stops_inside
    print(f"# benchmarks/q_dipole_walk.py {' '.join(sys.argv[1:])}: library {commit()}, load "
          f"{os.getloadavg()[0]:.1f} at {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}", flush=True)
    for label, shot in hr.cell_shots(sys.argv[2:]):
        for sel in selects:
            if sel == "forced":
                trajectory.stops_inside = lambda *a, **k: True
                ukf.stops_inside = trajectory.stops_inside
            try:
                t0 = time.process_time()
                tr = run_method(shot, "rts", {"seed": {"workers": 1},
                                              "ukf": {"q_dipole_select": "auto" if sel == "forced" else sel}})
            finally:
                trajectory.stops_inside = stops
                ukf.stops_inside = trajectory.stops_inside
            e = track_errors(shot, tr)
            print(f"{label} rts {sel}: rmse {e['pos_rmse_mm']:.3f} cov {e['pos_coverage95']:.3f} "
                  f"valid {e['n_valid']}/{e['n_region']} events {','.join(sorted(tr.events))} "
                  f"q_dipole {tr.info['q_dipole']:.3g} {time.process_time() - t0:.0f}s cpu "
                  f"load {os.getloadavg()[0]:.1f}", flush=True)


if __name__ == "__main__":
    main()
