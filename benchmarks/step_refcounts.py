"""Where numba counts references in the compiled running step: a copy of
:func:`magfilter.estimators.ukf.causal_block` compiled here with debug
information (not cached; the same kernels inlined), run once on the stream
benchmark's shot (sand_target, ``ten``, 30 coils, 1 % noise, seed 1, 100 kHz)
and each ``NRT_incref`` call left in its optimised LLVM IR counted by the
source line it came from (the line of a kernel's decorator: its arguments'
references, taken where an inlined kernel is entered).  Static counts (call
sites), not calls made; which lines run once a sample is read from the
source.  Each is an atomic add unless the array's memory has no reference to
count (:func:`~magfilter.estimators.causal_kernel.borrowed`).

Usage: python benchmarks/step_refcounts.py
"""

from __future__ import annotations

import collections
import re
import types

from numba import njit
from stream import block_runs, shot_at

from magfilter.estimators import ukf


def main() -> None:
    shot = shot_at(1e5)
    _, run = block_runs(shot)
    pf = ukf.causal_block.py_func
    cb = njit(cache=False, error_model="numpy", debug=True)(types.FunctionType(pf.__code__, ukf.__dict__, pf.__name__))
    run(cb)
    ir = next(iter(cb.inspect_llvm().values()))
    locs = {m.group(1): int(m.group(2)) for m in re.finditer(r"^(!\d+) = !DILocation\(line: (\d+),", ir, re.M)}
    count = collections.Counter(locs.get(m.group(1), 0) for m in re.finditer(r"call void @NRT_incref\(.*?!dbg (!\d+)", ir))
    print("NRT_incref call sites in causal_block's IR by source line (any of its inlined kernels' files):")
    for line, n in count.most_common(25):
        print(f"  line {line}: {n}")
    print(f"total {sum(count.values())}")


if __name__ == "__main__":
    main()
