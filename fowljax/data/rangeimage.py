"""Range images: one view of a scanner as a pixel grid of 3D points (thesis 2.1; SPEC 1).

Host side, numpy only (layer L1). A :class:`RangeImage` holds, for an H x W grid, the point
each pixel measured in the *sensor* frame (``points`` (H, W, 3), zero where ``mask`` is
False), the sensor-to-world ``pose`` (4, 4) with ``p_world = R p + t``, an optional
``intensity`` (H, W) and a ``name``. Everything derived from the grid is here:

- :func:`grid_normals`: per-pixel normals from the grid neighbours,
  ``n = (P[r, c+1] - P[r, c-1]) x (P[r+1, c] - P[r-1, c])``, normalised, defined only where
  the pixel and its four neighbours are valid, oriented toward the sensor.
- :func:`range_triangles`: the grid's triangles between valid neighbours (two per grid
  square, split along the shorter diagonal), with an edge-length cut so that depth
  discontinuities are not bridged; oriented to face the sensor.
- :func:`sight_directions`: unit vectors from each point toward the sensor (the line of
  sight, for normals' orientation, grazing-angle weights and signed distances).

Sensor models. ``viewpoint`` (3,) is the centre of projection in the sensor frame for a
perspective sensor (the virtual scanner); ``None`` means an orthographic sensor looking along
-z from the +z side, the model of the Stanford Cyberware scans (``data/README.md``: x is an
orthographic sweep and only y is perspective, from z ~ +1.1 m, so -z is the viewing direction
to within a few degrees).

Pinhole grids. :func:`fit_pinhole` tells whether a grid is a pinhole camera's (each valid
pixel's point on the ray ``((j - cx) / f, (cy - i) / f, -1)``, the virtual scanner's model,
``fowljax.scan.rig.render.Camera``) and fits ``f, cx, cy`` from the points themselves, so the
alignment can use projective association on any such file, old ones included.

Vertex order. Everything that lists *valid* points (:meth:`RangeImage.sensor_points`,
:meth:`RangeImage.world_points`, the indices of :func:`range_triangles`) uses row-major pixel
order of the valid pixels, the order in which the Stanford range-grid PLY stores them.
"""

from __future__ import annotations

import dataclasses
import os

import numpy as np

from ..errors import FowljaxError

__all__ = ["RangeImage", "RangeImageError", "grid_normals", "range_triangles",
           "sight_directions", "pixel_indices", "rigid_inverse", "check_pose", "Pinhole",
           "fit_pinhole"]


class RangeImageError(FowljaxError, ValueError):
    """A range image's data is unusable (non-finite points, a pose that is not rigid).
    ``source`` names the file or view (``"<array>"`` when built from arrays)."""

    def __init__(self, source: str | os.PathLike | None, problem: str):
        self.source = "<array>" if source is None else os.fspath(source)
        self.problem = problem
        super().__init__(f"{self.source}: {problem}")


def check_pose(pose, *, source=None, what: str = "pose", tol: float = 1e-6) -> np.ndarray:
    """``pose`` as a float64 (4, 4) rigid transform; raises :class:`RangeImageError` when it
    is not finite, its last row is not (0, 0, 0, 1), or its rotation block is not a proper
    rotation (|R^T R - I| <= tol, det R > 0)."""
    p = np.asarray(pose, dtype=np.float64)
    if p.shape != (4, 4):
        raise ValueError(f"{what} must be (4, 4), got {p.shape}")
    if not np.isfinite(p).all():
        raise RangeImageError(source, f"{what} has NaN or infinite entries")
    if np.abs(p[3] - [0.0, 0.0, 0.0, 1.0]).max() > tol:
        raise RangeImageError(source, f"{what} last row must be (0, 0, 0, 1), got {p[3]}")
    r = p[:3, :3]
    err = np.abs(r.T @ r - np.eye(3)).max()
    if err > tol or np.linalg.det(r) <= 0:
        raise RangeImageError(source, f"{what} rotation is not a proper rotation "
                                      f"(|R^T R - I| = {err:.2e}, det = {np.linalg.det(r):.3f})")
    return p


def rigid_inverse(pose: np.ndarray) -> np.ndarray:
    """Inverse of rigid transforms (..., 4, 4): ``[R^T, -R^T t]``."""
    pose = np.asarray(pose, dtype=np.float64)
    out = np.zeros_like(pose)
    rt = np.swapaxes(pose[..., :3, :3], -1, -2)
    out[..., :3, :3] = rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", rt, pose[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out


def _frozen(a: np.ndarray) -> np.ndarray:
    a.setflags(write=False)
    return a


@dataclasses.dataclass(frozen=True, eq=False)
class RangeImage:
    """One scanner view: ``points`` (H, W, 3) float64 in the sensor frame, ``mask`` (H, W)
    bool (valid pixels), ``pose`` (4, 4) sensor-to-world, ``intensity`` (H, W) or None,
    ``name``, ``viewpoint`` (3,) centre of projection in the sensor frame or None
    (orthographic along -z, the Cyberware model), ``info``: extra ``(key, value)`` header
    facts kept for a faithful round trip (PLY ``obj_info`` lines).

    Arrays are copied and made read-only. Points of invalid pixels are set to zero (so NaN
    there is fine); a NaN or infinite *valid* point, or a pose that is not rigid, raises
    :class:`RangeImageError` naming ``name``. Shapes that do not fit raise ``ValueError``.
    """

    points: np.ndarray
    mask: np.ndarray
    pose: np.ndarray = dataclasses.field(default_factory=lambda: np.eye(4))
    intensity: np.ndarray | None = None
    name: str = ""
    viewpoint: np.ndarray | None = None
    info: tuple = ()

    def __post_init__(self):
        pts = np.array(self.points, dtype=np.float64, copy=True)
        if pts.ndim != 3 or pts.shape[2] != 3:
            raise ValueError(f"points must be (H, W, 3), got {pts.shape}")
        mask = np.array(self.mask, dtype=bool, copy=True)
        if mask.shape != pts.shape[:2]:
            raise ValueError(f"mask must be {pts.shape[:2]}, got {mask.shape}")
        source = self.name or None
        bad = mask & ~np.isfinite(pts).all(axis=2)
        if bad.any():
            r, c = np.argwhere(bad)[0]
            raise RangeImageError(source, f"{int(bad.sum())} valid pixels have NaN or "
                                          f"infinite points (first at row {r}, column {c})")
        pts[~mask] = 0.0
        pose = check_pose(self.pose, source=source)
        object.__setattr__(self, "points", _frozen(pts))
        object.__setattr__(self, "mask", _frozen(mask))
        object.__setattr__(self, "pose", _frozen(pose.copy()))
        if self.intensity is not None:
            inten = np.array(self.intensity, dtype=np.float64, copy=True)
            if inten.shape != mask.shape:
                raise ValueError(f"intensity must be {mask.shape}, got {inten.shape}")
            if not np.isfinite(inten[mask]).all():
                raise RangeImageError(source, "intensity has NaN or infinite valid entries")
            inten[~mask] = 0.0
            object.__setattr__(self, "intensity", _frozen(inten))
        if self.viewpoint is not None:
            vp = np.array(self.viewpoint, dtype=np.float64, copy=True)
            if vp.shape != (3,):
                raise ValueError(f"viewpoint must be (3,), got {vp.shape}")
            if not np.isfinite(vp).all():
                raise RangeImageError(source, "viewpoint is not finite")
            object.__setattr__(self, "viewpoint", _frozen(vp))
        object.__setattr__(self, "info", tuple((str(k), str(v)) for k, v in self.info))

    @property
    def shape(self) -> tuple[int, int]:
        """(H, W), rows and columns of the grid."""
        return self.mask.shape

    @property
    def n_points(self) -> int:
        """Number of valid pixels."""
        return int(self.mask.sum())

    def sensor_points(self) -> np.ndarray:
        """Valid points (n, 3) in the sensor frame, row-major pixel order."""
        return self.points[self.mask]

    def world_points(self) -> np.ndarray:
        """Valid points (n, 3) in the world frame, ``R p + t`` with ``pose = [R t; 0 1]``."""
        return self.sensor_points() @ self.pose[:3, :3].T + self.pose[:3, 3]

    def with_pose(self, pose: np.ndarray) -> "RangeImage":
        """The same view with another sensor-to-world pose."""
        return dataclasses.replace(self, pose=pose)

    def subsampled(self, step: int) -> "RangeImage":
        """Every ``step``-th row and column (a coarser grid of the same view)."""
        if step < 1:
            raise ValueError(f"step must be >= 1, got {step}")
        s = np.s_[::step, ::step]
        return dataclasses.replace(
            self, points=self.points[s], mask=self.mask[s],
            intensity=None if self.intensity is None else self.intensity[s])


def pixel_indices(image: RangeImage) -> np.ndarray:
    """(H, W) int64: index of each valid pixel in the valid-point order, -1 elsewhere."""
    idx = np.full(image.shape, -1, dtype=np.int64)
    idx[image.mask] = np.arange(image.n_points)
    return idx


def sight_directions(image: RangeImage) -> np.ndarray:
    """(H, W, 3) unit vectors in the sensor frame from each pixel's point toward the sensor:
    ``normalise(viewpoint - p)`` for a perspective sensor, (0, 0, 1) for the orthographic
    one (``viewpoint`` None). Zero at invalid pixels."""
    if image.viewpoint is None:
        d = np.broadcast_to(np.array([0.0, 0.0, 1.0]), image.points.shape).copy()
    else:
        d = image.viewpoint - image.points
        n = np.linalg.norm(d, axis=2, keepdims=True)
        d = np.divide(d, n, out=np.zeros_like(d), where=n > 0)
    d[~image.mask] = 0.0
    return d


def grid_normals(image: RangeImage) -> tuple[np.ndarray, np.ndarray]:
    """Per-pixel unit normals (H, W, 3) in the sensor frame and their validity (H, W).

    ``n = (P[r, c+1] - P[r, c-1]) x (P[r+1, c] - P[r-1, c])`` (central differences along
    the grid), normalised and flipped so that ``n . s > 0`` with ``s`` the
    :func:`sight_directions`. Valid where the pixel and its four grid neighbours are valid
    and the cross product is non-zero; zero vectors elsewhere (borders included).
    """
    p, m = image.points, image.mask
    h, w = m.shape
    normals = np.zeros_like(p)
    ok = np.zeros((h, w), dtype=bool)
    if h < 3 or w < 3:
        return normals, ok
    du = p[1:-1, 2:] - p[1:-1, :-2]
    dv = p[2:, 1:-1] - p[:-2, 1:-1]
    n = np.cross(du, dv)
    length = np.linalg.norm(n, axis=2)
    inner = (m[1:-1, 1:-1] & m[1:-1, 2:] & m[1:-1, :-2] & m[2:, 1:-1] & m[:-2, 1:-1]
             & (length > 0))
    n = np.divide(n, length[..., None], out=np.zeros_like(n), where=inner[..., None])
    s = sight_directions(image)[1:-1, 1:-1]
    n *= np.where(np.sum(n * s, axis=2) < 0, -1.0, 1.0)[..., None]
    normals[1:-1, 1:-1] = n
    ok[1:-1, 1:-1] = inner
    return normals, ok


def range_triangles(image: RangeImage, *, max_edge: float | None = None,
                    edge_factor: float = 4.0) -> np.ndarray:
    """Triangles (F, 3) int64 of the grid between valid neighbours, indexing the valid
    points (:meth:`RangeImage.sensor_points` order).

    Each grid square (r, c), (r, c+1), (r+1, c), (r+1, c+1) is split along its shorter
    diagonal when all four corners are valid (else the one triangle its three valid corners
    make, if any); a triangle is kept only if its three edges are at most ``max_edge``
    (default ``edge_factor`` x the median length of the valid horizontal and vertical grid
    edges), so depth discontinuities are not bridged. Each triangle faces the sensor: its
    normal (b - a) x (c - a) has a positive dot product with the line of sight at its first
    corner.
    """
    p, m = image.points, image.mask
    h, w = m.shape
    if h < 2 or w < 2 or not m.any():
        return np.zeros((0, 3), dtype=np.int64)
    idx = pixel_indices(image)
    if max_edge is None:
        eh = np.linalg.norm(p[:, 1:] - p[:, :-1], axis=2)[m[:, 1:] & m[:, :-1]]
        ev = np.linalg.norm(p[1:] - p[:-1], axis=2)[m[1:] & m[:-1]]
        edges = np.concatenate([eh, ev])
        if edges.size == 0:
            return np.zeros((0, 3), dtype=np.int64)
        max_edge = edge_factor * float(np.median(edges))
    a, b = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel()  # (r, c), (r, c+1)
    c, d = idx[1:, :-1].ravel(), idx[1:, 1:].ravel()  # (r+1, c), (r+1, c+1)
    pts = image.sensor_points()
    full = (a >= 0) & (b >= 0) & (c >= 0) & (d >= 0)

    def length(i, j):
        return np.where((i >= 0) & (j >= 0),
                        np.linalg.norm(pts[np.maximum(i, 0)] - pts[np.maximum(j, 0)], axis=1),
                        np.inf)

    ad_shorter = length(a, d) <= length(b, c)
    # Candidate triangles: split a-d gives (a, b, d), (a, d, c); split b-c gives (a, b, c),
    # (b, d, c). Three-corner squares give the triangle of their valid corners.
    tris = [
        (np.stack([a, b, d], 1), (full & ad_shorter) | (~full & (a >= 0) & (b >= 0) & (d >= 0)
                                                        & (c < 0))),
        (np.stack([a, d, c], 1), (full & ad_shorter) | (~full & (a >= 0) & (d >= 0) & (c >= 0)
                                                        & (b < 0))),
        (np.stack([a, b, c], 1), (full & ~ad_shorter) | (~full & (a >= 0) & (b >= 0)
                                                         & (c >= 0) & (d < 0))),
        (np.stack([b, d, c], 1), (full & ~ad_shorter) | (~full & (b >= 0) & (d >= 0)
                                                         & (c >= 0) & (a < 0))),
    ]
    f = np.concatenate([t[keep] for t, keep in tris])
    if f.size == 0:
        return np.zeros((0, 3), dtype=np.int64)
    v0, v1, v2 = pts[f[:, 0]], pts[f[:, 1]], pts[f[:, 2]]
    longest = np.maximum.reduce([np.linalg.norm(v1 - v0, axis=1), np.linalg.norm(v2 - v1, axis=1),
                                 np.linalg.norm(v0 - v2, axis=1)])
    f = f[longest <= max_edge]
    v0, v1, v2 = pts[f[:, 0]], pts[f[:, 1]], pts[f[:, 2]]
    normal = np.cross(v1 - v0, v2 - v0)
    sight = sight_directions(image)[image.mask][f[:, 0]]
    flip = np.sum(normal * sight, axis=1) < 0
    f[flip] = f[flip][:, [0, 2, 1]]
    return f.astype(np.int64)


@dataclasses.dataclass(frozen=True)
class Pinhole:
    """Pinhole intrinsics of a range grid, in pixels of that grid: ``focal_px``, principal
    point ``cx`` (columns), ``cy`` (rows); ``residual_px`` the largest reprojection error of
    the valid pixels under the fit."""

    focal_px: float
    cx: float
    cy: float
    residual_px: float

    def subsampled(self, step: int) -> "Pinhole":
        """Intrinsics of every ``step``-th row and column (:meth:`RangeImage.subsampled`):
        pixel (i, j) there is (step i, step j) here, so f, cx, cy divide by ``step``."""
        return Pinhole(self.focal_px / step, self.cx / step, self.cy / step,
                       self.residual_px / step)

    @property
    def intrinsics(self) -> np.ndarray:
        """``(f, cx, cy)`` float64."""
        return np.array([self.focal_px, self.cx, self.cy])


def fit_pinhole(image: RangeImage, *, tol_px: float = 0.05, min_points: int = 16
                ) -> Pinhole | None:
    """Pinhole intrinsics of the grid, or None when it is not a pinhole grid.

    Each valid pixel (row i, column j) with point p (sensor frame) gives, for a pinhole
    camera looking along -z, ``j = cx + f u`` and ``i = cy - f v`` with ``u = p_x / (-p_z)``,
    ``v = p_y / (-p_z)``: a linear least-squares fit of ``(f, cx, cy)`` over all valid pixels
    (noise along the ray leaves u and v exact). The grid is accepted when every valid point
    lies in front (``p_z < 0``), f > 0, the points span at least two rows and two columns,
    and the largest reprojection error is at most ``tol_px`` pixels (float32 files are
    ~1e-4 px off; the Stanford Cyberware grids, orthographic in x, are pixels off).
    """
    if image.n_points < min_points:
        return None
    rows, cols = np.nonzero(image.mask)
    p = image.points[rows, cols]
    depth = -p[:, 2]
    if not (depth > 0).all() or np.ptp(rows) < 1 or np.ptp(cols) < 1:
        return None
    u, v = p[:, 0] / depth, p[:, 1] / depth
    n = len(u)
    a = np.zeros((2 * n, 3))
    a[:n, 0], a[:n, 1] = u, 1.0
    a[n:, 0], a[n:, 2] = -v, 1.0
    b = np.concatenate([cols, rows]).astype(np.float64)
    x, *_ = np.linalg.lstsq(a, b, rcond=None)
    if not np.isfinite(x).all() or x[0] <= 0:
        return None
    err = float(np.abs(a @ x - b).max())
    if err > tol_px:
        return None
    return Pinhole(float(x[0]), float(x[1]), float(x[2]), err)
