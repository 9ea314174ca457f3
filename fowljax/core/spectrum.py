"""A rotation-invariant summary of an SAI: its spherical-harmonic power spectrum (beyond the
thesis; a pre-filter for the all-pairs matching of thesis 4.4).

An SAI is a function phi on the unit sphere, sampled at the dome's nodes. Expanded in real
orthonormal spherical harmonics, phi(u) = sum_lm a_lm Y_lm(u), a rotation of the sphere
mixes the coefficients of one degree l among themselves and keeps their norm, and so does a
reflection: the amplitude per degree

    A_l = sqrt(sum_m a_lm^2 / 4 pi),   l = 0 .. L,

is the same for phi and for phi after any rotation or mirror image. By the triangle inequality
in each degree, |A(f) - A(g)| <= RMS over the sphere of f - g o R for every rotation R (for
band-limited f, g): the distance between two spectra is a lower bound of the RMS form of the
matching distance, found without searching rotations, so a specimen's nearest spectra are
the candidates worth matching exactly.

The coefficients are the least-squares fit of the sampled phi (:func:`harmonic_projector`,
built once per dome level on the host); :func:`power_spectrum` is one SAI, jitted and vmapped
by the caller; :func:`nearest_candidates` picks each row's k nearest others.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ._safe import safe_sqrt
from .dome import simplex_mesh

__all__ = ["real_harmonics", "harmonic_projector", "power_spectrum", "spectra",
           "nearest_candidates"]


def real_harmonics(points: np.ndarray, degree: int) -> np.ndarray:
    """Real orthonormal spherical harmonics Y_lm (l = 0 .. ``degree``, m = -l .. l, in that
    order: column l^2 + l + m) at unit vectors ``points`` (n, 3): sqrt(2) Re Y_l^m for m > 0,
    Y_l^0, sqrt(2) Im Y_l^|m| for m < 0, Y_l^m the complex harmonic with the Condon-Shortley
    phase. The normalised associated Legendre functions by their stable three-term
    recurrence, in float64 on the host."""
    p = np.asarray(points, dtype=np.float64)
    x = np.clip(p[:, 2], -1.0, 1.0)
    s = np.sqrt(np.maximum(1.0 - x * x, 0.0))
    az = np.arctan2(p[:, 1], p[:, 0])
    out = np.zeros((len(p), (degree + 1) ** 2))
    pmm = np.full(len(p), np.sqrt(1.0 / (4.0 * np.pi)))
    for m in range(degree + 1):
        if m > 0:
            pmm = -np.sqrt((2.0 * m + 1.0) / (2.0 * m)) * s * pmm
        prev, cur = np.zeros(len(p)), pmm
        for n in range(m, degree + 1):
            if n == m + 1:
                prev, cur = cur, np.sqrt(2.0 * m + 3.0) * x * cur
            elif n > m + 1:
                a = np.sqrt((4.0 * n * n - 1.0) / (n * n - m * m))
                b = np.sqrt(((n - 1.0) ** 2 - m * m) / (4.0 * (n - 1.0) ** 2 - 1.0))
                prev, cur = cur, a * (x * cur - b * prev)
            if m == 0:
                out[:, n * n + n] = cur
            else:
                out[:, n * n + n + m] = np.sqrt(2.0) * cur * np.cos(m * az)
                out[:, n * n + n - m] = np.sqrt(2.0) * cur * np.sin(m * az)
    return out


@functools.lru_cache(maxsize=8)
def harmonic_projector(level: int, degree: int) -> np.ndarray:
    """((degree + 1)^2, n) matrix taking an SAI on the dome of ``level`` to its least-squares
    harmonic coefficients a_lm (the pseudo-inverse of :func:`real_harmonics` at the nodes).
    Needs (degree + 1)^2 <= n."""
    nodes = simplex_mesh(level).sphere
    if (degree + 1) ** 2 > len(nodes):
        raise ValueError(f"degree {degree} has {(degree + 1) ** 2} harmonics, more than the "
                         f"{len(nodes)} nodes of level {level}")
    projector = np.linalg.pinv(real_harmonics(nodes, degree))
    projector.setflags(write=False)
    return projector


def power_spectrum(phi: Float[Array, " n"], projector: Float[Array, "k n"]) -> Array:
    """The amplitude per degree A_l = sqrt(sum_m a_lm^2 / 4 pi) (l = 0 .. L, (L+1,)) of one
    SAI, a = ``projector`` phi (:func:`harmonic_projector`); a degree of no power has
    amplitude 0 and gradient 0 (no NaN)."""
    a = projector @ phi
    degree = int(round(np.sqrt(projector.shape[0]))) - 1
    l_of = np.repeat(np.arange(degree + 1), 2 * np.arange(degree + 1) + 1)
    power = jax.ops.segment_sum(a * a, jnp.asarray(l_of), num_segments=degree + 1)
    return safe_sqrt(power / (4.0 * np.pi))


@functools.partial(jax.jit, static_argnames=("level", "degree"))
def spectra(phis: Float[Array, "b n"], level: int, degree: int) -> Array:
    """:func:`power_spectrum` of each SAI of a batch (b, n) on the dome of ``level``: (b, L+1)."""
    projector = jnp.asarray(harmonic_projector(level, degree), dtype=phis.dtype)
    return jax.vmap(power_spectrum, (0, None))(phis, projector)


@functools.partial(jax.jit, static_argnames=("k",))
def nearest_candidates(descriptors: Float[Array, "b d"], k: int) -> tuple[Array, Array]:
    """Each row's ``k`` nearest other rows by Euclidean distance: indices (b, k) int and
    their distances (b, k), nearest first (itself never among them; needs k < b)."""
    d2 = jnp.sum((descriptors[:, None] - descriptors[None]) ** 2, axis=-1)
    d2 = jnp.where(jnp.eye(len(descriptors), dtype=bool), jnp.inf, d2)
    neg, index = jax.lax.top_k(-d2, k)
    return index, safe_sqrt(-neg)

