"""The alignment stage on the real bunny scans (thesis 2.2; SPEC 1): pairwise ICP and the
simultaneous multi-view refinement from perturbed bun.conf poses, compared with bun.conf."""

import dataclasses
import os
import subprocess
import sys

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from fowljax.scan.align import (AlignError, align_directory, align_views, overlapping_pairs,
                                pair_residuals, perturb_poses, pose_differences)
from fowljax.config import load_settings
from fowljax.io.rangefile import read_conf, read_conf_views, write_conf, write_range_npz

MM = 1e-3  # the bunny is in metres

SETTINGS = dataclasses.replace(load_settings().align, icp_method="point_to_point",
                               icp_max_steps=50, icp_tolerance=1e-6,
                               multiview_max_steps=30, robust_loss="lorentzian",
                               robust_scale_mm=0.5, association="auto")
SETTINGS_P2PLANE = dataclasses.replace(SETTINGS, icp_method="point_to_plane")
OVERLAP = dict(min_overlap=SETTINGS.min_overlap, source_step=SETTINGS.overlap_source_step,
               target_step=SETTINGS.overlap_target_step)


@pytest.fixture(scope="module")
def bunny(data_dir):
    conf = read_conf(data_dir / "stanford-bunny" / "bun.conf")
    return read_conf_views(data_dir / "stanford-bunny" / "bun.conf"), conf


def _centroids(views, poses):
    return np.array([v.sensor_points().mean(0) @ p[:3, :3].T + p[:3, 3]
                     for v, p in zip(views, poses)])


def test_perturbation_is_exactly_five_degrees_and_five_mm(bunny):
    views, conf = bunny
    centres = _centroids(views, conf.poses)
    start = perturb_poses(conf.poses, 5.0, 5 * MM, seed=0, fixed=0, centres=centres)
    np.testing.assert_array_equal(start[0], conf.poses[0])
    for i in range(1, len(views)):
        rel = start[i] @ np.linalg.inv(conf.poses[i])
        angle = np.rad2deg(Rotation.from_matrix(rel[:3, :3]).magnitude())
        moved = rel[:3, :3] @ centres[i] + rel[:3, 3]
        assert angle == pytest.approx(5.0) and np.linalg.norm(moved - centres[i]) == \
            pytest.approx(5 * MM)
    ang, _ = pose_differences(start, conf.poses)
    np.testing.assert_allclose(ang[1:], 5.0)


@pytest.mark.heavy  # the same target through `fowljax align`: below, by default
def test_bunny_multiview_alignment_from_perturbed_poses(bunny):
    views, conf = bunny
    start = perturb_poses(conf.poses, 5.0, 5 * MM, seed=0, fixed=0,
                          centres=_centroids(views, conf.poses))
    result = align_views(views, start, dataclasses.replace(SETTINGS_P2PLANE,
                                                           multiview_source_step=4),
                         fixed=0, units_per_mm=MM)
    pairs, _ = overlapping_pairs(views, conf.poses, max_distance=1.5 * MM, **OVERLAP)
    reference = pair_residuals(views, conf.poses, pairs, max_distance=MM, source_step=4).mean()
    lines = []
    for name, poses in (("start", start), ("pairwise", result.pairwise_poses),
                        ("multiview", result.poses)):
        ang, tr = pose_differences(poses, conf.poses, fixed=0)
        res = pair_residuals(views, poses, pairs, max_distance=MM, source_step=4).mean()
        lines.append((name, np.median(ang[1:]), np.median(tr[1:]) / MM, ang.max(),
                      tr.max() / MM, res / MM))
    print(f"\nbun.conf mean point-to-plane residual over {len(pairs)} overlapping ordered "
          f"pairs: {reference / MM:.4f} mm")
    for name, a, t, amax, tmax, res in lines:
        print(f"{name:9s}: median {a:.4f} deg, {t:.4f} mm (max {amax:.4f} deg, {tmax:.4f} mm);"
              f" residual {res:.4f} mm")
    _, a, t, _, _, res = lines[2]
    assert a <= 0.25 and t <= 0.35
    assert res <= reference / MM * 1.001
    assert result.steps >= 1 and np.isfinite(result.residuals).all()


# Three overlapping views, every fourth point: the shapes (and so the compiled programs) of
# the reduced tests below, `fowljax align` on them, and docs/API.md.
PICK = [0, 1, 7]  # bun000, bun045, bun315


def test_align_directory_round_trip_and_errors(bunny, tmp_path):
    """Three overlapping views (subsampled, as .npz) through the CLI's function."""
    views, conf = bunny
    pick = PICK
    names = []
    for i in pick:
        name = views[i].name.replace(".ply", ".npz")
        write_range_npz(tmp_path / name, views[i].subsampled(4))
        names.append(name)
    poses = conf.poses[pick]
    start = perturb_poses(poses, 2.0, 2 * MM, seed=3, fixed=0,
                          centres=_centroids([views[i] for i in pick], poses))
    write_conf(tmp_path / "in.conf", names, start, camera=conf.camera)
    result = align_directory(tmp_path, tmp_path / "in.conf", tmp_path / "out.conf", SETTINGS,
                             units_per_mm=MM)
    out = read_conf(tmp_path / "out.conf")
    assert out.names == names
    np.testing.assert_allclose(out.poses, result.poses, atol=1e-8)
    ang, tr = pose_differences(out.poses, poses)
    assert ang.max() < 0.3 and tr.max() < 0.5 * MM

    far = [v.subsampled(4) for v in (views[0], views[1])]
    moved = conf.poses[:2].copy()
    moved[1, :3, 3] += 1.0  # a metre away: overlaps nothing
    with pytest.raises(AlignError, match="overlap"):
        align_views(far, moved, SETTINGS, units_per_mm=MM)


# --- `fowljax align` with the units read off the scans (the bunny is in metres) ---------

def _align_cli(directory, conf_in, conf_out):
    """``fowljax align`` with no unit flag: the refined poses and what it printed."""
    result = subprocess.run([sys.executable, "-m", "fowljax", "align", str(directory), "--conf",
                             str(conf_in), "-o", str(conf_out)], capture_output=True,
                            text=True, timeout=900, env={**os.environ, "JAX_PLATFORMS": "cpu"})
    assert result.returncode == 0, result.stderr
    return read_conf(conf_out).poses, result.stdout


@pytest.fixture(scope="module")
def from_perturbed(data_dir, bunny, tmp_path_factory):
    """bun.conf's poses moved by 5 degrees about the world origin and 5 mm, aligned."""
    views, conf = bunny
    folder = tmp_path_factory.mktemp("perturbed")
    start = perturb_poses(conf.poses, 5.0, 5 * MM, seed=0, fixed=0)
    write_conf(folder / "start.conf", conf.names, start, camera=conf.camera)
    poses, out = _align_cli(data_dir / "stanford-bunny", folder / "start.conf",
                            folder / "out.conf")
    return start, poses, out


@pytest.mark.slow
def test_align_reads_metres_off_the_bunny_scans_and_reaches_bun_conf(bunny, from_perturbed):
    _, conf = bunny
    _, poses, out = from_perturbed
    assert "units: metres, from the scans' extent 0." in out and " mm (pairwise" in out
    ang, tr = pose_differences(poses, conf.poses)
    assert np.median(ang[1:]) <= 0.25 and np.median(tr[1:]) <= 0.35 * MM, (
        np.median(ang[1:]), np.median(tr[1:]) / MM)


def test_align_started_at_bun_conf_ends_where_the_perturbed_start_does(bunny):
    # bun.conf is not where the multi-view alignment ends: it moves those poses, to the
    # same poses as from a start 3 degrees and 3 mm away.
    views, conf = bunny
    scans = [views[i].subsampled(4) for i in PICK]
    truth = conf.poses[PICK]
    start = perturb_poses(truth, 3.0, 3 * MM, seed=5, fixed=0)
    poses = [align_views(scans, p, SETTINGS, units_per_mm=MM).poses for p in (truth, start)]
    ang, tr = pose_differences(poses[0], poses[1])
    assert ang.max() <= 1e-3 and tr.max() <= 1e-3 * MM, (ang.max(), tr.max() / MM)
    moved, shift = pose_differences(poses[0], truth)
    assert moved.max() > 0.05 and shift.max() > 0.05 * MM, (moved, shift / MM)


@pytest.mark.slow
def test_the_bunny_in_millimetres_gives_the_same_poses_scaled(bunny, tmp_path):
    # Three overlapping views (every fourth point) from a start 3 degrees and 3 mm off, as the
    # scans are (metres) and rescaled to millimetres: the units read off each, the same poses
    # (scaled).
    views, conf = bunny
    pick = PICK
    start = perturb_poses(conf.poses[pick], 3.0, 3 * MM, seed=5, fixed=0)
    poses = {}
    for unit, factor in (("metres", 1.0), ("millimetres", 1e3)):
        folder = tmp_path / unit
        folder.mkdir()
        names = []
        for i in pick:
            names.append(views[i].name.replace(".ply", ".npz"))
            view = views[i].subsampled(4)
            write_range_npz(folder / names[-1],
                            dataclasses.replace(view, points=view.points * factor))
        scaled = start.copy()
        scaled[:, :3, 3] *= factor
        write_conf(folder / "start.conf", names, scaled, camera=conf.camera)
        poses[unit], out = _align_cli(folder, folder / "start.conf", folder / "out.conf")
        assert f"units: {unit}, from the scans' extent" in out
    scaled = poses["metres"].copy()
    scaled[:, :3, 3] *= 1e3
    ang, tr = pose_differences(poses["millimetres"], scaled)
    assert ang.max() <= 1e-4 and tr.max() <= 1e-4, (ang.max(), tr.max())
    ang, tr = pose_differences(poses["metres"], conf.poses[pick])
    assert ang.max() <= 0.5 and tr.max() <= 0.5 * MM, (ang.max(), tr.max() / MM)


def test_the_trim_key_reaches_the_pairwise_icp(bunny, monkeypatch):
    # [align] icp_trim (1 = the thesis's every inlier, the ICP's own default) is what the
    # closest-point pairwise ICP runs with, at the schedule's first distance (not run here).
    import fowljax.scan.align as align
    from fowljax.core.icp import ICPOptions

    assert load_settings().align.icp_trim == ICPOptions(0.0).trim
    seen = []

    def record(source, target, options, **kwargs):
        seen.append(options)
        raise RuntimeError("recorded")

    monkeypatch.setattr(align, "icp", record)
    views, conf = bunny
    trimmed = dataclasses.replace(SETTINGS, association="closest", icp_trim=0.8)
    with pytest.raises(RuntimeError, match="recorded"):
        align_views(views[:2], conf.poses[:2], trimmed, units_per_mm=MM)
    assert seen[0].trim == 0.8 and seen[0].method == "point_to_point"
    assert seen[0].max_distance == pytest.approx(trimmed.closest_distances_mm[0] * MM)
