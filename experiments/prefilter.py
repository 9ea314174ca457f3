"""How well the SAI's spherical-harmonic power spectrum picks the candidates worth matching
(beyond the thesis; :mod:`fowljax.core.spectrum`): on the built-in cohort's 24 phantoms and
the five-species finch cohort (25 real skulls), both fitted at level 4 with the shipped
settings, the exact all-pairs SAI distances (the 3n-candidate match of thesis 4.4) against
the spectrum distances. For each spectrum degree L: how often each specimen's exact nearest
neighbour is among its k nearest spectra (recall at k = 1, 2, 4, 8), the rank correlation of
the two distances, and the time of the spectra against that of the all-pairs matching.

Writes ``OUT/prefilter.csv`` (one row per cohort, degree and k) and prints the table.
Run: ``JAX_PLATFORMS=cpu python experiments/prefilter.py [--level 4]``.
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from scipy.stats import spearmanr  # noqa: E402

from fowljax.config import data_dir, load_settings  # noqa: E402
from fowljax.core.spectrum import nearest_candidates, spectra  # noqa: E402
from fowljax.data.phantom import builtin_cohort  # noqa: E402
from fowljax.io import load_mesh, write_csv  # noqa: E402
from fowljax.sai import fit_sais  # noqa: E402
from fowljax.sai.reconstruct import match_all  # noqa: E402

FIVE = ("C.flaveola", "E.campestris", "G.Fortis", "L.violacea", "T.Bicolor")
DEGREES = (4, 8, 12, 16)
KS = (1, 2, 4, 8)


def finches():
    out = []
    for path in sorted((data_dir() / "finch-skulls").glob("*.stl")):
        group = next((s for s in FIVE if path.stem.startswith(s)), None)
        if group is not None and path.stem[len(group):].isalpha():
            out.append((path.stem, load_mesh(path)))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--level", type=int, default=4)
    ap.add_argument("--out", default=str(Path(__file__).parent / "out"))
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    settings = dataclasses.replace(load_settings().sai, dome_level=args.level)
    cohorts = {"built-in": [(s.name, s.mesh) for s in builtin_cohort()],
               "finches": finches()}
    rows = []
    print(f"{'cohort':9s} {'L':>3s} {'rank corr':>9s} " + " ".join(f"{'k=' + str(k):>6s}"
                                                                   for k in KS)
          + f" {'spectra s':>9s} {'matching s':>10s}")
    for label, specimens in cohorts.items():
        phis = np.stack([f.phi for f in fit_sais(specimens, settings)]).astype(np.float64)
        t0 = time.perf_counter()
        exact, _ = match_all(phis, args.level)
        t_match = time.perf_counter() - t0
        n = len(phis)
        masked = exact + np.diag(np.full(n, np.inf))
        nearest = masked.argmin(axis=1)
        upper = np.triu_indices(n, 1)
        for degree in DEGREES:
            spectra(jnp.asarray(phis), args.level, degree).block_until_ready()  # compiled
            t0 = time.perf_counter()
            s = spectra(jnp.asarray(phis), args.level, degree).block_until_ready()
            index, _ = nearest_candidates(s, max(KS))
            index = np.asarray(index)
            t_spec = time.perf_counter() - t0
            d_spec = np.linalg.norm(np.asarray(s)[:, None] - np.asarray(s)[None], axis=-1)
            rho = spearmanr(exact[upper], d_spec[upper]).statistic
            recall = {k: float(np.mean([nearest[i] in index[i, :k] for i in range(n)]))
                      for k in KS}
            for k in KS:
                rows.append({"cohort": label, "degree": degree, "k": k,
                             "recall": f"{recall[k]:.3f}", "rank_correlation": f"{rho:.3f}",
                             "spectra_seconds": f"{t_spec:.4f}",
                             "matching_seconds": f"{t_match:.1f}"})
            print(f"{label:9s} {degree:3d} {rho:9.3f} "
                  + " ".join(f"{recall[k]:6.2f}" for k in KS)
                  + f" {t_spec:9.4f} {t_match:10.1f}")
    write_csv(out / "prefilter.csv", rows, list(rows[0]))


if __name__ == "__main__":
    main()
