"""The running step compiled with ``fastmath={"reassoc"}`` against the
default (no fastmath), in one process: :func:`magfilter.estimators.ukf.causal_block`'s
function compiled twice here (never cached; the inlined kernels take their
caller's options, so the whole step is reassociated), alternated over the
same blocks of 64 from the same filter state on the stream benchmark's shot
(sand_target, ``ten``, 30 coils, 1 % noise, seed 1); CPU time a sample and
the largest difference of the estimates, in posterior standard deviations.
An experiment only: the library compiles no kernel with fastmath.

Usage: python benchmarks/step_reassoc.py [PAIRS] [RATE]
"""

from __future__ import annotations

import os
import sys
import time
import types

import numpy as np
from numba import njit
from stream import alternated, block_runs, medians, shot_at

from magfilter.estimators import ukf


def compiled(fastmath) -> object:
    pf = ukf.causal_block.py_func
    g = dict(ukf.__dict__)
    return njit(cache=False, error_model="numpy", fastmath=fastmath)(
        types.FunctionType(pf.__code__, g, pf.__name__, pf.__defaults__))


def main() -> None:
    pairs = int(sys.argv[1]) if len(sys.argv) > 1 else 6
    shot = shot_at(float(sys.argv[2]) if len(sys.argv) > 2 else 1e5)
    _, run = block_runs(shot)

    def once(fn):
        xs, ps = [], []
        m = run(fn, lambda blk: (xs.append(blk.state.copy()), ps.append(blk.covariance.copy())))
        return m, np.concatenate(xs), np.concatenate(ps)

    fns = {"plain": compiled(False), "reassoc": compiled({"reassoc"})}
    outs = {a: once(f) for a, f in fns.items()}
    m = outs["plain"][0]

    def timed(f):
        c0 = time.process_time()
        m, *_ = once(f)
        return (time.process_time() - c0) / m * 1e6

    cpu = alternated({a: lambda f=f: timed(f) for a, f in fns.items()}, pairs)
    (x0, p0), (x1, p1) = outs["plain"][1:], outs["reassoc"][1:]
    sd = np.sqrt(np.diagonal(p0, axis1=1, axis2=2))
    dx = np.max(np.abs(x1 - x0) / sd)
    dp = np.max(np.abs(p1 - p0) / (sd[:, :, None] * sd[:, None, :]))
    print(f"{shot.sample_rate:.0f} Hz, {m} samples; reassoc against plain: max |dx|/sd {dx:.3g}, "
          f"max |dP|/(sd sd) {dp:.3g}; equal to the bit: {np.array_equal(x0, x1) and np.array_equal(p0, p1)}")
    print("\n".join(medians(cpu)))
    d = np.array(cpu["reassoc"]) - np.array(cpu["plain"])
    print(f"median of the pair differences {np.median(d):.3f} us; load {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()
