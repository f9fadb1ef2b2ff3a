"""The format registry: content before extension, open to new readers, atomic writers, clear errors."""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from test_ingest_common import assert_error, assert_same_log, make_log

import cdpr_cli.ingest as ingest
from cdpr_cli.errors import ConfigError, InputError, LogFormatError
from cdpr_cli.ingest import detect_format, read_log, reader_names, register_reader, write_log, writer_names
from cdpr_cli.ingest.csv_log import CsvReader
from cdpr_cli.ingest.mcap_json import McapJsonReader
from cdpr_cli.log import Log

FAST = settings(derandomize=True, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])


@pytest.fixture
def restore_registry():
    saved = dict(ingest._READERS)
    yield
    ingest._READERS.clear()
    ingest._READERS.update(saved)


def test_builtin_formats():
    assert reader_names()[:2] == ["mcap", "csv"]
    assert set(writer_names()) >= {"mcap", "csv"}


@pytest.mark.parametrize("fmt, wrong_name", [("mcap", "log.csv"), ("csv", "log.mcap"), ("csv", "log.txt"),
                                             ("mcap", "log")])
def test_content_wins_over_extension(tmp_path, fmt, wrong_name):
    log = make_log(3, 10, truth=True)
    right = tmp_path / f"right.{fmt}"
    write_log(log, right)
    wrong = tmp_path / wrong_name
    wrong.write_bytes(right.read_bytes())
    assert detect_format(wrong) == fmt
    assert_same_log(read_log(wrong), log)


def test_extension_is_the_fallback(tmp_path):
    """Content nobody recognises goes to the reader of its extension, which names the problem."""
    path = tmp_path / "broken.mcap"
    path.write_bytes(b"\x89MCAX0\r\n" + b"\0" * 100)
    assert detect_format(path) == "mcap"
    assert_error(pytest.raises(LogFormatError, read_log, path).value, path, "bad magic")
    path = tmp_path / "empty.csv"
    path.write_bytes(b"")
    assert_error(pytest.raises(LogFormatError, read_log, path).value, path, "file is empty")
    path = tmp_path / "notes.csv"
    path.write_text("time,value\n0,1\n")
    assert_error(pytest.raises(LogFormatError, read_log, path).value, path, "no 't' column")


@pytest.mark.parametrize("blob, what", [
    (b"", "file is empty"),
    (b"GIF89a\x00\x01", "not a log file of a known format"),
    (b"x,y\n1,2\n", "not a log file of a known format"),
])
def test_unknown_content_and_extension(tmp_path, blob, what):
    path = tmp_path / "data.bin"
    path.write_bytes(blob)
    err = pytest.raises(LogFormatError, read_log, path).value
    assert_error(err, path, what)
    if blob:
        assert "mcap (.mcap)" in str(err) and "csv (.csv)" in str(err)


def test_missing_file_and_directory(tmp_path):
    missing = tmp_path / "nope.mcap"
    err = pytest.raises(InputError, read_log, missing).value
    assert_error(err, missing, "no such file")
    err = pytest.raises(InputError, read_log, missing, fmt="csv").value
    assert_error(err, missing, "no such file")
    err = pytest.raises(InputError, read_log, tmp_path).value
    assert_error(err, tmp_path, "is a directory")


def test_forced_format(tmp_path):
    log = make_log(3, 5)
    write_log(log, tmp_path / "x.mcap")
    err = pytest.raises(LogFormatError, read_log, tmp_path / "x.mcap", fmt="csv").value
    assert_error(err, tmp_path / "x.mcap", "line 1")
    with pytest.raises(ConfigError, match="unknown log format 'bag'.*known: mcap, csv"):
        read_log(tmp_path / "x.mcap", fmt="bag")


def test_writer_by_extension_or_format(tmp_path):
    log = make_log(3, 5)
    write_log(log, tmp_path / "UPPER.MCAP")
    assert detect_format(tmp_path / "UPPER.MCAP") == "mcap"
    write_log(log, tmp_path / "table.dat", fmt="csv")
    assert detect_format(tmp_path / "table.dat") == "csv"
    err = pytest.raises(ConfigError, write_log, log, tmp_path / "x.txt").value
    assert_error(err, tmp_path / "x.txt", "cannot tell the log format from the extension '.txt'", ".mcap, .csv")
    with pytest.raises(ConfigError, match="unknown log format 'hdf5'"):
        write_log(log, tmp_path / "x.h5", fmt="hdf5")
    assert not (tmp_path / "x.txt").exists() and not (tmp_path / "x.h5").exists()


def test_missing_output_directory_and_directory_as_output(tmp_path):
    with pytest.raises(InputError, match="output directory does not exist"):
        write_log(make_log(3, 5), tmp_path / "no" / "x.csv")
    (tmp_path / "d.mcap").mkdir()
    err = pytest.raises(InputError, write_log, make_log(3, 5), tmp_path / "d.mcap").value
    assert_error(err, tmp_path / "d.mcap", "output path is a directory")


def test_path_with_a_nul_byte():
    with pytest.raises(InputError, match="invalid path"):
        read_log("bad\0name.csv")


@pytest.mark.parametrize("ext", ["mcap", "csv"])
def test_failed_write_leaves_the_old_file_and_no_temp(tmp_path, monkeypatch, ext):
    from cdpr_cli.ingest import mcap_writer

    out = tmp_path / f"x.{ext}"
    out.write_bytes(b"previous")

    def boom(*args, **kwargs):
        raise OSError("disk full")

    if ext == "mcap":
        monkeypatch.setattr(mcap_writer.CdrMcapWriter, "close", boom)
    else:
        import cdpr_cli.atomic
        real = cdpr_cli.atomic.os.fdopen

        def fdopen(*args, **kwargs):
            fh = real(*args, **kwargs)
            fh.write = boom
            return fh
        monkeypatch.setattr(cdpr_cli.atomic.os, "fdopen", fdopen)
    with pytest.raises(InputError, match="cannot write: disk full"):
        write_log(make_log(3, 50), out)
    assert out.read_bytes() == b"previous"
    assert [p.name for p in tmp_path.iterdir()] == [out.name]


def test_cross_format_conversion_is_lossless(tmp_path):
    log = make_log(5, 80, effort_kind="torque", truth=True)
    write_log(log, tmp_path / "a.mcap")
    write_log(read_log(tmp_path / "a.mcap"), tmp_path / "b.csv")
    write_log(read_log(tmp_path / "b.csv"), tmp_path / "c.mcap")
    assert_same_log(read_log(tmp_path / "c.mcap"), log)
    assert (tmp_path / "a.mcap").read_bytes() == (tmp_path / "c.mcap").read_bytes()


class _Dummy:
    """A made-up format: the bytes DUMMY then one float per line."""

    def sniff(self, head: bytes, path: Path) -> bool:
        return head.startswith(b"DUMMY\n")

    def read(self, path: Path) -> Log:
        values = np.array(path.read_text().split()[1:], dtype=float)
        return Log(t=np.arange(values.size) * 0.1, theta=values[:, None], effort=np.zeros((values.size, 1)),
                   source=str(path))


def test_registry_is_open(tmp_path, restore_registry):
    path = tmp_path / "x.dum"
    path.write_text("DUMMY\n1.5\n2.5\n")
    with pytest.raises(LogFormatError):
        read_log(path)
    register_reader("dummy", _Dummy(), extensions=("dum",))
    assert reader_names()[-1] == "dummy" and detect_format(path) == "dummy"
    assert np.array_equal(read_log(path).theta[:, 0], [1.5, 2.5])
    assert np.array_equal(read_log(path, fmt="dummy").theta[:, 0], [1.5, 2.5])
    with pytest.raises(TypeError, match="sniff"):
        register_reader("bad", object())


def _mcap_head(profile: str) -> bytes:
    body = struct.pack("<I", len(profile)) + profile.encode() + struct.pack("<I", 4) + b"test"
    return b"\x89MCAP0\r\n" + struct.pack("<BQ", 1, len(body)) + body


def test_ros_profiles_are_left_to_ros_readers():
    """So that a later ROS 2 reader registered after us gets ROS 2 .mcap bags by content."""
    assert McapJsonReader().sniff(_mcap_head(""), Path("x.mcap"))
    assert McapJsonReader().sniff(_mcap_head("cdpr"), Path("x.mcap"))
    assert not McapJsonReader().sniff(_mcap_head("ros2"), Path("x.mcap"))
    assert not McapJsonReader().sniff(b"MCAP", Path("x.mcap"))


def test_csv_sniff_reads_past_a_long_preamble(tmp_path):
    """An embedded robot description can push the header beyond the first 64 KiB."""
    log = make_log(3, 5, metadata={"robot_toml": "x" * 100_000})
    write_log(log, tmp_path / "long.csv")
    (tmp_path / "long.csv").rename(tmp_path / "long.txt")
    assert detect_format(tmp_path / "long.txt") == "csv"
    assert_same_log(read_log(tmp_path / "long.txt"), log)
    assert not CsvReader().sniff(b"\x00\x01t,theta_1", tmp_path / "long.txt")
    assert CsvReader().sniff(b"\xef\xbb\xbf# c\nt, theta_1\n", tmp_path / "long.txt")


@settings(FAST, max_examples=100)
@given(blob=st.binary(max_size=300), ext=st.sampled_from(["mcap", "csv", "bin"]))
def test_random_bytes_only_raise_input_errors(tmp_path, blob, ext):
    path = tmp_path / f"r.{ext}"
    path.write_bytes(blob)
    try:
        read_log(path)
    except InputError:
        pass


GOLDEN = Path(__file__).parent / "data" / "ingest"


def golden_log() -> Log:
    """The content of tests/data/ingest/golden_v1.{mcap,csv}, written by format version 1.

    Regenerate (only for a new format version, as golden_v2.*) with
    ``python -c "from test_ingest_registry import *; write_golden()"`` run in tests/.
    """
    from cdpr_cli.log import Truth

    t = np.array([0.0, 0.001, 0.002, 0.0035])
    theta = np.array([[0.1, -0.2, 0.3], [0.11, np.nan, 0.31], [0.12, -0.22, 0.32], [0.13, -0.23, -0.0]])
    effort = np.array([[1.5, 2.5, -3.5], [1.25, 2.25, -3.25], [1e-300, 2.0, -3.0], [1.0, 2.0, 3.0]])
    truth = Truth(p=np.arange(12.0).reshape(4, 3) / 10, v=-np.arange(12.0).reshape(4, 3) / 100,
                  theta=np.full((4, 3), 0.5), omega=np.full((4, 3), 0.25), tension=np.full((4, 3), 40.0))
    return Log(t=t, theta=theta, effort=effort, effort_kind="current", t0_ns=1_700_000_000_000_000_000,
               truth=truth, motor_names=("north", "east", "south"), robot_name="golden",
               metadata={"robot_toml": '[robot]\nname = "golden"\n', "seed": "7"})


def write_golden() -> None:
    for ext in ("mcap", "csv"):
        write_log(golden_log(), GOLDEN / f"golden_v1.{ext}")


@pytest.mark.parametrize("ext", ["mcap", "csv"])
def test_golden_files_of_format_version_1_still_read(ext):
    """Files written by an earlier cdpr keep reading the same (a reader change that breaks them fails here)."""
    assert_same_log(read_log(GOLDEN / f"golden_v1.{ext}"), golden_log())
