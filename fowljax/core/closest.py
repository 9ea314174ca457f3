"""Closest model points for the deformable surface's external force (thesis 4.3.3, 4.7.2).

The external force (eq. 4.3) pulls each node P towards M, the closest point of the model.
Three searches, all pure JAX (jit, vmap over a padded batch of specimens, grad):

- :func:`nearest_vertex`: exact nearest model vertex, by brute force in chunks of model points
  (memory O(n x chunk), never O(n x m)); the thesis's "conventional" search (4.3.3, a k-d
  tree there).
- :func:`nearest_vertex_bounded`: the same exact answer, given a hint per query (any model
  vertex, e.g. the previous closest): only the model's chunks that lie within the hint's
  distance are searched. With the model's points in a spatially coherent order
  (:func:`spatial_order`, host) that is a few percent of them; the deformable surface's
  periodic full search runs so.
- :func:`nearest_vertex_local`: the thesis's fast search (4.7.2): each node looks only at the
  previous closest vertex and its near set, the vertices one or two edges away
  (:func:`near_sets`, built once on the host), with a full search every 100 steps.
- :func:`closest_point_on_faces`: beyond the thesis, the closest point on the model's
  triangles among a few candidate faces per node (:func:`vertex_faces` of the nearest
  vertex), by :func:`closest_point_on_triangle`.

Fixed-capacity sets follow jax-md's neighbour lists: built on the host with numpy, capacity
ceil(1.25 x the largest set), padded with the out-of-range index (V vertices or F faces),
masked with ``idx < V``, and an ``overflow`` flag the caller checks (``count`` holds the true
sizes, so it can rebuild with ``capacity=count.max()``). Indices are int32; a query with no
valid candidate gets the out-of-range index and an infinite squared distance.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float, Int

__all__ = ["NearSets", "VertexFaces", "near_sets", "vertex_faces", "spatial_order",
           "nearest_vertex", "nearest_vertex_bounded", "morton_order", "nearest_vertex_local",
           "nearest_in_near_sets", "with_sentinel", "closest_point_on_triangle",
           "closest_point_on_faces", "DEFAULT_CHUNK", "BOUNDED_CHUNK"]

DEFAULT_CHUNK = 512
"""Model points per step of :func:`nearest_vertex` (measured: benchmarks/bench_closest.py)."""

BOUNDED_CHUNK = 64
"""Model points per chunk of :func:`nearest_vertex_bounded`, and the leaf size of
:func:`spatial_order` that makes each chunk one compact leaf."""

_REFINE_PAIRS = 1 << 18  # query x point pairs per block of the exact refinement


class NearSets(NamedTuple):
    """The thesis's near sets (4.7.2), one row per vertex, padded with V.

    ``idx`` (V, K) int32: the vertex itself, then its one-ring, then (rings=2) its two-ring,
    each ring in increasing index order. ``count`` (V,) int32: true set sizes (may exceed K
    when ``overflow``). ``capacity``: K. ``overflow``: some set was truncated.
    """

    idx: np.ndarray
    count: np.ndarray
    capacity: int
    overflow: bool


class VertexFaces(NamedTuple):
    """The faces incident to each vertex, padded with F: ``idx`` (V, K) int32 (increasing),
    ``count`` (V,) int32 true sizes, ``capacity`` K, ``overflow`` some row was truncated."""

    idx: np.ndarray
    count: np.ndarray
    capacity: int
    overflow: bool


# ----------------------------------------------------------------------------------------
# Host side (numpy): fixed-capacity sets.


def _check_triangles(triangles, n_vertices: int) -> np.ndarray:
    f = np.asarray(triangles)
    if f.ndim != 2 or f.shape[1] != 3 or not np.issubdtype(f.dtype, np.integer):
        raise ValueError(f"triangles must be an integer (F, 3) array, got {f.dtype} {f.shape}")
    if f.size and (f.min() < 0 or f.max() >= n_vertices):
        raise ValueError(f"triangle indices must lie in 0..{n_vertices - 1}, "
                         f"got {int(f.min())}..{int(f.max())}")
    return f.astype(np.int64)


def _pad_sets(owner: np.ndarray, member: np.ndarray, n_owners: int, pad: int,
              capacity: int | None) -> tuple[np.ndarray, np.ndarray, int, bool]:
    """Pack (owner, member) pairs, sorted by owner, into (n_owners, K) rows padded with
    ``pad``; returns idx, count, K, overflow."""
    count = np.bincount(owner, minlength=n_owners)
    largest = int(count.max()) if n_owners else 0
    if capacity is None:
        capacity = max(1, int(np.ceil(1.25 * largest)))
    elif capacity < 1:
        raise ValueError(f"capacity must be >= 1, got {capacity}")
    slot = np.arange(len(owner)) - (np.cumsum(count) - count)[owner]
    keep = slot < capacity
    idx = np.full((n_owners, capacity), pad, dtype=np.int32)
    idx[owner[keep], slot[keep]] = member[keep]
    return idx, count.astype(np.int32), int(capacity), largest > capacity


def _unique(keys: np.ndarray) -> np.ndarray:
    """The sorted distinct values of an integer array (a sort and a neighbour comparison:
    numpy's hash-based ``np.unique`` takes several times longer on these keys)."""
    k = np.sort(keys)
    return k[np.concatenate([[True], k[1:] != k[:-1]])] if len(k) else k


def near_sets(triangles: ArrayLike, n_vertices: int, *, rings: int = 2,
              capacity: int | None = None) -> NearSets:
    """Each vertex's near set (4.7.2): itself and the vertices up to ``rings`` edges away.

    ``triangles`` (F, 3) indices into ``n_vertices`` vertices; ``n_vertices`` may exceed the
    vertices used (the padding value is ``n_vertices``, so pass the padded size when
    batching models, with one common ``capacity``). Default capacity: ceil(1.25 x largest).
    """
    f = _check_triangles(triangles, n_vertices)
    if rings < 0:
        raise ValueError(f"rings must be >= 0, got {rings}")
    n = int(n_vertices)
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    e = e[e[:, 0] != e[:, 1]]
    key = _unique(np.concatenate([e[:, 0] * n + e[:, 1], e[:, 1] * n + e[:, 0]]))
    src, dst = key // n, key % n  # sorted by source: a CSR adjacency
    start = np.searchsorted(src, np.arange(n + 1))

    known = np.arange(n, dtype=np.int64) * (n + 1)  # sorted keys owner * n + member
    frontier, found = known, [known]
    for _ in range(rings):
        owner, member = frontier // n, frontier % n
        deg = start[member + 1] - start[member]
        first = np.repeat(start[member] - (np.cumsum(deg) - deg), deg)
        step = _unique(np.repeat(owner, deg) * n + dst[first + np.arange(int(deg.sum()))])
        pos = np.minimum(np.searchsorted(known, step), len(known) - 1)
        frontier = step[known[pos] != step]  # sorted, not in an earlier ring
        known = np.sort(np.concatenate([known, frontier]), kind="stable")  # two sorted runs
        found.append(frontier)
    # Order by (owner, ring, member) with one sort of a combined key.
    width = (rings + 1) * n
    keys = np.sort(np.concatenate([(k // n) * width + r * n + k % n
                                   for r, k in enumerate(found)]))
    idx, count, cap, overflow = _pad_sets(keys // width, keys % n, n, n, capacity)
    return NearSets(idx, count, cap, overflow)


def vertex_faces(triangles: ArrayLike, n_vertices: int, *,
                 capacity: int | None = None) -> VertexFaces:
    """The faces incident to each vertex, (V, K) padded with F (``triangles`` (F, 3));
    default capacity ceil(1.25 x the largest count)."""
    f = _check_triangles(triangles, n_vertices)
    n_faces = len(f)
    keys = _unique(f.reshape(-1) * max(n_faces, 1) + np.repeat(np.arange(n_faces), 3))
    owner, face = keys // max(n_faces, 1), keys % max(n_faces, 1)
    idx, count, cap, overflow = _pad_sets(owner, face, int(n_vertices), n_faces, capacity)
    return VertexFaces(idx, count, cap, overflow)


def spatial_order(points: ArrayLike, leaf: int = BOUNDED_CHUNK) -> np.ndarray:
    """A permutation of ``points`` (m, 3) that makes every run of ``leaf`` consecutive
    points (from the first) one leaf of a median-split k-d tree: recursive splits along the
    longest axis, each at a multiple of ``leaf`` points, so the runs are spatially compact
    and :func:`nearest_vertex_bounded`'s chunk boxes tight (host, numpy)."""
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"points must be (m, 3), got {p.shape}")
    if leaf < 1:
        raise ValueError(f"leaf must be >= 1, got {leaf}")
    done, todo = [], [np.arange(len(p))]
    while todo:  # depth first, left before right
        seg = todo.pop()
        if len(seg) <= leaf:
            done.append(seg)
            continue
        x = p[seg]
        axis = int(np.argmax(np.ptp(x, axis=0)))
        left = (-(-len(seg) // leaf) // 2) * leaf
        o = np.argpartition(x[:, axis], left - 1)
        todo += [seg[o[left:]], seg[o[:left]]]
    return np.concatenate(done) if done else np.zeros(0, np.int64)


# ----------------------------------------------------------------------------------------
# JAX: nearest vertex.


def _first_min(d: Float[Array, "*b k"]) -> tuple[Int[Array, "*b"], Float[Array, "*b"]]:
    """Index of the first minimum along the last axis, and the minimum. Two plain
    reductions (min, then the smallest index attaining it) vectorise far better on the CPU
    than ``argmin``'s (value, index) reduction; the index stays in range even for NaN."""
    low = jnp.min(d, axis=-1)
    k = d.shape[-1]
    iota = jax.lax.broadcasted_iota(jnp.int32, d.shape, d.ndim - 1)
    return jnp.minimum(jnp.min(jnp.where(d <= low[..., None], iota, k), axis=-1), k - 1), low


def _sqdist(q: Float[Array, "*b 3"], p: Float[Array, "*b 3"]) -> Float[Array, "*b"]:
    """|q - p|^2, written per coordinate (fuses into one loop)."""
    return ((q[..., 0] - p[..., 0]) ** 2 + (q[..., 1] - p[..., 1]) ** 2
            + (q[..., 2] - p[..., 2]) ** 2)


def _boxes(points: Float[Array, "*b k 3"], mask: Bool[Array, "*b k"]
           ) -> tuple[Float[Array, "*b 3"], Float[Array, "*b 3"]]:
    """Bounding box (lo, hi) of the real points of each set; an empty set gets lo = +max,
    hi = -max (no box is near it)."""
    big = jnp.asarray(jnp.finfo(points.dtype).max, points.dtype)
    lo = jnp.min(jnp.where(mask[..., None], points, big), axis=-2)
    hi = jnp.max(jnp.where(mask[..., None], points, -big), axis=-2)
    return lo, hi


def _box_gap2(qlo, qhi, tlo, thi):
    """Squared distance between every query box (nq, 3) and every target box (nt, 3),
    (nq, nt); a point is a box with lo = hi."""
    gap2 = 0.0
    for a in range(3):  # per axis: an (nq, nt, 3) layout is ~25x slower on the CPU
        g = jnp.maximum(0.0, jnp.maximum(tlo[None, :, a] - qhi[:, None, a],
                                         qlo[:, None, a] - thi[None, :, a]))
        gap2 = gap2 + g * g
    return gap2


def _checked_queries_points(queries, points) -> tuple[Array, Array]:
    """``queries`` (n, 3) and a non-empty ``points`` (m, 3) as arrays, else ValueError."""
    queries, points = jnp.asarray(queries), jnp.asarray(points)
    if queries.ndim != 2 or queries.shape[1] != 3 or points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"queries and points must be (n, 3) and (m, 3), got "
                         f"{queries.shape} and {points.shape}")
    if points.shape[0] == 0:
        raise ValueError("points is empty")
    return queries, points


def _search_pairs(near: Bool[Array, " P"], batch: int, visit, best, which, none):
    """Visit the True entries of ``near`` (flat pair indices), listed once in order (a
    cumulative sum and one scatter: sorts are slow on the CPU) and taken ``batch`` at a time
    in a bounded ``while_loop``. ``visit(pair, live)`` (``live``: False on the padding of the
    last batch) returns ``(rows, low, index)``, (batch,), (batch, k), (batch, k): candidate
    squared distances for rows ``rows`` of ``best`` (r, k) and their indices. Returns
    ``(best, which)``: per entry the least distance and, among the candidates attaining it,
    the least index (``none`` where there is none). Two scatter-mins a batch, since several
    pairs of a batch may share a row: the new minima, then the least index attaining them
    (reset where the minimum fell)."""
    n_pairs = near.shape[0]
    length = -(-n_pairs // batch) * batch
    slot = jnp.where(near, jnp.cumsum(near, dtype=jnp.int32) - 1, length)
    pairs = jnp.zeros(length, jnp.int32).at[slot].set(
        jnp.arange(n_pairs, dtype=jnp.int32), mode="drop")
    total = jnp.sum(near, dtype=jnp.int32)

    def body(carry):
        t, best, which = carry
        pair = jax.lax.dynamic_slice(pairs, (t * batch,), (batch,))
        rows, low, index = visit(pair, t * batch + jnp.arange(batch) < total)
        new = best.at[rows].min(low)
        hit = jnp.where(low <= new[rows], index, none)
        return t + 1, new, jnp.where(new < best, none, which).at[rows].min(hit)

    _, best, which = jax.lax.while_loop(lambda c: c[0] * batch < total, body,
                                        (jnp.int32(0), best, which))
    return best, which


def nearest_vertex(queries: Float[Array, "n 3"], points: Float[Array, "m 3"],
                   point_mask: Bool[Array, " m"] | None = None, *,
                   chunk: int = DEFAULT_CHUNK) -> tuple[Int[Array, " n"], Float[Array, " n"]]:
    """Exact nearest model point of every query (thesis 4.3.3): ``(index, sqdist)``.

    ``index`` (n,) int32 into ``points``; ``sqdist`` (n,) = |q - points[index]|^2,
    recomputed directly (differentiable in ``queries`` and ``points``). Points where
    ``point_mask`` (m,) is False never win; a query with no real point gets index m and
    sqdist inf.

    A ``lax.scan`` over chunks of ``chunk`` points (m padded up inside) keeps, per query,
    the chunk holding the smallest |p|^2 - 2 q.p (one fused matmul-and-min per chunk: |q - p|^2
    less the constant |q|^2, coordinates centred on the queries' mean to limit
    cancellation); the winning chunk is then searched exactly with |q - p|^2. Ties go to the
    earlier chunk, then the lower index. Memory O(n x chunk). Under ``vmap`` (a batch of
    queries and padded, masked point sets) the batch runs as a loop of unbatched searches,
    which keeps the fused kernel (a batched matmul does not fuse on the CPU); a batch of
    query sets against one point set is searched as one.
    """
    queries, points = _checked_queries_points(queries, points)
    n, m = queries.shape[0], points.shape[0]
    if chunk < 1:
        raise ValueError(f"chunk must be >= 1, got {chunk}")
    dtype = jnp.result_type(queries, points, jnp.float32)
    queries, points = queries.astype(dtype), points.astype(dtype)
    mask = jnp.ones(m, bool) if point_mask is None else jnp.asarray(point_mask, bool)
    if mask.shape != (m,):
        raise ValueError(f"point_mask must be ({m},), got {mask.shape}")
    if n == 0:
        return jnp.zeros(0, jnp.int32), jnp.zeros(0, dtype)

    index = _batched_search(min(chunk, m))(
        jax.lax.stop_gradient(queries), jax.lax.stop_gradient(points), mask)
    found = index < m
    sqdist = _sqdist(queries, points[jnp.where(found, index, 0)])
    return index, jnp.where(found, sqdist, jnp.inf)


@functools.cache
def _batched_search(chunk: int):
    """:func:`_search` for one ``chunk``, with its batching rule."""

    @jax.custom_batching.custom_vmap
    def search(q, p, mask):
        return _search(q, p, mask, chunk)

    @search.def_vmap
    def _(axis_size, batched, q, p, mask):
        if tuple(batched) == (True, False, False):  # many query sets, one model: one search
            return search(q.reshape(-1, 3), p, mask).reshape(q.shape[:2]), True
        q, p, mask = (x if b else jnp.broadcast_to(x, (axis_size, *x.shape))
                      for x, b in zip((q, p, mask), batched))
        return jax.lax.map(lambda args: search(*args), (q, p, mask)), True

    return search


def _search(q: Float[Array, "n 3"], p: Float[Array, "m 3"], mask: Bool[Array, " m"],
            chunk: int) -> Int[Array, " n"]:
    """Index of the nearest real point of each query, m where there is none."""
    n, m = q.shape[0], p.shape[0]
    n_chunks = -(-m // chunk)
    pad = n_chunks * chunk - m
    centre = jnp.mean(q, axis=0)
    q, p = q - centre, jnp.where(mask[:, None], p - centre, 0.0)
    pp = jnp.where(mask, jnp.sum(p * p, axis=1), jnp.inf)
    p = jnp.pad(p, ((0, pad), (0, 0)))
    pp = jnp.pad(pp, (0, pad), constant_values=jnp.inf)
    # [-2q, 1] . [p, |p|^2] = |p|^2 - 2 q.p: one (n, 4) x (4, chunk) matmul per chunk.
    q4 = jnp.concatenate([-2.0 * q, jnp.ones((n, 1), q.dtype)], axis=1)
    p4 = jnp.concatenate([p.T, pp[None]], axis=0).reshape(4, n_chunks, chunk).transpose(1, 0, 2)

    def scan_chunk(carry, x):
        best, which = carry
        p4_k, k = x
        low = jnp.min(q4 @ p4_k, axis=1)
        better = low < best
        return (jnp.where(better, low, best), jnp.where(better, k, which)), None

    init = (jnp.full(n, jnp.inf, q.dtype), jnp.zeros(n, jnp.int32))
    (_, which), _ = jax.lax.scan(scan_chunk, init, (p4, jnp.arange(n_chunks, dtype=jnp.int32)))

    p_chunks = p.reshape(n_chunks, chunk, 3)
    pp_chunks = pp.reshape(n_chunks, chunk)

    def refine(qk):
        q_i, k = qk
        d = jnp.where(jnp.isfinite(pp_chunks[k]), _sqdist(q_i[None], p_chunks[k]), jnp.inf)
        j, low = _first_min(d)
        return jnp.where(jnp.isfinite(low), k * chunk + j, m).astype(jnp.int32)

    return jax.lax.map(refine, (q, which), batch_size=max(1, _REFINE_PAIRS // chunk))


def morton_order(points: Float[Array, "n 3"]) -> Int[Array, " n"]:
    """The permutation that sorts ``points`` along a Morton (Z-order) curve of 10 bits per
    axis over their bounding box: consecutive points are mostly near each other (the query
    order of :func:`nearest_vertex_bounded`)."""
    lo, hi = jnp.min(points, axis=0), jnp.max(points, axis=0)
    cell = jnp.clip((points - lo) / jnp.where(hi > lo, hi - lo, 1.0) * 1023.0, 0.0, 1023.0)
    key = jnp.zeros(points.shape[0], jnp.uint32)
    for a in range(3):  # spread 10 bits to every third bit
        v = cell[:, a].astype(jnp.uint32)
        v = (v | (v << 16)) & 0x030000FF
        v = (v | (v << 8)) & 0x0300F00F
        v = (v | (v << 4)) & 0x030C30C3
        v = (v | (v << 2)) & 0x09249249
        key = key | (v << a)
    return jnp.argsort(key).astype(jnp.int32)


def nearest_vertex_bounded(queries: Float[Array, "n 3"], points: Float[Array, "m 3"],
                           point_mask: Bool[Array, " m"], hint: Int[Array, " n"], *,
                           query_order: Int[Array, " n"] | None = None,
                           chunk: int = BOUNDED_CHUNK, block: int = 16, batch: int = 128
                           ) -> tuple[Int[Array, " n"], Float[Array, " n"]]:
    """Exact nearest real point of every query, like :func:`nearest_vertex`, searching only
    where it can be: ``(index, sqdist)``.

    Each query's ``hint`` (any index; a real point's, e.g. the previous closest vertex)
    bounds its nearest point's distance by u = |q - p_hint|. The points are cut into chunks
    of ``chunk`` consecutive points and the queries, taken in ``query_order`` (default:
    as given), into blocks of ``block``; a chunk can hold a block's nearest points only if
    its bounding box lies within the block's largest u of the block's box. Those
    (block, chunk) pairs, ``batch`` at a time in a bounded loop, give every query the chunk
    of its nearest point (exact squared distances, first chunk on ties), which is then
    searched for the index (the first on ties). The answer never depends on the orders,
    only the cost does: with points in :func:`spatial_order` and queries in a coherent order
    (:func:`morton_order`) near the surface, a few percent of the pairs remain. A query
    with no finite distance gets index m and sqdist inf; an invalid hint (outside 0..m-1
    or masked) bounds nothing (every chunk is searched for its block)."""
    queries, points = _checked_queries_points(queries, points)
    n, m = queries.shape[0], points.shape[0]
    if min(chunk, block, batch) < 1:
        raise ValueError(f"chunk, block and batch must be >= 1, got {chunk}, {block}, {batch}")
    dtype = jnp.result_type(queries, points, jnp.float32)
    q, p = jax.lax.stop_gradient(queries.astype(dtype)), jax.lax.stop_gradient(points.astype(dtype))
    mask = jnp.asarray(point_mask, bool)
    if n == 0:
        return jnp.zeros(0, jnp.int32), jnp.zeros(0, dtype)

    n_chunks = -(-m // chunk)
    cp = jnp.pad(p, ((0, n_chunks * chunk - m), (0, 0))).reshape(n_chunks, chunk, 3)
    cm = jnp.pad(mask, (0, n_chunks * chunk - m)).reshape(n_chunks, chunk)

    h = jnp.clip(hint, 0, m - 1)
    ok = (hint >= 0) & (hint < m) & mask[h]
    u2 = jnp.where(ok, _sqdist(q, p[h]), jnp.inf)
    if query_order is None:
        order = jnp.arange(n, dtype=jnp.int32)
    else:
        order = jnp.asarray(query_order)
        if order.shape != (n,):
            raise ValueError(f"query_order must be ({n},), got {order.shape}")
    n_blocks = -(-n // block)
    order = jnp.pad(order, (0, n_blocks * block - n), mode="edge")  # padding repeats a query
    bq = q[order].reshape(n_blocks, block, 3)
    reach2 = jnp.max(u2[order].reshape(n_blocks, block), axis=1)
    gap2 = _box_gap2(*_boxes(bq, jnp.ones(bq.shape[:2], bool)), *_boxes(cp, cm))
    near = (gap2 <= reach2[:, None]).reshape(-1)  # NaN reach: no pair

    def visit(pair, live):  # (block, chunk) pairs: each query's least distance to the chunk
        b, c = pair // n_chunks, pair % n_chunks
        qb, pc, pm = bq[b], cp[c], cm[c] & live[:, None]
        d = sum((qb[:, :, None, a] - pc[:, None, :, a]) ** 2 for a in range(3))
        low = jnp.min(jnp.where(pm[:, None, :], d, jnp.inf), axis=2)  # (batch, block)
        return b, low, jnp.broadcast_to(c[:, None], low.shape)

    _, which = _search_pairs(near, batch, visit, jnp.full((n_blocks, block), jnp.inf, dtype),
                             jnp.full((n_blocks, block), n_chunks, jnp.int32), n_chunks)
    which = which.reshape(-1)
    k = jnp.minimum(which, n_chunks - 1)
    d = jnp.where(cm[k], _sqdist(bq.reshape(-1, 1, 3), cp[k]), jnp.inf)
    j, low = _first_min(d)
    found = (which < n_chunks) & jnp.isfinite(low)
    index = jnp.full(n, m, jnp.int32).at[order].set(jnp.where(found, k * chunk + j, m))
    has = index < m
    sqdist = _sqdist(queries, points[jnp.where(has, index, 0)])
    return index, jnp.where(has, sqdist, jnp.inf)


def nearest_in_near_sets(points_t: Float[Array, "3 V1"], near_idx: Int[Array, "V K"],
                         queries_t: Float[Array, "3 n"], previous: Int[Array, " n"]
                         ) -> Int[Array, " n"]:
    """The fast search's kernel in structure-of-arrays form (coordinates first): the nearest
    of ``near_idx[previous[i]]`` to query i. ``points_t`` (3, V + 1) ends with a far sentinel
    point that every padding entry of ``near_idx`` (value V) names, so no masks are needed;
    ``previous`` must lie in 0..V-1. Returns the indices, int32."""
    # One elementwise pass per candidate column, keeping the first nearest: a running
    # minimum over K columns fuses with the gathers and vectorises over the queries, where
    # ``argmin`` over a short minor axis of an (n, K) block is a slow variadic reduction.
    best_d = best = None
    for k in range(near_idx.shape[1]):
        c = jnp.take(near_idx[:, k], previous, mode="clip")
        d = sum((jnp.take(points_t[j], c, mode="clip") - queries_t[j]) ** 2 for j in range(3))
        if best is None:
            best_d, best = d, c
        else:
            better = d < best_d
            best_d, best = jnp.where(better, d, best_d), jnp.where(better, c, best)
    return best.astype(jnp.int32)


def with_sentinel(points: Float[Array, "V 3"]) -> Float[Array, "3 V1"]:
    """``points`` as (3, V + 1), coordinates first, with the far sentinel of
    :func:`nearest_in_near_sets` appended."""
    far = jnp.full((3, 1), 1e10, points.dtype)
    return jnp.concatenate([points.T, far], axis=1)


def nearest_vertex_local(queries: Float[Array, "n 3"], points: Float[Array, "V 3"],
                         near_idx: Int[Array, "V K"], previous: Int[Array, " n"]
                         ) -> tuple[Int[Array, " n"], Float[Array, " n"]]:
    """The thesis's fast search (4.7.2): the nearest of ``near_idx[previous[i]]`` to query i.

    ``near_idx`` (V, K) from :func:`near_sets` (entries >= V are padding and skipped);
    ``previous`` (n,) the last closest vertices. Returns ``(index, sqdist)``, int32 and
    |q - points[index]|^2; a ``previous`` outside 0..V-1 gives index V and sqdist inf.
    Exact only where the true nearest vertex is in the set (nodes move little per step);
    redo a full :func:`nearest_vertex` every ~100 steps.
    """
    queries, points = jnp.asarray(queries), jnp.asarray(points)
    near_idx, previous = jnp.asarray(near_idx), jnp.asarray(previous)
    if near_idx.ndim != 2 or near_idx.shape[0] != points.shape[0]:
        raise ValueError(f"near_idx must be ({points.shape[0]}, K), got {near_idx.shape}")
    if previous.shape != queries.shape[:1]:
        raise ValueError(f"previous must be ({queries.shape[0]},), got {previous.shape}")
    v = points.shape[0]
    ok = (previous >= 0) & (previous < v)
    index = nearest_in_near_sets(with_sentinel(points), jnp.minimum(near_idx, v), queries.T,
                                 jnp.where(ok, previous, 0))
    index = jnp.where(ok, index, v)
    sqdist = _sqdist(queries, points[jnp.where(ok, index, 0)])
    return index, jnp.where(ok, sqdist, jnp.inf)


# ----------------------------------------------------------------------------------------
# JAX: closest point on triangles.


def _safe_ratio(num, den):
    """``num / den`` where ``den > 0``, else 0 (double-where: finite gradients)."""
    ok = den > 0
    return jnp.where(ok, num / jnp.where(ok, den, 1.0), 0.0)


def closest_point_on_triangle(p: Float[Array, "3"], a: Float[Array, "3"], b: Float[Array, "3"],
                              c: Float[Array, "3"]) -> tuple[Float[Array, "3"], Float[Array, ""]]:
    """Closest point to ``p`` on triangle (a, b, c), and its squared distance.

    Ericson, Real-Time Collision Detection (2005) 5.1.5: with d1 = ab.ap, d2 = ac.ap,
    d3 = ab.bp, d4 = ac.bp, d5 = ab.cp, d6 = ac.cp, the projection of p lies in the face
    region when va = d3 d6 - d5 d4, vb = d5 d2 - d1 d6 and vc = d1 d4 - d3 d2 are all >= 0,
    and is then a + ab vb / s + ac vc / s with s = va + vb + vc = |ab x ac|^2 (taken in that
    p-independent form). Outside it the closest point is on the boundary: the nearest of
    the three edge projections, clamped (Ericson's vertex and edge regions), which also
    makes degenerate triangles (a segment or a point, s = 0) exact. Branch-free; every
    division guarded, so values and gradients stay finite.
    """
    ab, ac, bc = b - a, c - a, c - b
    ap, bp, cp = p - a, p - b, p - c
    d1, d2, d3, d4, d5, d6 = ab @ ap, ac @ ap, ab @ bp, ac @ bp, ab @ cp, ac @ cp
    va, vb, vc = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2
    normal = jnp.cross(ab, ac)
    s = normal @ normal
    face = a + ab * _safe_ratio(vb, s) + ac * _safe_ratio(vc, s)
    in_face = (s > 0) & (va >= 0) & (vb >= 0) & (vc >= 0)

    on_edges = jnp.stack([
        a + ab * jnp.clip(_safe_ratio(d1, ab @ ab), 0.0, 1.0),
        a + ac * jnp.clip(_safe_ratio(d2, ac @ ac), 0.0, 1.0),
        b + bc * jnp.clip(_safe_ratio(d4 - d3, bc @ bc), 0.0, 1.0),  # bp.bc = d4 - d3
    ])
    j, _ = _first_min(_sqdist(p[None], on_edges))
    point = jnp.where(in_face, face, on_edges[j])
    return point, _sqdist(p, point)


def closest_point_on_faces(queries: Float[Array, "n 3"], vertices: Float[Array, "V 3"],
                           triangles: Int[Array, "F 3"], face_idx: Int[Array, "n K"]
                           ) -> tuple[Float[Array, "n 3"], Float[Array, " n"], Int[Array, " n"]]:
    """Closest point of each query on its candidate faces: ``(points, sqdist, face)``.

    ``face_idx`` (n, K) candidate faces per query, padded with F (entries >= F skipped),
    typically ``vertex_faces(...).idx[nearest]`` of each query's nearest vertex. Returns
    the closest points (n, 3), their squared distances (n,) and faces (n,) int32 (the
    first on ties); a query with no candidate gets face F, sqdist inf and itself as point.
    The nearest vertex's faces do not always hold the closest surface point; widen the
    candidates (e.g. the faces of its near set) where that matters.
    """
    queries, vertices = jnp.asarray(queries), jnp.asarray(vertices)
    triangles, face_idx = jnp.asarray(triangles), jnp.asarray(face_idx)
    if face_idx.ndim != 2 or face_idx.shape[0] != queries.shape[0]:
        raise ValueError(f"face_idx must be ({queries.shape[0]}, K), got {face_idx.shape}")
    n_faces = triangles.shape[0]

    def one(q, faces):
        valid = faces < n_faces
        corners = vertices[triangles[jnp.where(valid, faces, 0)]]  # (K, 3, 3)
        pts, d = jax.vmap(closest_point_on_triangle, (None, 0, 0, 0))(
            q, corners[:, 0], corners[:, 1], corners[:, 2])
        j, low = _first_min(jnp.where(valid, d, jnp.inf))
        hit = valid[j]
        return (jnp.where(hit, pts[j], q), low,
                jnp.where(hit, faces[j], n_faces).astype(jnp.int32))

    return jax.vmap(one)(queries, face_idx)
