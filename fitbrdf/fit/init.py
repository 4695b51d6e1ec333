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
import sys
import threading

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..cache import Program, program
from ..io.samples import Samples
from ..models import LobeSum
from .losses import METRICS, Metric
from .transforms import Layout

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
# The estimate's width, a third and three times it, and the grid's.
WIDTH_FACTORS = (1.0, 1.0 / 3.0, 3.0)
MAX_WIDTHS = len(WIDTH_FACTORS) + len(ROUGHNESS_GRID)
# Candidate count kept fixed (padded by repetition) so that the batched loss compiles once.
N_CANDIDATES = 12
_AFFINE_RTOL = 1e-6
# A scale solve's design whose QR has a diagonal entry below this of its largest is rank
# deficient there (`_solve_scales`).
_RANK_RTOL = 1e-10
INTERIOR_MARGIN = 1e-3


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
    total = wi + wo
    length = np.sqrt(np.einsum("ij,ij->i", total, total))
    # For unit wi and wo, wi . h = |wi + wo| / 2 (fitbrdf.geometry.LocalGeometry).
    theta_h = np.arccos(np.clip(total[:, 2] / np.maximum(length, 1e-300), -1.0, 1.0))
    theta_d = np.arccos(np.clip(0.5 * length, -1.0, 1.0))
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


# Candidates are built as flat physical vectors (Layout.physical_vector) in numpy and
# evaluated in batches: built one model at a time, with a compiled evaluation each, the
# candidates of a Lambert+GGX fit took 25 ms, most of it in Python.

@functools.lru_cache(maxsize=64)
def _batched_eval(layout: Layout):
    """f (B, N, C) of physical vectors (B, P) at a geometry, compiled once per layout."""
    return Program(jax.vmap(lambda x, geometry: layout.from_physical(x).eval(geometry), in_axes=(0, None)),
                   ("batched eval", layout))


@functools.lru_cache(maxsize=64)
def _batched_unconstrained(layout: Layout):
    return Program(jax.vmap(layout.unconstrained_of_physical), ("batched unconstrained", layout))


def _with_value(x: np.ndarray, entry, value) -> np.ndarray:
    """x with entry's elements set to value (broadcast to the entry's shape)."""
    x = x.copy()
    x[entry.start:entry.start + entry.size] = np.broadcast_to(np.asarray(value, float), entry.shape).ravel()
    return x


def _with_estimates(layout: Layout, start: LobeSum, features: Features, alpha: float) -> np.ndarray:
    """The start's physical vector with its widths (at GGX-equivalent alpha, each further lobe
    of a kind 0.3 times narrower), the first diffuse lobe's albedo and f0 read from the data."""
    x = layout.physical_vector(start)
    diffuse_lobe = next((index for index, lobe in enumerate(start.lobes)
                         if any(name in DIFFUSE_PARAMETERS for name in lobe.bounds)), None)
    for entry in layout.entries:
        index = layout.labels.index(entry.label)
        lobe = start.lobes[index]
        rank = sum(1 for other in start.lobes[:index] if type(other) is type(lobe))
        if entry.name in WIDTH_FROM_ALPHA:
            value = WIDTH_FROM_ALPHA[entry.name](alpha * 0.3**rank)
        elif entry.name in DIFFUSE_PARAMETERS and index == diffuse_lobe:
            value = np.pi * features.diffuse if entry.name in lobe.per_channel else np.pi * features.diffuse.mean()
        elif entry.name == "f0":
            value = features.f0
        else:
            continue
        x = _with_value(x, entry, _interior(value, (entry.lower, entry.upper)))
    return x


def _affine_scales(layout: Layout, x: np.ndarray, geometry) -> list:
    """The entries of per-channel parameters with lower bound 0 in which f is affine at x."""
    maybe = [e for e in layout.entries
             if e.lower == 0.0 and e.name in layout.lobe_classes[layout.labels.index(e.label)].per_channel]
    if not maybe:
        return []
    probes = np.stack([_with_value(x, e, v) for e in maybe for v in (0.0, 0.5, 1.0)])
    at = np.asarray(_batched_eval(layout)(jnp.asarray(probes), geometry)).reshape((len(maybe), 3) + (-1,))
    curvature = np.abs(at[:, 2] - 2.0 * at[:, 1] + at[:, 0]).max(axis=1)
    span = np.maximum(np.abs(at[:, 2] - at[:, 0]).max(axis=1), 1e-300)
    return [e for e, c, d in zip(maybe, curvature, span) if c <= _AFFINE_RTOL * d]


def _scale_entries(model: LobeSum, geometry) -> list:
    """The parameters the energy bound's projection divides (constraints.ScaleEntry), one per
    lobe at most: per-channel, with lower bound 0, the lobe affine in it along a ray of
    distinct channel values (`_scale_entry`); a linear one where the lobe has one, else one
    with an offset (what the lobe tends to as it tends to 0).
    Ashikhmin-Shirley's rs (Schlick's F0) has an offset; its diffuse term goes as rd (1 - rs),
    and rd is linear; Disney's base_color has an offset and is coupled (its tints divide it by
    its luminance).  Divided as if their lobes were linear in them, they left fits over the
    bound (real felt 1.024, malachite 1.09)."""
    entries = []
    for index, lobe in enumerate(model.lobes):
        tested = [_scale_entry(lobe, index, name, geometry) for name, (lo, _) in lobe.bounds.items()
                  if lo == 0.0 and name in lobe.per_channel]
        tested = [entry for entry in tested if entry is not None]
        linear = [entry for entry in tested if not entry.offset]
        if tested:
            entries.append((linear or tested)[0])
    return entries


def _scale_entry(lobe, index: int, name: str, geometry):
    """The ScaleEntry of the lobe's parameter `name`, or None where the lobe is not affine in
    it along a ray of distinct channel values: tested at the lobe's other values and at the
    middle of their bounds, where a term they switch off at the first (Disney's tints at 0)
    is on."""
    from .constraints import ScaleEntry

    current = getattr(lobe, name)
    ray = jnp.linspace(1.0, 0.6, current.shape[-1], dtype=current.dtype)
    moved = 0.5 * ray.at[0].set(0.2)
    middle = lobe
    for other, (lo, hi) in lobe.bounds.items():
        if other != name and lo is not None and hi is not None and np.isfinite(lo) and np.isfinite(hi):
            middle = eqx.tree_at(lambda m, o=other: getattr(m, o), middle,
                                 jnp.full_like(getattr(lobe, other), 0.5 * (lo + hi)))
    offset = coupled = False
    for probed in (lobe, middle):
        def values(value, probed=probed):
            return np.asarray(_lobe_values(eqx.tree_at(lambda m: getattr(m, name), probed, value), geometry))

        # Not at 0, where a lobe may switch (Disney's tints divide by a luminance of 0).
        quarter, half, three_quarters = (values(t * ray) for t in (0.25, 0.5, 0.75))
        tolerance = _AFFINE_RTOL * max(np.abs(half).max(), np.finfo(float).tiny)
        if np.abs(half - 0.5 * (quarter + three_quarters)).max() > tolerance:
            return None
        offset |= bool(np.abs(2.0 * quarter - half).max() > tolerance)
        coupled |= bool(current.shape[-1] > 1 and np.abs(values(moved)[:, 1:] - half[:, 1:]).max() > tolerance)
    return ScaleEntry(index, name, offset=offset, coupled=coupled)


@program("lobe values")
def _lobe_values(lobe, geometry):
    return lobe.eval(geometry)


_IMPORTING_AHEAD = threading.Lock()


def import_scale_solver_ahead() -> None:
    """Start importing scipy.optimize, which the scale solve needs (`_solve_scales`), on a
    thread of its own, once per process.  The import took 0.5-0.9 s of every `fitbrdf fit`
    process on the 2-core CPU, most of it while the main thread read the file and loaded or
    compiled the first programs without the GIL: a cached `fitbrdf fit` of a MERL file took
    7.22 s against 7.79 s (means of five pairs, docs/benchmarks.md).  The scale solve waits
    for it on the module's import lock."""
    if "scipy.optimize" in sys.modules or not _IMPORTING_AHEAD.acquire(blocking=False):
        return

    def import_quietly():
        try:
            import scipy.optimize  # noqa: F401
        except Exception:  # noqa: BLE001 - the scale solve's own import reports it
            pass

    threading.Thread(target=import_quietly, name="fitbrdf-import", daemon=True).start()


def _solve_scales(layout: Layout, estimates: np.ndarray, entries, geometry, y, sqrt_weight) -> np.ndarray:
    """The estimates (W, P) with their affine scale entries solved for by bounded linear least
    squares, channel by channel."""
    # Imported here (or ahead: import_scale_solver_ahead): scipy.optimize took 0.5-0.9 s of
    # every process's start.
    import scipy.optimize

    zeros = estimates.copy()
    for entry in entries:
        zeros[:, entry.start:entry.start + entry.size] = 0.0
    probes = np.concatenate([zeros] + [np.stack([_with_value(z, entry, 1.0) for z in zeros]) for entry in entries])
    # Evaluated as MAX_WIDTHS estimates (padded by repetition) whatever their count, so that
    # the evaluation compiles once: widths that clip or coincide are dropped (`candidates`),
    # and each other count compiled its own program (0.5 s on the 2-core CPU, in a fit of
    # measured green cloth).
    padded = np.concatenate([probes, np.repeat(probes[-1:], (len(entries) + 1) * MAX_WIDTHS - len(probes), axis=0)])
    at = np.asarray(_batched_eval(layout)(jnp.asarray(padded), geometry))[:len(probes)]
    at = at.reshape((len(entries) + 1, len(estimates)) + at.shape[1:])
    base, columns = at[0], at[1:] - at[0]
    lower = np.array([e.lower for e in entries], dtype=float)
    upper = np.array([np.inf if e.upper is None else e.upper for e in entries], dtype=float)
    # Every (estimate, channel) problem at once without the bounds (QR, batched), and the
    # bounded solve only for those whose solution leaves them or whose design is rank
    # deficient: inside the bounds the unconstrained minimum is the bounded one.  With 21
    # bounded solves one by one, this function took 34 ms of a Lambert+GGX fit of paint, 12 ms so.
    designs = np.einsum("kwsc,sc->wcsk", columns, sqrt_weight)
    targets = np.einsum("wsc,sc->wcs", y[None] - base, sqrt_weight)
    q, r = np.linalg.qr(designs)
    diagonal = np.abs(np.diagonal(r, axis1=-2, axis2=-1))
    solvable = diagonal.min(axis=-1) > _RANK_RTOL * np.maximum(diagonal.max(axis=-1), np.finfo(float).tiny)
    right = np.einsum("wcsk,wcs->wck", q, targets)
    r_safe = np.where(solvable[..., None, None], r, np.eye(len(entries)))
    scales = np.linalg.solve(r_safe, right[..., None])[..., 0]  # (W, C, K)
    inside = solvable & np.all((scales >= lower) & (scales <= upper), axis=-1)
    for w, c in zip(*np.nonzero(~inside)):
        design = designs[w, c]
        scales[w, c] = (scipy.optimize.lsq_linear(design, targets[w, c], bounds=(lower, upper), method="bvls").x
                        if np.any(design) else 0.0)
    solved = estimates.copy()
    for w in range(len(estimates)):
        for k, entry in enumerate(entries):
            solved[w] = _with_value(solved[w], entry, _interior(scales[w, :, k], (entry.lower, entry.upper)))
    return solved


@program("slope", static_argnums=(3,))
def _slope(y, prepared, cos_i, metric_name: str):
    """The metric's slope d'(y) at the data (one compiled program, where eagerly each operation
    compiled on first use)."""
    difference = METRICS[metric_name].difference
    return jax.jvp(lambda f: difference(f, prepared, cos_i), (y,), (jnp.ones_like(y),))[1]


def candidates(layout, start: LobeSum, scout, metric: Metric, features: Features, keep_start: bool) -> np.ndarray:
    """N_CANDIDATES unconstrained starts (rows): (the start,) the data's estimate at several
    widths and a roughness grid, each with its scale parameters solved for.  scout: the scout
    stage's problem (fitbrdf.fit.solve), whose geometry the fit computed already; its padding
    has zero weight."""
    geometry = scout.geometry
    slope = _slope(scout.value, scout.prepared[metric.name], geometry.cos_i, metric.name)
    # The metric linearised at the data: d(f) ~ d'(y) (f - y), so weights w d'(y)^2 (the
    # residual scale is sqrt(w) up to a constant factor, which leaves the solutions as they are).
    # In float64 whatever the fit's dtype: scipy's bounded least squares takes doubles only.
    sqrt_weight = np.asarray(scout.scale, float)[:, None] * np.abs(np.asarray(slope, float))
    y = np.asarray(scout.value, float)

    has_width = any(name in WIDTH_FROM_ALPHA for lobe in start.lobes for name in lobe.bounds)
    widths = [features.alpha * f for f in WIDTH_FACTORS] + list(ROUGHNESS_GRID) if has_width else [features.alpha]
    widths = sorted({float(np.clip(a, 1e-3, 1.0)) for a in widths}, key=lambda a: abs(np.log(a / features.alpha)))
    estimates = np.stack([_with_estimates(layout, start, features, alpha) for alpha in widths])
    entries = _affine_scales(layout, estimates[0], geometry)
    if entries:
        estimates = _solve_scales(layout, estimates, entries, geometry, y, sqrt_weight)
    start_x = layout.physical_vector(start)[None]
    xs = np.concatenate([start_x, estimates] if keep_start else [estimates, start_x])[:N_CANDIDATES]
    xs = np.concatenate([xs, np.repeat(xs[-1:], N_CANDIDATES - len(xs), axis=0)])
    return np.asarray(_batched_unconstrained(layout)(jnp.asarray(xs)))
