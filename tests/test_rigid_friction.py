"""`cdpr estimate --friction-comp coulomb` on rigid platforms (issue 25 item 2): a short simulated log whose motors have
Coulomb friction (no cogging ripple: the robot files state none, so the compensation models the whole of it),
estimated with and without the compensation, measured against the truth."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from rigid_logs import estimate_metrics

from cdpr_cli.cli import cli
from cdpr_cli.ingest import read_log, write_log
from cdpr_cli.jobs.simulate import SimulateConfig
from cdpr_cli.jobs.simulate import run as simulate

ROBOTS = Path(__file__).resolve().parent / "data" / "robots"
# (robot file, trajectory, duration, samples kept: the main motion's; the numpy spatial filter costs ~2 ms a step)
CASES = {"planar": (ROBOTS / "planar4.toml", "line", None, slice(100, 400)),
         "spatial": (ROBOTS / "spatial8.toml", "circle", 0.5, slice(100, 300))}
MIN_TENSION = 10.0  # N: at 5 N the friction's mismatch near speed reversals lets a cable go slack in these motions


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    """``logs(kind)``: the short friction log of a kind, simulated once for the module."""
    made: dict[str, Path] = {}

    def get(kind: str) -> Path:
        if kind not in made:
            robot, traj, duration, cut = CASES[kind]
            tmp = tmp_path_factory.mktemp(f"friction-{kind}")
            simulate(SimulateConfig(output=str(tmp / "full.mcap"), trajectory=traj, robot=str(robot),
                                    duration=duration, rate=200.0, friction=True, friction_ripple=0.0,
                                    min_tension=MIN_TENSION))
            made[kind] = tmp / "log.mcap"
            write_log(read_log(tmp / "full.mcap").slice(cut), made[kind])
        return made[kind]

    return get


@pytest.fixture(scope="module", params=sorted(CASES))
def runs(request, tmp_path_factory, logs):
    """(kind, metrics without, metrics with the compensation) of one friction log."""
    kind = request.param
    robot, log = CASES[kind][0], logs(kind)
    tmp = tmp_path_factory.mktemp(f"friction-{kind}-out")
    out = {}
    for comp in ("none", "coulomb"):
        out[comp] = estimate_metrics(log, robot, tmp / comp, "--friction-comp", comp)
    return kind, out["none"], out["coulomb"]


def test_compensation_lowers_the_error(runs):
    """Without the compensation the model misses F_C = 0.18 N m per motor: the position error (the norm of its
    per-axis RMS) is several times larger than with it, the rotation angle's too (measured: planar 1.9 mm → 0.07 mm,
    12 → 0.96 mrad; spatial 2.2 → 0.07 mm, 1.8 → 0.30 mrad)."""
    _, none, comp = runs
    assert comp["friction_comp"] == "coulomb" and none["friction_comp"] == "none"

    def norm(m: dict) -> float:
        return float(np.linalg.norm([e for e in m["position_error"]["rms"].values() if e is not None]))

    assert norm(comp) * 10 < norm(none)
    assert comp["orientation_error"]["angle_rms"] * 4 < none["orientation_error"]["angle_rms"]


def test_compensated_sigma_covers_the_errors(runs):
    """With the compensation, 2σ covers the position and orientation errors on 70–99.9 % of the samples per axis
    (a 95 % band, loosened for a 1–2 s log; measured 0.88–0.99), their NEES means within 3 times their degrees of
    freedom (measured 2.1–2.5 for 1–3 dof; without: 85–4700), and the NIS within a few times its χ² mean."""
    _, none, comp = runs
    for block in ("position", "orientation"):
        nees = comp["consistency"][block]["nees"]
        assert nees["mean"] < 3 * nees["dof"] < none["consistency"][block]["nees"]["mean"], block
        for axis, c in comp["consistency"][block]["coverage_2sigma"].items():
            if c is not None:
                assert 0.7 <= c <= 0.999, (block, axis, c)
    assert comp["nis"]["mean"] < 3 * comp["nis_dof"] < none["nis"]["mean"]


def test_no_stated_friction_warns(tmp_path, logs):
    """A robot file without coulomb_friction: the rigid estimate warns, as the point mass does, that nothing is
    compensated."""
    robot = CASES["planar"][0]
    text = "\n".join(line for line in robot.read_text().splitlines() if not line.startswith("coulomb_friction"))
    bare = tmp_path / "bare.toml"
    bare.write_text(text)
    log = tmp_path / "log.mcap"
    write_log(read_log(logs("planar")).slice(slice(0, 80)), log)
    res = CliRunner().invoke(cli, ["estimate", str(log), "--robot", str(bare), "--friction-comp", "coulomb",
                                   "--no-figures", "-o", str(tmp_path / "out")], catch_exceptions=False)
    assert res.exit_code == 0, res.output
    assert "the robot file gives no coulomb_friction, nothing is compensated" in res.output
