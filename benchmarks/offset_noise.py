"""The filters that take the DC offsets as exact (ukf, fixedlag; rts's
first pass) on far-start records with a pre-trigger: noise-free and noisy.

Session 5 judged the pre-trigger against the noise floor, so noise-free
records measure offsets that the far field in the window biases; the
filters took them as exact (fixedlag straight_yaw far clean, noise 0:
0.145 mm at coverage 0.24).  Session 6 carries the offsets' std in the
filters' measurement noise (``Channels.with_offset_noise``) and gives
offsets measured only at the noise floor the first pass too.

    python benchmarks/offset_noise.py run [--scenarios straight_yaw,sand_target]
        [--noise 0,0.001,0.01] [--methods ukf,fixedlag,rts] [--seeds 1] > rows.jsonl
    python benchmarks/offset_noise.py table BEFORE.jsonl AFTER.jsonl

``run`` prints one JSON row per shot and method (the commit of the
magfilter it imports is in each row: run it with ``PYTHONPATH`` at an
earlier checkout for the "before" rows); ``table`` prints the markdown
table of two such files side by side.  Shots are
``hard_records.make_shot(scenario, "far", "clean", noise, seed)``; figures
inside the array: position RMSE, 95 % position coverage, valid fraction,
CPU seconds (indicative under load).
"""

from __future__ import annotations

import json
import os
import sys
import time
import warnings
from pathlib import Path

from provenance import commit as provenance_commit

sys.path.insert(0, str(Path(__file__).parent))


def run(args: list[str]) -> None:
    import argparse

    from hard_records import make_shot

    from magfilter.estimators import run_method
    from magfilter.evaluate import track_errors

    ap = argparse.ArgumentParser()
    ap.add_argument("--scenarios", default="straight_yaw,sand_target")
    ap.add_argument("--noise", default="0,0.001,0.01")
    ap.add_argument("--methods", default="ukf,fixedlag,rts")
    ap.add_argument("--seeds", type=int, default=1)
    a = ap.parse_args(args)
    warnings.simplefilter("ignore")
    commit = provenance_commit()
    for scen in a.scenarios.split(","):
        for noise in map(float, a.noise.split(",")):
            for seed in range(a.seeds):
                shot = make_shot(scen, "far", "clean", noise, seed)
                for m in a.methods.split(","):
                    t = time.process_time()
                    tr = run_method(shot, m, {"seed": {"workers": 1}})
                    e = track_errors(shot, tr)
                    print(json.dumps({"scen": scen, "noise": noise, "seed": seed, "m": m,
                                      "rmse": e.get("pos_rmse_mm"), "cov": e.get("pos_coverage95"),
                                      "valid": e["n_valid"] / max(e["n_region"], 1),
                                      "cpu": round(time.process_time() - t, 1), "commit": commit,
                                      "load": round(os.getloadavg()[0], 1)}), flush=True)


def table(before: str, after: str) -> None:
    def rows(p: str) -> dict:
        out = {}
        for line in Path(p).read_text().splitlines():
            if line.startswith("{"):
                r = json.loads(line)
                out[(r["scen"], r["noise"], r["seed"], r["m"])] = r
        return out

    b, a = rows(before), rows(after)
    fmt = lambda r, k: "no estimate" if r.get(k) is None else f"{r[k]:.3g}" if k == "rmse" else f"{r[k]:.2f}"  # noqa: E731
    com = lambda d: ",".join(sorted({r.get("commit", "?") for r in d.values()}))  # noqa: E731
    print(f"before: {com(b)}; after: {com(a)}\n")
    print("| scenario | noise | seed | method | RMSE mm before | RMSE mm after | coverage before | coverage after "
          "| valid before | valid after | CPU s before / after |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for k in sorted(set(a) & set(b), key=lambda k: (k[0], k[1], k[2], ["ukf", "fixedlag", "rts"].index(k[3])
                                                    if k[3] in ("ukf", "fixedlag", "rts") else 9)):
        x, y = b[k], a[k]
        print(f"| {k[0]} | {k[1]:g} | {k[2]} | {k[3]} | {fmt(x, 'rmse')} | {fmt(y, 'rmse')} | {fmt(x, 'cov')} | "
              f"{fmt(y, 'cov')} | {x['valid']:.2f} | {y['valid']:.2f} | {x['cpu']:.1f} / {y['cpu']:.1f} |")


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "table":
        table(sys.argv[2], sys.argv[3])
    else:
        run(sys.argv[2:] if len(sys.argv) > 1 and sys.argv[1] == "run" else sys.argv[1:])
