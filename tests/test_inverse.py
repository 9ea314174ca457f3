"""Inverse mapping (thesis 4.3.5; SPEC 3.5): the height of eq. 4.10, both solvers on shapes
whose simplex angles and metric parameters are known, gradients, error paths, real fits."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
import pytest

from fowljax.config import load_settings
from fowljax.core.results import RESULTS, result_of_optimistix
from fowljax.core.dome import simplex_mesh
from fowljax.core.inverse import (LeastSquaresOptions, ThesisOptions, dome_edge_length,
                                  inverse_least_squares, inverse_map, inverse_thesis,
                                  multilevel_basis)
from fowljax.core.simplex import height_from_angle, simplex_angles


def umeyama_aligned(x, y):
    """x moved onto y by the least-squares similarity (scipy's orthogonal Procrustes plus the
    optimal scale); a mirror-image reconstruction is an error, not something to align away."""
    from scipy.linalg import orthogonal_procrustes

    xc, yc = x - x.mean(0), y - y.mean(0)
    r, trace = orthogonal_procrustes(xc, yc)  # min |xc r - yc|, trace = sum of sing. values
    assert np.linalg.det(r) > 0, "the reconstruction is mirrored"
    return trace / np.sum(xc**2) * xc @ r + y.mean(0)


def rms_percent(x, y):
    """RMS node distance of x (aligned onto y) to y, in % of y's bounding-box diagonal."""
    a = umeyama_aligned(x, y)
    return 100 * np.sqrt(((a - y) ** 2).sum(1).mean()) / np.linalg.norm(np.ptp(y, axis=0))


def numpy_angle(p, p1, p2, p3):
    """SPEC 3.1 by its definition with the circumsphere (not the closed form), numpy."""
    n = np.cross(p2 - p1, p3 - p1)
    n /= np.linalg.norm(n)
    a, b = p1 - p3, p2 - p3
    c = p3 + np.cross(np.dot(a, a) * b - np.dot(b, b) * a, np.cross(a, b)) / (
        2 * np.dot(np.cross(a, b), np.cross(a, b)))
    r = np.linalg.norm(c - p1)
    # Sphere through p, p1, p2, p3: centre o solves 2 (pk - p) . o = |pk|^2 - |p|^2.
    m = 2 * np.stack([p1 - p, p2 - p, p3 - p])
    o = np.linalg.solve(m, np.array([q @ q - p @ p for q in (p1, p2, p3)]))
    big_r = np.linalg.norm(o - p)
    t = np.dot(p - p1, n)
    return np.arctan2(r / big_r * np.sign(t),
                      np.linalg.norm(c - o) / big_r * np.sign(np.dot(c - o, n)) * np.sign(t))


def test_height_of_eq_4_10_gives_the_angle_by_its_definition():
    rng = np.random.default_rng(0)
    k = 300
    tri = rng.normal(size=(k, 3, 3))
    base = simplex_angles(jnp.asarray(np.concatenate([np.zeros((k, 1, 3)), tri], 1)
                                      .reshape(-1, 3)),
                          jnp.asarray(np.repeat(4 * np.arange(k)[:, None], 4, 0) + [1, 2, 3]))
    c, r = np.asarray(base.circumcentre[::4]), np.asarray(base.r[::4])
    n = np.asarray(base.normal[::4])
    foot = np.einsum("kj,kjd->kd", rng.dirichlet([2, 2, 2], k), tri)  # inside: l < r
    phi = rng.uniform(-3.1, 3.1, k)
    t = np.asarray(height_from_angle(phi, r, np.linalg.norm(foot - c, axis=1)))
    got = [numpy_angle(foot[i] + t[i] * n[i], *tri[i]) for i in range(k)]
    assert np.abs(np.angle(np.exp(1j * (np.array(got) - phi)))).max() < 1e-9
    assert float(height_from_angle(0.0, 1.0, 0.3)) == 0.0
    assert float(height_from_angle(np.pi / 2, 1.0, 0.6)) == pytest.approx(0.8, rel=1e-12)
    g = jax.grad(height_from_angle, argnums=(0, 1, 2))
    assert all(np.isfinite(float(x)) for x in g(0.0, 1.0, 0.3) + g(np.pi - 1e-3, 1.0, 0.3))


def ellipsoid(level):
    """A bent ellipsoid on the dome's own parametrisation, with its angles and metric."""
    d = simplex_mesh(level)
    x = d.sphere * np.array([1.0, 0.7, 0.5])
    x[:, 0] += 0.3 * x[:, 1] ** 2
    node = simplex_angles(jnp.asarray(x), jnp.asarray(d.neighbours))
    return x, node.phi, node.metric


def test_thesis_iteration_recovers_a_shape_from_its_angles_and_metric():
    x, phi, metric = ellipsoid(3)
    sol = inverse_map(phi, 3, metric, method="thesis", max_steps=4000, tolerance=1e-6)
    assert int(sol.result) == RESULTS.successful and 0 < int(sol.steps) < 4000
    assert rms_percent(np.asarray(sol.positions), x) < 0.01
    assert sol.solver_result is None  # no optimistix solve
    p = np.asarray(sol.positions)  # the gauge: centroid 0, the unit dome's mean edge
    assert np.abs(p.mean(0)).max() < 1e-10
    d = simplex_mesh(3)
    edge = np.linalg.norm(p[:, None] - p[d.neighbours], axis=-1).mean()
    assert edge == pytest.approx(dome_edge_length(3), rel=1e-10)


LS = dict(method="least_squares", cg_steps=400)  # one compilation for the level-2 tests


def test_least_squares_recovers_a_shape_from_its_angles_and_metric():
    x, phi, metric = ellipsoid(2)
    sol = inverse_map(phi, 2, metric, **LS)
    assert int(sol.result) == RESULTS.successful
    assert sol.solver_result == optx.RESULTS.successful  # the solve's own code, kept
    assert float(sol.phi_rms) < 1e-8 and float(sol.metric_rms) < 1e-8
    assert rms_percent(np.asarray(sol.positions), x) < 1e-4


def test_regular_mesh_is_recovered_from_angles_alone():
    # The dome itself is (nearly) locally regular; its angles alone give it back.
    d = simplex_mesh(2)
    phi = simplex_angles(jnp.asarray(d.sphere), jnp.asarray(d.neighbours)).phi
    regular = jnp.full((len(phi), 3), 1 / 3)
    for opts in (dict(method="thesis"), LS):
        sol = inverse_map(phi, 2, regular, **opts)
        assert rms_percent(np.asarray(sol.positions), d.sphere) < 0.5, opts


@pytest.mark.slow
def test_least_squares_gradient_matches_finite_differences():
    x, phi, metric = ellipsoid(1)
    d = simplex_mesh(1)
    basis = multilevel_basis(1)
    w = jnp.asarray(np.random.default_rng(1).uniform(0.5, 1.5, len(x)))

    @jax.jit
    def loss(phi):
        options = LeastSquaresOptions(cg_steps=300, tolerance=1e-12, adjoint_cg_steps=600)
        sol = inverse_least_squares(phi, jnp.asarray(d.neighbours), jnp.asarray(d.sphere),
                                    basis, metric, options=options)
        p = sol.positions - jnp.mean(sol.positions, axis=0)
        return jnp.sum(w * jnp.sum(p * p, axis=1))  # invariant to the free rotation

    v = jnp.asarray(np.random.default_rng(2).normal(size=len(x)))
    g = jax.grad(loss)(phi)
    assert np.isfinite(np.asarray(g)).all()
    eps = 1e-5
    fd = (loss(phi + eps * v) - loss(phi - eps * v)) / (2 * eps)
    assert float(jnp.dot(g, v)) == pytest.approx(float(fd), rel=2e-3)


def test_bad_input_and_nonfinite_angles():
    with pytest.raises(ValueError, match="method"):
        inverse_map(jnp.zeros(320), 2, method="newton")
    with pytest.raises(ValueError, match="shape"):
        inverse_map(jnp.zeros(321), 2)
    with pytest.raises(ValueError, match="start='dome'"):
        inverse_map(jnp.zeros(320), 2, method="least_squares", start="thesis",
                    initial=jnp.zeros((320, 3)))
    phi = jnp.zeros(320).at[5].set(jnp.nan)
    for opts in (dict(method="thesis"), LS):
        sol = inverse_map(phi, 2, jnp.full((320, 3), 1 / 3), **opts)
        assert int(sol.result) == RESULTS.degenerate_input, opts
        np.testing.assert_array_equal(np.asarray(sol.positions), simplex_mesh(2).sphere)


def test_every_optimistix_failure_keeps_a_failure_code():
    expected = {"successful": RESULTS.successful,
                "nonlinear_max_steps_reached": RESULTS.max_steps_reached,
                "max_steps_reached": RESULTS.max_steps_reached,
                "nonfinite": RESULTS.nonfinite, "nonlinear_divergence": RESULTS.solver_failed,
                "singular": RESULTS.solver_failed, "breakdown": RESULTS.solver_failed}
    for name, code in expected.items():
        assert int(result_of_optimistix(getattr(optx.RESULTS, name))) == code, name
    assert "solver failed" in RESULTS.solver_failed.message


def test_thesis_iteration_vmaps_over_specimens():
    d = simplex_mesh(2)
    nb, sphere = jnp.asarray(d.neighbours), jnp.asarray(d.sphere)
    _, phi, metric = ellipsoid(2)
    flat = jnp.zeros_like(phi) + float(jnp.mean(phi))
    options = ThesisOptions(max_steps=500)
    both = jax.jit(jax.vmap(lambda p, m: inverse_thesis(p, nb, sphere, m, options=options)))(
        jnp.stack([phi, flat]), jnp.stack([metric, jnp.full_like(metric, 1 / 3)]))
    one = jax.jit(lambda p, m: inverse_thesis(p, nb, sphere, m, options=options))(phi, metric)
    np.testing.assert_allclose(both.positions[0], one.positions, atol=1e-10)
    assert int(both.steps[0]) == int(one.steps)


# --- real meshes: SAIs fitted at level 4, reconstructed from simplex angles alone ---

@pytest.fixture(scope="module")
def real_fits(data_dir):
    from fowljax.io import load_mesh
    from fowljax.data.phantom import load_cohort_spec, phantom_skull, sample_skulls
    from fowljax.sai import fit_sais

    spec = load_cohort_spec()
    _, _, params, _, _ = next(iter(sample_skulls(spec)))
    meshes = [("bunny", load_mesh(data_dir / "meshes" / "libigl_bunny.off")),
              ("max", load_mesh(data_dir / "meshes" / "libigl_decimated-max.obj")),
              ("skull", phantom_skull(params, spec.voxel_size_mm))]
    return fit_sais(meshes, load_settings().sai)


_ERRORS = {}
_WAYS = {"thesis": dict(method="thesis", max_steps=4000),
         "least_squares": dict(method="least_squares", start="thesis"),  # the shipped way
         "least_squares_dome": dict(method="least_squares", max_steps=100)}


def _real_errors(fits, way):
    """RMS % per fit, computed once per way for this module."""
    if way in _ERRORS:
        return _ERRORS[way]
    out = _ERRORS[way] = {}
    for fit in fits:
        sol = inverse_map(fit.phi, fit.level, **_WAYS[way])
        assert int(sol.result) in (RESULTS.successful, RESULTS.max_steps_reached)
        out[fit.name] = rms_percent(np.asarray(sol.positions), fit.positions)
    return out


@pytest.mark.heavy
def test_least_squares_from_the_dome_reconstructs_real_fits(real_fits):
    # Measured at level 4 (RMS node distance after Umeyama, % of the diagonal). Plain fits
    # (not locally regular: mean |e - 1/3| 0.06-0.12): bunny 8.2, Max Planck 3.5, skulls
    # 8.6-8.8. With 500 steps of the regularisation phase on the metric alone: bunny 6.0,
    # Max Planck 1.4, skulls 7.0-7.5 (experiments/reconstruction.py). The solve from the
    # sphere stops in local minima; from the thesis iteration's result it does not.
    errors = _real_errors(real_fits, "least_squares_dome")
    assert max(errors.values()) < 10.0, errors


@pytest.mark.parametrize("way", ["thesis", pytest.param("least_squares", marks=pytest.mark.heavy)])
def test_reconstruction_of_real_fits_meets_one_percent(real_fits, way):
    # The target: <= 1 % of the diagonal at level 4 (node to its own fitted node, after the
    # similarity). The regularisation phase with the shape constraint leaves no needle
    # node; measured 0.13-0.48 % on the bunny, Max Planck and cohort skulls.
    errors = _real_errors(real_fits, way)
    assert max(errors.values()) <= 1.0, errors


def test_settings_name_the_methods():
    s = load_settings().inverse
    assert s.method in ("thesis", "least_squares")
    with pytest.raises(ValueError):
        inverse_map(jnp.zeros(80), 1, method=dataclasses.replace(s, method="x").method)


# --- a real mesh at level 3 (CI): the regularised forward fit comes back from its angles ---

@pytest.fixture(scope="module")
def max_planck_fits(data_dir):
    """The Max Planck head fitted at level 3, plain and with the regularisation phase."""
    from fowljax.io import load_mesh
    from fowljax.sai import fit_sais

    mesh = load_mesh(data_dir / "meshes" / "libigl_decimated-max.obj")
    s = dataclasses.replace(load_settings().sai, dome_level=3, max_steps=400,
                            precision="float64")
    return {reg: fit_sais([("max", mesh)], s, regularise_steps=reg)[0] for reg in (0, 300)}


def surface_rms_percent(x, fitted, level):
    """RMS distance of x (aligned onto the fitted nodes) to the fitted simplex mesh's
    surface (cells fanned into triangles; trimesh's exact point-to-triangle), % of the
    fitted mesh's diagonal."""
    import trimesh

    from fowljax.core.dome import cell_triangles

    a = umeyama_aligned(x, fitted)
    mesh = trimesh.Trimesh(fitted, cell_triangles(simplex_mesh(level).cells), process=False)
    d = trimesh.proximity.closest_point(mesh, a)[1]
    return 100 * np.sqrt((d**2).mean()) / np.linalg.norm(np.ptp(fitted, axis=0))


def test_regularised_fit_of_a_real_mesh_is_rebuilt_from_angles_alone(max_planck_fits):
    # The target: <= 1 % of the diagonal. Measured: plain fit 6.2 % (node) / 3.3 % (surface),
    # regularised 0.56 % / 0.29 % (thesis iteration, 4000 steps).
    errors = {}
    for reg, fit in max_planck_fits.items():
        sol = inverse_map(fit.phi, 3, method="thesis", max_steps=4000)
        p = np.asarray(sol.positions)
        errors[reg] = (rms_percent(p, fit.positions), surface_rms_percent(p, fit.positions, 3))
    assert max(errors[300]) <= 1.0, errors
    assert errors[0][0] > 3 * errors[300][0], errors  # the regularisation is what does it
    dev = {reg: np.abs(fit.metric - 1 / 3).mean() for reg, fit in max_planck_fits.items()}
    assert dev[300] < 0.05 * dev[0], dev


def test_least_squares_from_the_thesis_result_polishes_it(max_planck_fits):
    # start="thesis": 10 least-squares steps from the thesis iteration's result. Measured
    # at level 4: bunny 3.75 % vs 6.27 % from the dome, Max Planck 1.35 % vs 1.48 %.
    fit = max_planck_fits[300]
    thesis = inverse_map(fit.phi, 3, method="thesis", max_steps=4000)
    sol = inverse_map(fit.phi, 3, method="least_squares", start="thesis", start_steps=4000)
    assert int(sol.result) in (RESULTS.successful, RESULTS.max_steps_reached)
    assert int(thesis.steps) < int(sol.steps) <= int(thesis.steps) + 10
    assert float(sol.phi_rms) < 0.9 * float(thesis.phi_rms)
    p, q = np.asarray(sol.positions), np.asarray(thesis.positions)
    assert rms_percent(p, fit.positions) <= min(1.0, 1.05 * rms_percent(q, fit.positions))
    with pytest.raises(ValueError, match="start"):
        inverse_map(fit.phi, 3, method="least_squares", start="sphere")


@pytest.mark.slow
def test_least_squares_rebuilds_the_regularised_real_fit(max_planck_fits):
    # Measured 0.34 % (node) / 0.18 % (surface) of the diagonal.
    fit = max_planck_fits[300]
    sol = inverse_map(fit.phi, 3, method="least_squares", max_steps=100)
    p = np.asarray(sol.positions)
    assert int(sol.result) in (RESULTS.successful, RESULTS.max_steps_reached)
    assert rms_percent(p, fit.positions) <= 1.0
    assert surface_rms_percent(p, fit.positions, 3) <= 1.0


@pytest.mark.slow
def test_sai_then_reconstruct_of_real_meshes_exits_0_within_one_percent(data_dir, tmp_path):
    """``fowljax sai`` then ``fowljax reconstruct`` as a user runs them (level 4, shipped
    settings) on the libigl bunny and a finch skull: both exit 0, and the rebuilt nodes lie
    within 1 % RMS of the fit (after the similarity the angles leave free; measured 0.5 %)."""
    from fowljax.cli import main
    from fowljax.io import load_mesh
    from fowljax.sai.reconstruct import read_sai

    meshes = {"libigl_bunny": data_dir / "meshes" / "libigl_bunny.off",
              "G.FortisA": data_dir / "finch-skulls" / "G.FortisA.stl"}
    out = tmp_path / "sai"
    assert main(["sai", *map(str, meshes.values()), "-o", str(out), "--no-pictures"]) == 0
    for name in meshes:
        rec = tmp_path / f"{name}.rec.ply"
        assert main(["reconstruct", str(out / f"{name}.sai.npz"), "-o", str(rec)]) == 0, name
        fitted = read_sai(out / f"{name}.sai.npz")["positions"]
        assert rms_percent(load_mesh(rec).vertices, fitted) <= 1.0, name


def test_the_least_squares_defaults_are_the_shipped_settings(monkeypatch):
    # The [inverse] keys of the least-squares solve equal the core's defaults, and a changed
    # key reaches the solve through sai.reconstruct (the solve itself is not run here).
    import importlib

    rec = importlib.import_module("fowljax.sai.reconstruct")  # the module, not the function

    keys = ("cg_steps", "metric_weight", "continuation", "adjoint_cg_steps")
    shipped = load_settings().inverse
    assert [getattr(shipped, k) for k in keys] == [getattr(LeastSquaresOptions(), k)
                                                   for k in keys]
    seen = {}

    def record(phi, level, metric, **kwargs):
        seen.update(kwargs)
        raise RuntimeError("recorded")

    monkeypatch.setattr(rec, "inverse_map", record)
    changed = dataclasses.replace(shipped, method="least_squares", cg_steps=7, continuation=3)
    with pytest.raises(RuntimeError, match="recorded"):
        rec.reconstruct(np.zeros(320), 2, settings=changed)
    assert seen["cg_steps"] == 7 and seen["continuation"] == 3
    assert seen["metric_weight"] == shipped.metric_weight
