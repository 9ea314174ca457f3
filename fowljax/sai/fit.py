"""The SAI stage: fit the 2-simplex mesh onto every specimen in one batched call, compute the
simplex angles, and write each specimen's SAI file, meshes and picture (thesis 4.3, 4.7-4.8.1).

Methods (thesis 4.8.1, Fig. 4.17-4.20): ``thesis`` the conventional method (exact closest
points every step, no spring force), ``spring`` (+ spring force), ``fast`` (+ the fast
neighbourhood search), ``both`` (spring force and fast search; the thesis's proposal).

Beyond the thesis, every method can end with a regularisation phase
(:func:`~fowljax.core.deform.regularise`: ``regularise_steps`` steps, internal force
``regularise_beta``, Delingette's shape constraint ``regularise_shape``, no spring force) that
makes the fitted mesh locally regular, with no needle node, while it stays on the surface, so
that the SAI's simplex angles alone give the shape back (inverse mapping);
``regularise_steps = 0`` keeps the thesis's plain fit. Also beyond the thesis, the
external force can have a reverse, model -> mesh part (settings ``reverse_samples`` and
``reverse_weight``; :func:`~fowljax.core.deform.reverse_force`), in both phases, so the
fit reaches thin protrusions (beak tips) that F_ext alone leaves out; :func:`fit_coverage`
measures that.
"""

from __future__ import annotations

import dataclasses
import functools
import os
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from .. import executables
from ..config import SaiSettings
from ..core.results import RESULTS
from ..core.deform import (Reverse, Search, Stop, deform, fit_forces, regularise,
                           regularise_forces, stack_models)
from ..core.dome import cell_triangles, simplex_mesh
from ..core.frame import Frame, canonical_frame, from_frame, mirror_nodes, proper_frame
from ..core.simplex import simplex_angles
from ..io import save_mesh
from ..io.saifile import load_sai, save_sai
from ..data.mesh import Mesh, face_areas, surface_samples

__all__ = ["METHODS", "SUMMARY_COLUMNS", "SaiFit", "FitCoverage", "settings_method",
           "fit_sais", "fit_coverage", "node_mesh", "write_sai_outputs", "angle_colors",
           "convergence_picture"]

# The columns of sai.csv (SaiFit.summary).
SUMMARY_COLUMNS = ["name", "status", "result", "steps", "error_mean", "edge_cv"]

# method -> (search, spring force on)
METHODS = {"thesis": ("exact", False), "spring": ("exact", True), "fast": ("fast", False),
           "both": ("fast", True)}


@dataclasses.dataclass(frozen=True)
class SaiFit:
    """One specimen's fit: SAI (``phi``, ``metric``) on the dome of ``level``, fitted node
    ``positions`` (model units) and the diagnostics of :class:`~fowljax.core.deform.DeformSolution`
    (per-step histories trimmed to ``steps``; errors as fractions of the diagonal ``scale``).
    ``frame``: the model's canonical :class:`~fowljax.core.frame.Frame` (a rotation) the
    SAI is read in: node s of the sphere looks along direction ``frame.axes.T @ s`` of the
    model. ``seconds``: the batch's run time (compilation excluded) divided by its size."""

    name: str
    level: int
    phi: np.ndarray
    metric: np.ndarray
    positions: np.ndarray
    steps: int
    result: RESULTS
    scale: float
    error_mean: np.ndarray
    error_sum: np.ndarray
    edge_variance: np.ndarray
    edge_cv: np.ndarray
    seconds: float
    params: dict
    frame: Frame | None = None

    def mesh(self) -> Mesh:
        """The fitted surface (:func:`node_mesh`)."""
        return node_mesh(self.positions, self.level)

    @property
    def ok(self) -> bool:
        """The fit has a finite SAI to write (converged or not)."""
        return (self.result in (RESULTS.successful, RESULTS.max_steps_reached)
                and bool(np.isfinite(self.phi).all() and np.isfinite(self.positions).all()))

    def summary(self) -> dict:
        """The fit's row of ``sai.csv``: status, result, steps, the final mean distance (of
        the diagonal) and edge-length CV (None when it did not run)."""
        ran = self.steps > 0
        return {"name": self.name, "status": self.status, "result": self.result.name,
                "steps": self.steps,
                "error_mean": float(self.error_mean[-1]) if ran else None,
                "edge_cv": float(self.edge_cv[-1]) if ran else None}

    @property
    def status(self) -> str:
        """``"converged"`` (the stop rule was met), ``"not converged"`` (a usable SAI, but
        the step limit came first: flagged) or ``"failed"`` (nothing to write)."""
        if not self.ok:
            return "failed"
        return "converged" if self.result == RESULTS.successful else "not converged"


@jax.jit
def _angles(positions, neighbours):
    """Simplex angles and metric parameters of a batch of fitted meshes (b, n, 3)."""
    node = jax.vmap(simplex_angles, (0, None))(positions, neighbours)
    return node.phi, node.metric


def _specimen_map(fn, chunk: int, n_devices: int = 1):
    """``fn(first, second, nb)`` (one specimen) lifted over a leading specimen axis of its
    first two arguments: ``vmap`` over chunks of ``chunk`` specimens, ``lax.map`` over the
    chunks (``chunk`` 0: one ``vmap`` over all). On a CPU small chunks keep each step's
    arrays in cache (24 built-in skulls: 0.86 ms per specimen-step in one ``vmap``, 0.52 ms
    in chunks of 4, 0.30 in chunks of 1; docs/BENCHMARKS.md). Each chunk also stops when
    its own specimens have converged. With ``n_devices`` > 1 the specimen axis is split
    across the devices (``shard_map``; the caller pads it to a multiple) and each device
    maps over its own chunks."""
    lifted = jax.vmap(fn, in_axes=(0, 0, None))

    def mapped(first, second, nb):
        if chunk <= 0:
            return lifted(first, second, nb)
        # One at a time unbatched: a batched cond inside ``fn`` would become a select.
        return jax.lax.map(lambda xy: fn(xy[0], xy[1], nb), (first, second),
                           batch_size=None if chunk == 1 else chunk)

    if n_devices > 1:
        spec = jax.sharding.PartitionSpec("specimens")
        mapped = jax.shard_map(mapped, mesh=_device_mesh(n_devices),
                               in_specs=(spec, spec, jax.sharding.PartitionSpec()),
                               out_specs=spec, check_vma=False)
    return jax.jit(mapped)


# The coefficients are compile-time constants (part of the cache key, a recompilation when
# they change): XLA folds them, e.g. eq. 4.12's normal part at spring_normal = 1, which as
# a traced value cost a third of a step (docs/BENCHMARKS.md).
@functools.lru_cache(maxsize=16)
def _batched_regularise(forces, damping, steps, search, chunk=0, n_devices=1):
    """The batched phase; the second argument is each fit's (canonical, nearest)."""
    return _specimen_map(lambda model, start, nb: regularise(
        model, start[0], nb, forces, damping=damping, steps=steps, search=search,
        nearest=start[1]), chunk, n_devices)


@functools.lru_cache(maxsize=16)
def _batched_deform(forces, damping, stop, search, chunk=0, n_devices=1):
    """The batched fit; the sphere is passed per specimen (broadcast by the caller)."""
    return _specimen_map(lambda model, sphere, nb: deform(
        model, sphere, nb, forces, damping=damping, stop=stop, search=search), chunk,
        n_devices)


def _device_mesh(n_devices: int) -> jax.sharding.Mesh:
    return jax.sharding.Mesh(np.array(jax.devices()[:n_devices]), ("specimens",))


def _shard(batch, n_devices: int):
    """Place the specimen axis of ``batch`` across the devices."""
    spec = jax.sharding.NamedSharding(_device_mesh(n_devices),
                                      jax.sharding.PartitionSpec("specimens"))
    return jax.tree.map(lambda x: jax.device_put(x, spec), batch)


def settings_method(settings: SaiSettings) -> str:
    """The method the settings describe: ``search`` and whether ``gamma`` is positive."""
    return {v: k for k, v in METHODS.items()}[(settings.search, settings.gamma > 0)]


def fit_sais(specimens: list[tuple[str, Mesh]], settings: SaiSettings, *,
             method: str | None = None, regularise_steps: int | None = None,
             regularise_beta: float | None = None) -> list[SaiFit]:
    """Fit every ``(name, mesh)`` in one jitted, vmapped call (models padded to one size),
    the specimen axis sharded across devices when there are several. A model with no extent
    or non-finite points is not run (``RESULTS.degenerate_input``); a fit that fails (NaN)
    gets ``RESULTS.nonfinite``; the others are unaffected. ``method`` (a key of
    :data:`METHODS`) overrides the settings' ``search`` and spring force (``gamma``)."""
    method = settings_method(settings) if method is None else method
    if method not in METHODS:
        raise ValueError(f"unknown SAI method {method!r}; one of {', '.join(METHODS)}")
    search, spring = METHODS[method]
    dome = simplex_mesh(settings.dome_level)
    record = {**dataclasses.asdict(settings), "method": method}
    reg = (settings.regularise_steps if regularise_steps is None else int(regularise_steps),
           settings.regularise_beta if regularise_beta is None else float(regularise_beta))
    if reg[0] < 0 or reg[1] < 0:
        raise ValueError(f"regularise_steps and regularise_beta must be >= 0, got {reg}")
    usable = [i for i, (_, m) in enumerate(specimens) if _usable(m)]
    fits = {i: _not_run(specimens[i][0], settings.dome_level, record)
            for i in range(len(specimens)) if i not in usable}
    if usable:
        fits.update(zip(usable, _fit_batch([specimens[i] for i in usable], settings, dome,
                                           search, spring, record, reg)))
    return [fits[i] for i in range(len(specimens))]


def _usable(mesh: Mesh) -> bool:
    """Finite, with triangles of positive total area (the canonical frame needs it)."""
    if not (np.isfinite(mesh.vertices).all() and mesh.n_triangles):
        return False
    return bool(face_areas(mesh.vertices, mesh.triangles).sum() > 0)


def _not_run(name: str, level: int, record: dict) -> SaiFit:
    empty = np.zeros(0)
    return SaiFit(name=name, level=level, phi=empty, metric=empty.reshape(0, 3),
                  positions=empty.reshape(0, 3), steps=0, result=RESULTS.degenerate_input,
                  scale=0.0, error_mean=empty, error_sum=empty, edge_variance=empty,
                  edge_cv=empty, seconds=0.0, params=record)


def _fit_batch(specimens, settings: SaiSettings, dome, search: str, spring: bool,
               record: dict, reg: tuple[int, float]) -> list[SaiFit]:
    if settings.reverse_samples < 0:
        raise ValueError(f"reverse_samples must be >= 0, got {settings.reverse_samples}")
    forces = fit_forces(settings, spring=spring)
    meshes = [(m.vertices, m.triangles) for _, m in specimens]
    with ThreadPoolExecutor(os.cpu_count() or 1) as pool:  # NumPy releases the GIL
        frames = list(pool.map(canonical_frame, *zip(*meshes)))
        batch, overflow = stack_models(meshes, rings=settings.near_rings,
                                       with_faces=settings.closest_point == "triangle",
                                       frames=frames, map=pool.map)
    assert not overflow.any(), "capacities are taken from the models themselves"
    n = len(specimens)
    n_devices = len(jax.devices())
    if n_devices > 1:
        pad = (-n) % n_devices
        batch = jax.tree.map(lambda x: np.concatenate([x, np.repeat(x[-1:], pad, axis=0)]),
                             batch)
        batch = _shard(batch, n_devices)
    # Beyond the thesis: the reverse (model -> mesh) external force, off with 0 samples.
    reverse = next((t.samples for t in forces if isinstance(t, Reverse)), 0)
    chunk = settings.batch_chunk
    how = Search(search, settings.full_search_every, settings.closest_point)
    stop = Stop(settings.max_steps, settings.stop_error, settings.stall_tolerance)
    statics = (forces, settings.damping, stop, how, chunk, n_devices)
    run = _batched_deform(*statics)
    dtype = jnp.dtype(settings.precision) if jax.config.jax_enable_x64 else jnp.float32
    fit_batch = batch._replace(points=jnp.asarray(batch.points, dtype))
    spheres = jnp.broadcast_to(jnp.asarray(dome.sphere, dtype),
                               (len(batch.points), *dome.sphere.shape))
    args = (fit_batch, spheres, jnp.asarray(dome.neighbours))
    t0 = time.perf_counter()
    compiled = executables.compiled(run, args, f"sai.deform{statics!r}")
    t1 = time.perf_counter()
    sol = jax.block_until_ready(compiled(*args))
    steps_reg, beta_reg = reg
    reg_compile = 0.0
    if steps_reg > 0:
        reg_statics = (regularise_forces(settings, beta=beta_reg), settings.damping,
                       steps_reg, how, chunk, n_devices)
        run_reg = _batched_regularise(*reg_statics)
        reg_args = (fit_batch, (sol.canonical, sol.nearest), args[2])
        t2 = time.perf_counter()
        reg_compiled = executables.compiled(run_reg, reg_args,
                                            f"sai.regularise{reg_statics!r}")
        reg_compile = time.perf_counter() - t2
        after = jax.block_until_ready(reg_compiled(*reg_args))
        # The fit's result and histories are kept; a phase that fails leaves its NaN code.
        bad = after.result == int(RESULTS.nonfinite)
        sol = sol._replace(positions=after.positions, closest=after.closest,
                           canonical=after.canonical, nearest=after.nearest,
                           result=jnp.where(bad, after.result, sol.result))
    seconds = (time.perf_counter() - t1 - reg_compile) / n
    record = {**record, "compile_seconds": t1 - t0 + reg_compile, "batch_size": n,
              "devices": n_devices, "batch_chunk": chunk, "regularise_steps": steps_reg,
              "regularise_beta": beta_reg, "reverse_samples": reverse,
              "reverse_weight": settings.reverse_weight}
    # Fits made in a reflected frame are turned into the proper frame (one axis reversed,
    # nodes renumbered), so every SAI is read in a rotation frame of its model.
    sol = jax.device_get(sol)  # one transfer, not an eager slice per specimen and field
    canonical = np.array(sol.canonical[:n], dtype=np.float64)
    for i, frame in enumerate(frames):
        frames[i], axis = proper_frame(frame)
        if axis is not None:
            canonical[i, :, axis] *= -1.0
            canonical[i] = canonical[i][mirror_nodes(settings.dome_level, axis)]
    angle_args = (jnp.asarray(canonical), jnp.asarray(dome.neighbours))
    phi, metric = jax.device_get(executables.compiled(_angles, angle_args, "sai.angles")(
        *angle_args))
    fits = []
    for i, (name, _) in enumerate(specimens):
        steps = int(sol.steps[i])
        fits.append(SaiFit(
            name=name, level=settings.dome_level, phi=np.asarray(phi[i]),
            metric=np.asarray(metric[i]), positions=from_frame(canonical[i], frames[i]),
            steps=steps, result=RESULTS(int(sol.result[i])), scale=frames[i].scale,
            frame=frames[i],
            error_mean=np.asarray(sol.error_mean[i][:steps]),
            error_sum=np.asarray(sol.error_sum[i][:steps]),
            edge_variance=np.asarray(sol.edge_variance[i][:steps]),
            edge_cv=np.asarray(sol.edge_cv[i][:steps]), seconds=seconds, params=record))
    return fits


@dataclasses.dataclass(frozen=True)
class FitCoverage:
    """Both directions of a fit's distance to its model, as fractions of the model's
    bounding-box diagonal ``scale`` (:func:`fit_coverage`).

    ``forward_mean``: mean distance of the fitted nodes to the model surface (what the fit
    minimises, eq. 4.8 up to vertices vs triangles); ``coverage_mean``, ``coverage_p95``,
    ``coverage_max``: mean, 95th percentile and maximum distance of points sampled uniformly
    by area on the model surface to the fitted surface (large where the fit misses a
    protrusion, e.g. a beak tip); ``fit_extent`` and ``model_extent`` (3,): the bounding
    boxes' extents, model units."""

    forward_mean: float
    coverage_mean: float
    coverage_p95: float
    coverage_max: float
    fit_extent: np.ndarray
    model_extent: np.ndarray
    scale: float


def node_mesh(positions: np.ndarray, level: int) -> Mesh:
    """Nodes of the level-``level`` simplex mesh as a triangle mesh: each dome cell fanned
    into triangles (:func:`~fowljax.core.dome.cell_triangles`)."""
    return Mesh(np.asarray(positions, dtype=np.float64),
                cell_triangles(simplex_mesh(level).cells))


def fit_coverage(fit_positions: np.ndarray, fit_triangles: np.ndarray,
                 model_vertices: np.ndarray, model_triangles: np.ndarray, *,
                 n_samples: int = 20000, seed: int = 0) -> FitCoverage:
    """How well a fitted mesh (``fit_positions`` (n, 3), ``fit_triangles``, e.g. the dome's
    cells fanned by :func:`~fowljax.core.dome.cell_triangles`, as in ``NAME.fit.ply``)
    covers its model, both ways, by exact point-to-triangle distances (trimesh): nodes ->
    model surface, and ``n_samples`` model-surface points
    (:func:`fowljax.data.mesh.surface_samples`) -> fitted surface. See :class:`FitCoverage`."""
    import trimesh

    fit_positions = np.asarray(fit_positions, np.float64)
    model_vertices = np.asarray(model_vertices, np.float64)
    if not np.isfinite(fit_positions).all():
        raise ValueError("fit_positions has non-finite values")
    scale = float(np.linalg.norm(np.ptp(model_vertices, axis=0))) if len(model_vertices) else 0
    if not scale > 0:
        raise ValueError("the model has no extent (an empty or one-point mesh)")
    model = trimesh.Trimesh(model_vertices, model_triangles, process=False)
    fitted = trimesh.Trimesh(fit_positions, fit_triangles, process=False)
    forward = trimesh.proximity.closest_point(model, fit_positions)[1]
    samples = surface_samples(model_vertices, model_triangles, n_samples, seed=seed)
    back = trimesh.proximity.closest_point(fitted, samples)[1]
    return FitCoverage(forward_mean=float(forward.mean()) / scale,
                       coverage_mean=float(back.mean()) / scale,
                       coverage_p95=float(np.percentile(back, 95)) / scale,
                       coverage_max=float(back.max()) / scale,
                       fit_extent=np.ptp(fit_positions, axis=0),
                       model_extent=np.ptp(model_vertices, axis=0), scale=scale)


def angle_colors(phi: np.ndarray, limit: float | None = None) -> np.ndarray:
    """RGB (n, 3) uint8 for simplex angles: red convex, blue concave, white flat (as in the
    thesis's SAI pictures). ``limit`` (default: the 98th percentile of |phi|) saturates."""
    phi = np.asarray(phi, dtype=np.float64)
    limit = float(np.percentile(np.abs(phi), 98)) if limit is None else limit
    s = np.clip(phi / max(limit, 1e-12), -1.0, 1.0)
    white = np.ones((len(s), 3))
    red, blue = np.array([0.85, 0.1, 0.1]), np.array([0.1, 0.2, 0.85])
    c = np.where(s[:, None] >= 0, white + s[:, None] * (red - white),
                 white - s[:, None] * (blue - white))
    return np.round(255 * c).astype(np.uint8)


def write_sai_outputs(fit: SaiFit, out_dir: str | Path, *, picture: bool = True) -> list[Path]:
    """Write ``NAME.sai.npz``, ``NAME.fit.ply`` (fitted mesh), ``NAME.sai.ply`` (the sphere
    coloured by simplex angle) and, with ``picture``, ``NAME.sai.png``. Returns the paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    dome = simplex_mesh(fit.level)
    faces = cell_triangles(dome.cells)
    colors = angle_colors(fit.phi)
    paths = [out / f"{fit.name}.sai.npz", out / f"{fit.name}.fit.ply", out / f"{fit.name}.sai.ply"]
    save_sai(paths[0], {
        "level": fit.level, "sphere": dome.sphere, "neighbours": dome.neighbours,
        "cells": dome.cells, "phi": fit.phi, "metric": fit.metric, "positions": fit.positions,
        "error_mean": fit.error_mean, "error_sum": fit.error_sum,
        "edge_variance": fit.edge_variance, "edge_cv": fit.edge_cv, "steps": fit.steps,
        "result": int(fit.result), "scale": fit.scale, "frame_centre": fit.frame.centre,
        "frame_axes": fit.frame.axes, "frame_spread": fit.frame.spread,
        "frame_skewness": fit.frame.skewness}, fit.params)
    save_mesh(Mesh(fit.positions, faces), paths[1], vertex_colors=colors)
    save_mesh(Mesh(dome.sphere, faces), paths[2], vertex_colors=colors)
    if picture:
        paths.append(_picture(fit, dome, faces, colors, out / f"{fit.name}.sai.png"))
    return paths


def _picture(fit: SaiFit, dome, faces, colors, path: Path) -> Path:
    """640 x 320 pixels: the fitted mesh and the SAI sphere, 294-pixel renders placed as
    they are (no axes, no resampling) under their titles; drawn with Pillow (matplotlib's
    import and canvas cost more than the renders)."""
    from PIL import Image, ImageDraw, ImageFont

    from ..plot import render_mesh

    face_colors = colors[faces].mean(axis=1) / 255.0
    canvas = Image.new("RGBA", (640, 320), "white")
    draw = ImageDraw.Draw(canvas)
    font = ImageFont.load_default(size=12)
    for k, (mesh, title, seen) in enumerate((
            (Mesh(fit.positions, faces), "fitted mesh", None),
            (Mesh(dome.sphere, faces), "SAI", _sphere_faces_seen(fit.level)))):
        image = render_mesh(mesh, "oblique", size=_PICTURE_SIZE, face_colors=face_colors,
                            faces_seen=seen)
        canvas.alpha_composite(Image.fromarray(image, "RGBA"),
                               ((320 - _PICTURE_SIZE) // 2 + 320 * k, 320 - _PICTURE_SIZE))
        draw.text((160 + 320 * k, 13), f"{fit.name}: {title}", fill="black", font=font,
                  anchor="mm")
    # zlib level 1: a fifth of the default's encoding time, the same pixels.
    canvas.convert("RGB").save(path, format="PNG", compress_level=1)
    return path


_PICTURE_SIZE = 294


@functools.lru_cache(maxsize=4)
def _sphere_faces_seen(level: int) -> np.ndarray:
    """The SAI sphere's face map (the same geometry in every picture)."""
    from ..plot import face_map

    dome = simplex_mesh(level)
    return face_map(Mesh(dome.sphere, cell_triangles(dome.cells)), "oblique",
                    size=_PICTURE_SIZE)


def convergence_picture(sai_dir: str | Path, names: list[str], groups: list[str],
                        path: str | Path) -> Path:
    """The run's deformation curves (the thesis's Fig. 4.17-4.20 for its one method): the
    mean node-to-model distance and the coefficient of variation of the edge lengths against
    the step, one line per specimen (``NAME.sai.npz`` in ``sai_dir``), coloured by group."""
    import matplotlib
    from matplotlib.figure import Figure

    order = sorted(set(groups))
    colours = {g: matplotlib.colormaps["tab10"](i % 10) for i, g in enumerate(order)}
    fig = Figure(figsize=(11, 4))
    ax_e, ax_v = fig.subplots(1, 2)
    for name, group in zip(names, groups):
        sai = load_sai(Path(sai_dir) / f"{name}.sai.npz")
        steps = np.arange(1, len(sai["error_mean"]) + 1)
        ax_e.semilogy(steps, sai["error_mean"], color=colours[group], lw=0.8)
        ax_v.plot(steps, sai["edge_cv"], color=colours[group], lw=0.8)
    ax_e.set(xlabel="step", ylabel="mean distance to the model (of the diagonal)",
             title="external error")
    ax_v.set(xlabel="step", ylabel="edge-length CV", title="regularity")
    for g in order:
        ax_v.plot([], [], color=colours[g], label=g)
    ax_v.legend(fontsize=8, frameon=False)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    return Path(path)
