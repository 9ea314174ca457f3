"""Host-side file input and output: mesh files (PLY, STL, OBJ, OFF), atomic writes."""

from .meshfile import MESH_SUFFIXES as MESH_SUFFIXES
from .meshfile import load_mesh as load_mesh
from .meshfile import save_mesh as save_mesh
from .files import write_bytes_atomic as write_bytes_atomic
from .files import write_csv as write_csv
