"""Compiled NDJSON lines of the live output (``magfilter stream``).

:func:`lines` writes a block of estimates as the contract's "Live output"
lines (``t``, ``state``, ``std``, ``valid``, ``latency_s``; one JSON object
per line, ``json.dumps``'s separators) into a byte buffer in one compiled
call, instead of one Python ``json`` call per sample.

Numbers are written with 17 significant digits (trailing zeros dropped),
which identifies every double: the decimal is within half a unit of the
17th digit of the double (the digits come from the double times a power of
ten in double-double arithmetic, about 100 bits, so the rounding to the
17th digit is off by at most one unit in the rare near-ties), and half a
unit (at most 5e-17 of the leading digit) is less than half the double's
spacing (at least 1.1e-16 of it), so ``float(text)`` gives back the same
double; a one-unit slip (at most 1e-16) still does.  The tests check it on
random doubles of every magnitude.  Non-finite numbers become ``null``, as
the contract asks.  Magnitudes below 1e-280 or from 1e280 up (never a state,
std, time or latency of a real record) are flagged and their line is left
to ``json.dumps`` by the caller.
"""

from __future__ import annotations

import math
from fractions import Fraction

import numpy as np
from numba import njit

_K0 = -300
"""Exponent of the first entry of the power-of-ten tables."""


def _powers() -> tuple[np.ndarray, np.ndarray]:
    ks = range(_K0, 301)
    hi = np.empty(len(ks))
    lo = np.empty(len(ks))
    for i, k in enumerate(ks):
        exact = Fraction(10) ** k
        h = float(exact)
        hi[i] = h
        lo[i] = float(exact - Fraction(h))
    return hi, lo


POW_HI, POW_LO = _powers()
"""``10**k`` as double-double (``hi + lo``, about 106 bits) for k from -300 to 300."""

LINE_BYTES = 1024
"""Room for one line (26 numbers of at most 24 characters and the keys)."""

_QUADS = np.frombuffer("".join(f"{i:04d}" for i in range(10000)).encode(), np.uint8).copy()
"""The ASCII digits of 0000 to 9999, four bytes each (40 kB): a group of
four digits is four loads, instead of a division by 100 and two lookups of
two digits (that took half the formatter's time)."""

_SPLIT = 134217729.0                     # 2**27 + 1: Dekker's split of a double into two halves


@njit(cache=True, error_model="numpy", inline="always")
def _two_prod(a: float, b: float) -> tuple[float, float]:
    """``a * b = p + e`` exactly (Dekker, no fused multiply-add needed)."""
    p = a * b
    t = _SPLIT * a
    ah = t - (t - a)
    al = a - ah
    t = _SPLIT * b
    bh = t - (t - b)
    bl = b - bh
    e = ((ah * bh - p) + ah * bl + al * bh) + al * bl
    return p, e


@njit(cache=True, error_model="numpy", inline="always")
def _put(out: np.ndarray, at: int, text: bytes) -> int:
    for i in range(len(text)):
        out[at + i] = text[i]
    return at + len(text)


@njit(cache=True, error_model="numpy", inline="always")
def _digits(vals: np.ndarray, m: int, phi: np.ndarray, plo: np.ndarray, ns: np.ndarray, ex: np.ndarray) -> None:
    """For ``vals[:m]`` (each in [1e-280, 1e280) in magnitude): into ``ns``
    the integer of 17 digits within one unit of ``|vals[i]| * 10**k``, and
    into ``ex`` the power of ten of its leading digit (``16 - k``).  The
    binary exponent is read from the double's bits (``math.frexp``, a call,
    took most of the formatter's time)."""
    bits = vals.view(np.int64)
    for i in range(m):
        a = abs(vals[i])
        e2 = ((bits[i] >> 52) & 0x7FF) - 1022      # a = f 2**e2, f in [0.5, 1)
        e10 = ((e2 - 1) * 78913) >> 18             # floor((e2 - 1) log10 2): log10(a), or one less
        e10 += int(a >= phi[e10 + 1 - _K0])        # without a branch (it would go either way at random)
        k = 16 - e10
        p, e = _two_prod(a, phi[k - _K0])
        if p >= 1e17:
            k -= 1
            p, e = _two_prod(a, phi[k - _K0])
        elif p < 1e16:
            k += 1
            p, e = _two_prod(a, phi[k - _K0])
        e += a * plo[k - _K0]
        n = np.int64(p) + np.int64(math.floor(e + 0.5))
        if n < 10 ** 16:                           # 16 digits: a trailing 0 makes 17
            n *= 10
            k += 1
        ns[i] = n
        ex[i] = 16 - k


@njit(cache=True, error_model="numpy", inline="always")
def _quad(out: np.ndarray, at: int, w: int) -> None:
    """The four digits of ``w`` (0 to 9999) at ``out[at:at + 4]``."""
    w *= 4
    out[at] = _QUADS[w]
    out[at + 1] = _QUADS[w + 1]
    out[at + 2] = _QUADS[w + 2]
    out[at + 3] = _QUADS[w + 3]


@njit(cache=True, error_model="numpy", inline="always")
def _seventeen(n: int, out: np.ndarray, at: int) -> None:
    """The 17 digits of ``n`` (10**16 to below 10**17) at ``out[at:at +
    17]``: its leading digit and four groups of four (two divisions by 10**8,
    then two by 10**4, each pair independent), written from a table."""
    hi9 = n // 100000000                         # the leading 9 digits
    lo8 = n - hi9 * 100000000
    top = hi9 // 100000000
    hi8 = hi9 - top * 100000000
    out[at] = 48 + top
    a = hi8 // 10000
    b = lo8 // 10000
    _quad(out, at + 1, a)
    _quad(out, at + 5, hi8 - a * 10000)
    _quad(out, at + 9, b)
    _quad(out, at + 13, lo8 - b * 10000)


@njit(cache=True, error_model="numpy", inline="always")
def _emit(x: float, n: int, exp10: int, out: np.ndarray, at: int) -> int:
    """``x`` (finite, nonzero, in range) as JSON at ``out[at:]`` from its 17
    digits ``n`` and the power of ten ``exp10`` of the leading one (trailing
    zeros dropped, at least one digit after the point; plain notation from
    1e-4 to below 1e16, else an exponent); returns the next offset.  Writes
    past the number's end within its longest form (24 bytes)."""
    out[at] = 45                                 # '-', kept only if negative (no branch)
    at += int(x < 0)
    keep = 17                                    # digits up to the last nonzero one
    r = n
    while keep > 1 and r % 10 == 0:
        r //= 10
        keep -= 1
    if -4 <= exp10 < 16:
        if exp10 >= 0:
            ip = exp10 + 1                       # digits before the point
            _seventeen(n, out, at + 1)
            for i in range(ip):                  # those one place left, then the point
                out[at + i] = out[at + 1 + i]
            out[at + ip] = 46
            return at + 1 + max(keep, ip + 1)
        lead = -exp10 - 1                        # zeros after the point (0 to 3)
        out[at] = 48
        out[at + 1] = 46
        out[at + 2] = 48
        out[at + 3] = 48
        out[at + 4] = 48
        at += 2 + lead
        _seventeen(n, out, at)
        return at + keep
    _seventeen(n, out, at + 1)
    out[at] = out[at + 1]
    out[at + 1] = 46
    at += 1 + max(keep, 2)
    out[at] = 101                                # 'e'
    out[at + 1] = 45 if exp10 < 0 else 43
    at += 2
    ex = abs(exp10)
    if ex >= 100:
        out[at] = 48 + ex // 100
        at += 1
    out[at] = 48 + (ex // 10) % 10
    out[at + 1] = 48 + ex % 10
    return at + 2


@njit(cache=True, error_model="numpy", inline="always")
def _number(x: float, n: int, exp10: int, out: np.ndarray, at: int) -> int:
    """``x`` as JSON at ``out[at:]`` (``null`` if not finite, ``0.0`` or
    ``-0.0``, else :func:`_emit` of its digits); returns the next offset."""
    if not math.isfinite(x):
        return _put(out, at, b"null")
    if x == 0.0:
        if math.copysign(1.0, x) < 0:
            return _put(out, at, b"-0.0")
        return _put(out, at, b"0.0")
    return _emit(x, n, exp10, out, at)


@njit(cache=True, error_model="numpy")
def lines(t: np.ndarray, state: np.ndarray, cov: np.ndarray, has: np.ndarray, valid: np.ndarray,
          latency: np.ndarray, out: np.ndarray, ends: np.ndarray, ok: np.ndarray,
          phi: np.ndarray, plo: np.ndarray) -> int:
    """The NDJSON lines of a block of ``n`` samples into ``out`` (uint8, at
    least ``n * LINE_BYTES``), each ending in a newline.

    A line's numbers are gathered first (``t``, ``latency_s``, the state,
    the std), their digits found in one pass (:func:`_digits`), then the
    text written (:func:`_number`).

    Parameters
    ----------
    t, latency : (n,) float
        Sample time, s; latency to write, s.
    state, cov : (n, 12), (n, 12, 12)
        Posterior mean and covariance (SI); ``std`` is the square root of
        the diagonal (negative values taken as 0, as ``np.clip``).
    has : (n,) bool
        False: ``state`` and ``std`` are ``null`` (the filter waits).
    valid : (n,) bool
    ends : (n,) int64
        Receives the offset just past each line's newline.
    ok : (n,) bool
        Receives False for a line with a number outside the tables' range
        (format it in Python instead).

    Returns
    -------
    int
        Bytes written.
    """
    at = 0
    vals = np.empty(26)                          # t, latency, state (12), std (12)
    safe = np.empty(26)                          # the same, 1.0 for those _digits cannot take
    ns = np.empty(26, np.int64)
    ex = np.empty(26, np.int64)
    for i in range(t.shape[0]):
        vals[0] = t[i]
        vals[1] = latency[i]
        m = 2
        if has[i]:
            for j in range(12):
                vals[2 + j] = state[i, j]
                d = cov[i, j, j]
                if d <= 0.0:                     # (-0.0 too: np.clip gives 0.0)
                    d = 0.0
                vals[14 + j] = np.sqrt(d)
            m = 26
        good = True
        for j in range(m):
            a = abs(vals[j])
            inside = 1e-280 <= a < 1e280         # False for 0, inf and NaN too
            if not inside and math.isfinite(a) and a != 0.0:
                good = False
            safe[j] = vals[j] if inside else 1.0
        ok[i] = good
        _digits(safe, m, phi, plo, ns, ex)
        at = _put(out, at, b'{"t": ')
        at = _number(vals[0], ns[0], ex[0], out, at)
        if has[i]:
            at = _put(out, at, b', "state": [')
            for j in range(2, 26):
                if j == 14:
                    at = _put(out, at, b'], "std": [')
                elif j > 2:
                    out[at] = 44                 # ', '
                    out[at + 1] = 32
                    at += 2
                at = _number(vals[j], ns[j], ex[j], out, at)
            at = _put(out, at, b"]")
        else:
            at = _put(out, at, b', "state": null, "std": null')
        at = _put(out, at, b', "valid": true' if valid[i] else b', "valid": false')
        at = _put(out, at, b', "latency_s": ')
        at = _number(vals[1], ns[1], ex[1], out, at)
        at = _put(out, at, b"}\n")
        ends[i] = at
    return at


@njit(cache=True, error_model="numpy")
def lines_since(t: np.ndarray, state: np.ndarray, cov: np.ndarray, has: np.ndarray, valid: np.ndarray,
                arrivals: np.ndarray, index: np.ndarray, off: int, now: float, arrival: np.ndarray,
                latency: np.ndarray, out: np.ndarray, ends: np.ndarray, ok: np.ndarray, phi: np.ndarray,
                plo: np.ndarray) -> tuple[int, bool]:
    """:func:`lines` with each line's latency found first, in one call (the
    stream's block): sample ``i`` arrived at ``arrivals[index[i] - off]``
    (copied into ``arrival[i]``), its latency is ``now`` minus that (written
    into ``latency[i]``).

    Parameters
    ----------
    arrivals : (m,) float
        Arrival times, s (``time.perf_counter()`` readings).
    index : (n,) int64
        Each sample's place in ``arrivals``, plus ``off``.
    off : int
    now : float
        The time the block's formatting begins, s.
    arrival, latency : (>= n,) float
        Receive each sample's arrival and latency, s.

    Other parameters as :func:`lines`.

    Returns
    -------
    int
        Bytes written; -1 (nothing written) where an ``index[i] - off`` is
        outside ``arrivals``.
    bool
        Whether every line was written (``ok[:n]`` all true).
    """
    n = t.shape[0]
    for i in range(n):
        j = index[i] - off
        if j < 0 or j >= arrivals.shape[0]:
            return -1, False
        arrival[i] = arrivals[j]
        latency[i] = now - arrivals[j]
    nb = lines(t, state, cov, has, valid, latency[:n], out, ends, ok, phi, plo)
    every = True
    for i in range(n):
        every = every and ok[i]
    return nb, every
