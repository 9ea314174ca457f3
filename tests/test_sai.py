"""The SAI stage: batched fits with per-specimen results, SAI files, and the sai command."""

import dataclasses
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh
from helpers import surface_distances

from fowljax.cli import main
from fowljax.config import load_settings
from fowljax.core.results import RESULTS
from fowljax.core.deform import Stop, deform, fit_forces, stack_models
from fowljax.core.dome import simplex_mesh
from fowljax.io import load_mesh
from fowljax.io.saifile import SaiFileError, load_sai
from fowljax.data.mesh import Mesh
from fowljax.sai import angle_colors, fit_sais, write_sai_outputs

# Short settings: a level-3 dome, a short regularisation phase, float64.
FAST = dataclasses.replace(load_settings().sai, dome_level=3, max_steps=300, regularise_steps=300,
                          precision="float64")


@pytest.fixture(scope="module")
def finches(data_dir):
    names = ["G.FortisA", "T.BicolorA", "C.flaveolaA"]
    return [(n, load_mesh(data_dir / "finch-skulls" / f"{n}.stl")) for n in names]


def test_batch_of_different_sizes_fits_every_specimen(finches):
    fits = fit_sais(finches, FAST)
    assert [f.name for f in fits] == [n for n, _ in finches]
    for (name, mesh), fit in zip(finches, fits):
        assert fit.ok and fit.positions.shape == (1280, 3) and np.isfinite(fit.positions).all()
        d = surface_distances(mesh.vertices, mesh.triangles, fit.positions)
        assert d.mean() / fit.scale < 0.005, name
        # The SAI's frame: a rotation to the principal axes, the diagonal measured in it.
        axes = fit.frame.axes
        np.testing.assert_allclose(axes @ axes.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(axes) == pytest.approx(1.0)
        local = (mesh.vertices - fit.frame.centre) @ axes.T
        assert fit.scale == pytest.approx(np.linalg.norm(np.ptp(local, axis=0)))
        assert np.all(np.diff(fit.frame.spread) <= 0)  # largest first


def test_batch_equals_one_at_a_time(finches):
    # The same SAI alone and in a batch in another order, with the model's vertices and
    # faces permuted: per-specimen arithmetic does not depend on the padding or the order.
    _, mesh = finches[1]
    rng = np.random.default_rng(8)
    perm = rng.permutation(mesh.n_vertices)
    permuted = Mesh(mesh.vertices[perm],
                    np.argsort(perm)[mesh.triangles][rng.permutation(mesh.n_triangles)])
    alone = fit_sais(finches[1:2], FAST)[0]
    batch = fit_sais([finches[2], ("permuted", permuted), finches[0], finches[1]], FAST)
    for fit in batch[1], batch[3]:
        assert np.abs(fit.phi - alone.phi).max() <= 1e-6, fit.name
        np.testing.assert_allclose(fit.positions, alone.positions, rtol=0,
                                   atol=1e-9 * alone.scale)
        assert fit.steps == alone.steps


def test_chunked_batch_equals_one_vmap_over_all(finches):
    """``batch_chunk`` changes how the batch runs (vmap per chunk under lax.map, the last
    chunk short), not the fit: 5 specimens in chunks of 2 (2 + 2 + 1) against one vmap
    over all 5, float64, with the regularisation phase."""
    five = finches + [(f"{n} again", m) for n, m in finches[:2]]
    short = dataclasses.replace(FAST, dome_level=2, max_steps=150, regularise_steps=50)
    whole_run = fit_sais(five, dataclasses.replace(short, batch_chunk=0))
    chunked = fit_sais(five, dataclasses.replace(short, batch_chunk=2))
    assert chunked[0].params["batch_chunk"] == 2 and whole_run[0].params["batch_chunk"] == 0
    for whole, part in zip(whole_run, chunked):
        assert part.name == whole.name and part.steps == whole.steps
        assert part.result == whole.result
        np.testing.assert_allclose(part.positions, whole.positions, rtol=0,
                                   atol=1e-4 * whole.scale, err_msg=whole.name)
        np.testing.assert_allclose(part.error_mean, whole.error_mean, rtol=1e-6, atol=0)


def test_a_degenerate_specimen_is_named_and_the_others_are_kept(finches):
    _, mesh = finches[0]
    point = Mesh(np.zeros_like(mesh.vertices), mesh.triangles)  # every vertex at one point
    fits = fit_sais([finches[1], ("point", point), finches[2]], FAST)
    assert fits[1].name == "point" and fits[1].result == RESULTS.degenerate_input
    assert not fits[1].ok and fits[0].ok and fits[2].ok


def test_a_nan_in_one_specimen_of_a_batch_stays_in_that_specimen(finches):
    batch, _ = stack_models([(m.vertices, m.triangles) for _, m in finches])
    points = batch.points.copy()
    points[1] = np.nan  # poison the second model after the host checks
    batch = batch._replace(points=points)
    dome = simplex_mesh(2)
    forces = fit_forces(FAST)
    run = jax.jit(jax.vmap(lambda m: deform(
        m, jnp.asarray(dome.sphere), jnp.asarray(dome.neighbours), forces,
        damping=FAST.damping, stop=Stop(50, FAST.stop_error, FAST.stall_tolerance))))
    sol = run(batch)
    assert [RESULTS(int(r)) for r in sol.result] == [
        RESULTS.max_steps_reached, RESULTS.nonfinite, RESULTS.max_steps_reached]
    assert np.isfinite(np.asarray(sol.positions[0])).all()
    assert np.isfinite(np.asarray(sol.positions[2])).all()


def test_sai_files_round_trip(finches, tmp_path):
    fit = fit_sais(finches[:1], FAST)[0]
    paths = write_sai_outputs(fit, tmp_path)
    assert [p.name for p in paths] == ["G.FortisA.sai.npz", "G.FortisA.fit.ply",
                                       "G.FortisA.sai.ply", "G.FortisA.sai.png"]
    sai = load_sai(paths[0])
    np.testing.assert_array_equal(sai["phi"], fit.phi)
    assert int(sai["level"]) == 3 and sai["neighbours"].shape == (1280, 3)
    assert sai["params"]["dome_level"] == 3 and sai["params"]["method"] == "both"
    fitted = trimesh.load(paths[1], process=False)
    np.testing.assert_allclose(fitted.vertices, fit.positions)
    assert fitted.is_watertight  # the dual cells close up
    sphere = trimesh.load(paths[2], process=False)
    np.testing.assert_allclose(np.linalg.norm(sphere.vertices, axis=1), 1.0, atol=1e-12)
    assert paths[3].read_bytes()[:4] == b"\x89PNG"


def test_bad_sai_files(tmp_path):
    with pytest.raises(SaiFileError, match="not found"):
        load_sai(tmp_path / "x.sai.npz")
    (tmp_path / "bad.sai.npz").write_bytes(b"garbage")
    with pytest.raises(SaiFileError, match="bad.sai.npz"):
        load_sai(tmp_path / "bad.sai.npz")
    np.savez(tmp_path / "short.sai.npz", phi=np.zeros(3))
    with pytest.raises(SaiFileError, match="lacks"):
        load_sai(tmp_path / "short.sai.npz")


def test_angle_colours_red_convex_blue_concave():
    c = angle_colors(np.array([-1.0, 0.0, 1.0]), limit=1.0)
    assert c[0, 2] > c[0, 0] and tuple(c[1]) == (255, 255, 255) and c[2, 0] > c[2, 2]


def test_sai_command(data_dir, tmp_path, capsys):
    mesh = data_dir / "finch-skulls" / "G.FortisA.stl"
    bad = tmp_path / "bad.stl"
    bad.write_bytes(b"")
    code = main(["sai", str(mesh), str(bad), "-o", str(tmp_path / "out"), "--level", "2",
                 "--method", "fast"])
    captured = capsys.readouterr()
    assert code == 1 and "bad.stl" in captured.err
    assert "G.FortisA" in captured.out
    assert (tmp_path / "out" / "G.FortisA.sai.npz").is_file()
    assert load_sai(tmp_path / "out" / "G.FortisA.sai.npz")["params"]["method"] == "fast"
    # The SAI matched with itself, the matcher's settings from a config file.
    import json

    sai = str(tmp_path / "out" / "G.FortisA.sai.npz")
    config = _config(tmp_path, "[compare]\nmatch_refine_steps = 0\n")
    assert main(["match", sai, sai, "--json", "--config", config, "--progress", "quiet"]) == 0
    assert json.loads(capsys.readouterr().out)["distance"] < 1e-9


def _config(tmp_path, text):
    path = tmp_path / "c.toml"
    path.write_text(text)
    return str(path)


def test_sai_exit_codes_say_whether_the_fits_converged(data_dir, tmp_path, capsys):
    # 0: every fit met its stop rule; 3: written, but a fit stopped at its step limit
    # (flagged on stderr and in sai.csv's status column).
    import csv

    mesh = str(data_dir / "finch-skulls" / "G.FortisA.stl")
    for steps, code, status in ((1000, 0, "converged"), (20, 3, "not converged")):
        out = tmp_path / f"out{steps}"
        config = _config(tmp_path, f"[sai]\nmax_steps = {steps}\nregularise_steps = 10\n")
        assert main(["sai", mesh, "-o", str(out), "--level", "2", "--no-pictures",
                     "--config", config]) == code
        err = capsys.readouterr().err
        assert ("flagged" in err) == (code == 3)
        with (out / "sai.csv").open() as fh:
            (row,) = list(csv.DictReader(fh))
        assert row["name"] == "G.FortisA" and row["status"] == status
        assert (out / "G.FortisA.sai.npz").is_file() and not (out / "G.FortisA.sai.png").exists()


def test_sai_files_with_a_bad_scale_or_frame_are_refused(finches, tmp_path, capsys):
    from fowljax.io.saifile import save_sai
    from fowljax.sai.reconstruct import read_sai

    fit = fit_sais(finches[:1], dataclasses.replace(FAST, dome_level=2, max_steps=50,
                                                    regularise_steps=0))[0]
    good = write_sai_outputs(fit, tmp_path, picture=False)[0]
    sai = load_sai(good)
    params = sai.pop("params")
    for scale in (np.nan, 0.0, -1.0):
        path = tmp_path / f"scale{scale}.sai.npz"
        save_sai(path, {**sai, "scale": scale}, params)
        with pytest.raises(SaiFileError, match="scale"):
            read_sai(path)
        out = tmp_path / f"scale{scale}.ply"
        assert main(["reconstruct", str(path), "-o", str(out)]) == 1 and not out.exists()
        assert "scale" in capsys.readouterr().err
    path = tmp_path / "frame.sai.npz"
    save_sai(path, {**sai, "frame_axes": np.diag([1.0, 1.0, -1.0])}, params)
    with pytest.raises(SaiFileError, match="rotation"):
        read_sai(path)


@pytest.mark.slow
def test_the_25_finch_skulls_of_the_five_species_cohort(data_dir):
    species = ("C.flaveola", "E.campestris", "G.Fortis", "L.violacea", "T.Bicolor")
    paths = [p for s in species for p in sorted((data_dir / "finch-skulls").glob(f"{s}?.stl"))]
    assert len(paths) == 25
    meshes = [(p.stem, load_mesh(p)) for p in paths]
    # the thesis's fit: 5120 nodes, 1000 steps, without the regularisation phase
    # beyond it (tests/test_deform.py and tests/test_inverse.py cover that phase)
    fits = fit_sais(meshes, load_settings().sai, regularise_steps=0)
    for (name, mesh), fit in zip(meshes, fits):
        assert fit.ok and np.isfinite(fit.positions).all() and fit.steps > 0, name
        d = surface_distances(mesh.vertices, mesh.triangles, fit.positions)
        assert d.mean() / fit.scale <= 0.003, (name, d.mean() / fit.scale)


def test_specimen_axis_shards_across_two_devices(data_dir, tmp_path):
    """With two (host) devices the batch is sharded; results equal the one-device run."""
    script = tmp_path / "sharded.py"
    script.write_text(f"""
import dataclasses, jax, numpy as np
jax.config.update("jax_enable_x64", True)
from fowljax.config import load_settings
from fowljax.io import load_mesh
from fowljax.sai import fit_sais
assert len(jax.devices()) == 2, jax.devices()
names = ["G.FortisA", "T.BicolorA", "C.flaveolaA"]
meshes = [(n, load_mesh({str(data_dir)!r} + "/finch-skulls/" + n + ".stl")) for n in names]
sai = dataclasses.replace(load_settings().sai, dome_level=2, max_steps=100, precision="float64")
fits = fit_sais(meshes, sai)
assert fits[0].params["devices"] == 2
np.save({str(tmp_path / "sharded.npy")!r}, np.stack([f.positions for f in fits]))
""")
    env = {**os.environ, "JAX_PLATFORMS": "cpu",
           "XLA_FLAGS": "--xla_force_host_platform_device_count=2"}
    result = subprocess.run([sys.executable, str(script)], env=env, capture_output=True,
                            text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-2000:]
    names = ["G.FortisA", "T.BicolorA", "C.flaveolaA"]
    meshes = [(n, load_mesh(data_dir / "finch-skulls" / f"{n}.stl")) for n in names]
    sai = dataclasses.replace(load_settings().sai, dome_level=2, max_steps=100,
                              precision="float64")
    single = np.stack([f.positions for f in fit_sais(meshes, sai)])
    sharded = np.load(tmp_path / "sharded.npy")
    np.testing.assert_allclose(sharded, single, atol=1e-6 * np.abs(single).max())


def test_the_method_follows_the_settings_unless_given():
    from fowljax.sai import settings_method

    sai = load_settings().sai
    assert settings_method(sai) == "both"  # configs/thesis.toml: fast search, gamma 0.2
    assert settings_method(dataclasses.replace(sai, search="exact", gamma=0.0)) == "thesis"
    assert settings_method(dataclasses.replace(sai, search="fast", gamma=0.0)) == "fast"
    assert settings_method(dataclasses.replace(sai, search="exact")) == "spring"


def _icosphere(subdivisions, radius):
    s = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    return np.asarray(s.vertices), np.asarray(s.faces)


def test_fit_coverage_of_a_sphere_inside_a_sphere_is_the_gap():
    from fowljax.sai import fit_coverage

    # Model: a sphere of radius 2; fit: a sphere of radius 1 inside it. Every model point x
    # (|x| between the model's face-plane inradius and 2) is |x| - 1 or a little more from
    # the fit (a polyhedron between its own inradius and 1): closed-form bounds.
    mv, mf = _icosphere(5, 2.0)
    fv, ff = _icosphere(3, 1.0)

    def inradius(v, f):
        n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
        return np.abs((n * v[f[:, 0]]).sum(1) / np.linalg.norm(n, axis=1)).min()

    low, high = inradius(mv, mf) - 1.0, 2.0 - inradius(fv, ff)
    cov = fit_coverage(fv, ff, mv, mf, n_samples=4000)
    diag = np.linalg.norm(np.ptp(mv, axis=0))
    assert cov.scale == pytest.approx(diag)
    for x in (cov.coverage_mean, cov.coverage_p95, cov.coverage_max, cov.forward_mean):
        assert low / diag <= x <= high / diag
    assert high - low < 0.02  # the bounds are tight: the measure is the gap, 1, to 2 %
    np.testing.assert_allclose(cov.fit_extent, np.ptp(fv, axis=0))
    np.testing.assert_allclose(cov.model_extent, np.ptp(mv, axis=0))
    # A fit equal to the model covers it exactly.
    same = fit_coverage(mv, mf, mv, mf, n_samples=2000)
    assert same.coverage_max < 1e-9 and same.forward_mean < 1e-9
    with pytest.raises(ValueError, match="no extent"):
        fit_coverage(fv, ff, np.zeros_like(mv), mf)
    with pytest.raises(ValueError, match="non-finite"):
        fit_coverage(np.full_like(fv, np.nan), ff, mv, mf)


def test_fit_coverage_finds_a_missed_protrusion():
    from fowljax.sai import fit_coverage

    # A unit sphere with a spike to (3, 0, 0): a fit of the sphere alone misses the spike,
    # whose tip is 2 from the fit; the forward measure (fit -> model) does not see it.
    sv, sf = _icosphere(3, 1.0)
    spike = trimesh.creation.cone(radius=0.2, height=2.5,
                                  transform=trimesh.transformations.rotation_matrix(
                                      np.pi / 2, [0, 1, 0], [0, 0, 0]))
    spike.apply_translation([0.5, 0, 0])
    model = trimesh.util.concatenate([trimesh.Trimesh(sv, sf), spike])
    cov = fit_coverage(sv, sf, model.vertices, model.faces, n_samples=20000)
    diag = np.linalg.norm(np.ptp(model.vertices, axis=0))
    assert cov.forward_mean < 1e-9
    assert cov.coverage_max * diag == pytest.approx(2.0, abs=0.15)  # samples near the tip
    assert cov.coverage_p95 < 0.5 * cov.coverage_max
    assert cov.model_extent[0] == pytest.approx(4.0, abs=0.02)
    assert cov.fit_extent[0] == pytest.approx(2.0, abs=0.02)


def test_surface_samples_are_uniform_by_area_and_on_the_faces():
    from fowljax.data.mesh import surface_samples

    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [3, 0, 1], [0, 1, 1.0]])
    f = np.array([[0, 1, 2], [3, 4, 5]])  # areas 1/2 and 3/2, in the planes z = 0 and z = 1
    p = surface_samples(v, f, 20000, seed=3)
    upper = p[:, 2] > 0.5
    assert upper.mean() == pytest.approx(0.75, abs=4 * np.sqrt(0.75 * 0.25 / 20000))
    lo, hi = p[~upper], p[upper]
    assert (lo[:, :2] >= 0).all() and (lo[:, 0] + lo[:, 1] <= 1 + 1e-12).all()
    assert (hi[:, :2] >= 0).all() and (hi[:, 0] / 3 + hi[:, 1] <= 1 + 1e-12).all()
    np.testing.assert_array_equal(p, surface_samples(v, f, 20000, seed=3))
    with pytest.raises(ValueError, match="n_samples"):
        surface_samples(v, f, 0)


def test_reverse_force_batch_equals_one_at_a_time_and_covers_better(finches):
    from fowljax.core.dome import cell_triangles
    from fowljax.sai import fit_coverage

    # The fit phase only: the regularisation phase amplifies round-off (padding changes XLA's
    # order of evaluation) to visibly different, equally good meshes.
    plain = dataclasses.replace(FAST, regularise_steps=0)
    rev = dataclasses.replace(plain, reverse_samples=2048, reverse_weight=1.0)
    batch = fit_sais(finches, rev)
    alone = fit_sais(finches[1:2], rev)[0]
    assert batch[0].params["reverse_samples"] == 2048
    np.testing.assert_allclose(batch[1].positions, alone.positions, rtol=0,
                               atol=1e-4 * alone.scale)
    tri = cell_triangles(simplex_mesh(3).cells)
    for (name, mesh), fit, ref in zip(finches, batch, fit_sais(finches, plain)):
        assert fit.ok and np.isfinite(fit.positions).all(), name
        c = fit_coverage(fit.positions, tri, mesh.vertices, mesh.triangles, n_samples=5000)
        c0 = fit_coverage(ref.positions, tri, mesh.vertices, mesh.triangles, n_samples=5000)
        assert c.forward_mean < 0.005, name
        # Measured: mean 0.47-0.51x, 95th percentile 0.20-0.61x the thesis force's.
        assert c.coverage_mean < 0.7 * c0.coverage_mean, (name, c.coverage_mean, c0.coverage_mean)
        assert c.coverage_p95 < 0.8 * c0.coverage_p95, (name, c.coverage_p95, c0.coverage_p95)
