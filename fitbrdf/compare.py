"""Several models fitted to one set of samples: error under every metric, size and speed.

Evaluation cost is measured, not estimated: the fitted model's `model(wi, wo)` is
jit-compiled for the samples' valid pairs, run once to compile, then timed as the best of
`repeats` calls, each waited for with `block_until_ready`, and divided by the number of
pairs.  The geometry is computed inside each call, as a renderer pays it.  Fit time is the
fit's wall time, JAX compilation included (what a user waits for).
"""
from __future__ import annotations

import dataclasses
import time

import jax
import jax.numpy as jnp
import numpy as np

from .fit import FitResult, fit
from .io import Samples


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
