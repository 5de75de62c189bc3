"""The running step's inlined kernels against the plain ones, in one process:
:func:`magfilter.estimators.ukf.causal_block` (inlined copies of its
per-sample kernels) and a copy compiled from the same source with the plain
kernels (the step before session 15), alternated over the same blocks of 64
from the same filter state on the stream benchmark's shot (sand_target,
``ten``, 30 coils, 1 % noise, seed 1); CPU time a sample, and whether every
output and the filter's buffers are equal to the bit.

Usage: python benchmarks/step_inline.py [PAIRS] [RATE]
"""

from __future__ import annotations

import os
import sys
import time
import types

import numpy as np
from numba import njit
from stream import block_runs, shot_at

from magfilter.estimators import kalman, ukf


def plain_block():
    """``causal_block``'s source with the plain kernels (compiled here, not cached)."""
    pf = ukf.causal_block.py_func
    g = dict(ukf.__dict__)
    g.update(_whiten_one_inline=ukf.whiten_one, _cv_predict_inline=ukf.cv_predict,
             _iekf_update_inline=kalman.iekf_update, _watch_push_inline=ukf.watch_push)
    return njit(cache=False)(types.FunctionType(pf.__code__, g, pf.__name__, pf.__defaults__))


def main() -> None:
    pairs = int(sys.argv[1]) if len(sys.argv) > 1 else 12
    shot = shot_at(float(sys.argv[2]) if len(sys.argv) > 2 else 1e5)
    tr, run = block_runs(shot)

    def once(fn):
        out = []
        m = run(fn, lambda blk: out.extend([blk.state.copy(), blk.covariance.copy(), blk.nis.copy(),
                                            blk.rejected.copy(), blk.channels_used.copy()]))
        return m, out + [tr._F.copy(), tr._I.copy()]

    fns = {"inlined": ukf.causal_block, "plain": plain_block()}
    for f in fns.values():
        once(f)
    cpu = {a: [] for a in fns}
    outs = {}
    for rep in range(pairs):
        for name, f in (fns.items() if rep % 2 else reversed(fns.items())):
            c0 = time.process_time()
            m, outs[name] = once(f)
            cpu[name].append((time.process_time() - c0) / m * 1e6)
    same = all(np.array_equal(a, b, equal_nan=True) for a, b in zip(outs["inlined"], outs["plain"]))
    print(f"{shot.sample_rate:.0f} Hz, {m} samples, equal to the bit: {same}")
    for a, v in cpu.items():
        print(f"{a}: CPU us a sample min {min(v):.3f} median {np.median(v):.3f}: " + " ".join(f"{x:.2f}" for x in v))
    d = np.array(cpu["inlined"]) - np.array(cpu["plain"])
    print(f"median of the pair differences {np.median(d):.3f} us; load {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()
