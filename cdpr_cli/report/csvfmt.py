"""Compiled CSV formatting of float64 tables: the exact bytes of ``"%.17g" % v``, ~10x faster than pandas.

``estimate.csv`` of an hour-long 1 kHz log is 3.6 M rows × ~60 columns; pandas' ``to_csv`` formats
~1 M values/s here (about 200 s for that table, most of an hour-long `cdpr estimate`). This module
writes the same text — byte for byte what ``float_format="%.17g", na_rep=""`` gives, which
round-trips every float64 — with numba, in parallel over rows.

How a value becomes its 17 significant digits exactly, without big integers: v·10^k (k = 16 − ⌊log10 v⌋)
is computed in double-double arithmetic (Dekker's exact product, 10^k as a double-double from exact
rationals), which fixes the integer part and the fraction to ~1e-14 — exactly when 10^k is itself a
double (0 ≤ k ≤ 22, i.e. values from 1e-6 to 1e16, where ties are then rounded half to even as ``%``
does). Otherwise a fraction within 1e-9 of ½, a magnitude outside 1e-280..1e290 or a subnormal is not
guessed: the kernel flags it and that chunk falls back to pandas. The test suite compares the bytes with Python's ``%``
on random, edge-case and hypothesis-drawn values.
"""

from __future__ import annotations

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

    HI, LO = _pow10_table()
    E17, E16 = 10**17, 10**16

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

    @nb.njit(cache=True)
    def scaled(a, x, hi, lo):
        """(floor of a·10^(16−x) as int64, its fraction) in double-double."""
        k = 16 - x - _K_MIN
        p, e = two_prod(a, hi[k])
        s_lo = e + a * lo[k]
        f = np.floor(s_lo)
        return np.int64(p) + np.int64(f), s_lo - f

    @nb.njit(cache=True)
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
        x = int(np.floor(np.log10(a)))
        if x < _X_MIN or x > _X_MAX:
            return -1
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
            if frac > 0.5 or (frac == 0.5 and d % 2 == 1):
                d += 1
        elif abs(frac - 0.5) < 1e-9:
            return -1  # too close to ½ to call from ~1e-14 of precision: the exact formatter decides
        elif frac > 0.5:
            d += 1
        if d >= E17:  # rounding carried into an 18th digit
            d //= 10
            x += 1
        if d < E16 or d >= E17:
            return -1
        for j in range(16, -1, -1):
            digits[j] = 48 + d % 10
            d //= 10
        last = 16
        while last > 0 and digits[last] == 48:
            last -= 1
        if -4 <= x < 17:
            if x >= 0:
                for j in range(x + 1):
                    out[at] = digits[j]
                    at += 1
                if last > x:
                    out[at] = 46
                    at += 1
                    for j in range(x + 1, last + 1):
                        out[at] = digits[j]
                        at += 1
            else:
                out[at], out[at + 1] = 48, 46  # "0."
                at += 2
                for _ in range(-x - 1):
                    out[at] = 48
                    at += 1
                for j in range(last + 1):
                    out[at] = digits[j]
                    at += 1
        else:
            out[at] = digits[0]
            at += 1
            if last > 0:
                out[at] = 46
                at += 1
                for j in range(1, last + 1):
                    out[at] = digits[j]
                    at += 1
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

    @nb.njit(cache=True, parallel=True)
    def rows(block, hi, lo):
        """Format each row of ``block`` into its own slot; returns (bytes per row slot, lengths, ok)."""
        n, m = block.shape
        width = m * SLOT + 1
        buf = np.empty((n, width), dtype=np.uint8)
        lens = np.empty(n, dtype=np.int64)
        bad = np.zeros(n, dtype=np.bool_)
        for i in nb.prange(n):
            digits = np.empty(17, dtype=np.uint8)
            row = buf[i]
            at = 0
            for j in range(m):
                if j:
                    row[at] = 44  # ','
                    at += 1
                at = fmt(block[i, j], row, at, hi, lo, digits)
                if at < 0:
                    bad[i] = True
                    at = 0
                    break
            row[at] = 10  # '\n'
            lens[i] = at + 1
        return buf, lens, bad

    @nb.njit(cache=True)
    def compact(buf, lens):
        out = np.empty(lens.sum(), dtype=np.uint8)
        at = 0
        for i in range(buf.shape[0]):
            k = lens[i]
            out[at: at + k] = buf[i, :k]
            at += k
        return out

    def format_block(block: np.ndarray) -> bytes | None:
        buf, lens, bad = rows(np.ascontiguousarray(block, dtype=np.float64), HI, LO)
        if bad.any():
            return None
        return compact(buf, lens).tobytes()

    return format_block


def format_rows(block: np.ndarray) -> bytes | None:
    """The CSV rows of a 2-D float64 block ("%.17g", NaN empty, "," between, "\\n" after each row),
    or None when a value needs the exact fallback (a tie, an extreme exponent, a subnormal)."""
    return _kernels()(block)
