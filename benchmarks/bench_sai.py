"""Benchmark of the SAI inverse mapping and matching, peers side by side in one
process.

1. One inverse mapping of a 5120-node SAI (dome level 4), thesis iteration against the
   optimistix least-squares solve (target under 10 s on 2 CPU cores), with the peak resident
   memory of the process after each (target under 2 GB).
2. All-pairs matching of 24 SAIs at level 4 (276 pairs, target under 60 s), and the
   coarse-to-fine search checked against the exhaustive score of every candidate on a few
   pairs.

The SAIs are the simplex angles of smooth random star-shaped surfaces on the dome's own
parametrisation (no fitting needed; ``--fits`` uses the level-4 fits of the real bunny and
Max Planck meshes for part 1 instead). Times exclude compilation (each peer is run once to
compile). Run: ``JAX_PLATFORMS=cpu python benchmarks/bench_sai.py [--fits] [--pairs N]``.
"""

from __future__ import annotations

import argparse
import resource
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from fowljax.core.dome import simplex_mesh  # noqa: E402
from fowljax.core.inverse import inverse_map  # noqa: E402
from fowljax.core.match import exhaustive_scores, match_sais  # noqa: E402
from fowljax.core.simplex import simplex_angles  # noqa: E402

LEVEL = 4


def peak_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def random_shapes(k: int, level: int, seed: int = 0) -> np.ndarray:
    """k smooth star-shaped surfaces r(s) = 1 + sum of random low-order terms, (k, n, 3)."""
    s = simplex_mesh(level).sphere
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(k):
        axes = rng.normal(size=(6, 3))
        axes /= np.linalg.norm(axes, axis=1, keepdims=True)
        r = 1.0 + sum(rng.uniform(0.05, 0.25) * (s @ a) ** rng.integers(1, 4) for a in axes)
        out.append(s * np.maximum(r, 0.3)[:, None] * rng.uniform(0.6, 1.4, 3))
    return np.stack(out)


def timed(fn, *args, **kw):
    jax.block_until_ready(fn(*args, **kw))  # compile
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn(*args, **kw))
    return out, time.perf_counter() - t0


def bench_inverse(targets):
    print("== inverse mapping, dome level 4 (5120 nodes), simplex angles alone ==")
    print(f"{'SAI':10s} {'method':14s} {'seconds':>8s} {'steps':>6s} {'result':>7s} "
          f"{'phi_rms':>9s} {'peak MB':>8s}")
    times = {}
    runs = (("thesis", dict(method="thesis")),
            ("lsq-dome", dict(method="least_squares", start="dome")),
            ("lsq-thesis", dict(method="least_squares", start="thesis")))
    for name, phi in targets:
        for label, kw in runs:
            sol, dt = timed(inverse_map, jnp.asarray(phi), LEVEL, **kw)
            times.setdefault(label, []).append(dt)
            print(f"{name:10s} {label:14s} {dt:8.2f} {int(sol.steps):6d} "
                  f"{int(sol.result):7d} {float(sol.phi_rms):9.2e} {peak_mb():8.0f}")
    for label in ("lsq-dome", "lsq-thesis"):
        print(f"{label} / thesis time: {np.mean(times[label]) / np.mean(times['thesis']):.1f}x"
              f" (mean {np.mean(times[label]):.1f} s; target under 10 s)")
    print("(thesis: 2000 steps; lsq-dome: 100 Gauss-Newton steps from the sphere; lsq-thesis: "
          "10 steps from the thesis iteration's result after 4000 steps)")


def bench_match(n_sais: int, n_check: int):
    print(f"== all-pairs matching, {n_sais} SAIs at level 4 ==")
    shapes = random_shapes(n_sais, LEVEL, seed=1)
    nb = jnp.asarray(simplex_mesh(LEVEL).neighbours)
    phis = np.stack([np.asarray(simplex_angles(jnp.asarray(x), nb).phi) for x in shapes])
    from fowljax.sai.reconstruct import match_all

    t0 = time.perf_counter()
    match_sais(phis[:24 if n_sais >= 24 else n_sais], phis[:24 if n_sais >= 24 else n_sais],
               LEVEL)  # candidate tables and compilation
    setup = time.perf_counter() - t0
    t0 = time.perf_counter()
    dist, _ = match_all(phis, LEVEL, batch=min(24, n_sais * (n_sais - 1) // 2))
    dt = time.perf_counter() - t0
    pairs = n_sais * (n_sais - 1) // 2
    print(f"setup (tables + compilation) {setup:.1f} s; {pairs} pairs in {dt:.1f} s "
          f"({1000 * dt / pairs:.0f} ms a pair); peak {peak_mb():.0f} MB")
    agree = 0
    t0 = time.perf_counter()
    for i in range(n_check):
        a, b = phis[i], phis[(i + 1) % n_sais]
        ex = np.asarray(exhaustive_scores(a, b, LEVEL))
        sol = match_sais(a, b, LEVEL)
        agree += int(int(sol.candidate) == int(ex.argmin()))
    if n_check:
        print(f"coarse-to-fine best candidate = exhaustive best on {agree}/{n_check} pairs "
              f"(exhaustive: {(time.perf_counter() - t0) / n_check:.1f} s a pair)")
    return dist


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--fits", action="store_true", help="use level-4 fits of the real meshes")
    ap.add_argument("--sais", type=int, default=24, help="SAIs for all-pairs matching")
    ap.add_argument("--check", type=int, default=2, help="pairs checked exhaustively")
    ap.add_argument("--skip-inverse", action="store_true")
    args = ap.parse_args()
    print(f"jax {jax.__version__}, {jax.devices()[0].platform}, float64; peak MB is the "
          f"process's maximum resident set so far")
    if not args.skip_inverse:
        if args.fits:
            from fowljax.config import data_dir, load_settings
            from fowljax.io import load_mesh
            from fowljax.sai import fit_sais

            d = data_dir() / "meshes"
            fits = fit_sais([("bunny", load_mesh(d / "libigl_bunny.off")),
                             ("max", load_mesh(d / "libigl_decimated-max.obj"))],
                            load_settings().sai)
            targets = [(f.name, f.phi) for f in fits]
        else:
            nb = jnp.asarray(simplex_mesh(LEVEL).neighbours)
            targets = [(f"shape{i}", np.asarray(simplex_angles(jnp.asarray(x), nb).phi))
                       for i, x in enumerate(random_shapes(1, LEVEL))]
        bench_inverse(targets)
    bench_match(args.sais, args.check)


if __name__ == "__main__":
    main()
