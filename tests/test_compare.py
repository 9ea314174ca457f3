"""``fowljax compare DIR --groups G.csv -o OUT`` (thesis 4.4, 4.8.2; SPEC 3.6-3.8): the
distance matrix against independent pairwise matches, the trees against scipy's linkage,
agreement by direct formulas, PCA against numpy, the typical shapes' scale, and bad input."""

import contextlib
import csv
import dataclasses
import io
import json
from itertools import combinations

import numpy as np
import pytest
import trimesh
from scipy.cluster import hierarchy
from scipy.spatial.distance import squareform
from helpers import adjusted_rand_index


from fowljax.cli import main
from fowljax.section.cluster import TableError
from fowljax.sai.compare import compare_folder
from fowljax.config import load_settings
from fowljax.errors import CohortError, SkippedSpecimenWarning
from fowljax.data.mesh import Mesh

LEVEL = 2
# Elongated and flattened ellipsoids with a bump, three of each, in random orientations.
SHAPES = {"long1": (2.4, 1.0, 1.0), "long2": (2.6, 1.05, 0.9), "long3": (2.3, 0.95, 1.05),
          "flat1": (1.5, 1.5, 0.6), "flat2": (1.4, 1.6, 0.55), "flat3": (1.6, 1.45, 0.65)}
NAMES = sorted(SHAPES)  # the folder's order


def _group(name):
    return name.rstrip("0123456789")


def _write_groups(path, names):
    path.write_text("name,group\n" + "".join(f"{n},{_group(n)}\n" for n in names))
    return path


def _run(*args):
    """``main(args)`` with its stdout and stderr captured."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = main([str(a) for a in args])
    return rc, out.getvalue(), err.getvalue()


def _read_square(path):
    with path.open() as fh:
        rows = list(csv.reader(fh))
    return rows[0], [r[0] for r in rows[1:]], np.array([[float(x) for x in r[1:]]
                                                        for r in rows[1:]])


def _read_distances(path):
    """A written distance table, checked: named rows and columns, symmetric, zero diagonal,
    positive off it."""
    header, rows, d = _read_square(path)
    assert header == ["name", *NAMES] and rows == NAMES
    assert np.array_equal(d, d.T) and np.all(np.diag(d) == 0)
    assert np.all(d[~np.eye(len(NAMES), dtype=bool)] > 0)
    return d


def _agreement(path):
    with path.open() as fh:
        return {r["measure"]: r["value"] for r in csv.DictReader(fh)}


def _loo(groups, d):
    d = d.copy()
    np.fill_diagonal(d, np.inf)
    g = np.asarray(groups)
    return float(np.mean(g[np.argmin(d, axis=1)] == g))


@pytest.fixture(scope="module")
def sais(tmp_path_factory):
    """The six shapes' SAIs fitted at dome level 2, written by the SAI stage's writer."""
    from fowljax.sai import fit_sais, write_sai_outputs
    from helpers import random_rotation

    folder = tmp_path_factory.mktemp("sais")
    ico = trimesh.creation.icosphere(subdivisions=3)
    u = ico.vertices
    bump = 1 + 0.15 * np.exp(-8 * ((u - [0.6, 0.6, 0.5]) ** 2).sum(1))
    rng = np.random.default_rng(6)
    meshes = [(n, Mesh((u * np.array(s) * bump[:, None]) @ random_rotation(rng).T,
                       ico.faces)) for n, s in SHAPES.items()]
    settings = dataclasses.replace(load_settings().sai, dome_level=LEVEL, max_steps=400)
    for fit in fit_sais(meshes, settings):
        assert fit.ok, (fit.name, fit.result)
        write_sai_outputs(fit, folder, picture=False)
    return folder


@pytest.fixture(scope="module")
def config(tmp_path_factory):
    """Few bootstrap replicates and inverse-mapping steps, with only the step-size rule to
    stop them (the shipped settings cost seconds and are not what is checked here); the
    thesis's vectors (raw SAIs at their match to the medoid)."""
    path = tmp_path_factory.mktemp("config") / "quick.toml"
    path.write_text("[section]\nbootstrap_replicates = 20\n[inverse]\nmax_steps = 300\n"
                    "stall_tolerance = 0.0\nresidual_tolerance = 0.0\n"
                    "[compare]\nvector_reference = \"medoid\"\nvector_smoothing = 0\n")
    return path


@pytest.fixture(scope="module")
def compared(sais, config, tmp_path_factory):
    tmp = tmp_path_factory.mktemp("compare")
    out = tmp / "out"
    rc, stdout, stderr = _run("compare", sais, "--groups", _write_groups(tmp / "g.csv", NAMES),
                              "-o", out, "--progress", "quiet", "--config", config)
    # The quick config's 300 inverse-mapping steps leave the typical shapes short of their
    # stop rule: written, and flagged (exit code 3), each named.
    assert rc == 3, stderr
    flagged = [line for line in stderr.splitlines() if line.startswith("fowljax: flagged:")]
    assert len(flagged) == len({_group(n) for n in NAMES})
    assert all("typical shape" in f for f in flagged)
    return out, stdout


def test_distances_are_the_pairwise_matches(sais, compared):
    from fowljax.sai.reconstruct import match_files

    out, stdout = compared
    d = _read_distances(out / "distances.csv")
    for i, j in combinations(range(6), 2):
        ref = match_files(sais / f"{NAMES[i]}.sai.npz", sais / f"{NAMES[j]}.sai.npz")
        np.testing.assert_allclose(d[i, j], ref["distance"], rtol=1e-7, err_msg=(i, j))
    assert "6 specimens in 2 groups, 15 pairs matched (dome level 2, mirror off)" in stdout
    assert str(out) in stdout


def test_trees_and_agreement_match_scipy_and_direct_formulas(compared):
    from Bio import Phylo

    out, stdout = compared
    _, _, d = _read_square(out / "distances.csv")
    groups = [_group(n) for n in NAMES]
    # UPGMA of the distances: scipy's average linkage; tree paths are twice the heights.
    z = hierarchy.linkage(squareform(d), "average")
    tree = Phylo.read(out / "distances" / "tree.nwk", "newick")
    assert sorted(t.name for t in tree.get_terminals()) == NAMES
    coph = squareform(hierarchy.cophenet(z))
    for i, j in combinations(range(6), 2):
        np.testing.assert_allclose(tree.distance(NAMES[i], NAMES[j]), 2 * coph[i, j],
                                   rtol=1e-8)
    cut = hierarchy.cut_tree(z, n_clusters=2).ravel()
    got = _agreement(out / "distances" / "agreement.csv")
    assert got["linkage"] == "upgma" and got["k"] == "2"
    np.testing.assert_allclose(float(got["adjusted_rand_index"]),
                               adjusted_rand_index(groups, cut), atol=1e-12)
    np.testing.assert_allclose(float(got["loo_nearest_neighbour_accuracy"]), _loo(groups, d))
    ari = float(got["adjusted_rand_index"])
    assert f"adjusted Rand index {ari:.3f}" in stdout

    # Matched SAIs: centroid linkage of the weighted PC scores (scipy on the same points).
    with (out / "vectors" / "weighted_scores.csv").open() as fh:
        table = list(csv.DictReader(fh))
    assert [r["name"] for r in table] == NAMES and [r["group"] for r in table] == groups
    w = np.array([[float(v) for k, v in r.items() if k.startswith("PC")] for r in table])
    z = hierarchy.linkage(w, "centroid")
    got = _agreement(out / "vectors" / "agreement.csv")
    assert got["linkage"] == "centroid"
    np.testing.assert_allclose(float(got["adjusted_rand_index"]),
                               adjusted_rand_index(groups,
                                                   hierarchy.cut_tree(z, n_clusters=2).ravel()),
                               atol=1e-12)
    dw = np.sqrt(((w[:, None] - w[None]) ** 2).sum(-1))
    np.testing.assert_allclose(float(got["loo_nearest_neighbour_accuracy"]), _loo(groups, dw))
    tree = Phylo.read(out / "vectors" / "tree.nwk", "newick")
    assert sorted(t.name for t in tree.get_terminals()) == NAMES


def test_node_distances_and_their_ward_tree(sais, compared):
    from fowljax.sai.compare import node_distances
    from fowljax.sai.reconstruct import match_all, read_sai

    out, stdout = compared
    d = _read_distances(out / "node_distances.csv")
    files = [read_sai(sais / f"{n}.sai.npz") for n in NAMES]
    nodes = np.stack([(f["positions"] - f["frame_centre"]) @ f["frame_axes"].T for f in files])
    _, trans = match_all(np.stack([f["phi"] for f in files]), LEVEL)
    np.testing.assert_allclose(d, node_distances(nodes, trans, LEVEL), rtol=1e-9, atol=1e-12)
    # the two shapes (long, flat) are far apart in form
    groups = [_group(n) for n in NAMES]
    same = np.equal.outer(groups, groups) & ~np.eye(6, dtype=bool)
    assert d[same].max() < d[~np.equal.outer(groups, groups)].min()
    z = hierarchy.linkage(squareform(d), "ward")  # Lance-Williams on the distances
    got = _agreement(out / "nodes" / "agreement.csv")
    assert got["linkage"] == "ward" and got["k"] == "2"
    np.testing.assert_allclose(float(got["adjusted_rand_index"]), adjusted_rand_index(
        groups, hierarchy.cut_tree(z, n_clusters=2).ravel()), atol=1e-12)
    np.testing.assert_allclose(float(got["loo_nearest_neighbour_accuracy"]), _loo(groups, d))
    lead = [line for line in stdout.splitlines() if "(the settings' tree)" in line]
    assert len(lead) == 1 and lead[0].startswith("fitted nodes")
    summary = json.loads((out / "compare.json").read_text())
    assert summary["tree"] == "nodes" and list(summary["trees"])[0] == "nodes"


def test_pca_of_the_sais_matched_to_the_medoid_matches_numpy(sais, compared):
    import jax

    from fowljax.core.match import resample_sai
    from fowljax.sai.reconstruct import match_files, read_sai

    resample = jax.jit(resample_sai, static_argnums=2)
    out, _ = compared
    _, _, d = _read_square(out / "distances.csv")
    m = int(np.argmin(d.sum(1)))
    summary = json.loads((out / "compare.json").read_text())
    assert summary["medoid"] == NAMES[m] and summary["pairs"] == 15
    assert summary["vectors"] == {"reference": "medoid", "smoothing": 0}
    rows = []
    for i, name in enumerate(NAMES):
        phi = read_sai(sais / f"{name}.sai.npz")["phi"]
        if i != m:  # T(m -> i): matched once per unordered pair, the transpose the other way
            a, b = sorted((i, m))
            t = np.asarray(match_files(sais / f"{NAMES[a]}.sai.npz",
                                       sais / f"{NAMES[b]}.sai.npz")["sphere_transform"])
            phi = np.asarray(resample(phi, t if m < i else t.T, LEVEL))
        rows.append(phi)
    x = np.stack(rows)
    s = np.linalg.svd(x - x.mean(0), compute_uv=False) ** 2
    ref = 100 * s / s.sum()
    with (out / "vectors" / "pca.csv").open() as fh:
        table = list(csv.DictReader(fh))
    got = np.array([float(r["proportion"]) for r in table])
    np.testing.assert_allclose(got, ref[:len(got)], rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(float(table[0]["eigenvalue"]), s[0], rtol=1e-6)


def test_typical_shapes_are_meshes_at_the_members_mean_scale(sais, compared):
    from fowljax.core.dome import simplex_mesh
    from fowljax.io import load_mesh
    from fowljax.sai.reconstruct import read_sai

    out, stdout = compared
    summary = json.loads((out / "compare.json").read_text())
    assert set(summary["typical"]) == {"flat", "long"}
    for group in ("flat", "long"):
        mesh = load_mesh(out / "typical" / f"{group}.ply")
        assert mesh.n_vertices == simplex_mesh(LEVEL).n_nodes
        scale = np.mean([float(read_sai(sais / f"{n}.sai.npz")["scale"])
                         for n in NAMES if _group(n) == group])
        np.testing.assert_allclose(np.linalg.norm(np.ptp(mesh.vertices, axis=0)), scale,
                                   rtol=1e-9)
        assert (out / "typical" / f"{group}.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert summary["typical"][group]["members"] == 3
    assert "typical shapes of 2 groups" in stdout


def test_a_corrupt_sai_is_skipped_and_reported(sais, config, tmp_path):
    from fowljax.sai.reconstruct import match_files

    folder = tmp_path / "sais"
    folder.mkdir()
    good = NAMES  # as many as in `compared`, so every compiled function is reused
    for name in good:
        (folder / f"{name}.sai.npz").write_bytes((sais / f"{name}.sai.npz").read_bytes())
    (folder / "broken.sai.npz").write_bytes((sais / "long3.sai.npz").read_bytes()[:300])
    groups = _write_groups(tmp_path / "g.csv", [*good, "broken"])
    rc, stdout, stderr = _run("compare", folder, "--groups", groups, "-o", tmp_path / "out",
                              "--no-typical", "--progress", "quiet", "--config", config)
    assert rc == 1, "a skipped file is reported in the exit code"
    warning = [line for line in stderr.splitlines() if "broken.sai.npz" in line]
    assert len(warning) == 1 and warning[0].startswith("fowljax: warning: skipped")
    assert "skipped: broken.sai.npz" in stdout and "6 specimens in 2 groups" in stdout
    header, rows, d = _read_square(tmp_path / "out" / "distances.csv")
    assert rows == good and header == ["name", *good]
    ref = match_files(folder / "flat1.sai.npz", folder / "long2.sai.npz")
    np.testing.assert_allclose(d[0, 4], ref["distance"], rtol=1e-7)
    summary = json.loads((tmp_path / "out" / "compare.json").read_text())
    assert summary["mirror"] is False and summary["typical"] == {}
    assert [s["file"] for s in summary["skipped"]] == [str(folder / "broken.sai.npz")]
    assert not (tmp_path / "out" / "typical").exists()


def test_bad_folders_and_group_tables_are_errors_naming_the_culprit(sais, tmp_path):
    empty = tmp_path / "empty"
    empty.mkdir()
    (empty / "notes.txt").write_text("no SAIs here")
    groups = _write_groups(tmp_path / "g.csv", NAMES)
    with pytest.raises(CohortError, match="empty: no .sai.npz files"):
        compare_folder(empty, groups, tmp_path / "o")
    rc, _, stderr = _run("compare", empty, "--groups", groups, "-o", tmp_path / "o")
    assert rc == 1 and stderr.startswith("fowljax: error:") and str(empty) in stderr
    with pytest.raises(CohortError, match="SAI folder not found"):
        compare_folder(tmp_path / "absent", groups, tmp_path / "o")

    bad = tmp_path / "bad"
    bad.mkdir()
    for name in ("a", "b"):
        (bad / f"{name}.sai.npz").write_bytes(b"PK\x03\x04 truncated")
    with pytest.warns(SkippedSpecimenWarning), \
            pytest.raises(CohortError, match="none of the 2 SAI files is readable"):
        compare_folder(bad, groups, tmp_path / "o")

    short = _write_groups(tmp_path / "short.csv", [n for n in NAMES if n != "flat2"])
    with pytest.raises(TableError, match=r"short\.csv: 1 specimen\(s\) have no group: flat2"):
        compare_folder(sais, short, tmp_path / "o")
    extra = _write_groups(tmp_path / "extra.csv", [*NAMES, "gifu09"])
    with pytest.raises(CohortError, match=r"extra\.csv: 1 specimen\(s\) .* no SAI file: gifu09"):
        compare_folder(sais, extra, tmp_path / "o")
    rc, _, stderr = _run("compare", sais, "--groups", extra, "-o", tmp_path / "o")
    assert rc == 1 and "gifu09" in stderr and "Traceback" not in stderr

    few = tmp_path / "few"
    few.mkdir()
    for name in NAMES[:2]:
        (few / f"{name}.sai.npz").write_bytes((sais / f"{name}.sai.npz").read_bytes())
    with pytest.raises(CohortError, match="at least 3 readable SAIs, found 2"):
        compare_folder(few, _write_groups(tmp_path / "few.csv", NAMES[:2]), tmp_path / "o")
    assert not (tmp_path / "o").exists(), "nothing is written before the input is checked"


def test_sais_on_different_domes_are_an_error_naming_the_file(sais, tmp_path):
    from fowljax.core.dome import simplex_mesh
    from fowljax.io.saifile import load_sai, save_sai

    folder = tmp_path / "mixed"
    folder.mkdir()
    for name in NAMES[:3]:
        (folder / f"{name}.sai.npz").write_bytes((sais / f"{name}.sai.npz").read_bytes())
    sai = load_sai(sais / f"{NAMES[3]}.sai.npz")
    dome = simplex_mesh(LEVEL + 1)
    n = dome.n_nodes
    sai.update(level=LEVEL + 1, sphere=dome.sphere, neighbours=dome.neighbours,
               cells=dome.cells, phi=np.zeros(n), metric=np.full((n, 3), 1 / 3),
               positions=dome.sphere)
    save_sai(folder / "finer.sai.npz", sai, sai.pop("params"))
    with pytest.raises(CohortError, match=r"finer\.sai\.npz: dome level 3, but 3 other "
                                          r"SAI\(s\) are level 2"):
        compare_folder(folder, _write_groups(tmp_path / "g.csv", [*NAMES[:3], "finer"]),
                       tmp_path / "o")


@pytest.mark.slow
def test_a_mirror_image_matches_only_with_mirror_on(sais, config, tmp_path):
    """The SAI of the mirror image x -> diag(-1, 1, 1) x is phi(M s) (simplex angles do not
    change sign under a reflection): with --mirror it matches its original far more closely
    than any two specimens do; with --no-mirror it does not."""
    from fowljax.core.dome import simplex_mesh
    from fowljax.core.match import sample_sai
    from fowljax.io.saifile import load_sai, save_sai

    folder = tmp_path / "sais"
    folder.mkdir()
    for name in ("flat1", "long1", "long2"):
        (folder / f"{name}.sai.npz").write_bytes((sais / f"{name}.sai.npz").read_bytes())
    sai = load_sai(sais / "long1.sai.npz")
    sphere = simplex_mesh(LEVEL).sphere
    sai["phi"] = np.asarray(sample_sai(sai["phi"], sphere * [-1.0, 1.0, 1.0], LEVEL))
    save_sai(folder / "mirrored.sai.npz", sai, sai.pop("params"))
    groups = tmp_path / "g.csv"
    groups.write_text("name,group\nflat1,flat\nlong1,long\nlong2,long\nmirrored,long\n")
    d = {}
    for flag in ("--mirror", "--no-mirror"):
        out = tmp_path / flag
        rc, _, stderr = _run("compare", folder, "--groups", groups, "-o", out, flag,
                             "--no-typical", "--progress", "quiet", "--config", config)
        assert rc == 0, stderr
        header, rows, d[flag] = _read_square(out / "distances.csv")
        assert rows == ["flat1", "long1", "long2", "mirrored"]
    on, off = d["--mirror"], d["--no-mirror"]
    others = on[:3, :3][np.triu_indices(3, 1)]
    assert on[1, 3] < 0.2 * others.min(), (on[1, 3], others)
    assert off[1, 3] > 3 * on[1, 3], (off[1, 3], on[1, 3])
    print(f"mirror image: distance {on[1, 3]:.4f} with --mirror, {off[1, 3]:.4f} without; "
          f"between specimens {others.min():.4f} .. {others.max():.4f}")
