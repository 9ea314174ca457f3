"""``results/report.html``: one self-contained page (figures embedded as data URIs) with the
tables and figures of the thesis re-made from a run's artefacts.

The report is a function of the output folder alone: every section looks for the files its
stage writes and is left out when they are absent, so ``fowljax run --stages report``
re-makes the page from an earlier run. A small inline script records in the page itself
whether every figure decoded (``data-figures="loaded/total"`` on ``<html>``) and counts
script errors (``data-errors``), which the browser test reads.
"""

from __future__ import annotations

import base64
import csv
import dataclasses
import html
import json
import os
from pathlib import Path

from ..io.files import write_bytes_atomic

__all__ = ["Section", "SECTIONS", "write_report"]


@dataclasses.dataclass(frozen=True)
class Section:
    """A part of the report: ``tables`` and ``figures`` are paths (globs allowed) relative
    to the output folder, shown in this order when they exist."""

    title: str
    text: str
    tables: tuple[str, ...] = ()
    figures: tuple[str, ...] = ()


SECTIONS = (
    Section("Cohort", "The specimens, their groups and mesh facts in millimetres (the "
            "meshes' units read off their size; size_mm: cube root of the volume).",
            tables=("meshes.csv",)),
    Section("Scan, alignment, merging (thesis ch. 2)",
            "Per specimen: views captured and line retries; the alignment's multi-view "
            "steps, RMS point-to-plane residual (mm) and, for the virtual rig, "
            "the largest start error of the nominal poses and the median and largest pose "
            "error after alignment (degrees, relative to the fixed view); the merged mesh.",
            tables=("scan.csv",)),
    Section("Profile curves (thesis 3.1.1-3.1.3)",
            "Each specimen's characteristic plane (rule and mirror-asymmetry scores of the "
            "three PCA planes), mid-sagittal section, outer profile, horizontal line and "
            "least-squares NURBS.", figures=("section/profiles/*.profile.png",)),
    *(Section(title, text, tables=(f"section/{name}/pca.csv", f"section/{name}/variance.csv",
                                   f"section/{name}/agreement.csv"),
              figures=(f"section/{name}/eigenvectors.png", f"section/{name}/scatter.png",
                       f"section/{name}/dendrogram.png"))
      for name, title, text in (
          ("heights", "Heights (Table 3.1, Fig. 3.8-3.10)",
           "100 heights of the profile above the horizontal line: PCA proportions, the "
           "variance decomposition (eq. 3.13-3.14), eigenvectors, PC1-PC2 scores and the "
           "centroid-linkage tree of the weighted scores with bootstrap support."),
          ("curvatures", "Curvatures (Tables 3.2-3.3, Fig. 3.11-3.14)",
           "100 turning-angle curvatures on 110 arc-length samples: as above."),
          ("size_free_heights", "Size-free heights (beyond the thesis)",
           "Heights divided by the horizontal line's length."),
          ("semilandmarks", "Profile semilandmarks (beyond the thesis)",
           "The curve resampled at equal arc length, Procrustes-superimposed."))),
    Section("Spherical Attribute Images (thesis 4.3, 4.8.1)",
            "Each specimen's fitted 2-simplex mesh and its SAI sphere coloured by simplex "
            "angle (red convex, blue concave); steps and final errors as fractions of the "
            "bounding-box diagonal; the deformation curves of every fit (Fig. 4.17-4.20 for "
            "this run's method; experiments/deformation_methods.py compares the four).",
            tables=("sai.csv",), figures=("sai/convergence.png", "sai/*.sai.png")),
    Section("SAI comparison (thesis 4.4, 4.8.2, Fig. 4.21)",
            "All pairs of SAIs matched over the 3n node correspondences (then a continuous "
            "rotation refinement); the tree of the distance matrix (UPGMA), PCA with "
            "the thesis's centroid clustering of the SAIs matched to the medoid, and "
            "(beyond the thesis) the tree of the Procrustes distances of the fitted nodes "
            "each match pairs up.",
            tables=("compare/nodes/agreement.csv", "compare/distances/agreement.csv",
                    "compare/vectors/pca.csv", "compare/vectors/agreement.csv"),
            figures=("compare/nodes/dendrogram.png", "compare/distances/dendrogram.png",
                     "compare/vectors/dendrogram.png", "compare/vectors/scatter.png")),
    Section("Typical shapes (thesis 4.5, Fig. 4.22-4.23)",
            "Each group's mean matched SAI rebuilt as a mesh by inverse mapping.",
            figures=("compare/typical/*.png",)),
)

_SCRIPT = """
<script>
(function () {
  var root = document.documentElement;
  root.dataset.errors = "0";
  window.addEventListener("error", function () {
    root.dataset.errors = String(Number(root.dataset.errors) + 1);
  });
  window.addEventListener("load", function () {
    var images = Array.prototype.slice.call(document.images);
    var loaded = images.filter(function (i) { return i.complete && i.naturalWidth > 0; });
    root.dataset.figures = loaded.length + "/" + images.length;
  });
})();
</script>
"""

_STYLE = """
<style>
body { font-family: sans-serif; max-width: 1100px; margin: 2em auto; color: #222; }
table { border-collapse: collapse; font-size: 0.8em; margin: 0.5em 0 1.5em; }
td, th { border: 1px solid #ccc; padding: 2px 6px; text-align: right; }
th { background: #eee; } td:first-child { text-align: left; }
figure { display: inline-block; margin: 0.3em; vertical-align: top; }
figure img { max-width: 520px; } figcaption { font-size: 0.8em; color: #555; }
.failed { color: #b00; }
</style>
"""


def _table(path: Path, max_rows: int = 60) -> str:
    with path.open(newline="") as f:
        rows = list(csv.reader(f))
    if not rows:
        return ""
    head, body = rows[0], rows[1:]
    cells = "".join(f"<th>{html.escape(c)}</th>" for c in head)
    lines = [f"<tr>{cells}</tr>"]
    for row in body[:max_rows]:
        lines.append("<tr>" + "".join(f"<td>{html.escape(_short(c))}</td>" for c in row)
                     + "</tr>")
    more = (f"<p>{len(body) - max_rows} more rows in <code>{html.escape(path.name)}</code>."
            "</p>") if len(body) > max_rows else ""
    return f"<p><code>{html.escape(path.name)}</code></p><table>{''.join(lines)}</table>{more}"


def _short(cell: str) -> str:
    try:
        x = float(cell)
    except ValueError:
        return cell
    return cell if x.is_integer() and "." not in cell else f"{x:.4g}"


def _figure(path: Path, out: Path) -> str:
    data = base64.b64encode(path.read_bytes()).decode()
    caption = html.escape(os.path.relpath(path, out))
    return (f'<figure><img alt="{caption}" src="data:image/png;base64,{data}">'
            f"<figcaption>{caption}</figcaption></figure>")


def _section(section: Section, out: Path) -> str:
    parts = []
    for pattern in section.tables:
        parts += [_table(p) for p in sorted(out.glob(pattern)) if p.is_file()]
    for pattern in section.figures:
        parts += [_figure(p, out) for p in sorted(out.glob(pattern)) if p.is_file()]
    if not parts:
        return ""
    return (f"<section><h2>{html.escape(section.title)}</h2><p>{html.escape(section.text)}</p>"
            + "".join(parts) + "</section>")


def _run_section(record: dict) -> str:
    timings = record.get("timings_s", {})
    rows = "".join(f"<tr><td>{html.escape(k)}</td><td>{v:.1f}</td></tr>"
                   for k, v in timings.items())
    failures = record.get("failures", [])
    fails = "".join(f'<li class="failed">{html.escape(f["specimen"])}: '
                    f'{html.escape(f["reason"])}</li>' for f in failures) or "<li>none</li>"
    versions = ", ".join(f"{k} {v}" for k, v in record.get("versions", {}).items() if v)
    return ("<section><h2>Run</h2>"
            f"<p>fowljax {html.escape(str(record.get('fowljax')))}, started "
            f"{html.escape(str(record.get('started')))}, on "
            f"{html.escape(', '.join(record.get('device', [])))}; {html.escape(versions)}. "
            "Settings, seeds and per-specimen diagnostics are in <code>run.json</code>.</p>"
            f"<table><tr><th>stage</th><th>seconds</th></tr>{rows}</table>"
            f"<h3>Failures</h3><ul>{fails}</ul></section>")


def write_report(out_dir: str | os.PathLike, sections: tuple[Section, ...] = SECTIONS) -> Path:
    """Write ``out_dir/report.html`` from the artefacts in ``out_dir`` and its
    ``run.json``; returns the path."""
    out = Path(out_dir)
    try:
        record = json.loads((out / "run.json").read_text())
    except (OSError, ValueError):
        record = {}
    body = "".join(_section(s, out) for s in sections) + _run_section(record)
    page = ("<!DOCTYPE html><html lang=\"en\"><head><meta charset=\"utf-8\">"
            "<title>fowljax report</title>" + _STYLE + _SCRIPT + "</head><body>"
            "<h1>fowljax report</h1><p>Uehara (2004), re-made from this run: cross-section "
            "analysis (ch. 3) and Spherical Attribute Images (ch. 4).</p>"
            + body + "</body></html>")
    path = out / "report.html"
    write_bytes_atomic(path, page.encode("utf-8"))
    return path
