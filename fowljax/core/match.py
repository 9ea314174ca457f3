"""Matching two SAIs on the same dome (thesis 4.4; SPEC 3.6), and sampling an SAI anywhere
on the sphere.

A correspondence is fixed by matching node 0 of A (the anchor) to a node j of B with the
anchor's neighbours going to j's in one of 3 cyclic orders k: 3n candidates. As SPEC 3.6
explains, a node-by-node propagation of such a match conflicts almost everywhere on this
mesh, so (after Hebert, Ikeuchi & Delingette 1995) each candidate is read as a **rotation of
the sphere**: the rotation R that best takes the anchor and its three neighbours onto j and
its neighbours in that order (Kabsch, closed form by a 3 x 3 SVD). Its score is the mean of
|phi_A(s_m) - phi_B(R s_m)| over A's nodes s_m, with phi_B sampled at the rotated positions
by the piecewise-linear interpolation :func:`sample_sai` (never nearest node: the same
sampler serves the continuous refinement). With ``mirror``, A's sphere is first reflected
(x -> -x, which reverses the cyclic order), giving 3n more candidates T = R M.

Cost, and what keeps it exact where it matters: scoring all 3n candidates on all n nodes is
3n^2 samples (2.4e8 per pair at level 4). The candidates depend only on the dome, so for a
subsample of A's nodes (the nodes nearest to a coarser dome's, 320 at level 2) the located
triangle and barycentric coordinates of every candidate are computed once per dome
(:func:`candidate_table`). A pair then costs 3n x 320 gathers on lightly smoothed SAIs
(coarse score); the best ``top_k`` candidates are rescored exactly, on all nodes and the raw
SAIs; the best of those is refined continuously over SO(3) (Levenberg-Marquardt on the
rotation vector, on progressively less smoothed SAIs). :func:`exhaustive_scores` is the
reference: every candidate scored exactly.

Sampling (:func:`sample_sai`): the node of dome triangle T sits at its centroid; a point q
in T (located by descending the subdivision hierarchy from the icosahedron, 20 + 4 per
level triangle tests) with planar barycentric coordinates (l_a, l_b, l_c) in T and
l_min = min l gets 3 l_min phi_T + sum_k (l_k - l_min) phi_(v_k), the dome vertices' values
being the means of the nodes of their cells: linear on the three triangles (centroid, edge),
continuous on the sphere.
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
from ._rotation import rotation_from_vector
from ._vec import Vec3, cross3, dot3
from .dome import geodesic_dome, simplex_mesh

__all__ = ["DomeLocator", "dome_locator", "locate", "vertex_values", "sample_sai",
           "smooth_sai", "rotation_from_vector", "candidate_transforms", "candidate_table",
           "exhaustive_scores", "transform_scores", "MatchSolution", "MatchOptions", "match_sais",
           "resample_sai", "coarse_samples", "MeanAlignment", "align_to_mean", "MIRROR"]

MIRROR = np.diag([-1.0, 1.0, 1.0])


class DomeLocator(NamedTuple):
    """Point location on the dome of ``level``: ``planes`` per level l (F_l, 3, 3) the unit
    normals of each triangle's edge planes (inward: q . n >= 0 inside), ``faces`` (F, 3) the
    finest triangles' vertices, ``cells`` (V, 6) the nodes around each vertex (-1 padded)."""

    planes: tuple
    faces: Array
    cells: Array


@functools.lru_cache(maxsize=8)
def dome_locator(level: int) -> DomeLocator:
    """The :class:`DomeLocator` of ``level`` (host, numpy, cached)."""
    planes = []
    for lv in range(level + 1):
        v, f = geodesic_dome(lv)
        a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
        n = np.stack([np.cross(a, b), np.cross(b, c), np.cross(c, a)], axis=1)
        planes.append(n / np.linalg.norm(n, axis=-1, keepdims=True))
    _, f = geodesic_dome(level)
    return DomeLocator(tuple(planes), f.astype(np.int32), simplex_mesh(level).cells)


def locate(q: Float[Array, "3"], planes: tuple) -> Int[Array, ""]:
    """The finest dome triangle containing the direction ``q``, by descending the
    subdivision: the best of the 20 icosahedron faces, then of the 4 children at each level
    (child c of triangle f of level l is triangle c F_l + f of level l + 1, as
    :mod:`fowljax.core.dome` builds them); "best" is the largest min_k q . n_k, so a point
    on an edge picks either side."""
    def inside(level_planes, f):
        n = level_planes[f]  # (k, 3 edges, 3); written per component (no batched matmul)
        return jnp.min(n[..., 0] * q[0] + n[..., 1] * q[1] + n[..., 2] * q[2], axis=-1)

    face = jnp.argmax(inside(planes[0], jnp.arange(planes[0].shape[0])))
    for lv in range(1, len(planes)):
        n_parent = planes[lv - 1].shape[0]
        children = face + n_parent * jnp.arange(4)
        face = children[jnp.argmax(inside(planes[lv], children))]
    return face


def _rotate(points: Float[Array, "m 3"], t: Float[Array, "3 3"]) -> Float[Array, "m 3"]:
    """``points @ t.T`` written per component (a batched matmul of 3-vectors is slow on the
    CPU)."""
    x, y, z = points[:, 0], points[:, 1], points[:, 2]
    return jnp.stack([t[i, 0] * x + t[i, 1] * y + t[i, 2] * z for i in range(3)], axis=1)


def _barycentric(q, faces, vertices, face):
    a, b, c = (Vec3.of(x) for x in vertices[faces[face]])
    q = Vec3.of(q)
    lam = jnp.stack([dot3(q, cross3(b, c)), dot3(q, cross3(c, a)), dot3(q, cross3(a, b))])
    lam = jnp.maximum(lam, 0.0)
    return lam / jnp.maximum(jnp.sum(lam), 1e-300)


def vertex_values(phi: Float[Array, " n"], cells: Int[Array, "V 6"]) -> Float[Array, " V"]:
    """The mean of ``phi`` over the nodes of each dome vertex's cell."""
    ok = cells >= 0
    return jnp.sum(jnp.where(ok, phi[jnp.maximum(cells, 0)], 0.0), axis=1) / jnp.sum(ok, axis=1)


def _interpolate(phi, phi_v, faces, face, lam):
    lmin = jnp.min(lam, axis=-1, keepdims=True)
    return (3.0 * lmin[..., 0] * phi[face]
            + jnp.sum((lam - lmin) * phi_v[faces[face]], axis=-1))


def sample_sai(phi: Float[Array, " n"], points: Float[Array, "m 3"], level: int) -> Array:
    """The SAI ``phi`` of the dome of ``level`` at the unit directions ``points`` (m,),
    by the piecewise-linear interpolation of the module docstring."""
    face, lam = _locate_many(points, level)
    loc = dome_locator(level)
    return _interpolate(phi, vertex_values(phi, jnp.asarray(loc.cells)),
                        jnp.asarray(loc.faces), face, lam)


def _locate_many(points, level):
    loc = dome_locator(level)
    planes = tuple(jnp.asarray(p) for p in loc.planes)
    vertices = jnp.asarray(geodesic_dome(level).vertices)
    faces = jnp.asarray(loc.faces)

    def one(q):
        face = locate(q, planes)
        return face, _barycentric(q, faces, vertices, face)

    return jax.vmap(one)(points)


def smooth_sai(phi: Float[Array, " n"], neighbours: Int[Array, "n 3"], rounds: int) -> Array:
    """``rounds`` passes of phi_i <- (phi_i + sum of its 3 neighbours) / 4 (a low-pass of
    radius about sqrt(rounds) node spacings)."""
    def one(_, x):
        return (x + jnp.sum(x[neighbours], axis=1)) / 4.0
    if isinstance(rounds, int) and rounds == 0:
        return phi
    return jax.lax.fori_loop(0, rounds, one, phi)  # a traced count: a while loop


@functools.lru_cache(maxsize=8)
def candidate_transforms(level: int, mirror: bool, anchor: int = 0) -> np.ndarray:
    """The 3n candidate maps T (3n, 3, 3) of the module docstring, candidate 3 j + k matching
    ``anchor`` to node j with neighbour order shifted by k; T = R (proper), or T = R M
    with ``mirror`` (det -1). Host, numpy, cached."""
    dome = simplex_mesh(level)
    s, nb = dome.sphere, dome.neighbours
    m = MIRROR if mirror else np.eye(3)
    a = nb[anchor]
    src = np.concatenate([s[anchor][None], s[a]]) @ m.T  # (4, 3), mirrored if asked
    k = np.arange(3)
    orders = [(k + shift) % 3 if not mirror else (shift - k) % 3 for shift in range(3)]
    dst = np.stack([np.concatenate([s[:, None], s[nb[:, o]]], axis=1) for o in orders],
                   axis=1).reshape(-1, 4, 3)  # (3n, 4, 3), candidate 3 j + shift
    h = np.einsum("cpi,pj->cij", dst, src)  # sum_p y_p x_p^T
    u, _, vt = np.linalg.svd(h)
    d = np.sign(np.linalg.det(u @ vt))
    u[:, :, 2] *= d[:, None]
    return (u @ vt) @ m


@functools.lru_cache(maxsize=8)
def coarse_samples(level: int, coarse_level: int) -> np.ndarray:
    """Indices of the nodes of ``level`` nearest to the nodes of ``coarse_level``."""
    fine = simplex_mesh(level).sphere
    coarse = simplex_mesh(min(coarse_level, level)).sphere
    return np.unique(np.argmax(coarse @ fine.T, axis=1)).astype(np.int32)


@functools.lru_cache(maxsize=4)
def candidate_table(level: int, mirror: bool, coarse_level: int = 2):
    """For every candidate and every coarse sample node m of A: the located triangle (3n, m)
    int32 and barycentric coordinates (3n, m, 3) float32 of T s_m. Depends on the dome
    only; computed once (JAX, chunked) and cached. Returns (samples, faces, lambdas)."""
    samples = coarse_samples(level, coarse_level)
    transforms = jnp.asarray(candidate_transforms(level, mirror))
    pts = jnp.asarray(simplex_mesh(level).sphere[samples])

    @jax.jit
    def chunk(t):
        q = jnp.einsum("cij,mj->cmi", t, pts).reshape(-1, 3)
        face, lam = _locate_many(q, level)
        return (face.reshape(t.shape[0], -1).astype(jnp.int32),
                lam.reshape(t.shape[0], -1, 3).astype(jnp.float32))

    size = 512
    out = [chunk(transforms[i:i + size]) for i in range(0, transforms.shape[0], size)]
    faces = np.concatenate([np.asarray(f) for f, _ in out])
    lams = np.concatenate([np.asarray(lam) for _, lam in out])
    return samples, faces, lams


def transform_scores(phi_a: Float[Array, " n"], phi_b: Float[Array, " n"],
                     transforms: Float[Array, "k 3 3"], level: int, *,
                     chunk: int = 64) -> Float[Array, " k"]:
    """Exact scores mean_m |phi_A(s_m) - phi_B(T s_m)| over all nodes, for each T."""
    loc = dome_locator(level)
    sphere = jnp.asarray(simplex_mesh(level).sphere)
    faces = jnp.asarray(loc.faces)
    phi_v = vertex_values(phi_b, jnp.asarray(loc.cells))

    def one(t):
        face, lam = _locate_many(_rotate(sphere, t), level)
        return jnp.mean(jnp.abs(phi_a - _interpolate(phi_b, phi_v, faces, face, lam)))

    k = transforms.shape[0]
    pad = (-k) % chunk
    padded = jnp.concatenate([transforms, jnp.broadcast_to(jnp.eye(3), (pad, 3, 3))])
    scores = jax.lax.map(jax.vmap(one), padded.reshape(-1, chunk, 3, 3)).reshape(-1)
    return scores[:k]


def exhaustive_scores(phi_a, phi_b, level: int, *, mirror: bool = False, chunk: int = 64):
    """Every candidate's exact score (3n,) (6n with ``mirror``: proper ones first): the
    reference the coarse-to-fine search of :func:`match_sais` is checked against."""
    t = candidate_transforms(level, False)
    if mirror:
        t = np.concatenate([t, candidate_transforms(level, True)])
    return jax.jit(functools.partial(transform_scores, level=level, chunk=chunk))(
        phi_a, phi_b, jnp.asarray(t))


class MatchSolution(eqx.Module):
    """Result of :func:`match_sais`. The correspondence: A's anchor node to B's ``node``
    with neighbour order shift ``order``, ``mirrored`` (bool); ``candidate`` its index
    (proper candidates 0..3n-1, mirrored 3n..6n-1); ``transform`` (3, 3) the refined
    orthogonal map with phi_A(s) ~ phi_B(T s) (det -1 when mirrored); ``rotation`` its
    proper part R (T = R M when mirrored, M = diag(-1, 1, 1)); ``distance`` mean |phi_A(s_m)
    - phi_B(T s_m)| over A's nodes (rad) after refinement, ``candidate_distance`` the same
    for the best candidate before it; ``smoothed_distance`` the distance at T of both SAIs
    smoothed (``distance_smoothing`` rounds of :func:`smooth_sai`) divided by mean |phi_A|
    smoothed alike: less sensitive to node-level noise of the fits (beyond the thesis);
    ``result`` the refinement's :class:`RESULTS` code."""

    node: Int[Array, ""]
    order: Int[Array, ""]
    mirrored: Array
    candidate: Int[Array, ""]
    transform: Float[Array, "3 3"]
    rotation: Float[Array, "3 3"]
    distance: Float[Array, ""]
    candidate_distance: Float[Array, ""]
    smoothed_distance: Float[Array, ""]
    result: Int[Array, ""]


def _refine(phi_a, phi_b, t0, level, neighbours, smoothing, max_steps, nodes):
    """Levenberg-Marquardt on the rotation vector w of T = exp(w) T0, residuals
    phi_A(s_m) - phi_B(exp(w) T0 s_m) over A's ``nodes``, on SAIs smoothed by each of
    ``smoothing`` in turn."""
    sphere = jnp.asarray(simplex_mesh(level).sphere)[nodes]
    loc = dome_locator(level)
    faces, cells = jnp.asarray(loc.faces), jnp.asarray(loc.cells)
    solver = optx.LevenbergMarquardt(rtol=1e-6, atol=1e-8, linear_solver=lx.QR())

    def stage(carry, rounds):  # one solve per smoothing, scanned: traced once
        t, result = carry
        a = smooth_sai(phi_a, neighbours, rounds)[nodes]
        b = smooth_sai(phi_b, neighbours, rounds)
        b_v = vertex_values(b, cells)

        def residuals(w, t_base):
            q = _rotate(sphere, rotation_from_vector(w) @ t_base)
            face, lam = _locate_many(jax.lax.stop_gradient(q), level)
            lam = _bary_diff(q, face, level)
            return a - _interpolate(b, b_v, faces, face, lam)

        sol = optx.least_squares(residuals, solver, jnp.zeros(3), t, max_steps=max_steps,
                                 throw=False)
        result = jnp.where(result == int(RESULTS.successful),
                           result_of_optimistix(sol.result), result)
        return (rotation_from_vector(sol.value) @ t, result), None

    start = (t0, jnp.asarray(int(RESULTS.successful)))
    if not smoothing:
        return start
    (t, result), _ = jax.lax.scan(stage, start, jnp.asarray(smoothing, jnp.int32))
    return t, result


def _bary_diff(q, face, level):
    """Barycentric coordinates of ``q`` in the given (fixed) triangles, differentiable in q."""
    loc = dome_locator(level)
    vertices = jnp.asarray(geodesic_dome(level).vertices)
    return jax.vmap(_barycentric, (0, None, None, 0))(q, jnp.asarray(loc.faces), vertices,
                                                       face)


class MatchOptions(NamedTuple):
    """How :func:`match_sais` searches (module docstring): all candidates scored on the
    coarse samples of ``coarse_level`` with both SAIs smoothed by ``coarse_smoothing``
    rounds, the best ``top_k`` rescored exactly (all nodes, raw SAIs), the best refined
    (``refine_smoothing`` stages of at most ``refine_steps`` Levenberg-Marquardt steps,
    residuals on the samples of ``refine_level``); ``distance_smoothing`` rounds for the
    smoothed distance; ``chunk`` candidates scored at a time (memory, not results). Not
    stated in the thesis, which scores every candidate exactly."""

    coarse_level: int = 2
    coarse_smoothing: int = 4
    top_k: int = 8
    refine_smoothing: tuple = (8, 0)
    refine_steps: int = 10
    refine_level: int = 3
    distance_smoothing: int = 4
    chunk: int = 1024


def match_sais(phi_a: Float[Array, "... n"], phi_b: Float[Array, "... n"], level: int, *,
               mirror: bool = False, options: MatchOptions = MatchOptions()) -> MatchSolution:
    """Match SAI ``phi_b`` to ``phi_a`` (same dome ``level``), module docstring: all 3n
    candidates (6n with ``mirror``) ranked coarsely, the best rescored exactly and refined
    (``options``, :class:`MatchOptions`); the refinement is kept only if it lowers the
    exact distance.

    Batched: leading axes of ``phi_a`` and ``phi_b`` (equal) are pairs, matched in one call;
    the coarse stage gathers rows of all pairs' SAIs at once (``chunk`` candidates at a
    time), the rest is vmapped. The fields of the solution gain those axes."""
    phi_a, phi_b = jnp.asarray(phi_a), jnp.asarray(phi_b)
    if phi_a.shape != phi_b.shape:
        raise ValueError(f"phi_a {phi_a.shape} and phi_b {phi_b.shape} differ in shape")
    n = simplex_mesh(level).n_nodes
    if phi_a.shape[-1] != n:
        raise ValueError(f"SAIs of dome level {level} have {n} nodes, got {phi_a.shape[-1]}")
    batch = phi_a.shape[:-1]
    options = options._replace(refine_smoothing=tuple(options.refine_smoothing))
    tables = _device_tables(level, bool(mirror), options.coarse_level)
    refine_nodes = jnp.asarray(coarse_samples(level, options.refine_level))
    sol = _match(phi_a.reshape(-1, n), phi_b.reshape(-1, n), tables, refine_nodes, level=level,
                 options=options)
    return jax.tree.map(lambda x: x.reshape(batch + x.shape[1:]), sol)


@functools.lru_cache(maxsize=4)
def _device_tables(level: int, mirror: bool, coarse_level: int):
    """The candidate tables (proper, then mirrored) and transforms as device arrays, cached."""
    keys = (False, True) if mirror else (False,)
    tables = [candidate_table(level, m, coarse_level) for m in keys]
    return (jnp.asarray(np.concatenate([f for _, f, _ in tables])),
            jnp.asarray(np.concatenate([lam for _, _, lam in tables])),
            jnp.asarray(np.concatenate([candidate_transforms(level, m) for m in keys])),
            jnp.asarray(tables[0][0]))


def _coarse_scores(a_s, b_s, faces, cells, faces_c, lams_c, chunk):
    """Mean |a - b(T s_m)| over the samples for every candidate and every pair: a_s (P, m),
    b_s (P, n) smoothed SAIs; returns (P, C). Rows of the (n + V, P) value table are
    gathered for all pairs at once."""
    table = jnp.concatenate([b_s.T, jax.vmap(vertex_values, (0, None))(b_s, cells).T])
    n = b_s.shape[1]
    corners = faces + n  # rows of the vertex values
    n_cand = faces_c.shape[0]
    pad = (-n_cand) % chunk
    fc = jnp.concatenate([faces_c, jnp.zeros((pad,) + faces_c.shape[1:], faces_c.dtype)])
    lc = jnp.concatenate([lams_c, jnp.full((pad,) + lams_c.shape[1:], 1 / 3, lams_c.dtype)])

    def one(args):
        f, lam = args  # (c, m), (c, m, 3)
        lam = lam.astype(table.dtype)
        lmin = jnp.min(lam, axis=-1, keepdims=True)
        w = lam - lmin  # (c, m, 3)
        value = 3.0 * lmin * table[f] + jnp.einsum("cmk,cmkp->cmp", w, table[corners[f]])
        return jnp.mean(jnp.abs(a_s.T[None] - value), axis=1)  # (c, P)

    out = jax.lax.map(one, (fc.reshape((-1, chunk) + fc.shape[1:]),
                            lc.reshape((-1, chunk) + lc.shape[1:])))
    return out.reshape(-1, a_s.shape[0])[:n_cand].T


@functools.partial(jax.jit, static_argnames=("level", "options"))
def _match(phi_a, phi_b, tables, refine_nodes, *, level, options: MatchOptions):
    faces_c, lams_c, transforms, samples = tables
    coarse_smoothing, top_k, chunk = options.coarse_smoothing, options.top_k, options.chunk
    refine_smoothing, refine_steps = options.refine_smoothing, options.refine_steps
    distance_smoothing = options.distance_smoothing
    dome = simplex_mesh(level)
    neighbours = jnp.asarray(dome.neighbours)
    loc = dome_locator(level)
    faces, cells = jnp.asarray(loc.faces), jnp.asarray(loc.cells)
    n = dome.n_nodes
    smooth = jax.vmap(smooth_sai, (0, None, None))
    a_s = smooth(phi_a, neighbours, coarse_smoothing)[:, samples]
    b_s = smooth(phi_b, neighbours, coarse_smoothing)
    # The coarse stage only ranks candidates (the best top_k are rescored exactly in the
    # SAIs' own precision), so it runs in float32: 2.7x faster than float64 on the CPU.
    coarse = _coarse_scores(a_s.astype(jnp.float32), b_s.astype(jnp.float32), faces, cells,
                            faces_c, lams_c, chunk)
    _, best = jax.lax.top_k(-coarse, top_k)  # (P, k)

    def finish(a, b, best):
        exact = transform_scores(a, b, transforms[best], level, chunk=top_k)
        pick = best[jnp.argmin(exact)]
        cand_dist = jnp.min(exact)
        t0 = transforms[pick]
        t, result = _refine(a, b, t0, level, neighbours, refine_smoothing, refine_steps,
                            refine_nodes)
        dist = transform_scores(a, b, t[None], level, chunk=1)[0]
        better = dist <= cand_dist
        t = jnp.where(better, t, t0)
        dist = jnp.where(better, dist, cand_dist)
        mirrored = pick >= 3 * n
        rotation = jnp.where(mirrored, t @ jnp.asarray(MIRROR), t)
        j = pick % (3 * n)
        a_s = smooth_sai(a, neighbours, distance_smoothing)
        b_s = smooth_sai(b, neighbours, distance_smoothing)
        smoothed = (transform_scores(a_s, b_s, t[None], level, chunk=1)[0]
                    / jnp.maximum(jnp.mean(jnp.abs(a_s)), 1e-300))
        return MatchSolution(node=j // 3, order=j % 3, mirrored=mirrored, candidate=pick,
                             transform=t, rotation=rotation, distance=dist,
                             candidate_distance=cand_dist, smoothed_distance=smoothed,
                             result=result)

    return jax.vmap(finish)(phi_a, phi_b, best)


def resample_sai(phi_b: Float[Array, " n"], transform: Float[Array, "3 3"],
                 level: int) -> Float[Array, " n"]:
    """B's SAI in A's node order: phi_B(T s_m) for A's nodes s_m (T from :func:`match_sais`)."""
    sphere = jnp.asarray(simplex_mesh(level).sphere)
    return sample_sai(phi_b, sphere @ transform.T, level)


class MeanAlignment(NamedTuple):
    """Result of :func:`align_to_mean`: ``transforms`` (n, 3, 3), T_i with the mean
    ~ phi_i(T_i s); ``aligned`` (n, nodes) the smoothed SAIs resampled at them,
    S(phi_i)(T_i s), whose mean over i is the mean SAI; ``deviation`` mean |S(phi_i)(T_i s)
    - mean(s)| over SAIs and nodes (rad); ``steps`` the rounds run; ``result``:
    :class:`RESULTS` ``successful`` when a round improved the deviation by less than the
    relative tolerance, else ``max_steps_reached``."""

    transforms: Float[Array, "n 3 3"]
    aligned: Float[Array, "n nodes"]
    deviation: Float[Array, ""]
    steps: Int[Array, ""]
    result: Int[Array, ""]


@functools.partial(jax.jit, static_argnames=("level", "smoothing", "refine_smoothing",
                                             "refine_steps", "refine_level"))
def align_to_mean(phis: Float[Array, "n nodes"], transforms: Float[Array, "n 3 3"], level: int,
                  *, smoothing: int = 4, max_steps: int = 10, rtol: float = 1e-3,
                  refine_smoothing: tuple = (8, 0), refine_steps: int = 10,
                  refine_level: int = 3) -> MeanAlignment:
    """Beyond the thesis: n SAIs aligned to their own mean, as generalised Procrustes
    analysis aligns shapes. From the rotations T_i (e.g. each SAI's match to the medoid,
    which alone makes every vector depend on one specimen's noise), repeat

        mean(s) = (1/n) sum_i S(phi_i)(T_i s),   T_i <- refine(mean, phi_i, T_i)

    (S: ``smoothing`` rounds of :func:`smooth_sai`; refine: the continuous refinement of
    :func:`match_sais`, from T_i, so no SAI jumps to another candidate) until a round
    lowers the deviation D = mean_i,s |S(phi_i)(T_i s) - mean(s)| by less than ``rtol``
    times D (the better of the last two rounds is kept), at most ``max_steps`` rounds."""
    neighbours = jnp.asarray(simplex_mesh(level).neighbours)
    smoothed = jax.vmap(smooth_sai, (0, None, None))(phis, neighbours, smoothing)
    nodes = jnp.asarray(coarse_samples(level, refine_level))

    def state(t):  # (T, S(phi_i)(T_i s), D)
        read = jax.vmap(resample_sai, (0, 0, None))(smoothed, t, level)
        return t, read, jnp.mean(jnp.abs(read - jnp.mean(read, axis=0)))

    def improving(before, after):
        return before - after > rtol * before

    def step(carry):  # (the state before the last round, after it, rounds run)
        _, current, k = carry
        t, read, _ = current
        mean = jnp.mean(read, axis=0)
        new = jax.vmap(lambda b, t0: _refine(mean, b, t0, level, neighbours,
                                             refine_smoothing, refine_steps, nodes)[0])(phis, t)
        return current, state(new), k + 1

    def more(carry):
        (*_, before), (*_, after), k = carry
        return ((k == 0) | improving(before, after)) & (k < max_steps)

    start = state(jnp.asarray(transforms, phis.dtype))
    prev, last, k = jax.lax.while_loop(more, step, (start, start, jnp.asarray(0)))
    keep_last = last[2] <= prev[2]
    t, aligned, deviation = jax.tree.map(lambda a, b: jnp.where(keep_last, a, b), last, prev)
    return MeanAlignment(t, aligned, deviation, k,
                         jnp.where(improving(prev[2], last[2]), int(RESULTS.max_steps_reached),
                                   int(RESULTS.successful)))
