"""The compiled NDJSON formatter of this tree against that of another commit,
in one process: :func:`magfilter.ndjson.lines` and the same module's source
at ``REV`` (``git show REV:magfilter/ndjson.py``, compiled here, not cached),
alternated over the same blocks of 64 estimates (the stream benchmark's shot
at 100 kHz: sand_target, ``ten``, 30 coils, 1 % noise, seed 1; latencies
drawn from 10 us to 10 ms); CPU time a sample, and whether the two texts
are identical, byte for byte.

Usage: python benchmarks/ndjson_ab.py [REV] [PAIRS]
"""

from __future__ import annotations

import importlib.util
import os
import subprocess
import sys
import tempfile
import time

import numpy as np
from stream import alternated, medians, shot_at, started

from magfilter.ndjson import LINE_BYTES, POW_HI, POW_LO, lines


def other(rev: str):
    """``lines`` of ``magfilter/ndjson.py`` at ``rev``, compiled without numba's cache."""
    src = subprocess.run(["git", "show", f"{rev}:magfilter/ndjson.py"], capture_output=True, text=True,
                         check=True).stdout.replace("cache=True", "cache=False")
    with tempfile.NamedTemporaryFile("w", suffix=".py", delete=False) as fh:
        fh.write(src)
    spec = importlib.util.spec_from_file_location("ndjson_at_rev", fh.name)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    os.unlink(fh.name)
    return mod.lines


def main() -> None:
    rev = sys.argv[1] if len(sys.argv) > 1 else "HEAD"
    pairs = int(sys.argv[2]) if len(sys.argv) > 2 else 12
    shot = shot_at(1e5)
    tr, k = started(shot)
    ests = tr.step_block(shot.time[k:], shot.voltage[k:])
    n = (len(ests) // 64) * 64
    has = np.ones(64, bool)
    lat = np.random.default_rng(0).uniform(1e-5, 1e-2, n)

    def timed(fn):
        out, ends, ok = np.empty(64 * LINE_BYTES, np.uint8), np.empty(64, np.int64), np.empty(64, bool)

        def run():
            text = []
            c0 = time.process_time()
            for a in range(0, n, 64):
                s = slice(a, a + 64)
                nb = fn(ests.time[s], ests.state[s], ests.covariance[s], has, ests.valid[s], lat[s], out, ends, ok,
                        POW_HI, POW_LO)
                text.append(out[:nb].tobytes())
            return (time.process_time() - c0) / n * 1e6, b"".join(text)
        return run

    fns = {"this tree": timed(lines), rev: timed(other(rev))}
    texts = {a: f()[1] for a, f in fns.items()}
    cpu = alternated({a: lambda f=f: f()[0] for a, f in fns.items()}, pairs)
    a, b = texts.values()
    print(f"{n} lines, {len(a)} bytes; identical text: {a == b}")
    print("\n".join(medians(cpu)))
    d = np.array(cpu["this tree"]) - np.array(cpu[rev])
    print(f"median of the pair differences (this tree - {rev}) {np.median(d):.3f} us; load {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()
