"""The causal filters' start on hard records (issue 11 item 6, issue 12):
``ukf`` and ``fixedlag`` with the batch start (``[seed] start = "batch"``,
the default) beside the pointwise seed (``"pointwise"``, the previous
default), on the shots of ``hard_records.py`` (its :func:`make_shot`):
scenario x {far: the scenario's own start with its pre-trigger; late: 0.7 m
before the first coil plane, no pre-trigger} x noise, clean records.

Figures over the samples inside the array: the fraction that is valid (goal
>= 0.95), position RMSE, 95 % position coverage, the entry and exit events
present (goal: both), the start sample and what started the filter
(``init_source``), and the CPU seconds of the whole method.

    python benchmarks/causal_start.py [--scenarios straight_yaw,sand_target] [--noise 0,0.001,0.01]
        [--starts far,late] [--methods ukf,fixedlag] [--seeds 1]
"""

from __future__ import annotations

import argparse
import time
import warnings

import numpy as np
from hard_records import make_shot
from provenance import commit as provenance_commit

MODES = ("pointwise", "batch")


def run_one(shot, method: str, mode: str) -> dict:
    from magfilter.estimators import run_method
    from magfilter.evaluate import track_errors

    t0 = time.process_time()
    try:
        tr = run_method(shot, method, {"seed": {"workers": 1, "start": mode}})
    except Exception as ex:                     # a refused shot is a result here
        return {"error": f"{type(ex).__name__}: {ex}", "cpu": time.process_time() - t0}
    e = track_errors(shot, tr)
    return {"valid": e["n_valid"] / max(e["n_region"], 1), "rmse": e.get("pos_rmse_mm", np.nan),
            "cov": e.get("pos_coverage95", np.nan), "events": ",".join(sorted(tr.events)) or "none",
            "k0": tr.info.get("init_sample", -1), "source": tr.info.get("init_source", "?"),
            "cpu": time.process_time() - t0}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenarios", default="straight_yaw,sand_target")
    ap.add_argument("--noise", default="0,0.001,0.01")
    ap.add_argument("--starts", default="far,late")
    ap.add_argument("--methods", default="ukf,fixedlag")
    ap.add_argument("--seeds", type=int, default=1)
    a = ap.parse_args()
    warnings.simplefilter("ignore")
    commit = provenance_commit()
    print(f"commit {commit}; load average at the start {open('/proc/loadavg').read().split()[0]}\n")
    print("| scenario | start | noise | seed | method | start mode | valid in array | RMSE mm | 95 % coverage | "
          "events | start sample | started by | CPU s |\n|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for scen in a.scenarios.split(","):
        for start in a.starts.split(","):
            for noise in map(float, a.noise.split(",")):
                for seed in range(a.seeds):
                    shot = make_shot(scen, start, "clean", noise, seed)
                    for m in a.methods.split(","):
                        for mode in MODES:
                            r = run_one(shot, m, mode)
                            if "error" in r:
                                print(f"| {scen} | {start} | {noise:g} | {seed} | {m} | {mode} | error: "
                                      f"{r['error'][:80]} | | | | | | {r['cpu']:.1f} |", flush=True)
                                continue
                            print(f"| {scen} | {start} | {noise:g} | {seed} | {m} | {mode} | {r['valid']:.2f} | "
                                  f"{r['rmse']:.3f} | {r['cov']:.2f} | {r['events']} | {r['k0']} | {r['source']} | "
                                  f"{r['cpu']:.1f} |", flush=True)


if __name__ == "__main__":
    main()
