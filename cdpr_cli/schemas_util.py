"""Access to the JSON Schemas in ``schemas/`` and validation with one-line, path-naming errors."""

from __future__ import annotations

import json
from functools import cache
from pathlib import Path
from typing import Any

import jsonschema

from cdpr_cli.errors import CdprError, ConfigError
from cdpr_cli.limits import MAX_NESTING, nesting_depth

SCHEMA_DIR = Path(__file__).resolve().parent / "schemas"


@cache
def load_schema(name: str) -> dict[str, Any]:
    """Load ``schemas/<name>.schema.json``."""
    with open(SCHEMA_DIR / f"{name}.schema.json", encoding="utf-8") as fh:
        return json.load(fh)


def json_path(path: Any) -> str:
    """Render a jsonschema error path as ``cable[2].winch_radius``."""
    out = ""
    for part in path:
        out += f"[{part}]" if isinstance(part, int) else (f".{part}" if out else str(part))
    return out or "(top level)"


def validate(
    instance: Any, schema: str, *, path: str | Path, error: type[CdprError] = ConfigError, index_base: int = 0
) -> None:
    """Validate ``instance`` against a schema; raise ``error`` naming the file and the first bad key.

    A document nested deeper than :data:`cdpr_cli.limits.MAX_NESTING` is refused first (jsonschema
    walks it recursively: a RecursionError, not a message).
    """
    if nesting_depth(instance) > MAX_NESTING:
        raise error(f"nested more than {MAX_NESTING} levels deep", path=path,
                    hint=f"cdpr's {schema} files nest a few levels; this is not one")
    validator = jsonschema.Draft202012Validator(load_schema(schema))
    errors = sorted(validator.iter_errors(instance), key=lambda e: (len(e.path), list(map(str, e.path))))
    if not errors:
        return
    err = errors[0]
    loc = json_path([p + index_base if isinstance(p, int) else p for p in err.path])
    if err.validator == "additionalProperties":
        extra = sorted(set(err.instance) - set(err.schema.get("properties", {})))
        what = f"unknown key {', '.join(repr(k) for k in extra)}"
        raise error(what, path=path, where=loc or None,
                    hint="allowed: " + ", ".join(sorted(err.schema.get("properties", {}))))
    if err.validator == "required":
        raise error(err.message.replace(" is a required property", " is missing"), path=path,
                    where=loc if err.path else None)
    raise error(f"{err.message}", path=path, where=loc)
