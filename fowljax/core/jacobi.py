"""Symmetric eigen-decomposition by the cyclic Jacobi method (thesis 3.1.1, 3.1.5; SPEC 2.1).

A symmetric matrix A is driven to diagonal form by plane (Givens) rotations J(p, q, theta),
A <- J^T A J, each chosen to zero a_pq: with d = a_qq - a_pp,

    t = tan(theta) = 2 a_pq sign(d) / (|d| + sqrt(d^2 + 4 a_pq^2)),   c = 1 / sqrt(1 + t^2),
    s = t c                                       (the smaller root, |theta| <= pi/4),

and the eigenvectors accumulate as V <- V J. One *sweep* visits every pair (p, q) once, in
the parallel (round-robin, Brent-Luk) order: n - 1 rounds of n/2 disjoint pairs, so each
round's rotations commute and are applied together as two row and two column updates
(O(n^2) per round, O(n^3) per sweep). An odd n gets one inert padding index. Sweeps repeat
in a bounded ``lax.while_loop`` until the off-diagonal Frobenius norm is at most
``tol * ||A||_F`` (the thesis's "off-diagonal sum of squares below tolerance").

:func:`jacobi_eigh` handles one matrix and is ``jit``- and ``vmap``-able.
"""

from __future__ import annotations

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

from .results import RESULTS

__all__ = ["EighSolution", "jacobi_eigh", "round_robin_pairs"]


class EighSolution(eqx.Module):
    """Result of :func:`jacobi_eigh`: ``values`` (n,) sorted descending, ``vectors`` (n, n)
    with the unit eigenvector of ``values[j]`` in column j, ``steps`` taken (sweeps) and ``result``
    (a :class:`RESULTS` code: ``successful``, ``max_steps_reached`` or ``nonfinite``)."""

    values: Float[Array, " n"]
    vectors: Float[Array, "n n"]
    steps: Int[Array, ""]
    result: Int[Array, ""]


def round_robin_pairs(n: int) -> np.ndarray:
    """The parallel Jacobi ordering for an even ``n``: (n - 1, n // 2, 2) index pairs, p < q,
    each round a perfect matching, every pair met exactly once per sweep (circle method)."""
    if n < 2 or n % 2:
        raise ValueError(f"round_robin_pairs needs an even n >= 2, got {n}")
    players = list(range(n))
    rounds = []
    for _ in range(n - 1):
        rounds.append([sorted((players[i], players[n - 1 - i])) for i in range(n // 2)])
        players = [players[0], players[-1], *players[1:-1]]
    return np.asarray(rounds, dtype=np.int32)


def _rotation(app, aqq, apq):
    """(c, s) of the rotation that zeros a_pq; (1, 0) where a_pq is 0 (no NaN)."""
    d = aqq - app
    two_apq = 2.0 * apq
    root = jnp.sqrt(d * d + two_apq * two_apq)
    denom = jnp.abs(d) + root
    ok = denom > 0.0
    sign = jnp.where(d >= 0.0, 1.0, -1.0)
    t = jnp.where(ok, sign * two_apq / jnp.where(ok, denom, 1.0), 0.0)
    c = 1.0 / jnp.sqrt(1.0 + t * t)
    return c, t * c


def _round(carry, pq):
    """Apply the n/2 disjoint rotations of one round to (A, V)."""
    a, v = carry
    p, q = pq[:, 0], pq[:, 1]
    c, s = _rotation(a[p, p], a[q, q], a[p, q])
    # Rows: (J^T A)[p] = c A[p] - s A[q], (J^T A)[q] = s A[p] + c A[q].
    ap, aq = a[p, :], a[q, :]
    a = a.at[p, :].set(c[:, None] * ap - s[:, None] * aq)
    a = a.at[q, :].set(s[:, None] * ap + c[:, None] * aq)
    # Columns: (A J)[:, p] = c A[:, p] - s A[:, q], (A J)[:, q] = s A[:, p] + c A[:, q].
    ap, aq = a[:, p], a[:, q]
    a = a.at[:, p].set(ap * c - aq * s)
    a = a.at[:, q].set(ap * s + aq * c)
    a = a.at[p, q].set(0.0).at[q, p].set(0.0)  # zero by construction; drop the rounding
    vp, vq = v[:, p], v[:, q]
    v = v.at[:, p].set(vp * c - vq * s)
    v = v.at[:, q].set(vp * s + vq * c)
    return (a, v), None


def _off_norm2(a):
    """Sum of squares of the off-diagonal entries (summed directly: ||A||^2 - sum a_ii^2
    cancels catastrophically below eps ||A||^2)."""
    return jnp.sum(jnp.where(jnp.eye(a.shape[0], dtype=bool), 0.0, a * a))


@functools.partial(jax.jit, static_argnames=("tol", "max_steps"))
def jacobi_eigh(a: Float[Array, "n n"], *, tol: float = 1e-12,
                max_steps: int = 50) -> EighSolution:
    """Eigenvalues (descending) and eigenvectors (columns) of one symmetric matrix by cyclic
    Jacobi sweeps (see the module docstring). Only the symmetric part (A + A^T)/2 is used.

    Stops when ``||off(A)||_F <= tol * ||A||_F`` (``successful``; a zero matrix needs no
    sweep) or after ``max_steps`` (``max_steps_reached``); a non-finite input returns
    ``nonfinite`` without sweeping. ``tol`` and ``max_steps`` are static.
    """
    a = jnp.asarray(a)
    if a.ndim != 2 or a.shape[0] != a.shape[1] or a.shape[0] == 0:
        raise ValueError(f"jacobi_eigh needs a square (n, n) matrix with n >= 1, got {a.shape}")
    if not jnp.issubdtype(a.dtype, jnp.floating):
        a = a.astype(jnp.result_type(float))
    n = a.shape[0]
    m = n + (n % 2)
    a = 0.5 * (a + a.T)
    a = jnp.pad(a, ((0, m - n), (0, m - n)))  # an inert index: its off-diagonal stays 0
    v = jnp.eye(m, dtype=a.dtype)
    pairs = jnp.asarray(round_robin_pairs(m))
    finite = jnp.all(jnp.isfinite(a))
    thresh2 = (tol * tol) * jnp.sum(a * a)

    def converged(a):
        return _off_norm2(a) <= thresh2

    def cond(state):
        a, _, k = state
        return finite & (k < max_steps) & ~converged(a)

    def sweep(state):
        a, v, k = state
        (a, v), _ = jax.lax.scan(_round, (a, v), pairs)
        return a, v, k + 1

    a, v, k = jax.lax.while_loop(cond, sweep, (a, v, jnp.asarray(0, jnp.int32)))
    values = jnp.diagonal(a)[:n]
    order = jnp.argsort(-values, stable=True)
    result = jnp.where(
        ~finite, RESULTS.nonfinite.value,
        jnp.where(converged(a), RESULTS.successful.value, RESULTS.max_steps_reached.value))
    return EighSolution(values=values[order], vectors=v[:n, :n][:, order], steps=k,
                        result=jnp.asarray(result, jnp.int32))
