"""The cross-section stage (SPEC 2.1-2.2, 2.4): plane, section, profile, orientation, outputs."""

import csv
import dataclasses

import numpy as np
import pytest
import scipy.cluster.hierarchy
import trimesh
from helpers import adjusted_rand_index, random_rotation


from fowljax.section.cluster import cluster_features, cluster_files, cluster_options
from fowljax.config import load_settings
from fowljax.io import load_mesh
from fowljax.io.landmarks import read_tps
from fowljax.data.mesh import Mesh
from fowljax.data.phantom import load_cohort_spec, phantom_skull, sample_skulls
from fowljax.section.stage import (
    SectionError,
    characteristic_plane,
    extract_profile,
    plane_section,
    profile_specimens,
    profile_units,
    write_profile_outputs,
)
from fowljax.units import detect_units

SETTINGS = load_settings().section
FINCH_SPECIES = ["C.flaveola", "E.campestris", "G.Fortis", "L.violacea", "T.Bicolor"]


def weighted_score_clusters(x, k, n_pcs=5):
    """Thesis 3.1.5-3.1.6 with numpy and scipy: PCA, proportion (%) x score, centroid link."""
    xc = x - x.mean(0)
    w, u = np.linalg.eigh(xc.T @ xc / len(x))
    w, u = w[::-1], u[:, ::-1]
    scores = (xc @ u[:, :n_pcs]) * (100 * w[:n_pcs] / w.sum())
    z = scipy.cluster.hierarchy.linkage(scores, "centroid")
    return scipy.cluster.hierarchy.fcluster(z, k, "maxclust"), xc @ u[:, 0]


def two_spheres():
    """Two equal spheres far apart: the mirror plane between them misses both."""
    s = trimesh.creation.icosphere(3, radius=5.0)
    v = np.concatenate([s.vertices - [20, 0, 0], s.vertices + [20, 0, 0]])
    f = np.concatenate([s.faces, s.faces + len(s.vertices)])
    return Mesh(v, f)


@pytest.fixture(scope="module")
def skulls():
    """Three phantom skulls (coarse grid) in their cohort poses: (name, mesh, R)."""
    spec = load_cohort_spec()
    out = []
    for name, _, params, rot, trans in sample_skulls(spec):
        if name in ("syamo01", "kosyamo01", "wl01"):
            out.append((name, phantom_skull(params, 0.9).transformed(rot, trans), rot))
    return out


@pytest.fixture(scope="module")
def finches(data_dir):
    """Three real finch skulls in random poses: (name, mesh, R), files' pose x_file."""
    rng = np.random.default_rng(11)
    out = []
    for name in ("G.FortisD", "T.BicolorE", "L.violaceaC"):
        rot = random_rotation(rng)
        mesh = load_mesh(data_dir / "finch-skulls" / f"{name}.stl")
        out.append((name, mesh.transformed(rot, rng.normal(size=3) * 30), rot))
    return out


@pytest.fixture(scope="module")
def batch(skulls, finches, data_dir):
    """One stage call: skulls, finches, a moved and a scaled copy, and a bad specimen."""
    base = load_mesh(data_dir / "finch-skulls" / "C.flaveolaA.stl")
    rot = random_rotation(np.random.default_rng(5))
    specimens = [(n, m) for n, m, _ in skulls + finches]
    specimens += [("base", base), ("moved", base.transformed(rot, [40.0, -7.0, 3.0])),
                  ("scaled", Mesh(2.5 * base.vertices, base.triangles)),
                  ("reordered", reordered(base.transformed(rot, [40.0, -7.0, 3.0]))),
                  ("two_spheres", two_spheres())]
    return {r.name: r for r in profile_specimens(specimens, SETTINGS)}


def test_plane_section_matches_trimesh(finches):
    _, mesh, _ = finches[0]
    origin = mesh.vertices.mean(0)
    normal = np.array([0.3, 0.9, -0.2]) / np.linalg.norm([0.3, 0.9, -0.2])
    seg = plane_section(mesh.vertices, mesh.triangles, origin, normal)
    ref = trimesh.intersections.mesh_plane(
        trimesh.Trimesh(mesh.vertices, mesh.triangles, process=False), normal, origin)
    assert seg.shape == ref.shape
    canon = lambda s: np.sort(np.round(np.sort(s.reshape(len(s), -1), axis=1), 9), axis=0)  # noqa: E731
    np.testing.assert_allclose(canon(seg), canon(ref), atol=1e-8)
    np.testing.assert_allclose(np.abs((seg - origin) @ normal).max(), 0.0, atol=1e-9)


def test_pca_rule_is_the_thesis_plane(finches):
    _, mesh, _ = finches[1]
    plane = characteristic_plane(mesh, dataclasses.replace(SETTINGS, plane_rule="pca"))
    v = mesh.vertices - mesh.vertices.mean(0)
    w, u = np.linalg.eigh(v.T @ v / len(v))
    np.testing.assert_allclose(plane.variances, w[::-1], rtol=1e-10)
    assert abs(plane.normal @ u[:, 0]) > 1 - 1e-10
    np.testing.assert_allclose(plane.origin, mesh.vertices.mean(0), atol=1e-12)
    assert plane.rule == "pca" and plane.chosen == 2 and plane.scores.shape == (3,)


def test_symmetric_rule_finds_the_mid_sagittal_plane_where_pca_does_not(skulls, finches):
    for name, mesh, rot in skulls[:1] + finches[1:2]:  # syamo01, T.BicolorE
        truth = rot @ [0.0, 1.0, 0.0]
        pca = characteristic_plane(mesh, dataclasses.replace(SETTINGS, plane_rule="pca"))
        sym = characteristic_plane(mesh, dataclasses.replace(SETTINGS, plane_rule="symmetric"))
        assert abs(pca.normal @ truth) < 0.5, name  # w3 is not the mid-sagittal normal here
        assert abs(sym.normal @ truth) > 0.99, name
        np.testing.assert_allclose(sym.scores, pca.scores)  # both rules record all three
        assert sym.score < sym.scores.min(), name


def test_plane_and_orientation_in_random_poses(batch, skulls, finches):
    # Phantom truth: canonical x to the beak, z dorsal; finch files: beak -x, dorsal +z.
    cases = [(n, rot @ [1, 0, 0], rot @ [0, 0, 1], rot @ [0, 1, 0]) for n, _, rot in skulls]
    cases += [(n, rot @ [-1, 0, 0], rot @ [0, 0, 1], rot @ [0, 1, 0]) for n, _, rot in finches]
    for name, beak, up, lateral in cases:
        r = batch[name]
        assert r.ok, r.reason
        assert abs(r.plane.normal @ lateral) > 0.99, name
        assert r.profile.t_axis @ beak < -0.85, name  # t runs from the beak backward
        assert r.profile.h_axis @ up > 0.85, name
        assert r.profile.orientation == "shape"


def test_profile_is_the_sorted_upper_envelope_of_the_section(batch):
    rng = np.random.default_rng(0)
    for name in ("syamo01", "G.FortisD"):
        q = batch[name].profile
        assert np.all(np.diff(q.points[:, 0]) >= -1e-12)  # beak to back
        np.testing.assert_allclose(q.points[[0, -1]], [[0, 0], [q.line_length, 0]], atol=1e-9)
        # Independent brute force: the highest section segment over random stations.
        t = rng.uniform(0.02, 0.98, 40) * q.line_length
        (t0, h0), (t1, h1) = q.section[:, 0].T, q.section[:, 1].T
        best = []
        for s in t:
            hit = (np.minimum(t0, t1) <= s) & (s <= np.maximum(t0, t1)) & (t0 != t1)
            best.append(np.max(h0[hit] + (s - t0[hit]) / (t1 - t0)[hit] * (h1 - h0)[hit]))
        # the profile is resampled from 4000 stations: the envelope within 0.2 % of L
        np.testing.assert_allclose(np.interp(t, *q.points.T), best, atol=2e-3 * q.line_length)


def reordered(mesh, seed=3):
    """The same surface with its vertices and faces stored in another order."""
    rng = np.random.default_rng(seed)
    perm = rng.permutation(mesh.n_vertices)
    faces = np.argsort(perm)[mesh.triangles][rng.permutation(mesh.n_triangles)]
    return Mesh(mesh.vertices[perm], np.roll(faces, 1, axis=1))


@pytest.mark.parametrize("copy", ["moved", "reordered"])
def test_features_do_not_depend_on_the_pose_or_the_storage_order(batch, copy):
    a, b = batch["base"], batch[copy]
    assert a.ok and b.ok
    rot = random_rotation(np.random.default_rng(5))
    np.testing.assert_allclose(b.plane.scores, a.plane.scores, rtol=1e-9)
    np.testing.assert_allclose(b.plane.normal, rot @ a.plane.normal, atol=1e-9)
    np.testing.assert_allclose(b.profile.t_axis, rot @ a.profile.t_axis, atol=1e-9)
    length = a.profile.line_length
    np.testing.assert_allclose(b.profile.line_length, length, rtol=1e-9)
    np.testing.assert_allclose(b.heights, a.heights, atol=1e-9 * length)
    np.testing.assert_allclose(b.curvatures, a.curvatures, atol=1e-9)
    np.testing.assert_allclose(b.semilandmarks, a.semilandmarks, atol=1e-9)


def test_size_free_heights_do_not_depend_on_size(batch):
    a, b = batch["base"], batch["scaled"]
    length = a.profile.line_length
    np.testing.assert_allclose(b.profile.line_length, 2.5 * length, rtol=1e-9)
    np.testing.assert_allclose(b.heights, 2.5 * a.heights, atol=1e-7 * length)
    np.testing.assert_allclose(b.size_free_heights, a.size_free_heights, atol=1e-9)
    np.testing.assert_allclose(b.curvatures, a.curvatures, atol=1e-8)
    np.testing.assert_allclose(b.semilandmarks, a.semilandmarks, atol=1e-9)
    np.testing.assert_allclose(b.centroid_size, 2.5 * a.centroid_size, rtol=1e-9)


def test_the_units_are_read_off_the_profiles(batch):
    a = batch["base"]  # a finch skull in millimetres
    assert profile_units([a]).name == "millimetres"
    q = a.profile
    small = dataclasses.replace(a, profile=dataclasses.replace(
        q, points=q.points / 1000, origin=q.origin / 1000))  # the same skull in metres
    assert profile_units([small]).name == "metres"


def test_fit_follows_the_profile(batch):
    for r in batch.values():
        if r.ok:
            assert r.fit_rms < 1e-3 * r.profile.line_length, r.name
            assert r.control.shape == (SETTINGS.nurbs_control_points, 2)
            assert r.heights.shape == (SETTINGS.n_heights,)
            assert r.curvatures.shape == (SETTINGS.n_curvatures,)


def test_a_specimen_whose_plane_misses_it_fails_alone(batch):
    bad = batch["two_spheres"]
    assert not bad.ok and bad.heights is None
    # three mirror planes tie: one misses both spheres (empty section), two cut both
    # (the envelope covers too little of the line); either way a SectionError for it alone
    assert bad.reason.startswith("two_spheres: ") and "section" in bad.reason
    assert sum(r.ok for r in batch.values()) == len(batch) - 1


def test_extract_profile_errors(finches):
    _, mesh, _ = finches[0]
    plane = characteristic_plane(mesh, SETTINGS)
    far = plane.origin + 1e3 * plane.normal
    empty = plane_section(mesh.vertices, mesh.triangles, far, plane.normal)
    assert empty.shape == (0, 2, 3)
    with pytest.raises(SectionError, match="specimen-x: .*section is empty"):
        extract_profile(empty, plane, mesh, SETTINGS, name="specimen-x")
    seg = plane_section(mesh.vertices, mesh.triangles, plane.origin, plane.normal)
    with pytest.raises(ValueError, match="both"):
        extract_profile(seg, plane, mesh, SETTINGS, beak_direction=np.array([1.0, 0, 0]))
    with pytest.raises(ValueError, match="3-vector"):
        profile_specimens([("a", mesh)], SETTINGS, beak_direction=[1, 0],
                          dorsal_direction=[0, 0, 1])


def test_known_pose_overrides_the_shape_rule(finches):
    _, mesh, rot = finches[2]
    plane = characteristic_plane(mesh, SETTINGS)
    seg = plane_section(mesh.vertices, mesh.triangles, plane.origin, plane.normal)
    auto = extract_profile(seg, plane, mesh, SETTINGS)
    beak, up = rot @ [-1.0, 0, 0], rot @ [0, 0, 1.0]
    same = extract_profile(seg, plane, mesh, SETTINGS, beak_direction=beak, dorsal_direction=up)
    assert same.orientation == "pose"
    np.testing.assert_allclose(same.points, auto.points, atol=1e-12)
    flipped = extract_profile(seg, plane, mesh, SETTINGS, beak_direction=-beak,
                              dorsal_direction=-up)
    np.testing.assert_allclose(flipped.t_axis, -auto.t_axis, atol=1e-12)
    np.testing.assert_allclose(flipped.h_axis, -auto.h_axis, atol=1e-12)


def test_outputs(batch, tmp_path):
    results = list(batch.values())
    write_profile_outputs(results, tmp_path, degree=SETTINGS.nurbs_degree)
    ok = [r for r in results if r.ok]
    for fname, width in (("heights.csv", 100), ("curvatures.csv", 100),
                         ("size_free_heights.csv", 100), ("semilandmarks.csv", 200)):
        with open(tmp_path / fname) as f:
            rows = list(csv.reader(f))
        assert rows[0][0] == "name" and len(rows[0]) == width + 1
        assert [row[0] for row in rows[1:]] == [r.name for r in ok]
    with open(tmp_path / "heights.csv") as f:
        row = next(csv.DictReader(f))
    np.testing.assert_allclose([float(row[f"h{j + 1}_mm"]) for j in range(100)], ok[0].heights,
                               rtol=1e-9)
    # The semilandmarks as TPS (raw in mm, and superimposed), read back; centroid sizes of
    # the raw ones recomputed here; the TPS file clusters as the CSV table does.
    names, aligned = read_tps(tmp_path / "semilandmarks_aligned.tps")
    assert names == [r.name for r in ok]
    np.testing.assert_allclose(aligned, [r.semilandmarks for r in ok], rtol=1e-8, atol=1e-12)
    _, raw = read_tps(tmp_path / "semilandmarks_mm.tps")
    sizes = np.sqrt(((raw - raw.mean(axis=1, keepdims=True)) ** 2).sum(axis=(1, 2)))
    with open(tmp_path / "centroid_sizes.csv") as f:
        table = [float(row["centroid_size_mm"]) for row in csv.DictReader(f)]
    np.testing.assert_allclose(table, sizes, rtol=1e-8)
    options = cluster_options(SETTINGS, n_components=2, bootstrap_replicates=0)
    tps = tmp_path / "semilandmarks_aligned.tps"
    by_tps, _ = cluster_files(tmp_path / "c1", features_csv=tps, options=options)
    by_csv, _ = cluster_files(tmp_path / "c2", features_csv=tmp_path / "semilandmarks.csv",
                              options=options)
    np.testing.assert_allclose(by_tps.proportions, by_csv.proportions, rtol=1e-6)
    with open(tmp_path / "planes.csv") as f:
        planes = {row["name"]: row for row in csv.DictReader(f)}
    assert planes["two_spheres"]["ok"] == "0"
    assert planes["two_spheres"]["reason"] == batch["two_spheres"].reason
    assert planes["syamo01"]["rule"] == "symmetric"
    with open(tmp_path / "syamo01.control.csv") as f:
        assert len(list(csv.DictReader(f))) == SETTINGS.nurbs_control_points
    assert float(planes["syamo01"]["line_length_mm"]) == pytest.approx(
        batch["syamo01"].profile.line_length, rel=1e-8)
    with open(tmp_path / "syamo01.profile.csv") as f:
        pts = list(csv.DictReader(f))
    assert len(pts) == len(batch["syamo01"].profile.points)
    np.testing.assert_allclose([[float(p["t_mm"]), float(p["h_mm"])] for p in pts],
                               batch["syamo01"].profile.points, rtol=1e-8)
    # the same profiles of a skull given in metres: the columns say so
    write_profile_outputs(results, tmp_path / "m", pictures=False,
                          units=detect_units(0.1))
    with open(tmp_path / "m" / "heights.csv") as f:
        assert next(csv.reader(f))[1] == "h1_m"
    assert (tmp_path / "syamo01.profile.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


# --- The targets on the built-in cohort (thesis 3.2), each skull in its random pose. The
# reference is independent of the code: each phantom's known breed, pose and size factor
# (from the sampling), and the thesis's PCA and centroid clustering redone with numpy/scipy.

@pytest.mark.slow
def test_cohort_planes_orientation_and_size_free_clusters(builtin, builtin_profiles):
    for s, r in zip(builtin, builtin_profiles):
        rot = s.metadata["rotation"]
        assert r.ok, r.reason
        assert abs(r.plane.normal @ rot @ [0, 1, 0]) > 0.999, s.name
        assert r.profile.t_axis @ rot @ [1, 0, 0] < -0.85, s.name
        assert r.profile.h_axis @ rot @ [0, 0, 1] > 0.85, s.name
    groups = [s.group for s in builtin]
    heights = np.stack([r.size_free_heights for r in builtin_profiles])
    labels, _ = weighted_score_clusters(heights, 5)
    assert adjusted_rand_index(labels, groups) == pytest.approx(1.0)


@pytest.mark.slow
def test_curvatures_put_every_breed_in_its_own_cluster(builtin, builtin_profiles):
    groups = [s.group for s in builtin]
    names = [s.name for s in builtin]
    curvatures = np.stack([r.curvatures for r in builtin_profiles])
    # The thesis's settings (5 PCs, weighted scores, centroid linkage), numpy + scipy.
    labels, _ = weighted_score_clusters(curvatures, 5, SETTINGS.n_components)
    assert adjusted_rand_index(labels, groups) == pytest.approx(1.0)
    # ... and the pipeline's own clustering (fowljax.section.cluster, as `fowljax run` calls it).
    options = cluster_options(SETTINGS, bootstrap_replicates=0)
    result = cluster_features(names, curvatures, groups=groups, options=options)
    assert result.linkage == "centroid" and result.n_components == 5
    assert adjusted_rand_index(result.cut_labels, groups) == pytest.approx(1.0)
    assert result.ari == pytest.approx(1.0)
    assert result.loo_accuracy == pytest.approx(1.0)


@pytest.mark.slow
def test_pc1_of_the_heights_measures_specimen_size(builtin, builtin_profiles):
    heights = np.stack([r.heights for r in builtin_profiles])
    labels, pc1 = weighted_score_clusters(heights, 5)
    r_size = np.corrcoef(pc1, [s.metadata["size"] for s in builtin])[0, 1]
    r_line = np.corrcoef(pc1, [r.profile.line_length for r in builtin_profiles])[0, 1]
    assert abs(r_size) > 0.9, r_size
    # The same holds for a size read off the profile itself (the horizontal line's length).
    assert abs(r_line) > 0.9, r_line
    # The heights are not size-free: the breeds' size differences are what PC1 sees, so
    # the heights do not separate the breeds as the curvatures do (thesis 3.2).
    assert adjusted_rand_index(labels, [s.group for s in builtin]) < 0.9


@pytest.mark.slow
def test_every_finch_of_the_five_species_gets_its_mid_sagittal_plane(data_dir):
    rng = np.random.default_rng(2004)
    for species in FINCH_SPECIES:
        for letter in "ABCDE":
            rot = random_rotation(rng)
            mesh = load_mesh(data_dir / "finch-skulls" / f"{species}{letter}.stl")
            mesh = mesh.transformed(rot, rng.normal(size=3) * 20)
            plane = characteristic_plane(mesh, SETTINGS)
            seg = plane_section(mesh.vertices, mesh.triangles, plane.origin, plane.normal)
            q = extract_profile(seg, plane, mesh, SETTINGS)
            name = species + letter
            assert abs(plane.normal @ rot @ [0, 1, 0]) > 0.99, name
            assert q.t_axis @ rot @ [-1, 0, 0] < -0.85, name
            assert q.h_axis @ rot @ [0, 0, 1] > 0.85, name


# Slicer's markups schema v1.0.3 (Modules/Loadable/Markups/Resources/Schema), the parts a
# point list uses: the document, a markup, and its control points.
_POINT = {"type": "object", "additionalProperties": True, "properties": {
    "id": {"type": "string"}, "label": {"type": "string"}, "description": {"type": "string"},
    "associatedNodeID": {"type": "string"},
    "position": {"type": "array", "items": {"type": "number"}, "minItems": 3, "maxItems": 3},
    "orientation": {"type": "array", "items": {"type": "number"}, "minItems": 9,
                    "maxItems": 9},
    "selected": {"type": "boolean"}, "locked": {"type": "boolean"},
    "visibility": {"type": "boolean"},
    "positionStatus": {"type": "string", "enum": ["undefined", "preview", "defined"]}}}
MARKUPS_SCHEMA = {
    "$schema": "http://json-schema.org/draft-07/schema", "type": "object",
    "required": ["@schema", "markups"], "additionalProperties": True,
    "properties": {"@schema": {"type": "string"}, "markups": {"type": "array", "items": {
        "type": "object", "required": ["type"], "additionalProperties": True, "properties": {
            "type": {"type": "string", "enum": ["Fiducial", "Line", "Angle", "Curve",
                                                "ClosedCurve", "Plane", "ROI"]},
            "name": {"type": "string"},
            "coordinateSystem": {"type": "string", "enum": ["LPS", "RAS"]},
            "coordinateUnits": {"anyOf": [
                {"type": "string", "enum": ["mm", "um"]},
                {"type": "array", "items": {"type": "string"}, "minItems": 3, "maxItems": 3}]},
            "locked": {"type": "boolean"}, "labelFormat": {"type": "string"},
            "controlPoints": {"type": "array", "items": _POINT}}}}}}


def test_slicer_point_lists_validate_lie_on_the_profile_and_cluster(batch, tmp_path):
    import json

    import jsonschema

    from fowljax.io.landmarks import MARKUPS_SCHEMA as SCHEMA_ID, read_markups_folder

    results = list(batch.values())
    write_profile_outputs(results, tmp_path, pictures=False)
    ok = [r for r in results if r.ok]
    folder = tmp_path / "landmarks"
    assert sorted(p.name for p in folder.iterdir()) == sorted(f"{r.name}.mrk.json" for r in ok)
    for r in ok:
        doc = json.loads((folder / f"{r.name}.mrk.json").read_text())
        jsonschema.validate(doc, MARKUPS_SCHEMA)
        assert doc["@schema"] == SCHEMA_ID and doc["markups"][0]["coordinateUnits"] == "mm"
        points = np.array([cp["position"] for cp in doc["markups"][0]["controlPoints"]])
        assert points.shape == (SETTINGS.n_semilandmarks, 3)
        # On the mid-sagittal plane, and on the profile curve the semilandmarks sample.
        size = np.linalg.norm(np.ptp(points, axis=0))
        assert np.abs((points - r.plane.origin) @ r.plane.normal).max() < 1e-6 * size, r.name
        curve = r.profile.to_mesh_frame(r.profile.points)
        gap = np.linalg.norm(points[:, None] - curve[None], axis=-1).min(axis=1)
        spacing = np.linalg.norm(np.diff(curve, axis=0), axis=1).max()
        assert gap.max() < 2 * spacing, (r.name, gap.max(), spacing)
    # Read back (the specimens in name order) and clustered as the TPS file of the same
    # points is: the same coordinates, the same number of features.
    names, x = read_markups_folder(folder)
    assert names == sorted(r.name for r in ok)
    by_name = {r.name: r for r in ok}
    for name, pts in zip(names, x):
        r = by_name[name]
        np.testing.assert_allclose(pts, r.profile.to_mesh_frame(r.raw_semilandmarks),
                                   rtol=1e-9, atol=1e-9)
    options = cluster_options(SETTINGS, n_components=2, bootstrap_replicates=0)
    result, _ = cluster_files(tmp_path / "c", features_csv=folder, options=options)
    assert list(result.names) == names and len(result.feature_names) == 3 * x.shape[1]
