"""The validated triangle mesh type and the facts a user needs about a mesh.

Host side, numpy only: a :class:`Mesh` is what every later stage (cross-sections, SAI
fitting, scanning) receives, so it is checked once here. ``(V, F)`` naming as in libigl.
"""

from __future__ import annotations

import dataclasses
import os
import warnings

import numpy as np
import scipy.sparse
import scipy.sparse.csgraph

from ..errors import (
    FaceIndexError,
    MeshError,
    MeshRepairWarning,
    NonFiniteVertexError,
    NonTriangularFacesError,
    NoTrianglesError,
)

__all__ = ["LARGEST_COORDINATE", "Mesh", "MeshInfo", "mesh_from_arrays", "mesh_info",
           "face_areas", "surface_samples", "edges_unique", "face_components", "unique_rows"]


@dataclasses.dataclass(frozen=True, eq=False)
class Mesh:
    """A triangle mesh: ``vertices`` float64 (V, 3) and ``triangles`` int64 (F, 3).

    Build one with :func:`mesh_from_arrays` (or :func:`fowljax.io.load_mesh`), which
    validates; the constructor itself only fixes dtypes and makes the arrays read-only.
    """

    vertices: np.ndarray
    triangles: np.ndarray

    def __post_init__(self):
        v = np.array(self.vertices, dtype=np.float64, copy=True)
        f = np.array(self.triangles, dtype=np.int64, copy=True)
        v.setflags(write=False)
        f.setflags(write=False)
        object.__setattr__(self, "vertices", v)
        object.__setattr__(self, "triangles", f)

    @property
    def n_vertices(self) -> int:
        return int(self.vertices.shape[0])

    @property
    def n_triangles(self) -> int:
        return int(self.triangles.shape[0])

    def to_trimesh(self):
        """The mesh as a ``trimesh.Trimesh`` (no processing: the same vertices and faces)."""
        import trimesh

        return trimesh.Trimesh(self.vertices, self.triangles, process=False)

    def transformed(self, rotation: np.ndarray, translation: np.ndarray) -> "Mesh":
        """The mesh with every vertex x mapped to ``rotation @ x + translation``."""
        r = np.asarray(rotation, dtype=np.float64)
        t = np.asarray(translation, dtype=np.float64)
        return Mesh(self.vertices @ r.T + t, self.triangles)


def face_areas(vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Area of every triangle, (F,). Computed on coordinate rows ((3, n) arrays: column
    slices of (n, 3) ones are strided, and np.cross costs 3x as much); Fortran-ordered
    inputs (their transposes are C-ordered) are not copied. ``np.take`` along the rows, not
    ``vt[:, idx]`` (numpy's mixed slice-and-array indexing: 3-4x slower), in chunks of
    ``_AREA_CHUNK`` faces, so the temporaries stay in cache."""
    vt, tt = np.ascontiguousarray(np.asarray(vertices).T), np.asarray(triangles).T
    out = np.empty(tt.shape[1])
    for i in range(0, tt.shape[1], _AREA_CHUNK):
        t = np.ascontiguousarray(tt[:, i:i + _AREA_CHUNK])
        a = np.take(vt, t[0], axis=1)
        u, v = np.take(vt, t[1], axis=1) - a, np.take(vt, t[2], axis=1) - a
        cx = u[1] * v[2] - u[2] * v[1]
        cy = u[2] * v[0] - u[0] * v[2]
        cz = u[0] * v[1] - u[1] * v[0]
        out[i:i + _AREA_CHUNK] = 0.5 * np.sqrt(cx * cx + cy * cy + cz * cz)
    return out


_AREA_CHUNK = 1 << 14


def surface_samples(vertices: np.ndarray, triangles: np.ndarray, n_samples: int, *,
                    seed: int = 0) -> np.ndarray:
    """``n_samples`` points (n, 3) uniform by area on a triangle mesh: a face drawn with
    probability proportional to its area, then uniform barycentric coordinates
    (u, v) -> (1 - sqrt(u), sqrt(u) (1 - v), sqrt(u) v). Deterministic for a ``seed``."""
    v = np.asarray(vertices, np.float64)
    f = np.asarray(triangles, np.int64)
    if n_samples < 1 or len(f) == 0:
        raise ValueError(f"need n_samples >= 1 and a non-empty mesh, got {n_samples}, "
                         f"{len(f)} triangles")
    area = face_areas(v, f)
    if not area.sum() > 0:
        raise ValueError("the mesh has no area")
    rng = np.random.default_rng(seed)
    face = rng.choice(len(f), size=n_samples, p=area / area.sum())
    su, w = np.sqrt(rng.random(n_samples)), rng.random(n_samples)
    a, b, c = (v[f[face, i]] for i in range(3))
    return (1 - su)[:, None] * a + (su * (1 - w))[:, None] * b + (su * w)[:, None] * c


def _used_vertices(f: np.ndarray, n_vertices: int) -> np.ndarray:
    """The sorted indices of the vertices that faces ``f`` use."""
    return np.flatnonzero(np.bincount(f.ravel(), minlength=n_vertices))


def unique_rows(a: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Distinct rows of a 2-D array, by a stable lexicographic sort (much faster than
    ``np.unique(axis=0)``). Returns ``first`` (U,), the index of each distinct row's first
    occurrence (in sorted-row order), ``inverse`` (N,) with ``a == a[first][inverse]``,
    and ``counts`` (U,)."""
    if len(a) == 0:
        empty = np.zeros(0, dtype=np.int64)
        return empty, empty, empty
    order = np.lexsort(a.T[::-1])
    rows = a[order]
    new = np.ones(len(a), dtype=bool)
    new[1:] = np.any(rows[1:] != rows[:-1], axis=1)
    inverse = np.empty(len(a), dtype=np.int64)
    inverse[order] = np.cumsum(new) - 1
    counts = np.diff(np.append(np.flatnonzero(new), len(a)))
    return order[new], inverse, counts


def edges_unique(triangles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Undirected edges (E, 2) with ``i < j`` and how many triangles use each, (E,)."""
    e = np.concatenate([triangles[:, [0, 1]], triangles[:, [1, 2]], triangles[:, [2, 0]]])
    e = np.sort(e, axis=1)
    first, _, counts = unique_rows(e)
    return e[first], counts


LARGEST_COORDINATE = 1e100
"""Coordinates beyond this magnitude are refused: areas and squared distances of such
values overflow float64 (a corrupt binary file, or a unit mistake)."""


def mesh_from_arrays(vertices, triangles, *, path: str | os.PathLike | None = None,
                     area_tolerance: float = 1e-12) -> Mesh:
    """Validate and repair raw arrays into a :class:`Mesh`.

    Errors (each names ``path``): faces that are not (F, 3), no faces, NaN or infinite
    coordinates, coordinates beyond :data:`LARGEST_COORDINATE`, face indices out of range.
    Repairs (one :class:`MeshRepairWarning` each, with the count): degenerate faces (a
    repeated corner, or area below ``area_tolerance`` x bounding-box diagonal squared) and
    duplicate faces (the same three vertices in any order) are removed. Vertices no face
    uses are dropped silently and the faces re-indexed, so counts and the Euler
    characteristic describe the surface.
    """
    v = np.asarray(vertices)
    if v.ndim != 2 or v.shape[1] != 3:
        raise NonFiniteVertexError(path, f"vertices must be (V, 3), got shape {v.shape}")
    v = v.astype(np.float64)
    bad = ~np.isfinite(v).all(axis=1)
    if bad.any():
        first = np.flatnonzero(bad)[:5].tolist()
        raise NonFiniteVertexError(
            path, f"{int(bad.sum())} of {len(v)} vertices have NaN or infinite coordinates "
                  f"(first at indices {first})")
    largest = float(np.abs(v).max()) if v.size else 0.0
    if largest > LARGEST_COORDINATE:
        raise MeshError(path, f"coordinates up to {largest:.3g}, beyond "
                              f"{LARGEST_COORDINATE:.0e}, are too large to compute with "
                              f"(squares and areas overflow); rescale the mesh")
    f = _as_triangle_array(triangles, path)
    if f.shape[0] == 0:
        raise NoTrianglesError(path, "the mesh has no triangles")
    if f.min() < 0 or f.max() >= len(v):
        n_bad = int(((f < 0) | (f >= len(v))).any(axis=1).sum())
        raise FaceIndexError(
            path, f"{n_bad} faces index vertices outside 0..{len(v) - 1} "
                  f"(indices range {int(f.min())}..{int(f.max())})")

    diag = float(np.linalg.norm(np.ptp(v[_used_vertices(f, len(v))], axis=0)))
    repeated = (f[:, 0] == f[:, 1]) | (f[:, 1] == f[:, 2]) | (f[:, 2] == f[:, 0])
    degenerate = repeated | (face_areas(v, f) <= area_tolerance * diag**2)
    if degenerate.any():
        warnings.warn(f"{path or '<array>'}: removed {int(degenerate.sum())} degenerate "
                      f"(zero-area) faces", MeshRepairWarning, stacklevel=2)
        f = f[~degenerate]
    first, _, _ = unique_rows(np.sort(f, axis=1))
    if len(first) < len(f):
        warnings.warn(f"{path or '<array>'}: removed {len(f) - len(first)} duplicate faces",
                      MeshRepairWarning, stacklevel=2)
        f = f[np.sort(first)]
    if f.shape[0] == 0:
        raise NoTrianglesError(path, "every face was degenerate; no triangles remain")

    used = _used_vertices(f, len(v))
    if len(used) < len(v):
        remap = np.full(len(v), -1, dtype=np.int64)
        remap[used] = np.arange(len(used))
        v, f = v[used], remap[f]
    return Mesh(v, f)


def _as_triangle_array(triangles, path) -> np.ndarray:
    if isinstance(triangles, (list, tuple)) and triangles and len({len(t) for t in triangles}) > 1:
        sizes = sorted({len(t) for t in triangles})
        raise NonTriangularFacesError(path, f"faces have {sizes} corners; a Mesh holds "
                                            f"triangles (fowljax.data.polygons."
                                            f"triangulate_polygons makes them)")
    f = np.asarray(triangles)
    if f.size == 0:
        return np.zeros((0, 3), dtype=np.int64)
    if f.ndim != 2 or f.shape[1] != 3:
        corners = f.shape[1] if f.ndim == 2 else "ragged"
        raise NonTriangularFacesError(path, f"faces have {corners} corners; a Mesh holds "
                                            f"triangles (fowljax.data.polygons."
                                            f"triangulate_polygons makes them)")
    if not np.issubdtype(f.dtype, np.integer):
        if not np.all(np.isfinite(f)) or np.any(f != np.round(f)):
            raise FaceIndexError(path, "face indices are not integers")
    return f.astype(np.int64)


@dataclasses.dataclass(frozen=True)
class MeshInfo:
    """Facts about a mesh. ``genus`` is None unless the mesh is closed (every edge in two
    faces, consistent winding); ``n_components`` counts edge-connected pieces."""

    n_vertices: int
    n_triangles: int
    n_edges: int
    bounds: tuple[tuple[float, float, float], tuple[float, float, float]]
    diagonal: float
    area: float
    volume: float | None
    watertight: bool
    manifold: bool
    winding_consistent: bool
    euler_characteristic: int
    n_components: int
    n_boundary_edges: int
    n_pinch_vertices: int
    genus: int | None

    def lines(self) -> list[str]:
        """Human-readable report, one fact a line."""
        lo, hi = self.bounds
        fmt = lambda p: "(" + ", ".join(f"{x:.4g}" for x in p) + ")"  # noqa: E731
        genus = "n/a (not closed)" if self.genus is None else str(self.genus)
        return [
            f"vertices             {self.n_vertices}",
            f"triangles            {self.n_triangles}",
            f"edges                {self.n_edges}",
            f"bounding box         {fmt(lo)} .. {fmt(hi)}",
            f"diagonal             {self.diagonal:.6g}",
            f"area                 {self.area:.6g}",
            f"volume               {'n/a' if self.volume is None else f'{self.volume:.6g}'}",
            f"watertight           {'yes' if self.watertight else 'no'}",
            f"manifold edges       {'yes' if self.manifold else 'no'}",
            f"pinch vertices       {self.n_pinch_vertices}",
            f"winding consistent   {'yes' if self.winding_consistent else 'no'}",
            f"boundary edges       {self.n_boundary_edges}",
            f"components           {self.n_components}",
            f"Euler characteristic {self.euler_characteristic}",
            f"genus                {genus}",
        ]


def mesh_info(mesh: Mesh) -> MeshInfo:
    """Counts, bounding box, watertightness and topology of ``mesh``.

    Euler characteristic chi = V - E + F. For a closed, orientable surface of C
    edge-connected pieces, chi = 2C - 2g, so the total genus is g = C - chi / 2. A pinch
    vertex (where two fans of faces touch at one point) is counted once per fan for the
    genus, as if the pieces were pulled apart there.
    """
    v, f = mesh.vertices, mesh.triangles
    edges, counts = edges_unique(f)
    pairs = _edge_face_pairs(f)
    n_components, _ = _components(len(f), pairs[:, 0, :] // 3)
    # Fans: corners at one vertex linked across shared edges; more fans than vertices
    # means pinch vertices.
    n_fans, _ = _components(3 * len(f), pairs.reshape(-1, 2))
    manifold = bool(np.all(counts <= 2))
    watertight = bool(np.all(counts == 2))
    winding = _winding_consistent(f)
    chi = len(v) - len(edges) + len(f)
    closed = watertight and winding
    genus = n_components - (n_fans - len(edges) + len(f)) // 2 if closed else None
    lo, hi = v.min(axis=0), v.max(axis=0)
    volume = None
    if closed:
        a, b, c = (v[f[:, i]] for i in range(3))
        volume = float(abs(np.einsum("ij,ij->", a, np.cross(b, c))) / 6.0)
    return MeshInfo(
        n_vertices=len(v), n_triangles=len(f), n_edges=len(edges),
        bounds=(tuple(float(x) for x in lo), tuple(float(x) for x in hi)),
        diagonal=float(np.linalg.norm(hi - lo)), area=float(face_areas(v, f).sum()),
        volume=volume, watertight=watertight, manifold=manifold, winding_consistent=winding,
        euler_characteristic=int(chi), n_components=n_components,
        n_boundary_edges=int(np.sum(counts == 1)), n_pinch_vertices=int(n_fans - len(v)),
        genus=genus)


def _edge_face_pairs(triangles: np.ndarray) -> np.ndarray:
    """Half-edges of manifold edges paired with their twins: (P, 2, 2) arrays of corner
    indices ``3 f + i``; row p holds (corner at a, corner at b) of each of the two faces
    that share edge (a, b), with the corners matched by vertex."""
    n = len(triangles)
    start = np.concatenate([triangles[:, i] for i in range(3)])
    end = np.concatenate([triangles[:, (i + 1) % 3] for i in range(3)])
    c_start = np.concatenate([3 * np.arange(n) + i for i in range(3)])
    c_end = np.concatenate([3 * np.arange(n) + (i + 1) % 3 for i in range(3)])
    key = np.minimum(start, end) * (int(triangles.max()) + 1) + np.maximum(start, end)
    order = np.argsort(key, kind="stable")
    key = key[order]
    _, first, counts = np.unique(key, return_index=True, return_counts=True)
    h1 = order[first[counts == 2]]
    h2 = order[first[counts == 2] + 1]
    same = start[h1] == start[h2]  # inconsistent winding: the twin runs the same way
    at_a = np.stack([c_start[h1], np.where(same, c_start[h2], c_end[h2])], axis=1)
    at_b = np.stack([c_end[h1], np.where(same, c_end[h2], c_start[h2])], axis=1)
    return np.stack([at_a, at_b], axis=1)


def _components(n_nodes: int, links: np.ndarray) -> tuple[int, np.ndarray]:
    graph = scipy.sparse.coo_matrix(
        (np.ones(len(links)), (links[:, 0], links[:, 1])), shape=(n_nodes, n_nodes))
    n, labels = scipy.sparse.csgraph.connected_components(graph, directed=False)
    return int(n), labels


def face_components(triangles: np.ndarray) -> tuple[int, np.ndarray]:
    """Edge-connected pieces: their number and each face's piece label, (F,). Faces meeting
    only at a vertex, or across an edge of more than two faces, are in different pieces."""
    pairs = _edge_face_pairs(triangles)
    return _components(len(triangles), pairs[:, 0, :] // 3)


def _winding_consistent(triangles: np.ndarray) -> bool:
    """Every interior edge is traversed once in each direction by its two faces."""
    directed = np.concatenate([triangles[:, [0, 1]], triangles[:, [1, 2]], triangles[:, [2, 0]]])
    _, _, counts = unique_rows(directed)
    return bool(np.all(counts == 1))
