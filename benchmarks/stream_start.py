"""Start cost of the streaming filter: a Tracker fed a shot sample by sample
(as fast as possible) until its filter runs.  While it waits, its seed
attempts block the stream; this measures the total time spent in
``Tracker.step`` before the filter runs, the longest single call (the
stream's worst blocking), the number of seed attempts that ran the
pointwise fits, and the sample the filter started at.  Wall-clock and CPU
(process) time; the machine's load is stated.

Usage: python benchmarks/stream_start.py
"""

from __future__ import annotations

import dataclasses
import os
import time
import warnings

import numpy as np


def shot_at(name: str, layout: str, rate: float | None, noise: float):
    from magfilter.layouts import load_layout
    from magfilter.scenario import load_scenario, simulate

    sc = load_scenario(name)
    if rate:
        sc = dataclasses.replace(sc, sample_rate=rate)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return simulate(sc, load_layout(layout), noise=noise, seed=1)


def start_cost(shot) -> dict:
    from magfilter.estimators.ukf import Tracker

    tr = Tracker(shot.coils, noise_std=shot.noise_std)
    wall = cpu = worst = 0.0
    k = 0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        while not tr.running and k < shot.n_samples:
            w0, c0 = time.perf_counter(), time.process_time()
            tr.step(shot.time[k], shot.voltage[k])
            dw = time.perf_counter() - w0
            wall += dw
            cpu += time.process_time() - c0
            worst = max(worst, dw)
            k += 1
    return {"wall": wall, "cpu": cpu, "worst": worst, "attempts": getattr(tr, "attempts", None), "probes": getattr(tr, "probes", None),
            "k0": tr.init[0] if tr.init else None, "fed": k}


def main() -> None:
    from magfilter.estimators.ukf import Tracker

    Tracker(shot_at("straight_yaw", "eight", None, 0.01).coils)      # imports, compile caches warm
    cases = [("sand_target", "ten", 50e3, 0.01), ("sand_target", "ten", 100e3, 0.01),
             ("straight_yaw", "eight", None, 0.01), ("straight_yaw", "eight", None, 0.001)]
    from ukf_speed import PARTS, timed_parts

    parts = []
    print(f"load average at start: {os.getloadavg()[0]:.1f} (2 cores shared)\n")
    print("| scenario | layout | rate | noise | samples fed until running | first filtered sample | seed attempts "
          "with fits | one-fit probes | time in step until running, wall s | CPU s | longest step call, wall s |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for name, layout, rate, noise in cases:
        shot = shot_at(name, layout, rate, noise)
        start_cost(shot)                       # warm (numba compile, caches)
        r = start_cost(shot)
        print(f"| {name} | {layout} | {shot.sample_rate / 1e3:.0f} kHz | {noise} | {r['fed']} | {r['k0']} | "
              f"{r['attempts'] if r['attempts'] is not None else '-'} | {r['probes'] if r['probes'] is not None else '-'} | {r['wall']:.2f} | {r['cpu']:.2f} | "
              f"{r['worst']:.2f} |", flush=True)
        parts.append((f"{name}, {layout}, {shot.sample_rate / 1e3:.0f} kHz, noise {noise}",
                      timed_parts(lambda shot=shot: start_cost(shot))))
    # where the start's CPU time goes, call by call (benchmarks/ukf_speed.py's timed parts)
    print("\n| case | " + " | ".join(PARTS.values()) + " | whole start, CPU s |")
    print("|---|" + "---|" * (len(PARTS) + 1))
    for case, (log, total) in parts:
        cells = []
        for n in PARTS:
            ts = [d for name, d, _ in log if name == n]
            failed = sum(1 for name, _, how in log if name == n and how == "raised")
            cells.append(f"{len(ts)} calls, {sum(ts):.2f} s" + (f" ({failed} raised)" if failed else ""))
        print(f"| {case} | " + " | ".join(cells) + f" | {total:.2f} |", flush=True)


if __name__ == "__main__":
    np.seterr(all="ignore")
    main()
