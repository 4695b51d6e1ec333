"""Physical parameters <-> one unconstrained vector, through per-bound maps.

  [lo, hi]    ->  lo + (hi - lo) (1 + sin u) / 2      (MINUIT's transform)
  [lo, hi] with lo > 0 and hi / lo >= 100: the same map on log(x) (widths such as alpha:
                  steps act on orders of magnitude)
  [lo, inf)   ->  lo + exp(u)                          (scale parameters)
  (-inf, inf) ->  u
The sine reaches its bounds at finite u.  A sigmoid only approaches them as u -> inf, and a fit
whose optimum lies on a bound (f0 = 1 is common on measured metals) then crawls there: on
measured materials Levenberg-Marquardt took 600-750 steps with a sigmoid and 30-150 with the
sine, to the same loss.  Values on a bound map to a u just inside it, so a start on a bound is
still a valid start.
"""
from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from ..cache import Program
from ..models import LobeSum
from ..models.base import is_scale_parameter

_INSIDE = 1e-9


@dataclasses.dataclass(frozen=True)
class Entry:
    label: str
    name: str
    shape: tuple[int, ...]
    lower: float | None
    upper: float | None
    start: int

    @property
    def size(self) -> int:
        return int(np.prod(self.shape, dtype=int))

    @property
    def key(self) -> str:
        return f"{self.label}.{self.name}"

    def unconstrained(self, physical):
        return _inverse(jnp.asarray(physical), self.lower, self.upper)

    def physical(self, unconstrained):
        return _forward(unconstrained, self.lower, self.upper)


@dataclasses.dataclass(frozen=True)
class Layout:
    """Where each physical parameter of a model lives in the unconstrained vector."""

    entries: tuple[Entry, ...]
    lobe_classes: tuple[type, ...]
    labels: tuple[str, ...]
    spec: str

    @classmethod
    def of(cls, model: LobeSum) -> "Layout":
        entries, offset = [], 0
        for label, lobe in zip(model.labels, model.lobes):
            for name, (lo, hi) in lobe.bounds.items():
                shape = tuple(np.shape(getattr(lobe, name)))
                entries.append(Entry(label, name, shape, lo, hi, offset))
                offset += int(np.prod(shape, dtype=int))
        return cls(tuple(entries), tuple(type(l) for l in model.lobes), model.labels, model.spec)

    @property
    def size(self) -> int:
        last = self.entries[-1]
        return last.start + last.size

    def names(self) -> list[str]:
        """One name per vector element, e.g. 'ggx.ks[1]'."""
        out = []
        for e in self.entries:
            out += [e.key] if e.shape == () else [f"{e.key}[{i}]" for i in range(e.size)]
        return out

    def to_unconstrained(self, model: LobeSum):
        parts = []
        for e in self.entries:
            lobe = model.lobes[self.labels.index(e.label)]
            parts.append(jnp.ravel(e.unconstrained(getattr(lobe, e.name))))
        return jnp.concatenate(parts)

    @property
    def compiled_to_unconstrained(self):
        """to_unconstrained compiled, for callers outside a jit: run eagerly, each of its
        operations is compiled on first use for its shape (about 30 ms each, a fit's cold
        start ran about a hundred of them)."""
        return _compiled_method(self, "to_unconstrained")

    @property
    def compiled_to_model(self):
        """to_model compiled, for callers outside a jit (see compiled_to_unconstrained)."""
        return _compiled_method(self, "to_model")

    def bend(self, u):
        """Per element of u, x''(u) / x'(u) of its map to the physical value x: the Hessian of
        a loss in u has, besides J^T J, the term (dloss/dx) x''(u) = (dloss/du) x''/x', which
        Gauss-Newton leaves out.  Where x sits on a bound of the sine map, x'(u) = 0 and J^T J
        has nothing in that direction, while this term is what holds the optimum there
        (fitbrdf.fit.lm).  0 where x'(u) = 0 exactly.  Traceable."""
        return jnp.concatenate([_bend(jax.lax.dynamic_slice_in_dim(u, e.start, e.size), e.lower, e.upper)
                                for e in self.entries])

    def to_model(self, u) -> LobeSum:
        """Physical model from the unconstrained vector; jit-safe (no checks)."""
        return self._assemble(lambda e: e.physical(jax.lax.dynamic_slice_in_dim(u, e.start, e.size).reshape(e.shape)))

    def physical_vector(self, model: LobeSum) -> np.ndarray:
        """The model's physical values, flat in this layout's order (numpy)."""
        return np.concatenate([np.ravel(np.asarray(getattr(model.lobes[self.labels.index(e.label)], e.name), float))
                               for e in self.entries])

    def from_physical(self, x) -> LobeSum:
        """The model whose physical values are the flat x (this layout's order); jit-safe."""
        return self._assemble(lambda e: jax.lax.dynamic_slice_in_dim(x, e.start, e.size).reshape(e.shape))

    def unconstrained_of_physical(self, x):
        """The unconstrained vector of the flat physical values x; jit-safe."""
        return jnp.concatenate([e.unconstrained(jax.lax.dynamic_slice_in_dim(x, e.start, e.size))
                                for e in self.entries])

    def _assemble(self, value_of) -> LobeSum:
        values: dict[str, dict] = {label: {} for label in self.labels}
        for e in self.entries:
            values[e.label][e.name] = value_of(e)
        lobes = tuple(cls(**values[label]) for cls, label in zip(self.lobe_classes, self.labels))
        return LobeSum(lobes, self.labels, self.spec)


# By value: every fit builds its own Layout, and equal layouts share the compiled function.
@functools.lru_cache(maxsize=128)
def _compiled_method(layout: Layout, name: str):
    return Program(getattr(layout, name), (name, layout))


def _forward(u, lo, hi):
    if is_scale_parameter((lo, hi)):
        return jnp.exp(_forward(u, np.log(lo), np.log(hi)))
    if lo is not None and hi is not None:
        return lo + (hi - lo) * 0.5 * (1.0 + jnp.sin(u))
    if lo is not None:
        return lo + jnp.exp(u)
    if hi is not None:
        return hi - jnp.exp(u)
    return u


def _bend(u, lo, hi):
    """x''(u) / x'(u) of _forward, in closed form (autodiff's second derivatives cost a tenth
    of a second of tracing in every solver that uses it)."""
    if lo is None or hi is None:
        return jnp.full_like(u, 0.0 if lo is None and hi is None else 1.0)  # lo + e^u, hi - e^u
    cos, sin = jnp.cos(u), jnp.sin(u)
    moving = cos != 0
    minus_tan = jnp.where(moving, -sin / jnp.where(moving, cos, 1.0), 0.0)  # the sine map's
    if is_scale_parameter((lo, hi)):  # x = exp(s(u)), s the sine map onto [log lo, log hi]
        return jnp.where(moving, 0.5 * (np.log(hi) - np.log(lo)) * cos + minus_tan, 0.0)
    return minus_tan


def _inverse(x, lo, hi):
    if is_scale_parameter((lo, hi)):
        return _inverse(jnp.log(jnp.clip(x, lo, hi)), np.log(lo), np.log(hi))
    if lo is not None and hi is not None:
        t = jnp.clip((x - lo) / (hi - lo), _INSIDE, 1.0 - _INSIDE)
        return jnp.arcsin(2.0 * t - 1.0)
    if lo is not None:
        return jnp.log(jnp.maximum(x - lo, _INSIDE * max(1.0, abs(lo))))
    if hi is not None:
        return jnp.log(jnp.maximum(hi - x, _INSIDE * max(1.0, abs(hi))))
    return x
