"""ICP (thesis 2.2; SPEC 1): closed-form steps against numpy/scipy references, the block
closest-point search against scipy's k-d tree, and recovery of known motions of a real scan."""

import jax
import jax.numpy as jnp
import numpy as np
import scipy.spatial
import pytest
from helpers import random_rotation
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from fowljax.core.results import RESULTS
from fowljax.core.icp import (ICPOptions, ICPSearch, PointBlocks, block_nearest, icp,
                              point_blocks, robust_weights, rotation_from_vector)
from fowljax.core.icp import kabsch as _kabsch
from fowljax.core.icp import point_to_plane_step as _p2plane
from fowljax.io.rangefile import read_range_ply
from fowljax.data.rangeimage import grid_normals

kabsch = jax.jit(_kabsch)
point_to_plane_step = jax.jit(_p2plane)


@pytest.fixture(scope="module")
def scan(data_dir):
    """bun000 on every second row and column (~10k points), normals from the full grid."""
    image = read_range_ply(data_dir / "stanford-bunny" / "bun000.ply")
    normals, ok = grid_normals(image)
    s = np.s_[::2, ::2]
    m = image.mask[s]
    return image.points[s][m], normals[s][m], ok[s][m]


def _numpy_kabsch(p, q, w):
    """Reference: weighted Kabsch with numpy's SVD (Umeyama 1991 without scale)."""
    w = w / w.sum()
    pm, qm = w @ p, w @ q
    h = ((p - pm) * w[:, None]).T @ (q - qm)
    u, _, vt = np.linalg.svd(h)
    d = np.sign(np.linalg.det(vt.T @ u.T))
    r = vt.T @ np.diag([1, 1, d]) @ u.T
    return r, qm - r @ pm


def _motion(deg, mm, centre, seed=0):
    """A rotation of ``deg`` about a random axis through ``centre``, then ``mm`` along a
    random direction (metres)."""
    rng = np.random.default_rng(seed)
    axis = rng.normal(size=3)
    t = np.eye(4)
    t[:3, :3] = Rotation.from_rotvec(np.deg2rad(deg) * axis / np.linalg.norm(axis)).as_matrix()
    d = rng.normal(size=3)
    t[:3, 3] = centre - t[:3, :3] @ centre + 1e-3 * mm * d / np.linalg.norm(d)
    return t


def _angle_deg(r):
    return np.rad2deg(np.arccos(np.clip((np.trace(r) - 1) / 2, -1, 1)))


def test_kabsch_matches_numpy_svd_and_is_proper():
    rng = np.random.default_rng(0)
    for trial in range(5):
        p = rng.normal(size=(50, 3))
        r_true = random_rotation(rng)
        q = p @ r_true.T + rng.normal(size=3) + 0.05 * rng.normal(size=(50, 3))
        w = rng.random(50)
        r, t, ok = kabsch(jnp.asarray(p), jnp.asarray(q), jnp.asarray(w))
        r_ref, t_ref = _numpy_kabsch(p, q, w)
        assert bool(ok)
        np.testing.assert_allclose(r, r_ref, atol=1e-10)
        np.testing.assert_allclose(t, t_ref, atol=1e-10)
    # a mirror image: the unconstrained optimum is a reflection; the step stays proper
    p = rng.normal(size=(30, 3))
    q = p * np.array([1.0, 1.0, -1.0])
    r, _, ok = kabsch(jnp.asarray(p), jnp.asarray(q), jnp.ones(30))
    assert bool(ok) and np.linalg.det(np.asarray(r)) == pytest.approx(1.0)
    np.testing.assert_allclose(r, _numpy_kabsch(p, q, np.ones(30))[0], atol=1e-10)
    # batched under vmap
    ps = jnp.asarray(rng.normal(size=(4, 20, 3)))
    rs = jnp.asarray(np.stack([random_rotation(rng) for _ in range(4)]))
    qs = jnp.einsum("bij,bnj->bni", rs, ps)
    r, _, _ = jax.vmap(kabsch)(ps, qs, jnp.ones((4, 20)))
    np.testing.assert_allclose(r, rs, atol=1e-10)


def test_point_to_plane_step_matches_linear_least_squares():
    rng = np.random.default_rng(1)
    p = rng.normal(size=(200, 3))
    n = rng.normal(size=(200, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    q = p + 0.01 * rng.normal(size=(200, 3))
    w = rng.random(200)
    rot, t, ok = point_to_plane_step(*(jnp.asarray(x) for x in (p, q, n, w)))
    # reference: numpy lstsq of the linearised residual about the weighted centroid
    c = w @ p / w.sum()
    a = np.concatenate([np.cross(p - c, n), n], axis=1) * np.sqrt(w)[:, None]
    b = -np.sum((p - q) * n, axis=1) * np.sqrt(w)
    x = np.linalg.lstsq(a, b, rcond=None)[0]
    r_ref = Rotation.from_rotvec(x[:3]).as_matrix()
    assert bool(ok)
    np.testing.assert_allclose(rot, r_ref, atol=1e-10)
    np.testing.assert_allclose(t, c + x[3:] - r_ref @ c, atol=1e-10)
    # a plane leaves three motions free: singular, reported, identity step
    n_flat = np.tile([0.0, 0.0, 1.0], (200, 1))
    p_flat = p * [1, 1, 0]
    rot, t, ok = point_to_plane_step(*(jnp.asarray(x) for x in (p_flat, p_flat, n_flat, w)))
    assert not bool(ok) and np.allclose(rot, np.eye(3)) and np.allclose(t, 0)


def test_rotation_from_vector_and_robust_weights():
    rng = np.random.default_rng(2)
    for v in [rng.normal(size=3), 1e-9 * rng.normal(size=3), np.zeros(3)]:
        np.testing.assert_allclose(rotation_from_vector(jnp.asarray(v)),
                                   Rotation.from_rotvec(v).as_matrix(), atol=1e-14)
    g = jax.grad(lambda v: jnp.sum(rotation_from_vector(v)))(jnp.zeros(3))
    assert np.isfinite(g).all()
    r = jnp.array([0.0, 0.5, 1.0, 2.0, -3.0])
    np.testing.assert_allclose(robust_weights(r, "lorentzian", 1.0), 1 / (1 + r**2 / 2))
    np.testing.assert_allclose(robust_weights(r, "huber", 1.0), [1, 1, 1, 0.5, 1 / 3])
    np.testing.assert_allclose(robust_weights(r, "tukey", 1.0), [1, 0.5625, 0, 0, 0])
    np.testing.assert_allclose(robust_weights(r, "none", 1.0), 1.0)


def _by_query(source, values, n, fill):
    """Per-query values (caller's order) from a block-shaped result on ``source``'s layout."""
    order = np.asarray(source.order).ravel()
    real = order < n
    out = np.full(n, fill, dtype=np.asarray(values).dtype)
    out[order[real]] = np.asarray(values).ravel()[real]
    return out


def test_block_nearest_is_exact_within_the_distance(scan):
    pts, _, _ = scan
    rng = np.random.default_rng(3)
    queries = pts[::3] + 4e-4 * rng.normal(size=(len(pts[::3]), 3))
    target = point_blocks(pts, block=64)
    source = point_blocks(queries, block=32)
    ref_d, ref_i = cKDTree(pts).query(queries)
    for dist in (5e-4, 2e-3):
        idx, d2 = block_nearest(source.points, source.mask, target, dist)
        got_i = _by_query(source, idx, len(queries), -1)
        got_d = _by_query(source, d2, len(queries), np.nan)
        within = ref_d <= dist
        assert within.mean() > 0.3 and (dist > 1e-3 or not within.all())
        np.testing.assert_allclose(np.sqrt(got_d[within]), ref_d[within], rtol=0, atol=1e-12)
        assert (got_i[within] == ref_i[within]).mean() > 0.999  # exact ties aside
        # none beyond the distance: index = the target's size, distance inf
        assert (got_i[~within] == len(pts)).all() and np.isinf(got_d[~within]).all()
        # padding queries (masked) get none
        pad = ~np.asarray(source.mask)
        assert pad.any() and (np.asarray(idx)[pad] == len(pts)).all()


def test_block_nearest_wide_reach_in_any_block_order_is_exact(scan):
    """Queries on the surface reach few target blocks; a patch lifted to nearly the distance
    above it reaches many. With the target blocks in a random order (the pairs are listed
    in block order), every answer is still the k-d tree's, in float64 and in float32."""
    from fowljax.core.icp import _near_blocks

    pts, normals, ok = scan
    rng = np.random.default_rng(4)
    on = pts[::3] + 1e-4 * rng.normal(size=(len(pts[::3]), 3))
    good = np.flatnonzero(ok)
    centre = pts[good[len(good) // 2]]
    patch = good[np.argsort(np.linalg.norm(pts[good] - centre, axis=1))[:96]]
    dist = 1e-2
    off = pts[patch] + 0.9 * dist * normals[patch]  # near the reach: blocks searching wide
    queries = np.concatenate([on, off])
    target = point_blocks(pts, block=32)
    perm = np.random.default_rng(3).permutation(target.n_blocks)
    target = PointBlocks(target.points[perm], target.mask[perm], target.order[perm],
                         target.size)
    source = point_blocks(queries, block=32)
    count = np.asarray(_near_blocks(source.points, source.mask, target, dist)[1])
    assert count.max() > 2.5 * np.median(count)  # the lifted blocks reach wider
    ref_d, ref_i = cKDTree(pts).query(queries)
    assert (ref_d <= dist).all()
    for dtype, tol in ((jnp.float64, 1e-12), (jnp.float32, 1e-6)):
        src = PointBlocks(source.points.astype(dtype), source.mask, source.order, source.size)
        tgt = PointBlocks(target.points.astype(dtype), target.mask, target.order, target.size)
        idx, d2 = block_nearest(src.points, src.mask, tgt, dist)
        assert np.asarray(d2).dtype == dtype
        got_d = _by_query(source, d2, len(queries), np.nan)
        np.testing.assert_allclose(np.sqrt(got_d), ref_d, rtol=0, atol=tol)
        assert (_by_query(source, idx, len(queries), -1) == ref_i).mean() > 0.999


def test_block_nearest_bounded_by_partners_is_exact_and_smaller(scan):
    """With each query's distance to a known partner as a bound (ICP's previous partner,
    here a k-d tree's second nearest), fewer target blocks are near, and the answers
    are the k-d tree's, as without the bound."""
    from fowljax.core.icp import _near_blocks

    pts, _, _ = scan
    rng = np.random.default_rng(5)
    queries = pts[::3] + 2e-4 * rng.normal(size=(len(pts[::3]), 3))
    target = point_blocks(pts, block=32)
    source = point_blocks(queries, block=32)
    dist = 1e-2
    tree_d, tree_i = cKDTree(pts).query(queries, k=2)
    order = np.asarray(source.order)
    real = order < len(queries)
    bound = np.full(order.shape, np.inf)
    bound[real] = tree_d[order[real], 1] ** 2  # a partner, not the nearest point
    bound = jnp.asarray(bound, source.points.dtype)
    _, loose = _near_blocks(source.points, source.mask, target, dist)
    _, tight = _near_blocks(source.points, source.mask, target, dist, bound)
    assert np.asarray(tight).sum() < 0.7 * np.asarray(loose).sum()
    for b in (bound, None):
        idx, d2 = block_nearest(source.points, source.mask, target, dist, bound=b)
        got_d = _by_query(source, d2, len(queries), np.nan)
        np.testing.assert_allclose(np.sqrt(got_d), tree_d[:, 0], rtol=0, atol=1e-12)
        assert (_by_query(source, idx, len(queries), -1) == tree_i[:, 0]).mean() > 0.999


@pytest.mark.parametrize("method", ["point_to_point", "point_to_plane"])
def test_icp_recovers_a_known_motion_of_a_real_scan(scan, method):
    pts, normals, ok = scan
    motion = _motion(3.0, 2.0, pts.mean(axis=0))  # moves points by up to ~5 mm
    source = pts[::2] @ motion[:3, :3].T + motion[:3, 3]  # half the points, moved
    sol = icp(source, pts, ICPOptions(0.01, method, max_steps=200, tolerance=1e-10),
              target_normals=normals, target_usable=ok)
    err = np.asarray(sol.transform) @ motion  # identity if recovered
    assert _angle_deg(err[:3, :3]) < 1e-5
    assert np.linalg.norm(err[:3, 3]) < 1e-8  # metres: 1e-5 mm
    assert int(sol.result) == RESULTS.successful and float(sol.rmse) < 1e-8
    assert float(sol.fitness) > 0.97
    assert 1 < int(sol.steps) < 200


def test_fast_search_icp_recovers_the_motion_as_the_exact_search_does(scan):
    # The thesis's fast search (4.7.2) in ICP: near sets = each target point's 16 nearest
    # (scipy's k-d tree), exact search every 5 iterations; the same known motion comes back
    # to the same precision as with an exact search every iteration.
    pts, normals, ok = scan
    motion = _motion(3.0, 2.0, pts.mean(axis=0), seed=3)
    source = pts[::2] @ motion[:3, :3].T + motion[:3, 3]
    near = scipy.spatial.cKDTree(pts).query(pts, k=16)[1]
    near[:5, -1] = len(pts)  # padding entries are allowed
    options = ICPOptions(0.01, "point_to_plane", max_steps=200, tolerance=1e-10)
    kw = dict(target_normals=normals, target_usable=ok)
    fast = icp(source, pts, options, search=ICPSearch(target_near=near, full_search_every=5),
               **kw)
    err = np.asarray(fast.transform) @ motion
    assert _angle_deg(err[:3, :3]) < 1e-5 and np.linalg.norm(err[:3, 3]) < 1e-8
    assert int(fast.result) == RESULTS.successful and float(fast.fitness) > 0.97
    with pytest.raises(ValueError, match="target_near"):
        icp(source, pts, options, search=ICPSearch(target_near=near[:10]), **kw)
    with pytest.raises(ValueError, match="full_search_every"):
        icp(source, pts, options, search=ICPSearch(target_near=near, full_search_every=0),
            **kw)


def test_icp_degenerate_input_gives_result_codes_not_nan(scan):
    pts, normals, ok = scan
    same = np.tile(pts[0], (100, 1))
    sol = icp(same, pts, ICPOptions(0.01, "point_to_point"))
    assert int(sol.result) == RESULTS.degenerate_input
    assert np.isfinite(np.asarray(sol.transform)).all()
    far = pts[:500] + [1.0, 0.0, 0.0]  # nothing within the distance
    for method in ("point_to_point", "point_to_plane"):
        sol = icp(far, pts, ICPOptions(0.01, method), target_normals=normals)
        assert int(sol.result) == RESULTS.degenerate_input
        np.testing.assert_array_equal(sol.transform, np.eye(4))
        assert float(sol.fitness) == 0.0 and float(sol.rmse) == 0.0
    bad = pts[:500].copy()
    bad[3] = np.nan
    sol = icp(bad, pts, ICPOptions(0.01, "point_to_point"))
    assert int(sol.result) == RESULTS.degenerate_input
    assert np.isfinite(np.asarray(sol.transform)).all()
    with pytest.raises(RuntimeError, match="not run"):
        icp(same, pts, ICPOptions(0.01, "point_to_point"), throw=True)
    with pytest.raises(ValueError, match="normals"):
        icp(pts, pts, ICPOptions(0.01, "point_to_plane"))
    with pytest.raises(ValueError, match="method"):
        icp(pts, pts, ICPOptions(0.01, "plane"))
