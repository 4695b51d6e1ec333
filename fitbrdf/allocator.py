"""glibc's allocator kept from handing large freed blocks back to the system, for the CLI.

Every fit builds its problem on every sample anew (a MERL file: about 180 MB in float64, in
blocks of 9-26 MB).  glibc serves blocks that large with mmap and unmaps them when they are
freed, so each fit wrote into fresh pages: 45,700 page faults for one problem, which made
building it take 70-200 ms where, in pages already mapped, it took 40 ms.  With both thresholds
raised, freed blocks stay in the heap and the next fit of a batch reuses them (100 MERL files:
65.2 -> 59.9 s, docs/benchmarks.md).  Only the CLI calls this: a library should not change its
host's allocator.  FITBRDF_MALLOC=0 leaves the allocator alone.
"""
from __future__ import annotations

import ctypes
import os

# mallopt parameters, from glibc's malloc.h.
M_TRIM_THRESHOLD = -1
M_MMAP_THRESHOLD = -3
KEPT_BYTES = 1 << 30


def keep_freed_memory(environ=os.environ, libc_name: str = "libc.so.6") -> bool:
    """Raise glibc's mmap and trim thresholds to KEPT_BYTES; whether it was done (False
    off glibc, or where FITBRDF_MALLOC=0)."""
    if environ.get("FITBRDF_MALLOC", "1") == "0":
        return False
    try:
        mallopt = ctypes.CDLL(libc_name).mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes, mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
    return bool(mallopt(M_MMAP_THRESHOLD, KEPT_BYTES)) and bool(mallopt(M_TRIM_THRESHOLD, KEPT_BYTES))
