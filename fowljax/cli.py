"""The ``fowljax`` command line: argument parsing only; the work is in the pipelines.

Exit codes, the same for every command: 0 the outputs are written and usable; 1 a data or
configuration error (one line on stderr naming the file; the traceback only with
``--debug``; what could be finished is still written); 2 a usage error (argparse);
3 (:data:`EXIT_FLAGGED`) the outputs are written but flagged: a fit or reconstruction that
did not converge, or a result built on one (each named on stderr and in the status columns);
130 interrupted. Outputs are staged and moved into place when a command ends
(:func:`_outputs`), so an error or Ctrl-C leaves none of them half written.
"""

from __future__ import annotations

import argparse
import atexit
import contextlib
import os
import sys
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import warnings
from pathlib import Path

from . import __version__
from .errors import FowljaxError

__all__ = ["main", "build_parser", "EXIT_OK", "EXIT_ERROR", "EXIT_FLAGGED"]

EXIT_OK, EXIT_ERROR, EXIT_FLAGGED = 0, 1, 3
# The commands whose -o is a folder (the others write one file, and its picture beside it).
_FOLDER_OUTPUTS = ("cohort", "sai", "profile", "cluster", "scan", "compare", "run")


def _exit_code(failed: int, flagged) -> int:
    """1 if anything failed, else 3 if anything is flagged (each printed), else 0."""
    for reason in flagged:
        print(f"fowljax: flagged: {reason}", file=sys.stderr)
    return EXIT_ERROR if failed else EXIT_FLAGGED if flagged else EXIT_OK


def _cmd_cohort(args) -> int:
    from .data.cohort import write_cohort
    from .data.phantom import builtin_cohort, load_cohort_spec

    spec = load_cohort_spec(args.spec)
    cohort = builtin_cohort(args.seed, spec)
    with _outputs(args, folder=True) as out:
        table = write_cohort(cohort, out)
    counts = ", ".join(f"{g} {n}" for g, n in cohort.group_counts().items())
    print(f"wrote {len(cohort)} specimens ({counts}) and {args.output / table.name}")
    return 0


def _cmd_info(args) -> int:
    from .io import load_mesh
    from .data.mesh import mesh_info

    failed = 0
    for path in args.meshes:
        try:
            mesh = load_mesh(path)
        except FowljaxError as exc:
            if args.debug:
                raise
            print(f"fowljax: error: {exc}", file=sys.stderr)
            failed += 1
            continue
        print(path)
        for line in mesh_info(mesh).lines():
            print(f"  {line}")
    return 1 if failed else 0


def _error(args, exc: Exception) -> None:
    """Print ``exc`` as a one-line error (re-raise it with ``--debug``)."""
    if args.debug:
        raise exc
    print(f"fowljax: error: {exc}", file=sys.stderr)


@contextlib.contextmanager
def _outputs(args, *, folder: bool):
    """Where a command writes: a staging place that becomes ``args.output`` only when the
    command ends normally (:class:`~fowljax.io.files.StagedOutput`; an error or Ctrl-C
    leaves ``args.output`` as it was), with a note of the existing files it replaced."""
    from .io.files import StagedOutput

    staged = StagedOutput(args.output, folder=folder)
    out = None
    try:
        with staged as out:
            yield out
    except (FowljaxError, OSError) as exc:
        # A message names the place the file would have had, not the staging place.
        text = str(exc) if out is None else str(exc).replace(str(out), str(args.output))
        if text == str(exc):
            raise
        raise FowljaxError(text) from exc
    if staged.replaced:
        where = args.output if folder else args.output.parent
        print(f"fowljax: note: replaced {len(staged.replaced)} existing file(s) in {where}",
              file=sys.stderr)


def _load_meshes(args) -> tuple[list, int]:
    """``(stem, Mesh)`` of every loadable ``args.meshes``, and how many failed (each
    printed). Raises :class:`~fowljax.errors.CohortError` before any work when two files
    share a stem (their outputs would overwrite each other) or a name is not UTF-8."""
    from .errors import CohortError
    from .io import load_mesh

    first = {}
    for path in args.meshes:
        try:
            path.stem.encode("utf-8")
        except UnicodeEncodeError:
            shown = os.fsencode(path).decode("utf-8", errors="backslashreplace")
            raise CohortError(f"{shown}: the file name is not UTF-8 text, which the output "
                              f"tables need; rename the file") from None
        other = first.setdefault(path.stem, path)
        if other is not path:
            raise CohortError(f"{other} and {path} have the same name {path.stem!r}, which "
                              f"names their outputs; rename one")
    specimens, failed = [], 0
    with _progress(args, "load", len(args.meshes)) as bar:
        for path in args.meshes:
            try:
                specimens.append((path.stem, load_mesh(path)))
            except FowljaxError as exc:
                _error(args, exc)
                failed += 1
                bar.update(path.name, failed=True)
            else:
                bar.update(path.name)
    return specimens, failed


def _use_every_core() -> None:
    """One JAX CPU device per core the process may run on, so batched SAI fits split their
    specimens across the cores (``fit_sais`` shards over the devices; every other stage runs
    on the first). Left alone where ``XLA_FLAGS`` sets a device count, or once JAX has
    started."""
    if "xla_force_host_platform_device_count" in os.environ.get("XLA_FLAGS", ""):
        return
    import jax

    cores = (len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity")
             else os.cpu_count() or 1)
    try:
        jax.config.update("jax_num_cpu_devices", cores)
    except RuntimeError:  # the backends are up: keep their devices
        pass


def _use_compilation_cache() -> None:
    """Keep compiled programs on disk, so a command run again skips XLA's compilation of the
    fits and solves (seconds each): in ``$FOWLJAX_CACHE_DIR``, by default
    ``$XDG_CACHE_HOME/fowljax/jax`` (``~/.cache/fowljax/jax``); ``FOWLJAX_CACHE_DIR=`` (empty)
    turns it off. Every program is stored (the small ones add up to half a second a
    command). The SAI fit's executables are kept whole beside them
    (:mod:`fowljax.executables`: no tracing either)."""
    folder = os.environ.get("FOWLJAX_CACHE_DIR")
    if folder is None:
        base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
        folder = os.path.join(base, "fowljax", "jax")
    if not folder:
        return
    import jax

    from . import executables

    jax.config.update("jax_compilation_cache_dir", folder)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    executables.use_folder(os.path.join(folder, "executables"))


def _enable_x64() -> None:
    """Float64 for the stages whose accuracy needs it (Jacobi, NURBS, ICP, inverse maps)."""
    import jax

    jax.config.update("jax_enable_x64", True)


def _cmd_sai(args) -> int:
    import dataclasses

    from .config import load_settings
    from .io import write_csv
    from .sai import SUMMARY_COLUMNS, fit_sais, write_sai_outputs

    settings = load_settings(args.config).sai
    if args.level is not None:
        settings = dataclasses.replace(settings, dome_level=args.level)
    specimens, failed = _load_meshes(args)
    if not specimens:
        return 1
    flagged, rows = [], []
    with _progress(args, "sai", len(specimens)) as bar:
        fits = fit_sais(specimens, settings, method=args.method)
        bar.update(n=len(fits))
    with (_outputs(args, folder=True) as out, _progress(args, "write", len(fits)) as bar,
          ThreadPoolExecutor(os.cpu_count() or 1) as pool):  # files and pictures side by side
        written = pool.map(lambda fit: fit.ok and write_sai_outputs(
            fit, out, picture=not args.no_pictures), fits)
        for fit, _ in zip(fits, written):
            bar.update(fit.name)
            rows.append(fit.summary())
            if fit.ok:
                print(f"{fit.name}: {fit.steps} steps, {fit.result.message}; mean distance "
                      f"{100 * fit.error_mean[-1]:.3f} % of the diagonal, edge CV "
                      f"{fit.edge_cv[-1]:.3f}")
                if fit.status != "converged":
                    flagged.append(f"{fit.name}: SAI fit {fit.result.message}")
            else:
                print(f"fowljax: error: {fit.name}: SAI fit failed: {fit.result.message}",
                      file=sys.stderr)
                failed += 1
        write_csv(out / "sai.csv", rows, SUMMARY_COLUMNS)
    return _exit_code(failed, flagged)


def _cmd_profile(args) -> int:
    from .config import load_settings
    from .section.stage import profile_specimens, write_profile_outputs
    from .units import extent_of, median_units

    _enable_x64()
    settings = load_settings(args.config).section
    specimens, failed = _load_meshes(args)
    if not specimens:
        return 1
    with _progress(args, "profile", len(specimens)) as bar:
        results = profile_specimens(specimens, settings)
        bar.update(n=len(results))
    units = median_units([extent_of(m.vertices) for _, m in specimens])
    print(units.describe("the meshes' median", option=None))
    with _outputs(args, folder=True) as out, _progress(args, "write", 1) as bar:
        write_profile_outputs(results, out, degree=settings.nurbs_degree, units=units)
        bar.update()
    for r in results:
        if r.ok:
            print(f"{r.name}: plane {r.plane.rule} (axis w{r.plane.chosen + 1}), horizontal "
                  f"line {r.profile.line_length:.3f} {units.symbol}, NURBS fit RMS "
                  f"{r.fit_rms:.2e} {units.symbol}")
        else:
            print(f"fowljax: error: {r.reason}", file=sys.stderr)
            failed += 1
    print(f"wrote {args.output}")
    return 1 if failed else 0


def _cmd_cluster(args) -> int:
    from .section.cluster import cluster_files, cluster_options
    from .config import load_settings

    _enable_x64()
    given = {key: value for key, value in (
        ("n_components", args.pcs), ("linkage", args.linkage),
        ("bootstrap_replicates", args.bootstrap), ("seed", args.seed)) if value is not None}
    options = cluster_options(load_settings(args.config).section, **given)
    with _outputs(args, folder=True) as out:
        result, paths = cluster_files(
            out, features_csv=args.features, scores_csv=args.scores,
            proportions=args.proportions, distances_csv=args.distances,
            groups_csv=args.groups, title=(args.features or args.scores or args.distances).stem,
            options=options)
    if result.proportions is not None:
        shown = ", ".join(f"{p:.2f}" for p in result.proportions[:result.n_components])
        print(f"PC proportions (%): {shown}")
    if result.ari is not None:
        print(f"{result.linkage} tree, k = {result.k}: adjusted Rand index {result.ari:.3f}, "
              f"leave-one-out nearest-neighbour accuracy {result.loo_accuracy:.3f}")
    if result.inversions:
        print(f"{result.inversions} inversion(s) in the {result.linkage} tree")
    print(f"wrote {len(paths)} files to {args.output}")
    return 0


def _cmd_scan(args) -> int:
    from .config import load_settings
    from .io import load_mesh
    from .scan.capture import scan_mesh

    settings = load_settings(args.config)
    mesh = None if args.port else load_mesh(args.mesh)
    error = settings.scan.turntable_error_deg if args.turntable_error is None \
        else args.turntable_error
    result = scan_mesh(mesh, args.output, settings, port=args.port, views=args.views,
                       turntable_error_deg=0.0 if args.port else error, seed=args.seed)
    print(f"{len(result.files)} views ({len(result.captured)} captured, {len(result.kept)} "
          f"kept from an earlier run) in {result.seconds:.1f} s; wrote {result.conf_path}")
    return 0


def _cmd_align(args) -> int:
    from .scan.align import align_directory
    from .config import load_settings

    _enable_x64()
    with _outputs(args, folder=False) as out:
        result = align_directory(args.directory, args.conf, out,
                                 load_settings(args.config).align, fixed=args.fixed,
                                 units_per_mm=args.units_per_mm)
    mm = result.units.units_per_mm
    print(result.units.describe("the scans'"))
    print(f"{len(result.poses)} views aligned ({result.steps} multi-view steps); "
          f"mean point-to-plane residual {np.mean(result.residuals) / mm:.4g} mm (pairwise "
          f"ICP alone {np.mean(result.pairwise_residuals) / mm:.4g} mm); wrote {args.output}")
    return 0


def _cmd_merge(args) -> int:
    from .config import load_settings
    from .scan.merge import merge_directory

    _enable_x64()
    with _outputs(args, folder=False) as out:
        result = merge_directory(args.directory, args.conf, out,
                                 load_settings(args.config).merge, voxel=args.voxel,
                                 units_per_mm=args.units_per_mm)
    mesh, stats = result.mesh, result.stats
    if result.units is not None:
        print(result.units.describe("the scans'"))
        voxel = f"voxel {stats.voxel / result.units.units_per_mm:.4g} mm"
    else:
        voxel = f"voxel {stats.voxel:.4g} (data units, given)"
    print(f"merged into {mesh.n_vertices} vertices, {mesh.n_triangles} triangles ({voxel}); "
          f"wrote {args.output}")
    return 0


def _cmd_reconstruct(args) -> int:
    from .config import load_settings
    from .sai.reconstruct import reconstruct_file

    _enable_x64()
    with _outputs(args, folder=False) as out, _progress(args, "rebuild", 1) as bar:
        rec = reconstruct_file(args.sai, out, method=args.method,
                               settings=load_settings(args.config).inverse,
                               picture=args.picture)
        bar.update(args.sai.name)
    print(f"{rec.method}: {rec.steps} steps, {rec.result.message}; simplex-angle RMS "
          f"{rec.phi_rms:.3g} rad, metric RMS {rec.metric_rms:.3g}; wrote {args.output}")
    return _exit_code(0, [] if rec.converged else
                      [f"{args.output}: reconstruction {rec.result.message}"])


def _cmd_match(args) -> int:
    import json

    from .config import load_settings
    from .sai.reconstruct import match_files, match_options

    _enable_x64()
    options = match_options(load_settings(args.config).compare)
    with _progress(args, "match", 1) as bar:
        result = match_files(args.a, args.b, mirror=args.mirror, options=options)
        bar.update()
    if args.json:
        print(json.dumps(result))
    else:
        r = np.asarray(result["rotation"])
        angle = np.degrees(np.arccos(np.clip((np.trace(r) - 1) / 2, -1, 1)))
        print(f"distance {result['distance']:.5g} rad (mean |phi_A - phi_B|); B is A turned "
              f"by {angle:.2f} degrees{', mirrored' if result['mirrored'] else ''}, scaled "
              f"by {result['scale_ratio']:.4g}")
    return _exit_code(0, [f"{p}: SAI fit did not converge" for p in result["unconverged"]])


def _cmd_interpolate(args) -> int:
    from .config import load_settings
    from .sai.reconstruct import interpolate_files

    _enable_x64()
    settings = load_settings(args.config)
    with _outputs(args, folder=False) as out, _progress(args, "interpolate", 1) as bar:
        rec, match = interpolate_files(args.a, args.b, args.s, out, mirror=args.mirror,
                                       settings=settings.inverse, picture=args.picture,
                                       compare=settings.compare)
        bar.update()
    print(f"s = {args.s:g}: match distance {match['distance']:.4g}; {rec.method} "
          f"reconstruction {rec.result.message}; wrote {args.output}")
    return _exit_code(0, [f"{p}: SAI fit did not converge" for p in match["unconverged"]]
                      + ([] if rec.converged else
                         [f"{args.output}: reconstruction {rec.result.message}"]))


def _cmd_compare(args) -> int:
    from .sai.compare import compare_folder
    from .config import load_settings

    _enable_x64()
    settings = load_settings(args.config)
    with _outputs(args, folder=True) as out:
        result = compare_folder(args.directory, args.groups, out, section=settings.section,
                                inverse=settings.inverse, compare=settings.compare,
                                mirror=args.mirror, typical=not args.no_typical,
                                progress=lambda total: _progress(args, "compare", total))
    print(f"{len(result.names)} specimens in {len(set(result.groups))} groups, "
          f"{result.n_pairs} pairs matched (dome level {result.level}, mirror "
          f"{'on' if result.mirror else 'off'}); medoid {result.names[result.medoid]}")
    labels = {"distances": "SAI distances", "vectors": "matched SAIs", "nodes": "fitted nodes"}
    for name, r in result.trees.items():
        lead = " (the settings' tree)" if name == result.tree else ""
        print(f"{labels[name]:<14} {r.linkage} tree, k = {r.k}: adjusted Rand index "
              f"{r.ari:.3f}, leave-one-out nearest-neighbour accuracy {r.loo_accuracy:.3f}"
              + lead)
    unsolved = [g for g, t in result.typical.items() if t["result"] != "successful"]
    if result.typical:
        print(f"typical shapes of {len(result.typical)} groups"
              + (f" ({len(unsolved)} not converged: {', '.join(unsolved)})" if unsolved else ""))
    if result.skipped:
        print(f"{len(result.skipped)} unreadable SAI file(s) skipped: "
              + ", ".join(Path(f.path).name for f in result.skipped))
    print(f"wrote {len(result.files)} files to {args.output}")
    return _exit_code(len(result.skipped), result.flagged)


def _cmd_run(args) -> int:
    from .config import load_settings
    from .run.pipeline import STAGES, CohortInput, run

    settings = load_settings(args.config)
    stages = STAGES if args.stages is None else tuple(args.stages.split(","))
    redo = () if args.redo is None else tuple(args.redo.split(","))
    cohort = CohortInput(args.specimens, args.groups, args.group_by, args.seed,
                         args.cohort_spec)
    summary = run(settings, args.output, cohort=cohort, scan=args.scan, stages=stages,
                  redo=redo, progress=args.progress, units_per_mm=args.units_per_mm)
    return _exit_code(len(summary.failures), [f"{f.path}: {f.reason}" for f in summary.flagged])


def _add_progress(p: argparse.ArgumentParser) -> None:
    p.add_argument("--progress", default="auto", choices=("auto", "bar", "lines", "quiet"),
                   help="a progress bar on a terminal, one line per step when it ends "
                        "otherwise (auto)")


def _add_units(p: argparse.ArgumentParser, whose: str) -> None:
    p.add_argument("--units-per-mm", type=float, default=None, metavar="F",
                   help=f"{whose} units per mm (metres: 0.001); default: read off their size "
                        f"(under 5 across: metres, else millimetres)")


def _progress(args, stage: str, total: int):
    """A :class:`~fowljax.run.progress.Progress` of the command's mode (``--progress``)."""
    from .run.progress import Progress

    return Progress(stage, total, mode=args.progress)


def _add_config(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", type=Path, default=None, metavar="TOML",
                   help="settings merged over the shipped configs/thesis.toml")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="fowljax",
        description="3D skull shape to phylogenetic evidence (Uehara 2004, in JAX).")
    parser.add_argument("--debug", action="store_true",
                        help="show the full traceback of an error")
    parser.add_argument("--version", action="version", version=f"fowljax {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("cohort", help="write the built-in cohort of phantom fowl skulls",
                       description="Write the built-in cohort (5 breeds, 24 phantom skulls) as "
                                   "PLY files plus DIR/specimens.csv with each specimen's "
                                   "group and generator parameters.")
    p.add_argument("-o", "--output", required=True, type=Path, metavar="DIR")
    p.add_argument("--seed", type=int, default=None,
                   help="random seed (default: the seed in the cohort spec)")
    p.add_argument("--spec", type=Path, default=None, metavar="TOML",
                   help="cohort spec (default: the shipped configs/cohort.toml)")
    p.set_defaults(func=_cmd_cohort)

    p = sub.add_parser("info", help="print the facts of mesh files",
                       description="Load each mesh (PLY, STL, OBJ, OFF), validate it and print "
                                   "counts, bounding box, watertightness, components, Euler "
                                   "characteristic and genus.")
    p.add_argument("meshes", nargs="+", type=Path, metavar="MESH")
    p.set_defaults(func=_cmd_info)

    p = sub.add_parser("sai", help="fit the 2-simplex mesh and write each mesh's SAI",
                       description="Fit the deformable 2-simplex mesh onto every mesh (one "
                                   "batched call) and write NAME.sai.npz, NAME.fit.ply, "
                                   "NAME.sai.ply (sphere coloured by simplex angle: red "
                                   "convex, blue concave), NAME.sai.png and sai.csv (a "
                                   "status per mesh). Exit code 3: a fit did not converge.")
    p.add_argument("meshes", nargs="+", type=Path, metavar="MESH")
    p.add_argument("--no-pictures", action="store_true",
                   help="skip the NAME.sai.png pictures (the slowest output)")
    p.add_argument("-o", "--output", required=True, type=Path, metavar="DIR")
    p.add_argument("--level", type=int, default=None, choices=range(7),
                   help="dome subdivision level (default: the config's, 4 = 5120 nodes)")
    p.add_argument("--method", default=None, choices=("thesis", "spring", "fast", "both"),
                   help="thesis: exact search, no spring force; spring: + spring force; "
                        "fast: + fast search; both: spring force and fast search (default: "
                        "what the config's search and gamma say, shipped: both)")
    _add_progress(p)
    _add_config(p)
    p.set_defaults(func=_cmd_sai)

    p = sub.add_parser("profile", help="cross-section profiles and their feature vectors",
                       description="For every mesh: the characteristic plane, the mid-sagittal "
                                   "profile, its least-squares NURBS and the feature vectors "
                                   "(thesis ch. 3). Writes heights.csv, curvatures.csv, "
                                   "size_free_heights.csv, semilandmarks.csv, planes.csv and "
                                   "per specimen the curve, control points and a picture.")
    p.add_argument("meshes", nargs="+", type=Path, metavar="MESH")
    p.add_argument("-o", "--output", required=True, type=Path, metavar="DIR")
    _add_progress(p)
    _add_config(p)
    p.set_defaults(func=_cmd_profile)

    p = sub.add_parser("cluster", help="PCA, clustering, bootstrap tree of a feature table",
                       description="PCA (Jacobi) of a feature table (rows = specimens, first "
                                   "column name), weighted scores, clustering (thesis: centroid "
                                   "linkage) with bootstrap support, the variance tables of eq. "
                                   "3.13-3.14, and agreement with the groups. Or re-analyse "
                                   "published PC scores (--scores with --proportions), or "
                                   "cluster a distance matrix (--distances).")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("features", nargs="?", type=Path, default=None, metavar="FEATURES.csv",
                     help="a feature table, or landmarks as a TPS file (FILE.tps) or "
                          "a folder of 3D Slicer point lists (NAME.mrk.json): each "
                          "specimen's coordinates are its features")
    src.add_argument("--scores", type=Path, default=None, metavar="CSV",
                     help="published PC scores (name, PC1, PC2, ...)")
    src.add_argument("--distances", type=Path, default=None, metavar="CSV",
                     help="a square distance matrix with a name column")
    p.add_argument("--proportions", default=None, metavar="P1,P2,...",
                   help="the proportions (%%) of the PCs in --scores")
    p.add_argument("--groups", type=Path, default=None, metavar="CSV",
                   help="table with name,group columns (for colours, variance and agreement)")
    p.add_argument("-o", "--output", required=True, type=Path, metavar="DIR")
    p.add_argument("--pcs", type=int, default=None, help="number of PCs (default: config's)")
    p.add_argument("--linkage", default=None, choices=("centroid", "upgma", "ward", "nj"))
    p.add_argument("--bootstrap", type=int, default=None, metavar="N",
                   help="bootstrap replicates (default: config's; 0 for none)")
    p.add_argument("--seed", type=int, default=None, help="bootstrap seed")
    _add_config(p)
    p.set_defaults(func=_cmd_cluster)

    p = sub.add_parser("scan", help="capture range images of a specimen (virtual or real rig)",
                       description="Capture the configured views through the scanner protocol "
                                   "(docs/SCANNER.md): with no --port, a virtual scanner renders "
                                   "MESH. Writes DIR/viewNN.ply (range grids) and DIR/scan.conf "
                                   "(the rig's nominal poses); a re-run resumes.")
    p.add_argument("mesh", type=Path, metavar="MESH", nargs="?",
                   help="the specimen (needed for the virtual scanner)")
    p.add_argument("-o", "--output", required=True, type=Path, metavar="DIR")
    p.add_argument("--views", type=int, default=None, help="the first N configured views")
    p.add_argument("--port", default=None, metavar="URL",
                   help="serial URL of a scanner (e.g. /dev/ttyUSB0); default: virtual")
    p.add_argument("--turntable-error", type=float, default=None, metavar="DEG",
                   help="virtual rig's turntable error (default: the config's)")
    p.add_argument("--seed", type=int, default=None, help="seed of the virtual rig's noise")
    _add_config(p)
    p.set_defaults(func=_cmd_scan)

    p = sub.add_parser("align", help="register range images: ICP and multi-view refinement",
                       description="Pairwise ICP of each view against the views already placed, "
                                   "then a simultaneous multi-view refinement (point-to-plane, "
                                   "Lorentzian weights, one view fixed), from the poses of "
                                   "IN.conf; writes the refined poses (thesis 2.2).")
    p.add_argument("directory", type=Path, metavar="DIR")
    p.add_argument("--conf", required=True, type=Path, metavar="IN.conf")
    p.add_argument("-o", "--output", required=True, type=Path, metavar="OUT.conf")
    p.add_argument("--fixed", type=int, default=0, help="the view that keeps its pose")
    _add_units(p, "the scans'")
    _add_config(p)
    p.set_defaults(func=_cmd_align)

    p = sub.add_parser("merge", help="fuse aligned range images into one mesh",
                       description="Volumetric signed-distance fusion (Curless & Levoy; thesis "
                                   "2.3) of the scans a .conf lists, at its poses, in a sparse "
                                   "band of voxel blocks; marching cubes; small fragments "
                                   "dropped.")
    p.add_argument("directory", type=Path, metavar="DIR")
    p.add_argument("--conf", required=True, type=Path, metavar="POSES.conf")
    p.add_argument("-o", "--output", required=True, type=Path, metavar="MESH.ply")
    p.add_argument("--voxel", type=float, default=None, metavar="SIZE",
                   help="voxel size in the data's units (default: the config's voxel_size_mm "
                        "in the data's units)")
    _add_units(p, "the scans'")
    _add_config(p)
    p.set_defaults(func=_cmd_merge)

    p = sub.add_parser("reconstruct", help="rebuild a shape from an SAI's simplex angles",
                       description="Inverse mapping (thesis 4.3.5): the 2-simplex mesh whose "
                                   "simplex angles are the SAI's, by the thesis's iteration or "
                                   "an optimistix least-squares solve, at the fit's scale.")
    p.add_argument("sai", type=Path, metavar="A.sai.npz")
    p.add_argument("-o", "--output", required=True, type=Path, metavar="A.rec.ply")
    p.add_argument("--method", default=None, choices=("thesis", "least_squares"))
    p.add_argument("--picture", action="store_true", help="also write a PNG beside it")
    _add_progress(p)
    _add_config(p)
    p.set_defaults(func=_cmd_reconstruct)

    p = sub.add_parser("match", help="match two SAIs: distance and rotation",
                       description="Score all 3n node correspondences of two SAIs on one "
                                   "dome as rotations of the sphere (thesis 4.4), refine the "
                                   "best continuously, print the distance and rotation.")
    p.add_argument("a", type=Path, metavar="A.sai.npz")
    p.add_argument("b", type=Path, metavar="B.sai.npz")
    p.add_argument("--mirror", action="store_true", help="also try the mirror image")
    p.add_argument("--json", action="store_true",
                   help="print a JSON object (distance, rotation, mirrored, ...)")
    _add_config(p)
    _add_progress(p)
    p.set_defaults(func=_cmd_match)

    p = sub.add_parser("interpolate", help="a shape between two SAIs (eq. 4.11)",
                       description="Match B to A, blend phi = (1 - s) phi_A + s phi_B, and "
                                   "rebuild the shape by inverse mapping.")
    p.add_argument("a", type=Path, metavar="A.sai.npz")
    p.add_argument("b", type=Path, metavar="B.sai.npz")
    p.add_argument("--s", type=_fraction, default=0.5,
                   help="in [0, 1]: 0 gives A, 1 gives B (default 0.5)")
    p.add_argument("-o", "--output", required=True, type=Path, metavar="C.ply")
    p.add_argument("--mirror", action="store_true", help="also try the mirror image")
    p.add_argument("--picture", action="store_true", help="also write a PNG beside it")
    _add_progress(p)
    _add_config(p)
    p.set_defaults(func=_cmd_interpolate)

    p = sub.add_parser("compare", help="compare the SAIs of a folder: distances, PCA, trees",
                       description="Match every pair of DIR/NAME.sai.npz (thesis 4.4, 4.8.2): "
                                   "distances.csv (square, a name column) and its UPGMA tree in "
                                   "distances/, the SAIs matched to the medoid through PCA and "
                                   "clustering in vectors/ (tables, Newick, dendrograms, "
                                   "agreement with the groups), and each group's typical shape "
                                   "rebuilt from its mean SAI in typical/GROUP.ply and .png.")
    p.add_argument("directory", type=Path, metavar="DIR")
    p.add_argument("--groups", required=True, type=Path, metavar="CSV",
                   help="table with name,group columns, one row per SAI in DIR")
    p.add_argument("-o", "--output", required=True, type=Path, metavar="OUT")
    p.add_argument("--mirror", action=argparse.BooleanOptionalAction, default=False,
                   help="also try the mirror image in every match (default: no)")
    p.add_argument("--no-typical", action="store_true",
                   help="skip the typical shapes (inverse mapping of each group's mean SAI)")
    _add_progress(p)
    _add_config(p)
    p.set_defaults(func=_cmd_compare)

    p = sub.add_parser("run", help="the main job (default: on the built-in cohort)",
                       description="Run the pipeline on the built-in cohort, or on a folder of "
                                   "meshes with groups from a CSV or a file-name pattern.")
    _add_config(p)
    p.add_argument("-o", "--output", type=Path, default=Path("results"), metavar="DIR",
                   help="output folder (default: results)")
    p.add_argument("--specimens", type=Path, default=None, metavar="DIR",
                   help="folder of mesh files (default: the built-in cohort)")
    groups = p.add_mutually_exclusive_group()
    groups.add_argument("--groups", type=Path, default=None, metavar="CSV",
                        help="table with name,group columns")
    groups.add_argument("--group-by", default=None, metavar="PATTERN",
                        help="'species' (name minus a trailing specimen letter), 'breed' "
                             "(name minus trailing digits) or a regex with (?P<group>...)")
    p.add_argument("--seed", type=int, default=None, help="seed of the built-in cohort")
    p.add_argument("--scan", action=argparse.BooleanOptionalAction, default=None,
                   help="scan, align and merge each mesh through the virtual rig first and "
                        "analyse the merged meshes (thesis ch. 2; about 6 s a specimen). "
                        "Default: on for the built-in cohort, off for --specimens")
    p.add_argument("--cohort-spec", type=Path, default=None, metavar="TOML",
                   help="spec of the built-in cohort (default: the shipped configs/cohort.toml)")
    p.add_argument("--stages", default=None, metavar="LIST",
                   help="comma-separated stages to run (default: all); the stages they need "
                        "must have finished in an earlier run into the same folder")
    p.add_argument("--redo", default=None, metavar="LIST",
                   help="comma-separated stages whose finished work is recomputed anyway")
    _add_progress(p)
    _add_units(p, "the meshes' (and scans')")
    p.set_defaults(func=_cmd_run)
    for name, p in sub.choices.items():
        # --debug after the command too (the top level's value stands when it is not given)
        p.add_argument("--debug", action="store_true", default=argparse.SUPPRESS,
                       help="show the full traceback of an error")
        for action in p._actions:
            if "--output" in action.option_strings and action.help is None:
                action.help = ("the output folder" if name in _FOLDER_OUTPUTS
                               else "the output file")
    return parser


def _check_writable(path: Path, folder: bool) -> None:
    """Refuse, before any work, an output path that cannot be written: below a file, a
    file where a folder goes (``folder``) or a folder where a file goes, or in a folder the
    process may not write to."""
    target = Path(path).absolute()
    if target.exists() and target.is_dir() != folder:
        want, found = ("a folder", "a file") if folder else ("a file", "a folder")
        raise FowljaxError(f"{path}: cannot write there: the output is {want} and {path} is "
                           f"{found}")
    place = target
    while not place.exists() and place != place.parent:
        place = place.parent
    if place != target and not place.is_dir():
        raise FowljaxError(f"{path}: cannot write there: {place} is a file, not a folder")
    if not os.access(place, os.W_OK | (os.X_OK if place.is_dir() else 0)):
        raise FowljaxError(f"{path}: cannot write there: {place} is not writable")


def _fraction(text: str) -> float:
    """An argparse type: a number in [0, 1]."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not 0.0 <= value <= 1.0:
        raise argparse.ArgumentTypeError(f"must be in [0, 1], got {text}")
    return value


def _show_warning(message, category, filename, lineno, file=None, line=None):
    print(f"fowljax: warning: {message}", file=sys.stderr if file is None else file)


def console() -> int:
    """The ``fowljax`` command: :func:`main` in a process of its own, with every core a JAX
    device (24 skulls fit 1.4x faster on two cores; docs/BENCHMARKS.md) and JAX's
    persistent compilation cache on (:func:`_use_compilation_cache`). Once every output is
    closed and the exit handlers have run, the process ends without the interpreter's
    teardown of JAX's modules and backends (0.2-0.6 s a command)."""
    _use_every_core()
    _use_compilation_cache()
    code = main()
    sys.stdout.flush()
    sys.stderr.flush()
    atexit._run_exitfuncs()
    os._exit(code)


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command == "run" and args.specimens is not None and not (args.groups or args.group_by):
        parser.error("run --specimens needs --groups CSV or --group-by PATTERN")
    if args.command == "run" and args.specimens is None and (args.groups or args.group_by):
        parser.error("--groups and --group-by apply only with --specimens")
    if args.command == "scan" and (args.mesh is None) == (args.port is None):
        parser.error("scan needs MESH (virtual scanner) or --port URL (a real one)")
    with warnings.catch_warnings():  # the caller's warning display is restored afterwards
        if not args.debug:
            warnings.showwarning = _show_warning
        return _run_command(args)


def _run_command(args) -> int:
    try:
        if getattr(args, "output", None) is not None:
            _check_writable(args.output, folder=args.command in _FOLDER_OUTPUTS)
        return args.func(args)
    except KeyboardInterrupt as exc:
        note = f" ({exc})" if str(exc) else ""
        print(f"fowljax: interrupted{note}", file=sys.stderr)
        return 130
    except (FowljaxError, OSError) as exc:
        if args.debug:
            raise
        print(f"fowljax: error: {exc}", file=sys.stderr)
        return 1
