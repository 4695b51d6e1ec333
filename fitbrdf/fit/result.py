"""What a fit returns: the fitted model and everything a user needs to judge it."""
from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from ..models import LobeSum

RESULT_KEYS_DOC = """model, params (name -> value or per-channel list), metrics (name -> error),
loss (the metric minimised), loss_value, status, converged, iterations, time_s, n_samples,
preset, solver, stages (per stage: stage, samples, iterations, status, loss_value on its samples
(None for a polish skipped before the energy stage), time_s; the scout stage also starts,
start_losses, best_start; the energy stage also solve_status and refined: the stage whose
samples its result was refined on -> [iterations, why they stopped]), start, source,
channels, timings, uncertainty (standard_errors, names, correlation, on_bound, method), lobes
(per lobe: label, share, loss_without, note), features (what the start was read from), albedo (max_albedo and
theta_deg per channel: the largest directional albedo and its polar angle; constrained: whether
the energy constraint had to act), options"""


def _plain(value):
    arr = np.asarray(value, dtype=float)
    return float(arr) if arr.ndim == 0 else arr.tolist()


@dataclasses.dataclass
class FitResult:
    model: LobeSum
    loss: str
    loss_value: float
    metrics: dict[str, float]
    status: str
    iterations: int
    time_s: float
    n_samples: int
    preset: str
    stages: list[dict[str, Any]]
    start: dict[str, Any]
    source: str = ""
    channels: tuple[str, ...] = ("R", "G", "B")
    timings: dict[str, float] = dataclasses.field(default_factory=dict)
    solver: str = "lm"
    uncertainty: dict[str, Any] = dataclasses.field(default_factory=dict)
    lobes: list[dict[str, Any]] = dataclasses.field(default_factory=list)
    features: dict[str, Any] = dataclasses.field(default_factory=dict)
    albedo: dict[str, Any] = dataclasses.field(default_factory=dict)
    options: dict[str, Any] = dataclasses.field(default_factory=dict)

    @property
    def converged(self) -> bool:
        return self.status == "successful"

    @property
    def spec(self) -> str:
        return self.model.spec

    def params(self) -> dict[str, float | list[float]]:
        return {name: _plain(v) for name, v in self.model.params().items()}

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready; the keys are listed in RESULT_KEYS_DOC."""
        return {
            "model": self.spec,
            "params": self.params(),
            "metrics": {k: float(v) for k, v in self.metrics.items()},
            "loss": self.loss,
            "loss_value": float(self.loss_value),
            "status": self.status,
            "converged": self.converged,
            "iterations": int(self.iterations),
            "time_s": float(self.time_s),
            "n_samples": int(self.n_samples),
            "preset": self.preset,
            "stages": self.stages,
            "start": self.start,
            "source": self.source,
            "channels": list(self.channels),
            "timings": {k: float(v) for k, v in self.timings.items()},
            "solver": self.solver,
            "uncertainty": self.uncertainty,
            "lobes": self.lobes,
            "features": self.features,
            "albedo": self.albedo,
            "options": self.options,
        }

    def summary(self) -> str:
        lines = [
            f"model   {self.spec}   fitted to {self.source or 'samples'} ({self.n_samples} samples, {len(self.channels)} channels)",
            f"loss    {self.loss} = {self.loss_value:.6g}   status: {self.status}   "
            f"iterations: {self.iterations}   time: {self.time_s:.2f} s   preset: {self.preset}",
            "params",
        ]
        width = max(len(k) for k in self.model.params())
        errors = self.uncertainty.get("standard_errors", {})
        for name, value in self.params().items():
            se = errors.get(name)
            if isinstance(value, list):
                shown = ", ".join(f"{v:.6g}" for v in value)
                shown += f"   (+- {', '.join(f'{e:.2g}' for e in se)})" if se is not None else ""
            else:
                shown = f"{value:.6g}" + (f"   (+- {se:.2g})" if se is not None else "")
            lines.append(f"  {name:<{width}}  {shown}")
        lines.append("metrics  " + "   ".join(f"{k} = {v:.6g}" for k, v in self.metrics.items()))
        if self.albedo:
            lines.append("albedo   max " + ", ".join(f"{v:.4g} at {t:.0f} deg" for v, t in
                                                  zip(self.albedo["max_albedo"], self.albedo["theta_deg"]))
                         + ("   (energy constraint applied)" if self.albedo["constrained"] else ""))
        for lobe in self.lobes:
            if lobe["note"]:
                lines.append(f"note     {lobe['label']}: {lobe['note']}")
        return "\n".join(lines)
