"""TUM trajectory files (``timestamp x y z qx qy qz qw``, what evo reads) of cdpr's estimates.

The estimate is a position (a point-mass end effector): the orientation written is the identity. Numbers
are ``%.17g`` (the compiled formatter of estimate.csv, :mod:`cdpr_cli.report.csvfmt`, with spaces), so
evo reads back the very floats cdpr measured with.
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from cdpr_cli.atomic import atomic_file

_BLOCK = 1 << 16  # rows formatted at a time


def _rows(block: np.ndarray) -> bytes:
    from cdpr_cli.report.csvfmt import RowFormatter

    fmt = RowFormatter(threads=2)
    try:
        parts = fmt.rows(block)
    finally:
        fmt.close()
    if parts is not None:
        return b"".join(parts).replace(b",", b" ")
    buf = io.StringIO()  # a value the compiled formatter leaves to the exact path
    np.savetxt(buf, block, fmt="%.17g", delimiter=" ")
    return buf.getvalue().encode()


def write_tum(path: str | Path, stamps: np.ndarray, p: np.ndarray) -> None:
    """Write (N,) stamps (s) and (N, 3) positions (m) as a TUM file, rows with a non-finite value left out."""
    stamps = np.asarray(stamps, dtype=float)
    p = np.asarray(p, dtype=float)
    ok = np.isfinite(stamps) & np.isfinite(p).all(axis=1)
    idx = np.flatnonzero(ok)
    with atomic_file(Path(path), "wb") as fh:
        fh.write(b"# timestamp x y z qx qy qz qw (cdpr estimate: positions, identity orientation)\n")
        for a in range(0, idx.size, _BLOCK):
            sel = idx[a:a + _BLOCK]
            block = np.zeros((sel.size, 8))
            block[:, 0] = stamps[sel]
            block[:, 1:4] = p[sel]
            block[:, 7] = 1.0
            fh.write(_rows(block))
