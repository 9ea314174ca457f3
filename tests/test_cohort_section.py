"""The targets on the built-in cohort (thesis 3.2): the curvature features put every
breed in its own cluster, and PC1 of the heights measures specimen size.

The reference is independent of the code under test: the known breed of every phantom, its
size factor from the phantom sampling (``metadata["size"]``), and the thesis's PCA and
centroid clustering redone with numpy and scipy."""


import numpy as np
import pytest
import scipy.cluster.hierarchy
from helpers import adjusted_rand_index


from fowljax.cluster import cluster_features, cluster_options
from fowljax.config import load_settings

SETTINGS = load_settings().section


def thesis_pca(x, n_pcs=5):
    """Thesis 3.1.5: scores on the scatter matrix's eigenvectors (numpy), proportions in %,
    weighted scores = proportion x score."""
    xc = x - x.mean(0)
    w, u = np.linalg.eigh(xc.T @ xc)
    w, u = w[::-1], u[:, ::-1]
    scores = xc @ u[:, :n_pcs]
    return scores, scores * (100.0 * w[:n_pcs] / w.sum())


@pytest.fixture(scope="module")
def features(builtin, builtin_profiles):
    """Heights and curvatures of the 24 built-in skulls (each in its random pose)."""
    results = builtin_profiles
    assert all(r.ok for r in results), [r.reason for r in results if not r.ok]
    return {
        "names": [s.name for s in builtin],
        "groups": [s.group for s in builtin],
        "size": np.array([s.metadata["size"] for s in builtin]),
        "line": np.array([r.profile.line_length for r in results]),
        "heights": np.stack([r.heights for r in results]),
        "curvatures": np.stack([r.curvatures for r in results]),
    }


@pytest.mark.slow
def test_curvatures_put_every_breed_in_its_own_cluster(features):
    groups = features["groups"]
    k = len(set(groups))
    assert k == 5
    # The thesis's settings (5 PCs, weighted scores, centroid linkage), numpy + scipy.
    _, weighted = thesis_pca(features["curvatures"], SETTINGS.n_components)
    labels = scipy.cluster.hierarchy.fcluster(
        scipy.cluster.hierarchy.linkage(weighted, "centroid"), k, "maxclust")
    assert adjusted_rand_index(labels, groups) == pytest.approx(1.0)
    # ... and the pipeline's own clustering (fowljax.cluster, as `fowljax run` calls it).
    options = {**cluster_options(SETTINGS), "bootstrap_replicates": 0}
    result = cluster_features(features["names"], features["curvatures"], groups=groups,
                              **options)
    assert result.linkage == "centroid" and result.n_components == 5
    assert adjusted_rand_index(result.cut_labels, groups) == pytest.approx(1.0)
    assert result.ari == pytest.approx(1.0)
    assert result.loo_accuracy == pytest.approx(1.0)


@pytest.mark.slow
def test_pc1_of_the_heights_measures_specimen_size(features):
    scores, _ = thesis_pca(features["heights"])
    r_size = np.corrcoef(scores[:, 0], features["size"])[0, 1]
    r_line = np.corrcoef(scores[:, 0], features["line"])[0, 1]
    assert abs(r_size) > 0.9, r_size
    # The same holds for a size read off the profile itself (the horizontal line's length).
    assert abs(r_line) > 0.9, r_line
    # The heights are not size-free: the breeds' size differences are what PC1 sees, so
    # the heights do not separate the breeds as the curvatures do (thesis 3.2).
    _, weighted = thesis_pca(features["heights"])
    labels = scipy.cluster.hierarchy.fcluster(
        scipy.cluster.hierarchy.linkage(weighted, "centroid"), 5, "maxclust")
    assert adjusted_rand_index(labels, features["groups"]) < 0.9
