"""`cdpr sweep` on a rigid-platform robot file (issue 25): each cell's metrics are `cdpr estimate`'s on the same log
and options (the planar platform of tests/data/robots/planar4.toml, a 150-sample 200 Hz log), its orientation and
angular velocity in the results table, the sweep report over them, and the point-mass options refused up front."""

from __future__ import annotations

import json
from pathlib import Path

import pandas as pd
import pytest
from click.testing import CliRunner
from test_estimate_rigid import PLANAR, _log

from cdpr_cli.cli import cli
from cdpr_cli.config import PAPER_ROBOT
from cdpr_cli.ingest import read_log, write_log
from cdpr_cli.jobs.sweep import TIMINGS, flatten

SETTINGS = (("ekf-uk", "none"), ("ekf-uk", "rts"), ("ukf-uk", "none"))  # the grid's cells in its order, less one


def invoke(*args):
    return CliRunner().invoke(cli, [str(a) for a in args])


@pytest.fixture(scope="module")
def planar_log(tmp_path_factory):
    return _log(tmp_path_factory.mktemp("planar"), "planar")


def _spec(path: Path, log: Path, body: str) -> Path:
    path.write_text(f"logs = [{json.dumps(str(log))}]\nrobot = {json.dumps(str(PLANAR))}\n{body}\n", encoding="utf-8")
    return path


@pytest.fixture(scope="module")
def swept(planar_log, tmp_path_factory):
    tmp = tmp_path_factory.mktemp("sweep")
    spec = _spec(tmp / "spec.toml", planar_log, '[grid]\nfilter = ["ekf-uk", "ukf-uk"]\nsmoother = ["none", "rts"]')
    res = invoke("sweep", spec, "-o", tmp / "out", "--jobs", "1", "-q")
    assert res.exit_code == 0, res.output
    return tmp, pd.read_parquet(tmp / "out" / "results.parquet")


def _close(a, b, rel: float = 1e-12) -> bool:
    return a == pytest.approx(b, rel=rel, abs=0.0)


@pytest.mark.parametrize("filt, smoother", SETTINGS)
def test_each_cell_is_the_estimate_of_its_options(swept, planar_log, filt, smoother):
    """The row's numbers are metrics.json's of `cdpr estimate` with the same options: the same filter on the same
    log (all but the CPU time)."""
    tmp, table = swept
    row = table[(table["filter"] == filt) & (table["smoother"] == smoother)].iloc[0]
    assert row["status"] == "ok" and row["error"] == "" and row["n_samples"] == 150, row["error"]
    out = tmp / f"est-{filt}-{smoother}"
    res = invoke("estimate", planar_log, "--robot", PLANAR, "--filter", filt, "--smoother", smoother, "--no-figures",
                 "-q", "-o", out)
    assert res.exit_code == 0, res.output
    m = json.loads((out / "metrics.json").read_text())
    for k, v in flatten(m).items():  # every metric column, to the bit (the same parts, the same sums)
        if k not in TIMINGS:
            assert row[k] == v or (v is None and pd.isna(row[k])), k
    o, w = m["orientation_error"], m["angular_velocity_error"]
    assert _close(row["ori_rms"], o["angle_rms"]) and _close(row["ori_max"], o["angle_max"])
    assert _close(row["ori_rms_phi"], o["rms"]["phi"]) and _close(row["ori_max_phi"], o["max"]["phi"])
    assert _close(row["angvel_rms_wz"], w["rms"]["wz"]) and _close(row["angvel_rms"], w["rms"]["wz"])
    for name, block in (("pos", "position_error"), ("vel", "velocity_error")):
        b = m[block]
        for a in "xy":
            assert _close(row[f"{name}_rms_{a}"], b["rms"][a]) and _close(row[f"{name}_max_{a}"], b["max"][a])
        assert _close(row[f"{name}_rms"], (b["rms"]["x"] ** 2 + b["rms"]["y"] ** 2) ** 0.5)
        assert f"{name}_rms_z" not in table.columns  # a planar platform has no z
    assert _close(row["fk_ori_rms"], m["fk_orientation_error"]["angle_rms"])
    assert _close(row["nees_orientation"], m["consistency"]["orientation"]["nees"]["mean"])
    assert row["nees_orientation_dof"] == 1 and row["nis_dof"] == m["nis_dof"]
    assert _close(row["nis_mean"], m["nis_mean"]) and _close(row["constraint_max"], m["constraint_violation"]["max"])
    if smoother == "rts":
        assert _close(row["smoothed_ori_rms"], m["smoothed"]["orientation_error"]["angle_rms"])
        assert row["smoothed_ori_rms"] < row["ori_rms"]
    else:
        assert pd.isna(row["smoothed_ori_rms"])
    # the filter itself: the all-cable FK's orientation error, bettered
    assert 0 < row["ori_rms"] < row["fk_ori_rms"] < 2e-3 and 0 < row["step_mean_s"] < 0.05


def test_a_sweep_without_a_filter_takes_the_rigid_default(swept, planar_log):
    """As `cdpr estimate` without --filter on a rigid robot file: EKF-UK (the point mass's EKF-P default is not
    taken), so the cell is the grid's ekf-uk one, to the bit."""
    tmp, table = swept
    spec = _spec(tmp / "default.toml", planar_log, "")
    res = invoke("sweep", spec, "-o", tmp / "default", "--jobs", "1", "-q")
    assert res.exit_code == 0, res.output
    row = pd.read_parquet(tmp / "default" / "results.parquet").iloc[0]
    ekf_uk = table[(table["filter"] == "ekf-uk") & (table["smoother"] == "none")].iloc[0]
    assert row["ori_rms"] == ekf_uk["ori_rms"] and row["pos_rms"] == ekf_uk["pos_rms"]


def test_the_sweep_report_ranks_and_draws_the_orientation(swept):
    tmp, _ = swept
    res = invoke("report", tmp / "out", "--metric", "ori_rms", "--figures", tmp / "figs")
    assert res.exit_code == 0, res.output
    md = res.stdout
    assert "metric ori_rms (lower is better)" in md
    assert "ori_rms [µrad]" in md and "angvel_rms [mrad/s]" in md and "step_mean_s [" in md  # (ms or µs: a CPU time)
    assert sorted(p.name for p in (tmp / "figs").iterdir()) == ["sensitivity_filter.png", "sensitivity_smoother.png"]
    res = invoke("report", tmp / "out", "--metric", "nees_orientation", "--format", "json")
    assert res.exit_code == 0, res.output
    assert "closest to its expectation (nees_orientation_dof)" in json.loads(res.stdout)["summary"]


@pytest.mark.parametrize("body, key, what", [
    ("open_loop = true", "open_loop", "an open-loop rigid run is not built yet"),
    ("[grid]\nmass_scale = [1.0, 1.2]", "grid.mass_scale[2]", "a scaled rigid platform is not built yet"),
    ('jacobian = "exact"', "jacobian", "the rigid filter's Jacobian is its own"),
    ('engine = "compiled"\nfilter = "ukf-uk"', "engine", "UKF-UK has no compiled kernels"),  # (its EKFs have)
])
def test_point_mass_options_are_refused_up_front_naming_the_key(planar_log, tmp_path, body, key, what):
    """Before any cell runs and before anything is written: the rigid estimate's own refusal, at the spec's key."""
    spec = _spec(tmp_path / "spec.toml", planar_log, body)
    res = invoke("sweep", spec, "-o", tmp_path / "out")
    lines = res.stderr.strip().splitlines()
    assert res.exit_code == 2 and len(lines) == 1, res.output
    assert lines[0].startswith(f"cdpr: error: {spec}: {key}: not available on a rigid platform" if key != "engine"
                               else f"cdpr: error: {spec}: {key}: the rigid-platform UKF-UK"), lines[0]
    assert what in lines[0] and "planar4.toml" in lines[0]
    assert not (tmp_path / "out").exists()


def test_a_robot_axis_mixes_point_mass_and_rigid_cells(swept, planar_log, tmp_path):
    """grid.robot over a point-mass and a rigid robot file: each cell runs its own filter (the rigid log on the
    point-mass robot refused in that cell's one line, naming the log); the report ranks the cells that ran."""
    _, table = swept
    full, pm_log = tmp_path / "full.mcap", tmp_path / "pm.mcap"
    assert invoke("simulate", "--trajectory", "line", "--duration", "1", "-q", "-o", full).exit_code == 0
    write_log(read_log(full).slice(slice(200, 500)), pm_log)  # 0.3 s of the motion at 1 kHz
    pm_robot = PAPER_ROBOT
    spec = tmp_path / "mixed.toml"
    spec.write_text(f"logs = [{json.dumps(str(planar_log))}, {json.dumps(str(pm_log))}]\nengine = \"numpy\"\n"
                    f"[grid]\nrobot = [{json.dumps(str(PLANAR))}, {json.dumps(str(pm_robot))}]\n", encoding="utf-8")
    res = invoke("sweep", spec, "-o", tmp_path / "out", "--jobs", "1", "-q")
    assert res.exit_code == 2, res.output
    assert "1 of 4 cells failed" in res.stderr and "a point-mass robot file's filters" in res.stderr
    t = pd.read_parquet(tmp_path / "out" / "results.parquet")
    assert t["status"].tolist() == ["ok", "failed", "ok", "ok"]
    rigid = table[(table["filter"] == "ekf-uk") & (table["smoother"] == "none")].iloc[0]
    assert t["ori_rms"].iat[0] == rigid["ori_rms"] and t["pos_rms"].iat[0] == rigid["pos_rms"]
    pm = t.iloc[3]  # the point mass on its own log: its columns, no orientation
    assert 0 < pm["pos_rms"] < 1e-2 and pm["pos_rms_z"] > 0 and pd.isna(pm["ori_rms"])
    res = invoke("report", tmp_path / "out")
    assert res.exit_code == 0 and "4 cells (1 failed)" in res.stdout, res.output


def test_rigid_cells_on_the_compiled_engine_build_its_kernels_once_up_front(monkeypatch):
    """Rigid runs that ask for ``--engine compiled`` build the rigid kernels once before the runs, said in one note,
    not once in each worker; not for one run, for ``auto`` (short logs stay numpy), the UKF or kernels already
    built."""
    from cdpr_cli.core.estimators import ekf_fast, rigid_fast
    from cdpr_cli.core.estimators import registry as estimators
    from cdpr_cli.jobs.estimate import EstimateConfig, build_kernels_once

    built: list[int] = []
    missing = [True]
    monkeypatch.setattr(ekf_fast, "available", lambda: True)
    monkeypatch.setattr(estimators.RigidEkfCompiled, "needs_build", lambda self: missing[0])
    monkeypatch.setattr(rigid_fast, "build", lambda: built.append(1))

    def cells(engine: str = "compiled", name: str = "ekf-uk", k: int = 2) -> list:
        return [EstimateConfig(log=f"{i}.mcap", robot=str(PLANAR), engine=engine, filter=name) for i in range(k)]

    notes: list[str] = []
    build_kernels_once(cells(), notes.append)
    assert built == [1] and len(notes) == 1 and "compiled rigid filter" in notes[0]
    for cfgs in (cells(k=1), cells("auto"), cells("numpy"), cells(name="ukf-uk")):
        build_kernels_once(cfgs, notes.append)
    missing[0] = False
    build_kernels_once(cells(), notes.append)
    assert built == [1] and len(notes) == 1


def test_rigid_cells_build_no_compiled_kernels(monkeypatch):
    """A sweep of rigid cells does not build the point-mass kernels up front: its cells do not use them."""
    from cdpr_cli.core.estimators import ekf_fast
    from cdpr_cli.jobs.estimate import EstimateConfig, build_kernels_once

    built: list[bool] = []
    monkeypatch.setattr(ekf_fast, "available", lambda: True)
    monkeypatch.setattr(ekf_fast, "compiled_for", lambda smoother: False)
    monkeypatch.setattr(ekf_fast, "build", lambda smoother: built.append(smoother))
    build_kernels_once([EstimateConfig(log=f"{k}.mcap", robot=str(PLANAR)) for k in "ab"], lambda note: None)
    assert built == []
    build_kernels_once([EstimateConfig(log=f"{k}.mcap") for k in "ab"], lambda note: None)
    assert built == [False]
