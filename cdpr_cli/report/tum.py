"""TUM trajectory files (``timestamp x y z qx qy qz qw``, what evo reads) of cdpr's estimates.

A point-mass end effector's orientation is written as the identity; a rigid platform's is its own. Numbers
are shortest round-trip text (pyarrow's CSV writer, as estimate.csv, with spaces), so evo reads back the
very floats cdpr measured with.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from cdpr_cli.atomic import atomic_file

_BLOCK = 1 << 16  # rows formatted at a time


def _rows(block: np.ndarray) -> bytes:
    import pyarrow as pa
    import pyarrow.csv as pacsv

    table = pa.table({str(j): block[:, j] for j in range(block.shape[1])})
    out = pa.BufferOutputStream()
    pacsv.write_csv(table, out, pacsv.WriteOptions(include_header=False, delimiter=" "))
    return out.getvalue().to_pybytes()


def write_tum(path: str | Path, stamps: np.ndarray, p: np.ndarray, q: np.ndarray | None = None) -> None:
    """Write (N,) stamps (s), (N, 3) positions (m) and, for a rigid platform, (N, 4) orientations ``q`` (unit
    quaternions qw qx qy qz; None: the identity) as a TUM file, rows with a non-finite value left out."""
    stamps = np.asarray(stamps, dtype=float)
    p = np.asarray(p, dtype=float)
    ok = np.isfinite(stamps) & np.isfinite(p).all(axis=1)
    if q is not None:
        q = np.asarray(q, dtype=float)
        ok &= np.isfinite(q).all(axis=1)
    idx = np.flatnonzero(ok)
    with atomic_file(Path(path), "wb") as fh:
        fh.write(b"# timestamp x y z qx qy qz qw (cdpr estimate: " + (
            b"positions, identity orientation)\n" if q is None else b"rigid platform poses)\n"))
        for a in range(0, idx.size, _BLOCK):
            sel = idx[a:a + _BLOCK]
            block = np.zeros((sel.size, 8))
            block[:, 0] = stamps[sel]
            block[:, 1:4] = p[sel]
            if q is None:
                block[:, 7] = 1.0
            else:
                block[:, 4:7], block[:, 7] = q[sel, 1:], q[sel, 0]
            fh.write(_rows(block))
