"""fitbrdf.fit.lm, the Levenberg-Marquardt solver, against answers known independently of it."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fitbrdf import LOBES, make_model
from fitbrdf.fit import Layout, lm
from fitbrdf.fit.transforms import _forward


def _flat(u):
    return jnp.zeros_like(u)


def _solve(residuals, u0, bend=_flat, max_steps=100):
    normal_at = jax.jit(lambda u: lm.normal_equations(lambda v, block: residuals(v), u, jnp.zeros((1, 1))))
    u, status, steps, sum_sq, normal = jax.jit(
        lambda u: lm.solve(normal_at, bend, u, max_steps, 1e-14, 1e-15))(jnp.asarray(u0, float))
    return np.asarray(u), lm.STATUS_NAMES[int(status)], int(steps), float(sum_sq), np.asarray(normal)


def test_linear_least_squares_is_numpys_solution():
    rng = np.random.default_rng(3)
    design, target = rng.normal(size=(40, 4)), rng.normal(size=40)
    u, status, _, sum_sq, normal = _solve(lambda v: jnp.asarray(design) @ v - jnp.asarray(target), np.zeros(4))
    expected, residual, *_ = np.linalg.lstsq(design, target, rcond=None)
    assert status == "successful"
    np.testing.assert_allclose(u, expected, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(sum_sq, residual[0], rtol=1e-10)
    np.testing.assert_allclose(normal, design.T @ design, rtol=1e-12)


def test_rosenbrock_valley_reaches_its_minimum():
    # r = (10 (y - x^2), 1 - x): the minimum r.r = 0 is at (1, 1), along a curved valley.
    u, status, steps, sum_sq, _ = _solve(lambda v: jnp.stack([10.0 * (v[1] - v[0] ** 2), 1.0 - v[0]]),
                                         [-1.2, 1.0])
    assert status == "successful" and steps < 100
    np.testing.assert_allclose(u, [1.0, 1.0], atol=1e-7)
    assert sum_sq < 1e-14


def test_optimum_on_a_bound_of_the_sine_map_is_reached():
    # x = (1 + sin u) / 2 in [0, 1] fitted to data that want x = 2: the optimum is the bound x = 1,
    # where dx/du = 0 and J^T J has nothing; the map's own curvature (bend) holds it there
    # (measured: 5 steps with it, 13 without).
    lo, hi = 0.0, 1.0
    layout_bend = lambda v: jnp.where(jnp.cos(v) != 0, -jnp.tan(v), 0.0)  # noqa: E731
    residuals = lambda v: jnp.array([_forward(v[0], lo, hi) - 2.0, 0.1 * (_forward(v[0], lo, hi) - 2.0)])  # noqa: E731
    u, status, steps, _, _ = _solve(residuals, [0.3], bend=layout_bend)
    assert status == "successful" and steps <= 8
    np.testing.assert_allclose(_forward(u[0], lo, hi), 1.0, atol=1e-9)


def test_the_normal_equations_are_traced_once_and_evaluated_at_the_start_first():
    # One copy of normal_at in the compiled program (the energy stage's holds the penalty's
    # derivatives through the albedo quadrature); with no step allowed, the solve returns the
    # start and its r.r, and a start whose residuals are not finite stops there.
    residuals = lambda v: jnp.stack([10.0 * (v[1] - v[0] ** 2), 1.0 - v[0]])  # noqa: E731
    traced = []

    def normal_at(u):
        traced.append(u)
        return lm.normal_equations(lambda v, block: residuals(v), u, jnp.zeros((1, 1)))

    jax.jit(lambda u: lm.solve(normal_at, _flat, u, 100, 1e-14, 1e-15)).trace(jnp.zeros(2))
    assert len(traced) == 1
    u, status, steps, sum_sq, _ = _solve(residuals, [-1.2, 1.0], max_steps=0)
    assert (u.tolist(), status, steps) == ([-1.2, 1.0], "nonlinear_max_steps_reached", 0)
    assert sum_sq == pytest.approx(100.0 * (1.0 - 1.44) ** 2 + 2.2**2, rel=1e-14)
    u, status, steps, _, _ = _solve(lambda v: residuals(v) / (v[0] + 1.2), [-1.2, 1.0])
    assert (u.tolist(), status, steps) == ([-1.2, 1.0], "nonfinite", 0)


def test_blocks_sum_to_the_whole():
    rng = np.random.default_rng(5)
    x = jnp.asarray(rng.uniform(0.0, 2.0, size=(3 * lm.BLOCK,)))
    y = jnp.asarray(np.exp(-1.3 * np.asarray(x)) + 0.01 * rng.normal(size=x.shape))

    def residuals(v, block):
        xs, ys = block
        return v[0] * jnp.exp(-v[1] * xs) - ys

    u = jnp.array([0.8, 1.1])
    blocked = lm.normal_equations(residuals, u, (x, y))
    jac = jax.jacfwd(lambda v: residuals(v, (x, y)))(u)
    r = residuals(u, (x, y))
    for got, expected in zip(blocked, (r @ r, jac.T @ r, jac.T @ jac)):
        np.testing.assert_allclose(got, expected, rtol=1e-12)


@pytest.mark.parametrize("name", sorted(LOBES))
def test_bend_is_the_maps_second_over_first_derivative(name):
    layout = Layout.of(make_model(f"{name}+lambert", n_channels=3))
    u = jnp.asarray(np.random.default_rng(len(name)).uniform(-1.4, 1.4, layout.size))
    parts = []
    for e in layout.entries:
        piece = u[e.start:e.start + e.size]
        first = jax.vmap(jax.grad(e.physical))(piece)
        second = jax.vmap(jax.grad(jax.grad(e.physical)))(piece)
        parts.append(np.where(first != 0, second / np.where(first != 0, first, 1.0), 0.0))
    np.testing.assert_allclose(layout.bend(u), np.concatenate(parts), rtol=1e-10, atol=1e-12)
