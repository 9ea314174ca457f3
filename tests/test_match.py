"""Matching of SAIs (thesis 4.4; SPEC 3.6), sampling on the sphere, interpolation (4.5,
eq. 4.11), all-pairs matching and the host stages on SAI files."""

import dataclasses
import json

import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from fowljax.config import load_settings
from fowljax.core import match as M
from fowljax.core.dome import geodesic_dome, simplex_mesh
from fowljax.core.interpolate import interpolate_sais, mean_sai
from fowljax.io.saifile import SaiFileError
from fowljax.data.mesh import Mesh
from helpers import random_rotation

LEVEL = 3


def angle_deg(a, b):
    return np.degrees(np.arccos(np.clip((np.trace(np.asarray(a).T @ b) - 1) / 2, -1, 1)))


def test_candidates_are_the_kabsch_rotations_of_the_anchor_neighbourhood():
    d = simplex_mesh(2)
    s, nb = d.sphere, d.neighbours
    for mirror in (False, True):
        t = M.candidate_transforms(2, mirror)
        assert t.shape == (3 * d.n_nodes, 3, 3)
        np.testing.assert_allclose(np.linalg.det(t), -1.0 if mirror else 1.0, atol=1e-12)
        m = M.MIRROR if mirror else np.eye(3)
        src = np.concatenate([s[:1], s[nb[0]]]) @ m.T
        for c in (0, 5, 400, 3 * d.n_nodes - 1):
            j, k = divmod(c, 3)
            order = (np.arange(3) + k) % 3 if not mirror else (k - np.arange(3)) % 3
            dst = np.concatenate([s[j][None], s[nb[j, order]]])
            ref, _ = Rotation.align_vectors(dst, src)  # scipy's Kabsch
            np.testing.assert_allclose(t[c] @ m.T, ref.as_matrix(), atol=1e-9)


def test_location_matches_a_brute_force_search_and_sampling_is_exact_at_nodes():
    v, f = geodesic_dome(LEVEL)
    rng = np.random.default_rng(0)
    q = rng.normal(size=(2000, 3))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    inside = np.minimum(np.minimum(q @ np.cross(a, b).T, q @ np.cross(b, c).T),
                        q @ np.cross(c, a).T)
    face, lam = M._locate_many(jnp.asarray(q), LEVEL)
    np.testing.assert_array_equal(np.asarray(face), inside.argmax(axis=1))
    np.testing.assert_allclose(np.asarray(lam).sum(1), 1.0)
    d = simplex_mesh(LEVEL)
    phi = rng.normal(size=d.n_nodes)
    got = M.sample_sai(jnp.asarray(phi), jnp.asarray(d.sphere), LEVEL)
    np.testing.assert_allclose(np.asarray(got), phi, atol=1e-12)
    # continuity: two sides of a face edge agree
    e = (v[f[0, 0]] + v[f[0, 1]]) / 2
    e /= np.linalg.norm(e)
    side = np.cross(v[f[0, 0]], v[f[0, 1]])
    pair = np.stack([e + 1e-9 * side, e - 1e-9 * side])
    vals = np.asarray(M.sample_sai(jnp.asarray(phi), jnp.asarray(pair), LEVEL))
    assert abs(vals[0] - vals[1]) < 1e-6


@pytest.fixture(scope="module")
def synthetic(data_dir):
    """Level-3 fits of the bunny, of a rotated and scaled copy, of a mirrored copy, and of
    the Max Planck head; and the rotation."""
    from fowljax.io import load_mesh
    from fowljax.sai import fit_sais

    path = data_dir / "meshes"
    fast = dataclasses.replace(load_settings().sai, dome_level=LEVEL)
    bunny = load_mesh(path / "libigl_bunny.off")
    v = bunny.vertices
    r = random_rotation(np.random.default_rng(3))
    rotated = Mesh(2.5 * (v - v.mean(0)) @ r.T + 1.0, bunny.triangles)
    mirrored = Mesh(v * [-1, 1, 1], bunny.triangles[:, ::-1])
    head = load_mesh(path / "libigl_decimated-max.obj")
    fits = fit_sais([("bunny", bunny), ("rotated", rotated), ("mirrored", mirrored),
                     ("max", head)], fast)
    return {f.name: f for f in fits}, r


@pytest.fixture(scope="module")
def plain_bunny_phi(data_dir):
    """The bunny's SAI from the thesis's plain fit (no regularisation phase), level 3. The
    regularised fit's SAI is smoother: at 1280 nodes its best proper and improper
    candidates against a resampled mirror copy are 0.7 % apart (0.2037 / 0.2022), so the
    resampling noise decides between them; the plain fit's are 2 % apart."""
    from fowljax.io import load_mesh
    from fowljax.sai import fit_sais

    s = dataclasses.replace(load_settings().sai, dome_level=LEVEL, regularise_steps=0)
    return fit_sais([("bunny", load_mesh(data_dir / "meshes" / "libigl_bunny.off"))], s)[0].phi


def test_resampled_copy_is_matched_with_its_rotation_and_the_exhaustive_best(plain_bunny_phi):
    phi = plain_bunny_phi
    d = simplex_mesh(LEVEL)
    r = Rotation.random(random_state=1).as_matrix()
    for t_true, mirror in ((r, False), (r @ M.MIRROR, True)):
        copy = np.asarray(M.sample_sai(jnp.asarray(phi), jnp.asarray(d.sphere @ t_true), LEVEL))
        sol = M.match_sais(phi, copy, LEVEL, mirror=True)
        assert bool(sol.mirrored) == mirror
        assert angle_deg(sol.transform, t_true) < 1.5
        exhaustive = np.asarray(M.exhaustive_scores(phi, copy, LEVEL, mirror=True))
        assert int(sol.candidate) == exhaustive.argmin()
        assert float(sol.candidate_distance) == pytest.approx(exhaustive.min(), rel=1e-9)


def test_refitted_rotated_copy_matches_far_better_than_another_specimen(synthetic):
    fits, r = synthetic
    a = fits["bunny"].phi
    same = M.match_sais(a, fits["rotated"].phi, LEVEL)
    other = M.match_sais(a, fits["max"].phi, LEVEL, mirror=True)
    # The sphere's rotation read through the two fits' canonical frames: the models' one.
    model = fits["rotated"].frame.axes.T @ np.asarray(same.rotation) @ fits["bunny"].frame.axes
    assert angle_deg(model, r) < 2.0
    exhaustive = np.asarray(M.exhaustive_scores(a, fits["rotated"].phi, LEVEL))
    assert int(same.candidate) == exhaustive.argmin()
    # the thesis's distance (raw angles) and the smoothed relative one
    assert float(same.distance) < 0.85 * float(other.distance)
    assert float(same.smoothed_distance) < 0.5 * float(other.smoothed_distance)


def test_mirrored_copy_matches_with_the_mirror_option_and_worse_without(synthetic):
    fits, _ = synthetic
    a, b = fits["bunny"].phi, fits["mirrored"].phi
    on = M.match_sais(a, b, LEVEL, mirror=True)
    off = M.match_sais(a, b, LEVEL, mirror=False)
    assert bool(on.mirrored) and not bool(off.mirrored)
    model = fits["mirrored"].frame.axes.T @ np.asarray(on.transform) @ fits["bunny"].frame.axes
    assert angle_deg(model @ M.MIRROR, np.eye(3)) < 2.0  # the models' map is x -> -x
    # The raw angles' distance is the noisier (measured 0.16-0.19 against 0.20-0.27, by the
    # batch the fits ran in); the smoothed one separates them more (0.22 against 0.41).
    assert float(on.distance) < float(off.distance)
    assert float(on.smoothed_distance) < 0.7 * float(off.smoothed_distance)
    np.testing.assert_allclose(np.asarray(on.rotation) @ M.MIRROR, on.transform, atol=1e-12)


def test_batched_matching_equals_one_pair_at_a_time(synthetic):
    fits, _ = synthetic
    a = np.stack([fits["bunny"].phi, fits["max"].phi])
    b = np.stack([fits["rotated"].phi, fits["bunny"].phi])
    both = M.match_sais(a, b, LEVEL)
    one = M.match_sais(a[1], b[1], LEVEL)
    assert int(both.candidate[1]) == int(one.candidate)
    np.testing.assert_allclose(np.asarray(both.transform[1]), np.asarray(one.transform),
                               atol=1e-8)
    with pytest.raises(ValueError, match="shape"):
        M.match_sais(a, b[:1], LEVEL)
    with pytest.raises(ValueError, match="nodes"):
        M.match_sais(a[0, :100], b[0, :100], LEVEL)


def test_rotated_copies_aligned_to_their_mean_agree_on_one_frame(plain_bunny_phi):
    """Copies phi_i(s) = phi(R_i^T s) started from T_i = R_i Q_i (Q_i a few degrees off):
    aligned to their mean, every R_i^T T_i is one rotation (the mean's frame), much closer
    together than the starts, and the mean is the SAI read in that frame."""
    d = simplex_mesh(LEVEL)
    rng = np.random.default_rng(4)
    rots = [Rotation.random(random_state=k).as_matrix() for k in range(5)]
    copies = np.stack([np.asarray(M.sample_sai(jnp.asarray(plain_bunny_phi),
                                               jnp.asarray(d.sphere @ r), LEVEL))
                       for r in rots])
    offs = [Rotation.from_rotvec(np.radians(4) * v / np.linalg.norm(v)).as_matrix()
            for v in rng.normal(size=(5, 3))]
    start = np.stack([r @ q for r, q in zip(rots, offs)])
    sol = M.align_to_mean(copies, start, LEVEL)
    assert int(sol.result) == int(M.RESULTS.successful) and 1 <= int(sol.steps) <= 10
    frames = [r.T @ t for r, t in zip(rots, np.asarray(sol.transforms))]

    def spread(fs):
        return max(angle_deg(a, b) for a in fs for b in fs)

    # the matcher's accuracy at 1280 nodes is about 1.5 degrees
    assert spread(offs) > 5.0 and spread(frames) < 3.0
    nb = jnp.asarray(d.neighbours)

    def read(ts):
        return np.stack([np.asarray(M.resample_sai(M.smooth_sai(jnp.asarray(c), nb, 4),
                                                   jnp.asarray(t), LEVEL))
                         for c, t in zip(copies, ts)])

    end, begin = read(np.asarray(sol.transforms)), read(start)
    np.testing.assert_allclose(np.asarray(sol.aligned), end, atol=1e-9)
    np.testing.assert_allclose(np.asarray(sol.aligned).mean(0), end.mean(0), atol=1e-9)
    np.testing.assert_allclose(float(sol.deviation), np.abs(end - end.mean(0)).mean(),
                               rtol=1e-9)
    assert float(sol.deviation) < 0.95 * np.abs(begin - begin.mean(0)).mean()


def test_interpolation_ends_are_the_inputs_and_the_middle_their_mean(synthetic):
    fits, _ = synthetic
    a, b = fits["bunny"].phi, fits["max"].phi
    t = np.asarray(M.match_sais(a, b, LEVEL, mirror=True).transform)
    c = np.asarray(interpolate_sais(jnp.asarray(a), jnp.asarray(b), jnp.asarray(t),
                                    jnp.array([0.0, 0.5, 1.0]), LEVEL))
    resampled = np.asarray(M.resample_sai(jnp.asarray(b), jnp.asarray(t), LEVEL))
    np.testing.assert_allclose(c[0], a, atol=1e-14)
    np.testing.assert_allclose(c[2], resampled, atol=1e-14)
    np.testing.assert_allclose(c[1], (a + resampled) / 2, atol=1e-14)
    group = np.asarray(mean_sai(jnp.asarray(np.stack([a, b])),
                                jnp.asarray(np.stack([np.eye(3), t])), LEVEL))
    np.testing.assert_allclose(group, c[1], atol=1e-12)


def test_interpolation_in_the_nearer_end_s_frame_ends_at_both_inputs(synthetic):
    # Beyond eq. 4.11 (which blends in A's node order, so its s = 1 end is B resampled):
    # s <= 1/2 in A's node order, beyond it in B's, so both ends are the inputs exactly.
    from fowljax.sai.reconstruct import interpolate

    fits, _ = synthetic
    a, b = fits["bunny"].phi, fits["max"].phi
    c, match = interpolate(a, b, LEVEL, [0.0, 0.5, 0.75, 1.0], mirror=True)
    t = jnp.asarray(match["sphere_transform"])
    in_a, _ = interpolate(a, b, LEVEL, [0.0, 0.5], match=match, frame="a")
    np.testing.assert_allclose(c[:2], in_a, atol=1e-14)
    np.testing.assert_allclose(c[3], b, atol=1e-14)
    a_on_b = np.asarray(M.resample_sai(jnp.asarray(a), t.T, LEVEL))
    np.testing.assert_allclose(c[2], 0.25 * a_on_b + 0.75 * b, atol=1e-12)
    with pytest.raises(ValueError, match="frame"):
        interpolate(a, b, LEVEL, 0.5, match=match, frame="b")


def test_match_all_is_symmetric_and_equals_pairwise_matches(synthetic):
    from fowljax.sai.reconstruct import match_all

    fits, _ = synthetic
    phis = np.stack([fits[k].phi for k in ("bunny", "rotated", "max")])
    dist, trans = match_all(phis, LEVEL, batch=2)
    assert np.allclose(dist, dist.T) and np.all(np.diag(dist) == 0)
    np.testing.assert_allclose(trans[2, 0], trans[0, 2].T)
    one = M.match_sais(phis[0], phis[2], LEVEL)
    assert dist[0, 2] == pytest.approx(float(one.distance), rel=1e-9)
    assert dist[0, 1] < dist[0, 2]  # the rotated copy is nearer than another specimen


def test_host_stages_on_sai_files(synthetic, tmp_path):
    from fowljax.io import load_mesh
    from fowljax.sai.reconstruct import interpolate_files, match_files, reconstruct_file
    from fowljax.sai import write_sai_outputs

    fits, r = synthetic
    pa = write_sai_outputs(fits["bunny"], tmp_path, picture=False)[0]
    pb = write_sai_outputs(fits["rotated"], tmp_path, picture=False)[0]
    m = match_files(pa, pb)
    assert set(m) >= {"distance", "rotation", "mirrored"}
    json.dumps(m)
    assert angle_deg(np.array(m["rotation"]), r) < 5.0 and m["mirrored"] is False
    rec = reconstruct_file(pa, tmp_path / "a.rec.ply", method="thesis")
    mesh = load_mesh(tmp_path / "a.rec.ply")
    assert mesh.n_vertices == simplex_mesh(LEVEL).n_nodes
    # In the fitted model's pose, at its size (the diagonal in its frame's axes).
    frame = fits["bunny"].frame
    diag = np.linalg.norm(np.ptp((mesh.vertices - frame.centre) @ frame.axes.T, axis=0))
    assert diag == pytest.approx(fits["bunny"].scale, rel=1e-6)
    centroid = mesh.vertices.mean(axis=0)
    assert np.linalg.norm(centroid - frame.centre) < 0.05 * frame.scale
    assert rec.steps > 0
    _, match = interpolate_files(pa, pb, 0.5, tmp_path / "c.ply", method="thesis")
    assert (tmp_path / "c.ply").is_file() and match["distance"] == pytest.approx(m["distance"])
    (tmp_path / "bad.sai.npz").write_bytes(b"not a zip")
    with pytest.raises(SaiFileError, match="bad.sai.npz"):
        match_files(pa, tmp_path / "bad.sai.npz")
    with pytest.raises(ValueError, match="s must be"):
        interpolate_files(pa, pb, 1.5, tmp_path / "d.ply")


def test_the_matchers_defaults_are_the_shipped_settings():
    # The [compare] match_* keys set how every command matches; the core's defaults agree.
    from fowljax.sai.reconstruct import match_options

    assert match_options() == M.MatchOptions()
    wider = dataclasses.replace(load_settings().compare, match_top_k=16)
    assert match_options(wider).top_k == 16
