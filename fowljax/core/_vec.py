"""3-vectors as three separate arrays (a pytree), for per-node kernels.

A kernel written with :class:`Vec3` never slices or contracts a length-3 axis inside: ``vmap``
lifts it to elementwise passes over the nodes whatever the layout, and reverse-mode
differentiation stays elementwise too (the transpose of a slice is a zero-padded copy, of a
batched ``dot`` a transposed contraction; both are slow on the CPU). Components are taken
once at the kernel's boundary (:meth:`Vec3.of`) and stacked once on the way out
(:meth:`Vec3.stack`).
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
from jaxtyping import Array

__all__ = ["Vec3", "dot3", "cross3", "norm3"]


class Vec3(NamedTuple):
    """A 3-vector (or a batch of them) as its components."""

    x: Array
    y: Array
    z: Array

    @classmethod
    def of(cls, a) -> "Vec3":
        """From an array with a leading axis of length 3."""
        return cls(a[0], a[1], a[2])

    def stack(self) -> Array:
        """Back to an array with a leading axis of length 3."""
        return jnp.stack([self.x, self.y, self.z])

    def __add__(self, o):
        return Vec3(self.x + o.x, self.y + o.y, self.z + o.z)

    def __sub__(self, o):
        return Vec3(self.x - o.x, self.y - o.y, self.z - o.z)

    def __mul__(self, s):
        return Vec3(self.x * s, self.y * s, self.z * s)

    __rmul__ = __mul__

    def __truediv__(self, s):
        return Vec3(self.x / s, self.y / s, self.z / s)


def dot3(a: Vec3, b: Vec3) -> Array:
    """a . b"""
    return a.x * b.x + a.y * b.y + a.z * b.z


def cross3(a: Vec3, b: Vec3) -> Vec3:
    """a x b"""
    return Vec3(a.y * b.z - a.z * b.y, a.z * b.x - a.x * b.z, a.x * b.y - a.y * b.x)


def norm3(a: Vec3, eps=1e-30) -> Array:
    """|a| with a zero (not NaN) gradient at a = 0 (the double-where trick)."""
    sq = dot3(a, a)
    ok = sq > eps
    return jnp.where(ok, jnp.sqrt(jnp.where(ok, sq, 1.0)), 0.0)

