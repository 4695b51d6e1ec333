"""What every BRDF lobe is: a small pure equinox module holding physical parameter values.

A lobe declares, as class variables, each parameter's bounds and whether it has one value per
colour channel or one shared value, plus the physical properties it claims (reciprocity,
energy conservation and over which region, isotropy).  `LobeSum` adds lobes (BRDFs are
linear in the lobes they are made of).

Two things every lobe gets from `AbstractLobe.eval` rather than from its own formula:
  - shape parameters per channel: when the shared parameters (widths, exponents, f0) hold one
    value per channel, the lobe is evaluated channel by channel (a vmap over the channel axis),
    so that no formula needs to know ("channel_shapes='separate'" in the registry);
  - a rotation of the tangent frame: a lobe with a parameter named 'rotation' (radians) sees
    the directions turned by -rotation about the normal, i.e. its tangent U turned by +rotation.
"""
from __future__ import annotations

import abc
from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..errors import ParameterError
from ..geometry import LocalGeometry, local_geometry

Bounds = tuple[float | None, float | None]

CHANNEL_SHAPES = ("shared", "separate")
# A half turn maps an anisotropic lobe onto itself (its D and masking are even in x and y), so
# [-pi/2, pi/2] holds every orientation (its ends are the same one); the fit's sine transform
# keeps a rotation there.
ROTATION_BOUNDS: Bounds = (-0.5 * np.pi, 0.5 * np.pi)


class AbstractLobe(eqx.Module):
    """One lobe f_r(wi, wo) in 1/sr; `__call__` takes unit directions, `eval` shared geometry.

    Subclasses set:
      bounds:             parameter name -> (lower, upper), None for unbounded; the fields'
                          declaration order is the parameter order.
      per_channel:        names whose value has shape (C,); all others are scalars.
      generic_start:      physical values a fit starts from when nothing better is known.
      reciprocal:         f(wi, wo) == f(wo, wi) for all parameters in the bounds.
      energy_conserving:  where directional albedo <= 1 holds, in words ("" if nowhere).
      isotropic:          unchanged by rotations about the normal.
      independent_channels: channel c of f depends on channel c of the parameters only, so
                          that the shape parameters may be separate per channel (False where
                          the formula mixes channels, as Disney's tint does).
      diffuse:            the lobe has a diffuse term of its own (light into every outgoing
                          direction), so that a material needs no Lambert lobe beside it
                          (fitbrdf.compare.material_spec).
    and implement `_eval`, the formula for shared shape parameters in the lobe's own frame.
    """

    bounds: ClassVar[dict[str, Bounds]]
    per_channel: ClassVar[frozenset[str]]
    generic_start: ClassVar[dict[str, float]]
    reciprocal: ClassVar[bool] = True
    energy_conserving: ClassVar[str] = ""
    isotropic: ClassVar[bool] = True
    independent_channels: ClassVar[bool] = True
    diffuse: ClassVar[bool] = False

    @abc.abstractmethod
    def _eval(self, geometry: LocalGeometry):
        """f_r, shape (..., C), for one value of each shape parameter, in the lobe's frame."""

    def eval(self, geometry: LocalGeometry):
        """f_r, shape (..., C), zero unless both directions are above the horizon."""
        if self.separate_channels:
            return _eval_channel_by_channel(self, geometry)
        if "rotation" in self.bounds:
            geometry = _rotated(geometry, -self.rotation)
        return self._eval(geometry)

    def __call__(self, wi, wo):
        return self.eval(local_geometry(wi, wo))

    def closed_form_albedo(self, cos_theta):
        """rho_hd and rho_dh (..., C) at the polar angles of these cosines, where the lobe has
        them in closed form: fitbrdf.albedo takes them instead of a quadrature.  None where it
        has not."""
        return None

    @property
    def separate_channels(self) -> bool:
        """Whether the shape parameters hold one value per channel (decided by their shapes,
        which are static under jit)."""
        return any(jnp.ndim(getattr(self, p)) > 0 for p in self.bounds if p not in self.per_channel)

    @property
    def n_channels(self) -> int:
        for name in self.bounds:
            if name in self.per_channel:
                return int(jnp.shape(getattr(self, name))[-1])
        return 1

    @classmethod
    def parameter_names(cls) -> tuple[str, ...]:
        return tuple(cls.bounds)

    @classmethod
    def parameter_shape(cls, name: str, n_channels: int, channel_shapes: str = "shared") -> tuple[int, ...]:
        return (n_channels,) if name in cls.per_channel or channel_shapes == "separate" else ()

    @classmethod
    def from_params(cls, params: dict, n_channels: int, label: str | None = None, check: bool = True,
                    channel_shapes: str = "shared"):
        """Build a lobe from physical values (scalars broadcast over channels); checks bounds.

        channel_shapes 'separate' gives every parameter one value per channel.
        """
        label = label or cls.__name__
        if channel_shapes not in CHANNEL_SHAPES:
            raise ParameterError(f"{label}: channel_shapes {channel_shapes!r}; valid: {', '.join(CHANNEL_SHAPES)}")
        if channel_shapes == "separate" and not cls.independent_channels:
            raise ParameterError(f"{label}: {cls.__name__} mixes its channels, so its shape parameters "
                                 "cannot be separate per channel")
        missing = [p for p in cls.bounds if p not in params]
        unknown = [p for p in params if p not in cls.bounds]
        if missing or unknown:
            raise ParameterError(
                f"{label}: parameters {list(cls.bounds)} expected; "
                + (f"missing {missing}" if missing else f"unknown {unknown}")
            )
        values = {}
        for name, (lo, hi) in cls.bounds.items():
            shape = cls.parameter_shape(name, n_channels, channel_shapes)
            raw = params[name]
            if check:
                arr = np.asarray(raw, dtype=float)
                if arr.shape not in ((), shape):
                    raise ParameterError(f"{label}.{name}: shape {arr.shape}, expected {shape or 'a scalar'}")
                if not np.all(np.isfinite(arr)):
                    raise ParameterError(f"{label}.{name}: not finite ({arr})")
                if (lo is not None and np.any(arr < lo)) or (hi is not None and np.any(arr > hi)):
                    raise ParameterError(f"{label}.{name} = {arr} is outside its bounds [{lo}, {hi}]")
            values[name] = jnp.broadcast_to(jnp.asarray(raw, dtype=jnp.result_type(float)), shape)
        return cls(**values)

    def params(self) -> dict[str, np.ndarray]:
        return {name: np.asarray(getattr(self, name)) for name in self.bounds}


def is_scale_parameter(bounds: Bounds) -> bool:
    """Bounds [lo, hi] with lo > 0 spanning two or more decades: a width or sharpness (alpha,
    an exponent), whose natural steps are factors rather than increments."""
    lo, hi = bounds
    return lo is not None and hi is not None and lo > 0 and hi / lo >= 100.0


def above_horizon(g: LocalGeometry):
    """Both directions strictly above the horizon, by more than the dtype's epsilon.

    A unit vector's z is only known to about eps, and smaller cosines (cos(pi/2) = 6e-17, or a
    nearly opposite pair at the horizon) make 1 / (cos_i cos_o) and d normalize(wi + wo)
    overflow float32 in the gradient, giving inf * 0 = NaN.  Every lobe is zero outside.
    """
    eps = jnp.finfo(jnp.result_type(g.cos_i)).eps
    return (g.cos_i > eps) & (g.cos_o > eps)


def _channels(x, per_sample):
    """Scalar-per-sample (...,) times per-channel (C,) or scalar parameter -> (..., C)."""
    return per_sample[..., None] * jnp.atleast_1d(x)


# (x, y, z) -> (y, x, z): with it a turn about the normal is two products and a sum.
# A list, not a numpy array: jit keeps a numpy constant's converted value by its identity,
# whatever the x64 switch was then (see fitbrdf.albedo._gauss).
_SWAP_XY = [1, 0, 2]


def _rotated(g: LocalGeometry, angle) -> LocalGeometry:
    """The geometry turned by `angle` about the normal; the cosines do not change.

    v (c, c, 1) + (v_y, v_x, v_z) (-s, s, 0), exact at angle 0.  Not jnp.stack of the turned
    components (nor a product with the rotation matrix): XLA materialises a stacked (N, 3)
    array between its fusions, which made the anisotropic GGX lobe 4x slower on the CPU; this
    form fuses into the lobe's own loop.
    """
    c, s = jnp.cos(angle), jnp.sin(angle)
    keep = jnp.stack([c, c, jnp.ones_like(c)])
    swap = jnp.stack([-s, s, jnp.zeros_like(s)])

    def turn(v):
        return v * keep + v[..., _SWAP_XY] * swap

    return g._replace(wi=turn(g.wi), wo=turn(g.wo), h=turn(g.h))


def _eval_channel_by_channel(lobe: AbstractLobe, g: LocalGeometry):
    """Channel c of f from channel c of every parameter: a vmap over the channel axis, each
    channel's lobe keeping a one-channel axis on its per-channel parameters."""
    values = {name: getattr(lobe, name) for name in lobe.bounds}
    one_channel = type(lobe)(**{n: v[:, None] if n in lobe.per_channel else v for n, v in values.items()})
    return jax.vmap(lambda single: single.eval(g)[..., 0], out_axes=-1)(one_channel)


class LobeSum(eqx.Module):
    """A material as a sum of labelled lobes; parameter names are 'label.parameter'."""

    lobes: tuple[AbstractLobe, ...]
    labels: tuple[str, ...] = eqx.field(static=True)
    spec: str = eqx.field(static=True)

    @property
    def reciprocal(self) -> bool:
        return all(lobe.reciprocal for lobe in self.lobes)

    @property
    def isotropic(self) -> bool:
        return all(lobe.isotropic for lobe in self.lobes)

    @property
    def n_channels(self) -> int:
        return max(lobe.n_channels for lobe in self.lobes)

    def eval(self, geometry: LocalGeometry):
        total = self.lobes[0].eval(geometry)
        for lobe in self.lobes[1:]:
            total = total + lobe.eval(geometry)
        return total

    def __call__(self, wi, wo):
        return self.eval(local_geometry(wi, wo))

    def params(self) -> dict[str, np.ndarray]:
        return {
            f"{label}.{name}": value
            for label, lobe in zip(self.labels, self.lobes)
            for name, value in lobe.params().items()
        }

    def bounds(self) -> dict[str, Bounds]:
        return {
            f"{label}.{name}": b
            for label, lobe in zip(self.labels, self.lobes)
            for name, b in lobe.bounds.items()
        }
