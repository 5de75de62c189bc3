"""Filter speed on one core.

Times are CPU time of this process (``time.process_time``, best of
several runs), so that other work on a shared machine inflates them less;
the ``Tracker.step`` latencies are wall-clock (what a stream sees).

1. The compiled filter: microseconds per sample for each measurement update
   (``[ukf] update``: the iterated EKF and the plain UKF) and for filterpy's
   UKF on the same shot (24 and 30 coils), with the real-time factor (shot
   duration / compute time).
2. ``Tracker.step`` latency per sample once the streaming filter runs
   (median and 99th percentile), 30 coils at 100 kHz.
3. The whole ``track(shot, method="ukf")`` call (channel analysis and health
   check, seed, filter, track assembly) on a 7,000-sample record (30 coils,
   350 kHz), per sample, and where its time goes (cProfile, top entries).

Usage: python benchmarks/ukf_speed.py [--quick]   (prints markdown)
"""

import argparse
import cProfile
import dataclasses
import io
import pstats
import re
import time
import warnings

import numpy as np

from magfilter.config import load_config
from magfilter.estimators import ukf
from magfilter.estimators.seed import initial_state
from magfilter.layouts import load_layout
from magfilter.preprocess import analyse_channels
from magfilter.scenario import load_scenario, simulate

warnings.simplefilter("ignore")
UPDATES = ("iekf", "ukf")


def _filter(shot, init, ch, q, update, backend):
    return ukf.run_filter(shot, *q, init, ch, backend=backend, update=update)


def _time(shot, update, backend, init, ch, q, repeat):
    best = np.inf
    for _ in range(repeat):
        t0 = time.process_time()
        _filter(shot, init, ch, q, update, backend)
        best = min(best, time.process_time() - t0)
    return best / (shot.n_samples - init[0])


def kernel_table(cfg) -> None:
    q = (cfg.model.q_accel, cfg.model.q_dipole)
    print("| shot | coils | sample rate (kHz) | implementation | us per sample | real-time factor |")
    print("|---|---|---|---|---|---|")
    for layout, rate in (("eight", 1e5), ("ten", 1e5), ("ten", 5e4)):
        sc = dataclasses.replace(load_scenario("sand_target"), sample_rate=rate)
        shot = simulate(sc, load_layout(layout))
        ch = analyse_channels(shot)
        init = initial_state(shot, cfg)[:3]
        rows = [(u, "fast", 7) for u in UPDATES] + ([("ukf", "filterpy", 1)] if rate == 1e5 else [])
        for update, backend, rep in rows:
            _filter(shot, init, ch, q, update, backend)  # compile / warm
            per = _time(shot, update, backend, init, ch, q, rep)
            name = f"compiled, update = {update}" if backend == "fast" else "filterpy UKF"
            print(f"| sand_target | {len(shot.coils)} | {rate / 1e3:g} | {name} | {per * 1e6:.1f} | "
                  f"{(1.0 / rate) / per:.2f} |", flush=True)


def tracker_table(cfg) -> None:
    shot = simulate(load_scenario("sand_target"))
    print("\n| Tracker.step, sand_target, 30 coils, 100 kHz | median us | 99th percentile us | steps |")
    print("|---|---|---|---|")
    for update in UPDATES:
        c = load_config(overrides={"ukf": {"update": update}}) if len(UPDATES) > 1 else cfg
        for rep in range(2):                       # the first pass compiles
            tr = ukf.Tracker(shot.coils, c, noise_std=shot.noise_std)
            lat = []
            for k in range(shot.n_samples):
                running = tr.running
                t0 = time.perf_counter()
                tr.step(shot.time[k], shot.voltage[k])
                if running:
                    lat.append(time.perf_counter() - t0)
        lat = 1e6 * np.array(lat)
        print(f"| update = {update} | {np.median(lat):.1f} | {np.percentile(lat, 99):.1f} | {lat.size} |")


def whole_run(cfg, profile: bool) -> None:
    sc = dataclasses.replace(load_scenario("sand_target"), sample_rate=350e3)
    shot = simulate(sc)
    print(f"\n| whole track(method='ukf'), sand_target at 350 kHz, {shot.n_samples} samples, "
          f"{len(shot.coils)} coils | s | us per sample |")
    print("|---|---|---|")
    for update in UPDATES:
        c = load_config(overrides={"ukf": {"update": update}}) if len(UPDATES) > 1 else cfg
        ukf.track(shot, c)                          # compile / warm
        best = np.inf
        for _ in range(3):
            t0 = time.process_time()
            ukf.track(shot, c)
            best = min(best, time.process_time() - t0)
        print(f"| update = {update} | {best:.3f} | {1e6 * best / shot.n_samples:.0f} |")
    if profile:
        pr = cProfile.Profile()
        pr.enable()
        ukf.track(shot, cfg)
        pr.disable()
        s = io.StringIO()
        pstats.Stats(pr, stream=s).sort_stats("cumulative").print_stats(18)
        lines = [re.sub(r"\S*/(site-packages|magfilter)/", r"\1/", ln) for ln in s.getvalue().splitlines() if ln.strip()]
        print("\nWhere the default run's time goes (cProfile, cumulative, top entries):\n")
        print("```")
        print("\n".join(lines[-19:]))
        print("```")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="kernel table only")
    args = ap.parse_args()
    cfg = load_config()
    kernel_table(cfg)
    if not args.quick:
        tracker_table(cfg)
        whole_run(cfg, profile=True)


if __name__ == "__main__":
    main()
