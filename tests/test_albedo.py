"""fitbrdf.albedo against closed forms and an independent brute-force quadrature, and the
`fitbrdf albedo` command.

Every call in the registry-wide tests uses the same five directions and the same order of
the quadrature ladder, so that each lobe compiles its evaluation once and the shared node
rules once for the whole file; the brute-force reference (tests/albedo_reference.py) runs
eagerly and compiles nothing per lobe.
"""
import dataclasses
import itertools
import json
import os
import re
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fitbrdf import albedo
from fitbrdf.albedo import (albedo_at_order, albedo_curve, bihemispherical_albedo, directional_albedo,
                            max_directional_albedo, tabulated_albedo)
from fitbrdf.cli import main
from fitbrdf.errors import DataError
from fitbrdf.io import read_samples
from fitbrdf.models import LOBES, make_model
from fitbrdf.models.base import is_scale_parameter
from fitbrdf.synthetic import load_manifest, material_model, synthesize

from albedo_reference import reference_albedo, reference_width, variants

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DATA = os.path.join(ROOT, "data_synthetic")
MATERIALS = load_manifest(os.path.join(DATA, "manifest.json"))

ANGLES = np.deg2rad([0.0, 30.0, 60.0, 80.0, 89.0])
PHI = 0.3  # an azimuth off the anisotropic lobes' axes
TOP = len(albedo.HALF_VECTOR_ORDERS) - 1


def run(*args, cwd=ROOT):
    return subprocess.run([sys.executable, "-m", "fitbrdf", *args], cwd=cwd, capture_output=True, text=True,
                          timeout=600)


# ---------------------------------------------------------------- parameter sets


def lobe(name, params, n_channels=1):
    return make_model(name, {f"{name}.{k}": v for k, v in params.items()}, n_channels=n_channels)


# ---------------------------------------------------------------- accuracy


def test_lambert_albedo_is_kd():
    """In closed form (exact, zero error, and zero at the horizon, as f is), and by the product
    rule that lobes without a width are integrated with, which it integrates to rounding."""
    kd = np.array([0.2, 0.5, 0.9])
    model = make_model("lambert", {"lambert.kd": kd}, n_channels=3)
    for kind in ("hd", "dh"):
        rho = directional_albedo(model, np.append(ANGLES, 0.5 * np.pi), PHI, kind=kind)
        np.testing.assert_array_equal(rho.value, np.vstack([np.broadcast_to(kd, (ANGLES.size, 3)), np.zeros((1, 3))]))
        np.testing.assert_array_equal(rho.error, 0.0)
        theta, phi = jnp.asarray(ANGLES), jnp.full(ANGLES.shape, PHI)
        nodes = albedo._product_nodes(theta, phi, albedo.PRODUCT_ORDERS[TOP], True)
        integrated = albedo._integrate(model.lobes[0], (nodes,), "product", kind)[:, 0]
        np.testing.assert_allclose(integrated, np.broadcast_to(kd, integrated.shape), rtol=0, atol=1e-12)


@pytest.mark.parametrize("name", sorted(LOBES))
def test_agrees_with_brute_force_reference(name):
    """Every registered lobe, at its generic start and (with a width) as a lobe of width 1e-2
    and 1e-3, at the top of the ladder, against tests/albedo_reference.py: 1e-5 down to
    width 1e-2, 1e-3 at 1e-3 (relative where the albedo exceeds 1)."""
    cls = LOBES[name]
    # The reference converges to 4e-7 or better at its default size for every lobe but those
    # with V-groove masking, whose corners meet its rows of theta_i, slowly at grazing angles
    # (measured at theta_o = 89: 5e-5 with 8 panels of 8 nodes, 2e-6 with 14 of 14).
    v_groove = name in ("cook-torrance", "abc-microfacet")
    failures = []
    for label, params, tol in variants(cls):
        model = lobe(name, params)
        got = directional_albedo(model, ANGLES, PHI, order=TOP)
        width = reference_width(params)
        if v_groove:
            expected = np.concatenate([reference_albedo(model, ANGLES[:-1], PHI, width, panels=8, n=8),
                                       reference_albedo(model, ANGLES[-1:], PHI, width, panels=16, n=16)])
        else:
            expected = reference_albedo(model, ANGLES, PHI, width)
        error = np.abs(got.value - expected) / np.maximum(1.0, np.abs(expected))
        if not np.all(error <= tol):
            k = int(np.argmax(error[:, 0]))
            failures.append(f"{label}: error {error[k, 0]:.2e} > {tol:g} at theta_o {np.degrees(ANGLES[k]):g} deg "
                            f"(albedo {got.value[k, 0]:.9g}, reference {expected[k, 0]:.9g})")
    assert not failures, f"{name}: " + "; ".join(failures)


def test_adaptive_order_meets_the_tolerance_and_says_so():
    """The ladder stops where the estimate meets tol, the estimate bounds the true error
    (against the reference), and a fixed order too coarse for a sharp lobe says so."""
    for alpha, tol in ((0.3, 1e-4), (1e-3, 1e-5)):
        model = lobe("ggx", {"ks": 1.0, "alpha": alpha, "f0": 0.5})
        rho = directional_albedo(model, ANGLES, PHI, tol=tol)
        expected = reference_albedo(model, ANGLES, PHI, alpha)
        assert np.all(rho.error <= tol), (alpha, tol, rho.error)
        assert np.all(np.abs(rho.value - expected) <= tol), (alpha, tol, rho.value - expected)
    coarse = directional_albedo(model, ANGLES, PHI, order=1)
    assert np.max(coarse.error) > 1e-4
    assert np.all(np.abs(coarse.value - expected) <= coarse.error)


def test_sum_of_lobes_is_the_sum_of_their_albedos():
    model = make_model("ggx+lambert", {"ggx.alpha": 0.05, "lambert.kd": [0.1, 0.2, 0.3]}, n_channels=3)
    total = directional_albedo(model, ANGLES, PHI, order=TOP).value
    parts = sum(directional_albedo(part, ANGLES, PHI, order=TOP).value for part in model.lobes)
    np.testing.assert_allclose(total, parts, rtol=1e-14, atol=0)


@pytest.mark.parametrize("name", ["ggx", "beckmann"])
def test_microfacet_albedo_at_normal_incidence_tends_to_one_as_the_lobe_narrows(name):
    """With F = 1 (f0 = 1) and ks = 1 only masking loses energy: nothing at alpha -> 0."""
    alphas = np.array([1e-4, 1e-3, 1e-2, 0.1, 0.3, 1.0])
    rho = np.array([directional_albedo(lobe(name, {"ks": 1.0, "alpha": a, "f0": 1.0}), ANGLES, PHI,
                                       order=TOP).value[0, 0] for a in alphas])
    assert ANGLES[0] == 0.0
    assert 1.0 - rho[0] < 1e-7, rho
    # Beckmann's masking at normal incidence vanishes below rounding up to alpha = 0.1.
    assert np.all(np.diff(rho) <= 1e-15) and np.all(np.diff(rho[3:]) < 0), rho
    if name == "ggx":
        # alpha = 1: D = 1/pi, and at normal incidence theta_i = 2 theta_h and G2 = 2 cos_i /
        # (1 + cos_i): rho = integral_0^1 u / (1 + u) du = 1 - ln 2 (u = cos_i).
        np.testing.assert_allclose(rho[-1], 1.0 - np.log(2.0), rtol=0, atol=1e-10)


RECIPROCITY = ["ggx", "oren-nayar-full", "ward-aniso", "cook-torrance", "disney"]


@pytest.mark.parametrize("name", RECIPROCITY)
def test_directional_hemispherical_equals_hemispherical_directional(name):
    """For reciprocal lobes (one of each rule and kind: half-vector, product, anisotropic, cut
    rings, a multi-lobe model) rho_dh(w) = rho_hd(w); tests/test_models.py checks the
    reciprocity of f itself for every lobe."""
    model = lobe(name, dict(LOBES[name].generic_start), n_channels=3)
    assert model.reciprocal
    hd = directional_albedo(model, ANGLES, PHI, order=TOP, kind="hd").value
    dh = directional_albedo(model, ANGLES, PHI, order=TOP, kind="dh").value
    np.testing.assert_allclose(dh, hd, rtol=1e-10, atol=1e-12)


def test_kind_matters_for_a_non_reciprocal_lobe():
    """Classic Phong's 1 / cos_i: light reflected from grazing wi grows (dh), the light
    arriving at grazing wo does not (hd)."""
    model = lobe("phong-classic", {"ks": 1.0, "n": 20.0})
    hd = directional_albedo(model, ANGLES, PHI, order=TOP, kind="hd").value[:, 0]
    dh = directional_albedo(model, ANGLES, PHI, order=TOP, kind="dh").value[:, 0]
    assert dh[-1] > 2.0 * hd[-1]


def test_isotropic_lobes_are_mirror_symmetric():
    """The rules integrate isotropic lobes over half of each ring: f must not change when
    both directions are mirrored about a vertical plane (here y -> -y)."""
    rng = np.random.default_rng(7)
    cos_i, cos_o = rng.uniform(0.05, 1.0, (2, 64))
    phi_i, phi_o = rng.uniform(-np.pi, np.pi, (2, 64))
    wi = np.stack([np.sqrt(1 - cos_i**2) * np.cos(phi_i), np.sqrt(1 - cos_i**2) * np.sin(phi_i), cos_i], -1)
    wo = np.stack([np.sqrt(1 - cos_o**2) * np.cos(phi_o), np.sqrt(1 - cos_o**2) * np.sin(phi_o), cos_o], -1)
    mirror = np.array([1.0, -1.0, 1.0])
    for name, cls in LOBES.items():
        if cls.isotropic:
            model = lobe(name, dict(cls.generic_start), n_channels=3)
            np.testing.assert_allclose(np.asarray(model(wi * mirror, wo * mirror)), np.asarray(model(wi, wo)),
                                       rtol=1e-12, atol=0, err_msg=name)


# ---------------------------------------------------------------- energy


def _claimed_scale(cls):
    """The parameter an energy claim bounds by 1 ('ks <= 1 (...)', 'everywhere (kd <= 1)')."""
    match = re.search(r"(\w+) <= 1", cls.energy_conserving)
    assert match, f"cannot read the claim {cls.energy_conserving!r}"
    return match.group(1)


def energy_grid(cls):
    """Parameter sets at the top of the claimed region: the claimed scale at 1; every other
    scalar parameter at its bounds (an unbounded top at 1) and, for widths, at their geometric
    middle; per-channel ones at their bounds and middle across the three channels."""
    claimed = _claimed_scale(cls)
    axes = {}
    for name, (lo, hi) in cls.bounds.items():
        lo, hi = 0.0 if lo is None else lo, 1.0 if hi is None else hi
        middle = np.sqrt(lo * hi) if is_scale_parameter(cls.bounds[name]) else 0.5 * (lo + hi)
        if name == claimed:
            axes[name] = [1.0]
        elif name in cls.per_channel:
            axes[name] = [[lo, middle, hi]]
        else:
            axes[name] = [lo, middle, hi] if is_scale_parameter(cls.bounds[name]) else [lo, hi]
    return [dict(zip(axes, values)) for values in itertools.product(*axes.values())]


@pytest.mark.parametrize("name", sorted(n for n, c in LOBES.items() if c.energy_conserving))
def test_energy_conserving_lobes_stay_at_most_one(name):
    cls = LOBES[name]
    worst = 0.0
    for params in energy_grid(cls):
        rho = directional_albedo(lobe(name, params, n_channels=3), ANGLES, PHI, order=TOP)
        worst = max(worst, float(np.max(rho.value - rho.error)))
    assert worst <= 1.0 + 1e-9, f"{name}: albedo {worst} over the claimed region ({cls.energy_conserving})"


# ---------------------------------------------------------------- the other entry points


def test_max_directional_albedo_is_the_grid_maximum_and_traceable():
    model = make_model("ggx+lambert", {"ggx.alpha": 0.1, "ggx.f0": 0.04, "lambert.kd": [0.1, 0.3, 0.5]},
                       n_channels=3)
    value, theta = (np.asarray(x) for x in max_directional_albedo(model, n_angles=16))
    grid = np.linspace(0.0, np.deg2rad(89.0), 16)
    curve = directional_albedo(model, grid, order=TOP).value
    np.testing.assert_allclose(value, curve.max(axis=0), rtol=0, atol=1e-4)
    np.testing.assert_allclose(theta, grid[np.argmax(curve, axis=0)])
    # Traced with an abstract model, as inside a fit's jit (tracing only: no compile).
    shapes = jax.eval_shape(lambda m: max_directional_albedo(m, n_angles=16), model)
    assert [s.shape for s in shapes] == [(3,), (3,)]


def test_albedo_at_order_has_finite_gradients_proportional_in_the_scale():
    """The fit's energy penalty differentiates it; albedo is linear in ks."""
    model = lobe("ggx", {"ks": 0.7, "alpha": 1e-3, "f0": 0.5})
    theta, phi = jnp.asarray(ANGLES), jnp.full(ANGLES.shape, PHI)
    value = albedo_at_order(model.lobes[0], theta, phi, 0)
    grads = jax.grad(lambda m: jnp.sum(albedo_at_order(m, theta, phi, 0)))(model.lobes[0])
    assert all(np.all(np.isfinite(np.asarray(g))) for g in jax.tree.leaves(grads))
    np.testing.assert_allclose(np.asarray(grads.ks), np.asarray(jnp.sum(value)) / 0.7, rtol=1e-12)


@pytest.mark.parametrize("alpha", [0.2, 0.02])
def test_albedo_at_order_derivative_in_the_width_is_the_integrals(alpha):
    """The nodes follow the peak's width but are not differentiated: the derivative in alpha
    at the penalty's order is the converged integral's, from central differences."""
    import equinox as eqx

    theta, phi = jnp.asarray(ANGLES), jnp.full(ANGLES.shape, PHI)
    base = lobe("ggx", {"ks": 0.7, "alpha": alpha, "f0": 0.5})
    at_order = lambda a: albedo_at_order(eqx.tree_at(lambda m: m.alpha, base.lobes[0], a), theta, phi, 1)[:, 0]  # noqa: E731
    derivative = np.asarray(jax.jacfwd(at_order)(jnp.asarray(alpha)))
    converged = lambda a: directional_albedo(  # noqa: E731
        lobe("ggx", {"ks": 0.7, "alpha": a, "f0": 0.5}), ANGLES, PHI, tol=1e-8).value[:, 0]
    h = 1e-2 * alpha
    reference = (converged(alpha + h) - converged(alpha - h)) / (2.0 * h)
    np.testing.assert_allclose(derivative, reference, rtol=0, atol=5e-3 * np.abs(reference).max())


def test_albedo_curve_and_bihemispherical_albedo_agree():
    model = material_model(MATERIALS["plastic"])
    curve = albedo_curve(model, 9)
    np.testing.assert_allclose(np.degrees(curve.theta), np.arange(9) * 10.0 + 5.0)
    hh = bihemispherical_albedo(model)
    np.testing.assert_allclose(curve.bihemispherical, hh.value, rtol=0, atol=1e-7)
    assert np.all(hh.error < 1e-4)
    # The midpoint rule over the curve's bands is a coarse check of the same integral.
    edges = np.deg2rad(np.arange(10) * 10.0)
    np.testing.assert_allclose(np.diff(np.sin(edges) ** 2) @ curve.value, hh.value, rtol=1e-2)


def test_bihemispherical_albedo_of_an_anisotropic_lobe_is_rotation_invariant():
    """Averaged over azimuths, swapping the widths (a quarter turn of the lobe) changes
    nothing: n_phi = 4 midpoint azimuths map onto themselves under a quarter turn, and so do
    the rules' nodes, whatever their accuracy."""
    one = lobe("ggx-aniso", {"ks": 1.0, "alpha_x": 0.05, "alpha_y": 0.3, "f0": 0.5, "rotation": 0.0})
    turned = lobe("ggx-aniso", {"ks": 1.0, "alpha_x": 0.3, "alpha_y": 0.05, "f0": 0.5, "rotation": 0.0})
    a, b = (bihemispherical_albedo(m, n_theta=4, n_phi=4, order=TOP) for m in (one, turned))
    np.testing.assert_allclose(a.value, b.value, rtol=0, atol=1e-12)
    assert 0.3 < a.value[0] < 1.0


def test_bad_arguments_are_refused():
    model = make_model("lambert", n_channels=1)
    for kwargs, fragment in [({"theta": [0.1, 2.0]}, "[0, pi/2]"), ({"theta": [np.nan]}, "finite"),
                             ({"theta": 0.1, "kind": "xy"}, "kind"), ({"theta": 0.1, "tol": 0.0}, "tol"),
                             ({"theta": 0.1, "order": 99}, "order"), ({"theta": [0.1, 0.2], "phi": [0.0] * 3}, "phi")]:
        with pytest.raises(DataError, match=re.escape(fragment)):
            directional_albedo(model, **kwargs)


# ---------------------------------------------------------------- tabulated data


def test_tabulated_albedo_of_a_full_grid_matches_the_model():
    """A model tabulated on the MERL-sized half/difference grid: each band's tabulated albedo
    is the model's mean over the band's solid angle to the grid's resolution (measured: 1e-3
    in 9 bands for this plastic)."""
    model = material_model(MATERIALS["plastic"])
    samples = synthesize(model, (90, 90, 180))
    data = tabulated_albedo(samples, 9)
    x, w = np.polynomial.legendre.leggauss(4)
    lo, hi = data.edges[:-1, None], data.edges[1:, None]
    theta = lo + 0.5 * (hi - lo) * (x + 1.0)
    weight = w * np.sin(theta)
    rho = directional_albedo(model, theta.ravel(), order=TOP).value.reshape(9, 4, 3)
    band_mean = np.einsum("bk,bkc->bc", weight, rho) / weight.sum(axis=1, keepdims=True)
    np.testing.assert_allclose(data.value, band_mean, rtol=0, atol=2e-3)
    np.testing.assert_allclose(data.coverage, 1.0)
    fine = tabulated_albedo(samples, 90)
    np.testing.assert_allclose(fine.bihemispherical, bihemispherical_albedo(model).value, rtol=0, atol=5e-4)


def test_tabulated_albedo_counts_missing_samples_as_their_band_mean():
    model = make_model("lambert", {"lambert.kd": [0.5, 0.5, 0.5]}, n_channels=3)
    samples = synthesize(model, (45, 45, 90))
    full = tabulated_albedo(samples, 9)
    measured = np.random.default_rng(1).random(samples.n) > 0.3
    missing = tabulated_albedo(dataclasses.replace(samples, valid=measured), 9)
    np.testing.assert_allclose(missing.value, full.value, rtol=0, atol=5e-3)
    assert np.all((missing.coverage > 0.6) & (missing.coverage < 0.8))


# ---------------------------------------------------------------- the command


@pytest.fixture
def result_json(tmp_path):
    entry = MATERIALS["plastic"]
    path = tmp_path / "plastic.json"
    path.write_text(json.dumps({"model": entry["model"], "params": entry["params"], "channels": ["R", "G", "B"]}))
    return path


def test_cli_albedo_of_data_writes_json_and_a_figure(tmp_path, capsys):
    """As a user runs it: a subprocess on a data file (tabulated albedo, no quadrature)."""
    figure = tmp_path / "albedo.png"
    proc = run("albedo", os.path.join(DATA, "plastic.h5"), "--angles", "9", "--plot", str(figure), "--json")
    assert proc.returncode == 0, proc.stderr
    report = json.loads(proc.stdout)
    np.testing.assert_allclose(report["theta_deg"], 5.0 + 10.0 * np.arange(9))
    expected = tabulated_albedo(read_samples(os.path.join(DATA, "plastic.h5")), 9)
    np.testing.assert_allclose(report["data"]["albedo"], expected.value, rtol=1e-12)
    np.testing.assert_allclose(report["data"]["bihemispherical"], expected.bihemispherical, rtol=1e-12)
    assert "fit" not in report and figure.read_bytes().startswith(b"\x89PNG")
    # The refusal in-process (a second subprocess would cost seconds of imports).
    assert main(["albedo", os.path.join(DATA, "plastic.h5"), "--plot", str(figure)]) == 2
    assert "--force" in capsys.readouterr().err


def test_cli_albedo_shows_data_and_fit_side_by_side(result_json, capsys):
    assert main(["albedo", os.path.join(DATA, "plastic.h5"), "--fit", str(result_json), "--angles", "9",
                 "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    data, fit = np.array(report["data"]["albedo"]), np.array(report["fit"]["albedo"])
    assert data.shape == fit.shape == (9, 3) and report["fit"]["model"] == "ggx+lambert"
    # plastic.h5 is the fit's model tabulated on a coarse 32 x 16 x 16 grid.
    np.testing.assert_allclose(data, fit, rtol=0.15)
    np.testing.assert_allclose(report["data"]["bihemispherical"], report["fit"]["bihemispherical"], rtol=0.05)
    assert np.all(np.array(report["fit"]["error"]) <= 1e-4)


def test_cli_albedo_of_a_fit_prints_curve_and_bihemispherical(result_json, capsys):
    assert main(["albedo", str(result_json), "--angles", "9"]) == 0
    out = capsys.readouterr().out
    rows = [line.split() for line in out.splitlines() if re.match(r"^\d+\.\d\d\s", line)]
    assert [float(r[0]) for r in rows] == [5.0 + 10.0 * k for k in range(9)]
    expected = albedo_curve(material_model(MATERIALS["plastic"]), 9)
    np.testing.assert_allclose(np.array([[float(v) for v in r[1:]] for r in rows]), expected.value, atol=1e-5)
    assert "bi-hemispherical albedo, fit" in out and "largest directional albedo, fit" in out


@pytest.mark.parametrize("args, fragments", [
    (["albedo", "missing.json"], ["missing.json"]),
    (["albedo", "data_synthetic/manifest.json"], ["manifest.json", "not a fit result"]),
    (["albedo", "data_synthetic/plastic.h5", "--angles", "100000"], ["--angles", "1800"]),
    (["albedo", "data_synthetic/plastic.h5", "--tol", "-1"], ["--tol"]),
    (["albedo", "data_synthetic/plastic.h5", "--plot", "x.gif"], ["x.gif", ".png"]),
    (["albedo", "{result}", "--fit", "{result}"], ["--fit goes with a data FILE"]),
])
def test_cli_albedo_bad_input_is_one_line_and_exit_2(args, fragments, result_json, capsys, monkeypatch):
    monkeypatch.chdir(ROOT)
    code = main([a.format(result=result_json) for a in args])
    err = capsys.readouterr().err
    assert code == 2 and len(err.strip().splitlines()) == 1 and err.startswith("fitbrdf: error: "), err
    for fragment in fragments:
        assert fragment in err
