"""Every registered lobe, fitted from its generic start to data made from other parameters.

The truth moves every parameter away from the generic start (scales per channel, widths by a
factor, bounded values towards the middle of their range), so the fit has work to do.  The
loss must reach zero; parameters must come back to 1e-3 where the data identifies them.  A
parameter is unidentifiable when it takes part in a direction the data cannot see: an
eigenvector of J^T J at the truth, in relative parameter changes (d ln p), whose eigenvalue is
below 1e-9 of the largest (Lafortune's ks against the scale of (cxy, cz); Ashikhmin-Shirley's
diffuse, which sees only rd (1 - rs); Disney's base colour, metallic, specular and tint, of
which only the diffuse and specular colours are seen).  Those are listed in the failure
message, not hidden.  Where such a direction exists the null set is curved, and following it
moves the other parameters a little too (Disney's sheen by 3%), so they are held to 5%.

With 2% multiplicative noise the identifiable parameters must land within three of their
reported standard errors (the sandwich estimate of fitbrdf.fit.uncertainty).

Anisotropic lobes are sampled with each pair of the (isotropic) half/difference grid rotated
about the normal by its own angle: the grid's pairs all have phi_h = 0, where an anisotropic
lobe shows only one of its widths.
"""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fitbrdf import LOBES, make_model
from fitbrdf.fit import Layout, fit
from fitbrdf.models.base import is_scale_parameter
from fitbrdf.synthetic import synthesize

GRID = (24, 12, 12)
# Each fit costs 10-25 s of compiling on a 2-core CPU, so the timed suite fits one lobe of
# each mechanism the fit must handle: a microfacet lobe; an anisotropic one with its fitted
# rotation; a null direction (Lafortune's scale).  Every registered lobe runs in
# benchmarks/checks/test_fit_every_lobe.py (pytest benchmarks/checks).
REPRESENTATIVE = ["ggx", "beckmann-aniso", "lafortune"]
CHANNEL_FACTORS = np.array([1.0, 0.8, 0.6])
NULL_EIGENVALUE = 1e-9
NULL_COMPONENT = 0.01
FD_STEP = 1e-5
TOLERANCE, TOLERANCE_DEGENERATE = 1e-3, 0.05
NOISE = 0.02


def truth_params(name: str) -> dict:
    cls = LOBES[name]
    params = {}
    for p, (lo, hi) in cls.bounds.items():
        start = float(cls.generic_start[p])
        if is_scale_parameter((lo, hi)):
            value = float(np.clip(start * 0.6, lo, hi))
        elif lo is not None and hi is not None:
            value = start + 0.2 * ((lo + hi) / 2.0 - start) + 0.1 * (hi - lo) * (start <= (lo + hi) / 2.0)
            value = float(np.clip(value, lo + 0.05 * (hi - lo), hi - 0.05 * (hi - lo)))
        else:
            value = 0.7 * start
        params[f"{name}.{p}"] = (value * CHANNEL_FACTORS).tolist() if p in cls.per_channel else value
    return params


def unidentifiable(model, samples) -> tuple[set[str], bool]:
    layout = Layout.of(model)
    wi, wo, y = jnp.asarray(samples.wi), jnp.asarray(samples.wo), jnp.asarray(samples.value)
    w = jnp.sqrt(jnp.asarray(samples.weight))[:, None]

    def residuals(u):
        f = layout.to_model(u)(wi, wo)
        return (w * (jnp.log1p(f * wi[:, 2:3]) - jnp.log1p(y * wi[:, 2:3]))).ravel()

    u = layout.to_unconstrained(model)
    # Central differences of one compiled forward evaluation: compiling the forward-mode
    # Jacobian cost more than the fit it checks.  Their error, ~1e-10 relative, puts a null
    # direction's eigenvalue near 1e-20 of the largest, far below NULL_EIGENVALUE.
    step = FD_STEP * np.eye(u.size)
    both = np.asarray(jax.jit(jax.vmap(residuals))(jnp.concatenate([u + step, u - step])))
    jac_u = (both[:u.size] - both[u.size:]).T / (2.0 * FD_STEP)
    # d p / d u per element, then columns per d ln p = p / (d p / d u) du.
    slope = np.concatenate([np.ravel(jax.vmap(jax.grad(e.physical))(jnp.ravel(u[e.start:e.start + e.size])))
                            for e in layout.entries])
    physical = np.concatenate([np.ravel(e.physical(u[e.start:e.start + e.size])) for e in layout.entries])
    jac = jac_u * (physical / slope)[None, :]
    eigenvalues, vectors = np.linalg.eigh(jac.T @ jac)
    null = vectors[:, eigenvalues < NULL_EIGENVALUE * eigenvalues.max()]
    hidden = np.any(np.abs(null) > NULL_COMPONENT, axis=1)
    names = layout.names()
    return {names[i].split("[")[0] for i in np.flatnonzero(hidden)}, null.shape[1] > 0


def rotated_about_normal(samples):
    rng = np.random.default_rng(7)
    phi = rng.uniform(0.0, 2.0 * np.pi, samples.n)
    c, s = np.cos(phi)[:, None], np.sin(phi)[:, None]

    def rotate(v):
        return np.concatenate([c * v[:, :1] - s * v[:, 1:2], s * v[:, :1] + c * v[:, 1:2], v[:, 2:]], axis=1)

    return dataclasses.replace(samples, wi=rotate(samples.wi), wo=rotate(samples.wo))


def truth_samples(name, noise=0.0, seed=0):
    truth = make_model(name, truth_params(name))
    samples = synthesize(truth, GRID, source=f"{name}-truth")
    if not truth.isotropic:
        samples = rotated_about_normal(samples)
        samples = samples.with_values(np.asarray(truth(samples.wi, samples.wo)))
    if noise:
        rng = np.random.default_rng(seed)
        samples = samples.with_values(np.maximum(samples.value * (1.0 + noise * rng.standard_normal(samples.value.shape)),
                                                 0.0))
    return truth, samples


def check_recovery(name):
    truth, samples = truth_samples(name)
    # Some truths break energy conservation (Cook-Torrance's pi form, SGD's scale): recovery
    # is asked of the unconstrained fit; tests/test_fit.py tests the constraint.
    result = fit(samples, name, "log", preset="exact", energy=False)
    assert result.converged, result.stages
    assert result.loss_value < 1e-6, (result.loss_value, result.params())
    hidden, degenerate = unidentifiable(truth, samples)
    fitted = result.params()
    errors = {k: float(np.max(np.abs(np.asarray(fitted[k]) - np.asarray(v)) / np.maximum(np.abs(np.asarray(v)), 1e-3)))
              for k, v in truth.params().items() if k not in hidden}
    tolerance = TOLERANCE_DEGENERATE if degenerate else TOLERANCE
    assert max(errors.values(), default=0.0) < tolerance, (errors, hidden)


def noisy_z_scores(name, noise=NOISE, seed=1) -> tuple[dict, bool]:
    """(fit - truth) / standard error of every identifiable parameter, fitted to data with
    multiplicative Gaussian noise; and whether the model has a null direction."""
    truth, samples = truth_samples(name, noise, seed)
    result = fit(samples, name, "log", preset="exact", energy=False)
    assert result.converged, result.stages
    hidden, degenerate = unidentifiable(truth, samples)
    fitted, errors = result.params(), result.uncertainty["standard_errors"]
    return {k: (np.asarray(fitted[k]) - np.asarray(v)) / np.asarray(errors[k])
            for k, v in truth.params().items() if k not in hidden}, degenerate


def check_noisy_recovery(name):
    z, _ = noisy_z_scores(name)
    worst = {k: float(np.max(np.abs(v))) for k, v in z.items()}
    assert max(worst.values(), default=0.0) <= 3.0, worst


@pytest.mark.parametrize("name", REPRESENTATIVE)
def test_fit_recovers_representative_lobes_from_their_generic_start(name):
    check_recovery(name)


@pytest.mark.parametrize("name", REPRESENTATIVE)
def test_noisy_fit_of_representative_lobes_is_within_three_standard_errors(name):
    check_noisy_recovery(name)

