"""Range image files: the Stanford range-grid PLY, ``.conf`` pose files, and ``.npz``.

**Range-grid PLY** (the Stanford 3D Scanning Repository's scans, e.g. ``bun000.ply``): a
``vertex`` element (``x y z`` and optional ``intensity``/``confidence``) and a
``range_grid`` element of ``num_rows x num_cols`` cells (``obj_info num_cols`` /
``obj_info num_rows`` header lines), each a list of the vertex indices the pixel holds (0 or
1 here), cell ``r * num_cols + c`` for row r, column c. ASCII and binary (little and big
endian) are read and written. Other ``obj_info`` lines are kept in :attr:`RangeImage.info`
and written back.

**.conf** (Stanford's scan alignment file): ``camera tx ty tz qx qy qz qw`` and
``bmesh FILE tx ty tz qx qy qz qw`` lines. A ``bmesh`` line maps a scan point p to the world
frame as ``p_world = R(q)^T p + t`` with R(q) the rotation matrix of the unit quaternion
(qx, qy, qz, qw) (checked on the bunny: the placed scans lie ~0.1 mm from ``bun_zipper.ply``;
``data/README.md``), i.e. the sensor-to-world pose ``[R(q)^T, t; 0, 1]``. The ``camera`` line
is read with the same convention and otherwise ignored.

**.npz** (this project's compact form): the mask bit-packed, only the valid points stored
(float64), the pose, optional intensity and viewpoint, the name and header facts.

Every problem with a file raises :class:`RangeFileError` (a
:class:`fowljax.data.rangeimage.RangeImageError`) whose message starts with the file's path.
Writers are atomic (:func:`fowljax.io.files.write_bytes_atomic`).
"""

from __future__ import annotations

import io
import json
import os
import pathlib
import re
import zipfile
from typing import NamedTuple

import numpy as np

from ..data.rangeimage import RangeImage, RangeImageError, check_pose
from .files import write_bytes_atomic

__all__ = ["RangeFileError", "RangeFileNotFoundError", "Conf", "read_range_ply",
           "write_range_ply", "read_conf", "write_conf", "read_range_npz", "write_range_npz",
           "read_range_image", "write_range_image", "read_conf_views", "pose_from_bmesh",
           "bmesh_from_pose", "quaternion_matrix", "matrix_quaternion", "RANGE_SUFFIXES"]

RANGE_SUFFIXES = (".ply", ".npz")
_NPZ_VERSION = 1


class RangeFileError(RangeImageError):
    """A range image or pose file is missing, empty, truncated or malformed; the message
    starts with the file's path."""


class RangeFileNotFoundError(RangeFileError, FileNotFoundError):
    """The file does not exist or is not a regular file."""


# ----------------------------------------------------------------------------------------
# Quaternions and the .conf pose convention.


def quaternion_matrix(q) -> np.ndarray:
    """Rotation matrix (3, 3) of the unit quaternion ``q = (qx, qy, qz, qw)`` (normalised
    here), rotating vectors actively: ``R v`` = q v q*."""
    x, y, z, w = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def matrix_quaternion(r) -> np.ndarray:
    """Unit quaternion (qx, qy, qz, qw), qw >= 0, of a rotation matrix (Shepperd's method:
    the largest of the four diagonal combinations avoids cancellation)."""
    r = np.asarray(r, dtype=np.float64)
    tr = np.trace(r)
    k = int(np.argmax([r[0, 0], r[1, 1], r[2, 2], tr]))
    if k == 3:
        s = 2.0 * np.sqrt(1.0 + tr)
        q = [(r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s, s / 4]
    elif k == 0:
        s = 2.0 * np.sqrt(1.0 + r[0, 0] - r[1, 1] - r[2, 2])
        q = [s / 4, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s, (r[2, 1] - r[1, 2]) / s]
    elif k == 1:
        s = 2.0 * np.sqrt(1.0 - r[0, 0] + r[1, 1] - r[2, 2])
        q = [(r[0, 1] + r[1, 0]) / s, s / 4, (r[1, 2] + r[2, 1]) / s, (r[0, 2] - r[2, 0]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 - r[0, 0] - r[1, 1] + r[2, 2])
        q = [(r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, s / 4, (r[1, 0] - r[0, 1]) / s]
    q = np.asarray(q) / np.linalg.norm(q)
    return -q if q[3] < 0 else q


def pose_from_bmesh(t, q) -> np.ndarray:
    """Sensor-to-world pose (4, 4) of a ``bmesh`` line: ``[R(q)^T, t; 0, 1]``."""
    pose = np.eye(4)
    pose[:3, :3] = quaternion_matrix(q).T
    pose[:3, 3] = np.asarray(t, dtype=np.float64)
    return pose


def bmesh_from_pose(pose) -> tuple[np.ndarray, np.ndarray]:
    """``(t, q)`` of a ``bmesh`` line for a sensor-to-world pose (inverse of
    :func:`pose_from_bmesh`); qw >= 0."""
    pose = np.asarray(pose, dtype=np.float64)
    return pose[:3, 3].copy(), matrix_quaternion(pose[:3, :3].T)


class Conf(NamedTuple):
    """A ``.conf`` file: ``names`` of the scans (as written on the ``bmesh`` lines), their
    sensor-to-world ``poses`` (k, 4, 4), and the ``camera`` pose (4, 4) or None."""

    names: list
    poses: np.ndarray
    camera: np.ndarray | None


def _read_bytes(path, what: str) -> bytes:
    p = pathlib.Path(path)
    if not p.is_file():
        problem = "is a directory" if p.is_dir() else "no such file"
        raise RangeFileNotFoundError(p, f"{what}: {problem}")
    try:
        data = p.read_bytes()
    except OSError as e:
        raise RangeFileNotFoundError(p, f"{what}: cannot be read: {e.strerror}") from e
    if not data:
        raise RangeFileError(p, f"{what}: the file is empty (0 bytes)")
    return data


def _floats(words, path, lineno: int, n: int) -> np.ndarray:
    if len(words) != n:
        raise RangeFileError(path, f"line {lineno}: expected {n} numbers, got {len(words)}")
    try:
        v = np.array([float(w) for w in words])
    except ValueError:
        raise RangeFileError(path, f"line {lineno}: not a number in {' '.join(words)!r}") \
            from None
    if not np.isfinite(v).all():
        raise RangeFileError(path, f"line {lineno}: non-finite number")
    return v


def _quaternion(v, path, lineno) -> np.ndarray:
    q = v[3:7]
    norm = np.linalg.norm(q)
    if abs(norm - 1.0) > 1e-3:
        raise RangeFileError(path, f"line {lineno}: quaternion {q.tolist()} is not a unit "
                                   f"quaternion (|q| = {norm:.6g})")
    return q


def read_conf(path: str | os.PathLike) -> Conf:
    """Read a ``.conf`` file (``camera`` and ``bmesh`` lines; blank and ``#`` lines
    skipped). Raises :class:`RangeFileError` naming the file and line for unknown keywords,
    wrong number counts, non-unit quaternions, duplicate scans, or no ``bmesh`` line."""
    p = pathlib.Path(path)
    text = _read_bytes(p, "pose file")
    try:
        lines = text.decode("utf-8").splitlines()
    except UnicodeDecodeError:
        raise RangeFileError(p, "pose file is not text") from None
    names, poses, camera = [], [], None
    for lineno, line in enumerate(lines, 1):
        words = line.split("#", 1)[0].split()
        if not words:
            continue
        key = words[0]
        if key == "camera":
            v = _floats(words[1:], p, lineno, 7)
            camera = pose_from_bmesh(v[:3], _quaternion(v, p, lineno))
        elif key == "bmesh":
            if len(words) < 2:
                raise RangeFileError(p, f"line {lineno}: bmesh line without a file name")
            v = _floats(words[2:], p, lineno, 7)
            if words[1] in names:
                raise RangeFileError(p, f"line {lineno}: scan {words[1]!r} listed twice")
            names.append(words[1])
            poses.append(pose_from_bmesh(v[:3], _quaternion(v, p, lineno)))
        else:
            raise RangeFileError(p, f"line {lineno}: unknown keyword {key!r} "
                                    f"(expected 'camera' or 'bmesh')")
    if not names:
        raise RangeFileError(p, "pose file has no 'bmesh' line")
    return Conf(names, np.stack(poses), camera)


def write_conf(path: str | os.PathLike, names, poses, *, camera=None) -> None:
    """Write a ``.conf`` file: an optional ``camera`` line, then one ``bmesh`` line per scan
    (``poses`` (k, 4, 4) sensor-to-world, :func:`bmesh_from_pose`), 9 significant digits
    (ample for metres or millimetres), atomically."""
    poses = np.asarray(poses, dtype=np.float64)
    names = [str(n) for n in names]
    if poses.ndim != 3 or poses.shape[1:] != (4, 4) or len(names) != len(poses):
        raise ValueError(f"need one (4, 4) pose per name: {len(names)} names, "
                         f"poses {poses.shape}")
    bad = [n for n in names if not n or any(ch.isspace() for ch in n)]
    if bad:
        raise ValueError(f"scan names must be non-empty without spaces, got {bad}")
    if len(set(names)) != len(names):
        raise ValueError("scan names must be distinct")
    out = []
    if camera is not None:
        t, q = bmesh_from_pose(check_pose(camera, what="camera pose"))
        out.append("camera " + " ".join(f"{x:.9g}" for x in (*t, *q)))
    for name, pose in zip(names, poses):
        t, q = bmesh_from_pose(check_pose(pose, what=f"pose of {name}"))
        out.append(f"bmesh {name} " + " ".join(f"{x:.9g}" for x in (*t, *q)))
    write_bytes_atomic(path, ("\n".join(out) + "\n").encode("utf-8"))


# ----------------------------------------------------------------------------------------
# Range-grid PLY.

_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
    "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}
_FORMATS = {"ascii": None, "binary_little_endian": "<", "binary_big_endian": ">"}


class _Element(NamedTuple):
    name: str
    count: int
    props: list  # (name, type) or (name, (count_type, item_type)) for lists


def _parse_header(data: bytes, path):
    if not data.startswith(b"ply"):
        raise RangeFileError(path, "not a PLY file (no 'ply' magic line)")
    m = re.search(rb"end_header[ \t]*\r?\n", data)
    if m is None:
        raise RangeFileError(path, "PLY header has no 'end_header' line (truncated?)")
    try:
        header = data[:m.start()].decode("ascii")
    except UnicodeDecodeError:
        raise RangeFileError(path, "PLY header is not ASCII") from None
    fmt, info, elements = None, [], []
    for lineno, line in enumerate(header.splitlines()[1:], 2):
        w = line.split()
        if not w or w[0] == "comment":
            continue
        try:
            if w[0] == "format":
                fmt = w[1]
                if fmt not in _FORMATS:
                    raise RangeFileError(path, f"header line {lineno}: unknown PLY format "
                                               f"{fmt!r}")
            elif w[0] == "obj_info":
                info.append((w[1], " ".join(w[2:])))
            elif w[0] == "element":
                elements.append(_Element(w[1], int(w[2]), []))
            elif w[0] == "property":
                if not elements:
                    raise RangeFileError(path, f"header line {lineno}: property before any "
                                               f"element")
                if w[1] == "list":
                    ptype = (_PLY_TYPES[w[2]], _PLY_TYPES[w[3]])
                    elements[-1].props.append((w[4], ptype))
                else:
                    elements[-1].props.append((w[2], _PLY_TYPES[w[1]]))
            else:
                raise RangeFileError(path, f"header line {lineno}: unknown keyword {w[0]!r}")
        except (IndexError, ValueError, KeyError):
            raise RangeFileError(path, f"header line {lineno}: cannot parse {line!r}") \
                from None
    if fmt is None:
        raise RangeFileError(path, "PLY header has no 'format' line")
    return fmt, info, elements, m.end()


def _grid_size(info, path) -> tuple[int, int]:
    facts = dict(info)
    try:
        return int(facts["num_rows"]), int(facts["num_cols"])
    except KeyError as e:
        raise RangeFileError(path, f"range-grid PLY lacks 'obj_info {e.args[0]}'") from None
    except ValueError:
        raise RangeFileError(path, "obj_info num_rows/num_cols is not an integer") from None


def _ascii_body(body: bytes, vertex: _Element, n_cells: int, path):
    """Vertex table (n, k) float64 and (cell, vertex) pairs from an ASCII body: one element
    per line; token counts per line found with array operations, not a loop."""
    lines = body.split(b"\n")
    need = vertex.count + n_cells
    tail = lines[need:]
    if len(lines) < need:
        raise RangeFileError(path, f"PLY body has {len([x for x in lines if x.strip()])} "
                                   f"lines, the header promises {vertex.count} vertices and "
                                   f"{n_cells} range_grid cells (truncated?)")
    if any(t.strip() for t in tail):
        raise RangeFileError(path, f"PLY body has data after the {need} promised lines")
    k = len(vertex.props)
    vtext = b" ".join(lines[:vertex.count])
    verts = np.array(vtext.split(), dtype=np.float64) if vertex.count else np.zeros(0)
    if verts.size != vertex.count * k:
        raise RangeFileError(path, f"vertex lines hold {verts.size} numbers, expected "
                                   f"{vertex.count} x {k} (truncated or malformed)")
    gtext = b"\n".join(lines[vertex.count:need])
    raw = np.frombuffer(gtext, dtype=np.uint8)
    space = (raw == 32) | (raw == 9) | (raw == 13) | (raw == 10)
    start = ~space & np.concatenate([[True], space[:-1]])
    line_of = np.cumsum(raw == 10)
    per_line = np.bincount(line_of[start], minlength=n_cells)
    try:
        tokens = np.array(gtext.split(), dtype=np.int64)
    except ValueError:
        raise RangeFileError(path, "range_grid lines hold a non-integer") from None
    if len(per_line) != n_cells or (per_line < 1).any():
        raise RangeFileError(path, "range_grid has an empty line (truncated or malformed)")
    first = np.cumsum(per_line) - per_line
    counts = tokens[first]
    bad = counts != per_line - 1
    if bad.any():
        cell = int(np.flatnonzero(bad)[0])
        raise RangeFileError(path, f"range_grid cell {cell}: list length {counts[cell]} but "
                                   f"{per_line[cell] - 1} indices")
    is_index = np.ones(len(tokens), dtype=bool)
    is_index[first] = False
    cells = np.repeat(np.arange(n_cells), counts)
    return verts.reshape(vertex.count, k), counts, cells, tokens[is_index]


def _binary_body(body: bytes, vertex: _Element, grid: _Element, order: str, path):
    vdtype = np.dtype([(n, order + t) for n, t in vertex.props])
    nbytes = vdtype.itemsize * vertex.count
    if len(body) < nbytes:
        raise RangeFileError(path, f"binary PLY has {len(body)} body bytes, the vertices "
                                   f"alone need {nbytes} (truncated?)")
    table = np.frombuffer(body, dtype=vdtype, count=vertex.count)
    verts = np.stack([table[n].astype(np.float64) for n, _ in vertex.props], axis=1) \
        if vertex.count else np.zeros((0, len(vertex.props)))
    ctype, itype = (np.dtype(order + t) for t in grid.props[0][1])
    raw = body[nbytes:]
    counts = [0] * grid.count
    offsets = [0] * grid.count
    pos, csize, isize = 0, ctype.itemsize, itype.itemsize
    big = "big" if order == ">" else "little"
    signed = ctype.kind == "i"
    size = len(raw)
    for cell in range(grid.count):  # variable-length records: a sequential walk
        if pos + csize > size:
            raise RangeFileError(path, f"binary range_grid ends at cell {cell} of "
                                       f"{grid.count} (truncated?)")
        n = raw[pos] if csize == 1 and not signed else int.from_bytes(
            raw[pos:pos + csize], big, signed=signed)
        if n < 0:
            raise RangeFileError(path, f"range_grid cell {cell} has a negative list length")
        counts[cell] = n
        offsets[cell] = pos + csize
        pos += csize + n * isize
    counts = np.asarray(counts, dtype=np.int64)
    if pos > len(raw):
        raise RangeFileError(path, "binary range_grid is truncated in its last cells")
    if pos < len(raw):
        raise RangeFileError(path, f"binary PLY has {len(raw) - pos} bytes after the "
                                   f"range_grid")
    cells = np.repeat(np.arange(grid.count), counts)
    full = np.frombuffer(raw, np.uint8, pos)
    starts = np.asarray(offsets)[cells] + (np.arange(len(cells))
                                           - np.repeat(np.cumsum(counts) - counts, counts)) * isize
    idx_bytes = full[starts[:, None] + np.arange(isize)].reshape(-1)
    index = np.frombuffer(idx_bytes.tobytes(), itype).astype(np.int64)
    return verts, counts, cells, index


def read_range_ply(path: str | os.PathLike, *, pose=None) -> RangeImage:
    """Read a Stanford range-grid PLY (ASCII or binary) as a :class:`RangeImage` named
    after the file (``bun000.ply``), with ``pose`` (default identity) and the perspective
    ``viewpoint`` of an ``obj_info viewpoint x y z`` line (fowljax's scanner writes one), else
    the Cyberware's orthographic (-z) sensor model. Raises :class:`RangeFileError` (file
    named) for a missing, empty, truncated or malformed file, a missing ``range_grid`` or
    grid size, grid indices out of range, cells with more than one vertex, non-finite
    coordinates, or a viewpoint that is not three numbers."""
    p = pathlib.Path(path)
    data = _read_bytes(p, "range image")
    fmt, info, elements, offset = _parse_header(data, p)
    byname = {e.name: e for e in elements}
    if "vertex" not in byname or "range_grid" not in byname:
        raise RangeFileError(p, "not a range-grid PLY: needs 'vertex' and 'range_grid' "
                                "elements (a mesh? use fowljax.io.load_mesh)")
    if [e.name for e in elements] != ["vertex", "range_grid"]:
        raise RangeFileError(p, f"unsupported elements {[e.name for e in elements]}; "
                                f"expected vertex, range_grid")
    vertex, grid = byname["vertex"], byname["range_grid"]
    names = [n for n, _ in vertex.props]
    if any(isinstance(t, tuple) for _, t in vertex.props) or names[:3] != ["x", "y", "z"]:
        raise RangeFileError(p, f"vertex properties must start with x y z and be scalars, "
                                f"got {names}")
    if len(grid.props) != 1 or not isinstance(grid.props[0][1], tuple):
        raise RangeFileError(p, "range_grid must have one list property (vertex_indices)")
    rows, cols = _grid_size(info, p)
    if rows * cols != grid.count:
        raise RangeFileError(p, f"range_grid has {grid.count} cells but num_rows x num_cols "
                                f"= {rows} x {cols} = {rows * cols}")
    body = data[offset:]
    if fmt == "ascii":
        verts, counts, cells, index = _ascii_body(body, vertex, grid.count, p)
    else:
        verts, counts, cells, index = _binary_body(body, vertex, grid, _FORMATS[fmt], p)
    if (counts > 1).any():
        raise RangeFileError(p, f"{int((counts > 1).sum())} range_grid cells hold several "
                                f"vertices; a range image holds one point per pixel")
    if index.size and (index.min() < 0 or index.max() >= vertex.count):
        raise RangeFileError(p, f"range_grid indices range {index.min()}..{index.max()}, "
                                f"outside 0..{vertex.count - 1}")
    if not np.isfinite(verts).all():
        raise RangeFileError(p, "vertex coordinates include NaN or infinity")
    points = np.zeros((rows * cols, 3))
    points[cells] = verts[index, :3]
    mask = np.zeros(rows * cols, dtype=bool)
    mask[cells] = True
    intensity = None
    if "intensity" in names:
        intensity = np.zeros(rows * cols)
        intensity[cells] = verts[index, names.index("intensity")]
        intensity = intensity.reshape(rows, cols)
    keep = tuple((k, v) for k, v in info if k not in ("num_rows", "num_cols"))
    viewpoint = None
    fact = dict(keep).get("viewpoint")
    if fact is not None:
        try:
            viewpoint = np.array([float(x) for x in fact.split()])
        except ValueError:
            viewpoint = None
        if viewpoint is None or viewpoint.shape != (3,) or not np.isfinite(viewpoint).all():
            raise RangeFileError(p, f"obj_info viewpoint {fact!r} is not three numbers")
    try:
        return RangeImage(points.reshape(rows, cols, 3), mask.reshape(rows, cols),
                          np.eye(4) if pose is None else pose, intensity, p.name, viewpoint,
                          keep)
    except RangeImageError as e:
        raise RangeFileError(p, e.problem) from None


def write_range_ply(path: str | os.PathLike, image: RangeImage, *, fmt: str = "ascii",
                    precision: str = "float") -> None:
    """Write ``image`` as a Stanford range-grid PLY: valid points in row-major pixel order
    (``x y z`` [``intensity``]), one ``range_grid`` list per pixel, ``obj_info num_cols`` /
    ``num_rows`` and the image's other ``info`` facts. ``fmt``: ``"ascii"``,
    ``"binary_little_endian"`` or ``"binary_big_endian"``; ``precision``: ``"float"``
    (float32 in binary, 9 significant digits in ASCII, as Stanford's tools write) or
    ``"double"`` (lossless). The pose is not part of the format (see :func:`write_conf`)."""
    if fmt not in _FORMATS:
        raise ValueError(f"fmt must be one of {list(_FORMATS)}, got {fmt!r}")
    if precision not in ("float", "double"):
        raise ValueError(f"precision must be 'float' or 'double', got {precision!r}")
    rows, cols = image.shape
    pts = image.sensor_points()
    cols_out = [pts]
    props = ["x", "y", "z"]
    if image.intensity is not None:
        cols_out.append(image.intensity[image.mask][:, None])
        props.append("intensity")
    table = np.concatenate(cols_out, axis=1)
    n = len(table)
    head = ["ply", f"format {fmt} 1.0"]
    head += [f"obj_info {k} {v}".rstrip() for k, v in image.info]
    head += [f"obj_info num_cols {cols}", f"obj_info num_rows {rows}", f"element vertex {n}"]
    head += [f"property {precision} {name}" for name in props]
    head += [f"element range_grid {rows * cols}", "property list uchar int vertex_indices",
             "end_header"]
    header = ("\n".join(head) + "\n").encode("ascii")
    flat = image.mask.reshape(-1)
    idx = np.cumsum(flat) - 1
    if fmt == "ascii":
        digits = "%.9g" if precision == "float" else "%.17g"
        buf = io.BytesIO()
        np.savetxt(buf, table, fmt=digits, delimiter=" ")
        grid = np.where(flat, np.char.add("1 ", idx.astype(str)), "0")
        payload = header + buf.getvalue() + ("\n".join(grid.tolist()) + "\n").encode("ascii")
    else:
        order = _FORMATS[fmt]
        ftype = order + ("f4" if precision == "float" else "f8")
        body = table.astype(ftype).tobytes()
        # Each cell: uchar count, then the int32 index when valid.
        sizes = np.where(flat, 5, 1)
        out = np.zeros(int(sizes.sum()), dtype=np.uint8)
        at = np.cumsum(sizes) - sizes
        out[at] = flat.astype(np.uint8)
        ib = np.asarray(idx[flat], dtype=order + "i4").view(np.uint8).reshape(-1, 4)
        out[at[flat][:, None] + 1 + np.arange(4)] = ib
        payload = header + body + out.tobytes()
    write_bytes_atomic(path, payload)


# ----------------------------------------------------------------------------------------
# Compact .npz.


def write_range_npz(path: str | os.PathLike, image: RangeImage) -> None:
    """Write ``image`` as compressed ``.npz``: ``shape``, ``mask_bits`` (packed),
    ``points`` (n, 3) float64 valid points, ``pose``, optional ``intensity`` (n,) and
    ``viewpoint``, ``name``, ``info`` (JSON), ``format_version``; atomically."""
    arrays = dict(format_version=_NPZ_VERSION, shape=np.array(image.shape, dtype=np.int64),
                  mask_bits=np.packbits(image.mask.reshape(-1)), points=image.sensor_points(),
                  pose=image.pose, name=np.array(image.name),
                  info=np.array(json.dumps([list(x) for x in image.info])))
    if image.intensity is not None:
        arrays["intensity"] = image.intensity[image.mask]
    if image.viewpoint is not None:
        arrays["viewpoint"] = image.viewpoint
    buffer = io.BytesIO()
    np.savez_compressed(buffer, **arrays)
    write_bytes_atomic(path, buffer.getvalue())


def read_range_npz(path: str | os.PathLike) -> RangeImage:
    """Read a range image written by :func:`write_range_npz`; :class:`RangeFileError`
    (file named) for a missing, unreadable or inconsistent file."""
    p = pathlib.Path(path)
    _read_bytes(p, "range image")
    try:
        with np.load(p, allow_pickle=False) as data:
            z = {k: data[k] for k in data.files}
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as exc:
        raise RangeFileError(p, f"not a readable .npz range image: {exc}") from None
    missing = [k for k in ("format_version", "shape", "mask_bits", "points", "pose", "name",
                           "info") if k not in z]
    if missing:
        raise RangeFileError(p, f".npz range image lacks {', '.join(missing)}")
    if int(z["format_version"]) != _NPZ_VERSION:
        raise RangeFileError(p, f".npz range image version {int(z['format_version'])}, this "
                                f"fowljax reads {_NPZ_VERSION}")
    rows, cols = (int(x) for x in z["shape"])
    mask = np.unpackbits(z["mask_bits"], count=rows * cols).astype(bool) \
        if z["mask_bits"].size * 8 >= rows * cols else None
    pts = z["points"]
    if mask is None or pts.shape != (int(mask.sum()), 3):
        raise RangeFileError(p, f".npz range image: points {pts.shape} do not match the mask")
    points = np.zeros((rows * cols, 3))
    points[mask] = pts
    intensity = None
    if "intensity" in z:
        if z["intensity"].shape != (len(pts),):
            raise RangeFileError(p, ".npz range image: intensity does not match the mask")
        intensity = np.zeros(rows * cols)
        intensity[mask] = z["intensity"]
        intensity = intensity.reshape(rows, cols)
    try:
        info = tuple(tuple(x) for x in json.loads(str(z["info"])))
        return RangeImage(points.reshape(rows, cols, 3), mask.reshape(rows, cols), z["pose"],
                          intensity, str(z["name"]), z.get("viewpoint"), info)
    except RangeImageError as e:
        raise RangeFileError(p, e.problem) from None
    except (ValueError, TypeError) as e:
        raise RangeFileError(p, f".npz range image is inconsistent: {e}") from None


# ----------------------------------------------------------------------------------------
# Dispatch and folders.


def read_range_image(path: str | os.PathLike, *, pose=None) -> RangeImage:
    """Read a ``.ply`` (range grid) or ``.npz`` range image; ``pose`` replaces the stored
    one when given."""
    p = pathlib.Path(path)
    suffix = p.suffix.lower()
    if suffix == ".ply":
        return read_range_ply(p, pose=pose)
    if suffix == ".npz":
        image = read_range_npz(p)
        return image if pose is None else image.with_pose(pose)
    raise RangeFileError(p, f"unsupported range image format {p.suffix or '(no suffix)'!r}; "
                            f"supported: {', '.join(RANGE_SUFFIXES)}")


def write_range_image(path: str | os.PathLike, image: RangeImage, **kwargs) -> None:
    """Write a range image as ``.ply`` (:func:`write_range_ply`, ``kwargs`` passed on) or
    ``.npz`` (:func:`write_range_npz`), by suffix."""
    suffix = pathlib.Path(path).suffix.lower()
    if suffix == ".ply":
        write_range_ply(path, image, **kwargs)
    elif suffix == ".npz":
        write_range_npz(path, image)
    else:
        raise ValueError(f"{path}: range images are written as {', '.join(RANGE_SUFFIXES)}")


def read_conf_views(conf_path: str | os.PathLike,
                    directory: str | os.PathLike | None = None) -> list[RangeImage]:
    """Every scan a ``.conf`` lists, read from ``directory`` (default: the conf's folder)
    and placed at its pose, in the file's order."""
    conf = read_conf(conf_path)
    folder = pathlib.Path(conf_path).parent if directory is None else pathlib.Path(directory)
    return [read_range_image(folder / name, pose=pose)
            for name, pose in zip(conf.names, conf.poses)]

