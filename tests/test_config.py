"""Robot files: the bundled prototype, round trip, and one clear error per kind of mistake."""

from __future__ import annotations

import numpy as np
import pytest

from cdpr_cli.config import PAPER_ROBOT, load_robot, robot_to_toml
from cdpr_cli.errors import ConfigError

GOOD = PAPER_ROBOT.read_text()


def test_paper_robot_values():
    r = load_robot()
    assert r.n == 4 and r.s == 7 and r.mass == 3.0
    np.testing.assert_array_equal(r.exit_points[2], [1.69, 1.775, 1.89])
    np.testing.assert_array_equal(r.winch_radius, 0.036)
    np.testing.assert_array_equal(r.motor_inertia, 5.12e-4)
    # l0 defaults to |home − a_i|, i.e. θ = 0 at home
    np.testing.assert_allclose(r.cable_lengths(np.zeros(4)), np.linalg.norm(r.home - r.exit_points, axis=1))


def test_sample_robot_is_the_bundled_one():
    from pathlib import Path

    sample = Path(__file__).resolve().parents[1] / "sample_logs" / "robot.toml"
    if not sample.exists():
        pytest.skip("sample_logs/robot.toml not generated yet")
    assert sample.read_text() == GOOD


def test_round_trip_through_toml(tmp_path):
    r = load_robot()
    path = tmp_path / "r.toml"
    path.write_text(robot_to_toml(r))
    r2 = load_robot(path)
    for key in ("exit_points", "winch_radius", "motor_inertia", "l0", "home", "torque_constant",
                "coulomb_friction", "viscous_friction"):
        np.testing.assert_array_equal(getattr(r, key), getattr(r2, key))
    assert r2.motor_names == r.motor_names and r2.mass == r.mass


def _cables(text: str, keep: int) -> str:
    head, *cables = text.split("[[cable]]")
    return head + "".join("[[cable]]" + c for c in cables[:keep])


@pytest.mark.parametrize(
    ("text", "expect"),
    [
        (GOOD.replace("mass = 3.0", "mass = -3.0"), "end_effector.mass"),
        (GOOD.replace("mass = 3.0", ""), "'mass' is missing"),
        (GOOD.replace("winch_radius = 0.036", "winch_radius = 0.0", 1), "cable[1].winch_radius"),
        (GOOD.replace("motor_inertia = 5.12e-4", "motor_inertia = -1", 1), "cable[1].motor_inertia"),
        (GOOD.replace("winch_radius = 0.036\n", "winch_radius = 0.036\nwinch_radus = 1\n", 1),
         "unknown key 'winch_radus'"),
        (GOOD.replace("[end_effector]", "[end_effector]\ncolor = 'red'"), "unknown key 'color'"),
        (_cables(GOOD, 2), "cable"),
        (GOOD.replace("[1.69, 0.0, 1.89]", "[0.0, 0.0, 1.89]"), "coincide"),
        (GOOD.replace("[1.69, 1.775, 1.89]", "[3.38, 0.0, 1.89]").replace("[0.0, 1.775, 1.89]", "[5.07, 0.0, 1.89]"),
         "collinear"),
        (GOOD.replace("exit_point = [0.0, 0.0, 1.89]", "exit_point = [0.0, 1.89]"), "cable[1].exit_point"),
        (GOOD.replace("[robot]", "[robot"), "invalid TOML"),
        (GOOD.replace("torque_constant = 0.3\n", "", 1), "torque_constant given for some cables only"),
    ],
)
def test_bad_robot_files_name_file_and_key(tmp_path, text, expect):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ConfigError) as exc:
        load_robot(path)
    msg = str(exc.value)
    assert str(path) in msg and expect in msg and "\n" not in msg


def test_missing_robot_file(tmp_path):
    with pytest.raises(ConfigError, match="no such file"):
        load_robot(tmp_path / "nope.toml")


def test_robot_is_immutable():
    r = load_robot()
    with pytest.raises(ValueError):
        r.exit_points[0, 0] = 1.0
    assert r.with_mass_scale(1.2).mass == pytest.approx(3.6)
    np.testing.assert_allclose(r.with_mass_scale(1.2).motor_inertia, 1.2 * 5.12e-4)
