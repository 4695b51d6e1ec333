"""Levenberg-Marquardt on normal equations summed over blocks of samples.

A fit has a handful of parameters and up to millions of residuals, so each step needs only
J^T J (P x P), J^T r and r.r; they are summed over blocks of samples small enough for the
intermediates of the model and its forward-mode tangents to stay in cache (on a MERL file,
blocks of 8,192 samples made the pass three times faster than one block), and the P x P
system is solved in the scaled variables of Marquardt (1963) and MINPACK (Moré 1978):
damping lambda * D^2 with D^2 the largest diag(J^T J) seen so far, so that every parameter is
damped in its own units.  lambda follows Nielsen (1999): shrunk by max(1/3, 1 - (2 rho - 1)^3)
after a step that lowers the loss, doubled (then quadrupled, ...) after one that does not.

optimistix.LevenbergMarquardt damps with lambda * I and goes through its linear operator
every step; on 65,536 samples of measured paint its steps cost 33 ms against 9 ms here, and it
took 17 steps where this takes 5 (docs/fitting.md, Solvers).  The other solvers (Gauss-Newton,
dogleg, BFGS) stay optimistix's.

The loop is one lax.while_loop: compiled once per (residual function, sample count), with no
Python between steps.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

# Samples per block of the normal equations: a power of two, so that bucketed sample counts
# (fitbrdf.fit.solve._bucket) of 128K and more divide into blocks of exactly this size.
BLOCK = 8192
# Samples per block of the passes without forward-mode tangents (a gradient by reverse mode,
# every metric's error), whose intermediates are an eighth of a Jacobian's for 8 parameters:
# on a MERL file, blocks of 32,768 took the gradient 41 -> 33 ms and the errors 69 -> 62 ms,
# where the Jacobian's passes were no faster than with 8,192 (and twice as slow with 65,536).
# Bucketed counts of 512K and more divide into blocks of this size.
PASS_BLOCK = 1 << 15
LAMBDA_START = 1e-3
# Past this the step is below rounding of every parameter: the loss cannot be lowered further.
LAMBDA_MAX = 1e20
# Eigenvalues of the scaled J^T J below this fraction of the largest are treated as zero:
# a parameter without influence on the data (a lobe with ks = 0 has none in alpha) is not
# moved by rounding noise.
EIGEN_FLOOR = 1e-14

STATUS_NAMES = ("successful", "nonlinear_max_steps_reached", "nonfinite")


def _block_size(n: int, block: int) -> int:
    size = n & -n  # the largest power of two dividing n
    return min(size, block) if size >= 1024 else n


def sum_over_blocks(per_block, problem, block: int = BLOCK):
    """per_block(block) (a pytree of arrays) summed over blocks of at most `block` samples:
    every leaf of problem has the samples on its first axis.  One block where the count has
    no power-of-two divisor of 1024 or more."""
    n = jax.tree.leaves(problem)[0].shape[0]
    size = _block_size(n, block)
    if size == n:
        return per_block(problem)
    blocks = jax.tree.map(lambda a: a.reshape((n // size, size) + a.shape[1:]), problem)
    first = jax.tree.map(lambda a: a[0], blocks)
    zero = jax.tree.map(lambda a: jnp.zeros(a.shape, a.dtype), jax.eval_shape(per_block, first))

    def add(total, block):
        return jax.tree.map(jnp.add, total, per_block(block)), None

    return jax.lax.scan(add, zero, blocks)[0]


def jacobian(residuals, u):
    """(J, r) of residuals(u) (flat) in one forward-mode pass: the residuals come with the
    tangents instead of from another evaluation."""
    return jax.jacfwd(lambda v: (residuals(v),) * 2, has_aux=True)(u)


def normal_equations(residuals, u, problem):
    """(r.r, J^T r, J^T J) of residuals(u, problem) (flat), summed over blocks of the samples."""
    def sums_of(jac, r):
        return r @ r, jac.T @ r, jac.T @ jac

    return sum_over_blocks(lambda block: sums_of(*jacobian(lambda v: residuals(v, block), u)), problem)


def solve(normal_at, bend, u0, max_steps: int, rtol: float, atol: float):
    """Minimise r.r from u0, where normal_at(u) gives (r.r, J^T r, J^T J) and bend(u) the
    second-order term of the parameter maps (fitbrdf.fit.transforms.Layout.bend): the step's
    curvature is J^T J + diag(max(J^T r * bend(u), 0)).  Without it a parameter on the bound
    of its sine map (f0 = 1 on measured paint) has no curvature, and Gauss-Newton steps of
    thousands in it were refused one after another until the damping was so large that the
    other parameters crawled (256 steps without converging, against 9 with it).

    Stops when a step's predicted decrease of r.r is at most rtol r.r + atol^2 (atol bounds
    the RMS-like loss sqrt(r.r) below which nothing is left to gain) and, if the step was
    taken, its actual decrease too.  Returns (u, status index into STATUS_NAMES, steps, r.r,
    the steps' curvature at u).  Traceable; every step evaluates normal_at once, at the trial
    point.
    """
    tiny = atol * atol
    # The evaluation at u0 is the loop's first iteration rather than a call before it, so that
    # normal_at (forward-mode derivatives over the samples, and the energy stage's through
    # the albedo quadrature) is traced and compiled once, not twice: the energy stage's solve
    # for Lambert+GGX compiled in 6.8-7.1 s against 9.9-10.4 s, the scout's in 2.4-2.8 s
    # against 3.0-3.4 s (2-core CPU).
    n, dtype = u0.size, u0.dtype
    state = dict(u=u0, trial=u0, predicted=jnp.asarray(0.0, dtype), sum_sq=jnp.asarray(jnp.inf, dtype),
                 gradient=jnp.zeros(n, dtype), normal=jnp.zeros((n, n), dtype),
                 damping=jnp.asarray(LAMBDA_START, dtype), growth=jnp.asarray(2.0, dtype), scale2=jnp.zeros(n, dtype),
                 steps=jnp.asarray(-1), done=jnp.asarray(False), converged=jnp.asarray(False))

    def proceed(s):
        return (s["steps"] < 0) | (~s["done"] & (s["steps"] < max_steps))

    def evaluate(s):
        """The state after normal_at at s's trial point: u0's, or a step taken or refused."""
        sum_sq, gradient, normal = normal_at(s["trial"])
        finite = jnp.isfinite(sum_sq) & jnp.all(jnp.isfinite(gradient)) & jnp.all(jnp.isfinite(normal))
        first = s["steps"] < 0
        actual = s["sum_sq"] - sum_sq
        accept = first | (finite & (actual > 0))
        ratio = actual / jnp.where(s["predicted"] > 0, s["predicted"], 1.0)
        damping = jnp.where(accept, s["damping"] * jnp.maximum(1.0 / 3.0, 1.0 - (2.0 * ratio - 1.0) ** 3),
                            s["damping"] * s["growth"])
        bound = rtol * s["sum_sq"] + tiny
        converged = (s["predicted"] <= bound) & (~accept | (actual <= bound))
        converged |= ~accept & (damping > LAMBDA_MAX)
        at_start = finite & (sum_sq <= tiny)
        keep = lambda new, old: jnp.where(accept, new, old)  # noqa: E731
        return {**s, "u": keep(s["trial"], s["u"]), "sum_sq": keep(sum_sq, s["sum_sq"]),
                "gradient": keep(gradient, s["gradient"]), "normal": keep(normal, s["normal"]),
                "damping": jnp.where(first, s["damping"], damping), "growth": jnp.where(accept, 2.0, 2.0 * s["growth"]),
                "scale2": jnp.where(first, jnp.diag(normal), s["scale2"]), "steps": s["steps"] + 1,
                "done": jnp.where(first, ~finite | at_start, converged),
                "converged": jnp.where(first, at_start, converged)}

    def step(s):
        s = evaluate(s)
        curvature = _curvature(s["normal"], s["gradient"], bend(s["u"]))
        scale2 = jnp.maximum(s["scale2"], jnp.diag(curvature))
        scale = jnp.sqrt(jnp.maximum(scale2, EIGEN_FLOOR * jnp.max(scale2)))
        scale = jnp.where(scale > 0, scale, 1.0)
        eigenvalues, vectors = jnp.linalg.eigh(curvature / jnp.outer(scale, scale))
        eigenvalues = jnp.where(eigenvalues > EIGEN_FLOOR * jnp.max(eigenvalues), eigenvalues, 0.0)
        delta = -(vectors @ ((vectors.T @ (s["gradient"] / scale)) / (eigenvalues + s["damping"]))) / scale
        # r.r's decrease under the quadratic model: -(2 J^T r . d + d^T curvature d).
        predicted = -(2.0 * s["gradient"] @ delta + delta @ curvature @ delta)
        return {**s, "trial": s["u"] + delta, "predicted": predicted, "scale2": scale2}

    s = jax.lax.while_loop(proceed, step, state)
    status = jnp.where(s["converged"], 0, jnp.where(jnp.isfinite(s["sum_sq"]), 1, 2))
    return s["u"], status, s["steps"], s["sum_sq"], _curvature(s["normal"], s["gradient"], bend(s["u"]))


def _curvature(normal, gradient, bend_at_u):
    """The curvature of the steps: J^T J + diag(max(J^T r * bend(u), 0))."""
    return normal + jnp.diag(jnp.maximum(gradient * bend_at_u, 0.0))
