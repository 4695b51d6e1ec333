"""Real measurements: every material of tests/test_realdata.py converges (the suite runs one),
the subsampling presets reach the exact preset's loss (three fits of 137,100 samples), the
default preset reaches it on two full MERL grids whose optimum lies on a bound, on every
real material a model fits at least as well as one it contains, and every model of the zoo
keeps the energy bound on four materials whose fits break it; about thirteen minutes on a
2-core CPU."""
import numpy as np
import pytest

from test_realdata import CASES, REALDATA, check_converges, nbrdf, real_fit, real_samples

from fitbrdf import Samples, fit, half_diff_grid
from fitbrdf.compare import zoo_specs


@pytest.mark.parametrize("name", sorted(CASES))
def test_lambert_ggx_fit_converges_on_every_real_material(name):
    check_converges(name)


@pytest.mark.parametrize("preset", ["fast", "default"])
def test_subsampling_presets_reach_the_exact_loss(preset):
    # Measured on paintedmetal (137,100 samples, 2026-12-14): log errors exact 0.00848619246,
    # default 0.00848619327, fast 0.00848619314 (the exact preset's LM alone stopped at
    # 0.0084881, before its Gauss-Newton refinement); the stated bound is the 0.1%.
    name = "nielsen/paintedmetal"
    exact, result = real_fit(name, "exact"), real_fit(name, preset)
    assert result.converged and exact.converged
    assert result.loss_value <= exact.loss_value * 1.001, (result.loss_value, exact.loss_value)
    stages = [(s["stage"], s["samples"]) for s in result.stages]
    subset = {"fast": 1 << 14, "default": 1 << 16}[preset]
    assert stages == [("scout", 4096), ("subset", subset), ("polish", result.n_samples)]
    assert [s["stage"] for s in exact.stages] == ["scout", "polish"] and exact.preset == "exact"
    # The polish's standard errors come from the subset's J^T J (fitbrdf.fit.solve._SubsetCurvature).
    # ggx.f0 sits on its bound of 1 (to 4e-13), where the sine transform's slope makes its
    # standard error rounding noise (1e-15 to 1e-14): compared are the ones above 1e-9.
    for key, se in exact.uncertainty["standard_errors"].items():
        se = np.asarray(se)
        ratio = np.asarray(result.uncertainty["standard_errors"][key]) / se
        assert np.all((np.abs(ratio - 1.0) < 0.1) | (se < 1e-9)), (key, ratio)


@pytest.mark.parametrize("name", ["rgl-isotropic/ilm_solo_m_68_rgb", "rgl-isotropic/chm_mint_rgb"])
def test_the_default_preset_reaches_the_exact_loss_where_the_full_grids_optimum_is_far_along_a_valley(name):
    # On the full MERL grid (1,096,216 samples; a 65,536-sample subset) the optimum of these
    # two has f0 on its bound of 1, along a valley so flat that the subset's optimum sat at
    # f0 = 0.973.  The polish's steps learn how the full set's curvature differs from the
    # subset's (fitbrdf.fit.solve._SubsetCurvature): measured 2026-12-21, default / exact - 1 =
    # +1.5e-11 (three steps) and -8.5e-12 (one), where steps without it stopped at +1.6e-5 and
    # +5.9e-6.  The bound is the default preset's tolerance (1e-7 of r.r, half that of the loss).
    wi, wo, weight, above = half_diff_grid(90, 90, 180)
    wi, wo, weight = wi[above], wo[above], weight[above]
    value = nbrdf.evaluate(nbrdf.load(str(REALDATA / f"{name}.h5")), wi, wo)
    samples = Samples(wi, wo, value, weight, np.ones(len(wi), bool), source=name)
    exact = fit(samples, "ggx+lambert", "log", preset="exact")
    default = fit(samples, "ggx+lambert", "log", preset="default")
    assert exact.converged and default.converged, default.stages
    assert abs(exact.params()["ggx.f0"] - 1.0) < 1e-6
    assert default.loss_value <= exact.loss_value * (1.0 + 5e-8), (default.loss_value, exact.loss_value)


MATERIALS = sorted(str(path.relative_to(REALDATA))[:-3] for path in REALDATA.glob("*/*.h5"))


@pytest.mark.parametrize("name", MATERIALS)
def test_a_model_that_contains_another_fits_every_real_material_at_least_as_well(name):
    # lambert is ggx+lambert with ks = 0, and ggx+lambert is 2ggx+lambert with one ks = 0: at
    # their optima (energy conserving, each), the larger model's loss is at most the smaller's,
    # to the fits' tolerance.  Measured on this grid with two retries of a refused step in the
    # energy stage's refinement: 2ggx+lambert ended 1.2e-3 above ggx+lambert on spectralon.
    samples = real_samples(name)
    results = [fit(samples, model, "log") for model in ("lambert", "ggx+lambert", "2ggx+lambert")]
    for result in results:
        assert result.converged, result.stages
        assert max(result.albedo["max_albedo"]) <= 1.0 + 1e-6, result.albedo
    losses = [result.loss_value for result in results]
    assert losses[1] <= losses[0] * (1.0 + 1e-7) and losses[2] <= losses[1] * (1.0 + 1e-7), losses


# Bright (felt, spectralon) and glossy (malachite, mint) materials whose fits break the bound
# with one model or another of the zoo.
ENERGY_MATERIALS = ["rgl-isotropic/acrylic_felt_white_rgb", "rgl-isotropic/cc_green_malachite_rgb",
                    "rgl-isotropic/chm_mint_rgb", "rgl-isotropic/spectralon_rgb"]


@pytest.mark.parametrize("spec", zoo_specs())
def test_every_zoo_model_keeps_the_energy_bound_on_real_materials_that_break_it(spec):
    # Found by this check: Ashikhmin-Shirley's rs (Schlick's F0) and Disney's base_color,
    # divided by the projection as if their lobes were linear in them, left fits at 1.024 (felt)
    # and 1.09 (malachite); with the penalty alone, Disney on mint ran its 128 steps to twice
    # the loss of the fit within the bound.
    for name in ENERGY_MATERIALS:
        result = fit(real_samples(name), spec, "log")
        assert np.isfinite(result.loss_value), (name, result.stages)
        assert max(result.albedo["max_albedo"]) <= 1.0 + 1e-6, (name, result.albedo)
        if result.albedo["constrained"]:
            assert result.stages[-1]["solve_status"] == "successful", (name, result.stages[-1])
