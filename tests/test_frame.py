"""The canonical frame the SAI is fitted in: its moments against closed forms and surface
samples, and the same fitting input for translated, rotated, scaled, mirrored and re-ordered
copies of real meshes."""

import zlib

import numpy as np
import pytest
import trimesh
from helpers import random_rotation

from fowljax.core.dome import simplex_mesh
from fowljax.core.frame import (canonical_frame, canonical_order, from_frame, mirror_nodes,
                                proper_frame, to_frame)
from fowljax.core.simplex import simplex_angles
from fowljax.io import load_mesh

MESHES = ["meshes/libigl_bunny.off", "meshes/libigl_decimated-max.obj",
          "meshes/os_goathead.obj", "meshes/os_skull_low_resolution.obj",
          "finch-skulls/G.FortisA.stl", "finch-skulls/T.BicolorB.stl"]


def test_box_surface_moments_match_the_closed_form():
    # An a x b x c box's surface: faces normal to x (area bc, at +-a/2) and the four others
    # (areas ac, ab, where x is uniform on [-a/2, a/2]): var_x = (2bc a^2/4 + 2(ac + ab)
    # a^2/12) / (2(ab + bc + ca)).
    a, b, c = 4.0, 2.0, 1.0
    box = trimesh.creation.box(extents=(a, b, c))
    area = 2 * (a * b + b * c + c * a)

    def var(x, y, z):
        return (2 * y * z * x**2 / 4 + 2 * (x * z + x * y) * x**2 / 12) / area

    rng = np.random.default_rng(0)
    r, t = random_rotation(rng), rng.normal(size=3) * 10
    frame = canonical_frame(box.vertices @ r.T + t, box.faces)
    np.testing.assert_allclose(frame.centre, t, atol=1e-12)
    np.testing.assert_allclose(frame.spread**2, [var(a, b, c), var(b, c, a), var(c, a, b)],
                               rtol=1e-12)
    np.testing.assert_allclose(np.abs(frame.axes @ r), np.eye(3), atol=1e-12)
    assert frame.scale == pytest.approx(np.sqrt(a * a + b * b + c * c), rel=1e-12)


def test_moments_match_dense_surface_samples(data_dir):
    mesh = load_mesh(data_dir / "meshes" / "libigl_bunny.off")
    frame = canonical_frame(mesh.vertices, mesh.triangles)
    tm = trimesh.Trimesh(mesh.vertices, mesh.triangles, process=False)
    samples, _ = trimesh.sample.sample_surface(tm, 400_000, seed=1)
    centre = samples.mean(axis=0)
    u = (samples - centre) @ frame.axes.T
    size = frame.spread[0]
    np.testing.assert_allclose(frame.centre, centre, atol=5e-3 * size)
    np.testing.assert_allclose(u.std(axis=0), frame.spread, rtol=5e-3)
    cov = np.cov(u.T)
    assert np.abs(cov - np.diag(np.diag(cov))).max() < 5e-3 * size**2
    skew = (u**3).mean(axis=0) / frame.spread**3
    np.testing.assert_allclose(skew, frame.skewness, atol=0.02)
    assert (skew > 0).all()  # the axes are signed by the third moment


@pytest.mark.parametrize("name", MESHES)
def test_copies_get_the_same_canonical_coordinates(name, data_dir):
    mesh = load_mesh(data_dir / name)
    v, f = mesh.vertices, mesh.triangles
    base = to_frame(v, canonical_frame(v, f))
    diag = np.linalg.norm(np.ptp(v, axis=0))
    rng = np.random.default_rng(zlib.crc32(name.encode()))
    for k in range(3):
        r = random_rotation(rng)
        scale = rng.uniform(0.5, 2.0)
        mirror = np.diag([1.0, 1.0, -1.0]) if k == 2 else np.eye(3)
        shift = 10 * diag * rng.normal(size=3) / np.sqrt(3)
        copy = scale * v @ (r @ mirror).T + shift
        frame = canonical_frame(copy, f)
        assert frame.handedness == (-1 if k == 2 else 1) * canonical_frame(v, f).handedness
        got = to_frame(copy, frame)
        # On the 2^-24 grid: equal but where a coordinate's round-off crosses a grid step.
        assert np.abs(got - base).max() <= 2.0**-24
        assert (got == base).mean() > 0.999
        np.testing.assert_allclose(from_frame(got, frame), copy, atol=1e-6 * diag * scale)


def test_permuted_meshes_come_out_in_the_same_order(data_dir):
    mesh = load_mesh(data_dir / "finch-skulls" / "G.FortisA.stl")
    v, f = mesh.vertices, mesh.triangles
    rng = np.random.default_rng(3)
    perm, faces = rng.permutation(len(v)), rng.permutation(len(f))
    inverse = np.argsort(perm)
    v2, f2 = v[perm], np.roll(inverse[f][faces], 1, axis=1)  # corners rotated too
    y1, y2 = to_frame(v, canonical_frame(v, f)), to_frame(v2, canonical_frame(v2, f2))
    o1, g1 = canonical_order(y1, f)
    o2, g2 = canonical_order(y2, f2)
    np.testing.assert_array_equal(y1[o1], y2[o2])
    np.testing.assert_array_equal(g1, g2)
    # the same surface: every face of the original, with its orientation
    assert {tuple(t) for t in g1} == {tuple(t) for t in canonical_order(y1, f)[1]}


@pytest.mark.parametrize("level", range(6))
def test_mirror_nodes_are_the_nearest_reflected_nodes_at_every_level(level):
    sphere = simplex_mesh(level).sphere
    for axis in range(3):
        flipped = sphere.copy()
        flipped[:, axis] *= -1
        nearest = np.concatenate([np.argmax(part @ sphere.T, axis=1)  # dense, by blocks
                                  for part in np.array_split(flipped, 1 + len(sphere) // 1024)])
        np.testing.assert_array_equal(mirror_nodes(level, axis), nearest)


def test_mirror_nodes_reflect_the_dome_and_keep_simplex_angles():
    dome = simplex_mesh(3)
    rng = np.random.default_rng(5)
    # A bumpy closed surface on the dome's nodes, and its reflection renumbered by sigma.
    p = dome.sphere * (1 + 0.05 * rng.normal(size=(dome.n_nodes, 1)))
    a = np.asarray(simplex_angles(p, dome.neighbours).phi)
    assert np.abs(a).max() > 0.05
    for axis in range(3):
        sigma = mirror_nodes(3, axis)
        flip = np.ones(3)
        flip[axis] = -1
        np.testing.assert_allclose(dome.sphere[sigma], dome.sphere * flip, atol=1e-12)
        np.testing.assert_array_equal(sigma[sigma], np.arange(len(sigma)))
        b = np.asarray(simplex_angles((p * flip)[sigma], dome.neighbours).phi)
        np.testing.assert_allclose(b, a[sigma], atol=1e-12)


def test_proper_frame_is_a_rotation():
    box = trimesh.creation.box(extents=(3.0, 2.0, 1.0))
    v = box.vertices * [1.0, 1.0, -1.0]
    v[0] += 0.1  # a less symmetric box: skewness decides the flipped axis
    frame = canonical_frame(v, box.faces)
    proper, axis = proper_frame(frame)
    assert proper.handedness == 1 and (axis is None) == (frame.handedness == 1)
    if axis is not None:
        assert axis == int(np.argmin(frame.skewness))
    np.testing.assert_allclose(frame.axes @ frame.axes.T, np.eye(3), atol=1e-12)


def test_a_surface_of_zero_area_has_no_frame():
    with pytest.raises(ValueError, match="zero area"):
        canonical_frame(np.zeros((3, 3)), np.array([[0, 1, 2]]))
