"""Imports point one way: cli → jobs → report/ingest → core; the core is pure numpy/scipy."""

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


@pytest.mark.parametrize("path", CORE_FILES, ids=lambda p: p.name)
def test_core_imports_nothing_but_numpy_scipy_and_core(path):
    assert not _hits(_imports(path), CORE_FORBIDDEN)
    # and no file I/O builtins in the core
    src = path.read_text(encoding="utf-8")
    assert "open(" not in src.replace("np.open", "")


def test_core_really_does_not_load_forbidden_modules():
    """Importing every core module in a fresh interpreter loads none of the forbidden packages."""
    import subprocess
    import sys

    mods = [f"cdpr_cli.core.{p.stem}" for p in CORE_FILES if p.stem != "__init__"]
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
