"""Reconstruction of fitted SAIs from their simplex angles alone (thesis 4.3.5; SPEC
3.5), with and without the final regularisation phase of the forward fit
(:func:`fowljax.core.deform.regularise`).

For the real bunny and Max Planck meshes and the first ``--skulls`` phantom cohort skulls:
fit at dome level 4 (the settings' method) with ``regularise_steps`` in ``--reg`` (0: the
thesis's plain fit) and the shape constraint's weight ``regularise_shape`` in ``--shape``
(0: the metric alone), then record

- the forward error: mean node-to-surface distance of the fitted nodes to the model (exact
  point-to-triangle, trimesh), % of the model's diagonal; the mean |e - 1/3| of the fit's
  metric parameters and the count of nodes with max |e - 1/3| > 0.2;
- for each inverse mapping (``thesis``: :func:`~fowljax.core.inverse.inverse_thesis`,
  ``--thesis-steps``; ``least_squares``: :func:`~fowljax.core.inverse.inverse_least_squares`,
  100 Gauss-Newton steps from the dome; ``least_squares_thesis``: 10 steps from the thesis
  iteration's result), from phi alone (metric 1/3): the reconstruction, moved onto the
  fitted nodes by the least-squares similarity (Umeyama), and two measures, both RMS in % of
  the fitted mesh's bounding-box diagonal: ``node`` (node to its own fitted node) and
  ``surface`` (node to the fitted simplex mesh's surface, its cells fanned into triangles);
  steps, result, wall time (compilation excluded).

With ``--reverse 0 8192`` the forward fit is run without and with the reverse (model ->
mesh) external force (:func:`~fowljax.core.deform.reverse_force`, that many model samples,
weight ``--reverse-weight``), and the coverage (model surface -> fitted mesh, mean and 95th
percentile, % of the diagonal; :func:`~fowljax.sai.fit_coverage`) is recorded too.
``--no-real`` leaves out the bunny and Max Planck head.

Writes ``OUT/reconstruction.csv``; prints the table. Run:
``JAX_PLATFORMS=cpu python experiments/reconstruction.py [--reg 0 1000] [--shape 0 0.3]
[--skulls 1] [--no-ls] [--reverse 0 8192] [--no-real]`` (a few minutes on 2 cores: each
least-squares solve from the dome takes ~35 s).
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import trimesh  # noqa: E402

from fowljax.config import data_dir, load_settings  # noqa: E402
from fowljax.core.dome import cell_triangles, simplex_mesh  # noqa: E402
from fowljax.core.inverse import inverse_map  # noqa: E402
from fowljax.io import load_mesh, write_csv  # noqa: E402
from fowljax.sai import fit_coverage, fit_sais  # noqa: E402

OUT = Path(__file__).parent / "out"
FIELDS = ["mesh", "regularise_steps", "regularise_shape", "reverse_samples", "forward_error_pct",
          "coverage_mean_pct", "coverage_p95_pct", "metric_dev", "irregular_nodes", "method",
          "node_rms_pct", "surface_rms_pct", "steps", "result", "seconds"]


def similarity_aligned(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """x moved onto y by the least-squares similarity (Umeyama 1991)."""
    mx, my = x.mean(0), y.mean(0)
    xc, yc = x - mx, y - my
    u, s, vt = np.linalg.svd(yc.T @ xc / len(x))
    d = np.ones(3)
    d[-1] = np.sign(np.linalg.det(u @ vt))
    r = u @ np.diag(d) @ vt
    return (s * d).sum() / (xc**2).sum(1).mean() * xc @ r.T + my


def surface_distances(vertices, triangles, points) -> np.ndarray:
    mesh = trimesh.Trimesh(vertices, triangles, process=False)
    return trimesh.proximity.closest_point(mesh, np.asarray(points))[1]


def reconstruction_errors(rec: np.ndarray, fitted: np.ndarray, level: int) -> tuple:
    """(node RMS %, surface RMS %) of ``rec`` aligned onto ``fitted`` (module docstring)."""
    a = similarity_aligned(rec, fitted)
    diag = np.linalg.norm(np.ptp(fitted, axis=0))
    node = np.sqrt(((a - fitted) ** 2).sum(1).mean())
    surf = surface_distances(fitted, cell_triangles(simplex_mesh(level).cells), a)
    return 100 * node / diag, 100 * np.sqrt((surf**2).mean()) / diag


def with_reverse(settings, samples: int, weight: float):
    """The SAI settings with the reverse-force keys (until fowljax.config has them)."""
    keys = {"reverse_samples": samples, "reverse_weight": weight}
    if all(hasattr(settings, k) for k in keys):
        return dataclasses.replace(settings, **keys)
    fields = [(k, type(v), dataclasses.field(default=v)) for k, v in keys.items()]
    cls = dataclasses.make_dataclass("SaiReverse", fields, bases=(type(settings),), frozen=True)
    return cls(**dataclasses.asdict(settings), **keys)


def models(n_skulls: int, real: bool = True):
    from fowljax.data.phantom import load_cohort_spec, phantom_skull, sample_skulls

    d = data_dir()
    out = [("bunny", load_mesh(d / "meshes" / "libigl_bunny.off")),
           ("max_planck", load_mesh(d / "meshes" / "libigl_decimated-max.obj"))] if real else []
    spec = load_cohort_spec()
    for k, (name, _, params, _, _) in enumerate(sample_skulls(spec)):
        if k >= n_skulls:
            break
        out.append((f"skull_{name}", phantom_skull(params, spec.voxel_size_mm)))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reg", type=int, nargs="+", default=[0, 1000])
    ap.add_argument("--shape", type=float, nargs="+",
                    default=[load_settings().sai.regularise_shape])
    ap.add_argument("--skulls", type=int, default=1)
    ap.add_argument("--thesis-steps", type=int, default=4000)
    ap.add_argument("--no-ls", action="store_true")
    ap.add_argument("--reverse", type=int, nargs="+", default=[0])
    ap.add_argument("--reverse-weight", type=float, default=1.0)
    ap.add_argument("--no-real", action="store_true")
    args = ap.parse_args()
    meshes = models(args.skulls, real=not args.no_real)
    tri = cell_triangles(simplex_mesh(load_settings().sai.dome_level).cells)
    methods = ["thesis"] + ([] if args.no_ls else ["least_squares", "least_squares_thesis"])
    rows = []
    for reg, shape, reverse in ((r, w, v) for r in args.reg for w in args.shape
                                for v in args.reverse):
        settings = dataclasses.replace(with_reverse(load_settings().sai, reverse,
                                                    args.reverse_weight), regularise_shape=shape)
        fits = fit_sais(meshes, settings, regularise_steps=reg)
        print(f"regularise_steps {reg}, regularise_shape {shape}, reverse_samples {reverse}: "
              f"fit {fits[0].seconds:.2f} s per specimen")
        for (name, mesh), fit in zip(meshes, fits):
            cov = fit_coverage(fit.positions, tri, mesh.vertices, mesh.triangles)
            dev = np.abs(fit.metric - 1 / 3)
            base = dict(mesh=name, regularise_steps=reg, regularise_shape=shape,
                        reverse_samples=reverse,
                        forward_error_pct=round(100 * cov.forward_mean, 4),
                        coverage_mean_pct=round(100 * cov.coverage_mean, 4),
                        coverage_p95_pct=round(100 * cov.coverage_p95, 4),
                        metric_dev=round(float(dev.mean()), 4),
                        irregular_nodes=int((dev.max(1) > 0.2).sum()))
            for method in methods:
                opts = {"thesis": dict(method="thesis", max_steps=args.thesis_steps),
                        "least_squares": dict(method="least_squares", max_steps=100),
                        "least_squares_thesis": dict(method="least_squares", start="thesis",
                                                     start_steps=args.thesis_steps)}[method]
                run = lambda: inverse_map(jnp.asarray(fit.phi), fit.level, **opts)  # noqa: E731
                jax.block_until_ready(run())  # compile
                t0 = time.perf_counter()
                sol = jax.block_until_ready(run())
                seconds = time.perf_counter() - t0
                node, surf = reconstruction_errors(np.asarray(sol.positions), fit.positions,
                                                   fit.level)
                row = {**base, "method": method, "node_rms_pct": round(node, 3),
                       "surface_rms_pct": round(surf, 3), "steps": int(sol.steps),
                       "result": int(sol.result), "seconds": round(seconds, 2)}
                rows.append(row)
                print(" ".join(f"{k}={v}" for k, v in row.items()), flush=True)
    OUT.mkdir(exist_ok=True)
    write_csv(OUT / "reconstruction.csv", rows, FIELDS)


if __name__ == "__main__":
    main()
