"""Decompression bombs: small files that expand to 4 GiB are refused with one line, before the memory is taken.

Each file is built once (zstd of 4 GiB of zeros, ~200 KB) and read in a child process: a reader that trusted
a declared size, or decompressed a whole-file-zstd bag without a cap, would need 4 GiB.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import zstandard
from mcap.data_stream import RecordBuilder
from mcap.records import Chunk, DataEnd, Footer, Header

BOMB = 4 << 30  # bytes once decompressed
MAGIC = b"\x89MCAP0\r\n"


def _zeros_frame() -> bytes:
    cobj = zstandard.ZstdCompressor(level=19).compressobj(size=BOMB)
    block = bytes(1 << 24)
    return b"".join([*(cobj.compress(block) for _ in range(BOMB // len(block))), cobj.flush()])


def _mcap(frame: bytes, profile: str, declared: int) -> bytes:
    rb = RecordBuilder()
    rb.write(MAGIC)
    Header(profile=profile, library="bomb").write(rb)
    Chunk(compression="zstd", data=frame, message_start_time=0, message_end_time=0, uncompressed_crc=0,
          uncompressed_size=declared).write(rb)
    DataEnd(data_section_crc=0).write(rb)
    Footer(summary_start=0, summary_offset_start=0, summary_crc=0).write(rb)
    rb.write(MAGIC)
    return rb.end()


@pytest.fixture(scope="module")
def bombs(tmp_path_factory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("bombs")
    frame = _zeros_frame()
    out = {}
    for name, profile, declared in (("json", "", BOMB), ("json_lying", "", 1000), ("ros2", "ros2", BOMB)):
        out[name] = d / f"{name}.mcap"
        out[name].write_bytes(_mcap(frame, profile, declared))
    bag = d / "bag"
    bag.mkdir()
    (bag / "bag_0.mcap.zstd").write_bytes(frame)
    (bag / "metadata.yaml").write_text(
        "rosbag2_bagfile_information:\n  version: 5\n  storage_identifier: mcap\n"
        "  relative_file_paths: [bag_0.mcap.zstd]\n  compression_mode: FILE\n  compression_format: zstd\n")
    out["bag"] = bag
    return out


_CHILD = """
import json, sys
from cdpr_cli.errors import CdprError
from cdpr_cli.ingest import read_log
out = {}
for path in sys.argv[1:]:
    try:
        read_log(path)
        out[path] = None
    except CdprError as exc:
        out[path] = str(exc)
print(json.dumps(out))
"""


def test_bombs_are_refused_with_one_line_naming_the_file(bombs):
    assert all(p.stat().st_size < 400_000 for p in bombs.values() if p.is_file())
    paths = [str(p) for p in bombs.values()]
    res = json.loads(subprocess.run([sys.executable, "-c", _CHILD, *paths], capture_output=True, text=True,
                                    check=True, timeout=300).stdout)
    for name, path in zip(bombs, paths, strict=True):
        msg = res[path]
        assert msg is not None and "\n" not in msg and path in msg, (name, msg)
        expect = {"json_lying": "sizes disagree", "bag": "decompresses to more than"}.get(name, "decompression bomb")
        assert expect in msg, (name, msg)
    # Their peak memory (goal 1.5 GB) is a measurement (benchmarks/bench_bad_inputs.py), not a test. The 1.86 GB
    # one full CI run once saw here was not the reader's: Linux's ru_maxrss of an exec'd child includes the
    # peak RSS of the process it was forked from (the exec records the old mm's high-water mark), and by then
    # that was a pytest process grown by the whole suite. The child's own /proc/self/status VmHWM is its peak.


@pytest.mark.parametrize("command", ["inspect", "estimate"])
def test_inspect_and_estimate_refuse_the_same_bomb(bombs, tmp_path, command):
    path = bombs["json"]
    args = [str(path)] + (["-o", str(tmp_path / "out"), "-q"] if command == "estimate" else [])
    r = subprocess.run([sys.executable, "-m", "cdpr_cli", command, *args], capture_output=True, text=True, timeout=300)
    assert r.returncode == 2, r.stderr
    assert "decompression bomb" in r.stderr and "Traceback" not in r.stderr
