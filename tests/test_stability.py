"""Hard cases at the level of what a fit computes, and fits of data no material would give.

tests/test_models.py checks every lobe's values and parameter gradients on a hard-case grid of
directions, at the corners of its bounds box and over the alpha sweep.  Here the same kind of
cases go through the rest of the fit's arithmetic: the parameter transforms
(fitbrdf.fit.transforms.Layout), including the sine transform's exact bounds, and every
metric, differentiated with respect to the unconstrained vector the solver moves, in float32
and float64, against data from 1e-3 to 1e4 with zeros.  Then whole fits: extreme, zero and
single-channel data, a solve stopped early, and data that overflow float32.

Compiles dominate the running time, so the loss of every lobe is one jitted program per dtype,
and the fits share their compiles (same model, metric, options and sample count bucket).
"""
from functools import lru_cache

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fitbrdf.errors import DataError, FitbrdfError
from fitbrdf.fit import METRICS, fit, metric_error
from fitbrdf.fit.transforms import Layout
from fitbrdf.geometry import local_geometry
from fitbrdf.io import Samples, half_diff_grid
from fitbrdf.models import LOBES, make_model
from fitbrdf.models.base import is_scale_parameter
from fitbrdf.synthetic import synthesize

C = 3
GRID = (16, 8, 8)
DTYPES = {"float64": jnp.float64, "float32": jnp.float32}
HARD_THETA_DEG = (0.0, 1e-6, 60.0, 89.9, 89.99, 90.0)
HARD_PHI_DEG = (0.0, 90.0, 180.0, 237.5)
ALPHAS = (1e-4, 1e-3, 1e-2, 0.1, 1.0)
# An unbounded side is tried at 1e4 (or 1e4 times the start, if larger): the top of the data.
LARGE = 1e4


def _unit(theta, phi):
    return np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)], axis=-1)


def _pairs():
    """(wi, wo, weight): the grid's bins above the horizon, and every pair of hard directions
    (normal, 1e-6 degrees off it, and 89.9, 89.99 and exactly 90 degrees at four azimuths)."""
    wi, wo, weight, above = half_diff_grid(*GRID)
    t, p = np.meshgrid(np.deg2rad(HARD_THETA_DEG), np.deg2rad(HARD_PHI_DEG), indexing="ij")
    dirs = _unit(t.ravel(), p.ravel())
    hard_wi, hard_wo = np.repeat(dirs, len(dirs), axis=0), np.tile(dirs, (len(dirs), 1))
    hard_weight = np.full(len(hard_wi), np.median(weight[above]))
    return (np.concatenate([wi[above], hard_wi]), np.concatenate([wo[above], hard_wo]),
            np.concatenate([weight[above], hard_weight]))


def log_uniform(n, seed, zeros=0.0):
    """Values log-uniform over seven decades (1e-3 to 1e4), a fraction `zeros` of them 0."""
    rng = np.random.default_rng(seed)
    return np.where(rng.random((n, C)) < zeros, 0.0, 10.0 ** rng.uniform(-3.0, 4.0, (n, C)))


WI, WO, WEIGHT = _pairs()
VALUE = log_uniform(len(WI), seed=8, zeros=0.2)


def _side(cls, name, side):
    lo, hi = cls.bounds[name]
    big = max(LARGE, LARGE * abs(cls.generic_start[name]))
    if side == "lower":
        return lo if lo is not None else -big
    return hi if hi is not None else big


@lru_cache(maxsize=None)
def parameter_sets(name):
    """(label, unconstrained vector) pairs for one lobe.

    The start; every parameter at its lower and at its upper bound, alone and all together;
    each scale parameter (alpha, exponents) swept over its decades, alpha from 1e-4 to 1.
    Layout.to_unconstrained keeps a bounded value 1e-9 inside its bounds, where the sine
    transform is still steep; the sine reaches the bound itself at u = -+pi/2, where its
    slope is zero, so the all-lower and all-upper sets are also tried there exactly.
    """
    cls = LOBES[name]
    start = dict(cls.generic_start)
    physical = [("start", start)]
    for side in ("lower", "upper"):
        physical.append((f"all {side}", {p: _side(cls, p, side) for p in cls.bounds}))
        physical += [(f"{p} {side}", {**start, p: _side(cls, p, side)}) for p in cls.bounds]
    for p, bounds in cls.bounds.items():
        if is_scale_parameter(bounds):
            sweep = ALPHAS if bounds == (1e-4, 1.0) else np.geomspace(*bounds, 5)
            physical += [(f"{p} = {v:g}", {**start, p: float(v)}) for v in sweep]
    sets = []
    for label, values in physical:
        model = make_model(name, {f"{name}.{p}": v for p, v in values.items()}, n_channels=C)
        sets.append((label, np.asarray(Layout.of(model).to_unconstrained(model))))
    layout = Layout.of(make_model(name, n_channels=C))
    for side, u_bound in (("lower", -np.pi / 2), ("upper", np.pi / 2)):
        u = dict(sets)[f"all {side}"].copy()
        for e in layout.entries:
            if e.lower is not None and e.upper is not None:
                u[e.start:e.start + e.size] = u_bound
        sets.append((f"all {side}, sine at its bound", u))
    return sets


def _total_error(layout, u, geometry, value, weight):
    # Summed over the metrics: one non-finite metric, value or gradient, makes the sum so.
    f = layout.to_model(u).eval(geometry)
    return sum(metric_error(m, f, value, geometry.cos_i, weight) for m in METRICS.values())


# These programs run once, on a thousand pairs: compiling is nearly all of their cost, and
# without LLVM's optimisations and XLA's fusion emitters it is a third (measured 6 s of CPU
# instead of 18 for all lobes).
FAST_COMPILE = {"xla_backend_optimization_level": 0, "xla_cpu_use_fusion_emitters": False}


@lru_cache(maxsize=None)
def loss_and_derivatives(dtype_name):
    """lobe -> (loss (S,), derivative (S,)) over the lobe's S parameter sets.

    The derivative is forward mode, as the fit's Jacobian (jax.jacfwd, and optimistix's
    linearisation) is, along a random direction v in u: J v is non-finite wherever a column
    of J is (a NaN or inf in one column survives any sum with finite ones), so one product
    does the work of the P columns.  Reverse mode is what tests/test_models.py checks.

    Every lobe goes into one program per dtype, compiled once.  float32 runs with x64
    switched off, as a float32 fit must: with it on, the transforms' numpy constants
    promote the model to float64.
    """
    dtype = DTYPES[dtype_name]
    layouts = {name: Layout.of(make_model(name, n_channels=C)) for name in LOBES}

    def every_lobe(us, directions, wi, wo, value, weight):
        geometry = local_geometry(wi, wo)
        out = {}
        for name, layout in layouts.items():
            def loss(u, layout=layout):
                return _total_error(layout, u, geometry, value, weight)

            out[name] = jax.vmap(lambda u, v, loss=loss: jax.jvp(loss, (u,), (v,)))(us[name], directions[name])
        return out

    rng = np.random.default_rng(9)
    us = {name: np.stack([u for _, u in parameter_sets(name)]) for name in LOBES}
    directions = {name: rng.standard_normal(u.shape) for name, u in us.items()}
    with jax.enable_x64(dtype_name == "float64"):
        args = jax.tree.map(lambda a: jnp.asarray(a, dtype), (us, directions, WI, WO, VALUE, WEIGHT))
        lowered = jax.jit(every_lobe).lower(*args)
        try:
            compiled = lowered.compile(compiler_options=FAST_COMPILE)
        except jax.errors.JaxRuntimeError:  # an XLA that no longer has these options
            compiled = lowered.compile()
        return jax.tree.map(np.asarray, compiled(*args))


def _each_metric(name, u, dtype_name):
    """Every metric's error at one parameter set, to name the culprit in a failure message."""
    dtype = DTYPES[dtype_name]
    with jax.enable_x64(dtype_name == "float64"):
        layout = Layout.of(make_model(name, n_channels=C))
        geometry = local_geometry(jnp.asarray(WI, dtype), jnp.asarray(WO, dtype))
        f = layout.to_model(jnp.asarray(u, dtype)).eval(geometry)
        return {m: float(metric_error(metric, f, jnp.asarray(VALUE, dtype), geometry.cos_i, jnp.asarray(WEIGHT, dtype)))
                for m, metric in METRICS.items()}


@pytest.mark.parametrize("dtype_name", list(DTYPES))
@pytest.mark.parametrize("name", sorted(LOBES))
def test_losses_and_derivatives_are_finite_at_the_bounds(name, dtype_name):
    losses, derivatives = loss_and_derivatives(dtype_name)[name]
    assert losses.dtype == derivatives.dtype == DTYPES[dtype_name]
    for what, array in (("loss", losses), ("d loss / du", derivatives)):
        bad = np.flatnonzero(~np.isfinite(array))
        if bad.size:
            label, u = parameter_sets(name)[bad[0]]
            params = Layout.of(make_model(name, n_channels=C)).to_model(jnp.asarray(u)).params()
            raise AssertionError(f"{name} {dtype_name}: {what} is {array[bad[0]]} at parameter set '{label}' "
                                 f"{params}; metrics there: {_each_metric(name, u, dtype_name)}")
    assert np.all(losses > 0)  # the data are no lobe's values: every set is a real comparison


def test_parameter_sets_reach_the_bounds_exactly():
    """The sine sets do put bounded parameters on their bounds (to rounding, for log-space
    widths), which Layout.to_unconstrained never does."""
    layout = Layout.of(make_model("ggx", n_channels=C))
    sets = dict(parameter_sets("ggx"))
    low = layout.to_model(jnp.asarray(sets["all lower, sine at its bound"])).params()
    high = layout.to_model(jnp.asarray(sets["all upper, sine at its bound"])).params()
    assert low["ggx.f0"] == 0.0 and high["ggx.f0"] == 1.0
    np.testing.assert_allclose([low["ggx.alpha"], high["ggx.alpha"]], [1e-4, 1.0], rtol=1e-14)
    np.testing.assert_allclose(high["ggx.ks"], LARGE, rtol=1e-12)
    assert "alpha = 0.0001" in sets and "alpha = 1" in sets


# --------------------------------------------------------------------------- whole fits

def grid_samples(value, channels=("R", "G", "B")):
    wi, wo, weight, above = half_diff_grid(*GRID)
    return Samples(wi[above], wo[above], np.asarray(value, dtype=float), weight[above],
                   np.ones(int(above.sum()), bool), channels=channels, source="hard-case data")


N_GRID = int(half_diff_grid(*GRID)[3].sum())
SHARP = {"ggx.ks": 0.1, "ggx.alpha": 0.01, "ggx.f0": 1.0, "lambert.kd": 0.003}


def sharp_values():
    """A sharp GGX over a dark diffuse floor on a coarse grid: 1e-3 to 8e3 / sr."""
    return synthesize(make_model("ggx+lambert", SHARP, n_channels=C), GRID).value.copy()


def assert_sound(result):
    """Finite parameters and metrics, and a status that says what happened."""
    for key, value in result.params().items():
        assert np.all(np.isfinite(value)), (key, value, result.status)
    assert all(np.isfinite(v) for v in result.metrics.values()), result.metrics
    assert isinstance(result.status, str) and result.status
    assert result.converged == (result.status == "successful")
    assert result.to_dict()["status"] == result.status


FIT_DATA = {
    "seven decades": sharp_values,
    "seven decades, no structure": lambda: log_uniform(N_GRID, seed=1),
    "zeros": lambda: np.where(np.random.default_rng(2).random((N_GRID, C)) < 0.3, 0.0, sharp_values()),
    "all zero": lambda: np.zeros((N_GRID, C)),
}


@pytest.mark.parametrize("case", FIT_DATA)
def test_fits_of_extreme_data_are_finite(case):
    value = FIT_DATA[case]()
    assert np.all(np.isfinite(value)) and value.min() >= 0
    # The energy stage acts on all but the zeros; one case is enough to show it stays finite.
    energy = case == "seven decades, no structure"
    assert_sound(fit(grid_samples(value), "ggx+lambert", "log", preset="exact", energy=energy))


def test_single_channel_fit_is_finite():
    wi, wo, _, above = half_diff_grid(*GRID)
    grey = np.asarray(make_model("ggx+lambert", SHARP, n_channels=1)(wi[above], wo[above]))
    result = fit(grid_samples(grey, channels=("Y",)), "ggx+lambert", "log", preset="exact")
    assert_sound(result)
    assert len(result.params()["ggx.ks"]) == 1 and result.channels == ("Y",)


@pytest.mark.parametrize("scale", [1.0, 1e30])
def test_a_failed_float32_solve_reports_its_status_and_a_finite_iterate(scale):
    """A float32 l2cos solve stopped after one step: not converged, and says so, with finite
    parameters.  With data of 1e30 (finite in float32, but not their squares) the fit must
    do the same, or refuse the data with a FitbrdfError; never raise anything else."""
    samples = grid_samples(log_uniform(N_GRID, seed=3) * scale)
    with jax.enable_x64(False):
        try:
            # Without the energy stage, whose float32 penalty solve would compile for half a
            # minute; the energy stage's own stability is in test_fits_of_extreme_data_are_finite.
            result = fit(samples, "ggx+lambert", "l2cos", preset="exact", max_steps=1, energy=False)
        except FitbrdfError as error:
            assert scale > 1 and str(error).startswith("hard-case data: ")
            return
    assert result.status != "successful" and not result.converged
    for key, value in result.params().items():
        assert np.all(np.isfinite(value)), (key, value)
    if scale == 1:
        assert_sound(result)


@pytest.mark.parametrize("change, fragment", [
    (lambda s: s.value.__setitem__((3, 1), np.nan), "1 valid samples hold NaN or inf values"),
    (lambda s: s.value.__setitem__((5, 0), np.inf), "1 valid samples hold NaN or inf values"),
    (lambda s: s.wi.__setitem__((2, 0), np.nan), "wi holds non-finite values"),
    (lambda s: s.weight.__setitem__(4, np.inf), "weights must be finite and non-negative"),
])
def test_non_finite_data_are_refused_before_fitting(change, fragment):
    samples = grid_samples(sharp_values())
    change(samples)
    with pytest.raises(FitbrdfError, match="hard-case data: ") as caught:
        fit(samples, "ggx+lambert", "log", preset="exact")
    assert fragment in str(caught.value)


def test_non_finite_user_weights_are_refused_before_fitting():
    samples = grid_samples(sharp_values())
    weights = np.ones(samples.n)
    weights[7] = np.nan
    with pytest.raises(DataError, match="hard-case data: weights must be finite"):
        fit(samples, "ggx+lambert", "log", preset="exact", weights=weights)
