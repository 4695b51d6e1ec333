"""A batch of full-resolution MERL files, one model: wall time and peak memory of
`fitbrdf fit FILES --table`, against one fit at a time in the same run.

    python benchmarks/batch_merl.py [--files 100] [--devices 1] [--workers N] [--baseline-files 20]
                                    [--cache] [--dir DIR]

The files: the real measured materials of ../shared/realdata (59, written by its MERL writer),
then synthetic Lambert+GGX materials with seeded random parameters up to --files.  They are
written into --dir (kept, and reused by a later run with the same --dir) or a temporary
folder (removed).  Each batch is one fresh `fitbrdf fit` process with the compilation cache
off, so compiles are included (--cache: with a new cache folder that a first batch fills, the
second batch timed, as every later run would be); peak resident memory is the process's, from
wait4.  The baseline: the first --baseline-files files with one device and one worker (one
fit at a time), and with --devices and --workers, one after the other in the same run, as a
ratio.
"""
from __future__ import annotations

import argparse
import csv
import glob
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time

import numpy as np

from fit_merl import timed_process

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
REALDATA = os.path.join(os.path.dirname(ROOT), "shared", "realdata")


def write_files(folder: str, count: int) -> list[str]:
    real = sorted(glob.glob(os.path.join(REALDATA, "*", "*.h5")))[:count]
    paths = []
    for source in real:
        path = os.path.join(folder, f"{os.path.basename(os.path.dirname(source))}-{os.path.basename(source)[:-3]}.binary")
        if not os.path.exists(path):
            subprocess.run([sys.executable, os.path.join(REALDATA, "nbrdf.py"), "merl", source, path], check=True,
                           capture_output=True)
        paths.append(path)
    if len(paths) < count:
        sys.path.insert(0, ROOT)
        from fitbrdf import MerlTable, make_model

        rng = np.random.default_rng(7)
        for k in range(count - len(paths)):
            path = os.path.join(folder, f"synthetic-{k:03d}.binary")
            if not os.path.exists(path):
                params = {"lambert.kd": rng.uniform(0.02, 0.6, 3).tolist(), "ggx.ks": rng.uniform(0.2, 1.0, 3).tolist(),
                          "ggx.alpha": float(np.exp(rng.uniform(np.log(0.02), np.log(0.5)))),
                          "ggx.f0": float(rng.uniform(0.02, 1.0))}
                model = make_model("ggx+lambert", params, n_channels=3)
                MerlTable.from_function(lambda wi, wo: np.asarray(model(wi, wo))).write(path)
            paths.append(path)
    return paths


def timed_batch(paths: list[str], devices: int, workers: int | None, model: str, table: str,
                cache: str = "") -> tuple[float, float, list[dict]]:
    """(wall seconds, peak resident MiB, table rows) of one `fitbrdf fit` batch process."""
    env = dict(os.environ, FITBRDF_CACHE_DIR=cache)
    env.pop("XLA_FLAGS", None)
    options = ["--devices", str(devices)] + (["--workers", str(workers)] if workers else [])
    wall, rss = timed_process([sys.executable, "-m", "fitbrdf", "fit", *paths, "--model", model, *options,
                               "--table", table, "--force"], env)
    with open(table, newline="") as handle:
        rows = list(csv.DictReader(handle))
    return wall, rss, rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--files", type=int, default=100)
    parser.add_argument("--devices", type=int, default=1)
    parser.add_argument("--workers", type=int, help="fits at once per device (default: fitbrdf's)")
    parser.add_argument("--cache", action="store_true", help="time a batch that finds its programs compiled")
    parser.add_argument("--baseline-files", type=int, default=20, help="files of the one-at-a-time baseline (0: none)")
    parser.add_argument("--model", default="ggx+lambert")
    parser.add_argument("--dir", help="where the files are written and kept (default: a temporary folder)")
    args = parser.parse_args()
    if args.files < 1 or args.devices < 1 or (args.workers is not None and args.workers < 1) or args.baseline_files < 0:
        parser.error("--files, --devices and --workers must be positive, --baseline-files non-negative")
    folder = args.dir or tempfile.mkdtemp(prefix="fitbrdf-batch-")
    os.makedirs(folder, exist_ok=True)
    try:
        t0 = time.perf_counter()
        paths = write_files(folder, args.files)
        print(f"machine: {platform.machine()}, {os.cpu_count()} cores, python {platform.python_version()}, "
              f"{time.strftime('%Y-%m-%d')}")
        n_real = sum(1 for p in paths if not os.path.basename(p).startswith("synthetic-"))
        cache = os.path.join(folder, "jax-cache") if args.cache else ""
        print(f"files: {len(paths)} full MERL grids ({n_real} real, {len(paths) - n_real} synthetic), "
              f"written in {time.perf_counter() - t0:.0f} s; model {args.model}, log metric, preset default, "
              f"compilation cache {'filled by a first batch' if cache else 'off'}")
        table = os.path.join(folder, "batch.csv")
        if cache:
            shutil.rmtree(cache, ignore_errors=True)
            filling, _, _ = timed_batch(paths, args.devices, args.workers, args.model, table, cache)
            print(f"the batch that filled the cache: {filling:.1f} s")
        wall, rss, rows = timed_batch(paths, args.devices, args.workers, args.model, table, cache)
        converged = sum(r["status"] == "successful" for r in rows)
        workers = f"{args.workers} worker(s) each" if args.workers else "fitbrdf's default workers"
        print(f"{args.devices} device(s), {workers}: {wall:.1f} s for {len(paths)} files "
              f"({wall / len(paths):.2f} s per file), peak RSS {rss:.0f} MiB, {converged} of {len(rows)} converged")
        if args.baseline_files:
            # Both on the same files, so that each pays its compiles over the same count.
            subset = paths[:args.baseline_files]
            one_wall, one_rss, one_rows = timed_batch(subset, 1, 1, args.model, table, cache)
            many_wall, _, _ = timed_batch(subset, args.devices, args.workers, args.model, table, cache)
            spread = {r["file"]: r for r in rows}
            same = sum(spread[r["file"]]["loss_value"] == r["loss_value"] for r in one_rows)
            print(f"baseline on the first {len(subset)} files: one fit at a time {one_wall:.1f} s (peak RSS "
                  f"{one_rss:.0f} MiB), the batch's settings {many_wall:.1f} s: {one_wall / many_wall:.2f}x; "
                  f"{same} of {len(subset)} losses equal to the batch's")
    finally:
        if not args.dir:
            shutil.rmtree(folder)


if __name__ == "__main__":
    main()
