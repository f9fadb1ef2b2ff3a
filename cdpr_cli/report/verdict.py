"""The σ verdict of a run, in words: is the stated σ honest, over-confident ×k or conservative ×k, and what to try.

The factor k is the ratio of the errors' spread to the σ the filter states (k > 1: σ too small; the verdict says
"over-confident ×k" above the honest band and "conservative ×1/k" below it), read from the metrics document:

* with the truth (``consistency``), from every witness it has, the one furthest outside its band deciding:
  the NEES, k = √(mean NEES / dof) (:func:`cdpr_cli.core.evaluation.metrics.nees_factor`), and the 2σ coverage of each
  axis,
  k = 2 / Φ⁻¹((1 + c) / 2) (:func:`~cdpr_cli.core.evaluation.metrics.coverage_factor`); an over-confident witness wins
  over
  a conservative one (a σ too small anywhere is the one that misleads). The NIS does not overrule them: with
  repeated quantised readings it sits below χ²'s mean while σ is honest (line_encoder {1,2,3} under the sensors
  tuning: NIS mean 1.18 for 3 angles, NEES 3.01, coverage 0.96–0.99);
* without it, from the NIS, k = √(mean NIS / mean angles per correction), which reads conservative only below a
  band NIS_LOW times wider on that side (for the same reason).

The honest band is the χ² 95 % band of the run's own mean (NEES, NIS; ±1.5 % for 60 000 samples, as k) widened by
:data:`HONEST` on both sides: the samples of one run are correlated, and a σ within a factor 1.5 of the spread is
one a user can read as stated (±2σ then holds 82–99.7 % of the errors).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from cdpr_cli.core.evaluation.metrics import coverage_factor, nees_factor

POINT_MASS = ("position", "velocity")  # the consistency blocks of a point mass's metrics
HONEST = 1.5  # σ within this factor of the errors' spread reads honest
NIS_LOW = 3.0  # the NIS alone reads conservative only below the band's lower edge divided by this
EXPECTED_COVERAGE = math.erf(2.0 / math.sqrt(2.0))  # 0.954: a Gaussian error inside ±2σ

ADVICE = {
    "honest": "σ can be read as stated (±2σ holds about 95 % of the errors)",
    "over-confident": ("σ is too small for the errors: fit the tuning to this log (cdpr tune LOG --robot R, then "
                       "--tuning the fitted file), or raise the sensors tuning's model_torque/model_force (the model "
                       "error it allows); check the robot file (mass, friction, cogging, geometry): a model error "
                       "no tuning states makes σ too small"),
    "conservative": ("σ is larger than the errors: the tuning's Q/R exceed this log's noise; use the sensors tuning "
                     "(the default: R and Q from the log's own sensors) or fit one (cdpr tune LOG --robot R)"),
}


@dataclass(frozen=True)
class Witness:
    """One reading of k with the band it must stay in to be honest, and what it was read from."""

    k: float
    lo: float
    hi: float
    basis: str  # "nees", "coverage" or "nis"
    evidence: str

    @property
    def outside(self) -> float:
        """How far outside its band (a factor ≥ 1; 1 inside)."""
        if self.k > self.hi:
            return self.k / self.hi
        if self.k < self.lo:
            return self.lo / self.k if self.k > 0 else math.inf
        return 1.0


def _band(mean_band: Any, dof: float, low: float = HONEST) -> tuple[float, float]:
    lo, hi = (dof, dof) if not mean_band else mean_band
    return math.sqrt(max(lo, 0.0) / dof) / low, math.sqrt(hi / dof) * HONEST


def truth_witnesses(consistency: Mapping[str, Any], nees: bool = True,
                    quantities: Sequence[str] = POINT_MASS) -> list[Witness]:
    """k from each NEES and each axis's 2σ coverage of a consistency block's ``quantities`` (a point mass's position
    and velocity, x y z; a rigid platform's also orientation and angular velocity, each block's own axes)."""
    out = []
    for q in quantities:
        c = consistency.get(q) or {}
        ne = c.get("nees") if nees else None
        if ne and ne.get("mean") is not None:
            lo, hi = _band(ne.get("mean_band"), float(ne["dof"]))
            out.append(Witness(nees_factor(ne["mean"], ne["dof"]), lo, hi, "nees",
                               f"{q} NEES mean {ne['mean']:.3g} for {ne['dof']:g} dof"))
        for a in c.get("coverage_2sigma") or {}:  # a point mass's x y z; a rigid block's own axes
            cov = (c.get("coverage_2sigma") or {}).get(a)
            if cov is None or not math.isfinite(cov):
                continue
            k = coverage_factor(cov)
            if k > 0:
                out.append(Witness(k, 1 / HONEST, HONEST, "coverage", f"{q} {a}: {cov * 100:.1f} % inside ±2σ "
                                   f"({EXPECTED_COVERAGE * 100:.1f} % if honest)"))
            elif not ne:  # every error inside ±2σ and no NEES: the scale from σ over the RMS error
                sor = (c.get("sigma_over_rms") or {}).get(a)
                if sor is not None and sor > 1.0:
                    out.append(Witness(1.0 / sor, 1 / HONEST, HONEST, "coverage",
                                       f"{q} {a}: every error inside ±2σ, median σ {sor:.3g} times the RMS error"))
    return out


def nis_witness(nis: Mapping[str, Any] | None) -> Witness | None:
    """k from the mean NIS per correction (``metrics.nis_consistency``), or None without corrections."""
    if not nis or nis.get("mean") is None or not nis.get("dof"):
        return None
    lo, hi = _band(nis.get("mean_band"), float(nis["dof"]), HONEST * NIS_LOW)
    return Witness(nees_factor(nis["mean"], nis["dof"]), lo, hi, "nis",
                   f"NIS mean {nis['mean']:.3g} for {nis['dof']:.3g} angles")


def times(f: float) -> str:
    """A factor as the verdict prints it: ×1.6, ×35, ×3.5e4."""
    if not math.isfinite(f):
        return "∞"
    if f < 10:
        return f"{f:.1f}"
    if f < 1000:
        return f"{f:.0f}"
    m, e = f"{f:.1e}".split("e")
    return f"{m}e{int(e)}"


def decide(witnesses: list[Witness]) -> dict | None:
    """The verdict of these witnesses: over-confident when any is above its band (the furthest names k), else
    conservative when any is below (the furthest), else honest (k the furthest from 1)."""
    if not witnesses:
        return None
    over = [w for w in witnesses if w.k > w.hi]
    under = [w for w in witnesses if w.k < w.lo]
    if over:
        w, sigma = max(over, key=lambda w: w.outside), "over-confident"
    elif under:
        w, sigma = max(under, key=lambda w: w.outside), "conservative"
    else:
        w = max(witnesses, key=lambda w: abs(math.log(w.k)) if w.k > 0 else math.inf)
        sigma = "honest"
    factor = w.k if sigma != "conservative" else (1.0 / w.k if w.k > 0 else math.inf)
    text = (f"σ honest (within ×{HONEST:g}; furthest: {w.evidence})" if sigma == "honest"
            else f"σ {sigma} ×{times(factor)} ({w.evidence})")
    return {"sigma": sigma, "k": w.k, "factor": factor, "basis": w.basis, "band": [w.lo, w.hi],
            "evidence": w.evidence, "text": text, "advice": ADVICE[sigma]}


def sigma_verdict(nis: Mapping[str, Any] | None, consistency: Mapping[str, Any] | None,
                  quantities: Sequence[str] = POINT_MASS) -> dict | None:
    """metrics.json's ``verdict``: from the truth's NEES and coverage (of ``quantities``, :func:`truth_witnesses`)
    when the log has it, else from the NIS (module docstring); with the truth, the NIS's own reading beside it
    (``nis_k``, ``nis_sigma``)."""
    nw = nis_witness(nis)
    tw = truth_witnesses(consistency, quantities=quantities) if consistency else []
    out = decide(tw) if tw else decide([nw] if nw else [])
    if out is not None and tw and nw is not None:
        alone = decide([nw])
        out["nis_k"], out["nis_sigma"] = nw.k, alone["sigma"]
    return out


def smoothed_verdict(consistency: Mapping[str, Any] | None, quantities: Sequence[str] = POINT_MASS) -> dict | None:
    """The smoothed estimate's verdict, from its 2σ coverage against the truth (a point mass's has no NEES; a rigid
    platform's NEES is reported beside it, not read)."""
    return decide(truth_witnesses(consistency, nees=False, quantities=quantities)) if consistency else None
