"""Rotations from rotation vectors, shared by ICP, multi-view registration and SAI matching."""

import jax.numpy as jnp
from jaxtyping import Array, Float

__all__ = ["rotation_from_vector"]


def rotation_from_vector(omega: Float[Array, "3"]) -> Float[Array, "3 3"]:
    """Rodrigues: ``exp([omega]x) = I + sin(a)/a K + (1 - cos a)/a^2 K^2``, a = |omega|,
    with the series near 0 (finite values and gradients)."""
    a2 = omega @ omega
    small = a2 < 1e-12
    a = jnp.sqrt(jnp.where(small, 1.0, a2))
    s = jnp.where(small, 1.0 - a2 / 6.0, jnp.sin(a) / a)
    c = jnp.where(small, 0.5 - a2 / 24.0, (1.0 - jnp.cos(a)) / jnp.where(small, 1.0, a2))
    kx = jnp.array([[0.0, -omega[2], omega[1]], [omega[2], 0.0, -omega[0]],
                    [-omega[1], omega[0], 0.0]], dtype=omega.dtype)
    return jnp.eye(3, dtype=omega.dtype) + s * kx + c * (kx @ kx)
