"""How much an SAI fit moves when its input is rounded as an STL file rounds it: four real
finch skulls, each beside a copy under a random rotation and a shift of ten diagonals with
its coordinates rounded to float32 (what writing that copy as STL does: about 1e-7 of its
size), fitted together at dome ``--level`` under several settings.

Per skull and setting: the mean and largest |phi - phi_copy| over the nodes (rad) and the RMS
distance between the two fits' nodes in their canonical frames (units of the diagonal). In
exact arithmetic the two would be equal (the fit runs in each model's canonical frame); what
is left is what the fit makes of a 1e-7 change. Then where it grows: the node RMS after a
given number of fitting steps (no stop rule, no regularisation), and after 200 fitting
steps and a given number of regularisation steps.

Writes ``OUT/fit_sensitivity.csv`` and ``OUT/fit_divergence.csv``; prints both tables. Run
(about 12 minutes on 2 cores, most of it the triangle closest points):
``JAX_PLATFORMS=cpu python experiments/fit_sensitivity.py [--level 4] [--out DIR]``
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

import jax
import numpy as np
from scipy.spatial.transform import Rotation

from fowljax.config import data_dir, load_settings
from fowljax.core.frame import to_frame
from fowljax.io import load_mesh, write_csv
from fowljax.data.mesh import Mesh
from fowljax.sai import fit_sais

SKULLS = ("G.FortisA", "C.flaveolaA", "T.BicolorA", "L.violaceaA")
SETTINGS = {"shipped": {}, "no regularisation phase": {"regularise_steps": 0},
            "triangle closest points": {"closest_point": "triangle"},
            "float64": {"precision": "float64"},
            "triangle, float64": {"closest_point": "triangle", "precision": "float64"}}


def pairs(seed: int) -> list[tuple[str, Mesh]]:
    """Each skull, then its rotated, shifted, float32-rounded copy."""
    rng = np.random.default_rng(seed)
    out = []
    for name in SKULLS:
        mesh = load_mesh(data_dir() / "finch-skulls" / f"{name}.stl")
        v = mesh.vertices
        turn = Rotation.random(random_state=rng).as_matrix()
        shift = 10 * np.linalg.norm(np.ptp(v, axis=0)) * rng.normal(size=3) / np.sqrt(3)
        moved = v @ turn.T + shift
        out += [(name, mesh),
                (f"{name} copy", Mesh(moved.astype(np.float32).astype(np.float64),
                                      mesh.triangles))]
    return out


def node_rms(fits) -> list[float]:
    """Per skull: RMS distance of its fit's nodes from its copy's, in canonical frames."""
    return [float(np.sqrt(((to_frame(a.positions, a.frame) - to_frame(b.positions, b.frame))
                           ** 2).sum(1).mean())) for a, b in zip(fits[::2], fits[1::2])]


def divergence(specimens, base) -> list[dict]:
    """Node RMS between each skull's and its copy's fits after n fitting steps, and after
    200 fitting steps and n regularisation steps."""
    free = dataclasses.replace(base, stall_tolerance=0.0, stop_error=0.0)
    runs = [("fit", n, dict(max_steps=n, regularise_steps=0))
            for n in (1, 10, 30, 100, 200, 1000)]
    runs += [("fit 200, regularise", n, dict(max_steps=200, regularise_steps=n))
             for n in (100, 500, 2000, 4000)]
    rows = []
    for phase, n, change in runs:
        gaps = node_rms(fit_sais(specimens, dataclasses.replace(free, **change)))
        rows.append({"phase": phase, "steps": n,
                     **{skull: f"{g:.2g}" for skull, g in zip(SKULLS, gaps)}})
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--level", type=int, default=4)
    parser.add_argument("--out", type=Path, default=Path("experiments/out"))
    parser.add_argument("--seed", type=int, default=5)
    args = parser.parse_args()
    jax.config.update("jax_enable_x64", True)  # so "float64" is what it says
    specimens = pairs(args.seed)
    base = dataclasses.replace(load_settings().sai, dome_level=args.level)
    rows = []
    for label, change in SETTINGS.items():
        t0 = time.perf_counter()
        fits = fit_sais(specimens, dataclasses.replace(base, **change))
        seconds = time.perf_counter() - t0
        for a, b, gap in zip(fits[::2], fits[1::2], node_rms(fits)):
            dphi = np.abs(a.phi - b.phi)
            rows.append({"setting": label, "skull": a.name,
                         "mean_dphi_rad": f"{dphi.mean():.3g}",
                         "max_dphi_rad": f"{dphi.max():.3g}",
                         "node_rms_of_diagonal": f"{gap:.3g}",
                         "batch_seconds": f"{seconds:.0f}"})
    args.out.mkdir(parents=True, exist_ok=True)
    write_csv(args.out / "fit_sensitivity.csv", rows, list(rows[0]))
    print("| setting | skull | mean abs dphi (rad) | max abs dphi (rad) | node RMS (diagonal) |")
    print("| --- | --- | --- | --- | --- |")
    for r in rows:
        print(f"| {r['setting']} | {r['skull']} | {r['mean_dphi_rad']} | {r['max_dphi_rad']} | "
              f"{r['node_rms_of_diagonal']} |")
    steps = divergence(specimens, base)
    write_csv(args.out / "fit_divergence.csv", steps, list(steps[0]))
    print("\n| phase | steps | " + " | ".join(SKULLS) + " |")
    print("| --- | --- |" + " --- |" * len(SKULLS))
    for r in steps:
        print(f"| {r['phase']} | {r['steps']} | " + " | ".join(r[s] for s in SKULLS) + " |")


if __name__ == "__main__":
    main()
