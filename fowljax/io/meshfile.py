"""Read and write triangle mesh files (PLY, STL, OBJ, OFF) as validated :class:`Mesh` objects.

Host side only; every problem is raised as a typed :mod:`fowljax.errors` error naming the
file. Binary STL, and binary PLY of one vertex and one face element whose sizes match the
file's length exactly, are read here with numpy (trimesh's import alone takes half a
second); other PLY and STL files are parsed by trimesh with ``process=False`` (so nothing
is repaired silently), after a structural check of the raw data trimesh lacks (a truncated
PLY or STL reads as fewer elements). Parsed here too: a binary PLY with lists of several
lengths (polygons of mixed sizes), which trimesh cannot read, and OBJ and OFF, whose
variants trimesh reads loosely or not at all. Polygon faces are triangulated
(:mod:`fowljax.data.polygons`) with a warning that counts them, PLY triangle strips
decoded; the arrays then go through :func:`fowljax.data.mesh.mesh_from_arrays`, which
checks coordinates, index range, and degenerate and duplicate faces.
"""

from __future__ import annotations

import io
import os
import pathlib
import re
import stat
import warnings

import numpy as np

from ..errors import (
    EmptyMeshFileError,
    FaceIndexError,
    MeshFileNotFoundError,
    MeshParseError,
    MeshRepairWarning,
    NonTriangularFacesError,
    NoTrianglesError,
    UnsupportedMeshFormatError,
)
from ..data.mesh import Mesh, mesh_from_arrays, unique_rows
from ..data.polygons import strip_triangles, triangulate_polygons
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
    (point cloud, no faces), :class:`NonTriangularFacesError` (faces of one or two corners;
    polygons of more than three are triangulated with a :class:`MeshRepairWarning`),
    :class:`NonFiniteVertexError`, :class:`FaceIndexError`. Degenerate and duplicate faces
    are removed with a :class:`MeshRepairWarning`.
    """
    p = pathlib.Path(path)
    if not p.is_file():
        raise MeshFileNotFoundError(path, _not_a_file(p))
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


def _not_a_file(p: pathlib.Path) -> str:
    """What a path that is not a regular file is, for the error message."""
    try:
        mode = p.stat().st_mode
    except OSError as e:
        if p.is_symlink():
            return f"is a symbolic link that leads nowhere ({e.strerror})"
        return "no such file"
    if stat.S_ISDIR(mode):
        return "is a directory, not a mesh file"
    kind = {stat.S_ISFIFO: "a named pipe", stat.S_ISSOCK: "a socket",
            stat.S_ISCHR: "a character device", stat.S_ISBLK: "a block device"}
    return f"is {next((k for test, k in kind.items() if test(mode)), 'not a regular file')}" \
        f", not a mesh file"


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
    n = int.from_bytes(data[80:84], "little")
    if n and len(data) == _STL_HEADER + _STL_RECORD * n:  # binary: 50-byte records
        record = np.dtype([("normal", "<f4", 3), ("corners", "<f4", (3, 3)), ("attr", "<u2")])
        corners = np.frombuffer(data, record, n, _STL_HEADER)["corners"]
        vertices = corners.reshape(-1, 3).astype(np.float64)
        faces = np.arange(3 * n, dtype=np.int64).reshape(n, 3)
    else:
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
    plain = _read_plain_binary_ply(data, path)
    if plain is not None:
        return plain
    try:
        loaded = _trimesh_load(data, "ply", path)
    except MeshParseError:
        # trimesh reads binary lists of one length only; polygons of mixed sizes are read here
        if b"format binary_" not in data[:data.find(b"end_header")]:
            raise
        vertices, polygons, strips = _read_binary_ply(data, path)
    else:
        # trimesh keeps the elements as parsed, before it triangulates polygons
        elements = loaded.metadata["_ply_raw"]
        for name, element in elements.items():
            rows = _n_rows(element.get("data"))
            if rows != element["length"]:
                raise MeshParseError(
                    path, f"PLY header promises {element['length']} '{name}' elements but "
                          f"{rows} are present (truncated?)")
        vertices = np.asarray(loaded.vertices, dtype=np.float64)
        polygons = _ply_lists(elements, "face", path)
        strips = _ply_lists(elements, "tristrips", path)
    if not len(polygons) and not len(strips):
        raise NoTrianglesError(path, f"the file holds a point cloud of {len(vertices)} "
                                     f"points, no faces")
    faces = _triangulated(vertices, polygons, path)
    if len(strips):
        faces = np.concatenate([faces, _strips(strips, path)])
    return vertices, faces


def _read_plain_binary_ply(data: bytes, path) -> tuple[np.ndarray, np.ndarray] | None:
    """Vertices and triangles of a binary PLY that holds exactly a ``vertex`` element of
    scalar properties (x, y, z among them) and a ``face`` element of one index list, every
    list of three entries, the body exactly the size the header gives; None for any other
    file (the general readers then parse it, and report what is wrong)."""
    end = data.find(b"end_header")
    if end < 0 or b"format binary_" not in data[:end]:
        return None
    try:
        order, body, elements = _binary_ply_header(data, path)
    except MeshParseError:
        return None
    if [name for name, _, _ in elements] != ["vertex", "face"]:
        return None
    (_, n_v, v_props), (_, n_f, f_props) = elements
    names = [prop for prop, _, _ in v_props]
    if (any(kind is not None for _, kind, _ in v_props) or not {"x", "y", "z"} <= set(names)
            or len(set(names)) != len(names) or len(f_props) != 1 or n_v < 0 or n_f <= 0):
        return None
    list_name, count_type, index_type = f_props[0]
    if (list_name not in ("vertex_indices", "vertex_index") or count_type is None
            or index_type[0] not in "iu"):
        return None
    vertex = np.dtype([(prop, order + t) for prop, _, t in v_props])
    face = np.dtype([("count", order + count_type), ("index", order + index_type, 3)])
    if len(data) != body + n_v * vertex.itemsize + n_f * face.itemsize:
        return None
    v = np.frombuffer(data, vertex, n_v, body)
    f = np.frombuffer(data, face, n_f, body + n_v * vertex.itemsize)
    if np.any(f["count"] != 3):
        return None
    vertices = np.stack([v["x"], v["y"], v["z"]], axis=1).astype(np.float64)
    return vertices, f["index"].astype(np.int64)


def _ply_lists(elements, name: str, path) -> list:
    """The index lists of a PLY element (``face`` or ``tristrips``): an (F, k) array when
    every list has k entries, else one array each ([] for no element)."""
    element = elements.get(name)
    if element is None or not element["length"]:
        return []
    key = next((n for n in ("vertex_indices", "vertex_index") if n in element["properties"]),
               None)
    if key is None:
        raise MeshParseError(path, f"PLY {name} element has no 'vertex_indices' list")
    lists = element["data"][key]
    if lists.dtype.names:  # binary: (count, indices) records of one length
        lists = lists[lists.dtype.names[1]]
    if lists.dtype != object:  # one length: an (F, k) array
        return np.asarray(lists, dtype=np.int64).reshape(len(lists), -1)
    return [np.asarray(x, dtype=np.int64) for x in lists]


def _strips(strips: list, path) -> np.ndarray:
    """PLY ``tristrips`` (index -1 restarts a strip) into triangles, with a warning."""
    faces = np.concatenate([strip_triangles(s) for s in strips])
    warnings.warn(f"{path}: decoded {len(strips)} triangle strip{'' if len(strips) == 1 else 's'} "
                  f"into {len(faces)} triangles", MeshRepairWarning, stacklevel=4)
    return faces


_PLY_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2",
              "int16": "i2", "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4",
              "uint": "u4", "uint32": "u4", "float": "f4", "float32": "f4", "double": "f8",
              "float64": "f8"}


def _binary_ply_header(data: bytes, path) -> tuple[str, int, list]:
    """A binary PLY's byte order (numpy's ``<`` or ``>``), the offset of its body, and its
    elements: (name, count, [(property, list count type or None, item type)]), the types as
    numpy codes. Raises :class:`MeshParseError` for a header line it does not understand."""
    end = data.find(b"end_header")
    head = data[:end].decode("ascii", errors="replace").splitlines()
    body = end + len(b"end_header") + (2 if data[end + 10:end + 12] == b"\r\n" else 1)
    big = any(x.startswith("format binary_big_endian") for x in head)
    elements = []
    try:
        for line in head[2:]:
            words = line.split()
            if words[:1] == ["element"]:
                elements.append((words[1], int(words[2]), []))
            elif words[:2] == ["property", "list"]:
                kind = _PLY_TYPES[words[2]]
                if kind[0] == "f":  # a list's length is an integer
                    raise ValueError(kind)
                elements[-1][2].append((words[4], kind, _PLY_TYPES[words[3]]))
            elif words[:1] == ["property"]:
                elements[-1][2].append((words[2], None, _PLY_TYPES[words[1]]))
    except (IndexError, KeyError, ValueError) as e:
        raise MeshParseError(path, f"PLY header line {line!r} is not understood") from e
    return (">" if big else "<"), body, elements


def _read_binary_ply(data: bytes, path) -> tuple[np.ndarray, list, list]:
    """Vertices (x, y, z), face lists and triangle-strip lists of a binary PLY, any list
    lengths. The rows of an element with list properties are walked once for their offsets
    (a Python loop over the rows), the list entries then gathered in one numpy step."""
    order, body, elements = _binary_ply_header(data, path)
    big = order == ">"
    raw = np.frombuffer(data, np.uint8)
    offset, found = body, {}
    for name, count, props in elements:
        if all(kind is None for _, kind, _ in props):
            dtype = np.dtype([(p, order + t) for p, _, t in props])
            if offset + count * dtype.itemsize > len(data):
                raise MeshParseError(path, f"PLY header promises {count} '{name}' elements "
                                           f"but the data ends before them (truncated?)")
            found[name] = np.frombuffer(data, dtype, count, offset)
            offset += count * dtype.itemsize
            continue
        starts = {p: [] for p, kind, _ in props if kind is not None}
        lengths = {p: [] for p in starts}
        for _ in range(count):
            for prop, kind, item in props:
                if kind is None:
                    offset += int(item[1])
                    continue
                width = int(kind[1])
                n = int.from_bytes(data[offset:offset + width], "big" if big else "little",
                                   signed=kind[0] == "i")
                if n < 0:
                    raise MeshParseError(path, f"PLY '{name}' list of length {n}")
                starts[prop].append(offset + width)
                lengths[prop].append(n)
                offset += width + n * int(item[1])
            if offset > len(data):  # the rows run past the end of the data
                break
        if offset > len(data):
            raise MeshParseError(path, f"PLY header promises {count} '{name}' elements but "
                                       f"the data ends before them (truncated?)")
        found[name] = {}
        for prop, kind, item in props:
            if kind is None:
                continue
            size, n = int(item[1]), np.asarray(lengths[prop], np.int64)
            first = np.repeat(np.asarray(starts[prop], np.int64), n)
            within = np.arange(n.sum()) - np.repeat(np.cumsum(n) - n, n)
            at = (first + within * size)[:, None] + np.arange(size)
            values = raw[at].view(order + item).ravel().astype(np.int64)
            found[name][prop] = np.split(values, np.cumsum(n)[:-1]) if len(n) else []
    if offset != len(data):
        raise MeshParseError(path, f"{len(data) - offset} bytes follow the PLY's last element")
    vertex = found.get("vertex")
    if vertex is None or not isinstance(vertex, np.ndarray) or not {"x", "y", "z"} <= set(
            vertex.dtype.names or ()):
        raise MeshParseError(path, "PLY has no 'vertex' element with x, y and z")
    vertices = np.stack([vertex[c].astype(np.float64) for c in "xyz"], axis=1)

    def lists(element):
        table = found.get(element)
        if not isinstance(table, dict):
            return []
        key = next((k for k in ("vertex_indices", "vertex_index") if k in table), None)
        if key is None:
            raise MeshParseError(path, f"PLY {element} element has no 'vertex_indices' list")
        return table[key]

    return vertices, lists("face"), lists("tristrips")


def _n_rows(data) -> int:
    if data is None:
        return 0
    if isinstance(data, dict):  # ASCII: one array per property
        return len(next(iter(data.values()))) if data else 0
    return len(data)  # binary: one structured array


def _read_off(data: bytes, path) -> tuple[np.ndarray, np.ndarray]:
    """OFF (and COFF, NOFF, ...: the first three numbers of a vertex line are x y z; a face
    line is its corner count, the indices, then an optional colour)."""
    text = _decode(data, "OFF", path)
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
    if len(body) > n_vertices + n_faces:
        raise MeshParseError(
            path, f"OFF header promises {n_vertices} vertices and {n_faces} faces but "
                  f"{len(body)} data lines follow")
    try:
        vertices = np.array([r[:3] for r in body[:n_vertices]], dtype=np.float64)
    except ValueError as e:
        raise MeshParseError(path, f"malformed OFF vertex line: {e}") from e
    if vertices.shape != (n_vertices, 3):
        raise MeshParseError(path, "an OFF vertex line has fewer than 3 coordinates")
    polygons = []
    for r in body[n_vertices:]:
        try:
            k = int(r[0])
            if len(r) < 1 + k:
                raise ValueError("a face line lists fewer indices than its corner count")
            polygons.append(np.array(r[1:1 + k], dtype=np.int64))
        except ValueError as e:
            raise MeshParseError(path, f"malformed OFF face line {' '.join(r)!r}: {e}") from e
    return vertices, _triangulated(vertices, polygons, path)


def _read_obj(data: bytes, path) -> tuple[np.ndarray, np.ndarray]:
    """OBJ geometry: ``v`` lines (x y z, an optional w or colour ignored) and ``f`` lines
    (1-based or negative, relative references; ``v/vt/vn`` forms), lines continued with a
    backslash; texture, normal, line, group and material records are ignored, so the
    surface keeps the file's vertex order and is not split by material."""
    text = re.sub(r"\\[ \t]*\r?\n", " ", _decode(data, "OBJ", path))
    vertices, polygons, short, n_bad = [], [], 0, 0
    for number, line in enumerate(text.splitlines(), 1):
        tokens = line.split("#", 1)[0].split()
        if not tokens or tokens[0] not in ("v", "f"):
            continue
        try:
            if tokens[0] == "v":
                vertices.append([float(t) for t in tokens[1:4]])
                if len(vertices[-1]) < 3:
                    raise ValueError("fewer than 3 coordinates")
                continue
            refs = [int(t.split("/", 1)[0]) for t in tokens[1:]]
        except ValueError as e:
            raise MeshParseError(path, f"malformed OBJ line {number} {line.strip()!r}: "
                                       f"{e}") from e
        n_bad += any(r == 0 or r > len(vertices) or r < -len(vertices) for r in refs)
        if len(refs) < 3:
            short += 1
            continue
        polygons.append(np.array([r - 1 if r > 0 else len(vertices) + r for r in refs],
                                 dtype=np.int64))
    if n_bad:
        raise FaceIndexError(path, f"{n_bad} faces reference vertices outside "
                                   f"1..{len(vertices)} (OBJ indices are 1-based, or negative "
                                   f"and relative to the vertices before the face)")
    if not polygons:
        raise NoTrianglesError(path, f"the file holds {len(vertices)} vertices and no faces "
                                     f"with 3 or more corners")
    if short:
        warnings.warn(f"{path}: skipped {short} face{'' if short == 1 else 's'} with fewer "
                      f"than 3 corners (lines, not surface)", MeshRepairWarning, stacklevel=3)
    points = np.array(vertices, dtype=np.float64).reshape(-1, 3)
    return points, _triangulated(points, polygons, path)


_READERS = {".ply": _read_ply, ".stl": _read_stl, ".obj": _read_obj, ".off": _read_off}


# --- shared reading helpers -------------------------------------------------------------


def _decode(data: bytes, fmt: str, path) -> str:
    """Text of an OBJ or OFF file; stray non-UTF-8 bytes (a Latin-1 comment) are replaced."""
    if b"\0" in data:
        raise MeshParseError(path, f"not a text {fmt} file (it holds NUL bytes)")
    return data.decode("utf-8-sig", errors="replace")


def _trimesh_load(data: bytes, file_type: str, path, **kwargs):
    import trimesh

    try:
        return trimesh.load(io.BytesIO(data), file_type=file_type, process=False, **kwargs)
    except Exception as e:  # trimesh and numpy raise many types on malformed input
        raise MeshParseError(path, f"cannot parse as {file_type.upper()}: "
                                   f"{type(e).__name__}: {e}") from e


def _to_arrays(loaded, path) -> tuple[np.ndarray, np.ndarray]:
    """Vertices and faces of a trimesh result; the meshes of a Scene are concatenated."""
    import trimesh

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


def _check_indices(polygons, n_vertices: int, path) -> None:
    """FaceIndexError when a face (a row of an (F, k) array, or an index array) names a
    vertex outside 0..n_vertices - 1."""
    if isinstance(polygons, np.ndarray):
        bad = int(((polygons < 0) | (polygons >= n_vertices)).any(axis=1).sum())
    else:
        bad = sum(bool(((p < 0) | (p >= n_vertices)).any()) for p in polygons)
    if bad:
        raise FaceIndexError(path, f"{bad} faces index vertices outside 0..{n_vertices - 1}")


def _triangulated(vertices: np.ndarray, polygons, path) -> np.ndarray:
    """Triangles of the file's faces (an (F, k) array or a list of index arrays): polygons
    of 4 or more corners triangulated (:func:`fowljax.data.polygons.triangulate_polygons`) with a
    warning that counts them; faces with fewer than 3 corners are refused. Triangles are
    returned as they are (:func:`fowljax.data.mesh.mesh_from_arrays` checks their indices)."""
    if isinstance(polygons, np.ndarray):
        corners = np.full(len(polygons), polygons.shape[1], dtype=np.int64)
    else:
        corners = np.array([len(p) for p in polygons], dtype=np.int64)
    if (corners < 3).any():
        sizes, counts = np.unique(corners[corners < 3], return_counts=True)
        detail = ", ".join(f"{n} face{'s have' if n != 1 else ' has'} {k} corner"
                           f"{'' if k == 1 else 's'}"
                           for k, n in zip(sizes.tolist(), counts.tolist()))
        raise NonTriangularFacesError(path, f"{detail} (of {len(corners)} faces): a face "
                                            f"needs 3 or more")
    if (corners == 3).all():
        return np.array(polygons, dtype=np.int64).reshape(-1, 3)
    _check_indices(polygons, len(vertices), path)
    triangles = triangulate_polygons(vertices, polygons)
    big = corners > 3
    sizes = f"{corners[big].min()}" if corners[big].min() == corners[big].max() else \
        f"{corners[big].min()}-{corners[big].max()}"
    warnings.warn(f"{path}: triangulated {int(big.sum())} polygon face"
                  f"{'' if big.sum() == 1 else 's'} of {sizes} corners into "
                  f"{int((corners[big] - 2).sum())} triangles", MeshRepairWarning, stacklevel=4)
    return triangles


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
