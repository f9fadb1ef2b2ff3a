"""The estimate options are declared once (cdpr_cli/options.py): the click options of estimate, tune and
sweep, the sweep spec's option table and the metrics schema's enums all agree with the declaration, and
``--help`` shows them under their group headings."""

from __future__ import annotations

import ast
import json
import re
from dataclasses import fields
from pathlib import Path

import click
import pytest
from click.testing import CliRunner

from cdpr_cli.cli import all_commands, cli
from cdpr_cli.cli._options import estimate_config
from cdpr_cli.errors import ConfigError
from cdpr_cli.ingest.options import ReadOptions
from cdpr_cli.jobs import prepare, sweep
from cdpr_cli.jobs.estimate import EstimateConfig
from cdpr_cli.options import ESTIMATE, GROUPS, OPTIONS, SHARED, choices

ROOT = Path(__file__).resolve().parents[1]
#: the options each command declares it takes from the table
COMMAND_KEYS = {
    "estimate": {o.key for o in (*ESTIMATE, *SHARED)},
    "tune": {"robot", "mass_scale", "friction_comp", "filter", "sensors", "tuning", "jacobian", "engine", "checks",
             "topic", "joints", "effort", "columns", "angle_unit", "counts_per_rev", "time_unit", "max_memory",
             "strict", "gap_factor", "jobs", "scheduler", "quiet"},
    "sweep": {"jobs", "scheduler", "quiet"},
}
CHOICE_KEYS = [o.key for o in ESTIMATE if o.choices is not None]


def _params(command: str) -> dict[str, click.Parameter]:
    return {p.name: p for p in all_commands()[command].params if p.expose_value}


@pytest.mark.parametrize("command", sorted(COMMAND_KEYS))
def test_click_options_are_the_declared_ones(command):
    params = _params(command)
    ctx = click.Context(all_commands()[command])
    for key in COMMAND_KEYS[command]:
        opt = OPTIONS[key]
        p = params[opt.param]
        assert sorted(p.opts) == sorted(opt.flags), key
        assert p.get_default(ctx) == opt.default, key
        assert p.show_default == (opt.show_default or None) or p.show_default is False, key
        assert p.envvar == opt.envvar and p.metavar == opt.metavar, key
        if opt.kind == "choice":
            assert tuple(p.type.choices) == opt.choices(), key
    if command == "estimate":  # estimate's help is the declared one, word for word (but --jobs, its own)
        assert all(params[OPTIONS[k].param].help == OPTIONS[k].help for k in COMMAND_KEYS[command] - {"jobs"})


def test_tune_and_estimate_accept_the_same_choices():
    est, tune = _params("estimate"), _params("tune")
    for key in COMMAND_KEYS["tune"]:
        p = OPTIONS[key].param
        if isinstance(est[p].type, click.Choice):
            assert est[p].type.choices == tune[p].type.choices


@pytest.mark.parametrize("key", CHOICE_KEYS)
def test_sweep_spec_accepts_exactly_the_declared_choices(key, tmp_path):
    target, conv = sweep.OPTIONS[key]
    assert target == OPTIONS[key].target
    spec = tmp_path / "spec.toml"
    assert [conv(v, key, spec).config for v in choices(key)] == list(choices(key))
    with pytest.raises(ConfigError) as err:
        conv("nonesuch", key, spec)
    assert err.value.what == f"expected one of {', '.join(choices(key))}, got 'nonesuch'"


def test_the_sweep_table_is_the_declared_estimate_options():
    declared = {o.key: o.target for o in ESTIMATE if o.target is not None and o.sweep}
    assert {k: t for k, (t, _) in sweep.OPTIONS.items()} == declared
    # every EstimateConfig field a spec may set, and every ReadOptions field, is declared (none is left to the
    # sweep's untyped fallback or re-spelled by a command)
    targets = {o.target for o in ESTIMATE}
    assert {f.name for f in fields(EstimateConfig)} - set(sweep._NOT_OPTIONS) <= targets
    assert {f"read.{f.name}" for f in fields(ReadOptions)} - {"read.robot_joints"} <= targets


@pytest.mark.parametrize("path", sorted((ROOT / "schemas").glob("*.json")), ids=lambda p: p.name)
def test_no_schema_names_a_key_twice(path):
    """json.loads keeps the last of two equal keys silently: a key written twice hides the first's meaning."""
    def once(pairs: list) -> dict:
        keys = [k for k, _ in pairs]
        assert len(keys) == len(set(keys)), f"{path.name}: {sorted({k for k in keys if keys.count(k) > 1})}"
        return dict(pairs)

    json.loads(path.read_text(encoding="utf-8"), object_pairs_hook=once)


@pytest.mark.parametrize("schema_dir", [ROOT / "schemas", ROOT / "cdpr_cli" / "schemas"], ids=["repo", "package"])
def test_metrics_schema_enums_are_the_declared_choices(schema_dir):
    props = json.loads((schema_dir / "metrics.schema.json").read_text(encoding="utf-8"))["properties"]
    for key in ("filter", "jacobian", "friction_comp", "smoother"):
        assert tuple(props[key]["enum"]) == choices(key), key
    # the engine that ran: one of the loops --engine auto picks from
    assert tuple(props["timing"]["properties"]["engine"]["enum"]) == tuple(c for c in choices("engine") if c != "auto")


def test_the_jobs_accept_the_declared_choices():
    """The choices the jobs check themselves (until they ask the table) are the declared ones."""
    assert prepare.FILTERS == choices("filter")
    assert prepare.SMOOTHERS == choices("smoother")
    assert prepare.ENGINES == choices("engine")


def test_the_declaration_is_below_the_cli_and_the_jobs():
    """jobs/sweep.py reads the table: it imports neither click nor a command nor a job."""
    tree = ast.parse((ROOT / "cdpr_cli" / "options.py").read_text(encoding="utf-8"))
    mods = {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    mods |= {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module}
    assert not [m for m in mods if m.split(".")[0] == "click" or m.startswith(("cdpr_cli.cli", "cdpr_cli.jobs",
                                                                                 "cdpr_cli.report"))]


def test_estimate_config_from_declared_values():
    cfg = estimate_config({"filter_": "ekf-uk", "no_checks": True, "fk_cutoff": 10.0, "robot_path": "r.toml",
                           "chi": 5.0}, log="a.mcap")
    assert (cfg.filter, cfg.checks, cfg.fk_cutoff_hz, cfg.robot, cfg.chi) == ("ekf-uk", False, 10.0, "r.toml", 5.0)
    assert estimate_config({"no_checks": False}, log="a.mcap").checks is True
    with pytest.raises(TypeError, match="outdir"):
        estimate_config({"outdir": "x"}, log="a.mcap")


HEADING = re.compile(r"^  (\S.*?):(\s|$)")  # "  Model:   the robot and ..."


def _sections(command: str) -> dict[str, list[str]]:
    """``--help``'s option lines under each heading ("" for the ungrouped ones)."""
    res = CliRunner().invoke(cli, [command, "--help"], terminal_width=120)
    assert res.exit_code == 0, res.output
    assert "\x1b" not in res.output and not re.search("[\u2500-\u257f]", res.output)  # plain text, no box
    lines = res.output.split("Options:\n", 1)[1].splitlines()
    out: dict[str, list[str]] = {}
    current = ""
    for line in lines:
        if (m := HEADING.match(line)) and not m.group(1).startswith("-"):
            current = m.group(1)
            out[current] = []
            continue
        if line.startswith("  -"):  # an option at the top level: in no group
            current = ""
        if re.match(r"^ +-", line):  # an option's line: its flags and metavar, then its help
            out.setdefault(current, []).append(line.strip().split("  ")[0].replace(",", ""))
    return out


@pytest.mark.parametrize(("command", "headings"), [
    ("estimate", ["Input mapping", "Model", "Filter", "Reference", "Outputs", "Execution"]),
    ("tune", ["Input mapping", "Model", "Filter", "Fit", "Outputs", "Execution"]),
    ("sweep", ["Outputs", "Execution"]),
])
def test_help_shows_the_options_under_group_headings(command, headings):
    sections = _sections(command)
    assert [h for h in sections if h] == headings
    assert sections[""] == ["-h --help"]  # only --help stands outside a group
    titles = {key: title for key, (title, _) in GROUPS.items()}
    for key in COMMAND_KEYS[command]:
        opt = OPTIONS[key]
        assert any(opt.flag in entry.split() for entry in sections[titles[opt.group]]), key


def test_every_command_module_is_in_the_lazy_table():
    """The CLI imports a command's module only when its name is asked for (cdpr_cli.cli.COMMANDS): a module that
    registers a command and is missing from the table would never load nor show in --help."""
    import re
    from pathlib import Path

    from cdpr_cli import cli as cli_pkg

    here = Path(cli_pkg.__file__).parent
    declared = {m.group(1): f.stem for f in here.glob("*.py")
                for m in re.finditer(r'@cli\.command\("([^"]+)"\)', f.read_text(encoding="utf-8"))}
    assert declared == cli_pkg.COMMANDS
    assert sorted(all_commands()) == sorted(declared)
