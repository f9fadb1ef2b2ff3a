"""`cdpr estimate` on rigid-platform robot files (issue 25 item 6), end to end through the CLI on short simulated logs
(200 Hz encoders, no Coulomb friction): the pose with its orientation in estimate.csv, estimate.tum and
estimate.mcap, metrics.json against the truth (and evo's APE of the TUM files equal to cdpr's), the refusals."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from rigid_logs import estimate_metrics

from cdpr_cli.cli import cli
from cdpr_cli.ingest import read_log, write_log
from cdpr_cli.jobs.simulate import SimulateConfig
from cdpr_cli.jobs.simulate import run as simulate
from cdpr_cli.schemas_util import validate

ROBOTS = Path(__file__).resolve().parent / "data" / "robots"
SPATIAL, PLANAR = ROBOTS / "spatial8.toml", ROBOTS / "planar4.toml"
# samples of the main motion kept (the numpy filter costs ~2 ms a step on the spatial frame)
CASES = {"spatial": (SPATIAL, "circle", slice(100, 200)), "planar": (PLANAR, "line", slice(100, 250))}


def _log(tmp: Path, kind: str) -> Path:
    robot, traj, cut = CASES[kind]
    full = tmp / "full.mcap"
    simulate(SimulateConfig(output=str(full), trajectory=traj, robot=str(robot), duration=0.5 if kind == "spatial"
                            else None, rate=200.0, friction=False))
    out = tmp / f"{kind}.mcap"
    write_log(read_log(full).slice(cut), out)
    return out


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    """``logs(kind)``: the short log of a kind, simulated once for the module."""
    made: dict[str, Path] = {}

    def get(kind: str) -> Path:
        if kind not in made:
            made[kind] = _log(tmp_path_factory.mktemp(kind), kind)
        return made[kind]

    return get


@pytest.fixture(scope="module", params=["spatial", "planar"])
def estimated(request, tmp_path_factory, logs):
    kind = request.param
    log = logs(kind)
    out = tmp_path_factory.mktemp(f"{kind}-out") / "out"
    res = CliRunner().invoke(cli, ["estimate", str(log), "--robot", str(CASES[kind][0]), "--smoother", "rts",
                                   "--export-tum", "-o", str(out)], catch_exceptions=False)
    assert res.exit_code == 0, res.output
    return kind, log, out, res.output


def _table(out: Path) -> dict[str, np.ndarray]:
    import pyarrow.csv as pacsv

    with open(out / "estimate.csv", "rb") as fh:
        text = b"".join(line for line in fh if not line.startswith(b"#"))
    import io

    t = pacsv.read_csv(io.BytesIO(text))
    return {k: t[k].to_numpy(zero_copy_only=False) for k in t.column_names}


def test_columns_named_and_finite(estimated):
    kind, _, out, output = estimated
    cols = _table(out)
    rot = ["qw", "qx", "qy", "qz"] if kind == "spatial" else ["phi"]
    pos = ["x", "y", "z"] if kind == "spatial" else ["x", "y"]
    w = ["wx", "wy", "wz"] if kind == "spatial" else ["wz"]
    tangent = ["rx", "ry", "rz"] if kind == "spatial" else ["phi"]
    want = (pos + rot + [f"v{a}" for a in pos] + w + [f"sigma_{a}" for a in pos + tangent] +
            [f"sigma_v{a}" for a in pos] + [f"sigma_{a}" for a in w])
    want += ([f"smoothed_{c}" for c in want] + [f"ref_{c}" for c in pos + rot] + [f"fk_{c}" for c in pos + rot + w]
             + ["nees_p", "nees_r", "nees_v", "nees_w"])
    assert set(want) <= set(cols), sorted(set(want) - set(cols))
    for c in want:
        assert np.isfinite(cols[c][1:]).all(), c  # (a NEES needs the first correction)
    if kind == "spatial":
        q = np.column_stack([cols[c] for c in rot])
        np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-12)
    assert f"on a {kind} rigid platform" in output and "orientation RMS [rad]" in output


def test_orientation_error_small_and_coverage_sane(estimated):
    kind, _, out, _ = estimated
    m = json.loads((out / "metrics.json").read_text())
    validate(m, "metrics", path="metrics.json")
    assert m["platform"] == kind and m["reference"] == "truth" and m["filter"] == "ekf-uk"
    o = m["orientation_error"]
    # a 600 count/rev encoder: the all-cable FK is within 1.6 mrad RMS; the filter below it, the smoother lower still
    assert o["angle_rms"] < 1.5e-3 and o["angle_max"] < 5e-3
    assert o["angle_rms"] < m["fk_orientation_error"]["angle_rms"]
    assert m["smoothed"]["orientation_error"]["angle_rms"] < o["angle_rms"]
    for a in ("x", "y"):
        assert m["position_error"]["rms"][a] < m["fk_position_error"]["rms"][a] < 2e-4
        assert m["velocity_error"]["rms"][a] < m["fk_velocity_error"]["rms"][a]
    for a, v in m["angular_velocity_error"]["rms"].items():  # the FK derivative lags by its low-pass
        assert v < m["fk_angular_velocity_error"]["rms"][a]
    for block in ("position", "orientation", "velocity", "angular_velocity"):
        c = m["consistency"][block]
        assert all(0.7 <= v <= 1.0 for v in c["coverage_2sigma"].values() if v is not None), (block, c)
        assert 0.3 < c["nees"]["mean"] / c["nees"]["dof"] < 2.0, (block, c["nees"])
    assert m["verdict"]["sigma"] in ("honest", "conservative") and m["verdict"]["k"] > 0.3
    # cdpr's own rotation angle: the norm of its per-axis errors
    cols = _table(out)
    assert m["ape"]["rotation_angle_deg"]["max"] == pytest.approx(np.degrees(o["angle_max"]), rel=1e-9)
    assert cols["t"].size == m["n_samples"]


def _tum(path: Path) -> np.ndarray:
    return np.loadtxt(path, comments="#")


def test_tum_quaternion_is_the_estimates(estimated):
    kind, _, out, _ = estimated
    cols, tum = _table(out), _tum(out / "estimate.tum")
    np.testing.assert_array_equal(tum[:, 0], cols["t"])
    if kind == "spatial":
        np.testing.assert_array_equal(tum[:, 1:4], np.column_stack([cols["x"], cols["y"], cols["z"]]))
        np.testing.assert_array_equal(tum[:, 4:8], np.column_stack([cols[c] for c in ("qx", "qy", "qz", "qw")]))
    else:
        np.testing.assert_array_equal(tum[:, 3], 0.0)
        np.testing.assert_allclose(2 * np.arctan2(tum[:, 6], tum[:, 7]), cols["phi"], atol=1e-15)


def test_mcap_pose_carries_the_orientation(estimated):
    kind, _, out, _ = estimated
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    with open(out / "estimate.mcap", "rb") as fh:
        poses = [(msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec, msg.pose) for _, ch, _, msg in
                 make_reader(fh, decoder_factories=[DecoderFactory()]).iter_decoded_messages(topics=["/cdpr/pose"])]
    cols = _table(out)
    assert len(poses) >= 3
    ns, pose = poses[1]
    k = int(np.argmin(np.abs(cols["t"] * 1e9 - ns)))
    q = pose.orientation
    if kind == "spatial":
        assert [q.w, q.x, q.y, q.z] == [cols[c][k] for c in ("qw", "qx", "qy", "qz")]
    else:
        assert 2 * np.arctan2(q.z, q.w) == pytest.approx(cols["phi"][k], abs=1e-15)


def test_evo_ape_equals_cdprs(estimated, tmp_path):
    """evo's APE (full transformation, rotation angle in degrees) on cdpr's estimate.tum and the truth's TUM file
    (written here from the log) equals metrics.json's ``ape``."""
    pytest.importorskip("evo")
    from evo.core import metrics as em
    from evo.core import sync
    from evo.tools import file_interface

    from cdpr_cli.report.tum import write_tum

    kind, log_path, out, _ = estimated
    log = read_log(log_path)
    truth = tmp_path / "truth.tum"
    write_tum(truth, log.t, log.truth.p, log.truth.quaternion)
    m = json.loads((out / "metrics.json").read_text())
    ref = file_interface.read_tum_trajectory_file(str(truth))
    est = file_interface.read_tum_trajectory_file(str(out / "estimate.tum"))
    ref, est = sync.associate_trajectories(ref, est)
    assert est.num_poses == m["n_samples"]
    for rel, key in ((em.PoseRelation.full_transformation, "full_transformation"),
                     (em.PoseRelation.rotation_angle_deg, "rotation_angle_deg")):
        ape = em.APE(rel)
        ape.process_data((ref, est))
        got = ape.get_all_statistics()
        for stat in ("rmse", "mean", "median", "std", "min", "max"):
            assert got[stat] == pytest.approx(m["ape"][key][stat], rel=1e-6, abs=1e-12), (key, stat)


@pytest.fixture(scope="module")
def planar_log(logs):
    return logs("planar")


def test_the_penalty_formulation_matches_udwadia_kalaba(planar_log, tmp_path):
    """EKF-P with the rigid default stabilisation (ξ = 1, ω = rate/2): the same estimate as EKF-UK to well within
    its σ (measured equal to the printed digits in tests/test_rigid_ekf.py)."""
    m = {}
    for f in ("ekf-p", "ekf-uk"):
        m[f] = estimate_metrics(planar_log, PLANAR, tmp_path / f, "--filter", f)
    for block in ("position_error", "orientation_error"):
        a, b = m["ekf-p"][block]["rms"], m["ekf-uk"][block]["rms"]
        for axis in (k for k in a if a[k] is not None):
            assert abs(a[axis] - b[axis]) <= 0.1 * b[axis] + 1e-6, (block, axis, a, b)


def _metrics(log: Path, out: Path, *args: str) -> dict:
    return estimate_metrics(log, PLANAR, out, *args)


@pytest.fixture(scope="module")
def ekf_smoothed(planar_log, tmp_path_factory) -> dict:
    """metrics.json of EKF-UK with the RTS smoother on the planar log."""
    return _metrics(planar_log, tmp_path_factory.mktemp("ekf") / "out", "--filter", "ekf-uk", "--smoother", "rts")


@pytest.mark.parametrize("f", ["ukf-uk", "ukf-ukp", "ukf-p"])
def test_the_unscented_filter_and_smoother_match_the_ekf(planar_log, ekf_smoothed, tmp_path, f):
    """`--filter ukf-* --smoother rts` on a rigid robot file: the unscented filter and smoother's errors within 5 % of
    the EKF-UK's on every axis (measured equal to 4 digits, benchmarks/rigid_cases.py), the same 2σ coverage to 0.05,
    the smoother's below the filter's."""
    m = _metrics(planar_log, tmp_path / f, "--filter", f, "--smoother", "rts")
    assert m["filter"] == f and m["smoother"] == "rts"
    for src, ref in ((m, ekf_smoothed), (m["smoothed"], ekf_smoothed["smoothed"])):
        for block in ("position_error", "orientation_error", "velocity_error", "angular_velocity_error"):
            a, b = src[block]["rms"], ref[block]["rms"]
            for axis in (k for k in a if a[k] is not None):
                assert abs(a[axis] - b[axis]) <= 0.05 * b[axis], (block, axis, a, b)
                if block in ("position_error", "orientation_error"):
                    assert m["smoothed"][block]["rms"][axis] < m[block]["rms"][axis], (block, axis)
        for block, c in src["consistency"].items():
            for axis, v in c["coverage_2sigma"].items():
                if v is not None:
                    assert abs(v - ref["consistency"][block]["coverage_2sigma"][axis]) <= 0.05, (block, axis)


@pytest.mark.parametrize("args, expect", [
    (["--engine", "compiled", "--filter", "ukf-uk"], "--engine: the rigid-platform UKF-UK has no compiled kernels"),
    (["--open-loop"], "--open-loop: not available on a rigid platform"),
    (["--tuning", "paper"], "--tuning: tuning 'paper' gives point-mass Q and R blocks"),
])
def test_estimate_refuses_in_one_line(planar_log, tmp_path, args, expect):
    res = CliRunner().invoke(cli, ["estimate", str(planar_log), "--robot", str(PLANAR), *args,
                                   "-o", str(tmp_path / "o")])
    assert res.exit_code != 0 and expect in res.output and res.output.count("\n") == 1, res.output
    assert not (tmp_path / "o").exists()


def test_compiled_without_numba_is_refused_in_one_line(planar_log, tmp_path, monkeypatch):
    from cdpr_cli.core.estimators import ekf_fast

    monkeypatch.setattr(ekf_fast, "available", lambda: False)
    res = CliRunner().invoke(cli, ["estimate", str(planar_log), "--robot", str(PLANAR), "--engine", "compiled",
                                   "-o", str(tmp_path / "o")])
    assert res.exit_code == 2 and res.output.count("\n") == 1, res.output
    assert "--engine: the compiled filter needs numba" in res.output and "pip install numba" in res.output
    assert not (tmp_path / "o").exists()


def test_tune_refuses_a_rigid_log_on_a_point_mass_robot_in_one_line(planar_log, tmp_path):
    """(with the rigid robot file it fits the rigid filter: tests/test_tune_rigid.py)"""
    res = CliRunner().invoke(cli, ["tune", str(planar_log), "-o", str(tmp_path / "t.toml")])
    assert res.exit_code != 0 and res.output.count("\n") == 1, res.output
    assert "rigid platform" in res.output


def test_a_log_without_truth_is_measured_against_the_fk(planar_log, tmp_path):
    """No truth: errors against the all-cable FK (``fk-all``), the verdict from the NIS; EKF-UKP, three of the four
    motors, the Parquet table."""
    from dataclasses import replace

    import pyarrow.parquet as pq

    bare = tmp_path / "bare.mcap"
    write_log(replace(read_log(planar_log), truth=None), bare)
    out = tmp_path / "o"
    res = CliRunner().invoke(cli, ["estimate", str(bare), "--robot", str(PLANAR), "--filter", "ekf-ukp", "--sensors",
                                   "1,2,3", "--format", "parquet", "-o", str(out)], catch_exceptions=False)
    assert res.exit_code == 0, res.output
    m = json.loads((out / "metrics.json").read_text())
    validate(m, "metrics", path="metrics.json")
    assert m["reference"] == "fk-all" and m["sensors"] == [1, 2, 3] and m["verdict"]["basis"] == "nis"
    assert "consistency" not in m and "ape" not in m
    assert m["orientation_error"]["angle_rms"] < 3e-3  # the filter's difference from the FK: both within ~1.5 mrad
    cols = pq.read_table(out / "estimate.parquet").column_names
    assert {"phi", "sigma_phi", "fk_phi", "wz"} <= set(cols) and not any(c.startswith("ref_") for c in cols)


def test_a_log_whose_covariances_exceed_the_memory_is_refused_before_filtering(logs, tmp_path):
    """The rigid filter holds every sample's covariance (and the smoother three more): beyond the budget
    (``--max-memory``, else the machine's free memory) the run is refused in one line with the size and what to do,
    not killed minutes in; the same log within it runs."""
    log = logs("spatial")  # 100 samples: ~0.7 MiB of covariances filtered, ~5.7 MiB smoothed
    args = ["estimate", str(log), "--robot", str(SPATIAL), "--max-memory", "2M", "--no-figures"]
    res = CliRunner().invoke(cli, [*args, "--smoother", "rts", "-o", str(tmp_path / "o")])
    assert res.exit_code != 0 and res.output.count("\n") == 1, res.output
    assert "100 samples" in res.output and "5.68 MiB" in res.output and "the 2 MiB budget" in res.output
    assert "without --smoother rts" in res.output
    assert str(log) in res.output and not (tmp_path / "o").exists()
    res = CliRunner().invoke(cli, [*args, "-o", str(tmp_path / "ok")])
    assert res.exit_code == 0 and (tmp_path / "ok" / "metrics.json").exists(), res.output


def test_an_over_confident_verdict_names_the_uncompensated_friction_first():
    """σ too small while the robot file's Coulomb friction is left out of the model: the advice names
    --friction-comp coulomb before the tuning fit (on a simulated planar log it takes position RMS 1.8 → 0.07 mm);
    not when it is compensated, stated nowhere, or σ is conservative."""
    from cdpr_cli.jobs.estimate_config import EstimateConfig
    from cdpr_cli.jobs.estimate_rigid import _rigid_advice, friction_left_out
    from cdpr_cli.rigid_config import load_any_robot

    over, cons = {"sigma": "over-confident", "advice": ""}, {"sigma": "conservative", "advice": ""}
    advice = _rigid_advice(over, 0.18)["advice"]
    assert advice.startswith("σ is too small for the errors: the robot file states Coulomb friction (up to 0.18 N m)")
    assert "--friction-comp coulomb subtracts it" in advice and "cdpr tune" in advice
    assert "--friction-comp" not in _rigid_advice(over, 0.0)["advice"]
    assert "--friction-comp" not in _rigid_advice(cons, 0.18)["advice"]
    robot = load_any_robot(PLANAR)
    assert friction_left_out(EstimateConfig(log="a.mcap", robot=str(PLANAR)), robot) == pytest.approx(0.18)
    assert friction_left_out(EstimateConfig(log="a.mcap", robot=str(PLANAR), friction_comp="coulomb"), robot) == 0.0
