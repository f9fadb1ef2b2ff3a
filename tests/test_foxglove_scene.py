"""estimate.mcap's Foxglove-native topics (cdpr_cli/report/foxglove_scene.py): every message decoded by the
mcap library's decoders (mcap_ros2 for ros2msg, mcap_protobuf for the SDK's foxglove.* schemas), the numbers
checked against estimate.csv and the run's recorded covariance, the stamps absolute with --t0, the layout
naming what the file holds."""

from __future__ import annotations

import json
from pathlib import Path

import foxglove.messages as fm
import numpy as np
import pandas as pd
import pytest
from click.testing import CliRunner
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory as ProtobufDecoders
from mcap_ros2._dynamic import serialize_dynamic
from mcap_ros2.decoder import DecoderFactory as Ros2Decoders
from scipy.spatial.transform import Rotation

from cdpr_cli.cli import cli
from cdpr_cli.errors import ConfigError
from cdpr_cli.ingest import read_log, write_log
from cdpr_cli.ingest._common import parse_t0
from cdpr_cli.ingest.csv_text import exact_float_kw
from cdpr_cli.jobs.estimate import EstimateConfig, run
from cdpr_cli.log import Log
from cdpr_cli.report import export
from cdpr_cli.report import foxglove_scene as fs

LINE = str(Path(__file__).resolve().parents[1] / "sample_logs" / "line_encoder.mcap")
T0 = "2026-12-24T12:00:00.25Z"
T0_NS = 1_798_113_600_250_000_000
FOXGLOVE = {"/cdpr/tf": fm.FrameTransform, "/cdpr/scene": fm.SceneUpdate}


def decoded(path: Path) -> tuple[dict[str, list], dict]:
    """topic -> [(schema, log time, decoded message)], every message of the file through the library's
    decoders; and the cdpr metadata."""
    out: dict[str, list] = {}
    with open(path, "rb") as fh:
        reader = make_reader(fh, validate_crcs=True, decoder_factories=[Ros2Decoders(), ProtobufDecoders()])
        total = reader.get_summary().statistics.message_count
        for schema, channel, msg, dec in reader.iter_decoded_messages():
            assert msg.publish_time == msg.log_time
            out.setdefault(channel.topic, []).append((schema, msg.log_time, dec))
        meta = next(reader.iter_metadata()).metadata
    assert sum(len(v) for v in out.values()) == total
    return out, meta


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    """The in-memory run of the 3 s sample log (1 kHz, truth: P recorded) written with --t0."""
    tmp = tmp_path_factory.mktemp("fg")
    r = run(EstimateConfig(log=LINE, sensors=(1, 2, 3), t0_ns=T0_NS))
    export.write_estimate(r, tmp / "out", figures=False)
    table = pd.read_csv(tmp / "out" / "estimate.csv", comment="#", **exact_float_kw())
    msgs, meta = decoded(tmp / "out" / "estimate.mcap")
    return r, table, msgs, meta, tmp / "out"


def test_every_message_decodes_with_the_published_schemas(written):
    r, table, msgs, meta, _ = written
    assert set(msgs) == {"/cdpr/estimate", fs.POSE_TOPIC, fs.TF_TOPIC, fs.SCENE_TOPIC}
    assert len(msgs["/cdpr/estimate"]) == len(table) == 3001  # /cdpr/estimate as before: every sample
    # 3 s at 50 Hz: 150 display frames and the last sample's own (t = 3.000 s)
    assert len(msgs[fs.POSE_TOPIC]) == len(msgs[fs.TF_TOPIC]) == 151 == int(meta["display_frames"])
    assert len(msgs[fs.SCENE_TOPIC]) == 152  # and the static frame, once
    for topic, cls in FOXGLOVE.items():
        schema = cls.get_schema()
        for sch, _, dec in msgs[topic]:
            assert (sch.name, sch.encoding, sch.data) == (schema.name, schema.encoding, schema.data)
            assert dec.DESCRIPTOR.full_name == schema.name
    for sch, _, _ in msgs[fs.POSE_TOPIC]:
        assert (sch.name, sch.encoding) == ("geometry_msgs/msg/PoseStamped", "ros2msg")
    assert meta["t0_ns"] == str(T0_NS) and json.loads(meta["frame_id"]) == "world"


def test_pose_stamped_is_the_table_position_at_its_sample(written):
    _, table, msgs, _, _ = written
    sample_of = {round(t * 1e9) + T0_NS: k for k, t in enumerate(table["t"])}
    rows = []
    for _, log_time, pose in msgs[fs.POSE_TOPIC]:
        assert pose.header.frame_id == "world"
        assert pose.header.stamp.sec * 10**9 + pose.header.stamp.nanosec == log_time
        k = sample_of[log_time]
        rows.append(k)
        p = pose.pose.position
        assert [p.x, p.y, p.z] == table.loc[k, ["x", "y", "z"]].tolist()  # the same doubles
        o = pose.pose.orientation
        assert [o.x, o.y, o.z, o.w] == [0.0, 0.0, 0.0, 1.0]
    assert rows == list(range(0, 3001, 20))  # 1 kHz log, 50 Hz display: every 20th sample from the first


def test_frame_transform_follows_the_pose(written):
    _, _, msgs, _, _ = written
    for (_, t_tf, tf), (_, t_pose, pose) in zip(msgs[fs.TF_TOPIC], msgs[fs.POSE_TOPIC], strict=True):
        assert t_tf == t_pose == tf.timestamp.seconds * 10**9 + tf.timestamp.nanos
        assert (tf.parent_frame_id, tf.child_frame_id) == ("world", "end_effector")
        p = pose.pose.position
        assert [tf.translation.x, tf.translation.y, tf.translation.z] == [p.x, p.y, p.z]
        assert (tf.rotation.x, tf.rotation.y, tf.rotation.z, tf.rotation.w) == (0.0, 0.0, 0.0, 1.0)


def test_the_ellipsoid_is_the_2_sigma_surface_of_the_position_covariance(written):
    r, table, msgs, meta, _ = written
    assert int(meta["ellipsoid_frames"]) == 151
    sample_of = {round(t * 1e9) + T0_NS: k for k, t in enumerate(table["t"])}
    ns, s = r.result.x.shape[1], r.result.s
    iu = np.triu_indices(ns)
    for j in (1, 75, 150):
        _, log_time, update = msgs[fs.SCENE_TOPIC][1 + j]
        (robot,) = update.entities
        (ell,) = robot.spheres
        k = sample_of[log_time]
        full = np.zeros((ns, ns))
        full[iu] = r.result.cov[k]
        P = np.triu(full) + np.triu(full, 1).T
        P = P[s:s + 3, s:s + 3]  # the position block of x = [q̇; q], q = [p; θ]
        radii = np.array([ell.size.x, ell.size.y, ell.size.z]) / 2  # SpherePrimitive.size holds diameters
        np.testing.assert_allclose(np.sort(radii), 2 * np.sqrt(np.linalg.eigvalsh(P)), rtol=1e-9)
        q = ell.pose.orientation
        R = Rotation.from_quat([q.x, q.y, q.z, q.w]).as_matrix()
        np.testing.assert_allclose(R @ np.diag(radii**2) @ R.T, 4 * P, rtol=1e-8, atol=1e-12 * np.abs(P).max())
        c = ell.pose.position
        assert [c.x, c.y, c.z] == table.loc[k, ["x", "y", "z"]].tolist()
        (cables,) = robot.lines
        pts = np.array([[p.x, p.y, p.z] for p in cables.points])[list(cables.indices)].reshape(-1, 2, 3)
        np.testing.assert_array_equal(pts[:, 0], r.robot.exit_points)  # exit point → end effector
        np.testing.assert_array_equal(pts[:, 1], np.tile([c.x, c.y, c.z], (4, 1)))


def test_the_frame_and_exit_points_are_drawn_once(written):
    r, _, msgs, _, _ = written
    first = msgs[fs.SCENE_TOPIC][0][2]
    frame, ee = first.entities
    assert frame.id == "frame" and frame.frame_id == "world" and frame.lifetime.ToNanoseconds() == 0
    # the end effector: a sphere at the origin of its frame, locked to it (the transforms move it)
    assert (ee.id, ee.frame_id, ee.frame_locked, ee.lifetime.ToNanoseconds()) == ("end_effector", "end_effector",
                                                                                   True, 0)
    (sphere,) = ee.spheres
    assert (sphere.pose.position.x, sphere.pose.position.y, sphere.pose.position.z) == (0.0, 0.0, 0.0)
    edges = np.array([[p.x, p.y, p.z] for p in frame.lines[0].points]).reshape(-1, 2, 3)
    assert len(edges) == 12
    lengths = np.sort(np.linalg.norm(edges[:, 1] - edges[:, 0], axis=1))
    np.testing.assert_allclose(lengths, np.repeat([1.69, 1.775, 1.89], 4))  # w, d, h of the paper's frame
    np.testing.assert_array_equal([[p.pose.position.x, p.pose.position.y, p.pose.position.z] for p in frame.spheres],
                                  r.robot.exit_points)
    assert [t.text for t in frame.texts] == list(r.robot.motor_names)
    assert all(e.id == "robot" for _, _, u in msgs[fs.SCENE_TOPIC][1:] for e in u.entities)


def test_the_layout_names_the_topics_written(written):
    _, _, msgs, _, out = written
    doc = json.loads((out / fs.LAYOUT_FILE).read_text(encoding="utf-8"))
    assert set(doc) == {"configById", "layout", "globalVariables", "userNodes", "playbackConfig"}

    def leaves(node):  # noqa: ANN001, ANN202
        return [node] if isinstance(node, str) else leaves(node["first"]) + leaves(node["second"])

    assert sorted(leaves(doc["layout"])) == sorted(doc["configById"])
    three = doc["configById"]["3D!cdpr"]
    assert set(three["topics"]) == {fs.SCENE_TOPIC, fs.POSE_TOPIC} and three["followTf"] == "world"
    fields = {name for name, *_ in export.estimate_fields(4)}
    plotted = [p["value"] for pid, c in doc["configById"].items() if pid.startswith("Plot!") for p in c["paths"]]
    assert len(plotted) == 7
    for value in plotted:
        topic, field = value.split(".")
        assert topic in msgs and field.split("[")[0] in fields


@pytest.mark.parametrize("frame_id", ["world", "w", "end_effector_base"])
def test_the_pose_encoder_gives_mcap_ros2s_bytes(frame_id):
    """encode_poses (numpy, a block at a time) is bit for bit what mcap_ros2's CDR encoder writes."""
    enc = serialize_dynamic(fs.POSE_SCHEMA, fs.POSE_DEFINITION)[fs.POSE_SCHEMA]
    stamps = np.array([0, 1, 1_798_113_600_250_000_001, 2**31 * 10**9 - 1], dtype=np.int64)
    p = np.random.default_rng(1).normal(size=(4, 3))
    got = fs.encode_poses(stamps, p, frame_id)
    for ns, (x, y, z), msg in zip(stamps.tolist(), p.tolist(), got, strict=True):
        expect = enc({"header": {"stamp": {"sec": ns // 10**9, "nanosec": ns % 10**9}, "frame_id": frame_id},
                      "pose": {"position": {"x": x, "y": y, "z": z},
                               "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}})
        assert msg == expect


def test_the_patched_messages_are_the_sdks_own_bytes():
    """PatchedMessages (a layout encoded by the SDK once, each frame's stamp and doubles written in) gives the
    SDK's encode() of every frame: stamps whose varints take 0 (a zero field, left out) to 5 bytes, values with
    exact zeros (left out: those frames are the SDK's), NaN and infinities, the cables' scene and its ellipsoid."""
    import foxglove

    scene = fs.FoxgloveScene(foxglove.Context(), np.array([[0.0, 0.0, 2.0], [2.0, 0.0, 2.0], [2.0, 2.0, 2.0]]),
                             ["a", "b", "c"], 0.0)
    rng = np.random.default_rng(4)
    stamps = np.concatenate([[0, 1, 127, 128, 10**9, 10**9 + 1, 2**31 * 10**9 + 5, (2**32 - 1) * 10**9 + 999_999_999],
                             1_798_113_600_250_000_000 + 20_000_000 * np.arange(300)]).astype(np.int64)
    values = rng.normal(size=(stamps.size, 10))
    values[3, 1] = 0.0
    values[4, 7] = -0.0
    values[5, 0], values[6, 2], values[7, 9] = np.nan, np.inf, -np.inf
    for enc, build, width in ((scene._tf_msgs, scene._transform, 3), (scene._scene_msgs[3], scene._robot, 3),
                              (scene._scene_msgs[10], scene._robot, 10)):
        got = enc.encode(stamps, values[:, :width])
        for ns, v, msg in zip(stamps.tolist(), values[:, :width].tolist(), got, strict=True):
            assert msg == build(fm.Timestamp(sec=ns // 10**9, nsec=ns % 10**9), v).encode()
        # every layout patched but the empty stamp's (t = 0: two bytes, too short to find)
        assert [k for k, lay in enc.layouts.items() if lay is None] == [(0, 0)] and len(enc.layouts) >= 6


def test_display_clock_takes_the_first_sample_of_each_interval_across_parts():
    t = np.array([0.0, 0.004, 0.019, 0.02, 0.021, 0.05, 0.0601, 0.06, 0.5])  # (not sorted at 0.06: no matter)
    c = fs.DisplayClock(0.0, 50.0)
    picked = [*c.pick(t[:4]), *(4 + c.pick(t[4:]))]
    assert picked == [0, 3, 5, 6, 8]


def _relative_csv(tmp_path: Path) -> Path:
    src = read_log(LINE)  # no truth: P is recorded for the ellipsoid alone
    write_log(Log(t=src.t, theta=src.theta, effort=src.effort, effort_kind=src.effort_kind, t0_ns=0),
              tmp_path / "rel.csv")
    return tmp_path / "rel.csv"


def test_cli_t0_stamps_a_relative_log_and_the_streamed_run_draws_the_ellipsoid(tmp_path, monkeypatch):
    from cdpr_cli.jobs import estimate

    monkeypatch.setattr(estimate, "STREAM_CHUNK", 256)  # display frames picked across a dozen parts
    log = _relative_csv(tmp_path)
    res = CliRunner().invoke(cli, ["estimate", str(log), "--sensors", "1,2,3", "--no-figures", "-q", "--t0", T0,
                                   "-o", str(tmp_path / "out")])
    assert res.exit_code == 0, res.output
    msgs, meta = decoded(tmp_path / "out" / "estimate.mcap")
    table = pd.read_csv(tmp_path / "out" / "estimate.csv", comment="#", **exact_float_kw())
    sample_of = {round(t * 1e9) + T0_NS: k for k, t in enumerate(table["t"])}
    rows = [sample_of[t] for _, t, _ in msgs[fs.POSE_TOPIC]]
    assert rows == list(range(0, 3001, 20))
    for k, (_, _, pose) in zip(rows, msgs[fs.POSE_TOPIC], strict=True):
        p = pose.pose.position
        assert [p.x, p.y, p.z] == table.loc[k, ["x", "y", "z"]].tolist()
    assert meta["t0_ns"] == str(T0_NS) and "--t0" in json.loads(meta["clock"])
    for topic, items in msgs.items():
        times = [t for _, t, _ in items]
        assert min(times) == T0_NS and max(times) == T0_NS + 3 * 10**9, topic
    assert int(meta["ellipsoid_frames"]) == int(meta["display_frames"]) == 151
    assert all(len(u.entities[0].spheres) == 1 for _, _, u in msgs[fs.SCENE_TOPIC][1:])
    assert (tmp_path / "out" / fs.LAYOUT_FILE).is_file()
    # without --t0 the relative log keeps today's stamps, from 1970-01-01, and says so
    res = CliRunner().invoke(cli, ["estimate", str(log), "--sensors", "1,2,3", "--no-figures", "-q",
                                   "-o", str(tmp_path / "rel")])
    assert res.exit_code == 0, res.output
    msgs, meta = decoded(tmp_path / "rel" / "estimate.mcap")
    assert meta["t0_ns"] == "0" and "1970-01-01" in json.loads(meta["clock"])
    assert min(t for _, t, _ in msgs[fs.POSE_TOPIC]) == 0


def test_t0_on_a_log_with_its_own_clock_is_refused(tmp_path):
    src = read_log(LINE)
    write_log(Log(t=src.t, theta=src.theta, effort=src.effort, effort_kind=src.effort_kind, t0_ns=T0_NS),
              tmp_path / "abs.csv")
    res = CliRunner().invoke(cli, ["estimate", str(tmp_path / "abs.csv"), "--sensors", "1,2,3", "--no-figures",
                                   "--t0", "0", "-o", str(tmp_path / "out")])
    assert res.exit_code == 2
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and "has a clock of its own (t = 0 at 2026-12-24T12:00:00+00:00)" in lines[0]
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize(("text", "ns"), [
    ("2026-12-24T12:00:00.25Z", T0_NS), ("2026-12-24T13:00:00.25+01:00", T0_NS), ("2026-12-24 12:00:00.25+0000", T0_NS),
    ("1798113600.25", T0_NS), ("1798113600.000000001", 1_798_113_600_000_000_001), ("0", 0)])
def test_parse_t0_is_exact(text, ns):
    assert parse_t0(text) == ns


@pytest.mark.parametrize(("text", "message"), [
    ("2026-12-24T12:00:00", "is not an absolute time"), ("yesterday", "is not an absolute time"),
    ("-5", "is not an absolute time"), ("2026-13-24T12:00:00Z", "is not a valid time"),
    ("9999999999", "outside MCAP's time range")])
def test_parse_t0_refuses_what_is_not_an_absolute_time(text, message):
    with pytest.raises(ConfigError, match=message):
        parse_t0(text)
