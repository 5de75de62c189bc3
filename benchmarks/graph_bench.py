"""Factor-graph benchmarks on the sand-target shot (ten sensors, 30 coils,
100 kHz, 2000 samples):

1. time and peak memory of ``graph``, ``fixedlag`` and ``rts``;
2. time of the batch graph against shot length (the sampling rate raised);
3. fault injection: clean, a dead coil, spikes, NaN gaps, miscalibration
   (offsets and +-5 % gains), for rts, graph (Huber), graph (calibrated).

Usage: python benchmarks/graph_bench.py   (prints markdown tables)
"""

import dataclasses
import time
import tracemalloc
import warnings

import numpy as np

from magfilter.estimators import run_method
from magfilter.evaluate import array_region, track_errors
from magfilter.scenario import load_scenario, simulate

warnings.simplefilter("ignore")


def timed(shot, method, cfg=None, memory=False):
    """Wall time of one run; with ``memory``, a second run under tracemalloc
    (which slows Python down) gives the peak Python memory."""
    t0 = time.perf_counter()
    tr = run_method(shot, method, cfg or {})
    sec = time.perf_counter() - t0
    peak = float("nan")
    if memory:
        tracemalloc.start()
        run_method(shot, method, cfg or {})
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
    return tr, sec, peak


def faults(kind: str):
    shot = simulate(load_scenario("sand_target"))
    rng = np.random.default_rng(11)
    box = np.flatnonzero(array_region(shot))
    c = len(shot.coils)
    if kind == "dead coil":
        shot.voltage[:, 4] = 0.0
    elif kind == "spikes":
        for ch in (7, 13, 22):
            shot.voltage[rng.choice(box, 10), ch] += 80 * shot.noise_std[ch]
    elif kind == "NaN gaps":
        shot.voltage[box[20]:box[40], 20:23] = np.nan
        shot.voltage[box[60]:box[70], 5] = np.nan
    elif kind == "miscalibrated":
        shot.voltage = shot.voltage * (1 + rng.uniform(-0.05, 0.05, c)) + rng.normal(0, 3, c) * shot.noise_std
    return shot


def main() -> None:
    shot = simulate(load_scenario("sand_target"))
    print(f"### Sand target, {shot.n_samples} samples x {len(shot.coils)} coils\n")
    print("| method | wall time (s) | peak Python memory (MB) | position RMSE (mm) | attitude RMSE (deg) | iterations |")
    print("|---|---|---|---|---|---|")
    for m in ("rts", "graph", "fixedlag"):
        tr, sec, peak = timed(shot, m, memory=True)
        e = track_errors(shot, tr)
        print(f"| {m} | {sec:.2f} | {peak / 1e6:.1f} | {e['pos_rmse_mm']:.3f} | {e['att_rmse_deg']:.3f} | "
              f"{tr.info.get('iterations', '')} |", flush=True)
    print("\n### Batch graph time against shot length (sand target at higher sampling rates)\n")
    print("| samples | graph variables | wall time (s) | LM time (s) | marginals (s) | iterations | s per iteration |")
    print("|---|---|---|---|---|---|---|")
    for rate in (1e5, 2e5, 4e5, 8e5):
        sc = dataclasses.replace(load_scenario("sand_target"), sample_rate=rate)
        s = simulate(sc)
        tr, sec, _ = timed(s, "graph")
        it = tr.info["iterations"]
        print(f"| {s.n_samples} | {tr.info['graph_samples']} | {sec:.2f} | {tr.info['optimise_seconds']:.2f} | "
              f"{tr.info['marginals_seconds']:.2f} | {it} | {tr.info['optimise_seconds'] / max(it, 1):.3f} |", flush=True)
    print("\n### Fault injection (position RMSE mm / attitude RMSE deg inside the array)\n")
    runs = (("rts", "rts", {}), ("graph, Huber", "graph", {}), ("graph, no robust loss", "graph", {"graph": {"robust": "none"}}),
            ("graph, Huber, calibrated", "graph", {"graph": {"calibrate": True}}))
    print("| fault | " + " | ".join(r[0] for r in runs) + " |")
    print("|---|" + "---|" * len(runs))
    for kind in ("clean", "dead coil", "spikes", "NaN gaps", "miscalibrated"):
        s = faults(kind)
        cells = []
        for _, m, cfg in runs:
            try:
                e = track_errors(s, run_method(s, m, cfg))
                cells.append(f"{e['pos_rmse_mm']:.3f} / {e['att_rmse_deg']:.3f}")
            except Exception as exc:
                cells.append(f"failed ({type(exc).__name__})")
        print(f"| {kind} | " + " | ".join(cells) + " |", flush=True)


if __name__ == "__main__":
    main()
