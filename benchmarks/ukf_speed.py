"""UKF speed: microseconds per sample for the compiled fast path and for
filterpy's UKF on the same shot (24 and 30 coils), and the real-time factor
(shot duration / compute time) at 50 kHz with 30 coils, on one core.

Usage: python benchmarks/ukf_speed.py   (prints a markdown table)
"""

import dataclasses
import time
import warnings

import numpy as np

from magfilter.estimators import ukf
from magfilter.estimators.common import load_config
from magfilter.estimators.pointwise import initial_state
from magfilter.layouts import load_layout
from magfilter.preprocess import analyse_channels
from magfilter.scenario import load_scenario, simulate

warnings.simplefilter("ignore")


def _time(shot, backend, init, ch, q, repeat):
    best = np.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        ukf.run_filter(shot, *q, init, ch, backend=backend)
        best = min(best, time.perf_counter() - t0)
    return best / (shot.n_samples - init[0])


def main() -> None:
    cfg = load_config()
    q = (cfg["model"]["q_accel"], cfg["model"]["q_dipole"])
    print("| shot | coils | sample rate (kHz) | implementation | us per sample | real-time factor |")
    print("|---|---|---|---|---|---|")
    for layout, rate in (("eight", 1e5), ("ten", 1e5), ("ten", 5e4)):
        sc = dataclasses.replace(load_scenario("sand_target"), sample_rate=rate)
        shot = simulate(sc, load_layout(layout))
        ch = analyse_channels(shot)
        init = initial_state(shot, cfg)[:3]
        ukf.run_filter(shot, *q, init, ch)  # compile
        for backend, rep in (("fast", 5), ("filterpy", 1)):
            if backend == "filterpy" and rate != 1e5:
                continue
            per = _time(shot, backend, init, ch, q, rep)
            rtf = (1.0 / rate) / per
            print(f"| sand_target | {len(shot.coils)} | {rate / 1e3:g} | "
                  f"{'compiled fast path' if backend == 'fast' else 'filterpy UKF'} | {per * 1e6:.1f} | {rtf:.2f} |")


if __name__ == "__main__":
    main()
