"""Regenerate the two hand-made estimate output directories used by tests/test_report_*.py.

    python tests/data/report/make_runs.py

The tables are closed-form signals (a 5th-degree rest-to-rest law from p_i to p_f as in paper §4.2,
plus deterministic sinusoidal "errors"), not filter output; metrics.json is computed from them so
that both files agree. Run only to change the golden inputs deliberately, then regenerate the
expected tables with ``CDPR_REGEN_GOLDEN=1 pytest tests/test_report_tables.py``.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
N, DT = 50, 0.02
P_I, P_F = np.array([0.89, 0.84, 0.95]), np.array([1.0, 1.0, 1.5])
A = np.array([[0.0, 0.0, 1.89], [1.69, 0.0, 1.89], [1.69, 1.775, 1.89], [0.0, 1.775, 1.89]])
R_WINCH = 0.036


def reference(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    s = t / t[-1]
    law = 10 * s**3 - 15 * s**4 + 6 * s**5
    dlaw = (30 * s**2 - 60 * s**3 + 30 * s**4) / t[-1]
    return P_I + law[:, None] * (P_F - P_I), dlaw[:, None] * (P_F - P_I)


def stats(e: np.ndarray) -> dict:
    return {"rms": dict(zip("xyz", (float(v) for v in np.sqrt(np.mean(e**2, axis=0))), strict=True)),
            "max": dict(zip("xyz", (float(v) for v in np.max(np.abs(e), axis=0)), strict=True))}


def make(name: str, filt: str, amp_p: float, amp_v: float, mass_scale: float, open_loop: bool, band: bool,
         timing: dict, formulation: dict) -> None:
    t = np.arange(N) * DT
    ref_p, ref_v = reference(t)
    k = np.arange(N)[:, None]
    phase = np.array([0.0, 1.0, 2.0])
    p = ref_p + amp_p * np.sin(0.37 * k + phase) * np.array([1.0, 1.2, 1.8])
    v = ref_v + amp_v * np.cos(0.23 * k + phase) * np.array([1.0, 1.1, 1.3])
    fk_p = ref_p + 1.2e-4 * np.sign(np.sin(0.9 * k + phase)) * np.array([1.0, 1.05, 2.0])
    fk_v = ref_v + 6.0e-2 * np.sin(1.7 * k + phase)
    l = np.linalg.norm(p[:, None, :] - A[None], axis=2)
    l0 = np.linalg.norm(P_I[None] - A, axis=1)
    theta = (l - l0) / R_WINCH
    l_ref = np.linalg.norm(ref_p[:, None, :] - A[None], axis=2)
    theta_ref = (l_ref - l0) / R_WINCH
    omega_ref = np.einsum("nij,nj->ni", (ref_p[:, None, :] - A[None]) / l_ref[:, :, None], ref_v) / R_WINCH
    dl = np.einsum("nij,nj->ni", (p[:, None, :] - A[None]) / l[:, :, None], v)
    omega = dl / R_WINCH
    tension = 7.4 + 0.8 * np.sin(0.1 * k + np.arange(4)) + 0.3 * (p[:, 2:3] - 0.95)
    sigma_p = np.full((N, 3), 3.0e-4)
    nis = np.full(N, np.nan) if open_loop else 3.0 + np.sin(0.5 * np.arange(N))
    cols = {"t": t}
    cols.update({a: p[:, j] for j, a in enumerate("xyz")})
    cols.update({f"v{a}": v[:, j] for j, a in enumerate("xyz")})
    cols.update({f"theta_{i + 1}": theta[:, i] for i in range(4)})
    cols.update({f"omega_{i + 1}": omega[:, i] for i in range(4)})
    cols.update({f"tension_{i + 1}": tension[:, i] for i in range(4)})
    cols.update({f"sigma_{a}": sigma_p[:, j] for j, a in enumerate("xyz")})
    cols.update({f"sigma_v{a}": 10 * sigma_p[:, j] for j, a in enumerate("xyz")})
    cols.update({f"sigma_theta_{i + 1}": np.full(N, 1e-3) for i in range(4)})
    cols.update({f"sigma_omega_{i + 1}": np.full(N, 1e-2) for i in range(4)})
    cols["nis"] = nis
    for pre, (pp, vv) in (("ref", (ref_p, ref_v)), ("fk", (fk_p, fk_v))):
        cols.update({f"{pre}_{a}": pp[:, j] for j, a in enumerate("xyz")})
        cols.update({f"{pre}_v{a}": vv[:, j] for j, a in enumerate("xyz")})
    out = HERE / name
    out.mkdir(exist_ok=True)
    meta = {"filter": filt, "sensors": [1, 2, 3], "log": "sim.mcap", "robot": "paper", "reference": "truth"}
    with open(out / "estimate.csv", "w", encoding="utf-8", newline="") as fh:
        for key, val in meta.items():
            fh.write(f"# {key}: {json.dumps(val)}\n")
        fh.write(",".join(cols) + "\n")
        data = np.column_stack(list(cols.values()))
        for row in data:
            fh.write(",".join("" if x != x else f"{x:.17g}" for x in row) + "\n")
    metrics = {
        "format": "cdpr.metrics/1", "cdpr_version": "0.1.0", "filter": filt, "formulation": formulation,
        "sensors": [1, 2, 3], "log": "sim.mcap", "robot": "paper", "robot_file": None, "tuning": "paper",
        "jacobian": "paper", "friction_comp": "none", "mass_scale": mass_scale, "open_loop": open_loop,
        "n_samples": N, "duration_s": float(t[-1]), "dt": DT, "reference": "truth",
        "position_error": stats(p - ref_p), "velocity_error": stats(v - ref_v),
        "fk_position_error": stats(fk_p - ref_p), "fk_velocity_error": stats(fk_v - ref_v),
        "timing": timing,
        "constraint_violation": {"max": 3.8e-16, "rms": 2.8e-16} if filt == "ekf-p"
        else {"max": 7.3e-15, "rms": 1.4e-15},
        "nis_mean": None if open_loop else float(np.nanmean(nis)),
        "nis_dof": 0.0 if open_loop else 3.0, "n_gaps": 0, "n_masked": 0,
        "warnings": ["open loop: the filter never corrects the model"] if open_loop else [],
    }
    if not open_loop:
        metrics["motor_error"] = {"theta_rms": [float(v) for v in np.sqrt(np.mean((theta - theta_ref) ** 2, axis=0))],
                                  "omega_rms": [float(v) for v in np.sqrt(np.mean((omega - omega_ref) ** 2, axis=0))]}
    if band:
        sig = {"x": 0.8e-4, "y": 1.2e-4, "z": 2.0e-4}
        half = 2.0 * np.array([sig[a] for a in "xyz"])
        inside = np.mean(np.abs(p - fk_p) <= half, axis=0)
        metrics["band"] = {"sigma": sig, "k": 2.0, "inside_fraction": dict(zip("xyz", map(float, inside), strict=True)),
                           "source": "band.json"}
    with open(out / "metrics.json", "w", encoding="utf-8") as fh:
        json.dump(metrics, fh, indent=2)
        fh.write("\n")


if __name__ == "__main__":
    make("ekf_p", "ekf-p", 1.5e-4, 2.8e-3, 1.0, False, True,
         {"predict_median_s": 4.1e-5, "correct_median_s": 3.2e-5, "step_median_s": 7.4e-5,
          "step_rms_s": 8.0e-5, "step_max_s": 6.1e-4},
         {"alpha": 1e7, "xi": 1.0, "omega": 10.0})
    make("ekf_uk_dm_open", "ekf-uk", 1.9e-2, 6.5e-2, 1.2, True, False,
         {"predict_median_s": 6.0e-5, "correct_median_s": 0.0, "step_median_s": 6.0e-5,
          "step_rms_s": 9.9e-5, "step_max_s": 6.4e-4},
         {"chi": 1000.0, "phi": 1000.0})
