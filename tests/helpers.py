"""Shared test helpers: independent references and small fixtures' building blocks."""

import sys
from pathlib import Path

import numpy as np
import trimesh

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"


def numpy_reference():
    """The plain NumPy deformable-surface implementation in benchmarks/numpy_deform.py."""
    if str(BENCHMARKS) not in sys.path:
        sys.path.insert(0, str(BENCHMARKS))
    from numpy_deform import numpy_deform

    return numpy_deform


def finch_profile(path, **kw):
    """A real ordered profile curve of a finch skull (benchmarks/common.py)."""
    if str(BENCHMARKS) not in sys.path:
        sys.path.insert(0, str(BENCHMARKS))
    from common import finch_profile as profile

    return profile(path, **kw)


def surface_distances(vertices, triangles, points):
    """Exact point-to-triangle distances of ``points`` to the mesh (trimesh, rtree)."""
    mesh = trimesh.Trimesh(vertices, triangles, process=False)
    _, dist, _ = trimesh.proximity.closest_point(mesh, np.asarray(points))
    return dist


def random_rotation(rng):
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    return q * np.sign(np.linalg.det(q))


def adjusted_rand_index(a, b):
    """Hubert & Arabie's adjusted Rand index from the contingency table (numpy; independent
    of the project's own ARI)."""
    from math import comb

    a = np.unique(a, return_inverse=True)[1]
    b = np.unique(b, return_inverse=True)[1]
    table = np.zeros((a.max() + 1, b.max() + 1), int)
    np.add.at(table, (a, b), 1)
    pairs = sum(comb(int(x), 2) for x in table.ravel())
    pa = sum(comb(int(x), 2) for x in table.sum(1))
    pb = sum(comb(int(x), 2) for x in table.sum(0))
    expected = pa * pb / comb(len(a), 2)
    return (pairs - expected) / (0.5 * (pa + pb) - expected)


CHROMIUM_FLAGS = ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic",
                  "--no-first-run", "--disable-background-networking",
                  "--disable-component-update", "--disable-sync")


def render_in_chromium(path, tmp_path):
    """Load ``path`` in headless Chromium and return the ``<html>`` element's ``data-*``
    attributes after the load event (the report's own script sets ``figures`` and
    ``errors``). Skips when Chromium is not installed (``.ci/run`` installs it)."""
    import re
    import shutil
    import subprocess

    import pytest

    exe = shutil.which("chromium") or shutil.which("chromium-browser")
    if exe is None:
        pytest.skip("chromium is not installed (apt-get install chromium)")
    cmd = [exe, *CHROMIUM_FLAGS, f"--user-data-dir={tmp_path / 'chromium-profile'}",
           "--virtual-time-budget=10000", "--dump-dom", Path(path).resolve().as_uri()]
    dom = subprocess.run(cmd, capture_output=True, text=True, timeout=120, check=True).stdout
    tag = re.search(r"<html[^>]*>", dom)
    assert tag, f"no <html> element in Chromium's DOM dump: {dom[:200]!r}"
    return dict(re.findall(r'data-([a-z-]+)="([^"]*)"', tag.group(0)))
