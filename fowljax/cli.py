"""The ``fowljax`` command line: argument parsing only; the work is in the pipelines.

Exit codes: 0 ok, 1 a data or configuration error (one line on stderr; the traceback only
with ``--debug``), 2 a usage error (argparse), 130 interrupted.
"""

from __future__ import annotations

import argparse
import sys
import warnings
from pathlib import Path

from .errors import FowljaxError

__all__ = ["main", "build_parser"]


def _cmd_cohort(args) -> int:
    from .cohort import write_cohort
    from .phantom import builtin_cohort, load_cohort_spec

    spec = load_cohort_spec(args.spec)
    cohort = builtin_cohort(args.seed, spec)
    table = write_cohort(cohort, args.output)
    counts = ", ".join(f"{g} {n}" for g, n in cohort.group_counts().items())
    print(f"wrote {len(cohort)} specimens ({counts}) and {table}")
    return 0


def _cmd_info(args) -> int:
    from .io import load_mesh
    from .mesh import mesh_info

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


def _cmd_sai(args) -> int:
    import dataclasses

    from .config import load_settings
    from .io import load_mesh
    from .sai import fit_sais, write_sai_outputs

    settings = load_settings(args.config).sai
    if args.level is not None:
        settings = dataclasses.replace(settings, dome_level=args.level)
    specimens, failed = [], 0
    for path in args.meshes:
        try:
            specimens.append((path.stem, load_mesh(path)))
        except FowljaxError as exc:
            if args.debug:
                raise
            print(f"fowljax: error: {exc}", file=sys.stderr)
            failed += 1
    if not specimens:
        return 1
    for fit in fit_sais(specimens, settings, method=args.method):
        if fit.ok:
            write_sai_outputs(fit, args.output)
            print(f"{fit.name}: {fit.steps} steps, {fit.result.message}; mean distance "
                  f"{100 * fit.error_mean[-1]:.3f} % of the diagonal, edge CV "
                  f"{fit.edge_cv[-1]:.3f}")
        else:
            print(f"fowljax: error: {fit.name}: SAI fit failed: {fit.result.message}",
                  file=sys.stderr)
            failed += 1
    return 1 if failed else 0


def _cmd_run(args) -> int:
    from .config import load_settings
    from .pipeline import STAGES, run

    settings = load_settings(args.config)
    stages = STAGES if args.stages is None else tuple(args.stages.split(","))
    redo = () if args.redo is None else tuple(args.redo.split(","))
    summary = run(settings, args.output, specimens=args.specimens, groups_csv=args.groups,
                  group_by=args.group_by, seed=args.seed, cohort_spec=args.cohort_spec,
                  stages=stages, redo=redo,
                  progress=args.progress)
    return 1 if summary.failures else 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="fowljax",
        description="3D skull shape to phylogenetic evidence (Uehara 2004, in JAX).")
    parser.add_argument("--debug", action="store_true",
                        help="show the full traceback of an error")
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
                                   "convex, blue concave) and NAME.sai.png.")
    p.add_argument("meshes", nargs="+", type=Path, metavar="MESH")
    p.add_argument("-o", "--output", required=True, type=Path, metavar="DIR")
    p.add_argument("--level", type=int, default=None, choices=range(7),
                   help="dome subdivision level (default: the config's, 4 = 5120 nodes)")
    p.add_argument("--method", default=None, choices=("thesis", "spring", "fast", "both"),
                   help="thesis: exact search, no spring force; spring: + spring force; "
                        "fast: + fast search; both: spring force and fast search (default: "
                        "what the config's search and gamma say, shipped: both)")
    p.add_argument("--config", type=Path, default=None, metavar="TOML",
                   help="settings merged over the shipped configs/thesis.toml")
    p.set_defaults(func=_cmd_sai)

    p = sub.add_parser("run", help="the main job (default: on the built-in cohort)",
                       description="Run the pipeline on the built-in cohort, or on a folder of "
                                   "meshes with groups from a CSV or a file-name pattern.")
    p.add_argument("--config", type=Path, default=None, metavar="TOML",
                   help="settings merged over the shipped configs/thesis.toml")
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
    p.add_argument("--cohort-spec", type=Path, default=None, metavar="TOML",
                   help="spec of the built-in cohort (default: the shipped configs/cohort.toml)")
    p.add_argument("--stages", default=None, metavar="LIST",
                   help="comma-separated stages to run (default: all); the stages they need "
                        "must have finished in an earlier run into the same folder")
    p.add_argument("--redo", default=None, metavar="LIST",
                   help="comma-separated stages whose finished work is recomputed anyway")
    p.add_argument("--progress", default="auto", choices=("auto", "bar", "lines", "quiet"),
                   help="progress bars on a terminal, one line per stage otherwise (auto)")
    p.set_defaults(func=_cmd_run)
    return parser


def _show_warning(message, category, filename, lineno, file=None, line=None):
    print(f"fowljax: warning: {message}", file=sys.stderr if file is None else file)


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command == "run" and args.specimens is not None and not (args.groups or args.group_by):
        parser.error("run --specimens needs --groups CSV or --group-by PATTERN")
    if args.command == "run" and args.specimens is None and (args.groups or args.group_by):
        parser.error("--groups and --group-by apply only with --specimens")
    if not args.debug:
        warnings.showwarning = _show_warning
    try:
        return args.func(args)
    except KeyboardInterrupt:
        print("fowljax: interrupted", file=sys.stderr)
        return 130
    except (FowljaxError, OSError) as exc:
        if args.debug:
            raise
        print(f"fowljax: error: {exc}", file=sys.stderr)
        return 1
