"""Batch fits (fitbrdf.fit.batch): spread over two CPU devices, and over two processes joined
by jax.distributed (`fitbrdf fit --distributed`), the results equal the one-device run's,
bit for bit.

A process's device count is fixed when JAX starts, so the spread runs happen in fresh
processes (XLA_FLAGS=--xla_force_host_platform_device_count=2; two processes with a local
coordinator); the one-device reference runs here.
"""
import json
import os
import socket
import subprocess
import sys

import jax
import pytest

from fitbrdf.cli import main
from fitbrdf.errors import FitbrdfError
from fitbrdf.fit import fit
from fitbrdf.fit.batch import cpu_devices_flag, fit_files
from fitbrdf.io import read_samples
from fitbrdf.tables import failure_row, result_row

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DATA = os.path.join(ROOT, "data_synthetic")
# Files the suite fits elsewhere with the same model and options, so that the compilation
# cache already holds their programs.
PATHS = [os.path.join(DATA, "plastic.h5"), os.path.join(DATA, "no_such_file.h5"), os.path.join(DATA, "diffuse.h5")]

# Prints every outcome as JSON, after `fit_files` on all the process's devices.
WORKER = """
import json, sys
import jax
jax.config.update("jax_enable_x64", True)
from fitbrdf.cache import enable_compilation_cache
enable_compilation_cache()
if len(sys.argv) > 2:
    jax.distributed.initialize(coordinator_address=sys.argv[2], num_processes=2, process_id=int(sys.argv[3]))
from fitbrdf.fit import solve
from fitbrdf.fit.batch import fit_files
# Where each problem's arrays went: the devices of its leaves, and whether all are committed.
placed, build = [], solve._problem
def recorded(*args, **kwargs):
    problem = build(*args, **kwargs)
    leaves = [leaf for leaf in jax.tree_util.tree_leaves(problem) if isinstance(leaf, jax.Array)]
    placed.append([sorted({str(d) for leaf in leaves for d in leaf.devices()}), all(leaf.committed for leaf in leaves)])
    return problem
solve._problem = recorded
paths = json.loads(sys.argv[1])
outcomes = fit_files(paths, "ggx+lambert")
print(json.dumps({"devices": [str(d) for d in jax.local_devices()], "placed": placed,
                  "outcomes": [{"result": o.result, "error": o.error, "device": o.device, "process": o.process}
                               for o in outcomes]}))
"""


def worker_env(n_devices=1):
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "JAX_ENABLE_X64")}
    env["XLA_FLAGS"] = cpu_devices_flag(n_devices)
    env["JAX_PLATFORMS"] = "cpu"
    return env


def start_worker(*args, n_devices=1):
    return subprocess.Popen([sys.executable, "-c", WORKER, json.dumps(PATHS), *map(str, args)], cwd=ROOT,
                            env=worker_env(n_devices), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def finish(process):
    out, err = process.communicate(timeout=600)
    assert process.returncode == 0, err[-3000:]
    return json.loads(out.strip().splitlines()[-1])


@pytest.fixture(scope="module")
def one_device():
    return fit_files(PATHS, "ggx+lambert")


def reference(one_device):
    out = []
    for o in one_device:
        result = None if o.result is None else json.loads(json.dumps(o.result))
        out.append({"result": result, "error": o.error})
    return out


def check_equal(spread, one_device):
    ref = reference(one_device)
    assert len(spread) == len(ref)
    for got, want in zip(spread, ref):
        assert got["error"] == want["error"]
        if want["result"] is None:
            continue
        assert got["result"]["params"] == want["result"]["params"]
        assert got["result"]["metrics"] == want["result"]["metrics"]
        assert got["result"]["status"] == want["result"]["status"] == "successful"
        assert [s["iterations"] for s in got["result"]["stages"]] == [s["iterations"] for s in want["result"]["stages"]]


def test_one_device_batch_keeps_input_order_and_reports_the_bad_file(one_device):
    assert [o.path for o in one_device] == PATHS
    assert one_device[1].result is None and "no_such_file.h5" in one_device[1].error
    assert all(o.converged for i, o in enumerate(one_device) if i != 1)
    assert one_device[0].result["source"].endswith("plastic.h5")


def test_one_and_two_workers_on_a_device_give_the_same_results(one_device):
    # The fixture ran the default, two fits at once on the CPU device.
    one_worker = fit_files(PATHS, "ggx+lambert", workers_per_device=1)
    check_equal([{"result": None if o.result is None else json.loads(json.dumps(o.result)), "error": o.error}
                 for o in one_worker], one_device)


def test_a_fit_runs_on_the_device_or_one_device_sharding_it_is_given(one_device):
    device = jax.local_devices()[0]
    result = fit(read_samples(PATHS[0]), "ggx+lambert", device=jax.sharding.SingleDeviceSharding(device))
    check_equal([{"result": json.loads(json.dumps(result.to_dict())), "error": None}], one_device[:1])
    with pytest.raises(FitbrdfError, match="expected a jax.Device or a jax.sharding.Sharding, got str"):
        fit(read_samples(PATHS[0]), "ggx+lambert", device="cpu:0")


def start_cli(*args):
    return subprocess.Popen([sys.executable, "-m", "fitbrdf", "fit", *PATHS, "--json", *map(str, args)], cwd=ROOT,
                            env=worker_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def without_timings(row):
    return {k: v for k, v in row.items() if k != "time_s"}


def test_two_devices_and_two_processes_give_the_one_device_results(one_device):
    # The two-device run and the two processes (joined by `fitbrdf fit --distributed`) start
    # together: each is mostly JAX starting and loading compiled programs, one core each.
    spread = start_worker(n_devices=2)
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    ranks = [start_cli("--distributed", "--coordinator", f"127.0.0.1:{port}", "--num-processes", 2,
                       "--process-id", rank) for rank in (0, 1)]
    two_devices = finish(spread)
    printed = []
    for process in ranks:
        out, err = process.communicate(timeout=600)
        assert process.returncode == 2, err[-3000:]  # the missing file
        printed.append(out)

    assert len(two_devices["devices"]) == 2
    assert len({o["device"] for o in two_devices["outcomes"]}) == 2, "both devices fitted files"
    # Each fit's arrays are committed to its worker's device (a jax.sharding.SingleDeviceSharding).
    assert all(len(devices) == 1 and committed for devices, committed in two_devices["placed"])
    fitted_on = {o["device"] for o in two_devices["outcomes"] if o["result"] is not None}
    assert {devices[0] for devices, _ in two_devices["placed"]} == fitted_on
    check_equal(two_devices["outcomes"], one_device)

    assert printed[1] == "", "only process 0 prints"
    rows = json.loads(printed[0])
    want = [result_row(o.result, file=o.path) if o.result else failure_row(o.error, file=o.path, model="ggx+lambert")
            for o in one_device]
    assert [without_timings(r) for r in rows] == json.loads(json.dumps([without_timings(r) for r in want]))


def test_process_options_need_distributed_and_devices_must_exist(capsys, monkeypatch):
    # The flag is already there, so the command leaves XLA_FLAGS alone (a test process's JAX
    # has started with its one CPU device).
    monkeypatch.setenv("XLA_FLAGS", cpu_devices_flag(1))
    assert main(["fit", *PATHS, "--coordinator", "127.0.0.1:1"]) == 2
    assert "go with --distributed" in capsys.readouterr().err
    assert main(["fit", PATHS[0], PATHS[2], "--devices", "3"]) == 2
    assert "--devices 3: this process has 1 cpu device(s)" in capsys.readouterr().err
