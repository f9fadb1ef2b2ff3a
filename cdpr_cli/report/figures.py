"""Figures of estimate runs (paper Figs 2–8 and 12–15), drawn with matplotlib's Agg canvas.

Every ``plot_*`` function draws onto Axes passed in and returns nothing of pyplot's global state;
``estimate_figures`` / ``report_figures`` build :class:`matplotlib.figure.Figure` objects, and
``write_*`` save them as PNG (``DPI``) through :func:`cdpr_cli.atomic.atomic_file`.

Conventions: one fixed colour per filter (:data:`COLOURS`: EKF-P blue, EKF-UK red, EKF-UKP green,
FK1234 grey, reference black); figures comparing runs give every run its own colour and line style
(:func:`run_styles`). The FK1234 ±kσ band is a light grey area (as the paper's grey region). Time in s,
positions in m, velocities in m/s, errors in mm and mm/s, every axis label with its unit in brackets and
every number in a legend in its axis's unit. Error axes are fitted to the data after the filter's
initial transient (:func:`settle_time`); that span is hatched and named in the legend, so nothing
outside the visible range goes unsaid. NIS/NEES axes start one decade below their χ² bounds.
Overlapping tick labels are thinned (numbers) or turned (names) by :func:`declutter`. Long logs are
decimated per line by :func:`minmax_indices` (≤ :data:`MAX_POINTS` points, keeping every bin's
minimum, maximum and first missing value, so peaks and gaps survive).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.patches import Patch

from cdpr_cli.atomic import atomic_file
from cdpr_cli.core.estimators.registry import FILTERS
from cdpr_cli.errors import InputError
from cdpr_cli.report.runs import table_columns
from cdpr_cli.report.tables import comparison

if TYPE_CHECKING:
    import pandas as pd

AXES = ("x", "y", "z")
DPI = 120
MAX_POINTS = 4_000  # per line: ~1300 min/max bins, about one per pixel column of a 9-inch axis at 120 dpi
COLOURS = {
    "reference": "#000000",
    "fk": "#7f7f7f",
    "ekf-p": "#1f77b4",
    "ekf-uk": "#d62728",
    "ekf-ukp": "#2ca02c",
    "ukf-p": "#17becf",
    "ukf-uk": "#ff7f0e",
    "ukf-ukp": "#8c564b",
    "other": "#9467bd",
}
BAND_COLOUR = "#c8c8c8"
GAP_COLOUR = "#f4c2a1"  # a light orange: a dropout must not read as the grey FK band
MOTOR_COLOURS = ("#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2", "#17becf")
LINESTYLES = ("-", "--", ":", "-.")
HATCHES = ("", "//", "..", "xx")
SYMLOG_RATIO = 20.0  # overlay axes switch to symlog when the runs' peak errors differ by more than this
_SCALE = {"position": (1e3, "mm", "m"), "velocity": (1e3, "mm/s", "m/s")}


def filter_colour(name: str | None) -> str:
    """The fixed colour of a filter name (``ekf-p`` …), ``fk`` or ``reference``."""
    return COLOURS.get(str(name).lower(), COLOURS["other"]) if name else COLOURS["other"]


def filter_of_label(label: str) -> str | None:
    """``EKF-UK {1,2}`` → ``ekf-uk``; None when the label does not start with a filter name."""
    head = label.split(" ", 1)[0].lower() if label else ""
    return head if head in FILTERS else None


def minmax_indices(y: np.ndarray, max_points: int = MAX_POINTS) -> np.ndarray:
    """Sorted sample indices that draw ``y`` with at most ``max_points`` points.

    The samples are cut into (max_points − 2) // 3 equal bins; each bin keeps its minimum, its
    maximum and its first NaN (so a gap stays a gap), plus the first and last sample.
    """
    y = np.asarray(y, dtype=float)
    n = y.shape[0]
    if n <= max_points:
        return np.arange(n)
    nb = max(1, (max_points - 2) // 3)
    b = -(-n // nb)
    yy = np.concatenate([y, np.full(nb * b - n, y[-1])]).reshape(nb, b)
    finite = np.isfinite(yy)
    base = np.arange(nb) * b
    lo, hi = np.argmin(yy, axis=1), np.argmax(yy, axis=1)
    gap = ~finite.all(axis=1)
    nan_at = np.empty(0, dtype=np.intp)
    if gap.any():  # only bins with a NaN pay for the masked search
        sub, fin = yy[gap], finite[gap]
        lo[gap] = np.argmin(np.where(fin, sub, np.inf), axis=1)
        hi[gap] = np.argmax(np.where(fin, sub, -np.inf), axis=1)
        nan_at = base[gap] + np.argmax(~fin, axis=1)
    idx = np.unique(np.concatenate([base + lo, base + hi, nan_at, [0, n - 1]]))
    return idx[idx < n]


def plot_series(ax: Axes, t: np.ndarray, y: np.ndarray, max_points: int = MAX_POINTS, **kw: Any) -> None:
    """``ax.plot(t, y)`` after min/max-preserving decimation."""
    idx = minmax_indices(y, max_points)
    ax.plot(t[idx], np.asarray(y)[idx], **kw)


def plot_band(ax: Axes, t: np.ndarray, center: np.ndarray, half_width: float, max_points: int = MAX_POINTS,
              **kw: Any) -> None:
    """Shade ``center ± half_width`` (the FK ±kσ band of §5.2), decimated like :func:`plot_series`."""
    idx = minmax_indices(center, max_points)
    c = np.asarray(center)[idx]
    ax.fill_between(t[idx], c - half_width, c + half_width, color=BAND_COLOUR, linewidth=0, **kw)


def _zero_line(ax: Axes) -> None:
    ax.axhline(0.0, color="#888888", lw=0.6, zorder=0)


def _style(ax: Axes, ylabel: str, xlabel: bool) -> None:
    ax.set_ylabel(ylabel)
    ax.grid(True, alpha=0.3, linewidth=0.6)
    if xlabel:
        ax.set_xlabel("time [s]")


def _legend(ax: Axes, **kw: Any) -> None:
    handles, _ = ax.get_legend_handles_labels()
    if handles:
        ax.legend(loc="best", fontsize=8, framealpha=0.85, **kw)


def _outside_legend(ax: Axes, handles: Sequence[Any] | None = None) -> None:
    """The legend right of the axes, where it cannot hide a bar."""
    if handles is None:
        handles, _ = ax.get_legend_handles_labels()
    if handles:
        ax.legend(handles=list(handles), loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8, framealpha=0.85,
                  borderaxespad=0.0)


def fmt_in(x: float | None, unit: str) -> str:
    """``x`` (already in ``unit``) with 3 significant digits and its unit: ``0.0171 mm``; ``—`` when None."""
    if x is None or not np.isfinite(x):
        return "—"
    return f"{f'{float(x):#.3g}'.rstrip('.')} {unit}".strip()


# ----------------------------------------------------------------------------- fitted axes, transient

TRANSIENT_FACTOR = 3.0  # σ above this many times its median over the log: still the initial transient
TRANSIENT_MAX_FRACTION = 0.2  # the transient is looked for in the first fifth of the log only
FIT_PAD = 0.08  # fraction of the data range added above and below a fitted axis


def settle_time(t: np.ndarray, sigmas: Sequence[np.ndarray]) -> float | None:
    """The time from which the filter's σ has settled, None when it has from the start.

    The initial covariance is a guess far wider than the steady state (±5 mm against a 0.02 mm error);
    an axis scaled to it shows flat lines. The transient lasts while the first sample's excess does:
    it ends at the first sample at which every σ is within :data:`TRANSIENT_FACTOR` × its median over
    the whole log (later rises, e.g. at rest, are data and stay in the fit), and at the latest after
    the first :data:`TRANSIENT_MAX_FRACTION` of the log.
    """
    t = np.asarray(t, dtype=float)
    n = t.size
    if n < 3 or not sigmas:
        return None
    over = np.zeros(n, dtype=bool)
    for sig in sigmas:
        s = np.asarray(sig, dtype=float)
        if not np.isfinite(s).any():
            continue
        with np.errstate(invalid="ignore"):
            over |= s > TRANSIENT_FACTOR * np.nanmedian(s)
    if not over[0]:
        return None
    m = max(1, int(n * TRANSIENT_MAX_FRACTION))
    settled = np.flatnonzero(~over[:m])
    return float(t[settled[0]] if settled.size else t[m - 1])


def fit_ylim(ax: Axes, t: np.ndarray, series: Sequence[np.ndarray], t_from: float | None = None,
             extra: Sequence[float] = ()) -> None:
    """Fit the y axis of ``ax`` to ``series`` (arrays over ``t``) from ``t_from`` on (all samples when None)
    and to the levels ``extra`` (a band's edges)."""
    t = np.asarray(t, dtype=float)
    sel = np.ones(t.size, dtype=bool) if t_from is None else t >= t_from
    vals = [np.asarray(y, dtype=float)[sel] for y in series] + [np.asarray(extra, dtype=float)]
    vals = [v[np.isfinite(v)] for v in vals]
    vals = [v for v in vals if v.size]
    if not vals:
        return
    lo, hi = min(float(v.min()) for v in vals), max(float(v.max()) for v in vals)
    pad = FIT_PAD * (hi - lo) if hi > lo else max(abs(hi), 1e-12) * 0.5
    ax.set_ylim(lo - pad, hi + pad)


def mark_transient(axes: Sequence[Axes], t0: float, t1: float | None) -> None:
    """Hatch [t0, t1] on every axis (gid ``transient``: the span the y axes were not fitted to); one legend entry."""
    if t1 is None or t1 <= t0:
        return
    for k, ax in enumerate(axes):
        ax.axvspan(t0, t1, facecolor="none", edgecolor="#bbbbbb", hatch="////", lw=0, zorder=0, gid="transient",
                   label=f"t < {t1:.3g} s: initial transient, axis fitted after it" if k == 0 else "_transient")


# ------------------------------------------------------------------------------------- tick labels

def _overlapping(labels: Sequence[Any], renderer: Any) -> bool:
    boxes = [lab.get_window_extent(renderer) for lab in labels if lab.get_visible() and lab.get_text()]
    return any(a.overlaps(b) for i, a in enumerate(boxes) for b in boxes[i + 1:])


def declutter(fig: Figure, rounds: int = 4) -> None:
    """Redraw ``fig`` until no two tick labels of one axis overlap: numeric ticks are thinned to every
    other one, named ticks (runs, option values) turned 30° then 90°."""
    from matplotlib.ticker import FixedFormatter, FixedLocator, FuncFormatter

    for _ in range(rounds):
        fig.draw_without_rendering()  # layout and ticks as savefig will have them, no pixels
        renderer = fig.canvas.get_renderer()
        changed = False
        for ax in fig.axes:
            for axis in (ax.xaxis, ax.yaxis):
                labels = [tk.label1 for tk in axis.get_major_ticks()]
                if not _overlapping(labels, renderer):
                    continue
                changed = True
                if isinstance(axis.get_major_formatter(), FixedFormatter | FuncFormatter):  # set_xticks(x, names)
                    rot = 30 if labels[0].get_rotation() < 30 else 90
                    ax.tick_params(axis="x" if axis is ax.xaxis else "y", labelrotation=rot)
                    for lab in axis.get_ticklabels():
                        lab.set_ha("right" if rot < 90 else "center")
                    continue
                lo, hi = sorted(axis.get_view_interval())
                ticks = [v for v in axis.get_majorticklocs() if lo <= v <= hi]
                axis.set_major_locator(FixedLocator(ticks[::2] if len(ticks) > 2 else ticks[:1]))
                axis.set_minor_locator(FixedLocator([]))
        if not changed:
            return


def _need(cols: Mapping[str, np.ndarray], names: Sequence[str]) -> None:
    for c in names:
        if c not in cols:
            raise InputError(f"estimate table has no column {c!r}", where="figures")


def _ref_is_fk(cols: Mapping[str, np.ndarray], prefix: str = "") -> bool:
    """True when the reference columns are the FK1234 columns (experiments: reference = fk1234)."""
    names = [f"{prefix}{a}" for a in AXES]
    if not all(f"ref_{c}" in cols and f"fk_{c}" in cols for c in names):
        return False
    return all(np.array_equal(cols[f"ref_{c}"], cols[f"fk_{c}"], equal_nan=True) for c in names)


def _band_half(band: Mapping | None, axis: str) -> float | None:
    if not band:
        return None
    sigma = band.get("sigma", {}).get(axis)
    return None if sigma is None else float(band.get("k", 2.0)) * float(sigma)


def _band_label(band: Mapping) -> str:
    return f"FK1234 ±{float(band.get('k', 2.0)):g}σ band"


# -------------------------------------------------------------------------------------- one estimate run

def plot_state(axes: Sequence[Axes], cols: Mapping[str, np.ndarray], label: str, filt: str | None,
               kind: str = "position", band: Mapping | None = None) -> None:
    """x, y, z of the estimate vs the reference and FK1234 (+ the FK ±kσ band), one axis each.

    ``kind`` "position" (paper Figs 2–4 left, 12, 14) or "velocity" (Figs 2–4 right, 12).
    """
    pre = "" if kind == "position" else "v"
    unit = _SCALE[kind][2]
    _need(cols, ["t", *(f"{pre}{a}" for a in AXES)])
    t = cols["t"]
    ref_is_fk = _ref_is_fk(cols, pre)
    for j, (ax, a) in enumerate(zip(axes, AXES, strict=True)):
        c = f"{pre}{a}"
        half = _band_half(band, a) if kind == "position" else None
        if half is not None and f"fk_{c}" in cols:
            plot_band(ax, t, cols[f"fk_{c}"], half, label=_band_label(band))
        if f"ref_{c}" in cols and not ref_is_fk:
            plot_series(ax, t, cols[f"ref_{c}"], color=COLOURS["reference"], lw=1.6, label="reference")
        if f"fk_{c}" in cols:
            plot_series(ax, t, cols[f"fk_{c}"], color=COLOURS["fk"], lw=1.0,
                        label="FK1234 (reference)" if ref_is_fk else "FK1234")
        plot_series(ax, t, cols[c], color=filter_colour(filt), lw=1.2, ls="--", label=label)
        name = a if kind == "position" else f"d{a}/dt"
        _style(ax, f"{name} [{unit}]", xlabel=j == len(axes) - 1)
    _legend(axes[0])


def _error_name(a: str, kind: str, versus: str) -> str:
    """``e_x`` against the truth, ``Δx`` as a difference from FK1234 (not an error: FK1234 is no truth)."""
    base = a if kind == "position" else f"d{a}/dt"
    return f"e_{base}" if versus == "truth" else f"Δ{base}"


def error_settle_time(cols: Mapping[str, np.ndarray]) -> float | None:
    """:func:`settle_time` of the position and velocity σ columns (None without them)."""
    sig = [cols[f"sigma_{p}{a}"] for p in ("", "v") for a in AXES if f"sigma_{p}{a}" in cols]
    return settle_time(cols["t"], sig)


def plot_errors(axes: Sequence[Axes], cols: Mapping[str, np.ndarray], label: str, filt: str | None,
                kind: str = "position", band: Mapping | None = None, rms: Mapping[str, float | None] | None = None,
                t_fit: float | None = None) -> None:
    """Estimate − reference over time, one axis per coordinate (paper Figs 5–7, 15).

    The RMS is printed in the legend in the axis's unit: ``rms`` per axis when given (metrics.json's,
    for a table that holds only the figure rows of a long log), else computed from ``cols``; when the
    reference is FK1234 and a band is given, the ±kσ band around zero shows where an error is detectable
    (Fig 15). The y axes are fitted to what is drawn from ``t_fit`` on (the initial transient's end).
    """
    pre = "" if kind == "position" else "v"
    scale, unit, _ = _SCALE[kind]
    t = cols["t"]
    ref_is_fk = _ref_is_fk(cols, pre)
    versus = "FK1234" if ref_is_fk else "truth"
    for j, (ax, a) in enumerate(zip(axes, AXES, strict=True)):
        c = f"{pre}{a}"
        _need(cols, [c, f"ref_{c}"])
        e = cols[c] - cols[f"ref_{c}"]
        fit = [e * scale]
        half = _band_half(band, a) if kind == "position" and ref_is_fk else None
        if half is not None:
            ax.axhspan(-half * scale, half * scale, color=BAND_COLOUR, lw=0, label=_band_label(band))
        if rms is not None:
            r = rms.get(a)
        else:
            ok = np.isfinite(e)
            r = float(np.sqrt(np.mean(e[ok] ** 2))) if ok.any() else None
        sig = cols.get(f"sigma_{c}")
        if sig is not None and not ref_is_fk:  # the filter's own ±2σ around zero: where its error should lie
            idx = minmax_indices(sig)
            two = 2 * scale * np.asarray(sig)
            ax.fill_between(t[idx], -two[idx], two[idx], color=filter_colour(filt), alpha=0.15, linewidth=0,
                            label="±2σ (filter)")
            fit += [two, -two]
        plot_series(ax, t, e * scale, color=filter_colour(filt), lw=0.9,
                    label=f"{label} (RMS {fmt_in(None if r is None else r * scale, unit)})")
        if f"smoothed_{c}" in cols:
            es = (cols[f"smoothed_{c}"] - cols[f"ref_{c}"]) * scale
            plot_series(ax, t, es, color="#ff7f0e", lw=0.8, label="RTS smoothed")
            fit.append(es)
        _zero_line(ax)
        fit_ylim(ax, t, fit, t_fit, () if half is None else (-half * scale, half * scale))
        _style(ax, f"{_error_name(a, kind, versus)} [{unit}]", xlabel=j == len(axes) - 1)
    if t.size:
        mark_transient(axes, float(t[0]), t_fit)
    for ax in axes:
        _legend(ax)


def nis_limits(lo: float, hi: float, v: np.ndarray) -> tuple[float, float]:
    """The y range of a NIS/NEES axis: from the decade below the χ² bounds ``lo``, to the decade above the
    larger of ``hi`` and the largest finite value of ``v``."""
    top = hi
    ok = np.isfinite(v)
    if ok.any():
        top = max(top, float(np.max(v[ok])))
    return 10.0 ** np.floor(np.log10(lo)), 10.0 ** np.ceil(np.log10(top) + 1e-12)


def plot_consistency(axes: Sequence[Axes], cols: Mapping[str, np.ndarray], dof: float) -> None:
    """NIS over time against its χ²(dof) 95 % bounds, and with truth the position and velocity NEES against
    χ²(3)'s (MBDE-MATLAB's Mahalanobis plot): a consistent filter keeps ~95 % of the samples between the lines.

    The axis starts at the decade below the lower bound (:func:`nis_limits`); smaller values (a NIS of
    1e-27 is a perfect prediction, not a finding) are drawn on that floor, and the legend says so."""
    from cdpr_cli.core.evaluation.metrics import chi2_band

    t = cols["t"]
    series = [("nis", "NIS", dof), ("nees_p", "NEES position", 3.0), ("nees_v", "NEES velocity", 3.0)]
    for j, (ax, (key, name, d)) in enumerate(zip(axes, [x for x in series if x[0] in cols], strict=False)):
        v = np.asarray(cols[key], dtype=float)
        lo, hi = (float(b) for b in chi2_band(d))
        ymin, ymax = nis_limits(lo, hi, v)
        ok = np.isfinite(v)
        if ok.any():
            floor = ok & (v < ymin)
            shown = np.where(ok, np.maximum(v, ymin), np.nan)
            idx = minmax_indices(shown)
            text = name + (f" ({int(floor.sum())} values < {ymin:g} drawn at {ymin:g})" if floor.any() else "")
            ax.semilogy(t[idx], shown[idx], lw=0.6, color="#1f77b4", label=text)
        else:
            ax.set_yscale("log")
        for b in (lo, hi):
            ax.axhline(b, color="#d62728", lw=0.9, ls="--")
        ax.plot([], [], color="#d62728", ls="--", label=f"χ²({d:g}) 95 % bounds")
        ax.set_ylim(ymin, ymax)
        _style(ax, f"{name} (dimensionless)", xlabel=j == len(axes) - 1)
        _legend(ax)


def _motor_count(cols: Mapping[str, np.ndarray]) -> int:
    n = 0
    while f"theta_{n + 1}" in cols:
        n += 1
    return n


def plot_motors(axes: Sequence[Axes], cols: Mapping[str, np.ndarray]) -> None:
    """Estimated motor angles θ_i and speeds ω_i of all motors (paper Fig 13)."""
    t = cols["t"]
    n = _motor_count(cols)
    for i in range(n):
        colour = MOTOR_COLOURS[i % len(MOTOR_COLOURS)]
        plot_series(axes[0], t, cols[f"theta_{i + 1}"], color=colour, lw=1.0, label=f"motor {i + 1}")
        if f"omega_{i + 1}" in cols:
            plot_series(axes[1], t, cols[f"omega_{i + 1}"], color=colour, lw=1.0, label=f"motor {i + 1}")
    _style(axes[0], "θ [rad]", xlabel=False)
    _style(axes[1], "ω [rad/s]", xlabel=True)
    _legend(axes[0], ncol=min(n, 4))


def plot_tensions(ax: Axes, cols: Mapping[str, np.ndarray]) -> None:
    """Estimated cable tensions T_i = 2 l_i λ_i of all cables (N), with their ±2σ (``sigma_tension_i``) and
    the truth (``ref_tension_i``) when the table has them."""
    _plot_per_motor(ax, cols, "tension", "tension [N]", "cable")


def plot_disturbance(ax: Axes, cols: Mapping[str, np.ndarray]) -> None:
    """Estimated disturbance torques d_i (N m, ``disturbance_i``: what the robot file's friction model misses) with
    their ±2σ and the simulator's truth (``ref_disturbance_i``) when the table has it."""
    _plot_per_motor(ax, cols, "disturbance", "disturbance torque [N m]", "motor")


def _plot_per_motor(ax: Axes, cols: Mapping[str, np.ndarray], key: str, ylabel: str, noun: str) -> None:
    """``key_i`` of every motor or cable, its ±2σ (``sigma_key_i``) and its truth (``ref_key_i``) when present."""
    t = cols["t"]
    n = 0
    sigmas = []
    while f"{key}_{n + 1}" in cols:
        i, colour = n + 1, MOTOR_COLOURS[n % len(MOTOR_COLOURS)]
        if f"sigma_{key}_{i}" in cols:
            sig, mid = np.asarray(cols[f"sigma_{key}_{i}"]), np.asarray(cols[f"{key}_{i}"])
            idx = minmax_indices(mid)
            ax.fill_between(t[idx], (mid - 2 * sig)[idx], (mid + 2 * sig)[idx], color=colour, alpha=0.15, lw=0,
                            label="±2σ (filter)" if n == 0 else "_sigma")
            sigmas.append(sig)
        if f"ref_{key}_{i}" in cols:
            plot_series(ax, t, cols[f"ref_{key}_{i}"], color=colour, lw=0.9, ls=":",
                        label="truth (dotted)" if n == 0 else "_truth")
        plot_series(ax, t, cols[f"{key}_{i}"], color=colour, lw=1.0, label=f"{noun} {i}")
        n += 1
    t_fit = settle_time(t, sigmas) if sigmas else None
    if t_fit is not None:
        fit = [np.asarray(cols[f"{p}{key}_{i + 1}"]) for i in range(n) for p in ("", "ref_")
               if f"{p}{key}_{i + 1}" in cols]
        fit += [np.asarray(cols[f"{key}_{i + 1}"]) + k * 2 * s for i, s in enumerate(sigmas) for k in (-1, 1)]
        fit_ylim(ax, t, fit, t_fit)
        mark_transient([ax], float(t[0]), t_fit)
    _style(ax, ylabel, xlabel=True)
    _legend(ax, ncol=min(max(n, 1), 4))


def shade_gaps(axes: Sequence[Axes] | np.ndarray, gaps: Sequence[Sequence[float]] | None) -> None:
    """Shade the time spans [t_start, t_end] of the log's gaps on every axis (prediction only there).

    The filter has no measurement inside a gap, so its estimate there is a pure prediction; the
    reader of a figure must see that a drift in such a span is not a filter fault. One legend entry.
    """
    if not gaps:
        return
    for ax in np.ravel(np.asarray(axes, dtype=object)):
        for t0, t1 in gaps:
            ax.axvspan(t0, t1, color=GAP_COLOUR, alpha=0.6, lw=0, zorder=0)
    first = np.ravel(np.asarray(axes, dtype=object))[0]
    handles, labels = first.get_legend_handles_labels()
    handles.append(Patch(color=GAP_COLOUR, alpha=0.6, label=f"gap ({len(gaps)}), prediction only"))
    first.legend(handles=handles, fontsize=8, loc="best")


def disturbance_figure(cols: Mapping[str, np.ndarray], label: str) -> Figure | None:
    """figures/disturbance.png of a point-mass or rigid run (:func:`plot_disturbance`); None without d columns."""
    if "disturbance_1" not in cols:
        return None
    fig, ax = _figure(1, 1, (9.0, 3.8), f"{label}: disturbance torques (what the friction model misses)")
    plot_disturbance(ax[0, 0], cols)
    return fig


def _figure(nrows: int, ncols: int, size: tuple[float, float], title: str) -> tuple[Figure, np.ndarray]:
    fig = Figure(figsize=size, layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(nrows, ncols, sharex=True, squeeze=False)
    fig.suptitle(title, fontsize=11)
    return fig, axes


def _versus(cols: Mapping[str, np.ndarray], metrics: Mapping | None) -> str | None:
    """What the errors of a run are taken against, as metrics.json's ``reference`` says (else its table)."""
    ref = (metrics or {}).get("reference")
    if ref is not None:
        return str(ref)
    return "fk1234" if _ref_is_fk(cols) else None


def estimate_figures(table: Mapping[str, np.ndarray] | pd.DataFrame, label: str, band: Mapping | None = None,
                     filter: str | None = None, gaps: Sequence[Sequence[float]] | None = None,
                     metrics: Mapping | None = None) -> dict[str, Figure]:
    """The per-run figures of ``cdpr estimate``, by file stem.

    ``positions`` (3 axes), ``velocities`` (3), ``errors`` (6: position left, velocity right),
    ``motors`` (2), ``tensions`` (1) and ``disturbance`` (1) — the last three only when the table has those
    columns.
    ``filter`` picks the colour (default: from the label, ``EKF-P …`` → ekf-p). ``gaps`` — the log's
    [t_start, t_end] gap spans — are shaded on every time axis (:func:`shade_gaps`). ``metrics``
    (the run's metrics.json) gives the error legends' RMS, for a table of figure rows only.
    """
    cols = table_columns(table)
    _need(cols, ["t"])
    filt = filter or filter_of_label(label)
    figs: dict[str, Figure] = {}
    fig, ax = _figure(3, 1, (9.0, 7.5), f"{label}: end-effector position")
    plot_state(ax[:, 0], cols, label, filt, "position", band)
    figs["positions"] = fig
    fig, ax = _figure(3, 1, (9.0, 7.5), f"{label}: end-effector velocity")
    plot_state(ax[:, 0], cols, label, filt, "velocity")
    figs["velocities"] = fig
    fig, ax = _figure(3, 2, (12.0, 7.5), f"{label}: {comparison([_versus(cols, metrics)])}")
    m = metrics or {}
    t_fit = error_settle_time(cols)
    plot_errors(ax[:, 0], cols, label, filt, "position", band, (m.get("position_error") or {}).get("rms"), t_fit)
    plot_errors(ax[:, 1], cols, label, filt, "velocity", rms=(m.get("velocity_error") or {}).get("rms"),
                t_fit=t_fit)
    figs["errors"] = fig
    if _motor_count(cols):
        fig, ax = _figure(2, 1, (9.0, 6.0), f"{label}: motor angles and speeds")
        plot_motors(ax[:, 0], cols)
        figs["motors"] = fig
    if "nis" in cols and np.any(np.isfinite(np.asarray(cols["nis"], dtype=float))):
        rows = 1 + sum(k in cols for k in ("nees_p", "nees_v"))
        fig, ax = _figure(rows, 1, (9.0, 2.6 * rows + 1.0), f"{label}: consistency (NIS, NEES)")
        plot_consistency(ax[:, 0], cols, float(m.get("nis_dof") or 1.0))
        figs["consistency"] = fig
    if "tension_1" in cols:
        fig, ax = _figure(1, 1, (9.0, 3.8), f"{label}: cable tensions")
        plot_tensions(ax[0, 0], cols)
        figs["tensions"] = fig
    dist = disturbance_figure(cols, label)
    if dist is not None:
        figs["disturbance"] = dist
    for fig in figs.values():
        shade_gaps(fig.axes, gaps)
        declutter(fig)
    return figs


def save_figures(figs: Mapping[str, Figure], outdir: str | Path) -> list[Path]:
    """Write each figure as ``outdir/<name>.png`` (atomically); returns the paths."""
    outdir = Path(outdir)
    outdir.mkdir(parents=True, exist_ok=True)
    paths = []
    for name, fig in figs.items():
        path = outdir / f"{name}.png"
        with atomic_file(path, "wb") as fh:
            fig.savefig(fh, format="png", dpi=DPI)
        paths.append(path)
    return paths


def write_estimate_figures(table: Mapping[str, np.ndarray] | pd.DataFrame, outdir: str | Path, label: str,
                           band: Mapping | None = None, filter: str | None = None,
                           gaps: Sequence[Sequence[float]] | None = None, metrics: Mapping | None = None
                           ) -> list[Path]:
    """Render :func:`estimate_figures` into ``outdir`` (created if needed); returns the PNG paths."""
    return save_figures(estimate_figures(table, label, band, filter, gaps, metrics), outdir)


# ------------------------------------------------------------------------------------ comparing runs

#: colours for the second and later runs of a filter (none of the fixed filter, FK or reference colours)
EXTRA_COLOURS = ("#ff7f0e", "#9467bd", "#8c564b", "#e377c2", "#17becf", "#bcbd22", "#393b79", "#ad494a")


def run_styles(filters: Sequence[str | None]) -> list[tuple[str, str, str]]:
    """(colour, linestyle, hatch) per run, no two runs alike in colour or in style: the first run of a filter
    has the filter's colour, later ones the next unused colour of :data:`EXTRA_COLOURS`; line styles and
    hatches follow the run's position."""
    used: set[str] = set()
    extra = iter(EXTRA_COLOURS * (1 + len(filters) // len(EXTRA_COLOURS)))
    out = []
    for i, f in enumerate(filters):
        colour = filter_colour(f)
        while colour in used:
            colour = next(extra)
        used.add(colour)
        out.append((colour, LINESTYLES[i % len(LINESTYLES)], HATCHES[i % len(HATCHES)]))
    return out


def plot_error_overlay(axes: Sequence[Axes], runs: Sequence[tuple[str, str | None, Mapping[str, np.ndarray]]],
                       kind: str = "position", versus: str = "truth") -> None:
    """Estimation errors of several runs over time, one axis per coordinate.

    ``runs`` are (label, filter, columns with t, x…/vx…, ref_x…/ref_vx…, and σ when they have it: the
    y axes are then fitted to the errors after the latest run's initial transient, :func:`settle_time`).
    ``versus`` ("truth" or "FK1234") names the axes ``e_x`` or ``Δx``.
    """
    pre = "" if kind == "position" else "v"
    scale, unit, _ = _SCALE[kind]
    styles = run_styles([f for _, f, _ in runs])
    settle = [error_settle_time(cols) for _, _, cols in runs]
    t_fit = max((s for s in settle if s is not None), default=None)
    for j, (ax, a) in enumerate(zip(axes, AXES, strict=True)):
        c = f"{pre}{a}"
        errs = []
        for (label, _, cols), (colour, ls, _) in zip(runs, styles, strict=True):
            e = (cols[c] - cols[f"ref_{c}"]) * scale
            errs.append((cols["t"], e))
            plot_series(ax, cols["t"], e, color=colour, ls=ls, lw=0.9, label=label)
        _zero_line(ax)
        after = [e[t >= t_fit] if t_fit is not None else e for t, e in errs]
        peaks = [np.nanmax(np.abs(e)) if np.isfinite(e).any() else np.nan for e in after]
        peaks = [p for p in peaks if np.isfinite(p) and p > 0]
        symlog = bool(peaks) and max(peaks) > SYMLOG_RATIO * min(peaks)
        if symlog:  # runs orders of magnitude apart (closed vs open loop): keep the small ones visible
            ax.set_yscale("symlog", linthresh=min(peaks))
        t_all = np.concatenate([t for t, _ in errs])
        fit_ylim(ax, t_all, [np.concatenate([e for _, e in errs])], t_fit)
        name = _error_name(a, kind, versus)
        _style(ax, f"{name} [{unit}]" + (" (symlog)" if symlog else ""), xlabel=j == len(axes) - 1)
    t0 = min(float(np.nanmin(cols["t"])) for _, _, cols in runs)
    mark_transient(axes, t0, t_fit)
    _legend(axes[0])


def _stat(m: Mapping, block: str, stat: str, axis: str) -> float:
    v = ((m.get(block) or {}).get(stat) or {}).get(axis)
    return np.nan if v is None else float(v)


def plot_rms_bars(ax: Axes, labels: Sequence[str], filters: Sequence[str | None], metrics: Sequence[Mapping],
                  kind: str = "position", legend: bool = True) -> None:
    """RMS error per axis (groups x, y, z), one bar per run, in mm (mm/s), log scale (paper Tables 1–3 at a
    glance); the legend right of the axes, off the bars.

    When every run that has an FK1234 baseline has the same one (same log), it is added as a grey bar.
    """
    block = f"{kind}_error"
    scale, unit, _ = _SCALE[kind]
    rows = [[_stat(m, block, "rms", a) for a in AXES] for m in metrics]
    names, styles = list(labels), run_styles(filters)
    fk = {tuple(_stat(m, f"fk_{block}", "rms", a) for a in AXES) for m in metrics if m.get(f"fk_{block}")}
    if len(fk) == 1:
        rows.append(list(next(iter(fk))))
        names.append("FK1234")
        styles.append((COLOURS["fk"], "-", ""))
    vals = np.array(rows, dtype=float) * scale
    width = 0.8 / max(len(names), 1)
    x = np.arange(3)
    for k, (name, (colour, _, hatch)) in enumerate(zip(names, styles, strict=True)):
        ax.bar(x - 0.4 + (k + 0.5) * width, vals[k], width, color=colour, hatch=hatch, edgecolor="white",
               label=name)
    ax.set_xticks(x, [f"e_{a}" for a in AXES])
    if np.any(np.isfinite(vals) & (vals > 0)):
        ax.set_yscale("log")
    ax.set_ylabel(f"RMS {kind} error [{unit}]")
    ax.grid(True, axis="y", alpha=0.3, which="both", linewidth=0.6)
    if legend:
        _outside_legend(ax)


def plot_timing(ax: Axes, labels: Sequence[str], filters: Sequence[str | None], metrics: Sequence[Mapping]) -> None:
    """CPU time per step per run (paper Fig 8): median of prediction, correction and total as bars,
    total RMS (◆) and max (▲) as markers, the sample period Δt as a dashed line; log scale, legend outside."""
    phases = (("predict_median_s", "prediction (median)", 0.35), ("correct_median_s", "correction (median)", 0.6),
              ("step_median_s", "total (median)", 1.0))
    width = 0.8 / len(phases)
    x = np.arange(len(labels))
    styles = run_styles(filters)
    for k, (key, _, alpha) in enumerate(phases):
        for i, m in enumerate(metrics):
            v = (m.get("timing") or {}).get(key)
            ax.bar(x[i] - 0.4 + (k + 0.5) * width, np.nan if v is None else v, width, color=styles[i][0],
                   alpha=alpha, hatch=styles[i][2], edgecolor="white")
    xt = x - 0.4 + 2.5 * width
    for key, marker in (("step_rms_s", "D"), ("step_max_s", "^")):
        vals = [np.nan if (m.get("timing") or {}).get(key) is None else m["timing"][key] for m in metrics]
        ax.plot(xt, vals, ls="none", marker=marker, color="black", ms=6)
    dts = {float(m["dt"]) for m in metrics if m.get("dt")}
    for dt in sorted(dts):
        ax.axhline(dt, color="black", ls="--", lw=0.8)
    handles = [Patch(color="#555555", alpha=a, label=name) for _, name, a in phases]
    handles += [ax.plot([], [], ls="none", marker="D", color="black", label="total RMS")[0],
                ax.plot([], [], ls="none", marker="^", color="black", label="total max")[0]]
    if dts:
        dt = next(iter(dts))
        shown = fmt_in(dt * 1e3, "ms") if dt < 1 else fmt_in(dt, "s")
        text = f"sample period Δt = {shown}" if len(dts) == 1 else "sample periods Δt"
        handles.append(ax.plot([], [], color="black", ls="--", lw=0.8, label=text)[0])
    _outside_legend(ax, handles)
    ax.set_xticks(x, list(labels))
    ax.set_yscale("log")
    ax.set_ylabel("CPU time per step [s]")
    ax.grid(True, axis="y", alpha=0.3, which="both", linewidth=0.6)


def report_figures(labels: Sequence[str], metrics: Sequence[Mapping],
                   tables: Sequence[Mapping[str, np.ndarray] | pd.DataFrame | None]) -> dict[str, Figure]:
    """The figures of ``cdpr report --figures``, by file stem.

    ``errors_position`` and ``errors_velocity`` (3 axes each, runs overlaid; only for runs with a
    table), ``rms`` (2 axes: position, velocity) and ``timing`` (1 axis).
    """
    filters = [str(m.get("filter")) for m in metrics]
    figs: dict[str, Figure] = {}
    with_table = [(lab, f, table_columns(tab)) for lab, f, tab in zip(labels, filters, tables, strict=True)
                  if tab is not None]
    refs = [m.get("reference") for m, tab in zip(metrics, tables, strict=True) if tab is not None]
    versus = "FK1234" if refs and all(r == "fk1234" for r in refs) else "truth"
    if with_table:
        for kind in ("position", "velocity"):
            fig, ax = _figure(3, 1, (10.0, 7.5), f"{kind.capitalize()} {comparison(refs)}")
            plot_error_overlay(ax[:, 0], with_table, kind, versus)
            figs[f"errors_{kind}"] = fig
    fig = Figure(figsize=(12.0, 4.5), layout="constrained")
    FigureCanvasAgg(fig)
    ax = fig.subplots(1, 2, squeeze=False)
    fig.suptitle(f"RMS {comparison([m.get('reference') for m in metrics])} per axis", fontsize=11)
    plot_rms_bars(ax[0, 0], labels, filters, metrics, "position", legend=False)
    plot_rms_bars(ax[0, 1], labels, filters, metrics, "velocity")
    figs["rms"] = fig
    fig = Figure(figsize=(max(7.0, 1.6 * len(labels) + 5.0), 4.5), layout="constrained")
    FigureCanvasAgg(fig)
    plot_timing(fig.add_subplot(), labels, filters, metrics)
    fig.suptitle("CPU time per filter step", fontsize=11)
    figs["timing"] = fig
    for fig in figs.values():
        declutter(fig)
    return figs
