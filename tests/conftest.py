"""Shared fixtures: the paper robot, a generic 5-cable robot, consistent random states; the leak guard."""

from __future__ import annotations

import os
import warnings

import numpy as np
import pytest

from cdpr_cli.config import load_robot
from cdpr_cli.core.mechanics.model import consistent_state
from cdpr_cli.core.mechanics.robot import Robot

# pytest's own bookkeeping
_OWN_VARIABLES = {"PYTEST_CURRENT_TEST"}


@pytest.fixture(autouse=True)
def _leaves_the_process_as_it_found_it():
    """Every test leaves the environment, the working directory, numpy's error state and the warning hook as
    they were, so no result depends on the order the tests run in (CI runs them in random order)."""
    env, cwd, err, hook = dict(os.environ), os.getcwd(), np.geterr(), warnings.showwarning
    yield
    changed = sorted(k for k in (set(env) | set(os.environ)) - _OWN_VARIABLES if env.get(k) != os.environ.get(k))
    assert not changed, f"the test changed environment variables {changed}"
    assert os.getcwd() == cwd, f"the test left the working directory at {os.getcwd()}"
    assert np.geterr() == err, f"the test left numpy's error state at {np.geterr()}"
    assert warnings.showwarning is hook, "the test left warnings.showwarning replaced"


def pytest_terminal_summary(terminalreporter, exitstatus, config):  # noqa: ANN001 - pytest's hook signature
    """The random order's seed on the last lines (pytest-randomly's header line is hidden by -q)."""
    seed = getattr(config.option, "randomly_seed", None)
    if seed is not None and config.pluginmanager.has_plugin("randomly"):
        terminalreporter.write_line(f"test order: random, seed {seed} "
                                    f"(replay: python -m pytest -q --randomly-seed={seed})")


@pytest.fixture(scope="session")
def paper_robot() -> Robot:
    return load_robot()


@pytest.fixture(scope="session")
def pentagon_robot() -> Robot:
    """A non-rectangular 5-cable robot with unequal radii, inertias and heights."""
    ang = np.deg2rad([0, 70, 150, 215, 290])
    a = np.column_stack([1.2 * np.cos(ang), 1.1 * np.sin(ang), [2.0, 2.1, 1.9, 2.05, 2.0]])
    return Robot(
        name="pentagon", mass=2.2, exit_points=a, winch_radius=[0.03, 0.035, 0.04, 0.03, 0.032],
        motor_inertia=[4e-4, 5e-4, 6e-4, 4.5e-4, 5.5e-4], l0=[1.8, 1.7, 1.9, 1.75, 1.85],
        home=[0.0, 0.0, 0.8], viscous_friction=[1e-3] * 5,
    )


def random_consistent_state(robot: Robot, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """A state with Φ = 0 and Φ̇ = 0 inside the workspace, moving."""
    centre = robot.exit_points.mean(axis=0)
    span = np.ptp(robot.exit_points[:, :2], axis=0)
    z = robot.exit_points[:, 2].min() - 0.6 - 0.5 * rng.random()
    p = np.array([*(centre[:2] + (rng.random(2) - 0.5) * 0.5 * span), z])
    pd = rng.normal(0, 0.5, 3)
    return consistent_state(robot, p, pd)
