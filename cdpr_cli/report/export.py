"""Write the outputs of one `cdpr estimate` run into OUTDIR, atomically (temp dir + rename)."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from cdpr_cli.atomic import atomic_dir
from cdpr_cli.report.directio import DirectWriter
from cdpr_cli.schemas_util import load_schema

CSV_FLOAT = "%.17g"
PER_SAMPLE_MAX = 50_000  # estimate.mcap: one JSON message per sample up to this many samples, batches above
BATCH_SAMPLES = 4096
_MAX_NS = 2**32 * 10**9  # MCAP/Foxglove time range: [0, 2**32 s)


class CsvWriter:
    """estimate.csv written part by part: a header line, then full-precision rows (``%.17g`` round-trips
    float64; NaN written as empty), so an hour-long log never needs the whole table, nor its text.

    The rows are formatted by :mod:`cdpr_cli.report.csvfmt` (compiled, the same bytes ~20x faster, in
    ``threads`` threads) when numba is there (``compiled=None``: when available), by pandas otherwise
    and for any block the compiled formatter declines (ties, extreme exponents). ``background=True``
    formats and writes in a thread of its own, so ``add`` returns at once (a streamed run overlaps
    the CSV with the filter and the other outputs); an error there is raised by ``close``.
    """

    def __init__(self, path: Path, names: list[str], comments: dict[str, str] | None = None,
                 chunk: int = 1 << 15, compiled: bool | None = None, threads: int = 1,
                 background: bool = False) -> None:
        from cdpr_cli.report import csvfmt

        self.names, self.chunk = list(names), chunk
        self.compiled = csvfmt.available() if compiled is None else compiled
        self.formatter = csvfmt.RowFormatter(threads) if self.compiled else None
        self.fh = DirectWriter(path)  # O_DIRECT where it works: no kernel copy of gigabytes (directio.py)
        head = "".join(f"# {k}: {json.dumps(v)}\n" for k, v in (comments or {}).items()) + ",".join(names) + "\n"
        self.fh.write(head.encode("utf-8"))
        self._queue = self._thread = None
        self._error: BaseException | None = None
        if background:
            import queue
            import threading

            self._queue = queue.Queue(maxsize=1)
            self._thread = threading.Thread(target=self._work, name="cdpr-csv", daemon=True)
            self._thread.start()

    def add(self, cols: dict[str, np.ndarray]) -> None:
        if self._queue is None:
            self._write(cols)
            return
        if self._error is not None:
            self.close()
        self._queue.put(cols)

    def _work(self) -> None:
        while (cols := self._queue.get()) is not None:
            if self._error is None:
                try:
                    self._write(cols)
                except BaseException as exc:  # noqa: BLE001 - raised by close() in the caller's thread
                    self._error = exc

    def _write(self, cols: dict[str, np.ndarray]) -> None:
        import pandas as pd

        n = len(cols[self.names[0]]) if self.names else 0
        for start in range(0, n, self.chunk):
            block = np.column_stack([np.asarray(cols[k][start: start + self.chunk], dtype=float)
                                     for k in self.names])
            parts = self.formatter.rows(block) if self.formatter is not None else None
            if parts is None:
                parts = [pd.DataFrame(block, columns=self.names).to_csv(
                    None, index=False, header=False, float_format=CSV_FLOAT, na_rep="",
                    lineterminator="\n").encode("utf-8")]
            for text in parts:
                self.fh.write(text)

    def close(self) -> None:
        if self._thread is not None:
            self._queue.put(None)
            self._thread.join()
            self._thread = None
        if self.formatter is not None:
            self.formatter.close()
        self.fh.close()
        if self._error is not None:
            raise self._error


def write_table_csv(cols: dict[str, np.ndarray], path: Path, comments: dict[str, str] | None = None,
                    chunk: int = 1 << 15, compiled: bool | None = None) -> None:
    """The whole table ``cols`` as a CSV file (:class:`CsvWriter` in one part, formatted in threads)."""
    w = CsvWriter(path, list(cols), comments, chunk, compiled, threads=min(4, os.cpu_count() or 1))
    try:
        w.add(cols)
    finally:
        w.close()


def _num(x: float) -> float | None:
    return None if x != x else float(x)


def _stamps(t: np.ndarray, t0_ns: int, path: Path) -> tuple[np.ndarray, int]:
    """MCAP log times of samples ``t``, shifted into MCAP's range if needed, and that shift (ns)."""
    stamps = t0_ns + np.round(np.asarray(t) * 1e9).astype(np.int64)
    shift = 0
    if stamps.size and not (stamps.min() >= 0 and stamps.max() < _MAX_NS):
        # MCAP times are unsigned ns (Foxglove's sec a uint32): a CSV log may have negative relative times
        # and no epoch. Shift the channel so its first sample is at 0 and record the shift, rather than fail.
        shift = -int(stamps.min())
        if stamps.max() + shift >= _MAX_NS:
            from cdpr_cli.errors import InputError

            raise InputError("the log spans more than 2**32 s, more than MCAP times can hold", path=path)
    return stamps + shift, shift


class McapEstimateWriter:
    """estimate.mcap written part by part, for Foxglove, log_time = sample time: channel
    ``/cdpr/estimate`` (schema cdpr.Estimate, one JSON message per sample) for logs up to
    ``per_sample_max`` samples, else ``/cdpr/estimate_batch``.

    Above that size one JSON message per sample would cost minutes (an hour at 1 kHz is 3.6 M messages
    through Python) and no plot needs every one of them; the batched channel keeps every number of
    estimate.csv (the layout of the batched log format, :mod:`cdpr_cli.ingest.mcap_json`). ``t`` are
    the times of every sample of the log (the channel is shifted to start at 0 when they would fall
    outside MCAP's time range; the shift is recorded in the metadata).
    """

    def __init__(self, path: Path, t: np.ndarray, t0_ns: int, n: int, names: list[str],
                 per_sample_max: int | None = None) -> None:
        from mcap.well_known import MessageEncoding, SchemaEncoding
        from mcap.writer import CompressionType, Writer

        self.stamps, self.shift = _stamps(t, t0_ns, path)
        self.n, self.names = n, [k for k in names if k != "t"]
        self.batched = self.stamps.size > (PER_SAMPLE_MAX if per_sample_max is None else per_sample_max)
        self.fh = DirectWriter(path)  # O_DIRECT where it works: no kernel copy of gigabytes (directio.py)
        self.w = Writer(self.fh, compression=CompressionType.ZSTD, enable_crcs=True)
        self.w.start(profile="", library="cdpr")
        self.seq = 0
        if self.batched:
            sid = self.w.register_schema("cdpr.EstimateBatch", SchemaEncoding.JSONSchema,
                                         json.dumps(load_schema("mcap_estimate_batch")).encode())
            self.cid = self.w.register_channel("/cdpr/estimate_batch", "cdpr.batch", sid)
        else:
            sid = self.w.register_schema("cdpr.Estimate", SchemaEncoding.JSONSchema,
                                         json.dumps(load_schema("mcap_estimate")).encode())
            self.cid = self.w.register_channel("/cdpr/estimate", MessageEncoding.JSON, sid)

    def add(self, start: int, cols: dict[str, np.ndarray]) -> None:
        m = len(cols["t"])
        stamps = self.stamps[start: start + m]
        if self.batched:
            from cdpr_cli.ingest.mcap_json import batch_payloads

            payloads = batch_payloads(stamps, {"columns": self.names}, [cols[k] for k in self.names], BATCH_SAMPLES)
            for s, data in zip(range(0, m, BATCH_SAMPLES), payloads, strict=True):
                ns = int(stamps[s])
                self.w.add_message(self.cid, log_time=ns, publish_time=ns, data=data, sequence=self.seq)
                self.seq += 1
            return
        n = self.n

        def stack(keys: list[str]) -> np.ndarray:
            return np.column_stack([cols[k] for k in keys])

        P, V = stack([f"{a}" for a in "xyz"]), stack([f"v{a}" for a in "xyz"])
        TH, OM = stack([f"theta_{i + 1}" for i in range(n)]), stack([f"omega_{i + 1}" for i in range(n)])
        TE = stack([f"tension_{i + 1}" for i in range(n)])
        SP, SV = stack([f"sigma_{a}" for a in "xyz"]), stack([f"sigma_v{a}" for a in "xyz"])
        RP, RV = stack([f"ref_{a}" for a in "xyz"]), stack([f"ref_v{a}" for a in "xyz"])
        nis = np.asarray(cols["nis"])
        for k in range(m):
            ns = int(stamps[k])
            msg = {
                "timestamp": {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000},
                "p": P[k].tolist(), "v": V[k].tolist(), "theta": TH[k].tolist(), "omega": OM[k].tolist(),
                "tension": [_num(x) for x in TE[k]], "sigma_p": SP[k].tolist(), "sigma_v": SV[k].tolist(),
                "nis": _num(nis[k]), "reference_p": [_num(x) for x in RP[k]],
                "reference_v": [_num(x) for x in RV[k]],
            }
            self.w.add_message(self.cid, log_time=ns, publish_time=ns, data=json.dumps(msg).encode(),
                               sequence=self.seq)
            self.seq += 1

    def close(self, metadata: dict) -> None:
        if self.shift:
            metadata = {**metadata, "log_time_offset_ns": str(self.shift)}
        self.w.add_metadata("cdpr", {k: str(v) for k, v in metadata.items()})
        self.w.finish()
        self.fh.close()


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

    ``add(start, cols)`` appends rows ``start …`` to estimate.csv and estimate.mcap and keeps the
    figure rows (:class:`cdpr_cli.report.decimate.Decimator`); ``close`` writes metrics.json and the
    figures. ``dirpath`` is meant to be an :func:`cdpr_cli.atomic.atomic_dir`: a run that fails half
    way leaves nothing behind.
    """

    def __init__(self, dirpath: Path, t: np.ndarray, t0_ns: int, n: int, names: list[str], meta: dict,
                 figures: bool = True) -> None:
        from cdpr_cli.report.decimate import Decimator

        self.dir = Path(dirpath)
        self.meta = meta
        # the CSV, the costliest output, is formatted in a thread of its own, beside the filter's
        self.csv = CsvWriter(self.dir / "estimate.csv", names, comments=meta, background=True, threads=2)
        self.mcap = McapEstimateWriter(self.dir / "estimate.mcap", t, t0_ns, n, names)
        self.decimator = Decimator(len(t)) if figures else None

    def add(self, start: int, cols: dict[str, np.ndarray]) -> None:
        self.csv.add(cols)
        self.mcap.add(start, cols)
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

    def abort(self) -> None:
        """Stop the CSV thread and close the files of a run that failed (its directory is discarded)."""
        for close in (self.csv.close, self.mcap.fh.close):
            try:
                close()
            except Exception:  # noqa: BLE001, S110 - the run's own error is the one to report
                pass

    def _finish(self, metrics: dict, label: str, band: dict | None, gaps: list[tuple[float, float]]) -> list[str]:
        self.mcap.close({k: json.dumps(v) for k, v in self.meta.items()})
        with open(self.dir / "metrics.json", "w", encoding="utf-8") as fh:
            json.dump(metrics, fh, indent=2, allow_nan=False)
            fh.write("\n")
        written = ["estimate.csv", "estimate.mcap", "metrics.json"]
        if self.decimator is not None:
            from cdpr_cli.report.figures import write_estimate_figures

            figdir = self.dir / "figures"
            figdir.mkdir()
            paths = write_estimate_figures(self.decimator.table(), figdir, label=label, band=band, gaps=gaps,
                                           metrics=metrics)
            written += [f"figures/{Path(p).name}" for p in paths]
        return written


def write_estimate(run, outdir: str | Path, *, figures: bool = True) -> list[Path]:
    """Write estimate.csv, estimate.mcap, metrics.json and (optionally) figures/*.png of an in-memory
    run into ``outdir``.

    Everything is built in a sibling temporary directory and moved into place at the end, so an
    interrupted or failed run leaves no partial output. Returns the written paths (final locations).
    """
    outdir = Path(outdir)
    with atomic_dir(outdir) as tmp:
        w = EstimateWriter(tmp, run.table["t"], run.log.t0_ns, run.result.n, list(run.table),
                           output_meta(run.metrics), figures)
        w.add(0, run.table)
        written = w.close(run.metrics, run.label, run.band, gap_spans(run.result.t, run.result.gaps))
    return [outdir / w for w in written]
