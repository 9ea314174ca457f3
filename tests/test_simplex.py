"""Simplex angle and metric parameters against an independent circumsphere computation."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fowljax.core.dome import simplex_mesh
from fowljax.core._vec import Vec3
from fowljax.core.simplex import simplex_angle_vec, simplex_angles, simplex_node


def _reference(p, p1, p2, p3):
    """SPEC 3.1's definition, by linear algebra: circumcircle, circumsphere, barycentrics."""
    u, v = p2 - p1, p3 - p1
    a, b = np.linalg.solve([[u @ u, u @ v], [u @ v, v @ v]], [u @ u / 2, v @ v / 2])
    c = p1 + a * u + b * v
    r = np.linalg.norm(c - p1)
    pts = np.array([p1, p2, p3])
    o = np.linalg.solve(2 * (pts - p), (pts**2).sum(1) - p @ p)
    big_r = np.linalg.norm(o - p)
    n = np.cross(u, v)
    n /= np.linalg.norm(n)
    t = (p - p1) @ n
    sin = r / big_r * np.sign(t)
    cos = np.linalg.norm(c - o) / big_r * np.sign((c - o) @ n) * np.sign(t)
    q = p - t * n
    bary = np.linalg.lstsq(np.array([p1, p2, p3]).T, q, rcond=None)[0]
    return np.arctan2(sin, cos), bary / bary.sum()


def _random_tetrahedra(rng, n):
    out = []
    while len(out) < n:
        x = rng.normal(size=(4, 3))
        u, v = x[2] - x[1], x[3] - x[1]
        vol = abs(np.cross(u, v) @ (x[0] - x[1]))
        if vol > 1e-2 and np.linalg.norm(np.cross(u, v)) > 1e-2:
            out.append(x)
    return np.array(out)


def test_agrees_with_circumsphere_definition_on_random_tetrahedra():
    x = _random_tetrahedra(np.random.default_rng(0), 500)
    node = jax.jit(jax.vmap(simplex_node))(x[:, 0], x[:, 1], x[:, 2], x[:, 3])
    for i in range(len(x)):
        phi, bary = _reference(*x[i])
        assert float(node.phi[i]) == pytest.approx(phi, abs=1e-10)
        np.testing.assert_allclose(node.metric[i], bary, atol=1e-10)


@pytest.mark.parametrize("dtype, tol", [(np.float64, 1e-10), (np.float32, 2e-4)])
def test_angle_alone_agrees_with_circumsphere_definition(dtype, tol):
    x = _random_tetrahedra(np.random.default_rng(2), 500)
    cols = [Vec3.of(jnp.asarray(x[:, i].T, dtype)) for i in range(4)]
    phi = np.asarray(jax.jit(simplex_angle_vec)(*cols))
    ref = np.array([_reference(*x[i])[0] for i in range(len(x))])
    assert phi.dtype == dtype
    np.testing.assert_allclose(phi, ref, atol=tol)


def test_invariant_to_rotation_translation_and_scale():
    rng = np.random.default_rng(1)
    x = _random_tetrahedra(rng, 200)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    q *= np.sign(np.linalg.det(q))  # a rotation (a reflection would flip the orientation)
    y = 3.7 * x @ q.T + rng.normal(size=3)
    f = jax.vmap(simplex_node)
    a, b = f(*(x[:, i] for i in range(4))), f(*(y[:, i] for i in range(4)))
    np.testing.assert_allclose(a.phi, b.phi, atol=1e-11)
    np.testing.assert_allclose(a.metric, b.metric, atol=1e-11)


def test_sphere_angles_are_positive_and_equal_to_arcsin_r():
    s = simplex_mesh(4)
    node = simplex_angles(jnp.asarray(s.sphere), jnp.asarray(s.neighbours))
    # On the unit sphere the circumsphere is the sphere itself: sin(phi) = r / R = r.
    np.testing.assert_allclose(node.phi, np.arcsin(node.r), atol=1e-12)
    assert np.all(node.phi > 0)
    assert float(np.ptp(node.phi) / np.mean(node.phi)) < 0.2  # nearly equal (not exactly:
    # pentagon and hexagon cells differ slightly in size)


def test_flat_node_has_zero_angle_and_sign_follows_the_height():
    p1, p2, p3 = np.array([[1.0, 0, 0], [-0.5, 0.8, 0], [-0.5, -0.8, 0]])
    centre = (p1 + p2 + p3) / 3
    for h, sign in ((0.0, 0), (0.1, 1), (-0.1, -1)):
        node = simplex_node(centre + [0, 0, h], p1, p2, p3)
        assert np.sign(float(node.phi)) == sign
    np.testing.assert_allclose(simplex_node(centre, p1, p2, p3).metric, [1 / 3] * 3, atol=1e-15)


@pytest.mark.parametrize("case", ["flat", "nearly_flat", "on_circumcircle", "collinear",
                                  "coincident", "at_circumcentre"])
def test_no_nan_in_values_or_gradients(case):
    p1, p2, p3 = np.array([[1.0, 0, 0], [-0.5, np.sqrt(3) / 2, 0], [-0.5, -np.sqrt(3) / 2, 0]])
    p = np.zeros(3)
    if case == "nearly_flat":
        p = np.array([0.0, 0.0, 1e-9])
    elif case == "on_circumcircle":
        p = p1.copy()
    elif case == "collinear":
        p2, p3 = np.array([0.0, 0, 0]), np.array([-1.0, 0, 0])
        p = np.array([0.0, 0.3, 0.2])
    elif case == "coincident":
        p2 = p3 = p1.copy()
        p = np.array([0.0, 0.3, 0.2])
    elif case == "at_circumcentre":
        p = np.array([0.0, 0.0, 0.0])

    def total(x):
        node = simplex_node(x[0], x[1], x[2], x[3])
        return node.phi + node.metric.sum() + node.l + node.r + node.t

    x = jnp.asarray(np.array([p, p1, p2, p3]))
    assert np.isfinite(float(total(x)))
    assert np.all(np.isfinite(np.asarray(jax.grad(total)(x))))
