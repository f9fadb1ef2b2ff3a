"""`cdpr estimate`: run one EKF over one log and measure it against its reference (paper §4–5).

One compute function and its orchestrators, in the shape of evo's ``main_ape``: :func:`measure` turns the
filter's parts into metrics and table rows; :func:`run` wires prepare → filter → measure in memory (the
whole :class:`EstimateResult` and table), :func:`run_to_dir` the same streamed into OUTDIR, and
:func:`run_metrics` the streamed numbers without files. Reading and checking are
:mod:`cdpr_cli.jobs.prepare`, the filter's parts :mod:`cdpr_cli.jobs.stream`, the measuring
:mod:`cdpr_cli.jobs.measure`.
"""

from __future__ import annotations

import tempfile
import threading
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from cdpr_cli.core.estimators import packed
from cdpr_cli.core.estimators.ekf import EstimateResult
from cdpr_cli.core.mechanics.robot import Robot
from cdpr_cli.errors import ConfigError
from cdpr_cli.jobs import measure as _measure
from cdpr_cli.jobs import stream
from cdpr_cli.jobs.estimate_config import EstimateConfig  # noqa: F401 - imported from here by the CLI and tests
from cdpr_cli.jobs.prepare import (  # noqa: F401 - the job's vocabulary, imported from here by the CLI and sweep
    ENGINES,
    FILTERS,
    SMOOTHERS,
    FilterErrors,
    Prepared,
    calibrated_angles,
    make_formulation,
    prepare,
    sensors_config,
)
from cdpr_cli.log import Log
from cdpr_cli.progress import NoProgress, Progress

TABLE_FORMATS = ("auto", "csv", "parquet")  # auto: estimate.csv for a log under LONG_LOG samples, else .parquet
LONG_LOG = 1_000_000  # samples (17 min at 1 kHz): a CSV of ~0.9 GB, Parquet ~0.4 (3.4 and 1.3 GB at 3.6 M)
STREAM_CHUNK = 1 << 13  # samples per streamed part (a power of two, as the figure bins): ~25 MB of a part in flight


@dataclass(frozen=True, eq=False)
class EstimateRun:
    """What one run produced: the filter result, the metrics document and the per-sample table."""

    config: EstimateConfig
    robot: Robot
    log: Log | None  # None for a streamed run (run_to_dir)
    result: EstimateResult | None  # None for a streamed run
    metrics: dict
    table: dict[str, np.ndarray] | None  # a streamed run's: the figure rows only
    band: dict | None = None
    warnings: list[str] = field(default_factory=list)
    table_file: str | None = None  # a streamed run's: estimate.csv or estimate.parquet

    @property
    def label(self) -> str:
        """The run's label as reports show it, e.g. ``EKF-P {1,2,3} ΔM open-loop``."""
        from cdpr_cli.report.runs import default_label

        return default_label(self.metrics)


Sink = Callable[[int, EstimateResult, dict[str, np.ndarray]], None]


def measure(prep: Prepared, parts: Iterable[tuple[int, EstimateResult]], sink: Sink | None = None) -> _measure.Measure:
    """The measured run: every part of the filter's output measured in order, its table rows handed to
    ``sink(start, part, rows)``, then the run-wide checks (the χ² innovation test, negative tensions).

    Parameters
    ----------
    prep : the prepared run (:func:`cdpr_cli.jobs.prepare.prepare`).
    parts : ``(start, part)`` pairs covering the log once, in order (one pair: the whole result).
    sink : what to do with each part's table rows (write them, keep them), or None.
    """
    meas = _measure.Measure(prep)
    for start, part in parts:
        rows = meas.add(start, part)
        if sink is not None:
            sink(start, part, rows)
    meas.check()
    return meas


def filter_parts(prep: Prepared, chunk: int, where: Path, progress: Progress,
                 stop: threading.Event | None = None) -> Iterator[tuple[int, EstimateResult]]:
    """The filter's parts, one ahead in a background thread, RTS-smoothed (spilled next to ``where``) when asked."""
    if prep.smoothed:
        return stream.smoothed_parts(prep, chunk, where, progress, stop)
    return stream.ahead(stream.parts(prep, chunk, stop), stop=stop)


def run(cfg: EstimateConfig, progress: Progress | None = None) -> EstimateRun:
    """Run one estimate in memory (the whole :class:`EstimateResult` and table), reporting the samples
    processed to ``progress``. `cdpr estimate` streams instead: :func:`run_to_dir`."""
    progress = progress or NoProgress()
    prep = prepare(cfg)
    build_note(prep, progress)
    progress.start(prep.log.n_samples, f"{cfg.filter} {Path(cfg.log).name}")
    with FilterErrors(prep):
        res = prep.estimator.run(prep.inputs(), progress.advance, record_cov=prep.record_cov)
    if prep.smoothed:
        xs, ss = prep.estimator.smooth(prep.inputs(), res)
        ss = stream.with_consider(ss, res.cov_consider)
        res = replace(res, x_smooth=xs, sigma_smooth=ss)
    table: dict[str, np.ndarray] = {}
    meas = measure(prep, [(0, res)], lambda start, part, rows: table.update(rows))
    return EstimateRun(cfg, prep.robot, prep.log, res, meas.metrics(), table, prep.band, prep.warnings)


def _without_kernels(robot: str | None) -> bool:
    """Whether the robot file is one the compiled kernels do not run: a rigid platform (its filter is numpy) or a
    point mass with pulleys (its errors are the run's)."""
    from cdpr_cli.config import load_robot

    if is_rigid_file(robot):
        return True
    try:
        return load_robot(robot).pulleys is not None
    except ConfigError:
        return False


def is_rigid_file(robot: str | None) -> bool:
    """Whether the robot file describes a rigid platform (``[platform]``); False for a point mass and for a file that
    cannot be read (the run that reads it says why)."""
    from cdpr_cli.config import PAPER_ROBOT, read_robot_doc

    try:
        return "platform" in read_robot_doc(PAPER_ROBOT if robot is None else Path(robot))
    except ConfigError:
        return False


def build_kernels_once(cfgs: Sequence[EstimateConfig], note: Callable[[str], None], runs: int | None = None) -> None:
    """Before many runs (``runs``, default one per config: a batch, a sweep, a tune fit's filter runs), build the
    compiled kernels here, once, when a run may take them and they are not yet built for this machine: each run
    alone is short enough for numpy (:func:`cdpr_cli.core.estimators.registry.choose`), but together they repay a build,
    which then runs where it is said (``note``) instead of silently in the first worker."""
    from cdpr_cli.core.estimators import ekf_fast
    from cdpr_cli.core.estimators import registry as estimators

    if (len(cfgs) if runs is None else runs) >= 2 and _rigid_wants_build(cfgs):
        from cdpr_cli.jobs.estimate_rigid import building_line

        note(building_line("the runs"))
        build_rigid_kernels()
    without: dict[str | None, bool] = {}  # per robot file, read once

    def fixed_exits(robot: str | None) -> bool:
        if robot not in without:
            without[robot] = _without_kernels(robot)
        return not without[robot]

    wanted = [c for c in cfgs if estimators.may_compile(estimators.filter_kind(c.filter), c.engine)
              and fixed_exits(c.robot)]
    if (len(cfgs) if runs is None else runs) < 2 or not wanted or not ekf_fast.available():
        return
    smoothed = any(estimators.smoothed(c.smoother) for c in wanted)
    if ekf_fast.compiled_for(smoothed):
        return
    note("building the compiled filter for this machine before the runs (once; about a minute, then cached)")
    _build_in_thread(lambda: ekf_fast.build(smoothed))


def _rigid_wants_build(cfgs: Sequence[EstimateConfig]) -> bool:
    """Whether a rigid run among ``cfgs`` asks for the compiled rigid filter (``--engine compiled``) and its kernels
    are not yet built here. ``auto`` takes them only for a log of 100 000 steps and more
    (:func:`cdpr_cli.core.estimators.registry.choose_rigid`), which is not read up front: such a run builds them itself,
    and says so."""
    from cdpr_cli.core.estimators import registry as estimators

    for robot, name, engine in {(c.robot, c.filter, c.engine) for c in cfgs if estimators.compiled_required(c.engine)}:
        if is_rigid_file(robot):
            try:
                if estimators.choose_rigid(estimators.filter_kind(name), engine).needs_build():
                    return True
            except (ValueError, ImportError):  # the UKF, no numba: that run says why
                continue
    return False


def build_rigid_kernels() -> None:
    """Build the compiled rigid filter here, now (:func:`cdpr_cli.core.estimators.rigid_fast.build`), before runs in
    other processes that would each build it; the caller has said so."""
    from cdpr_cli.core.estimators import rigid_fast

    _build_in_thread(rigid_fast.build)


def _build_in_thread(build: Callable[[], None]) -> None:
    """Run a kernels' build in a daemon thread and wait for it: a build is minutes inside LLVM, where the main thread
    could not take Ctrl-C or SIGTERM. Its exception is raised here."""
    failed: list[BaseException] = []

    def target() -> None:
        try:
            build()
        except BaseException as exc:  # noqa: BLE001 - raised again in the caller's thread
            failed.append(exc)

    worker = threading.Thread(target=target, name="cdpr-build", daemon=True)
    worker.start()
    while worker.is_alive():
        worker.join(0.1)
    if failed:
        raise failed[0]


def build_note(prep: Prepared, progress: Progress) -> None:
    """Say so when the run first builds the compiled kernels for this machine (once; the filter waits for it)."""
    if prep.estimator.needs_build(prep.smoothed):
        progress.note(f"building the compiled filter for this machine before the {prep.log.n_samples}-sample "
                      "log (once; about a minute, then cached)")


def table_format_for(table_format: str, n_samples: int) -> str:
    """The table a run writes: ``table_format``, where ``auto`` is csv below :data:`LONG_LOG` samples, else parquet.

    Parameters
    ----------
    table_format : ``auto``, ``csv`` or ``parquet`` (`cdpr estimate --format`).
    n_samples : the log's samples.
    """
    if table_format not in TABLE_FORMATS:
        raise ConfigError(f"unknown table format {table_format!r}", where="--format", hint=", ".join(TABLE_FORMATS))
    if table_format == "auto":
        return "csv" if n_samples < LONG_LOG else "parquet"
    return table_format


def run_to_dir(cfg: EstimateConfig, outdir: str | Path, *, figures: bool = True,
               progress: Progress | None = None, table_format: str = "auto",
               force: bool = False) -> EstimateRun:
    """Run one estimate and write OUTDIR as it goes (estimate.csv or estimate.parquet: ``table_format``,
    :func:`table_format_for`; estimate.mcap, metrics.json, figures).

    The filter runs in a background thread (the compiled loop releases the GIL) one part ahead of the
    writers, so on two cores formatting and writing the outputs costs little more than the filter
    itself; only one part of the per-sample outputs is in memory at a time. The directory is atomic:
    a run that fails (a divergence found at the end included) leaves nothing. The returned run has
    the metrics and the figure rows as ``table``; ``log`` and ``result`` are None (released before
    the figures are drawn). An existing OUTDIR is replaced whole, and only when it may be
    (:func:`cdpr_cli.jobs.outputs.check_estimate_outdir`, checked before anything is read; ``force``
    replaces another log's run).
    """
    from cdpr_cli.atomic import atomic_dir
    from cdpr_cli.jobs.outputs import check_estimate_outdir
    from cdpr_cli.report import decimate, export

    table_format_for(table_format, 0)  # an unknown format: refused before anything is read
    check_estimate_outdir(outdir, cfg, force=force)
    rigid = rigid_robot(cfg.robot)
    if rigid is not None:
        from cdpr_cli.jobs import estimate_rigid

        r = estimate_rigid.run_to_dir(cfg, rigid, outdir, progress=progress,
                                      table_format=lambda n: table_format_for(table_format, n), figures=figures)
        return EstimateRun(cfg, rigid, None, None, r.metrics, None, warnings=r.warnings, table_file=r.table_file)
    progress = progress or NoProgress()
    prep = replace(prepare(cfg), keep_cov=True)  # P for estimate.mcap's 2σ ellipsoid (~3 % of the filter's CPU)
    log = prep.log
    build_note(prep, progress)
    t0_ns, clock = export.clock_origin(log.t0_ns, cfg.t0_ns, log.source or cfg.log)
    table_format = table_format_for(table_format, log.n_samples)
    passes = 3 if prep.smoothed else 1  # filter, backward pass, output
    progress.start(log.n_samples * passes, f"{cfg.filter} {Path(cfg.log).name}")
    meta = {"filter": cfg.filter, "sensors": list(prep.sensors), "log": str(log.source or cfg.log),
            "robot": prep.robot.name, "reference": prep.reference}
    with atomic_dir(Path(outdir), replace=True) as tmp:
        writer: list = []  # the EstimateWriter, made when the first part's columns are known
        made, drawn = (tmp, log.t, t0_ns, prep.robot.n), (prep.robot, clock)  # drawn: estimate.mcap's scene

        def write(start: int, part: EstimateResult, rows: dict[str, np.ndarray]) -> None:
            if not writer:
                writer.append(export.EstimateWriter(*made, list(rows), meta, figures, table_format, *drawn))
            writer[0].add(start, rows, lambda r: packed.state_blocks(part, part.s, r))
            progress.advance(part.t.shape[0])

        chunk = max(STREAM_CHUNK, decimate.bin_size(log.n_samples))  # both powers of two
        stop = stream.Stop()
        try:
            # (the compiled kernels load in the filter thread: a first compile is seconds inside LLVM, where the
            # main thread could not take Ctrl-C; nothing else imports them, so no other thread races it)
            meas = measure(prep, filter_parts(prep, chunk, tmp.parent, progress, stop), write)
            m = meas.metrics()
            gaps = export.gap_spans(log.t, meas.gaps)
            extra = _write_trajectory_files(tmp, meas, log.t0_ns)
        except BaseException as exc:
            if isinstance(exc, KeyboardInterrupt):
                stop.interrupted = True
            if writer:  # no CSV thread left waiting for parts that will not come
                writer[0].abort(wait=not stop.interrupted)
            raise
        run = EstimateRun(cfg, prep.robot, None, None, m, None, prep.band, prep.warnings)
        # the figures need none of the per-sample arrays: let the log (0.8 GB for an hour with truth)
        # and the measuring go before drawing them
        del prep, meas, log, write
        writer[0].close(m, run.label, run.band, gaps)
        if figures and extra is not None:
            from cdpr_cli.report.figures_ref import write_reference_figure

            write_reference_figure(extra, m["reference_eval"], Path(tmp) / "figures", run.label)
    table = writer[0].decimator.table() if writer[0].decimator is not None else None
    return replace(run, table=table, table_file=writer[0].table_name)


def rigid_robot(path: str | None):  # noqa: ANN201 - a RigidRobot or None
    """The robot file's rigid platform (``[platform]``), read, else None (a point mass: read by the run itself)."""
    from cdpr_cli.config import PAPER_ROBOT, read_robot_doc
    from cdpr_cli.rigid_config import rigid_robot_from_dict

    p = PAPER_ROBOT if path is None else Path(path)
    doc = read_robot_doc(p)
    return rigid_robot_from_dict(doc, path=p) if "platform" in doc else None


def _write_trajectory_files(tmp: Path, meas: _measure.Measure, t0_ns: int):  # noqa: ANN202 - Pairs or None
    """estimate.tum (``--export-tum`` or ``--reference``) and, with a reference, estimate_at_reference.tum
    (the estimate at the associated reference stamps, in the reference's clock, before alignment: evo on
    it and the reference file gives metrics.json's APE). Returns the reference pairs, if any."""
    from cdpr_cli.report.tum import write_tum

    if meas.trajectory is None:
        return None
    t, p, _ = meas.trajectory.arrays()
    write_tum(Path(tmp) / "estimate.tum", t + t0_ns * 1e-9, p)
    pairs = None if meas.reference_eval is None else meas.reference_eval.pairs
    if pairs is not None:
        write_tum(Path(tmp) / "estimate_at_reference.tum", pairs.stamps, pairs.est_p_raw)
    return pairs


def run_collected(cfg: EstimateConfig, progress: Progress | None = None, *, log: Log | None = None,
                  robot: Robot | None = None) -> EstimateRun:
    """:func:`run_to_dir`'s numbers — the same streamed parts, so the same bits — with the whole per-sample table
    in memory and no files (the Python API's run, :mod:`cdpr`); ``log`` and ``robot`` as :func:`prepare` takes
    them. The run's ``result`` is None: the table holds every column estimate.csv would."""
    from cdpr_cli.report import decimate

    progress = progress or NoProgress()
    prep = prepare(cfg, log=log, robot=robot)
    build_note(prep, progress)
    progress.start(prep.log.n_samples * (3 if prep.smoothed else 1), f"{cfg.filter} {Path(cfg.log).name}")
    chunk = max(STREAM_CHUNK, decimate.bin_size(prep.log.n_samples))
    rows: list[dict[str, np.ndarray]] = []

    def keep(start: int, part: EstimateResult, r: dict[str, np.ndarray]) -> None:
        rows.append(r)
        progress.advance(part.t.shape[0])

    with tempfile.TemporaryDirectory(prefix="cdpr-") as spill:
        meas = measure(prep, filter_parts(prep, chunk, Path(spill), progress), keep)
    table = {k: np.concatenate([r[k] for r in rows]) for k in rows[0]} if rows else {}
    return EstimateRun(cfg, prep.robot, prep.log, None, meas.metrics(), table, prep.band, prep.warnings)


def run_metrics(cfg: EstimateConfig) -> dict:
    """The metrics document of :func:`run_to_dir` — the same parts, so the same numbers — without writing
    anything (`cdpr sweep`'s cells: hundreds of runs whose tables nobody reads); a rigid-platform robot file's by
    :func:`cdpr_cli.jobs.estimate_rigid.run_metrics`, as :func:`run_to_dir` routes it."""
    from cdpr_cli.report import decimate

    rigid = rigid_robot(cfg.robot)
    if rigid is not None:
        from cdpr_cli.jobs import estimate_rigid

        return estimate_rigid.run_metrics(cfg, rigid)
    prep = prepare(cfg)
    chunk = max(STREAM_CHUNK, decimate.bin_size(prep.log.n_samples))
    return measure(prep, filter_parts(prep, chunk, Path(tempfile.gettempdir()), NoProgress())).metrics()
