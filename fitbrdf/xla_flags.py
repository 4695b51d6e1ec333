"""XLA flags for fitting on the CPU, added to XLA_FLAGS when fitbrdf is imported (JAX reads
them when it starts its CPU backend, so a process that computed with JAX before importing
fitbrdf keeps its own).

--xla_cpu_experimental_ynn_fusion_type=-reduce: jaxlib 0.10 hands reductions, with the
elementwise work that feeds them, to YNNPACK, which ran the passes of a fit over a MERL file
at about half the speed of XLA's own fused loops (measured on the 2-core CPU of
docs/benchmarks.md: every metric's error 115 -> 51 ms, a gradient pass 81 -> 37 ms, the warm
fit of measured paint 0.71 -> 0.52 s).

--xla_cpu_use_fusion_emitters=false: XLA's loops emitted as before its fusion emitters, which
compile slower for no faster code here: a cold `fitbrdf fit` of measured paint (no
compilation cache) 13.31 and 14.21 s against 16.54 and 18.06 s, 20.6-21.3 s of CPU against
25.6-29.1 s; warm, the programs of a fit of paint took 0.669 and 0.688 s against 0.710 and
0.864 s, fits of three files within 6% either way, losses equal to 1e-15.

An unknown flag aborts XLA, so they are added only for the jaxlib versions they were measured
with; FITBRDF_XLA_FLAGS=0 leaves XLA_FLAGS alone.
"""
from __future__ import annotations

import os

CPU_FLAGS = {"xla_cpu_experimental_ynn_fusion_type": "-reduce", "xla_cpu_use_fusion_emitters": "false"}
TESTED_JAXLIB = ((0, 10), (0, 11))  # [from, to)


def _jaxlib_version() -> tuple[int, ...] | None:
    try:  # jaxlib.version alone: importing it starts no backend
        from jaxlib.version import __version__ as text
    except ImportError:
        return None
    parts = []
    for piece in text.split(".")[:2]:
        if not piece.isdigit():
            return None
        parts.append(int(piece))
    return tuple(parts)


def add_cpu_flags(environ=os.environ) -> list[str]:
    """Add CPU_FLAGS that XLA_FLAGS does not already set; returns the flags added."""
    if environ.get("FITBRDF_XLA_FLAGS", "1") == "0":
        return []
    version = _jaxlib_version()
    if version is None or not TESTED_JAXLIB[0] <= version < TESTED_JAXLIB[1]:
        return []
    current = environ.get("XLA_FLAGS", "")
    added = [f"--{name}={value}" for name, value in CPU_FLAGS.items() if f"--{name}" not in current]
    if added:
        environ["XLA_FLAGS"] = " ".join([current] + added).strip()
    return added
