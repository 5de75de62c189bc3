"""rts with ``[ukf] smoother_from`` "trigger" (the default) and
"pretrigger" in one process, on the built-in scenarios of
``hard_records.py`` (bound_gap.md, session 18, s18seed9): RMSE, coverage,
valid fraction (``evaluate.track_errors``, the samples inside the array) and
what ``auto_smoother_from`` said.  Late starts have no pre-trigger
(``hard_records.STARTS``), so the option cannot move them; the far starts'
natural pre-trigger is where it acts.

Usage (from the repository root)::

    PYTHONPATH=. python benchmarks/smoother_from_onoff.py [SCENARIOS] [STARTS] [FAULTS] [NOISES] [SEEDS] [OUT]

comma-separated lists (defaults: the four scenarios, far, clean, 0.001,
0); ``OUT``: a JSON-lines file the rows are appended to (default
``benchmarks/results/smoother_from_onoff.jsonl``).
"""
from __future__ import annotations

import json
import sys
import warnings
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import hard_records  # noqa: E402

from magfilter.estimators import run_method  # noqa: E402
from magfilter.evaluate import track_errors  # noqa: E402


def main(argv: list[str]) -> None:
    """Each shot of the grid ``argv`` names, rts off and on; a row a shot."""
    scen = (argv[0] if len(argv) > 0 else "straight_yaw,complex_manoeuvre,sand_target,tumbling").split(",")
    starts = (argv[1] if len(argv) > 1 else "far").split(",")
    faults = (argv[2] if len(argv) > 2 else "clean").split(",")
    noises = [float(v) for v in (argv[3] if len(argv) > 3 else "0.001").split(",")]
    seeds = [int(v) for v in (argv[4] if len(argv) > 4 else "0").split(",")]
    out = Path(argv[5]) if len(argv) > 5 else HERE / "results" / "smoother_from_onoff.jsonl"
    warnings.simplefilter("ignore")
    for s in scen:
        for st in starts:
            for f in faults:
                for nz in noises:
                    for seed in seeds:
                        shot = hard_records.make_shot(s, st, f, nz, seed)
                        row = {"scenario": s, "start": st, "faults": f, "noise": nz, "seed": seed}
                        for mode in ("trigger", "pretrigger"):
                            tr = run_method(shot, "rts", {"seed": {"workers": 1}, "ukf": {"smoother_from": mode}})
                            e = track_errors(shot, tr)
                            row[mode] = {"rmse_mm": e.get("pos_rmse_mm"), "coverage": e.get("pos_coverage95"),
                                         "valid_frac": e["n_valid"] / max(e["n_region"], 1),
                                         "said": tr.info.get("auto_smoother_from", ""),
                                         "passes": tr.info.get("auto_smoother_passes", "")}
                        a, b = row["trigger"], row["pretrigger"]
                        print(f"{s} {st} {f} {nz:g} s{seed}: trigger {a['rmse_mm']:.4g} mm / {a['coverage']:.3f} / "
                              f"valid {a['valid_frac']:.2f}; pretrigger {b['rmse_mm']:.4g} mm / {b['coverage']:.3f} / "
                              f"valid {b['valid_frac']:.2f} ({(b['rmse_mm'] / a['rmse_mm'] - 1) * 100:+.1f} %) | "
                              f"{b['said'][:90]}", flush=True)
                        with open(out, "a") as fh:
                            fh.write(json.dumps(row) + "\n")


if __name__ == "__main__":
    main(sys.argv[1:])
