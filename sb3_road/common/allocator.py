"""
Keep freed memory in the process, so that the CPU training step does not page-fault.

A CQL step on CPU allocates and frees tens of activations of a few MB each (2 critics x 4 layers x 7,936 rows x 256
for the paper's configuration). With glibc's default settings, ``free`` gives such memory back to the kernel: the top
of the heap is trimmed once more than the (dynamic) trim threshold is free, and chunks above the mmap threshold are
unmapped. The next step then faults every page in again. On the virtual machines this project was measured on, one
minor fault cost about 3-4 µs and one step faulted about 14,000 pages, a third of the step's time (see
``docs/speed.md``). :func:`keep_freed_memory` sets glibc's ``mallopt`` so that freed memory stays mapped and is
reused by the next step.

The setting is process-wide and cannot be undone by this module. It is applied once, by the first CQL or Cal-QL
model built on a CPU, unless the environment variable ``SB3_ROAD_MALLOC_TUNING`` is ``0``. It only changes when
memory is returned to the operating system: the peak memory of the process is unchanged, but the resident memory
does not shrink back after a peak. Outside glibc (macOS, Windows, musl) it does nothing.
"""

import ctypes
import ctypes.util
import os
import sys

# glibc's mallopt parameters (malloc.h)
M_TRIM_THRESHOLD = -1
M_TOP_PAD = -2
M_MMAP_THRESHOLD = -3

#: allocations up to this size come from the heap (and are reused); larger ones (datasets) are mapped on their own
MMAP_THRESHOLD = 32 * 1024 * 1024
#: free memory at the top of the heap is returned to the kernel only beyond this
TRIM_THRESHOLD = 1024 * 1024 * 1024
#: the heap grows by at least this much at a time (address space only; pages are touched when used)
TOP_PAD = 64 * 1024 * 1024

ENV_VARIABLE = "SB3_ROAD_MALLOC_TUNING"

_applied: bool | None = None


def _glibc() -> ctypes.CDLL | None:
    if not sys.platform.startswith("linux"):
        return None
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
    except OSError:
        return None
    return libc if hasattr(libc, "gnu_get_libc_version") else None  # only glibc has it


def keep_freed_memory() -> bool:
    """
    Tell glibc's allocator to keep freed memory for reuse instead of returning it to the kernel (see the module's
    docstring). Idempotent; the first call decides.

    :return: whether the setting is in effect (False outside glibc, when opted out, or if ``mallopt`` refused)
    """
    global _applied
    if _applied is not None:
        return _applied
    if os.environ.get(ENV_VARIABLE, "1").strip() == "0":
        _applied = False
        return False
    libc = _glibc()
    if libc is None:
        _applied = False
        return False
    mallopt = libc.mallopt
    mallopt.argtypes = (ctypes.c_int, ctypes.c_int)
    mallopt.restype = ctypes.c_int
    # the mmap threshold first: setting the trim threshold also freezes glibc's dynamic adjustment of both
    _applied = all(
        mallopt(parameter, value) == 1
        for parameter, value in ((M_MMAP_THRESHOLD, MMAP_THRESHOLD), (M_TRIM_THRESHOLD, TRIM_THRESHOLD), (M_TOP_PAD, TOP_PAD))
    )
    return _applied


__all__ = ["ENV_VARIABLE", "keep_freed_memory"]
