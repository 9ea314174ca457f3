"""Range images and their files (thesis 2.1; SPEC 1): the Stanford range-grid PLY, .conf
poses and .npz, checked against the raw files, scipy's quaternions and bun_zipper.ply."""

import re

import numpy as np
import pytest
from helpers import surface_distances
from scipy.spatial.transform import Rotation

from fowljax.io import load_mesh
from fowljax.io.rangefile import (RangeFileError, RangeFileNotFoundError, bmesh_from_pose,
                                  pose_from_bmesh, read_conf, read_conf_views, read_range_image,
                                  read_range_npz, read_range_ply, write_conf,
                                  write_range_image, write_range_ply)
from fowljax.data.rangeimage import (RangeImage, RangeImageError, grid_normals, range_triangles,
                                     sight_directions)

SCANS = ["bun000.ply", "bun045.ply", "bun090.ply", "bun180.ply", "bun270.ply", "bun315.ply",
         "chin.ply", "ear_back.ply", "top2.ply", "top3.ply"]


@pytest.fixture(scope="module")
def bunny(data_dir):
    return data_dir / "stanford-bunny"


@pytest.fixture(scope="module")
def views(bunny):
    return read_conf_views(bunny / "bun.conf")


def _raw_vertices(path):
    """Vertex rows and range_grid lines of an ASCII range PLY, parsed by hand."""
    text = path.read_bytes().decode().replace("\r\n", "\n")
    header, body = re.split(r"end_header\s*\n", text, maxsplit=1)
    nv = int(re.search(r"element vertex (\d+)", header).group(1))
    lines = body.splitlines()
    return (np.array([[float(x) for x in ln.split()] for ln in lines[:nv]]),
            [ln.split() for ln in lines[nv:]])


def test_bunny_scans_load_with_all_points(bunny, views):
    assert sorted(v.name for v in views) == sorted(SCANS)
    total = 0
    for v in views:
        header = (bunny / v.name).read_text()[:2000]
        assert v.n_points == int(re.search(r"element vertex (\d+)", header).group(1))
        assert v.shape == (400, 512)
        total += v.n_points
    assert total == 362_272


def test_points_and_grid_match_the_raw_file(bunny):
    image = read_range_ply(bunny / "bun045.ply")
    verts, grid_lines = _raw_vertices(bunny / "bun045.ply")
    cells = [(i, int(ln[1])) for i, ln in enumerate(grid_lines) if ln[0] == "1"]
    cell, vidx = np.array(cells).T
    r, c = np.divmod(cell, 512)
    np.testing.assert_array_equal(image.points[r, c], verts[vidx])
    assert image.mask.sum() == len(cells)
    # x is 0.5 mm x column (data README), a check of the row/column layout
    step = np.diff(image.points[r[:2000], c[:2000], 0])[np.diff(c[:2000]) == 1]
    np.testing.assert_allclose(step, 0.0005, atol=1e-6)


def test_placed_scans_lie_on_the_zipper_surface(bunny, views):
    zipper = load_mesh(bunny / "bun_zipper.ply")
    pts = np.concatenate([v.world_points() for v in views])[::15]
    dist_mm = 1e3 * surface_distances(zipper.vertices, zipper.triangles, pts)
    print(f"placed scans to bun_zipper: mean {dist_mm.mean():.4f} mm, "
          f"median {np.median(dist_mm):.4f} mm ({len(pts)} points)")
    assert 0.09 < dist_mm.mean() < 0.11
    assert np.median(dist_mm) < 0.08
    # the other reading of the quaternion (R(q) instead of R(q)^T) is far off
    wrong = np.concatenate([v.sensor_points() @ v.pose[:3, :3] + v.pose[:3, 3]
                            for v in views])[::400]
    assert 1e3 * surface_distances(zipper.vertices, zipper.triangles, wrong).mean() > 5.0


def test_conf_convention_matches_scipy_quaternions(bunny):
    conf = read_conf(bunny / "bun.conf")
    line = next(ln for ln in (bunny / "bun.conf").read_text().splitlines() if "bun045" in ln)
    t, q = np.array(line.split()[2:5], float), np.array(line.split()[5:9], float)
    pose = conf.poses[conf.names.index("bun045.ply")]
    np.testing.assert_allclose(pose[:3, :3], Rotation.from_quat(q).as_matrix().T, atol=1e-6)
    np.testing.assert_allclose(pose[:3, 3], t)
    assert conf.camera is not None


def test_conf_round_trip(bunny, tmp_path):
    conf = read_conf(bunny / "bun.conf")
    write_conf(tmp_path / "out.conf", conf.names, conf.poses, camera=conf.camera)
    again = read_conf(tmp_path / "out.conf")
    assert again.names == conf.names
    np.testing.assert_allclose(again.poses, conf.poses, atol=1e-8)
    np.testing.assert_allclose(again.camera, conf.camera, atol=1e-8)
    rng = np.random.default_rng(0)
    for _ in range(20):
        pose = np.eye(4)
        pose[:3, :3] = Rotation.random(random_state=rng).as_matrix()
        pose[:3, 3] = rng.normal(size=3)
        np.testing.assert_allclose(pose_from_bmesh(*bmesh_from_pose(pose)), pose, atol=1e-12)


@pytest.mark.parametrize("fmt", ["ascii", "binary_little_endian", "binary_big_endian"])
def test_range_ply_round_trip(bunny, tmp_path, fmt):
    image = read_range_ply(bunny / "bun000.ply")
    write_range_ply(tmp_path / "x.ply", image, fmt=fmt)
    again = read_range_ply(tmp_path / "x.ply")
    np.testing.assert_array_equal(again.mask, image.mask)
    assert again.info == image.info and again.name == "x.ply"
    expect = image.points if fmt == "ascii" else image.points.astype(np.float32)
    np.testing.assert_array_equal(again.points, expect)
    if fmt == "ascii":  # the range_grid and vertex lines are the original file's
        verts, grid = _raw_vertices(bunny / "bun000.ply")
        verts2, grid2 = _raw_vertices(tmp_path / "x.ply")
        assert grid2 == grid
        np.testing.assert_array_equal(verts2, verts)
    write_range_ply(tmp_path / "d.ply", image, fmt=fmt, precision="double")
    np.testing.assert_array_equal(read_range_ply(tmp_path / "d.ply").points, image.points)


def test_npz_round_trip_with_intensity(bunny, tmp_path):
    """``write_range_image`` picks the format by suffix; both keep every field."""
    base = read_range_ply(bunny / "top2.ply")
    rng = np.random.default_rng(1)
    image = RangeImage(base.points, base.mask, base.pose, rng.random(base.shape), "top2",
                       viewpoint=[0.0, 0.1, 1.1], info=base.info)
    write_range_image(tmp_path / "t.npz", image)
    again = read_range_image(tmp_path / "t.npz")
    for field in ("points", "mask", "pose", "intensity", "viewpoint"):
        np.testing.assert_array_equal(getattr(again, field), getattr(image, field))
    assert (again.name, again.info) == (image.name, image.info)
    write_range_image(tmp_path / "t.ply", image, fmt="binary_little_endian", precision="double")
    np.testing.assert_array_equal(read_range_ply(tmp_path / "t.ply").intensity,
                                  image.intensity)
    with pytest.raises(ValueError, match=r"t\.xyz: range images are written as \.ply"):
        write_range_image(tmp_path / "t.xyz", image)


def _broken_files(bunny, tmp_path):
    raw = (bunny / "bun000.ply").read_bytes()
    header_end = re.search(rb"end_header\s*\n", raw).end()  # the files have CRLF lines
    cases = {
        "empty.ply": b"",
        "truncated.ply": raw[:len(raw) // 2],
        "cut_in_vertices.ply": raw[:header_end + 1000],
        "noheader.ply": raw[:header_end - 12],
        "notply.ply": b"hello world\n",
        "badcell.ply": re.sub(rb"\n1 40255", b"\n2 40255", raw),
        "badindex.ply": re.sub(rb"\n1 40255", b"\n1 99999", raw),
        "nogrid.ply": re.sub(rb"obj_info num_rows 400\s*\n", b"", raw),
        "extra.ply": raw + b"1 2 3\n",
        "empty.conf": b"",
        "keyword.conf": b"bmesh a.ply 0 0 0 0 0 0 1\nmesh b.ply 0 0 0 0 0 0 1\n",
        "short.conf": b"bmesh a.ply 0 0 0 0 0 1\n",
        "quat.conf": b"bmesh a.ply 0 0 0 0 0 0 2\n",
        "nan.conf": b"bmesh a.ply 0 nan 0 0 0 0 1\n",
        "twice.conf": b"bmesh a.ply 0 0 0 0 0 0 1\nbmesh a.ply 0 0 0 0 0 0 1\n",
        "none.conf": b"camera 0 0 0 0 0 0 1\n",
        "bad.npz": b"PK\x03\x04 not a zip",
    }
    for name, data in cases.items():
        (tmp_path / name).write_bytes(data)
    return cases


def test_malformed_files_raise_typed_errors_naming_the_file(bunny, tmp_path):
    for name in _broken_files(bunny, tmp_path):
        path = tmp_path / name
        read = read_conf if name.endswith(".conf") else read_range_image
        with pytest.raises(RangeFileError) as info:
            read(path)
        assert str(path) in str(info.value), name
    with pytest.raises(RangeFileError, match="range_grid"):
        read_range_ply(bunny / "bun_zipper.ply")  # a mesh, not a range image
    with pytest.raises(RangeFileNotFoundError, match="no such file"):
        read_range_ply(tmp_path / "missing.ply")
    with pytest.raises(RangeFileError, match="unsupported"):
        read_range_image(tmp_path / "a.xyz")
    with pytest.raises(RangeFileError, match="lacks"):
        np.savez(tmp_path / "partial.npz", points=np.zeros((1, 3)))
        read_range_npz(tmp_path / "partial.npz")


def test_range_image_validation():
    pts = np.zeros((3, 4, 3))
    mask = np.ones((3, 4), bool)
    pts[1, 2] = np.nan
    with pytest.raises(RangeImageError, match="row 1, column 2"):
        RangeImage(pts, mask, name="v")
    mask[1, 2] = False
    image = RangeImage(pts, mask)  # NaN at an invalid pixel is fine, and zeroed
    assert np.isfinite(image.points).all()
    with pytest.raises(RangeImageError, match="rotation"):
        RangeImage(pts, mask, pose=np.diag([1.0, 1.0, -1.0, 1.0]))
    with pytest.raises(ValueError, match="mask"):
        RangeImage(pts, mask[:2])
    with pytest.raises(ValueError):
        image.points[0, 0, 0] = 1.0  # read-only


def _sphere_image(radius=1.0, n=41, viewpoint=None):
    """An orthographic range image of the upper half of a sphere (looked at from +z)."""
    x, y = np.meshgrid(np.linspace(-1.2, 1.2, n), np.linspace(-1.2, 1.2, n + 6))
    z2 = radius**2 - x**2 - y**2
    mask = z2 > 0.05
    pts = np.stack([x, y, np.sqrt(np.where(mask, z2, 0.0))], axis=2)
    return RangeImage(pts, mask, viewpoint=viewpoint)


def test_grid_normals_of_a_sphere():
    image = _sphere_image()
    normals, ok = grid_normals(image)
    p = image.points[ok]
    exact = p / np.linalg.norm(p, axis=1, keepdims=True)  # outward = toward +z viewer
    cos = np.sum(normals[ok] * exact, axis=1)
    assert ok.sum() > 0.6 * image.n_points
    assert cos.min() > 0.995
    # pixels with a missing neighbour have no normal
    m = image.mask
    border = m & ~(np.roll(m, 1, 0) & np.roll(m, -1, 0) & np.roll(m, 1, 1) & np.roll(m, -1, 1))
    assert not ok[border].any()
    # a perspective sensor below the sphere sees the other side: normals flip toward it
    below, ok2 = grid_normals(RangeImage(image.points, image.mask, viewpoint=[0, 0, -10.0]))
    np.testing.assert_allclose(below[ok2], -normals[ok2])
    np.testing.assert_allclose(sight_directions(image)[m], np.tile([0, 0, 1.0], (m.sum(), 1)))


def test_range_triangles_cut_edges_and_face_the_sensor():
    h, w = 6, 7
    x, y = np.meshgrid(np.arange(w) * 1.0, np.arange(h) * 1.0)
    z = np.where(x >= 4, 10.0, 0.0)  # a depth jump between columns 3 and 4
    pts = np.stack([x, y, z], axis=2)
    mask = np.ones((h, w), bool)
    mask[0, 0] = False  # one corner missing: its square keeps one triangle
    image = RangeImage(pts, mask)
    f = range_triangles(image)
    # squares left of the jump: 3 columns x 5 rows, minus one triangle; right: 2 x 5
    assert len(f) == 2 * (3 * 5 + 2 * 5) - 1
    v = image.sensor_points()
    normal = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    assert (normal[:, 2] > 0).all()
    edges = np.linalg.norm(v[f] - v[f[:, [1, 2, 0]]], axis=2)
    assert edges.max() < 1.5
    assert len(range_triangles(image, max_edge=100.0)) == 2 * 6 * 5 - 1


def test_a_viewpoint_line_gives_a_perspective_sensor(bunny, tmp_path):
    text = (bunny / "bun000.ply").read_bytes()
    good = text.replace(b"obj_info is_mesh 0\r\n",  # this file's lines end in CR LF
                        b"obj_info is_mesh 0\r\nobj_info viewpoint 1 2.5 -3\r\n")
    assert good != text
    (tmp_path / "good.ply").write_bytes(good)
    assert np.array_equal(read_range_ply(tmp_path / "good.ply").viewpoint, [1.0, 2.5, -3.0])
    assert read_range_ply(bunny / "bun000.ply").viewpoint is None
    (tmp_path / "bad.ply").write_bytes(good.replace(b"viewpoint 1 2.5 -3", b"viewpoint 1 x"))
    with pytest.raises(RangeFileError, match="bad.ply.*viewpoint"):
        read_range_ply(tmp_path / "bad.ply")
