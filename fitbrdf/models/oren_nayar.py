"""Oren and Nayar 1994 rough diffuse lobes ("Generalization of Lambert's reflectance model",
SIGGRAPH 94): a surface of V-cavities whose facet slopes have a Gaussian distribution with
standard deviation sigma (radians), each facet Lambertian with albedo kd.

alpha = max(theta_i, theta_o) and beta = min(theta_i, theta_o).  The paper writes its terms
with cos(phi_i - phi_o), which is undefined at the pole; here every such product is written
from vector components, with the identities

    cos(phi_i - phi_o) sin(theta_i) sin(theta_o) = wi_x wo_x + wi_y wo_y      (= dot_xy)
    sin(alpha) tan(beta) cos(phi_i - phi_o)      = dot_xy / max(cos_i, cos_o)
    tan((alpha + beta) / 2)                      = (sin_i + sin_o) / (cos_i + cos_o)

(the larger angle has the smaller cosine; the last is the half-angle formula), and theta /
sin(theta), which tends to 1 at the pole, taking the place of the angle where the paper's
factor of beta^k is divided by a sine.  Values and gradients stay finite from the pole to
the horizon.

Neither lobe claims energy conservation: with kd = 1 the directional albedo reaches 1.015
(qualitative, sigma ~ 0.2) and 1.05 (full, sigma ~ 0.3) at grazing wo (quadrature in
tests/test_models_diffuse_lobes.py).
"""
from typing import ClassVar

import jax.numpy as jnp

from ..numerics import safe_atan2, safe_div, safe_norm
from .base import AbstractLobe, _channels, above_horizon


def _components(g):
    """Masked cosines, sines, polar angles and dot_xy; below the horizon both directions
    are replaced by the normal, where every term below is finite."""
    above = above_horizon(g)
    wi_xy = jnp.where(above[..., None], g.wi[..., :2], 0.0)
    wo_xy = jnp.where(above[..., None], g.wo[..., :2], 0.0)
    cos_i = jnp.where(above, g.cos_i, 1.0)
    cos_o = jnp.where(above, g.cos_o, 1.0)
    sin_i, sin_o = safe_norm(wi_xy), safe_norm(wo_xy)
    dot_xy = wi_xy[..., 0] * wo_xy[..., 0] + wi_xy[..., 1] * wo_xy[..., 1]
    return above, cos_i, cos_o, sin_i, sin_o, dot_xy


def _a_b(sigma):
    s2 = sigma * sigma
    return 1.0 - 0.5 * s2 / (s2 + 0.33), 0.45 * s2 / (s2 + 0.09)


_KD = {"kd": (0.0, 1.0)}


class OrenNayar(AbstractLobe):
    """The qualitative Oren-Nayar model (Oren and Nayar 1994, eq. 30 without the
    interreflection term, as graphics uses it):

        f = kd / pi (A + B max(0, cos(phi_i - phi_o)) sin(alpha) tan(beta))
        A = 1 - 0.5 sigma^2 / (sigma^2 + 0.33),   B = 0.45 sigma^2 / (sigma^2 + 0.09)

    sigma = 0 is Lambert.  Reciprocal; non-negative; no energy claim (albedo up to 1.015 for
    kd = 1, see the module notes).
    """

    kd: jnp.ndarray
    sigma: jnp.ndarray

    bounds: ClassVar = {**_KD, "sigma": (0.0, 1.5)}
    per_channel: ClassVar = frozenset({"kd"})
    generic_start: ClassVar = {"kd": 0.5, "sigma": 0.3}
    diffuse: ClassVar = True

    def _eval(self, g):
        above, cos_i, cos_o, _, _, dot_xy = _components(g)
        a, b = _a_b(self.sigma)
        lobe = (a + b * jnp.maximum(dot_xy, 0.0) / jnp.maximum(cos_i, cos_o)) / jnp.pi
        return _channels(self.kd, jnp.where(above, lobe, 0.0))


class OrenNayarFull(AbstractLobe):
    """The full Oren-Nayar model (Oren and Nayar 1994, eqs. 29-30: direct term L1 with C1, C2,
    C3, and the interreflection term L2), as f = (L1 + L2) / (E0 cos theta_i):

        f = kd / pi [C1 + cos(dphi) C2 tan(beta) + (1 - |cos(dphi)|) C3 tan((alpha + beta) / 2)]
          + 0.17 kd^2 / pi  sigma^2 / (sigma^2 + 0.13) [1 - cos(dphi) (2 beta / pi)^2]
        C1 = 1 - 0.5 sigma^2 / (sigma^2 + 0.33)
        C2 = 0.45 sigma^2 / (sigma^2 + 0.09) sin(alpha)                      if cos(dphi) >= 0
             0.45 sigma^2 / (sigma^2 + 0.09) (sin(alpha) - (2 beta / pi)^3)  otherwise
        C3 = 0.125 sigma^2 / (sigma^2 + 0.09) (4 alpha beta / pi^2)^2,   dphi = phi_i - phi_o

    sigma is bounded by 0.6: beyond ~0.67 the direct bracket turns negative in the forward
    direction at the horizon (with dphi = pi and alpha = beta -> pi/2 it tends to
    C1 - (6 / pi) 0.45 sigma^2 / (sigma^2 + 0.09), -0.16 at sigma = 1), which the kd^2 term
    does not make up for small kd (a grid search of the paper's formula).
    sigma = 0 is Lambert.  Reciprocal; no energy claim (albedo up to 1.05, module notes).
    """

    kd: jnp.ndarray
    sigma: jnp.ndarray

    bounds: ClassVar = {**_KD, "sigma": (0.0, 0.6)}
    per_channel: ClassVar = frozenset({"kd"})
    generic_start: ClassVar = {"kd": 0.5, "sigma": 0.3}
    diffuse: ClassVar = True

    def _eval(self, g):
        above, cos_i, cos_o, sin_i, sin_o, dot_xy = _components(g)
        theta_i, theta_o = safe_atan2(sin_i, cos_i), safe_atan2(sin_o, cos_o)
        alpha, beta = jnp.maximum(theta_i, theta_o), jnp.minimum(theta_i, theta_o)
        cos_max, sin_max = jnp.maximum(cos_i, cos_o), jnp.maximum(sin_i, sin_o)
        # theta / sin(theta) -> 1 at the pole; beta / sin(alpha) <= it stays bounded too.
        r_i, r_o = safe_div(theta_i, sin_i, 1.0), safe_div(theta_o, sin_o, 1.0)
        beta_over_sin_max = safe_div(beta, sin_max, 1.0)
        s2 = self.sigma * self.sigma
        c1, b = _a_b(self.sigma)
        c3 = 0.125 * s2 / (s2 + 0.09) * (4.0 / jnp.pi**2) ** 2
        two_b = 2.0 * beta / jnp.pi
        c2_term = b * (dot_xy - two_b**2 * (2.0 / jnp.pi) * beta_over_sin_max * jnp.minimum(dot_xy, 0.0)) / cos_max
        tan_half = (sin_i + sin_o) / (cos_i + cos_o)
        ab = alpha * beta
        c3_term = c3 * ab * (ab - jnp.abs(dot_xy) * r_i * r_o) * tan_half
        direct = (c1 + c2_term + c3_term) / jnp.pi
        cos_dphi_beta2 = (4.0 / jnp.pi**2) * dot_xy * jnp.minimum(r_i, r_o) * beta_over_sin_max
        inter = 0.17 / jnp.pi * s2 / (s2 + 0.13) * (1.0 - cos_dphi_beta2)
        kd = jnp.atleast_1d(self.kd)
        return jnp.where(above[..., None], direct[..., None] * kd + inter[..., None] * kd * kd, 0.0)
