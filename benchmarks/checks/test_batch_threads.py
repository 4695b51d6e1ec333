"""A batch's two workers on one CPU device, again and again in one process: the small files of
tests/test_batch.py fitted 100 times over (about 50 s on a 2-core CPU).  While the workers
shared the geometry kept for the next fit (fitbrdf.fit.solve._KeptGeometry), jaxlib 0.10.2
crashed within 30 such batches (a segmentation fault; this check failed three times out of
three); the timed suite runs the batch once."""
import os
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
BATCHES = 100

REPEATED = """
import faulthandler, sys
faulthandler.enable()
import jax
jax.config.update("jax_enable_x64", True)
from fitbrdf.fit.batch import fit_files
paths = sys.argv[2:]
recent = []  # the last batches' results stay alive, as a notebook's would: the crash came sooner
for _ in range(int(sys.argv[1])):
    outcomes = fit_files(paths, "ggx+lambert")
    assert [o.error is None for o in outcomes] == [True, False, True], [o.error for o in outcomes]
    recent = (recent + [[o.result for o in outcomes]])[-20:]
"""


def test_two_workers_fit_batch_after_batch_without_crashing():
    data = os.path.join(ROOT, "data_synthetic")
    paths = [os.path.join(data, name) for name in ("plastic.h5", "no_such_file.h5", "diffuse.h5")]
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "JAX_ENABLE_X64")}
    run = subprocess.run([sys.executable, "-c", REPEATED, str(BATCHES), *paths], cwd=ROOT, env=env,
                         capture_output=True, text=True, timeout=1200)
    assert run.returncode == 0, run.stderr[-4000:]
