"""Pictures of meshes for documents and reports (host side, NumPy, no screen needed).

:func:`render_mesh` rasterises a mesh with a z-buffer (orthographic, flat Lambert shading)
into an RGBA array; :func:`draw_mesh` shows that image on a plain matplotlib axis. Drawing a
few thousand triangles this way takes milliseconds, where matplotlib's 3D axes sort and fill
every polygon through Agg.
"""

from __future__ import annotations

import numpy as np

from .data.mesh import Mesh

__all__ = ["VIEWS", "draw_mesh", "face_map", "render_mesh", "view_axes"]

# (elevation, azimuth) in degrees, as matplotlib's view_init, canonical skull frame
# (x toward the beak, z dorsal).
VIEWS = {"lateral": (0.0, -90.0), "dorsal": (90.0, -90.0), "frontal": (0.0, 0.0),
         "oblique": (25.0, -60.0)}

# Face rows rasterised at once (bounds the memory of the rasteriser).
_CHUNK_ROWS = 1 << 18


def view_axes(view: str | tuple[float, float]) -> np.ndarray:
    """(3, 3) rows: the screen's right and up directions and the direction toward the viewer
    for a camera at ``(elevation, azimuth)`` degrees (or a name in :data:`VIEWS`)."""
    elev, azim = np.radians(VIEWS[view] if isinstance(view, str) else view)
    ce, se, ca, sa = np.cos(elev), np.sin(elev), np.cos(azim), np.sin(azim)
    return np.array([[-sa, ca, 0.0], [-se * ca, -se * sa, ce], [ce * ca, ce * sa, se]])


def face_map(mesh: Mesh, view: str | tuple[float, float] = "lateral", *, size: int = 320,
             zoom: float = 0.95, supersample: int = 1) -> np.ndarray:
    """(n * n,) index of the face :func:`render_mesh` shows at each pixel (-1: none), n =
    ``size`` x ``supersample``, rows from the top; depends on the geometry alone, so a
    caller drawing one mesh in many colourings computes it once."""
    v = np.asarray(mesh.vertices, dtype=np.float64)
    f = np.asarray(mesh.triangles, dtype=np.int64)
    n = size * supersample
    screen = v @ view_axes(view).T                        # right, up, toward the viewer
    lo, hi = screen[:, :2].min(axis=0), screen[:, :2].max(axis=0)
    screen[:, :2] -= (lo + hi) / 2.0
    half = max(float((hi - lo).max()) / 2.0, 1e-300) / zoom
    px = (screen[:, 0] / half + 1.0) * n / 2.0            # pixel coordinates, y downward
    py = (1.0 - screen[:, 1] / half) * n / 2.0
    return _visible_faces(px[f], py[f], screen[f, 2], n)


def render_mesh(mesh: Mesh, view: str | tuple[float, float] = "lateral", *, size: int = 320,
                color=(0.85, 0.80, 0.70), face_colors: np.ndarray | None = None,
                light=(0.3, -0.6, 0.75), zoom: float = 0.95, supersample: int = 1,
                faces_seen: np.ndarray | None = None) -> np.ndarray:
    """(size, size, 4) uint8 RGBA picture of ``mesh`` seen from ``view``: orthographic, the
    outline's larger side filling ``zoom`` of the picture, each pixel the nearest face's
    colour (``color``, or ``face_colors`` (F, 3) RGB in [0, 1]) times a Lambert shade
    0.35 + 0.65 max(0, n . light) (light in the mesh frame); transparent where no face is.
    Rendered at ``supersample`` times the size and averaged down (anti-aliasing).
    ``faces_seen``: the mesh's :func:`face_map` for this view, size, zoom and supersample
    where the caller has it."""
    v = np.asarray(mesh.vertices, dtype=np.float64)
    f = np.asarray(mesh.triangles, dtype=np.int64)
    tri = v[f]
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-300)
    direction = np.asarray(light, dtype=float) / np.linalg.norm(light)
    shade = np.clip(normal @ direction, 0.0, 1.0)
    base = np.asarray(color)[None, :] if face_colors is None else np.asarray(face_colors)
    rgb = np.clip((0.35 + 0.65 * shade[:, None]) * base, 0.0, 1.0)

    face = (face_map(mesh, view, size=size, zoom=zoom, supersample=supersample)
            if faces_seen is None else faces_seen)
    colors = np.zeros((len(face), 4))
    hit = face >= 0
    colors[hit, :3] = rgb[face[hit]]
    colors[hit, 3] = 1.0
    colors = colors.reshape(size, supersample, size, supersample, 4).mean(axis=(1, 3))
    return np.round(255 * colors).astype(np.uint8)


def _visible_faces(x: np.ndarray, y: np.ndarray, depth: np.ndarray, n: int) -> np.ndarray:
    """(n * n,) index of the nearest face whose triangle (corner pixel coordinates ``x``,
    ``y`` (F, 3), ``depth`` toward the viewer) covers each pixel centre; -1 where none.
    Scanline order: each face's pixel rows, each row's span between the edges' crossings,
    then a z-buffer over the covered pixels alone."""
    ex1, ey1 = x[:, 1] - x[:, 0], y[:, 1] - y[:, 0]
    ex2, ey2 = x[:, 2] - x[:, 0], y[:, 2] - y[:, 0]
    area = ex1 * ey2 - ex2 * ey1
    flat = np.abs(area) <= 1e-9                          # no area on the screen: not drawn
    inv = 1.0 / np.where(flat, 1.0, area)
    # The depth as an affine map of the pixel position: z = a sx + b sy + c.
    d1, d2 = depth[:, 1] - depth[:, 0], depth[:, 2] - depth[:, 0]
    za, zb = (ey2 * d1 - ey1 * d2) * inv, (ex1 * d2 - ex2 * d1) * inv
    zc = depth[:, 0] - za * x[:, 0] - zb * y[:, 0]
    top = np.clip(np.ceil(y.min(axis=1) - 0.5), 0, n).astype(np.int64)
    bottom = np.clip(np.floor(y.max(axis=1) - 0.5), -1, n - 1).astype(np.int64)
    rows = np.where(flat, 0, np.maximum(bottom - top + 1, 0))
    best_depth = np.full(n * n, -np.inf)
    best_face = np.full(n * n, -1, dtype=np.int64)
    ends = np.cumsum(rows)
    xs, ys = np.ascontiguousarray(x.T), np.ascontiguousarray(y.T)
    start = 0
    while start < len(rows):
        done = int(ends[start - 1]) if start else 0
        stop = max(int(np.searchsorted(ends, done + _CHUNK_ROWS, side="right")), start + 1)
        k = rows[start:stop]
        face = np.repeat(np.arange(start, stop), k)
        row = top[face] + np.arange(int(k.sum())) - np.repeat(ends[start:stop] - k - done, k)
        sy = row + 0.5
        lo, hi = np.full(len(face), np.inf), np.full(len(face), -np.inf)
        for a, b in ((0, 1), (1, 2), (2, 0)):
            xa, xb, ya, yb = xs[a][face], xs[b][face], ys[a][face], ys[b][face]
            crosses = ((sy - ya) * (sy - yb) <= 0.0) & (ya != yb)
            t = (sy - ya) / np.where(crosses, yb - ya, 1.0)
            xe = xa + t * (xb - xa)
            lo = np.where(crosses, np.minimum(lo, xe), lo)
            hi = np.where(crosses, np.maximum(hi, xe), hi)
        left = np.clip(np.ceil(lo - 0.5), 0, n).astype(np.int64)
        right = np.clip(np.floor(hi - 0.5), -1, n - 1).astype(np.int64)
        span = np.maximum(right - left + 1, 0)
        run = np.repeat(np.arange(len(face)), span)
        cx = left[run] + np.arange(int(span.sum())) - np.repeat(np.cumsum(span) - span, span)
        cy, face = row[run], face[run]
        z = za[face] * (cx + 0.5) + zb[face] * (cy + 0.5) + zc[face]
        pixel = cy * n + cx
        np.maximum.at(best_depth, pixel, z)
        nearest = z == best_depth[pixel]
        best_face[pixel[nearest]] = face[nearest]
        start = stop
    return best_face


def draw_mesh(ax, mesh: Mesh, view: str | tuple[float, float] = "lateral", *,
              title: str | None = None, **render) -> None:
    """Show :func:`render_mesh` of ``mesh`` on a plain matplotlib axis ``ax`` (axes hidden);
    ``render`` passes on (``size``, ``color``, ``face_colors``, ``light``, ``zoom``)."""
    ax.imshow(render_mesh(mesh, view, **render), interpolation="antialiased")
    ax.set_axis_off()
    if title:
        ax.set_title(title, fontsize=9)
