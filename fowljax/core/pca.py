"""Principal component analysis of specimens and the variance decomposition of clusters
(thesis 3.1.5-3.1.6, eq. 3.12-3.14; SPEC 2.5-2.6). Rows are specimens, columns features.

PCA. X (n, m) is centred by its column means (``standardize=True``, beyond the thesis,
also divides each column by its standard deviation: PCA of the correlation matrix). The
thesis decomposes the *covariance* matrix, written without a divisor, S = Xc^T Xc (thesis
3.1.1), by the Jacobi method; its Table 3.3 confirms it: the squared PC scores of each PC sum
to the eigenvalue of Table 3.2 (14.5665, 9.76095, ...) to six digits. ``normalization``
chooses the divisor of the eigenvalues: ``"scatter"`` (1, the thesis), ``"population"``
(1/n) or ``"sample"`` (1/(n - 1)); proportions, scores and vectors do not depend on it.

- proportion_j = 100 lambda_j / sum lambda (percent), cumulative proportion its running sum;
- score_sj = (x_s - mean) . w_j, weighted score X'_sj = proportion_j x score_sj (eq. 3.12).

When m > n the n x n Gram matrix G = Xc Xc^T replaces the m x m covariance (same nonzero
eigenvalues; w_j = Xc^T u_j / sqrt(lambda_j)), so 5120-long SAI vectors cost a 24 x 24 solve.
On that route eigenvectors beyond the numerical rank (lambda_j <= 100 n eps lambda_1) are
returned as zeros.

Sign convention: each eigenvector is flipped so that its component of largest absolute value
is positive (the first such component on an exact tie). Signs do not change distances.

Variance decomposition (eq. 3.13-3.14), per column j, groups s of size N_s, N in all:
total = (1/N) sum_s sum_i (X_sij - m_j)^2, between = (1/N) sum_s N_s (m_sj - m_j)^2,
within = (1/N) sum_s SS_sj with SS_sj = sum_i (X_sij - m_sj)^2 (Table 3.3's per-group rows).
"""

from __future__ import annotations

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float, Int

from .results import RESULTS
from ._safe import safe_div
from .jacobi import EighSolution, jacobi_eigh

__all__ = ["NORMALIZATIONS", "SOLVERS", "PCASolution", "pca", "weighted_scores", "orient_columns",
           "VarianceTable", "variance_decomposition"]

NORMALIZATIONS = ("scatter", "population", "sample")
SOLVERS = ("jacobi", "lapack")


class PCASolution(eqx.Module):
    """Result of :func:`pca` with q = min(n, m) eigenvalues and k kept components:
    ``mean`` (m,) and ``scale`` (m,) used to centre (and standardise) the columns,
    ``eigenvalues`` (q,) descending, ``proportions`` (q,) and ``cumulative`` (q,) in
    percent, ``components`` (m, k) unit eigenvectors as columns, ``scores`` (n, k),
    ``weighted_scores`` (n, k), ``steps`` (sweeps) of the Jacobi solver, ``result`` a
    :class:`RESULTS` code (``degenerate_input`` when the data have no variance)."""

    mean: Float[Array, " m"]
    scale: Float[Array, " m"]
    eigenvalues: Float[Array, " q"]
    proportions: Float[Array, " q"]
    cumulative: Float[Array, " q"]
    components: Float[Array, "m k"]
    scores: Float[Array, "n k"]
    weighted_scores: Float[Array, "n k"]
    steps: Int[Array, ""]
    result: Int[Array, ""]


def orient_columns(vectors: Float[Array, "m k"]) -> Float[Array, "m k"]:
    """Flip each column so that its entry of largest absolute value is positive."""
    idx = jnp.argmax(jnp.abs(vectors), axis=0)
    lead = jnp.take_along_axis(vectors, idx[None, :], axis=0)[0]
    return vectors * jnp.where(lead < 0.0, -1.0, 1.0)[None, :]


def weighted_scores(scores: Float[Array, "n k"],
                    proportions: Float[Array, " k"]) -> Float[Array, "n k"]:
    """The thesis's weighted scores X'_sj = proportion_j (percent) x score_sj (eq. 3.12)."""
    return jnp.asarray(scores) * jnp.asarray(proportions)[None, :]


def pca(x: Float[Array, "n m"], n_components: int, *, tol: float = 1e-12,
        max_steps: int = 50, normalization: str = "scatter", standardize: bool = False,
        gram: bool | None = None, solver: str = "jacobi") -> PCASolution:
    """PCA of the rows of ``x`` by the Jacobi method (module docstring; SPEC 2.5).

    ``n_components`` (k <= min(n, m)) components are kept; ``gram`` forces (True) or
    forbids (False) the n x n Gram-matrix route, None picks it when m > n. ``tol`` and
    ``max_steps`` go to :func:`~fowljax.core.jacobi.jacobi_eigh`; ``solver="lapack"``
    (beyond the thesis) uses ``jnp.linalg.eigh`` instead, ~10x faster under a large ``vmap``
    on CPU (bootstrap replicates). Jittable and vmappable (every keyword is static)."""
    if normalization not in NORMALIZATIONS:
        raise ValueError(f"normalization must be one of {NORMALIZATIONS}, got {normalization!r}")
    if solver not in SOLVERS:
        raise ValueError(f"solver must be one of {SOLVERS}, got {solver!r}")
    sol = _pca(x, n_components, tol=tol, max_steps=max_steps, standardize=standardize,
               gram=gram, solver=solver)
    n = jnp.shape(x)[0]
    divisor = {"scatter": 1.0, "population": float(n), "sample": float(n - 1)}[normalization]
    return eqx.tree_at(lambda s: s.eigenvalues, sol, sol.eigenvalues / divisor)


@functools.partial(jax.jit, static_argnames=("n_components", "tol", "max_steps",
                                             "standardize", "gram", "solver"))
def _pca(x, n_components: int, *, tol: float, max_steps: int, standardize: bool,
         gram: bool | None, solver: str) -> PCASolution:
    """:func:`pca` with scatter-matrix eigenvalues."""

    def eigh(a):
        if solver == "jacobi":
            return jacobi_eigh(a, tol=tol, max_steps=max_steps)
        values, vectors = jnp.linalg.eigh(a)
        ok = jnp.all(jnp.isfinite(values))
        return EighSolution(values[::-1], vectors[:, ::-1], jnp.asarray(0, jnp.int32),
                            jnp.asarray(jnp.where(ok, int(RESULTS.successful),
                                                  int(RESULTS.nonfinite)), jnp.int32))

    x = jnp.asarray(x)
    if not jnp.issubdtype(x.dtype, jnp.floating):
        x = x.astype(jnp.result_type(float))
    if x.ndim != 2:
        raise ValueError(f"x must be a (specimens, features) matrix, got shape {x.shape}")
    n, m = x.shape
    q = min(n, m)
    if n < 2:
        raise ValueError(f"PCA needs at least 2 specimens, got {n}")
    if not 1 <= n_components <= q:
        raise ValueError(f"n_components must be in 1..min(n, m) = {q}, got {n_components}")
    use_gram = (m > n) if gram is None else gram
    finite = jnp.all(jnp.isfinite(x))
    x = jnp.where(jnp.isfinite(x), x, 0.0)
    mean = jnp.mean(x, axis=0)
    xc = x - mean
    if standardize:
        sd = jnp.sqrt(jnp.mean(xc * xc, axis=0))
        scale = jnp.where(sd > 0.0, sd, 1.0)
        xc = xc / scale
    else:
        scale = jnp.ones_like(mean)
    if use_gram:
        sol = eigh(xc @ xc.T)
        values = jnp.maximum(sol.values, 0.0)
        root = jnp.sqrt(values)
        # Directions with lambda below the round-off of the Gram matrix (100 n eps lambda_1)
        # are numerically null: zero vectors, not noise divided by ~0.
        floor = 100.0 * n * jnp.finfo(xc.dtype).eps * values[0]
        keep = values > jnp.maximum(floor, jnp.finfo(xc.dtype).tiny)
        w = (xc.T @ sol.vectors) * jnp.where(keep, 1.0 / jnp.where(keep, root, 1.0), 0.0)
    else:
        sol = eigh(xc.T @ xc)
        values = jnp.maximum(sol.values, 0.0)
        w = sol.vectors
    values, w = values[:q], w[:, :q]
    components = orient_columns(w[:, :n_components])
    scores = xc @ components
    total = jnp.sum(values)
    proportions = 100.0 * safe_div(values, total)
    result = jnp.where(~finite, int(RESULTS.nonfinite),
                       jnp.where(total > 0.0, sol.result, int(RESULTS.degenerate_input)))
    return PCASolution(mean=mean, scale=scale, eigenvalues=values,
                       proportions=proportions, cumulative=jnp.cumsum(proportions),
                       components=components, scores=scores,
                       weighted_scores=weighted_scores(scores, proportions[:n_components]),
                       steps=sol.steps, result=jnp.asarray(result, jnp.int32))


class VarianceTable(eqx.Module):
    """Result of :func:`variance_decomposition` for k columns and g groups: ``total``,
    ``between``, ``within`` (k,) (eq. 3.13-3.14, divisor N), ``group_sizes`` (g,),
    ``group_means`` (g, k), ``group_sums_of_squares`` (g, k) (Table 3.3's per-group rows)."""

    total: Float[Array, " k"]
    between: Float[Array, " k"]
    within: Float[Array, " k"]
    group_sizes: Int[Array, " g"]
    group_means: Float[Array, "g k"]
    group_sums_of_squares: Float[Array, "g k"]


@functools.partial(jax.jit, static_argnames="n_groups")
def variance_decomposition(x: Float[Array, "n k"], groups: Int[Array, " n"],
                           n_groups: int) -> VarianceTable:
    """Total, between- and within-group variance of each column of ``x`` (eq. 3.13-3.14)
    for group labels ``groups`` in 0..n_groups-1 (an empty group contributes nothing)."""
    x = jnp.asarray(x)
    if x.ndim != 2:
        raise ValueError(f"x must be an (n, k) matrix, got shape {x.shape}")
    groups = jnp.asarray(groups)
    if groups.shape != (x.shape[0],):
        raise ValueError(f"groups must have shape ({x.shape[0]},), got {groups.shape}")
    n = x.shape[0]
    onehot = (groups[:, None] == jnp.arange(n_groups)[None, :]).astype(x.dtype)  # (n, g)
    sizes = jnp.sum(onehot, axis=0)
    means = safe_div(onehot.T @ x, sizes[:, None])
    m = jnp.mean(x, axis=0)
    dev = x - onehot @ means
    ss = onehot.T @ (dev * dev)
    total = jnp.mean((x - m) ** 2, axis=0)
    between = jnp.sum(sizes[:, None] * (means - m) ** 2, axis=0) / n
    within = jnp.sum(ss, axis=0) / n
    return VarianceTable(total, between, within, sizes.astype(jnp.int32), means, ss)
