"""The z-buffer mesh pictures against closed forms: silhouette areas, depth order, view axes."""

import numpy as np
import pytest
import trimesh

from fowljax.data.mesh import Mesh
from fowljax.plot import render_mesh, view_axes


def _box(extents, centre=(0.0, 0.0, 0.0)):
    box = trimesh.creation.box(extents=extents)
    return Mesh(box.vertices + np.asarray(centre), box.faces)


@pytest.mark.parametrize("view", ["lateral", "oblique", (-40.0, 130.0)])
def test_a_sphere_covers_its_disc(view):
    """The silhouette of a fine sphere is a disc of diameter ``zoom`` times the picture."""
    sphere = trimesh.creation.icosphere(5)
    img = render_mesh(Mesh(sphere.vertices, sphere.faces), view, size=240, zoom=0.8)
    covered = img[..., 3].astype(float).sum() / 255 / 240**2
    assert covered == pytest.approx(np.pi / 4 * 0.8**2, rel=5e-3)


def test_view_axes_are_a_rotation_with_matplotlibs_conventions():
    for view in [(0.0, -90.0), (25.0, -60.0), (90.0, -90.0), (-30.0, 200.0)]:
        axes = view_axes(view)
        np.testing.assert_allclose(axes @ axes.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(axes) == pytest.approx(1.0)
    # Lateral: x to the right, z up, the viewer on -y; frontal: the viewer on +x.
    np.testing.assert_allclose(view_axes("lateral"), [[1, 0, 0], [0, 0, 1], [0, -1, 0]],
                               atol=1e-12)
    np.testing.assert_allclose(view_axes("frontal")[2], [1, 0, 0], atol=1e-12)


def test_a_box_seen_from_the_side_has_its_proportions_and_sides():
    """A 4 x 1 x 1 box, lateral: the outline is 4:1 wide, and the faces at x > 0 (coloured
    red) fill the right half."""
    mesh = _box((4.0, 1.0, 1.0))
    centroids = mesh.vertices[mesh.triangles].mean(axis=1)
    colors = np.where(centroids[:, :1] > 1.9, [[1.0, 0.0, 0.0]], [[0.0, 0.0, 1.0]])
    img = render_mesh(mesh, "lateral", size=400, face_colors=colors, zoom=1.0)
    rows, cols = np.nonzero(img[..., 3])
    assert np.ptp(cols) + 1 == pytest.approx(400, abs=1)
    assert np.ptp(rows) + 1 == pytest.approx(100, abs=2)
    red = np.nonzero((img[..., 0] > 0) & (img[..., 3] > 0))[1]
    assert red.size == 0                      # the x = 2 end faces away from a lateral view
    img = render_mesh(mesh, (0.0, -60.0), size=400, face_colors=colors)
    red = np.nonzero((img[..., 0] > 0) & (img[..., 2] == 0) & (img[..., 3] > 0))[1]
    assert red.size > 0 and red.min() > 200   # now the end cap shows, on the right


def test_the_nearer_face_wins_whatever_the_order():
    """Two unit squares, one in front of the other (dorsal view, z toward the viewer): the
    overlap shows the upper one's colour, for either face order; a degenerate triangle
    draws nothing."""
    square = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], dtype=float)
    v = np.vstack([np.c_[square, np.zeros(4)], np.c_[square + 0.5, np.ones(4)],
                   [[0.0, 0.0, 2.0], [0.0, 0.0, 2.0], [1.0, 1.0, 2.0]]])
    f = np.array([[0, 1, 2], [0, 2, 3], [4, 5, 6], [4, 6, 7], [8, 9, 10]])
    colors = np.array([[1.0, 0, 0], [1.0, 0, 0], [0, 0, 1.0], [0, 0, 1.0], [0, 1.0, 0]])
    pictures = []
    for order in (np.arange(5), np.array([4, 2, 3, 0, 1])):
        img = render_mesh(Mesh(v, f[order]), "dorsal", size=150, face_colors=colors[order],
                          light=(0.0, 0.0, 1.0), zoom=1.0)
        pictures.append(img)
        top = img[..., 2] > 0
        assert img[..., 1].max() == 0                        # the degenerate face
        # The upper square covers a third of each side of the picture's 1.5-unit outline.
        assert top.sum() / 150**2 == pytest.approx(4 / 9, abs=0.02)
        assert (img[..., 0] > 0).sum() / 150**2 == pytest.approx(4 / 9 - 1 / 9, abs=0.02)
    np.testing.assert_array_equal(*pictures)


def test_pictures_leave_the_callers_matplotlib_alone(tmp_path):
    """Under a caller's backend (here pdf), the cluster stage's figures, a dendrogram and a
    mesh picture are drawn without switching it and without importing pyplot."""
    import os
    import subprocess
    import sys

    script = f"""
import sys
import numpy as np
import matplotlib
from fowljax.section.cluster import ClusterOptions, cluster_features, write_cluster_outputs
from fowljax.core.dome import simplex_mesh
from fowljax.sai.reconstruct import save_reconstruction
from fowljax.section.trees import plot_dendrogram
x = np.random.default_rng(0).normal(size=(8, 5))
r = cluster_features([f"s{{i}}" for i in range(8)], x, groups=list("aabbccdd"),
                     options=ClusterOptions(n_components=3, linkage="centroid",
                                            bootstrap_replicates=0, jacobi_tolerance=1e-12,
                                            jacobi_max_steps=50, seed=0,
                                            bootstrap_solver="jacobi"))
write_cluster_outputs(r, r"{tmp_path}", figures=True)
plot_dendrogram(r.tree, groups=r.groups)
save_reconstruction(simplex_mesh(2).sphere, 2, r"{tmp_path / 'rec.ply'}",
                    picture=r"{tmp_path / 'rec.png'}", title="dome")
print(matplotlib.get_backend(), "matplotlib.pyplot" in sys.modules)
"""
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                         env={**os.environ, "MPLBACKEND": "pdf"})
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.split() == ["pdf", "False"]
    for name in ("dendrogram.png", "eigenvectors.png", "scatter.png", "rec.png"):
        assert (tmp_path / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", name
