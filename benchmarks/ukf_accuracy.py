"""Accuracy of the causal UKF, the RTS smoother (default and estimated process
noise) and the pointwise baseline on every built-in scenario at 0.1 % and 1 %
noise: position RMSE (mm) and attitude RMSE (deg) over the valid samples
inside the coils' bounding box, with the 95 % position coverage.

Usage: python benchmarks/ukf_accuracy.py [--methods ukf,rts,...]
"""

import argparse
import time
import warnings

from magfilter.estimators import run_method
from magfilter.evaluate import track_errors
from magfilter.scenario import load_scenario, simulate

warnings.simplefilter("ignore")
SCENARIOS = ("straight_yaw", "complex_manoeuvre", "sand_target", "tumbling")
RUNS = {"pointwise": ("pointwise", {}), "ukf": ("ukf", {}), "rts": ("rts", {}),
        "rts (q estimated)": ("rts", {"model": {"estimate_noise": True}}),
        "graph": ("graph", {}), "fixedlag": ("fixedlag", {})}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--methods", default="pointwise,ukf,rts,rts (q estimated)")
    args = ap.parse_args()
    names = args.methods.split(",")
    print("| scenario | noise | method | valid in array | position RMSE (mm) | attitude RMSE (deg) "
          "| pitch / yaw RMSE (deg) | 95 % position coverage | q_accel, q_dipole | s |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for name in SCENARIOS:
        for noise in (0.001, 0.01):
            shot = simulate(load_scenario(name), noise=noise)
            for label in names:
                method, cfg = RUNS[label]
                t0 = time.perf_counter()
                tr = run_method(shot, method, cfg)
                sec = time.perf_counter() - t0
                e = track_errors(shot, tr)
                q = (f"{tr.info['q_accel']:.2g}, {tr.info['q_dipole']:.2g}" if "q_accel" in tr.info else "")
                print(f"| {name} | {noise:g} | {label} | {e['n_valid']}/{e['n_region']} | "
                      f"{e.get('pos_rmse_mm', float('nan')):.3f} | {e.get('att_rmse_deg', float('nan')):.3f} | "
                      f"{e.get('pitch_rmse_deg', float('nan')):.2f} / {e.get('yaw_rmse_deg', float('nan')):.2f} | "
                      f"{e.get('pos_coverage95', float('nan')):.2f} | {q} | {sec:.1f} |", flush=True)


if __name__ == "__main__":
    main()
