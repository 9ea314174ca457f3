"""The Python API: mesh conversions, and docs/API.md run as written."""

import re
from pathlib import Path

import numpy as np
import pytest
import trimesh

import fowljax
from fowljax.data.mesh import Mesh

API_DOC = Path(__file__).resolve().parents[1] / "docs" / "API.md"


def test_as_mesh_takes_trimesh_arrays_and_meshes():
    box = trimesh.creation.box(extents=(2.0, 1.0, 0.5))
    for given in (box, (box.vertices, box.faces), [box.vertices.tolist(), box.faces.tolist()]):
        mesh = fowljax.as_mesh(given)
        np.testing.assert_array_equal(mesh.vertices, box.vertices)
        np.testing.assert_array_equal(mesh.triangles, box.faces)
    assert fowljax.as_mesh(mesh) is mesh
    back = mesh.to_trimesh()
    assert back.is_watertight and back.volume == pytest.approx(1.0)
    with pytest.raises(TypeError, match="not a mesh: str"):
        fowljax.as_mesh("skull.ply")
    with pytest.raises(ValueError, match="NaN|finite"):
        fowljax.as_mesh((np.full((3, 3), np.nan), [[0, 1, 2]]))


def test_the_api_is_exported_and_import_is_light():
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-c", "import sys, fowljax; "
                          "print('jax' in sys.modules, sorted(fowljax.__all__))"],
                         capture_output=True, text=True, check=True).stdout
    assert out.startswith("False")
    for name in ("fit_sai", "fit_sais", "match", "interpolate", "reconstruct", "profile",
                 "as_mesh", "load_views", "align", "merge"):
        assert name in out and callable(getattr(fowljax, name))
    with pytest.raises(AttributeError, match="no attribute 'fit'"):
        fowljax.fit  # noqa: B018


def test_calls_work_in_float64_and_leave_the_process_in_float32(data_dir):
    """In a process in JAX's default 32-bit mode, ``profile`` computes in float64 and the
    mode is 32-bit again afterwards; ``reconstruct`` under ``jax.grad``, which cannot switch
    the mode for its duration, says it needs 64-bit mode."""
    import subprocess
    import sys

    script = f"""
import jax, fowljax
prof = fowljax.profile(fowljax.load_mesh(r"{data_dir / 'finch-skulls' / 'G.FortisA.stl'}"))
print(prof.ok, prof.curvatures.dtype, prof.fit_rms < 0.05, jax.config.jax_enable_x64)
sphere = fowljax.SAI.sphere(1)
def loss(phi):
    rec = fowljax.reconstruct(fowljax.SAI(phi, 1, 1.0, None), method="least_squares")
    return rec.positions.sum()
try:
    jax.grad(loss)(jax.numpy.asarray(sphere.phi, "float32"))
except ValueError as error:
    print("64-bit" in str(error), sphere.phi.dtype, jax.config.jax_enable_x64)
"""
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.split() == ["True", "float64", "True", "False", "True", "float64",
                                  "False"]


def test_fit_sais_checks_its_names():
    box = trimesh.creation.box()
    with pytest.raises(ValueError, match="2 names for 1 meshes"):
        fowljax.fit_sais([box], names=["a", "b"])


@pytest.mark.slow
def test_the_api_document_runs_as_written(data_dir, capsys, tmp_path, monkeypatch):
    """Every ``python`` block of docs/API.md, in order, in one namespace (the blocks assert
    what they print: a moved copy's match, the reconstruction, the profile)."""
    monkeypatch.chdir(tmp_path)
    blocks = re.findall(r"```python\n(.*?)```", API_DOC.read_text(), flags=re.S)
    assert len(blocks) >= 3
    namespace = {}
    for block in blocks:
        exec(compile(block, str(API_DOC), "exec"), namespace)
    assert isinstance(namespace["skull"], Mesh)
    assert fowljax.load_mesh(tmp_path / "G.FortisA.rec.ply").n_vertices == 1280
    assert "converged (1280,)" in capsys.readouterr().out


@pytest.mark.slow
def test_grad_through_reconstruct_matches_central_differences():
    """``jax.grad`` of a loss on the nodes ``fowljax.reconstruct`` rebuilds from a level-2
    SAI, by the implicit adjoint of the least-squares solve, against central differences
    along a random direction. The loss depends on the nodes' orientation, which the solve's
    rotation gauge fixes. The shape is a lopsided ellipsoid: on a mirror-symmetric one the
    bounding box that sets the size has tied extreme nodes, where it has no derivative."""
    import dataclasses

    import jax
    import jax.numpy as jnp

    from fowljax.core.dome import simplex_mesh
    from fowljax.core.simplex import simplex_angles

    dome, rng = simplex_mesh(2), np.random.default_rng(0)
    s = dome.sphere
    a, b, c = rng.normal(size=(3, 3))
    shape = s * (1.0 + 0.1 * (s @ a) + 0.08 * (s @ b) * (s @ c))[:, None] * [1.3, 1.0, 0.8]
    phi = simplex_angles(jnp.asarray(shape), jnp.asarray(dome.neighbours)).phi
    settings = fowljax.load_settings()
    settings = dataclasses.replace(settings, inverse=dataclasses.replace(
        settings.inverse, method="least_squares", start="dome", tolerance=1e-12))
    weights, axis = rng.uniform(0.5, 1.5, dome.n_nodes), np.array([0.6, -0.3, 0.74])

    @jax.jit
    def loss(phi):
        p = fowljax.reconstruct(fowljax.SAI(phi, 2, 1.0, None), settings=settings).positions
        return jnp.sum(weights * (p @ axis) ** 2) + jnp.sum(p[:, 0] * p[:, 1])

    direction = rng.normal(size=dome.n_nodes)
    g = jax.grad(loss)(phi)
    assert np.isfinite(np.asarray(g)).all()
    eps = 1e-5
    fd = (loss(phi + eps * direction) - loss(phi - eps * direction)) / (2 * eps)
    assert float(g @ direction) == pytest.approx(float(fd), rel=1e-4)


@pytest.mark.slow
def test_the_top_level_alone_on_a_finch_skull_read_by_trimesh(data_dir):
    """Nothing but ``fowljax`` itself (no submodule) on a ``trimesh.Trimesh`` of a real finch
    skull: the mesh as trimesh has it, an SAI whose match with itself is exact, its shape
    rebuilt from the angles (scipy's Procrustes to the fitted nodes), and the profile."""
    from scipy.spatial import procrustes

    tri = trimesh.load(data_dir / "finch-skulls" / "G.FortisA.stl")
    mesh = fowljax.as_mesh(tri)
    np.testing.assert_array_equal(mesh.vertices, tri.vertices)
    np.testing.assert_array_equal(mesh.triangles, tri.faces)
    fit = fowljax.fit_sai(tri, level=2)
    assert fit.status == "converged" and fit.phi.shape == (320,)
    same = fowljax.match(fit, fit)
    assert same.distance < 1e-9 and not same.mirrored
    np.testing.assert_allclose(same.rotation, np.eye(3), atol=1e-9)
    rec = fowljax.reconstruct(fit)
    assert rec.converged and procrustes(fit.positions, rec.positions)[2] < 5e-3
    prof = fowljax.profile(tri)
    assert prof.ok and prof.heights.shape == (100,) and np.isfinite(prof.curvatures).all()
