"""Polygon faces into triangles, as mesh files from other tools hold them (quads from
Blender or MeshLab, n-gons, PLY triangle strips).

A polygon of k corners becomes k - 2 triangles that keep its winding: a fan from its first
corner when it is convex in its own plane (the Newell normal's), else ear clipping. Host
side, numpy; :func:`fowljax.io.load_mesh` calls it and warns with the counts.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

__all__ = ["triangulate_polygons", "strip_triangles"]


def triangulate_polygons(vertices: np.ndarray, polygons: Sequence[Sequence[int]]
                         ) -> np.ndarray:
    """Triangles (T, 3) of ``polygons`` (lists of vertex indices, 3 or more each, or an
    (F, k) array) over ``vertices`` (V, 3), in the polygons' order, each k-gon as k - 2
    triangles."""
    v = np.asarray(vertices, dtype=np.float64)
    if isinstance(polygons, np.ndarray):
        return _triangulated_group(v, polygons.astype(np.int64)).reshape(-1, 3)
    by_size: dict[int, list[int]] = {}
    for i, poly in enumerate(polygons):
        by_size.setdefault(len(poly), []).append(i)
    pieces: list[np.ndarray] = [np.zeros((0, 3), np.int64)] * len(polygons)
    for k, rows in by_size.items():
        idx = np.array([polygons[i] for i in rows], dtype=np.int64).reshape(len(rows), k)
        for row, t in zip(rows, _triangulated_group(v, idx)):
            pieces[row] = t
    return np.concatenate(pieces) if pieces else np.zeros((0, 3), np.int64)


def _triangulated_group(v: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """Triangles (F, k - 2, 3) of polygons (F, k) of one size: fans, and ear clipping for
    the polygons that are not convex."""
    k = idx.shape[1]
    if k < 3:
        raise ValueError(f"a polygon needs 3 or more corners, got {k}")
    tris = np.stack([np.repeat(idx[:, :1], k - 2, axis=1), idx[:, 1:-1], idx[:, 2:]], axis=2)
    if k > 3:
        for j in np.flatnonzero(~_convex(v[idx])):
            tris[j] = idx[j][_ear_clip(_plane_coordinates(v[idx[j]]))]
    return tris


def strip_triangles(strip: Sequence[int]) -> np.ndarray:
    """Triangles (T, 3) of a triangle strip (PLY ``tristrips``): index -1 restarts a strip;
    every other triangle is flipped so all keep the first one's winding; triangles with a
    repeated index (a strip's joins) are left out."""
    s = np.asarray(strip, dtype=np.int64)
    tris = []
    for run in np.split(s, np.flatnonzero(s < 0)):
        run = run[run >= 0]
        if len(run) < 3:
            continue
        t = np.stack([run[:-2], run[1:-1], run[2:]], axis=1)
        t[1::2] = t[1::2][:, [1, 0, 2]]
        tris.append(t)
    t = np.concatenate(tris) if tris else np.zeros((0, 3), np.int64)
    keep = (t[:, 0] != t[:, 1]) & (t[:, 1] != t[:, 2]) & (t[:, 2] != t[:, 0])
    return t[keep]


def _normals(corners: np.ndarray) -> np.ndarray:
    """Newell normals (n, 3) of polygons (n, k, 3), not normalised: the sum over the edges
    of (y_i - y_j)(z_i + z_j), (z_i - z_j)(x_i + x_j), (x_i - x_j)(y_i + y_j)."""
    c, d = corners, np.roll(corners, -1, axis=1)
    return np.stack([np.sum((c[..., a] - d[..., a]) * (c[..., b] + d[..., b]), axis=1)
                     for a, b in ((1, 2), (2, 0), (0, 1))], axis=1)


def _convex(corners: np.ndarray) -> np.ndarray:
    """Which polygons (n, k, 3) are convex (no reflex corner) about their Newell normal."""
    n = _normals(corners)
    edge = np.roll(corners, -1, axis=1) - corners
    turn = np.einsum("nkc,nc->nk", np.cross(edge, np.roll(edge, -1, axis=1)), n)
    return (turn >= 0).all(axis=1)


def _plane_coordinates(corners: np.ndarray) -> np.ndarray:
    """2-D coordinates (k, 2) of one polygon in its plane, counter-clockwise about its
    Newell normal."""
    n = _normals(corners[None])[0]
    n = n / max(np.linalg.norm(n), 1e-300)
    a = np.eye(3)[int(np.argmin(np.abs(n)))]
    u = np.cross(n, a)
    u /= max(np.linalg.norm(u), 1e-300)
    w = np.cross(n, u)
    return np.stack([corners @ u, corners @ w], axis=1)


def _ear_clip(p: np.ndarray) -> np.ndarray:
    """Local triangles (k - 2, 3) of a simple polygon (k, 2), counter-clockwise, by ear
    clipping; where no ear is found (a self-intersecting polygon) the rest is fanned."""
    left = list(range(len(p)))
    tris = []
    while len(left) > 3:
        for j in range(len(left)):
            a, b, c = left[j - 1], left[j], left[(j + 1) % len(left)]
            if _cross(p[a], p[b], p[c]) <= 0:
                continue  # reflex (or flat) corner: not an ear
            others = [q for q in left if q not in (a, b, c)]
            if not any(_inside(p[q], p[a], p[b], p[c]) for q in others):
                tris.append((a, b, c))
                del left[j]
                break
        else:  # no ear: fan the rest
            tris += [(left[0], left[i], left[i + 1]) for i in range(1, len(left) - 1)]
            return np.array(tris, dtype=np.int64)
    tris.append(tuple(left))
    return np.array(tris, dtype=np.int64)


def _cross(a, b, c) -> float:
    return float((b[0] - a[0]) * (c[1] - b[1]) - (b[1] - a[1]) * (c[0] - b[0]))


def _inside(q, a, b, c) -> bool:
    """q inside or on the counter-clockwise triangle (a, b, c)."""
    return (_cross(a, b, q) >= 0) and (_cross(b, c, q) >= 0) and (_cross(c, a, q) >= 0)
