"""Phantom fowl skulls: the built-in, seeded cohort of bird-skull-like closed surfaces.

Each skull is the zero level set of an implicit function built from smooth unions and
subtractions (polynomial smooth min, Quilez) of simple parts, in millimetres, in a canonical
frame (x toward the beak, y to the left, z dorsal), mirror-symmetric about y = 0:

- cranium (braincase): an ellipsoid of half-length ``cranium_length``, half-width
  ``cranium_width`` and half-height ``vault_height``, flattened ventrally (the palate);
- occipital bulge: a second ellipsoid at the back, scaled by ``occipital_bulge``;
- upper bill: a tapered tube of elliptical section along a quadratic curve of length
  ``beak_length``, pitched down by ``stop_angle_deg`` at the stop and drooping at the tip by
  ``beak_curvature`` x its length, with a lateral through-hole (the naris);
- stop: the junction of bill and forehead, a smooth concavity (a long flat cut, widely
  blended: no crease) deepened by ``stop_depth``;
- orbits: two large lateral concavities joined by a through-hole in the interorbital septum.

So every phantom is one closed, manifold surface of genus 2 (naris and interorbital
fenestra). Individuals of a breed differ in overall size (log-normal, ``size_sd``), in every
shape parameter (relative ``shape_sd``), and in small symmetric bumps; each comes in a random
pose. The marching-cubes grid scales with the individual's size, so every skull has about the
same number of triangles. The breeds' parameters live in ``configs/cohort.toml``; see
``docs/COHORT.md``.
"""

from __future__ import annotations

import dataclasses
import os

import numpy as np
import skimage.measure

from .cohort import Cohort, Specimen
from ..config import config_path, parse_table, read_toml, setting
from ..errors import ConfigError
from .mesh import Mesh, mesh_from_arrays, face_components

__all__ = ["BreedParams", "CohortSpec", "SkullParams", "load_cohort_spec", "sample_skulls",
           "skull_sdf", "phantom_skull", "builtin_cohort"]

_SHAPE_KEYS = ("cranium_length", "cranium_width", "vault_height", "occipital_bulge",
               "beak_length", "beak_width", "beak_curvature", "stop_depth", "stop_angle_deg",
               "orbit_radius")


@dataclasses.dataclass(frozen=True)
class BreedParams:
    """A breed's mean skull, lengths in mm for ``size`` = 1 (``configs/cohort.toml``)."""

    label: str
    count: int = setting(lo=1, hi=1000)
    size: float = setting(lo=0.1, hi=10.0)
    cranium_length: float = setting(lo=5.0, hi=60.0)
    cranium_width: float = setting(lo=5.0, hi=60.0)
    vault_height: float = setting(lo=5.0, hi=60.0)
    occipital_bulge: float = setting(lo=0.0, hi=1.5)
    beak_length: float = setting(lo=5.0, hi=80.0)
    beak_width: float = setting(lo=2.0, hi=20.0)
    beak_curvature: float = setting(lo=0.0, hi=0.4)
    stop_depth: float = setting(lo=0.0, hi=5.0)
    stop_angle_deg: float = setting(lo=0.0, hi=60.0)
    orbit_radius: float = setting(lo=3.0, hi=15.0)


@dataclasses.dataclass(frozen=True)
class CohortSpec:
    """How to draw a cohort: seed, individual variation, mesh resolution, and the breeds."""

    seed: int = setting(lo=0)
    voxel_size_mm: float = setting(lo=0.1, hi=5.0)
    size_sd: float = setting(lo=0.0, hi=0.5)
    shape_sd: float = setting(lo=0.0, hi=0.3)
    detail_bumps: int = setting(lo=0, hi=64)
    detail_amplitude_mm: float = setting(lo=0.0, hi=3.0)
    pose_translation_mm: float = setting(lo=0.0, hi=1000.0)
    breeds: tuple[tuple[str, BreedParams], ...] = ()


def load_cohort_spec(path: str | os.PathLike | None = None) -> CohortSpec:
    """Read ``configs/cohort.toml`` (or ``path``): a ``[cohort]`` table and one
    ``[breeds.NAME]`` table per breed, in file order."""
    p = config_path("cohort.toml") if path is None else path
    table = read_toml(p)
    unknown = sorted(set(table) - {"cohort", "breeds"})
    if unknown:
        raise ConfigError(f"{p}: unknown section [{unknown[0]}] (expected [cohort], [breeds.*])")
    breeds = table.get("breeds", {})
    if not isinstance(breeds, dict) or not breeds:
        raise ConfigError(f"{p}: needs at least one [breeds.NAME] table")
    parsed = tuple((name, parse_table(BreedParams, t, f"{p} [breeds.{name}]"))
                   for name, t in breeds.items())
    fields = {**table.get("cohort", {}), "breeds": []}
    spec = parse_table(CohortSpec, fields, f"{p} [cohort]")
    return dataclasses.replace(spec, breeds=parsed)


@dataclasses.dataclass(frozen=True)
class SkullParams:
    """One individual: every length in mm (size applied), bumps as centres (K, 3) in the
    canonical frame with radii and amplitudes (K,), mirrored in y when evaluated."""

    cranium_length: float
    cranium_width: float
    vault_height: float
    occipital_bulge: float
    beak_length: float
    beak_width: float
    beak_curvature: float
    stop_depth: float
    stop_angle_deg: float
    orbit_radius: float
    size: float
    bump_centres: np.ndarray
    bump_radii: np.ndarray
    bump_amplitudes: np.ndarray

    def scalars(self) -> dict[str, float]:
        """The scalar parameters, for tables (``specimens.csv``)."""
        return {k: float(getattr(self, k)) for k in ("size", *_SHAPE_KEYS)}


def sample_skulls(spec: CohortSpec, seed: int | None = None):
    """Draw every individual: a list of ``(name, breed, SkullParams, rotation, translation)``.

    Specimen ``j`` of breed ``b`` draws from its own stream ``SeedSequence([seed, b, j])``,
    so changing one breed's count leaves the other specimens as they were.
    """
    seed = spec.seed if seed is None else seed
    out = []
    for b, (breed, p) in enumerate(spec.breeds):
        for j in range(p.count):
            rng = np.random.default_rng(np.random.SeedSequence([seed, b, j]))
            size = p.size * float(np.exp(rng.normal(0.0, spec.size_sd)))
            jitter = 1.0 + spec.shape_sd * rng.standard_normal(len(_SHAPE_KEYS))
            shape = {k: getattr(p, k) * float(max(s, 0.5)) for k, s in zip(_SHAPE_KEYS, jitter)}
            for k in _SHAPE_KEYS:
                if k not in ("occipital_bulge", "beak_curvature", "stop_angle_deg"):
                    shape[k] *= size
            k = spec.detail_bumps
            # Bumps on the braincase only, away from the thin interorbital septum.
            centres = rng.uniform([-1.05, -1.0, -0.3], [0.0, 1.0, 1.1], (k, 3)) * np.array(
                [shape["cranium_length"], shape["cranium_width"], shape["vault_height"]])
            radii = rng.uniform(0.15, 0.3, k) * shape["cranium_length"]
            amplitudes = spec.detail_amplitude_mm * size * rng.uniform(-1.0, 1.0, k)
            params = SkullParams(**shape, size=size, bump_centres=centres, bump_radii=radii,
                                 bump_amplitudes=amplitudes)
            rotation = _random_rotation(rng)
            translation = rng.uniform(-1.0, 1.0, 3) * spec.pose_translation_mm
            out.append((f"{breed}{j + 1:02d}", breed, params, rotation, translation))
    return out


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    """A rotation matrix uniform on SO(3) (normalised Gaussian quaternion)."""
    q = rng.standard_normal(4)
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def _smin(a, b, k):
    """Polynomial smooth minimum (smooth union) with blend width ``k``: equals
    ``min(a, b)`` exactly once ``|a - b| >= k``."""
    h = np.maximum(k - np.abs(a - b), 0.0) / k
    return np.minimum(a, b) - 0.25 * k * h * h


def _smax(a, b, k):
    """Smooth maximum (smooth intersection / subtraction) with blend width ``k``."""
    return -_smin(-a, -b, k)


def _ellipsoid(p, centre, radii):
    """Approximate signed distance to an axis-aligned ellipsoid (Quilez's k0 (k0-1) / k1)."""
    q = (p - centre) / radii
    k0 = np.linalg.norm(q, axis=-1)
    k1 = np.linalg.norm(q / radii, axis=-1)
    return k0 * (k0 - 1.0) / np.maximum(k1, 1e-12)


def _beak_centreline(s: SkullParams, n: int = 24):
    """Points (n, 3) and radii (n,) along the upper bill, base to tip."""
    a, c = s.cranium_length, s.vault_height
    base = np.array([0.95 * a, 0.0, -0.12 * c])
    pitch = np.deg2rad(s.stop_angle_deg)
    forward = np.array([np.cos(pitch), 0.0, -np.sin(pitch)])
    down = np.array([-np.sin(pitch), 0.0, -np.cos(pitch)])
    u = np.linspace(0.0, 1.0, n)[:, None]
    points = base + s.beak_length * (u * forward + s.beak_curvature * u**2 * down)
    radius = 0.5 * s.beak_width * (1.0 - 0.93 * u[:, 0] ** 1.2)
    return points, radius


def _tube(p, points, radius, cutoff):
    """Signed distance to a tube of varying radius along a polyline (min over segments),
    clamped at ``cutoff`` and not evaluated beyond it. A smooth union of blend width k with
    the tube is unchanged wherever the other operand is within ``cutoff - k`` of zero."""
    lo = (points - radius[:, None]).min(axis=0) - cutoff
    hi = (points + radius[:, None]).max(axis=0) + cutoff
    near = np.all((p >= lo) & (p <= hi), axis=1)
    q = p[near]
    d = np.full(q.shape[0], np.inf)
    for a, b, ra, rb in zip(points[:-1], points[1:], radius[:-1], radius[1:]):
        ab = b - a
        t = np.clip((q - a) @ ab / (ab @ ab), 0.0, 1.0)
        d = np.minimum(d, np.linalg.norm(q - a - t[:, None] * ab, axis=1) - (ra + t * (rb - ra)))
    out = np.full(p.shape[0], float(cutoff))
    out[near] = np.minimum(d, cutoff)
    return out


def _orbit(s: SkullParams):
    """Centre (3,) of the left orbit and its radii (3,)."""
    a, c, ro = s.cranium_length, s.vault_height, s.orbit_radius
    radii = np.array([ro, 0.75 * ro, 0.8 * ro])
    septum = 0.16 * s.cranium_width
    return np.array([0.3 * a, 0.5 * septum + radii[1], 0.1 * c]), radii


def skull_sdf(points: np.ndarray, s: SkullParams) -> np.ndarray:
    """Implicit function of the skull at ``points`` (N, 3): negative inside, in mm,
    close to the signed distance near the surface."""
    a, b, c = s.cranium_length, s.cranium_width, s.vault_height
    blend = 0.25 * b
    p = np.asarray(points, dtype=np.float64)
    mirrored = p * np.array([1.0, -1.0, 1.0])

    braincase = _ellipsoid(p, np.array([-0.35 * a, 0.0, 0.12 * c]),
                           np.array([0.7 * a, b, c]))
    bulge_r = np.array([0.4 * a, 0.6 * b, 0.55 * c]) * max(s.occipital_bulge, 1e-3)
    bulge = _ellipsoid(p, np.array([-0.95 * a, 0.0, 0.25 * c]), bulge_r)
    frontal = _ellipsoid(p, np.array([0.3 * a, 0.0, -0.05 * c]),
                         np.array([0.75 * a, 0.62 * b, 0.72 * c]))
    d = _smin(_smin(braincase, bulge, blend), frontal, blend)
    d = _smax(d, -0.75 * c - p[:, 2], 0.15 * c)

    centre, radius = _beak_centreline(s)
    # Elliptical section: flatter than wide, so scale the vertical coordinate up.
    squash = np.array([1.0, 1.0, 1.25])
    beak = _tube(p * squash, centre * squash, radius, cutoff=2.0 * blend)
    d = _smin(d, beak, 0.8 * blend)

    # The stop: a long, flat ellipsoid cut whose floor lies stop_depth below a level 0.2 c
    # above the top of the bill's base, blended over 1.5 blend widths, so the junction is a
    # smooth concavity (as on real skulls), not a crease: its turning-angle signature is then
    # broad, and a shift of a few arc-length samples between individuals changes it little.
    stop_r = np.array([0.45 * a, 1.2 * b, 0.45 * c])
    stop_top = centre[0, 2] + radius[0] / squash[2] + 0.2 * c
    stop_c = np.array([centre[0, 0] - 0.05 * a, 0.0, stop_top + stop_r[2] - s.stop_depth])
    d = _smax(d, -_ellipsoid(p, stop_c, stop_r), 1.5 * blend)

    o, ro = _orbit(s)
    for q in (p, mirrored):
        d = _smax(d, -_ellipsoid(q, o, ro), 0.15 * blend)
    fenestra = np.maximum(np.hypot(p[:, 0] - o[0], p[:, 2] - o[2]) - 0.35 * ro[2],
                          np.abs(p[:, 1]) - o[1])
    d = _smax(d, -fenestra, 0.1 * blend)

    k = len(centre) // 4
    naris_axis = (centre[k + 1] - centre[k - 1]) / np.linalg.norm(centre[k + 1] - centre[k - 1])
    rel = p - centre[k]
    along = rel @ naris_axis
    across = rel - along[:, None] * naris_axis
    across[:, 1] = 0.0
    naris = np.hypot(np.maximum(np.abs(along) - 0.12 * s.beak_length, 0.0),
                     np.linalg.norm(across, axis=1)) - 0.18 * s.beak_width
    d = _smax(d, -naris, 0.1 * blend)

    for centre_k, r_k, amp in zip(s.bump_centres, s.bump_radii, s.bump_amplitudes):
        for q in (p, mirrored):
            d = d - amp * np.exp(-np.sum((q - centre_k) ** 2, axis=1) / (2.0 * r_k**2))
    return d


def _bounds(s: SkullParams, margin: float) -> tuple[np.ndarray, np.ndarray]:
    a, b, c = s.cranium_length, s.cranium_width, s.vault_height
    centre, radius = _beak_centreline(s)
    lo = np.minimum([-1.05 * a - 0.4 * a * s.occipital_bulge, -b, -c],
                    (centre - radius[:, None]).min(axis=0))
    hi = np.maximum([1.05 * a, b, 1.12 * c], (centre + radius[:, None]).max(axis=0))
    return lo - margin, hi + margin


def phantom_skull(s: SkullParams, voxel_size: float, *, chunk: int = 262_144) -> Mesh:
    """The skull's surface in the canonical frame: marching cubes (Lewiner) of
    :func:`skull_sdf` on a grid of ``voxel_size x s.size`` mm (the grid scales with the
    skull, as a scanner frames each specimen, so a bantam and a large game bird get about
    the same number of triangles), outward-oriented, largest connected piece only. Grid
    values within 1e-3 voxel of zero are pushed off it, so no vertex sits on a grid corner
    and no zero-area sliver appears."""
    voxel_size = float(voxel_size) * float(s.size)
    lo, hi = _bounds(s, margin=3.0 * voxel_size)
    axes = [np.arange(a, b + voxel_size, voxel_size) for a, b in zip(lo, hi)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    values = np.concatenate([skull_sdf(grid[i:i + chunk], s)
                             for i in range(0, len(grid), chunk)])
    # Keep grid values off the level set so no marching-cubes vertex lands on a grid corner
    # (which makes zero-area slivers).
    eps = 1e-3 * voxel_size
    values = np.where(np.abs(values) < eps, np.where(values < 0, -eps, eps), values)
    volume = values.reshape(tuple(len(x) for x in axes))
    verts, faces, _, _ = skimage.measure.marching_cubes(
        -volume, 0.0, spacing=(voxel_size,) * 3, method="lewiner", allow_degenerate=False)
    verts = verts + lo
    faces = _largest_piece(faces)
    mesh = mesh_from_arrays(verts, faces)
    a, b, c = (mesh.vertices[mesh.triangles[:, i]] for i in range(3))
    if np.einsum("ij,ij->", a, np.cross(b, c)) < 0:
        mesh = Mesh(mesh.vertices, mesh.triangles[:, ::-1])
    return mesh


def _largest_piece(faces: np.ndarray) -> np.ndarray:
    _, labels = face_components(faces)
    return faces[labels == np.bincount(labels).argmax()]


def builtin_cohort(seed: int | None = None, spec: CohortSpec | None = None) -> Cohort:
    """The built-in cohort of phantom fowl skulls (default: ``configs/cohort.toml``,
    5 breeds, 24 specimens), each in its random pose. ``metadata`` holds the breed label,
    the individual's parameters and the pose (``rotation``, ``translation``: canonical to
    file frame, x_file = R x + t)."""
    spec = load_cohort_spec() if spec is None else spec
    labels = dict((name, p.label) for name, p in spec.breeds)
    specimens = []
    for name, breed, params, rotation, translation in sample_skulls(spec, seed):
        mesh = phantom_skull(params, spec.voxel_size_mm).transformed(rotation, translation)
        meta = {"label": labels[breed], **params.scalars(),
                "seed": spec.seed if seed is None else seed,
                "rotation": rotation, "translation": translation}
        specimens.append(Specimen(name, breed, mesh, meta))
    return Cohort(specimens)
