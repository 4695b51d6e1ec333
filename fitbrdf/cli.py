"""The `fitbrdf` command: a thin front end that parses, calls the API and prints.

Exit codes: 0 success; 2 bad input or usage (one line on stderr, no traceback, no output
file); 3 the fit ran but the solver did not report convergence (the result is still written,
with its status); 4 (select) no candidate is within the budget; 141 stdout was closed early
(a pipe into head).  A batch (`fit` over several files) carries on past a bad file, writes its
table, and exits 2 if any input was bad, else 3 if any fit did not converge.

Work that runs longer than PROGRESS_DELAY_S shows a progress bar on stderr when stderr is a
terminal (batch fits, compare, renders; a single fit shows its elapsed time).
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
import threading

EXIT_OK, EXIT_INPUT, EXIT_NOT_CONVERGED, EXIT_OVER_BUDGET = 0, 2, 3, 4
# What a shell reports for a process that SIGPIPE stopped (128 + 13), as `cat | head` does.
EXIT_PIPE = 141
PROGRESS_DELAY_S = 2.0

EXAMPLES = {
    "fit": ["fitbrdf fit data_synthetic/plastic.h5 --model ggx+lambert",
            "fitbrdf fit gold.binary --model ggx+lambert --loss l2cos --cut-angle 80 --out gold.json",
            "fitbrdf fit 'merl/*.binary' --model ggx+lambert --preset fast --table merl.csv"],
    "synth": ["fitbrdf synth plastic.binary --material plastic",
              "fitbrdf synth test.h5 --model ggx --param ggx.ks=0.9,0.8,0.7 --param ggx.alpha=0.1 --grid 45,45,45"],
    "info": ["fitbrdf info plastic.binary"],
    "models": ["fitbrdf models", "fitbrdf models --json"],
    "compare": ["fitbrdf compare gold.binary --models ggx+lambert,beckmann+lambert,2ggx+lambert "
                "--plot speed.png --table compare.csv"],
    "plot": ["fitbrdf plot gold.json --data gold.binary --kind polar --out lobes.png",
             "fitbrdf plot gold.json --data gold.binary --kind residuals --out residuals.png"],
    "render": ["fitbrdf render gold.json --data gold.binary --out spheres.png --sky gradient",
               "fitbrdf render gold.json --out sphere.png --light=-1,1,0.5 --size 256"],
    "export": ["fitbrdf export gold.json --to mitsuba --out gold.xml",
               "fitbrdf export gold.json --to gltf --out gold.gltf"],
    "albedo": ["fitbrdf albedo gold.json",
               "fitbrdf albedo gold.binary --fit gold.json --angles 45 --plot albedo.png"],
    "select": ["fitbrdf select gold.binary --budget 0.02",
               "fitbrdf select gold.binary --budget 5% --metric l2cos --candidates lambert,ggx+lambert,2ggx+lambert",
               "fitbrdf select gold.binary --budget 0.02 --scene scene.json --out chosen.json --table ladder.csv"],
}
EXIT_CODES = """exit codes:
  0  success
  2  bad input or usage (one line on stderr); in a batch, any bad file
  3  a fit did not converge (its result is still written, with its status)
  4  select: no candidate is within the budget (the lowest-BIC one is still reported and written)
  141  the reader of stdout went away (a pipe into head); nothing more is printed
"""


def _epilog(*verbs: str) -> str:
    lines = [line for verb in (verbs or EXAMPLES) for line in EXAMPLES[verb]]
    return "examples:\n" + "".join(f"  {line}\n" for line in lines) + "\n" + EXIT_CODES


EPILOG = _epilog()
PLOT_KINDS = ("polar", "3d", "slices", "residuals")
# Up, left and towards the camera: the highlight of a glossy sphere lands in its upper left.
DEFAULT_LIGHT = (-1.0, 1.0, 1.0)


def _parse_param(text: str) -> tuple[str, float | list[float]]:
    name, sep, value = text.partition("=")
    if not sep:
        raise argparse.ArgumentTypeError(f"expected NAME=VALUE[,VALUE,...], got {text!r}")
    try:
        values = [float(v) for v in value.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{name}: values must be numbers, got {value!r}") from None
    return name.strip(), values[0] if len(values) == 1 else values


# 256^3 bins, 11 times the MERL grid: a synthesised grid is held in memory several times over
# (directions, values, weights), about 2.5 GB at this size.
MAX_GRID_BINS = 1 << 24


def _parse_grid(text: str) -> tuple[int, int, int]:
    try:
        dims = tuple(int(v) for v in text.split(","))
    except ValueError:
        dims = ()
    if len(dims) != 3 or min(dims) < 1:
        raise argparse.ArgumentTypeError(f"grid must be three positive integers N_H,N_D,N_PHI, got {text!r}")
    if dims[0] * dims[1] * dims[2] > MAX_GRID_BINS:
        raise argparse.ArgumentTypeError(f"grid {text} has {dims[0] * dims[1] * dims[2]:,} bins; "
                                         f"at most {MAX_GRID_BINS:,}")
    return dims


def _non_negative_int(text: str) -> int:
    # numpy's generators refuse negative seeds with a ValueError deep inside the command.
    try:
        value = int(text)
    except ValueError:
        value = -1
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected a non-negative integer, got {text!r}")
    return value


def _positive_int(text: str) -> int:
    value = _non_negative_int(text)
    if value == 0:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}")
    return value


def _numbers(text: str, count: int | None = None) -> list[float]:
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        values = []
    if not values or (count is not None and len(values) != count) or not all(map(math.isfinite, values)):
        wanted = f"{count} comma-separated numbers" if count else "comma-separated numbers"
        raise argparse.ArgumentTypeError(f"expected {wanted}, got {text!r}")
    return values


def _vector(text: str) -> list[float]:
    return _numbers(text, 3)


def _zenith_angles(text: str) -> list[float]:
    values = _numbers(text)
    if not all(0.0 <= v < 90.0 for v in values):
        raise argparse.ArgumentTypeError(f"angles are in degrees from the normal, in [0, 90), got {text!r}")
    return values


def _cut_angle(text: str) -> float:
    (value,) = _numbers(text, 1)
    if not 0.0 < value <= 90.0:
        raise argparse.ArgumentTypeError(f"the cut angle is in degrees, in (0, 90], got {text!r}")
    return value


def _add_fit_options(p: argparse.ArgumentParser, loss: bool = True) -> None:
    """The options of fitbrdf.fit.fit, shared by `fit`, `compare` and (without --loss and
    --cut-angle, which it sets itself) `select`."""
    from .fit import METRICS
    from .fit.solve import SOLVERS

    if loss:
        p.add_argument("--loss", default="log", help=f"metric to minimise: {', '.join(METRICS)} (default log); "
                       "every metric is reported")
    p.add_argument("--solver", default="lm", help=f"{', '.join(SOLVERS)} (default lm, Levenberg-Marquardt)")
    p.add_argument("--preset", default="default", choices=["fast", "default", "exact"],
                   help="fast/default fit a stratified subsample, then polish on all samples; exact fits all")
    if loss:
        p.add_argument("--cut-angle", type=_cut_angle, metavar="DEG",
                       help="leave out samples with theta_i or theta_o above DEG (Ngan et al. use 80)")
    p.add_argument("--weights", metavar="FILE.npy",
                   help="a 1-D array of one factor per sample of the file, applied to the sample measure")
    p.add_argument("--n-starts", type=_positive_int, metavar="N",
                   help="starts solved in the scout stage (default: the preset's)")
    p.add_argument("--no-energy", dest="energy", action="store_false",
                   help="do not hold the fitted directional albedo <= 1 (on by default)")
    p.add_argument("--max-steps", type=_non_negative_int, default=256, metavar="N",
                   help="most solver steps in the last stage (default 256)")
    p.add_argument("--seed", type=_non_negative_int, default=0, help="seed of the stratified subsample")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="fitbrdf", description="Fit analytic BRDF models to measured reflectance.",
        epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("fit", help="fit a model to a MERL .binary or fitbrdf .h5 file, or to many into one table",
                       epilog=_epilog("fit"), formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("files", nargs="+", metavar="FILE",
                   help="MERL .binary or fitbrdf .h5 files; quoted globs ('merl/*.binary') are expanded")
    p.add_argument("--model", default="ggx+lambert",
                   help="lobes joined by '+', e.g. ggx+lambert, 2ggx+lambert; ggx/separate+lambert gives "
                   "each channel its own shape parameters (fitbrdf models lists them)")
    _add_fit_options(p)
    p.add_argument("--scene", metavar="SCENE", help="a scene file (.json or .toml, docs/select.md): weight the "
                   "fit where the scene looks, and report its error under the scene and the uniform measure and "
                   "the CIEDE2000 of the scene's render against the data; one FILE only")
    p.add_argument("--out", help="write the result of one FILE: .json, or .h5 for the HDF5 result schema")
    p.add_argument("--table", metavar="TABLE", help="write one row per FILE (status, loss, every metric, time, "
                   "each parameter and its standard error): .csv or .h5")
    p.add_argument("--force", action="store_true", help="overwrite an existing --out or --table file")
    p.add_argument("--json", action="store_true", help="print the result (a batch: its table rows) as JSON")
    p.add_argument("--devices", type=_positive_int, metavar="N",
                   help="a batch: fit on N devices at once (default: every device JAX has; on a CPU that is "
                   "one, whose fits already use every core; N > 1 makes N CPU devices, each compiling its own)")
    p.add_argument("--workers", type=_positive_int, metavar="N",
                   help="a batch: fits at once on each device (default 2 on a CPU, where a second fit fills the "
                   "cores that one leaves idle, 1 on an accelerator)")
    p.add_argument("--distributed", action="store_true",
                   help="a batch across processes (hosts): join them with jax.distributed, each fitting its "
                   "share of the files; process 0 prints and writes the table.  The coordinator, process "
                   "count and id come from the options below, or from the cluster (SLURM, Open MPI, ...)")
    p.add_argument("--coordinator", metavar="HOST:PORT", help="with --distributed: process 0's address")
    p.add_argument("--num-processes", type=_positive_int, metavar="N", help="with --distributed")
    p.add_argument("--process-id", type=_non_negative_int, metavar="K", help="with --distributed")

    p = sub.add_parser("synth", help="write a MERL .binary or .h5 sample file from a model",
                       epilog=_epilog("synth"), formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("out", help="output path: .binary (full MERL grid) or .h5 (samples)")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--material", help="a material of the manifest (see --manifest)")
    src.add_argument("--model", help="a model spec; parameters from --param, the rest from generic values")
    p.add_argument("--param", action="append", type=_parse_param, default=[], metavar="NAME=VALUE[,...]")
    p.add_argument("--manifest", default=os.path.join("data_synthetic", "manifest.json"))
    p.add_argument("--grid", type=_parse_grid, help="half/difference grid N_H,N_D,N_PHI of an .h5 file "
                   "(default: the material's, else 90,90,180)")
    p.add_argument("--noise", type=float, default=0.0, help="multiplicative Gaussian noise, e.g. 0.02")
    p.add_argument("--seed", type=_non_negative_int, default=0)
    p.add_argument("--force", action="store_true")

    p = sub.add_parser("info", help="summarise a sample file", epilog=_epilog("info"),
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("file")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")

    _add_result_verbs(sub)
    return parser


def _add_result_verbs(sub) -> None:
    """models, compare, plot, render and export: the registry, and what is done with fits."""
    def verb(name, help_text):
        return sub.add_parser(name, help=help_text, epilog=_epilog(name),
                              formatter_class=argparse.RawDescriptionHelpFormatter)

    p = verb("models", "list the registered lobes: parameters, reciprocity, energy conservation, paper")
    p.add_argument("--json", action="store_true", help="print the registry as JSON")

    p = verb("compare", "fit several models to one file: error under every metric, parameter count, "
             "evaluation cost, fit time")
    p.add_argument("file", help="a MERL .binary or fitbrdf .h5 file")
    p.add_argument("--models", required=True, metavar="M1,M2,...",
                   help="comma-separated model specs, e.g. ggx+lambert,beckmann+lambert")
    _add_fit_options(p)
    p.add_argument("--plot", metavar="FIG", help="draw evaluation time per sample against error (.png, .svg, .pdf)")
    p.add_argument("--table", metavar="TABLE", help="write one row per model: .csv or .h5")
    p.add_argument("--force", action="store_true", help="overwrite existing --plot or --table files")
    p.add_argument("--json", action="store_true", help="print the table rows as JSON")

    p = verb("plot", "draw a fit, against its data when given: lobes, 3-D lobe, half/difference slices, "
             "residuals")
    p.add_argument("result", metavar="RESULT", help="a result written by fitbrdf fit --out (.json or .h5)")
    p.add_argument("--data", metavar="FILE", help="the measured file, drawn against the fit")
    p.add_argument("--kind", choices=PLOT_KINDS, default="polar",
                   help="polar: lobes in the plane of incidence (default); 3d: the fit's lobe as a surface; "
                   "slices: log f over theta_h, theta_d; residuals: where the fit misses the data (needs --data)")
    p.add_argument("--theta-i", type=_zenith_angles, metavar="DEG[,DEG...]",
                   help="incident angles: one panel each for polar (default 0,30,60,75), the first for 3d (45)")
    p.add_argument("--dpi", type=_positive_int, default=100, help="pixels per inch of the figure (default 100)")
    p.add_argument("--out", required=True, metavar="FIG", help="the figure: .png, .svg or .pdf")
    p.add_argument("--force", action="store_true", help="overwrite an existing --out file")
    p.add_argument("--json", action="store_true", help="print what was drawn as JSON")

    p = verb("render", "shade a sphere with the fit, beside one with the data when given, and compare them")
    p.add_argument("result", metavar="RESULT", help="a result written by fitbrdf fit --out (.json or .h5)")
    p.add_argument("--data", metavar="FILE", help="the measured file, rendered to the left of the fit "
                   "(scattered samples by nearest sample in half/difference angles)")
    p.add_argument("--out", required=True, metavar="PNG", help="the image: .png, RGBA, alpha = sphere")
    light = p.add_mutually_exclusive_group()
    light.add_argument("--light", type=_vector, action="append", metavar="X,Y,Z",
                       help="a directional light towards X,Y,Z (x right, y up, z to the camera) of irradiance "
                       "pi, so that a white Lambertian surface facing it is 1; may be repeated; write "
                       f"--light=-1,... for a negative X (default {','.join(f'{v:g}' for v in DEFAULT_LIGHT)})")
    light.add_argument("--sky", choices=["constant", "gradient"],
                       help="constant: radiance 1 from everywhere; gradient: 1 at the zenith to 0 at the nadir")
    light.add_argument("--env", metavar="ENV.npy", help="an equirectangular radiance image (H, W, 3), .npy or .npz")
    p.add_argument("--size", type=_positive_int, default=128, help="pixels across one sphere (default 128)")
    p.add_argument("--samples", type=_positive_int, default=256,
                   help="environment samples per pixel, --sky and --env only (default 256)")
    p.add_argument("--exposure", type=float, default=0.0, help="exposure in stops before sRGB encoding")
    p.add_argument("--force", action="store_true", help="overwrite an existing --out file")
    p.add_argument("--json", action="store_true", help="print the image and CIEDE2000 statistics as JSON")

    from .export import TARGETS

    p = verb("export", "write a fit as a renderer's material, and print the conversion error")
    p.add_argument("result", metavar="RESULT", help="a result written by fitbrdf fit --out (.json or .h5)")
    p.add_argument("--to", required=True, choices=list(TARGETS), help="the renderer")
    p.add_argument("--out", required=True, metavar="FILE",
                   help="mitsuba: .xml; pbrt: .pbrt; gltf: .gltf; any: .json (material, error and notes)")
    p.add_argument("--force", action="store_true", help="overwrite an existing --out file")
    p.add_argument("--json", action="store_true", help="print the material, conversion error and notes as JSON")

    from .select import DEFAULT_CANDIDATES, FEATURES

    p = verb("select", "fit candidate models from cheapest to richest, choose the cheapest within an error "
             "budget, and say which features (anisotropy, a second lobe, Fresnel, retro-reflection) the data need")
    p.add_argument("file", help="a MERL .binary or fitbrdf .h5 file")
    p.add_argument("--budget", required=True, metavar="ERROR",
                   help="the largest error allowed under --metric: a number in the metric's units (what fit "
                   "reports as loss_value), or N%% of the zero model's error (the data's own size)")
    p.add_argument("--metric", default="log", help="the metric fitted and budgeted (default log); every metric is "
                   "reported")
    p.add_argument("--candidates", metavar="M1,M2,...",
                   help=f"model specs, fitted in cost order (default {','.join(DEFAULT_CANDIDATES)})")
    p.add_argument("--scene", metavar="SCENE", help="a scene file (.json or .toml, docs/select.md): fits and errors "
                   "weighted where the scene looks, the uniform error beside, and the CIEDE2000 of its render")
    p.add_argument("--features", default="all", metavar="F1,F2,...|all|none",
                   help=f"features to diagnose: {', '.join(FEATURES)} (default all; their models are fitted "
                   "when the candidates lack them)")
    p.add_argument("--stop-early", action="store_true",
                   help="fit no candidate past the first within the budget (the table then ends there)")
    _add_fit_options(p, loss=False)
    p.add_argument("--out", metavar="RESULT", help="the chosen model's fit result (.json, as fit --out writes, "
                   "for plot, render and export), with the selection under 'selection'")
    p.add_argument("--table", metavar="TABLE", help="one row per candidate: .csv or .h5")
    p.add_argument("--force", action="store_true", help="overwrite existing --out or --table files")
    p.add_argument("--json", action="store_true", help="print the selection as JSON")

    p = verb("albedo", "directional albedo against theta_o and the bi-hemispherical albedo of a fit or of "
             "data, or both side by side")
    p.add_argument("file", metavar="RESULT|FILE", help="a result of fitbrdf fit --out (.json or .h5), or a "
                   "MERL .binary or fitbrdf .h5 sample file (its albedo tabulated from the samples)")
    p.add_argument("--fit", metavar="RESULT", help="a fit result to show beside the data of FILE")
    p.add_argument("--angles", type=_positive_int, default=90, metavar="N",
                   help="equal bands of theta_o over [0, 90] degrees, the fit taken at their centres (default 90)")
    p.add_argument("--tol", type=float, default=1e-4, help="the fit's quadrature tolerance (default 1e-4)")
    p.add_argument("--plot", metavar="FIG", help="draw the curves (.png, .svg, .pdf)")
    p.add_argument("--force", action="store_true", help="overwrite an existing --plot file")
    p.add_argument("--json", action="store_true", help="print the curves and bi-hemispherical albedos as JSON")


def _refuse_overwrite(out: str, inputs: list[str], force: bool) -> None:
    from .errors import FitbrdfError

    for path in inputs:
        if os.path.exists(path) and os.path.exists(out) and os.path.samefile(out, path):
            raise FitbrdfError(f"{out}: refusing to overwrite the input file")
    if os.path.isdir(out):
        raise FitbrdfError(f"{out}: is a directory")
    if os.path.exists(out) and not force:
        raise FitbrdfError(f"{out}: exists; pass --force to overwrite it")


def _strict_json(value):
    """`value` with every non-finite float as None: Infinity and NaN are not JSON, and strict
    parsers (browsers, jq, most languages) refuse them."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: _strict_json(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_strict_json(v) for v in value]
    return value


def _json_text(payload) -> str:
    return json.dumps(_strict_json(payload), indent=2, allow_nan=False)


def _write_json(path: str, payload: dict) -> None:
    from .io import atomic_output

    with atomic_output(path) as tmp:
        with open(tmp, "w") as fh:
            fh.write(_json_text(payload) + "\n")


class _Progress:
    """A tqdm bar on stderr, drawn only when stderr is a terminal and only once the work has
    run for PROGRESS_DELAY_S.  A background tick redraws it twice a second, so that its
    elapsed time moves during one long step (a single fit, a large render)."""

    def __init__(self, total: int | None, desc: str, unit: str = "it"):
        from tqdm import tqdm

        # miniters=0: every update(0) of the tick may redraw (tqdm otherwise raises miniters
        # from the update rate and the tick stops drawing).
        self._bar = tqdm(total=total, desc=desc, unit=unit, delay=PROGRESS_DELAY_S, miniters=0, leave=False,
                         file=sys.stderr, disable=None, dynamic_ncols=True,
                         bar_format=None if total else "{desc}: {elapsed}")
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._tick = threading.Thread(target=self._run, daemon=True)
        if not self._bar.disable:
            self._tick.start()

    def _run(self) -> None:
        while not self._stop.wait(0.5):
            with self._lock:
                self._bar.update(0)

    def __enter__(self) -> "_Progress":
        return self

    def __exit__(self, *exc_info) -> None:
        self._stop.set()
        if self._tick.is_alive():
            self._tick.join()
        self._bar.close()

    @property
    def shown(self) -> bool:
        return not self._bar.disable

    def update(self, n: int = 1) -> None:
        with self._lock:
            self._bar.update(n)

    def advance_to(self, n: int) -> None:
        with self._lock:
            self._bar.update(n - self._bar.n)

    def describe(self, text: str) -> None:
        with self._lock:
            self._bar.set_description_str(text, refresh=False)

    def write(self, line: str) -> None:
        """A line on stderr that does not break the bar."""
        with self._lock:
            self._bar.write(line, file=sys.stderr)


def _load_weights(path: str):
    import numpy as np

    from .errors import InputFileError
    from .io.paths import check_input_file

    check_input_file(path, "a .npy array of weights")
    try:
        weights = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as exc:
        raise InputFileError(path, f"not a numpy .npy array ({exc})") from None
    if not isinstance(weights, np.ndarray) or weights.ndim != 1 or not np.issubdtype(weights.dtype, np.number):
        shown = f"{weights.dtype} {weights.shape}" if isinstance(weights, np.ndarray) else "an .npz archive"
        raise InputFileError(path, f"weights must be a 1-D numeric .npy array, one per sample; got {shown}")
    return weights


def _fit_options(args) -> dict:
    """fit()'s keyword arguments from the shared options; names are checked here, before any
    file is read, so that a misspelt one is one error and not one per file."""
    from .fit import get_metric
    from .fit.solve import get_solver

    get_metric(args.loss)
    get_solver(args.solver)
    return {"loss": args.loss, "solver": args.solver, "preset": args.preset, "max_steps": args.max_steps,
            "seed": args.seed, "cut_angle": args.cut_angle, "n_starts": args.n_starts, "energy": args.energy,
            "weights": _load_weights(args.weights) if args.weights else None}


def _expand_inputs(patterns: list[str]) -> tuple[list[str], list[str]]:
    """(paths, patterns that matched nothing).  A pattern that is not an existing path is
    expanded as a glob: for quoted patterns, and shells that pass unmatched ones through."""
    import glob

    paths, unmatched = [], []
    for pattern in patterns:
        if os.path.exists(pattern) or not any(c in pattern for c in "*?["):
            paths.append(pattern)
        else:
            matches = sorted(glob.glob(pattern))
            paths.extend(matches)
            if not matches:
                unmatched.append(pattern)
    return paths, unmatched


def _cmd_fit(args) -> int:
    from .errors import FitbrdfError
    from .fit.init import import_scale_solver_ahead
    from .models import parse_spec

    import_scale_solver_ahead()  # beside reading the file, and the fit's first programs
    paths, unmatched = _expand_inputs(args.files)
    parse_spec(args.model)
    options = _fit_options(args)
    if args.scene and (len(paths) + len(unmatched) != 1 or args.table or args.distributed):
        raise FitbrdfError("--scene weights the fit of one FILE; for several files run fit once per file")
    if not args.distributed and (args.coordinator or args.num_processes or args.process_id is not None):
        raise FitbrdfError("--coordinator, --num-processes and --process-id go with --distributed")
    if args.distributed:
        _join_processes(args)
    elif len(paths) + len(unmatched) == 1 and not args.table:
        if unmatched:
            raise FitbrdfError(f"{unmatched[0]}: no file matches")
        return _fit_one(args, paths[0], options)
    return _fit_batch(args, paths, unmatched, options)


def _fit_one(args, path: str, options: dict) -> int:
    from .fit import fit
    from .io import write_result_hdf5

    if args.out:
        _refuse_overwrite(args.out, [path] + [p for p in (args.weights, args.scene) if p], args.force)
    scene = _load_scene(args.scene) if args.scene else None
    samples = _read_beside_warm_up(path, args.model)
    if scene is not None:
        from .scene import scene_weights

        weights = scene_weights(scene, samples)
        user_weights = options["weights"]
        _check_weights(user_weights, samples, args.weights)
        options = {**options, "weights": weights.weights if user_weights is None else weights.weights * user_weights}
    with _Progress(None, f"fitting {os.path.basename(path)}"):
        result = fit(samples, args.model, **options)
    payload = result.to_dict()
    if scene is not None:
        from .select import scene_fit_report

        payload["scene"] = scene_fit_report(result, samples, scene, weights, _data_render(path, samples),
                                            weights=user_weights)
    if args.out:
        if args.out.endswith((".h5", ".hdf5")):
            write_result_hdf5(args.out, payload)
        else:
            _write_json(args.out, payload)
    print(_json_text(payload) if args.json else result.summary())
    if scene is not None and not args.json:
        _print_scene_report(payload["scene"])
    if not result.converged:
        print(f"fitbrdf: warning: the solver stopped with status {result.status}", file=sys.stderr)
        return EXIT_NOT_CONVERGED
    return EXIT_OK


def _read_beside_warm_up(path: str, model: str):
    """read_samples(path), while a thread starts a fit of `model` on three channels, as a
    MERL file's and most sample files' are (`fitbrdf.fit.solve.warm_up`): reading and
    checking a MERL file is numpy's work, which releases the GIL, and a fresh process with
    its compilation cache filled spent 0.7-1.1 s reading and then 0.4-0.8 s starting the fit
    (2-core CPU, a slow hour); side by side, 1.05-1.24 s against 1.29-1.54 s.  A file of other
    channels only loses the guess; a bad file's error does not wait for the thread."""
    from .fit.solve import warm_up
    from .io import read_samples

    warming = threading.Thread(target=_quietly, args=(warm_up, model, 3), name="fitbrdf-warm-up", daemon=True)
    warming.start()
    samples = read_samples(path)
    warming.join()
    return samples


def _quietly(function, *args) -> None:
    """function(*args), its errors dropped: the fit repeats the work and reports them."""
    try:
        function(*args)
    except Exception:  # noqa: BLE001
        pass


def _load_scene(path: str):
    from .scene import load_scene

    return load_scene(path)


def _check_weights(weights, samples, path) -> None:
    from .errors import InputFileError

    if weights is not None and weights.shape != (samples.n,):
        raise InputFileError(path, f"has {weights.shape[0]} weights, the data {samples.n} samples")


def _data_render(path: str, samples):
    """What renders the data: a MERL file bin by bin (as `render --data`), else the nearest sample."""
    from .io import read_merl
    from .scene import nearest_sample_lookup

    return read_merl(path) if samples.attrs.get("format") == "merl" else nearest_sample_lookup(samples)


def _print_scene_report(report: dict) -> None:
    from .tables import format_value, text_table

    print(f"scene    {report['source']} ({report['kind']}): {100 * report['covered']:.1f}% of its light on data "
          f"within the kernel ({report['kernel_deg']:g} deg), floor {report['floor']:g}")
    print(text_table(["metric", "scene", "uniform"],
                     [[m, format_value(report["metrics_scene"][m]), format_value(report["metrics_uniform"][m])]
                      for m in report["metrics_scene"]]))
    de = report["delta_e_2000"]
    print(f"CIEDE2000 of the scene, data against fit: mean {de['mean']:.3g}, p95 {de['p95']:.3g}, "
          f"max {de['max']:.3g} ({de['pixels']} pixels)")


def _join_processes(args) -> None:
    """jax.distributed.initialize, from the options or the cluster's environment."""
    import jax

    from .errors import FitbrdfError

    try:
        jax.distributed.initialize(coordinator_address=args.coordinator, num_processes=args.num_processes,
                                   process_id=args.process_id)
    except (ValueError, RuntimeError) as exc:
        message = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise FitbrdfError(f"--distributed: could not join the processes: {message}") from None


def _batch_devices(count: int | None) -> list:
    """The devices a batch fits on: `count` of them, else all.  JAX makes its CPU devices
    when it starts, from XLA_FLAGS, which is why this runs before any computation."""
    from .errors import FitbrdfError
    from .fit.batch import cpu_devices_flag

    if count is not None:
        flags = os.environ.get("XLA_FLAGS", "")
        if "xla_force_host_platform_device_count" not in flags:
            os.environ["XLA_FLAGS"] = f"{flags} {cpu_devices_flag(count)}".strip()
    import jax

    devices = jax.local_devices()
    if count is not None and count > len(devices):
        raise FitbrdfError(f"--devices {count}: this process has {len(devices)} {devices[0].platform} device(s)")
    return devices[:count] if count else devices


def _fit_batch(args, paths: list[str], unmatched: list[str], options: dict) -> int:
    import jax

    from .errors import FitbrdfError
    from .fit.batch import fit_files
    from .tables import check_path, failure_row, format_value, result_row, text_table, write_table

    n_files = len(paths) + len(unmatched)
    writer = jax.process_index() == 0 if args.distributed else True
    if args.out:
        raise FitbrdfError(f"--out holds the result of one file; for {n_files} files use --table FILE.csv or .h5")
    if args.table:
        check_path(args.table)
        _refuse_overwrite(args.table, paths + ([args.weights] if args.weights else []), args.force)
    devices = _batch_devices(args.devices)
    rows, bad, unconverged = [], [], []
    share = len(range(jax.process_index(), len(paths), jax.process_count()))
    with _Progress(share, f"fitting on {len(devices)} device{'s' if len(devices) > 1 else ''}", "file") as progress:
        def failed(file, message):
            rows.append(failure_row(message, file=file, model=args.model))
            bad.append(file)
            if writer:
                progress.write(f"fitbrdf: error: {message}")

        for pattern in unmatched:
            failed(pattern, f"{pattern}: no file matches")
        outcomes = fit_files(paths, args.model, devices=devices, workers_per_device=args.workers,
                             on_done=lambda outcome: progress.update(), **options)
        for outcome in outcomes:
            if outcome.result is None:
                failed(outcome.path, outcome.error)
                continue
            rows.append(result_row(outcome.result, file=outcome.path))
            if not outcome.converged:
                unconverged.append(outcome.path)
                if writer:
                    progress.write(f"fitbrdf: warning: {outcome.path}: the solver stopped with status "
                                   f"{outcome.result['status']}")
    code = EXIT_INPUT if bad else EXIT_NOT_CONVERGED if unconverged else EXIT_OK
    if not writer:
        return code
    if args.table:
        write_table(args.table, rows)
    if args.json:
        print(_json_text(rows))
    else:
        print(text_table(["file", "status", args.loss, "time (s)"],
                         [[r["file"], r["status"], format_value(r.get("loss_value")),
                           f"{r['time_s']:.3g}" if "time_s" in r else ""] for r in rows]))
        if args.table:
            print(f"wrote {args.table}: {len(rows)} rows")
    if bad:
        print(f"fitbrdf: {len(bad)} of {n_files} files failed: {', '.join(bad)}", file=sys.stderr)
    if unconverged:
        print(f"fitbrdf: {len(unconverged)} of {n_files} fits did not converge: {', '.join(unconverged)}",
              file=sys.stderr)
    return code


def _cmd_synth(args) -> int:
    from .errors import FitbrdfError
    from .io import MerlTable, write_samples_hdf5
    from .models import make_model
    from .synthetic import load_manifest, material_model, synthesize

    _refuse_overwrite(args.out, [], args.force)
    grid = args.grid
    if args.material is not None:
        materials = load_manifest(args.manifest)
        if args.material not in materials:
            raise FitbrdfError(f"{args.manifest}: no material {args.material!r}; it has {', '.join(materials)}")
        entry = materials[args.material]
        model = material_model(entry)
        grid = grid or tuple(entry["grid"])
        if args.param:
            raise FitbrdfError("--param goes with --model, not with --material")
    else:
        model = make_model(args.model, dict(args.param), n_channels=3)
    if args.out.endswith(".binary"):
        if args.grid:
            raise FitbrdfError(f"{args.out}: MERL files always have the 90,90,180 grid; --grid is for .h5")
        if args.noise:
            raise FitbrdfError("--noise is for .h5 output")
        import numpy as np

        MerlTable.from_function(lambda wi, wo: np.asarray(model(wi, wo))).write(args.out)
    elif args.out.endswith((".h5", ".hdf5")):
        samples = synthesize(model, grid or (90, 90, 180), source=os.path.basename(args.out),
                             noise=args.noise, seed=args.seed)
        write_samples_hdf5(args.out, samples)
    else:
        raise FitbrdfError(f"{args.out}: unknown output format; use .binary (MERL) or .h5")
    print(f"wrote {args.out} ({model.spec}: " + ", ".join(
        f"{k}={_fmt(v)}" for k, v in model.params().items()) + ")")
    return EXIT_OK


def _fmt(value) -> str:
    import numpy as np

    arr = np.atleast_1d(np.asarray(value, dtype=float))
    return ",".join(f"{v:.6g}" for v in arr)


def _cmd_info(args) -> int:
    from .io import read_samples
    from .reciprocity import reciprocity

    samples = read_samples(args.file)
    info = {
        "file": args.file,
        "format": samples.attrs.get("format", "fitbrdf-samples"),
        "grid": samples.attrs.get("grid"),
        "samples": samples.n,
        "valid": samples.n_valid,
        "valid_fraction": samples.n_valid / samples.n,
        "channels": list(samples.channels),
        "units": samples.units,
        "ranges": {c: list(r) for c, r in zip(samples.channels, samples.value_ranges())},
        "total_weight_sr2": float(samples.weight[samples.valid].sum()),
        "reciprocity": reciprocity(samples),
    }
    if args.json:
        print(_json_text(info))
        return EXIT_OK
    print(f"{args.file}: {info['format']}" + (f", grid {info['grid']}" if info["grid"] else ""))
    print(f"  samples {info['samples']}, valid {info['valid']} ({100 * info['valid_fraction']:.1f}%), "
          f"units {info['units']}, measure of valid samples {info['total_weight_sr2']:.4f} sr^2")
    for c, (lo, hi) in info["ranges"].items():
        print(f"  {c}: min {lo:.6g}  max {hi:.6g}")
    r = info["reciprocity"]
    if r["pairs"]:
        print(f"  reciprocity: {r['pairs']} pairs (wi, wo), (wo, wi) in {r['coordinates']} coordinates "
              f"({100 * r['paired_share']:.1f}% of samples); |a - b| / mean: median {r['median']:.3g}, "
              f"95% {r['p95']:.3g}, max {r['max']:.3g}")
    else:
        print(f"  reciprocity: {r['reason']}")
    return EXIT_OK


def _cmd_models(args) -> int:
    from .docs import model_rows
    from .tables import text_table

    rows = model_rows()
    if args.json:
        print(_json_text(rows))
        return EXIT_OK
    print(text_table(
        ["lobe", "parameters", "reciprocal", "energy conserving", "isotropic", "model and paper"],
        [[r["name"] + (f" ({', '.join(r['aliases'])})" if r["aliases"] else ""),
          ", ".join(p["name"] + ("[C]" if p["per_channel"] else "") for p in r["parameters"]),
          "yes" if r["reciprocal"] else "no", r["energy_conserving"] or "no", "yes" if r["isotropic"] else "no",
          r["reference"]] for r in rows],
        wrap=(0, 1, 3, 5)))
    print(f"\n{len(rows)} lobes; [C]: one value per colour channel.  Combine them with '+' "
          "(ggx+lambert, 2ggx+lambert); bounds and formulas: docs/models.md")
    return EXIT_OK


def _check_outputs(outputs: list[str | None], inputs: list[str | None], force: bool) -> None:
    from .errors import FitbrdfError

    named = [o for o in outputs if o]
    if len(set(map(os.path.abspath, named))) < len(named):
        raise FitbrdfError(f"{named[0]}: the outputs must be different files")
    for out in named:
        _refuse_overwrite(out, [i for i in inputs if i], force)


def _check_figure_path(path: str) -> None:
    from .errors import FitbrdfError
    from .plots import FORMATS

    if os.path.splitext(path)[1].lower() not in FORMATS:
        raise FitbrdfError(f"{path}: a figure is written as {', '.join(FORMATS)}")


def _cmd_compare(args) -> int:
    from .compare import compare_model
    from .errors import FitbrdfError
    from .io import read_samples
    from .models import parse_spec
    from .plots import speed_vs_error
    from .tables import check_path, format_value, text_table, write_table

    specs = [spec.strip() for spec in args.models.split(",") if spec.strip()]
    if not specs:
        raise FitbrdfError("--models needs at least one model spec, e.g. ggx+lambert,beckmann+lambert")
    for spec in specs:
        parse_spec(spec)
    options = _fit_options(args)
    _check_outputs([args.plot, args.table], [args.file, args.weights], args.force)
    if args.plot:
        _check_figure_path(args.plot)
    if args.table:
        check_path(args.table)
    samples = read_samples(args.file)
    comparisons = []
    with _Progress(len(specs), "comparing", "model") as progress:
        for spec in specs:
            progress.describe(f"fitting {spec}")
            comparisons.append(compare_model(samples, spec, **options))
            progress.update()
    rows = [c.row(file=args.file) for c in comparisons]
    if args.table:
        write_table(args.table, rows)
    if args.plot:
        speed_vs_error([c.speed_entry() for c in comparisons], error_label=f"{args.loss} error",
                       title=f"{os.path.basename(args.file)}: speed against error", path=args.plot)
    if args.json:
        print(_json_text(rows))
    else:
        metrics = [k.split(".", 1)[1] for k in rows[0] if k.startswith("metrics.")]
        loss = comparisons[0].result.loss
        print(text_table(
            ["model", "params", "status"] + [m + ("*" if m == loss else "") for m in metrics]
            + ["eval (ns/sample)", "fit (s)"],
            [[r["model"], str(r["n_params"]), r["status"]] + [format_value(r[f"metrics.{m}"]) for m in metrics]
             + [f"{1e9 * r['time_per_sample_s']:.3g}", f"{r['fit_time_s']:.3g}"] for r in rows]))
        print(f"* the metric minimised.  {args.file}: {samples.n_valid} valid samples; "
              "fit time includes JAX compilation")
        for path in (args.table, args.plot):
            if path:
                print(f"wrote {path}")
    unconverged = [c.result.spec for c in comparisons if not c.result.converged]
    if unconverged:
        print(f"fitbrdf: warning: did not converge: {', '.join(unconverged)}", file=sys.stderr)
        return EXIT_NOT_CONVERGED
    return EXIT_OK


def _read_result(path: str) -> tuple[dict, object]:
    """A result written by `fitbrdf fit --out` (JSON, or the HDF5 result schema) and its model."""
    from .errors import FitbrdfError, InputFileError
    from .io import HDF5_MAGIC, read_result_hdf5
    from .io.paths import check_input_file
    from .models import make_model

    check_input_file(path, "a fit result (.json or .h5, from fitbrdf fit --out)")
    with open(path, "rb") as file:
        content = file.read()
    if content.startswith(HDF5_MAGIC):
        result = read_result_hdf5(path)
    else:
        try:
            result = json.loads(content.decode("utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise InputFileError(path, f"not a fit result: invalid JSON ({exc})") from None
    if not isinstance(result, dict) or not isinstance(result.get("model"), str) \
            or not isinstance(result.get("params"), dict):
        raise InputFileError(path, "not a fit result: it needs 'model' and 'params' (fitbrdf fit --out writes one)")
    channels = result.get("channels") or ["R", "G", "B"]
    try:
        model = make_model(result["model"], result["params"], n_channels=len(channels))
    except FitbrdfError as exc:
        raise InputFileError(path, str(exc)) from None
    return result, model


def _read_data(path: str, model):
    """(samples, MerlTable or None): a MERL file is also kept as its table, which plots and
    renders look up bin by bin."""
    from .errors import InputFileError
    from .io import read_merl, read_samples

    samples = read_samples(path)
    if samples.n_channels != model.n_channels:
        raise InputFileError(path, f"has {samples.n_channels} channels, the fit {model.n_channels}")
    table = read_merl(path) if samples.attrs.get("format") == "merl" else None
    return samples, table


def _cmd_plot(args) -> int:
    from .errors import FitbrdfError
    from .plots import half_diff_slices, lobe_3d, polar_lobes, residual_map
    from .render import nearest_sample_brdf

    _check_outputs([args.out], [args.result, args.data], args.force)
    _check_figure_path(args.out)
    if args.kind == "residuals" and not args.data:
        raise FitbrdfError("--kind residuals needs --data FILE: the residuals are the fit's against the data")
    if args.kind == "3d" and args.data:
        raise FitbrdfError("--kind 3d draws the fit alone; leave out --data, or use polar, slices or residuals")
    result, model = _read_result(args.result)
    samples, table = _read_data(args.data, model) if args.data else (None, None)
    # A MERL table is drawn as curves and images; scattered samples where they fall.
    measured = table if table is not None else samples
    title = f"{model.spec} fitted to {os.path.basename(result.get('source') or args.result)}"
    style = {"dpi": args.dpi, "path": args.out}
    if args.kind == "polar":
        angles = {"theta_i": tuple(args.theta_i)} if args.theta_i else {}
        polar_lobes(model, measured, title=f"{title}: ln(1 + f cos theta_i)", **angles, **style)
    elif args.kind == "3d":
        lobe_3d(model, args.theta_i[0] if args.theta_i else 45.0, title=title, **style)
    elif args.kind == "slices":
        if samples is None:
            panels = {"fit": model}
        elif table is not None:
            panels = {"data": table, "fit": model}
        else:
            panels = {"data (nearest sample)": nearest_sample_brdf(samples), "fit": model}
        half_diff_slices(panels, title=f"{title}: phi_d = 90 deg", **style)
    else:
        residual_map(model, measured, title=f"{title}: log residual", **style)
    drawn = {"out": args.out, "kind": args.kind, "model": model.spec, "result": args.result, "data": args.data}
    print(_json_text(drawn) if args.json else
          f"wrote {args.out} ({args.kind}: {model.spec}" + (f" against {args.data})" if args.data else ")"))
    return EXIT_OK


def _lobe_alpha(model) -> float | None:
    """The narrowest microfacet width of the fit, for the environment's lobe sampling."""
    import numpy as np

    widths = [float(np.min(v)) for name, v in model.params().items()
              if name.rsplit(".", 1)[-1] in ("alpha", "alpha_x", "alpha_y")]
    return min(1.0, max(min(widths), 1e-4)) if widths else None


def _cmd_render(args) -> int:
    import numpy as np

    from .errors import FitbrdfError
    from .render import (ConstantSky, DirectionalLight, GradientSky, Render, delta_e_2000, load_environment,
                         nearest_sample_brdf, render_sphere, save_png, sphere_normals)

    _check_outputs([args.out], [args.result, args.data, args.env], args.force)
    if os.path.splitext(args.out)[1].lower() != ".png":
        raise FitbrdfError(f"{args.out}: renders are written as .png")
    _, model = _read_result(args.result)
    shading = {}
    if args.env or args.sky:
        shading["environment"] = (load_environment(args.env) if args.env else
                                  ConstantSky(1.0) if args.sky == "constant" else GradientSky(1.0, 0.0))
        shading.update(n_samples=args.samples, lobe_alpha=_lobe_alpha(model))
    else:
        shading["lights"] = [DirectionalLight(d, irradiance=np.pi) for d in (args.light or [DEFAULT_LIGHT])]
    sources = []
    if args.data:
        samples, table = _read_data(args.data, model)
        sources.append(table if table is not None else nearest_sample_brdf(samples))
    sources.append(model)
    pixels = int(sphere_normals(args.size)[1].sum())
    renders = []
    with _Progress(pixels * len(sources), "rendering", "px") as progress:
        for k, brdf in enumerate(sources):
            renders.append(render_sphere(brdf, args.size, progress=lambda done, _, base=k * pixels:
                                         progress.advance_to(base + done), **shading))
    image = Render(np.concatenate([r.radiance for r in renders], axis=1),
                   np.concatenate([r.mask for r in renders], axis=1))
    save_png(args.out, image, args.exposure)
    report = {"out": args.out, "model": model.spec, "data": args.data, "width": image.mask.shape[1],
              "height": image.mask.shape[0]}
    if args.data:
        report["delta_e_2000"] = delta_e_2000(renders[0], renders[1], exposure=args.exposure)
    if args.json:
        print(_json_text(report))
        return EXIT_OK
    print(f"wrote {args.out} ({report['width']} x {report['height']}" + (": data, fit)" if args.data else ")"))
    if args.data:
        de = report["delta_e_2000"]
        print(f"CIEDE2000 data against fit: mean {de['mean']:.3g}, p95 {de['p95']:.3g}, max {de['max']:.3g}")
    return EXIT_OK


def _cmd_export(args) -> int:
    from .export import export

    _check_outputs([args.out], [args.result], args.force)
    result, _ = _read_result(args.result)
    exported = export(result, args.to)
    exported.write(args.out)
    if args.json:
        print(_json_text({"out": args.out, **exported.to_dict()}))
        return EXIT_OK
    error = exported.conversion_error
    print(f"wrote {args.out} ({args.to}, {exported.model})")
    measured = error.get("gltf_equivalent", error)
    if measured.get("measured") is False:
        print(f"conversion error not measured: {measured['reason']}")
    else:
        print(f"conversion error{' of the glTF mapping' if 'gltf_equivalent' in error else ''}: "
              f"relative_l2 {measured['relative_l2']:.4g}, log_rms {measured['log_rms']:.4g} "
              f"({'exact' if measured['exact'] else 'approximate'}; against {measured['against']})")
    for note in exported.notes:
        print(f"note: {note}")
    return EXIT_OK


MAX_ALBEDO_ANGLES = 1800


def _albedo_inputs(args):
    """(samples or None, (result, model) or None): FILE is a fit result (JSON, or an HDF5 file
    that holds one) or data; --fit adds a result to data."""
    from .errors import FitbrdfError
    from .io import read_samples

    fit = None
    if os.path.splitext(args.file)[1].lower() == ".json":
        fit = _read_result(args.file)
    elif os.path.splitext(args.file)[1].lower() in (".h5", ".hdf5"):
        try:
            fit = _read_result(args.file)
        except FitbrdfError:
            pass
    if fit is not None:
        if args.fit:
            raise FitbrdfError(f"{args.file} is a fit result; --fit goes with a data FILE (.binary or .h5 samples)")
        return None, fit
    samples = read_samples(args.file)
    if args.fit:
        fit = _read_result(args.fit)
        if fit[1].n_channels != samples.n_channels:
            raise FitbrdfError(f"{args.fit}: the fit has {fit[1].n_channels} channels, "
                               f"{args.file} {samples.n_channels}")
    return samples, fit


def _cmd_albedo(args) -> int:
    import numpy as np

    from .albedo import albedo_curve, tabulated_albedo
    from .errors import FitbrdfError
    from .plots import albedo_curves
    from .tables import text_table

    if args.angles > MAX_ALBEDO_ANGLES:
        raise FitbrdfError(f"--angles {args.angles}: at most {MAX_ALBEDO_ANGLES} bands")
    if not (math.isfinite(args.tol) and args.tol > 0):
        raise FitbrdfError(f"--tol must be a positive number, got {args.tol}")
    _check_outputs([args.plot], [args.file, args.fit], args.force)
    if args.plot:
        _check_figure_path(args.plot)
    samples, fit = _albedo_inputs(args)
    columns, report = [], {"file": args.file, "bands": args.angles}
    data = tabulated_albedo(samples, args.angles) if samples is not None else None
    curve = albedo_curve(fit[1], args.angles, tol=args.tol) if fit is not None else None
    theta = (curve or data).theta
    report["theta_deg"] = np.degrees(theta).tolist()
    plain = lambda a: [[None if np.isnan(v) else float(v) for v in row] for row in np.atleast_2d(a)]  # noqa: E731
    if data is not None:
        channels = list(samples.channels)
        columns += [(f"data {c}", data.value[:, k]) for k, c in enumerate(channels)]
        columns.append(("measured", 100.0 * data.coverage))
        report["data"] = {"albedo": plain(data.value), "measured_share": data.coverage.tolist(),
                          "bihemispherical": data.bihemispherical.tolist()}
    if curve is not None:
        result, model = fit
        channels = list(result.get("channels") or ["R", "G", "B"])
        columns += [(f"fit {c}", curve.value[:, k]) for k, c in enumerate(channels)]
        best = np.argmax(curve.value, axis=0)
        report["fit"] = {"result": args.fit or args.file, "model": model.spec, "tol": args.tol,
                         "albedo": plain(curve.value), "error": plain(curve.error),
                         "bihemispherical": curve.bihemispherical.tolist(),
                         "bihemispherical_error": curve.bihemispherical_error.tolist(),
                         "max": curve.value[best, np.arange(len(channels))].tolist(),
                         "max_theta_deg": np.degrees(theta[best]).tolist()}
    if args.plot:
        name = os.path.basename(args.file)
        if curve is not None:
            albedo_curves(theta, curve.value, data=None if data is None else data.value, channels=channels,
                          title=f"{name}: directional albedo", path=args.plot)
        else:
            albedo_curves(theta, data.value, channels=channels, labels=("data", "data"),
                          title=f"{name}: directional albedo", path=args.plot)
        report["plot"] = args.plot
    if args.json:
        print(_json_text(report))
        return EXIT_OK
    source = f"{args.file}: directional albedo rho_hd in {args.angles} bands of theta_o"
    if data is not None:
        source += f"; data tabulated from {samples.n_valid} valid samples"
    if curve is not None:
        source += f"; fit {fit[1].spec}" + (f" ({args.fit})" if args.fit else "") + f", tol {args.tol:g}"
    cell = lambda v, name: "-" if np.isnan(v) else f"{v:.1f}%" if name == "measured" else f"{v:.5f}"  # noqa: E731
    print(source)
    print(text_table(["theta_o"] + [name for name, _ in columns],
                     [[f"{np.degrees(t):.2f}"] + [cell(v[i], name) for name, v in columns]
                      for i, t in enumerate(theta)]))
    if data is not None:
        print("bi-hemispherical albedo, data: " + ", ".join(f"{c} {v:.5f}" for c, v in
                                                           zip(samples.channels, data.bihemispherical)))
    if curve is not None:
        print("bi-hemispherical albedo, fit:  " + ", ".join(
            f"{c} {v:.5f}" for c, v in zip(channels, curve.bihemispherical))
            + f" (error estimate {np.max(curve.bihemispherical_error):.1e})")
        print("largest directional albedo, fit: " + ", ".join(
            f"{c} {v:.5f} at {t:.2f} deg" for c, v, t in zip(channels, report["fit"]["max"],
                                                           report["fit"]["max_theta_deg"])))
    if args.plot:
        print(f"wrote {args.plot}")
    return EXIT_OK


def _cmd_select(args) -> int:
    from .errors import FitbrdfError
    from .fit import get_metric
    from .fit.solve import get_solver
    from .io import read_samples
    from .models import parse_spec
    from .select import DEFAULT_CANDIDATES, FEATURES, Budget, select
    from .tables import check_path, write_table

    budget = Budget.parse(args.budget)
    get_metric(args.metric)
    get_solver(args.solver)
    specs = [s.strip() for s in args.candidates.split(",") if s.strip()] if args.candidates else \
        list(DEFAULT_CANDIDATES)
    if not specs:
        raise FitbrdfError("--candidates needs at least one model spec, e.g. lambert,ggx+lambert")
    for spec in specs:
        parse_spec(spec)
    features = {"all": True, "none": False}.get(args.features.strip().lower())
    if features is None:
        features = [f.strip() for f in args.features.split(",") if f.strip()]
        unknown = [f for f in features if f not in FEATURES]
        if unknown:
            raise FitbrdfError(f"--features: unknown feature {unknown[0]!r}; features: {', '.join(FEATURES)}, "
                               "all, none")
    if args.out and os.path.splitext(args.out)[1].lower() != ".json":
        raise FitbrdfError(f"{args.out}: the selection is written as .json")
    if args.table:
        check_path(args.table)
    _check_outputs([args.out, args.table], [args.file, args.weights, args.scene], args.force)
    scene = _load_scene(args.scene) if args.scene else None
    user_weights = _load_weights(args.weights) if args.weights else None
    samples = read_samples(args.file)
    _check_weights(user_weights, samples, args.weights)
    options = {"preset": args.preset, "solver": args.solver, "max_steps": args.max_steps, "seed": args.seed,
               "n_starts": args.n_starts, "energy": args.energy}
    with _Progress(None, f"selecting for {os.path.basename(args.file)}") as progress:
        selection = select(samples, budget, args.metric, specs, scene=scene, stop_early=args.stop_early,
                           diagnose=features, data_brdf=_data_render(args.file, samples), weights=user_weights,
                           progress=lambda spec: progress.describe(f"fitting {spec}"), **options)
    report = {"file": args.file, **selection.to_dict()}
    if args.table:
        write_table(args.table, [_selection_row(args.file, row) for row in report["candidates"]])
    if args.out and selection.chosen is not None:
        _write_json(args.out, {**selection.chosen.result.to_dict(), "selection": report})
    if args.json:
        print(_json_text(report))
    else:
        _print_selection(args, report)
    chosen = selection.chosen
    if chosen is not None and not chosen.result.converged:
        print(f"fitbrdf: warning: the chosen fit stopped with status {chosen.result.status}", file=sys.stderr)
    if not selection.within_budget:
        print(f"fitbrdf: {report['notes'][-1]}", file=sys.stderr)
        return EXIT_OVER_BUDGET
    return EXIT_OK if chosen.result.converged else EXIT_NOT_CONVERGED


def _selection_row(file: str, row: dict) -> dict:
    """A flat table row of one candidate (fitbrdf.tables)."""
    flat = {"file": file, "model": row["model"], "role": row["role"], "n_params": row["n_params"],
            "time_per_sample_s": row["time_per_sample_s"], "status": row["status"],
            "within_budget": row["within_budget"], "bic": row["bic"], "aic": row["aic"],
            "fit_time_s": row["fit_time_s"]}
    flat.update({f"metrics.{k}": v for k, v in row["errors"].items()})
    flat.update({f"uniform.{k}": v for k, v in row["uniform_errors"].items()})
    return flat


def _print_selection(args, report: dict) -> None:
    from .tables import format_value, text_table

    metric, scene = report["metric"], report["scene"]
    rows = []
    for c in report["candidates"]:
        if not c["fitted"]:
            rows.append([c["model"], str(c["n_params"]), f"{1e9 * c['time_per_sample_s']:.3g}", "not fitted"]
                        + [""] * (4 if scene else 3))
            continue
        row = [c["model"] + (" (diagnosis)" if c["role"] == "diagnosis" else ""), str(c["n_params"]),
               f"{1e9 * c['time_per_sample_s']:.3g}", c["status"], format_value(c["error"])]
        if scene:
            row.append(format_value(c["uniform_errors"][metric]))
        row += [f"{c['bic']:.6g}" if c["bic"] is not None else "", "yes" if c["within_budget"] else "no"]
        rows.append(row)
    print(f"{args.file}: {metric} error budget {report['budget']:.4g} ({report['budget_given']}); "
          "candidates in cost order")
    print(text_table(["model", "params", "eval (ns/sample)", "status", f"{metric} " + ("scene" if scene else "error")]
                     + (["uniform"] if scene else []) + ["BIC", "within"], rows))
    if report["chosen"]:
        print(f"chosen: {report['chosen']}" + ("" if report["within_budget"] else " (outside the budget)"))
    for note in report["notes"]:
        print(f"note: {note}")
    for name, feature in report["features"].items():
        if feature["needed"] is None:
            print(f"feature {name}: {feature['reason']}")
        else:
            gain = feature["relative_gain"]
            print(f"feature {name}: {'needed' if feature['needed'] else 'not needed'} "
                  f"({feature['without']} {feature['error_without']:.4g} -> {feature['with']} "
                  f"{feature['error_with']:.4g}, {100 * abs(gain):.1f}% {'lower' if gain >= 0 else 'higher'}, "
                  f"delta BIC {feature['delta_bic']:.4g})")
    if scene:
        print(f"scene: {scene['source']} ({scene['kind']}): {100 * scene['covered']:.1f}% of its light on data "
              f"within the kernel ({scene['kernel_deg']:g} deg), floor {scene['floor']:g}")
    de = report["perceptual"]
    if de:
        print(f"CIEDE2000 of the {'scene' if scene else 'default render'}, data against {report['chosen']}: "
              f"mean {de['mean']:.3g}, p95 {de['p95']:.3g}, max {de['max']:.3g}")
    for path in (args.table, args.out if report["chosen"] else None):
        if path:
            print(f"wrote {path}")


COMMANDS = {"fit": _cmd_fit, "synth": _cmd_synth, "info": _cmd_info, "models": _cmd_models,
            "compare": _cmd_compare, "plot": _cmd_plot, "render": _cmd_render, "export": _cmd_export,
            "albedo": _cmd_albedo, "select": _cmd_select}


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from .allocator import keep_freed_memory

    keep_freed_memory()
    import jax

    # Fits and synthetic files are computed in float64: parameters are recovered to 1e-3
    # and files reproduce bit for bit.
    jax.config.update("jax_enable_x64", True)
    from .cache import enable_compilation_cache
    from .errors import FitbrdfError

    enable_compilation_cache()

    try:
        code = COMMANDS[args.command](args)
        sys.stdout.flush()  # here, so that a closed pipe is met inside the try
        return code
    except FitbrdfError as exc:
        print(f"fitbrdf: error: {exc}", file=sys.stderr)
        return EXIT_INPUT
    except BrokenPipeError:
        # Python would report the closed pipe again when it flushes stdout at exit.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return EXIT_PIPE
    except OSError as exc:  # e.g. an output folder that does not exist or is read-only
        print(f"fitbrdf: error: {exc.filename or ''}: {exc.strerror or exc}", file=sys.stderr)
        return EXIT_INPUT
    except KeyboardInterrupt:
        print("fitbrdf: interrupted", file=sys.stderr)
        return 130


def run() -> None:
    """The console command: main(), its exit handlers, and then the process ends at once.
    Python's own teardown of a fit's process (its modules, JAX's backend and the arrays of a
    MERL file) took 0.5 s after everything was written; nothing the command made waits for
    it (outputs are written and closed by then, the pools' threads are idle)."""
    import atexit

    code = main()
    try:
        sys.stdout.flush()
        sys.stderr.flush()
    except (BrokenPipeError, ValueError):
        code = code or EXIT_PIPE
    atexit._run_exitfuncs()
    os._exit(code)


if __name__ == "__main__":
    run()
