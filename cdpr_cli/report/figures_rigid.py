"""Figures of a rigid-platform estimate run (issue 25 item 6), drawn as :mod:`cdpr_cli.report.figures` draws a point
mass's: onto Axes passed in, in the same colours, decimation and styles.

* ``positions``: x, y (, z) of the estimate with its ±2σ band, the truth and the all-cable FK;
* ``orientation``: roll, pitch, yaw in degrees (R = Rz(yaw) Ry(pitch) Rx(roll), ROS's fixed-axis angles, as the
  simulator's waypoints take them; planar: φ) with the ±2σ band of each angle, and the truth and FK;
* ``errors`` (with a truth): the position error (mm) and the orientation error δφ (deg, the world rotation vector
  from the truth to the estimate, per axis; planar: Δφ) with the filter's ±2σ around zero, the RTS smoothed's too;
* ``velocities`` and ``angular_velocity`` likewise, their bands from the table's σ columns.

The angles' σ come from the tangent-space covariance of the orientation (a world rotation vector δφ,
:mod:`cdpr_cli.core.evaluation.rigid_pose`): with ω_world = E(r, p, y) [ṙ, ṗ, ẏ] (columns Rz Ry x̂, Rz ŷ, ẑ),
a perturbation δφ moves the angles by E⁻¹ δφ, so Σ_rpy = E⁻¹ Σ_δφ E⁻ᵀ (:func:`euler_sigma`; exact to first order,
singular at pitch ±90°). A planar φ's σ is the table's ``sigma_phi``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure

from cdpr_cli.core.evaluation.rigid_pose import PoseTrack, block_slices
from cdpr_cli.core.mechanics.rigid import RigidRobot, rotation_error
from cdpr_cli.report import figures as F

EULER = ("roll", "pitch", "yaw")
QUAT = ("qw", "qx", "qy", "qz")


def euler_angles(q: np.ndarray) -> np.ndarray:
    """roll, pitch, yaw (N, 3) in rad of unit quaternions qw qx qy qz (N, 4), each unwrapped along the samples."""
    from scipy.spatial.transform import Rotation

    q = np.asarray(q, dtype=float)
    out = np.full((q.shape[0], 3), np.nan)
    ok = np.isfinite(q).all(axis=1)
    if ok.any():
        out[ok] = Rotation.from_quat(q[ok][:, [1, 2, 3, 0]]).as_euler("ZYX")[:, ::-1]
    return unwrap(out)


def unwrap(a: np.ndarray) -> np.ndarray:
    """Angles (N, k) unwrapped along the samples over the finite rows (a missing FK pose does not blank the rest)."""
    out = np.array(a, dtype=float)
    ok = np.isfinite(out).all(axis=1)
    if ok.any():
        out[ok] = np.unwrap(out[ok], axis=0)
    return out


def euler_rate_matrix(rpy: np.ndarray) -> np.ndarray:
    """E (N, 3, 3) with ω_world = E [ṙ, ṗ, ẏ] for R = Rz(yaw) Ry(pitch) Rx(roll): columns Rz Ry x̂, Rz ŷ, ẑ."""
    r, p, y = (np.asarray(rpy, float)[:, k] for k in range(3))
    cy, sy, cp, sp = np.cos(y), np.sin(y), np.cos(p), np.sin(p)
    E = np.zeros((len(r), 3, 3))
    E[:, :, 0] = np.column_stack([cy * cp, sy * cp, -sp])
    E[:, :, 1] = np.column_stack([-sy, cy, np.zeros_like(y)])
    E[:, 2, 2] = 1.0
    return E


def euler_sigma(q: np.ndarray, cov_r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """roll, pitch, yaw (N, 3) of quaternions (N, 4) and their 1σ (N, 3) from the covariance (N, 3, 3) of the world
    rotation vector δφ: Σ_rpy = E⁻¹ Σ_δφ E⁻ᵀ (module docstring); NaN where E is singular (pitch ±90°)."""
    rpy = euler_angles(q)
    sig = np.full(rpy.shape, np.nan)
    ok = np.isfinite(rpy).all(axis=1) & np.isfinite(cov_r).all(axis=(1, 2))
    ok &= np.abs(np.cos(np.where(ok, rpy[:, 1], 0.0))) > 1e-9
    if ok.any():
        Ei = np.linalg.inv(euler_rate_matrix(rpy[ok]))
        S = Ei @ cov_r[ok] @ np.swapaxes(Ei, 1, 2)
        sig[ok] = np.sqrt(np.maximum(np.diagonal(S, axis1=1, axis2=2), 0.0))
    return rpy, sig


def plot_with_band(axes: Sequence[Axes], t: np.ndarray, est: np.ndarray, sigma: np.ndarray | None,
                   truth: np.ndarray | None, fk: np.ndarray | None, ylabels: Sequence[str], label: str,
                   filt: str | None) -> None:
    """One axis per column of ``est`` (N, k): the estimate with its ±2σ band (gid ``band``), the truth and the FK,
    in the units they are given in."""
    colour = F.filter_colour(filt)
    for j, ax in enumerate(axes):
        e = est[:, j]
        if sigma is not None:
            idx = F.minmax_indices(e)
            two = 2.0 * sigma[idx, j]
            ax.fill_between(t[idx], e[idx] - two, e[idx] + two, color=colour, alpha=0.2, linewidth=0,
                            label="±2σ (filter)", gid="band")
        if truth is not None:
            F.plot_series(ax, t, truth[:, j], color=F.COLOURS["reference"], lw=1.6, label="truth")
        if fk is not None:
            F.plot_series(ax, t, fk[:, j], color=F.COLOURS["fk"], lw=1.0, label="all-cable FK")
        F.plot_series(ax, t, e, color=colour, lw=1.2, ls="--", label=label)
        F._style(ax, ylabels[j], xlabel=j == len(axes) - 1)
    F._legend(axes[0])


def plot_error_band(axes: Sequence[Axes], t: np.ndarray, err: np.ndarray, sigma: np.ndarray | None,
                    ylabels: Sequence[str], label: str, filt: str | None, t_fit: float | None,
                    smoothed: np.ndarray | None = None) -> None:
    """Estimate − truth per column of ``err`` (N, k) with the filter's ±2σ around zero (gid ``band``: where its error
    should lie), its RMS in the legend, the y axes fitted from ``t_fit`` on (:func:`cdpr_cli.report.figures.
    settle_time`)."""
    colour = F.filter_colour(filt)
    for j, ax in enumerate(axes):
        e = err[:, j]
        fit = [e]
        if sigma is not None:
            idx = F.minmax_indices(sigma[:, j])
            two = 2.0 * sigma[:, j]
            ax.fill_between(t[idx], -two[idx], two[idx], color=colour, alpha=0.15, linewidth=0, label="±2σ (filter)",
                            gid="band")
            fit += [two, -two]
        ok = np.isfinite(e)
        r = float(np.sqrt(np.mean(e[ok] ** 2))) if ok.any() else None
        unit = ylabels[j].rsplit("[", 1)[-1].rstrip("]")
        F.plot_series(ax, t, e, color=colour, lw=0.9, label=f"{label} (RMS {F.fmt_in(r, unit)})")
        if smoothed is not None:
            F.plot_series(ax, t, smoothed[:, j], color="#ff7f0e", lw=0.8, label="RTS smoothed")
            fit.append(smoothed[:, j])
        F._zero_line(ax)
        F.fit_ylim(ax, t, fit, t_fit)
        F._style(ax, ylabels[j], xlabel=j == len(axes) - 1)
    if t.size:
        F.mark_transient(axes, float(t[0]), t_fit)
    for ax in axes:
        F._legend(ax)


def _rotation_error(cols: Mapping[str, np.ndarray], spatial: bool, prefix: str) -> np.ndarray | None:
    """δφ (N, 3) or (N, 1) in degrees, the world rotation from the truth's orientation to a prefix's."""
    names = QUAT if spatial else ("phi",)
    est, ref = _stack(cols, names, prefix), _stack(cols, names, "ref_")
    return None if est is None or ref is None else np.degrees(rotation_error(est, ref))


def _stack(cols: Mapping[str, np.ndarray], names: Sequence[str], prefix: str = "") -> np.ndarray | None:
    keys = [f"{prefix}{c}" for c in names]
    return np.column_stack([np.asarray(cols[k], float) for k in keys]) if all(k in cols for k in keys) else None


def _deg(a: np.ndarray | None) -> np.ndarray | None:
    return None if a is None else np.degrees(a)


def _orientation(cols: Mapping[str, np.ndarray], spatial: bool, prefix: str = "") -> np.ndarray | None:
    """roll, pitch, yaw (spatial) or φ in degrees of a prefix's orientation columns, None without them."""
    if not spatial:
        phi = _stack(cols, ("phi",), prefix)
        return None if phi is None else np.degrees(unwrap(phi))
    q = _stack(cols, QUAT, prefix)
    return None if q is None else np.degrees(euler_angles(q))


def rigid_figures(cols: Mapping[str, np.ndarray], label: str, filt: str | None,
                  cov_orientation: np.ndarray | None = None) -> dict[str, Figure]:
    """The figures of a rigid run's table ``cols`` (module docstring), by file stem. ``cov_orientation`` (N, 3, 3):
    the tangent covariance of a spatial platform's orientation, for its angles' bands (none without it)."""
    F._need(cols, ["t", "x", "y", "vx", "vy"])
    t = np.asarray(cols["t"], float)
    spatial = "qw" in cols
    xyz = ("x", "y", "z") if spatial else ("x", "y")
    w = ("wx", "wy", "wz") if spatial else ("wz",)
    figs: dict[str, Figure] = {}

    def add(stem: str, title: str, est, sig, truth, fk, ylabels) -> None:  # noqa: ANN001
        fig, ax = F._figure(len(ylabels), 1, (9.0, 2.3 * len(ylabels) + 0.6), f"{label}: {title}")
        plot_with_band(ax[:, 0], t, est, sig, truth, fk, ylabels, label, filt)
        F.declutter(fig)
        figs[stem] = fig

    add("positions", "platform position", _stack(cols, xyz), _stack(cols, xyz, "sigma_"), _stack(cols, xyz, "ref_"),
        _stack(cols, xyz, "fk_"), [f"{a} [m]" for a in xyz])
    if spatial:
        rpy, sig = (euler_sigma(_stack(cols, QUAT), cov_orientation) if cov_orientation is not None
                    else (euler_angles(_stack(cols, QUAT)), None))
        add("orientation", "platform orientation (R = Rz(yaw) Ry(pitch) Rx(roll))", np.degrees(rpy), _deg(sig),
            _orientation(cols, True, "ref_"),
            _orientation(cols, True, "fk_"), [f"{a} [deg]" for a in EULER])
    else:
        sig = _stack(cols, ("phi",), "sigma_")
        add("orientation", "platform orientation", _orientation(cols, False), _deg(sig),
            _orientation(cols, False, "ref_"), _orientation(cols, False, "fk_"), ["φ [deg]"])
    pos_err = _error_figure(cols, label, filt, spatial, xyz)
    if pos_err is not None:
        figs["errors"] = pos_err
    v = [f"v{a}" for a in xyz]
    add("velocities", "platform velocity", _stack(cols, v), _stack(cols, v, "sigma_"), _stack(cols, v, "ref_"),
        _stack(cols, v, "fk_"), [f"d{a}/dt [m/s]" for a in xyz])
    ang = [_deg(_stack(cols, w, p)) for p in ("", "sigma_", "ref_", "fk_")]
    add("angular_velocity", "platform angular velocity (world frame)", *ang, [f"ω_{a[1]} [deg/s]" for a in w])
    dist = F.disturbance_figure(cols, label)  # the disturbance torques d carried as states, as a point mass's
    if dist is not None:
        figs["disturbance"] = dist
    return figs


def _error_figure(cols: Mapping[str, np.ndarray], label: str, filt: str | None, spatial: bool,
                  xyz: Sequence[str]) -> Figure | None:
    """errors: position (mm, left) and orientation δφ (deg, right, per world axis) against the truth with the
    filter's ±2σ; None without a truth."""
    t = np.asarray(cols["t"], float)
    ref = _stack(cols, xyz, "ref_")
    dphi = _rotation_error(cols, spatial, "")
    if ref is None or dphi is None:
        return None
    tangent = ("rx", "ry", "rz") if spatial else ("phi",)
    sig_p, sig_r = _stack(cols, xyz, "sigma_"), _stack(cols, tangent, "sigma_")
    t_fit = F.settle_time(t, [] if sig_p is None else list(sig_p.T))
    rows = len(xyz)
    fig, ax = F._figure(rows, 2, (12.0, 2.3 * rows + 0.8), f"{label}: errors against the truth")
    smooth_p = _stack(cols, xyz, "smoothed_")
    plot_error_band(ax[:, 0], t, 1e3 * (_stack(cols, xyz) - ref), None if sig_p is None else 1e3 * sig_p,
                    [f"e_{a} [mm]" for a in xyz], label, filt, t_fit,
                    None if smooth_p is None else 1e3 * (smooth_p - ref))
    names = [f"δφ_{a} [deg]" for a in ("x", "y", "z")] if spatial else ["δφ [deg]"]
    plot_error_band(ax[:len(names), 1], t, dphi, _deg(sig_r), names, label, filt, t_fit,
                    _rotation_error(cols, spatial, "smoothed_"))
    for a in ax[len(names):, 1]:
        a.set_visible(False)
    ax[len(names) - 1, 1].xaxis.set_tick_params(labelbottom=True)
    F.declutter(fig)
    return fig


def write_rigid_figures(cols: Mapping[str, np.ndarray], outdir: str | Path, label: str, filt: str | None,
                        cov_orientation: np.ndarray | None = None) -> list[Path]:
    """Render :func:`rigid_figures` into ``outdir`` (created if needed); returns the PNG paths."""
    return F.save_figures(rigid_figures(cols, label, filt, cov_orientation), outdir)


def write_run_figures(figdir: Path, robot: RigidRobot, cols: Mapping[str, np.ndarray], tr: PoseTrack,
                      metrics: Mapping) -> list[Path]:
    """A rigid run's figures/*.png, the angles' bands from the filter track's orientation covariance."""
    from cdpr_cli.report.runs import default_label

    sl = block_slices(robot)["orientation"]
    cov = tr.cov[:, sl, sl] if robot.kind == "spatial" and tr.cov is not None else None
    return write_rigid_figures(cols, figdir, default_label(metrics), str(metrics["filter"]), cov)
