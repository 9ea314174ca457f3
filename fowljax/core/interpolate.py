"""Interpolation of matched SAIs and a group's typical SAI (thesis 4.5, eq. 4.11; SPEC 3.7).

For SAIs A and B matched by :func:`fowljax.core.match.match_sais` (phi_A(s) ~ phi_B(T s)),
B is first resampled into A's node order, phi_B'(s_m) = phi_B(T s_m); then (eq. 4.11)

    phi_C = (1 - s) phi_A + s phi_B',   0 <= s <= 1,

and the inverse mapping (:mod:`fowljax.core.inverse`) turns phi_C into the intermediate
("synthetic") shape. A group's typical SAI is the mean of its members' SAIs, each resampled
into the node order of one reference member (the caller says which: the first, or the
medoid of the group's distance matrix).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from .match import resample_sai

__all__ = ["interpolate_sais", "mean_sai"]


def interpolate_sais(phi_a: Float[Array, " n"], phi_b: Float[Array, " n"],
                     transform: Float[Array, "3 3"], s, level: int) -> Float[Array, "... n"]:
    """Eq. 4.11 on matched SAIs: (1 - s) phi_A + s phi_B(T s_m); ``s`` a scalar or (k,)
    array (then the result is (k, n))."""
    b = resample_sai(phi_b, transform, level)
    s = jnp.asarray(s, dtype=b.dtype)
    return (1.0 - s)[..., None] * phi_a + s[..., None] * b


def mean_sai(phis: Float[Array, "k n"], transforms: Float[Array, "k 3 3"],
             level: int) -> Float[Array, " n"]:
    """The mean SAI of a group: member i resampled by its transform to the reference
    (phi_ref(s) ~ phi_i(T_i s); the reference's own transform is the identity)."""
    resampled = jax.vmap(resample_sai, (0, 0, None))(phis, transforms, level)
    return jnp.mean(resampled, axis=0)
