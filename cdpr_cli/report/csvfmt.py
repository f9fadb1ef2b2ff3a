"""Compiled CSV formatting of float64 tables: the exact bytes of ``"%.17g" % v``, ~20x faster than pandas.

``estimate.csv`` of an hour-long 1 kHz log is 3.6 M rows × 46 columns; pandas' ``to_csv`` formats
~1 M values/s here (about 170 s for that table, most of an hour-long `cdpr estimate`). This module
writes the same text — byte for byte what ``float_format="%.17g", na_rep=""`` gives, which
round-trips every float64 — with numba, in threads over runs of rows: 48 ns a value per thread on
100 000 rows of an estimate table here, against ~1 µs.

How a value becomes its 17 significant digits exactly, without big integers: v·10^k (k = 16 − ⌊log10 v⌋)
is computed in double-double arithmetic (Dekker's exact product, 10^k as a double-double from exact
rationals), which fixes the integer part and the fraction to ~1e-14 — exactly when 10^k is itself a
double (0 ≤ k ≤ 22, i.e. values from 1e-6 to 1e16, where ties are then rounded half to even as ``%``
does). Otherwise a fraction within 1e-9 of ½, a magnitude outside 1e-280..1e290 or a subnormal is not
guessed: the kernel flags it and that chunk falls back to pandas. The test suite compares the bytes with Python's ``%``
on random, edge-case and hypothesis-drawn values.
"""

from __future__ import annotations

import math
from fractions import Fraction
from functools import lru_cache

import numpy as np

from cdpr_cli.core.ekf_fast import available  # noqa: F401 - numba installed: one test for every compiled path

_K_MIN, _K_MAX = -280, 300  # powers of ten tabulated (k = 16 - X, X the decimal exponent)
_X_MIN, _X_MAX = -280, 290  # decimal exponents formatted here; others flag the chunk for pandas
SLOT = 25  # bytes per value at most: "-1.2345678901234567e-100"


def _pow10_table() -> tuple[np.ndarray, np.ndarray]:
    """10^k = hi + lo for k in [_K_MIN, _K_MAX], hi the nearest double, lo the nearest double of the rest."""
    ks = range(_K_MIN, _K_MAX + 1)
    hi = np.empty(len(ks))
    lo = np.empty(len(ks))
    for i, k in enumerate(ks):
        exact = Fraction(10) ** k
        h = float(exact)
        hi[i], lo[i] = h, float(exact - Fraction(h))
    return hi, lo


@lru_cache(maxsize=1)
def _kernels():
    import numba as nb

    HI, LO = _tables()
    E17, E16 = 10**17, 10**16
    PAIRS = np.frombuffer("".join(f"{i:02d}" for i in range(100)).encode(), dtype=np.uint8).copy()
    LOG10_2 = 0.30102999566398119521
    U1E8, U1E5, U1E4, U100 = np.uint64(10**8), np.uint32(10**5), np.uint32(10**4), np.uint32(100)

    @nb.njit(cache=True, inline="always")
    def two_prod(a, b):
        p = a * b
        c = 134217729.0 * a
        ah = c - (c - a)
        al = a - ah
        c = 134217729.0 * b
        bh = c - (c - b)
        bl = b - bh
        return p, ((ah * bh - p) + ah * bl + al * bh) + al * bl

    @nb.njit(cache=True, inline="always", _nrt=False)
    def scaled(a, x, hi, lo):
        """(floor of a·10^(16−x) as int64, its fraction) in double-double."""
        k = 16 - x - _K_MIN
        p, e = two_prod(a, hi[k])
        s_lo = e + a * lo[k]
        f = np.floor(s_lo)
        return np.int64(p) + np.int64(f), s_lo - f

    @nb.njit(cache=True, nogil=True, _nrt=False, inline="always")
    def fmt(v, out, at, hi, lo, digits):
        """Write "%.17g" % v at out[at:]; returns the new offset, or -1 when v must go to the fallback."""
        if v != v:
            return at  # NaN: empty cell
        if v < 0.0 or (v == 0.0 and np.copysign(1.0, v) < 0.0):
            out[at] = 45  # '-'
            at += 1
            a = -v
        else:
            a = v
        if a == 0.0:
            out[at] = 48
            return at + 1
        if a == np.inf:
            out[at], out[at + 1], out[at + 2] = 105, 110, 102  # inf
            return at + 3
        if a < 2.2250738585072014e-308:
            return -1  # subnormal
        # ⌊log10 a⌋ from the binary exponent: a ∈ [2^(e−1), 2^e) puts it at x or x + 1 (one table compare);
        # the rare miss next to a power of ten is caught by the range check of d below
        e2 = math.frexp(a)[1] - 1
        x = int(math.floor(e2 * LOG10_2))
        if x < _X_MIN or x > _X_MAX:
            return -1
        if x + 1 <= _X_MAX and a >= hi[x + 1 - _K_MIN]:
            x += 1
        # d = floor(a·10^(16−x)) exactly, so the right exponent is the one with 10^16 ≤ d < 10^17
        # (log10 can be one off near powers of ten, and the product rounded to a double can sit on the
        # other side of a power of ten than the exact product).
        d, frac = scaled(a, x, hi, lo)
        if d >= E17:
            x += 1
            d, frac = scaled(a, x, hi, lo)
        elif d < E16:
            x -= 1
            d, frac = scaled(a, x, hi, lo)
        if lo[16 - x - _K_MIN] == 0.0:
            # 10^k is a double (0 ≤ k ≤ 22): the product is exact, so is a tie; round half to even, as % does
            d += np.int64(frac > 0.5 or (frac == 0.5 and d % 2 == 1))
        elif abs(frac - 0.5) < 1e-9:
            return -1  # too close to ½ to call from ~1e-14 of precision: the exact formatter decides
        else:
            d += np.int64(frac > 0.5)  # no branch: half the values round up, unpredictably
        if d >= E17:  # rounding carried into an 18th digit
            d //= 10
            x += 1
        if d < E16 or d >= E17:
            return -1
        # the 17 digits two at a time from a table, in 32-bit pieces (9 + 8 digits, then 4 + 5 and 4 + 4):
        # short independent chains of divisions by constants (multiplies) instead of 17 dependent ones
        du = np.uint64(d)
        hi9 = np.uint32(du // U1E8)
        lo8 = np.uint32(du - np.uint64(hi9) * U1E8)
        a1 = lo8 // U1E4
        a0 = lo8 - a1 * U1E4
        b1 = hi9 // U1E5
        b0 = hi9 - b1 * U1E5
        q = a0 // U100
        r = a0 - q * U100
        digits[15], digits[16], digits[13], digits[14] = PAIRS[2 * r], PAIRS[2 * r + 1], PAIRS[2 * q], PAIRS[2 * q + 1]
        q = a1 // U100
        r = a1 - q * U100
        digits[11], digits[12], digits[9], digits[10] = PAIRS[2 * r], PAIRS[2 * r + 1], PAIRS[2 * q], PAIRS[2 * q + 1]
        q = b0 // U100
        r = b0 - q * U100
        digits[7], digits[8] = PAIRS[2 * r], PAIRS[2 * r + 1]
        q2 = q // U100
        r = q - q2 * U100
        digits[5], digits[6], digits[4] = PAIRS[2 * r], PAIRS[2 * r + 1], 48 + q2
        q = b1 // U100
        r = b1 - q * U100
        digits[2], digits[3], digits[0], digits[1] = PAIRS[2 * r], PAIRS[2 * r + 1], PAIRS[2 * q], PAIRS[2 * q + 1]
        last = 16
        while last > 0 and digits[last] == 48:
            last -= 1
        # Every digit is written, at a fixed place, whatever the length (loops of fixed trip count: no
        # mispredicted branches); the cursor then moves past the significant ones only. The writes past
        # it stay within this value's SLOT and are overwritten by what follows.
        if 0 <= x < 17:  # ddd.ddd (no point when the digits after it are all zeros)
            for j in range(17):
                out[at + j + (j > x)] = digits[j]
            out[at + x + 1] = 46
            return at + (x + 1 if last <= x else last + 2)
        if -4 <= x < 0:  # 0.000ddd
            out[at], out[at + 1], out[at + 2], out[at + 3], out[at + 4] = 48, 46, 48, 48, 48
            z = at + 1 - x
            for j in range(17):
                out[z + j] = digits[j]
            return z + last + 1
        out[at] = digits[0]  # d.ddde±XX
        out[at + 1] = 46
        for j in range(1, 17):
            out[at + 1 + j] = digits[j]
        at += last + 2 if last > 0 else 1
        out[at] = 101  # 'e'
        out[at + 1] = 45 if x < 0 else 43
        at += 2
        ax = -x if x < 0 else x
        if ax >= 100:
            out[at] = 48 + ax // 100
            at += 1
        out[at] = 48 + (ax // 10) % 10
        out[at + 1] = 48 + ax % 10
        at += 2
        return at

    @nb.njit(cache=True, nogil=True, _nrt=False)
    def serial(block, a, b, hi, lo, out, digits):
        """Format rows a ≤ i < b of ``block`` into ``out`` (``digits``: 17 bytes of scratch); returns the
        byte count, or −1 when a value needs the fallback. Releases the GIL: the threads of
        :class:`RowFormatter` run it side by side. No reference counting (it allocates nothing): with it,
        the arrays passed to ``fmt`` were incref'd and decref'd, atomically, for every value, a quarter
        of the formatting time under perf."""
        m = block.shape[1]
        at = 0
        for i in range(a, b):
            for j in range(m):
                if j:
                    out[at] = 44  # ','
                    at += 1
                at = fmt(block[i, j], out, at, hi, lo, digits)
                if at < 0:
                    return -1
            out[at] = 10  # '\n'
            at += 1
        return at

    return serial


class RowFormatter:
    """CSV rows of 2-D float64 blocks ("%.17g", NaN empty, "," between, "\\n" after each row).

    ``threads`` contiguous runs of rows are formatted side by side (the compiled kernel releases the
    GIL; plain threads rather than numba's parallel loops, whose idle workers spin on the cores a
    streamed run's filter thread needs), each into a buffer kept from one block to the next (fresh
    pages for every block would cost page faults). ``rows(block)`` returns the text as buffers to
    write in order (valid until the next call), or None when a value needs the exact fallback (a
    tie, an extreme exponent, a subnormal).
    """

    def __init__(self, threads: int = 1) -> None:
        self._serial = _kernels()
        self.threads = max(1, int(threads))
        self._out: list[np.ndarray] = []
        self._digits = [np.empty(17, dtype=np.uint8) for _ in range(self.threads)]
        self._pool = None

    def rows(self, block: np.ndarray) -> list[memoryview] | None:
        block = np.ascontiguousarray(block, dtype=np.float64)
        n, m = block.shape
        T = max(1, min(self.threads, n // 1024 or 1))
        per = -(-n // T)
        need = per * (m * SLOT + 1)
        if len(self._out) < T or self._out[0].size < need:
            self._out = [np.empty(need, dtype=np.uint8) for _ in range(T)]
        HI, LO = _tables()
        spans = [(p * per, min(n, (p + 1) * per)) for p in range(T)]
        if T == 1:
            lens = [self._serial(block, 0, n, HI, LO, self._out[0], self._digits[0])]
        else:
            if self._pool is None:
                from concurrent.futures import ThreadPoolExecutor

                self._pool = ThreadPoolExecutor(self.threads - 1, thread_name_prefix="cdpr-csv")
            futs = [self._pool.submit(self._serial, block, a, b, HI, LO, self._out[p], self._digits[p])
                    for p, (a, b) in enumerate(spans[1:], start=1)]
            lens = [self._serial(block, *spans[0], HI, LO, self._out[0], self._digits[0])] + [
                f.result() for f in futs]
        if min(lens) < 0:
            return None
        return [memoryview(self._out[p][: lens[p]]) for p in range(T) if lens[p]]

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown()
            self._pool = None


@lru_cache(maxsize=1)
def _tables() -> tuple[np.ndarray, np.ndarray]:
    return _pow10_table()


def format_rows(block: np.ndarray, threads: int = 1) -> bytes | None:
    """The CSV rows of a 2-D float64 block as bytes (see :class:`RowFormatter`), or None for the fallback."""
    f = RowFormatter(threads)
    try:
        parts = f.rows(block)
    finally:
        f.close()
    return None if parts is None else b"".join(parts)
