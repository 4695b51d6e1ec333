"""glibc's allocator kept from handing large freed blocks back to the system, for the CLI.

Every fit builds its problem on every sample anew: for a MERL file about 190 MB in float64,
in arrays of 9-26 MB.  glibc serves blocks that large with mmap and unmaps them when they are
freed, so each fit wrote into fresh pages (measured on a pass writing 180 MB: 45,700 page
faults, 120-330 ms, against 39-41 ms when it found its pages mapped).  With both thresholds
raised, freed blocks stay in the heap and the next fit of a batch reuses them (100 MERL files:
59.3 s, against 62.3 s with FITBRDF_MALLOC=0 in the same session; docs/benchmarks.md).  Only
the CLI calls this: a library should not change its host's allocator.  FITBRDF_MALLOC=0
leaves the allocator alone.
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
