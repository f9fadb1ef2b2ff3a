"""TUM trajectory files (``timestamp x y z qx qy qz qw``, what evo reads) of cdpr's estimates.

The estimate is a position (a point-mass end effector): the orientation written is the identity. Numbers
are written with 17 significant digits, so evo reads back the very floats cdpr measured with.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from cdpr_cli.atomic import atomic_file


def write_tum(path: str | Path, stamps: np.ndarray, p: np.ndarray) -> None:
    """Write (N,) stamps (s) and (N, 3) positions (m) as a TUM file, rows with a non-finite value left out."""
    stamps = np.asarray(stamps, dtype=float)
    p = np.asarray(p, dtype=float)
    ok = np.isfinite(stamps) & np.isfinite(p).all(axis=1)
    rows = np.column_stack([stamps[ok], p[ok], np.zeros((int(ok.sum()), 3)), np.ones(int(ok.sum()))])
    with atomic_file(Path(path), "w") as fh:
        fh.write("# timestamp x y z qx qy qz qw (cdpr estimate: positions, identity orientation)\n")
        np.savetxt(fh, rows, fmt="%.17g", delimiter=" ")
