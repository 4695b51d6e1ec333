"""The cheapest model within an error budget, and the features the data need.

Candidates are ordered by cost, as a renderer pays it: free parameters first, then the
measured evaluation time per sample (`fitbrdf.compare.evaluation_time`, jitted, on up to
EVAL_TIMING_SAMPLES of the data's pairs).  Each is fitted under the selection metric (and
the scene's weights, when there is a scene), and the chosen model is the first, in cost
order, whose error is within the budget.  When none is, the one with the lowest BIC is
reported, marked outside the budget.

The budget is in the metric's own units (the fit's `loss_value`: an RMS of per-sample
differences over the measure, fitbrdf.fit.losses), or, written with a '%' suffix, relative
to the error of the zero model under the same metric and measure (the data's own RMS size).

Information criteria, with n = channels x the Kish effective sample count (sum w)^2 / sum w^2
of the fitted measure, and error^2 the weighted mean square (RSS / n):
    BIC = n ln(error^2) + k ln(n),    AIC = n ln(error^2) + 2 k.
Residuals of a model that cannot fit the data are not independent noise, so on large data
sets BIC rewards almost any gain; it guards against parameters that fit noise, and the
chosen candidate carries a note when a cheaper one has a lower BIC.

Features, by nested comparisons against one isotropic lobe ('ggx+lambert'):
    anisotropy        ggx-aniso+lambert (alpha_x = alpha_y is the base); not testable on
                      data with every half vector at phi_h = 0 (MERL grids), which cannot
                      tell anisotropic from isotropic
    second_lobe       2ggx+lambert
    fresnel           the base against itself with Schlick's f0 pinned to 1 (F = 1), every
                      other parameter solved again (scipy least squares on a stratified
                      subset of PROFILE_SAMPLES samples, from the base fit)
    retro_reflection  ggx+oren-nayar (sigma = 0 is Lambert)
A feature is needed when the richer model lowers the error by at least FEATURE_MARGIN of the
poorer one's, by at least BUDGET_SHARE of the budget, and lowers the BIC.
"""
from __future__ import annotations

import dataclasses
import math
from typing import TYPE_CHECKING

import jax.numpy as jnp
import numpy as np

from .compare import evaluation_time, parameter_count
from .errors import FitbrdfError
from .fit import METRICS, FitResult, fit, get_metric
from .fit.losses import metric_error, residual_scale
from .fit.solve import stratified_subset
from .geometry import local_geometry
from .io.samples import Samples
from .models import canonical_spec, make_model

if TYPE_CHECKING:
    from .scene import Scene, SceneWeights

DEFAULT_CANDIDATES = ("lambert", "blinn-phong+lambert", "ggx+lambert", "ggx-aniso+lambert", "2ggx+lambert",
                      "disney")
FEATURES = ("anisotropy", "second_lobe", "fresnel", "retro_reflection")
BASE = "ggx+lambert"
FEATURE_MODELS = {"anisotropy": "ggx-aniso+lambert", "second_lobe": "2ggx+lambert",
                  "retro_reflection": "ggx+oren-nayar"}
FEATURE_MARGIN = 0.1
BUDGET_SHARE = 0.1
EVAL_TIMING_SAMPLES = 1 << 14
PROFILE_SAMPLES = 1 << 12
# The light of `fitbrdf render` when no scene is given: the perceptual error is then that of
# the sphere the render verb draws.
DEFAULT_SCENE = {"lights": [[-1.0, 1.0, 1.0]]}


@dataclasses.dataclass(frozen=True)
class Budget:
    """An error budget under one metric: `value` absolute, or a fraction of the zero model's
    error when `relative`."""

    value: float
    relative: bool = False

    @classmethod
    def parse(cls, text) -> "Budget":
        """0.02 (absolute, in the metric's units) or '5%' (of the zero model's error)."""
        raw = str(text).strip()
        relative = raw.endswith("%")
        try:
            value = float(raw[:-1] if relative else raw)
        except ValueError:
            value = math.nan
        if not math.isfinite(value) or value <= 0:
            raise FitbrdfError(f"budget must be a positive number, or a percentage such as 5%; got {text!r}")
        return cls(value / 100.0 if relative else value, relative)

    def describe(self) -> str:
        return f"{100 * self.value:g}% of the zero model's error" if self.relative else f"{self.value:g}"


@dataclasses.dataclass
class Candidate:
    spec: str
    n_params: int
    time_per_sample_s: float
    result: FitResult | None = None
    errors: dict = dataclasses.field(default_factory=dict)  # metric -> error, selection measure
    uniform: dict = dataclasses.field(default_factory=dict)  # metric -> error, data measure alone
    bic: float = math.nan
    aic: float = math.nan
    within_budget: bool = False
    role: str = "candidate"  # or "diagnosis": fitted only to test a feature, never chosen

    @property
    def fitted(self) -> bool:
        return self.result is not None

    def row(self, metric: str) -> dict:
        r = self.result
        return {"model": self.spec, "role": self.role, "n_params": self.n_params, "time_per_sample_s": self.time_per_sample_s,
                "fitted": self.fitted, "status": r.status if r else "not fitted",
                "error": self.errors.get(metric), "errors": self.errors, "uniform_errors": self.uniform,
                "bic": None if math.isnan(self.bic) else self.bic, "aic": None if math.isnan(self.aic) else self.aic,
                "within_budget": self.within_budget, "fit_time_s": float(r.time_s) if r else None,
                "params": r.params() if r else None}


@dataclasses.dataclass
class Selection:
    metric: str
    budget: Budget
    budget_value: float  # the absolute budget in the metric's units
    candidates: list[Candidate]
    chosen: Candidate | None
    within_budget: bool
    features: dict
    scene: dict | None
    perceptual: dict | None
    notes: list[str]
    n_effective: float

    def to_dict(self) -> dict:
        return {"metric": self.metric, "budget": self.budget_value, "budget_given": self.budget.describe(),
                "budget_relative": self.budget.relative, "chosen": self.chosen.spec if self.chosen else None,
                "within_budget": self.within_budget, "n_effective": self.n_effective,
                "candidates": [c.row(self.metric) for c in self.candidates], "features": self.features,
                "scene": self.scene, "perceptual": self.perceptual, "notes": self.notes}


def model_errors(model, data: Samples, measure) -> dict[str, float]:
    """Every metric's error of `model` on the valid samples `data` under the measure (N,)."""
    geometry = local_geometry(jnp.asarray(data.wi), jnp.asarray(data.wo))
    f = model.eval(geometry)
    value = jnp.asarray(data.value)
    weight = jnp.asarray(measure)
    return {name: float(metric_error(m, f, value, geometry.cos_i, weight)) for name, m in METRICS.items()}


def zero_errors(data: Samples, measure) -> dict[str, float]:
    """Every metric's error of f = 0: the data's own size under each metric."""
    geometry = local_geometry(jnp.asarray(data.wi), jnp.asarray(data.wo))
    value = jnp.asarray(data.value)
    return {name: float(metric_error(m, jnp.zeros_like(value), value, geometry.cos_i, jnp.asarray(measure)))
            for name, m in METRICS.items()}


def effective_count(measure) -> float:
    """Kish's effective sample count (sum w)^2 / sum w^2."""
    w = np.asarray(measure, dtype=float)
    return float(w.sum() ** 2 / np.sum(w * w))


def information_criteria(error: float, k: int, n: float) -> tuple[float, float]:
    """(BIC, AIC) from an RMS error over n residuals and k parameters (module notes)."""
    if not (math.isfinite(error) and error > 0):
        return (-math.inf, -math.inf) if error == 0 else (math.nan, math.nan)
    log_mse = n * math.log(error * error)
    return log_mse + k * math.log(n), log_mse + 2 * k


def _order_by_cost(specs, data: Samples) -> list[Candidate]:
    timing = stratified_subset(data, EVAL_TIMING_SAMPLES)
    models = {spec: make_model(spec, n_channels=data.n_channels) for spec in specs}
    out = [Candidate(spec, parameter_count(m), evaluation_time(m, timing, repeats=3)) for spec, m in models.items()]
    return sorted(out, key=lambda c: (c.n_params, c.time_per_sample_s))


def _pinned_fit(model, pinned: dict, data: Samples, measure, metric_name: str) -> tuple[float, float, dict]:
    """(error of `model`, error after re-solving every parameter but `pinned`, solved params)
    on `data` under the measure, by bounded scipy least squares from `model`'s values."""
    import scipy.optimize  # here: 0.5-0.9 s of every command's start, as in fitbrdf.export

    metric = METRICS[metric_name]
    geometry = local_geometry(jnp.asarray(data.wi), jnp.asarray(data.wo))
    prepared = metric.prepare(jnp.asarray(data.value), geometry.cos_i)
    scale = residual_scale(jnp.asarray(measure), data.n_channels)[:, None]
    params = {k: np.asarray(v, dtype=float) for k, v in model.params().items()}
    bounds = {f"{label}.{name}": b for label, lobe in zip(model.labels, model.lobes) for name, b in lobe.bounds.items()}
    free = [k for k in params if k not in pinned]
    sizes = [params[k].size for k in free]
    lo = np.concatenate([np.full(params[k].size, -np.inf if bounds[k][0] is None else bounds[k][0]) for k in free])
    hi = np.concatenate([np.full(params[k].size, np.inf if bounds[k][1] is None else bounds[k][1]) for k in free])

    def unpack(x):
        values = dict(params)
        values.update({k: np.full_like(params[k], v) for k, v in pinned.items()})
        for k, part in zip(free, np.split(x, np.cumsum(sizes)[:-1])):
            values[k] = part.reshape(params[k].shape)
        return values

    def residuals(x):
        m = make_model(model.spec, unpack(x), n_channels=data.n_channels, check=False)
        return np.asarray(scale * metric.difference(m.eval(geometry), prepared, geometry.cos_i)).ravel()

    x0 = np.concatenate([params[k].ravel() for k in free])
    before = float(np.sqrt(np.sum(np.asarray(scale * metric.difference(model.eval(geometry), prepared,
                                                                       geometry.cos_i)) ** 2)))
    span = np.where(np.isfinite(hi - lo), hi - lo, np.maximum(np.abs(x0), 1.0))
    start = np.clip(x0, lo + 1e-6 * span, hi - 1e-6 * span)
    solution = scipy.optimize.least_squares(residuals, start, bounds=(lo, hi), x_scale="jac", max_nfev=400)
    return before, float(np.sqrt(np.sum(solution.fun ** 2))), unpack(solution.x)


def _compare(poorer: Candidate | dict, richer: Candidate | dict, budget: float, metric_name: str) -> dict:
    def entry(c):
        return c if isinstance(c, dict) else {"model": c.spec, "error": c.errors[metric_name], "bic": c.bic}
    a, b = entry(poorer), entry(richer)
    gain = a["error"] - b["error"]
    relative = gain / a["error"] if a["error"] > 0 else 0.0
    delta_bic = b["bic"] - a["bic"]
    needed = bool(relative >= FEATURE_MARGIN and gain >= BUDGET_SHARE * budget and delta_bic < 0)
    return {"needed": needed, "without": a["model"], "with": b["model"], "error_without": a["error"],
            "error_with": b["error"], "relative_gain": relative, "delta_bic": delta_bic}


def select(samples: Samples, budget, metric: str = "log", candidates=None, *, scene: Scene | None = None,
           stop_early: bool = False, diagnose=True, data_brdf=None, weights=None, progress=None,
           **fit_options) -> Selection:
    """The cheapest candidate within `budget` (a Budget, a number, or 'N%'), module notes.

    candidates: model specs (default DEFAULT_CANDIDATES), fitted in cost order; stop_early:
    fit no candidate past the first within the budget; diagnose: True for every feature of
    FEATURES, False for none, or a list of them (their models are fitted when the candidates
    do not hold them); scene: weights the fits and the errors, and is rendered for the
    perceptual error (without one, the sphere of `fitbrdf render` under its default light);
    data_brdf: what renders the data (default: fitbrdf.scene.nearest_sample_lookup);
    weights: per-sample factors (N,) multiplied into the scene's; progress: called with each
    spec before it is fitted; fit_options go to fitbrdf.fit.fit.
    """
    # render.py and scene.py (colour-science) load only when a selection runs: the CLI's
    # parser imports this module for its defaults.
    from .scene import data_symmetry, nearest_sample_lookup, parse_scene, scene_weights

    metric_name = get_metric(metric).name
    budget = budget if isinstance(budget, Budget) else Budget.parse(budget)
    specs = list(dict.fromkeys(canonical_spec(s) for s in (candidates or DEFAULT_CANDIDATES)))
    if not specs:
        raise FitbrdfError("select needs at least one candidate model")
    wanted = list(FEATURES) if diagnose is True else [] if not diagnose else list(diagnose)
    unknown = [f for f in wanted if f not in FEATURES]
    if unknown:
        raise FitbrdfError(f"unknown feature {unknown[0]!r}; features: {', '.join(FEATURES)}")
    samples.check()
    factor = np.ones(samples.n) if weights is None else np.asarray(weights, dtype=float)
    if factor.shape != (samples.n,) or not np.all(np.isfinite(factor)) or np.any(factor < 0):
        raise FitbrdfError(f"{samples.source or 'samples'}: weights must be ({samples.n},), finite and >= 0")
    sw = scene_weights(scene, samples) if scene is not None else None
    if sw is not None:
        factor = factor * sw.weights
    keep = samples.valid & (samples.weight * factor > 0)
    data = samples.select(keep)
    uniform_measure, measure = data.weight, data.weight * factor[keep]
    n_eff = data.n_channels * effective_count(measure)
    zero = zero_errors(data, measure)
    budget_value = budget.value * zero[metric_name] if budget.relative else budget.value
    options = {**fit_options, "loss": metric_name, "weights": factor if (sw is not None or weights is not None)
               else None}

    def run(candidate: Candidate) -> None:
        if progress is not None:
            progress(candidate.spec)
        candidate.result = fit(samples, candidate.spec, **options)
        candidate.errors = model_errors(candidate.result.model, data, measure)
        candidate.uniform = dict(candidate.errors) if sw is None and weights is None else \
            model_errors(candidate.result.model, data, uniform_measure)
        candidate.bic, candidate.aic = information_criteria(candidate.errors[metric_name], candidate.n_params, n_eff)
        candidate.within_budget = bool(candidate.errors[metric_name] <= budget_value)

    ladder = _order_by_cost(specs, data)
    for candidate in ladder:
        run(candidate)
        if stop_early and candidate.within_budget:
            break
    fitted = [c for c in ladder if c.fitted]
    within = [c for c in fitted if c.within_budget]
    notes = []
    if within:
        chosen = within[0]
        cheaper = [c for c in fitted if c is not chosen and c.n_params < chosen.n_params and c.bic < chosen.bic]
        if cheaper:
            notes.append(f"{chosen.spec} is the cheapest within the budget, but {cheaper[0].spec} has a lower BIC: "
                         "its gain may be noise, and the budget below what the data support")
    else:
        finite = [c for c in fitted if not math.isnan(c.bic)]
        chosen = min(finite, key=lambda c: c.bic) if finite else None
        notes.append(f"no candidate is within the budget {budget_value:.4g}; "
                     + (f"{chosen.spec} has the lowest BIC" if chosen else "no fit gave a finite error"))

    extra: dict[str, Candidate] = {}

    def candidate_for(spec: str) -> Candidate:
        spec = canonical_spec(spec)
        for c in ladder:
            if c.spec == spec and c.fitted:
                return c
        if spec not in extra:
            extra[spec] = dataclasses.replace(_order_by_cost([spec], data)[0], role="diagnosis")
            run(extra[spec])
        return extra[spec]

    features = {}
    isotropic_data = data_symmetry(samples) == "isotropic"
    for feature in wanted:
        if feature == "anisotropy" and isotropic_data:
            features[feature] = {"needed": None, "reason": "not testable: every half vector of the data lies at "
                                 "phi_h = 0, so the data cannot tell an anisotropic lobe from an isotropic one"}
            continue
        base = candidate_for(BASE)
        if feature == "fresnel":
            features[feature] = _fresnel(base, data, measure, metric_name, n_eff, budget_value)
        else:
            features[feature] = _compare(base, candidate_for(FEATURE_MODELS[feature]), budget_value, metric_name)

    scene_info, perceptual = None, None
    if sw is not None:
        scene_info = {**scene.describe(), **sw.describe()}
    if chosen is not None:
        shown = scene if scene is not None else parse_scene(DEFAULT_SCENE, "the render verb's default light")
        perceptual = perceptual_error(shown, chosen.result.model, data_brdf or nearest_sample_lookup(samples))
    return Selection(metric_name, budget, budget_value, ladder + list(extra.values()), chosen,
                     bool(chosen is not None and chosen.within_budget), features, scene_info, perceptual, notes, n_eff)


def _fresnel(base: Candidate, data: Samples, measure, metric_name, n_eff, budget_value) -> dict:
    model = base.result.model
    labels = [f"{label}.f0" for label, lobe in zip(model.labels, model.lobes) if "f0" in lobe.bounds]
    subset = stratified_subset(data.with_weight(measure), PROFILE_SAMPLES)
    with_f, without_f, solved = _pinned_fit(model, {labels[0]: 1.0}, subset, subset.weight, metric_name)
    k = base.n_params
    bic_with = information_criteria(with_f, k, n_eff)[0]
    bic_without = information_criteria(without_f, k - 1, n_eff)[0]
    result = _compare({"model": f"{base.spec} with {labels[0]} = 1", "error": without_f,
                                  "bic": bic_without},
                      {"model": base.spec, "error": with_f, "bic": bic_with}, budget_value, metric_name)
    result["f0"] = float(np.asarray(model.params()[labels[0]]))
    result["samples"] = subset.n
    return result


def perceptual_error(scene: Scene, model, data_brdf) -> dict:
    """CIEDE2000 between the scene rendered with the data and with `model` (render.py)."""
    from .render import delta_e_2000

    data_render = scene.render(data_brdf)
    model_render = scene.render(model)
    return {**delta_e_2000(data_render, model_render, exposure=scene.exposure), "exposure": scene.exposure,
            "pixels": int(data_render.mask.sum())}


def scene_fit_report(result: FitResult, samples: Samples, scene: Scene, sw: SceneWeights, data_brdf=None,
                     weights=None) -> dict:
    """What `fit --scene` adds to a result: every metric under the scene's weights and under
    the data's measure alone, side by side, and the perceptual error of the scene's render."""
    from .scene import nearest_sample_lookup

    factor = sw.weights if weights is None else sw.weights * np.asarray(weights, dtype=float)
    keep = samples.valid & (samples.weight * factor > 0)
    data = samples.select(keep)
    return {**scene.describe(), **sw.describe(),
            "metrics_scene": model_errors(result.model, data, data.weight * factor[keep]),
            "metrics_uniform": model_errors(result.model, data, data.weight),
            "delta_e_2000": perceptual_error(scene, result.model, data_brdf or nearest_sample_lookup(samples))}
