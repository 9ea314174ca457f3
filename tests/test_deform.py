"""The deformable 2-simplex mesh: against a plain NumPy implementation, and fitted to real
meshes in random poses (thesis 4.3.3-4.3.4, 4.7)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import numpy_reference, random_rotation, surface_distances

from fowljax.config import load_settings
from fowljax.core.results import RESULTS
from fowljax.core.closest import BOUNDED_CHUNK, spatial_order
from fowljax.core.deform import (External, Internal, Reverse, Search, Shape, Stop, deform,
                                 fit_forces, surface_model)
from fowljax.core.dome import simplex_mesh
from fowljax.core.frame import canonical_frame, canonical_order, to_frame
from fowljax.io import load_mesh

SAI = load_settings().sai
DOME = simplex_mesh(4)


STATIC = ("forces", "damping", "stop", "search")


def _fit(vertices, triangles, *, spring=True, max_steps=1000, search="fast",
         closest_point="vertex"):
    """A fit of ``max_steps`` steps by the thesis's stop rule alone (no stall rule)."""
    model, overflow = surface_model(vertices, triangles, rings=SAI.near_rings)
    assert not overflow
    run = jax.jit(deform, static_argnames=STATIC)
    return run(model, jnp.asarray(DOME.sphere), jnp.asarray(DOME.neighbours),
               fit_forces(SAI, spring=spring), damping=SAI.damping,
               stop=Stop(max_steps, SAI.stop_error),
               search=Search(search, SAI.full_search_every, closest_point))


@pytest.fixture(scope="module")
def bunny(data_dir):
    mesh = load_mesh(data_dir / "meshes" / "libigl_bunny.off")
    rng = np.random.default_rng(7)
    return mesh.transformed(random_rotation(rng), rng.normal(size=3) * 0.1)


def test_exact_search_matches_the_numpy_implementation_step_by_step(bunny):
    steps = 60
    # Both in the model's canonical frame (the frame itself is checked in test_frame.py).
    sol = _fit(bunny.vertices, bunny.triangles, max_steps=steps, search="exact")
    canonical = to_frame(bunny.vertices, canonical_frame(bunny.vertices, bunny.triangles))
    ref_positions, ref_errors, _ = numpy_reference()(
        canonical, DOME.neighbours, DOME.sphere, alpha=SAI.alpha, beta=SAI.beta,
        gamma=SAI.gamma, damping=SAI.damping, spring_constant=SAI.spring_constant,
        distance_threshold=SAI.distance_threshold, steps=steps,
        spring_tangential=SAI.spring_tangential, normalise=False)
    assert int(sol.steps) == steps and int(sol.result) == RESULTS.max_steps_reached
    np.testing.assert_allclose(sol.error_mean, ref_errors, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(sol.canonical, ref_positions, atol=1e-9)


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
    # The model stores the vertices in canonical, then spatial order: row k is vertex
    # order[k], and maps back to it through the frame.
    v = bunny.vertices
    first, _ = canonical_order(to_frame(v, canonical_frame(v, bunny.triangles)),
                               bunny.triangles)
    order = first[spatial_order(to_frame(v, canonical_frame(v, bunny.triangles))[first],
                                BOUNDED_CHUNK)]
    back = (np.asarray(model.points) * float(model.scale)) @ model.axes + model.centre
    np.testing.assert_allclose(back, v[order], atol=1e-6 * np.ptp(v))
    ring = trimesh.Trimesh(v, bunny.triangles, process=False).vertex_neighbors
    m = len(v)
    for k in range(0, m, 97):
        got = {int(order[j]) for j in model.near[k] if j < m}
        assert got == {int(order[k]), *ring[order[k]]}, k


def test_edge_statistics_are_those_of_the_undirected_edges(bunny):
    # The first step records the enclosing sphere's edges: recompute them with numpy from the
    # undirected edge list (each node's three neighbours, every edge once).
    sol = _fit(bunny.vertices, bunny.triangles, max_steps=1)
    canonical = to_frame(bunny.vertices, canonical_frame(bunny.vertices, bunny.triangles))
    radius = 1.02 * np.linalg.norm(canonical, axis=1).max()
    i = np.repeat(np.arange(len(DOME.neighbours)), 3)
    j = DOME.neighbours.reshape(-1)
    lengths = np.linalg.norm(DOME.sphere[i[i < j]] - DOME.sphere[j[i < j]], axis=1) * radius
    assert len(lengths) == 3 * len(DOME.sphere) // 2
    np.testing.assert_allclose(sol.edge_variance[0], lengths.var(), rtol=1e-9)
    np.testing.assert_allclose(sol.edge_cv[0], lengths.std() / lengths.mean(), rtol=1e-9)


def numpy_metric_deviation(p, neighbours):
    """Mean |e - 1/3| of the metric parameters (barycentric coordinates of each node's
    projection onto its neighbours' plane), by least squares in numpy."""
    q = p[neighbours]  # (n, 3 neighbours, 3)
    a = np.stack([q[:, 0] - q[:, 2], q[:, 1] - q[:, 2]], axis=2)  # (n, 3, 2)
    ata = np.einsum("nki,nkj->nij", a, a)
    atb = np.einsum("nki,nk->ni", a, p - q[:, 2])
    e = np.linalg.solve(ata, atb[..., None])[..., 0]
    metric = np.concatenate([e, 1 - e.sum(1, keepdims=True)], axis=1)
    return np.abs(metric - 1 / 3).mean()


def test_regularisation_phase_makes_the_fit_locally_regular_on_the_surface(max_head):
    # Beyond the thesis: after the fit, steps with the spring force off and a
    # stronger internal force slide the nodes along the surface toward metric 1/3.
    from fowljax.core.deform import regularise

    dome = simplex_mesh(3)
    model, _ = surface_model(max_head.vertices, max_head.triangles, rings=SAI.near_rings)
    stop = Stop(400, SAI.stop_error, SAI.stall_tolerance)
    fit = jax.jit(deform, static_argnames=STATIC)(
        model, jnp.asarray(dome.sphere), jnp.asarray(dome.neighbours), fit_forces(SAI),
        damping=SAI.damping, stop=stop)
    run = jax.jit(regularise, static_argnames=("forces", "damping", "steps"))
    forces = (External(SAI.alpha, SAI.distance_threshold), Internal(0.5))
    reg = run(model, fit.canonical, jnp.asarray(dome.neighbours), forces,
              damping=SAI.damping, steps=300)
    assert int(reg.steps) == 300 and int(reg.result) == RESULTS.max_steps_reached
    # The fit reports its nodes' exact nearest model vertices (numpy brute force), and the
    # phase started from them skips its first search and ends the same.
    pts, q = np.asarray(model.points)[np.asarray(model.mask)], np.asarray(fit.canonical)
    for rows in np.array_split(np.arange(len(q)), 16):
        d2 = ((q[rows, None, :] - pts[None, :, :]) ** 2).sum(-1)
        np.testing.assert_allclose(d2[np.arange(len(rows)), np.asarray(fit.nearest)[rows]],
                                   d2.min(1), rtol=1e-12)
    hinted = run(model, fit.canonical, jnp.asarray(dome.neighbours), forces,
                 damping=SAI.damping, steps=300, nearest=fit.nearest)
    np.testing.assert_array_equal(np.asarray(hinted.positions), np.asarray(reg.positions))
    before = numpy_metric_deviation(np.asarray(fit.positions), dome.neighbours)
    after = numpy_metric_deviation(np.asarray(reg.positions), dome.neighbours)
    assert after < 0.2 * before, (before, after)
    err_fit, err_reg = _surface_error(max_head, fit), _surface_error(max_head, reg)
    assert err_reg <= 1.1 * err_fit and err_reg <= 0.002, (err_fit, err_reg)


def test_shape_force_restores_the_height_of_a_target_angle():
    # Delingette's shape constraint (beyond SPEC 3.3): with its foot at the barycentre G, the
    # node gets the height h* whose simplex angle is phi*; the force is (h* - t) N. The
    # reference: circumcentre by a numpy linear solve, phi from SPEC 3.1's closed form.
    from fowljax.core._vec import Vec3
    from fowljax.core.forces import shape_force
    from fowljax.core.simplex import simplex_node_vec

    rng = np.random.default_rng(4)
    for _ in range(20):
        p1, p2, p3 = rng.normal(size=(3, 3))
        n = np.cross(p2 - p1, p3 - p1)
        n /= np.linalg.norm(n)
        a = np.stack([p2 - p1, p3 - p1, n])
        b = np.array([(p2 @ p2 - p1 @ p1) / 2, (p3 @ p3 - p1 @ p1) / 2, n @ p1])
        c = np.linalg.solve(a, b)  # equidistant from the corners, in their plane
        r, g = np.linalg.norm(c - p1), (p1 + p2 + p3) / 3
        l_g = np.linalg.norm(g - c)
        h_star, t_now = rng.uniform(-0.9, 0.9, size=2) * r
        phi_star = np.arctan2(2 * r * h_star, r * r - l_g * l_g - h_star * h_star)
        p = g + rng.normal(size=3) * 0.1 * r
        p = p - ((p - p1) @ n - t_now) * n  # at height t_now, the foot off G
        node = simplex_node_vec(*(Vec3.of(jnp.asarray(x)) for x in (p, p1, p2, p3)))
        f = np.asarray(shape_force(node, jnp.asarray(phi_star)).stack())
        np.testing.assert_allclose(f, (h_star - t_now) * n, atol=1e-10)
    # flat and degenerate neighbourhoods: finite values and gradients
    flat = [jnp.array([0.0, 0.0, 0.0]), jnp.array([1.0, 0.0, 0.0]), jnp.array([0.0, 1.0, 0.0])]
    for corners in (flat, [flat[0], flat[1], 2.0 * flat[1]]):
        def norm_of_force(z):
            node = simplex_node_vec(Vec3.of(jnp.array([0.3, 0.3, z])),
                                    *(Vec3.of(x) for x in corners))
            return jnp.sum(shape_force(node, jnp.asarray(0.2)).stack() ** 2)
        assert np.isfinite(float(norm_of_force(0.0)))
        assert np.isfinite(float(jax.grad(norm_of_force)(0.0)))


def test_shape_constraint_leaves_no_needle_node():
    # With the shape constraint in the regularisation phase no node stands far off its
    # neighbours' plane (|t| / r near 1 or above: a "needle" the inverse mapping cannot
    # rebuild), the fit stays on the surface and the mesh ends at least as regular (a cohort
    # skull, level 3; measured 0.96 -> 0.47; without the constraint the worst node wanders,
    # 0.73-1.57 over four skulls and 300-1000 steps, with it 0.40-0.51).
    from fowljax.core.deform import regularise
    from fowljax.core.simplex import simplex_angles
    from fowljax.data.phantom import load_cohort_spec, phantom_skull, sample_skulls

    spec = load_cohort_spec()
    _, _, shape, _, _ = next(iter(sample_skulls(spec)))
    skull = phantom_skull(shape, spec.voxel_size_mm)
    dome = simplex_mesh(3)
    model, _ = surface_model(skull.vertices, skull.triangles, rings=SAI.near_rings)
    nb = jnp.asarray(dome.neighbours)
    fit = jax.jit(deform, static_argnames=STATIC)(
        model, jnp.asarray(dome.sphere), nb, fit_forces(SAI), damping=SAI.damping,
        stop=Stop(1000, SAI.stop_error, SAI.stall_tolerance))
    run = jax.jit(regularise, static_argnames=("forces", "damping", "steps"))
    metric = (External(SAI.alpha, SAI.distance_threshold), Internal(0.5))
    plain = run(model, fit.canonical, nb, metric, damping=SAI.damping, steps=600)
    shaped = run(model, fit.canonical, nb, (*metric, Shape(0.3)), damping=SAI.damping,
                 steps=600)

    def needles(sol):
        node = simplex_angles(sol.positions, nb)
        return float(jnp.max(jnp.abs(node.t) / node.r))

    assert needles(plain) > 0.8  # the plain phase leaves a node beyond the bound below
    assert needles(shaped) < 0.8, needles(shaped)
    err = _surface_error(skull, shaped)
    assert np.isfinite(np.asarray(shaped.positions)).all() and err <= 0.002, err
    assert (numpy_metric_deviation(np.asarray(shaped.positions), dome.neighbours)
            <= numpy_metric_deviation(np.asarray(plain.positions), dome.neighbours))


def test_reverse_force_matches_a_numpy_loop():
    from fowljax.core.deform import reverse_force

    rng = np.random.default_rng(5)
    n, s, threshold = 40, 300, 0.3
    p = rng.normal(size=(3, n))
    normal = rng.normal(size=(3, n))
    normal /= np.linalg.norm(normal, axis=0)
    samples = rng.normal(size=(3, s))
    owner = rng.integers(0, n - 5, s)  # the last five nodes own no sample: no force
    for outward in (0.0, 1.0):
        got = np.asarray(jax.jit(reverse_force)(p, normal, samples, owner, threshold, outward))
        ref = np.zeros((3, n))
        for j in range(n):
            total, count = np.zeros(3), 0
            for k in np.flatnonzero(owner == j):
                d = samples[:, k] - p[:, j]
                dist = np.linalg.norm(d)
                g = 1.0 if dist <= threshold else (threshold / dist) ** 2  # eq. 4.4
                if d @ normal[:, j] > 0 or outward == 0:
                    total += g * d
                count += 1
            ref[:, j] = total / max(count, 1)
        np.testing.assert_allclose(got, ref, rtol=1e-12, atol=1e-14)
        assert not got[:, -5:].any()


def test_reverse_force_has_finite_derivatives():
    from fowljax.core.deform import reverse_force

    # Reverse mode through the force, with a sample exactly on its node (|V - P| = 0).
    rng = np.random.default_rng(2)
    p = rng.normal(size=(3, 6))
    normal = np.tile([[0.0], [0.0], [1.0]], (1, 6))
    samples = np.concatenate([p[:, :1], rng.normal(size=(3, 9))], axis=1)
    owner = np.array([0, 0, 1, 1, 2, 3, 3, 4, 5, 5])
    grad = jax.grad(lambda x, y: jnp.sum(reverse_force(x, normal, y, owner, 0.3, 1.0) ** 2),
                    argnums=(0, 1))(p, samples)
    assert all(np.isfinite(np.asarray(g)).all() for g in grad)
    # Forward mode through a whole fit (the loop's step count is dynamic: no reverse mode).
    dome = simplex_mesh(2)
    v, f = _sphere_with_spike()
    model, _ = surface_model(v, f, rings=1)
    forces = (*fit_forces(SAI), Reverse(SAI.alpha, 256))

    def positions(points):
        return deform(model._replace(points=points), jnp.asarray(dome.sphere),
                      jnp.asarray(dome.neighbours), forces, damping=SAI.damping,
                      stop=Stop(20, SAI.stop_error, SAI.stall_tolerance),
                      search=Search(full_search_every=10)).positions

    points = jnp.asarray(model.points)
    value, tangent = jax.jit(lambda x, t: jax.jvp(positions, (x,), (t,)))(
        points, jnp.asarray(rng.normal(size=points.shape)))
    assert np.isfinite(np.asarray(value)).all() and np.isfinite(np.asarray(tangent)).all()
    assert np.abs(np.asarray(tangent)).max() > 0


def _sphere_with_spike():
    import trimesh

    s = trimesh.creation.icosphere(subdivisions=4, radius=1.0)
    cone = trimesh.creation.cone(radius=0.25, height=1.6, sections=24,
                                 transform=trimesh.transformations.rotation_matrix(
                                     np.pi / 2, [0, 1, 0], [0, 0, 0]))
    cone.apply_translation([0.6, 0, 0])
    m = trimesh.util.concatenate([s, cone])
    return np.asarray(m.vertices), np.asarray(m.faces)


def test_reverse_force_reaches_the_bunny_s_ears(bunny):
    # Beyond the thesis: the thesis's F_ext pulls each node to its closest model point, so
    # the ears, closest to no node, are left out; model -> mesh pairs pull nodes onto them.
    from fowljax.core.dome import cell_triangles
    from fowljax.sai import fit_coverage

    plain = _fit(bunny.vertices, bunny.triangles)
    model, _ = surface_model(bunny.vertices, bunny.triangles, rings=SAI.near_rings)
    external, internal, *spring = fit_forces(SAI)
    forces = (external, internal, Reverse(SAI.alpha, 8192), *spring)
    run = jax.jit(deform, static_argnames=STATIC)
    rev = run(model, jnp.asarray(DOME.sphere), jnp.asarray(DOME.neighbours), forces,
              damping=SAI.damping, stop=Stop(1000, SAI.stop_error))
    tri = cell_triangles(DOME.cells)
    c0, c1 = (fit_coverage(np.asarray(s.positions), tri, bunny.vertices, bunny.triangles,
                           n_samples=20000) for s in (plain, rev))
    assert np.isfinite(np.asarray(rev.positions)).all()
    assert c1.forward_mean <= 0.002, c1.forward_mean  # still on the surface: 0.2 %
    assert c1.coverage_p95 < 0.25 * c0.coverage_p95, (c0.coverage_p95, c1.coverage_p95)
    assert c1.coverage_max < 0.75 * c0.coverage_max, (c0.coverage_max, c1.coverage_max)


def test_deform_starts_from_the_sphere_or_from_initial_positions_not_both():
    from fowljax.core.dome import geodesic_dome

    ball = geodesic_dome(2)
    model, _ = surface_model(ball.vertices, ball.triangles, rings=1)
    dome = simplex_mesh(1)
    sphere, nb = jnp.asarray(dome.sphere), jnp.asarray(dome.neighbours)
    for start in ({"sphere": sphere, "initial": sphere}, {"sphere": None, "initial": None}):
        with pytest.raises(ValueError, match="exactly one"):
            deform(model, start["sphere"], nb, fit_forces(SAI), damping=SAI.damping,
                   initial=start["initial"])
