"""`cdpr reproduce-paper`: the paper's whole numerical study in one command, next to its published numbers.

Runs, on the bundled sample logs (or on logs simulated afresh with ``fresh=True``):

* §4.3–4.4, Tables 1–2: EKF-P, EKF-UK, EKF-UKP with motors {1,2,3} on the encoder line test, paper tuning,
  plus EKF-P with ω = 100 (ERRATA observation);
* §4.3–4.4, ΦᵀΦ: the three models in forward dynamics (prediction only from the true initial state);
* §4.5, Table 3: the 20 % mass mismatch, closed loop and open loop;
* §4.6, Fig 8: CPU time per step of the three filters;
* §5.2: the FK ±2σ band on the calibration motion;
* §5.5–5.6: EKF-P with two resolvers {1,3} on the circle and the spiral, Coulomb compensation (eq 48).

Writes ``DIR/report.md`` (tables: ours next to the paper's), ``DIR/runs/<name>/`` (each estimate's
outputs), ``DIR/band.json``, ``DIR/figures/`` (comparison figures) — the whole directory atomically.
"""

from __future__ import annotations

import platform
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from cdpr_cli import __version__
from cdpr_cli.atomic import atomic_dir, check_output
from cdpr_cli.core.estimators import ekf_fast
from cdpr_cli.core.estimators import registry as estimators
from cdpr_cli.jobs import estimate as est
from cdpr_cli.jobs import fk_band
from cdpr_cli.jobs.outputs import check_made_by_cdpr
from cdpr_cli.jobs.report import build_report
from cdpr_cli.progress import NoProgress, Progress
from cdpr_cli.report.export import write_estimate
from cdpr_cli.report.tables import Row, Table, eng, table_to_markdown

SAMPLES = Path(__file__).resolve().parents[2] / "sample_logs"
REPORT_TITLE = "# cdpr reproduce-paper"  # report.md's first line: what marks a directory this command made
LOGS = ("line_encoder.mcap", "circle_resolver.mcap", "spiral_resolver.mcap", "calibration.mcap")

# Published numbers (Bettega et al. 2023): Tables 1–3, §4.3–4.4, §4.6, §5.2, §5.5, §5.6.
PAPER = {
    "table1": {"EKF-P": (1.13e-4, 1.32e-4, 2.04e-4), "EKF-UK": (1.08e-4, 1.28e-4, 1.99e-4),
               "EKF-UKP": (1.05e-4, 1.31e-4, 1.97e-4), "FK": (1.20e-4, 1.26e-4, 2.43e-4)},
    "table2": {"EKF-P": (2.13e-3, 2.24e-3, 2.53e-3), "EKF-UK": (2.18e-3, 2.29e-3, 2.55e-3),
               "EKF-UKP": (2.13e-3, 2.23e-3, 2.52e-3), "FK": (0.064, 0.059, 0.055)},
    "table3_pos": {"EKF-P": (1e-4, 1e-4, 2e-4), "EKF-UK": (1e-4, 1e-4, 2e-4), "EKF-UKP": (1e-4, 1e-4, 2e-4),
                   "ΔM-P": (1.5e-2, 2e-2, 3.1e-1), "ΔM-UK": (1.5e-2, 2e-2, 3.1e-1), "ΔM-UKP": (1.5e-2, 2e-2, 3.1e-1)},
    "table3_vel": {"EKF-P": (1.9e-2, 2.3e-2, 1.1e-1), "EKF-UK": (2e-2, 2.2e-2, 1.1e-1),
                   "EKF-UKP": (2e-2, 2.2e-2, 1.1e-1), "ΔM-P": (4.7e-2, 7e-2, 7e-1), "ΔM-UK": (4.7e-2, 7e-2, 7e-1),
                   "ΔM-UKP": (4.7e-2, 7e-2, 7e-1)},
    "phi": {"EKF-P": (3.8e-16, 2.8e-16), "EKF-UK": (7.3e-15, 1.4e-15), "EKF-UKP": (7.3e-15, 1.4e-15)},
    "cpu": {"EKF-P": (0.8e-4, 6.1e-4), "EKF-UK": (0.99e-4, 6.4e-4), "EKF-UKP": (0.9e-4, 2.9e-4)},
    "sigma_mm": (0.95, 0.95, 1.5),
    "circle_mm": {"max": (8.2, 12.5, 11.9), "rms": (1.8, 2.9, 1.7)},
    "spiral_mm": {"max": (6.0, 16.8, 2.6), "rms": (1.9, 3.2, 0.4)},
}
FILTERS = tuple((k.label, k.name) for k in estimators.FILTERS.values() if k.algorithm == "ekf")  # the paper's


@dataclass(frozen=True)
class ReproduceConfig:
    out: str
    quick: bool = False  # no per-run figures
    fresh: bool = False  # simulate the logs anew (as sample_logs/regenerate.sh does) instead of the bundled ones
    seed_offset: int = 0  # with fresh: shift every seed (a different noise realisation of the same study)


@dataclass(frozen=True, eq=False)
class ReproduceResult:
    config: ReproduceConfig
    report: str
    runs: dict = field(default_factory=dict)  # name -> metrics dict
    band: dict = field(default_factory=dict)
    out: Path | None = None


def _simulate_logs(logdir: Path, seed_offset: int) -> dict[str, str]:
    """The four logs of sample_logs/regenerate.sh, simulated into ``logdir``."""
    from cdpr_cli.jobs import simulate as sim

    common = {"sensor": "resolver", "rate": 500.0, "friction": True, "calibration_error_mm": 1.0,
              "calibration_seed": 52 + seed_offset}
    wp = SAMPLES / "calibration_waypoints.toml"
    plans = {
        "line_encoder.mcap": {"trajectory": "line", "sensor": "encoder", "ppr": 150, "rate": 1000.0,
                              "friction": False, "seed": 1},
        "circle_resolver.mcap": {"trajectory": "circle", **common, "seed": 2},
        "spiral_resolver.mcap": {"trajectory": "spiral", **common, "seed": 3},
    }
    if wp.is_file():
        plans["calibration.mcap"] = {"trajectory": "waypoints", "waypoints": str(wp), **common, "seed": 4}
    else:  # an installed package without the repository's sample_logs/: the circle is the calibration motion
        plans["calibration.mcap"] = {"trajectory": "circle", **common, "seed": 4}
    paths = {}
    for name, kw in plans.items():
        kw = {**kw, "seed": kw["seed"] + seed_offset}
        out = logdir / name
        sim.run(sim.SimulateConfig(output=str(out), **kw))
        paths[name] = str(out)
    return paths


def _plan(logs: dict[str, str], band_path: str) -> list[tuple[str, est.EstimateConfig]]:
    line = logs["line_encoder.mcap"]
    # The line runs time the numpy reference path (the paper's Fig 8 is an interpreted MATLAB loop too);
    # cpu_* repeat them on the compiled loop for the second timing column.
    base = est.EstimateConfig(log=line, sensors=(1, 2, 3), tuning="paper", engine="numpy")
    plan: list[tuple[str, est.EstimateConfig]] = []
    for _, f in FILTERS:
        plan.append((f"line_{f}", replace(base, filter=f)))
        plan.append((f"cpu_{f}", replace(base, filter=f, engine="compiled" if ekf_fast.available() else "numpy")))
    plan.append(("line_ekf-p_omega100", replace(base, filter="ekf-p", omega=100.0)))
    for _, f in FILTERS:
        plan.append((f"mass_{f}", replace(base, filter=f, mass_scale=1.2)))
        plan.append((f"mass_open_{f}", replace(base, filter=f, mass_scale=1.2, open_loop=True)))
    exp = est.EstimateConfig(log="", filter="ekf-p", sensors=(1, 3), tuning="experiment", friction_comp="coulomb",
                             band=band_path)
    plan.append(("circle_ekf-p_13", replace(exp, log=logs["circle_resolver.mcap"])))
    plan.append(("spiral_ekf-p_13", replace(exp, log=logs["spiral_resolver.mcap"])))
    plan.append(("circle_ekf-p_13_nocomp", replace(exp, log=logs["circle_resolver.mcap"], friction_comp="none")))
    return plan


def forward_dynamics_violation(log_path: str, filt: str) -> tuple[float, float]:
    """(max, RMS) of ΦᵀΦ of a formulation in forward dynamics over the log's torques (§4.3–4.4).

    Prediction only, from the true consistent initial state (Φ = 0, Φ̇ = 0), exact masses: what the
    paper reports as the models' constraint violation, as opposed to that of the filter's posterior.
    """
    from cdpr_cli.config import load_robot, load_tuning
    from cdpr_cli.core.estimators.ekf import FilterConfig, run_filter
    from cdpr_cli.core.evaluation.metrics import constraint_violation
    from cdpr_cli.core.mechanics.model import consistent_state, phi
    from cdpr_cli.ingest import read_log

    robot = load_robot()
    log = read_log(log_path)
    ecfg = est.EstimateConfig(log=log_path, filter=filt)
    form, _ = est.make_formulation(ecfg, load_tuning("paper"))
    q0, qd0 = consistent_state(robot, log.truth.p[0], log.truth.v[0])
    fcfg = FilterConfig(formulation=form, tuning=load_tuning("paper").tuning, sensors=(0,), open_loop=True)
    res = run_filter(robot, log.t, log.theta, log.effort, log.effort_kind, np.concatenate([qd0, q0]), fcfg)
    s = robot.s
    return constraint_violation(phi(robot, res.x[:, s:2 * s]))


def run(cfg: ReproduceConfig, progress: Progress | None = None) -> ReproduceResult:
    """Run the study and write ``cfg.out`` (see the module docstring)."""
    progress = progress or NoProgress()
    out = Path(cfg.out)
    check_output(out, [SAMPLES], kind="dir")
    check_made_by_cdpr(out, "report.md", REPORT_TITLE.encode(), "reproduce-paper")
    with atomic_dir(out) as tmp:
        if cfg.fresh or not all((SAMPLES / n).is_file() for n in LOGS):
            (tmp / "logs").mkdir()
            progress.start(len(LOGS), "simulating logs")
            logs = _simulate_logs(tmp / "logs", cfg.seed_offset)
            progress.advance(len(LOGS))
            source = "simulated afresh (logs/)"
        else:
            logs = {n: str(SAMPLES / n) for n in LOGS}
            source = "the bundled sample_logs/"
        band_run = fk_band.run(fk_band.FKBandConfig(log=logs["calibration.mcap"], out=str(tmp / "band.json")))
        plan = _plan(logs, str(tmp / "band.json"))
        runs: dict[str, est.EstimateRun] = {}
        (tmp / "runs").mkdir()
        est.build_kernels_once([c for _, c in plan], progress.note)  # the compiled loop's runs: built once, said
        progress.start(len(plan), "estimating")
        for name, ecfg in plan:
            r = est.run(ecfg)
            write_estimate(r, tmp / "runs" / name, figures=not cfg.quick)
            runs[name] = r
            progress.advance(1)
        phi_model = {f: forward_dynamics_violation(logs["line_encoder.mcap"], f) for _, f in FILTERS}
        text = _report(cfg, runs, band_run, source, phi_model)
        line_runs = [(runs[f"line_{f}"].label, runs[f"line_{f}"].metrics, runs[f"line_{f}"].table) for _, f in FILTERS]
        mass_runs = [(f"{lab} ΔM" + (" open-loop" if op else ""), runs[f"mass_{'open_' if op else ''}{f}"].metrics,
                      None) for lab, f in FILTERS for op in (False, True)]
        comparison = build_report(line_runs + mass_runs, "md", figures_dir=tmp / "figures")
        text += "\n---\n\n" + comparison.text.replace("\n# ", "\n## ", 1)
        with open(tmp / "report.md", "w", encoding="utf-8") as fh:
            fh.write(text)
    return ReproduceResult(cfg, text, {k: v.metrics for k, v in runs.items()}, band_run.document, out)


def _xyz(m: dict, key: str, stat: str) -> tuple[float | None, ...]:
    block = m.get(key)
    return tuple(None if block is None else block[stat][a] for a in "xyz")


def _versus(title: str, key: str, cols: list[tuple[str, tuple, tuple]], unit: str, metric: str) -> Table:
    """Rows x/y/z; columns: for each (label, ours, paper) an 'ours' and a 'paper' column."""
    columns = tuple(c for label, _, _ in cols for c in (f"{label} (cdpr)", f"{label} (paper)"))
    rows = tuple(
        Row(key=f"{key}.{a}", metric=metric, axis=a, unit=unit,
            values=tuple(v for _, ours, paper in cols for v in (ours[i], paper[i])))
        for i, a in enumerate("xyz"))
    return Table(key=key, title=title, columns=columns, rows=rows)


def _report(cfg: ReproduceConfig, runs: dict, band_run, source: str, phi_model: dict) -> str:
    m = {k: v.metrics for k, v in runs.items()}
    P = PAPER
    lines = [
        REPORT_TITLE,
        "",
        f"Bettega et al., *Multibody System Dynamics* (2023), numerical study (§4) and two-resolver experiments (§5) "
        f"re-run by cdpr {__version__} on {source}; Python {platform.python_version()} on {platform.machine()}. "
        "Every 'cdpr' number below was measured in this run; the 'paper' numbers are the published ones.",
        "",
    ]
    fk = m["line_ekf-p"]
    t1 = [(lab, _xyz(m[f"line_{f}"], "position_error", "rms"), P["table1"][lab]) for lab, f in FILTERS]
    t1.append(("FK", _xyz(fk, "fk_position_error", "rms"), P["table1"]["FK"]))
    t2 = [(lab, _xyz(m[f"line_{f}"], "velocity_error", "rms"), P["table2"][lab]) for lab, f in FILTERS]
    t2.append(("FK", _xyz(fk, "fk_velocity_error", "rms"), P["table2"]["FK"]))
    t3p = [(lab, _xyz(m[f"mass_{f}"], "position_error", "rms"), P["table3_pos"][lab]) for lab, f in FILTERS]
    t3p += [(f"ΔM-{lab[4:]}", _xyz(m[f"mass_open_{f}"], "position_error", "rms"), P["table3_pos"][f"ΔM-{lab[4:]}"])
            for lab, f in FILTERS]
    t3v = [(lab, _xyz(m[f"mass_{f}"], "velocity_error", "rms"), P["table3_vel"][lab]) for lab, f in FILTERS]
    t3v += [(f"ΔM-{lab[4:]}", _xyz(m[f"mass_open_{f}"], "velocity_error", "rms"), P["table3_vel"][f"ΔM-{lab[4:]}"])
            for lab, f in FILTERS]
    tables = [
        _versus("Table 1 — RMS position error, motors {1,2,3}, 600 counts/rev encoders [m]", "table1", t1, "m",
                "position RMS"),
        _versus("Table 2 — RMS velocity error [m/s]", "table2", t2, "m/s", "velocity RMS"),
        _versus("Table 3 — RMS position error with m and J of the model +20 % [m]", "table3_pos", t3p, "m",
                "position RMS"),
        _versus("Table 3 — RMS velocity error with m and J of the model +20 % [m/s]", "table3_vel", t3v, "m/s",
                "velocity RMS"),
    ]
    for t in tables:
        lines += [f"## {t.title}", "", table_to_markdown(t), ""]
    p100 = m["line_ekf-p_omega100"]
    lines += [
        "EKF-P above uses the paper's ω = 10. With ω = 100 (ERRATA observation) it gives position RMS "
        + " / ".join(eng(v) for v in _xyz(p100, "position_error", "rms")) + " m and velocity RMS "
        + " / ".join(eng(v) for v in _xyz(p100, "velocity_error", "rms")) + " m/s (x / y / z).",
        "",
        "## Constraint violation ΦᵀΦ of the models in forward dynamics (§4.3–4.4) [m⁴]",
        "",
        "cdpr: each formulation integrated with the filter's own forward Euler at the log's Δt (prediction only, "
        "from the true initial state, the log's torques); the paper does not say how it integrated them, and "
        "its values suggest a higher-order integrator.",
        "",
        "| Model | max (cdpr) | max (paper) | RMS (cdpr) | RMS (paper) |",
        "|:---|---:|---:|---:|---:|",
    ]
    for lab, f in FILTERS:
        cmax, crms = phi_model[f]
        pm, pr = P["phi"][lab]
        lines.append(f"| {lab} | {eng(cmax)} | {eng(pm)} | {eng(crms)} | {eng(pr)} |")
    lines += [
        "",
        "## CPU time per filter step (§4.6, Fig 8) [s]",
        "",
        "cdpr: this machine, the numpy reference path, and the compiled loop (`--engine`, numba when installed);"
        " the paper: MATLAB on an i7-8565U laptop.",
        "",
        "| Filter | prediction median | correction median | total RMS (cdpr) | total RMS (paper) | total max (cdpr) "
        "| total max (paper) | total median, compiled (cdpr) |",
        "|:---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for lab, f in FILTERS:
        tm, tc = m[f"line_{f}"]["timing"], m[f"cpu_{f}"]["timing"]
        pr, pm = P["cpu"][lab]
        compiled = eng(tc["step_median_s"]) + {"numpy": " (numba missing: numpy)"}.get(tc.get("engine"), "")
        lines.append(f"| {lab} | {eng(tm['predict_median_s'])} | {eng(tm['correct_median_s'])} | "
                     f"{eng(tm['step_rms_s'])} | {eng(pr)} | {eng(tm['step_max_s'])} | {eng(pm)} | {compiled} |")
    sig = band_run.sigma_mm
    lines += [
        "",
        "## FK band on the calibration motion (§5.2) [mm]",
        "",
        "| | x | y | z |",
        "|:---|---:|---:|---:|",
        f"| σ (cdpr) | {sig['x']:.3g} | {sig['y']:.3g} | {sig['z']:.3g} |",
        "| σ (paper) | " + " | ".join(f"{v:.3g}" for v in P["sigma_mm"]) + " |",
        "",
    ]
    for name, title, key in (("circle_ekf-p_13", "§5.5 circle", "circle_mm"),
                             ("spiral_ekf-p_13", "§5.6 spiral", "spiral_mm")):
        mm = m[name]
        rms_ = [v * 1e3 for v in _xyz(mm, "position_error", "rms")]
        max_ = [v * 1e3 for v in _xyz(mm, "position_error", "max")]
        inside = mm.get("band", {}).get("inside_fraction", {})
        lines += [
            f"## {title}: EKF-P with two resolvers {{1,3}}, Coulomb compensation (eq 48) [mm]",
            "",
            "| | x | y | z |",
            "|:---|---:|---:|---:|",
            "| RMS (cdpr) | " + " | ".join(f"{v:.3g}" for v in rms_) + " |",
            "| RMS (paper) | " + " | ".join(f"{v:.3g}" for v in P[key]["rms"]) + " |",
            "| max (cdpr) | " + " | ".join(f"{v:.3g}" for v in max_) + " |",
            "| max (paper) | " + " | ".join(f"{v:.3g}" for v in P[key]["max"]) + " |",
            "| inside FK1234 ± 2σ (cdpr) | " + " | ".join(
                f"{100 * inside[a]:.1f} %" if inside.get(a) is not None else "—" for a in "xyz") + " |",
            "",
        ]
    nc = m["circle_ekf-p_13_nocomp"]
    lines += [
        "Without Coulomb compensation the circle's position RMS is "
        + " / ".join(f"{v * 1e3:.3g}" for v in _xyz(nc, "position_error", "rms")) + " mm (x / y / z): the estimate "
        "drifts along the arc two cable lengths leave free (ERRATA observation).",
        "",
        "The paper's §5 numbers come from the real prototype against FK1234 of four resolvers; cdpr's from the "
        "simulator against its ground truth (resolvers, 500 Hz, Coulomb friction 0.15–0.21 N m with cogging, "
        "1 mm calibration error), so they agree in kind, not digit for digit.",
        "",
    ]
    return "\n".join(lines)
