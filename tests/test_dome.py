"""Geodesic dome and dual 2-simplex mesh: counts, adjacency, orientation (thesis 4.3.2)."""

import numpy as np
import pytest
import scipy.spatial

from fowljax.core.dome import cell_triangles, geodesic_dome, icosahedron, simplex_mesh


@pytest.mark.parametrize("level", range(7))
def test_dome_counts_and_sphere(level):
    v, f = geodesic_dome(level)
    assert len(f) == 20 * 4**level
    assert len(v) == 2 + 10 * 4**level  # Euler: V - E + F = 2 with E = 3F/2
    np.testing.assert_allclose(np.linalg.norm(v, axis=1), 1.0, atol=1e-14)
    normals = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    assert np.all(np.einsum("ij,ij->i", normals, v[f].mean(axis=1)) > 0)  # counter-clockwise


def test_icosahedron_is_regular():
    v, f = icosahedron()
    lengths = np.linalg.norm(v[f] - v[f[:, [1, 2, 0]]], axis=2)
    np.testing.assert_allclose(lengths, lengths[0, 0], rtol=1e-14)
    # Its hull has the same 20 faces.
    hull = scipy.spatial.ConvexHull(v)
    assert {tuple(sorted(s)) for s in hull.simplices} == {tuple(sorted(t)) for t in f}


@pytest.mark.parametrize("level", [0, 1, 2, 3, 4])
def test_simplex_mesh_adjacency_and_orientation(level):
    s = simplex_mesh(level)
    n = 20 * 4**level
    assert s.sphere.shape == (n, 3) and s.neighbours.shape == (n, 3)
    nb = s.neighbours
    # Exactly three distinct neighbours, none itself, symmetric adjacency.
    assert np.all((nb[:, 0] != nb[:, 1]) & (nb[:, 1] != nb[:, 2]) & (nb[:, 0] != nb[:, 2]))
    assert not np.any(nb == np.arange(n)[:, None])
    pairs = {(i, j) for i in range(n) for j in nb[i]}
    assert all((j, i) in pairs for i, j in pairs)
    # Neighbours are the three nearest nodes on the sphere (independent: a k-d tree).
    _, nearest = scipy.spatial.cKDTree(s.sphere).query(s.sphere, k=4)
    assert np.all(np.sort(nearest[:, 1:], axis=1) == np.sort(nb, axis=1))
    # Counter-clockwise seen from outside: the neighbours' triangle normal points outward.
    p = s.sphere[nb]
    normal = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    assert np.all(np.einsum("ij,ij->i", normal, s.sphere) > 0)


def test_level_4_has_5120_nodes_and_12_pentagons():
    s = simplex_mesh(4)
    assert s.n_nodes == 5120
    sizes = (s.cells >= 0).sum(axis=1)
    assert np.sum(sizes == 5) == 12 and np.sum(sizes == 6) == len(sizes) - 12
    # Every node lies in exactly three cells (one per corner of its dome triangle).
    assert np.all(np.bincount(s.cells[s.cells >= 0], minlength=5120) == 3)


def test_cells_are_counter_clockwise_rings_of_adjacent_nodes():
    s = simplex_mesh(3)
    for cell in s.cells:
        ring = cell[cell >= 0]
        for a, b in zip(ring, np.roll(ring, -1)):
            assert b in s.neighbours[a]
    tri = cell_triangles(s.cells)
    assert len(tri) == 12 * 3 + (len(s.cells) - 12) * 4
    p = s.sphere[tri]
    normal = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    assert np.all(np.einsum("ij,ij->i", normal, p.mean(axis=1)) > 0)


def test_bad_level():
    with pytest.raises(ValueError, match="0..6"):
        simplex_mesh(7)
