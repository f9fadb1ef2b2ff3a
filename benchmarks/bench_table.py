"""estimate's per-sample table: pyarrow's CSV writer, the numba ``%.17g`` formatter cdpr removed, and Parquet,
side by side, on their own and end to end.

    python benchmarks/bench_table.py [--hours 0.25] [--repeat 2] [--json PATH]

The table is the one of a real run (``cdpr estimate --filter ekf-p --sensors 1,2,3,4`` on the tiled circle of
``long_log.py`` at 1 kHz, ``--hours`` long; 48 float64 columns). Two measurements, the variants alternating,
best of ``--repeat``:

* the writers alone, on the run's parts of 8192 rows (CPU and wall seconds, file size);
* end to end: ``cdpr estimate`` in a process of its own with ``--format csv`` (pyarrow), with the removed
  formatter put in pyarrow's place, and with ``--format parquet``: wall, CPU, peak RSS.

The removed formatter is read from git history (``report/csvfmt.py`` at :data:`REMOVED_AT`); issue 14's
rule: bring it back only if the library path is more than 10 % slower end to end.
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from _bench import measure, publish  # noqa: E402

REMOVED_AT = "0f857d6^"  # the commit before report/csvfmt.py was removed
OPTIONS = ["--filter", "ekf-p", "--sensors", "1,2,3,4"]

_DRIVER = """
import importlib.util, sys
import numpy as np
spec = importlib.util.spec_from_file_location("csvfmt_removed", sys.argv[1])
csvfmt = importlib.util.module_from_spec(spec); spec.loader.exec_module(csvfmt)
from cdpr_cli.report import export

class NumbaCsvWriter(export._ArrowWriter):
    # estimate.csv through the removed formatter ('%.17g', NaN empty), in the table thread as pyarrow's
    def __init__(self, path, names, comments=None, background=False):
        import json
        self.fh = open(path, "wb")
        head = "".join(f"# {k}: {json.dumps(v)}\\n" for k, v in (comments or {}).items()) + ",".join(names) + "\\n"
        self.fh.write(head.encode())
        self.fmt = csvfmt.RowFormatter(1)
        super().__init__(names, None, background)
        self.bg._write = self._rows

    def _rows(self, cols):
        block = np.column_stack([np.asarray(cols[k], dtype=float) for k in self.names])
        parts = self.fmt.rows(block)
        if parts is None:
            raise RuntimeError("the removed formatter declined a block (its pandas fallback is not wired here)")
        for text in parts:
            self.fh.write(text)

    def _close(self):
        if not self.fh.closed:
            self.fh.close()

export.TABLE_WRITERS["csv"] = NumbaCsvWriter
from cdpr_cli.cli import main
sys.argv = ["cdpr", *sys.argv[2:]]
main()
"""


def removed_formatter(tmp: Path) -> Path:
    """``report/csvfmt.py`` as it was before its removal, written to ``tmp`` (from this checkout's git history)."""
    src = subprocess.run(["git", "show", f"{REMOVED_AT}:cdpr_cli/report/csvfmt.py"], cwd=HERE, check=True,
                         stdout=subprocess.PIPE).stdout
    path = tmp / "csvfmt_removed.py"
    path.write_bytes(src)
    return path


def _load(path: Path):  # noqa: ANN202 - a module
    spec = importlib.util.spec_from_file_location("csvfmt_removed", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _rows(log: Path) -> list[dict[str, np.ndarray]]:
    from cdpr_cli.jobs import estimate as est
    from cdpr_cli.jobs import measure as meas_mod
    from cdpr_cli.jobs import prepare, stream

    prep = prepare.prepare(est.EstimateConfig(log=str(log), filter="ekf-p", sensors=(1, 2, 3, 4)))
    meas = meas_mod.Measure(prep)
    return [meas.add(s, p) for s, p in stream.parts(prep, est.STREAM_CHUNK)]


def writers_alone(rows: list[dict[str, np.ndarray]], fmt_path: Path, tmp: Path, repeat: int) -> dict:
    from cdpr_cli.report import export

    csvfmt = _load(fmt_path)
    names = list(rows[0])

    def arrow(kind: str) -> Path:
        path = tmp / f"alone.{kind}"
        w = export.TABLE_WRITERS[kind](path, names)
        for cols in rows:
            w.add(cols)
        w.close()
        return path

    def numba() -> Path:
        path = tmp / "alone-numba.csv"
        fmt = csvfmt.RowFormatter(1)
        with open(path, "wb") as fh:
            fh.write((",".join(names) + "\n").encode())
            for cols in rows:
                parts = fmt.rows(np.column_stack([np.asarray(cols[k], dtype=float) for k in names]))
                if parts is None:
                    raise RuntimeError("the removed formatter declined a block")
                for text in parts:
                    fh.write(text)
        return path

    variants = {"csv (pyarrow)": lambda: arrow("csv"), "csv (removed numba %.17g)": numba,
                "parquet (pyarrow)": lambda: arrow("parquet")}
    numba()  # compile (numba's cache) outside the timing
    out: dict = {}
    for _ in range(repeat):
        for name, fn in variants.items():
            t, c = time.perf_counter(), time.process_time()
            path = fn()
            r = {"wall_s": time.perf_counter() - t, "cpu_s": time.process_time() - c, "mb": path.stat().st_size / 1e6}
            b = out.setdefault(name, r)
            out[name] = {k: min(b[k], r[k]) for k in r}
            path.unlink()
    n = sum(len(c["t"]) for c in rows) * len(names)
    for r in out.values():
        r["cpu_ns_per_value"] = r["cpu_s"] / n * 1e9
    return out


def end_to_end(log: Path, fmt_path: Path, tmp: Path, repeat: int) -> dict:
    variants = {"csv (pyarrow)": ([sys.executable, "-m", "cdpr_cli"], "csv"),
                "csv (removed numba %.17g)": ([sys.executable, "-c", _DRIVER, str(fmt_path)], "csv"),
                "parquet (pyarrow)": ([sys.executable, "-m", "cdpr_cli"], "parquet")}
    out: dict = {}
    for _ in range(repeat):
        for name, (prog, fmt) in variants.items():
            outdir = tmp / "out"
            r = measure([*prog, "estimate", str(log), *OPTIONS, "--format", fmt, "-o", str(outdir), "-q",
                         "--no-figures"])
            r["table_mb"] = (outdir / f"estimate.{fmt}").stat().st_size / 1e6
            subprocess.run(["rm", "-rf", str(outdir)], check=True)
            b = out.setdefault(name, r)
            out[name] = {k: min(b[k], r[k]) for k in r}
    return out


def run(hours: float = 0.25, repeat: int = 2) -> dict:
    from long_log import make

    res: dict = {"hours": hours, "load": os.getloadavg()[0]}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        log = make(hours, tmp / "log.mcap", "batched", 1000.0)
        fmt_path = removed_formatter(tmp)
        rows = _rows(log)
        res["rows"] = sum(len(c["t"]) for c in rows)
        res["columns"] = len(rows[0])
        res["alone"] = writers_alone(rows, fmt_path, tmp, repeat)
        del rows
        res["end_to_end"] = end_to_end(log, fmt_path, tmp, repeat)
    res["load_end"] = os.getloadavg()[0]
    return res


def report(res: dict) -> str:
    lines = [f"estimate's table, {res['rows'] / 1e6:.2f} M rows x {res['columns']} columns "
             f"(load {res['load']:.1f}-{res['load_end']:.1f}):",
             f"  writers alone: {'':22}{'wall':>8}{'CPU':>9}{'ns/value':>10}{'size':>9}"]
    for name, r in res["alone"].items():
        lines.append(f"    {name:35}{r['wall_s']:6.2f} s{r['cpu_s']:7.2f} s{r['cpu_ns_per_value']:10.0f}"
                     f"{r['mb']:6.0f} MB")
    lines.append(f"  end to end (cdpr estimate, own process): {'wall':>4}{'CPU':>9}{'peak RSS':>11}")
    base = res["end_to_end"]["csv (pyarrow)"]["wall_s"]
    for name, r in res["end_to_end"].items():
        lines.append(f"    {name:35}{r['wall_s']:6.1f} s{r['cpu_s']:7.1f} s{r['peak_rss_mb']:8.0f} MB"
                     f"   wall {r['wall_s'] / base:.2f}x pyarrow csv")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--hours", type=float, default=0.25, help="the log's hours at 1 kHz")
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--json", metavar="PATH")
    args = ap.parse_args(argv)
    res = run(args.hours, args.repeat)
    publish(res, report(res), args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
