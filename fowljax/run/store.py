"""Content-keyed, resumable artefacts of the pipeline stages.

Every unit of work (one specimen in one stage, or one cohort-wide step) has a *key*: a
SHA-256 of its inputs' keys, its parameters and the code
(:func:`~fowljax.versions.code_fingerprint`: the package's source files and the versions of
the libraries it computes with, so a unit made by another build is redone). Its files are
written atomically (:mod:`fowljax.io.files`) and then a small manifest,
``DIR/.done/NAME.json``, is written last, naming the key and the files. A unit is finished
when its manifest exists, its key matches and its files exist; anything else (a crash
halfway, changed parameters, a deleted file) is redone. So an interrupted run loses no
finished unit and a re-run with the same inputs does no work twice.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from ..io.files import write_bytes_atomic
from ..versions import code_fingerprint

__all__ = ["content_key", "Store"]


def _canonical(value: Any) -> Any:
    """A JSON-able, order-independent form of ``value`` (arrays by their bytes' digest)."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {"__class__": type(value).__name__, **_canonical(dataclasses.asdict(value))}
    if isinstance(value, dict):
        return {str(k): _canonical(v) for k, v in sorted(value.items(), key=lambda kv: str(kv[0]))}
    if isinstance(value, (list, tuple)):
        return [_canonical(v) for v in value]
    if isinstance(value, np.ndarray):
        a = np.ascontiguousarray(value)
        return {"dtype": a.dtype.str, "shape": list(a.shape),
                "sha256": hashlib.sha256(a.tobytes()).hexdigest()}
    if isinstance(value, (np.integer, np.floating, np.bool_)):
        return value.item()
    if isinstance(value, os.PathLike):
        return os.fspath(value)
    return value


def content_key(*parts: Any) -> str:
    """SHA-256 (hex, 16 characters) of ``parts`` (dicts, dataclasses, arrays, strings,
    numbers, in any nesting) and the :func:`code_fingerprint`."""
    text = json.dumps([code_fingerprint(), *map(_canonical, parts)], sort_keys=True,
                      separators=(",", ":"), default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


class Store:
    """The finished units of one stage folder ``root``."""

    def __init__(self, root: str | os.PathLike):
        self.root = Path(root)

    def _manifest(self, name: str) -> Path:
        return self.root / ".done" / f"{name}.json"

    def load(self, name: str, key: str) -> dict | None:
        """The manifest of ``name`` if it is finished under ``key`` (its files all present),
        else None."""
        try:
            manifest = json.loads(self._manifest(name).read_text())
        except (OSError, ValueError):
            return None
        if manifest.get("key") != key:
            return None
        if not all((self.root / f).is_file() for f in manifest.get("files", [])):
            return None
        return manifest

    def done(self, name: str, key: str) -> bool:
        return self.load(name, key) is not None

    def commit(self, name: str, key: str, files: list[str | os.PathLike],
               info: dict | None = None) -> dict:
        """Mark ``name`` finished under ``key``; ``files`` (already written, inside
        ``root``) and ``info`` (JSON-able diagnostics) go into the manifest."""
        rel = [os.path.relpath(Path(f), self.root) for f in files]
        manifest = {"name": name, "key": key, "files": rel, "info": info or {}}
        self._manifest(name).parent.mkdir(parents=True, exist_ok=True)
        write_bytes_atomic(self._manifest(name), json.dumps(manifest, indent=1,
                                                            default=str).encode())
        return manifest

    def path(self, *parts: str) -> Path:
        """``root/parts...``, with its folder created."""
        p = self.root.joinpath(*parts)
        p.parent.mkdir(parents=True, exist_ok=True)
        return p
