"""Hierarchical clustering with static shapes: agglomerative linkage (thesis 3.1.6; SPEC 2.6),
neighbour joining, and bootstrap clade support, all jittable and vmappable.

Agglomerative clustering of n items runs n - 1 merges in a ``lax.scan`` over an n x n
distance matrix with an ``active`` mask; the merged cluster keeps the lower slot. The
distance from a new cluster i u j to every other cluster k follows the Lance-Williams update
(sizes n_i, n_j, n_k):

- ``centroid`` (the thesis's barycentre distance, eq. 3.15), on squared distances:
  d2(k, ij) = (n_i d2_ki + n_j d2_kj) / (n_i + n_j) - n_i n_j d2_ij / (n_i + n_j)^2;
  this is exactly the squared distance between barycentres when d is Euclidean. Merge
  heights are not monotone: a merge lower than an earlier one is an *inversion*, flagged.
- ``upgma`` (average linkage): d(k, ij) = (n_i d_ki + n_j d_kj) / (n_i + n_j).
- ``ward``: d2(k, ij) = ((n_k + n_i) d2_ki + (n_k + n_j) d2_kj - n_k d2_ij) / (n_i + n_j + n_k),
  heights sqrt(d2) as in ``scipy.cluster.hierarchy.linkage``.

Ids follow scipy: leaves are 0..n-1, merge t creates cluster n + t; each merge lists the
smaller id first. The pair merged is the first minimum in row-major order (ties to the
lowest slots). ``members[t]`` is the set of leaves of cluster n + t as a boolean row.

Neighbour joining (Saitou & Nei 1987) joins, among r active nodes, the pair minimising
Q_ij = (r - 2) d_ij - R_i - R_j (R_i = sum_k d_ik), with branch lengths
l_i = d_ij / 2 + (R_i - R_j) / (2 (r - 2)), l_j = d_ij - l_i, and distances to the new node
d_uk = (d_ik + d_jk - d_ij) / 2; n - 2 joins leave two nodes joined by one edge.

Bootstrap: clades are packed into uint32 words (:func:`clade_words`) and the support of a
reference clade is the fraction of replicates whose tree contains the same leaf set
(:func:`bootstrap_support`, counted batch by batch); for unrooted (NJ) trees a clade stands
for the split and is canonicalised to the side without leaf 0.
"""

from __future__ import annotations

import functools
from typing import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int, UInt32

from .results import RESULTS
from ._safe import safe_sqrt

__all__ = ["LINKAGE_METHODS", "LinkageSolution", "NJSolution", "squared_distances",
           "euclidean_distances", "linkage", "linkage_points", "neighbour_joining",
           "clade_words", "bootstrap_support"]

LINKAGE_METHODS = ("centroid", "upgma", "ward")
_SQUARED = {"centroid": True, "ward": True, "upgma": False}


class LinkageSolution(eqx.Module):
    """Result of :func:`linkage`: ``merges`` (n-1, 2) scipy ids, ``heights`` (n-1,) merge
    distances, ``sizes`` (n-1,) leaves per new cluster, ``members`` (n-1, n) leaves of each
    new cluster, ``inversions`` (n-1,) True where a height is below an earlier merge's
    (relative slack 1e-12), ``result`` a :class:`RESULTS` code (``nonfinite`` if a distance
    was NaN or infinite)."""

    merges: Int[Array, "m 2"]
    heights: Float[Array, " m"]
    sizes: Int[Array, " m"]
    members: Bool[Array, "m n"]
    inversions: Bool[Array, " m"]
    result: Int[Array, ""]


class NJSolution(eqx.Module):
    """Result of :func:`neighbour_joining`: ``joins`` (n-2, 2) ids joined at step t into
    node n + t (smaller first), ``lengths`` (n-2, 2) their branch lengths to it, ``final``
    (2,) the ids of the last two nodes, ``final_length`` the edge between them,
    ``members`` (n-2, n) leaves below each new node, ``result`` a :class:`RESULTS` code.
    Branch lengths are as computed (they can be negative on non-additive data)."""

    joins: Int[Array, "m 2"]
    lengths: Float[Array, "m 2"]
    final: Int[Array, " 2"]
    final_length: Float[Array, ""]
    members: Bool[Array, "m n"]
    result: Int[Array, ""]


def squared_distances(x: Float[Array, "n d"]) -> Float[Array, "n n"]:
    """Squared Euclidean distances between the rows of ``x`` (exact zeros on the diagonal,
    no negative round-off)."""
    diff = x[:, None, :] - x[None, :, :]
    return jnp.sum(diff * diff, axis=-1)


def euclidean_distances(x: Float[Array, "n d"]) -> Float[Array, "n n"]:
    """Euclidean distances between the rows of ``x``; finite gradients at zero distance."""
    d2 = squared_distances(x)
    ok = d2 > 0.0
    return jnp.where(ok, jnp.sqrt(jnp.where(ok, d2, 1.0)), 0.0)


def _check_square(d, what: str) -> int:
    if d.ndim != 2 or d.shape[0] != d.shape[1]:
        raise ValueError(f"{what} must be a square (n, n) matrix, got shape {d.shape}")
    if d.shape[0] < 2:
        raise ValueError(f"{what} needs at least 2 items, got {d.shape[0]}")
    return d.shape[0]


def _first_min_pair(values, mask):
    """Row-major first minimum of ``values`` over ``mask``, as (i, j) with i < j."""
    n = values.shape[0]
    flat = jnp.argmin(jnp.where(mask, values, jnp.inf).reshape(-1))
    a, b = flat // n, flat % n
    return jnp.minimum(a, b), jnp.maximum(a, b)


@functools.partial(jax.jit, static_argnames="method")
def linkage(distances: Float[Array, "n n"], method: str = "centroid") -> LinkageSolution:
    """Agglomerative clustering of a symmetric distance matrix by ``method`` (one of
    :data:`LINKAGE_METHODS`). ``centroid`` and ``ward`` assume Euclidean distances (their
    update is exact for barycentres); ``upgma`` takes any dissimilarity."""
    if method not in LINKAGE_METHODS:
        raise ValueError(f"method must be one of {LINKAGE_METHODS}, got {method!r}")
    n = _check_square(distances, "distances")
    d = jnp.asarray(distances)
    finite = jnp.all(jnp.isfinite(d))
    squared = _SQUARED[method]
    work = d * d if squared else d
    work = jnp.where(jnp.isfinite(work), work, jnp.inf)
    eye = jnp.eye(n, dtype=bool)
    init = (work, jnp.ones(n, bool), jnp.ones(n, work.dtype), jnp.arange(n),
            eye)

    def step(carry, t):
        dm, active, size, ids, members = carry
        pair_mask = active[:, None] & active[None, :] & ~eye
        i, j = _first_min_pair(dm, pair_mask)
        dij = dm[i, j]
        ni, nj = size[i], size[j]
        di, dj = dm[i], dm[j]
        if method == "centroid":
            nij = ni + nj
            new = (ni * di + nj * dj) / nij - ni * nj * dij / (nij * nij)
            new = jnp.maximum(new, 0.0)
        elif method == "ward":
            new = ((size + ni) * di + (size + nj) * dj - size * dij) / (ni + nj + size)
            new = jnp.maximum(new, 0.0)
        else:
            new = (ni * di + nj * dj) / (ni + nj)
        new = new.at[i].set(0.0)
        dm = dm.at[i, :].set(new).at[:, i].set(new)
        merged = members[i] | members[j]
        pair = jnp.stack([jnp.minimum(ids[i], ids[j]), jnp.maximum(ids[i], ids[j])])
        height = safe_sqrt(dij) if squared else dij
        carry = (dm, active.at[j].set(False), size.at[i].set(ni + nj),
                 ids.at[i].set(n + t), members.at[i].set(merged))
        return carry, (pair, height, (ni + nj).astype(jnp.int32), merged)

    _, (merges, heights, sizes, members) = jax.lax.scan(step, init, jnp.arange(n - 1))
    running = jax.lax.cummax(heights)
    earlier = jnp.concatenate([jnp.full((1,), -jnp.inf, heights.dtype), running[:-1]])
    inversions = heights < earlier - 1e-12 * jnp.maximum(jnp.abs(earlier), 1.0)
    ok = finite & jnp.all(jnp.isfinite(heights))
    result = jnp.where(ok, int(RESULTS.successful), int(RESULTS.nonfinite))
    return LinkageSolution(merges, heights, sizes, members, inversions, result)


def linkage_points(x: Float[Array, "n d"], method: str = "centroid") -> LinkageSolution:
    """:func:`linkage` of the Euclidean distances between the rows of ``x`` (the thesis's
    clustering of weighted scores, eq. 3.15, with ``method="centroid"``)."""
    return linkage(euclidean_distances(jnp.asarray(x)), method)


@jax.jit
def neighbour_joining(distances: Float[Array, "n n"]) -> NJSolution:
    """Saitou-Nei neighbour joining of a symmetric distance matrix (n >= 2); an unrooted
    tree as n - 2 joins plus the final edge."""
    n = _check_square(distances, "distances")
    d = jnp.asarray(distances)
    finite = jnp.all(jnp.isfinite(d))
    work = jnp.where(jnp.isfinite(d), d, jnp.inf)
    eye = jnp.eye(n, dtype=bool)
    init = (work, jnp.ones(n, bool), jnp.arange(n), eye)

    def step(carry, t):
        dm, active, ids, members = carry
        r = (n - t).astype(dm.dtype)
        masked = jnp.where(active[:, None] & active[None, :], dm, 0.0)
        big_r = jnp.sum(masked, axis=1)
        q = (r - 2.0) * dm - big_r[:, None] - big_r[None, :]
        i, j = _first_min_pair(q, active[:, None] & active[None, :] & ~eye)
        dij = dm[i, j]
        li = 0.5 * dij + (big_r[i] - big_r[j]) / (2.0 * (r - 2.0))
        lj = dij - li
        new = 0.5 * (dm[i] + dm[j] - dij)
        new = new.at[i].set(0.0)
        dm = dm.at[i, :].set(new).at[:, i].set(new)
        swap = ids[i] > ids[j]
        pair = jnp.where(swap, jnp.stack([ids[j], ids[i]]), jnp.stack([ids[i], ids[j]]))
        lengths = jnp.where(swap, jnp.stack([lj, li]), jnp.stack([li, lj]))
        merged = members[i] | members[j]
        carry = (dm, active.at[j].set(False), ids.at[i].set(n + t), members.at[i].set(merged))
        return carry, (pair, lengths, merged)

    (dm, active, ids, _), (joins, lengths, members) = jax.lax.scan(
        step, init, jnp.arange(n - 2))
    a, b = _first_min_pair(jnp.zeros_like(dm), active[:, None] & active[None, :] & ~eye)
    final = jnp.stack([jnp.minimum(ids[a], ids[b]), jnp.maximum(ids[a], ids[b])])
    final_length = dm[a, b]
    joins = joins.reshape(n - 2, 2)
    lengths = lengths.reshape(n - 2, 2).astype(d.dtype)
    members = members.reshape(n - 2, n)
    ok = finite & jnp.all(jnp.isfinite(lengths)) & jnp.isfinite(final_length)
    result = jnp.where(ok, int(RESULTS.successful), int(RESULTS.nonfinite))
    return NJSolution(joins, lengths, final, final_length, members, result)


def clade_words(members: Bool[Array, "c n"], *, unrooted: bool = False) -> UInt32[Array, "c w"]:
    """Pack each row's leaf set into ceil(n / 32) uint32 words (leaf l -> bit l % 32 of word
    l // 32). ``unrooted``: a clade stands for a split; rows containing leaf 0 are replaced
    by their complement first, so both sides of a split pack the same."""
    members = jnp.asarray(members, dtype=bool)
    c, n = members.shape
    if unrooted:
        members = jnp.where(members[:, :1], ~members, members)
    w = -(-n // 32)
    padded = jnp.zeros((c, w * 32), dtype=jnp.uint32).at[:, :n].set(members.astype(jnp.uint32))
    bits = jnp.left_shift(jnp.uint32(1), jnp.arange(32, dtype=jnp.uint32))
    return jnp.sum(padded.reshape(c, w, 32) * bits, axis=-1, dtype=jnp.uint32)


def bootstrap_support(data: Float[Array, "n m"], key: Array, tree_fn: Callable,
                      reference: UInt32[Array, "c w"], *, n_replicates: int,
                      batch_size: int | None = None, unrooted: bool = False) -> Array:
    """Fraction (c,) of ``n_replicates`` bootstrap replicates of ``data`` whose tree holds
    each ``reference`` clade (packed by :func:`clade_words`, ``unrooted`` as there).

    Each replicate draws the m columns (feature dimensions) with replacement (Felsenstein's
    bootstrap over characters) and calls ``tree_fn(resampled)``, which must return a (c, n)
    boolean ``members`` array (e.g. ``linkage_points(...).members`` of its weighted
    scores). Replicates run ``batch_size`` at a time (vmapped; None = all at once) in a
    ``lax.scan`` that keeps only the counts, so memory holds one batch of trees, not all
    replicates'; the last batch is padded with a repeated key and the padding not counted.
    """
    if n_replicates < 1:
        raise ValueError(f"n_replicates must be positive, got {n_replicates}")
    data = jnp.asarray(data)
    m = data.shape[1]
    keys = jax.random.split(key, n_replicates)
    size = n_replicates if batch_size is None else max(1, min(batch_size, n_replicates))
    n_batches = -(-n_replicates // size)
    pad = n_batches * size - n_replicates
    keys = jnp.concatenate([keys, jnp.repeat(keys[-1:], pad, axis=0)])
    keys = keys.reshape(n_batches, size, *keys.shape[1:])
    counted = (jnp.arange(n_batches * size) < n_replicates).reshape(n_batches, size)

    def holds(k):
        cols = jax.random.randint(k, (m,), 0, m)
        words = clade_words(tree_fn(data[:, cols]), unrooted=unrooted)
        return jnp.any(jnp.all(reference[:, None, :] == words[None], axis=-1), axis=-1)

    def batch(count, xs):
        batch_keys, keep = xs
        hits = jax.vmap(holds)(batch_keys) & keep[:, None]
        return count + jnp.sum(hits, axis=0, dtype=jnp.int32), None

    count, _ = jax.lax.scan(batch, jnp.zeros(reference.shape[0], jnp.int32), (keys, counted))
    return count.astype(jnp.result_type(float)) / n_replicates
