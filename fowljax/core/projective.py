"""Projective data association for range images (Blais & Levine 1995; Rusinkiewicz & Levoy
2001, "Efficient variants of the ICP algorithm"): pairwise ICP and multi-view refinement on
pinhole grids (thesis 2.2; SPEC 1 "Alignment").

A pinhole range image is a pixel grid: the point of pixel (row i, column j) lies on the ray
``((j - cx) / f, (cy - i) / f, -1)`` of the sensor frame (``fowljax.scan.rig.render.Camera``;
the sensor looks along -z). A point ``x`` (in the target view's sensor frame, ``x_z < 0``)
therefore projects to the pixel

    j = cx + f x_x / (-x_z),    i = cy - f x_y / (-x_z),

rounded to the nearest centre; its correspondence is that pixel's point and normal, or, with
``window`` w > 0, the nearest (point-to-point) of the (2w + 1)^2 pixels around it. One gather
per candidate, no search: O(1) per point. A pair is kept when the target pixel is usable (a
grid normal exists), the two points lie within ``max_distance`` and their normals (both in
the world frame) agree to within ``acos(normal_cos)``, which also rejects a point of the
source that the target view sees from behind or that an occluder hides.

:func:`projective_icp` registers one view (its world points) against the views already
placed (every target view projected, all pairs in one point-to-plane step,
:func:`fowljax.core.icp.point_to_plane_step`); :func:`multiview_projective` refines all poses
together over ordered view pairs, the Nishino & Ikeuchi objective of
:mod:`fowljax.core.multiview` with projective pairs instead of closest points. Both run in
one jitted, bounded ``lax.while_loop`` with a :class:`RESULTS` code; pairs are vmapped,
shapes static (views padded to a common point count, masked).
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Bool, Float, Int

from .results import RESULTS
from ._safe import safe_div
from .icp import ICPSolution, LOSSES, point_to_plane_step, robust_weights, transform_points
from .multiview import MultiviewSolution, _pose_step, multiview_solution, plane_terms

__all__ = ["PinholeGrids", "ProjectiveOptions", "project_to_pixels", "projective_nearest",
           "projective_icp", "multiview_projective", "rigid_inverse"]


def rigid_inverse(t: Float[Array, "4 4"]) -> Array:
    """``[R^T, -R^T t]`` of a rigid transform."""
    rt = t[:3, :3].T
    return jnp.eye(4, dtype=t.dtype).at[:3, :3].set(rt).at[:3, 3].set(-rt @ t[:3, 3])


def project_to_pixels(points: Float[Array, "n 3"], intrinsics: Float[Array, "3"]
                      ) -> tuple[Float[Array, " n"], Float[Array, " n"], Bool[Array, " n"]]:
    """Pinhole projection of sensor-frame points: ``(row, col, in_front)`` with
    ``col = cx + f x / (-z)``, ``row = cy - f y / (-z)`` (``intrinsics = (f, cx, cy)``);
    ``in_front`` where ``-z > 0`` (elsewhere row and col are finite but meaningless)."""
    f, cx, cy = intrinsics[0], intrinsics[1], intrinsics[2]
    depth = -points[:, 2]
    front = depth > 0
    d = jnp.where(front, depth, 1.0)
    return cy - f * points[:, 1] / d, cx + f * points[:, 0] / d, front


def projective_nearest(points: Float[Array, "n 3"], mask: Bool[Array, " n"],
                       grid: Float[Array, "m 3"], usable: Bool[Array, " m"],
                       intrinsics: Float[Array, "3"], shape: tuple[int, int], window: int = 0,
                       offset: Int[Array, ""] | int = 0
                       ) -> tuple[Int[Array, " n"], Float[Array, " n"]]:
    """Projective correspondence of every point (target sensor frame): ``(pixel, sqdist)``,
    ``pixel`` the row-major index into the flat grid (H*W; ``H*W`` where none) of the usable
    pixel nearest the point among the (2 ``window`` + 1)^2 around its projection, and the
    squared distance to that pixel's point (inf where none). ``grid`` (H*W, 3) the target's
    points, ``usable`` (H*W,) pixels a pair may end on; ``shape`` = (H, W), static.
    ``offset``: where the view's pixels start in ``grid`` and ``usable`` when they hold
    several views' grids one after the other (a gather from the stack, no copy of a view's
    grid under ``vmap``)."""
    h, w = shape
    row, col, front = project_to_pixels(points, intrinsics)
    front = front & mask
    big = jnp.asarray(4.0 * (h + w + 2 * window + 4), row.dtype)  # keep the int cast in range
    r0 = jnp.round(jnp.clip(row, -big, big)).astype(jnp.int32)
    c0 = jnp.round(jnp.clip(col, -big, big)).astype(jnp.int32)
    best = jnp.full(points.shape[:1], h * w, jnp.int32)
    best_d2 = jnp.full(points.shape[:1], jnp.inf, points.dtype)
    for di in range(-window, window + 1):  # static, (2w + 1)^2 gathers
        for dj in range(-window, window + 1):
            r, c = r0 + di, c0 + dj
            inside = front & (r >= 0) & (r < h) & (c >= 0) & (c < w)
            pix = jnp.where(inside, r * w + c, 0)
            ok = inside & usable[pix + offset]
            d2 = jnp.where(ok, jnp.sum((points - grid[pix + offset]) ** 2, axis=1), jnp.inf)
            better = d2 < best_d2
            best = jnp.where(better, pix, best)
            best_d2 = jnp.where(better, d2, best_d2)
    return best, best_d2


class PinholeGrids(NamedTuple):
    """k pinhole range images as targets: ``grids`` (k, H*W, 3) the sensor-frame points of
    each view's grid (row-major), ``normals`` (k, H*W, 3) their unit normals, ``usable``
    (k, H*W) the pixels with a normal, ``intrinsics`` (k, 3) = (f, cx, cy) in pixels,
    ``shape`` (H, W)."""

    grids: ArrayLike
    normals: ArrayLike
    usable: ArrayLike
    intrinsics: ArrayLike
    shape: tuple[int, int]


class ProjectiveOptions(NamedTuple):
    """Settings of a projective registration: pairs beyond ``max_distance`` or with
    normals less aligned than ``normal_cos`` are rejected; ``window`` the pixel neighbourhood
    searched around each projection (:func:`projective_nearest`); the pairs are weighted by
    ``robust_loss`` / ``robust_scale`` (:func:`fowljax.core.icp.robust_weights`). A loop
    stops after ``max_steps``, when the relative change of its error is at most
    ``tolerance``, or when no point moves by more than ``step_tolerance`` (data units) in a
    step. The align stage fills them from ``[align]`` (``configs/thesis.toml``)."""

    max_distance: float
    max_steps: int
    tolerance: float
    step_tolerance: float
    robust_loss: str
    robust_scale: float
    normal_cos: float
    window: int


class _Targets(NamedTuple):
    grids: Array      # (k * H*W, 3) sensor-frame points, view after view
    normals: Array    # (k * H*W, 3) sensor-frame unit normals
    usable: Array     # (k * H*W,)
    intrinsics: Array  # (k, 3)


class _Numbers(NamedTuple):
    """The traced settings of a run (one compilation for all their values)."""

    max_distance: Array
    tolerance: Array
    step_tolerance: Array
    scale: Array
    normal_cos: Array
    loss: Array            # index into LOSSES
    max_steps: Array
    fixed: Array           # the gauge view (multi-view only)


def _numbers(options: ProjectiveOptions, dtype, fixed: int = 0) -> _Numbers:
    if options.robust_loss not in LOSSES:
        raise ValueError(f"robust_loss must be one of {LOSSES}, got {options.robust_loss!r}")
    f = [jnp.asarray(x, dtype) for x in (options.max_distance, options.tolerance,
                                         options.step_tolerance, options.robust_scale,
                                         options.normal_cos)]
    return _Numbers(*f, jnp.int32(LOSSES.index(options.robust_loss)),
                    jnp.int32(options.max_steps), jnp.int32(fixed))


def _pairs_into(target: _Targets, j, pose_j, world, world_normals, mask, max_distance,
                normal_cos, shape, window):
    """World-frame points, their projective partners in view ``j`` (world frame: point,
    normal) and the inlier mask."""
    hw = shape[0] * shape[1]
    local = transform_points(rigid_inverse(pose_j), world)
    pix, d2 = projective_nearest(local, mask, target.grids, target.usable,
                                 target.intrinsics[j], shape, window, j * hw)
    found = pix < hw
    safe = jnp.where(found, pix, 0) + j * hw
    q = transform_points(pose_j, target.grids[safe])
    n = target.normals[safe] @ pose_j[:3, :3].T
    agree = jnp.sum(world_normals * n, axis=1) >= normal_cos
    inlier = mask & found & (d2 <= max_distance**2) & agree
    return q, n, d2, inlier


def _targets(t: PinholeGrids, poses, dtype) -> tuple[_Targets, tuple[int, int]]:
    """Validated target arrays (still (k, H*W, ...); flattened inside ``jit``, where that
    is free: outside, every call would copy the grids) and the grid shape."""
    h, w = shape = (int(t.shape[0]), int(t.shape[1]))
    k = poses.shape[0]
    gs, ns, us = jnp.shape(t.grids), jnp.shape(t.normals), jnp.shape(t.usable)
    if gs != (k, h * w, 3) or ns != (k, h * w, 3) or us != (k, h * w) or \
            jnp.shape(t.intrinsics) != (k, 3) or poses.shape != (k, 4, 4):
        raise ValueError(f"targets must be grids (k, H*W, 3), normals (k, H*W, 3), usable "
                         f"(k, H*W), intrinsics (k, 3), poses (k, 4, 4) with (H, W) = {shape};"
                         f" got {gs}, {ns}, {us}, {jnp.shape(t.intrinsics)}, {poses.shape}")
    return _Targets(jnp.asarray(t.grids, dtype), jnp.asarray(t.normals, dtype),
                    jnp.asarray(t.usable, bool), jnp.asarray(t.intrinsics, dtype)), shape


def _flat(t: _Targets) -> _Targets:
    return _Targets(t.grids.reshape(-1, 3), t.normals.reshape(-1, 3), t.usable.reshape(-1),
                    t.intrinsics)


class _ICPParams(NamedTuple):
    shape: tuple
    window: int


def _weights(r, code, scale):
    """:func:`fowljax.core.icp.robust_weights` of the loss ``LOSSES[code]``, ``code``
    traced (one compilation for every loss)."""
    return jnp.select([code == i for i in range(len(LOSSES))],
                      [robust_weights(r, loss, scale) for loss in LOSSES])


@functools.partial(jax.jit, static_argnames=("params",))
def _icp_run(source, target: _Targets, target_poses, active, init, num: _Numbers,
             params: _ICPParams):
    points, normals, mask = source
    k = target_poses.shape[0]
    target = _flat(target)

    def correspond(transform):
        world = transform_points(transform, points)
        wn = normals @ transform[:3, :3].T

        def one(j):
            q, n, d2, inlier = _pairs_into(target, j, target_poses[j], world, wn, mask,
                                           num.max_distance, num.normal_cos, params.shape,
                                           params.window)
            return q, n, d2, inlier & active[j]

        q, n, d2, inlier = jax.vmap(one)(jnp.arange(k))
        p = jnp.broadcast_to(world, q.shape)
        return p.reshape(-1, 3), q.reshape(-1, 3), n.reshape(-1, 3), d2.reshape(-1), \
            inlier.reshape(-1)

    def body(state):
        transform, it, mse_prev, result = state
        p, q, n, _, inlier = correspond(transform)
        res = jnp.sum((p - q) * n, axis=1)
        w = jnp.where(inlier, _weights(res, num.loss, num.scale), 0.0)
        rot, t, ok = point_to_plane_step(p, q, n, w)
        mse = safe_div(jnp.sum(jnp.where(inlier, res**2, 0.0)),
                       jnp.sum(inlier).astype(res.dtype))
        step = jnp.eye(4, dtype=transform.dtype).at[:3, :3].set(rot).at[:3, 3].set(t)
        new = step @ transform
        finite = jnp.all(jnp.isfinite(new)) & jnp.isfinite(mse)
        # the largest displacement the step gives a source point
        moved = jnp.sqrt(jnp.max(jnp.where(inlier, jnp.sum((p @ rot.T + t - p) ** 2, 1), 0.0)))
        converged = ((jnp.abs(mse_prev - mse) <= num.tolerance * mse)
                     | (mse <= (1e-12 * num.max_distance) ** 2) | (moved <= num.step_tolerance))
        result = jnp.where(~finite, RESULTS.nonfinite,
                           jnp.where(~ok, RESULTS.degenerate_input,
                                     jnp.where(converged, RESULTS.successful, result)))
        new = jnp.where(finite & ok, new, transform)
        return new, it + 1, mse, result.astype(jnp.int32)

    def cond(state):
        return (state[3] == RESULTS.max_steps_reached) & (state[1] < num.max_steps)

    state = (init, jnp.int32(0), jnp.asarray(jnp.inf, init.dtype),
             jnp.int32(RESULTS.max_steps_reached))
    transform, it, _, result = jax.lax.while_loop(cond, body, state)
    p, q, n, d2, inlier = correspond(transform)
    count = jnp.sum(inlier)
    c = count.astype(d2.dtype)
    rmse = jnp.sqrt(safe_div(jnp.sum(jnp.where(inlier, d2, 0.0)), c))
    res = jnp.sum((p - q) * n, axis=1)
    prmse = jnp.sqrt(safe_div(jnp.sum(jnp.where(inlier, res**2, 0.0)), c))
    # fitness: source points with a partner in at least one target view
    any_pair = jnp.any(inlier.reshape(k, -1), axis=0)
    fitness = safe_div(jnp.sum(any_pair).astype(d2.dtype), jnp.sum(mask).astype(d2.dtype))
    return ICPSolution(transform, rmse, prmse, fitness, count, it, result)


def projective_icp(points: ArrayLike, normals: ArrayLike, mask: ArrayLike,
                   targets: PinholeGrids, target_poses: ArrayLike,
                   options: ProjectiveOptions, *, active: ArrayLike | None = None,
                   init: ArrayLike | None = None) -> ICPSolution:
    """Point-to-plane ICP of one view against k pinhole target views by projective
    association; returns :class:`fowljax.core.icp.ICPSolution` (``transform`` a world-frame
    motion: the source's world points ``p`` go to ``R p + t``).

    ``points`` (n, 3) and unit ``normals`` (n, 3) of the source in the world frame, ``mask``
    (n,) real ones; ``targets`` the k views' grids, ``target_poses`` (k, 4, 4)
    sensor-to-world, ``active`` (k,) the targets to use (default all). Every source point
    pairs with one pixel in each active target (:func:`projective_nearest`); the pairs that
    ``options`` keeps (:class:`ProjectiveOptions`), weighted by its robust loss, give one
    point-to-plane step. Stops when the relative change of the mean squared point-to-plane
    residual is at most ``options.tolerance`` (``successful``), after
    ``options.max_steps``, on a non-finite value or a singular step
    (``degenerate_input``).
    """
    o = options
    if o.max_steps < 1 or not o.max_distance > 0 or o.window < 0:
        raise ValueError(f"need max_steps >= 1, max_distance > 0, window >= 0; got "
                         f"{o.max_steps}, {o.max_distance}, {o.window}")
    dtype = jnp.float64 if jax.config.jax_enable_x64 else jnp.float32
    num = _numbers(o, dtype)
    tp = jnp.asarray(target_poses, dtype)
    target, shape = _targets(targets, tp, dtype)
    p = jnp.asarray(points, dtype)
    if p.ndim != 2 or p.shape[1] != 3 or jnp.shape(normals) != p.shape or \
            jnp.shape(mask) != p.shape[:1]:
        raise ValueError(f"points and normals must be (n, 3) and mask (n,), got {p.shape}, "
                         f"{jnp.shape(normals)}, {jnp.shape(mask)}")
    k = tp.shape[0]
    act = jnp.ones(k, bool) if active is None else jnp.asarray(active, bool)
    init = jnp.eye(4, dtype=dtype) if init is None else jnp.asarray(init, dtype)
    source = (p, jnp.asarray(normals, dtype), jnp.asarray(mask, bool))
    return _icp_run(source, target, tp, act, init, num, params=_ICPParams(shape, int(o.window)))


# ----------------------------------------------------------------------------------------
# Multi-view.


class _MVParams(NamedTuple):
    shape: tuple
    window: int


def _mv_pair_terms(sources, target: _Targets, poses, pair, use, centre, num: _Numbers,
                   params: _MVParams):
    """One ordered pair's 6 x 6 normal matrix, right-hand side and statistics (the terms of
    :mod:`fowljax.core.multiview`, projective pairs)."""
    points, normals, masks = sources
    i, j = pair[0], pair[1]
    ti = poses[i]
    world = transform_points(ti, points[i])
    wn = normals[i] @ ti[:3, :3].T
    q, n, _, inlier = _pairs_into(target, j, poses[j], world, wn, masks[i], num.max_distance,
                                  num.normal_cos, params.shape, params.window)
    return plane_terms(world, q, n, inlier & use, centre,
                       lambda r: _weights(r, num.loss, num.scale))


@functools.partial(jax.jit, static_argnames=("params",))
def _mv_run(sources, target: _Targets, poses, pairs, pair_use, centre, extent, num: _Numbers,
            params: _MVParams):
    k = poses.shape[0]
    target = _flat(target)
    dtype = poses.dtype
    col = jnp.concatenate([jnp.full(3, 1.0 / extent), jnp.ones(3)]).astype(dtype)

    def terms(poses):
        return jax.vmap(lambda pair, use: _mv_pair_terms(
            sources, target, poses, pair, use, centre, num, params))(pairs, pair_use)

    def body(state):
        poses, it, err_prev, result = state
        s, g, stats = terms(poses)
        new, werr, finite, no_data = _pose_step(s, g, stats, poses, pairs, centre, col,
                                                num.fixed)
        # largest displacement of a point within ``extent`` of the centre, over the views
        delta = jnp.einsum("kij,kjl->kil", new, jnp.linalg.inv(poses))
        angle = jnp.sqrt(jnp.sum((delta[:, :3, :3] - jnp.eye(3, dtype=dtype)) ** 2,
                                 axis=(1, 2)) / 2.0)
        shift = jnp.linalg.norm(delta[:, :3, :3] @ centre + delta[:, :3, 3] - centre, axis=1)
        moved = jnp.max(angle * extent + shift)
        converged = ((jnp.abs(err_prev - werr) <= num.tolerance * werr)
                     | (moved <= num.step_tolerance))
        result = jnp.where(~finite, RESULTS.nonfinite,
                           jnp.where(no_data, RESULTS.degenerate_input,
                                     jnp.where(converged, RESULTS.successful, result)))
        new = jnp.where(finite & ~no_data, new, poses)
        return new, it + 1, werr, result.astype(jnp.int32)

    def cond(state):
        return (state[3] == RESULTS.max_steps_reached) & (state[1] < num.max_steps)

    init = (poses, jnp.int32(0), jnp.asarray(jnp.inf, dtype),
            jnp.int32(RESULTS.max_steps_reached))
    poses, it, _, result = jax.lax.while_loop(cond, body, init)
    _, _, stats = terms(poses)
    return multiview_solution(poses, stats, pairs, k, it, result)


def multiview_projective(points: ArrayLike, normals: ArrayLike, masks: ArrayLike,
                         targets: PinholeGrids, poses: ArrayLike, pairs: ArrayLike,
                         options: ProjectiveOptions, *, fixed: int = 0,
                         pair_use: ArrayLike | None = None) -> MultiviewSolution:
    """Refine the poses (k, 4, 4) of k pinhole views together (Nishino & Ikeuchi's
    objective, :mod:`fowljax.core.multiview`) with projective pairs; returns
    :class:`fowljax.core.multiview.MultiviewSolution`.

    Sources: ``points`` (k, n, 3), unit ``normals`` (k, n, 3) in each view's sensor frame,
    ``masks`` (k, n). Targets: each view's full grid (``targets``, see
    :func:`projective_icp`). ``pairs`` (P, 2) ordered (source, target) views, ``pair_use``
    (P,) the ones to use (default all; a mask keeps the shapes, so one compilation serves
    every pair list). ``fixed``: the gauge view. ``options`` (:class:`ProjectiveOptions`):
    stops when the relative change of the weighted error is at most ``tolerance`` or no
    view's points (within the data's RMS extent of its centre) move by more than
    ``step_tolerance`` in a step; ``max_steps`` 0 only evaluates the residuals at
    ``poses``.
    """
    dtype = jnp.float64 if jax.config.jax_enable_x64 else jnp.float32
    poses = jnp.asarray(poses, dtype)
    k = poses.shape[0]
    num = _numbers(options, dtype, fixed)
    target, shape = _targets(targets, poses, dtype)
    pts = jnp.asarray(points, dtype)
    if pts.ndim != 3 or pts.shape[0] != k or pts.shape[2] != 3 or \
            jnp.shape(normals) != pts.shape or jnp.shape(masks) != pts.shape[:2]:
        raise ValueError(f"points and normals must be (k, n, 3) and masks (k, n) with k = {k},"
                         f" got {pts.shape}, {jnp.shape(normals)}, {jnp.shape(masks)}")
    pairs = jnp.asarray(pairs, jnp.int32).reshape(-1, 2)
    if pairs.shape[0] == 0:
        raise ValueError("pairs is empty: no overlapping views to register")
    if not 0 <= fixed < k or options.max_steps < 0:
        raise ValueError(f"fixed must be in 0..{k - 1} and max_steps >= 0, got {fixed}, "
                         f"{options.max_steps}")
    m = jnp.asarray(masks, bool)
    world = jnp.einsum("kij,knj->kni", poses[:, :3, :3], pts) + poses[:, None, :3, 3]
    centre = jnp.sum(jnp.where(m[..., None], world, 0.0), axis=(0, 1)) / jnp.sum(m)
    extent = jnp.sqrt(jnp.sum(jnp.where(m, jnp.sum((world - centre) ** 2, -1), 0.0))
                      / jnp.sum(m))
    extent = jnp.where(extent > 0, extent, 1.0)
    use = jnp.ones(pairs.shape[0], bool) if pair_use is None else jnp.asarray(pair_use, bool)
    if use.shape != pairs.shape[:1]:
        raise ValueError(f"pair_use must be ({pairs.shape[0]},), got {use.shape}")
    sources = (pts, jnp.asarray(normals, dtype), m)
    return _mv_run(sources, target, poses, pairs, use, centre, extent, num,
                   params=_MVParams(shape, int(options.window)))
