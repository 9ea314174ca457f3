"""Mesh loading: fowljax.io.load_mesh (validated) against trimesh.load, on the real data.

    python benchmarks/bench_io.py [--repeat 3]

Both read every finch skull (binary STL) and the four meshes in ``meshes/``; trimesh with
its default processing (which merges vertices like ours, but checks nothing). Prints the
total time of each, best of ``--repeat`` runs, and the ratio.
"""

import argparse
import time
import warnings

import trimesh

from fowljax.config import data_dir
from fowljax.io import MESH_SUFFIXES, load_mesh


def _best(fn, files, repeat):
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        for f in files:
            fn(f)
        best = min(best, time.perf_counter() - t0)
    return best


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args()
    root = data_dir()
    files = sorted((root / "finch-skulls").glob("*.stl")) + sorted(
        p for p in (root / "meshes").iterdir() if p.suffix in MESH_SUFFIXES)
    if not files:
        raise SystemExit(f"no meshes under {root}; set FOWLJAX_DATA")
    n_faces = sum(load_mesh(f).n_triangles for f in files)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ours = _best(load_mesh, files, args.repeat)
        peer = _best(trimesh.load, files, args.repeat)
    print(f"{len(files)} files, {n_faces} triangles")
    print(f"fowljax.io.load_mesh  {ours:8.3f} s")
    print(f"trimesh.load          {peer:8.3f} s")
    print(f"ratio (fowljax / trimesh) {ours / peer:.2f}")


if __name__ == "__main__":
    main()
