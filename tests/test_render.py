"""The virtual scanner's renderer against closed forms, exact point-to-triangle distances
and trimesh's ray casting (fowljax/scan/rig/render.py)."""

import dataclasses
import math

import numpy as np
import pytest
import trimesh
from helpers import random_rotation, surface_distances

from fowljax.config import load_settings
from fowljax.io import load_mesh
from fowljax.scan.rig.render import (
    Camera,
    perturbed_pose,
    render_range,
    render_view,
    rig_for_mesh,
    turntable_pose,
    view_poses,
)

SCAN = load_settings().scan
SMALL = dataclasses.replace(SCAN, image_width=64, image_height=48)
CAM = Camera.from_fov(64, 48, 40.0)


def _square(centre, normal, half):
    """Two triangles: the square of half-size ``half`` about ``centre`` normal to
    ``normal``; returns (V, F, u, v) with u, v its in-plane unit axes."""
    n = np.asarray(normal, float) / np.linalg.norm(normal)
    u = np.cross(n, [0.0, 1.0, 0.0] if abs(n[1]) < 0.9 else [1.0, 0.0, 0.0])
    u /= np.linalg.norm(u)
    v = np.cross(n, u)
    c = np.asarray(centre, float)
    verts = np.array([c - half * u - half * v, c + half * u - half * v,
                      c + half * u + half * v, c - half * u + half * v])
    return verts, np.array([[0, 1, 2], [0, 2, 3]]), u, v


def _ray_plane(cam, centre, normal):
    """Closed form: ray parameter t (d with d_z = -1) and hit points of every pixel."""
    d = cam.rays()
    n = np.asarray(normal, float)
    t = (np.asarray(centre) @ n) / (d @ n)
    return t, t[..., None] * d


def test_camera_intrinsics_and_rays():
    cam = Camera.from_fov(640, 480, 12.0)
    assert cam.focal_px == pytest.approx(320.0 / math.tan(math.radians(6.0)), rel=1e-15)
    d = cam.unit_rays()
    assert np.allclose(np.linalg.norm(d, axis=-1), 1.0)
    # The outer pixel edges are at +-fov/2: pixel centres just inside.
    edge = math.atan((cam.width / 2 - 0.5) / cam.focal_px)
    assert math.degrees(math.atan2(d[240, -1, 0], -d[240, -1, 2])) == pytest.approx(
        math.degrees(edge), rel=1e-12)
    assert d[0, 320, 1] > 0 and d[-1, 320, 1] < 0     # row 0 is the top of the image


def test_turntable_poses_are_rigid_and_look_at_the_centre():
    centre, dist = np.array([1.0, -2.0, 3.0]), 50.0
    poses = view_poses(SCAN, centre, dist)
    assert poses.shape == (11, 4, 4)
    for pose, a, e in zip(poses, SCAN.view_azimuths_deg, SCAN.view_elevations_deg):
        r, t = pose[:3, :3], pose[:3, 3]
        assert np.allclose(r.T @ r, np.eye(3), atol=1e-14) and np.linalg.det(r) > 0
        a, e = math.radians(a), math.radians(e)
        expect = centre + dist * np.array([math.cos(e) * math.cos(a),
                                           math.cos(e) * math.sin(a), math.sin(e)])
        assert np.allclose(t, expect, atol=1e-12)
        assert np.allclose(t + dist * (r @ [0, 0, -1]), centre, atol=1e-12)  # optical axis
        assert abs(r[2, 0]) < 1e-15 and r[2, 1] > 0      # image x level, image y up
    top = turntable_pose(30.0, 90.0, centre, dist)       # straight down is still defined
    assert np.allclose(top[:3, :3] @ [0, 0, -1], [0, 0, -1], atol=1e-15)


def test_perturbed_pose_turns_by_exactly_the_error_about_the_centre():
    rng = np.random.default_rng(3)
    centre = np.array([5.0, 1.0, -2.0])
    pose = turntable_pose(45.0, 15.0, centre, 80.0)
    moved = perturbed_pose(pose, centre, 3.0, rng)
    d_r = moved[:3, :3] @ pose[:3, :3].T
    angle = math.degrees(math.acos((np.trace(d_r) - 1) / 2))
    assert angle == pytest.approx(3.0, rel=1e-10)
    assert np.linalg.norm(moved[:3, 3] - centre) == pytest.approx(80.0, rel=1e-12)


def test_plane_depth_matches_the_closed_form_ray_intersection():
    centre, normal = np.array([3.0, -2.0, -100.0]), np.array([0.3, -0.2, 1.0])
    verts, faces, u, v = _square(centre, normal, 30.0)
    view = render_range(verts, faces, np.eye(4), CAM)
    t, hits = _ray_plane(CAM, centre, normal)
    a, b = (hits - centre) @ u, (hits - centre) @ v
    inside = (np.abs(a) < 30.0 - 1e-6) & (np.abs(b) < 30.0 - 1e-6)
    outside = (np.abs(a) > 30.0 + 1e-6) | (np.abs(b) > 30.0 + 1e-6)
    assert inside.sum() > 500 and outside.sum() > 100
    assert view.mask[inside].all() and not view.mask[outside].any()
    r = t * np.linalg.norm(CAM.rays(), axis=-1)
    assert np.abs(view.ranges[inside] - r[inside]).max() < 1e-12 * 100
    assert np.abs(view.points[inside] - hits[inside]).max() < 1e-12 * 100
    cos_inc = abs(normal @ [0, 0, 1]) / np.linalg.norm(normal)
    assert view.cos_incidence[32, 24] == pytest.approx(
        abs(CAM.unit_rays()[32, 24] @ normal) / np.linalg.norm(normal), rel=1e-12)
    assert 0 < cos_inc < 1


def test_sphere_depth_and_silhouette_match_the_closed_form():
    radius, centre = 10.0, np.array([1.0, 2.0, -60.0])
    ico = trimesh.creation.icosphere(subdivisions=4, radius=radius)
    verts = ico.vertices + centre
    view = render_range(verts, ico.faces, np.eye(4), CAM)
    # Inscribed polyhedron: faces lie between the insphere of radius rin and the sphere.
    a, b, c = (ico.vertices[ico.faces[:, i]] for i in range(3))
    n = np.cross(b - a, c - a)
    rin = np.min(np.abs(np.einsum("ij,ij->i", n, a)) / np.linalg.norm(n, axis=1))
    d = CAM.unit_rays()
    proj = d @ centre
    miss2 = centre @ centre - proj ** 2          # squared ray-centre distance
    hit_outer = miss2 < radius ** 2
    hit_inner = miss2 < rin ** 2
    assert view.mask[hit_inner].all() and not view.mask[~hit_outer].any()
    r_outer = proj - np.sqrt(np.where(hit_outer, radius ** 2 - miss2, 0.0))
    r_inner = proj - np.sqrt(np.where(hit_inner, rin ** 2 - miss2, 0.0))
    m = hit_inner
    assert (view.ranges[m] >= r_outer[m] - 1e-9).all()
    assert (view.ranges[m] <= r_inner[m] + 1e-9).all()
    assert hit_inner.sum() > 200 and (radius - rin) / radius < 2e-3


def test_zbuffer_matches_trimesh_ray_casting_and_points_lie_on_the_surface():
    rng = np.random.default_rng(0)
    mesh = trimesh.creation.torus(major_radius=10.0, minor_radius=3.0, major_sections=32,
                                  minor_sections=16)
    verts = mesh.vertices @ random_rotation(rng).T
    pose = turntable_pose(30.0, 40.0, [0, 0, 0], 60.0)
    view = render_range(verts, mesh.faces, pose, CAM)
    origins = np.broadcast_to(pose[:3, 3], (CAM.height * CAM.width, 3))
    dirs = (CAM.unit_rays() @ pose[:3, :3].T).reshape(-1, 3)
    ref = trimesh.Trimesh(verts, mesh.faces, process=False)
    locs, ray_idx, _ = ref.ray.intersects_location(origins, dirs, multiple_hits=True)
    first = np.full(len(dirs), np.inf)
    np.minimum.at(first, ray_idx, np.linalg.norm(locs - origins[ray_idx], axis=1))
    first = first.reshape(CAM.height, CAM.width)
    both = view.mask & np.isfinite(first)
    assert both.sum() > 0.97 * max(view.mask.sum(), np.isfinite(first).sum())
    assert np.abs(view.ranges[both] - first[both]).max() < 1e-6 * 60
    world = view.points[view.mask] @ pose[:3, :3].T + pose[:3, 3]
    dist = surface_distances(verts, mesh.faces, world)
    assert dist.max() < 1e-9 * 26.0           # bounding-box scale of the torus


@pytest.mark.parametrize("name", ["finch", "bunny", "goat"])
def test_rig_frames_meshes_of_any_unit_and_points_lie_on_them(name, data_dir):
    path = {"finch": data_dir / "finch-skulls" / "G.FortisA.stl",
            "bunny": data_dir / "meshes" / "libigl_bunny.off",   # metres
            "goat": data_dir / "meshes" / "os_goathead.obj"}[name]
    mesh = load_mesh(path)
    settings = dataclasses.replace(SCAN, image_width=96, image_height=72)
    rig = rig_for_mesh(mesh.vertices, settings)
    ext = np.ptp(mesh.vertices, axis=0)
    diag = float(np.linalg.norm(ext))
    assert rig.noise == pytest.approx(SCAN.depth_noise_mm / rig.mm_per_unit)
    assert rig.stand_off * rig.mm_per_unit == pytest.approx(600.0)
    rows = []
    for k in range(len(settings.view_azimuths_deg)):
        pose = view_poses(settings, rig.centre, rig.stand_off)[k]
        view = render_view(mesh.vertices, mesh.triangles, rig, pose, noise=False)
        assert view.mask.sum() > 300
        r, c = np.nonzero(view.mask)
        rows.append(max(np.ptp(r), np.ptp(c) * 72 / 96))
        world = view.points[view.mask][::29] @ pose[:3, :3].T + pose[:3, 3]
        assert surface_distances(mesh.vertices, mesh.triangles, world).max() < 1e-9 * diag
        depth_mm = -view.points[view.mask][:, 2] * rig.mm_per_unit
        assert depth_mm.min() >= SCAN.working_distance_mm[0]
    assert max(rows) > 0.5 * 72      # the specimen fills the view, whatever its units
    real = rig_for_mesh(mesh.vertices, settings, units_mm=1.0)
    assert real.stand_off == pytest.approx(600.0) and real.mm_per_unit == 1.0


def test_occlusion_front_box_hides_the_back_box():
    front = trimesh.creation.box(extents=(20, 20, 20))
    back = trimesh.creation.box(extents=(60, 60, 60))
    verts = np.concatenate([front.vertices + [0, 0, -100], back.vertices + [0, 0, -150]])
    faces = np.concatenate([front.faces, back.faces + len(front.vertices)])
    view = render_range(verts, faces, np.eye(4), CAM)
    d = CAM.rays()
    in_front = (np.abs(d[..., 0] * 90) < 10 - 1e-6) & (np.abs(d[..., 1] * 90) < 10 - 1e-6)
    in_back = (np.abs(d[..., 0] * 120) < 30 - 1e-6) & (np.abs(d[..., 1] * 120) < 30 - 1e-6)
    depth = -view.points[..., 2]
    assert in_front.sum() > 100 and (in_back & ~in_front).sum() > 300
    assert view.mask[in_front].all() and np.allclose(depth[in_front], 90.0, atol=1e-12)
    outside_front = (np.abs(d[..., 0] * 90) > 10 + 1e-6) | (np.abs(d[..., 1] * 90) > 10 + 1e-6)
    ring = in_back & outside_front
    assert ring.sum() > 300 and view.mask[ring].all()
    assert np.allclose(depth[ring], 120.0, atol=1e-12)
    # The front box out of the window still hides the back box.
    cut = render_range(verts, faces, np.eye(4), CAM, window=(100.0, 200.0))
    assert not cut.mask[in_front].any()
    assert np.allclose(-cut.points[cut.mask][:, 2], 120.0, atol=1e-12)


def test_working_distance_window_keeps_exactly_the_depths_inside():
    centre, normal = np.array([0.0, 0.0, -110.0]), np.array([0.0, 1.0, 1.0])  # 45 deg slope
    verts, faces, _, _ = _square(centre, normal, 90.0)     # in front of the camera
    t, _ = _ray_plane(CAM, centre, normal)
    near, far = 100.0, 120.0
    view = render_range(verts, faces, np.eye(4), CAM, window=(near, far))
    keep = (t >= near + 1e-9) & (t <= far - 1e-9)
    drop = (t < near - 1e-9) | (t > far + 1e-9)
    assert keep.sum() > 200 and drop.sum() > 200
    assert view.mask[keep].all() and not view.mask[drop].any()


def test_grazing_dropout_removes_exactly_the_steep_pixels():
    normal = np.array([0.0, 1.0, 0.18])               # plane y + 0.18 z = -18, in front
    quad = [(x, -18.0 - 0.18 * z, z) for x, z in ((-500, -20), (500, -20), (500, -1000),
                                                   (-500, -1000))]
    verts, faces = np.array(quad, dtype=float), np.array([[0, 1, 2], [0, 2, 3]])
    d = CAM.unit_rays()
    angle = np.degrees(np.arccos(np.abs(d @ normal) / np.linalg.norm(normal)))
    limit = 80.0
    view = render_range(verts, faces, np.eye(4), CAM, grazing_deg=limit)
    seen = render_range(verts, faces, np.eye(4), CAM).mask
    keep, drop = seen & (angle < limit - 1e-9), seen & (angle > limit + 1e-9)
    assert keep.sum() > 200 and drop.sum() > 200
    assert view.mask[keep].all() and not view.mask[drop].any()
    assert np.allclose(view.cos_incidence[seen], np.cos(np.radians(angle[seen])), atol=1e-12)


def test_depth_noise_is_gaussian_along_the_ray_with_the_configured_std():
    verts, faces, _, _ = _square([0.0, 0.0, -100.0], [0.1, 0.0, 1.0], 100.0)
    sigma = 0.05
    exact = render_range(verts, faces, np.eye(4), CAM)
    noisy = render_range(verts, faces, np.eye(4), CAM, noise_std=sigma,
                         rng=np.random.default_rng(0))
    res = (noisy.ranges - exact.ranges)[exact.mask]
    n = res.size
    assert n == CAM.width * CAM.height
    assert abs(res.std() / sigma - 1.0) < 4.0 / math.sqrt(2 * n)
    assert abs(res.mean()) < 4.0 * sigma / math.sqrt(n)
    p = noisy.points[noisy.mask]
    assert np.abs(np.cross(p, CAM.unit_rays()[noisy.mask])).max() < 1e-12 * 100
    # The rig converts the configured mm to mesh units.
    rig = rig_for_mesh(verts, SMALL)
    assert rig.noise == pytest.approx(SCAN.depth_noise_mm / rig.mm_per_unit, rel=1e-15)


def test_render_rejects_bad_arguments():
    verts, faces, _, _ = _square([0, 0, -10.0], [0, 0, 1.0], 1.0)
    with pytest.raises(ValueError, match="pose"):
        render_range(verts, faces, np.eye(3), CAM)
    with pytest.raises(ValueError, match="triangles"):
        render_range(verts, faces[:, :2], np.eye(4), CAM)
    with pytest.raises(ValueError, match="grazing"):
        render_range(verts, faces, np.eye(4), CAM, grazing_deg=95.0)
    with pytest.raises(ValueError, match="no extent"):
        rig_for_mesh(np.zeros((4, 3)), SMALL)
    # Behind the camera: nothing rendered.
    behind = render_range(verts * [1, 1, -1], faces, np.eye(4), CAM)
    assert not behind.mask.any()
