"""The batch start's covariance against its error on near-start process-model
shots (``tests/test_ukf.py``'s ``_near_start_shot``: eight sensors, the record
0.7 m before the array, 0.1 % noise, 50 kHz): per seed, the start sample
against the data-only bound's (``det``), the 12-state NEES of the start
``(x0 - truth) P0^-1 (x0 - truth)`` (chi-square(12) if honest: median 11.3,
97.5 % point 23.3) and the fit's chi2/dof; then the median and mean.

    python benchmarks/start_nees.py [--seeds 0-13]
"""

from __future__ import annotations

import argparse
import os
import sys
import warnings

import numpy as np
from provenance import commit as provenance_commit
from scipy.stats import chi2

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "tests"))
from test_ukf import _near_start_shot

from magfilter.estimators import trajectory


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="0-13", help="first-last (inclusive)")
    a, b = (int(s) for s in ap.parse_args().seeds.split("-"))
    print(f"Commit {provenance_commit()}; `python benchmarks/start_nees.py --seeds {a}-{b}`; "
          f"load {os.getloadavg()[0]:.1f}\n")
    print("| seed | det | start sample | init_source | NEES (12) | chi2/dof |")
    print("|---|---|---|---|---|---|")
    nees = []
    for seed in range(a, b + 1):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            shot, ch, det, cfg = _near_start_shot(seed)
            got = trajectory.scan_start(shot, ch, cfg)
        if got is None:
            print(f"| {seed} | {det} | - | none | - | - |")
            continue
        (k0, x0, p0), info, _ = got
        e = x0 - shot.truth[k0]
        nees.append(float(e @ np.linalg.solve(p0, e)))
        print(f"| {seed} | {det} | {k0} | {info['init_source']} | {nees[-1]:.2f} | {info.get('init_chi2', float('nan')):.3f} |")
    v = np.array(nees)
    print(f"\n{v.size} starts: median NEES {np.median(v):.2f} (chi-square(12): {chi2.median(12):.2f}), mean "
          f"{v.mean():.2f} (95 % band of the mean {chi2.ppf(0.025, 12 * v.size) / v.size:.2f}-"
          f"{chi2.ppf(0.975, 12 * v.size) / v.size:.2f}), above the 97.5 % point {int(np.sum(v > chi2.ppf(0.975, 12)))}")


if __name__ == "__main__":
    main()
