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

The lines are stored eight bytes at a time as little-endian 64-bit words, so
the module refuses to import on a big-endian host rather than write garbage.
"""

from __future__ import annotations

import math
import sys
from fractions import Fraction

import numpy as np
from llvmlite import ir
from numba import njit, types
from numba.extending import intrinsic

if sys.byteorder != "little":
    raise ImportError("magfilter.ndjson stores its lines as little-endian 64-bit words; this host is big-endian")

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


def _words(text: bytes) -> tuple[int, ...]:
    """``text`` as little-endian int64 words of 8 bytes (the last one padded
    with zeros): a constant of the lines written a word at a time."""
    text += b"\0" * (-len(text) % 8)
    return tuple(int.from_bytes(text[i:i + 8], "little") for i in range(0, len(text), 8))


_KEYS = (b'{"t": ', b', "state": [', b", ", b'], "std": [', b'], "valid": true, "latency_s": ',
         b'], "valid": false, "latency_s": ', b', "state": null, "std": null, "valid": true, "latency_s": ',
         b', "state": null, "std": null, "valid": false, "latency_s": ', b"}\n", b"null", b"0.0", b"-0.0",
         b"0.000")
"""The text between the numbers (and ``null``, the zeros and the plain
notation's "0.000"), each a run of int64 words in :data:`_KEY_WORDS`."""
_T, _STATE, _SEP, _STD, _END_TRUE, _END_FALSE, _NULL_TRUE, _NULL_FALSE, _CLOSE, _NULL, _ZERO, _NEG_ZERO, \
    _ZEROS = range(len(_KEYS))
_KEY_WORDS = sum((_words(k) for k in _KEYS), ())
_KEY_AT = tuple(np.cumsum([0] + [len(_words(k)) for k in _KEYS]).tolist())   # key k: _KEY_WORDS[_KEY_AT[k]:_KEY_AT[k + 1]]
_KEY_LEN = tuple(len(k) for k in _KEYS)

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


@intrinsic
def _word(typingctx, out, at, w):
    """The 8 bytes of the int64 ``w`` (little-endian) at ``out[at:at + 8]``
    (a uint8 array; no bounds check): one unaligned 64-bit store, where
    numba's byte stores stay eight (LLVM merges none of them here)."""
    if not (isinstance(out, types.Array) and out.dtype == types.uint8 and out.layout == "C"):
        return None                              # (a strided or other array: no such function)
    sig = types.void(out, at, w)

    def codegen(context, builder, signature, args):
        ary = context.make_array(signature.args[0])(context, builder, args[0])
        word = ir.IntType(64)
        ptr = builder.bitcast(builder.gep(ary.data, [args[1]]), word.as_pointer())
        builder.store(context.cast(builder, args[2], signature.args[2], types.int64), ptr, align=1)
        return context.get_dummy_value()

    return sig, codegen


@njit(cache=True, error_model="numpy", inline="always")
def _eight(y: int) -> int:
    """The 8 ASCII digits of ``y`` (0 to 99999999) in one int64, the first
    digit in the low byte (in memory order once stored by :func:`_word`):
    halves, quarters and eighths found lane by lane with multiplications
    (no division, no table)."""
    hi = (y * 3518437209) >> 45                  # y // 10000, exact below 2**32
    v = hi | ((y - hi * 10000) << 32)            # two lanes of 4 digits
    q = ((v * 10486) >> 20) & 0x0000007F0000007F    # each lane // 100, exact below 10**4
    v = q | ((v - q * 100) << 16)                # four lanes of 2 digits
    q = ((v * 103) >> 10) & 0x000F000F000F000F      # each lane // 10, exact below 100
    v = q | ((v - q * 10) << 8)                  # eight lanes of 1 digit
    return v + 0x3030303030303030


@njit(cache=True, error_model="numpy", inline="always")
def _kept(n: int) -> int:
    """How many of the 17 digits of ``n`` go up to its last nonzero one (at least 1)."""
    keep = 17
    while keep > 1 and n % 10 == 0:
        n //= 10
        keep -= 1
    return keep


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


@njit(cache=True, error_model="numpy")
def lines(t: np.ndarray, state: np.ndarray, cov: np.ndarray, has: np.ndarray, valid: np.ndarray,
          latency: np.ndarray, out: np.ndarray, ends: np.ndarray, ok: np.ndarray,
          phi: np.ndarray, plo: np.ndarray) -> int:
    """The NDJSON lines of a block of ``n`` samples into ``out`` (uint8, at
    least ``n * LINE_BYTES``), each ending in a newline.

    A line's numbers are gathered first (``t``, the state, the std,
    ``latency_s``), their digits found in one pass (:func:`_digits`), then
    the text written number after number, each after the text before it
    (:data:`_KEYS`), in this function's own body: the text and the digits
    go out 8 bytes a word (:func:`_word`, :func:`_eight`), which may write
    up to 7 bytes past a piece's end; the next piece (at least a word)
    writes over them, and past the last line they are not part of the
    lines.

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
    vals = np.empty(26)                          # t, state (12), std (12), latency: in the line's order
    safe = np.empty(26)                          # the same, 1.0 for those _digits cannot take
    ns = np.empty(26, np.int64)
    ex = np.empty(26, np.int64)
    for i in range(t.shape[0]):
        vals[0] = t[i]
        m = 2
        if has[i]:
            for j in range(12):
                vals[1 + j] = state[i, j]
                d = cov[i, j, j]
                if d <= 0.0:                     # (-0.0 too: np.clip gives 0.0)
                    d = 0.0
                vals[13 + j] = np.sqrt(d)
            m = 26
        vals[m - 1] = latency[i]
        good = True
        for j in range(m):
            a = abs(vals[j])
            inside = 1e-280 <= a < 1e280         # False for 0, inf and NaN too
            if not inside and math.isfinite(a) and a != 0.0:
                good = False
            safe[j] = vals[j] if inside else 1.0
        ok[i] = good
        _digits(safe, m, phi, plo, ns, ex)
        for j in range(m):
            # the text before number j
            if j == 0:
                key = _T
            elif j == m - 1:
                if has[i]:
                    key = _END_TRUE if valid[i] else _END_FALSE
                else:
                    key = _NULL_TRUE if valid[i] else _NULL_FALSE
            elif j == 1:
                key = _STATE
            elif j == 13:
                key = _STD
            else:
                key = _SEP
            w0 = _KEY_AT[key]
            for w in range(w0, _KEY_AT[key + 1]):
                _word(out, at + 8 * (w - w0), _KEY_WORDS[w])
            at += _KEY_LEN[key]
            # number j: null, 0.0 / -0.0, or its digits
            x = vals[j]
            if not math.isfinite(x) or x == 0.0:
                key = _NULL if not math.isfinite(x) else (_NEG_ZERO if math.copysign(1.0, x) < 0 else _ZERO)
                _word(out, at, _KEY_WORDS[_KEY_AT[key]])
                at += _KEY_LEN[key]
                continue
            n = ns[j]
            e10 = ex[j]                          # the power of ten of the leading digit
            out[at] = 45                         # '-', kept only if negative (no branch)
            at += int(x < 0)
            keep = _kept(n)
            top = n // 10000000000000000
            rest = n - top * 10000000000000000
            hi = rest // 100000000
            lead, mid, low = 48 + top, _eight(hi), _eight(rest - hi * 100000000)
            if 0 <= e10 < 16:                    # plain, digits before the point
                ip = e10 + 1
                out[at + 1] = lead
                _word(out, at + 2, mid)
                _word(out, at + 10, low)
                for k in range(ip):              # those one place left, then the point
                    out[at + k] = out[at + 1 + k]
                out[at + ip] = 46
                at += 1 + max(keep, ip + 1)
            elif -4 <= e10 < 0:                  # plain, "0.", zeros, the digits
                _word(out, at, _KEY_WORDS[_KEY_AT[_ZEROS]])
                at += 1 - e10
                out[at] = lead
                _word(out, at + 1, mid)
                _word(out, at + 9, low)
                at += keep
            else:                                # d.ddd, e, the exponent's sign and two or three digits
                out[at] = lead
                out[at + 1] = 46
                _word(out, at + 2, mid)
                _word(out, at + 10, low)
                at += 1 + max(keep, 2)
                out[at] = 101
                out[at + 1] = 45 if e10 < 0 else 43
                at += 2
                e = abs(e10)
                if e >= 100:
                    out[at] = 48 + e // 100
                    at += 1
                out[at] = 48 + (e // 10) % 10
                out[at + 1] = 48 + e % 10
                at += 2
        _word(out, at, _KEY_WORDS[_KEY_AT[_CLOSE]])
        at += 2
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
