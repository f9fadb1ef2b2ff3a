"""Comparisons of re-computed numbers with committed ones, at a tolerance the computation justifies.

A re-simulation repeats the same floating-point operations, but numpy, scipy and BLAS may order a sum, pick a
SIMD kernel or a LAPACK path differently from one release (or one CPU) to the next: the results then differ in
the last bits (here about 3e-16 relative), which is round-off, not a regression. These helpers compare such
numbers relative to the scale of their column, say where and by how much they differ, and compare exactly only
what is cdpr's own (quantised counts, text it formats, the layout it chooses). A compressed file's bytes, or the
version string a library writes into a header, are never compared.
"""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import numpy as np

# A re-simulation of a few thousand RK4 steps (sample_logs/, tests/bad_inputs/) reproduces its floats to about
# 3e-16 of their column's scale across numpy 1.24-2.4 and scipy 1.10-1.17; 1e-12 leaves three orders of margin
# for round-off and still catches any change of the model, the controller or the noise (>= 1e-9 relative).
RESIM_RTOL = 1e-12


def _scale(expected: np.ndarray) -> np.ndarray:
    """Per-column magnitude (a near-zero value is judged against its column, not against itself)."""
    e = np.abs(np.where(np.isfinite(expected), expected, 0.0))
    s = e.max(axis=0, keepdims=True) if e.ndim > 1 else np.full_like(e, e.max(initial=0.0))
    return np.where(s > 0, s, 1.0)


def assert_close(actual, expected, *, rtol: float = RESIM_RTOL, what: str = "array") -> None:
    """``actual`` equals ``expected`` to ``rtol`` of each column's scale; NaN and ±inf must match exactly.

    On failure, the message counts the values off, and gives the worst one's index, both values and the
    absolute and relative difference.
    """
    a, e = np.asarray(actual, dtype=float), np.asarray(expected, dtype=float)
    assert a.shape == e.shape, f"{what}: shape {a.shape} != {e.shape}"
    special = ~np.isfinite(e) | ~np.isfinite(a)
    same_special = (np.isnan(a) & np.isnan(e)) | (a == e)
    bad = np.argwhere(special & ~same_special)
    assert bad.size == 0, f"{what}: non-finite values differ at {tuple(bad[0])}: {a[tuple(bad[0])]} vs " \
                          f"{e[tuple(bad[0])]}"
    scale = np.broadcast_to(_scale(e), e.shape)
    diff = np.where(special, 0.0, np.abs(a - e))
    rel = diff / scale
    off = rel > rtol
    if off.any():
        i = np.unravel_index(np.argmax(rel), rel.shape)
        raise AssertionError(
            f"{what}: {int(off.sum())} of {rel.size} values differ by more than {rtol:g} of their column's scale; "
            f"worst at index {tuple(int(k) for k in i)}: {a[i]!r} vs {e[i]!r} (abs {diff[i]:.3g}, "
            f"rel {rel[i]:.3g})")


# ------------------------------------------------------------------------------------------------ text files

_CELL = re.compile(r"([,;\t])")


def _number(cell: str) -> float | None:
    try:
        return float(cell)
    except ValueError:
        return None


def _text(data: bytes) -> str:
    return data.decode("utf-16") if data[:2] in (b"\xff\xfe", b"\xfe\xff") else data.decode("utf-8")


def assert_same_table_text(made: bytes, committed: bytes, *, rtol: float = RESIM_RTOL, what: str = "file") -> None:
    """Two delimited text files (CSV, ';'- or tab-separated, any line ending or UTF-16) hold the same cells.

    Every non-numeric cell, delimiter and line break is compared exactly (cdpr's own layout); numeric cells
    to ``rtol`` of their column's largest committed value.
    """
    assert (made[:2] in (b"\xff\xfe", b"\xfe\xff")) == (committed[:2] in (b"\xff\xfe", b"\xfe\xff")), \
        f"{what}: encodings differ"
    a_lines, e_lines = _text(made), _text(committed)
    breaks = re.compile(r"\r\n|\r|\n")
    assert breaks.findall(a_lines) == breaks.findall(e_lines), f"{what}: line endings or line count differ"
    a_rows, e_rows = breaks.split(a_lines), breaks.split(e_lines)
    scale: dict[int, float] = {}
    pairs: list[tuple[int, int, float, float]] = []
    for n, (ra, re_) in enumerate(zip(a_rows, e_rows, strict=True), start=1):
        ca, ce = _CELL.split(ra), _CELL.split(re_)
        assert len(ca) == len(ce), f"{what}: line {n}: {len(ca) // 2 + 1} cells vs {len(ce) // 2 + 1}"
        for j, (x, y) in enumerate(zip(ca, ce, strict=True)):
            if x == y:
                if (v := _number(y)) is not None and math.isfinite(v):
                    scale[j] = max(scale.get(j, 0.0), abs(v))
                continue
            u, v = _number(x), _number(y)
            assert u is not None and v is not None and math.isfinite(u) and math.isfinite(v), \
                f"{what}: line {n}, cell {j // 2 + 1}: {x!r} vs {y!r}"
            scale[j] = max(scale.get(j, 0.0), abs(v))
            pairs.append((n, j, u, v))
    for n, j, u, v in pairs:
        s = scale[j] or 1.0
        assert abs(u - v) <= rtol * s, (f"{what}: line {n}, cell {j // 2 + 1}: {u!r} vs {v!r} (abs {abs(u - v):.3g}, "
                                        f"{abs(u - v) / s:.3g} of the column's scale {s:.3g}; tolerance {rtol:g})")


# ------------------------------------------------------------------------------------------------ MCAP files

def _plain(obj):
    """A decoded ROS 2 message (mcap-ros2-support's dynamic classes) as dicts and lists."""
    if isinstance(obj, (list, tuple)):
        return [_plain(x) for x in obj]
    if hasattr(obj, "__slots__"):
        return {k: _plain(getattr(obj, k)) for k in obj.__slots__}
    if isinstance(obj, (bytes, bytearray, memoryview)):
        return list(bytes(obj))
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    return obj


def _leaves(tree, path=""):
    """(path, value) of every leaf of a JSON-like tree, in order."""
    if isinstance(tree, dict):
        yield path + "{}", tuple(tree)
        for k, v in tree.items():
            yield from _leaves(v, f"{path}.{k}")
    elif isinstance(tree, list):
        yield path + "[]", len(tree)
        for i, v in enumerate(tree):
            yield from _leaves(v, f"{path}[{i}]")
    else:
        yield path, tree


def mcap_content(path: Path) -> dict:
    """What an MCAP file says, read by the mcap library: header profile, schemas, channels, metadata, messages.

    JSON messages are parsed, ROS 2 (CDR) ones decoded by mcap-ros2-support, others kept as bytes. The writer's
    library string and the chunks' compressed bytes are left out: a dependency chooses them.
    """
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    ros2, decoders = DecoderFactory(), {}
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        header = reader.get_header()
        meta = [(m.name, dict(m.metadata)) for m in reader.iter_metadata()]
        messages = []
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            if channel.message_encoding == "json":
                body = json.loads(message.data)
            elif channel.message_encoding == "cdr":
                if schema.id not in decoders:
                    decoders[schema.id] = ros2.decoder_for("cdr", schema)
                body = _plain(decoders[schema.id](message.data))
            else:
                body = bytes(message.data)
            messages.append({"topic": channel.topic, "log_time": message.log_time,
                             "publish_time": message.publish_time, "sequence": message.sequence, "data": body})
        summary = reader.get_summary()
    schemas = sorted((s.name, s.encoding, bytes(s.data)) for s in summary.schemas.values())
    channels = sorted((c.topic, c.message_encoding, sorted(c.metadata.items())) for c in summary.channels.values())
    return {"profile": header.profile, "schemas": schemas, "channels": channels, "metadata": meta,
            "messages": messages}


def assert_same_mcap_content(made: Path, committed: Path, *, rtol: float = RESIM_RTOL) -> None:
    """Two MCAP files say the same, floats in their messages to ``rtol`` of each field's scale."""
    a, e = mcap_content(made), mcap_content(committed)
    for key in ("profile", "schemas", "channels", "metadata"):
        assert a[key] == e[key], f"{committed.name}: {key} differ"
    assert len(a["messages"]) == len(e["messages"]), \
        f"{committed.name}: {len(a['messages'])} messages vs {len(e['messages'])}"
    la, le = list(_leaves(a["messages"])), list(_leaves(e["messages"]))
    assert [p for p, _ in la] == [p for p, _ in le], f"{committed.name}: message structure differs"
    field = re.compile(r"\[\d+\]")  # one scale per field across messages and array positions
    scale: dict[str, float] = {}
    for (p, v) in le:
        if isinstance(v, float) and math.isfinite(v):
            k = field.sub("[]", p)
            scale[k] = max(scale.get(k, 0.0), abs(v))
    for (p, x), (_, y) in zip(la, le, strict=True):
        if x == y or (isinstance(x, float) and isinstance(y, float) and math.isnan(x) and math.isnan(y)):
            continue
        assert isinstance(x, float) and isinstance(y, float) and math.isfinite(x) and math.isfinite(y), \
            f"{committed.name}: messages{p}: {x!r} vs {y!r}"
        s = scale.get(field.sub("[]", p)) or 1.0
        assert abs(x - y) <= rtol * s, (f"{committed.name}: messages{p}: {x!r} vs {y!r} (abs {abs(x - y):.3g}, "
                                        f"{abs(x - y) / s:.3g} of the field's scale; tolerance {rtol:g})")
