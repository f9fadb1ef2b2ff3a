"""The rigid-platform EKF, compiled: :func:`cdpr_cli.core.estimators.rigid_ekf.run`'s forward pass in numba
(:mod:`cdpr_cli.core.estimators._rigid_kernels`, imported on the first run), its RTS smoother the numpy one
(:func:`cdpr_cli.core.estimators.rigid_ekf.smooth_pass`) on the kernel's stored predictions and cross-covariances.

The same equations as the numpy reference, term for term: eq 33's step with the formulation's q̈ (penalty, UK, UKP on
the augmented system), A and Γ by :func:`~cdpr_cli.core.estimators.rigid_ekf.linearised_step`'s forward differences
with the same steps (:data:`~cdpr_cli.core.estimators.rigid_ekf.JACOBIAN_STEP`), Q = Γ Σ_τ Γᵀ, the disturbance states,
the Coulomb compensation's held torques, Joseph's correction on the observed angles (a rounded reading's ν and R
by the tuning's quantisation step), NIS and log det S. The two engines' numbers differ by round-off only, which the
difference Jacobian amplifies by ~1/h: the numpy reference's own estimates move as much when x0 changes by one ulp
(tests/test_rigid_fast.py holds the two within that band).

What a run holds: as the numpy reference, every posterior (x, P) and, with the smoother, every prediction's
(x⁻, P⁻) and A P (:func:`cdpr_cli.core.estimators.rigid_ekf.held_bytes`).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from cdpr_cli.core.estimators import ekf_fast
from cdpr_cli.core.estimators import rigid_ekf as rekf
from cdpr_cli.core.mechanics import rigid as rg

CHUNK = 16 * rekf.REPORT_EVERY  # steps a kernel call runs between two progress reports


def kernels():  # noqa: ANN201 - the numba module
    """The kernels' module (importing it loads numba and the cached builds)."""
    from cdpr_cli.core.estimators import _rigid_kernels

    return _rigid_kernels


def built() -> bool:
    """Whether numba's cache holds this machine's build of the kernels (a first run builds them, for minutes)."""
    return ekf_fast.on_disk(kernels().run_steps)


def build() -> None:
    """Build (or load) the kernels by running them on a few samples of a planar robot of four cables: a run's argument
    types are the same for every platform kind, formulation and option, so this is the build later runs find in
    numba's cache."""
    from cdpr_cli.core.mechanics.formulations import UdwadiaKalaba
    from cdpr_cli.core.mechanics.robot import Robot

    a = np.array([[0.0, 2.0, 0.0], [2.0, 2.0, 0.0], [2.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    b = np.array([[-0.1, 0.05], [0.1, 0.05], [0.1, -0.05], [-0.1, -0.05]])
    home = np.array([1.0, 1.0])
    l0 = np.linalg.norm(home + b - a[:, :2], axis=1)
    cables = Robot(name="build", mass=1.5, exit_points=a, winch_radius=[0.036] * 4, motor_inertia=[5e-4] * 4,
                   l0=l0, home=[1.0, 1.0, 0.0])
    robot = rg.RigidRobot(cables=cables, platform=rg.RigidPlatform(kind="planar", mass=1.5, inertia=[[6e-3]],
                                                                  centre_of_mass=[0.0, 0.0], attachments=b))
    s, n = robot.s, robot.n
    t = np.arange(4) * 1e-3
    theta = np.zeros((t.size, n))
    tuning = rekf.RigidTuning(angle_var=np.full(n, 1e-8), torque_sigma=np.full(n, 0.01))
    x0 = np.concatenate([np.zeros(s), home, [0.0], np.zeros(n)])
    run(robot, UdwadiaKalaba(chi=500.0, phi=500.0), tuning, t, theta, np.zeros((t.size, n)), tuple(range(n)), x0,
        np.eye(2 * s) * 1e-6)


def model(robot: rg.RigidRobot) -> tuple:
    """The kernels' robot: (kind 1 spatial / 0 planar, dim, rotation coordinates, n, s, levers b − c (n, dim), exit
    points (n, dim), l0, winch radii, motor inertias, mass, inertia (k × k), viscous c, g (dim), 0, the augmentation
    k of UK's M_e + k e eᵀ)."""
    p, c = robot.platform, robot.cables

    def arr(v) -> np.ndarray:  # noqa: ANN001
        return np.array(v, dtype=float)  # a writable copy (the robot's arrays are frozen)

    return (1 if robot.kind == "spatial" else 0, p.dim, p.n_rot, robot.n, robot.s, arr(p.lever), arr(robot.exits),
            arr(c.l0), arr(c.winch_radius), arr(c.motor_inertia), float(p.mass), arr(p.inertia),
            arr(c.viscous_friction), arr(robot.gravity_vector), 0.0, float(robot.augmentation()))


def coulomb_law(robot: rg.RigidRobot) -> np.ndarray:
    """(4, n) the Coulomb law's rows F̄_C, ripple ρ, periods N, phase φ (:meth:`Robot.coulomb_level`)."""
    c = robot.cables
    n = robot.n
    return np.array([np.broadcast_to(np.asarray(v, float), (n,)) for v in
                     (c.coulomb_friction, c.coulomb_ripple, c.cogging_periods, c.cogging_phase)])


def formulation(form) -> np.ndarray:  # noqa: ANN001
    """[kernel code, c1, c2, c3] of a formulation (its ``kernel`` and ``coefficients()``); ValueError for one
    without kernels (the projection model)."""
    code = getattr(form, "kernel", None)
    if code is None:
        raise ValueError(f"the {form.name} formulation has no compiled kernels")
    return np.array([float(code), *form.coefficients()])


def run(robot: rg.RigidRobot, form, tuning: rekf.RigidTuning, t: np.ndarray, theta: np.ndarray,  # noqa: ANN001
        tau: np.ndarray, sensors: tuple[int, ...], x0: np.ndarray, P0: np.ndarray, smooth: bool = False,
        report: Callable[[int], None] | None = None, coulomb: bool = False) -> rekf.RigidEstimate:
    """:func:`cdpr_cli.core.estimators.rigid_ekf.run` (the EKF's time update) with the forward pass compiled: the
    same arguments and result. A state that turns non-finite ends the pass there (the later rows NaN, and no smoothing:
    the divergence check names the time)."""
    report = report or (lambda k: None)
    K = kernels()
    s, n, N = robot.s, robot.n, t.shape[0]
    ns = tuning.state_size(s, n)
    dist = tuning.disturbance
    dvec = np.ones(1) if dist is None else np.r_[float(dist.tau_c), dist.variance()]
    X, PP = np.full((N, ns), np.nan), np.full((N, ns, ns), np.nan)
    nis, lds = np.full(N, np.nan), np.full(N, np.nan)
    shape = (N, ns) if smooth else (1, 1)
    Xp, Pp, Cr = np.full(shape, np.nan), np.full(shape + shape[1:], np.nan), np.full(shape + shape[1:], np.nan)
    X[0], PP[0] = np.asarray(x0, float), np.asarray(P0, float)
    # writable C-ordered copies: a log's arrays are read-only, which numba types apart (a second kernel build)
    t_, theta_, tau_ = (np.require(a, float, ["C", "W", "O"]) for a in (t, theta, tau))
    args = (t_, theta_, tau_,
            np.asarray(sensors, dtype=np.int64), bool(coulomb), float(rekf.ekf.FRICTION_EPS), coulomb_law(robot),
            float(rekf.JACOBIAN_STEP), np.asarray(tuning.torque_sigma, float) ** 2, dvec,
            np.array(tuning.angle_var, dtype=float), np.ascontiguousarray(tuning.quant_table()), model(robot),
            formulation(form))
    k, stop, hi = 1, N, N
    while k < N:
        hi = min(N, k + CHUNK)
        stop = K.run_steps(k, hi, *args, X, PP, nis, lds, smooth, Xp, Pp, Cr)
        report(hi - k)
        if stop < hi:  # not finite: the rest stays NaN, as the numpy pass's would turn
            X[stop + 1:], PP[stop + 1:] = np.nan, np.nan
            break
        k = hi
    report(1)  # sample 0, where the filter starts
    held = rekf.held_torques(robot, X, tau, coulomb)
    if not smooth or stop < hi:  # a pass ended early is not smoothed: the caller's divergence check names its time
        return rekf.RigidEstimate(t, X, PP, nis, held, log_det_s=lds, engine="compiled")
    return rekf.RigidEstimate(t, X, PP, nis, held, *rekf.smooth_pass(X, PP, Xp, Pp, Cr, report), log_det_s=lds,
                              engine="compiled")
