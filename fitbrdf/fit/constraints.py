"""Energy conservation of a fit: directional albedo rho(wo) <= 1 at every angle.

No single parameterisation keeps a sum of lobes below 1 (each lobe's own bounds do not add
up), so the constraint is enforced in three steps:

1. every fit measures its largest directional albedo on an angle grid (`albedo_on_grid`);
2. if that exceeds 1, the fit is solved again (fitbrdf.fit.solve._energy_solve), from its
   optimum scaled onto the bound (as in step 3), as least squares under the inequality
   constraints rho(theta_k) <= 1 at every grid angle and channel (`albedo_on_grid`, the albedo
   quadrature at a fixed order, differentiable in the parameters), by scipy's SLSQP;
3. what the solve leaves above 1 (its feasibility tolerance) is removed by scaling the
   lobes' linear scale parameters (kd, ks, ...) down by rho_max per channel, which albedo is
   proportional to.

Data that is itself energy conserving never reaches step 2, so the common fit pays only the
measurement.
"""
from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from .. import albedo

# Polar angles of the grid (and azimuths for anisotropic models): 0 to 89 degrees, where
# every registered lobe's albedo peaks (Ward and Oren-Nayar rise towards the horizon).
N_ANGLES, N_AZIMUTHS, THETA_MAX = 16, 4, np.radians(89.0)
ORDER = 1
# A measured maximum within this of 1 is quadrature error, not a violation.
SLACK = 1e-6


_GRID = {"n_angles": N_ANGLES, "theta_max": THETA_MAX, "n_phi": N_AZIMUTHS, "order": ORDER}


def albedo_on_grid(model):
    """(rho_hd at every grid angle and channel (K, C), its largest per channel (C,), the polar
    angle where that occurs (C,)); traceable."""
    rho, theta = albedo.albedo_grid(model, **_GRID)
    best = jnp.argmax(rho, axis=0)
    return rho, jnp.take_along_axis(rho, best[None], axis=0)[0], theta[best]


def scale_down(model, entries, factor):
    """The model with its affine scale parameters divided by factor (C,) where factor > 1."""
    from .init import _set

    divide = np.maximum(np.asarray(factor, dtype=float), 1.0)
    for index, name in entries:
        model = _set(model, index, name, np.asarray(getattr(model.lobes[index], name)) / divide)
    return model
