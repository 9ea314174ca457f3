"""The data the system works on (thesis 2.1-2.3): validated triangle meshes and their facts
(:mod:`~fowljax.data.mesh`), range images (:mod:`~fowljax.data.rangeimage`), polygon faces
cut into triangles (:mod:`~fowljax.data.polygons`), cohorts of specimens
(:mod:`~fowljax.data.cohort`) and the built-in phantom cohort (:mod:`~fowljax.data.phantom`,
scikit-image; imported on its own)."""

from .mesh import Mesh as Mesh, MeshInfo as MeshInfo, mesh_from_arrays as mesh_from_arrays
from .mesh import mesh_info as mesh_info
from .rangeimage import RangeImage as RangeImage

__all__ = ["Mesh", "MeshInfo", "mesh_from_arrays", "mesh_info", "RangeImage"]
