"""rts with the coils' offsets as unknowns of the whole-trajectory smoother
against the offsets taken as exact, and against the first pass.

Variants of ``rts`` (all else the defaults):

- ``fixed``: the offsets as the channel analysis leaves them (a pre-trigger's
  means, or the first pass's graph estimates where no quiet pre-trigger
  measured them), taken as exact (``[ukf] smoother_offsets = "fixed"``, the
  previous default);
- ``variables``: the same starting offsets, and every coil's offset a
  shot-level unknown of the smoother's Gauss-Newton passes (the default);
- ``smoother only``: no first pass (``[health] offsets = "pretrigger"``),
  the smoother's unknowns with the wide ``[ukf] offset_prior`` alone (only
  where no pre-trigger measured the offsets; elsewhere it equals
  ``variables``).

Shots: hard-record shots (``hard_records.make_shot``) and the finite-magnet
eight-sensor shot (afrl_projectile_long8, cylinder source, the truth at the
magnetic centre as in ``finite_magnet.py``).  Figures over the samples
inside the array (``track_errors``).

    python benchmarks/smoother_offsets.py [--seeds 3]

Rows go to ``results/smoother_offsets.jsonl`` (a re-run skips rows there);
the table to ``results/smoother_offsets.md``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
import warnings
from pathlib import Path

import numpy as np
from provenance import commit as provenance_commit

sys.path.insert(0, str(Path(__file__).parent))

RESULTS = Path(__file__).parent / "results"
VARIANTS = {"fixed": {"ukf": {"smoother_offsets": "fixed"}}, "variables": {},
            "smoother only": {"health": {"offsets": "pretrigger"}}}
SHOTS = [("straight_yaw", "far", "clean", 0.001), ("straight_yaw", "far", "offsets", 0.001),
         ("straight_yaw", "late", "clean", 0.001), ("straight_yaw", "late", "offsets", 0.001),
         ("straight_yaw", "late", "all", 0.001), ("complex_manoeuvre", "late", "offsets", 0.001),
         ("straight_yaw", "late", "offsets", 0.01), ("afrl_projectile_long8", "far", "clean", 0.001)]


def shot_of(scen: str, start: str, fault: str, noise: float, seed: int):
    """The shot and the truth to score against."""
    import finite_magnet
    import hard_records

    from magfilter.scenario import load_scenario, simulate

    if scen == "afrl_projectile_long8":
        sc = load_scenario(scen)
        shot = simulate(sc, noise=noise, seed=sc.seed + 1000 * seed)
        return shot, dataclasses.replace(shot, truth=finite_magnet.magnetic_centre_truth(shot, sc)[0])
    shot = hard_records.make_shot(scen, start, fault, noise, seed)
    return shot, shot


def run_row(spec: tuple, seed: int, variant: str) -> dict:
    from magfilter.estimators import run_method
    from magfilter.evaluate import track_errors

    scen, start, fault, noise = spec
    shot, ev = shot_of(scen, start, fault, noise, seed)
    cfg = json.loads(json.dumps(VARIANTS[variant]))
    if scen == "afrl_projectile_long8":
        cfg["model"] = {"source": "cylinder"}
    row = {"scenario": scen, "start": start, "faults": fault, "noise": noise, "seed": seed, "variant": variant}
    t0 = time.process_time()
    try:
        tr = run_method(shot, "rts", cfg)
        e = track_errors(ev, tr)
        row.update(rmse_mm=e.get("pos_rmse_mm", np.nan), coverage=e.get("pos_coverage95", np.nan),
                   offsets=str(tr.info.get("auto_offsets", "")), smoother=str(tr.info.get("auto_smoother_offsets", "")))
    except Exception as ex:          # a failure is a result: the table says so
        row["error"] = f"{type(ex).__name__}: {ex}"
    row["cpu_s"] = time.process_time() - t0
    return row


def _label(r: dict) -> str:
    """A row's column: its variant, with the commit where it is not the
    latest run of that variant (an earlier version of the code)."""
    return r["variant"] + (f" @{r['commit']}" if r.get("superseded") else "")


def table(rows: list[dict]) -> str:
    groups: dict = {}
    for r in rows:
        groups.setdefault((r["scenario"], r["start"], r["faults"], r["noise"]), {}).setdefault(_label(r), []).append(r)
    labels = sorted({_label(r) for r in rows}, key=lambda v: (list(VARIANTS).index(v.split(" @")[0]), " @" in v, v))
    head = "| scenario | start | faults | noise | seeds | " + " | ".join(
        f"{v}: RMSE mm / coverage" for v in labels) + " | CPU s (fixed / variables) |"
    lines = [head, "|---|---|---|---|---|" + "---|" * len(labels) + "---|"]
    for key in SHOTS:
        g = groups.get(key)
        if not g:
            continue
        cells = []
        for v in labels:
            ok = [r for r in g.get(v, []) if "error" not in r]
            bad = len(g.get(v, [])) - len(ok)
            cells.append("not run" if v not in g else
                         f"{np.median([r['rmse_mm'] for r in ok]):.3g} / {np.median([r['coverage'] for r in ok]):.2f}"
                         + (f" ({bad} failed)" if bad else "") if ok else f"{bad} failed")
        cpu = " / ".join(f"{np.median([r['cpu_s'] for r in g[v]]):.1f}" if v in g else "-" for v in ("fixed", "variables"))
        n = max(len(x) for x in g.values())
        lines.append(f"| {key[0]} | {key[1]} | {key[2]} | {key[3]:g} | {n} | " + " | ".join(cells) + f" | {cpu} |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--variants", default=",".join(VARIANTS))
    ap.add_argument("--starts", default="far,late", help="only the shots with these starts")
    ap.add_argument("--supersede", default="", help="variants whose rows from other commits are kept as "
                                                    "'before' columns and run again on this one")
    ap.add_argument("--commit", default="", help="the commit to record (run from an exported tree)")
    ap.add_argument("--table-only", action="store_true")
    a = ap.parse_args()
    warnings.simplefilter("ignore")
    store = RESULTS / "smoother_offsets.jsonl"
    rows = [json.loads(ln) for ln in store.read_text().splitlines()] if store.exists() else []
    commit = a.commit or provenance_commit()
    again = set(filter(None, a.supersede.split(",")))
    for r in rows:
        if r["variant"] in again and r.get("commit") != commit and r["start"] in a.starts.split(","):
            r["superseded"] = True
    if again:
        store.write_text("".join(json.dumps(r, default=float) + "\n" for r in rows))
    have = {(r["scenario"], r["start"], r["faults"], r["noise"], r["seed"], r["variant"]) for r in rows
            if not r.get("superseded")}
    if not a.table_only:
        with store.open("a") as fh:
            for seed in range(a.seeds):
                for spec in (x for x in SHOTS if x[1] in a.starts.split(",")):
                    for v in a.variants.split(","):
                        # where a pre-trigger measured the offsets, "smoother only" is "variables"
                        if v == "smoother only" and spec[1] == "far":
                            continue
                        if (*spec, seed, v) in have:
                            continue
                        r = run_row(spec, seed, v)
                        r.update(commit=commit, load=os.getloadavg()[0])
                        fh.write(json.dumps(r, default=float) + "\n")
                        fh.flush()
                        rows.append(r)
                        print(r, flush=True)
    commits = sorted({r.get("commit", "?") for r in rows})
    loads = [r["load"] for r in rows if "load" in r]
    text = table(rows)
    print(text)
    notes = RESULTS / "smoother_offsets_notes.md"
    (RESULTS / "smoother_offsets.md").write_text(
        "# rts: offsets as unknowns of the smoother, taken as exact, or from the first pass\n\n"
        "Written by `benchmarks/smoother_offsets.py` (its docstring defines the variants and shots). "
        "Medians over seeds of the position RMSE and 95 % coverage inside the array. "
        f"Commit(s): {', '.join(commits)}; machine: the shared 2-core machine, load average "
        f"{min(loads, default=np.nan):.1f}-{max(loads, default=np.nan):.1f} while the rows ran (CPU seconds "
        "per rts run, indicative). `smoother only` is not run on far starts (a pre-trigger measured the "
        "offsets there: it is `variables`). A column marked `@commit` holds rows of an earlier version "
        "of the code (kept to show what moved).\n\n"
        + (notes.read_text() + "\n" if notes.exists() else "") + text + "\n")


if __name__ == "__main__":
    main()
