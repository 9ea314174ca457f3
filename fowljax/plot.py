"""Pictures of meshes for documents and reports (host side, matplotlib, no screen needed)."""

from __future__ import annotations

import numpy as np

from .mesh import Mesh

__all__ = ["VIEWS", "draw_mesh"]

# (elevation, azimuth) in degrees for matplotlib's 3D axes, canonical skull frame
# (x toward the beak, z dorsal).
VIEWS = {"lateral": (0.0, -90.0), "dorsal": (90.0, -90.0), "frontal": (0.0, 0.0),
         "oblique": (25.0, -60.0)}


def draw_mesh(ax, mesh: Mesh, view: str = "lateral", *, color=(0.85, 0.80, 0.70),
              face_colors: np.ndarray | None = None, light=(0.3, -0.6, 0.75),
              title: str | None = None, zoom: float = 1.5) -> None:
    """Draw ``mesh`` on a matplotlib 3D axis with orthographic projection, flat shading
    (Lambert, light direction ``light`` in the mesh frame) and equal axis scales. Faces take
    ``color`` or, if given, ``face_colors`` (F, 3) RGB in [0, 1]."""
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    v, f = mesh.vertices, mesh.triangles
    tri = v[f]
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-300)
    direction = np.asarray(light, dtype=float) / np.linalg.norm(light)
    shade = np.clip(normal @ direction, 0.0, 1.0)
    base = np.asarray(color)[None, :] if face_colors is None else np.asarray(face_colors)
    colors = np.clip((0.35 + 0.65 * shade[:, None]) * base, 0.0, 1.0)
    ax.add_collection3d(Poly3DCollection(tri, facecolors=colors, edgecolor="none"))
    lo, hi = v.min(axis=0), v.max(axis=0)
    centre, half = (lo + hi) / 2.0, (hi - lo).max() / 2.0
    ax.set_xlim(centre[0] - half, centre[0] + half)
    ax.set_ylim(centre[1] - half, centre[1] + half)
    ax.set_zlim(centre[2] - half, centre[2] + half)
    ax.set_box_aspect((1, 1, 1), zoom=zoom)
    ax.set_proj_type("ortho")
    ax.view_init(*VIEWS[view])
    ax.set_axis_off()
    if title:
        ax.set_title(title, fontsize=9)
