"""fitbrdf: fit analytic BRDF models to measured or tabulated reflectance data.

The public API, flat: read samples, make a model, fit it, look at the result.
"""
from .xla_flags import add_cpu_flags

add_cpu_flags()  # before anything starts JAX's CPU backend (fitbrdf.xla_flags)

from .albedo import (
    albedo_curve,
    bihemispherical_albedo,
    directional_albedo,
    max_directional_albedo,
    tabulated_albedo,
)
from .errors import DataError, FitbrdfError, InputFileError, ParameterError, UnknownNameError
from .fit import METRICS, PRESETS, FitResult, fit, get_metric
from .geometry import (
    LocalGeometry,
    cartesian_to_spherical,
    dirs_from_half_diff,
    half_diff_angles,
    local_geometry,
    orthonormal_basis,
    spherical_to_cartesian,
)
from .io import (
    MerlTable,
    Samples,
    half_diff_grid,
    read_merl,
    read_result_hdf5,
    read_samples,
    write_result_hdf5,
    write_samples,
)
from .models import LOBES, LobeSum, lobe_class, make_model, parse_spec, register

__version__ = "0.1.0"
