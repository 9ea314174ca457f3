"""Pairwise ICP: point-to-point (Besl & McKay 1992) and point-to-plane (Chen & Medioni 1992)
in a bounded, jitted loop (thesis 2.2; SPEC 1 "Alignment").

Each iteration pairs every source point ``p`` (moved by the current transform ``T``) with its
closest target point ``q`` and updates ``T``:

- point-to-point: the closed-form rigid motion minimising ``sum w |R p + t - q|^2`` (Kabsch /
  Umeyama by SVD of the weighted cross-covariance ``H = sum w (p - pbar)(q - qbar)^T``,
  ``R = V diag(1, 1, det(V U^T)) U^T``: a proper rotation, never a reflection);
- point-to-plane: the linearised 6-dof step minimising ``sum w ((p - q).n + omega.(p x n)
  + tau.n)^2`` (a 6 x 6 normal-equation solve), applied as the exact rotation
  ``exp([omega]x)`` (Rodrigues) and translation ``tau``.

Correspondences farther than ``max_distance`` (or to a target point flagged unusable, e.g. a
range image's boundary pixel) are rejected; optionally only the ``trim`` fraction of the
closest ones is kept (trimmed ICP), and the rest are weighted by a robust M-estimator
(:func:`robust_weights`). The loop stops when the relative change of the mean squared
correspondence distance falls below ``tolerance`` (``successful``), after ``max_steps``
(``max_steps_reached``), when values become non-finite (``nonfinite``), or when fewer
correspondences than the step needs remain / the source has no extent (``degenerate_input``).

Closest points come from :func:`block_nearest`: the target is split once into spatially
compact blocks (the leaves of a median-split k-d tree, :func:`point_blocks`), and so is the
source (which moves rigidly, so its blocks stay compact). Each source block is compared only
with the target blocks whose bounding boxes lie within its reach (at most ``max_distance``),
so the nearest target point within ``max_distance`` is found exactly, with no capacity to
size or overflow. After the first iteration each source point's distance to its previous
partner bounds its search, so far fewer block pairs remain.

The thesis's fast search (4.7.2), as an option: with ``target_near`` (each target point's K
nearest target points, the point-cloud analogue of a mesh vertex's near set), iterations
between exact searches (every ``full_search_every``) pair each source point with the
nearest of the near set of its previous partner, two hops deep: ICP moves the source a
little per iteration, so the partner moves to a neighbour. The final quality figures always
come from an exact search.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float, Int

from .results import RESULTS
from ._rotation import rotation_from_vector
from ._safe import safe_div
from .closest import (_box_gap2, _boxes, _search_pairs, _sqdist, nearest_in_near_sets,
                      with_sentinel)

__all__ = ["PointBlocks", "point_blocks", "block_nearest", "partner_bound", "kabsch",
           "point_to_plane_step", "rotation_from_vector", "robust_weights", "ICPSolution",
           "ICPOptions", "ICPSearch", "icp", "transform_points", "LOSSES", "METHODS"]

METHODS = ("point_to_point", "point_to_plane")
LOSSES = ("none", "huber", "lorentzian", "tukey")
PAIR_BATCH = 128  # block pairs per step of block_nearest (measured: 32-512 alike on CPU)


# ----------------------------------------------------------------------------------------
# Closest points: blocks of a k-d partition, searched by dense block-pair distances.


class PointBlocks(eqx.Module):
    """Points partitioned into spatially compact blocks of equal size (the leaves of a
    median-split k-d tree): ``points`` (nb, B, 3), ``mask`` (nb, B) real points (padding rows
    repeat real points and are masked), ``order`` (nb, B) int32 index of each point in the
    caller's array (``size`` for padding), ``size`` () int32 the caller's point count."""

    points: Array
    mask: Array
    order: Array
    size: Array

    @property
    def n_blocks(self) -> int:
        return self.points.shape[-3]

    @property
    def block(self) -> int:
        return self.points.shape[-2]


def point_blocks(points: ArrayLike, mask: ArrayLike | None = None, *, block: int = 64,
                 n_blocks: int | None = None, block_size: int | None = None,
                 seed: int = 0) -> PointBlocks:
    """Partition the real points (``mask``) into ``n_blocks`` blocks of ``block_size``
    points by recursive median splits along the longest axis (host side, numpy).

    Defaults: ``n_blocks`` the power of two nearest count / ``block``, ``block_size`` the
    smallest multiple of 16 that holds every point (padding stays small, and the shapes
    take few distinct values, so jitted callers recompile rarely). Padding repeats real points
    (chosen with ``seed``) and is masked. Give both to pad to common sizes for batching
    (ValueError if they hold too few points, or ``n_blocks`` is not a power of two)."""
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"points must be (m, 3), got {p.shape}")
    if block < 1:
        raise ValueError(f"block must be >= 1, got {block}")
    keep = np.ones(len(p), bool) if mask is None else np.asarray(mask, bool)
    idx = np.flatnonzero(keep & np.isfinite(p).all(axis=1))
    nb = n_blocks
    if nb is None:
        nb = 1 << max(0, int(np.round(np.log2(max(1.0, len(idx) / block)))))
    nb = int(nb)
    if block_size is None:  # a multiple of 16: few distinct shapes, few recompilations
        bs = 16 * max(1, -(-len(idx) // (16 * nb)))
    else:
        bs = int(block_size)
    if nb < 1 or nb & (nb - 1) or nb * bs < len(idx):
        raise ValueError(f"n_blocks ({nb}) must be a power of two and n_blocks x block_size "
                         f"({nb} x {bs}) at least the {len(idx)} points")
    block = bs
    total = nb * block
    if len(idx) == 0:
        return PointBlocks(jnp.zeros((nb, block, 3)), jnp.zeros((nb, block), bool),
                           jnp.full((nb, block), len(p), jnp.int32), jnp.int32(len(p)))
    rng = np.random.default_rng(seed)
    fill = rng.choice(len(idx), total - len(idx), replace=total - len(idx) > len(idx))
    src = np.concatenate([idx, idx[fill]])
    real = np.concatenate([np.ones(len(idx), bool), np.zeros(total - len(idx), bool)])
    seg = 1
    coords = np.ascontiguousarray(p.T)  # (3, m): reductions along contiguous rows are fast
    while seg < nb:  # split every segment at its median along its longest axis
        x = np.take(coords, src, axis=1).reshape(3, seg, total // seg)  # C order (not [:, src])
        axis = np.argmax(x.max(axis=2) - x.min(axis=2), axis=0)
        key = x[axis, np.arange(seg)]
        o = np.argpartition(key, total // seg // 2 - 1, axis=1)  # a median split, O(n)
        src = np.take_along_axis(src.reshape(seg, -1), o, axis=1).reshape(-1)
        real = np.take_along_axis(real.reshape(seg, -1), o, axis=1).reshape(-1)
        seg *= 2
    order = np.where(real, src, len(p)).astype(np.int32)
    return PointBlocks(jnp.asarray(p[src].reshape(nb, block, 3)),
                       jnp.asarray(real.reshape(nb, block)),
                       jnp.asarray(order.reshape(nb, block)), jnp.int32(len(p)))


def _block_reach2(q, qmask, target, tlo, thi, max_distance, bound=None):
    """Squared search radius of each query block: the largest distance of its real queries
    to the points of one "home" target block (the block whose box lies nearest the query
    block's centroid), capped at ``max_distance``. Every query's nearest target point lies
    within that distance, so a target block whose box is farther from the query block's
    box cannot hold it. ``bound`` (nq, B), optional: a squared distance each query is known
    to have a target point within (e.g. its previous partner's), which tightens its radius."""
    centre = _centroids(q, qmask)
    home = jnp.argmin(_box_gap2(centre, centre, tlo, thi), axis=1)
    p, pm = target.points[home], target.mask[home]  # (nq, B, 3), (nq, B)
    d2 = jnp.where(pm[:, None, :], _sqdist(q[:, :, None, :], p[:, None, :, :]), jnp.inf)
    d2 = jnp.min(d2, axis=2)
    if bound is not None:
        d2 = jnp.minimum(d2, bound)
    reach = jnp.max(jnp.where(qmask, d2, 0.0), axis=1)
    return jnp.minimum(reach, max_distance**2)


def _centroids(q, qmask):
    return jnp.sum(jnp.where(qmask[..., None], q, 0.0), axis=1) / jnp.maximum(
        jnp.sum(qmask, axis=1), 1)[:, None]


def _near_blocks(q, qmask, target, max_distance, bound=None):
    """Which target blocks each query block must search, (nq, nt) bool: those whose boxes
    lie within its reach (:func:`_block_reach2`) of its box; and their count per block."""
    qlo, qhi = _boxes(q, qmask)
    tlo, thi = _boxes(target.points, target.mask)
    reach2 = _block_reach2(q, qmask, target, tlo, thi, max_distance, bound)
    near = _box_gap2(qlo, qhi, tlo, thi) <= reach2[:, None]
    return near, jnp.sum(near, axis=1, dtype=jnp.int32)


def partner_bound(queries: Float[Array, "n 3"], target_points: Float[Array, "m 3"],
                  previous: Int[Array, " n"], size) -> Float[Array, " n"]:
    """Squared distance of each query to its previous partner ``target_points[previous]``,
    inf where it has none (``previous`` = ``size``): :func:`block_nearest`'s ``bound``."""
    has = previous < size
    d = queries - target_points[jnp.where(has, previous, 0)]
    return jnp.where(has, jnp.sum(d * d, axis=1), jnp.inf)


def block_nearest(queries: Float[Array, "nq B 3"], query_mask: Bool[Array, "nq B"],
                  target: PointBlocks, max_distance: float, *,
                  bound: Float[Array, "nq B"] | None = None, batch: int = PAIR_BATCH
                  ) -> tuple[Int[Array, "nq B"], Float[Array, "nq B"]]:
    """Nearest target point of every real query within ``max_distance``: ``(index,
    sqdist)``, ``index`` into the caller's target array (``target.size``, sqdist inf, where
    none lies within ``max_distance`` or the query is masked).

    Queries come in spatially compact blocks (a :class:`PointBlocks` layout, moved rigidly).
    Each query block's reach (:func:`_block_reach2`: the distances to one nearby target
    block, or ``bound``, capped at ``max_distance``) limits the target blocks that can hold
    its queries' nearest points to those whose boxes lie within it; these (query block,
    target block) pairs are listed once (compacted, in a fixed-size array: no capacity to
    overflow) and searched ``batch`` at a time in a bounded ``while_loop``
    (:func:`fowljax.core.closest._search_pairs`, shared with the deformable surface's
    bounded search). Each pair's
    distances are taken in float32 about the query block's centroid, as a running minimum
    over the target block's points (unrolled: it fuses into one loop, where XLA splits a
    minimum over a short minor axis into slow reduce-windows); each query keeps its least
    distance and, among the pairs attaining it, the least target position. Exact up to
    float32 rounding (a near-tie within ~1e-7 of the block's extent squared may pick the
    second nearest); ``sqdist`` is recomputed in the input precision.

    ``bound`` (nq, B): squared distances within which each query is known to have a target
    point (its previous partner's, in ICP; inf where none), so the reach shrinks to the
    queries' own scale (on the aligned bunny pair 2,900 pairs remain of 262,144, instead of
    7,000 from a 5 degree start without bounds).
    """
    nq, bq = queries.shape[:2]
    nt, bt = target.points.shape[:2]
    if batch < 1:
        raise ValueError(f"batch must be >= 1, got {batch}")
    near, _ = _near_blocks(queries, query_mask, target, max_distance, bound)
    centre = _centroids(queries, query_mask)
    q32 = (queries - centre[:, None, :]).astype(jnp.float32)
    far = jnp.float32(jnp.inf)
    none = jnp.int32(nt * bt)

    def visit(pair, live):
        b, c = pair // nt, pair % nt
        qb = q32[b]  # (batch, bq, 3)
        pc = (target.points[c] - centre[b][:, None, :]).astype(jnp.float32)
        pc = jnp.where((target.mask[c] & live[:, None])[..., None], pc, far)
        low = j = None
        for k in range(bt):  # running minimum over the target block's points
            dk = sum((qb[:, :, a] - pc[:, k, None, a]) ** 2 for a in range(3))
            if low is None:
                low, j = dk, jnp.zeros(dk.shape, jnp.int32)
            else:
                better = dk < low
                low, j = jnp.where(better, dk, low), jnp.where(better, k, j)
        return b, low, jnp.where(jnp.isfinite(low), c[:, None] * bt + j, none)

    _, which = _search_pairs(near.reshape(-1), batch, visit, jnp.full((nq, bq), far),
                             jnp.full((nq, bq), none), none)
    flat = jnp.minimum(which, nt * bt - 1)
    d2 = _sqdist(queries, target.points.reshape(-1, 3)[flat])
    found = (which < none) & query_mask & (d2 <= max_distance**2)
    index = target.order.reshape(-1)[flat]
    return jnp.where(found, index, target.size), jnp.where(found, d2, jnp.inf)


# ----------------------------------------------------------------------------------------
# Closed-form steps.


def transform_points(transform: Float[Array, "4 4"], points: Float[Array, "n 3"]) -> Array:
    """``R p + t`` for every point."""
    return points @ transform[:3, :3].T + transform[:3, 3]


def kabsch(p: Float[Array, "n 3"], q: Float[Array, "n 3"], w: Float[Array, " n"]
           ) -> tuple[Float[Array, "3 3"], Float[Array, "3"], Bool[Array, ""]]:
    """Weighted closed-form rigid fit (Besl & McKay's step; Kabsch/Umeyama by SVD):
    ``(R, t, ok)`` minimising ``sum w |R p + t - q|^2`` with det R = +1. ``ok`` is False
    (and the identity returned) when fewer than 3 points carry weight or the weighted
    source has no extent (all points equal, to 1e-10 of the centroid's distance from the
    origin)."""
    wsum = jnp.sum(w)
    pbar = safe_div(jnp.sum(w[:, None] * p, axis=0), wsum)
    qbar = safe_div(jnp.sum(w[:, None] * q, axis=0), wsum)
    pc, qc = p - pbar, q - qbar
    h = (w[:, None] * pc).T @ qc
    spread = safe_div(jnp.sum(w * jnp.sum(pc * pc, axis=1)), wsum)
    scale = jnp.sqrt(jnp.maximum(spread, 0.0))
    # no extent: the spread is rounding noise (relative to the centroid's size)
    ok = (jnp.sum(w > 0) >= 3) & (spread > 1e-20 * (pbar @ pbar)) & (spread > 0)
    ok = ok & jnp.all(jnp.isfinite(h))
    hs = jnp.where(ok, h / jnp.where(ok, wsum * scale**2, 1.0), jnp.eye(3))
    u, _, vt = jnp.linalg.svd(hs)
    d = jnp.sign(jnp.linalg.det(vt.T @ u.T))
    d = jnp.where(d == 0, 1.0, d)
    r = vt.T @ jnp.diag(jnp.array([1.0, 1.0, 1.0], h.dtype).at[2].set(d)) @ u.T
    r = jnp.where(ok, r, jnp.eye(3, dtype=h.dtype))
    t = jnp.where(ok, qbar - r @ pbar, 0.0)
    return r, t, ok


def point_to_plane_step(p: Float[Array, "n 3"], q: Float[Array, "n 3"], n: Float[Array, "n 3"],
                        w: Float[Array, " n"]
                        ) -> tuple[Float[Array, "3 3"], Float[Array, "3"], Bool[Array, ""]]:
    """Linearised point-to-plane step (Chen & Medioni): ``x = (omega, tau)`` minimising
    ``sum w (r + omega.(p' x n) + tau.n)^2``, r = (p - q).n, p' = p - c (rotation about the
    weighted centroid c, for conditioning); returns ``(R, t, ok)`` of the rigid motion
    ``p -> exp([omega]x)(p - c) + c + tau``. ``ok`` False (identity) when the 6 x 6 system is
    singular (fewer than 6 weighted pairs, a plane that leaves a motion unconstrained)."""
    wsum = jnp.sum(w)
    c = safe_div(jnp.sum(w[:, None] * p, axis=0), wsum)
    pc = p - c
    r = jnp.sum((p - q) * n, axis=1)
    a = jnp.concatenate([jnp.cross(pc, n), n], axis=1)  # (n, 6)
    ext = jnp.sqrt(jnp.maximum(safe_div(jnp.sum(w * jnp.sum(pc * pc, axis=1)), wsum), 0.0))
    s = jnp.where(ext > 0, ext, 1.0)
    a = a * jnp.concatenate([jnp.full(3, 1.0 / s), jnp.ones(3)]).astype(a.dtype)
    hmat = (w[:, None] * a).T @ a
    g = -(w * r) @ a
    ev = jnp.linalg.eigvalsh(hmat)
    ok = (jnp.sum(w > 0) >= 6) & (ev[0] > 1e-10 * jnp.maximum(ev[-1], 1e-300))
    ok = ok & (ext > 0) & (ext**2 > 1e-20 * (c @ c))
    ok = ok & jnp.all(jnp.isfinite(hmat)) & jnp.all(jnp.isfinite(g))
    x = jnp.linalg.solve(jnp.where(ok, hmat, jnp.eye(6, dtype=hmat.dtype)), jnp.where(ok, g, 0.0))
    omega, tau = x[:3] / s, x[3:]
    rot = rotation_from_vector(jnp.where(ok, omega, 0.0))
    t = jnp.where(ok, c + tau - rot @ c, 0.0)
    return rot, t, ok & jnp.all(jnp.isfinite(x))


def robust_weights(r: Float[Array, "*n"], loss: str, scale: float) -> Float[Array, "*n"]:
    """IRLS weights psi(r)/r of an M-estimator with scale sigma: ``none`` 1; ``huber``
    min(1, sigma/|r|); ``lorentzian`` (Nishino & Ikeuchi) 1 / (1 + (r/sigma)^2 / 2), the
    weight of rho = log(1 + (r/sigma)^2 / 2); ``tukey`` (1 - (r/sigma)^2)^2 for |r| < sigma,
    else 0."""
    z2 = (r / scale) ** 2
    if loss == "none":
        return jnp.ones_like(r)
    if loss == "huber":
        return jnp.minimum(1.0, safe_div(jnp.asarray(scale, r.dtype), jnp.abs(r)) +
                           jnp.where(r == 0, 1.0, 0.0))
    if loss == "lorentzian":
        return 1.0 / (1.0 + 0.5 * z2)
    if loss == "tukey":
        return jnp.where(z2 < 1.0, (1.0 - z2) ** 2, 0.0)
    raise ValueError(f"loss must be one of {LOSSES}, got {loss!r}")


# ----------------------------------------------------------------------------------------
# The loop.


class ICPSolution(eqx.Module):
    """Result of :func:`icp`: ``transform`` (4, 4) mapping source points onto the target
    (``q ~ R p + t``); at the final transform, by an exact search: ``rmse`` of the inlier
    correspondence distances, ``plane_rmse`` of their point-to-plane residuals (NaN-free;
    equal to ``rmse`` without normals), ``fitness`` the inlier fraction of the real source
    points, ``n_inliers``; ``steps`` taken; ``result`` a :class:`RESULTS` code."""

    transform: Array
    rmse: Array
    plane_rmse: Array
    fitness: Array
    n_inliers: Array
    steps: Array
    result: Array


class ICPOptions(NamedTuple):
    """Settings of :func:`icp`. ``max_distance``: correspondences farther apart are
    rejected. ``method``: ``point_to_point`` or ``point_to_plane``. ``tolerance``: stop when
    the relative change of the mean squared error is at most this, or after
    ``max_steps``. ``trim`` in (0, 1]: keep that fraction of the closest inliers.
    ``robust_loss`` / ``robust_scale``: IRLS weights (:func:`robust_weights`). The align
    stage fills them from ``[align]`` (``configs/thesis.toml``)."""

    max_distance: float
    method: str = "point_to_plane"
    max_steps: int = 50
    tolerance: float = 1e-6
    trim: float = 1.0
    robust_loss: str = "none"
    robust_scale: float = 1.0


class ICPSearch(NamedTuple):
    """How :func:`icp` finds closest points (results change only by round-off, or not at
    all). ``block``: the exact search's block size (:func:`point_blocks`);
    ``source_blocks`` / ``target_blocks``: prebuilt :func:`point_blocks` (to reuse across
    calls, or padded to common sizes); ``pad_to``: pad the per-point target arrays to this
    length (with the blocks' sizes, calls on different data then share one compilation).
    ``target_near`` (m, K) int: the fast search (module docstring), each target point's K
    nearest target points (entries >= m are padding), with an exact search every
    ``full_search_every`` iterations (and at the first); None: an exact search every
    iteration."""

    block: int = 64
    source_blocks: PointBlocks | None = None
    target_blocks: PointBlocks | None = None
    pad_to: int | None = None
    target_near: ArrayLike | None = None
    full_search_every: int = 5


class _Params(NamedTuple):
    method: str
    max_steps: int
    trim: float
    loss: str
    full_search_every: int  # 0: every iteration exact (no near sets)


def _moved(source: PointBlocks, transform):
    return transform_points(transform, source.points.reshape(-1, 3))


def _exact_nearest(source: PointBlocks, target: PointBlocks, moved, max_distance,
                   target_points, previous):
    """Flat (block order) nearest target indices (``target.size`` where none is within
    ``max_distance``) and squared distances, by :func:`block_nearest`, bounded by the
    distances to the ``previous`` partners (``target.size``: none)."""
    bound = partner_bound(moved, target_points, previous, target.size)
    shape = source.points.shape
    idx, d2 = block_nearest(moved.reshape(shape), source.mask, target, max_distance,
                            bound=bound.reshape(shape[:2]))
    return idx.reshape(-1), d2.reshape(-1)


def _local_nearest(moved, targets_t, near, previous, size):
    """Two hops of the near-set search from ``previous`` (indices into the target, ``size``
    = none): indices and squared distances."""
    q = moved.T
    idx = jnp.where(previous < size, previous, 0)
    # A loop, not two unrolled calls: XLA would fuse the first hop's selection into each of
    # the second hop's K gathers (measured: 11 ms instead of 2 on the bunny pair).
    idx = jax.lax.fori_loop(0, 2, lambda _, i: nearest_in_near_sets(targets_t, near, q, i), idx)
    d2 = sum((jnp.take(targets_t[j], idx) - q[j]) ** 2 for j in range(3))
    return idx, d2


def _inliers(source: PointBlocks, usable, idx, d2, size, max_distance, trim):
    """Clamped indices and the inlier mask of the correspondences."""
    found = idx < size
    safe = jnp.where(found, idx, 0)
    inlier = source.mask.reshape(-1) & found & (d2 <= max_distance**2) & usable[safe]
    if trim < 1.0:
        dd = jnp.where(inlier, d2, jnp.inf)
        k = jnp.floor(trim * jnp.sum(inlier)).astype(jnp.int32)
        cut = jnp.sort(dd)[jnp.clip(k - 1, 0, dd.shape[0] - 1)]
        inlier = inlier & (dd <= cut) & (k > 0)
    return safe, inlier


@functools.partial(jax.jit, static_argnames=("params",))
def _icp_run(source: PointBlocks, target: PointBlocks, arrays, init, numbers, params: _Params):
    """``arrays``: the target's (points, normals, usable, near sets), padded; ``numbers``:
    (max_distance, tolerance, robust scale), traced."""
    target_points, normals, usable, near = arrays
    max_distance, tolerance, scale = numbers
    point_plane = params.method == "point_to_plane"
    size = target.size
    targets_t = with_sentinel(target_points)  # sentinel at index len(target_points)
    every = params.full_search_every

    def nearest(transform, it, previous):
        moved = _moved(source, transform)
        if every == 0:
            return moved, *_exact_nearest(source, target, moved, max_distance, target_points,
                                          previous)

        def exact(_):
            return _exact_nearest(source, target, moved, max_distance, target_points,
                                  previous)

        def local(_):
            return _local_nearest(moved, targets_t, near, previous, size)

        return moved, *jax.lax.cond(it % every == 0, exact, local, None)

    def body(state):
        transform, it, mse_prev, result, previous = state
        moved, idx, d2 = nearest(transform, it, previous)
        safe, inlier = _inliers(source, usable, idx, d2, size, max_distance, params.trim)
        q, nq = target_points[safe], normals[safe]
        res = jnp.sum((moved - q) * nq, axis=1)
        count = jnp.sum(inlier)
        wres = res if point_plane else jnp.sqrt(jnp.where(inlier, d2, 0.0))
        w = jnp.where(inlier, robust_weights(wres, params.loss, scale), 0.0)
        if point_plane:
            rot, t, ok = point_to_plane_step(moved, q, nq, w)
            err = jnp.where(inlier, res**2, 0.0)
        else:
            rot, t, ok = kabsch(moved, q, w)
            err = jnp.where(inlier, d2, 0.0)
        mse = safe_div(jnp.sum(err), count.astype(err.dtype))
        step = jnp.eye(4, dtype=transform.dtype).at[:3, :3].set(rot).at[:3, 3].set(t)
        new = step @ transform
        finite = jnp.all(jnp.isfinite(new)) & jnp.isfinite(mse)
        # relative change of the MSE, or an exact fit (to rounding: 1e-12 of max_distance)
        converged = ((jnp.abs(mse_prev - mse) <= tolerance * mse)
                     | (mse <= (1e-12 * max_distance) ** 2))
        result = jnp.where(~finite, RESULTS.nonfinite,
                           jnp.where(~ok, RESULTS.degenerate_input,
                                     jnp.where(converged, RESULTS.successful, result)))
        new = jnp.where(finite & ok, new, transform)
        return new, it + 1, mse, result.astype(jnp.int32), idx

    def cond(state):
        _, it, _, result, _ = state
        return (result == RESULTS.max_steps_reached) & (it < params.max_steps)

    finite_in = jnp.all(jnp.isfinite(jnp.where(source.mask[..., None], source.points, 0.0)))
    start = jnp.where(finite_in, RESULTS.max_steps_reached, RESULTS.degenerate_input)
    previous = jnp.full(source.mask.size, size, jnp.int32)
    init_state = (init, jnp.int32(0), jnp.asarray(jnp.inf, init.dtype), start.astype(jnp.int32),
                  previous)
    transform, it, _, result, previous = jax.lax.while_loop(cond, body, init_state)

    # quality at the final transform, all inliers, by an exact search
    moved = _moved(source, transform)
    idx, d2 = _exact_nearest(source, target, moved, max_distance, target_points, previous)
    safe, inlier = _inliers(source, usable, idx, d2, size, max_distance, 1.0)
    count = jnp.sum(inlier)
    res = jnp.sum((moved - target_points[safe]) * normals[safe], axis=1)
    n = count.astype(d2.dtype)
    rmse = jnp.sqrt(safe_div(jnp.sum(jnp.where(inlier, d2, 0.0)), n))
    prmse = jnp.sqrt(safe_div(jnp.sum(jnp.where(inlier, res**2, 0.0)), n))
    fitness = safe_div(n, jnp.sum(source.mask).astype(d2.dtype))
    return ICPSolution(transform, rmse, prmse, fitness, count, it, result)


def icp(source: ArrayLike, target: ArrayLike, options: ICPOptions, *,
        target_normals: ArrayLike | None = None, source_mask: ArrayLike | None = None,
        target_usable: ArrayLike | None = None, init: ArrayLike | None = None,
        search: ICPSearch = ICPSearch(), throw: bool = False) -> ICPSolution:
    """Align ``source`` (n, 3) to ``target`` (m, 3) by ICP with ``options``
    (:class:`ICPOptions`); returns :class:`ICPSolution`.

    ``target_normals`` (m, 3) unit normals (needed for ``point_to_plane``; zero rows are
    fine where ``target_usable`` is False). ``source_mask`` (n,) real source points;
    ``target_usable`` (m,) target points a correspondence may end on (e.g. False on a range
    image's boundary, Turk & Levoy 1994: the nearest point is still searched among all).
    ``init`` (4, 4) starting transform. ``search``: how closest points are found
    (:class:`ICPSearch`). ``throw``: raise RuntimeError unless the result is
    ``successful``. A non-finite real source point or ``init`` gives ``degenerate_input``
    without running (mask such points out instead).

    Host wrapper: validates and prepares on the host, then one jitted call.
    """
    max_distance, method, max_steps, tolerance, trim, robust_loss, robust_scale = options
    block, source_blocks, target_blocks, pad_to, target_near, full_search_every = search
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    if robust_loss not in LOSSES:
        raise ValueError(f"robust_loss must be one of {LOSSES}, got {robust_loss!r}")
    if not 0.0 < trim <= 1.0:
        raise ValueError(f"trim must lie in (0, 1], got {trim}")
    if max_steps < 1:
        raise ValueError(f"max_steps must be >= 1, got {max_steps}")
    if not max_distance > 0:
        raise ValueError(f"max_distance must be > 0, got {max_distance}")
    if target_near is not None and full_search_every < 1:
        raise ValueError(f"full_search_every must be >= 1, got {full_search_every}")
    dtype = jnp.float64 if jax.config.jax_enable_x64 else jnp.float32
    src, tgt = np.asarray(source, dtype=np.float64), np.asarray(target, dtype=np.float64)
    if src.ndim != 2 or src.shape[1] != 3 or tgt.ndim != 2 or tgt.shape[1] != 3:
        raise ValueError(f"source and target must be (n, 3), got {src.shape} and {tgt.shape}")
    if tgt.shape[0] == 0 or src.shape[0] == 0:
        raise ValueError("source and target must hold points")
    if target_normals is None:
        if method == "point_to_plane":
            raise ValueError("point_to_plane needs target_normals")
        normals = np.zeros_like(tgt)
    else:
        normals = np.asarray(target_normals, dtype=np.float64)
        if normals.shape != tgt.shape:
            raise ValueError(f"target_normals must be {tgt.shape}, got {normals.shape}")
    smask = np.ones(len(src), bool) if source_mask is None else np.asarray(source_mask, bool)
    usable = np.ones(len(tgt), bool) if target_usable is None else np.asarray(target_usable,
                                                                              bool)
    if smask.shape != src.shape[:1] or usable.shape != tgt.shape[:1]:
        raise ValueError("source_mask must be (n,) and target_usable (m,)")
    usable = usable & np.isfinite(tgt).all(axis=1) & np.isfinite(normals).all(axis=1)
    init = np.eye(4) if init is None else np.asarray(init, dtype=np.float64)
    if init.shape != (4, 4):
        raise ValueError(f"init must be (4, 4), got {init.shape}")
    if not np.isfinite(src[smask]).all() or not np.isfinite(init).all():
        # not run: non-finite source points (mask them out to ignore them) or start
        zero = jnp.asarray(0.0, dtype)
        sol = ICPSolution(jnp.asarray(np.nan_to_num(init), dtype), zero, zero, zero,
                          jnp.asarray(0), jnp.int32(0), jnp.int32(RESULTS.degenerate_input))
        if throw:
            raise RuntimeError(f"icp: {RESULTS.degenerate_input.message}")
        return sol
    sblocks = point_blocks(src, smask, block=block) if source_blocks is None else source_blocks
    tblocks = point_blocks(tgt, block=block) if target_blocks is None else target_blocks
    # pad the per-point target arrays to the blocks' size (shapes from few values)
    size = max(len(tgt), tblocks.n_blocks * tblocks.block, pad_to or 0)
    pad = size - len(tgt)
    tgt_p = np.pad(np.where(np.isfinite(tgt), tgt, 0.0), ((0, pad), (0, 0)))
    nrm_p = np.pad(np.where(usable[:, None], normals, 0.0), ((0, pad), (0, 0)))
    use_p = np.pad(usable, (0, pad))
    if target_near is None:
        near, every = np.full((1, 1), size, np.int32), 0
    else:
        near = np.asarray(target_near)
        if near.ndim != 2 or near.shape[0] != len(tgt) or near.dtype.kind not in "iu":
            raise ValueError(f"target_near must be an integer ({len(tgt)}, K) array, got "
                             f"{near.dtype} {near.shape}")
        near = np.where((near >= 0) & (near < len(tgt)), near, size).astype(np.int32)
        every = int(full_search_every)
    arrays = (jnp.asarray(tgt_p, dtype), jnp.asarray(nrm_p, dtype), jnp.asarray(use_p),
              jnp.asarray(near))
    numbers = tuple(jnp.asarray(x, dtype) for x in (max_distance, tolerance, robust_scale))
    params = _Params(method, int(max_steps), float(trim), robust_loss, every)
    sol = _icp_run(sblocks, tblocks, arrays, jnp.asarray(init, dtype), numbers, params=params)
    if throw and int(sol.result) != RESULTS.successful:
        raise RuntimeError(f"icp: {RESULTS(int(sol.result)).message}")
    return sol
