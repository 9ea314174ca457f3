"""Inverse mapping: a shape from its simplex angles alone (thesis 4.3.5; SPEC 3.5).

Given the simplex angle phi_i of every node of a 2-simplex mesh (and the metric parameters
it should have, 1/3 each for a locally regular mesh), find node positions with those angles.
The shape is determined up to a similarity (rotation, translation, scale); we fix the
translation and scale with the centroid at 0 and the mean edge length equal to the unit
dome's. The thesis iteration leaves the rotation free (it moves the nodes from the dome by
small steps, so the result stays near the dome's orientation); the least-squares solve fixes
it too, with no net rotation from its start, so its solution, and the derivative of any
function of the nodes, is unique. A comparison with a reference shape aligns it by a
similarity first.

Two ways, both jitted, both starting from the dome (the unit sphere):

- :func:`inverse_thesis`, the thesis's iteration: every node is pulled by the internal force
  (its foot Q toward the target foot, eq. 4.5) and by the normal force F = (t - (P - P1) . N) N
  that restores the height t of eq. 4.9 for its neighbours' current circumcircle (r, C) and
  foot-to-circumcentre distance l. The root of tan(phi) (r^2 - l^2 - t^2) = 2 r t in a
  stable form (Delingette's eq. 4.10 multiplied through by cos phi; no cancellation for any
  phi) is :func:`~fowljax.core.simplex.height_from_angle`. The damped scheme of eq. 4.7
  moves the nodes, a bounded ``lax.while_loop`` with a stop rule on the node displacement.
- :func:`inverse_least_squares`, beyond the thesis: the nonlinear least-squares problem
  min sum_i (phi_i(P) - phi_i*)^2 + sum_i |e_i(P) - e_i*|^2 + gauge residuals, solved by
  optimistix Levenberg-Marquardt, matrix-free (the Gauss-Newton systems by conjugate
  gradients on the normal equations: a dense Jacobian of 5120 nodes has 15360^2 entries).
  Its conditioning is that of a squared Laplacian, so the unknowns are the displacements of
  a multilevel (hierarchical) basis built from the dome's own subdivision: every coarser
  level's nodes, interpolated onto the finest level (:func:`multilevel_basis`). The solve is
  differentiable in the target angles by the implicit function theorem (optimistix
  ``ImplicitAdjoint``).

:func:`inverse_map` picks one by name and returns :class:`InverseSolution`.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import optimistix as optx
from jaxtyping import Array, Float, Int

from .results import RESULTS, result_of_optimistix
from .dome import simplex_mesh
from .simplex import height_from_angle, simplex_angles

__all__ = ["InverseSolution", "MultilevelBasis", "ThesisOptions", "LeastSquaresOptions",
           "dome_edge_length", "multilevel_basis", "inverse_thesis", "inverse_least_squares",
           "inverse_map", "METHODS", "STARTS"]

METHODS = ("thesis", "least_squares")
STARTS = ("dome", "thesis")  # where the least-squares solve starts (inverse_map)


class InverseSolution(eqx.Module):
    """Result of an inverse mapping. ``positions`` (n, 3) in the gauge of the module
    docstring (centroid 0, mean edge length :func:`dome_edge_length`); ``result`` a
    :class:`RESULTS` code; ``steps`` taken (outer iterations); ``phi_rms`` the RMS of
    phi(P) - phi* (rad) and ``metric_rms`` the RMS of e(P) - e* at the solution;
    ``solver_result`` the least-squares solve's own ``optimistix.RESULTS`` (which ``result``
    maps, :func:`~fowljax.core.results.result_of_optimistix`; None for the thesis
    iteration, which has no optimistix solve)."""

    positions: Float[Array, "n 3"]
    result: Int[Array, ""]
    steps: Int[Array, ""]
    phi_rms: Float[Array, ""]
    metric_rms: Float[Array, ""]
    solver_result: optx.RESULTS | None = None


@functools.lru_cache(maxsize=8)
def dome_edge_length(level: int) -> float:
    """Mean edge length of the unit dome's 2-simplex mesh: the gauge of the scale."""
    dome = simplex_mesh(level)
    d = dome.sphere[:, None, :] - dome.sphere[dome.neighbours]
    return float(np.linalg.norm(d, axis=-1).mean())


def _mean_edge(p, neighbours):
    # Every undirected edge appears twice among (i, neighbour k of i): the same mean.
    d = p[:, None, :] - p[neighbours]
    return jnp.mean(jnp.sqrt(jnp.sum(d * d, axis=-1) + 1e-300))


def _target_foot(metric, nb_positions):
    return jnp.einsum("nk,nkd->nd", metric, nb_positions)


def _regauge(p, p_prev, neighbours, edge):
    """Centre ``p`` on its centroid and scale it to mean edge length ``edge``; the same
    similarity to ``p_prev`` (so the velocity of eq. 4.7 is kept)."""
    c = jnp.mean(p, axis=0)
    s = edge / _mean_edge(p, neighbours)
    return (p - c) * s, (p_prev - c) * s


class _ThesisState(NamedTuple):
    p: Array
    p_prev: Array
    step: Array
    done: Array
    result: Array
    residual: Array


class ThesisOptions(NamedTuple):
    """Settings of :func:`inverse_thesis` (see there); :func:`inverse_map` fills them from
    its keywords, the reconstruct stage from ``[inverse]`` (``configs/thesis.toml``)."""

    max_steps: int = 2000
    tolerance: float = 1e-6
    alpha: float = 0.4
    beta: float = 0.5
    damping: float = 0.5
    max_height: float = 1.0
    ramp_steps: int = 0
    stall_tolerance: float = 0.0
    stall_steps: int = 200
    residual_tolerance: float = 0.0


class LeastSquaresOptions(NamedTuple):
    """Settings of :func:`inverse_least_squares` (see there); :func:`inverse_map` fills
    them from its keywords, the reconstruct stage from ``[inverse]``."""

    max_steps: int = 100
    tolerance: float = 1e-8
    cg_steps: int = 100
    metric_weight: float = 1.0
    continuation: int = 1
    adjoint_cg_steps: int = 2000


def inverse_thesis(phi: Float[Array, " n"], neighbours: Int[Array, "n 3"],
                   sphere: Float[Array, "n 3"], metric: Float[Array, "n 3"] | None = None, *,
                   options: ThesisOptions = ThesisOptions()) -> InverseSolution:
    """The thesis's iteration (module docstring), from the dome ``sphere``, with
    ``options`` (:class:`ThesisOptions`, whose fields are named below).

    P(t) = P(t-1) + (1 - k)(P(t-1) - P(t-2)) + beta (Q* - Q) + alpha (t* - t) N, with Q*
    the target foot (barycentre for ``metric`` None), t* = :func:`height_from_angle`
    (phi, r, |Q* - C|); after each step the gauge is restored. Stops (``successful``) when
    the RMS node displacement of a step falls below ``tolerance`` mean edge lengths. The
    target height is clipped to +/- ``max_height`` r (|phi| near pi asks for a needle, and
    one such node would otherwise throw its neighbours far off). Non-finite targets are not
    run (``degenerate_input``, the dome returned). ``stall_tolerance`` > 0 (beyond the
    thesis): also ``successful`` when the mean absolute simplex-angle residual
    mean |phi(P) - phi| (the SAI distance's measure; its RMS is held up by a few needle nodes
    long after the shape has settled) fell by less than that
    fraction over the last ``stall_steps`` steps (its value is read every ``stall_steps``
    steps, after any ramp); ``residual_tolerance`` > 0 (beyond the thesis): also
    ``successful`` once that residual is at most so many radians. ``ramp_steps`` > 0
    (beyond the thesis):
    the target angles move linearly from the dome's to ``phi`` over the first ``ramp_steps``
    steps (a homotopy; measured on a level-4 skull fit 5.2 % instead of 7.0 %, no gain on the
    bunny, so off by default). Defaults alpha = 0.4, beta = 0.5 reach in 4000 steps what
    0.2, 0.3 reach in 8000 (regularised Max Planck fit, level 4: 0.62 % of the diagonal)."""
    (max_steps, tolerance, alpha, beta, damping, max_height, ramp_steps, stall_tolerance,
     stall_steps, residual_tolerance) = options
    n = sphere.shape[0]
    metric = jnp.full((n, 3), 1.0 / 3.0) if metric is None else metric
    bad = _nonfinite(phi, metric)
    phi, metric = _finite(phi, metric)
    edge = _mean_edge(sphere, neighbours)

    phi0 = simplex_angles(sphere, neighbours).phi

    def forces(p, step, node):
        tau = jnp.minimum(1.0, (step + 1.0) / max(ramp_steps, 1))
        target = phi0 + tau * (phi - phi0)
        foot_target = _target_foot(metric, p[neighbours])
        l_target = jnp.linalg.norm(foot_target - node.circumcentre, axis=-1)
        t_target = jnp.clip(height_from_angle(target, node.r, l_target), -max_height * node.r,
                            max_height * node.r)
        return beta * (foot_target - node.foot) + alpha * (t_target - node.t)[:, None] * node.normal

    def body(s: _ThesisState) -> _ThesisState:
        node = simplex_angles(s.p, neighbours)
        p_new = s.p + (1.0 - damping) * (s.p - s.p_prev) + forces(s.p, s.step, node)
        p_new, p_old = _regauge(p_new, s.p, neighbours, edge)
        move = jnp.sqrt(jnp.mean(jnp.sum((p_new - p_old) ** 2, axis=-1))) / edge
        finite = jnp.all(jnp.isfinite(p_new))
        residual = jnp.mean(jnp.abs(node.phi - phi))
        check = (s.step % stall_steps == 0) & (s.step >= ramp_steps) & (s.step > 0)
        stalled = (check & (stall_tolerance > 0) & jnp.isfinite(s.residual)
                   & (s.residual - residual <= stall_tolerance * s.residual))
        small = (residual <= residual_tolerance) & (s.step >= ramp_steps)
        converged = finite & (((move < tolerance) & (s.step >= ramp_steps)) | stalled | small)
        return _ThesisState(
            p=jnp.where(finite, p_new, s.p), p_prev=jnp.where(finite, p_old, s.p_prev),
            step=s.step + 1, done=converged | ~finite,
            result=jnp.where(converged, int(RESULTS.successful),
                             jnp.where(finite, s.result, int(RESULTS.nonfinite))),
            residual=jnp.where(check, residual, s.residual))

    init = _ThesisState(sphere, sphere, jnp.asarray(0), jnp.asarray(False),
                        jnp.asarray(int(RESULTS.max_steps_reached)),
                        jnp.asarray(jnp.inf, sphere.dtype))
    init = init._replace(done=bad, result=jnp.where(bad, int(RESULTS.degenerate_input),
                                                    init.result))
    final = jax.lax.while_loop(lambda s: ~s.done & (s.step < max_steps), body, init)
    return _solution(final.p, final.result, final.step, phi, metric, neighbours)


def _nonfinite(phi, metric):
    return ~(jnp.all(jnp.isfinite(phi)) & jnp.all(jnp.isfinite(metric)))


def _finite(phi, metric):
    return (jnp.where(jnp.isfinite(phi), phi, 0.0),
            jnp.where(jnp.isfinite(metric), metric, 1.0 / 3.0))


def _solution(p, result, steps, phi, metric, neighbours, solver_result=None
              ) -> InverseSolution:
    node = simplex_angles(p, neighbours)
    phi_rms = jnp.sqrt(jnp.mean((node.phi - phi) ** 2))
    metric_rms = jnp.sqrt(jnp.mean((node.metric - metric) ** 2))
    return InverseSolution(p, jnp.asarray(result), jnp.asarray(steps), phi_rms, metric_rms,
                           solver_result)


class MultilevelBasis(NamedTuple):
    """The hierarchical basis of :func:`multilevel_basis`: for each level l = 0..L, the
    (n, 4) indices into that level's nodes and (n, 4) interpolation weights giving the
    finest level's nodes; ``scales`` (L+1,) the weight of each level's displacements."""

    index: tuple
    weight: tuple
    scales: tuple


def _prolongation(level: int):
    """Level ``level`` nodes as convex combinations of their parent node (level - 1) and the
    parent's three neighbours: (n, 4) indices and weights (planar barycentric coordinates
    of the child in the triangle of the parent and the two neighbours nearest to it)."""
    fine, coarse = simplex_mesh(level), simplex_mesh(level - 1)
    n_coarse = coarse.n_nodes
    parent = np.arange(fine.n_nodes) % n_coarse  # child c of face f is c * F + f (dome.py)
    idx = np.concatenate([parent[:, None], coarse.neighbours[parent]], axis=1)
    pts = coarse.sphere[idx]  # (n, 4, 3)
    x = fine.sphere
    w = np.zeros((fine.n_nodes, 4))
    best = np.full(fine.n_nodes, -np.inf)
    for a, b in ((1, 2), (2, 3), (3, 1)):  # triangles (parent, neighbour a, neighbour b)
        m = np.stack([pts[:, 0], pts[:, a], pts[:, b]], axis=2)  # (n, 3, 3) columns
        lam = np.linalg.solve(m, x[..., None])[..., 0]
        lam /= lam.sum(axis=1, keepdims=True)
        score = lam.min(axis=1)
        take = score > best
        best = np.where(take, score, best)
        cand = np.zeros((fine.n_nodes, 4))
        cand[:, 0], cand[:, a], cand[:, b] = lam[:, 0], lam[:, 1], lam[:, 2]
        w = np.where(take[:, None], cand, w)
    w = np.clip(w, 0.0, None)
    return idx.astype(np.int32), w / w.sum(axis=1, keepdims=True)


@functools.lru_cache(maxsize=8)
def multilevel_basis(level: int, growth: float = 1.0) -> MultilevelBasis:
    """A hierarchical basis on the dome of ``level``: the displacement of a level-l node is
    interpolated to the finest level through every intermediate level (each child from its
    parent and the parent's neighbours, :func:`_prolongation`), composed into (n, 4^(L-l))
    sparse rows, kept as the 4 largest weights. Level l is weighted growth^(L - l); 1 (the
    default) converged best on ellipsoids at levels 2-3 among 1, 1.5, 2, 4 and no basis
    (without it, Levenberg-Marquardt with 40 CG steps stalls far from the solution)."""
    index, weight = [], []
    for l in range(level + 1):  # noqa: E741
        # Compose the prolongations l -> l+1 -> ... -> level, row by row (fine node).
        comp_idx = np.arange(simplex_mesh(l).n_nodes)[:, None]
        comp_w = np.ones((simplex_mesh(l).n_nodes, 1))
        for k in range(l + 1, level + 1):
            pi, pw = _prolongation(k)
            # child row = sum_j pw[j] * (row of coarse node pi[j])
            ci = comp_idx[pi].reshape(len(pi), -1)
            cw = (pw[:, :, None] * comp_w[pi]).reshape(len(pi), -1)
            comp_idx, comp_w = _merge_rows(ci, cw, keep=4)
        index.append(comp_idx.astype(np.int32))
        weight.append(comp_w)
    scales = tuple(float(growth ** (level - l)) for l in range(level + 1))  # noqa: E741
    return MultilevelBasis(tuple(index), tuple(weight), scales)


def _merge_rows(idx, w, keep):
    """Sum duplicate indices per row, keep the ``keep`` largest weights, renormalise."""
    order = np.argsort(idx, axis=1)
    idx = np.take_along_axis(idx, order, axis=1)
    w = np.take_along_axis(w, order, axis=1)
    same = np.concatenate([np.zeros((len(idx), 1), bool), idx[:, 1:] == idx[:, :-1]], axis=1)
    # accumulate runs of equal indices into their first entry
    for j in range(idx.shape[1] - 1, 0, -1):
        add = same[:, j]
        w[add, j - 1] += w[add, j]
        w[add, j] = 0.0
    top = np.argsort(-w, axis=1)[:, :keep]
    idx = np.take_along_axis(idx, top, axis=1)
    w = np.take_along_axis(w, top, axis=1)
    if w.shape[1] < keep:
        pad = keep - w.shape[1]
        idx = np.concatenate([idx, np.repeat(idx[:, :1], pad, axis=1)], axis=1)
        w = np.concatenate([w, np.zeros((len(w), pad))], axis=1)
    return idx, w / w.sum(axis=1, keepdims=True)


def _expand(z, basis_index, basis_weight, scales):
    """Finest-level displacement sum_l scale_l * P_l z_l."""
    return sum(s * jnp.einsum("nk,nkd->nd", w, zl[i])
               for zl, i, w, s in zip(z, basis_index, basis_weight, scales))


class _InexactCG(lx.AbstractLinearSolver):
    """Conjugate gradients stopped at ``max_steps`` without failing: the truncated
    (inexact) Newton step of a matrix-free Gauss-Newton method. ``psd``: treat the operator
    as positive semidefinite (the Hessian at a minimum, in the implicit adjoint)."""

    inner: lx.CG
    psd: bool = eqx.field(static=True, default=False)

    def init(self, operator, options):
        if self.psd:
            operator = lx.TaggedLinearOperator(
                operator, frozenset({lx.symmetric_tag, lx.positive_semidefinite_tag}))
        return self.inner.init(operator, options)

    def compute(self, state, vector, options):
        value, result, stats = self.inner.compute(state, vector, options)
        result = lx.RESULTS.where(result == lx.RESULTS.max_steps_reached,
                                  lx.RESULTS.successful, result)
        return value, result, stats

    def transpose(self, state, options):
        return self.inner.transpose(state, options)

    def conj(self, state, options):
        return self.inner.conj(state, options)

    def assume_full_rank(self):
        return self.inner.assume_full_rank()


def _residuals(z, args):
    (phi, metric, neighbours, base, sphere, edge, index, weight, scales, w_metric) = args
    p = base + _expand(z, index, weight, scales)
    node = simplex_angles(p, neighbours)
    r_phi = node.phi - phi
    r_metric = w_metric * (node.metric[:, :2] - metric[:, :2])
    n = p.shape[0]
    root_n = jnp.sqrt(n)
    centroid = root_n * jnp.mean(p, axis=0) / edge
    scale = root_n * (_mean_edge(p, neighbours) / edge - 1.0)
    # No net rotation from the start (its mean angular displacement, sum b x (p - b) = 0):
    # the angles and the metric do not see a rotation, so without it the solution, and the
    # derivative of anything that does, would not be unique.
    radius = jnp.sqrt(jnp.mean(jnp.sum(base * base, axis=1)))
    turn = root_n * jnp.mean(jnp.cross(base, p - base), axis=0) / (edge * radius)
    return (r_phi, r_metric.reshape(-1), jnp.concatenate([centroid, scale[None], turn]))


def inverse_least_squares(phi: Float[Array, " n"], neighbours: Int[Array, "n 3"],
                          sphere: Float[Array, "n 3"], basis: MultilevelBasis,
                          metric: Float[Array, "n 3"] | None = None, *,
                          options: LeastSquaresOptions = LeastSquaresOptions(),
                          initial: Float[Array, "n 3"] | None = None) -> InverseSolution:
    """The least-squares inverse mapping (module docstring), from the dome ``sphere``,
    with ``options`` (:class:`LeastSquaresOptions`, whose fields are named below).

    Residuals: phi_i(P) - phi_i (n), ``metric_weight`` (e_i - e_i*) for e1, e2 (2n), and
    sqrt(n) times the gauge (centroid / edge, mean edge / edge - 1, and the mean of
    b_i x (p_i - b_i) / (edge rms|b|) for the start b: 7).
    Unknowns: the displacements of ``basis`` (:func:`multilevel_basis` of the
    dome's level) from ``initial`` (default the dome). Solver: ``optimistix.LevenbergMarquardt``
    with rtol = atol = ``tolerance`` and ``lineax.Normal`` conjugate gradients truncated at
    ``cg_steps``. With ``continuation`` = K > 1 the targets move from the dome's own angles
    and metric parameters to the given ones in K stages, each solve starting from the last
    (``max_steps`` per stage); ``steps`` counts them all. Differentiable in ``phi`` and
    ``metric`` by the implicit function theorem at the final stage. Non-finite targets give
    ``degenerate_input`` and the dome."""
    max_steps, tolerance, cg_steps, metric_weight, continuation, adjoint_cg_steps = options
    n = sphere.shape[0]
    metric = jnp.full((n, 3), 1.0 / 3.0) if metric is None else metric
    bad = _nonfinite(phi, metric)
    phi, metric = _finite(phi, metric)
    edge = _mean_edge(sphere, neighbours)
    start = sphere if initial is None else initial
    z0 = tuple(jnp.zeros((20 * 4**level, 3)) for level in range(len(basis.index)))
    index = tuple(jnp.asarray(i) for i in basis.index)
    weight = tuple(jnp.asarray(w) for w in basis.weight)
    cg = _InexactCG(lx.CG(rtol=0.0, atol=0.0, max_steps=cg_steps, stabilise_every=None))
    solver = optx.LevenbergMarquardt(rtol=tolerance, atol=tolerance, norm=optx.rms_norm,
                                     linear_solver=lx.Normal(cg))
    adjoint = optx.ImplicitAdjoint(linear_solver=_InexactCG(
        lx.CG(rtol=1e-10, atol=1e-12, max_steps=adjoint_cg_steps), psd=True))

    def solve(base, target_phi, target_metric):
        args = (target_phi, target_metric, neighbours, base, sphere, edge, index, weight,
                basis.scales, metric_weight)
        sol = optx.least_squares(_residuals, solver, z0, args, max_steps=max_steps,
                                 throw=False, adjoint=adjoint)
        return base + _expand(sol.value, index, weight, basis.scales), sol

    steps = jnp.asarray(0)
    base = start
    if continuation > 1:
        node0 = simplex_angles(jax.lax.stop_gradient(start), neighbours)
        phi_s, metric_s = jax.lax.stop_gradient(phi), jax.lax.stop_gradient(metric)

        def stage(k, carry):
            p, count = carry
            tau = k / continuation
            p, sol = solve(p, node0.phi + tau * (phi_s - node0.phi),
                           node0.metric + tau * (metric_s - node0.metric))
            return p, count + sol.stats["num_steps"]

        base, steps = jax.lax.fori_loop(1, continuation, stage, (start, steps))
        base = jax.lax.stop_gradient(base)
    p, sol = solve(base, phi, metric)
    steps = steps + sol.stats["num_steps"]
    result = result_of_optimistix(sol.result)
    result = jnp.where(jnp.all(jnp.isfinite(p)), result, int(RESULTS.nonfinite))
    p = jnp.where(bad, sphere, p)
    result = jnp.where(bad, int(RESULTS.degenerate_input), result)
    return _solution(p, result, steps, phi, metric, neighbours, sol.result)


def inverse_map(phi, level: int, metric=None, *, method: str = "least_squares",
                max_steps: int | None = None, tolerance: float | None = None,
                start: str = "dome", start_steps: int = 4000, **kwargs) -> InverseSolution:
    """Inverse mapping of simplex angles ``phi`` (n,) on the dome of ``level`` by ``method``
    (``"thesis"``: :func:`inverse_thesis`; ``"least_squares"``: :func:`inverse_least_squares`).
    Jitted; ``kwargs`` go to the method. Defaults: thesis 2000 steps, tolerance 1e-6;
    least squares 100 steps, tolerance 1e-8.

    ``start`` (least squares only, beyond the thesis): ``"dome"`` solves from the sphere;
    ``"thesis"`` from the thesis iteration's result (``start_steps`` steps), so the solve
    only polishes it (default 10 steps then). Measured at level 4 (regularised fits): bunny
    node RMS 3.75 % vs 6.27 % from the dome, Max Planck 1.35 % vs 1.48 %, in 6-7 s instead
    of 30-34 s (experiments/README.md). ``steps`` then counts both stages. The gradient in
    ``phi`` is the least-squares solution's (the start carries none)."""
    if method not in METHODS:
        raise ValueError(f"unknown inverse-mapping method {method!r}; one of {METHODS}")
    if start not in STARTS:
        raise ValueError(f"unknown least-squares start {start!r}; one of {STARTS}")
    dome = simplex_mesh(level)
    phi = jnp.asarray(phi, dtype=float)  # strong float type: one compilation per shape
    metric = None if metric is None else jnp.asarray(metric, dtype=float)
    if phi.shape != (dome.n_nodes,):
        raise ValueError(f"phi must have shape ({dome.n_nodes},) for dome level {level}, "
                         f"got {phi.shape}")
    nb, sphere = jnp.asarray(dome.neighbours), jnp.asarray(dome.sphere)
    if method == "thesis":
        options = ThesisOptions(max_steps=max_steps or 2000, tolerance=tolerance or 1e-6,
                                **kwargs)
        return _jit_thesis(phi, nb, sphere, metric, options=options)
    initial = kwargs.pop("initial", None)
    if start == "thesis":
        if initial is not None:
            raise ValueError("initial positions apply to start='dome'; start='thesis' begins "
                             "at the thesis iteration's result")
        thesis = {k: kwargs.pop(k) for k in ThesisOptions._fields[2:] if k in kwargs}
        first = _jit_thesis(phi, nb, sphere, metric, options=ThesisOptions(
            max_steps=start_steps, tolerance=1e-6, **thesis))
        options = LeastSquaresOptions(max_steps=max_steps or 10, tolerance=tolerance or 1e-8,
                                      **kwargs)
        sol = _jit_least_squares(phi, nb, sphere, multilevel_basis(level), metric,
                                 options=options,
                                 initial=jax.lax.stop_gradient(first.positions))
        # A polish of a fixed few steps that ends at its step limit has done what it was
        # asked: the result is the first stage's unless the polish failed.
        result = jnp.where(sol.result == int(RESULTS.max_steps_reached), first.result,
                           sol.result)
        return eqx.tree_at(lambda s: (s.steps, s.result), sol,
                           (sol.steps + first.steps, result))
    options = LeastSquaresOptions(max_steps=max_steps or 100, tolerance=tolerance or 1e-8,
                                  **kwargs)
    return _jit_least_squares(phi, nb, sphere, multilevel_basis(level), metric,
                              options=options, initial=initial)


_jit_thesis = eqx.filter_jit(inverse_thesis)
_jit_least_squares = eqx.filter_jit(inverse_least_squares)
