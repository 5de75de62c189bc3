"""``magfilter stream``: the causal filter sample by sample, estimates as NDJSON.

Sources: a shot file replayed at its recorded rate times ``speed`` (``speed``
0: as fast as possible), or float32 frames of the C voltages of a layout
(little-endian, one frame = C values, times ``k / sample_rate``) from standard
input or a ZeroMQ SUB socket (each message one or more whole frames; an empty
message ends the stream).  Frames are read in a thread of their own and
stamped on arrival, so time a frame waits while the filter is busy counts as
latency.

The stream works in blocks: every frame that has arrived while the previous
block was being handled makes the next block.  While the filter waits for
the signal the samples go one by one through
:meth:`magfilter.estimators.ukf.Tracker.step`; once it runs, a block is one
compiled call into the stream's own rows, reused block after block
(:meth:`~magfilter.estimators.ukf.Tracker.step_rows`, the running case of
:meth:`~magfilter.estimators.ukf.Tracker.step_block`, equal to the bit to
the step sample by sample), its lines are formatted in one
compiled call (:func:`magfilter.ndjson.lines`, numbers that read back as the
same doubles) and handed over at once: one write to standard output, one
ZeroMQ message per line (or, opt-in, one message per block of
newline-ended lines: :class:`Publisher`'s ``batch``).  One JSON line per sample (or every ``every``-th)
is published, with the contract's fields ``t``, ``state``, ``std``,
``valid`` and ``latency_s`` (from the sample's arrival to the start of its
block's formatting).  While the filter waits for the signal the message has
``valid`` false and ``state``/``std`` null; when the filter starts, the
estimates of the buffered samples since its first sample are published at
once (a second, valid message for those ``t``), and so are they when the
filter restarts from a new seed after a divergence (the last message for a
``t`` is the one that counts).

Nothing is dropped: the ZeroMQ queues are unbounded (high-water mark 0), and
a sample whose estimate leaves later than the latency budget
(:data:`LATENCY_BUDGET`, 2 ms, or one sample period if longer) after the
sample arrived is counted as *fell behind* (the first one is reported at
once); the count, the latency median and 99th percentile go to standard
error at the end (and in :class:`StreamStats`).  On ZeroMQ an empty message
follows the last line: the end of the stream.

Memory stays flat however long the stream once the filter runs: the
Tracker holds its latest ``history`` samples in a ring
(:data:`~magfilter.estimators.ukf.HISTORY`), the stream the arrivals of the
samples the Tracker holds, and the stats the latest ``keep`` latencies
(the counts are of every message).  While the filter waits for its start
every sample is held (the start reads them all), and a waiting stretch
costs a copy per sample (:meth:`~magfilter.estimators.ukf.Tracker.wait_block`),
its messages formatted and sent in one call.
"""

from __future__ import annotations

import json
import math
import sys
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field

import numpy as np
from numba import njit

from . import kernel_cache
from .data import CoilArray, MagfilterError
from .ndjson import LINE_BYTES, POW_HI, POW_LO, lines, lines_since

LATENCY_BUDGET = 2e-3
"""Latency, s, beyond which a sample counts as *fell behind* (or one sample
period, if longer): the stream publishes in blocks (every frame that has
arrived goes through the filter and out in one go), so a sample may wait for
the block it arrived in; falling behind is a latency past this budget."""


@dataclass
class StreamStats:
    """What a stream did: samples in, messages out, samples that fell behind
    (estimate later than the latency budget, or one sample period if longer,
    after the sample arrived), and the latest messages' latency, s (from the
    sample's arrival to the end of the send of its block), and valid flag
    (:attr:`latencies`, :attr:`valid`: arrays, one entry a message; at most
    ``keep`` of them, the latest, so that an open-ended stream's memory
    stays flat: past that the older half is let go, :attr:`released`
    counts them).  The counts are of every message.  :attr:`start_check`: what
    the Tracker's latest start checked of its offsets (its
    ``auto_start_offsets_check``, :class:`~magfilter.estimators.offset_states.CausalStartCheck`:
    "not made: ..." where no check is made), in the summary."""

    samples: int = 0
    messages: int = 0
    behind: int = 0
    period: float | None = None
    budget: float = LATENCY_BUDGET
    blocks: int = 0
    keep: int = 1 << 20
    released: int = 0
    start_check: str = ""
    _lat: np.ndarray = field(default_factory=lambda: np.empty(4096), repr=False)
    _ok: np.ndarray = field(default_factory=lambda: np.empty(4096, bool), repr=False)

    @property
    def limit(self) -> float | None:
        """Latency, s, past which a sample counts as fallen behind (None: replayed as fast as possible)."""
        return None if self.period is None else max(self.period, self.budget)

    @property
    def latencies(self) -> np.ndarray:
        """(messages held,) latency of each message, s (the latest :attr:`keep` at most)."""
        return self._lat[:self.messages - self.released]

    @property
    def valid(self) -> np.ndarray:
        """(messages held,) whether each message holds a valid estimate."""
        return self._ok[:self.messages - self.released]

    def record(self, latency: np.ndarray, valid: np.ndarray) -> None:
        """Count a block of messages: their latencies, s, and valid flags."""
        n = latency.shape[0]
        a = self._room(n)
        self._lat[a:a + n] = latency
        self._ok[a:a + n] = valid
        self.messages += n
        self.blocks += 1

    def record_since(self, arrival: np.ndarray, now: float, valid: np.ndarray) -> tuple[int, int]:
        """Count a block of messages as :meth:`record`, the latencies
        ``now - arrival`` (s), in one compiled call; returns how many are past
        :attr:`limit` and the first of them (-1: none; none when no limit)."""
        n = valid.shape[0]
        a = self._room(n)
        limit = self.limit
        late, first = _record_since(self._lat, self._ok, a, arrival, now, valid, math.inf if limit is None else limit)
        self.messages += n
        self.blocks += 1
        return late, first

    def _room(self, n: int) -> int:
        """Where the next ``n`` messages go in the buffers (made room for)."""
        a = self.messages - self.released
        if a + n > self.keep:                    # let the older half go
            h = min(a, max(self.keep // 2 - n, 0))
            self._lat[:h], self._ok[:h] = self._lat[a - h:a], self._ok[a - h:a]
            self.released += a - h
            a = h
        if a + n > self._lat.shape[0]:
            size = max(2 * self._lat.shape[0], a + n)
            lat, ok = np.empty(size), np.empty(size, bool)
            lat[:a], ok[:a] = self._lat[:a], self._ok[:a]
            self._lat, self._ok = lat, ok
        return a

    def fell_behind(self, k: int, t: float, count: int = 1) -> None:
        """Count samples that fell behind; the first one is reported at once."""
        if self.behind == 0:
            import warnings

            warnings.warn(f"stream: fell behind at sample {k} (t = {t:.6g} s): its estimate left more than "
                          f"{self.limit * 1e6:.4g} us after it arrived; counting, nothing is dropped", stacklevel=3)
        self.behind += count

    def summary(self) -> str:
        lat = np.asarray(self.latencies)
        q = (f"latency median {np.median(lat) * 1e6:.0f} us, 99th percentile {np.percentile(lat, 99) * 1e6:.0f} us"
             + (f" (of the last {lat.size} messages)" if self.released else "") if lat.size else "no messages")
        per = (f"fell behind on {self.behind} (estimate later than {self.limit * 1e6:.4g} us after arrival: "
               f"the latency budget or one sample period, {self.period * 1e6:.3g} us, if longer)"
               if self.period else "replayed as fast as possible")
        return (f"stream: {self.samples} samples in, {self.messages} messages out in {self.blocks} blocks, {per}; "
                f"{q}; nothing dropped" + (f"; the start's offsets check: {self.start_check}" if self.start_check
                                           else ""))


@njit(cache=True)
def _record_since(lat: np.ndarray, ok: np.ndarray, a: int, arrival: np.ndarray, now: float, valid: np.ndarray,
                  limit: float) -> tuple[int, int]:
    """:meth:`StreamStats.record_since`'s loop: ``lat[a + i] = now - arrival[i]``,
    ``ok[a + i] = valid[i]``; the count of latencies past ``limit`` and the first one's ``i`` (-1: none)."""
    late, first = 0, -1
    for i in range(valid.shape[0]):
        x = now - arrival[i]
        lat[a + i] = x
        ok[a + i] = valid[i]
        if x > limit:
            if first < 0:
                first = i
            late += 1
    return late, first


def message(t: float, state: np.ndarray | None, cov: np.ndarray | None, valid: bool, latency: float) -> str:
    """One NDJSON line through ``json.dumps`` (contract fields; non-finite
    numbers become null): the reference of :func:`magfilter.ndjson.lines`,
    and the line of a sample with a number outside its range."""
    std = None if state is None else np.sqrt(np.clip(np.diagonal(cov), 0.0, None))

    def one(x):
        x = float(x)
        return x if math.isfinite(x) else None

    def fl(a):
        return None if a is None else [one(x) for x in a]

    body = {"t": one(t), "state": fl(state), "std": fl(std), "valid": bool(valid), "latency_s": one(latency)}
    return json.dumps(body, allow_nan=False)


class _Lines:
    """The byte buffer the compiled formatter writes a block's lines into."""

    def __init__(self) -> None:
        self.out = np.empty(64 * LINE_BYTES, np.uint8)
        self.ends = np.empty(64, np.int64)
        self.ok = np.empty(64, bool)
        self.arrival = np.empty(64)
        self.latency = np.empty(64)

    def format(self, t, state, cov, has, valid, latency) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The block's lines: the bytes, the offset past each line's newline
        and whether the compiled formatter wrote it (else ``json.dumps``).
        The arrays are the formatter's buffers, overwritten by the next call."""
        n = t.shape[0]
        self._grow(n)
        ends, ok = self.ends[:n], self.ok[:n]
        nb = lines(t, state, cov, has, valid, latency, self.out, ends, ok, POW_HI, POW_LO)
        return self._text(nb, ok.all(), t, state, cov, has, valid, latency)

    def format_since(self, t, state, cov, has, valid, arrivals, index, off, now) -> tuple[np.ndarray, np.ndarray]:
        """The block's lines as :meth:`format`, the latencies ``now`` minus
        each sample's arrival ``arrivals[index[i] - off]`` (kept in
        :attr:`arrival`, :attr:`latency`), in one compiled call
        (:func:`magfilter.ndjson.lines_since`).  Returns the bytes and the
        offsets past each newline (buffers overwritten by the next call);
        None where an ``index[i] - off`` is outside ``arrivals``."""
        n = t.shape[0]
        self._grow(n)
        nb, every = lines_since(t, state, cov, has, valid, arrivals, index, off, now, self.arrival, self.latency,
                                self.out, self.ends, self.ok, POW_HI, POW_LO)
        if nb < 0:
            return None
        return self._text(nb, every, t, state, cov, has, valid, self.latency)[:2]

    def _grow(self, n: int) -> None:
        if self.ends.size < n:
            self.out = np.empty(2 * n * LINE_BYTES, np.uint8)
            self.ends = np.empty(2 * n, np.int64)
            self.ok = np.empty(2 * n, bool)
            self.arrival = np.empty(2 * n)
            self.latency = np.empty(2 * n)

    def _text(self, nb, every, t, state, cov, has, valid, latency) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The lines written (``nb`` bytes), those the formatter could not write (not ``every``) by ``json.dumps``."""
        n = t.shape[0]
        ends, ok = self.ends[:n], self.ok[:n]
        buf = self.out[:nb]
        if not every:                            # a number outside the formatter's range: json.dumps
            text = []
            a = 0
            for i in range(n):
                text.append(bytes(buf[a:ends[i]]) if ok[i] else
                            (message(t[i], state[i] if has[i] else None, cov[i], valid[i], latency[i]) +
                             "\n").encode())
                a = ends[i]
            whole = b"".join(text)
            buf = np.frombuffer(whole, np.uint8)
            ends = np.cumsum([len(x) for x in text]).astype(np.int64)
        return buf, ends, ok


def _send_lines(send, buf: np.ndarray, ends: np.ndarray) -> None:
    """A block of lines: through ``send.lines`` (a :class:`Publisher`), else one ``send(line)`` each."""
    if hasattr(send, "lines"):
        send.lines(buf, ends)
        return
    text = bytes(buf).decode("ascii")
    a = 0
    for e in ends:
        send(text[a:e - 1])
        a = e


def _rows(m: int, c: int) -> tuple[np.ndarray, ...]:
    """Rows for ``m`` running estimates of ``c`` channels (:meth:`~magfilter.estimators.ukf.Tracker.step_rows`'s
    state, covariance, gated channels, NIS, channels used), ``m`` true flags (has a state, valid) and the
    indices ``0 .. m - 1``."""
    return (np.empty((m, 12)), np.empty((m, 12, 12)), np.empty((m, c), bool), np.empty(m), np.empty(m, np.int64),
            np.ones(m, bool), np.arange(m))


def run_stream(coils: CoilArray, frames: Iterable[tuple], send: Callable[[str], None], every: int = 1,
               config: dict | None = None, noise_std: np.ndarray | None = None, period: float | None = None,
               tracker=None, budget: float = LATENCY_BUDGET) -> StreamStats:
    """Filter ``frames`` and ``send`` one line per published sample.

    Each item of ``frames`` is a block ``(t, voltages, arrival)``: times (n,),
    voltages (n, C) and arrivals (n,) (``time.perf_counter()`` readings), or
    one sample (a time, a (C,) row, an arrival).  While the filter waits for
    its start the samples go one by one through :meth:`Tracker.step`; once it
    runs, a block goes through :meth:`Tracker.step_rows` in one compiled
    call into the stream's own rows (:meth:`Tracker.step_block` where the
    tracker seeks a re-seed, publishes every ``every``-th sample only or has
    no ``step_rows``), its lines are formatted in one compiled call
    (:func:`magfilter.ndjson.lines`) and handed over at once
    (``send.lines(buf, ends)`` of a :class:`Publisher`: one write, or one
    ZeroMQ message a line, or a block with ``batch``; else ``send(line)`` each).  A line's
    ``latency_s`` is stamped when its block's formatting begins; the
    latencies in the stats run to the end of the block's send.

    Parameters
    ----------
    every : int
        Publish samples whose index is a multiple of ``every``.
    period : float, optional
        Time between arrivals, s (None: replayed as fast as possible, nothing
        counted as behind).
    tracker : Tracker, optional
        Go on with this (possibly running) tracker instead of a new one.
    budget : float
        Latency, s, past which (or past ``period`` if longer) a sample counts
        as fallen behind.
    """
    from .estimators.ukf import Estimates, Tracker

    tracker = tracker or Tracker(coils, config, noise_std)
    c = len(coils)
    st = StreamStats(period=period, budget=budget)
    fmt = _Lines()
    # the arrivals of the samples from a0 on (those the tracker holds: a backlog's estimates)
    arrivals = np.empty(4096)
    a0 = 0
    base = tracker.samples                                # a running tracker's samples before these
    eye = np.zeros((64, 12, 12))                          # the state and covariance of a message without
    none = np.zeros((64, 12))
    has = np.ones(256, bool)                              # every published estimate has a state
    rows = _rows(256, c)                                  # a running block's estimates (Tracker.step_rows)
    step_rows = getattr(tracker, "step_rows", None)       # (a tracker without it: step_block's arrays)

    def publish(t, state, cov, has, valid, src, index, off, kbase) -> None:
        """Message ``j`` of the block: sample ``index[j] - kbase``, arrived at ``src[index[j] - off]``."""
        got = fmt.format_since(t, state, cov, has, valid, src, index, off, time.perf_counter())
        if got is None:
            raise RuntimeError(f"stream: estimate of sample {int(index.min()) - kbase + base} is older than the "
                               "arrival times kept (a bug: its latency would be another sample's)")
        _send_lines(send, *got)
        late, j = st.record_since(fmt.arrival, time.perf_counter(), valid)
        if late:
            st.fell_behind(int(index[j]) - kbase, float(t[j]), late)

    def publish_waiting(t, arr, k0) -> None:
        """The messages of samples ``k0 ..`` kept while the filter waits (valid false, no state)."""
        nonlocal eye, none
        ks = np.arange(k0, k0 + t.shape[0])
        if every > 1:
            keep = ks % every == 0
            t, ks = t[keep], ks[keep]
        m = t.shape[0]
        if m:
            if m > none.shape[0]:
                eye, none = np.zeros((2 * m, 12, 12)), np.zeros((2 * m, 12))
            off = np.zeros(m, bool)
            publish(t, none[:m], eye[:m], off, off, np.asarray(arr, dtype=float), ks, k0, 0)

    def publish_estimates(ests: Estimates) -> None:
        nonlocal has
        if every > 1:
            keep = (ests.index - base) % every == 0
            if not keep.all():
                ests = ests.take(keep)
        m = len(ests)
        if m:
            if m > has.size:
                has = np.ones(2 * m, bool)
            publish(ests.time, ests.state, ests.covariance, has[:m], ests.valid, arrivals, ests.index, base + a0,
                    base)

    for item in frames:
        t, v, arr = item
        t = np.atleast_1d(np.asarray(t, dtype=float))
        v = np.asarray(v, dtype=float).reshape(t.shape[0], c)
        arr = np.asarray(arr, dtype=float)
        if arr.shape != t.shape:
            arr = np.broadcast_to(arr, t.shape)
        n, k0 = t.shape[0], st.samples
        if k0 + n - a0 > arrivals.size:
            drop = min(max(tracker.oldest - base, 0), k0) - a0   # those of samples the tracker no longer holds
            if drop > 0:
                arrivals[:k0 - a0 - drop] = arrivals[drop:k0 - a0]
                a0 += drop
            if k0 + n - a0 > arrivals.size:
                grown = np.empty(max(2 * arrivals.size, k0 + n - a0))
                grown[:k0 - a0] = arrivals[:k0 - a0]
                arrivals = grown
        arrivals[k0 - a0:k0 - a0 + n] = arr
        i = 0
        while i < n and not tracker.running:              # waiting for the start
            j = tracker.wait_block(t[i:], v[i:])          # kept, no try: their messages at once
            if j:
                st.samples += j
                publish_waiting(t[i:i + j], arr[i:i + j], k0 + i)
                i += j
            if i < n:                                     # a sample that tries the start
                st.samples += 1
                ests = tracker.step_block(t[i:i + 1], v[i:i + 1])
                if len(ests):                             # the start: the backlog since the seed
                    publish_estimates(ests)
                else:
                    publish_waiting(t[i:i + 1], arr[i:i + 1], k0 + i)
                i += 1
        if i < n:
            st.samples += n - i
            if every == 1 and step_rows is not None:      # running: the step into the stream's own rows
                if n - i > rows[0].shape[0]:
                    rows = _rows(2 * (n - i), c)
                x, p, rej, nis, used, ones, iota = rows
                vi = np.ascontiguousarray(v[i:])
                while i < n:
                    done, again = step_rows(t[i:], vi, x, p, rej, nis, used)
                    if not done:                          # a re-seed's search (or no start yet): step_block
                        break
                    pub = done - (again is not None)      # (a re-seed's backlog holds the last sample's estimate)
                    if pub:
                        s0 = k0 + i                       # the stream's index of row 0
                        publish(t[i:i + pub], x[:pub], p[:pub], ones[:pub], ones[:pub], arrivals, iota[:pub],
                                a0 - s0, -s0)
                    if again is not None:
                        publish_estimates(again)
                    i += done
                    vi = vi[done:]
            if i < n:
                publish_estimates(tracker.step_block(t[i:], v[i:]))
    st.start_check = (getattr(tracker, "start_info", {}).get("auto_start_offsets_check", "") if tracker.running
                      else "not made: the filter did not start")
    return st


def replay(shot, speed: float = 0.0, block: int = 64) -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """A shot's samples at ``speed`` times the recorded rate, in blocks: each
    block is every sample due by the time the previous one has been handled
    (at least one; a sample's arrival is its scheduled time).  ``speed`` 0:
    as fast as possible, in blocks of ``block`` samples that arrive when
    taken."""
    n = shot.n_samples
    t_all = np.asarray(shot.time, dtype=float)
    v_all = np.asarray(shot.voltage, dtype=float)
    if speed <= 0:
        for a in range(0, n, block):
            b = min(a + block, n)
            yield t_all[a:b], v_all[a:b], np.full(b - a, time.perf_counter())
        return
    start = time.perf_counter()
    due = start + (t_all - t_all[0]) / speed
    a = 0
    while a < n:
        while True:
            left = due[a] - time.perf_counter()
            if left <= 0:
                break
            if left > 2e-3:
                time.sleep(left - 1e-3)
        b = int(np.searchsorted(due, time.perf_counter(), side="right"))
        b = max(b, a + 1)
        yield t_all[a:b], v_all[a:b], due[a:b]
        a = b


def frames_from_file(fh, channels: int, rate: float) -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """float32 frames of ``channels`` voltages from a binary stream, until
    EOF, in blocks: the whole frames of each read (``read1``: what the pipe
    holds, up to 64 KiB), stamped on arrival."""
    size = 4 * channels
    read = getattr(fh, "read1", fh.read)
    k = 0
    rest = b""
    while True:
        buf = read(max(65536 // size, 1) * size)
        if not buf:
            if rest:
                raise MagfilterError("stdin", "frames", f"ends inside a frame ({len(rest)} of {size} bytes)")
            return
        arrival = time.perf_counter()
        buf = rest + buf if rest else buf
        m = len(buf) // size
        rest = buf[m * size:]
        if m:
            v = np.frombuffer(buf, "<f4", count=m * channels).reshape(m, channels).astype(np.float64)
            yield np.arange(k, k + m) / rate, v, np.full(m, arrival)
            k += m


def frames_from_zmq(address: str, channels: int, rate: float) -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """float32 frames from a ZeroMQ SUB socket connected to ``address``, a
    block per message; an empty message ends the stream."""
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
            v = np.frombuffer(buf, "<f4").reshape(-1, channels).astype(np.float64)
            m = v.shape[0]
            yield np.arange(k, k + m) / rate, v, np.full(m, arrival)
            k += m
    finally:
        sock.close(linger=0)


def received(frames: Iterator[tuple]) -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Read ``frames`` (blocks) in a thread of its own, into an unbounded
    queue, so that each frame is stamped when it arrives even while the
    filter is busy (the stamp is otherwise taken only when the filter asks
    for the next frame, and time spent waiting in the pipe or socket would
    not count as latency).  Yields every block that has arrived since the
    last one was taken, joined into one.  Errors of the reader are raised
    here."""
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
    done = False
    while not done:
        items = [q.get()]
        while not q.empty():
            items.append(q.get())
        blocks = []
        for item in items:
            if item is end:
                done = True
                break
            if isinstance(item, BaseException):
                raise item
            blocks.append(item)
        if len(blocks) == 1:
            yield blocks[0]
        elif blocks:
            yield tuple(np.concatenate([np.atleast_1d(b[i]) for b in blocks]) for i in range(3))


def _zmq():
    try:
        import zmq
    except ImportError:
        raise MagfilterError("stream", "zmq", "ZeroMQ needs pyzmq: pip install 'magfilter[stream]'") from None
    return zmq


class Publisher:
    """Lines to standard output (``-``) or a ZeroMQ PUB socket bound to an
    address (an XPUB, so that ``wait`` seconds can be spent waiting for the
    first subscriber).

    On ZeroMQ each line is one message (without its newline), or with
    ``batch`` each block's lines are one message: the lines unchanged, each
    ending in a newline (the last one too), so that a message is exactly
    the bytes standard output would get for the block and a subscriber
    splits it on newlines.  ``batch`` changes nothing on standard output.

    Port ``0`` or ``*`` in ``address`` (``tcp://127.0.0.1:0``) binds an
    ephemeral port; ``endpoint`` is the address bound (ZeroMQ's
    ``LAST_ENDPOINT``; ``None`` on standard output), and with ``announce``
    it is written to standard error as ``publishing on ENDPOINT`` before the
    wait for a subscriber, so that a subscriber in another process can read
    it and connect.
    """

    def __init__(self, address: str, wait: float = 0.0, batch: bool = False, announce: bool = False):
        self.address = address
        self.batch = batch
        self.sock = None
        self.endpoint: str | None = None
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
        self.endpoint = self.sock.getsockopt_string(zmq.LAST_ENDPOINT)
        if announce:
            print(f"publishing on {self.endpoint}", file=sys.stderr, flush=True)
        if wait > 0 and self.sock.poll(int(wait * 1000)):
            self.sock.recv()                     # the subscription message
        # the compiled socket's own send: pyzmq's Python-level send adds only the DRAFT
        # routing_id / group options (unused here), about 0.15 us a message
        base = getattr(zmq, "backend", None)
        base = getattr(base, "Socket", None)
        self._send = base.send.__get__(self.sock) if base and isinstance(self.sock, base) else self.sock.send

    def __call__(self, line: str) -> None:
        if self.sock is None:
            sys.stdout.write(line + "\n")
        else:
            self.sock.send_string(line + "\n" if self.batch else line)

    def lines(self, buf: np.ndarray, ends: np.ndarray) -> None:
        """A block of lines (``buf`` uint8, each line ending in a newline at
        ``ends``): one write to standard output (its bytes, flushed: the
        block leaves now), or one ZeroMQ message a line (without its
        newline), or with ``batch`` one ZeroMQ message of the block's bytes
        (every line ending in its newline)."""
        data = buf.tobytes()
        if self.sock is None:
            out = sys.stdout
            raw = getattr(out, "buffer", None)
            if raw is None:
                out.write(data.decode("ascii"))
                return
            out.flush()                          # what the text layer holds goes first
            raw.write(data)
            raw.flush()
            return
        send = self._send
        if self.batch:
            send(data)
            return
        a = 0
        for e in ends.tolist():
            send(data[a:e - 1])
            a = e

    def close(self) -> None:
        if self.sock is None:
            sys.stdout.flush()
        else:
            self.sock.send(b"")                  # end of stream
            self.sock.close(linger=10000)


kernel_cache.refresh(__name__)   # numba keys this module's cache on its own source only: drop it where its callees changed
