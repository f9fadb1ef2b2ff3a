"""Figure rows of a streamed estimate: a min/max-preserving subset of the per-sample table.

An hour-long log streams through `cdpr estimate` one part at a time and is never held whole; its
figures are drawn from the rows this module keeps. The samples are cut into bins of ``bin_size``
(a power of two, about :data:`BINS` bins over the log); each bin keeps its first row and, for every
plotted series (every column but ``t``, and the estimate − reference errors), the rows of its
minimum, its maximum and its first NaN. Each line the figures draw is then the line they would draw
from the whole table at their own resolution (:func:`cdpr_cli.report.figures.minmax_indices`, which
bins more coarsely): every peak and every gap survives.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

BINS = 2000  # bins over the log: more than the figures' own (MAX_POINTS // 3) and than a figure's pixels
KEEP_ALL = 200_000  # logs up to this many samples keep every row (the figures are then exactly the table's)
ERRORS = ("x", "y", "z", "vx", "vy", "vz")


def bin_size(n_samples: int) -> int:
    """Samples per bin: the power of two giving about :data:`BINS` bins (1 = keep every row)."""
    if n_samples <= KEEP_ALL:
        return 1
    return 1 << max(0, int(np.ceil(np.log2(n_samples / BINS))))


class Decimator:
    """Collects the kept rows of table parts that arrive in order, each starting on a bin boundary."""

    def __init__(self, n_samples: int) -> None:
        self.b = bin_size(n_samples)
        self.parts: list[dict[str, np.ndarray]] = []

    def add(self, start: int, cols: Mapping[str, np.ndarray]) -> None:
        m = len(cols["t"])
        if m == 0:
            return
        if self.b == 1:
            self.parts.append({k: np.array(v) for k, v in cols.items()})
            return
        if start % self.b:
            raise ValueError(f"part starts at sample {start}, not on a bin boundary (bins of {self.b})")
        b = self.b
        nb = -(-m // b)
        base = np.arange(nb) * b  # each bin's first row
        picks = [base]
        series = [v for k, v in cols.items() if k != "t"]
        series += [cols[c] - cols[f"ref_{c}"] for c in ERRORS if c in cols and f"ref_{c}" in cols]
        for y in series:
            y = np.asarray(y, dtype=float)
            # (a whole number of bins, the usual part, is a view; NaN-free bins, the usual series, need no masking)
            yy = (y if nb * b == m else np.concatenate([y, np.full(nb * b - m, np.nan)])).reshape(nb, b)
            nan = np.isnan(yy)
            has = nan.any(axis=1)
            if has.any():
                picks.append(base + np.argmin(np.where(nan, np.inf, yy), axis=1))
                picks.append(base + np.argmax(np.where(nan, -np.inf, yy), axis=1))
                picks.append((base + np.argmax(nan, axis=1))[has])
            else:
                picks.append(base + np.argmin(yy, axis=1))
                picks.append(base + np.argmax(yy, axis=1))
        idx = np.unique(np.concatenate(picks))
        idx = idx[idx < m]
        idx = np.union1d(idx, [m - 1])  # the last row, so the time axis ends where the log does
        self.parts.append({k: np.asarray(v)[idx] for k, v in cols.items()})

    def table(self) -> dict[str, np.ndarray]:
        """The kept rows, in time order."""
        if not self.parts:
            return {}
        return {k: np.concatenate([p[k] for p in self.parts]) for k in self.parts[0]}
