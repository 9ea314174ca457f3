"""The clustering stage: PCA of feature vectors, the thesis's weighted scores, a tree by
centroid linkage (or UPGMA, Ward, neighbour joining), bootstrap clade support, the variance
decomposition of Table 3.3 and agreement with known groups (thesis 3.1.5-3.1.6, 3.2;
SPEC 2.5-2.6), with the tables and figures written to a folder.

Three inputs, one function (:func:`cluster_features`):

- ``features`` (n, m): rows are specimens (profile heights or curvatures, SAI vectors ...);
  PCA by the Jacobi method, the first ``n_components`` weighted scores cluster.
- ``scores`` (n, k) + ``proportions`` (k,) in percent: published PC scores (a table from a
  paper), weighted and clustered the same way; no eigenvalues or eigenvectors.
- ``distances`` (n, n): a precomputed dissimilarity (e.g. SAI matching errors), clustered
  directly; ``centroid`` and ``ward`` then assume it is Euclidean. No PCA, no variance
  table, no bootstrap (there are no columns to resample).

Bootstrap (beyond the thesis): each replicate resamples the columns with replacement (the
features, so PCA is redone; or the weighted-score columns of a published table), rebuilds the
tree, and a clade's support is the fraction of replicates holding the same leaf set (for NJ,
the same split). Agreement: the tree is cut into k = number of groups clusters for the
adjusted Rand index; leave-one-out nearest-neighbour accuracy uses the space the tree was
built from (weighted scores, or the distances).
"""

from __future__ import annotations

import dataclasses
import functools
import os
import warnings
from pathlib import Path
from typing import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from ..data.cohort import read_groups_csv
from ..core.results import RESULTS
from ..core.linkage import (LINKAGE_METHODS, bootstrap_support, clade_words,
                            euclidean_distances, neighbour_joining)
from ..core.linkage import linkage as agglomerate
from ..core.pca import pca, variance_decomposition
from ..errors import FowljaxError, FowljaxWarning
from ..io import write_bytes_atomic, write_csv
from ..io.files import read_csv_rows
from ..io.landmarks import read_markups_folder, read_tps
from .metrics import adjusted_rand_index, nearest_neighbour_accuracy
from .trees import (Tree, cut_tree, figure_png, newick, plot_dendrogram, tree_from_linkage,
                    tree_from_nj, with_support)

__all__ = ["LINKAGES", "TableError", "ClusterWarning", "ClusterResult", "ClusterOptions",
           "cluster_features", "cluster_options", "write_cluster_outputs", "cluster_files",
           "read_table_csv", "read_distances_csv", "parse_proportions", "groups_for"]

LINKAGES = LINKAGE_METHODS + ("nj",)


class TableError(FowljaxError, ValueError):
    """A feature, score or distance table (or a clustering option) is unusable; the message
    names the file, line and column."""


class ClusterWarning(FowljaxWarning):
    """The clustering ran but something deserves a look (Jacobi not converged)."""


@dataclasses.dataclass(frozen=True, eq=False)
class ClusterResult:
    """What :func:`cluster_features` found. Arrays are NumPy; ``None`` where the input
    does not allow it (no eigenvalues from published scores, nothing but the tree and
    agreement from distances). ``variance`` holds ``total``, ``between``, ``within`` (k,),
    ``group_sizes`` (g,), ``group_means`` and ``group_sums_of_squares`` (g, k)."""

    names: tuple[str, ...]
    source: str                       # "features", "scores" or "distances"
    linkage: str
    n_components: int | None
    groups: tuple[str, ...] | None
    group_names: tuple[str, ...] | None
    feature_names: tuple[str, ...] | None
    eigenvalues: np.ndarray | None    # (q,) scatter-matrix eigenvalues (thesis convention)
    proportions: np.ndarray | None    # (q,) percent
    cumulative: np.ndarray | None     # (q,) percent
    components: np.ndarray | None     # (m, k) eigenvectors as columns
    scores: np.ndarray | None         # (n, k)
    weighted_scores: np.ndarray | None  # (n, k)
    distances: np.ndarray             # (n, n) what the tree was built from
    tree: Tree
    variance: dict | None
    k: int | None                     # clusters cut for the ARI (= number of groups)
    cut_labels: np.ndarray | None
    ari: float | None
    loo_accuracy: float | None
    bootstrap_replicates: int
    seed: int
    pca_steps: int | None
    pca_result: RESULTS | None

    @property
    def inversions(self) -> int:
        return len(self.tree.inversions)


@dataclasses.dataclass(frozen=True)
class ClusterOptions:
    """How :func:`cluster_features` analyses a table: ``n_components`` principal components,
    the tree's ``linkage`` (:data:`LINKAGES`), ``bootstrap_replicates`` (0: none) run in
    vmapped batches of ``batch_size`` with their PCA by ``bootstrap_solver`` ("jacobi", or
    "lapack": ``jnp.linalg.eigh``, much faster on CPU; the tree does not depend on it beyond
    round-off) seeded by ``seed``, and the Jacobi solver's ``jacobi_tolerance`` and
    ``jacobi_max_steps``. :func:`cluster_options` reads them from ``[section]``."""

    n_components: int
    linkage: str
    bootstrap_replicates: int
    jacobi_tolerance: float
    jacobi_max_steps: int
    seed: int
    bootstrap_solver: str
    batch_size: int = 100


def cluster_options(section, **changes) -> ClusterOptions:
    """The :class:`ClusterOptions` of ``Settings.section``, with ``changes`` applied."""
    options = ClusterOptions(n_components=section.n_components, linkage=section.linkage,
                             bootstrap_replicates=section.bootstrap_replicates,
                             jacobi_tolerance=section.jacobi_tolerance,
                             jacobi_max_steps=section.jacobi_max_steps,
                             seed=section.bootstrap_seed,
                             bootstrap_solver=section.bootstrap_solver)
    return dataclasses.replace(options, **changes)


def groups_for(names: Sequence[str], table: dict[str, str], where: str = "groups") -> list[str]:
    """The group of each name from a ``{name: group}`` table; every name must be listed."""
    missing = [s for s in names if s not in table]
    if missing:
        shown = ", ".join(missing[:10]) + (" ..." if len(missing) > 10 else "")
        raise TableError(f"{where}: {len(missing)} specimen(s) have no group: {shown}")
    return [table[s] for s in names]


@functools.lru_cache(maxsize=32)
def _bootstrap_runner(kind: str, method: str, n_components: int | None, tol: float,
                      sweeps: int, replicates: int, batch_size: int, solver: str = "jacobi"):
    """A jitted ``(data, key, reference) -> support (c,)`` of the reference clades in the
    bootstrap trees, each built as the main analysis builds its tree (cached, so repeated
    calls do not recompile)."""

    def points(data):
        if kind == "features":
            return pca(data, n_components, tol=tol, max_steps=sweeps,
                       solver=solver).weighted_scores
        return data

    def members(data):
        p = points(data)
        d = euclidean_distances(p)
        if method == "nj":
            return neighbour_joining(d).members
        return agglomerate(d, method).members

    return jax.jit(lambda x, key, reference: bootstrap_support(
        x, key, members, reference, n_replicates=replicates, batch_size=batch_size,
        unrooted=method == "nj"))


def _check_matrix(x, what: str, n: int | None = None) -> np.ndarray:
    x = np.asarray(x, dtype=np.float64)
    if x.ndim != 2:
        raise TableError(f"{what} must be a 2-D table, got shape {x.shape}")
    if n is not None and x.shape[0] != n:
        raise TableError(f"{what} has {x.shape[0]} rows for {n} names")
    bad = np.argwhere(~np.isfinite(x))
    if len(bad):
        i, j = bad[0]
        raise TableError(f"{what}: non-finite value at row {i + 1}, column {j + 1}")
    return x


def cluster_features(names: Sequence[str], features=None, *, scores=None, proportions=None,
                     distances=None, groups: Sequence[str] | None = None,
                     feature_names: Sequence[str] | None = None,
                     options: ClusterOptions) -> ClusterResult:
    """Cluster specimens from ``features``, or published ``scores`` + ``proportions``, or
    ``distances`` (exactly one; module docstring) as ``options`` say. ``groups``: each
    specimen's known group (for the variance table, the ARI and the leave-one-out
    accuracy)."""
    n_components, linkage = options.n_components, options.linkage
    bootstrap_replicates, seed = options.bootstrap_replicates, options.seed
    jacobi_tolerance, jacobi_max_steps = options.jacobi_tolerance, options.jacobi_max_steps
    batch_size, bootstrap_solver = options.batch_size, options.bootstrap_solver
    names = tuple(str(s) for s in names)
    n = len(names)
    method = linkage
    if method not in LINKAGES:
        raise TableError(f"linkage must be one of {', '.join(LINKAGES)}, got {method!r}")
    given = [features is not None, scores is not None, distances is not None]
    if sum(given) != 1:
        raise TableError("give exactly one of features, scores (+ proportions) or distances")
    if (scores is None) != (proportions is None):
        raise TableError("scores and proportions go together")
    if n < 2 + (method == "nj"):
        raise TableError(f"need at least {2 + (method == 'nj')} specimens, got {n}")
    if len(set(names)) != n:
        raise TableError("specimen names must be unique")
    if groups is not None:
        groups = tuple(str(g) for g in groups)
        if len(groups) != n:
            raise TableError(f"{len(groups)} groups for {n} specimens")
    if bootstrap_replicates < 0:
        raise TableError(f"bootstrap_replicates must be >= 0, got {bootstrap_replicates}")
    tol, sweeps = float(jacobi_tolerance), int(jacobi_max_steps)

    eig = prop = cum = comps = raw = weighted = None
    pca_steps = pca_result = None
    k = None
    if features is not None:
        source = "features"
        x = _check_matrix(features, "features", n)
        q = min(x.shape)
        if not 1 <= n_components <= q:
            raise TableError(f"n_components = {n_components} must be in 1..{q} for "
                             f"{x.shape[0]} specimens x {x.shape[1]} features (the command "
                             f"takes --pcs N; [section] n_components in a --config file)")
        k = n_components
        sol = pca(jnp.asarray(x), k, tol=tol, max_steps=sweeps)
        pca_result = RESULTS(int(sol.result))
        if pca_result in (RESULTS.nonfinite, RESULTS.degenerate_input):
            raise TableError(f"PCA failed: {pca_result.message} (features without variance?)")
        if pca_result != RESULTS.successful:
            warnings.warn(f"Jacobi PCA: {pca_result.message} ({sweeps} sweeps)", ClusterWarning,
                          stacklevel=2)
        pca_steps = int(sol.steps)
        eig, prop, cum = (np.asarray(a) for a in (sol.eigenvalues, sol.proportions,
                                                  sol.cumulative))
        comps, raw, weighted = (np.asarray(a) for a in (sol.components, sol.scores,
                                                        sol.weighted_scores))
        data = x
    elif scores is not None:
        source = "scores"
        s = _check_matrix(scores, "scores", n)
        p = np.asarray(proportions, dtype=np.float64).reshape(-1)
        if not 1 <= n_components <= s.shape[1]:
            raise TableError(f"n_components = {n_components} must be in 1..{s.shape[1]} "
                             f"(the score columns)")
        k = n_components
        if len(p) < k:
            raise TableError(f"{len(p)} proportions for {k} components")
        if np.any(~np.isfinite(p)) or np.any(p < 0):
            raise TableError("proportions must be finite and non-negative (percent)")
        raw, prop = s[:, :k], p
        cum = np.cumsum(p)
        weighted = raw * p[None, :k]
        data = weighted
    else:
        source = "distances"
        d = _check_matrix(distances, "distances", n)
        if d.shape != (n, n):
            raise TableError(f"distances must be ({n}, {n}), got {d.shape}")
        if not np.allclose(d, d.T, rtol=1e-10, atol=1e-12 * max(np.abs(d).max(), 1e-300)):
            raise TableError("distances must be symmetric")
        if np.any(np.abs(np.diag(d)) > 0) or np.any(d < 0):
            raise TableError("distances must be non-negative with a zero diagonal")
        data = None

    dist = np.asarray(euclidean_distances(jnp.asarray(weighted))) if data is not None else d
    if method == "nj":
        nj = neighbour_joining(jnp.asarray(dist))
        tree = tree_from_nj(names, np.asarray(nj.joins), np.asarray(nj.lengths),
                            np.asarray(nj.final), float(nj.final_length))
    else:
        sol_l = agglomerate(jnp.asarray(dist), method)
        tree = tree_from_linkage(names, np.asarray(sol_l.merges), np.asarray(sol_l.heights),
                                 np.asarray(sol_l.inversions))

    if bootstrap_replicates > 0 and data is not None:
        run = _bootstrap_runner(source, method, k, tol, sweeps, bootstrap_replicates,
                                batch_size, bootstrap_solver)
        tree = with_support(tree, _bootstrap_support(tree, run, jnp.asarray(data),
                                                     jax.random.PRNGKey(seed),
                                                     unrooted=method == "nj"))

    variance = cut = ari = None
    n_groups = loo = None
    group_names = None
    if groups is not None:
        group_names = tuple(dict.fromkeys(groups))
        n_groups = len(group_names)
        index = np.array([group_names.index(g) for g in groups])
        if weighted is not None:
            vt = variance_decomposition(jnp.asarray(weighted), jnp.asarray(index), n_groups)
            variance = {f.name: np.asarray(getattr(vt, f.name))
                        for f in dataclasses.fields(vt)}
        cut = cut_tree(tree, n_groups)
        ari = adjusted_rand_index(groups, cut)
        loo = nearest_neighbour_accuracy(groups, distances=dist)
    return ClusterResult(
        names=names, source=source, linkage=method, n_components=k, groups=groups,
        group_names=group_names,
        feature_names=None if feature_names is None else tuple(map(str, feature_names)),
        eigenvalues=eig, proportions=prop, cumulative=cum, components=comps, scores=raw,
        weighted_scores=weighted, distances=dist, tree=tree, variance=variance, k=n_groups,
        cut_labels=cut, ari=ari, loo_accuracy=loo, bootstrap_replicates=(
            bootstrap_replicates if data is not None else 0), seed=seed,
        pca_steps=pca_steps, pca_result=pca_result)


def _bootstrap_support(tree: Tree, run: Callable, data, key, *, unrooted: bool) -> np.ndarray:
    """Support (n_nodes,) of every internal non-root node of ``tree`` in the bootstrap
    trees of ``run`` (:func:`_bootstrap_runner`); NaN elsewhere."""
    nodes = [v for v in tree.internal if v != tree.root]
    support = np.full(tree.n_nodes, np.nan)
    if not nodes:
        return support
    reference = clade_words(jnp.asarray(tree.clade_members()[nodes]), unrooted=unrooted)
    support[nodes] = np.asarray(run(data, key, reference))
    return support


# ---------------------------------------------------------------------------- tables (host)

def _fmt(x) -> str:
    return "" if x is None or (isinstance(x, float) and np.isnan(x)) else repr(float(x))


def write_cluster_outputs(result: ClusterResult, out_dir: str | os.PathLike, *,
                          title: str | None = None, figures: bool = True) -> list[Path]:
    """Write ``pca.csv`` (component, eigenvalue, proportion, cumulative), ``loadings.csv``
    (each feature's weight in each component: the eigenvectors, one row per feature),
    ``scores.csv``,
    ``weighted_scores.csv``, ``variance.csv``, ``distances.csv``, ``agreement.csv``,
    ``tree.nwk`` and, with ``figures``, ``dendrogram.png``, ``eigenvectors.png`` (PC1-PC3
    loadings against feature index, Fig. 3.8/3.9/3.12/3.13) and ``scatter.png`` (PC1-PC2 by
    group, Fig. 3.11) — each where the input allows. Returns the paths written."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    r = result
    paths: list[Path] = []
    pcs = [f"PC{j + 1}" for j in range(r.n_components or 0)]

    if r.proportions is not None:
        q = len(r.proportions)
        rows = [{"component": f"PC{j + 1}",
                 "eigenvalue": _fmt(None if r.eigenvalues is None else r.eigenvalues[j]),
                 "proportion": _fmt(r.proportions[j]), "cumulative": _fmt(r.cumulative[j])}
                for j in range(q)]
        paths.append(out / "pca.csv")
        write_csv(paths[-1], rows, ["component", "eigenvalue", "proportion", "cumulative"])

    if r.components is not None:
        features = r.feature_names or tuple(str(i + 1) for i in range(len(r.components)))
        rows = [{"feature": f, **{c: repr(float(x)) for c, x in zip(pcs, row)}}
                for f, row in zip(features, r.components)]
        paths.append(out / "loadings.csv")
        write_csv(paths[-1], rows, ["feature"] + pcs)

    def per_specimen(path, matrix):
        cols = ["name"] + (["group"] if r.groups is not None else []) + pcs
        rows = []
        for i, name in enumerate(r.names):
            row = {"name": name, **{c: repr(float(v)) for c, v in zip(pcs, matrix[i])}}
            if r.groups is not None:
                row["group"] = r.groups[i]
            rows.append(row)
        write_csv(path, rows, cols)
        paths.append(path)

    if r.scores is not None:
        per_specimen(out / "scores.csv", r.scores)
    if r.weighted_scores is not None:
        per_specimen(out / "weighted_scores.csv", r.weighted_scores)
    if r.variance is not None:
        v = r.variance
        rows = [{"quantity": q, "group": "", **{c: repr(float(x)) for c, x in zip(pcs, v[q])}}
                for q in ("total", "between", "within")]
        for g, name in enumerate(r.group_names):
            for q, key in (("sum_of_squares", "group_sums_of_squares"),
                           ("mean", "group_means")):
                rows.append({"quantity": q, "group": name,
                             **{c: repr(float(x)) for c, x in zip(pcs, v[key][g])}})
        paths.append(out / "variance.csv")
        write_csv(paths[-1], rows, ["quantity", "group"] + pcs)

    paths.append(out / "distances.csv")
    write_csv(paths[-1], [{"name": a, **{b: repr(float(x)) for b, x in zip(r.names, row)}}
                          for a, row in zip(r.names, r.distances)], ["name", *r.names])
    agreement = [("linkage", r.linkage), ("source", r.source),
                 ("n_components", "" if r.n_components is None else r.n_components),
                 ("k", "" if r.k is None else r.k),
                 ("adjusted_rand_index", _fmt(r.ari)),
                 ("loo_nearest_neighbour_accuracy", _fmt(r.loo_accuracy)),
                 ("inversions", r.inversions),
                 ("bootstrap_replicates", r.bootstrap_replicates), ("seed", r.seed)]
    paths.append(out / "agreement.csv")
    write_csv(paths[-1], [{"measure": a, "value": b} for a, b in agreement],
              ["measure", "value"])
    if r.cut_labels is not None:
        paths.append(out / "clusters.csv")
        write_csv(paths[-1], [{"name": s, "group": g, "cluster": int(c)} for s, g, c in
                              zip(r.names, r.groups, r.cut_labels)], ["name", "group", "cluster"])

    paths.append(out / "tree.nwk")
    write_bytes_atomic(paths[-1], (newick(r.tree) + "\n").encode("utf-8"))
    if figures:
        paths.extend(_figures(r, out, title))
    return paths


def _figures(r: ClusterResult, out: Path, title: str | None) -> list[Path]:
    from matplotlib.figure import Figure

    paths = []
    label = {"centroid": "centroid linkage", "upgma": "UPGMA", "ward": "Ward",
             "nj": "neighbour joining (midpoint-rooted)"}[r.linkage]
    head = f"{title}: " if title else ""
    support = f", {r.bootstrap_replicates} bootstrap replicates" if r.bootstrap_replicates else ""
    fig = plot_dendrogram(r.tree, groups=r.groups, title=f"{head}{label}{support}",
                          xlabel="distance" if r.linkage != "nj" else "path length")
    paths.append(out / "dendrogram.png")
    write_bytes_atomic(paths[-1], figure_png(fig))
    if r.components is not None:
        shown = min(3, r.components.shape[1])
        fig = Figure(figsize=(7, 2.2 * shown + 0.5))
        axes = fig.subplots(shown, 1, squeeze=False)
        index = np.arange(1, r.components.shape[0] + 1)
        for j in range(shown):
            ax = axes[j, 0]
            ax.plot(index, r.components[:, j], lw=1.2)
            ax.axhline(0.0, color="0.6", lw=0.6)
            ax.set_ylabel(f"PC{j + 1} ({r.proportions[j]:.1f} %)")
        axes[-1, 0].set_xlabel("feature index")
        axes[0, 0].set_title(f"{head}eigenvectors")
        fig.tight_layout()
        paths.append(out / "eigenvectors.png")
        write_bytes_atomic(paths[-1], figure_png(fig))
    if r.scores is not None and r.scores.shape[1] >= 2:
        fig = Figure(figsize=(6, 5))
        ax = fig.subplots()
        groups = r.groups if r.groups is not None else ("",) * len(r.names)
        for g in dict.fromkeys(groups):
            sel = np.array([x == g for x in groups])
            ax.scatter(r.scores[sel, 0], r.scores[sel, 1], label=g or None, s=25)
        ax.set_xlabel(f"PC1 ({r.proportions[0]:.1f} %)")
        ax.set_ylabel(f"PC2 ({r.proportions[1]:.1f} %)")
        if r.groups is not None:
            ax.legend(fontsize=8, frameon=False)
        ax.set_title(f"{head}PC scores")
        fig.tight_layout()
        paths.append(out / "scatter.png")
        write_bytes_atomic(paths[-1], figure_png(fig))
    return paths


# ---------------------------------------------------------------------------- readers (host)

def read_table_csv(path: str | os.PathLike, *, what: str = "table",
                   skip: Sequence[str] = ("group",)) -> tuple[list[str], list[str], np.ndarray]:
    """``(names, columns, values)`` from a CSV whose header has a ``name`` column and numeric
    columns (``skip`` columns, e.g. ``group``, are ignored). Rows are specimens."""
    p = Path(path)
    rows = [r for r in read_csv_rows(p, what, TableError) if any(c.strip() for c in r)]
    if not rows:
        raise TableError(f"{p}: empty {what} table")
    header = [c.strip() for c in rows[0]]
    if "name" not in header:
        raise TableError(f"{p}: the header needs a 'name' column (got {', '.join(header)})")
    if len(set(header)) != len(header):
        raise TableError(f"{p}: repeated column names in the header")
    at = header.index("name")
    keep = [j for j, c in enumerate(header) if j != at and c not in skip]
    if not keep:
        raise TableError(f"{p}: no numeric columns besides 'name'")
    if len(rows) < 2:
        raise TableError(f"{p}: no data rows")
    names, values, seen = [], np.empty((len(rows) - 1, len(keep))), {}
    for i, row in enumerate(rows[1:]):
        line = i + 2
        if len(row) != len(header):
            raise TableError(f"{p}:{line}: {len(row)} cells for {len(header)} columns")
        name = row[at].strip()
        if not name:
            raise TableError(f"{p}:{line}: empty name")
        if name in seen:
            raise TableError(f"{p}:{line}: specimen {name!r} already on line {seen[name]}")
        seen[name] = line
        names.append(name)
        for jj, j in enumerate(keep):
            cell = row[j].strip()
            try:
                value = float(cell)
            except ValueError:
                raise TableError(f"{p}:{line}: column {header[j]!r} of {name!r}: "
                                 f"{cell!r} is not a number") from None
            if not np.isfinite(value):
                raise TableError(f"{p}:{line}: column {header[j]!r} of {name!r}: "
                                 f"{cell!r} is not finite")
            values[i, jj] = value
    return names, [header[j] for j in keep], values


def read_distances_csv(path: str | os.PathLike) -> tuple[list[str], np.ndarray]:
    """``(names, distances)`` from a square CSV: a ``name`` column, then one column per
    specimen in the same order as the rows (as ``distances.csv`` is written)."""
    names, columns, d = read_table_csv(path, what="distance", skip=())
    if columns != names:
        raise TableError(f"{path}: the columns must name the specimens in row order")
    return names, d


def parse_proportions(text: str | Sequence[float]) -> np.ndarray:
    """Proportions in percent from ``"35.86,24.03,..."`` (or a sequence)."""
    items = text.split(",") if isinstance(text, str) else list(text)
    try:
        values = np.array([float(str(v).strip()) for v in items])
    except ValueError:
        raise TableError(f"proportions must be comma-separated numbers, got {text!r}") from None
    if values.size == 0 or np.any(~np.isfinite(values)) or np.any(values < 0):
        raise TableError(f"proportions must be non-negative finite percentages, got {text!r}")
    return values


def cluster_files(out_dir: str | os.PathLike, *, features_csv=None, scores_csv=None,
                  proportions=None, distances_csv=None, groups_csv=None, title=None,
                  options: ClusterOptions) -> tuple[ClusterResult, list[Path]]:
    """Read the tables, run :func:`cluster_features` with ``options`` (e.g. from
    :func:`cluster_options`) and write the outputs; the CLI's ``fowljax cluster``."""
    if sum(x is not None for x in (features_csv, scores_csv, distances_csv)) != 1:
        raise TableError("give exactly one of a features, a scores or a distances table")
    if (scores_csv is None) != (proportions is None):
        raise TableError("--scores needs --proportions (and --proportions needs --scores)")
    inputs = {}
    landmark_input = features_csv is not None and (Path(features_csv).suffix.lower() == ".tps"
                                                   or Path(features_csv).is_dir())
    if landmark_input:  # each specimen's coordinates, flattened
        read = read_markups_folder if Path(features_csv).is_dir() else read_tps
        names, landmarks = read(features_csv)
        axes = "xyz"[:landmarks.shape[2]]
        columns = [f"{c}{j + 1}" for j in range(landmarks.shape[1]) for c in axes]
        inputs = dict(features=landmarks.reshape(len(names), -1), feature_names=columns)
    elif features_csv is not None:
        names, columns, x = read_table_csv(features_csv, what="features")
        inputs = dict(features=x, feature_names=columns)
    elif scores_csv is not None:
        names, _, s = read_table_csv(scores_csv, what="scores")
        inputs = dict(scores=s, proportions=parse_proportions(proportions))
    else:
        names, d = read_distances_csv(distances_csv)
        inputs = dict(distances=d)
    groups = None
    if groups_csv is not None:
        groups = groups_for(names, read_groups_csv(groups_csv), str(groups_csv))
    table = next(t for t in (features_csv, scores_csv, distances_csv) if t is not None)
    try:
        result = cluster_features(names, groups=groups, **inputs, options=options)
    except TableError as exc:
        raise TableError(f"{table}: {exc}") from None
    return result, write_cluster_outputs(result, out_dir, title=title)
