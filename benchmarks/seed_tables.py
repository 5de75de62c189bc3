"""The AFRL report's Table 1 and Table 2 quantities for our reproduction of its
three estimators, on the complex-manoeuvre scenario with six and eight
sensors, noise-free and at 0.1 % noise.

Errors are over the valid samples whose true position is inside the coils'
bounding box.  x, z: absolute position error (mm); mx, mz: absolute moment
error (A m^2).  Time per sample is wall time on this 2-core machine divided by
the samples fitted (pointwise and two-sample use both cores).

Usage: python benchmarks/seed_tables.py   (prints markdown tables)
"""

import sys
import time
import warnings

from magfilter.estimators import run_method
from magfilter.evaluate import track_errors
from magfilter.layouts import load_layout
from magfilter.scenario import load_scenario, simulate

warnings.simplefilter("ignore")
METHODS = ("pointwise", "twosample", "polynomial")


def main() -> None:
    sc = load_scenario("complex_manoeuvre")
    rows = []
    for layout in ("six", "eight"):
        for noise in (0.0, 0.001):
            shot = simulate(sc, load_layout(layout), noise=noise)
            for m in METHODS:
                t0 = time.perf_counter()
                tr = run_method(shot, m)
                sec = time.perf_counter() - t0
                e = track_errors(shot, tr)
                fitted = tr.info.get("fitted_samples", tr.info.get("fit_samples", shot.n_samples))
                rows.append((layout, noise, m, e, 1e3 * sec / max(int(fitted), 1)))
                print(f"done {layout} {noise} {m}", file=sys.stderr, flush=True)
    print("\n### Table 1: position errors (mm) and Table 2: moment errors (A m^2), inside the array\n")
    print("| sensors | noise | method | valid | x avg | x max | x sum sq (mm^2) | z avg | z max | z sum sq (mm^2) "
          "| mx avg | mx max | mx sum sq | mz avg | mz max | mz sum sq |")
    print("|---|---|---|---|" + "---|" * 12)
    for layout, noise, m, e, _ in rows:
        vals = " | ".join(f"{e.get(k, float('nan')):.4g}" for k in
                          ("x_avg", "x_max", "x_ssq", "z_avg", "z_max", "z_ssq",
                           "mx_avg", "mx_max", "mx_ssq", "mz_avg", "mz_max", "mz_ssq"))
        print(f"| {layout} | {noise:g} | {m} | {e['n_valid']}/{e['n_region']} | {vals} |")
    print("\n### Summary\n")
    print("| sensors | noise | method | position RMSE (mm) | mean abs position error (mm) | attitude RMSE (deg) "
          "| pitch RMSE (deg) | yaw RMSE (deg) | 95 % position coverage | ms per sample |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for layout, noise, m, e, ms in rows:
        mean_abs = (e.get("x_avg", float("nan")) + e.get("z_avg", float("nan"))) / 2
        print(f"| {layout} | {noise:g} | {m} | {e.get('pos_rmse_mm', float('nan')):.4f} | {mean_abs:.4f} | "
              f"{e.get('att_rmse_deg', float('nan')):.4f} | {e.get('pitch_rmse_deg', float('nan')):.3f} | "
              f"{e.get('yaw_rmse_deg', float('nan')):.3f} | {e.get('pos_coverage95', float('nan')):.2f} | {ms:.1f} |")


if __name__ == "__main__":
    main()
