"""What people see of a rigid-platform run (issue 25 item 6): its figures (the roll/pitch/yaw σ from the tangent
covariance against a finite-difference Jacobian, the ±2σ bands drawn against the table's σ, `cdpr estimate` on a
rigid robot file writing them or not with --no-figures) and `cdpr report`'s orientation and angular-velocity tables
(each cell the metrics.json value of its axis, planar runs in the z rows)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from rigid_logs import planar_line

from cdpr_cli.cli import cli
from cdpr_cli.core.mechanics.rigid import quat_exp, quat_multiply
from cdpr_cli.report import figures_rigid as FR

PLANAR = Path(__file__).resolve().parent / "data" / "robots" / "planar4.toml"


def _quats(rpy: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    xyzw = Rotation.from_euler("ZYX", rpy[:, ::-1]).as_quat()
    return xyzw[:, [3, 0, 1, 2]]


def _wrap(a: np.ndarray) -> np.ndarray:
    return np.angle(np.exp(1j * a))


def test_euler_sigma_is_the_first_order_map_of_the_tangent_covariance():
    rng = np.random.default_rng(3)
    rpy = rng.uniform([-0.6, -0.6, -2.5], [0.6, 0.6, 2.5], (20, 3))
    q = _quats(rpy)
    assert np.allclose(_wrap(FR.euler_angles(q) - rpy), 0.0, atol=1e-12)  # (unwrapped along the samples)
    # the map: a small world rotation δφ moves the angles by E⁻¹ δφ (finite differences of scipy's Euler angles)
    h = 1e-6
    J = np.stack([_wrap(FR.euler_angles(quat_multiply(quat_exp(np.tile(h * e, (20, 1))), q)) - rpy) / h
                  for e in np.eye(3)], axis=2)
    assert np.allclose(J, np.linalg.inv(FR.euler_rate_matrix(rpy)), atol=1e-5)
    A = rng.normal(size=(20, 3, 3)) * 1e-2
    cov = A @ np.swapaxes(A, 1, 2)
    _, sig = FR.euler_sigma(q, cov)
    want = np.sqrt(np.diagonal(J @ cov @ np.swapaxes(J, 1, 2), axis1=1, axis2=2))
    assert np.allclose(sig, want, rtol=1e-4)
    # level, turned by yaw 90°: the roll axis is the world's y, the pitch axis its −x
    _, sig0 = FR.euler_sigma(_quats(np.array([[0.0, 0.0, 0.0], [0.0, 0.0, np.pi / 2]])),
                             np.tile(np.diag([4e-4, 9e-4, 1e-4]), (2, 1, 1)))
    assert np.allclose(sig0, [[0.02, 0.03, 0.01], [0.03, 0.02, 0.01]])


def _band_at(ax, t_k: float) -> tuple[float, float]:
    """(centre, half width) of the ±2σ band (gid ``band``) drawn on ``ax`` at time ``t_k``."""
    band = [c for c in ax.collections if c.get_gid() == "band"]
    assert len(band) == 1
    v = band[0].get_paths()[0].vertices
    y = v[np.isclose(v[:, 0], t_k), 1]
    return 0.5 * (y.max() + y.min()), 0.5 * (y.max() - y.min())


def _spatial_cols(n: int = 60) -> tuple[dict[str, np.ndarray], np.ndarray]:
    rng = np.random.default_rng(5)
    t = np.linspace(0.0, 1.0, n)
    rpy = np.column_stack([0.2 * np.sin(t), 0.1 * t, 0.5 * t])
    cols = {"t": t}
    for p in ("", "ref_", "fk_", "sigma_"):
        for a in ("x", "y", "z", "vx", "vy", "vz", "wx", "wy", "wz"):
            cols[p + a] = rng.uniform(1e-3, 2e-3, n) if p == "sigma_" else np.cos(t) + rng.normal(0, 1e-3, n)
    for p in ("", "ref_", "fk_"):
        q = _quats(rpy + (0 if p == "ref_" else rng.normal(0, 1e-3, (n, 3))))
        cols.update({p + c: q[:, j] for j, c in enumerate(FR.QUAT)})
    for a in ("rx", "ry", "rz"):
        cols["sigma_" + a] = rng.uniform(1e-3, 2e-3, n)
    A = rng.normal(size=(n, 3, 3)) * 1e-3
    return cols, A @ np.swapaxes(A, 1, 2)


def test_bands_are_twice_the_tables_sigma():
    cols, cov = _spatial_cols()
    figs = FR.rigid_figures(cols, "EKF-UK {1,2}", "ekf-uk", cov)
    assert set(figs) == {"positions", "orientation", "errors", "velocities", "angular_velocity"}
    k = 37
    tk = cols["t"][k]
    centre, half = _band_at(figs["positions"].axes[1], tk)  # y, around the estimate
    assert centre == pytest.approx(cols["y"][k], abs=1e-12) and half == pytest.approx(2 * cols["sigma_y"][k])
    _, half = _band_at(figs["errors"].axes[4], tk)  # e_z in mm (the axes row by row: e_x δφ_x e_y δφ_y e_z δφ_z)
    assert half == pytest.approx(2e3 * cols["sigma_z"][k])
    _, half = _band_at(figs["errors"].axes[3], tk)  # δφ_y in deg
    assert half == pytest.approx(2 * np.degrees(cols["sigma_ry"][k]))
    _, sig = FR.euler_sigma(np.column_stack([cols[c] for c in FR.QUAT]), cov)
    centre, half = _band_at(figs["orientation"].axes[2], tk)  # yaw in deg
    assert centre == pytest.approx(np.degrees(0.5 * tk), abs=0.5) and half == pytest.approx(2 * np.degrees(sig[k, 2]))
    _, half = _band_at(figs["angular_velocity"].axes[0], tk)
    assert half == pytest.approx(2 * np.degrees(cols["sigma_wx"][k]))


@pytest.fixture(scope="module")
def planar_log(tmp_path_factory):
    return planar_line(tmp_path_factory.mktemp("planar"), slice(150, 220))


def _estimate(log: Path, out: Path, *args: str) -> str:
    res = CliRunner().invoke(cli, ["estimate", str(log), "--robot", str(PLANAR), "-o", str(out), *args],
                             catch_exceptions=False)
    assert res.exit_code == 0, res.output
    return res.output


@pytest.fixture(scope="module")
def planar_run(planar_log, tmp_path_factory):
    """(OUTDIR, its CLI output) of a planar rigid run with the RTS smoother, figures on."""
    out = tmp_path_factory.mktemp("run") / "out"
    return out, _estimate(planar_log, out, "--smoother", "rts")


def test_no_figures_writes_none(planar_log, tmp_path):
    out = tmp_path / "out"
    output = _estimate(planar_log, out, "--no-figures")
    assert not (out / "figures").exists() and "figures/" not in output


def test_rigid_estimate_writes_its_figures(planar_run):
    out, output = planar_run
    assert "figures/" in output
    pngs = {p.name: p.stat().st_size for p in (out / "figures").iterdir()}
    assert set(pngs) == {f"{s}.png" for s in ("positions", "orientation", "errors", "velocities", "angular_velocity")}
    assert all(size > 10_000 for size in pngs.values())
    assert all(p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" for p in (out / "figures").iterdir())


def _report_json(*run_dirs: Path, tmp: Path) -> dict[str, dict]:
    """`cdpr report --format json` of run directories: its tables by key."""
    import json

    out = tmp / "report.json"
    res = CliRunner().invoke(cli, ["report", *map(str, run_dirs), "--format", "json", "-o", str(out)],
                             catch_exceptions=False)
    assert res.exit_code == 0, res.output
    return {t["key"]: t for t in json.loads(out.read_text())["tables"]}


def _cell(table: dict, key: str, axis: str = "") -> list:
    rows = [r for r in table["rows"] if r["key"] == key and r["axis"] == axis]
    assert len(rows) == 1, (key, axis, [r["key"] for r in table["rows"]])
    return rows[0]["values"]


def test_report_shows_the_orientation_blocks(planar_run, tmp_path):
    import json

    out, _ = planar_run
    m = json.loads((out / "metrics.json").read_text())
    tabs = _report_json(out, tmp=tmp_path)
    ori, ang = tabs["orientation"], tabs["angular_velocity"]
    # a planar platform's δφ and ω_z are the z rows; its x and y rows are left out
    assert _cell(ori, "rms_z", "z") == [pytest.approx(m["orientation_error"]["rms"]["phi"])]
    assert _cell(ori, "fk_max_z", "z") == [pytest.approx(m["fk_orientation_error"]["max"]["phi"])]
    assert _cell(ori, "smoothed_rms_z", "z") == [pytest.approx(m["smoothed"]["orientation_error"]["rms"]["phi"])]
    assert _cell(ori, "angle_rms") == [pytest.approx(m["orientation_error"]["angle_rms"])]
    assert _cell(ori, "ape_rotation_rmse") == [pytest.approx(m["ape"]["rotation_angle_deg"]["rmse"])]
    assert _cell(ori, "coverage_2sigma_z", "z") == [pytest.approx(m["consistency"]["orientation"]["coverage_2sigma"]
                                                                   ["phi"])]
    assert _cell(ori, "nees") == [pytest.approx(m["consistency"]["orientation"]["nees"]["mean"])]
    assert not [r for r in ori["rows"] if r["axis"] in ("x", "y")]
    assert _cell(ang, "rms_z", "z") == [pytest.approx(m["angular_velocity_error"]["rms"]["wz"])]
    assert _cell(ang, "smoothed_nees") == [pytest.approx(m["smoothed"]["consistency"]["angular_velocity"]["nees"]
                                                         ["mean"])]


def test_report_tables_of_spatial_and_point_mass_runs():
    from cdpr_cli.report.tables import build_document

    base = {"filter": "ekf-uk", "sensors": [1, 2], "log": "a.mcap", "reference": "truth", "n_samples": 10,
            "dt": 0.005}
    spatial = {**base, "platform": "spatial",
               "orientation_error": {"rms": {"rx": 1e-3, "ry": 2e-3, "rz": 3e-3}, "max": {"rx": 4e-3, "ry": 5e-3,
                                                                                       "rz": 6e-3},
                                     "angle_rms": 7e-3, "angle_max": 8e-3},
               "angular_velocity_error": {"rms": {"wx": 0.1, "wy": 0.2, "wz": 0.3}, "max": {"wx": 1, "wy": 2, "wz": 3}}}
    doc = build_document(["rigid", "point mass"], [spatial, base])
    tabs = {t.key: t for t in doc.tables}
    rows = {(r.key, r.axis): r.values for r in tabs["orientation"].rows}
    assert rows[("rms_y", "y")] == (2e-3, None) and rows[("max_z", "z")] == (6e-3, None)
    assert rows[("angle_max", "")] == (8e-3, None)
    assert {(r.key, r.axis): r.values for r in tabs["angular_velocity"].rows}[("rms_x", "x")] == (0.1, None)
    assert "orientation" not in {t.key for t in build_document(["point mass"], [base]).tables}


def test_report_figures_of_a_planar_run(planar_run, tmp_path):
    """A planar platform has no z: `cdpr report --figures` draws its x and y errors and leaves z empty."""
    out, _ = planar_run
    res = CliRunner().invoke(cli, ["report", str(out), "--figures", str(tmp_path / "figs"), "-o",
                                   str(tmp_path / "r.md")], catch_exceptions=False)
    assert res.exit_code == 0, res.output
    assert (tmp_path / "figs" / "errors_position.png").stat().st_size > 10_000
    assert "## Orientation error against the truth" in (tmp_path / "r.md").read_text()


def test_mcap_scene_draws_the_platform_and_its_cables(planar_run):
    """estimate.mcap's /cdpr/tf carries the estimated pose (the planar turn φ about z) and /cdpr/scene's cables end
    at the attachment points p + R(φ) a_i, each frame checked against estimate.csv."""
    import pandas as pd
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    from cdpr_cli.jobs.estimate import rigid_robot
    from cdpr_cli.report.foxglove_scene import DisplayClock

    out, _ = planar_run
    robot = rigid_robot(str(PLANAR))
    tab = pd.read_csv(out / "estimate.csv", comment="#")
    rows = DisplayClock(float(tab["t"].iloc[0])).pick(tab["t"].to_numpy())
    msgs: dict[str, list] = {}
    with open(out / "estimate.mcap", "rb") as fh:
        for _, ch, _, dec in make_reader(fh, decoder_factories=[DecoderFactory()]).iter_decoded_messages(
                topics=["/cdpr/tf", "/cdpr/scene"]):
            msgs.setdefault(ch.topic, []).append(dec)
    tf, scene = msgs["/cdpr/tf"], msgs["/cdpr/scene"]
    assert len(tf) == rows.size > 10
    x, y, phi = (tab[c].to_numpy()[rows] for c in ("x", "y", "phi"))
    got = np.array([[m.translation.x, m.translation.y, m.translation.z, m.rotation.z, m.rotation.w] for m in tf])
    assert np.allclose(got, np.column_stack([x, y, 0 * x, np.sin(phi / 2), np.cos(phi / 2)]), atol=1e-12)
    body = [e for m in scene for e in m.entities if e.id == "platform"]
    assert len(body) == 1 and body[0].frame_locked
    a = robot.platform.attachments
    assert np.allclose([[s.pose.position.x, s.pose.position.y] for s in body[0].spheres], a)
    cables = [e.lines[0] for m in scene for e in m.entities if e.id == "robot"]
    assert len(cables) == rows.size
    n = robot.n
    c, s = np.cos(phi), np.sin(phi)
    want = np.stack([x[:, None] + c[:, None] * a[:, 0] - s[:, None] * a[:, 1],
                     y[:, None] + s[:, None] * a[:, 0] + c[:, None] * a[:, 1]], axis=2)  # (frames, n, 2)
    ends = np.array([[[p.x, p.y] for p in ln.points[n:]] for ln in cables])
    assert np.allclose(ends, want, atol=1e-9)
    exits = np.array([[p.x, p.y] for p in cables[0].points[:n]])
    assert np.allclose(exits, robot.exits) and list(cables[0].indices) == [i for k in range(n) for i in (k, n + k)]


def test_unwrap_keeps_the_samples_after_a_missing_pose():
    phi = np.array([[3.1], [np.nan], [-3.1], [-3.0]])  # φ crosses ±π; the FK misses one pose
    assert np.allclose(FR.unwrap(phi)[[0, 2, 3], 0], [3.1, 2 * np.pi - 3.1, 2 * np.pi - 3.0])
    assert np.isnan(FR.unwrap(phi)[1, 0])
