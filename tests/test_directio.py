"""report/directio.py: O_DIRECT output files read back byte for byte, with or without the fallback."""

from __future__ import annotations

import errno
import os

import numpy as np
import pytest

from cdpr_cli.report import directio
from cdpr_cli.report.directio import STAGE, DirectWriter


def _write(path, data: bytes, **kw) -> DirectWriter:
    w = DirectWriter(path, **kw)
    i, k = 0, 1
    while i < len(data):  # uneven pieces, some across the staging buffer's end
        w.write(data[i: i + k])
        i += k
        k = k * 3 + 7
    assert w.tell() == len(data)
    w.close()
    return w


@pytest.mark.parametrize("size", [0, 1, 4095, 4096, 4097, STAGE - 1, STAGE, STAGE + 5, 2 * STAGE + 12345])
@pytest.mark.parametrize("direct", [True, False])
def test_bytes_read_back(tmp_path, size, direct):
    data = np.random.default_rng(size).integers(0, 256, size, dtype=np.uint8).tobytes()
    _write(tmp_path / "f.bin", data, direct=direct)
    assert (tmp_path / "f.bin").read_bytes() == data


@pytest.mark.parametrize("size", [100, STAGE + 100, 3 * STAGE])
def test_a_file_system_refusing_direct_writes_gets_an_ordinary_file(tmp_path, monkeypatch, size):
    real = os.write

    def refuse(fd, data):
        if os.get_blocking(fd) and len(data) % directio.ALIGN == 0 and fd > 2:
            raise OSError(errno.EINVAL, "Invalid argument")
        return real(fd, data)

    monkeypatch.setattr(directio.os, "write", refuse)
    data = np.random.default_rng(1).integers(0, 256, size, dtype=np.uint8).tobytes()
    w = _write(tmp_path / "f.bin", data)
    assert (tmp_path / "f.bin").read_bytes() == data
    assert not getattr(os, "O_DIRECT", 0) or not w.direct  # it fell back


def test_an_io_error_after_the_first_block_is_raised(tmp_path, monkeypatch):
    if not getattr(os, "O_DIRECT", 0) or not DirectWriter(tmp_path / "probe").direct:
        pytest.skip("no O_DIRECT here")
    real, calls = os.write, []

    def fail_second(fd, data):
        calls.append(len(data))
        if len(calls) == 2:
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(fd, data)

    monkeypatch.setattr(directio.os, "write", fail_second)
    w = DirectWriter(tmp_path / "f.bin")
    with pytest.raises(OSError, match="No space"):
        w.write(bytes(2 * STAGE + 1))
