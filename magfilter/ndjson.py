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

_PAIRS = np.frombuffer("".join(f"{i:02d}" for i in range(100)).encode(), np.uint8).copy()
"""The ASCII digits of 00 to 99, two bytes each."""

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
def _digits17(a: float, phi: np.ndarray, plo: np.ndarray) -> tuple[int, int]:
    """For ``a`` in [1e-280, 1e280): the integer ``n`` of 16 or 17 digits and
    the power ``k`` with ``a * 10**k`` within one unit of ``n``."""
    e2 = math.frexp(a)[1]                    # a = f 2**e2, f in [0.5, 1)
    e10 = int(math.floor((e2 - 1) * 0.30102999566398120))    # log10(a), or one less
    e10 += int(a >= phi[e10 + 1 - _K0])      # without a branch (it would go either way at random)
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
    return n, k


@njit(cache=True, error_model="numpy", inline="always")
def write_number(x: float, out: np.ndarray, at: int, phi: np.ndarray, plo: np.ndarray,
                 dig: np.ndarray) -> tuple[int, bool]:
    """``x`` as JSON at ``out[at:]`` (17 significant digits, trailing zeros
    dropped; ``null`` if not finite); returns the next offset and False if
    ``x`` is outside the tables' range (nothing sensible written).  ``dig``
    (20,) uint8 is scratch."""
    if not math.isfinite(x):
        return _put(out, at, b"null"), True
    if x == 0.0:
        if math.copysign(1.0, x) < 0:
            return _put(out, at, b"-0.0"), True
        return _put(out, at, b"0.0"), True
    a = abs(x)
    if a < 1e-280 or a >= 1e280:
        return at, False
    out[at] = 45                             # '-', kept only if negative (no branch)
    at += int(x < 0)
    n, k = _digits17(a, phi, plo)
    # the digits of n (16 or 17 of them), leading first, into dig[0:17], two at a time
    # (a 16-digit n is followed by a '0')
    if n >= 10 ** 16:
        keep = 17
        top = n // 10 ** 16
        dig[0] = 48 + top
        n -= top * 10 ** 16
    else:
        keep = 16
        dig[16] = 48
    hi8 = np.uint32(n // 100000000)
    lo8 = np.uint32(n - np.int64(hi8) * 100000000)
    at8 = keep - 16
    for half in (hi8, lo8):
        for j in range(3, -1, -1):
            q = half // np.uint32(100)
            r = half - q * np.uint32(100)
            dig[at8 + 2 * j] = _PAIRS[2 * r]
            dig[at8 + 2 * j + 1] = _PAIRS[2 * r + 1]
            half = q
        at8 += 8
    exp10 = keep - 1 - k                     # exponent of the leading digit
    while dig[keep - 1] == 48:               # trailing zeros (dig[keep:17] stay '0')
        keep -= 1
    # all 17 digits are copied (fixed trip counts, no branch on the length) and
    # the end is then set after the last significant one
    if -4 <= exp10 < 16:
        if exp10 >= 0:
            ip = exp10 + 1                   # digits before the point
            for i in range(ip):
                out[at + i] = dig[i]
            out[at + ip] = 46                # '.'
            for i in range(ip, 17):
                out[at + 1 + i] = dig[i]
            frac = keep - ip                 # at least one digit after the point (a '0')
            if frac < 1:
                frac = 1
            return at + ip + 1 + frac, True
        lead = -exp10 - 1                    # zeros after the point
        out[at] = 48
        out[at + 1] = 46
        for i in range(lead):
            out[at + 2 + i] = 48
        at += 2 + lead
        for i in range(17):
            out[at + i] = dig[i]
        return at + keep, True
    out[at] = dig[0]
    out[at + 1] = 46
    for i in range(1, 17):
        out[at + 1 + i] = dig[i]
    at += 2 + (keep - 1 if keep > 1 else 1)
    out[at] = 101                            # 'e'
    out[at + 1] = 45 if exp10 < 0 else 43
    at += 2
    ex = abs(exp10)
    if ex >= 100:
        out[at] = 48 + ex // 100
        at += 1
    out[at] = 48 + (ex // 10) % 10
    out[at + 1] = 48 + ex % 10
    return at + 2, True


@njit(cache=True, error_model="numpy")
def lines(t: np.ndarray, state: np.ndarray, cov: np.ndarray, has: np.ndarray, valid: np.ndarray,
          latency: np.ndarray, out: np.ndarray, ends: np.ndarray, ok: np.ndarray,
          phi: np.ndarray, plo: np.ndarray) -> int:
    """The NDJSON lines of a block of ``n`` samples into ``out`` (uint8, at
    least ``n * LINE_BYTES``), each ending in a newline.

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
    dig = np.empty(20, np.uint8)
    for i in range(t.shape[0]):
        good = True
        at = _put(out, at, b'{"t": ')
        at, g = write_number(t[i], out, at, phi, plo, dig)
        good = good and g
        if has[i]:
            at = _put(out, at, b', "state": [')
            for j in range(12):
                if j:
                    at = _put(out, at, b", ")
                at, g = write_number(state[i, j], out, at, phi, plo, dig)
                good = good and g
            at = _put(out, at, b'], "std": [')
            for j in range(12):
                if j:
                    at = _put(out, at, b", ")
                d = cov[i, j, j]
                if d < 0.0:
                    d = 0.0
                at, g = write_number(np.sqrt(d), out, at, phi, plo, dig)
                good = good and g
            at = _put(out, at, b"]")
        else:
            at = _put(out, at, b', "state": null, "std": null')
        at = _put(out, at, b', "valid": true' if valid[i] else b', "valid": false')
        at = _put(out, at, b', "latency_s": ')
        at, g = write_number(latency[i], out, at, phi, plo, dig)
        good = good and g
        at = _put(out, at, b"}\n")
        ends[i] = at
        ok[i] = good
    return at
