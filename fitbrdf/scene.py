"""How a scene sees a material: a scene file turned into per-sample weights over (wi, wo).

A scene is a set of shading points, each seen from one direction wo and lit from directions
wi with some irradiance.  Two kinds (docs/select.md has the file format):

- "sphere" (the default): the unit sphere of `fitbrdf render`, seen by an orthographic camera,
  lit by directional lights and/or an environment.  Every visible pixel is a shading point
  whose local frame is its normal's (render.py's conventions); `camera.direction` turns the
  lights and the environment so that the camera may look from anywhere.
- "local": directions given in the material's frame: views (a list, or a band of polar angles
  sampled uniformly in solid angle), lit by lights given in the same frame and/or an
  environment over a horizontal surface facing the environment's up (+y), local (x, y, z) =
  world (x, -z, y).

The scene's pairs carry the light's irradiance (directional lights) or radiance times solid
angle (environment samples, uniform over the hemisphere): the integrand of a pixel is
f cos(theta_i) E, and every metric already compares f cos(theta_i), so E is what a pair adds.

Pairs become weights on the data by a kernel: a Gaussian in the chord distance between pairs,
K = exp(-(|wi - wi'|^2 + |wo - wo'|^2) / (2 sigma^2)) (a product of von Mises-Fisher kernels
of concentration 1/sigma^2 on wi and on wo), cut at 3 sigma.  Each scene pair hands its
weight to the data samples near it in proportion to their measure times the kernel, so the
weighted data measure integrates what the scene integrates whatever the data's sampling; the
factors are normalised to mean 1 over the data measure and mixed with a uniform floor
(weight = (1 - floor) w + floor), so no sample is left with nothing unless floor = 0.

Symmetry: data on a half/difference grid (every half vector at phi_h = 0, as MERL and
fitbrdf.synthetic) stand for every rotation about the normal, so both sides are compared in
an invariant form: the pair turned about the normal so that its more grazing direction has
phi = 0, mirrored so that the other has y >= 0 (swapping wi and wo by reciprocity).  Other
data are compared as they are, each scene pair also counted with wi and wo swapped.
"""
from __future__ import annotations

import dataclasses
import json
import os
import tomllib

import numpy as np
import scipy.spatial

from .errors import FitbrdfError, InputFileError
from .io.paths import check_input_file
from .io.samples import Samples
from .geometry import orthonormal_basis, to_local
from .render import (ConstantSky, DirectionalLight, GradientSky, Render, _evaluate, _hammersley, as_brdf,
                     load_environment, nearest_sample_brdf, render_sphere, sphere_normals)

KINDS = ("sphere", "local")
SKIES = ("constant", "gradient")
DEFAULT_KERNEL_DEG = 10.0
DEFAULT_FLOOR = 0.01
DEFAULT_RESOLUTION = 48
DEFAULT_ENV_SAMPLES = 64
# Irradiance pi: a white Lambertian surface facing the light shows radiance 1, as in
# `fitbrdf render`, so that renders use the display range the same way.
DEFAULT_IRRADIANCE = float(np.pi)
KERNEL_CUTOFF = 3.0
# Scene pairs closer than this fraction of sigma are merged before the kernel sum: an
# environment gives hundreds of thousands of pairs, and the merge moves none by more than
# a sixth of the kernel's width.
MERGE_CELL = 1.0 / 3.0
_CHUNK = 1 << 14
_KEYS = {"kind", "camera", "lights", "environment", "views", "view_distribution", "resolution", "kernel_deg",
         "floor", "exposure", "description"}
# local (x, y, z) = world (x, -z, y): the surface faces the environment's up (+y).
_LOCAL_TO_WORLD = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])


@dataclasses.dataclass(frozen=True)
class Light:
    """A directional light: unit `direction` towards it (world for spheres, local for local
    scenes) and `irradiance` (3 channels) on a surface facing it."""

    direction: np.ndarray
    irradiance: np.ndarray


@dataclasses.dataclass(frozen=True, eq=False)
class Scene:
    """A parsed scene file (`load_scene`); `pairs()` gives its (wi, wo, weight) and `render`
    shades it with any BRDF."""

    kind: str
    lights: tuple[Light, ...]
    environment: object  # None, or a callable: world directions (..., 3) -> radiance (..., 3)
    environment_name: str | None
    camera: np.ndarray  # rotation taking world directions into the camera's world (view +z)
    views: np.ndarray  # (V, 3) local view directions (local scenes)
    view_weights: np.ndarray  # (V,)
    resolution: int = DEFAULT_RESOLUTION
    env_samples: int = DEFAULT_ENV_SAMPLES
    kernel_deg: float = DEFAULT_KERNEL_DEG
    floor: float = DEFAULT_FLOOR
    exposure: float = 0.0
    source: str = ""

    def _points(self):
        """Shading points: (wo (P, 3) local, frames (tangent, bitangent, normal) in the world
        of the lights, point weights (P,))."""
        if self.kind == "sphere":
            normals, mask = sphere_normals(self.resolution)
            n = normals[mask]
            t, b = (np.asarray(v) for v in orthonormal_basis(n))
            wo = np.asarray(to_local(np.array([0.0, 0.0, 1.0]), t, b, n))
            return wo, (t, b, n), np.ones(len(n))
        frame = tuple(np.broadcast_to(_LOCAL_TO_WORLD[:, k], self.views.shape) for k in range(3))
        return self.views, frame, self.view_weights

    def _light_world(self, light: Light) -> np.ndarray:
        return self.camera @ light.direction if self.kind == "sphere" else _LOCAL_TO_WORLD @ light.direction

    def _environment_world(self):
        if self.environment is None:
            return None
        # Lights turn with the camera; the environment is looked up where the turned
        # direction came from.
        return lambda d: self.environment(d @ self.camera)

    def _incident(self):
        """(point index (P,), wi (P, 3), wo (P, 3), incident (P, 3)) over every light and
        environment sample of every shading point, incident = irradiance or radiance x solid
        angle; directions below the horizon included."""
        wo, (t, b, n), _ = self._points()
        points = np.arange(len(wo))
        index, wis, wos, incident = [], [], [], []
        for light in self.lights:
            l_world = self._light_world(light)
            index.append(points)
            wis.append(np.stack([t @ l_world, b @ l_world, n @ l_world], axis=-1))
            wos.append(wo)
            incident.append(np.broadcast_to(light.irradiance, wo.shape))
        environment = self._environment_world()
        if environment is not None:
            # Uniform in solid angle over each point's hemisphere (z = u, phi = 2 pi v): a
            # sample stands for 2 pi / count sr of incident radiance.
            u = _hammersley(self.env_samples)
            z = u[:, 0]
            r = np.sqrt(np.maximum(0.0, 1.0 - z * z))
            phi = 2 * np.pi * u[:, 1]
            local = np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=-1)
            world = (local[None, :, 0:1] * t[:, None] + local[None, :, 1:2] * b[:, None]
                     + local[None, :, 2:3] * n[:, None])
            index.append(np.repeat(points, self.env_samples))
            wis.append(np.broadcast_to(local, world.shape).reshape(-1, 3))
            wos.append(np.repeat(wo, self.env_samples, axis=0))
            incident.append(environment(world).reshape(-1, 3) * (2 * np.pi / self.env_samples))
        return (np.concatenate(index), np.concatenate(wis), np.concatenate(wos),
                np.concatenate(incident).astype(float))

    def pairs(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(wi, wo, weight): every lit direction pair of the scene with both directions above
        the horizon; weight = the point's weight x the incident light's channel mean."""
        _, _, point_weight = self._points()
        index, wi, wo, incident = self._incident()
        weight = point_weight[index] * incident.mean(axis=1)
        keep = (wi[:, 2] > 0) & (wo[:, 2] > 0) & (weight > 0)
        if not keep.any():
            raise FitbrdfError(f"{self.source or 'scene'}: no light reaches a visible point "
                               "(every pair has a direction below the horizon or no light)")
        return wi[keep], wo[keep], weight[keep]

    def render(self, brdf) -> Render:
        """The scene shaded with `brdf` (a model, a MerlTable or a callable f(wi, wo)): the
        sphere as `fitbrdf render` draws it, or for a local scene one pixel per view, the sum
        over its lights and environment samples of f cos(theta_i) times the incident light."""
        if self.kind == "sphere":
            lights = [DirectionalLight(self._light_world(light), light.irradiance) for light in self.lights]
            return render_sphere(brdf, self.resolution, lights=lights, environment=self._environment_world(),
                                 n_samples=self.env_samples)
        index, wi, wo, incident = self._incident()
        lit = (wi[:, 2] > 0) & (wo[:, 2] > 0)
        f = _evaluate(as_brdf(brdf), wi[lit], wo[lit])
        contribution = f * wi[lit, 2:3] * incident[lit]
        radiance = np.stack([np.bincount(index[lit], contribution[:, c], minlength=len(self.views))
                             for c in range(contribution.shape[1])], axis=-1)
        return Render(radiance[:, None, :], np.ones((len(radiance), 1), dtype=bool))

    def describe(self) -> dict:
        return {"source": self.source, "kind": self.kind, "lights": len(self.lights),
                "environment": self.environment_name, "views": int(len(self.views)) if self.kind == "local" else None,
                "resolution": self.resolution if self.kind == "sphere" else None,
                "kernel_deg": self.kernel_deg, "floor": self.floor}


# --- reading -------------------------------------------------------------------------------

def load_scene(path) -> Scene:
    """A scene from a JSON or TOML file (by suffix: .toml is TOML, anything else JSON)."""
    name = os.fspath(path)
    check_input_file(name, "a scene file (JSON or TOML)")
    try:
        with open(name, "rb") as file:
            content = file.read()
        if name.lower().endswith(".toml"):
            raw = tomllib.loads(content.decode("utf-8"))
        else:
            raw = json.loads(content.decode("utf-8"))
    except UnicodeDecodeError:
        raise InputFileError(name, "not a scene file: not UTF-8 text") from None
    except json.JSONDecodeError as exc:
        raise InputFileError(name, f"not valid JSON ({exc.msg}, line {exc.lineno})") from None
    except tomllib.TOMLDecodeError as exc:
        raise InputFileError(name, f"not valid TOML ({exc})") from None
    return parse_scene(raw, name)


def parse_scene(raw, source: str = "scene") -> Scene:
    """A scene from its parsed file content (a dict); errors name `source` and the field."""
    def bad(field, problem):
        return InputFileError(source, f"'{field}': {problem}")

    if not isinstance(raw, dict):
        raise InputFileError(source, "a scene is an object (JSON) or a table (TOML) of fields")
    unknown = sorted(set(raw) - _KEYS)
    if unknown:
        raise bad(unknown[0], f"unknown field; a scene has {', '.join(sorted(_KEYS))}")
    kind = raw.get("kind", "sphere")
    if kind not in KINDS:
        raise bad("kind", f"must be one of {', '.join(KINDS)}, got {kind!r}")
    kernel = _number(raw.get("kernel_deg", DEFAULT_KERNEL_DEG), "kernel_deg", bad, 0.5, 90.0)
    floor = _number(raw.get("floor", DEFAULT_FLOOR), "floor", bad, 0.0, 1.0)
    exposure = _number(raw.get("exposure", 0.0), "exposure", bad, -64.0, 64.0)
    resolution = _integer(raw.get("resolution", DEFAULT_RESOLUTION), "resolution", bad, 1, 1024)
    camera = np.eye(3)
    if "camera" in raw:
        if kind != "sphere":
            raise bad("camera", "goes with kind 'sphere'; a local scene gives its views in the material's frame")
        entry = raw["camera"]
        if not isinstance(entry, dict) or set(entry) - {"direction"}:
            raise bad("camera", "must be an object with 'direction' (world, towards the camera)")
        camera = _rotation_onto_z(_direction(entry.get("direction"), "camera.direction", bad))
    lights = tuple(_light(entry, f"lights[{k}]", bad) for k, entry in enumerate(_list(raw.get("lights", []),
                                                                                       "lights", bad)))
    environment, env_name, env_samples = _environment(raw.get("environment"), source, bad)
    if not lights and environment is None:
        raise InputFileError(source, "the scene has no light: give 'lights' or 'environment'")
    views, view_weights = np.zeros((0, 3)), np.zeros(0)
    if kind == "local":
        views, view_weights = _views(raw, bad)
    elif "views" in raw or "view_distribution" in raw:
        raise bad("views" if "views" in raw else "view_distribution",
                  "goes with kind 'local'; a sphere's views are its pixels")
    return Scene(kind, lights, environment, env_name, camera, views, view_weights, resolution, env_samples,
                 kernel, floor, exposure, source)


def _number(value, field, bad, lo, hi):
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not lo <= value <= hi:
        raise bad(field, f"must be a number in [{lo:g}, {hi:g}], got {value!r}")
    return float(value)


def _integer(value, field, bad, lo, hi):
    if isinstance(value, bool) or not isinstance(value, int) or not lo <= value <= hi:
        raise bad(field, f"must be an integer in [{lo}, {hi}], got {value!r}")
    return value


def _list(value, field, bad):
    if not isinstance(value, list):
        raise bad(field, f"must be a list, got {type(value).__name__}")
    return value


def _direction(value, field, bad):
    """A unit vector from [x, y, z] or {"theta_deg": .., "phi_deg": ..}."""
    if isinstance(value, dict):
        if set(value) - {"theta_deg", "phi_deg"} or "theta_deg" not in value:
            raise bad(field, "a direction is [x, y, z] or {\"theta_deg\": T, \"phi_deg\": P}")
        theta = np.radians(_number(value["theta_deg"], f"{field}.theta_deg", bad, 0.0, 180.0))
        phi = np.radians(_number(value.get("phi_deg", 0.0), f"{field}.phi_deg", bad, -360.0, 360.0))
        return np.array([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)])
    if (not isinstance(value, list) or len(value) != 3
            or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value)):
        raise bad(field, f"must be [x, y, z] (three numbers), got {value!r}")
    v = np.asarray(value, dtype=float)
    norm = np.linalg.norm(v)
    if not np.isfinite(norm) or norm == 0:
        raise bad(field, f"must be a finite non-zero vector, got {value!r}")
    return v / norm


def _colour_value(value, field, bad):
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        value = [value] * 3
    if (not isinstance(value, list) or len(value) != 3
            or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value)
            or not all(np.isfinite(v) and v >= 0 for v in value)):
        raise bad(field, f"must be a non-negative number or three of them, got {value!r}")
    return np.asarray(value, dtype=float)


def _light(entry, field, bad):
    if isinstance(entry, list) or (isinstance(entry, dict) and "theta_deg" in entry):
        entry = {"direction": entry}
    if not isinstance(entry, dict) or "direction" not in entry or set(entry) - {"direction", "irradiance"}:
        raise bad(field, "a light is {\"direction\": [x, y, z], \"irradiance\": E} (irradiance optional, "
                  f"default pi) or its direction alone")
    return Light(_direction(entry["direction"], f"{field}.direction", bad),
                 _colour_value(entry.get("irradiance", DEFAULT_IRRADIANCE), f"{field}.irradiance", bad))


def _environment(entry, source, bad):
    if entry is None:
        return None, None, DEFAULT_ENV_SAMPLES
    if not isinstance(entry, dict) or set(entry) - {"sky", "file", "scale", "samples"} \
            or ("sky" in entry) == ("file" in entry):
        raise bad("environment", "must be {\"sky\": \"constant\" | \"gradient\"} or {\"file\": \"env.npy\"}, "
                  "with optional \"scale\" and \"samples\"")
    scale = _number(entry.get("scale", 1.0), "environment.scale", bad, 0.0, 1e12)
    samples = _integer(entry.get("samples", DEFAULT_ENV_SAMPLES), "environment.samples", bad, 1, 4096)
    if "sky" in entry:
        if entry["sky"] not in SKIES:
            raise bad("environment.sky", f"must be one of {', '.join(SKIES)}, got {entry['sky']!r}")
        sky = ConstantSky(scale) if entry["sky"] == "constant" else GradientSky(scale, 0.0)
        return sky, f"sky:{entry['sky']}", samples
    if not isinstance(entry["file"], str):
        raise bad("environment.file", f"must be a path, got {entry['file']!r}")
    # Relative to the scene file, so that a scene and its map travel together.
    path = entry["file"] if os.path.isabs(entry["file"]) else os.path.join(os.path.dirname(source), entry["file"])
    image = load_environment(path)
    if scale == 1.0:
        return image, path, samples
    return (lambda d, image=image, scale=scale: scale * image(d)), path, samples


def _views(raw, bad):
    if ("views" in raw) == ("view_distribution" in raw):
        raise bad("views", "a local scene gives 'views' (a list of directions) or 'view_distribution', one of them")
    if "views" in raw:
        entries = _list(raw["views"], "views", bad)
        if not entries:
            raise bad("views", "needs at least one view")
        views, weights = [], []
        for k, entry in enumerate(entries):
            field = f"views[{k}]"
            weight = 1.0
            if isinstance(entry, dict) and "direction" in entry:
                if set(entry) - {"direction", "weight"}:
                    raise bad(field, "a view is a direction, or {\"direction\": ..., \"weight\": w}")
                weight = _number(entry.get("weight", 1.0), f"{field}.weight", bad, 0.0, 1e12)
                entry = entry["direction"]
            views.append(_direction(entry, field, bad))
            weights.append(weight)
        views = np.array(views)
        if np.any(views[:, 2] <= 0):
            k = int(np.argmax(views[:, 2] <= 0))
            raise bad(f"views[{k}]", "must be above the surface (z > 0, theta_deg < 90)")
        return views, np.asarray(weights)
    entry = raw["view_distribution"]
    if not isinstance(entry, dict) or set(entry) - {"theta_deg", "samples"} or "theta_deg" not in entry:
        raise bad("view_distribution", "must be {\"theta_deg\": [min, max], \"samples\": N}")
    band = entry["theta_deg"]
    if not isinstance(band, list) or len(band) != 2:
        raise bad("view_distribution.theta_deg", f"must be [min, max] in degrees, got {band!r}")
    lo = _number(band[0], "view_distribution.theta_deg[0]", bad, 0.0, 90.0)
    hi = _number(band[1], "view_distribution.theta_deg[1]", bad, 0.0, 90.0)
    if not lo < hi or hi >= 90.0:
        raise bad("view_distribution.theta_deg", f"must satisfy 0 <= min < max < 90, got {band!r}")
    count = _integer(entry.get("samples", 64), "view_distribution.samples", bad, 1, 65536)
    # Uniform in solid angle over the band: cos(theta) uniform between the band's cosines.
    u = _hammersley(count)
    z = np.cos(np.radians(lo)) + u[:, 0] * (np.cos(np.radians(hi)) - np.cos(np.radians(lo)))
    r = np.sqrt(np.maximum(0.0, 1.0 - z * z))
    phi = 2 * np.pi * u[:, 1]
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=-1), np.ones(count)


def _rotation_onto_z(d):
    """The rotation taking unit d onto +z (Rodrigues; a half turn about x for d = -z)."""
    z = np.array([0.0, 0.0, 1.0])
    axis = np.cross(d, z)
    s, c = np.linalg.norm(axis), float(d @ z)
    if s < 1e-12:
        return np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    k = axis / s
    cross = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + s * cross + (1 - c) * cross @ cross


# --- weights -------------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class SceneWeights:
    """Per-sample factors on the data measure (N,) and how well the data cover the scene.

    covered: the share of the scene's pair weight with data samples within the kernel's
    cutoff (the rest has no data to land on and is lost); symmetry: 'isotropic' or 'none'
    (module notes); pairs: scene pairs before merging."""

    weights: np.ndarray
    covered: float
    symmetry: str
    pairs: int
    kernel_deg: float
    floor: float

    def describe(self) -> dict:
        w = self.weights
        return {"covered": self.covered, "symmetry": self.symmetry, "pairs": self.pairs,
                "kernel_deg": self.kernel_deg, "floor": self.floor,
                "weight_max_over_mean": float(w.max() / max(w.mean(), 1e-300))}


def data_symmetry(samples: Samples) -> str:
    """'isotropic' when every half vector lies at phi_h = 0 (a half/difference grid), else 'none'."""
    h = samples.wi + samples.wo
    return "isotropic" if np.all(np.abs(h[:, 1]) <= 1e-9 * np.maximum(np.linalg.norm(h, axis=1), 1e-300)) else "none"


def _isotropic_form(wi, wo):
    """(a, b) stacked (N, 6): the more grazing direction turned to phi = 0, the other mirrored
    to y >= 0.  Unchanged by rotations about the normal, by the mirror y -> -y and by the swap
    of wi and wo; continuous where both directions are equally grazing."""
    si, so = np.hypot(wi[:, 0], wi[:, 1]), np.hypot(wo[:, 0], wo[:, 1])
    swap = (so > si)[:, None]
    a, b = np.where(swap, wo, wi), np.where(swap, wi, wo)
    phi = np.arctan2(a[:, 1], a[:, 0])
    c, s = np.cos(phi), np.sin(phi)
    b_x, b_y = c * b[:, 0] + s * b[:, 1], -s * b[:, 0] + c * b[:, 1]
    return np.stack([np.hypot(a[:, 0], a[:, 1]), np.zeros(len(a)), a[:, 2], b_x, np.abs(b_y), b[:, 2]], axis=-1)


def _merge(points, weight, cell):
    """Points within one cell of a grid of side `cell` merged: their weight summed, placed at
    their weighted mean."""
    keys = np.floor(points / cell).astype(np.int64)
    _, inverse = np.unique(keys, axis=0, return_inverse=True)
    inverse = inverse.reshape(-1)
    total = np.bincount(inverse, weight)
    centre = np.stack([np.bincount(inverse, weight * points[:, k]) for k in range(points.shape[1])], axis=-1)
    return centre / total[:, None], total


def _kernel_entries(data_points, tree, cutoff, sigma):
    """(data index, scene index, kernel value) of every pair within the cutoff, chunked over
    the data so that memory stays bounded."""
    for start in range(0, len(data_points), _CHUNK):
        chunk = data_points[start:start + _CHUNK]
        entries = scipy.spatial.cKDTree(chunk).sparse_distance_matrix(tree, cutoff, output_type="ndarray")
        yield (entries["i"].astype(np.int64) + start, entries["j"].astype(np.int64),
               np.exp(-0.5 * (entries["v"] / sigma) ** 2))


def scene_weights(scene: Scene, samples: Samples, symmetry: str | None = None) -> SceneWeights:
    """Per-sample factors (N,) on the measure of `samples` that make the weighted data measure
    integrate what the scene integrates (module notes); invalid samples get the floor."""
    symmetry = symmetry or data_symmetry(samples)
    wi, wo, weight = scene.pairs()
    if symmetry == "isotropic":
        scene_points = _isotropic_form(wi, wo)
        data_points = _isotropic_form(samples.wi, samples.wo)
    else:
        scene_points = np.concatenate([np.concatenate([wi, wo], axis=1), np.concatenate([wo, wi], axis=1)])
        weight = np.concatenate([weight, weight]) / 2
        data_points = np.concatenate([samples.wi, samples.wo], axis=1)
    sigma = np.radians(scene.kernel_deg)
    centres, mass = _merge(scene_points, weight, MERGE_CELL * sigma)
    tree = scipy.spatial.cKDTree(centres)
    valid = samples.valid
    measure = np.where(valid, samples.weight, 0.0)
    cutoff = KERNEL_CUTOFF * sigma
    reach = np.zeros(len(centres))
    for i, j, k in _kernel_entries(data_points, tree, cutoff, sigma):
        reach += np.bincount(j, measure[i] * k, minlength=len(centres))
    covered = reach > 0
    share = np.where(covered, mass / np.where(covered, reach, 1.0), 0.0)
    density = np.zeros(samples.n)
    for i, j, k in _kernel_entries(data_points, tree, cutoff, sigma):
        density += np.bincount(i, k * share[j], minlength=samples.n)
    total_measure = measure.sum()
    scene_mass = float(np.sum(measure * density))
    if scene_mass <= 0:
        raise FitbrdfError(f"{scene.source or 'scene'}: no data sample lies within {KERNEL_CUTOFF:g} x "
                           f"{scene.kernel_deg:g} degrees of the scene's direction pairs")
    factor = density * total_measure / scene_mass
    factor = (1.0 - scene.floor) * factor + scene.floor
    factor[~valid] = scene.floor
    return SceneWeights(factor, float(mass[covered].sum() / mass.sum()), symmetry, len(wi), scene.kernel_deg,
                        scene.floor)


def nearest_sample_lookup(samples: Samples):
    """A numpy function f(wi, wo) -> (N, C) rendering the data: on a half/difference grid
    render.nearest_sample_brdf (isotropic), else the valid sample nearest in (wi, wo) or, by
    reciprocity, in (wo, wi).  Pairs with a direction below the horizon give 0."""
    if data_symmetry(samples) == "isotropic":
        return nearest_sample_brdf(samples)
    keep = samples.valid & np.all(samples.value >= 0, axis=1)
    if not np.any(keep):
        raise FitbrdfError(f"{samples.source or 'samples'}: no valid sample to render")
    values = samples.value[keep]
    tree = scipy.spatial.cKDTree(np.concatenate([samples.wi[keep], samples.wo[keep]], axis=1))

    def lookup(wi, wo):
        wi, wo = np.asarray(wi, dtype=float), np.asarray(wo, dtype=float)
        forward, i = tree.query(np.concatenate([wi, wo], axis=1))
        backward, j = tree.query(np.concatenate([wo, wi], axis=1))
        above = (wi[:, 2] > 0) & (wo[:, 2] > 0)
        return np.where(above[:, None], values[np.where(forward <= backward, i, j)], 0.0)

    return lookup
