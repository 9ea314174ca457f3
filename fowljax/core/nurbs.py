"""B-spline basis, NURBS evaluation and the least-squares profile fit (thesis 3.1.3; SPEC 2.3).

Basis (Cox-de Boor), with knots t_0 <= ... <= t_{n+p+1} (here n+1 = ``len(knots) - p - 1``
basis functions of degree p):

    N_{i,0}(u) = 1 if t_i <= u < t_{i+1} else 0   (the last non-empty span is closed),
    N_{i,d}(u) = (u - t_i) / (t_{i+d} - t_i) N_{i,d-1}(u)
               + (t_{i+d+1} - u) / (t_{i+d+1} - t_{i+1}) N_{i+1,d-1}(u),        0/0 := 0,

    N'_{i,d}(u) = d N_{i,d-1}(u) / (t_{i+d} - t_i) - d N_{i+1,d-1}(u) / (t_{i+d+1} - t_{i+1}).

Outside the base interval [t_p, t_{n+1}] the end spans' polynomials are extended (as
``scipy.interpolate.BSpline`` does). A NURBS curve with weights w_j is

    C(u) = A(u) / W(u),   A = sum_j N_j w_j P_j,   W = sum_j N_j w_j,
    C' = (A' - W' C) / W,   C'' = (A'' - 2 W' C' - W'' C) / W.

The fit (:func:`fit_nurbs`, SPEC 2.3) takes M ordered points Q_0..Q_{M-1}: chord-length
parameters, the clamped knot vector of the NURBS Book eq. 9.68-9.69 (interior knots
u_{p+j} = (1 - a) t_{i-1} + a t_i, i = floor(j c), a = j c - i, c = M / (n - p + 1)), end
control points fixed to Q_0 and Q_{M-1}, and the interior ones from the normal equations
(N^T N) P = N^T R with R_i = Q_i - N_0(t_i) Q_0 - N_n(t_i) Q_{M-1}, i = 1..M-2, solved by
Cholesky. Weights are 1 (the thesis fits a B-spline and evaluates it as a NURBS). One curve
per call, padded with a mask; :func:`fit_nurbs_batch` is the jitted ``vmap``.
"""

from __future__ import annotations

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from .results import RESULTS
from ._safe import safe_div, safe_norm

__all__ = ["NurbsFit", "bspline_basis", "bspline_basis_banded", "bspline_basis_derivatives",
           "nurbs_points", "nurbs_derivatives", "chord_length_params", "fit_knots", "fit_nurbs",
           "fit_nurbs_batch"]


# --------------------------------------------------------------------------- basis


def _check_knots(knots, degree: int) -> int:
    if not isinstance(degree, int) or degree < 0:
        raise ValueError(f"degree must be a non-negative Python int, got {degree!r}")
    if knots.ndim != 1 or knots.shape[0] < 2 * degree + 2:
        raise ValueError(f"knots must be (n + degree + 1,) with n >= degree + 1 basis "
                         f"functions; got shape {knots.shape} for degree {degree}")
    return knots.shape[0] - degree - 1


def _basis_by_degree(u, knots, degree: int) -> list:
    """[N_{., d}(u) for d = 0..degree], each (k, len(knots) - 1 - d)."""
    n_spans = knots.shape[0] - 1
    span = _span(u, knots, degree)
    out = [(jnp.arange(n_spans)[None, :] == span[:, None]).astype(u.dtype)]
    uu = u[:, None]
    for d in range(1, degree + 1):
        m = n_spans - d
        t_i, t_id = knots[:m], knots[d : d + m]
        t_i1, t_id1 = knots[1 : 1 + m], knots[d + 1 : d + 1 + m]
        prev = out[-1]
        out.append(safe_div(uu - t_i, t_id - t_i) * prev[:, :-1]
                   + safe_div(t_id1 - uu, t_id1 - t_i1) * prev[:, 1:])
    return out


def _span(u, knots, degree: int):
    """Knot span index s with t_s <= u < t_{s+1}, clipped to the base interval [p, n - 1]."""
    n = knots.shape[0] - degree - 1
    return jnp.clip(jnp.searchsorted(knots, u, side="right") - 1,
                    degree, n - 1)


def _banded(u, knots, degree: int):
    """The degree + 1 non-zero basis values at u in span s (the NURBS Book A2.2)."""
    span = _span(u, knots, degree)
    # One gather of the 2p knots around the span: window[:, p - 1 + j] = t_{span + j}.
    window = knots[span[:, None] + jnp.arange(1 - degree, degree + 1)]
    left = [None] + [u - window[:, degree - j] for j in range(1, degree + 1)]
    right = [None] + [window[:, degree - 1 + j] - u for j in range(1, degree + 1)]
    vals = [jnp.ones_like(u)]
    for j in range(1, degree + 1):
        saved = jnp.zeros_like(u)
        new = []
        for r in range(j):
            temp = safe_div(vals[r], right[r + 1] + left[j - r])
            new.append(saved + right[r + 1] * temp)
            saved = left[j - r] * temp
        new.append(saved)
        vals = new
    return span, jnp.stack(vals, axis=-1)


def _derivative(by_degree, knots, r: int, d: int):
    """r-th derivative of the degree-d basis, (k, len(knots) - 1 - d)."""
    if r == 0:
        return by_degree[d]
    m = knots.shape[0] - 1 - d
    if r > d:
        return jnp.zeros((by_degree[0].shape[0], m), by_degree[0].dtype)
    lower = _derivative(by_degree, knots, r - 1, d - 1)
    a = d * safe_div(1.0, knots[d : d + m] - knots[:m])
    b = d * safe_div(1.0, knots[d + 1 : d + 1 + m] - knots[1 : 1 + m])
    return a * lower[:, :-1] - b * lower[:, 1:]


def _as_params(u, knots):
    u = jnp.asarray(u, dtype=knots.dtype)
    scalar = u.ndim == 0
    return jnp.atleast_1d(u), scalar


@functools.partial(jax.jit, static_argnames=("degree",))
def bspline_basis(u: Float[Array, " k"], knots: Float[Array, " nk"],
                  degree: int) -> Float[Array, "k n"]:
    """Values N_{j,p}(u) of all n = ``len(knots) - degree - 1`` B-spline basis functions at
    each parameter (Cox-de Boor, module docstring). ``u`` (k,) gives (k, n); a scalar gives
    (n,). ``degree`` is static."""
    knots = jnp.asarray(knots)
    if not jnp.issubdtype(knots.dtype, jnp.floating):
        knots = knots.astype(jnp.result_type(float))
    _check_knots(knots, degree)
    u, scalar = _as_params(u, knots)
    values = _basis_by_degree(u, knots, degree)[degree]
    return values[0] if scalar else values


@functools.partial(jax.jit, static_argnames=("degree",))
def bspline_basis_banded(u: Float[Array, " k"], knots: Float[Array, " nk"],
                         degree: int) -> tuple[Int[Array, " k"], Float[Array, "k p+1"]]:
    """The non-zero basis values only: ``(span, values)`` with ``values[i, j]`` =
    N_{span_i - degree + j, degree}(u_i), j = 0..degree (the NURBS Book A2.2; t_s <= u < t_{s+1}
    for s = span, clipped to the base interval). Same values as :func:`bspline_basis`."""
    knots = jnp.asarray(knots)
    if not jnp.issubdtype(knots.dtype, jnp.floating):
        knots = knots.astype(jnp.result_type(float))
    _check_knots(knots, degree)
    u, scalar = _as_params(u, knots)
    span, values = _banded(u, knots, degree)
    return (span[0], values[0]) if scalar else (span, values)


@functools.partial(jax.jit, static_argnames=("degree", "order"))
def bspline_basis_derivatives(u: Float[Array, " k"], knots: Float[Array, " nk"], degree: int,
                              order: int = 1) -> Float[Array, "order+1 k n"]:
    """Derivatives d^r N_{j,p} / du^r for r = 0..order, stacked: (order + 1, k, n) (or
    (order + 1, n) for a scalar ``u``). Exact (the derivative recursion, module docstring)."""
    knots = jnp.asarray(knots)
    if not jnp.issubdtype(knots.dtype, jnp.floating):
        knots = knots.astype(jnp.result_type(float))
    _check_knots(knots, degree)
    if not isinstance(order, int) or order < 0:
        raise ValueError(f"order must be a non-negative Python int, got {order!r}")
    u, scalar = _as_params(u, knots)
    by_degree = _basis_by_degree(u, knots, degree)
    out = jnp.stack([_derivative(by_degree, knots, r, degree) for r in range(order + 1)])
    return out[:, 0] if scalar else out


# --------------------------------------------------------------------------- NURBS curves


def _check_curve(control, weights, knots, degree):
    if control.ndim != 2:
        raise ValueError(f"control must be (n, d), got shape {control.shape}")
    n = _check_knots(knots, degree)
    if n != control.shape[0] or weights.shape != (n,):
        raise ValueError(f"control {control.shape}, weights {weights.shape} and knots "
                         f"{knots.shape} disagree for degree {degree}: need (n, d), (n,), "
                         f"(n + degree + 1,)")


@functools.partial(jax.jit, static_argnames=("degree", "order"))
def nurbs_derivatives(control: Float[Array, "n d"], weights: Float[Array, " n"],
                      knots: Float[Array, " nk"], u: Float[Array, " k"], degree: int,
                      order: int = 1) -> Float[Array, "order+1 k d"]:
    """C(u) and its exact derivatives up to ``order`` (rational quotient rule, module
    docstring), stacked: (order + 1, k, d); [0] is :func:`nurbs_points`. ``order`` 0, 1 or 2."""
    control, weights, knots = jnp.asarray(control), jnp.asarray(weights), jnp.asarray(knots)
    if order not in (0, 1, 2):
        raise ValueError(f"order must be 0, 1 or 2, got {order!r}")
    _check_curve(control, weights, knots, degree)
    dtype = jnp.result_type(control, weights, knots, float)
    control, weights, knots = control.astype(dtype), weights.astype(dtype), knots.astype(dtype)
    u, scalar = _as_params(u, knots)
    basis = bspline_basis_derivatives(u, knots, degree, order)  # (r, k, n)
    nw = basis * weights
    a = nw @ control  # (r, k, d)
    w = jnp.sum(nw, axis=-1)[..., None]  # (r, k, 1)
    ok = w[0] != 0.0
    inv = jnp.where(ok, 1.0 / jnp.where(ok, w[0], 1.0), 0.0)
    out = [a[0] * inv]
    if order >= 1:
        out.append((a[1] - w[1] * out[0]) * inv)
    if order >= 2:
        out.append((a[2] - 2.0 * w[1] * out[1] - w[2] * out[0]) * inv)
    out = jnp.stack(out)
    return out[:, 0] if scalar else out


@functools.partial(jax.jit, static_argnames=("degree",))
def nurbs_points(control: Float[Array, "n d"], weights: Float[Array, " n"],
                 knots: Float[Array, " nk"], u: Float[Array, " k"],
                 degree: int) -> Float[Array, "k d"]:
    """Points C(u) = sum N_j w_j P_j / sum N_j w_j of a NURBS curve: (k, d) for ``u`` (k,),
    (d,) for a scalar. ``degree`` is static. Uses only the degree + 1 non-zero basis
    functions per point (:func:`bspline_basis_banded`)."""
    control, weights, knots = jnp.asarray(control), jnp.asarray(weights), jnp.asarray(knots)
    _check_curve(control, weights, knots, degree)
    dtype = jnp.result_type(control, weights, knots, float)
    control, weights, knots = control.astype(dtype), weights.astype(dtype), knots.astype(dtype)
    u, scalar = _as_params(u, knots)
    span, vals = _banded(u, knots, degree)
    idx = span[:, None] - degree + jnp.arange(degree + 1)
    nw = vals * weights[idx]
    w = jnp.sum(nw, axis=-1, keepdims=True)
    ok = w != 0.0
    out = jnp.einsum("kj,kjd->kd", nw, control[idx]) * jnp.where(
        ok, 1.0 / jnp.where(ok, w, 1.0), 0.0)
    return out[0] if scalar else out


# --------------------------------------------------------------------------- the fit


class NurbsFit(eqx.Module):
    """Result of :func:`fit_nurbs` (SPEC 2.3). ``control`` (n, d), ``weights`` (n,) (all 1),
    ``knots`` (n + degree + 1,), ``params`` (m,) chord-length parameter of each input point
    (0 where masked out), ``residual_rms`` the RMS distance |Q_i - C(t_i)| over the valid
    points, ``count`` the number of valid points, ``result`` a :class:`RESULTS` code:
    ``degenerate_input`` (fewer valid points than control points, or zero chord length; the
    curve is then the first valid point repeated, residual 0) or ``nonfinite`` (a
    non-finite point, or a singular system). ``degree`` is static."""

    control: Float[Array, "n d"]
    weights: Float[Array, " n"]
    knots: Float[Array, " nk"]
    params: Float[Array, " m"]
    residual_rms: Float[Array, ""]
    count: Int[Array, ""]
    result: Int[Array, ""]
    degree: int = eqx.field(static=True)


def chord_length_params(points: Float[Array, "m d"], count) -> tuple[Array, Array]:
    """Chord-length parameters of the first ``count`` points (SPEC 2.3): t_0 = 0,
    t_i = t_{i-1} + |Q_i - Q_{i-1}| / d, t_{count-1} = 1, entries past ``count`` are 1.
    Returns (t (m,), total chord length d); t is 0 where d is 0."""
    i = jnp.arange(points.shape[0])
    seg = safe_norm(points[1:] - points[:-1], axis=-1)
    seg = jnp.where(i[1:] < count, seg, 0.0)
    cum = jnp.concatenate([jnp.zeros((1,), seg.dtype), jnp.cumsum(seg)])
    total = cum[-1]
    return safe_div(cum, total), total


def fit_knots(t: Float[Array, " m"], count, *, degree: int, n_control: int) -> Array:
    """Clamped knot vector (n_control + degree + 1,) for parameters t_0..t_{count-1} by the
    NURBS Book eq. 9.68-9.69 (SPEC 2.3): degree + 1 zeros, degree + 1 ones and, with
    n = n_control - 1, p = degree, c = count / (n - p + 1), for j = 1..n-p: i = floor(j c),
    a = j c - i, u_{p+j} = (1 - a) t_{i-1} + a t_i (exact integer arithmetic for i and a)."""
    n, p = n_control - 1, degree
    j = jnp.arange(1, n - p + 1)
    num = j * count
    i = num // (n - p + 1)
    a = (num - i * (n - p + 1)).astype(t.dtype) / (n - p + 1)
    hi = jnp.clip(i, 0, t.shape[0] - 1)
    lo = jnp.clip(i - 1, 0, t.shape[0] - 1)
    interior = (1.0 - a) * t[lo] + a * t[hi]
    return jnp.concatenate([jnp.zeros(p + 1, t.dtype), interior, jnp.ones(p + 1, t.dtype)])


@functools.partial(jax.jit, static_argnames=("degree", "n_control"))
def fit_nurbs(points: Float[Array, "m d"], mask: Bool[Array, " m"], *, degree: int,
              n_control: int) -> NurbsFit:
    """Least-squares B-spline fit with fixed end points to one ordered curve (SPEC 2.3;
    module docstring). ``points`` (m, d) padded, ``mask`` (m,) marks the valid points (taken
    in order; they need not come first). ``degree`` and ``n_control`` are static ints."""
    points = jnp.asarray(points)
    mask = jnp.asarray(mask)
    if not isinstance(degree, int) or not isinstance(n_control, int):
        raise ValueError("degree and n_control must be Python ints (static)")
    if degree < 1 or n_control < degree + 1:
        raise ValueError(f"need degree >= 1 and n_control >= degree + 1, got degree={degree}, "
                         f"n_control={n_control}")
    if points.ndim != 2 or mask.shape != points.shape[:1]:
        raise ValueError(f"points must be (m, d) and mask (m,); got {points.shape}, "
                         f"{mask.shape}")
    if not jnp.issubdtype(points.dtype, jnp.floating):
        points = points.astype(jnp.result_type(float))
    dtype = points.dtype
    m, dim = points.shape
    p, n_ctrl = degree, n_control
    mask = mask.astype(bool)
    rows = jnp.arange(m)

    # Compact the valid points to the front, in order, so padding may sit anywhere.
    count = jnp.sum(mask).astype(jnp.int32)
    dest = jnp.cumsum(mask) - 1
    q = jnp.zeros_like(points).at[jnp.where(mask, dest, m)].set(points, mode="drop")
    valid = rows < count
    finite = jnp.all(jnp.where(valid[:, None], jnp.isfinite(q), True))
    q = jnp.where(valid[:, None] & finite, q, 0.0)
    first = q[0]
    last = q[jnp.clip(count - 1, 0, m - 1)]

    t, total = chord_length_params(q, count)
    ok = (count >= n_ctrl) & (m >= n_ctrl) & (total > 0.0) & finite
    uniform = jnp.concatenate([jnp.zeros(p + 1, dtype),
                               jnp.linspace(0.0, 1.0, n_ctrl - p + 1, dtype=dtype)[1:-1],
                               jnp.ones(p + 1, dtype)])
    knots = jnp.where(ok, fit_knots(t, count, degree=p, n_control=n_ctrl), uniform)

    # Normal equations from the banded basis: rows i = 1..count-2 (SPEC 2.3), summed per
    # knot span (the rows are sorted by parameter), then assembled into (n, n) and (n, d).
    span, vals = _banded(t, knots, p)
    row_w = (valid & (rows >= 1) & (rows <= count - 2)).astype(dtype)
    wv = vals * row_w[:, None]
    iu, ju = np.triu_indices(p + 1)
    outer = wv[:, iu] * vals[:, ju]  # upper triangle of each row's (p+1)^2 products
    moment = (wv[:, :, None] * q[:, None, :]).reshape(m, -1)
    n_spans = n_ctrl - p  # spans p..n_ctrl-1
    sums = jax.ops.segment_sum(jnp.concatenate([outer, moment], axis=1), span - p,
                               num_segments=n_spans, indices_are_sorted=True)
    gram_b, rhs_b = sums[:, : len(iu)], sums[:, len(iu):]
    base = np.arange(n_spans)[:, None]  # span s covers columns s..s+p (static)
    upper = jnp.zeros((n_ctrl, n_ctrl), dtype).at[(base + iu).reshape(-1),
                                                  (base + ju).reshape(-1)].add(gram_b.reshape(-1))
    gram = upper + jnp.triu(upper, 1).T
    ntq = jnp.zeros((n_ctrl, dim), dtype).at[(base + np.arange(p + 1)).reshape(-1)].add(
        rhs_b.reshape(n_spans * (p + 1), dim))
    # Interior unknowns: N_I^T R = N_I^T Q - (N_I^T N_0) Q_0 - (N_I^T N_n) Q_{M-1}.
    g_ii = gram[1:-1, 1:-1]
    rhs = ntq[1:-1] - gram[1:-1, :1] * first - gram[1:-1, -1:] * last
    g_ii = jnp.where(ok, g_ii, jnp.eye(n_ctrl - 2, dtype=dtype))
    rhs = jnp.where(ok, rhs, 0.0)
    inner = jax.scipy.linalg.cho_solve(jax.scipy.linalg.cho_factor(g_ii, lower=True), rhs)
    control = jnp.concatenate([first[None], inner, last[None]])
    solved = jnp.all(jnp.isfinite(control))
    control = jnp.where(ok, control, first)

    idx = span[:, None] - p + jnp.arange(p + 1)
    fitted = jnp.einsum("kj,kjd->kd", vals, control[idx])
    err2 = jnp.where(valid & ok, jnp.sum((q - fitted) ** 2, axis=-1), 0.0)
    ms = safe_div(jnp.sum(err2), count.astype(dtype))
    rms = jnp.where(ms > 0.0, jnp.sqrt(jnp.where(ms > 0.0, ms, 1.0)), 0.0)

    params = jnp.where(mask & ok, t[jnp.clip(dest, 0, m - 1)], 0.0)
    result = jnp.where(~finite | (ok & ~solved), RESULTS.nonfinite.value,
                       jnp.where(ok, RESULTS.successful.value, RESULTS.degenerate_input.value))
    return NurbsFit(control=control, weights=jnp.ones(n_ctrl, dtype), knots=knots,
                    params=params, residual_rms=rms, count=count,
                    result=jnp.asarray(result, jnp.int32), degree=degree)


@functools.partial(jax.jit, static_argnames=("degree", "n_control"))
def fit_nurbs_batch(points: Float[Array, "b m d"], mask: Bool[Array, "b m"], *, degree: int,
                    n_control: int) -> NurbsFit:
    """:func:`fit_nurbs` over a batch of curves padded to a common m, jitted: every field
    of the returned :class:`NurbsFit` gains a leading b axis."""
    return jax.vmap(functools.partial(fit_nurbs, degree=degree, n_control=n_control))(
        points, mask)
