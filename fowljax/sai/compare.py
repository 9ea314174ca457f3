"""The comparison of all specimens' SAIs (thesis 4.4, 4.5, 4.8.2; SPEC 3.6-3.8): one
implementation for the main job's ``compare`` stage and for ``fowljax compare``.

From the SAIs of n specimens on one dome (:func:`compare_sais`):

- the all-pairs matching distance d_ij = min over the 3n candidate rotations (6n with the
  mirror image) of mean_m |phi_i(s_m) - phi_j(T s_m)|, refined continuously
  (:func:`~fowljax.sai.reconstruct.match_all`), written as ``distances.csv`` and clustered by
  UPGMA into ``distances/`` (tree, dendrogram, agreement);
- every SAI matched to the medoid (least summed distance) and resampled in its node order,
  the vectors through PCA and the thesis's centroid clustering into ``vectors/``
  (:func:`~fowljax.section.cluster.cluster_features`, the cross-section work's code and tables);
  beyond the thesis, by default the SAIs are smoothed and their rotations refined to their
  own mean first (:func:`matched_vectors`);
- beyond the thesis, the fitted nodes each match pairs up compared by their Procrustes
  distance (:func:`~fowljax.core.correspond.node_distance`: the form distance, relative
  size kept, or with ``node_size = false`` the shape distance), written as
  ``node_distances.csv`` and clustered by ``node_linkage`` into ``nodes/``;
- each group's typical SAI, the mean of its members' matched SAIs (eq. 4.11 over the group),
  rebuilt by inverse mapping at the members' mean scale into ``typical/GROUP.ply`` and
  ``.png`` (Fig. 4.22-4.23).

:func:`compare_folder` is ``fowljax compare DIR --groups G.csv -o OUT``: it reads a folder of
``NAME.sai.npz`` (a corrupt file is skipped with a warning, the rest go on), takes the groups
from a ``name,group`` table (:func:`~fowljax.data.cohort.read_groups_csv`) and adds
``compare.json`` (the summary) to the outputs.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import hashlib
import io
import itertools
import json
import os
import warnings
from pathlib import Path
from typing import Callable, Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from ..section.cluster import ClusterResult, cluster_features, cluster_options, groups_for
from ..section.cluster import write_cluster_outputs
from ..data.cohort import LoadFailure, read_groups_csv
from ..config import CompareSettings, InverseSettings, SectionSettings, load_settings
from ..core.results import RESULTS
from ..core.correspond import node_distance
from ..core.dome import simplex_mesh
from ..core.match import align_to_mean, resample_sai, smooth_sai
from ..errors import CohortError, SkippedSpecimenWarning
from ..io import write_bytes_atomic, write_csv
from ..io.saifile import SaiFileError
from ..versions import code_fingerprint

__all__ = ["SAI_SUFFIX", "PairMatches", "CompareResult", "compare_sais", "matched_vectors",
           "node_distances", "resampled_sais", "read_sai_folder", "groups_of_sais",
           "compare_folder"]

SAI_SUFFIX = ".sai.npz"


class PairMatches:
    """Pair matches kept between runs in one file (``path``, an ``.npz`` of ``keys``,
    ``distances`` and ``transforms``), each under its two SAIs' content keys (``sai_keys``:
    name -> key) and a hash of the matching's settings and the code, so a cohort with a specimen
    added, removed or refitted matches only the pairs that involve it. A pair is kept
    oriented from the SAI whose name sorts first; the file holds the last cohort's pairs.
    ``computed`` and ``reused`` count the pairs of the last :meth:`update` and
    :meth:`known`. A missing or unreadable file, or ``fresh``, starts an empty table (it
    only saves work)."""

    def __init__(self, path: str | os.PathLike, sai_keys: Mapping[str, str], *,
                 fresh: bool = False):
        self.path, self.sai_keys = Path(path), dict(sai_keys)
        self.table: dict[str, tuple[float, np.ndarray]] = {}
        self.computed = self.reused = 0
        if fresh:
            return
        try:
            with np.load(self.path) as z:
                self.table = {str(k): (float(d), np.array(t)) for k, d, t in
                              zip(z["keys"], z["distances"], z["transforms"])}
        except (OSError, KeyError, ValueError):
            self.table = {}

    @staticmethod
    def _salt(settings) -> str:
        """What every pair's key shares: the matching settings and the code."""
        text = json.dumps([repr(settings), code_fingerprint()])
        return hashlib.sha256(text.encode()).hexdigest()[:16]

    def _key(self, a: str, b: str, salt: str) -> str:
        first, second = sorted((a, b))
        return f"{self.sai_keys[first]}:{self.sai_keys[second]}:{salt}"

    def known(self, names: Sequence[str], settings) -> dict:
        """``{(i, j): (distance, T[i, j])}`` (i < j) of the pairs of ``names`` in the table
        for these matching ``settings``."""
        out, salt = {}, self._salt(settings)
        for i, j in itertools.combinations(range(len(names)), 2):
            hit = self.table.get(self._key(names[i], names[j], salt))
            if hit is not None:
                d, t = hit
                out[i, j] = (d, t if names[i] <= names[j] else t.T)
        self.reused = len(out)
        return out

    def update(self, names: Sequence[str], distances, transforms, settings) -> None:
        """Make the table every pair of ``names`` (from their matrices) and write the file;
        pairs of specimens no longer among them are dropped."""
        table, salt = {}, self._salt(settings)
        for i, j in itertools.combinations(range(len(names)), 2):
            t = transforms[i, j] if names[i] <= names[j] else transforms[j, i]
            table[self._key(names[i], names[j], salt)] = (float(distances[i, j]),
                                                          np.asarray(t))
        self.computed = sum(key not in self.table for key in table)
        self.table = table
        buffer = io.BytesIO()
        keys = list(self.table)
        np.savez(buffer, keys=np.array(keys, dtype=str),
                 distances=np.array([self.table[k][0] for k in keys]),
                 transforms=np.array([self.table[k][1] for k in keys]).reshape(-1, 3, 3))
        write_bytes_atomic(self.path, buffer.getvalue())


@dataclasses.dataclass(frozen=True, eq=False)
class CompareResult:
    """What :func:`compare_sais` found: ``names``, ``groups``, the dome ``level``,
    ``distances`` (n, n) and ``transforms`` (n, n, 3, 3; T[i, j] maps i's sphere to j's),
    the ``medoid`` index, ``matched`` (n, nodes) SAIs in the medoid's node order (at the
    rotations of :func:`matched_vectors`), ``node_distances`` (n, n), the three clusterings
    ``by_distance`` (UPGMA of the distances), ``by_vector`` (PCA and the settings' linkage
    of the vectors of :func:`matched_vectors`) and ``by_nodes`` (the node distances' tree),
    ``tree`` the name of the one the settings
    lead with (``"distances"``, ``"vectors"`` or ``"nodes"``), ``typical`` (group ->
    members, result, steps, phi_rms;
    empty when skipped), ``mirror``, the ``files`` written, ``vectors`` (how the vectors
    were aligned) and the input files ``skipped``."""

    names: tuple[str, ...]
    groups: tuple[str, ...]
    level: int
    distances: np.ndarray
    transforms: np.ndarray
    medoid: int
    matched: np.ndarray
    node_distances: np.ndarray
    by_distance: ClusterResult
    by_vector: ClusterResult
    by_nodes: ClusterResult
    tree: str
    typical: dict
    mirror: bool
    files: list[Path]
    vectors: dict = dataclasses.field(default_factory=dict)
    skipped: tuple[LoadFailure, ...] = ()
    unconverged: tuple[str, ...] = ()

    @property
    def flagged(self) -> tuple[str, ...]:
        """What makes the comparison's outputs flagged: input SAIs whose fits did not
        converge (``unconverged``), and typical shapes whose solve did not."""
        return (*(f"SAI {n}: fit did not converge" for n in self.unconverged),
                *(f"typical shape of {g}: {t['result']}" for g, t in self.typical.items()
                  if t["result"] != "successful"))

    @property
    def n_pairs(self) -> int:
        return len(self.names) * (len(self.names) - 1) // 2

    @property
    def trees(self) -> dict[str, ClusterResult]:
        """The three clusterings by name, the settings' ``tree`` first."""
        trees = {"distances": self.by_distance, "vectors": self.by_vector,
                 "nodes": self.by_nodes}
        return {self.tree: trees[self.tree], **trees}

    def info(self) -> dict:
        """The JSON-ready summary the main job records (``run.json``'s ``compare``)."""
        return {"tree": self.tree,
                "trees": {name: {"linkage": r.linkage, "ari": r.ari,
                                 "loo_accuracy": r.loo_accuracy}
                          for name, r in self.trees.items()},
                "medoid": self.names[self.medoid], "vectors": self.vectors,
                "typical": self.typical,
                "flagged": list(self.flagged)}


def compare_sais(sais: Sequence[tuple[str, Mapping]], groups: Sequence[str],
                 out_dir: str | os.PathLike, *, section: SectionSettings | None = None,
                 inverse: InverseSettings | None = None,
                 compare: CompareSettings | None = None, mirror: bool = False,
                 typical: bool = True, progress: Callable | None = None,
                 pairs: PairMatches | None = None) -> CompareResult:
    """Compare the SAIs ``sais`` (``(name, sai)``, ``sai`` as from
    :func:`~fowljax.sai.reconstruct.read_sai`: ``phi``, ``level``, ``scale``, ``positions``
    and the frame) of specimens in ``groups`` (one per SAI) and write the outputs (module
    docstring) under ``out_dir``.

    ``section``: the clustering settings (default the shipped config's; ``n_components``
    capped at n - 1); ``inverse``: the inverse mapping's; ``compare``: the node distance's
    and which tree leads. ``mirror``: matching also tries
    the mirror image. ``typical``: rebuild each group's typical shape (the slow part).
    ``progress(label, n=1)`` (e.g. :meth:`fowljax.run.progress.Progress.update`) is called after
    the all-pairs matching (``n`` = number of SAIs) and after each typical shape.
    ``pairs``: matches kept from earlier runs (:class:`PairMatches`), reused where both SAIs
    and the settings are the same, and the new ones added."""
    from .reconstruct import match_all, match_options, reconstruct, save_reconstruction

    names = [str(n) for n, _ in sais]
    groups = [str(g) for g in groups]
    if len(names) < 3:
        raise ValueError(f"comparing needs at least 3 SAIs, got {len(names)}")
    if len(groups) != len(names):
        raise ValueError(f"{len(groups)} groups for {len(names)} SAIs")
    if len(set(names)) != len(names):
        raise ValueError("the SAIs' names must be distinct")
    levels = {int(s["level"]) for _, s in sais}
    if len(levels) != 1:
        raise ValueError(f"the SAIs are on domes of levels {sorted(levels)}; need one")
    section = load_settings().section if section is None else section
    compare = load_settings().compare if compare is None else compare
    update = progress if progress is not None else (lambda *a, **k: None)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    level = levels.pop()
    phis = np.stack([np.asarray(s["phi"], dtype=np.float64) for _, s in sais])

    how = (match_options(compare), bool(mirror))
    known = pairs.known(names, how) if pairs is not None else None
    dist, trans = match_all(phis, level, mirror=mirror, options=how[0], known=known)
    if pairs is not None:
        pairs.update(names, dist, trans, how)
    update("all pairs", n=len(names))
    files = [_write_matrix(out / "distances.csv", names, dist)]
    options = cluster_options(section, n_components=min(section.n_components, len(names) - 1))
    by_distance = cluster_features(names, distances=dist, groups=groups,
                                   options=dataclasses.replace(options, linkage="upgma",
                                                               bootstrap_replicates=0))
    files += write_cluster_outputs(by_distance, out / "distances",
                                   title="SAI distances (UPGMA)")
    medoid = int(np.argmin(dist.sum(axis=1)))
    to_vectors, vectors, vector_info = matched_vectors(phis, trans[medoid], level, compare)
    matched = np.asarray(resampled_sais(phis, to_vectors, level))
    by_vector = cluster_features(names, vectors, groups=groups, options=options)
    files += write_cluster_outputs(by_vector, out / "vectors",
                                   title=f"matched SAIs ({by_vector.linkage})")
    nodes = np.stack([(np.asarray(s["positions"], np.float64) - s["frame_centre"])
                      @ np.asarray(s["frame_axes"], np.float64).T for _, s in sais])
    node_dist = node_distances(nodes, trans, level, size=compare.node_size)
    files.append(_write_matrix(out / "node_distances.csv", names, node_dist))
    by_nodes = cluster_features(names, distances=node_dist, groups=groups,
                                options=dataclasses.replace(options,
                                                            linkage=compare.node_linkage,
                                                            bootstrap_replicates=0))
    kind = "form" if compare.node_size else "shape"
    files += write_cluster_outputs(by_nodes, out / "nodes",
                                   title=f"fitted nodes, Procrustes {kind} distance "
                                         f"({compare.node_linkage})")
    shapes = {}
    for group in dict.fromkeys(groups) if typical else ():
        members = [i for i, g in enumerate(groups) if g == group]
        mean = matched[members].mean(axis=0)  # eq. 4.11 over the group
        scale = float(np.mean([float(sais[i][1]["scale"]) for i in members]))
        rec = reconstruct(mean, level, settings=inverse, scale=scale)
        shapes[group] = {"members": len(members), "result": rec.result.name,
                         "steps": rec.steps, "phi_rms": rec.phi_rms}
        update(group)
        if not np.isfinite(rec.positions).all():  # never written as a mesh
            shapes[group]["result"] = RESULTS.nonfinite.name
            continue
        path = out / "typical" / f"{group}.ply"
        path.parent.mkdir(parents=True, exist_ok=True)
        save_reconstruction(rec.positions, level, path, phi=mean,
                            picture=path.with_suffix(".png"),
                            title=f"{group}: typical shape ({len(members)} SAIs)")
        files += [path, path.with_suffix(".png")]
    unconverged = tuple(n for n, sai in sais
                        if int(sai["result"]) != int(RESULTS.successful))
    return CompareResult(tuple(names), tuple(groups), level, dist, trans, medoid, matched,
                         node_dist, by_distance, by_vector, by_nodes, compare.tree, shapes,
                         bool(mirror), files, vector_info, unconverged=unconverged)


def matched_vectors(phis, to_medoid, level: int, compare: CompareSettings
                    ) -> tuple[np.ndarray, np.ndarray, dict]:
    """The SAI vectors of the ``vectors`` tree (thesis 4.5): every SAI ``phis[i]`` read in
    one node order. ``to_medoid`` (n, 3, 3): each SAI's matched transform from the medoid's
    sphere. ``compare.vector_reference``: ``"medoid"`` (the thesis's: resampled at
    ``to_medoid``) or ``"mean"`` (beyond the thesis: the rotations refined to the SAIs' own
    mean, :func:`~fowljax.core.match.align_to_mean`, at most ``mean_alignment_steps`` rounds
    to a relative change ``mean_alignment_rtol``, each refined as the matcher refines, by
    the ``match_refine_*`` keys); each SAI smoothed by ``vector_smoothing`` rounds of
    :func:`~fowljax.core.match.smooth_sai` first. Returns the transforms (n, 3, 3), the
    vectors (n, nodes) and a summary (``reference``, ``smoothing``, ``steps``,
    ``result``)."""
    reference, smoothing = compare.vector_reference, int(compare.vector_smoothing)
    phis = np.asarray(phis, np.float64)
    info = {"reference": reference, "smoothing": smoothing}
    if reference == "mean":
        sol = align_to_mean(phis, to_medoid, level, smoothing=smoothing,
                            max_steps=compare.mean_alignment_steps,
                            rtol=compare.mean_alignment_rtol,
                            refine_smoothing=tuple(compare.match_refine_smoothing),
                            refine_steps=compare.match_refine_steps,
                            refine_level=compare.match_refine_level)
        info.update(steps=int(sol.steps), result=RESULTS(int(sol.result)).name)
        return np.asarray(sol.transforms), np.asarray(sol.aligned), info
    if reference != "medoid":
        raise ValueError(f"reference must be 'medoid' or 'mean', got {reference!r}")
    smoothed = _smoothed_sais(phis, level, smoothing)
    return (np.asarray(to_medoid, np.float64),
            np.asarray(resampled_sais(smoothed, to_medoid, level)), info)


@functools.partial(jax.jit, static_argnums=(1, 2))
def _smoothed_sais(phis, level: int, rounds: int) -> jax.Array:
    neighbours = jnp.asarray(simplex_mesh(level).neighbours)
    return jax.vmap(smooth_sai, (0, None, None))(phis, neighbours, rounds)


def _write_matrix(path: Path, names, matrix) -> Path:
    """A square matrix as CSV: a ``name`` column, then one column per name."""
    write_csv(path, [{"name": n, **{m: repr(float(d)) for m, d in zip(names, row)}}
                     for n, row in zip(names, matrix)], ["name", *names])
    return path


def node_distances(nodes, transforms, level: int, *, size: bool = True,
                   batch: int = 64) -> np.ndarray:
    """The (n, n) symmetric :func:`~fowljax.core.correspond.node_distance` of every pair
    of fitted ``nodes`` (n, nodes, 3; each in its SAI's frame) under the all-pairs
    ``transforms`` (n, n, 3, 3) of :func:`~fowljax.sai.reconstruct.match_all`; ``size``: the
    form distance (else the shape distance). ``batch`` pairs per jitted call."""
    nodes = np.asarray(nodes, np.float64)
    n = len(nodes)
    i, j = np.triu_indices(n, 1)
    out = np.zeros((n, n))
    for k in range(0, len(i), batch):
        a, b = i[k:k + batch], j[k:k + batch]
        pad = batch - len(a)  # one compiled size
        a_p, b_p = np.concatenate([a, np.repeat(a[-1:], pad)]), np.concatenate(
            [b, np.repeat(b[-1:], pad)])
        d = np.asarray(_node_distances(nodes[a_p], nodes[b_p], transforms[a_p, b_p], level,
                                       not size))[:len(a)]
        out[a, b] = out[b, a] = d
    return out


@functools.partial(jax.jit, static_argnums=(3, 4))
def _node_distances(nodes_a, nodes_b, transforms, level: int, scaled: bool):
    return jax.vmap(lambda a, b, t: node_distance(a, b, t, level, scaled=scaled))(
        nodes_a, nodes_b, transforms)


@functools.partial(jax.jit, static_argnums=2)
def resampled_sais(phis, transforms, level: int) -> jax.Array:
    """Every SAI ``phis[i]`` in the reference's node order, phi_i(T_i s_m) (one vmapped call
    of :func:`~fowljax.core.match.resample_sai`)."""
    return jax.vmap(resample_sai, (0, 0, None))(phis, transforms, level)


def read_sai_folder(folder: str | os.PathLike) -> tuple[list[tuple[str, dict]],
                                                        list[LoadFailure]]:
    """Every ``NAME.sai.npz`` in ``folder`` (sorted by name) read and checked by
    :func:`~fowljax.sai.reconstruct.read_sai`: ``(name, sai)`` of the good ones and a
    :class:`LoadFailure` for each unreadable one (skipped with a
    :class:`SkippedSpecimenWarning`). A missing folder, a folder without SAI files, one where
    no file is readable, or SAIs on different domes is a :class:`CohortError`."""
    from .reconstruct import read_sai

    root = Path(folder)
    if not root.is_dir():
        raise CohortError(f"{root}: SAI folder not found")
    paths = sorted(p for p in root.iterdir() if p.name.endswith(SAI_SUFFIX) and p.is_file())
    if not paths:
        raise CohortError(f"{root}: no {SAI_SUFFIX} files (write them with `fowljax sai`)")
    sais, failures = [], []
    for path in paths:
        try:
            sais.append((path.name[:-len(SAI_SUFFIX)], read_sai(path)))
        except SaiFileError as exc:
            warnings.warn(f"skipped {exc}", SkippedSpecimenWarning, stacklevel=2)
            failures.append(LoadFailure(str(path), str(exc)))
    if not sais:
        raise CohortError(f"{root}: none of the {len(paths)} SAI files is readable")
    levels = [int(sai["level"]) for _, sai in sais]
    common = max(sorted(set(levels)), key=levels.count)  # the most common (lowest on a tie)
    for (name, _), level in zip(sais, levels):
        if level != common:
            raise CohortError(f"{root / (name + SAI_SUFFIX)}: dome level {level}, but "
                              f"{levels.count(common)} other SAI(s) are level {common}; all "
                              "SAIs must be fitted on one dome")
    return sais, failures


def groups_of_sais(names: Sequence[str], table: Mapping[str, str], where: str,
                   known: Sequence[str] | None = None) -> list[str]:
    """The group of each of ``names`` from the ``{name: group}`` ``table`` read from
    ``where`` (:func:`~fowljax.section.cluster.groups_for`: a name without a group is a
    :class:`~fowljax.section.cluster.TableError`); a table entry for a specimen not among ``known``
    (default ``names``) is a :class:`CohortError`."""
    known = set(names if known is None else known)
    unknown = [n for n in table if n not in known]
    if unknown:
        shown = ", ".join(unknown[:10]) + (" ..." if len(unknown) > 10 else "")
        raise CohortError(f"{where}: {len(unknown)} specimen(s) in the group table have no "
                          f"SAI file: {shown}")
    return groups_for(names, dict(table), where)


def compare_folder(folder: str | os.PathLike, groups_csv: str | os.PathLike,
                   out_dir: str | os.PathLike, *, section: SectionSettings | None = None,
                   inverse: InverseSettings | None = None,
                   compare: CompareSettings | None = None, mirror: bool = False,
                   typical: bool = True, progress: Callable | None = None) -> CompareResult:
    """``fowljax compare DIR --groups G.csv -o OUT``: :func:`read_sai_folder`, the groups of
    the readable SAIs (:func:`groups_of_sais`; a skipped file's name may stay in the table),
    :func:`compare_sais`, and ``OUT/compare.json`` (names, groups, level, mirror, the
    agreement figures, the typical shapes' solves, the skipped files). ``progress(total)``:
    a context manager whose ``update(label, n=1)`` follows the work (e.g.
    ``lambda total: Progress("compare", total)``). Fewer than 3 readable SAIs is a
    :class:`CohortError`."""
    sais, skipped = read_sai_folder(folder)
    names = [n for n, _ in sais]
    all_names = names + [Path(f.path).name[:-len(SAI_SUFFIX)] for f in skipped]
    groups = groups_of_sais(names, read_groups_csv(groups_csv), str(groups_csv), all_names)
    if len(sais) < 3:
        raise CohortError(f"{folder}: comparing needs at least 3 readable SAIs, found "
                          f"{len(sais)} ({len(skipped)} skipped)")
    total = len(names) + (len(set(groups)) if typical else 0)
    with progress(total) if progress is not None else contextlib.nullcontext() as bar:
        result = compare_sais(sais, groups, out_dir, section=section, inverse=inverse,
                              compare=compare,
                              mirror=mirror, typical=typical,
                              progress=None if bar is None else bar.update)
    result = dataclasses.replace(result, skipped=tuple(skipped))
    summary = {"specimens": list(result.names), "groups": dict(zip(result.names, groups)),
               "level": result.level, "pairs": result.n_pairs, "mirror": result.mirror,
               **result.info(),
               "skipped": [{"file": f.path, "reason": f.reason} for f in skipped]}
    path = Path(out_dir) / "compare.json"
    write_bytes_atomic(path, json.dumps(summary, indent=1).encode())
    return dataclasses.replace(result, files=[*result.files, path])
