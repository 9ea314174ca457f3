"""Cross-section analysis (thesis ch. 3): the characteristic plane, the profile curve, its
NURBS fit and features (:mod:`~fowljax.section.stage`), PCA and hierarchical clustering of
the features (:mod:`~fowljax.section.cluster`) and the trees, their Newick form and the
measures of how well they separate groups (:mod:`~fowljax.section.trees`). The names below
are imported on first use."""

from .._lazy import lazy_exports

_EXPORTS = {"profile_specimens": ".stage", "ProfileResult": ".stage",
            "characteristic_plane": ".stage", "extract_profile": ".stage",
            "write_profile_outputs": ".stage", "cluster_features": ".cluster",
            "ClusterResult": ".cluster", "cluster_files": ".cluster", "Tree": ".trees",
            "newick": ".trees", "adjusted_rand_index": ".metrics",
            "nearest_neighbour_accuracy": ".metrics"}
__all__ = list(_EXPORTS)
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
