"""Sequential output files written with ``O_DIRECT`` (Linux), falling back to ordinary buffered writes.

An hour-long estimate writes 4.4 GB (estimate.csv and estimate.mcap). Through the page cache each
byte is copied by the kernel into freshly allocated cache pages; on the 2-vCPU VM these benchmarks
ran on that copy cost 10 s of CPU for 3.2 GB (306 MB/s, the pages cold on the host), against 0.06 s
and 1.7 GB/s with ``O_DIRECT`` (measured with 16 MB writes). ``DirectWriter`` stages the bytes in a
page-aligned buffer and writes whole aligned blocks; the last block is padded and the file cut back
to its length. Where ``O_DIRECT`` is missing or refused (another OS, tmpfs, some network file systems)
it is an ordinary file. Files written this way read back like any other.
"""

from __future__ import annotations

import mmap
import os
from pathlib import Path

ALIGN = 4096  # logical block sizes are 512 or 4096 bytes: 4096-aligned writes suit both
STAGE = 8 << 20  # bytes staged per direct write


class DirectWriter:
    """A write-only binary file object (``write``, ``tell``, ``flush``, ``close``) for one output file."""

    def __init__(self, path: str | Path, direct: bool = True) -> None:
        self.path = Path(path)
        self._pos = 0  # bytes written so far (what tell() says)
        self._n = 0  # bytes staged
        self._flushed = 0  # bytes gone to the file by direct writes
        self._direct = False
        self._fd = -1
        self._fh = None
        flag = getattr(os, "O_DIRECT", 0) if direct else 0
        if flag:
            try:
                self._fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | flag, 0o644)
            except OSError:
                self._fd = -1
        if self._fd < 0:
            self._fh = open(self.path, "wb")  # noqa: SIM115 - closed by close()
            return
        self._buf = mmap.mmap(-1, STAGE)  # anonymous mappings are page-aligned
        self._view = memoryview(self._buf)
        self._direct = True

    @property
    def direct(self) -> bool:
        """True while (or when) the file is written with O_DIRECT."""
        return self._direct

    def write(self, data) -> int:  # noqa: ANN001 - any bytes-like object
        mv = memoryview(data).cast("B")
        size = mv.nbytes
        if self._fh is not None:
            self._fh.write(mv)
            self._pos += size
            return size
        done = 0
        while done < size:
            k = min(STAGE - self._n, size - done)
            self._view[self._n: self._n + k] = mv[done: done + k]
            self._n += k
            done += k
            if self._n == STAGE:
                self._flush_direct(STAGE)
                if self._fh is not None:  # fell back to an ordinary file: the rest goes straight there
                    self._fh.write(mv[done:])
                    break
        self._pos += size
        return size

    def _flush_direct(self, length: int) -> None:
        try:
            written = os.write(self._fd, self._view[:length])
        except OSError:
            if self._flushed:  # a direct write already went through: a real I/O error
                raise
            # the file system refuses O_DIRECT writes: carry on as an ordinary file
            os.close(self._fd)
            self._fd = -1
            self._direct = False
            self._fh = open(self.path, "wb")  # noqa: SIM115 - closed by close()
            self._fh.write(self._view[: self._n])
            self._n = 0
            return
        if written != length:
            raise OSError(f"short write to {self.path} ({written} of {length} bytes)")
        self._flushed += length
        self._n = 0

    def tell(self) -> int:
        return self._pos

    def flush(self) -> None:
        if self._fh is not None:
            self._fh.flush()

    def close(self) -> None:
        if self._fh is not None:
            self._fh.close()
            self._fh = None
            self._release()
            return
        if self._fd < 0:
            return
        try:
            if self._n:
                tail = self._n
                padded = -(-tail // ALIGN) * ALIGN
                self._view[tail:padded] = bytes(padded - tail)
                self._flush_direct(padded)
                if self._fh is not None:  # fell back on this very write: it wrote the padding too
                    self._fh.truncate(self._pos)
                    self._fh.close()
                    self._fh = None
                    return
            os.ftruncate(self._fd, self._pos)
        finally:
            if self._fd >= 0:
                os.close(self._fd)
                self._fd = -1
            self._release()

    def _release(self) -> None:
        if getattr(self, "_buf", None) is not None:
            self._view.release()
            self._buf.close()
            self._buf = None

    def __enter__(self) -> DirectWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
