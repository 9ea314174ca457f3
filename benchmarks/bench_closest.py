"""Closest-point search: fowljax.core.closest against scipy's cKDTree, on real meshes.

    JAX_PLATFORMS=cpu python benchmarks/bench_closest.py [--repeat 5] [--float32]
        [--chunks 128,256,512,1024,2048] [--no-million]

5120 queries (random on a sphere enclosing the model, as the deformable surface starts)
against (a) the vertices of a finch skull (G.FortisA, 4314) and of the libigl bunny (3485),
(b) 60,000 and (c) 1,000,000 points sampled on the bunny's surface. For each: the jitted
``nearest_vertex`` (after warm-up, best of ``--repeat``) against cKDTree build + query and
query only (one thread), the ratio, and a check that both find the same distances. Peak
resident memory with 1M points, each in a fresh child process (VmHWM, the counter
``resource.getrusage`` reads): the data alone, then with the JAX search (compilation
included), then with cKDTree. Then, for 24 finch skulls padded to one size and 5120 queries
near each surface: the fast local search ``nearest_vertex_local`` (near sets of 1-2 rings)
for one skull and for all 24 (``vmap``), the exact search it is paired with, cKDTree for
reference, and how often the local search finds the exact nearest vertex. ``--chunks`` also
times ``nearest_vertex`` at each chunk size (how the default was chosen).
"""

import argparse
import os
import resource
import subprocess
import sys
import time

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from scipy.spatial import cKDTree  # noqa: E402

from common import best_time  # noqa: E402

from fowljax.config import data_dir  # noqa: E402
from fowljax.core.closest import (DEFAULT_CHUNK, near_sets, nearest_vertex,  # noqa: E402
                                  nearest_vertex_local)
from fowljax.io import load_mesh  # noqa: E402

N_QUERIES = 5120
BATCH = 24


def _sphere_queries(points, n, rng):
    centre = points.mean(axis=0)
    radius = 1.1 * np.linalg.norm(points - centre, axis=1).max()
    u = rng.normal(size=(n, 3))
    return centre + radius * u / np.linalg.norm(u, axis=1, keepdims=True)


def _surface_samples(mesh, n, rng):
    """``n`` points uniformly on the mesh surface (area-weighted faces, uniform barycentres)."""
    a, b, c = (mesh.vertices[mesh.triangles[:, i]] for i in range(3))
    area = np.linalg.norm(np.cross(b - a, c - a), axis=1)
    face = rng.choice(len(area), size=n, p=area / area.sum())
    r1, r2 = rng.random(n), rng.random(n)
    flip = r1 + r2 > 1
    r1, r2 = np.where(flip, 1 - r1, r1), np.where(flip, 1 - r2, r2)
    return a[face] + r1[:, None] * (b - a)[face] + r2[:, None] * (c - a)[face]


def _peak_rss_mib():
    """This process's peak resident memory. Linux's VmHWM where there is one: getrusage's
    ru_maxrss is the same high-water mark, but it carries the parent's over fork + exec."""
    try:
        with open("/proc/self/status") as f:
            return next(int(line.split()[1]) for line in f if line.startswith("VmHWM")) / 1024
    except (OSError, StopIteration):
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def _rss_child(dtype, what):
    """In a fresh process: peak RSS (MiB) after building 1M points and 5120 queries, then
    running ``what``: nothing, the jitted JAX search (compile included) or cKDTree."""
    rng = np.random.default_rng(2)
    bunny = load_mesh(data_dir() / "meshes" / "libigl_bunny.off")
    points = _surface_samples(bunny, 1_000_000, rng)
    queries = _sphere_queries(points, N_QUERIES, rng)
    if what == "jax":
        jax.block_until_ready(jax.jit(nearest_vertex)(jnp.asarray(queries, dtype),
                                                      jnp.asarray(points, dtype)))
    elif what == "kdtree":
        cKDTree(points).query(queries)
    print(f"{_peak_rss_mib():.0f}")


def _peak_rss(what, float32):
    cmd = [sys.executable, __file__, "--rss-child", what] + (["--float32"] if float32 else [])
    return float(subprocess.run(cmd, capture_output=True, text=True, check=True).stdout)


def _cases(root, rng):
    finch = load_mesh(root / "finch-skulls" / "G.FortisA.stl")
    bunny = load_mesh(root / "meshes" / "libigl_bunny.off")
    yield "finch skull vertices", finch.vertices
    yield "bunny vertices", bunny.vertices
    yield "bunny surface, 60k", _surface_samples(bunny, 60_000, rng)
    yield "bunny surface, 1M", _surface_samples(bunny, 1_000_000, rng)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=5, help="runs per timing (best kept)")
    parser.add_argument("--float32", action="store_true",
                        help="run the JAX searches in float32 (default float64)")
    parser.add_argument("--chunks", default="",
                        help="comma-separated chunk sizes to time nearest_vertex at")
    parser.add_argument("--no-million", action="store_true", help="skip the 1M-point case")
    parser.add_argument("--rss-child", choices=("none", "jax", "kdtree"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    jax.config.update("jax_enable_x64", not args.float32)
    dtype = jnp.float32 if args.float32 else jnp.float64
    if args.rss_child:
        return _rss_child(dtype, args.rss_child)
    root = data_dir()
    if not (root / "finch-skulls").is_dir():
        raise SystemExit(f"no data under {root}; set FOWLJAX_DATA")
    rng = np.random.default_rng(0)
    chunks = [int(c) for c in args.chunks.split(",") if c]
    print(f"{N_QUERIES} queries, {jnp.dtype(dtype).name}, chunk {DEFAULT_CHUNK}, "
          f"best of {args.repeat}, {jax.devices()[0].device_kind} x{os.cpu_count()} cores")
    print(f"{'model':24s} {'points':>9s} {'jax ms':>9s} {'kd b+q ms':>10s} {'kd q ms':>9s} "
          f"{'jax/(b+q)':>10s} {'jax/q':>7s}  max |d - d_kd|")
    search = jax.jit(nearest_vertex, static_argnames="chunk")
    for name, points in _cases(root, rng):
        if args.no_million and len(points) > 100_000:
            continue
        queries = _sphere_queries(points, N_QUERIES, rng)
        qj, pj = jnp.asarray(queries, dtype), jnp.asarray(points, dtype)
        repeat = args.repeat if len(points) < 100_000 else min(args.repeat, 3)
        _, sq = jax.block_until_ready(search(qj, pj))
        t_jax = best_time(lambda: search(qj, pj), repeat)
        t_build_query = best_time(lambda: cKDTree(points).query(queries), repeat)
        tree = cKDTree(points)
        t_query = best_time(lambda: tree.query(queries), repeat)
        d_kd, _ = tree.query(queries)
        err = np.abs(np.sqrt(np.asarray(sq, np.float64)) - d_kd).max()
        print(f"{name:24s} {len(points):9d} {1e3 * t_jax:9.1f} {1e3 * t_build_query:10.1f} "
              f"{1e3 * t_query:9.1f} {t_jax / t_build_query:10.1f} {t_jax / t_query:7.1f}  "
              f"{err:.1e}")
        for chunk in chunks:
            jax.block_until_ready(search(qj, pj, chunk=chunk))
            t = best_time(lambda: search(qj, pj, chunk=chunk), repeat)
            print(f"{'':24s}   chunk {chunk:5d}: {1e3 * t:9.1f} ms")

    if not args.no_million:
        base, ours, kd = (_peak_rss(w, args.float32) for w in ("none", "jax", "kdtree"))
        print(f"peak RSS with 1M points: data only {base:.0f} MiB; + JAX search {ours:.0f} MiB "
              f"({ours - base:+.0f}); + cKDTree {kd:.0f} MiB ({kd - base:+.0f})")

    _bench_local(root, dtype, args.repeat, rng)


def _bench_local(root, dtype, repeat, rng):
    files = sorted((root / "finch-skulls").glob("*.stl"))[:BATCH]
    meshes = [load_mesh(f) for f in files]
    m_pad = max(mesh.n_vertices for mesh in meshes)
    cap = max(near_sets(mesh.triangles, m_pad).capacity for mesh in meshes)
    t0 = time.perf_counter()
    near = [near_sets(mesh.triangles, m_pad, capacity=cap) for mesh in meshes]
    t_near = (time.perf_counter() - t0) / len(meshes)
    points = np.zeros((len(meshes), m_pad, 3))
    mask = np.zeros((len(meshes), m_pad), bool)
    for k, mesh in enumerate(meshes):
        points[k, :mesh.n_vertices], mask[k, :mesh.n_vertices] = mesh.vertices, True
    # Nodes near the surface that moved a little since the last step: the previous closest
    # vertices are those of the positions one step back (0.02 mm; skulls are ~30 mm long).
    queries = np.stack([mesh.vertices[rng.integers(0, mesh.n_vertices, N_QUERIES)]
                        + rng.normal(scale=0.05, size=(N_QUERIES, 3)) for mesh in meshes])
    before = queries + rng.normal(scale=0.02, size=queries.shape)
    pts, qs, qs_before = (jnp.asarray(x, dtype) for x in (points, queries, before))
    msk = jnp.asarray(mask)
    idx = jnp.asarray(np.stack([n.idx for n in near]))

    full = jax.jit(nearest_vertex)
    full_batch = jax.jit(jax.vmap(nearest_vertex))
    previous, _ = full_batch(qs_before, pts, msk)
    local = jax.jit(nearest_vertex_local)
    local_batch = jax.jit(jax.vmap(nearest_vertex_local))
    exact, _ = full_batch(qs, pts, msk)
    fast, _ = local_batch(qs, pts, idx, previous)
    jax.block_until_ready((full(qs[0], pts[0], msk[0]), local(qs[0], pts[0], idx[0], previous[0])))
    trees = [cKDTree(mesh.vertices) for mesh in meshes]
    rows = [
        ("nearest_vertex", 1, best_time(lambda: full(qs[0], pts[0], msk[0]), repeat)),
        ("nearest_vertex, vmap", len(meshes), best_time(lambda: full_batch(qs, pts, msk), repeat)),
        ("nearest_vertex_local", 1,
         best_time(lambda: local(qs[0], pts[0], idx[0], previous[0]), repeat)),
        ("nearest_vertex_local, vmap", len(meshes),
         best_time(lambda: local_batch(qs, pts, idx, previous), repeat)),
        ("cKDTree query, loop", len(meshes),
         best_time(lambda: [t.query(q) for t, q in zip(trees, queries)], repeat)),
        ("cKDTree build+query, loop", len(meshes),
         best_time(lambda: [cKDTree(m.vertices).query(q) for m, q in zip(meshes, queries)],
                   repeat)),
    ]
    print(f"\n{len(meshes)} finch skulls padded to {m_pad} vertices, near sets of capacity {cap} "
          f"(built in {1e3 * t_near:.0f} ms per skull); {N_QUERIES} queries near the surface")
    print(f"{'search':28s} {'models':>6s} {'ms':>9s} {'ms/model':>9s}")
    for name, count, t in rows:
        print(f"{name:28s} {count:6d} {1e3 * t:9.2f} {1e3 * t / count:9.2f}")
    print(f"local search = exact search for {100 * float(jnp.mean(fast == exact)):.2f} % of the "
          f"queries (previous closest vertex from 0.02 mm back)")


if __name__ == "__main__":
    main()
