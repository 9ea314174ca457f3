"""``atan2``, ``sin`` and ``cos`` as polynomials that XLA vectorises (float32).

XLA's CPU backend evaluates ``jnp.arctan2``, ``jnp.sin`` and ``jnp.cos`` one element at a
time through the C library (on 5120 float32 elements: 190, 47 and 53 us, against 3 us for an
addition), so in a loop of thousands of steps over the nodes they cost more than all the
arithmetic around them. Here float32 arguments go through Cody-Waite range reduction and
short polynomials (elementwise, fused with their neighbours), accurate to a few float32 ulp;
other dtypes (float64, where accuracy is the point) keep ``jax.numpy``'s functions. Both are
differentiable; inputs are taken finite (a NaN propagates).
"""

from __future__ import annotations

import math

import jax.numpy as jnp
from jaxtyping import Array

__all__ = ["atan2", "sin_cos"]

_TAN_PI_8 = math.tan(math.pi / 8)
# Cephes atanf: atan(a) = a + a^3 P(a^2) for |a| <= tan(pi / 8), relative error ~2e-7.
_ATAN = (8.05374449538e-2, -1.38776856032e-1, 1.99777106478e-1, -3.33329491539e-1)
# pi / 2 split for Cody-Waite reduction: the high part has 8 significant bits, so k * it is
# exact in float32 for the quadrant counts k of any angle used here.
_PIO2_HI = 1.5703125
_PIO2_LO = math.pi / 2 - _PIO2_HI


def _fast(*xs) -> bool:
    return all(jnp.result_type(x) == jnp.float32 for x in xs)


def atan2(y: Array, x: Array) -> Array:
    """The angle of (x, y) in [-pi, pi], as ``jnp.arctan2`` (signed zeros included); float32
    through a polynomial (absolute error below 5e-7 rad)."""
    if not _fast(y, x):
        return jnp.arctan2(y, x)
    ax, ay = jnp.abs(x), jnp.abs(y)
    hi, lo = jnp.maximum(ax, ay), jnp.minimum(ax, ay)
    # a = lo / hi in [0, 1]; above tan(pi/8), atan(a) = pi/4 + atan((lo - hi) / (lo + hi)).
    # One division (XLA keeps a division out of fusions it would be duplicated into).
    shifted = lo > _TAN_PI_8 * hi
    den = jnp.where(shifted, lo + hi, hi)
    a = jnp.where(shifted, lo - hi, lo) / jnp.where(den > 0, den, 1.0)
    z = a * a
    p = _ATAN[0]
    for c in _ATAN[1:]:
        p = p * z + c
    t = a + a * z * p + jnp.where(shifted, math.pi / 4, 0.0)
    t = jnp.where(ay > ax, math.pi / 2 - t, t)
    t = jnp.where(jnp.signbit(x), math.pi - t, t)
    return jnp.copysign(t, y)


def sin_cos(x: Array) -> tuple[Array, Array]:
    """``(sin x, cos x)``; float32 by reduction to r in [-pi/4, pi/4] (x = r + k pi / 2) and
    Taylor polynomials of degree 11 and 12 (truncation below 2e-9; absolute error below 3e-7
    for |x| <= 100)."""
    if not _fast(x):
        return jnp.sin(x), jnp.cos(x)
    k = jnp.round(x * (2.0 / math.pi))
    r = (x - k * _PIO2_HI) - k * _PIO2_LO
    z = r * r
    s = r + r * z * (-1.0 / 6 + z * (1.0 / 120 + z * (-1.0 / 5040 + z * (1.0 / 362880
                                                                        - z / 39916800))))
    c = 1.0 - 0.5 * z + z * z * (1.0 / 24 + z * (-1.0 / 720 + z * (1.0 / 40320
                                                                    - z / 3628800)))
    q = k.astype(jnp.int32) & 3  # the quadrant (two's complement: also for k < 0)
    swap = (q & 1) == 1
    sin = jnp.where(swap, c, s)
    cos = jnp.where(swap, s, c)
    return (jnp.where(q >= 2, -sin, sin),
            jnp.where((q == 1) | (q == 2), -cos, cos))
