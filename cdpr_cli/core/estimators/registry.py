"""One object per estimator (algorithm × engine), and the one registry of the filters, engines and smoothers.

A filter the user names (``--filter ekf-uk``) is a :class:`FilterKind`: an algorithm (the EKF, the UKF) on a
formulation (penalty, Udwadia–Kalaba, Udwadia–Kalaba–Phohomsiri). The :class:`Estimator` that runs it is
chosen once (:func:`choose`), from the kind and the engine; everything downstream asks the object: its
forward pass (:meth:`Estimator.run` whole, :meth:`Estimator.parts` streamed), its backward pass
(:meth:`Estimator.smoother`), what it supports. Stone Soup's smoother is the model: the unscented estimator
differs from the EKF only in its time update (``predictor``), and its smoother in the gain that update's
cross-covariance gives (:meth:`cdpr_cli.core.estimators.ekf.Prediction.cross_covariance`).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import ClassVar, Protocol

import numpy as np

from cdpr_cli.core.estimators import ekf, ekf_fast, rigid_ekf, rigid_fast, rigid_ukf, ukf
from cdpr_cli.core.estimators.ekf import EstimateResult, FilterConfig
from cdpr_cli.core.mechanics.formulations import Penalty, UdwadiaKalaba, UdwadiaKalabaPhohomsiri
from cdpr_cli.core.mechanics.robot import Robot


@dataclass(frozen=True)
class FilterKind:
    """A filter the user can name: ``name`` on the command line and in metrics, ``label`` in reports and figures."""

    name: str
    label: str
    algorithm: str  # a key of ALGORITHMS
    formulation: type  # a core.mechanics.formulations class


FILTERS: dict[str, FilterKind] = {k.name: k for k in (
    FilterKind("ekf-p", "EKF-P", "ekf", Penalty),
    FilterKind("ekf-uk", "EKF-UK", "ekf", UdwadiaKalaba),
    FilterKind("ekf-ukp", "EKF-UKP", "ekf", UdwadiaKalabaPhohomsiri),
    FilterKind("ukf-p", "UKF-P", "ukf", Penalty),
    FilterKind("ukf-uk", "UKF-UK", "ukf", UdwadiaKalaba),
    FilterKind("ukf-ukp", "UKF-UKP", "ukf", UdwadiaKalabaPhohomsiri),
)}
ENGINES = ("auto", "compiled", "numpy")  # auto: compiled when the estimator has kernels and numba is installed
SMOOTHERS = {"none": False, "rts": True}  # name → whether the run is smoothed (Rauch–Tung–Striebel)


def filter_kind(name: str) -> FilterKind:
    """The :class:`FilterKind` of a filter name; ValueError naming the known ones for another."""
    try:
        return FILTERS[name]
    except KeyError:
        raise ValueError(f"unknown filter {name!r} ({', '.join(FILTERS)})") from None


def smoothed(name: str) -> bool:
    """Whether smoother ``name`` smooths; ValueError for an unknown one."""
    try:
        return SMOOTHERS[name]
    except KeyError:
        raise ValueError(f"unknown smoother {name!r} ({', '.join(SMOOTHERS)})") from None


@dataclass(frozen=True, eq=False)
class FilterInputs:
    """What a filter runs over: its model (mass-scaled for §4.5 studies), the log's arrays, x0 and the
    configuration (the arguments of :func:`cdpr_cli.core.estimators.ekf.run_filter`, named)."""

    robot: Robot
    t: np.ndarray
    theta: np.ndarray  # (N, n) calibrated angles; only cfg.sensors are used
    effort: np.ndarray
    effort_kind: str
    x0: np.ndarray
    cfg: FilterConfig

    def args(self) -> tuple:
        """The positional arguments of ``run_filter`` / ``run_filter_fast``."""
        return self.robot, self.t, self.theta, self.effort, self.effort_kind, self.x0, self.cfg


class BlockSmoother(Protocol):
    """A backward pass a block at a time in reverse (:class:`cdpr_cli.core.estimators.ekf.RtsBlocks`): smoothed
    (x, σ, the velocities' lag-one cross-covariances) over the log's ``steps``."""

    steps: ekf.Steps

    def block(self, a: int, b: int, x_f: np.ndarray,
              cov_f: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]: ...


Progress = Callable[[int], None]
CHUNK = ekf_fast.CHUNK  # samples a part, by default


def cut(res: EstimateResult, a: int, b: int) -> EstimateResult:
    """Rows a … b − 1 of a whole-log result, as a part."""
    def rows(v: np.ndarray | None) -> np.ndarray | None:
        return None if v is None else v[a:b]

    return EstimateResult(t=res.t[a:b], x=res.x[a:b], sigma=res.sigma[a:b], tension=res.tension[a:b],
                          tension_sigma=rows(res.tension_sigma),
                          nis=res.nis[a:b], log_det_s=rows(res.log_det_s), n_obs=res.n_obs[a:b],
                          predict_s=res.predict_s[a:b], correct_s=res.correct_s[a:b], gaps=res.gaps[a:b], n=res.n,
                          meta=res.meta, cov=rows(res.cov), x_smooth=rows(res.x_smooth),
                          sigma_smooth=rows(res.sigma_smooth), cov_consider=rows(res.cov_consider))


class Estimator:
    """An algorithm on one engine: the forward pass whole or streamed, and its smoother."""

    algorithm: ClassVar[str]
    engine: ClassVar[str]  # "numpy" or "compiled" (metrics.json's ``engine``)

    def supports(self, cfg: FilterConfig, robot: Robot | None = None) -> bool:
        """Whether this estimator runs ``cfg``'s formulation (on ``robot``'s model, when given)."""
        return True

    def needs_build(self, smoothed: bool) -> bool:
        """Whether a run (``smoothed``: with the backward pass) first compiles code for this machine."""
        return False

    def unsuited(self, inputs: FilterInputs) -> str | None:
        """Why this estimator cannot give an estimate of ``inputs`` worth having, or None."""
        return None

    def run(self, inputs: FilterInputs, progress: Progress | None = None, *, record_cov: bool = False,
            timed: bool = True) -> EstimateResult:
        """Every posterior of the log (``record_cov`` keeps each P, packed, for the smoother and the NEES)."""
        raise NotImplementedError

    def parts(self, inputs: FilterInputs, chunk: int = CHUNK, progress: Progress | None = None, *,
              record_cov: bool = False, timed: bool = True) -> Iterator[tuple[int, EstimateResult]]:
        """The posteriors as ``(start, part)`` pairs in order, covering the log once (the whole run cut up;
        ``progress`` may raise to stop it)."""
        res = self.run(inputs, progress, record_cov=record_cov, timed=timed)
        for start in range(0, res.t.shape[0], chunk):
            yield start, cut(res, start, start + chunk)

    def smoother(self, inputs: FilterInputs) -> BlockSmoother:
        """The backward pass of this estimator over ``inputs``' log."""
        raise NotImplementedError

    def smooth(self, inputs: FilterInputs, res: EstimateResult) -> tuple[np.ndarray, np.ndarray]:
        """Smoothed (x, σ) of a whole-log ``res`` recorded with ``record_cov``, the velocities at the samples' times
        (:class:`cdpr_cli.core.estimators.ekf.SampleTimeVelocity`)."""
        sm = self.smoother(inputs)
        at = ekf.SampleTimeVelocity(inputs.t, sm.steps, inputs.robot.s)
        return at.part(0, *sm.block(0, res.x.shape[0], res.x, res.cov))


class EkfNumpy(Estimator):
    """The extended Kalman filter, numpy reference (:func:`cdpr_cli.core.estimators.ekf.run_filter`)."""

    algorithm, engine = "ekf", "numpy"
    predictor: ClassVar[ekf.Predictor] = staticmethod(ekf.predict)

    def run(self, inputs: FilterInputs, progress: Progress | None = None, *, record_cov: bool = False,
            timed: bool = True) -> EstimateResult:
        return ekf.run_filter(*inputs.args(), progress, record_cov=record_cov, predictor=self.predictor)

    def smoother(self, inputs: FilterInputs) -> BlockSmoother:
        return ekf.RtsBlocks(inputs.robot, inputs.t, inputs.effort, inputs.effort_kind, inputs.cfg, self.predictor)


class EkfCompiled(Estimator):
    """The extended Kalman filter, compiled (:mod:`cdpr_cli.core.estimators.ekf_fast`: the numpy reference's numbers to
    1e-8)."""

    algorithm, engine = "ekf", "compiled"

    def supports(self, cfg: FilterConfig, robot: Robot | None = None) -> bool:
        return ekf_fast.supports(cfg) and (robot is None or compiled_unsuited(robot) is None)

    def unsuited(self, inputs: FilterInputs) -> str | None:
        return compiled_unsuited(inputs.robot)

    def needs_build(self, smoothed: bool) -> bool:
        return not ekf_fast.compiled_for(smoothed)

    def run(self, inputs: FilterInputs, progress: Progress | None = None, *, record_cov: bool = False,
            timed: bool = True) -> EstimateResult:
        return ekf_fast.run_filter_fast(*inputs.args(), progress, record_cov=record_cov, timed=timed)

    def parts(self, inputs: FilterInputs, chunk: int = CHUNK, progress: Progress | None = None, *,
              record_cov: bool = False, timed: bool = True) -> Iterator[tuple[int, EstimateResult]]:
        yield from ekf_fast.iter_filter_fast(*inputs.args(), chunk=chunk, record_cov=record_cov, timed=timed)

    def smoother(self, inputs: FilterInputs) -> BlockSmoother:
        return ekf_fast.Smoother(inputs.robot, inputs.t, inputs.effort, inputs.effort_kind, inputs.cfg)


class UkfNumpy(EkfNumpy):
    """The unscented Kalman filter (:mod:`cdpr_cli.core.estimators.ukf`): the EKF with the unscented time update; its
    smoother is the unscented RTS (Särkkä 2008) through the same override."""

    algorithm = "ukf"
    predictor: ClassVar[ekf.Predictor] = staticmethod(ukf.predict)

    def unsuited(self, inputs: FilterInputs) -> str | None:
        spread = ukf.cable_spread(inputs.robot, inputs.cfg.tuning)
        shortest = float(np.min(inputs.robot.cable_lengths(inputs.x0[inputs.robot.s + 3:])))
        if spread > ukf.MAX_SPREAD * shortest:
            return (f"its P0 or Q puts the unscented filter's sigma points {spread:.3g} m of cable length off the "
                    f"estimate, more than {ukf.MAX_SPREAD:.0%} of the shortest cable ({shortest:.3g} m): the "
                    "transition is then sampled far from the robot's motion")
        return None


def compiled_unsuited(robot: Robot) -> str | None:
    """Why the compiled kernels cannot model ``robot`` (they hard-code fixed exit points, eq 4), or None."""
    if robot.pulleys is not None:
        return (f"robot {robot.name!r} has pulleys, whose exit points move with the cable; the compiled engine "
                "models fixed exit points only")
    return None


ALGORITHMS: dict[str, dict[str, type[Estimator]]] = {
    "ekf": {"numpy": EkfNumpy, "compiled": EkfCompiled},
    "ukf": {"numpy": UkfNumpy},
}


class RigidEstimator:
    """An algorithm on a rigid platform's redundant coordinates: the loop of
    :func:`cdpr_cli.core.estimators.rigid_ekf.run` with this algorithm's time update (``predictor``), and its RTS
    smoother with the gain that update's cross-covariance gives; ``engine`` as :class:`Estimator`'s."""

    algorithm: ClassVar[str]
    engine: ClassVar[str] = "numpy"
    predictor: ClassVar[Callable[..., ekf.Prediction]]

    def needs_build(self) -> bool:
        """Whether a run first compiles code for this machine (as :meth:`Estimator.needs_build`)."""
        return False

    def run(self, robot, form, tuning: rigid_ekf.RigidTuning, t: np.ndarray, theta: np.ndarray,  # noqa: ANN001
            tau: np.ndarray, sensors: tuple[int, ...], x0: np.ndarray, P0: np.ndarray,
            smooth: bool = False, report: Callable[[int], None] | None = None,
            coulomb: bool = False) -> rigid_ekf.RigidEstimate:
        """The filter (and, ``smooth``, the smoother) over a log: :func:`cdpr_cli.core.estimators.rigid_ekf.run`'s
        arguments."""
        return rigid_ekf.run(robot, form, tuning, t, theta, tau, sensors, x0, P0, smooth, report=report,
                             predictor=self.predictor, coulomb=coulomb)


class RigidEkf(RigidEstimator):
    """The rigid EKF (:func:`cdpr_cli.core.estimators.rigid_ekf.predict`)."""

    algorithm = "ekf"
    predictor = staticmethod(rigid_ekf.predict)


class RigidEkfCompiled(RigidEkf):
    """The rigid EKF, its forward pass compiled (:func:`cdpr_cli.core.estimators.rigid_fast.run`: the same time update
    and correction as :class:`RigidEkf`, the numpy reference's numbers to its own round-off sensitivity), the numpy
    RTS smoother on the kernel's stored predictions."""

    engine = "compiled"

    def needs_build(self) -> bool:
        return not rigid_fast.built()

    def run(self, robot, form, tuning: rigid_ekf.RigidTuning, t: np.ndarray, theta: np.ndarray,  # noqa: ANN001
            tau: np.ndarray, sensors: tuple[int, ...], x0: np.ndarray, P0: np.ndarray,
            smooth: bool = False, report: Callable[[int], None] | None = None,
            coulomb: bool = False) -> rigid_ekf.RigidEstimate:
        return rigid_fast.run(robot, form, tuning, t, theta, tau, sensors, x0, P0, smooth, report=report,
                              coulomb=coulomb)


class RigidUkf(RigidEstimator):
    """The rigid UKF (:func:`cdpr_cli.core.estimators.rigid_ukf.predict`) and its unscented RTS smoother."""

    algorithm = "ukf"
    predictor = staticmethod(rigid_ukf.predict)


RIGID: dict[str, type[RigidEstimator]] = {"ekf": RigidEkf, "ukf": RigidUkf}
RIGID_COMPILED: dict[str, type[RigidEstimator]] = {"ekf": RigidEkfCompiled}
# The rigid kernels' first build against the numpy step on the 8-cable frame (both in benchmarks/RESULTS.md, "Rigid
# platforms"): ``auto`` builds them for a log this long
RIGID_BUILD_BREAK_EVEN_STEPS = 100_000


def choose_rigid(kind: FilterKind, engine: str, steps: int = 0) -> RigidEstimator:
    """The rigid-platform estimator of ``kind`` on ``engine`` for a log of ``steps`` filter steps (its formulation
    is the caller's to build). ``auto`` takes the compiled EKF when numba is installed and the log is long enough to
    pay for the kernels' build (:data:`RIGID_BUILD_BREAK_EVEN_STEPS`: whether or not they are built already, so that
    a short log's numbers do not hang on numba's cache); else numpy. ValueError for an unknown engine or
    ``compiled`` for an algorithm without kernels (the UKF); ImportError for ``compiled`` without numba."""
    if engine not in ENGINES:
        raise ValueError(f"unknown engine {engine!r} ({', '.join(ENGINES)})")
    compiled = RIGID_COMPILED.get(kind.algorithm)
    if compiled_required(engine):
        if compiled is None:
            raise ValueError(f"the rigid-platform {kind.label} has no compiled kernels (numpy only)")
        if not ekf_fast.available():
            raise ImportError("the compiled filter needs numba, which is not installed")
        return compiled()
    if engine == "auto" and compiled is not None and ekf_fast.available() and steps >= RIGID_BUILD_BREAK_EVEN_STEPS:
        return compiled()
    return RIGID[kind.algorithm]()


# A log shorter than this many filter steps (forward and backward passes counted) runs on numpy when the
# compiled kernels are not yet built for this machine: numpy finishes it before the build would (the build and
# numpy's step are measured side by side by benchmarks/bench_first_run.py; benchmarks/RESULTS.md)
BUILD_BREAK_EVEN_STEPS = 150_000


def compiled_required(engine: str) -> bool:
    """Whether ``engine`` asks for the compiled loop outright (not ``auto``'s choice): an estimator without kernels
    refuses it."""
    return engine == "compiled"

def may_compile(kind: FilterKind, engine: str) -> bool:
    """Whether a run of ``kind`` on ``engine`` may take the compiled loop (then its kernels must be built)."""
    return engine in ("auto", "compiled") and "compiled" in ALGORITHMS[kind.algorithm]


def choose(kind: FilterKind, engine: str, cfg: FilterConfig, *, steps: int = 0, smoothed: bool = False,
           robot: Robot | None = None) -> Estimator:
    """The estimator that runs ``kind`` on ``engine`` for a log of ``steps`` filter steps (``smoothed``: with the
    backward pass, twice as many). ``auto`` takes the compiled one where the algorithm has one, it supports the
    formulation and numba is installed — unless its kernels still have to be built for this machine and the log
    is short enough for numpy to finish first (:data:`BUILD_BREAK_EVEN_STEPS`); else numpy. ValueError for an
    unknown engine, one the algorithm lacks or ``compiled`` for a ``robot`` it cannot model
    (:func:`compiled_unsuited`); ImportError for ``compiled`` without numba."""
    engines = ALGORITHMS[kind.algorithm]
    if engine not in ENGINES:
        raise ValueError(f"unknown engine {engine!r} ({', '.join(ENGINES)})")
    if engine == "auto":
        compiled = engines.get("compiled")
        if compiled is not None and ekf_fast.available() and compiled().supports(cfg, robot):
            worth = steps * (2 if smoothed else 1) >= BUILD_BREAK_EVEN_STEPS
            if worth or not compiled().needs_build(smoothed):
                return compiled()
        return engines["numpy"]()
    if engine not in engines:
        raise ValueError(f"{kind.name} has no {engine} engine ({', '.join(engines)})")
    why = compiled_unsuited(robot) if engine == "compiled" and robot is not None else None
    if why:
        raise ValueError(f"{why}: use --engine numpy (or auto)")
    if engine == "compiled" and not ekf_fast.available():
        raise ImportError("the compiled filter needs numba, which is not installed")
    return engines[engine]()
