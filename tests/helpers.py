"""Shared test helpers: independent references and small fixtures' building blocks."""

import sys
from pathlib import Path

import numpy as np
import trimesh

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"


def numpy_reference():
    """The plain NumPy deformable-surface implementation in benchmarks/numpy_deform.py."""
    if str(BENCHMARKS) not in sys.path:
        sys.path.insert(0, str(BENCHMARKS))
    from numpy_deform import numpy_deform

    return numpy_deform


def surface_distances(vertices, triangles, points):
    """Exact point-to-triangle distances of ``points`` to the mesh (trimesh, rtree)."""
    mesh = trimesh.Trimesh(vertices, triangles, process=False)
    _, dist, _ = trimesh.proximity.closest_point(mesh, np.asarray(points))
    return dist


def random_rotation(rng):
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    return q * np.sign(np.linalg.det(q))
