"""Thesis ch. 2: how close scan -> align -> merge through the virtual rig comes to
the original mesh, on built-in skulls and real finch skulls.

    python experiments/scan_accuracy.py [-o experiments/out] [--cohort 5] [--finches 6]
                                        [--config my.toml]

Each specimen is scanned from the configured viewpoints (default noise and turntable
error), aligned from the rig's nominal poses and merged. Reported per specimen, in % of the
original's bounding-box diagonal, with exact point-to-triangle distances (20k samples each
way): the mean symmetric distance, the completeness (the share of the original's area
farther than 1 % from the merged mesh, i.e. lost), the share the scan points already miss,
and the median and worst alignment error against the true poses. Real skulls have inner
surfaces (the braincase seen through the foramen magnum) that no scanner outside can
reach: the share of the area that 42 noise-free views from all around (every 45 degrees of
azimuth, every 30 degrees of elevation) do not see is reported as ``hidden``, and the
symmetric distance is given again over the visible rest. Writes ``scan_accuracy.csv``.
"""

import argparse
import os
import tempfile
import time
import zlib
from pathlib import Path

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import numpy as np  # noqa: E402
import scipy.spatial  # noqa: E402
import trimesh  # noqa: E402

from fowljax.scan.align import align_views, pose_differences  # noqa: E402
from fowljax.config import data_dir, load_settings  # noqa: E402
from fowljax.io import load_mesh, write_csv  # noqa: E402
from fowljax.scan.merge import merge_views  # noqa: E402
from fowljax.data.phantom import load_cohort_spec, phantom_skull, sample_skulls  # noqa: E402
from fowljax.scan.capture import read_scan, scan_mesh  # noqa: E402
from fowljax.scan.rig.render import Camera, render_range, turntable_pose  # noqa: E402

FINCHES = ("C.PallidusA", "G.FortisA", "L.violaceaA", "T.BicolorA", "E.campestrisA",
           "C.flaveolaA")


def _distances(mesh, points):
    _, d, _ = trimesh.proximity.closest_point(mesh, points)
    return d


def visible_points(mesh, n_azimuth=8, elevations=(-90, -60, -30, 0, 30, 60, 90)):
    """Noise-free points of the mesh seen from every direction around it (orthographic-like
    narrow pinhole views at a long stand-off)."""
    v = mesh.vertices
    centre = 0.5 * (v.min(0) + v.max(0))
    rho = np.linalg.norm(v - centre, axis=1).max()
    camera = Camera.from_fov(400, 400, 10.0)
    stand_off = rho / np.sin(np.radians(4.5))
    out = []
    for e in elevations:
        for a in (0.0,) if abs(e) == 90 else np.arange(n_azimuth) * 360.0 / n_azimuth:
            pose = turntable_pose(a, e, centre, stand_off)
            r = render_range(v, mesh.triangles, pose, camera)
            out.append(r.points[r.mask] @ pose[:3, :3].T + pose[:3, 3])
    return np.concatenate(out)


def measure(name, mesh, settings, folder):
    """One specimen through the rig; the row of the table."""
    seed = (settings.scan.seed + zlib.crc32(name.encode())) % 2**32
    t0 = time.perf_counter()
    scan = scan_mesh(mesh, folder / name, settings, seed=seed,
                     turntable_error_deg=settings.scan.turntable_error_deg)
    t1 = time.perf_counter()
    views = read_scan(folder / name)
    aligned = align_views(views, scan.nominal_poses, settings.align)
    t2 = time.perf_counter()
    # The gauge view keeps its nominal pose, whose turntable error moves the whole scan
    # rigidly: compare in that view's true frame.
    anchor = scan.true_poses[0] @ np.linalg.inv(aligned.poses[0])
    poses = anchor @ aligned.poses
    merged = merge_views(views, poses, settings.merge).mesh
    t3 = time.perf_counter()
    ang, shift = pose_differences(aligned.poses, scan.true_poses)
    diag = float(np.linalg.norm(np.ptp(mesh.vertices, axis=0)))
    m0 = trimesh.Trimesh(mesh.vertices, mesh.triangles, process=False)
    m1 = trimesh.Trimesh(merged.vertices, merged.triangles, process=False)
    s0, _ = trimesh.sample.sample_surface(m0, 20_000, seed=0)
    s1, _ = trimesh.sample.sample_surface(m1, 20_000, seed=1)
    lost = _distances(m1, s0)
    extra = _distances(m0, s1)
    points = np.concatenate([v.with_pose(p).world_points() for v, p in zip(views, poses)])
    unseen = scipy.spatial.cKDTree(points).query(s0)[0]
    pct = 100.0 / diag
    hidden = scipy.spatial.cKDTree(visible_points(mesh)).query(s0)[0] * pct > 0.5
    return {"specimen": name, "diagonal": round(diag, 3),
            "symmetric_pct": round(0.5 * (lost.mean() + extra.mean()) * pct, 4),
            "symmetric_visible_pct": round(
                0.5 * (lost[~hidden].mean() + extra.mean()) * pct, 4),
            "hidden_pct_area": round(100 * np.mean(hidden), 2),
            "lost_pct_area": round(100 * np.mean(lost * pct > 1.0), 2),
            "unseen_pct_area": round(100 * np.mean(unseen * pct > 1.0), 2),
            "align_median_deg": round(float(np.median(ang[1:])), 3),
            "align_max_deg": round(float(ang.max()), 3),
            "align_median_shift_pct": round(float(np.median(shift[1:])) * pct, 4),
            "scan_s": round(t1 - t0, 1), "align_s": round(t2 - t1, 1),
            "merge_s": round(t3 - t2, 1)}


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("-o", "--output", type=Path, default=Path("experiments/out"))
    parser.add_argument("--cohort", type=int, default=5,
                        help="built-in skulls (of 24, evenly spread)")
    parser.add_argument("--finches", type=int, default=6, help=f"finch skulls (of {len(FINCHES)})")
    parser.add_argument("--config", type=Path, default=None)
    args = parser.parse_args()
    import jax

    jax.config.update("jax_enable_x64", True)  # as `fowljax run` does (ICP in float64)
    settings = load_settings(args.config)
    spec = load_cohort_spec()
    skulls = sample_skulls(spec)
    pick = np.unique(np.linspace(0, len(skulls) - 1, args.cohort).round().astype(int))
    specimens = [(name, phantom_skull(params, spec.voxel_size_mm).transformed(rot, shift))
                 for name, _, params, rot, shift in (skulls[k] for k in pick)]
    for name in FINCHES[:args.finches]:
        specimens.append((name, load_mesh(data_dir() / "finch-skulls" / f"{name}.stl")))
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for name, mesh in specimens:
            rows.append(measure(name, mesh, settings, Path(tmp)))
            print(", ".join(f"{k} {v}" for k, v in rows[-1].items()), flush=True)
    args.output.mkdir(parents=True, exist_ok=True)
    write_csv(args.output / "scan_accuracy.csv", rows, list(rows[0]))
    print(f"wrote {args.output / 'scan_accuracy.csv'}")


if __name__ == "__main__":
    main()
