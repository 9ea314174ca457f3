"""The same skulls in new poses give the same trees: the five-species finch cohort written
twice, each skull under a new random rotation and a shift of ten diagonals (and its vertices
and faces stored in a new order), each folder through
``fowljax run --specimens DIR --group-by species``, and every tree's cut at k = 5 compared
between the two runs (ARI; 1 = the same partition) and the largest difference of the
distance matrices behind them.

Writes ``OUT/stable_trees/pose1``, ``pose2`` (the folders and the runs) and
``OUT/stable_trees.csv``; prints the table. Run (about 8 minutes on 2 cores):
``JAX_PLATFORMS=cpu python experiments/stable_trees.py [--out DIR]``
"""

from __future__ import annotations

import argparse
import csv
import subprocess
import sys
from pathlib import Path

import numpy as np

from sai_species import COHORTS, cohort

from fowljax.io import save_mesh, write_csv
from fowljax.data.mesh import Mesh
from fowljax.section.metrics import adjusted_rand_index

TREES = ["section/heights", "section/curvatures", "section/size_free_heights",
         "section/semilandmarks", "compare/distances", "compare/vectors", "compare/nodes"]


def write_posed(folder: Path, seed: int) -> None:
    """The five-species cohort in random poses (:func:`sai_species.cohort`), each file with
    its vertices and faces in a new order."""
    rng = np.random.default_rng(seed)
    folder.mkdir(parents=True, exist_ok=True)
    for name, _, mesh in cohort(COHORTS["five"], seed):
        perm = rng.permutation(mesh.n_vertices)
        faces = np.argsort(perm)[mesh.triangles][rng.permutation(mesh.n_triangles)]
        save_mesh(Mesh(mesh.vertices[perm], faces), folder / f"{name}.stl")


def _clusters(path: Path) -> dict[str, str]:
    with path.open() as fh:
        return {r["name"]: r["cluster"] for r in csv.DictReader(fh)}


def _matrix(path: Path) -> np.ndarray:
    with path.open() as fh:
        rows = list(csv.reader(fh))[1:]
    return np.array([[float(x) for x in r[1:]] for r in rows])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=Path("experiments/out"))
    args = parser.parse_args()
    root = args.out / "stable_trees"
    runs = []
    for seed in (1, 2):
        folder, out = root / f"pose{seed}", root / f"run{seed}"
        write_posed(folder, seed)
        rc = subprocess.call([sys.executable, "-m", "fowljax", "run", "--specimens",
                              str(folder), "--group-by", "species", "-o", str(out),
                              "--progress", "quiet"])
        print(f"pose {seed}: fowljax run exited {rc}")
        runs.append(out)
    rows = []
    for tree in TREES:
        a, b = (_clusters(r / tree / "clusters.csv") for r in runs)
        names = sorted(a)
        da, db = (_matrix(r / tree / "distances.csv") for r in runs)
        rows.append({"tree": tree,
                     "ari_between_runs": round(adjusted_rand_index([a[n] for n in names],
                                                                   [b[n] for n in names]), 3),
                     "max_distance_difference": float(np.abs(da - db).max()),
                     "largest_distance": float(max(da.max(), db.max()))})
    write_csv(args.out / "stable_trees.csv", rows, list(rows[0]))
    print("| " + " | ".join(rows[0]) + " |\n|" + " --- |" * len(rows[0]))
    for row in rows:
        print("| " + " | ".join(f"{v:.3g}" if isinstance(v, float) else str(v)
                                for v in row.values()) + " |")


if __name__ == "__main__":
    main()
