"""The model-error floor ``[model] model_error`` (each channel's variance
``sigma^2 + (model_error V)^2``): which default.

Each shot (built-in scenario, noise, seed; the scenario's own far start with
its pre-trigger) is simulated once and every method runs on it with every
value.  Figures over the samples inside the array: position RMSE and 95 %
position coverage; medians over seeds.  The rule that decides the default
(printed with the table): a value replaces 0 when, on every row (scenario x
noise x method), its median RMSE is at most 5 % above that with 0, and it
brings the coverage closer to 0.95 on average over the rows.

    python benchmarks/model_error.py [--scenarios a,b] [--noise 0.001,0.01]
        [--values 0,0.001,0.003] [--methods rts,graph,ukf] [--seeds 3] [--budget MIN]

Rows go to ``results/model_error.jsonl`` (a re-run skips rows there); the
table to ``results/model_error.md``.
"""

from __future__ import annotations

import argparse
import json
import os
import time
import warnings
from pathlib import Path

import numpy as np
from provenance import commit as provenance_commit

RESULTS = Path(__file__).parent / "results"


def run_shot(scen: str, noise: float, seed: int, values: list[float], methods: list[str]) -> list[dict]:
    from magfilter.estimators import run_method
    from magfilter.evaluate import track_errors
    from magfilter.scenario import load_scenario, simulate

    sc = load_scenario(scen)
    shot = simulate(sc, noise=noise, seed=sc.seed + 1000 * seed)
    rows = []
    for v in values:
        for m in methods:
            row = {"scenario": scen, "noise": noise, "seed": seed, "model_error": v, "method": m}
            t0 = time.process_time()
            try:
                tr = run_method(shot, m, {"model": {"model_error": v}})
                e = track_errors(shot, tr)
                row.update(rmse_mm=e.get("pos_rmse_mm", np.nan), coverage=e.get("pos_coverage95", np.nan))
            except Exception as ex:       # a failure is a result: the table counts it
                row["error"] = f"{type(ex).__name__}: {ex}"
            row["cpu_s"] = time.process_time() - t0
            rows.append(row)
    return rows


def summarise(rows: list[dict], values: list[float]) -> tuple[str, str]:
    """The table (medians over seeds) and the rule's verdict."""
    groups: dict = {}
    for r in rows:
        groups.setdefault((r["scenario"], r["noise"], r["method"]), {}).setdefault(r["model_error"], []).append(r)
    lines = ["| scenario | noise | method | seeds | " + " | ".join(f"model_error {v:g}: RMSE mm / cov" for v in values)
             + " |", "|---|---|---|---|" + "---|" * len(values)]
    worst = dict.fromkeys(values, 1.0)
    gap = {v: [] for v in values}
    complete = 0
    for key in sorted(groups):
        g = groups[key]
        med = {}
        cells = []
        for v in values:
            ok = [r for r in g.get(v, []) if "error" not in r and np.isfinite(r.get("rmse_mm", np.nan))]
            if ok:
                med[v] = (np.median([r["rmse_mm"] for r in ok]), np.median([r["coverage"] for r in ok]))
                cells.append(f"{med[v][0]:.3g} / {med[v][1]:.2f}")
            else:
                cells.append("not run" if v not in g else f"{len(g[v])} failed")
        n = min(len(g.get(v, [])) for v in values)
        lines.append(f"| {key[0]} | {key[1]:g} | {key[2]} | {n} | " + " | ".join(cells) + " |")
        if len(med) == len(values) and values[0] in med:
            complete += 1
            for v in values:
                worst[v] = max(worst[v], med[v][0] / max(med[values[0]][0], 1e-300))
                gap[v].append(abs(med[v][1] - 0.95))
    verdict = [f"Rows with every value: {complete}."]
    best = values[0]
    for v in values[1:]:
        if not gap[v]:
            continue
        g0, gv = float(np.mean(gap[values[0]])), float(np.mean(gap[v]))
        ok = worst[v] <= 1.05 and gv < g0
        verdict.append(f"model_error {v:g}: worst RMSE ratio to {values[0]:g} {worst[v]:.3f}, mean |coverage - 0.95| "
                       f"{gv:.3f} against {g0:.3f}: {'passes' if ok else 'fails'} the rule.")
        if ok and (best == values[0] or gv < float(np.mean(gap[best]))):
            best = v
    verdict.append(f"By the rule on the rows that ran, the default would be {best:g} (config.py holds the one adopted).")
    return "\n".join(lines), " ".join(verdict)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenarios", default="straight_yaw,complex_manoeuvre,sand_target,tumbling")
    ap.add_argument("--noise", default="0.001,0.01")
    ap.add_argument("--values", default="0,0.001,0.003")
    ap.add_argument("--methods", default="rts,graph,ukf")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--budget", type=float, default=np.inf, help="minutes: launch no shot after this")
    ap.add_argument("--commit", default="", help="the commit to record (run from an exported tree)")
    ap.add_argument("--table-only", action="store_true")
    a = ap.parse_args()
    warnings.simplefilter("ignore")
    values = [float(v) for v in a.values.split(",")]
    methods = a.methods.split(",")
    store = RESULTS / "model_error.jsonl"
    rows = [json.loads(ln) for ln in store.read_text().splitlines()] if store.exists() else []
    have = {(r["scenario"], r["noise"], r["seed"]) for r in rows}
    commit = a.commit or provenance_commit()
    t_end = time.monotonic() + 60.0 * a.budget
    if not a.table_only:
        with store.open("a") as fh:
            # seed outermost: a budget that runs out leaves whole seeds missing, not scenarios
            for seed in range(a.seeds):
                for scen in a.scenarios.split(","):
                    for noise in map(float, a.noise.split(",")):
                        if (scen, noise, seed) in have or time.monotonic() > t_end:
                            continue
                        for r in run_shot(scen, noise, seed, values, methods):
                            r.update(commit=commit, load=os.getloadavg()[0])
                            fh.write(json.dumps(r, default=float) + "\n")
                            rows.append(r)
                            print(r, flush=True)
                        fh.flush()
    text, verdict = summarise(rows, values)
    print(text + "\n\n" + verdict)
    commits = sorted({r.get("commit", "?") for r in rows})
    loads = [r["load"] for r in rows if "load" in r]
    seeds = sorted({r["seed"] for r in rows})
    notes = RESULTS / "model_error_notes.md"
    (RESULTS / "model_error.md").write_text(
        "# Model-error floor: which default\n\nWritten by `benchmarks/model_error.py` (its docstring gives the "
        "shots and the rule). Medians over seeds "
        f"({', '.join(map(str, seeds))}) of the position RMSE and 95 % coverage inside the array. Commit(s): "
        f"{', '.join(commits)}; machine: the shared 2-core machine, load average "
        f"{min(loads, default=np.nan):.1f}-{max(loads, default=np.nan):.1f}. `ukf` is the causal filter on "
        "the start of that commit (the seed helper is changing it in parallel).\n\n"
        + (notes.read_text() + "\n" if notes.exists() else "") + text + "\n\n**Rule:** " + verdict + "\n")


if __name__ == "__main__":
    main()
