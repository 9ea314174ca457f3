"""The canonical frame a model is fitted in: its surface's centroid, principal axes and size,
so that the SAI does not depend on where the object stands (beyond the thesis; SPEC 3.3).

The thesis deforms a sphere centred on the model in the model's own coordinates, so the
dome's nodes meet a rotated copy of the object at other places and the SAI changes with the
pose. Here every model is first mapped to

    y = A (x - c) / s,

with c the area centroid of the surface, the rows of A its principal axes (eigenvectors of
the area-weighted second moment, largest first) and s the diagonal of its bounding box in
those axes; each axis is signed so that the surface's third moment along it is positive
(A may be a reflection, so a mirror image of a model gets the same fitting input too;
:func:`proper_frame` and :func:`mirror_nodes` turn such a fit into one in a rotation
frame). The moments are exact integrals over the triangles, so re-meshing the same surface
moves them only by its change of shape.

The canonical coordinates are then rounded to a grid of 2^-24 (about 6e-8 of the diagonal,
far below any scanner's noise), and vertices and faces put in an order read off those
coordinates (:func:`canonical_order`). A copy of a mesh that is translated, rotated, scaled,
or stored with its vertices and faces in another order then gives the same fitting input bit
for bit: the fit (a long, sensitive iteration) sees the round-off of the pose only where a
coordinate lies within round-off of a grid point.

Host side, numpy, float64; nothing here is traced.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import numpy as np

from .dome import simplex_mesh

__all__ = ["Frame", "canonical_frame", "proper_frame", "to_frame", "from_frame", "quantise",
           "canonical_order", "mirror_nodes", "GRID_BITS"]

GRID_BITS = 24


class Frame(NamedTuple):
    """A similarity frame y = axes (x - centre) / scale. ``centre`` (3,), ``axes`` (3, 3)
    orthonormal rows (det +1 or -1), ``scale`` the bounding-box diagonal in the frame.
    Diagnostics: ``spread`` (3,) the RMS extents along the axes (model units), largest
    first, and ``skewness`` (3,) the third moments along the signed axes over spread^3 (all
    >= 0; near 0, the sign of that axis is decided by noise)."""

    centre: np.ndarray
    axes: np.ndarray
    scale: float
    spread: np.ndarray
    skewness: np.ndarray

    @property
    def handedness(self) -> int:
        """+1 for a rotation, -1 for a reflection."""
        return 1 if np.linalg.det(self.axes) > 0 else -1


def _triangle_moments(v: np.ndarray, f: np.ndarray):
    """Areas (F,), and per triangle the corner values, for the exact surface integrals."""
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    return area, a, b, c


def canonical_frame(vertices: np.ndarray, triangles: np.ndarray) -> Frame:
    """The canonical :class:`Frame` of a triangle mesh (module docstring). Exact integrals
    over each triangle T of area |T| with corners a, b, c:

        int_T x dA = |T| (a + b + c) / 3,
        int_T x x^T dA = |T| / 12 (S S^T + a a^T + b b^T + c c^T),  S = a + b + c,
        int_T u^3 dA = |T| / 10 h_3(u_a, u_b, u_c)   (u linear; h_3 the complete
                                                      homogeneous polynomial of degree 3).

    Raises ``ValueError`` for a surface of zero area."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(triangles, dtype=np.int64)
    origin = v.mean(axis=0)  # only to keep the sums small; the result does not depend on it
    area, a, b, c = _triangle_moments(v - origin, f)
    total = area.sum()
    if not total > 0:
        raise ValueError("the surface has zero area: no frame")
    w = area / total
    centre_local = (w[:, None] * (a + b + c)).sum(axis=0) / 3.0
    a, b, c = a - centre_local, b - centre_local, c - centre_local
    s = a + b + c
    second = sum((x * w[:, None]).T @ x for x in (s, a, b, c)) / 12.0
    second = 0.5 * (second + second.T)
    values, vectors = np.linalg.eigh(second)
    order = np.argsort(values)[::-1]
    values, axes = np.maximum(values[order], 0.0), vectors[:, order].T
    ua, ub, uc = a @ axes.T, b @ axes.T, c @ axes.T
    h3 = (ua * ua + ub * ub + uc * uc) * (ua + ub + uc) + ua * ub * uc  # (no pow: slow)
    third = (w[:, None] * h3).sum(axis=0) / 10.0
    sign = np.where(third < 0, -1.0, 1.0)
    axes = axes * sign[:, None]
    spread = np.sqrt(values)
    skew = np.abs(third) / np.maximum(spread, 1e-300) ** 3
    centre = origin + centre_local
    local = (v - centre) @ axes.T
    scale = float(np.linalg.norm(np.ptp(local, axis=0)))
    return Frame(centre, axes, scale, spread, skew)


def quantise(y: np.ndarray, bits: int = GRID_BITS) -> np.ndarray:
    """``y`` rounded to the grid 2^-bits (exact in float64 and, for |y| <= 1, float32)."""
    q = float(2**bits)
    return np.round(np.asarray(y, dtype=np.float64) * q) / q


def to_frame(points: np.ndarray, frame: Frame) -> np.ndarray:
    """Model coordinates (m, 3) -> frame coordinates, quantised (:func:`quantise`)."""
    return quantise((np.asarray(points, np.float64) - frame.centre) @ frame.axes.T / frame.scale)


def from_frame(points: np.ndarray, frame: Frame) -> np.ndarray:
    """Frame coordinates (m, 3) -> model coordinates: x = scale axes^T y + centre."""
    return frame.scale * np.asarray(points, np.float64) @ frame.axes + frame.centre


def proper_frame(frame: Frame) -> tuple[Frame, int | None]:
    """``frame`` made a rotation: if it is a reflection, the axis whose sign is the least
    certain (smallest skewness; the left-right axis of a bilaterally symmetric skull) is
    reversed. Returns the frame and that axis (None if none was). A fit made in ``frame`` is,
    in the proper frame, its nodes reflected along that axis and renumbered by
    :func:`mirror_nodes` (the simplex angles move with their nodes)."""
    if frame.handedness > 0:
        return frame, None
    axis = int(np.argmin(frame.skewness))
    sign = np.ones(3)
    sign[axis] = -1.0
    return frame._replace(axes=frame.axes * sign[:, None]), axis


def canonical_order(points: np.ndarray, triangles: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray]:
    """An order of the vertices and faces read off the geometry alone, so a mesh stored in
    another order comes out the same: vertices sorted by their (quantised) coordinates,
    each face rotated to start at its smallest index (orientation kept), faces sorted.
    Returns ``(order, faces)``: ``points[order]`` and the renumbered, sorted faces."""
    p = np.asarray(points)
    order = np.lexsort((p[:, 2], p[:, 1], p[:, 0]))
    rank = np.empty(len(p), np.int64)
    rank[order] = np.arange(len(p))
    f = rank[np.asarray(triangles, np.int64)]
    first = np.argmin(f, axis=1)
    f = np.take_along_axis(f, (first[:, None] + np.arange(3)) % 3, axis=1)
    f = f[np.lexsort((f[:, 2], f[:, 1], f[:, 0]))]
    return order, f


@functools.lru_cache(maxsize=24)
def _mirror_nodes(level: int, axis: int) -> np.ndarray:
    sphere = simplex_mesh(level).sphere
    mirrored = sphere.copy()
    mirrored[:, axis] *= -1.0
    # The dome maps onto itself: match the points by sorting their coordinates on a grid
    # far coarser than round-off and far finer than the node spacing.
    keys = [np.round(x * 2.0**20).astype(np.int64) for x in (sphere, mirrored)]
    order, mirror_order = (np.lexsort(k.T[::-1]) for k in keys)
    match = np.empty(len(sphere), np.int64)
    match[mirror_order] = order
    if np.abs(sphere[match] - mirrored).max() > 1e-9:  # a coordinate on a grid boundary
        raise AssertionError(f"the level-{level} dome's reflection along axis {axis} did not "
                             f"match its nodes")
    return match


def mirror_nodes(level: int, axis: int = 0) -> np.ndarray:
    """The node permutation of the dome's reflection along coordinate ``axis`` (the dome
    is symmetric under each): node i goes to node ``mirror_nodes(level, axis)[i]``. A fit
    in a frame with that axis reversed has, node for node, the simplex angles
    ``phi[mirror_nodes(level, axis)]`` (simplex angles do not change under a reflection)."""
    if axis not in (0, 1, 2):
        raise ValueError(f"axis must be 0, 1 or 2, got {axis}")
    return _mirror_nodes(level, axis).copy()
