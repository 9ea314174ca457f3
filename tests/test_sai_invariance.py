"""The SAI does not depend on where the object stands: real meshes and finch skulls, copied
under a random rotation, a scale in [0.5, 2] and a translation of ten diagonals (and
mirrored), get SAIs that match their originals at the true rotation, much closer than any
other object of the set."""

import dataclasses

import jax.numpy as jnp
import numpy as np
import pytest
from helpers import random_rotation

from fowljax.config import load_settings
from fowljax.core.correspond import node_distance
from fowljax.io import load_mesh
from fowljax.data.mesh import Mesh
from fowljax.sai.reconstruct import match_fits
from fowljax.sai import fit_sais

SETS = {"meshes": ["meshes/libigl_bunny.off", "meshes/libigl_decimated-max.obj",
                   "meshes/os_goathead.obj", "meshes/os_skull_low_resolution.obj"],
        "finches": [f"finch-skulls/{n}.stl" for n in
                    ("G.FortisA", "C.flaveolaB", "T.BicolorC", "L.violaceaD", "E.campestrisE")]}
LEVEL = 3
SETTINGS = dataclasses.replace(load_settings().sai, dome_level=LEVEL)


def angle_deg(a, b):
    return np.degrees(np.arccos(np.clip((np.trace(np.asarray(a).T @ b) - 1) / 2, -1, 1)))


@pytest.fixture(scope="module")
def fitted(data_dir):
    """Every mesh of both sets, a rotated-scaled-translated copy and a mirrored one, fitted
    in one batch: {set: (originals, copies, mirrored, true rotations)}."""
    rng = np.random.default_rng(19)
    specimens, plan = [], {}
    for key, names in SETS.items():
        rows = []
        for name in names:
            mesh = load_mesh(data_dir / name)
            diag = np.linalg.norm(np.ptp(mesh.vertices, axis=0))
            r = random_rotation(rng)
            scale = rng.uniform(0.5, 2.0)
            shift = 10 * diag * rng.normal(size=3) / np.sqrt(3)
            mirror = np.diag([1.0, -1.0, 1.0])
            copy = Mesh(scale * mesh.vertices @ r.T + shift, mesh.triangles)
            mirrored = Mesh(scale * mesh.vertices @ (r @ mirror).T + shift, mesh.triangles)
            rows.append((len(specimens), r, r @ mirror, scale))
            specimens += [(name, mesh), (name + " copy", copy), (name + " mirrored", mirrored)]
        plan[key] = rows
    fits = fit_sais(specimens, SETTINGS)
    assert all(f.ok for f in fits)
    return fits, plan


@pytest.mark.slow
@pytest.mark.parametrize("key", list(SETS))
def test_copies_match_their_original_at_the_true_rotation(fitted, key):
    fits, plan = fitted
    rows = plan[key]
    originals = [i for i, _, _, _ in rows]
    others = [(i, j) for i in originals for j in originals if i < j]
    nearest = {i: np.inf for i in originals}
    for (i, j), m in zip(others, match_fits(fits, others, mirror=False)):
        nearest[i] = min(nearest[i], m["distance"])
        nearest[j] = min(nearest[j], m["distance"])
    for mirror in (False, True):
        pairs = [(i, i + (2 if mirror else 1)) for i in originals]
        for (i, j), m, (_, r, rm, _) in zip(pairs, match_fits(fits, pairs, mirror=mirror),
                                            rows):
            name = fits[i].name
            assert m["mirrored"] is mirror, name
            truth = rm if mirror else r
            q = np.asarray(m["transform"])
            assert angle_deg(q @ np.linalg.inv(truth), np.eye(3)) <= 2.0, name
            assert m["distance"] <= nearest[i] / 5, (name, m["distance"], nearest[i])
            assert m["scale_ratio"] == pytest.approx(fits[j].scale / fits[i].scale)


def frame_nodes(fit):
    return (fit.positions - fit.frame.centre) @ fit.frame.axes.T


@pytest.mark.slow
@pytest.mark.parametrize("key", list(SETS))
def test_node_distance_of_a_copy_is_its_size_change_alone(fitted, key):
    """The copies are the originals scaled by s: the form distance of their matched nodes
    is the closed form 2 |1 - s| / (1 + s), the shape distance 0 (mirrored copies too)."""
    fits, plan = fitted
    for mirror in (False, True):
        pairs = [(i, i + (2 if mirror else 1)) for i, _, _, _ in plan[key]]
        for (i, j), m, (_, _, _, s) in zip(pairs, match_fits(fits, pairs, mirror=mirror),
                                           plan[key]):
            a, b = jnp.asarray(frame_nodes(fits[i])), jnp.asarray(frame_nodes(fits[j]))
            t = jnp.asarray(m["sphere_transform"])
            form = float(node_distance(a, b, t, LEVEL))
            shape = float(node_distance(a, b, t, LEVEL, scaled=True))
            assert form == pytest.approx(2 * abs(1 - s) / (1 + s), abs=1e-6), fits[i].name
            assert shape == pytest.approx(0.0, abs=1e-6), fits[i].name
