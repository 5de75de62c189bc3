"""Which hard_records rows the batch start's far-field refit moves (session 18,
``BatchStart._far_field_refit``: refit where the far field a quiet
pre-trigger held exceeds its mean's own error ``noise / sqrt(n)``, also on
the whole-record scan; an accepted attempt refused where the refit is not
accepted).  Per cell (``scenario:fault:noise:seed[:start]``, start ``late``
unless given) and method, the row's figures as ``hard_records.py`` gives
them (position RMSE, 95 % coverage, valid fraction in the array, start
sample) and the refit's events in the run: ``calls`` (accepted attempts on
a quiet pre-trigger's offsets), ``new`` (calls whose result is not the
previous code's: a refit taken, or an attempt refused, where the previous
code made none) and ``refused`` (attempts refused).  A row with no ``new``
event runs the previous code's path.  Method ``scan``: the whole-record
start alone (``trajectory.start_state`` on the analysed channels).  Runs with whichever
``magfilter`` is imported (so the previous commit's tree gives its rows).

    python benchmarks/far_refit_screen.py CELL ... [--methods ukf,fixedlag] [--jsonl FILE] [--grid NOISE]
        [--faults clean,offsets,all] [--ab]

``--grid NOISE``: every built-in hard_records cell at that noise (scenarios of
``hard_records.py``'s default list, far and late, ``--faults``, seeds 0-2).
``--ab``: each row run twice in the same process, first with the previous
refit (:func:`previous_refit`, aca9062's: the Tracker's start only, above one
sample's noise, the biased fit kept where the refit is not accepted), then
with the library's under ``[seed] far_refit = --far-refit`` (default
"mean", the opt-in rule; "sample", the library's default, must give
aca9062's tracks: column ``same``, the two tracks' state, covariance and
valid arrays equal bit for bit); each run makes its own channel analysis
(nothing shared).  The watch mode and ``scan`` also run under
``--far-refit``.  ``far/mean`` in the watch mode's table: the far field
the first fit's window held, in one sample's noise / in its mean's error
(``preprocess.far_field_held``), the largest over its calls.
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
from hard_records import FAULTS, cell_shots, make_shot

EVENTS = {"calls": 0, "new": 0, "refused": 0, "held": 0.0, "over_mean": 0.0}


def watch() -> None:
    """Wrap ``BatchStart._far_field_refit`` to count its events (:data:`EVENTS`): ``calls``; ``new``, where
    its result differs from the previous code's (:func:`previous_refit`: the whole-record scan made no refit,
    the Tracker's only above one sample's noise, the same way); ``refused``."""
    from magfilter.estimators import trajectory
    from magfilter.preprocess import far_field_held, far_field_offsets

    orig = trajectory.BatchStart._far_field_refit

    def watched(self, shot, ch, end, lo, got):
        EVENTS["calls"] += 1
        cff = far_field_offsets(shot, ch, got[0][0], got[0][1])
        EVENTS["held"] = max(EVENTS["held"], far_field_held(cff))
        EVENTS["over_mean"] = max(EVENTS["over_mean"], far_field_held(cff, per_mean=True))
        held = self.offsets and far_field_held(cff) > 1.0
        out = orig(self, shot, ch, end, lo, got)
        if out is None:
            EVENTS["refused"] += 1
        if not held and out is not got:
            EVENTS["new"] += 1
        return out

    trajectory.BatchStart._far_field_refit = watched


def previous_refit(self, shot, ch, end, lo, got):
    """aca9062's ``BatchStart._far_field_refit`` (and its call's condition: the Tracker's start only)."""
    from magfilter.estimators.trajectory import FAR_FIELD_REFITS
    from magfilter.preprocess import FAR_FIELD_HELD, far_field_held, far_field_offsets

    if not self.offsets:
        return got
    cff = far_field_offsets(shot, ch, got[0][0], got[0][1])
    if far_field_held(cff) <= FAR_FIELD_HELD:
        return got
    refits = 0
    for _ in range(FAR_FIELD_REFITS):
        again = self._solve_at(shot, cff, end, lo)
        if again is None:
            break
        got, refits = again, refits + 1
        new = far_field_offsets(shot, ch, got[0][0], got[0][1])
        if new.far_field_V is None:
            break
        moved = float(np.max(np.abs(new.far_field_V - cff.far_field_V) / ch.noise))
        cff = new
        if moved <= 0.1:
            break
    if refits:
        got[1]["auto_init"] += f"; fitted {refits} time(s) more (previous rule)"
    return got


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("cells", nargs="*")
    ap.add_argument("--methods", default="ukf,fixedlag")
    ap.add_argument("--jsonl", default=None)
    ap.add_argument("--grid", type=float, default=None)
    ap.add_argument("--faults", default=",".join(FAULTS))
    ap.add_argument("--ab", action="store_true")
    ap.add_argument("--far-refit", default="mean", choices=("sample", "mean"))
    args = ap.parse_args()
    conf = {"seed": {"workers": 1, "far_refit": args.far_refit}}
    from magfilter.estimators import run_method
    from magfilter.evaluate import track_errors

    warnings.simplefilter("ignore")
    cells = list(args.cells)
    if args.grid is not None:
        cells += [f"{s}:{f}:{args.grid:g}:{seed}:{st}" for s in ("straight_yaw", "sand_target", "tumbling",
                                                                 "complex_manoeuvre")
                  for st in ("far", "late") for f in args.faults.split(",") for seed in range(3)]
    if args.ab:
        ab(cells, args, conf)
        return
    watch()
    print(f"commit {provenance_commit()}; load {os.getloadavg()[0]:.1f}; far_refit {args.far_refit}\n")
    print("| cell | method | RMSE mm | coverage | valid | start | refit calls / new / refused | far / mean | s |")
    print("|---|---|---|---|---|---|---|---|---|")
    out = open(args.jsonl, "a") if args.jsonl else None
    for label, shot in cell_shots(cells):
        for m in args.methods.split(","):
            for k in EVENTS:
                EVENTS[k] = 0
            t0 = time.perf_counter()
            if m == "scan":
                # the whole-record start alone (start_state on the analysed channels): fixedlag's and rts's
                # rows are the previous code's where it makes no "new" event and the first pass, if any, runs
                # on channels that are not the pre-trigger's
                from magfilter.config import as_config
                from magfilter.estimators import trajectory
                from magfilter.health import channels_of

                cfg = as_config(conf)
                ch = channels_of(shot, cfg)
                k0 = trajectory.start_state(shot, ch, cfg)[0]
                print(f"| {label} | scan | | | | {k0} | {EVENTS['calls']} / {EVENTS['new']} / "
                      f"{EVENTS['refused']} | {EVENTS['held']:.2f} / {EVENTS['over_mean']:.2f} | "
                      f"{time.perf_counter() - t0:.1f} |", flush=True)
                if out:
                    out.write(json.dumps({"cell": label, "method": m, "start": k0, **EVENTS}) + "\n")
                continue
            tr = run_method(shot, m, conf)
            e = track_errors(shot, tr)
            k = re.search(r"start at sample (\d+)", str(tr.info.get("auto_init", "")))
            row = {"cell": label, "method": m, "rmse_mm": e.get("pos_rmse_mm", np.nan),
                   "coverage": e.get("pos_coverage95", np.nan), "valid": e["n_valid"] / max(e["n_region"], 1),
                   "start": int(k.group(1)) if k else tr.info.get("init_sample"), **EVENTS,
                   "seconds": time.perf_counter() - t0, "commit": provenance_commit()}
            print(f"| {label} | {m} | {row['rmse_mm']:.4g} | {row['coverage']:.3f} | {row['valid']:.2f} | "
                  f"{row['start']} | {row['calls']} / {row['new']} / {row['refused']} | {row['held']:.2f} / "
                  f"{row['over_mean']:.2f} | {row['seconds']:.1f} |",
                  flush=True)
            if out:
                out.write(json.dumps(row) + "\n")
                out.flush()


def ab(cells: list[str], args, conf: dict) -> None:
    """``--ab``: previous refit, then the library's, on each row (see the module docstring)."""
    from magfilter.estimators import run_method, trajectory
    from magfilter.evaluate import track_errors

    current = trajectory.BatchStart._far_field_refit
    print(f"commit {provenance_commit()}; load {os.getloadavg()[0]:.1f}; previous -> this refit "
          f"(far_refit {args.far_refit})\n")
    print("| cell | method | RMSE mm previous -> this | change | coverage | valid | start | same | s |")
    print("|---|---|---|---|---|---|---|---|---|")
    out = open(args.jsonl, "a") if args.jsonl else None
    for cell in cells:
        scen, fault, noise, seed, *rest = cell.split(":")
        start = rest[0] if rest else "late"
        shot = make_shot(scen, start, fault, float(noise), int(seed))
        for m in args.methods.split(","):
            got, tracks = [], []
            for fn, c in ((previous_refit, {"seed": {"workers": 1}}), (current, conf)):
                trajectory.BatchStart._far_field_refit = fn
                t0 = time.perf_counter()
                tr = run_method(shot, m, c)
                tracks.append(tr)
                e = track_errors(shot, tr)
                k = re.search(r"start at sample (\d+)", str(tr.info.get("auto_init", "")))
                got.append({"rmse_mm": e.get("pos_rmse_mm", np.nan), "coverage": e.get("pos_coverage95", np.nan),
                            "valid": e["n_valid"] / max(e["n_region"], 1),
                            "start": int(k.group(1)) if k else tr.info.get("init_sample"),
                            "seconds": time.perf_counter() - t0})
            trajectory.BatchStart._far_field_refit = current
            a, b = got
            same = all(np.array_equal(getattr(tracks[0], f), getattr(tracks[1], f), equal_nan=True)
                       for f in ("state", "covariance", "valid"))
            b["same"] = same
            ch = 100.0 * (b["rmse_mm"] / a["rmse_mm"] - 1.0)
            print(f"| {scen} {start} {fault} {noise} s{seed} | {m} | {a['rmse_mm']:.4g} -> {b['rmse_mm']:.4g} | "
                  f"{ch:+.1f} % | {a['coverage']:.3f} -> {b['coverage']:.3f} | {a['valid']:.2f} -> {b['valid']:.2f} | "
                  f"{a['start']} -> {b['start']} | {'yes' if same else 'no'} | {a['seconds']:.1f} / {b['seconds']:.1f} |",
                  flush=True)
            if out:
                out.write(json.dumps({"cell": cell, "method": m, "previous": a, "this": b,
                                      "commit": provenance_commit()}) + "\n")
                out.flush()


if __name__ == "__main__":
    main()
