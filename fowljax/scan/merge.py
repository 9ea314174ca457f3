"""Merging aligned range images into one mesh (thesis 2.3; SPEC 1): the host stage.

:func:`merge_views` prepares the views for the JAX kernels of :mod:`fowljax.core.tsdf`
(per-pixel normals from the grid, the lateral grid of each view, padded float32 batches),
runs plane images -> block allocation -> fusion, reallocating a fixed-capacity structure
when its overflow flag is raised (jax-md style: the kernels return the true counts), and
extracts the zero level set of the fused distance D with scikit-image's marching cubes:

- per block with seen values of both signs near it, a 9^3 tile (the block and one voxel
  layer of its +x/+y/+z neighbours), so every cube of the sparse band belongs to exactly
  one tile; the tiles, packed on the device as a mosaic, go through one ``marching_cubes``
  call whose mask skips the cubes that straddle two tiles and every cube with an unseen
  corner (W = 0), so no surface comes from empty or unseen space;
- vertices are identified by the global voxel edge they lie on (or the voxel they sit on),
  which makes the pieces of neighbouring tiles one consistent, deduplicated mesh;
- edge-connected pieces with fewer than ``min_fragment_fraction`` of the faces are dropped
  (found as vertex-connected pieces once the vertices where two pieces touch are split);
  surfaces seen by a single view are kept (a voxel needs only one view's weight).

Lengths are in the data's units; ``settings.voxel_size_mm`` is converted with
``units_per_mm`` (1 for millimetre data, 1e-3 for the Stanford scans in metres; by default
read off the scans' extent, :mod:`fowljax.units`), or ``voxel`` gives the size directly in
data units.
"""

from __future__ import annotations

import dataclasses
import math
import os
import pathlib
import time

import jax
import jax.numpy as jnp
import numpy as np
import scipy.sparse
import scipy.sparse.csgraph
from jaxtyping import ArrayLike

from ..config import MergeSettings
from ..core import tsdf
from ..errors import FowljaxError
from ..data.mesh import Mesh, face_areas
from ..data.rangeimage import RangeImage, check_pose
from ..units import Units, detect_units

__all__ = ["MergeError", "MergeStats", "MergeResult", "merge_views", "merge_directory",
           "extract_surface"]

_E = tsdf.BLOCK_EDGE


class MergeError(FowljaxError, ValueError):
    """The views cannot be merged (none given, no valid point, a voxel size that does not
    fit the data); the message names the views or the setting."""


@dataclasses.dataclass(frozen=True)
class MergeStats:
    """What a merge used: ``voxel`` and ``truncation`` (data units); ``n_views``,
    ``n_points`` (valid points with a normal); ``n_blocks`` allocated blocks of 8^3 voxels
    and ``n_pairs`` (view, block) pairs fused; ``n_voxels_seen`` voxels with W > 0;
    ``overflow``: some fixed capacity overflowed (and was reallocated ``reallocations``
    times); ``fragments_dropped`` pieces removed; ``timings`` seconds per stage;
    ``peak_device_bytes`` the largest float arrays the fusion held (sdf, weight, planes)."""

    voxel: float
    truncation: float
    n_views: int
    n_points: int
    n_blocks: int
    n_pairs: int
    n_voxels_seen: int
    overflow: bool
    reallocations: int
    fragments_dropped: int
    timings: dict
    peak_device_bytes: int


@dataclasses.dataclass(frozen=True)
class MergeResult:
    """The merged ``mesh`` (:class:`fowljax.data.mesh.Mesh`, in world units), its ``stats`` and
    the data's ``units`` (None when the voxel size was given in data units)."""

    mesh: Mesh
    stats: MergeStats
    units: Units | None = None


def _size_bucket(n: float, m: int, *, half_steps: bool = False) -> int:
    """The smallest ``m 2^k`` >= ``n`` (with ``half_steps`` also ``1.5 m 2^k``): the jitted
    kernels' static shapes then repeat across specimens of similar size, so one or two
    compilations serve a cohort (the arrays so padded are small beside the fused field).
    Half steps serve the point count and the lateral grid (a power of two pads the 40k-point
    bunny scans to 65536, which cost the point kernels 30 %); on the block counts too they
    cost the 24-skull cohort a third more time in compilations (28 s against 21 s)."""
    k = max(0, math.ceil(math.log2(max(float(n), 1.0) / m) - 1e-12))
    b = m * 2**k
    return int(3 * b // 4) if half_steps and k > 0 and 3 * b // 4 >= n else int(b)


def _sight_frame(image: RangeImage) -> tuple[np.ndarray, np.ndarray, float]:
    """(to_sight (3, 3), centre (3,), focal) of a view (see :mod:`fowljax.core.tsdf`)."""
    if image.viewpoint is None:
        return np.eye(3), np.zeros(3), 0.0
    c = np.asarray(image.viewpoint, dtype=np.float64)
    axis = c - image.sensor_points().mean(axis=0)
    focal = float(np.linalg.norm(axis))
    if focal == 0.0:
        raise MergeError(f"view {image.name or '?'}: the viewpoint is at the points' centroid")
    e3 = axis / focal
    helper = np.eye(3)[int(np.argmin(np.abs(e3)))]
    e1 = np.cross(helper, e3)
    e1 /= np.linalg.norm(e1)
    return np.stack([e1, np.cross(e3, e1), e3]), c, focal


def _median_step(steps: np.ndarray) -> float:
    s = steps[np.isfinite(steps) & (steps > 0)]
    return float(np.median(s)) if s.size else np.nan


def _prepare(views: list[RangeImage], poses: np.ndarray):
    """The padded float32 :class:`tsdf.FusionViews`, the common lateral grid size and the
    world bounds (lo, hi) of the valid points.

    Normals, grid steps and the lateral and world bounds come from
    :func:`tsdf.grid_geometry` on the padded grids; each view's lateral cell is
    sqrt(median column step x median row step)."""
    k = len(views)
    h = max(v.shape[0] for v in views)
    w = max(v.shape[1] for v in views)
    grid = np.zeros((k, h, w, 3), np.float32)
    gmask = np.zeros((k, h, w), bool)
    to_sight = np.tile(np.eye(3, dtype=np.float32), (k, 1, 1))
    centre = np.zeros((k, 3), np.float32)
    focal = np.zeros(k, np.float32)
    for i, view in enumerate(views):
        hh, ww = view.shape
        grid[i, :hh, :ww] = view.points
        gmask[i, :hh, :ww] = view.mask
        if view.n_points:
            to_sight[i], centre[i], focal[i] = _sight_frame(view)
    normals, ok, step_c, step_r, lateral, world = (np.asarray(a) for a in tsdf.grid_geometry(
        grid, gmask, to_sight, centre, focal, poses))
    n_max = _size_bucket(max(v.n_points for v in views), 1024, half_steps=True)
    pts = np.zeros((k, n_max, 3), np.float32)
    nrm = np.zeros((k, n_max, 3), np.float32)
    valid = np.zeros((k, n_max), bool)
    lat_origin = np.zeros((k, 2), np.float32)
    cell = np.ones(k, np.float32)
    dims = np.ones((k, 2), np.int64)
    for i in range(k):
        m = gmask[i]
        n = int(m.sum())
        pts[i, :n], nrm[i, :n], valid[i, :n] = grid[i][m], normals[i][m], ok[i][m]
        steps = [x for x in (_median_step(step_c[i]), _median_step(step_r[i])) if x > 0]
        if not steps or not np.isfinite(lateral[i]).all():
            valid[i] = False
            continue
        cell[i] = float(np.sqrt(np.prod(steps))) if len(steps) == 2 else steps[0]
        lo, hi = lateral[i, 0] - cell[i], lateral[i, 1] + cell[i]
        lat_origin[i] = lo
        dims[i] = np.ceil((hi - lo) / cell[i]).astype(np.int64) + 1
    side = _size_bucket(dims.max(), 16, half_steps=True)  # square: any view orientation
    lateral_dims = (side, side)
    fv = tsdf.FusionViews(pts, nrm, valid, poses.astype(np.float32), to_sight, centre, focal,
                          lat_origin, cell)
    seen = valid.any(axis=1)
    bounds = (world[seen, 0].min(axis=0, initial=np.inf).astype(np.float64),
              world[seen, 1].max(axis=0, initial=-np.inf).astype(np.float64))
    return fv, lateral_dims, bounds


def merge_views(views: list[RangeImage], poses=None, settings: MergeSettings | None = None,
                *, voxel: float | None = None, units_per_mm: float | None = None,
                block_capacity: int | None = None,
                chunk: int = 128, max_reallocations: int = 4) -> MergeResult:
    """Fuse aligned range images into one mesh (thesis 2.3; see the module docstring).

    ``views``: the range images; ``poses`` (k, 4, 4) sensor-to-world poses replacing the
    views' own (None: use ``view.pose``). ``settings``: :class:`fowljax.config.MergeSettings`
    (voxel size in mm, truncation in voxels, fragment fraction), the millimetres read in
    the data's units (``units_per_mm``; None: read off the scans' extent,
    :func:`~fowljax.units.detect_units`); ``voxel`` overrides the voxel size, in data units.
    ``block_capacity``: initial block capacity (grown with the true counts on overflow, at
    most ``max_reallocations`` times); ``chunk``: (view, block) pairs per fusion step.
    Raises :class:`MergeError` for no views, no valid point, or a voxel size that does not
    fit the data.
    """
    t_start = time.perf_counter()
    timings = {}
    views = list(views)
    if not views:
        raise MergeError("no range images to merge")
    for v in views:
        if not isinstance(v, RangeImage):
            raise ValueError(f"views must be RangeImage objects, got {type(v).__name__}")
    if poses is None:
        poses = np.stack([v.pose for v in views])
    else:
        poses = np.asarray(poses, dtype=np.float64)
        if poses.shape != (len(views), 4, 4):
            raise ValueError(f"poses must be ({len(views)}, 4, 4), got {poses.shape}")
        poses = np.stack([check_pose(p, source=v.name or None) for p, v in zip(poses, views)])
    if settings is None:
        from ..config import load_settings
        settings = load_settings().merge
    if sum(v.n_points for v in views) == 0:
        names = ", ".join(v.name or "?" for v in views)
        raise MergeError(f"no valid points in any of the {len(views)} views ({names})")

    fv, lateral_dims, (lo, hi) = _prepare(views, poses)
    n_points = int(fv.valid.sum())
    if n_points == 0:
        raise MergeError(f"none of the {len(views)} views has a valid point with a grid "
                         f"normal (a pixel needs its four grid neighbours)")
    units = None
    if voxel is None:
        units = detect_units(float(np.linalg.norm(hi - lo)), units_per_mm)
        voxel = settings.voxel_size_mm * units.units_per_mm
    voxel = float(voxel)
    if not np.isfinite(voxel) or voxel <= 0:
        raise MergeError(f"voxel size must be positive, got {voxel}")
    truncation = settings.truncation_voxels * voxel
    behind = (jnp.float32(settings.behind_voxels * voxel) if settings.behind_voxels > 0
              else None)
    extent = float(np.max(hi - lo))
    if voxel > 0.25 * max(extent, 1e-300):
        raise MergeError(f"voxel size {voxel:g} is more than a quarter of the data's extent "
                         f"{extent:g} (data units); check the units (units_per_mm) or pass "
                         f"a smaller voxel")
    if extent / voxel > 1e5:
        raise MergeError(f"voxel size {voxel:g} is too small for the data's extent {extent:g} "
                         f"(over 100000 voxels across); check the units")
    block_size = voxel * _E
    margin = truncation + block_size
    origin = np.floor((lo - margin) / block_size) * block_size
    # A cube of blocks, so the specimen's pose does not change the kernels' shapes.
    coarse = (_size_bucket(int(np.ceil(np.max(hi + margin - origin) / block_size)) + 1, 4),) * 3
    timings["prepare"] = time.perf_counter() - t_start

    reallocations, overflow = 0, False
    t = time.perf_counter()
    images = _dev(fv)
    planes = tsdf.plane_images(images, lateral_dims, sigma_cells=settings.plane_sigma_cells,
                               layer_cells=settings.plane_layer_cells)
    jax.block_until_ready(planes.planes)
    timings["plane_images"] = time.perf_counter() - t

    t = time.perf_counter()
    if block_capacity is None:
        # Twice the scanned area (summed over the views) in block faces: a first guess.
        area = float(np.sum(fv.valid.sum(axis=1) * fv.cell.astype(np.float64) ** 2))
        block_capacity = _size_bucket(2 * area / block_size**2, 256)
    corners = tsdf.block_corners(settings.truncation_voxels)
    pair_capacity = _size_bucket(max(block_capacity * 4, 1024), chunk * 8)
    for _ in range(max_reallocations + 1):
        alloc = tsdf.allocate_blocks(images, jnp.asarray(origin, jnp.float32),
                                     jnp.float32(voxel), jnp.float32(truncation), coarse,
                                     block_capacity, pair_capacity, corners)
        n_blocks, n_pairs = int(alloc.n_blocks), int(alloc.n_pairs)
        if not (bool(alloc.block_overflow) or bool(alloc.pair_overflow)):
            break
        overflow, reallocations = True, reallocations + 1
        block_capacity = max(block_capacity, _size_bucket(1.25 * n_blocks, 256))
        pair_capacity = max(pair_capacity, _size_bucket(1.25 * n_pairs, chunk * 8))
    else:
        raise MergeError(f"block allocation still overflows ({n_blocks} blocks, "
                         f"{n_pairs} pairs)")
    timings["allocate"] = time.perf_counter() - t

    t = time.perf_counter()
    sol = tsdf.fuse_blocks(images, planes, alloc, jnp.asarray(origin, jnp.float32),
                           jnp.float32(voxel), jnp.float32(truncation), lateral_dims,
                           tsdf.FusionWeighting(settings.grazing_cos_min,
                                                settings.weight_floor, behind), chunk=chunk)
    sdf, weight = jax.block_until_ready((sol.sdf, sol.weight))
    timings["fuse"] = time.perf_counter() - t
    result = int(sol.result)
    if result != 0:
        from ..core.results import RESULTS
        raise MergeError(f"fusion failed: {RESULTS(result).message}")

    t = time.perf_counter()
    vertices, faces, fans = extract_surface(sdf, weight, alloc.coords, alloc.lookup, coarse,
                                            voxel, truncation)
    if len(faces) == 0:
        raise MergeError("the fused field has no zero crossing in the seen voxels "
                         "(no surface); check the poses and the voxel size")
    vertices = origin + (vertices + 0.5) * voxel
    faces, dropped = _drop_fragments(faces, fans, settings.min_fragment_fraction)
    mesh = _surface_mesh(vertices, faces)
    timings["extract"] = time.perf_counter() - t
    timings["total"] = time.perf_counter() - t_start
    stats = MergeStats(
        voxel=voxel, truncation=truncation, n_views=len(views), n_points=n_points,
        n_blocks=n_blocks, n_pairs=n_pairs,
        n_voxels_seen=int(np.count_nonzero(np.asarray(weight) > 0)),
        overflow=overflow, reallocations=reallocations, fragments_dropped=dropped,
        timings=timings,
        peak_device_bytes=int(2 * sol.sdf.nbytes + planes.planes.nbytes))
    return MergeResult(mesh, stats, units)


def _dev(fv: tsdf.FusionViews) -> tsdf.FusionViews:
    return tsdf.FusionViews(*(jnp.asarray(a) for a in fv))


def _drop_fragments(faces: np.ndarray, fans: np.ndarray, fraction: float
                    ) -> tuple[np.ndarray, int]:
    """Faces without the edge-connected pieces (faces meeting only at a vertex are apart,
    as in :func:`fowljax.data.mesh.face_components`) holding fewer than ``fraction`` x all faces;
    and how many pieces were dropped. ``fans`` (f, 3) from :func:`extract_surface`: with the
    vertices where two separate fans meet split, pieces joined through a vertex are joined
    through an edge, so the components of the (cheaper) vertex graph are the pieces."""
    f = len(faces)
    ft = np.ascontiguousarray(fans.T)  # fans (and faces) are Fortran-ordered
    n = int(ft.max()) + 1
    rows, cols = np.concatenate([ft[0], ft[1]]), np.concatenate([ft[1], ft[2]])
    graph = scipy.sparse.csr_matrix((np.ones(len(rows), np.int8), (rows, cols)), shape=(n, n))
    k, labels = scipy.sparse.csgraph.connected_components(graph, directed=False)
    labels = labels[ft[0]]
    sizes = np.bincount(labels, minlength=k)
    keep = sizes[labels] >= fraction * f
    n_dropped = int(np.count_nonzero((sizes > 0) & (sizes < fraction * f)))
    if n_dropped == 0:
        return faces, 0
    return np.compress(keep, np.ascontiguousarray(faces.T), axis=1).T, n_dropped


def _surface_mesh(vertices: np.ndarray, faces: np.ndarray) -> Mesh:
    """The :class:`Mesh` of the extracted surface, unused vertices dropped.

    The extraction guarantees what :func:`fowljax.data.mesh.mesh_from_arrays` checks and repairs
    (finite vertices, faces (F, 3) in range, no zero-area face under its own area rule,
    no duplicate face: every cube belongs to one tile), so the Mesh is built directly; with
    numpy 2.4 the ``np.unique`` calls in ``mesh_from_arrays`` alone cost over a second on the
    0.5 mm bunny. tests/test_merge.py checks that ``mesh_from_arrays`` repairs nothing.
    """
    used = np.zeros(len(vertices), bool)
    used[faces.ravel()] = True
    remap = np.cumsum(used) - 1
    return Mesh(vertices[used], np.ascontiguousarray(remap[faces]))


def extract_surface(sdf: ArrayLike, weight: ArrayLike, coords: ArrayLike, lookup: ArrayLike,
                    coarse, voxel: float, truncation: float
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Zero level set of the fused field on the allocated blocks, by scikit-image's marching
    cubes, as one deduplicated mesh: vertices (n, 3) in global voxel-index coordinates
    (voxel (i, j, k) at (i, j, k)), faces (f, 3) with outward normals (D > 0 outside), in
    Fortran order, none with a repeated corner or of zero area under
    :func:`fowljax.data.mesh.mesh_from_arrays`'s rule. Only cubes whose eight corners have W > 0
    are used. Also ``fans`` (f, 3): the faces with each *pinch* vertex split, one id per fan
    of faces around it (ids >= n for the copies).

    Pinch vertices. Around the voxel edge of a vertex lie four cubes; each one that runs
    holds one fan of faces through the vertex, and two that share a face are joined along an
    edge on it. Only where the two diagonally opposite cubes run and the two between them do
    not (an unseen corner) do two fans meet at the vertex alone; the faces of the cube
    further back along the edge's next axis then get the copy.

    The tiles of the blocks :func:`tsdf.surface_blocks` finds go through one
    ``marching_cubes`` call, packed on the device as a 3-D mosaic
    (:func:`tsdf.surface_mosaic`; small coordinates, so its float32 vertices locate their
    edge unambiguously). Values within 1e-3 voxel of 0 are moved to +-1e-3 voxel, so no
    vertex falls on a voxel; each vertex is then recomputed in float64 on its edge,
    ``base + t e_axis`` with ``t = D0 / (D0 - D1)``, and keyed by (base voxel, axis), which
    merges the copies of neighbouring tiles. The few vertices Lewiner's method puts inside a
    cube (to resolve ambiguous cases) belong to that cube alone and keep scikit-image's
    position."""
    from skimage.measure import marching_cubes

    eps = 1e-3 * max(1.0, truncation / voxel / 4.0)
    field = (jnp.asarray(sdf), jnp.asarray(weight), jnp.asarray(coords, jnp.int32),
             jnp.asarray(lookup, jnp.int32), tuple(int(c) for c in coarse))
    empty = np.zeros((0, 3)), np.zeros((0, 3), np.int64), np.zeros((0, 3), np.int64)
    ids, count = tsdf.surface_blocks(*field)
    n = int(count)
    if n == 0:
        return empty
    slabs = -(-n // _SIDE**2)
    size = _size_bucket(slabs, 1, half_steps=True) * _SIDE**2  # few shapes to compile
    block = np.full(size, len(sdf), np.int32)  # padded with B: no block
    block[:n] = np.asarray(ids)[:n]
    mosaic, mask = tsdf.surface_mosaic(*field, jnp.asarray(block), _SIDE, jnp.float32(eps),
                                       jnp.float32(1.0 / voxel))
    depth = slabs * (_E + 1)  # the tile slabs that hold blocks; its Cython wants copies
    mosaic, mask = np.array(np.asarray(mosaic)[:depth]), np.array(np.asarray(mask)[:depth])
    if not mask.any():
        return empty
    # allow_degenerate: no vertex lies on a voxel (the eps above), so no two share a position;
    # the faces are filtered below anyway (skimage's own pass is a third of its time)
    verts, faces, _, _ = marching_cubes(mosaic, 0.0, mask=mask, gradient_direction="ascent",
                                        allow_degenerate=True)
    corner = np.take(np.asarray(coords, np.int64), np.minimum(block, len(sdf) - 1),
                     axis=0).T * _E  # (3, tiles) each tile's first global voxel
    dims = np.asarray(coarse, np.int64) * _E + 1
    parts = [_edge_vertices(verts[i:i + _CHUNK], i, mosaic.reshape(-1), mask.reshape(-1),
                            corner, dims)
             for i in range(0, len(verts), _CHUNK)]  # in chunks: the temporaries stay cached
    key = np.concatenate([k for k, _, _ in parts])
    position = np.concatenate([p for _, p, _ in parts], axis=1)
    cubes = np.concatenate([c for _, _, c in parts])
    order = np.argsort(key, kind="stable")
    ks = key[order]
    new = np.ones(len(ks), bool)
    new[1:] = ks[1:] != ks[:-1]
    inverse = np.empty(len(ks), np.int64)
    inverse[order] = np.cumsum(new) - 1
    vertices = np.take(position, order[new], axis=1)
    first = np.flatnonzero(new)
    runs = np.bitwise_or.reduceat(cubes[order], first)  # the cubes each vertex's copies saw
    pinch = (runs == 0b0101) | (runs == 0b1010)
    axis = ks[first] % 3
    # faces without a repeated corner, and of nonzero area (mesh_from_arrays's rule, against
    # the diagonal of all vertices: at least as strict), so that it has nothing to repair
    ft = inverse[np.ascontiguousarray(faces.T)]  # (3, f)
    keep = (ft[0] != ft[1]) & (ft[1] != ft[2]) & (ft[2] != ft[0])
    if not keep.all():  # rarely; the copy costs more than the test
        ft = np.compress(keep, ft, axis=1)
    diag2 = float(np.sum(np.ptp(vertices, axis=1) ** 2))
    keep = face_areas(vertices.T, ft.T) > 1e-12 * diag2
    if not keep.all():
        ft = np.compress(keep, ft, axis=1)
    return vertices.T, ft.T, _split_pinches(vertices, ft, pinch, axis).T  # Fortran-ordered


def _split_pinches(vertices, ft, pinch, axis):
    """``ft`` (3, f) with the pinch vertices (``pinch`` (n,), on voxel edges along ``axis``)
    of the faces in the cube behind them along the next axis renumbered n, n+1, ...: the
    cube of a face is the floor of its corners' minimum (its corners lie on the cube's edges
    or inside it)."""
    at = pinch[ft]  # (3, f)
    touched = np.flatnonzero(at.any(axis=0))
    if touched.size == 0:
        return ft
    sub = ft[:, touched]
    low = np.floor(np.take(vertices, sub, axis=1).min(axis=1))  # (3, k): each cube's corner
    copy = np.cumsum(pinch) - 1 + vertices.shape[1]
    fans = ft.copy()
    for j in range(3):
        v = sub[j]
        nxt = (axis[v] + 1) % 3
        behind = np.floor(vertices[nxt, v]) - low[nxt, np.arange(len(v))] == 1
        fans[j, touched] = np.where(at[j, touched] & behind, copy[v], v)
    return fans


_SIDE = 16  # tiles along the mosaic's last two axes: it grows in slabs of 256 tiles
_CHUNK = 1 << 14  # vertices per step of extract_surface's array work (L2-sized)


def _edge_vertices(verts, start, mosaic_flat, mask_flat, corner, dims):
    """Keys, float64 positions (3, n) in global voxel-index coordinates, and run cubes of
    marching cubes vertices ``verts`` (mosaic coordinates; ``start`` the first one's index):
    a vertex on a cube edge is recomputed on its edge and keyed by (base voxel g, axis);
    one inside a cube (Lewiner's cases) keeps its position and a key of its own, -1 - its
    index. The cubes: bit i set where the i-th cube around the edge, in turn (lower corner
    g, g - e_b, g - e_b - e_c, g - e_c; b, c the next two axes), lies in this vertex's tile
    and runs (``mask_flat``). Per coordinate (rows of (3, n) arrays: column slices of
    (n, 3) ones are strided)."""
    t = _E + 1
    row = _SIDE * t  # the mosaic's last two dimensions
    vt = verts.T.astype(np.float64)
    tile3 = np.floor((vt + 0.5) / t).astype(np.int64)
    local = vt - tile3 * t
    tid = (tile3[0] * _SIDE + tile3[1]) * _SIDE + tile3[2]
    rounded = np.round(local)
    off = np.abs(local - rounded) > 5e-5  # the axis a vertex moves along
    on_edge = off.sum(axis=0) == 1  # else a vertex inside a cube (Lewiner's cases)
    along = off & on_edge
    axis = np.where(along[1], 1, 0) + np.where(along[2], 2, 0)
    base = np.where(along, np.floor(local), rounded).astype(np.int64)
    m = tile3 * t + base  # the base voxel in the mosaic
    flat = (m[0] * row + m[1]) * row + m[2]
    d0 = mosaic_flat[flat].astype(np.float64)
    d1 = mosaic_flat[flat + (along[0] * row + along[1]) * row + along[2]].astype(np.float64)
    frac = np.where(on_edge, d0 / np.where(on_edge, d0 - d1, 1.0), 0.0)
    # np.take along the rows: numpy's a[:, idx] indexing is 3-4x slower
    g = np.take(corner, tid, axis=1) + base  # global base voxel
    key = ((g[0] * dims[1] + g[1]) * dims[2] + g[2]) * 3 + axis
    key = np.where(on_edge, key, -1 - start - np.arange(len(key)))  # inner: never shared
    position = g + along * frac
    inner = np.flatnonzero(~on_edge)
    position[:, inner] = (g - base + local)[:, inner]
    nb, nc = (axis + 1) % 3, (axis + 2) % 3
    b_b = np.take_along_axis(base, nb[None], axis=0)[0]  # the base voxel along them
    b_c = np.take_along_axis(base, nc[None], axis=0)[0]
    stride = np.array([row * row, row, 1])
    s_b, s_c = stride[nb], stride[nc]
    upper = flat + stride.sum()  # scikit-image marks a cube at its upper corner
    cubes = np.zeros(len(key), np.uint8)
    for bit, (db, dc) in enumerate(((0, 0), (1, 0), (1, 1), (0, 1))):
        inside = on_edge & (b_b >= db) & (b_b < _E + db) & (b_c >= dc) & (b_c < _E + dc)
        run = np.take(mask_flat, upper - db * s_b - dc * s_c, mode="clip")
        cubes |= (inside & run).astype(np.uint8) << bit
    return key, position, cubes


def merge_directory(directory: str | os.PathLike, conf: str | os.PathLike,
                    out_path: str | os.PathLike, settings: MergeSettings | None = None, *,
                    voxel: float | None = None, units_per_mm: float | None = None
                    ) -> MergeResult:
    """``fowljax merge DIR --conf POSES.conf -o MESH [--voxel SIZE]``: read every scan the
    conf lists from ``directory`` at its pose, merge (:func:`merge_views`) and write the mesh
    (any format :func:`fowljax.io.save_mesh` knows) atomically."""
    from ..io.meshfile import save_mesh
    from ..io.rangefile import read_conf_views

    views = read_conf_views(conf, directory)
    result = merge_views(views, None, settings, voxel=voxel, units_per_mm=units_per_mm)
    save_mesh(result.mesh, pathlib.Path(out_path))
    return result
