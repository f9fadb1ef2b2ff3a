"""What `cdpr estimate` measures over the filter's parts as they arrive: metrics.json's numbers and each
part's table rows (:class:`Measure`)."""

from __future__ import annotations

from functools import cached_property

import numpy as np

from cdpr_cli import __version__
from cdpr_cli.core.checks.wiring import NegativeTensions
from cdpr_cli.core.estimators import packed
from cdpr_cli.core.estimators.ekf import CABLE_MISMATCH_M, EstimateResult, input_torques, nis_divergence
from cdpr_cli.core.evaluation import innovations, metrics
from cdpr_cli.core.kinematics import fk as kinematics
from cdpr_cli.core.mechanics.model import phi
from cdpr_cli.errors import DivergenceError
from cdpr_cli.ingest.timeline import Regularised
from cdpr_cli.interrupts import phase
from cdpr_cli.jobs.prepare import Prepared, cable_divergence, median_allowance
from cdpr_cli.jobs.reference_eval import ReferenceEvaluation, Trajectory
from cdpr_cli.log import Log
from cdpr_cli.report.verdict import sigma_verdict, smoothed_verdict


def check_innovations(log: Log, res: EstimateResult, per_angle_limit: float = float("inf")) -> None:
    """Refuse a run whose innovations left every plausible χ² bound
    (:func:`cdpr_cli.core.estimators.ekf.nis_divergence`),
    or under a calibrated tuning stayed more than :data:`~cdpr_cli.core.estimators.ekf.CABLE_MISMATCH_M` of cable length
    from the model (``per_angle_limit``: :func:`~cdpr_cli.core.estimators.ekf.calibrated_nis_limit`).

    Post hoc on the recorded NIS, so the numpy and the compiled loop are held to the same test; the
    estimate past that point would follow angles that the model cannot explain, which is no estimate.
    """
    ex = nis_divergence(res.t, res.nis, res.n_obs, per_angle_limit=per_angle_limit)
    if ex is None:
        return
    if np.isfinite(ex.per_angle_limit):
        what = (f"innovations of more than {CABLE_MISMATCH_M * 1e3:g} mm of cable length under the calibrated "
                f"tuning (NIS limit {ex.per_angle_limit:.3g} per angle), {ex.ratio:.3g} times its χ² bound "
                f"{ex.bound:.3g}")
        hint = ("the angles stay centimetres from the model: check the wiring (cdpr inspect LOG --robot R), the "
                "effort signs and the robot file's geometry")  # (--no-checks turns the wiring checks off, not this)
    else:
        what = (f"{ex.ratio:.3g} times its χ² bound {ex.bound:.3g} (false-alarm probability {ex.false_alarm:g})")
        hint = ("the angles stop fitting the model there: check units, sensors (a jump or wrap of one channel), "
                "the tuning and the robot file")
    from cdpr_cli.jobs.checks import reading_hint

    hint += reading_hint(log)
    raise DivergenceError(
        f"filter diverged: innovation NIS {ex.nis_mean:.3g} per angle over t={ex.t_start:.6g}–{ex.t_end:.6g} s, "
        + what, path=log.source, where=f"t={ex.t_peak:.6g} s", hint=hint)


class CableInnovations:
    """The innovations of a run in cable length against what its sensors allow
    (:mod:`cdpr_cli.core.evaluation.innovations`),
    accumulated part by part, under every tuning; :meth:`excess` is their first sustained excess."""

    def __init__(self, prep: Prepared) -> None:
        self.prep = prep
        self.obs, self.r, self.limit = prep.cable_allowance()
        N = prep.log.n_samples
        self.z, self.count = np.zeros(N), np.zeros(N, dtype=np.int16)  # (counts of angles, as Measure.n_obs)
        self.prev: tuple[float, np.ndarray] | None = None

    def add(self, start: int, part: EstimateResult) -> None:
        end = start + part.t.shape[0]
        if part.t.shape[0] == 0:
            return
        self.z[start:end], self.count[start:end] = innovations.normalised_squares(
            self.prev, part, self.prep.theta[start:end], self.obs, self.r, self.limit)
        self.prev = (float(part.t[-1]), part.x[-1].copy())

    def excess(self, upto: int | None = None) -> innovations.CableExcess | None:
        """The first sustained excess over samples 0 … ``upto`` − 1 (all by default)."""
        n = self.z.size if upto is None else upto
        return innovations.first_excess(self.prep.log.t[:n], self.z[:n], self.count[:n], median_allowance(self.limit))


class Measure:
    """Everything metrics.json says, accumulated over the filter's output as it arrives, and each
    part's table rows (estimate, reference, FK1234 baseline).

    The per-sample NIS, observation counts, step times and gap marks are kept whole (the χ² divergence
    test and the timing medians need them: 29 MB each for an hour at 1 kHz); the rest is running sums.
    """

    def __init__(self, prep: Prepared) -> None:
        self.prep = prep
        N, n = prep.log.n_samples, prep.robot.n
        self.nis, self.n_obs = np.full(N, np.nan), np.zeros(N, dtype=np.int16)
        self.predict_s, self.correct_s = np.full(N, np.nan), np.full(N, np.nan)
        self.gaps = np.zeros(N, dtype=bool)
        self.pos, self.vel = metrics.ErrorAccumulator(), metrics.ErrorAccumulator()
        self.fk_pos, self.fk_vel = metrics.ErrorAccumulator(), metrics.ErrorAccumulator()
        self.theta_err, self.omega_err = metrics.ErrorAccumulator(n), metrics.ErrorAccumulator(n)
        self.tension_err = metrics.ErrorAccumulator(n, per_column=True)
        self.tension_inside, self.tension_n = np.zeros(n, dtype=np.int64), np.zeros(n, dtype=np.int64)
        self.cv = metrics.ConstraintAccumulator()
        self.inside = None
        if prep.band is not None:
            sig = np.array([prep.band["sigma"][a] for a in "xyz"], dtype=float)
            self.inside = metrics.InsideAccumulator(float(prep.band["k"]) * sig)
        self.fk_velocity = kinematics.FKVelocityStream(prep.cfg.fk_cutoff_hz)
        cfg = prep.cfg
        self.reference_eval = None if cfg.reference is None else ReferenceEvaluation(
            cfg.reference, prep.log.t0_ns, prep.log.t, cfg.fk_cutoff_hz)
        self.trajectory = Trajectory() if cfg.reference is not None or cfg.export_tum else None
        self.negative = NegativeTensions(n)
        self.missed = MissedFriction.of(prep)
        self.cable = CableInnovations(prep)
        self.smoothed = prep.smoothed
        self.cons_p, self.cons_v = metrics.ConsistencyAccumulator(N), metrics.ConsistencyAccumulator(N)
        if self.smoothed:
            self.spos, self.svel = metrics.ErrorAccumulator(), metrics.ErrorAccumulator()
            self.scons_p, self.scons_v = metrics.ConsistencyAccumulator(N), metrics.ConsistencyAccumulator(N)
        self.done = 0

    def add(self, start: int, part: EstimateResult) -> dict[str, np.ndarray]:
        """Take the filter's samples ``start …``; returns their table rows."""
        phase("filtering")  # (a test hook: cdpr_cli.interrupts)
        prep, robot = self.prep, self.prep.robot
        end = start + part.t.shape[0]
        if start != self.done:
            raise ValueError(f"filter part starts at sample {start}, expected {self.done}")
        self.done = end
        for name in ("nis", "n_obs", "predict_s", "correct_s", "gaps"):
            getattr(self, name)[start:end] = getattr(part, name)
        self.cable.add(start, part)
        sol = kinematics.forward_kinematics(robot, robot.cable_lengths(prep.theta[start:end]))
        fk_p = np.where(sol.flagged[:, None], np.nan, sol.p)
        fk_v = self.fk_velocity.add(part.t, fk_p)
        ref_p, ref_v = fk_p, fk_v
        tr = prep.log.truth  # every field it has is measured (a partial truth: the others are listed missing)
        if tr is not None:
            if tr.p is not None:
                ref_p = tr.p[start:end]
                self.fk_pos.add(fk_p, ref_p)
            if tr.v is not None:
                ref_v = tr.v[start:end]
                self.fk_vel.add(fk_v, ref_v)
            for name, acc, est in (("theta", self.theta_err, part.theta), ("omega", self.omega_err, part.omega),
                                   ("tension", self.tension_err, part.tension)):
                if getattr(tr, name) is not None:
                    acc.add(est, getattr(tr, name)[start:end])
            if tr.tension is not None and part.tension_sigma is not None:  # ±2σ coverage, per cable
                d, two = np.abs(part.tension - tr.tension[start:end]), 2.0 * part.tension_sigma
                ok = np.isfinite(d) & np.isfinite(two)
                self.tension_inside += np.count_nonzero(ok & (d <= two), axis=0)
                self.tension_n += np.count_nonzero(ok, axis=0)
        if self.trajectory is not None:
            self.trajectory.add(part.t, part.p, part.v)
        self.pos.add(part.p, ref_p)
        self.vel.add(part.v, ref_v)
        s = robot.s
        has_p, has_v = tr is not None and tr.p is not None, tr is not None and tr.v is not None
        # consistency against the truth: NEES from the P blocks, coverage, σ/RMS
        nees: dict[str, np.ndarray] = {}
        for key, has, acc, est, ref, first in (("nees_p", has_p, self.cons_p, part.p, ref_p, s),
                                               ("nees_v", has_v, self.cons_v, part.v, ref_v, 0)):
            if has:
                err = est - ref
                # the table's column and the run's NEES summary: computed once, from P plus D Σ_g Dᵀ
                block = packed.state_blocks(part, first)
                if block is not None:
                    nees[key] = metrics.nees(err, block)
                acc.add(start, err, part.sigma[:, first:first + 3], nees_values=nees.get(key))
        if self.smoothed:
            xs = part.x_smooth
            self.spos.add(xs[:, s:s + 3], ref_p)
            self.svel.add(xs[:, :3], ref_v)
            if has_p:
                self.scons_p.add(start, xs[:, s:s + 3] - ref_p, part.sigma_smooth[:, s:s + 3])
            if has_v:
                self.scons_v.add(start, xs[:, :3] - ref_v, part.sigma_smooth[:, :3])
        self.cv.add(phi(robot, part.x[:, robot.s:2 * robot.s]))
        self.negative.add(part.t, part.tension)
        if self.inside is not None:
            self.inside.add(part.p, fk_p)
        ref_t = tr.tension[start:end] if tr is not None and tr.tension is not None else None
        cols = _table(part, ref_p, ref_v, fk_p, fk_v, ref_t)
        if self.missed is not None:
            for i, col in enumerate(self.missed.add(start, part).T):
                cols[f"ref_disturbance_{i + 1}"] = col
        return {**cols, **nees}

    def check(self) -> None:
        """The innovations' tests over the whole run (:func:`check_innovations`, :class:`CableInnovations`)."""
        if self.done != self.prep.log.n_samples:
            raise ValueError(f"the filter stopped at sample {self.done} of {self.prep.log.n_samples}")
        # the cable-length innovations under every tuning and the χ² test of the NIS: whichever left first refuses
        # (a calibrated tuning's NIS limit is the same test on its own R: its refusal stands)
        cable = self.cable.excess()
        if cable is not None:
            ex = nis_divergence(self.t, self.nis, self.n_obs, per_angle_limit=self.prep.nis_limit)
            if ex is None or (not np.isfinite(ex.per_angle_limit) and cable.t_end < ex.t_end):
                raise cable_divergence(self.prep, cable)
        check_innovations(self.prep.log, self, self.prep.nis_limit)
        from cdpr_cli.jobs.checks import warn_inconsistent, warn_negative_tensions

        prep = self.prep
        msgs = [warn_negative_tensions(prep.log, self.negative)]
        if prep.calibrated:  # only a tuning from the sensors makes the NIS a test (the paper's R is not theirs)
            msgs.append(warn_inconsistent(prep.log, prep.model_robot, self.nis_summary,
                                          prep.cfg.friction_comp))
        prep.warnings.extend(m for m in msgs if m is not None)

    @cached_property
    def nis_summary(self) -> dict:
        """:func:`metrics.nis_consistency` of the whole run, once for the warning and metrics.json."""
        return metrics.nis_consistency(self.nis, self.n_obs)

    @property
    def t(self) -> np.ndarray:
        return self.prep.log.t

    def metrics(self) -> dict:
        return _metrics(self.prep, self)


def _metrics(prep: Prepared, meas: Measure) -> dict:
    cfg, robot, log, sensors = prep.cfg, prep.robot, prep.log, prep.sensors
    cv_max, cv_rms = meas.cv.result()
    # the two means as numbers first: their log-long copies are not held while the rest (the NIS test's band, the
    # timing medians, the σ medians: each a copy of its own) is computed
    nis = meas.nis[np.isfinite(meas.nis)]
    nis_mean = float(np.mean(nis)) if nis.size else None
    obs_counts = meas.n_obs[meas.n_obs > 0]
    nis_dof = float(np.mean(obs_counts)) if obs_counts.size else 0.0
    del nis, obs_counts
    out = {
        "format": "cdpr.metrics/1",
        "cdpr_version": __version__,
        "filter": cfg.filter,
        "formulation": prep.params,
        "sensors": list(sensors),
        "log": str(log.source or cfg.log),
        "robot": robot.name,
        "robot_file": cfg.robot,
        "tuning": prep.tuning_name,
        "jacobian": cfg.jacobian,
        "friction_comp": cfg.friction_comp,
        "mass_scale": cfg.mass_scale,
        "open_loop": cfg.open_loop,
        "initial_state": prep.p0_source,
        "t0_ns": int(log.t0_ns),  # the log's clock origin (ns since 1970, 0 = relative): a reference's clock needs it
        "n_samples": int(log.n_samples),
        "duration_s": float(log.duration),
        "dt": float(prep.reg.axis.dt_nominal),  # the median step, computed once by regularise
        "reference": prep.reference,
        "position_error": meas.pos.stats().to_dict(),
        "velocity_error": meas.vel.stats().to_dict(),
        "timing": {**metrics.timing_stats(meas.predict_s, meas.correct_s).to_dict(),
                   "engine": prep.estimator.engine},
        "constraint_violation": {"max": cv_max, "rms": cv_rms},
        "nis_mean": nis_mean,
        "nis": meas.nis_summary,
        "tuning_notes": list(prep.fcfg.tuning.notes),
        "smoother": cfg.smoother,
        "nis_dof": nis_dof,
        "n_gaps": int(np.count_nonzero(meas.gaps)),
        "n_masked": sum(int(np.count_nonzero(~np.isfinite(log.theta[1:, i - 1]))) for i in sensors),
        "warnings": list(prep.warnings),
    }
    if prep.observability is not None:
        out["observability"] = prep.observability
    out["time"] = time_metrics(prep.reg)
    out.update(truth_metrics(log.truth, meas))
    if meas.reference_eval is not None:
        out["reference_eval"] = meas.reference_eval.result(meas.trajectory)
    tr = log.truth
    which = [] if tr is None else [w for w, f in (("position", tr.p), ("velocity", tr.v)) if f is not None]
    acc = {"position": (meas.cons_p, getattr(meas, "scons_p", None)),
           "velocity": (meas.cons_v, getattr(meas, "scons_v", None))}
    if which:
        out["consistency"] = {w: acc[w][0].result() for w in which}
    if meas.smoothed:
        out["smoothed"] = {"position_error": meas.spos.stats().to_dict(), "velocity_error": meas.svel.stats().to_dict()}
        if which:
            out["smoothed"]["consistency"] = {w: acc[w][1].result() for w in which}
    out["verdict"] = sigma_verdict(out["nis"], out.get("consistency"))
    if meas.smoothed and which:
        out["smoothed"]["verdict"] = smoothed_verdict(out["smoothed"]["consistency"])
    if prep.band is not None:
        out["band"] = {"sigma": prep.band["sigma"], "k": float(prep.band["k"]),
                       "inside_fraction": dict(zip("xyz", meas.inside.fractions(), strict=True)),
                       "source": str(cfg.band)}
    return json_clean(out)


def truth_metrics(tr, meas: Measure) -> dict:  # noqa: ANN001 - a Truth or None
    """The blocks of metrics.json measured against the log's truth: each field the log has (a partial
    truth is measured as far as it goes), and ``truth_missing``, the columns of the ones it lacks."""
    from cdpr_cli.log import TRUTH_COLUMNS

    if tr is None:
        return {}
    out: dict = {"truth_missing": [TRUTH_COLUMNS[k] for k in tr.missing]}
    if tr.p is not None:
        out["fk_position_error"] = meas.fk_pos.stats().to_dict()
    if tr.v is not None:
        out["fk_velocity_error"] = meas.fk_vel.stats().to_dict()
        if tr.p is None:  # velocity_error is against the truth, positions against FK1234
            out["velocity_reference"] = "truth"
    if tr.theta is not None or tr.omega is not None:
        out["motor_error"] = {}
        if tr.theta is not None:
            out["motor_error"]["theta_rms"] = [float(v) for v in meas.theta_err.rms()]
        if tr.omega is not None:
            out["motor_error"]["omega_rms"] = [float(v) for v in meas.omega_err.rms()]
    if tr.tension is not None:
        out["tension_error"] = {"rms": [float(v) for v in meas.tension_err.rms()],
                                "max": [float(v) for v in meas.tension_err.max()]}
        if meas.tension_n.any():
            out["tension_error"]["coverage_2sigma"] = [float(a / n) if n else None for a, n in
                                                       zip(meas.tension_inside, meas.tension_n, strict=True)]
    if meas.missed is not None:
        out["disturbance_error"] = meas.missed.metrics()
    return out


def simulated_friction(log: Log, cables_of):  # noqa: ANN001, ANN201 - dict -> Robot; a MotorFriction or None
    """The true motors' friction law of a cdpr simulation with Coulomb friction, from the log's own simulation
    settings and true robot file (``cables_of``: that file's TOML document → its cables' Robot), or None: no truth
    of the motors, or not such a simulation."""
    import json

    from cdpr_cli.config import loads_toml
    from cdpr_cli.core.simulation.simulate import MotorFriction

    if log.truth is None or log.truth.theta is None or log.truth.omega is None:
        return None
    try:
        fr = json.loads(log.metadata.get("simulate_settings", "") or "{}").get("friction") or {}
        true_robot = cables_of(loads_toml(log.metadata["true_robot_toml"]))
    except (KeyError, ValueError, TypeError, AttributeError):
        return None
    if not fr.get("coulomb"):
        return None
    return MotorFriction.of(true_robot, True, ripple=fr["ripple"], cogging=fr["cogging_periods_per_rev"],
                            epsilon=fr["epsilon_rad_s"])


class MissedFriction:
    """The truth of the disturbance torques on a cdpr simulation with friction: the torque the filter's model misses,
    −F_C(θ, θ̇) of the simulated motors (Coulomb level with its cogging ripple, from the log's own simulation
    settings and true robot) plus the Coulomb compensation the filter subtracted at its estimate (eq 48)."""

    def __init__(self, prep: Prepared, friction) -> None:  # noqa: ANN001 - a core.simulation.simulate.MotorFriction
        self.prep, self.friction = prep, friction
        self.err = metrics.ErrorAccumulator(prep.robot.n, per_column=True)
        self.ref = metrics.ErrorAccumulator(prep.robot.n, per_column=True)
        self.inside = np.zeros(prep.robot.n, dtype=np.int64)
        self.count = 0

    @classmethod
    def of(cls, prep: Prepared) -> MissedFriction | None:
        """The log's missed friction, or None: no disturbance estimated, or not a cdpr simulation with friction."""
        from cdpr_cli.config import robot_from_dict

        if prep.fcfg.disturbance is None:
            return None
        law = simulated_friction(prep.log, robot_from_dict)
        return None if law is None else cls(prep, law)

    def add(self, start: int, part: EstimateResult) -> np.ndarray:
        """The truth of rows ``start …`` (m, n), N m, accumulating the filtered d's error and ±2σ coverage."""
        prep, tr = self.prep, self.prep.log.truth
        end = start + part.t.shape[0]
        th, om = tr.theta[start:end], tr.omega[start:end]
        missed = -(self.friction.torque(th, om) - self.friction.viscous * om)
        comp = -input_torques(prep.model_robot, np.zeros_like(th), "torque", part.omega, prep.fcfg, part.theta)
        ref = missed + comp
        self.err.add(part.disturbance, ref)
        self.ref.add(ref, np.zeros_like(ref))
        self.inside += np.count_nonzero(np.abs(part.disturbance - ref) <= 2.0 * part.sigma[:, 2 * prep.robot.s:],
                                        axis=0)
        self.count += ref.shape[0]
        return ref

    def metrics(self) -> dict:
        """metrics.json's ``disturbance_error``."""
        rms, ref = self.err.rms(), self.ref.rms()
        return {"rms": [float(v) for v in rms], "truth_rms": [float(v) for v in ref],
                "relative": [float(a / b) if b > 0 else None for a, b in zip(rms, ref, strict=True)],
                "coverage_2sigma": [float(v / self.count) if self.count else None for v in self.inside]}


MAX_LISTED_GAPS = 100  # metrics.json stays small on a log with thousands of dropouts; n_gaps counts them all


def time_metrics(reg: Regularised) -> dict:
    """The ``time`` block of metrics.json: nominal period, jitter, what was sorted/dropped, and the gaps."""
    ax = reg.axis
    return {
        "dt_nominal": ax.dt_nominal, "dt_min": ax.dt_min, "dt_max": ax.dt_max,
        "jitter_rms": ax.jitter_rms, "jitter_max": ax.jitter_max,
        "n_backwards": reg.order.n_backwards, "n_duplicates": reg.order.n_duplicates,
        "gap_factor": ax.gap_factor, "n_gaps": ax.n_gaps,
        "gaps": [[g.t_start, g.t_end] for g in ax.gaps[:MAX_LISTED_GAPS]],
    }


def json_clean(obj):
    """NaN/inf → None, so metrics.json is strict JSON."""
    if isinstance(obj, dict):
        return {k: json_clean(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [json_clean(v) for v in obj]
    if isinstance(obj, float) and not np.isfinite(obj):
        return None
    return obj


def _table(res: EstimateResult, ref_p, ref_v, fk_p, fk_v, ref_tension=None) -> dict[str, np.ndarray]:  # noqa: ANN001
    """A part's table columns; ``ref_tension`` the log's true tensions (``ref_tension_i``), when it has them."""
    n = res.n
    s = 3 + n
    cols: dict[str, np.ndarray] = {"t": res.t}
    for j, a in enumerate("xyz"):
        cols[a] = res.p[:, j]
    for j, a in enumerate("xyz"):
        cols[f"v{a}"] = res.v[:, j]
    for i in range(n):
        cols[f"theta_{i + 1}"] = res.theta[:, i]
    for i in range(n):
        cols[f"omega_{i + 1}"] = res.omega[:, i]
    for i in range(n):
        cols[f"tension_{i + 1}"] = res.tension[:, i]
    for j, a in enumerate("xyz"):
        cols[f"sigma_{a}"] = res.sigma[:, s + j]
    for j, a in enumerate("xyz"):
        cols[f"sigma_v{a}"] = res.sigma[:, j]
    for i in range(n):
        cols[f"sigma_theta_{i + 1}"] = res.sigma[:, s + 3 + i]
    for i in range(n):
        cols[f"sigma_omega_{i + 1}"] = res.sigma[:, 3 + i]
    if res.tension_sigma is not None:
        for i in range(n):
            cols[f"sigma_tension_{i + 1}"] = res.tension_sigma[:, i]
    if res.disturbance is not None:  # the torques the robot file misses (ekf.Disturbance), N m
        for i in range(n):
            cols[f"disturbance_{i + 1}"] = res.disturbance[:, i]
        for i in range(n):
            cols[f"sigma_disturbance_{i + 1}"] = res.sigma[:, 2 * s + i]
        if res.x_smooth is not None:
            for i in range(n):
                cols[f"smoothed_disturbance_{i + 1}"] = res.x_smooth[:, 2 * s + i]
    cols["nis"] = res.nis
    if res.x_smooth is not None:  # the smoothed estimate next to the filtered one
        for j, a in enumerate("xyz"):
            cols[f"smoothed_{a}"] = res.x_smooth[:, s + j]
        for j, a in enumerate("xyz"):
            cols[f"smoothed_v{a}"] = res.x_smooth[:, j]
        for j, a in enumerate("xyz"):
            cols[f"smoothed_sigma_{a}"] = res.sigma_smooth[:, s + j]
        for j, a in enumerate("xyz"):
            cols[f"smoothed_sigma_v{a}"] = res.sigma_smooth[:, j]
    for name, arr in (("ref", ref_p), ("fk", fk_p)):
        for j, a in enumerate("xyz"):
            cols[f"{name}_{a}"] = arr[:, j]
        vel = ref_v if name == "ref" else fk_v
        for j, a in enumerate("xyz"):
            cols[f"{name}_v{a}"] = vel[:, j]
    if ref_tension is not None:
        for i in range(n):
            cols[f"ref_tension_{i + 1}"] = ref_tension[:, i]
    return cols
