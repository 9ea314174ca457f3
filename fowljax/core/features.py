"""Profile feature vectors (thesis 3.1.4; SPEC 2.4) and, beyond the thesis, size-free heights
and Procrustes-superimposed profile semilandmarks.

Every curve lives in its *line frame*: ``t`` along the horizontal line from the beak tip
(t = 0) to the back (t = L), ``h`` the height on the dorsal side, so the line is the segment
from (0, 0) to (L, 0).

- **Heights**: at the midpoints ``t_j = (j + 1/2) L / n`` of ``n`` equal parts of the line,
  the height of the curve above it, ``h(t_j)``; where the curve crosses the vertical
  ``t = t_j`` more than once the highest crossing counts (the upper envelope).
- **Size-free heights**: ``h(t_j) / L``.
- **Curvatures** (turning angles): ``S`` points ``p_k`` at equal arc length along the curve
  (k = 0..S-1, both ends included; thesis: S = 110, indices i = -4..105 with k = i + 4);
  for the ``n`` central points k = k0..k0+n-1, ``k0 = (S - n) // 2`` (thesis: i = 1..100),
  with offset ``o`` (thesis 5), the angle between the chords ``a = p_k - p_{k-o}`` and
  ``b = p_{k+o} - p_k``:  ``x = -atan2(a x b, a . b)``, i.e. ``+arccos(a.b / |a||b|)`` when
  the curve turns clockwise (convex, seen from above, as the cranial vault) and minus when
  it turns counter-clockwise (the concave stop).
- **Semilandmarks**: ``K`` points at equal arc length (ends included), superimposed across
  specimens by generalized Procrustes analysis (partial Procrustes: centred, unit centroid
  size, rotated onto the iterated mean; Rohlf & Slice 1990, Gower 1975). Sliding of the
  semilandmarks along the curve is not done.

A fitted curve is evaluated densely (``dense`` parameters) and the dense polyline is
inverted for arc length; the arc-length points are then evaluated exactly on the curve.
Everything here is for one curve, ``jit``/``vmap``-able; :func:`profile_features_batch` and
:func:`procrustes_superimpose` work on a padded batch.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from .results import RESULTS
from .nurbs import nurbs_points
from ._safe import safe_div, safe_norm

__all__ = ["ProfileFeatures", "ProcrustesSolution", "polyline_heights", "arc_length_params",
           "turning_angles", "curve_features", "FeatureCounts", "profile_features_batch",
           "standardize_shape",
           "procrustes_align", "procrustes_superimpose"]


class ProfileFeatures(eqx.Module):
    """Features of one profile curve (or a batch, with a leading axis): ``heights`` (n_h,),
    ``size_free_heights`` (n_h,), ``curvatures`` (n_c,) in radians, ``semilandmarks``
    (K, 2) (not yet superimposed) and the curve's ``arc_length``."""

    heights: Float[Array, " nh"]
    size_free_heights: Float[Array, " nh"]
    curvatures: Float[Array, " nc"]
    semilandmarks: Float[Array, "k 2"]
    arc_length: Float[Array, ""]


def polyline_heights(points: Float[Array, "m 2"], line_length: Float[Array, ""],
                     n: int) -> Float[Array, " n"]:
    """Heights of the polyline ``points`` (m, 2) above the line at the ``n`` station
    midpoints ``t_j = (j + 1/2) L / n`` (linear interpolation on each crossing segment; the
    highest crossing where there are several; 0 where none crosses)."""
    t = (jnp.arange(n) + 0.5) * line_length / n
    x0, x1 = points[:-1, 0], points[1:, 0]
    y0, y1 = points[:-1, 1], points[1:, 1]
    lo, hi = jnp.minimum(x0, x1), jnp.maximum(x0, x1)
    cross = (lo[None] <= t[:, None]) & (t[:, None] <= hi[None]) & (hi > lo)[None]
    w = jnp.clip(safe_div(t[:, None] - x0[None], (x1 - x0)[None]), 0.0, 1.0)
    h = y0[None] + w * (y1 - y0)[None]
    best = jnp.max(jnp.where(cross, h, -jnp.inf), axis=1)
    return jnp.where(jnp.isfinite(best), best, 0.0)


def arc_length_params(u: Float[Array, " m"], points: Float[Array, "m d"],
                      n: int) -> tuple[Float[Array, " n"], Float[Array, ""]]:
    """Parameters (n,) at ``n`` equally spaced arc lengths (ends included) along a curve
    densely sampled as ``points`` (m, d) at increasing parameters ``u`` (m,), by inverting
    the cumulative chord length; and the total (chord) length."""
    seg = safe_norm(jnp.diff(points, axis=0), axis=-1)
    s = jnp.concatenate([jnp.zeros(1, points.dtype), jnp.cumsum(seg)])
    target = jnp.linspace(0.0, 1.0, n, dtype=points.dtype) * s[-1]
    return jnp.interp(target, s, u), s[-1]


def turning_angles(points: Float[Array, "s 2"], n: int, offset: int) -> Float[Array, " n"]:
    """Signed turning angles (n,) at the ``n`` central points of ``points`` (S, 2) with chords
    to the points ``offset`` before and after (SPEC 2.4): positive clockwise."""
    s = points.shape[0]
    if s < n + 2 * offset:
        raise ValueError(f"turning_angles needs at least n + 2 offset = {n + 2 * offset} "
                         f"points, got {s}")
    k = (s - n) // 2 + jnp.arange(n)
    a = points[k] - points[k - offset]
    b = points[k + offset] - points[k]
    cross = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    dot = jnp.sum(a * b, axis=-1)
    ok = (cross != 0.0) | (dot != 0.0)
    return jnp.where(ok, -jnp.arctan2(cross, jnp.where(ok, dot, 1.0)), 0.0)


def curve_features(curve, line_length: Float[Array, ""], *, n_heights: int,
                   curvature_samples: int, n_curvatures: int, curvature_offset: int,
                   n_semilandmarks: int, dense: int = 4096) -> ProfileFeatures:
    """Features (SPEC 2.4) of one curve ``curve(u) -> (len(u), 2)``, u in [0, 1], in the
    line frame of a line of length ``line_length``: the curve is evaluated at ``dense``
    parameters for the heights and for the arc-length inversion."""
    u = jnp.linspace(0.0, 1.0, dense, dtype=jnp.result_type(line_length, float))
    pts = curve(u)
    heights = polyline_heights(pts, line_length, n_heights)
    u_c, length = arc_length_params(u, pts, curvature_samples)
    u_l, _ = arc_length_params(u, pts, n_semilandmarks)
    both = curve(jnp.concatenate([u_c, u_l]))  # one evaluation for both sample sets
    curvatures = turning_angles(both[:curvature_samples], n_curvatures, curvature_offset)
    return ProfileFeatures(heights=heights,
                           size_free_heights=safe_div(heights, line_length),
                           curvatures=curvatures, semilandmarks=both[curvature_samples:],
                           arc_length=length)


class FeatureCounts(NamedTuple):
    """How many features :func:`curve_features` reads (its keywords, ``[section]`` of
    ``configs/thesis.toml``)."""

    n_heights: int
    curvature_samples: int
    n_curvatures: int
    curvature_offset: int
    n_semilandmarks: int
    dense: int = 4096


@functools.partial(jax.jit, static_argnames=("degree", "counts"))
def profile_features_batch(control: Float[Array, "b n 2"], weights: Float[Array, "b n"],
                           knots: Float[Array, "b q"], line_length: Float[Array, " b"], *,
                           degree: int, counts: FeatureCounts) -> ProfileFeatures:
    """:func:`curve_features` (with ``counts``) of a batch of fitted NURBS curves
    (``control`` (b, n, 2), ``weights`` (b, n), ``knots`` (b, n + degree + 1), as
    :func:`fowljax.core.nurbs.fit_nurbs_batch` returns them), vmapped, jitted."""
    def one(c, w, k, length):
        return curve_features(lambda u: nurbs_points(c, w, k, u, degree), length,
                              **counts._asdict())

    return jax.vmap(one)(control, weights, knots, line_length)


# --------------------------------------------------------------------------- Procrustes


def standardize_shape(x: Float[Array, "k d"]) -> tuple[Float[Array, "k d"], Float[Array, ""]]:
    """``x`` centred and scaled to unit centroid size ``sqrt(sum |x_i - mean|^2)``, and that
    size (a shape of no extent stays at 0)."""
    c = x - jnp.mean(x, axis=0)
    size = safe_norm(c.reshape(-1))
    return safe_div(c, size), size


def _rotation_onto(x: Float[Array, "k d"], y: Float[Array, "k d"]):
    """The proper rotation R (d, d) minimising ``|x R - y|`` (Kabsch: SVD of x^T y, the last
    singular direction flipped if that would be a reflection) and the singular-value sum
    with that flip (the optimal scale of x onto y times |x|^2)."""
    u, s, vt = jnp.linalg.svd(x.T @ y)
    d = jnp.sign(jnp.linalg.det(u @ vt))
    d = jnp.where(d == 0.0, 1.0, d)
    flip = jnp.ones(x.shape[1], x.dtype).at[-1].set(d)
    return (u * flip) @ vt, jnp.sum(s * flip)


def procrustes_align(x: Float[Array, "k d"], ref: Float[Array, "k d"], *,
                     scale: bool = False) -> Float[Array, "k d"]:
    """``x`` centred and rotated (properly, no reflection) onto ``ref``'s centring; with
    ``scale`` also scaled by the least-squares factor (ordinary Procrustes, as
    :func:`scipy.spatial.procrustes` does to its second argument after standardising)."""
    xc = x - jnp.mean(x, axis=0)
    yc = ref - jnp.mean(ref, axis=0)
    r, s = _rotation_onto(xc, yc)
    out = xc @ r
    if scale:
        out = out * safe_div(s, jnp.sum(xc * xc))
    return out


class ProcrustesSolution(eqx.Module):
    """Generalized Procrustes superimposition: ``aligned`` (b, k, d) shapes (unit centroid
    size, rotated onto the mean; zeros where masked out), their ``mean`` (k, d), the
    original ``centroid_size`` (b,), ``steps`` taken and ``result`` (``successful``,
    ``max_steps_reached``, or ``degenerate_input`` when no shape has extent)."""

    aligned: Float[Array, "b k d"]
    mean: Float[Array, "k d"]
    centroid_size: Float[Array, " b"]
    steps: Int[Array, ""]
    result: Int[Array, ""]


@functools.partial(jax.jit, static_argnames=("max_steps",))
def procrustes_superimpose(shapes: Float[Array, "b k d"], mask: Bool[Array, " b"] | None = None,
                           *, tol: float = 1e-12,
                           max_steps: int = 100) -> ProcrustesSolution:
    """Generalized (partial) Procrustes analysis of the shapes (b, k, d) where ``mask``:
    standardise each (centred, unit centroid size), start from their normalised mean, and
    repeat -- rotate every shape onto the mean, mean of the rotated shapes, normalised to
    unit size and re-centred -- until the mean moves by at most ``tol`` (Frobenius) or
    ``max_steps``. Padded shapes do not take part."""
    b = shapes.shape[0]
    mask = jnp.ones(b, bool) if mask is None else jnp.asarray(mask, bool)
    std, size = jax.vmap(standardize_shape)(shapes)
    use = mask & (size > 0.0)
    w = use.astype(shapes.dtype)
    count = jnp.sum(w)

    def mean_of(z):
        m = jnp.sum(z * w[:, None, None], axis=0) / jnp.maximum(count, 1.0)
        return standardize_shape(m)[0]

    def rotate_all(m):
        return jax.vmap(lambda z: z @ _rotation_onto(z, m)[0])(std)

    def cond(state):
        _, _, it, change = state
        return (it < max_steps) & (change > tol)

    def body(state):
        m, _, it, _ = state
        z = rotate_all(m)
        m_new = mean_of(z)
        return m_new, z, it + 1, safe_norm((m_new - m).reshape(-1))

    m0 = mean_of(std)
    init = (m0, std, jnp.asarray(0), jnp.asarray(jnp.inf, shapes.dtype))
    m, _, it, change = jax.lax.while_loop(cond, body, init)
    z = rotate_all(m) * w[:, None, None]
    result = jnp.where(count == 0, RESULTS.degenerate_input,
                       jnp.where(change <= tol, RESULTS.successful, RESULTS.max_steps_reached))
    return ProcrustesSolution(aligned=z, mean=m, centroid_size=size, steps=it,
                              result=jnp.asarray(result, jnp.int32))
