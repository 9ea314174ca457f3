"""`fowljax sai` end to end, as a user runs it, against a plain NumPy + cKDTree loop.

    JAX_PLATFORMS=cpu python benchmarks/bench_sai_cli.py [--specimens 24] [--level 4]
        [--baseline-specimens 3] [--repeats 3]

fowljax: the built-in cohort's first ``--specimens`` skulls written as PLY files, then the
command ``fowljax sai DIR/*.ply -o OUT --level L`` timed as a subprocess (start-up, loading,
host preparation, compilation, the fits, every output file) three times: with an empty
compilation cache (a first run), again with the cache it filled (every later run), and with
the cache and ``--no-pictures``; the later runs ``--repeats`` times each, alternating, the
fastest counted. Where the time goes: the compile time recorded in the SAI
files, and the differences of the runs (compilation, pictures).

The peer: ``benchmarks/numpy_deform.py``, the same update one specimen at a time with a k-d
tree query every step, 1000 steps per skull (the thesis's step count), on the first
``--baseline-specimens`` skulls; its total for all specimens is that mean times the count
(``--baseline-specimens`` equal to ``--specimens`` runs it on every skull).
"""

import argparse
import glob
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

os.environ.setdefault("JAX_PLATFORMS", "cpu")

from fowljax.data.cohort import write_cohort  # noqa: E402
from fowljax.config import load_settings  # noqa: E402
from fowljax.core.dome import simplex_mesh  # noqa: E402
from fowljax.io.saifile import load_sai  # noqa: E402
from fowljax.data.phantom import builtin_cohort  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from numpy_deform import numpy_deform  # noqa: E402


def _command(meshes, out, level, pictures, cache):
    exe = shutil.which("fowljax") or str(Path(sys.executable).with_name("fowljax"))
    args = [exe, "sai", *meshes, "-o", str(out), "--level", str(level)]
    env = {**os.environ, "FOWLJAX_CACHE_DIR": str(cache)}
    t0 = time.perf_counter()
    proc = subprocess.run(args + ([] if pictures else ["--no-pictures"]),
                          capture_output=True, text=True, env=env)
    seconds = time.perf_counter() - t0
    if proc.returncode not in (0, 3):
        raise SystemExit(f"fowljax sai failed ({proc.returncode}): {proc.stderr}")
    return seconds, proc.returncode


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--specimens", type=int, default=24)
    parser.add_argument("--level", type=int, default=4)
    parser.add_argument("--baseline-specimens", type=int, default=3)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    cohort = builtin_cohort()
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp) / "cohort"
        write_cohort(cohort, folder)
        meshes = sorted(glob.glob(str(folder / "*.ply")))[:args.specimens]
        cache = Path(tmp) / "cache"
        first, code = _command(meshes, Path(tmp) / "a", args.level, True, cache)
        cold_compile = _compile_seconds(Path(tmp) / "a")
        # Later runs alternate with and without pictures; the fastest of the repeats
        # (the machine's speed drifts).
        with_pictures, without = np.inf, np.inf
        for _ in range(args.repeats):
            with_pictures = min(with_pictures, _command(meshes, Path(tmp) / "b", args.level,
                                                        True, cache)[0])
            without = min(without, _command(meshes, Path(tmp) / "c", args.level, False,
                                            cache)[0])
        compile_s = _compile_seconds(Path(tmp) / "c")
    n = len(meshes)
    print(f"fowljax sai, {n} skulls, level {args.level} (exit code {code}): first run "
          f"{first:.1f} s (compilation {cold_compile:.1f} s); later runs {with_pictures:.1f} s "
          f"with pictures, {without:.1f} s without")
    print(f"  later runs: compilation (from the cache) {compile_s:.1f} s; pictures "
          f"{with_pictures - without:.1f} s; the rest (start-up, loading, host preparation, "
          f"fits, files) {without - compile_s:.1f} s")

    settings = load_settings().sai
    dome = simplex_mesh(args.level)
    base = cohort.specimens[:args.baseline_specimens]
    t0 = time.perf_counter()
    for s in base:
        numpy_deform(s.mesh.vertices, dome.neighbours, dome.sphere, alpha=settings.alpha,
                     beta=settings.beta, gamma=settings.gamma, damping=settings.damping,
                     spring_constant=settings.spring_constant,
                     distance_threshold=settings.distance_threshold, steps=1000,
                     spring_tangential=settings.spring_tangential)
    per_skull = (time.perf_counter() - t0) / len(base)
    peer = per_skull * n
    print(f"NumPy + cKDTree, 1000 steps a skull: {per_skull:.1f} s a skull "
          f"({len(base)} run), {peer:.0f} s for {n}")
    print(f"ratio (peer / fowljax sai): first run {peer / first:.1f}x, later runs "
          f"{peer / with_pictures:.1f}x with pictures, {peer / without:.1f}x without")


def _compile_seconds(out: Path) -> float:
    return float(load_sai(next(out.glob("*.sai.npz")))["params"]["compile_seconds"])


if __name__ == "__main__":
    main()
