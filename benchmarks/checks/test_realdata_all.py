"""Real measurements: every material of tests/test_realdata.py converges (the suite runs two),
and the subsampling presets reach the exact preset's loss (three fits of 137,100 samples);
about two minutes on a 2-core CPU."""
import numpy as np
import pytest

from test_realdata import CASES, check_converges, real_fit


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
