"""The bounds cdpr puts on what it reads, in one place: sizes, counts, nesting and memory.

Every reader and loader takes its limits from here, so a file that would make cdpr run away (a
decompression bomb, a 250 MB CSV row, 100 000 columns, TOML nested 10 000 deep) is refused with one
line instead, in bounded memory and time. The values are far above any real robot or log:

* :data:`MAX_CABLES` — cables of a robot file and motors of a log (real cable robots have 3 to 16);
* :data:`MAX_COMMENT_BYTES` — one ``#`` comment line of a CSV log (an embedded robot description is a
  few kB per cable);
* :func:`max_row_bytes` — one CSV data row: :data:`ROW_BYTES_PER_COLUMN` per header column (a
  float's ``repr`` is at most 24 characters) plus :data:`ROW_BYTES_SLACK`;
* :data:`MAX_HEADER_BYTES` — the CSV header line;
* :data:`MAX_TOML_BYTES` — a robot, tuning, waypoints or sweep TOML file (tomllib is pure Python: a larger
  one is refused unread), a bag's ``metadata.yaml``, a waypoints CSV; :data:`MAX_JSON_BYTES` — a ``--band``
  JSON, a run's ``metrics.json``, a sweep's ``sweep.json``; both counted as read
  (:func:`cdpr_cli.inputs.read_input`);
* :data:`MAX_NESTING` — arrays/tables/objects in TOML, YAML and JSON (cdpr's own files nest 4 deep);
* :func:`max_memory` — the most bytes a reader may decompress or hold for one log: ``--max-memory``
  (``ReadOptions.max_memory``), else the ``CDPR_MAX_MEMORY`` environment variable (refused when it is
  not a size of at least :data:`MIN_MEMORY`), else :data:`DEFAULT_MAX_MEMORY`;
* :func:`text_budget` and :func:`check_parse_cost` — a text table parsed whole (a ``--reference`` CSV or TUM
  file, a CSV log read by ``--columns``, a sweep's results.csv): its parse takes memory per byte and per cell
  (:data:`CSV_PARSE_COST`) or line (:data:`TUM_PARSE_COST`), which must fit the memory budget; the bytes are
  bounded as they are read, the cells counted in them before they are parsed;
* :func:`decompression_limit` — what the MCAP readers (an MCAP chunk, all chunks of a file, a
  whole-file-zstd rosbag2 file) may decompress: the budget the user set, else one derived from the data
  (:data:`BOMB_RATIO` times the compressed size, at least :data:`DECOMPRESSED_FLOOR`, at most
  :data:`DEFAULT_MAX_MEMORY`). A chunk's declared size is checked against it before allocating, a streamed
  decompression stops at it.
"""

from __future__ import annotations

import os
import re
from typing import Any

from cdpr_cli.errors import ConfigError, InputError

MAX_CABLES = 256
MAX_COMMENT_BYTES = 16 << 20
MAX_HEADER_BYTES = 1 << 20
ROW_BYTES_PER_COLUMN = 64
ROW_BYTES_SLACK = 1024
MAX_NESTING = 64
MAX_TOML_BYTES = 1 << 20  # a 256-cable robot file is ~100 kB; tomllib is pure Python, so more is refused unread
MAX_JSON_BYTES = 16 << 20  # a band.json, a run's metrics.json, a sweep.json: cdpr writes a few kB of each
DEFAULT_MAX_MEMORY = 1 << 30  # 1 GiB: an hour at 1 kHz decodes to ~0.3 GB; a bomb stops here (bench_bad_inputs.py)
MAX_MEMORY_ENV = "CDPR_MAX_MEMORY"
MIN_MEMORY = 1 << 20  # a budget below 1 MiB is a typing slip (512 for 512M), not a budget
# Memory of parsing a text table whole, bytes per byte of the file and per cell (CSV: its bytes, a copy, pandas'
# string cells, a float64 column at a time) or per line (TUM: its lines as str, a row of 8 floats). Fitted to the
# peak RSS of the whole process (fk-band on the sample log): a 100 MB CSV reference of 5.6 M cells 0.90 GB
# (model 0.87), 42 MB of 14 M two-digit cells 0.93 GB (0.92); a 111 MB TUM file of 1.4 M lines 0.53 GB
# (0.50), 42 MB of 2.6 M short lines 0.46 GB (0.44).
CSV_PARSE_COST = (6, 48)
TUM_PARSE_COST = (3, 120)
BOMB_RATIO = 1000  # zstd reaches ~1000x only on constant data: more, from a small input, is a bomb
DECOMPRESSED_FLOOR = 256 << 20  # bytes any input may expand to, whatever its compressed size
MEMORY_HINT = "--max-memory SIZE (or $CDPR_MAX_MEMORY) raises the limit for a real log"

_SIZE = re.compile(r"\s*([0-9]+(?:\.[0-9]*)?)\s*([kmgt]?)(i?b?)\s*", re.IGNORECASE)
_UNITS = {"": 1, "k": 1 << 10, "m": 1 << 20, "g": 1 << 30, "t": 1 << 40}


def max_row_bytes(n_columns: int) -> int:
    """The longest CSV data row accepted for a header of ``n_columns`` columns."""
    return ROW_BYTES_PER_COLUMN * max(1, n_columns) + ROW_BYTES_SLACK


def parse_size(text: str) -> int | None:
    """``"2G"``, ``"512M"``, ``"1.5GiB"``, ``"1000000"`` → bytes (powers of 1024); None when not a size."""
    m = _SIZE.fullmatch(text)
    if m is None:
        return None
    value = float(m.group(1)) * _UNITS[m.group(2).lower()]
    return int(value) if value >= 1 else None


def given_max_memory(option: int | None = None) -> int | None:
    """The budget the user set, bytes: ``option`` (``--max-memory``), else the environment's ``CDPR_MAX_MEMORY``;
    None when neither is set (an empty variable is not set). A variable that is not a size of at least
    :data:`MIN_MEMORY` is a ConfigError: silently ignored, it would leave the user's bound unapplied."""
    if option is not None:
        return int(option)
    text = os.environ.get(MAX_MEMORY_ENV, "") or ""
    if not text.strip():
        return None
    size = parse_size(text)
    if size is None or size < MIN_MEMORY:
        raise ConfigError(f"expected a size of at least 1M like 2G, 512M or 1500000000, got {text!r}",
                          where=f"${MAX_MEMORY_ENV}", hint="unset it for the default (1G)")
    return size


def max_memory(option: int | None = None) -> int:
    """The memory budget of one log's reading, bytes: :func:`given_max_memory`, else :data:`DEFAULT_MAX_MEMORY`."""
    given = given_max_memory(option)
    return given if given is not None else DEFAULT_MAX_MEMORY


def size_text(n_bytes: float) -> str:
    """A size for a message in the units :func:`parse_size` reads (``2G`` is 2 GiB): ``1.3 GiB``, ``5.68 MiB``."""
    return f"{n_bytes / 2**30:.3g} GiB" if n_bytes >= 2**30 else f"{n_bytes / 2**20:.3g} MiB"


def physical_memory() -> int | None:
    """Bytes of memory this machine has free for a run now (Linux ``MemAvailable``, else the physical total), or
    None where neither is known."""
    try:
        with open("/proc/meminfo", encoding="ascii") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return int(os.sysconf("SC_PHYS_PAGES")) * int(os.sysconf("SC_PAGE_SIZE"))
    except (AttributeError, OSError, ValueError):
        return None


def held_budget(option: int | None = None) -> int | None:
    """The most bytes a job may hold for one log's whole-log arrays: the budget the user set
    (:func:`given_max_memory`), else the memory the machine has free (:func:`physical_memory`)."""
    given = given_max_memory(option)
    return given if given is not None else physical_memory()


def text_budget(option: int | None = None, cost: tuple[int, int] = CSV_PARSE_COST) -> int:
    """The most bytes of a text table parsed whole: :func:`max_memory` over its ``cost`` per byte."""
    return max_memory(option) // cost[0]


def check_parse_cost(n_bytes: int, n_items: int, cost: tuple[int, int], option: int | None, *, path: object,
                     items: str = "cells") -> None:
    """Refuse a text table of ``n_bytes`` bytes and ``n_items`` cells (or lines) whose parse would take more than
    the memory budget (:func:`max_memory` of ``option``): short cells cost more than their bytes say."""
    budget = max_memory(option)
    need = cost[0] * n_bytes + cost[1] * n_items
    if need > budget:
        raise InputError(f"{n_bytes} bytes in {n_items} {items} would take about {need} bytes to parse, more than "
                         f"the {budget}-byte memory budget", path=path, hint=MEMORY_HINT)


def decompression_limit(compressed: int, option: int | None = None) -> int:
    """The most bytes ``compressed`` bytes may expand to: the budget the user set (:func:`given_max_memory`,
    which then also admits a log beyond the ratio), else :data:`BOMB_RATIO` times ``compressed``, at least
    :data:`DECOMPRESSED_FLOOR` and at most :data:`DEFAULT_MAX_MEMORY`."""
    given = given_max_memory(option)
    if given is not None:
        return given
    return min(DEFAULT_MAX_MEMORY, max(DECOMPRESSED_FLOOR, BOMB_RATIO * int(compressed)))


def nesting_depth(doc: Any, limit: int = MAX_NESTING) -> int:
    """Depth of nested lists/dicts in ``doc`` (a scalar is 0), counted without recursion and stopping
    once past ``limit`` (then ``limit + 1`` is returned)."""
    depth = 0
    level = [doc]
    while level:
        nxt: list = []
        for item in level:
            if isinstance(item, dict):
                nxt.extend(item.values())
            elif isinstance(item, list | tuple):
                nxt.extend(item)
        if not nxt and not any(isinstance(i, dict | list | tuple) for i in level):
            break
        depth += 1
        if depth > limit:
            return depth
        level = nxt
    return depth
