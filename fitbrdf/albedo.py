"""Directional and bi-hemispherical albedo by quadrature, for models and for tabulated data.

    rho_hd(wo) = integral over the hemisphere of f_r(wi, wo) cos(theta_i) dwi   (kind "hd")
    rho_dh(wi) = integral over the hemisphere of f_r(wi, wo) cos(theta_o) dwo   (kind "dh")
    rho_hh     = (1/pi) double integral of f_r cos(theta_i) cos(theta_o) dwi dwo

(Nicodemus et al. 1977).  "hd" is the light reflected towards wo under uniform unit
illumination, "dh" the fraction of the light arriving from wi that is reflected; they are
equal for reciprocal models.  Below, w is the given direction and v the integrated one.

A model is integrated lobe by lobe (albedo is linear in the lobes).  A lobe whose albedo has a
closed form (`AbstractLobe.closed_form_albedo`: Lambert's is kd) gives it, exact and with no
error; the others are integrated by a rule made for their kind:

- Lobes with a width (a bounded scale parameter: alpha, an exponent, ...) peak where the half
  vector h of (v, w) is the normal, and sharply: alpha = 1e-3 puts the lobe within a
  milliradian of it.  They are integrated over h (dv = 4 (w.h) dw_h, v = reflect(w, h)) in
  rings of constant theta_h.  v is above the horizon on the whole ring for theta_h < t1 =
  (pi/2 - theta)/2, on an arc |phi - phi_w| < arccos(-cot(theta) cot(2 theta_h)) up to t2 =
  (pi/2 + theta)/2, and nowhere beyond: no node straddles the horizon.
  theta_h is cut into four pieces, each graded from one end as start + s (exp(u) - 1) with
  Gauss-Legendre panels equal in u (spaced by s near the start and by a constant ratio
  beyond, so that one rule follows every width from s up), the pieces sharing the panels in
  proportion to their lengths in u: [0, t1/2] from the pole with s the lobe's width; [t1/2,
  t1] from t1, where v reaches the horizon and Smith masking sqrt(alpha^2 + (1 - alpha^2)
  cos^2) changes on the scale of the width; the arcs [t1, pi/4] from t1 (s the smaller of
  the width and t1), and [pi/4, t2] from t2 with s = t1: at grazing w the arcs close within
  about cos(theta) of t2, where the masking of height-correlated G2 changes as fast.  Panels
  where an arc opens or closes, and the arcs' ends at the cut, get nodes clustered towards
  the square-root corners there; full rings get the midpoint rule (a periodic integrand).
  Lobes with corners on known loci (`CORNERED`) have their rings cut there instead.
- Lobes without one (Oren-Nayar, ...) are smooth in v, apart from corners where
  theta_v = theta and where v is at 90 degrees of azimuth from w (max(cos_i, cos_o) and
  max(0, cos(phi_i - phi_o)) in Oren-Nayar): a Gauss-Legendre product rule in (theta_v,
  phi_v - phi_w), split at those corners, graded away from theta_v = theta on the scale of
  cos(theta).

Isotropic lobes are integrated over half of each ring, with w at phi = 0: mirroring v about
the plane of w and the normal leaves f unchanged, which every isotropic lobe's formula of dot
products satisfies (tests/test_albedo.py checks each).

The width comes from the lobe's parameters by name (`WIDTHS`); a lobe with a scale parameter
the table does not know gets `FALLBACK_WIDTH`, the narrowest width any registered lobe
allows, which costs more nodes but stays accurate.

Orders and error.  Each rule has a ladder of orders.  For each direction, a lobe's albedo is
taken at the first order whose difference from the order below is within its share of the
tolerance, and that difference is returned as its error estimate (it estimates the lower
order's error, so it overstates the returned value's).  Directions are evaluated in chunks of
8 or 32; nodes are built by compiled functions shared by every lobe (one compile per order,
chunk size and kind of rule), and a lobe is evaluated on them by one compiled function per
lobe structure, order (or pair of orders) and chunk size, in the dtype of the model's
parameters: float64 when x64 is on.

Tabulated data (`tabulated_albedo`): samples are grouped by the polar angle of their wo into
bands; a band's albedo is 2 pi times the weighted mean of f cos(theta_i) over its valid
samples, each weighted by the (wi, wo) measure it stands for.  For a complete set of samples
(a MERL grid) that is the band's mean of rho_hd over wo; missing measurements count as the
mean of their band rather than as zero, and each band reports the share of its measure that
was measured.
"""
from __future__ import annotations

import functools
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from numpy.polynomial.legendre import leggauss

from .errors import DataError
from .geometry import LocalGeometry, local_geometry
from .models import LOBES
from .models.base import AbstractLobe, LobeSum, is_scale_parameter
from .numerics import safe_acos, safe_sqrt

KINDS = ("hd", "dh")

# Angular width (radians of theta_h) of the peak a parameter controls, written for numpy and
# jax arrays alike; None for scale parameters that shape a lobe without setting its width.
# Constants within a factor of 2 are enough: the rule resolves every width above the one it
# is given.
WIDTHS = {
    "alpha": lambda a: a,
    "alpha_x": lambda a: a,
    "alpha_y": lambda a: a,
    "m": lambda m: m,  # Cook-Torrance's RMS slope, a Beckmann alpha
    "roughness": lambda r: r * r,  # alpha = roughness^2 (Disney, glTF)
    "n": lambda n: n**-0.5,  # cos^n ~ exp(-n theta^2 / 2)
    "nu": lambda n: n**-0.5,
    "nv": lambda n: n**-0.5,
    "B": lambda b: 0.5 * b**-0.5,  # ABC: (1 + B f^2)^-C with f ~ 2 theta_h
    # Disney's clearcoat: a GTR1 lobe of width lerp(0.1, 0.001, clearcoat_gloss).
    "clearcoat_gloss": lambda g: 0.1 + (0.001 - 0.1) * g,
    "C": None,  # ABC's fall-off exponent
    "eta": None,  # indices of refraction and extinction of the Fresnel terms
    "k": None,
    "g1_c": None,  # the shape of SGD's fitted shadowing, a function of theta_i
    "g1_k": None,
}
FALLBACK_WIDTH = 1e-4
_MIN_SCALE = 1e-7

# Lobes with corners where theta_v = theta (max(cos_i, cos_o)) or where the V-groove masking
# changes branch (`_corners`): cutting their rings there makes their quadrature converge
# exponentially rather than as a power of the order.  For smooth lobes the cut rule is less
# efficient than the midpoint rule on full rings, so it is kept to these.
CORNERED = ("ashikhmin-shirley", "ashikhmin-shirley-aniso", "cook-torrance", "abc-microfacet")

# Ladders of orders.  Every step refines every dimension, and always the Gauss-Legendre order
# of the panels: the pieces' panel counts come from their lengths, so a piece can keep its
# count from one order to the next, and its error with it, which would hide that error from
# the difference of the two.
# (panels shared by the theta_h pieces, Gauss-Legendre nodes per panel, nodes per half ring).
HALF_VECTOR_ORDERS = ((8, 4, 6), (10, 5, 10), (12, 6, 14), (14, 7, 18), (16, 8, 24), (20, 9, 32),
                      (24, 10, 40), (32, 12, 48))
# (panels shared by the two theta_v pieces, Gauss-Legendre nodes per panel, per quarter of azimuth).
PRODUCT_ORDERS = ((6, 4, 2), (8, 5, 4), (8, 6, 6), (10, 7, 8), (12, 8, 12), (16, 9, 16), (20, 10, 24),
                  (24, 12, 32))
# Directions are evaluated in chunks of one of two sizes, whatever their number, so that a
# compile serves every batch; a chunk holds at most _NODES_PER_CALL nodes where it can.
_SMALL_CHUNK, _LARGE_CHUNK = 8, 32
_NODES_PER_CALL = 1 << 18
# Convergence tests of `_adaptive`.
RESOLVED_SPREAD = 1.0
SETTLED = 30.0


class Albedo(NamedTuple):
    """value and error, (N, C) or (C,): the albedo and its error estimate."""

    value: np.ndarray
    error: np.ndarray


class TabulatedAlbedo(NamedTuple):
    """theta (B,) band centres in radians and edges (B + 1,); value (B, C), NaN where a band
    holds no valid sample; coverage (B,), the measured share of each band's measure;
    bihemispherical (C,)."""

    theta: np.ndarray
    edges: np.ndarray
    value: np.ndarray
    coverage: np.ndarray
    bihemispherical: np.ndarray


class _Nodes(NamedTuple):
    """A rule for N directions (theta, phi) (N,): T rows of K nodes each.  Rows: cos and sin
    of theta_h (half-vector rule) or theta_v (product rule) and their weights (N, T); nodes:
    cos and sin of the azimuth (relative to w's for the half-vector rule, absolute for the
    product rule) and its weights (N, T, K), or (N, 1, K) where every row has the same;
    spread (N,), the longest panel in u of the graded polar angles (`_graded_pieces`).
    The model's compiled evaluation builds the directions from these, where XLA fuses them
    with the formula: built as arrays of vectors beforehand they cost more than the model."""

    theta: jnp.ndarray
    phi: jnp.ndarray
    row_cos: jnp.ndarray
    row_sin: jnp.ndarray
    row_weight: jnp.ndarray
    az_cos: jnp.ndarray
    az_sin: jnp.ndarray
    az_weight: jnp.ndarray
    spread: jnp.ndarray


# ----------------------------------------------------------------------------- rules


# Not cached: jit keeps the converted value of a numpy constant by the array's identity,
# whatever the x64 switch was then, so an array reused across float32 and float64 traces
# lowers with the wrong dtype (seen with JAX 0.10).
def _gauss(n: int, lo: float, hi: float):
    x, w = leggauss(n)
    return lo + 0.5 * (hi - lo) * (x + 1.0), 0.5 * (hi - lo) * w


def _apportion(sizes, n_panels):
    """Panels per piece (..., K) from piece sizes (..., K) >= 0: n_panels in all, at least one
    for each non-empty piece, the rest in proportion to size (largest remainders)."""
    nonempty = (sizes > 0).astype(jnp.int32)
    spare = n_panels - jnp.sum(nonempty, axis=-1, keepdims=True)
    quota = spare * sizes / jnp.maximum(jnp.sum(sizes, axis=-1, keepdims=True), 1e-300)
    base = jnp.floor(quota)
    remainder = quota - base
    left = spare - jnp.sum(base, axis=-1, keepdims=True)
    k = np.arange(sizes.shape[-1])
    # Each piece's rank among the others by remainder, ties by position.
    ahead = (remainder[..., None, :] > remainder[..., :, None]) | (
        (remainder[..., None, :] == remainder[..., :, None]) & (k[None, :] < k[:, None]))
    rank = jnp.sum(ahead, axis=-1)
    return nonempty + base.astype(jnp.int32) + (rank < left).astype(jnp.int32)


def _slots(count, n_panels):
    """For each of n_panels panel slots (..., P): its piece and its index within the piece."""
    last = jnp.cumsum(count, axis=-1)
    slot = np.arange(n_panels)
    piece = jnp.sum(slot[:, None] >= last[..., None, :], axis=-1)
    piece = jnp.minimum(piece, count.shape[-1] - 1)
    first = jnp.take_along_axis(last - count, piece, axis=-1)
    return piece, slot - first


def _graded_pieces(starts, ends, scales, clustered, n_panels, n):
    """Nodes on several pieces, each graded from its start as x = start + s (exp(u) - 1), u in
    [0, log1p(|end - start| / s)] (spaced by s near the start, by a constant ratio beyond),
    sharing n_panels panels of n Gauss-Legendre nodes in proportion to their lengths in u, so
    that every piece gets the same density in u whatever its widths.

    starts, ends, scales: (K,); clustered: (K,) bools, pieces whose first panel is mapped by
    t^2 (a square-root corner at the start).  Returns the nodes, their weights and the piece
    of each node, (n_panels * n,) each, and the longest panel in u: beyond about 1 a panel is
    wider than the analytic strip of a lobe of the width it is graded for (GGX's D has its
    poles at distance pi/4 from the real u axis), and the rule has not resolved the lobe.
    """
    scales = jnp.maximum(scales, _MIN_SCALE)
    u_end = jnp.log1p(jnp.abs(ends - starts) / scales)
    count = _apportion(u_end, n_panels)
    piece, index = _slots(count, n_panels)
    du = u_end[piece] / jnp.maximum(count[piece], 1)
    t, dt = _gauss(n, 0.0, 1.0)
    squeeze = jnp.asarray(clustered)[piece] & (index == 0)
    t_node = jnp.where(squeeze[:, None], t * t, t)
    dt_node = jnp.where(squeeze[:, None], 2.0 * t * dt, dt)
    u = (index * du)[:, None] + du[:, None] * t_node
    sign = jnp.where(ends >= starts, 1.0, -1.0)[piece][:, None]
    nodes = starts[piece][:, None] + sign * scales[piece][:, None] * jnp.expm1(u)
    weights = scales[piece][:, None] * jnp.exp(u) * du[:, None] * dt_node
    return nodes.ravel(), weights.ravel(), jnp.repeat(piece, n), jnp.max(du)


def _cos_sin(angle):
    """(cos, sin) of angles in [-pi, pi], the sine from the cosine: a square root costs a
    fraction of a float64 sine under XLA on the CPU, and (1 - c)(1 + c) keeps its digits."""
    c = jnp.cos(angle)
    return c, jnp.sign(angle) * safe_sqrt((1.0 - c) * (1.0 + c))


def _corners(theta, th):
    """cos(phi - phi_w) on rings theta_h (T,) where common lobes have corners (T, 3), 1 where
    a ring has none: theta_v = theta (max(cos_i, cos_o), Ashikhmin-Shirley), and where the
    V-groove masking min(1, 2 cos_h cos_w / cos_d, 2 cos_h cos_v / cos_d) of Cook-Torrance
    changes branch.  On a ring, v_z = a + b c and w.h = cos(theta) cos_h + sin(theta) sin_h c
    are linear in c = cos(phi - phi_w), so each corner is one value of c."""
    cos_w, sin_w = jnp.cos(theta), jnp.sin(theta)
    cos_h, sin_h = jnp.cos(th), jnp.sin(th)

    def solve(num, den):
        ok = den > 1e-12
        return jnp.where(ok, num / jnp.where(ok, den, 1.0), 1.0)

    same_angle = solve(cos_w * (1.0 - jnp.cos(2.0 * th)), sin_w * jnp.sin(2.0 * th))
    # w.h = 2 cos_h cos_w, and w.h (4 cos_h^2 - 1) = 2 cos_h cos_w (cos_v = w.h / (2 cos_h)).
    groove_w = solve(cos_w * cos_h, sin_w * sin_h)
    steep = 4.0 * cos_h * cos_h - 1.0
    groove_v = jnp.where(steep > 1e-12, solve(cos_w * cos_h * (2.0 / jnp.where(steep > 1e-12, steep, 1.0) - 1.0),
                                              sin_w * sin_h), 1.0)
    return jnp.stack([same_angle, groove_w, groove_v], axis=-1)


def _cornered_azimuths(theta, th, ring, half_arc, m, q, even):
    """cos and sin of the azimuths phi - phi_w, and their weights, (T, K) on T rings: full
    rings where `ring`, else arcs of half-widths half_arc; over [0, half] with doubled weights
    for integrands even in the azimuth, else over [-half, half].

    [0, half] is cut at the corners of `_corners` into segments sharing m // q panels (at
    least 4) of q Gauss-Legendre nodes in proportion to their lengths, so that no node
    straddles a corner; an arc's panel at the cut is mapped by 1 - (1 - t)^2 (the integrand
    can have a square-root corner there, as Ward's 1 / sqrt(cos_i cos_o) does).  q is the
    ladder's Gauss-Legendre order, which every step raises: a segment that keeps its panel
    count from one order to the next still gets a new rule.
    """
    n_panels = max(m // q, 4)
    half = jnp.where(ring, jnp.pi, half_arc)
    corners = jnp.clip(safe_acos(_corners(theta, th)), 0.0, half[:, None])
    edges = jnp.sort(jnp.concatenate([jnp.zeros_like(half)[:, None], corners, half[:, None]], axis=-1), axis=-1)
    lengths = jnp.diff(edges, axis=-1)
    count = _apportion(lengths, n_panels)
    piece, index = _slots(count, n_panels)
    width = jnp.take_along_axis(lengths, piece, axis=-1) / jnp.maximum(jnp.take_along_axis(count, piece, axis=-1), 1)
    start = jnp.take_along_axis(edges, piece, axis=-1) + index * width
    at_cut = ~ring[:, None] & (start + 1.5 * width >= half[:, None])
    t, dt = _gauss(q, 0.0, 1.0)
    t_node = jnp.where(at_cut[..., None], 1.0 - (1.0 - t) ** 2, t)
    dt_node = jnp.where(at_cut[..., None], 2.0 * (1.0 - t) * dt, dt)
    rel = (start[..., None] + width[..., None] * t_node).reshape(th.shape[0], -1)
    d_rel = (width[..., None] * dt_node).reshape(th.shape[0], -1)
    if even:
        return _cos_sin(rel) + (2.0 * d_rel,)
    rel, d_rel = jnp.concatenate([rel, -rel], axis=-1), jnp.concatenate([d_rel, d_rel], axis=-1)
    return _cos_sin(rel) + (d_rel,)


def _azimuths(m: int):
    """m azimuths on [0, pi] and weights for full rings (the midpoint rule, spectrally accurate
    for a periodic integrand) and, for arcs, m fractions of the half arc and weights
    (Gauss-Legendre mapped by sin(pi x / 2): clustered at the cut, where the integrand can
    have a square-root corner, as Ward's 1 / sqrt(cos_i cos_o) does)."""
    ring = (np.arange(m) + 0.5) * (np.pi / m)
    x, w = leggauss(2 * m)
    x, w = x[m:], w[m:]
    return ring, np.full(m, np.pi / m), np.sin(0.5 * np.pi * x), w * 0.5 * np.pi * np.cos(0.5 * np.pi * x)


def _ring_azimuths(ring, half_arc, m, even):
    """cos and sin of the azimuths phi - phi_w, and their weights, (T, m) on T rings: full
    rings where `ring`, else arcs of half-widths half_arc; over [0, half] with doubled weights
    for integrands even in the azimuth, else over [-half, half] (2m)."""
    full, d_full, x, wx = _azimuths(m)
    if not even:
        full, d_full, x, wx = (np.concatenate([a, s * a]) for a, s in ((full, -1), (d_full, 1), (x, -1), (wx, 1)))
    rel = jnp.where(ring[:, None], full, half_arc[:, None] * x)
    d_rel = jnp.where(ring[:, None], d_full, half_arc[:, None] * wx)
    return _cos_sin(rel) + ((2.0 if even else 1.0) * d_rel,)


def _half_vector_one(theta, phi, width, order, even, cornered):
    """The half-vector rule of one direction (theta, phi)."""
    n_panels, n, m = order
    t1 = 0.25 * jnp.pi - 0.5 * theta
    t2 = 0.25 * jnp.pi + 0.5 * theta
    quarter = jnp.full_like(theta, 0.25 * jnp.pi)
    starts = jnp.stack([jnp.zeros_like(theta), t1, t1, t2])
    ends = jnp.stack([0.5 * t1, 0.5 * t1, quarter, quarter])
    scales = jnp.stack([width, 0.5 * width, jnp.minimum(width, t1), t1])
    th, d_th, piece, spread = _graded_pieces(starts, ends, scales, np.array([False, False, True, True]),
                                             n_panels, n)
    ring = piece < 2
    # On the ring theta_h, v_z = a + b cos(phi - phi_w): v is above the horizon for cos > -a / b.
    a = jnp.cos(theta) * jnp.cos(2.0 * th)
    b = jnp.sin(theta) * jnp.sin(2.0 * th)
    positive = b > 0
    cut = jnp.where(positive, -a / jnp.where(positive, b, 1.0), -1.0)
    half_arc = safe_acos(cut)
    if cornered:
        cos_rel, sin_rel, d_rel = _cornered_azimuths(theta, th, ring, half_arc, m, n, even)
    else:
        cos_rel, sin_rel, d_rel = _ring_azimuths(ring, half_arc, m, even)
    return _Nodes(theta, phi, jnp.cos(th), jnp.sin(th), d_th, cos_rel, sin_rel, d_rel, spread)


def _product_one(theta, phi, order, even):
    """The product rule of one direction (theta, phi)."""
    n_panels, n_theta, n_phi = order
    # Cut at theta_v = theta and graded away from it on the scale of cos(theta): at grazing w,
    # terms such as Oren-Nayar's tan((theta_i + theta_o) / 2) change that fast near it.
    starts = jnp.stack([theta, theta])
    ends = jnp.stack([jnp.zeros_like(theta), jnp.full_like(theta, 0.5 * jnp.pi)])
    scales = jnp.stack([jnp.cos(theta), jnp.cos(theta)])
    th, d_th, _, spread = _graded_pieces(starts, ends, scales, np.array([False, False]), n_panels, n_theta)
    quarters = [_gauss(n_phi, lo, lo + 0.5 * np.pi) for lo in ((0.0, 0.5 * np.pi) if even else
                                                               (-np.pi, -0.5 * np.pi, 0.0, 0.5 * np.pi))]
    az = jnp.asarray(np.concatenate([q[0] for q in quarters])) + phi
    d_az = np.concatenate([q[1] for q in quarters]) * (2.0 if even else 1.0)
    return _Nodes(theta, phi, jnp.cos(th), jnp.sin(th), d_th, jnp.cos(az)[None], jnp.sin(az)[None],
                  jnp.asarray(d_az)[None], spread)


@functools.partial(jax.jit, static_argnames=("order", "even", "cornered"))
def _half_vector_nodes(theta, phi, width, order, even, cornered):
    return jax.vmap(lambda t, p: _half_vector_one(t, p, width, order, even, cornered))(theta, phi)


@functools.partial(jax.jit, static_argnames=("order", "even"))
def _product_nodes(theta, phi, order, even):
    return jax.vmap(lambda t, p: _product_one(t, p, order, even))(theta, phi)


def _half_vector_geometry(nodes: _Nodes):
    """(v, w, h, w.h) and weights of the half-vector rule: v = reflect(w, h), dv = 4 (w.h) dw_h."""
    cos_w, sin_w = (f(nodes.theta)[:, None, None] for f in (jnp.cos, jnp.sin))
    cos_phi, sin_phi = (f(nodes.phi)[:, None, None] for f in (jnp.cos, jnp.sin))
    cos_h, sin_h = nodes.row_cos[..., None], nodes.row_sin[..., None]
    # h in the frame of w's azimuth, then turned to phi.
    along, across = sin_h * nodes.az_cos, sin_h * nodes.az_sin
    h = jnp.stack([along * cos_phi - across * sin_phi, along * sin_phi + across * cos_phi,
                   jnp.broadcast_to(cos_h, along.shape)], axis=-1)
    w = jnp.stack([sin_w * cos_phi, sin_w * sin_phi, cos_w], axis=-1)
    w_dot_h = cos_w * cos_h + sin_w * along
    v = 2.0 * w_dot_h[..., None] * h - w
    weight = 4.0 * w_dot_h * jnp.maximum(v[..., 2], 0.0) * sin_h * nodes.row_weight[..., None] * nodes.az_weight
    return v, jnp.broadcast_to(w, v.shape), h, w_dot_h, weight


def _product_geometry(nodes: _Nodes):
    """(v, w, h, w.h) and weights of the product rule: v at (theta_v, azimuth)."""
    cos_v, sin_v = nodes.row_cos[..., None], nodes.row_sin[..., None]
    shape = jnp.broadcast_shapes(cos_v.shape, nodes.az_cos.shape)
    v = jnp.stack([sin_v * nodes.az_cos, sin_v * nodes.az_sin, jnp.broadcast_to(cos_v, shape)], axis=-1)
    sin_w = jnp.sin(nodes.theta)[:, None, None]
    w = jnp.stack([sin_w * jnp.cos(nodes.phi)[:, None, None], sin_w * jnp.sin(nodes.phi)[:, None, None],
                   jnp.cos(nodes.theta)[:, None, None]], axis=-1)
    g = local_geometry(v, w)
    weight = cos_v * sin_v * nodes.row_weight[..., None] * nodes.az_weight
    return g.wi, g.wo, g.h, g.cos_d, weight


@eqx.filter_jit
def _integrate(lobe, rules: tuple[_Nodes, ...], rule, kind):
    """sum(weight f) per direction for each rule, (N, len(rules), C); one compile evaluates a
    pair of orders."""
    sums = []
    for nodes in rules:
        v, w, h, w_dot_h, weight = (_half_vector_geometry if rule == "half_vector" else _product_geometry)(nodes)
        if kind == "hd":
            g = LocalGeometry(v, w, h, v[..., 2], w[..., 2], h[..., 2], w_dot_h)
        else:
            g = LocalGeometry(w, v, h, w[..., 2], v[..., 2], h[..., 2], w_dot_h)
        sums.append(jnp.einsum("ntk,ntkc->nc", weight, lobe.eval(g)))
    return jnp.stack(sums, axis=1)


def _rule_size(rule, order, even, cornered):
    """Nodes per direction."""
    if rule == "half_vector":
        n_panels, n, m = order
        per_ring = n * max(m // n, 4) if cornered else m
        return n_panels * n * per_ring * (1 if even else 2)
    n_panels, n_theta, n_phi = order
    return n_panels * n_theta * n_phi * (2 if even else 4)


def _has_width(lobe) -> bool:
    """Whether the lobe has a scale parameter or a width in `WIDTHS` (the half-vector rule's
    lobes); decided by its parameters' names and bounds, so also under jit."""
    return any(is_scale_parameter(b) or WIDTHS.get(p) is not None for p, b in lobe.bounds.items())


def lobe_width(lobe: AbstractLobe, xp=jnp):
    """The narrowest peak width (radians of theta_h) the lobe's parameters set, a scalar;
    None for a lobe without a scale parameter (the product rule's).  xp=np computes it on the
    host from concrete parameters (no dispatch), jnp also under jit."""
    if not _has_width(lobe):
        return None
    scale = [p for p, b in lobe.bounds.items() if is_scale_parameter(b)]
    known = [p for p in lobe.bounds if WIDTHS.get(p) is not None]
    widths = [xp.min(WIDTHS[p](xp.asarray(getattr(lobe, p)))) for p in known]
    if any(p not in WIDTHS for p in scale) or not widths:
        widths.append(xp.asarray(FALLBACK_WIDTH))
    return xp.clip(functools.reduce(xp.minimum, widths), _MIN_SCALE, 1.0)


def _cornered(lobe) -> bool:
    return any(type(lobe) is LOBES.get(name) for name in CORNERED)


def _lobe_albedo(lobe, theta, phi, orders, kind, width):
    """(N, len(orders), C) albedo of one lobe at orders of its rule, given its `lobe_width`,
    and the last order's spread (N,) (`_graded_pieces`); traceable."""
    closed = lobe.closed_form_albedo(jnp.cos(theta))
    if closed is not None:
        return jnp.repeat(closed[:, None], len(orders), axis=1), jnp.zeros_like(theta)
    even = lobe.isotropic
    if even:
        phi = jnp.zeros_like(phi)
    if width is None:
        rules = [_product_nodes(theta, phi, order, even) for order in orders]
    else:
        # The nodes follow the peak's width, which follows the parameters; their derivatives
        # are the integrand's at fixed nodes.  Differentiated through the placement, the
        # Jacobian of the energy stage's albedo grid (Lambert+GGX, 16 angles) cost 30 ms
        # against 11 ms and compiled for 7.1 s against 3.9 s, and differed from this by 3e-8 of
        # itself: the placement moves the discretisation, not the integral.
        width = jax.lax.stop_gradient(jnp.asarray(width, theta.dtype))
        rules = [_half_vector_nodes(theta, phi, width, order, even, _cornered(lobe)) for order in orders]
    return _integrate(lobe, tuple(rules), "product" if width is None else "half_vector", kind), rules[-1].spread


def _orders(lobe):
    return HALF_VECTOR_ORDERS if _has_width(lobe) else PRODUCT_ORDERS


def albedo_at_order(lobe: AbstractLobe, theta, phi, order: int):
    """rho_hd (K, C) of one lobe at the directions (theta, phi) (K,), at index `order` of its
    rule's ladder: a fixed cost and no error estimate (`directional_albedo` gives one).
    Traceable, and differentiable in the lobe's parameters (a fit's energy stage uses it)."""
    return _lobe_albedo(lobe, jnp.asarray(theta), jnp.asarray(phi), (_orders(lobe)[order],), "hd",
                        lobe_width(lobe))[0][:, 0]


def _batched(lobe, theta, phi, orders, kind):
    """`_lobe_albedo` on numpy directions, (N, len(orders), C) and the spread (N,), in chunks
    of _SMALL_CHUNK or _LARGE_CHUNK directions (the last padded), so that every batch size
    uses the same two compiled shapes, the large one where it stays within _NODES_PER_CALL
    nodes."""
    n = theta.shape[0]
    width = lobe_width(lobe, np)
    rule = "product" if width is None else "half_vector"
    per_call = _NODES_PER_CALL // sum(_rule_size(rule, order, lobe.isotropic, _cornered(lobe)) for order in orders)
    size = _LARGE_CHUNK if n > _SMALL_CHUNK and per_call >= _LARGE_CHUNK else _SMALL_CHUNK
    dtype = _dtype(lobe)
    values, spreads = [], []
    for start in range(0, n, size):
        index = np.arange(start, start + size).clip(max=n - 1)
        value, spread = _lobe_albedo(lobe, jnp.asarray(theta[index], dtype), jnp.asarray(phi[index], dtype), orders,
                                     kind, width)
        values.append(np.asarray(value)[: min(size, n - start)])
        spreads.append(np.asarray(spread)[: min(size, n - start)])
    return np.concatenate(values), np.concatenate(spreads)


# ----------------------------------------------------------------------------- model albedo


def _lobes(model) -> tuple[AbstractLobe, ...]:
    if isinstance(model, LobeSum):
        return model.lobes
    if isinstance(model, AbstractLobe):
        return (model,)
    raise TypeError(f"expected a LobeSum or a lobe, got {type(model).__name__}")


def _dtype(model):
    leaves = [x for x in jax.tree.leaves(model) if eqx.is_inexact_array(x)]
    return jnp.result_type(*leaves) if leaves else jnp.result_type(float)


def _angles(theta, phi):
    theta = np.atleast_1d(np.asarray(theta, dtype=float))
    if theta.ndim != 1 or theta.size == 0:
        raise DataError(f"theta must be a scalar or a non-empty 1-D array, got shape {theta.shape}")
    if not np.all(np.isfinite(theta)) or np.any(theta < 0) or np.any(theta > 0.5 * np.pi):
        raise DataError("theta must be finite polar angles in [0, pi/2] radians")
    phi = np.asarray(phi, dtype=float)
    if phi.shape not in ((), theta.shape) or not np.all(np.isfinite(phi)):
        raise DataError(f"phi must be finite, a scalar or of theta's shape {theta.shape}")
    return theta, np.broadcast_to(phi, theta.shape)


def directional_albedo(model, theta, phi=0.0, *, tol: float = 1e-4, kind: str = "hd",
                       order: int | None = None) -> Albedo:
    """Directional albedo of a model (a LobeSum or one lobe) at the directions (theta, phi).

    theta: polar angles in radians, scalar or (N,), in [0, pi/2] (at exactly pi/2 every lobe
    is zero); phi: azimuths, scalar or (N,) (they matter for anisotropic lobes only).
    kind: "hd", theta is wo and the integral is over wi (rho_hd); "dh", theta is wi.
    tol: absolute tolerance on each channel (relative where the albedo exceeds 1), shared
    equally by the lobes: each direction's order rises until it meets tol or the ladder ends;
    compare `error` with tol to know which happened.  order: instead, that index of each
    lobe's ladder (1 or more), at a fixed cost, with the difference from the order below as
    the error estimate.
    Returns Albedo(value (N, C), error (N, C)) as numpy arrays.
    """
    if kind not in KINDS:
        raise DataError(f"kind must be one of {', '.join(KINDS)}, got {kind!r}")
    if not tol > 0:
        raise DataError(f"tol must be positive, got {tol}")
    lobes = _lobes(model)
    top = min(len(HALF_VECTOR_ORDERS), len(PRODUCT_ORDERS)) - 1
    if order is not None and not 1 <= order <= top:
        raise DataError(f"order must be between 1 and {top}, got {order}")
    theta, phi = _angles(theta, phi)
    value, error = 0.0, 0.0
    for lobe in lobes:
        v, e = _adaptive(lobe, theta, phi, tol / len(lobes), kind, order)
        value, error = value + v, error + e
    return Albedo(value, error)


def _adaptive(lobe, theta, phi, tol, kind, order):
    """Per direction, the first order of the ladder that has converged (or the given order);
    converged directions leave the batch.  The first two orders are evaluated together, in
    one compiled call.

    The difference d_k = |rho_k - rho_(k-1)| estimates rho_(k-1)'s error, but while neither
    order resolves a lobe (sharp lobes at low orders, mirror lobes at grazing w) both can miss
    the same part of it and d_k be small by coincidence.  So order k converges where d_k <=
    tol and, for k = 1, where its panels are narrow enough to resolve the lobe (spread <=
    RESOLVED_SPREAD), or, beyond, where the step before had settled too (d_(k-1) <=
    SETTLED * tol): a coincidence rarely repeats at the next order.
    """
    orders = _orders(lobe)
    index, top = (1, len(orders) - 1) if order is None else (order, order)
    pair, spread = _batched(lobe, theta, phi, (orders[index - 1], orders[index]), kind)
    previous, current = pair[:, 0], pair[:, 1]
    active = np.arange(theta.shape[0])
    value, error = np.empty_like(current), np.empty_like(current)
    settled = spread <= RESOLVED_SPREAD
    while True:
        difference = np.abs(current - previous)
        scale = tol * np.maximum(1.0, np.abs(current))
        done = (np.all(difference <= scale, axis=1) & settled) | (index == top)
        value[active[done]], error[active[done]] = current[done], difference[done]
        settled = np.all(difference <= SETTLED * scale, axis=1)[~done]
        active, previous = active[~done], current[~done]
        if active.size == 0:
            return value, error
        index += 1
        current = _batched(lobe, theta[active], phi[active], (orders[index],), kind)[0][:, 0]


class AlbedoCurve(NamedTuple):
    """theta (N,) polar angles in radians; value and error (N, C), rho_hd there; and the
    bi-hemispherical albedo and its error estimate (C,)."""

    theta: np.ndarray
    value: np.ndarray
    error: np.ndarray
    bihemispherical: np.ndarray
    bihemispherical_error: np.ndarray


def _hemisphere(model, theta, tol, order, n_theta, n_phi):
    """rho_hd at the polar angles theta, and rho_hh, from one batch of directions.

    rho_hh = (1/pi) integral of rho_hd(wo) cos(theta_o) dwo: Gauss-Legendre in theta_o at
    n_theta and 2 n_theta nodes (their difference is part of the error estimate, with the
    inner estimates).  For anisotropic models every angle is averaged over n_phi azimuths (the
    midpoint rule), as tabulated data averages over the azimuths of a band.
    """
    n_az = 1 if all(lobe.isotropic for lobe in _lobes(model)) else n_phi
    coarse, d_coarse = _gauss(n_theta, 0.0, 0.5 * np.pi)
    fine, d_fine = _gauss(2 * n_theta, 0.0, 0.5 * np.pi)
    polar = np.concatenate([theta, coarse, fine])
    azimuth = 2.0 * np.pi * (np.arange(n_az) + 0.5) / n_az
    rho = directional_albedo(model, np.repeat(polar, n_az), np.tile(azimuth, polar.size), tol=0.5 * tol, order=order)
    value = rho.value.reshape(polar.size, n_az, -1).mean(axis=1)
    error = rho.error.reshape(polar.size, n_az, -1).mean(axis=1)
    split = np.cumsum([theta.size, n_theta])
    (curve, low, high), (curve_error, _, high_error) = np.split(value, split), np.split(error, split)
    hh_low = (d_coarse * np.sin(2.0 * coarse)) @ low
    hh_high = (d_fine * np.sin(2.0 * fine)) @ high
    return curve, curve_error, hh_high, np.abs(hh_high - hh_low) + (d_fine * np.sin(2.0 * fine)) @ high_error


def bihemispherical_albedo(model, *, tol: float = 1e-4, order: int | None = None, n_theta: int = 24,
                           n_phi: int = 8) -> Albedo:
    """rho_hh = (1/pi) integral of f cos(theta_i) cos(theta_o) dwi dwo, the albedo under
    uniform unit illumination, per channel: Albedo(value (C,), error (C,)).

    Gauss-Legendre over theta_o (n_theta and 2 n_theta nodes) of rho_hd, times for
    anisotropic models the midpoint rule over n_phi azimuths; the error estimate adds the
    outer rule's (the difference of its two orders) to the inner ones.  tol and order are
    `directional_albedo`'s (tol halved for the inner integrals).
    """
    _, _, value, error = _hemisphere(model, np.zeros(0), tol, order, n_theta, n_phi)
    return Albedo(value, error)


def albedo_curve(model, n_angles: int = 90, *, tol: float = 1e-4, order: int | None = None, n_theta: int = 24,
                 n_phi: int = 8) -> AlbedoCurve:
    """rho_hd at the centres of n_angles equal bands of theta_o over [0, 90] degrees (where
    `tabulated_albedo` reports data) and rho_hh, from one batch of directions, so that one
    set of compiled shapes serves both.  For anisotropic models rho_hd is averaged over n_phi
    azimuths.  tol, order, n_theta and n_phi are `bihemispherical_albedo`'s.
    """
    if n_angles < 1:
        raise DataError(f"n_angles must be at least 1, got {n_angles}")
    theta = (np.arange(n_angles) + 0.5) * (0.5 * np.pi / n_angles)
    return AlbedoCurve(theta, *_hemisphere(model, theta, tol, order, n_theta, n_phi))


def lobe_albedo_grids(model, n_angles: int = 32, theta_max: float = float(np.deg2rad(89.0)), n_phi: int = 8,
                      order: int = 1):
    """(each lobe's rho_hd (K, C), in a tuple; theta_o (K,)) on K = n_angles polar angles evenly
    spaced in [0, theta_max] (times n_phi azimuths for anisotropic models), at a fixed order of
    each lobe's ladder and without an error estimate.  Traceable: it can run inside a caller's jit."""
    n_az = 1 if all(lobe.isotropic for lobe in _lobes(model)) else n_phi
    dtype = _dtype(model)
    theta = jnp.repeat(jnp.linspace(0.0, theta_max, n_angles, dtype=dtype), n_az)
    phi = jnp.tile(2.0 * jnp.pi * jnp.arange(n_az, dtype=dtype) / n_az, n_angles)
    return tuple(albedo_at_order(lobe, theta, phi, order) for lobe in _lobes(model)), theta


def albedo_grid(model, n_angles: int = 32, theta_max: float = float(np.deg2rad(89.0)), n_phi: int = 8,
                order: int = 1):
    """(rho_hd (K, C), theta_o (K,)): the model's albedo on the angles of `lobe_albedo_grids`."""
    per_lobe, theta = lobe_albedo_grids(model, n_angles, theta_max, n_phi, order)
    return functools.reduce(jnp.add, per_lobe), theta


def max_directional_albedo(model, n_angles: int = 32, theta_max: float = float(np.deg2rad(89.0)),
                           n_phi: int = 8, order: int = 1):
    """(value (C,), theta_o (C,)): per channel, the largest rho_hd of `albedo_grid` and the
    angle where it occurs.

    docs/benchmarks.md gives the default order's accuracy.  The maximum is the grid's: between
    grid angles it can be a little higher, and where the albedo grows towards the horizon
    (Ward, Oren-Nayar) it depends on theta_max.  Traceable.
    """
    rho, theta = albedo_grid(model, n_angles, theta_max, n_phi, order)
    best = jnp.argmax(rho, axis=0)
    return jnp.take_along_axis(rho, best[None], axis=0)[0], theta[best]


# ----------------------------------------------------------------------------- tabulated data


def tabulated_albedo(samples, n_bands: int = 90) -> TabulatedAlbedo:
    """rho_hd of tabulated data (Samples) in n_bands equal bands of theta_o over [0, 90]
    degrees, and its bi-hemispherical albedo; the estimator is in the module notes.

    rho_hh is the sum over bands of the band's albedo times its share of the projected solid
    angle, sin^2 of the upper edge minus sin^2 of the lower (bands without a valid sample
    count as zero).
    """
    if n_bands < 1:
        raise DataError(f"n_bands must be at least 1, got {n_bands}")
    edges = np.linspace(0.0, 0.5 * np.pi, n_bands + 1)
    theta_o = np.arccos(np.clip(samples.wo[:, 2], -1.0, 1.0))
    above = (samples.wi[:, 2] > 0) & (samples.wo[:, 2] > 0)
    band = np.minimum((theta_o / (0.5 * np.pi) * n_bands).astype(np.int64), n_bands - 1)
    valid = samples.valid & above
    weight = np.where(valid, samples.weight, 0.0)
    f_cos = np.where(valid[:, None], samples.value * samples.wi[:, 2:3], 0.0)
    measured = np.bincount(band, weights=weight, minlength=n_bands)
    total = np.bincount(band[above], weights=samples.weight[above], minlength=n_bands)
    sums = np.stack([np.bincount(band, weights=weight * f_cos[:, c], minlength=n_bands)
                     for c in range(samples.n_channels)], axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        value = np.where(measured[:, None] > 0, 2.0 * np.pi * sums / measured[:, None], np.nan)
        coverage = np.where(total > 0, measured / total, 0.0)
    projected = np.diff(np.sin(edges) ** 2)
    rho_hh = np.nansum(value * projected[:, None], axis=0)
    return TabulatedAlbedo(0.5 * (edges[:-1] + edges[1:]), edges, value, coverage, rho_hh)
