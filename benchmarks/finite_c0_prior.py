"""The drag law's c0 held near 0 by an extra prior (a probe, session 17; not a
library option): afrl_projectile at ``RATE``, 0.1 %, seed ``SEED``, the graph's
multipole of unknown shape with ``[graph] lever = LEVER``, and a prior ``c0 =
0 +- S`` m/s^2 added to every graph ``graph.build_graph`` makes (S = 0: none).

Usage::

    python benchmarks/finite_c0_prior.py RATE SEED LEVER S [S ...]

Prints one markdown row per S.
"""

import os
import sys
import time

import gtsam
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from finite_drag_start import shot_of

from magfilter.estimators import graph as G
from magfilter.estimators import run_method
from magfilter.evaluate import track_errors


def main() -> None:
    rate, seed, lever = float(sys.argv[1]), int(sys.argv[2]), sys.argv[3]
    real = G.build_graph
    shot = shot_of(rate, 0.001, seed, True)
    for s in (float(x) for x in sys.argv[4:]):
        def patched(*a, s=s, **k):
            g = real(*a, **k)
            if s > 0:
                g.add(gtsam.PriorFactorVector(G.DRAG, np.zeros(2), gtsam.noiseModel.Diagonal.Sigmas(
                    np.array([s / G.DRAG_SCALE[0], 1e6]))))
            return g

        G.build_graph = patched
        t0 = time.process_time()
        try:
            tr = run_method(shot, "graph", {"model": {"source": "multipole"}, "graph": {"lever": lever}})
        finally:
            G.build_graph = real
        e, i = track_errors(shot, tr), tr.info
        print(f"| {rate / 1e3:g} kHz s{seed} | {lever} | c0 prior {s:g} | {e['pos_rmse_mm']:.4f} / "
              f"{e['pos_coverage95']:.2f} | c0 {i.get('drag_c0'):.0f}, c2 {i.get('drag_c2'):.3f} | lever "
              f"{i.get('lever_offset_m') * 1e3:.2f} (free {i.get('lever_free_offset_m', float('nan')) * 1e3:.2f} "
              f"+- {i.get('lever_free_offset_std_m', float('nan')) * 1e3:.2f}) | {time.process_time() - t0:.0f} s |",
              flush=True)


if __name__ == "__main__":
    main()
