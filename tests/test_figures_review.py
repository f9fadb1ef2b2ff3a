"""Every figure of `cdpr estimate` and `cdpr report`, rendered and inspected as a reviewer would look at it.

Real runs: a 1 s slice of the simulated sample log (truth included) estimated by EKF-P {1,2,3,4}, EKF-UK
{1,2,3,4} open-loop and EKF-P {1,2,3} (numpy engine: nothing to compile); the estimate figures of each, the
report figures over the three (and over two runs whose errors are 100× apart: a symlog axis), an
FK1234-referenced variant with a band, and a sweep's sensitivity figures. Each figure fails the checks on:

- data outside the visible range after the transient the figure states (its hatched ``transient`` span);
- an axis label without a unit (``[unit]``; NIS/NEES say ``(dimensionless)``), or a number in a legend that
  is not followed by its axis's unit;
- two tick labels of one axis that overlap (window extents after ``fig.canvas.draw()``);
- two runs with the same colour or the same line style (overlays), the same colour or hatch (bars);
- a legend over a bar.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from click.testing import CliRunner
from matplotlib.collections import LineCollection, PolyCollection
from matplotlib.container import BarContainer
from matplotlib.patches import Rectangle
from matplotlib.ticker import FixedFormatter, FuncFormatter

from cdpr_cli.cli import cli
from cdpr_cli.ingest import read_log, write_log
from cdpr_cli.report import figures
from cdpr_cli.report import sweep as sweep_report
from cdpr_cli.report.runs import ERROR_COLUMNS, SIGMA_COLUMNS, load_estimate_table

SAMPLES = Path(__file__).resolve().parents[1] / "sample_logs"
RUNS = {"EKF-P {1,2,3,4}": [], "EKF-UK {1,2,3,4} open-loop": ["--filter", "ekf-uk", "--open-loop"],
        "EKF-P {1,2,3}": ["--sensors", "1,2,3"]}
BAND = {"sigma": {"x": 1e-4, "y": 1.2e-4, "z": 2e-4}, "k": 2.0}
UNIT = re.compile(r"\[([^\]]+)\]")
#: a statistic in a legend: "RMS 0.0323 mm", "rmse 1.2 mm", "Δt = 1.00 ms"
STAT = re.compile(r"(?:RMS|rmse|mean|median|max|=)\s+(-?\d[\d.]*(?:e-?\d+)?)(?:\s+([^\s,;)]+))?")
TIME_UNITS = {"s", "ms", "µs", "ns"}


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> list[tuple[str, dict, dict]]:
    """(label, metrics, full table) of the three runs."""
    tmp = tmp_path_factory.mktemp("runs")
    log = tmp / "short.mcap"
    write_log(read_log(SAMPLES / "line_encoder.mcap").slice(slice(0, 1000)), log)
    out = []
    for k, (label, args) in enumerate(RUNS.items()):
        d = tmp / f"run{k}"
        res = CliRunner().invoke(cli, ["estimate", str(log), "--robot", str(SAMPLES / "robot.toml"), "-o", str(d),
                                       "--engine", "numpy", "--no-figures", "-q", *args])
        assert res.exit_code == 0, res.output
        out.append((label, json.loads((d / "metrics.json").read_text(encoding="utf-8")),
                    load_estimate_table(d / "estimate.csv")))
    return out


def _fk_referenced(cols: dict) -> dict:
    """The table of a run whose reference is FK1234 (an experiment without truth)."""
    out = {k: v for k, v in cols.items() if not k.startswith("nees")}
    for a in ("x", "y", "z", "vx", "vy", "vz"):
        out[f"ref_{a}"] = out[f"fk_{a}"]
    return out


def _sweep(tmp_path: Path) -> sweep_report.Sweep:
    rng = np.random.default_rng(5)
    rows = []
    for log in ("a.mcap", "b.mcap"):
        for filt in ("ekf-p", "ekf-uk", "ekf-ukp"):
            for alpha in (1e2, 1e3, 1e4):
                pos = 2e-5 * (1 + rng.random()) * (1 + 0.3 * (filt == "ekf-uk"))
                rows.append({"cell": f"{log}-{filt}-{alpha:g}", "log": log, "filter": filt, "alpha": alpha,
                             "status": "ok", "error": "", "pos_rms": pos, "vel_rms": 10 * pos,
                             "nis_mean": 2 + rng.random(), "nis_dof": 3.0, "n_samples": 1000.0})
    return sweep_report.Sweep(tmp_path, pd.DataFrame(rows), ("log", "filter", "alpha"), ("log", "filter", "alpha"))


@pytest.fixture(scope="module")
def all_figures(runs, tmp_path_factory) -> dict[str, object]:
    """Every figure, by ``<group>/<name>``."""
    figs: dict[str, object] = {}
    for k, (label, metrics, cols) in enumerate(runs):
        for name, fig in figures.estimate_figures(cols, label, metrics=metrics).items():
            figs[f"estimate{k}/{name}"] = fig
    label, metrics, cols = runs[0]
    fk = _fk_referenced(cols)
    for name, fig in figures.estimate_figures(fk, label, BAND, metrics={**metrics, "reference": "fk1234"}).items():
        figs[f"estimate-fk/{name}"] = fig
    # the report reads what `cdpr report` reads of each run directory
    tables = [{c: cols[c] for c in (*ERROR_COLUMNS, *SIGMA_COLUMNS) if c in cols} for _, _, cols in runs]
    for name, fig in figures.report_figures([r[0] for r in runs], [r[1] for r in runs], tables).items():
        figs[f"report/{name}"] = fig
    big = dict(tables[0])  # a run 100x worse on the same log (closed against open loop): symlog axes
    for a in ("x", "y", "z", "vx", "vy", "vz"):
        big[a] = big[f"ref_{a}"] + 100 * (big[a] - big[f"ref_{a}"])
    pair = figures.report_figures([runs[0][0], "EKF-P {1,2,3,4} ×100"], [runs[0][1], runs[0][1]], [tables[0], big])
    figs["report-symlog/errors_position"] = pair["errors_position"]
    sw = _sweep(tmp_path_factory.mktemp("sweep"))
    for name, fig in sweep_report.sensitivity_figures(sw, "pos_rms").items():
        figs[f"sweep/{name}"] = fig
    for fig in figs.values():
        fig.canvas.draw()
    return figs


FIGURES = [*(f"estimate{k}/{n}" for k in range(3) for n in
             ("positions", "velocities", "errors", "motors", "consistency", "tensions")
             if (k, n) != (1, "consistency")),  # the open-loop run has no innovation
           *(f"estimate-fk/{n}" for n in ("positions", "errors")),
           *(f"report/{n}" for n in ("errors_position", "errors_velocity", "rms", "timing")),
           "report-symlog/errors_position",
           "sweep/sensitivity_filter", "sweep/sensitivity_alpha"]


def test_every_figure_is_rendered(all_figures):
    assert set(FIGURES) <= set(all_figures)


# -------------------------------------------------------------------------------------------- checks

def _transient(ax) -> float | None:
    ends = [p.get_path().transformed(p.get_patch_transform()).vertices[:, 0].max() for p in ax.patches
            if p.get_gid() == "transient"]
    return max(ends) if ends else None


def _inside(y: np.ndarray, lo: float, hi: float) -> np.ndarray:
    tol = 1e-9 * (hi - lo)
    return (y >= lo - tol) & (y <= hi + tol)


def check_visible(ax) -> list[str]:
    """Data points (lines in data coordinates, filled bands, bars) after the stated transient outside the view."""
    bad = []
    lo, hi = sorted(ax.get_ylim())
    x0, x1 = sorted(ax.get_xlim())
    t1 = _transient(ax)
    after = (lambda x: x > t1) if t1 is not None else (lambda x: np.ones_like(x, dtype=bool))
    for line in ax.get_lines():
        if line.get_transform() != ax.transData:
            continue  # axhline/axvline: drawn across the axes by construction
        x = np.asarray(line.get_xdata(), dtype=float)
        y = np.asarray(line.get_ydata(), dtype=float)
        if x.size == 0:
            continue
        sel = np.isfinite(x) & np.isfinite(y) & (x >= x0) & (x <= x1) & after(x)
        out = sel & ~_inside(y, lo, hi)
        if out.any():
            bad.append(f"line {line.get_label()!r}: {int(out.sum())} points outside y {lo:.3g}..{hi:.3g}")
    for coll in ax.collections:
        if not isinstance(coll, PolyCollection) or coll.get_transform() != ax.transData:
            continue
        for path in coll.get_paths():
            v = path.vertices
            sel = np.isfinite(v).all(axis=1) & after(v[:, 0]) & (v[:, 0] >= x0) & (v[:, 0] <= x1)
            out = sel & ~_inside(v[:, 1], lo, hi)
            if out.any():
                bad.append(f"band {coll.get_label()!r}: {int(out.sum())} vertices outside y {lo:.3g}..{hi:.3g}")
    for coll in ax.collections:  # error bars
        if isinstance(coll, LineCollection) and coll.get_transform() == ax.transData:
            for seg in coll.get_segments():
                ok = np.isfinite(seg).all(axis=1)
                if (ok & ~_inside(seg[:, 1], lo, hi)).any():
                    bad.append(f"error bar {coll.get_label()!r} outside y {lo:.3g}..{hi:.3g}")
                    break
    for p in ax.patches:
        if isinstance(p, Rectangle) and p.get_transform() == ax.transData and np.isfinite(p.get_height()):
            top = p.get_y() + p.get_height()
            if not _inside(np.array([top]), lo, hi)[0]:
                bad.append(f"bar {p.get_label()!r} of height {top:.3g} outside y {lo:.3g}..{hi:.3g}")
    return bad


def check_units(ax) -> list[str]:
    bad = []
    ylabel = ax.get_ylabel()
    m = UNIT.search(ylabel)
    if ylabel and not m and "(dimensionless)" not in ylabel:
        bad.append(f"y label {ylabel!r} has no unit")
    xlabel = ax.get_xlabel()
    categorical = isinstance(ax.xaxis.get_major_formatter(), FixedFormatter | FuncFormatter)  # named ticks
    if xlabel and not categorical and not UNIT.search(xlabel) and "(dimensionless)" not in xlabel:
        bad.append(f"x label {xlabel!r} has no unit")
    unit = m.group(1) if m else None
    legend = ax.get_legend()
    for text in (legend.get_texts() if legend is not None else ()):
        for num, u in STAT.findall(text.get_text()):
            if text.get_text().lstrip().startswith("t <"):
                continue
            if "Δt" in text.get_text():
                if u not in TIME_UNITS:
                    bad.append(f"legend {text.get_text()!r}: {num} without a time unit")
            elif u != unit:
                bad.append(f"legend {text.get_text()!r}: {num} {u or '(no unit)'} on an axis in {unit}")
    return bad


def check_ticks(fig, ax) -> list[str]:
    renderer = fig.canvas.get_renderer()
    bad = []
    for name, axis in (("x", ax.xaxis), ("y", ax.yaxis)):
        labels = [t for t in axis.get_ticklabels(which="both") if t.get_visible() and t.get_text()]
        boxes = [t.get_window_extent(renderer) for t in labels]
        pairs = [(i, j) for i in range(len(boxes)) for j in range(i + 1, len(boxes)) if boxes[i].overlaps(boxes[j])]
        if pairs:
            i, j = pairs[0]
            bad.append(f"{name} tick labels {labels[i].get_text()!r} and {labels[j].get_text()!r} overlap"
                       f" ({len(pairs)} pairs)")
    return bad


def check_legend_off_bars(fig, ax) -> list[str]:
    renderer = fig.canvas.get_renderer()
    legends = [a.get_legend() for a in fig.axes if a.get_legend() is not None] + list(fig.legends)
    bad = []
    bars = [(c.get_label(), p) for c in ax.containers if isinstance(c, BarContainer) for p in c.patches
            if np.isfinite(p.get_height()) and p.get_height() != 0]
    for leg in legends:
        box = leg.get_window_extent(renderer)
        for label, p in bars:
            if box.overlaps(p.get_window_extent(renderer)):
                bad.append(f"the legend hides the bar {label!r} at x={p.get_x():.3g}")
                break
    return bad


def problems(fig) -> list[str]:
    out = []
    for ax in fig.axes:
        for check in (check_visible, check_units):
            out += [f"{ax.get_ylabel()!r}: {m}" for m in check(ax)]
        for check in (check_ticks, check_legend_off_bars):
            out += [f"{ax.get_ylabel()!r}: {m}" for m in check(fig, ax)]
    return out


@pytest.mark.parametrize("name", FIGURES)
def test_a_reviewer_accepts_the_figure(all_figures, name):
    assert problems(all_figures[name]) == []


def test_every_run_has_its_own_colour_and_style(all_figures, runs):
    labels = [r[0] for r in runs]
    for name in ("errors_position", "errors_velocity"):
        for ax in all_figures[f"report/{name}"].axes:
            lines = {ln.get_label(): ln for ln in ax.get_lines() if ln.get_label() in labels}
            assert set(lines) == set(labels)
            assert len({ln.get_color() for ln in lines.values()}) == len(labels), name
            assert len({ln.get_linestyle() for ln in lines.values()}) == len(labels), name
    for ax in all_figures["report/rms"].axes:
        bars = {c.get_label(): (c.patches[0].get_facecolor(), c.patches[0].get_hatch()) for c in ax.containers
                if c.get_label() in labels}
        assert set(bars) == set(labels)
        assert len({c for c, _ in bars.values()}) == len(labels)
        assert len({h for _, h in bars.values()}) == len(labels)


def test_the_error_axes_fit_the_error_not_the_initial_covariance(all_figures, runs):
    """The position error of these runs is ~0.05 mm; the initial ±2σ is millimetres."""
    _, metrics, cols = runs[0]
    fig = all_figures["estimate0/errors"]
    for ax, a in zip(fig.axes[0::2], "xyz", strict=True):
        e = np.abs(cols[a] - cols[f"ref_{a}"]) * 1e3
        two_sigma0 = 2e3 * cols[f"sigma_{a}"][0]
        lo, hi = ax.get_ylim()
        assert hi - lo < 0.5 * two_sigma0  # not the initial covariance
        assert hi - lo < 20 * e.max()  # the error fills the axis
        text = " ".join(t.get_text() for t in ax.get_legend().get_texts())
        assert f"RMS {metrics['position_error']['rms'][a] * 1e3:#.3g}".rstrip(".") in text and "mm" in text
    t1 = _transient(fig.axes[0])
    assert t1 is not None and 0 < t1 < 0.2 * cols["t"][-1]


def test_nis_axis_starts_one_decade_below_the_chi2_bound(all_figures, runs):
    from cdpr_cli.core.evaluation.metrics import chi2_band

    _, metrics, _ = runs[0]
    ax = all_figures["estimate0/consistency"].axes[0]
    lo = float(chi2_band(metrics["nis_dof"])[0])
    assert ax.get_ylim()[0] == pytest.approx(10 ** np.floor(np.log10(lo)))
    assert "(dimensionless)" in ax.get_ylabel()


def test_titles_name_what_the_errors_are_against(all_figures):
    assert all_figures["estimate0/errors"]._suptitle.get_text().endswith("error against the truth")
    assert all_figures["estimate-fk/errors"]._suptitle.get_text().endswith("difference from FK1234")
    assert all_figures["estimate-fk/errors"].axes[0].get_ylabel() == "Δx [mm]"
    assert "against the truth" in all_figures["report/errors_position"]._suptitle.get_text()


def test_tensions_show_sigma_and_truth_when_the_table_has_them(runs):
    _, metrics, cols = runs[0]
    cols = dict(cols)
    n = 4
    for i in range(1, n + 1):
        cols[f"sigma_tension_{i}"] = np.full(cols["t"].size, 0.5)
        cols[f"ref_tension_{i}"] = cols[f"tension_{i}"] + 0.2
    fig = figures.estimate_figures(cols, "EKF-P", metrics=metrics)["tensions"]
    ax = fig.axes[0]
    labels = [t.get_text() for t in ax.get_legend().get_texts()]
    assert "±2σ (filter)" in labels and "truth (dotted)" in labels
    assert sum(isinstance(c, PolyCollection) for c in ax.collections) == n
    assert sum(ln.get_linestyle() == ":" for ln in ax.get_lines()) == n
    fig.canvas.draw()
    assert problems(fig) == []


def test_the_reference_figure_of_estimate_reference(tmp_path):
    """``estimate --reference``'s figure (APE, RPE, per-axis errors), from associated samples made here."""
    from types import SimpleNamespace

    from cdpr_cli.report.figures_ref import reference_figure

    rng = np.random.default_rng(2)
    t = np.linspace(0.0, 4.0, 400)
    ref_p = np.column_stack([np.sin(t), np.cos(t), 0.1 * t])
    est_p = ref_p + rng.normal(0, 2e-4, ref_p.shape)
    ape = np.linalg.norm(est_p - ref_p, axis=1)
    pairs = SimpleNamespace(t=t, ape=ape, rpe_t=t[10::10], rpe=np.abs(rng.normal(0, 1e-4, t[10::10].size)),
                            est_p=est_p, ref_p=ref_p)
    stats = {"rmse": float(np.sqrt(np.mean(ape ** 2))), "mean": float(ape.mean()), "median": float(np.median(ape))}
    block = {"file": "tracker.csv", "n_matched": 400, "align": False, "t_offset": 0.0, "ape": stats,
             "rpe": {"rmse": 1e-4, "delta_s": 1.0}}
    fig = reference_figure(pairs, block, "EKF-P {1,2,3,4}")
    fig.canvas.draw()
    assert problems(fig) == []


def test_the_checks_catch_what_a_reviewer_would():
    """Each check fails on a figure made to break it (the test cannot pass on today's faults by accident)."""
    fig, ax = figures._figure(1, 1, (3, 2), "t")
    ax = ax[0, 0]
    t = np.linspace(0, 1, 50)
    ax.plot(t, np.sin(6 * t), label="RMS 1.70e-5 m")
    ax.set_ylim(-0.5, 0.5)
    ax.set_ylabel("e_x [mm]")
    ax.set_xlabel("time")
    ax.bar([0.5], [0.3], 0.4, label="a run")
    ax.legend(loc="center")
    ax.set_yticks(np.linspace(-0.5, 0.5, 41))
    fig.canvas.draw()
    found = " | ".join(problems(fig))
    for needle in ("points outside", "'time' has no unit", "1.70e-5 m on an axis in mm", "overlap", "hides the bar"):
        assert needle in found, found


def test_the_disturbance_figure_shows_sigma_and_truth_and_a_reviewer_accepts_it(runs):
    _, metrics, cols = runs[0]
    cols = dict(cols)
    n = 4
    t = cols["t"]
    for i in range(1, n + 1):
        truth = 0.18 * np.tanh(np.sin(2 * np.pi * (t + i / 4)) / 0.05)  # a Coulomb torque switching with the motion
        cols[f"ref_disturbance_{i}"] = truth
        cols[f"disturbance_{i}"] = truth + 0.02 * np.sin(7 * t + i)
        cols[f"sigma_disturbance_{i}"] = np.full(t.size, 0.03)
    fig = figures.estimate_figures(cols, "EKF-UK", metrics=metrics)["disturbance"]
    ax = fig.axes[0]
    labels = [t.get_text() for t in ax.get_legend().get_texts()]
    assert "±2σ (filter)" in labels and "truth (dotted)" in labels and "motor 1" in labels
    assert "N m" in ax.get_ylabel()
    fig.canvas.draw()
    assert problems(fig) == []
