"""The Disney principled BRDF (Burley 2012), as Disney's BRDF Explorer writes it (disney.brdf).

A diffuse lobe with retro-reflection, blended towards a Hanrahan-Krueger-like subsurface
term; an anisotropic GGX specular with Schlick Fresnel towards a tinted colour; a sheen
lobe; a GTR1 clearcoat.  All eleven parameters are the artist-facing ones in [0, 1].
"""
from typing import ClassVar

import jax.numpy as jnp

from . import distributions as dist
from ..numerics import safe_sqrt
from .base import AbstractLobe, above_horizon

# disney.brdf floors both specular widths here; below roughness ~0.03 only the diffuse
# retro-reflection still sees roughness.
_MIN_SPECULAR_ALPHA = 0.001
# Its clearcoat: GTR1 width lerp(0.1, 0.001, clearcoat_gloss), F0 = 0.04 (ior 1.5), Smith
# masking at alpha 0.25, a fixed weight of 0.25.
_CLEARCOAT_ALPHA = (0.1, 0.001)
_CLEARCOAT_F0 = 0.04
_CLEARCOAT_G_ALPHA = 0.25
_CLEARCOAT_WEIGHT = 0.25
# The luminance weights of disney.brdf's Cdlum, for RGB.
_RGB_LUMINANCE = (0.3, 0.6, 0.1)


def _schlick_weight(cos):
    """(1 - cos)^5, the source's SchlickFresnel(u)."""
    m = jnp.clip(1.0 - cos, 0.0, 1.0)
    m2 = m * m
    return m2 * m2 * m


def _mix(a, b, t):
    return a + (b - a) * t


def _luminance(colour):
    """disney.brdf's Cdlum for three channels; for any other count, the mean (no weights exist)."""
    if colour.shape[-1] == 3:
        return jnp.sum(colour * jnp.asarray(_RGB_LUMINANCE, dtype=colour.dtype), axis=-1)
    return jnp.mean(colour, axis=-1)


def _tint(colour):
    """colour / luminance (hue and saturation only), 1 where the luminance is 0 (double where)."""
    lum = _luminance(colour)
    positive = lum > 0
    return jnp.where(positive, colour / jnp.where(positive, lum, 1.0), 1.0)


def _gtr1(cos2_h, sin2_h, alpha):
    """Berry's GTR1 (gamma = 1): (a^2 - 1) / (pi log(a^2) (1 + (a^2 - 1) cos^2 theta_h)).

    1 + (a^2 - 1) cos^2 is written sin^2 + a^2 cos^2, which has no cancellation near the pole
    (where it is a^2, 1e-6 at gloss 1).  alpha stays in [0.001, 0.1], away from the source's
    alpha >= 1 branch, so log(a^2) < 0 is never 0.
    """
    a2 = alpha * alpha
    return (a2 - 1.0) / (jnp.pi * jnp.log(a2) * (sin2_h + a2 * cos2_h))


def _smith_ggx_aniso_separable(wi, wo, alpha_x, alpha_y):
    """smithG_GGX_aniso(L) smithG_GGX_aniso(V) = G1(wi) G1(wo) / (4 cos_i cos_o):
    1 / ((z_i + root_i)(z_o + root_o)), root = sqrt(z^2 + (ax x)^2 + (ay y)^2)."""

    def shadow(w):
        z = w[..., 2]
        x = alpha_x * w[..., 0]
        y = alpha_y * w[..., 1]
        return z + safe_sqrt(z * z + x * x + y * y)

    return 1.0 / (shadow(wi) * shadow(wo))


class Disney(AbstractLobe):
    """Disney principled BRDF, Burley 2012 ("Physically-based shading at Disney"), as in
    Disney's BRDF Explorer (disney.brdf):

        f = ((1/pi) lerp(Fd, ss, subsurface) Cd + Fsheen) (1 - metallic)
            + Ds Gs Fs + 0.25 clearcoat Dr Gr Fr
        Fd = (1 + (Fd90 - 1) FL)(1 + (Fd90 - 1) FV), Fd90 = 0.5 + 2 roughness cos^2 theta_d
        ss = 1.25 (Fss (1 / (cos_i + cos_o) - 0.5) + 0.5), Fss as Fd with Fss90 = roughness cos^2 theta_d
        FL = (1 - cos_i)^5, FV = (1 - cos_o)^5, FH = (1 - cos theta_d)^5
        Ds = anisotropic GGX (GTR2) with ax = max(0.001, r^2 / aspect), ay = max(0.001, r^2 aspect),
             aspect = sqrt(1 - 0.9 anisotropic), r = roughness
        Gs = G1(wi) G1(wo) / (4 cos_i cos_o), separable Smith GGX at (ax, ay)
        Fs = lerp(Cspec0, 1, FH), Cspec0 = lerp(0.08 specular lerp(1, Ctint, specular_tint), Cd, metallic)
        Fsheen = FH sheen lerp(1, Ctint, sheen_tint), Ctint = Cd / lum(Cd) (1 where lum = 0)
        Dr = GTR1(theta_h; lerp(0.1, 0.001, clearcoat_gloss)), Fr = lerp(0.04, 1, FH),
        Gr = separable Smith GGX at alpha 0.25

    Cd = base_color is taken as linear (the Explorer's mon2lin gamma belongs to its colour
    picker); lum = 0.3 R + 0.6 G + 0.1 B for three channels, the channels' mean otherwise.
    The specular's Smith masking is the current disney.brdf's: at (ax, ay), without the
    2012 notes' remapping of roughness to (0.5 + 0.5 r)^2.  Reciprocal (every term is
    symmetric in wi and wo); not energy conserving: the retro-reflection and the sheen lift
    the albedo above 1 at grazing angles.
    """

    base_color: jnp.ndarray
    metallic: jnp.ndarray
    subsurface: jnp.ndarray
    specular: jnp.ndarray
    specular_tint: jnp.ndarray
    roughness: jnp.ndarray
    anisotropic: jnp.ndarray
    sheen: jnp.ndarray
    sheen_tint: jnp.ndarray
    clearcoat: jnp.ndarray
    clearcoat_gloss: jnp.ndarray

    # roughness >= 0.01 keeps roughness^2 >= 1e-4, the other lobes' smallest alpha.
    bounds: ClassVar = {
        "base_color": (0.0, 1.0),
        "metallic": (0.0, 1.0),
        "subsurface": (0.0, 1.0),
        "specular": (0.0, 1.0),
        "specular_tint": (0.0, 1.0),
        "roughness": (0.01, 1.0),
        "anisotropic": (0.0, 1.0),
        "sheen": (0.0, 1.0),
        "sheen_tint": (0.0, 1.0),
        "clearcoat": (0.0, 1.0),
        "clearcoat_gloss": (0.0, 1.0),
    }
    per_channel: ClassVar = frozenset({"base_color"})
    # disney.brdf's defaults, with a grey base colour and no anisotropy: a fit should find
    # those from the data.
    generic_start: ClassVar = {
        "base_color": 0.5,
        "metallic": 0.0,
        "subsurface": 0.0,
        "specular": 0.5,
        "specular_tint": 0.0,
        "roughness": 0.5,
        "anisotropic": 0.0,
        "sheen": 0.0,
        "sheen_tint": 0.5,
        "clearcoat": 0.0,
        "clearcoat_gloss": 1.0,
    }
    isotropic: ClassVar = False
    # The specular and sheen tints divide base_color by its luminance, a sum over channels.
    independent_channels: ClassVar = False
    diffuse: ClassVar = True

    def _eval(self, g):
        above = above_horizon(g)
        # Below the horizon every direction is moved to the normal, where all terms are
        # finite, and the result is zeroed there (double where).
        pole = jnp.asarray([0.0, 0.0, 1.0], dtype=jnp.result_type(g.wi))
        safe_vec = lambda v: jnp.where(above[..., None], v, pole)  # noqa: E731
        wi, wo, h = safe_vec(g.wi), safe_vec(g.wo), safe_vec(g.h)
        cos_i, cos_o, cos_h = wi[..., 2], wo[..., 2], h[..., 2]
        cos_d = jnp.where(above, g.cos_d, 1.0)
        sin2_h = h[..., 0] * h[..., 0] + h[..., 1] * h[..., 1]

        colour = self.base_color
        tint = _tint(colour)
        r = self.roughness
        f_l, f_v, f_h = _schlick_weight(cos_i), _schlick_weight(cos_o), _schlick_weight(cos_d)

        cos2_d = cos_d * cos_d
        fd90 = 0.5 + 2.0 * cos2_d * r
        fd = _mix(1.0, fd90, f_l) * _mix(1.0, fd90, f_v)
        fss90 = cos2_d * r
        fss = _mix(1.0, fss90, f_l) * _mix(1.0, fss90, f_v)
        ss = 1.25 * (fss * (1.0 / (cos_i + cos_o) - 0.5) + 0.5)
        diffuse = _mix(fd, ss, self.subsurface) / jnp.pi

        aspect = jnp.sqrt(1.0 - 0.9 * self.anisotropic)
        ax = jnp.maximum(_MIN_SPECULAR_ALPHA, r * r / aspect)
        ay = jnp.maximum(_MIN_SPECULAR_ALPHA, r * r * aspect)
        d_g_specular = dist.ggx_aniso_d(h, ax, ay) * _smith_ggx_aniso_separable(wi, wo, ax, ay)
        spec0 = _mix(0.08 * self.specular * _mix(1.0, tint, self.specular_tint), colour, self.metallic)
        fresnel = _mix(spec0, 1.0, f_h[..., None])

        sheen = f_h[..., None] * self.sheen * _mix(1.0, tint, self.sheen_tint)

        coat_alpha = _mix(_CLEARCOAT_ALPHA[0], _CLEARCOAT_ALPHA[1], self.clearcoat_gloss)
        coat = (
            _CLEARCOAT_WEIGHT
            * self.clearcoat
            * _gtr1(cos_h * cos_h, sin2_h, coat_alpha)
            * dist.ggx_uncorrelated_visibility(cos_i, cos_o, _CLEARCOAT_G_ALPHA)
            * _mix(_CLEARCOAT_F0, 1.0, f_h)
        )

        value = (
            (diffuse[..., None] * colour + sheen) * (1.0 - self.metallic)
            + d_g_specular[..., None] * fresnel
            + coat[..., None]
        )
        return jnp.where(above[..., None], value, 0.0)
