"""``[ukf] consider_start``: "zero" (the consider term from none at the
batch start, as before session 19) against "window" (from the start's own
sensitivity to the offsets it was fitted about) on hard_records' shots, in
one process, the same shot for both: per row the position RMSE, 95 %
coverage and valid fraction of each, whether the states are bit-identical
(the term widens only the published covariances) and the median ratio of
the position std (window / zero) over the array samples.

    python benchmarks/consider_start_ab.py [--methods ukf,fixedlag] [--config JSON]
        scenario:start:fault:noise:seed ...   (or --grid NOISE: the four scenarios, far and late, clean, seeds 0-2)
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
import warnings

import numpy as np
from provenance import commit as provenance_commit

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from hard_records import make_shot


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("cells", nargs="*")
    ap.add_argument("--methods", default="ukf,fixedlag")
    ap.add_argument("--config", default="{}")
    ap.add_argument("--grid", type=float, default=None)
    ap.add_argument("--seeds", default="0-2")
    args = ap.parse_args()
    from magfilter.estimators import run_method
    from magfilter.evaluate import array_region, track_errors

    warnings.simplefilter("ignore")
    cells = list(args.cells)
    if args.grid is not None:
        a, b = (int(v) for v in args.seeds.split("-"))
        cells += [f"{s}:{st}:clean:{args.grid:g}:{k}" for s in ("straight_yaw", "complex_manoeuvre", "sand_target",
                                                                 "tumbling")
                  for st in ("far", "late") for k in range(a, b + 1)]
    print(f"commit {provenance_commit()}; config {args.config}; load {os.getloadavg()[0]:.1f}\n")
    print("| cell | method | RMSE mm zero -> window | coverage | valid | same state | position std ratio (median) "
          "| s |")
    print("|---|---|---|---|---|---|---|---|")
    for cell in cells:
        scen, start, fault, noise, seed = cell.split(":")
        shot = make_shot(scen, start, fault, float(noise), int(seed))
        region = array_region(shot)
        for m in args.methods.split(","):
            out = []
            for mode in ("zero", "window"):
                cfg = json.loads(args.config)
                cfg.setdefault("seed", {})["workers"] = 1
                cfg.setdefault("ukf", {})["consider_start"] = mode
                t0 = time.perf_counter()
                tr = run_method(shot, m, cfg)
                out.append((tr, track_errors(shot, tr), time.perf_counter() - t0))
            (ta, ea, sa), (tb, eb, sb) = out
            same = np.array_equal(ta.state, tb.state, equal_nan=True) and np.array_equal(ta.valid, tb.valid)
            ok = region & ta.valid & tb.valid
            sd = lambda t: np.sqrt(np.trace(t.covariance[ok][:, :3, :3], axis1=1, axis2=2))  # noqa: E731
            ratio = float(np.median(sd(tb) / sd(ta))) if ok.any() else np.nan
            f = lambda e, k, d: f"{e.get(k, np.nan):.{d}f}"  # noqa: E731
            va = ea["n_valid"] / max(ea["n_region"], 1)
            vb = eb["n_valid"] / max(eb["n_region"], 1)
            print(f"| {scen} {start} {fault} {noise} s{seed} | {m} | {f(ea, 'pos_rmse_mm', 4)} -> "
                  f"{f(eb, 'pos_rmse_mm', 4)} | {f(ea, 'pos_coverage95', 3)} -> {f(eb, 'pos_coverage95', 3)} | "
                  f"{va:.2f} -> {vb:.2f} | {'yes' if same else 'no'} | {ratio:.3f} | {sa:.1f} / {sb:.1f} |",
                  flush=True)


if __name__ == "__main__":
    main()
