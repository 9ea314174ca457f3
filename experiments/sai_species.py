"""Which SAI comparison separates real species: the five-species finch cohort (C.flaveola,
E.campestris, G.Fortis, L.violacea, T.Bicolor; 25 skulls), every skull in a random pose
(a rotation and a shift of ten diagonals; sizes kept: size is part of the evidence),
fitted at dome ``--level``.

Methods (each a distance matrix; leave-one-out nearest-neighbour accuracy, and the ARI of
its UPGMA and Ward trees cut at k = 5 against the species):

- ``sai``: the thesis's distance, mean |phi_A - phi_B(T s)| at the best rotation (4.4);
- ``sai_smoothed``: the same at the matched rotation, averaged over the SAI smoothed by
  0, 4, 16 and 64 rounds (multi-scale SAIs);
- ``sai_pca``: every SAI resampled in the medoid's node order, PCA (90 % of the variance),
  Euclidean distance between the scores (the thesis's vectors);
- ``sai_pca_mean``: the same with the SAIs smoothed and their rotations refined to their
  own mean (the main job's ``vectors``, :func:`fowljax.sai.compare.matched_vectors`);
- ``nodes_form`` / ``nodes_shape``: the dense correspondence the match gives (node m of A
  with B's fitted surface at T s_m, and back), Procrustes distance of the fitted node
  positions (:func:`fowljax.core.correspond.node_distance`: ``form`` the RMS after the best
  rotation over the mean centroid size, the main job's default; ``shape`` each scaled to
  unit centroid size first);
- ``size``: the difference of log centroid size alone (what the form distance adds to);
- ``nodes_gpa``: the nodes resampled in the medoid's order, generalised Procrustes, the
  Euclidean distance of the aligned shapes (Procrustes shape space, tangent distance);
- ``icp``: the baseline beside the SAI, no SAI at all: each skull scaled to unit bounding-box
  diagonal, ICP (point to point, 40 steps) from the four proper principal-axis frames,
  symmetric mean closest-point distance on 3000 area samples.

``--cohort heldout``: five other species (C.Pallidus, C.Psittacula, M.nigra, P.Crassirostris,
T.olivacea; 20 skulls), none of which was looked at when the defaults were picked.

Fits are cached in ``OUT/sai_species/`` (``--refit`` to redo). Writes
``OUT/sai_species_COHORT.csv``; prints the table. Run (about 4 minutes on 2 cores):
``JAX_PLATFORMS=cpu python experiments/sai_species.py [--cohort five] [--level 4]``
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import itertools
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from fowljax.sai.compare import matched_vectors, node_distances, resampled_sais
from fowljax.config import data_dir, load_settings
from fowljax.core.correspond import matched_nodes
from fowljax.core.dome import simplex_mesh
from fowljax.core.linkage import linkage
from fowljax.core.frame import to_frame
from fowljax.core.match import smooth_sai
from fowljax.io import load_mesh, write_csv
from fowljax.data.mesh import Mesh, surface_samples
from fowljax.sai.reconstruct import match_all
from fowljax.sai import fit_sais
from fowljax.section.metrics import adjusted_rand_index, nearest_neighbour_accuracy
from fowljax.section.trees import cut_tree, tree_from_linkage

COHORTS = {"five": ("C.flaveola", "E.campestris", "G.Fortis", "L.violacea", "T.Bicolor"),
           "heldout": ("C.Pallidus", "C.Psittacula", "M.nigra", "P.Crassirostris",
                       "T.olivacea")}


def cohort(species: tuple[str, ...], seed: int):
    """The skulls of ``species`` in random poses: ``(name, species, mesh)``."""
    rng = np.random.default_rng(seed)
    out = []
    for path in sorted((data_dir() / "finch-skulls").glob("*.stl")):
        group = next((s for s in species if path.stem.startswith(s)), None)
        if group is None or not path.stem[len(group):].isalpha():
            continue
        mesh = load_mesh(path)
        v = mesh.vertices
        diag = np.linalg.norm(np.ptp(v, axis=0))
        shift = 10 * diag * rng.normal(size=3) / np.sqrt(3)
        moved = v @ Rotation.random(random_state=rng).as_matrix().T + shift
        out.append((path.stem, group, Mesh(moved, mesh.triangles)))
    return out


def fitted(specimens, level: int, path: Path, refit: bool):
    """phi (n, nodes), canonical node positions (n, nodes, 3; unit diagonal) and scales."""
    if path.exists() and not refit:
        with np.load(path) as z:
            return z["phi"], z["nodes"], z["scale"], z["steps"]
    settings = dataclasses.replace(load_settings().sai, dome_level=level)
    fits = fit_sais([(n, m) for n, _, m in specimens], settings)
    phi = np.stack([f.phi for f in fits])
    nodes = np.stack([to_frame(f.positions, f.frame) for f in fits])
    scale = np.array([f.scale for f in fits])
    steps = np.array([f.steps for f in fits])
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez(path, phi=phi, nodes=nodes, scale=scale, steps=steps)
    return phi, nodes, scale, steps


@functools.partial(jax.jit, static_argnums=2)
def _resample_nodes(nodes, transforms, level: int):
    """Each specimen's nodes at T s_m of the reference's nodes s_m."""
    return jax.vmap(lambda p, t: matched_nodes(p, t, level))(nodes, transforms)


def gpa_distances(nodes, trans, medoid: int, level: int):
    """Generalised Procrustes of the nodes in the medoid's order; Euclidean distances."""
    x = np.asarray(_resample_nodes(jnp.asarray(nodes), jnp.asarray(trans[medoid]), level))
    x = x - x.mean(1, keepdims=True)
    x /= np.sqrt((x ** 2).sum((1, 2), keepdims=True))
    mean = x[medoid]
    for _ in range(20):
        for k in range(len(x)):
            u, _, vt = np.linalg.svd(x[k].T @ mean)
            d = np.diag([1, 1, np.sign(np.linalg.det(u @ vt))])
            x[k] = x[k] @ (u @ d @ vt)
        mean = x.mean(0)
        mean /= np.sqrt((mean ** 2).sum())
    flat = x.reshape(len(x), -1)
    return np.sqrt(((flat[:, None] - flat[None]) ** 2).sum(-1))


def smoothed_distances(phis, trans, level: int, rounds=(0, 4, 16, 64)):
    """Mean over the smoothing levels of mean |phi_A - phi_B(T s)| at the thesis's T."""
    nb = jnp.asarray(simplex_mesh(level).neighbours)
    n = len(phis)
    i, j = np.triu_indices(n, 1)
    d = np.zeros((n, n))
    for r in rounds:
        s = np.asarray(jax.vmap(lambda p: smooth_sai(p, nb, r))(jnp.asarray(phis)))
        b = np.asarray(resampled_sais(jnp.asarray(s[j]), jnp.asarray(trans[i, j]), level))
        d[i, j] += np.mean(np.abs(s[i] - b), axis=1) / len(rounds)
    return d + d.T


def pca_distances(phis, trans, medoid: int, level: int, compare, variance: float = 0.9):
    """Euclidean distances of the PCA scores (``variance`` kept) of the matched SAIs
    (:func:`fowljax.sai.compare.matched_vectors` by the ``compare`` settings)."""
    x = matched_vectors(phis, trans[medoid], level, compare)[1]
    x = x - x.mean(0)
    u, s, _ = np.linalg.svd(x, full_matrices=False)
    k = int(np.searchsorted(np.cumsum(s ** 2) / (s ** 2).sum(), variance)) + 1
    scores = u[:, :k] * s[:k]
    return np.sqrt(((scores[:, None] - scores[None]) ** 2).sum(-1))


def _principal(p):
    c = p.mean(0)
    w, v = np.linalg.eigh(np.cov((p - c).T))
    return c, v[:, ::-1]


def icp_distances(specimens, n_samples: int = 3000, steps: int = 40):
    clouds = []
    for _, _, m in specimens:
        p = surface_samples(m.vertices, m.triangles, n_samples, seed=0)
        p = (p - p.mean(0)) / np.linalg.norm(np.ptp(p, axis=0))
        c, axes = _principal(p)
        clouds.append((p - c) @ axes)  # in principal axes
    trees = [cKDTree(p) for p in clouds]
    flips = [np.diag(s) for s in ((1, 1, 1), (1, -1, -1), (-1, 1, -1), (-1, -1, 1))]
    n = len(clouds)
    d = np.zeros((n, n))
    for i, j in itertools.combinations(range(n), 2):
        best = np.inf
        for f in flips:
            src = clouds[i] @ f
            r, t = np.eye(3), np.zeros(3)
            for _ in range(steps):
                moved = src @ r.T + t
                _, idx = trees[j].query(moved)
                q = clouds[j][idx]
                mc, qc = moved.mean(0), q.mean(0)
                u, _, vt = np.linalg.svd((moved - mc).T @ (q - qc))
                dr = (u @ np.diag([1, 1, np.sign(np.linalg.det(u @ vt))]) @ vt).T
                r, t = dr @ r, dr @ (t - mc) + qc
            moved = src @ r.T + t
            ab = trees[j].query(moved)[0].mean()
            ba = cKDTree(moved).query(clouds[j])[0].mean()
            best = min(best, 0.5 * (ab + ba))
        d[i, j] = d[j, i] = best
    return d


def scores(d, species):
    """Leave-one-out accuracy and the ARI of the UPGMA and Ward trees cut at k."""
    out = [nearest_neighbour_accuracy(species, distances=d)]
    for method in ("upgma", "ward"):
        sol = linkage(jnp.asarray(d), method)
        tree = tree_from_linkage([str(k) for k in range(len(d))], np.asarray(sol.merges),
                                 np.asarray(sol.heights))
        out.append(adjusted_rand_index(species, cut_tree(tree, len(set(species)))))
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--level", type=int, default=4)
    parser.add_argument("--out", type=Path, default=Path("experiments/out"))
    parser.add_argument("--seed", type=int, default=23)
    parser.add_argument("--refit", action="store_true")
    parser.add_argument("--cohort", choices=list(COHORTS), default="five",
                        help="five: the species the defaults were picked on; heldout: five "
                             "other species (four skulls each)")
    args = parser.parse_args()
    specimens = cohort(COHORTS[args.cohort], args.seed)
    species = [s for _, s, _ in specimens]
    cache = args.out / "sai_species" / f"{args.cohort}_level{args.level}"
    phis, nodes, scale, steps = fitted(specimens, args.level, cache / "fits.npz", args.refit)
    dist, trans = match_all(phis, args.level)
    medoid = int(np.argmin(dist.sum(1)))
    compare = load_settings().compare
    centred = nodes - nodes.mean(1, keepdims=True)
    cs = scale * np.sqrt((centred ** 2).sum(2).mean(1))  # centroid sizes
    methods = {
        "sai": dist,
        "sai_smoothed": smoothed_distances(phis, trans, args.level),
        "sai_pca": pca_distances(phis, trans, medoid, args.level, dataclasses.replace(
            compare, vector_reference="medoid", vector_smoothing=0)),
        "sai_pca_mean": pca_distances(phis, trans, medoid, args.level, compare),
        "nodes_shape": node_distances(nodes, trans, args.level, size=False),
        "nodes_form": node_distances(nodes * scale[:, None, None], trans, args.level),
        "nodes_gpa": gpa_distances(nodes, trans, medoid, args.level),
        "size": np.abs(np.log(cs)[:, None] - np.log(cs)[None]),
        "icp": icp_distances(specimens),
    }
    np.savez(cache / "distances.npz", species=np.array(species), **methods)
    rows = []
    for name, d in methods.items():
        loo, upgma, ward = scores(d, species)
        rows.append({"method": name, "loo": round(loo, 2), "ari_upgma": round(upgma, 2),
                     "ari_ward": round(ward, 2)})
    args.out.mkdir(parents=True, exist_ok=True)
    write_csv(args.out / f"sai_species_{args.cohort}.csv", rows, list(rows[0]))
    print(f"fits: steps {steps.min()}-{steps.max()}")
    print("| method | leave-one-out | ARI, UPGMA (k = 5) | ARI, Ward (k = 5) |")
    print("| --- | --- | --- | --- |")
    for row in rows:
        print("| " + " | ".join(str(v) for v in row.values()) + " |")


if __name__ == "__main__":
    main()
