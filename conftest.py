"""For every test folder (tests/, notebooks/, benchmarks/checks/): one JAX compilation cache
for the test workers and the processes they start (the CLI, notebook kernels).  Most tests
fit the same few models on similar sample counts, and each process would compile them again.
Outside the home folder, so that tests neither read nor fill a user's cache.

fitbrdf's bytecode is compiled once, as installing a wheel does: under
PYTHONDONTWRITEBYTECODE (set on the machines of docs/benchmarks.md) nothing writes it, and
every process the tests start compiled fitbrdf's sources anew (0.2-0.6 s each there)."""
import compileall
import os
import tempfile

os.environ.setdefault("FITBRDF_CACHE_DIR", os.path.join(tempfile.gettempdir(), f"fitbrdf-tests-{os.getuid()}"))
compileall.compile_dir(os.path.join(os.path.dirname(os.path.abspath(__file__)), "fitbrdf"), quiet=1)
