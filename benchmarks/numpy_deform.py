"""A plain NumPy + scipy cKDTree implementation of the thesis's deformable surface update
(eq. 4.3-4.7, 4.12), one specimen at a time, as a user would write it: the benchmark peer of
``fowljax.core.deform`` and an independent reference for its tests.

The model is centred on its vertex mean and scaled by its bounding-box diagonal (or taken as
given, e.g. already in fowljax's canonical frame); the sphere starts at 1.02 x the largest
centre-to-vertex distance; the closest model vertex comes from a full k-d tree query every
step (the "conventional" search).
"""

import time

import numpy as np
from scipy.spatial import cKDTree


def _unit_normal(p1, p2, p3):
    w = np.cross(p2 - p1, p3 - p1)
    return w / np.linalg.norm(w, axis=1, keepdims=True)


def numpy_deform(vertices, neighbours, sphere, *, alpha, beta, gamma, damping,
                 spring_constant, distance_threshold, steps, spring_tangential=False,
                 normalise=True):
    """Run ``steps`` updates (``spring_tangential``: keep only the spring force's tangential
    part, as fowljax's setting of that name). Returns (positions in model units, mean error
    per step, seconds per step); errors are node-to-closest-vertex distances / diagonal.
    ``normalise=False`` takes the vertices as already normalised (e.g. in fowljax's
    canonical frame) and leaves them as they are."""
    v = np.asarray(vertices, dtype=np.float64)
    centre = v.mean(axis=0) if normalise else np.zeros(3)
    scale = np.linalg.norm(np.ptp(v, axis=0)) if normalise else 1.0
    pts = (v - centre) / scale
    tree = cKDTree(pts)
    p = sphere * 1.02 * np.sqrt((pts**2).sum(axis=1).max())
    p_prev = p.copy()
    i = np.repeat(np.arange(len(neighbours)), 3)
    j = neighbours.reshape(-1)
    edges = np.stack([i[i < j], j[i < j]], axis=1)
    errors = []
    t0 = time.perf_counter()
    for _ in range(steps):
        dist, idx = tree.query(p)
        errors.append(dist.mean())
        m = pts[idx]
        nb = p[neighbours]
        n = _unit_normal(nb[:, 0], nb[:, 1], nb[:, 2])
        t = np.einsum("ij,ij->i", p - nb[:, 0], n)
        foot = p - t[:, None] * n
        d = m - p
        x = np.linalg.norm(d, axis=1) / distance_threshold
        g = np.where(x <= 1.0, 1.0, 1.0 / np.maximum(x, 1.0) ** 2)
        f_ext = (g * np.einsum("ij,ij->i", d, n))[:, None] * n
        f_int = nb.mean(axis=1) - foot
        rest = np.linalg.norm(p[edges[:, 0]] - p[edges[:, 1]], axis=1).mean()
        e = nb - p[:, None, :]
        length = np.linalg.norm(e, axis=2, keepdims=True)
        f_spring = spring_constant * ((length - rest) * e / length).sum(axis=1)
        if spring_tangential:
            f_spring -= np.einsum("ij,ij->i", f_spring, n)[:, None] * n
        p, p_prev = (p + (1.0 - damping) * (p - p_prev) + alpha * f_ext + beta * f_int
                     + gamma * f_spring), p
    seconds = (time.perf_counter() - t0) / steps
    return p * scale + centre, np.array(errors), seconds
