"""The ``cdpr`` process: its process-wide settings, then the command line (``cdpr`` and ``python -m cdpr_cli``).

Settings that belong to the whole process live here and not in :mod:`cdpr_cli.cli`, so that importing the
CLI (tests, notebooks, other programs) changes nothing in the importer's environment.
"""

import os

# One BLAS thread for the command line, unless the user asks for more: every matrix here is small
# (3×3 to 14×14), and OpenBLAS's pool, woken by them, spins on the cores that a streamed estimate's
# filter and CSV threads need. Set before numpy is first imported (by the CLI's command modules).
for _var in ("OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

from cdpr_cli.cli import main  # noqa: E402 - after the thread settings

if __name__ == "__main__":  # pragma: no cover - exercised via `python -m cdpr_cli`
    main()
