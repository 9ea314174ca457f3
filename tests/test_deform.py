"""The deformable 2-simplex mesh: against a plain NumPy implementation, and fitted to real
meshes in random poses (thesis 4.3.3-4.3.4, 4.7)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import numpy_reference, random_rotation, surface_distances

from fowljax.config import load_settings
from fowljax.core._results import RESULTS
from fowljax.core.deform import DeformParams, deform, surface_model
from fowljax.core.dome import simplex_mesh
from fowljax.io import load_mesh

SAI = load_settings().sai
DOME = simplex_mesh(4)


def _fit(vertices, triangles, *, spring=True, max_steps=1000, **kw):
    model, overflow = surface_model(vertices, triangles, rings=SAI.near_rings)
    assert not overflow
    params = DeformParams.from_settings(SAI, spring=spring)
    run = jax.jit(deform, static_argnames=("max_steps", "search", "full_search_every",
                                           "closest_point"))
    return run(model, jnp.asarray(DOME.sphere), jnp.asarray(DOME.neighbours), params,
               max_steps=max_steps, **kw)


@pytest.fixture(scope="module")
def bunny(data_dir):
    mesh = load_mesh(data_dir / "meshes" / "libigl_bunny.off")
    rng = np.random.default_rng(7)
    return mesh.transformed(random_rotation(rng), rng.normal(size=3) * 0.1)


def test_exact_search_matches_the_numpy_implementation_step_by_step(bunny):
    steps = 60
    sol = _fit(bunny.vertices, bunny.triangles, max_steps=steps, search="exact")
    ref_positions, ref_errors, _ = numpy_reference()(
        bunny.vertices, DOME.neighbours, DOME.sphere, alpha=SAI.alpha, beta=SAI.beta,
        gamma=SAI.gamma, damping=SAI.damping, spring_constant=SAI.spring_constant,
        distance_threshold=SAI.distance_threshold, steps=steps,
        spring_tangential=SAI.spring_tangential)
    assert int(sol.steps) == steps and int(sol.result) == RESULTS.max_steps_reached
    np.testing.assert_allclose(sol.error_mean, ref_errors, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(sol.positions, ref_positions, atol=1e-9 * 0.2)


@pytest.fixture(scope="module")
def max_head(data_dir):
    mesh = load_mesh(data_dir / "meshes" / "libigl_decimated-max.obj")
    rng = np.random.default_rng(11)
    return mesh.transformed(random_rotation(rng), rng.normal(size=3) * 50.0)


def _surface_error(mesh, sol):
    d = surface_distances(mesh.vertices, mesh.triangles, np.asarray(sol.positions))
    return d.mean() / np.linalg.norm(np.ptp(mesh.vertices, axis=0))


@pytest.mark.parametrize("which", ["bunny", "max_head"])
def test_fits_real_meshes_in_random_poses(which, request):
    mesh = request.getfixturevalue(which)
    conventional = _fit(mesh.vertices, mesh.triangles, spring=False, search="exact")
    spring = _fit(mesh.vertices, mesh.triangles, spring=True, search="exact")
    fast = _fit(mesh.vertices, mesh.triangles, spring=True, search="fast")
    errors = {}
    for name, sol in (("conventional", conventional), ("spring", spring), ("fast", fast)):
        assert np.isfinite(np.asarray(sol.positions)).all(), name
        assert int(sol.steps) == 1000
        errors[name] = _surface_error(mesh, sol)
        assert errors[name] <= 0.002, (name, errors[name])  # 0.2 % of the diagonal
    # The spring force (eq. 4.12) at least halves the edge lengths' coefficient of variation
    # at an external error (thesis 4.8.1: node to closest model point) within 10 % of the
    # conventional method's.
    assert float(spring.error_mean[-1]) == pytest.approx(float(conventional.error_mean[-1]),
                                                         rel=0.1)
    assert float(spring.edge_cv[-1]) <= 0.5 * float(conventional.edge_cv[-1])
    # The fast neighbourhood search reaches the exact search's final error (within 5 %).
    assert float(fast.error_mean[-1]) == pytest.approx(float(spring.error_mean[-1]), rel=0.05)


def test_triangle_closest_points_fit_closer_than_vertices(bunny):
    vertex = _fit(bunny.vertices, bunny.triangles, closest_point="vertex")
    triangle = _fit(bunny.vertices, bunny.triangles, closest_point="triangle")
    assert _surface_error(bunny, triangle) < _surface_error(bunny, vertex)


def test_one_ring_near_sets_hold_each_vertex_and_its_edge_neighbours(bunny):
    import trimesh

    model, overflow = surface_model(bunny.vertices, bunny.triangles, rings=1)
    assert not overflow
    ring = trimesh.Trimesh(bunny.vertices, bunny.triangles, process=False).vertex_neighbors
    m = len(bunny.vertices)
    for i in range(0, m, 97):
        got = {int(j) for j in model.near[i] if j < m}
        assert got == {i, *ring[i]}, i


def test_edge_statistics_are_those_of_the_undirected_edges(bunny):
    # The first step records the enclosing sphere's edges: recompute them with numpy from the
    # undirected edge list (each node's three neighbours, every edge once).
    sol = _fit(bunny.vertices, bunny.triangles, max_steps=1)
    v = bunny.vertices
    scale = np.linalg.norm(np.ptp(v, axis=0))
    radius = 1.02 * np.linalg.norm(v - v.mean(axis=0), axis=1).max() / scale
    i = np.repeat(np.arange(len(DOME.neighbours)), 3)
    j = DOME.neighbours.reshape(-1)
    lengths = np.linalg.norm(DOME.sphere[i[i < j]] - DOME.sphere[j[i < j]], axis=1) * radius
    assert len(lengths) == 3 * len(DOME.sphere) // 2
    np.testing.assert_allclose(sol.edge_variance[0], lengths.var(), rtol=1e-9)
    np.testing.assert_allclose(sol.edge_cv[0], lengths.std() / lengths.mean(), rtol=1e-9)
