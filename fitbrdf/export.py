"""Fitted parameters in renderers' terms: Mitsuba 3, pbrt-v4, glTF 2.0 and Blender.

Input: the dict a fit writes (`FitResult.to_dict()`: 'model' such as 'ggx+lambert',
'params' {'ggx.ks': [r, g, b], 'ggx.alpha': a, 'ggx.f0': f0, 'lambert.kd': [...]},
'channels'), or a FitResult.  One or three channels (one is used as grey).  Output: an
`Export` holding the target's material (a dict: Mitsuba's `load_dict` input, the glTF
document, Blender's Principled BSDF inputs), its text where the target reads text (Mitsuba
XML, pbrt-v4 scene text), the measured conversion error and notes on what did not carry over.

The fitted lobes (docs/models.md):
    ggx / beckmann:  ks D G2 F_Schlick(theta_d; f0) / (4 cos_i cos_o), height-correlated
                     Smith G2, ks per channel, alpha the width, f0 scalar
    lambert:         kd / pi
    disney:          Burley 2012 as BRDF Explorer's disney.brdf

Mappings (alpha is always the width: Mitsuba's and pbrt's (remaproughness false) alpha is
alpha itself; glTF's and Blender's roughness is sqrt(alpha), since alpha = roughness^2):

Mitsuba 3
    lambert           diffuse, reflectance = kd.  Exact.
    ggx, beckmann     roughconductor, distribution ggx/beckmann, specular_reflectance = ks,
                      (eta, k) of the conductor Fresnel fitted to Schlick(f0) (below).
                      Mitsuba's masking is the separable G1(wi) G1(wo), not height-correlated,
                      and its Beckmann G1 a rational approximation (< 0.35 %, not modelled).
    + lambert         roughplastic, int_ior = eta with ((eta - 1) / (eta + 1))^2 = f0,
                      ext_ior = 1, specular_reflectance = ks, nonlinear = false.  Its specular
                      is ks F_dielectric(eta) D G1 G1 / (4 cos cos); its diffuse is
                      R t(cos_i) t(cos_o) / (pi eta^2 (1 - F_int)), t the rough interface's
                      transmittance, F_int its internal diffuse reflectance, both computed
                      here as roughplastic.cpp and microfacet.h define them.  R = diffuse_reflectance is
                      chosen per channel by least squares against the fit (clipped to [0, 1]).
    disney            principled, parameters by name (subsurface -> flatness).  Not measured:
                      Mitsuba's principled (Burley 2015) differs in its specular Fresnel
                      (dielectric from eta), masking and sheen; no re-expression is kept here.
pbrt-v4 (remaproughness false, so roughness is alpha; only Trowbridge-Reitz, no Beckmann)
    lambert           diffuse, reflectance = kd.  Exact.
    ggx               conductor, per-channel (eta, k) fitted to ks Schlick(f0).  pbrt's
                      masking is height-correlated like the fit's: only the Fresnel differs.
    ggx + lambert     mix of diffuse (reflectance kd / (1 - a)) and a conductor fitted to
                      ks Schlick(f0) / a, amount a = min(max ks, 1 - max kd): pbrt picks one
                      of the two per intersection with probability a, so the BRDF seen on
                      average is (1 - a) diffuse + a conductor, the fit's sum of lobes.  The
                      diffuse is exact; the conductor's Fresnel reaches 1 at grazing, so it
                      cannot follow ks Schlick / a where that exceeds 1.
glTF 2.0 (metallic-roughness, Appendix B: height-correlated Smith GGX, Schlick Fresnel)
    lambert           metallic 0, KHR_materials_specular specularFactor 0: pure diffuse.  Exact.
    ggx               metallic 1, baseColor per channel by least squares; exact when ks = 1.
    ggx + lambert     metallic 0, KHR_materials_ior ior from f0, KHR_materials_specular
                      specularFactor s = min(1, max ks), specularColorFactor ks / s, baseColor
                      by least squares under glTF's (1 - s max F) diffuse weight.
    disney            baseColor, metallic, roughness; specularColorFactor
                      2 specular lerp(1, tint, specular_tint) (Disney's dielectric F0 is
                      0.08 specular, glTF's 0.04 specularColor).  Sheen, clearcoat,
                      subsurface and anisotropy are not emitted; the error includes them.
Blender >= 4.0 Principled BSDF (input socket names; colours RGBA)
    The glTF mapping's values (IOR from f0, Specular IOR Level 0.5 s, Specular Tint
    ks / s), distribution GGX; for disney the lobes by name (Specular IOR Level = specular at
    IOR 1.5, since Blender's F0 is 0.08 level there, Coat Weight = clearcoat, ...).  Not
    measured: Blender's dielectric Fresnel, layering (diffuse scaled by the specular albedo)
    and sheen are its own; the glTF mapping's error is given for reference.

Conductor Fresnel fits: per target curve T(cos theta_d), (eta, k) minimising
integral (F_conductor - T)^2 cos theta_d dcos theta_d (the theta_d marginal of the
(wi, wo) measure), by least squares from two starts (k = 0, and eta = 1 with k from
the normal-incidence reflectance, pbrt-v4's reflectance conversion).

Conversion error: the target's BRDF is re-expressed in fitbrdf terms and compared with the
fit on the bin centres of half_diff_grid(32, 32, 16), both directions above the horizon, with
each bin's measure w:
    relative_l2 = sqrt(sum w cos_i^2 (f_target - f_fit)^2 / sum w cos_i^2 f_fit^2)
    log_rms     = sqrt(sum w (ln(1 + f_target cos_i) - ln(1 + f_fit cos_i))^2 / sum w)
summed over the channels.  `exact` says whether the mapping is exact by construction.
"""
from __future__ import annotations

import dataclasses
import functools
import json
import os
from typing import Any
from xml.sax.saxutils import quoteattr

import numpy as np

from .errors import FitbrdfError
from .io import atomic_output, half_diff_grid
from .models import LOBES, make_model, parse_spec
from .models import distributions as dist
from .models.fresnel import conductor as conductor_fresnel
from .models.microfacet import GGX, BeckmannUncorrelated, GGXUncorrelated

ERROR_GRID = (32, 32, 16)
# Mitsuba's roughplastic tabulates its rough transmittance at this many cosines.
_MITSUBA_TRANSMITTANCE_RES = 64
_DISNEY_LUMINANCE = np.array([0.3, 0.6, 0.1])

SUPPORTED = {
    "mitsuba": ("lambert", "ggx", "beckmann", "ggx+lambert", "beckmann+lambert", "disney"),
    "pbrt": ("lambert", "ggx", "ggx+lambert"),
    "gltf": ("lambert", "ggx", "ggx+lambert", "disney"),
    "blender": ("lambert", "ggx", "ggx+lambert", "disney"),
}


@dataclasses.dataclass(frozen=True)
class Export:
    """One material in a target's terms.

    target:            'mitsuba', 'pbrt', 'gltf' or 'blender'.
    model:             the fitted model spec.
    material:          the target's material as a JSON-ready dict.
    text:              the target's file text (Mitsuba XML, pbrt-v4), or None.
    conversion_error:  {'relative_l2', 'log_rms', 'exact', 'against', 'grid'} where measured,
                       {'measured': False, 'reason': ...} where not.
    notes:             what did not carry over (clipped values, dropped lobes).
    """

    target: str
    model: str
    material: dict
    text: str | None
    conversion_error: dict
    notes: tuple[str, ...] = ()

    def to_dict(self) -> dict[str, Any]:
        out = {"target": self.target, "model": self.model, "material": self.material,
               "conversion_error": self.conversion_error, "notes": list(self.notes)}
        if self.text is not None:
            out["text"] = self.text
        return out

    def write(self, path) -> None:
        """Write atomically: .xml (Mitsuba) or .pbrt the text, .gltf the glTF document,
        .json everything (`to_dict`)."""
        name = os.fspath(path)
        suffix = os.path.splitext(name)[1].lower()
        accepted = {"mitsuba": (".xml", ".json"), "pbrt": (".pbrt", ".json"),
                    "gltf": (".gltf", ".json"), "blender": (".json",)}[self.target]
        if suffix not in accepted:
            raise FitbrdfError(f"{name}: a {self.target} export is written as {' or '.join(accepted)}")
        if suffix == ".json":
            content = json.dumps(self.to_dict(), indent=2) + "\n"
        elif suffix == ".gltf":
            content = json.dumps(self.material, indent=2) + "\n"
        else:
            content = self.text
        with atomic_output(name) as temporary:
            with open(temporary, "w") as out:
                out.write(content)


# ------------------------------------------------------------------ reading a fit


@dataclasses.dataclass(frozen=True)
class _Fit:
    spec: str
    kind: str
    model: Any
    params: dict


def _read_fit(fit, target) -> _Fit:
    d = fit.to_dict() if hasattr(fit, "to_dict") else fit
    if not isinstance(d, dict) or "model" not in d or "params" not in d:
        raise FitbrdfError("an export needs a fit result: a dict with 'model' and 'params' (FitResult.to_dict())")
    spec = str(d["model"])
    labelled = parse_spec(spec)
    names = {label: next(n for n, c in LOBES.items() if c is cls) for label, cls in labelled}
    # Lambert last, so that 'lambert+ggx' and 'ggx+lambert' are one kind.
    kind = "+".join(sorted(names.values(), key=lambda n: (n == "lambert", n)))
    if kind not in SUPPORTED[target]:
        raise FitbrdfError(f"cannot export model {spec!r} to {target}; supported: {', '.join(SUPPORTED[target])}")
    params = d["params"]
    widths = {len(v) for v in params.values() if isinstance(v, (list, tuple, np.ndarray))}
    n_channels = len(d["channels"]) if d.get("channels") else (widths.pop() if len(widths) == 1 else 3)
    if n_channels not in (1, 3):
        raise FitbrdfError(f"renderers take RGB: {spec!r} was fitted with {n_channels} channels")
    # Grey fits are exported as RGB with equal channels.
    rgb = {k: np.broadcast_to(v, (3,)) if np.ndim(v) else float(v)
           for k, v in make_model(spec, params, n_channels=n_channels).params().items()}
    by_lobe = {names[label]: {} for label in names}
    for key, value in rgb.items():
        label, parameter = key.split(".", 1)
        by_lobe[names[label]][parameter] = value
    model = make_model(spec, rgb, n_channels=3)
    return _Fit(model.spec, kind, model, by_lobe)


# ------------------------------------------------------------------ measuring


@functools.lru_cache(maxsize=1)
def _error_grid():
    wi, wo, weight, above = half_diff_grid(*ERROR_GRID)
    return wi[above], wo[above], weight[above]


def _fit_values(model):
    wi, wo, _ = _error_grid()
    return np.asarray(model(wi, wo))


def _measure(f_fit, f_target, exact, against) -> dict:
    wi, _, w = _error_grid()
    cos_i = wi[:, 2:3]
    num = np.sum(w[:, None] * (cos_i * (f_target - f_fit)) ** 2)
    den = np.sum(w[:, None] * (cos_i * f_fit) ** 2)
    log_diff = np.log1p(np.maximum(f_target, 0) * cos_i) - np.log1p(np.maximum(f_fit, 0) * cos_i)
    return {
        "relative_l2": float(np.sqrt(num / den)) if den > 0 else float(np.sqrt(num)),
        "log_rms": float(np.sqrt(np.sum(w[:, None] * log_diff**2) / (np.sum(w) * f_fit.shape[1]))),
        "exact": bool(exact),
        "against": against,
        "grid": list(ERROR_GRID),
    }


def _not_measured(reason) -> dict:
    return {"measured": False, "reason": reason}


def _microfacet_core(distribution, alpha, correlated):
    """D G / (4 cos_i cos_o) on the error grid, (N,): the lobe at ks = 1 with Schlick f0 = 1
    (F = 1).  correlated: height-correlated (fitbrdf, pbrt, glTF) or separable (Mitsuba)."""
    cls = {("ggx", True): GGX, ("ggx", False): GGXUncorrelated,
           ("beckmann", False): BeckmannUncorrelated}[(distribution, correlated)]
    wi, wo, _ = _error_grid()
    lobe = cls.from_params({"ks": 1.0, "alpha": alpha, "f0": 1.0}, 1)
    return np.asarray(lobe(wi, wo))[:, 0]


def _cos_d():
    wi, wo, _ = _error_grid()
    return 0.5 * np.linalg.norm(wi + wo, axis=1)


def _schlick(cos_d, f0):
    return f0 + (1.0 - f0) * np.clip(1.0 - cos_d, 0.0, 1.0) ** 5


def _least_squares_scale(residual_target, basis):
    """Per channel c >= 0 minimising sum w cos_i^2 (residual_target - c basis)^2."""
    wi, _, w = _error_grid()
    weight = w * wi[:, 2] ** 2
    b = basis if basis.ndim == 2 else basis[:, None]
    num = np.sum(weight[:, None] * residual_target * b, axis=0)
    den = np.sum(weight[:, None] * b * b, axis=0)
    return np.maximum(num / den, 0.0)


# ------------------------------------------------------------------ Fresnel fits


def _conductor(cos, eta, k):
    return np.asarray(conductor_fresnel(np.asarray(cos), np.asarray(eta, dtype=float), np.asarray(k, dtype=float)))


@functools.lru_cache(maxsize=1)
def _cos_nodes():
    x, w = np.polynomial.legendre.leggauss(48)
    cos = 0.5 * (x + 1.0)
    return cos, 0.5 * w * cos


def fit_conductor_fresnel(target) -> tuple[float, float, float]:
    """(eta, k, rms) of the conductor Fresnel closest to target(cos theta_d), cos in [0, 1],
    under the measure cos theta_d dcos theta_d; rms is the root mean square difference."""
    # Imported here: scipy.optimize took 0.5-0.9 s of every command's start (the parser
    # imports this module), `fitbrdf fit` included.
    import scipy.optimize

    cos, w = _cos_nodes()
    t = np.asarray(target(cos), dtype=float)
    scale = np.sqrt(w / w.sum())

    def residual(x):
        return scale * (_conductor(cos, np.exp(x[0]), np.exp(x[1])) - t)

    r0 = float(np.clip(t[-1], 1e-4, 0.9999))
    starts = [(np.log((1 + np.sqrt(r0)) / (1 - np.sqrt(r0))), np.log(1e-3)),
              (np.log(1.0), np.log(2 * np.sqrt(r0) / np.sqrt(1 - r0)))]
    # Bounds keep eta and k within what tables of real materials hold (and exp finite).
    bound = np.log(1e3)
    best = min((scipy.optimize.least_squares(residual, np.clip(s, -bound, bound), bounds=(-bound, bound))
                for s in starts), key=lambda sol: sol.cost)
    return float(np.exp(best.x[0])), float(np.exp(best.x[1])), float(np.sqrt(2 * best.cost))


def _fresnel_dielectric(cos_i, eta):
    """Unpolarised Fresnel reflectance for relative index eta (transmitted over incident),
    with total internal reflection (F = 1) where eta < 1 allows it."""
    cos_i = np.clip(cos_i, 0.0, 1.0)
    sin2_t = (1.0 - cos_i * cos_i) / (eta * eta)
    cos_t = np.sqrt(np.maximum(0.0, 1.0 - sin2_t))
    with np.errstate(invalid="ignore", divide="ignore"):
        rs = (cos_i - eta * cos_t) / (cos_i + eta * cos_t)
        rp = (eta * cos_i - cos_t) / (eta * cos_i + cos_t)
    return np.where(sin2_t >= 1.0, 1.0, np.nan_to_num(0.5 * (rs * rs + rp * rp), nan=1.0))


def eta_from_f0(f0: float) -> float:
    """Relative index eta >= 1 with ((eta - 1) / (eta + 1))^2 = f0."""
    root = np.sqrt(np.clip(f0, 0.0, 0.9999))
    return float((1.0 + root) / (1.0 - root))


# ------------------------------------------------------------------ Mitsuba 3


def _rough_interface(distribution, alpha, eta, mu):
    """(reflectance, transmittance) of a rough dielectric interface of relative index eta lit
    from incident cosines mu, with separable Smith masking, as Mitsuba's microfacet.h
    eval_reflectance / eval_transmittance define them: the mean over visible normals m
    (density D(m) G1(wi) (wi . m) / cos_i) of G1(w) F for the mirrored w, and of G1(w) (1 - F)
    for the refracted w.  Quadrature over m with theta_m = (pi/2) u^2, which resolves narrow
    distributions, instead of Mitsuba's 32 x 32 rule over its sampling space."""
    x, wx = np.polynomial.legendre.leggauss(96)
    u, wu = 0.5 * (x + 1.0), 0.5 * wx
    theta = 0.5 * np.pi * u * u
    phi = (np.arange(64) + 0.5) / 64 * np.pi
    th, ph = np.meshgrid(theta, phi, indexing="ij")
    m = np.stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)], axis=-1).reshape(-1, 3)
    # Half the azimuths, counted twice: both directions lie in the x-z plane.
    d_omega = (np.sin(th) * (np.pi * u * wu)[:, None] * (2.0 * np.pi / 64)).reshape(-1)
    m_z, sin2_m = m[:, 2], m[:, 0] ** 2 + m[:, 1] ** 2
    if distribution == "ggx":
        d = np.asarray(dist.ggx_d(m_z * m_z, sin2_m, alpha))
        g1 = lambda cos: np.asarray(dist.ggx_g1(cos, alpha))  # noqa: E731
    else:
        d = np.asarray(dist.beckmann_d(m_z * m_z, sin2_m, alpha))
        g1 = lambda cos: np.asarray(dist.beckmann_g1(cos, np.sqrt(np.maximum(0.0, 1.0 - cos * cos)), alpha))  # noqa: E731
    wi = np.stack([np.sqrt(1.0 - mu * mu), np.zeros_like(mu), mu], axis=-1)
    c = wi @ m.T
    visible = d * g1(mu)[:, None] * np.maximum(c, 0.0) / mu[:, None] * d_omega
    fresnel = _fresnel_dielectric(c, eta)
    reflected_z = 2.0 * c * m_z - mu[:, None]
    reflectance = np.sum(visible * fresnel * np.where(reflected_z > 0, g1(np.clip(reflected_z, 0, 1)), 0.0), axis=1)
    sin2_t = (1.0 - c * c) / (eta * eta)
    cos_t = np.sqrt(np.maximum(0.0, 1.0 - sin2_t))
    refracted_z = (c / eta - cos_t) * m_z - mu[:, None] / eta
    passes = (sin2_t < 1.0) & (refracted_z < 0)
    transmittance = np.sum(visible * (1.0 - fresnel) * np.where(passes, g1(np.clip(-refracted_z, 0, 1)), 0.0), axis=1)
    return reflectance, transmittance


def _roughplastic_tables(distribution, alpha, eta):
    """roughplastic.cpp's precomputation: the external transmittance at the 64 nodes j / 63
    it interpolates linearly between (evaluated at max(1e-6, j / 63)), and the internal
    reflectance 2 mean(reflectance(mu, 1 / eta) mu) over those nodes."""
    nodes = np.arange(_MITSUBA_TRANSMITTANCE_RES) / (_MITSUBA_TRANSMITTANCE_RES - 1)
    mu = np.maximum(1e-6, nodes)
    transmittance = _rough_interface(distribution, alpha, eta, mu)[1]
    internal = 2.0 * float(np.mean(_rough_interface(distribution, alpha, 1.0 / eta, mu)[0] * mu))
    return nodes, transmittance, internal


def _rgb_xml(name, value):
    return f'<rgb name="{name}" value="{", ".join(f"{v:.6g}" for v in value)}"/>'


def _mitsuba_xml(plugin, entries, comment):
    # "--" may not appear inside an XML comment.
    lines = [f"<!-- fitbrdf export: {comment.replace('--', '- -')} -->", f'<bsdf type="{plugin}" version="3.0.0">']
    for key, value in entries.items():
        if isinstance(value, str):
            lines.append(f"    <string name={quoteattr(key)} value={quoteattr(value)}/>")
        elif isinstance(value, bool):
            lines.append(f'    <boolean name="{key}" value="{str(value).lower()}"/>')
        elif isinstance(value, dict):
            lines.append("    " + _rgb_xml(key, value["value"]))
        else:
            lines.append(f'    <float name="{key}" value="{value:.8g}"/>')
    lines.append("</bsdf>")
    return "\n".join(lines) + "\n"


def _rgb(value):
    return {"type": "rgb", "value": [float(v) for v in value]}


def _error_comment(error):
    if error.get("measured") is False:
        return f"conversion error not measured: {error['reason']}"
    return (f"conversion error relative_l2 = {error['relative_l2']:.4g}, log_rms = {error['log_rms']:.4g} "
            f"({'exact mapping' if error['exact'] else 'approximate mapping'}; against {error['against']})")


def to_mitsuba(fit) -> Export:
    """Mitsuba 3 BSDF: `material` is the dict for mitsuba.load_dict, `text` the XML."""
    m = _read_fit(fit, "mitsuba")
    f_fit = _fit_values(m.model) if m.kind != "disney" else None
    notes = []
    if m.kind == "lambert":
        kd = m.params["lambert"]["kd"]
        entries = {"reflectance": _rgb(kd)}
        plugin = "diffuse"
        error = _measure(f_fit, np.broadcast_to(kd / np.pi, f_fit.shape), True, "Mitsuba diffuse: reflectance / pi")
    elif m.kind in ("ggx", "beckmann"):
        p = m.params[m.kind]
        eta, k, _ = fit_conductor_fresnel(lambda c: _schlick(c, p["f0"]))
        core = _microfacet_core(m.kind, p["alpha"], correlated=False)
        f_target = core[:, None] * p["ks"] * _conductor(_cos_d(), eta, k)[:, None]
        plugin = "roughconductor"
        entries = {"distribution": m.kind, "alpha": float(p["alpha"]), "eta": float(eta), "k": float(k),
                   "specular_reflectance": _rgb(p["ks"])}
        error = _measure(f_fit, f_target, False, "specular_reflectance F_conductor(eta, k) D G1 G1 / (4 cos cos)")
    elif m.kind in ("ggx+lambert", "beckmann+lambert"):
        name = m.kind.split("+")[0]
        p, kd = m.params[name], m.params["lambert"]["kd"]
        if p["f0"] < 1e-4:
            notes.append(f"f0 = {p['f0']:.3g} raised to 1e-4: roughplastic needs int_ior != ext_ior")
        eta = eta_from_f0(max(p["f0"], 1e-4))
        cos_d = _cos_d()
        specular = (_microfacet_core(name, p["alpha"], correlated=False) * _fresnel_dielectric(cos_d, eta))[:, None] * p["ks"]
        mu, transmittance, internal = _roughplastic_tables(name, p["alpha"], eta)
        wi, wo, _ = _error_grid()
        basis = np.interp(wi[:, 2], mu, transmittance) * np.interp(wo[:, 2], mu, transmittance) / (np.pi * eta * eta)
        scale = _least_squares_scale(f_fit - specular, basis)
        reflectance = scale * (1.0 - internal)
        if np.any(reflectance > 1.0):
            notes.append(f"diffuse_reflectance {np.round(reflectance, 4).tolist()} clipped to 1")
        reflectance = np.clip(reflectance, 0.0, 1.0)
        f_target = specular + basis[:, None] * (reflectance / (1.0 - internal))
        plugin = "roughplastic"
        entries = {"distribution": name, "alpha": float(p["alpha"]), "int_ior": eta, "ext_ior": 1.0,
                   "specular_reflectance": _rgb(p["ks"]), "diffuse_reflectance": _rgb(reflectance),
                   "nonlinear": False}
        error = _measure(f_fit, f_target, False,
                         "roughplastic: ks F_dielectric D G1 G1 / (4 cos cos) + R t_i t_o / (pi eta^2 (1 - F_int))")
    else:
        p = m.params["disney"]
        plugin = "principled"
        entries = {"base_color": _rgb(p["base_color"])}
        entries.update({key: float(p[key]) for key in ("metallic", "roughness", "specular", "anisotropic",
                                                       "sheen", "sheen_tint", "clearcoat", "clearcoat_gloss")})
        entries["spec_tint"] = float(p["specular_tint"])
        entries["flatness"] = float(p["subsurface"])
        error = _not_measured("Mitsuba's principled (Burley 2015) is not re-expressed here; "
                              "its parameters carry over by name")
    material = {"type": plugin, **entries}
    return Export("mitsuba", m.spec, material, _mitsuba_xml(plugin, entries, _error_comment(error)), error, tuple(notes))


# ------------------------------------------------------------------ pbrt-v4


def _pbrt_values(kind, values):
    return f'"{kind}" [ ' + " ".join(f"{v:.6g}" for v in np.atleast_1d(values)) + " ]"


def _conductor_per_channel(scales, f0):
    """Per-channel (eta, k) fitted to scale_c Schlick(f0)."""
    fitted = [fit_conductor_fresnel(lambda c, s=s: s * _schlick(c, f0)) for s in scales]
    return np.array([f[0] for f in fitted]), np.array([f[1] for f in fitted])


def to_pbrt(fit) -> Export:
    """pbrt-v4 material text (a `Material` directive, with `MakeNamedMaterial`s for a mix)."""
    m = _read_fit(fit, "pbrt")
    f_fit = _fit_values(m.model)
    notes = []
    if m.kind == "lambert":
        kd = m.params["lambert"]["kd"]
        material = {"type": "diffuse", "reflectance": kd.tolist()}
        body = f'Material "diffuse" {_pbrt_values("rgb reflectance", kd)}\n'
        error = _measure(f_fit, np.broadcast_to(kd / np.pi, f_fit.shape), True, "pbrt diffuse: reflectance / pi")
    else:
        p = m.params["ggx"]
        with_diffuse = m.kind == "ggx+lambert"
        kd = m.params["lambert"]["kd"] if with_diffuse else np.zeros(3)
        # The largest amount that leaves kd / (1 - amount) <= 1: the diffuse stays exact, and
        # the conductor's targets ks Schlick / amount exceed 1 (which no conductor reaches)
        # over as few angles as possible.
        amount = float(np.clip(min(np.max(p["ks"]), 1.0 - np.max(kd)), 1e-3, 1.0)) if with_diffuse else 1.0
        eta, k = _conductor_per_channel(p["ks"] / amount, p["f0"])
        core = _microfacet_core("ggx", p["alpha"], correlated=True)
        conductor_f = core[:, None] * _conductor(_cos_d()[:, None], eta, k)
        conductor = {"type": "conductor", "eta": eta.tolist(), "k": k.tolist(), "roughness": float(p["alpha"]),
                     "remaproughness": False}
        conductor_params = (f'{_pbrt_values("rgb eta", eta)} {_pbrt_values("rgb k", k)} '
                            f'"float roughness" {p["alpha"]:.8g} "bool remaproughness" false')
        if with_diffuse:
            reflectance = np.clip(kd / (1.0 - amount), 0.0, 1.0)
            f_target = (1.0 - amount) * reflectance / np.pi + amount * conductor_f
            material = {"type": "mix", "amount": amount,
                        "materials": [{"type": "diffuse", "reflectance": reflectance.tolist()}, conductor]}
            body = (f'MakeNamedMaterial "fitbrdf_diffuse" "string type" "diffuse" '
                    f'{_pbrt_values("rgb reflectance", reflectance)}\n'
                    f'MakeNamedMaterial "fitbrdf_specular" "string type" "conductor" {conductor_params}\n'
                    f'MakeNamedMaterial "fitbrdf" "string type" "mix" '
                    f'"string materials" [ "fitbrdf_diffuse" "fitbrdf_specular" ] "float amount" {amount:.8g}\n'
                    f'NamedMaterial "fitbrdf"\n')
            against = "(1 - amount) reflectance / pi + amount F_conductor D G2 / (4 cos cos)"
        else:
            f_target = conductor_f
            material = conductor
            body = f'Material "conductor" {conductor_params}\n'
            against = "F_conductor(eta, k) D G2 / (4 cos cos), height-correlated"
        error = _measure(f_fit, f_target, False, against)
    text = (f"# fitbrdf export of {m.spec}\n# {_error_comment(error)}\n"
            + "".join(f"# note: {n}\n" for n in notes) + body)
    return Export("pbrt", m.spec, material, text, error, tuple(notes))


# ------------------------------------------------------------------ glTF 2.0


def gltf_brdf(base_color, metallic, alpha, specular_factor=1.0, specular_color=(1.0, 1.0, 1.0), ior=1.5):
    """The glTF 2.0 metallic-roughness BRDF (Appendix B) with KHR_materials_specular and
    KHR_materials_ior, on the error grid, (N, 3):

        fr_c = F0_c + (1 - F0_c) (1 - cos theta_d)^5, F0_c = min(((ior - 1)/(ior + 1))^2 specular_color_c, 1)
        dielectric = (1 - s max_c fr_c) base / pi + s fr DV
        metal = (base + (1 - base)(1 - cos theta_d)^5) DV
        f = (1 - metallic) dielectric + metallic metal, DV the height-correlated Smith GGX D V
    """
    base = np.asarray(base_color, dtype=float)
    dv = _microfacet_core("ggx", alpha, correlated=True)[:, None]
    m5 = (np.clip(1.0 - _cos_d(), 0.0, 1.0) ** 5)[:, None]
    f0 = np.minimum(((ior - 1.0) / (ior + 1.0)) ** 2 * np.asarray(specular_color, dtype=float), 1.0)
    fr = f0 + (1.0 - f0) * m5
    dielectric = (1.0 - specular_factor * fr.max(axis=1, keepdims=True)) * base / np.pi + specular_factor * fr * dv
    metal = (base + (1.0 - base) * m5) * dv
    return (1.0 - metallic) * dielectric + metallic * metal


def _disney_tint(base_color):
    lum = float(base_color @ _DISNEY_LUMINANCE)
    return base_color / lum if lum > 0 else np.ones(3)


@dataclasses.dataclass(frozen=True)
class _GltfValues:
    base_color: np.ndarray
    metallic: float
    roughness: float
    specular_factor: float
    specular_color: np.ndarray
    ior: float


def _gltf_values(m: _Fit, f_fit, notes) -> _GltfValues:
    if m.kind == "lambert":
        return _GltfValues(m.params["lambert"]["kd"], 0.0, 1.0, 0.0, np.ones(3), 1.5)
    if m.kind == "disney":
        p = m.params["disney"]
        tint = 1.0 + (_disney_tint(p["base_color"]) - 1.0) * p["specular_tint"]
        dropped = [f"{k} = {p[k]:.3g}" for k in ("sheen", "clearcoat", "subsurface", "anisotropic") if p[k] > 0]
        if dropped:
            notes.append("not represented in glTF (the measured error includes them): " + ", ".join(dropped))
        return _GltfValues(p["base_color"], float(p["metallic"]), float(p["roughness"]), 1.0,
                           2.0 * p["specular"] * tint, 1.5)
    p = m.params["ggx"]
    roughness = float(np.sqrt(p["alpha"]))
    dv = _microfacet_core("ggx", p["alpha"], correlated=True)[:, None]
    m5 = (np.clip(1.0 - _cos_d(), 0.0, 1.0) ** 5)[:, None]
    if m.kind == "ggx":
        base = _least_squares_scale(f_fit - dv * m5, (dv * (1.0 - m5))[:, 0])
        if np.any(base > 1.0):
            notes.append(f"baseColor {np.round(base, 4).tolist()} clipped to 1")
        return _GltfValues(np.clip(base, 0.0, 1.0), 1.0, roughness, 1.0, np.ones(3), 1.5)
    ks = p["ks"]
    s = float(np.clip(ks.max(), 0.0, 1.0))
    if ks.max() > 1.0:
        notes.append(f"specularFactor max(ks) = {ks.max():.4g} clipped to 1")
    colour = ks / s if s > 0 else np.ones(3)
    ior = eta_from_f0(p["f0"])
    specular_only = gltf_brdf(np.zeros(3), 0.0, p["alpha"], s, colour, ior)
    f0 = np.minimum(((ior - 1.0) / (ior + 1.0)) ** 2 * colour, 1.0)
    weight = 1.0 - s * (f0 + (1.0 - f0) * m5).max(axis=1)
    base = _least_squares_scale(f_fit - specular_only, weight / np.pi)
    if np.any(base > 1.0):
        notes.append(f"baseColor {np.round(base, 4).tolist()} clipped to 1")
    return _GltfValues(np.clip(base, 0.0, 1.0), 0.0, roughness, s, colour, ior)


def _gltf_error(m, v, f_fit):
    f_target = gltf_brdf(v.base_color, v.metallic, v.roughness**2, v.specular_factor, v.specular_color, v.ior)
    exact = m.kind == "lambert" or (m.kind == "ggx" and np.all(m.params["ggx"]["ks"] == 1.0))
    return _measure(f_fit, f_target, exact, "the glTF 2.0 BRDF (Appendix B, KHR_materials_specular, ior)")


def to_gltf(fit, name: str = "fitbrdf") -> Export:
    """A glTF 2.0 document holding one material (`material`); the conversion error is also in
    the material's extras.fitbrdf."""
    m = _read_fit(fit, "gltf")
    f_fit = _fit_values(m.model)
    notes = []
    v = _gltf_values(m, f_fit, notes)
    error = _gltf_error(m, v, f_fit)
    material = {
        "name": name,
        "pbrMetallicRoughness": {"baseColorFactor": [*map(float, v.base_color), 1.0],
                                 "metallicFactor": float(v.metallic), "roughnessFactor": float(v.roughness)},
        "extensions": {},
        "extras": {"fitbrdf": {"model": m.spec, "conversion_error": error, "notes": notes}},
    }
    if v.metallic < 1.0 and (v.specular_factor != 1.0 or np.any(v.specular_color != 1.0)):
        material["extensions"]["KHR_materials_specular"] = {"specularFactor": float(v.specular_factor),
                                                            "specularColorFactor": [float(c) for c in v.specular_color]}
    if v.metallic < 1.0 and abs(v.ior - 1.5) > 1e-6:
        material["extensions"]["KHR_materials_ior"] = {"ior": float(v.ior)}
    if not material["extensions"]:
        del material["extensions"]
    document = {"asset": {"version": "2.0", "generator": "fitbrdf"}, "materials": [material]}
    if "extensions" in material:
        document["extensionsUsed"] = sorted(material["extensions"])
    return Export("gltf", m.spec, document, None, error, tuple(notes))


# ------------------------------------------------------------------ Blender


def _rgba(value):
    return [*map(float, value), 1.0]


def to_blender(fit) -> Export:
    """Blender (4.0 and later) Principled BSDF input values, by socket name."""
    m = _read_fit(fit, "blender")
    notes = []
    reason = ("Blender's Principled BSDF (its dielectric Fresnel, layering and sheen) is not "
              "re-expressed here; 'gltf_equivalent' is the error of the glTF mapping these values follow")
    if m.kind == "disney":
        p = m.params["disney"]
        tint = _disney_tint(p["base_color"])
        inputs = {
            "Base Color": _rgba(p["base_color"]), "Metallic": float(p["metallic"]), "Roughness": float(p["roughness"]),
            "IOR": 1.5, "Specular IOR Level": float(p["specular"]),
            "Specular Tint": _rgba(1.0 + (tint - 1.0) * p["specular_tint"]),
            "Anisotropic": float(p["anisotropic"]), "Subsurface Weight": float(p["subsurface"]),
            "Sheen Weight": float(p["sheen"]), "Sheen Tint": _rgba(1.0 + (tint - 1.0) * p["sheen_tint"]),
            "Coat Weight": float(p["clearcoat"]),
            "Coat Roughness": float(np.sqrt(0.1 + (0.001 - 0.1) * p["clearcoat_gloss"])), "Coat IOR": 1.5,
        }
        error = _not_measured("Blender's Principled BSDF is not re-expressed here; "
                              "Disney's parameters carry over by name")
    else:
        f_fit = _fit_values(m.model)
        v = _gltf_values(m, f_fit, notes)
        inputs = {"Base Color": _rgba(v.base_color), "Metallic": float(v.metallic), "Roughness": float(v.roughness),
                  "IOR": float(v.ior), "Specular IOR Level": 0.5 * float(v.specular_factor),
                  "Specular Tint": _rgba(v.specular_color)}
        error = {**_not_measured(reason), "gltf_equivalent": _gltf_error(m, v, f_fit)}
    material = {"node": "ShaderNodeBsdfPrincipled", "blender": ">= 4.0", "distribution": "GGX", "inputs": inputs}
    return Export("blender", m.spec, material, None, error, tuple(notes))


TARGETS = {"mitsuba": to_mitsuba, "pbrt": to_pbrt, "gltf": to_gltf, "blender": to_blender}


def export(fit, target: str) -> Export:
    """Dispatch to to_mitsuba / to_pbrt / to_gltf / to_blender by name."""
    key = target.strip().lower()
    if key not in TARGETS:
        raise FitbrdfError(f"unknown export target {target!r}; valid targets: {', '.join(TARGETS)}")
    return TARGETS[key](fit)
