"""Dense correspondences from a matched SAI pair, and the Procrustes distance of the fitted
nodes they pair up (beyond the thesis; SPEC 3.6).

A match (:func:`~fowljax.core.match.match_sais`) gives the map T of the sphere with
phi_A(s) ~ phi_B(T s). Since both fitted meshes are the same dome deformed, node m of A
(at s_m) corresponds to the point of B's fitted surface at T s_m: B's node positions
interpolated there (:func:`matched_nodes`, the SAI sampler applied to each coordinate).
Where the thesis compares the angles alone, the pairs of points compare the shapes:

    d_form(A, B) = min_R sqrt(mean_m |a_m - abar - R (b_m - bbar)|^2) / ((c_A + c_B) / 2),

the size-and-shape (form) Procrustes distance of the node positions over their mean
centroid size c = sqrt(mean_m |x_m - xbar|^2) (:func:`form_distance`); with ``scaled`` each
configuration is first divided by its own centroid size (the shape distance: size dropped).
R is a rotation, or a reflection when T is one (a mirrored match). The distance is
unit-free, so metres and millimetres give the same value; the form distance keeps the
specimens' relative size, which the SAI's angles cannot see.

Single-pair, pure functions; lift them with ``jax.vmap``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from ._safe import safe_div, safe_sqrt
from .dome import simplex_mesh
from .icp import kabsch
from .match import _rotate, sample_sai

__all__ = ["matched_nodes", "form_distance", "node_distance"]


def matched_nodes(nodes_b: Float[Array, "n 3"], transform: Float[Array, "3 3"],
                  level: int) -> Float[Array, "n 3"]:
    """B's fitted surface at T s_m for every node s_m of A's dome: B's node positions
    ``nodes_b`` interpolated like an SAI (:func:`~fowljax.core.match.sample_sai`)."""
    points = _rotate(jnp.asarray(simplex_mesh(level).sphere, nodes_b.dtype), transform)
    return jnp.stack([sample_sai(nodes_b[:, k], points, level) for k in range(3)], axis=1)


def _centred(x):
    return x - jnp.mean(x, axis=0)


def form_distance(a: Float[Array, "n 3"], b: Float[Array, "n 3"], *, reflect=False,
                  scaled: bool = False) -> Float[Array, ""]:
    """The Procrustes distance of corresponding points ``a``, ``b`` (module docstring):
    the RMS residual after the best rotation (a reflection with ``reflect``) over the mean
    centroid size; ``scaled``: each first divided by its own centroid size. R is
    :func:`~fowljax.core.icp.kabsch`'s (``b`` reflected first with ``reflect``), held
    constant for the gradient, which is then exact (R is optimal: the envelope theorem) and
    free of the SVD's singular cases. 0 when either has no extent; gradients finite
    everywhere."""
    a, b = _centred(a), _centred(b)
    n = a.shape[0]
    size_a = safe_sqrt(jnp.sum(a * a) / n)
    size_b = safe_sqrt(jnp.sum(b * b) / n)
    if scaled:
        a, b = safe_div(a, size_a), safe_div(b, size_b)
    b = b * jnp.stack([jnp.where(reflect, -1.0, 1.0), 1.0, 1.0]).astype(b.dtype)
    r, _, _ = kabsch(jax.lax.stop_gradient(b), jax.lax.stop_gradient(a),
                     jnp.ones(n, a.dtype))
    res = a - b @ r.T
    rms = safe_sqrt(jnp.sum(res * res) / n)
    norm = 2.0 if scaled else size_a + size_b
    return jnp.where((size_a > 0) & (size_b > 0), safe_div(2.0 * rms, norm), 0.0)


def node_distance(nodes_a: Float[Array, "n 3"], nodes_b: Float[Array, "n 3"],
                  transform: Float[Array, "3 3"], level: int, *,
                  scaled: bool = False) -> Float[Array, ""]:
    """The symmetric node distance of a matched pair: the mean of :func:`form_distance`
    of A's nodes with B's surface at T s_m and of B's nodes with A's at T^T s_m (``T``
    as from :func:`~fowljax.core.match.match_sais`)."""
    reflect = jnp.linalg.det(transform) < 0
    ab = form_distance(nodes_a, matched_nodes(nodes_b, transform, level), reflect=reflect,
                       scaled=scaled)
    ba = form_distance(nodes_b, matched_nodes(nodes_a, transform.T, level), reflect=reflect,
                       scaled=scaled)
    return 0.5 * (ab + ba)
