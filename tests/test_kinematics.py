"""Kinematics core: IK rates, the five FK schemes against the truth and the paper's closed forms (eqs 45, 46
corrected per ERRATA 7), flags for infeasible/degenerate/missing samples, the FK velocity filter, the σ band."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cdpr_cli.core.kinematics import fk as K
from cdpr_cli.core.mechanics.robot import Robot

TRUTH_TOL = 1e-9  # m


def _workspace_poses(robot: Robot, n: int, rng: np.random.Generator, margin: float = 0.25) -> np.ndarray:
    """Poses inside the exit points' footprint (a shrunken copy of it) and 0.3–1.3 m below the lowest one."""
    a = robot.exit_points
    c = a[:, :2].mean(axis=0)
    w = rng.dirichlet(np.ones(robot.n), size=n)
    xy = c + (1 - 2 * margin) * (w @ a[:, :2] - c)
    z = a[:, 2].min() - 0.3 - rng.random(n)
    return np.column_stack([xy, z])


def _triangle_robot(a: np.ndarray) -> Robot:
    return Robot(name="tri", mass=1.0, exit_points=a, winch_radius=0.03, motor_inertia=1e-4,
                 l0=1.0, home=[*a[:, :2].mean(axis=0), a[:, 2].min() - 1.0])


# --------------------------------------------------------------------------------------------------
# inverse kinematics and names


def test_cable_rates_are_the_time_derivative_of_ik(paper_robot, pentagon_robot):
    rng = np.random.default_rng(3)
    for robot in (paper_robot, pentagon_robot):
        p = _workspace_poses(robot, 20, rng)
        v = rng.normal(0, 0.5, p.shape)
        ldot, thetadot = K.cable_rates(robot, p, v)
        h = 1e-6
        num = (K.inverse_kinematics(robot, p + h * v)[0] - K.inverse_kinematics(robot, p - h * v)[0]) / (2 * h)
        np.testing.assert_allclose(ldot, num, rtol=0, atol=1e-8)
        np.testing.assert_allclose(thetadot, ldot / robot.winch_radius, rtol=1e-14)


def test_scheme_names_and_default_sets(paper_robot, pentagon_robot):
    assert K.default_schemes(paper_robot) == ("FK1234", "FK123", "FK124", "FK134", "FK234")
    five = K.available_schemes(pentagon_robot)
    assert five[0] == "FK12345" and len(five) == 1 + math.comb(5, 3)
    assert K.parse_scheme(paper_robot, "fk 4,2,1") == (0, 1, 3)
    assert K.scheme_name(range(11)) == "FK1-2-3-4-5-6-7-8-9-10-11"
    for bad in ("FK12", "FK125", "FK112", "XY123", "FK"):
        with pytest.raises(ValueError):
            K.parse_scheme(paper_robot, bad)
    assert K.make_scheme(paper_robot, "FK1234").method == "eq45"
    assert K.make_scheme(pentagon_robot, "FK12345").method == "least-squares"
    assert K.make_scheme(paper_robot, "FK134").method == "trilateration"


def test_collinear_triplets_are_left_out_and_refused():
    # six exit points on a 2 x 1 frame: three along each long edge are collinear
    a = np.array([[0, 0, 2], [1, 0, 2], [2, 0, 2], [2, 1, 2], [1, 1, 2], [0, 1, 2]], dtype=float)
    robot = Robot(name="six", mass=1, exit_points=a, winch_radius=0.03, motor_inertia=1e-4, l0=1.0,
                  home=[1, 0.5, 1])
    names = K.available_schemes(robot)
    assert "FK123" not in names and "FK456" not in names and "FK124" in names
    assert len(names) == 1 + math.comb(6, 3) - 2
    with pytest.raises(ValueError, match="collinear"):
        K.make_scheme(robot, "FK123")
    p = _workspace_poses(robot, 50, np.random.default_rng(0))
    fk = K.forward_kinematics_all(robot, K.inverse_kinematics(robot, p)[0])
    assert fk.n_flagged == 0
    for s in fk:
        np.testing.assert_allclose(s.p, p, rtol=0, atol=TRUTH_TOL, err_msg=s.name)


# --------------------------------------------------------------------------------------------------
# noise-free: every scheme recovers the truth


@pytest.mark.parametrize("robot_name", ["paper_robot", "pentagon_robot"])
def test_every_scheme_recovers_noise_free_ik(robot_name, request):
    robot = request.getfixturevalue(robot_name)
    p = _workspace_poses(robot, 2000, np.random.default_rng(1))
    l, theta = K.inverse_kinematics(robot, p)
    np.testing.assert_allclose(robot.cable_lengths(theta), l, rtol=0, atol=1e-14)
    fk = K.forward_kinematics_all(robot, robot.cable_lengths(theta))
    assert fk.names == K.default_schemes(robot)
    assert fk.n_flagged == 0
    for s in fk:
        np.testing.assert_allclose(s.p, p, rtol=0, atol=TRUTH_TOL, err_msg=s.name)
    sb = K.sigma_band(fk)
    assert np.all(sb.sigma < 1e-12)


def test_coplanar_non_rectangular_all_cable_scheme(pentagon_robot):
    """Exit points at one height but not the paper's rectangle: the coplanar least-squares start."""
    a = pentagon_robot.exit_points.copy()
    a[:, 2] = 2.0
    robot = pentagon_robot.with_geometry(a, pentagon_robot.l0)
    sch = K.make_scheme(robot, "FK12345")
    assert sch.method == "least-squares" and sch.coef == (1.0,)
    p = _workspace_poses(robot, 500, np.random.default_rng(2))
    s = sch.solve(K.inverse_kinematics(robot, p)[0])
    assert s.n_flagged == 0
    np.testing.assert_allclose(s.p, p, rtol=0, atol=TRUTH_TOL)


# --------------------------------------------------------------------------------------------------
# the paper's closed forms on the rectangle, with inconsistent (noisy) lengths so that schemes differ


def _noisy_rectangle_lengths(robot: Robot, n: int = 500) -> np.ndarray:
    rng = np.random.default_rng(4)
    p = _workspace_poses(robot, n, rng)
    return K.inverse_kinematics(robot, p)[0] + rng.normal(0, 2e-3, (n, 4))


def test_fk1234_is_eq45_on_the_rectangle(paper_robot):
    a = paper_robot.exit_points
    l = _noisy_rectangle_lengths(paper_robot)
    l1, l2, l3, l4 = l.T
    # eq 45, literally
    x_p = (l1**2 - l2**2 + a[1, 0] ** 2 - a[0, 0] ** 2) / (2 * (a[1, 0] - a[0, 0]))
    y_p = (l2**2 - l3**2 + a[2, 1] ** 2 - a[1, 1] ** 2) / (2 * (a[2, 1] - a[1, 1]))
    z_p = a[3, 2] - np.sqrt(l4**2 - (x_p - a[3, 0]) ** 2 - (y_p - a[3, 1]) ** 2)
    s = K.forward_kinematics(paper_robot, l, "FK1234")
    assert s.n_flagged == 0
    np.testing.assert_allclose(s.p, np.column_stack([x_p, y_p, z_p]), rtol=0, atol=1e-12)
    # and it is not the least-squares solution (which would use all four lengths for x and y)
    shifted = paper_robot.with_geometry(a + [0.0, 1e-6, 0.0] * np.array([[0], [1], [0], [0]]), paper_robot.l0)
    assert K.make_scheme(shifted, "FK1234").method == "least-squares"
    assert np.abs(K.forward_kinematics(shifted, l).p - s.p).max() > 1e-4


def _eq46(li, lj, lk, a_jx, a_ky, a_jz):
    """Eq 46 as corrected by ERRATA 7 (l_i² − l_j²), in its own frame: a_i at the origin, a_j on x, a_k on y."""
    x_p = (li**2 - lj**2 + a_jx**2) / (2 * a_jx)
    y_p = (li**2 - lk**2 + a_ky**2) / (2 * a_ky)
    z_p = a_jz - np.sqrt(li**2 - x_p**2 - y_p**2)
    return x_p, y_p, z_p


def test_triplets_are_corrected_eq46_on_the_rectangle(paper_robot):
    a = paper_robot.exit_points
    w, d, h = a[2, 0], a[2, 1], a[0, 2]
    assert np.allclose(a, [[0, 0, h], [w, 0, h], [w, d, h], [0, d, h]])
    l = _noisy_rectangle_lengths(paper_robot)
    L = {i + 1: l[:, i] for i in range(4)}
    # FK124: the paper's own frame (a1 at the origin, a2 on x, a4 on y)
    x, y, z = _eq46(L[1], L[2], L[4], w, d, h)
    expected = {"FK124": (x, y, z)}
    # FK123: right angle at a2; rotate by +90° about a2: x' = y, y' = w − x (a3 on x', a1 on y')
    xr, yr, z = _eq46(L[2], L[3], L[1], d, w, h)
    expected["FK123"] = (w - yr, xr, z)
    # FK134: right angle at a4; x' = d − y, y' = x (a1 on x', a3 on y')
    xr, yr, z = _eq46(L[4], L[1], L[3], d, w, h)
    expected["FK134"] = (yr, d - xr, z)
    # FK234: right angle at a3; rotate by 180°: x' = w − x, y' = d − y (a4 on x', a2 on y')
    xr, yr, z = _eq46(L[3], L[4], L[2], w, d, h)
    expected["FK234"] = (w - xr, d - yr, z)
    fk = K.forward_kinematics_all(paper_robot, l, tuple(expected))
    assert fk.n_flagged == 0
    for name, (x, y, z) in expected.items():
        np.testing.assert_allclose(fk[name].p, np.column_stack([x, y, z]), rtol=0, atol=1e-12, err_msg=name)
    # with noisy lengths the four triplets really do disagree (so the comparison above means something)
    assert np.abs(fk["FK123"].p - fk["FK234"].p).max() > 1e-3


# --------------------------------------------------------------------------------------------------
# arbitrary geometries (hypothesis)


@st.composite
def _geometry_and_pose(draw, n: int):
    base = draw(st.floats(0.0, 2 * math.pi))
    gaps = [draw(st.floats(0.6, 1.4)) for _ in range(n)]
    ang = base + np.cumsum(gaps) * (2 * math.pi / sum(gaps))
    rad = np.array([draw(st.floats(0.8, 2.5)) for _ in range(n)])
    hz = np.array([draw(st.floats(1.5, 2.5)) for _ in range(n)])
    a = np.column_stack([rad * np.cos(ang), rad * np.sin(ang), hz])
    w = np.array([draw(st.floats(0.05, 1.0)) for _ in range(n)])
    xy = (w / w.sum()) @ a[:, :2]
    z = hz.min() - draw(st.floats(0.2, 2.0))
    return a, np.array([[*xy, z]])


@settings(derandomize=True, deadline=None, max_examples=150)
@given(_geometry_and_pose(3))
def test_trilateration_inverts_ik_for_any_three_cables(case):
    a, p = case
    robot = _triangle_robot(a)
    for order in ((0, 1, 2), (2, 0, 1), (1, 2, 0)):  # cable numbering must not matter
        r = robot.with_geometry(a[list(order)], robot.l0)
        s = K.forward_kinematics(r, K.inverse_kinematics(r, p)[0], "FK123")
        assert not s.flagged.any()
        np.testing.assert_allclose(s.p, p, rtol=0, atol=TRUTH_TOL)


@settings(derandomize=True, deadline=None, max_examples=150)
@given(_geometry_and_pose(5))
def test_all_cable_least_squares_inverts_ik_for_five_cables(case):
    a, p = case
    robot = Robot(name="five", mass=1.0, exit_points=a, winch_radius=0.03, motor_inertia=1e-4, l0=1.0,
                  home=[*a[:, :2].mean(axis=0), a[:, 2].min() - 1.0])
    s = K.forward_kinematics(robot, K.inverse_kinematics(robot, p)[0])
    assert s.name == "FK12345" and not s.flagged.any()
    np.testing.assert_allclose(s.p, p, rtol=0, atol=TRUTH_TOL)


def test_five_cable_least_squares_minimises_the_length_residuals(pentagon_robot):
    """With inconsistent lengths, the all-cable result is a stationary point of Σ(|p − a_i| − l_i)²."""
    rng = np.random.default_rng(5)
    p = _workspace_poses(pentagon_robot, 200, rng)
    l = K.inverse_kinematics(pentagon_robot, p)[0] + rng.normal(0, 3e-3, (200, 5))
    q = K.forward_kinematics(pentagon_robot, l).p

    def cost(x):
        return ((np.linalg.norm(x[:, None, :] - pentagon_robot.exit_points, axis=2) - l) ** 2).sum(axis=1)

    c0 = cost(q)
    for e in np.eye(3) * 1e-5:
        assert np.all(cost(q + e) >= c0 - 1e-15) and np.all(cost(q - e) >= c0 - 1e-15)


# --------------------------------------------------------------------------------------------------
# flags


def test_infeasible_lengths_are_flagged_and_clamped_not_nan(paper_robot):
    rng = np.random.default_rng(6)
    p = _workspace_poses(paper_robot, 400, rng)
    theta = K.inverse_kinematics(paper_robot, p)[1] * 1.5  # a wrong angle scale
    fk = K.forward_kinematics_all(paper_robot, paper_robot.cable_lengths(theta))
    counts = fk.flagged_counts()
    assert 0 < fk.n_flagged < 400, counts
    for s in fk:
        assert np.isfinite(s.p).all(), s.name  # clamped, never NaN
        assert not s.missing.any()
        # a clamped sample sits on the plane of its exit points' z (discriminant 0)
        if s.infeasible.any() and s.name != "FK1234":
            assert np.allclose(s.p[s.infeasible, 2], paper_robot.exit_points[0, 2])
    sb = K.sigma_band(fk)  # σ from the samples no scheme flags
    assert sb.n_used == 400 - fk.n_flagged


def test_degenerate_pose_in_the_exit_plane_is_flagged(paper_robot):
    p = np.array([[0.8, 0.9, paper_robot.exit_points[0, 2] - 1e-9], [0.8, 0.9, 1.0]])
    fk = K.forward_kinematics_all(paper_robot, K.inverse_kinematics(paper_robot, p)[0])
    for s in fk:
        assert s.flagged.tolist() == [True, False], s.name
        assert s.degenerate[0] or s.infeasible[0]


def test_missing_lengths_give_nan_positions_with_the_missing_flag(pentagon_robot):
    p = _workspace_poses(pentagon_robot, 10, np.random.default_rng(7))
    l = K.inverse_kinematics(pentagon_robot, p)[0]
    l[4, 1] = np.nan  # cable 2 missing at sample 5
    fk = K.forward_kinematics_all(pentagon_robot, l)
    for s in fk:
        uses2 = "2" in s.name[2:]
        assert s.missing.tolist() == [i == 4 and uses2 for i in range(10)], s.name
        assert np.isnan(s.p[4]).all() == uses2
        np.testing.assert_allclose(np.delete(s.p, 4, axis=0), np.delete(p, 4, axis=0), atol=TRUTH_TOL)
    sb = K.sigma_band(fk)
    assert not sb.used[4] and sb.n_used == 9 and np.isfinite(sb.sigma).all()


# --------------------------------------------------------------------------------------------------
# FK velocity baseline


def _loop_lowpass(t, u, fc, y0=0.0):
    y = np.empty_like(u)
    y[0] = y0
    for k in range(1, len(t)):
        a = 1 - math.exp(-2 * math.pi * fc * (t[k] - t[k - 1]))
        y[k] = y[k - 1] + a * (u[k] - y[k - 1])
    return y


def _jittered_times(n: int, dt: float, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.concatenate([[0.0], np.cumsum(dt * (1 + 0.4 * (rng.random(n - 1) - 0.5)))])


def test_lowpass_step_response_is_one_minus_exp_with_each_steps_own_dt():
    t = _jittered_times(400, 1e-3, 8)
    for fc in (15.0, 3.0):
        y = K.lowpass_first_order(t, np.ones((t.size, 2)), fc)
        np.testing.assert_allclose(y[:, 0], 1 - np.exp(-2 * np.pi * fc * t), rtol=0, atol=1e-13)
        np.testing.assert_array_equal(y[:, 0], y[:, 1])


def test_lowpass_matches_the_recursion_over_many_blocks():
    t = _jittered_times(20000, 2e-3, 9)  # 40 s at 15 Hz: ω t ≈ 3800, about 130 blocks
    u = np.sin(7 * t) + np.random.default_rng(9).normal(0, 0.3, t.size)
    np.testing.assert_allclose(K.lowpass_first_order(t, u, 15.0, y0=0.5), _loop_lowpass(t, u, 15.0, 0.5),
                               rtol=0, atol=1e-12)


def test_fk_velocity_of_a_ramp_is_constant_after_the_transient():
    t = _jittered_times(1000, 1e-3, 10)
    c = np.array([0.2, -0.1, 0.05])
    p = np.array([0.8, 0.9, 1.0]) + t[:, None] * c
    v = K.fk_velocity(t, p)
    # at rest before t0, the backward difference is exactly c afterwards: v = c (1 − e^{−ω (t − t0)})
    expected = c * (1 - np.exp(-2 * np.pi * 15.0 * t))[:, None]
    np.testing.assert_allclose(v, expected, rtol=0, atol=1e-12)
    assert np.abs(v[t > 0.5] - c).max() < 1e-12  # transient gone (e^{−47})
    with pytest.raises(ValueError):
        K.fk_velocity(t[::-1], p)
    with pytest.raises(ValueError):
        K.lowpass_first_order(t, p, 0.0)


# --------------------------------------------------------------------------------------------------
# σ band


def _fkset_from_offsets(p: np.ndarray, offsets: np.ndarray) -> K.FKSet:
    z = np.zeros(p.shape[0], dtype=bool)
    names = ["FK1234", "FK123", "FK124", "FK134", "FK234"][: len(offsets)]
    return K.FKSet(tuple(K.FKSolution(nm, p + o, z, z, z) for nm, o in zip(names, offsets, strict=True)),
                   "FK1234")


def test_sigma_is_the_time_average_of_the_population_std_about_the_mean():
    rng = np.random.default_rng(11)
    p = rng.random((300, 3))
    off = rng.normal(0, 1e-3, (5, 300, 3))
    sb = K.sigma_band(_fkset_from_offsets(p, off), k=2.0)
    spread = off.std(axis=0)  # ddof = 0, about the per-sample mean
    np.testing.assert_allclose(sb.spread, spread, rtol=1e-9)
    np.testing.assert_allclose(sb.sigma, spread.mean(axis=0), rtol=1e-9)
    assert (sb.sigma_x, sb.sigma_y, sb.sigma_z) == tuple(sb.sigma)
    np.testing.assert_allclose(sb.band.lower, p + off[0] - 2 * sb.sigma, rtol=0, atol=1e-15)
    np.testing.assert_allclose(sb.band.upper, p + off[0] + 2 * sb.sigma, rtol=0, atol=1e-15)
    assert sb.reference == "FK1234" and sb.k == 2.0 and sb.schemes[0] == "FK1234"


def test_sigma_of_two_schemes_at_plus_minus_delta():
    p = np.zeros((10, 3))
    delta = np.array([1e-3, 2e-3, 3e-3])
    sb = K.sigma_band(_fkset_from_offsets(p, np.stack([np.broadcast_to(delta, p.shape),
                                                       np.broadcast_to(-delta, p.shape)])), k=3)
    np.testing.assert_allclose(sb.sigma, delta, rtol=1e-12)
    np.testing.assert_allclose(sb.band.upper - sb.band.lower, np.broadcast_to(6 * delta, p.shape), rtol=1e-12)


def test_inside_fraction_per_axis():
    ref = np.zeros((100, 3))
    band = K.make_band(ref, [1.0, 1.0, 1.0], k=2)
    p = np.zeros((100, 3))
    p[:25, 0] = 2.5  # 25 % outside in x
    p[:10, 1] = -2.0  # on the bound counts as inside
    p[:50, 2] = -3.0
    np.testing.assert_allclose(K.inside_fraction(p, band), [0.75, 1.0, 0.5])
    p[0] = np.nan  # undefined samples (here an outside one) are left out of the count
    np.testing.assert_allclose(K.inside_fraction(p, band), [75 / 99, 1.0, 50 / 99])
    with pytest.raises(ValueError):
        K.inside_fraction(p[:5], band)


def test_band_refuses_degenerate_inputs():
    p = np.zeros((5, 3))
    with pytest.raises(ValueError):
        K.sigma_band(_fkset_from_offsets(p, np.zeros((1, 5, 3))))
    with pytest.raises(ValueError):
        K.sigma_band(_fkset_from_offsets(p, np.zeros((2, 5, 3))), k=0)
    z = np.zeros(5, dtype=bool)
    flagged = K.FKSet((K.FKSolution("FK1234", p, ~z, z, z), K.FKSolution("FK123", p, z, z, z)), "FK1234")
    with pytest.raises(ValueError, match="every sample"):
        K.sigma_band(flagged)


def _quantised_sigma(robot: Robot, p: np.ndarray, step: float) -> np.ndarray:
    theta = K.inverse_kinematics(robot, p)[1]
    return K.sigma_band(K.forward_kinematics_all(robot, robot.cable_lengths(step * np.round(theta / step)))).sigma


def test_without_calibration_error_the_spread_is_at_the_quantisation_level(paper_robot):
    rng = np.random.default_rng(12)
    p = _workspace_poses(paper_robot, 20000, rng)
    step = 2 * np.pi / 600  # the paper's 150 ppr encoder in 4x decoding
    q = paper_robot.winch_radius[0] * step  # cable-length quantum, 0.38 mm
    sigma = _quantised_sigma(paper_robot, p, step)
    # uniform length errors of q/√12 ≈ 0.11 mm, amplified by the schemes' geometry: same order
    assert np.all(sigma > 0.4 * q / math.sqrt(12)) and np.all(sigma < 2.5 * q / math.sqrt(12)), sigma / q
    # and the spread is proportional to the quantum
    fine = _quantised_sigma(paper_robot, p, step / 10)
    np.testing.assert_allclose(sigma / fine, 10, rtol=0.15)


def test_about_a_millimetre_of_calibration_error_gives_a_millimetre_band(paper_robot):
    """Lengths from a robot whose exit points and l0 are off by ~1 mm, FK with the nominal one (§5.2)."""
    rng = np.random.default_rng(13)
    true = paper_robot.with_geometry(paper_robot.exit_points + rng.normal(0, 1e-3, (4, 3)),
                                     paper_robot.l0 + rng.normal(0, 1e-3, 4))
    p = _workspace_poses(paper_robot, 5000, rng, margin=0.15)
    theta = K.inverse_kinematics(true, p)[1]
    sb = K.sigma_band(K.forward_kinematics_all(paper_robot, paper_robot.cable_lengths(theta)))
    assert np.all(sb.sigma > 1e-4) and np.all(sb.sigma < 1e-2), sb.sigma
