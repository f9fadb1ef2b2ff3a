"""The robot file's ``[cogging]`` table: the Coulomb level's ripple F̄_C (1 + ρ sin(N θ + φ)), parsed, checked,
compensated at the estimated angle by both engines alike (≤ 1e-8) and simulated by `cdpr simulate` (issue 12).

Budget: about 20 s (a 1.2 s slice of the circle sample through the numpy filter, three formulations; a 20 s circle
simulated once, 10 s).
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from cdpr_cli.config import PAPER_ROBOT, load_robot, robot_to_toml
from cdpr_cli.core.estimators import ekf, ekf_fast
from cdpr_cli.errors import ConfigError
from cdpr_cli.jobs import simulate as sim
from cdpr_cli.jobs.estimate import EstimateConfig
from cdpr_cli.jobs.prepare import prepare

SAMPLES = Path(__file__).resolve().parents[1] / "sample_logs"
RIPPLE = "\n[cogging]\nripple = 0.16666666666666666\nperiods = 48\n"


def _robot_file(tmp_path: Path, table: str = RIPPLE, base: Path = PAPER_ROBOT) -> Path:
    path = tmp_path / "robot.toml"
    path.write_text(base.read_text() + table)
    return path


def test_cogging_table_is_parsed_per_cable_and_round_trips(tmp_path):
    r = load_robot(_robot_file(tmp_path, "\n[cogging]\nripple = [0.1, 0.2, 0.0, 0.15]\nperiods = 48\nphase = 0.5\n"))
    np.testing.assert_array_equal(r.coulomb_ripple, [0.1, 0.2, 0.0, 0.15])
    np.testing.assert_array_equal(r.cogging_periods, [48, 48, 48, 48])
    np.testing.assert_array_equal(r.cogging_phase, [0.5] * 4)
    assert r.has_ripple
    back = tmp_path / "back.toml"
    back.write_text(robot_to_toml(r))
    r2 = load_robot(back)
    for key in ("coulomb_ripple", "cogging_periods", "cogging_phase"):
        np.testing.assert_array_equal(getattr(r2, key), getattr(r, key))
    plain = load_robot(PAPER_ROBOT)
    assert not plain.has_ripple and "[cogging]" not in robot_to_toml(plain)


@pytest.mark.parametrize("table, where", [
    ("ripple = 1.2\nperiods = 48", "cogging.ripple"),
    ("ripple = [0.1, 0.1, 1.0, 0.1]\nperiods = 48", "cogging.ripple[3]"),
    ("ripple = 0.1\nperiods = 2.5", "cogging.periods"),
    ("ripple = 0.1\nperiods = 0", "cogging.periods"),
    ("ripple = 0.1\nperiods = [48, 48]", "cogging.periods"),
    ("ripple = 0.1", "cogging"),
    ("ripple = 0.1\nperiods = 48\nphse = 1", "cogging"),
])
def test_bad_cogging_values_are_one_line_naming_file_and_key(tmp_path, table, where):
    path = _robot_file(tmp_path, f"\n[cogging]\n{table}\n")
    with pytest.raises(ConfigError) as exc:
        load_robot(path)
    msg = str(exc.value)
    assert str(path) in msg and where in msg and "\n" not in msg


def test_compensation_is_the_stated_law_at_the_estimated_angle(tmp_path):
    """input_torques = k_t i − F̄_C (1 + ρ sin(N θ̂ + φ)) tanh(θ̂̇/ε); without [cogging] the constant level, bit for bit."""
    r = load_robot(_robot_file(tmp_path, "\n[cogging]\nripple = 0.2\nperiods = [48, 40, 48, 36]\nphase = 0.3\n"))
    plain = load_robot(PAPER_ROBOT)
    cfg = ekf.FilterConfig(formulation=None, tuning=None, sensors=(0, 2), friction_comp="coulomb")  # type: ignore[arg-type]
    current, om, th = np.array([0.5, -0.2, 0.1, 0.3]), np.array([0.3, -0.01, 0.0, 2.0]), np.array([0.1, 1.3, -2.0, 7.0])
    want = 0.3 * current - 0.18 * (1 + 0.2 * np.sin(np.array([48, 40, 48, 36]) * th + 0.3)) * np.tanh(om / 0.05)
    np.testing.assert_allclose(ekf.input_torques(r, current, "current", om, cfg, th), want, rtol=1e-14, atol=1e-15)
    np.testing.assert_array_equal(ekf.input_torques(plain, current, "current", om, cfg, th),
                                  0.3 * current - 0.18 * np.tanh(om / 0.05))
    with pytest.raises(ValueError, match="estimated angles"):
        ekf.input_torques(r, current, "current", om, cfg)


@pytest.mark.parametrize("flt", ["ekf-p", "ekf-uk", "ekf-ukp"])
def test_engines_agree_with_a_stated_ripple(tmp_path, flt):
    """The compiled loop compensates the ripple as the numpy reference does: x within 1e-7, σ 1e-5.

    Not 1e-8: the same sin and order of operations in both (math.sin in place of np.sin changes nothing), but the
    ripple's ±F̄_C ρ N = 1.44 N m/rad angle stiffness on the unobserved motors amplifies the engines' 1e-10 round-off
    (x: of max(1, |x|); σ: of its column's largest)
    while motor 2's speed reverses (0.5–0.65 s): x's peak 2.9e-8 at 0.65 s, 3e-9 again by 0.76 s (without [cogging]
    3.5e-10); σ (with the ripple's torque-bias consider term, whose sensitivity D follows x) 2.5e-6 on EKF-P
    at 1.2 s, 4e-9 on EKF-UK/UKP, hence 1e-5 there; before the reversal (0.4 s) both agree to 1e-10."""
    path = _robot_file(tmp_path, "\n[cogging]\nripple = 0.16666666666666666\nperiods = 48\nphase = [0, 1, 2, 3]\n",
                       base=SAMPLES / "robot_calibrated.toml")
    prep = prepare(EstimateConfig(log=str(SAMPLES / "circle_resolver.mcap"), robot=str(path), filter=flt,
                                  sensors=(1, 3), friction_comp="coulomb", engine="numpy"))
    robot, t, theta, effort, kind, x0, cfg = prep.inputs().args()
    n = 600  # 1.2 s at 500 Hz: the rest and the approach's acceleration, both signs of θ̇
    args = (robot, t[:n], theta[:n], effort[:n], kind, x0, cfg)
    a = ekf.run_filter(*args)
    b = ekf_fast.run_filter_fast(*args, timed=False)
    np.testing.assert_allclose(b.x, a.x, rtol=1e-7, atol=1e-7)
    assert np.max(np.abs(b.sigma - a.sigma) / a.sigma.max(axis=0)) < 1e-5  # of each σ column's largest
    # and the ripple matters: the same run without it differs by more than the tolerance
    c = ekf_fast.run_filter_fast(replace(robot, coulomb_ripple=np.zeros(robot.n)), *args[1:], timed=False)
    assert np.max(np.abs(c.x - b.x)) > 1e-6


def test_simulate_takes_the_ripple_from_the_robot_file_and_an_option_overrides(tmp_path):
    path = _robot_file(tmp_path, "\n[cogging]\nripple = 0.1\nperiods = [40, 48, 48, 48]\nphase = 0.25\n")
    runs = {}
    for name, extra in (("file", {}), ("option", {"friction_ripple": 0.05, "cogging_periods": 24}),
                        ("none", {"robot": None})):
        kw = {"robot": str(path), **extra}
        res = sim.run(sim.SimulateConfig(output=str(tmp_path / f"{name}.csv"), duration=2.0, rate=200.0, **kw))
        runs[name] = json.loads(res.log.metadata["simulate_settings"])
    f = runs["file"]["friction"]
    assert (f["ripple"], f["cogging_periods_per_rev"], f["phase_rad"]) == (0.1, [40, 48, 48, 48], 0.25)
    assert (runs["file"]["options"]["friction_ripple"], runs["file"]["options"]["cogging_periods"]) == \
        (0.1, [40, 48, 48, 48])
    o = runs["option"]["friction"]
    assert (o["ripple"], o["cogging_periods_per_rev"], o["phase_rad"]) == (0.05, 24, 0.25)
    d = runs["none"]["friction"]
    assert (d["ripple"], d["cogging_periods_per_rev"]) == (1.0 / 6.0, 48) and "phase_rad" not in d


def test_simulated_friction_is_the_stated_law(tmp_path):
    """The true motors' friction follows the file's per-motor ripple and phase (MotorFriction from the settings)."""
    from cdpr_cli.core.simulation.simulate import MotorFriction

    robot = load_robot(_robot_file(tmp_path, "\n[cogging]\nripple = 0.1\nperiods = [40, 48, 48, 48]\nphase = 0.25\n"))
    fr = MotorFriction.of(robot, ripple=robot.coulomb_ripple, cogging=robot.cogging_periods, phase=robot.cogging_phase)
    th, om = np.array([0.3, -1.0, 2.0, 0.0]), np.array([1.0, 1.0, -1.0, 1.0])
    np.testing.assert_allclose(fr.torque(th, om) - robot.viscous_friction * om,
                               robot.coulomb_level(th) * np.tanh(om / 0.01), rtol=1e-14)


@pytest.fixture(scope="module")
def slow_circle(tmp_path_factory):
    """A 20 s circle (issue 12's long-log case, shortened) with two resolvers, simulated from a robot file stating
    the simulator's own ripple, and that file."""
    d = tmp_path_factory.mktemp("slow_circle")
    robot = _robot_file(d)
    log = d / "circle.mcap"
    sim.run(sim.SimulateConfig(output=str(log), trajectory="circle", sensor="resolver", rate=500.0, duration=20.0,
                               robot=str(robot)))
    return log, robot


@pytest.mark.parametrize("flt", ["ekf-p", "ekf-uk", "ekf-ukp"])
def test_stated_ripple_makes_sigma_cover_the_free_arc_drift(slow_circle, flt):
    """With [cogging] the ripple's residual torque is a consider term: σ covers the drift along the free arc that the
    unobserved motors' ripple drives, which σ from P alone misses. Measured 2σ coverage (x, y, z) with / without
    the table: EKF-P 0.98 / 0.16, EKF-UK and UKP 0.46 / 0.05; on the 120 s circle (benchmarks/long_circle_drift.py)
    0.84 / 0.05 and 0.75 / 0.04. The RMS is not improved (11–15 mm here, 19–30 mm at 120 s: issue 12's RMS goal is
    not met)."""
    log, robot = slow_circle
    cov = {}
    for name, path in (("stated", str(robot)), ("plain", None)):
        prep = prepare(EstimateConfig(log=str(log), robot=path, filter=flt, sensors=(1, 3), friction_comp="coulomb"))
        res = ekf_fast.run_filter_fast(*prep.inputs().args(), timed=False)
        s = prep.robot.s
        err = res.p - prep.log.truth.p
        cov[name] = np.mean(np.abs(err) < 2 * res.sigma[:, s:s + 3], axis=0)
    assert np.all(cov["stated"] >= 3 * cov["plain"]), cov
    if flt == "ekf-p":
        assert np.all(cov["stated"] >= 0.7), cov


@pytest.mark.parametrize("flt", ["ekf-p", "ekf-uk", "ekf-ukp"])
def test_torque_bias_sensitivity_is_the_dynamics_own(tmp_path, flt):
    """consider.accel_tau equals ∂q̈/∂τ of each formulation's dynamics (q̈ is linear in f: a unit difference is exact
    up to round-off; measured 4e-15 of the largest entry), off the constraint manifold too."""
    from cdpr_cli.core.estimators import consider
    from cdpr_cli.core.estimators.registry import filter_kind
    from cdpr_cli.core.mechanics.model import consistent_state, generalized_forces, phi_q

    r = load_robot(_robot_file(tmp_path))
    q, qd = consistent_state(r, np.array([0.9, 0.8, 1.0]), np.array([0.3, -0.2, 0.1]))
    q = q + 1e-4
    tau = np.array([1.0, 1.2, 0.8, 1.1])
    form = filter_kind(flt).formulation()
    base = form.dynamics(r, q, qd, generalized_forces(r, qd, tau)).qdd
    fd = np.column_stack([form.dynamics(r, q, qd, generalized_forces(r, qd, tau + e)).qdd - base for e in np.eye(4)])
    Pq, w = phi_q(r, q), 1.0 / np.sqrt(r.mass_diag)
    an = consider.accel_tau(r, Pq, w, form.gen_inverse(Pq * w))
    assert np.max(np.abs(an - fd)) <= 1e-12 * np.max(np.abs(fd))
    assert np.array_equal(consider.accel_g(r, form, q)[:, 4 * r.n:], an)
