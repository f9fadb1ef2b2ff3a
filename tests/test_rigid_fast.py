"""The rigid EKF's compiled engine (core/estimators/rigid_fast.py, _rigid_kernels.py) against the numpy reference
(rigid_ekf.run): every formulation, planar and spatial, with the Coulomb compensation and the disturbance states, the
registry's choice and `cdpr estimate --engine compiled` end to end.

How close the two can be is set by the reference itself: its A is a forward difference with h = 1e-7, so q̈'s
round-off (~1e-16) reaches A at ~1e-9, and the numpy engine's own filtered P moves by 5e-8–1e-7 of its largest entry
when x0 changes by one ulp (the coordinates by ~1e-11 of their largest, the velocities by up to 5e-8 of theirs; the
smoother, through its 1e-9 pseudo-inverse cut, by ~1e-4). The compiled engine's sums run in another order, so it
sits in that same band: the tests hold it within 10 times the reference's own band (x0 ± one ulp; 1e-8 relative
where the band is narrower) and within fixed caps (:data:`CAP`). The filtered estimate is what tells an error: a
0.1 % change of the torque σ moves the planar log's filtered x by 1.4e-4 and P by 1.5e-3 (~3e4 times the band), the
smoothed ones by less than 10 times theirs (the smoother is the numpy engine's code on either engine's predictions).
"""

from __future__ import annotations

import csv

import numpy as np
import pytest
from rigid_logs import PLANAR, estimate_metrics, planar_line
from test_rigid_ekf import _inputs

from cdpr_cli.core.estimators import ekf
from cdpr_cli.core.estimators import registry as estimators
from cdpr_cli.core.estimators import rigid_ekf as rekf

pytest.importorskip("numba")
from cdpr_cli.core.estimators import rigid_fast  # noqa: E402

SAMPLES = {"planar": 120, "spatial": 50}
BAND = 10.0  # the compiled engine within this many times the reference's own one-ulp band (x0 ± one ulp) …
FLOOR = 1e-8  # … or this (relative), whichever is larger; and never beyond the caps:
CAP = {"x": 1e-5, "P": 1e-6, "x_smooth": 1e-2, "P_smooth": 1e-2}


def _vector_diff(a: np.ndarray, b: np.ndarray, s: int) -> float:
    """The largest |a − b| over the largest |b| of its component over the log (at least 1e-12 of its block's:
    velocities, coordinates, torques)."""
    worst = 0.0
    for sl in (slice(0, s), slice(s, 2 * s), slice(2 * s, None)):
        if a[:, sl].size:
            scale = np.max(np.abs(b[:, sl]), axis=0)
            worst = max(worst, float(np.max(np.abs(a[:, sl] - b[:, sl]) / np.maximum(scale, 1e-12 * scale.max()))))
    return worst


def _matrix_diff(A: np.ndarray, B: np.ndarray, s: int) -> float:
    """The largest |A − B| over the largest |B| of each sample's matrix."""
    return float(np.max(np.max(np.abs(A - B), axis=(1, 2)) / np.max(np.abs(B), axis=(1, 2))))


def _assert_in_band(robot, fast, ref, ulp, fields=("x", "P", "x_smooth", "P_smooth"), cap=None) -> None:  # noqa: ANN001
    """Each field of the compiled estimate within max(FLOOR, BAND × the one-ulp run's difference) of the numpy
    reference's, and within its cap."""
    for f in fields:
        diff = _vector_diff if f.startswith("x") else _matrix_diff
        got = diff(getattr(fast, f), getattr(ref, f), robot.s)
        band = max(diff(getattr(u, f), getattr(ref, f), robot.s) for u in ulp)
        limit = min(max(FLOOR, BAND * band), (cap or CAP)[f])
        assert got <= limit, (f, got, band)


def _both(kind: str, form_name: str, smooth: bool = True, coulomb: bool = False, tuning=None, theta=None,  # noqa: ANN001
          sensors=None):  # noqa: ANN001
    """(robot, the numpy reference's estimate, the compiled one, the reference's from x0 one ulp off either way)."""
    robot, sim, form, tun, x0, P0, _ = _inputs(kind, form_name, 1.0 if kind == "planar" else 1.5,
                                               SAMPLES[kind])
    if tuning is not None:
        tun = tuning(robot)
        x0 = np.r_[x0, np.zeros(robot.n)]
        P0 = np.diag(np.r_[np.diag(P0), tun.disturbance.variance()])
    theta = sim.theta_measured if theta is None else theta(sim.theta_measured.copy())
    args = (robot, form, tun, sim.t, theta, sim.torque, tuple(range(robot.n)) if sensors is None else sensors)
    ref = rekf.run(*args, x0, P0, smooth=smooth, coulomb=coulomb)
    fast = rigid_fast.run(*args, x0, P0, smooth=smooth, coulomb=coulomb)
    ulp = [rekf.run(*args, x0 * (1 + e), P0, smooth=smooth, coulomb=coulomb) for e in (-1e-16, 2.2e-16)]
    return robot, ref, fast, ulp


@pytest.mark.parametrize("kind", ["planar", "spatial"])
@pytest.mark.parametrize("form_name", ["uk", "ukp", "p"])
def test_the_compiled_filter_and_smoother_are_the_numpy_engines(kind, form_name):
    robot, ref, fast, ulp = _both(kind, form_name)
    assert fast.engine == "compiled" and ref.engine == "numpy"
    _assert_in_band(robot, fast, ref, ulp)
    ok = np.isfinite(ref.nis)
    assert np.array_equal(ok, np.isfinite(fast.nis)) and ok[1:].all()
    np.testing.assert_allclose(fast.log_det_s[ok], ref.log_det_s[ok], rtol=0, atol=1e-6)
    np.testing.assert_allclose(fast.nis[ok], ref.nis[ok], rtol=0,
                               atol=max(1e-8, BAND * max(float(np.max(np.abs(u.nis[ok] - ref.nis[ok]))) for u in ulp)))
    np.testing.assert_array_equal(fast.tau, ref.tau)


def test_the_compiled_filter_compensates_coulomb_friction_as_the_reference():
    """--friction-comp coulomb: the held torques from each posterior's speeds (tanh(θ̇/ε), ε = 0.05 rad/s, so at
    rest they follow the round-off of θ̇, and the band is wider)."""
    robot, ref, fast, ulp = _both("planar", "uk", smooth=False, coulomb=True)
    _assert_in_band(robot, fast, ref, ulp, ("x", "P"), cap={"x": 1e-3, "P": 1e-3})
    band = max(float(np.max(np.abs(u.tau - ref.tau))) for u in ulp)
    np.testing.assert_allclose(fast.tau, ref.tau, rtol=0, atol=min(max(1e-12, BAND * band), 1e-3))
    assert not np.array_equal(ref.tau, _both("planar", "uk", smooth=False)[1].tau)  # the compensation acted


@pytest.mark.parametrize("kind", ["planar", "spatial"])
def test_the_compiled_filter_carries_the_disturbance_states(kind):
    def tuning(robot):  # noqa: ANN001, ANN202
        return rekf.RigidTuning(angle_var=np.full(robot.n, (2 * np.pi / 4096) ** 2 / 12),
                                torque_sigma=np.full(robot.n, 0.01),
                                disturbance=ekf.Disturbance(sigma=(0.05,) * robot.n, tau_c=0.5))

    robot, ref, fast, ulp = _both(kind, "uk", tuning=tuning)
    assert fast.x.shape[1] == 2 * robot.s + robot.n
    _assert_in_band(robot, fast, ref, ulp)
    assert np.abs(ref.x[-1, 2 * robot.s:]).max() > 0.0  # the torques moved


def test_a_missing_angle_is_skipped():
    def gaps(theta):  # noqa: ANN001, ANN202
        theta[10:20, 1] = np.nan
        theta[30, :] = np.nan
        return theta

    robot, ref, fast, ulp = _both("planar", "uk", theta=gaps, sensors=(0, 1, 3))
    assert np.isnan(fast.nis[30]) and np.isnan(ref.nis[30]) and np.isfinite(fast.nis[31])
    _assert_in_band(robot, fast, ref, ulp)


def test_a_logs_read_only_arrays_reach_the_kernel_writable(monkeypatch):
    """A log's arrays are read-only, which numba types apart from writable ones: passed as they are, the command
    line's first compiled run would build the kernel a second time (minutes) beside the one the tests warmed."""
    robot, sim, form, tun, x0, P0, _ = _inputs("planar", "uk", 1.0, 20)
    K = rigid_fast.kernels()
    flags = []

    def watched(*args):  # noqa: ANN002, ANN202
        flags.append([a.flags.writeable for a in args if isinstance(a, np.ndarray)])
        return run_steps(*args)

    run_steps = K.run_steps
    monkeypatch.setattr(K, "run_steps", watched)
    t, theta, tau = (a.copy() for a in (sim.t, sim.theta_measured, sim.torque))
    for a in (t, theta, tau):
        a.flags.writeable = False
    est = rigid_fast.run(robot, form, tun, t, theta, tau, (0, 1, 2, 3), x0, P0)
    assert flags and all(all(f) for f in flags)
    ref = rigid_fast.run(robot, form, tun, sim.t, sim.theta_measured, sim.torque, (0, 1, 2, 3), x0, P0)
    np.testing.assert_array_equal(est.x, ref.x)


def test_build_makes_the_kernel_every_run_calls(monkeypatch):
    """rigid_fast.build (a batch's or sweep's up-front build) leaves the kernels built, with the argument types of a
    spatial run under another formulation and options: that run adds no second build."""
    from numba import typeof

    K = rigid_fast.kernels()
    types: list[tuple] = []

    def watched(*args):  # noqa: ANN002, ANN202
        types.append(tuple(typeof(a) for a in args))
        return run_steps(*args)

    run_steps = K.run_steps
    monkeypatch.setattr(K, "run_steps", watched)
    rigid_fast.build()
    robot, sim, form, tun, x0, P0, _ = _inputs("spatial", "ukp", 1.5, 6)
    rigid_fast.run(robot, form, tun, sim.t, sim.theta_measured, sim.torque, (0, 2, 5), x0, P0, smooth=True,
                   coulomb=True)
    assert len(types) == 2 and types[0] == types[1], types
    monkeypatch.undo()
    assert rigid_fast.built()


def test_a_diverged_pass_is_not_smoothed():
    """A state that turns non-finite ends the compiled pass; the smoother is not run on the rows it never reached (it
    failed in LAPACK, and the divergence lost its time): the caller's check then names the first bad sample."""
    robot, sim, form, tun, x0, P0, _ = _inputs("planar", "uk", 1.0, 60)
    tau = sim.torque.copy()
    tau[30:] = 1e200
    est = rigid_fast.run(robot, form, tun, sim.t, sim.theta_measured, tau, (0, 1, 2, 3), x0, P0, smooth=True)
    bad = ~np.isfinite(est.x).all(axis=1)
    assert bad.any() and not bad[:30].any() and bad[int(np.argmax(bad)):].all()
    assert est.x_smooth is None


def test_progress_covers_both_passes():
    robot, sim, form, tun, x0, P0, _ = _inputs("planar", "uk", 1.0, SAMPLES["planar"])
    heard: list[int] = []
    rigid_fast.run(robot, form, tun, sim.t, sim.theta_measured, sim.torque, (0, 1), x0, P0, smooth=True,
                   report=heard.append)
    assert sum(heard) == 2 * sim.t.size


def test_the_registry_gives_the_compiled_ekf_on_request_and_auto_on_a_long_log():
    uk = estimators.filter_kind("ekf-uk")
    assert estimators.choose_rigid(uk, "compiled").engine == "compiled"
    assert estimators.choose_rigid(uk, "auto").engine == "numpy"  # a short log: no build
    long = estimators.choose_rigid(uk, "auto", steps=estimators.RIGID_BUILD_BREAK_EVEN_STEPS)
    assert long.engine == "compiled" and long.predictor is rekf.predict
    assert estimators.choose_rigid(uk, "numpy").engine == "numpy"
    with pytest.raises(ValueError, match="UKF-UK has no compiled kernels"):
        estimators.choose_rigid(estimators.filter_kind("ukf-uk"), "compiled")


def _table(path) -> tuple[list[str], np.ndarray]:  # noqa: ANN001
    rows = [r for r in csv.reader(line for line in path.read_text().splitlines() if not line.startswith("#"))]
    return rows[0], np.array([[float(v) if v else np.nan for v in r] for r in rows[1:]])


def test_cdpr_estimate_engine_compiled_writes_the_numpy_engines_estimate(tmp_path):
    log = planar_line(tmp_path, slice(0, 150))
    m = {e: estimate_metrics(log, PLANAR, tmp_path / e, "--engine", e, "--smoother", "rts", "--format", "csv")
         for e in ("numpy", "compiled")}
    assert m["compiled"]["timing"]["engine"] == "compiled" and m["numpy"]["timing"]["engine"] == "numpy"
    names, a = _table(tmp_path / "compiled" / "estimate.csv")
    names_ref, b = _table(tmp_path / "numpy" / "estimate.csv")
    assert names == names_ref and a.shape == b.shape
    scale = np.nanmax(np.abs(b), axis=0)
    for j, name in enumerate(names):
        tol = (CAP["x_smooth"] if "smooth" in name else 1e-6) * max(scale[j], 1e-300)
        assert np.nanmax(np.abs(a[:, j] - b[:, j])) <= tol, name
        assert np.array_equal(np.isnan(a[:, j]), np.isnan(b[:, j])), name


def test_a_first_build_is_said_before_the_bar_stops_for_it(tmp_path, monkeypatch):
    """numba builds the rigid kernels for minutes on a machine's first compiled run, the bar still: `estimate` says so
    first, in one line on stderr (none with -q, none once built: numba's own cache index answers)."""
    from click.testing import CliRunner

    from cdpr_cli.cli import cli

    log = planar_line(tmp_path, slice(0, 80))
    robot, sim, form, tun, x0, P0, _ = _inputs("planar", "uk", 1.0, 20)
    rigid_fast.run(robot, form, tun, sim.t, sim.theta_measured, sim.torque, (0, 1), x0, P0)
    assert rigid_fast.built()  # the run above built (or loaded) them

    def stderr(*extra: str, built: bool) -> str:
        monkeypatch.setattr(rigid_fast, "built", lambda: built)
        res = CliRunner().invoke(cli, ["estimate", str(log), "--robot", str(PLANAR), "--engine", "compiled",
                                       "--no-figures", "-o", str(tmp_path / f"out{len(extra)}{built}"), *extra])
        assert res.exit_code == 0, res.output
        return res.stderr

    lines = [s for s in stderr(built=False).splitlines() if "building the compiled rigid filter" in s]
    assert len(lines) == 1 and "80-sample log" in lines[0], lines
    assert "building" not in stderr(built=True)
    assert "building" not in stderr("-q", built=False)
