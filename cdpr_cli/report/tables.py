"""Comparison tables of estimate runs (paper Tables 1–3, §4.3 and §4.6) as Markdown, CSV, LaTeX, JSON.

:func:`build_document` turns labelled metrics documents (schemas/metrics.schema.json) into a
:class:`Document`: a header (runs compared, whether they share a log, their warnings) and
:class:`Table` s whose rows are (metric, axis) and whose columns are runs. The renderers
:func:`to_markdown`, :func:`to_csv`, :func:`to_latex` and :func:`to_json` only format it.

Numbers are written in the paper's notation by :func:`eng` (``1.13e-4``), fractions as percentages,
counts as integers; a metric a run does not have is ``—`` (Markdown, LaTeX) or an empty cell (CSV)
or ``null`` (JSON). CSV and JSON keep full precision.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

from cdpr_cli.report.verdict import HONEST

AXES = ("x", "y", "z")
MISSING = "—"
Kind = Literal["value", "fraction", "count", "plain"]


def eng(x: float | None, missing: str = MISSING) -> str:
    """The paper's number notation: 3 significant digits, ``<mantissa>e<exponent>``.

    Precisely: for finite x ≠ 0, round |x| to 3 significant digits, m · 10^e with 1 ≤ m < 10 (after
    rounding, so 9.996e-4 gives ``1.00e-3``); write ``[-]m.mm`` then ``e`` and the integer e without
    plus sign or leading zeros: 1.13e-4 → ``1.13e-4``, 0.064 → ``6.40e-2``, 1234 → ``1.23e3``,
    2.5 → ``2.50e0``. Trailing zeros are kept (they state the precision). 0 → ``0``, ±inf → ``inf`` /
    ``-inf``, None and NaN → ``missing``.
    """
    if x is None:
        return missing
    x = float(x)
    if math.isnan(x):
        return missing
    if math.isinf(x):
        return "inf" if x > 0 else "-inf"
    if x == 0:
        return "0"
    mant, exp = f"{x:.2e}".split("e")
    return f"{mant}e{int(exp)}"


def comparison(references: Sequence[str | None]) -> str:
    """What the errors of runs are taken against, for a title: ``error against the truth``, ``difference from
    FK1234`` (FK1234 is another estimate, not a truth), or for runs of both kinds ``error against each run's
    reference (truth or FK1234)``; ``references`` are metrics.json's ``reference`` values."""
    kinds = {str(r).lower() for r in references if r is not None}
    if kinds == {"truth"}:
        return "error against the truth"
    if kinds == {"fk1234"}:
        return "difference from FK1234"
    if not kinds:
        return "error against the reference"
    return "error against each run's reference (" + " or ".join(
        "truth" if k == "truth" else "FK1234" if k == "fk1234" else k for k in sorted(kinds, reverse=True)) + ")"


def percent(x: float | None, missing: str = MISSING) -> str:
    """A fraction in [0, 1] as a percentage with one decimal: 0.9968 → ``99.7 %``."""
    if x is None or math.isnan(float(x)):
        return missing
    return f"{100.0 * float(x):.1f} %"


@dataclass(frozen=True)
class Row:
    """One (metric, axis) line: ``key`` is machine-readable, ``metric`` the display text with its unit."""

    key: str
    metric: str
    axis: str
    unit: str
    values: tuple[float | None, ...]
    kind: Kind = "value"

    def cell(self, j: int, missing: str = MISSING) -> str:
        v = self.values[j]
        if self.kind == "fraction":
            return percent(v, missing)
        if v is None:
            return missing
        if self.kind == "count":
            return str(int(v))
        if self.kind == "plain":
            return f"{v:g}"
        return eng(v, missing)


@dataclass(frozen=True)
class Table:
    key: str
    title: str
    columns: tuple[str, ...]
    rows: tuple[Row, ...]


@dataclass(frozen=True)
class RunInfo:
    """What the header says about one run."""

    label: str
    source: str
    filter: str
    sensors: str
    mass_scale: float
    open_loop: bool
    log: str
    reference: str
    n_samples: int
    dt: float
    warnings: tuple[str, ...] = ()
    verdict: str = ""  # the σ verdict's text (metrics.json's verdict), empty for a run without one


@dataclass(frozen=True)
class Document:
    title: str
    comparison: str
    different_logs: bool
    runs: tuple[RunInfo, ...]
    tables: tuple[Table, ...] = field(default_factory=tuple)


# --------------------------------------------------------------------------------------------- building

def _get(doc: Mapping[str, Any], *path: str) -> Any:
    """``doc[path[0]][path[1]]...`` or None when any level is absent or null."""
    cur: Any = doc
    for key in path:
        if not isinstance(cur, Mapping) or cur.get(key) is None:
            return None
        cur = cur[key]
    return cur


def _num(v: Any) -> float | None:
    if v is None:
        return None
    f = float(v)
    return None if math.isnan(f) else f


def _axis_rows(ms: Sequence[Mapping], block: str, stat: str, key: str, name: str, unit: str) -> list[Row]:
    """Three rows (x, y, z) of ``metrics[block][stat][axis]``; none when no run has the block."""
    if all(_get(m, block) is None for m in ms):
        return []
    return [Row(f"{key}_{a}", f"{name} [{unit}]", a, unit, tuple(_num(_get(m, block, stat, a)) for m in ms))
            for a in AXES]


def _band_rows(ms: Sequence[Mapping]) -> list[Row]:
    if all(_get(m, "band") is None for m in ms):
        return []
    ks = {_num(_get(m, "band", "k")) for m in ms if _get(m, "band") is not None}
    kname = f"{next(iter(ks)):g}" if len(ks) == 1 else "k"
    return [Row(f"band_inside_{a}", f"inside FK1234 ±{kname}σ band", a, "",
                tuple(_num(_get(m, "band", "inside_fraction", a)) for m in ms), "fraction") for a in AXES]


def _scalar_row(ms: Sequence[Mapping], key: str, metric: str, unit: str, path: tuple[str, ...],
                kind: Kind = "value") -> Row:
    return Row(key, f"{metric} [{unit}]" if unit else metric, "", unit,
               tuple(_num(_get(m, *path)) for m in ms), kind)


def _smoothed_rows(ms: Sequence[Mapping], block: str, unit: str) -> list[Row]:
    """``--smoother rts`` runs: the smoothed estimate's RMS and max error per axis."""
    if all(_get(m, "smoothed", block) is None for m in ms):
        return []
    return [Row(f"smoothed_{stat}_{a}", f"smoothed {stat.upper() if stat == 'rms' else stat} [{unit}]", a, unit,
                tuple(_num(_get(m, "smoothed", block, stat, a)) for m in ms)) for stat in ("rms", "max") for a in AXES]


def _coverage_rows(ms: Sequence[Mapping], what: str) -> list[Row]:
    """With truth: the fraction of errors inside ±2σ and median σ / RMS per axis, filtered and smoothed."""
    rows: list[Row] = []
    for pre, path, name in (("", ("consistency", what), ""), ("smoothed_", ("smoothed", "consistency", what),
                                                              "smoothed ")):
        if all(_get(m, *path) is None for m in ms):
            continue
        rows += [Row(f"{pre}coverage_{a}", f"{name}inside ±2σ", a, "",
                     tuple(_num(_get(m, *path, "coverage_2sigma", a)) for m in ms), "fraction") for a in AXES]
        rows += [Row(f"{pre}sigma_over_rms_{a}", f"{name}median σ / RMS", a, "",
                     tuple(_num(_get(m, *path, "sigma_over_rms", a)) for m in ms)) for a in AXES]
    return rows


def position_table(labels: Sequence[str], ms: Sequence[Mapping]) -> Table:
    """Paper Table 1 (+ max errors, the FK1234 baseline and the ±kσ band inclusion of §5.2)."""
    rows = [*_axis_rows(ms, "position_error", "rms", "rms", "RMS", "m"),
            *_axis_rows(ms, "position_error", "max", "max", "max", "m"),
            *_axis_rows(ms, "fk_position_error", "rms", "fk_rms", "FK1234 RMS", "m"),
            *_axis_rows(ms, "fk_position_error", "max", "fk_max", "FK1234 max", "m"),
            *_band_rows(ms),
            *_smoothed_rows(ms, "position_error", "m"),
            *_coverage_rows(ms, "position")]
    return Table("position", f"Position {comparison([m.get('reference') for m in ms])}", tuple(labels), tuple(rows))


def velocity_table(labels: Sequence[str], ms: Sequence[Mapping]) -> Table:
    """Paper Table 2 (+ max errors and the FK1234 velocity baseline)."""
    rows = [*_axis_rows(ms, "velocity_error", "rms", "rms", "RMS", "m/s"),
            *_axis_rows(ms, "velocity_error", "max", "max", "max", "m/s"),
            *_axis_rows(ms, "fk_velocity_error", "rms", "fk_rms", "FK1234 RMS", "m/s"),
            *_axis_rows(ms, "fk_velocity_error", "max", "fk_max", "FK1234 max", "m/s"),
            *_smoothed_rows(ms, "velocity_error", "m/s"),
            *_coverage_rows(ms, "velocity")]
    return Table("velocity", f"Velocity {comparison([m.get('reference') for m in ms])}", tuple(labels), tuple(rows))


def timing_table(labels: Sequence[str], ms: Sequence[Mapping]) -> Table:
    """CPU time per filter step (paper §4.6, Fig 8): prediction, correction, total."""
    spec = (("predict_median", "prediction median"), ("correct_median", "correction median"),
            ("step_median", "total median"), ("step_rms", "total RMS"), ("step_max", "total max"))
    rows = [_scalar_row(ms, k, name, "s", ("timing", f"{k}_s")) for k, name in spec]
    return Table("timing", "CPU time per step", tuple(labels), tuple(rows))


def consistency_table(labels: Sequence[str], ms: Sequence[Mapping]) -> Table:
    """Constraint violation ΦᵀΦ of the estimate (§4.3) and the filter's mean NIS."""
    rows = [_scalar_row(ms, "constraint_max", "ΦᵀΦ max", "m⁴", ("constraint_violation", "max")),
            _scalar_row(ms, "constraint_rms", "ΦᵀΦ RMS", "m⁴", ("constraint_violation", "rms")),
            _scalar_row(ms, "nis_mean", "NIS mean", "", ("nis_mean",))]
    if any(_get(m, "nis", "mean_band") is not None for m in ms):
        rows += [Row("nis_band_lo", "NIS mean: χ² 95 % band, low", "", "",
                     tuple(_num((_get(m, "nis", "mean_band") or [None, None])[0]) for m in ms)),
                 Row("nis_band_hi", "NIS mean: χ² 95 % band, high", "", "",
                     tuple(_num((_get(m, "nis", "mean_band") or [None, None])[1]) for m in ms)),
                 _scalar_row(ms, "nis_inside", "NIS samples inside their χ² 95 % band", "",
                             ("nis", "inside_fraction"), "fraction")]
    for what in ("position", "velocity"):
        if any(_get(m, "consistency", what, "nees") is not None for m in ms):
            rows += [_scalar_row(ms, f"nees_{what}", f"NEES {what} mean (3 dof)", "",
                                 ("consistency", what, "nees", "mean")),
                     _scalar_row(ms, f"nees_{what}_inside", f"NEES {what} inside χ²(3) 95 % band", "",
                                 ("consistency", what, "nees", "inside_fraction"), "fraction")]
    if any(_get(m, "verdict") is not None for m in ms):
        name = f"σ verdict: errors' spread / σ (k; honest {1 / HONEST:.2g}–{HONEST:g})"
        rows.append(_scalar_row(ms, "sigma_k", name, "", ("verdict", "k")))
    if any(_get(m, "nis_dof") is not None for m in ms):
        rows.append(_scalar_row(ms, "nis_dof", "NIS dof (mean observed angles)", "", ("nis_dof",)))
    for key, name in (("n_gaps", "gaps in the log"), ("n_masked", "missing angle readings")):
        if any(_get(m, key) is not None for m in ms):
            rows.append(_scalar_row(ms, key, name, "", (key,), "count"))
    return Table("consistency", "Constraint violation and innovation consistency", tuple(labels), tuple(rows))


def motor_table(labels: Sequence[str], ms: Sequence[Mapping]) -> Table | None:
    """RMS motor angle and speed errors per motor against the truth (the state of Fig 13)."""
    n = max((len(_get(m, "motor_error", "theta_rms") or ()) for m in ms), default=0)
    if n == 0:
        return None

    def per_motor(key: str, i: int) -> tuple[float | None, ...]:
        vals = []
        for m in ms:
            arr = _get(m, "motor_error", key) or ()
            vals.append(_num(arr[i]) if i < len(arr) else None)
        return tuple(vals)

    rows = [Row("theta_rms", "θ RMS [rad]", str(i + 1), "rad", per_motor("theta_rms", i)) for i in range(n)]
    rows += [Row("omega_rms", "ω RMS [rad/s]", str(i + 1), "rad/s", per_motor("omega_rms", i)) for i in range(n)]
    return Table("motor", "Motor angle and speed error against the truth (per motor)", tuple(labels), tuple(rows))


def mismatch_table(labels: Sequence[str], ms: Sequence[Mapping]) -> Table | None:
    """Paper Table 3: RMS errors of the model-mismatch runs (mass_scale ≠ 1 or open loop).

    Present when at least one run is perturbed; its columns are the perturbed runs, closed-loop
    first then open-loop (the paper's EKF-x then ΔM-x), each group in the given order.
    """
    def perturbed(m: Mapping) -> bool:
        return float(m.get("mass_scale", 1.0)) != 1.0 or bool(m.get("open_loop", False))

    idx = [i for i, m in enumerate(ms) if perturbed(m)]
    if not idx:
        return None
    idx.sort(key=lambda i: bool(ms[i].get("open_loop", False)))
    sub = [ms[i] for i in idx]
    rows = [Row("mass_scale", "mass scale", "", "", tuple(_num(m.get("mass_scale", 1.0)) for m in sub), "plain"),
            *_axis_rows(sub, "position_error", "rms", "rms", "position RMS", "m"),
            *_axis_rows(sub, "velocity_error", "rms", "velocity_rms", "velocity RMS", "m/s")]
    return Table("mismatch", "RMS errors with model mismatch (mass scale, open loop)",
                 tuple(labels[i] for i in idx), tuple(rows))


EVO_STATS = ("rmse", "mean", "median", "std", "min", "max")


def reference_table(labels: Sequence[str], ms: Sequence[Mapping]) -> Table | None:
    """The runs against a measured reference (``--reference``): evo's APE and RPE statistics, the clock
    offset and alignment used, the associated samples, and the per-axis position RMS."""
    if all(_get(m, "reference_eval") is None for m in ms):
        return None
    ref = ("reference_eval",)
    rows = [_scalar_row(ms, f"ape_{s}", f"APE {s}", "m", (*ref, "ape", s)) for s in EVO_STATS]
    rows += [_scalar_row(ms, f"rpe_{s}", f"RPE {s}", "m", (*ref, "rpe", s)) for s in EVO_STATS]
    rows += [_scalar_row(ms, "rpe_delta", "RPE delta", "s", (*ref, "rpe", "delta_s"), "plain"),
             *_axis_rows([_get(m, *ref) or {} for m in ms], "position_error", "rms", "ref_rms", "RMS", "m"),
             _scalar_row(ms, "t_offset", "clock offset", "s", (*ref, "t_offset")),
             _scalar_row(ms, "alignment_angle", "alignment rotation", "°", (*ref, "alignment", "rotation_angle_deg")),
             _scalar_row(ms, "n_matched", "samples associated", "", (*ref, "n_matched"), "count"),
             _scalar_row(ms, "n_unmatched", "samples unmatched", "", (*ref, "n_unmatched"), "count"),
             _scalar_row(ms, "n_skipped", "samples skipped (non-finite)", "", (*ref, "n_skipped"), "count")]
    return Table("reference", "Error against the measured reference (evo's APE/RPE, translation part)",
                 tuple(labels), tuple(rows))


# ------------------------------------------------------------------------- rigid platforms (orientation, ω)

# The orientation and angular-velocity tables of `cdpr report` for rigid-platform runs (metrics.json with
# ``platform``, :mod:`cdpr_cli.jobs.estimate_rigid`), beside the position and velocity tables every run has.
#
# The orientation error is the world rotation vector δφ from the reference's orientation to the estimate's, per axis,
# and its angle |δφ|; the angular velocity's the world ω's. A planar platform's δφ and ω_z are its z rows (its x and
# y rows are empty), so planar and spatial runs share the tables. Units are the metrics' (rad, rad/s) with SI
# prefixes, evo's APE rotation angle in degrees, as evo gives it.

#: the table's axis (x, y, z) → metrics.json's name of it, per block and platform kind
_NAMES = {"orientation": {"spatial": ("rx", "ry", "rz"), "planar": (None, None, "phi")},
          "angular_velocity": {"spatial": ("wx", "wy", "wz"), "planar": (None, None, "wz")}}


def _axis_value(m: Mapping, block: str, path: tuple[str, ...], stat: str, j: int) -> float | None:
    names = _NAMES[block].get(str(m.get("platform")))
    if names is None or names[j] is None:
        return None
    return _num(_get(m, *path, stat, names[j]))


def _rigid_rows(ms: Sequence[Mapping], block: str, path: tuple[str, ...], stats: Sequence[tuple[str, str]], key: str,
          name: str, unit: str, kind: str = "value") -> list[Row]:
    """x, y, z rows of ``metrics[path][stat][axis]`` per (stat, display) of ``stats``; none when no run has it."""
    if all(_get(m, *path) is None for m in ms):
        return []
    return [Row(f"{key}{stat}_{a}", f"{name}{shown} [{unit}]" if unit else f"{name}{shown}", a, unit,
                tuple(_axis_value(m, block, path, stat, j) for m in ms), kind)
            for stat, shown in stats for j, a in enumerate(AXES)]


_ERR = (("rms", "RMS"), ("max", "max"))
_COVERAGE = (("coverage_2sigma", "inside ±2σ"),)
_SPREAD = (("sigma_over_rms", "median σ / RMS"),)


def _error_rows(ms: Sequence[Mapping], block: str, unit: str, sym: str) -> list[Row]:
    """RMS and max per axis of the filter, the all-cable FK and the smoother."""
    return [*_rigid_rows(ms, block, (f"{block}_error",), _ERR, "", f"{sym} ", unit),
            *_rigid_rows(ms, block, (f"fk_{block}_error",), _ERR, "fk_", f"all-cable FK {sym} ", unit),
            *_rigid_rows(ms, block, ("smoothed", f"{block}_error"), _ERR, "smoothed_", f"smoothed {sym} ", unit)]


def _consistency_rows(ms: Sequence[Mapping], block: str) -> list[Row]:
    """2σ coverage, median σ / RMS per axis and the block's NEES, of the filter and the smoother."""
    rows: list[Row] = []
    for pre, path in (("", ("consistency", block)), ("smoothed ", ("smoothed", "consistency", block))):
        rows += _rigid_rows(ms, block, path, _COVERAGE, pre.replace(" ", "_"), pre, "", "fraction")
        rows += _rigid_rows(ms, block, path, _SPREAD, pre.replace(" ", "_"), pre, "")
        if any(_get(m, *path, "nees") is not None for m in ms):
            dof = "/".join(sorted({str(_get(m, *path, "nees", "dof")) for m in ms if _get(m, *path, "nees")}))
            key = f"{pre.replace(' ', '_')}nees"
            rows += [_scalar_row(ms, key, f"{pre}NEES mean ({dof} dof)", "", (*path, "nees", "mean")),
                     _scalar_row(ms, f"{key}_inside", f"{pre}NEES inside its χ² 95 % band", "",
                                 (*path, "nees", "inside_fraction"), "fraction")]
    return rows


def orientation_table(labels: Sequence[str], ms: Sequence[Mapping]) -> Table:
    """δφ per axis and its angle |δφ| (RMS, max) of the filter, the all-cable FK and the smoother; evo's APE
    rotation angle; 2σ coverage, σ / RMS and the NEES of the orientation block."""
    rows = _error_rows(ms, "orientation", "rad", "δφ")
    for pre, name, path in (("", "", ("orientation_error",)), ("fk_", "all-cable FK ", ("fk_orientation_error",)),
                            ("smoothed_", "smoothed ", ("smoothed", "orientation_error"))):
        for stat in ("rms", "max"):
            rows.append(_scalar_row(ms, f"{pre}angle_{stat}", f"{name}|δφ| {stat.upper() if stat == 'rms' else stat}",
                                    "rad", (*path, f"angle_{stat}")))
    for pre, name in (("", ""), ("fk_", "all-cable FK ")):
        for stat in ("rmse", "max"):
            rows.append(_scalar_row(ms, f"{pre}ape_rotation_{stat}", f"{name}APE rotation angle {stat}", "°",
                                    (f"{pre}ape", "rotation_angle_deg", stat)))
    rows += _consistency_rows(ms, "orientation")
    rows = [r for r in rows if any(v is not None for v in r.values)]
    return Table("orientation", f"Orientation {comparison([m.get('reference') for m in ms])}", tuple(labels),
                 tuple(rows))


def angular_velocity_table(labels: Sequence[str], ms: Sequence[Mapping]) -> Table:
    """ω per axis (RMS, max) of the filter, the all-cable FK and the smoother; 2σ coverage, σ / RMS, NEES."""
    rows = _error_rows(ms, "angular_velocity", "rad/s", "ω") + _consistency_rows(ms, "angular_velocity")
    rows = [r for r in rows if any(v is not None for v in r.values)]
    return Table("angular_velocity", f"Angular velocity {comparison([m.get('reference') for m in ms])}",
                 tuple(labels), tuple(rows))


def rigid_tables(labels: Sequence[str], ms: Sequence[Mapping]) -> list[Table]:
    """The two tables when any run is a rigid platform's, else none (a point-mass report is unchanged)."""
    if not any(m.get("platform") for m in ms):
        return []
    return [orientation_table(labels, ms), angular_velocity_table(labels, ms)]


def _run_info(label: str, source: str, m: Mapping) -> RunInfo:
    return RunInfo(label=label, source=source, filter=str(m["filter"]),
                   sensors="{" + ",".join(str(i) for i in m["sensors"]) + "}",
                   mass_scale=float(m.get("mass_scale", 1.0)), open_loop=bool(m.get("open_loop", False)),
                   log=str(m["log"]), reference=str(m["reference"]), n_samples=int(m["n_samples"]),
                   dt=float(m["dt"]), warnings=tuple(str(w) for w in m.get("warnings", ())),
                   verdict=str((m.get("verdict") or {}).get("text", "")))


def build_document(labels: Sequence[str], metrics: Sequence[Mapping[str, Any]],
                   sources: Sequence[str] | None = None, different_logs: bool = False) -> Document:
    """All tables for runs ``metrics`` (labelled ``labels``, found at ``sources``)."""
    labels, ms = list(labels), list(metrics)
    sources = list(sources) if sources is not None else ["" for _ in ms]
    tables = [position_table(labels, ms), velocity_table(labels, ms), *rigid_tables(labels, ms)]
    for extra in (mismatch_table(labels, ms), motor_table(labels, ms), reference_table(labels, ms)):
        if extra is not None:
            tables.append(extra)
    tables += [consistency_table(labels, ms), timing_table(labels, ms)]
    infos = tuple(_run_info(lab, src, m) for lab, src, m in zip(labels, sources, ms, strict=True))
    n = len(ms)
    if different_logs:
        comparison = f"{n} run{'s' * (n != 1)} on different logs (errors are not directly comparable)"
    else:
        comparison = f"{n} run{'s' * (n != 1)} on one log: {infos[0].log}" if infos else "no runs"
    return Document("cdpr estimate report", comparison, different_logs, infos, tuple(tables))


# -------------------------------------------------------------------------------------------- rendering

MD_WIDTH = 100  # Markdown lines at most this wide (a terminal, a review tool, a diff)
LATEX_COLUMNS = 6  # numeric columns per LaTeX tabular (a column of a two-column paper holds about that many)
SHORT_LABEL = 12  # run labels longer than this become R1, R2 … in Markdown, with a legend below each table

#: unit → (siunitx macro, whether SI prefixes apply)
_SI_UNITS = {"m": (r"\metre", True), "m/s": (r"\metre\per\second", True), "s": (r"\second", True),
             "rad": (r"\radian", True), "rad/s": (r"\radian\per\second", True), "N": (r"\newton", True),
             "m⁴": (r"\metre\tothe{4}", False), "°": (r"\degree", False), "%": (r"\percent", False), "": ("", False)}
_PREFIXES = ((1.0, "", ""), (1e-3, "m", r"\milli"), (1e-6, "µ", r"\micro"), (1e-9, "n", r"\nano"))


@dataclass(frozen=True)
class Column:
    """One numeric column as printed: every value × ``scale``, ``decimals`` after the point, in ``unit``.

    ``unit`` is what the header states (``µm``, ``%``, ``1e-6 m⁴``, ``""``), ``si`` the same for siunitx
    and ``exponent`` a power of ten folded into the header for units without SI prefixes; ``int_digits``
    and ``signed`` give siunitx's ``table-format``."""

    head: str
    unit: str
    si: str
    exponent: int
    scale: float
    decimals: int
    int_digits: int
    signed: bool
    kind: Kind

    def text(self, v: float | None) -> str:
        if v is None or math.isnan(v):
            return MISSING
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return f"{v * self.scale:.{self.decimals}f}"

    @property
    def table_format(self) -> str:
        return f"{'-' if self.signed else ''}{self.int_digits}.{self.decimals}"


def column(head: str, unit: str, kind: Kind, values: Sequence[float | None]) -> Column:
    """The common unit and exponent of a column of ``values`` (in ``unit``, SI): metres shown in mm, µm or nm,
    seconds in ms or µs (the prefix that puts the largest |value| in [1, 1000)), fractions in %, other units
    with a power of ten when the largest |value| is outside [0.01, 10⁴); 3 significant digits for the
    smallest non-zero |value|."""
    finite = [abs(float(v)) for v in values if v is not None and math.isfinite(float(v))]
    signed = any(v is not None and float(v) < 0 for v in values)
    if kind == "fraction":
        return _column(head, "%", r"\percent", 0, 100.0, 1, finite, signed, kind)
    if kind == "count":
        return _column(head, unit, _SI_UNITS.get(unit, ("", False))[0], 0, 1.0, 0, finite, signed, kind)
    top = max(finite, default=0.0)
    si, prefixable = _SI_UNITS.get(unit, ("", False))
    scale, shown, exponent = 1.0, unit, 0
    if kind == "value" and top > 0:
        if prefixable:
            factor, letter, macro = next((p for p in _PREFIXES if top >= p[0] * 0.9995), _PREFIXES[-1])
            scale, shown, si = 1.0 / factor, letter + unit, macro + si
        elif not 1e-2 <= top < 1e4:
            exponent = math.floor(math.log10(top))
            scale = 10.0 ** -exponent
            shown = f"1e{exponent} {unit}".strip()
    small = min((v * scale for v in finite if v > 0), default=1.0)
    decimals = 0 if kind == "count" else min(5, max(0, 2 - math.floor(math.log10(small))))
    if kind == "plain":  # as given: the fewest decimals that print every value exactly (at most 6)
        decimals = max((next((d for d in range(7) if abs(round(v, d) - v) <= 1e-9 * max(v, 1e-300)), 6)
                        for v in finite), default=0)
    return _column(head, shown, si, exponent, scale, decimals, finite, signed, kind)


def _column(head: str, unit: str, si: str, exponent: int, scale: float, decimals: int, finite: list[float],
            signed: bool, kind: Kind) -> Column:
    top = max((round(v * scale, decimals) for v in finite), default=0.0)
    int_digits = max(1, len(str(int(top))))
    return Column(head, unit, si, exponent, scale, decimals, int_digits, signed, kind)


def _head_of(r: Row) -> str:
    """``RMS x`` of a row ``RMS [m]``, axis x (the unit goes to the column's header in its scaled form)."""
    base = r.metric.removesuffix(f" [{r.unit}]") if r.unit else r.metric
    if not r.axis:
        return base
    return f"{base} {r.axis}" if r.axis in AXES else f"{base} m{r.axis}"


def table_columns_of(t: Table) -> list[Column]:
    """The columns of ``t`` printed with runs as rows: one per (metric, axis) row, each with its own scale."""
    return [column(_head_of(r), r.unit, r.kind, r.values) for r in t.rows]


def short_labels(labels: Sequence[str]) -> list[str]:
    """The labels as printed in Markdown: as they are when all are short, else R1, R2 …"""
    if all(len(lab) <= SHORT_LABEL for lab in labels):
        return list(labels)
    return [f"R{i + 1}" for i in range(len(labels))]


def _md_escape(text: str) -> str:
    return text.replace("\\", "\\\\").replace("|", "\\|")


def _md_table(header: Sequence[str], rows: Sequence[Sequence[str]], align: Sequence[str]) -> list[str]:
    """A pipe table with padded columns (numbers right-aligned)."""
    cells = [[_md_escape(c) for c in header]] + [[_md_escape(c) for c in row] for row in rows]
    widths = [max(3, *(len(r[j]) for r in cells)) for j in range(len(header))]

    def line(row: Sequence[str]) -> str:
        return "| " + " | ".join(c.rjust(w) if a == "r" else c.ljust(w)
                                 for c, w, a in zip(row, widths, align, strict=True)) + " |"

    rule = "|" + "|".join((":" + "-" * (w + 1)) if a == "l" else ("-" * (w + 1) + ":")
                          for w, a in zip(widths, align, strict=True)) + "|"
    return [line(cells[0]), rule, *(line(r) for r in cells[1:])]


def md_panels(keys: Sequence[Sequence[str]], key_header: Sequence[str], header: Sequence[str],
              body: Sequence[Sequence[str]], width: int = MD_WIDTH) -> list[str]:
    """Pipe tables of ``width`` columns at most: the key columns (run, log, options) on every panel, the other
    columns split over as many panels as needed, blank lines between panels."""
    def span(j: int) -> int:
        return max(3, len(_md_escape(header[j])), *(len(_md_escape(r[j])) for r in body)) + 3

    base = 1 + sum(max(3, len(_md_escape(h)), *(len(_md_escape(k[i])) for k in keys)) + 3
                   for i, h in enumerate(key_header))
    panels: list[list[int]] = [[]]
    used = base
    for j in range(len(header)):
        if panels[-1] and used + span(j) > width:
            panels.append([])
            used = base
        panels[-1].append(j)
        used += span(j)
    out: list[str] = []
    for cols in panels:
        if out:
            out.append("")
        rows = [[*k, *(r[j] for j in cols)] for k, r in zip(keys, body, strict=True)]
        out += _md_table([*key_header, *(header[j] for j in cols)], rows, "l" * len(key_header) + "r" * len(cols))
    return out


def _md_head(c: Column) -> str:
    return f"{c.head} [{c.unit}]" if c.unit else c.head


def md_wrap(text: str, indent: str = "  ") -> list[str]:
    import textwrap

    return textwrap.wrap(text, MD_WIDTH, subsequent_indent=indent, break_long_words=True, break_on_hyphens=False)


def _legend_lines(labels: Sequence[str], shown: Sequence[str]) -> list[str]:
    if list(labels) == list(shown):
        return []
    return ["", *md_wrap("Runs: " + "; ".join(f"{s} = {_md_escape(lab)}" for s, lab in zip(shown, labels,
                                                                                         strict=True)), "")]


def table_to_markdown(t: Table, names: Mapping[str, str] | None = None) -> str:
    """One table as Markdown, runs as rows: a column per (metric, axis) with its unit in the header, panels
    of at most :data:`MD_WIDTH` columns, short run labels (``names``: label → short label, default
    :func:`short_labels` of the table's runs) with their legend below."""
    cols = table_columns_of(t)
    names = names or dict(zip(t.columns, short_labels(t.columns), strict=True))
    shown = [names[c] for c in t.columns]
    body = [[c.text(r.values[i]) for c, r in zip(cols, t.rows, strict=True)] for i in range(len(t.columns))]
    lines = md_panels([[s] for s in shown], ["Run"], [_md_head(c) for c in cols], body)
    return "\n".join(lines + _legend_lines(t.columns, shown))


def _run_line(r: RunInfo, short: str) -> list[str]:
    facts = [f"filter {r.filter}", f"sensors {r.sensors}", f"mass scale {r.mass_scale:g}",
             "open loop" if r.open_loop else "closed loop", f"reference {r.reference}", f"{r.n_samples} samples",
             f"dt {r.dt * 1e3:.4g} ms", f"log {r.log}"]
    if r.source:
        facts.append(f"directory {r.source}")
    if r.verdict:
        facts.append(r.verdict)
    name = r.label if short == r.label else f"{short} = {r.label}"
    return md_wrap(f"- {_md_escape(name)}: " + ", ".join(_md_escape(f) for f in facts))


def to_markdown(doc: Document) -> str:
    """The whole document: title, comparison line, the runs (the legend of their short labels), warnings,
    then one section per table; no line wider than :data:`MD_WIDTH`."""
    lines = ["# " + doc.title, "", *md_wrap(f"Comparison: {doc.comparison}.", ""), "", "Runs:", ""]
    shown = short_labels([r.label for r in doc.runs])
    for r, s in zip(doc.runs, shown, strict=True):
        lines += _run_line(r, s)
    warned = [(r.label, w) for r in doc.runs for w in r.warnings]
    if warned:
        lines += ["", "Warnings:", ""]
        for lab, w in warned:
            lines += md_wrap(f"- {_md_escape(lab)}: {_md_escape(w)}")
    names = dict(zip((r.label for r in doc.runs), shown, strict=True))
    for t in doc.tables:
        lines += ["", f"## {t.title}", "", table_to_markdown(t, names)]
    return "\n".join(lines).rstrip("\n") + "\n"


def _csv_value(v: float | None, kind: Kind) -> str:
    if v is None:
        return ""
    return str(int(v)) if kind == "count" else repr(float(v))


def to_csv(doc: Document) -> str:
    """One tidy table: ``table, metric, axis`` then one column per run label (full precision).

    Tables whose columns are a subset of the runs (the model-mismatch block) leave the other
    runs' cells empty.
    """
    labels = [r.label for r in doc.runs]
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["table", "metric", "axis", *labels])
    for t in doc.tables:
        pos = {lab: j for j, lab in enumerate(t.columns)}
        for r in t.rows:
            w.writerow([t.key, r.metric, r.axis,
                        *(_csv_value(r.values[pos[lab]], r.kind) if lab in pos else "" for lab in labels)])
    return buf.getvalue()


_LATEX_SPECIAL = {
    "\\": r"\textbackslash{}", "&": r"\&", "%": r"\%", "$": r"\$", "#": r"\#", "_": r"\_",
    "{": r"\{", "}": r"\}", "~": r"\textasciitilde{}", "^": r"\textasciicircum{}",
    "Δ": r"\ensuremath{\Delta}", "σ": r"\ensuremath{\sigma}", "±": r"\ensuremath{\pm}",
    "Φ": r"\ensuremath{\Phi}", "ᵀ": r"\ensuremath{^{T}}", "⁴": r"\ensuremath{^{4}}", "²": r"\ensuremath{^{2}}",
    "θ": r"\ensuremath{\theta}", "ω": r"\ensuremath{\omega}", "×": r"\ensuremath{\times}", "—": "---",
}


def latex_escape(text: str) -> str:
    """Text safe inside a LaTeX tabular cell (specials escaped, the few Greek/math symbols mapped)."""
    return "".join(_LATEX_SPECIAL.get(ch, ch) for ch in text)


def latex_unit(c: Column) -> str:
    r"""The header's unit for siunitx: ``[\si{\micro\metre}]``, ``[$10^{-6}$\,\si{\metre\tothe{4}}]``, ``[\%]``."""
    parts = []
    if c.exponent:
        parts.append(f"$10^{{{c.exponent}}}$")
    if c.si:
        parts.append(rf"\si[per-mode=symbol]{{{c.si}}}")
    elif c.unit and not c.exponent:
        parts.append(latex_escape(c.unit))
    thin = r"\,"
    return f" [{thin.join(parts)}]" if parts else ""


def latex_tabular(key_header: Sequence[str], keys: Sequence[Sequence[str]], cols: Sequence[Column],
                  values: Sequence[Sequence[float | None]]) -> list[str]:
    """A booktabs tabular: the key columns (``l``, text) then one siunitx ``S`` column per :class:`Column`
    (``table-format`` from its digits), headers braced, missing values as ``{---}``."""
    spec = "l" * len(key_header) + "".join(f"S[table-format={c.table_format}]" for c in cols)
    head = [latex_escape(h) for h in key_header] + ["{" + latex_escape(c.head) + latex_unit(c) + "}" for c in cols]
    out = [r"\begin{tabular}{" + spec + "}", r"\toprule", " & ".join(head) + r" \\", r"\midrule"]
    for k, vals in zip(keys, values, strict=True):
        cells = [latex_escape(x) for x in k] + [("{---}" if c.text(v) == MISSING else c.text(v))
                                                for c, v in zip(cols, vals, strict=True)]
        out.append(" & ".join(cells) + r" \\")
    return [*out, r"\bottomrule", r"\end{tabular}"]


def latex_panels(key_header: Sequence[str], keys: Sequence[Sequence[str]], cols: Sequence[Column],
                 values: Sequence[Sequence[float | None]]) -> list[str]:
    """:func:`latex_tabular` s of at most :data:`LATEX_COLUMNS` numeric columns each."""
    out: list[str] = []
    for a in range(0, max(len(cols), 1), LATEX_COLUMNS):
        if out:
            out.append(r"\par\medskip")
        out += latex_tabular(key_header, keys, cols[a: a + LATEX_COLUMNS],
                             [v[a: a + LATEX_COLUMNS] for v in values])
    return out


LATEX_PREAMBLE = r"% needs \usepackage{booktabs} and \usepackage{siunitx}"


def to_latex(doc: Document) -> str:
    """Per table, booktabs ``tabular`` s with runs as rows and siunitx ``S`` columns, one unit and exponent per
    column stated in its header (:func:`column`), each preceded by a comment with its title."""
    out: list[str] = [f"% {doc.title}: {latex_escape(doc.comparison)}", LATEX_PREAMBLE]
    for t in doc.tables:
        cols = table_columns_of(t)
        values = [[r.values[i] for r in t.rows] for i in range(len(t.columns))]
        out += ["", f"% {latex_escape(t.title)}", *latex_panels(["Run"], [[c] for c in t.columns], cols, values)]
    return "\n".join(out) + "\n"


def to_json(doc: Document) -> str:
    """Machine-readable: ``format``, header fields, runs and tables with raw values (null = missing)."""
    obj = {
        "format": "cdpr.report/1",
        "title": doc.title,
        "comparison": doc.comparison,
        "different_logs": doc.different_logs,
        "runs": [dataclasses.asdict(r) for r in doc.runs],
        "tables": [
            {"key": t.key, "title": t.title, "columns": list(t.columns),
             "rows": [{"key": r.key, "metric": r.metric, "axis": r.axis, "unit": r.unit, "kind": r.kind,
                       "values": list(r.values)} for r in t.rows]}
            for t in doc.tables
        ],
    }
    return json.dumps(obj, indent=2, ensure_ascii=False) + "\n"


RENDERERS = {"md": to_markdown, "csv": to_csv, "latex": to_latex, "json": to_json}


def render(doc: Document, fmt: str) -> str:
    """``doc`` in format ``fmt`` (md, csv, latex, json)."""
    return RENDERERS[fmt](doc)
