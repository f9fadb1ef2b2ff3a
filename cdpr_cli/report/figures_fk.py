"""Figure of the forward-kinematics schemes and their ±kσ band over time (paper §5.2). Agg, no pyplot.

``plot_fk_positions`` and ``plot_fk_deviations`` draw onto three Axes passed in (x, y, z);
``fk_band_figure`` lays both out side by side and ``figure_png`` renders a figure to PNG bytes.
"""

from __future__ import annotations

import io
from collections.abc import Callable, Sequence

import numpy as np
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from cdpr_cli.core.kinematics.fk import FKSet, SigmaBand

AXES = "xyz"
MAX_POINTS = 20000  # samples drawn per line; longer logs are decimated evenly (flags are drawn in full)


MAX_LABELLED = 8  # schemes drawn with their own colour and legend entry; more (an n-cable robot's many minimal
#                   schemes) share one colour and one entry, so that the legend stays beside its axes


def _style(fk: FKSet, reference: str) -> Callable[[str], dict]:
    """Line style per scheme name: the reference black; the others their own colours and names, or, when
    there are more than :data:`MAX_LABELLED`, one shared colour with a single legend entry naming the count."""
    others = [s.name for s in fk if s.name != reference]
    many = len(others) > MAX_LABELLED

    def style(name: str, label: str) -> dict:
        if name == reference:
            return {"lw": 1.4, "color": "k", "zorder": 3, "label": label}
        if not many:
            return {"lw": 0.8, "zorder": 2, "label": label}
        first = name == others[0]
        return {"lw": 0.6, "color": "tab:blue", "alpha": 0.35, "zorder": 2,
                "label": f"{len(others)} schemes ({others[0]} … {others[-1]})" if first else "_nolegend_"}

    return style


def _every(n: int, max_points: int) -> slice:
    return slice(None, None, max(1, -(-n // max_points)))


def _check(axes: Sequence[Axes], t: np.ndarray, fk: FKSet) -> None:
    if len(axes) != 3:
        raise ValueError(f"need three Axes (x, y, z), got {len(axes)}")
    if t.shape != (fk.n_samples,):
        raise ValueError(f"t has shape {t.shape}, the FK results {fk.n_samples} samples")


def _mark_flagged(ax: Axes, t: np.ndarray, flagged: np.ndarray, first: bool) -> None:
    if flagged.any():
        for x in t[flagged][:: max(1, -(-int(flagged.sum()) // 500))]:
            ax.axvline(x, color="tab:red", alpha=0.15, lw=0.8)
        if first:
            ax.plot([], [], color="tab:red", alpha=0.4, lw=0.8, label=f"flagged ({int(flagged.sum())})")


def plot_fk_positions(axes: Sequence[Axes], t: np.ndarray, fk: FKSet, band: SigmaBand,
                      max_points: int = MAX_POINTS) -> None:
    """Each scheme's x, y, z (m) and the shaded band ``reference ± kσ`` on ``axes`` (three Axes)."""
    t = np.asarray(t, dtype=float)
    _check(axes, t, fk)
    sl = _every(t.size, max_points)
    ts = t[sl]
    style = _style(fk, band.reference)
    for c, ax in enumerate(axes):
        ax.fill_between(ts, band.band.lower[sl, c], band.band.upper[sl, c], color="0.6", alpha=0.45, lw=0,
                        label=f"{band.reference} ± {band.k:g}σ")
        for s in fk:
            ax.plot(ts, s.p[sl, c], **style(s.name, s.name))
        _mark_flagged(ax, t, fk.flagged, c == 0)
        ax.set_ylabel(f"{AXES[c]} [m]")
        ax.grid(True, alpha=0.3)
    axes[-1].set_xlabel("time [s]")
    axes[0].set_title("FK schemes and band")


def plot_fk_deviations(axes: Sequence[Axes], t: np.ndarray, fk: FKSet, band: SigmaBand,
                       max_points: int = MAX_POINTS) -> None:
    """Each scheme minus the reference (mm) and the shaded ±kσ half-width, per axis, on three Axes."""
    t = np.asarray(t, dtype=float)
    _check(axes, t, fk)
    sl = _every(t.size, max_points)
    ts = t[sl]
    ref = fk[band.reference].p[sl]
    style = _style(fk, band.reference)
    for c, ax in enumerate(axes):
        half = band.k * band.sigma[c] * 1e3
        for s in fk:
            if s.name != band.reference:
                st = {"lw": 0.5, "alpha": 0.7, **style(s.name, f"{s.name} − {band.reference}")}
                ax.plot(ts, (s.p[sl, c] - ref[:, c]) * 1e3, **st)
        ax.axhspan(-half, half, color="0.35", alpha=0.35, lw=0, zorder=3, label=f"± {band.k:g}σ")
        ax.axhline(0.0, color="k", lw=1.0, zorder=4, label=band.reference)
        _mark_flagged(ax, t, fk.flagged, False)
        ax.text(0.01, 0.97, f"± {band.k:g}σ{AXES[c]} = ± {half:.3g} mm", transform=ax.transAxes, va="top",
                fontsize="small", bbox={"facecolor": "white", "alpha": 0.8, "lw": 0})
        ax.set_ylabel(f"Δ{AXES[c]} [mm]")
        ax.grid(True, alpha=0.3)
    axes[-1].set_xlabel("time [s]")
    axes[0].set_title(f"deviation from {band.reference}")


def fk_band_figure(t: np.ndarray, fk: FKSet, band: SigmaBand, title: str | None = None,
                   note: str | None = None) -> Figure:
    """A 3 × 2 figure: positions with the band (left), deviations from the reference in mm (right);
    ``note`` (e.g. the schemes left out) is added under the title."""
    fig = Figure(figsize=(13, 8.5), layout="constrained")
    FigureCanvasAgg(fig)
    grid = fig.subplots(3, 2, sharex=True)
    plot_fk_positions(grid[:, 0], t, fk, band)
    plot_fk_deviations(grid[:, 1], t, fk, band)
    for ax in grid[0]:
        ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize="x-small")
    sig = ", ".join(f"σ{a} = {s * 1e3:.3g} mm" for a, s in zip(AXES, band.sigma, strict=True))
    fig.suptitle(f"{title + ': ' if title else ''}{sig}" + (f"\n{note}" if note else ""), fontsize="medium")
    return fig


def plot_pose_deviations(axes: Sequence[Axes], t: np.ndarray, solutions: Sequence, band, k: float,
                         labels: Sequence[tuple[str, str, float]], max_points: int = MAX_POINTS) -> None:
    """A rigid platform's schemes minus the reference and the shaded ±kσ, one Axes per pose axis: ``labels`` gives
    each axis's name, unit and scale from SI (position axes first, then the rotation vector's)."""
    from cdpr_cli.core.mechanics.rigid import rotation_error

    t = np.asarray(t, dtype=float)
    sl = _every(t.size, max_points)
    ref = solutions[0]
    dim = ref.position.shape[1]
    sigma = np.concatenate([band.sigma_position, band.sigma_rotation])
    flagged = np.any([s.flagged for s in solutions], axis=0)
    for c, ax in enumerate(axes):
        name, unit, scale = labels[c]
        for j, s in enumerate(solutions[1:]):  # one legend entry for them all: a rigid platform has dozens
            if c < dim:
                d = s.position[sl, c] - ref.position[sl, c]
            else:
                d = rotation_error(s.rotation[sl], ref.rotation[sl])[:, c - dim]
            ax.plot(t[sl], d * scale, lw=0.5, alpha=0.7,
                    label=f"each of {len(solutions) - 1} schemes − {ref.name}" if j == 0 else "_nolegend_")
        half = k * sigma[c] * scale
        ax.axhspan(-half, half, color="0.35", alpha=0.35, lw=0, zorder=3, label=f"± {k:g}σ")
        ax.axhline(0.0, color="k", lw=1.0, zorder=4, label=ref.name)
        _mark_flagged(ax, t, flagged, False)
        ax.text(0.01, 0.97, f"± {k:g}σ {name} = ± {half:.3g} {unit}", transform=ax.transAxes, va="top",
                fontsize="small", bbox={"facecolor": "white", "alpha": 0.8, "lw": 0})
        ax.set_ylabel(f"Δ{name} [{unit}]")
        ax.grid(True, alpha=0.3)
    axes[-1].set_xlabel("time [s]")
    axes[0].set_title(f"deviation from {ref.name}")


def pose_band_figure(t: np.ndarray, solutions: Sequence, band, k: float, position_axes: Sequence[str],
                     rotation_axes: Sequence[str], title: str | None = None) -> Figure:
    """A rigid platform's band: one row per position axis (mm) and rotation axis (mrad)."""
    labels = [(a, "mm", 1e3) for a in position_axes] + [(a, "mrad", 1e3) for a in rotation_axes]
    fig = Figure(figsize=(10, 1.9 * len(labels) + 1), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(len(labels), 1, sharex=True, squeeze=False)[:, 0]
    plot_pose_deviations(axes, t, solutions, band, k, labels)
    axes[0].legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize="x-small")
    sig = ", ".join(f"σ{a} = {v * s:.3g} {u}" for (a, u, s), v in
                    zip(labels, np.concatenate([band.sigma_position, band.sigma_rotation]), strict=True))
    fig.suptitle(f"{title + ': ' if title else ''}{sig}", fontsize="medium")
    return fig


def figure_png(fig: Figure, dpi: int = 110) -> bytes:
    """Render ``fig`` to PNG bytes (Agg)."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    return buf.getvalue()
