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
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..errors import DataError, FitbrdfError, UnknownNameError
from ..geometry import LocalGeometry, local_geometry
from ..io.samples import Samples
from ..models import LobeSum, make_model
from . import constraints, init, lm, lobes, uncertainty
from .losses import METRICS, get_metric, residual_scale
from .result import FitResult
from .transforms import Layout

PRESETS = {
    # (size of the subset stage (None: none), number of starts solved in the scout stage)
    "fast": (1 << 14, 2),
    "default": (1 << 16, 3),
    "exact": (None, 4),
}
SCOUT_SIZE = 1 << 12
SOLVERS = ("lm", "gauss-newton", "dogleg", "bfgs")
SOLVER_ALIASES = {"levenberg-marquardt": "lm", "levenberg_marquardt": "lm", "gn": "gauss-newton",
                  "gauss_newton": "gauss-newton", "trust-region": "dogleg"}
_STATUS_NAMES = ("successful", "nonlinear_max_steps_reached", "nonlinear_divergence", "nonfinite",
                 "singular", "breakdown", "stagnation", "max_steps_reached")
# A scout stage that is not the last only chooses the basin and the start of the next stage.
EARLY_RTOL, EARLY_ATOL, EARLY_MAX_STEPS = 1e-6, 1e-8, 100
# After a subset stage has converged to the requested tolerance, the polish on every sample
# starts within sampling error of its optimum, and its Gauss-Newton steps (with the subset's
# J^T J) shrink what is left to gain about thirtyfold each (measured paint: predicted decreases
# of r.r 1.2e-4, 1.1e-7, 4.1e-9, 1.5e-10 of r.r).  A step predicted to gain less than
# FINAL_STEP_RTOL of r.r is the last: it is taken and checked by the pass that computes every
# metric's error, which the fit needs anyway, so it costs no gradient pass.
POLISH_RTOL, POLISH_ATOL, POLISH_MAX_STEPS = 1e-9, 1e-8, 5
FINAL_STEP_RTOL = 1e-6
# The energy stage re-solves on the scout's samples with penalty residuals, from the fit
# scaled onto the bound, and then scales the result onto the bound again.  On the 65,536 of
# the subset it took twice the time for losses equal to 6e-4 (three MERL files).  Where the
# data break energy conservation badly (Cook-Torrance's albedo 2.4 at grazing) the
# constrained optimum is far away and LM walks slowly along the bound; 64 steps cap that.
ENERGY_MAX_STEPS = 64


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


def _aligned_rows(a: np.ndarray, rows: np.ndarray, dtype) -> np.ndarray:
    """a[rows] as dtype in a new 64-byte-aligned buffer, which JAX on the CPU takes without a
    copy (0.1 ms, against 26 ms for a MERL file's 35 MB in numpy's 16-byte alignment)."""
    dtype = np.dtype(dtype)
    shape = (rows.size,) + a.shape[1:]
    count = int(np.prod(shape, dtype=int))
    raw = np.empty(count * dtype.itemsize + 64, np.uint8)
    offset = -raw.ctypes.data % 64
    out = raw[offset:offset + count * dtype.itemsize].view(dtype).reshape(shape)
    if a.dtype == dtype:
        np.take(a, rows, axis=0, out=out)
    else:
        out[...] = a[rows]
    return out


_GATHERS = concurrent.futures.ThreadPoolExecutor(2, thread_name_prefix="fitbrdf-gather")


def _problem(stage: Samples | _Selection, dtype, metric_name: str) -> _Problem:
    samples, rows = (stage.samples, stage.index) if isinstance(stage, _Selection) else (stage, np.arange(stage.n))
    n = rows.size
    rows = np.concatenate([rows, np.full(_bucket(n) - n, rows[0])])
    # Two threads: numpy's gathers release the GIL, and a MERL file's took 35 ms on one core, 22 on two.
    weight, wi, wo, value = _GATHERS.map(lambda a: _aligned_rows(a, rows, dtype),
                                         (samples.weight, samples.wi, samples.wo, samples.value))
    weight[n:] = 0.0
    wi, wo, value = (jax.device_put(a) for a in (wi, wo, value))
    geometry, prepared, scale = _derived(wi, wo, value, jax.device_put(weight), metric_name)
    # The inputs join the problem as they are: returned from the compiled pass, XLA copied them.
    return _Problem(geometry._replace(wi=wi, wo=wo), value, prepared, scale)


@functools.partial(jax.jit, static_argnums=4)
def _derived(wi, wo, value, weight, metric_name: str):
    """The geometry (but wi and wo), the prepared data and the residual scale, in one compiled
    pass over the samples (eager, the geometry of a MERL file took a second).  Only the
    minimised metric's data are prepared: preparing all four wrote 200 MB more per MERL file,
    which took longer than preparing the other three in the one pass that uses them."""
    geometry = local_geometry(wi, wo)
    prepared = {metric_name: METRICS[metric_name].prepare(value, geometry.cos_i)}
    return geometry._replace(wi=None, wo=None), prepared, residual_scale(weight, value.shape[1])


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
              energy: bool = False):
    def data_residuals(u, problem):
        return _scaled_difference(layout.to_model(u).eval(problem.geometry), problem, metric_name).ravel()

    def penalty(u):
        return constraints.penalty(layout.to_model(u))

    def residuals(u, problem):
        if not energy:
            return data_residuals(u, problem)
        return jnp.concatenate([data_residuals(u, problem), penalty(u)])

    def solve_lm(u0, problem):
        """(u, status, steps, loss, J^T J at u); the optimistix solvers give NaN for J^T J."""
        u, status, steps, sum_sq, normal = lm.solve(
            lambda v: lm.normal_equations(data_residuals, v, problem, penalty if energy else None),
            layout.bend, u0, max_steps, rtol, atol)
        return u, status, steps, jnp.sqrt(sum_sq), normal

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
        "solve": jax.jit(solve_lm if solver_name == "lm" else solve_optimistix),
        "losses": jax.jit(jax.vmap(loss, in_axes=(0, None))),
        "residuals": data_residuals,
    }


@functools.lru_cache(maxsize=64)
def _compiled_report(layout: Layout, metric_name: str):
    residuals = _compiled(layout, metric_name, "lm", 1, 1.0, 1.0)["residuals"]

    @jax.jit
    def report(u, problem):
        """The minimised metric's error, and the Jacobian's J^T J, J^T r and J^T diag(r^2) J at u."""
        def block_sums(block):
            jac, r = lm.jacobian(lambda v: residuals(v, block), u)
            return {"sum_sq": r @ r, "normal": jac.T @ jac, "gradient": jac.T @ r,
                    "meat": (jac * (r * r)[:, None]).T @ jac}

        sums = lm.sum_over_blocks(block_sums, problem)
        derivative = jnp.concatenate([
            jax.vmap(jax.grad(e.physical))(jax.lax.dynamic_slice_in_dim(u, e.start, e.size))
            for e in layout.entries])
        return {"loss": jnp.sqrt(sums.pop("sum_sq")), **sums, "derivative": derivative}

    return report


@functools.lru_cache(maxsize=64)
def _compiled_full_pass(layout: Layout, metric_name: str):
    """One pass over every sample: the minimised metric's error and its gradient J^T r, by
    reverse mode over blocks of samples (about three model evaluations, where the Jacobian of
    the report costs a forward pass per parameter).  The other metrics wait for the final
    parameters (`_errors`)."""
    residuals = _compiled(layout, metric_name, "lm", 1, 1.0, 1.0)["residuals"]

    @jax.jit
    def full_pass(u, problem):
        def block_sums(block):
            sum_sq, gradient = jax.value_and_grad(lambda v: 0.5 * jnp.sum(residuals(v, block) ** 2))(u)
            return 2.0 * sum_sq, gradient

        sum_sq, gradient = lm.sum_over_blocks(block_sums, problem)
        return {"loss": jnp.sqrt(sum_sq), "gradient": gradient}

    return full_pass


@jax.jit
def _errors(model: LobeSum, problem: _Problem):
    """Every metric's error, in one pass over the samples (in blocks)."""
    def block_sums(block):
        f = model.eval(block.geometry)
        return {name: jnp.sum(_scaled_difference(f, block, name) ** 2) for name in METRICS}

    return {name: jnp.sqrt(v) for name, v in lm.sum_over_blocks(block_sums, problem).items()}


class _SubsetCurvature:
    """Statistics of a full sample set whose curvature comes from its stratified subset.

    J^T J is an integral over the sample measure, and the subset's weighted sum estimates it
    to sampling error (65,536 strata: a fraction of a percent), at a sixteenth of the cost of
    the Jacobian of a MERL file.  The errors and the gradient are always the full set's.
    J^T diag(r^2) J carries the measure squared: a subset weight stands for a whole block, so
    the subset's is rescaled by sum(w^2) over all samples / sum(W^2) over the subset's.
    """

    def __init__(self, report, full_pass, full_problem, subset_problem, full_weight, subset_weight,
                 start_normal=None):
        self.report, self.full_pass = report, full_pass
        self.full_problem, self.subset_problem = full_problem, subset_problem
        self.meat_factor = float(np.sum(full_weight**2) / np.sum(subset_weight**2))
        # The subset solve ends with J^T J at its optimum, where the polish starts; every step
        # of the polish uses it (its steps are within sampling error: on measured paint they
        # shrank what is left to gain thirtyfold each, as with the subset's J^T J at each step).
        known = start_normal is not None and np.all(np.isfinite(np.asarray(start_normal)))
        self.start_normal = start_normal if known else None

    def stats(self, u):
        """The full set's loss and gradient, and J^T J: the subset solve's where it gave one,
        else the subset's at u (with J^T diag(r^2) J and the maps' derivatives)."""
        full = self.full_pass(u, self.full_problem)
        if self.start_normal is not None:
            return {"loss": full["loss"], "gradient": full["gradient"], "normal": self.start_normal}
        return {"loss": full["loss"], "gradient": full["gradient"], **self.uncertainty(u)}

    def uncertainty(self, u):
        """What the standard errors need at u: J^T J, J^T diag(r^2) J and the maps' derivatives."""
        curvature = self.report(u, self.subset_problem)
        return {"normal": curvature["normal"], "meat": self.meat_factor * curvature["meat"],
                "derivative": curvature["derivative"]}


def _gauss_newton_steps(stats_at, u, rtol: float, atol: float, final_at=None):
    """Gauss-Newton steps from u, each taken only if it lowers the loss, until the predicted
    decrease is below rtol of the loss (atol bounds the loss, an RMS, below which nothing is
    left to gain).  stats_at(u) gives the loss (the minimised metric's error), the gradient
    J^T r and the curvature J^T J.

    Two uses.  The polish after a subset stage (stats from _SubsetCurvature): the subset
    optimum is within sampling error of the full one and so are the curvatures, so two steps
    finish the job, the second checked by final_at.  The refinement after a damped solve on
    every sample: Levenberg-Marquardt stops when one step changes the parameters and the loss
    by less than its tolerances, and in a curved valley (ks, f0 and alpha on measured paint)
    its damping keeps the steps that small short of the optimum: on paintedmetal the exact
    preset stopped 2.2e-4 above the loss that the subset presets reached.
    final_at(u), if given, gives the loss without the gradient: a step predicted to gain less
    than FINAL_STEP_RTOL of the loss squared is then the last, checked by it alone.
    Returns (u, stats at u, steps, why it stopped: "converged", "no decrease", "nonfinite" or
    "max steps")."""
    stats = stats_at(u)
    for step in range(POLISH_MAX_STEPS):
        sum_sq = float(stats["loss"]) ** 2
        gradient, normal = np.asarray(stats["gradient"]), np.asarray(stats["normal"])
        if not (np.isfinite(sum_sq) and np.all(np.isfinite(gradient)) and np.all(np.isfinite(normal))):
            return u, stats, step, "nonfinite"  # overflowed residuals: nothing to step on
        delta = -np.linalg.pinv(normal, rcond=1e-12, hermitian=True) @ gradient
        predicted = -gradient @ delta
        if not np.all(np.isfinite(delta)) or predicted <= rtol * sum_sq + atol**2:
            return u, stats, step, "converged"
        trial = jnp.asarray(np.asarray(u) + delta, u.dtype)
        if final_at is not None and predicted <= FINAL_STEP_RTOL * sum_sq:
            final = final_at(trial)
            if float(final["loss"]) ** 2 < sum_sq:
                return trial, final, step + 1, "converged"
            return u, stats, step, "no decrease"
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
) -> FitResult:
    """Fit `model` (a spec such as 'ggx+lambert', or a LobeSum to start from) to `samples`.

    loss: one of fitbrdf.fit.METRICS (every metric is reported); solver: one of SOLVERS;
    weights: per-sample factors (N,) on the sample measure; cut_angle: drop samples with
    theta_i or theta_o above it, in degrees (Ngan et al. use 80); n_starts: starts solved in
    the scout stage (the preset's by default); energy: keep the directional albedo <= 1 at
    every angle (fitbrdf.fit.constraints).  Returns a FitResult whose status says whether the
    solver converged; it never raises for a failed solve.
    """
    t0 = time.perf_counter()
    metric = get_metric(loss)
    solver = get_solver(solver)
    if preset not in PRESETS:
        raise UnknownNameError(f"unknown preset {preset!r}; valid presets: {', '.join(PRESETS)}")
    subset_size, preset_starts = PRESETS[preset]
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
    problems = {}
    for index, (name, stage) in enumerate(stage_data):
        compiled = _compiled(layout, metric.name, solver,
                             *_stage_tolerances(name, index == len(stage_data) - 1, max_steps, rtol, atol))
        t_stage = time.perf_counter()
        problem = problems[name] = _problem(stage, dtype, metric.name)
        record = {"stage": name, "samples": stage.n}
        if u is None:
            starts = init.candidates(layout, start, stage, metric, features, keep_start=user_start)
            order = np.argsort(np.asarray(compiled["losses"](starts, problem)), kind="stable")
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
            record.update(starts=n_starts, start_losses=[float(v) for v in losses], best_start=best,
                          iterations=int(steps[best]), loss_value=float(losses[best]))
        elif name == "polish" and "subset" in problems:
            subset = dict(stage_data)["subset"]

            def final_at(u_at, problem=problem):
                errors = _errors(layout.compiled_to_model(u_at), problem)
                return {"loss": errors[metric.name], "errors": errors, "at": u_at}

            curvature = _SubsetCurvature(report, _compiled_full_pass(layout, metric.name), problem,
                                         problems["subset"], stage.weight, subset.weight, last_normal)
            u, stats, steps, why = _gauss_newton_steps(curvature.stats, u, max(rtol, POLISH_RTOL),
                                                       max(atol, POLISH_ATOL), final_at)
            status = {"nonfinite": "nonfinite", "max steps": "nonlinear_max_steps_reached"}.get(why, "successful")
            record.update(iterations=steps, loss_value=float(stats["loss"]), solver="gauss-newton",
                          curvature_samples=subset.n)
        else:
            u_new, result, steps, loss_value, normal = compiled["solve"](u, problem)
            u, status = _finite_or(u_new, u, _status_name(result))
            last_normal = normal if u is u_new else None
            record.update(iterations=int(steps), loss_value=float(loss_value))
        # Only after a converged solve: a user's max_steps bounds the work, and a fit that
        # ran out of steps says so rather than being finished by other means.
        if index == len(stage_data) - 1 and curvature is None and status == "successful":
            u, stats, refine_steps, why = _gauss_newton_steps(lambda u_at: report(u_at, problem), u, rtol, atol)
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
        compiled = _compiled(layout, metric.name, solver, ENERGY_MAX_STEPS, max(rtol, EARLY_RTOL),
                             max(atol, EARLY_ATOL), energy=True)
        # From the fit scaled onto the bound: from the unconstrained optimum the first step
        # overshot far inside and the penalty solve crawled back along the bound, unconverged
        # after 64 steps; from the bound it converges in 23-49 steps, at a lower loss (measured
        # on three MERL files: log error 0.0774 -> 0.0456, 0.0694 -> 0.0522, 0.0224 -> 0.0214).
        entries = init._scale_entries(fitted, problems["scout"].geometry)
        u = layout.compiled_to_unconstrained(constraints.scale_down(fitted, entries, rho * (1.0 + constraints.SLACK)))
        u_new, result, steps, _, _ = compiled["solve"](u, problems["scout"])
        u, penalty_status = _finite_or(u_new, u, _status_name(result))
        fitted = layout.compiled_to_model(u)
        rho = np.asarray(_max_albedo(fitted)[0])
        if rho.max() > 1.0 + constraints.SLACK:
            fitted = constraints.scale_down(fitted, entries, rho * (1.0 + constraints.SLACK))
            u = layout.compiled_to_unconstrained(fitted)
        rho, theta_at = (np.asarray(v) for v in _max_albedo(fitted))
        stats = None
        # The fit's status stays the data solve's: the scaling meets the bound whatever the
        # penalty solve did, whose own status says how close to the constrained optimum it came.
        stages.append({"stage": "energy", "samples": stage_data[0][1].n, "iterations": int(steps),
                       "status": "nonfinite" if penalty_status == "nonfinite" else status,
                       "penalty_status": penalty_status, "loss_value": None,
                       "time_s": time.perf_counter() - t_energy})
        energy_record.update(max_albedo=rho.tolist(), theta_deg=np.degrees(theta_at).tolist(), constrained=True,
                             unconstrained_max_albedo=energy_record["max_albedo"])
    # Where the polish ended with every metric's error at the final parameters, they are kept.
    known_errors = stats["errors"] if stats is not None and stats.get("at") is u else None
    # The last stage always holds every sample.
    if stats is None or "meat" not in stats:
        stats = curvature.uncertainty(u) if curvature else report(u, problem)
    errors = {k: float(v) for k, v in (known_errors or _errors(fitted, problem)).items()}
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


_max_albedo = jax.jit(constraints.max_albedo)


@functools.partial(jax.jit, static_argnums=2)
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
