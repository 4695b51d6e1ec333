"""Tests run in float64 (the design's default for checks); tests that need float32 ask for it."""
import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

# The cache folder (FITBRDF_CACHE_DIR) is set by the repository's conftest.py.
from fitbrdf.cache import enable_compilation_cache  # noqa: E402

enable_compilation_cache()
