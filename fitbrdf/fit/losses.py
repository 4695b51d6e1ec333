"""Error metrics between a model and data, as a registry.

Each metric turns model values f and data values y (both (N, C), in 1/sr) into per-sample
differences d(f, y) and integrates their square with the sample measure (weights in sr^2):

    error = sqrt( sum_s w_s sum_c d_sc^2 / (C sum_s w_s) )

i.e. the RMS difference over the (wi, wo) measure and the channels.  Because it is a weighted
sum of squares, every metric is also a least-squares residual vector, which is how the fit
uses it.  User weights and the 80-degree cut of Ngan et al. act on the measure w (see
`fitbrdf.fit.fit`), so they apply to every metric alike.

A metric is split into `prepare(y, cos_i)`, computed once per data set, and
`difference(f, prepared, cos_i)`, computed at every solver step.
"""
from __future__ import annotations

import dataclasses
from collections.abc import Callable

import jax
import jax.numpy as jnp

from ..errors import UnknownNameError

# Relative differences are taken against y + RELATIVE_FLOOR (in 1/sr), so that samples whose
# measured value is zero (common at grazing angles) do not divide by zero; 1e-3 / sr is well
# below the diffuse level of the darkest measured materials (about 5e-3 / sr).
RELATIVE_FLOOR = 1e-3
# The cube root is linear below this radiance: d/dx x^(1/3) is infinite at 0, and model values
# are exactly 0 below the horizon, where the gradient would be inf * 0 = NaN.
_CBRT_KNEE = 1e-9


@dataclasses.dataclass(frozen=True)
class Metric:
    name: str
    prepare: Callable  # (y (N, C), cos_i (N,)) -> pytree of (N, C) arrays
    difference: Callable  # (f (N, C), prepared, cos_i (N,)) -> (N, C)
    description: str
    reference: str


def _transform_metric(name, transform, description, reference) -> Metric:
    return Metric(name, transform, lambda f, prepared, cos_i: transform(f, cos_i) - prepared, description, reference)


def _log_prepare(y, cos_i):
    return 1.0 + jnp.maximum(y * cos_i[..., None], 0.0)


def _log_difference(f, one_plus_y, cos_i):
    # ln(1 + x) - ln(1 + y) as the logarithm of a ratio: a fit takes one logarithm per sample
    # and step either way, but the data are prepared without one, and XLA's float64 log of
    # the ratio ran in 0.7 of log1p's time on the CPU (3.3 million values).  Its rounding error
    # is absolute (a few 1e-16), as the metric's difference is; log1p's precision near 0 only
    # mattered against a difference that small.  Identical values give exactly 0.
    return jnp.log((1.0 + jnp.maximum(f * cos_i[..., None], 0.0)) / one_plus_y)


def _cosine_transform(f, cos_i):
    return f * cos_i[..., None]


# The cube root's float32 seed works on float64's x scaled into float32's range: past each
# threshold, x is multiplied by the factor, and the root by the cube root of its inverse.
_CBRT_BANDS = tuple((10.0 ** (60 * k - 30), 10.0 ** (-60 * k), 10.0 ** (20 * k)) for k in range(1, 6))


def _cube_root_transform(f, cos_i):
    x = jnp.maximum(f * cos_i[..., None], 0.0)
    above = x > _CBRT_KNEE
    z, unscale = jnp.where(above, x, _CBRT_KNEE), 1.0
    if x.dtype == jnp.float64:
        scale, unscale = jnp.ones_like(x), jnp.ones_like(x)
        for threshold, factor, inverse_root in _CBRT_BANDS:
            band = z > threshold
            scale, unscale = jnp.where(band, factor, scale), jnp.where(band, inverse_root, unscale)
        z = z * scale
    # A float32 root (7 digits) refined by one Halley step, whose error is the cube of its
    # start's: within 8e-16 of the root (relative) over float64's range, in half the time of float64's
    # exp(log(z) / 3) on the CPU (XLA's cbrt is slower still); the seed is held constant
    # under differentiation, where Halley's step has the root's derivative to its accuracy.
    seed = jax.lax.stop_gradient(jnp.exp(jnp.log(z.astype(jnp.float32)) / 3.0).astype(x.dtype))
    cube = seed * seed * seed
    root = seed * (cube + 2.0 * z) / (2.0 * cube + z) * unscale
    return jnp.where(above, root, x * _CBRT_KNEE ** (-2.0 / 3.0))


def _relative_prepare(y, cos_i):
    return {"y": y, "inverse": 1.0 / (jnp.maximum(y, 0.0) + RELATIVE_FLOOR)}


def _relative_difference(f, prepared, cos_i):
    return (f - prepared["y"]) * prepared["inverse"]


METRICS: dict[str, Metric] = {
    "log": Metric(
        "log", _log_prepare, _log_difference,
        "ln(1 + f cos theta_i): robust to the dynamic range of specular peaks",
        "Low et al. 2012",
    ),
    "l2cos": _transform_metric(
        "l2cos", _cosine_transform,
        "f cos theta_i: cosine-weighted L2, the reflected radiance under unit irradiance "
        "(Ngan et al. also cut theta_i, theta_o > 80 degrees: fit(..., cut_angle=80))",
        "Ngan et al. 2005",
    ),
    "cbrt": _transform_metric(
        "cbrt", _cube_root_transform,
        "(f cos theta_i)^(1/3): compresses peaks less than the log, more than L2",
        "Ngan et al. 2005 (perceptual variant); Bagher et al. 2012",
    ),
    "relative": Metric(
        "relative", _relative_prepare, _relative_difference,
        f"(f - y) / (y + {RELATIVE_FLOOR:g}/sr): relative L2, every sample counts alike",
        "relative error, as in Bagher et al. 2012",
    ),
}
METRIC_ALIASES = {
    "l2": "l2cos", "cosine": "l2cos", "cos-l2": "l2cos", "ngan": "l2cos", "ln": "log",
    "cube-root": "cbrt", "cuberoot": "cbrt", "rel": "relative", "relative-l2": "relative", "rel-l2": "relative",
}


def get_metric(name: str) -> Metric:
    key = METRIC_ALIASES.get(name.strip().lower(), name.strip().lower())
    if key not in METRICS:
        names = ", ".join(sorted(METRICS) + sorted(f"{a} (= {m})" for a, m in METRIC_ALIASES.items()))
        raise UnknownNameError(f"unknown metric {name!r}; valid metrics: {names}")
    return METRICS[key]


def residual_scale(weight, n_channels):
    """sqrt(w / (C sum w)): multiplying differences by this makes sum(r^2) the squared error."""
    return jnp.sqrt(weight / (n_channels * jnp.sum(weight)))


def metric_error(metric: Metric, f_model, f_data, cos_i, weight):
    """The metric's error of f_model against f_data (both (N, C)) under the sample measure."""
    scale = residual_scale(weight, f_data.shape[-1])[:, None]
    diff = scale * metric.difference(f_model, metric.prepare(f_data, cos_i), cos_i)
    return jnp.sqrt(jnp.sum(diff * diff))
