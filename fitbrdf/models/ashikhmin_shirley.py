"""The lobes of Ashikhmin and Shirley 2000 ("An anisotropic Phong BRDF model", Journal of
Graphics Tools 5(2)): the diffuse term (`AshikhminShirleyDiffuse`) and the specular one, eq. 4:

    f = sqrt((nu + 1)(nv + 1)) / (8 pi) (h.n)^e / ((h.k) max(cos_i, cos_o)) F(h.k)
    e = (nu (h.u)^2 + nv (h.v)^2) / (1 - (h.n)^2),   F = Rs + (1 - Rs) (1 - h.k)^5

nu along the tangent U, nv along the bitangent V, h.k = cos theta_d.  (h.n)^e is evaluated
as exp((nu h_x^2 + nv h_y^2) L) with L = ln(h_z) / (h_x^2 + h_y^2), which tends to -1/2 at
h = n, where e itself is 0 / 0: near there L comes from the series of ln(1 - s) / (2 s),
s = h_x^2 + h_y^2 (double where), so values and gradients stay finite at the pole.

Energy: sqrt((nu + 1)(nv + 1)) / (2 pi) (h.n)^e is a normalised density of half vectors, so f
is that density mapped to wi (a factor 1 / (4 h.k)) times F / max(cos_i, cos_o); the albedo
is then the integral of density * F cos_i / max(cos_i, cos_o) <= 1 for Rs <= 1, which the
bounds enforce (checked by quadrature in tests/test_models_diffuse_lobes.py).  Reciprocal.
"""
from typing import ClassVar

import jax.numpy as jnp

from .base import ROTATION_BOUNDS, AbstractLobe, _channels, above_horizon
from .distributions import schlick_fresnel

_N_BOUNDS = (1.0, 1e4)
# Below this s the series -1/2 - s/4 - s^2/6 - s^3/8 of ln(1 - s) / (2 s) is exact to 1e-13,
# and above it ln(h_z) / s loses nothing to cancellation.
_SERIES_S = 1e-3
_CLAIM = "everywhere (rs <= 1; the half-vector density is normalised)"


def _specular(g, rs, nu, nv):
    above = above_horizon(g)
    safe = lambda x: jnp.where(above, x, 1.0)  # noqa: E731
    cos_i, cos_o, cos_h, cos_d = safe(g.cos_i), safe(g.cos_o), safe(g.cos_h), safe(g.cos_d)
    hx2 = jnp.where(above, g.h[..., 0], 0.0) ** 2
    hy2 = jnp.where(above, g.h[..., 1], 0.0) ** 2
    s = hx2 + hy2
    far = s > _SERIES_S
    log_over_s = jnp.where(far, jnp.log(cos_h) / jnp.where(far, s, 1.0),
                           -0.5 - s * (0.25 + s * (1.0 / 6.0 + s * 0.125)))
    lobe = (jnp.sqrt((nu + 1.0) * (nv + 1.0)) / (8.0 * jnp.pi)
            * jnp.exp((nu * hx2 + nv * hy2) * log_over_s) / (cos_d * jnp.maximum(cos_i, cos_o)))
    fresnel = schlick_fresnel(cos_d[..., None], jnp.atleast_1d(rs))
    return jnp.where(above[..., None], lobe[..., None] * fresnel, 0.0)


class AshikhminShirley(AbstractLobe):
    """Isotropic specular lobe of Ashikhmin and Shirley 2000 (eq. 4 with nu = nv = n):

        f = (n + 1) / (8 pi) cos^n theta_h / (cos theta_d max(cos_i, cos_o)) F(cos theta_d)

    rs (the paper's Rs, a colour) is Schlick's F0.  Reciprocal; energy conserving.
    """

    rs: jnp.ndarray
    n: jnp.ndarray

    bounds: ClassVar = {"rs": (0.0, 1.0), "n": _N_BOUNDS}
    per_channel: ClassVar = frozenset({"rs"})
    generic_start: ClassVar = {"rs": 0.5, "n": 100.0}
    energy_conserving: ClassVar = _CLAIM

    def _eval(self, g):
        return _specular(g, self.rs, self.n, self.n)


class AshikhminShirleyAniso(AbstractLobe):
    """Anisotropic specular lobe of Ashikhmin and Shirley 2000 (eq. 4; nu along U, nv along V).

    The formula is in the module notes; U and V are turned by `rotation` about the normal.
    Reciprocal; not isotropic (unless nu = nv); energy conserving.
    """

    rs: jnp.ndarray
    nu: jnp.ndarray
    nv: jnp.ndarray
    rotation: jnp.ndarray

    bounds: ClassVar = {"rs": (0.0, 1.0), "nu": _N_BOUNDS, "nv": _N_BOUNDS, "rotation": ROTATION_BOUNDS}
    per_channel: ClassVar = frozenset({"rs"})
    generic_start: ClassVar = {"rs": 0.5, "nu": 100.0, "nv": 20.0, "rotation": 0.0}
    isotropic: ClassVar = False
    energy_conserving: ClassVar = _CLAIM

    def _eval(self, g):
        return _specular(g, self.rs, self.nu, self.nv)


class AshikhminShirleyDiffuse(AbstractLobe):
    """The diffuse term of Ashikhmin and Shirley 2000, eq. 5:

        f = 28 rd / (23 pi) (1 - rs) (1 - (1 - cos_i / 2)^5) (1 - (1 - cos_o / 2)^5)

    In the paper rs is the specular lobe's Rs, so that the diffuse layer gets the light the
    coating lets through; as a lobe of its own it has its own rs (equal to the specular one's
    for the paper's model).  Reciprocal.  Its albedo is in closed form: the integral of
    (1 - (1 - cos_i / 2)^5) cos_i dwi is 2 pi (1/2 - 5/56) = 23 pi / 28, so
    rho(wo) = rd (1 - rs) (1 - (1 - cos_o / 2)^5) <= rd (1 - rs) 31/32: energy conserving.
    """

    rd: jnp.ndarray
    rs: jnp.ndarray

    bounds: ClassVar = {"rd": (0.0, 1.0), "rs": (0.0, 1.0)}
    per_channel: ClassVar = frozenset({"rd", "rs"})
    generic_start: ClassVar = {"rd": 0.5, "rs": 0.05}
    diffuse: ClassVar = True
    energy_conserving: ClassVar = "everywhere (rd <= 1; albedo rd (1 - rs) (1 - (1 - cos_o / 2)^5))"

    def _eval(self, g):
        above = above_horizon(g)
        grazing = lambda c: 1.0 - (1.0 - 0.5 * jnp.where(above, c, 1.0)) ** 5  # noqa: E731
        lobe = 28.0 / (23.0 * jnp.pi) * grazing(g.cos_i) * grazing(g.cos_o)
        colour = jnp.atleast_1d(self.rd) * (1.0 - jnp.atleast_1d(self.rs))
        return _channels(colour, jnp.where(above, lobe, 0.0))
