"""Dense correspondences from a matched SAI pair and the Procrustes distance of the nodes
they pair up: exact cases of the dome's symmetry, closed forms for similar copies, scipy's
optimal rotation for noisy ones, and finite values and gradients for degenerate input."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import random_rotation
from scipy.spatial.transform import Rotation

from fowljax.core.correspond import form_distance, matched_nodes, node_distance
from fowljax.core.dome import simplex_mesh
from fowljax.core.frame import mirror_nodes

LEVEL = 2


@pytest.fixture(scope="module")
def nodes():
    """A bumpy ellipsoid read off the dome's nodes (a fitted mesh of that dome)."""
    s = simplex_mesh(LEVEL).sphere
    return s * np.array([2.0, 1.2, 0.8]) * (1 + 0.2 * np.sin(3 * s[:, :1]))


def test_matched_nodes_at_a_symmetry_of_the_dome_are_the_nodes_renumbered(nodes):
    x = jnp.asarray(nodes)
    np.testing.assert_allclose(matched_nodes(x, jnp.eye(3), LEVEL), nodes, atol=1e-12)
    for axis in range(3):
        t = np.eye(3)
        t[axis, axis] = -1.0  # node m reflected lands on node mirror_nodes[m]
        np.testing.assert_allclose(matched_nodes(x, jnp.asarray(t), LEVEL),
                                   nodes[mirror_nodes(LEVEL, axis)], atol=1e-12)


@pytest.mark.parametrize("s", [0.5, 1.0, 1.7])
def test_form_distance_of_a_similar_copy_is_the_closed_form(nodes, s):
    r = random_rotation(np.random.default_rng(1))
    b = s * nodes @ r.T + [3.0, -1.0, 2.0]
    a = jnp.asarray(nodes)
    form = float(form_distance(a, jnp.asarray(b)))
    assert form == pytest.approx(2 * abs(1 - s) / (1 + s), abs=1e-12)
    assert float(form_distance(a, jnp.asarray(b), scaled=True)) == pytest.approx(0, abs=1e-12)
    mirrored = b * [1.0, -1.0, 1.0]
    assert float(form_distance(a, jnp.asarray(mirrored), scaled=True)) > 0.05
    assert float(form_distance(a, jnp.asarray(mirrored), reflect=True,
                               scaled=True)) == pytest.approx(0, abs=1e-12)


def test_form_distance_of_noisy_points_matches_scipys_optimal_rotation(nodes):
    rng = np.random.default_rng(2)
    b = nodes @ random_rotation(rng).T + rng.normal(scale=0.05, size=nodes.shape)
    ac, bc = nodes - nodes.mean(0), b - b.mean(0)
    rot, _ = Rotation.align_vectors(ac, bc)  # minimises sum |a - R b|^2
    rms = np.sqrt(np.mean(np.sum((ac - rot.apply(bc)) ** 2, axis=1)))
    size = lambda x: np.sqrt(np.mean(np.sum(x ** 2, axis=1)))  # noqa: E731
    ref = rms / (0.5 * (size(ac) + size(bc)))
    np.testing.assert_allclose(form_distance(jnp.asarray(nodes), jnp.asarray(b)), ref,
                               rtol=1e-10)


def test_node_distance_is_symmetric_and_zero_for_the_same_fit(nodes):
    x = jnp.asarray(nodes)
    y = jnp.asarray(nodes * [1.1, 1.0, 0.9])
    t = jnp.asarray(random_rotation(np.random.default_rng(3)))
    np.testing.assert_allclose(node_distance(x, y, t, LEVEL), node_distance(y, x, t.T, LEVEL),
                               rtol=1e-12)
    assert float(node_distance(x, x, jnp.eye(3), LEVEL)) == pytest.approx(0.0, abs=1e-12)


def test_degenerate_points_give_zero_and_finite_gradients():
    flat = jnp.zeros((10, 3))
    assert float(form_distance(flat, flat)) == 0.0
    assert float(form_distance(flat, flat, scaled=True)) == 0.0
    g = jax.grad(lambda a: form_distance(a, flat, scaled=True))(flat)
    assert np.isfinite(np.asarray(g)).all()


def test_gradient_matches_central_differences(nodes):
    rng = np.random.default_rng(4)
    b = jnp.asarray(1.3 * nodes @ random_rotation(rng).T + rng.normal(scale=0.05,
                                                                       size=nodes.shape))
    a = jnp.asarray(nodes)
    g = np.asarray(jax.grad(lambda x: form_distance(x, b))(a))
    h = 1e-6
    for m, k in [(0, 0), (7, 1), (100, 2)]:
        e = np.zeros(nodes.shape)
        e[m, k] = h
        fd = (form_distance(a + e, b) - form_distance(a - e, b)) / (2 * h)
        np.testing.assert_allclose(g[m, k], fd, rtol=1e-5, atol=1e-9)
