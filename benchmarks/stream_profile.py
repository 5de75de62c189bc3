"""Where the running stream loop's time goes: ``run_stream`` over the stream
benchmark's shot (sand_target, ``ten``, 30 coils, 1 % noise, seed 1) from a
Tracker already running, in blocks of 64 as fast as possible, to a publisher
that only takes each block's bytes (no socket), alternated in one process
with the loop's two compiled calls alone over the same blocks from the same
state (:func:`magfilter.estimators.ukf.causal_block` into fixed output rows,
then :func:`magfilter.ndjson.lines`), and those calls into the rows
``Tracker._rows`` hands out (as ``step_block``), and the running stream's
own compiled calls as it makes them (``Tracker.step_rows`` into fixed rows,
``format_since``, ``record_since``); CPU time a sample.  The difference is
the per-block Python (``run_stream``, ``Tracker.step_block``, the
publisher's bytes) and whatever the fresh output rows cost.

Usage: python benchmarks/stream_profile.py [PAIRS] [RATE]
"""

from __future__ import annotations

import copy
import os
import sys
import time

import numpy as np
from stream import alternated, medians, running_frames, shot_at

from magfilter.estimators import ukf
from magfilter.ndjson import LINE_BYTES, POW_HI, POW_LO, lines
from magfilter.stream import StreamStats, _Lines, run_stream


class _Bytes:
    """A publisher that takes each block's bytes and sends nothing."""

    def lines(self, buf: np.ndarray, ends: np.ndarray) -> None:
        buf.tobytes()


def main() -> None:
    pairs = int(sys.argv[1]) if len(sys.argv) > 1 else 6
    shot = shot_at(float(sys.argv[2]) if len(sys.argv) > 2 else 1e5)
    tr0, n, frames = running_frames(shot)
    k = tr0.samples                                      # (the samples started() fed it)
    ts, vs = shot.time[k:k + n], np.ascontiguousarray(shot.voltage[k:k + n])

    def stream() -> float:
        tr = copy.deepcopy(tr0)
        c0 = time.process_time()
        run_stream(shot.coils, frames(), _Bytes(), tracker=tr)
        return (time.process_time() - c0) / n * 1e6

    out, ends, ok = np.empty(64 * LINE_BYTES, np.uint8), np.empty(64, np.int64), np.empty(64, bool)
    has = np.ones(64, bool)

    def compiled(rows: bool = False) -> float:
        tr = copy.deepcopy(tr0)
        cons = tr._consider_args()
        blk = tr._rows(ts[:64], 0)
        tp = tr._t_last
        c0 = time.process_time()
        for a in range(0, n, 64):
            if rows:
                blk = tr._rows(ts[a:a + 64], a)
            ukf.causal_block(ts[a:a + 64], tp, vs[a:a + 64], True, tr._F, tr._I, blk.state, blk.covariance,
                             blk.rejected, blk.nis, blk.channels_used, 0, *cons)
            lines(ts[a:a + 64], blk.state, blk.covariance, has, blk.valid, ts[a:a + 64], out, ends, ok, POW_HI,
                  POW_LO)
            tp = ts[a + 63]
        return (time.process_time() - c0) / n * 1e6

    rows = (np.empty((64, 12)), np.empty((64, 12, 12)), np.empty((64, len(shot.coils)), bool), np.empty(64),
            np.empty(64, np.int64))

    def stream_calls() -> float:
        tr, fmt, st = copy.deepcopy(tr0), _Lines(), StreamStats()
        arr, iota = np.full(n, time.perf_counter()), np.arange(64)
        c0 = time.process_time()
        for a in range(0, n, 64):
            tr.step_rows(ts[a:a + 64], vs[a:a + 64], *rows)
            buf, _ = fmt.format_since(ts[a:a + 64], rows[0], rows[1], has, has, arr, iota, -a, time.perf_counter())
            buf.tobytes()
            st.record_since(fmt.arrival, time.perf_counter(), has)
        return (time.process_time() - c0) / n * 1e6

    fns = {"run_stream": stream, "compiled calls alone": compiled,
           "compiled calls, the Tracker's fresh rows": lambda: compiled(True),
           "the stream's calls (step_rows, format_since, record_since)": stream_calls}
    for f in fns.values():
        f()
    cpu = alternated(fns, pairs)
    print(f"{shot.sample_rate:.0f} Hz, {n} running samples in blocks of 64")
    print("\n".join(medians(cpu)))
    d = np.array(cpu["run_stream"]) - np.array(cpu["compiled calls alone"])
    r = np.array(cpu["compiled calls, the Tracker's fresh rows"]) - np.array(cpu["compiled calls alone"])
    q = np.array(cpu["the stream's calls (step_rows, format_since, record_since)"]) - np.array(cpu["compiled calls alone"])
    print(f"median of the differences: run_stream - compiled calls alone {np.median(d):.3f} us, of which the "
          f"Tracker's output rows (Tracker._rows) {np.median(r):.3f} us; the stream's calls - compiled calls "
          f"alone {np.median(q):.3f} us, run_stream - the stream's calls {np.median(d - q):.3f} us; "
          f"load {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()
