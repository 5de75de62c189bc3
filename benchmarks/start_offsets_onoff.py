"""ukf (the causal Tracker) with ``[seed] start_offsets`` "pretrigger" (the default) and "record" in one
process, on the built-in scenarios of ``hard_records.py`` (bound_gap.md, session 19, s19ukfstart): RMSE,
coverage, valid fraction (``evaluate.track_errors``, the samples inside the array), the start sample, whether
the tracks are identical, and the record's pre-trigger (the option can act only on a quiet pre-trigger whose
record reaches a consistent attempt within ``[seed] start_window`` samples of its first).

Usage (from the repository root)::

    PYTHONPATH=. python benchmarks/start_offsets_onoff.py [SCENARIOS] [STARTS] [FAULTS] [NOISES] [SEEDS] [OUT]

comma-separated lists (defaults: the four scenarios, far,late, clean, 0.001, 0); ``OUT``: a JSON-lines file
the rows are appended to (default ``benchmarks/results/start_offsets_onoff.jsonl``).
"""
from __future__ import annotations

import json
import sys
import warnings
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import hard_records  # noqa: E402

from magfilter.estimators import run_method  # noqa: E402
from magfilter.evaluate import track_errors  # noqa: E402
from magfilter.preprocess import analyse_channels  # noqa: E402


def main(argv: list[str]) -> None:
    """Each shot of the grid ``argv`` names, ukf off and on; a row a shot."""
    scen = (argv[0] if len(argv) > 0 else "straight_yaw,complex_manoeuvre,sand_target,tumbling").split(",")
    starts = (argv[1] if len(argv) > 1 else "far,late").split(",")
    faults = (argv[2] if len(argv) > 2 else "clean").split(",")
    noises = [float(v) for v in (argv[3] if len(argv) > 3 else "0.001").split(",")]
    seeds = [int(v) for v in (argv[4] if len(argv) > 4 else "0").split(",")]
    out = Path(argv[5]) if len(argv) > 5 else HERE / "results" / "start_offsets_onoff.jsonl"
    warnings.simplefilter("ignore")
    for s in scen:
        for st in starts:
            for f in faults:
                for nz in noises:
                    for seed in seeds:
                        shot = hard_records.make_shot(s, st, f, nz, seed)
                        ch = analyse_channels(shot)
                        row = {"scenario": s, "start": st, "faults": f, "noise": nz, "seed": seed,
                               "n_pretrigger": int(ch.n_pretrigger), "trigger": int(ch.trigger)}
                        tracks = {}
                        for mode in ("pretrigger", "record"):
                            tr = tracks[mode] = run_method(shot, "ukf", {"seed": {"workers": 1,
                                                                                   "start_offsets": mode}})
                            e = track_errors(shot, tr)
                            row[mode] = {"rmse_mm": e.get("pos_rmse_mm"), "coverage": e.get("pos_coverage95"),
                                         "valid_frac": e["n_valid"] / max(e["n_region"], 1),
                                         "init_sample": tr.info.get("init_sample"),
                                         "record": "start_offsets = record" in str(tr.info.get("auto_init", ""))}
                        a, b = row["pretrigger"], row["record"]
                        same = bool(np.array_equal(tracks["pretrigger"].state, tracks["record"].state, equal_nan=True))
                        row["identical"] = same
                        print(f"{s} {st} {f} {nz:g} s{seed} (pre-trigger {row['n_pretrigger']}, trigger "
                              f"{row['trigger']}): pretrigger {a['rmse_mm']:.4g} mm / {a['coverage']:.3f} / valid "
                              f"{a['valid_frac']:.2f} / start {a['init_sample']}; record {b['rmse_mm']:.4g} mm / "
                              f"{b['coverage']:.3f} / valid {b['valid_frac']:.2f} / start {b['init_sample']}"
                              f"{' (record path)' if b['record'] else ''}; identical {same}", flush=True)
                        with open(out, "a") as fh:
                            fh.write(json.dumps(row) + "\n")


if __name__ == "__main__":
    main(sys.argv[1:])
