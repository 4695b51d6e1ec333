"""fitbrdf against the fit users write by hand: scipy.optimize.least_squares, same data, model
and metric, timed in the same run.

    python benchmarks/scipy_baseline.py [--material plastic | --real nielsen/paintedmetal]
                                        [--model ggx+lambert] [--grid full|N_H,N_D,N_PHI]
                                        [--presets default,fast]

The baseline is MINPACK Levenberg-Marquardt (method='lm') with its finite-difference
Jacobian, from the same generic start, on the same unconstrained parameters, minimising the
same residuals (the log metric under the sample measure).  Its residual function is fitbrdf's
model compiled with jax.jit, which is faster than the numpy a hand-written fit would use, so
the ratio is, if anything, in scipy's favour; its geometry is computed once, outside its
timing.  fitbrdf gets the samples as read, as `fitbrdf fit` does, and drops the invalid ones
itself; the baseline gets the valid ones.  fitbrdf is timed warm (best of --repeats after one
fit that compiles; the later fits reuse the geometry kept from it, as every later file of a
MERL grid does), the baseline once.  --real fits a measured material of
../shared/realdata written as a full MERL-format file (synthetic data without noise has a
loss of zero at the truth, which says little about "equal or better loss").
"""
import argparse
import os
import platform
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--material", default="plastic")
    parser.add_argument("--real", help="a material of ../shared/realdata, e.g. nielsen/paintedmetal (full grid)")
    parser.add_argument("--model", default="ggx+lambert")
    parser.add_argument("--grid", default="full", help="'full' (a MERL file) or N_H,N_D,N_PHI")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--presets", default="default,fast", help="fitbrdf presets timed, comma-separated")
    args = parser.parse_args()
    presets = [p.strip() for p in args.presets.split(",") if p.strip()]

    import jax

    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    import numpy as np
    import scipy
    import scipy.optimize

    sys.path.insert(0, ROOT)
    from fitbrdf import fit, make_model
    from fitbrdf.fit import Layout
    from fitbrdf.fit.losses import METRICS, residual_scale
    from fitbrdf.geometry import local_geometry
    from fitbrdf.io import MerlTable
    from fitbrdf.synthetic import load_manifest, material_model, synthesize

    if args.real:
        sys.path.insert(0, os.path.join(os.path.dirname(ROOT), "shared", "realdata"))
        import nbrdf
        from fitbrdf import read_samples

        with tempfile.TemporaryDirectory() as tmp:
            path = os.path.join(tmp, "real.binary")
            nbrdf.write_merl(nbrdf.load(os.path.join(os.path.dirname(ROOT), "shared", "realdata", args.real + ".h5")),
                             path)
            samples = read_samples(path)
    elif args.grid == "full":
        truth_model = material_model(load_manifest(os.path.join(ROOT, "data_synthetic", "manifest.json"))[args.material])
        table = MerlTable.from_function(lambda wi, wo: np.asarray(truth_model(wi, wo)))
        samples = table.to_samples()
    else:
        truth_model = material_model(load_manifest(os.path.join(ROOT, "data_synthetic", "manifest.json"))[args.material])
        samples = synthesize(truth_model, tuple(int(v) for v in args.grid.split(",")))
    valid = samples.only_valid()

    ours = {}
    for preset in presets:
        fit(samples, args.model, preset=preset)
        times = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            result = fit(samples, args.model, preset=preset)
            times.append(time.perf_counter() - t0)
        ours[preset] = (min(times), result)
    exact = fit(samples, args.model, preset="exact")

    start = make_model(args.model, n_channels=valid.n_channels)
    layout = Layout.of(start)
    metric = METRICS["log"]
    geometry = local_geometry(jnp.asarray(valid.wi), jnp.asarray(valid.wo))
    prepared = metric.prepare(jnp.asarray(valid.value), geometry.cos_i)
    scale = residual_scale(jnp.asarray(valid.weight), valid.n_channels)[:, None]

    @jax.jit
    def residuals(u):
        f = layout.to_model(u).eval(geometry)
        return (scale * metric.difference(f, prepared, geometry.cos_i)).ravel()

    u0 = np.asarray(layout.to_unconstrained(start))
    residuals(jnp.asarray(u0)).block_until_ready()
    t0 = time.perf_counter()
    baseline = scipy.optimize.least_squares(lambda u: np.asarray(residuals(jnp.asarray(u))), u0, method="lm")
    theirs = time.perf_counter() - t0
    their_loss = float(np.sqrt(np.sum(baseline.fun**2)))

    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, python {platform.python_version()}, "
          f"jax {jax.__version__}, scipy {scipy.__version__}")
    print(f"data: {args.real or args.material}, {valid.n} valid samples x {valid.n_channels} channels, model {args.model}, "
          "log metric")
    print(f"scipy least_squares lm (finite differences): {theirs:.2f} s, log error {their_loss:.10g}, "
          f"{baseline.nfev} evaluations, status {baseline.status}")
    print(f"fitbrdf exact preset: log error {exact.loss_value:.10g}")
    for preset, (seconds, result) in ours.items():
        print(f"fitbrdf preset {preset} (warm, best of {args.repeats}): {seconds:.3f} s, log error "
              f"{result.loss_value:.10g} ({preset} / exact - 1 = {result.loss_value / exact.loss_value - 1:.2e}), "
              f"status {result.status}; {theirs / seconds:.1f}x faster than scipy, loss ratio (scipy / fitbrdf) "
              f"{their_loss / max(result.loss_value, 1e-300):.6g}")


if __name__ == "__main__":
    main()
