"""One full-resolution MERL-format file, Lambert+GGX, log metric: cold, cached and warm wall
time, peak memory, and the loss against the exact preset's.

    python benchmarks/fit_merl.py [--material plastic | --real nielsen/paintedmetal] [--repeats 3]

The file is written into a temporary folder: from data_synthetic/manifest.json (--material),
or from a real measured material of ../shared/realdata (--real, its MERL writer).
cold, no cache: `fitbrdf fit` in a fresh process with the compilation cache off.
cold, cache filled / cold, cached: two fresh processes sharing a new, empty cache folder: the
first fills it, the second is what every later run pays.  Timed outside the process
(imports, file read, tracing, compiles, fit, report); peak resident memory from wait4.
warm: the same fit again in one process once its shapes are compiled (best of --repeats),
then the exact preset (every stage on every sample) for its loss.
"""
import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
REALDATA = os.path.join(os.path.dirname(ROOT), "shared", "realdata")


def write_file(args, folder: str) -> str:
    if args.real:
        path = os.path.join(folder, os.path.basename(args.real) + ".binary")
        subprocess.run([sys.executable, os.path.join(REALDATA, "nbrdf.py"), "merl",
                        os.path.join(REALDATA, args.real + ".h5"), path], check=True)
        return path
    path = os.path.join(folder, f"{args.material}.binary")
    subprocess.run([sys.executable, "-m", "fitbrdf", "synth", path, "--material", args.material], cwd=ROOT,
                   check=True, capture_output=True)
    return path


def timed_process(argv, env) -> tuple[float, float]:
    """(wall seconds, peak resident MiB) of one child process."""
    t0 = time.perf_counter()
    child = subprocess.Popen(argv, cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    _, status, usage = os.wait4(child.pid, 0)
    wall = time.perf_counter() - t0
    if os.waitstatus_to_exitcode(status) not in (0, 3):
        raise SystemExit(f"{' '.join(argv)} failed: {child.stderr.read().decode()}")
    return wall, usage.ru_maxrss / 1024.0


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--material", default="plastic")
    parser.add_argument("--real", help="a material of ../shared/realdata, e.g. nielsen/paintedmetal")
    parser.add_argument("--model", default="ggx+lambert")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()

    # This checkout's fitbrdf, as the child processes (cwd=ROOT) import: an installed one would
    # time other code in-process and hand its XLA flags to the children.
    sys.path.insert(0, ROOT)
    import jax

    jax.config.update("jax_enable_x64", True)
    from fitbrdf import fit, read_samples

    with tempfile.TemporaryDirectory() as tmp:
        path = write_file(args, tmp)
        cli = [sys.executable, "-m", "fitbrdf", "fit", path, "--model", args.model, "--force"]
        out = os.path.join(tmp, "result.json")
        env = dict(os.environ, FITBRDF_CACHE_DIR="")
        cold = timed_process(cli + ["--out", out], env)
        cold_result = json.load(open(out))
        env = dict(os.environ, FITBRDF_CACHE_DIR=os.path.join(tmp, "cache"))
        filling = timed_process(cli + ["--out", out], env)
        cached = timed_process(cli + ["--out", out], env)

        t0 = time.perf_counter()
        samples = read_samples(path)
        read_s = time.perf_counter() - t0
        fit(samples, args.model)
        warm_times = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            result = fit(samples, args.model)
            warm_times.append(time.perf_counter() - t0)
        exact = fit(samples, args.model, preset="exact")

    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, python {platform.python_version()}, "
          f"jax {jax.__version__}, {time.strftime('%Y-%m-%d')}")
    print(f"file: {args.real or args.material}, full MERL grid, {result.n_samples} valid bins x 3 channels, "
          f"{args.model}, log metric, preset default, float64")
    print(f"cold, no cache: {cold[0]:.2f} s (fit's own time_s {cold_result['time_s']:.2f} s), peak RSS {cold[1]:.0f} MiB")
    print(f"cold, cache filled: {filling[0]:.2f} s   cold, cached: {cached[0]:.2f} s, peak RSS {cached[1]:.0f} MiB")
    print(f"read in-process: {read_s:.2f} s   warm fit (best of {args.repeats}): {min(warm_times):.3f} s   stages: "
          + ", ".join(f"{s['stage']} {s['samples']} samples {s['iterations']} it {s['time_s']:.3f} s"
                      for s in result.stages))
    print(f"log error: default {result.loss_value:.10g}, exact {exact.loss_value:.10g} "
          f"(default / exact - 1 = {result.loss_value / exact.loss_value - 1:.2e}); status {result.status}, "
          f"exact {exact.status}")


if __name__ == "__main__":
    main()
