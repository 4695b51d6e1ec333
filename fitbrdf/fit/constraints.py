"""Energy conservation of a fit: directional albedo rho(wo) <= 1 at every angle.

No single parameterisation keeps a sum of lobes below 1 (each lobe's own bounds do not add
up), but albedo is affine in each lobe's scale parameter (kd, ks, ...), per channel: linear
in most, with an offset in some (Ashikhmin-Shirley's rs is Schlick's F0), coupled across
channels in Disney's base_color (`ScaleEntry`, found by fitbrdf.fit.init._scale_entries).  So:

1. every fit measures its largest directional albedo on an angle grid (`max_albedo`);
2. if that exceeds 1, the fit is solved again on the scout's samples, from its optimum, with
   the model of every step projected onto the bound (`feasible`): its scale parameters
   divided, per channel, by the factor that brings the albedo to 1 where it is over 1, rho
   from the albedo quadrature at a fixed order (differentiable in the parameters).  The data
   residuals are the projected model's, so the solve minimises the loss over energy-conserving
   models, with the bound held exactly at every step.  What the projection cannot reach (the
   albedo of a lobe without a scale parameter, and the offsets) gets penalty residuals;
3. the result is refined on the subset's samples (on every sample without a subset stage) by
   Newton's iterations on the same projected loss (fitbrdf.fit.solve: the scout's samples
   left the constrained optimum of every sample up to 1.4e-3 of the loss away), and projected
   again.

Those penalty residuals, on every lobe's albedo, were how the bound was held before: a stiff
wall, which Levenberg-Marquardt walked along in small steps (10-128, the cap, on the 30
energy-breaking files of benchmarks/batch_merl.py, against 3-46 projected).

Data that is itself energy conserving never reaches step 2, so the common fit pays only the
measurement.
"""
from __future__ import annotations

import functools
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .. import albedo

# Polar angles of the grid (and azimuths for anisotropic models): 0 to 89 degrees, where
# every registered lobe's albedo peaks (Ward and Oren-Nayar rise towards the horizon).
N_ANGLES, N_AZIMUTHS, THETA_MAX = 16, 4, np.radians(89.0)
ORDER = 1
# The lobes without a scale parameter, with the offsets of those with one, get penalty residuals
# ENERGY_WEIGHT softplus(SHARPNESS (rho - 1)) / SHARPNESS: smooth, turning over within
# 1 / SHARPNESS of the bound (a hinge (rho - 1)_+ left Oren-Nayar's full model 2.2 times the
# loss: Levenberg-Marquardt stalls at its corner).  Where they alone reach the bound, the lobes
# with one keep at least MIN_ROOM of albedo to be scaled into.
ENERGY_WEIGHT, SHARPNESS, MIN_ROOM = 100.0, 1e4, 1e-3
# The room the final projection leaves them (fitbrdf.fit.solve), where the penalised lobes
# ended within MIN_ROOM of the bound: only what those leave.
NO_ROOM = 1e-30
# A measured maximum within this of 1 is quadrature error, not a violation.
SLACK = 1e-6


_GRID = {"n_angles": N_ANGLES, "theta_max": THETA_MAX, "n_phi": N_AZIMUTHS, "order": ORDER}


def max_albedo(model):
    """(largest rho_hd per channel (C,), the polar angle where it occurs (C,)); traceable."""
    return albedo.max_directional_albedo(model, **_GRID)


class ScaleEntry(NamedTuple):
    """A lobe's parameter that the projection divides (fitbrdf.fit.init._scale_entries): the
    lobe is affine in it, with an albedo of its own where it is 0 (`offset`: Ashikhmin-
    Shirley's rs, Schlick's F0; Disney's base_color), and one channel's value may change the
    others' (`coupled`: Disney's tints divide base_color by its luminance), where the factor
    is the same for every channel."""

    index: int
    name: str
    offset: bool = False
    coupled: bool = False


def feasible(model, entries, min_room: float = MIN_ROOM):
    """(the model projected onto the bound: its scale parameters `entries` (ScaleEntry) divided
    per channel (by one for every channel where one is coupled) by the factor (C,) that brings
    the albedo to at most 1 at every angle, given the albedo the lobes have without them
    (their offsets, and the lobes without one), leaving them at least min_room; that factor,
    at least 1; penalty residuals (K C,) for that albedo over 1).  Traceable."""
    per_lobe, _ = albedo.lobe_albedo_grids(model, **_GRID)
    offsets = {}
    if any(entry.offset for entry in entries):
        # Affine in the entry: the offset is the albedo's limit at 0, 2 rho(p / 2) - rho(p) (at
        # 0 itself a lobe may switch: Disney's tints divide by a luminance of 0).
        halved = model
        for entry in entries:
            if entry.offset:
                halved = eqx.tree_at(lambda m, e=entry: getattr(m.lobes[e.index], e.name), halved,
                                     getattr(model.lobes[entry.index], entry.name) / 2.0)
        halved_grids, _ = albedo.lobe_albedo_grids(halved, **_GRID)
        offsets = {entry.index: 2.0 * halved_grids[entry.index] - per_lobe[entry.index]
                   for entry in entries if entry.offset}
    scaled = {entry.index for entry in entries}
    zero = jnp.zeros_like(per_lobe[0])
    scalable = functools.reduce(jnp.add, [rho - offsets[k] if k in offsets else rho
                                          for k, rho in enumerate(per_lobe) if k in scaled], zero)
    fixed = functools.reduce(jnp.add, [rho for k, rho in enumerate(per_lobe) if k not in scaled]
                             + list(offsets.values()), zero)
    factor = jnp.maximum(jnp.max(scalable / jnp.maximum(1.0 - fixed, min_room), axis=0), 1.0)
    if any(entry.coupled for entry in entries):
        factor = jnp.full_like(factor, jnp.max(factor))
    for entry in entries:
        model = eqx.tree_at(lambda m, e=entry: getattr(m.lobes[e.index], e.name), model,
                            getattr(model.lobes[entry.index], entry.name) / factor)
    return model, factor, (ENERGY_WEIGHT / SHARPNESS) * jax.nn.softplus(SHARPNESS * (fixed - 1.0)).ravel()


def scale_down(model, entries, factor):
    """The model with its scale parameters `entries` divided by factor (C,) where factor > 1
    (by the largest for every channel where one is coupled)."""
    from .init import _set

    divide = np.maximum(np.asarray(factor, dtype=float), 1.0)
    if any(entry.coupled for entry in entries):
        divide = np.full_like(divide, divide.max())
    for entry in entries:
        model = _set(model, entry.index, entry.name, np.asarray(getattr(model.lobes[entry.index], entry.name)) / divide)
    return model
