"""Which hard_records rows the batch start's far-field refit moves (session 18,
``BatchStart._far_field_refit``: refit where the far field a quiet
pre-trigger held exceeds its mean's own error ``noise / sqrt(n)``, also on
the whole-record scan; an accepted attempt refused where the refit is not
accepted).  Per cell (``scenario:fault:noise:seed[:start]``, start ``late``
unless given) and method, the row's figures as ``hard_records.py`` gives
them (position RMSE, 95 % coverage, valid fraction in the array, start
sample) and the refit's events in the run: ``calls`` (accepted attempts on
a quiet pre-trigger's offsets), ``new`` (calls where the far field is over
its mean's error but not over one sample's noise on the Tracker's start, or
over its mean's error on the whole-record scan: the previous code made no
refit there) and ``refused`` (attempts refused).  A row with no ``new`` and
no ``refused`` event runs the previous code's path.  Runs with whichever
``magfilter`` is imported (so the previous commit's tree gives its rows).

    python benchmarks/far_refit_screen.py CELL ... [--methods ukf,fixedlag] [--jsonl FILE] [--grid NOISE]

``--grid NOISE``: every built-in hard_records cell at that noise (scenarios of
``hard_records.py``'s default list, far and late, its three faults, seeds 0-2).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import sys
import time
import warnings

import numpy as np
from provenance import commit as provenance_commit

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from hard_records import FAULTS, cell_shots

EVENTS = {"calls": 0, "new": 0, "refused": 0}


def watch() -> None:
    """Wrap ``BatchStart._far_field_refit`` to count its events (:data:`EVENTS`)."""
    from magfilter.estimators import trajectory
    from magfilter.preprocess import far_field_held, far_field_offsets

    orig = trajectory.BatchStart._far_field_refit

    def watched(self, shot, ch, end, lo, got):
        EVENTS["calls"] += 1
        cff = far_field_offsets(shot, ch, got[0][0], got[0][1])
        over = 0.0
        if cff.far_field_V is not None:
            over = float(np.max(np.abs(np.nan_to_num(cff.far_field_V)) * np.sqrt(max(int(ch.n_pretrigger), 1))
                                / ch.noise))
        if over > 1.0 and (not self.offsets or far_field_held(cff) <= 1.0):
            EVENTS["new"] += 1
        out = orig(self, shot, ch, end, lo, got)
        if out is None:
            EVENTS["refused"] += 1
        return out

    trajectory.BatchStart._far_field_refit = watched
    attempt = trajectory.BatchStart.attempt
    if "self.offsets and self.cfg.health.offsets" in open(trajectory.__file__).read():
        # the previous code: the whole-record scan made no refit at all; count where this one would
        def counted(self, shot, ch, end, first=None):
            got = attempt(self, shot, ch, end, first)
            if (got is not None and not self.offsets and ch.offset_kind == "pretrigger" and ch.offsets_exact
                    and self.cfg.health.offsets == "auto"):
                cff = far_field_offsets(shot, ch, got[0][0], got[0][1])
                EVENTS["calls"] += 1
                if cff.far_field_V is not None and np.max(np.abs(np.nan_to_num(cff.far_field_V)) * np.sqrt(
                        max(int(ch.n_pretrigger), 1)) / ch.noise) > 1.0:
                    EVENTS["new"] += 1
            return got

        trajectory.BatchStart.attempt = counted


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("cells", nargs="*")
    ap.add_argument("--methods", default="ukf,fixedlag")
    ap.add_argument("--jsonl", default=None)
    ap.add_argument("--grid", type=float, default=None)
    args = ap.parse_args()
    from magfilter.estimators import run_method
    from magfilter.evaluate import track_errors

    warnings.simplefilter("ignore")
    cells = list(args.cells)
    if args.grid is not None:
        cells += [f"{s}:{f}:{args.grid:g}:{seed}:{st}" for s in ("straight_yaw", "sand_target", "tumbling",
                                                                 "complex_manoeuvre")
                  for st in ("far", "late") for f in FAULTS for seed in range(3)]
    watch()
    print(f"commit {provenance_commit()}; load {os.getloadavg()[0]:.1f}\n")
    print("| cell | method | RMSE mm | coverage | valid | start | refit calls / new / refused | s |")
    print("|---|---|---|---|---|---|---|---|")
    out = open(args.jsonl, "a") if args.jsonl else None
    for label, shot in cell_shots(cells):
        for m in args.methods.split(","):
            for k in EVENTS:
                EVENTS[k] = 0
            t0 = time.perf_counter()
            tr = run_method(shot, m, {"seed": {"workers": 1}})
            e = track_errors(shot, tr)
            k = re.search(r"start at sample (\d+)", str(tr.info.get("auto_init", "")))
            row = {"cell": label, "method": m, "rmse_mm": e.get("pos_rmse_mm", np.nan),
                   "coverage": e.get("pos_coverage95", np.nan), "valid": e["n_valid"] / max(e["n_region"], 1),
                   "start": int(k.group(1)) if k else tr.info.get("init_sample"), **EVENTS,
                   "seconds": time.perf_counter() - t0, "commit": provenance_commit()}
            print(f"| {label} | {m} | {row['rmse_mm']:.4g} | {row['coverage']:.3f} | {row['valid']:.2f} | "
                  f"{row['start']} | {row['calls']} / {row['new']} / {row['refused']} | {row['seconds']:.1f} |",
                  flush=True)
            if out:
                out.write(json.dumps(row) + "\n")
                out.flush()


if __name__ == "__main__":
    main()
