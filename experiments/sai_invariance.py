"""The same object in another pose gives the same SAI: for each real mesh of a set, copies
under a random rotation, a scale in [0.5, 2] and a translation of ten diagonals, a mirrored
copy, and a copy with its vertices and faces stored in another order, fitted together with
the originals (the settings' method, dome ``--level``), and every original against every
other of its set.

Per mesh: the SAI distance (thesis 4.4, mean |phi_A - phi_B(T s)|) to each copy and the
error of the rotation ``match`` recovers for the models (degrees; ``--mirror`` for the
mirrored copy), the largest node difference of the re-ordered copy's SAI (rad), and the
distance to the nearest other mesh of the set. Sets: ``meshes`` (the four of
``DATA/meshes``) and ``finches`` (five skulls of five species).

Writes ``OUT/sai_invariance.csv``; prints the table. Run:
``JAX_PLATFORMS=cpu python experiments/sai_invariance.py [--level 4] [--out DIR]``
(about 4 minutes on 2 cores at level 4).
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from fowljax.config import data_dir, load_settings
from fowljax.io import load_mesh, write_csv
from fowljax.data.mesh import Mesh
from fowljax.sai.reconstruct import match_fits
from fowljax.sai import fit_sais

SETS = {"meshes": ["meshes/libigl_bunny.off", "meshes/libigl_decimated-max.obj",
                   "meshes/os_goathead.obj", "meshes/os_skull_low_resolution.obj"],
        "finches": [f"finch-skulls/{n}.stl" for n in
                    ("G.FortisA", "C.flaveolaB", "T.BicolorC", "L.violaceaD", "E.campestrisE")]}


def _angle(a, b):
    return float(np.degrees(np.arccos(np.clip((np.trace(a.T @ b) - 1) / 2, -1, 1))))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--level", type=int, default=4)
    parser.add_argument("--out", type=Path, default=Path("experiments/out"))
    parser.add_argument("--seed", type=int, default=19)
    args = parser.parse_args()
    settings = dataclasses.replace(load_settings().sai, dome_level=args.level)
    rng = np.random.default_rng(args.seed)
    specimens, plan = [], []
    for key, names in SETS.items():
        for name in names:
            mesh = load_mesh(data_dir() / name)
            v, f = mesh.vertices, mesh.triangles
            diag = np.linalg.norm(np.ptp(v, axis=0))
            r, scale = Rotation.random(random_state=rng).as_matrix(), rng.uniform(0.5, 2.0)
            shift = 10 * diag * rng.normal(size=3) / np.sqrt(3)
            mirror = np.diag([1.0, -1.0, 1.0])
            perm = rng.permutation(len(v))
            reordered = Mesh(v[perm], np.argsort(perm)[f][rng.permutation(len(f))])
            plan.append((key, name, len(specimens), r, r @ mirror))
            specimens += [(name, mesh), (name + " copy", Mesh(scale * v @ r.T + shift, f)),
                          (name + " mirrored", Mesh(scale * v @ (r @ mirror).T + shift, f)),
                          (name + " reordered", reordered)]
    fits = fit_sais(specimens, settings)
    rows = []
    for key in SETS:
        mine = [p for p in plan if p[0] == key]
        pairs = [(p[2], q[2]) for p in mine for q in mine if p[2] < q[2]]
        nearest = {p[2]: np.inf for p in mine}
        for (i, j), m in zip(pairs, match_fits(fits, pairs, mirror=False)):
            nearest[i] = min(nearest[i], m["distance"])
            nearest[j] = min(nearest[j], m["distance"])
        copies = match_fits(fits, [(p[2], p[2] + 1) for p in mine], mirror=False)
        mirrored = match_fits(fits, [(p[2], p[2] + 2) for p in mine], mirror=True)
        for (_, name, i, r, rm), c, m in zip(mine, copies, mirrored):
            rows.append({
                "set": key, "mesh": Path(name).stem, "status": fits[i].status,
                "steps": fits[i].steps,
                "copy_distance": round(c["distance"], 5),
                "copy_rotation_error_deg": round(_angle(np.asarray(c["transform"]), r), 3),
                "mirrored_distance": round(m["distance"], 5),
                "mirrored_error_deg": round(_angle(np.asarray(m["transform"]), rm), 3),
                "reordered_max_dphi": float(np.abs(fits[i + 3].phi - fits[i].phi).max()),
                "nearest_other": round(nearest[i], 5)})
    args.out.mkdir(parents=True, exist_ok=True)
    write_csv(args.out / "sai_invariance.csv", rows, list(rows[0]))
    print("| " + " | ".join(rows[0]) + " |")
    print("|" + " --- |" * len(rows[0]))
    for row in rows:
        print("| " + " | ".join(str(v) for v in row.values()) + " |")


if __name__ == "__main__":
    main()
