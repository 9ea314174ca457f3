"""Range images of a triangle mesh: the virtual scanner's optics (thesis 2.1; SPEC 1).

A pinhole range camera (default 640 x 480, like the Minolta VIVID 910) on a turntable rig.

Sensor frame: the optical centre is the origin, the camera looks along -z, x is to the
right of the image and y up. Pixel (row i, column j) has the ray direction
``d = ((j - cx) / f, (cy - i) / f, -1)`` with ``cx = (W - 1)/2``, ``cy = (H - 1)/2`` and
``f = (W / 2) / tan(fov / 2)`` (``fov`` the horizontal field of view). A measured point is
``p = r d / |d|`` with range ``r``; its line of sight is ``p / |p|``.

Rendering (:func:`render_range`) is a vectorised z-buffer: every triangle is projected, the
pixel centres inside its screen bounding box are tested with normalised edge functions, the
depth of each covered pixel is the exact ray-plane intersection, and the nearest surface
wins per pixel (``np.minimum.at``). Then, in that order: the working-distance window (depth
along the optical axis), grazing-angle dropout (incidence angle between the ray and the
triangle normal), and Gaussian noise along the ray. An out-of-window or grazing surface
still hides what is behind it, as on a real scanner.

Units (:func:`rig_for_mesh`): meshes come in their own units (cohort skulls in mm, finch
skulls ~20 mm, the bunny in metres). The rig works in millimetres; by default
(``units_mm=None``) the rig frames the specimen, like choosing the lens: the stand-off in
mesh units is the distance at which the bounding sphere fills ``view_fill`` of the
vertical half-field, and that distance is the configured stand-off (600 mm), which fixes the mm per
mesh unit. The working-distance window and depth noise are then applied in those mm. With
``units_mm`` given, the specimen is at its true size at the stand-off (a 20 mm skull then
fills a fifth of the image). Ranges and points are always returned in mesh units.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

__all__ = ["Camera", "Rig", "RenderedView", "camera_from_settings", "rig_for_mesh",
           "turntable_pose", "view_poses", "perturbed_pose", "render_range", "render_view"]

_CANDIDATES_PER_CHUNK = 1_000_000
_BUCKETS = np.unique(np.round(1.25 ** np.arange(60)).astype(np.int64))


@dataclasses.dataclass(frozen=True)
class Camera:
    """Pinhole intrinsics: image size, focal length in pixels, principal point."""

    width: int
    height: int
    focal_px: float
    cx: float
    cy: float

    @classmethod
    def from_fov(cls, width: int, height: int, fov_deg: float) -> "Camera":
        """Square pixels, horizontal field of view ``fov_deg``, centred principal point."""
        if width < 1 or height < 1:
            raise ValueError(f"image size {width} x {height} must be positive")
        if not 0.0 < fov_deg < 180.0:
            raise ValueError(f"field of view {fov_deg} deg must be in (0, 180)")
        f = 0.5 * width / math.tan(math.radians(fov_deg) / 2.0)
        return cls(int(width), int(height), f, 0.5 * (width - 1), 0.5 * (height - 1))

    def rays(self) -> np.ndarray:
        """Un-normalised ray directions (H, W, 3), z component -1."""
        j = (np.arange(self.width) - self.cx) / self.focal_px
        i = (self.cy - np.arange(self.height)) / self.focal_px
        d = np.empty((self.height, self.width, 3))
        d[..., 0] = j[None, :]
        d[..., 1] = i[:, None]
        d[..., 2] = -1.0
        return d

    def unit_rays(self) -> np.ndarray:
        """Unit ray directions (H, W, 3)."""
        d = self.rays()
        return d / np.linalg.norm(d, axis=-1, keepdims=True)

    @property
    def half_fov_vertical(self) -> float:
        """Half the vertical field of view, radians (to the outer pixel edge)."""
        return math.atan(0.5 * self.height / self.focal_px)

    @property
    def half_fov_min(self) -> float:
        return math.atan(0.5 * min(self.width, self.height) / self.focal_px)


def camera_from_settings(scan) -> Camera:
    """The camera of ``[scan]`` (a :class:`fowljax.config.ScanSettings`)."""
    return Camera.from_fov(scan.image_width, scan.image_height, scan.field_of_view_deg)


@dataclasses.dataclass(frozen=True)
class Rig:
    """The turntable rig for one specimen. Lengths in mesh ("world") units unless named
    ``_mm``; ``mm_per_unit`` converts."""

    camera: Camera
    centre: np.ndarray          # (3,) turntable centre, world frame
    stand_off: float            # optical centre to turntable centre
    mm_per_unit: float
    window_mm: tuple[float, float]
    noise_mm: float
    grazing_deg: float

    @property
    def window(self) -> tuple[float, float]:
        return (self.window_mm[0] / self.mm_per_unit, self.window_mm[1] / self.mm_per_unit)

    @property
    def noise(self) -> float:
        return self.noise_mm / self.mm_per_unit


def rig_for_mesh(vertices: np.ndarray, scan, *, units_mm: float | None = None,
                 stand_off_mm: float | None = None) -> Rig:
    """The rig that frames a specimen (see the module docstring for the units).

    The turntable centre is the centre of the vertices' bounding box, ``rho`` the largest
    distance of a vertex from it. With ``units_mm=None`` the stand-off is
    ``rho / sin(fill * half_fov)`` mesh units (``fill`` the settings' ``view_fill``,
    ``half_fov`` the smaller half-field), which
    is ``stand_off_mm``; otherwise the stand-off is ``stand_off_mm / units_mm``.
    """
    v = np.asarray(vertices, dtype=np.float64)
    if v.ndim != 2 or v.shape[1] != 3 or len(v) == 0:
        raise ValueError(f"vertices must be (n, 3), got {v.shape}")
    if stand_off_mm is None:
        stand_off_mm = scan.stand_off_mm
    fill = scan.view_fill
    cam = camera_from_settings(scan)
    centre = 0.5 * (v.min(axis=0) + v.max(axis=0))
    rho = float(np.linalg.norm(v - centre, axis=1).max())
    if units_mm is None:
        if rho <= 0.0:
            raise ValueError("the mesh has no extent; cannot frame it")
        stand_off = rho / math.sin(fill * cam.half_fov_min)
        mm_per_unit = stand_off_mm / stand_off
    else:
        if units_mm <= 0.0:
            raise ValueError(f"units_mm = {units_mm} must be positive")
        mm_per_unit = float(units_mm)
        stand_off = stand_off_mm / mm_per_unit
    return Rig(cam, centre, float(stand_off), float(mm_per_unit),
               tuple(float(x) for x in scan.working_distance_mm), float(scan.depth_noise_mm),
               float(scan.grazing_dropout_deg))


def turntable_pose(azimuth_deg: float, elevation_deg: float, centre, stand_off: float
                   ) -> np.ndarray:
    """Nominal sensor-to-world pose (4, 4) of a view.

    Turning the turntable by ``a`` and tilting the scanner to elevation ``e`` is, in the
    specimen's frame, the optical centre at ``c + D (cos e cos a, cos e sin a, sin e)``
    looking at the turntable centre ``c`` with world +z up: sensor axes
    ``x = (-sin a, cos a, 0)``, ``z = (cos e cos a, cos e sin a, sin e)``, ``y = z x x``
    (columns of the rotation), defined at every elevation including +-90.
    """
    a, e = math.radians(azimuth_deg), math.radians(elevation_deg)
    z = np.array([math.cos(e) * math.cos(a), math.cos(e) * math.sin(a), math.sin(e)])
    x = np.array([-math.sin(a), math.cos(a), 0.0])
    y = np.cross(z, x)
    pose = np.eye(4)
    pose[:3, :3] = np.stack([x, y, z], axis=1)
    pose[:3, 3] = np.asarray(centre, dtype=np.float64) + stand_off * z
    return pose


def view_poses(scan, centre, stand_off: float) -> np.ndarray:
    """Nominal poses (views, 4, 4) of the configured viewpoints."""
    return np.stack([turntable_pose(a, e, centre, stand_off)
                     for a, e in zip(scan.view_azimuths_deg, scan.view_elevations_deg)])


def perturbed_pose(pose: np.ndarray, centre, error_deg: float, rng: np.random.Generator
                   ) -> np.ndarray:
    """``pose`` turned about the turntable centre by a rotation of exactly ``error_deg``
    about a uniformly random axis: ``R' = dR R``, ``t' = dR (t - c) + c``."""
    axis = rng.standard_normal(3)
    axis /= np.linalg.norm(axis)
    th = math.radians(error_deg)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    d_r = np.eye(3) + math.sin(th) * k + (1 - math.cos(th)) * (k @ k)
    c = np.asarray(centre, dtype=np.float64)
    out = np.eye(4)
    out[:3, :3] = d_r @ pose[:3, :3]
    out[:3, 3] = d_r @ (pose[:3, 3] - c) + c
    return out


@dataclasses.dataclass(frozen=True)
class RenderedView:
    """One rendered range image. ``ranges`` (H, W) along the ray (0 where invalid),
    ``mask`` (H, W), ``points`` (H, W, 3) in the sensor frame (0 where invalid),
    ``cos_incidence`` (H, W) and ``triangle`` (H, W, -1 where nothing was hit: the
    surface that won the z-buffer, before window and dropout), ``pose`` (4, 4)."""

    ranges: np.ndarray
    mask: np.ndarray
    points: np.ndarray
    cos_incidence: np.ndarray
    triangle: np.ndarray
    pose: np.ndarray

    @property
    def intensity(self) -> np.ndarray:
        """Lambertian return 0..255 (``255 cos(incidence)``), uint8, 0 where invalid."""
        return np.where(self.mask, np.rint(255.0 * self.cos_incidence), 0).astype(np.uint8)


def _zbuffer(vs: np.ndarray, tri: np.ndarray, cam: Camera):
    """Nearest-surface z-buffer of sensor-frame vertices ``vs``: per pixel the depth
    ``t`` along the optical axis (inf where empty) and the triangle index (-1)."""
    w, h, f = cam.width, cam.height, cam.focal_px
    zbuf = np.full(w * h, np.inf)
    tbuf = np.full(w * h, -1, dtype=np.int64)
    depth_v = -vs[:, 2]
    a, b, c = vs[tri[:, 0]], vs[tri[:, 1]], vs[tri[:, 2]]
    # Triangles with a corner at or behind the optical centre's plane are not rendered.
    front = np.minimum(np.minimum(depth_v[tri[:, 0]], depth_v[tri[:, 1]]),
                       depth_v[tri[:, 2]]) > 1e-12 * (1.0 + np.abs(depth_v).max())
    dz = np.where(depth_v > 0, depth_v, 1.0)
    u = cam.cx + f * vs[:, 0] / dz      # column coordinate
    v = cam.cy - f * vs[:, 1] / dz      # row coordinate
    tu, tv = u[tri], v[tri]             # (F, 3)
    c0 = np.clip(np.ceil(tu.min(axis=1)), 0, w)
    c1 = np.clip(np.floor(tu.max(axis=1)), -1, w - 1)
    r0 = np.clip(np.ceil(tv.min(axis=1)), 0, h)
    r1 = np.clip(np.floor(tv.max(axis=1)), -1, h - 1)
    nx = (c1 - c0 + 1).astype(np.int64)
    ny = (r1 - r0 + 1).astype(np.int64)
    # Normalised edge functions: e_k(p) = A_k col + B_k row + C_k, the signed distance in
    # pixels from edge k (opposite corner k), positive inside for either winding.
    area2 = (tu[:, 1] - tu[:, 0]) * (tv[:, 2] - tv[:, 0]) - \
        (tu[:, 2] - tu[:, 0]) * (tv[:, 1] - tv[:, 0])
    keep = front & (nx > 0) & (ny > 0) & (area2 != 0.0) & np.isfinite(area2)
    idx = np.flatnonzero(keep)
    if len(idx) == 0:
        return zbuf, tbuf
    tu, tv, sgn = tu[idx], tv[idx], np.sign(area2[idx])
    coef = np.empty((len(idx), 9))
    for k in range(3):
        p, q = (k + 1) % 3, (k + 2) % 3      # edge from corner p to corner q
        ea = -(tv[:, q] - tv[:, p])
        eb = tu[:, q] - tu[:, p]
        norm = np.hypot(ea, eb)
        norm = np.where(norm > 0, norm, 1.0)
        s = sgn / norm
        coef[:, 3 * k] = ea * s
        coef[:, 3 * k + 1] = eb * s
        coef[:, 3 * k + 2] = -(ea * tu[:, p] + eb * tv[:, p]) * s
    # Plane of each triangle in the sensor frame: n . x = n . a; the ray x = t d with
    # d = ((col - cx)/f, (cy - row)/f, -1) meets it at t = (n . a) / (n . d).
    n = np.cross(b[idx] - a[idx], c[idx] - a[idx])
    plane = np.concatenate([n, np.einsum("ij,ij->i", n, a[idx])[:, None]], axis=1)
    c0, r0 = c0[idx].astype(np.int64), r0[idx].astype(np.int64)
    # Bucket triangles by padded bounding-box size, so each bucket is one broadcast
    # (T, K) computation without per-pixel gathers. Padding pixels fall outside the
    # triangle (edge test) or outside the image (checked).
    bx = np.searchsorted(_BUCKETS, nx[idx])
    by = np.searchsorted(_BUCKETS, ny[idx])
    key = bx * len(_BUCKETS) + by
    order = np.argsort(key, kind="stable")
    bounds = np.flatnonzero(np.diff(key[order])) + 1
    tol = -1e-9
    for group in np.split(order, bounds):
        kx, ky = int(_BUCKETS[bx[group[0]]]), int(_BUCKETS[by[group[0]]])
        dx = np.tile(np.arange(kx), ky)
        dy = np.repeat(np.arange(ky), kx)
        step = max(1, _CANDIDATES_PER_CHUNK // (kx * ky))
        for s in range(0, len(group), step):
            g = group[s:s + step]
            col = c0[g, None] + dx[None, :]
            row = r0[g, None] + dy[None, :]
            colf, rowf = col.astype(np.float64), row.astype(np.float64)
            cf = coef[g]
            inside = (col < w) & (row < h)
            for k in range(3):
                inside &= (cf[:, 3 * k, None] * colf + cf[:, 3 * k + 1, None] * rowf
                           + cf[:, 3 * k + 2, None]) >= tol
            pl = plane[g]
            ndotd = (pl[:, 0, None] * (colf - cam.cx) + pl[:, 1, None] * (cam.cy - rowf)) / f \
                - pl[:, 2, None]
            with np.errstate(divide="ignore", invalid="ignore"):
                t = pl[:, 3, None] / ndotd
            inside &= (ndotd != 0.0) & (t > 0)
            sel = np.nonzero(inside)
            pix = row[sel] * w + col[sel]
            t = t[sel]
            gtri = idx[g][sel[0]]
            np.minimum.at(zbuf, pix, t)
            win = t == zbuf[pix]
            tbuf[pix[win]] = gtri[win]
    return zbuf, tbuf


def render_range(vertices: np.ndarray, triangles: np.ndarray, pose: np.ndarray,
                 camera: Camera, *, window: tuple[float, float] | None = None,
                 noise_std: float = 0.0, grazing_deg: float = 90.0,
                 rng: np.random.Generator | None = None) -> RenderedView:
    """Range image of the mesh ``(vertices (V, 3), triangles (F, 3))`` seen from the
    sensor-to-world ``pose`` (4, 4).

    ``window = (near, far)``: valid only where the depth along the optical axis ``-z`` lies
    in ``[near, far]`` (world units). ``grazing_deg``: no return where the angle between the
    ray and the triangle normal exceeds it. ``noise_std``: the range of every valid pixel
    gets ``N(0, noise_std^2)`` (world units), the point moves along its ray. Occlusion is
    decided before window and dropout.
    """
    vertices = np.asarray(vertices, dtype=np.float64)
    triangles = np.asarray(triangles, dtype=np.int64)
    pose = np.asarray(pose, dtype=np.float64)
    if vertices.ndim != 2 or vertices.shape[1] != 3:
        raise ValueError(f"vertices must be (V, 3), got {vertices.shape}")
    if triangles.ndim != 2 or triangles.shape[1] != 3:
        raise ValueError(f"triangles must be (F, 3), got {triangles.shape}")
    if pose.shape != (4, 4):
        raise ValueError(f"pose must be (4, 4), got {pose.shape}")
    if noise_std < 0 or not 0.0 <= grazing_deg <= 90.0:
        raise ValueError(f"noise_std = {noise_std} must be >= 0 and grazing_deg = "
                         f"{grazing_deg} in [0, 90]")
    rot, trans = pose[:3, :3], pose[:3, 3]
    vs = (vertices - trans) @ rot        # world to sensor: R^T (x - t)
    zbuf, tbuf = _zbuffer(vs, triangles, camera)
    h, w = camera.height, camera.width
    zbuf, tbuf = zbuf.reshape(h, w), tbuf.reshape(h, w)
    hit = tbuf >= 0
    rays = camera.rays()
    norm_d = np.linalg.norm(rays, axis=-1)
    unit = rays / norm_d[..., None]
    cos_inc = np.zeros((h, w))
    if hit.any():
        tri = triangles[tbuf[hit]]
        a, b, c = vs[tri[:, 0]], vs[tri[:, 1]], vs[tri[:, 2]]
        n = np.cross(b - a, c - a)
        n /= np.linalg.norm(n, axis=1, keepdims=True)
        cos_inc[hit] = np.abs(np.einsum("ij,ij->i", n, unit[hit]))
    mask = hit.copy()
    if window is not None:
        near, far = window
        mask &= (zbuf >= near) & (zbuf <= far)
    if grazing_deg < 90.0:
        mask &= cos_inc >= math.cos(math.radians(grazing_deg))
    ranges = np.where(mask, zbuf * norm_d, 0.0)
    if noise_std > 0:
        rng = np.random.default_rng() if rng is None else rng
        ranges = np.where(mask, ranges + noise_std * rng.standard_normal((h, w)), 0.0)
        mask &= ranges > 0
        ranges = np.where(mask, ranges, 0.0)
    points = ranges[..., None] * unit
    return RenderedView(ranges, mask, points, np.where(hit, cos_inc, 0.0), tbuf, pose.copy())


def render_view(vertices, triangles, rig: Rig, pose: np.ndarray, *,
                rng: np.random.Generator | None = None, noise: bool = True) -> RenderedView:
    """Render with the rig's window, dropout and (if ``noise``) depth noise."""
    return render_range(vertices, triangles, pose, rig.camera, window=rig.window,
                        noise_std=rig.noise if noise else 0.0, grazing_deg=rig.grazing_deg,
                        rng=rng)
