"""For every test folder (tests/, notebooks/, benchmarks/checks/): one JAX compilation cache
for the test workers and the processes they start (the CLI, notebook kernels).  Most tests
fit the same few models on similar sample counts, and each process would compile them again.
Outside the home folder, so that tests neither read nor fill a user's cache."""
import os
import tempfile

os.environ.setdefault("FITBRDF_CACHE_DIR", os.path.join(tempfile.gettempdir(), f"fitbrdf-tests-{os.getuid()}"))
