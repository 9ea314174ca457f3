"""The SAI's spherical-harmonic power spectrum: harmonics against scipy, exact coefficients
and rotation invariance of band-limited functions, real finch fits in other poses, and the
nearest candidates against a brute-force sort."""

import jax.numpy as jnp
import numpy as np
import pytest
import scipy.special
from scipy.spatial.transform import Rotation

from fowljax.core.dome import simplex_mesh
from fowljax.core.spectrum import (harmonic_projector, nearest_candidates, power_spectrum,
                                   real_harmonics, spectra)


def _complex_harmonic(n, m, polar, azimuth):
    if hasattr(scipy.special, "sph_harm_y"):
        return scipy.special.sph_harm_y(n, m, polar, azimuth)
    return scipy.special.sph_harm(m, n, azimuth, polar)


def test_real_harmonics_are_scipys_complex_ones_made_real():
    rng = np.random.default_rng(0)
    p = rng.normal(size=(60, 3))
    p /= np.linalg.norm(p, axis=1, keepdims=True)
    p[0] = [0.0, 0.0, 1.0]  # the poles
    p[1] = [0.0, 0.0, -1.0]
    y = real_harmonics(p, 10)
    polar, azimuth = np.arccos(np.clip(p[:, 2], -1, 1)), np.arctan2(p[:, 1], p[:, 0])
    for n in range(11):
        for m in range(-n, n + 1):
            c = _complex_harmonic(n, abs(m), polar, azimuth)
            ref = c.real if m == 0 else np.sqrt(2) * (c.real if m > 0 else c.imag)
            np.testing.assert_allclose(y[:, n * n + n + m], ref, atol=1e-12,
                                       err_msg=f"degree {n}, order {m}")


def test_band_limited_coefficients_are_exact_and_their_spectrum_turns_with_nothing():
    """A function of degree 6 sampled at the level-3 nodes: the projector gives back its
    coefficients, and the same function turned (or mirrored) has the same spectrum, the
    closed form sqrt(sum_m c_lm^2 / 4 pi)."""
    level, degree = 3, 6
    rng = np.random.default_rng(1)
    c = rng.normal(size=(degree + 1) ** 2)
    nodes = simplex_mesh(level).sphere
    projector = jnp.asarray(harmonic_projector(level, degree))
    np.testing.assert_allclose(projector @ (real_harmonics(nodes, degree) @ c), c, atol=1e-10)
    closed = [np.sqrt(np.sum(c[n * n:(n + 1) ** 2] ** 2) / (4 * np.pi))
              for n in range(degree + 1)]
    for turn in (Rotation.random(random_state=2).as_matrix(),
                 np.diag([1.0, -1.0, 1.0]) @ Rotation.random(random_state=3).as_matrix()):
        phi = real_harmonics(nodes @ turn.T, degree) @ c
        np.testing.assert_allclose(power_spectrum(jnp.asarray(phi), projector), closed,
                                   rtol=1e-9)


def test_too_high_a_degree_for_the_dome_is_an_error():
    with pytest.raises(ValueError, match="more than the 80 nodes"):
        harmonic_projector(1, 9)


@pytest.mark.slow
def test_a_finch_skull_in_another_pose_and_size_has_the_same_spectrum(data_dir):
    """Fits of a real skull and of its copy turned, rescaled and moved (the canonical frame
    may renumber the nodes) have one spectrum; another species' is far from it."""
    import fowljax

    skull = fowljax.load_mesh(data_dir / "finch-skulls" / "G.FortisA.stl")
    copy = skull.to_trimesh()
    copy.apply_scale(0.7)
    pose = np.eye(4)
    pose[:3, :3] = Rotation.from_euler("xyz", [120, -35, 60], degrees=True).as_matrix()
    pose[:3, 3] = [3.0, -40.0, 8.0]
    copy.apply_transform(pose)
    other = fowljax.load_mesh(data_dir / "finch-skulls" / "T.BicolorA.stl")
    fits = fowljax.fit_sais([skull, copy, other], level=3)
    s = np.asarray(spectra(jnp.asarray(np.stack([f.phi for f in fits]), jnp.float64), 3, 8))
    same, apart = np.linalg.norm(s[0] - s[1]), np.linalg.norm(s[0] - s[2])
    assert apart > 0.01 and same < 1e-3 * apart


def test_nearest_candidates_are_a_brute_force_sort():
    x = np.random.default_rng(4).normal(size=(30, 5))
    index, dist = nearest_candidates(jnp.asarray(x), 6)
    d = np.linalg.norm(x[:, None] - x[None], axis=-1)
    np.fill_diagonal(d, np.inf)
    np.testing.assert_array_equal(np.asarray(index), np.argsort(d, axis=1)[:, :6])
    np.testing.assert_allclose(np.asarray(dist), np.sort(d, axis=1)[:, :6], rtol=1e-12)
