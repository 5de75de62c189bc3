"""Where a running stream's output rows come from: ``run_stream`` over the
stream benchmark's shot (sand_target, ``ten``, 30 coils, 1 % noise, seed 1)
from a Tracker already running, in blocks of 64 as fast as possible, to a
publisher that keeps each block's bytes, alternated in one process: the
Tracker as its start leaves it (its first two chunks of output rows made
and written at the start: ``ukf._chunk_rows(c, touch=True)``) against the
same Tracker with no chunk yet (as before session 17: the rows' chunks made
in the stream, their pages first touched by the rows written); CPU time a
sample, and whether the two texts are identical but for ``latency_s``.

Usage: python benchmarks/stream_rows.py [PAIRS] [RATE]
"""

from __future__ import annotations

import copy
import os
import re
import sys
import time

import numpy as np
from stream import alternated, medians, running_frames, shot_at

from magfilter.estimators import ukf
from magfilter.stream import run_stream


class _Keep:
    """A publisher that keeps each block's bytes."""

    def __init__(self) -> None:
        self.parts: list[bytes] = []

    def lines(self, buf: np.ndarray, ends: np.ndarray) -> None:
        self.parts.append(buf.tobytes())


def main() -> None:
    pairs = int(sys.argv[1]) if len(sys.argv) > 1 else 8
    shot = shot_at(float(sys.argv[2]) if len(sys.argv) > 2 else 1e5)
    tr0, n, frames = running_frames(shot)
    assert tr0._chunk and tr0._spare and tr0._chunk_at == 0, "the start made no chunks"

    def timed(chunks: bool):
        def run():
            tr, pub = copy.deepcopy(tr0), _Keep()     # (a copy's chunks are written: touched, as at the start)
            if not chunks:
                tr._chunk, tr._spare, tr._chunk_at = (), (), ukf.ROWS
            c0 = time.process_time()
            run_stream(shot.coils, frames(), pub, tracker=tr)
            cpu = (time.process_time() - c0) / n * 1e6
            return cpu, re.sub(rb'"latency_s": [^}]*', b"", b"".join(pub.parts))
        return run

    fns = {"chunks made at the start": timed(True), "chunks made in the stream": timed(False)}
    texts = {a: f()[1] for a, f in fns.items()}
    cpu = alternated({a: lambda f=f: f()[0] for a, f in fns.items()}, pairs)
    a, b = texts.values()
    nl = a.count(b"\n")
    print(f"{shot.sample_rate:.0f} Hz, {n} running samples in blocks of 64; {nl} lines, identical text "
          f"but for latency_s: {a == b}")
    print("\n".join(medians(cpu)))
    d = np.array(cpu["chunks made at the start"]) - np.array(cpu["chunks made in the stream"])
    print(f"median of the pair differences (at the start - in the stream) {np.median(d):.3f} us; "
          f"load {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()
