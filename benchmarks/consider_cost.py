"""The offsets' consider term's cost in the running causal step (session 13).

Every :class:`~magfilter.estimators.ukf.Tracker` made in this process runs
with ``[ukf] consider_offsets`` set to the given value (``all``: the term on
every offsets' estimate with a std; ``start``: the older rule), so that
``benchmarks/stream.py``, which builds its Trackers with the default config,
can be timed both ways, and an older tree alike (run with ``PYTHONPATH`` set
to that tree: the stream benchmark is taken from the tree ``magfilter`` is
imported from).

Usage::

    python benchmarks/consider_cost.py stepblock all     # Tracker.step_block, blocks of 64
    python benchmarks/consider_cost.py stream start      # benchmarks/stream.py's tables

``stepblock`` prints one table row: the tree, the setting, the CPU time per
running sample of ``Tracker.step_block`` in blocks of 64 on the stream
benchmark's shot (sand_target, ``ten`` layout, 30 coils, 1 % noise, seed 1)
at 50 kHz and 100 kHz (best and median of three passes after a warm one), and
the 1-minute load average before and after.
"""

from __future__ import annotations

import dataclasses
import os
import runpy
import sys
import time
import warnings
from pathlib import Path

import numpy as np

import magfilter
from magfilter.estimators import ukf


def force(consider: str) -> None:
    """Every Tracker made from now on runs with ``[ukf] consider_offsets = consider``."""
    init = ukf.Tracker.__init__

    def forced(self, coils, config=None, *args, **kw):
        init(self, coils, config, *args, **kw)
        self.cfg = self.cfg.replace(ukf={"consider_offsets": consider})

    ukf.Tracker.__init__ = forced


def step_block_row(consider: str) -> str:
    """The ``stepblock`` row (module docstring)."""
    from magfilter.layouts import load_layout
    from magfilter.scenario import load_scenario, simulate

    load0 = os.getloadavg()[0]
    cells = []
    for rate in (5e4, 1e5):
        sc = dataclasses.replace(load_scenario("sand_target"), sample_rate=rate)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            shot = simulate(sc, load_layout("ten"), noise=0.01, seed=1)
        per = []
        for _ in range(4):
            tr = ukf.Tracker(shot.coils, noise_std=shot.noise_std)
            k = 0
            while not tr.running:
                tr.step(shot.time[k], shot.voltage[k])
                k += 1
            if (tr._cons is not None) != (consider == "all"):
                raise RuntimeError("the consider term is not as asked")
            t0 = time.process_time()
            for i in range(k, shot.n_samples, 64):
                tr.step_block(shot.time[i:i + 64], shot.voltage[i:i + 64])
            per.append((time.process_time() - t0) / (shot.n_samples - k))
        per = per[1:]
        cells.append(f"{1e6 * min(per):.2f} ({1e6 * float(np.median(per)):.2f})")
    tree = Path(magfilter.__file__).resolve().parents[1].name
    return f"| {tree} | {consider} | {' | '.join(cells)} | {load0:.1f}-{os.getloadavg()[0]:.1f} |"


def main() -> None:
    mode, consider = sys.argv[1], sys.argv[2]
    force(consider)
    if mode == "stream":
        bench = Path(magfilter.__file__).resolve().parents[1] / "benchmarks"
        sys.argv = [str(bench / "stream.py")] + sys.argv[3:]
        sys.path.insert(0, str(bench))
        runpy.run_path(str(bench / "stream.py"), run_name="__main__")
    else:
        print(step_block_row(consider), flush=True)


if __name__ == "__main__":
    main()
