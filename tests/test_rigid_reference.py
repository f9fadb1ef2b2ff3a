"""`cdpr estimate --reference` on a rigid platform (issue 25 item 6): a tracker's poses (TUM, with orientation) on
another clock and in another frame, measured with evo's pose relations — cdpr's APE and RPE equal evo's own
(evo.core.sync, evo.core.metrics) on the reference file and the exported estimate; the pose relations' closed forms;
a reference of positions only refused in one line."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from test_estimate_rigid import CASES, _log

from cdpr_cli.cli import cli
from cdpr_cli.core.evaluation import pose_relations as PR
from cdpr_cli.core.mechanics import rigid as rg
from cdpr_cli.ingest import read_log, write_log
from cdpr_cli.schemas_util import validate

CIRCLE = slice(395, 500)  # the circle from rest: a motion that fixes the frame's rotation (the line does not)
EVO_MISSING = "evo is in the test extra (pip install -e '.[test]') on Python >= 3.11, which evo needs"
OFFSET = 0.0123  # s, the tracker's clock ahead of the log's
RATE = 100.0  # Hz, the tracker's (the log's is 200 Hz)
PHASE = 0.0021  # s, the tracker's samples off the log's grid
DELTA_FRAMES = 10  # RPE over 10 tracker samples (--delta 0.1 s)
AXIS, ANGLE_DEG = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8]), 3.0
R_FRAME = rg.quat_to_matrix(np.r_[math.cos(math.radians(ANGLE_DEG) / 2), math.sin(math.radians(ANGLE_DEG) / 2) * AXIS])
T_FRAME = np.array([0.12, -0.05, 0.2])
NOISE_P, NOISE_R = 100e-6, 1e-3  # m, rad: the tracker's noise


def _matrix_to_quat(R: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(R).as_quat()[:, [3, 0, 1, 2]]


def _tracker(log, path: Path) -> Path:
    """The log's truth at 100 Hz (positions linear, orientations slerped), in the tracker's frame
    (p ↦ R p + t, R_i ↦ R R_i) with noise, stamped on its clock (OFFSET ahead)."""
    s = np.arange(log.t[0] + PHASE, log.t[-1], 1.0 / RATE)
    k = np.clip(np.searchsorted(log.t, s) - 1, 0, log.t.size - 2)
    w = (s - log.t[k]) / (log.t[k + 1] - log.t[k])
    tr = log.truth
    p = tr.p[k] + w[:, None] * (tr.p[k + 1] - tr.p[k])
    q = PR.slerp(tr.quaternion[k], tr.quaternion[k + 1], w)
    rng = np.random.default_rng(5)
    p = p @ R_FRAME.T + T_FRAME + rng.normal(scale=NOISE_P, size=p.shape)
    small = np.column_stack([np.ones(s.size), rng.normal(scale=NOISE_R / 2, size=(s.size, 3))])  # ~1 mrad turns
    R = rg.quat_to_matrix(PR.unit(small)) @ R_FRAME @ rg.quat_to_matrix(q)
    qt = _matrix_to_quat(R)
    with open(path, "w") as fh:
        fh.write("# t x y z qx qy qz qw\n")
        for i in range(s.size):
            fh.write(" ".join(repr(float(v)) for v in (s[i] + OFFSET, *p[i], *qt[i, 1:], qt[i, 0])) + "\n")
    return path


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    d = tmp_path_factory.mktemp("rigidref")
    _log(d, "spatial")  # (and its whole simulation, full.mcap: rest, a line, rest, a circle)
    log_path = d / "circle.mcap"
    write_log(read_log(d / "full.mcap").slice(CIRCLE), log_path)
    log = read_log(log_path)
    ref = _tracker(log, d / "tracker.tum")
    out = d / "out"
    res = CliRunner().invoke(cli, ["estimate", str(log_path), "--robot", str(CASES["spatial"][0]), "--reference",
                                   str(ref), "--t-offset", str(OFFSET), "--align", "--delta",
                                   str(DELTA_FRAMES / RATE), "-o", str(out)], catch_exceptions=False)
    assert res.exit_code == 0, res.output
    return log_path, ref, out, json.loads((out / "metrics.json").read_text()), res.output


def _evo(ref_file: Path, est_file: Path, offset: float, interpolate: bool) -> dict:
    """evo_ape's and evo_rpe's steps: read both TUM files, associate (max_diff 0.01 s), align SE(3), APE and RPE
    (delta in frames, consecutive pairs) for each pose relation, their statistics."""
    from evo.core import metrics, sync
    from evo.core.sync_method import SyncMethod
    from evo.tools import file_interface

    traj_ref = file_interface.read_tum_trajectory_file(str(ref_file))
    traj_est = file_interface.read_tum_trajectory_file(str(est_file))
    kw = {"sync_method": SyncMethod.interpolation} if interpolate else {}
    traj_ref, traj_est = sync.associate_trajectories(traj_ref, traj_est, max_diff=0.01, offset_2=offset, **kw)
    traj_est.align(traj_ref, correct_scale=False)
    out = {}
    for rel in PR.RELATIONS:
        pr = metrics.PoseRelation[rel]
        ape = metrics.APE(pr)
        ape.process_data((traj_ref, traj_est))
        rpe = metrics.RPE(pr, delta=DELTA_FRAMES, delta_unit=metrics.Unit.frames, all_pairs=False)
        rpe.process_data((traj_ref, traj_est))
        out[rel] = (ape.get_all_statistics(), rpe.get_all_statistics(), len(rpe.error))
    return out


@pytest.mark.parametrize("est_file, offset, interpolate", [("estimate.tum", OFFSET, True),
                                                           ("estimate_at_reference.tum", 0.0, False)],
                         ids=["evo-interpolates", "cdpr-pairs"])
def test_pose_ape_and_rpe_equal_evos(run, est_file, offset, interpolate):
    pytest.importorskip("evo", reason=EVO_MISSING)
    _, ref, out, m, _ = run
    r = m["reference_eval"]
    evo = _evo(ref, out / est_file, offset, interpolate)
    for rel, (ape, rpe, n_rpe) in evo.items():
        assert r["pose_rpe"]["n_pairs"] == n_rpe
        for stat in ("rmse", "mean", "median", "std", "min", "max"):
            assert r["pose_ape"][rel][stat] == pytest.approx(ape[stat], rel=1e-6, abs=1e-12), (rel, stat)
            assert r["pose_rpe"][rel][stat] == pytest.approx(rpe[stat], rel=1e-6, abs=1e-12), (rel, stat)


def test_frame_clock_and_errors_recovered(run):
    _, _, _, m, output = run
    validate(m, "metrics", path="metrics.json")
    r = m["reference_eval"]
    assert r["n_matched"] >= 45 and r["n_no_orientation"] == 0
    # the frame from the positions (Umeyama, as evo), to what the filter's mm-level errors on this fast circle allow
    # (measured: 2.78°, 1 cm at the robot's 2.6 m from the tracker's origin)
    assert abs(r["alignment"]["rotation_angle_deg"] - ANGLE_DEG) < 0.5
    assert np.linalg.norm(np.subtract(r["alignment"]["translation"], T_FRAME)) < 0.03
    # the positions' APE is the poses' translation part, no more than the filter's own error against the truth (the
    # alignment absorbs some); the rotation against the tracker is the filter's own orientation error to within the
    # alignment's error and the tracker's 1 mrad noise (measured: 11.6 mrad against 10.1 mrad)
    own_p = math.sqrt(sum(v * v for v in m["position_error"]["rms"].values()))
    assert r["pose_ape"]["translation_part"]["rmse"] == pytest.approx(r["ape"]["rmse"], rel=1e-9)
    assert r["ape"]["rmse"] <= own_p + 3 * NOISE_P
    own_r = m["orientation_error"]["angle_rms"]
    assert abs(r["pose_ape"]["rotation_angle_rad"]["rmse"] - own_r) < 0.005
    assert r["pose_ape"]["rotation_angle_rad"]["rmse"] == pytest.approx(
        math.radians(r["pose_ape"]["rotation_angle_deg"]["rmse"]), rel=1e-12)
    assert "pose APE (evo) RMSE" in output and "pose RPE over 0.1 s" in output


def test_relations_closed_form():
    # a pose error of a known rotation θ about z and a shift d: translation ‖d‖, angle θ, ‖E − I‖_F
    th, d = 0.2, np.array([0.01, -0.02, 0.03])
    q_ref = np.array([[1.0, 0.0, 0.0, 0.0]])
    q_est = np.array([[math.cos(th / 2), 0.0, 0.0, math.sin(th / 2)]])
    E = PR.ape(PR.poses(d[None], q_est), PR.poses(np.zeros((1, 3)), q_ref))
    rel = PR.relations(E)
    assert rel["translation_part"][0] == pytest.approx(np.linalg.norm(d), rel=1e-14)
    assert rel["rotation_angle_rad"][0] == pytest.approx(th, rel=1e-14)
    full = math.sqrt(4 * (1 - math.cos(th)) + float(d @ d))  # ‖R − I‖_F² = 4(1 − cos θ)
    assert rel["full_transformation"][0] == pytest.approx(full, rel=1e-14)


def test_a_reference_of_positions_only_is_refused(run, tmp_path):
    log_path = run[0]
    csv = tmp_path / "points.csv"
    t0 = float(read_log(log_path).t[0])
    csv.write_text("t,x,y,z\n" + "".join(f"{t0 + 0.01 * k},2,1.5,1.25\n" for k in range(40)))
    res = CliRunner().invoke(cli, ["estimate", str(log_path), "--robot", str(CASES["spatial"][0]), "--reference",
                                   str(csv), "-o", str(tmp_path / "o")])
    assert res.exit_code != 0
    assert "needs orientations" in res.output and "Traceback" not in res.output
    assert len(res.output.strip().splitlines()) <= 2


@pytest.mark.parametrize("kind", ["geometry_msgs/msg/PoseStamped", "geometry_msgs/msg/TransformStamped"],
                         ids=["PoseStamped", "TransformStamped"])
def test_a_bag_of_poses_reads_as_the_tum_file(run, tmp_path, kind):
    # the tracker's poses as a ROS 2 topic (its clock absolute): the same positions, orientations and times as
    # the TUM file, so the evaluation above holds for a bag
    from ros2_bags import T0_NS
    from ros2_tracker_bags import write_robot_and_tracker

    from cdpr_cli.ingest.reference import read_reference

    tum = read_reference(run[1])
    ns = T0_NS + np.round(tum.stamps * 1e9).astype(np.int64)
    bag = write_robot_and_tracker(tmp_path / "tracker.mcap", [], ["m1"], np.zeros((0, 1)), np.zeros((0, 1)), ns,
                                  tum.p, kind=kind, ref_q=tum.q)
    ref = read_reference(bag)
    assert ref.kind.startswith("ros2 " + kind.rsplit("/", 1)[1]) and ref.n_samples == tum.n_samples
    assert np.array_equal(ref.p, tum.p) and np.array_equal(ref.q, tum.q)
    assert np.allclose(ref.t, tum.t - tum.t[0], atol=1e-9)
