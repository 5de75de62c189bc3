"""Latency of ``magfilter stream``: a sand_target shot on the ten-sensor
(30-coil) layout replayed at its recorded rate (``speed 1``) at 50 kHz and
100 kHz, published as NDJSON to a ZeroMQ PUB socket on loopback with a
subscriber reading it.  Latency is from a sample's scheduled arrival to its
message being handed to the socket.  Also: the filter's own cost per sample
(replay as fast as possible) and how many samples fell behind.

With ``--batch`` the stream publishes one ZeroMQ message a block
(``magfilter stream --batch``) instead of one a line.

Usage: python benchmarks/stream.py [--out benchmarks/results/stream.md] [--rates 50e3,100e3] [--batch]
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import time
import warnings

import numpy as np
from provenance import commit as provenance_commit


def shot_at(rate: float):
    from magfilter.layouts import load_layout
    from magfilter.scenario import load_scenario, simulate

    sc = dataclasses.replace(load_scenario("sand_target"), sample_rate=rate)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return simulate(sc, load_layout("ten"), noise=0.01, seed=1)


def started(shot):
    """A Tracker fed the shot until its filter runs, and the index of the next sample."""
    from magfilter.estimators.ukf import Tracker

    tr = Tracker(shot.coils, noise_std=shot.noise_std)
    k = 0
    while not tr.running:
        tr.step(shot.time[k], shot.voltage[k])
        k += 1
    return tr, k


def block_runs(shot):
    """A Tracker started on ``shot`` (:func:`started`) and ``once(fn, keep)``:
    runs a compiled block step ``fn`` (``ukf.causal_block``'s arguments) over
    the rest of the shot in blocks of 64, from the same filter state each
    time, calling ``keep(rows)`` after each block where given; returns the
    samples run.  The step benchmarks' shared loop (step_inline.py,
    step_reassoc.py, step_variation.py)."""
    tr, k = started(shot)
    f0, i0 = tr._F.copy(), tr._I.copy()
    n = shot.n_samples - k
    ts, vs = shot.time[k:], np.ascontiguousarray(shot.voltage[k:])
    cons = tr._consider_args()

    def once(fn, keep=None) -> int:
        tr._F[:] = f0
        tr._I[:] = i0
        tp = shot.time[k - 1]
        blk = tr._rows(ts[:64], 0)
        for a in range(0, n - 63, 64):
            fn(ts[a:a + 64], tp, vs[a:a + 64], True, tr._F, tr._I, blk.state, blk.covariance, blk.rejected,
               blk.nis, blk.channels_used, 0, *cons)
            if keep is not None:
                keep(blk)
            tp = ts[a + 63]
        return (n // 64) * 64

    return tr, once


def running_frames(shot):
    """A Tracker started on ``shot`` (:func:`started`), the number ``n`` of
    its running samples in whole blocks of 64, and ``frames()``: those
    samples as ``run_stream``'s frames, blocks of 64 stamped when taken (as
    fast as possible).  The stream A/B scripts' shared source (stream_ab.py,
    stream_profile.py)."""
    tr, k = started(shot)
    n = ((shot.n_samples - k) // 64) * 64
    ts, vs = shot.time[k:k + n], np.ascontiguousarray(shot.voltage[k:k + n])

    def frames():
        for a in range(0, n, 64):
            yield ts[a:a + 64], vs[a:a + 64], np.full(64, time.perf_counter())

    return tr, n, frames


def alternated(fns: dict, pairs: int) -> dict[str, list]:
    """Each of ``fns`` (name: a call without arguments that returns its
    figure, e.g. CPU us a sample) run ``pairs`` times in one process,
    alternated: the first round in reverse order, then forward, and so on,
    so that none always runs first.  The A/B scripts' shared loop
    (ndjson_ab.py, stream_ab.py, stream_profile.py, step_reassoc.py,
    step_inline.py).

    Returns
    -------
    dict
        Each name to its figures, in the order run.
    """
    out: dict[str, list] = {a: [] for a in fns}
    for rep in range(pairs):
        for name, f in (fns.items() if rep % 2 else reversed(fns.items())):
            out[name].append(f())
    return out


def medians(cpu: dict[str, list]) -> list[str]:
    """One line a name of :func:`alternated`'s figures: their median and each, CPU us a sample."""
    return [f"{a}: CPU us a sample median {np.median(v):.3f}: " + " ".join(f"{x:.2f}" for x in v)
            for a, v in cpu.items()]


SUBSCRIBER = r"""
import sys, zmq
sub = zmq.Context.instance().socket(zmq.SUB)
sub.setsockopt(zmq.SUBSCRIBE, b"")
sub.setsockopt(zmq.RCVHWM, 0)
sub.connect(sys.argv[1])
n = 0
while sub.poll(60000):
    m = sub.recv()
    if not m:
        break
    n += m.count(b"\n") or 1                      # lines: a batched message holds a block of them
print(n)
"""


def run(shot, speed: float, running: bool = False, batch: bool = False) -> tuple:
    """One stream over ``shot`` to a ZeroMQ PUB on loopback, read by a
    subscriber in a process of its own (so that it takes no time from the
    stream's interpreter).  Returns the stats, wall s, messages received,
    and the stream thread's CPU s.  ``batch``: one message a block
    (``Publisher(batch=True)``, ``magfilter stream --batch``)."""
    import subprocess
    import sys

    import zmq

    from magfilter.stream import Publisher, replay, run_stream

    pub = Publisher("tcp://127.0.0.1:*", 0.0, batch=batch)
    endpoint = pub.sock.getsockopt_string(zmq.LAST_ENDPOINT)
    proc = subprocess.Popen([sys.executable, "-c", SUBSCRIBER, endpoint], stdout=subprocess.PIPE, text=True)
    assert pub.sock.poll(60000), "the subscriber never subscribed"
    pub.sock.recv()
    period = 1.0 / (shot.sample_rate * speed) if speed > 0 else None
    tracker, rest = started(shot) if running else (None, 0)
    if running:
        shot = dataclasses.replace(shot, time=shot.time[rest:], voltage=shot.voltage[rest:])
    t0, c0 = time.perf_counter(), time.thread_time()
    st = run_stream(shot.coils, replay(shot, speed), pub, 1, None, shot.noise_std, period, tracker)
    wall, cpu = time.perf_counter() - t0, time.thread_time() - c0
    pub.close()
    out, _ = proc.communicate(timeout=120)
    return st, wall, int(out.strip() or 0), cpu


def step_costs(shot) -> tuple[str, str]:
    """``Tracker.step`` once running, sample by sample (wall median, CPU
    mean), and ``Tracker.step_block`` over the same samples in blocks of 64
    (CPU per sample)."""
    from magfilter.estimators.ukf import Tracker

    for _ in range(2):                                   # the first pass loads the compiled step
        tr = Tracker(shot.coils, noise_std=shot.noise_std)
        cost, cpus = [], []
        for t, v in zip(shot.time, shot.voltage):
            a0, c0 = time.perf_counter(), time.process_time()
            n_est = len(tr.step(t, v))
            if tr.running and n_est == 1:
                cost.append(time.perf_counter() - a0)
                cpus.append(time.process_time() - c0)
    best = np.inf
    for _ in range(3):
        tr, k = started(shot)
        c0 = time.process_time()
        for i in range(k, shot.n_samples, 64):
            tr.step_block(shot.time[i:i + 64], shot.voltage[i:i + 64])
        best = min(best, (time.process_time() - c0) / (shot.n_samples - k))
    return (f"wall {np.median(cost) * 1e6:.1f} median, CPU {np.mean(cpus) * 1e6:.1f} mean ({len(cost)} running steps)",
            f"{best * 1e6:.1f}")


def breakdown(shot, batch: bool = False) -> list[str]:
    """Where the running stream loop's CPU goes, per sample: the compiled
    block step, the compiled formatting, the ZeroMQ sends (one message a
    line, and one message a block, alternated), in blocks of 64 (best of
    three); the sum with the sends of ``batch``."""
    import zmq

    from magfilter.stream import Publisher, _Lines

    best = [np.inf] * 4
    for _ in range(3):
        tr, k = started(shot)
        n = shot.n_samples - k
        c0 = time.process_time()
        res = [tr.step_block(shot.time[i:i + 64], shot.voltage[i:i + 64]) for i in range(k, shot.n_samples, 64)]
        c1 = time.process_time()
        f = _Lines()
        outs = [f.format(e.time, e.state, e.covariance, np.ones(len(e), bool), e.valid, e.time) for e in res]
        c2 = time.process_time()
        sends = []
        for b in (False, True):
            pub = Publisher("tcp://127.0.0.1:*", 0.0, batch=b)
            sub = zmq.Context.instance().socket(zmq.SUB)
            sub.setsockopt(zmq.SUBSCRIBE, b"")
            sub.connect(pub.sock.getsockopt_string(zmq.LAST_ENDPOINT))
            pub.sock.poll(10000)
            pub.sock.recv()
            c3 = time.process_time()
            for buf, ends, _ in outs:
                pub.lines(buf, ends)
            sends.append((time.process_time() - c3) / n)
            sub.close(linger=0)
            pub.sock.close(linger=0)
        best = [min(b, x) for b, x in zip(best, ((c1 - c0) / n, (c2 - c1) / n, *sends))]
    total = best[0] + best[1] + best[3 if batch else 2]
    return [f"| {shot.sample_rate / 1e3:.0f} kHz | {len(shot.coils)} | {best[0] * 1e6:.1f} | {best[1] * 1e6:.1f} | "
            f"{best[2] * 1e6:.1f} | {best[3] * 1e6:.1f} | {total * 1e6:.1f} |"]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", help="put the tables at the top of this md, keeping what it held below them")
    ap.add_argument("--rates", default="50e3,100e3", help="sample rates, Hz, comma-separated")
    ap.add_argument("--batch", action="store_true", help="one ZeroMQ message a block (magfilter stream --batch)")
    ap.add_argument("--alternate", type=int, default=0, metavar="N",
                    help="also N pairs of 'once running, as fast as possible' runs, a message a line then a "
                         "message a block, alternated (stream loop CPU per sample)")
    a = ap.parse_args()
    load = os.getloadavg()[0]
    rows = ["| rate | coils | samples | mode | latency median (us) | p99 (us) | running: median (us) | "
            "running: p99 (us) | last half of running: median (us) | p99 (us) | valid messages | "
            "fell behind (over 2 ms) | over one period | blocks | messages sent / received | wall (s) | "
            "stream loop CPU per sample (us) |",
            "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    costs = ["| rate | coils | `Tracker.step` once running, sample by sample (us) | `Tracker.step_block`, blocks "
             "of 64, CPU per sample (us) |", "|---|---|---|---|"]
    parts = ["| rate | coils | step_block (us) | formatting (us) | ZeroMQ sends, a message a line (us) | "
             "ZeroMQ sends, a message a block (us) | sum (us) |", "|---|---|---|---|---|---|---|"]
    alt = ["| rate | coils | pairs | a message a line: loop CPU per sample (us) | a message a block (us) | "
           "median, a line (us) | median, a block (us) | median of the pairs' differences (us) | "
           "every line received |", "|---|---|---|---|---|---|---|---|---|"]
    for rate in (float(r) for r in a.rates.split(",")):
        shot = shot_at(rate)
        run(shot, 0.0, batch=a.batch)                    # compile and warm up
        for speed, running in ((1.0, False), (0.0, False), (0.0, True), (1.0, True), (0.1, True)):
            st, wall, recv, cpu = run(shot, speed, running, a.batch)
            lat = np.asarray(st.latencies) * 1e6
            ok = np.asarray(st.valid)
            mode = ("from the first sample, " if not running else "once running, ") + (
                "as fast as possible (blocks of 64)" if speed == 0 else f"speed {speed:g} ({rate * speed / 1e3:g} kHz)")
            okl = lat[ok]
            okl = okl[okl.size // 2:]                    # the last half of the valid messages

            def q(a):
                return f"{np.median(a):.0f} | {np.percentile(a, 99):.0f}" if a.size else "- | -"

            over = int(np.sum(lat > 1e6 / (rate * speed))) if speed else "-"
            rows.append(f"| {rate / 1e3:.0f} kHz | {len(shot.coils)} | {st.samples} | {mode} | {q(lat)} | "
                        f"{q(lat[ok])} | {q(okl)} | {int(ok.sum())} | {st.behind if speed else '-'} | {over} | "
                        f"{st.blocks} | {st.messages} / {recv} | {wall:.3f} | "
                        f"{f'{1e6 * cpu / st.samples:.1f}' if speed == 0 else '-'} |")
            print(rows[-1], flush=True)
        one, blk = step_costs(shot)
        costs.append(f"| {rate / 1e3:.0f} kHz | {len(shot.coils)} | {one} | {blk} |")
        parts += breakdown(shot, a.batch)
        pairs = []
        for _ in range(a.alternate):
            pairs.append([run(shot, 0.0, True, b) for b in (False, True)])
        if pairs:
            cpu = np.array([[1e6 * r[3] / r[0].samples for r in p] for p in pairs])
            ok = all(r[0].messages == r[2] for p in pairs for r in p)
            alt += [f"| {rate / 1e3:.0f} kHz | {len(shot.coils)} | {len(pairs)} | "
                    + ", ".join(f"{x:.1f}" for x in cpu[:, 0]) + " | " + ", ".join(f"{x:.1f}" for x in cpu[:, 1])
                    + f" | {np.median(cpu[:, 0]):.1f} | {np.median(cpu[:, 1]):.1f} | "
                    f"{np.median(cpu[:, 0] - cpu[:, 1]):.2f} | {'yes' if ok else 'NO'} |"]
            print(alt[-1], flush=True)
    text = "\n".join([
        "Latency of `magfilter stream` (benchmarks/stream.py): sand_target on the `ten` layout (30 coils), "
        "noise 0.01, replayed to a ZeroMQ PUB on loopback with one subscriber (a process of its own), "
        + ("one message a block (`--batch`: the block's lines, each ending in a newline; 'received' counts "
           "lines). " if a.batch else "one message a line. ") +
        f"Code: commit {provenance_commit()}.",
        f"Machine: 2 cores shared with other jobs (1-minute load average {load:.1f} at the start) and the "
        f"benchmark run at nice {os.nice(0)}, so wall-clock latencies are upper bounds, far above what a dedicated "
        "core gives; the CPU time per sample (thread or process CPU time; on this VM it grows with the load too, by up to "
        "~80 % between processes: stream.md, session 16) "
        "is the figure that decides whether one core can keep up: it must stay below the sample period (20 us "
        "at 50 kHz, 10 us at 100 kHz). 'Stream loop CPU per sample' is the CPU time of the thread running the "
        "stream (replay, `Tracker.step_block`, message formatting, the socket sends) per sample, in the runs as "
        "fast as possible (at a given speed the replay's wait spins, and would count).", "",
        *rows, "",
        "The stream works in blocks: every sample that has arrived while the previous block was handled makes "
        "the next block (replayed at a speed: every sample due by then; as fast as possible: 64 at a time). "
        "Latency is from a sample's scheduled arrival to the end of the send of its block. "
        "'Fell behind' counts the messages that left more than the latency budget (2 ms, or one sample period "
        "if longer) after their sample arrived; 'over one period' counts those later than one sample period "
        "(the former definition of falling behind, which a block-wise stream meets only with blocks of one). "
        "The samples buffered while the filter waits for its seed are published in one burst when it starts, "
        "and count as behind. 'Running' columns are the messages of valid estimates only. While the filter "
        "waits for the signal it tries its start (the batch start by default) every 16 samples, and each try "
        "blocks the stream (its cost: `stream_start.md`). The "
        "'once running' rows start the stream with a Tracker already fed the shot up to its seed (as fast as "
        "possible) and replay the rest at the given speed: the latency of a running filter, without the seed's "
        "wait.", "",
        *costs, "",
        "Where the running stream loop's CPU goes, per sample (best of three, blocks of 64; process CPU time; "
        "the two ZeroMQ sends alternated in each of the three; the sum with the sends of this run: "
        + ("a message a block" if a.batch else "a message a line") + "):", "",
        *parts, "",
        *(["Alternated in this process: 'once running, as fast as possible (blocks of 64)', a message a line "
           "then a message a block (`--batch`), each pair one after the other; stream loop CPU (thread) per "
           "sample; the subscriber counts lines:", "", *alt, ""] if a.alternate else []),
        f"Load average at the end: {os.getloadavg()[0]:.1f}."])
    print(text)
    if a.out:
        old = ""
        if os.path.exists(a.out):
            with open(a.out) as fh:
                old = fh.read()
        head, sep, rest = old.partition("\n## ")
        title = head if sep else "# `magfilter stream` latency (`benchmarks/stream.py`)\n"
        with open(a.out, "w") as fh:
            fh.write(title.rstrip() + "\n\n## New run (commit " + provenance_commit() + ")\n\n" + text + "\n\n"
                     + (("## " + rest) if sep else "") )


if __name__ == "__main__":
    main()
