"""Where a command may write: the checks made before any work (:func:`cdpr_cli.atomic.check_output`) and
the rule for an estimate's output directory, which is replaced as a whole.

An existing OUTDIR is taken over only when it is empty or holds the estimate of the same log; one that
holds another log's run is refused unless ``--force`` (then replaced whole, atomically: two runs never
mix, e.g. the figures of one beside the metrics of another); one that holds anything else — no
``metrics.json`` of cdpr — is never replaced, ``--force`` or not.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterable
from pathlib import Path

from cdpr_cli.atomic import check_output
from cdpr_cli.errors import ConfigError
from cdpr_cli.inputs import open_input, read_json_text

METRICS_FILE = "metrics.json"


def estimate_inputs(cfg) -> list[str | None]:  # noqa: ANN001 - an EstimateConfig
    """Every file an estimate reads: log, robot, tuning (when a file), band, reference trajectory."""
    tuning = cfg.tuning if cfg.tuning and Path(cfg.tuning).exists() else None
    reference = getattr(getattr(cfg, "reference", None), "path", None)
    return [cfg.log, cfg.robot, tuning, cfg.band, reference]


def _previous_log(outdir: Path) -> str | None:
    """The log of the cdpr estimate that ``outdir`` holds, or None when it holds none."""
    try:
        doc = json.loads(read_json_text(outdir / METRICS_FILE))  # (a FIFO or a device there: refused)
    except (OSError, UnicodeDecodeError, ValueError, RecursionError):
        return None
    if not isinstance(doc, dict) or not str(doc.get("format", "")).startswith("cdpr.metrics"):
        return None
    log = doc.get("log")
    return log if isinstance(log, str) else None


def _same_log(a: str, b: str) -> bool:
    return a == b or os.path.realpath(a) == os.path.realpath(b)


def check_made_by_cdpr(outdir: str | Path, marker: str, starts: bytes, command: str, option: str = "-o") -> None:
    """Refuse an existing, non-empty ``outdir`` that cdpr did not make: one without the ``marker`` file whose
    first bytes are ``starts`` (a directory cdpr writes its outputs into replaces their namesakes there)."""
    p = Path(outdir)
    try:
        if not p.is_dir() or not any(p.iterdir()):
            return
    except OSError:
        return  # check_output probed it; the run's own write reports a change since
    try:
        with open_input(p / marker) as fh:
            ours = fh.read(len(starts)) == starts
    except OSError:
        ours = False
    if not ours:
        raise ConfigError(f"is not empty and holds no {marker} of `cdpr {command}`: its files of the same names "
                          "would be replaced", path=p, where=option, hint="choose a new or empty directory")


def check_estimate_outdir(outdir: str | Path, cfg, *, force: bool = False,  # noqa: ANN001 - an EstimateConfig
                          also: Iterable[str | None] = ()) -> None:
    """Refuse an estimate's OUTDIR before the run: an input, inside or around one, not writable, or holding
    something that is not this log's estimate (another log's run: unless ``force``)."""
    p = Path(outdir)
    check_output(p, [*estimate_inputs(cfg), *also], kind="dir", whole=True)
    if not p.is_dir():
        return
    try:
        empty = not any(p.iterdir())
    except OSError:
        return  # check_output probed it; the run's own write reports a change since
    if empty:
        return
    prev = _previous_log(p)
    if prev is None:
        raise ConfigError("is not empty and holds no cdpr estimate (no metrics.json); an output directory is "
                          "replaced whole", path=p, where="-o", hint="choose a new or empty directory")
    if not _same_log(prev, cfg.log) and not force:
        raise ConfigError(f"holds the estimate of another log ({prev})", path=p, where="-o",
                          hint="--force replaces it whole, or choose another -o")
