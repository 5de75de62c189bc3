"""``magfilter stream``: the causal filter sample by sample, estimates as NDJSON.

Sources: a shot file replayed at its recorded rate times ``speed`` (``speed``
0: as fast as possible), or float32 frames of the C voltages of a layout
(little-endian, one frame = C values, times ``k / sample_rate``) from standard
input or a ZeroMQ SUB socket (each message one or more whole frames; an empty
message ends the stream).  Frames are read in a thread of their own and
stamped on arrival, so time a frame waits while the filter is busy counts as
latency.

Each sample goes through :meth:`magfilter.estimators.ukf.Tracker.step`.  One
JSON line per sample (or every ``every``-th) is published, with the
contract's fields ``t``, ``state``, ``std``, ``valid`` and ``latency_s``
(from the sample's arrival to the message).  While the filter waits for the
signal the message has ``valid`` false and ``state``/``std`` null; when the
filter starts, the estimates of the buffered samples since its first sample
are published at once (a second, valid message for those ``t``), and so are
they when the filter restarts from a new seed after a divergence (the last
message for a ``t`` is the one that counts).

Nothing is dropped: the ZeroMQ queues are unbounded (high-water mark 0), and
a sample whose estimate leaves later than one sample period after the sample
arrived is counted as *fell behind* (the first one is reported at once); the
count, the latency median and 99th percentile go to standard error at the end
(and in :class:`StreamStats`).  On ZeroMQ an empty message follows the last
line: the end of the stream.
"""

from __future__ import annotations

import json
import math
import sys
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field

import numpy as np

from .data import CoilArray, MagfilterError


@dataclass
class StreamStats:
    """What a stream did: samples in, messages out, samples that fell behind
    (estimate later than one sample period after the sample arrived), and
    every message's latency, s, and valid flag."""

    samples: int = 0
    messages: int = 0
    behind: int = 0
    period: float | None = None
    latencies: list = field(default_factory=list)
    valid: list = field(default_factory=list)

    def fell_behind(self, k: int, t: float) -> None:
        """Count a sample that fell behind; the first one is reported at once."""
        if self.behind == 0:
            import warnings

            warnings.warn(f"stream: fell behind at sample {k} (t = {t:.6g} s): its estimate left more than one "
                          f"sample period after it arrived; counting, nothing is dropped", stacklevel=3)
        self.behind += 1

    def summary(self) -> str:
        lat = np.asarray(self.latencies)
        q = (f"latency median {np.median(lat) * 1e6:.0f} us, 99th percentile {np.percentile(lat, 99) * 1e6:.0f} us"
             if lat.size else "no messages")
        per = (f"fell behind on {self.behind} (estimate later than one sample period, "
               f"{self.period * 1e6:.3g} us, after arrival)" if self.period else "replayed as fast as possible")
        return f"stream: {self.samples} samples in, {self.messages} messages out, {per}; {q}; nothing dropped"


def message(t: float, state: np.ndarray | None, cov: np.ndarray | None, valid: bool,
            arrival: float) -> tuple[str, float]:
    """One NDJSON line (contract fields; non-finite numbers become null) and its latency, s.

    The common case (finite state and std) is formatted directly, as
    ``json.dumps`` would (floats as ``repr``); the rest goes through
    ``json.dumps``."""
    if state is not None:
        std = np.sqrt(np.clip(np.diagonal(cov), 0.0, None))
        if np.isfinite(state).all() and np.isfinite(std).all():
            lat = time.perf_counter() - arrival
            return (f'{{"t": {float(t)!r}, "state": {state.tolist()!r}, "std": {std.tolist()!r}, '
                    f'"valid": {"true" if valid else "false"}, "latency_s": {lat!r}}}'), lat
    else:
        std = None

    def fl(a):
        return None if a is None else [x if math.isfinite(x) else None for x in map(float, a)]

    body = {"t": float(t), "state": fl(state), "std": fl(std), "valid": bool(valid)}
    lat = time.perf_counter() - arrival
    body["latency_s"] = lat
    return json.dumps(body, allow_nan=False), lat


def run_stream(coils: CoilArray, frames: Iterable[tuple[float, np.ndarray, float]], send: Callable[[str], None],
               every: int = 1, config: dict | None = None, noise_std: np.ndarray | None = None,
               period: float | None = None, tracker=None) -> StreamStats:
    """Filter ``frames`` (``(t, voltages, arrival)`` with ``arrival`` a
    ``time.perf_counter()`` reading) and ``send`` one line per published sample.

    Parameters
    ----------
    every : int
        Publish samples whose index is a multiple of ``every``.
    period : float, optional
        Time between arrivals, s; a sample whose estimate leaves later than
        this after its arrival counts as fallen behind.
    tracker : Tracker, optional
        Go on with this (possibly running) tracker instead of a new one.
    """
    from .estimators.ukf import Tracker

    tracker = tracker or Tracker(coils, config, noise_std)
    st = StreamStats(period=period)
    arrivals: list[float] = []                            # every sample's arrival (a backlog's estimates)
    base = tracker.samples                                # a running tracker's samples before these
    for k, (t, v, arrival) in enumerate(frames):
        st.samples += 1
        arrivals.append(arrival)
        ests = tracker.step(t, v)
        late = False
        if not ests:
            if k % every == 0:
                line, lat = message(t, None, None, False, arrival)
                send(line)
                st.messages += 1
                st.latencies.append(lat)
                st.valid.append(False)
            if period is not None and time.perf_counter() - arrival > period:
                st.fell_behind(k, t)
            continue
        # one estimate, or a backlog (the start, or a restart after a divergence: the
        # samples since the new seed, published again)
        for e in ests:
            i = e.index - base
            if i % every:
                continue
            line, lat = message(e.time, e.state, e.covariance, e.valid, arrivals[i])
            send(line)
            st.messages += 1
            st.latencies.append(lat)
            st.valid.append(bool(e.valid))
            late = late or (period is not None and lat > period)
        if period is not None and (late or time.perf_counter() - arrival > period):
            st.fell_behind(k, t)
    return st


def replay(shot, speed: float = 0.0) -> Iterator[tuple[float, np.ndarray, float]]:
    """A shot's samples at ``speed`` times the recorded rate (0: at once).
    A sample's arrival is its scheduled time (or, at speed 0, when it is taken)."""
    start = time.perf_counter()
    t0 = float(shot.time[0])
    for t, v in zip(shot.time, shot.voltage):
        if speed > 0:
            due = start + (float(t) - t0) / speed
            while True:
                left = due - time.perf_counter()
                if left <= 0:
                    break
                if left > 2e-3:
                    time.sleep(left - 1e-3)
            yield float(t), v, due
        else:
            yield float(t), v, time.perf_counter()


def frames_from_file(fh, channels: int, rate: float) -> Iterator[tuple[float, np.ndarray, float]]:
    """float32 frames of ``channels`` voltages from a binary stream, until EOF."""
    size = 4 * channels
    k = 0
    while True:
        buf = fh.read(size)
        if not buf:
            return
        while len(buf) < size:
            more = fh.read(size - len(buf))
            if not more:
                raise MagfilterError("stdin", "frames", f"ends inside a frame ({len(buf)} of {size} bytes)")
            buf += more
        arrival = time.perf_counter()
        yield k / rate, np.frombuffer(buf, "<f4").astype(np.float64), arrival
        k += 1


def frames_from_zmq(address: str, channels: int, rate: float) -> Iterator[tuple[float, np.ndarray, float]]:
    """float32 frames from a ZeroMQ SUB socket connected to ``address``; an
    empty message ends the stream."""
    zmq = _zmq()
    ctx = zmq.Context.instance()
    sock = ctx.socket(zmq.SUB)
    sock.setsockopt(zmq.RCVHWM, 0)
    try:
        sock.connect(address)
    except zmq.ZMQError as e:
        raise MagfilterError(address, "--subscribe", f"cannot connect ({e})") from None
    sock.setsockopt(zmq.SUBSCRIBE, b"")
    k = 0
    try:
        while True:
            buf = sock.recv()
            arrival = time.perf_counter()
            if not buf:
                return
            if len(buf) % (4 * channels):
                raise MagfilterError(address, "frames", f"a message of {len(buf)} bytes is not whole frames of "
                                                        f"{channels} float32")
            for row in np.frombuffer(buf, "<f4").reshape(-1, channels):
                yield k / rate, row.astype(np.float64), arrival
                k += 1
    finally:
        sock.close(linger=0)


def received(frames: Iterator[tuple[float, np.ndarray, float]]) -> Iterator[tuple[float, np.ndarray, float]]:
    """Read ``frames`` in a thread of its own, into an unbounded queue, so that
    each frame is stamped when it arrives even while the filter is busy (the
    stamp is otherwise taken only when the filter asks for the next frame, and
    time spent waiting in the pipe or socket would not count as latency).
    Errors of the reader are raised here."""
    import queue
    import threading

    q: queue.SimpleQueue = queue.SimpleQueue()
    end = object()

    def read() -> None:
        try:
            for item in frames:
                q.put(item)
        except BaseException as e:  # handed to the consumer, raised there
            q.put(e)
        q.put(end)

    threading.Thread(target=read, daemon=True, name="magfilter-stream-reader").start()
    while True:
        item = q.get()
        if item is end:
            return
        if isinstance(item, BaseException):
            raise item
        yield item


def _zmq():
    try:
        import zmq
    except ImportError:
        raise MagfilterError("stream", "zmq", "ZeroMQ needs pyzmq: pip install 'magfilter[stream]'") from None
    return zmq


class Publisher:
    """Lines to standard output (``-``) or a ZeroMQ PUB socket bound to an
    address (an XPUB, so that ``wait`` seconds can be spent waiting for the
    first subscriber)."""

    def __init__(self, address: str, wait: float = 0.0):
        self.address = address
        self.sock = None
        if address == "-":
            return
        zmq = _zmq()
        self.sock = zmq.Context.instance().socket(zmq.XPUB)
        self.sock.setsockopt(zmq.SNDHWM, 0)
        try:
            self.sock.bind(address)
        except zmq.ZMQError as e:
            self.sock.close(linger=0)
            raise MagfilterError(address, "--publish", f"cannot bind ({e})") from None
        if wait > 0 and self.sock.poll(int(wait * 1000)):
            self.sock.recv()                     # the subscription message

    def __call__(self, line: str) -> None:
        if self.sock is None:
            sys.stdout.write(line + "\n")
        else:
            self.sock.send_string(line)

    def close(self) -> None:
        if self.sock is None:
            sys.stdout.flush()
        else:
            self.sock.send(b"")                  # end of stream
            self.sock.close(linger=10000)
