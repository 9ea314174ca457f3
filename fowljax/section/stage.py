"""The cross-section stage: characteristic plane, mesh-plane section, outer profile curve,
NURBS fit and feature vectors of every specimen (thesis 3.1.1-3.1.4; SPEC 2.1-2.4).

Host side (numpy, scipy k-d trees, matplotlib for the pictures); the numerical kernels
(Jacobi eigen-solver, NURBS least squares, features, Procrustes) are in :mod:`fowljax.core`.

The steps, per specimen:

1. **Plane** (SPEC 2.1): the vertex covariance ``S = (1/N) sum (x_i - m)(x_i - m)^T`` is
   eigen-decomposed by the Jacobi method (vertex-weighted, as the thesis: every vertex counts
   once). The thesis's plane (rule ``"pca"``) has the normal ``w3``. Rule ``"symmetric"``
   (beyond the thesis) takes, of the three planes through ``m`` with normals ``w1, w2, w3``,
   the one about which the mesh is most mirror-symmetric: area-uniform surface samples are
   reflected in the plane and their mean distance to the nearest surface sample, divided by
   the samples' RMS radius, is the plane's *asymmetry score* (0 = perfect mirror). When
   ``lambda2 ~ lambda3`` no PCA plane need be the mid-sagittal one, so the planes through
   ``w1`` are scanned too and the best is polished (tilt and offset, Nelder-Mead).
2. **Section** (SPEC 2.2): every triangle whose corners lie on both sides gives one segment.
3. **Horizontal line**: the farthest pair of section points (convex hull, then all pairs).
4. **Orientation**, decided by shape, never by the file's pose: the beak end of the line is
   the one whose end quarter holds less of the mesh's surface area (the bill is a thin cone,
   the braincase a ball); dorsal is the side of the line where the section's outer envelope
   encloses more area (the cranial vault). ``beak_direction`` / ``dorsal_direction`` override
   this for collections with a known pose.
5. **Outer profile**: in the line frame (``t`` along the line from the beak tip, ``h`` along
   its dorsal normal) the upper envelope ``max h`` of the dorsal section over ``0 <= t <= L``,
   evaluated exactly on a fine grid of stations from the segments (so inner contours --
   nostrils, orbits, the brain cavity -- and stray pieces below the envelope drop out), then
   resampled at equal arc length. Points are sorted from beak to back.
"""

from __future__ import annotations

import dataclasses
import functools
import time
from pathlib import Path

import numpy as np
import scipy.spatial

from ..config import SectionSettings
from ..core.results import RESULTS
from ..core.frame import canonical_frame, canonical_order, proper_frame, to_frame
from ..errors import FowljaxError
from ..io.files import write_bytes_atomic, write_csv
from ..io.landmarks import write_markups, write_tps
from ..data.mesh import Mesh, face_areas, surface_samples
from ..units import Units, extent_of, median_units

__all__ = ["SectionError", "CharacteristicPlane", "Profile", "ProfileResult",
           "characteristic_plane", "mirror_asymmetry", "plane_section", "extract_profile",
           "profile_specimens", "write_profile_outputs", "profile_picture", "profile_units"]


class SectionError(FowljaxError, ValueError):
    """A specimen's cross-section cannot be used (the plane misses the mesh, the section is
    empty or degenerate); ``name`` is the specimen."""

    def __init__(self, name: str, problem: str):
        self.name = name
        self.problem = problem
        super().__init__(f"{name}: {problem}")


@dataclasses.dataclass(frozen=True)
class CharacteristicPlane:
    """The plane ``normal . (x - origin) = 0``. ``axes`` (3, 3): the PCA eigenvectors
    ``w1, w2, w3`` as rows (variances ``variances``, descending); ``chosen``: the PCA axis
    closest to the normal (2 is the thesis's plane); ``scores`` (3,): the mirror asymmetry
    of the plane through the vertex mean with normal ``w_k`` (fraction of the RMS radius);
    ``score``: the chosen plane's; ``rule``: which rule chose it; ``refine_evaluations``:
    score evaluations of :func:`refine_symmetry_plane` (0 for ``"pca"``)."""

    rule: str
    origin: np.ndarray
    normal: np.ndarray
    axes: np.ndarray
    variances: np.ndarray
    chosen: int
    scores: np.ndarray
    score: float
    jacobi_steps: int
    refine_evaluations: int


@dataclasses.dataclass(frozen=True)
class Profile:
    """A specimen's outer profile in the line frame: ``points`` (m, 2) as ``(t, h)``, ``t``
    along the horizontal line from the beak tip (0) to the back (``line_length``), ``h``
    the height on the dorsal side. ``origin`` (3,) is the beak end of the line and
    ``t_axis``, ``h_axis`` (3,) the frame's unit vectors in the mesh's coordinates.
    ``section`` (S, 2, 2): every section segment in the same frame (for pictures).
    ``orientation``: ``"shape"`` or ``"pose"`` and the two decision scores (positive =
    confident): ``beak_score`` (relative surface-area difference of the end quarters) and
    ``dorsal_score`` (relative envelope-area difference of the two sides)."""

    points: np.ndarray
    line_length: float
    origin: np.ndarray
    t_axis: np.ndarray
    h_axis: np.ndarray
    section: np.ndarray
    orientation: str
    beak_score: float
    dorsal_score: float

    def to_mesh_frame(self, points2: np.ndarray) -> np.ndarray:
        """Points (k, 2) of the line frame as points (k, 3) of the mesh."""
        p = np.asarray(points2, dtype=np.float64)
        return self.origin + p[:, :1] * self.t_axis + p[:, 1:2] * self.h_axis


# --------------------------------------------------------------------------- plane


def _vertex_pca(vertices: np.ndarray, tolerance: float, max_steps: int):
    """Mean, eigenvalues (desc), eigenvectors (rows) and sweeps of the vertex covariance
    (SPEC 2.1), by the JAX Jacobi solver."""
    m = vertices.mean(axis=0)
    x = vertices - m
    cov = x.T @ x / len(x)
    sol = _jitted_jacobi(float(tolerance), int(max_steps))(cov)
    if int(sol.result) != RESULTS.successful:
        raise FowljaxError(f"Jacobi eigen-solver: {RESULTS(int(sol.result)).message}")
    return m, np.asarray(sol.values), np.asarray(sol.vectors).T, int(sol.steps)


def mirror_asymmetry(samples: np.ndarray, origin: np.ndarray, normals: np.ndarray,
                     tree: scipy.spatial.cKDTree | None = None, *,
                     queries: int | None = None) -> np.ndarray:
    """Mirror asymmetry of the surface about each plane ``n_k . (x - origin) = 0``: the mean
    distance of the reflected samples to the nearest sample, divided by the samples' RMS
    distance from their centroid (a size that does not depend on the pose).
    ``normals`` (k, 3) unit; returns (k,). ``queries``: reflect only the first so many
    samples (they are in random order), for speed."""
    tree = scipy.spatial.cKDTree(samples) if tree is None else tree
    size = _rms_radius(samples)
    q = samples if queries is None else samples[:queries]
    out = []
    for n in np.atleast_2d(normals):
        d = (q - origin) @ n
        dist, _ = tree.query(q - 2.0 * d[:, None] * n, k=1)
        out.append(dist.mean() / size)
    return np.asarray(out)


def _rms_radius(points: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum((points - points.mean(axis=0)) ** 2, axis=1))))


def refine_symmetry_plane(samples: np.ndarray, origin: np.ndarray, normal: np.ndarray,
                          settings: SectionSettings, *,
                          tree: scipy.spatial.cKDTree | None = None):
    """Polish a mirror plane (beyond the thesis): minimise :func:`mirror_asymmetry` over the
    plane's two tilt angles and its offset along the normal (Nelder-Mead from the start
    plane, initial steps ``settings.plane_refine_step_deg`` and 1 % of the RMS radius, at
    most ``settings.plane_refine_evaluations``; ``settings.symmetry_queries`` reflected
    samples per evaluation). Returns ``(origin, normal, evaluations)``."""
    import scipy.optimize

    max_evaluations, queries = settings.plane_refine_evaluations, settings.symmetry_queries
    tree = scipy.spatial.cKDTree(samples) if tree is None else tree
    size = _rms_radius(samples)
    n0 = normal / np.linalg.norm(normal)
    e1, e2 = _plane_basis(n0)

    def plane(p):
        n = n0 + np.tan(p[0]) * e1 + np.tan(p[1]) * e2
        n /= np.linalg.norm(n)
        return origin + p[2] * size * n0, n

    def score(p):
        o, n = plane(p)
        return float(mirror_asymmetry(samples, o, n[None], tree, queries=queries)[0])

    step = np.deg2rad(settings.plane_refine_step_deg)
    simplex = np.array([[0, 0, 0], [step, 0, 0], [0, step, 0], [0, 0, 0.01]], dtype=float)
    res = scipy.optimize.minimize(score, np.zeros(3), method="Nelder-Mead",
                                  options=dict(initial_simplex=simplex, xatol=1e-4,
                                               fatol=1e-7, maxfev=max_evaluations))
    best = res.x if res.fun <= score(np.zeros(3)) else np.zeros(3)
    o, n = plane(best)
    return o, n, int(res.nfev)


def characteristic_plane(mesh: Mesh, settings: SectionSettings, *,
                         seed: int = 0) -> CharacteristicPlane:
    """The characteristic plane of ``mesh`` by ``settings.plane_rule``: the vertex PCA by
    the Jacobi method (``jacobi_tolerance``, ``jacobi_max_steps``), mirror asymmetry scored
    on ``symmetry_samples`` surface samples drawn with ``seed``.

    ``"pca"`` (thesis 3.1.1): normal ``w3`` through the vertex mean. ``"symmetric"`` (beyond
    the thesis): the most mirror-symmetric plane. Its start is the best of the three PCA
    planes and of the planes containing ``w1`` (normals ``cos a w2 + sin a w3`` every
    ``symmetry_scan_deg``, scored on ``symmetry_queries`` samples): when ``lambda2 ~
    lambda3`` (skulls as wide as tall) ``w2`` and ``w3`` are mixed arbitrarily and no PCA
    plane is the mid-sagittal one, but the long axis ``w1`` still lies in it. With
    ``refine_plane`` the start is polished by :func:`refine_symmetry_plane`. The asymmetry
    scores of the three PCA planes are recorded for either rule, and ``symmetric_score`` is
    the chosen plane's."""
    rule, queries = settings.plane_rule, settings.symmetry_queries
    if rule not in ("pca", "symmetric"):
        raise ValueError(f"plane rule must be 'pca' or 'symmetric', not {rule!r}")
    v = np.asarray(mesh.vertices, dtype=np.float64)
    m, values, axes, sweeps = _vertex_pca(v, settings.jacobi_tolerance,
                                          settings.jacobi_max_steps)
    samples = surface_samples(v, mesh.triangles, settings.symmetry_samples, seed=seed)
    tree = scipy.spatial.cKDTree(samples)
    scores = mirror_asymmetry(samples, m, axes, tree)
    if rule == "pca":
        return CharacteristicPlane(rule=rule, origin=m, normal=axes[2], axes=axes,
                                   variances=values, chosen=2, scores=scores,
                                   score=float(scores[2]), jacobi_steps=sweeps,
                                   refine_evaluations=0)
    angles = np.deg2rad(np.arange(0.0, 180.0, settings.symmetry_scan_deg))
    scan = np.cos(angles)[:, None] * axes[1] + np.sin(angles)[:, None] * axes[2]
    scan_scores = mirror_asymmetry(samples, m, scan, tree, queries=queries)
    best = int(np.argmin(scores))
    origin, normal = m, axes[best]
    if scan_scores.min() < mirror_asymmetry(samples, m, axes[best][None], tree,
                                            queries=queries)[0]:
        normal = scan[int(np.argmin(scan_scores))]
    iterations = 0
    if settings.refine_plane:
        origin, normal, iterations = refine_symmetry_plane(samples, origin, normal, settings,
                                                           tree=tree)
    score = float(mirror_asymmetry(samples, origin, normal[None], tree)[0])
    chosen = int(np.argmax(np.abs(axes @ normal)))
    return CharacteristicPlane(rule=rule, origin=origin, normal=normal, axes=axes,
                               variances=values, chosen=chosen, scores=scores, score=score,
                               jacobi_steps=sweeps, refine_evaluations=iterations)


# --------------------------------------------------------------------------- section


def plane_section(vertices: np.ndarray, triangles: np.ndarray, origin: np.ndarray,
                  normal: np.ndarray) -> np.ndarray:
    """Segments (S, 2, 3) where the plane ``normal . (x - origin) = 0`` cuts the triangles:
    one per triangle with corners on both sides. A corner exactly on the plane counts as
    on the positive side, so no triangle gives a point-sized segment twice."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(triangles)
    d = (v - origin) @ normal
    side = d >= 0.0
    s = side[f]
    crossing = s.any(axis=1) & ~s.all(axis=1)
    f, s = f[crossing], s[crossing]
    # The lone corner (the one on the minority side) and the other two, in cyclic order.
    lone = np.where(s.sum(axis=1) == 1, np.argmax(s, axis=1), np.argmin(s, axis=1))
    idx = np.arange(len(f))
    a = f[idx, lone]
    b = f[idx, (lone + 1) % 3]
    c = f[idx, (lone + 2) % 3]

    def cut(i, j):
        t = d[i] / (d[i] - d[j])
        return v[i] + t[:, None] * (v[j] - v[i])

    return np.stack([cut(a, b), cut(a, c)], axis=1)


def _plane_basis(normal: np.ndarray) -> np.ndarray:
    """Two orthonormal vectors (2, 3) spanning the plane with ``normal``."""
    n = normal / np.linalg.norm(normal)
    helper = np.eye(3)[np.argmin(np.abs(n))]
    e1 = np.cross(n, helper)
    e1 /= np.linalg.norm(e1)
    return np.stack([e1, np.cross(n, e1)])


def _farthest_pair(points: np.ndarray) -> tuple[int, int]:
    """Indices of the two points (k, 2) farthest apart (on the convex hull)."""
    try:
        hull = scipy.spatial.ConvexHull(points).vertices
    except scipy.spatial.QhullError:
        hull = np.arange(len(points))
    h = points[hull]
    d = np.sum((h[:, None] - h[None]) ** 2, axis=-1)
    i, j = np.unravel_index(np.argmax(d), d.shape)
    return int(hull[i]), int(hull[j])


def _envelope(segments: np.ndarray, stations: np.ndarray, upper: bool = True) -> np.ndarray:
    """``max`` (``upper``) or ``min`` of ``h`` over the segments (S, 2, 2) of the line frame
    crossing each station ``t`` (k,); NaN where none does."""
    t0, t1 = segments[:, 0, 0], segments[:, 1, 0]
    lo, hi = np.minimum(t0, t1), np.maximum(t0, t1)
    first = np.searchsorted(stations, lo, side="left")
    last = np.searchsorted(stations, hi, side="right")
    count = np.maximum(last - first, 0)
    seg = np.repeat(np.arange(len(segments)), count)
    offset = np.arange(count.sum()) - np.repeat(np.cumsum(count) - count, count)
    k = np.repeat(first, count) + offset
    dt = t1[seg] - t0[seg]
    w = np.where(np.abs(dt) > 0, (stations[k] - t0[seg]) / np.where(dt == 0, 1.0, dt), 0.5)
    h = segments[seg, 0, 1] + w * (segments[seg, 1, 1] - segments[seg, 0, 1])
    if upper:
        out = np.full(len(stations), -np.inf)
        np.maximum.at(out, k, h)
    else:
        out = np.full(len(stations), np.inf)
        np.minimum.at(out, k, h)
    return np.where(np.isfinite(out), out, np.nan)


def _resample_polyline(points: np.ndarray, n: int) -> np.ndarray:
    """``n`` points at equal arc length along the polyline ``points`` (k, 2), ends kept."""
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])
    target = np.linspace(0.0, s[-1], n)
    return np.stack([np.interp(target, s, points[:, i]) for i in range(2)], axis=1)


def extract_profile(segments: np.ndarray, plane: CharacteristicPlane, mesh: Mesh,
                    settings: SectionSettings, *, name: str = "<mesh>",
                    beak_direction: np.ndarray | None = None,
                    dorsal_direction: np.ndarray | None = None) -> Profile:
    """The outer profile (SPEC 2.2) of the section ``segments`` (S, 2, 3) of ``mesh`` by
    ``plane``: horizontal line, orientation (by shape, or by ``beak_direction`` and
    ``dorsal_direction`` in the mesh's frame when both are given), the dorsal upper envelope
    on ``settings.envelope_stations`` stations, resampled to ``settings.profile_points``
    points at equal arc
    length from the beak tip to the back. Raises :class:`SectionError` on an empty or
    degenerate section."""
    if (beak_direction is None) != (dorsal_direction is None):
        raise ValueError("give both beak_direction and dorsal_direction, or neither")
    if len(segments) < 3:
        raise SectionError(name, f"the characteristic plane cuts only {len(segments)} "
                                 "triangles: the section is empty")
    basis = _plane_basis(plane.normal)
    flat = (segments.reshape(-1, 3) - plane.origin) @ basis.T
    i, j = _farthest_pair(flat)
    a2, b2 = flat[i], flat[j]
    length = float(np.linalg.norm(b2 - a2))
    diag = float(np.linalg.norm(np.ptp(mesh.vertices, axis=0)))
    if not length > 1e-6 * diag:
        raise SectionError(name, "the section has no extent (horizontal line of length 0)")
    t2 = (b2 - a2) / length
    n2 = np.array([-t2[1], t2[0]])
    a3 = plane.origin + a2 @ basis
    t3, n3 = t2 @ basis, n2 @ basis
    # Orientation: beak end, dorsal side.
    if beak_direction is not None:
        flip_t = float(np.dot(t3, beak_direction)) > 0.0  # t must run from the beak backward
        beak_score = abs(float(np.dot(t3, beak_direction))) / np.linalg.norm(beak_direction)
        orientation = "pose"
    else:
        along = (_face_centroids(mesh) - a3) @ t3
        areas = face_areas(mesh.vertices, mesh.triangles)
        near_a = areas[along < 0.25 * length].sum()
        near_b = areas[along > 0.75 * length].sum()
        flip_t = near_a > near_b  # the beak end has less surface near it
        beak_score = abs(near_a - near_b) / max(near_a + near_b, 1e-300)
        orientation = "shape"
    if flip_t:
        a3, t3, n3 = a3 + length * t3, -t3, -n3
    frame = np.stack([t3, n3])
    local = (segments - a3) @ frame.T  # (S, 2, 2)
    stations = np.linspace(0.0, length, settings.envelope_stations)
    up = _envelope(local, stations, upper=True)
    down = _envelope(local, stations, upper=False)
    area_pos = np.nansum(np.maximum(up, 0.0))
    area_neg = np.nansum(np.maximum(-down, 0.0))
    if dorsal_direction is not None:
        flip_h = float(np.dot(n3, dorsal_direction)) < 0.0
        dorsal_score = abs(float(np.dot(n3, dorsal_direction))) / np.linalg.norm(
            dorsal_direction)
    else:
        flip_h = area_neg > area_pos
        dorsal_score = abs(area_pos - area_neg) / max(area_pos + area_neg, 1e-300)
    if flip_h:
        n3 = -n3
        local = local * np.array([1.0, -1.0])
        up = -down
    ok = np.isfinite(up)
    if ok.sum() < 0.5 * settings.envelope_stations:
        raise SectionError(name, "the section's outer envelope covers less than half of the "
                                 "horizontal line")
    env = np.stack([stations[ok], up[ok]], axis=1)
    env = np.concatenate([[[0.0, 0.0]], env[env[:, 0] > 0.0]])
    env = np.concatenate([env[env[:, 0] < length], [[length, 0.0]]])
    points = _resample_polyline(env, settings.profile_points)
    return Profile(points=points, line_length=length, origin=a3, t_axis=t3, h_axis=n3,
                   section=local, orientation=orientation, beak_score=float(beak_score),
                   dorsal_score=float(dorsal_score))


def _face_centroids(mesh: Mesh) -> np.ndarray:
    return mesh.vertices[mesh.triangles].mean(axis=1)


# --------------------------------------------------------------------------- stage


@dataclasses.dataclass(frozen=True)
class ProfileResult:
    """One specimen's cross-section analysis. ``plane`` and ``profile`` as above (None when
    that step failed); the fitted NURBS (``control`` (n+1, 2) in the line frame,
    ``weights``, ``knots``, ``fit_rms`` in mesh units, ``fit_result``); the features
    (``heights``, ``size_free_heights``, ``curvatures`` in radians, ``semilandmarks``
    (K, 2) after generalized Procrustes superimposition across the batch,
    ``raw_semilandmarks`` (K, 2) before it, in the line frame and the mesh's units,
    ``centroid_size`` of the raw ones). ``reason`` says why a failed specimen has no
    features."""

    name: str
    plane: CharacteristicPlane | None = None
    profile: Profile | None = None
    control: np.ndarray | None = None
    weights: np.ndarray | None = None
    knots: np.ndarray | None = None
    fit_rms: float = float("nan")
    fit_result: RESULTS | None = None
    heights: np.ndarray | None = None
    size_free_heights: np.ndarray | None = None
    curvatures: np.ndarray | None = None
    semilandmarks: np.ndarray | None = None
    raw_semilandmarks: np.ndarray | None = None
    centroid_size: float = float("nan")
    reason: str = ""
    seconds: float = 0.0

    @property
    def ok(self) -> bool:
        return self.heights is not None and not self.reason


@functools.lru_cache(maxsize=8)
def _jitted_jacobi(tolerance: float, max_steps: int):
    import jax

    from ..core.jacobi import jacobi_eigh

    return jax.jit(lambda a: jacobi_eigh(a, tol=tolerance, max_steps=max_steps))


@functools.lru_cache(maxsize=8)
def _curve_points(degree: int):
    import jax

    from ..core.nurbs import nurbs_points

    return jax.jit(lambda c, w, k, u: nurbs_points(c, w, k, u, degree))


def _profile_one(name: str, mesh: Mesh, settings: SectionSettings, *, beak_direction,
                 dorsal_direction) -> ProfileResult:
    t0 = time.perf_counter()
    v = np.asarray(mesh.vertices)
    if mesh.n_triangles == 0 or not np.isfinite(v).all() or not np.ptp(v, axis=0).max() > 0:
        raise SectionError(name, "the mesh has no triangles, no extent or non-finite "
                                 "vertices")
    if not face_areas(v, mesh.triangles).sum() > 0:
        raise SectionError(name, "the mesh's triangles have no area")
    # Worked in the surface's rigid canonical frame, with vertices and faces in an order
    # read off the geometry, so a moved, turned or re-ordered copy gives the same profile
    # bit for bit (the sample draw and the plane search included); mapped back at the end.
    frame, _ = proper_frame(canonical_frame(v, mesh.triangles))
    rot = frame.axes  # y = rot (x - centre), lengths in the mesh's units
    y = to_frame(v, frame) * frame.scale
    order, tri = canonical_order(y, mesh.triangles)
    local = Mesh(y[order], tri)
    turn = (lambda d: None if d is None else rot @ np.asarray(d, np.float64))
    plane = characteristic_plane(local, settings)
    segments = plane_section(local.vertices, local.triangles, plane.origin, plane.normal)
    profile = extract_profile(segments, plane, local, settings, name=name,
                              beak_direction=turn(beak_direction),
                              dorsal_direction=turn(dorsal_direction))
    plane = dataclasses.replace(plane, origin=frame.centre + plane.origin @ rot,
                                normal=plane.normal @ rot, axes=plane.axes @ rot)
    profile = dataclasses.replace(profile, origin=frame.centre + profile.origin @ rot,
                                  t_axis=profile.t_axis @ rot, h_axis=profile.h_axis @ rot)
    return ProfileResult(name=name, plane=plane, profile=profile,
                         seconds=time.perf_counter() - t0)


def profile_specimens(specimens: list[tuple[str, Mesh]], settings: SectionSettings, *,
                      beak_direction=None, dorsal_direction=None,
                      profile_points: int | None = None, n_semilandmarks: int | None = None,
                      symmetry_samples: int | None = None, refine_plane: bool | None = None,
                      dense: int | None = None) -> list[ProfileResult]:
    """The cross-section stage for every ``(name, mesh)``: plane, section and profile on the
    host, then one batched NURBS fit (:func:`fowljax.core.nurbs.fit_nurbs_batch`), one
    batched feature computation and one Procrustes superimposition over the specimens whose
    fit succeeded. A specimen that fails (bad mesh, empty section, failed fit) gets a
    ``reason`` and no features; the others are unaffected.

    ``beak_direction``, ``dorsal_direction`` (3-vectors in the meshes' frame, both or
    neither): a known pose that replaces the shape-based orientation. ``profile_points``:
    points per profile handed to the fit; ``n_semilandmarks``: semilandmarks per profile;
    ``symmetry_samples``, ``refine_plane``: see :func:`characteristic_plane`; ``dense``:
    curve evaluations for the features. Each keyword left None takes the settings' value
    (``beak_direction``, ``dorsal_direction``, ``profile_points``, ``n_semilandmarks``,
    ``symmetry_samples``, ``refine_plane``, ``feature_dense_samples``)."""
    import jax.numpy as jnp

    if beak_direction is None and dorsal_direction is None and settings.beak_direction:
        beak_direction, dorsal_direction = settings.beak_direction, settings.dorsal_direction
    given = dict(profile_points=profile_points, n_semilandmarks=n_semilandmarks,
                 symmetry_samples=symmetry_samples, refine_plane=refine_plane,
                 feature_dense_samples=dense)
    settings = dataclasses.replace(settings, **{k: v for k, v in given.items() if v is not None})
    n_semilandmarks, dense = settings.n_semilandmarks, settings.feature_dense_samples

    from ..core.features import FeatureCounts, procrustes_superimpose, profile_features_batch
    from ..core.nurbs import fit_nurbs_batch

    for key, d in (("beak_direction", beak_direction), ("dorsal_direction", dorsal_direction)):
        if d is not None and (np.shape(d) != (3,) or not np.linalg.norm(d) > 0):
            raise ValueError(f"{key} must be a non-zero 3-vector, got {d!r}")
    results: list[ProfileResult] = []
    for name, mesh in specimens:
        try:
            results.append(_profile_one(
                name, mesh, settings, beak_direction=beak_direction,
                dorsal_direction=dorsal_direction))
        except FowljaxError as e:
            results.append(ProfileResult(name=name, reason=str(e)))
    usable = [i for i, r in enumerate(results) if r.profile is not None]
    if not usable:
        return results
    m = max(len(results[i].profile.points) for i in usable)
    points = np.zeros((len(usable), m, 2))
    mask = np.zeros((len(usable), m), bool)
    for row, i in enumerate(usable):
        p = results[i].profile.points
        points[row, :len(p)] = p
        mask[row, :len(p)] = True
    fit = fit_nurbs_batch(jnp.asarray(points), jnp.asarray(mask), degree=settings.nurbs_degree,
                          n_control=settings.nurbs_control_points)
    lengths = np.array([results[i].profile.line_length for i in usable])
    feats = profile_features_batch(
        fit.control, fit.weights, fit.knots, jnp.asarray(lengths),
        degree=settings.nurbs_degree, counts=FeatureCounts(
            settings.n_heights, settings.curvature_samples, settings.n_curvatures,
            settings.curvature_offset, n_semilandmarks, dense))
    fit_ok = np.asarray(fit.result) == RESULTS.successful
    finite = np.isfinite(np.asarray(feats.curvatures)).all(axis=1) & np.isfinite(
        np.asarray(feats.heights)).all(axis=1)
    good = fit_ok & finite
    gpa = procrustes_superimpose(feats.semilandmarks, jnp.asarray(good),
                                 tol=settings.procrustes_tolerance,
                                 max_steps=settings.procrustes_max_steps)
    for row, i in enumerate(usable):
        r = results[i]
        code = RESULTS(int(fit.result[row]))
        common = dict(control=np.asarray(fit.control[row]), weights=np.asarray(fit.weights[row]),
                      knots=np.asarray(fit.knots[row]),
                      fit_rms=float(fit.residual_rms[row]), fit_result=code)
        if not good[row]:
            why = code.message if not fit_ok[row] else "non-finite features"
            results[i] = dataclasses.replace(r, **common, reason=f"{r.name}: NURBS fit {why}")
            continue
        results[i] = dataclasses.replace(
            r, **common, heights=np.asarray(feats.heights[row]),
            size_free_heights=np.asarray(feats.size_free_heights[row]),
            curvatures=np.asarray(feats.curvatures[row]),
            semilandmarks=np.asarray(gpa.aligned[row]),
            raw_semilandmarks=np.asarray(feats.semilandmarks[row]),
            centroid_size=float(gpa.centroid_size[row]))
    return results


def _feature_rows(results, attr: str, prefix: str, suffix: str = ""):
    ok = [r for r in results if r.ok]
    if not ok:
        return [], ["name"]
    n = np.asarray(getattr(ok[0], attr)).size
    if attr == "semilandmarks":
        cols = [f"{c}{j + 1}" for j in range(n // 2) for c in ("x", "y")]
    else:
        cols = [f"{prefix}{j + 1}{suffix}" for j in range(n)]
    rows = [{"name": r.name, **dict(zip(cols, (f"{x:.10g}" for x in
                                               np.asarray(getattr(r, attr)).reshape(-1))))}
            for r in ok]
    return rows, ["name", *cols]


def _plane_row(r: ProfileResult, u: str) -> dict:
    """One row of ``planes.csv``; lengths are in the data's unit ``u`` (named in the
    columns: :func:`_plane_fields`)."""
    row = {"name": r.name, "ok": int(r.ok), "reason": r.reason}
    if r.plane is not None:
        p = r.plane
        row.update(rule=p.rule, chosen_axis=f"w{p.chosen + 1}", score=f"{p.score:.6g}",
                   **{f"score_w{k + 1}": f"{p.scores[k]:.6g}" for k in range(3)},
                   **{f"variance{k + 1}_{u}2": f"{p.variances[k]:.6g}" for k in range(3)},
                   **{f"normal_{c}": f"{x:.9f}" for c, x in zip("xyz", p.normal)},
                   **{f"origin_{c}_{u}": f"{x:.9g}" for c, x in zip("xyz", p.origin)},
                   refine_evaluations=p.refine_evaluations, jacobi_steps=p.jacobi_steps)
    if r.profile is not None:
        q = r.profile
        row.update({f"line_length_{u}": f"{q.line_length:.9g}", "orientation": q.orientation,
                    "beak_score": f"{q.beak_score:.4f}", "dorsal_score": f"{q.dorsal_score:.4f}",
                    **{f"beak_{c}_{u}": f"{x:.9g}" for c, x in zip("xyz", q.origin)},
                    **{f"t_axis_{c}": f"{x:.9f}" for c, x in zip("xyz", q.t_axis)},
                    **{f"h_axis_{c}": f"{x:.9f}" for c, x in zip("xyz", q.h_axis)}})
    if r.fit_result is not None:
        row.update({f"fit_rms_{u}": f"{r.fit_rms:.6g}", "fit_result": r.fit_result.name})
    return row


def _plane_fields(u: str) -> list[str]:
    return (["name", "ok", "rule", "chosen_axis", "score", "score_w1", "score_w2", "score_w3"]
            + [f"variance{k}_{u}2" for k in (1, 2, 3)]
            + [f"normal_{c}" for c in "xyz"] + [f"origin_{c}_{u}" for c in "xyz"]
            + ["refine_evaluations", "jacobi_steps", f"line_length_{u}", "orientation",
               "beak_score", "dorsal_score"] + [f"beak_{c}_{u}" for c in "xyz"]
            + [f"{k}_{c}" for k in ("t_axis", "h_axis") for c in "xyz"]
            + [f"fit_rms_{u}", "fit_result", "reason"])


def profile_units(results: list[ProfileResult]) -> Units:
    """The data's :class:`~fowljax.units.Units`, read off the median extent of the
    profiles (:func:`~fowljax.units.median_units`; a skull's profile is about as long as
    the skull); millimetres when no profile was found."""
    return median_units([extent_of(r.profile.to_mesh_frame(r.profile.points))
                         for r in results if r.profile is not None])


def write_profile_outputs(results: list[ProfileResult], out_dir: str | Path, *,
                          pictures: bool = True, degree: int | None = None,
                          units: Units | None = None) -> list[Path]:
    """Write the stage's tables into ``out_dir``: ``heights.csv``, ``curvatures.csv``,
    ``size_free_heights.csv``, ``semilandmarks.csv`` (rows = specimens with features, first
    column ``name``), the semilandmarks as TPS files (``semilandmarks_mm.tps`` raw, in the
    data's units, and ``semilandmarks_aligned.tps``) with ``centroid_sizes.csv``, and per
    specimen as a 3D Slicer point list on the mid-sagittal profile, in millimetres
    (``landmarks/NAME.mrk.json``, :func:`~fowljax.io.landmarks.write_markups`),
    ``planes.csv`` (every specimen: plane rule, scores, orientation, fit,
    failure reason), and per specimen ``NAME.profile.csv`` (profile points ``t, h`` and
    ``x, y, z`` in the mesh frame), ``NAME.control.csv`` (NURBS control points and weights),
    ``NAME.knots.csv`` and, with ``pictures``, ``NAME.profile.png``. Lengths are in the
    meshes' units, named in the column (``h1_mm``, ``line_length_m``): ``units``, by default
    :func:`profile_units`; the size-free heights, curvatures and Procrustes semilandmarks
    have none. ``degree``: the NURBS degree, needed to draw the fitted curve. Returns the
    paths written."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    units = units or profile_units(results)
    u = units.symbol
    paths = []
    for attr, prefix, suffix, fname in (("heights", "h", f"_{u}", "heights.csv"),
                                        ("curvatures", "c", "", "curvatures.csv"),
                                        ("size_free_heights", "h", "", "size_free_heights.csv"),
                                        ("semilandmarks", "", "", "semilandmarks.csv")):
        rows, cols = _feature_rows(results, attr, prefix, suffix)
        write_csv(out / fname, rows, cols)
        paths.append(out / fname)
    ok = [r for r in results if r.ok]
    if ok:  # landmarks for geomorph / MorphoJ: raw (in the data's units) and superimposed
        names = [r.name for r in ok]
        paths.append(write_tps(out / f"semilandmarks_{u}.tps", names,
                               [r.raw_semilandmarks for r in ok]))
        paths.append(write_tps(out / "semilandmarks_aligned.tps", names,
                               [r.semilandmarks for r in ok]))
        write_csv(out / "centroid_sizes.csv",
                  [{"name": r.name, f"centroid_size_{u}": f"{r.centroid_size:.10g}"} for r in ok],
                  ["name", f"centroid_size_{u}"])
        paths.append(out / "centroid_sizes.csv")
        (out / "landmarks").mkdir(exist_ok=True)
        for r in ok:
            paths.append(write_markups(
                out / "landmarks" / f"{r.name}.mrk.json", r.name,
                r.profile.to_mesh_frame(r.raw_semilandmarks), units_per_mm=units.units_per_mm,
                description="semilandmark on the mid-sagittal profile"))
    write_csv(out / "planes.csv", [_plane_row(r, u) for r in results], _plane_fields(u))
    paths.append(out / "planes.csv")
    for r in results:
        if r.profile is not None:
            p = r.profile.points
            xyz = r.profile.to_mesh_frame(p)
            names = [f"{c}_{u}" for c in ("t", "h", "x", "y", "z")]
            rows = [dict(zip(names, (f"{x:.9g}" for x in (*th, *pt)))) for th, pt in zip(p, xyz)]
            write_csv(out / f"{r.name}.profile.csv", rows, names)
            paths.append(out / f"{r.name}.profile.csv")
        if r.control is not None:
            rows = [{"index": j, f"t_{u}": f"{c[0]:.12g}", f"h_{u}": f"{c[1]:.12g}",
                     "weight": f"{w:.12g}"} for j, (c, w) in enumerate(zip(r.control, r.weights))]
            write_csv(out / f"{r.name}.control.csv", rows, ["index", f"t_{u}", f"h_{u}", "weight"])
            write_csv(out / f"{r.name}.knots.csv", [{"knot": f"{k:.15g}"} for k in r.knots],
                      ["knot"])
            paths += [out / f"{r.name}.control.csv", out / f"{r.name}.knots.csv"]
        if pictures and r.profile is not None:
            paths.append(profile_picture(r, out / f"{r.name}.profile.png", degree=degree))
    return paths


def profile_picture(r: ProfileResult, path: str | Path, *, degree: int | None = None,
                    mesh: Mesh | None = None) -> Path:
    """A PNG of one specimen's steps in its line frame: every section segment (grey), the
    outer profile (blue), the horizontal line (black), the fitted NURBS (red) and its
    control polygon (faint), with the plane rule and scores in the title."""
    import io

    from matplotlib.collections import LineCollection
    from matplotlib.figure import Figure

    q = r.profile
    fig = Figure(figsize=(9, 4.2))
    ax = fig.subplots()
    ax.add_collection(LineCollection(q.section, colors="0.6", linewidths=0.8,
                                     label="section"))
    ax.plot(q.points[:, 0], q.points[:, 1], ".", ms=1.5, color="tab:blue",
            label="outer profile")
    ax.plot([0, q.line_length], [0, 0], "k-", lw=1, label="horizontal line")
    if r.control is not None and degree is not None:
        c = np.asarray(_curve_points(degree)(r.control, r.weights, r.knots,
                                             np.linspace(0.0, 1.0, 1000)))
        ax.plot(c[:, 0], c[:, 1], "-", color="tab:red", lw=1.2, label="fitted NURBS")
    if r.control is not None:
        ax.plot(r.control[:, 0], r.control[:, 1], "-", color="tab:red", lw=0.4, alpha=0.4)
    ax.annotate("beak", (0, 0), xytext=(-4, -12), textcoords="offset points", fontsize=8)
    ax.set_aspect("equal")
    ax.autoscale_view()
    ax.set_xlabel("along the horizontal line (beak to back)")
    ax.set_ylabel("height (dorsal)")
    p = r.plane
    scores = ", ".join(f"w{k + 1} {s * 1e3:.1f}" for k, s in enumerate(p.scores))
    ax.set_title(f"{r.name}: plane '{p.rule}' (normal ~ w{p.chosen + 1}; asymmetry x1e-3: "
                 f"{scores}; chosen {p.score * 1e3:.1f}); orientation by {q.orientation}",
                 fontsize=8)
    ax.legend(fontsize=7, loc="lower right")
    if r.reason:
        ax.text(0.01, 0.98, r.reason, transform=ax.transAxes, va="top", fontsize=7,
                color="tab:red")
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90, bbox_inches="tight")
    write_bytes_atomic(path, buf.getvalue())
    return Path(path)
