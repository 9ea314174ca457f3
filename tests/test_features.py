"""Profile features (SPEC 2.4) against closed forms, and Procrustes against scipy."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg
import scipy.spatial

from fowljax.core.results import RESULTS
from fowljax.core.features import (
    FeatureCounts,
    curve_features,
    polyline_heights,
    procrustes_align,
    procrustes_superimpose,
    profile_features_batch,
    standardize_shape,
    turning_angles,
)

THESIS = dict(n_heights=100, curvature_samples=110, n_curvatures=100, curvature_offset=5)


def arc_nurbs(radius, half_angle):
    """A circular arc as an exact rational quadratic NURBS in the line frame: from (0, 0)
    over the top to (L, 0), L = 2 R sin a; middle weight cos a (The NURBS Book 7.1)."""
    length = 2 * radius * np.sin(half_angle)
    apex = radius / np.cos(half_angle) - radius * np.cos(half_angle)
    control = np.array([[0.0, 0.0], [length / 2, apex], [length, 0.0]])
    weights = np.array([1.0, np.cos(half_angle), 1.0])
    knots = np.array([0.0, 0, 0, 1, 1, 1])
    return control, weights, knots, length


def test_circular_arc_nurbs_has_the_closed_form_turning_angle_and_heights():
    # Two arcs of different radius and span in one vmapped batch (general weights).
    arcs = [arc_nurbs(7.0, 1.2), arc_nurbs(20.0, 0.6)]
    control, weights, knots, lengths = (np.stack(x) for x in zip(*arcs))
    f = profile_features_batch(jnp.asarray(control), jnp.asarray(weights), jnp.asarray(knots),
                               jnp.asarray(lengths), degree=2,
                               counts=FeatureCounts(n_semilandmarks=30, **THESIS))
    for k, (radius, a) in enumerate([(7.0, 1.2), (20.0, 0.6)]):
        # 110 points at equal arc length: each chord of 5 steps subtends 5 * 2a / 109, and
        # the turning angle between consecutive chords equals that central angle; the arc
        # runs clockwise (over the top), so the sign is +.
        expected = 5 * 2 * a / 109
        np.testing.assert_allclose(np.asarray(f.curvatures[k]), expected, rtol=1e-6)
        t = (np.arange(100) + 0.5) * lengths[k] / 100
        h = np.sqrt(radius**2 - (t - lengths[k] / 2) ** 2) - radius * np.cos(a)
        np.testing.assert_allclose(np.asarray(f.heights[k]), h, atol=1e-6 * radius)
        np.testing.assert_allclose(np.asarray(f.size_free_heights[k]), h / lengths[k],
                                   atol=1e-6)
        np.testing.assert_allclose(float(f.arc_length[k]), 2 * a * radius, rtol=1e-6)
        # Semilandmarks: on the circle, equally spaced in angle.
        s = np.asarray(f.semilandmarks[k])
        centre = np.array([lengths[k] / 2, -radius * np.cos(a)])
        np.testing.assert_allclose(np.linalg.norm(s - centre, axis=1), radius, rtol=1e-9)
        ang = np.arctan2(s[:, 1] - centre[1], s[:, 0] - centre[0])
        np.testing.assert_allclose(np.diff(ang), -2 * a / 29, rtol=1e-5)


def test_counter_clockwise_turns_are_negative():
    phi = np.linspace(0.0, 2.0, 110)  # counter-clockwise on the unit circle
    pts = jnp.asarray(np.stack([np.cos(phi), np.sin(phi)], axis=1))
    x = np.asarray(turning_angles(pts, 100, 5))
    # reference: -arccos of the normalised chord product (SPEC 2.4), computed with numpy
    i = np.arange(5, 105)
    a = np.asarray(pts)[i] - np.asarray(pts)[i - 5]
    b = np.asarray(pts)[i + 5] - np.asarray(pts)[i]
    ref = -np.arccos(np.sum(a * b, 1) / np.linalg.norm(a, axis=1) / np.linalg.norm(b, axis=1))
    np.testing.assert_allclose(x, ref, atol=1e-12)
    np.testing.assert_allclose(x, -5 * 2.0 / 109, rtol=1e-12)


def test_parabola_heights_with_a_non_uniform_parameter():
    # h(t) = c t (L - t), traversed with a non-uniform parameter t = L u^1.5.
    big_l, c = 30.0, 0.04

    def curve(u):
        t = big_l * u**1.5
        return jnp.stack([t, c * t * (big_l - t)], axis=-1)

    f = jax.jit(lambda L: curve_features(curve, L, n_semilandmarks=20, **THESIS))(big_l)
    t = (np.arange(100) + 0.5) * big_l / 100
    np.testing.assert_allclose(np.asarray(f.heights), c * t * (big_l - t), atol=1e-5)
    # arc length of the parabola, closed form: integral of sqrt(1 + (c (L - 2t))^2)
    g = lambda x: 0.5 * (x * np.sqrt(1 + x * x) + np.arcsinh(x))  # noqa: E731
    arc = (g(c * big_l) - g(-c * big_l)) / (2 * c)
    np.testing.assert_allclose(float(f.arc_length), arc, rtol=1e-6)
    # curvature sign: the parabola is convex from above, so it turns clockwise (+).
    assert np.all(np.asarray(f.curvatures) > 0)


def test_heights_take_the_highest_crossing_and_zero_where_none():
    # A polyline that doubles back: from (0, 0) to (6, 1), back to (2, 3), on to (10, 2).
    pts = jnp.asarray([[0.0, 0.0], [6.0, 1.0], [2.0, 3.0], [10.0, 2.0]])
    h = np.asarray(polyline_heights(pts, 12.0, 6))  # stations 1, 3, 5, 7, 9, 11
    ref = [1 / 6, max(0.5, 3 - 1 / 8 * 1), max(5 / 6, 3 - 3 / 8), 3 - 5 / 8, 3 - 7 / 8, 0.0]
    np.testing.assert_allclose(h, ref, atol=1e-12)


def test_turning_angles_need_enough_points():
    with pytest.raises(ValueError, match="at least"):
        turning_angles(jnp.zeros((100, 2)), 100, 5)


def test_procrustes_align_equals_scipy():
    rng = np.random.default_rng(0)
    a = rng.normal(size=(30, 2))
    th = 0.7
    rot = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    b = 2.5 * a @ rot.T + [4.0, -1.0] + 0.05 * rng.normal(size=(30, 2))
    m1, m2, disparity = scipy.spatial.procrustes(a, b)
    sa, _ = standardize_shape(jnp.asarray(a))
    sb, _ = standardize_shape(jnp.asarray(b))
    np.testing.assert_allclose(np.asarray(sa), m1, atol=1e-12)
    np.testing.assert_allclose(np.asarray(procrustes_align(sb, sa, scale=True)), m2, atol=1e-12)
    # Two-shape GPA: both at unit size, rotated onto their mean, so |Z1 - Z2|^2 = 2 - 2 s
    # with s the singular-value sum, and scipy's disparity is 1 - s^2.
    sol = procrustes_superimpose(jnp.asarray(np.stack([a, b])))
    z = np.asarray(sol.aligned)
    s = 1 - np.sum((z[0] - z[1]) ** 2) / 2
    np.testing.assert_allclose(1 - s**2, disparity, rtol=1e-9)
    assert int(sol.result) == RESULTS.successful


def _numpy_gpa(shapes, iterations=200):
    """Reference GPA with scipy.linalg.orthogonal_procrustes (reflections excluded)."""
    z = [s - s.mean(0) for s in shapes]
    z = [s / np.linalg.norm(s) for s in z]
    mean = np.mean(z, axis=0)
    mean /= np.linalg.norm(mean)
    for _ in range(iterations):
        out = []
        for s in z:
            r, _ = scipy.linalg.orthogonal_procrustes(s, mean)
            if np.linalg.det(r) < 0:
                u, _, vt = np.linalg.svd(s.T @ mean)
                r = u @ np.diag([1.0, np.sign(np.linalg.det(u @ vt))]) @ vt
            out.append(s @ r)
        new = np.mean(out, axis=0)
        new /= np.linalg.norm(new)
        mean = new
    return np.array(out), mean


def test_generalized_procrustes_matches_a_numpy_reference_and_ignores_padding():
    rng = np.random.default_rng(3)
    base = rng.normal(size=(15, 2))
    shapes = []
    for _ in range(6):
        th = rng.uniform(-np.pi, np.pi)
        rot = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
        shapes.append(rng.uniform(0.5, 3) * (base + 0.1 * rng.normal(size=base.shape)) @ rot.T
                      + rng.normal(size=2) * 10)
    shapes = np.array(shapes)
    ref_z, ref_mean = _numpy_gpa(shapes)
    padded = np.concatenate([shapes, 1e3 * rng.normal(size=(2, 15, 2)), np.zeros((1, 15, 2))])
    mask = np.array([True] * 6 + [False] * 3)
    sol = procrustes_superimpose(jnp.asarray(padded), jnp.asarray(mask))
    assert int(sol.result) == RESULTS.successful
    z = np.asarray(sol.aligned)
    assert np.all(z[6:] == 0) and np.isfinite(z).all()
    # Same superimposition up to one common rotation: align the means, compare all shapes.
    r, _ = scipy.linalg.orthogonal_procrustes(np.asarray(sol.mean), ref_mean)
    np.testing.assert_allclose(z[:6] @ r, ref_z, atol=1e-9)
    np.testing.assert_allclose(np.asarray(sol.centroid_size[:6]),
                               [np.linalg.norm(s - s.mean(0)) for s in shapes], rtol=1e-12)


def test_procrustes_with_no_usable_shape_is_degenerate_not_nan():
    sol = procrustes_superimpose(jnp.zeros((3, 10, 2)))
    assert int(sol.result) == RESULTS.degenerate_input
    assert np.isfinite(np.asarray(sol.aligned)).all()
