"""Deformable surface: the batched JAX fit against a plain NumPy + cKDTree implementation.

    JAX_PLATFORMS=cpu python benchmarks/bench_deform.py [--steps 1000] [--specimens 24]
        [--baseline-specimens 3] [--method both] [--float64] [--chunk N] [--repeat N]
        [--host-devices N]

fowljax fits all ``--specimens`` built-in cohort skulls (5120 nodes, ``--steps`` steps) in
one jitted, vmapped call (``fowljax.sai.fit_sais``, compile time reported apart), on
``--host-devices`` CPU devices (default 1; with N the specimen axis is split across N host
devices, one per core, as ``fowljax`` does on a CPU). ``--repeat`` runs both sides that many
times, alternating, and reports the fastest of each (this VM's speed drifts). The peer,
``benchmarks/numpy_deform.py``, runs the same update one specimen at a time with a cKDTree
query every step, on the first ``--baseline-specimens`` skulls. Prints the time per
specimen-step of each, the ratio, both final errors (exact point-to-triangle distance, mean,
as % of the bounding-box diagonal) and the peak resident memory of this process.
"""

import argparse
import dataclasses
import os
import resource
import sys
import time
from pathlib import Path

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402
import numpy as np  # noqa: E402
import trimesh  # noqa: E402

from fowljax.config import load_settings  # noqa: E402
from fowljax.core.dome import simplex_mesh  # noqa: E402
from fowljax.data.phantom import builtin_cohort  # noqa: E402
from fowljax.sai import METHODS, fit_sais  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from numpy_deform import numpy_deform  # noqa: E402


def _surface_error(mesh, positions):
    """Mean exact point-to-triangle distance, % of the bounding-box diagonal."""
    t = trimesh.Trimesh(mesh.vertices, mesh.triangles, process=False)
    _, dist, _ = trimesh.proximity.closest_point(t, positions)
    return 100.0 * dist.mean() / np.linalg.norm(np.ptp(mesh.vertices, axis=0))


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=1000)
    parser.add_argument("--specimens", type=int, default=24)
    parser.add_argument("--baseline-specimens", type=int, default=3)
    parser.add_argument("--method", default="both", choices=tuple(METHODS))
    parser.add_argument("--float64", action="store_true", help="JAX in float64 (default 32)")
    parser.add_argument("--chunk", type=int, default=None,
                        help="[sai] batch_chunk (default: the settings'; 0: one vmap)")
    parser.add_argument("--repeat", type=int, default=1)
    parser.add_argument("--host-devices", type=int, default=1,
                        help="CPU devices to split the specimens across (default 1)")
    args = parser.parse_args()
    jax.config.update("jax_num_cpu_devices", args.host_devices)
    if args.float64:
        jax.config.update("jax_enable_x64", True)

    cohort = builtin_cohort()
    specimens = [(s.name, s.mesh) for s in list(cohort)[: args.specimens]]
    # Every step runs, as in the peer: no stop rule (the stall rule would end most fits
    # after 300-600 steps and the time per step would be counted over steps not run).
    sai = dataclasses.replace(load_settings().sai, max_steps=args.steps, stop_error=0.0,
                              stall_tolerance=0.0)
    if args.chunk is not None:
        sai = dataclasses.replace(sai, batch_chunk=args.chunk)
    print(f"{len(specimens)} specimens, {sum(m.n_vertices for _, m in specimens)} model "
          f"vertices, 5120 nodes, {args.steps} steps, method {args.method}, "
          f"{'float64' if args.float64 else 'float32'}, chunk {sai.batch_chunk}, "
          f"devices {jax.devices()}, {os.cpu_count()} CPUs")

    dome = simplex_mesh(sai.dome_level)
    search, spring = METHODS[args.method]
    ours, walls, base, compile_s = [], [], [], []
    for _ in range(args.repeat):
        t0 = time.perf_counter()
        # The fit alone (no regularisation phase), as the NumPy peer runs it.
        fits = fit_sais(specimens, sai, method=args.method, regularise_steps=0)
        walls.append(time.perf_counter() - t0)
        assert all(f.steps == args.steps for f in fits), [f.steps for f in fits]
        ours.append(fits[0].seconds / args.steps)
        compile_s.append(fits[0].params["compile_seconds"])
        times, base_errs = [], []
        for _, mesh in specimens[: args.baseline_specimens]:
            positions, _, seconds = numpy_deform(
                mesh.vertices, dome.neighbours, dome.sphere, alpha=sai.alpha, beta=sai.beta,
                gamma=sai.gamma if spring else 0.0, damping=sai.damping,
                spring_constant=sai.spring_constant, distance_threshold=sai.distance_threshold,
                steps=args.steps, spring_tangential=sai.spring_tangential)
            times.append(seconds)
            base_errs.append(_surface_error(mesh, positions))
        base.append(float(np.mean(times)))
    ours_err = np.mean([_surface_error(m, f.positions) for (_, m), f in zip(specimens, fits)])
    best, best_base = min(ours), min(base)
    print(f"fowljax  batch wall {min(walls):.1f} s (compile {compile_s[0]:.1f} s)  "
          f"{1e3 * best:.3f} ms per specimen-step "
          f"(runs: {', '.join(f'{1e3 * t:.3f}' for t in ours)})  mean error {ours_err:.3f} %  "
          f"results {sorted({f.result.name for f in fits})}")
    print(f"numpy    {len(times)} specimens one at a time  {1e3 * best_base:.3f} ms per "
          f"specimen-step (runs: {', '.join(f'{1e3 * t:.3f}' for t in base)})  mean error "
          f"{np.mean(base_errs):.3f} %")
    print(f"ratio (numpy / fowljax, per specimen-step, fastest of each) {best_base / best:.1f}")
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"peak resident memory {peak:.0f} MiB")


if __name__ == "__main__":
    main()
