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


def _log_transform(f, cos_i):
    return jnp.log1p(jnp.maximum(f * cos_i[..., None], 0.0))


def _cosine_transform(f, cos_i):
    return f * cos_i[..., None]


def _cube_root_transform(f, cos_i):
    x = jnp.maximum(f * cos_i[..., None], 0.0)
    above = x > _CBRT_KNEE
    # exp(log(x) / 3) rather than cbrt: a third of the time on the CPU (XLA's cbrt is scalar),
    # equal to a few ulp.
    root = jnp.exp(jnp.log(jnp.where(above, x, _CBRT_KNEE)) / 3.0)
    return jnp.where(above, root, x * _CBRT_KNEE ** (-2.0 / 3.0))


def _relative_prepare(y, cos_i):
    return {"y": y, "inverse": 1.0 / (jnp.maximum(y, 0.0) + RELATIVE_FLOOR)}


def _relative_difference(f, prepared, cos_i):
    return (f - prepared["y"]) * prepared["inverse"]


METRICS: dict[str, Metric] = {
    "log": _transform_metric(
        "log", _log_transform,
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
