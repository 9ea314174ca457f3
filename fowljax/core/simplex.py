"""Simplex angle and metric parameters of a 2-simplex mesh node (thesis 4.3.1; SPEC 3.1).

For a node P with neighbours P1, P2, P3 (counter-clockwise seen from outside): N is the unit
normal of (P1, P2, P3), C and r the circumcentre and circumradius of that triangle, t =
(P - P1) . N the height of P above it, Q = P - t N its foot and l = |Q - C|. The simplex
angle (Delingette) in closed form, valid for every configuration, is

    phi = atan2(2 r t, r^2 - l^2 - t^2),

0 on a flat neighbourhood, > 0 convex, < 0 concave. The metric parameters (e1, e2, e3) are
the barycentric coordinates of Q in (P1, P2, P3); local regularity is e1 = e2 = e3 = 1/3.

:func:`simplex_node` is the kernel for one node; :func:`simplex_angles` lifts it over a mesh
with ``vmap``. Values and gradients stay finite for flat and degenerate neighbourhoods.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float, Int

from ._safe import safe_div, safe_norm

__all__ = ["SimplexNode", "simplex_node", "simplex_angles"]


class SimplexNode(NamedTuple):
    """Geometry of one node: ``phi`` simplex angle, ``metric`` (3,) barycentric coordinates of
    the foot, ``t`` height, ``r`` circumradius, ``l`` foot-to-circumcentre distance,
    ``normal`` (3,), ``foot`` Q (3,), ``circumcentre`` C (3,), ``barycentre`` G (3,)."""

    phi: Array
    metric: Array
    t: Array
    r: Array
    l: Array  # noqa: E741 (SPEC 3.1 names it l)
    normal: Array
    foot: Array
    circumcentre: Array
    barycentre: Array


def simplex_node(p: Float[Array, "3"], p1: Float[Array, "3"], p2: Float[Array, "3"],
                 p3: Float[Array, "3"]) -> SimplexNode:
    """Simplex angle (eq. 4.1, closed form) and metric parameters of one node."""
    u, v = p2 - p1, p3 - p1
    w = jnp.cross(u, v)
    w2 = jnp.dot(w, w)
    area2 = safe_norm(w)  # twice the triangle's area
    normal = w / jnp.where(area2 > 0.0, area2, 1.0)
    # Circumcentre: C = P1 + (|u|^2 (v x w) + |v|^2 (w x u)) / (2 |w|^2); the barycentre
    # stands in for a degenerate (collinear) triangle.
    barycentre = (p1 + p2 + p3) / 3.0
    offset = jnp.dot(u, u) * jnp.cross(v, w) + jnp.dot(v, v) * jnp.cross(w, u)
    ok = w2 > 1e-30
    circumcentre = jnp.where(ok, p1 + offset / (2.0 * jnp.where(ok, w2, 1.0)), barycentre)
    r = safe_norm(circumcentre - p1)
    t = jnp.dot(p - p1, normal)
    foot = p - t * normal
    l = safe_norm(foot - circumcentre)  # noqa: E741
    y, x = 2.0 * r * t, r * r - l * l - t * t
    flat = (x * x + y * y) > 0.0
    phi = jnp.where(flat, jnp.arctan2(jnp.where(flat, y, 0.0), jnp.where(flat, x, 1.0)), 0.0)
    e1 = safe_div(jnp.dot(jnp.cross(p2 - foot, p3 - foot), normal), area2)
    e2 = safe_div(jnp.dot(jnp.cross(p3 - foot, p1 - foot), normal), area2)
    metric = jnp.stack([e1, e2, 1.0 - e1 - e2])
    return SimplexNode(phi, metric, t, r, l, normal, foot, circumcentre, barycentre)


def simplex_angles(positions: Float[Array, "n 3"], neighbours: Int[Array, "n 3"]) -> SimplexNode:
    """:func:`simplex_node` for every node of a mesh (fields gain a leading n axis)."""
    nb = positions[neighbours]
    return jax.vmap(simplex_node)(positions, nb[:, 0], nb[:, 1], nb[:, 2])
