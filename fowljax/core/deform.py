"""The deformable 2-simplex mesh fitted onto a model (thesis 4.3.3-4.3.4, 4.7; SPEC 3.3-3.4).

Every node moves by the damped Euler scheme of eq. 4.7,

    P(t) = P(t-1) + (1 - k) (P(t-1) - P(t-2)) + alpha F_ext + beta F_int + gamma F_spring,

from a sphere that shares the model's barycentre and encloses it, until the mean distance of
the nodes to their closest model points (eq. 4.8, divided by the node count) falls below
the :class:`Stop` rule's ``error`` or its ``max_steps`` is reached. The weighted forces are
terms that :func:`deform` sums (:class:`External`, :class:`Internal`, :class:`Spring`, and
beyond the thesis :class:`Shape` and :class:`Reverse`). Closest points come from an exact
search or from the thesis's fast neighbourhood search (4.7.2) with an exact search every
``full_search_every`` steps (:class:`Search`); beyond the thesis they can be the closest
points on the model's triangles rather than its vertices.

Beyond the thesis, F_ext can also have a reverse, model -> mesh part (:func:`reverse_force`):
F_ext pulls each node to its closest model point, so a thin protrusion that no node is
closest to (a beak tip) is never reached; with a :class:`Reverse` term's model samples each
pulling its nearest node, it is.

Everything runs in the model's canonical frame (:mod:`fowljax.core.frame`: centred on its
surface's centroid, turned to its principal axes, in units of its bounding-box diagonal in
those axes), so one set of coefficients fits a 20 mm finch skull and a 200 mm bunny, and a
translated, rotated or rescaled copy of a model gets the same fit; positions are returned
in the model's units, errors as fractions of the diagonal. :func:`deform` fits one model and
is ``vmap``-able over a padded batch (:func:`stack_models`).
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from .results import RESULTS
from .closest import (BOUNDED_CHUNK, VertexFaces, _check_triangles, closest_point_on_faces,
                      morton_order, near_sets, nearest_in_near_sets, nearest_vertex,
                      nearest_vertex_bounded, spatial_order, vertex_faces, with_sentinel)
from ._safe import safe_div
from ._vec import Vec3, dot3, norm3
from .frame import Frame, canonical_frame, canonical_order, to_frame
from .forces import (external_magnitude, internal_force, reverse_pull, shape_magnitude,
                     spring_force)
from .simplex import simplex_angle_vec, simplex_node_vec

__all__ = ["Geometry", "External", "Internal", "Spring", "Shape", "Reverse", "Stop", "Search",
           "fit_forces", "regularise_forces", "SurfaceModel", "DeformSolution", "surface_model",
           "stack_models", "deform", "regularise", "reverse_force", "reverse_samples_of",
           "node_near_sets"]


class Geometry(NamedTuple):
    """What a force term reads at a step, every node at once (coordinate rows): ``p`` (3, n)
    positions, ``pos`` the same as :class:`Vec3`, ``neighbours`` the three neighbours'
    positions, ``lengths`` (3, n) the edge lengths to them, ``node`` the
    :class:`~fowljax.core.simplex.SimplexNode` geometry, ``closest`` the closest model
    points, ``phi`` (n,) the simplex angles (filled when a term asks, ``angles``),
    ``neighbour_index`` the three neighbour index arrays, ``owner`` and ``samples`` the
    reverse force's model samples and their nearest nodes."""

    p: Array
    pos: Vec3
    neighbours: list
    lengths: Array
    node: object
    closest: Vec3
    phi: Array
    neighbour_index: list
    owner: Array
    samples: Array | None


class External(NamedTuple):
    """Eq. 4.3-4.4: alpha F_ext along the normal, D = ``threshold`` (diagonal units)."""

    weight: float
    threshold: float

    def __call__(self, g: Geometry):
        return self.weight * external_magnitude(g.pos, g.closest, g.node.normal,
                                                self.threshold), None


class Internal(NamedTuple):
    """Eq. 4.5: beta F_int = beta (G - Q), in the plane of the neighbours."""

    weight: float

    def __call__(self, g: Geometry):
        return None, internal_force(g.node.foot, g.node.barycentre) * self.weight


class Spring(NamedTuple):
    """Eq. 4.13's gamma F_spring (eq. 4.12, k_s = ``stiffness``, L the mesh's mean edge).
    ``normal`` 1 applies it as printed; 0 keeps only its part tangent to the surface
    (beyond the thesis), so it evens the edges out without pulling against F_ext."""

    weight: float
    stiffness: float
    normal: float = 1.0

    def __call__(self, g: Geometry):
        f = spring_force(g.pos, *g.neighbours, jnp.mean(g.lengths), self.stiffness)
        along = None
        if self.normal != 1:
            normal_part = dot3(f, g.node.normal)
            along = self.weight * self.normal * normal_part
            f = f - g.node.normal * normal_part
        return along, f * self.weight


class Shape(NamedTuple):
    """Beyond the thesis: Delingette's shape constraint at ``weight``
    (:func:`~fowljax.core.forces.shape_force` toward the mean of the neighbours' simplex
    angles; the regularisation phase)."""

    weight: float
    angles = True  # reads Geometry.phi

    def __call__(self, g: Geometry):
        mean_phi = sum(jnp.take(g.phi, j, mode="clip") for j in g.neighbour_index) / 3.0
        return self.weight * shape_magnitude(g.node, mean_phi), None


class Reverse(NamedTuple):
    """Beyond the thesis: the reverse external force (:func:`reverse_force`) from
    ``samples`` model vertices (:func:`reverse_samples_of`), at ``weight``; their nearest
    nodes come from an exact search at every full search and, between, from a search of
    each previous nearest node's near set (:func:`node_near_sets`)."""

    weight: float
    samples: int
    threshold: float = 1.0
    outward: float = 1.0

    def __call__(self, g: Geometry):
        return None, Vec3.of(self.weight * reverse_force(
            g.p, g.node.normal.stack(), g.samples, g.owner, self.threshold, self.outward))


class Stop(NamedTuple):
    """When :func:`deform` stops: after ``max_steps``; when the mean node-to-model distance
    (eq. 4.8 over the node count) is below ``error``; beyond the thesis (0 off), when an
    epoch (the ``full_search_every`` steps between two exact searches) lowered that mean by
    less than the fraction ``stall_tolerance``."""

    max_steps: int = 1000
    error: float = 0.0
    stall_tolerance: float = 0.0


class Search(NamedTuple):
    """How closest model points are found: ``search`` ``"exact"`` (every step, the
    thesis's conventional method) or ``"fast"`` (4.7.2, with an exact search every
    ``full_search_every`` steps); ``closest_point`` ``"vertex"`` (the thesis) or
    ``"triangle"``."""

    search: str = "fast"
    full_search_every: int = 100
    closest_point: str = "vertex"


def fit_forces(sai, *, spring: bool = True) -> tuple:
    """The fit's force terms (eq. 4.6 / 4.13) from :class:`fowljax.config.SaiSettings`:
    External, Internal, the Reverse force where ``reverse_samples`` and ``reverse_weight``
    are positive, and Spring unless ``spring`` is False or gamma is 0 (the conventional
    method)."""
    terms = [External(sai.alpha, sai.distance_threshold), Internal(sai.beta)]
    if sai.reverse_samples > 0 and sai.reverse_weight > 0:
        terms.append(Reverse(sai.alpha * sai.reverse_weight, int(sai.reverse_samples)))
    if spring and sai.gamma > 0:
        terms.append(Spring(sai.gamma, sai.spring_constant,
                            0.0 if sai.spring_tangential else 1.0))
    return tuple(terms)


def regularise_forces(sai, *, beta: float | None = None) -> tuple:
    """The regularisation phase's terms (:func:`regularise`): the fit's External (and
    Reverse) force, Internal at ``beta`` (default ``regularise_beta``), no Spring, and the
    Shape constraint at ``regularise_shape`` where positive."""
    beta = sai.regularise_beta if beta is None else beta
    terms = [Internal(beta) if isinstance(t, Internal) else t
             for t in fit_forces(sai, spring=False)]
    if sai.regularise_shape > 0:
        terms.append(Shape(sai.regularise_shape))
    return tuple(terms)


class SurfaceModel(NamedTuple):
    """A model surface prepared for fitting, in normalised units, padded to fixed sizes.

    ``points`` (m, 3) vertices, ``(x - centre) / scale``, in :func:`~fowljax.core.closest.
    spatial_order` (so the exact searches can skip far chunks); ``mask`` (m,) real vertices;
    ``near`` (m, K) each vertex's one- (and two-) ring (the thesis's near set), padded with m;
    ``triangles`` (f, 3), padding rows repeat a real face; ``faces`` (m, Kf) faces incident
    to each vertex, padded with f; ``centre`` (3,), ``scale`` () and ``axes`` (3, 3) are the
    model's canonical :class:`~fowljax.core.frame.Frame`: x = scale axes^T y + centre maps
    back to model units.
    """

    points: Float[Array, "m 3"]
    mask: Bool[Array, " m"]
    near: Int[Array, "m K"]
    triangles: Int[Array, "f 3"]
    faces: Int[Array, "m Kf"]
    centre: Float[Array, "3"]
    scale: Float[Array, ""]
    axes: Float[Array, "3 3"]


class DeformSolution(NamedTuple):
    """Result of :func:`deform`. ``positions`` (n, 3) and ``closest`` (n, 3) in model units,
    ``canonical`` (n, 3) the positions in the model's canonical frame (the fit's own
    coordinates, which :func:`regularise` continues from); ``steps`` taken; ``result`` a
    :class:`RESULTS` code; per step (first ``steps`` entries valid, in diagonal units):
    ``error_mean`` and ``error_sum`` of the node-to-closest-point distances (eq. 4.8),
    ``edge_variance`` and ``edge_cv`` (coefficient of variation) of the
    mesh's edge lengths; ``nearest`` (n,) each node's exact closest model vertex (an index
    into :attr:`SurfaceModel.points`), which :func:`regularise` starts from. A NamedTuple,
    not an ``eqx.Module`` as the other solutions: the SAI fit's executables are stored on
    disk with their output's tree structure pickled (:mod:`fowljax.executables`), which a
    Module's does not survive."""

    positions: Array
    closest: Array
    canonical: Array
    steps: Array
    result: Array
    error_mean: Array
    error_sum: Array
    edge_variance: Array
    edge_cv: Array
    nearest: Array


def surface_model(vertices: np.ndarray, triangles: np.ndarray, *, n_points: int | None = None,
                  n_triangles: int | None = None, near_capacity: int | None = None,
                  face_capacity: int | None = None, rings: int = 2,
                  with_faces: bool = True, frame: Frame | None = None
                  ) -> tuple[SurfaceModel, bool]:
    """Prepare a model on the host: map it to its canonical frame
    (:func:`~fowljax.core.frame.canonical_frame`, quantised, vertices and faces in
    :func:`~fowljax.core.frame.canonical_order`), build the near sets (vertices up to
    ``rings`` edges away) and vertex-face lists, pad to ``n_points`` / ``n_triangles`` / the
    capacities. Returns the model and an overflow flag (True if a given capacity was too
    small; the caller reallocates). ``with_faces=False`` leaves the vertex-face lists empty
    (one padding column): only ``closest_point="triangle"`` reads them. The vertices are
    stored in :func:`~fowljax.core.closest.spatial_order` (the triangles renumbered).
    ``frame``: the model's canonical frame if the caller has it already. Raises
    ``ValueError`` for a surface of zero area."""
    v = np.asarray(vertices, dtype=np.float64)
    if v.ndim != 2 or v.shape[1] != 3:
        raise ValueError(f"vertices must be (m, 3), got {v.shape}")
    f = _check_triangles(triangles, len(v))
    frame = canonical_frame(v, f) if frame is None else frame
    v = to_frame(v, frame)
    order, f = canonical_order(v, f)
    v = v[order]
    order = spatial_order(v, BOUNDED_CHUNK)
    rank = np.empty(len(v), np.int64)
    rank[order] = np.arange(len(v))
    v, f = v[order], rank[f]
    # The sets never change during a fit, so the default capacity is their largest size
    # (no slack for growth, unlike a neighbour list that is rebuilt).
    near = near_sets(f, len(v), rings=rings, capacity=near_capacity)
    if with_faces:
        faces = vertex_faces(f, len(v), capacity=face_capacity)
    else:
        faces = VertexFaces(np.full((len(v), 1), len(f), np.int32), np.zeros(len(v), np.int32),
                            1, False)
    if near_capacity is None:
        near = near._replace(idx=near.idx[:, : near.count.max()])
    if face_capacity is None:
        faces = faces._replace(idx=faces.idx[:, : max(1, faces.count.max())])
    model = SurfaceModel(v, np.ones(len(v), bool), near.idx, f.astype(np.int32), faces.idx,
                         frame.centre, np.float64(frame.scale), frame.axes)
    return _padded(model, n_points, n_triangles), bool(near.overflow or faces.overflow)


def _padded(model: SurfaceModel, n_points: int | None, n_triangles: int | None,
            near_capacity: int | None = None, face_capacity: int | None = None) -> SurfaceModel:
    """Pad an unpadded model (pad values m and f) to the given sizes and capacities."""
    m, nf = len(model.points), len(model.triangles)
    n_points = m if n_points is None else n_points
    n_triangles = nf if n_triangles is None else n_triangles
    if n_points < m or n_triangles < nf:
        raise ValueError(f"padding sizes ({n_points}, {n_triangles}) below the model's "
                         f"({m}, {nf})")
    near_capacity = model.near.shape[1] if near_capacity is None else near_capacity
    face_capacity = model.faces.shape[1] if face_capacity is None else face_capacity

    def table(idx, pad_old, pad_new, width):
        out = np.full((n_points, width), pad_new, dtype=np.int32)
        out[:m, : idx.shape[1]] = np.where(idx >= pad_old, pad_new, idx)
        return out

    points = np.zeros((n_points, 3))
    points[:m] = model.points
    tri = np.repeat(model.triangles[:1], n_triangles, axis=0)
    tri[:nf] = model.triangles
    return SurfaceModel(points, np.arange(n_points) < m,
                        table(model.near, m, n_points, near_capacity), tri,
                        table(model.faces, nf, n_triangles, face_capacity),
                        model.centre, model.scale, model.axes)


def stack_models(meshes: list[tuple[np.ndarray, np.ndarray]], *, rings: int = 2,
                 with_faces: bool = True, frames: list[Frame] | None = None,
                 map=map) -> tuple[SurfaceModel, np.ndarray]:
    """A batch of models (vertices, triangles) padded to common sizes and capacities, stacked
    along a leading axis (``rings``, ``with_faces``, ``frame`` of each: see
    :func:`surface_model`). Returns the batch and the per-model overflow flags. ``map``
    builds the models (a thread pool's ``map`` runs them in parallel: NumPy's sorts and
    array arithmetic release the GIL)."""
    frames = [None] * len(meshes) if frames is None else frames
    build = functools.partial(surface_model, rings=rings, with_faces=with_faces)
    built = list(map(lambda mesh, frame: build(*mesh, frame=frame), meshes, frames))
    n_points = max(len(m.points) for m, _ in built)
    n_triangles = max(len(m.triangles) for m, _ in built)
    near_cap = max(m.near.shape[1] for m, _ in built)
    face_cap = max(m.faces.shape[1] for m, _ in built)
    padded = [_padded(m, n_points, n_triangles, near_cap, face_cap) for m, _ in built]
    batch = SurfaceModel(*(np.stack(x) for x in zip(*padded)))
    return batch, np.array([o for _, o in built])


class _State(NamedTuple):
    p: Array
    p_prev: Array
    nearest: Array
    owner: Array
    step: Array
    done: Array
    result: Array
    epoch_error: Array
    error_mean: Array
    error_sum: Array
    edge_variance: Array
    edge_cv: Array


def _closest_points(model: SurfaceModel, p, nearest, closest_point: str):
    """Closest model points (3, n) of nodes ``p`` (3, n) given their nearest vertices."""
    if closest_point == "triangle":
        return closest_point_on_faces(p.T, model.points, model.triangles,
                                      model.faces[nearest])[0].T
    return jnp.take(model.points.T, nearest, axis=1, mode="clip")


def reverse_samples_of(model: SurfaceModel, n_samples: int) -> Float[Array, "3 s"]:
    """A fixed, evenly strided subset of ``n_samples`` of the model's real vertices, (3, s)
    (vertex floor(i c / s) of the c real ones; repeats where c < s). Static shape under
    ``vmap`` over padded models."""
    count = jnp.sum(model.mask).astype(model.points.dtype)
    idx = jnp.floor(jnp.arange(n_samples, dtype=model.points.dtype) * (count / n_samples))
    return jnp.take(model.points, idx.astype(jnp.int32), axis=0, mode="clip").T


def node_near_sets(neighbours: Int[Array, "n 3"]) -> Int[Array, "n 13"]:
    """Each node, its three neighbours and their neighbours (with repeats): the near sets
    of the reverse search over the simplex mesh."""
    two = jnp.take(neighbours, neighbours, axis=0).reshape(neighbours.shape[0], 9)
    return jnp.concatenate([jnp.arange(neighbours.shape[0], dtype=neighbours.dtype)[:, None],
                            neighbours, two], axis=1)


def reverse_force(p: Float[Array, "3 n"], normal: Float[Array, "3 n"],
                  samples: Float[Array, "3 s"], owner: Int[Array, " s"], threshold,
                  outward) -> Float[Array, "3 n"]:
    """Beyond the thesis: the reverse external force, model -> mesh (two-way closest points,
    as in bidirectional ICP / bidirectional deformable models). Every model sample V_s pulls
    its nearest node P_j (``owner``) by :func:`~fowljax.core.forces.reverse_pull`, and each
    node takes the mean of its samples' pulls:

        F_rev,j = sum_{s: owner(s) = j} w_s G(|V_s - P_j| / D) (V_s - P_j) / n_j,

    n_j the node's sample count (no samples, no force), w_s the outward gate. A protrusion
    that no node is closest to (a beak tip, an ear) still has model points whose nearest
    node it pulls out, where F_ext alone leaves it. (3, n) positions and normals,
    (3, s) samples; scattered with a segment sum (static shapes)."""
    n = p.shape[1]
    at_owner = [Vec3(*(jnp.take(c, owner, mode="clip") for c in x)) for x in (p, normal)]
    pulls = reverse_pull(at_owner[0], Vec3.of(samples), at_owner[1], threshold, outward)
    # One scatter of (pull, 1) rows: the sums and the counts together.
    rows = jnp.stack([*pulls, jnp.ones(owner.shape[0], p.dtype)], axis=1)
    total = jax.ops.segment_sum(rows, owner, num_segments=n).T
    return total[:3] / jnp.maximum(total[3], 1.0)


def _where_active(active, fn, *args):
    """``fn(*args)`` if ``active``, else zeros of its shapes (``lax.cond``): a finished
    specimen's steps cost nothing, and on XLA's CPU backend a cond's result is stored before
    it is read, so what the update reads once per coordinate row, or gathers once per
    neighbour, is computed once per node, not once per reader (docs/BENCHMARKS.md)."""
    def zeros(*_):
        shapes = jax.eval_shape(fn, *args)
        return jax.tree.map(lambda x: jnp.zeros(x.shape, x.dtype), shapes)
    return jax.lax.cond(active, fn, zeros, *args)


def deform(model: SurfaceModel, sphere: Float[Array, "n 3"] | None,
           neighbours: Int[Array, "n 3"],
           forces: tuple, *, damping: float, stop: Stop = Stop(), search: Search = Search(),
           initial: Float[Array, "n 3"] | None = None, histories: bool = True,
           nearest: Int[Array, " n"] | None = None) -> DeformSolution:
    """Fit the 2-simplex mesh (unit ``sphere`` positions, ``neighbours``) onto one ``model``
    by eq. 4.7 (see the module docstring), k = ``damping``, the force the sum of the terms
    ``forces`` (:class:`External`, :class:`Internal`, :class:`Spring`, :class:`Shape`,
    :class:`Reverse`, or any callable of a :class:`Geometry` returning its parts along the
    normal and across; :func:`fit_forces` gives the fit's), until ``stop`` (:class:`Stop`),
    closest points as ``search`` says (:class:`Search`; ``"exact"`` also searches the
    Reverse force's nodes exactly every step). ``initial`` (n, 3, the model's canonical
    frame, as :attr:`DeformSolution.canonical`): start from these positions (at rest)
    instead of the enclosing sphere (``sphere`` then None), and ``nearest``
    (:attr:`DeformSolution.nearest`) their exact closest model vertices, so the first exact
    search is skipped. The terms are compile-time constants (hashable).
    ``histories=False`` (a run with no stop rule but ``max_steps``) leaves the per-step
    histories zero and skips their reductions (about a sixth of a step's time on a CPU).

    Inside the loop positions are (3, n), coordinates first, and the per-node kernels run on
    their coordinate rows (:class:`~fowljax.core._vec.Vec3`), so every update is one
    elementwise pass over the nodes. The edge statistics come from the node-to-neighbour
    distances: each edge appears twice among them, so their mean and variance are the
    edges'."""
    max_steps = int(stop.max_steps)
    search, full_search_every, closest_point = search
    if search not in ("exact", "fast") or closest_point not in ("vertex", "triangle"):
        raise ValueError(f"unknown search {search!r} or closest_point {closest_point!r}")
    if not histories and (stop.error > 0 or stop.stall_tolerance > 0):
        raise ValueError("a stop rule reads the error history: histories=False needs "
                         "Stop(error=0, stall_tolerance=0)")
    points, mask = model.points, model.mask
    m_pad = points.shape[0]
    points_t = with_sentinel(points)
    near = jnp.minimum(model.near, m_pad)
    radius = 1.02 * jnp.sqrt(jnp.max(jnp.where(mask, jnp.sum(points**2, axis=1), 0.0)))
    if (sphere is None) == (initial is None):
        raise ValueError("deform starts from the enclosing sphere or from initial positions: "
                         "give exactly one")
    p0 = (sphere * radius).T if initial is None else initial.T
    p0 = p0.astype(points.dtype)
    n_nodes = neighbours.shape[0]
    nb = [neighbours[:, j] for j in range(3)]
    zeros = jnp.zeros(max_steps, points.dtype)
    reverse = [t for t in forces if isinstance(t, Reverse)]
    reverse_samples = reverse[0].samples if reverse else 0
    angles = any(getattr(t, "angles", False) for t in forces)
    n_rev = max(int(reverse_samples), 1)
    samples = reverse_samples_of(model, n_rev) if reverse_samples else None
    node_near = node_near_sets(neighbours) if reverse_samples else None
    # Full searches after the first are bounded by the previous closest vertices, the nodes
    # taken in Morton order of their starting positions (compact blocks on the surface too).
    node_order = morton_order(p0.T)

    def full_search(p, hint=None):
        if hint is None:
            return nearest_vertex(p.T, points, mask)[0]
        return nearest_vertex_bounded(p.T, points, mask, hint, query_order=node_order)[0]

    first = full_search(p0) if nearest is None else nearest.astype(jnp.int32)
    init = _State(p0, p0, first, jnp.zeros(n_rev, jnp.int32),
                  jnp.asarray(0), jnp.asarray(False),
                  jnp.asarray(int(RESULTS.max_steps_reached)), jnp.asarray(jnp.inf, points.dtype),
                  zeros, zeros, zeros, zeros)
    k = damping

    def neighbours_of(pos: Vec3) -> list[Vec3]:
        return [Vec3(*(jnp.take(x, j, mode="clip") for x in pos)) for j in nb]

    def node_angles(p, q):
        return simplex_angle_vec(Vec3.of(p), *q)

    def node_terms(p, q, m, owner, phi):
        """Each node's force as seven rows (its part along the normal N, N, and the rest of
        it) and its three edge lengths: (7, n), (3, n). The terms' parts are summed in
        their order. ``q``: the neighbours' positions, or None to gather them here."""
        pos = Vec3.of(p)
        q = neighbours_of(pos) if q is None else q
        lengths = jnp.stack([norm3(x - pos) for x in q])
        node = simplex_node_vec(pos, *q)
        g = Geometry(p, pos, q, lengths, node, Vec3.of(m), phi, nb, owner, samples)
        along, across = None, None
        for term in forces:
            a, c = term(g)
            if a is not None:
                along = a if along is None else along + a
            if c is not None:
                across = c if across is None else across + c
        along = jnp.zeros_like(node.t) if along is None else along
        across = Vec3(*(jnp.zeros_like(node.t),) * 3) if across is None else across
        return jnp.stack([along, *node.normal, *across]), lengths

    def step(s: _State, nearest, owner) -> _State:
        active = ~s.done & (s.step < max_steps)
        m = _closest_points(model, s.p, nearest, closest_point)
        # With angles, the neighbours' positions are gathered once for both passes.
        q = neighbours_of(Vec3.of(s.p)) if angles else None
        phi = (_where_active(active, node_angles, s.p, q) if angles
               else jnp.zeros(n_nodes, s.p.dtype))
        rows, lengths = _where_active(active, node_terms, s.p, q, m, owner, phi)
        force = rows[1:4] * rows[0] + rows[4:]
        p_new = s.p + (1.0 - k) * (s.p - s.p_prev) + force
        finite = jnp.all(jnp.isfinite(p_new))
        record = {}
        converged = jnp.asarray(False)
        if histories:
            d = s.p - m
            dist = jnp.sqrt(jnp.sum(d * d, axis=0))  # NaN stays NaN (norm3 would hide it)
            err_sum, err_mean = jnp.sum(dist), jnp.mean(dist)
            finite = finite & jnp.isfinite(err_mean)
            converged = finite & (err_mean < stop.error)
            i = jnp.minimum(s.step, max_steps - 1)
            record = dict(
                error_mean=s.error_mean.at[i].set(err_mean),
                error_sum=s.error_sum.at[i].set(err_sum),
                edge_variance=s.edge_variance.at[i].set(jnp.var(lengths)),
                edge_cv=s.edge_cv.at[i].set(safe_div(jnp.std(lengths), jnp.mean(lengths))))
        moved = ~converged & finite
        new = s._replace(
            p=jnp.where(moved, p_new, s.p), p_prev=jnp.where(moved, s.p, s.p_prev),
            nearest=nearest, owner=owner, step=s.step + moved.astype(s.step.dtype),
            done=converged | ~finite,
            result=jnp.where(converged, int(RESULTS.successful),
                             jnp.where(finite, s.result, int(RESULTS.nonfinite))),
            **record)
        return jax.tree.map(lambda x, y: jnp.where(active, x, y), new, s)

    def full_reverse_search(p):
        if not reverse_samples:
            return jnp.zeros(n_rev, jnp.int32)
        return jnp.minimum(nearest_vertex(samples.T, p.T)[0], n_nodes - 1)

    def epoch(s: _State) -> _State:
        # s.nearest: the exact closest vertices of s.p (a full search, see below).
        nearest, owner = s.nearest, full_reverse_search(s.p)

        def inner(_, carry):
            s, nearest, owner = carry
            if search == "exact":
                nearest, owner = full_search(s.p, s.nearest), full_reverse_search(s.p)
            s = step(s, nearest, owner)
            if search == "fast":
                nearest = nearest_in_near_sets(points_t, near, s.p, s.nearest)
                if reverse_samples:
                    owner = nearest_in_near_sets(with_sentinel(s.p.T), node_near, samples,
                                                 s.owner)
            return s, nearest, owner

        s, nearest, _ = jax.lax.fori_loop(0, full_search_every, inner, (s, nearest, owner))
        # The stall rule: converged when the epoch lowered the error by less than the
        # tolerance (relative); no test in the first epoch (its start error is inf).
        last = s.error_mean[jnp.maximum(s.step - 1, 0)]
        stalled = (~s.done & (stop.stall_tolerance > 0) & jnp.isfinite(s.epoch_error)
                   & (s.epoch_error - last <= stop.stall_tolerance * s.epoch_error))
        s = s._replace(done=s.done | stalled, epoch_error=last,
                       result=jnp.where(stalled, int(RESULTS.successful), s.result))
        # The full search that opens the next epoch (and gives the final closest points):
        # exact, bounded by the fast search's answers.
        return s._replace(nearest=full_search(s.p, nearest))

    final = jax.lax.while_loop(lambda s: ~s.done & (s.step < max_steps), epoch, init)
    m = _closest_points(model, final.p, final.nearest, closest_point)

    def to_model(y):  # x = scale axes^T y + centre
        return (y.T * model.scale) @ model.axes + model.centre

    return DeformSolution(
        positions=to_model(final.p), closest=to_model(m), canonical=final.p.T, steps=final.step,
        result=final.result, error_mean=final.error_mean, error_sum=final.error_sum,
        edge_variance=final.edge_variance, edge_cv=final.edge_cv, nearest=final.nearest)


def regularise(model: SurfaceModel, positions: Float[Array, "n 3"],
               neighbours: Int[Array, "n 3"], forces: tuple, *, damping: float, steps: int,
               search: Search = Search(), nearest: Int[Array, " n"] | None = None
               ) -> DeformSolution:
    """A final regularisation phase after a fit (beyond the thesis): ``steps`` steps of eq.
    4.7 from the fitted ``positions`` (the canonical frame, :attr:`DeformSolution.canonical`;
    ``nearest``: the fit's :attr:`DeformSolution.nearest`, or None to search) with the terms
    ``forces`` (:func:`regularise_forces`: the spring force off, the internal force at
    ``regularise_beta``, the shape constraint) and no stop rule.

    F_int = G - Q (eq. 4.5) lies in the plane of a node's neighbours and F_ext (eq. 4.3) along
    its normal, so the nodes slide along the surface toward local regularity (metric
    parameters 1/3) while F_ext keeps them on it. The SAI presumes a locally regular mesh
    (SPEC 3.5): only then do the simplex angles alone determine the shape. The spring force
    evens the edge lengths instead, a different regularity that the angles do not encode.
    The result is ``max_steps_reached`` (or ``nonfinite``) by construction; the phase keeps
    no per-step histories (``histories=False`` of :func:`deform`: zeros). A Reverse term
    keeps the nodes on protrusions while the internal force evens them out. Without the
    Shape constraint a few nodes stay as needles far off their neighbours' plane (|t| / r up
    to 2.8 on the cohort skulls), which no inverse mapping rebuilds; with 0.3 over 1000
    steps at beta 1.0 (or 2000 at 0.5), level-4 reconstructions within 0.5 % of the diagonal
    (experiments/README.md)."""
    return deform(model, None, neighbours, forces, damping=damping,
                  stop=Stop(max_steps=steps), search=search, initial=positions,
                  histories=False, nearest=nearest)
