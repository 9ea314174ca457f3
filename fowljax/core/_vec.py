"""3-vector algebra written out per component.

A kernel written with these stays elementwise when ``vmap`` lifts it over a structure-of-arrays
batch (coordinates first, ``(3, n)``, ``in_axes=-1``): ``jnp.dot`` and ``jnp.cross`` over the
length-3 axis become batched contractions, which XLA on the CPU lowers with transposes.
"""

from __future__ import annotations

import jax.numpy as jnp

__all__ = ["dot3", "cross3", "norm3"]


def dot3(a, b):
    """a . b for 3-vectors (leading axis of length 3)."""
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def cross3(a, b):
    """a x b for 3-vectors (leading axis of length 3)."""
    return jnp.stack([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2],
                      a[0] * b[1] - a[1] * b[0]])


def norm3(a, eps=1e-30):
    """|a| with a zero (not NaN) gradient at a = 0 (the double-where trick)."""
    sq = dot3(a, a)
    ok = sq > eps
    return jnp.where(ok, jnp.sqrt(jnp.where(ok, sq, 1.0)), 0.0)
