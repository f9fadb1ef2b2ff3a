"""Allocator settings for the command-line process (glibc only; a no-op elsewhere).

An hour-long log moves gigabytes through short-lived buffers: decompressed MCAP chunks, the
filter's outputs part by part, CSV blocks. With glibc's defaults every large ``free`` hands the
pages back to the kernel (heap trimming above 128 KiB, ``mmap`` for blocks above the dynamic
threshold) and the next allocation faults them in again, zeroed. On the VMs these benchmarks ran on
that page-fault traffic is a large part of reading: `benchmarks/bench_ingest.py` measured 1.54 M
samples/s with the defaults and 2.48 M samples/s with the settings below (1 M samples with truth,
batched MCAP; 8.2 vs 9.7 M without truth). Keeping freed memory in the process costs nothing a CLI
run cares about: the memory is reused by the next buffer, and returned when the process ends.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import sys

_M_TRIM_THRESHOLD, _M_TOP_PAD = -1, -2


def tune_allocator() -> bool:
    """Keep freed heap memory for reuse (trim threshold 1 GiB, top pad 256 MiB). True when applied."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):  # musl and others have no mallopt: keep their defaults
        return False
    mallopt.argtypes, mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
    return bool(mallopt(_M_TRIM_THRESHOLD, 1 << 30)) and bool(mallopt(_M_TOP_PAD, 256 << 20))
