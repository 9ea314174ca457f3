"""Forces on a 2-simplex mesh node (thesis 4.3.3, 4.7.1; SPEC 3.3-3.4). One node each, its
3-vectors as :class:`~fowljax.core._vec.Vec3` (elementwise: the same kernel runs on a node or,
with (n,) components, on a whole mesh); :mod:`fowljax.core.deform` adds them with their
coefficients (eq. 4.6 / 4.13: F = alpha F_ext + beta F_int + gamma F_spring)."""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array

from ._safe import safe_div
from ._vec import Vec3, dot3, norm3
from .simplex import SimplexNode, height_from_angle

__all__ = ["g_weight", "external_magnitude", "internal_force", "shape_force",
           "shape_magnitude", "spring_force", "reverse_pull"]


def g_weight(x: Array) -> Array:
    """G of eq. 4.4: 1 for x <= 1, 1 / x^2 beyond (a far closest point is trusted less)."""
    return jnp.where(x <= 1.0, 1.0, 1.0 / jnp.maximum(x, 1.0) ** 2)


def external_magnitude(p: Vec3, closest: Vec3, normal: Vec3, threshold) -> Array:
    """Eq. 4.3's force along the normal: F_ext = G(|M - P| / D) ((M - P) . N) N, with M the
    closest model point and D the distance threshold; returns F_ext . N (the caller
    multiplies by N, :func:`fowljax.core.deform.deform`)."""
    d = closest - p
    return g_weight(norm3(d) / threshold) * dot3(d, normal)


def internal_force(foot: Vec3, barycentre: Vec3) -> Vec3:
    """Eq. 4.5: F_int = G - Q, which moves the foot Q of P toward the neighbours' barycentre
    G (metric parameters toward 1/3, local regularity)."""
    return barycentre - foot


def shape_force(node: SimplexNode, phi_target) -> Vec3:
    """Beyond SPEC's eq. 4.5 (which moves the foot only): Delingette's shape constraint along
    the normal, F_shape = (t* - t) N, with t* the height that gives the node the simplex
    angle ``phi_target`` once its foot sits at the barycentre G (:func:`~fowljax.core.
    simplex.height_from_angle` for r and |G - C|, clipped to +/- r). With phi* the mean of
    the neighbours' angles it evens the angles out (curvature continuity), so no node is
    left standing far off its neighbours' plane, a "needle" that the inverse mapping cannot
    rebuild (experiments/README.md)."""
    return node.normal * shape_magnitude(node, phi_target)


def shape_magnitude(node: SimplexNode, phi_target) -> Array:
    """F_shape . N of :func:`shape_force`: t* - t."""
    l_bar = norm3(node.barycentre - node.circumcentre)
    t_target = jnp.clip(height_from_angle(phi_target, node.r, l_bar), -node.r, node.r)
    return t_target - node.t


def spring_force(p: Vec3, p1: Vec3, p2: Vec3, p3: Vec3, rest_length, stiffness) -> Vec3:
    """Eq. 4.12: F_spring = sum_j k_s (|P_j - P| - L) (P_j - P) / |P_j - P| over the three
    neighbours P_j, with L the mean edge length of the whole mesh."""
    total = Vec3(0.0, 0.0, 0.0)
    for q in (p1, p2, p3):
        d = q - p
        length = norm3(d)
        total = total + d * safe_div(length - rest_length, length)
    return total * stiffness


def reverse_pull(p: Vec3, sample: Vec3, normal: Vec3, threshold, outward) -> Vec3:
    """Beyond the thesis: the pull of one model point V on its nearest node P (the reverse,
    model -> mesh pairing of two-way closest points), G(|V - P| / D) (V - P) with G of eq.
    4.4. With ``outward`` = 1 only a point outside the node's tangent plane pulls
    ((V - P) . N > 0, N the outward normal), so inner surfaces do not draw the mesh in;
    ``outward`` = 0: every point. Unlike eq. 4.3 the pull is not projected on N: a node
    must also slide along the surface into a protrusion. :func:`fowljax.core.deform.
    reverse_force` averages the pulls of each node's points."""
    d = sample - p
    gate = jnp.where(dot3(d, normal) > 0, 1.0, 1.0 - outward)
    return d * (gate * g_weight(norm3(d) / threshold))
