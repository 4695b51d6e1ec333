"""Re-execute the notebooks in place, so that the outputs stored in them are current.

    python notebooks/run_all.py                  # every notebooks/*.ipynb
    python notebooks/run_all.py 02_fit_merl      # some of them, by name (.ipynb optional)

Each notebook runs top to bottom in a fresh kernel, with the repository root as working
directory, JAX on the CPU (unless JAX_PLATFORMS says otherwise) and fitbrdf's compilation
cache on (fitbrdf.cache; FITBRDF_CACHE_DIR names the folder), which is how
notebooks/test_notebooks.py (`pytest notebooks/`) runs them; the file is replaced only when
every cell succeeded.
Cell timing metadata is not recorded, so that a re-run changes the file only where an
output changed.
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import nbformat
from nbclient import NotebookClient

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
KERNEL = "python3"
CELL_TIMEOUT_S = 600


def notebook_paths() -> list[Path]:
    # Dot files are run_all's own temporaries (left behind if a run is killed).
    return sorted(p for p in HERE.glob("*.ipynb") if not p.name.startswith("."))


def execute(nb: nbformat.NotebookNode, timeout: int = CELL_TIMEOUT_S) -> nbformat.NotebookNode:
    """Run every cell of `nb` in a new kernel, filling in its outputs; raises
    nbclient.exceptions.CellExecutionError at the first cell that fails."""
    # Stored outputs are made on the CPU, as CI makes them: a GPU's float reductions would
    # change the printed digits.
    env = dict(os.environ)
    env.setdefault("JAX_PLATFORMS", "cpu")
    # The kernel keeps its compiled programs in fitbrdf's cache, as the command-line tool does
    # (FITBRDF_CACHE_DIR; the tests set it to theirs), so that notebooks fitting the same models
    # compile them once: 04 and 05 took half the time after 02.  Nothing a notebook prints
    # depends on it.
    cache = "from fitbrdf.cache import enable_compilation_cache; enable_compilation_cache()"
    client = NotebookClient(nb, timeout=timeout, kernel_name=KERNEL, resources={"metadata": {"path": str(ROOT)}},
                            record_timing=False, coalesce_streams=True,
                            extra_arguments=[f"--IPKernelApp.exec_lines={cache}"])
    client.execute(env=env)
    return nb


def refresh(path: Path, timeout: int = CELL_TIMEOUT_S) -> float:
    """Execute the notebook at `path` and write it back; returns the wall time in seconds."""
    nb = nbformat.read(path, as_version=4)
    start = time.perf_counter()
    execute(nb, timeout)
    elapsed = time.perf_counter() - start
    nbformat.validate(nb)
    # Written beside the original and renamed, so an interrupted run leaves the old file.
    fd, temporary = tempfile.mkstemp(dir=path.parent, prefix=f".{path.stem}.", suffix=".ipynb")
    try:
        os.chmod(temporary, path.stat().st_mode & 0o777)  # mkstemp's 0600 would stick
        with os.fdopen(fd, "w", encoding="utf-8") as out:
            nbformat.write(nb, out)
        os.replace(temporary, path)
    except BaseException:
        os.unlink(temporary)
        raise
    return elapsed


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("names", nargs="*", help="notebook names (default: all)")
    parser.add_argument("--timeout", type=int, default=CELL_TIMEOUT_S, help="seconds allowed per cell")
    args = parser.parse_args(argv)
    available = {p.stem: p for p in notebook_paths()}
    wanted = [n.removesuffix(".ipynb") for n in args.names] or list(available)
    unknown = [n for n in wanted if n not in available]
    if unknown:
        print(f"run_all: no notebook {', '.join(unknown)}; have {', '.join(available)}", file=sys.stderr)
        return 2
    for name in wanted:
        elapsed = refresh(available[name], args.timeout)
        print(f"{name}: {elapsed:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
