"""Energy conservation of a fit: directional albedo rho(wo) <= 1 at every angle.

No single parameterisation keeps a sum of lobes below 1 (each lobe's own bounds do not add
up), but albedo is proportional to each lobe's linear scale parameter (kd, ks, ...), per
channel.  So:

1. every fit measures its largest directional albedo on an angle grid (`max_albedo`);
2. if that exceeds 1, the fit is solved again on the scout's samples, from its optimum, with
   the model of every step projected onto the bound (`feasible`): its scale parameters
   divided, per channel, by the largest albedo where that is over 1, rho from the albedo
   quadrature at a fixed order (differentiable in the parameters).  The data residuals are
   the projected model's, so the solve minimises the loss over energy-conserving models, with
   the bound held exactly at every step.  What the projection cannot reach (a lobe without a
   scale parameter in which it is affine) gets penalty residuals ENERGY_WEIGHT (rho - 1)_+;
3. the result is projected again (`scale_down`).

The penalty this replaced, ENERGY_WEIGHT softplus(1e4 (rho - 1)) / 1e4 at every angle and
channel, held the bound only as a stiff wall, which Levenberg-Marquardt walked along in small
steps: 10-128 steps (the cap) on the 30 energy-breaking files of benchmarks/batch_merl.py.

Data that is itself energy conserving never reaches step 2, so the common fit pays only the
measurement.
"""
from __future__ import annotations

import functools

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from .. import albedo

# Polar angles of the grid (and azimuths for anisotropic models): 0 to 89 degrees, where
# every registered lobe's albedo peaks (Ward and Oren-Nayar rise towards the horizon).
N_ANGLES, N_AZIMUTHS, THETA_MAX = 16, 4, np.radians(89.0)
ORDER = 1
ENERGY_WEIGHT = 100.0
# A measured maximum within this of 1 is quadrature error, not a violation.
SLACK = 1e-6


_GRID = {"n_angles": N_ANGLES, "theta_max": THETA_MAX, "n_phi": N_AZIMUTHS, "order": ORDER}


def max_albedo(model):
    """(largest rho_hd per channel (C,), the polar angle where it occurs (C,)); traceable."""
    return albedo.max_directional_albedo(model, **_GRID)


def feasible(model, entries):
    """(the model with its scale parameters `entries` ((lobe index, name) pairs) divided, per
    channel, by its largest albedo where that is over 1; penalty residuals (K C,) for the albedo
    the projected model leaves over 1 + SLACK: that of lobes without a scale parameter).
    Traceable."""
    per_lobe, _ = albedo.lobe_albedo_grids(model, **_GRID)
    factor = jnp.maximum(jnp.max(functools.reduce(jnp.add, per_lobe), axis=0), 1.0)
    scaled = {index for index, _ in entries}
    left = functools.reduce(jnp.add, [rho / factor if k in scaled else rho for k, rho in enumerate(per_lobe)])
    for index, name in entries:
        model = eqx.tree_at(lambda m: getattr(m.lobes[index], name), model, getattr(model.lobes[index], name) / factor)
    return model, ENERGY_WEIGHT * jnp.maximum(left - (1.0 + SLACK), 0.0).ravel()


def scale_down(model, entries, factor):
    """The model with its affine scale parameters divided by factor (C,) where factor > 1."""
    from .init import _set

    divide = np.maximum(np.asarray(factor, dtype=float), 1.0)
    for index, name in entries:
        model = _set(model, index, name, np.asarray(getattr(model.lobes[index], name)) / divide)
    return model
