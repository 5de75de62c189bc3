"""Why the running step's speed differs between processes of the same source.

In one process, alternated over the same blocks of 64 from the same filter
state (the stream benchmark's shot: sand_target, ``ten``, 30 coils, 1 %
noise, seed 1), CPU time a sample of:

- ``cached``: :func:`magfilter.estimators.ukf.causal_block` as the process
  got it (read from numba's cache, or compiled and written to it);
- ``fresh``: the same Python function compiled again here, never cached
  (``cache=False``, same options, same inlined kernels);
- ``canary``: a fixed compiled workload that none of the library's code
  touches (a 12 x 12 Cholesky factorisation and solve, repeated), the
  machine's own speed at that moment.

It prints each one's median, ``cached / fresh`` (a cache read back wrongly
would move it away from 1) and ``cached / canary`` (a process-specific cause
would move it between processes; a machine-wide one, the VM's CPU, moves the
canary with the step), whether numba read ``causal_block`` from its cache,
the addresses of the filter's buffers modulo 4096 (the data's alignment),
and the CPU steal time (``/proc/stat``) during the run.

Usage: python benchmarks/step_variation.py [PAIRS] [RATE]
"""

from __future__ import annotations

import os
import sys
import time
import types

import numpy as np
from numba import njit
from stream import block_runs, shot_at

from magfilter.estimators import ukf


@njit(cache=False)
def canary(a: np.ndarray, reps: int) -> float:
    """``reps`` Cholesky factorisations and triangular solves of the 12 x 12 ``a``."""
    n = a.shape[0]
    low = np.zeros((n, n))
    y = np.zeros(n)
    s = 0.0
    for _ in range(reps):
        for j in range(n):
            d = a[j, j]
            for k in range(j):
                d -= low[j, k] * low[j, k]
            d = np.sqrt(d)
            low[j, j] = d
            for i in range(j + 1, n):
                v = a[i, j]
                for k in range(j):
                    v -= low[i, k] * low[j, k]
                low[i, j] = v / d
        for i in range(n):
            v = 1.0 + s * 1e-300
            for k in range(i):
                v -= low[i, k] * y[k]
            y[i] = v / low[i, i]
        s += y[n - 1]
    return s


def fresh_block():
    """``causal_block``'s function compiled again in this process (not cached)."""
    pf = ukf.causal_block.py_func
    g = dict(ukf.__dict__)
    return njit(cache=False, error_model="numpy")(types.FunctionType(pf.__code__, g, pf.__name__, pf.__defaults__))


def steal() -> int:
    """The machine's CPU steal time so far, jiffies (``/proc/stat``)."""
    with open("/proc/stat") as fh:
        return int(fh.readline().split()[8])


def main() -> None:
    pairs = int(sys.argv[1]) if len(sys.argv) > 1 else 8
    shot = shot_at(float(sys.argv[2]) if len(sys.argv) > 2 else 1e5)
    tr, once = block_runs(shot)
    rng = np.random.default_rng(0)
    m = rng.standard_normal((12, 12))
    spd = m @ m.T + 12 * np.eye(12)

    def can(_=None):
        canary(spd, 2000)
        return 2000

    fns = {"cached": ukf.causal_block, "fresh": fresh_block(), "canary": can}
    for f in fns.values():
        f(None) if f is can else once(f)
    hits = dict(ukf.causal_block.stats.cache_hits)
    cpu = {a: [] for a in fns}
    s0, w0 = steal(), time.time()
    for rep in range(pairs):
        order = list(fns.items())
        order = order if rep % 2 else order[::-1]
        for name, f in order:
            c0 = time.process_time()
            cnt = can() if f is can else once(f)
            cpu[name].append((time.process_time() - c0) / cnt * 1e6)
    st = (steal() - s0) / os.sysconf("SC_CLK_TCK") / (time.time() - w0)
    med = {a: float(np.median(v)) for a, v in cpu.items()}
    print(f"pid {os.getpid()}: causal_block read from the cache: {bool(sum(hits.values()))}; "
          f"F at {tr._F.ctypes.data % 4096}, I at {tr._I.ctypes.data % 4096} (mod 4096); "
          f"steal {st:.3f} CPU/s; load {os.getloadavg()[0]:.2f}")
    for a, v in cpu.items():
        print(f"  {a}: median {med[a]:.3f} us (" + " ".join(f"{x:.2f}" for x in v) + ")")
    print(f"  cached/fresh {med['cached'] / med['fresh']:.3f}; cached/canary {med['cached'] / med['canary']:.3f}; "
          f"fresh/canary {med['fresh'] / med['canary']:.3f}")


if __name__ == "__main__":
    main()
