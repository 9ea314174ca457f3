"""Tests of fowljax.io.meshfile on the real meshes in the shared data folder.

Every bad-input file is built from a real mesh in ``tmp_path``; references come from trimesh
or from the file contents, not from the code under test.
"""

from __future__ import annotations

import re
import struct
import types

import numpy as np
import pytest
import trimesh

from fowljax import Mesh, mesh_info
from fowljax.errors import (
    EmptyMeshFileError,
    FaceIndexError,
    MeshFileNotFoundError,
    MeshParseError,
    MeshRepairWarning,
    NonFiniteVertexError,
    NonTriangularFacesError,
    NoTrianglesError,
    UnsupportedMeshFormatError,
)
from fowljax.config import data_dir
from fowljax.io import MESH_SUFFIXES, load_mesh, save_mesh

DATA = data_dir()  # collection-time file lists; tests get it from the data_dir fixture
FINCH = sorted(p.name for p in (DATA / "finch-skulls").glob("*.stl"))
MESHES = sorted(p.name for p in (DATA / "meshes").glob("*") if p.suffix in MESH_SUFFIXES)


@pytest.fixture(scope="module")
def real(data_dir):
    """A real finch STL (bytes and loaded mesh) and the text of a real OFF and OBJ."""
    stl = data_dir / "finch-skulls" / "C.PallidusA.stl"
    return types.SimpleNamespace(
        stl_bytes=stl.read_bytes(), mesh=load_mesh(stl),
        off_text=(data_dir / "meshes" / "libigl_bunny.off").read_text(),
        obj_text=(data_dir / "meshes" / "os_goathead.obj").read_text())


def _ply_text(vertices, faces, n_vertices=None, n_faces=None) -> str:
    """ASCII PLY; ``faces`` may mix corner counts, the header counts may lie."""
    head = ["ply", "format ascii 1.0",
            f"element vertex {len(vertices) if n_vertices is None else n_vertices}",
            "property double x", "property double y", "property double z",
            f"element face {len(faces) if n_faces is None else n_faces}",
            "property list uchar int vertex_indices", "end_header"]
    rows = [" ".join(repr(float(x)) for x in v) for v in vertices]
    rows += [" ".join(str(int(i)) for i in (len(f), *f)) for f in faces]
    return "\n".join(head + rows) + "\n"


def _off_text(vertices, faces) -> str:
    rows = [" ".join(repr(float(x)) for x in v) for v in vertices]
    rows += [" ".join(str(int(i)) for i in (len(f), *f)) for f in faces]
    return "\n".join(["OFF", f"{len(vertices)} {len(faces)} 0", *rows]) + "\n"


def _binary_ply(vertices, faces) -> bytes:
    """Binary PLY with ``faces`` (F, k) of k corners each."""
    faces = np.asarray(faces)
    head = (f"ply\nformat binary_little_endian 1.0\nelement vertex {len(vertices)}\n"
            "property double x\nproperty double y\nproperty double z\n"
            f"element face {len(faces)}\nproperty list uchar int vertex_indices\nend_header\n")
    rec = np.zeros(len(faces), dtype=[("n", "u1"), ("i", "<i4", (faces.shape[1],))])
    rec["n"], rec["i"] = faces.shape[1], faces
    return head.encode() + np.asarray(vertices, "<f8").tobytes() + rec.tobytes()


def _replace_first_face(text: str, prefix: str, new_line: str) -> str:
    lines = text.splitlines()
    i = next(k for k, line in enumerate(lines) if line.startswith(prefix))
    return "\n".join(lines[:i] + [new_line] + lines[i + 1:]) + "\n"


# --- real data loads with the right topology ---------------------------------------------


def test_data_folders_hold_the_expected_meshes(data_dir):
    # the data README says 60 finch meshes; the folder holds 58 STL files (its 60 entries
    # include LICENSE_code_Apache2 and SOURCE-README.md)
    assert len(list((data_dir / "finch-skulls").glob("*.stl"))) == 58
    assert {"libigl_bunny.off", "libigl_decimated-max.obj", "os_goathead.obj",
            "os_skull_low_resolution.obj"} <= {p.name for p in (data_dir / "meshes").iterdir()}


@pytest.mark.parametrize("rel", [f"finch-skulls/{n}" for n in FINCH]
                         + [f"meshes/{n}" for n in MESHES] or ["<no data>"])
def test_real_mesh_topology(data_dir, rel):
    path = data_dir / rel
    mesh = load_mesh(path)
    assert mesh.vertices.dtype == np.float64 and mesh.vertices.shape[1] == 3
    assert mesh.triangles.dtype == np.int64 and mesh.triangles.shape[1] == 3
    info = mesh_info(mesh)
    if path.suffix == ".obj":
        ref = trimesh.load(path, process=False, maintain_order=True)
    else:  # trimesh merges the vertices of STL and OFF when it processes
        ref = trimesh.load(path)
    assert info.n_triangles == len(ref.faces)
    assert info.euler_characteristic == ref.euler_number
    assert info.watertight == ref.is_watertight
    if ref.is_watertight:
        # Reference genus, counted directly: a vertex contributes one "fan" per group of its
        # faces joined by edges through it (two or more at a pinch vertex, as in
        # C2.OlivaceaB); pulled apart at pinches, a closed surface of C pieces has
        # genus C - (fans - E + F) / 2.
        pieces = ref.split(only_watertight=False)
        fans = _reference_fans(ref.faces)
        assert info.n_components == len(pieces)
        assert info.n_pinch_vertices == fans - len(ref.vertices)
        assert info.genus == len(pieces) - (fans - len(ref.edges_unique) + len(ref.faces)) // 2


def _reference_fans(faces) -> int:
    """Fans of faces around each vertex, by a plain search (independent of fowljax)."""
    around: dict[int, list[int]] = {}
    for f, tri in enumerate(faces.tolist()):
        for v in tri:
            around.setdefault(v, []).append(f)
    total = 0
    for v, incident in around.items():
        unseen, groups = set(incident), 0
        while unseen:
            groups += 1
            stack = [unseen.pop()]
            while stack:
                edge_ends = set(faces[stack.pop()].tolist()) - {v}
                linked = [g for g in unseen if len(edge_ends & set(faces[g].tolist())) > 0]
                unseen.difference_update(linked)
                stack.extend(linked)
        total += groups
    return total


def test_obj_keeps_file_vertices(data_dir):
    path = data_dir / "meshes" / "os_skull_low_resolution.obj"
    n_v_lines = sum(1 for line in path.read_text().splitlines() if line.startswith("v "))
    info = mesh_info(load_mesh(path))
    assert (info.n_vertices, info.euler_characteristic) == (n_v_lines, -2) == (5154, -2)


def test_suffix_is_case_insensitive(real, tmp_path):
    path = tmp_path / "SKULL.STL"
    path.write_bytes(real.stl_bytes)
    assert np.array_equal(load_mesh(path).vertices, real.mesh.vertices)


def test_ascii_stl_matches_binary_and_solids_are_concatenated(real, tmp_path):
    v, f = real.mesh.vertices, real.mesh.triangles

    def solid(name, faces):
        facets = "".join("facet normal 0 0 0\nouter loop\n"
                         + "".join(f"vertex {' '.join(repr(float(x)) for x in v[i])}\n"
                                   for i in tri) + "endloop\nendfacet\n" for tri in faces)
        return f"solid {name}\n{facets}endsolid {name}\n"

    path = tmp_path / "two_solids.stl"
    path.write_text(solid("front", f[:1000]) + solid("back", f[1000:]))
    loaded = load_mesh(path)
    assert loaded.n_triangles == len(f)
    assert np.array_equal(np.unique(loaded.vertices, axis=0), np.unique(v, axis=0))
    assert mesh_info(loaded).euler_characteristic == mesh_info(real.mesh).euler_characteristic


def test_obj_material_groups_do_not_split_the_surface(real, tmp_path):
    lines = real.obj_text.splitlines()
    faces = [i for i, line in enumerate(lines) if line.startswith("f ")]
    lines.insert(faces[len(faces) // 2], "usemtl bone")
    lines.insert(faces[0], "usemtl skin")
    plain, grouped = tmp_path / "plain.obj", tmp_path / "grouped.obj"
    plain.write_text(real.obj_text)
    grouped.write_text("\n".join(["mtllib missing.mtl", *lines]) + "\n")
    a, b = load_mesh(plain), load_mesh(grouped)
    assert np.array_equal(a.vertices, b.vertices) and np.array_equal(a.triangles, b.triangles)


# --- bad input: each gives its typed error, naming the file -------------------------------


def _quad_rows(mesh, n):
    """The first ``n`` faces of a real mesh as quads (fourth corner from the next face)."""
    f = mesh.triangles
    return [list(f[i]) + [f[i + 1][2]] for i in range(n)] + [list(t) for t in f[n:]]


def _nan_vertices(mesh):
    v = mesh.vertices.copy()
    v[7, 1] = np.nan
    return v


def _stl_with_nan(real):
    data = bytearray(real.stl_bytes)
    data[84 + 12:84 + 16] = struct.pack("<f", float("nan"))  # first vertex's x, face 0
    return bytes(data)


def _stl_without_triangles(real):
    return real.stl_bytes[:80] + struct.pack("<I", 0)


def _ascii_stl_cut(real):
    v, f = real.mesh.vertices, real.mesh.triangles
    text = "solid cut\n" + "".join(
        "facet normal 0 0 0\nouter loop\n" + "".join(f"vertex {v[i][0]} {v[i][1]} {v[i][2]}\n"
                                                    for i in t) + "endloop\nendfacet\n"
        for t in f[:20])
    return text[: len(text) - 40]


BAD_FILES = {
    # name: (file name, builder(real) -> bytes or str, error class, message fragment)
    "stl_half": ("half.stl", lambda r: r.stl_bytes[: len(r.stl_bytes) // 2],
                 MeshParseError, "header promises"),
    "stl_last_triangle_lost": ("cut.stl", lambda r: r.stl_bytes[:-50], MeshParseError,
                               "header promises"),
    "stl_header_only_part": ("stub.stl", lambda r: r.stl_bytes[:40], MeshParseError,
                             "shorter than a binary STL header"),
    "stl_ascii_truncated": ("cut_ascii.stl", _ascii_stl_cut, MeshParseError, "truncated"),
    "stl_garbage": ("garbage.stl", lambda r: np.random.default_rng(0).bytes(3000),
                    MeshParseError, "STL"),
    "ply_garbage": ("garbage.ply", lambda r: np.random.default_rng(1).bytes(3000),
                    MeshParseError, "PLY"),
    "obj_garbage": ("garbage.obj", lambda r: np.random.default_rng(2).bytes(3000),
                    MeshParseError, "not a text"),
    "off_garbage": ("garbage.off", lambda r: np.random.default_rng(3).bytes(3000),
                    MeshParseError, "not a text"),
    "ply_faces_missing": ("short_faces.ply", lambda r: _ply_text(
        r.mesh.vertices, r.mesh.triangles[:-10], n_faces=r.mesh.n_triangles),
        MeshParseError, "'face' elements"),
    "ply_vertices_missing": ("short_vertices.ply", lambda r: _ply_text(
        r.mesh.vertices, r.mesh.triangles, n_vertices=r.mesh.n_vertices + 5),
        MeshParseError, "truncated"),
    "ply_binary_truncated": ("cut_binary.ply", lambda r: _binary_ply(
        r.mesh.vertices, r.mesh.triangles)[:-9], MeshParseError, "unexpected length"),
    "off_too_few_lines": ("short.off", lambda r: "\n".join(r.off_text.splitlines()[:-25]),
                          MeshParseError, "data lines follow"),
    "off_header_only": ("header.off", lambda r: "OFF\n", MeshParseError, "count line"),
    "stl_nan": ("nan.stl", _stl_with_nan, NonFiniteVertexError, "NaN"),
    "ply_nan": ("nan.ply", lambda r: _ply_text(_nan_vertices(r.mesh), r.mesh.triangles),
                NonFiniteVertexError, "NaN"),
    "off_nan": ("nan.off", lambda r: _off_text(_nan_vertices(r.mesh), r.mesh.triangles),
                NonFiniteVertexError, "NaN"),
    "ply_index_out_of_range": ("oob.ply", lambda r: _ply_text(
        r.mesh.vertices, np.vstack([r.mesh.triangles, [[0, 1, r.mesh.n_vertices + 10]]])),
        FaceIndexError, "outside"),
    "ply_index_negative": ("neg.ply", lambda r: _ply_text(
        r.mesh.vertices, np.vstack([r.mesh.triangles, [[0, 1, -1]]])),
        FaceIndexError, "outside"),
    "off_index_out_of_range": ("oob.off", lambda r: _off_text(
        r.mesh.vertices, np.vstack([r.mesh.triangles, [[0, 1, r.mesh.n_vertices]]])),
        FaceIndexError, "outside"),
    "obj_index_out_of_range": ("oob.obj", lambda r: _replace_first_face(
        r.obj_text, "f ", "f 1 2 999999"), FaceIndexError, "outside"),
    "obj_index_zero": ("zero.obj", lambda r: _replace_first_face(r.obj_text, "f ", "f 0 1 2"),
                       FaceIndexError, "1-based"),
    "ply_quads_ascii": ("quads.ply", lambda r: _ply_text(r.mesh.vertices, _quad_rows(r.mesh, 5)),
                        NonTriangularFacesError, "5 faces have 4 corners"),
    "ply_quads_binary": ("quads_binary.ply", lambda r: _binary_ply(
        r.mesh.vertices, np.column_stack([r.mesh.triangles, r.mesh.triangles[:, 0]])),
        NonTriangularFacesError, "4206 faces have 4 corners (of 4206 faces)"),
    "off_polygons": ("polygons.off", lambda r: _replace_first_face(
        _replace_first_face(r.off_text, "3 ", "4 0 1 2 3"), "3 ", "5 0 1 2 3 4"),
        NonTriangularFacesError, "1 face has 4 corners, 1 face has 5 corners"),
    "obj_quad": ("quad.obj", lambda r: _replace_first_face(r.obj_text, "f ", "f 1 2 3 4"),
                 NonTriangularFacesError, "1 face has 4 corners"),
    "ply_point_cloud": ("points.ply", lambda r: _ply_text(r.mesh.vertices, [], n_faces=0),
                        NoTrianglesError, "point cloud"),
    "off_no_faces": ("points.off", lambda r: _off_text(r.mesh.vertices, []),
                     NoTrianglesError, "no triangles"),
    "stl_no_triangles": ("none.stl", _stl_without_triangles, NoTrianglesError, "no faces"),
    "unknown_suffix": ("skull.vtk", lambda r: r.stl_bytes, UnsupportedMeshFormatError,
                       ".ply, .stl, .obj, .off"),
    "empty": ("empty.stl", lambda r: b"", EmptyMeshFileError, "empty"),
}


@pytest.mark.parametrize("case", list(BAD_FILES))
def test_bad_file_gives_typed_error(real, tmp_path, case):
    name, build, error, fragment = BAD_FILES[case]
    content = build(real)
    path = tmp_path / name
    path.write_bytes(content.encode() if isinstance(content, str) else content)
    with pytest.raises(error) as info:
        load_mesh(path)
    assert type(info.value) is error
    assert name in str(info.value)
    assert fragment in str(info.value)


def test_missing_file_and_directory(tmp_path):
    folder = tmp_path / "skull.ply"
    folder.mkdir()
    for path, fragment in [(tmp_path / "absent.stl", "no such file"), (folder, "directory")]:
        with pytest.raises(MeshFileNotFoundError) as info:
            load_mesh(path)
        assert path.name in str(info.value) and fragment in str(info.value)
        assert isinstance(info.value, FileNotFoundError)


def test_degenerate_and_duplicate_faces_are_removed(real, tmp_path):
    v, f = real.mesh.vertices, real.mesh.triangles
    a, b = f[0, 0], f[0, 1]
    midpoint = len(v)  # a new vertex halfway along edge ab: the face (a, b, mid) has no area
    faces = np.vstack([f, [[a, a, b], [a, b, midpoint], f[5][[2, 1, 0]]]])
    path = tmp_path / "repair.ply"
    save_mesh(Mesh(np.vstack([v, (v[a] + v[b]) / 2]), faces), path)
    with pytest.warns(MeshRepairWarning) as record:
        loaded = load_mesh(path)
    messages = [str(w.message) for w in record]
    assert any("repair.ply" in m and "removed 2 degenerate" in m for m in messages)
    assert any("repair.ply" in m and "removed 1 duplicate" in m for m in messages)
    assert loaded.n_triangles == len(f)
    assert np.array_equal(loaded.vertices, v) and np.array_equal(loaded.triangles, f)


# --- saving -----------------------------------------------------------------------------


def _triangle_set(mesh) -> np.ndarray:
    """Every triangle as its three corner points, sorted: independent of vertex order."""
    corners = mesh.vertices[mesh.triangles]  # (F, 3, 3)
    order = np.lexsort(corners.transpose(2, 0, 1)[::-1], axis=-1)
    corners = np.take_along_axis(corners, order[..., None], axis=1)
    return np.unique(corners.reshape(-1, 9), axis=0)


def test_ply_round_trip_is_exact(real, tmp_path):
    c, s = np.cos(0.3), np.sin(0.3)
    moved = real.mesh.transformed(np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]),
                                  np.array([0.1, -2.0, 1 / 3]))
    for mesh in (real.mesh, moved):
        path = tmp_path / "out.ply"
        save_mesh(mesh, path)
        assert path.read_bytes().startswith(b"ply\nformat binary_little_endian 1.0\n")
        back = load_mesh(path)
        assert np.array_equal(back.vertices, mesh.vertices)
        assert np.array_equal(back.triangles, mesh.triangles)
        ref = trimesh.load(path, process=False)  # an independent reader agrees
        assert np.array_equal(ref.vertices, mesh.vertices)
        assert np.array_equal(ref.faces, mesh.triangles)


def test_stl_round_trip_keeps_geometry(real, tmp_path):
    path = tmp_path / "out.stl"
    save_mesh(real.mesh, path)
    data = path.read_bytes()
    assert len(data) == 84 + 50 * real.mesh.n_triangles
    assert not data.startswith(b"solid")
    back = load_mesh(path)
    assert back.n_triangles == real.mesh.n_triangles
    assert np.array_equal(np.unique(back.vertices, axis=0), np.unique(real.mesh.vertices, axis=0))
    assert np.array_equal(_triangle_set(back), _triangle_set(real.mesh))
    assert mesh_info(back).euler_characteristic == trimesh.load(path).euler_number


@pytest.mark.parametrize("suffix", [".ply", ".stl"])
def test_save_is_deterministic_and_atomic(real, tmp_path, suffix):
    first, second = tmp_path / f"a{suffix}", tmp_path / f"b{suffix}"
    save_mesh(real.mesh, first)
    save_mesh(real.mesh, second)
    before = first.read_bytes()
    save_mesh(real.mesh, first)  # overwrite in place
    assert before == first.read_bytes() == second.read_bytes()
    assert sorted(p.name for p in tmp_path.iterdir()) == [first.name, second.name]


def test_save_refuses_other_suffixes(real, tmp_path):
    for name in ("skull.obj", "skull.off", "skull"):
        with pytest.raises(UnsupportedMeshFormatError, match=re.escape(name)):
            save_mesh(real.mesh, tmp_path / name)
    assert list(tmp_path.iterdir()) == []
