"""The main job: a cohort (built-in phantoms or a folder of meshes) through every stage to a
report, resumable and failure-tolerant.

Stages, in order (``STAGES``): ``cohort`` (always); ``scan`` (11 range images through the
virtual scanner, with a simulated turntable error), ``align`` (pairwise ICP and multi-view
refinement from the rig's nominal poses) and ``merge`` (signed-distance fusion; thesis
ch. 2), run by default on the built-in cohort and with ``scan=True`` (``fowljax run
--scan``) on a folder of meshes, after which the analysis stages work on the merged meshes;
``section`` (cross-section profiles,
their features, PCA and clustering; thesis ch. 3), ``sai`` (fit the 2-simplex mesh, write
each SAI), ``compare`` (all-pairs SAI matching, PCA and trees of the matched SAIs, each
group's typical shape by inverse mapping; thesis 4.4-4.5, 4.8.2) and ``report``. Each unit
of work (one specimen in one stage) is written atomically under a content key of its inputs
and parameters (:mod:`fowljax.run.store`): a re-run reuses finished work, an interrupted run
resumes, and a specimen that fails is recorded with its reason while the others go on.
``out/run.json`` records settings, versions, seeds, device, per-stage timings and
per-specimen diagnostics.
"""

from __future__ import annotations

import dataclasses
import json
import os
import platform
import sys
import time
import zlib
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import NamedTuple

import numpy as np

from .. import __version__
from ..data.cohort import Cohort, LoadFailure, Specimen, load_cohort, write_cohort
from ..config import Settings
from ..errors import FowljaxError
from ..io import write_csv
from ..io.files import write_bytes_atomic
from ..data.mesh import mesh_info
from ..data.phantom import builtin_cohort, load_cohort_spec
from ..precision import in_float64
from .progress import Progress
from .store import Store, content_key
from ..versions import code_fingerprint, package_versions
from ..units import Units, median_units

__all__ = ["STAGES", "CohortInput", "RunSummary", "StageError", "run", "cohort_table"]

STAGES = ("scan", "align", "merge", "section", "sai", "compare", "report")
SCAN_STAGES = ("scan", "align", "merge")


class StageError(FowljaxError):
    """A stage was asked to run before the stages it needs had finished."""


@dataclasses.dataclass(frozen=True)
class RunSummary:
    """What a run did: the cohort, where it wrote, per-stage timings (s), failures (no
    result) and flagged results (written, but e.g. not converged)."""

    cohort: Cohort
    out_dir: Path
    timings: dict[str, float]
    failures: tuple[LoadFailure, ...]
    flagged: tuple[LoadFailure, ...] = ()


def cohort_table(cohort: Cohort, units_per_mm: float | None = None
                 ) -> tuple[list[dict], Units]:
    """One row per specimen: name, group and the mesh facts of :func:`mesh_info` in
    millimetres, with a pose-free ``size_mm``: the cube root of the volume (closed meshes)
    or the square root of the area (open ones); and the meshes' :class:`~fowljax.units.
    Units`, read off their median bounding-box diagonal (:func:`~fowljax.units.
    median_units`) unless ``units_per_mm`` is given."""
    infos = [mesh_info(s.mesh) for s in cohort]
    units = median_units([i.diagonal for i in infos], units_per_mm)
    mm = units.units_per_mm
    rows = []
    for s, info in zip(cohort, infos):
        size = info.volume ** (1 / 3) if info.volume else info.area ** 0.5
        rows.append({
            "name": s.name, "group": s.group, "vertices": info.n_vertices,
            "triangles": info.n_triangles, "watertight": info.watertight,
            "components": info.n_components, "genus": "" if info.genus is None else info.genus,
            "size_mm": round(size / mm, 4), "diagonal_mm": round(info.diagonal / mm, 4),
            "area_mm2": round(info.area / mm**2, 4),
            "volume_mm3": "" if info.volume is None else round(info.volume / mm**3, 4),
        })
    return rows, units


@dataclasses.dataclass
class _Context:
    """State shared by the stages of one run."""

    settings: Settings
    out: Path
    log: object
    progress: str
    redo: frozenset
    scan: bool = False
    units_per_mm: float | None = None  # given; None: read off the data
    units: Units | None = None  # the cohort's, once it is loaded
    cohort: Cohort | None = None
    merged: dict = dataclasses.field(default_factory=dict)    # specimen -> merged Mesh
    analysis_keys: dict = dataclasses.field(default_factory=dict)  # of the analysed meshes
    keys: dict = dataclasses.field(default_factory=dict)      # specimen -> mesh key
    timings: dict = dataclasses.field(default_factory=dict)
    stages: dict = dataclasses.field(default_factory=dict)    # stage -> counts
    diagnostics: dict = dataclasses.field(default_factory=dict)  # specimen -> stage -> info
    failures: list = dataclasses.field(default_factory=list)
    flagged: list = dataclasses.field(default_factory=list)
    record: dict = dataclasses.field(default_factory=dict)

    def fail(self, name: str, stage: str, reason: str) -> None:
        self.failures.append(LoadFailure(name, f"{stage}: {reason}"))
        self.log(f"  FAILED {name}: {stage}: {reason}")

    def flag(self, name: str, stage: str, reason: str) -> None:
        self.flagged.append(LoadFailure(name, f"{stage}: {reason}"))

    def note(self, name: str, stage: str, info: dict) -> None:
        self.diagnostics.setdefault(name, {})[stage] = info

    def store(self, stage: str) -> Store:
        return Store(self.out / stage)

    def progress_bar(self, stage: str, total: int) -> Progress:
        return Progress(stage, total, mode=self.progress)


class CohortInput(NamedTuple):
    """The specimens of a run: the folder ``specimens`` of meshes, grouped by the table
    ``groups_csv`` or by the name pattern ``group_by``
    (:func:`~fowljax.data.cohort.load_cohort`); or, with ``specimens`` None, the built-in
    cohort of ``cohort_spec`` (default ``configs/cohort.toml``) drawn with ``seed`` (default
    the spec's)."""

    specimens: str | os.PathLike | None = None
    groups_csv: str | os.PathLike | None = None
    group_by: str | None = None
    seed: int | None = None
    cohort_spec: str | os.PathLike | None = None


@in_float64  # Jacobi, NURBS, ICP in float64; the SAI fits keep float32
def run(settings: Settings, out_dir: str | os.PathLike = "results", *,
        cohort: CohortInput = CohortInput(), scan: bool | None = None,
        stages: tuple[str, ...] = STAGES, redo: tuple[str, ...] = (), progress: str = "auto",
        units_per_mm: float | None = None, log=print) -> RunSummary:
    """Run ``stages`` (default all) on ``cohort`` (:class:`CohortInput`: the built-in
    cohort or a folder of meshes).

    ``scan``: run the scan, align and merge stages and analyse the merged meshes; None
    (default): on the built-in cohort (the thesis's whole pipeline), not on a folder of
    meshes (they are already models). Stages not selected are not run; the stages a
    selected one needs must have finished in an earlier run into the same ``out_dir``
    (else :class:`StageError`).
    ``redo``: stages whose finished work is recomputed anyway. ``progress``: see
    :class:`Progress`. ``units_per_mm``: one millimetre in the meshes' (and scans') units;
    None: read off their size (:func:`~fowljax.units.detect_units`).
    """
    unknown = sorted(set(stages) - set(STAGES)) + sorted(set(redo) - set(STAGES))
    if unknown:
        raise StageError(f"unknown stage {unknown[0]!r}; stages: {', '.join(STAGES)}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if scan is None:
        scan = cohort.specimens is None
    if not scan:
        stages = tuple(s for s in stages if s not in SCAN_STAGES)
    ctx = _Context(settings, out, log, progress, frozenset(redo), scan, units_per_mm)
    ctx.record = {"fowljax": __version__, "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
                  "command": sys.argv, "settings": dataclasses.asdict(settings),
                  "versions": package_versions(), "code": code_fingerprint(),
                  "platform": platform.platform()}
    _keep_earlier_record(ctx, stages)
    t0 = time.perf_counter()
    _stage_cohort(ctx, cohort)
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
    if ctx.flagged:
        log(f"{len(ctx.flagged)} flagged result(s) (written, see run.json):")
        for f in ctx.flagged:
            log(f"  {f.path}: {f.reason}")
    return RunSummary(ctx.cohort, out, dict(ctx.timings), tuple(ctx.failures),
                      tuple(ctx.flagged))


def _keep_earlier_record(ctx: _Context, stages: tuple[str, ...]) -> None:
    """Carry over from an earlier ``run.json`` in the same folder the timings, counts and
    diagnostics of the stages this run does not run, so the record describes the folder."""
    try:
        earlier = json.loads((ctx.out / "run.json").read_text())
    except (OSError, ValueError):
        return
    kept = [s for s in STAGES if s not in stages]
    ctx.timings.update({k: v for k, v in earlier.get("timings_s", {}).items() if k in kept})
    ctx.stages.update({k: v for k, v in earlier.get("stages", {}).items() if k in kept})
    for name, info in earlier.get("specimens", {}).items():
        ctx.diagnostics[name] = {k: v for k, v in info.items() if k in kept}
    ctx.record.update({k: earlier[k] for k in ("section", "compare")
                       if k in kept and k in earlier})


def _write_record(ctx: _Context) -> None:
    import jax

    record = {**ctx.record,
              "device": [str(d) for d in jax.devices()],
              "timings_s": {k: round(v, 3) for k, v in ctx.timings.items()},
              "stages": ctx.stages, "specimens": ctx.diagnostics,
              "failures": [{"specimen": f.path, "reason": f.reason} for f in ctx.failures],
              "flagged": [{"specimen": f.path, "reason": f.reason} for f in ctx.flagged]}
    write_bytes_atomic(ctx.out / "run.json",
                       json.dumps(record, indent=1, default=_json_default).encode())


def _json_default(value):
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, (np.integer, np.floating, np.bool_)):
        return value.item()
    return str(value)


# --- cohort ------------------------------------------------------------------------------

def _stage_cohort(ctx: _Context, given: CohortInput) -> None:
    """Built-in cohort (written once to ``out/cohort`` and read back, so a resumed run sees
    exactly the same meshes) or the user's folder."""
    specimens, groups_csv, group_by, seed, spec_path = given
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
    rows, units = cohort_table(cohort, ctx.units_per_mm)
    ctx.units = units
    write_csv(ctx.out / "meshes.csv", rows, list(rows[0]))
    log(f"cohort: {len(cohort)} specimens in {len(cohort.group_names())} groups from {source}")
    log("  " + units.describe("the meshes'"))
    for group in cohort.group_names():
        g = [r for r in rows if r["group"] == group]
        size = np.array([r["size_mm"] for r in g])
        tris = np.array([r["triangles"] for r in g])
        genus = sorted({r["genus"] for r in g}, key=str)
        log(f"  {group:<16} n={len(g):<3} size {size.min():8.2f} .. {size.max():8.2f} mm   "
            f"triangles {tris.min()} .. {tris.max()}   genus {', '.join(map(str, genus))}")
    for failure in cohort.failures:
        log(f"  FAILED {failure.path}: {failure.reason}")
    ctx.record["cohort"] = {"source": source, "specimens": cohort.names,
                            "groups": dict(zip(cohort.names, cohort.groups)),
                            "units": units.name, "units_per_mm": units.units_per_mm}


def _analysis_meshes(ctx: _Context) -> list[Specimen]:
    """The mesh each analysis stage works on: the merged reconstruction when the scan
    stages run (specimens whose reconstruction failed are left out), else the specimen's
    own mesh; with their content keys in ``ctx.keys``."""
    if not ctx.scan:
        ctx.analysis_keys = dict(ctx.keys)
        return list(ctx.cohort)
    if not ctx.merged:
        _load_merged(ctx)
    return [dataclasses.replace(s, mesh=ctx.merged[s.name]) for s in ctx.cohort
            if s.name in ctx.merged]


# --- scan, align, merge ------------------------------------------------------------------

def _scan_key(ctx: _Context, name: str) -> str:
    return content_key("scan", ctx.keys[name], ctx.settings.scan)


def _align_key(ctx: _Context, name: str) -> str:
    return content_key("align", _scan_key(ctx, name), ctx.settings.align, ctx.units_per_mm)


def _merge_key(ctx: _Context, name: str) -> str:
    return content_key("merge", _align_key(ctx, name), ctx.settings.merge, ctx.units_per_mm)


def _per_specimen(ctx: _Context, stage: str, key_fn, work, needs: str | None) -> None:
    """Run ``work(specimen) -> (files, info)`` for every specimen not finished under
    ``key_fn``; a :class:`FowljaxError` fails that specimen only. ``needs``: the stage whose
    finished unit each specimen must have (else it is skipped as failed there)."""
    store = ctx.store(stage)
    counts = {"computed": 0, "reused": 0, "failed": 0}
    with ctx.progress_bar(stage, len(ctx.cohort)) as bar:
        for s in ctx.cohort:
            if needs is not None and not ctx.store(needs).done(s.name, _KEYS[needs](ctx, s.name)):
                counts["failed"] += 1
                bar.update(s.name, failed=True)
                continue
            key = key_fn(ctx, s.name)
            manifest = None if stage in ctx.redo else store.load(s.name, key)
            if manifest is not None:
                ctx.note(s.name, stage, manifest["info"])
                counts["reused"] += 1
                bar.update(s.name, reused=True)
                continue
            try:
                files, info = work(s, store)
            except FowljaxError as exc:
                ctx.fail(s.name, stage, str(exc))
                counts["failed"] += 1
                bar.update(s.name, failed=True)
                continue
            store.commit(s.name, key, files, info)
            ctx.note(s.name, stage, info)
            counts["computed"] += 1
            bar.update(s.name)
    ctx.stages[stage] = counts
    ctx.log(f"{stage}: {counts['computed']} done, {counts['reused']} reused, {counts['failed']} "
            f"failed; wrote {store.root}")


def _stage_scan(ctx: _Context) -> None:
    from ..scan.capture import scan_mesh

    scan = ctx.settings.scan

    def work(s: Specimen, store: Store):
        seed = (scan.seed + zlib.crc32(s.name.encode())) % 2**32
        result = scan_mesh(s.mesh, store.root / s.name, ctx.settings, seed=seed,
                           turntable_error_deg=scan.turntable_error_deg)
        info = {"views": len(result.files), "seconds": round(result.seconds, 3),
                "seed": seed, "retries": result.stats.retries}
        if result.true_poses is not None:
            info["true_poses"] = np.round(result.true_poses, 12).tolist()
        return [*result.files, result.conf_path], info

    _per_specimen(ctx, "scan", _scan_key, work, None)


def _stage_align(ctx: _Context) -> None:
    from ..scan.align import align_views, pose_differences
    from ..io.rangefile import read_conf, write_conf
    from ..scan.capture import read_scan

    def work(s: Specimen, store: Store):
        folder = ctx.out / "scan" / s.name
        conf = read_conf(folder / "scan.conf")
        result = align_views(read_scan(folder), conf.poses, ctx.settings.align,
                             units_per_mm=ctx.units_per_mm)
        path = store.path(f"{s.name}.conf")
        write_conf(path, conf.names, result.poses, camera=conf.camera)
        mm = result.units.units_per_mm
        info = {"units": result.units.name, "steps": int(result.steps),
                "result": int(result.result),
                "residual_rms_mm": float(np.mean(result.residuals)) / mm,
                "pairwise_residual_rms_mm": float(np.mean(result.pairwise_residuals)) / mm}
        true = ctx.diagnostics.get(s.name, {}).get("scan", {}).get("true_poses")
        if true is not None:  # the virtual rig knows the truth: audit the alignment
            deg, shift = pose_differences(result.poses, np.asarray(true))
            start, _ = pose_differences(conf.poses, np.asarray(true))
            info.update({"pose_error_median_deg": float(np.median(deg[1:])),
                         "pose_error_max_deg": float(deg.max()),
                         "pose_shift_median_mm": float(np.median(shift[1:])) / mm,
                         "nominal_error_max_deg": float(start.max())})
        return [path], info

    _per_specimen(ctx, "align", _align_key, work, "scan")


def _stage_merge(ctx: _Context) -> None:
    from ..io import save_mesh
    from ..scan.merge import merge_views
    from ..scan.capture import read_scan

    def work(s: Specimen, store: Store):
        views = read_scan(ctx.out / "scan" / s.name, ctx.out / "align" / f"{s.name}.conf")
        result = merge_views(views, None, ctx.settings.merge, units_per_mm=ctx.units_per_mm)
        path = store.path(f"{s.name}.ply")
        save_mesh(result.mesh, path)
        info = {"units": result.units.name, "vertices": result.mesh.n_vertices,
                "triangles": result.mesh.n_triangles,
                "voxel_mm": float(result.stats.voxel) / result.units.units_per_mm,
                "fragments_dropped": int(result.stats.fragments_dropped)}
        return [path], info

    _per_specimen(ctx, "merge", _merge_key, work, "align")
    ctx.merged = {}
    columns = {"scan": ("views", "retries"),
               "align": ("steps", "residual_rms_mm", "nominal_error_max_deg",
                         "pose_error_median_deg", "pose_error_max_deg"),
               "merge": ("voxel_mm", "vertices", "triangles", "fragments_dropped")}
    rows = [{"name": s.name, **{f"{stage}_{k}": ctx.diagnostics.get(s.name, {}).get(
        stage, {}).get(k) for stage, keys in columns.items() for k in keys}}
            for s in ctx.cohort]
    write_csv(ctx.out / "scan.csv", rows,
              ["name"] + [f"{stage}_{k}" for stage, keys in columns.items() for k in keys])


def _load_merged(ctx: _Context) -> None:
    """The finished merged meshes (and their keys) of this run's specimens."""
    from ..io import load_mesh

    store = ctx.store("merge")
    for s in ctx.cohort:
        if store.done(s.name, _merge_key(ctx, s.name)):
            mesh = load_mesh(store.root / f"{s.name}.ply")
            ctx.merged[s.name] = mesh
            ctx.analysis_keys[s.name] = content_key(mesh.vertices, mesh.triangles)
    if not ctx.merged:
        raise StageError(f"{store.root}: no merged meshes; run the scan, align and merge "
                         "stages first")


_KEYS = {"scan": _scan_key, "align": _align_key, "merge": _merge_key}


# --- section -----------------------------------------------------------------------------

SECTION_FEATURES = ("heights", "curvatures", "size_free_heights", "semilandmarks")


def _stage_section(ctx: _Context) -> None:
    """Profiles and features of every specimen (one batched NURBS fit; the semilandmarks'
    Procrustes superimposition spans the cohort, so the stage is one unit), then PCA and
    clustering of each feature set into ``section/FEATURES/``."""
    from ..section.cluster import cluster_features, cluster_options, write_cluster_outputs
    from ..section.stage import profile_specimens, write_profile_outputs

    settings = ctx.settings.section
    store = ctx.store("section")
    specimens = _analysis_meshes(ctx)
    key = content_key("section", [ctx.analysis_keys[s.name] for s in specimens], settings,
                      ctx.units.name)
    manifest = None if "section" in ctx.redo else store.load("section", key)
    if manifest is None:
        with ctx.progress_bar("section", len(specimens)) as bar:
            results = profile_specimens([(s.name, s.mesh) for s in specimens], settings)
            bar.update(n=len(specimens))
        files = write_profile_outputs(results, store.root / "profiles",
                                      degree=settings.nurbs_degree, units=ctx.units)
        groups = dict(zip(ctx.cohort.names, ctx.cohort.groups))
        ok = [r for r in results if r.ok]
        info = {"failed": {r.name: r.reason for r in results if not r.ok}, "trees": {}}
        if len(ok) >= 3:
            options = cluster_options(settings,
                                      n_components=min(settings.n_components, len(ok) - 1))
            for feature in SECTION_FEATURES:
                x = np.stack([np.asarray(getattr(r, feature)).reshape(-1) for r in ok])
                result = cluster_features([r.name for r in ok], x,
                                          groups=[groups[r.name] for r in ok],
                                          options=options)
                files += write_cluster_outputs(result, store.root / feature,
                                               title=f"{feature} ({result.linkage})")
                info["trees"][feature] = {"ari": result.ari, "loo_accuracy": result.loo_accuracy,
                                          "inversions": result.inversions}
        manifest = store.commit("section", key, files, info)
        counts = {"computed": len(ok), "reused": 0, "failed": len(results) - len(ok)}
    else:
        counts = {"computed": 0, "reused": len(specimens) - len(manifest["info"]["failed"]),
                  "failed": len(manifest["info"]["failed"])}
    for name, reason in manifest["info"]["failed"].items():
        ctx.fail(name, "section", reason)
    ctx.stages["section"] = counts
    ctx.record["section"] = manifest["info"]["trees"]
    for feature, t in manifest["info"]["trees"].items():
        ctx.log(f"section: {feature:<18} ARI {t['ari']:.3f}, leave-one-out accuracy "
                f"{t['loo_accuracy']:.3f}")
    ctx.log(f"section: {counts['computed'] + counts['reused']} profiles ({counts['reused']} "
            f"reused), {counts['failed']} failed; wrote {store.root}")


# --- sai ---------------------------------------------------------------------------------

def _stage_sai(ctx: _Context) -> None:
    """Fit every specimen's SAI in batches of ``sai.batch_size`` (one jitted, vmapped call
    each); each finished specimen is committed at once, so an interrupted stage resumes."""
    from ..sai import SUMMARY_COLUMNS, convergence_picture, fit_sais, write_sai_outputs

    settings = ctx.settings.sai
    store = ctx.store("sai")
    specimens = _analysis_meshes(ctx)
    keys = {s.name: content_key("sai", ctx.analysis_keys[s.name], settings)
            for s in specimens}
    todo = [s for s in specimens
            if "sai" in ctx.redo or not store.done(s.name, keys[s.name])]
    counts = {"computed": 0, "reused": len(specimens) - len(todo), "failed": 0}
    with (ctx.progress_bar("sai", len(specimens)) as bar,
          ThreadPoolExecutor(os.cpu_count() or 1) as pool):  # files and pictures side by side
        for s in specimens:
            if s not in todo:
                ctx.note(s.name, "sai", store.load(s.name, keys[s.name])["info"])
        bar.update(n=counts["reused"], reused=True)
        size = ctx.settings.run.sai_batch_size
        for start in range(0, len(todo), size):
            chunk = todo[start:start + size]
            fits = fit_sais([(s.name, s.mesh) for s in chunk], settings)
            written = pool.map(lambda fit: fit.ok and write_sai_outputs(fit, store.root), fits)
            for fit, files in zip(fits, written):
                info = {**fit.summary(), "seconds": round(fit.seconds, 3)}
                del info["name"]
                ctx.note(fit.name, "sai", info)
                if fit.ok:
                    store.commit(fit.name, keys[fit.name], files, info)
                    counts["computed"] += 1
                else:
                    ctx.fail(fit.name, "sai", f"SAI fit: {fit.result.message}")
                    counts["failed"] += 1
                bar.update(fit.name, failed=not fit.ok)
    rows = [{"name": name, **ctx.diagnostics.get(name, {}).get("sai", {})}
            for name in (s.name for s in specimens)]
    for row in rows:
        if row.get("status") == "not converged":
            ctx.flag(row["name"], "sai", "SAI fit did not converge within the step limit")
    write_csv(ctx.out / "sai.csv", rows, [*SUMMARY_COLUMNS, "seconds"])
    groups = dict(zip(ctx.cohort.names, ctx.cohort.groups))
    done = [s.name for s in specimens if store.done(s.name, keys[s.name])]
    if done:
        convergence_picture(store.root, done, [groups[n] for n in done],
                            store.root / "convergence.png")
    ctx.stages["sai"] = counts
    ctx.log(f"sai: {counts['computed']} fitted, {counts['reused']} reused, {counts['failed']} "
            f"failed (dome level {settings.dome_level}); wrote {store.root}")


# --- compare -----------------------------------------------------------------------------

def _stage_compare(ctx: _Context) -> None:
    """All-pairs matching of the fitted SAIs: the distance matrix and its UPGMA tree, the
    SAIs matched to the medoid as vectors through PCA and the thesis's centroid clustering,
    and every group's typical SAI reconstructed as a mesh. The cohort's outputs are one
    unit; its pair matches are kept one by one (``compare/pairs.npz``,
    :class:`~fowljax.sai.compare.PairMatches`), so a specimen added or refitted is matched
    with each of the others and no other pair is matched again."""
    from ..sai.compare import PairMatches, compare_sais
    from ..sai.reconstruct import read_sai

    sai_store, store = ctx.store("sai"), ctx.store("compare")
    specimens = _analysis_meshes(ctx)
    done = [s for s in specimens
            if sai_store.done(s.name, content_key("sai", ctx.analysis_keys[s.name],
                                                  ctx.settings.sai))]
    if len(done) < 3:
        raise StageError(f"compare needs at least 3 fitted SAIs in {sai_store.root}, found "
                         f"{len(done)}; run the sai stage first")
    names = [s.name for s in done]
    sai_keys = {n: sai_store.load(n, content_key("sai", ctx.analysis_keys[n],
                                                 ctx.settings.sai))["key"] for n in names}
    key = content_key("compare", [sai_keys[n] for n in names], ctx.settings.section,
                      ctx.settings.inverse, ctx.settings.compare)
    manifest = None if "compare" in ctx.redo else store.load("compare", key)
    reused = manifest is not None
    n_pairs = len(names) * (len(names) - 1) // 2
    pair_counts = {"computed": 0, "reused": n_pairs}
    if manifest is None:
        sais = [(n, read_sai(sai_store.root / f"{n}.sai.npz")) for n in names]
        groups = dict(zip(ctx.cohort.names, ctx.cohort.groups))
        group_of = [groups[n] for n in names]
        pairs = PairMatches(store.path("pairs.npz"), sai_keys, fresh="compare" in ctx.redo)
        with ctx.progress_bar("compare", len(names) + len(set(group_of))) as bar:
            result = compare_sais(sais, group_of, store.root, section=ctx.settings.section,
                                  inverse=ctx.settings.inverse,
                                  compare=ctx.settings.compare, progress=bar.update,
                                  pairs=pairs)
        pair_counts = {"computed": pairs.computed, "reused": pairs.reused}
        manifest = store.commit("compare", key, result.files, result.info())
    ctx.record["compare"] = manifest["info"]
    ctx.stages["compare"] = {"computed": int(not reused), "reused": int(reused), "failed": 0,
                             "pairs": pair_counts}
    for reason in manifest["info"].get("flagged", []):
        ctx.flag("compare", "compare", reason)
    for what, t in manifest["info"]["trees"].items():
        ctx.log(f"compare: {what:<10} ARI {t['ari']:.3f}, leave-one-out accuracy "
                f"{t['loo_accuracy']:.3f}")
    ctx.log(f"compare: {len(names)} SAIs matched, typical shapes of "
            f"{len(manifest['info']['typical'])} groups; wrote {store.root}")


# --- report ------------------------------------------------------------------------------

def _stage_report(ctx: _Context) -> None:
    from .report import write_report

    _write_record(ctx)
    path = write_report(ctx.out)
    ctx.log(f"report: wrote {path}")


_STAGE_FUNCTIONS = {"scan": _stage_scan, "align": _stage_align, "merge": _stage_merge,
                    "section": _stage_section, "sai": _stage_sai, "compare": _stage_compare,
                    "report": _stage_report}
