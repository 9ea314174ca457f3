"""The main job: get a cohort (built-in phantoms or a folder of meshes), report on it, and
fit every specimen's SAI.

Later stages (cross-sections, SAI, scanning) add themselves to :func:`run`; each reads its
parameters from :class:`~fowljax.config.Settings`.
"""

from __future__ import annotations

import dataclasses
import os
import time
from pathlib import Path

import numpy as np

from .cohort import Cohort, LoadFailure, load_cohort, write_cohort
from .config import Settings
from .io import write_csv
from .mesh import mesh_info
from .phantom import builtin_cohort
from .sai import fit_sais, write_sai_outputs

__all__ = ["RunSummary", "run", "cohort_table"]


@dataclasses.dataclass(frozen=True)
class RunSummary:
    """What a run did: the cohort it used, where it wrote, timings (s) and failures."""

    cohort: Cohort
    out_dir: Path
    timings: dict[str, float]
    failures: tuple[LoadFailure, ...]


def cohort_table(cohort: Cohort) -> list[dict]:
    """One row per specimen: name, group and the mesh facts of :func:`mesh_info`, with a
    pose-free ``size``: the cube root of the volume (closed meshes) or the square root of the
    area (open ones)."""
    rows = []
    for s in cohort:
        info = mesh_info(s.mesh)
        rows.append({
            "name": s.name, "group": s.group, "vertices": info.n_vertices,
            "triangles": info.n_triangles, "watertight": info.watertight,
            "components": info.n_components, "genus": "" if info.genus is None else info.genus,
            "size": round(info.volume ** (1 / 3) if info.volume else info.area ** 0.5, 4),
            "diagonal": round(info.diagonal, 4), "area": round(info.area, 4),
            "volume": "" if info.volume is None else round(info.volume, 4),
        })
    return rows


def run(settings: Settings, out_dir: str | os.PathLike = "results", *,
        specimens: str | os.PathLike | None = None, groups_csv: str | os.PathLike | None = None,
        group_by: str | None = None, seed: int | None = None, log=print) -> RunSummary:
    """Run the pipeline on the built-in cohort (default) or on the folder ``specimens``.

    Writes ``out_dir/cohort/`` (the built-in cohort's meshes and ``specimens.csv``),
    ``out_dir/meshes.csv`` (the mesh facts of every specimen), and the SAI stage's
    ``out_dir/sai/`` (per specimen ``NAME.sai.npz``, ``.fit.ply``, ``.sai.ply``, ``.sai.png``)
    with ``out_dir/sai.csv`` (steps, result and final errors of every fit).
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    timings = {}
    t0 = time.perf_counter()
    if specimens is None:
        cohort = builtin_cohort(seed)
        write_cohort(cohort, out / "cohort")
        source = f"built-in phantom cohort (seed {cohort[0].metadata['seed']})"
    else:
        cohort = load_cohort(specimens, groups_csv=groups_csv, group_by=group_by)
        source = str(specimens)
    timings["cohort"] = time.perf_counter() - t0

    rows = cohort_table(cohort)
    write_csv(out / "meshes.csv", rows, list(rows[0]))
    log(f"cohort: {len(cohort)} specimens in {len(cohort.group_names())} groups from {source} "
        f"({timings['cohort']:.1f} s)")
    for group in cohort.group_names():
        g = [r for r in rows if r["group"] == group]
        size = np.array([r["size"] for r in g])
        tris = np.array([r["triangles"] for r in g])
        genus = sorted({r["genus"] for r in g}, key=str)
        log(f"  {group:<16} n={len(g):<3} size {size.min():8.2f} .. {size.max():8.2f}   "
            f"triangles {tris.min()} .. {tris.max()}   genus {', '.join(map(str, genus))}")
    for failure in cohort.failures:
        log(f"  FAILED {failure.path}: {failure.reason}")
    log(f"wrote {out / 'meshes.csv'}")

    t0 = time.perf_counter()
    fits = fit_sais([(s.name, s.mesh) for s in cohort], settings.sai)
    rows = []
    for fit in fits:
        if fit.ok:
            write_sai_outputs(fit, out / "sai")
        rows.append({"name": fit.name, "result": fit.result.name, "steps": fit.steps,
                     "error_mean": float(fit.error_mean[-1]) if fit.steps else "",
                     "edge_cv": float(fit.edge_cv[-1]) if fit.steps else "",
                     "seconds": round(fit.seconds, 3)})
    write_csv(out / "sai.csv", rows, list(rows[0]))
    timings["sai"] = time.perf_counter() - t0
    failed = [f for f in fits if not f.ok]
    log(f"sai: {len(fits) - len(failed)} of {len(fits)} fitted "
        f"(dome level {settings.sai.dome_level}, {timings['sai']:.1f} s); wrote {out / 'sai'}")
    for fit in failed:
        log(f"  FAILED {fit.name}: SAI fit: {fit.result.message}")
    failures = cohort.failures + tuple(LoadFailure(f.name, f"SAI fit: {f.result.message}")
                                       for f in failed)
    return RunSummary(cohort, out, timings, failures)
