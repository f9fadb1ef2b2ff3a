"""The sensors tuning (cdpr_cli/core/estimators/tuning.py): where R and Q come from, and the tuning files that ask for
it."""

from __future__ import annotations

import json

import numpy as np
import pytest

from cdpr_cli.config import load_tuning
from cdpr_cli.core.estimators import tuning as T
from cdpr_cli.errors import ConfigError


def _quantised(step, n=4000, seed=0):
    rng = np.random.default_rng(seed)
    theta = np.cumsum(rng.normal(0, 3 * step, (n, 2)), axis=0)  # a wandering angle, several counts a sample
    return step * np.round(theta / step)


def test_step_inferred_from_the_readings():
    step = 2 * np.pi / 600
    th = _quantised(step)
    res = T.angle_resolution(th, {})
    np.testing.assert_allclose(res.step, step, rtol=1e-9)
    assert "inferred" in res.source and "600" in res.source
    assert np.all(res.noise == 0)


def test_unquantised_noisy_readings_give_their_noise():
    rng = np.random.default_rng(2)
    t = np.linspace(0, 4, 4000)
    th = np.column_stack([np.sin(t), np.cos(t)]) + rng.normal(0, 1e-4, (t.size, 2))
    res = T.angle_resolution(th, {})
    assert np.all(res.step == 0)
    np.testing.assert_allclose(res.noise, 1e-4, rtol=0.1)


def test_the_log_description_and_the_counts_option_win_over_inference():
    th = _quantised(2 * np.pi / 600)
    meta = {"simulate_settings": json.dumps({"angle_sensor": {"kind": "resolver", "step_rad": 1e-4,
                                                              "noise_rad": 5e-5}})}
    res = T.angle_resolution(th, meta)
    assert np.all(res.step == 1e-4) and np.all(res.noise == 5e-5) and "resolver" in res.source
    res = T.angle_resolution(th, meta, (4096.0,))
    np.testing.assert_allclose(res.step, 2 * np.pi / 4096)
    assert res.source == "--counts-per-rev 4096"


def test_sensors_tuning_values(paper_robot):
    step = 2 * np.pi / 600
    ang = T.AngleResolution(np.full(4, step), np.zeros(4), "test")
    spec = load_tuning("sensors").sensors
    tun = T.sensors_tuning(paper_robot, 1e-3, ang, np.full(4, 3e-3), "test", spec)
    assert tun.r == pytest.approx(step**2 / 12)  # 9.14e-6 rad², the figure
    J_eff = paper_robot.motor_inertia[0] + paper_robot.winch_radius[0] ** 2 * paper_robot.mass
    a = np.hypot(3e-3, spec.model_torque) / J_eff
    assert tun.q.thetad == pytest.approx((1e-3 * a) ** 2)
    assert tun.q.pd == pytest.approx((1e-3 * paper_robot.winch_radius[0] * a) ** 2)
    assert tun.constraints is not None and len(tun.notes) == 3
    # a 600-count encoder resolves 0.38 mm of cable: the default disturbance prior is not carried, and it says so
    assert tun.disturbance is None and "the angles resolve 0.377 mm of cable" in tun.notes[2]
    fine = T.AngleResolution(np.full(4, 2 * np.pi / 2**16), np.zeros(4), "test")  # 16 bits: 3.5 µm
    dist = T.sensors_tuning(paper_robot, 1e-3, fine, np.full(4, 3e-3), "test", spec).disturbance
    assert dist is not None and dist.sigma == tuple(paper_robot.coulomb_friction) and dist.tau_c == 0.1


def test_tuning_files(tmp_path):
    assert load_tuning("paper").tuning.constraints is None  # the paper's filter, unchanged
    assert load_tuning("sensors").tuning is None and load_tuning("sensors").sensors is not None
    p = tmp_path / "mine.toml"
    p.write_text('[sensors]\nmodel_torque = 0.02\n[P0]\npd = 1\nthetad = 1\np = 1\ntheta = 1\n')
    with pytest.raises(ConfigError, match="constraints"):
        load_tuning(p)
    p.write_text('[sensors]\nmodel_torque = 0.02\n[Q]\npd = 1\nthetad = 1\np = 1\ntheta = 1\n[R]\ntheta = 1\n'
                 '[P0]\npd = 1\nthetad = 1\np = 1\ntheta = 1\n[constraints]\nphi = 1e-14\nphi_dot = 1e-12\n')
    with pytest.raises(ConfigError):
        load_tuning(p)
    p.write_text('[Q]\npd = 1\nthetad = 1\np = 1\ntheta = 1\n[R]\ntheta = 1\n'
                 '[P0]\npd = 1\nthetad = 1\np = 1\ntheta = 1\n[constraints]\nphi = 1e-14\nphi_dot = 1e-12\n')
    t = load_tuning(p).tuning
    assert t.constraints.phi == 1e-14 and t.constraints.phi_dot == 1e-12
