"""The fitbrdf command, run as a user runs it: in a subprocess, on files."""
import json
import os
import re
import subprocess
import sys

import numpy as np
import pytest

from fitbrdf.cache import enable_compilation_cache
from fitbrdf.cli import main
from fitbrdf.io import read_result_hdf5, read_samples
from fitbrdf.synthetic import load_manifest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DATA = os.path.join(ROOT, "data_synthetic")
MATERIALS = load_manifest(os.path.join(DATA, "manifest.json"))


def run(*args, cwd=ROOT, env=None):
    return subprocess.run([sys.executable, "-m", "fitbrdf", *args], cwd=cwd, capture_output=True, text=True,
                          timeout=600, env=None if env is None else {**os.environ, **env})


def assert_one_line_error(proc, *fragments):
    assert proc.returncode == 2, proc
    assert "Traceback" not in proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("fitbrdf: error: "), proc.stderr
    for fragment in fragments:
        assert fragment in lines[0]


def relative_errors(params, truth):
    return {k: float(np.max(np.abs(np.asarray(params[k]) - v) / np.abs(np.asarray(v)))) for k, v in truth.items()}


@pytest.fixture(scope="module")
def plastic_merl(tmp_path_factory):
    """A full-resolution MERL-format file of the Lambert+GGX plastic (35 MB, not committed)."""
    path = tmp_path_factory.mktemp("merl") / "plastic.binary"
    proc = run("synth", str(path), "--material", "plastic")
    assert proc.returncode == 0, proc.stderr
    return path


def test_fit_full_resolution_merl_recovers_lambert_ggx(plastic_merl, tmp_path):
    out = tmp_path / "plastic.json"
    proc = run("fit", str(plastic_merl), "--model", "ggx+lambert", "--out", str(out))
    assert proc.returncode == 0, proc.stderr
    result = json.loads(out.read_text())
    for key in ("model", "params", "metrics", "loss", "status", "iterations", "time_s"):
        assert key in result
    assert result["model"] == "ggx+lambert" and result["loss"] == "log" and result["status"] == "successful"
    assert result["n_samples"] > 1_000_000
    errors = relative_errors(result["params"], MATERIALS["plastic"]["params"])
    assert max(errors.values()) < 1e-3, errors
    assert "ggx.alpha" in proc.stdout and "0.08" in proc.stdout


def test_info_summarises_merl_file(plastic_merl):
    proc = run("info", str(plastic_merl), "--json")
    assert proc.returncode == 0, proc.stderr
    info = json.loads(proc.stdout)
    assert info["grid"] == [90, 90, 180] and info["samples"] == 90 * 90 * 180
    assert 0.7 < info["valid_fraction"] < 0.8
    assert set(info["ranges"]) == {"R", "G", "B"}
    text = run("info", str(plastic_merl)).stdout
    assert "valid" in text and "R: min" in text


def test_fit_h5_writes_json_and_hdf5_results_and_refuses_overwrites(tmp_path):
    source = os.path.join(DATA, "glossy_metal.h5")
    out = tmp_path / "r.json"
    proc = run("fit", source, "--model", "ggx", "--out", str(out), "--json")
    assert proc.returncode == 0, proc.stderr
    printed, written = json.loads(proc.stdout), json.loads(out.read_text())
    assert printed["params"] == written["params"]
    assert relative_errors(written["params"], MATERIALS["glossy_metal"]["params"])["ggx.alpha"] < 1e-3

    again = run("fit", source, "--model", "ggx", "--out", str(out))
    assert_one_line_error(again, str(out), "--force")
    assert json.loads(out.read_text()) == written

    # In-process: the same fit again in a subprocess would cost a dozen seconds.
    h5 = tmp_path / "r.h5"
    assert main(["fit", source, "--model", "ggx", "--out", str(h5)]) == 0
    assert read_result_hdf5(h5)["params"].keys() == written["params"].keys()


def test_a_second_fit_process_traces_none_of_the_fits_programs(tmp_path):
    """The cache keeps the traced programs (fitbrdf.cache.Program): the next process loads
    them and traces only the calls that embed them."""
    for _ in range(2):
        proc = run("fit", os.path.join(DATA, "glossy_metal.h5"), "--model", "ggx", "--out", str(tmp_path / "r.json"),
                   "--force", env={"JAX_LOG_COMPILES": "1"})
        assert proc.returncode == 0, proc.stderr
    traced = set(re.findall(r"Finished tracing (\S+) for", proc.stderr))
    assert "call" in traced
    fit_programs = {"on_leaves", "solve_lm", "loss", "full_pass", "report", "_error_sums", "_derived",
                    "max_albedo", "_lobe_terms", "_geometry_and_slope", "to_model", "unconstrained_of_physical"}
    assert not traced & fit_programs, traced


def test_fit_refuses_to_overwrite_its_input(tmp_path):
    copy = tmp_path / "diffuse.h5"
    copy.write_bytes(open(os.path.join(DATA, "diffuse.h5"), "rb").read())
    before = copy.read_bytes()
    proc = run("fit", str(copy), "--model", "lambert", "--out", str(copy), "--force")
    assert_one_line_error(proc, "input")
    assert copy.read_bytes() == before


def test_synth_h5_with_noise_round_trips_through_info(tmp_path):
    out, cache = tmp_path / "noisy.h5", tmp_path / "cache"
    proc = run("synth", str(out), "--model", "ggx+lambert", "--param", "ggx.alpha=0.2",
               "--param", "lambert.kd=0.1,0.2,0.3", "--grid", "8,8,8", "--noise", "0.02", "--seed", "4",
               env={"FITBRDF_CACHE_DIR": str(cache)})
    assert proc.returncode == 0, proc.stderr
    # The command keeps its compiled programs where FITBRDF_CACHE_DIR says (fitbrdf/cache.py).
    assert any(cache.iterdir())
    samples = read_samples(out)
    assert samples.attrs["params"]["ggx.alpha"] == 0.2 and samples.attrs["noise"] == 0.02
    assert 0 < samples.n < 8 * 8 * 8


@pytest.mark.parametrize(
    "args, fragments",
    [
        (["fit", "missing.binary"], ["missing.binary", "no such file"]),
        (["fit", "data_synthetic"], ["data_synthetic", "directory"]),
        (["fit", "data_synthetic/manifest.json"], ["manifest.json"]),
        (["fit", "data_synthetic/plastic.h5", "--model", "velvet"], ["unknown lobe 'velvet'", "ggx"]),
        (["fit", "data_synthetic/plastic.h5", "--loss", "l3"], ["unknown metric", "log"]),
        (["synth", "x.h5", "--model", "ggx", "--param", "ggx.alpha=3"], ["ggx.alpha", "bounds"]),
        (["synth", "x.h5", "--model", "ggx", "--param", "ggx.nope=3"], ["ggx.nope"]),
        (["synth", "x.txt", "--material", "plastic"], ["x.txt", "format"]),
        (["synth", "x.h5", "--material", "velvet"], ["velvet", "plastic"]),
    ],
)
def test_bad_input_gets_one_line_and_exit_code_2(args, fragments, tmp_path, capsys, monkeypatch):
    # In-process (a subprocess each would cost seconds of imports); the subprocess tests
    # above and below show that the same path prints no traceback.
    monkeypatch.chdir(ROOT)
    args = [str(tmp_path / a) if a.startswith("x.") else a for a in args]
    code = main(args)
    captured = capsys.readouterr()
    assert_one_line_error(subprocess.CompletedProcess(args, code, captured.out, captured.err), *fragments)
    assert not any(p.name.startswith("x.") for p in tmp_path.iterdir())


def test_malformed_merl_is_refused_without_output(tmp_path, plastic_merl):
    truncated = tmp_path / "truncated.binary"
    truncated.write_bytes(plastic_merl.read_bytes()[:1000])
    out = tmp_path / "out.json"
    proc = run("fit", str(truncated), "--out", str(out))
    assert_one_line_error(proc, "truncated.binary", "bytes")
    assert not out.exists()


def test_usage_errors_exit_2_and_help_has_examples(capsys):
    for argv in ([], ["fit"], ["fit", "a.h5", "--preset", "slow"]):
        with pytest.raises(SystemExit) as exit_info:
            main(argv)
        assert exit_info.value.code == 2
    with pytest.raises(SystemExit) as exit_info:
        main(["fit", "--help"])
    assert exit_info.value.code == 0 and "examples:" in capsys.readouterr().out


def test_unconverged_fit_writes_its_status_and_exits_3(tmp_path, capsys):
    out = tmp_path / "r.json"
    code = main(["fit", os.path.join(DATA, "plastic.h5"), "--max-steps", "2", "--out", str(out)])
    captured = capsys.readouterr()
    assert code == 3 and "nonlinear_max_steps_reached" in captured.err
    result = json.loads(out.read_text())
    assert result["status"] == "nonlinear_max_steps_reached" and result["converged"] is False
    assert all(np.all(np.isfinite(v)) for v in result["params"].values())


def test_an_empty_cache_dir_or_one_that_cannot_be_made_switches_the_cache_off(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("")
    assert enable_compilation_cache("") is None
    assert enable_compilation_cache(str(blocker / "cache")) is None


def test_a_closed_stdout_ends_the_command_silently_with_the_pipe_code():
    # As `fitbrdf models | head -1` when head has gone: the read end is closed before the
    # command writes anything.
    read_end, write_end = os.pipe()
    os.close(read_end)
    try:
        proc = subprocess.run([sys.executable, "-m", "fitbrdf", "models"], cwd=ROOT, stdout=write_end,
                              stderr=subprocess.PIPE, text=True, timeout=120)
    finally:
        os.close(write_end)
    assert proc.returncode == 141, proc.stderr
    assert proc.stderr == ""


def test_the_parser_imports_neither_scipy_nor_h5py_and_a_fit_imports_its_solver_ahead_on_a_thread():
    # scipy.optimize took 0.5-0.9 s of every command's start when the parser imported it (through
    # fitbrdf.export and fitbrdf.select); a fit imports it beside its first work instead.  h5py
    # (0.1 s) is for HDF5 files only.
    script = ("import sys, threading\n"
              "from fitbrdf import cli\n"
              "cli.build_parser()\n"
              "assert not [m for m in sys.modules if m.startswith('scipy')], 'parser'\n"
              "assert not [m for m in sys.modules if m.startswith('h5py')], 'h5py'\n"
              "from fitbrdf.fit.init import import_scale_solver_ahead\n"
              "import_scale_solver_ahead(); import_scale_solver_ahead()\n"
              "threads = [t for t in threading.enumerate() if t.name == 'fitbrdf-import']\n"
              "assert len(threads) == 1, threads\n"
              "threads[0].join()\n"
              "assert 'scipy.optimize' in sys.modules\n")
    proc = subprocess.run([sys.executable, "-c", script], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr


def test_the_warm_up_beside_the_read_builds_the_parameter_maps_that_the_fit_then_finds():
    from fitbrdf import make_model
    from fitbrdf.fit.solve import warm_up
    from fitbrdf.fit.transforms import Layout

    spec, n_channels = "ward+lambert", 2  # a layout that no other test of this file builds
    layout = Layout.of(make_model(spec, n_channels=n_channels))
    maps = (layout.compiled_to_unconstrained, layout.compiled_to_model)
    assert [m.cache_size() for m in maps] == [0, 0]
    warm_up(spec, n_channels)
    assert [m.cache_size() for m in maps] == [1, 1]


def test_json_output_is_strict_json_without_infinity_or_nan():
    from fitbrdf.cli import _json_text

    def refuse(name):
        raise ValueError(f"not JSON: {name}")

    text = _json_text({"loss": float("inf"), "starts": [float("nan"), 1.5, np.float64(-np.inf)], "n": 3})
    assert json.loads(text, parse_constant=refuse) == {"loss": None, "starts": [None, 1.5, None], "n": 3}
