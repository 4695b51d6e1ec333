"""Several models fitted to one set of samples: error under every metric, size and speed.

Evaluation cost is measured, not estimated: the fitted model's `model(wi, wo)` is
jit-compiled for the samples' valid pairs, run once to compile, then timed as the best of
`repeats` calls, each waited for with `block_until_ready`, and divided by the number of
pairs.  The geometry is computed inside each call, as a renderer pays it.  Fit time is the
fit's wall time, JAX compilation included (what a user waits for).

The model zoo is every registered lobe as the model a user fits for a material: the lobe
alone where it has a diffuse term of its own (its class's `diffuse`: Lambert, Oren-Nayar,
Disney), otherwise the lobe over a Lambert base, which holds the light a material scatters
away from the lobe (on a bare metal the fit takes it to zero).
"""
from __future__ import annotations

import dataclasses
import time

import jax
import jax.numpy as jnp
import numpy as np

from .fit import FitResult, fit
from .io import Samples
from .models import LOBES, lobe_class


def material_spec(lobe: str) -> str:
    """The spec fitted for lobe `lobe` (a name or alias) in the zoo: 'ggx' -> 'ggx+lambert',
    'disney' -> 'disney' (module notes)."""
    cls = lobe_class(lobe)
    name = next(n for n, c in LOBES.items() if c is cls)
    return name if cls.diffuse else f"{name}+lambert"


def zoo_specs() -> list[str]:
    """Every registered lobe's material_spec, in registration order."""
    return [material_spec(name) for name in LOBES]


def pareto_front(costs, errors) -> list[int]:
    """Indices of the points no other point beats: none has cost <= and error <= with one of
    them strictly lower.  Sorted by cost."""
    points = list(zip(costs, errors))
    front = [i for i, (c, e) in enumerate(points)
             if not any(c2 <= c and e2 <= e and (c2 < c or e2 < e) for c2, e2 in points)]
    return sorted(front, key=lambda i: points[i])


def parameter_count(model) -> int:
    """Free parameters: one per scalar, one per channel of a per-channel parameter."""
    return int(sum(np.size(v) for v in model.params().values()))


def evaluation_time(model, samples: Samples, repeats: int = 5) -> float:
    """Seconds per sample of the jitted model on the valid pairs of `samples`."""
    data = samples.only_valid()
    wi, wo = jnp.asarray(data.wi), jnp.asarray(data.wo)
    evaluate = jax.jit(lambda a, b: model(a, b))
    evaluate(wi, wo).block_until_ready()
    best = np.inf
    for _ in range(max(1, repeats)):
        start = time.perf_counter()
        evaluate(wi, wo).block_until_ready()
        best = min(best, time.perf_counter() - start)
    return best / data.n


@dataclasses.dataclass(frozen=True)
class Comparison:
    result: FitResult
    time_per_sample_s: float

    @property
    def n_params(self) -> int:
        return parameter_count(self.result.model)

    def row(self, **first) -> dict:
        """A flat table row (fitbrdf.tables): the columns `first`, then the comparison."""
        r = self.result
        return {**first, "model": r.spec, "status": r.status, "loss": r.loss, "n_params": self.n_params,
                **{f"metrics.{name}": float(v) for name, v in r.metrics.items()},
                "time_per_sample_s": self.time_per_sample_s, "fit_time_s": float(r.time_s),
                "iterations": int(r.iterations)}

    def speed_entry(self) -> dict:
        """The point fitbrdf.plots.speed_vs_error draws: error under the fitted metric."""
        return {"model": self.result.spec, "time_per_sample_s": self.time_per_sample_s,
                "error": self.result.metrics[self.result.loss]}


def compare_model(samples: Samples, spec: str, *, repeats: int = 5, **fit_options) -> Comparison:
    """Fit `spec` to `samples` (fit_options go to fitbrdf.fit.fit) and time its evaluation."""
    result = fit(samples, spec, **fit_options)
    return Comparison(result, evaluation_time(result.model, samples, repeats))
