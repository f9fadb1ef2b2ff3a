"""cdpr_cli.core.evaluation.reference against closed forms and against evo's own functions (the same numbers)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cdpr_cli.core.evaluation import reference as ev

EVO_MISSING = "evo is in the test extra (pip install -e '.[test]') on Python >= 3.11, which evo needs"


def rotation(axis, deg: float) -> np.ndarray:
    a = np.asarray(axis, dtype=float)
    a = a / np.linalg.norm(a)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    th = math.radians(deg)
    return np.eye(3) + math.sin(th) * K + (1 - math.cos(th)) * K @ K


def lissajous(t: np.ndarray) -> np.ndarray:
    return np.column_stack([0.4 * np.sin(1.3 * t) + 0.8, 0.3 * np.sin(2.1 * t + 0.4) + 0.8,
                            0.1 * np.cos(0.9 * t) + 1.0])


# ----------------------------------------------------------------------------------------- association

def test_associate_interpolates_and_counts():
    t_est = np.array([0.0, 0.001, 0.002, 0.003, 0.050, 0.051])
    t_ref = np.array([-0.02, -0.005, 0.0, 0.0015, 0.003, 0.02, 0.045, 0.0505, 0.051, 0.2, np.nan])
    a = ev.associate(t_est, t_ref, max_diff=0.01)
    # nearest estimate sample within 10 ms: -0.005 (clamped to the first sample), 0.045 (across the gap)
    assert a.ref_index.tolist() == [1, 2, 3, 4, 6, 7, 8]
    assert a.n_reference == 11 and a.n_outside == 3 and a.n_gap == 1 and a.n_unmatched == 4
    x = np.column_stack([t_est * 10.0, t_est ** 0])
    got = a.interpolate(x)
    expected = np.clip(t_ref[a.ref_index], 0.0, None) * 10.0
    np.testing.assert_allclose(got[:, 0], expected, rtol=0, atol=1e-15)
    np.testing.assert_array_equal(got[:, 1], 1.0)
    # max_diff 0 keeps only exact stamps
    b = ev.associate(t_est, np.array([0.003, 0.02, 0.050]), max_diff=0.0)
    assert b.ref_index.tolist() == [0, 2]


# -------------------------------------------------------------------------------------------- Umeyama

@pytest.mark.parametrize("with_scale", [False, True])
def test_umeyama_recovers_a_known_transform(with_scale):
    rng = np.random.default_rng(3)
    x = rng.normal(size=(50, 3))
    R, t, c = rotation([0.3, -0.5, 0.8], 3.0), np.array([0.12, -0.1, 0.12]), 1.25 if with_scale else 1.0
    fit = ev.umeyama(x, c * x @ R.T + t, with_scale)
    np.testing.assert_allclose(fit.R, R, atol=1e-13)
    np.testing.assert_allclose(fit.t, t, atol=1e-13)
    assert fit.scale == pytest.approx(c, abs=1e-13)
    assert fit.angle_deg == pytest.approx(3.0, abs=1e-9)
    np.testing.assert_allclose(fit.apply(x), c * x @ R.T + t, atol=1e-13)


def test_umeyama_refuses_collinear_points():
    x = np.outer(np.linspace(0, 1, 20), [1.0, 2.0, 3.0])
    with pytest.raises(ev.DegenerateAlignment):
        ev.umeyama(x, x + 1.0)
    with pytest.raises(ev.DegenerateAlignment):
        ev.umeyama(x[:2], x[:2])


def test_rotation_uncertainty_is_the_spread_of_umeyama_fits_about_a_nearly_straight_motion():
    """σ_θ = σ/√(N(s₂² + s₃²)) against 300 Umeyama fits of noisy copies of a 0.6 m line 2 mm wide: the fitted
    rotations' spread about the line's axis (measured 9.7 mrad against 9.2 predicted), and that axis found."""
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(1)
    n, sigma = 400, 1e-4
    u = np.linspace(0.0, 1.0, n)
    base = np.c_[0.6 * u - 0.3, 2e-3 * np.sin(3 * u), 1e-3 * np.cos(5 * u)]
    vecs = np.array([Rotation.from_matrix(np.array(ev.umeyama(base + rng.normal(0, sigma, base.shape),
                                                               base + rng.normal(0, sigma, base.shape)).rotation))
                     .as_rotvec() for _ in range(300)])
    rms = math.sqrt(3 * 2) * sigma  # the 3-D residual of two noisy copies
    predicted, axis = ev.rotation_uncertainty(base, rms)
    assert abs(abs(axis[0]) - 1.0) < 1e-4
    assert predicted == pytest.approx(vecs[:, 0].std(), rel=0.15)
    assert vecs[:, 1:].std() < 0.01 * predicted  # the other two axes are fixed by the line's length
    assert ev.rotation_uncertainty(base[:, :1] * [[1.0, 0.0, 0.0]], rms)[0] == math.inf  # exactly a line


# ------------------------------------------------------------------------------------------- APE, RPE

def test_statistics_closed_form():
    s = ev.statistics(np.array([3.0, 4.0]))
    assert s == {"rmse": math.sqrt(12.5), "mean": 3.5, "median": 3.5, "std": 0.5, "min": 3.0, "max": 4.0}
    assert all(math.isnan(v) for v in ev.statistics(np.array([])).values())


def test_rpe_closed_forms():
    t = np.arange(0, 10.0, 0.01)
    ref = lissajous(t)
    pairs = ev.delta_pairs(t, 1.0)
    assert pairs[0].size == 9 and np.allclose(t[pairs[1]] - t[pairs[0]], 1.0)
    assert np.all(pairs[0][1:] == pairs[1][:-1])  # consecutive, as evo's default
    assert np.max(ev.rpe(ref + [0.2, -0.1, 0.3], ref, pairs)) < 1e-12  # a constant offset is no relative error
    drift = np.array([3e-3, -4e-3, 0.0])  # m/s: RPE over 1 s is exactly |drift| · 1 s
    np.testing.assert_allclose(ev.rpe(ref + np.outer(t, drift), ref, pairs), 5e-3, rtol=1e-9)
    # jittered stamps: pairs within 10 % of delta, never further
    tj = np.sort(t + np.random.default_rng(1).uniform(-2e-3, 2e-3, t.size))
    i, j = ev.delta_pairs(tj, 0.5)
    assert i.size >= 18 and np.all(np.abs(tj[j] - tj[i] - 0.5) <= 0.05)


# ------------------------------------------------------------------------------------------ clock offset

@pytest.mark.parametrize("offset", [0.0123, -0.2871])
def test_estimate_offset_recovers_a_clock_offset_in_another_frame(offset):
    rng = np.random.default_rng(5)
    t_est = np.arange(0.0, 12.0, 0.001)
    p_est = lissajous(t_est)
    s = np.arange(0.3, 11.5, 0.01)  # true times of the reference samples, 100 Hz
    R, tr = rotation([0.2, 1.0, -0.4], 3.0), np.array([0.2, 0.0, 0.0])
    p_ref = lissajous(s) @ R.T + tr + rng.normal(scale=50e-6, size=(s.size, 3))
    est = ev.estimate_offset(t_est, p_est, s + offset, p_ref, max_offset=1.0)
    assert abs(est.offset - offset) < 1e-5
    assert est.correlation > 0.99 and est.residual_rms < 1e-4


# ------------------------------------------------------------------------------------ the same as evo's

def test_the_same_numbers_as_evo():
    evo = pytest.importorskip("evo", reason=EVO_MISSING)  # noqa: F841
    from evo.core import geometry, metrics, trajectory

    rng = np.random.default_rng(11)
    ts = np.arange(0, 5.0, 0.01)
    ref = lissajous(ts)
    est = ref @ rotation([1, 1, 0], 2.0).T + [0.01, 0.02, -0.01] + rng.normal(scale=1e-3, size=ref.shape)
    for with_scale in (False, True):
        r, t, c = geometry.umeyama_alignment(est.T, ref.T, with_scale)
        fit = ev.umeyama(est, ref, with_scale)
        np.testing.assert_allclose(fit.R, r, atol=1e-14)
        np.testing.assert_allclose(fit.t, t, atol=1e-14)
        assert fit.scale == pytest.approx(c, abs=1e-14)
    quat = np.tile([1.0, 0, 0, 0], (ts.size, 1))
    tref = trajectory.PoseTrajectory3D(positions_xyz=ref, orientations_quat_wxyz=quat, timestamps=ts)
    test = trajectory.PoseTrajectory3D(positions_xyz=est, orientations_quat_wxyz=quat, timestamps=ts)
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((tref, test))
    mine = ev.statistics(ev.ape(est, ref))
    for k, v in mine.items():
        assert v == pytest.approx(float(ape.get_statistic(metrics.StatisticsType(k))), rel=1e-12, abs=1e-15)
    rpe = metrics.RPE(metrics.PoseRelation.translation_part, delta=25, delta_unit=metrics.Unit.frames)
    rpe.process_data((tref, test))
    mine = ev.statistics(ev.rpe(est, ref, ev.delta_pairs(ts, 0.25)))
    for k, v in mine.items():
        assert v == pytest.approx(float(rpe.get_statistic(metrics.StatisticsType(k))), rel=1e-12, abs=1e-15)
