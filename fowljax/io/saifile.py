"""The SAI file, ``NAME.sai.npz``: one specimen's Spherical Attribute Image and its fit.

Arrays: ``level`` (dome level), ``sphere`` (n, 3) node positions on the unit sphere,
``neighbours`` (n, 3) int32 (counter-clockwise from outside), ``cells`` (c, 6) int32 (padded
with -1), ``phi`` (n,) simplex angles, ``positions`` (n, 3) fitted nodes in the model's units,
``metric`` (n, 3) metric parameters, the per-step diagnostics ``error_mean``, ``error_sum``,
``edge_variance``, ``edge_cv`` (first ``steps`` entries; lengths in units of ``scale``, the
model's bounding-box diagonal), the scalars ``steps``, ``result``, ``scale``, and
``params``: the settings used, as a JSON string. ``format_version`` is 1.
"""

from __future__ import annotations

import io
import json
import os
import zipfile
from pathlib import Path

import numpy as np

from ..errors import FowljaxError
from .files import write_bytes_atomic

__all__ = ["SAI_FORMAT_VERSION", "SAI_ARRAYS", "save_sai", "load_sai", "SaiFileError"]

SAI_FORMAT_VERSION = 1
SAI_ARRAYS = ("level", "sphere", "neighbours", "cells", "phi", "metric", "positions",
              "error_mean", "error_sum", "edge_variance", "edge_cv", "steps", "result", "scale")


class SaiFileError(FowljaxError, ValueError):
    """An SAI file is missing, unreadable or lacks an array."""


def save_sai(path: str | os.PathLike, arrays: dict, params: dict) -> None:
    """Write the arrays named in :data:`SAI_ARRAYS` and ``params`` (JSON-serialisable)."""
    missing = [k for k in SAI_ARRAYS if k not in arrays]
    if missing:
        raise ValueError(f"SAI arrays missing: {', '.join(missing)}")
    buffer = io.BytesIO()
    np.savez_compressed(buffer, format_version=SAI_FORMAT_VERSION,
                        params=json.dumps(params, sort_keys=True),
                        **{k: np.asarray(arrays[k]) for k in SAI_ARRAYS})
    write_bytes_atomic(path, buffer.getvalue())


def load_sai(path: str | os.PathLike) -> dict:
    """Read an SAI file: a dict of the arrays, ``params`` decoded from JSON."""
    p = Path(path)
    try:
        with np.load(p, allow_pickle=False) as data:
            contents = {k: data[k] for k in data.files}
    except FileNotFoundError:
        raise SaiFileError(f"{p}: SAI file not found") from None
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as exc:
        raise SaiFileError(f"{p}: not a readable SAI file: {exc}") from None
    missing = [k for k in (*SAI_ARRAYS, "params", "format_version") if k not in contents]
    if missing:
        raise SaiFileError(f"{p}: SAI file lacks {', '.join(missing)}")
    if int(contents["format_version"]) != SAI_FORMAT_VERSION:
        raise SaiFileError(f"{p}: SAI format version {int(contents['format_version'])}, "
                           f"this fowljax reads {SAI_FORMAT_VERSION}")
    contents["params"] = json.loads(str(contents["params"]))
    return contents
