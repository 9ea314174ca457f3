"""Volumetric signed-distance fusion of aligned range images (thesis 2.3; SPEC 1).

Per voxel centre x and view k (sensor-to-world pose ``[R_k t_k]``, voxel in the sensor frame
``x_k = R_k^T (x - t_k)``) the view's signed distance is the distance to the tangent plane of
the surface that view measured on the voxel's line of sight,

    d_k(x) = (x_k - p) . n        (n the unit normal, oriented toward the sensor),

so d > 0 in front of the surface (seen-empty space) and d < 0 behind it. The fused field is
the weighted mean of the truncated distances (Curless & Levoy 1996; Wheeler, Sato & Ikeuchi
1998, whose consensus surfaces also use the distance to each view's surface):

    D(x) = sum_k w_k d_k / sum_k w_k    over the views with |d_k| < max(T cos(theta_k), 2 voxels),
    w_k  = cos(theta_k) * max(0.05, min(1, 2 (1 - r_k / T), 1 + min(d_k, 0) / B)),
    r_k  = |d_k| / cos(theta_k),

theta the angle between the line of sight and n, so grazing views count little (views with
cos theta below ``cos_min`` not at all). The band is cut on r, the distance *along the line
of sight* (Curless & Levoy's ray distance): a voxel just outside a convex surface that a
grazing view sees only through the body (its ray has crossed a chord of the object) lies far
behind that view's surface along the ray, and must not be called "inside" by it. The band
itself stays at least 2 voxels thick along the normal (every cube that the surface crosses
has its corners within sqrt(3) voxels of it, so a region seen only at grazing angles still
closes), but beyond T along the ray a view keeps only 5 % of its weight: it fills in where
no other view looks and is outvoted where one does. The taper brings each view's weight down
over the outer half of its band, so a band edge makes almost no step in D. Behind the
surface the weight also ramps down over B (``behind``; Curless & Levoy's weight ramp, 1
voxel by default): a view knows little about what lies beyond the surface it saw, so in a
structure thinner than the band (a beak tip, a thin bone seen from both sides) each face is
set by the views that see it; with the symmetric band the far view's "behind" outvotes the
near view's "in front" and a 1.2-voxel slab comes out 1-2 voxels too thick, or vanishes
(tests/test_merge.py). The zero set
of D is the merged surface; ``W = sum_k w_k`` > 0 marks the voxels some view saw.

Why a plane image, not the pixel grid. Projective fusion projects x_k into the view's pixel
grid, which needs the sensor's intrinsics. The Stanford Cyberware grids state none and are not
pinhole images (x is an orthographic sweep, alternate rows are interlaced half a column apart,
only y is perspective), so each view is resampled on its own regular *lateral* grid instead:
an orthographic sensor (``focal = 0``) uses the sight frame's (y_1, y_2), a perspective one
(viewpoint c) the pinhole coordinates ``focal (y_1, y_2) / (-y_3)``, with ``y = S (x_k - c)``
and S the rotation taking the sensor frame to the sight frame (+z toward the sensor). Every
valid point is splatted onto the 2 x 2 lateral nodes nearest to it; each node gets the plane
through the Gaussian-weighted mean (sigma = ``sigma_cells`` cells) of the points within one
cell of it along each lateral axis, with their normalised mean normal, using only the points
on the layer of the laterally nearest one (within ``layer_cells`` cells along its normal), so
a silhouette never mixes a near surface with one behind it. A node is valid when its nearest
point lies within one cell. A voxel takes the plane of the node under it; the plane
extrapolates to the voxel's own lateral position, so the lookup error is second order in the
node spacing, and the small average smooths the scanner's noise a little. (Measured on the
bunny: 0.053 mm mean symmetric distance to ``bun_zipper.ply`` at 0.5 mm voxels.)

Sparse band. Space is cut into blocks of ``BLOCK_EDGE``^3 voxels, indexed on a dense grid of
*blocks* (1/512 the cells of the voxel grid); a block is allocated when a view's valid point
lies within T of it (per point, the blocks that its cube ``[p - T, p + T]`` touches), and each
(view, block) pair is fused only there. Block and pair lists have fixed capacities with
overflow flags and true counts (jax-md style: the host reallocates with the counts); fusion is
a bounded loop over chunks of pairs, so memory is O(blocks x 512 + chunk x 512).
:func:`grid_geometry` (normals, lateral coordinates), :func:`surface_blocks` and
:func:`surface_mosaic` (the 9^3 tiles marching cubes reads) are the host stage's array work,
jitted.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from .results import RESULTS
from ._safe import safe_div
from ._vec import Vec3, cross3, dot3, norm3

__all__ = ["BLOCK_EDGE", "FusionViews", "FusionWeighting", "PlaneImages", "BlockAllocation",
           "FusionSolution",
           "plane_images", "allocate_blocks",
           "fuse_blocks", "fusion_weight", "block_corners", "grid_geometry",
           "surface_blocks", "surface_mosaic"]

BLOCK_EDGE = 8
"""Voxels along each edge of a block (512 voxels a block)."""

_BLOCK_VOXELS = BLOCK_EDGE**3


class FusionViews(NamedTuple):
    """A padded batch of V views of at most N points, prepared on the host.

    ``points`` (V, N, 3) in each sensor frame; ``normals`` (V, N, 3) unit, toward the sensor;
    ``valid`` (V, N) real points with a normal; ``pose`` (V, 4, 4) sensor-to-world;
    ``to_sight`` (V, 3, 3) rotation S, sensor frame to sight frame (its +z toward the sensor);
    ``centre`` (V, 3) viewpoint in the sensor frame (unused when orthographic);
    ``focal`` (V,) > 0 perspective (lateral = focal y_12 / -y_3), 0 orthographic (y_12);
    ``lateral_origin`` (V, 2) corner of the lateral grid; ``cell`` (V,) lateral cell size.
    """

    points: Float[Array, "V N 3"]
    normals: Float[Array, "V N 3"]
    valid: Bool[Array, "V N"]
    pose: Float[Array, "V 4 4"]
    to_sight: Float[Array, "V 3 3"]
    centre: Float[Array, "V 3"]
    focal: Float[Array, " V"]
    lateral_origin: Float[Array, "V 2"]
    cell: Float[Array, " V"]


class FusionWeighting(NamedTuple):
    """How a view's weight falls off (:func:`fusion_weight`): none where the cos of its sight
    angle is below ``cos_min``, at least ``floor`` inside its band, and Curless & Levoy's
    ramp over ``behind`` (data units; None: no ramp) behind the surface."""

    cos_min: float
    floor: float
    behind: Float[Array, ""] | float | None = None


class PlaneImages(NamedTuple):
    """Per view and lateral node (row-major over (Gu, Gv)): ``planes`` (V, Gu*Gv, 5), the
    node's plane in the *world* frame, ``n . x = offset`` (unit normal n (3) toward the
    sensor, offset (1)), and the cos of its sight angle (0 where the node is not valid)."""

    planes: Float[Array, "V G 5"]


class BlockAllocation(NamedTuple):
    """Blocks of the sparse band on a dense (cx, cy, cz) grid of blocks.

    ``coords`` (B, 3) int32 block indices (block b covers voxels ``coords[b] * 8 + 0..7``);
    ``lookup`` (cx*cy*cz,) int32 block id of each grid cell, -1 where none (ids >= B when
    ``block_overflow``); ``n_blocks`` true count; ``pair_view``, ``pair_block`` (P,) the
    (view, block) pairs to fuse, padded with view 0 and block B; ``n_pairs`` true count.
    """

    coords: Int[Array, "B 3"]
    lookup: Int[Array, " C"]
    n_blocks: Int[Array, ""]
    pair_view: Int[Array, " P"]
    pair_block: Int[Array, " P"]
    n_pairs: Int[Array, ""]
    block_overflow: Bool[Array, ""]
    pair_overflow: Bool[Array, ""]


class FusionSolution(eqx.Module):
    """The fused field on the allocated blocks: ``sdf`` (B, 512) weighted mean distance D
    (0 where unseen), ``weight`` (B, 512) sum of weights W, voxels in C order over the
    block's (x, y, z) offsets; ``result`` :class:`RESULTS` (``degenerate_input`` when no
    view has a valid point, ``nonfinite`` when D is not finite)."""

    sdf: Float[Array, "B 512"]
    weight: Float[Array, "B 512"]
    result: Int[Array, ""]


def _lateral(x: Vec3, to_sight, centre, focal):
    """Lateral coordinates (q_1, q_2) of sensor-frame points and whether each lies in front
    of a perspective sensor: ``y = S (x - c)``; ``y_12`` (orthographic, focal = 0) or
    ``focal y_12 / -y_3`` (perspective). By components (:class:`Vec3`)."""
    d = x - Vec3.of(centre)
    y0, y1, y2 = (to_sight[i, 0] * d.x + to_sight[i, 1] * d.y + to_sight[i, 2] * d.z
                  for i in range(3))
    persp = focal > 0
    scale = jnp.where(persp, safe_div(focal, -y2), 1.0)
    return y0 * scale, y1 * scale, ~persp | (y2 < 0)


def _plane_image(points, normals, valid, pose, sight, origin, cell, *, dims, sigma_cells,
                 layer_cells):
    """The plane image of one view (see the module docstring), (Gu*Gv, 5), by splatting:
    every point reaches the 2 x 2 nodes nearest to it (so a node sees the points within one
    cell of it along each lateral axis). Pass 1 finds each node's laterally
    nearest point (scatter-min), pass 2 adds the Gaussian-weighted points on its layer.
    By components (:class:`Vec3`): sums over a length-2 or 3 minor axis become slow
    reductions on the CPU (YNNPACK calls, 4 ms each here)."""
    to_sight, centre, focal = sight
    n = points.shape[0]
    gu, gv = dims
    g = gu * gv
    pv, nv = Vec3.of(points.T), Vec3.of(normals.T)
    q0, q1, front = _lateral(pv, to_sight, centre, focal)
    ok_pt = valid & front
    persp = focal > 0
    tu, tv = (q0 - origin[0]) / cell, (q1 - origin[1]) / cell
    iu, iv = jnp.floor(tu).astype(jnp.int32), jnp.floor(tv).astype(jnp.int32)
    su = jnp.where(tu - iu < 0.5, -1, 1)  # toward the nearer neighbour, per axis
    sv = jnp.where(tv - iv < 0.5, -1, 1)
    nu = iu[:, None] + jnp.array([0, 0, 1, 1], jnp.int32)[None] * su[:, None]  # (N, 4): the
    nv_ = iv[:, None] + jnp.array([0, 1, 0, 1], jnp.int32)[None] * sv[:, None]  # 2 x 2 nodes
    inside = ok_pt[:, None] & (nu >= 0) & (nu < gu) & (nv_ >= 0) & (nv_ < gv)
    node = jnp.where(inside, nu * gv + nv_, g)  # (N, 4), g = none
    du = tu[:, None] - (nu.astype(tu.dtype) + 0.5)
    dv = tv[:, None] - (nv_.astype(tv.dtype) + 0.5)
    l2 = jnp.where(inside, (du * du + dv * dv) * cell * cell, jnp.inf)
    best = jnp.full(g, jnp.inf, l2.dtype).at[node].min(l2, mode="drop")
    pid = jnp.broadcast_to(jnp.arange(n, dtype=jnp.int32)[:, None], node.shape)
    is_best = inside & (l2 <= best[jnp.minimum(node, g - 1)])
    ref = jnp.full(g, n, jnp.int32).at[jnp.where(is_best, node, g)].min(pid, mode="drop")
    r = jnp.minimum(ref, n - 1)[jnp.minimum(node, g - 1)]  # (N, 4) each node's nearest point
    offset = sum((pc[:, None] - pc[r]) * nc[r] for pc, nc in zip(pv, nv))  # along its normal
    same = inside & (jnp.abs(offset) <= layer_cells * cell)
    sigma2 = (sigma_cells * cell) ** 2
    w = jnp.where(same, jnp.exp(-jnp.where(same, l2, 0.0) / (2.0 * sigma2)), 0.0)
    acc = jnp.concatenate([w[..., None] * points[:, None, :], w[..., None] * normals[:, None, :],
                           w[..., None]], axis=-1)  # (N, 4, 7)
    acc = jnp.zeros((g, 7), points.dtype).at[node].add(acc, mode="drop")
    wsum = acc[:, 6]
    p_node = Vec3(*(safe_div(acc[:, i], wsum) for i in range(3)))
    n_sum = Vec3(acc[:, 3], acc[:, 4], acc[:, 5])
    length = norm3(n_sum)
    n_node = n_sum / jnp.where(length > 0, length, 1.0)
    ok = (best <= cell * cell) & (wsum > 0)
    toward = Vec3.of(centre) - p_node  # toward a perspective sensor
    reach = norm3(toward)
    sight_cos = jnp.where(persp, dot3(n_node, toward) / jnp.where(reach > 0, reach, 1.0),
                          dot3(n_node, Vec3.of(to_sight[2])))
    cos = jnp.where(ok, sight_cos, 0.0)
    rot, trans = pose[:3, :3].astype(points.dtype), pose[:3, 3].astype(points.dtype)
    n_world = [rot[i, 0] * n_node.x + rot[i, 1] * n_node.y + rot[i, 2] * n_node.z
               for i in range(3)]
    p_world = [rot[i, 0] * p_node.x + rot[i, 1] * p_node.y + rot[i, 2] * p_node.z + trans[i]
               for i in range(3)]
    offset = sum(a * b for a, b in zip(n_world, p_world))
    return jnp.stack([*n_world, offset, cos], axis=-1)


@eqx.filter_jit
def plane_images(views: FusionViews, dims: tuple[int, int], *, sigma_cells: float,
                 layer_cells: float) -> PlaneImages:
    """Every view's plane image on a common (Gu, Gv) lateral grid, one view at a time
    (``lax.map``: memory O(Gu Gv + 9N) per view)."""
    dims = (int(dims[0]), int(dims[1]))

    def one(args):
        return _plane_image(*args, dims=dims, sigma_cells=sigma_cells,
                            layer_cells=layer_cells)

    planes = jax.lax.map(one, (views.points, views.normals, views.valid, views.pose,
                               (views.to_sight, views.centre, views.focal),
                               views.lateral_origin, views.cell))
    return PlaneImages(planes)


@eqx.filter_jit
def allocate_blocks(views: FusionViews, origin: Float[Array, "3"], voxel: Float[Array, ""],
                    radius: Float[Array, ""], dims: tuple[int, int, int], capacity: int,
                    pair_capacity: int, corners: int) -> BlockAllocation:
    """Blocks within ``radius`` of each view's valid points (world frame), on the dense
    ``dims`` grid of blocks whose corner is ``origin``; ``corners`` per axis must be at least
    ceil(2 radius / block size) + 1 (the host passes it; it is static)."""
    cx, cy, cz = (int(d) for d in dims)
    n_cells = cx * cy * cz
    size = voxel * BLOCK_EDGE
    world = (jnp.einsum("vij,vnj->vni", views.pose[:, :3, :3], views.points)
             + views.pose[:, None, :3, 3])
    lo = jnp.floor((world - radius - origin) / size).astype(jnp.int32)
    hi = jnp.floor((world + radius - origin) / size).astype(jnp.int32)
    n_views = world.shape[0]
    occupied = jnp.zeros((n_views, n_cells), dtype=bool)
    view_ix = jnp.broadcast_to(jnp.arange(n_views)[:, None], views.valid.shape)
    dmax = jnp.array([cx, cy, cz], dtype=jnp.int32)
    for a in range(corners):
        for b in range(corners):
            for c in range(corners):
                idx = lo + jnp.array([a, b, c], dtype=jnp.int32)
                ok = (views.valid & jnp.all(idx <= hi, axis=-1) & jnp.all(idx >= 0, axis=-1)
                      & jnp.all(idx < dmax, axis=-1))
                flat = jnp.where(ok, (idx[..., 0] * cy + idx[..., 1]) * cz + idx[..., 2],
                                 n_cells)
                occupied = occupied.at[view_ix, flat].set(True, mode="drop")
    any_view = jnp.any(occupied, axis=0)
    n_blocks = jnp.sum(any_view, dtype=jnp.int32)
    lookup = jnp.where(any_view, jnp.cumsum(any_view, dtype=jnp.int32) - 1, -1)
    (cells,) = jnp.nonzero(any_view, size=capacity, fill_value=0)
    coords = jnp.stack([cells // (cy * cz), (cells // cz) % cy, cells % cz], -1)
    (pairs,) = jnp.nonzero(occupied.reshape(-1), size=pair_capacity, fill_value=0)
    n_pairs = jnp.sum(occupied, dtype=jnp.int32)
    real = jnp.arange(pair_capacity) < n_pairs
    block = lookup[pairs % n_cells]
    pair_block = jnp.where(real & (block < capacity), block, capacity).astype(jnp.int32)
    pair_view = jnp.where(real, pairs // n_cells, 0).astype(jnp.int32)
    return BlockAllocation(coords.astype(jnp.int32), lookup, n_blocks, pair_view, pair_block,
                           n_pairs, n_blocks > capacity, n_pairs > pair_capacity)


def fusion_weight(d: Float[Array, "*b"], cos: Float[Array, "*b"], truncation, min_band,
                  weighting: FusionWeighting) -> Float[Array, "*b"]:
    """A view's weight for a voxel at signed distance d (to the plane, along its normal):
    ``cos theta * max(floor, min(1, 2 (1 - r / T), 1 + d / behind))`` with
    ``r = |d| / cos theta`` the distance along the line of sight, inside the band
    ``|d| < max(T cos theta, min_band)`` (at least ``min_band`` thick along the normal), 0
    outside it or where ``cos theta < cos_min``. The last term (only with ``behind``, and
    only behind the surface, d < 0) is Curless & Levoy's short ramp behind the surface: a
    view says little about space more than ``behind`` beyond what it saw, so the far side
    of a structure thinner than the band (a beak tip) is decided by the views that see it.
    ``cos_min``, ``floor`` and ``behind`` are the fields of ``weighting``."""
    cos_min, floor, behind = weighting
    ok = cos >= cos_min
    c = jnp.where(ok, cos, 1.0)
    r = jnp.abs(d) / c
    taper = jnp.clip(2.0 * (1.0 - r / truncation), 0.0, 1.0)
    if behind is not None:
        taper = jnp.minimum(taper, jnp.clip(1.0 + jnp.minimum(d, 0.0) / behind, 0.0, 1.0))
    taper = jnp.maximum(taper, floor)
    band = jnp.abs(d) < jnp.maximum(truncation * c, min_band)
    return jnp.where(ok & band, cos * taper, 0.0)


@eqx.filter_jit
def fuse_blocks(views: FusionViews, images: PlaneImages, blocks: BlockAllocation,
                origin: Float[Array, "3"], voxel: Float[Array, ""],
                truncation: Float[Array, ""], lateral_dims: tuple[int, int],
                weighting: FusionWeighting, *, chunk: int = 128) -> FusionSolution:
    """The weighted truncated signed-distance mean D and weight W on every allocated block,
    by a bounded loop over chunks of ``chunk`` (view, block) pairs (see the module
    docstring). Voxel (i, j, k) of the global grid has centre ``origin + (i+.5, j+.5, k+.5)
    voxel``."""
    gu, gv = (int(d) for d in lateral_dims)
    n_views, g = images.planes.shape[:2]
    capacity = blocks.coords.shape[0]
    dtype = images.planes.dtype
    planes = images.planes.reshape(n_views * g, 5)
    e = jnp.arange(BLOCK_EDGE, dtype=dtype) * jnp.asarray(voxel, dtype)
    local = jnp.stack(jnp.meshgrid(e, e, e, indexing="ij"), -1).reshape(-1, 3)  # (512, 3)
    n_pairs = blocks.pair_view.shape[0]
    n_chunks = -(-n_pairs // chunk)
    pad = n_chunks * chunk - n_pairs
    pair_view = jnp.pad(blocks.pair_view, (0, pad))
    pair_block = jnp.pad(blocks.pair_block, (0, pad), constant_values=capacity)
    # World point x -> sight frame y = A x + b, A = S R^T, b = -S (R^T t + c); lateral node
    # coordinates u = (y_12 [* focal / -y_3] - lateral_origin) / cell.
    rot = views.pose[:, :3, :3].astype(dtype)
    trans = views.pose[:, :3, 3].astype(dtype)
    sight = views.to_sight.astype(dtype)
    amat = jnp.einsum("vij,vkj->vik", sight, rot)
    bvec = -jnp.einsum("vij,vj->vi", sight, jnp.einsum("vji,vj->vi", rot, trans)
                       + views.centre.astype(dtype))
    focal = views.focal.astype(dtype)
    lat0 = views.lateral_origin.astype(dtype)
    cell = views.cell.astype(dtype)
    origin = jnp.asarray(origin, dtype)
    half = 0.5 * jnp.asarray(voxel, dtype)
    truncation = jnp.asarray(truncation, dtype)

    def body(c, state):
        s_sum, w_sum = state
        pv = jax.lax.dynamic_slice_in_dim(pair_view, c * chunk, chunk)
        pb = jax.lax.dynamic_slice_in_dim(pair_block, c * chunk, chunk)
        corner = (origin + half + blocks.coords[jnp.minimum(pb, capacity - 1)].astype(dtype)
                  * (BLOCK_EDGE * 2 * half))  # (c, 3) centre of the block's first voxel
        a = amat[pv]  # (c, 3, 3)
        yc = jnp.einsum("cij,cj->ci", a, corner) + bvec[pv]  # (c, 3)
        y = [yc[:, None, i] + local[None, :, 0] * a[:, None, i, 0]
             + local[None, :, 1] * a[:, None, i, 1] + local[None, :, 2] * a[:, None, i, 2]
             for i in range(3)]  # 3 x (c, 512)
        f = focal[pv][:, None]
        persp = f > 0
        scale = jnp.where(persp, safe_div(f, -y[2]), 1.0)
        iu = jnp.floor((y[0] * scale - lat0[pv, None, 0]) / cell[pv, None]).astype(jnp.int32)
        iv = jnp.floor((y[1] * scale - lat0[pv, None, 1]) / cell[pv, None]).astype(jnp.int32)
        inside = ((iu >= 0) & (iu < gu) & (iv >= 0) & (iv < gv) & (~persp | (y[2] < 0))
                  & (pb < capacity)[:, None])
        node = pv[:, None] * g + jnp.clip(iu, 0, gu - 1) * gv + jnp.clip(iv, 0, gv - 1)
        plane = planes[node]  # (c, 512, 5)
        d = (plane[..., 0] * (corner[:, None, 0] + local[None, :, 0])
             + plane[..., 1] * (corner[:, None, 1] + local[None, :, 1])
             + plane[..., 2] * (corner[:, None, 2] + local[None, :, 2]) - plane[..., 3])
        w = jnp.where(inside, fusion_weight(d, plane[..., 4], truncation, 2 * half * 2,
                                            weighting), 0.0)
        s_sum = s_sum.at[pb].add(w * d, mode="drop")
        w_sum = w_sum.at[pb].add(w, mode="drop")
        return s_sum, w_sum

    zeros = jnp.zeros((capacity, _BLOCK_VOXELS), dtype)
    used_chunks = jnp.minimum(-(-blocks.n_pairs // chunk), n_chunks)
    s_sum, w_sum = jax.lax.fori_loop(0, used_chunks, body, (zeros, zeros))
    sdf = safe_div(s_sum, w_sum)
    any_valid = jnp.any(views.valid)
    result = jnp.where(~any_valid, RESULTS.degenerate_input,
                       jnp.where(jnp.all(jnp.isfinite(sdf)), RESULTS.successful,
                                 RESULTS.nonfinite))
    return FusionSolution(sdf, w_sum, result.astype(jnp.int32))


def block_corners(radius_voxels: float) -> int:
    """Corners per axis that :func:`allocate_blocks` must try for a cube of half-side
    ``radius_voxels`` voxels: ceil(2 r / 8) + 1."""
    return int(math.ceil(2.0 * radius_voxels / BLOCK_EDGE)) + 1


@eqx.filter_jit
def grid_geometry(points: Float[Array, "V H W 3"], mask: Bool[Array, "V H W"],
                  to_sight: Float[Array, "V 3 3"], centre: Float[Array, "V 3"],
                  focal: Float[Array, " V"], pose: Float[Array, "V 4 4"]):
    """Per-pixel normals and grid spacings of padded range grids, and bounds of their
    points.

    Normals as :func:`fowljax.data.rangeimage.grid_normals`: ``n = (P[r, c+1] - P[r, c-1]) x
    (P[r+1, c] - P[r-1, c])`` normalised, flipped toward the sensor (the sight frame's +z for
    an orthographic view, ``c - p`` for a perspective one), valid where the pixel and its four
    neighbours are valid and n != 0. Returns ``normals`` (V, H, W, 3), ``normal_ok``
    (V, H, W) (valid and in front of a perspective sensor), the lateral lengths of the valid
    row and column grid steps, ``step_c`` (V, H, W-1) and ``step_r`` (V, H-1, W), NaN where
    either end is invalid, and the bounds (lo, hi) of the ``normal_ok`` points: lateral
    ``lateral`` (V, 2, 2) (of those with finite lateral coordinates) and in the world frame
    ``world`` (V, 2, 3) (``pose``: sensor to world), +-inf where there are none."""

    def bounds(values, where):
        return jnp.stack([jnp.stack([jnp.min(jnp.where(where, v, jnp.inf)) for v in values]),
                          jnp.stack([jnp.max(jnp.where(where, v, -jnp.inf)) for v in values])])

    def one(p, m, s, c, f, t):
        # By components (Vec3): a vmapped cross product and 3 x 3 matmul per pixel cost 2.5x.
        pv = Vec3(p[..., 0], p[..., 1], p[..., 2])

        def at(rows, cols):
            return Vec3(pv.x[rows, cols], pv.y[rows, cols], pv.z[rows, cols])

        mid = slice(1, -1)
        n = cross3(at(mid, slice(2, None)) - at(mid, slice(None, -2)),
                   at(slice(2, None), mid) - at(slice(None, -2), mid))
        length = jnp.sqrt(dot3(n, n))
        inner = (m[1:-1, 1:-1] & m[1:-1, 2:] & m[1:-1, :-2] & m[2:, 1:-1] & m[:-2, 1:-1]
                 & (length > 0))
        persp = f > 0
        centre_v = Vec3(c[0], c[1], c[2])
        pc = at(mid, mid)
        toward = jnp.where(persp, dot3(n, centre_v - pc),
                           n.x * s[2, 0] + n.y * s[2, 1] + n.z * s[2, 2])
        scale = jnp.where(inner, jnp.where(toward < 0, -1.0, 1.0) / jnp.where(inner, length,
                                                                             1.0), 0.0)
        n = n * scale
        normals = jnp.zeros_like(p).at[1:-1, 1:-1].set(jnp.stack([n.x, n.y, n.z], axis=-1))
        ok = jnp.zeros(m.shape, bool).at[1:-1, 1:-1].set(inner)
        q0, q1, front = _lateral(pv, s, c, f)
        good = m & front
        step_c = jnp.where(good[:, 1:] & good[:, :-1],
                           jnp.sqrt((q0[:, 1:] - q0[:, :-1]) ** 2
                                    + (q1[:, 1:] - q1[:, :-1]) ** 2), jnp.nan)
        step_r = jnp.where(good[1:] & good[:-1],
                           jnp.sqrt((q0[1:] - q0[:-1]) ** 2 + (q1[1:] - q1[:-1]) ** 2), jnp.nan)
        use = ok & front
        world = [t[i, 0] * pv.x + t[i, 1] * pv.y + t[i, 2] * pv.z + t[i, 3] for i in range(3)]
        lateral = bounds((q0, q1), use & jnp.isfinite(q0) & jnp.isfinite(q1))
        return normals, use, step_c, step_r, lateral, bounds(world, use)

    return jax.vmap(one)(points, mask, to_sight, centre, focal, pose)


_OFFSETS = tuple((a, b, c) for a in (0, 1) for b in (0, 1) for c in (0, 1))
"""The block and its +x/+y/+z neighbours whose voxels a tile holds, ``(a, b, c)`` in
{0, 1}^3, as index ``4a + 2b + c``."""


def _tile_index() -> tuple[np.ndarray, np.ndarray]:
    """For each of a 9^3 tile's voxels (C order): the offset index of the block it comes
    from and its voxel's index in that block (numpy: constants of the kernel)."""
    e = BLOCK_EDGE
    u, v, w = (a.reshape(-1) for a in np.indices((e + 1,) * 3))
    return (u // e) * 4 + (v // e) * 2 + w // e, ((u % e) * e + v % e) * e + w % e


def _neighbour_blocks(coords, lookup, coarse, ids):
    """(S, 8) ids of the blocks at :data:`_OFFSETS` from blocks ``ids`` (S,), B (the
    capacity, "none") where not allocated, off the grid, or ``ids`` is B."""
    cx, cy, cz = coarse
    b = coords.shape[0]
    n = coords[jnp.minimum(ids, b - 1)][:, None, :] + jnp.array(_OFFSETS, jnp.int32)[None]
    inside = jnp.all((n >= 0) & (n < jnp.array([cx, cy, cz])), axis=-1) & (ids < b)[:, None]
    flat = (n[..., 0] * cy + n[..., 1]) * cz + n[..., 2]
    nid = jnp.where(inside, lookup[jnp.clip(flat, 0, cx * cy * cz - 1)], -1)
    return jnp.where(nid >= 0, nid, b).astype(jnp.int32)


@eqx.filter_jit
def surface_blocks(sdf: Float[Array, "B 512"], weight: Float[Array, "B 512"],
                   coords: Int[Array, "B 3"], lookup: Int[Array, " C"],
                   coarse: tuple[int, int, int]) -> tuple[Int[Array, " B"], Int[Array, ""]]:
    """The blocks whose tile (the block and one voxel layer of its +x/+y/+z neighbours,
    the cubes marching cubes visits for it) holds seen voxels (W > 0) of both signs of D:
    their ids in order, padded with B, and their count. Each block's lower faces, edges and
    corner are summarised by two flags (any seen D < 0, any seen D >= 0), so no tile is
    built; the set holds every block with a sign-changing cube (and very few more)."""
    b = sdf.shape[0]
    seen = (weight > 0).reshape(b, BLOCK_EDGE, BLOCK_EDGE, BLOCK_EDGE)
    d = sdf.reshape(seen.shape)

    def parts(m):  # (B + 1, 8): flag of the part of each block that tiles at offset o read
        flags = [jnp.any(m[(slice(None),) + tuple(slice(0, 1) if a else slice(None)
                                                  for a in off)], axis=(1, 2, 3))
                 for off in _OFFSETS]
        return jnp.concatenate([jnp.stack(flags, 1), jnp.zeros((1, 8), bool)])

    neg, pos = parts(seen & (d < 0)), parts(seen & (d >= 0))
    nb = _neighbour_blocks(coords, lookup, coarse, jnp.arange(b, dtype=jnp.int32))
    o = jnp.arange(8)[None]
    keep = jnp.any(neg[nb, o], axis=1) & jnp.any(pos[nb, o], axis=1) & (nb[:, 0] < b)
    (ids,) = jnp.nonzero(keep, size=b, fill_value=b)
    return ids.astype(jnp.int32), jnp.sum(keep, dtype=jnp.int32)


@eqx.filter_jit
def surface_mosaic(sdf: Float[Array, "B 512"], weight: Float[Array, "B 512"],
                   coords: Int[Array, "B 3"], lookup: Int[Array, " C"],
                   coarse: tuple[int, int, int], ids: Int[Array, " S"], side: int,
                   eps: Float[Array, ""], scale: Float[Array, ""] | float = 1.0
                   ) -> tuple[Float[Array, "X Y Z"], Bool[Array, "X Y Z"]]:
    """The tiles of blocks ``ids`` (S = n side^2; B pads) packed as one volume for
    marching cubes: tile t (its 9^3 voxels, D times ``scale``; 0 where unseen, W = 0, or
    not allocated; values within ``eps`` of 0 moved to +-eps) at tile position
    ``(t // side^2, t // side % side, t % side)`` of a (9n, 9 side, 9 side) mosaic, and
    the mask of the cubes to run, marked at their upper corner (scikit-image's rule): the
    cubes inside one tile whose eight corners are seen and whose values change sign. Each
    block's 8^3 voxels are in exactly one tile's lower 8^3, so every cube of the sparse
    band is run once."""
    t = BLOCK_EDGE + 1
    n = ids.shape[0] // (side * side)
    d = sdf * scale
    d = jnp.where(jnp.abs(d) < eps, jnp.where(d < 0, -eps, eps), d)
    d = jnp.where(weight > 0, d, jnp.nan).astype(jnp.float32).reshape(-1)
    d = jnp.concatenate([d, jnp.full(_BLOCK_VOXELS, jnp.nan, jnp.float32)])  # block B: none
    offset, voxel = _tile_index()
    nb = _neighbour_blocks(coords, lookup, coarse, ids)
    tiles = d[nb[:, offset] * _BLOCK_VOXELS + voxel[None]].reshape(-1, t, t, t)
    lo = hi = tiles  # the eight corners' min and max, one axis at a time (NaN propagates)
    for axis in (1, 2, 3):
        head = tuple(slice(0, t - 1) if a == axis else slice(None) for a in range(4))
        tail = tuple(slice(1, t) if a == axis else slice(None) for a in range(4))
        lo, hi = jnp.minimum(lo[head], lo[tail]), jnp.maximum(hi[head], hi[tail])
    mask = jnp.pad((lo < 0) & (hi > 0), ((0, 0), (1, 0), (1, 0), (1, 0)))

    def mosaic(a):
        return a.reshape(n, side, side, t, t, t).transpose(0, 3, 1, 4, 2, 5).reshape(
            n * t, side * t, side * t)

    return mosaic(jnp.nan_to_num(tiles, nan=0.0)), mosaic(mask)
