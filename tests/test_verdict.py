"""The σ verdict (cdpr_cli/report/verdict.py): its factor against closed forms, its decisions on the measured
consistency of known runs, and an 8-cable robot's over-confident σ called so in the summary, with the factor."""

from __future__ import annotations

import json
import math
from pathlib import Path

import jsonschema
import numpy as np
import pytest
from scipy.special import ndtr

from cdpr_cli.config import robot_to_toml
from cdpr_cli.core.evaluation.metrics import coverage_factor, nees_factor
from cdpr_cli.core.mechanics.robot import Robot
from cdpr_cli.jobs.estimate import EstimateConfig, run
from cdpr_cli.jobs.simulate import SimulateConfig
from cdpr_cli.jobs.simulate import run as simulate
from cdpr_cli.report.summary import estimate_summary
from cdpr_cli.report.verdict import HONEST, decide, sigma_verdict, smoothed_verdict, truth_witnesses


def _block(nees: float | None, cov: tuple[float, float, float], sor=(1.0, 1.0, 1.0), n: int = 8000) -> dict:
    out = {"coverage_2sigma": dict(zip("xyz", cov, strict=True)), "sigma_over_rms": dict(zip("xyz", sor, strict=True))}
    if nees is not None:
        from cdpr_cli.core.evaluation.metrics import chi2_band

        lo, hi = chi2_band(3.0 * n)
        out["nees"] = {"mean": nees, "dof": 3, "mean_band": [float(lo / n), float(hi / n)]}
    return out


def _nis(mean: float, dof: float = 3.0, n: int = 8000) -> dict:
    from cdpr_cli.core.evaluation.metrics import chi2_band

    lo, hi = chi2_band(dof * n)
    return {"mean": mean, "dof": dof, "mean_band": [float(lo / n), float(hi / n)]}


@pytest.mark.parametrize("k", [0.3, 0.8, 1.0, 1.6, 4.0])
def test_coverage_factor_inverts_the_gaussian_coverage(k):
    """errors N(0, (kσ)²) lie inside ±2σ with probability 2Φ(2/k) − 1; the factor of that coverage is k."""
    assert coverage_factor(2 * ndtr(2 / k) - 1) == pytest.approx(k, rel=1e-6)  # 1 − c = 2e-11 at k = 0.3


def test_coverage_factor_of_samples():
    rng = np.random.default_rng(3)
    e = 1.7 * rng.standard_normal(200_000)  # σ stated 1, errors 1.7 times that
    assert coverage_factor(float(np.mean(np.abs(e) <= 2.0))) == pytest.approx(1.7, rel=0.01)
    assert coverage_factor(1.0) == 0.0 and coverage_factor(0.0) == math.inf


def test_nees_factor_is_the_scale_of_sigma():
    rng = np.random.default_rng(4)
    e = 2.0 * rng.standard_normal((100_000, 3))  # P = I, errors twice σ: E[NEES] = 4 · 3
    assert nees_factor(float(np.mean(np.sum(e * e, axis=1))), 3) == pytest.approx(2.0, rel=0.01)
    assert nees_factor(7.7, 3) == pytest.approx(math.sqrt(7.7 / 3))


def test_line_encoder_sensors_reads_honest():
    """line_encoder {1,2,3}, sensors tuning, as measured (EKF-P): σ honest though the NIS (1.18 for 3 angles)
    and the velocity NEES (1.70) sit below their χ² means (repeated quantised readings)."""
    cons = {"position": _block(3.013, (0.970, 0.966, 0.956), n=6001),
            "velocity": _block(1.703, (0.9917, 0.9927, 0.9917), n=6001)}
    v = sigma_verdict(_nis(1.18, n=6001), cons)
    assert v["sigma"] == "honest", v
    assert v["nis_sigma"] == "honest"  # the NIS alone does not call it conservative either
    assert sigma_verdict(_nis(1.18, n=6001), None)["sigma"] == "honest"


def test_paper_tuning_reads_conservative_with_the_nees_factor():
    cons = {"position": _block(2.5e-9, (1.0, 1.0, 1.0), (5.4e4, 6.0e4, 3.7e4)),
            "velocity": _block(2.6e-6, (1.0, 1.0, 1.0), (1.08e3, 1.10e3, 1.01e3))}
    v = sigma_verdict(_nis(2.7e-4), cons)
    assert v["sigma"] == "conservative" and v["basis"] == "nees"
    assert v["factor"] == pytest.approx(math.sqrt(3 / 2.5e-9))  # the position NEES: the furthest below its band
    assert "conservative ×3.5e4" in v["text"] and "cdpr tune" in v["advice"]
    # without the truth, from the NIS: √(3 / 2.7e-4) = 105
    assert sigma_verdict(_nis(2.7e-4), None)["factor"] == pytest.approx(math.sqrt(3 / 2.7e-4))


def test_over_confidence_wins_and_names_the_worst_witness():
    """The issue's 8-cable run: NEES 7.7 for 3 dof (k = 1.60), velocity x 53 % inside ±2σ (k = 2.77)."""
    cons = {"position": _block(7.7, (0.80, 0.85, 0.90)), "velocity": _block(5.0, (0.53, 0.90, 0.99))}
    v = sigma_verdict(_nis(2.0), cons)  # the NIS reads conservative here: the truth decides
    assert v["sigma"] == "over-confident" and v["basis"] == "coverage"
    assert v["factor"] == pytest.approx(coverage_factor(0.53)) == pytest.approx(2.77, abs=0.01)
    assert v["text"].startswith("σ over-confident ×2.8 (velocity x: 53.0 % inside ±2σ")
    # NEES alone
    v = decide([w for w in truth_witnesses(cons) if w.basis == "nees"])
    assert v["factor"] == pytest.approx(math.sqrt(7.7 / 3))


def test_the_band_edges():
    n = 10**6  # the run's own χ² band: ±0.3 % of k at 3e6 dof; then ×1.5 either way
    just_in, just_out = (HONEST * 0.99) ** 2 * 3, (HONEST * 1.01) ** 2 * 3
    assert sigma_verdict(_nis(3.0, n=n), {"position": _block(just_in, (0.954,) * 3, n=n)})["sigma"] == "honest"
    assert sigma_verdict(_nis(3.0, n=n), {"position": _block(just_out, (0.954,) * 3, n=n)})["sigma"] == "over-confident"
    low = sigma_verdict(_nis(3.0, n=n), {"position": _block(3 / (HONEST * 1.01) ** 2, (0.954,) * 3, n=n)})
    assert low["sigma"] == "conservative"
    # NIS alone: conservative only 3 times further down
    assert sigma_verdict(_nis(3 / (HONEST * 2.9) ** 2, n=n), None)["sigma"] == "honest"
    assert sigma_verdict(_nis(3 / (HONEST * 3.1) ** 2, n=n), None)["sigma"] == "conservative"
    assert sigma_verdict({"mean": None}, None) is None


def test_smoothed_verdict_from_coverage():
    v = smoothed_verdict({"position": _block(None, (0.36, 0.9, 0.95)), "velocity": _block(None, (0.95,) * 3)})
    assert v["sigma"] == "over-confident" and v["factor"] == pytest.approx(coverage_factor(0.36))
    v = smoothed_verdict({"position": _block(None, (1.0,) * 3, (4e3, 5e3, 6e3))})
    assert v["sigma"] == "conservative" and v["factor"] == pytest.approx(6e3)


def _octo() -> Robot:
    """A suspended point-mass robot with 8 cables: exit points on two rings of radius 1.5 m at 2.5 and 3.0 m, the
    upper one turned 45°; the paper's motors."""
    ang = np.deg2rad(np.r_[0:360:90, 45:405:90])
    a = np.column_stack([1.5 * np.cos(ang), 1.5 * np.sin(ang), np.r_[[2.5] * 4, [3.0] * 4]])
    home = np.array([0.0, 0.0, 1.8])
    return Robot(name="octo", mass=3.0, exit_points=a, winch_radius=[0.036] * 8, motor_inertia=[5.12e-4] * 8,
                 l0=np.linalg.norm(a - home, axis=1), home=home, viscous_friction=[1e-3] * 8, torque_constant=[0.3] * 8,
                 coulomb_friction=[0.18] * 8)


def test_eight_cable_robot_is_called_over_confident(tmp_path):
    robot = tmp_path / "octo.toml"
    robot.write_text(robot_to_toml(_octo()))
    log = tmp_path / "circle.mcap"
    simulate(SimulateConfig(output=str(log), trajectory="circle", robot=str(robot), duration=2.0, rate=500.0,
                            min_tension=2.0, friction=False))
    m = run(EstimateConfig(log=str(log), robot=str(robot))).metrics
    v = m["verdict"]
    assert v["sigma"] == "over-confident", v
    ks = [w.k for w in truth_witnesses(m["consistency"])]
    assert v["factor"] == pytest.approx(max(ks)) and v["factor"] > HONEST
    schema = json.loads((Path(__file__).resolve().parents[1] / "schemas" / "metrics.schema.json").read_text("utf-8"))
    jsonschema.validate(json.loads(json.dumps(m)), schema)
    text = estimate_summary(m)
    assert f"verdict: σ over-confident ×{v['factor']:.1f}" in text and "try: " in text and "cdpr tune" in text
