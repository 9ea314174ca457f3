"""Agglomerative linkage, neighbour joining and bootstrap clades against scipy, Bio.Phylo and
closed forms (thesis 3.1.6; SPEC 2.6)."""

from io import StringIO

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.cluster.hierarchy as sch
from scipy.spatial.distance import squareform

from fowljax.core.results import RESULTS
from fowljax.core.linkage import (bootstrap_support, clade_words,
                                  euclidean_distances, linkage, linkage_points,
                                  neighbour_joining)

SCIPY = {"centroid": "centroid", "upgma": "average", "ward": "ward"}


def scipy_clades(z, n):
    """{frozenset(leaves): height} of a scipy linkage matrix."""
    sets = {i: frozenset([i]) for i in range(n)}
    out = {}
    for t, (a, b, h, _) in enumerate(z):
        sets[n + t] = sets[int(a)] | sets[int(b)]
        out[sets[n + t]] = h
    return out


def our_clades(sol):
    return {frozenset(np.flatnonzero(m).tolist()): float(h)
            for m, h in zip(np.asarray(sol.members), np.asarray(sol.heights))}


@pytest.mark.parametrize("method", ["centroid", "upgma", "ward"])
def test_linkage_matches_scipy_on_random_points(method):
    rng = np.random.default_rng(3)
    for n, d in [(12, 5), (12, 2)]:  # one shape: one compilation per method
        x = rng.normal(size=(n, d))
        sol = linkage_points(x, method)
        ref = scipy_clades(sch.linkage(x, SCIPY[method]), n)
        ours = our_clades(sol)
        assert ours.keys() == ref.keys()
        assert max(abs(ours[c] - ref[c]) for c in ref) < 1e-12
        assert int(sol.result) == RESULTS.successful
        assert np.array_equal(np.asarray(sol.sizes), [len(c) for c in our_clades(sol)])
        # scipy's ids: merge t makes n + t; each pair smaller id first and already made.
        merges = np.asarray(sol.merges)
        assert np.all(merges[:, 0] < merges[:, 1])
        assert np.all(merges < n + np.arange(n - 1)[:, None])


def test_upgma_takes_any_dissimilarity_like_scipy():
    rng = np.random.default_rng(4)
    a = rng.uniform(1.0, 2.0, size=(12, 12))
    d = np.triu(a, 1) + np.triu(a, 1).T  # symmetric, not Euclidean
    ours = our_clades(linkage(jnp.asarray(d), "upgma"))
    ref = scipy_clades(sch.linkage(squareform(d), "average"), 12)
    assert ours.keys() == ref.keys()
    assert max(abs(ours[c] - ref[c]) for c in ref) < 1e-12


def test_centroid_inversion_closed_form():
    # d(0,1) = 1 < d(0,2) = d(1,2) = sqrt(0.25 + 0.81); the barycentre (0.5, 0) of {0, 1} is
    # 0.9 from point 2: the second merge (0.9) is lower than the first (1.0).
    x = np.array([[0.0, 0.0], [1.0, 0.0], [0.5, 0.9]])
    sol = linkage_points(x, "centroid")
    np.testing.assert_allclose(np.asarray(sol.heights), [1.0, 0.9], atol=1e-14)
    assert np.asarray(sol.inversions).tolist() == [False, True]
    assert np.asarray(sol.merges).tolist() == [[0, 1], [2, 3]]
    # UPGMA has no inversions: the average of the two distances is 1.0296.
    up = linkage_points(x, "upgma")
    np.testing.assert_allclose(np.asarray(up.heights), [1.0, np.sqrt(1.06)], atol=1e-14)
    assert not np.any(np.asarray(up.inversions))


def test_inversions_flag_every_merge_below_an_earlier_one():
    x = np.random.default_rng(1).normal(size=(12, 3))
    sol = linkage_points(x, "centroid")
    h = np.asarray(sol.heights)
    expected = [bool(h[t] < h[:t].max() - 1e-12) if t else False for t in range(len(h))]
    assert np.asarray(sol.inversions).tolist() == expected
    assert sum(expected) > 0  # this data has one


def test_linkage_vmaps_and_flags_nonfinite():
    rng = np.random.default_rng(5)
    batch = rng.normal(size=(3, 12, 3))
    sols = jax.vmap(lambda p: linkage_points(p, "upgma"))(jnp.asarray(batch))
    for b in range(3):
        one = linkage_points(batch[b], "upgma")
        np.testing.assert_allclose(np.asarray(sols.heights[b]), np.asarray(one.heights),
                                   rtol=1e-13)
        assert np.array_equal(np.asarray(sols.members[b]), np.asarray(one.members))
    d = np.array(euclidean_distances(jnp.asarray(batch[0])))
    d[2, 5] = d[5, 2] = np.nan
    assert int(linkage(jnp.asarray(d), "upgma").result) == RESULTS.nonfinite
    with pytest.raises(ValueError, match="method"):
        linkage(jnp.asarray(d), "single")
    with pytest.raises(ValueError, match="square"):
        linkage(jnp.zeros((3, 4)), "upgma")


# Wikipedia "Neighbor joining" example (Saitou & Nei): the additive tree has branch lengths
# a = 2, b = 3, c = 4, d = 2, e = 1 and internal edges 3 (ab | cde) and 2 (abc | de).
WIKI = np.array([[0, 5, 9, 9, 8], [5, 0, 10, 10, 9], [9, 10, 0, 8, 7],
                 [9, 10, 8, 0, 3], [8, 9, 7, 3, 0]], dtype=float)


def nj_path_distances(sol, n):
    """Leaf-to-leaf path lengths of an NJ solution (a plain graph walk, for checking)."""
    edges = {}
    for t, (pair, ls) in enumerate(zip(np.asarray(sol.joins), np.asarray(sol.lengths))):
        for c, w in zip(pair, ls):
            edges.setdefault(int(c), {})[n + t] = w
            edges.setdefault(n + t, {})[int(c)] = w
    a, b = (int(v) for v in np.asarray(sol.final))
    edges.setdefault(a, {})[b] = edges.setdefault(b, {})[a] = float(sol.final_length)
    out = np.zeros((n, n))
    for s in range(n):
        dist, stack = {s: 0.0}, [s]
        while stack:
            v = stack.pop()
            for u, w in edges[v].items():
                if u not in dist:
                    dist[u] = dist[v] + w
                    stack.append(u)
        out[s] = [dist[j] for j in range(n)]
    return out


def test_nj_wikipedia_example():
    sol = neighbour_joining(jnp.asarray(WIKI))
    assert int(sol.result) == RESULTS.successful
    # First join a, b with lengths 2 and 3 (Q(a, b) = -50 is the minimum).
    assert np.asarray(sol.joins)[0].tolist() == [0, 1]
    np.testing.assert_allclose(np.asarray(sol.lengths)[0], [2.0, 3.0], atol=1e-12)
    leaves = {}
    for pair, ls in zip(np.asarray(sol.joins), np.asarray(sol.lengths)):
        for c, w in zip(pair, ls):
            if c < 5:
                leaves[int(c)] = w
    for c in np.asarray(sol.final):
        if c < 5:
            leaves[int(c)] = float(sol.final_length)
    np.testing.assert_allclose([leaves[i] for i in range(5)], [2, 3, 4, 2, 1], atol=1e-12)
    # Additive data: the tree reproduces every distance.
    np.testing.assert_allclose(nj_path_distances(sol, 5), WIKI, atol=1e-12)


def test_nj_matches_biopython_on_random_distances():
    Phylo = pytest.importorskip("Bio.Phylo")
    from Bio.Phylo.TreeConstruction import DistanceMatrix, DistanceTreeConstructor

    rng = np.random.default_rng(6)
    n = 9
    x = rng.normal(size=(n, 4))
    d = np.asarray(euclidean_distances(jnp.asarray(x)))
    names = [f"t{i}" for i in range(n)]
    lower = [[float(d[i, j]) for j in range(i + 1)] for i in range(n)]
    bio = DistanceTreeConstructor().nj(DistanceMatrix(names, lower))
    handle = StringIO()
    Phylo.write(bio, handle, "newick")
    bio = Phylo.read(StringIO(handle.getvalue()), "newick")
    ref = np.array([[bio.distance(a, b) if a != b else 0.0 for b in names] for a in names])
    ours = nj_path_distances(neighbour_joining(jnp.asarray(d)), n)
    np.testing.assert_allclose(ours, ref, atol=1e-10)


def test_clade_words_pack_and_canonicalise_splits():
    members = jnp.asarray([[1, 1, 0, 0, 0], [0, 0, 1, 1, 1], [0, 1, 1, 0, 0]], dtype=bool)
    words = np.asarray(clade_words(members))
    assert words[:, 0].tolist() == [0b11, 0b11100, 0b110]
    unrooted = np.asarray(clade_words(members, unrooted=True))
    assert unrooted[0, 0] == unrooted[1, 0] == 0b11100  # {0,1} and {2,3,4}: one split
    # 40 leaves need two words; leaf 35 lands in bit 3 of word 1.
    big = np.zeros((1, 40), bool)
    big[0, [0, 35]] = True
    assert np.asarray(clade_words(jnp.asarray(big))).tolist() == [[1, 8]]


def test_bootstrap_support_high_for_true_clades_low_for_noise():
    rng = np.random.default_rng(7)
    n_groups, per, m = 3, 4, 40
    centres = rng.normal(size=(n_groups, m)) * 4.0
    x = np.repeat(centres, per, axis=0) + rng.normal(size=(n_groups * per, m))

    def tree_fn(data):
        return linkage_points(data, "upgma").members

    key = jax.random.PRNGKey(0)
    run = jax.jit(lambda d, k, ref: bootstrap_support(d, k, tree_fn, ref, n_replicates=200,
                                                      batch_size=64))
    true = np.zeros((n_groups, n_groups * per), bool)
    for g in range(n_groups):
        true[g, g * per:(g + 1) * per] = True
    support = np.asarray(run(jnp.asarray(x), key, clade_words(jnp.asarray(true))))
    assert np.all(support == 1.0)

    noise = rng.normal(size=(12, m))
    support = np.asarray(run(jnp.asarray(noise), key,
                             clade_words(tree_fn(jnp.asarray(noise)))))
    assert support[-1] == 1.0  # the root: every leaf
    assert np.mean(support[:-1]) < 0.5


def test_bootstrap_support_counts_each_replicate_once_whatever_the_batch():
    """Against a loop over the replicates (the same keys, columns drawn the same way, leaf
    sets compared as Python sets), with a batch size that leaves a padded last batch."""
    rng = np.random.default_rng(3)
    x = rng.normal(size=(9, 12))
    key, n = jax.random.PRNGKey(5), 30

    def tree_fn(data):
        return linkage_points(data, "centroid").members

    reference = np.asarray(tree_fn(jnp.asarray(x)))
    clades = [frozenset(np.flatnonzero(r)) for r in reference]
    count = np.zeros(len(clades))
    for k in jax.random.split(key, n):
        cols = np.asarray(jax.random.randint(k, (12,), 0, 12))
        tree = {frozenset(np.flatnonzero(r)) for r in np.asarray(tree_fn(jnp.asarray(x[:, cols])))}
        count += [c in tree for c in clades]
    for batch in (None, 7, 30):
        support = bootstrap_support(jnp.asarray(x), key, tree_fn,
                                    clade_words(jnp.asarray(reference)), n_replicates=n,
                                    batch_size=batch)
        np.testing.assert_allclose(np.asarray(support), count / n, err_msg=str(batch))
    assert 0 < count[:-1].min() < n  # the check has clades of partial support
