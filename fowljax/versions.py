"""What a result was computed with: the libraries' versions and a fingerprint of fowljax's
source, part of every stored result's key (:mod:`fowljax.run.store`, :mod:`fowljax.executables`)."""

from __future__ import annotations

import functools
import hashlib
import json
import platform
from pathlib import Path

__all__ = ["LIBRARIES", "package_versions", "code_fingerprint"]

# The libraries whose results the stages depend on (recorded in run.json, part of every key).
LIBRARIES = ("jax", "jaxlib", "equinox", "optimistix", "lineax", "numpy", "scipy", "trimesh",
             "scikit-image", "pyserial", "matplotlib")
_PACKAGE = Path(__file__).resolve().parent


def package_versions() -> dict:
    """Python's version and each of :data:`LIBRARIES`' installed versions (None if absent)."""
    from importlib.metadata import PackageNotFoundError, version

    out = {"python": platform.python_version()}
    for name in LIBRARIES:
        try:
            out[name] = version(name)
        except PackageNotFoundError:
            out[name] = None
    return out


@functools.cache
def code_fingerprint() -> str:
    """SHA-256 (hex, 16 characters) of fowljax's source files (every ``.py`` of the package,
    by path within it and content) and :func:`package_versions`: the same wherever the same
    code is installed, different after any change to it or to a library it computes with."""
    digest = hashlib.sha256()
    for path in sorted(_PACKAGE.rglob("*.py")):
        digest.update(path.relative_to(_PACKAGE).as_posix().encode() + b"\0")
        digest.update(path.read_bytes() + b"\0")
    digest.update(json.dumps(package_versions(), sort_keys=True).encode())
    return digest.hexdigest()[:16]
