"""The per-step clock of the compiled filter: a monotonic clock read from nopython code.

``clock_gettime`` (POSIX) or ``QueryPerformanceCounter`` (Windows), the clock behind
:func:`time.perf_counter`, called directly from compiled code through an LLVM declaration of the C
function, which numba can cache (a ctypes function pointer would be a dynamic global and disable the
cache). numba has no clock of its own; its ``objmode`` escape to ``time.perf_counter`` is the library
alternative; benchmarks/bench_linalg.py measures both and benchmarks/RESULTS.md records why this one stays.
"""

from __future__ import annotations

import ctypes
import sys

import llvmlite.binding as llb
from llvmlite import ir
from numba import njit, types
from numba.core import cgutils
from numba.extending import intrinsic

_WINDOWS = sys.platform == "win32"

if _WINDOWS:  # pragma: no cover - exercised on Windows only
    _k32 = ctypes.WinDLL("kernel32")
    llb.add_symbol("QueryPerformanceCounter", ctypes.cast(_k32.QueryPerformanceCounter, ctypes.c_void_p).value)
    _freq = ctypes.c_int64()
    _k32.QueryPerformanceFrequency(ctypes.byref(_freq))
    TICK_S = 1.0 / _freq.value
    CLOCK_ID = 0  # unused by QueryPerformanceCounter
    CLOCK_NAME = "QueryPerformanceCounter"
else:
    import time as _time

    _libc = ctypes.CDLL(None)
    llb.add_symbol("clock_gettime", ctypes.cast(_libc.clock_gettime, ctypes.c_void_p).value)
    CLOCK_ID = int(_time.CLOCK_MONOTONIC)
    TICK_S = 1e-9
    CLOCK_NAME = "clock_gettime(CLOCK_MONOTONIC)"


@intrinsic
def _ticks(typingctx, clock_id):
    """Monotonic clock in ticks (ns on POSIX) from nopython code; ``clock_id`` is ignored on Windows."""
    sig = types.int64(types.int64)

    def codegen(context, builder, signature, args):
        i64, i32 = ir.IntType(64), ir.IntType(32)
        if _WINDOWS:  # pragma: no cover
            fnty = ir.FunctionType(i32, [i64.as_pointer()])
            fn = cgutils.get_or_insert_function(builder.module, fnty, "QueryPerformanceCounter")
            cnt = cgutils.alloca_once(builder, i64)
            builder.call(fn, [cnt])
            return builder.load(cnt)
        ts_t = ir.LiteralStructType([i64, i64])  # struct timespec {time_t tv_sec; long tv_nsec} (LP64)
        fnty = ir.FunctionType(i32, [i32, ts_t.as_pointer()])
        fn = cgutils.get_or_insert_function(builder.module, fnty, "clock_gettime")
        ts = cgutils.alloca_once(builder, ts_t)
        builder.call(fn, [builder.trunc(args[0], i32), ts])
        sec = builder.load(cgutils.gep_inbounds(builder, ts, 0, 0))
        nsec = builder.load(cgutils.gep_inbounds(builder, ts, 0, 1))
        return builder.add(builder.mul(sec, ir.Constant(i64, 1_000_000_000)), nsec)

    return sig, codegen


@njit(cache=True, nogil=True)
def clock_overhead(clock_id, reps):
    """Mean cost of one clock read (ticks), for the benchmark's report."""
    t0 = _ticks(clock_id)
    acc = 0
    for _ in range(reps):
        acc += _ticks(clock_id) & 1
    return (_ticks(clock_id) - t0) / reps, acc
