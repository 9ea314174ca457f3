"""Landmark files: the TPS layout of tpsDig, MorphoJ and geomorph's ``readland.tps``, and
3D Slicer's markups point lists (``.mrk.json``, SlicerMorph's landmark files).

TPS: one block per specimen: ``LM=K``, then K lines of coordinates (2 or 3 numbers each),
then ``ID=name``; other ``KEY=value`` lines (``IMAGE=``, ``SCALE=``, ``COMMENT=``) are
ignored on reading. Coordinates are written with 10 significant digits.

Markups: one ``Fiducial`` markup per file (Slicer's markups schema v1.0.3), its control
points labelled ``NAME-1`` ... in order, positions in millimetres in the axes of the mesh
file, declared ``LPS``: the system Slicer reads a mesh file without a coordinate-system
header in, so the points lie on the mesh loaded beside them. Reading accepts ``RAS`` (turned
to LPS) and micrometres (turned to millimetres).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from ..errors import FowljaxError
from .files import write_bytes_atomic

__all__ = ["LandmarkFileError", "read_tps", "write_tps", "MARKUPS_SCHEMA", "write_markups",
           "read_markups", "read_markups_folder"]

MARKUPS_SCHEMA = ("https://raw.githubusercontent.com/slicer/slicer/master/Modules/Loadable/"
                  "Markups/Resources/Schema/markups-schema-v1.0.3.json#")


class LandmarkFileError(FowljaxError, ValueError):
    """A landmark file that cannot be read; the message names the file and the line."""


def write_tps(path: str | os.PathLike, names, landmarks) -> Path:
    """Write ``landmarks`` (n, K, d), d = 2 or 3, one block per name, atomically."""
    x = np.asarray(landmarks, dtype=np.float64)
    names = [str(n) for n in names]
    if x.ndim != 3 or x.shape[2] not in (2, 3) or len(names) != x.shape[0]:
        raise ValueError(f"landmarks must be (n, K, 2 or 3) for {len(names)} names, "
                         f"got {x.shape}")
    if not np.isfinite(x).all():
        raise ValueError(f"{path}: not written: landmarks that are not finite")
    lines = []
    for name, block in zip(names, x):
        lines.append(f"LM={len(block)}")
        lines += [" ".join(f"{v:.10g}" for v in row) for row in block]
        lines.append(f"ID={name}")
    write_bytes_atomic(path, ("\n".join(lines) + "\n").encode("utf-8"))
    return Path(path)


def read_tps(path: str | os.PathLike) -> tuple[list[str], np.ndarray]:
    """The names (``ID=``; the block's number when there is none) and landmarks (n, K, d)
    of a TPS file; every block must have the same K and d. :class:`LandmarkFileError`
    names the file and line of anything malformed."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8-sig")
    except FileNotFoundError:
        raise LandmarkFileError(f"{p}: landmark file not found") from None
    except UnicodeDecodeError as exc:
        raise LandmarkFileError(f"{p}: not a text file: {exc}") from None
    lines = text.splitlines()
    names, blocks, k = [], [], 0
    while k < len(lines):
        line = lines[k].strip()
        k += 1
        if not line:
            continue
        key, _, value = line.partition("=")
        if key.strip().upper() == "ID":
            if not blocks or len(names) == len(blocks):
                raise LandmarkFileError(f"{p}:{k}: ID= without an LM= block before it")
            names.append(value.strip())
        elif key.strip().upper() == "LM":
            try:
                count = int(value)
            except ValueError:
                raise LandmarkFileError(f"{p}:{k}: LM= needs a count, got {value!r}") from None
            if len(names) < len(blocks):
                names.append(str(len(blocks)))
            rows = []
            for j in range(count):
                if k + j >= len(lines):
                    raise LandmarkFileError(f"{p}:{k + j + 1}: the file ends inside a block "
                                            f"of {count} landmarks")
                try:
                    rows.append([float(v) for v in lines[k + j].split()])
                except ValueError:
                    raise LandmarkFileError(f"{p}:{k + j + 1}: not a row of numbers: "
                                            f"{lines[k + j].strip()!r}") from None
            if any(len(r) not in (2, 3) or len(r) != len(rows[0]) for r in rows):
                raise LandmarkFileError(f"{p}:{k}: each landmark needs 2 or 3 coordinates")
            blocks.append(np.array(rows, dtype=np.float64).reshape(count, -1))
            k += count
        elif "=" not in line:
            raise LandmarkFileError(f"{p}:{k}: expected LM=, ID= or another KEY=value line, "
                                    f"got {line!r}")
    if not blocks:
        raise LandmarkFileError(f"{p}: no LM= block")
    if len(names) < len(blocks):
        names.append(str(len(blocks)))
    if len({b.shape for b in blocks}) != 1:
        raise LandmarkFileError(f"{p}: blocks of different sizes "
                                f"{sorted({b.shape for b in blocks})}")
    x = np.stack(blocks)
    if not np.isfinite(x).all():
        raise LandmarkFileError(f"{p}: coordinates that are not finite")
    return names, x


def write_markups(path: str | os.PathLike, name: str, points, *, units_per_mm: float = 1.0,
                  description: str = "") -> Path:
    """Write ``points`` (K, 3), in data units with ``units_per_mm`` of them to a millimetre,
    as the Slicer point list ``name`` (module docstring), atomically."""
    x = np.asarray(points, dtype=np.float64)
    if x.ndim != 2 or x.shape[1] != 3:
        raise ValueError(f"points must be (K, 3), got {x.shape}")
    if not np.isfinite(x).all():
        raise ValueError(f"{path}: not written: landmarks that are not finite")
    if not units_per_mm > 0:
        raise ValueError(f"units_per_mm must be positive, got {units_per_mm}")
    mm = x / units_per_mm
    points = [{"id": str(k + 1), "label": f"{name}-{k + 1}", "description": description,
               "position": [float(f"{v:.10g}") for v in row], "positionStatus": "defined"}
              for k, row in enumerate(mm)]
    doc = {"@schema": MARKUPS_SCHEMA,
           "markups": [{"type": "Fiducial", "name": str(name), "coordinateSystem": "LPS",
                        "coordinateUnits": "mm", "labelFormat": "%N-%d",
                        "controlPoints": points}]}
    write_bytes_atomic(path, (json.dumps(doc, indent=1) + "\n").encode("utf-8"))
    return Path(path)


def read_markups(path: str | os.PathLike) -> tuple[str, np.ndarray]:
    """The name and the defined control points (K, 3), in millimetres and LPS, of the first
    point list (``Fiducial``) in a Slicer ``.mrk.json``. :class:`LandmarkFileError` names
    the file and what is wrong."""
    p = Path(path)
    try:
        doc = json.loads(p.read_text(encoding="utf-8-sig"))
    except FileNotFoundError:
        raise LandmarkFileError(f"{p}: markups file not found") from None
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise LandmarkFileError(f"{p}: not a JSON markups file: {exc}") from None
    lists = [m for m in (doc.get("markups") or []) if isinstance(m, dict)
             and m.get("type") == "Fiducial"] if isinstance(doc, dict) else []
    if not lists:
        raise LandmarkFileError(f"{p}: no point list (a markup of type Fiducial)")
    m = lists[0]
    scale = {"mm": 1.0, "um": 1e-3}.get(_unit_code(m.get("coordinateUnits", "mm")))
    if scale is None:
        raise LandmarkFileError(f"{p}: coordinateUnits {m.get('coordinateUnits')!r}: "
                                "millimetres or micrometres are read")
    flip = {"LPS": 1.0, "RAS": -1.0}.get(m.get("coordinateSystem", "LPS"))
    if flip is None:
        raise LandmarkFileError(f"{p}: coordinateSystem {m.get('coordinateSystem')!r} is "
                                "neither LPS nor RAS")
    rows = []
    for k, cp in enumerate(m.get("controlPoints") or []):
        if not isinstance(cp, dict):
            raise LandmarkFileError(f"{p}: control point {k + 1} is not an object: {cp!r}")
        where = f"{p}: control point {k + 1} ({cp.get('label', '')!r})"
        if cp.get("positionStatus", "defined") != "defined":
            raise LandmarkFileError(f"{where} has no position ({cp.get('positionStatus')})")
        pos = cp.get("position")
        try:
            row = np.array(pos, dtype=np.float64).reshape(3)
        except (TypeError, ValueError):
            raise LandmarkFileError(f"{where}: position {pos!r} is not 3 numbers") from None
        if not np.isfinite(row).all():
            raise LandmarkFileError(f"{where}: position {pos!r} is not finite")
        rows.append(row * scale * [flip, flip, 1.0])
    if not rows:
        raise LandmarkFileError(f"{p}: the point list has no control points")
    return str(m.get("name") or p.name.removesuffix(".mrk.json")), np.stack(rows)


def read_markups_folder(folder: str | os.PathLike) -> tuple[list[str], np.ndarray]:
    """Every ``NAME.mrk.json`` of ``folder`` in name order: the specimens' names (the file
    names) and landmarks (n, K, 3) in millimetres; every file must hold the same K."""
    files = sorted(Path(folder).glob("*.mrk.json"))
    if not files:
        raise LandmarkFileError(f"{folder}: no .mrk.json files")
    names, blocks = [], []
    for f in files:
        _, x = read_markups(f)
        if blocks and x.shape != blocks[0].shape:
            raise LandmarkFileError(f"{f}: {len(x)} landmarks, but {files[0].name} has "
                                    f"{len(blocks[0])}")
        names.append(f.name.removesuffix(".mrk.json"))
        blocks.append(x)
    return names, np.stack(blocks)


def _unit_code(units) -> str | None:
    """``mm`` of ``"mm"`` or of a DICOM-style code ``["mm", "UCUM", "millimeter"]``."""
    if isinstance(units, str):
        return units
    if isinstance(units, list) and units and isinstance(units[0], str):
        return units[0]
    return None
