"""Host stages on SAI files: inverse mapping, matching, interpolation, group shapes
(thesis 4.3.5, 4.4, 4.5; SPEC 3.5-3.7).

Each reads ``NAME.sai.npz`` files (:mod:`fowljax.io.saifile`), calls the JAX core
(:mod:`fowljax.core.inverse`, :mod:`fowljax.core.match`, :mod:`fowljax.core.interpolate`)
and writes meshes and pictures atomically. Reconstructions are shapes up to similarity: they
are returned centred on their centroid and scaled to the bounding-box diagonal ``scale``
recorded in the SAI file (the fitted model's), in the gauge's orientation.
"""

from __future__ import annotations

import dataclasses
import io
import itertools
import os
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from ..config import CompareSettings, InverseSettings, load_settings
from ..core.results import RESULTS
from ..core.dome import simplex_mesh
from ..core.interpolate import interpolate_sais
from ..core.inverse import LeastSquaresOptions, ThesisOptions, inverse_map
from ..core.match import MIRROR, MatchOptions, match_sais
from ..io import save_mesh
from ..errors import NonFiniteResultError
from ..io.saifile import SaiFileError, load_sai
from ..data.mesh import Mesh
from .fit import angle_colors, node_mesh

__all__ = ["Reconstruction", "read_sai", "reconstruct", "reconstruct_file", "match_options",
           "match_files", "match_result", "match_fits", "match_all", "interpolate",
           "interpolate_files", "FRAMES", "in_a_order", "save_reconstruction"]


@dataclasses.dataclass(frozen=True)
class Reconstruction:
    """A shape from simplex angles: ``positions`` (n, 3), ``level``, ``method``, ``result``
    (:class:`RESULTS`), ``steps``, ``phi_rms`` and ``metric_rms`` (residuals at the
    solution), ``seconds`` (wall time of the solve, compilation included on first use).
    NumPy values and a :class:`RESULTS`; JAX arrays under a JAX transformation."""

    positions: np.ndarray
    level: int
    method: str
    result: RESULTS
    steps: int
    phi_rms: float
    metric_rms: float
    seconds: float

    @property
    def converged(self) -> bool:
        return self.result == RESULTS.successful

    def mesh(self) -> Mesh:
        """The rebuilt surface (:func:`~fowljax.sai.fit.node_mesh`)."""
        return node_mesh(self.positions, self.level)


def read_sai(path: str | os.PathLike) -> dict:
    """:func:`~fowljax.io.saifile.load_sai`, checked: ``phi`` finite, one value per node of
    the file's dome level, and neighbours equal to that dome's (else :class:`SaiFileError`
    naming the file)."""
    sai = load_sai(path)
    level = int(sai["level"])
    if not 0 <= level <= 6:
        raise SaiFileError(f"{path}: dome level {level} out of range 0..6")
    dome = simplex_mesh(level)
    phi = np.asarray(sai["phi"], dtype=np.float64)
    if phi.shape != (dome.n_nodes,):
        raise SaiFileError(f"{path}: phi has shape {phi.shape}, dome level {level} has "
                           f"{dome.n_nodes} nodes (was the fit run? result {int(sai['result'])})")
    if not np.isfinite(phi).all():
        raise SaiFileError(f"{path}: phi has {int((~np.isfinite(phi)).sum())} non-finite values")
    if not np.array_equal(np.asarray(sai["neighbours"]), dome.neighbours):
        raise SaiFileError(f"{path}: neighbours differ from the level-{level} dome's")
    scale = float(np.asarray(sai["scale"]))
    if not (np.isfinite(scale) and scale > 0):
        raise SaiFileError(f"{path}: scale is {scale}; the model's size must be a positive "
                           "finite length")
    axes = np.asarray(sai["frame_axes"], np.float64)
    centre = np.asarray(sai["frame_centre"], np.float64)
    if (axes.shape != (3, 3) or centre.shape != (3,) or not np.isfinite(axes).all()
            or not np.isfinite(centre).all()
            or not np.allclose(axes @ axes.T, np.eye(3), atol=1e-6)
            or np.linalg.det(axes) < 0):
        raise SaiFileError(f"{path}: frame_axes is not a rotation or frame_centre is not a "
                           "finite 3-vector")
    sai["phi"] = phi
    return sai


def _settings(settings: InverseSettings | None) -> InverseSettings:
    return load_settings().inverse if settings is None else settings


def _settings_into(kwargs: dict, settings: InverseSettings, options) -> None:
    """Fill ``kwargs`` (where not given) with the settings' values of the fields of the
    solver's ``options`` type that are ``[inverse]`` keys (but the step limit and the
    tolerance, which the caller sets per stage)."""
    for key in options._fields:
        if key not in ("max_steps", "tolerance") and hasattr(settings, key):
            kwargs.setdefault(key, getattr(settings, key))


def reconstruct(phi: np.ndarray, level: int, *, settings: InverseSettings | None = None,
                method: str | None = None, scale: float | None = None,
                metric: np.ndarray | None = None, **kwargs) -> Reconstruction:
    """Inverse mapping of ``phi`` on the dome of ``level``. ``method`` (default the
    settings') ``"thesis"`` uses the settings' ``max_steps`` and ``tolerance``;
    ``"least_squares"`` their ``tolerance``, ``start`` (from the thesis iteration's result,
    run for ``max_steps``, or from the dome), ``cg_steps``, ``metric_weight``,
    ``continuation`` and ``adjoint_cg_steps``, and ``kwargs.get("max_steps")`` Gauss-Newton
    steps (default 10 from the thesis's result, 100 from the dome). ``scale``: rescale to
    that bounding-box diagonal. Other ``kwargs`` go to the core method
    (:func:`~fowljax.core.inverse.inverse_thesis` /
    :func:`~fowljax.core.inverse.inverse_least_squares`).

    Differentiable in ``phi`` and ``metric`` with ``"least_squares"`` (the implicit adjoint
    of the solve; the thesis iteration is a bounded while loop, which has no reverse-mode
    derivative): under a JAX transformation (``jax.grad``, ``jax.jit``) the fields are JAX
    arrays and ``seconds`` is 0."""
    s = _settings(settings)
    method = s.method if method is None else method
    if method == "least_squares":
        kwargs.setdefault("start", s.start)
        kwargs.setdefault("start_steps", s.max_steps)
        _settings_into(kwargs, s, LeastSquaresOptions)
        steps = kwargs.pop("max_steps", 10 if kwargs["start"] == "thesis" else 100)
    else:
        steps = kwargs.pop("max_steps", s.max_steps)
    if method == "thesis" or kwargs["start"] == "thesis":
        _settings_into(kwargs, s, ThesisOptions)
    t0 = time.perf_counter()
    sol = inverse_map(jnp.asarray(phi), level, None if metric is None else jnp.asarray(metric),
                      method=method, max_steps=steps, tolerance=s.tolerance, **kwargs)
    if isinstance(sol.positions, jax.core.Tracer):
        return Reconstruction(_centred(sol.positions, scale, jnp), level, method, sol.result,
                              sol.steps, sol.phi_rms, sol.metric_rms, 0.0)
    p = _centred(np.asarray(sol.positions), scale, np)
    seconds = time.perf_counter() - t0
    return Reconstruction(p, level, method, RESULTS(int(sol.result)), int(sol.steps),
                          float(sol.phi_rms), float(sol.metric_rms), seconds)


def _centred(p, scale: float | None, xp):
    """``p`` (n, 3) moved to its centroid and, with ``scale``, scaled to that bounding-box
    diagonal; ``xp`` is numpy or ``jax.numpy``."""
    p = p - xp.mean(p, axis=0)
    if scale is None:
        return p
    extent = xp.ptp(p, axis=0)
    return p * (scale / xp.sqrt(xp.maximum(xp.sum(extent * extent), 1e-300)))


def save_reconstruction(positions: np.ndarray, level: int, path: str | os.PathLike, *,
                        phi: np.ndarray | None = None, picture: str | os.PathLike | None = None,
                        title: str = "") -> Path:
    """Write the nodes as a triangle mesh (the dome's cells fanned into triangles) to
    ``path`` (PLY or STL; PLY coloured by ``phi`` if given) and, with ``picture``, a PNG.
    Non-finite positions are never written (:class:`~fowljax.errors.NonFiniteResultError`)."""
    bad = int((~np.isfinite(np.asarray(positions, dtype=np.float64))).any(axis=-1).sum())
    if bad:
        raise NonFiniteResultError(f"{path}: not written: {bad} reconstructed nodes are not "
                                   "finite")
    mesh = node_mesh(positions, level)
    colors = None if phi is None or Path(path).suffix.lower() != ".ply" else angle_colors(phi)
    save_mesh(mesh, path, vertex_colors=colors)
    if picture is not None:
        _picture(mesh, picture, title, None if phi is None else angle_colors(phi))
    return Path(path)


def _picture(mesh: Mesh, path, title: str, colors) -> None:
    from matplotlib.figure import Figure

    from ..io.files import write_bytes_atomic
    from ..plot import draw_mesh

    face_colors = None if colors is None else colors[mesh.triangles].mean(axis=1) / 255.0
    fig = Figure(figsize=(8, 4))
    for k, (ax, view) in enumerate(zip(fig.subplots(1, 2), ("lateral", "oblique"))):
        draw_mesh(ax, mesh, view, face_colors=face_colors, title=title if k == 0 else None)
    fig.subplots_adjust(left=0, right=1, bottom=0, top=0.92, wspace=0)
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=80)
    write_bytes_atomic(path, buffer.getvalue())


def reconstruct_file(path: str | os.PathLike, out: str | os.PathLike, *,
                     method: str | None = None, settings: InverseSettings | None = None,
                     picture: bool = False, **kwargs) -> Reconstruction:
    """``fowljax reconstruct A.sai.npz -o A.rec.ply [--method thesis|least_squares]``:
    reconstruct from the file's simplex angles alone, at the fitted model's scale, placed in
    the fitted model's pose (through the file's frame: x = axes^T y + centre), write
    ``out`` (and ``out`` with suffix ``.png`` if ``picture``)."""
    sai = read_sai(path)
    rec = reconstruct(sai["phi"], int(sai["level"]), settings=settings, method=method,
                      scale=float(sai["scale"]), **kwargs)
    rec = dataclasses.replace(rec, positions=rec.positions @ np.asarray(sai["frame_axes"])
                              + np.asarray(sai["frame_centre"]))
    png = Path(out).with_suffix(".png") if picture else None
    save_reconstruction(rec.positions, rec.level, out, phi=sai["phi"], picture=png,
                        title=f"{Path(path).name}: {rec.method}")
    return rec


def match_result(sol, axes_a=None, axes_b=None, scale_a: float = 1.0,
                 scale_b: float = 1.0) -> dict:
    """A :class:`~fowljax.core.match.MatchSolution` (one pair) as a JSON-ready dict.

    On the sphere: ``distance`` (mean |phi_A - phi_B(T s)|, rad), ``sphere_transform`` T
    (3 x 3, phi_A(s) ~ phi_B(T s); det -1 when ``mirrored``), ``node`` and ``order`` (A's
    node 0 went to B's ``node``, neighbours shifted by ``order``), ``candidate_distance``
    (before refinement), ``smoothed_distance`` (relative, on smoothed SAIs), ``refinement``
    (result). Between the models, read through their SAI frames' axes (rows; default the
    identity): ``transform`` Q = axes_B^T T axes_A, the orthogonal map that turns model A
    onto model B about their centroids, ``rotation`` its proper part (Q diag(-1, 1, 1) when
    mirrored), ``scale_ratio`` B's size over A's."""
    eye = np.eye(3)
    a = eye if axes_a is None else np.asarray(axes_a, np.float64)
    b = eye if axes_b is None else np.asarray(axes_b, np.float64)
    t = np.asarray(sol.transform, np.float64)
    q = b.T @ t @ a
    mirrored = bool(sol.mirrored)
    return {"distance": float(sol.distance), "rotation": (q @ MIRROR if mirrored else q).tolist(),
            "transform": q.tolist(), "mirrored": mirrored, "scale_ratio": scale_b / scale_a,
            "sphere_transform": t.tolist(), "node": int(sol.node), "order": int(sol.order),
            "candidate_distance": float(sol.candidate_distance),
            "smoothed_distance": float(sol.smoothed_distance),
            "refinement": RESULTS(int(sol.result)).name}


def match_options(compare: CompareSettings | None = None) -> MatchOptions:
    """The matcher's :class:`~fowljax.core.match.MatchOptions` from the ``match_*`` keys of
    ``[compare]`` (default the shipped config's)."""
    c = load_settings().compare if compare is None else compare
    return MatchOptions(c.match_coarse_level, c.match_coarse_smoothing, c.match_top_k,
                        tuple(c.match_refine_smoothing), c.match_refine_steps,
                        c.match_refine_level, c.match_distance_smoothing)


def match_files(a: str | os.PathLike, b: str | os.PathLike, *, mirror: bool = False,
                options: MatchOptions | None = None) -> dict:
    """``fowljax match A.sai.npz B.sai.npz [--mirror] [--json]``: :func:`match_result` of
    :func:`~fowljax.core.match.match_sais` (``options``, default :func:`match_options`),
    with the models' map read through the files' frames, and ``unconverged``: the inputs
    whose fit did not converge."""
    sa, sb = read_sai(a), read_sai(b)
    if int(sa["level"]) != int(sb["level"]):
        raise SaiFileError(f"{a} (level {int(sa['level'])}) and {b} (level "
                           f"{int(sb['level'])}) are on different domes")
    sol = match_sais(sa["phi"], sb["phi"], int(sa["level"]), mirror=mirror,
                     options=options or match_options())
    return {**match_result(sol, sa["frame_axes"], sb["frame_axes"], float(sa["scale"]),
                           float(sb["scale"])), "unconverged": _unconverged((a, sa), (b, sb))}


def match_fits(fits, pairs, *, mirror: bool = False,
               options: MatchOptions | None = None) -> list[dict]:
    """:func:`match_result` of every pair ``(i, j)`` of :class:`~fowljax.sai.SaiFit`
    ``fits`` (one batched :func:`~fowljax.core.match.match_sais` call), read through the
    fits' frames."""
    a = np.stack([fits[i].phi for i, _ in pairs])
    b = np.stack([fits[j].phi for _, j in pairs])
    sol = match_sais(a, b, fits[0].level, mirror=mirror, options=options or match_options())
    return [match_result(jax.tree.map(lambda x: x[k], sol), fits[i].frame.axes,
                         fits[j].frame.axes, fits[i].scale, fits[j].scale)
            for k, (i, j) in enumerate(pairs)]


def _unconverged(*files) -> list[str]:
    """The paths among ``(path, sai)`` whose fit did not converge (a flagged input)."""
    return [str(p) for p, sai in files if int(sai["result"]) != int(RESULTS.successful)]


def match_all(phis, level: int, *, mirror: bool = False, batch: int = 24,
              smoothed: bool = False, options: MatchOptions | None = None,
              known: dict | None = None) -> tuple[np.ndarray, np.ndarray]:
    """All-pairs matching: (N, N) symmetric distance matrix (0 diagonal) and (N, N, 3, 3)
    transforms (T[i, j] maps i's sphere to j's: phi_i(s) ~ phi_j(T s); T[j, i] = T[i, j]^T).
    Each unordered pair is matched once (i < j), ``batch`` pairs per call. ``smoothed``:
    the matrix holds the smoothed relative distances instead of the thesis's. ``options``:
    the matcher's (default :func:`match_options`). ``known``: ``{(i, j): (distance, T[i, j])}``
    (i < j) of pairs matched before, taken as they are; the others are matched."""
    options = options or match_options()
    phis = np.asarray(phis, dtype=np.float64)
    n = len(phis)
    known = known or {}
    pairs = [p for p in itertools.combinations(range(n), 2) if p not in known]
    dist = np.zeros((n, n))
    trans = np.broadcast_to(np.eye(3), (n, n, 3, 3)).copy()
    for (p, q), (d, t) in known.items():
        dist[p, q] = dist[q, p] = d
        trans[p, q], trans[q, p] = t, np.asarray(t).T
    for k in range(0, len(pairs), batch):
        chunk = pairs[k:k + batch]
        padded = chunk + [chunk[-1]] * (batch - len(chunk))  # one compiled size
        i, j = np.array(padded).T
        sol = match_sais(phis[i], phis[j], level, mirror=mirror, options=options)
        d = np.asarray(sol.smoothed_distance if smoothed else sol.distance)
        t = np.asarray(sol.transform)
        for m, (p, q) in enumerate(chunk):
            dist[p, q] = dist[q, p] = d[m]
            trans[p, q], trans[q, p] = t[m], t[m].T
    return dist, trans


FRAMES = ("nearer", "a")  # the node order an interpolated SAI is blended in


def in_a_order(frame: str, s) -> np.ndarray:
    """Whether the blend at ``s`` (a value or an array) by ``frame`` (:data:`FRAMES`) is in
    A's node order (else B's): always for ``"a"``, for s <= 1/2 for ``"nearer"``."""
    return np.logical_or(frame == "a", np.asarray(s, dtype=float) <= 0.5)


def interpolate(phi_a: np.ndarray, phi_b: np.ndarray, level: int, s, *, mirror: bool = False,
                match: dict | None = None, frame: str = "nearer",
                options: MatchOptions | None = None) -> tuple[np.ndarray, dict]:
    """Eq. 4.11: B matched to A (or ``match``, a :func:`match_result` dict) and blended;
    returns phi_C ((n,) or (k, n) for k values of ``s``) and the match.

    ``frame="a"`` blends in A's node order for every s, as the thesis does:
    (1 - s) phi_A + s phi_B(T s_m). Its s = 1 end is B's SAI resampled onto A's nodes,
    which rebuilds B only to 2.3-2.9 % of the diagonal (two cohort pairs, level 4: the
    resampling smooths the SAI). ``"nearer"`` (beyond the thesis, the default) blends in
    the node order of the nearer end: A's for s <= 1/2; beyond it, B's,
    (1 - s) phi_A(T^T s_m) + s phi_B (T is orthogonal). So both ends are the inputs
    themselves, and each rebuilds its specimen as well as the inverse mapping does.
    ``options``: the matcher's (default :func:`match_options`)."""
    if frame not in FRAMES:
        raise ValueError(f"frame must be one of {FRAMES}, got {frame!r}")
    if match is None:
        match = match_result(match_sais(phi_a, phi_b, level, mirror=mirror,
                                        options=options or match_options()))
    t = jnp.asarray(match["sphere_transform"])
    a, b = jnp.asarray(phi_a), jnp.asarray(phi_b)
    s = np.asarray(s, dtype=float)
    in_a = np.asarray(interpolate_sais(a, b, t, s, level))
    if frame == "a":
        return in_a, match
    in_b = np.asarray(interpolate_sais(b, a, t.T, 1.0 - s, level))
    return np.where(in_a_order(frame, s)[..., None], in_a, in_b), match


def interpolate_files(a: str | os.PathLike, b: str | os.PathLike, s: float,
                      out: str | os.PathLike, *, mirror: bool = False,
                      method: str | None = None, settings: InverseSettings | None = None,
                      picture: bool = False, compare: CompareSettings | None = None,
                      **kwargs) -> tuple[Reconstruction, dict]:
    """``fowljax interpolate A.sai.npz B.sai.npz --s 0.5 -o C.ply``: match (by the
    ``[compare]`` settings ``compare``, default the shipped ones), blend (eq. 4.11, in their
    ``interpolation_frame``), reconstruct at the scale (1 - s) scale_A + s scale_B, write
    ``out``."""
    compare = load_settings().compare if compare is None else compare
    if not 0.0 <= s <= 1.0:
        raise ValueError(f"s must be in [0, 1], got {s}")
    sa, sb = read_sai(a), read_sai(b)
    level = int(sa["level"])
    if int(sb["level"]) != level:
        raise SaiFileError(f"{a} and {b} are on different domes")
    phi_c, match = interpolate(sa["phi"], sb["phi"], level, s, mirror=mirror,
                               frame=compare.interpolation_frame,
                               options=match_options(compare))
    match = {**match, "unconverged": _unconverged((a, sa), (b, sb))}
    scale = (1.0 - s) * float(sa["scale"]) + s * float(sb["scale"])
    rec = reconstruct(phi_c, level, settings=settings, method=method, scale=scale, **kwargs)
    png = Path(out).with_suffix(".png") if picture else None
    save_reconstruction(rec.positions, level, out, phi=phi_c, picture=png,
                        title=f"s = {s:g}")
    return rec, match
