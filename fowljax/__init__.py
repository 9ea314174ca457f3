"""fowljax: 3D skull shape to phylogenetic evidence (Uehara 2004, re-implemented in JAX)."""

from .mesh import Mesh as Mesh, MeshInfo as MeshInfo, mesh_from_arrays as mesh_from_arrays
from .mesh import mesh_info as mesh_info

__version__ = "0.1.0"
