"""The cut after the signal by rule: ``signal_cut`` ``"strong"`` (after
the last sample over ``trajectory.STRONG`` deviations) against ``"left"`` (no
earlier than the RTS track's exit from the array, :func:`trajectory.signal_cut`).

Runs each method on hard_records' shots with each rule in turn (the
``[ukf] signal_cut`` and ``[graph] signal_cut`` options, both set to the
rule; ``trajectory.LEFT_STD``, a module constant signal_cut reads at call time,
for ``left:S``) and prints RMSE, coverage, valid fraction, events and the
first sample the cut leaves out (``-`` for none) over the samples inside
the array (:func:`magfilter.evaluate.track_errors`), one line per shot and
rule, after a header with the library's commit, the load and the cells
(scenario, faults, noise, seed, start).

Usage: ``python benchmarks/cut_rule.py RULES METHODS CELL...`` with RULES
like ``strong,left:2`` (``left:S``: ``trajectory.LEFT_STD = S``), METHODS like
``graph,rts`` and each CELL ``scenario:faults:noise:seed`` (the late start)
or ``scenario:faults:noise:seed:start``, e.g.
``python benchmarks/cut_rule.py strong,left:2 graph sand_target:clean:0.01:0``.
"""

import os
import re
import sys
import time
import warnings
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))

import hard_records as hr
from provenance import commit

from magfilter.estimators import run_method, trajectory
from magfilter.evaluate import track_errors


def cut_sample(info: dict) -> str:
    """The first sample the cut after the signal leaves out, from the track's
    ``auto_graph_after_signal`` / ``auto_smoother_after_signal`` text."""
    said = info.get("auto_graph_after_signal", info.get("auto_smoother_after_signal", ""))
    m = re.search(r"from sample (\d+)", str(said))
    return m.group(1) if m else "-"


def main() -> None:
    warnings.simplefilter("ignore")
    rules = sys.argv[1].split(",")
    methods = sys.argv[2].split(",")
    default = trajectory.LEFT_STD
    print(f"# benchmarks/cut_rule.py {' '.join(sys.argv[1:])}: library {commit()}, load "
          f"{os.getloadavg()[0]:.1f} at {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}", flush=True)
    for label, shot in hr.cell_shots(sys.argv[3:]):
        for m in methods:
            for rule in rules:
                name, *arg = rule.split(":")
                trajectory.LEFT_STD = float(arg[0]) if arg else default
                t0 = time.perf_counter()
                tr = run_method(shot, m, {"seed": {"workers": 1}, "ukf": {"signal_cut": name},
                                          "graph": {"signal_cut": name}})
                e = track_errors(shot, tr)
                print(f"{label} {m} {rule}: rmse {e['pos_rmse_mm']:.3f} "
                      f"cov {e['pos_coverage95']:.3f} valid {e['n_valid']}/{e['n_region']} "
                      f"events {','.join(sorted(tr.events))} cut {cut_sample(tr.info)} "
                      f"{time.perf_counter() - t0:.0f}s load {os.getloadavg()[0]:.1f}", flush=True)
            trajectory.LEFT_STD = default


if __name__ == "__main__":
    main()
