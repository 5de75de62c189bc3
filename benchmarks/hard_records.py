"""Hard records: every method on shots that are not ideal.

Grid: scenario x start {far: the scenario's own start, 3.5 m before the
array, with its natural pre-trigger; late: 0.7 m before the first coil
plane, no pre-trigger} x faults {clean; offsets (per-coil DC offsets, std
0.2 % of the largest peak-to-peak); all (offsets + one dead coil + 20 spikes
of 5 % + a 20-sample NaN gap)} x noise x method x seed.  Figures over the
samples inside the array: position RMSE, 95 % position coverage and the
fraction of those samples that are valid.

    python benchmarks/hard_records.py [--scenarios a,b] [--noise 0,0.001,0.01]
        [--methods ukf,rts,graph,fixedlag,pointwise] [--seeds 1] [--workers 2]

Rows are appended to ``results/hard_records.jsonl`` as they finish (a
re-run skips rows already there); the table goes to ``results/hard_records.md``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
import warnings
from multiprocessing import Pool
from pathlib import Path

import numpy as np

RESULTS = Path(__file__).parent / "results"
STARTS = {"far": {}, "late": {"start_distance": 0.7, "pretrigger": 0}}
FAULTS = {"clean": {}, "offsets": {"offsets": 0.002},
          "all": {"offsets": 0.002, "dead": ("s2y",), "spikes": 20, "spike_height": 0.05, "nan_gap": 20}}


def run_one(job: tuple) -> list[dict]:
    from magfilter.estimators import run_method
    from magfilter.evaluate import track_errors
    from magfilter.scenario import load_scenario, simulate

    scen, start, fault, noise, seed, methods = job
    warnings.simplefilter("ignore")
    sc = dataclasses.replace(load_scenario(scen), **STARTS[start], **FAULTS[fault])
    shot = simulate(sc, noise=noise, seed=sc.seed + 1000 * seed)
    rows = []
    for m in methods:
        row = {"scenario": scen, "start": start, "faults": fault, "noise": noise, "seed": seed, "method": m}
        t0 = time.perf_counter()
        try:
            tr = run_method(shot, m, {"seed": {"workers": 1}})   # pool workers may not fork
            e = track_errors(shot, tr)
            row.update({"rmse_mm": e.get("pos_rmse_mm", np.nan), "coverage": e.get("pos_coverage95", np.nan),
                        "valid_frac": e["n_valid"] / max(e["n_region"], 1),
                        "events": ",".join(sorted(tr.events)),
                        "auto": "; ".join(f"{k}={v}" for k, v in tr.info.items() if k.startswith("auto_")
                                          and np.ndim(v) == 0)})
        except Exception as ex:
            row.update({"error": f"{type(ex).__name__}: {ex}"})
        row["seconds"] = time.perf_counter() - t0
        rows.append(row)
    return rows


def table(rows: list[dict]) -> str:
    groups: dict = {}
    for r in rows:
        groups.setdefault((r["scenario"], r["start"], r["faults"], r["noise"], r["method"]), []).append(r)
    lines = ["| scenario | start | faults | noise | method | seeds | RMSE mm (median) | 95 % coverage | "
             "valid in array | errors |", "|---|---|---|---|---|---|---|---|---|---|"]
    for key in sorted(groups, key=lambda k: (k[0], k[1], list(FAULTS).index(k[2]), k[3], k[4])):
        g = groups[key]
        ok = [r for r in g if "error" not in r]
        f = lambda name: np.nanmedian([r[name] for r in ok]) if ok else np.nan  # noqa: E731
        lines.append(f"| {key[0]} | {key[1]} | {key[2]} | {key[3]:g} | {key[4]} | {len(g)} | {f('rmse_mm'):.3g} | "
                     f"{f('coverage'):.2f} | {f('valid_frac'):.2f} | {len(g) - len(ok)} |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenarios", default="straight_yaw,complex_manoeuvre,sand_target,tumbling")
    ap.add_argument("--noise", default="0,0.001,0.01")
    ap.add_argument("--methods", default="ukf,rts,graph,fixedlag,pointwise,twosample,polynomial")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--starts", default=",".join(STARTS))
    ap.add_argument("--table-only", action="store_true")
    a = ap.parse_args()
    RESULTS.mkdir(exist_ok=True)
    store = RESULTS / "hard_records.jsonl"
    done = [json.loads(ln) for ln in store.read_text().splitlines()] if store.exists() else []
    have = {(r["scenario"], r["start"], r["faults"], r["noise"], r["seed"], r["method"]) for r in done}
    methods = a.methods.split(",")
    jobs = []
    for scen in a.scenarios.split(","):
        for noise in map(float, a.noise.split(",")):
            for start in a.starts.split(","):
                for fault in FAULTS:
                    for seed in range(a.seeds):
                        todo = tuple(m for m in methods if (scen, start, fault, noise, seed, m) not in have)
                        if todo:
                            jobs.append((scen, start, fault, noise, seed, todo))
    if not a.table_only and jobs:
        with Pool(a.workers) as pool, store.open("a") as fh:
            for rows in pool.imap_unordered(run_one, jobs):
                for r in rows:
                    fh.write(json.dumps(r, default=float) + "\n")
                    fh.flush()
                    done.append(r)
    text = table(done)
    print(text)
    notes = RESULTS / "hard_records_notes.md"
    (RESULTS / "hard_records.md").write_text(
        "# Hard records\n\nWritten by `benchmarks/hard_records.py` (see its docstring for the grid's meaning). "
        "Figures over the samples inside the array; the RMSE and coverage are medians over seeds.\n\n"
        + (notes.read_text() + "\n" if notes.exists() else "") + text + "\n")


if __name__ == "__main__":
    main()
