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
from scipy.spatial.transform import Rotation

from fowljax import Mesh, mesh_info
from fowljax.errors import (
    EmptyMeshFileError,
    FaceIndexError,
    MeshError,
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
        r.mesh.vertices, r.mesh.triangles)[:-9], MeshParseError,
        "data ends before them (truncated?)"),
    "off_too_few_lines": ("short.off", lambda r: "\n".join(r.off_text.splitlines()[:-25]),
                          MeshParseError, "data lines follow"),
    "off_header_only": ("header.off", lambda r: "OFF\n", MeshParseError, "count line"),
    "stl_nan": ("nan.stl", _stl_with_nan, NonFiniteVertexError, "NaN"),
    "ply_huge_coordinates": ("huge.ply", lambda r: _binary_ply(
        r.mesh.vertices * 1e298, r.mesh.triangles), MeshError, "too large to compute with"),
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
    "obj_line_face": ("line.obj", lambda r: "v 0 0 0\nv 1 0 0\nv 1 1 0\nf 1 2\nl 2 3\n",
                      NoTrianglesError, "3 vertices and no faces with 3 or more corners"),
    "off_two_corner_face": ("edge.off", lambda r: "OFF\n3 2 0\n0 0 0\n1 0 0\n0 1 0\n"
                                                  "3 0 1 2\n2 0 1\n",
                            NonTriangularFacesError, "1 face has 2 corners (of 2 faces)"),
    "off_more_faces_than_promised": ("extra.off", lambda r: _off_text(
        r.mesh.vertices, r.mesh.triangles).replace(f" {r.mesh.n_triangles} 0",
                                                   f" {r.mesh.n_triangles - 2} 0", 1),
        MeshParseError, "data lines follow"),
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
    import os

    folder = tmp_path / "skull.ply"
    folder.mkdir()
    os.mkfifo(tmp_path / "pipe.ply")
    (tmp_path / "loop_a.ply").symlink_to(tmp_path / "loop_b.ply")
    (tmp_path / "loop_b.ply").symlink_to(tmp_path / "loop_a.ply")
    (tmp_path / "dangling.stl").symlink_to(tmp_path / "absent.stl")
    for path, fragment in [(tmp_path / "absent.stl", "no such file"), (folder, "directory"),
                           (tmp_path / "pipe.ply", "a named pipe"),
                           (tmp_path / "loop_a.ply", "symbolic link that leads nowhere"),
                           (tmp_path / "dangling.stl", "symbolic link that leads nowhere")]:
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


def test_binary_stl_and_ply_read_with_numpy_as_trimesh_reads_them(data_dir, tmp_path):
    # The numpy readers of binary STL and plain binary PLY against trimesh's parse of the
    # same files: five real finch skulls, and PLY copies with and without vertex colours.
    for stl in sorted((data_dir / "finch-skulls").glob("*.stl"))[::12]:
        mesh = load_mesh(stl)
        ref = trimesh.load(stl, process=False)
        corners = np.asarray(ref.vertices)[np.asarray(ref.faces)]
        assert np.array_equal(mesh.vertices[mesh.triangles], corners)
        colours = np.random.default_rng(0).integers(0, 256, (mesh.n_vertices, 3))
        for kw in ({}, {"vertex_colors": colours}):
            ply = tmp_path / "copy.ply"
            save_mesh(mesh, ply, **kw)
            back, ref = load_mesh(ply), trimesh.load(ply, process=False)
            assert np.array_equal(back.vertices, ref.vertices)
            assert np.array_equal(back.triangles, ref.faces)


def test_binary_mesh_files_load_without_importing_trimesh(real, tmp_path):
    import subprocess
    import sys

    save_mesh(real.mesh, tmp_path / "a.ply")
    (tmp_path / "b.stl").write_bytes(real.stl_bytes)
    code = ("import sys; from fowljax.io import load_mesh; "
            f"load_mesh({str(tmp_path / 'a.ply')!r}); load_mesh({str(tmp_path / 'b.stl')!r}); "
            "print('trimesh' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True)
    assert out.stdout.strip() == "False"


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


# --- polygon faces as other tools write them: triangulated on load ------------------------


def _uv_sphere(rings=6, segments=10):
    """A UV sphere as Blender builds one: triangle fans at the poles, quads between rings
    (each quad planar), faces counter-clockwise seen from outside."""
    theta = np.pi * np.arange(1, rings) / rings
    phi = 2 * np.pi * np.arange(segments) / segments
    ring = np.stack([np.sin(theta)[:, None] * np.cos(phi), np.sin(theta)[:, None] * np.sin(phi),
                     np.cos(theta)[:, None] * np.ones_like(phi)], axis=2).reshape(-1, 3)
    v = np.vstack([[0, 0, 1], ring, [0, 0, -1]])
    at = lambda r, s: 1 + r * segments + s % segments  # noqa: E731
    faces = [[0, at(0, s), at(0, s + 1)] for s in range(segments)]
    faces += [[at(r, s), at(r + 1, s), at(r + 1, s + 1), at(r, s + 1)]
              for r in range(rings - 2) for s in range(segments)]
    faces += [[len(v) - 1, at(rings - 2, s + 1), at(rings - 2, s)] for s in range(segments)]
    return v, faces


def _quad_torus(n=12, m=8):
    """A torus of n x m planar quads (the kind of all-quad mesh a subdivision tool writes)."""
    u, w = np.meshgrid(2 * np.pi * np.arange(n) / n, 2 * np.pi * np.arange(m) / m,
                       indexing="ij")
    v = np.stack([(2 + np.cos(w)) * np.cos(u), (2 + np.cos(w)) * np.sin(u), np.sin(w)],
                 axis=2).reshape(-1, 3)
    at = lambda i, j: (i % n) * m + j % m  # noqa: E731
    faces = [[at(i, j), at(i + 1, j), at(i + 1, j + 1), at(i, j + 1)]
             for i in range(n) for j in range(m)]
    return v, np.array(faces)


def _blender_obj(v, faces):
    lines = ["# Blender 4.1.1", "# www.blender.org", "mtllib sphere.mtl", "o Sphere"]
    lines += [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in v]
    lines += [f"vn {x:.4f} {y:.4f} {z:.4f}" for x, y, z in v]
    lines += ["vt 0.5 0.5", "s 0", "usemtl Material"]
    lines += ["f " + " ".join(f"{i + 1}/1/{i + 1}" for i in f) for f in faces]
    return "\n".join(lines) + "\n"


def _coff_indented(v, faces):
    rows = [" ".join(repr(float(x)) for x in p) + " 200 200 200 255" for p in v]
    rows += [" ".join(str(i) for i in (len(f), *f)) + " 0.5 0.5 0.5" for f in faces]
    return "\n".join(["  COFF", f"  {len(v)} {len(faces)} 0", *rows]) + "\n"


def _continued_obj(v, faces):
    lines = ["v " + " ".join(repr(float(x)) for x in p) for p in v]
    for f in faces:
        refs = [str(i + 1) for i in f]
        lines.append("f " + " ".join(refs[:2]) + " \\\n  " + " ".join(refs[2:]))
    return "\n".join(lines) + "\n"


def _obj_with_a_line_face(v, faces):
    return _continued_obj(v, faces).replace("\nf ", "\nf 1 2\nf ", 1)


POLYGON_FILES = {
    # name: (file name, builder(vertices, faces) -> bytes or str, mesh, polygons in the file)
    "blender_uv_sphere_obj": ("sphere.obj", _blender_obj, _uv_sphere, 40),
    "meshlab_mixed_ascii_ply": ("mixed.ply", _ply_text, _uv_sphere, 40),
    "all_quads_binary_ply": ("torus.ply", _binary_ply, _quad_torus, 96),
    "indented_coff_polygons": ("sphere.off", _coff_indented, _uv_sphere, 40),
    "obj_continued_face_lines": ("continued.obj", _continued_obj, _uv_sphere, 40),
    "obj_with_a_two_corner_face": ("line_face.obj", _obj_with_a_line_face, _uv_sphere, 40),
}


@pytest.mark.parametrize("case", list(POLYGON_FILES))
def test_polygon_files_load_as_trimesh_reads_them(tmp_path, case):
    name, write, shape, n_polygons = POLYGON_FILES[case]
    v, faces = shape()
    content = write(v, faces)
    path = tmp_path / name
    path.write_bytes(content.encode() if isinstance(content, str) else content)
    with pytest.warns(MeshRepairWarning) as record:
        mesh = load_mesh(path)
    ref = trimesh.load(path, process=False, maintain_order=True)
    assert mesh.n_triangles == len(ref.faces) == sum(len(f) - 2 for f in faces)
    assert mesh.n_vertices == len(ref.vertices)
    # planar convex polygons: the same surface, area and orientation as trimesh's fans
    np.testing.assert_allclose(mesh_info(mesh).area, ref.area, rtol=1e-9)
    assert mesh_info(mesh).winding_consistent
    messages = " ".join(str(w.message) for w in record)
    assert name in messages and f"triangulated {n_polygons} polygon faces" in messages
    if case == "obj_with_a_two_corner_face":
        assert "skipped 1 face with fewer than 3 corners" in messages


def _binary_mixed_ply(vertices, faces, order="<") -> bytes:
    """Binary PLY as MeshLab writes one with polygons of mixed sizes (which trimesh cannot
    read): per vertex x, y, z as float and a colour, per face its list and a flags int."""
    head = (f"ply\nformat binary_{'little' if order == '<' else 'big'}_endian 1.0\n"
            f"comment written by a test\nelement vertex {len(vertices)}\n"
            "property float x\nproperty float y\nproperty float z\nproperty uchar red\n"
            "property uchar green\nproperty uchar blue\n"
            f"element face {len(faces)}\nproperty list uchar int vertex_indices\n"
            "property int flags\nend_header\n")
    body = b"".join(struct.pack(order + "3f3B", *p, 200, 100, 50) for p in vertices)
    body += b"".join(struct.pack(f"{order}B{len(f)}ii", len(f), *f, 0) for f in faces)
    return head.encode() + body


@pytest.mark.parametrize("order", ["<", ">"])
def test_binary_ply_with_polygons_of_mixed_sizes(tmp_path, order):
    v, faces = _uv_sphere()
    faces.append([1, 2, 3, 4, 5, 6, 7, 8, 9, 10][::-1])  # a decagon: close the top ring
    (tmp_path / "mixed.ply").write_bytes(_binary_mixed_ply(v, faces, order))
    (tmp_path / "ascii.ply").write_text(_ply_text(np.float32(v), faces))  # what trimesh reads
    with pytest.raises(ValueError):
        trimesh.load(tmp_path / "mixed.ply", process=False)
    with pytest.warns(MeshRepairWarning, match="triangulated 41 polygon faces"):
        mesh = load_mesh(tmp_path / "mixed.ply")
    ref = trimesh.load(tmp_path / "ascii.ply", process=False, maintain_order=True)
    assert mesh.n_triangles == len(ref.faces) == sum(len(f) - 2 for f in faces)
    np.testing.assert_array_equal(mesh.vertices, ref.vertices)
    np.testing.assert_allclose(mesh_info(mesh).area, ref.area, rtol=1e-6)
    for cut, why in ((-7, "ends before them"), (None, "bytes follow")):
        data = _binary_mixed_ply(v, faces, order)
        data = data[:cut] if cut else data + b"\0\0\0"
        (tmp_path / "bad.ply").write_bytes(data)
        with pytest.raises(MeshParseError, match=f"bad.ply.*{why}"):
            load_mesh(tmp_path / "bad.ply")


def test_concave_polygon_is_triangulated_by_ear_clipping(tmp_path):
    # An L-shaped hexagon (area 4) tilted out of the axis planes: a fan from its first corner
    # would cover the notch; ear clipping gives 4 triangles inside it, wound like the polygon.
    flat = np.array([[0, 0], [3, 0], [3, 1], [1, 1], [1, 2], [0, 2]], float)
    rot = Rotation.from_rotvec([0.3, -0.5, 0.2]).as_matrix()
    v = np.column_stack([flat, np.zeros(6)]) @ rot.T + [5.0, -2.0, 1.0]
    path = tmp_path / "notch.obj"
    path.write_text("".join("v " + " ".join(repr(float(x)) for x in p) + "\n" for p in v)
                    + "f 1 2 3 4 5 6\n")
    with pytest.warns(MeshRepairWarning, match="triangulated 1 polygon face of 6 corners"):
        mesh = load_mesh(path)
    assert mesh.n_triangles == 4
    corners = mesh.vertices[mesh.triangles]
    normals = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]) / 2
    up = rot @ [0.0, 0.0, 1.0]
    np.testing.assert_allclose(normals @ up, np.linalg.norm(normals, axis=1), atol=1e-12)
    assert (normals @ up).sum() == pytest.approx(4.0, abs=1e-12)
    centroids = (corners.mean(axis=1) - [5.0, -2.0, 1.0]) @ rot  # back in the plane
    assert not ((centroids[:, 0] > 1) & (centroids[:, 1] > 1)).any()  # none in the notch


def test_ply_triangle_strips_are_decoded(tmp_path):
    # A 3 x 2 grid of squares as two strips (the second after a restart, index -1), in a
    # PLY 'tristrips' element as scanner software writes it; trimesh reads it as points.
    x, y = np.meshgrid(np.arange(4.0), np.arange(3.0), indexing="xy")
    v = np.column_stack([x.ravel(), y.ravel(), np.zeros(12)])
    rows = [[4 * r + c + 4 * k for c in range(4) for k in (1, 0)] for r in range(2)]
    strip = rows[0] + [-1] + rows[1]
    head = ["ply", "format ascii 1.0", "element vertex 12", "property float x",
            "property float y", "property float z", "element tristrips 1",
            "property list int int vertex_indices", "end_header"]
    path = tmp_path / "strips.ply"
    path.write_text("\n".join(head + [" ".join(f"{c:g}" for c in p) for p in v]
                              + [" ".join(map(str, [len(strip), *strip]))]) + "\n")
    assert isinstance(trimesh.load(path, process=False), trimesh.PointCloud)
    with pytest.warns(MeshRepairWarning, match="decoded 1 triangle strip into 12 triangles"):
        mesh = load_mesh(path)
    info = mesh_info(mesh)
    assert mesh.n_triangles == 12 and info.area == pytest.approx(6.0, abs=1e-12)
    assert info.winding_consistent and info.n_components == 1
