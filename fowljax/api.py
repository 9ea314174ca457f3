"""The Python API: the system's steps on meshes and SAIs in memory (docs/API.md).

A mesh argument is anything :func:`as_mesh` takes: a :class:`~fowljax.data.mesh.Mesh`, a
``trimesh.Trimesh`` or a ``(vertices, faces)`` pair. Settings default to the shipped
``configs/thesis.toml`` (:func:`load_settings`). Results are the stages' own objects:
:class:`~fowljax.sai.SaiFit`, :class:`Match`, :class:`~fowljax.sai.reconstruct.Reconstruction`,
:class:`~fowljax.section.stage.ProfileResult`. ``match``, ``reconstruct`` and ``profile`` work in
float64 for the call alone (:func:`~fowljax.precision.in_float64`); the fits in float32
unless the caller has JAX's 64-bit mode on (``[sai] precision``).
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

__all__ = ["Match", "as_mesh", "load_mesh", "save_mesh", "load_settings", "fit_sai",
           "fit_sais", "match", "reconstruct", "profile"]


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
    """Match the SAIs of fits ``a`` and ``b`` (:func:`fit_sai`); ``mirror`` also tries B's
    mirror image."""
    from .sai.reconstruct import match_fits

    if a.level != b.level:
        raise ValueError(f"the fits are on domes of levels {a.level} and {b.level}")
    m = match_fits([a, b], [(0, 1)], mirror=mirror)[0]
    return Match(m["distance"], np.asarray(m["rotation"]), m["mirrored"], m["scale_ratio"],
                 np.asarray(m["sphere_transform"]))


@in_float64
def reconstruct(fit, *, settings: Settings | None = None, method: str | None = None):
    """The shape rebuilt from the fit's simplex angles alone (inverse mapping, thesis
    4.3.5; the settings' ``[inverse]``), at the fit's size and in the mesh's pose: a
    :class:`~fowljax.sai.reconstruct.Reconstruction` (``positions``, ``result``, ``converged``,
    the residuals) whose :meth:`~fowljax.sai.reconstruct.Reconstruction.mesh` is the rebuilt
    surface."""
    from .sai.reconstruct import reconstruct as _reconstruct

    rec = _reconstruct(fit.phi, fit.level, settings=_settings(settings).inverse,
                       method=method, scale=float(fit.scale))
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

