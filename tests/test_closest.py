"""Closest-point search (thesis 4.3.3, 4.7.2): nearest vertex, near sets, closest point on
triangles, against independent references (cKDTree, a Python BFS, trimesh) on real meshes."""

from collections import deque

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from fowljax.core.closest import (closest_point_on_faces, closest_point_on_triangle,
                                  morton_order, near_sets, nearest_vertex,
                                  nearest_vertex_bounded, nearest_vertex_local, spatial_order,
                                  vertex_faces)
from fowljax.io import load_mesh

# Jitted once: eager JAX compiles every primitive on its own, which is what costs time here.
nearest = jax.jit(nearest_vertex, static_argnames="chunk")
local = jax.jit(nearest_vertex_local)
bounded = jax.jit(nearest_vertex_bounded, static_argnames=("chunk", "block", "batch"))
on_faces = jax.jit(closest_point_on_faces)
MESHES = {"finch": ("finch-skulls", "G.FortisA.stl"), "bunny": ("meshes", "libigl_bunny.off")}


@pytest.fixture(scope="module")
def meshes(data_dir):
    return {k: load_mesh(data_dir / folder / name) for k, (folder, name) in MESHES.items()}


@pytest.fixture(scope="module")
def finch_cohort(data_dir):
    """Three finch skulls of different sizes."""
    names = ["G.FortisA.stl", "G.ScandensA.stl", "C.flaveolaA.stl"]
    return [load_mesh(data_dir / "finch-skulls" / n) for n in names]


def _queries(v, n, rng):
    """Points near the surface, inside the bounding box and on an enclosing sphere."""
    centre, size = v.mean(axis=0), np.ptp(v, axis=0).max()
    near = v[rng.integers(0, len(v), n)] + rng.normal(scale=0.01 * size, size=(n, 3))
    box = v.min(axis=0) + rng.random((n, 3)) * np.ptp(v, axis=0)
    u = rng.normal(size=(n, 3))
    sphere = centre + size * u / np.linalg.norm(u, axis=1, keepdims=True)
    return np.concatenate([near, box, sphere])


def _assert_nearest(q, v, index, sqdist, ref_index, ref_dist):
    """Same distances to 1e-12; same indices except on exact ties."""
    index, sqdist = np.asarray(index), np.asarray(sqdist)
    np.testing.assert_allclose(np.sqrt(sqdist), ref_dist, rtol=0, atol=1e-12)
    np.testing.assert_allclose(sqdist, np.sum((q - v[index]) ** 2, axis=1), rtol=1e-14)
    differ = index != ref_index
    np.testing.assert_allclose(np.linalg.norm(q[differ] - v[index[differ]], axis=1),
                               ref_dist[differ], rtol=0, atol=1e-12)
    assert differ.mean() < 1e-3


# ---------------------------------------------------------------------------------------
# nearest_vertex


@pytest.mark.parametrize("name", MESHES)
@pytest.mark.parametrize("chunk", [100, 512, 100_000])
def test_nearest_vertex_matches_kdtree(meshes, name, chunk):
    v = meshes[name].vertices
    q = _queries(v, 700, np.random.default_rng(0))
    ref_dist, ref_index = cKDTree(v).query(q)
    index, sqdist = nearest(q, v, chunk=chunk)
    assert index.dtype == jnp.int32 and sqdist.dtype == jnp.float64
    _assert_nearest(q, v, index, sqdist, ref_index, ref_dist)


def test_nearest_vertex_float32(meshes):
    v = meshes["finch"].vertices
    q = _queries(v, 500, np.random.default_rng(1))
    ref_dist, _ = cKDTree(v).query(q)
    index, sqdist = nearest(q.astype(np.float32), v.astype(np.float32))
    assert sqdist.dtype == jnp.float32
    np.testing.assert_allclose(np.sqrt(np.asarray(sqdist, np.float64)), ref_dist, rtol=1e-5,
                               atol=1e-5)


def test_masked_points_never_win(meshes):
    v = meshes["finch"].vertices
    rng = np.random.default_rng(2)
    q = _queries(v, 300, rng)
    keep = rng.random(len(v)) < 0.5
    # Padding right on top of the queries: the closest points of all, and all masked.
    points = np.concatenate([v, q + 1e-9])
    mask = np.concatenate([keep, np.zeros(len(q), bool)])
    index, sqdist = nearest(q, points, mask)
    assert np.all(mask[np.asarray(index)])
    ref_dist, ref_local = cKDTree(v[keep]).query(q)
    _assert_nearest(q, points, index, sqdist, np.flatnonzero(keep)[ref_local], ref_dist)


def test_no_real_point_gives_sentinel():
    q = np.random.default_rng(3).normal(size=(5, 3))
    index, sqdist = nearest(q, q[:3], np.zeros(3, bool))
    assert np.all(np.asarray(index) == 3) and np.all(np.isinf(np.asarray(sqdist)))


def test_nearest_vertex_vmap_over_padded_models(finch_cohort):
    rng = np.random.default_rng(4)
    m = max(mesh.n_vertices for mesh in finch_cohort)
    assert len({mesh.n_vertices for mesh in finch_cohort}) == 3
    points, mask = np.zeros((3, m, 3)), np.zeros((3, m), bool)
    queries = np.stack([_queries(mesh.vertices, 200, rng) for mesh in finch_cohort])
    for k, mesh in enumerate(finch_cohort):
        points[k, :mesh.n_vertices], mask[k, :mesh.n_vertices] = mesh.vertices, True
        points[k, mesh.n_vertices:] = queries[k, 0]  # padding where it would win
    index, sqdist = jax.jit(jax.vmap(nearest_vertex))(queries, points, mask)
    n0 = finch_cohort[0].n_vertices
    for k, mesh in enumerate(finch_cohort):
        i_k, d_k = nearest(queries[k], mesh.vertices)
        np.testing.assert_array_equal(index[k], i_k)
        np.testing.assert_allclose(sqdist[k], d_k, rtol=1e-14)
    # Many query sets against one model.
    index, sqdist = jax.jit(jax.vmap(nearest_vertex, (0, None)))(queries, points[0, :n0])
    for k in range(3):
        np.testing.assert_array_equal(index[k], nearest(queries[k], points[0, :n0])[0])


def test_nearest_vertex_gradient(meshes):
    v = meshes["bunny"].vertices
    q = _queries(v, 100, np.random.default_rng(5))
    grad_q, grad_v = jax.jit(jax.grad(lambda a, b: jnp.sum(nearest_vertex(a, b)[1]),
                                      (0, 1)))(q, v)
    index = np.asarray(nearest(q, v)[0])
    np.testing.assert_allclose(grad_q, 2 * (q - v[index]), rtol=1e-12, atol=1e-15)
    assert np.all(np.isfinite(grad_v))
    # A query on a vertex: zero distance, zero gradient.
    g = jax.jit(jax.grad(lambda a: jnp.sum(nearest_vertex(a, v)[1])))(v[:4])
    np.testing.assert_array_equal(g, 0.0)


def test_nearest_vertex_shape_errors():
    with pytest.raises(ValueError, match="must be"):
        nearest_vertex(np.zeros((4, 2)), np.zeros((5, 3)))
    with pytest.raises(ValueError, match="point_mask"):
        nearest_vertex(np.zeros((4, 3)), np.zeros((5, 3)), np.ones(4, bool))


# ---------------------------------------------------------------------------------------
# nearest_vertex_bounded, spatial_order, morton_order


def _numpy_morton_keys(x):
    """Morton keys by plain bit loops: 10 bits per axis of the box-normalised coordinates,
    axis a's bit b at bit 3 b + a."""
    lo, hi = x.min(axis=0), x.max(axis=0)
    cell = np.clip((x - lo) / np.where(hi > lo, hi - lo, 1.0) * 1023.0, 0, 1023).astype(int)
    keys = np.zeros(len(x), np.int64)
    for a in range(3):
        for b in range(10):
            keys |= ((cell[:, a] >> b) & 1) << (3 * b + a)
    return keys


def test_spatial_order_is_a_permutation_of_compact_leaves(meshes):
    v = meshes["bunny"].vertices
    order = spatial_order(v, 64)
    np.testing.assert_array_equal(np.sort(order), np.arange(len(v)))

    def mean_leaf_extent(o):
        runs = [v[o[i:i + 64]] for i in range(0, len(o), 64)]
        return np.mean([np.linalg.norm(np.ptp(r, axis=0)) for r in runs])

    random = np.random.default_rng(0).permutation(len(v))
    assert mean_leaf_extent(order) < 0.3 * mean_leaf_extent(random)
    assert len(spatial_order(v[:10], 64)) == 10 and len(spatial_order(np.zeros((0, 3)))) == 0
    with pytest.raises(ValueError, match="must be"):
        spatial_order(np.zeros((4, 2)))


def test_morton_order_sorts_by_interleaved_bits():
    x = np.random.default_rng(7).random((500, 3)) * [3.0, 1.0, 0.2]
    keys = _numpy_morton_keys(x)
    got = np.asarray(morton_order(jnp.asarray(x)))
    np.testing.assert_array_equal(np.sort(got), np.arange(500))
    assert np.all(np.diff(keys[got]) >= 0)


@pytest.mark.parametrize("name", MESHES)
@pytest.mark.parametrize("hints", ["true", "near", "random", "invalid"])
def test_bounded_search_matches_kdtree(meshes, name, hints):
    rng = np.random.default_rng(8)
    v = meshes[name].vertices
    v = v[spatial_order(v)]
    q = _queries(v, 300, rng)
    ref_dist, ref_index = cKDTree(v).query(q)
    hint = {"true": ref_index, "near": cKDTree(v).query(q + 0.01 * np.ptp(v))[1],
            "random": rng.integers(0, len(v), len(q)),
            "invalid": rng.choice([-1, len(v), 10 * len(v)], len(q))}[hints]
    index, sqdist = bounded(q, v, np.ones(len(v), bool), hint,
                            query_order=morton_order(jnp.asarray(q)))
    assert index.dtype == jnp.int32
    _assert_nearest(q, v, index, sqdist, ref_index, ref_dist)


def test_bounded_search_any_order_masks_and_sizes(meshes):
    # The answer does not depend on the point or query order (only the cost does), masked
    # points never win, and sizes that are no multiple of chunk, block or batch work.
    rng = np.random.default_rng(9)
    v = meshes["finch"].vertices[rng.permutation(meshes["finch"].n_vertices)][:4999]
    mask = rng.random(len(v)) > 0.3
    q = _queries(v, 211, rng)
    ref_dist, ref_index = cKDTree(v[mask]).query(q)
    ref_index = np.flatnonzero(mask)[ref_index]
    hint = rng.integers(0, len(v), len(q))
    for chunk, block, batch in [(64, 16, 128), (37, 5, 3), (5000, 300, 1)]:
        index, sqdist = bounded(q, v, mask, hint, query_order=jnp.asarray(rng.permutation(len(q))),
                                chunk=chunk, block=block, batch=batch)
        _assert_nearest(q, v, index, sqdist, ref_index, ref_dist)


def test_bounded_search_vmap_nan_and_no_point(finch_cohort):
    rng = np.random.default_rng(10)
    m = max(mesh.n_vertices for mesh in finch_cohort)
    points, mask = np.zeros((3, m, 3)), np.zeros((3, m), bool)
    queries = np.stack([_queries(mesh.vertices, 100, rng) for mesh in finch_cohort])
    for k, mesh in enumerate(finch_cohort):
        points[k, :mesh.n_vertices], mask[k, :mesh.n_vertices] = mesh.vertices, True
        points[k, mesh.n_vertices:] = queries[k, 0]  # padding where it would win
    hint = rng.integers(0, m, (3, len(queries[0])))
    index, sqdist = jax.jit(jax.vmap(nearest_vertex_bounded))(queries, points, mask, hint)
    for k, mesh in enumerate(finch_cohort):
        ref_dist, ref_index = cKDTree(mesh.vertices).query(queries[k])
        _assert_nearest(queries[k], points[k], index[k], sqdist[k], ref_index, ref_dist)
    q = queries[0].copy()
    q[3] = np.nan
    index, sqdist = bounded(q, points[0], mask[0], hint[0])
    assert int(index[3]) == m and np.isinf(sqdist[3]) and np.isfinite(sqdist[4:]).all()
    index, sqdist = bounded(q[:5], q[:3], np.zeros(3, bool), np.zeros(5, int))
    assert np.all(np.asarray(index) == 3) and np.all(np.isinf(np.asarray(sqdist)))


def test_bounded_search_gradient_and_errors(meshes):
    v = meshes["bunny"].vertices
    q = _queries(v, 50, np.random.default_rng(11))
    hint = np.zeros(len(q), int)
    g = jax.jit(jax.grad(lambda a: jnp.sum(nearest_vertex_bounded(a, v, np.ones(len(v), bool),
                                                                  hint)[1])))(q)
    index = np.asarray(bounded(q, v, np.ones(len(v), bool), hint)[0])
    np.testing.assert_allclose(g, 2 * (q - v[index]), rtol=1e-12, atol=1e-15)
    with pytest.raises(ValueError, match="must be"):
        nearest_vertex_bounded(np.zeros((4, 2)), v, np.ones(len(v), bool), np.zeros(4, int))
    with pytest.raises(ValueError, match="empty"):
        nearest_vertex_bounded(q, np.zeros((0, 3)), np.zeros(0, bool), hint)
    with pytest.raises(ValueError, match=">= 1"):
        nearest_vertex_bounded(q, v, np.ones(len(v), bool), hint, block=0)
    with pytest.raises(ValueError, match="query_order"):
        nearest_vertex_bounded(q, v, np.ones(len(v), bool), hint, query_order=np.arange(3))


# ---------------------------------------------------------------------------------------
# Near sets and vertex faces


def _bfs_sets(triangles, n, rings):
    """Per vertex, the vertices at graph distance 0, 1, ..., rings (plain Python BFS)."""
    adjacency = [set() for _ in range(n)]
    for a, b, c in triangles.tolist():
        for i, j in ((a, b), (b, c), (c, a)):
            adjacency[i].add(j)
            adjacency[j].add(i)
    out = []
    for s in range(n):
        depth, todo = {s: 0}, deque([s])
        while todo:
            u = todo.popleft()
            if depth[u] < rings:
                for w in adjacency[u]:
                    if w not in depth:
                        depth[w] = depth[u] + 1
                        todo.append(w)
        out.append(depth)
    return out


@pytest.mark.parametrize("rings", [0, 1, 2])
def test_near_sets_match_bfs(meshes, rings):
    mesh = meshes["finch"]
    n = mesh.n_vertices
    near = near_sets(mesh.triangles, n, rings=rings)
    ref = _bfs_sets(mesh.triangles, n, rings)
    sizes = np.array([len(d) for d in ref])
    np.testing.assert_array_equal(near.count, sizes)
    assert near.capacity == near.idx.shape[1] == int(np.ceil(1.25 * sizes.max()))
    assert near.idx.dtype == np.int32 and not near.overflow
    for s in range(n):
        row = near.idx[s]
        assert np.all(row[sizes[s]:] == n)
        members = row[:sizes[s]].tolist()
        assert set(members) == set(ref[s]) and members[0] == s
        assert members == sorted(members, key=lambda w: (ref[s][w], w))  # by ring, then index


def test_near_sets_padding_and_overflow(meshes):
    mesh = meshes["bunny"]
    n = mesh.n_vertices
    full = near_sets(mesh.triangles, n)
    padded = near_sets(mesh.triangles, n + 7, capacity=full.capacity)
    np.testing.assert_array_equal(np.where(padded.idx[:n] == n + 7, n, padded.idx[:n]), full.idx)
    assert np.all(padded.idx[n:, 0] == np.arange(n, n + 7)) and np.all(padded.count[n:] == 1)
    small = near_sets(mesh.triangles, n, capacity=int(full.count.max()) - 1)
    assert small.overflow and small.capacity == full.count.max() - 1
    np.testing.assert_array_equal(small.count, full.count)  # true sizes, for reallocation
    np.testing.assert_array_equal(small.idx, full.idx[:, :small.capacity])
    assert not near_sets(mesh.triangles, n, capacity=int(full.count.max())).overflow
    with pytest.raises(ValueError, match="indices"):
        near_sets(mesh.triangles, n - 1)


def test_vertex_faces(meshes):
    mesh = meshes["finch"]
    n, f = mesh.n_vertices, mesh.triangles
    faces = vertex_faces(f, n)
    ref = [[] for _ in range(n)]
    for k, tri in enumerate(f.tolist()):
        for i in tri:
            ref[i].append(k)
    for s in range(n):
        assert faces.idx[s, :faces.count[s]].tolist() == ref[s]
        assert np.all(faces.idx[s, faces.count[s]:] == len(f))
    assert not faces.overflow
    small = vertex_faces(f, n, capacity=int(faces.count.max()) - 1)
    assert small.overflow and np.array_equal(small.count, faces.count)


# ---------------------------------------------------------------------------------------
# nearest_vertex_local


def test_local_search_from_true_nearest_returns_it(meshes):
    mesh = meshes["finch"]
    v = mesh.vertices
    q = _queries(v, 500, np.random.default_rng(6))
    exact, exact_d = nearest(q, v)
    near = near_sets(mesh.triangles, len(v))
    index, sqdist = local(q, v, near.idx, exact)
    np.testing.assert_array_equal(index, exact)
    np.testing.assert_allclose(sqdist, exact_d, rtol=1e-14)


def test_local_search_from_wrong_start_is_best_in_set(meshes):
    mesh = meshes["bunny"]
    v = mesh.vertices
    rng = np.random.default_rng(7)
    q = _queries(v, 500, rng)
    near = near_sets(mesh.triangles, len(v))
    start = rng.integers(0, len(v), len(q))
    index, sqdist = local(q, v, near.idx, start)
    index = np.asarray(index)
    for i in range(len(q)):
        cand = near.idx[start[i], :near.count[start[i]]]
        d = np.sum((q[i] - v[cand]) ** 2, axis=1)
        assert index[i] in cand
        np.testing.assert_allclose(sqdist[i], d.min(), rtol=1e-14)
        assert d[cand.tolist().index(index[i])] == d.min()


def test_local_search_vmap_and_invalid_start(finch_cohort):
    rng = np.random.default_rng(8)
    m = max(mesh.n_vertices for mesh in finch_cohort)
    cap = max(near_sets(mesh.triangles, m).capacity for mesh in finch_cohort)
    points = np.zeros((3, m, 3))
    near, queries, start = [], [], []
    for k, mesh in enumerate(finch_cohort):
        points[k, :mesh.n_vertices] = mesh.vertices
        near.append(near_sets(mesh.triangles, m, capacity=cap).idx)
        queries.append(_queries(mesh.vertices, 100, rng))
        start.append(rng.integers(0, mesh.n_vertices, 300))
    near, queries, start = np.stack(near), np.stack(queries), np.stack(start)
    index, sqdist = jax.jit(jax.vmap(nearest_vertex_local))(queries, points, near, start)
    for k, mesh in enumerate(finch_cohort):
        own = near_sets(mesh.triangles, mesh.n_vertices)
        i_k, d_k = local(queries[k], mesh.vertices, own.idx, start[k])
        np.testing.assert_array_equal(index[k], i_k)
        np.testing.assert_allclose(sqdist[k], d_k, rtol=1e-14)
    v = finch_cohort[0].vertices
    own = near_sets(finch_cohort[0].triangles, len(v))
    index, sqdist = local(v[:3], v, own.idx, np.array([-1, len(v), 2]))
    np.testing.assert_array_equal(index, [len(v), len(v), 2])
    assert np.isinf(sqdist[:2]).all() and sqdist[2] == 0.0


# ---------------------------------------------------------------------------------------
# Closest point on triangles


def _trimesh_closest(v, f, q, block=20):
    """Reference: trimesh's point-triangle routine on every face, the nearest kept.
    (``trimesh.proximity.closest_point`` prunes candidates and misses the closest face for
    a few queries near the libigl bunny.)"""
    tri = v[f]
    out = []
    for i in range(0, len(q), block):
        qb = q[i:i + block]
        pts = trimesh.triangles.closest_point(np.tile(tri, (len(qb), 1, 1)),
                                              np.repeat(qb, len(f), axis=0))
        d = np.linalg.norm(pts - np.repeat(qb, len(f), axis=0), axis=1).reshape(len(qb), -1)
        k = np.argmin(d, axis=1)
        out.append((pts.reshape(len(qb), len(f), 3)[np.arange(len(qb)), k],
                    d[np.arange(len(qb)), k], k))
    return tuple(np.concatenate(x) for x in zip(*out))


def test_closest_point_on_faces_matches_trimesh(meshes):
    mesh = meshes["finch"]
    v, f = mesh.vertices, mesh.triangles
    rng = np.random.default_rng(9)
    q = _queries(v, 80, rng)
    ref_point, ref_dist, ref_face = _trimesh_closest(v, f, q)
    all_faces = np.broadcast_to(np.arange(len(f), dtype=np.int32), (60, len(f)))
    point, sqdist, face = (np.concatenate(x) for x in zip(
        *(on_faces(q[i:i + 60], v, f, all_faces) for i in range(0, len(q), 60))))
    np.testing.assert_allclose(np.sqrt(sqdist), ref_dist, rtol=0, atol=1e-9)
    np.testing.assert_allclose(sqdist, np.sum((q - point) ** 2, axis=1), rtol=1e-12)
    # Where the faces differ, they tie at a shared edge or vertex: the same point.
    np.testing.assert_allclose(point, ref_point, rtol=0, atol=1e-9)
    assert np.mean(face == ref_face) > 0.3
    # The point lies on its face: its own closest point there is itself.
    on_face = jax.jit(jax.vmap(closest_point_on_triangle))(point, *(v[f[face, i]]
                                                                    for i in range(3)))[1]
    np.testing.assert_allclose(on_face, 0.0, atol=1e-18)


def test_closest_point_on_faces_candidates_and_padding(meshes):
    mesh = meshes["bunny"]
    v, f = mesh.vertices, mesh.triangles
    rng = np.random.default_rng(10)
    q = _queries(v, 100, rng)
    faces = vertex_faces(f, len(v))
    index, vertex_d = nearest(q, v)
    cand = faces.idx[np.asarray(index)]
    point, sqdist, face = on_faces(q, v, f, cand)
    exact = _trimesh_closest(v, f, q)[1]
    assert np.all(np.sqrt(sqdist) >= exact - 1e-12) and np.all(sqdist <= vertex_d + 1e-18)
    assert np.all(np.asarray(face) < len(f))
    none = np.full((2, 4), len(f), dtype=np.int32)
    point, sqdist, face = on_faces(q[:2], v, f, none)
    np.testing.assert_array_equal(face, len(f))
    assert np.isinf(sqdist).all()
    np.testing.assert_array_equal(point, q[:2])


def _segment_closest(p, a, b):
    """Independent reference: closest point of segment [a, b] (or the point a if a == b)."""
    ab = b - a
    t = 0.0 if ab @ ab == 0 else np.clip((p - a) @ ab / (ab @ ab), 0.0, 1.0)
    return a + t * ab


DEGENERATE = {
    "point": np.array([[1.0, 2.0, 3.0]] * 3),
    "two equal": np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [2.0, 1.0, 0.5]]),
    "collinear": np.array([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0], [3.0, 3.0, 3.0]]),
    "collinear, middle last": np.array([[0.0, 0.0, 0.0], [3.0, 3.0, 3.0], [1.0, 1.0, 1.0]]),
}


@pytest.mark.parametrize("name", DEGENERATE)
def test_degenerate_triangles(name):
    a, b, c = DEGENERATE[name]
    rng = np.random.default_rng(11)
    p = np.concatenate([rng.normal(scale=3.0, size=(200, 3)), np.stack([a, b, c, (a + c) / 2])])
    point, sqdist = jax.jit(jax.vmap(closest_point_on_triangle, (0, None, None, None)))(
        p, a, b, c)
    # Longest side: the degenerate triangle is that segment.
    ends = max([(a, b), (b, c), (a, c)], key=lambda s: np.linalg.norm(s[1] - s[0]))
    ref = np.stack([_segment_closest(x, *ends) for x in p])
    np.testing.assert_allclose(point, ref, rtol=0, atol=1e-12)
    np.testing.assert_allclose(sqdist, np.sum((p - ref) ** 2, axis=1), rtol=1e-12, atol=1e-24)


def _grad_cases():
    a, b, c = np.array([0.0, 0.0, 0.0]), np.array([2.0, 0.0, 0.0]), np.array([0.5, 1.5, 0.0])
    centroid = (a + b + c) / 3
    up = np.array([0.0, 0.0, 0.7])
    proper = [a, b, c, (a + b) / 2, (b + c) / 2, 0.3 * a + 0.7 * c, centroid, centroid + up,
              a - up, (a + b) / 2 - np.array([0, 1.0, 0]), b + np.array([1.0, -1.0, 0.3])]
    cases = [(p, (a, b, c)) for p in proper]
    for tri in DEGENERATE.values():
        cases += [(p, tuple(tri)) for p in (tri[0], tri[2], (tri[0] + tri[2]) / 2,
                                            tri[0] + up, tri[2] + np.array([1.0, -2.0, 0.5]))]
    return cases


def test_closest_point_gradients_finite():
    cases = _grad_cases()
    p = np.stack([x for x, _ in cases])
    tri = [np.stack([t[i] for _, t in cases]) for i in range(3)]
    sq = lambda *args: closest_point_on_triangle(*args)[1]  # noqa: E731
    grads, (point, _) = jax.jit(lambda *args: (
        jax.vmap(jax.grad(sq, argnums=(0, 1, 2, 3)))(*args),
        jax.vmap(closest_point_on_triangle)(*args)))(p, *tri)
    for g in grads:
        assert np.all(np.isfinite(g))
    # d|p - x(p)|^2 / dp = 2 (p - x): zero on the triangle, exact off it.
    np.testing.assert_allclose(grads[0], 2 * (p - point), rtol=1e-12, atol=1e-12)
    # Through the candidate search as well.
    v = np.stack([tri[0][0], tri[1][0], tri[2][0]])
    f = np.array([[0, 1, 2], [0, 0, 0]])
    cand = np.tile([1, 0, 2], (len(p), 1))  # a point-like face, a proper one, padding
    g = jax.jit(jax.grad(lambda x: jnp.sum(closest_point_on_faces(x, v, f, cand)[1])))(p)
    assert np.all(np.isfinite(g))
