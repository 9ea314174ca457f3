"""The main job: a cohort (built-in phantoms or a folder of meshes) through every stage to a
report, resumable and failure-tolerant.

Stages, in order (``STAGES``): ``cohort`` (always), ``section`` (cross-section profiles,
their features, PCA and clustering; thesis ch. 3), ``sai`` (fit the 2-simplex mesh, write
each SAI) and ``report``. Each unit of work (one specimen in one stage) is written
atomically under a content key of its inputs and parameters (:mod:`fowljax.store`): a
re-run reuses finished work, an interrupted run resumes, and a specimen that fails is
recorded with its reason while the others go on. ``out/run.json`` records settings,
versions, seeds, device, per-stage timings and per-specimen diagnostics.
"""

from __future__ import annotations

import dataclasses
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

from . import __version__
from .cohort import Cohort, LoadFailure, Specimen, load_cohort, write_cohort
from .config import Settings
from .errors import FowljaxError
from .io import write_csv
from .io.files import write_bytes_atomic
from .mesh import mesh_info
from .phantom import builtin_cohort, load_cohort_spec
from .progress import Progress
from .store import Store, content_key

__all__ = ["STAGES", "RunSummary", "StageError", "run", "cohort_table"]

STAGES = ("section", "sai", "report")


class StageError(FowljaxError):
    """A stage was asked to run before the stages it needs had finished."""


@dataclasses.dataclass(frozen=True)
class RunSummary:
    """What a run did: the cohort, where it wrote, per-stage timings (s) and failures."""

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


@dataclasses.dataclass
class _Context:
    """State shared by the stages of one run."""

    settings: Settings
    out: Path
    log: object
    progress: str
    redo: frozenset
    cohort: Cohort | None = None
    keys: dict = dataclasses.field(default_factory=dict)      # specimen -> mesh key
    timings: dict = dataclasses.field(default_factory=dict)
    stages: dict = dataclasses.field(default_factory=dict)    # stage -> counts
    diagnostics: dict = dataclasses.field(default_factory=dict)  # specimen -> stage -> info
    failures: list = dataclasses.field(default_factory=list)
    record: dict = dataclasses.field(default_factory=dict)

    def fail(self, name: str, stage: str, reason: str) -> None:
        self.failures.append(LoadFailure(name, f"{stage}: {reason}"))
        self.log(f"  FAILED {name}: {stage}: {reason}")

    def note(self, name: str, stage: str, info: dict) -> None:
        self.diagnostics.setdefault(name, {})[stage] = info

    def store(self, stage: str) -> Store:
        return Store(self.out / stage)

    def progress_bar(self, stage: str, total: int) -> Progress:
        return Progress(stage, total, mode=self.progress)


def run(settings: Settings, out_dir: str | os.PathLike = "results", *,
        specimens: str | os.PathLike | None = None, groups_csv: str | os.PathLike | None = None,
        group_by: str | None = None, seed: int | None = None,
        cohort_spec: str | os.PathLike | None = None, stages: tuple[str, ...] = STAGES,
        redo: tuple[str, ...] = (), progress: str = "auto", log=print) -> RunSummary:
    """Run ``stages`` (default all) on the built-in cohort or on the folder ``specimens``.

    ``cohort_spec``: the built-in cohort's spec (default ``configs/cohort.toml``). Stages
    not selected are not run; the stages a selected one needs must have finished in
    an earlier run into the same ``out_dir`` (else :class:`StageError`). ``redo``: stages
    whose finished work is recomputed anyway. ``progress``: see :class:`Progress`.
    """
    unknown = sorted(set(stages) - set(STAGES)) + sorted(set(redo) - set(STAGES))
    if unknown:
        raise StageError(f"unknown stage {unknown[0]!r}; stages: {', '.join(STAGES)}")
    import jax

    jax.config.update("jax_enable_x64", True)  # Jacobi, NURBS, ICP; SAI fits keep float32
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    ctx = _Context(settings, out, log, progress, frozenset(redo))
    ctx.record = {"fowljax": __version__, "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
                  "command": sys.argv, "settings": dataclasses.asdict(settings),
                  "versions": _versions(), "platform": platform.platform()}
    t0 = time.perf_counter()
    _stage_cohort(ctx, specimens, groups_csv, group_by, seed, cohort_spec)
    ctx.timings["cohort"] = time.perf_counter() - t0
    for stage in STAGES:
        if stage not in stages:
            continue
        t0 = time.perf_counter()
        _STAGE_FUNCTIONS[stage](ctx)
        ctx.timings[stage] = time.perf_counter() - t0
        _write_record(ctx)
    if ctx.failures:
        log(f"{len(ctx.failures)} failure(s):")
        for f in ctx.failures:
            log(f"  {f.path}: {f.reason}")
    return RunSummary(ctx.cohort, out, dict(ctx.timings), tuple(ctx.failures))


def _versions() -> dict:
    from importlib.metadata import PackageNotFoundError, version

    names = ("jax", "jaxlib", "equinox", "optimistix", "lineax", "numpy", "scipy", "trimesh",
             "scikit-image", "pyserial", "matplotlib")
    out = {"python": platform.python_version()}
    for name in names:
        try:
            out[name] = version(name)
        except PackageNotFoundError:
            out[name] = None
    return out


def _write_record(ctx: _Context) -> None:
    import jax

    record = {**ctx.record,
              "device": [str(d) for d in jax.devices()],
              "timings_s": {k: round(v, 3) for k, v in ctx.timings.items()},
              "stages": ctx.stages, "specimens": ctx.diagnostics,
              "failures": [{"specimen": f.path, "reason": f.reason} for f in ctx.failures]}
    write_bytes_atomic(ctx.out / "run.json",
                       json.dumps(record, indent=1, default=_json_default).encode())


def _json_default(value):
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, (np.integer, np.floating, np.bool_)):
        return value.item()
    return str(value)


# --- cohort ------------------------------------------------------------------------------

def _stage_cohort(ctx: _Context, specimens, groups_csv, group_by, seed, spec_path) -> None:
    """Built-in cohort (written once to ``out/cohort`` and read back, so a resumed run sees
    exactly the same meshes) or the user's folder."""
    log = ctx.log
    if specimens is None:
        spec = load_cohort_spec(spec_path)
        seed = spec.seed if seed is None else seed
        store = ctx.store("cohort")
        key = content_key("cohort", spec, seed)
        if ctx.store("cohort").load("cohort", key) is None:
            generated = builtin_cohort(seed, spec)
            table = write_cohort(generated, store.root)
            store.commit("cohort", key, [table, *(store.root / f"{s.name}.ply"
                                                  for s in generated)])
        cohort = load_cohort(store.root, groups_csv=store.root / "specimens.csv")
        source = f"built-in phantom cohort (seed {seed})"
        ctx.record["seeds"] = {"cohort": seed, "scan": ctx.settings.scan.seed}
    else:
        cohort = load_cohort(specimens, groups_csv=groups_csv, group_by=group_by)
        source = str(specimens)
        ctx.record["seeds"] = {"scan": ctx.settings.scan.seed}
    ctx.cohort = cohort
    ctx.failures.extend(cohort.failures)
    ctx.keys = {s.name: content_key(s.mesh.vertices, s.mesh.triangles) for s in cohort}
    rows = cohort_table(cohort)
    write_csv(ctx.out / "meshes.csv", rows, list(rows[0]))
    log(f"cohort: {len(cohort)} specimens in {len(cohort.group_names())} groups from {source}")
    for group in cohort.group_names():
        g = [r for r in rows if r["group"] == group]
        size = np.array([r["size"] for r in g])
        tris = np.array([r["triangles"] for r in g])
        genus = sorted({r["genus"] for r in g}, key=str)
        log(f"  {group:<16} n={len(g):<3} size {size.min():8.2f} .. {size.max():8.2f}   "
            f"triangles {tris.min()} .. {tris.max()}   genus {', '.join(map(str, genus))}")
    for failure in cohort.failures:
        log(f"  FAILED {failure.path}: {failure.reason}")
    ctx.record["cohort"] = {"source": source, "specimens": cohort.names,
                            "groups": dict(zip(cohort.names, cohort.groups))}


def _analysis_meshes(ctx: _Context) -> list[Specimen]:
    """The mesh each analysis stage works on: the specimen's own mesh."""
    return list(ctx.cohort)


# --- section -----------------------------------------------------------------------------

SECTION_FEATURES = ("heights", "curvatures", "size_free_heights", "semilandmarks")


def _stage_section(ctx: _Context) -> None:
    """Profiles and features of every specimen (one batched NURBS fit; the semilandmarks'
    Procrustes superimposition spans the cohort, so the stage is one unit), then PCA and
    clustering of each feature set into ``section/FEATURES/``."""
    from .cluster import cluster_features, cluster_options, write_cluster_outputs
    from .section import profile_specimens, write_profile_outputs

    settings = ctx.settings.section
    store = ctx.store("section")
    specimens = _analysis_meshes(ctx)
    key = content_key("section", [ctx.keys[s.name] for s in specimens], settings)
    manifest = None if "section" in ctx.redo else store.load("section", key)
    if manifest is None:
        with ctx.progress_bar("section", len(specimens)) as bar:
            results = profile_specimens([(s.name, s.mesh) for s in specimens], settings)
            bar.update(n=len(specimens))
        files = write_profile_outputs(results, store.root / "profiles",
                                      degree=settings.nurbs_degree)
        groups = dict(zip(ctx.cohort.names, ctx.cohort.groups))
        ok = [r for r in results if r.ok]
        info = {"failed": {r.name: r.reason for r in results if not r.ok}, "trees": {}}
        if len(ok) >= 3:
            options = cluster_options(settings)
            options["n_components"] = min(options["n_components"], len(ok) - 1)
            for feature in SECTION_FEATURES:
                x = np.stack([np.asarray(getattr(r, feature)).reshape(-1) for r in ok])
                result = cluster_features([r.name for r in ok], x,
                                          groups=[groups[r.name] for r in ok], **options)
                files += write_cluster_outputs(result, store.root / feature,
                                               title=f"{feature} ({result.linkage})")
                info["trees"][feature] = {"ari": result.ari, "loo_accuracy": result.loo_accuracy,
                                          "inversions": result.inversions}
        manifest = store.commit("section", key, files, info)
        counts = {"done": len(ok), "reused": 0, "failed": len(results) - len(ok)}
    else:
        counts = {"done": 0, "reused": len(specimens) - len(manifest["info"]["failed"]),
                  "failed": len(manifest["info"]["failed"])}
    for name, reason in manifest["info"]["failed"].items():
        ctx.fail(name, "section", reason)
    ctx.stages["section"] = counts
    ctx.record["section"] = manifest["info"]["trees"]
    for feature, t in manifest["info"]["trees"].items():
        ctx.log(f"section: {feature:<18} ARI {t['ari']:.3f}, leave-one-out accuracy "
                f"{t['loo_accuracy']:.3f}")
    ctx.log(f"section: {counts['done'] + counts['reused']} profiles ({counts['reused']} "
            f"reused), {counts['failed']} failed; wrote {store.root}")


# --- sai ---------------------------------------------------------------------------------

def _stage_sai(ctx: _Context) -> None:
    """Fit every specimen's SAI in batches of ``sai.batch_size`` (one jitted, vmapped call
    each); each finished specimen is committed at once, so an interrupted stage resumes."""
    from .sai import fit_sais, write_sai_outputs

    settings = ctx.settings.sai
    store = ctx.store("sai")
    specimens = _analysis_meshes(ctx)
    keys = {s.name: content_key("sai", ctx.keys[s.name], settings) for s in specimens}
    todo = [s for s in specimens
            if "sai" in ctx.redo or not store.done(s.name, keys[s.name])]
    counts = {"done": 0, "reused": len(specimens) - len(todo), "failed": 0}
    with ctx.progress_bar("sai", len(specimens)) as bar:
        for s in specimens:
            if s not in todo:
                ctx.note(s.name, "sai", store.load(s.name, keys[s.name])["info"])
        bar.update(n=counts["reused"], reused=True)
        size = ctx.settings.run.sai_batch_size
        for start in range(0, len(todo), size):
            chunk = todo[start:start + size]
            for fit in fit_sais([(s.name, s.mesh) for s in chunk], settings):
                info = {"result": fit.result.name, "steps": fit.steps,
                        "error_mean": float(fit.error_mean[-1]) if fit.steps else None,
                        "edge_cv": float(fit.edge_cv[-1]) if fit.steps else None,
                        "seconds": round(fit.seconds, 3)}
                ctx.note(fit.name, "sai", info)
                if fit.ok:
                    files = write_sai_outputs(fit, store.root)
                    store.commit(fit.name, keys[fit.name], files, info)
                    counts["done"] += 1
                else:
                    ctx.fail(fit.name, "sai", f"SAI fit: {fit.result.message}")
                    counts["failed"] += 1
                bar.update(fit.name, failed=not fit.ok)
    rows = [{"name": name, **ctx.diagnostics.get(name, {}).get("sai", {})}
            for name in (s.name for s in specimens)]
    write_csv(ctx.out / "sai.csv", rows,
              ["name", "result", "steps", "error_mean", "edge_cv", "seconds"])
    ctx.stages["sai"] = counts
    ctx.log(f"sai: {counts['done']} fitted, {counts['reused']} reused, {counts['failed']} "
            f"failed (dome level {settings.dome_level}); wrote {store.root}")


# --- report ------------------------------------------------------------------------------

def _stage_report(ctx: _Context) -> None:
    from .report import write_report

    _write_record(ctx)
    path = write_report(ctx.out)
    ctx.log(f"report: wrote {path}")


_STAGE_FUNCTIONS = {"section": _stage_section, "sai": _stage_sai, "report": _stage_report}
