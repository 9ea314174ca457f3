"""Landmark files in the TPS layout of tpsDig, MorphoJ and geomorph's ``readland.tps``.

One block per specimen: ``LM=K``, then K lines of coordinates (2 or 3 numbers each), then
``ID=name``; other ``KEY=value`` lines (``IMAGE=``, ``SCALE=``, ``COMMENT=``) are ignored
on reading. Coordinates are written with 10 significant digits.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ..errors import FowljaxError
from .files import write_bytes_atomic

__all__ = ["LandmarkFileError", "read_tps", "write_tps"]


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
