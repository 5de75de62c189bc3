"""The stream's block calls that find the latencies in compiled code
(:meth:`magfilter.stream._Lines.format_since`,
:meth:`magfilter.stream.StreamStats.record_since`) against the numpy
arithmetic they replace."""

from __future__ import annotations

import numpy as np

from magfilter.stream import StreamStats, _Lines


def test_format_since_is_format_of_the_latencies_it_finds():
    """The lines of ``now - arrivals[index - off]``, byte for byte those of
    :meth:`_Lines.format` given those latencies (the json.dumps line of a
    number out of range too); None for an index outside the arrivals."""
    rng = np.random.default_rng(3)
    n = 40
    x = rng.normal(size=(n, 12))
    cov = np.zeros((n, 12, 12))
    cov[:, np.arange(12), np.arange(12)] = rng.random((n, 12))
    x[5, 2] = 1e-300                                     # out of the formatter's range: json.dumps
    t = np.arange(n) / 1e5
    has, valid = np.ones(n, bool), rng.random(n) < 0.5
    arrivals = rng.random(300) * 1e3
    index = np.array([7, 9, 8, *range(20, 57)], np.int64) + 1000   # not in order, with a gap
    now = 1000.5
    lat = now - arrivals[index - 1000]
    ref = _Lines().format(t, x, cov, has, valid, lat)
    fmt = _Lines()
    buf, ends = fmt.format_since(t, x, cov, has, valid, arrivals, index, 1000, now)
    assert buf.tobytes() == ref[0].tobytes() and np.array_equal(ends, ref[1]) and not ref[2][5]
    assert np.array_equal(fmt.latency[:n], lat) and np.array_equal(fmt.arrival[:n], arrivals[index - 1000])
    assert fmt.format_since(t, x, cov, has, valid, arrivals, index, 1001 + 56, now) is None   # before them
    assert fmt.format_since(t, x, cov, has, valid, arrivals[:56], index, 1000, now) is None   # past them
    big = _Lines()                                       # more than its buffers hold: grown
    assert big.format_since(np.arange(300) / 1e5, np.zeros((300, 12)), np.zeros((300, 12, 12)), np.ones(300, bool),
                            np.ones(300, bool), arrivals, np.arange(300), 0, now)[1].size == 300


def test_record_since_records_as_record_and_counts_the_late():
    """The same latencies and flags held as :meth:`StreamStats.record` holds
    them (past ``keep`` too), and the count and first of those past the limit."""
    rng = np.random.default_rng(4)
    a, b = StreamStats(keep=100, period=1e-5, budget=2e-3), StreamStats(keep=100, period=1e-5, budget=2e-3)
    for _ in range(60):
        arr, valid, now = rng.random(7) * 1e-2, rng.random(7) < 0.5, 1e-2 + rng.random() * 1e-3
        a.record(now - arr, valid)
        late, first = b.record_since(arr, now, valid)
        over = (now - arr) > 2e-3
        assert late == over.sum() and first == (int(np.argmax(over)) if over.any() else -1)
    assert np.array_equal(a.latencies, b.latencies) and np.array_equal(a.valid, b.valid)
    assert (a.messages, a.released, a.blocks) == (b.messages, b.released, b.blocks) and a.released > 0
    free = StreamStats()                                 # no period: nothing late
    assert free.record_since(np.zeros(3), 1e3, np.ones(3, bool)) == (0, -1)
