"""Batch graph against the RTS smoother over several noise seeds per scenario:
mean position RMSE inside the array and the mean of the paired difference
with its standard error (a single shot's difference is mostly noise).

Usage: python benchmarks/graph_vs_rts_seeds.py [--seeds 5]
"""

import argparse
import warnings

import numpy as np

from magfilter.estimators import run_method
from magfilter.evaluate import track_errors
from magfilter.scenario import load_scenario, simulate

warnings.simplefilter("ignore")
SCENARIOS = ("straight_yaw", "complex_manoeuvre", "sand_target", "tumbling")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=5)
    args = ap.parse_args()
    print("| scenario | noise | seeds | rts RMSE (mm) | graph RMSE (mm) | graph - rts, mean +- s.e. (mm) |")
    print("|---|---|---|---|---|---|")
    for name in SCENARIOS:
        for noise in (0.001, 0.01):
            r, g = [], []
            for seed in range(args.seeds):
                shot = simulate(load_scenario(name), noise=noise, seed=1000 + seed)
                r.append(track_errors(shot, run_method(shot, "rts"))["pos_rmse_mm"])
                g.append(track_errors(shot, run_method(shot, "graph"))["pos_rmse_mm"])
            d = np.array(g) - np.array(r)
            print(f"| {name} | {noise:g} | {args.seeds} | {np.mean(r):.3f} | {np.mean(g):.3f} | "
                  f"{d.mean():+.3f} +- {d.std(ddof=1) / np.sqrt(d.size):.3f} |", flush=True)


if __name__ == "__main__":
    main()
