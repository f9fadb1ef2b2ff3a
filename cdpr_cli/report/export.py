"""Write the outputs of one `cdpr estimate` run into OUTDIR, atomically (temp dir + rename)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from cdpr_cli.atomic import atomic_dir
from cdpr_cli.schemas_util import load_schema

CSV_FLOAT = "%.17g"
PER_SAMPLE_MAX = 50_000  # estimate.mcap: one JSON message per sample up to this many samples, batches above
BATCH_SAMPLES = 4096
_MAX_NS = 2**32 * 10**9  # MCAP/Foxglove time range: [0, 2**32 s)


def write_table_csv(cols: dict[str, np.ndarray], path: Path, comments: dict[str, str] | None = None,
                    chunk: int = 50_000, compiled: bool | None = None) -> None:
    """A header line and full-precision rows (``%.17g`` round-trips float64; NaN written as empty).

    Written ``chunk`` rows at a time, so an hour-long log never needs a second copy of the whole table.
    The rows are formatted by :mod:`cdpr_cli.report.csvfmt` (compiled, the same bytes ~10x faster) when
    numba is there (``compiled=None``: when available), by pandas otherwise and for any chunk the
    compiled formatter declines (ties, extreme exponents).
    """
    import pandas as pd

    from cdpr_cli.report import csvfmt

    use_compiled = csvfmt.available() if compiled is None else compiled
    names = list(cols)
    n = len(next(iter(cols.values()))) if cols else 0
    with open(path, "wb") as fh:
        head = "".join(f"# {k}: {json.dumps(v)}\n" for k, v in (comments or {}).items()) + ",".join(names) + "\n"
        fh.write(head.encode("utf-8"))
        for start in range(0, n, chunk):
            block = {k: np.asarray(cols[k][start : start + chunk], dtype=float) for k in names}
            text = csvfmt.format_rows(np.column_stack(list(block.values()))) if use_compiled and names else None
            if text is None:
                text = pd.DataFrame(block).to_csv(None, index=False, header=False, float_format=CSV_FLOAT,
                                                  na_rep="", lineterminator="\n").encode("utf-8")
            fh.write(text)


def _num(x: float) -> float | None:
    return None if x != x else float(x)


def _batched_estimate(w, cols: dict[str, np.ndarray], stamps: np.ndarray, batch: int) -> None:
    """Channel ``/cdpr/estimate_batch`` (schemas/mcap_estimate_batch.schema.json): every CSV column, lossless."""
    from mcap.well_known import SchemaEncoding

    from cdpr_cli.ingest.mcap_json import batch_payloads

    names = [k for k in cols if k != "t"]
    sid = w.register_schema("cdpr.EstimateBatch", SchemaEncoding.JSONSchema,
                            json.dumps(load_schema("mcap_estimate_batch")).encode())
    cid = w.register_channel("/cdpr/estimate_batch", "cdpr.batch", sid)
    payloads = batch_payloads(stamps, {"columns": names}, [cols[k] for k in names], batch)
    for b, (s, data) in enumerate(zip(range(0, stamps.size, batch), payloads, strict=True)):
        ns = int(stamps[s])
        w.add_message(cid, log_time=ns, publish_time=ns, data=data, sequence=b)


def write_estimate_mcap(cols: dict[str, np.ndarray], n: int, t0_ns: int, path: Path, metadata: dict,
                        per_sample_max: int | None = None) -> None:
    """The estimate for Foxglove, log_time = sample time: channel ``/cdpr/estimate`` (schema cdpr.Estimate,
    one JSON message per sample) up to ``per_sample_max`` samples, else ``/cdpr/estimate_batch``.

    Above that size one JSON message per sample would cost minutes (an hour at 1 kHz is 3.6 M messages
    through Python) and no plot needs every one of them; the batched channel keeps every number of
    estimate.csv (the same layout as the batched log format, :mod:`cdpr_cli.ingest.mcap_json`).
    """
    from mcap.well_known import MessageEncoding, SchemaEncoding
    from mcap.writer import CompressionType, Writer

    t = np.asarray(cols["t"])
    stamps = t0_ns + np.round(t * 1e9).astype(np.int64)
    if t.size and not (stamps.min() >= 0 and stamps.max() < _MAX_NS):
        # MCAP times are unsigned ns (Foxglove's sec a uint32): a CSV log may have negative relative times
        # and no epoch. Shift the channel so its first sample is at 0 and record the shift, rather than fail.
        shift = -int(stamps.min())
        stamps = stamps + shift
        if stamps.max() >= _MAX_NS:
            from cdpr_cli.errors import InputError

            raise InputError("the log spans more than 2**32 s, more than MCAP times can hold", path=path)
        metadata = {**metadata, "log_time_offset_ns": str(shift)}
    if t.shape[0] > (PER_SAMPLE_MAX if per_sample_max is None else per_sample_max):
        with open(path, "wb") as fh:
            w = Writer(fh, compression=CompressionType.ZSTD, enable_crcs=True)
            w.start(profile="", library="cdpr")
            _batched_estimate(w, cols, stamps, BATCH_SAMPLES)
            w.add_metadata("cdpr", {k: str(v) for k, v in metadata.items()})
            w.finish()
        return

    schema = load_schema("mcap_estimate")
    P = np.column_stack([cols[a] for a in "xyz"])
    V = np.column_stack([cols[f"v{a}"] for a in "xyz"])
    TH = np.column_stack([cols[f"theta_{i + 1}"] for i in range(n)])
    OM = np.column_stack([cols[f"omega_{i + 1}"] for i in range(n)])
    TE = np.column_stack([cols[f"tension_{i + 1}"] for i in range(n)])
    SP = np.column_stack([cols[f"sigma_{a}"] for a in "xyz"])
    SV = np.column_stack([cols[f"sigma_v{a}"] for a in "xyz"])
    RP = np.column_stack([cols[f"ref_{a}"] for a in "xyz"])
    RV = np.column_stack([cols[f"ref_v{a}"] for a in "xyz"])
    nis = np.asarray(cols["nis"])
    with open(path, "wb") as fh:
        w = Writer(fh, compression=CompressionType.ZSTD, enable_crcs=True)
        w.start(profile="", library="cdpr")
        sid = w.register_schema("cdpr.Estimate", SchemaEncoding.JSONSchema, json.dumps(schema).encode())
        cid = w.register_channel("/cdpr/estimate", MessageEncoding.JSON, sid)
        for k in range(t.shape[0]):
            ns = int(stamps[k])
            msg = {
                "timestamp": {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000},
                "p": P[k].tolist(), "v": V[k].tolist(), "theta": TH[k].tolist(), "omega": OM[k].tolist(),
                "tension": [_num(x) for x in TE[k]], "sigma_p": SP[k].tolist(), "sigma_v": SV[k].tolist(),
                "nis": _num(nis[k]), "reference_p": [_num(x) for x in RP[k]],
                "reference_v": [_num(x) for x in RV[k]],
            }
            w.add_message(cid, log_time=ns, publish_time=ns, data=json.dumps(msg).encode(), sequence=k)
        w.add_metadata("cdpr", {k: str(v) for k, v in metadata.items()})
        w.finish()


def gap_spans(run) -> list[tuple[float, float]]:
    """[t_start, t_end] of every step the filter predicted through (``result.gaps`` marks its end sample)."""
    t = np.asarray(run.result.t)
    ends = np.flatnonzero(np.asarray(run.result.gaps))
    return [(float(t[k - 1]), float(t[k])) for k in ends if k > 0]


def write_estimate(run, outdir: str | Path, *, figures: bool = True) -> list[Path]:
    """Write estimate.csv, estimate.mcap, metrics.json and (optionally) figures/*.png into ``outdir``.

    Everything is built in a sibling temporary directory and moved into place at the end, so an
    interrupted or failed run leaves no partial output. Returns the written paths (final locations).
    """
    outdir = Path(outdir)
    written: list[str] = []
    with atomic_dir(outdir) as tmp:
        meta = {"filter": run.metrics["filter"], "sensors": run.metrics["sensors"], "log": run.metrics["log"],
                "robot": run.metrics["robot"], "reference": run.metrics["reference"]}
        write_table_csv(run.table, tmp / "estimate.csv", comments=meta)
        write_estimate_mcap(run.table, run.result.n, run.log.t0_ns, tmp / "estimate.mcap",
                            {k: json.dumps(v) for k, v in meta.items()})
        with open(tmp / "metrics.json", "w", encoding="utf-8") as fh:
            json.dump(run.metrics, fh, indent=2, allow_nan=False)
            fh.write("\n")
        written += ["estimate.csv", "estimate.mcap", "metrics.json"]
        if figures:
            from cdpr_cli.report.figures import write_estimate_figures

            figdir = tmp / "figures"
            figdir.mkdir()
            paths = write_estimate_figures(run.table, figdir, label=run.label, band=run.band, gaps=gap_spans(run))
            written += [f"figures/{Path(p).name}" for p in paths]
    return [outdir / w for w in written]
