"""The Python API: the system's steps on meshes and SAIs in memory (docs/API.md).

A mesh argument is anything :func:`as_mesh` takes: a :class:`~fowljax.data.mesh.Mesh`, a
``trimesh.Trimesh`` or a ``(vertices, faces)`` pair. Settings default to the shipped
``configs/thesis.toml`` (:func:`load_settings`). Results are the stages' own objects:
:class:`~fowljax.sai.SaiFit`, :class:`Match`, :class:`SAI`,
:class:`~fowljax.sai.reconstruct.Reconstruction`, :class:`~fowljax.section.stage.ProfileResult`,
:class:`~fowljax.scan.align.AlignResult`, :class:`~fowljax.scan.merge.MergeResult`. ``match``,
``reconstruct`` and ``profile`` work in float64 for the call alone
(:func:`~fowljax.precision.in_float64`); the fits in float32 unless the caller has JAX's
64-bit mode on (``[sai] precision``).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np

from .config import Settings, load_settings
from .io import load_mesh
from .io import save_mesh as _save_mesh
from .data.mesh import Mesh, mesh_from_arrays
from .precision import in_float64

__all__ = ["Match", "SAI", "as_mesh", "load_mesh", "save_mesh", "load_settings", "fit_sai",
           "fit_sais", "match", "interpolate", "reconstruct", "profile", "load_views", "align",
           "merge"]


def as_mesh(mesh) -> Mesh:
    """A validated :class:`Mesh` from a ``Mesh`` (returned as it is), a ``trimesh.Trimesh``
    (its ``vertices`` and ``faces``) or a ``(vertices, faces)`` pair of arrays."""
    if isinstance(mesh, Mesh):
        return mesh
    if hasattr(mesh, "vertices") and hasattr(mesh, "faces"):
        return mesh_from_arrays(np.asarray(mesh.vertices), np.asarray(mesh.faces))
    if isinstance(mesh, (tuple, list)) and len(mesh) == 2:
        return mesh_from_arrays(*mesh)
    raise TypeError(f"not a mesh: {type(mesh).__name__} (a fowljax Mesh, a trimesh.Trimesh "
                    "or a (vertices, faces) pair)")


def save_mesh(mesh, path, **kwargs) -> None:
    """:func:`fowljax.io.save_mesh` of anything :func:`as_mesh` takes."""
    _save_mesh(as_mesh(mesh), path, **kwargs)


def _settings(settings: Settings | None) -> Settings:
    return load_settings() if settings is None else settings


def fit_sais(meshes: Sequence, *, level: int | None = None, settings: Settings | None = None,
             names: Sequence[str] | None = None) -> list:
    """Fit the 2-simplex mesh to every mesh in one batched call (thesis 4.3, 4.7; the
    settings' ``[sai]``, at dome ``level`` if given) and return one
    :class:`~fowljax.sai.SaiFit` each (``phi`` the SAI, ``positions`` the fitted nodes in the
    mesh's coordinates, ``status``). A mesh that cannot be fitted gets a ``failed`` fit; the
    others are unaffected."""
    from .sai import fit_sais as _fit_sais

    sai = _settings(settings).sai
    if level is not None:
        sai = dataclasses.replace(sai, dome_level=int(level))
    meshes = [as_mesh(m) for m in meshes]
    names = [f"mesh{i}" for i in range(len(meshes))] if names is None else list(names)
    if len(names) != len(meshes):
        raise ValueError(f"{len(names)} names for {len(meshes)} meshes")
    return _fit_sais(list(zip(names, meshes)), sai)


def fit_sai(mesh, *, level: int | None = None, settings: Settings | None = None,
            name: str = "mesh"):
    """:func:`fit_sais` of one mesh."""
    return fit_sais([mesh], level=level, settings=settings, names=[name])[0]


@dataclasses.dataclass(frozen=True)
class Match:
    """Two SAIs matched (thesis 4.4): ``distance`` mean |phi_A - phi_B(T s)| in radians at
    the best sphere rotation T (``sphere_transform``); ``rotation`` (3, 3) the proper
    rotation that turns model A onto model B about their centroids (``mirrored``: B is
    A's mirror image, the map being ``rotation`` after a reflection); ``scale_ratio`` B's
    size over A's."""

    distance: float
    rotation: np.ndarray
    mirrored: bool
    scale_ratio: float
    sphere_transform: np.ndarray


@in_float64
def match(a, b, *, mirror: bool = False) -> Match:
    """Match the SAIs of fits ``a`` and ``b`` (:func:`fit_sai`, or :class:`SAI`); ``mirror``
    also tries B's mirror image."""
    from .sai.reconstruct import match_fits

    if a.level != b.level:
        raise ValueError(f"the fits are on domes of levels {a.level} and {b.level}")
    m = match_fits([a, b], [(0, 1)], mirror=mirror)[0]
    return Match(m["distance"], np.asarray(m["rotation"]), m["mirrored"], m["scale_ratio"],
                 np.asarray(m["sphere_transform"]))


@dataclasses.dataclass(frozen=True)
class SAI:
    """An SAI that no fit produced (:func:`interpolate`): ``phi`` one simplex angle per node
    of the dome of ``level``, ``scale`` the bounding-box diagonal :func:`reconstruct`
    rebuilds it at, ``frame`` the canonical frame of the fit whose node order it has (so
    :func:`reconstruct` places it in that skull's pose, and :func:`match` takes it)."""

    phi: np.ndarray
    level: int
    scale: float
    frame: object

    @classmethod
    @in_float64
    def sphere(cls, level: int) -> "SAI":
        """The sphere's SAI: the simplex angles of the dome of ``level`` itself (scale 1, no
        frame), where a gradient descent on the angles can start."""
        import jax.numpy as jnp

        from .core.dome import simplex_mesh
        from .core.simplex import simplex_angles

        dome = simplex_mesh(level)
        phi = simplex_angles(jnp.asarray(dome.sphere), jnp.asarray(dome.neighbours)).phi
        return cls(np.asarray(phi), int(level), 1.0, None)


@in_float64
def interpolate(a, b, s: float, *, mirror: bool = False,
                settings: Settings | None = None) -> SAI:
    """The SAI a fraction ``s`` of the way from fit ``a`` to fit ``b`` (eq. 4.11, thesis
    4.5): B matched to A (``mirror``: B's mirror image allowed), the angles blended,
    (1 - s) phi_A + s phi_B(T s), in the node order of the settings' ``[compare]
    interpolation_frame`` (its ``frame`` that fit's); the scale blended alike.
    :func:`reconstruct` makes it a shape."""
    from .sai.reconstruct import in_a_order, match_options
    from .sai.reconstruct import interpolate as _interpolate

    if a.level != b.level:
        raise ValueError(f"the SAIs are on domes of levels {a.level} and {b.level}")
    if not 0.0 <= s <= 1.0:
        raise ValueError(f"s must be in [0, 1], got {s}")
    compare = _settings(settings).compare
    phi, _ = _interpolate(a.phi, b.phi, a.level, float(s), mirror=mirror,
                          frame=compare.interpolation_frame, options=match_options(compare))
    frame = a.frame if in_a_order(compare.interpolation_frame, s) else b.frame
    return SAI(np.asarray(phi), int(a.level), (1.0 - s) * float(a.scale) + s * float(b.scale),
               frame)


def reconstruct(fit, *, settings: Settings | None = None, method: str | None = None):
    """The shape rebuilt from the simplex angles alone of a fit (or an :class:`SAI`)
    (inverse mapping, thesis 4.3.5; the settings' ``[inverse]``), at its size and, for a
    fit, in the mesh's pose: a
    :class:`~fowljax.sai.reconstruct.Reconstruction` (``positions``, ``result``, ``converged``,
    the residuals) whose :meth:`~fowljax.sai.reconstruct.Reconstruction.mesh` is the rebuilt
    surface. Differentiable in ``fit.phi`` with ``method="least_squares"`` (the implicit
    adjoint of the solve): under ``jax.grad`` or ``jax.jit`` the fields are JAX arrays. A
    transformation's derivative is traced outside this call, so the call cannot switch to
    float64 for its own duration there: tracing it needs JAX's 64-bit mode on."""
    import jax

    if not isinstance(fit.phi, jax.core.Tracer):
        return in_float64(_reconstruct)(fit, settings, method)
    if not jax.config.jax_enable_x64:
        raise ValueError("reconstruct under jax.grad or jax.jit needs JAX's 64-bit mode "
                         "(jax.config.update('jax_enable_x64', True)): the least-squares "
                         "solve and its adjoint run in float64")
    return _reconstruct(fit, settings, method)


def _reconstruct(fit, settings: Settings | None, method: str | None):
    from .sai.reconstruct import reconstruct as _rebuild

    rec = _rebuild(fit.phi, fit.level, settings=_settings(settings).inverse, method=method,
                   scale=float(fit.scale))
    if fit.frame is not None:
        rec = dataclasses.replace(rec, positions=rec.positions @ fit.frame.axes
                                  + fit.frame.centre)
    return rec


@in_float64
def profile(mesh, *, settings: Settings | None = None, name: str = "mesh"):
    """Cross-section analysis of one skull (thesis ch. 3; the settings' ``[section]``):
    the characteristic plane, the outer profile, the least-squares NURBS and the features
    (heights, curvatures), as a :class:`~fowljax.section.stage.ProfileResult`."""
    from .section.stage import profile_specimens

    return profile_specimens([(name, as_mesh(mesh))], _settings(settings).section)[0]



def load_views(conf_path, directory=None) -> tuple[list, np.ndarray]:
    """The range images a ``.conf`` lists (Stanford range-grid PLY or fowljax ``.npz``, read
    from ``directory``, default the conf's folder) and their poses (k, 4, 4)."""
    from .io.rangefile import read_conf, read_conf_views

    views = read_conf_views(conf_path, directory)
    return views, read_conf(conf_path).poses


def align(views: Sequence, poses, *, settings: Settings | None = None, fixed: int = 0,
          units_per_mm: float | None = None):
    """Align range images from starting ``poses`` (k, 4, 4) (thesis 2.2: pairwise ICP, then
    simultaneous multi-view refinement; the settings' ``[align]``), view ``fixed`` kept: an
    :class:`~fowljax.scan.align.AlignResult` (``poses`` refined, ``residuals``, ``units``).
    The data's units are read off the scans' extent unless ``units_per_mm`` is given."""
    from .scan.align import align_views

    return align_views(list(views), np.asarray(poses, np.float64), _settings(settings).align,
                       fixed=fixed, units_per_mm=units_per_mm)


def merge(views: Sequence, poses=None, *, settings: Settings | None = None,
          units_per_mm: float | None = None):
    """One mesh from aligned range images (thesis 2.3: signed-distance fusion and marching
    cubes; the settings' ``[merge]``) at ``poses`` (default the views' own): a
    :class:`~fowljax.scan.merge.MergeResult` (``mesh``, ``stats``, ``units``)."""
    from .scan.merge import merge_views

    return merge_views(list(views), poses, _settings(settings).merge,
                       units_per_mm=units_per_mm)
