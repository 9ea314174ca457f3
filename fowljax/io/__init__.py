"""Host-side file input and output: mesh files (PLY, STL, OBJ, OFF)."""

from .meshfile import MESH_SUFFIXES as MESH_SUFFIXES
from .meshfile import load_mesh as load_mesh
from .meshfile import save_mesh as save_mesh
