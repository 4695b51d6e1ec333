"""Fitting a model to samples: optimistix solvers on unconstrained parameters, in stages.

1. scout: starts read from the data (fitbrdf.fit.init) are ranked by loss on a stratified
   subsample of SCOUT_SIZE samples, and the best few are solved one after another;
   the best result goes on.  This is what makes a generic start find the right basin.
2. subset (presets fast and default): the solve on a larger stratified subsample.
3. polish: the solve on every sample.  The result names the stages and their sample counts.

Shapes are kept few so that compiles are reused: samples are padded (with zero weight) up to
a bucketed count, and the compiled functions are cached per (model structure, metric, solver
settings); JAX then caches one executable per bucket.
"""
from __future__ import annotations

import concurrent.futures
import functools
import threading
import time
import weakref
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..cache import Program, program
from ..errors import DataError, FitbrdfError, UnknownNameError
from ..geometry import LocalGeometry, local_geometry
from ..io.samples import Samples, is_frozen
from ..models import LobeSum, make_model
from . import constraints, init, lm, lobes, uncertainty
from .losses import METRICS, get_metric
from .result import FitResult
from .transforms import Layout

PRESETS = {
    # (size of the subset stage (None: none), number of starts solved in the scout stage, the
    # polish's rtol on r.r after a subset stage: see POLISH_ATOL)
    "fast": (1 << 14, 2, 1e-6),
    "default": (1 << 16, 3, 1e-7),
    "exact": (None, 4, None),
}
SCOUT_SIZE = 1 << 12
SOLVERS = ("lm", "gauss-newton", "dogleg", "bfgs")
SOLVER_ALIASES = {"levenberg-marquardt": "lm", "levenberg_marquardt": "lm", "gn": "gauss-newton",
                  "gauss_newton": "gauss-newton", "trust-region": "dogleg"}
_STATUS_NAMES = ("successful", "nonlinear_max_steps_reached", "nonlinear_divergence", "nonfinite",
                 "singular", "breakdown", "stagnation", "max_steps_reached")
# A scout stage that is not the last only chooses the basin and the start of the next stage.
EARLY_RTOL, EARLY_ATOL, EARLY_MAX_STEPS = 1e-6, 1e-8, 100
# After a subset stage has converged, the polish on every sample starts within sampling error
# of its optimum.  Its steps (_SubsetCurvature.step) take the full set's gradient, and from
# the subset the rest of its loss along the step (its curvature included).  Gauss-Newton's
# J^T J leaves out the residuals' own curvature, which measured data, that no model fits
# exactly, do not: on paint each Gauss-Newton step shrank what was left to gain thirtyfold
# (r.r 2.5e-5 above the optimum, 6.3e-7 after one step, 2.1e-8 after two); this step left
# 1e-10.  A step predicted to gain at most NEWTON_FINAL_RTOL of r.r is checked by the pass that
# computes every metric's error, which the fit needs anyway, and is the last if that pass finds
# the decrease predicted (_newton_steps).
# The polish's tolerances bound the user's rtol and atol from below; its rtol is the preset's
# (PRESETS).  Over 16 real materials at full MERL resolution, on the 13 without energy stage,
# the default preset's (1e-7 of r.r) ended within 3.0e-8 of the exact preset's loss in one or
# two steps, the fast preset's (1e-6) within 4.4e-7, where two to five Gauss-Newton steps had
# ended up to 8.8e-8 and 7.5e-7 above it.  With 1e-9 the default preset ended within 4e-10
# but took two or three steps on most, and a batch of 100 MERL files 77 s against 66 s.
POLISH_ATOL, POLISH_MAX_STEPS = 1e-8, 5
NEWTON_FINAL_RTOL = 1e-3
# What a polish step leaves to gain was up to six times its estimate (_newton_steps).
GAP_ESTIMATE_MARGIN = 10.0
# A polish step's iterations (_SubsetCurvature.step) stop once the next would change its
# predicted decrease by less than CORRECTED_RTOL of it, or after CORRECTED_MAX_PASSES passes
# over the subset (measured: 3-8 a step on real materials, 10-16 where the full set's optimum
# lies along a flat valley far from the subset's).
CORRECTED_MAX_PASSES, CORRECTED_RTOL = 16, 1e-6
# SR1's update of the correction's curvature is skipped where the step and what the update
# would add are this close to orthogonal (it would divide by rounding).
SR1_SKIP = 1e-8
# The energy stage re-solves on the scout's samples with the model projected onto the bound
# (fitbrdf.fit.constraints.feasible), from the fit's optimum, and projects the result.  On the
# 30 files of benchmarks/batch_merl.py whose fits break the bound (10 measured, 20 synthetic),
# it took 393 steps in all (3-46 a file) where the penalty it replaced took 1,301 (10-128), 5.0
# s against 17.3 s, and every loss was lower (by 8e-7 to 12.6%): the penalty left the albedo
# 5e-4 below the bound and stopped short of the constrained optimum.  Where the data break
# energy conservation badly (Cook-Torrance's albedo 2.4 at grazing) the constrained optimum
# is far away; 128 steps cap the solve.
ENERGY_MAX_STEPS = 128
# A channel projected onto the bound is checked for a lower loss INWARD_STEP of its scale
# inside (_lower_inside), and the solve starts again from there for those that have one, up
# to ENERGY_RESTARTS times: on synthetic-039 of the batch the first solve left the red channel
# on the bound, 1.3% above the penalty's loss, where its optimum is at albedo 0.973; restarted
# once, 0.24% below it.
ENERGY_RESTARTS, INWARD_STEP = 2, 1e-3
# The polish is skipped where the subset's optimum has an albedo over 1 + BOUND_SKIPS_POLISH:
# the energy stage solves again on the scout's samples from the fit's optimum, and the
# subset's differs from the polished one by the subset's sampling error only.  On the 10 real
# files of benchmarks/batch_merl.py that run the stage, the polish lowered the largest albedo
# by 0.02-0.38%, so within 1% of the bound the polish runs: its optimum may be inside
# (spectralon: 1.0040 at the subset's optimum, 1.0007 polished).  Skipped on the other 9,
# their final losses moved by -1.9e-6 to +1.2e-5 (the energy solve's start changed), and the
# warm fits of the batch's 30 energy-stage files took 16.9 s against 25.4 s.
BOUND_SKIPS_POLISH = 1e-2
# The energy stage's result is then refined on the subset's samples (or, without a subset
# stage, on every sample): Newton's iterations on the loss of the projected model, from the
# curvature the scout's solve ended with, updated by BFGS (`_quasi_newton`, `_projected_pass`),
# at most ENERGY_REFINE_ITERATIONS, to the polish's tolerance on a subset.  The scout's 4,096
# samples left the constrained optimum of every sample up to 1.4e-3 of the loss away: on the
# 30 files of benchmarks/batch_merl.py that run the stage, the refinement lowered the loss
# on every sample of 22 by 3.5e-6 to 1.4e-3 (cm_toxic_green), in 1-4 iterations of 10-16 ms,
# and left 8 as they were.  Those 8 break the bound most (a projection by up to 1.55): there
# the projection's own curvature, which neither the scout's Gauss-Newton curvature nor the
# subset's holds, is 1e4 times theirs along the step, and every step is refused.  A refused
# step is tried again up to ENERGY_REFINE_RETRIES times with the curvature measured along it
# (synthetic-039: 3 iterations, 5e-5 lower).  Two retries left 6 of those 8 files 4e-7 to
# 9.1e-5 higher than eight do (the other 24 bit for bit equal; the 30 warm fits 11.3 against
# 10.1 s), and 2ggx+lambert on spectralon's 45 x 45 x 90 grid 1.2e-3 above ggx+lambert, a model
# it contains, where with eight it ends below it.  The steps keep to the directions that move the
# projected model (`_projected_step`): the projection's Jacobian has rank P minus the channels
# it acts on, singular values below PROJECTED_RANK_RTOL of the largest counting as zero (they
# are 1e-16).
ENERGY_REFINE_ITERATIONS, ENERGY_REFINE_RETRIES, PROJECTED_RANK_RTOL = 16, 8, 1e-8
# The projected albedo is 1 to rounding; the result's scale parameters are divided by
# 1 + ROUNDING_MARGIN where it came out over 1.
ROUNDING_MARGIN = 1e-9
# The subset stage starts at the scout's optimum.  Each Levenberg-Marquardt step there costs a
# forward-mode Jacobian of the subset (23 ms of 65,536 samples), a Newton iteration a
# reverse-mode gradient (4 ms).  The iterations start from the curvature the scout's solve
# ended with (Gauss-Newton's, with the maps' own: it costs nothing more) and correct it by
# BFGS's update after each: measured from the scout's optimum to the subset's (to rtol
# 1e-10), paint took 3 iterations (22 ms) against 5 LM steps (95 ms), bluebook 5 against 9,
# amber citrine 9 against 10, bindercover 6 against 8.  Without the updates Gauss-Newton's
# curvature took 4, 8, and 18 on bindercover, and on amber citrine handed over to LM (the
# residuals' own curvature, which it leaves out, was up to a third of the Hessian); the scout's exact Hessian took fewer, but its program
# compiled for 1.6 s.  Where the iterations do not lower the loss or do not converge,
# Levenberg-Marquardt takes over from the lowest loss reached.
SUBSET_NEWTON_MAX_ITERATIONS = 16
# The polish's problem on every sample is split into chunks of the subset's padded size
# (`_problem`) where that is at least CHUNK_MIN samples, so that its passes are the subset's
# programs (fewer, larger chunks: each is a call), and where every sample fills at least
# CHUNKS_MIN chunks, so that padding to whole chunks wastes no more than bucketing does.
CHUNK_MIN, CHUNKS_MIN = 1 << 15, 16


def _bucket(n: int) -> int:
    """Round n up to one of 16 sizes per octave, so that similar sample counts share compiles."""
    if n <= 1024:
        return 1024
    step = 1 << (n.bit_length() - 5)
    return -(-n // step) * step


def _status_name(result) -> str:
    if isinstance(result, jax.Array):
        return lm.STATUS_NAMES[int(result)]
    import optimistix as optx

    # By message, which reads the result's index without the eager comparisons (30 ms each) of ==.
    by_message = {optx.RESULTS[getattr(optx.RESULTS, name)]: name
                  for name in reversed(_STATUS_NAMES) if hasattr(optx.RESULTS, name)}
    return by_message.get(optx.RESULTS[result], "failed")


def get_solver(name: str) -> str:
    key = name.strip().lower()
    key = SOLVER_ALIASES.get(key, key)
    if key not in SOLVERS:
        valid = ", ".join(list(SOLVERS) + [f"{a} (= {s})" for a, s in SOLVER_ALIASES.items()])
        raise UnknownNameError(f"unknown solver {name!r}; valid solvers: {valid}")
    return key


class _Problem(eqx.Module):
    """Device arrays of one fit stage, padded to a bucketed size."""

    geometry: LocalGeometry
    value: jnp.ndarray  # (N, C) the data
    prepared: dict  # the minimised metric's name -> its prepared data (the others are prepared when used)
    scale: jnp.ndarray  # residual scale per sample, 0 on padding


class _Selection:
    """The samples a fit uses, as indices into the (weighted) samples, uncopied: selecting a
    MERL file's valid bins copied 90 MB that only the problem on every sample reads, once."""

    def __init__(self, samples: Samples, index: np.ndarray):
        self.samples, self.index = samples, index
        self.n, self.n_channels = index.size, samples.n_channels
        self.weight = samples.weight[index]

    def materialise(self) -> Samples:
        return self.samples.select(self.index)

    def stratified(self, size: int, seed: int) -> Samples:
        if size >= self.n:
            return self.materialise()
        picks, block_weight = _strata(self.weight, size, seed)
        return self.samples.select(self.index[picks]).with_weight(block_weight)


def _aligned_empty(shape, dtype) -> np.ndarray:
    """An uninitialised array in a new 64-byte-aligned buffer, which JAX on the CPU takes
    without a copy (0.1 ms, against 26 ms for a MERL file's 35 MB in numpy's 16-byte alignment)."""
    dtype = np.dtype(dtype)
    count = int(np.prod(shape, dtype=int))
    raw = np.empty(count * dtype.itemsize + 64, np.uint8)
    offset = -raw.ctypes.data % 64
    return raw[offset:offset + count * dtype.itemsize].view(dtype).reshape(shape)


def _aligned_rows(a: np.ndarray, rows: np.ndarray, dtype) -> np.ndarray:
    """a[rows] as dtype, 64-byte aligned (`_aligned_empty`)."""
    out = _aligned_empty((rows.size,) + a.shape[1:], dtype)
    if a.dtype == out.dtype:
        np.take(a, rows, axis=0, out=out)
    else:
        out[...] = a[rows]
    return out


_GATHERS = concurrent.futures.ThreadPoolExecutor(2, thread_name_prefix="fitbrdf-gather")
# Builds of problems beside a fit's earlier stages (fit): one per fit, two fits at once in a batch.
_BUILDS = concurrent.futures.ThreadPoolExecutor(2, thread_name_prefix="fitbrdf-build")
# Compiles ahead of a fit's later stages (_compile_ahead); one thread: two fits at once in a
# batch compile the same programs, which the second finds compiled.
_AHEAD = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="fitbrdf-compile")
_COMPILED_AHEAD: set = set()  # the kinds of fit (fit) whose programs were compiled ahead


class _Kept(NamedTuple):
    """What `_KeptGeometry` holds: the rows of a problem and their geometry (a tuple of the
    chunks' where the problem is split, `_problem`), and what they were built from."""

    wi: weakref.ref
    wo: weakref.ref
    dtype: object
    chunk: int | None
    placement: object
    rows: np.ndarray  # sorted
    geometry: object


class _KeptGeometry:
    """The geometry of the last problem built on read-only directions, for the next one.

    Every MERL file's samples share one read-only grid (fitbrdf.io.merl), and the valid bins
    of most files are the same: those above the horizon.  Gathering wi and wo and computing
    the geometry of a MERL file's 1.1 million pairs took most of the 65-120 ms of building its
    problem, for every file of a batch and every fit of a notebook.  A problem on rows that
    the kept ones include, but for at most 1/16 of them (a file with a few bins marked
    missing), reuses the geometry and gives the other rows zero weight and value.

    Each thread that fits keeps its own (`of_this_thread`): with one kept for the process, a
    batch's two workers computed on the same JAX arrays at once, and jaxlib 0.10.2 freed
    objects still in use.  The batch of tests/test_batch.py's files, repeated in one process
    (benchmarks/checks/test_batch_threads.py), crashed within 30 batches in each of six runs
    (a segmentation fault, or an argument that had turned into another object); with one
    worker, or copies of the shared geometry for each fit, not in 60-120; with a geometry per
    thread, not in 300.
    """

    MAX_UNUSED = 1.0 / 16.0
    _threads = threading.local()

    def __init__(self):
        self.entry: _Kept | None = None

    @classmethod
    def of_this_thread(cls) -> _KeptGeometry:
        kept = getattr(cls._threads, "kept", None)
        if kept is None:
            kept = cls._threads.kept = cls()
        return kept

    def find(self, samples: Samples, rows: np.ndarray, dtype, chunk, placement):
        """(rows kept, geometry, positions of `rows` in the rows kept or None where they are
        all of them), or None."""
        kept = self.entry
        if (kept is None or kept.wi() is not samples.wi or kept.wo() is not samples.wo
                or (kept.dtype, kept.chunk, kept.placement) != (dtype, chunk, placement)):
            return None
        kept_rows, geometry = kept.rows, kept.geometry
        if rows.size == kept_rows.size:
            return (kept_rows, geometry, None) if np.array_equal(rows, kept_rows) else None
        if not kept_rows.size * (1.0 - self.MAX_UNUSED) <= rows.size < kept_rows.size:
            return None
        where = np.minimum(np.searchsorted(kept_rows, rows), kept_rows.size - 1)
        return (kept_rows, geometry, where) if np.array_equal(kept_rows[where], rows) else None

    def keep(self, samples: Samples, rows: np.ndarray, dtype, chunk, placement, geometry) -> None:
        if is_frozen(samples.wi) and is_frozen(samples.wo) and np.all(rows[1:] > rows[:-1]):
            self.entry = _Kept(weakref.ref(samples.wi), weakref.ref(samples.wo), dtype, chunk, placement, rows,
                               geometry)


def _problem(stage: Samples | _Selection, dtype, metric_name: str, placement: jax.sharding.Sharding,
             chunk: int | None = None, kept_geometry: _KeptGeometry | None = None):
    """The stage's _Problem, or with `chunk`, a tuple of _Problems of `chunk` samples each
    (`_over_chunks`), whose passes are the programs compiled for a subset of that size: split
    so, a MERL file's problem on every sample compiled no programs of its own, where its
    gradient pass and its geometry took 3 s of compiles (2-core CPU).  placement: the
    sharding the arrays are committed to (one device's); kept_geometry: the fitting thread's
    (`_KeptGeometry`), for a problem on a _Selection of the samples."""
    samples, rows = (stage.samples, stage.index) if isinstance(stage, _Selection) else (stage, np.arange(stage.n))
    # The residual scale's sum of the weights is taken over every sample, not per chunk.
    total_weight = np.asarray(np.sum(samples.weight[rows]), dtype)
    keeps = kept_geometry is not None and isinstance(stage, _Selection)
    kept = kept_geometry.find(samples, rows, dtype, chunk, placement) if keeps else None
    if kept is not None:
        kept_rows, geometry, where = kept
        padded = _padded(kept_rows, chunk)
        if where is None:
            weight, value = _GATHERS.map(lambda a: _aligned_rows(a, padded, dtype), (samples.weight, samples.value))
            weight[kept_rows.size:] = 0.0
        else:
            weight, value = (_aligned_empty(shape, dtype) for shape in ((padded.size,), (padded.size, samples.n_channels)))
            weight[...], value[...] = 0.0, 0.0
            weight[where], value[where] = samples.weight[rows], samples.value[rows]
        problems = []
        for piece, piece_geometry in zip(_pieces(padded.size, chunk), geometry if chunk else (geometry,)):
            piece_value = jax.device_put(value[piece], placement)
            prepared, scale = _data_terms(piece_value, jax.device_put(weight[piece], placement), total_weight,
                                          piece_geometry.cos_i, metric_name)
            problems.append(_Problem(piece_geometry, piece_value, prepared, scale))
        return tuple(problems) if chunk else problems[0]
    n = rows.size
    padded = _padded(rows, chunk)
    # Two threads: numpy's gathers release the GIL, and a MERL file's took 35 ms on one core, 22 on two.
    weight, wi, wo, value = _GATHERS.map(lambda a: _aligned_rows(a, padded, dtype),
                                         (samples.weight, samples.wi, samples.wo, samples.value))
    weight[n:] = 0.0
    problems = []
    for piece in _pieces(padded.size, chunk):
        piece_wi, piece_wo, piece_value = (jax.device_put(a[piece], placement) for a in (wi, wo, value))
        geometry, prepared, scale = _derived(piece_wi, piece_wo, piece_value, jax.device_put(weight[piece], placement),
                                             total_weight, metric_name)
        # The inputs join the problem as they are: returned from the compiled pass, XLA copied them.
        problems.append(_Problem(geometry._replace(wi=piece_wi, wo=piece_wo), piece_value, prepared, scale))
    if keeps:
        kept_geometry.keep(samples, rows, dtype, chunk, placement,
                           tuple(p.geometry for p in problems) if chunk else problems[0].geometry)
    return tuple(problems) if chunk else problems[0]


def _padded(rows: np.ndarray, chunk: int | None) -> np.ndarray:
    """rows padded (with its first) to a bucketed count (`_bucket`), or to whole chunks."""
    size = _bucket(rows.size) if chunk is None else -(-rows.size // chunk) * chunk
    return np.concatenate([rows, np.full(size - rows.size, rows[0])])


def _pieces(n: int, chunk: int | None) -> list[slice]:
    return [slice(None)] if chunk is None else [slice(start, start + chunk) for start in range(0, n, chunk)]


def _over_chunks(program, first, problem):
    """program(first, problem) (a dict of arrays), or where the problem is split into chunks,
    its values summed over them (numpy arrays, added in the chunks' order)."""
    if not isinstance(problem, tuple):
        return program(first, problem)
    parts = [program(first, piece) for piece in problem]
    return {key: functools.reduce(np.add, (np.asarray(part[key]) for part in parts)) for key in parts[0]}


def _full_pass_at(full_pass, u, problem):
    """The minimised metric's error and its gradient at u (`_compiled_full_pass`), over
    every chunk of a split problem."""
    sums = _over_chunks(full_pass, u, problem)
    return {**sums, "loss": np.sqrt(sums["sum_sq"])}


def _errors_at(model: LobeSum, problem) -> dict:
    """Every metric's error (`_error_sums`), over every chunk of a split problem."""
    return {name: np.sqrt(sum_sq) for name, sum_sq in _over_chunks(_error_sums, model, problem).items()}


def _compile_ahead(layout: Layout, metric_name: str, start: LobeSum, later: dict, full_pass: Program,
                   report: Program) -> None:
    """Compile the programs of a fit's subset and polish stages and of its report, in the
    order the fit needs them, while its scout stage runs: a fresh process compiled them one
    after another with the second core idle (on the 2-core machine, 16 s of XLA compiles in a
    cold fit of a MERL file).  A fit that reaches a program first compiles it itself, and
    this skips it; the arguments stand in for the stages' by shape, dtype and device."""
    u = layout.compiled_to_unconstrained(start)
    model = layout.compiled_to_model(u)
    subset, polish = later["subset"].result(), later["polish"].result()
    polish = polish[0] if isinstance(polish, tuple) else polish
    full_pass.compile_ahead(u, subset)
    full_pass.compile_ahead(u, polish)
    _error_sums.compile_ahead(model, polish)
    report.compile_ahead(u, subset)
    _max_albedo.compile_ahead(model)
    _lobe_terms.compile_ahead(model, subset, metric_name)


def _on_device(device, build, *args):
    """build(*args) with the caller's default device: the device is a thread's own setting
    (jax.default_device), and a batch worker's fits are on its device, not on the first."""
    with jax.default_device(device):
        return build(*args)


def _prepared_and_scale(value, weight, total_weight, cos_i, metric_name: str):
    """The minimised metric's prepared data, and the residual scale sqrt(w / (C sum w))
    (fitbrdf.fit.losses.residual_scale) with the sum of every sample's weights given."""
    return {metric_name: METRICS[metric_name].prepare(value, cos_i)}, jnp.sqrt(weight / (value.shape[1] * total_weight))


_data_terms = Program(_prepared_and_scale, "data terms", static_argnums=(4,))


@program("derived", static_argnums=(5,))
def _derived(wi, wo, value, weight, total_weight, metric_name: str):
    """The geometry (but wi and wo), the prepared data and the residual scale, in one compiled
    pass over the samples (eager, the geometry of a MERL file took a second).  Only the
    minimised metric's data are prepared: preparing all four wrote 200 MB more per MERL file,
    which took longer than preparing the other three in the one pass that uses them."""
    geometry = local_geometry(wi, wo)
    return (geometry._replace(wi=None, wo=None),
            *_prepared_and_scale(value, weight, total_weight, geometry.cos_i, metric_name))


def _scaled_difference(f, problem: _Problem, metric_name: str):
    """The metric's per-sample differences, scaled so that their sum of squares is error^2."""
    metric = METRICS[metric_name]
    prepared = problem.prepared.get(metric_name)
    if prepared is None:
        prepared = metric.prepare(problem.value, problem.geometry.cos_i)
    return problem.scale[:, None] * metric.difference(f, prepared, problem.geometry.cos_i)


def _make_solver(name: str, rtol: float, atol: float):
    # Imported here: only the optimistix solvers need it (0.2 s of every process's start).
    import lineax as lx
    import optimistix as optx

    # Normal equations with Cholesky: the parameter count is small, so J^T J (P x P) is cheap
    # to factor, where the default QR of the tall J costs time per residual.
    linear = lx.Normal(lx.Cholesky())
    if name == "gauss-newton":
        return optx.GaussNewton(rtol=rtol, atol=atol, linear_solver=linear)
    if name == "dogleg":
        return optx.Dogleg(rtol=rtol, atol=atol, linear_solver=linear)
    return optx.BFGS(rtol=rtol, atol=atol)


@functools.lru_cache(maxsize=64)
def _compiled(layout: Layout, metric_name: str, solver_name: str, max_steps: int, rtol: float, atol: float,
              energy: tuple | None = None):
    """The solve and the losses of starts at these settings; with `energy` (the scale
    parameters of fitbrdf.fit.constraints.feasible), of the model projected onto the energy
    bound, on a problem of one block (the scout's)."""
    settings = (layout, metric_name, solver_name, max_steps, rtol, atol, energy)

    def residuals_of(model, problem):
        """The scaled differences, flat, one channel after another: raveled as (samples,
        channels), every elementwise loop that computes them ran over a last axis of 3, and the
        forward-mode Jacobian of the scout's Levenberg-Marquardt steps (4,096 samples of
        measured paint) took 35-51 ms a solve against 66-101 ms, the report's 41-56 against
        52-75 ms (min of 12, alternately); the reverse-mode gradient pass the same.  As a
        transpose (difference.T.ravel()) the scout's solve took 95-117 ms against 66-69 ms."""
        difference = _scaled_difference(model.eval(problem.geometry), problem, metric_name)
        return jnp.concatenate([difference[:, k] for k in range(difference.shape[1])])

    def data_residuals(u, problem):
        return residuals_of(layout.to_model(u), problem)

    def residuals(u, problem):
        if energy is None:
            return data_residuals(u, problem)
        model, _, excess = constraints.feasible(layout.to_model(u), energy)
        return jnp.concatenate([residuals_of(model, problem), excess])

    def normal_at(v, problem):
        if energy is None:
            return lm.normal_equations(data_residuals, v, problem)
        jac, r = lm.jacobian(lambda w: residuals(w, problem), v)
        return r @ r, jac.T @ r, jac.T @ jac

    def solve_lm(u0, problem):
        """(u, status, steps, loss, the steps' curvature at u: Gauss-Newton's with the maps' own)."""
        u, status, steps, sum_sq, curvature = lm.solve(lambda v: normal_at(v, problem), layout.bend, u0, max_steps,
                                                       rtol, atol)
        return u, status, steps, jnp.sqrt(sum_sq), curvature

    def solve_optimistix(u0, problem):
        import optimistix as optx

        solver = _make_solver(solver_name, rtol, atol)
        # optimistix damps with lambda * I; solving for v = u / s, with s the inverse column
        # norms of the starting Jacobian, makes that damping act like Marquardt's
        # lambda * diag(J^T J).  In the valleys where ks, f0 and alpha trade off, as on
        # measured paper, this cut the steps from 555 to 75 for the same loss.  BFGS gains
        # the same preconditioning.
        jac = jax.jacfwd(residuals)(u0, problem)
        column_norms = jnp.sqrt(jnp.sum(jac * jac, axis=0))
        scale = 1.0 / jnp.maximum(column_norms, 1e-8 * jnp.max(column_norms))
        scaled = lambda v, p: residuals(scale * v, p)  # noqa: E731
        if solver_name == "bfgs":
            sol = optx.minimise(lambda v, p: 0.5 * jnp.sum(scaled(v, p) ** 2), solver, u0 / scale, args=problem,
                                max_steps=max_steps, throw=False)
        else:
            sol = optx.least_squares(scaled, solver, u0 / scale, args=problem, max_steps=max_steps, throw=False)
        u = scale * sol.value
        r = residuals(u, problem)
        return u, sol.result, sol.stats["num_steps"], jnp.sqrt(jnp.sum(r * r)), jnp.full((u.size,) * 2, jnp.nan)

    def loss(u, problem):
        r = residuals(u, problem)
        return jnp.sum(r * r)

    return {
        "solve": Program(solve_lm if solver_name == "lm" else solve_optimistix, ("solve", *settings)),
        "losses": Program(jax.vmap(loss, in_axes=(0, None)), ("losses", *settings)),
        "residuals": data_residuals,
    }


def _map_derivatives(layout: Layout, u):
    """dx/du of every parameter's map to its physical value, at u."""
    return jnp.concatenate([jax.vmap(jax.grad(e.physical))(jax.lax.dynamic_slice_in_dim(u, e.start, e.size))
                            for e in layout.entries])


@functools.lru_cache(maxsize=64)
def _compiled_report(layout: Layout, metric_name: str):
    residuals = _compiled(layout, metric_name, "lm", 1, 1.0, 1.0)["residuals"]

    @program(("report", layout, metric_name))
    def report(u, problem):
        """The minimised metric's error, and the Jacobian's J^T J, J^T r and J^T diag(r^2) J at u."""
        def block_sums(block):
            jac, r = lm.jacobian(lambda v: residuals(v, block), u)
            return {"sum_sq": r @ r, "normal": jac.T @ jac, "gradient": jac.T @ r,
                    "meat": (jac * (r * r)[:, None]).T @ jac}

        sums = lm.sum_over_blocks(block_sums, problem)
        return {"loss": jnp.sqrt(sums.pop("sum_sq")), **sums, "derivative": _map_derivatives(layout, u)}

    return report


@functools.lru_cache(maxsize=64)
def _compiled_full_pass(layout: Layout, metric_name: str):
    """One pass over every sample: the minimised metric's error and its gradient J^T r, by
    reverse mode over blocks of samples (about three model evaluations, where the Jacobian of
    the report costs a forward pass per parameter).  The other metrics wait for the final
    parameters (`_error_sums`)."""
    residuals = _compiled(layout, metric_name, "lm", 1, 1.0, 1.0)["residuals"]

    @program(("full pass", layout, metric_name))
    def full_pass(u, problem):
        def block_sums(block):
            sum_sq, gradient = jax.value_and_grad(lambda v: 0.5 * jnp.sum(residuals(v, block) ** 2))(u)
            return 2.0 * sum_sq, gradient

        sum_sq, gradient = lm.sum_over_blocks(block_sums, problem, lm.PASS_BLOCK)
        return {"loss": jnp.sqrt(sum_sq), "sum_sq": sum_sq, "gradient": gradient}

    return full_pass


@program("errors")
def _error_sums(model: LobeSum, problem: _Problem):
    """Every metric's squared error, in one pass over the samples (in blocks)."""
    def block_sums(block):
        f = model.eval(block.geometry)
        return {name: jnp.sum(_scaled_difference(f, block, name) ** 2) for name in METRICS}

    return lm.sum_over_blocks(block_sums, problem, lm.PASS_BLOCK)


class _SubsetCurvature:
    """Statistics of a full sample set whose curvature comes from its stratified subset.

    J^T J and the Hessian of r.r / 2 are integrals over the sample measure, and the subset's
    weighted sums estimate them to sampling error (65,536 strata of paint: the Hessian to
    0.2%), at a small part of the cost of the passes over every sample of a MERL file.  The
    errors and the gradient are always the full set's.  J^T diag(r^2) J carries the measure
    squared: a subset weight stands for a whole block, so the subset's is rescaled by
    sum(w^2) over all samples / sum(W^2) over the subset's.

    The steps (`step`) minimise the subset's loss, corrected towards the full set's: their
    iteration matrix starts as the curvature the subset stage ended with (BFGS's, or
    Levenberg-Marquardt's J^T J with the maps' own) and is corrected by BFGS's update after
    each iteration; the minimum does not depend on it, only how fast they reach it.  The
    subset's exact Hessian, a forward-over-reverse program of its own, compiled for 1.4-1.9 s
    of every cold start.
    """

    def __init__(self, report, full_pass, problems: dict, full_weight, subset_weight, iteration_matrix):
        self.report, self.full_pass, self.problems = report, full_pass, problems
        self.meat_factor = float(np.sum(full_weight**2) / np.sum(subset_weight**2))
        self.iteration_matrix = np.asarray(iteration_matrix)
        # The curvature of (r.r_full - r.r_subset) / 2, learnt from the steps taken (`step`).
        self.correction_curvature = np.zeros_like(self.iteration_matrix)
        self._last_start = None  # (u, full gradient, subset gradient) where the last step started
        # (point, subset pass there) where the last step ended: where the next one starts.
        self._last_end = None

    def stats(self, u):
        """The full set's loss and gradient at u, and the steps' iteration matrix."""
        full = _full_pass_at(self.full_pass, u, self.problems["polish"])
        return {"loss": full["loss"], "gradient": full["gradient"], "hessian": self.iteration_matrix}

    def uncertainty(self, u):
        """What the standard errors need at u, from the subset: J^T J, J^T diag(r^2) J and the
        maps' derivatives."""
        report = self.report(u, self.problems["subset"])
        return {"normal": report["normal"], "meat": self.meat_factor * report["meat"],
                "derivative": report["derivative"]}

    def step(self, u, stats):
        """(delta, the predicted decrease of r.r): the full set's step from u, with the subset
        standing in for its loss beyond the gradient.

        A Newton step is exact for a quadratic loss only: on measured data (bluebook,
        cardboard, amber citrine) one step from the subset's optimum left 1e-7 to 1e-5 of r.r
        to gain, where the Hessian's sampling error alone would leave 1e-10.  This step
        minimises instead the subset's loss corrected towards the full set's at u,
            r.r_subset(u + delta) / 2 + (g_full(u) - g_subset(u)) . delta + delta . B delta / 2,
        where B, the curvature of the difference between the two, is learnt from the steps
        before (`_learn_correction`; zero at the first).  Quasi-Newton iterations (the class
        notes' iteration matrix plus B), a gradient pass over the subset each, each taken only
        if it lowers the corrected loss and quartered until it does: the subset's loss carries
        the curvature along the step and the terms beyond it, to its sampling error.  The
        decrease it predicts is the corrected loss's.

        On measured rgl ilm_solo_m_68, whose full set's optimum has Schlick's f0 on its bound
        (1) along a valley so flat that the subset's optimum sat at f0 = 0.973, fixed-point
        iterations with a fixed matrix (the code before this) diverged, the step predicted a
        rise and the polish stopped there, 1.6e-5 above the exact preset's loss; with the line
        search and B it took three steps to within 1.5e-11."""
        problem = self.problems["subset"]
        gradient = np.asarray(stats["gradient"])
        start = np.asarray(u)
        ended_here = self._last_end is not None and np.array_equal(self._last_end[0], start)
        at_u = self._last_end[1] if ended_here else self.full_pass(u, problem)
        subset_gradient = np.asarray(at_u["gradient"])
        self._learn_correction(start, gradient, subset_gradient)
        offset, bend = gradient - subset_gradient, self.correction_curvature
        base = float(at_u["loss"]) ** 2
        delta, predicted, slope = np.zeros_like(gradient), 0.0, gradient
        trial = _newton_step(self.iteration_matrix + bend, slope)
        for _ in range(CORRECTED_MAX_PASSES - 1):
            candidate = delta + trial
            point = jnp.asarray(start + candidate, u.dtype)
            at = self.full_pass(point, problem)
            candidate_predicted = base - float(at["loss"]) ** 2 - 2.0 * offset @ candidate - candidate @ bend @ candidate
            if not candidate_predicted > predicted:  # the corrected loss rose, or overflowed
                trial = trial / 4.0
                continue
            candidate_slope = offset + np.asarray(at["gradient"]) + bend @ candidate
            self.iteration_matrix = _bfgs_update(self.iteration_matrix, trial, candidate_slope - slope - bend @ trial)
            delta, predicted, slope = candidate, candidate_predicted, candidate_slope
            self._last_end = (np.asarray(point), at)
            trial = _newton_step(self.iteration_matrix + bend, slope)
            if not -slope @ trial > CORRECTED_RTOL * abs(predicted):
                break
        return delta, predicted

    def _learn_correction(self, u, gradient, subset_gradient) -> None:
        """SR1's update of B (`step`) to the change of g_full - g_subset since the last step
        started: the subset's curvature is off by its sampling error, which along a flat valley
        is as large as the valley's own, and the gradients the polish computes anyway measure
        the difference along each step.  SR1, not BFGS: the difference need not curve upwards."""
        if self._last_start is not None:
            last_u, last_gradient, last_subset_gradient = self._last_start
            step = u - last_u
            miss = (gradient - last_gradient) - (subset_gradient - last_subset_gradient) - self.correction_curvature @ step
            along = miss @ step
            if abs(along) > SR1_SKIP * np.linalg.norm(miss) * np.linalg.norm(step):
                self.correction_curvature = self.correction_curvature + np.outer(miss, miss) / along
        self._last_start = (u, gradient, subset_gradient)


def _newton_step(curvature: np.ndarray, gradient: np.ndarray) -> np.ndarray:
    """-curvature^-1 gradient in the eigenvectors of a symmetric curvature, without the
    directions whose eigenvalue is not positive (beyond rounding: at most 1e-12 of the
    largest): a Hessian estimated from a subset has no reliable step there."""
    eigenvalues, vectors = np.linalg.eigh(curvature)
    keep = eigenvalues > 1e-12 * max(eigenvalues.max(initial=0.0), 0.0)
    inverse = np.where(keep, 1.0 / np.where(keep, eigenvalues, 1.0), 0.0)
    return -(vectors @ (inverse * (vectors.T @ gradient)))


def _subset_solve(layout: Layout, metric_name: str, compiled: dict, u, curvature, problem, rtol: float,
                  atol: float):
    """The subset stage from the scout's optimum u: (u, status, steps, loss, solver, the
    curvature it ended with: BFGS's, or Levenberg-Marquardt's).  Newton's
    iterations from the scout solve's last curvature (Gauss-Newton's, with the maps' own),
    updated by BFGS after each, each taken only if it lowers the subset's loss, until the
    predicted decrease is at most rtol of r.r (+ atol^2); Levenberg-Marquardt from the lowest
    loss reached where an iteration does not lower it or SUBSET_NEWTON_MAX_ITERATIONS do not
    converge (steps then counts both)."""
    full_pass = _compiled_full_pass(layout, metric_name)
    u, at, taken, why, curvature = _quasi_newton(lambda v: full_pass(v, problem), u, curvature, rtol, atol,
                                                 SUBSET_NEWTON_MAX_ITERATIONS)
    if why == "converged":
        return u, "successful", taken, float(at["loss"]), "newton", curvature
    u_new, result, steps, loss_value, curvature = compiled["solve"](u, problem)
    u, status = _finite_or(u_new, u, _status_name(result))
    return u, status, taken + int(steps), float(loss_value), "newton, then lm", np.asarray(curvature)


def _quasi_newton(pass_at, u, curvature, rtol: float, atol: float, max_iterations: int, retries: int = 0,
                  step_of=None):
    """Newton's iterations from u with the given curvature, updated by BFGS after each, each
    taken only if it lowers the loss, until the predicted decrease is at most rtol of r.r (+
    atol^2).  pass_at(u) gives the loss (sqrt(r.r)) and the gradient J^T r; step_of(pass,
    curvature), if given, the step instead of `_newton_step`.  A step that does not lower the
    loss is tried again up to `retries` times, with the curvature along it set to what the
    loss it reached measured (or quartered, where that measures nothing).  Returns (u, the
    pass there, iterations taken, why they stopped: "converged", "no decrease", "nonfinite" or
    "max steps", the curvature updated)."""
    curvature = np.asarray(curvature)
    at, taken = pass_at(u), 0
    while taken < max_iterations:
        sum_sq, gradient = float(at["loss"]) ** 2, np.asarray(at["gradient"])
        if not (np.isfinite(sum_sq) and np.all(np.isfinite(gradient)) and np.all(np.isfinite(curvature))):
            return u, at, taken, "nonfinite", curvature
        delta = _newton_step(curvature, gradient) if step_of is None else step_of(at, curvature)
        if -gradient @ delta <= rtol * sum_sq + atol**2:
            return u, at, taken, "converged", curvature
        for attempt in range(retries + 1):
            trial = jnp.asarray(np.asarray(u) + delta, u.dtype)
            trial_at = pass_at(trial)
            trial_sum_sq = float(trial_at["loss"]) ** 2
            if trial_sum_sq < sum_sq:
                break
            if attempt == retries:
                return u, at, taken, "no decrease", curvature
            # r.r / 2's curvature along the refused step, from the loss it reached: set the
            # curvature to it along the step, and step again.
            along, modelled = trial_sum_sq - sum_sq - 2.0 * gradient @ delta, delta @ curvature @ delta
            if np.isfinite(along) and along > modelled:
                curvature = curvature + (along - modelled) / (delta @ delta) ** 2 * np.outer(delta, delta)
                delta = _newton_step(curvature, gradient) if step_of is None else step_of(at, curvature)
            else:
                delta = delta / 4.0
        curvature = _bfgs_update(curvature, delta, np.asarray(trial_at["gradient"]) - gradient)
        u, at, taken = trial, trial_at, taken + 1
    return u, at, taken, "max steps", curvature


def _bfgs_update(curvature: np.ndarray, step: np.ndarray, change: np.ndarray) -> np.ndarray:
    """The curvature corrected by BFGS's update to the gradient's change along a step (kept
    as it is where the change does not curve upwards)."""
    along = curvature @ step
    upwards, inside = change @ step, step @ along
    if not (upwards > 0.0 and inside > 0.0):
        return curvature
    return curvature - np.outer(along, along) / inside + np.outer(change, change) / upwards


def _newton_steps(stats_at, u, rtol: float, atol: float, final_at=None, step_at=None):
    """Newton steps from u, each taken only if it lowers the loss, until the predicted
    decrease is below rtol of the loss (atol bounds the loss, an RMS, below which nothing is
    left to gain).  stats_at(u) gives the loss (the minimised metric's error), the gradient
    J^T r and the curvature: the Hessian of r.r / 2 where it gives one, else J^T J (then
    these are Gauss-Newton steps).  step_at(u, stats), if given, gives the step and its
    predicted decrease of r.r instead of the quadratic model's.

    Two uses.  The polish after a subset stage (_SubsetCurvature's stats and steps): the
    subset optimum is within sampling error of the full one, and so is the step from it.  The
    refinement after a damped solve on every sample (every sample's J^T J): Levenberg-Marquardt
    stops when one step changes the parameters and the loss by less than its tolerances, and
    in a curved valley (ks, f0 and alpha on measured paint) its damping keeps the steps that
    small short of the optimum: on paintedmetal the exact preset stopped 2.2e-4 above the loss
    that the subset presets reached.

    final_at(u), if given, gives the loss without the gradient: a step predicted to gain at
    most NEWTON_FINAL_RTOL of r.r is checked by it alone, and is the last if the decrease it
    measures agrees with the prediction.  A step whose relative error in its predicted decrease
    is e misses the optimum by about e times the step, which leaves e^2 times the decrease to
    gain: (actual - predicted)^2 / actual.  That is an estimate, not a bound (an error of the
    step across its direction changes the decrease little): measured after the first step on
    paint, bluebook, amber citrine and noisy synthetic plastic (fast preset), 1.6e-11, 3.7e-9,
    5.2e-8 and 9.4e-10 of r.r estimated, 1.0e-10, 3.8e-9, 5.9e-8 and 5.5e-9 left.  The step is
    the last where GAP_ESTIMATE_MARGIN times the estimate is at most rtol of r.r; otherwise the
    polish goes on from it.
    Returns (u, stats at u, steps, why it stopped: "converged", "no decrease", "nonfinite" or
    "max steps")."""
    stats = stats_at(u)
    for step in range(POLISH_MAX_STEPS):
        sum_sq = float(stats["loss"]) ** 2
        gradient = np.asarray(stats["gradient"])
        curvature = np.asarray(stats["hessian"] if "hessian" in stats else stats["normal"])
        if not (np.isfinite(sum_sq) and np.all(np.isfinite(gradient)) and np.all(np.isfinite(curvature))):
            return u, stats, step, "nonfinite"  # overflowed residuals: nothing to step on
        if step_at is None:
            delta = _newton_step(curvature, gradient)
            predicted = -gradient @ delta  # r.r's decrease under the quadratic model
        else:
            delta, predicted = step_at(u, stats)
        if not np.all(np.isfinite(delta)) or predicted <= rtol * sum_sq + atol**2:
            return u, stats, step, "converged"
        trial = jnp.asarray(np.asarray(u) + delta, u.dtype)
        if final_at is not None and predicted <= NEWTON_FINAL_RTOL * sum_sq:
            final = final_at(trial)
            trial_sum_sq = float(final["loss"]) ** 2
            if not trial_sum_sq < sum_sq:
                return u, stats, step, "no decrease"
            actual = sum_sq - trial_sum_sq
            if (actual - predicted) ** 2 / actual * GAP_ESTIMATE_MARGIN <= rtol * trial_sum_sq + atol**2:
                return trial, final, step + 1, "converged"
            # The errors at trial stay known, should the next step find nothing to gain.
            u, stats = trial, {**stats_at(trial), **final}
            continue
        trial_stats = stats_at(trial)
        if not float(trial_stats["loss"]) ** 2 < sum_sq:
            return u, stats, step, "no decrease"
        u, stats = trial, trial_stats
    return u, stats, POLISH_MAX_STEPS, "max steps"


def stratified_subset(samples: Samples, size: int, seed: int = 0) -> Samples:
    """One random sample from each of `size` consecutive blocks, in the samples' order.

    Readers emit samples in a structured order (MERL: theta_h-major), so blocks are strata of
    the measurement domain and every region keeps its share of samples.  Weights are scaled by
    the block sizes so that weighted sums still estimate the same integrals.
    """
    if size >= samples.n:
        return samples
    picks, block_weight = _strata(samples.weight, size, seed)
    return samples.select(picks).with_weight(block_weight)


def _strata(weight: np.ndarray, size: int, seed: int):
    """(one random index in each of `size` consecutive blocks of the samples, each block's weight)."""
    edges = np.linspace(0, weight.size, size + 1).astype(np.int64)
    rng = np.random.default_rng(seed)
    picks = edges[:-1] + (rng.random(size) * np.diff(edges)).astype(np.int64)
    return picks, np.add.reduceat(weight, edges[:-1])


def _prepare_data(samples: Samples, weights, cut_angle) -> _Selection:
    samples.check()
    if weights is not None:
        weights = np.asarray(weights, dtype=float)
        if weights.shape != (samples.n,):
            raise DataError(f"{samples.source or 'samples'}: weights have shape {weights.shape}, "
                            f"expected ({samples.n},), one per sample")
        if not np.all(np.isfinite(weights)) or np.any(weights < 0):
            raise DataError(f"{samples.source or 'samples'}: weights must be finite and >= 0")
        samples = samples.with_weight(samples.weight * weights)
    keep = samples.valid & (samples.weight > 0)
    if cut_angle is not None:
        cos_cut = np.cos(np.radians(float(cut_angle)))
        keep &= (samples.wi[:, 2] >= cos_cut) & (samples.wo[:, 2] >= cos_cut)
    index = np.flatnonzero(keep)
    if index.size == 0:
        raise FitbrdfError(f"{samples.source or 'samples'}: no valid sample with positive weight")
    return _Selection(samples, index)


def _stage_tolerances(name: str, last: bool, max_steps: int, rtol: float, atol: float):
    if name == "scout" and not last:
        return min(max_steps, EARLY_MAX_STEPS), max(rtol, EARLY_RTOL), max(atol, EARLY_ATOL)
    return max_steps, rtol, atol


def _finite_or(u_new, u_old, status):
    if np.all(np.isfinite(np.asarray(u_new))):
        return u_new, status
    return u_old, "nonfinite"


def warm_up(model: str, n_channels: int) -> None:
    """What a fit of `model` (a spec) on data of n_channels does first whatever the data:
    its start model and its parameter maps' programs, built, loaded or compiled, so that the
    fit finds them.  `fitbrdf fit` runs this while it reads the file."""
    start = make_model(model, n_channels=n_channels)
    layout = Layout.of(start)
    jax.block_until_ready(layout.compiled_to_model(layout.compiled_to_unconstrained(start)))


def fit(
    samples: Samples,
    model: str | LobeSum = "ggx+lambert",
    loss: str = "log",
    *,
    preset: str = "default",
    solver: str = "lm",
    max_steps: int = 256,
    rtol: float = 1e-10,
    atol: float = 1e-12,
    seed: int = 0,
    weights=None,
    cut_angle: float | None = None,
    n_starts: int | None = None,
    energy: bool = True,
    device=None,
) -> FitResult:
    """Fit `model` (a spec such as 'ggx+lambert', or a LobeSum to start from) to `samples`.

    loss: one of fitbrdf.fit.METRICS (every metric is reported); solver: one of SOLVERS;
    weights: per-sample factors (N,) on the sample measure; cut_angle: drop samples with
    theta_i or theta_o above it, in degrees (Ngan et al. use 80); n_starts: starts solved in
    the scout stage (the preset's by default); energy: keep the directional albedo <= 1 at
    every angle (fitbrdf.fit.constraints); device: where the fit runs, a jax.Device or a
    jax.sharding.Sharding of one device (default: JAX's default device).  Returns a FitResult
    whose status says whether the solver converged; it never raises for a failed solve.
    """
    device = fit_device(device)
    with jax.default_device(device):
        return _fit(samples, model, loss, preset=preset, solver=solver, max_steps=max_steps, rtol=rtol,
                    atol=atol, seed=seed, weights=weights, cut_angle=cut_angle, n_starts=n_starts,
                    energy=energy, device=device)


def fit_device(device=None) -> jax.Device:
    """The device a fit runs on: `device`, a jax.Device or a jax.sharding.Sharding of one device,
    or None for JAX's default device (the thread's `jax.default_device`)."""
    if device is None:
        device = jax.config.jax_default_device or jax.devices()[0]
        device = jax.devices(device)[0] if isinstance(device, str) else device
    if isinstance(device, jax.sharding.Sharding):
        if len(device.device_set) != 1:
            raise FitbrdfError(f"a fit runs on one device; the sharding given spans {len(device.device_set)}")
        device = next(iter(device.device_set))
    if not isinstance(device, jax.Device):
        raise FitbrdfError(f"device: expected a jax.Device or a jax.sharding.Sharding, got {type(device).__name__}")
    return device


def _fit(samples: Samples, model, loss: str, *, preset, solver, max_steps, rtol, atol, seed, weights, cut_angle,
         n_starts, energy, device) -> FitResult:
    """`fit`, with `device` JAX's default device: the arrays the fit puts (`_problem`) are
    committed to a jax.sharding.SingleDeviceSharding of it, and what it computes from them and
    from Python's numbers runs there."""
    placement = jax.sharding.SingleDeviceSharding(device)
    t0 = time.perf_counter()
    init.import_scale_solver_ahead()
    metric = get_metric(loss)
    solver = get_solver(solver)
    if preset not in PRESETS:
        raise UnknownNameError(f"unknown preset {preset!r}; valid presets: {', '.join(PRESETS)}")
    subset_size, preset_starts, polish_rtol = PRESETS[preset]
    n_starts = max(1, min(int(n_starts or preset_starts), init.N_CANDIDATES))
    data = _prepare_data(samples, weights, cut_angle)
    user_start = isinstance(model, LobeSum)
    start = model if user_start else make_model(model, n_channels=data.n_channels)
    if start.n_channels != data.n_channels:
        raise FitbrdfError(f"model has {start.n_channels} channels, data has {data.n_channels}")
    layout = Layout.of(start)
    dtype = jnp.result_type(float)

    stage_data = [("scout", data.stratified(SCOUT_SIZE, seed))]
    if subset_size is not None and data.n > 2 * subset_size:
        stage_data.append(("subset", data.stratified(subset_size, seed)))
    if data.n > stage_data[-1][1].n:
        stage_data.append(("polish", data))
    features = init.estimate_features(dict(stage_data).get("subset") or data.materialise())
    timings = {"prepare": time.perf_counter() - t0}

    stages, u, stats = [], None, None
    report = _compiled_report(layout, metric.name)
    curvature = None  # a _SubsetCurvature once the polish takes the subset's
    subset_curvature = None  # the curvature the subset stage ended with, for the polish
    problems = {}
    # The last stage's problem (every sample) depends on the data alone: built beside the
    # earlier stages, its gathers and compiled pass overlap their Python and small solves.  The
    # first fit of its kind also builds the subset's there, and compiles the later stages'
    # programs beside the scout stage (_compile_ahead); later fits find them compiled, and a
    # fit whose stages' programs are all compiled spent 5-10% more CPU time with the task.
    names = [name for name, _ in stage_data]
    kind = (layout, metric.name, tuple((name, stage.n) for name, stage in stage_data), dtype, str(device))
    ahead = solver == "lm" and names[1:] == ["subset", "polish"] and kind not in _COMPILED_AHEAD
    # The polish after a subset stage runs its passes on chunks of the subset's padded size.
    chunk = _bucket(stage_data[1][1].n) if names[1:] == ["subset", "polish"] else 0
    chunks = {"polish": chunk} if chunk >= CHUNK_MIN and data.n >= CHUNKS_MIN * chunk else {}
    kept_geometry = _KeptGeometry.of_this_thread()
    later = {name: _BUILDS.submit(_on_device, device, _problem, stage, dtype, metric.name, placement,
                                  chunks.get(name), kept_geometry)
             for name, stage in (stage_data[1:] if ahead else stage_data[1:][-1:])}
    if ahead:
        _COMPILED_AHEAD.add(kind)
        _AHEAD.submit(_on_device, device, _compile_ahead, layout, metric.name, start, later,
                      _compiled_full_pass(layout, metric.name), report)
    for index, (name, stage) in enumerate(stage_data):
        compiled = _compiled(layout, metric.name, solver,
                             *_stage_tolerances(name, index == len(stage_data) - 1, max_steps, rtol, atol))
        t_stage = time.perf_counter()
        problem = problems[name] = later[name].result() if name in later else _problem(stage, dtype, metric.name, placement)
        record = {"stage": name, "samples": stage.n}
        if u is None:
            starts = init.candidates(layout, start, problem, metric, features, keep_start=user_start)
            scout_losses = functools.partial(_losses_padded, compiled["losses"], starts.shape[0])
            order = np.argsort(scout_losses(starts, problem), kind="stable")
            chosen = starts[order[:n_starts]]
            # One start after another: vmapped, every start ran the slowest one's steps with both
            # sides of every branch of the solver (measured 0.87 s against 0.45 s for three
            # starts on real paint).
            solved = [compiled["solve"](jnp.asarray(u0, dtype), problem) for u0 in chosen]
            losses = np.array([float(loss) if np.all(np.isfinite(np.asarray(u_k))) else np.inf
                               for u_k, _, _, loss, _ in solved])
            steps = [int(k) for _, _, k, _, _ in solved]
            best = int(np.argmin(losses))
            u, status = _finite_or(solved[best][0], jnp.asarray(chosen[0], dtype), _status_name(solved[best][1]))
            scout_curvature = solved[best][4]
            record.update(starts=n_starts, start_losses=[float(v) for v in losses], best_start=best,
                          iterations=int(steps[best]), loss_value=float(losses[best]))
        elif name == "subset" and solver == "lm":
            u, status, steps, loss_value, used, subset_curvature = _subset_solve(
                layout, metric.name, compiled, u, scout_curvature, problems["subset"], rtol, atol)
            record.update(iterations=steps, loss_value=loss_value, solver=used)
        elif name == "polish" and "subset" in problems:
            subset = dict(stage_data)["subset"]
            if subset_curvature is None or not np.all(np.isfinite(subset_curvature)):
                subset_curvature = np.asarray(report(u, problems["subset"])["normal"])  # another solver's stage
            curvature = _SubsetCurvature(report, _compiled_full_pass(layout, metric.name), problems, stage.weight,
                                         subset.weight, subset_curvature)
            if energy and np.max(np.asarray(_max_albedo(layout.compiled_to_model(u))[0])) > 1.0 + BOUND_SKIPS_POLISH:
                record.update(iterations=0, loss_value=None, solver="none: the energy stage follows",
                              curvature_samples=subset.n)
            else:
                def final_at(u_at, problem=problem):
                    errors = _errors_at(layout.compiled_to_model(u_at), problem)
                    return {"loss": errors[metric.name], "errors": errors, "at": u_at}

                u, stats, steps, why = _newton_steps(curvature.stats, u, max(rtol, polish_rtol),
                                                     max(atol, POLISH_ATOL), final_at, curvature.step)
                status = {"nonfinite": "nonfinite", "max steps": "nonlinear_max_steps_reached"}.get(why, "successful")
                record.update(iterations=steps, loss_value=float(stats["loss"]), solver="newton",
                              curvature_samples=subset.n)
        else:
            u_new, result, steps, loss_value, _ = compiled["solve"](u, problem)
            u, status = _finite_or(u_new, u, _status_name(result))
            record.update(iterations=int(steps), loss_value=float(loss_value))
        # Only after a converged solve: a user's max_steps bounds the work, and a fit that
        # ran out of steps says so rather than being finished by other means.
        if index == len(stage_data) - 1 and curvature is None and status == "successful":
            u, stats, refine_steps, why = _newton_steps(lambda u_at: report(u_at, problem), u, rtol, atol)
            record.update(refine_steps=refine_steps, refine_converged=why == "converged",
                          loss_value=float(stats["loss"]))
        record.update(status=status, time_s=time.perf_counter() - t_stage)
        stages.append(record)
    timings["solve"] = time.perf_counter() - t0 - timings["prepare"]

    t_report = time.perf_counter()
    fitted = layout.compiled_to_model(u)
    if len(set(map(type, fitted.lobes))) < len(fitted.lobes):
        fitted = lobes.order_by_width(fitted)
        ordered = layout.compiled_to_unconstrained(fitted)
        if not np.array_equal(np.asarray(ordered), np.asarray(u)):
            u, stats = ordered, None
    # The largest sample set short of all of them (the subset's, else the scout's): the lobe
    # report needs the shape of the data, not every sample.
    reduced_problem = problems[stage_data[1][0] if len(stage_data) > 2 else stage_data[0][0]]
    rho, theta_at = (np.asarray(v) for v in _max_albedo(fitted))
    energy_record = {"max_albedo": rho.tolist(), "theta_deg": np.degrees(theta_at).tolist(), "constrained": False}
    if energy and rho.max() > 1.0 + constraints.SLACK:
        t_energy = time.perf_counter()
        entries = tuple(init._scale_entries(fitted, problems["scout"].geometry))
        compiled = _compiled(layout, metric.name, solver, ENERGY_MAX_STEPS, max(rtol, EARLY_RTOL),
                             max(atol, EARLY_ATOL), energy=entries)
        # Refined from Levenberg-Marquardt's curvature: the other solvers end without one.
        refine_on = next((name for name in ("subset", "polish") if name in problems), None) if solver == "lm" else None
        if refine_on:  # compiled beside the solve's first call (its compile: 7 s of a cold start)
            _AHEAD.submit(_on_device, device, _compiled_projection(layout, entries).compile_ahead, u)
        # From the optimum itself: projected, it is the fit scaled onto the bound.
        u_start, steps = u, 0
        for restart in range(ENERGY_RESTARTS + 1):
            u_new, result, taken, _, energy_curvature = compiled["solve"](u_start, problems["scout"])
            steps += int(taken)
            u_solved, solve_status = _finite_or(u_new, u_start, _status_name(result))
            fitted, factor, _ = _feasible(layout.compiled_to_model(u_solved), entries, constraints.MIN_ROOM)
            u = layout.compiled_to_unconstrained(fitted)
            inside = restart < ENERGY_RESTARTS and _lower_inside(layout, fitted, entries, np.asarray(factor) > 1.0,
                                                                  scout_losses, problems["scout"])
            if not np.any(inside):
                break
            # Again from the solve's own model, those channels moved inside; the others start
            # where it left them, beyond the bound, where the projection is smooth.  From the
            # projected model they sat on its kink (max(1, ...): its derivative there halves
            # both sides'), and on synthetic-039's truth (16 x 8 x 8 samples) every step from it
            # was refused, till the damping shrank the predicted decrease below the tolerance:
            # 1% above the constrained optimum, which a change of the start by 1e-15 had reached.
            inward = np.where(inside, np.asarray(factor) * (1.0 + INWARD_STEP), 1.0)
            u_start = layout.compiled_to_unconstrained(
                constraints.scale_down(layout.compiled_to_model(u_solved), entries, inward))
        refined = {}
        if refine_on:
            u_solved, _, taken, why, _ = _quasi_newton(
                functools.partial(_projected_pass, layout, metric.name, entries, problem=problems[refine_on]),
                u_solved, energy_curvature, max(rtol, polish_rtol) if refine_on == "subset" else rtol, atol,
                ENERGY_REFINE_ITERATIONS, ENERGY_REFINE_RETRIES, _projected_step)
            refined[refine_on] = (int(taken), why)
            fitted, factor, _ = _feasible(layout.compiled_to_model(u_solved), entries, constraints.MIN_ROOM)
            u = layout.compiled_to_unconstrained(fitted)
        rho, theta_at = (np.asarray(v) for v in _max_albedo(fitted))
        if rho.max() > 1.0 + ROUNDING_MARGIN:
            # The lobes held by the penalty ended within MIN_ROOM of the bound, and the others
            # were left MIN_ROOM (disney+lambert on real malachite: albedo 1.00059); they get
            # only what is left.
            fitted = _feasible(fitted, entries, constraints.NO_ROOM)[0]
            u = layout.compiled_to_unconstrained(fitted)
            rho, theta_at = (np.asarray(v) for v in _max_albedo(fitted))
        if rho.max() > 1.0:  # by rounding, a few ulp
            fitted = constraints.scale_down(fitted, entries, np.where(rho > 1.0, 1.0 + ROUNDING_MARGIN, 1.0))
            u = layout.compiled_to_unconstrained(fitted)
            rho, theta_at = (np.asarray(v) for v in _max_albedo(fitted))
        stats = None
        # The fit's status stays the data solve's: the projection meets the bound whatever the
        # energy stage's solve did, whose own status says how close to the constrained optimum it came.
        stages.append({"stage": "energy", "samples": stage_data[0][1].n, "iterations": int(steps),
                       "status": "nonfinite" if solve_status == "nonfinite" else status,
                       "solve_status": solve_status, "loss_value": None, "refined": refined,
                       "time_s": time.perf_counter() - t_energy})
        energy_record.update(max_albedo=rho.tolist(), theta_deg=np.degrees(theta_at).tolist(), constrained=True,
                             unconstrained_max_albedo=energy_record["max_albedo"])
    # Where the polish ended with every metric's error at the final parameters, they are kept.
    known_errors = stats["errors"] if stats is not None and stats.get("at") is u else None
    # The last stage always holds every sample.
    if stats is None or "meat" not in stats:
        stats = curvature.uncertainty(u) if curvature else report(u, problem)
    errors = {k: float(v) for k, v in (known_errors or _errors_at(fitted, problem)).items()}
    if stages[-1]["loss_value"] is None:
        stages[-1]["loss_value"] = errors[metric.name]
    if not np.isfinite(errors[metric.name]):
        stages[-1]["status"] = "nonfinite"
    derivative = np.asarray(stats["derivative"])
    cov = uncertainty.covariance(np.asarray(stats["normal"]), np.asarray(stats["meat"]), data.n * data.n_channels,
                                 derivative)
    at_bound = np.abs(derivative) < 1e-6 * np.maximum(np.abs(derivative).max(), 1e-300)
    spread = uncertainty.summarise(cov, layout.names(), layout, at_bound)
    if curvature is not None and cov is not None:
        spread["method"] += (f"; J^T J and J^T diag(r^2) J from the {subset.n}-sample stratified subset, "
                             "as estimates of every sample's")
    radiance, loss_without, loss_with = (np.asarray(v) for v in _lobe_terms(fitted, reduced_problem, metric.name))
    lobe_report = lobes.report(fitted, radiance, loss_without, float(loss_with))
    timings["report"] = time.perf_counter() - t_report
    return FitResult(
        model=fitted,
        loss=metric.name,
        loss_value=errors[metric.name],
        metrics=errors,
        status=stages[-1]["status"],
        iterations=sum(s["iterations"] for s in stages),
        time_s=time.perf_counter() - t0,
        n_samples=data.n,
        preset=preset,
        stages=stages,
        start={k: np.asarray(v).tolist() for k, v in start.params().items()},
        source=samples.source,
        channels=samples.channels,
        timings=timings,
        solver=solver,
        uncertainty=spread,
        lobes=lobe_report,
        features=features.to_dict(),
        albedo=energy_record,
        options={"weights": weights is not None, "cut_angle": cut_angle, "max_steps": max_steps,
                 "rtol": rtol, "atol": atol, "seed": seed, "energy": energy},
    )


@functools.lru_cache(maxsize=64)
def _compiled_projection(layout: Layout, entries: tuple):
    """u -> the unconstrained vector of the model projected onto the energy bound
    (constraints.feasible), its penalty residuals, and both their Jacobians in u."""
    def projected(u):
        model, _, excess = constraints.feasible(layout.to_model(u), entries)
        return layout.to_unconstrained(model), excess

    @program(("projection", layout, entries))
    def projection(u):
        jacobians, values = jax.jacfwd(lambda w: (projected(w),) * 2, has_aux=True)(u)
        return {"at": values[0], "excess": values[1], "at_jacobian": jacobians[0], "excess_jacobian": jacobians[1]}

    return projection


def _projected_pass(layout: Layout, metric_name: str, entries: tuple, u, problem) -> dict:
    """The loss and gradient J^T r at u of the model projected onto the energy bound: the
    minimised metric's residuals on the problem's samples (one gradient pass at the projected
    point) and the penalty residuals, chained through the projection's Jacobian."""
    projection = _compiled_projection(layout, entries)(u)
    sums = _full_pass_at(_compiled_full_pass(layout, metric_name), projection["at"], problem)
    excess, at_jacobian, excess_jacobian = (np.asarray(projection[key])
                                            for key in ("excess", "at_jacobian", "excess_jacobian"))
    return {"loss": np.sqrt(float(sums["sum_sq"]) + float(excess @ excess)),
            "gradient": at_jacobian.T @ np.asarray(sums["gradient"]) + excess_jacobian.T @ excess,
            "jacobian": np.concatenate([at_jacobian, excess_jacobian])}


def _projected_step(at: dict, curvature: np.ndarray) -> np.ndarray:
    """The Newton step of a projected loss within the directions that move the projected
    model: along a channel whose projection acts, scaling its scale parameters together
    changes nothing (the projection takes it back), so the curvature has an eigenvalue of
    about 0 there, and a step along it, off by the curvature's sampling error, ran thousands
    of times too far (the loss rose 3- to 11-fold on paper_white and satin_rosaline)."""
    _, singular, rows = np.linalg.svd(at["jacobian"], full_matrices=False)
    basis = rows[singular > PROJECTED_RANK_RTOL * singular.max(initial=0.0)].T
    return basis @ _newton_step(basis.T @ curvature @ basis, basis.T @ np.asarray(at["gradient"]))


_max_albedo = Program(constraints.max_albedo, "max albedo")
_feasible = Program(constraints.feasible, "feasible", static_argnums=(1, 2))


def _losses_padded(losses: Program, rows: int, starts, problem) -> np.ndarray:
    """losses(starts, problem) as numpy, `rows` starts at a time, the last call's padded (by its
    first): the scout's program, compiled for its starts' count, serves any other."""
    starts = np.asarray(starts)
    values = []
    for begin in range(0, starts.shape[0], rows):
        part = starts[begin:begin + rows]
        padded = np.concatenate([part, np.repeat(part[:1], rows - part.shape[0], axis=0)])
        values.append(np.asarray(losses(jnp.asarray(padded), problem))[:part.shape[0]])
    return np.concatenate(values)


def _lower_inside(layout: Layout, fitted: LobeSum, entries, on_bound, losses, problem) -> np.ndarray:
    """(C,) bool: the channels that the energy stage projected onto the bound (on_bound) whose
    loss is lower a step INWARD_STEP of their scale inside it.  The projected solve cannot see
    that: beyond the bound its data residuals do not change along a channel's scale, so a
    channel that went there while the shape parameters made its optimum on the bound stays
    when they move it inside."""
    inside = np.zeros(on_bound.shape, bool)
    on_bound = np.flatnonzero(on_bound)
    if on_bound.size == 0:
        return inside
    models = [fitted]
    for c in on_bound:
        factor = np.ones(inside.shape)
        factor[c] = 1.0 + INWARD_STEP
        models.append(constraints.scale_down(fitted, entries, factor))
    values = losses(np.stack([np.asarray(layout.compiled_to_unconstrained(m)) for m in models]), problem)
    inside[on_bound] = values[1:] < values[0]
    return inside


@program("lobe terms", static_argnums=(2,))
def _lobe_terms(model: LobeSum, problem: _Problem, metric_name: str):
    """Per lobe, its reflected radiance under the sample measure (the squared residual scale
    is proportional to it, zero on padding) and the metric's error of the model without it;
    and the error with every lobe."""
    per_lobe = [lobe.eval(problem.geometry) for lobe in model.lobes]
    cos_weight = (problem.scale**2 * problem.geometry.cos_i)[:, None]
    radiance = jnp.stack([jnp.sum(cos_weight * f) for f in per_lobe])
    loss_without = []
    for k in range(len(per_lobe)):
        others = [f for j, f in enumerate(per_lobe) if j != k] or [jnp.zeros_like(per_lobe[0])]
        difference = _scaled_difference(functools.reduce(jnp.add, others), problem, metric_name)
        loss_without.append(jnp.sqrt(jnp.sum(difference**2)))
    with_all = _scaled_difference(functools.reduce(jnp.add, per_lobe), problem, metric_name)
    return radiance, jnp.stack(loss_without), jnp.sqrt(jnp.sum(with_all**2))
