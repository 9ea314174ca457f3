"""Typed errors and warnings raised at the host boundary.

Every error carries the file (or configuration key) it is about, so a message reads
``path: what was wrong``. The CLI turns a :class:`FowljaxError` into one line and exit code 1.
"""

from __future__ import annotations

import os


class FowljaxError(Exception):
    """Base class of every error fowljax raises on bad data or configuration."""


class FowljaxWarning(UserWarning):
    """Base class of fowljax's warnings (repairs made to input, skipped files)."""


class UnitsError(FowljaxError, ValueError):
    """The data's length units cannot be read off it, or a given unit is not usable."""


class MeshError(FowljaxError, ValueError):
    """A mesh file or mesh array is unusable. ``path`` names the file (or ``"<array>"``)."""

    def __init__(self, path: str | os.PathLike | None, problem: str):
        self.path = "<array>" if path is None else os.fspath(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")


class MeshFileNotFoundError(MeshError, FileNotFoundError):
    """The mesh file does not exist or is not a regular file."""


class EmptyMeshFileError(MeshError):
    """The file exists but holds zero bytes."""


class UnsupportedMeshFormatError(MeshError):
    """The file extension is not one of the supported mesh formats."""


class MeshParseError(MeshError):
    """The file is truncated or cannot be parsed as its format."""


class NoTrianglesError(MeshError):
    """The mesh has no faces (a point cloud, or every face was degenerate)."""


class NonTriangularFacesError(MeshError):
    """The mesh has faces with more or fewer than three corners."""


class NonFiniteVertexError(MeshError):
    """Some vertex coordinates are NaN or infinite."""


class FaceIndexError(MeshError):
    """Some face indices are negative or not less than the number of vertices."""


class NonFiniteResultError(FowljaxError, ValueError):
    """A result (a reconstructed shape, a fitted mesh) is not finite: it is not written."""


class MeshRepairWarning(FowljaxWarning):
    """Faces were removed from a mesh at load time (degenerate or duplicate)."""


class ConfigError(FowljaxError, ValueError):
    """A configuration file or value is invalid; the message names the file and key."""


class CohortError(FowljaxError):
    """A specimen folder or group table cannot be used as a cohort."""


class SkippedSpecimenWarning(FowljaxWarning):
    """A specimen file was skipped while loading a cohort folder."""
