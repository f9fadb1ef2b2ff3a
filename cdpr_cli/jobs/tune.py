"""`cdpr tune LOG... -o TUNING.toml`: the sensors tuning's parameters fitted to the logs alone (no truth).

The ``[sensors]`` tuning (:mod:`cdpr_cli.core.estimators.tuning`) builds Q and R for each log from a few log-independent
scalars (:data:`cdpr_cli.core.estimators.tuning.TUNABLE`: the stated model uncertainty, a factor on R). ``tune`` finds
the
values that maximise the innovations' log-likelihood summed over every given log
(:func:`cdpr_cli.core.estimators.ml_fit.maximise`): each trial value is the preset's own builder called with it, each
evaluation filters every log with the compiled loop, and the (log, trial) runs of one optimiser step are tasks
on an :class:`~cdpr_cli.jobs.engine.Engine` (this process, ``--jobs N`` processes, or Dask), kept open for the
whole fit. The logs' sums are added in log order, so every engine gives the same bits.

On a rigid-platform robot file the filter is the rigid EKF or UKF the registry chooses (numpy), run as
`cdpr estimate` runs it (:func:`cdpr_cli.jobs.estimate_rigid.prepare_rigid`), each trial's noise built by
:func:`cdpr_cli.jobs.estimate_rigid.rigid_tuning`: it reads :data:`RIGID_TUNABLE` of the ``[sensors]`` table only.

The result is the base tuning file with the fitted values in its ``[sensors]`` table, written atomically under a
header that says what it was fitted on and the consistency it reaches (NIS mean and its χ² band).
"""

from __future__ import annotations

import contextlib
import math
import os
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from cdpr_cli import __version__
from cdpr_cli.atomic import atomic_path, check_output
from cdpr_cli.config import TUNINGS_DIR, load_tuning, read_toml
from cdpr_cli.core.estimators.ekf import FilterDivergence
from cdpr_cli.core.estimators.ml_fit import Fit, Parameter, fresh_readings, innovation_loglik, maximise
from cdpr_cli.core.estimators.tuning import TUNABLE, TUNED_BY_DEFAULT
from cdpr_cli.core.evaluation import metrics
from cdpr_cli.errors import CdprError, CdprWarning, ConfigError, DivergenceError, InputError, warn
from cdpr_cli.jobs.engine import LOCAL, Engine, Session, ledger_dir
from cdpr_cli.jobs.estimate import (
    EstimateConfig,
    build_kernels_once,
    build_rigid_kernels,
    prepare,
    rigid_robot,
    sensors_config,
)

MAX_ITERATIONS = 60
CACHE_BYTES = 1 << 30  # prepared logs a worker keeps between trials (beyond it: read again)
HEADER_LOGS = 20  # logs named one per line in the file's header
NOT_WHITE = 0.9  # innovations inside their 95 % band below this share: not the white Gaussian the likelihood assumes
UNDETERMINED = math.log(10.0)  # a standard error of log(value) above this (a factor 10): the logs do not say
#: the [sensors] values the rigid-platform filter reads (jobs.estimate_rigid.rigid_tuning), and why it reads no other
RIGID_TUNABLE: tuple[str, ...] = ("model_torque", "r_scale", "disturbance_torque", "disturbance_time")
RIGID_UNUSED = {
    "model_force": "its Q is the motors' torque σ through the platform's dynamics, with no end-effector force term",
}


def _factor(se: float) -> str:
    return "none: the likelihood is flat" if not math.isfinite(se) else f"a factor {math.exp(se):.3g}"


@dataclass(frozen=True)
class TuneConfig:
    """What `cdpr tune` was asked: the logs, the output file, the filter options every log is run with
    (``estimate``: its ``log`` is replaced by each log, its ``tuning`` is the base ``[sensors]`` file), the
    parameters to fit (None: :data:`TUNED_BY_DEFAULT`; any of :data:`TUNABLE`) and the engine."""

    logs: tuple[str, ...]
    out: str
    estimate: EstimateConfig
    fit: tuple[str, ...] | None = None
    engine: Engine = Engine()
    max_iterations: int = MAX_ITERATIONS


@dataclass(frozen=True)
class LogScore:
    """One filter run over one log with one trial tuning: its ℓ and the NIS sums of its consistency."""

    loglik: float
    corrections: int
    nis_sum: float
    dof_sum: float
    inside: int  # corrections whose NIS lies in its own χ²(m) 95 % band
    fresh: int = 0  # corrections of fresh readings (those ℓ is taken over)
    fresh_inside: int = 0  # of them, inside their band

    def consistency(self) -> dict:
        return consistency([self])


def consistency(scores: Sequence[LogScore]) -> dict:
    """NIS mean, the 95 % band of the mean of that many χ² samples and the fraction inside their own band
    (:func:`cdpr_cli.core.evaluation.metrics.nis_consistency`, from the sums)."""
    n = sum(s.corrections for s in scores)
    if not n:
        return {"mean": None, "dof": None, "mean_band": None, "inside_fraction": None}
    dof = sum(s.dof_sum for s in scores)
    lo, hi = metrics.chi2_band(dof)
    return {"mean": sum(s.nis_sum for s in scores) / n, "dof": dof / n,
            "mean_band": [float(lo) / n, float(hi) / n], "inside_fraction": sum(s.inside for s in scores) / n,
            "probability": metrics.CHI2_BAND}


@dataclass(frozen=True)
class TuneResult:
    """The fit, the values written, each log's consistency at them, and where the file went."""

    config: TuneConfig
    fit: Fit
    values: dict[str, float]  # every [sensors] value of the written file
    logs: tuple[dict, ...]  # per log: path, samples, duration, ℓ, consistency
    consistency: dict
    base: str
    seconds: float
    filter_runs: int
    out: Path
    header: tuple[str, ...] = field(default_factory=tuple)

    def to_dict(self) -> dict:
        f = self.fit
        return {
            "format": "cdpr.tune/1", "cdpr_version": __version__, "out": str(self.out), "base_tuning": self.base,
            "filter": self.config.estimate.filter, "sensors": None if self.config.estimate.sensors is None
            else list(self.config.estimate.sensors),
            "parameters": {n: {"value": v, "unit": TUNABLE[n].unit, "log_se": _finite(se), "at_bound": b}
                           for n, v, se, b in zip(f.names, f.values, f.log_se, f.at_bound, strict=True)},
            "sensors_table": self.values, "loglik": f.loglik, "evaluations": f.evaluations,
            "filter_runs": self.filter_runs, "iterations": f.iterations, "converged": f.converged,
            "message": f.message, "consistency": self.consistency, "logs": list(self.logs),
            "seconds": self.seconds, "engine": self.config.engine.describe(),
        }


def _finite(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


# ------------------------------------------------------------------------------------------ worker side

_cache: dict[tuple, object] = {}  # (run id, config, file identity) → a prepared run; one tune's at a time


def _prepared(run_id: str, cfg: EstimateConfig):  # noqa: ANN202 - prepare.Prepared
    try:
        st = os.stat(cfg.log)
        ident = (st.st_size, st.st_mtime_ns)
    except OSError:
        ident = None
    key = (run_id, repr(cfg), ident)
    if key in _cache:
        _cache[key] = _cache.pop(key)  # most recently used last
        return _cache[key]
    for k in [k for k in _cache if k[0] != run_id]:  # another tune's logs: not needed any more
        del _cache[k]
    robot = rigid_robot(cfg.robot)
    if robot is None:
        prep = prepare(cfg)
        prep = replace(prep, log=replace(prep.log, truth=None))  # the fit never sees the truth a log may carry
    else:
        prep = _rigid_prepared(cfg, robot)
    _cache[key] = prep
    while sum(_size(p) for p in _cache.values()) > CACHE_BYTES and len(_cache) > 1:
        del _cache[next(iter(_cache))]
    return prep


def _size(prep) -> int:  # noqa: ANN001
    if isinstance(prep, RigidLog):
        prep = prep.prep
    log = prep.log
    return int(log.t.nbytes + log.theta.nbytes + log.effort.nbytes + prep.theta.nbytes)


@dataclass(frozen=True, eq=False)
class RigidLog:
    """A log prepared for the rigid filter (no truth) and the base ``[sensors]`` table the trials replace values of."""

    prep: object  # jobs.estimate_rigid.RigidPrepared
    spec: object  # core.estimators.tuning.SensorSpec


def _rigid_prepared(cfg: EstimateConfig, robot) -> RigidLog:  # noqa: ANN001 - a RigidRobot
    from cdpr_cli.jobs.estimate_rigid import check_held_memory, prepare_rigid

    prep = prepare_rigid(cfg, robot)
    check_held_memory(prep, smooth=False)  # each trial's filter holds every sample's covariance, as estimate's
    return RigidLog(replace(prep, log=replace(prep.log, truth=None)), load_tuning(cfg.tuning).sensors)


def clear_cache() -> None:
    """Forget the prepared logs of this process (the in-process engine's, at the end of a fit)."""
    _cache.clear()


def score_log(prep, fcfg) -> LogScore:  # noqa: ANN001 - prepare.Prepared, FilterConfig
    """Filter one prepared log with ``fcfg`` and add up ℓ and the NIS sums, a part at a time."""
    parts = prep.estimator.parts(prep.inputs(fcfg), timed=False)
    fresh = fresh_readings(prep.theta[:, list(fcfg.sensors)])  # ℓ over these only (core/estimators/ml_fit.py)
    return _score(((start, part.nis, part.log_det_s, part.n_obs) for start, part in parts), fresh)


def score_rigid(log: RigidLog, values: dict[str, float]) -> LogScore:
    """Filter one log prepared for the rigid filter with its ``[sensors]`` values replaced by ``values`` (the noise
    `cdpr estimate` builds from them) and add up ℓ and the NIS sums; FilterDivergence where a state turns
    non-finite."""
    from cdpr_cli.jobs.estimate_rigid import observed_angles, rigid_tuning, run_filter

    prep = log.prep
    tuning, _ = rigid_tuning(prep.cfg, prep.robot, prep.log, prep.theta, float(prep.reg.axis.dt_nominal),
                             replace(log.spec, **values), "trial", prep.observability, prep.sensors)
    with np.errstate(all="ignore"):
        est = run_filter(prep, tuning)
    sel = [i - 1 for i in prep.sensors]
    return _score([(0, est.nis, est.log_det_s, observed_angles(prep))], fresh_readings(prep.theta[:, sel]))


def _score(parts, fresh: np.ndarray) -> LogScore:  # noqa: ANN001 - iterable of (start, nis, log det S, n_obs)
    """ℓ over the fresh readings and the NIS sums over every correction of a filter run, a part at a time."""
    ll, n, nis_sum, dof_sum, inside, n_fresh, fresh_inside = 0.0, 0, 0.0, 0.0, 0, 0, 0
    for start, part_nis, part_lds, part_n_obs in parts:
        use = fresh[start:start + len(part_nis)]
        ll += innovation_loglik(part_nis[use], part_lds[use], part_n_obs[use])[0]
        ok = np.isfinite(part_nis) & (part_n_obs > 0)  # the consistency is over every correction, as estimate's
        v, m = part_nis[ok], part_n_obs[ok].astype(float)
        lo, hi = metrics.chi2_band(m)
        n += int(np.count_nonzero(ok))
        nis_sum += float(np.sum(v))
        dof_sum += float(np.sum(m))
        band = (v >= lo) & (v <= hi)
        inside += int(np.count_nonzero(band))
        n_fresh += int(np.count_nonzero(use[ok]))
        fresh_inside += int(np.count_nonzero(band & use[ok]))
    return LogScore(ll, n, nis_sum, dof_sum, inside, n_fresh, fresh_inside)


def score_task(run_id: str, cfg: EstimateConfig, trials: tuple[tuple[tuple[str, float], ...], ...]) -> dict:
    """One task: a log filtered at each of a few trial values. ``{"scores": [...]}``, each a LogScore or
    ``{"diverged": message}``, or ``{"error": message}`` for a log that cannot be filtered at all (read,
    checked) — the engine's function contract — with the warnings its preparation raised (``"warnings"``),
    which the client shows once."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", CdprWarning)
        try:
            prep = _prepared(run_id, cfg)
            scores: list = []
            for values in trials:
                try:
                    if isinstance(prep, RigidLog):
                        scores.append(score_rigid(prep, dict(values)))
                        continue
                    fcfg = sensors_config(prep, replace(prep.tuning_file.sensors, **dict(values)))
                    scores.append(score_log(prep, fcfg))
                except FilterDivergence as exc:
                    at = "" if math.isnan(exc.t) else f" t={exc.t:.6g} s:"
                    scores.append({"diverged": f"{cfg.log}:{at} filter diverged: {exc.what}"})
            out: dict = {"scores": scores}
        except CdprError as exc:
            out = {"error": exc.message, "kind": type(exc).__name__}
    out["warnings"] = [str(w.message) for w in caught if issubclass(w.category, CdprWarning)]
    return out


# ------------------------------------------------------------------------------------------ client side

class _TaskFailed(CdprError):
    """A log that cannot be filtered (its own one-line error), or a task whose worker died."""


def _parameters(cfg: TuneConfig, spec, disturbance: float = 0.0, rigid: bool = False) -> list[Parameter]:  # noqa: ANN001 - a SensorSpec
    """The parameters to fit and their starts; ``disturbance``: the largest 1σ of the disturbance torques the
    tuning carries on the logs (0: none), which the default set then fits too, from there; ``rigid``: for the
    rigid-platform filter, which reads :data:`RIGID_TUNABLE` only (any other is refused)."""
    names = TUNED_BY_DEFAULT if cfg.fit is None else cfg.fit
    if cfg.fit is None and disturbance > 0:  # d can follow what R would: their σ is fitted with R, or R collapses
        names = (*names, "disturbance_torque")
    if not names:
        raise ConfigError("no parameter to fit", where="--fit", hint=", ".join(TUNABLE))
    bad = [n for n in names if n not in TUNABLE]
    if bad:
        raise ConfigError(f"unknown parameter {bad[0]!r}", where="--fit", hint="one or more of " + ", ".join(TUNABLE))
    if len(set(names)) != len(names):
        raise ConfigError("a parameter is listed twice", where="--fit")
    unused = [n for n in names if rigid and n not in RIGID_TUNABLE]
    if unused:
        raise ConfigError(f"{unused[0]} is not used by the rigid-platform filter: {RIGID_UNUSED[unused[0]]}",
                          where="--fit", hint="one or more of " + ", ".join(RIGID_TUNABLE))
    out = []
    for n in names:
        t = TUNABLE[n]
        v = float(getattr(spec, n))
        start = v if v > 0 else (disturbance if n == "disturbance_torque" and disturbance > 0 else t.start_if_zero)
        out.append(Parameter(n, float(np.clip(start, t.lower, t.upper)), t.lower, t.upper))
    return out


def _first_prepared(cfg: EstimateConfig, robot=None):  # noqa: ANN001, ANN202 - a RigidRobot; Prepared or RigidLog
    """The first log prepared as the fit will prepare it (``robot``: for the rigid filter), so what it cannot take (a
    rigid log on a point-mass robot file, a bad log) is refused before the compiled kernels are built and the fit
    starts; its warnings are the fit's to show, once."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", CdprWarning)
        return prepare(cfg) if robot is None else _rigid_prepared(cfg, robot)


def _carried_disturbance(prep) -> float:  # noqa: ANN001 - prepare.Prepared or RigidLog
    """The largest 1σ (N m) of the disturbance torques the tuning carries on a prepared log (point-mass or rigid),
    0 for none."""
    dist = prep.prep.tuning.disturbance if isinstance(prep, RigidLog) else prep.fcfg.disturbance
    return 0.0 if dist is None else float(max(dist.sigma))


def _base(cfg: TuneConfig):  # noqa: ANN202 - (TuningFile, its TOML document)
    tf = load_tuning(cfg.estimate.tuning)
    if tf.sensors is None:
        raise ConfigError(f"tuning {tf.name!r} gives Q and R outright: cdpr tune fits the parameters of a [sensors] "
                          "tuning", where="--tuning", hint="start from the sensors preset (the default) or a file "
                          "with a [sensors] table")
    return tf, read_toml(tf.source)


class _Trials:
    """ℓ at trial values (:data:`cdpr_cli.core.estimators.ml_fit.Batch`): every (trial, log) pair one task on the
    session,
    each trial's per-log scores kept; the one-line errors of a log that cannot be filtered, and its warnings once."""

    def __init__(self, session: Session, configs: Sequence[EstimateConfig], ledger: str | None) -> None:
        self.session, self.configs, self.ledger = session, list(configs), ledger
        self.run_id = f"{os.getpid()}-{time.time_ns()}"
        self.runs = 0
        self._scores: dict[tuple, list[LogScore]] = {}
        self._shown: set[str] = set()

    def __call__(self, points: list[dict[str, float]]) -> np.ndarray:
        L, P = len(self.configs), len(points)
        # tasks: each log with a share of the points, enough shares to keep every worker busy on few logs
        shares = max(1, min(P, -(-self.session.engine.workers // L)))
        cuts = np.linspace(0, P, shares + 1).astype(int)
        tasks, where = [], []
        for i, c in enumerate(self.configs):
            for a, b in zip(cuts[:-1], cuts[1:], strict=True):
                tasks.append((self.run_id, c, tuple(_key(pt) for pt in points[a:b])))
                where.append((i, a))
        got: dict[int, dict] = {}

        def done(k: int, outcome) -> None:  # noqa: ANN001 - an engine.Outcome
            if not outcome.ok:
                raise _TaskFailed(outcome.error, path=tasks[k][1].log)
            got[k] = outcome.value

        self.session.run(score_task, tasks, on_done=done, ledger=self.ledger, name="cdpr-tune")
        self.runs += L * P
        table: list[list] = [[None] * L for _ in range(P)]  # [point][log]
        for k in range(len(tasks)):
            for w in got[k].get("warnings", ()):
                if w not in self._shown:
                    self._shown.add(w)
                    warn(w)
            if "error" in got[k]:
                raise _error(got[k])
            i, a = where[k]
            for j, score in enumerate(got[k]["scores"]):
                table[a + j][i] = score
        out = np.empty(P)
        for j, pt in enumerate(points):
            diverged = [r["diverged"] for r in table[j] if isinstance(r, dict)]
            if diverged:
                if not self._scores:  # the start of the fit: nothing to back away to
                    raise DivergenceError(diverged[0], hint="the fit's start values make the filter diverge: check "
                                                            "the logs with cdpr estimate first")
                out[j] = np.nan
                continue
            self._scores[_key(pt)] = table[j]
            out[j] = math.fsum(s.loglik for s in table[j])  # in log order: the same bits on every engine
        return out

    def scores(self, values: dict[str, float]) -> list[LogScore]:
        """Each log's score at ``values`` (filtered again only if no trial was exactly there)."""
        if _key(values) not in self._scores:
            self([values])
        return self._scores[_key(values)]


def _key(values: dict[str, float]) -> tuple[tuple[str, float], ...]:
    return tuple(sorted(values.items()))


def run(cfg: TuneConfig, *, on_start: Callable[[int, str], None] | None = None,
        on_round: Callable[[int, float], None] | None = None,
        on_note: Callable[[str], None] | None = None) -> TuneResult:
    """Fit, write ``cfg.out`` and return what was fitted.

    ``on_start(budget, label)`` is called once with the most optimiser rounds the fit may take and
    ``on_round(filter runs so far, best ℓ)`` after each (the CLI draws them as a progress bar); ``on_note`` is
    told of a one-time build of the compiled kernels before the fit (the fit runs the filter many times).
    """
    from cdpr_cli.jobs.batch import expand_logs

    t_start = time.perf_counter()
    logs = tuple(expand_logs(cfg.logs))
    if not logs:
        raise ConfigError("no log given", where="LOG")
    check_output(cfg.out, [*logs, cfg.estimate.robot, _tuning_path(cfg.estimate.tuning)], option="-o")
    parent = Path(cfg.out).parent if str(Path(cfg.out).parent) else Path(".")
    if not parent.is_dir():  # found now, not after the fit
        raise InputError("output directory does not exist", path=parent, where="-o")
    tf, doc = _base(cfg)
    configs = [replace(cfg.estimate, log=p, smoother="none", reference=None, band=None) for p in logs]
    rigid = rigid_robot(cfg.estimate.robot)
    first = _first_prepared(configs[0], rigid)
    params = _parameters(cfg, tf.sensors, _carried_disturbance(first) if cfg.fit is None else 0.0,
                         rigid=rigid is not None)
    if rigid is not None:  # the compiled rigid filter, if chosen and not yet built: here, once, not in each worker
        from cdpr_cli.jobs.estimate_rigid import build_note

        note = build_note(first.prep, "the fit's filter runs")
        if note is not None and on_note is not None:
            on_note(note)
        if note is not None and cfg.engine.scheduler in (None, LOCAL):
            build_rigid_kernels()
    del first
    if rigid is None and cfg.engine.scheduler in (None, LOCAL):
        build_kernels_once(configs, on_note or (lambda text: None), runs=len(configs) * (cfg.max_iterations + 2))
    if on_start is not None:
        on_start(cfg.max_iterations + 2, f"tune: {len(params)} parameters on {len(logs)} log"
                 + ("s" if len(logs) > 1 else "") + f", {cfg.engine.describe()}")
    local = cfg.engine.scheduler is None and cfg.engine.workers == 1  # no worker to crash: no ledger
    try:
        with (contextlib.nullcontext(None) if local else ledger_dir(parent)) as ledger, Session(cfg.engine) as session:
            trials = _Trials(session, configs, ledger)
            fit = maximise(trials, params, max_iterations=cfg.max_iterations, on_round=on_round)
            scores = trials.scores(fit.as_dict())
    finally:
        clear_cache()
    if not fit.converged:
        warn(f"the fit stopped after {fit.iterations} iterations without converging ({fit.message}): the values "
             "written are the best found; more --max-iterations may move them")
    for n, se, b in zip(fit.names, fit.log_se, fit.at_bound, strict=True):
        if not b and not se <= UNDETERMINED:  # NaN (no curvature) included
            warn(f"{n} is not determined by these logs (standard error {_factor(se)}): its fitted value means "
                 "little; leave it out of --fit")
    cons = consistency(scores)
    n_fresh = sum(s.fresh for s in scores)
    if n_fresh and sum(s.fresh_inside for s in scores) / n_fresh < NOT_WHITE:
        warn(f"only {100 * sum(s.fresh_inside for s in scores) / n_fresh:.0f} % of the fresh readings' innovations "
             "lie in their χ² 95 % band at the fitted values: they are not white Gaussian (unmodelled dynamics, "
             "a wrong robot file?); compare the fitted tuning with the preset in cdpr estimate")
    values = dict(doc.get("sensors", {}))
    values.update(fit.as_dict())
    per_log = []
    for path, s in zip(logs, scores, strict=True):
        per_log.append({"log": path, "corrections": s.corrections, "loglik": s.loglik, "nis": s.consistency()})
    header = _header(cfg, logs, tf, fit, cons, per_log, rigid)
    out = _write(cfg.out, doc, values, header, _tuning_name(cfg.out))
    return TuneResult(config=cfg, fit=fit, values=values, logs=tuple(per_log), consistency=cons,
                      base=str(tf.source), seconds=time.perf_counter() - t_start, filter_runs=trials.runs, out=out,
                      header=header)


def _error(r: dict) -> CdprError:
    kinds = {"ConfigError": ConfigError, "InputError": InputError, "DivergenceError": DivergenceError}
    return kinds.get(r.get("kind"), _TaskFailed)(r["error"])


def _tuning_path(tuning: str) -> str | None:
    """The base tuning's file when it is one (a preset name reads a bundled file, never the output)."""
    p = Path(tuning)
    if (TUNINGS_DIR / f"{tuning}.toml").is_file() and not p.suffix:
        return str(TUNINGS_DIR / f"{tuning}.toml")
    return tuning


def _tuning_name(out: str) -> str:
    stem = Path(out).stem
    return stem if stem else "tuned"


# ------------------------------------------------------------------------------------------ the file

def _fmt_value(name: str, value: float, se: float = float("nan"), at_bound: bool = False) -> str:
    unit = TUNABLE[name].unit if name in TUNABLE else ""
    text = f"{name} = {value:.4g}" + (f" {unit}" if unit else "")
    if at_bound:
        return text + " (at its bound)"
    if not se <= UNDETERMINED:
        return text + " (not determined by the logs)"
    return text + f" (±{100 * math.expm1(se):.2g} %)"


def _nis_text(c: dict) -> str:
    if c["mean"] is None:
        return "no corrections"
    lo, hi = c["mean_band"]
    return (f"NIS mean {c['mean']:.4g} (χ² 95 % band of the mean {lo:.4g}–{hi:.4g} for {c['dof']:.3g} angles); "
            f"{100 * c['inside_fraction']:.1f} % of samples inside their band")


def _header(cfg: TuneConfig, logs: Sequence[str], tf, fit: Fit, cons: dict, per_log: list[dict],  # noqa: ANN001
            rigid=None) -> tuple[str, ...]:  # noqa: ANN001 - a RigidRobot
    e = cfg.estimate
    model = (f", on the {rigid.kind} rigid platform of {Path(e.robot).name} (stabilisation at half the sample rate), "
             f"friction compensation {e.friction_comp}"
             if rigid is not None else f", jacobian {e.jacobian}, friction compensation {e.friction_comp}"
             + (f", mass scale {e.mass_scale:g}" if e.mass_scale != 1.0 else ""))
    lines = [
        f"Fitted by `cdpr tune` (cdpr {__version__}) from the logs alone, no truth used: the [sensors] values below",
        "maximise the innovations' log-likelihood -1/2 sum(nu' S^-1 nu + log det S + m log 2 pi) over every log.",
        f"Base tuning: {tf.name} ({Path(tf.source).name}); filter {e.filter}, motors "
        + ("all" if e.sensors is None else ",".join(map(str, e.sensors))) + model + ".",
        f"Fitted on {len(logs)} log" + ("s" if len(logs) > 1 else "") + ":",
    ]
    for d in per_log[:HEADER_LOGS]:
        lines.append(f"  {d['log']}: {d['corrections']} corrections, {_nis_text(d['nis'])}")
    if len(per_log) > HEADER_LOGS:
        lines.append(f"  ... and {len(per_log) - HEADER_LOGS} more")
    lines.append("Fitted: " + ", ".join(_fmt_value(n, v, se, b) for n, v, se, b in
                                       zip(fit.names, fit.values, fit.log_se, fit.at_bound, strict=True)))
    lines.append(f"Log-likelihood {fit.loglik:.10g} after {fit.evaluations} evaluations, {fit.iterations} iterations "
                 f"({'converged' if fit.converged else 'NOT converged'}: {fit.message}).")
    lines.append(f"Consistency reached: {_nis_text(cons)}.")
    lines.append("Use: cdpr estimate LOG --tuning THIS_FILE with the same filter options"
                 + (f" and --robot {Path(e.robot).name}." if rigid is not None else "."))
    return tuple(lines)


def _toml_value(v: object) -> str:
    import json

    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return repr(v)  # the shortest text that reads back as the same double
    if isinstance(v, str):
        return json.dumps(v, ensure_ascii=False)  # JSON's escapes are TOML basic-string escapes
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} to a tuning file")


def render(doc: dict, sensors: dict, header: Sequence[str], name: str) -> str:
    """The tuning file: ``header`` as comments, then the base document's tables with ``sensors`` and ``name``."""
    doc = {k: dict(v) for k, v in doc.items()}
    doc["tuning"] = {**doc.get("tuning", {}), "name": name}
    doc["sensors"] = dict(sensors)
    order = ["tuning", "sensors"] + [k for k in doc if k not in ("tuning", "sensors")]
    lines = [f"# {h}".rstrip() for h in header]
    for table in order:
        lines += ["", f"[{table}]"] + [f"{k} = {_toml_value(v)}" for k, v in doc[table].items()]
    return "\n".join(lines) + "\n"


def _write(out: str, doc: dict, sensors: dict, header: Sequence[str], name: str) -> Path:
    """Write atomically; the file must load through `--tuning` (schema and plausibility checks) before it appears."""
    path = Path(out)
    text = render(doc, sensors, header, name)
    with atomic_path(path) as tmp:
        tmp.write_text(text, encoding="utf-8")
        load_tuning(str(tmp))
    return path
