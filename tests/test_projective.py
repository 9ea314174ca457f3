"""Projective data association (Blais & Levine; Rusinkiewicz & Levoy 2001) on pinhole range
grids: the pinhole fit, the association against a hand-written numpy projection, pairwise
and multi-view recovery of known motions of rendered views, the non-pinhole fallback, and
scan -> align -> merge of a built-in skull (thesis 2.1-2.3; SPEC 1)."""

import dataclasses

import numpy as np
import pytest
import trimesh
from helpers import surface_distances

from fowljax.scan.align import AlignError, align_views, pose_differences, view_intrinsics
from fowljax.config import load_settings
from fowljax.core.projective import (PinholeGrids, ProjectiveOptions, multiview_projective,
                                     projective_icp, projective_nearest)
from fowljax.io import load_mesh
from fowljax.io.rangefile import read_conf_views
from fowljax.data.rangeimage import RangeImage, fit_pinhole, grid_normals
from fowljax.scan.rig.render import Camera, render_range, turntable_pose

SETTINGS = dataclasses.replace(load_settings().align, icp_method="point_to_plane",
                               icp_max_steps=50, icp_tolerance=1e-6,
                               multiview_max_steps=30, robust_loss="lorentzian",
                               robust_scale_mm=0.5, association="auto")
CAMERA = Camera.from_fov(160, 120, 12.0)


@pytest.fixture(scope="module")
def finch(data_dir):
    return load_mesh(data_dir / "finch-skulls" / "C.PallidusA.stl")


def _views(mesh, azimuths, elevations, camera=CAMERA, noise=0.0, seed=0):
    v = mesh.vertices
    centre = 0.5 * (v.min(0) + v.max(0))
    rho = np.linalg.norm(v - centre, axis=1).max()
    stand_off = rho / np.sin(0.9 * camera.half_fov_min)
    rng = np.random.default_rng(seed)
    out = []
    for a, e in zip(azimuths, elevations):
        pose = turntable_pose(a, e, centre, stand_off)
        r = render_range(v, mesh.triangles, pose, camera, noise_std=noise, rng=rng)
        out.append(RangeImage(r.points, r.mask, pose, name=f"a{a:g}e{e:g}",
                              viewpoint=np.zeros(3)))
    return out, centre


def _flat(views):
    h, w = views[0].shape
    nrm = [grid_normals(v) for v in views]
    return (np.stack([v.points.reshape(h * w, 3) for v in views]),
            np.stack([n.reshape(h * w, 3) for n, _ in nrm]),
            np.stack([ok.reshape(h * w) for _, ok in nrm]), nrm)


def test_fit_pinhole_recovers_the_camera_and_rejects_other_grids(finch, data_dir):
    (view,), _ = _views(finch, [30.0], [15.0], noise=0.01)
    fit = fit_pinhole(view)
    assert fit is not None
    np.testing.assert_allclose([fit.focal_px, fit.cx, fit.cy],
                               [CAMERA.focal_px, CAMERA.cx, CAMERA.cy], rtol=1e-9, atol=1e-9)
    sub = fit_pinhole(view.subsampled(2))  # pixel (i, j) there is (2i, 2j) here
    np.testing.assert_allclose([sub.focal_px, sub.cx, sub.cy],
                               [CAMERA.focal_px / 2, CAMERA.cx / 2, CAMERA.cy / 2], rtol=1e-9)
    # an orthographic grid (x, y linear in the pixel, z free) is not a pinhole grid
    i, j = np.mgrid[0:40, 0:50].astype(float)
    ortho = np.stack([0.1 * j, -0.1 * i, -5.0 - np.sin(i / 7.0) - 0.2 * j / 50], axis=2)
    assert fit_pinhole(RangeImage(ortho, np.ones((40, 50), bool))) is None
    # nor are the Stanford Cyberware scans (orthographic sweep in x)
    bunny = read_conf_views(data_dir / "stanford-bunny" / "bun.conf")[:2]
    assert fit_pinhole(bunny[0]) is None and view_intrinsics(bunny) is None


@pytest.mark.parametrize("window", [0, 1])
def test_projective_nearest_matches_a_numpy_projection(finch, window):
    (view,), _ = _views(finch, [0.0], [15.0])
    fit = fit_pinhole(view)
    h, w = view.shape
    grid = view.points.reshape(-1, 3)
    usable = view.mask.reshape(-1).copy()
    usable[::7] = False  # some pixels may not end a pair
    rng = np.random.default_rng(1)
    pts = view.points[view.mask] + rng.normal(scale=0.2, size=(view.n_points, 3))
    pts = np.concatenate([pts, [[0.0, 0.0, 1.0], [1e4, 0.0, -1.0]]])  # behind; far outside
    mask = np.ones(len(pts), bool)
    mask[3] = False
    pix, d2 = projective_nearest(pts, mask, grid, usable, fit.intrinsics, (h, w), window)
    pix, d2 = np.asarray(pix), np.asarray(d2)
    # by hand: j = cx + f x / (-z), i = cy - f y / (-z), nearest centre, then the window
    f, cx, cy = CAMERA.focal_px, CAMERA.cx, CAMERA.cy
    for k in range(len(pts)):
        x, y, z = pts[k]
        best, best_d = h * w, np.inf
        if mask[k] and z < 0:
            j0, i0 = int(np.rint(cx + f * x / -z)), int(np.rint(cy - f * y / -z))
            for di in range(-window, window + 1):
                for dj in range(-window, window + 1):
                    i, j = i0 + di, j0 + dj
                    if 0 <= i < h and 0 <= j < w and usable[i * w + j]:
                        d = np.sum((pts[k] - grid[i * w + j]) ** 2)
                        if d < best_d:
                            best, best_d = i * w + j, d
        assert pix[k] == best, k
        if best < h * w:
            assert d2[k] == pytest.approx(best_d, rel=1e-12)
        else:
            assert np.isinf(d2[k])
    assert pix[3] == h * w and pix[-2] == h * w and pix[-1] == h * w
    assert (pix < h * w).mean() > 0.8


def _motion(deg, shift, centre, seed):
    rng = np.random.default_rng(seed)
    axis = rng.normal(size=3)
    r = trimesh.transformations.rotation_matrix(np.deg2rad(deg), axis, centre)
    d = rng.normal(size=3)
    r[:3, 3] += shift * d / np.linalg.norm(d)
    return r


def test_projective_icp_recovers_a_known_motion_between_rendered_views(finch):
    camera = Camera.from_fov(320, 240, 12.0)
    views, centre = _views(finch, [0.0, 40.0], [15.0, 30.0], camera=camera)
    grids, gn, use, nrm = _flat(views)
    intr = view_intrinsics(views)
    src = views[1]
    n1, ok1 = nrm[1]
    p = src.points[ok1] @ src.pose[:3, :3].T + src.pose[:3, 3]  # true world points
    n = n1[ok1] @ src.pose[:3, :3].T

    def undo(motion):
        """The source moved by ``motion``; what is left of it after ICP."""
        sol = projective_icp(p @ motion[:3, :3].T + motion[:3, 3], n @ motion[:3, :3].T,
                             np.ones(len(p), bool),
                             PinholeGrids(grids, gn, use, intr, views[0].shape),
                             np.stack([v.pose for v in views]),
                             ProjectiveOptions(max_distance=2.0, max_steps=100,
                                               tolerance=0.0, step_tolerance=1e-7,
                                               robust_loss="none", robust_scale=1.0,
                                               normal_cos=0.95, window=0),
                             active=[True, False])
        assert int(sol.result) == 0 and int(sol.steps) < 100
        assert float(sol.fitness) > 0.3 and float(sol.plane_rmse) < 0.01
        est = np.asarray(sol.transform) @ motion  # identity when the motion is undone
        ang = np.rad2deg(np.arccos(np.clip((np.trace(est[:3, :3]) - 1) / 2, -1, 1)))
        return est, ang, np.linalg.norm(est[:3, :3] @ centre + est[:3, 3] - centre)

    est, ang, moved = undo(_motion(2.0, 0.4, centre, seed=3))  # start 2 deg, 0.4 mm off
    assert ang < 0.03 and moved < 5e-3  # deg, mm, on a ~40 mm skull
    # the same fixed point from the true pose: what is left is the method's (small) bias
    est0, _, _ = undo(np.eye(4))
    np.testing.assert_allclose(est, est0, atol=2e-5)


def test_multiview_projective_recovers_perturbed_poses(finch):
    az = [0.0, 72.0, 144.0, 216.0, 288.0, 0.0]
    el = [15.0, 15.0, 15.0, 15.0, 15.0, 70.0]
    views, centre = _views(finch, az, el, camera=Camera.from_fov(320, 240, 12.0))
    grids, gn, use, nrm = _flat(views)
    k, n = len(views), 3000
    pts, nn, mask = np.zeros((k, n, 3)), np.zeros((k, n, 3)), np.zeros((k, n), bool)
    for i, (v, (nv, ok)) in enumerate(zip(views, nrm)):
        idx = np.linspace(0, ok.sum() - 1, min(n, ok.sum())).astype(int)
        pts[i, :len(idx)], nn[i, :len(idx)], mask[i, :len(idx)] = v.points[ok][idx], \
            nv[ok][idx], True
    true = np.stack([v.pose for v in views])
    start = np.stack([true[0]] + [_motion(1.0, 0.2, centre, seed=10 + i) @ true[i]
                                  for i in range(1, k)])
    pairs = np.array([(i, j) for i in range(k) for j in range(k) if i != j])
    sol = multiview_projective(pts, nn, mask,
                               PinholeGrids(grids, gn, use, view_intrinsics(views),
                                            views[0].shape), start, pairs,
                               ProjectiveOptions(max_distance=1.5, max_steps=60,
                                                 tolerance=0.0, step_tolerance=1e-3,
                                                 robust_loss="none", robust_scale=1.0,
                                                 normal_cos=0.95, window=0), fixed=0)
    ang, _ = pose_differences(np.asarray(sol.poses), true)
    a0, _ = pose_differences(start, true)
    assert a0[1:].min() > 0.99 and ang.max() < 0.03
    assert int(sol.result) == 0 and int(sol.steps) < 60


def test_non_pinhole_views_take_the_closest_point_path(data_dir, finch, monkeypatch):
    import fowljax.scan.align as align

    bunny = [v.subsampled(4) for v in read_conf_views(data_dir / "stanford-bunny" /
                                                      "bun.conf")[:2]]
    poses = np.stack([v.pose for v in bunny])
    with pytest.raises(AlignError, match="pinhole"):
        align_views(bunny, poses, dataclasses.replace(SETTINGS, association="projective"),
                    units_per_mm=1e-3)
    with pytest.raises(ValueError, match="association"):
        align_views(bunny, poses, dataclasses.replace(SETTINGS, association="nearest"))

    class Taken(Exception):
        pass

    def path(name):
        def stop(*args, **kwargs):
            raise Taken(name)
        return stop

    monkeypatch.setattr(align, "_pairwise", path("closest"))
    monkeypatch.setattr(align, "_align_projective", path("projective"))
    with pytest.raises(Taken, match="closest"):
        align_views(bunny, poses, SETTINGS, units_per_mm=1e-3)  # auto
    rendered, _ = _views(finch, [0.0, 40.0], [15.0, 15.0])
    rposes = np.stack([v.pose for v in rendered])
    with pytest.raises(Taken, match="projective"):
        align_views(rendered, rposes, SETTINGS)  # auto
    with pytest.raises(Taken, match="closest"):
        align_views(rendered, rposes, dataclasses.replace(SETTINGS, association="closest"))


@pytest.mark.slow
def test_scan_align_merge_of_a_cohort_skull_within_half_a_percent(tmp_path):
    """A built-in skull through the virtual scanner (11 views, default noise, the configured
    turntable error), aligned from the nominal poses and merged: within 0.5 % of the
    bounding-box diagonal (mean symmetric exact distance, 20k samples each way)."""
    from fowljax.scan.merge import merge_views
    from fowljax.data.phantom import load_cohort_spec, phantom_skull, sample_skulls
    from fowljax.scan.capture import read_scan, scan_mesh

    spec = load_cohort_spec()
    _, _, params, rot, shift = next(iter(sample_skulls(spec)))
    mesh = phantom_skull(params, spec.voxel_size_mm).transformed(rot, shift)
    settings = load_settings()
    assert settings.scan.turntable_error_deg >= 2.0
    scan = scan_mesh(mesh, tmp_path / "scan", settings, seed=5,
                     turntable_error_deg=settings.scan.turntable_error_deg)
    views = read_scan(tmp_path / "scan")
    result = align_views(views, scan.nominal_poses, settings.align)
    ang, _ = pose_differences(result.poses, scan.true_poses)
    a0, _ = pose_differences(scan.nominal_poses, scan.true_poses)
    assert a0.max() > 2.0 and np.median(ang[1:]) < 0.1 and ang.max() < 0.5
    # the gauge view keeps its nominal pose, whose turntable error moves the whole scan
    # rigidly (no alignment can see it): compare in that view's true frame
    anchor = scan.true_poses[0] @ np.linalg.inv(result.poses[0])
    merged = merge_views(views, anchor @ result.poses, settings.merge).mesh
    v, f = mesh.vertices, mesh.triangles
    diag = np.linalg.norm(v.max(0) - v.min(0))
    m0 = trimesh.Trimesh(v, f, process=False)
    m1 = trimesh.Trimesh(merged.vertices, merged.triangles, process=False)
    s0, _ = trimesh.sample.sample_surface(m0, 20_000, seed=0)
    s1, _ = trimesh.sample.sample_surface(m1, 20_000, seed=1)
    dist = 0.5 * (surface_distances(merged.vertices, merged.triangles, s0).mean()
                  + surface_distances(v, f, s1).mean())
    assert dist <= 0.005 * diag, (dist, diag)

