"""Least-squares B-spline profile fit (SPEC 2.3): fowljax.core.nurbs against scipy and geomdl.

    JAX_PLATFORMS=cpu python benchmarks/bench_nurbs.py [--repeat 10] [--geomdl-curves 24]

24 real profiles (~2000 ordered points each: the upper envelope of the mid-sagittal section of
24 finch skulls of the five-species cohort, built as in tests/test_nurbs.py), degree 5, 50
control points, end points fixed. Peers, run side by side in this process on the same curves:

- ``fit_nurbs_batch`` (one jitted ``vmap`` over the padded batch), float64 and float32;
  compilation timed separately, then the best of ``--repeat`` calls;
- scipy: a Python loop over the curves, each with numpy chord-length parameters and knots,
  ``BSpline.design_matrix`` (sparse) and the fixed-end normal equations solved by Cholesky
  (``scipy.linalg.cho_solve``); best of ``--repeat`` loops;
- geomdl: ``fitting.approximate_curve(points, 5, ctrlpts_size=50)`` in a loop (pure Python;
  one loop, over ``--geomdl-curves`` curves, scaled to 24).

For each: the RMS distance of the data to the curve at the data's parameters (mean over the
curves) and the largest control-point difference from the float64 JAX fit. Peak memory: the
process's peak resident set (``getrusage``), XLA's temporary buffer size for the compiled
batch fit, and tracemalloc's peak for one scipy loop and one geomdl curve.
"""

import argparse
import os
import resource
import time
import tracemalloc

os.environ["JAX_PLATFORMS"] = "cpu"

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402
import scipy.linalg  # noqa: E402
from scipy.interpolate import BSpline  # noqa: E402

from common import best_time, finch_profile  # noqa: E402

from fowljax.config import data_dir  # noqa: E402
from fowljax.core.nurbs import fit_nurbs_batch  # noqa: E402

DEGREE, N_CONTROL, N_CURVES = 5, 50, 24
SPECIES = ("C.flaveola", "E.campestris", "G.Fortis", "L.violacea", "T.Bicolor")


def scipy_fit(q, degree=DEGREE, n_control=N_CONTROL):
    """Fixed-end least squares (SPEC 2.3) with scipy's sparse design matrix: returns
    (params, knots, control)."""
    m = len(q)
    cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(q, axis=0), axis=1))])
    t = cum / cum[-1]
    n, p = n_control - 1, degree
    jc = np.arange(1, n - p + 1) * m
    i = jc // (n - p + 1)
    a = (jc - i * (n - p + 1)) / (n - p + 1)
    knots = np.concatenate([np.zeros(p + 1), (1 - a) * t[i - 1] + a * t[i], np.ones(p + 1)])
    basis = BSpline.design_matrix(t[1:-1], knots, p).tocsc()
    inner = basis[:, 1:-1]
    r = q[1:-1] - basis[:, [0]].toarray() * q[0] - basis[:, [n]].toarray() * q[-1]
    gram = (inner.T @ inner).toarray()
    ctrl = scipy.linalg.cho_solve(scipy.linalg.cho_factor(gram, lower=True), inner.T @ r)
    return t, knots, np.vstack([q[0], ctrl, q[-1]])


def rms_at_params(q, t, knots, control):
    fitted = BSpline(np.asarray(knots), np.asarray(control), DEGREE)(t)
    return float(np.sqrt(np.mean(np.sum((q - fitted) ** 2, axis=1))))


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeat", type=int, default=10)
    ap.add_argument("--geomdl-curves", type=int, default=N_CURVES)
    args = ap.parse_args()

    folder = data_dir() / "finch-skulls"
    files = sorted(f for f in folder.glob("*.stl") if f.name[:-5] in SPECIES)[:N_CURVES]
    curves = [finch_profile(f) for f in files]
    lengths = np.array([len(c) for c in curves])
    m = int(lengths.max())
    pts = np.zeros((len(curves), m, 2))
    mask = np.arange(m)[None, :] < lengths[:, None]
    for k, c in enumerate(curves):
        pts[k, : len(c)] = c
    print(f"{len(curves)} profiles from {folder}: {lengths.min()}-{lengths.max()} points "
          f"(padded to {m}), degree {DEGREE}, {N_CONTROL} control points; "
          f"{os.cpu_count()} CPUs, JAX {jax.__version__} on {jax.devices()[0].platform}")

    rows = {}

    # JAX, float64 and float32.
    for name, dtype in (("jax float64", np.float64), ("jax float32", np.float32)):
        x = pts.astype(dtype)
        t0 = time.perf_counter()
        compiled = fit_nurbs_batch.lower(x, mask, degree=DEGREE, n_control=N_CONTROL).compile()
        compile_s = time.perf_counter() - t0
        fit = jax.block_until_ready(compiled(x, mask))
        run_s = best_time(lambda: compiled(x, mask), args.repeat)
        mem = compiled.memory_analysis()
        temp = getattr(mem, "temp_size_in_bytes", float("nan")) if mem is not None else np.nan
        ok = int(np.sum(np.asarray(fit.result) == 0))
        rms = [rms_at_params(c, np.asarray(fit.params[k, : len(c)], np.float64),
                             np.asarray(fit.knots[k], np.float64),
                             np.asarray(fit.control[k], np.float64))
               for k, c in enumerate(curves)]
        rows[name] = dict(time=run_s, compile=compile_s, rms=np.mean(rms),
                          control=[np.asarray(fit.control[k], np.float64)
                                   for k in range(len(curves))],
                          note=f"compile {compile_s:.2f} s, XLA temp {temp / 2**20:.1f} MiB, "
                               f"{ok}/{len(curves)} successful, "
                               f"reported rms {float(np.mean(fit.residual_rms)):.3g}")
        if dtype == np.float64:
            jax_fit = fit
        print(f"  {name}: compile {compile_s:.2f} s, run {run_s * 1e3:.2f} ms")

    # scipy loop.
    def scipy_loop():
        return [scipy_fit(c) for c in curves]

    run_s = best_time(scipy_loop, args.repeat)
    out = scipy_loop()
    tracemalloc.start()
    scipy_loop()
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    rows["scipy loop"] = dict(time=run_s, rms=np.mean([rms_at_params(c, *o)
                                                       for c, o in zip(curves, out)]),
                              control=[o[2] for o in out],
                              note=f"tracemalloc peak {peak / 2**20:.1f} MiB")
    print(f"  scipy loop: {run_s * 1e3:.2f} ms")

    # geomdl loop.
    from geomdl import fitting

    n_geo = max(1, min(args.geomdl_curves, len(curves)))
    lists = [c.tolist() for c in curves[:n_geo]]
    t0 = time.perf_counter()
    geo = [fitting.approximate_curve(c, DEGREE, ctrlpts_size=N_CONTROL) for c in lists]
    run_s = (time.perf_counter() - t0) * len(curves) / n_geo
    tracemalloc.start()
    fitting.approximate_curve(lists[0], DEGREE, ctrlpts_size=N_CONTROL)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    rms = []
    for c, g in zip(curves, geo):
        cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(c, axis=0), axis=1))])
        rms.append(rms_at_params(c, cum / cum[-1], g.knotvector, g.ctrlpts))
    same = np.mean([rms_at_params(c, np.asarray(jax_fit.params[k, : len(c)]),
                                  np.asarray(jax_fit.knots[k]), np.asarray(jax_fit.control[k]))
                    for k, c in enumerate(curves[:n_geo])])
    rows["geomdl loop"] = dict(time=run_s, rms=np.mean(rms),
                               control=[np.asarray(g.ctrlpts) for g in geo],
                               note=(f"{n_geo} curves timed, scaled to {len(curves)}; rms on "
                                     f"those {n_geo} (jax f64 there: {same:.6f}); tracemalloc "
                                     f"peak {peak / 2**20:.1f} MiB per curve"))
    print(f"  geomdl loop: {run_s:.2f} s")

    ref = rows["jax float64"]
    print(f"\n{'peer':<13} {'time (24 curves)':>17} {'vs jax f64':>11} {'mean rms (mm)':>14} "
          f"{'max |dP| vs jax f64 (mm)':>25}  notes")
    for name, r in rows.items():
        dp = max(np.abs(a - b).max() for a, b in zip(r["control"], ref["control"]))
        print(f"{name:<13} {r['time'] * 1e3:>14.2f} ms {r['time'] / ref['time']:>10.1f}x "
              f"{r['rms']:>14.6f} {dp:>25.3g}  {r['note']}")
    print(f"\njax f64 is {rows['scipy loop']['time'] / ref['time']:.1f}x faster than the scipy "
          f"loop (target > 1) and {rows['geomdl loop']['time'] / ref['time']:.0f}x faster than "
          f"geomdl (target >= 100)")
    print(f"peak resident memory of this process: "
          f"{resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MiB")


if __name__ == "__main__":
    main()
