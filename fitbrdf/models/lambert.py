"""Lambertian diffuse reflection."""
from typing import ClassVar

import jax.numpy as jnp

from .base import AbstractLobe, _channels, above_horizon


class Lambert(AbstractLobe):
    """f_r = kd / pi (Lambert 1760).  Directional albedo is kd at every angle.

    Reciprocal; energy conserving for kd <= 1, which the bounds enforce.
    """

    kd: jnp.ndarray
    bounds: ClassVar = {"kd": (0.0, 1.0)}
    per_channel: ClassVar = frozenset({"kd"})
    generic_start: ClassVar = {"kd": 0.3}
    energy_conserving: ClassVar = "everywhere (kd <= 1)"
    diffuse: ClassVar = True

    def _eval(self, g):
        return _channels(self.kd, jnp.where(above_horizon(g), 1.0 / jnp.pi, 0.0))

    def closed_form_albedo(self, cos_theta):
        # kd / pi times the hemisphere's projected solid angle pi; zero where the direction is
        # not above the horizon, as f is (above_horizon).  A fit measures the albedo on an
        # angle grid at every start and differentiates it in its energy stage: integrated,
        # this lobe's part took 0.7 s of compiles and carried a quadrature error of 6e-8.
        eps = jnp.finfo(jnp.result_type(cos_theta)).eps
        return _channels(self.kd, jnp.where(cos_theta > eps, 1.0, 0.0))
