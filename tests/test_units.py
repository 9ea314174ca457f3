"""Length units read off the data: the real scans in metres and meshes in millimetres."""

import numpy as np
import pytest

from fowljax.errors import UnitsError
from fowljax.units import METRES_BELOW, detect_units, extent_of


def test_real_data_in_metres_and_in_millimetres(data_dir):
    from fowljax.io import load_mesh
    from fowljax.io.rangefile import read_conf, read_conf_views

    conf = read_conf(data_dir / "stanford-bunny" / "bun.conf")
    views = read_conf_views(data_dir / "stanford-bunny" / "bun.conf")
    scans = extent_of([v.sensor_points() @ p[:3, :3].T + p[:3, 3]
                       for v, p in zip(views, conf.poses)])
    bunny = detect_units(scans)
    assert bunny.name == "metres" and bunny.units_per_mm == 1e-3 and bunny.detected
    assert 0.1 < scans < 0.5  # a bunny of 15-25 cm
    assert "metres" in bunny.describe("the scans'") and f"{scans:.3g}" in bunny.describe()
    finch = load_mesh(data_dir / "finch-skulls" / "G.FortisA.stl")
    skull = detect_units(extent_of(finch.vertices))
    assert skull.name == "millimetres" and skull.units_per_mm == 1.0
    # the same skull written in metres reads as metres
    assert detect_units(extent_of(finch.vertices * 1e-3)).name == "metres"


def test_extent_is_the_diagonal_of_the_finite_points():
    pts = np.array([[0.0, 0, 0], [3, 4, 12], [np.nan, 0, 0]])
    assert extent_of(pts) == pytest.approx(13.0)
    assert extent_of([pts[:1], pts[1:2]]) == pytest.approx(13.0)
    assert extent_of(np.zeros((0, 3))) == 0.0


def test_given_units_override_and_bad_values_are_refused():
    given = detect_units(0.2, 1.0)
    assert given.units_per_mm == 1.0 and not given.detected and "given" in given.describe()
    assert detect_units(METRES_BELOW * 0.99).name == "metres"
    assert detect_units(METRES_BELOW).name == "millimetres"
    for bad in (0.0, -1.0, float("nan"), float("inf")):
        with pytest.raises(UnitsError, match="positive"):
            detect_units(1.0, bad)
    for extent in (0.0, float("nan")):
        with pytest.raises(UnitsError, match="units-per-mm"):
            detect_units(extent)


def test_the_cohort_table_is_in_millimetres_whatever_the_meshes_units(data_dir):
    import trimesh

    from fowljax.data.cohort import Cohort, Specimen
    from fowljax.io import load_mesh
    from fowljax.data.mesh import Mesh
    from fowljax.run.pipeline import cohort_table

    paths = sorted((data_dir / "finch-skulls").glob("G.Fortis*.stl"))[:3]
    meshes = [load_mesh(p) for p in paths]
    in_mm = Cohort([Specimen(p.stem, "G", m) for p, m in zip(paths, meshes)])
    in_m = Cohort([Specimen(p.stem, "G", Mesh(m.vertices / 1000, m.triangles))
                   for p, m in zip(paths, meshes)])
    rows_mm, units_mm = cohort_table(in_mm)
    rows_m, units_m = cohort_table(in_m)
    assert (units_mm.name, units_m.name) == ("millimetres", "metres")
    for path, a, b in zip(paths, rows_mm, rows_m):
        ref = trimesh.load(path)  # trimesh merges STL's repeated corners itself
        assert a["volume_mm3"] == pytest.approx(abs(ref.volume), rel=1e-6)
        assert a["area_mm2"] == pytest.approx(ref.area, rel=1e-6)
        for key in ("size_mm", "diagonal_mm", "area_mm2", "volume_mm3"):
            assert b[key] == pytest.approx(a[key], rel=1e-6, abs=1e-4), key
    rows, units = cohort_table(in_m, units_per_mm=1.0)  # given: taken as it is
    assert units.name == "millimetres" and rows[0]["diagonal_mm"] < 1
