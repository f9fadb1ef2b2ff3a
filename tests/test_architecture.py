"""Imports point one way: cli → jobs → report/ingest → core; the core is pure numpy/scipy, and its parts point
down too: mechanics (the robot model) ← kinematics, estimators, simulation ← evaluation, checks, calibration."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PKG = Path(__file__).resolve().parents[1] / "cdpr_cli"
CORE_FORBIDDEN = (
    "click", "matplotlib", "pandas", "mcap", "jsonschema", "tomllib", "tomli",
    "cdpr_cli.ingest", "cdpr_cli.report", "cdpr_cli.cli", "cdpr_cli.jobs", "cdpr_cli.config",
    "cdpr_cli.atomic", "cdpr_cli.schemas_util",
)


def _imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(encoding="utf-8"))
    out: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module:
            out.add(node.module)
    return out


def _hits(mods: set[str], forbidden: tuple[str, ...]) -> list[str]:
    return sorted(m for m in mods for f in forbidden if m == f or m.startswith(f + "."))


CORE_FILES = sorted((PKG / "core").rglob("*.py"))


@pytest.mark.parametrize("path", CORE_FILES, ids=lambda p: p.relative_to(PKG / "core").as_posix())
def test_core_imports_nothing_but_numpy_scipy_and_core(path):
    assert not _hits(_imports(path), CORE_FORBIDDEN)
    # and no file I/O builtins in the core
    src = path.read_text(encoding="utf-8")
    assert "open(" not in src.replace("np.open", "")


def test_core_really_does_not_load_forbidden_modules():
    """Importing every core module in a fresh interpreter loads none of the forbidden packages."""
    import subprocess
    import sys

    mods = [_module_name(p) for p in CORE_FILES]
    code = (
        "import sys\n"
        + "".join(f"import {m}\n" for m in mods)
        + f"bad = [m for m in sys.modules if m.split('.')[0] in ('click','matplotlib','pandas','mcap') "
        f"or any(m.startswith(f) for f in {CORE_FORBIDDEN[6:]!r})]\n"
        "print(','.join(bad))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == ""


@pytest.mark.parametrize("layer", ["ingest", "report"])
def test_adapters_do_not_import_the_cli_or_jobs(layer):
    for path in sorted((PKG / layer).rglob("*.py")):
        assert not _hits(_imports(path), ("click", "cdpr_cli.cli", "cdpr_cli.jobs")), path


def test_matplotlib_only_in_report_layer():
    for path in sorted(PKG.rglob("*.py")):
        if "report" in path.relative_to(PKG).parts:
            continue
        assert not _hits(_imports(path), ("matplotlib",)), path


# ---- the whole house: every import counts, type-only and function-level ones included ------------------------
# The floors, top down: a module may import its own floor's and lower floors' modules, never a higher one's.
FLOORS = {"__main__": 7, "cli": 6, "jobs": 5, "report": 4, "ingest": 3, "config": 3, "options": 3, "core": 2,
          "atomic": 2, "schemas_util": 2, "progress": 1, "log": 1, "errors": 1, "limits": 1, "inputs": 1,
          "interrupts": 1, "rigid_config": 3}


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(PKG.parent).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _floor(module: str) -> int:
    parts = module.split(".")
    return 0 if len(parts) == 1 else FLOORS[parts[1]]  # the package root holds only __version__


def import_graph(sources: dict[str, str]) -> dict[str, set[str]]:
    """module → the cdpr_cli modules it imports anywhere in its text (``if TYPE_CHECKING:`` and inside functions
    too: a type-only import is still an arrow a reader follows)."""
    def resolve(name: str) -> str:
        while name not in sources and "." in name:
            name = name.rsplit(".", 1)[0]
        return name

    graph: dict[str, set[str]] = {}
    for mod, text in sources.items():
        out: set[str] = set()
        for node in ast.walk(ast.parse(text)):
            if isinstance(node, ast.Import):
                out.update(resolve(a.name) for a in node.names if a.name.startswith("cdpr_cli"))
            elif isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("cdpr_cli"):
                out.update(resolve(f"{node.module}.{a.name}") for a in node.names)
        graph[mod] = out - {mod}
    return graph


def circles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The import circles: strongly connected components of more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        for w in graph.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                found.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def upward(graph: dict[str, set[str]]) -> list[str]:
    return sorted(f"{m} -> {o}" for m, outs in graph.items() for o in outs if _floor(o) > _floor(m))


def _house() -> dict[str, str]:
    return {_module_name(p): p.read_text(encoding="utf-8") for p in sorted(PKG.rglob("*.py"))}


def test_no_import_closes_a_circle_or_points_up():
    graph = import_graph(_house())
    assert not circles(graph)
    assert not upward(graph)


def test_a_type_only_import_that_points_up_or_closes_a_circle_fails():
    house = _house()
    up = dict(house)
    up["cdpr_cli.core.mechanics.robot"] += "\nif TYPE_CHECKING:\n    from cdpr_cli.jobs.estimate import X\n"
    assert upward(import_graph(up)) == ["cdpr_cli.core.mechanics.robot -> cdpr_cli.jobs.estimate"]
    circle = dict(house)
    circle["cdpr_cli.jobs.prepare"] += "\nif TYPE_CHECKING:\n    from cdpr_cli.jobs.estimate import EstimateRun\n"
    assert any({"cdpr_cli.jobs.estimate", "cdpr_cli.jobs.prepare"} <= set(c) for c in circles(import_graph(circle)))


# ---- the core's own parts: the robot model is the ground floor ---------------------------------------------------
# A core module imports modules of its own part or of a part on a lower floor: never a higher one's, nor a sibling's
# on its own floor (the kinematics, the estimators and the simulator know nothing of each other).
CORE_FLOORS = {"mechanics": 1, "kinematics": 2, "estimators": 2, "simulation": 2, "evaluation": 3, "checks": 3,
               "calibration": 3}


def _core_part(module: str) -> str | None:
    parts = module.split(".")
    return parts[2] if len(parts) > 2 and parts[1] == "core" else None


def core_crossings(graph: dict[str, set[str]]) -> list[str]:
    """The core imports that point from one part to another on its own floor or a higher one."""
    out = []
    for mod, outs in graph.items():
        if (part := _core_part(mod)) is None:
            continue
        for other in outs:
            to = _core_part(other)
            if to is not None and to != part and CORE_FLOORS[to] >= CORE_FLOORS[part]:
                out.append(f"{mod} -> {other}")
    return sorted(out)


def test_every_core_module_is_in_a_part():
    parts = {p.relative_to(PKG / "core").parts[0] for p in CORE_FILES if p.parent != PKG / "core"}
    assert parts == set(CORE_FLOORS)
    assert [p.name for p in CORE_FILES if p.parent == PKG / "core"] == ["__init__.py"]


def test_the_core_parts_point_down():
    assert not core_crossings(import_graph(_house()))


def test_a_core_import_that_points_up_or_sideways_fails():
    house = _house()
    up = dict(house)
    up["cdpr_cli.core.mechanics.robot"] += "\nif TYPE_CHECKING:\n    from cdpr_cli.core.estimators.ekf import Tuning\n"
    assert core_crossings(import_graph(up)) == ["cdpr_cli.core.mechanics.robot -> cdpr_cli.core.estimators.ekf"]
    side = dict(house)
    side["cdpr_cli.core.kinematics.fk"] += "\nfrom cdpr_cli.core.simulation import simulate\n"
    assert core_crossings(import_graph(side)) == ["cdpr_cli.core.kinematics.fk -> cdpr_cli.core.simulation.simulate"]
