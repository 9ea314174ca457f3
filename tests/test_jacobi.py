"""Cyclic Jacobi eigen-solver (SPEC 2.1) against numpy.linalg.eigh (LAPACK)."""

import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fowljax.core.results import RESULTS
from fowljax.core.jacobi import jacobi_eigh, round_robin_pairs

eigh = jax.jit(jacobi_eigh, static_argnames=("tol", "max_steps"))


def random_symmetric(rng, n):
    x = rng.normal(size=(n, n))
    return x + x.T


def with_spectrum(rng, values):
    q, _ = np.linalg.qr(rng.normal(size=(len(values), len(values))))
    return (q * values) @ q.T


def projector_error(vec_a, vec_b, values, rtol=1e-8):
    """Largest difference between the eigenspace projectors of two eigenvector sets, each
    eigenspace being a group of (relatively) equal values: sign- and basis-free."""
    scale = max(np.abs(values).max(), 1e-300)
    groups, start = [], 0
    for i in range(1, len(values) + 1):
        if i == len(values) or abs(values[i] - values[i - 1]) > rtol * scale:
            groups.append(slice(start, i))
            start = i
    err = 0.0
    for g in groups:
        pa, pb = vec_a[:, g] @ vec_a[:, g].T, vec_b[:, g] @ vec_b[:, g].T
        err = max(err, np.abs(pa - pb).max())
    return err


def angles(vec_a, vec_b):
    """Per column, the distance between unit vectors up to sign (~ the angle, accurate
    down to eps, unlike sqrt(1 - cos^2))."""
    return np.minimum(np.linalg.norm(vec_a - vec_b, axis=0),
                      np.linalg.norm(vec_a + vec_b, axis=0))


def check_against_numpy(a, sol, *, vtol):
    w, v = np.linalg.eigh(a)
    w, v = w[::-1], v[:, ::-1]
    scale = max(np.abs(w).max(), 1e-300)
    assert int(sol.result) == RESULTS.successful
    values, vectors = np.asarray(sol.values), np.asarray(sol.vectors)
    assert np.all(np.diff(values) <= 0.0)
    # Both solvers are backward stable: eigenvalue errors are relative to ||A||.
    np.testing.assert_allclose(values, w, rtol=0, atol=1e-12 * scale)
    np.testing.assert_allclose(vectors.T @ vectors, np.eye(len(a)), rtol=0, atol=1e-12)
    assert projector_error(vectors, v, w) < vtol


def test_round_robin_pairs_meet_every_pair_once():
    for n in (2, 4, 10, 100):
        pairs = round_robin_pairs(n)
        assert pairs.shape == (n - 1, n // 2, 2)
        for rnd in pairs:  # each round a perfect matching
            assert sorted(rnd.reshape(-1)) == list(range(n))
        flat = {tuple(p) for p in pairs.reshape(-1, 2)}
        assert len(flat) == n * (n - 1) // 2 and all(p < q for p, q in flat)
    with pytest.raises(ValueError):
        round_robin_pairs(5)


@pytest.mark.parametrize("n", [1, 2, 3, 10, 50, 100])
def test_random_symmetric_matches_numpy(n):
    a = random_symmetric(np.random.default_rng(n), n)
    sol = eigh(a)
    # Eigenvectors: projector error ~ off(A) / gap, off(A) <= 1e-12 ||A||_F.
    check_against_numpy(a, sol, vtol=1e-8)
    assert int(sol.steps) <= 12
    np.testing.assert_allclose((np.asarray(sol.vectors) * np.asarray(sol.values))
                               @ np.asarray(sol.vectors).T, a, atol=1e-9 * np.abs(a).max())


def test_ill_conditioned_spectrum():
    rng = np.random.default_rng(1)
    values = np.logspace(-10, 0, 20)
    a = with_spectrum(rng, values)
    sol = eigh(a)
    w, v = np.linalg.eigh(a)
    w, v = w[::-1], v[:, ::-1]
    vectors = np.asarray(sol.vectors)
    np.testing.assert_allclose(np.asarray(sol.values), w, atol=1e-12)
    # Residuals are at the stopping level, off(A) <= 1e-12 ||A||_F ...
    resid = np.linalg.norm(a @ vectors - vectors * np.asarray(sol.values), axis=0)
    assert resid.max() < 1e-12 * np.linalg.norm(a)
    # ... so each eigenvector is determined to (off(A) + eps ||A||) / gap (Davis-Kahan);
    # both solvers' vectors of the tiniest eigenvalues are only fixed to ~1e-3 here.
    gaps = np.array([np.delete(np.abs(w - x), i).min() for i, x in enumerate(w)])
    sines = angles(vectors, v)
    assert np.all(sines <= 2.0 * (1e-12 * np.linalg.norm(a) + 1e-15) / gaps)
    # With the tolerance at machine precision they agree far more closely.
    tight = eigh(a, tol=1e-16)
    sines = angles(np.asarray(tight.vectors), v)
    assert np.all(sines <= 1e-14 / gaps)
    # And Jacobi then finds the planted spectrum to ~10 ||A|| eps, small values included.
    np.testing.assert_allclose(np.asarray(tight.values), values[::-1], rtol=0, atol=1e-14)


def test_repeated_eigenvalues():
    rng = np.random.default_rng(2)
    values = np.array([3.0, 3.0, 3.0, 1.0, 1.0, -2.0, 0.5, 0.5, 0.5, 0.5])
    a = with_spectrum(rng, values)
    sol = eigh(a)
    check_against_numpy(a, sol, vtol=1e-10)
    np.testing.assert_allclose(np.asarray(sol.values), np.sort(values)[::-1], atol=1e-13)


def test_diagonal_and_zero_matrices():
    d = np.array([1.0, -4.0, 2.5, 0.0, 7.0])
    sol = eigh(np.diag(d))
    assert int(sol.result) == RESULTS.successful and int(sol.steps) == 0
    order = np.argsort(-d)
    np.testing.assert_array_equal(np.asarray(sol.values), d[order])
    np.testing.assert_array_equal(np.asarray(sol.vectors), np.eye(5)[:, order])
    zero = eigh(np.zeros((4, 4)))
    assert int(zero.result) == RESULTS.successful and int(zero.steps) == 0
    assert np.all(np.asarray(zero.values) == 0.0)
    assert np.all(np.isfinite(np.asarray(zero.vectors)))


def test_covariance_of_points_gives_plane_normal():
    """SPEC 2.1: a flat point cloud's smallest-variance axis is its plane's normal."""
    rng = np.random.default_rng(3)
    pts = rng.normal(size=(2000, 3)) * np.array([5.0, 2.0, 0.01])
    normal = np.array([1.0, 2.0, 2.0]) / 3.0
    q, _ = np.linalg.qr(np.column_stack([normal, rng.normal(size=(3, 2))]))
    pts = pts @ np.column_stack([q[:, 1], q[:, 2], q[:, 0]]).T
    cov = np.cov(pts.T, bias=True)
    sol = eigh(cov)
    assert abs(abs(np.asarray(sol.vectors)[:, 2] @ normal) - 1.0) < 1e-5


def test_vmap_matches_single_calls():
    rng = np.random.default_rng(4)
    batch = np.stack([random_symmetric(rng, 12) for _ in range(5)])
    batch[2] = np.diag(np.arange(12.0))  # converged from the start inside the batch
    sols = jax.jit(jax.vmap(jacobi_eigh))(batch)
    for i in range(5):
        one = eigh(batch[i])
        np.testing.assert_allclose(np.asarray(sols.values[i]), np.asarray(one.values),
                                   rtol=0, atol=1e-13 * np.abs(batch[i]).max())
        assert projector_error(np.asarray(sols.vectors[i]), np.asarray(one.vectors),
                               np.asarray(one.values)) < 1e-9
        assert int(sols.result[i]) == RESULTS.successful
    assert int(sols.steps[2]) == 0 and int(sols.steps.max()) > 0


def test_max_steps_flag():
    a = random_symmetric(np.random.default_rng(5), 50)
    sol = eigh(a, max_steps=1)
    assert int(sol.result) == RESULTS.max_steps_reached and int(sol.steps) == 1
    assert np.all(np.isfinite(np.asarray(sol.values)))


def test_nonfinite_input_is_flagged():
    a = np.eye(3)
    a[0, 1] = a[1, 0] = np.nan
    sol = eigh(a)
    assert int(sol.result) == RESULTS.nonfinite and int(sol.steps) == 0


def test_bad_shape_raises():
    with pytest.raises(ValueError, match="square"):
        jacobi_eigh(jnp.zeros((3, 4)))
    with pytest.raises(ValueError, match="square"):
        jacobi_eigh(jnp.zeros((0, 0)))


def test_100x100_is_fast_after_compile():
    a = random_symmetric(np.random.default_rng(6), 100)
    eigh(a).values.block_until_ready()
    t0 = time.perf_counter()
    eigh(a).values.block_until_ready()
    assert time.perf_counter() - t0 < 1.0
