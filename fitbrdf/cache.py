"""JAX's persistent compilation cache, for processes that fit once and exit (the CLI).

A fit compiles a handful of XLA programs per model structure, metric and sample-count
bucket.  Kept on disk, a second process fitting the same model skips compiling them.  Every
program is kept, however fast it compiled: a fit also runs small operations eagerly, each
compiled on first use for its shape (~30 ms each).  Measured on this project's 2-core CPU, the whole
`fitbrdf fit data_synthetic/diffuse.h5 --model lambert` process: 11.0 s with an empty cache,
6.0 s the next time (8.2 s when only programs over 0.2 s are kept); the cache held 81 files,
0.5 MB.

FITBRDF_CACHE_DIR names the folder (default $XDG_CACHE_HOME/fitbrdf/jax, or
~/.cache/fitbrdf/jax); set it to the empty string to switch the cache off.  Entries are keyed
by the program, the JAX version and its flags, so a stale entry is never used.  Nothing is
evicted (JAX's size limit needs the filelock package): delete the folder to reclaim it.

Beside the compiled programs, the folder keeps the traced ones (`Program`, in programs/):
JAX's cache is keyed by the lowered program, so a cached process still traced and lowered
every program before it could find it compiled: 2.9 of the 7 s of a cached `fitbrdf fit` of
a MERL file (Lambert+GGX), which took 2.8-3.4 s with them kept.  A traced program is kept as
jax.export serialises it (StableHLO), keyed by everything it was traced from: a hash of
fitbrdf's sources and of the files of lobes and metrics registered from outside it, the
versions of the libraries it traces through, JAX's tracing flags, the backend, what the
function closes over (its `key`), its static arguments, and its arguments' tree structure,
shapes and dtypes.  A process that finds it calls the stored program instead (a few
milliseconds to load and embed it), and JAX's cache finds that compiled.  Its limit: a module
constant changed at run time (a test's monkeypatch) is not in the key; what a program reads
while tracing must be in its source, its key or its arguments.
"""
from __future__ import annotations

import functools
import hashlib
import os
import pickle
import threading

import numpy as np

MIN_COMPILE_TIME_S = 0.0


def default_cache_dir() -> str:
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "fitbrdf", "jax")


def enable_compilation_cache(path: str | None = None) -> str | None:
    """Switch JAX's persistent compilation cache on in `path` (FITBRDF_CACHE_DIR, else the
    default), and the keeping of traced programs (`Program`) in its programs/ folder; returns
    the folder, or None when it is switched off or cannot be created."""
    if path is None:
        path = os.environ.get("FITBRDF_CACHE_DIR", default_cache_dir())
    if not path or _made_folder(path) is None:  # off, or a read-only home: fitting works without it
        return None
    import jax

    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", MIN_COMPILE_TIME_S)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    global _program_dir
    _program_dir = _made_folder(os.path.join(path, "programs"))
    return path


def _made_folder(path: str) -> str | None:
    """path, made if missing; None where it cannot be."""
    try:
        os.makedirs(path, exist_ok=True)
    except OSError:
        return None
    return path


_program_dir: str | None = None  # where traced programs are kept; None: not kept
# The libraries whose code a fit's programs are traced through.
_TRACED_THROUGH = ("jax", "jaxlib", "equinox", "lineax", "optimistix", "numpy")
_TRACING_FLAGS = ("jax_enable_x64", "jax_default_matmul_precision", "jax_numpy_dtype_promotion",
                  "jax_numpy_rank_promotion")


@functools.lru_cache(maxsize=1)
def _fingerprint() -> bytes:
    """What every kept program depends on beyond its own key: fitbrdf's sources, the
    versions of the libraries it is traced through, and the backend."""
    import importlib.metadata

    import jax

    digest = hashlib.sha256()
    package = os.path.dirname(os.path.abspath(__file__))
    for folder, subfolders, files in sorted(os.walk(package)):
        subfolders.sort()
        for name in sorted(f for f in files if f.endswith(".py")):
            path = os.path.join(folder, name)
            digest.update(os.path.relpath(path, package).encode())
            with open(path, "rb") as handle:
                digest.update(handle.read())
    for library in _TRACED_THROUGH:
        try:
            version = importlib.metadata.version(library)
        except importlib.metadata.PackageNotFoundError:
            version = "absent"
        digest.update(f"{library}={version};".encode())
    digest.update(jax.default_backend().encode())
    return digest.digest()


def _extension_sources() -> tuple[str, ...] | None:
    """The source files of the lobes and metrics registered from outside fitbrdf, whose code
    the programs trace too; None where one has no source file (defined in a notebook): then
    nothing names its version, and its programs are not kept."""
    import sys

    from .fit.losses import METRICS
    from .models import LOBES

    package = os.path.dirname(os.path.abspath(__file__)) + os.sep
    traced = list(LOBES.values()) + [f for metric in METRICS.values() for f in (metric.prepare, metric.difference)]
    files = set()
    for obj in traced:
        path = getattr(sys.modules.get(getattr(obj, "__module__", None)), "__file__", None)
        if path is None:
            return None
        if not os.path.abspath(path).startswith(package):
            files.add(os.path.abspath(path))
    return tuple(sorted(files))


class _Stored:
    """One traced program: called on the arguments' leaves, its outputs' tree structure."""

    def __init__(self, call, out_tree):
        self.call, self.out_tree = call, out_tree


class Program:
    """jax.jit(fun, static_argnums) whose traced programs are kept in the cache folder
    (module notes) while the compilation cache is on; jax.jit itself otherwise, and inside
    another trace.  key: what fun closes over that changes what it traces (a layout, a
    metric's name): its repr is part of every program's key, so it must name values, not
    objects (no ' at 0x').  Static arguments are keyed by their repr alike."""

    def __init__(self, fun, key, static_argnums=()):
        import jax

        self._fun, self._static = fun, tuple(sorted(static_argnums))
        self._jitted = jax.jit(fun, static_argnums=self._static)
        self._name = f"{fun.__module__}.{getattr(fun, '__qualname__', repr(fun))}"
        self._key = f"{self._name}|{key!r}"
        self._stored: dict = {}
        self._ahead: set = set()  # the signatures compile_ahead was given
        self._lock = threading.Lock()
        functools.update_wrapper(self, fun)

    def __call__(self, *args):
        call, call_args, out_tree = self._target(args)
        if out_tree is None:
            return call(*call_args)
        import jax

        return jax.tree.unflatten(out_tree, call(*call_args))

    def compile_ahead(self, *args) -> None:
        """Compile the program for these arguments without running it, so that a later call
        with arguments of the same shapes, dtypes and devices finds it compiled (a call
        meanwhile waits for this compile rather than starting its own).  A fit's later stages
        compile theirs on another thread while its first stage runs (fitbrdf.fit.solve)."""
        import jax

        leaves, in_tree = jax.tree.flatten([a for i, a in enumerate(args) if i not in self._static])
        signature = (tuple(args[i] for i in self._static), in_tree,
                     tuple((leaf.shape, leaf.dtype, getattr(leaf, "sharding", None)) for leaf in leaves))
        with self._lock:
            if signature in self._ahead:
                return
            self._ahead.add(signature)
        call, call_args, _ = self._target(args)
        call.lower(*call_args).compile()

    def _target(self, args):
        """(the jitted function to call, its arguments, the outputs' tree structure or None
        where it returns them as they are)."""
        if _program_dir is None:
            return self._jitted, args, None
        import jax

        static = tuple(args[i] for i in self._static)
        dynamic = [a for i, a in enumerate(args) if i not in self._static]
        leaves, in_tree = jax.tree.flatten(dynamic)
        if not all(isinstance(leaf, jax.Array | np.ndarray) for leaf in leaves) or any(
                isinstance(leaf, jax.core.Tracer) for leaf in leaves):
            return self._jitted, args, None
        avals = tuple((leaf.shape, leaf.dtype, bool(getattr(leaf, "weak_type", False))) for leaf in leaves)
        flags = tuple(getattr(jax.config, flag) for flag in _TRACING_FLAGS)
        memory_key = (static, in_tree, avals, flags)
        stored = self._stored.get(memory_key)
        if stored is None:
            with self._lock:
                stored = self._stored.get(memory_key)
                if stored is None:
                    stored = self._stored[memory_key] = self._load_or_trace(static, dynamic, leaves, in_tree, avals,
                                                                           flags)
        if stored is False:  # this program cannot be kept
            return self._jitted, args, None
        return stored.call, leaves, stored.out_tree

    def cache_size(self) -> int:
        """How many programs this holds: kept ones, and those of jax.jit (store off or inside a trace)."""
        return sum(stored is not False for stored in self._stored.values()) + self._jitted._cache_size()

    def _load_or_trace(self, static, dynamic, leaves, in_tree, avals, flags):
        import jax
        from jax import export

        key_text = f"{self._key}|{static!r}|{avals!r}|{flags!r}"
        extensions = _extension_sources()
        if " at 0x" in key_text or extensions is None:
            return False
        digest = hashlib.sha256(_fingerprint())
        digest.update(key_text.encode())
        for path in extensions:
            with open(path, "rb") as handle:
                digest.update(path.encode() + handle.read())
        try:
            digest.update(pickle.dumps(in_tree))
        except (pickle.PicklingError, TypeError, AttributeError):
            return False
        path = os.path.join(_program_dir, f"{self._name}-{digest.hexdigest()}.pickle")
        try:
            with open(path, "rb") as handle:
                serialised, skeleton = pickle.load(handle)
            exported = export.deserialize(serialised)
            return _Stored(jax.jit(exported.call), jax.tree.structure(skeleton))
        except Exception:  # noqa: BLE001 - not kept yet, or a truncated or foreign file: traced and kept anew
            pass
        out_tree = []

        def on_leaves(*leaves):
            merged = iter(jax.tree.unflatten(in_tree, leaves))
            full = [static[self._static.index(i)] if i in self._static else next(merged)
                    for i in range(len(static) + len(dynamic))]
            outputs, tree = jax.tree.flatten(self._fun(*full))
            out_tree.append(tree)
            return outputs

        try:
            exported = export.export(jax.jit(on_leaves))(*leaves)
            skeleton = jax.tree.unflatten(out_tree[0], [0] * out_tree[0].num_leaves)
            blob = pickle.dumps((exported.serialize(), skeleton))
        except (pickle.PicklingError, TypeError, AttributeError, ValueError, ImportError):
            return False
        _write_atomically(path, blob)
        return _Stored(jax.jit(exported.call), out_tree[0])


def program(key, static_argnums=()):
    """Decorator: `Program(fun, key, static_argnums)`."""
    return lambda fun: Program(fun, key, static_argnums)


def _write_atomically(path: str, blob: bytes) -> None:
    """Through fitbrdf.io's write-then-rename: a reader (another process may be writing the
    same program) sees the whole file or none; on a full or read-only disk it is not kept."""
    from .errors import FitbrdfError
    from .io.atomic import atomic_output

    try:
        with atomic_output(path) as temporary, open(temporary, "wb") as handle:
            handle.write(blob)
    except (OSError, FitbrdfError):
        pass
