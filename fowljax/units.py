"""Length units of the data: millimetres or metres, read off the data's own extent.

Scans and meshes arrive in millimetres (CT and many desktop scanners) or in metres (the
Stanford scans, Open3D, most scanner SDKs). The settings' lengths are millimetres
(``*_mm``); :func:`detect_units` says what one millimetre is in the data's units, from the
bounding-box diagonal of the data: a skull, a bunny or a head is 10-1000 mm across, so an
extent below :data:`METRES_BELOW` data units is read as metres, anything larger as
millimetres. A given ``units_per_mm`` (the commands' ``--units-per-mm``) overrides it.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from .errors import UnitsError

__all__ = ["METRES_BELOW", "Units", "detect_units", "extent_of", "median_units"]

METRES_BELOW = 5.0  # data units: 5 m is no specimen, 5 mm is smaller than any skull here


@dataclasses.dataclass(frozen=True)
class Units:
    """``units_per_mm``: one millimetre in the data's units (1: millimetres, 0.001: metres);
    ``name`` of the unit; ``extent`` the data's bounding-box diagonal (data units);
    ``detected``: read off the extent (False: given)."""

    units_per_mm: float
    name: str
    extent: float
    detected: bool

    @property
    def symbol(self) -> str:
        """``mm``, ``m``, or ``units`` for another given scale: the suffix of a length's
        column name."""
        return {"millimetres": "mm", "metres": "m"}.get(self.name, "units")

    def describe(self, whose: str = "the data's", option: str | None = "--units-per-mm"
                 ) -> str:
        """One line for the user, e.g. ``units: metres, from the scans' extent 0.16``, and
        the command's ``option`` that overrides them (None: no such option)."""
        if self.detected:
            return (f"units: {self.name}, from {whose} extent {self.extent:.3g}"
                    + (f" ({option} overrides)" if option else ""))
        return f"units: {self.units_per_mm:g} data units per mm (given)"


def extent_of(points) -> float:
    """Bounding-box diagonal of the finite points of ``points`` (m, 3) or of a list of such
    arrays (0 for none)."""
    arrays = points if isinstance(points, (list, tuple)) else [points]
    p = np.concatenate([np.asarray(a, np.float64).reshape(-1, 3) for a in arrays]
                       or [np.zeros((0, 3))])
    p = p[np.isfinite(p).all(axis=1)]
    return float(np.linalg.norm(np.ptp(p, axis=0))) if len(p) else 0.0


def detect_units(extent: float, units_per_mm: float | None = None) -> Units:
    """The data's :class:`Units` from its bounding-box diagonal ``extent`` (data units), or
    the given ``units_per_mm``. Raises :class:`~fowljax.errors.UnitsError` for a given value
    that is not a positive finite number, or for data with no extent to read."""
    extent = float(extent)
    if units_per_mm is not None:
        value = float(units_per_mm)
        if not (np.isfinite(value) and value > 0):
            raise UnitsError(f"units per mm must be a positive number, got {units_per_mm}")
        name = {1.0: "millimetres", 1e-3: "metres"}.get(value, f"{value:g} per mm")
        return Units(value, name, extent, False)
    if not (np.isfinite(extent) and extent > 0):
        raise UnitsError(f"the data has no extent ({extent}) to read its units from; "
                         f"give --units-per-mm")
    if extent < METRES_BELOW:
        return Units(1e-3, "metres", extent, True)
    return Units(1.0, "millimetres", extent, True)


def median_units(extents, units_per_mm: float | None = None) -> Units:
    """The :class:`Units` of several objects (meshes, profiles) from the median of their
    bounding-box diagonals ``extents``, or the given ``units_per_mm``; millimetres when
    there is nothing to read (no extents, or all zero)."""
    extent = float(np.median(extents)) if len(extents) else 0.0
    if units_per_mm is None and not extent > 0:
        units_per_mm = 1.0
    return detect_units(extent, units_per_mm)
