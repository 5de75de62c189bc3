"""Latency of ``magfilter stream``: a sand_target shot on the ten-sensor
(30-coil) layout replayed at its recorded rate (``speed 1``) at 50 kHz and
100 kHz, published as NDJSON to a ZeroMQ PUB socket on loopback with a
subscriber reading it.  Latency is from a sample's scheduled arrival to its
message being handed to the socket.  Also: the filter's own cost per sample
(replay as fast as possible) and how many samples fell behind.

Usage: python benchmarks/stream.py [--out benchmarks/results/stream.md]
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import threading
import time
import warnings

import numpy as np


def _commit() -> str:
    import subprocess

    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                              check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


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


def run(shot, speed: float, running: bool = False) -> tuple:
    import zmq

    from magfilter.stream import Publisher, replay, run_stream

    pub = Publisher("tcp://127.0.0.1:*", 0.0)
    endpoint = pub.sock.getsockopt_string(zmq.LAST_ENDPOINT)
    sub = zmq.Context.instance().socket(zmq.SUB)
    sub.setsockopt(zmq.SUBSCRIBE, b"")
    sub.connect(endpoint)
    assert pub.sock.poll(10000)
    pub.sock.recv()
    got = [0]

    def read():
        while sub.poll(30000):
            if not sub.recv():
                return
            got[0] += 1

    th = threading.Thread(target=read)
    th.start()
    period = 1.0 / (shot.sample_rate * speed) if speed > 0 else None
    tracker, rest = started(shot) if running else (None, 0)
    if running:
        shot = dataclasses.replace(shot, time=shot.time[rest:], voltage=shot.voltage[rest:])
    t0, c0 = time.perf_counter(), time.thread_time()
    st = run_stream(shot.coils, replay(shot, speed), pub, 1, None, shot.noise_std, period, tracker)
    wall, cpu = time.perf_counter() - t0, time.thread_time() - c0
    pub.close()
    th.join(60)
    sub.close(linger=0)
    return st, wall, got[0], cpu


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out")
    a = ap.parse_args()
    load = os.getloadavg()[0]
    rows = ["| rate | coils | samples | mode | latency median (us) | p99 (us) | running: median (us) | "
            "running: p99 (us) | last half of running: median (us) | p99 (us) | valid messages | fell behind | messages sent / received | wall (s) | "
            "stream loop CPU per sample (us) | step cost once running (us) |",
            "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for rate in (50e3, 100e3):
        shot = shot_at(rate)
        run(shot, 0.0)                                   # compile and warm up
        for speed, running in ((1.0, False), (0.0, False), (0.0, True), (1.0, True), (0.1, True), (0.05, True)):
            st, wall, recv, cpu = run(shot, speed, running)
            lat = np.asarray(st.latencies) * 1e6
            ok = np.asarray(st.valid)
            mode = ("from the first sample, " if not running else "once running, ") + (
                "as fast as possible" if speed == 0 else f"speed {speed:g} ({rate * speed / 1e3:g} kHz)")
            okl = lat[ok]
            okl = okl[okl.size // 2:]                    # the last half of the valid messages

            def q(a):
                return f"{np.median(a):.0f} | {np.percentile(a, 99):.0f}" if a.size else "- | -"

            if speed == 0 and not running:
                # filter cost once running: the per-sample step alone
                from magfilter.estimators.ukf import Tracker

                tr = Tracker(shot.coils, noise_std=shot.noise_std)
                cost, cpus = [], []
                for t, v in zip(shot.time, shot.voltage):
                    a0, c0 = time.perf_counter(), time.process_time()
                    n_est = len(tr.step(t, v))
                    if tr.running and n_est == 1:
                        cost.append(time.perf_counter() - a0)
                        cpus.append(time.process_time() - c0)
                step_cost = (f"wall {np.median(cost) * 1e6:.0f} median, CPU {np.mean(cpus) * 1e6:.0f} mean "
                             f"({len(cost)} running steps)" if cost else "-")
            else:
                step_cost = "see the 'as fast as possible' row"
            rows.append(f"| {rate / 1e3:.0f} kHz | {len(shot.coils)} | {st.samples} | {mode} | {q(lat)} | "
                        f"{q(lat[ok])} | {q(okl)} | {int(ok.sum())} | {st.behind if speed else '-'} | {st.messages} / {recv} | "
                        f"{wall:.3f} | {f'{1e6 * cpu / st.samples:.1f}' if speed == 0 else '-'} | {step_cost} |")
    text = "\n".join([
        "Latency of `magfilter stream` (benchmarks/stream.py): sand_target on the `ten` layout (30 coils), "
        f"noise 0.01, replayed to a ZeroMQ PUB on loopback with one subscriber. Code: commit {_commit()}.",
        f"Machine: 2 cores shared with other jobs (1-minute load average {load:.1f} at the start) and the "
        f"benchmark run at nice {os.nice(0)}, so wall-clock latencies are upper bounds, far above what a dedicated "
        "core gives; the CPU time per sample (thread or process CPU time, which the load does not inflate much) "
        "is the figure that decides whether one core can keep up: it must stay below the sample period (20 us "
        "at 50 kHz, 10 us at 100 kHz). 'Stream loop CPU per sample' is the CPU time of the thread running the "
        "stream (replay, `Tracker.step`, message formatting, the socket send) per sample, in the runs as fast "
        "as possible (at a given speed the replay's wait spins, and would count).", "",
        *rows, "",
        "Latency is from a sample's scheduled arrival to its message leaving for the socket. "
        "'Fell behind' counts samples whose estimate left later than one sample period after arrival; "
        "the samples buffered while the filter waits for its seed are published in one burst when it starts, "
        "and count as behind. 'Running' columns are the messages of valid estimates only. While the filter "
        "waits for the signal it tries the pointwise seed every 16 samples, and each try blocks the stream "
        "(that is where most of the wall time goes); once running, one sample costs the 'step cost'. "
        "One core keeps up with a rate only while its period exceeds the step cost. The 'once running' rows "
        "start the stream with a Tracker already fed the shot up to its seed (as fast as possible) and replay "
        "the rest at the given speed: the latency of a running filter, without the seed's wait.", "",
        "The step cost is `Tracker.step` alone once running (the 'as fast as possible' rows' column): one "
        "compiled call per sample since this commit (whitening and masks, predict and update, divergence "
        "watch). Formatting the messages (two lists of 12 floats as JSON) and handing them to the socket, in "
        "Python, make up the rest of the stream loop's CPU per sample.",
        f"Load average at the end: {os.getloadavg()[0]:.1f}."])
    print(text)
    if a.out:
        with open(a.out, "w") as fh:
            fh.write(text + "\n")


if __name__ == "__main__":
    main()
