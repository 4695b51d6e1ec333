"""Energy conservation of a fit: directional albedo rho(wo) <= 1 at every angle.

No single parameterisation keeps a sum of lobes below 1 (each lobe's own bounds do not add
up), so the constraint is enforced in three steps:

1. every fit measures its largest directional albedo on an angle grid (`max_albedo`);
2. if that exceeds 1, the fit is solved again on the scout's samples, from its optimum scaled
   onto the bound (as in step 3) and for a few dozen steps, with penalty residuals
   ENERGY_WEIGHT * softplus(SHARPNESS (rho(theta_k) - 1)) / SHARPNESS at every grid angle and
   channel, rho from the albedo quadrature at a fixed order (differentiable in the
   parameters).  Smooth, and one residual per angle: with max(0, max_k rho - 1), whose
   derivative jumps at the bound and as the largest angle changes, LM met the optimum but
   never its stopping test (256 steps on measured paper, loss equal to 1e-12);
3. what the penalty leaves (a penalty trades a small violation against the data) is
   removed by scaling the lobes' linear scale parameters (kd, ks, ...) down by rho_max per
   channel, which albedo is proportional to.

Data that is itself energy conserving never reaches step 2, so the common fit pays only the
measurement.
"""
from __future__ import annotations

import jax
import numpy as np

from .. import albedo

# Polar angles of the grid (and azimuths for anisotropic models): 0 to 89 degrees, where
# every registered lobe's albedo peaks (Ward and Oren-Nayar rise towards the horizon).
N_ANGLES, N_AZIMUTHS, THETA_MAX = 16, 4, np.radians(89.0)
ORDER = 1
ENERGY_WEIGHT = 100.0
# The softplus turns over within 1 / SHARPNESS of the bound, which is how far below 1 it
# leaves a fit the data push against it; 0.01 below, its residual is ENERGY_WEIGHT e^-100.
SHARPNESS = 1e4
# A measured maximum within this of 1 is quadrature error, not a violation.
SLACK = 1e-6


_GRID = {"n_angles": N_ANGLES, "theta_max": THETA_MAX, "n_phi": N_AZIMUTHS, "order": ORDER}


def max_albedo(model):
    """(largest rho_hd per channel (C,), the polar angle where it occurs (C,)); traceable."""
    return albedo.max_directional_albedo(model, **_GRID)


def penalty(model):
    """(K C,) residuals, zero wherever the albedo is <= 1."""
    rho, _ = albedo.albedo_grid(model, **_GRID)
    return (ENERGY_WEIGHT / SHARPNESS) * jax.nn.softplus(SHARPNESS * (rho - 1.0)).ravel()


def scale_down(model, entries, factor):
    """The model with its affine scale parameters divided by factor (C,) where factor > 1."""
    from .init import _set

    divide = np.maximum(np.asarray(factor, dtype=float), 1.0)
    for index, name in entries:
        model = _set(model, index, name, np.asarray(getattr(model.lobes[index], name)) / divide)
    return model
