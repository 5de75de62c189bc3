"""The causal check of the batch start's offsets (session 15, branch s15causal): a running filter
(``magfilter stream``) with the offsets as states, its start's offsets checked at looks 64 x 2^j samples
after the start (``offset_states.CausalStartCheck``), against no check and against the whole-record check.

Each shot of ``hard_records.py``'s grid (late start, no pre-trigger) is tracked by ``track --method ukf``'s
whole-record run (``[ukf] offset_states`` as ``--states``, default ``auto``: on where the offsets are a batch
start's estimates, the same starts as the whole-record check's) with ``start_offsets_check`` = ``causal`` (the
stream's check: the Tracker over the record without reading ahead, to the bit what ``Tracker.step`` sample by
sample gives), ``off`` (no check) and ``auto`` (the whole-record run's check, which reads the record after the
start). Printed per shot: position
RMSE and 95 % coverage over the samples inside the array, and what the check found. Rows go to
``results/stream_start_check.jsonl``.

Usage: ``python benchmarks/stream_start_check.py [--scenarios a,b] [--faults offsets,all] [--noise 0.001,0.01]
[--seeds 6] [--checks causal,off,auto]``
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
import warnings
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from hard_records import make_shot
from provenance import commit as provenance_commit

from magfilter.estimators import run_method
from magfilter.evaluate import track_errors

RESULTS = Path(__file__).resolve().parent / "results"


def one(scen: str, fault: str, noise: float, seed: int, check: str, states: str = "auto", start: str = "late") -> dict:
    """One shot, one check mode: RMSE mm, coverage, the check's and the states' words and figures."""
    shot = make_shot(scen, start, fault, noise, seed)
    t0 = time.process_time()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        tr = run_method(shot, "ukf", {"ukf": {"offset_states": states, "start_offsets_check": check},
                                      "seed": {"workers": 1}})
    e = track_errors(shot, tr)
    info = tr.info
    return {"scenario": scen, "start": start, "faults": fault, "noise": noise, "seed": seed, "check": check, "states": states,
            "rmse_mm": e.get("pos_rmse_mm", np.nan), "coverage": e.get("pos_coverage95", np.nan),
            "said": str(info.get("auto_start_offsets_check", "")),
            "states_said": str(info.get("auto_offset_states", "")), "init_sample": int(info.get("init_sample", -1)),
            "p": float(info.get("start_offsets_check_p", np.nan)),
            "widened": float(info.get("start_offsets_widened", np.nan)), "samples": int(shot.n_samples),
            "cpu_s": time.process_time() - t0}


def side_by_side(rows: list[dict], commit: str) -> str:
    """The rows of ``commit``, one line a shot (scenario, record start, faults, noise, seed, ``[ukf]
    offset_states``; rows written before the ``start`` key are ``late``): RMSE mm / coverage with no check, the
    causal check (and where its first failing look was, samples after the start) and the whole-record check."""
    by: dict = {}
    for r in rows:
        if r.get("commit") == commit:
            k = (r["scenario"], r.get("start", "late"), r["faults"], r["noise"], r["seed"], r["states"])
            by.setdefault(k, {})[r["check"]] = r
    lines = ["| scenario | start | faults | noise | seed | states | off: RMSE mm / cov | causal: RMSE mm / cov | "
             "causal check | whole-record: RMSE mm / cov | whole-record check |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]

    def cell(r: dict | None) -> str:
        return "-" if r is None else f"{r['rmse_mm']:.3g} / {r['coverage']:.2f}"

    def causal(r: dict | None) -> str:
        if r is None:
            return "-"
        s = r["said"]
        if s.startswith("failed"):
            at = int(s.split("at sample ")[1].split()[0]) - r["init_sample"]
            return f"failed at +{at} (p {r['p']:.2g}), x{r['widened']:.2f}"
        return s.split(":")[0] + (f" (latest look's p {r['p']:.2g})" if s.startswith("passed") else "")

    def record(r: dict | None) -> str:
        if r is None:
            return "-"
        s = r["said"]
        return s.split(":")[0] + (f" (p {r['p']:.2g}, x{r['widened']:.2f})" if s[:1] in "pf" else "")

    for k in sorted(by):
        g = by[k]
        lines.append(f"| {k[0]} | {k[1]} | {k[2]} | {k[3]:g} | {k[4]} | {k[5]} | {cell(g.get('off'))} | "
                     f"{cell(g.get('causal'))} | {causal(g.get('causal'))} | {cell(g.get('auto'))} | "
                     f"{record(g.get('auto'))} |")
    return "\n".join(lines)


def before_after(rows: list[dict], before: str, after: str) -> str:
    """The rows of two commits side by side, one line a shot and mode: RMSE mm / coverage and what the
    track said of the offsets as states (``auto_offset_states``'s first words) before and after."""
    by: dict = {}
    for r in rows:
        if r.get("commit") in (before, after):
            k = (r["scenario"], r.get("start", "late"), r["faults"], r["noise"], r["seed"], r["states"], r["check"])
            by.setdefault(k, {})[r["commit"]] = r

    def cell(r: dict | None) -> str:
        if r is None:
            return "- | -"
        said = r.get("states_said", "").split(":")[0].split(" (")[0]
        return f"{r['rmse_mm']:.3g} / {r['coverage']:.2f} (start {r['init_sample']}) | {said}"

    lines = [f"| scenario | start | faults | noise | seed | states | {before}: RMSE mm / cov | states | "
             f"{after}: RMSE mm / cov | states |", "|---|---|---|---|---|---|---|---|---|---|"]
    for k in sorted(by):
        g = by[k]
        lines.append(f"| {k[0]} | {k[1]} | {k[2]} | {k[3]:g} | {k[4]} | {k[5]} | {cell(g.get(before))} | "
                     f"{cell(g.get(after))} |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenarios", default="complex_manoeuvre,straight_yaw")
    ap.add_argument("--faults", default="offsets,all")
    ap.add_argument("--noise", default="0.001,0.01")
    ap.add_argument("--seeds", default="0,1,2,3,4,5")
    ap.add_argument("--checks", default="causal,off,auto")
    ap.add_argument("--states", default="auto", help="[ukf] offset_states")
    ap.add_argument("--out", default="stream_start_check.jsonl", help="the rows' file under results/")
    ap.add_argument("--start", default="late", help="hard_records' record start (late, far)")
    ap.add_argument("--table-only", action="store_true", help="print the side-by-side table of --commit's rows")
    ap.add_argument("--commit", default="", help="the rows' commit for --table-only (default: HEAD)")
    ap.add_argument("--before", default="", help="with --table-only: the rows of this commit beside --commit's")
    a = ap.parse_args()
    commit = a.commit or provenance_commit()
    out = RESULTS / a.out
    if a.table_only:
        rows = [json.loads(ln) for ln in out.read_text().splitlines()]
        print(before_after(rows, a.before, commit) if a.before else side_by_side(rows, commit))
        return
    print("| scenario | faults | noise | seed | check | RMSE mm | coverage | check said |")
    print("|---|---|---|---|---|---|---|---|")
    with out.open("a") as fh:
        for seed in map(int, a.seeds.split(",")):
            for scen in a.scenarios.split(","):
                for fault in a.faults.split(","):
                    for noise in map(float, a.noise.split(",")):
                        for check in a.checks.split(","):
                            r = one(scen, fault, noise, seed, check, a.states, a.start)
                            r.update(commit=commit, load=os.getloadavg()[0])
                            fh.write(json.dumps(r) + "\n")
                            fh.flush()
                            said = r["said"][:160]
                            print(f"| {scen} | {fault} | {noise:g} | {seed} | {check} | {r['rmse_mm']:.3g} | "
                                  f"{r['coverage']:.2f} | {said} |", flush=True)


if __name__ == "__main__":
    main()
