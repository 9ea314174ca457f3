"""Forces on a 2-simplex mesh node (thesis 4.3.3, 4.7.1; SPEC 3.3-3.4). One node each;
:mod:`fowljax.core.deform` lifts them over the mesh and adds them with their coefficients
(eq. 4.6 / 4.13: F = alpha F_ext + beta F_int + gamma F_spring)."""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, Float

from ._safe import safe_div, safe_norm

__all__ = ["g_weight", "external_force", "internal_force", "spring_force", "reverse_pull"]


def g_weight(x: Array) -> Array:
    """G of eq. 4.4: 1 for x <= 1, 1 / x^2 beyond (a far closest point is trusted less)."""
    return jnp.where(x <= 1.0, 1.0, 1.0 / jnp.maximum(x, 1.0) ** 2)


def external_force(p: Float[Array, "3"], closest: Float[Array, "3"], normal: Float[Array, "3"],
                   threshold: float) -> Float[Array, "3"]:
    """Eq. 4.3: F_ext = G(|M - P| / D) ((M - P) . N) N, with M the closest model point and D
    the distance threshold."""
    d = closest - p
    return g_weight(safe_norm(d) / threshold) * jnp.dot(d, normal) * normal


def internal_force(foot: Float[Array, "3"], barycentre: Float[Array, "3"]) -> Float[Array, "3"]:
    """Eq. 4.5: F_int = G - Q, which moves the foot Q of P toward the neighbours' barycentre
    G (metric parameters toward 1/3, local regularity)."""
    return barycentre - foot


def spring_force(p: Float[Array, "3"], p1: Float[Array, "3"], p2: Float[Array, "3"],
                 p3: Float[Array, "3"], rest_length: Array, stiffness: float) -> Float[Array, "3"]:
    """Eq. 4.12: F_spring = sum_j k_s (|P_j - P| - L) (P_j - P) / |P_j - P| over the three
    neighbours P_j, with L the mean edge length of the whole mesh."""
    d = jnp.stack([p1, p2, p3]) - p
    length = safe_norm(d, axis=-1, keepdims=True)
    return stiffness * jnp.sum((length - rest_length) * safe_div(d, length), axis=0)


def reverse_pull(p: Float[Array, "3"], sample: Float[Array, "3"], normal: Float[Array, "3"],
                 threshold, outward) -> Float[Array, "3"]:
    """Beyond the thesis: the pull of one model point V on its nearest node P (the reverse,
    model -> mesh pairing of two-way closest points), G(|V - P| / D) (V - P) with G of eq.
    4.4. With ``outward`` = 1 only a point outside the node's tangent plane pulls
    ((V - P) . N > 0, N the outward normal), so inner surfaces do not draw the mesh in;
    ``outward`` = 0: every point. Unlike eq. 4.3 the pull is not projected on N: a node
    must also slide along the surface into a protrusion. :func:`fowljax.core.deform.
    reverse_force` averages the pulls of each node's points."""
    d = sample - p
    gate = jnp.where(jnp.dot(d, normal) > 0, 1.0, 1.0 - outward)
    return gate * g_weight(safe_norm(d) / threshold) * d
