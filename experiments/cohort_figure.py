"""Pictures of the built-in cohort's five breeds (docs/img/breeds.png).

    python experiments/cohort_figure.py [-o docs/img/breeds.png]

One row per breed: its first specimen in the canonical frame (beak to the right, dorsal
up), seen from the side, from above and from the front, with the scale bar in mm.
"""

import argparse
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from fowljax.data.mesh import mesh_info  # noqa: E402
from fowljax.data.phantom import load_cohort_spec, phantom_skull, sample_skulls  # noqa: E402
from fowljax.plot import draw_mesh  # noqa: E402


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("-o", "--output", type=Path, default=Path("docs/img/breeds.png"))
    args = parser.parse_args()
    spec = load_cohort_spec()
    labels = dict((name, p.label) for name, p in spec.breeds)
    firsts = {}
    for name, breed, params, _, _ in sample_skulls(spec):
        firsts.setdefault(breed, (name, params))
    views = ("lateral", "dorsal", "frontal")
    fig = plt.figure(figsize=(9, 2.6 * len(firsts)))
    for row, (breed, (name, params)) in enumerate(firsts.items()):
        mesh = phantom_skull(params, spec.voxel_size_mm)
        info = mesh_info(mesh)
        for col, view in enumerate(views):
            ax = fig.add_subplot(len(firsts), len(views), row * len(views) + col + 1)
            title = (f"{labels[breed]} ({name}): {info.n_triangles} triangles, "
                     f"length {info.bounds[1][0] - info.bounds[0][0]:.0f} mm, "
                     f"genus {info.genus}" if col == 1 else None)
            draw_mesh(ax, mesh, view, title=title)
    fig.subplots_adjust(left=0, right=1, bottom=0, top=0.97, wspace=0, hspace=0.15)
    args.output.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.output, dpi=80)
    print(f"wrote {args.output}")


if __name__ == "__main__":
    main()
