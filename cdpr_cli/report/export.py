"""Write the outputs of one `cdpr estimate` run into OUTDIR, atomically (temp dir + rename)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from cdpr_cli.atomic import atomic_dir
from cdpr_cli.interrupts import phase

_MAX_NS = 2**32 * 10**9  # MCAP/Foxglove time range: [0, 2**32 s)
TABLE_FORMATS = ("csv", "parquet")  # the table writers (jobs.estimate.table_format_for chooses one)


def _arrow_table(names: list[str], cols: dict[str, np.ndarray]):  # noqa: ANN202 - a pyarrow.Table
    """The table's columns as float64 Arrow arrays, NaN as null (an empty CSV cell, a Parquet null)."""
    import pyarrow as pa

    return pa.table({k: pa.array(np.asarray(cols[k], dtype=float), from_pandas=True) for k in names})


class _Background:
    """``write(cols)`` run in a thread of its own (pyarrow's writers release the GIL), so ``add`` returns at
    once and a streamed run overlaps the table with the filter; an error there is raised by ``close``."""

    def __init__(self, write, background: bool) -> None:  # noqa: ANN001 - a callable of one part
        self._write = write
        self._queue = self._thread = None
        self._error: BaseException | None = None
        self._aborted = False
        if background:
            import queue
            import threading

            # pandas formats the blocks the compiled formatter declines, in the thread: import it here,
            # first. A first import in a thread while the main thread imports it too can hand one of
            # them the half-built module ("partially initialized module 'pandas' has no attribute
            # 'DataFrame'"; benchmarks/bench_repeat.py runs the estimate in a loop to catch it).
            import pandas  # noqa: F401

            self._queue = queue.Queue(maxsize=1)
            self._thread = threading.Thread(target=self._work, name="cdpr-table", daemon=True)
            self._thread.start()

    def add(self, cols: dict[str, np.ndarray]) -> None:
        if self._queue is None:
            self._write(cols)
            return
        if self._error is not None:
            self.join()
        self._queue.put(cols)

    def _work(self) -> None:
        while (cols := self._queue.get()) is not None:
            if self._error is None and not self._aborted:
                try:
                    self._write(cols)
                except BaseException as exc:  # noqa: BLE001 - raised by join() in the caller's thread
                    self._error = exc

    def join(self) -> None:
        if self._thread is not None:
            self._queue.put(None)
            self._thread.join()
            self._thread = None
        if self._error is not None:
            raise self._error

    def abort(self) -> bool:
        """Stop without waiting (an interrupted run: its directory is discarded): a queued part is dropped and
        the part being written, if any, ends on its own in the daemon thread. True when nothing writes any more."""
        import queue

        self._aborted = True
        if self._thread is None:
            return True
        for step in (self._queue.get_nowait, lambda: self._queue.put_nowait(None)):
            try:
                step()
            except (queue.Empty, queue.Full):
                pass
        self._thread = None
        return False


class _ArrowWriter:
    """A table written part by part through a pyarrow writer (``self.writer``), in a thread when asked."""

    def __init__(self, names: list[str], writer: object, background: bool) -> None:
        self.names = list(names)
        self.writer = writer
        self.bg = _Background(lambda cols: self.writer.write_table(_arrow_table(self.names, cols)), background)

    def add(self, cols: dict[str, np.ndarray]) -> None:
        self.bg.add(cols)

    def close(self) -> None:
        try:
            self.bg.join()
        finally:
            self._close()

    def abort(self) -> None:
        """Stop at once (see ``_Background.abort``); the files are closed here only when no thread writes them."""
        if self.bg.abort():
            self._close()

    def _close(self) -> None:
        raise NotImplementedError


class CsvWriter(_ArrowWriter):
    """estimate.csv written part by part by pyarrow's CSV writer: ``# key: value`` comment lines, a header,
    then rows of shortest round-trip float64 text (NaN written as empty), so an hour-long log never needs
    the whole table, nor its text. ``background=True`` writes in a thread of its own."""

    def __init__(self, path: Path, names: list[str], comments: dict[str, str] | None = None,
                 background: bool = False) -> None:
        import pyarrow as pa
        import pyarrow.csv as pacsv

        self.fh = pa.OSFile(str(path), "wb")
        head = "".join(f"# {k}: {json.dumps(v)}\n" for k, v in (comments or {}).items()) + ",".join(names) + "\n"
        self.fh.write(head.encode("utf-8"))
        schema = pa.schema([(k, pa.float64()) for k in names])
        options = pacsv.WriteOptions(include_header=False)
        super().__init__(names, pacsv.CSVWriter(self.fh, schema, write_options=options), background)

    def _close(self) -> None:
        if not self.fh.closed:
            self.writer.close()
            self.fh.close()


class ParquetWriter(_ArrowWriter):
    """estimate.parquet written part by part by pyarrow (one row group a part, float64 columns, NaN as null);
    the CSV's comment lines are the file's key-value metadata (``cdpr.<key>``, JSON values)."""

    def __init__(self, path: Path, names: list[str], comments: dict[str, str] | None = None,
                 background: bool = False) -> None:
        import pyarrow as pa
        import pyarrow.parquet as pq

        meta = {f"cdpr.{k}": json.dumps(v) for k, v in (comments or {}).items()}
        schema = pa.schema([(k, pa.float64()) for k in names], metadata=meta)
        # no dictionary encoding: float64 estimates hardly repeat, so trying only costs CPU (measured in
        # benchmarks/RESULTS.md; snappy, the default codec, kept: the file is smaller than with dictionaries)
        super().__init__(names, pq.ParquetWriter(str(path), schema, use_dictionary=False), background)

    def _close(self) -> None:
        if self.writer.is_open:
            self.writer.close()


TABLE_WRITERS = {"csv": CsvWriter, "parquet": ParquetWriter}


def _num(x: float) -> float | None:
    return None if x != x else float(x)


def _part_stamps(t: np.ndarray, t0_ns: int, shift: int) -> np.ndarray:
    """MCAP log times (ns) of samples ``t`` with the channel's ``shift`` (:func:`_stamp_shift`)."""
    return t0_ns + np.round(np.asarray(t) * 1e9).astype(np.int64) + shift


def _stamp_shift(t: np.ndarray, t0_ns: int, path: Path) -> int:
    """The shift (ns) that puts the MCAP log times of samples ``t`` into MCAP's range (0 when they are).

    From the first and last time alone (rounding is monotonic): no array of every sample's stamp."""
    t = np.asarray(t)
    if not t.size:
        return 0
    lo, hi = (int(_part_stamps(np.array([x]), t0_ns, 0)[0]) for x in (t.min(), t.max()))
    shift = 0
    if not (lo >= 0 and hi < _MAX_NS):
        # MCAP times are unsigned ns (Foxglove's sec a uint32): a CSV log may have negative relative times
        # and no epoch. Shift the channel so its first sample is at 0 and record the shift, rather than fail.
        shift = -lo
        if hi + shift >= _MAX_NS:
            from cdpr_cli.errors import InputError

            raise InputError("the log spans more than 2**32 s, more than MCAP times can hold", path=path)
    return shift


def estimate_fields(n: int, names: list[str] | None = None) -> list[tuple[str, int, str, list[str]]]:
    """The fields of estimate.mcap's ``cdpr/msg/Estimate`` message for ``n`` motors: (name, array length or
    0 for a scalar, comment, the estimate.csv columns it holds); with the table's column ``names``, also
    the optional ones it has (the tensions' σ and truth, ``--smoother rts``'s smoothed state and σ, the disturbance
    torques, the NEES against truth)."""
    def axes(prefix: str) -> list[str]:
        return [f"{prefix}{a}" for a in "xyz"]

    def motors(prefix: str) -> list[str]:
        return [f"{prefix}_{i + 1}" for i in range(n)]

    return [("p", 3, "position, m", axes("")), ("v", 3, "velocity, m/s", axes("v")),
            ("theta", n, "motor angle, rad", motors("theta")), ("omega", n, "motor speed, rad/s", motors("omega")),
            ("tension", n, "cable tension, N", motors("tension")),
            ("sigma_p", 3, "position std, m", axes("sigma_")), ("sigma_v", 3, "velocity std, m/s", axes("sigma_v")),
            ("sigma_theta", n, "angle std, rad", motors("sigma_theta")),
            ("sigma_omega", n, "motor speed std, rad/s", motors("sigma_omega")),
            ("nis", 0, "normalised innovation squared (NaN: no correction)", ["nis"]),
            ("reference_p", 3, "reference position, m", axes("ref_")),
            ("reference_v", 3, "reference velocity, m/s", axes("ref_v")),
            ("fk_p", 3, "FK1234 position, m (NaN: infeasible)", axes("fk_")),
            ("fk_v", 3, "FK1234 velocity, m/s", axes("fk_v"))] + [
        f for f in (("sigma_tension", n, "cable tension std (linearised), N", motors("sigma_tension")),
                    ("reference_tension", n, "true cable tension, N", motors("ref_tension")),
                    ("smoothed_p", 3, "RTS-smoothed position, m", axes("smoothed_")),
                    ("smoothed_v", 3, "RTS-smoothed velocity, m/s", axes("smoothed_v")),
                    ("smoothed_sigma_p", 3, "RTS-smoothed position std, m", axes("smoothed_sigma_")),
                    ("smoothed_sigma_v", 3, "RTS-smoothed velocity std, m/s", axes("smoothed_sigma_v")),
                    ("disturbance", n, "estimated disturbance torque per motor, N m", motors("disturbance")),
                    ("sigma_disturbance", n, "disturbance torque std, N m", motors("sigma_disturbance")),
                    ("smoothed_disturbance", n, "RTS-smoothed disturbance torque, N m", motors("smoothed_disturbance")),
                    ("ref_disturbance", n, "the simulator's friction torque the model misses, N m",
                     motors("ref_disturbance")),
                    ("nees_p", 0, "position NEES against the truth (3 dof)", ["nees_p"]),
                    ("nees_v", 0, "velocity NEES against the truth (3 dof)", ["nees_v"]))
        if names is not None and all(c in names for c in f[3])]


class McapEstimateWriter:
    """estimate.mcap written part by part, for Foxglove: channel ``/cdpr/estimate``, one ROS 2 CDR message
    (schema ``cdpr/msg/Estimate``, :func:`estimate_fields`) per sample holding every number of its
    estimate.csv row, log_time = sample time, through foxglove-sdk (:mod:`cdpr_cli.ingest.mcap_writer`);
    with the ``robot``, also the display-rate pose, transform and scene of
    :mod:`cdpr_cli.report.foxglove_scene`, in the same times.

    ``t`` are the times of every sample of the log, ``t0_ns`` the absolute time of t = 0
    (:func:`clock_origin`; the channel is shifted to start at 0 when they would fall outside MCAP's time
    range; the shift is recorded in the metadata). ``path`` is written in place: it is meant to be inside an
    :func:`cdpr_cli.atomic.atomic_dir`.
    """

    def __init__(self, path: Path, t: np.ndarray, t0_ns: int, n: int, names: list[str], robot=None,  # noqa: ANN001
                 clock: str = "log") -> None:
        from cdpr_cli.ingest.mcap_writer import CdrMcapWriter

        self.t, self.t0_ns, self.shift = t, t0_ns, _stamp_shift(t, t0_ns, path)
        self.clock = clock
        self.spec = estimate_fields(n, names)
        self.fields = [(name, w, comment) for name, w, comment, _ in self.spec]
        self.w = CdrMcapWriter(path)
        self.w.channel("/cdpr/estimate", "cdpr/msg/Estimate", self.fields)
        self.scene = None
        if robot is not None:
            from cdpr_cli.report.foxglove_scene import FoxgloveScene

            self.scene = FoxgloveScene(self.w.ctx, robot.exit_points, list(robot.motor_names),
                                       float(t[0]) if len(t) else 0.0)

    def add(self, start: int, cols: dict[str, np.ndarray], pos_cov=None) -> None:  # noqa: ANN001 - a callable
        """Rows ``start …`` of the table; ``pos_cov(rows)``: their position covariances (k, 3, 3), for the
        scene's 2σ ellipsoid (None: P was not recorded, no ellipsoid)."""
        m = len(cols["t"])
        block = {name: ([cols[c] for c in columns] if w else cols[columns[0]]) for name, w, _, columns in self.spec}
        stamps = _part_stamps(self.t[start: start + m], self.t0_ns, self.shift)
        self.w.add(stamps, [block])
        if self.scene is not None:
            self.scene.add(cols["t"], stamps, (cols["x"], cols["y"], cols["z"]), pos_cov)

    def close(self, metadata: dict) -> None:
        metadata = {**metadata, "t0_ns": str(self.t0_ns), "clock": json.dumps(_CLOCKS[self.clock])}
        if self.shift:
            metadata = {**metadata, "log_time_offset_ns": str(self.shift)}
        if self.scene is not None:
            from cdpr_cli.report import foxglove_scene as fs

            metadata = {**metadata, "display_hz": f"{self.scene.clock.hz:g}", "frame_id": json.dumps(fs.WORLD),
                        "display_frames": str(self.scene.frames),
                        "ellipsoid_frames": str(self.scene.ellipsoid_frames)}
        self.w.close(metadata)
        if self.scene is not None:
            self.scene.close()


_CLOCKS = {"log": "the log's own clock", "--t0": "the log's relative time from --t0",
           "relative": "the log's relative time from 1970-01-01 (no clock in the log, no --t0)"}


def clock_origin(log_t0_ns: int, stated_ns: int | None, path: str | Path | None = None) -> tuple[int, str]:
    """The absolute time (ns since the epoch) that estimate.mcap gives the log's t = 0, and where it comes
    from (a key of ``_CLOCKS``): the log's own clock; ``--t0`` (``stated_ns``) for a log whose time is relative
    (``t0_ns`` 0: the simulator's, a CSV without ``t0_ns``); else 0, stamps from 1970-01-01. A ``--t0`` on a
    log with a clock of its own is refused (two origins, one of them wrong)."""
    if stated_ns is None:
        return int(log_t0_ns), "log" if log_t0_ns else "relative"
    if log_t0_ns:
        from datetime import datetime, timezone

        from cdpr_cli.errors import ConfigError

        at = datetime.fromtimestamp(log_t0_ns // 10**9, tz=timezone.utc).isoformat()
        raise ConfigError(f"the log has a clock of its own (t = 0 at {at}); --t0 is for a log whose time "
                          "starts at zero", path=path, where="--t0")
    return int(stated_ns), "--t0"


def gap_spans(t: np.ndarray, gaps: np.ndarray) -> list[tuple[float, float]]:
    """[t_start, t_end] of every step the filter predicted through (``gaps`` marks its end sample)."""
    t = np.asarray(t)
    ends = np.flatnonzero(np.asarray(gaps))
    return [(float(t[k - 1]), float(t[k])) for k in ends if k > 0]


def output_meta(metrics: dict) -> dict:
    """What estimate.csv's comment lines and estimate.mcap's metadata say of the run."""
    return {k: metrics[k] for k in ("filter", "sensors", "log", "robot", "reference")}


class EstimateWriter:
    """The files of one `cdpr estimate` run, written into ``dirpath`` as the table's parts arrive.

    ``add(start, cols)`` appends rows ``start …`` to estimate.csv (or estimate.parquet: ``table_format``)
    and estimate.mcap and keeps the
    figure rows (:class:`cdpr_cli.report.decimate.Decimator`); ``close`` writes metrics.json and the
    figures. ``dirpath`` is meant to be an :func:`cdpr_cli.atomic.atomic_dir`: a run that fails half
    way leaves nothing behind.
    """

    def __init__(self, dirpath: Path, t: np.ndarray, t0_ns: int, n: int, names: list[str], meta: dict,
                 figures: bool = True, table_format: str = "csv", robot=None, clock: str = "log") -> None:  # noqa: ANN001
        from cdpr_cli.report.decimate import Decimator

        if table_format not in TABLE_FORMATS:
            from cdpr_cli.errors import ConfigError

            raise ConfigError(f"unknown table format {table_format!r}", where="--format", hint=", ".join(TABLE_FORMATS))
        self.dir = Path(dirpath)
        self.meta = meta
        self.table_name = f"estimate.{table_format}"
        # the table, the costliest output, is written in a thread of its own, beside the filter's
        self.csv = TABLE_WRITERS[table_format](self.dir / self.table_name, names, comments=meta, background=True)
        self.mcap = McapEstimateWriter(self.dir / "estimate.mcap", t, t0_ns, n, names, robot, clock)
        self.robot = robot
        self.decimator = Decimator(len(t)) if figures else None

    def add(self, start: int, cols: dict[str, np.ndarray], pos_cov=None) -> None:  # noqa: ANN001 - a callable
        """Rows ``start …``; ``pos_cov``: :meth:`McapEstimateWriter.add`'s."""
        phase("writing")  # (a test hook: cdpr_cli.interrupts)
        self.csv.add(cols)
        self.mcap.add(start, cols, pos_cov)
        if self.decimator is not None:
            self.decimator.add(start, cols)

    def close(self, metrics: dict, label: str, band: dict | None, gaps: list[tuple[float, float]]) -> list[str]:
        """Finish the files; returns their names relative to the directory.

        The CSV thread is joined last: on a long log it is still writing its last parts while the
        metrics and the figures are done here.
        """
        try:
            written = self._finish(metrics, label, band, gaps)
        finally:
            self.csv.close()
        return written

    def abort(self, wait: bool = True) -> None:
        """Stop the table's thread and close the files of a run that failed (its directory is discarded);
        ``wait=False`` (Ctrl-C, SIGTERM) does not wait for the part being formatted (~0.1 s, a second on a
        loaded machine): the daemon thread ends it on its own."""
        for close in ((self.csv.close if wait else self.csv.abort), self.mcap.w.writer.close):
            try:
                close()
            except Exception:  # noqa: BLE001, S110 - the run's own error is the one to report
                pass

    def _finish(self, metrics: dict, label: str, band: dict | None, gaps: list[tuple[float, float]]) -> list[str]:
        self.mcap.close({k: json.dumps(v) for k, v in self.meta.items()})
        write_metrics(self.dir / "metrics.json", metrics)
        written = [self.table_name, "estimate.mcap", "metrics.json"]
        if self.robot is not None:
            from cdpr_cli.report.foxglove_scene import LAYOUT_FILE, write_layout

            write_layout(self.dir / LAYOUT_FILE, self.robot.exit_points)
            written.append(LAYOUT_FILE)
        if self.decimator is not None:
            from cdpr_cli.report.figures import write_estimate_figures

            figdir = self.dir / "figures"
            figdir.mkdir()
            paths = write_estimate_figures(self.decimator.table(), figdir, label=label, band=band, gaps=gaps,
                                           metrics=metrics)
            written += [f"figures/{Path(p).name}" for p in paths]
        return written


def write_metrics(path: Path, metrics: dict) -> None:
    """metrics.json: strict JSON (no NaN), indented, one trailing newline; ``path`` inside an atomic directory."""
    with open(path, "w", encoding="utf-8") as fh:
        json.dump(metrics, fh, indent=2, allow_nan=False)
        fh.write("\n")


def write_rigid_mcap(path: Path, cols: dict[str, np.ndarray], t: np.ndarray, t0_ns: int, clock: str, meta: dict,
                     position: np.ndarray, quaternion: np.ndarray, robot=None) -> None:  # noqa: ANN001 - a RigidRobot
    """A rigid platform's estimate.mcap: ``/cdpr/estimate`` (schema ``cdpr/msg/RigidEstimate``, one float64 field a
    table column, each sample) and, at the display rate, ``/cdpr/pose`` (geometry_msgs/PoseStamped: the platform
    frame's ``position`` (N, 3) and ``quaternion`` (N, 4) qw qx qy qz); log_time = sample time as
    :class:`McapEstimateWriter`'s; with ``robot``, also ``/cdpr/tf`` and ``/cdpr/scene``, the platform and its cables
    (:class:`cdpr_cli.report.foxglove_rigid.RigidScene`). ``path`` is meant to be inside an
    :func:`cdpr_cli.atomic.atomic_dir`."""
    from collections import deque

    import foxglove

    from cdpr_cli.ingest.mcap_writer import CdrMcapWriter
    from cdpr_cli.report import foxglove_scene as fs

    shift = _stamp_shift(t, t0_ns, path)
    stamps = _part_stamps(t, t0_ns, shift)
    names = [c for c in cols if c != "t"]
    w = CdrMcapWriter(path)
    w.channel(fs.ESTIMATE_TOPIC, "cdpr/msg/RigidEstimate", [(c, 0, "estimate.csv column " + c) for c in names])
    w.add(stamps, [{c: cols[c] for c in names}])
    if robot is not None:
        from cdpr_cli.report.foxglove_rigid import RigidScene

        scene = RigidScene(w.ctx, robot.cables.exit_points, list(robot.cables.motor_names),
                           robot.platform.attachments, float(t[0]))
        scene.add_poses(np.asarray(t), stamps, position, quaternion)
        pose = scene
    else:
        pose = foxglove.Channel(fs.POSE_TOPIC, message_encoding="cdr", context=w.ctx,
                                schema=foxglove.Schema(name=fs.POSE_SCHEMA, encoding="ros2msg",
                                                       data=fs.POSE_DEFINITION.encode("utf-8")))
        rows = fs.DisplayClock(float(t[0]), fs.DISPLAY_HZ).pick(np.asarray(t))
        ok = rows[np.isfinite(position[rows]).all(axis=1) & np.isfinite(quaternion[rows]).all(axis=1)]
        msgs = fs.encode_poses(stamps[ok], position[ok], q_xyzw=quaternion[ok][:, [1, 2, 3, 0]])
        deque(map(pose.base.log, msgs, stamps[ok].tolist()), maxlen=0)
    metadata = {**{k: json.dumps(v) for k, v in meta.items()}, "t0_ns": str(t0_ns),
                "clock": json.dumps(_CLOCKS[clock]), "display_hz": f"{fs.DISPLAY_HZ:g}",
                "frame_id": json.dumps(fs.WORLD)}
    if shift:
        metadata["log_time_offset_ns"] = str(shift)
    w.close(metadata)
    pose.close()


def write_estimate(run, outdir: str | Path, *, figures: bool = True, table_format: str = "csv") -> list[Path]:
    """Write estimate.csv (or .parquet), estimate.mcap, estimate.layout.json, metrics.json and (optionally)
    figures/*.png of an in-memory run into ``outdir``.

    Everything is built in a sibling temporary directory and moved into place at the end, so an
    interrupted or failed run leaves no partial output. Returns the written paths (final locations).
    The scene's 2σ ellipsoid needs the run's recorded P (``result.cov``: a log with truth, or the smoother).
    """
    outdir = Path(outdir)
    res = run.result
    t0_ns, clock = clock_origin(run.log.t0_ns, getattr(run.config, "t0_ns", None), run.log.source)
    pos_cov = None
    if res.cov is not None:
        from cdpr_cli.core.estimators.packed import state_blocks

        def pos_cov(rows: np.ndarray) -> np.ndarray:
            return state_blocks(res, res.s, rows)
    with atomic_dir(outdir) as tmp:
        w = EstimateWriter(tmp, run.table["t"], t0_ns, res.n, list(run.table),
                           output_meta(run.metrics), figures, table_format, robot=run.robot, clock=clock)
        w.add(0, run.table, pos_cov)
        written = w.close(run.metrics, run.label, run.band, gap_spans(res.t, res.gaps))
    return [outdir / w for w in written]
