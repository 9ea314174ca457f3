"""The alignment stage: range images into one world frame (thesis 2.2; SPEC 1 "Alignment").

Host side. :func:`align_views` starts from given poses (a rig's nominal ones, or a ``.conf``)
and runs

1. **pairwise ICP, sequentially** (Besl & McKay; :func:`fowljax.core.icp.icp`): the fixed view
   is placed first; then, repeatedly, the not yet placed view that overlaps the placed ones
   most is registered against all of them together (views often do not overlap the first
   one), coarse to fine (``schedule``: correspondence distances with grid subsampling);
2. **simultaneous multi-view refinement** (Nishino & Ikeuchi;
   :func:`fowljax.core.multiview.multiview_refine`) of all views from the pairwise result,
   over the ordered pairs of views that overlap, point-to-plane, robust weights, the fixed
   view as the gauge.

Correspondences (``association``): for pinhole grids (the virtual scanner's; intrinsics
fitted from the points, :func:`fowljax.data.rangeimage.fit_pinhole`) by projective association
(:mod:`fowljax.core.projective`: project into the target view, one gather per point, normal
compatibility check), else by closest points (:func:`fowljax.core.icp.block_nearest`).

Lengths in :class:`fowljax.config.AlignSettings` are millimetres; ``units_per_mm`` says what
one millimetre is in the data (0.001 for the Stanford bunny, in metres; 1 for the finch
skulls), read off the scans' extent unless given (:mod:`fowljax.units`).
:func:`align_directory` is the ``fowljax align DIR --conf IN.conf -o OUT.conf`` command's
work.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import pathlib
import time
from typing import NamedTuple

import jax
import numpy as np

from ..core.results import RESULTS
from ..core.icp import ICPOptions, ICPSearch, icp, point_blocks
from ..core.multiview import ClosestTargets, multiview_refine
from ..core.projective import (PinholeGrids, ProjectiveOptions, multiview_projective,
                               projective_icp)
from ..units import Units, detect_units, extent_of
from ..errors import FowljaxError
from ..io.rangefile import read_conf, read_range_image, write_conf
from ..data.rangeimage import RangeImage, check_pose, fit_pinhole, grid_normals

__all__ = ["AlignResult", "AlignError", "align_views", "align_directory", "pair_residuals",
           "overlapping_pairs", "perturb_poses", "pose_differences", "ASSOCIATIONS",
           "view_intrinsics"]

_log = logging.getLogger(__name__)

ASSOCIATIONS = ("auto", "projective", "closest")


class AlignError(FowljaxError, ValueError):
    """The views cannot be aligned (no view overlaps the placed ones, a solve failed)."""


@dataclasses.dataclass(frozen=True)
class AlignResult:
    """Result of :func:`align_views`. ``poses`` (k, 4, 4) refined sensor-to-world poses (the
    multi-view result); ``pairwise_poses`` (k, 4, 4) after sequential pairwise ICP alone;
    ``residuals`` (k,) RMS point-to-plane residual of each view against its overlapping
    views at ``poses`` (data units); ``pairwise_residuals`` the same at ``pairwise_poses``;
    ``steps`` of the multi-view loop, ``result`` its :class:`RESULTS` code;
    ``pairwise_steps`` (k,) summed over the stages (0 for the fixed view),
    ``pairwise_results`` (k,) each view's last stage code; ``order`` the placement order;
    ``pairs`` (P, 2) the (source, target) view pairs of the refinement; ``units`` the
    data's :class:`~fowljax.units.Units` the millimetre settings were read in."""

    poses: np.ndarray
    pairwise_poses: np.ndarray
    residuals: np.ndarray
    pairwise_residuals: np.ndarray
    steps: int
    result: int
    pairwise_steps: np.ndarray
    pairwise_results: np.ndarray
    order: list
    pairs: np.ndarray
    units: Units | None = None


class _Prepared:
    """Per view: subsampled source points and target points/normals/usable in the sensor
    frame (normals from the full grid, then subsampled)."""

    def __init__(self, views: list[RangeImage]):
        self.views = views
        self.normals = [grid_normals(v) for v in views]
        self._cache = {}

    def source(self, i, step):
        v = self.views[i]
        return v.points[::step, ::step][v.mask[::step, ::step]]

    def target(self, i, step):
        key = (i, step)
        if key not in self._cache:
            v = self.views[i]
            n, ok = self.normals[i]
            m = v.mask[::step, ::step]
            self._cache[key] = (v.points[::step, ::step][m], n[::step, ::step][m],
                                ok[::step, ::step][m])
        return self._cache[key]


def _world(pose, pts):
    return pts @ pose[:3, :3].T + pose[:3, 3]


def _stack_targets(prep: _Prepared, step: int, block: int):
    """Stacked blocks and padded target arrays of every view (sensor frames)."""
    k = len(prep.views)
    tg = [prep.target(i, step) for i in range(k)]
    m = max(len(t[0]) for t in tg)
    nb = 1 << max(0, int(np.round(np.log2(max(1.0, m / block)))))
    bs = -(-m // nb)
    pts = np.zeros((k, m, 3))
    nrm = np.zeros((k, m, 3))
    use = np.zeros((k, m), bool)
    blocks = []
    for i, (p, n, u) in enumerate(tg):
        pts[i, :len(p)], nrm[i, :len(p)], use[i, :len(p)] = p, n, u
        mask = np.zeros(m, bool)
        mask[:len(p)] = True
        blocks.append(point_blocks(pts[i], mask, n_blocks=nb, block_size=bs))
    return _stack(blocks), pts, nrm, use


def _stack_sources(prep: _Prepared, step: int, block: int):
    k = len(prep.views)
    src = [prep.source(i, step) for i in range(k)]
    m = max(len(s) for s in src)
    nb = 1 << max(0, int(np.round(np.log2(max(1.0, m / block)))))
    bs = -(-m // nb)
    return _stack([point_blocks(s, n_blocks=nb, block_size=bs) for s in src])


def _stack(blocks):
    return jax.tree.map(lambda *x: jax.numpy.stack(x), *blocks)


class _Refinement(NamedTuple):
    """How :func:`_multiview` moves the poses: ``steps`` (0: only the residuals at
    the given poses), ``tolerance``, the robust ``loss`` and its ``scale`` (data units)."""

    steps: int = 0
    tolerance: float = 1.0
    loss: str = "none"
    scale: float = 1.0


def _multiview(prep, poses, pairs, *, max_distance, steps, block, fixed=0,
               refinement=_Refinement()):
    """:func:`multiview_refine` of the views' points at ``steps`` = (source, target) grid
    steps."""
    sources = _stack_sources(prep, steps[0], block)
    targets = ClosestTargets(*_stack_targets(prep, steps[1], block))
    r = refinement
    return multiview_refine(sources, targets, poses, pairs, max_distance=max_distance,
                            fixed=fixed, max_steps=r.steps, tolerance=r.tolerance,
                            robust_loss=r.loss, robust_scale=r.scale)


def overlapping_pairs(views: list[RangeImage], poses, *, max_distance: float,
                      min_overlap: float, source_step: int, target_step: int,
                      block: int = 64, prep=None) -> tuple[np.ndarray, np.ndarray]:
    """Ordered pairs (i, j) whose overlap, the fraction of view i's (subsampled) points
    with a usable correspondence in view j within ``max_distance``, is at least
    ``min_overlap``: ``(pairs (P, 2), overlap (k, k))``."""
    k = len(views)
    allp = np.array([(i, j) for i in range(k) for j in range(k) if i != j], dtype=np.int32)
    prep = _Prepared(views) if prep is None else prep
    sol = _multiview(prep, np.asarray(poses), allp, max_distance=max_distance,
                     steps=(source_step, target_step), block=block)
    n = np.array([len(prep.source(i, source_step)) for i in range(k)])
    frac = np.zeros((k, k))
    frac[allp[:, 0], allp[:, 1]] = np.asarray(sol.pair_inliers) / np.maximum(n[allp[:, 0]], 1)
    return allp[frac[allp[:, 0], allp[:, 1]] >= min_overlap], frac


def pair_residuals(views: list[RangeImage], poses, pairs, *, max_distance: float,
                   source_step: int = 2, target_step: int = 1, block: int = 64,
                   prep=None) -> np.ndarray:
    """Mean absolute point-to-plane residual (P,) of each ordered pair (i, j) at ``poses``:
    view i's points (every ``source_step``-th row and column) against their closest usable
    points of view j within ``max_distance``, ``|(T_i p - T_j q) . R_j n_q|``."""
    prep = _Prepared(views)
    sol = _multiview(prep, np.asarray(poses), np.asarray(pairs, np.int32),
                     max_distance=max_distance, steps=(source_step, target_step), block=block)
    return np.asarray(sol.pair_residual)


def _pairwise(prep: _Prepared, poses: np.ndarray, *, fixed, schedule, mm,
              icp_options: ICPOptions, min_overlap, block):
    """Each view in turn ICP-aligned to the union of those placed, through the
    ``schedule``'s stages; ``icp_options``' ``max_distance`` is each stage's distance."""
    k = len(prep.views)
    poses = poses.copy()
    placed = [fixed]
    iters = np.zeros(k, np.int64)
    codes = np.zeros(k, np.int64)
    d0, s0, t0 = schedule[0]
    # overlaps at the starting poses, at the coarsest stage's distance
    _, frac = overlapping_pairs(prep.views, poses, max_distance=d0 * mm, min_overlap=0.0,
                                source_step=s0, target_step=t0, block=block, prep=prep)
    while len(placed) < k:
        i = _next_view(frac, placed, min_overlap, prep.views, d0)
        tick = time.perf_counter()
        for dist, s_step, t_step in schedule:
            tp, tn, tu = _union(prep, poses, placed, t_step)
            src = _world(poses[i], prep.source(i, s_step))
            # one padded shape per stage (the largest view; all views together), so the
            # stage compiles once
            n_src = max(len(prep.source(j, s_step)) for j in range(k))
            n_tgt = sum(len(prep.target(j, t_step)[0]) for j in range(k))
            sb = point_blocks(src, **_block_shape(n_src, block))
            tb = point_blocks(tp, **_block_shape(n_tgt, block))
            sol = icp(src, tp, icp_options._replace(max_distance=dist * mm),
                      target_normals=tn, target_usable=tu,
                      search=ICPSearch(source_blocks=sb, target_blocks=tb, pad_to=n_tgt))
            if int(sol.result) in (RESULTS.nonfinite, RESULTS.degenerate_input):
                raise AlignError(f"{prep.views[i].name or f'view {i}'}: pairwise ICP failed "
                                 f"at {dist:g} mm: {RESULTS(int(sol.result)).message}")
            poses[i] = np.asarray(sol.transform) @ poses[i]
            _log.debug("pairwise %s at %g mm: %d iterations, result %d, rmse %.3g, "
                       "fitness %.3f (%.1f s)", prep.views[i].name or i, dist,
                       int(sol.steps), int(sol.result), float(sol.rmse),
                       float(sol.fitness), time.perf_counter() - tick)
            tick = time.perf_counter()
            iters[i] += int(sol.steps)
            codes[i] = int(sol.result)
        placed.append(i)
    return poses, iters, codes, placed


def _next_view(frac: np.ndarray, placed: list, min_overlap: float, views, d0: float) -> int:
    """The unplaced view that overlaps the placed ones most (``frac`` (k, k) overlap
    fractions); an :class:`AlignError` if even its best overlap is below ``min_overlap``."""
    score = frac[:, placed].sum(axis=1)
    score[placed] = -1.0
    i = int(np.argmax(score))
    best_frac = float(frac[i, placed].max())
    if best_frac < min_overlap:
        raise AlignError(f"{views[i].name or f'view {i}'}: no unplaced view overlaps the "
                         f"placed ones (best overlap {best_frac:.1%} at {d0:g} mm)")
    return i


def _block_shape(n, block):
    nb = 1 << max(0, int(np.round(np.log2(max(1.0, n / block)))))
    return dict(n_blocks=nb, block_size=16 * max(1, -(-n // (16 * nb))))


def _union(prep, poses, placed, step):
    pts, nrm, use = [], [], []
    for j in placed:
        p, n, u = prep.target(j, step)
        pts.append(_world(poses[j], p))
        nrm.append(n @ poses[j][:3, :3].T)
        use.append(u)
    return np.concatenate(pts), np.concatenate(nrm), np.concatenate(use)


# ----------------------------------------------------------------------------------------
# Projective association (pinhole grids; fowljax.core.projective).


def view_intrinsics(views: list[RangeImage]) -> np.ndarray | None:
    """``(f, cx, cy)`` (k, 3) of every view's grid (:func:`fowljax.data.rangeimage.fit_pinhole`),
    or None when some view is not a pinhole grid (or the grids differ in shape)."""
    if len({v.shape for v in views}) != 1:
        return None
    fits = [fit_pinhole(v) for v in views]
    if any(f is None for f in fits):
        return None
    return np.stack([f.intrinsics for f in fits])


class _Grids:
    """Per view: the full grid (flat, sensor frame), its normals and usable pixels, and the
    subsampled source points with their normals, padded to common sizes."""

    def __init__(self, views: list[RangeImage], intrinsics: np.ndarray):
        self.views = views
        self.shape = views[0].shape
        h, w = self.shape
        nrm = [grid_normals(v) for v in views]
        self.normals = nrm
        dtype = jax.numpy.float64 if jax.config.jax_enable_x64 else jax.numpy.float32
        # on the device once (the kernels would copy host arrays on every call)
        usable = jax.numpy.asarray(np.stack([ok.reshape(h * w) for _, ok in nrm]))
        self.targets = PinholeGrids(
            jax.numpy.asarray(np.stack([v.points.reshape(h * w, 3) for v in views]), dtype),
            jax.numpy.asarray(np.stack([n.reshape(h * w, 3) for n, _ in nrm]), dtype),
            usable, np.asarray(intrinsics, dtype=np.float64), self.shape)
        self._cache = {}

    def sources(self, n: int):
        """(k, n, 3) points, (k, n, 3) normals, (k, n) mask: per view at most ``n`` of its
        pixels with a normal, evenly spaced in row-major order, padded (a fixed ``n``:
        the same shapes for every specimen, so the kernels compile once)."""
        if n not in self._cache:
            k = len(self.views)
            pts, nrm, mask = np.zeros((k, n, 3)), np.zeros((k, n, 3)), np.zeros((k, n), bool)
            for i, (v, (nv, ok)) in enumerate(zip(self.views, self.normals)):
                p, q = v.points[ok], nv[ok]
                idx = np.unique(np.round(np.linspace(0, len(p) - 1, min(n, len(p))))
                                .astype(np.int64)) if len(p) else np.zeros(0, np.int64)
                pts[i, :len(idx)], nrm[i, :len(idx)], mask[i, :len(idx)] = p[idx], q[idx], True
            self._cache[n] = (pts, nrm, mask)
        return self._cache[n]

    def all_pairs(self):
        k = len(self.views)
        return np.array([(i, j) for i in range(k) for j in range(k) if i != j], np.int32)

    def multiview(self, poses, options: ProjectiveOptions, pair_use=None, *, n, fixed=0):
        """:func:`multiview_projective` of ``n`` source points a view over every ordered
        pair (``pair_use`` the ones used)."""
        pts, nrm, mask = self.sources(n)
        return multiview_projective(pts, nrm, mask, self.targets, poses, self.all_pairs(),
                                    options, fixed=fixed, pair_use=pair_use)

    def overlaps(self, poses, options: ProjectiveOptions, *, n):
        """(k, k) fraction of view i's source points with a projective partner in view j
        (pairs as ``options`` keeps them)."""
        k = len(self.views)
        allp = self.all_pairs()
        sol = self.multiview(poses, _evaluation(options, options.max_distance), n=n)
        count = self.sources(n)[2].sum(axis=1)
        frac = np.zeros((k, k))
        frac[allp[:, 0], allp[:, 1]] = np.asarray(sol.pair_inliers) / np.maximum(
            count[allp[:, 0]], 1)
        return frac


def _evaluation(options: ProjectiveOptions, max_distance: float) -> ProjectiveOptions:
    """``options`` that only evaluate the pairs within ``max_distance``: no step, no
    robust weights."""
    return options._replace(max_distance=max_distance, max_steps=0, tolerance=1.0,
                            step_tolerance=0.0, robust_loss="none", robust_scale=1.0)


def _pairwise_projective(g: _Grids, poses, options: ProjectiveOptions, *, fixed, schedule,
                         unit, min_overlap, overlap_points):
    k = len(g.views)
    poses = poses.copy()
    placed = [fixed]
    iters = np.zeros(k, np.int64)
    codes = np.zeros(k, np.int64)
    d0 = schedule[0][0]
    frac = g.overlaps(poses, options._replace(max_distance=d0 * unit), n=overlap_points)
    while len(placed) < k:
        i = _next_view(frac, placed, min_overlap, g.views, d0)
        active = np.zeros(k, bool)
        active[placed] = True
        for dist, n in schedule:
            pts, nrm, mask = g.sources(n)
            world = _world(poses[i], pts[i])
            wn = nrm[i] @ poses[i][:3, :3].T
            sol = projective_icp(world, wn, mask[i], g.targets, poses,
                                 options._replace(max_distance=dist * unit), active=active)
            if int(sol.result) in (RESULTS.nonfinite, RESULTS.degenerate_input):
                raise AlignError(f"{g.views[i].name or f'view {i}'}: pairwise ICP failed "
                                 f"at {dist:g} mm: {RESULTS(int(sol.result)).message}")
            poses[i] = np.asarray(sol.transform) @ poses[i]
            iters[i] += int(sol.steps)
            codes[i] = int(sol.result)
        placed.append(i)
    return poses, iters, codes, placed


def _rigid(poses) -> np.ndarray:
    """``poses`` (k, 4, 4) in float64 with each rotation block replaced by its nearest
    rotation (SVD polar factor): the kernels may run in float32, whose products drift from
    orthonormal by ~1e-6, more than :func:`check_pose` accepts downstream."""
    p = np.array(poses, dtype=np.float64)
    u, _, vt = np.linalg.svd(p[:, :3, :3])
    p[:, :3, :3] = u @ vt
    p[:, 3] = (0.0, 0.0, 0.0, 1.0)
    return p


def _scan_diagonal(views, poses) -> float:
    """Bounding-box diagonal of the views' valid points (every 16th) at ``poses``."""
    pts = np.concatenate([v.sensor_points()[::16] @ p[:3, :3].T + p[:3, 3]
                          for v, p in zip(views, poses)])
    return float(np.linalg.norm(np.ptp(pts, axis=0))) if len(pts) else 1.0


def _align_projective(views, poses, settings, intrinsics, *, fixed, mm):
    g = _Grids(views, intrinsics)
    schedule, multiview_schedule = settings.projective_schedule, settings.projective_multiview
    min_overlap = settings.min_overlap
    unit = _scan_diagonal(views, poses)  # the schedules' distances are fractions of it
    options = ProjectiveOptions(
        max_distance=schedule[0][0] * unit, max_steps=settings.icp_max_steps,
        tolerance=settings.icp_tolerance, step_tolerance=settings.step_tolerance_mm * mm,
        robust_loss=settings.robust_loss, robust_scale=settings.robust_scale_mm * mm,
        normal_cos=settings.normal_cos, window=settings.window)
    pw, iters, codes, order = _pairwise_projective(
        g, poses, options, fixed=fixed, schedule=schedule, unit=unit, min_overlap=min_overlap,
        overlap_points=multiview_schedule[0][1])
    d_mv, n_mv = multiview_schedule[0]
    frac = g.overlaps(pw, options._replace(max_distance=d_mv * unit), n=n_mv)
    allp = g.all_pairs()
    use = frac[allp[:, 0], allp[:, 1]] >= min_overlap
    pairs = allp[use]
    lonely = sorted(set(range(len(views))) - set(pairs.ravel().tolist()))
    if lonely:
        raise AlignError(f"views {[views[i].name or i for i in lonely]} overlap no other view")
    refined, it_total, result = pw, 0, RESULTS.successful
    for dist, n in multiview_schedule:
        sol = g.multiview(refined, options._replace(
            max_distance=dist * unit, max_steps=settings.multiview_max_steps), use, n=n,
            fixed=fixed)
        if int(sol.result) in (RESULTS.nonfinite, RESULTS.degenerate_input):
            raise AlignError(f"multi-view refinement failed: "
                             f"{RESULTS(int(sol.result)).message}")
        refined = np.asarray(sol.poses)
        it_total += int(sol.steps)
        result = int(sol.result)

    def view_rms(p):
        s = g.multiview(p, _evaluation(options, settings.residual_distance_mm * mm), use,
                        n=multiview_schedule[-1][1])
        return np.asarray(s.residual)

    refined, pw = _rigid(refined), _rigid(pw)
    return AlignResult(refined, pw, view_rms(refined), view_rms(pw), it_total, int(result),
                       iters, codes, order, pairs)



def align_views(views: list[RangeImage], poses, settings, *, fixed: int = 0,
                units_per_mm: float | None = None) -> AlignResult:
    """Align range images: pairwise ICP, sequential, then multi-view refinement.

    ``views`` k range images (their own poses are ignored); ``poses`` (k, 4, 4) starting
    sensor-to-world poses; ``settings`` :class:`fowljax.config.AlignSettings` (``[align]``
    of ``configs/thesis.toml``); ``fixed`` the view that keeps its pose (the gauge).
    ``units_per_mm``: one mm in the data's units; None reads it off the scans' extent at the
    start poses (:func:`~fowljax.units.detect_units`: metres or millimetres). Pairs
    overlapping less than ``min_overlap`` (fraction of the source's points) are not used;
    the reported residuals pair points within ``residual_distance_mm``. Raises
    :class:`AlignError` when a view overlaps none of the others.

    ``association``: how correspondences are found. ``"projective"``: by projecting into
    the target view's pinhole grid (:mod:`fowljax.core.projective`; intrinsics fitted from
    the grids, :func:`view_intrinsics`; AlignError if a view is not a pinhole grid), always
    point-to-plane, the pairwise stages of ``projective_distances`` / ``projective_points``
    then the multi-view stages of ``projective_multiview_*``, with the robust loss; pairs
    whose normals agree less than ``normal_cos`` are rejected, ``window`` the pixel
    neighbourhood searched around each projection; a loop also stops when no point moves by
    more than ``step_tolerance_mm`` in a step. ``"closest"``: closest points (the k-d block
    search in blocks of ``block`` points; the stages of ``closest_*``, then the multi-view
    refinement at ``multiview_*``). ``"auto"``: projective when every view is a pinhole
    grid (the virtual scanner's), else closest (the Stanford scans).
    """
    association = settings.association
    if association not in ASSOCIATIONS:
        raise ValueError(f"association must be one of {ASSOCIATIONS}, got {association!r}")
    k = len(views)
    if k < 2:
        raise AlignError(f"alignment needs 2 or more views, got {k}")
    poses = np.asarray(poses, dtype=np.float64)
    if poses.shape != (k, 4, 4):
        raise ValueError(f"poses must be ({k}, 4, 4), got {poses.shape}")
    for i, p in enumerate(poses):
        check_pose(p, source=views[i].name or None, what=f"pose of view {i}")
    if not 0 <= fixed < k:
        raise ValueError(f"fixed must be in 0..{k - 1}, got {fixed}")
    units = detect_units(_scans_extent(views, poses), units_per_mm)
    mm = units.units_per_mm
    if association != "closest":
        intrinsics = view_intrinsics(views)
        if intrinsics is None and association == "projective":
            raise AlignError("projective association needs pinhole grids of one shape; some "
                             "view is not one (use association='closest')")
        if intrinsics is not None:
            result = _align_projective(views, poses, settings, intrinsics, fixed=fixed, mm=mm)
            return dataclasses.replace(result, units=units)
    prep = _Prepared(views)
    block, min_overlap = settings.block, settings.min_overlap
    pw, iters, codes, order = _pairwise(
        prep, poses, fixed=fixed, schedule=settings.closest_schedule, mm=mm,
        icp_options=ICPOptions(0.0, settings.icp_method, settings.icp_max_steps,
                               settings.icp_tolerance, settings.icp_trim),
        min_overlap=min_overlap, block=block)
    distance = settings.multiview_distance_mm * mm
    pairs, _ = overlapping_pairs(views, pw, max_distance=distance, min_overlap=min_overlap,
                                 source_step=settings.overlap_source_step,
                                 target_step=settings.overlap_target_step, block=block,
                                 prep=prep)
    lonely = sorted(set(range(k)) - set(pairs.ravel().tolist()))
    if lonely:
        raise AlignError(f"views {[views[i].name or i for i in lonely]} overlap no other view")
    refinement = _Refinement(settings.multiview_max_steps, settings.icp_tolerance,
                             settings.robust_loss, settings.robust_scale_mm * mm)
    sol = _multiview(prep, pw, pairs, max_distance=distance,
                     steps=(settings.multiview_source_step, settings.multiview_target_step),
                     block=block, fixed=fixed, refinement=refinement)
    refined = np.asarray(sol.poses)
    _log.debug("multiview: %d pairs, %d iterations, result %d", len(pairs),
               int(sol.steps), int(sol.result))
    if int(sol.result) in (RESULTS.nonfinite, RESULTS.degenerate_input):
        raise AlignError(f"multi-view refinement failed: {RESULTS(int(sol.result)).message}")

    def view_rms(p):
        s = _multiview(prep, p, pairs, max_distance=settings.residual_distance_mm * mm,
                       steps=(2, 1), block=block, fixed=fixed)
        return np.asarray(s.residual)

    refined, pw = _rigid(refined), _rigid(pw)
    return AlignResult(refined, pw, view_rms(refined), view_rms(pw), int(sol.steps),
                       int(sol.result), iters, codes, order, pairs, units)


def _scans_extent(views: list[RangeImage], poses: np.ndarray) -> float:
    """Bounding-box diagonal of the views' points (every 16th) at ``poses``, data units."""
    return extent_of([v.sensor_points()[::16] @ p[:3, :3].T + p[:3, 3]
                      for v, p in zip(views, poses)])


def perturb_poses(poses, rotation_deg: float, translation: float, *, seed: int,
                  fixed: int | None = 0, centres=None) -> np.ndarray:
    """Every pose but ``fixed`` moved by a rotation of exactly ``rotation_deg`` about a
    random axis through ``centres[i]`` (default the world origin) and a translation of
    length ``translation`` in a random direction (``numpy.random.default_rng(seed)``):
    ``p -> R (p - c) + c + t`` applied after the pose."""
    poses = np.array(poses, dtype=np.float64)
    rng = np.random.default_rng(seed)
    k = len(poses)
    centres = np.zeros((k, 3)) if centres is None else np.asarray(centres, dtype=np.float64)
    out = poses.copy()
    for i in range(k):
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        direction = rng.normal(size=3)
        direction /= np.linalg.norm(direction)
        if i == fixed:
            continue
        a = np.deg2rad(rotation_deg)
        kx = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
        r = np.eye(3) + np.sin(a) * kx + (1 - np.cos(a)) * kx @ kx
        step = np.eye(4)
        step[:3, :3] = r
        step[:3, 3] = centres[i] - r @ centres[i] + translation * direction
        out[i] = step @ poses[i]
    return out


def pose_differences(poses, reference, *, fixed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Rotation angles (degrees) and translation distances (k,) between ``poses`` and
    ``reference``, both taken relative to view ``fixed`` (``T_f^-1 T_i``)."""
    poses, reference = np.asarray(poses), np.asarray(reference)

    def rel(p):
        inv = np.linalg.inv(p[fixed])
        return np.einsum("ij,kjl->kil", inv, p)

    a, b = rel(poses), rel(reference)
    dr = np.einsum("kji,kjl->kil", b[:, :3, :3], a[:, :3, :3])
    cos = np.clip((np.trace(dr, axis1=1, axis2=2) - 1) / 2, -1, 1)
    return np.rad2deg(np.arccos(cos)), np.linalg.norm(a[:, :3, 3] - b[:, :3, 3], axis=1)


def align_directory(directory: str | os.PathLike, conf_in: str | os.PathLike,
                    conf_out: str | os.PathLike, settings, *, fixed: int = 0,
                    units_per_mm: float | None = None) -> AlignResult:
    """``fowljax align DIR --conf IN.conf -o OUT.conf``: read the scans ``conf_in`` lists
    (file names relative to ``directory``), align them from its poses
    (:func:`align_views`), and write the refined poses to ``conf_out`` (same names and
    camera line)."""
    conf = read_conf(conf_in)
    if len(conf.names) < 2:
        raise AlignError(f"{conf_in}: lists {len(conf.names)} view"
                         f"{'' if len(conf.names) == 1 else 's'}; alignment needs 2 or more")
    folder = pathlib.Path(directory)
    views = [read_range_image(folder / name, pose=pose)
             for name, pose in zip(conf.names, conf.poses)]
    result = align_views(views, conf.poses, settings, fixed=fixed, units_per_mm=units_per_mm)
    write_conf(conf_out, conf.names, result.poses, camera=conf.camera)
    return result
