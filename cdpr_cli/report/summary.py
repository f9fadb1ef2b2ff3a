"""The one-screen summaries `cdpr estimate` and `cdpr fk-band` print: a run's errors per axis, its
reference evaluation (APE/RPE, clock, frame) and its consistency (NIS, NEES, 2σ coverage), from the
metrics document (schemas/metrics.schema.json)."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from cdpr_cli.report.runs import default_label
from cdpr_cli.report.tables import eng


def _fmt(x: float | None) -> str:
    return eng(x)


def estimate_summary(m: Mapping[str, Any]) -> str:
    """A one-screen table of a run's RMS/max errors per axis, from its metrics document (a rigid platform's:
    :func:`rigid_summary`)."""
    if m.get("platform"):
        return rigid_summary(m)
    lines = [
        f"{default_label(m)} on {m['log']}: {m['n_samples']} samples, dt {m['dt'] * 1e3:.4g} ms, "
        f"reference {m['reference']}",
        f"{'':24}{'x':>11}{'y':>11}{'z':>11}",
    ]
    rows = [("position RMS [m]", "position_error", "rms"), ("position max [m]", "position_error", "max"),
            ("velocity RMS [m/s]", "velocity_error", "rms"), ("velocity max [m/s]", "velocity_error", "max"),
            ("FK position RMS [m]", "fk_position_error", "rms"), ("FK velocity RMS [m/s]", "fk_velocity_error", "rms")]
    for title, key, stat in rows:
        if key in m:
            vals = m[key][stat]
            lines.append(f"{title:24}" + "".join(f"{_fmt(vals[a]):>11}" for a in "xyz"))
    if m.get("truth_missing"):
        lines.append("truth in the log lacks " + ", ".join(m["truth_missing"]) + " (not measured)")
    if "reference_eval" in m:
        lines.extend(reference_summary(m["reference_eval"]))
    if "band" in m:
        f = m["band"]["inside_fraction"]
        lines.append(f"{'inside ±' + format(m['band']['k'], 'g') + 'σ band':24}"
                     + "".join(f"{_fmt(f[a]):>11}" for a in "xyz"))
    tm = m["timing"]
    lines.append(f"CPU per step: predict {_fmt(tm['predict_median_s'])} s, correct {_fmt(tm['correct_median_s'])} s"
                 f" (median); total RMS {_fmt(tm['step_rms_s'])} s, max {_fmt(tm['step_max_s'])} s")
    cv = m["constraint_violation"]
    lines.append(f"ΦᵀΦ max {_fmt(cv['max'])} m⁴, RMS {_fmt(cv['rms'])} m⁴; mean NIS {_fmt(m['nis_mean'])}")
    lines.extend(consistency_lines(m))
    return "\n".join(lines)


def reference_summary(r: Mapping[str, Any]) -> list[str]:
    """The summary's lines of a ``--reference`` evaluation: pairs, clock, frame, APE/RPE, per-axis errors."""
    sync = f" (--sync auto, correlation {r['sync']['correlation']:.3f})" if r.get("sync") else ""
    out = [f"reference {r['file']} ({r['kind']}): {r['n_matched']} of {r['n_rows']} samples associated "
           f"({r['n_skipped']} skipped as non-finite or repeated, {r['n_unmatched']} unmatched); "
           f"clock offset {r['t_offset'] * 1e3:.6g} ms{sync}"]
    if r.get("alignment"):
        a = r["alignment"]
        out.append(f"aligned (Umeyama{' Sim(3)' if r['correct_scale'] else ' SE(3)'}): rotation "
                   f"{a['rotation_angle_deg']:.4g}°, translation " + ",".join(f"{v:.6g}" for v in a["translation"])
                   + " m" + (f", scale {a['scale']:.6g}" if r["correct_scale"] else ""))
    ape = r["ape"]
    out.append("APE [m]: " + ", ".join(f"{k} {_fmt(ape[k])}" for k in ("rmse", "mean", "median", "std", "min", "max")))
    if r.get("rpe"):
        rpe = r["rpe"]
        out.append(f"RPE over {rpe['delta_s']:g} s [m]: " + ", ".join(
            f"{k} {_fmt(rpe[k])}" for k in ("rmse", "mean", "median", "std", "min", "max")))
    for title, key, stat in (("ref position RMS [m]", "position_error", "rms"),
                             ("ref velocity RMS [m/s]", "velocity_error", "rms")):
        vals = r[key][stat]
        out.append(f"{title:24}" + "".join(f"{_fmt(vals[a]):>11}" for a in "xyz"))
    return out


def pose_reference_lines(r: Mapping[str, Any]) -> list[str]:
    """A rigid platform's ``--reference`` poses: evo's APE and RPE RMSE per pose relation."""
    out = []
    for title, key in (("pose APE", "pose_ape"), ("pose RPE", "pose_rpe")):
        e = r.get(key)
        if e:
            over = f" over {e['delta_s']:g} s" if "delta_s" in e else ""
            out.append(f"{title}{over} (evo) RMSE: translation {_fmt(e['translation_part']['rmse'])} m, rotation "
                       f"{_fmt(e['rotation_angle_deg']['rmse'])}°, full transformation "
                       f"{_fmt(e['full_transformation']['rmse'])}")
    return out


def consistency_lines(m: Mapping[str, Any]) -> list[str]:
    """NIS against its χ² band; with truth, NEES, 2σ coverage and σ/RMS; the smoothed errors; tuning notes."""
    out = []
    nis = m.get("nis") or {}
    if nis.get("mean") is not None:
        lo, hi = nis["mean_band"]
        out.append(f"NIS mean {_fmt(nis['mean'])} (χ² 95 % band of the mean {_fmt(lo)}–{_fmt(hi)} for "
                   f"{nis['dof']:.3g} angles); {nis['inside_fraction'] * 100:.1f} % of samples inside their band")
    for title, key in (("position", "position"), ("velocity", "velocity")):
        c = (m.get("consistency") or {}).get(key)
        if c:
            cov, r = c["coverage_2sigma"], c["sigma_over_rms"]
            line = (f"{title}: inside ±2σ " + "/".join(f"{cov[a]:.2f}" for a in "xyz") + ", median σ/RMS "
                    + "/".join(f"{_fmt(r[a])}" for a in "xyz"))
            if "nees" in c:
                line += f", NEES mean {_fmt(c['nees']['mean'])} (band {_fmt(c['nees']['mean_band'][0])}–" \
                        f"{_fmt(c['nees']['mean_band'][1])})"
            out.append(line)
    out.extend(verdict_lines(m.get("verdict")))
    sm = m.get("smoothed")
    if sm:
        for title, key in (("smoothed position RMS [m]", "position_error"), ("smoothed velocity RMS [m/s]",
                                                                              "velocity_error")):
            out.append(f"{title:24}" + "".join(f"{_fmt(sm[key]['rms'][a]):>11}" for a in "xyz"))
        for key in ("position", "velocity"):
            c = (sm.get("consistency") or {}).get(key)
            if c:
                out.append(f"smoothed {key}: inside ±2σ " + "/".join(f"{c['coverage_2sigma'][a]:.2f}" for a in "xyz"))
        out.extend(verdict_lines(sm.get("verdict"), "smoothed "))
    out.extend(f"tuning: {note}" for note in m.get("tuning_notes", []))
    out.extend(observability_lines(m))
    return out


def observability_lines(m: Mapping[str, Any]) -> list[str]:
    """The observability note of metrics.json's block, unless it was a warning (already said on stderr)."""
    obs = m.get("observability") or {}
    return [f"observability: {obs['note']}"] if obs.get("note") and not obs.get("warned") else []


def verdict_lines(v: Mapping[str, Any] | None, what: str = "") -> list[str]:
    """The σ verdict (:mod:`cdpr_cli.report.verdict`) and, unless honest, what to try."""
    if not v:
        return []
    return [f"{what}verdict: {v['text']}"] + ([] if v["sigma"] == "honest" else [f"  try: {v['advice']}"])


def _rows(blocks: Mapping[str, Any], rows: list[tuple[str, str, str]]) -> list[str]:
    """``title  v1  v2  v3`` lines of (title, block, stat) from metrics ``blocks`` (a block's own axes, in order)."""
    out = []
    for title, key, stat in rows:
        if key in blocks and blocks[key] and any(v is not None for v in blocks[key][stat].values()):
            vals = blocks[key][stat]
            out.append(f"{title:30}" + "".join(f"{a + ' ' + _fmt(v):>14}" for a, v in vals.items() if v is not None))
    return out


RIGID_ROWS = [("position RMS [m]", "position_error", "rms"), ("position max [m]", "position_error", "max"),
              ("orientation RMS [rad]", "orientation_error", "rms"),
              ("orientation max [rad]", "orientation_error", "max"),
              ("velocity RMS [m/s]", "velocity_error", "rms"),
              ("angular velocity RMS [rad/s]", "angular_velocity_error", "rms")]


def rigid_summary(m: Mapping[str, Any]) -> str:
    """A rigid platform's run (metrics with ``platform``): errors per axis of position, orientation (tangent axes)
    and the twist, the rotation angle, the FK baseline, evo's APE, NIS, NEES and 2σ coverage per block, the verdict,
    the smoothed errors and the tuning notes."""
    ref = "the truth" if m["reference"] == "truth" else "the all-cable FK"
    lines = [f"{default_label(m)} on a {m['platform']} rigid platform, {m['log']}: {m['n_samples']} samples, dt "
             f"{m['dt'] * 1e3:.4g} ms, errors against {ref}"]
    lines += _rows(m, RIGID_ROWS)
    o = m["orientation_error"]
    lines.append(f"{'rotation angle [rad]':30}{'RMS ' + _fmt(o['angle_rms']):>14}{'max ' + _fmt(o['angle_max']):>14}")
    lines += _rows(m, [("FK position RMS [m]", "fk_position_error", "rms"),
                       ("FK orientation RMS [rad]", "fk_orientation_error", "rms"),
                       ("FK velocity RMS [m/s]", "fk_velocity_error", "rms"),
                       ("FK angular velocity RMS [rad/s]", "fk_angular_velocity_error", "rms")])
    if m.get("ape"):
        a, f = m["ape"], m.get("fk_ape") or {}
        lines.append("APE (evo, unaligned): full transformation RMSE " + _fmt(a["full_transformation"]["rmse"])
                     + ", rotation angle RMSE " + _fmt(a["rotation_angle_deg"]["rmse"]) + "°"
                     + (f" (FK: {_fmt(f['full_transformation']['rmse'])}, {_fmt(f['rotation_angle_deg']['rmse'])}°)"
                        if f else ""))
    if m.get("reference_eval"):
        lines += reference_summary(m["reference_eval"]) + pose_reference_lines(m["reference_eval"])
    lines.append(f"CPU per step {_fmt(m['timing']['step_mean_s'])} s (mean); ΦᵀΦ max "
                 f"{_fmt(m['constraint_violation']['max'])} m⁴; mean NIS {_fmt(m['nis_mean'])}")
    nis = m.get("nis") or {}
    if nis.get("mean") is not None:
        lo, hi = nis["mean_band"]
        lines.append(f"NIS mean {_fmt(nis['mean'])} (χ² 95 % band of the mean {_fmt(lo)}–{_fmt(hi)} for "
                     f"{nis['dof']:.3g} angles)")
    lines += _rigid_consistency(m.get("consistency") or {})
    lines.extend(verdict_lines(m.get("verdict")))
    sm = m.get("smoothed")
    if sm:
        lines += _rows(sm, [(f"smoothed {t}", k, s) for t, k, s in RIGID_ROWS if s == "rms"])
        lines += _rigid_consistency(sm.get("consistency") or {}, "smoothed ")
        lines.extend(verdict_lines(sm.get("verdict"), "smoothed "))
    lines.extend(f"tuning: {note}" for note in m.get("tuning_notes", []))
    lines.extend(observability_lines(m))
    return "\n".join(lines)


def _rigid_consistency(c: Mapping[str, Any], what: str = "") -> list[str]:
    out = []
    for key, block in c.items():
        cov = "/".join(f"{v:.2f}" for v in block["coverage_2sigma"].values() if v is not None)
        line = f"{what}{key.replace('_', ' ')}: inside ±2σ {cov}"
        if "nees" in block:
            ne = block["nees"]
            line += f", NEES mean {_fmt(ne['mean'])} (band {_fmt(ne['mean_band'][0])}–{_fmt(ne['mean_band'][1])})"
        out.append(line)
    return out
