"""Specimens and cohorts: meshes with group labels, loaded from a folder or built in.

A :class:`Specimen` is (name, group, mesh, metadata); a :class:`Cohort` is an ordered list
of them. Groups come from a CSV table (``name,group`` columns) or from a rule on the file
name (``"species"``: the name minus its trailing specimen letter, as in the finch files
``G.FortisA.stl``; or a regular expression with a named group ``group``).
"""

from __future__ import annotations

import dataclasses
import os
import re
import warnings
from pathlib import Path
from typing import Iterator, Mapping

import numpy as np

from ..errors import CohortError, FowljaxError, SkippedSpecimenWarning
from ..io import MESH_SUFFIXES, load_mesh, save_mesh, write_csv
from ..io.files import read_csv_rows
from .mesh import Mesh

__all__ = ["Specimen", "Cohort", "LoadFailure", "load_cohort", "group_from_name",
           "read_groups_csv", "write_cohort", "GROUP_PATTERNS"]

GROUP_PATTERNS = {
    # "G.FortisA" -> "G.Fortis": the species, minus one trailing specimen letter.
    "species": r"^(?P<group>.+?)[A-Z]$",
    # "gifu03" -> "gifu": the built-in cohort's names, minus the specimen number.
    "breed": r"^(?P<group>.+?)\d+$",
}


@dataclasses.dataclass(frozen=True, eq=False)
class Specimen:
    """One skull: a unique ``name``, its ``group`` (breed or species), the mesh, and
    free-form ``metadata`` (source file, generator parameters, pose ...)."""

    name: str
    group: str
    mesh: Mesh
    metadata: Mapping = dataclasses.field(default_factory=dict)


@dataclasses.dataclass(frozen=True)
class LoadFailure:
    """A file that could not become a specimen, and why."""

    path: str
    reason: str


@dataclasses.dataclass(frozen=True, eq=False)
class Cohort:
    """An ordered collection of specimens with unique names, plus what failed to load."""

    specimens: tuple[Specimen, ...]
    failures: tuple[LoadFailure, ...] = ()

    def __post_init__(self):
        object.__setattr__(self, "specimens", tuple(self.specimens))
        object.__setattr__(self, "failures", tuple(self.failures))
        names = [s.name for s in self.specimens]
        dupes = sorted({n for n in names if names.count(n) > 1})
        if dupes:
            raise CohortError(f"specimen names must be unique; repeated: {', '.join(dupes)}")

    def __len__(self) -> int:
        return len(self.specimens)

    def __iter__(self) -> Iterator[Specimen]:
        return iter(self.specimens)

    def __getitem__(self, key: int | str) -> Specimen:
        if isinstance(key, str):
            for s in self.specimens:
                if s.name == key:
                    return s
            raise KeyError(key)
        return self.specimens[key]

    @property
    def names(self) -> list[str]:
        return [s.name for s in self.specimens]

    @property
    def groups(self) -> list[str]:
        """The group of each specimen, in cohort order."""
        return [s.group for s in self.specimens]

    def group_names(self) -> list[str]:
        """Distinct groups in order of first appearance."""
        return list(dict.fromkeys(self.groups))

    def group_counts(self) -> dict[str, int]:
        return {g: self.groups.count(g) for g in self.group_names()}


def group_from_name(name: str, pattern: str) -> str:
    """The group encoded in a specimen name by ``pattern`` (a key of
    :data:`GROUP_PATTERNS` or a regex with a named group ``group``)."""
    regex = GROUP_PATTERNS.get(pattern, pattern)
    try:
        compiled = re.compile(regex)
    except re.error as exc:
        raise CohortError(f"group pattern {pattern!r} is not a valid regular expression: "
                          f"{exc}") from None
    if "group" not in compiled.groupindex:
        raise CohortError(f"group pattern {pattern!r} needs a named group '(?P<group>...)'")
    match = compiled.match(name)
    if match is None:
        raise CohortError(f"specimen name {name!r} does not match group pattern {pattern!r}")
    return match.group("group")


def read_groups_csv(path: str | os.PathLike) -> dict[str, str]:
    """``{name: group}`` from a CSV with a header holding ``name`` and ``group`` columns
    (UTF-8, with or without the byte-order mark spreadsheet programs write)."""
    p = Path(path)
    header, *body = read_csv_rows(p, "group", CohortError) or [[]]
    rows = [dict(zip(header, r)) for r in body if r]
    if not rows or not {"name", "group"} <= set(header):
        raise CohortError(f"{p}: needs a header row with 'name' and 'group' columns")
    table: dict[str, str] = {}
    for line, row in enumerate(rows, start=2):
        name, group = (row.get("name") or "").strip(), (row.get("group") or "").strip()
        if not name or not group:
            raise CohortError(f"{p}:{line}: empty name or group")
        if name in table:
            raise CohortError(f"{p}:{line}: specimen {name!r} listed twice")
        table[name] = group
    return table


def load_cohort(folder: str | os.PathLike, *, groups_csv: str | os.PathLike | None = None,
                group_by: str | None = None) -> Cohort:
    """Every mesh file in ``folder`` as a specimen named by its file stem.

    Groups from ``groups_csv`` or the name rule ``group_by`` (one of them). Files that fail
    to load, or have no group, are skipped with a :class:`SkippedSpecimenWarning` and listed
    in ``Cohort.failures``; the rest load. An empty result is a :class:`CohortError`.
    """
    root = Path(folder)
    if not root.is_dir():
        raise CohortError(f"{root}: specimen folder not found")
    if (groups_csv is None) == (group_by is None):
        raise CohortError("give exactly one of groups_csv (a name,group table) or group_by "
                          "(a file-name pattern)")
    table = read_groups_csv(groups_csv) if groups_csv is not None else None
    files = sorted(p for p in root.iterdir() if p.suffix.lower() in MESH_SUFFIXES)
    specimens, failures, seen = [], [], {}
    for path in files:
        try:
            if path.stem in seen:
                raise CohortError(f"{path}: specimen name {path.stem!r} is already used by "
                                  f"{seen[path.stem].name}")
            if table is not None:
                if path.stem not in table:
                    raise CohortError(f"{path}: not listed in {groups_csv}")
                group = table[path.stem]
            else:
                group = group_from_name(path.stem, group_by)
            mesh = load_mesh(path)
        except FowljaxError as exc:
            failures.append(LoadFailure(str(path), str(exc)))
            warnings.warn(f"skipped {path.name}: {exc}", SkippedSpecimenWarning, stacklevel=2)
            continue
        seen[path.stem] = path
        specimens.append(Specimen(path.stem, group, mesh, {"source": str(path)}))
    if not specimens:
        why = f"; {len(failures)} failed" if failures else ""
        raise CohortError(f"{root}: no loadable mesh files ({', '.join(MESH_SUFFIXES)}){why}")
    return Cohort(specimens, failures)


def write_cohort(cohort: Cohort, folder: str | os.PathLike, *, suffix: str = ".ply",
                 columns: list[str] | None = None) -> Path:
    """Write each specimen as ``folder/NAME.ply`` and a table ``folder/specimens.csv``.

    The table has ``name``, ``group``, ``file`` and the metadata keys in ``columns``
    (default: every metadata key, in first-seen order; arrays are written as their numbers
    separated by spaces, row-major). Returns the table's path.
    """
    out = Path(folder)
    out.mkdir(parents=True, exist_ok=True)
    if columns is None:
        columns = list(dict.fromkeys(k for s in cohort for k in s.metadata))
    rows = []
    for s in cohort:
        save_mesh(s.mesh, out / f"{s.name}{suffix}")
        rows.append({"name": s.name, "group": s.group, "file": f"{s.name}{suffix}",
                     **{k: _csv_value(s.metadata.get(k, "")) for k in columns}})
    table = out / "specimens.csv"
    write_csv(table, rows, ["name", "group", "file", *columns])
    return table


def _csv_value(value):
    if isinstance(value, np.ndarray):
        return " ".join(repr(float(x)) for x in value.ravel())
    return repr(value) if isinstance(value, float) else value
