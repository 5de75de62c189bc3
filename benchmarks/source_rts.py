"""Why rts's multipole can be worse than its dipole on a weak finite-magnet
record (issue 13; afrl_nosed at 25 kHz, 1 %, seed 7: session 12's rts
rescue took the multipole, 1.91 mm at coverage 0.93, against the dipole's
1.55 mm at 1.00).

For each seed, rts on the shot without its size, with the source forced
(``dipole``, ``multipole``) and at ``auto``; each track scored against the
magnetic centre: position RMSE, per-axis RMSE and mean error (bias), the
95 % coverage, the error's RMS in the record's thirds (by time inside the
array), and the multipole's shape estimates against the body's
(``physics.cylinders_multipole``).

Usage: python benchmarks/source_rts.py SHOT NOISE RATE SEEDS [--methods rts,graph] [--sources dipole,multipole,auto]
       [--ukf smoother_passes=10]
(SEEDS comma-separated; one JSON line per run)
"""

import dataclasses
import json
import sys
import time
import warnings

import numpy as np

sys.path.insert(0, __file__.rsplit("/", 1)[0])

from finite_magnet import magnetic_centre_truth
from provenance import commit as provenance_commit

from magfilter import physics as ph
from magfilter.estimators import run_method
from magfilter.evaluate import array_region, track_errors
from magfilter.scenario import load_scenario, simulate

warnings.simplefilter("ignore")


def rows(name: str, noise: float, rate: float, seeds: list[int], methods: list[str], ukf: dict | None = None,
         sources: tuple = ("dipole", "multipole", "auto")):
    sc = dataclasses.replace(load_scenario(name), sample_rate=rate)
    for seed in seeds:
        shot = simulate(sc, noise=noise, seed=seed)
        truth, zc = magnetic_centre_truth(shot, sc)
        ev = dataclasses.replace(shot, truth=truth)
        unsized = dataclasses.replace(shot, attrs={k: v for k, v in shot.attrs.items() if "magnet" not in k})
        true_c = ph.cylinders_multipole(sc.magnet, int(ph.SHAPE_ORDERS.max()), zc)
        region = array_region(ev)
        for method in methods:
            for src in sources:
                t0 = time.perf_counter()
                tr = run_method(unsized, method, {"model": {"source": src}, "ukf": dict(ukf or {})})
                e = track_errors(ev, tr)
                ok = region & tr.valid
                err = (tr.state[ok, :3] - truth[ok, :3]) * 1e3
                thirds = [float(np.sqrt(np.mean(np.sum(p ** 2, axis=1)))) for p in np.array_split(err, 3)]
                row = {"shot": name, "noise": noise, "rate": rate, "seed": seed, "method": method, "source": src,
                       "ukf": dict(ukf or {}),
                       "chosen": tr.info.get("source_model"), "seconds": time.perf_counter() - t0,
                       "pos_rmse_mm": e.get("pos_rmse_mm"), "pos_cov95": e.get("pos_coverage95"),
                       "axis_rmse_mm": np.sqrt(np.mean(err ** 2, axis=0)).round(4).tolist(),
                       "axis_bias_mm": err.mean(axis=0).round(4).tolist(),
                       "axis_std_mm": (np.sqrt(np.mean(tr.covariance[ok][:, [0, 1, 2], [0, 1, 2]], axis=0))
                                       * 1e3).round(4).tolist(),
                       "thirds_rmse_mm": np.round(thirds, 4).tolist(),
                       "final_cost": tr.info.get("final_cost", tr.info.get("final_error"))}
                for i, order in enumerate(ph.SHAPE_ORDERS):
                    if f"shape_c{order}" in tr.info:
                        row[f"c{order}"] = [tr.info[f"shape_c{order}"], tr.info[f"shape_c{order}_std"],
                                            float(true_c[order - 2])]
                for k in ("auto_source_score", "auto_source_cost_drop", "auto_source_drop_limit",
                          "auto_source_c3_z", "auto_source_model"):
                    if k in tr.info:
                        row[k] = tr.info[k] if isinstance(tr.info[k], str) else float(tr.info[k])
                yield row


def main() -> None:
    a = sys.argv[1:]
    methods = a[a.index("--methods") + 1].split(",") if "--methods" in a else ["rts"]
    ukf = {}
    if "--ukf" in a:                      # KEY=VALUE,...: [ukf] options (integers)
        ukf = {k: int(v) for k, v in (kv.split("=") for kv in a[a.index("--ukf") + 1].split(","))}
    sources = tuple(a[a.index("--sources") + 1].split(",")) if "--sources" in a else ("dipole", "multipole", "auto")
    com = provenance_commit()
    for r in rows(a[0], float(a[1]), float(a[2]), [int(s) for s in a[3].split(",")], methods, ukf, sources):
        r["commit"] = com
        print(json.dumps(r), flush=True)


if __name__ == "__main__":
    main()
