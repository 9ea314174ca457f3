"""The SAI file, ``NAME.sai.npz``: one specimen's Spherical Attribute Image and its fit.

Arrays: ``level`` (dome level), ``sphere`` (n, 3) node positions on the unit sphere,
``neighbours`` (n, 3) int32 (counter-clockwise from outside), ``cells`` (c, 6) int32 (padded
with -1), ``phi`` (n,) simplex angles, ``positions`` (n, 3) fitted nodes in the model's units,
``metric`` (n, 3) metric parameters, the per-step diagnostics ``error_mean``, ``error_sum``,
``edge_variance``, ``edge_cv`` (first ``steps`` entries; lengths in units of ``scale``, the
model's bounding-box diagonal in its canonical frame), the scalars ``steps``, ``result``,
``scale``, the canonical frame the SAI is read in (:class:`fowljax.core.frame.Frame`, a
rotation: node s looks along ``frame_axes.T @ s`` of the model): ``frame_centre`` (3,),
``frame_axes`` (3, 3), ``frame_spread`` (3,), ``frame_skewness`` (3,), and ``params``: the
settings used, as a JSON string. ``format_version`` is 2. Version 1 files (no frame: the
SAI read in the model's own axes) are read with ``frame_axes`` the identity and
``frame_centre`` the mean of ``positions``.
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

SAI_FORMAT_VERSION = 2
SAI_ARRAYS = ("level", "sphere", "neighbours", "cells", "phi", "metric", "positions",
              "error_mean", "error_sum", "edge_variance", "edge_cv", "steps", "result", "scale",
              "frame_centre", "frame_axes", "frame_spread", "frame_skewness")
_FRAME_ARRAYS = SAI_ARRAYS[-4:]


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
    """Read an SAI file: a dict of the arrays, ``params`` decoded from JSON. Only the arrays
    of the format are read (another array in the file is never decompressed); a file that is
    not an npz archive, a ``format_version`` or ``level`` that is not an integer, or
    ``params`` that are not a JSON object raise :class:`SaiFileError`."""
    p = Path(path)
    wanted = {"format_version", "params", *SAI_ARRAYS}
    try:
        data = np.load(p, allow_pickle=False)
    except FileNotFoundError:
        raise SaiFileError(f"{p}: SAI file not found") from None
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as exc:
        raise SaiFileError(f"{p}: not a readable SAI file: {exc}") from None
    if not isinstance(data, np.lib.npyio.NpzFile):
        raise SaiFileError(f"{p}: not an SAI file: it holds one array (a .npy file), not an "
                           f"npz archive")
    try:
        with data:
            contents = {k: data[k] for k in data.files if k in wanted}
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as exc:
        raise SaiFileError(f"{p}: not a readable SAI file: {exc}") from None
    if "format_version" not in contents:
        raise SaiFileError(f"{p}: SAI file lacks format_version")
    version = _integer(contents, "format_version", p)
    if version not in (1, SAI_FORMAT_VERSION):
        raise SaiFileError(f"{p}: SAI format version {version}, this fowljax reads 1 and "
                           f"{SAI_FORMAT_VERSION}")
    required = SAI_ARRAYS if version == SAI_FORMAT_VERSION else SAI_ARRAYS[:-4]
    missing = [k for k in (*required, "params") if k not in contents]
    if missing:
        raise SaiFileError(f"{p}: SAI file lacks {', '.join(missing)}")
    contents["level"] = np.asarray(_integer(contents, "level", p))
    if version == 1:
        positions = np.asarray(contents["positions"], np.float64).reshape(-1, 3)
        contents.update(frame_centre=positions.mean(axis=0) if len(positions) else np.zeros(3),
                        frame_axes=np.eye(3), frame_spread=np.full(3, np.nan),
                        frame_skewness=np.full(3, np.nan))
    try:
        params = json.loads(str(contents["params"]))
    except json.JSONDecodeError as exc:
        raise SaiFileError(f"{p}: params is not JSON ({exc})") from None
    if not isinstance(params, dict):
        raise SaiFileError(f"{p}: params is not a JSON object")
    contents["params"] = params
    return contents


def _integer(contents: dict, key: str, path: Path) -> int:
    """The integer scalar ``contents[key]`` (SaiFileError otherwise)."""
    value = np.asarray(contents[key])
    if value.shape != () or not np.issubdtype(value.dtype, np.integer):
        raise SaiFileError(f"{path}: {key} must be an integer, got {value.dtype} "
                           f"{value.tolist()!r}"[:200])
    return int(value)
