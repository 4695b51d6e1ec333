"""Starting points read from the data, and the multi-start candidates built from them.

Measured BRDFs put their specular peak 1e4 times above the diffuse floor, so a generic start is
far from the answer and a local solver can settle on a wrong branch (a lobe that explains the
floor instead of the peak).  Three features of the data give a start near the answer:

- the diffuse level: a low quantile of f away from the specular peak (theta_h > 35 degrees);
- the specular peak's height and width from the theta_h profile at small theta_d (where F and
  G barely change).  The width is read as the profile's half width at half maximum: for GGX,
  D(theta_h) cos^4 theta_h / D(0) = (1 + tan^2 theta_h / alpha^2)^-2 is one half at
  tan^2 theta_h = alpha^2 (sqrt(2) - 1).  Dupuy et al. 2015 read alpha from the second moment
  of the back-scattering lobe; that moment diverges for GGX's heavy tail, the half width does
  not, and it needs no iteration;
- Fresnel's f0 from the theta_d profile at theta_h ~ 0: with Schlick's F the ratio
  r(theta_d) / r(0) - 1, with r = f cos^2 theta_d, is (1 / f0 - 1) (1 - cos theta_d)^5.

Candidates are those estimates mapped onto the model's parameters by name (widths, diffuse
albedos, f0), at several widths around the estimated one and a fixed roughness grid; the
scale parameters of each candidate (kd, ks, ...) are then solved for linearly, in the metric's
linearised weighting, which is exact for the lobes that are affine in their scale.
"""
from __future__ import annotations

import dataclasses
import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import scipy.optimize

from ..geometry import local_geometry
from ..io.samples import Samples
from ..models import LobeSum
from .losses import Metric

# Width-like parameters by name, each as a function of a GGX-equivalent alpha.  The exponents
# use the Blinn-Phong / Beckmann correspondence n = 2 / alpha^2 - 2 (Walter et al. 2007).
WIDTH_FROM_ALPHA = {
    "alpha": lambda a: a,
    "alpha_x": lambda a: a,
    "alpha_y": lambda a: a,
    "m": lambda a: a,
    "roughness": lambda a: np.sqrt(a),
    "n": lambda a: 2.0 / (a * a) - 2.0,
    "nu": lambda a: 2.0 / (a * a) - 2.0,
    "nv": lambda a: 2.0 / (a * a) - 2.0,
}
DIFFUSE_PARAMETERS = ("kd", "rd")
ROUGHNESS_GRID = (0.01, 0.03, 0.1, 0.3)
# Candidate count kept fixed (padded by repetition) so that the batched loss compiles once.
N_CANDIDATES = 12
_AFFINE_RTOL = 1e-6
INTERIOR_MARGIN = 1e-3


@jax.jit
def _evaluate(model: LobeSum, geometry):
    return model.eval(geometry)


@dataclasses.dataclass(frozen=True)
class Features:
    """What a start is read from: levels in 1/sr per channel, alpha as GGX's, f0 Schlick's."""

    diffuse: np.ndarray
    peak: np.ndarray
    alpha: float
    f0: float

    def to_dict(self) -> dict:
        return {"diffuse_level": self.diffuse.tolist(), "peak": self.peak.tolist(),
                "alpha": float(self.alpha), "f0": float(self.f0)}


def _angles(samples: Samples):
    wi, wo = samples.wi, samples.wo
    h = wi + wo
    h = h / np.maximum(np.linalg.norm(h, axis=-1, keepdims=True), 1e-300)
    theta_h = np.arccos(np.clip(h[:, 2], -1.0, 1.0))
    theta_d = np.arccos(np.clip(np.sum(wi * h, axis=-1), -1.0, 1.0))
    return theta_h, theta_d, wi[:, 2], wo[:, 2]


def _weighted_quantile(values, weights, q):
    order = np.argsort(values)
    cumulative = np.cumsum(weights[order])
    return values[order][min(np.searchsorted(cumulative, q * cumulative[-1]), len(values) - 1)]


def estimate_features(samples: Samples) -> Features:
    """The diffuse level, specular peak, GGX width and Schlick f0 of valid, weighted samples."""
    theta_h, theta_d, cos_i, cos_o = _angles(samples)
    y, w = samples.value, samples.weight
    n_channels = y.shape[1]
    off_peak = (theta_h > np.radians(35.0)) & (cos_i > 0.2) & (cos_o > 0.2)
    if off_peak.sum() < 16:
        off_peak = np.ones(len(y), bool)
    diffuse = np.array([_weighted_quantile(y[off_peak, c], w[off_peak], 0.1) for c in range(n_channels)])
    diffuse = np.maximum(diffuse, 0.0)
    specular = np.maximum(y - diffuse, 0.0)
    grey = specular.mean(axis=1)

    near_retro = theta_d < np.radians(30.0)
    if near_retro.sum() < 16:
        near_retro = theta_d < np.radians(60.0)
    # Bins dense near the peak, as the MERL grid's theta_h = 90 deg (k / 90)^2.
    edges = np.radians(90.0) * np.linspace(0.0, 1.0, 46) ** 2
    index = np.clip(np.searchsorted(edges, theta_h[near_retro]) - 1, 0, len(edges) - 2)
    counts = np.bincount(index, minlength=len(edges) - 1)
    sums = np.bincount(index, weights=grey[near_retro], minlength=len(edges) - 1)
    filled = counts > 0
    if not filled.any():
        return Features(diffuse, np.zeros(n_channels), 0.3, 0.5)
    centres = 0.5 * (edges[:-1] + edges[1:])[filled]
    profile = sums[filled] / counts[filled]
    peak_grey = profile[: 2].max()
    first = index == np.flatnonzero(filled)[0]
    peak = specular[near_retro][first].mean(axis=0)
    if peak_grey <= 0.1 * max(diffuse.mean(), 1e-12):
        return Features(diffuse, peak, 0.3, 0.5)
    below = np.flatnonzero(profile < 0.5 * peak_grey)
    if len(below) == 0:
        theta_half = centres[-1]
    elif below[0] == 0:
        theta_half = 0.5 * centres[0]
    else:
        k = below[0]
        a, b = profile[k - 1], profile[k]
        theta_half = centres[k - 1] + (centres[k] - centres[k - 1]) * (a - 0.5 * peak_grey) / max(a - b, 1e-300)
    alpha = float(np.clip(np.tan(min(theta_half, np.radians(80.0))) / np.sqrt(np.sqrt(2.0) - 1.0), 1e-3, 1.0))

    at_peak = theta_h < max(0.5 * theta_half, edges[1])
    f0 = 0.5
    if at_peak.sum() >= 8:
        td = theta_d[at_peak]
        r = grey[at_peak] * np.cos(td) ** 2
        reference = r[td < np.radians(20.0)]
        usable = td < np.radians(80.0)
        if len(reference) and reference.mean() > 0 and usable.sum() >= 4:
            x = (1.0 - np.cos(td[usable])) ** 5
            ratio = r[usable] / reference.mean() - 1.0
            slope = float(np.dot(x, ratio) / max(np.dot(x, x), 1e-300))
            f0 = float(np.clip(1.0 / (1.0 + max(slope, 0.0)), 0.02, 1.0))
    return Features(diffuse, peak, alpha, f0)


def _interior(value, bounds):
    """The value moved just inside its bounds.  A start on a bound is a dead end: the sine and
    exponential transforms have zero slope there, and the solver could never leave it."""
    lo, hi = bounds
    value = np.asarray(value, dtype=float)
    if lo is not None and hi is not None:
        margin = INTERIOR_MARGIN * (hi - lo)
        return np.clip(value, lo + margin, hi - margin)
    if lo is not None:
        return np.maximum(value, lo + INTERIOR_MARGIN * max(float(np.max(value - lo)), 1.0))
    if hi is not None:
        return np.minimum(value, hi - INTERIOR_MARGIN * max(float(np.max(hi - value)), 1.0))
    return value


def _set(model: LobeSum, index: int, name: str, value) -> LobeSum:
    lobe = model.lobes[index]
    current = getattr(lobe, name)
    # Broadcast in numpy: jnp's broadcast and cast compile on first use of each shape.
    new = jnp.asarray(np.broadcast_to(np.asarray(value, dtype=current.dtype), current.shape))
    return eqx.tree_at(lambda m: getattr(m.lobes[index], name), model, new)


def _with_estimates(start: LobeSum, features: Features, alpha: float) -> LobeSum:
    model = start
    diffuse_done = False
    for index, lobe in enumerate(start.lobes):
        rank = sum(1 for other in start.lobes[:index] if type(other) is type(lobe))
        for name, bounds in lobe.bounds.items():
            if name in WIDTH_FROM_ALPHA:
                value = WIDTH_FROM_ALPHA[name](alpha * 0.3**rank)
            elif name in DIFFUSE_PARAMETERS and not diffuse_done:
                value = np.pi * features.diffuse if name in lobe.per_channel else np.pi * features.diffuse.mean()
            elif name == "f0":
                value = features.f0
            else:
                continue
            model = _set(model, index, name, _interior(value, bounds))
        diffuse_done = diffuse_done or any(n in DIFFUSE_PARAMETERS for n in lobe.bounds)
    return model


def _scale_entries(model: LobeSum, geometry):
    """(lobe index, name) of per-channel parameters with lower bound 0 in which f is affine."""
    found = []
    for index, lobe in enumerate(model.lobes):
        for name, (lo, hi) in lobe.bounds.items():
            if name not in lobe.per_channel or lo != 0.0:
                continue
            at = [np.asarray(_evaluate(_set(model, index, name, v), geometry)) for v in (0.0, 0.5, 1.0)]
            curvature = np.abs(at[2] - 2.0 * at[1] + at[0]).max()
            if curvature <= _AFFINE_RTOL * max(np.abs(at[2] - at[0]).max(), 1e-300):
                found.append((index, name))
    return found


def _solve_scales(model: LobeSum, entries, geometry, y, sqrt_weight) -> LobeSum:
    """Bounded linear least squares for the affine scale parameters, channel by channel."""
    zero = model
    for index, name in entries:
        zero = _set(zero, index, name, 0.0)
    base = np.asarray(_evaluate(zero, geometry))
    columns = [np.asarray(_evaluate(_set(zero, index, name, 1.0), geometry)) - base for index, name in entries]
    n_channels = y.shape[1]
    solved = np.zeros((len(entries), n_channels))
    lower = np.array([model.lobes[i].bounds[n][0] for i, n in entries], dtype=float)
    upper = np.array([np.inf if model.lobes[i].bounds[n][1] is None else model.lobes[i].bounds[n][1]
                      for i, n in entries], dtype=float)
    for c in range(n_channels):
        design = np.stack([col[:, c] for col in columns], axis=1) * sqrt_weight[:, c:c + 1]
        rhs = (y[:, c] - base[:, c]) * sqrt_weight[:, c]
        if not np.any(design):
            continue
        solved[:, c] = scipy.optimize.lsq_linear(design, rhs, bounds=(lower, upper)).x
    for k, (index, name) in enumerate(entries):
        model = _set(model, index, name, _interior(solved[k], model.lobes[index].bounds[name]))
    return model


@functools.partial(jax.jit, static_argnums=3)
def _geometry_and_slope(wi, wo, y, metric: Metric):
    """The samples' geometry and the metric's slope d'(y) at the data (one compiled program,
    where eagerly each operation compiled on first use)."""
    geometry = local_geometry(wi, wo)
    prepared = metric.prepare(y, geometry.cos_i)
    _, slope = jax.jvp(lambda f: metric.difference(f, prepared, geometry.cos_i), (y,), (jnp.ones_like(y),))
    return geometry, slope


def candidates(layout, start: LobeSum, scout: Samples, metric: Metric, features: Features,
               keep_start: bool) -> np.ndarray:
    """N_CANDIDATES unconstrained starts (rows): (the start,) the data's estimate at several
    widths and a roughness grid, each with its scale parameters solved for."""
    geometry, slope = _geometry_and_slope(jnp.asarray(scout.wi), jnp.asarray(scout.wo), jnp.asarray(scout.value),
                                          metric)
    # The metric linearised at the data: d(f) ~ d'(y) (f - y), so weights w d'(y)^2.
    sqrt_weight = np.sqrt(scout.weight)[:, None] * np.abs(np.asarray(slope))
    y = scout.value

    has_width = any(name in WIDTH_FROM_ALPHA for lobe in start.lobes for name in lobe.bounds)
    widths = [features.alpha * f for f in (1.0, 1.0 / 3.0, 3.0)] + list(ROUGHNESS_GRID) if has_width else [features.alpha]
    widths = sorted({float(np.clip(a, 1e-3, 1.0)) for a in widths}, key=lambda a: abs(np.log(a / features.alpha)))
    entries = _scale_entries(_with_estimates(start, features, widths[0]), geometry)
    models = [start] if keep_start else []
    for alpha in widths:
        estimate = _with_estimates(start, features, alpha)
        models.append(_solve_scales(estimate, entries, geometry, y, sqrt_weight) if entries else estimate)
    if not keep_start:
        models.append(start)
    us = [np.asarray(layout.compiled_to_unconstrained(m)) for m in models[:N_CANDIDATES]]
    us += [us[-1]] * (N_CANDIDATES - len(us))
    return np.stack(us)
