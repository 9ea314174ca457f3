"""Pieces shared by the benchmarks (and, through tests/helpers.py, the tests)."""

import time

import jax
import numpy as np
import trimesh
from scipy.ndimage import maximum_filter1d

from fowljax.io import load_mesh


def best_time(fn, repeat):
    """Best wall time of ``fn()`` (its result blocked on) over ``repeat`` runs."""
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        best = min(best, time.perf_counter() - t0)
    return best


def finch_profile(path, bins=2000, offsets=(-0.4, -0.2, 0.0, 0.2, 0.4)):
    """A real, ordered, noisy curve: the upper envelope, in (x, z), of a finch skull's
    sections by planes of normal y (these files' mid-sagittal direction) through the centroid
    and offset by ``offsets`` mm (a thin slab bridges the mesh's holes): the segments sampled
    densely, binned along x, the highest point per bin, minus the few bins that fall more
    than 0.5 mm below their neighbours (an opening seen through)."""
    mesh = load_mesh(path)
    tm = trimesh.Trimesh(mesh.vertices, mesh.triangles, process=False)
    centre = mesh.vertices.mean(axis=0)
    seg = np.concatenate([
        trimesh.intersections.mesh_plane(tm, plane_normal=[0.0, 1.0, 0.0],
                                         plane_origin=centre + [0.0, dy, 0.0])
        for dy in offsets])[:, :, [0, 2]]
    s = np.linspace(0.0, 1.0, 64)[None, :, None]
    pts = (seg[:, :1] * (1.0 - s) + seg[:, 1:] * s).reshape(-1, 2)
    edges = np.linspace(pts[:, 0].min(), pts[:, 0].max(), bins + 1)
    b = np.clip(np.digitize(pts[:, 0], edges) - 1, 0, bins - 1)
    order = np.lexsort((-pts[:, 1], b))
    first = np.r_[True, b[order][1:] != b[order][:-1]]
    prof = pts[order][first]
    return prof[prof[:, 1] > maximum_filter1d(prof[:, 1], 25) - 0.5]
