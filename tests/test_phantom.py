"""The built-in cohort of phantom skulls: closed, symmetric, deterministic; breeds of very
different sizes (a bantam to a large game bird); a smooth stop."""

import dataclasses

import numpy as np
import pytest
import scipy.spatial
import skimage.measure
import trimesh

from fowljax.data.cohort import write_cohort
from fowljax.data.mesh import mesh_info
from fowljax.data.phantom import (
    _bounds,
    builtin_cohort,
    load_cohort_spec,
    phantom_skull,
    sample_skulls,
    skull_sdf,
)

# The thesis's cohort (ch. 3.2): breed -> number of specimens.
THESIS_BREEDS = {"gifu": 5, "syamo": 5, "satsuma": 5, "kosyamo": 4, "wl": 5}


@pytest.fixture(scope="module")
def cohort(builtin):
    return builtin


@pytest.fixture(scope="module")
def infos(cohort):
    return [mesh_info(s.mesh) for s in cohort]


def test_breeds_and_counts_are_the_thesiss(cohort):
    assert cohort.group_counts() == THESIS_BREEDS
    assert len(cohort) == 24
    assert {s.metadata["label"] for s in cohort} == {
        "Gifu-Jidori", "Syamo", "Satsuma-Dori", "Ko-Syamo", "White Leghorn"}


def test_every_skull_is_one_closed_manifold_surface_of_genus_2(cohort, infos):
    for s, info in zip(cohort, infos):
        t = trimesh.Trimesh(s.mesh.vertices, s.mesh.triangles, process=False)
        assert t.is_watertight and t.is_winding_consistent, s.name
        assert info.manifold and info.n_components == 1, s.name
        # Naris and interorbital fenestra: two through-holes (trimesh's Euler number).
        assert t.euler_number == -2 and info.genus == 2, s.name
        assert t.volume > 0, f"{s.name}: faces must point outward"
        assert 20_000 <= info.n_triangles <= 100_000, s.name
        assert 35.0 < info.diagonal < 110.0, f"{s.name}: not a fowl skull in millimetres"


def test_grid_scales_with_the_skull(infos):
    # voxel_size_mm x size: a bantam and a large game bird get about as many triangles.
    n = np.array([info.n_triangles for info in infos])
    assert 40_000 <= n.min() and n.max() <= 85_000
    assert n.max() / n.min() < 1.4


def test_breeds_differ_in_size_as_the_real_breeds_do(infos, cohort):
    size = np.array([info.volume ** (1 / 3) for info in infos])
    groups = np.array(cohort.groups)
    # The size factor of the sampling is the skull's overall size.
    factor = np.array([s.metadata["size"] for s in cohort])
    assert np.corrcoef(size, factor)[0, 1] > 0.97
    # Ko-Syamo (a bantam) smallest, Syamo (a large game bird) largest, the others between.
    mean = {g: size[groups == g].mean() for g in THESIS_BREEDS}
    assert min(mean, key=mean.get) == "kosyamo" and max(mean, key=mean.get) == "syamo"
    assert size.max() / size.min() > 1.5
    # The mid-sized breeds overlap in size, so size alone is a poor classifier:
    # leave-one-out nearest neighbour on size.
    ranges = {g: (size[groups == g].min(), size[groups == g].max()) for g in THESIS_BREEDS}
    for g in ("gifu", "satsuma", "wl"):
        others = [(a, b) for h, (a, b) in ranges.items() if h != g]
        lo, hi = ranges[g]
        assert any(a <= hi and lo <= b for a, b in others), f"{g} does not overlap in size"
    d = np.abs(size[:, None] - size[None, :]) + np.diag(np.full(len(size), np.inf))
    accuracy = np.mean(groups[d.argmin(axis=1)] == groups)
    assert accuracy < 2 / 3


def test_the_stop_is_a_smooth_concavity_not_a_crease():
    """The mid-sagittal outline (zero contour of the implicit function at y = 0, skimage)
    resampled every 1 mm x size: between the frontal region and the bill it turns by less
    than 0.2 rad per step (radius of curvature above 5 mm x size)."""
    spec = load_cohort_spec()
    for name, _, p, _, _ in sample_skulls(spec):
        if not name.endswith("01"):
            continue
        step = 0.08 * p.size
        lo, hi = _bounds(p, 1.0)
        lo[0], lo[2] = 0.1 * p.cranium_length, -0.2 * p.vault_height  # the stop's window
        x, z = np.meshgrid(np.arange(lo[0], hi[0], step), np.arange(lo[2], hi[2], step),
                           indexing="ij")
        f = skull_sdf(np.stack([x.ravel(), 0 * x.ravel(), z.ravel()], 1), p).reshape(x.shape)
        c = max(skimage.measure.find_contours(f, 0.0), key=len)
        pts = lo[[0, 2]] + c * step
        s = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))]
        t = np.arange(0.0, s[-1], 1.0 * p.size)
        q = np.stack([np.interp(t, s, pts[:, i]) for i in range(2)], 1)
        a, b = q[1:-1] - q[:-2], q[2:] - q[1:-1]
        turn = np.abs(np.arctan2(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0], np.sum(a * b, 1)))
        mid = q[1:-1]
        stop = (mid[:, 0] > 0.2 * p.cranium_length) & (mid[:, 0] < 1.2 * p.cranium_length) & (
            mid[:, 1] > 0.0)
        assert stop.sum() > 10, name
        assert turn[stop].max() < 0.2, f"{name}: the stop turns {turn[stop].max():.2f} rad/mm"


def test_poses_are_random_and_recorded(cohort):
    spec = load_cohort_spec()
    name, _, params, rotation, translation = sample_skulls(spec)[0]
    s = cohort[name]
    canonical = phantom_skull(params, spec.voxel_size_mm)
    np.testing.assert_allclose(s.mesh.vertices, canonical.vertices @ rotation.T + translation)
    np.testing.assert_allclose(rotation @ rotation.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(rotation) == pytest.approx(1.0)
    # No two specimens share an orientation.
    rotations = np.array([s.metadata["rotation"] for s in cohort])
    angles = [np.arccos(np.clip((np.trace(a.T @ b) - 1) / 2, -1, 1))
              for i, a in enumerate(rotations) for b in rotations[i + 1:]]
    assert min(angles) > 1e-3


def test_canonical_skull_is_mirror_symmetric():
    spec = load_cohort_spec()
    params = sample_skulls(spec)[5][2]
    voxel = spec.voxel_size_mm * params.size  # the grid scales with the skull
    v = phantom_skull(params, spec.voxel_size_mm).vertices
    dist, _ = scipy.spatial.cKDTree(v).query(v * [1.0, -1.0, 1.0])
    assert dist.max() < voxel
    assert dist.mean() < 0.25 * voxel


def test_same_seed_gives_byte_identical_files_and_another_seed_differs(cohort, tmp_path):
    full = load_cohort_spec()
    one_each = dataclasses.replace(
        full, breeds=tuple((n, dataclasses.replace(p, count=1)) for n, p in full.breeds))
    write_cohort(cohort, tmp_path / "a")
    write_cohort(builtin_cohort(spec=one_each), tmp_path / "b")
    write_cohort(builtin_cohort(seed=full.seed + 1, spec=one_each), tmp_path / "c")
    for breed in THESIS_BREEDS:
        name = f"{breed}01.ply"
        assert (tmp_path / "a" / name).read_bytes() == (tmp_path / "b" / name).read_bytes()
        assert (tmp_path / "a" / name).read_bytes() != (tmp_path / "c" / name).read_bytes()
    table = (tmp_path / "a" / "specimens.csv").read_text().splitlines()
    assert table[0].startswith("name,group,file,label,size,cranium_length")
    assert len(table) == 25

