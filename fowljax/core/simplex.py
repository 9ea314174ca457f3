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

from ._safe import safe_div
from ._trig import atan2, sin_cos
from ._vec import Vec3, cross3, dot3, norm3

__all__ = ["SimplexNode", "simplex_node", "simplex_node_vec", "simplex_angle_vec",
           "simplex_angles", "height_from_angle"]


class SimplexNode(NamedTuple):
    """Geometry of one node: ``phi`` simplex angle, ``metric`` (3,) barycentric coordinates of
    the foot, ``t`` height, ``r`` circumradius, ``l`` foot-to-circumcentre distance,
    ``normal`` (3,), ``foot`` Q (3,), ``circumcentre`` C (3,), ``barycentre`` G (3,).
    From :func:`simplex_node_vec` the 3-vectors are :class:`~fowljax.core._vec.Vec3`."""

    phi: Array
    metric: Array
    t: Array
    r: Array
    l: Array  # noqa: E741 (SPEC 3.1 names it l)
    normal: Array
    foot: Array
    circumcentre: Array
    barycentre: Array


def simplex_node_vec(p: Vec3, p1: Vec3, p2: Vec3, p3: Vec3) -> SimplexNode:
    """:func:`simplex_node` on :class:`~fowljax.core._vec.Vec3` components: every operation
    is elementwise, so the same code runs on one node (scalar components) or on a whole mesh
    ((n,) components) as one fused pass, forward and reverse. ``metric`` is a Vec3 too."""
    u, v = p2 - p1, p3 - p1
    w = cross3(u, v)
    w2 = dot3(w, w)
    area2 = norm3(w)  # twice the triangle's area
    normal = w / jnp.where(area2 > 0.0, area2, 1.0)
    # Circumcentre: C = P1 + (|u|^2 (v x w) + |v|^2 (w x u)) / (2 |w|^2); the barycentre
    # stands in for a degenerate (collinear) triangle.
    barycentre = (p1 + p2 + p3) / 3.0
    offset = cross3(v, w) * dot3(u, u) + cross3(w, u) * dot3(v, v)
    ok = w2 > 1e-30
    inv = 1.0 / (2.0 * jnp.where(ok, w2, 1.0))
    circumcentre = Vec3(*(jnp.where(ok, a + o * inv, g)
                          for a, o, g in zip(p1, offset, barycentre)))
    r = norm3(circumcentre - p1)
    t = dot3(p - p1, normal)
    foot = p - normal * t
    l = norm3(foot - circumcentre)  # noqa: E741
    y, x = 2.0 * r * t, r * r - l * l - t * t
    flat = (x * x + y * y) > 0.0
    phi = jnp.where(flat, atan2(jnp.where(flat, y, 0.0), jnp.where(flat, x, 1.0)), 0.0)
    e1 = safe_div(dot3(cross3(p2 - foot, p3 - foot), normal), area2)
    e2 = safe_div(dot3(cross3(p3 - foot, p1 - foot), normal), area2)
    metric = Vec3(e1, e2, 1.0 - e1 - e2)
    return SimplexNode(phi, metric, t, r, l, normal, foot, circumcentre, barycentre)


def simplex_angle_vec(p: Vec3, p1: Vec3, p2: Vec3, p3: Vec3) -> Array:
    """The simplex angle of :func:`simplex_node_vec` alone, by fewer operations: with
    d = P - P1 and c = C - P1, r^2 - l^2 - t^2 = r^2 - |d - c|^2 = 2 d . c - |d|^2 and
    2 r t = 2 |c| (d . w) / |w| (w the neighbours' normal before normalising). 0 where the
    neighbours are collinear."""
    u, v, d = p2 - p1, p3 - p1, p - p1
    w = cross3(u, v)
    w2 = dot3(w, w)
    ok = w2 > 1e-30
    safe_w2 = jnp.where(ok, w2, 1.0)
    c = (cross3(v, w) * dot3(u, u) + cross3(w, u) * dot3(v, v)) * (0.5 / safe_w2)
    x = 2.0 * dot3(d, c) - dot3(d, d)
    y = 2.0 * norm3(c) * dot3(d, w) * jax.lax.rsqrt(safe_w2)
    flat = ok & ((x * x + y * y) > 0.0)
    return jnp.where(flat, atan2(jnp.where(flat, y, 0.0), jnp.where(flat, x, 1.0)), 0.0)


def _stacked(node: SimplexNode, axis: int) -> SimplexNode:
    return SimplexNode(*(jnp.stack(f, axis=axis) if isinstance(f, Vec3) else f for f in node))


def simplex_node(p: Float[Array, "3"], p1: Float[Array, "3"], p2: Float[Array, "3"],
                 p3: Float[Array, "3"]) -> SimplexNode:
    """Simplex angle (eq. 4.1, closed form) and metric parameters of one node."""
    return _stacked(simplex_node_vec(*(Vec3.of(x) for x in (p, p1, p2, p3))), axis=0)


def simplex_angles(positions: Float[Array, "n 3"], neighbours: Int[Array, "n 3"]) -> SimplexNode:
    """:func:`simplex_node` for every node of a mesh (fields gain a leading n axis). The
    kernel runs on coordinate rows (:func:`simplex_node_vec`), one gather per coordinate and
    neighbour, so the mesh is one elementwise pass."""
    cols = Vec3.of(positions.T)
    nb = [Vec3(*(jnp.take(c, neighbours[:, j], mode="clip") for c in cols)) for j in range(3)]
    return _stacked(jax.vmap(simplex_node_vec)(cols, *nb), axis=-1)


def height_from_angle(phi: Array, r: Array, l: Array) -> Array:  # noqa: E741
    """The height t above the neighbours' plane giving simplex angle ``phi`` for a
    circumradius ``r`` and foot-to-circumcentre distance ``l < r`` (eq. 4.9-4.10).

    The root of tan(phi) (r^2 - l^2 - t^2) = 2 r t continuous in phi: with
    D = r^2 cos^2 phi + (r^2 - l^2) sin^2 phi,
    t = (r^2 - l^2) sin phi / (r cos phi + sqrt D) for cos phi >= 0 and
    t = (sqrt D - r cos phi) / sin phi otherwise (the same root, rationalised, so neither
    form cancels); t = 0 at phi = 0, +/- sqrt(r^2 - l^2) at phi = +/- pi/2."""
    s, c = sin_cos(phi)
    k = r * r - l * l
    d = r * r * c * c + k * s * s  # < 0 only for an angle no height reaches (l > r)
    root = jnp.sqrt(jnp.where(d > 0.0, d, 1.0)) * (d > 0.0)
    front = safe_div(k * s, r * c + root)
    back = safe_div(root - r * c, s)
    return jnp.where(c >= 0.0, front, back)
