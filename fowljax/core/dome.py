"""Geodesic dome and its dual 2-simplex mesh: the SAI's initial mesh (thesis 4.3.2; SPEC 3.2).

The icosahedron (20 triangles) is subdivided ``level`` times, every triangle into four, the
new vertices pushed onto the unit sphere: 20 x 4^level triangles. Its dual has one node per
triangle (the centroid, pushed onto the sphere) whose three neighbours are the triangles across
its three edges: level 4 gives 5120 nodes of exactly three neighbours, and the dome's 2 + 10 x
4^level vertices become the dual's cells (hexagons and 12 pentagons).

Built once on the host with numpy; the arrays are static inputs of the JAX kernels.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import numpy as np

__all__ = ["Dome", "SimplexMesh", "icosahedron", "geodesic_dome", "simplex_mesh",
           "cell_triangles"]


class Dome(NamedTuple):
    """A triangulated unit sphere: ``vertices`` (V, 3), ``triangles`` (F, 3) counter-clockwise
    seen from outside."""

    vertices: np.ndarray
    triangles: np.ndarray


class SimplexMesh(NamedTuple):
    """The dual 2-simplex mesh of a geodesic dome.

    ``sphere`` (n, 3): node positions on the unit sphere. ``neighbours`` (n, 3) int32: the
    three neighbours of each node, counter-clockwise seen from outside (so the normal of
    (P1, P2, P3) points outward). ``cells`` (c, 6) int32: the nodes around each dome vertex,
    counter-clockwise from outside, padded with -1 (the 12 pentagons have 5). ``level``: the
    subdivision level.
    """

    sphere: np.ndarray
    neighbours: np.ndarray
    cells: np.ndarray
    level: int

    @property
    def n_nodes(self) -> int:
        return int(self.sphere.shape[0])


def icosahedron() -> Dome:
    """The regular icosahedron inscribed in the unit sphere, faces counter-clockwise."""
    g = (1.0 + np.sqrt(5.0)) / 2.0
    v = np.array([[-1, g, 0], [1, g, 0], [-1, -g, 0], [1, -g, 0],
                  [0, -1, g], [0, 1, g], [0, -1, -g], [0, 1, -g],
                  [g, 0, -1], [g, 0, 1], [-g, 0, -1], [-g, 0, 1]], dtype=np.float64)
    f = np.array([[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11],
                  [1, 5, 9], [5, 11, 4], [11, 10, 2], [10, 7, 6], [7, 1, 8],
                  [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8], [3, 8, 9],
                  [4, 9, 5], [2, 4, 11], [6, 2, 10], [8, 6, 7], [9, 8, 1]], dtype=np.int64)
    return Dome(v / np.linalg.norm(v, axis=1, keepdims=True), f)


def _subdivide(dome: Dome) -> Dome:
    """Split every triangle into four at its edge midpoints, pushed onto the sphere."""
    v, f = dome
    edges = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    key = np.sort(edges, axis=1)
    unique, inverse = np.unique(key, axis=0, return_inverse=True)
    mid = v[unique[:, 0]] + v[unique[:, 1]]
    mid /= np.linalg.norm(mid, axis=1, keepdims=True)
    m = (len(v) + inverse.reshape(3, -1)).T  # midpoint of edges (0,1), (1,2), (2,0) per face
    a, b, c = f.T
    ab, bc, ca = m.T
    faces = np.concatenate([np.stack(t, axis=1) for t in
                            ((a, ab, ca), (ab, b, bc), (ca, bc, c), (ab, bc, ca))])
    return Dome(np.concatenate([v, mid]), faces)


@functools.lru_cache(maxsize=8)
def _dome(level: int) -> Dome:
    return icosahedron() if level == 0 else _subdivide(_dome(level - 1))


def geodesic_dome(level: int) -> Dome:
    """The icosahedron subdivided ``level`` times (0 <= level <= 6): 20 x 4^level triangles."""
    if not 0 <= level <= 6:
        raise ValueError(f"dome level must be 0..6, got {level}")
    v, f = _dome(level)
    return Dome(v.copy(), f.copy())


@functools.lru_cache(maxsize=8)
def _simplex_mesh(level: int) -> SimplexMesh:
    v, f = _dome(level)
    centre = v[f].sum(axis=1)
    sphere = centre / np.linalg.norm(centre, axis=1, keepdims=True)
    # Each directed edge (a, b) of face i is (b, a) in the face across it.
    n = len(f)
    start = f.reshape(-1)
    end = f[:, [1, 2, 0]].reshape(-1)
    owner = np.repeat(np.arange(n), 3)
    n_v = len(v)
    forward = start * n_v + end
    order = np.argsort(forward)
    twin = order[np.searchsorted(forward[order], end * n_v + start)]
    neighbours = owner[twin].reshape(n, 3).astype(np.int32)

    # Cells: the faces around each dome vertex, walked counter-clockwise. Around vertex a,
    # the face after face i (in which a is followed by b) is the face across edge (c, a).
    corner = np.argsort(start, kind="stable")  # directed edges grouped by start vertex
    valence = np.bincount(start, minlength=n_v)
    first = corner[np.concatenate([[0], np.cumsum(valence)[:-1]])]
    cells = np.full((n_v, 6), -1, dtype=np.int32)
    face, slot = owner[first], first % 3
    for k in range(6):
        live = k < valence
        cells[live, k] = face[live]
        back = twin[3 * face + (slot + 2) % 3]  # (a, c): the twin of the face's edge (c, a)
        face, slot = owner[back], back % 3
    return SimplexMesh(sphere, neighbours, cells, level)


def simplex_mesh(level: int) -> SimplexMesh:
    """The dual 2-simplex mesh of :func:`geodesic_dome` ``(level)``: 20 x 4^level nodes."""
    if not 0 <= level <= 6:
        raise ValueError(f"dome level must be 0..6, got {level}")
    s = _simplex_mesh(level)
    return SimplexMesh(s.sphere.copy(), s.neighbours.copy(), s.cells.copy(), level)


def cell_triangles(cells: np.ndarray) -> np.ndarray:
    """Triangulate the cells (c, 6, padded with -1) as fans from their first node, for
    export as a triangle mesh: (sum of (cell size - 2), 3), counter-clockwise."""
    tris = [np.stack([cells[:, 0], cells[:, k], cells[:, k + 1]], axis=1)[cells[:, k + 1] >= 0]
            for k in range(1, cells.shape[1] - 1)]
    return np.concatenate(tris).astype(np.int64)
