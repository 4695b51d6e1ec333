"""Model selection within an error budget, and scene weighting (fitbrdf.select, fitbrdf.scene).

Truth is the model each data set was synthesised from.  Every fit here uses one sample count
(a 16 x 16 x 16 half/difference grid: 3,088 samples, one solver stage), preset fast and no
energy stage, so that the few model structures compile once for the module.
"""
import json

import jax.numpy as jnp
import numpy as np
import pytest

from fitbrdf import fit, make_model
from fitbrdf.cli import EXIT_INPUT, EXIT_OK, EXIT_OVER_BUDGET, _read_result, main
from fitbrdf.errors import FitbrdfError, InputFileError
from fitbrdf.fit import METRICS
from fitbrdf.fit.losses import metric_error
from fitbrdf.geometry import local_geometry, rotate_z, spherical_to_cartesian
from fitbrdf.io import Samples, write_samples
from fitbrdf.scene import load_scene, parse_scene, scene_weights
from fitbrdf.select import Budget, information_criteria, select
from fitbrdf.synthetic import synthesize

GRID = (16, 16, 16)
FAST = {"preset": "fast", "energy": False}
KD = [0.3, 0.2, 0.1]
ONE_LOBE = make_model("ggx+lambert", {"lambert.kd": KD, "ggx.ks": [1.0] * 3, "ggx.alpha": 0.1, "ggx.f0": 0.04})
TWO_LOBES = make_model("2ggx+lambert", {"lambert.kd": KD, "ggx1.ks": [0.5] * 3, "ggx1.alpha": 0.04, "ggx1.f0": 0.9,
                                        "ggx2.ks": [0.8] * 3, "ggx2.alpha": 0.35, "ggx2.f0": 0.9})
ANISOTROPIC = make_model("ggx-aniso+lambert", {"lambert.kd": KD, "ggx-aniso.ks": [1.0] * 3, "ggx-aniso.alpha_x": 0.05,
                                               "ggx-aniso.alpha_y": 0.3, "ggx-aniso.f0": 0.9})
# No Fresnel and a Blinn-Phong tail: what ggx+lambert cannot match everywhere at once.
PHONG = make_model("blinn-phong+lambert", {"lambert.kd": KD, "blinn-phong.ks": [0.8] * 3, "blinn-phong.n": 30.0})
GRAZING = {"kind": "local", "view_distribution": {"theta_deg": [72, 88], "samples": 64},
           "environment": {"sky": "constant"}}


@pytest.fixture(scope="module")
def one_lobe():
    return synthesize(ONE_LOBE, GRID, source="one_lobe", noise=0.02, seed=1)


@pytest.fixture(scope="module")
def one_lobe_selection(one_lobe):
    # Richest first on purpose: the ladder is put in cost order whatever the order given.
    return select(one_lobe, 0.02, candidates=["2ggx+lambert", "ggx+lambert"],
                  diagnose=["second_lobe", "fresnel", "anisotropy"], **FAST)


def truth_error(truth, samples, name="log"):
    g = local_geometry(jnp.asarray(samples.wi), jnp.asarray(samples.wo))
    return float(metric_error(METRICS[name], truth.eval(g), jnp.asarray(samples.value), g.cos_i,
                              jnp.asarray(samples.weight)))


def test_one_lobe_data_selects_one_lobe_not_a_richer_model(one_lobe, one_lobe_selection):
    sel = one_lobe_selection
    assert [c.spec for c in sel.candidates] == ["ggx+lambert", "2ggx+lambert"]
    assert sel.chosen.spec == "ggx+lambert" and sel.within_budget
    # Both meet the budget; the cheaper wins, and at the level of the noise the truth has.
    assert all(c.within_budget for c in sel.candidates)
    assert sel.chosen.errors["log"] <= truth_error(ONE_LOBE, one_lobe) * 1.001
    assert sel.chosen.result.params()["ggx.alpha"] == pytest.approx(0.1, rel=0.05)
    assert sel.chosen.uniform == sel.chosen.errors
    assert not sel.features["second_lobe"]["needed"]
    fresnel = sel.features["fresnel"]
    assert fresnel["needed"] and fresnel["f0"] == pytest.approx(0.04, abs=0.01)
    assert fresnel["error_without"] > 10 * fresnel["error_with"]
    assert sel.features["anisotropy"]["needed"] is None and "phi_h = 0" in sel.features["anisotropy"]["reason"]
    assert np.isfinite(sel.chosen.bic) and np.isfinite(sel.chosen.aic)
    assert 0 <= sel.perceptual["mean"] < 2.0
    json.dumps(sel.to_dict())


def test_two_lobe_material_selects_two_lobes():
    samples = synthesize(TWO_LOBES, GRID, source="two_lobes", noise=0.02, seed=2)
    sel = select(samples, 0.02, candidates=["ggx+lambert", "2ggx+lambert"], diagnose=["second_lobe"], **FAST)
    one, two = sel.candidates
    assert not one.within_budget and two.within_budget and sel.chosen is two
    assert two.errors["log"] <= truth_error(TWO_LOBES, samples) * 1.001
    params = two.result.params()
    assert [params["ggx1.alpha"], params["ggx2.alpha"]] == pytest.approx([0.04, 0.35], rel=0.1)
    assert sel.features["second_lobe"]["needed"] and sel.features["second_lobe"]["delta_bic"] < 0


def rotated_grid(model, seed=3):
    """The grid's pairs each turned about the normal by a random phi_h: data that see every
    azimuth, which an anisotropic lobe needs (the grid alone has phi_h = 0 only)."""
    grid = synthesize(ONE_LOBE, GRID)
    phi = np.random.default_rng(seed).uniform(0.0, 2 * np.pi, grid.n)
    wi, wo = np.asarray(rotate_z(grid.wi, phi)), np.asarray(rotate_z(grid.wo, phi))
    return Samples(wi, wo, np.asarray(model(wi, wo)), grid.weight, grid.valid, source="anisotropic")


def test_anisotropic_material_selects_an_anisotropic_model():
    samples = rotated_grid(ANISOTROPIC)
    sel = select(samples, 0.02, candidates=["ggx+lambert", "ggx-aniso+lambert"], diagnose=["anisotropy"], **FAST)
    assert sel.chosen.spec == "ggx-aniso+lambert" and not sel.candidates[0].within_budget
    params = sel.chosen.result.params()
    assert sorted([params["ggx-aniso.alpha_x"], params["ggx-aniso.alpha_y"]]) == pytest.approx([0.05, 0.3], rel=0.02)
    assert sel.features["anisotropy"]["needed"]
    # The data render by the nearest of 3,088 scattered samples in (wi, wo) (mean 2.97 measured),
    # not in isotropic half/difference angles (mean 7.2, max 46, before that lookup).
    assert sel.perceptual["mean"] < 5.0


def held_out(theta_o_deg, n=4000, seed=5):
    """Pairs off the data's grid: theta_o uniform in solid angle over the band, wi over the hemisphere."""
    rng = np.random.default_rng(seed)
    lo, hi = np.cos(np.radians(theta_o_deg))
    wo = spherical_to_cartesian(np.arccos(rng.uniform(hi, lo, n)), rng.uniform(0, 2 * np.pi, n))
    wi = spherical_to_cartesian(np.arccos(rng.uniform(0.02, 1.0, n)), rng.uniform(0, 2 * np.pi, n))
    return np.asarray(wi), np.asarray(wo)


def error_against_truth(model, truth, pairs):
    g = local_geometry(jnp.asarray(pairs[0]), jnp.asarray(pairs[1]))
    return float(metric_error(METRICS["log"], model.eval(g), truth.eval(g), g.cos_i, jnp.ones(len(pairs[0]))))


def test_grazing_scene_weights_lower_the_grazing_error_at_a_measured_cost_elsewhere():
    samples = synthesize(PHONG, GRID, source="phong", noise=0.02, seed=4)
    weights = scene_weights(parse_scene(GRAZING, "grazing.json"), samples)
    measure = samples.weight * weights.weights
    # By reciprocity a scene's grazing view also lands on samples whose wi is the grazing one.
    grazing = np.degrees(np.arccos(np.minimum(samples.wi[:, 2], samples.wo[:, 2]))) > 70
    assert measure[grazing].sum() / measure.sum() > 0.85 > samples.weight[grazing].sum() / samples.weight.sum()
    assert weights.covered == 1.0 and weights.symmetry == "isotropic"
    uniform = fit(samples, "ggx+lambert", **FAST)
    weighted = fit(samples, "ggx+lambert", weights=weights.weights, **FAST)
    steep, shallow = held_out((70, 89)), held_out((0, 60))
    before = error_against_truth(uniform.model, PHONG, steep), error_against_truth(uniform.model, PHONG, shallow)
    after = error_against_truth(weighted.model, PHONG, steep), error_against_truth(weighted.model, PHONG, shallow)
    # Measured: grazing 0.068 -> 0.022, elsewhere 0.073 -> 0.117.
    assert after[0] < 0.5 * before[0]
    assert after[1] > 1.2 * before[1]


def test_weights_are_normalised_floored_and_invariant_under_turns_of_the_scene(one_lobe):
    view = {"theta_deg": 40, "phi_deg": 0}
    light = {"direction": {"theta_deg": 40, "phi_deg": 180}}
    base = scene_weights(parse_scene({"kind": "local", "views": [view], "lights": [light]}), one_lobe)
    turned = scene_weights(parse_scene({"kind": "local", "views": [{**view, "phi_deg": 70}],
                                        "lights": [{"direction": {"theta_deg": 40, "phi_deg": 250}}]}), one_lobe)
    np.testing.assert_allclose(turned.weights, base.weights, rtol=1e-9, atol=1e-12)
    m = one_lobe.weight
    assert np.sum(m * base.weights) / m.sum() == pytest.approx(1.0)
    assert base.weights.min() == pytest.approx(base.floor)
    # The mass sits near the mirror pair (theta_h = 0, theta_d = 40 degrees).
    h = one_lobe.wi + one_lobe.wo
    theta_h = np.degrees(np.arccos(h[:, 2] / np.linalg.norm(h, axis=1)))
    theta_d = np.degrees(np.arccos(np.sum(one_lobe.wi * h, axis=1) / np.linalg.norm(h, axis=1)))
    near = (theta_h < 15) & (np.abs(theta_d - 40) < 15)
    assert np.sum((m * base.weights)[near]) / np.sum(m * base.weights) > 0.9
    zero_floor = scene_weights(parse_scene({"kind": "local", "views": [view], "lights": [light], "floor": 0}),
                               one_lobe)
    assert zero_floor.weights.min() == 0.0


def test_scene_files_json_and_toml_agree_and_bad_fields_are_named(tmp_path, one_lobe):
    (tmp_path / "s.json").write_text(json.dumps({"lights": [[-1, 1, 1], {"direction": [1, 0, 1], "irradiance": 2}],
                                                 "camera": {"direction": [0, 1, 1]}, "resolution": 16}))
    (tmp_path / "s.toml").write_text('resolution = 16\nlights = [[-1, 1, 1], {direction = [1, 0, 1], irradiance = 2}]'
                                     '\n[camera]\ndirection = [0, 1, 1]\n')
    a, b = (scene_weights(load_scene(tmp_path / name), one_lobe).weights for name in ("s.json", "s.toml"))
    np.testing.assert_array_equal(a, b)
    cases = {
        '{"lights": [[0, 0, 0]]}': "'lights[0].direction'",
        '{"lights": [[0, 0, 1]], "kernel_deg": -1}': "'kernel_deg'",
        '{"lights": [[0, 0, 1]], "colour": 1}': "'colour': unknown field",
        '{"kind": "local", "lights": [[0, 0, 1]]}': "'views'",
        '{"kind": "local", "views": [[0, 0, -1]], "lights": [[0, 0, 1]]}': "'views[0]'",
        '{"environment": {"sky": "cloudy"}}': "'environment.sky'",
        '{"resolution": 8}': "no light",
        "[1, 2": "not valid JSON",
    }
    for text, expected in cases.items():
        path = tmp_path / "bad.json"
        path.write_text(text)
        with pytest.raises(InputFileError) as info:
            load_scene(path)
        assert str(path) in str(info.value) and expected in str(info.value), (text, str(info.value))


def test_budget_and_information_criteria():
    assert Budget.parse("0.02") == Budget(0.02) and Budget.parse("5%") == Budget(0.05, relative=True)
    for bad in ("0", "-1", "abc", "nan%"):
        with pytest.raises(FitbrdfError):
            Budget.parse(bad)
    bic, aic = information_criteria(0.1, 3, 1000.0)
    assert bic == pytest.approx(1000 * np.log(0.01) + 3 * np.log(1000)) and aic == pytest.approx(
        1000 * np.log(0.01) + 6)


def test_select_and_fit_with_a_scene_from_the_command_line(tmp_path, capsys, one_lobe):
    data = tmp_path / "one.h5"
    write_samples(data, one_lobe)
    scene = tmp_path / "scene.json"
    scene.write_text(json.dumps({"lights": [[-1, 1, 1]], "resolution": 24}))
    out, table = tmp_path / "chosen.json", tmp_path / "ladder.csv"
    args = ["select", data, "--budget", "2%", "--candidates", "ggx+lambert", "--features", "fresnel",
            "--scene", scene, "--preset", "fast", "--no-energy"]
    assert main([str(a) for a in args + ["--out", out, "--table", table]]) == EXIT_OK
    text = capsys.readouterr().out
    assert "chosen: ggx+lambert" in text and "feature fresnel: needed" in text and "CIEDE2000 of the scene" in text
    result, model = _read_result(str(out))  # what plot, render and export read
    assert model.spec == "ggx+lambert" and result["selection"]["chosen"] == "ggx+lambert"
    row = result["selection"]["candidates"][0]
    assert row["errors"]["log"] != row["uniform_errors"]["log"]  # the scene's measure and the data's
    assert "uniform.log" in table.read_text().splitlines()[0]
    # Nothing within a budget no fit meets: exit 4, the best by BIC still written.
    assert main([str(a) for a in args + ["--budget", "1e-9", "--out", tmp_path / "over.json", "--json"]]) \
        == EXIT_OVER_BUDGET
    report = json.loads(capsys.readouterr().out)
    assert not report["within_budget"] and report["chosen"] == "ggx+lambert" and (tmp_path / "over.json").exists()
    assert main([str(a) for a in args + ["--out", out]]) == EXIT_INPUT
    assert "exists" in capsys.readouterr().err
    bad = tmp_path / "bad.json"
    bad.write_text('{"lights": "up"}')
    assert main([str(a) for a in args[:-5] + ["--scene", bad, "--out", tmp_path / "none.json"]]) == EXIT_INPUT
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(bad) in err[0] and "'lights'" in err[0]
    assert not (tmp_path / "none.json").exists()
    assert main(["fit", str(data), "--model", "ggx+lambert", "--scene", str(scene), "--preset", "fast",
                 "--no-energy", "--json"]) == EXIT_OK
    payload = json.loads(capsys.readouterr().out)
    assert set(payload["scene"]["metrics_scene"]) == set(METRICS) == set(payload["scene"]["metrics_uniform"])
    assert payload["scene"]["delta_e_2000"]["mean"] >= 0
