"""Reconstruction on the real Stanford bunny scans: fowljax against Open3D, side by side.

    JAX_PLATFORMS=cpu python benchmarks/bench_reconstruct.py [--repeat 3] [--voxel-mm 0.5]

(a) Point-to-plane ICP of the scan pair bun045 -> bun000 (40k x 40k points), started from
    bun.conf's relative pose perturbed by a 5 degree rotation and a 5 mm translation (fixed
    seed): :func:`fowljax.core.icp.icp` against ``open3d.pipelines.registration.
    registration_icp`` with ``TransformationEstimationPointToPlane``, the same target normals
    (the range grid's, :func:`fowljax.data.rangeimage.grid_normals`) and the same correspondence
    distance. fowljax twice: an exact search every iteration, and the thesis's fast search
    (4.7.2; ``target_near`` = each target point's 16 nearest, an exact search every 10
    iterations). Time per iteration (all forced to run a fixed number of iterations, best
    of ``--repeat``; per call of 20 and, as the marginal cost, the time 40 add over 20)
    and, run to convergence, the inlier RMSE and the pose error against bun.conf's
    relative pose.
(b) Signed-distance merging of the 10 scans at bun.conf's poses at ``--voxel-mm``:
    :func:`fowljax.scan.merge.merge_views` against Open3D's ``t.geometry.VoxelBlockGrid`` (8^3
    blocks, truncation 4 voxels as in configs/thesis.toml). Open3D integrates depth images,
    so each scan's range-grid triangles are rasterised into a pinhole depth image (camera on
    the scan's +z axis 1.1 m away, looking along -z as the Cyberware does, pixels of half the
    voxel size at the object, finer than the scans, which gave Open3D its best accuracy
    here; rendering is not timed); its mesh is extracted with
    ``weight_threshold`` 0.5 so that surfaces seen by one scan are kept. Times after a
    warm-up (fowljax's jit compilation is reported separately), accuracy as the mean
    symmetric surface distance to ``bun_zipper.ply`` from exact point-to-triangle distances
    of 30k samples each way, and the peak resident memory of each merge in a fresh child
    process (``VmHWM``, the peak ``ru_maxrss`` reports; the child's peak before the merge,
    with the libraries loaded and the scans read from .npz copies, is printed too).

Timings on a shared machine are noisy: compare the ratios, rerun on a quiet one.
"""

import dataclasses
import argparse
import json
import os
import pathlib
import resource
import subprocess
import sys
import tempfile
import time

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import numpy as np  # noqa: E402
import trimesh  # noqa: E402

from fowljax.config import MergeSettings, data_dir, load_settings  # noqa: E402
from fowljax.io.meshfile import load_mesh  # noqa: E402
from fowljax.io.rangefile import read_conf_views  # noqa: E402
from fowljax.scan.merge import merge_views  # noqa: E402
from fowljax.data.rangeimage import grid_normals, range_triangles  # noqa: E402

BUNNY = data_dir() / "stanford-bunny"


def _memory_mb(field: str) -> float:
    """``VmHWM`` (peak) or ``VmRSS`` (now) of this process in MB, from /proc/self/status: the
    counters ``resource.getrusage`` reads, except that ``ru_maxrss`` carries the parent's
    peak over ``exec`` into a child, and VmHWM does not."""
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(field + ":"):
                return int(line.split()[1]) / 1024.0
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _settings(voxel_mm: float) -> MergeSettings:
    return dataclasses.replace(load_settings().merge, voxel_size_mm=voxel_mm)


def _exact_distances(vertices, triangles, points):
    mesh = trimesh.Trimesh(vertices, triangles, process=False)
    _, dist, _ = trimesh.proximity.closest_point(mesh, np.asarray(points))
    return dist


def symmetric_distance_mm(vertices, triangles, zipper, n=30_000) -> tuple[float, float, float]:
    """(symmetric mean, merged -> zipper mean, zipper -> merged mean) in mm (data in m)."""
    a, _ = trimesh.sample.sample_surface(trimesh.Trimesh(vertices, triangles, process=False),
                                         n, seed=1)
    b, _ = trimesh.sample.sample_surface(
        trimesh.Trimesh(zipper.vertices, zipper.triangles, process=False), n, seed=2)
    to_zip = _exact_distances(zipper.vertices, zipper.triangles, a).mean() * 1e3
    to_merged = _exact_distances(vertices, triangles, b).mean() * 1e3
    return 0.5 * (to_zip + to_merged), to_zip, to_merged


# ----------------------------------------------------------------------------------------
# (b) Open3D's VoxelBlockGrid on depth images rendered from the range grids.

CAMERA_DISTANCE = 1.1  # metres along the scan's +z: the Cyberware's perspective centre


def depth_image(view, pixel: float):
    """Rasterise the view's range-grid triangles into a pinhole depth image (camera at
    (0, 0, 1.1 m) in the scan frame looking along -z; camera x = scan x, y = -scan y).
    Returns (depth (h, w) float32 metres, 0 = none, intrinsic (3, 3), scan-to-camera (4, 4))."""
    p = view.sensor_points()
    tri = range_triangles(view)
    cam = np.stack([p[:, 0], -p[:, 1], CAMERA_DISTANCE - p[:, 2]], 1)
    f = CAMERA_DISTANCE / pixel
    u, v = f * cam[:, 0] / cam[:, 2], f * cam[:, 1] / cam[:, 2]
    cx, cy = 4 - np.floor(u.min()), 4 - np.floor(v.min())
    u, v = u + cx, v + cy
    w, h = int(np.ceil(u.max())) + 5, int(np.ceil(v.max())) + 5
    depth = np.full(h * w, np.inf)
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    u0, v0 = np.ceil(np.minimum.reduce([u[a], u[b], u[c]])).astype(int), \
        np.ceil(np.minimum.reduce([v[a], v[b], v[c]])).astype(int)
    den = (v[b] - v[c]) * (u[a] - u[c]) + (u[c] - u[b]) * (v[a] - v[c])
    ok = np.abs(den) > 1e-12
    span = int(np.ceil(np.max(np.ptp(np.stack([u[tri], v[tri]]), axis=2)))) + 1
    for du in range(min(span, 12)):
        for dv in range(min(span, 12)):
            pu, pv = u0 + du, v0 + dv
            la = ((v[b] - v[c]) * (pu - u[c]) + (u[c] - u[b]) * (pv - v[c])) / np.where(ok, den, 1)
            lb = ((v[c] - v[a]) * (pu - u[c]) + (u[a] - u[c]) * (pv - v[c])) / np.where(ok, den, 1)
            lc = 1 - la - lb
            inside = ok & (la >= 0) & (lb >= 0) & (lc >= 0)
            z = la * cam[a, 2] + lb * cam[b, 2] + lc * cam[c, 2]
            np.minimum.at(depth, (pv * w + pu)[inside], z[inside])
    depth = np.where(np.isfinite(depth), depth, 0.0).reshape(h, w).astype(np.float32)
    intrinsic = np.array([[f, 0, cx], [0, f, cy], [0, 0, 1.0]])
    scan_to_cam = np.diag([1.0, -1.0, -1.0, 1.0])
    scan_to_cam[2, 3] = CAMERA_DISTANCE
    return depth, intrinsic, scan_to_cam


def open3d_merge(frames, voxel: float, truncation_voxels: float):
    """Integrate (depth, intrinsic, extrinsic) frames; returns (vertices, faces, times)."""
    import open3d as o3d
    import open3d.core as o3c

    t0 = time.perf_counter()
    device = o3c.Device("CPU:0")
    vbg = o3d.t.geometry.VoxelBlockGrid(
        attr_names=("tsdf", "weight"), attr_dtypes=(o3c.float32, o3c.float32),
        attr_channels=((1), (1)), voxel_size=voxel, block_resolution=8, block_count=60_000,
        device=device)
    for depth, intrinsic, extrinsic in frames:
        img = o3d.t.geometry.Image(o3c.Tensor(depth))
        k = o3c.Tensor(intrinsic, o3c.float64)
        e = o3c.Tensor(extrinsic, o3c.float64)
        coords = vbg.compute_unique_block_coordinates(
            img, k, e, depth_scale=1.0, depth_max=3.0, trunc_voxel_multiplier=truncation_voxels)
        vbg.integrate(coords, img, k, e, depth_scale=1.0, depth_max=3.0,
                      trunc_voxel_multiplier=truncation_voxels)
    t1 = time.perf_counter()
    mesh = vbg.extract_triangle_mesh(weight_threshold=0.5)
    v = mesh.vertex.positions.numpy().astype(np.float64)
    f = mesh.triangle.indices.numpy().astype(np.int64)
    t2 = time.perf_counter()
    return v, f, {"integrate": t1 - t0, "extract": t2 - t1, "total": t2 - t0}


def open3d_frames(views, voxel: float):
    frames = []
    for view in views:
        depth, k, scan_to_cam = depth_image(view, 0.5 * voxel)
        extrinsic = scan_to_cam @ np.linalg.inv(view.pose)  # world -> camera
        frames.append((depth, k, extrinsic))
    return frames


# ----------------------------------------------------------------------------------------
# (a) ICP.


def _perturbation(seed=0, deg=5.0, mm=5.0):
    rng = np.random.default_rng(seed)
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    a = np.radians(deg)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    r = np.eye(3) + np.sin(a) * k + (1 - np.cos(a)) * k @ k
    d = rng.normal(size=3)
    t = np.eye(4)
    t[:3, :3], t[:3, 3] = r, d / np.linalg.norm(d) * mm * 1e-3
    return t


def pose_error(estimate, truth) -> tuple[float, float]:
    """(rotation angle in degrees, translation in mm) of estimate^-1 truth."""
    e = np.linalg.inv(estimate) @ truth
    angle = np.degrees(np.arccos(np.clip((np.trace(e[:3, :3]) - 1) / 2, -1, 1)))
    return float(angle), float(np.linalg.norm(e[:3, 3]) * 1e3)


def _evaluate(transform, src, tgt, normals, usable, max_distance):
    """The same yardstick for both: nearest usable target point (k-d tree) of every moved
    source point within ``max_distance``; (point RMSE, point-to-plane RMSE, inlier fraction)."""
    from scipy.spatial import cKDTree

    moved = src @ transform[:3, :3].T + transform[:3, 3]
    d, j = cKDTree(tgt[usable]).query(moved, distance_upper_bound=max_distance)
    ok = np.isfinite(d)
    r = np.sum((moved[ok] - tgt[usable][j[ok]]) * normals[usable][j[ok]], axis=1)
    return float(np.sqrt(np.mean(d[ok] ** 2))), float(np.sqrt(np.mean(r**2))), float(ok.mean())


def _marginal(best: dict, iterations: int) -> float:
    """Seconds per iteration beyond the first ``iterations`` (setup and the final exact
    evaluation cancel out)."""
    return (best[2 * iterations] - best[iterations]) / iterations


def bench_icp(views, repeat: int, iterations: int = 20, max_distance: float = 0.01):
    by_name = {v.name: v for v in views}
    target, source = by_name["bun000.ply"], by_name["bun045.ply"]
    tgt = target.world_points()
    n, ok = grid_normals(target)
    tn = n[target.mask] @ target.pose[:3, :3].T
    usable = ok[target.mask]
    src = source.sensor_points()
    truth = source.pose  # source sensor frame -> world (= target frame's world)
    init = _perturbation() @ truth
    print(f"(a) point-to-plane ICP bun045 -> bun000: {len(src)} x {len(tgt)} points, start "
          f"{pose_error(init, truth)[0]:.2f} deg / {pose_error(init, truth)[1]:.2f} mm from "
          f"bun.conf, max correspondence distance {max_distance * 1e3:.0f} mm")
    rows = {}
    import scipy.spatial

    from fowljax.core.icp import ICPOptions, ICPSearch, icp

    t = time.perf_counter()
    near = scipy.spatial.cKDTree(tgt).query(tgt, k=16)[1]  # the fast search's near sets
    print(f"    near sets of the target (16 nearest, cKDTree): {time.perf_counter() - t:.3f} s")
    base = dict(target_normals=np.where(usable[:, None], tn, 0.0), target_usable=usable,
                init=init)
    for name, kw in (("fowljax", base),
                     ("fowljax-fs", {**base, "search": ICPSearch(target_near=near,
                                                                 full_search_every=10)})):
        best = {}
        for its in (iterations, 2 * iterations):
            options = ICPOptions(max_distance, "point_to_plane", its, tolerance=0.0)
            icp(src, tgt, options, **kw)  # compile
            best[its] = np.inf
            for _ in range(repeat):
                t = time.perf_counter()
                sol = icp(src, tgt, options, **kw)
                np.asarray(sol.transform)
                best[its] = min(best[its], time.perf_counter() - t)
        conv = icp(src, tgt, ICPOptions(max_distance, "point_to_plane", 100, 1e-7), **kw)
        tf = np.asarray(conv.transform)
        rows[name] = (best[iterations] / iterations, _marginal(best, iterations),
                      *_evaluate(tf, src, tgt, tn, usable, max_distance),
                      *pose_error(tf, truth), int(conv.steps))
    import open3d as o3d

    reg = o3d.pipelines.registration
    s_pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(src))
    t_pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(tgt[usable]))
    t_pc.normals = o3d.utility.Vector3dVector(tn[usable])
    est = reg.TransformationEstimationPointToPlane()
    best = {}
    for its in (iterations, 2 * iterations):
        best[its] = np.inf
        for _ in range(repeat):
            t = time.perf_counter()
            reg.registration_icp(s_pc, t_pc, max_distance, init, est,
                                 reg.ICPConvergenceCriteria(relative_fitness=0.0,
                                                            relative_rmse=0.0, max_iteration=its))
            best[its] = min(best[its], time.perf_counter() - t)
    conv = reg.registration_icp(s_pc, t_pc, max_distance, init, est, reg.ICPConvergenceCriteria(
        relative_fitness=1e-7, relative_rmse=1e-7, max_iteration=100))
    tf = np.asarray(conv.transformation)
    rows["open3d"] = (best[iterations] / iterations, _marginal(best, iterations),
                      *_evaluate(tf, src, tgt, tn, usable, max_distance),
                      *pose_error(tf, truth), -1)
    print(f"    {'':10s} {'ms/iter':>8s} {'marginal':>8s} {'RMSE mm':>8s} {'plane mm':>8s} "
          f"{'inliers':>8s} {'rot deg':>8s} {'trans mm':>9s}   (pose error vs bun.conf)")
    for name, (per, marg, rmse, prmse, frac, rot, trans, it) in rows.items():
        extra = f"  {it} iterations to converge" if it >= 0 else ""
        print(f"    {name:10s} {per * 1e3:8.2f} {marg * 1e3:8.2f} {rmse * 1e3:8.4f} "
              f"{prmse * 1e3:8.4f} {frac:8.3f} {rot:8.4f} {trans:9.4f}{extra}")
    for name in ("fowljax", "fowljax-fs"):
        print(f"    time per iteration {name} / open3d: {rows[name][0] / rows['open3d'][0]:.2f}"
              f" (a call of {iterations}); marginal {rows[name][1] / rows['open3d'][1]:.2f}")
    print(f"    (ms/iter: a call of {iterations} fixed iterations, with its setup and final "
          f"evaluation, over {iterations}; marginal: the time {2 * iterations} iterations add "
          f"over {iterations}, per iteration)")
    print("    (fowljax-fs: the thesis's fast search, 4.7.2, over 16-nearest near sets, an "
          "exact search every 10 iterations)")


# ----------------------------------------------------------------------------------------


def child(mode: str, voxel_mm: float, folder: str) -> None:
    """Run one merge in this (fresh) process and print its peak memory as JSON. The views
    come from compact .npz copies (parsing the ASCII PLY files alone peaks above 1 GB)."""
    from fowljax.io.rangefile import read_range_npz

    views = [read_range_npz(p) for p in sorted(pathlib.Path(folder).glob("*.npz"))]
    settings = _settings(voxel_mm)
    voxel = voxel_mm * 1e-3
    frames = open3d_frames(views, voxel) if mode == "open3d" else None
    before = _memory_mb("VmHWM")
    if mode == "fowljax":
        merge_views(views, None, settings, units_per_mm=1e-3)
    else:
        open3d_merge(frames, voxel, settings.truncation_voxels)
    print(json.dumps({"before_mb": before, "peak_mb": _memory_mb("VmHWM")}))


def bench_merge(views, zipper, voxel_mm: float, repeat: int):
    settings = _settings(voxel_mm)
    voxel = voxel_mm * 1e-3
    print(f"(b) merging the 10 scans ({sum(v.n_points for v in views)} points) at "
          f"{voxel_mm} mm voxels, truncation {settings.truncation_voxels} voxels")
    t = time.perf_counter()
    merge_views(views, None, settings, units_per_mm=1e-3)
    first = time.perf_counter() - t
    best, res = np.inf, None
    for _ in range(repeat):
        t = time.perf_counter()
        res = merge_views(views, None, settings, units_per_mm=1e-3)
        best = min(best, time.perf_counter() - t)
    frames = open3d_frames(views, voxel)
    o_best, o_times, o_mesh = np.inf, None, None
    for _ in range(repeat):
        v, f, times = open3d_merge(frames, voxel, settings.truncation_voxels)
        if times["total"] < o_best:
            o_best, o_times, o_mesh = times["total"], times, (v, f)
    ours = symmetric_distance_mm(res.mesh.vertices, res.mesh.triangles, zipper)
    theirs = symmetric_distance_mm(*o_mesh, zipper)
    mem = {}
    from fowljax.io.rangefile import write_range_npz

    with tempfile.TemporaryDirectory() as folder:
        for i, view in enumerate(views):
            write_range_npz(pathlib.Path(folder) / f"{i:02d}.npz", view)
        for mode in ("fowljax", "open3d"):
            out = subprocess.run([sys.executable, __file__, "--child", mode, "--voxel-mm",
                                  str(voxel_mm), "--folder", folder], capture_output=True,
                                 text=True, check=True)
            mem[mode] = json.loads(out.stdout.strip().splitlines()[-1])
    st = res.stats
    stages = ", ".join(f"{k} {v:.3f}" for k, v in st.timings.items() if k != "total")
    print(f"    fowljax: {best:.3f} s (first call with jit compilation {first:.1f} s; {stages}); "
          f"{st.n_blocks} blocks, {st.n_pairs} view-block pairs, "
          f"{res.mesh.n_triangles} triangles")
    print(f"    open3d:  {o_best:.3f} s (integrate {o_times['integrate']:.3f}, extract "
          f"{o_times['extract']:.3f}); {len(o_mesh[1])} triangles")
    print(f"    {'':10s} {'sym mm':>8s} {'->zip':>8s} {'zip->':>8s} {'time s':>8s} "
          f"{'peak MB':>8s} {'(before)':>9s}")
    for name, acc, tm in (("fowljax", ours, best), ("open3d", theirs, o_best)):
        m = mem[name]
        print(f"    {name:10s} {acc[0]:8.4f} {acc[1]:8.4f} {acc[2]:8.4f} {tm:8.3f} "
              f"{m['peak_mb']:8.0f} {m['before_mb']:9.0f}")
    print(f"    time fowljax / open3d: {best / o_best:.2f};  accuracy fowljax / open3d: "
          f"{ours[0] / theirs[0]:.2f};  peak memory fowljax: {mem['fowljax']['peak_mb']:.0f} MB "
          f"({'under' if mem['fowljax']['peak_mb'] < 4096 else 'OVER'} 4 GB)")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--voxel-mm", type=float, default=0.5)
    ap.add_argument("--child", choices=("fowljax", "open3d"), help=argparse.SUPPRESS)
    ap.add_argument("--folder", help=argparse.SUPPRESS)
    ap.add_argument("--skip-icp", action="store_true")
    args = ap.parse_args()
    if args.child:
        child(args.child, args.voxel_mm, args.folder)
        return
    import jax

    jax.config.update("jax_enable_x64", True)
    views = read_conf_views(BUNNY / "bun.conf")
    zipper = load_mesh(BUNNY / "bun_zipper.ply")
    print(f"jax {jax.__version__} on {jax.devices()[0].platform}; {os.cpu_count()} CPUs; "
          f"load average {os.getloadavg()[0]:.1f}")
    if not args.skip_icp:
        bench_icp(views, args.repeat)
    bench_merge(views, zipper, args.voxel_mm, args.repeat)


if __name__ == "__main__":
    main()
