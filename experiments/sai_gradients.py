"""Gradient-based SAI reconstruction (beyond the thesis): recover a shape given only
as a point cloud by gradient descent on its simplex angles, through the differentiable
least-squares inverse mapping (implicit differentiation of the optimistix solve), and compare
with the forward fit of the deformable surface (thesis 4.3.3).

Loss: symmetric chamfer distance (mean squared nearest-neighbour distance, both ways) between
the reconstructed nodes, rotated by a free rotation vector and similarity-normalised
(centroid 0, RMS radius 1), and the cloud normalised alike. Unknowns: the SAI phi (n) and
the rotation vector (3); Adam written out (optax is not a dependency). Starts: the dome's own
angles (a sphere) and the forward fit's angles.

The inverse solves are warm-started from the dome and inexact (60 Gauss-Newton steps), so
the implicit gradient is approximate and the loss is not monotone: the best iterate is
kept. Writes ``OUT/sai_gradients.png`` (cloud, forward fit, recovered shapes, loss curves) and
``OUT/sai_gradients.csv`` (loss per iteration for each start), prints a summary table.
Run: ``JAX_PLATFORMS=cpu python experiments/sai_gradients.py [--level 2] [--steps 40]``.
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

from fowljax.config import data_dir, load_settings  # noqa: E402
from fowljax.core.dome import cell_triangles, simplex_mesh  # noqa: E402
from fowljax.core.inverse import (LeastSquaresOptions, inverse_least_squares,  # noqa: E402
                                  multilevel_basis)
from fowljax.core.match import rotation_from_vector  # noqa: E402
from fowljax.core.simplex import simplex_angles  # noqa: E402
from fowljax.io import load_mesh, write_csv  # noqa: E402
from fowljax.io.files import write_bytes_atomic  # noqa: E402
from fowljax.data.mesh import Mesh  # noqa: E402
from fowljax.sai import fit_sais  # noqa: E402


def normalised(x):
    x = x - jnp.mean(x, axis=0)
    return x / jnp.sqrt(jnp.mean(jnp.sum(x * x, axis=1)))


def chamfer(a, b):
    d = jnp.sum((a[:, None] - b[None]) ** 2, axis=-1)
    return jnp.mean(jnp.min(d, axis=1)) + jnp.mean(jnp.min(d, axis=0))


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--mesh", default=str(data_dir() / "meshes" / "libigl_bunny.off"))
    ap.add_argument("--level", type=int, default=2)
    ap.add_argument("--points", type=int, default=1500)
    ap.add_argument("--steps", type=int, default=40)
    ap.add_argument("--lr", type=float, default=0.005)
    ap.add_argument("--out", default=str(Path(__file__).parent / "out"))
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    mesh = load_mesh(args.mesh)
    rng = np.random.default_rng(0)
    pick = rng.choice(mesh.n_vertices, min(args.points, mesh.n_vertices), replace=False)
    cloud = normalised(jnp.asarray(mesh.vertices[pick]))
    dome = simplex_mesh(args.level)
    nb, sphere = jnp.asarray(dome.neighbours), jnp.asarray(dome.sphere)
    basis = multilevel_basis(args.level)

    t0 = time.perf_counter()
    fit = fit_sais([("target", mesh)], dataclasses.replace(load_settings().sai,
                                                            dome_level=args.level))[0]
    t_fit = time.perf_counter() - t0
    fitted = normalised(jnp.asarray(fit.positions))

    def reconstruct(phi):
        return inverse_least_squares(phi, nb, sphere, basis, options=LeastSquaresOptions(
            cg_steps=200, max_steps=60, tolerance=1e-10)).positions

    def loss(params):
        phi, w = params
        p = reconstruct(phi) @ rotation_from_vector(w).T
        return chamfer(normalised(p), cloud)

    value_and_grad = jax.jit(jax.value_and_grad(loss))
    starts = {"sphere": simplex_angles(sphere, nb).phi, "forward fit": jnp.asarray(fit.phi)}
    rows, results = [], {}
    for label, phi0 in starts.items():
        # The reconstruction's orientation is free: start the rotation from the best of
        # a few, so the chamfer compares like with like.
        p0 = reconstruct(phi0)
        trials = [np.zeros(3)] + [rng.normal(size=3) * 2 for _ in range(15)]
        w0 = min(trials, key=lambda w: float(chamfer(
            normalised(p0 @ rotation_from_vector(jnp.asarray(w)).T), cloud)))
        params = (phi0, jnp.asarray(w0))
        m = jax.tree.map(jnp.zeros_like, params)
        v = jax.tree.map(jnp.zeros_like, params)
        b1, b2, eps = 0.9, 0.999, 1e-12
        history = []
        best = (np.inf, params)
        t0 = time.perf_counter()
        for k in range(args.steps):
            value, g = value_and_grad(params)
            history.append(float(value))
            best = min(best, (float(value), params), key=lambda b: b[0])
            rows.append({"start": label, "iteration": k, "chamfer": float(value)})
            m = jax.tree.map(lambda a, b: b1 * a + (1 - b1) * b, m, g)
            v = jax.tree.map(lambda a, b: b2 * a + (1 - b2) * b * b, v, g)
            params = jax.tree.map(
                lambda p, a, b: p - args.lr * (a / (1 - b1 ** (k + 1)))
                / (jnp.sqrt(b / (1 - b2 ** (k + 1))) + eps), params, m, v)
        final = float(loss(params))
        rows.append({"start": label, "iteration": args.steps, "chamfer": final})
        if best[0] < final:  # the solves are inexact, so the loss is not monotone: keep the best
            final, params = best
        p = normalised(reconstruct(params[0]) @ rotation_from_vector(params[1]).T)
        results[label] = (history + [final], np.asarray(p), time.perf_counter() - t0)

    write_csv(out / "sai_gradients.csv", rows, ["start", "iteration", "chamfer"])
    base = {"forward fit nodes": float(chamfer(fitted, cloud))}
    print(f"target {Path(args.mesh).name}, {cloud.shape[0]} points, dome level {args.level} "
          f"({dome.n_nodes} nodes); chamfer on shapes normalised to RMS radius 1")
    print(f"{'shape':34s} {'chamfer':>9s} {'seconds':>8s}")
    print(f"{'forward fit (deformable surface)':34s} {base['forward fit nodes']:9.5f} "
          f"{t_fit:8.1f}")
    for label, (hist, _, secs) in results.items():
        print(f"{'inverse of start: ' + label:34s} {hist[0]:9.5f}")
        print(f"{'gradient descent from ' + label:34s} {hist[-1]:9.5f} {secs:8.1f}")
    _figure(out / "sai_gradients.png", np.asarray(cloud), np.asarray(fitted), results,
            cell_triangles(dome.cells))


def _figure(path, cloud, fitted, results, faces):
    import io

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from fowljax.plot import draw_mesh

    n = 2 + len(results)
    fig = plt.figure(figsize=(4 * (n + 1), 4))
    ax = fig.add_subplot(1, n + 1, 1, projection="3d")
    ax.scatter(*cloud.T, s=1, c="k")
    ax.set_title("target point cloud")
    ax = fig.add_subplot(1, n + 1, 2)
    draw_mesh(ax, Mesh(fitted, faces), "oblique", title="forward fit")
    for k, (label, (_, p, _)) in enumerate(results.items()):
        ax = fig.add_subplot(1, n + 1, 3 + k)
        draw_mesh(ax, Mesh(p, faces), "oblique", title=f"gradient descent from {label}")
    ax = fig.add_subplot(1, n + 1, n + 1)
    for label, (hist, _, _) in results.items():
        ax.semilogy(hist, label=label)
    ax.set_xlabel("Adam iteration")
    ax.set_ylabel("chamfer distance")
    ax.legend()
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=70)
    plt.close(fig)
    write_bytes_atomic(path, buffer.getvalue())


if __name__ == "__main__":
    main()
