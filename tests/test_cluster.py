"""The clustering stage: Table 3.3 of the thesis re-analysed from its own PC scores (SPEC 2.6
must-show), features / scores / distances inputs, bootstrap support, outputs and readers."""

import csv
from dataclasses import replace
from io import StringIO

import numpy as np
import pytest
import scipy.cluster.hierarchy as sch
from scipy.spatial.distance import squareform

from fowljax.section.cluster import (ClusterOptions, TableError, cluster_features, cluster_files,
                                     groups_for, parse_proportions, read_distances_csv,
                                     read_table_csv, write_cluster_outputs)
from fowljax.errors import CohortError, FowljaxError
from fowljax.section.trees import newick



def phylo():
    """Bio.Phylo (biopython is a test-only dependency; tests that read Newick skip without)."""
    return pytest.importorskip("Bio.Phylo")

# Thesis Table 3.3 (curvatures, 24 skulls): "PC score" of PC1..PC5 ...
SCORES = """
gifu #1 -0.32769 -0.451798 -0.26573 0.305602 -0.21462
gifu #2 -0.26897 -0.243197 -0.13171 0.459859 -0.01483
gifu #3 -0.475068 -0.0301512 -0.45521 0.122168 0.48787
gifu #4 -1.04936 -0.879439 -0.04244 0.489559 0.061843
gifu #5 -0.547994 -0.344 -0.43393 0.516628 0.05932
syamo #1 0.602007 0.431786 -0.15289 0.042992 0.526117
syamo #2 0.83149 0.427241 0.139825 0.729537 -0.09477
syamo #3 0.54211 0.00860734 -0.73032 -0.13755 0.025435
syamo #4 0.717337 0.452244 -0.33382 0.170177 0.057046
syamo #5 -0.323577 -0.148849 -0.59422 -0.32671 -0.10091
satsuma #1 1.35094 0.491933 -0.04554 -0.19521 -0.31212
satsuma #2 0.744543 -0.261151 -0.49186 -0.3368 -0.20416
satsuma #3 1.44379 0.502823 1.01591 0.246917 0.164797
satsuma #4 -0.0848454 -0.471096 -0.13488 -0.5128 -0.3783
satsuma #5 1.04662 0.249627 -0.29446 -0.32843 0.543785
kosyamo #1 -0.90277 1.37731 0.135351 -0.2575 -0.0596
kosyamo #2 -0.948332 0.749251 0.065882 0.002422 -0.22071
kosyamo #3 -1.13792 1.20985 0.434034 -0.21923 -0.1748
kosyamo #4 -0.888496 0.590511 -0.02892 0.038977 -0.2576
wl #1 -0.625011 -0.645899 0.565781 -0.3591 0.859315
wl #2 -0.558553 -0.732875 0.448752 -0.14809 0.096596
wl #3 0.816106 -0.792646 0.409462 0.119906 -0.49482
wl #4 0.192028 -1.06005 0.338303 -0.47476 -0.24863
wl #5 -0.148383 -0.430033 0.582635 0.051433 -0.10628
"""
PROPORTIONS = [35.8589, 24.0289, 10.4919, 6.41919, 5.93638]
# ... its "normalized PC score" (the weighted scores) ...
WEIGHTED = """
-11.75060294 -10.85620896 -2.78797 1.961717 -1.27409
-9.644968333 -5.843756393 -1.38186 2.951922 -0.08803
-17.03541591 -0.72450017 -4.776 0.78422 2.896182
-37.6288953 -21.13195179 -0.44522 3.142572 0.367121
-19.65046205 -8.2659416 -4.55279 3.316333 0.352145
21.58730881 10.37534262 -1.60415 0.275974 3.12323
29.81631676 10.26613126 1.46703 4.683037 -0.56256
19.43946828 0.206824912 -7.66247 -0.88298 0.150989
25.72291575 10.86692585 -3.50235 1.092398 0.338647
-11.60311529 -3.576677736 -6.23451 -2.09719 -0.59902
48.44322237 11.82060886 -0.47785 -1.25311 -1.85283
26.69849298 -6.275171264 -5.16052 -2.16201 -1.21197
51.77272123 12.08228358 10.65883 1.585007 0.978298
-3.042462714 -11.31991867 -1.41517 -3.29175 -2.24571
37.53064192 5.99826222 -3.08948 -2.10824 3.228114
-32.37233915 33.09524426 1.420089 -1.65293 -0.35378
-34.00614235 18.00367735 0.691227 0.01555 -1.31019
-40.80455949 29.07136467 4.553841 -1.4073 -1.03769
-31.86048921 14.18932977 -0.30342 0.250203 -1.52919
-22.41220695 -15.52024248 5.936118 -2.30514 5.10122
-20.02909617 -17.61018009 4.708261 -0.95059 0.573429
29.26466344 -19.04641147 4.296034 0.769699 -2.93743
6.885912849 -25.47183545 3.549441 -3.04755 -1.47596
-5.320851159 -10.33321995 6.112948 0.330156 -0.63091
"""
# ... and its variance rows (eq. 3.13-3.14), per PC.
TOTAL = [780.4368417, 234.8270943, 19.54843, 4.477004, 3.540884]
BETWEEN = [556.0931309, 183.383622, 9.650927, 2.052757, 0.292316]
WITHIN = [224.3437108, 51.44347234, 9.897502, 2.424247, 3.248568]
GROUP_MEANS = {"gifu": [-19.14206891, -9.364471782, -2.78877, 2.431353, 0.450666],
               "syamo": [16.99257886, 5.627709382, -3.50729, 0.614248, 0.490257],
               "satsuma": [32.28052316, 2.461212946, 0.103161, -1.44602, -0.22082],
               "kosyamo": [-34.76088255, 23.58990401, 1.590435, -0.69862, -1.05772],
               "wl": [-2.322315597, -17.59637789, 4.920561, -1.04069, 0.126068]}
GROUP_SS = {"gifu": [491.2878891, 228.9501804, 14.53245, 4.493621, 9.262205],
            "syamo": [1085.479571, 185.6110988, 53.06903, 26.49167, 9.365587],
            "satsuma": [1947.61477, 458.9180075, 151.9643, 13.58222, 21.07905],
            "kosyamo": [51.21308475, 239.9746285, 13.20605, 2.823243, 0.78196],
            "wl": [1808.653744, 121.189421, 4.768217, 10.79117, 37.47684]}

OPTIONS = ClusterOptions(n_components=5, linkage="centroid", bootstrap_replicates=0,
                         jacobi_tolerance=1e-12, jacobi_max_steps=50, seed=0,
                         bootstrap_solver="jacobi")


def table(text):
    rows = [line.rsplit(" ", 5) for line in text.strip().splitlines()]
    return [r[0] for r in rows], np.array([[float(v) for v in r[1:]] for r in rows])


def digits_off(ours, printed):
    """|ours - printed| in units of the printed value's 4th significant digit."""
    ours, printed = np.asarray(ours, float), np.asarray(printed, float)
    unit = 10.0 ** (np.floor(np.log10(np.abs(printed))) - 3)
    return np.abs(ours - printed) / unit


@pytest.fixture(scope="module")
def thesis():
    names, scores = table(SCORES)
    groups = [s.split(" #")[0] for s in names]
    return cluster_features(names, scores=scores, proportions=PROPORTIONS, groups=groups,
                            options=OPTIONS)


def test_table_3_3_reanalysed_from_the_thesis_scores(thesis):
    weighted = np.array([[float(v) for v in line.split()] for line in WEIGHTED.strip()
                         .splitlines()])
    # Weighted scores of PC1 and PC2: the printed figures to 4 significant digits (half a
    # unit of the 4th digit; they agree to ~1e-9 relative). PC3-PC5's scores were printed
    # with 4-5 digits only, so their products agree to one unit of the 4th digit.
    assert np.max(digits_off(thesis.weighted_scores[:, :2], weighted[:, :2])) < 0.5
    assert np.max(digits_off(thesis.weighted_scores[:, 2:], weighted[:, 2:])) < 1.0
    v = thesis.variance
    assert np.max(digits_off(v["total"][:2], TOTAL[:2])) < 0.5
    assert np.max(digits_off(v["between"][:2], BETWEEN[:2])) < 0.5
    assert np.max(digits_off(v["within"][:2], WITHIN[:2])) < 0.5
    np.testing.assert_allclose(v["total"][:2], [780.4368, 234.8271], atol=5e-5)
    np.testing.assert_allclose(v["between"][:2], [556.0931, 183.3836], atol=5e-5)
    np.testing.assert_allclose(v["within"][:2], [224.3437, 51.44347], atol=5e-6)
    for j in range(5):  # every PC, every row: within one unit of the 4th digit
        assert digits_off(v["total"][j], TOTAL[j]) < 1.0
        assert digits_off(v["between"][j], BETWEEN[j]) < 1.0
        assert digits_off(v["within"][j], WITHIN[j]) < 1.0
    np.testing.assert_allclose(v["total"], v["between"] + v["within"], rtol=1e-12)
    assert thesis.group_names == ("gifu", "syamo", "satsuma", "kosyamo", "wl")
    assert v["group_sizes"].tolist() == [5, 5, 5, 4, 5]
    for g, name in enumerate(thesis.group_names):
        assert np.max(digits_off(v["group_sums_of_squares"][g, :2], GROUP_SS[name][:2])) < 0.5
        assert np.max(digits_off(v["group_means"][g, :2], GROUP_MEANS[name][:2])) < 0.5
        assert np.max(digits_off(v["group_sums_of_squares"][g], GROUP_SS[name])) < 1.0
    # SPEC 2.6's spot values.
    assert thesis.weighted_scores[0, 0] == pytest.approx(-11.7506, abs=5e-5)
    assert v["group_sums_of_squares"][0, 0] == pytest.approx(491.2879, abs=5e-5)
    # A published table has no eigenvalues; the proportions' running sum is kept.
    assert thesis.eigenvalues is None and thesis.components is None
    np.testing.assert_allclose(thesis.cumulative[-1], 82.7353, atol=5e-5)  # Table 3.2


def separated(rng, n_groups=3, per=4, m=30, spread=4.0):
    centres = rng.normal(size=(n_groups, m)) * spread
    x = np.repeat(centres, per, axis=0) + rng.normal(size=(n_groups * per, m))
    groups = [f"g{i // per}" for i in range(n_groups * per)]
    return [f"s{i:02d}" for i in range(n_groups * per)], x, groups


def true_clade_nodes(result):
    members = result.tree.clade_members()
    out = []
    for g in result.group_names:
        want = np.array([x == g for x in result.groups])
        out.append(int(np.flatnonzero((members == want).all(axis=1))[0]))
    return out


def test_features_separated_groups_all_agreement_measures():
    names, x, groups = separated(np.random.default_rng(12))
    with_support = replace(OPTIONS, n_components=3, bootstrap_replicates=100)
    r = cluster_features(names, x, groups=groups, options=with_support)
    xc = x - x.mean(0)
    values = np.linalg.eigvalsh(xc.T @ xc)[::-1]
    np.testing.assert_allclose(r.eigenvalues, values[:12], rtol=1e-9, atol=1e-9 * values[0])
    np.testing.assert_allclose(r.proportions, 100 * values[:12] / values.sum(), rtol=1e-9,
                               atol=1e-12)
    assert r.ari == 1.0 and r.loo_accuracy == 1.0
    assert np.all(r.tree.support[true_clade_nodes(r)] == 1.0)
    # Clades mixing groups are rarely recovered.
    others = [v for v in r.tree.internal if v != r.tree.root and v not in true_clade_nodes(r)]
    assert np.mean(r.tree.support[others]) < 0.6
    np.testing.assert_allclose(r.weighted_scores, r.scores * r.proportions[:3], rtol=1e-12)
    # The LAPACK eigen-solver in the replicates draws the same columns: the same trees.
    fast = cluster_features(names, x, groups=groups,
                            options=replace(with_support, bootstrap_solver="lapack"))
    np.testing.assert_array_equal(fast.tree.support, r.tree.support)
    for method in ("upgma", "ward", "nj"):
        other = cluster_features(names, x, groups=groups,
                                 options=replace(OPTIONS, n_components=3, linkage=method))
        assert other.ari == 1.0, method


def test_distances_input_upgma_and_nj():
    rng = np.random.default_rng(13)
    a = rng.uniform(1.0, 3.0, size=(12, 12))
    d = np.triu(a, 1) + np.triu(a, 1).T
    names = [f"t{i}" for i in range(12)]
    groups = ["a"] * 6 + ["b"] * 6
    r = cluster_features(names, distances=d, groups=groups,
                         options=replace(OPTIONS, linkage="upgma", bootstrap_replicates=10))
    assert r.variance is None and r.scores is None and r.bootstrap_replicates == 0
    bio = phylo().read(StringIO(newick(r.tree)), "newick")
    coph = squareform(sch.cophenet(sch.linkage(squareform(d), "average")))
    assert bio.distance("t0", "t7") == pytest.approx(2 * coph[0, 7], rel=1e-9)
    assert r.loo_accuracy == np.mean([groups[np.argmin(np.where(np.eye(12, dtype=bool),
                                                                np.inf, d)[i])] == groups[i]
                                      for i in range(12)])
    nj = cluster_features(names, distances=d, groups=groups,
                          options=replace(OPTIONS, linkage="nj"))
    assert not nj.tree.rooted and nj.tree.n_leaves == 12


def test_outputs_and_files_end_to_end(tmp_path):
    names, x, groups = separated(np.random.default_rng(14))
    with open(tmp_path / "features.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["name"] + [f"h{j}" for j in range(x.shape[1])])
        w.writerows([[s, *(repr(float(v)) for v in row)] for s, row in zip(names, x)])
    with open(tmp_path / "groups.csv", "w", newline="") as fh:
        fh.write("name,group\n" + "".join(f"{s},{g}\n" for s, g in zip(names, groups)))
    out = tmp_path / "out"
    result, paths = cluster_files(out, features_csv=tmp_path / "features.csv",
                                  groups_csv=tmp_path / "groups.csv", title="test",
                                  options=replace(OPTIONS, n_components=3,
                                                  bootstrap_replicates=100))
    expected = {"pca.csv", "loadings.csv", "scores.csv", "weighted_scores.csv", "variance.csv",
                "distances.csv", "agreement.csv", "clusters.csv", "tree.nwk", "dendrogram.png",
                "eigenvectors.png", "scatter.png"}
    assert {p.name for p in paths} == expected
    assert all((out / f).stat().st_size > 0 for f in expected)

    def rows(name):
        with open(out / name, newline="") as fh:
            return list(csv.reader(fh))

    assert rows("pca.csv")[0] == ["component", "eigenvalue", "proportion", "cumulative"]
    assert float(rows("pca.csv")[1][2]) == pytest.approx(result.proportions[0])
    scores = rows("scores.csv")
    assert scores[0] == ["name", "group", "PC1", "PC2", "PC3"]
    assert [r[0] for r in scores[1:]] == names
    np.testing.assert_allclose(np.array(scores[1:])[:, 2:].astype(float), result.scores)
    variance = rows("variance.csv")
    assert variance[0] == ["quantity", "group", "PC1", "PC2", "PC3"]
    assert [r[0] for r in variance[1:4]] == ["total", "between", "within"]
    assert ("sum_of_squares", "g1") in {(r[0], r[1]) for r in variance}
    assert dict(r for r in rows("agreement.csv")[1:])["adjusted_rand_index"] == "1.0"
    bio = phylo().read(out / "tree.nwk", "newick")
    assert sorted(c.name for c in bio.get_terminals()) == names
    members = result.tree.clade_members()
    support = {frozenset(np.array(names)[members[v]]): 100 * result.tree.support[v]
               for v in result.tree.internal if v != result.tree.root}
    for clade in bio.get_nonterminals():
        leaves = frozenset(c.name for c in clade.get_terminals())
        if leaves in support:
            assert clade.confidence == pytest.approx(support[leaves], abs=0.05)
    # scores.csv reads back (its group column skipped) as a --scores table.
    s_names, columns, s = read_table_csv(out / "scores.csv")
    assert s_names == names and columns == ["PC1", "PC2", "PC3"]
    d_names, d = read_distances_csv(out / "distances.csv")
    np.testing.assert_allclose(d, result.distances)
    again = write_cluster_outputs(result, tmp_path / "again", figures=False)
    assert "dendrogram.png" not in {p.name for p in again}


def write(path, text):
    path.write_text(text)
    return path


def test_reader_errors_name_file_line_and_column(tmp_path):
    with pytest.raises(TableError, match="'name' column"):
        read_table_csv(write(tmp_path / "a.csv", "id,h1\nx,1\n"))
    with pytest.raises(TableError, match=r"b\.csv:3: column 'h2' of 'y': 'abc' is not a number"):
        read_table_csv(write(tmp_path / "b.csv", "name,h1,h2\nx,1,2\ny,3,abc\n"))
    with pytest.raises(TableError, match=r"c\.csv:3: .*already on line 2"):
        read_table_csv(write(tmp_path / "c.csv", "name,h1\nx,1\nx,2\n"))
    with pytest.raises(TableError, match=r"d\.csv:2: 1 cells for 2 columns"):
        read_table_csv(write(tmp_path / "d.csv", "name,h1\nx\n"))
    with pytest.raises(TableError, match="not finite"):
        read_table_csv(write(tmp_path / "e.csv", "name,h1\nx,nan\n"))
    with pytest.raises(TableError, match="empty"):
        read_table_csv(write(tmp_path / "f.csv", ""))
    with pytest.raises(TableError, match="not found"):
        read_table_csv(tmp_path / "missing.csv")
    with pytest.raises(TableError, match="2 specimen.*no group: b, c"):
        groups_for(["a", "b", "c"], {"a": "g"}, "groups.csv")
    with pytest.raises(CohortError, match="'name' and 'group'"):
        cluster_files(tmp_path / "o", features_csv=write(tmp_path / "g.csv", "name,h1\nx,1\n"),
                      groups_csv=write(tmp_path / "grp.csv", "name,breed\nx,a\n"),
                      options=OPTIONS)
    with pytest.raises(TableError, match="row order"):
        read_distances_csv(write(tmp_path / "h.csv", "name,b,a\na,0,1\nb,1,0\n"))
    assert parse_proportions("35.8589, 24.0289").tolist() == [35.8589, 24.0289]
    with pytest.raises(TableError, match="comma-separated"):
        parse_proportions("35.8;24")


def test_option_errors_are_fowljax_errors():
    names, x, groups = separated(np.random.default_rng(15))
    with pytest.raises(TableError, match="n_components = 13 must be in 1..12"):
        cluster_features(names, x, options=replace(OPTIONS, n_components=13))
    with pytest.raises(TableError, match="linkage must be one of"):
        cluster_features(names, x, options=replace(OPTIONS, linkage="single"))
    with pytest.raises(TableError, match="exactly one"):
        cluster_features(names, x, scores=x, proportions=[1.0] * 30, options=OPTIONS)
    with pytest.raises(TableError, match="symmetric"):
        cluster_features(names, distances=np.triu(np.ones((12, 12)), 1), options=OPTIONS)
    assert issubclass(TableError, FowljaxError)


def test_loadings_are_the_principal_axes_of_the_centred_features(tmp_path):
    """``loadings.csv``: one row per feature, the components' unit eigenvectors, equal (up
    to sign) to numpy's right singular vectors of the centred table."""
    rng = np.random.default_rng(4)
    x = rng.normal(size=(12, 6)) * np.array([5.0, 3.0, 2.0, 1.0, 0.5, 0.2])
    names = [f"s{i}" for i in range(12)]
    r = cluster_features(names, x, feature_names=[f"h{j}" for j in range(6)],
                         options=replace(OPTIONS, n_components=3, jacobi_tolerance=1e-14,
                                         jacobi_max_steps=60))
    write_cluster_outputs(r, tmp_path, figures=False)
    with open(tmp_path / "loadings.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert [row["feature"] for row in rows] == [f"h{j}" for j in range(6)]
    loadings = np.array([[float(row[f"PC{k + 1}"]) for k in range(3)] for row in rows])
    vt = np.linalg.svd(x - x.mean(axis=0), full_matrices=False)[2][:3].T
    np.testing.assert_allclose(np.abs(loadings.T @ vt), np.eye(3), atol=1e-9)
