"""`cdpr sweep SPEC.toml -o DIR`: one estimate per cell of a grid of logs × options, one row per cell.

The spec (TOML) names the logs (paths or globs, relative to the spec), options every cell shares
(top-level keys) and the swept ones (``[grid]``, each a list of values); any `cdpr estimate` option is
allowed in either place. Every combination is a cell, run with :func:`cdpr_cli.jobs.estimate.run_metrics`
(the numbers of `cdpr estimate` on that cell, without its files) on an :class:`~cdpr_cli.jobs.engine.Engine`; a
cell on a rigid-platform robot file runs the rigid filter (:func:`cdpr_cli.jobs.estimate_rigid.run_metrics`), with
its default filter when the spec sets none, and an option it does not take is refused before any cell runs
(:func:`_rigid_config`).

Each cell has a content hash — the bytes of its inputs (log, robot, tuning, band files), its options
and the cdpr version — and its outcome is appended to ``DIR/cells.jsonl`` as it arrives, on the
client, so an interrupted sweep keeps every finished cell and a rerun skips them (``--retry-failed``
reruns the failures). ``DIR/results.parquet`` and ``DIR/results.csv`` — the grid's cells in grid order,
options then metrics — and ``DIR/sweep.json`` are rewritten atomically from the journal at the end
(and on Ctrl-C).

Before anything is written: a grid of more than ``max_cells`` cells is refused from its axes' lengths
(:func:`check_size`, before a cell is listed), and so is an output directory that is an input or that the
logs' globs would list (:func:`check_outdir`). A sweep refused later (its scheduler) or stopped before its
first cell leaves no trace in a directory it made.
"""

from __future__ import annotations

import contextlib
import fnmatch
import glob
import hashlib
import itertools
import json
import math
import os
import shutil
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

from cdpr_cli import __version__
from cdpr_cli.atomic import atomic_file, check_output, make_parents, remove_empty
from cdpr_cli.config import TUNINGS_DIR, read_toml
from cdpr_cli.errors import CdprError, ConfigError, InputError, warn
from cdpr_cli.ingest.options import ReadOptions, parse_columns
from cdpr_cli.interrupts import critical, phase
from cdpr_cli.jobs.engine import LOCAL, Engine, Outcome, ledger_dir, run_tasks
from cdpr_cli.jobs.estimate import EstimateConfig, build_kernels_once, is_rigid_file, run_metrics
from cdpr_cli.options import ESTIMATE, Option
from cdpr_cli.report.sweep import JOURNAL, META, META_FORMAT, RESULTS_CSV, RESULTS_PARQUET
from cdpr_cli.schemas_util import validate

STATUSES = ("ok", "failed")


# ------------------------------------------------------------------------------------------ options

@dataclass(frozen=True)
class Value:
    """One value of an option: as the table shows it, as EstimateConfig takes it, as the hash sees it."""

    shown: Any
    config: Any
    hashed: Any


def _where(key: str, swept: bool, k: int | None) -> str:
    return f"grid.{key}[{k + 1}]" if swept and k is not None else key


def _float(v: Any, where: str, spec: Path) -> Value:
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(float(v)):
        raise ConfigError(f"expected a finite number, got {v!r}", path=spec, where=where)
    return Value(float(v), float(v), float(v))


def _bool(v: Any, where: str, spec: Path) -> Value:
    if not isinstance(v, bool):
        raise ConfigError(f"expected true or false, got {v!r}", path=spec, where=where)
    return Value(v, v, v)


def _choice(choices: Sequence[str]) -> Callable[[Any, str, Path], Value]:
    def conv(v: Any, where: str, spec: Path) -> Value:
        if v not in choices:
            raise ConfigError(f"expected one of {', '.join(choices)}, got {v!r}", path=spec, where=where)
        return Value(v, v, v)
    return conv


def _text(v: Any, where: str, spec: Path) -> Value:
    if not isinstance(v, str) or not v:
        raise ConfigError(f"expected a non-empty string, got {v!r}", path=spec, where=where)
    return Value(v, v, v)


def _sensors(v: Any, where: str, spec: Path) -> Value:
    if v == "all":
        return Value("all", None, None)
    items = v.split(",") if isinstance(v, str) else v
    try:
        if isinstance(items, bool) or not isinstance(items, list) or not items:
            raise ValueError
        out = tuple(int(x) if not isinstance(x, bool) and float(x) == int(x) else None for x in items)
        if None in out:
            raise ValueError
    except (TypeError, ValueError):
        raise ConfigError(f"expected motor numbers like [1, 2, 3] or \"1,3\" (or \"all\"), got {v!r}", path=spec,
                          where=where) from None
    return Value(",".join(map(str, out)), out, list(out))


def _xyz(v: Any, where: str, spec: Path) -> Value:
    if not isinstance(v, list) or len(v) != 3:
        raise ConfigError(f"expected [x, y, z] in metres, got {v!r}", path=spec, where=where)
    out = tuple(_float(x, where, spec).config for x in v)
    return Value(",".join(f"{x:g}" for x in out), out, list(out))


def file_digest(path: str | Path, _cache: dict = {}) -> str:  # noqa: B006 - one digest per file and run
    """SHA-256 of a file's bytes (cached by path, size and mtime: a log shared by many cells is read once)."""
    p = Path(path)
    st = p.stat()
    key = (str(p.resolve()), st.st_size, st.st_mtime_ns)
    if key not in _cache:
        h = hashlib.sha256()
        with open(p, "rb") as fh:
            while chunk := fh.read(1 << 22):
                h.update(chunk)
        _cache[key] = h.hexdigest()
    return _cache[key]


def _input_file(v: Any, where: str, spec: Path, what: str) -> tuple[str, str]:
    if not isinstance(v, str) or not v:
        raise ConfigError(f"expected a file name, got {v!r}", path=spec, where=where)
    p = Path(os.path.abspath(spec.parent / v))  # an absolute v stays itself
    if not p.is_file():
        raise ConfigError(f"no such {what} file: {p}", path=spec, where=where)
    try:
        return str(p), file_digest(p)
    except OSError as exc:
        raise ConfigError(f"cannot read {p}: {exc.strerror or exc}", path=spec, where=where) from None


def _path_option(what: str) -> Callable[[Any, str, Path], Value]:
    def conv(v: Any, where: str, spec: Path) -> Value:
        p, digest = _input_file(v, where, spec, what)
        return Value(v, p, {"sha256": digest})
    return conv


_TOML_TABLES = ("tuning", "Q", "R", "P0", "penalty", "baumgarte")


def _tuning_toml(doc: Mapping[str, Any]) -> str:
    """An inline tuning (a schema-valid table of numbers and a name) as a TOML file."""
    out = []
    for table in _TOML_TABLES:
        if table in doc:
            out.append(f"[{table}]")
            out += [f"{k} = {json.dumps(v) if isinstance(v, str) else repr(float(v))}" for k, v in doc[table].items()]
            out.append("")
    return "\n".join(out)


def _tuning(v: Any, where: str, spec: Path, inline_dir: Path | None) -> Value:
    if isinstance(v, dict):  # inline values: written next to the results, so the workers read a file
        try:
            validate(v, "tuning", path=spec)
        except ConfigError as err:
            raise ConfigError(err.what, path=spec, where=f"{where}.{err.where}" if err.where else where,
                              hint=err.hint) from None
        name = str(v.get("tuning", {}).get("name", "")) or None
        text = _tuning_toml(v)
        digest = hashlib.sha256(text.encode()).hexdigest()
        shown = name or f"inline-{digest[:8]}"
        if inline_dir is None:
            return Value(shown, None, {"inline": digest})
        p = inline_dir / f"{shown}-{digest[:8]}.toml"
        if not p.is_file():
            inline_dir.mkdir(parents=True, exist_ok=True)
            with atomic_file(p, "w") as fh:
                fh.write(text)
        return Value(shown, str(p), {"inline": digest})
    if isinstance(v, str) and (TUNINGS_DIR / f"{v}.toml").is_file() and not Path(v).suffix:
        return Value(v, v, {"preset": v, "sha256": file_digest(TUNINGS_DIR / f"{v}.toml")})
    p, digest = _input_file(v, where, spec, "tuning")
    return Value(v, p, {"sha256": digest})


def _counts(v: Any, where: str, spec: Path) -> Value:
    items = v if isinstance(v, list) else [v]
    out = tuple(_float(x, where, spec).config for x in items)
    return Value(",".join(f"{x:g}" for x in out), out, list(out))


def _names(v: Any, where: str, spec: Path) -> Value:
    items = v.split(",") if isinstance(v, str) else v
    if not isinstance(items, list) or not items or not all(isinstance(x, str) and x.strip() for x in items):
        raise ConfigError(f"expected names like [\"j1\", \"j2\"] or \"j1,j2\", got {v!r}", path=spec, where=where)
    out = tuple(x.strip() for x in items)
    return Value(",".join(out), out, list(out))


def _columns(v: Any, where: str, spec: Path) -> Value:
    if isinstance(v, dict):
        out = tuple((str(k), str(c)) for k, c in v.items())
    elif isinstance(v, str):
        try:
            out = parse_columns(v)
        except ConfigError as err:
            raise ConfigError(err.what, path=spec, where=where, hint=err.hint) from None
    else:
        raise ConfigError(f"expected \"t=COL,theta_1=COL,...\" or a table, got {v!r}", path=spec, where=where)
    return Value(",".join(f"{k}={c}" for k, c in out), out, [list(p) for p in out])


_CONVERTERS: dict[str, Callable[[Any, str, Path], Value]] = {
    "float": _float, "flag": _bool, "text": _text, "motors": _sensors, "xyz": _xyz, "names": _names,
    "columns": _columns, "counts": _counts,
}


def _bounded(opt: Option) -> Callable[[Any, str, Path], Value]:
    """A number within the option's bounds, as the command line takes it (refused at the spec, not per cell)."""
    def conv(v: Any, where: str, spec: Path) -> Value:
        out = _float(v, where, spec)
        if problem := opt.out_of_range(out.config):
            raise ConfigError(problem, path=spec, where=where)
        return out
    return conv


def _converter(opt: Option) -> Callable[[Any, str, Path], Value] | None:
    """A spec value's converter for a declared option (None for the tuning: see _tuning)."""
    if opt.kind == "tuning":
        return None
    if opt.kind == "float" and (opt.minimum is not None or opt.maximum is not None):
        return _bounded(opt)
    if opt.kind == "file":
        return _path_option(opt.key)
    if opt.choices is not None:
        return _choice(opt.choices())
    return _CONVERTERS[opt.kind]


#: spec key -> (EstimateConfig field, or "read." + ReadOptions field; converter), from the declared options
OPTIONS: dict[str, tuple[str, Callable | None]] = {
    o.key: (o.target, _converter(o)) for o in ESTIMATE if o.target is not None and o.sweep
}
_ALIASES = {"fk_cutoff_hz": "fk_cutoff", "friction": "friction_comp"}
#: EstimateConfig fields a spec cannot set: the log is the grid's; a cell writes no files (export_tum); a
#: measured reference (--reference) is not yet a sweep option
_NOT_OPTIONS = ("log", "read_options", "reference", "export_tum", "t0_ns")  # t0_ns: estimate.mcap only


def _generic(default: Any) -> Callable:
    """An EstimateConfig field this module does not know yet (added by a later cdpr): typed by its default."""
    def conv(v: Any, where: str, spec: Path) -> Value:
        if isinstance(default, bool):
            return _bool(v, where, spec)
        if isinstance(default, int | float):
            return _float(v, where, spec)
        if isinstance(v, str | int | float | bool):
            return Value(v, v, v)
        raise ConfigError(f"expected a single value, got {v!r}", path=spec, where=where)
    return conv


def option_names() -> list[str]:
    """Every key a spec may set (besides ``logs``): the estimate options."""
    known = set(OPTIONS)
    mapped = {f for f, _ in OPTIONS.values()}
    extra = [f.name for f in fields(EstimateConfig) if f.name not in mapped and f.name not in _NOT_OPTIONS]
    return sorted(known | set(extra))


def _option(key: str) -> tuple[str, Callable | None]:
    norm = _ALIASES.get(key.replace("-", "_"), key.replace("-", "_"))
    if norm in OPTIONS:
        return OPTIONS[norm][0], OPTIONS[norm][1]
    for f in fields(EstimateConfig):
        if f.name == norm and f.name not in _NOT_OPTIONS:
            return f.name, _generic(f.default)
    return "", None


# --------------------------------------------------------------------------------------------- spec

@dataclass(frozen=True)
class Axis:
    key: str  # as the spec spells it; also the results column
    target: str  # EstimateConfig field or read.<field>
    values: tuple[Value, ...]


@dataclass(frozen=True)
class Spec:
    path: Path
    logs: tuple[str, ...]  # resolved paths
    log_shown: tuple[str, ...]  # as the table shows them (relative to the spec when under it)
    fixed: tuple[Axis, ...]  # one value each
    grid: tuple[Axis, ...]
    patterns: tuple[str, ...] = ()  # the spec's logs entries as absolute paths or globs

    @property
    def swept(self) -> list[str]:
        return ["log", *(a.key for a in self.grid)] if len(self.logs) > 1 else [a.key for a in self.grid]

    @property
    def n_cells(self) -> int:
        return len(self.logs) * math.prod(len(a.values) for a in self.grid)


def _expand_logs(value: Any, spec: Path) -> tuple[list[str], list[str], list[str]]:
    """The logs' absolute paths (a worker's working directory is not the client's), how the table shows
    them (relative to the spec when the spec gave them so, else absolute) and the absolute patterns.

    A log that is neither a file nor a directory (a device, a FIFO) is refused here, naming it: it has no
    content to hash, and reading it would not end."""
    if isinstance(value, str):
        value = [value]
    if not isinstance(value, list) or not value:
        raise ConfigError("expected a non-empty list of log files or globs", path=spec, where="logs")
    base = Path(os.path.abspath(spec.parent))
    out: list[tuple[str, str]] = []
    patterns: list[str] = []
    for k, pattern in enumerate(value):
        where = f"logs[{k + 1}]"
        if not isinstance(pattern, str) or not pattern:
            raise ConfigError(f"expected a file name or glob, got {pattern!r}", path=spec, where=where)
        full = str(base / pattern)  # an absolute pattern stays itself
        patterns.append(full)
        if glob.has_magic(pattern) and not os.path.exists(full):
            hits = sorted(glob.glob(full, recursive=True))
            if not hits:
                raise ConfigError(f"no file matches {pattern!r}", path=spec, where=where)
        elif not os.path.exists(full):
            raise ConfigError(f"no such log: {full}", path=spec, where=where)
        else:
            hits = [full]
        for h in hits:
            if not (os.path.isfile(h) or os.path.isdir(h)):
                raise ConfigError(f"{h} is not a regular file or a directory (a device, a FIFO or a socket)",
                                  path=spec, where=where, hint="a log is a file, or a rosbag2 directory")
        out += [(h, h if Path(pattern).is_absolute() else os.path.relpath(h, base)) for h in hits]
    seen: set[str] = set()
    uniq: list[tuple[str, str]] = []
    for p, shown in out:
        key = os.path.realpath(p)
        if key not in seen:  # two globs matching one file: estimated once
            seen.add(key)
            uniq.append((p, shown))
    return [p for p, _ in uniq], [s for _, s in uniq], patterns


def _axis(key: str, raw: Any, spec: Path, swept: bool, inline_dir: Path | None) -> Axis:
    target, conv = _option(key)
    where = f"grid.{key}" if swept else key
    if not target:
        raise ConfigError(f"unknown option {key!r}", path=spec, where=where,
                          hint="an estimate option: " + ", ".join(option_names()))
    items = raw if swept else [raw]
    if swept and (not isinstance(raw, list) or not raw):
        raise ConfigError("expected a non-empty list of values" + (" (the grid is empty)" if raw == [] else ""),
                          path=spec, where=where)
    vals = []
    for k, v in enumerate(items):
        w = _where(key, swept, k)
        vals.append(_tuning(v, w, spec, inline_dir) if target == "tuning" else conv(v, w, spec))
    shown = [json.dumps(v.hashed, sort_keys=True) for v in vals]
    dup = next((i for i, s in enumerate(shown) if shown.index(s) != i), None)
    if dup is not None:
        raise ConfigError("value is listed twice", path=spec, where=_where(key, swept, dup))
    return Axis(key, target, tuple(vals))


def load_spec(path: str | Path, inline_dir: Path | None = None) -> Spec:
    """Read and check a sweep spec; every mistake is a ConfigError naming the spec and the key.

    ``inline_dir``: where inline tunings are written as files (the sweep's output directory).
    """
    p = Path(path)
    doc = read_toml(p)
    if "logs" not in doc:
        raise ConfigError("'logs' is missing (the log files or globs to estimate)", path=p, where="logs")
    grid = doc.get("grid", {})
    if not isinstance(grid, dict):
        raise ConfigError("expected a table of option = [values]", path=p, where="grid")
    logs, shown, patterns = _expand_logs(doc["logs"], p)
    fixed = [_axis(k, v, p, False, inline_dir) for k, v in doc.items() if k not in ("logs", "grid")]
    axes = [_axis(k, v, p, True, inline_dir) for k, v in grid.items()]
    targets = [a.target for a in fixed + axes]
    dup = next((a for a in fixed + axes if targets.count(a.target) > 1), None)
    if dup is not None:
        raise ConfigError("set both as a fixed option and in the grid (or under two names)", path=p,
                          where=dup.key)
    return Spec(p, tuple(logs), tuple(shown), tuple(fixed), tuple(axes), tuple(patterns))


# --------------------------------------------------------------------------------------------- cells

@dataclass(frozen=True)
class Cell:
    """One combination: its options as the table shows them, its EstimateConfig and its content hash."""

    index: int
    options: dict[str, Any]
    config: EstimateConfig
    hash: str


def _config(log: str, chosen: Sequence[tuple[Axis, Value]]) -> EstimateConfig:
    kw: dict[str, Any] = {}
    read: dict[str, Any] = {}
    for axis, val in chosen:
        if axis.target.startswith("read."):
            read[axis.target[5:]] = val.config
        else:
            kw[axis.target] = val.config
    return EstimateConfig(log=log, read_options=ReadOptions(**read), **kw)


def cells(spec: Spec) -> list[Cell]:
    """Every cell of the grid, logs outermost, then the grid's options in the spec's order."""
    out = []
    digests = {}
    for log in spec.logs:
        try:
            digests[log] = {"sha256": file_digest(log)} if os.path.isfile(log) else {"dir": _dir_digest(log)}
        except OSError as exc:
            raise InputError(f"cannot read: {exc.strerror or exc}", path=log) from None
    rigid: dict[str | None, bool] = {}  # per robot file: a rigid platform's, read once
    combos = itertools.product(spec.logs, *(a.values for a in spec.grid))
    shown_log = dict(zip(spec.logs, spec.log_shown, strict=True))
    for k, (log, *vals) in enumerate(combos):
        if k == 1:
            phase("listing")  # (a test hook: cdpr_cli.interrupts)
        chosen = [(a, a.values[0]) for a in spec.fixed] + list(zip(spec.grid, vals, strict=True))
        try:
            cfg = _config(log, chosen)
        except ConfigError as err:  # ReadOptions' own checks name the command-line flag: name the spec's key
            key = (err.where or "").lstrip("-").replace("-", "_")
            raise ConfigError(err.what, path=spec.path, where=next((a.key for a, _ in chosen if a.key == key), key),
                              hint=err.hint) from None
        if cfg.robot not in rigid:
            rigid[cfg.robot] = is_rigid_file(cfg.robot)
        if rigid[cfg.robot]:
            cfg = _rigid_config(spec, cfg, chosen)
        hashed = {"cdpr": __version__, "log": digests[log],
                  "options": {a.target: v.hashed for a, v in sorted(chosen, key=lambda av: av[0].target)}}
        h = hashlib.sha256(json.dumps(hashed, sort_keys=True).encode()).hexdigest()
        options = {"log": shown_log[log], **{a.key: v.shown for a, v in chosen}}
        out.append(Cell(k, options, cfg, h))
    return out


#: command-line flag -> EstimateConfig field, to name the spec's key of an option a run refuses by its flag
_FLAG_TARGETS = {flag: o.target for o in ESTIMATE if o.target is not None for flag in o.flags}


def _rigid_config(spec: Spec, cfg: EstimateConfig, chosen: Sequence[tuple[Axis, Value]]) -> EstimateConfig:
    """A cell on a rigid-platform robot file: without a filter in the spec, the rigid default (as `cdpr estimate`
    takes it); an option the rigid filter does not take (a point-mass one, a compiled engine) refused here, before
    any cell runs, in the rigid estimate's words and naming the spec's key."""
    from cdpr_cli.jobs import estimate_rigid

    if not any(a.target == "filter" for a, _ in chosen):
        cfg = replace(cfg, filter=estimate_rigid.DEFAULT_FILTER)
    try:
        estimate_rigid.refuse_unsupported(cfg)
    except ConfigError as err:
        target = _FLAG_TARGETS.get(err.where or "")
        hit = next(((a, v) for a, v in chosen if a.target == target), None)
        where = "robot" if hit is None else _where(hit[0].key, hit[0] in spec.grid, hit[0].values.index(hit[1]))
        raise ConfigError(f"{err.what} (robot {Path(cfg.robot).name})", path=spec.path, where=where,
                          hint=err.hint) from None
    return cfg


def _dir_digest(path: str) -> str:
    """A rosbag2 directory's content: the names and bytes of its own regular files (a bag's files are all
    there; a directory given by mistake, e.g. ``/``, is not walked down)."""
    h = hashlib.sha256()
    for p in sorted(Path(path).iterdir()):
        if p.is_file():
            h.update(p.name.encode() + b"\0" + file_digest(p).encode())
    return h.hexdigest()


# ------------------------------------------------------------------------------------------- worker

#: (metrics block, column prefix) of the error blocks a results row spreads out: the point mass's and a rigid
#: platform's (its orientation per tangent axis, ``phi`` on a planar one, and its angular velocity)
ERROR_BLOCKS = (("position_error", "pos"), ("velocity_error", "vel"), ("orientation_error", "ori"),
                ("angular_velocity_error", "angvel"))
#: the timing columns: the point-mass filter's per-step medians and max, the rigid filter's mean CPU time a step
TIMINGS = ("predict_median_s", "correct_median_s", "step_median_s", "step_max_s", "step_mean_s")


def _error_columns(row: dict[str, Any], b: Mapping[str, Any], name: str, planar: bool) -> None:
    """``{name}_{rms,max}_{axis}`` of one error block and ``{name}_rms``, the RMS of the error's norm (√(Σ RMS²));
    an orientation block's own rotation-angle RMS and max (``angle_rms``, ``angle_max``) as ``ori_rms``, ``ori_max``.
    A planar platform's z (None in its metrics) has no column."""
    axes = [a for a in b["rms"] if not (planar and a == "z")]
    for stat in ("rms", "max"):
        for a in axes:
            row[f"{name}_{stat}_{a}"] = b[stat][a]
    if "angle_rms" in b:
        row[f"{name}_rms"], row[f"{name}_max"] = b["angle_rms"], b["angle_max"]
        return
    rms = [b["rms"][a] for a in axes]
    row[f"{name}_rms"] = math.sqrt(sum(v * v for v in rms)) if None not in rms else None


def flatten(metrics: Mapping[str, Any]) -> dict[str, Any]:
    """The table's metric columns of one metrics document: RMS/max per axis of each error block
    (:data:`ERROR_BLOCKS`; the all-cable FK's as ``fk_...``, the RTS smoother's as ``smoothed_...``), the RMS of the
    error's norm, NIS/NEES when present (a block's mean NEES as ``nees_<block>``, its dof ``nees_<block>_dof``),
    constraint, timing."""
    row: dict[str, Any] = {}
    planar = metrics.get("platform") == "planar"
    for doc, prefix in ((metrics, ""), (metrics, "fk_"), (metrics.get("smoothed") or {}, "smoothed_")):
        for block, name in ERROR_BLOCKS:
            if b := doc.get(block if prefix == "smoothed_" else prefix + block):
                _error_columns(row, b, prefix + name, planar)
    for key, v in metrics.items():  # nis_mean, nis_dof, and whatever NEES a cdpr writes
        if key.startswith(("nis", "nees")):
            if isinstance(v, int | float) and not isinstance(v, bool):
                row[key] = float(v)
            elif isinstance(v, dict):
                row.update({f"{key}_{k}": float(x) for k, x in v.items() if isinstance(x, int | float)})
    for block, c in (metrics.get("consistency") or {}).items():
        if isinstance(c.get("nees"), dict):
            row[f"nees_{block}"], row[f"nees_{block}_dof"] = c["nees"].get("mean"), c["nees"].get("dof")
    cv = metrics.get("constraint_violation") or {}
    row["constraint_max"] = cv.get("max")
    tm = metrics.get("timing") or {}
    row.update({k: tm[k] for k in TIMINGS if k in tm})  # the point mass's medians, the rigid filter's mean step
    row["n_samples"] = metrics.get("n_samples")
    row["reference"] = metrics.get("reference")
    return row


def run_cell(cfg: EstimateConfig) -> dict[str, Any]:
    """One cell on a worker: its metric columns, or its error line; the warnings it raised; its wall time."""
    import warnings

    t0 = time.perf_counter()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            row = {"status": "ok", "error": "", **flatten(run_metrics(cfg))}
        except CdprError as err:
            row = {"status": "failed", "error": err.message}
    row["warnings"] = " | ".join(dict.fromkeys(str(w.message) for w in caught))
    row["wall_s"] = time.perf_counter() - t0
    return row


# ------------------------------------------------------------------------------------------- journal

def read_journal(outdir: Path) -> dict[str, dict]:
    """The outcome of every cell ever finished into ``outdir`` (the last one per hash); a line cut short by
    a crash of the client is ignored."""
    path = outdir / JOURNAL
    out: dict[str, dict] = {}
    if not path.exists():
        return out
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"cannot read the sweep journal ({exc})", path=path) from None
    lines = text.splitlines()
    for n, line in enumerate(lines, start=1):
        try:
            rec = json.loads(line)
            if not isinstance(rec, dict) or not isinstance(rec.get("hash"), str) or rec.get("status") not in STATUSES:
                raise ValueError
        except ValueError:
            if n == len(lines) and not text.endswith("\n"):
                continue  # the client died writing it: that cell runs again
            raise InputError("not a sweep journal line", path=path, where=f"line {n}",
                             hint="a cells.jsonl of `cdpr sweep`; delete the line to rerun its cell") from None
        out[rec["hash"]] = rec
    return out


class Journal:
    """Append-only, one JSON line per finished cell, flushed and synced: what survives a crash or a Ctrl-C.
    Opened at the first finished cell: a sweep refused or stopped before any leaves no empty journal."""

    def __init__(self, outdir: Path) -> None:
        self.path = outdir / JOURNAL
        self.fh = None
        self.added = 0

    def _open(self) -> None:
        if self.path.exists() and self.path.stat().st_size:
            with open(self.path, "rb") as fh:
                fh.seek(-1, os.SEEK_END)
                cut = fh.read(1) != b"\n"
            if cut:
                with open(self.path, "ab") as fh:  # a line cut short: end it, so the next one is whole
                    fh.write(b"\n")
        self.fh = open(self.path, "a", encoding="utf-8")  # noqa: SIM115 - closed by close()

    def add(self, rec: Mapping[str, Any]) -> None:
        line = json.dumps(rec, allow_nan=False, default=_json_default) + "\n"
        with critical():  # a line is written whole (a signal waits for it)
            if self.fh is None:
                self._open()
            self.fh.write(line)
            self.fh.flush()
            self.added += 1
        with contextlib.suppress(OSError):
            os.fsync(self.fh.fileno())

    def close(self) -> None:
        if self.fh is not None:
            self.fh.close()


def _json_default(o: Any) -> Any:
    raise TypeError(f"not JSON: {type(o).__name__}")


def _clean(v: Any) -> Any:
    return None if isinstance(v, float) and not math.isfinite(v) else v


# --------------------------------------------------------------------------------------------- sweep

MAX_CELLS = 10_000  # --max-cells: a grid larger is refused before its cells are listed
MOST_CELLS = 1_000_000  # --max-cells at most: a cell's bookkeeping is ~1 kB, a million of them ~1 GB


@dataclass(frozen=True)
class SweepConfig:
    spec: str
    outdir: str
    engine: Engine = Engine()
    retry_failed: bool = False
    max_cells: int = MAX_CELLS


@dataclass(frozen=True)
class SweepResult:
    spec: Spec
    n_cells: int
    ran: int
    skipped: int
    failed: int
    files: tuple[Path, ...]
    rows: list[dict] = field(default_factory=list)


def check_size(spec: Spec, max_cells: int) -> None:
    """Refuse a grid of more than ``max_cells`` cells, from its axes' lengths (before a cell is listed)."""
    if spec.n_cells <= max_cells:
        return
    sizes = ([f"{len(spec.logs)} logs"] if len(spec.logs) > 1 else []) + [f"{len(a.values)} {a.key}"
                                                                           for a in spec.grid]
    raise ConfigError(f"the grid has {spec.n_cells:,} cells ({' x '.join(sizes)}), more than --max-cells "
                      f"{max_cells:,}", path=spec.path, where="grid",
                      hint="sweep fewer values, or raise --max-cells if you mean it")


def _matches(pattern: str, path: str) -> bool:
    """``path`` (absolute) is one that glob ``pattern`` (absolute, ``**`` recursive) would list."""
    pat, parts = Path(pattern).parts, Path(path).parts

    def match(i: int, j: int) -> bool:
        if i == len(pat):
            return j == len(parts)
        if pat[i] == "**":
            return any(match(i + 1, k) for k in range(j, len(parts) + 1))
        return j < len(parts) and fnmatch.fnmatchcase(parts[j], pat[i]) and match(i + 1, j + 1)

    return match(0, 0)


def check_outdir(spec: Spec, outdir: Path) -> None:
    """Refuse an output directory that is an input, lies inside one, or that the spec's log globs would list
    (itself or a file the sweep writes there): the next run would estimate the sweep's own outputs."""
    inputs = [*spec.logs, *(v.config for a in (*spec.fixed, *spec.grid) if a.target in ("robot", "band", "tuning")
                            for v in a.values if isinstance(v.config, str) and os.path.exists(v.config))]
    names = (JOURNAL, META, RESULTS_CSV, RESULTS_PARQUET, os.path.join("tunings", "inline.toml"))
    for base in dict.fromkeys((os.path.abspath(outdir), os.path.realpath(outdir))):
        for k, pattern in enumerate(spec.patterns):
            hit = next((w for w in (base, *(os.path.join(base, n) for n in names)) if _matches(pattern, w)), None)
            if hit is not None:
                what = "directory" if hit == base else f"file {hit}"
                raise ConfigError(f"the output {what} would be listed by logs[{k + 1}] ({pattern}): the next run "
                                  "would estimate the sweep's own outputs", path=outdir, where="-o",
                                  hint="write the sweep outside its logs' globs")
    check_output(outdir, inputs, kind="dir")  # last: its write probe is refused in the logs' directory by then


def _prepare_outdir(outdir: Path) -> list[Path]:
    """Make the output directory (and its parents); returns the ones made, deepest first."""
    if outdir.exists() and not outdir.is_dir():
        raise InputError("output path exists and is not a directory", path=outdir)
    return make_parents(outdir)


def _undo(outdir: Path, made: list[Path], journal: Journal) -> None:
    """A sweep refused (an unreachable scheduler) or stopped before its first cell: no trace of it in a
    directory it made (the inline tunings it wrote)."""
    if journal.added or not made or (outdir / JOURNAL).exists():
        return
    shutil.rmtree(outdir / "tunings", ignore_errors=True)
    remove_empty(made)


def run(config: SweepConfig, on_start: Callable[[int, int], None] | None = None,
        on_cell: Callable[[Cell, dict], None] | None = None, on_note: Callable[[str], None] | None = None
        ) -> SweepResult:
    """Run every cell of ``config.spec`` not yet in ``config.outdir``'s journal; write the results table.

    ``on_start(to_run, total)`` once the grid is known, ``on_cell(cell, record)`` as each finishes (the
    progress bar), ``on_note`` of a one-time build of the compiled kernels before the cells. A
    KeyboardInterrupt still writes the table of every finished cell, then propagates.
    """
    outdir = Path(config.outdir)
    spec_path = Path(config.spec)
    spec = load_spec(spec_path)  # everything checked before anything is written
    check_size(spec, config.max_cells)
    check_outdir(spec, outdir)
    done = read_journal(outdir)
    made: list[Path] = []
    journal = Journal(outdir)
    try:
        with critical():  # what is made is known before a signal can stop us, so _undo removes it
            made = _prepare_outdir(outdir)
        spec = load_spec(spec_path, inline_dir=outdir / "tunings")
        grid = cells(spec)
        if len({c.hash for c in grid}) < len(grid):  # the same bytes under two names: one row each, one run
            warn(f"{spec_path}: some logs have identical content; each is estimated once")
        todo = [c for c in grid if c.hash not in done or (config.retry_failed and done[c.hash]["status"] == "failed")]
        todo = list({c.hash: c for c in todo}.values())
        if config.engine.scheduler in (None, LOCAL):
            build_kernels_once([c.config for c in todo], on_note or (lambda text: None))
        if on_start:
            on_start(len(todo), len(grid))
        if todo:  # the table an interrupt writes does not wait for these imports (a second or two on a busy machine)
            import pandas  # noqa: F401
            import pyarrow.parquet  # noqa: F401
        phase("prepared")  # (a test hook: a signal from the listing to the first cell leaves no directory)
    except BaseException:  # a signal up to the first cell (the kernels' build, the imports): nothing left
        _undo(outdir, made, journal)
        raise

    def finished(i: int, outcome: Outcome) -> None:
        cell = todo[i]
        if outcome.ok:
            row = {k: _clean(v) for k, v in outcome.value.items()}
        else:
            row = {"status": "failed", "error": f"{cell.config.log}: {outcome.error}"}
        rec = {"hash": cell.hash, **row, "options": cell.options, "worker": outcome.worker,
               "finished": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "cdpr_version": __version__}
        with critical():  # the journal and the caller's count agree, whenever a signal comes
            journal.add(rec)
            done[cell.hash] = rec
            if on_cell:
                on_cell(cell, rec)
        phase("journal")  # (a test hook: cdpr_cli.interrupts)

    try:
        with ledger_dir(outdir) as ledger:
            run_tasks(run_cell, [(c.config,) for c in todo], config.engine, on_done=finished, ledger=ledger,
                      keys=[c.hash[:16] for c in todo], name="cdpr-cell")
        journal.close()
        rows = _rows(outdir, grid)
        files = write_results(outdir, spec, rows) if rows or journal.added else ()
    except BaseException:  # also on Ctrl-C: the table of every finished cell (when this run added any)
        journal.close()
        _undo(outdir, made, journal)
        if journal.added:
            write_results(outdir, spec, _rows(outdir, grid))
        raise
    ran = len(todo)
    return SweepResult(spec, len(grid), ran, len(grid) - ran, sum(r["status"] != "ok" for r in rows), files,
                       rows=rows)


def _rows(outdir: Path, grid: Sequence[Cell]) -> list[dict]:
    """The table's rows from the journal on disk (a Ctrl-C between a line and its bookkeeping included)."""
    done = read_journal(outdir)
    return [_row(c, done[c.hash]) for c in grid if c.hash in done]


def failed_logs(rows: Sequence[Mapping[str, Any]]) -> dict[str, str]:
    """The logs with a failed cell, each with its first error (in grid order)."""
    out: dict[str, str] = {}
    for r in rows:
        if r.get("status") != "ok":
            out.setdefault(str(r.get("log")), str(r.get("error") or ""))
    return out


def _row(cell: Cell, rec: Mapping[str, Any]) -> dict[str, Any]:
    """A results row: the cell's options as the spec has them now, then its recorded outcome."""
    skip = {"hash", "options"}
    return {"cell": cell.hash[:16], **cell.options, **{k: v for k, v in rec.items() if k not in skip},
            "hash": cell.hash}


def _to_csv(df: Any, fh: Any) -> None:
    """``df.to_csv``; pandas 2.0 under numpy >= 1.24 warns "invalid value encountered in cast" for a float column
    holding NaN (a failed cell's metrics), in its own ``astype(str)``, and writes the same file: the warning is
    pandas', not the user's, and is not shown."""
    import warnings

    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", "invalid value encountered in cast", RuntimeWarning)
        df.to_csv(fh, index=False)


def write_results(outdir: Path, spec: Spec, rows: list[dict]) -> tuple[Path, ...]:
    """``results.csv``, ``results.parquet`` and ``sweep.json``, each atomically."""
    import pandas as pd

    phase("results")  # (a test hook: cdpr_cli.interrupts)

    df = pd.DataFrame(rows)
    written = []
    with atomic_file(outdir / RESULTS_CSV, "w") as fh:
        _to_csv(df, fh)
    written.append(outdir / RESULTS_CSV)
    with atomic_file(outdir / RESULTS_PARQUET, "wb") as fh:
        df.to_parquet(fh, index=False)
    written.append(outdir / RESULTS_PARQUET)
    meta = {"format": META_FORMAT, "cdpr_version": __version__, "spec": str(spec.path),
            "options": [*(["log"]), *(a.key for a in spec.fixed), *(a.key for a in spec.grid)],
            "swept": spec.swept, "cells": spec.n_cells, "finished": len(rows),
            "failed": sum(r.get("status") != "ok" for r in rows)}
    with atomic_file(outdir / META, "w") as fh:
        fh.write(json.dumps(meta, indent=2) + "\n")
    written.append(outdir / META)
    return tuple(written)
