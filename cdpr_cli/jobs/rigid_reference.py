"""A rigid platform's estimate against ``--reference`` with orientation (a TUM file, a ROS 2 PoseStamped or
TransformStamped topic): the point-mass evaluation (:mod:`cdpr_cli.jobs.reference_eval`: clock, ``--sync auto``,
association, ``--align``, the translation APE/RPE, per-axis errors) on the platform frame's origin, and evo's APE and
RPE of the SE(3) poses with each pose relation (:mod:`cdpr_cli.core.evaluation.pose_relations`): the estimate's
orientation slerped at the reference stamps, aligned with the same Umeyama transform as its positions.

The result is metrics.json's ``reference_eval`` with ``pose_ape`` and ``pose_rpe`` (evo statistics per relation);
its ``ape`` (the positions') equals ``pose_ape.translation_part``.
"""

from __future__ import annotations

import numpy as np

from cdpr_cli.core.evaluation import pose_relations as PR
from cdpr_cli.core.evaluation import rigid_pose as RP
from cdpr_cli.core.mechanics.rigid import RigidRobot
from cdpr_cli.errors import InputError
from cdpr_cli.jobs.reference_eval import ReferenceConfig, ReferenceEvaluation, Trajectory
from cdpr_cli.log import Log


class RigidReference:
    """The reference read and checked before the filter runs (:meth:`result` measures the filter's track)."""

    def __init__(self, cfg: ReferenceConfig, log: Log, fk_cutoff_hz: float) -> None:
        self.ev = ReferenceEvaluation(cfg, log.t0_ns, log.t, fk_cutoff_hz)
        if self.ev.ref.q is None:
            raise InputError(f"a rigid platform's reference needs orientations, and this {self.ev.ref.kind} "
                             "reference has positions only", path=self.ev.ref.source, where="--reference",
                             hint="a TUM file (t x y z qx qy qz qw) or a ROS 2 PoseStamped/TransformStamped topic "
                                  "of the platform frame's pose")
        self.t = np.asarray(log.t, dtype=float)
        self.q_est: np.ndarray | None = None  # the estimate's orientation at the pairs, before alignment

    def result(self, robot: RigidRobot, track: RP.PoseTrack) -> dict:
        """metrics.json's ``reference_eval`` of the filter's pose ``track`` (module docstring)."""
        ev = self.ev
        traj = Trajectory()
        traj.add(self.t, RP.positions3(track.position), RP.positions3(track.velocity))
        out = ev.result(traj)
        assoc, fit = ev.association, ev.transform
        q_all = RP.quaternions(robot, track.orientation)[ev.finite]
        q_est = PR.slerp(q_all[assoc.lower], q_all[assoc.lower + 1], assoc.weight)
        self.q_est = q_est
        q_ref = ev.ref.q[assoc.ref_index]
        ok = np.isfinite(q_ref).all(axis=1) & (np.linalg.norm(np.where(np.isfinite(q_ref), q_ref, 0.0), axis=1) > 0)
        align = {} if fit is None else {"R": fit.R, "t": fit.t, "scale": fit.scale}
        T_est = PR.poses(ev.pairs.est_p_raw[ok], q_est[ok], **align)
        T_ref = PR.poses(ev.pairs.ref_p[ok], q_ref[ok])
        out["pose_ape"] = {k: RP.stats(v) for k, v in PR.relations(PR.ape(T_est, T_ref)).items()}
        out["n_no_orientation"] = int(np.count_nonzero(~ok))
        kept = np.cumsum(ok) - 1  # pair index → index among the pairs with an orientation
        i, j = ev.rpe_pairs
        both = ok[i] & ok[j]
        if both.any():
            E = PR.rpe(T_est, T_ref, (kept[i[both]], kept[j[both]]))
            out["pose_rpe"] = {"delta_s": ev.cfg.delta, "n_pairs": int(np.count_nonzero(both)),
                               **{k: RP.stats(v) for k, v in PR.relations(E).items()}}
        else:
            out["pose_rpe"] = None
        return out

    def write_pairs_tum(self, path) -> None:  # noqa: ANN001 - a Path
        """estimate_at_reference.tum: the estimate's poses at the associated reference stamps, on the reference's
        clock, before alignment (evo on it and the reference file gives ``pose_ape``/``pose_rpe``)."""
        from cdpr_cli.report.tum import write_tum

        pairs = self.ev.pairs
        write_tum(path, pairs.stamps, pairs.est_p_raw, self.q_est)
