"""PCA by the Jacobi method and the variance decomposition (thesis 3.1.5-3.1.6, eq. 3.12-3.14;
SPEC 2.5-2.6) against numpy and the thesis's Table 3.2/3.3."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fowljax.core.results import RESULTS
from fowljax.core.pca import orient_columns, pca, variance_decomposition, weighted_scores

# Thesis Table 3.3 (curvatures): PC scores of the 24 skulls on PC1 and PC2, and Table 3.2's
# eigenvalues of PC1..PC5 (the full table is in tests/test_cluster.py).
TABLE_3_3_PC1 = [-0.32769, -0.26897, -0.475068, -1.04936, -0.547994, 0.602007, 0.83149,
                 0.54211, 0.717337, -0.323577, 1.35094, 0.744543, 1.44379, -0.0848454,
                 1.04662, -0.90277, -0.948332, -1.13792, -0.888496, -0.625011, -0.558553,
                 0.816106, 0.192028, -0.148383]
TABLE_3_3_PC2 = [-0.451798, -0.243197, -0.0301512, -0.879439, -0.344, 0.431786, 0.427241,
                 0.00860734, 0.452244, -0.148849, 0.491933, -0.261151, 0.502823, -0.471096,
                 0.249627, 1.37731, 0.749251, 1.20985, 0.590511, -0.645899, -0.732875,
                 -0.792646, -1.06005, -0.430033]
TABLE_3_2_EIGENVALUES = [14.5665, 9.76095]


def numpy_pca(x):
    xc = x - x.mean(axis=0)
    values, vectors = np.linalg.eigh(xc.T @ xc)
    return xc, values[::-1], vectors[:, ::-1]


@pytest.fixture(scope="module")
def data():
    rng = np.random.default_rng(11)
    # 24 specimens x 30 features with a decaying spectrum (distinct eigenvalues).
    return rng.normal(size=(24, 30)) @ np.diag(np.linspace(3.0, 0.2, 30)) @ np.linalg.qr(
        rng.normal(size=(30, 30)))[0]


def test_pca_matches_numpy_both_routes(data):
    xc, values, vectors = numpy_pca(data)
    for gram, solver in ((False, "jacobi"), (True, "jacobi"), (True, "lapack")):
        sol = pca(jnp.asarray(data), 5, gram=gram, solver=solver)
        assert int(sol.result) == RESULTS.successful
        q = 24
        np.testing.assert_allclose(np.asarray(sol.eigenvalues), values[:q], rtol=1e-10,
                                   atol=1e-12 * values[0])
        prop = 100.0 * values[:q] / values.sum()
        np.testing.assert_allclose(np.asarray(sol.proportions), prop, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(np.asarray(sol.cumulative), np.cumsum(prop), rtol=1e-10)
        w = np.asarray(sol.components)
        ref = vectors[:, :5] * np.sign(vectors[np.abs(vectors[:, :5]).argmax(0), range(5)])
        np.testing.assert_allclose(w, ref, atol=1e-9)
        # Sign convention: the largest-|.| entry of every eigenvector is positive.
        assert np.all(w[np.abs(w).argmax(0), range(5)] > 0)
        np.testing.assert_allclose(np.asarray(sol.scores), xc @ ref, atol=1e-9)
        np.testing.assert_allclose(np.asarray(sol.weighted_scores),
                                   (xc @ ref) * prop[:5], atol=1e-7)
        np.testing.assert_allclose(np.asarray(sol.mean), data.mean(0), atol=1e-14)


def test_eigenvalue_is_the_sum_of_squared_scores_as_in_the_thesis(data):
    # The thesis's S = Xc^T Xc has no divisor: eigenvalue_j = sum_s score_sj^2 ...
    sol = pca(jnp.asarray(data), 3)
    np.testing.assert_allclose(np.sum(np.asarray(sol.scores) ** 2, axis=0),
                               np.asarray(sol.eigenvalues)[:3], rtol=1e-10)
    # ... and so it is in the thesis: Table 3.3's scores against Table 3.2's eigenvalues.
    sums = [np.sum(np.square(TABLE_3_3_PC1)), np.sum(np.square(TABLE_3_3_PC2))]
    np.testing.assert_allclose(sums, TABLE_3_2_EIGENVALUES, rtol=1e-6)
    # The other divisors scale only the eigenvalues.
    pop = pca(jnp.asarray(data), 3, normalization="population")
    smp = pca(jnp.asarray(data), 3, normalization="sample")
    np.testing.assert_allclose(np.asarray(pop.eigenvalues) * 24, sol.eigenvalues, rtol=1e-12)
    np.testing.assert_allclose(np.asarray(smp.eigenvalues) * 23, sol.eigenvalues, rtol=1e-12)
    np.testing.assert_allclose(np.asarray(smp.scores), np.asarray(sol.scores), atol=1e-12)
    np.testing.assert_allclose(np.linalg.eigvalsh(np.cov(data.T))[::-1][:24],
                               np.asarray(smp.eigenvalues), rtol=1e-9, atol=1e-12)


def test_correlation_pca_matches_numpy_corrcoef(data):
    x = data * np.linspace(1.0, 50.0, 30)  # columns on very different scales
    sol = pca(jnp.asarray(x), 4, standardize=True, normalization="population", gram=False)
    ref = np.linalg.eigvalsh(np.corrcoef(x.T))[::-1]
    np.testing.assert_allclose(np.asarray(sol.eigenvalues), ref[:24], rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(np.asarray(sol.scale), x.std(axis=0), rtol=1e-12)


def test_rank_deficient_gram_route_gives_zero_vectors_not_nan():
    # 6 specimens in 40 dimensions: rank 5 after centring; the 6th eigenvalue is 0.
    x = np.random.default_rng(2).normal(size=(6, 40))
    sol = pca(jnp.asarray(x), 6)
    assert int(sol.result) == RESULTS.successful
    assert np.all(np.isfinite(np.asarray(sol.components)))
    assert abs(float(sol.eigenvalues[5])) < 1e-10 * float(sol.eigenvalues[0])
    np.testing.assert_allclose(np.asarray(sol.components)[:, 5], 0.0, atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(np.asarray(sol.components)[:, :5], axis=0), 1.0,
                               rtol=1e-9)
    np.testing.assert_allclose(float(sol.cumulative[-1]), 100.0, rtol=1e-12)


def test_bad_input_results_and_errors():
    x = np.random.default_rng(3).normal(size=(6, 40))
    x[2, 7] = np.nan
    assert int(pca(jnp.asarray(x), 2).result) == RESULTS.nonfinite
    assert int(pca(jnp.ones((6, 40)), 2).result) == RESULTS.degenerate_input
    with pytest.raises(ValueError, match="n_components"):
        pca(jnp.ones((6, 40)), 7)
    with pytest.raises(ValueError, match="at least 2"):
        pca(jnp.ones((1, 4)), 1)
    with pytest.raises(ValueError, match="solver"):
        pca(jnp.ones((6, 4)), 1, solver="qr")
    with pytest.raises(ValueError, match="normalization"):
        pca(jnp.ones((6, 4)), 1, normalization="biased")


def test_pca_vmaps_over_datasets(data):
    batch = jnp.stack([jnp.asarray(data), jnp.asarray(data[::-1] * 2.0)])
    sols = jax.vmap(lambda x: pca(x, 2))(batch)
    np.testing.assert_allclose(np.asarray(sols.eigenvalues[1]),
                               4.0 * np.asarray(sols.eigenvalues[0]), rtol=1e-10,
                               atol=1e-10)  # eigenvalue 24 is a round-off zero
    np.testing.assert_allclose(np.asarray(sols.proportions[1]), np.asarray(sols.proportions[0]),
                               rtol=1e-10, atol=1e-10)


def test_orient_columns_and_weighted_scores_closed_form():
    v = jnp.asarray([[0.6, -0.1], [-0.8, 0.2], [0.0, -0.9]])
    np.testing.assert_allclose(np.asarray(orient_columns(v)),
                               [[-0.6, 0.1], [0.8, -0.2], [0.0, 0.9]])
    # SPEC 2.6: gifu #1, score -0.32769 on PC1 (35.8589 %) -> -11.7506.
    np.testing.assert_allclose(float(weighted_scores(jnp.asarray([[-0.32769]]),
                                                     jnp.asarray([35.8589]))[0, 0]),
                               -11.7506, atol=5e-5)


def test_variance_decomposition_matches_plain_loops():
    rng = np.random.default_rng(4)
    x = rng.normal(size=(13, 3)) + np.repeat(rng.normal(size=(3, 3)) * 3, [5, 4, 4], axis=0)
    groups = np.repeat([0, 1, 2], [5, 4, 4])
    vt = variance_decomposition(jnp.asarray(x), jnp.asarray(groups), 4)  # group 3 empty
    n, m = len(x), x.mean(0)
    total = sum((x[i] - m) ** 2 for i in range(n)) / n
    means = [x[groups == g].mean(0) for g in range(3)]
    between = sum(np.sum(groups == g) * (means[g] - m) ** 2 for g in range(3)) / n
    ss = [sum((x[i] - means[g]) ** 2 for i in np.flatnonzero(groups == g)) for g in range(3)]
    np.testing.assert_allclose(np.asarray(vt.total), total, rtol=1e-12)
    np.testing.assert_allclose(np.asarray(vt.between), between, rtol=1e-12)
    np.testing.assert_allclose(np.asarray(vt.within), sum(ss) / n, rtol=1e-12)
    np.testing.assert_allclose(np.asarray(vt.total), np.asarray(vt.between + vt.within),
                               rtol=1e-12)
    np.testing.assert_allclose(np.asarray(vt.group_sums_of_squares)[:3], ss, rtol=1e-12)
    np.testing.assert_allclose(np.asarray(vt.group_sums_of_squares)[3], 0.0)
    assert np.asarray(vt.group_sizes).tolist() == [5, 4, 4, 0]
