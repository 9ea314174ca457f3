"""Measurement and model building (thesis ch. 2): the scanner rig and its serial protocol
(:mod:`~fowljax.scan.rig`), capturing every view of a specimen
(:mod:`~fowljax.scan.capture`), aligning the range images by ICP
(:mod:`~fowljax.scan.align`) and merging them into one mesh through a signed distance field
(:mod:`~fowljax.scan.merge`). The names below are imported on first use."""

from .._lazy import lazy_exports

_EXPORTS = {"scan_mesh": ".capture", "read_scan": ".capture", "ScanResult": ".capture",
            "align_views": ".align", "align_directory": ".align", "AlignResult": ".align",
            "merge_views": ".merge", "merge_directory": ".merge", "MergeResult": ".merge"}
__all__ = list(_EXPORTS)
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
