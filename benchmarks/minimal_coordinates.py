"""A prototype EKF in minimal coordinates for the point-mass robot (issue 26): is σ honest along the arc two cables
leave free once there are no constraint pseudo-measurements?

The shipped filters run on the redundant x = [q̇; q], q = [p; θ], and hold it on l_i(p) = l0_i + r_i θ_i with tight
linearised pseudo-measurements; with two of four cables measured those updates remove the variance the prediction
adds along the free arc (benchmarks/RESULTS.md, issue 26). Here the state is x = [ṗ; p] (6), optionally with a
first-order Gauss–Markov disturbance torque d per motor (as :class:`cdpr_cli.core.estimators.ekf.Disturbance`), and
θ_i = (l_i(p) − l0_i)/r_i is a function of p, so there is nothing left to constrain:

* dynamics: the projection model (paper eqs 5–7, :class:`cdpr_cli.core.mechanics.formulations.Projection`, the
  simulator's :class:`cdpr_cli.core.simulation.simulate.Plant`): M̄ p̈ = Uᵀ diag(1/r)(τ + d − c θ̇ − F_C(θ̇) − J Ṫż)
  − m g e_z, M̄ = m I + Σ J_i/r_i² u_i u_iᵀ, θ̇ = U ṗ / r, Ṫż_i = (|ṗ|² − (u_i·ṗ)²)/(l_i r_i); F_C the
  compensation's F_C tanh(θ̇/ε) of eq 48 (``--friction-comp coulomb``) or none;
* step: constant acceleration over Δt (p ← p + Δt ṗ + Δt²/2 p̈, ṗ ← ṗ + Δt p̈), its Jacobian by central
  differences in p and ṗ and analytically in τ (Γ = ∂p̈/∂τ = M̄⁻¹ Uᵀ diag(1/r));
* Q = G Σ_τ Gᵀ, G = [Δt Γ; Δt²/2 Γ]: the `sensors` tuning's own torque σ per motor (effort noise and model torque,
  :attr:`Tuning.torque_sigma`) held over the step; d adds σ_d²(1 − φ²);
* measurement: the observed angles θ_j = h_j(p) with H_j = u_jᵀ/r_j, R the tuning's angle variance (no repeat
  weighting of quantised readings); Joseph update;
* RTS smoother on the stored priors, posteriors and step Jacobians.

Before filtering, :func:`dynamics_check` compares the model's accelerations at the true states and logged torques
with the truth's (its velocity differences), with the true friction and with the filter's compensation: how far
the physics is the simulator's, and how large the torque error the compensation leaves is. Each case prints
position/velocity RMS, 2σ coverage per axis and NEES of the filter and the smoother, and the shipped EKF-UK's for
the same log (the compiled engine, `cdpr estimate`'s numbers). Diagnostics: ``--oracle`` gives the filter (and
the shipped EKF-UK, as a ``[cogging]`` table and eq 48's ε) the simulator's true friction; ``--substeps`` sub-steps
the prediction (the true ε makes the Coulomb term stiff); ``--hold-coulomb`` leaves ∂F_C/∂θ̇ out of the Jacobian, as
the shipped filters' input does; ``--bias MOTOR:NM`` adds a constant torque error to one motor's input;
``--budget N`` sums the free arc's variance that the time updates add and the angle corrections remove.
Results: benchmarks/RESULTS.md.

    cdpr simulate --trajectory circle --sensor resolver --friction --rate 500 --duration 120 -o /tmp/circle120.mcap
    PYTHONPATH=$PWD python benchmarks/minimal_coordinates.py --log /tmp/circle120.mcap --sensors 1,3 \
        --friction-comp coulomb [--shipped] [--d 0.18:0.1] [--d-motors unmeasured] [--p0-scale 100] \
        [--model-torque 0.05] [--substeps 5] [--oracle] [--hold-coulomb] [--bias 2:0.02] [--budget 4000]
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import json
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from unittest import mock

import numpy as np

import cdpr
from cdpr_cli.core.estimators.ekf import FRICTION_EPS, FilterConfig
from cdpr_cli.core.evaluation.metrics import nees
from cdpr_cli.core.mechanics.model import cable_geometry
from cdpr_cli.core.mechanics.robot import Robot
from cdpr_cli.core.simulation.simulate import MotorFriction, Plant
from cdpr_cli.jobs import prepare as prepare_job
from cdpr_cli.jobs.estimate_config import EstimateConfig

ROOT = Path(__file__).resolve().parents[1]
FD_STEP = (1e-6, 1e-5)  # central-difference steps in p (m) and ṗ (m/s)


@dataclass(frozen=True)
class MinimalModel:
    """The reduced point-mass dynamics of the module docstring, vectorised over states."""

    robot: Robot
    plant: Plant  # its accelerations with the filter's friction model (viscous + the compensation's Coulomb)
    viscous: Plant  # the same without the Coulomb term
    # the Jacobian with the Coulomb torque held at the estimate's value, as the shipped filters' input (eq 48 is
    # subtracted from τ at the estimated speed, so their A has no ∂F_C/∂θ̇); False: its F_C/ε damping included
    hold_coulomb: bool = False

    @classmethod
    def of(cls, robot: Robot, coulomb: bool, eps: float = FRICTION_EPS, ripple: float = 0.0, cogging: float = 0.0,
           phase: float = 0.0, hold_coulomb: bool = False) -> MinimalModel:
        """The filter's model (``coulomb``: eq 48's compensation, smooth sign width ``eps``); the ripple terms give
        the simulator's true friction instead (:func:`dynamics_check`)."""
        fr = MotorFriction.of(robot, coulomb, ripple=ripple, cogging=cogging, epsilon=eps, phase=phase)
        return cls(robot, Plant(robot, fr), Plant(robot, MotorFriction.of(robot, False)), hold_coulomb)

    def coulomb(self, p: np.ndarray, v: np.ndarray) -> np.ndarray:
        """The model's Coulomb torque (n,) at one state: its friction less the viscous part."""
        rb, fr = self.robot, self.plant.friction
        l, U = cable_geometry(rb, p)
        omega = U @ v / rb.winch_radius
        return fr.torque((l - rb.l0) / rb.winch_radius, omega) - fr.viscous * omega

    def accel(self, p: np.ndarray, v: np.ndarray, tau: np.ndarray) -> np.ndarray:
        """p̈ (N, 3) at positions, velocities (N, 3) and motor torques (N, n)."""
        return self.plant.accelerations(p, v, tau)[0]

    def torque_gain(self, p: np.ndarray) -> np.ndarray:
        """Γ = ∂p̈/∂τ = M̄⁻¹ Uᵀ diag(1/r) (3, n) at one position."""
        rb = self.robot
        _, U = cable_geometry(rb, p)
        Mbar = rb.mass * np.eye(3) + (U.T * (rb.motor_inertia / rb.winch_radius**2)) @ U
        return np.linalg.solve(Mbar, U.T / rb.winch_radius)

    def step(self, x: np.ndarray, tau: np.ndarray, dt: float, phi: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """x = [ṗ; p; d] one step of ``dt`` ahead under held ``tau`` (d decays by φ), the step's Jacobian and Γ."""
        n = self.robot.n
        v, p = x[:3], x[3:6]
        d = x[6:] if x.size > 6 else np.zeros(n)
        hp, hv = FD_STEP
        E = np.eye(3)
        # one batched call: the state, then ± each position and each velocity coordinate
        P = np.vstack([p, p + hp * E, p - hp * E, np.tile(p, (6, 1))])
        V = np.vstack([v, np.tile(v, (6, 1)), v + hv * E, v - hv * E])
        if self.hold_coulomb:
            a_all = self.viscous.accelerations(P, V, np.tile(tau + d - self.coulomb(p, v), (13, 1)))[0]
        else:
            a_all = self.accel(P, V, np.tile(tau + d, (13, 1)))
        a = a_all[0]
        Ap = (a_all[1:4] - a_all[4:7]).T / (2 * hp)  # ∂p̈/∂p
        Av = (a_all[7:10] - a_all[10:13]).T / (2 * hv)  # ∂p̈/∂ṗ
        G = self.torque_gain(p)
        h2 = 0.5 * dt * dt
        x_new = np.concatenate([v + dt * a, p + dt * v + h2 * a] + ([phi * d] if x.size > 6 else []))
        F = np.eye(x.size)
        F[:3, :3] += dt * Av
        F[:3, 3:6] += dt * Ap
        F[3:6, :3] += dt * np.eye(3) + h2 * Av
        F[3:6, 3:6] += h2 * Ap
        if x.size > 6:
            F[:3, 6:] = dt * G
            F[3:6, 6:] = h2 * G
            F[6:, 6:] *= phi
        return x_new, F, G


def process_noise(G: np.ndarray, dt: float, torque_var: np.ndarray, d_q: np.ndarray | None) -> np.ndarray:
    """Q = B Σ_τ Bᵀ with B = [Δt Γ; Δt²/2 Γ] (a torque error held over the step), plus the disturbance's σ²(1 − φ²)."""
    B = np.vstack([dt * G, 0.5 * dt * dt * G])
    Q = (B * torque_var) @ B.T
    if d_q is None:
        return Q
    out = np.zeros((6 + d_q.size, 6 + d_q.size))
    out[:6, :6] = Q
    out[6:, 6:] = np.diag(d_q)
    return out


@dataclass
class Run:
    """Filter (and smoother) output of :func:`run`."""

    x: np.ndarray  # (N, m) posteriors
    P: np.ndarray  # (N, m, m)
    xs: np.ndarray | None = None
    Ps: np.ndarray | None = None
    nis: float = float("nan")
    seconds: float = 0.0
    budget: dict | None = None  # the free arc's position variance added by the time updates, removed by corrections


def run(model: MinimalModel, t: np.ndarray, theta: np.ndarray, tau: np.ndarray, sensors: list[int], r_var: np.ndarray,
        torque_var: np.ndarray, x0: np.ndarray, P0: np.ndarray, d_sigma: float | np.ndarray = 0.0, d_tau: float = 1.0,
        smooth: bool = True, budget: int = 0, substeps: int = 1) -> Run:
    """The minimal-coordinate EKF over the log (angles ``theta`` of ``sensors`` (0-based), input torques ``tau``
    at each sample, held to the next) and, with ``smooth``, the RTS smoother. ``budget`` N > 0 (two sensors): sum
    over the first N samples the variance along the free direction u_a × u_b (at the estimate) that each time
    update adds and each angle correction removes. ``substeps``: each step predicted in that many equal parts (the
    Coulomb term's smooth sign is stiff: F_C/ε through a cable is a damping rate of ~800/s at ε = 0.05 rad/s)."""
    rb = model.robot
    n, N = rb.n, t.size
    d_var = np.broadcast_to(np.asarray(d_sigma, dtype=float) ** 2, (n,))  # per motor; 0: no disturbance there
    m = 6 + (n if np.any(d_var > 0) else 0)
    x = np.zeros(m)
    x[:6] = x0
    P = np.zeros((m, m))
    P[:6, :6] = P0
    if m > 6:
        P[6:, 6:] = np.diag(d_var)
    xf, Pf = np.empty((N, m)), np.empty((N, m, m))
    xp, Pp, Fs = np.empty((N, m)), np.empty((N, m, m)), np.empty((N, m, m))
    obs = np.asarray(sensors)
    nis_sum, nis_n = 0.0, 0
    start = time.perf_counter()
    along = {"predict": 0.0, "correct": 0.0, "samples": min(budget, N)}

    def var_f(x: np.ndarray, P: np.ndarray) -> float:
        _, U = cable_geometry(rb, x[3:6])
        f = np.cross(U[sensors[0]], U[sensors[1]])
        f /= np.linalg.norm(f)
        return float(f @ P[3:6, 3:6] @ f)

    for k in range(N):
        counted = k < budget
        if counted:
            v0 = var_f(x, P)
        if k:
            h = (t[k] - t[k - 1]) / substeps
            phi = float(np.exp(-h / d_tau))
            d_q = d_var * (1 - phi * phi) if m > 6 else None
            F_step = np.eye(m)
            for _ in range(substeps):
                x, F, G = model.step(x, tau[k - 1], h, phi)
                P = F @ P @ F.T + process_noise(G, h, torque_var, d_q)
                F_step = F @ F_step
            Fs[k] = F_step
        xp[k], Pp[k] = x, P
        if counted:
            v1 = var_f(x, P)
            along["predict"] += v1 - v0
        y = theta[k, obs]
        ok = np.isfinite(y)
        if np.any(ok):
            j = obs[ok]
            l, U = cable_geometry(rb, x[3:6])
            H = np.zeros((j.size, m))
            H[:, 3:6] = U[j] / rb.winch_radius[j, None]
            nu = y[ok] - (l[j] - rb.l0[j]) / rb.winch_radius[j]
            S = H @ P @ H.T + np.diag(r_var[j])
            K = np.linalg.solve(S, H @ P).T
            x = x + K @ nu
            IKH = np.eye(m) - K @ H
            P = IKH @ P @ IKH.T + (K * r_var[j]) @ K.T
            P = 0.5 * (P + P.T)
            nis_sum += float(nu @ np.linalg.solve(S, nu))
            nis_n += j.size
        if counted:
            along["correct"] += var_f(x, P) - v1
            along["sigma_end_mm"] = float(np.sqrt(var_f(x, P)) * 1e3)
        xf[k], Pf[k] = x, P
    out = Run(xf, Pf, nis=nis_sum / max(nis_n, 1), budget=along if budget else None)
    if smooth:
        xs, Ps = xf.copy(), Pf.copy()
        for k in range(N - 2, -1, -1):
            if m > 6 and np.any(d_var == 0):  # motors without d: those states have no variance, P⁻ is singular
                C = Pf[k] @ Fs[k + 1].T @ np.linalg.pinv(Pp[k + 1], hermitian=True)
            else:
                C = np.linalg.solve(Pp[k + 1], Fs[k + 1] @ Pf[k]).T  # P_f Fᵀ (P⁻)⁻¹
            xs[k] = xf[k] + C @ (xs[k + 1] - xp[k + 1])
            Ps[k] = Pf[k] + C @ (Ps[k + 1] - Pp[k + 1]) @ C.T
        out.xs, out.Ps = xs, Ps
    out.seconds = time.perf_counter() - start
    return out


def scores(x: np.ndarray, P: np.ndarray, p_true: np.ndarray, v_true: np.ndarray) -> dict:
    """RMS (mm, mm/s), 2σ coverage per axis and mean NEES of position and velocity against the truth."""
    out = {}
    for name, sl, ref in (("pos", slice(3, 6), p_true), ("vel", slice(0, 3), v_true)):
        e = x[:, sl] - ref
        cov = P[:, sl, sl]
        sig = np.sqrt(np.einsum("kii->ki", cov))
        out[f"{name}_rms"] = list(np.sqrt(np.mean(e * e, axis=0)) * 1e3)
        out[f"{name}_cov"] = list(np.mean(np.abs(e) <= 2 * sig, axis=0))
        out[f"{name}_nees"] = float(np.nanmean(nees(e, cov)))
        out[f"{name}_sigma_med"] = list(np.median(sig, axis=0) * 1e3)
    return out


def free_variance(robot: Robot, x: np.ndarray, P: np.ndarray, true_p: np.ndarray, sensors: list[int]) -> dict:
    """σ of the position along the direction u_a × u_b the first two measured cables leave free, and the error
    along it (RMS, 2σ coverage), sample by sample."""
    _, U = cable_geometry(robot, true_p)
    f = np.cross(U[:, sensors[0]], U[:, sensors[1]])
    f /= np.linalg.norm(f, axis=1)[:, None]
    var = np.einsum("ki,kij,kj->k", f, P[:, 3:6, 3:6], f)
    err = np.einsum("ki,ki->k", f, x[:, 3:6] - true_p)
    return {"sigma_med_mm": float(np.median(np.sqrt(var)) * 1e3), "err_rms_mm": float(np.sqrt(np.mean(err**2)) * 1e3),
            "cov": float(np.mean(np.abs(err) <= 2 * np.sqrt(var)))}


def _settings(log: cdpr.Log) -> dict:
    """The simulated log's ``simulate_settings`` ({} for another log)."""
    settings = log.metadata.get("simulate_settings") or {}
    return json.loads(settings) if isinstance(settings, str) else settings


def true_friction_model(log: cdpr.Log, robot: Robot, eps: float | None = None,
                        hold_coulomb: bool = False) -> MinimalModel:
    """The model with the simulator's true motor friction (its log's ``simulate_settings``: ripple, cogging, ε;
    ``eps`` in place of its ε)."""
    fr = _settings(log).get("friction", {})
    eps = float(fr.get("epsilon_rad_s", 0.01)) if eps is None else eps
    return MinimalModel.of(robot, bool(fr.get("coulomb", False)), eps=eps, hold_coulomb=hold_coulomb,
                           ripple=float(fr.get("ripple", 0.0) or 0.0),
                           cogging=float(fr.get("cogging_periods_per_rev", 0) or 0),
                           phase=float(fr.get("phase_rad", 0.0) or 0.0))


def correlation_time(x: np.ndarray, dt: float) -> float:
    """Lag (s) at which the autocorrelation of ``x`` first falls below 1/e."""
    x = x - np.mean(x)
    f = np.fft.rfft(x, 2 * x.size)
    ac = np.fft.irfft(f * np.conj(f))[: x.size]
    below = np.nonzero(ac < ac[0] / np.e)[0]
    return float(below[0] * dt) if below.size else float("inf")


def dynamics_check(log: cdpr.Log, robot: Robot, model: MinimalModel, torque: np.ndarray) -> dict:
    """The model's p̈ at the true states and torques against the truth's velocity differences (mean acceleration
    over each step, compared with the model's at the step's middle by averaging its two ends): with the simulator's
    true friction (ripple, ε) the physics should agree to the integration error; with the filter's model the gap is
    the torque the compensation leaves, expressed as the RMS acceleration and its equivalent torque at the motor."""
    true_model = true_friction_model(log, robot)
    tr = log.truth
    dt = np.diff(log.t)[:, None]
    a_fd = np.diff(tr.v, axis=0) / dt
    out = {}
    for name, mdl in (("true friction", true_model), ("filter model", model)):
        a0 = mdl.accel(tr.p[:-1], tr.v[:-1], torque[:-1])
        a1 = mdl.accel(tr.p[1:], tr.v[1:], torque[:-1])
        gap = 0.5 * (a0 + a1) - a_fd
        rms = np.sqrt(np.mean(gap**2, axis=0))
        out[name] = {"accel_gap_rms_mm_s2": list(rms * 1e3),
                     "equiv_torque_Nm": float(np.sqrt(np.mean(np.sum(gap**2, axis=1))) * robot.mass
                                              * float(np.mean(robot.winch_radius)))}
    # the torque the filter's friction model misses at the true motor states, per motor
    res = (true_model.plant.friction.torque(tr.theta, tr.omega) - model.plant.friction.torque(tr.theta, tr.omega))
    out["missed torque"] = {"rms_Nm": list(np.sqrt(np.mean(res**2, axis=0))),
                            "mean_Nm": list(np.mean(res, axis=0)),
                            "corr_time_s": [correlation_time(res[:, i], float(np.median(dt))) for i in range(robot.n)]}
    return out


def shipped(log: cdpr.Log, robot: str, sensors: tuple[int, ...], comp: str, oracle: bool = False) -> dict:
    """The shipped EKF-UK (sensors tuning, RTS smoother, compiled engine) on the same log; ``oracle``: with the
    simulator's true friction, the robot file given its ripple as a ``[cogging]`` table and eq 48's ε its ε."""
    with contextlib.ExitStack() as stack:
        if oracle:
            fr = _settings(log).get("friction", {})
            tmp = Path(stack.enter_context(tempfile.TemporaryDirectory()))
            text = Path(robot).read_text() + (f"\n[cogging]\nripple = {float(fr['ripple'])!r}\n"
                                              f"periods = {int(fr['cogging_periods_per_rev'])}\n"
                                              f"phase = {float(fr.get('phase_rad', 0.0) or 0.0)!r}\n")
            robot = str(tmp / "robot_true_friction.toml")
            Path(robot).write_text(text)
            stack.enter_context(mock.patch.object(prepare_job, "FilterConfig", functools.partial(
                FilterConfig, friction_eps=float(fr["epsilon_rad_s"]))))
        est = cdpr.estimate(log, robot=robot, filter="ekf-uk", sensors=sensors, tuning="sensors",
                            friction_comp=comp, smoother="rts")
    m, sm = est.metrics, est.metrics["smoothed"]
    out = {}
    for tag, mm in (("filter", m), ("smoother", sm)):
        c = mm["consistency"]
        out[tag] = {"pos_rms": [mm["position_error"]["rms"][a] * 1e3 for a in "xyz"],
                    "vel_rms": [mm["velocity_error"]["rms"][a] * 1e3 for a in "xyz"],
                    "pos_cov": [c["position"]["coverage_2sigma"][a] for a in "xyz"],
                    "vel_cov": [c["velocity"]["coverage_2sigma"][a] for a in "xyz"],
                    "pos_nees": c["position"].get("nees", {}).get("mean", float("nan")),
                    "vel_nees": c["velocity"].get("nees", {}).get("mean", float("nan"))}
    return out


def _fmt(tag: str, s: dict) -> str:
    def v(xs: list[float], f: str) -> str:
        return "/".join(format(x, f) for x in xs)

    return (f"  {tag:<9} pos {v(s['pos_rms'], '.2f')} mm  vel {v(s['vel_rms'], '.2f')} mm/s  cov p "
            f"{v(s['pos_cov'], '.2f')} v {v(s['vel_cov'], '.2f')}  NEES {s['pos_nees']:.3g}/{s['vel_nees']:.3g}"
            + (f"  σ med p {v(s['pos_sigma_med'], '.2f')} mm" if "pos_sigma_med" in s else ""))


def _rename(s: dict) -> dict:
    return {"pos_rms": s["pos_rms"], "vel_rms": s["vel_rms"], "pos_cov": s["pos_cov"], "vel_cov": s["vel_cov"],
            "pos_nees": s["pos_nees"], "vel_nees": s["vel_nees"], "pos_sigma_med": s["pos_sigma_med"]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--log", required=True, help="a simulated log with truth (e.g. the 120 s two-resolver circle)")
    ap.add_argument("--robot", default=str(ROOT / "sample_logs" / "robot.toml"))
    ap.add_argument("--sensors", default="1,3", help="1-based observed motors")
    ap.add_argument("--friction-comp", default="coulomb", choices=("none", "coulomb"))
    ap.add_argument("--d", action="append", default=[], metavar="SIGMA:TAU",
                    help="a run with disturbance torques (1σ N m, τ_c s) on every motor; 0:0 = none (repeatable)")
    ap.add_argument("--d-motors", default="all", choices=("all", "unmeasured"), help="which motors carry d")
    ap.add_argument("--p0-scale", action="append", type=float, default=[],
                    help="P0 = scale × the sensors tuning's p0 (repeatable; default 1)")
    ap.add_argument("--model-torque", type=float, default=None,
                    help="replace the tuning's model torque σ (N m) in Σ_τ (default: the sensors tuning's)")
    ap.add_argument("--oracle", action="store_true",
                    help="the filter's model has the simulator's true friction (ripple, ε): is σ honest then?")
    ap.add_argument("--budget", type=int, default=0, metavar="N",
                    help="the free arc's variance budget over the first N samples (time updates, angle corrections)")
    ap.add_argument("--friction-eps", type=float, default=None,
                    help="the smooth-sign width ε (rad/s) of the filter's Coulomb model (default: eq 48's, and with "
                         "--oracle the simulator's)")
    ap.add_argument("--hold-coulomb", action="store_true",
                    help="the Jacobian with the Coulomb torque held at the estimate's (as the shipped filters' input)")
    ap.add_argument("--bias", default="", metavar="MOTOR:NM",
                    help="add a constant torque error (N m) to one motor's (1-based) input (the arc's sensitivity)")
    ap.add_argument("--substeps", type=int, default=1, help="prediction sub-steps per sample")
    ap.add_argument("--samples", type=int, default=0, help="only the first N samples")
    ap.add_argument("--shipped", action="store_true", help="also the shipped EKF-UK on the same samples")
    ap.add_argument("--json", help="write the rows here")
    args = ap.parse_args()
    sensors = tuple(int(s) for s in args.sensors.split(","))
    log = cdpr.read_log(args.log)
    if args.samples:
        log = log.slice(slice(0, args.samples))
    prep = prepare_job.prepare(EstimateConfig(log=args.log, robot=args.robot, filter="ekf-uk", sensors=sensors,
                                              friction_comp=args.friction_comp, smoother="rts"), log=log)
    robot, tun = prep.model_robot, prep.fcfg.tuning
    model = (true_friction_model(log, robot, args.friction_eps, args.hold_coulomb) if args.oracle else
             MinimalModel.of(robot, args.friction_comp == "coulomb", eps=args.friction_eps or FRICTION_EPS,
                             hold_coulomb=args.hold_coulomb))
    tau = effort_torque(robot, log)
    tau_in = tau.copy()
    if args.bias:
        motor, nm = args.bias.split(":")
        tau_in[:, int(motor) - 1] += float(nm)
    rows: list[dict] = [{"dynamics_check": dynamics_check(log, robot, model, tau)}] if log.truth.omega is not None \
        and "simulate_settings" in log.metadata else []
    if rows:
        print("dynamics check (model p̈ at the true states and logged torques − truth):", json.dumps(rows[0]),
              flush=True)
    # the compensation is inside the model's dynamics (eq 48 at the state's own θ̇), so the input is the raw torque
    torque_var = np.asarray(tun.torque_sigma if args.model_torque is None else
                            np.sqrt(np.asarray(tun.torque_sigma) ** 2 - 0.01**2 + args.model_torque**2)) ** 2
    torque_var = np.broadcast_to(torque_var, (robot.n,))
    r_var = tun.r_diag(robot.n)
    s = robot.s
    x0 = np.concatenate([prep.x0[:3], prep.x0[s:s + 3]])
    p0d = np.concatenate([np.full(3, tun.p0.pd), np.full(3, tun.p0.p)])
    print(f"{log.n_samples} samples, sensors {sensors}, comp {args.friction_comp}, Σ_τ σ {np.sqrt(torque_var)} N m, "
          f"R σ {np.sqrt(r_var)} rad, x0 from {prep.p0_source}", flush=True)
    if args.shipped:
        sh = shipped(log, args.robot, sensors, args.friction_comp, args.oracle)
        rows.append({"case": "shipped ekf-uk" + (" (oracle friction)" if args.oracle else ""), **sh})
        print("shipped EKF-UK (sensors tuning, compiled)" + (", oracle friction" if args.oracle else ""))
        print(_fmt("filter", sh["filter"]))
        print(_fmt("smoother", sh["smoother"]), flush=True)
    ds = [tuple(map(float, d.split(":"))) for d in args.d] or [(0.0, 1.0)]
    d_on = np.ones(robot.n)
    if args.d_motors == "unmeasured":
        d_on[[i - 1 for i in sensors]] = 0.0
    for d_sigma, d_tau in ds:
        for scale in args.p0_scale or [1.0]:
            res = run(model, log.t, prep.theta, tau_in,
                      [i - 1 for i in sensors], r_var,
                      torque_var, x0, np.diag(p0d * scale), d_sigma * d_on, d_tau or 1.0,
                      budget=args.budget if len(sensors) == 2 else 0, substeps=args.substeps)
            sf = scores(res.x, res.P, log.truth.p, log.truth.v)
            ss = scores(res.xs, res.Ps, log.truth.p, log.truth.v)
            arc = (free_variance(robot, res.x, res.P, log.truth.p, [i - 1 for i in sensors])
                   if len(sensors) == 2 else None)
            what = (f" (oracle friction, ε {model.plant.friction.epsilon:g})" if args.oracle else "")
            what += " (F_C held)" if args.hold_coulomb else ""
            what += f" (input bias {args.bias})" if args.bias else ""
            row = {"case": f"minimal{what}, ×{args.substeps} sub-steps, "
                           f"d {d_sigma:g} N m {d_tau:g} s on {args.d_motors}, "
                           f"P0 ×{scale:g}", "filter": _rename(sf), "smoother": _rename(ss), "nis_per_angle": res.nis,
                   "free_arc": arc, "budget": res.budget, "seconds": res.seconds}
            rows.append(row)
            print(f"{row['case']} ({res.seconds:.0f} s, NIS/angle {res.nis:.3g})"
                  + (f", free arc: σ med {arc['sigma_med_mm']:.3g} mm, err RMS {arc['err_rms_mm']:.3g} mm, "
                     f"cov {arc['cov']:.2f}" if arc else ""))
            if res.budget:
                b = res.budget
                print(f"  free arc's variance over the first {b['samples']} samples (m²): time updates "
                      f"{b['predict']:+.3e}, angle corrections {b['correct']:+.3e}; σ then {b['sigma_end_mm']:.3g} mm")
            print(_fmt("filter", row["filter"]))
            print(_fmt("smoother", row["smoother"]), flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2, default=float) + "\n", encoding="utf-8")


def effort_torque(robot: Robot, log: cdpr.Log) -> np.ndarray:
    """The logged motor torques (k_t i for currents), the model's input before any compensation."""
    return robot.torque_constant * log.effort if log.effort_kind == "current" else np.asarray(log.effort)


if __name__ == "__main__":
    main()
