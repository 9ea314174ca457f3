"""Signed-distance merging (fowljax.core.tsdf, fowljax.scan.merge): closed forms on synthetic range
images of spheres and planes, the weights, the capacities, the errors, and the real bunny."""

import dataclasses
import warnings

import numpy as np
import pytest
import trimesh

from fowljax.config import load_settings
from fowljax.core import tsdf
from fowljax.data.mesh import face_components, mesh_from_arrays, mesh_info
from fowljax.scan.merge import MergeError, _drop_fragments, _prepare, extract_surface, merge_views
from fowljax.data.rangeimage import RangeImage

from helpers import surface_distances

# The closed forms below are of the plain weighted mean: no ramp behind the surface.
SETTINGS = dataclasses.replace(load_settings().merge, voxel_size_mm=1.0, truncation_voxels=4.0,
                               behind_voxels=0.0, min_fragment_fraction=0.01)


def _pose(rotation, translation):
    p = np.eye(4)
    p[:3, :3], p[:3, 3] = rotation, translation
    return p


def _render(hit, pose, shape, pitch, viewpoint=None, *, focal=None):
    """A range image of the surface ``hit(origins, dirs) -> (t, ok)`` (world frame) seen from
    ``pose``: orthographic along the sensor's -z (pixel (r, c) at x = (c - W/2) pitch,
    y = (r - H/2) pitch), or a pinhole at ``viewpoint`` looking along -z with ``focal``."""
    h, w = shape
    r, c = np.mgrid[0:h, 0:w]
    x, y = (c - w / 2 + 0.5) * pitch, (r - h / 2 + 0.5) * pitch
    rot, t = pose[:3, :3], pose[:3, 3]
    if viewpoint is None:
        o_s = np.stack([x, y, np.full_like(x, 1e3)], -1)
        d_s = np.broadcast_to([0.0, 0.0, -1.0], o_s.shape)
    else:
        o_s = np.broadcast_to(viewpoint, (h, w, 3))
        d_s = np.stack([x / focal, y / focal, -np.ones_like(x)], -1)
        d_s = d_s / np.linalg.norm(d_s, axis=-1, keepdims=True)
    o_w, d_w = o_s @ rot.T + t, d_s @ rot.T
    tt, ok = hit(o_w.reshape(-1, 3), d_w.reshape(-1, 3))
    p_w = o_w.reshape(-1, 3) + tt[:, None] * d_w.reshape(-1, 3)
    p_s = (p_w - t) @ rot
    return RangeImage(np.where(ok[:, None], p_s, 0.0).reshape(h, w, 3), ok.reshape(h, w),
                      pose, viewpoint=viewpoint)


def _sphere(centre, radius, max_grazing_deg=80.0):
    def hit(o, d):
        oc = o - centre
        b = np.sum(oc * d, axis=1)
        disc = b * b - (np.sum(oc * oc, axis=1) - radius**2)
        t = -b - np.sqrt(np.maximum(disc, 0.0))
        n = (o + t[:, None] * d - centre) / radius
        ok = (disc > 0) & (-np.sum(n * d, axis=1) > np.cos(np.radians(max_grazing_deg)))
        return t, ok
    return hit


def _plane(normal, offset):
    normal = np.asarray(normal, float) / np.linalg.norm(normal)

    def hit(o, d):
        den = d @ normal
        t = (offset - o @ normal) / np.where(den != 0, den, 1.0)
        return t, (np.abs(den) > 0.05) & (t > 0)
    return hit


def _frame(z, roll):
    """A rotation whose third column is the unit vector ``z``, rolled by ``roll`` radians."""
    z = np.asarray(z, float) / np.linalg.norm(z)
    x0 = np.cross([0.3, 0.5, 0.8], z)
    x0 /= np.linalg.norm(x0)
    x = np.cos(roll) * x0 + np.sin(roll) * np.cross(z, x0)
    y = np.cross(z, x)
    return np.stack([x, y, z], 1)


def _sphere_views(centre, radius, pitch, n_views=14):
    """Orthographic views of a sphere from the 6 axis and 8 diagonal directions (every
    surface point within 55 degrees of some view), the first ``n_views`` of them."""
    dirs = [d for a in range(3) for d in (np.eye(3)[a], -np.eye(3)[a])]
    dirs += [np.array([sx, sy, sz]) for sx in (1, -1) for sy in (1, -1) for sz in (1, -1)]
    n = int(2.4 * radius / pitch)
    return [_render(_sphere(centre, radius), _pose(_frame(d, 0.7 * i), centre), (n, n), pitch)
            for i, d in enumerate(dirs[:n_views])]


def test_sphere_radius_closed_form_and_closed_surface():
    centre, radius, voxel = np.array([3.0, -2.0, 5.0]), 20.0, 1.0
    views = _sphere_views(centre, radius, pitch=0.6)
    res = merge_views(views, None, SETTINGS, voxel=voxel)
    v = res.mesh.vertices
    r = np.linalg.norm(v - centre, axis=1)
    assert abs(r.mean() - radius) < 0.01 * voxel
    assert np.abs(r - radius).max() < 0.1 * voxel
    info = mesh_info(res.mesh)
    assert info.watertight and info.n_components == 1 and info.genus == 0
    # Outward normals (D > 0 outside): the enclosed volume is positive, ~ 4/3 pi R^3.
    assert info.volume == pytest.approx(4 / 3 * np.pi * radius**3, rel=0.01)


def test_tilted_plane_perspective_view():
    normal, offset = np.array([0.3, -0.2, 1.0]) / np.linalg.norm([0.3, -0.2, 1.0]), 4.0
    # A pinhole 100 units above the plane (its sensor z along the plane's normal), tilted by
    # 25 degrees so that the plane is oblique to the line of sight.
    e1 = np.cross([0.0, 1.0, 0.0], normal)
    e1 /= np.linalg.norm(e1)
    rot = np.stack([e1, np.cross(normal, e1), normal], 1)
    pose = _pose(rot @ _rotation_x(25.0), normal * (offset + 100.0))
    view = _render(_plane(normal, offset), pose, (60, 80), 0.6, viewpoint=np.zeros(3),
                   focal=100.0)
    assert view.n_points > 3000
    res = merge_views([view], None, SETTINGS, voxel=1.0)
    heights = res.mesh.vertices @ normal - offset
    assert np.abs(heights).max() < 0.02
    # The merged patch covers the view's points (regions seen by a single view are kept).
    d = surface_distances(res.mesh.vertices, res.mesh.triangles, view.world_points())
    assert np.mean(d < 2.0) > 0.97


def _rotation_x(deg):
    a = np.radians(deg)
    return np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])


def test_weighted_mean_of_two_views_follows_the_cosine_weights():
    # Two orthographic views of the plane z = +delta (looking straight down, cos = 1) and
    # z = -delta (tilted by 60 degrees, cos = 0.5): D = 0 at z* = (1 d - 0.5 d) / 1.5 = d / 3.
    delta, voxel = 0.5, 1.0
    down = _pose(np.eye(3), [0.0, 0.0, 0.0])
    tilted = _pose(_rotation_x(60.0), [0.0, 0.0, 0.0])
    a = _render(_plane([0, 0, 1], delta), down, (80, 80), 0.5)
    b = _render(_plane([0, 0, 1], -delta), tilted, (80, 160), 0.5)
    res = merge_views([a, b], None, SETTINGS, voxel=voxel)
    v = res.mesh.vertices
    both = (np.abs(v[:, 0]) < 12) & (np.abs(v[:, 1]) < 12)  # seen by both views
    assert both.sum() > 100
    assert np.abs(v[both, 2] - delta / 3).max() < 0.02


def test_fusion_weight_closed_form():
    t = 4.0
    d = np.array([0.0, 1.0, 2.0, 3.0, -3.5, 3.99, 4.0, -5.0, 0.5, -1.9, -2.5])
    cos = np.array([0.8] * 8 + [0.25, 0.3, 0.3])
    weighting = tsdf.FusionWeighting(cos_min=0.05, floor=0.05)
    w = np.asarray(tsdf.fusion_weight(d, cos, t, 2.0, weighting))
    ray = np.abs(d) / cos  # distance along the line of sight
    band = np.abs(d) < np.maximum(t * cos, 2.0)
    expect = cos * np.maximum(np.clip(2 * (1 - ray / t), 0, 1), 0.05) * band
    np.testing.assert_allclose(w, expect, atol=1e-12)
    # 0.5 at cos 0.25 is 2 along the ray: full weight; -1.9 at cos 0.3 is 6.3 behind along
    # the ray: inside the 2-voxel band, 5 % weight; -2.5 at cos 0.3 is outside the band.
    np.testing.assert_allclose(w[-3:], [0.25, 0.3 * 0.05, 0.0], atol=1e-12)
    assert w[6] == w[7] == 0.0
    assert float(tsdf.fusion_weight(0.0, 0.04, t, 2.0, weighting)) == 0.0  # grazing: no weight
    # With the ramp behind the surface (1 unit): unchanged in front, 1 + d behind, floor 5 %.
    wb = np.asarray(tsdf.fusion_weight(d, cos, t, 2.0, weighting._replace(behind=1.0)))
    ramp = np.clip(1 + np.minimum(d, 0.0), 0, 1)
    expect_b = cos * np.maximum(np.minimum(np.clip(2 * (1 - ray / t), 0, 1), ramp), 0.05) * band
    np.testing.assert_allclose(wb, expect_b, atol=1e-12)
    np.testing.assert_allclose(wb[d >= 0], w[d >= 0], atol=1e-12)


def test_thin_slab_seen_from_both_sides_keeps_both_faces_with_the_ramp_behind():
    # A slab 1.2 voxels thick (a thin bone, a beak tip), one orthographic view from above
    # (face z = +0.6) and one from below (z = -0.6). Where both views have full weight the
    # plain mean is D(z) = (d_up + d_down) / 2 = -0.6, the same at every height: its zero
    # set lies ~2 voxels out, where the two tapers differ. With the 1-voxel ramp behind,
    # each view says little beyond its own face, and both faces come out within 0.15 voxel.
    half = 0.6
    down = _pose(np.eye(3), [0.0, 0.0, 0.0])
    up = _pose(_rotation_x(180.0), [0.0, 0.0, 0.0])
    views = [_render(_plane([0, 0, 1], half), down, (60, 60), 0.5),
             _render(_plane([0, 0, 1], -half), up, (60, 60), 0.5)]
    for behind, lo, hi in [(0.0, 1.0, 2.0), (1.0, 0.0, 0.15)]:
        v = merge_views(views, None, dataclasses.replace(SETTINGS, behind_voxels=behind),
                        voxel=1.0).mesh.vertices
        inner = (np.abs(v[:, 0]) < 8) & (np.abs(v[:, 1]) < 8)
        gap = np.abs(v[inner, 2]) - half
        assert inner.sum() > 100 and (v[inner, 2] > 0).any() and (v[inner, 2] < 0).any()
        assert lo <= gap.min() and gap.max() <= hi, (behind, gap.min(), gap.max())


def test_block_overflow_flag_and_reallocation():
    views = _sphere_views(np.zeros(3), 12.0, 0.6, n_views=4)
    full = merge_views(views, None, SETTINGS, voxel=1.0, block_capacity=4096)
    assert not full.stats.overflow
    with warnings.catch_warnings():  # the extracted mesh needs no repair
        warnings.simplefilter("error")
        again = mesh_from_arrays(full.mesh.vertices, full.mesh.triangles)
    assert again.n_triangles == full.mesh.n_triangles
    assert again.n_vertices == full.mesh.n_vertices
    small = merge_views(views, None, SETTINGS, voxel=1.0, block_capacity=16)
    assert small.stats.overflow and small.stats.reallocations >= 1
    assert small.stats.n_blocks == full.stats.n_blocks > 16
    np.testing.assert_array_equal(small.mesh.triangles, full.mesh.triangles)
    np.testing.assert_allclose(small.mesh.vertices, full.mesh.vertices)
    # The kernel itself: flags and true counts when the capacity is too small, against a
    # numpy count of the blocks that the cubes [p - T, p + T] of the valid points touch.
    import jax.numpy as jnp
    from fowljax.scan.merge import _dev
    fv, _, _ = _prepare(views, np.stack([v.pose for v in views]))
    origin = np.array([-20.0, -20.0, -20.0])
    alloc = tsdf.allocate_blocks(_dev(fv), jnp.asarray(origin, jnp.float32), jnp.float32(1.0),
                                 jnp.float32(4.0), (8, 8, 8), 16, 32, tsdf.block_corners(4.0))
    pairs = set()
    for k, v in enumerate(views):
        p = fv.points[k][fv.valid[k]].astype(np.float64) @ v.pose[:3, :3].T + v.pose[:3, 3]
        lo = np.floor((p - 4.0 - origin) / 8).astype(int)
        hi = np.floor((p + 4.0 - origin) / 8).astype(int)
        for off in np.ndindex(2, 2, 2):
            b = np.minimum(lo + off, hi)
            pairs |= {(k,) + tuple(x) for x in b}
    blocks = {p[1:] for p in pairs}
    assert bool(alloc.block_overflow) and bool(alloc.pair_overflow)
    assert int(alloc.n_blocks) == len(blocks) > 16
    assert int(alloc.n_pairs) == len(pairs) > 32
    assert np.all(np.asarray(alloc.pair_block) <= 16)  # overflowed pairs are dropped, not wrong


def test_small_fragments_are_dropped():
    big = _sphere_views(np.zeros(3), 12.0, 0.6, n_views=4)
    tiny = _render(_sphere(np.array([40.0, 0.0, 0.0]), 2.0), _pose(np.eye(3), [40.0, 0, 0]),
                   (12, 12), 0.5)
    res = merge_views(big + [tiny], None, SETTINGS, voxel=1.0)
    assert res.stats.fragments_dropped == 1
    assert np.linalg.norm(res.mesh.vertices, axis=1).max() < 14.0
    keep_all = dataclasses.replace(SETTINGS, min_fragment_fraction=0.0)
    res = merge_views(big + [tiny], None, keep_all, voxel=1.0)
    assert res.stats.fragments_dropped == 0
    assert np.linalg.norm(res.mesh.vertices, axis=1).max() > 37.0


def test_fragments_match_edge_connected_pieces_at_pinch_vertices():
    """A sphere's field with 12 % of its voxels unseen: marching cubes skips every cube
    with an unseen corner, so many pieces touch only at a vertex (a pinch). The pieces found
    from the split fans are the edge-connected ones of fowljax.data.mesh.face_components (a sort
    of the half-edges), and differ from the plain vertex-connected ones."""
    import scipy.sparse
    import scipy.sparse.csgraph

    rng = np.random.default_rng(3)
    c = np.stack(np.meshgrid(*[np.arange(4)] * 3, indexing="ij"), -1).reshape(-1, 3)
    voxel = (c[:, None, :] * 8 + np.stack(np.meshgrid(*[np.arange(8)] * 3, indexing="ij"),
                                          -1).reshape(1, -1, 3))  # (64 blocks, 512, 3)
    sdf = (np.linalg.norm(voxel - 15.3, axis=-1) - 11.0).astype(np.float32)
    weight = (rng.random(sdf.shape) > 0.12).astype(np.float32)
    lookup = np.arange(64, dtype=np.int32)  # block (i, j, k) at cell (i 4 + j) 4 + k
    vertices, faces, fans = extract_surface(sdf, weight, c.astype(np.int32), lookup, (4, 4, 4),
                                            1.0, 4.0)
    n_edge, labels = face_components(faces)
    graph = scipy.sparse.coo_matrix((np.ones(2 * len(faces)), (
        np.r_[faces[:, 0], faces[:, 1]], np.r_[faces[:, 1], faces[:, 2]])),
        shape=(len(vertices),) * 2)
    n_vertex, _ = scipy.sparse.csgraph.connected_components(graph, directed=False)
    assert n_vertex < n_edge - 10 and fans.max() >= len(vertices)  # pinches were split
    sizes = np.bincount(labels)
    for fraction in (0.0005, 0.01, 0.2):
        kept, dropped = _drop_fragments(faces, fans, fraction)
        expect = sizes[labels] >= fraction * len(faces)
        assert dropped == np.count_nonzero(sizes < fraction * len(faces))
        np.testing.assert_array_equal(kept, faces[expect])


def test_bad_input_errors():
    with pytest.raises(MergeError, match="no range images"):
        merge_views([], None, SETTINGS)
    empty = RangeImage(np.zeros((8, 8, 3)), np.zeros((8, 8), bool), name="blank")
    with pytest.raises(MergeError, match="no valid points.*blank"):
        merge_views([empty], None, SETTINGS)
    lonely = np.zeros((8, 8), bool)
    lonely[3, 3] = True  # a valid pixel without grid neighbours has no normal
    with pytest.raises(MergeError, match="grid normal"):
        merge_views([RangeImage(np.ones((8, 8, 3)), lonely)], None, SETTINGS)
    views = _sphere_views(np.zeros(3), 5.0, 0.5, n_views=2)
    with pytest.raises(MergeError, match="units"):
        merge_views(views, None, SETTINGS, voxel=5.0)
    with pytest.raises(ValueError, match="poses must be"):
        merge_views(views, np.eye(4)[None], SETTINGS)
    with pytest.raises(ValueError, match="RangeImage"):
        merge_views([np.zeros((4, 4, 3))], None, SETTINGS)


def _samples(vertices, triangles, n, seed):
    mesh = trimesh.Trimesh(vertices, triangles, process=False)
    points, _ = trimesh.sample.sample_surface(mesh, n, seed=seed)
    return points


@pytest.mark.slow
def test_bunny_merge_matches_the_zipper_surface(data_dir):
    from fowljax.io.meshfile import load_mesh
    from fowljax.io.rangefile import read_conf_views

    folder = data_dir / "stanford-bunny"
    views = read_conf_views(folder / "bun.conf")
    settings = dataclasses.replace(load_settings().merge, voxel_size_mm=0.5)
    res = merge_views(views, None, settings, units_per_mm=1e-3)  # the scans are in metres
    assert res.stats.voxel == pytest.approx(0.0005)
    mesh = res.mesh
    zipper = load_mesh(folder / "bun_zipper.ply")
    n = 20_000  # exact distances: the mean's sampling error is ~0.001 mm
    to_zipper = surface_distances(zipper.vertices, zipper.triangles,
                                  _samples(mesh.vertices, mesh.triangles, n, 1))
    to_merged = surface_distances(mesh.vertices, mesh.triangles,
                                  _samples(zipper.vertices, zipper.triangles, n, 2))
    symmetric_mm = 0.5 * (to_zipper.mean() + to_merged.mean()) * 1e3
    assert symmetric_mm <= 0.1
    # Regions seen by a single scan are kept: every scan's points lie on the merged surface
    # (one distance query for all the scans, so the surface's search tree is built once).
    pts = [view.world_points()[::40] for view in views]
    d = np.split(surface_distances(mesh.vertices, mesh.triangles, np.concatenate(pts)),
                 np.cumsum([len(p) for p in pts])[:-1])
    for view, dv in zip(views, d):
        assert np.mean(dv < 2 * res.stats.voxel) > 0.99, view.name
    info = mesh_info(mesh)
    assert info.n_components == 1 and info.winding_consistent
    # A sparse band, not the dense box: allocated voxels vs the bounding box's.
    box = np.prod(np.ptp(mesh.vertices, axis=0) / res.stats.voxel)
    assert res.stats.n_blocks * 512 < 0.35 * box


def test_merge_directory_reads_the_conf_and_writes_the_mesh(tmp_path):
    from fowljax.io.meshfile import load_mesh
    from fowljax.io.rangefile import write_conf, write_range_ply
    from fowljax.scan.merge import merge_directory

    views = _sphere_views(np.zeros(3), 12.0, 0.6, n_views=4)
    names = [f"view{i}.ply" for i in range(len(views))]
    for name, view in zip(names, views):
        write_range_ply(tmp_path / name, view.with_pose(np.eye(4)))  # poses from the conf
    write_conf(tmp_path / "poses.conf", names, np.stack([v.pose for v in views]))
    out = tmp_path / "merged.ply"
    res = merge_directory(tmp_path, tmp_path / "poses.conf", out, SETTINGS, voxel=1.0)
    mesh = load_mesh(out)
    np.testing.assert_array_equal(mesh.triangles, res.mesh.triangles)
    np.testing.assert_allclose(mesh.vertices, res.mesh.vertices)
    assert abs(np.linalg.norm(mesh.vertices, axis=1).mean() - 12.0) < 0.02
