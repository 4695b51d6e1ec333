"""Fitting on synthetic ground truth: metrics against closed forms, transforms, recovery."""
import dataclasses
import json
import os
import threading

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fitbrdf import LOBES, make_model
from fitbrdf.fit import METRICS, Layout, fit, get_metric, metric_error, stratified_subset
from fitbrdf.io import half_diff_grid, read_samples
from fitbrdf.models.base import is_scale_parameter
from fitbrdf.synthetic import load_manifest, material_model, synthesize

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
MANIFEST = os.path.join(ROOT, "data_synthetic", "manifest.json")
MATERIALS = load_manifest(MANIFEST)
# With 2% multiplicative noise on every sample the estimates scatter; the worst relative
# errors measured over seeds 1-5 and all materials were kd 1.6e-3, ks 3.8e-3, alpha 1.0e-3,
# f0 3.5e-3 (seed 1 alone: at most 2.0e-3).  The stated tolerance is 1% for every parameter.
NOISY_RELATIVE_TOLERANCE = 0.01


def relative_errors(fitted: dict, truth: dict) -> dict:
    return {k: float(np.max(np.abs(np.asarray(fitted[k]) - np.asarray(v)) / np.abs(np.asarray(v))))
            for k, v in truth.items()}


@pytest.fixture(scope="module")
def upper_grid():
    wi, wo, weight, above = half_diff_grid(45, 45, 90)
    return wi[above], wo[above], weight[above]


def test_l2cos_between_lamberts_matches_closed_form(upper_grid):
    # Over pairs of upper-hemisphere directions, int cos^2(theta_i) dwi dwo / int dwi dwo
    # = (2 pi / 3)(2 pi) / (2 pi)^2 = 1/3, so the RMS of (kd1 - kd2)/pi cos_i is |dkd| / (pi sqrt 3).
    wi, wo, weight = upper_grid
    a = make_model("lambert", {"lambert.kd": [0.2, 0.5, 0.8]})
    b = make_model("lambert", {"lambert.kd": [0.3, 0.6, 0.9]})
    cos_i = jnp.asarray(wi[:, 2])
    err = metric_error(METRICS["l2cos"], a(wi, wo), b(wi, wo), cos_i, jnp.asarray(weight))
    assert float(err) == pytest.approx(0.1 / (np.pi * np.sqrt(3.0)), rel=2e-3)


def test_log_metric_is_zero_on_identical_data_and_positive_otherwise(upper_grid):
    wi, wo, weight = upper_grid
    m = material_model(MATERIALS["plastic"])
    f = m(wi, wo)
    cos_i, w = jnp.asarray(wi[:, 2]), jnp.asarray(weight)
    assert float(metric_error(METRICS["log"], f, f, cos_i, w)) == 0.0
    assert float(metric_error(METRICS["log"], 1.1 * f, f, cos_i, w)) > 0.0


def test_log_and_cube_root_transforms_match_numpy_over_float64s_range():
    # The log metric takes one logarithm of a ratio, the cube root a float32 seed and a Halley
    # step (fitbrdf.fit.losses): both against numpy's log1p and cbrt, on values from below the
    # cube root's knee to the largest float64.
    rng = np.random.default_rng(3)
    x = np.concatenate([np.exp(rng.uniform(np.log(1e-12), np.log(1.7e308), 20000)),
                        [0.0, 1e-9, 1.0, 8.0, 27.0, 1e30, 1e90, np.finfo(float).max]])
    ones = jnp.ones(x.size)
    root = np.asarray(METRICS["cbrt"].difference(jnp.asarray(x)[:, None], 0.0, ones))[:, 0]
    above = x > 1e-9
    assert np.max(np.abs(root[above] / np.cbrt(x[above]) - 1.0)) < 1e-15
    assert root[-6:-3].tolist() == [1.0, 2.0, 3.0]
    slope = jax.vmap(jax.grad(lambda v: METRICS["cbrt"].difference(v[None, None], 0.0, jnp.ones(1))[0, 0]))(
        jnp.asarray(x[:2000]))
    moderate = above[:2000] & (x[:2000] < 1e300)
    expected = np.cbrt(x[:2000][moderate]) / (3.0 * x[:2000][moderate])
    assert np.max(np.abs(np.asarray(slope)[moderate] / expected - 1.0)) < 1e-10
    f, y = x[:10000].reshape(-1, 2) % 1e6, x[10000:20000].reshape(-1, 2) % 1e6
    cos_i = rng.uniform(0.0, 1.0, f.shape[0])
    log = METRICS["log"]
    difference = np.asarray(log.difference(jnp.asarray(f), log.prepare(jnp.asarray(y), jnp.asarray(cos_i)),
                                           jnp.asarray(cos_i)))
    expected = np.log1p(f * cos_i[:, None]) - np.log1p(y * cos_i[:, None])
    assert np.max(np.abs(difference - expected)) < 4e-15


def test_metric_names_and_aliases():
    assert get_metric("L2").name == "l2cos"
    with pytest.raises(KeyError, match="valid metrics: cbrt, l2cos, log, relative"):
        get_metric("nope")


def test_transforms_round_trip_and_respect_bounds():
    model = make_model("2ggx+lambert", {"lambert.kd": [0.0, 0.5, 1.0], "ggx1.alpha": 1e-4, "ggx2.f0": 1.0})
    layout = Layout.of(model)
    u = layout.to_unconstrained(model)
    assert u.shape == (layout.size,) and bool(jnp.all(jnp.isfinite(u)))
    back = layout.to_model(u).params()
    for name, value in model.params().items():
        np.testing.assert_allclose(back[name], value, rtol=1e-8, atol=1e-8)
    extreme = layout.to_model(jnp.full(layout.size, 40.0)).params()
    for name, (lo, hi) in model.bounds().items():
        assert lo is None or np.all(extreme[name] >= lo)
        assert hi is None or np.all(extreme[name] <= hi)
    assert layout.names()[:4] == ["ggx1.ks[0]", "ggx1.ks[1]", "ggx1.ks[2]", "ggx1.alpha"]


def test_stratified_subset_keeps_the_measure(upper_grid):
    samples = synthesize(material_model(MATERIALS["diffuse"]), (45, 45, 90))
    subset = stratified_subset(samples, 2000, seed=3)
    assert subset.n == 2000
    assert subset.weight.sum() == pytest.approx(samples.weight.sum(), rel=1e-12)


@pytest.mark.parametrize("name", sorted(MATERIALS))
def test_fit_recovers_shipped_material_from_generic_start(name):
    entry = MATERIALS[name]
    samples = read_samples(os.path.join(ROOT, "data_synthetic", f"{name}.h5"))
    result = fit(samples, entry["model"], "log")
    assert result.converged, result.stages
    errors = relative_errors(result.params(), entry["params"])
    assert max(errors.values()) < 1e-3, errors
    assert result.metrics["log"] < 1e-6 and set(result.metrics) == set(METRICS)


@pytest.mark.parametrize("name", sorted(MATERIALS))
def test_fit_with_two_percent_noise_is_within_tolerance_and_three_standard_errors(name):
    # The standard errors are calibrated: over seeds 1-8 of plastic (64 parameter values) the
    # RMS of (fit - truth) / standard error was 1.13 and its largest magnitude 3.04.
    entry = MATERIALS[name]
    samples = synthesize(material_model(entry), tuple(entry["grid"]), noise=0.02, seed=1)
    result = fit(samples, entry["model"], "log")
    assert result.converged, result.stages
    errors = relative_errors(result.params(), entry["params"])
    for key, err in errors.items():
        assert err < NOISY_RELATIVE_TOLERANCE, (key, errors)
    standard_errors = result.uncertainty["standard_errors"]
    for key, truth in entry["params"].items():
        deviation = np.abs(np.asarray(result.params()[key]) - np.asarray(truth))
        assert np.all(deviation <= 3.0 * np.asarray(standard_errors[key])), (key, deviation, standard_errors[key])
    corr = np.asarray(result.uncertainty["correlation"])
    np.testing.assert_allclose(corr, corr.T, atol=1e-12)
    np.testing.assert_allclose(np.diag(corr), 1.0)
    assert np.all(np.abs(corr) <= 1.0 + 1e-9)


def test_subset_preset_matches_the_exact_fit_loss_and_standard_errors():
    # The fast preset's polish takes its Hessian, J^T J and J^T diag(r^2) J from its
    # 16,384-sample subset (fitbrdf.fit.solve._SubsetCurvature); the exact preset uses every
    # sample's Jacobian.  Measured here: the fast preset's loss 2.8e-9 above the exact one's
    # after one polish step (its tolerance, rtol 1e-6 of r.r, is 5e-7 of the loss: checked to a
    # tenth of it), standard errors within 2.1%; on a full MERL grid of noisy plastic (default
    # preset) within 1.8%.
    entry = MATERIALS["plastic"]
    samples = synthesize(material_model(entry), (32, 32, 64), noise=0.02, seed=2)
    exact = fit(samples, entry["model"], "log", preset="exact", energy=False)
    fast = fit(samples, entry["model"], "log", preset="fast", energy=False)
    assert [(s["stage"], s["samples"]) for s in fast.stages] == [
        ("scout", 4096), ("subset", 1 << 14), ("polish", samples.n)]
    assert fast.stages[-1]["curvature_samples"] == 1 << 14
    assert exact.converged and fast.converged
    assert abs(fast.loss_value / exact.loss_value - 1.0) < 5e-8
    for key, se in exact.uncertainty["standard_errors"].items():
        ratio = np.asarray(fast.uncertainty["standard_errors"][key]) / np.asarray(se)
        assert np.all(np.abs(ratio - 1.0) < 0.1), (key, ratio)
    assert "subset" in fast.uncertainty["method"] and "subset" not in exact.uncertainty["method"]
    # The polish's last step is checked by the pass that gives every metric's error: they are
    # the errors of the final model on every sample.
    used = samples.select(samples.valid)
    wi, wo = jnp.asarray(used.wi), jnp.asarray(used.wo)
    f, cos_i = fast.model(wi, wo), wi[:, 2]
    for name, metric in METRICS.items():
        independent = float(metric_error(metric, f, jnp.asarray(used.value), cos_i, jnp.asarray(used.weight)))
        assert fast.metrics[name] == pytest.approx(independent, rel=1e-12), name


def test_the_start_estimates_are_evaluated_in_one_shape_whatever_the_count_of_widths(monkeypatch):
    """Widths that clip or coincide are dropped from the candidates (fitbrdf.fit.init); the
    scale solve evaluates a fixed count of estimates, so that it compiles one program."""
    from fitbrdf.fit import init, solve

    entry = MATERIALS["plastic"]
    samples = synthesize(material_model(entry), (16, 16, 32), seed=3)
    data = solve._prepare_data(samples, None, None)
    start = make_model(entry["model"], n_channels=samples.n_channels)
    layout = Layout.of(start)
    problem = solve._problem(data.stratified(solve.SCOUT_SIZE, 0), jnp.float64, "log",
                             jax.sharding.SingleDeviceSharding(solve.fit_device()))
    shapes = []
    evaluate = init._batched_eval

    def recorded(layout):
        program = evaluate(layout)
        return lambda x, geometry: (shapes.append(x.shape), program(x, geometry))[1]

    monkeypatch.setattr(init, "_batched_eval", recorded)
    features = init.estimate_features(samples)
    counts = set()
    for alpha in (0.05, 0.01, 1.0):  # 7, 5 and 6 distinct widths
        before = len(shapes)
        starts = init.candidates(layout, start, problem, get_metric("log"), dataclasses.replace(features, alpha=alpha),
                                 False)
        assert starts.shape[0] == init.N_CANDIDATES and np.all(np.isfinite(starts))
        assert len(shapes) > before
        counts.add(shapes[-1])
    assert len(counts) == 1


def test_cosine_l2_fit_recovers_plastic():
    entry = MATERIALS["plastic"]
    samples = read_samples(os.path.join(ROOT, "data_synthetic", "plastic.h5"))
    result = fit(samples, entry["model"], "l2cos", preset="exact")
    assert result.loss == "l2cos" and result.converged
    assert max(relative_errors(result.params(), entry["params"]).values()) < 1e-3


def test_result_dict_has_the_documented_keys():
    samples = read_samples(os.path.join(ROOT, "data_synthetic", "diffuse.h5"))
    result = fit(samples, "lambert")
    payload = json.loads(json.dumps(result.to_dict()))
    for key in ("model", "params", "metrics", "loss", "status", "iterations", "time_s"):
        assert key in payload
    assert payload["model"] == "lambert" and payload["status"] == "successful"
    assert payload["params"]["lambert.kd"] == pytest.approx([0.55, 0.42, 0.30], rel=1e-6)


def test_fits_of_similar_sizes_share_one_compiled_solver():
    from fitbrdf.fit.solve import _bucket, _compiled

    samples = read_samples(os.path.join(ROOT, "data_synthetic", "plastic.h5"))
    smaller = samples.select(np.arange(samples.n - 16))
    assert _bucket(smaller.n) == _bucket(samples.n)
    first = fit(samples, "ggx+lambert", rtol=1e-9)
    solve = _compiled(Layout.of(first.model), "log", "lm", 256, 1e-9, 1e-12)["solve"]
    compiled = solve.cache_size()
    second = fit(smaller, "ggx+lambert", rtol=1e-9)
    assert second.converged and solve.cache_size() == compiled == 1
    assert second.time_s < first.time_s


@pytest.mark.parametrize("name", sorted(n for n, cls in LOBES.items()
                                        if any(is_scale_parameter(b) for b in cls.bounds.values())))
def test_repeated_lobes_start_distinct(name):
    # Identical copies would get identical gradients, and no fit could ever separate them.
    first, second = make_model(f"2{name}").lobes
    assert any(not np.array_equal(a, b) for a, b in zip(first.params().values(), second.params().values()))


def test_cube_root_and_relative_metrics_match_closed_forms(upper_grid):
    # Over upper-hemisphere pairs cos theta_i is uniform on [0, 1], so E[cos^(2/3)] = 3/5, and
    # the cube-root error between Lamberts is |a^(1/3) - b^(1/3)| sqrt(3/5) with a = kd / pi.
    # The relative difference (a - b) / (b + floor) does not depend on direction at all.
    from fitbrdf.fit.losses import RELATIVE_FLOOR

    wi, wo, weight = upper_grid
    kd_a, kd_b = np.array([0.2, 0.5, 0.8]), np.array([0.3, 0.6, 0.9])
    a, b = make_model("lambert", {"lambert.kd": kd_a}), make_model("lambert", {"lambert.kd": kd_b})
    cos_i, w = jnp.asarray(wi[:, 2]), jnp.asarray(weight)
    cube = np.sqrt(np.mean((np.cbrt(kd_a / np.pi) - np.cbrt(kd_b / np.pi)) ** 2) * 3.0 / 5.0)
    assert float(metric_error(METRICS["cbrt"], a(wi, wo), b(wi, wo), cos_i, w)) == pytest.approx(cube, rel=2e-3)
    relative = np.sqrt(np.mean(((kd_a - kd_b) / np.pi / (kd_b / np.pi + RELATIVE_FLOOR)) ** 2))
    assert float(metric_error(METRICS["relative"], a(wi, wo), b(wi, wo), cos_i, w)) == pytest.approx(relative, rel=1e-12)


@pytest.mark.parametrize("name", sorted(METRICS))
def test_every_metric_has_finite_gradients_at_zero_and_grazing_values(name):
    metric = METRICS[name]
    y = jnp.asarray([[0.0, 1e-12, 2.0], [0.0, 0.0, 0.0]])
    cos_i = jnp.asarray([1.0, 0.0])
    prepared = metric.prepare(y, cos_i)
    grad = jax.grad(lambda f: jnp.sum(metric.difference(f, prepared, cos_i) ** 2))(jnp.zeros_like(y))
    assert bool(jnp.all(jnp.isfinite(grad)))


@pytest.fixture(scope="module")
def small_plastic():
    return synthesize(material_model(MATERIALS["plastic"]), (16, 8, 8), source="plastic-16x8x8")


@pytest.mark.parametrize("solver", ["lm", "gauss-newton", "dogleg", "bfgs"])
def test_every_solver_recovers_plastic_and_reports_its_name(small_plastic, solver):
    entry = MATERIALS["plastic"]
    result = fit(small_plastic, entry["model"], "log", preset="exact", solver=solver, max_steps=2000)
    assert result.solver == solver and result.to_dict()["solver"] == solver
    assert result.converged, result.stages
    assert max(relative_errors(result.params(), entry["params"]).values()) < 1e-3


def test_unknown_solver_lists_the_valid_ones(small_plastic):
    with pytest.raises(KeyError, match="valid solvers: lm, gauss-newton, dogleg, bfgs"):
        fit(small_plastic, "lambert", solver="newton")


def test_a_solver_out_of_steps_says_so_and_keeps_finite_parameters(small_plastic):
    result = fit(small_plastic, "ggx+lambert", preset="exact", max_steps=2, n_starts=1)
    assert not result.converged and result.status == "nonlinear_max_steps_reached"
    assert all(np.all(np.isfinite(v)) for v in result.params().values())


def test_user_weights_exclude_corrupted_samples(small_plastic):
    # Samples at theta_i > 60 degrees are spoiled (x3); zero weight there recovers the truth.
    entry = MATERIALS["plastic"]
    spoiled = small_plastic.wi[:, 2] < np.cos(np.radians(60.0))
    corrupted = small_plastic.with_values(np.where(spoiled[:, None], 3.0, 1.0) * small_plastic.value)
    result = fit(corrupted, entry["model"], preset="exact", weights=np.where(spoiled, 0.0, 1.0))
    assert result.n_samples == int((~spoiled).sum()) and result.options["weights"]
    assert max(relative_errors(result.params(), entry["params"]).values()) < 1e-3
    with pytest.raises(ValueError, match="weights have shape"):
        fit(corrupted, "lambert", weights=np.ones(3))


def test_cut_angle_drops_grazing_samples_as_ngan_et_al(small_plastic):
    cos_cut = np.cos(np.radians(80.0))
    kept = int(((small_plastic.wi[:, 2] >= cos_cut) & (small_plastic.wo[:, 2] >= cos_cut)).sum())
    result = fit(small_plastic, "ggx+lambert", "l2cos", preset="exact", cut_angle=80)
    assert kept < small_plastic.n and result.n_samples == kept and result.options["cut_angle"] == 80
    assert max(relative_errors(result.params(), MATERIALS["plastic"]["params"]).values()) < 1e-3


def test_start_is_read_from_the_data():
    from fitbrdf.fit.init import estimate_features

    entry = MATERIALS["plastic"]
    samples = read_samples(os.path.join(ROOT, "data_synthetic", "plastic.h5"))
    features = estimate_features(samples)
    kd = np.asarray(entry["params"]["lambert.kd"])
    # The floor is the diffuse level plus GGX's tail at theta_h > 35 degrees: within 15%.
    np.testing.assert_allclose(np.pi * features.diffuse, kd, rtol=0.15)
    assert features.alpha == pytest.approx(entry["params"]["ggx.alpha"], rel=0.3)
    assert 0.0 < features.f0 <= 0.2


def test_two_lobe_material_is_recovered_as_two_lobes_ordered_by_width():
    truth = {"ggx1.ks": [0.3, 0.3, 0.3], "ggx1.alpha": 0.03, "ggx1.f0": 0.9,
             "ggx2.ks": [0.6, 0.5, 0.4], "ggx2.alpha": 0.3, "ggx2.f0": 0.2, "lambert.kd": [0.1, 0.2, 0.3]}
    samples = synthesize(make_model("2ggx+lambert", truth), (32, 16, 16))
    result = fit(samples, "2ggx+lambert", "log")
    assert result.converged, result.stages
    errors = relative_errors(result.params(), truth)
    assert max(errors.values()) < 1e-3, errors
    assert [lobe["note"] for lobe in result.lobes] == ["", "", ""]


def test_repeated_lobes_are_ordered_narrowest_first_whatever_their_order():
    from fitbrdf.fit.lobes import order_by_width

    swapped = make_model("2ggx+lambert", {"ggx1.alpha": 0.3, "ggx1.f0": 0.2, "ggx2.alpha": 0.03, "ggx2.f0": 0.9})
    ordered = order_by_width(swapped).params()
    assert (ordered["ggx1.alpha"], ordered["ggx1.f0"], ordered["ggx2.alpha"]) == (0.03, 0.9, 0.3)


def test_a_lobe_the_data_does_not_need_is_reported():
    # plastic.h5 has the two-lobe test's grid: the same compiled solver serves both.
    samples = read_samples(os.path.join(ROOT, "data_synthetic", "plastic.h5"))
    result = fit(samples, "2ggx+lambert", "log")
    notes = {lobe["label"]: lobe["note"] for lobe in result.lobes}
    assert notes["lambert"] == ""
    assert sum(bool(notes[k]) for k in ("ggx1", "ggx2")) == 1, result.lobes
    assert "note" in result.summary()


def test_data_that_breaks_energy_conservation_gives_a_fit_with_albedo_at_most_one():
    # kd 0.9 under a full-strength GGX reflects more than it receives at every angle.
    truth = {"lambert.kd": [0.9, 0.9, 0.9], "ggx.ks": [1.0, 1.0, 1.0], "ggx.alpha": 0.2, "ggx.f0": 1.0}
    samples = synthesize(make_model("ggx+lambert", truth), (16, 8, 8))
    free = fit(samples, "ggx+lambert", preset="exact", energy=False)
    assert max(free.albedo["max_albedo"]) > 1.5 and not free.albedo["constrained"]
    result = fit(samples, "ggx+lambert", preset="exact")
    assert result.albedo["constrained"] and result.stages[-1]["stage"] == "energy"
    assert max(result.albedo["max_albedo"]) <= 1.0 + 1e-6
    from fitbrdf.albedo import directional_albedo

    # The fit holds the albedo of its fixed-order rule to 1; an accurate integral on a finer
    # angle grid agrees to the rule's accuracy (measured 2.2e-5 above 1).
    rho = directional_albedo(result.model, np.radians(np.linspace(0.0, 89.0, 90)), tol=1e-6)
    assert rho.value.max() <= 1.0 + 1e-4


def test_the_energy_projection_brings_lobes_affine_in_their_scales_to_the_bound():
    # Ashikhmin-Shirley's rs is Schlick's F0 (the lobe does not vanish at 0), its diffuse
    # term goes as rd (1 - rs) (rd is linear, rs not even affine with rd), Disney's base_color
    # also tints its specular and sheen, by its luminance.  Divided as if their lobes were
    # linear in them, fits ended over the bound (real felt 1.024, malachite 1.102).
    from fitbrdf.fit import constraints, init
    from fitbrdf.fit.constraints import ScaleEntry
    from fitbrdf.geometry import local_geometry

    wi, wo, _, above = half_diff_grid(8, 8, 16)
    geometry = local_geometry(jnp.asarray(wi[above]), jnp.asarray(wo[above]))
    model = make_model("ashikhmin-shirley+ashikhmin-shirley-diffuse+disney+ggx+lambert", n_channels=3)
    entries = tuple(init._scale_entries(model, geometry))
    assert entries == (ScaleEntry(0, "rs", offset=True), ScaleEntry(1, "rd"),
                       ScaleEntry(2, "base_color", offset=True, coupled=True), ScaleEntry(3, "ks"), ScaleEntry(4, "kd"))
    assert np.all(np.asarray(constraints.max_albedo(model)[0]) > 2.0)
    projected = constraints.feasible(model, entries)[0]
    np.testing.assert_allclose(np.asarray(constraints.max_albedo(projected)[0]), 1.0, rtol=1e-9)
    # Coupled: one factor for every channel, so only the brightest reaches the bound.
    tinted = make_model("disney+lambert", {"disney.specular_tint": 0.5, "disney.sheen": 0.5, "disney.sheen_tint": 0.5,
                                           "lambert.kd": [0.9, 0.5, 0.2]})
    entries = tuple(init._scale_entries(tinted, geometry))
    assert entries == (ScaleEntry(0, "base_color", offset=True, coupled=True), ScaleEntry(1, "kd"))
    projected, factor, _ = constraints.feasible(tinted, entries)
    rho = np.asarray(constraints.max_albedo(projected)[0])
    assert rho.max() == pytest.approx(1.0, rel=1e-9) and np.all(rho < 1.0 + 1e-9)
    assert np.ptp(np.asarray(factor)) == 0.0 and float(factor[0]) > 1.5


def test_the_final_projection_leaves_the_scaled_lobes_only_the_albedo_the_penalised_ones_leave():
    # Lambert's albedo is kd: the first lobe, not among the entries, stands for a lobe the
    # penalty holds, ended 4e-4 short of the bound.  During the solve the scaled lobe keeps
    # MIN_ROOM; the final projection (NO_ROOM) gives it what is left.
    from fitbrdf.fit import constraints

    model = make_model("2lambert", {"lambert1.kd": [0.9996] * 3, "lambert2.kd": [0.3] * 3})
    entries = (constraints.ScaleEntry(1, "kd"),)
    during = constraints.feasible(model, entries)[0]
    np.testing.assert_allclose(np.asarray(during.lobes[1].kd), constraints.MIN_ROOM, rtol=1e-12)
    final, factor, _ = constraints.feasible(model, entries, constraints.NO_ROOM)
    np.testing.assert_allclose(np.asarray(final.lobes[1].kd), 1.0 - 0.9996, rtol=1e-9)
    np.testing.assert_allclose(np.asarray(factor), 0.3 / (1.0 - 0.9996), rtol=1e-9)
    assert float(np.max(np.asarray(constraints.max_albedo(final)[0]))) <= 1.0 + 1e-12


def test_data_that_breaks_energy_conservation_gives_an_ashikhmin_shirley_fit_with_albedo_at_most_one():
    # The specular lobe has no parameter it is proportional to (its rs is Schlick's F0): the
    # projection scales the Lambert lobe into the albedo the specular one leaves.  Projected as
    # a scale too, rs left this fit at albedo 1.043 (its truth's is 1.20), a fit of real felt
    # at 1.024.
    truth = {"lambert.kd": [0.95] * 3, "ashikhmin-shirley.rs": [0.1] * 3, "ashikhmin-shirley.n": 20.0}
    samples = synthesize(make_model("ashikhmin-shirley+lambert", truth), (16, 8, 8))
    result = fit(samples, "ashikhmin-shirley+lambert", preset="exact")
    assert result.albedo["constrained"] and max(result.albedo["unconstrained_max_albedo"]) > 1.2
    assert max(result.albedo["max_albedo"]) <= 1.0 + 1e-6
    from fitbrdf.albedo import directional_albedo

    rho = directional_albedo(result.model, np.radians(np.linspace(0.0, 89.0, 90)), tol=1e-6)
    assert rho.value.max() <= 1.0 + 1e-4


def test_the_energy_stage_holds_a_channel_inside_the_bound_where_its_constrained_optimum_is(monkeypatch):
    # The truth of benchmarks/batch_merl.py's synthetic-039: red and green break the bound; held
    # to it, green's albedo moves the shape so that red's optimum is inside (albedo 0.977).
    truth = {"lambert.kd": [0.338, 0.439, 0.241], "ggx.ks": [0.865, 0.936, 0.51], "ggx.alpha": 0.0312,
             "ggx.f0": 0.765}
    samples = synthesize(make_model("ggx+lambert", truth), (16, 8, 8))
    result = fit(samples, "ggx+lambert", preset="exact")
    rho = result.albedo["max_albedo"]
    assert min(result.albedo["unconstrained_max_albedo"][:2]) > 1.05
    assert rho[1] == pytest.approx(1.0, abs=2e-6) and rho[0] < 0.99, rho
    # Data that differ by rounding reach the same optimum: restarted from the projected model,
    # green sat on the projection's kink, every step was refused, and red stayed one inward step
    # inside (0.999, the loss 1% higher) for most such data.
    nudged = dataclasses.replace(samples, value=samples.value * (1.0 + 1e-13))
    assert fit(nudged, "ggx+lambert", preset="exact").loss_value == pytest.approx(result.loss_value, rel=1e-6)
    # A local minimum over energy-conserving models: no nearby one projected onto the bound fits
    # better (the solve's samples are these: fewer than the scout's).
    from fitbrdf.fit.constraints import ScaleEntry, max_albedo, scale_down

    layout = Layout.of(result.model)
    x = layout.physical_vector(result.model)
    metric = get_metric("log")
    rng = np.random.default_rng(3)

    def loss_at(model):
        f = np.asarray(model(samples.wi, samples.wo))
        return float(metric_error(metric, f, samples.value, samples.wi[:, 2], samples.weight))

    assert loss_at(result.model) == pytest.approx(result.loss_value, rel=1e-12)
    for _ in range(12):
        model = layout.from_physical(jnp.asarray(x * (1.0 + 2e-3 * rng.normal(size=x.shape))))
        model = scale_down(model, [ScaleEntry(0, "ks"), ScaleEntry(1, "kd")], np.asarray(max_albedo(model)[0]))
        assert loss_at(model) >= result.loss_value * (1.0 - 1e-9)
    # Without the check for a lower loss inside, the solve leaves red on the bound.
    from fitbrdf.fit import solve

    monkeypatch.setattr(solve, "ENERGY_RESTARTS", 0)
    stuck = fit(samples, "ggx+lambert", preset="exact")
    assert stuck.albedo["max_albedo"][0] == pytest.approx(1.0, abs=2e-6)
    assert stuck.loss_value > 1.005 * result.loss_value


def test_the_energy_stages_refinement_reaches_the_constrained_optimum_an_independent_minimiser_finds(monkeypatch):
    # The truth of benchmarks/batch_merl.py's synthetic-029 (to 4 digits): its fit breaks the
    # bound far, and along the refinement's steps the projection's own curvature is far above
    # the solve's.  A refused step is retried with the curvature measured along it: with two
    # retries every step was refused here, 7.8e-5 above the fit with eight, which BFGS's line
    # searches then lowered by 3e-9.
    import scipy.optimize

    from fitbrdf.fit import constraints, solve
    from fitbrdf.geometry import local_geometry

    truth = {"lambert.kd": [0.523, 0.5379, 0.1137], "ggx.ks": [0.2214, 0.7206, 0.3717], "ggx.alpha": 0.1228,
             "ggx.f0": 0.9459}
    samples = synthesize(make_model("ggx+lambert", truth), (16, 16, 32))
    result = fit(samples, "ggx+lambert")
    assert result.stages[-1]["stage"] == "energy" and max(result.albedo["unconstrained_max_albedo"]) > 1.2
    assert max(result.albedo["max_albedo"]) <= 1.0 + 1e-6 and result.status == "successful"
    # scipy's BFGS on the loss of the projected model, from the fit's result.
    layout = Layout.of(result.model)
    geometry = local_geometry(jnp.asarray(samples.wi), jnp.asarray(samples.wo))
    metric = get_metric("log")

    @jax.jit
    def loss_and_gradient(u):
        def loss(u):
            entries = (constraints.ScaleEntry(0, "ks"), constraints.ScaleEntry(1, "kd"))
            model, _, _ = constraints.feasible(layout.to_model(u), entries)
            f = model.eval(geometry)
            return metric_error(metric, f, jnp.asarray(samples.value), geometry.cos_i, jnp.asarray(samples.weight))

        return jax.value_and_grad(loss)(u)

    u = np.asarray(layout.to_unconstrained(result.model))
    assert float(loss_and_gradient(jnp.asarray(u))[0]) == pytest.approx(result.loss_value, rel=1e-9)
    lowest = scipy.optimize.minimize(lambda v: tuple(np.asarray(a, float) for a in loss_and_gradient(jnp.asarray(v))),
                                     u, jac=True, method="BFGS", options={"gtol": 1e-14, "maxiter": 200}).fun
    assert lowest >= result.loss_value * (1.0 - 1e-5), (lowest, result.loss_value)
    monkeypatch.setattr(solve, "ENERGY_REFINE_RETRIES", 2)
    assert fit(samples, "ggx+lambert").loss_value > result.loss_value * (1.0 + 3e-5)


def test_a_fit_whose_subset_optimum_breaks_the_bound_skips_the_polish_the_energy_stage_would_undo(monkeypatch):
    # The energy stage solves again on the scout's samples from the fit's optimum: polished
    # or not, it ends at the same constrained optimum, to its tolerance.
    from fitbrdf.fit import solve

    # Beckmann's lobe, which GGX fits only roughly: the subset's optimum is not every sample's.
    truth = {"lambert.kd": [0.9, 0.9, 0.9], "beckmann.ks": [1.0, 1.0, 1.0], "beckmann.alpha": 0.2,
             "beckmann.f0": 1.0}
    samples = synthesize(make_model("beckmann+lambert", truth), (32, 32, 64), noise=0.02, seed=2)
    skipped = fit(samples, "ggx+lambert", preset="fast")
    assert [s["stage"] for s in skipped.stages] == ["scout", "subset", "polish", "energy"]
    assert skipped.stages[2]["iterations"] == 0 and skipped.stages[2]["loss_value"] is None
    assert max(skipped.albedo["max_albedo"]) <= 1.0 + 1e-6 and skipped.status == "successful"
    # Its errors are every sample's, at the final model.
    f = np.asarray(skipped.model(samples.wi, samples.wo))
    keep = samples.valid
    every = metric_error(get_metric("log"), f[keep], samples.value[keep], samples.wi[keep, 2], samples.weight[keep])
    assert skipped.loss_value == pytest.approx(float(every), rel=1e-12)
    # Polished (to a tolerance at which it takes a step here), then solved again.
    monkeypatch.setattr(solve, "BOUND_SKIPS_POLISH", np.inf)
    monkeypatch.setitem(solve.PRESETS, "fast", solve.PRESETS["fast"][:2] + (1e-10,))
    polished = fit(samples, "ggx+lambert", preset="fast")
    assert polished.stages[2]["iterations"] >= 1 and polished.stages[-1]["stage"] == "energy"
    assert skipped.loss_value == pytest.approx(polished.loss_value, rel=1e-6)


def test_the_energy_stage_is_refined_on_the_subsets_samples_after_its_solve_on_the_scouts(monkeypatch):
    # The stage solves on the scout's 4,096 samples; its result is then refined on the
    # subset's, which holds 16 times as many (fast preset): a lower loss over energy-conserving
    # models there, and on every sample.
    from fitbrdf.fit import solve

    truth = {"lambert.kd": [0.95, 0.855, 0.76], "beckmann.ks": [1.0, 1.0, 1.0], "beckmann.alpha": 0.3,
             "beckmann.f0": 1.0}
    samples = synthesize(make_model("beckmann+lambert", truth), (32, 32, 64), noise=0.05, seed=2)
    refined = fit(samples, "ggx+lambert", preset="fast")
    monkeypatch.setattr(solve, "ENERGY_REFINE_ITERATIONS", 0)
    unrefined = fit(samples, "ggx+lambert", preset="fast")
    taken, why = refined.stages[-1]["refined"]["subset"]
    assert refined.stages[-1]["stage"] == "energy" and why == "converged" and taken >= 1
    assert unrefined.stages[-1]["refined"]["subset"][0] == 0
    for result in (refined, unrefined):
        assert max(result.albedo["max_albedo"]) <= 1.0 + 1e-6 and result.status == "successful"
    subset = solve._prepare_data(samples, None, None).stratified(solve.PRESETS["fast"][0], 0)
    every = samples.only_valid()
    metric = get_metric("log")

    def loss_on(data, model):
        f = np.asarray(model(data.wi, data.wo))
        return float(metric_error(metric, f, data.value, data.wi[:, 2], data.weight))

    assert loss_on(subset, refined.model) < loss_on(subset, unrefined.model) * (1.0 - 1e-6)
    assert loss_on(every, refined.model) == pytest.approx(refined.loss_value, rel=1e-12)
    assert refined.loss_value < unrefined.loss_value * (1.0 - 1e-6)


def test_the_scouts_losses_program_serves_any_number_of_starts_in_its_own_row_count():
    # The energy stage's check (one row per channel on the bound, and the fit's) reuses the
    # scout's compiled losses, whose row count is the candidates': more channels than that
    # (spectral data) take more calls, never another shape.
    from fitbrdf.fit.solve import _losses_padded

    shapes = []

    def losses(starts, problem):
        shapes.append(starts.shape)
        return jnp.sum(starts, axis=1)

    starts = np.arange(14.0).reshape(7, 2)
    np.testing.assert_array_equal(_losses_padded(losses, 3, starts, None), starts.sum(axis=1))
    assert shapes == [(3, 2)] * 3


def test_every_fit_reports_its_largest_albedo_and_where(small_plastic):
    result = fit(small_plastic, "ggx+lambert", preset="exact")
    from fitbrdf.albedo import directional_albedo

    theta = np.radians(np.linspace(0.0, 89.0, 16))
    rho = directional_albedo(result.model, theta, tol=1e-6).value
    np.testing.assert_allclose(result.albedo["max_albedo"], rho.max(axis=0), rtol=1e-4)
    np.testing.assert_allclose(result.albedo["theta_deg"], np.degrees(theta[rho.argmax(axis=0)]))
    assert not result.albedo["constrained"] and "albedo   max" in result.summary()


def test_physical_vectors_map_to_the_model_and_its_unconstrained_vector():
    # The candidates are built as flat physical vectors (fitbrdf.fit.init); one layout holds a
    # lobe of every registered kind, so every parameter map is covered.
    model = make_model("+".join(sorted(LOBES)), n_channels=3)
    layout = Layout.of(model)
    x = layout.physical_vector(model)
    assert x.shape == (layout.size,)
    back = jax.jit(layout.from_physical)(jnp.asarray(x)).params()
    for name, value in model.params().items():
        np.testing.assert_array_equal(np.asarray(back[name]), np.asarray(value))
    np.testing.assert_allclose(np.asarray(jax.jit(layout.unconstrained_of_physical)(jnp.asarray(x))),
                               np.asarray(layout.compiled_to_unconstrained(model)), rtol=1e-15, atol=0)


def test_newton_step_leaves_out_directions_without_positive_curvature():
    from fitbrdf.fit.solve import _newton_step

    rotation, _ = np.linalg.qr(np.random.default_rng(0).normal(size=(3, 3)))
    curvature = rotation @ np.diag([4.0, -1.0, 0.0]) @ rotation.T
    gradient = rotation @ np.array([2.0, 5.0, 7.0])
    np.testing.assert_allclose(rotation.T @ _newton_step(curvature, gradient), [-0.5, 0.0, 0.0], atol=1e-12)


def test_the_polish_goes_on_where_the_errors_pass_finds_a_decrease_other_than_predicted():
    # fitbrdf.fit.solve._newton_steps on r.r = 1 + u^2 + c u^3 with exact Newton steps from
    # u = 0.01 (a gain of 1e-4 of r.r, checked by the errors' pass alone): on a quadratic (c = 0)
    # the step's measured decrease is the predicted one and it is the last; with c = 3 the
    # decrease differs from the prediction by 2.6e-6 and the polish takes a second step.
    from fitbrdf.fit.solve import _newton_steps

    def run(c):
        gradient_passes = []

        def stats_at(u):
            gradient_passes.append(float(u[0]))
            v = float(u[0])
            return {"loss": np.sqrt(1.0 + v * v + c * v**3), "gradient": np.array([v + 1.5 * c * v * v]),
                    "hessian": np.array([[1.0 + 3.0 * c * v]])}

        def final_at(u):
            v = float(u[0])
            return {"loss": np.sqrt(1.0 + v * v + c * v**3), "errors": {}, "at": u}

        u, _, steps, why = _newton_steps(stats_at, jnp.asarray([0.01]), 1e-9, 1e-30, final_at)
        return abs(float(u[0])), len(gradient_passes), steps, why

    assert run(0.0) == (0.0, 1, 1, "converged")
    u, passes, steps, why = run(3.0)
    assert (passes, steps, why) == (2, 2, "converged") and u < 1e-5


def _stub_subset_curvature(subset_loss, difference, iteration_matrix):
    """A fitbrdf.fit.solve._SubsetCurvature whose passes are closed forms: r.r / 2 of the
    subset is subset_loss(u) and the full set's is subset_loss(u) + difference(u) (each
    returning (value, gradient)); r.r is 2 (r.r / 2) + 1, so that the loss stays above 0."""
    from fitbrdf.fit import solve

    def full_pass(u, problem):
        u = np.asarray(u)
        value, gradient = subset_loss(u)
        if problem == "polish":
            extra, extra_gradient = difference(u)
            value, gradient = value + extra, gradient + extra_gradient
        return {"loss": np.sqrt(2.0 * value + 1.0), "sum_sq": 2.0 * value + 1.0, "gradient": gradient}

    weight = np.ones(4)
    return solve._SubsetCurvature(None, full_pass, {"subset": "subset", "polish": "polish"}, weight, weight,
                                  np.asarray(iteration_matrix, float))


def test_the_polish_learns_how_the_full_sets_curvature_differs_from_the_subsets(monkeypatch):
    # Along a flat valley the subset's curvature is off by its sampling error: here the full
    # set's r.r / 2 is the subset's plus -0.9 (u1 + 1/9)^2 / 2, whose curvature along u1 is 0.1
    # where the subset's is 1, and whose optimum is u = (0, 1).  The first step, whose
    # correction is linear, goes a tenth of the way; SR1's update from that step gives the
    # next the difference's curvature, and it lands on the optimum.  Without the update the
    # steps go 1 - 0.9^k of the way and stop at the cap short of it.
    from fitbrdf.fit import solve

    def subset_loss(u):  # a quartic along u0, so that each step's minimisation iterates
        return 0.5 * u[0] ** 2 + 0.25 * u[0] ** 4 + 0.5 * u[1] ** 2, np.array([u[0] + u[0] ** 3, u[1]])

    def difference(u):
        return -0.45 * (u[1] + 1.0 / 9.0) ** 2, np.array([0.0, -0.9 * (u[1] + 1.0 / 9.0)])

    def polish():
        curvature = _stub_subset_curvature(subset_loss, difference, np.eye(2))
        return solve._newton_steps(curvature.stats, jnp.asarray([0.3, 0.0]), 1e-12, 1e-30, None, curvature.step)

    u, _, steps, why = polish()
    assert why == "converged" and steps <= 4
    np.testing.assert_allclose(np.asarray(u), [0.0, 1.0], atol=1e-6)
    monkeypatch.setattr(solve._SubsetCurvature, "_learn_correction", lambda *args: None)
    u, _, steps, why = polish()
    assert why == "max steps" and abs(float(u[1]) - 1.0) > 0.1


def test_a_polish_step_is_shortened_until_the_corrected_loss_falls():
    # An iteration matrix 1e4 times too small sends the Newton step 1e4 too far, where the
    # subset's quartic loss rises; the step is quartered until the corrected loss falls, and
    # then iterates towards the minimum of the corrected loss (u = 0: no difference between
    # the sets), within its count of passes.
    subset_loss = lambda u: (0.25 * u[0] ** 4 + 0.005 * u[0] ** 2, np.array([u[0] ** 3 + 0.01 * u[0]]))  # noqa: E731
    no_difference = lambda u: (0.0, np.zeros(1))  # noqa: E731
    curvature = _stub_subset_curvature(subset_loss, no_difference, [[1e-4]])
    u = jnp.asarray([1.0])
    delta, predicted = curvature.step(u, curvature.stats(u))
    start_loss = subset_loss(np.array([1.0]))[0]
    assert abs(1.0 + float(delta[0])) < 0.05
    assert predicted == pytest.approx(2.0 * (start_loss - subset_loss(1.0 + delta)[0]), rel=1e-12)
    assert 0.9999 * 2.0 * start_loss < predicted < 2.0 * start_loss


def test_the_subset_stage_reaches_the_optimum_levenberg_marquardt_reaches(monkeypatch):
    # The subset stage takes Newton's iterations with the scout's Hessian, and hands over to
    # Levenberg-Marquardt where they do not converge; with no iterations allowed, LM does it all.
    from fitbrdf.fit import solve

    entry = MATERIALS["plastic"]
    samples = synthesize(material_model(entry), (32, 32, 64), noise=0.02, seed=2)
    newton = fit(samples, entry["model"], "log", preset="fast", energy=False)
    monkeypatch.setattr(solve, "SUBSET_NEWTON_MAX_ITERATIONS", 0)
    damped = fit(samples, entry["model"], "log", preset="fast", energy=False)
    assert newton.stages[1]["stage"] == damped.stages[1]["stage"] == "subset"
    assert newton.stages[1]["status"] == damped.stages[1]["status"] == "successful"
    assert (newton.stages[1]["solver"], damped.stages[1]["solver"]) == ("newton", "newton, then lm")
    assert newton.stages[1]["loss_value"] == pytest.approx(damped.stages[1]["loss_value"], rel=1e-9)
    assert newton.loss_value == pytest.approx(damped.loss_value, rel=1e-12)


def test_the_polish_on_chunks_of_the_subsets_size_agrees_with_one_problem(monkeypatch):
    """Split into chunks of the subset's size (solve._problem, as a MERL file's polish is),
    every sample's problem gives the fit of one problem to rounding; also on read-only
    directions, whose chunks' geometry is kept for the next fit, and with bins missing there."""
    from fitbrdf.fit import solve
    from fitbrdf.io.samples import freeze

    entry = MATERIALS["plastic"]
    # The grid and preset of the subset-stage test above: the fits reuse its compiled programs.
    samples = synthesize(material_model(entry), (32, 32, 64), noise=0.02, seed=2)
    whole = fit(samples, entry["model"], "log", preset="fast", energy=False)
    built = []
    problem = solve._problem

    def recorded(stage, dtype, metric_name, placement, chunk=None, kept_geometry=None):
        built.append((chunk, problem(stage, dtype, metric_name, placement, chunk, kept_geometry)))
        return built[-1][1]

    monkeypatch.setattr(solve, "_problem", recorded)
    monkeypatch.setattr(solve, "CHUNK_MIN", 1 << 14)
    monkeypatch.setattr(solve, "CHUNKS_MIN", 2)
    shared = dataclasses.replace(samples, wi=freeze(samples.wi.copy()), wo=freeze(samples.wo.copy()))
    valid, value = shared.valid.copy(), shared.value.copy()
    valid[np.random.default_rng(5).choice(np.flatnonzero(valid), 40, replace=False)] = False
    holes = dataclasses.replace(shared, value=value, valid=valid)
    fresh_holes = dataclasses.replace(holes, wi=holes.wi.copy(), wo=holes.wo.copy())
    fits = {name: fit(data, entry["model"], "log", preset="fast", energy=False)
            for name, data in [("chunked", samples), ("shared", shared), ("kept", shared), ("holes", holes),
                               ("fresh holes", fresh_holes)]}
    chunked = [result for chunk, result in built if chunk is not None]
    assert len(chunked) == 5 and all(isinstance(p, tuple) and len(p) == -(-samples.n_valid // (1 << 14))
                                     for p in chunked)
    assert all(piece.value.shape[0] == 1 << 14 for piece in chunked[0])
    assert chunked[2][0].geometry is chunked[1][0].geometry and chunked[3][0].geometry is chunked[1][0].geometry
    for name in ("chunked", "shared", "kept"):
        result = fits[name]
        assert [s["iterations"] for s in result.stages] == [s["iterations"] for s in whole.stages], name
        assert result.loss_value == pytest.approx(whole.loss_value, rel=1e-12), name
        for key, v in whole.params().items():
            np.testing.assert_allclose(result.params()[key], v, rtol=1e-9, err_msg=f"{name} {key}")
    assert fits["holes"].loss_value == pytest.approx(fits["fresh holes"].loss_value, rel=1e-12)
    for key, v in fits["fresh holes"].metrics.items():
        assert fits["holes"].metrics[key] == pytest.approx(v, rel=1e-12), key


def test_read_only_directions_keep_their_geometry_for_the_next_fit():
    # A MERL file's samples share one read-only grid: the geometry of the fit on every sample is
    # kept for the next fit (fitbrdf.fit.solve._KeptGeometry), also for a file with a few bins
    # marked missing (their rows get zero weight, whatever value they hold), and the fits agree
    # with fits whose directions are fresh, writeable arrays.
    from fitbrdf.fit import solve
    from fitbrdf.io.samples import freeze

    entry = MATERIALS["plastic"]
    # The grid of the subset-preset test above: the fits reuse its compiled programs.
    samples = synthesize(material_model(entry), (32, 32, 64), noise=0.02, seed=4)
    shared = dataclasses.replace(samples, wi=freeze(samples.wi.copy()), wo=freeze(samples.wo.copy()))
    first = fit(shared, entry["model"], "log", energy=False)
    keeper = solve._KeptGeometry.of_this_thread()
    kept = keeper.entry
    assert kept is not None and kept.wi() is shared.wi and kept.rows.size == shared.n_valid
    again = fit(shared, entry["model"], "log", energy=False)
    assert again.loss_value == first.loss_value and keeper.entry is kept
    # Another thread keeps its own: two batch workers computing on the same JAX arrays at once
    # crashed jaxlib (benchmarks/checks/test_batch_threads.py).
    elsewhere = {}

    def fit_in_a_thread():
        elsewhere["result"] = fit(shared, entry["model"], "log", energy=False)
        elsewhere["entry"] = solve._KeptGeometry.of_this_thread().entry

    worker = threading.Thread(target=fit_in_a_thread)
    worker.start()
    worker.join()
    assert elsewhere["result"].loss_value == first.loss_value
    assert elsewhere["entry"] is not None and elsewhere["entry"].geometry is not kept.geometry
    assert keeper.entry is kept

    valid, value = shared.valid.copy(), shared.value.copy()
    missing = np.random.default_rng(5).choice(np.flatnonzero(valid), 40, replace=False)
    valid[missing], value[missing] = False, np.nan
    holes = dataclasses.replace(shared, value=value, valid=valid)
    with_holes = fit(holes, entry["model"], "log", energy=False)
    assert keeper.entry is kept  # reused, not replaced
    fresh = fit(dataclasses.replace(holes, wi=holes.wi.copy(), wo=holes.wo.copy()), entry["model"], "log",
                energy=False)
    assert with_holes.converged and fresh.converged and with_holes.n_samples == fresh.n_samples
    assert with_holes.loss_value == pytest.approx(fresh.loss_value, rel=1e-9)
    for name, v in fresh.params().items():
        np.testing.assert_allclose(with_holes.params()[name], v, rtol=1e-6)
    for name, v in fresh.metrics.items():
        assert with_holes.metrics[name] == pytest.approx(v, rel=1e-9), name
