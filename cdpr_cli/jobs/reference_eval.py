"""An estimate measured against a reference trajectory of its own rate, clock and frame (``--reference``).

The job's side of :mod:`cdpr_cli.core.evaluation.reference`: read the reference (:mod:`cdpr_cli.ingest.reference`),
collect the estimate as the filter streams it, then put the reference on the log's clock (``--t-offset``
or ``--sync auto``), associate, align (``--align``, Umeyama as evo), and measure: evo's APE and RPE
statistics, per-axis RMS/max of position and velocity. The result is the ``reference_eval`` block of
metrics.json; :meth:`ReferenceEvaluation.pairs` are the associated samples (for the TUM export and
the figure).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from cdpr_cli.core.evaluation import metrics
from cdpr_cli.core.evaluation import reference as evaluation
from cdpr_cli.core.kinematics import fk as kinematics
from cdpr_cli.errors import ConfigError, InputError, warn
from cdpr_cli.ingest.reference import Reference, ReferenceOptions, read_reference

SYNC_MODES = ("none", "auto")
MIN_PAIRS = 3  # a rotation needs three points; APE statistics of fewer mean little
# without --align: refused as "another frame" when aligning would cut the APE RMSE this many times and
# the unaligned RMSE is at least FRAME_ERROR_MIN metres
FRAME_RATIO = 10.0
FRAME_ERROR_MIN = 0.01
# without --correct-scale: refused as "another unit" when the reference's motion spans more than SCALE_RATIO
# times the estimate's (or less than 1/SCALE_RATIO), the estimate moving at least SCALE_MIN_EXTENT_M
SCALE_RATIO = 3.0
SCALE_MIN_EXTENT_M = 0.005
ALIGN_WARN_DEG = 1.0  # --align: a rotation fixed to worse than this (1σ about the motion's long axis) is said
OUTSIDE_WARN_SHARE = 0.5  # more than this share of the reference outside the log's time: is it this run's?
MAX_SYNC_LAGS = 100_001  # offsets --sync auto correlates (each over up to 20k samples): ±500 s at 100 Hz, ~10 s


@dataclass(frozen=True)
class ReferenceConfig:
    """What ``--reference`` and its options asked for (see `cdpr estimate --help`)."""

    path: str
    options: ReferenceOptions = field(default_factory=ReferenceOptions)
    t_offset: float = 0.0  # s: the reference clock's lead over the log's
    sync: str = "none"
    sync_window: float = 1.0  # s: |offset − t_offset| searched by --sync auto
    align: bool = False
    correct_scale: bool = False
    t_max_diff: float = 0.01  # s, evo's default
    delta: float = 1.0  # s, RPE

    def __post_init__(self) -> None:
        if self.sync not in SYNC_MODES:
            raise ConfigError(f"unknown sync mode {self.sync!r}", where="--sync", hint=", ".join(SYNC_MODES))
        for name, flag, positive in (("t_offset", "--t-offset", False), ("sync_window", "--sync-window", True),
                                     ("t_max_diff", "--t-max-diff", True), ("delta", "--delta", True)):
            x = getattr(self, name)
            if not math.isfinite(x) or (positive and x <= 0):
                raise ConfigError(f"must be a {'positive ' if positive else ''}finite number of seconds, got {x:g}",
                                  where=flag)
        if self.correct_scale and not self.align:
            raise ConfigError("only applies with --align", where="--correct-scale")


@dataclass(frozen=True, eq=False)
class Pairs:
    """The associated samples: reference index and stamps (its file's own), log-clock times, the reference
    and the estimate (aligned onto the reference's frame when --align) positions, APE per pair."""

    ref_index: np.ndarray
    stamps: np.ndarray
    t: np.ndarray
    ref_p: np.ndarray
    est_p: np.ndarray  # in the reference's frame (aligned) or as estimated
    est_p_raw: np.ndarray  # as estimated, interpolated at the pairs
    ape: np.ndarray
    rpe_t: np.ndarray  # log-clock time of the second sample of each RPE pair
    rpe: np.ndarray


class Trajectory:
    """The estimate's times, positions and velocities, collected part by part as the filter streams."""

    def __init__(self) -> None:
        self._parts: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
        self._whole: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None

    def add(self, t: np.ndarray, p: np.ndarray, v: np.ndarray) -> None:
        self._parts.append((np.array(t, dtype=float), np.array(p, dtype=float), np.array(v, dtype=float)))
        self._whole = None

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if self._whole is None:
            self._whole = tuple(np.concatenate([part[k] for part in self._parts]) for k in range(3))
            self._parts = [self._whole]
        return self._whole


class ReferenceEvaluation:
    """Collects the estimate part by part (:meth:`add`); :meth:`result` measures it."""

    def __init__(self, cfg: ReferenceConfig, log_t0_ns: int, log_t: np.ndarray, fk_cutoff_hz: float) -> None:
        self.cfg = cfg
        self.ref: Reference = read_reference(cfg.path, cfg.options)
        # both clocks absolute: put the reference on the log's; otherwise both count from their start
        self.base = (self.ref.t0_ns - log_t0_ns) * 1e-9 if self.ref.t0_ns and log_t0_ns else 0.0
        self.fk_cutoff_hz = fk_cutoff_hz
        self._check_overlap(float(log_t[0]), float(log_t[-1]))
        self.sync_window = self._sync_window(float(log_t[-1] - log_t[0]))
        self.pairs: Pairs | None = None
        self.finite = self.association = self.transform = self.rpe_pairs = None  # (set by result)

    def _span(self, offset: float) -> tuple[float, float]:
        return (float(self.ref.t[0]) + self.base - offset, float(self.ref.t[-1]) + self.base - offset)

    def _check_overlap(self, a: float, b: float) -> None:
        """No time in common with the log at any offset that will be tried: one line, before the filter runs."""
        cfg = self.cfg
        slack = cfg.sync_window if cfg.sync == "auto" else 0.0
        r0, r1 = self._span(cfg.t_offset)
        if r1 + slack < a or r0 - slack > b:
            raise InputError(f"no overlap in time: the reference covers t={r0:.6g}–{r1:.6g} s on the log's clock "
                             f"(offset {cfg.t_offset:g} s), the log t={a:.6g}–{b:.6g} s", path=self.ref.source,
                             hint="check the two clocks (absolute stamps on both, or both from their start), or "
                                  "give the offset with --t-offset")

    def _sync_window(self, log_span: float) -> float:
        """``--sync-window`` bounded before anything is allocated for it (``1e9`` asked for a 1.5 TiB array of
        lags): cut to the log's and the reference's spans together (no offset beyond overlaps them: the same
        offset, to the search's tolerance), then refused past :data:`MAX_SYNC_LAGS` offsets of the reference's
        median period."""
        cfg, t = self.cfg, self.ref.t
        window = min(cfg.sync_window, log_span + float(t[-1] - t[0]))
        h = float(np.median(np.diff(t)))
        lags = 2 * math.ceil(window / h) + 1
        if cfg.sync == "auto" and lags > MAX_SYNC_LAGS:
            most = (MAX_SYNC_LAGS - 1) // 2 * h
            raise ConfigError(f"{cfg.sync_window:g} s at the reference's {h:.4g} s period is {lags} offsets to try, "
                              f"more than the {MAX_SYNC_LAGS} cdpr searches", where="--sync-window",
                              hint=f"at most {most:.4g} s; give the offset's rough value with --t-offset")
        return window

    def result(self, traj: Trajectory) -> dict:
        """The ``reference_eval`` block of metrics.json (and :attr:`pairs`) of the estimate ``traj``."""
        cfg, ref = self.cfg, self.ref
        t, p, v = traj.arrays()
        ok = np.isfinite(p).all(axis=1) & np.isfinite(v).all(axis=1)
        t, p, v = t[ok], p[ok], v[ok]
        t_ref = ref.t + self.base
        sync = None
        offset = cfg.t_offset
        if cfg.sync == "auto":
            sync = self._sync(t, p, t_ref)
            offset = sync["offset"]
        assoc = evaluation.associate(t, t_ref - offset, cfg.t_max_diff)
        if assoc.n_outside == assoc.n_reference:
            a, b = self._span(offset)
            raise InputError(f"no overlap in time: the reference covers t={a:.6g}–{b:.6g} s on the log's clock "
                             f"(offset {offset:g} s), the estimate t={t[0]:.6g}–{t[-1]:.6g} s", path=ref.source,
                             hint="check the clocks or --t-offset")
        if assoc.n_matched < MIN_PAIRS:
            period = float(np.median(np.diff(ref.t)))
            raise InputError(f"only {assoc.n_matched} of the {ref.n_samples} reference samples associate with the "
                             f"estimate ({assoc.n_outside} outside its time span, {assoc.n_gap} with no estimate "
                             f"sample within --t-max-diff {cfg.t_max_diff:g} s; the reference's "
                             f"period is {period:.4g} s); at least {MIN_PAIRS} are needed", path=ref.source,
                             hint="a longer overlap, a denser reference, or a larger --t-max-diff")
        est_p = assoc.interpolate(p)
        est_v = assoc.interpolate(v)
        ref_p = ref.p[assoc.ref_index]
        self._check_scale(est_p, ref_p)
        outside = self._warn_outside(assoc.n_outside, offset, float(t[0]), float(t[-1]))
        try:
            fit = evaluation.umeyama(est_p, ref_p, cfg.correct_scale)
        except evaluation.DegenerateAlignment as exc:
            if cfg.align:
                raise InputError(f"cannot align: {exc}", path=ref.source, where="--align",
                                 hint="the motion must span a plane at least") from None
            fit = None
        raw_rmse = evaluation.statistics(evaluation.ape(est_p, ref_p))["rmse"]
        if fit is not None:
            aligned_rmse = evaluation.statistics(evaluation.ape(fit.apply(est_p), ref_p))["rmse"]
            if not cfg.align and raw_rmse >= FRAME_ERROR_MIN and raw_rmse > FRAME_RATIO * aligned_rmse:
                raise InputError(
                    f"the reference is in another frame: APE RMSE {raw_rmse:.4g} m as it is, {aligned_rmse:.4g} m "
                    f"aligned (a rotation of {fit.angle_deg:.4g}° and a shift of "
                    f"{float(np.linalg.norm(fit.t)):.4g} m)", path=ref.source,
                    hint="pass --align to fit the tracker's frame to the robot's (Umeyama, as evo's --align); "
                         "if the frames do agree, the clocks may not: --sync auto")
        transform = fit if cfg.align else None
        line = self._warn_line(ref_p, aligned_rmse, fit) if transform is not None else None
        if transform is not None:
            est_al, est_v_al = transform.apply(est_p), transform.rotate(est_v)
        else:
            est_al, est_v_al = est_p, est_v
        ape = evaluation.ape(est_al, ref_p)
        tau = t_ref[assoc.ref_index] - offset
        pairs_rpe = evaluation.delta_pairs(tau, cfg.delta)
        rpe = None
        rpe_err = evaluation.rpe(est_al, ref_p, pairs_rpe)
        if pairs_rpe[0].size:
            rpe = {"delta_s": cfg.delta, "n_pairs": int(pairs_rpe[0].size), **evaluation.statistics(rpe_err)}
        ref_v, vsource = self._velocity(assoc.ref_index)
        # what a rigid platform's pose evaluation (jobs/rigid_reference.py) builds on: the samples used, the pairs
        self.finite, self.association, self.transform, self.rpe_pairs = ok, assoc, transform, pairs_rpe
        self.pairs = Pairs(ref_index=assoc.ref_index, stamps=ref.stamps[assoc.ref_index], t=tau, ref_p=ref_p,
                           est_p=est_al, est_p_raw=est_p, ape=ape, rpe_t=tau[pairs_rpe[1]], rpe=rpe_err)
        out = {
            "file": ref.source, "kind": ref.kind, "n_rows": ref.n_rows, "n_skipped": ref.n_skipped,
            "n_samples": ref.n_samples, "n_matched": assoc.n_matched, "n_unmatched": assoc.n_unmatched,
            "n_outside": assoc.n_outside, "n_gap": assoc.n_gap, "t_max_diff": cfg.t_max_diff,
            "association": "estimate interpolated at the reference stamps (evo's SyncMethod.interpolation)",
            "t_offset": offset, "sync": sync,
            "align": cfg.align, "correct_scale": cfg.correct_scale,
            "alignment": None if transform is None else transform.to_dict(),
            "ape": evaluation.statistics(ape), "ape_rmse_unaligned": raw_rmse,
            "rpe": rpe,
            "position_error": metrics.error_stats(est_al, ref_p).to_dict(),
            "velocity_source": vsource,
            "velocity_error": metrics.error_stats(est_v_al, ref_v).to_dict(),
        }
        if outside is not None:
            out["warning"] = outside
        if line is not None:
            out["alignment_warning"] = line
        if rpe is None:
            out["rpe_note"] = f"no pair of reference samples {cfg.delta:g} s apart (--delta)"
        return out

    def _check_scale(self, est_p: np.ndarray, ref_p: np.ndarray) -> None:
        """Refuse a reference whose motion is another size than the estimate's (RMS distance from the centroid
        over the pairs): a tracker's millimetres read as metres gave an APE of 1815 m for a 1.7 m robot. Not
        with --correct-scale (a scale is then fitted), nor when the robot barely moves."""
        if self.cfg.correct_scale:
            return
        est, ref = _extent(est_p), _extent(ref_p)
        if not est >= SCALE_MIN_EXTENT_M:
            return
        ratio = ref / est
        if 1.0 / SCALE_RATIO <= ratio <= SCALE_RATIO:
            return
        unit = self.cfg.options.length_unit
        if 300.0 <= ratio <= 3000.0 and unit == "m":
            hint = "its positions look like millimetres read as metres: --reference-length-unit mm"
        elif 1 / 3000.0 <= ratio <= 1 / 300.0 and unit == "mm":
            hint = "its positions look like metres read as millimetres: --reference-length-unit m"
        else:
            hint = "check the reference's length unit (--reference-length-unit), or fit a scale with --align " \
                   "--correct-scale"
        raise InputError(f"the reference's motion spans {ref:.4g} m (RMS about its centre, read in {unit}), "
                         f"{ratio:.4g} times the robot's estimated motion ({est:.4g} m)", path=self.ref.source,
                         hint=hint)

    def _warn_line(self, ref_p: np.ndarray, aligned_rmse: float, fit: evaluation.Transform) -> str | None:
        """Say (and return) when --align's rotation is fixed only loosely (:data:`ALIGN_WARN_DEG`): a motion close to
        a line leaves the rotation about it to the noise (the Umeyama fit returns a rotation all the same, as evo's)."""
        sigma, axis = evaluation.rotation_uncertainty(ref_p, aligned_rmse)
        if not math.degrees(sigma) > ALIGN_WARN_DEG:
            return None
        c = ref_p - ref_p.mean(axis=0)
        across = float(np.sqrt(np.mean(np.sum((c - np.outer(c @ axis, axis)) ** 2, axis=1))))
        msg = (f"{self.ref.source}: --align: the motion is nearly a line (RMS {across * 1e3:.3g} mm across it, "
               f"{float(np.ptp(c @ axis)):.3g} m along): the rotation about it is fixed only to about "
               f"±{math.degrees(sigma):.2g}° by the residuals ({aligned_rmse * 1e3:.3g} mm), so the alignment's "
               f"{fit.angle_deg:.4g}° and the aligned errors across the line are that uncertain; a motion that "
               "spans a plane fixes it")
        warn(msg)
        return msg

    def _warn_outside(self, n_outside: int, offset: float, a: float, b: float) -> str | None:
        """Say (and return) when most of the reference lies outside the log's time (another run's trajectory, a
        wrong clock)."""
        share = n_outside / max(1, self.ref.n_samples)
        if not share > OUTSIDE_WARN_SHARE:
            return None
        r0, r1 = self._span(offset)
        msg = (f"{self.ref.source}: {share:.0%} of the reference's samples lie outside the log's time (the reference "
               f"covers t={r0:.6g}–{r1:.6g} s on the log's clock, the log t={a:.6g}–{b:.6g} s): is it this run's? "
               f"The evaluation is over the {1 - share:.0%} that overlap")
        warn(msg)
        return msg

    def _sync(self, t: np.ndarray, p: np.ndarray, t_ref: np.ndarray) -> dict:
        cfg = self.cfg
        try:
            est = evaluation.estimate_offset(t, p, t_ref - cfg.t_offset, self.ref.p, max_offset=self.sync_window,
                                             max_diff=cfg.t_max_diff, align=True)
        except ValueError as exc:
            raise InputError(f"--sync auto: {exc}", path=self.ref.source,
                             hint="a longer overlap with motion in it, or give --t-offset") from None
        if not math.isfinite(est.residual_rms):
            raise InputError("--sync auto: too few reference samples associate at the offset found",
                             path=self.ref.source)
        return {"method": "speed cross-correlation, refined on the aligned position residual",
                "offset": cfg.t_offset + est.offset, "coarse": cfg.t_offset + est.coarse,
                "correlation": est.correlation, "residual_rms": est.residual_rms, "window_s": cfg.sync_window}

    def _velocity(self, idx: np.ndarray) -> tuple[np.ndarray, str]:
        ref = self.ref
        if ref.v is not None:
            return ref.v[idx], "file"
        v = kinematics.fk_velocity(ref.t, ref.p, self.fk_cutoff_hz)
        return v[idx], f"differentiated, {self.fk_cutoff_hz:g} Hz low-pass (as the FK baseline)"


def _extent(p: np.ndarray) -> float:
    """RMS distance of positions ``p`` (M, 3) from their centroid (m): the size of a motion, whatever its frame."""
    return float(np.sqrt(np.mean(np.sum((p - p.mean(axis=0)) ** 2, axis=1)))) if p.size else 0.0
