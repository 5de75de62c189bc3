"""The compiled running step of this tree against that of another commit, in
one process: :func:`magfilter.estimators.ukf.causal_block` (cached) and
``causal_block`` with the kernels it inlines (``ukf._INLINED``'s) as they
are at ``REV`` (each one's source ``git show REV:<its module>``, compiled
against its own module's names here, the inlined copies bound to each other
as :func:`~magfilter.estimators.ukf._inline_kernels` binds them; not
cached), alternated over the same blocks of 64 from the same filter state on
the stream benchmark's shot (sand_target, ``ten``, 30 coils, 1 % noise, seed
1); CPU time a sample, whether every output and the filter's buffers are
equal to the bit, and the largest relative difference where not.

Usage: python benchmarks/step_ab.py [REV] [PAIRS] [RATE]
"""

from __future__ import annotations

import ast
import os
import subprocess
import sys
import textwrap
import time
import types

import numpy as np
from numba import njit
from stream import block_runs, shot_at

from magfilter.estimators import ukf


def _source(rev: str, module, name: str) -> str:
    """The source of function ``name`` of ``module`` at ``rev``."""
    path = os.path.relpath(module.__file__, os.path.dirname(os.path.dirname(ukf.__file__)) + "/..")
    src = subprocess.run(["git", "show", f"{rev}:{path}"], capture_output=True, text=True, check=True).stdout
    fn = next(n for n in ast.parse(src).body if isinstance(n, ast.FunctionDef) and n.name == name)
    lines = src.splitlines()
    return textwrap.dedent("\n".join(lines[fn.lineno - 1:fn.end_lineno]))


def block_at(rev: str):
    """``causal_block`` and its inlined kernels as they are at ``rev``."""
    kernels = list(ukf._INLINED)
    scopes, funcs = {}, {}
    for k in kernels:
        mod = sys.modules[k.py_func.__module__]
        g = scopes.setdefault(mod.__name__, dict(vars(mod)))
        exec(_source(rev, mod, k.py_func.__name__), g)
        funcs[k.py_func.__name__] = g[k.py_func.__name__]
    copies = {name: njit(cache=False, fastmath=False, error_model="numpy", inline="always")(f)
              for name, f in funcs.items()}
    for g in scopes.values():
        g.update({name: c for name, c in copies.items() if name in g})
    gu = dict(vars(ukf))
    exec(_source(rev, ukf, "causal_block"), gu)
    gu.update(_iekf_update_inline=copies["iekf_update"], _whiten_one_inline=copies["whiten_one"],
              _cv_predict_inline=copies["cv_predict"], _watch_push_inline=copies["watch_push"])
    gu.update({name: c for name, c in copies.items() if name in gu})
    pf = gu["causal_block"]
    return njit(cache=False, error_model="numpy")(types.FunctionType(pf.__code__, gu, pf.__name__))


def main() -> None:
    rev = sys.argv[1] if len(sys.argv) > 1 else "HEAD"
    pairs = int(sys.argv[2]) if len(sys.argv) > 2 else 12
    shot = shot_at(float(sys.argv[3]) if len(sys.argv) > 3 else 1e5)
    tr, run = block_runs(shot)

    def once(fn):
        out = []
        m = run(fn, lambda blk: out.extend([blk.state.copy(), blk.covariance.copy(), blk.nis.copy(),
                                            blk.rejected.copy(), blk.channels_used.copy()]))
        return m, out + [tr._F.copy(), tr._I.copy()]

    fns = {"this tree": ukf.causal_block, rev: block_at(rev)}
    for f in fns.values():
        once(f)
    cpu = {a: [] for a in fns}
    outs = {}
    for rep in range(pairs):
        for name, f in (fns.items() if rep % 2 else reversed(fns.items())):
            c0 = time.process_time()
            m, outs[name] = once(f)
            cpu[name].append((time.process_time() - c0) / m * 1e6)
    a, b = outs["this tree"], outs[rev]
    same = all(np.array_equal(x, y, equal_nan=True) for x, y in zip(a, b))
    rel = max(float(np.nanmax(np.abs(x - y) / np.maximum(np.abs(y), 1e-300), initial=0.0))
              for x, y in zip(a, b) if x.dtype.kind == "f")
    print(f"{shot.sample_rate:.0f} Hz, {m} running samples in blocks of 64; every output and buffer equal to the "
          f"bit: {same} (largest relative difference {rel:.3g})")
    for name, v in cpu.items():
        print(f"{name}: CPU us a sample min {min(v):.3f} median {np.median(v):.3f}: " + " ".join(f"{x:.2f}" for x in v))
    d = np.array(cpu["this tree"]) - np.array(cpu[rev])
    print(f"median of the pair differences (this tree - {rev}) {np.median(d):.3f} us; load {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()
