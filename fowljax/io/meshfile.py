"""Read and write triangle mesh files (PLY, STL, OBJ, OFF) as validated :class:`Mesh` objects.

Host side only: parsing goes through trimesh with ``process=False`` so nothing is repaired
silently, and every problem is raised as a typed :mod:`fowljax.errors` error naming the file.
trimesh is lenient where this module must not be: it triangulates quads and polygons, reads
a truncated ASCII PLY or OFF as fewer (or shifted) elements, and drops or crashes on bad face
indices. So each format gets a light structural check of the raw data before or after trimesh
parses it; the arrays then go through :func:`fowljax.mesh.mesh_from_arrays`, which checks
coordinates, index range, and degenerate and duplicate faces.
"""

from __future__ import annotations

import io
import os
import pathlib
import re

import numpy as np
import trimesh

from ..errors import (
    EmptyMeshFileError,
    FaceIndexError,
    MeshFileNotFoundError,
    MeshParseError,
    NonTriangularFacesError,
    NoTrianglesError,
    UnsupportedMeshFormatError,
)
from ..mesh import Mesh, mesh_from_arrays, unique_rows
from .files import write_bytes_atomic

__all__ = ["MESH_SUFFIXES", "load_mesh", "save_mesh"]

MESH_SUFFIXES = (".ply", ".stl", ".obj", ".off")
"""Suffixes :func:`load_mesh` reads (matched case-insensitively)."""

_STL_HEADER = 84  # 80-byte free text + uint32 triangle count
_STL_RECORD = 50  # normal + 3 vertices (12 float32) + uint16 attribute


def load_mesh(path: str | os.PathLike) -> Mesh:
    """Load a PLY, STL (binary or ASCII), OBJ or OFF file into a validated :class:`Mesh`.

    STL stores three vertices per triangle; exactly identical coordinates are merged so the
    topology (Euler characteristic, genus) is that of the surface. OBJ keeps the file's
    vertex order, and ``usemtl`` material groups are ignored so they do not split the
    surface. A file that holds several geometries (an ASCII STL with several ``solid``
    blocks) is concatenated into one mesh.

    Raises (each names the file): :class:`MeshFileNotFoundError`,
    :class:`EmptyMeshFileError`, :class:`UnsupportedMeshFormatError`,
    :class:`MeshParseError` (truncated or unparseable data), :class:`NoTrianglesError`
    (point cloud, no faces), :class:`NonTriangularFacesError`,
    :class:`NonFiniteVertexError`, :class:`FaceIndexError`. Degenerate and duplicate faces
    are removed with a :class:`MeshRepairWarning`.
    """
    p = pathlib.Path(path)
    if not p.is_file():
        problem = "is a directory, not a mesh file" if p.is_dir() else "no such file"
        raise MeshFileNotFoundError(path, problem)
    reader = _READERS.get(p.suffix.lower())
    if reader is None:
        raise UnsupportedMeshFormatError(
            path, f"unsupported mesh format {p.suffix or '(no suffix)'!r}; "
                  f"supported: {', '.join(MESH_SUFFIXES)}")
    try:
        data = p.read_bytes()
    except OSError as e:
        raise MeshFileNotFoundError(path, f"cannot be read: {e.strerror}") from e
    if not data:
        raise EmptyMeshFileError(path, "the file is empty (0 bytes)")
    vertices, faces = reader(data, path)
    return mesh_from_arrays(vertices, faces, path=path)


def save_mesh(mesh: Mesh, path: str | os.PathLike, *,
              vertex_colors: np.ndarray | None = None) -> None:
    """Write ``mesh`` as binary little-endian PLY (float64 vertices) or binary STL.

    The format follows the suffix; the output holds no timestamps, so the same mesh always
    gives the same bytes. The file is written to a temporary file in the same folder and
    moved into place with :func:`os.replace`, so readers never see a partial file. STL
    stores float32 coordinates and one vertex triple per face; PLY is lossless.
    ``vertex_colors`` (V, 3) uint8 RGB is written as PLY ``red green blue`` properties.
    """
    p = pathlib.Path(path)
    writer = _WRITERS.get(p.suffix.lower())
    if writer is None:
        raise UnsupportedMeshFormatError(
            path, f"cannot write format {p.suffix or '(no suffix)'!r}; "
                  f"save_mesh writes {', '.join(_WRITERS)}")
    if vertex_colors is None:
        write_bytes_atomic(p, writer(mesh))
        return
    colors = np.asarray(vertex_colors)
    if p.suffix.lower() != ".ply" or colors.shape != (mesh.n_vertices, 3):
        raise ValueError(f"{p}: vertex colours need a .ply file and shape "
                         f"({mesh.n_vertices}, 3), got {p.suffix!r} and {colors.shape}")
    write_bytes_atomic(p, _ply_bytes(mesh, colors.astype(np.uint8)))


# --- readers: bytes -> (vertices, faces) before validation ------------------------------


def _read_stl(data: bytes, path) -> tuple[np.ndarray, np.ndarray]:
    _check_stl(data, path)
    vertices, faces = _to_arrays(_trimesh_load(data, "stl", path), path)
    return _merge_identical(vertices, faces)


def _check_stl(data: bytes, path) -> None:
    """Binary STL: the size must be 84 + 50 x the header's count (trimesh otherwise falls
    back to ASCII parsing). ASCII STL: every ``solid``/``facet`` must be closed (trimesh
    silently drops an unterminated block)."""
    n = int.from_bytes(data[80:84], "little") if len(data) >= _STL_HEADER else None
    if n is not None and len(data) == _STL_HEADER + _STL_RECORD * n:
        return
    if data.lstrip()[:5].lower() == b"solid" and b"\0" not in data:
        text = data.lower()
        for word in (b"solid", b"facet"):
            opened = len(re.findall(rb"^\s*" + word + rb"\b", text, re.M))
            closed = len(re.findall(rb"^\s*end" + word + rb"\b", text, re.M))
            if opened != closed:
                raise MeshParseError(
                    path, f"ASCII STL has {opened} '{word.decode()}' but {closed} "
                          f"'end{word.decode()}' lines (truncated?)")
        return
    if n is None:
        raise MeshParseError(path, f"{len(data)} bytes is shorter than a binary STL header "
                                   f"({_STL_HEADER} bytes) and the file is not ASCII STL")
    raise MeshParseError(
        path, f"binary STL header promises {n} triangles "
              f"({_STL_HEADER + _STL_RECORD * n} bytes) but the file has {len(data)} bytes "
              f"(truncated, or not an STL file)")


def _read_ply(data: bytes, path) -> tuple[np.ndarray, np.ndarray]:
    loaded = _trimesh_load(data, "ply", path)
    # trimesh keeps the elements as parsed, before it triangulates polygons
    elements = loaded.metadata["_ply_raw"]
    for name, element in elements.items():
        rows = _n_rows(element.get("data"))
        if rows != element["length"]:
            raise MeshParseError(
                path, f"PLY header promises {element['length']} '{name}' elements but "
                      f"{rows} are present (truncated?)")
    _require_triangles(_ply_corners(elements, path), path)
    return _to_arrays(loaded, path)


def _n_rows(data) -> int:
    if data is None:
        return 0
    if isinstance(data, dict):  # ASCII: one array per property
        return len(next(iter(data.values()))) if data else 0
    return len(data)  # binary: one structured array


def _ply_corners(elements, path) -> np.ndarray:
    """Corner count of every face in the raw PLY face element."""
    face = elements.get("face")
    if face is None or not face["length"]:
        return np.zeros(0, dtype=np.int64)
    name = next((n for n in ("vertex_indices", "vertex_index") if n in face["properties"]),
                None)
    if name is None:
        raise MeshParseError(path, "PLY face element has no 'vertex_indices' list")
    lists = face["data"][name]
    if lists.dtype.names:  # binary: (count, indices) records
        return lists[lists.dtype.names[0]].astype(np.int64)
    if lists.dtype == object:  # ASCII with lists of differing lengths
        return np.array([len(x) for x in lists], dtype=np.int64)
    return np.full(len(lists), lists.shape[1] if lists.ndim == 2 else 1, dtype=np.int64)


def _read_off(data: bytes, path) -> tuple[np.ndarray, np.ndarray]:
    text = _decode(data, "OFF", path)
    _check_off(text, path)
    return _to_arrays(_trimesh_load(text.encode("utf-8"), "off", path), path)


def _check_off(text: str, path) -> None:
    """trimesh reads missing face lines as no faces, reads a face line as a vertex when
    vertex lines are missing, and fans polygons into triangles: check the raw lines."""
    rows = [r for r in (line.split("#", 1)[0].split() for line in text.splitlines()) if r]
    if not rows or not rows[0][0].upper().endswith("OFF"):
        raise MeshParseError(path, "the file does not start with an OFF header")
    if len(rows[0]) > 1:  # counts on the header line: "OFF 8 12 0"
        counts, body = rows[0][1:], rows[1:]
    else:
        counts, body = (rows[1] if len(rows) > 1 else []), rows[2:]
    try:
        n_vertices, n_faces = int(counts[0]), int(counts[1])
    except (IndexError, ValueError):
        raise MeshParseError(path, "OFF count line must start with '<vertices> <faces>'") \
            from None
    if len(body) < n_vertices + n_faces:
        raise MeshParseError(
            path, f"OFF header promises {n_vertices} vertices and {n_faces} faces but only "
                  f"{len(body)} data lines follow (truncated?)")
    face_rows = body[n_vertices:n_vertices + n_faces]
    try:
        corners = np.array([int(r[0]) for r in face_rows], dtype=np.int64)
        if any(len(r) < 1 + k for r, k in zip(face_rows, corners)):
            raise ValueError("a face line lists fewer indices than its corner count")
    except ValueError as e:
        raise MeshParseError(path, f"malformed OFF face line: {e}") from e
    _require_triangles(corners, path)
    try:
        indices = np.array([r[1:4] for r in face_rows], dtype=np.int64).reshape(-1, 3)
    except ValueError as e:
        raise MeshParseError(path, f"malformed OFF face index: {e}") from e
    bad = ((indices < 0) | (indices >= n_vertices)).any(axis=1)
    if bad.any():
        raise FaceIndexError(path, f"{int(bad.sum())} faces index vertices outside "
                                   f"0..{n_vertices - 1}")


def _read_obj(data: bytes, path) -> tuple[np.ndarray, np.ndarray]:
    text = _check_obj(_decode(data, "OBJ", path), path)
    loaded = _trimesh_load(text.encode("utf-8"), "obj", path,
                           maintain_order=True, skip_materials=True)
    return _to_arrays(loaded, path)


def _check_obj(text: str, path) -> str:
    """Check the ``f`` lines' corner counts and 1-based (or negative, relative) vertex
    references, which trimesh triangulates, drops (index 0) or crashes on. Returns the text
    without ``usemtl`` lines, which would make trimesh split the surface into pieces."""
    lines = text.splitlines()
    n_vertices = sum(1 for line in lines if line.split()[:1] == ["v"])
    kept, corners, seen, n_bad = [], [], 0, 0
    for line in lines:
        tokens = line.split()
        key = tokens[0] if tokens else ""
        if key == "usemtl":
            continue
        kept.append(line)
        if key == "v":
            seen += 1
        elif key == "f":
            corners.append(len(tokens) - 1)
            try:
                refs = [int(t.split("/", 1)[0]) for t in tokens[1:]]
            except ValueError as e:
                raise MeshParseError(path, f"malformed OBJ face line {line.strip()!r}") from e
            n_bad += any(r == 0 or r > n_vertices or r < -seen for r in refs)
    _require_triangles(np.array(corners, dtype=np.int64), path)
    if n_bad:
        raise FaceIndexError(path, f"{n_bad} faces reference vertices outside 1..{n_vertices} "
                                   f"(OBJ indices are 1-based, or negative and relative)")
    return "\n".join(kept)


_READERS = {".ply": _read_ply, ".stl": _read_stl, ".obj": _read_obj, ".off": _read_off}


# --- shared reading helpers -------------------------------------------------------------


def _decode(data: bytes, fmt: str, path) -> str:
    """Text of an OBJ or OFF file; stray non-UTF-8 bytes (a Latin-1 comment) are replaced."""
    if b"\0" in data:
        raise MeshParseError(path, f"not a text {fmt} file (it holds NUL bytes)")
    return data.decode("utf-8-sig", errors="replace")


def _trimesh_load(data: bytes, file_type: str, path, **kwargs):
    try:
        return trimesh.load(io.BytesIO(data), file_type=file_type, process=False, **kwargs)
    except Exception as e:  # trimesh and numpy raise many types on malformed input
        raise MeshParseError(path, f"cannot parse as {file_type.upper()}: "
                                   f"{type(e).__name__}: {e}") from e


def _to_arrays(loaded, path) -> tuple[np.ndarray, np.ndarray]:
    """Vertices and faces of a trimesh result; the meshes of a Scene are concatenated."""
    if isinstance(loaded, trimesh.Scene):
        parts = [g for g in loaded.dump() if isinstance(g, trimesh.Trimesh)]
    else:
        parts = [loaded] if isinstance(loaded, trimesh.Trimesh) else []
    if not parts:
        what = (f"a point cloud of {len(loaded.vertices)} points"
                if isinstance(loaded, trimesh.PointCloud) else "no triangle mesh")
        raise NoTrianglesError(path, f"the file holds {what}, no faces")
    offsets = np.cumsum([0] + [len(m.vertices) for m in parts[:-1]])
    vertices = np.concatenate([np.asarray(m.vertices, dtype=np.float64) for m in parts])
    faces = np.concatenate([np.asarray(m.faces, dtype=np.int64).reshape(-1, 3) + o
                            for m, o in zip(parts, offsets)])
    return vertices, faces


def _require_triangles(corners: np.ndarray, path) -> None:
    sizes, counts = np.unique(corners[corners != 3], return_counts=True)
    if len(sizes):
        detail = ", ".join(f"{n} face{'s have' if n != 1 else ' has'} {k} corners"
                           for k, n in zip(sizes.tolist(), counts.tolist()))
        raise NonTriangularFacesError(
            path, f"{detail} (of {len(corners)} faces); only triangles are supported "
                  f"(triangulate the mesh first)")


def _merge_identical(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Merge vertices with identical coordinates, keeping first-occurrence order."""
    if len(vertices) == 0:
        return vertices, faces
    first, inverse, _ = unique_rows(vertices)
    order = np.argsort(first)
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    return vertices[first[order]], rank[inverse][faces]


# --- writers: Mesh -> bytes -------------------------------------------------------------


def _ply_bytes(mesh: Mesh, colors: np.ndarray | None = None) -> bytes:
    rgb = "" if colors is None else (
        "property uchar red\nproperty uchar green\nproperty uchar blue\n")
    header = (
        "ply\nformat binary_little_endian 1.0\ncomment written by fowljax\n"
        f"element vertex {mesh.n_vertices}\n"
        f"property double x\nproperty double y\nproperty double z\n{rgb}"
        f"element face {mesh.n_triangles}\n"
        "property list uchar int vertex_indices\nend_header\n")
    fields = [("xyz", "<f8", (3,))] + ([] if colors is None else [("rgb", "u1", (3,))])
    vertices = np.zeros(mesh.n_vertices, dtype=fields)
    vertices["xyz"] = mesh.vertices
    if colors is not None:
        vertices["rgb"] = colors
    faces = np.zeros(mesh.n_triangles, dtype=[("n", "u1"), ("index", "<i4", (3,))])
    faces["n"] = 3
    faces["index"] = mesh.triangles
    return header.encode("ascii") + vertices.tobytes() + faces.tobytes()


def _stl_bytes(mesh: Mesh) -> bytes:
    corners = mesh.vertices[mesh.triangles]
    normals = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    length = np.linalg.norm(normals, axis=1, keepdims=True)
    normals = np.divide(normals, length, out=np.zeros_like(normals), where=length > 0)
    records = np.zeros(mesh.n_triangles, dtype=[("normal", "<f4", (3,)),
                                                ("vertices", "<f4", (3, 3)),
                                                ("attribute", "<u2")])
    records["normal"] = normals
    records["vertices"] = corners
    header = b"binary STL written by fowljax".ljust(80, b"\0")
    return header + np.uint32(mesh.n_triangles).astype("<u4").tobytes() + records.tobytes()


_WRITERS = {".ply": _ply_bytes, ".stl": _stl_bytes}
