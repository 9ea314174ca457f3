"""Trees on the host: Newick (read back by Bio.Phylo), cutting, agreement measures and the
dendrogram, against scipy, Bio.Phylo and hand-computed values."""

from io import StringIO

import jax.numpy as jnp
import numpy as np
import pytest
import scipy.cluster.hierarchy as sch

from fowljax.core.linkage import linkage_points, neighbour_joining
from fowljax.section.metrics import adjusted_rand_index, nearest_neighbour_accuracy
from fowljax.section.trees import (cut_tree, figure_png, newick, newick_name, plot_dendrogram,
                                   tree_from_linkage, tree_from_nj, with_support)



def phylo():
    """Bio.Phylo (biopython is a test-only dependency; tests that read Newick skip without)."""
    return pytest.importorskip("Bio.Phylo")

NAMES = ["gifu #1", "syamo(2)", "o'brien", "wl_3", "satsuma, 4", "ko:syamo", "a;b", "plain",
         "x y", "[z]", "q7", "last"]


@pytest.fixture(scope="module")
def points():
    return np.random.default_rng(8).normal(size=(12, 4))


@pytest.fixture(scope="module")
def upgma_tree(points):
    sol = linkage_points(points, "upgma")
    return tree_from_linkage(NAMES, np.asarray(sol.merges), np.asarray(sol.heights),
                             np.asarray(sol.inversions))


def parse(text):
    return phylo().read(StringIO(text), "newick")


def test_newick_names_and_supports_round_trip_through_biopython(upgma_tree):
    support = np.full(upgma_tree.n_nodes, np.nan)
    internal = [v for v in upgma_tree.internal if v != upgma_tree.root]
    support[internal] = np.linspace(0.05, 1.0, len(internal))
    tree = with_support(upgma_tree, support)
    bio = parse(newick(tree))
    assert sorted(c.name for c in bio.get_terminals()) == sorted(NAMES)
    members = tree.clade_members()
    by_leaves = {frozenset(np.array(NAMES)[members[v]]): 100 * support[v] for v in internal}
    seen = 0
    for clade in bio.get_nonterminals():
        leaves = frozenset(c.name for c in clade.get_terminals())
        if leaves in by_leaves:
            assert clade.confidence == pytest.approx(by_leaves[leaves], abs=0.05)
            seen += 1
    assert seen == len(internal)


def test_newick_lengths_give_the_cophenetic_distances(points, upgma_tree):
    # UPGMA is ultrametric: path length between two leaves = 2 x their merge height.
    bio = parse(newick(upgma_tree))
    coph = sch.cophenet(sch.linkage(points, "average"))
    from scipy.spatial.distance import squareform

    coph = squareform(coph)
    for i in range(12):
        for j in range(i + 1, 12):
            assert bio.distance(NAMES[i], NAMES[j]) == pytest.approx(2 * coph[i, j], rel=1e-9)


def test_newick_quoting_rules():
    assert newick_name("gifu01") == "gifu01"
    assert newick_name("G.FortisA") == "G.FortisA"
    assert newick_name("gifu #1") == "'gifu #1'"
    assert newick_name("o'brien") == "'o''brien'"
    assert newick_name("a(b)") == "'a(b)'"


def test_cut_tree_matches_scipy_for_every_k(points, upgma_tree):
    ref = sch.cut_tree(sch.linkage(points, "average"))
    for k in range(1, 13):
        ours = cut_tree(upgma_tree, k)
        assert len(set(ours)) == k
        assert adjusted_rand_index(ours, ref[:, 12 - k]) == 1.0
    with pytest.raises(ValueError, match="k must be"):
        cut_tree(upgma_tree, 13)


def test_adjusted_rand_index_known_values():
    # scikit-learn's documented examples.
    assert adjusted_rand_index([0, 0, 1, 1], [0, 0, 1, 1]) == 1.0
    assert adjusted_rand_index([0, 0, 1, 1], [1, 1, 0, 0]) == 1.0
    assert adjusted_rand_index([0, 0, 1, 2], [0, 0, 1, 1]) == pytest.approx(4 / 7)
    assert adjusted_rand_index([0, 0, 1, 1], [0, 0, 1, 2]) == pytest.approx(4 / 7)
    assert adjusted_rand_index([0, 0, 0, 0], [0, 1, 2, 3]) == 0.0
    assert adjusted_rand_index([0, 0, 1, 1], [0, 1, 0, 1]) == pytest.approx(-0.5)
    # Hand contingency table [[2, 1, 0], [0, 1, 2]]: index 2, row pairs 6, column pairs 3,
    # C(6, 2) = 15, expected 6 x 3 / 15 = 1.2, max 4.5 -> (2 - 1.2) / (4.5 - 1.2).
    assert adjusted_rand_index(list("aaabbb"), [0, 0, 1, 1, 2, 2]) == pytest.approx(0.8 / 3.3)
    assert adjusted_rand_index(["x"] * 5, ["y"] * 5) == 1.0
    with pytest.raises(ValueError, match="length"):
        adjusted_rand_index([0, 1], [0, 1, 2])


def test_nearest_neighbour_accuracy_hand_example():
    pts = np.array([[0.0], [0.1], [1.0], [1.2], [5.0], [1.05]])
    groups = ["a", "a", "b", "b", "c", "a"]
    # Nearest: 0->1 a ok, 1->0 ok, 2->5 (a) wrong, 3->5 wrong, 4->3 (b) wrong, 5->2 (b) wrong.
    assert nearest_neighbour_accuracy(groups, points=pts) == pytest.approx(2 / 6)
    d = np.abs(pts - pts.T)
    assert nearest_neighbour_accuracy(groups, distances=d) == pytest.approx(2 / 6)
    with pytest.raises(ValueError, match="exactly one"):
        nearest_neighbour_accuracy(groups)


WIKI = np.array([[0, 5, 9, 9, 8], [5, 0, 10, 10, 9], [9, 10, 0, 8, 7],
                 [9, 10, 8, 0, 3], [8, 9, 7, 3, 0]], dtype=float)


def test_nj_tree_midpoint_rooted_keeps_path_lengths():
    sol = neighbour_joining(jnp.asarray(WIKI))
    tree = tree_from_nj(list("abcde"), np.asarray(sol.joins), np.asarray(sol.lengths),
                        np.asarray(sol.final), float(sol.final_length))
    assert not tree.rooted
    bio = parse(newick(tree))
    for i, a in enumerate("abcde"):
        for j, b in enumerate("abcde"):
            if i != j:
                assert bio.distance(a, b) == pytest.approx(WIKI[i, j], abs=1e-12)
    # The longest path (b to c, 10) has its midpoint at the root: both ends 5 away.
    root = bio.root
    assert bio.distance(root, "b") == pytest.approx(5.0)
    assert bio.distance(root, "c") == pytest.approx(5.0)
    # Splits of the Wikipedia tree: ab | cde and abc | de.
    members = tree.clade_members()
    splits = {frozenset(np.flatnonzero(m if not m[0] else ~m)) for m in members[5:]}
    assert {frozenset({2, 3, 4}), frozenset({3, 4})} <= splits
    assert len(set(cut_tree(tree, 2)[[0, 1]])) == 1


def test_dendrogram_png_with_groups_supports_and_inversions():
    x = np.random.default_rng(1).normal(size=(12, 3))  # centroid linkage: one inversion
    sol = linkage_points(x, "centroid")
    tree = tree_from_linkage(NAMES, np.asarray(sol.merges), np.asarray(sol.heights),
                             np.asarray(sol.inversions))
    assert len(tree.inversions) == 1
    tree = with_support(tree, np.where(np.arange(tree.n_nodes) >= 12, 0.5, np.nan))
    fig = plot_dendrogram(tree, groups=["g1"] * 6 + ["g2"] * 6, title="test")
    labels = [t.get_text() for t in fig.axes[0].get_yticklabels()]
    assert sorted(labels) == sorted(NAMES)
    assert labels[::-1] == [NAMES[v] for v in tree.leaf_order()]
    png = figure_png(fig)
    assert png[:8] == b"\x89PNG\r\n\x1a\n"


def test_star_tree_rooted_on_a_node_and_cut_through_a_multifurcation():
    # Three leaves 1 from a centre: the midpoint of every longest path is the centre node.
    d = 2.0 * (1.0 - np.eye(3))
    sol = neighbour_joining(jnp.asarray(d))
    tree = tree_from_nj(list("abc"), np.asarray(sol.joins), np.asarray(sol.lengths),
                        np.asarray(sol.final), float(sol.final_length))
    assert len(tree.children[tree.root]) == 3
    np.testing.assert_allclose(tree.lengths[:3], 1.0, atol=1e-12)
    labels = cut_tree(tree, 2)
    assert sorted(np.bincount(labels).tolist()) == [1, 2]
    assert cut_tree(tree, 3).tolist() == [0, 1, 2]
    assert newick(tree) == "(a:1,b:1,c:1);"
