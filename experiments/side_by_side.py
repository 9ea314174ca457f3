"""The thesis's key figures re-made by two `fowljax run` results, side by side: the built-in
cohort and a real finch cohort (experiments/README.md, "Figure by figure").

    python experiments/side_by_side.py BUILTIN_RESULTS FINCH_RESULTS [-o docs/img/side_by_side.png]

Rows: the curvature dendrogram (Fig. 3.13-3.14), the PC1-PC2 scatter of the heights
(Fig. 3.11), the tree of the all-pairs SAI distances (Fig. 4.21), and each group's typical
shape rebuilt from its mean SAI (Fig. 4.22-4.23). Columns: the two runs. The panels are
the runs' own PNG files, so the picture shows exactly what the report shows.
"""

import argparse
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

ROWS = (("section/curvatures/dendrogram.png", "Fig. 3.13-3.14: curvature tree"),
        ("section/heights/scatter.png", "Fig. 3.11: heights, PC1-PC2"),
        ("compare/distances/dendrogram.png", "Fig. 4.21: SAI distance tree"),
        ("compare/typical", "Fig. 4.22-4.23: typical shapes"))


def _typical_strip(folder: Path) -> np.ndarray:
    """The groups' typical-shape pictures side by side, on one white canvas."""
    images = [plt.imread(p)[..., :3] for p in sorted(folder.glob("*.png"))]
    if not images:
        return np.ones((10, 10, 3))
    h = max(im.shape[0] for im in images)
    padded = [np.pad(im, ((0, h - im.shape[0]), (0, 0), (0, 0)), constant_values=1.0)
              for im in images]
    return np.concatenate(padded, axis=1)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("builtin", type=Path, help="results folder of the built-in cohort")
    parser.add_argument("finch", type=Path, help="results folder of the finch cohort")
    parser.add_argument("-o", "--output", type=Path, default=Path("docs/img/side_by_side.png"))
    parser.add_argument("--dpi", type=int, default=90)
    args = parser.parse_args()
    fig, axes = plt.subplots(len(ROWS), 2, figsize=(12, 5.2 * len(ROWS)),
                             gridspec_kw={"height_ratios": [1.4, 1.0, 1.4, 0.8]})
    for r, (rel, title) in enumerate(ROWS):
        for c, (root, who) in enumerate(((args.builtin, "built-in cohort"),
                                         (args.finch, "real finches"))):
            ax = axes[r, c]
            path = root / rel
            if path.is_dir():
                ax.imshow(_typical_strip(path))
            elif path.is_file():
                ax.imshow(plt.imread(path))
            else:
                ax.text(0.5, 0.5, f"missing: {rel}", ha="center", va="center")
            ax.set_title(f"{title} ({who})", fontsize=10)
            ax.axis("off")
    fig.tight_layout()
    args.output.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.output, dpi=args.dpi)
    print(f"wrote {args.output}")


if __name__ == "__main__":
    main()
