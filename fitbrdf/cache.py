"""JAX's persistent compilation cache, for processes that fit once and exit (the CLI).

A fit compiles a handful of XLA programs per model structure, metric and sample-count
bucket.  Kept on disk, a second process fitting the same model skips compiling them; it still
traces and lowers them (about 1.7 s of Python for a Lambert+GGX fit of a MERL file).  Every program is kept,
however fast it compiled: a fit also runs ~80 small operations eagerly, each compiled on
first use for its shape (~30 ms each).  Measured on this project's 2-core CPU, the whole
`fitbrdf fit data_synthetic/diffuse.h5 --model lambert` process: 11.0 s with an empty cache,
6.0 s the next time (8.2 s when only programs over 0.2 s are kept); the cache held 81 files,
0.5 MB.

FITBRDF_CACHE_DIR names the folder (default $XDG_CACHE_HOME/fitbrdf/jax, or
~/.cache/fitbrdf/jax); set it to the empty string to switch the cache off.  Entries are keyed
by the program, the JAX version and its flags, so a stale entry is never used.  Nothing is
evicted (JAX's size limit needs the filelock package): delete the folder to reclaim it.
"""
from __future__ import annotations

import os

MIN_COMPILE_TIME_S = 0.0


def default_cache_dir() -> str:
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "fitbrdf", "jax")


def enable_compilation_cache(path: str | None = None) -> str | None:
    """Switch JAX's persistent compilation cache on in `path` (FITBRDF_CACHE_DIR, else the
    default); returns the folder, or None when it is switched off or cannot be created."""
    if path is None:
        path = os.environ.get("FITBRDF_CACHE_DIR", default_cache_dir())
    if not path:
        return None
    try:
        os.makedirs(path, exist_ok=True)
    except OSError:  # a read-only home: fitting works without the cache
        return None
    import jax

    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", MIN_COMPILE_TIME_S)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return path
