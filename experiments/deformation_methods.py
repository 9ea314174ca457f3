"""Thesis Fig. 4.17-4.20: external error and edge-length variance against run time for the
four deformation methods (conventional, +spring force, +fast search, both).

    python experiments/deformation_methods.py [-o experiments/out] [--steps 1000]

Runs each method on a built-in cohort skull (gifu01) and on a real finch skull
(G.FortisA, from the data folder) and writes ``deformation_methods.png`` (error and
variance curves, one row per skull) and ``deformation_methods.csv`` (per method: time per
step, final mean node-to-vertex error, final exact point-to-triangle error, edge-length
variance and coefficient of variation).
"""

import argparse
import dataclasses
import os
from pathlib import Path

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import trimesh  # noqa: E402

from fowljax.config import data_dir, load_settings  # noqa: E402
from fowljax.io import load_mesh, write_csv  # noqa: E402
from fowljax.data.phantom import load_cohort_spec, phantom_skull, sample_skulls  # noqa: E402
from fowljax.sai import METHODS, fit_sais  # noqa: E402

LABELS = {"thesis": "conventional", "spring": "+ spring force", "fast": "+ fast search",
          "both": "spring force + fast search"}


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("-o", "--output", type=Path, default=Path("experiments/out"))
    parser.add_argument("--steps", type=int, default=1000)
    args = parser.parse_args()
    args.output.mkdir(parents=True, exist_ok=True)
    spec = load_cohort_spec()
    name, _, params, rotation, translation = sample_skulls(spec)[0]
    mesh = phantom_skull(params, spec.voxel_size_mm).transformed(rotation, translation)
    skulls = [(f"{name} (built-in)", mesh)]
    finch = data_dir() / "finch-skulls" / "G.FortisA.stl"
    if finch.is_file():
        skulls.append(("G.FortisA (real finch)", load_mesh(finch)))
    sai = dataclasses.replace(load_settings().sai, max_steps=args.steps)

    rows = []
    fig, axes = plt.subplots(len(skulls), 2, figsize=(10, 3.6 * len(skulls)), squeeze=False)
    for r, (label, mesh) in enumerate(skulls):
        surface = trimesh.Trimesh(mesh.vertices, mesh.triangles, process=False)
        for method in METHODS:
            # The thesis's methods alone: no regularisation phase after the fit.
            fit = fit_sais([(label, mesh)], sai, method=method, regularise_steps=0)[0]
            per_step = fit.seconds / fit.steps  # fit.seconds: the whole fit of this skull
            time_axis = per_step * np.arange(1, fit.steps + 1)
            axes[r, 0].plot(time_axis, 100 * fit.error_mean, label=LABELS[method])
            axes[r, 1].plot(time_axis, fit.edge_variance, label=LABELS[method])
            _, dist, _ = trimesh.proximity.closest_point(surface, fit.positions)
            rows.append({"skull": label, "method": method, "steps": fit.steps,
                         "ms_per_step": round(1e3 * per_step, 3),
                         "error_vertex_pct": round(100 * float(fit.error_mean[-1]), 4),
                         "error_surface_pct": round(float(100 * dist.mean() / fit.scale), 4),
                         "edge_variance": float(fit.edge_variance[-1]),
                         "edge_cv": round(float(fit.edge_cv[-1]), 4)})
            print(rows[-1])
        axes[r, 0].set(title=f"{label}: external error", xlabel="run time (s)",
                       ylabel="mean node-to-model distance (% of diagonal)", yscale="log")
        axes[r, 1].set(title=f"{label}: edge-length variance", xlabel="run time (s)",
                       ylabel="variance (diagonal units squared)", yscale="log")
        axes[r, 0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(args.output / "deformation_methods.png", dpi=90)
    write_csv(args.output / "deformation_methods.csv", rows, list(rows[0]))
    print(f"wrote {args.output / 'deformation_methods.png'} and .csv")


if __name__ == "__main__":
    main()
