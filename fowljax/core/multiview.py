"""Simultaneous multi-view registration (Nishino & Ikeuchi 2002; thesis 2.2; SPEC 1).

All k views are adjusted together. For every ordered pair (i, j) of overlapping views, each
point p of view i (sensor frame) is paired with its closest point q of view j, and the
point-to-plane residual in the world frame is

    r = (T_i p - T_j q) . (R_j n_q),

with n_q view j's normal at q. One iteration linearises every pose as a small world-frame
motion ``T_i <- [exp([omega_i]x), c + tau_i - exp([omega_i]x) c] T_i`` (rotation about the
data's centre c, for conditioning); to first order r changes by ``a . (x_i - x_j)`` with
``a = [(P - c) x N, N]`` (P = T_i p, N = R_j n_q: the same rigid motion of both views leaves
r unchanged), and minimises the robust (IRLS) objective

    sum over pairs and correspondences of  w(r) (r + a . (x_i - x_j))^2,

w the M-estimator weight of the current residual (Lorentzian by default, scale sigma, as in
Nishino & Ikeuchi), with view ``fixed`` held (the gauge). The 6k x 6k normal equations are
assembled from one 6 x 6 sum per pair; a view with no correspondences keeps its pose (a
small damping makes its block regular). The iterations run in one jitted, bounded
``lax.while_loop``; it stops when the relative change of the weighted error is below
``tolerance`` (``successful``) or after ``max_steps`` (``max_steps_reached``).

Closest points use :func:`fowljax.core.icp.block_nearest` in the target view's own frame
(its blocks are built once): the source points are moved by ``T_j^-1 T_i``. From the
second iteration on, each pair's previous closest points bound its search (the same
answers, from far fewer block pairs).
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike

from .results import RESULTS
from ._safe import safe_div
from .icp import (LOSSES, PointBlocks, block_nearest, partner_bound, robust_weights,
                  rotation_from_vector, transform_points)

__all__ = ["MultiviewSolution", "ClosestTargets", "multiview_refine", "relative_transforms"]


class MultiviewSolution(eqx.Module):
    """Result of :func:`multiview_refine`: ``poses`` (k, 4, 4) sensor-to-world; at the final
    poses, per view as the source of its pairs: ``residual`` (k,) RMS point-to-plane
    residual of the inliers, ``n_inliers`` (k,); per pair: ``pair_residual`` (P,) mean
    absolute point-to-plane residual, ``pair_inliers`` (P,); ``steps`` taken; ``result`` a
    :class:`RESULTS` code."""

    poses: Array
    residual: Array
    n_inliers: Array
    pair_residual: Array
    pair_inliers: Array
    steps: Array
    result: Array


class ClosestTargets(NamedTuple):
    """The points each of k views is searched in: ``blocks`` their stacked
    :class:`PointBlocks` (sensor frames, common sizes), ``points`` (k, m, 3) (padded),
    ``normals`` (k, m, 3) unit normals, ``usable`` (k, m) (False on padding and boundary
    points)."""

    blocks: PointBlocks
    points: ArrayLike
    normals: ArrayLike
    usable: ArrayLike


class _Params(NamedTuple):
    max_steps: int
    loss: str
    fixed: int


def relative_transforms(poses: ArrayLike, pairs: ArrayLike) -> Array:
    """``T_j^-1 T_i`` (P, 4, 4) for every pair (i, j): view i's sensor frame into view j's."""
    poses, pairs = jnp.asarray(poses), jnp.asarray(pairs)
    ti, tj = poses[pairs[:, 0]], poses[pairs[:, 1]]
    rj_t = jnp.swapaxes(tj[:, :3, :3], 1, 2)
    inv = jnp.zeros_like(tj).at[:, :3, :3].set(rj_t)
    inv = inv.at[:, :3, 3].set(-jnp.einsum("pij,pj->pi", rj_t, tj[:, :3, 3])).at[:, 3, 3].set(1)
    return inv @ ti


def _take(blocks: PointBlocks, i) -> PointBlocks:
    return jax.tree.map(lambda x: x[i], blocks)


def _pair_terms(sources, targets: ClosestTargets, poses, pair, previous, centre, max_distance,
                scale, params: _Params):
    """One pair's 6 x 6 normal matrix, right-hand side, statistics and closest points
    (which bound the next iteration's search: ``previous``, ``tgt.size`` where none)."""
    tpoints, tnormals, tusable = targets.points, targets.normals, targets.usable
    i, j = pair[0], pair[1]
    src, tgt = _take(sources, i), _take(targets.blocks, j)
    ti, tj = poses[i], poses[j]
    rel = relative_transforms(poses, pair[None])[0]
    flat = transform_points(rel, src.points.reshape(-1, 3))
    local = flat.reshape(src.points.shape)
    bound = partner_bound(flat, tpoints[j], previous, tgt.size)
    idx, d2 = block_nearest(local, src.mask, tgt, max_distance,
                            bound=bound.reshape(src.mask.shape))
    idx, d2 = idx.reshape(-1), d2.reshape(-1)
    found = idx < tgt.size
    safe = jnp.where(found, idx, 0)
    inlier = src.mask.reshape(-1) & found & (d2 <= max_distance**2) & tusable[j][safe]
    p_world = transform_points(ti, src.points.reshape(-1, 3))
    q_world = transform_points(tj, tpoints[j][safe])
    n_world = tnormals[j][safe] @ tj[:3, :3].T
    s, g, stats = plane_terms(p_world, q_world, n_world, inlier, centre,
                              lambda r: robust_weights(r, params.loss, scale))
    return s, g, stats, idx


def plane_terms(p, q, n, inlier, centre, weights):
    """One pair's point-to-plane normal equations about ``centre``: residuals r = (p - q) . n
    of the ``inlier`` pairs, weights ``weights(r)``, rows [(p - centre) x n, n]; returns
    (S, g, (weighted sum r^2, sum r^2, sum |r|, count))."""
    r = jnp.sum((p - q) * n, axis=1)
    w = jnp.where(inlier, weights(r), 0.0)
    a = jnp.concatenate([jnp.cross(p - centre, n), n], axis=1)
    s = (w[:, None] * a).T @ a
    g = (w * r) @ a
    count = jnp.sum(inlier)
    stats = (jnp.sum(w * r * r), jnp.sum(jnp.where(inlier, r * r, 0.0)),
             jnp.sum(jnp.where(inlier, jnp.abs(r), 0.0)), count)
    return s, g, stats


def _pose_step(s, g, stats, poses, pairs, centre, col, fixed: int):
    """One Gauss-Newton step of all poses from the per-pair 6 x 6 terms ``s``, ``g`` (P, ...)
    (rotation columns scaled by ``col`` for conditioning; view ``fixed`` held):
    ``(new poses, weighted mean squared error, finite, no_data)``."""
    k = poses.shape[0]
    dtype = poses.dtype
    s = s * col[None, :, None] * col[None, None, :]
    g = g * col[None, :]
    h = jnp.zeros((k, k, 6, 6), dtype)
    i, j = pairs[:, 0], pairs[:, 1]
    h = h.at[i, i].add(s).at[j, j].add(s).at[i, j].add(-s).at[j, i].add(-s)
    b = jnp.zeros((k, 6), dtype).at[i].add(-g).at[j].add(g)
    eye = jnp.eye(k, dtype=bool)[:, :, None, None] * jnp.eye(6, dtype=dtype)
    diag = jnp.einsum("iijj->ij", h)
    damping = 1e-9 * jnp.maximum(jnp.max(diag), 1e-300)
    is_fixed = jnp.arange(k) == fixed
    # gauge: the fixed view's rows and columns become the identity
    keep = ~is_fixed
    h = jnp.where(keep[:, None, None, None] & keep[None, :, None, None], h, 0.0)
    h = h + eye * jnp.where(is_fixed, 1.0, damping)[:, None, None, None]
    b = jnp.where(keep[:, None], b, 0.0)
    hmat = h.transpose(0, 2, 1, 3).reshape(6 * k, 6 * k)
    x = jnp.linalg.solve(hmat, b.reshape(-1)).reshape(k, 6) * col[None, :]
    x = jnp.where(keep[:, None], x, 0.0)
    rot = jax.vmap(rotation_from_vector)(x[:, :3])
    t = centre + x[:, 3:] - jnp.einsum("kij,j->ki", rot, centre)
    step = jnp.zeros((k, 4, 4), dtype).at[:, :3, :3].set(rot).at[:, :3, 3].set(t)
    step = step.at[:, 3, 3].set(1.0)
    new = step @ poses
    werr = jnp.sum(stats[0]) / jnp.maximum(jnp.sum(stats[3]), 1).astype(dtype)
    finite = jnp.all(jnp.isfinite(new)) & jnp.isfinite(werr)
    no_data = jnp.sum(stats[3]) == 0
    return new, werr, finite, no_data


@functools.partial(jax.jit, static_argnames=("params",))
def _refine(sources, targets: ClosestTargets, poses, pairs, centre, extent, max_distance,
            tolerance, scale, params: _Params):
    k = poses.shape[0]
    dtype = poses.dtype
    # columns for the rotation scaled by the extent, for conditioning
    col = jnp.concatenate([jnp.full(3, 1.0 / extent), jnp.ones(3)]).astype(dtype)

    def terms(poses, previous):
        return jax.lax.map(lambda a: _pair_terms(
            sources, targets, poses, a[0], a[1], centre, max_distance, scale, params),
            (pairs, previous))

    def body(state):
        poses, it, err_prev, result, previous = state
        s, g, stats, previous = terms(poses, previous)
        new, werr, finite, no_data = _pose_step(s, g, stats, poses, pairs, centre, col,
                                                params.fixed)
        converged = jnp.abs(err_prev - werr) <= tolerance * werr
        result = jnp.where(~finite, RESULTS.nonfinite,
                           jnp.where(no_data, RESULTS.degenerate_input,
                                     jnp.where(converged, RESULTS.successful, result)))
        new = jnp.where(finite & ~no_data, new, poses)
        return new, it + 1, werr, result.astype(jnp.int32), previous

    def cond(state):
        _, it, _, result, _ = state
        return (result == RESULTS.max_steps_reached) & (it < params.max_steps)

    none = jnp.full((pairs.shape[0], sources.mask[0].size), jnp.max(targets.blocks.size),
                    jnp.int32)
    init = (poses, jnp.int32(0), jnp.asarray(jnp.inf, dtype),
            jnp.int32(RESULTS.max_steps_reached), none)
    if params.max_steps > 0:
        poses, it, _, result, previous = jax.lax.while_loop(cond, body, init)
    else:
        poses, it, _, result, previous = init
    _, _, stats, _ = terms(poses, previous)
    return multiview_solution(poses, stats, pairs, k, it, result)


def multiview_solution(poses, stats, pairs, k: int, steps, result) -> "MultiviewSolution":
    """The :class:`MultiviewSolution` from the final per-pair statistics ``stats`` =
    (_, squared residual sum, mean |residual|, pair count) of ``pairs`` over ``k`` views:
    per-view RMS residuals over the pairs a view is the source of."""
    _, sq, ab, count = stats
    dtype = poses.dtype
    src = pairs[:, 0]
    view_sq = jnp.zeros(k, dtype).at[src].add(sq)
    view_n = jnp.zeros(k, jnp.int32).at[src].add(count.astype(jnp.int32))
    residual = jnp.sqrt(safe_div(view_sq, view_n.astype(dtype)))
    return MultiviewSolution(poses, residual, view_n, safe_div(ab, count.astype(dtype)), count,
                             steps, result)


def multiview_refine(sources: PointBlocks, targets: ClosestTargets, poses: ArrayLike,
                     pairs: ArrayLike, *, max_distance: float, fixed: int = 0,
                     max_steps: int = 30, tolerance: float = 1e-6,
                     robust_loss: str = "lorentzian", robust_scale: float = 1.0
                     ) -> MultiviewSolution:
    """Refine the poses (k, 4, 4) of k views together; returns :class:`MultiviewSolution`.

    ``sources``: stacked :class:`PointBlocks` (k views, sensor frames, common sizes) of the
    points each view contributes; ``targets``: the points each view is searched in
    (:class:`ClosestTargets`). ``pairs`` (P, 2): ordered (source view, target view) pairs
    to use, typically the overlapping ones both ways. ``max_distance``: correspondences
    farther apart are rejected. ``fixed``: the gauge view. ``robust_loss`` /
    ``robust_scale`` (in the data's units): IRLS weights
    (:func:`fowljax.core.icp.robust_weights`). ``max_steps`` 0 only evaluates the
    residuals at ``poses``.
    """
    if robust_loss not in LOSSES:
        raise ValueError(f"robust_loss must be one of {LOSSES}, got {robust_loss!r}")
    poses = jnp.asarray(poses)
    k = poses.shape[0]
    pairs_np = np.asarray(pairs, dtype=np.int32).reshape(-1, 2)
    blocks = targets.blocks
    if poses.shape != (k, 4, 4) or sources.points.shape[0] != k or blocks.points.shape[0] != k:
        raise ValueError(f"poses must be (k, 4, 4) with k views of sources and targets, got "
                         f"{poses.shape}, {sources.points.shape[0]}, {blocks.points.shape[0]}")
    if len(pairs_np) == 0:
        raise ValueError("pairs is empty: no overlapping views to register")
    if (pairs_np < 0).any() or (pairs_np >= k).any() or (pairs_np[:, 0] == pairs_np[:, 1]).any():
        raise ValueError("pairs must hold distinct view indices in 0..k-1")
    if not 0 <= fixed < k:
        raise ValueError(f"fixed must be in 0..{k - 1}, got {fixed}")
    if max_steps < 0:
        raise ValueError(f"max_steps must be >= 0, got {max_steps}")
    targets = ClosestTargets(blocks, jnp.asarray(targets.points, poses.dtype),
                             jnp.asarray(targets.normals, poses.dtype),
                             jnp.asarray(targets.usable, bool))
    world = jnp.einsum("kij,kbj->kbi", poses[:, :3, :3], sources.points.reshape(k, -1, 3)) \
        + poses[:, None, :3, 3]
    m = sources.mask.reshape(k, -1)
    centre = jnp.sum(jnp.where(m[..., None], world, 0.0), axis=(0, 1)) / jnp.sum(m)
    extent = jnp.sqrt(jnp.sum(jnp.where(m, jnp.sum((world - centre) ** 2, -1), 0.0))
                      / jnp.sum(m))
    extent = jnp.where(extent > 0, extent, 1.0)
    params = _Params(int(max_steps), robust_loss, int(fixed))
    return _refine(sources, targets, poses, jnp.asarray(pairs_np), centre, extent,
                   jnp.asarray(max_distance, poses.dtype), jnp.asarray(tolerance, poses.dtype),
                   jnp.asarray(robust_scale, poses.dtype), params=params)
