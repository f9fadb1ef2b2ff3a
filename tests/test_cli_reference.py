"""`cdpr estimate --reference`: a tracker's trajectory with its own rate, clock and frame, measured as evo does.

One simulated log (circle, resolvers, 1 kHz, EKF-UK: µm-level estimate) and references made from its truth.
"""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from ros2_bags import T0_NS
from ros2_tracker_bags import write_robot_and_tracker

from cdpr_cli.cli import cli
from cdpr_cli.ingest import read_log
from cdpr_cli.ingest.csv_text import exact_float_kw

EVO_MISSING = "evo is in the test extra (pip install -e '.[test]') on Python >= 3.11, which evo needs"

OFFSET = 0.0123  # s, the tracker's clock ahead of the log's
NOISE = 50e-6  # m, 1σ per axis


def invoke(*args):
    return CliRunner().invoke(cli, list(map(str, args)))


def rotation(axis, deg: float) -> np.ndarray:
    a = np.asarray(axis, dtype=float) / np.linalg.norm(axis)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    th = math.radians(deg)
    return np.eye(3) + math.sin(th) * K + (1 - math.cos(th)) * K @ K


R_TRUE = rotation([0.3, -0.5, 0.8], 3.0)
T_TRUE = 0.2 * np.array([0.12, -0.1, 0.12]) / np.linalg.norm([0.12, -0.1, 0.12])  # 0.2 m


@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    d = tmp_path_factory.mktemp("refsim")
    log_path = d / "circle.csv"
    res = invoke("simulate", "-o", log_path, "--trajectory", "circle", "--sensor", "resolver", "--duration", "3",
                 "--seed", "3")
    assert res.exit_code == 0, res.output
    return log_path, read_log(log_path)


def tracker(log, *, rate=100.0, phase=0.0037, R=R_TRUE, t=T_TRUE, noise=NOISE, seed=7):
    """True times s (log clock) and tracker positions R p(s) + t + noise, p the truth interpolated."""
    s = np.arange(phase, log.t[-1], 1.0 / rate)
    p = np.column_stack([np.interp(s, log.t, log.truth.p[:, j]) for j in range(3)])
    return s, p @ np.asarray(R).T + t + np.random.default_rng(seed).normal(scale=noise, size=p.shape)


def write_csv(path: Path, stamps, p, header="t,x,y,z") -> Path:
    with open(path, "w") as fh:
        fh.write(header + "\n")
        for k in range(len(stamps)):
            fh.write(",".join(repr(float(v)) for v in (stamps[k], *p[k])) + "\n")
    return path


def write_tum(path: Path, stamps, p) -> Path:
    with open(path, "w") as fh:
        fh.write("# t x y z qx qy qz qw\n")
        for k in range(len(stamps)):
            fh.write(" ".join(repr(float(v)) for v in (stamps[k], *p[k], 0.0, 0.0, 0.0, 1.0)) + "\n")
    return path


def estimate(log_path, out, *extra):
    # the paper tuning, as these offsets and frames were measured with (the default sensors tuning moves them
    # within the evaluation's own accuracy, e.g. a 3° rotation recovered as 2.993°)
    res = invoke("estimate", log_path, "--filter", "ekf-uk", "--tuning", "paper", "-o", out, "--no-figures", *extra)
    return res, (json.loads((out / "metrics.json").read_text()) if res.exit_code == 0 else None)


def one_error_line(res, *needles):
    assert res.exit_code == 2, res.output
    lines = [ln for ln in res.stderr.splitlines() if ln.strip() and not ln.startswith("Warning")]
    err = [ln for ln in lines if ln.startswith("cdpr: error:")]
    assert len(err) == 1 and "Traceback" not in res.output, res.stderr
    for n in needles:
        assert n in err[0], err[0]
    return err[0]


# ------------------------------------------------------------------------------------------- Done when

def test_sync_and_align_recover_offset_and_transform(sim, tmp_path):
    """100 Hz, 12.3 ms ahead, 3° and 0.2 m away, 50 µm noise: --sync auto --align finds them all."""
    log_path, log = sim
    s, p = tracker(log)
    ref = write_csv(tmp_path / "tracker.csv", s + OFFSET, p)
    res, m = estimate(log_path, tmp_path / "out", "--reference", ref, "--sync", "auto", "--align")
    assert res.exit_code == 0, res.output
    r = m["reference_eval"]
    assert abs(r["t_offset"] - OFFSET) < 0.5e-3  # measured: 0.4 µs
    assert r["sync"]["correlation"] > 0.99
    Rf, tf = np.array(r["alignment"]["rotation"]), np.array(r["alignment"]["translation"])
    angle = math.degrees(math.acos(min(1.0, (np.trace(Rf.T @ R_TRUE) - 1) / 2)))
    assert angle < 0.01  # measured: 0.0008°
    assert np.max(np.abs(tf - T_TRUE)) < 1e-4  # measured: 0.018 mm
    assert r["alignment"]["scale"] == 1.0 and abs(r["alignment"]["rotation_angle_deg"] - 3.0) < 0.01
    assert r["n_matched"] >= len(s) - 2 and r["n_skipped"] == 0
    # the position metrics are those against the in-log truth, plus the tracker's noise
    truth_rms = np.array([m["position_error"]["rms"][a] for a in "xyz"])
    ref_rms = np.array([r["position_error"]["rms"][a] for a in "xyz"])
    expected = np.sqrt(truth_rms ** 2 + NOISE ** 2)
    np.testing.assert_allclose(ref_rms, expected, rtol=0.1)
    assert r["ape"]["rmse"] == pytest.approx(math.sqrt(np.sum(expected ** 2)), rel=0.1)
    assert set(r["ape"]) == {"rmse", "mean", "median", "std", "min", "max"}
    assert r["rpe"]["n_pairs"] >= 2 and r["rpe"]["rmse"] < 5 * NOISE
    assert re.search(r"clock offset 12\.\d+ ms \(--sync auto", res.stdout), res.stdout
    assert "APE [m]: rmse" in res.stdout and "rotation 3" in res.stdout and "estimate.tum" in res.stdout
    assert (tmp_path / "out" / "estimate.tum").is_file() and (tmp_path / "out" / "estimate_at_reference.tum").is_file()


def test_a_given_offset_is_used_and_unaligned_in_the_robot_frame(sim, tmp_path):
    log_path, log = sim
    s, p = tracker(log, R=np.eye(3), t=np.zeros(3))
    ref = write_tum(tmp_path / "tracker.tum", s + OFFSET, p)
    res, m = estimate(log_path, tmp_path / "out", "--reference", ref, "--t-offset", OFFSET, "--delta", "0.5")
    assert res.exit_code == 0, res.output
    r = m["reference_eval"]
    assert r["t_offset"] == OFFSET and r["alignment"] is None and r["sync"] is None and r["kind"] == "tum"
    truth_rms = np.array([m["position_error"]["rms"][a] for a in "xyz"])
    np.testing.assert_allclose([r["position_error"]["rms"][a] for a in "xyz"], np.sqrt(truth_rms ** 2 + NOISE ** 2),
                               rtol=0.1)
    assert r["rpe"]["delta_s"] == 0.5 and r["rpe"]["n_pairs"] >= 5
    # without the offset the same file is 12 ms off: errors of v·12 ms, centimetres on this circle
    res, m0 = estimate(log_path, tmp_path / "out0", "--reference", ref)
    assert res.exit_code == 0, res.output
    assert m0["reference_eval"]["ape"]["rmse"] > 50 * r["ape"]["rmse"]


def test_reference_velocity_from_the_file_or_differentiated(sim, tmp_path):
    log_path, log = sim
    s = log.t[::10]
    p, v = log.truth.p[::10], log.truth.v[::10]
    both = np.column_stack([p, v])
    ref = write_csv(tmp_path / "pv.csv", s, both, header="t,x,y,z,vx,vy,vz")
    res, m = estimate(log_path, tmp_path / "out", "--reference", ref)
    assert res.exit_code == 0, res.output
    r = m["reference_eval"]
    assert r["velocity_source"] == "file"
    # the reference is the truth itself at every 10th sample: the same errors as against the in-log truth
    for a in "xyz":
        assert r["velocity_error"]["rms"][a] == pytest.approx(m["velocity_error"]["rms"][a], rel=0.05)
        assert r["position_error"]["rms"][a] == pytest.approx(m["position_error"]["rms"][a], rel=0.05)
    ref2 = write_csv(tmp_path / "p.csv", s, p)
    res, m2 = estimate(log_path, tmp_path / "out2", "--reference", ref2)
    assert res.exit_code == 0 and m2["reference_eval"]["velocity_source"].startswith("differentiated, 15 Hz")


# --------------------------------------------------------------------------------------- evo's own APE

def _evo_ape(ref_file: Path, est_file: Path, align: bool, max_diff: float = 0.01, offset: float = 0.0,
             interpolate: bool = False) -> float:
    """evo_ape's steps (main_ape.py): read, associate, align, APE translation_part, rmse."""
    from evo.core import metrics, sync
    from evo.tools import file_interface

    traj_ref = file_interface.read_tum_trajectory_file(str(ref_file))
    traj_est = file_interface.read_tum_trajectory_file(str(est_file))
    kw = {}
    if interpolate:
        from evo.core.sync_method import SyncMethod

        kw["sync_method"] = SyncMethod.interpolation
    traj_ref, traj_est = sync.associate_trajectories(traj_ref, traj_est, max_diff=max_diff, offset_2=offset, **kw)
    if align:
        traj_est.align(traj_ref, correct_scale=False)
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((traj_ref, traj_est))
    return float(ape.get_statistic(metrics.StatisticsType.rmse))


@pytest.mark.parametrize("align", [False, True], ids=["unaligned", "aligned"])
def test_evo_on_the_exported_estimate_gives_the_same_ape(sim, tmp_path, align):
    pytest.importorskip("evo", reason=EVO_MISSING)
    log_path, log = sim
    # a tracker on the log's clock and sample grid (every 10th sample): evo's nearest-sample association
    # pairs exactly the samples cdpr does, on the full estimate.tum
    s = log.t[::10]
    R, t = (R_TRUE, T_TRUE) if align else (np.eye(3), np.zeros(3))
    p = log.truth.p[::10] @ R.T + t + np.random.default_rng(2).normal(scale=NOISE, size=(s.size, 3))
    ref = write_tum(tmp_path / "tracker.tum", s, p)
    out = tmp_path / "out"
    res, m = estimate(log_path, out, "--reference", ref, *(["--align"] if align else []))
    assert res.exit_code == 0, res.output
    rmse = m["reference_eval"]["ape"]["rmse"]
    assert abs(_evo_ape(ref, out / "estimate.tum", align) - rmse) <= 1e-9
    assert abs(_evo_ape(ref, out / "estimate_at_reference.tum", align) - rmse) <= 1e-9
    # off the grid and on another clock: estimate_at_reference.tum holds cdpr's interpolated pairs
    s2, p2 = tracker(log, R=R, t=t)
    ref2 = write_tum(tmp_path / "tracker2.tum", s2 + OFFSET, p2)
    res, m2 = estimate(log_path, tmp_path / "out2", "--reference", ref2, "--t-offset", OFFSET,
                       *(["--align"] if align else []))
    assert res.exit_code == 0, res.output
    rmse2 = m2["reference_eval"]["ape"]["rmse"]
    assert abs(_evo_ape(ref2, tmp_path / "out2" / "estimate_at_reference.tum", align) - rmse2) <= 1e-9
    # and evo's own interpolating association on the full estimate.tum, with evo's --t_offset
    assert abs(_evo_ape(ref2, tmp_path / "out2" / "estimate.tum", align, offset=OFFSET, interpolate=True)
               - rmse2) <= 1e-9


# -------------------------------------------------------------------------------------------- ROS 2 bag

def test_ros2_bag_with_joint_states_and_a_pose_topic_in_one_command(sim, tmp_path):
    log_path, log = sim
    s, p = tracker(log)
    stamps = T0_NS + np.round(log.t * 1e9).astype(np.int64)
    ref_stamps = T0_NS + np.round((s + OFFSET) * 1e9).astype(np.int64)
    bag = write_robot_and_tracker(tmp_path / "run.mcap", stamps, log.motor_names, log.theta, log.effort,
                                  ref_stamps, p)
    out = tmp_path / "out"
    res = invoke("estimate", bag, "--effort", "current", "--filter", "ekf-uk", "-o", out, "--reference", bag,
                 "--reference-topic", "/tracker/pose", "--sync", "auto", "--align")
    assert res.exit_code == 0, res.output
    r = json.loads((out / "metrics.json").read_text())["reference_eval"]
    assert r["kind"] == "ros2 PoseStamped /tracker/pose" and r["n_matched"] >= len(s) - 2
    assert abs(r["t_offset"] - OFFSET) < 0.5e-3 and abs(r["alignment"]["rotation_angle_deg"] - 3.0) < 0.01
    assert r["ape"]["rmse"] < 3 * NOISE
    assert (out / "figures" / "reference.png").stat().st_size > 10_000


# ------------------------------------------------------------------------------------------ bad references

def test_no_overlap_in_time(sim, tmp_path):
    log_path, log = sim
    s, p = tracker(log, R=np.eye(3), t=np.zeros(3))
    ref = write_csv(tmp_path / "late.csv", s + 100.0, p)
    res, _ = estimate(log_path, tmp_path / "out", "--reference", ref)
    one_error_line(res, "late.csv", "no overlap in time", "--t-offset")
    assert not (tmp_path / "out").exists()


def test_a_rate_so_low_that_nothing_associates(sim, tmp_path):
    log_path, log = sim
    s, p = tracker(log, rate=0.25, phase=0.5, R=np.eye(3), t=np.zeros(3))  # 2 samples in the 7 s log
    assert len(s) == 2
    ref = write_csv(tmp_path / "slow.csv", s, p)
    res, _ = estimate(log_path, tmp_path / "out", "--reference", ref)
    one_error_line(res, "slow.csv", "only 2 of the 2 reference samples associate", "period is 4 s", "at least 3")


def test_nan_rows_are_skipped_and_counted(sim, tmp_path):
    log_path, log = sim
    s, p = tracker(log, R=np.eye(3), t=np.zeros(3))
    p[[5, 50, 51, 200]] = np.nan
    ref = write_csv(tmp_path / "holes.csv", s, p)
    text = ref.read_text().replace("nan", "", 3)  # empty cells count as missing too
    ref.write_text(text)
    res, m = estimate(log_path, tmp_path / "out", "--reference", ref)
    assert res.exit_code == 0, res.output
    r = m["reference_eval"]
    assert r["n_rows"] == len(s) and r["n_skipped"] == 4 and r["n_samples"] == len(s) - 4
    assert "4 skipped as non-finite" in res.stdout
    bad = tmp_path / "text.csv"
    bad.write_text("t,x,y,z\n0.1,1,2,3\n0.2,one,2,3\n")
    res, _ = estimate(log_path, tmp_path / "out2", "--reference", bad)
    one_error_line(res, "text.csv", "line 3, column x", "'one' is not a number")


def test_a_frame_so_different_that_align_is_needed(sim, tmp_path):
    log_path, log = sim
    s, p = tracker(log)
    ref = write_csv(tmp_path / "tracker.csv", s, p)
    res, _ = estimate(log_path, tmp_path / "out", "--reference", ref)
    one_error_line(res, "tracker.csv", "the reference is in another frame", "rotation of 3", "pass --align")


@pytest.mark.parametrize(("args", "needles"), [
    (["--align"], ["--align", "only applies with --reference"]),
    (["--reference", "{ref}", "--correct-scale"], ["--correct-scale", "only applies with --align"]),
    (["--reference", "{ref}", "--reference-topic", "/x"], ["--reference-topic", "only applies to a ROS 2 bag"]),
    (["--reference", "{ref}", "--t-max-diff", "0"], ["--t-max-diff", "above 0"]),
    (["--reference", "{missing}"], ["nope.csv", "no such file"]),
    (["--reference", "{ref}", "--reference-columns", "t=time"], ["column 'time' (mapped to t) is not in the header"]),
])
def test_reference_option_errors(sim, tmp_path, args, needles):
    log_path, log = sim
    s, p = tracker(log, R=np.eye(3), t=np.zeros(3))
    ref = write_csv(tmp_path / "r.csv", s, p)
    args = [a.format(ref=ref, missing=tmp_path / "nope.csv") for a in args]
    res, _ = estimate(log_path, tmp_path / "out", *args)
    one_error_line(res, *needles)


def test_mapped_csv_reference_in_millimetres_and_epoch_ms(sim, tmp_path):
    log_path, log = sim
    s, p = tracker(log, R=np.eye(3), t=np.zeros(3))
    path = tmp_path / "lab.csv"
    with open(path, "w") as fh:
        fh.write("stamp_ms;X;Y;Z\n")
        for k in range(s.size):
            cells = [repr(float((s[k] + 1000.0) * 1e3)), *(repr(float(v * 1e3)).replace(".", ",") for v in p[k])]
            fh.write(";".join(cells) + "\n")
    res, m = estimate(log_path, tmp_path / "out", "--reference", path, "--reference-columns", "t=stamp_ms,x=X,y=Y,z=Z",
                      "--reference-time-unit", "ms", "--reference-length-unit", "mm", "--t-offset", "1000")
    assert res.exit_code == 0, res.output
    r = m["reference_eval"]
    truth_rms = np.array([m["position_error"]["rms"][a] for a in "xyz"])
    np.testing.assert_allclose([r["position_error"]["rms"][a] for a in "xyz"], np.sqrt(truth_rms ** 2 + NOISE ** 2),
                               rtol=0.1)


# -------------------------------------------------------------------------------------------- fk-band

def test_fk_band_against_the_tracker(sim, tmp_path):
    log_path, log = sim
    s, p = tracker(log)
    ref = write_tum(tmp_path / "tracker.tum", s + OFFSET, p)
    band = tmp_path / "band.json"
    res = invoke("fk-band", log_path, "-o", band, "--reference", ref, "--sync", "auto", "--align")
    assert res.exit_code == 0, res.output
    r = json.loads(band.read_text())["reference_eval"]
    assert r["scheme"] == "FK1234" and abs(r["t_offset"] - OFFSET) < 0.5e-3
    assert abs(r["alignment"]["rotation_angle_deg"] - 3.0) < 0.01
    assert sorted(r["schemes_ape"]) == ["FK123", "FK1234", "FK124", "FK134", "FK234"]
    assert r["schemes_ape"]["FK1234"]["rmse"] == pytest.approx(r["ape"]["rmse"], rel=1e-12)
    assert all(v["rmse"] < 3 * NOISE for v in r["schemes_ape"].values())  # the exact geometry: FK is µm-good
    assert "APE rmse per scheme [mm]: FK1234" in res.stdout
    res, m = estimate(log_path, tmp_path / "out", "--band", band)  # the band file is still a band file
    assert res.exit_code == 0, res.output


# --------------------------------------------------------------------------------------------- report

def test_report_evaluates_finished_runs_against_a_reference(sim, tmp_path):
    log_path, log = sim
    s, p = tracker(log)
    ref = write_tum(tmp_path / "tracker.tum", s + OFFSET, p)
    res, m_ref = estimate(log_path, tmp_path / "with", "--reference", ref, "--sync", "auto", "--align")
    assert res.exit_code == 0, res.output
    res, _ = estimate(log_path, tmp_path / "without")
    assert res.exit_code == 0, res.output
    res = invoke("report", tmp_path / "without", "--reference", ref, "--sync", "auto", "--align", "--format", "json")
    assert res.exit_code == 0, res.output
    doc = json.loads(res.stdout)
    table = next(t for t in doc["tables"] if t["key"] == "reference")
    row = next(r for r in table["rows"] if r["key"] == "ape_rmse")
    # from estimate.csv's numbers: the same APE as the run measured against the tracker itself
    assert row["values"][0] == pytest.approx(m_ref["reference_eval"]["ape"]["rmse"], rel=1e-6)


def test_export_tum_without_a_reference(sim, tmp_path):
    log_path, _ = sim
    res, m = estimate(log_path, tmp_path / "out", "--export-tum")
    assert res.exit_code == 0, res.output
    rows = np.loadtxt(tmp_path / "out" / "estimate.tum")
    import pandas as pd

    table = pd.read_csv(tmp_path / "out" / "estimate.csv", comment="#", **exact_float_kw())
    table = table[["t", "x", "y", "z"]].to_numpy()
    assert rows.shape == (m["n_samples"], 8) and np.all(rows[:, 4:7] == 0) and np.all(rows[:, 7] == 1)
    np.testing.assert_allclose(rows[:, :4], table, rtol=0, atol=1e-12)
    assert not (tmp_path / "out" / "estimate_at_reference.tum").exists()
    res, _ = estimate(log_path, tmp_path / "plain")
    assert not (tmp_path / "plain" / "estimate.tum").exists()  # only when asked (an hour of TUM lines costs)


def test_correct_scale_fits_a_tracker_in_another_unit_scale(sim, tmp_path):
    log_path, log = sim
    s, p = tracker(log, noise=0.0)
    ref = write_tum(tmp_path / "scaled.tum", s, 1.001 * p)  # a 0.1 % scale error of the tracker
    res, m = estimate(log_path, tmp_path / "out", "--reference", ref, "--align", "--correct-scale")
    assert res.exit_code == 0, res.output
    a = m["reference_eval"]["alignment"]
    assert a["scale"] == pytest.approx(1.001, abs=2e-5) and abs(a["rotation_angle_deg"] - 3.0) < 0.01
    assert "scale 1.00" in res.stdout
