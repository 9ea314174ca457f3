"""B-spline basis, NURBS evaluation and the least-squares profile fit (SPEC 2.3), against
scipy.interpolate.BSpline, closed forms of a circle, and real finch-skull profiles."""

import jax
import numpy as np
import pytest
from scipy.interpolate import BSpline

from helpers import finch_profile

from fowljax.core import nurbs
from fowljax.core.results import RESULTS

DEGREE, N_CONTROL = 5, 50
CAPACITY = 2048  # one padded size for every fit below: one compilation


@pytest.fixture(scope="module")
def profiles(data_dir):
    names = ["G.FortisA.stl", "C.flaveolaA.stl", "T.BicolorA.stl"]
    return [finch_profile(data_dir / "finch-skulls" / n) for n in names]


def reference_fit(q, degree, n_control):
    """Independent fixed-end least squares (SPEC 2.3) with scipy's design matrix and
    numpy's lstsq: returns (params, knots, control)."""
    m = len(q)
    d = np.linalg.norm(np.diff(q, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(d)])
    t = cum / cum[-1]
    n, p = n_control - 1, degree
    c = m / (n - p + 1)
    interior = []
    for j in range(1, n - p + 1):
        i = int(np.floor(j * c))
        a = j * c - i
        interior.append((1 - a) * t[i - 1] + a * t[i])
    knots = np.concatenate([np.zeros(p + 1), interior, np.ones(p + 1)])
    basis = BSpline.design_matrix(t, knots, p).toarray()
    rows = slice(1, m - 1)
    r = q[rows] - np.outer(basis[rows, 0], q[0]) - np.outer(basis[rows, -1], q[-1])
    inner = np.linalg.lstsq(basis[rows, 1:-1], r, rcond=None)[0]
    return t, knots, np.vstack([q[0], inner, q[-1]])


fit = nurbs.fit_nurbs


# ------------------------------------------------------------------------- basis


def random_clamped_knots(rng, n_interior, degree, repeat=False):
    inner = np.sort(rng.uniform(0.05, 0.95, size=n_interior))
    if repeat:
        inner[3] = inner[4] = inner[5]  # a knot of multiplicity 3
    return np.concatenate([np.zeros(degree + 1), inner, np.ones(degree + 1)])


@pytest.mark.parametrize("degree", [1, 2, 3, 5])
def test_basis_matches_scipy_and_sums_to_one(degree):
    rng = np.random.default_rng(degree)
    u = np.concatenate([np.linspace(0.0, 1.0, 401), rng.uniform(size=100)])
    for knots in (random_clamped_knots(rng, 12, degree),
                  random_clamped_knots(rng, 12, degree, repeat=True)):
        u_all = np.concatenate([u, knots[degree:-degree]])  # exactly on every knot too
        ref = BSpline.design_matrix(u_all, knots, degree).toarray()
        dense = np.asarray(nurbs.bspline_basis(u_all, knots, degree))
        np.testing.assert_allclose(dense, ref, rtol=0, atol=1e-12)
        np.testing.assert_allclose(dense.sum(axis=1), 1.0, rtol=0, atol=1e-13)
        span, vals = nurbs.bspline_basis_banded(u_all, knots, degree)
        banded = np.zeros_like(dense)
        cols = np.asarray(span)[:, None] - degree + np.arange(degree + 1)
        np.put_along_axis(banded, cols, np.asarray(vals), axis=1)
        np.testing.assert_allclose(banded, ref, rtol=0, atol=1e-12)


def test_basis_unclamped_knots_on_base_interval():
    degree = 3
    knots = np.linspace(-0.3, 1.3, 14)
    u = np.linspace(knots[degree], knots[-degree - 1], 333)
    ref = BSpline.design_matrix(u, knots, degree).toarray()
    np.testing.assert_allclose(np.asarray(nurbs.bspline_basis(u, knots, degree)), ref,
                               rtol=0, atol=1e-12)
    scalar = nurbs.bspline_basis(0.37, knots, degree)
    np.testing.assert_allclose(np.asarray(scalar),
                               BSpline.design_matrix([0.37], knots, degree).toarray()[0],
                               atol=1e-14)


@pytest.mark.parametrize("degree", [2, 5])
def test_basis_derivatives_match_scipy(degree):
    rng = np.random.default_rng(10 + degree)
    knots = random_clamped_knots(rng, 10, degree, repeat=degree == 5)
    n = len(knots) - degree - 1
    u = np.linspace(0.0, 1.0, 257)
    ders = np.asarray(nurbs.bspline_basis_derivatives(u, knots, degree, order=2))
    assert ders.shape == (3, len(u), n)
    for r in (0, 1, 2):
        ref = np.stack([BSpline(knots, np.eye(n)[j], degree).derivative(r)(u)
                        if r else BSpline(knots, np.eye(n)[j], degree)(u)
                        for j in range(n)], axis=1)
        np.testing.assert_allclose(ders[r], ref, rtol=0, atol=1e-12 * max(1, np.abs(ref).max()))
    # Derivatives of a partition of unity sum to zero.
    np.testing.assert_allclose(ders[1:].sum(axis=2), 0.0, atol=1e-9)


# ------------------------------------------------------------------------- NURBS curves


def test_quarter_circle_points_and_derivatives():
    """The rational quadratic quarter circle, weights (1, 1/sqrt 2, 1): |C| = 1, C . C' = 0,
    C . C'' = -|C'|^2, and at u = 1/2 the point (1, 1)/sqrt 2 (closed forms)."""
    control = np.array([[1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    weights = np.array([1.0, np.sqrt(0.5), 1.0])
    knots = np.array([0.0, 0.0, 0.0, 1.0, 1.0, 1.0])
    u = np.linspace(0.0, 1.0, 201)
    c = np.asarray(nurbs.nurbs_points(control, weights, knots, u, 2))
    d = np.asarray(nurbs.nurbs_derivatives(control, weights, knots, u, 2, order=2))
    np.testing.assert_allclose(np.linalg.norm(c, axis=1), 1.0, atol=1e-15)
    np.testing.assert_allclose(d[0], c, atol=1e-15)
    np.testing.assert_allclose(np.sum(c * d[1], axis=1), 0.0, atol=1e-14)
    np.testing.assert_allclose(np.sum(c * d[2], axis=1), -np.sum(d[1] ** 2, axis=1), atol=1e-13)
    np.testing.assert_allclose(c[100], [np.sqrt(0.5)] * 2, atol=1e-15)
    # Closed form of the end tangent: C'(0) = 2 w1 (P1 - P0) / w0 = (0, sqrt 2).
    np.testing.assert_allclose(d[1][0], [0.0, np.sqrt(2.0)], atol=1e-14)
    # And central finite differences.
    h = 1e-5
    uu = np.linspace(0.1, 0.9, 9)
    cp = np.asarray(nurbs.nurbs_points(control, weights, knots, uu + h, 2))
    cm = np.asarray(nurbs.nurbs_points(control, weights, knots, uu - h, 2))
    c0 = np.asarray(nurbs.nurbs_points(control, weights, knots, uu, 2))
    dd = np.asarray(nurbs.nurbs_derivatives(control, weights, knots, uu, 2, order=2))
    np.testing.assert_allclose(dd[1], (cp - cm) / (2 * h), atol=1e-9)
    np.testing.assert_allclose(dd[2], (cp - 2 * c0 + cm) / h**2, atol=1e-5)


def test_general_weights_match_homogeneous_scipy():
    """C = A / W with A = BSpline(w P), W = BSpline(w); C' and C'' by the quotient rule."""
    rng = np.random.default_rng(7)
    degree = 5
    knots = random_clamped_knots(rng, 20, degree)
    n = len(knots) - degree - 1
    control = rng.normal(size=(n, 3))
    weights = rng.uniform(0.2, 3.0, size=n)
    u = np.linspace(0.0, 1.0, 500)
    a, w = BSpline(knots, weights[:, None] * control, degree), BSpline(knots, weights, degree)
    av, a1, a2 = a(u), a.derivative(1)(u), a.derivative(2)(u)
    wv, w1, w2 = w(u)[:, None], w.derivative(1)(u)[:, None], w.derivative(2)(u)[:, None]
    c = av / wv
    c1 = (a1 - w1 * c) / wv
    c2 = (a2 - 2 * w1 * c1 - w2 * c) / wv
    pts = np.asarray(nurbs.nurbs_points(control, weights, knots, u, degree))
    ders = np.asarray(nurbs.nurbs_derivatives(control, weights, knots, u, degree, order=2))
    np.testing.assert_allclose(pts, c, rtol=0, atol=1e-12)
    for got, ref in zip(ders, (c, c1, c2)):
        np.testing.assert_allclose(got, ref, rtol=0, atol=1e-12 * np.abs(ref).max())


def test_curve_shape_errors():
    control, weights = np.zeros((6, 2)), np.ones(6)
    knots = np.concatenate([np.zeros(4), [0.3, 0.6], np.ones(4)])
    with pytest.raises(ValueError, match="disagree"):
        nurbs.nurbs_points(control, np.ones(5), knots, [0.5], 3)
    with pytest.raises(ValueError, match="disagree"):
        nurbs.nurbs_points(control, weights, knots, [0.5], 2)
    with pytest.raises(ValueError, match="order"):
        nurbs.nurbs_derivatives(control, weights, knots, [0.5], 3, order=3)
    with pytest.raises(ValueError, match="degree"):
        nurbs.bspline_basis([0.5], knots, 3.0)


# ------------------------------------------------------------------------- the fit


def padded(curve, capacity=CAPACITY):
    """(capacity, 2) points and mask, junk in the padding (it must never be used)."""
    pts = np.random.default_rng(len(curve)).normal(size=(capacity, 2)) * 100.0
    pts[: len(curve)] = curve
    return pts, np.arange(capacity) < len(curve)


def test_fit_matches_independent_scipy_solve(profiles):
    for q in profiles:
        assert 1000 <= len(q) <= 2000
        t_ref, knots_ref, control_ref = reference_fit(q, DEGREE, N_CONTROL)
        f = fit(*padded(q), degree=DEGREE, n_control=N_CONTROL)
        size = np.ptp(q, axis=0).max()
        assert int(f.result) == RESULTS.successful and int(f.count) == len(q)
        np.testing.assert_allclose(np.asarray(f.params)[: len(q)], t_ref, rtol=0, atol=1e-14)
        assert np.all(np.asarray(f.params)[len(q):] == 0.0)
        np.testing.assert_allclose(np.asarray(f.knots), knots_ref, rtol=0, atol=1e-14)
        np.testing.assert_allclose(np.asarray(f.control), control_ref, rtol=0, atol=1e-9 * size)
        np.testing.assert_array_equal(np.asarray(f.control)[[0, -1]], q[[0, -1]])
        np.testing.assert_array_equal(np.asarray(f.weights), 1.0)
        # The residual, recomputed with scipy on the reference curve.
        fitted = BSpline(knots_ref, control_ref, DEGREE)(t_ref)
        rms_ref = np.sqrt(np.mean(np.sum((q - fitted) ** 2, axis=1)))
        np.testing.assert_allclose(float(f.residual_rms), rms_ref, rtol=1e-9)
        # Small relative to the curve: a ~25 mm profile fitted to ~0.005 mm.
        assert float(f.residual_rms) < 5e-4 * size


def degenerate_cases(q):
    m = len(q)
    return {
        "too few points": (q, np.arange(m) < 30, RESULTS.degenerate_input),
        "no points": (q, np.zeros(m, bool), RESULTS.degenerate_input),
        "all points equal": (np.tile(q[5], (m, 1)), np.ones(m, bool), RESULTS.degenerate_input),
        "non-finite point": (np.where(np.arange(m)[:, None] == 7, np.inf, q), np.ones(m, bool),
                             RESULTS.nonfinite),
    }


@pytest.fixture(scope="module")
def batch(profiles):
    """One batched call: three real curves of different lengths, then degenerate ones."""
    curves = [profiles[0], profiles[1][::2], profiles[2][:1100]]
    pts, mask = zip(*(padded(c) for c in curves))
    bad = degenerate_cases(padded(profiles[0][:200])[0])
    pts = np.stack(list(pts) + [c[0] for c in bad.values()])
    mask = np.stack(list(mask) + [c[1] for c in bad.values()])
    return curves, bad, pts, mask, nurbs.fit_nurbs_batch(pts, mask, degree=DEGREE,
                                                         n_control=N_CONTROL)


def test_batch_agrees_with_single_fits(batch):
    curves, _, pts, mask, sol = batch
    for k, c in enumerate(curves):
        one = fit(pts[k], mask[k], degree=DEGREE, n_control=N_CONTROL)
        for a, b in zip(jax.tree.leaves(one), jax.tree.leaves(jax.tree.map(lambda x: x[k], sol))):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-12,
                                       atol=1e-12 * np.abs(c).max())
        assert int(sol.count[k]) == len(c) and int(sol.result[k]) == RESULTS.successful


def test_mask_with_holes_fits_the_valid_points_in_order(profiles):
    rng = np.random.default_rng(0)
    c = profiles[1][::2]
    pts = np.full((CAPACITY, 2), np.nan)  # masked-out values are never used, not even a NaN
    mask = np.zeros(CAPACITY, bool)
    mask[np.sort(rng.choice(CAPACITY, size=len(c), replace=False))] = True
    pts[mask] = c
    f = fit(pts, mask, degree=DEGREE, n_control=N_CONTROL)
    ref = fit(*padded(c), degree=DEGREE, n_control=N_CONTROL)
    assert int(f.result) == RESULTS.successful
    np.testing.assert_allclose(np.asarray(f.control), np.asarray(ref.control), atol=1e-12 * 40)
    np.testing.assert_allclose(np.asarray(f.params)[mask], np.asarray(ref.params)[: len(c)],
                               atol=1e-15)
    assert np.all(np.asarray(f.params)[~mask] == 0.0)


def test_fitted_curve_evaluates_through_nurbs_points(profiles):
    q = profiles[0]
    f = fit(*padded(q), degree=DEGREE, n_control=N_CONTROL)
    u = np.asarray(f.params)[: len(q)]
    dense = np.asarray(nurbs.nurbs_points(f.control, f.weights, f.knots, u, DEGREE))
    ref = BSpline(np.asarray(f.knots), np.asarray(f.control), DEGREE)(u)
    np.testing.assert_allclose(dense, ref, rtol=0, atol=1e-12)
    rms = np.sqrt(np.mean(np.sum((dense - q) ** 2, axis=1)))
    np.testing.assert_allclose(rms, float(f.residual_rms), rtol=1e-12)


def test_degenerate_inputs_give_codes_not_nans(batch):
    curves, bad, pts, mask, sol = batch
    for k, (name, (p, msk, code)) in enumerate(bad.items(), start=len(curves)):
        one = fit(p, msk, degree=DEGREE, n_control=N_CONTROL)
        for s in (one, jax.tree.map(lambda x: x[k], sol)):
            assert int(s.result) == code, name
            for leaf in jax.tree.leaves(s):
                assert np.all(np.isfinite(np.asarray(leaf))), name
    # A capacity below n_control cannot hold a fit: degenerate, not an exception.
    small = fit(curves[0][:20], np.ones(20, bool), degree=DEGREE, n_control=N_CONTROL)
    assert int(small.result) == RESULTS.degenerate_input
    assert np.all(np.isfinite(np.asarray(small.control)))


def test_residual_gradient_is_finite_and_correct(profiles):
    q = profiles[1][::4]
    mask = np.ones(len(q), bool)

    def rms(points):
        return nurbs.fit_nurbs(points, mask, degree=DEGREE, n_control=20).residual_rms

    value_and_grad = jax.jit(jax.value_and_grad(rms))
    g = np.asarray(value_and_grad(q)[1])
    assert np.all(np.isfinite(g)) and np.abs(g).max() > 0.0
    # Directional derivative against central differences.
    v = np.random.default_rng(1).normal(size=q.shape)
    h = 1e-6
    fd = (float(value_and_grad(q + h * v)[0]) - float(value_and_grad(q - h * v)[0])) / (2 * h)
    np.testing.assert_allclose(np.sum(g * v), fd, rtol=1e-5)
    # Degenerate input (all points equal): gradient finite too.
    flat = np.tile(q[0], (len(q), 1))
    assert np.all(np.isfinite(np.asarray(value_and_grad(flat)[1])))


def test_fit_argument_errors():
    pts = np.zeros((100, 2))
    with pytest.raises(ValueError, match="n_control"):
        nurbs.fit_nurbs(pts, np.ones(100, bool), degree=5, n_control=5)
    with pytest.raises(ValueError, match="mask"):
        nurbs.fit_nurbs(pts, np.ones(99, bool), degree=5, n_control=50)
    with pytest.raises(ValueError, match="static"):
        nurbs.fit_nurbs(pts, np.ones(100, bool), degree=5, n_control=50.0)
