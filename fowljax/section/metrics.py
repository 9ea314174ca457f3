"""How well a grouping of specimens agrees with known groups (thesis 3.2, 4.8.2: whether
the trees put the breeds together): the adjusted Rand index of two partitions and the
leave-one-out nearest-neighbour accuracy of distances."""

from __future__ import annotations

import numpy as np

__all__ = ["adjusted_rand_index", "nearest_neighbour_accuracy"]


def _labels(x, what: str) -> np.ndarray:
    x = np.asarray(list(x), dtype=object)
    if x.ndim != 1:
        raise ValueError(f"{what} must be a 1-D sequence of labels")
    return np.unique(x.astype(str), return_inverse=True)[1]


def adjusted_rand_index(a, b) -> float:
    """Adjusted Rand index (Hubert & Arabie 1985) of two partitions given as label sequences:
    (sum_ij C(n_ij, 2) - E) / ((sum_i C(a_i, 2) + sum_j C(b_j, 2)) / 2 - E), with
    E = sum_i C(a_i, 2) sum_j C(b_j, 2) / C(n, 2); 1.0 when the denominator is 0 (both
    partitions trivial and equal), as scikit-learn."""
    la, lb = _labels(a, "a"), _labels(b, "b")
    if len(la) != len(lb):
        raise ValueError(f"partitions differ in length: {len(la)} and {len(lb)}")
    n = len(la)
    table = np.zeros((la.max() + 1 if n else 0, lb.max() + 1 if n else 0), dtype=np.int64)
    np.add.at(table, (la, lb), 1)

    def pairs(c):
        c = np.asarray(c, dtype=np.float64)
        return float(np.sum(c * (c - 1.0) / 2.0))

    index, sa, sb = pairs(table), pairs(table.sum(1)), pairs(table.sum(0))
    expected = sa * sb / (n * (n - 1) / 2.0) if n > 1 else 0.0
    maximum = (sa + sb) / 2.0
    if maximum == expected:
        return 1.0
    return (index - expected) / (maximum - expected)


def nearest_neighbour_accuracy(groups, *, points=None, distances=None) -> float:
    """Leave-one-out nearest-neighbour accuracy: the fraction of specimens whose nearest
    other specimen (Euclidean distance between rows of ``points``, or ``distances``; ties to
    the lower index) is in the same group."""
    labels = _labels(groups, "groups")
    if (points is None) == (distances is None):
        raise ValueError("give exactly one of points or distances")
    if points is not None:
        p = np.asarray(points, dtype=np.float64)
        d = np.sqrt(np.maximum(((p[:, None, :] - p[None, :, :]) ** 2).sum(-1), 0.0))
    else:
        d = np.array(distances, dtype=np.float64)
    n = len(labels)
    if d.shape != (n, n) or n < 2:
        raise ValueError(f"need an ({n}, {n}) distance matrix with n >= 2, got {d.shape}")
    d[np.arange(n), np.arange(n)] = np.inf
    return float(np.mean(labels[np.argmin(d, axis=1)] == labels))
