"""fowljax: 3D skull shape to phylogenetic evidence (Uehara 2004, re-implemented in JAX).

The Python API (docs/API.md) is re-exported here from :mod:`fowljax.api` and imported on
first use, so ``import fowljax`` stays light (no JAX until a function needs it)."""

from .data.mesh import Mesh as Mesh, MeshInfo as MeshInfo, mesh_from_arrays as mesh_from_arrays
from .data.mesh import mesh_info as mesh_info

__version__ = "0.1.0"

_API = ("Match", "SAI", "as_mesh", "load_mesh", "save_mesh", "load_settings", "fit_sai",
        "fit_sais", "match", "interpolate", "reconstruct", "profile", "load_views", "align",
        "merge")
__all__ = ["Mesh", "MeshInfo", "mesh_from_arrays", "mesh_info", *_API]


def __getattr__(name: str):
    if name in _API:
        from . import api

        return getattr(api, name)
    raise AttributeError(f"module 'fowljax' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted({*globals(), *_API})
