"""Trees on the host: build them from the core's merge lists, write Newick, cut them into k
clusters and draw dendrograms (thesis 3.1.6,
Fig. 3.14; SPEC 2.6; bootstrap support beyond the thesis).

A :class:`Tree` has n leaves (nodes 0..n-1, in data order) and internal nodes after them.
Agglomerative trees keep scipy's ids (merge t is node n + t) and their merge heights;
neighbour-joining trees are unrooted and are rooted at the midpoint of their longest
leaf-to-leaf path for display and Newick (``rooted=False`` says the root is not inferred).
"""

from __future__ import annotations

import dataclasses
import io
import math
import re
from collections.abc import Sequence

import numpy as np

__all__ = ["Tree", "tree_from_linkage", "tree_from_nj", "with_support", "newick",
           "newick_name", "cut_tree", "plot_dendrogram", "figure_png"]


@dataclasses.dataclass(frozen=True, eq=False)
class Tree:
    """A tree over ``names`` (leaves 0..n-1). Per node: ``children`` (leaves: ()),
    ``lengths`` branch length to the parent (root: 0), ``heights`` (leaves of an
    agglomerative tree at 0, node = merge height; NJ: longest root-to-leaf depth minus the
    node's depth), ``support`` clade support in [0, 1] (NaN: none), ``order`` the key by
    which :func:`cut_tree` splits (larger first: merge order, or height). ``inversions``:
    internal nodes lower than an earlier merge (centroid linkage)."""

    names: tuple[str, ...]
    children: tuple[tuple[int, ...], ...]
    lengths: np.ndarray
    heights: np.ndarray
    support: np.ndarray
    root: int
    rooted: bool
    order: np.ndarray
    inversions: tuple[int, ...] = ()

    @property
    def n_leaves(self) -> int:
        return len(self.names)

    @property
    def n_nodes(self) -> int:
        return len(self.children)

    @property
    def internal(self) -> list[int]:
        """Internal nodes in id order."""
        return [v for v in range(self.n_nodes) if self.children[v]]

    def clade_members(self) -> np.ndarray:
        """(n_nodes, n) boolean: the leaves below each node."""
        members = np.zeros((self.n_nodes, self.n_leaves), dtype=bool)
        for v in self._postorder():
            if not self.children[v]:
                members[v, v] = True
            else:
                members[v] = np.any(members[list(self.children[v])], axis=0)
        return members

    def leaf_order(self) -> list[int]:
        """Leaves left to right (children in stored order)."""
        out, stack = [], [self.root]
        while stack:
            v = stack.pop()
            if self.children[v]:
                stack.extend(reversed(self.children[v]))
            else:
                out.append(v)
        return out

    def _postorder(self) -> list[int]:
        out, stack = [], [self.root]
        while stack:
            v = stack.pop()
            out.append(v)
            stack.extend(self.children[v])
        return out[::-1]


def _names(names: Sequence[str], n: int) -> tuple[str, ...]:
    names = tuple(str(s) for s in names)
    if len(names) != n:
        raise ValueError(f"need {n} leaf names, got {len(names)}")
    if len(set(names)) != n:
        raise ValueError("leaf names must be unique")
    return names


def tree_from_linkage(names: Sequence[str], merges, heights, inversions=None) -> Tree:
    """The dendrogram of an agglomerative merge list (scipy ids: merge t makes node n + t).
    Branch lengths are parent height minus child height (negative under an inversion)."""
    merges = np.asarray(merges, dtype=np.int64)
    heights = np.asarray(heights, dtype=np.float64)
    n = len(merges) + 1
    if merges.shape != (n - 1, 2) or heights.shape != (n - 1,):
        raise ValueError(f"merges must be (n-1, 2) and heights (n-1,), got {merges.shape} "
                         f"and {heights.shape}")
    names = _names(names, n)
    children = [()] * n + [tuple(int(c) for c in pair) for pair in merges]
    h = np.concatenate([np.zeros(n), heights])
    lengths = np.zeros(2 * n - 1)
    for t, pair in enumerate(merges):
        for c in pair:
            lengths[c] = h[n + t] - h[c]
    inv = () if inversions is None else tuple(int(n + t) for t in np.flatnonzero(inversions))
    order = np.concatenate([np.full(n, -1.0), np.arange(n - 1, dtype=np.float64)])
    return Tree(names, tuple(children), lengths, h, np.full(2 * n - 1, np.nan), 2 * n - 2,
                True, order, inv)


def tree_from_nj(names: Sequence[str], joins, lengths, final, final_length) -> Tree:
    """The neighbour-joining tree (join t makes node n + t), rooted at the midpoint of its
    longest leaf-to-leaf path (``rooted=False``)."""
    joins = np.asarray(joins, dtype=np.int64).reshape(-1, 2)
    lengths = np.asarray(lengths, dtype=np.float64).reshape(-1, 2)
    n = len(joins) + 2
    names = _names(names, n)
    adjacency: dict[int, dict[int, float]] = {v: {} for v in range(2 * n - 2)}

    def connect(a, b, w):
        adjacency[a][b] = adjacency[b][a] = float(w)

    for t, (pair, ls) in enumerate(zip(joins, lengths)):
        for c, w in zip(pair, ls):
            connect(int(c), n + t, w)
    fa, fb = (int(v) for v in np.asarray(final).reshape(2))
    connect(fa, fb, float(final_length))

    def distances_from(src):
        dist, parent, stack = {src: 0.0}, {src: -1}, [src]
        while stack:
            v = stack.pop()
            for u, w in adjacency[v].items():
                if u not in dist:
                    dist[u], parent[u] = dist[v] + w, v
                    stack.append(u)
        return dist, parent

    # Midpoint: the farthest leaf pair (a, b); walk from a towards b half their distance.
    best = (-math.inf, 0, 1)
    for a in range(n):
        dist, _ = distances_from(a)
        for b in range(a + 1, n):
            if dist[b] > best[0]:
                best = (dist[b], a, b)
    total, a, b = best
    _, parent = distances_from(b)
    path = [a]
    while path[-1] != b:
        path.append(parent[path[-1]])
    half, walked, root = total / 2.0, 0.0, None
    for u, v in zip(path[:-1], path[1:]):
        w = adjacency[u][v]
        if walked + w >= half:
            x = half - walked
            tol = 1e-12 * max(abs(total), 1.0)
            if x <= tol:
                root = u
            elif w - x <= tol:
                root = v
            else:
                root = 2 * n - 2
                adjacency[root] = {}
                del adjacency[u][v], adjacency[v][u]
                connect(u, root, x)
                connect(v, root, w - x)
            break
        walked += w
    if root is None:  # all distances zero
        root = path[0] if n == 1 else n
    # Renumber: leaves keep 0..n-1; internal nodes in DFS order from the root.
    children_of: dict[int, list[int]] = {}
    length_to_parent = {root: 0.0}
    depth = {root: 0.0}
    stack, seen = [root], {root}
    while stack:
        v = stack.pop()
        kids = sorted((u for u in adjacency[v] if u not in seen),
                      key=lambda u: (u >= n, u))
        children_of[v] = kids
        for u in kids:
            seen.add(u)
            length_to_parent[u] = adjacency[v][u]
            depth[u] = depth[v] + adjacency[v][u]
            stack.append(u)
    post, stack = [], [root]
    while stack:
        v = stack.pop()
        post.append(v)
        stack.extend(children_of[v])
    internal = [v for v in post[::-1] if children_of[v]]  # children before parents
    ids = {v: v for v in range(n)}
    ids.update({v: n + i for i, v in enumerate(internal)})
    size = n + len(internal)
    children = [()] * size
    lens, heights = np.zeros(size), np.zeros(size)
    max_depth = max(depth[v] for v in range(n))
    for v, kids in children_of.items():
        children[ids[v]] = tuple(ids[u] for u in kids)
        lens[ids[v]] = length_to_parent[v]
        heights[ids[v]] = max_depth - depth[v]
    return Tree(names, tuple(children), lens, heights, np.full(size, np.nan), ids[root],
                False, heights.copy(), ())


def with_support(tree: Tree, support) -> Tree:
    """A copy of ``tree`` with per-node ``support`` (n_nodes,) in [0, 1], NaN for none."""
    support = np.asarray(support, dtype=np.float64)
    if support.shape != (tree.n_nodes,):
        raise ValueError(f"support must have shape ({tree.n_nodes},), got {support.shape}")
    return dataclasses.replace(tree, support=support)


_PLAIN_NAME = re.compile(r"^[A-Za-z0-9_.\-|/+*&^%$@!?~=]+$")


def newick_name(name: str) -> str:
    """``name`` as a Newick label: bare when safe, else in single quotes (quotes doubled)."""
    if _PLAIN_NAME.match(name):
        return name
    return "'" + name.replace("'", "''") + "'"


def _number(x: float, digits: int) -> str:
    return f"{x:.{digits}g}"


def newick(tree: Tree, *, lengths: bool = True, supports: bool = True, digits: int = 10,
           clamp_negative: bool = True) -> str:
    """The tree in Newick format, ending in ``;``. Internal nodes carry their support in
    percent as the label (``(a:1,b:2)95.3:0.5``; the root has none); branch lengths with
    ``digits`` significant digits, negative ones (inversions, NJ) written as 0 when
    ``clamp_negative``."""
    parts: dict[int, str] = {}
    for v in tree._postorder():
        if not tree.children[v]:
            text = newick_name(tree.names[v])
        else:
            text = "(" + ",".join(parts.pop(c) for c in tree.children[v]) + ")"
            s = tree.support[v]
            if supports and v != tree.root and np.isfinite(s):
                text += _number(round(100.0 * float(s), 1), 6)
        if lengths and v != tree.root:
            w = float(tree.lengths[v])
            text += ":" + _number(max(w, 0.0) if clamp_negative else w, digits)
        parts[v] = text
    return parts[tree.root] + ";"


def cut_tree(tree: Tree, k: int) -> np.ndarray:
    """Labels 0..k-1 (numbered by first leaf in data order) of the k clusters left when the
    k - 1 internal nodes of largest ``order`` are undone from the root down (for an
    agglomerative tree: the last k - 1 merges, as ``scipy.cluster.hierarchy.cut_tree``)."""
    n = tree.n_leaves
    if not 1 <= k <= n:
        raise ValueError(f"k must be in 1..{n}, got {k}")
    def key(c):
        if len(c) > 1:
            return max(tree.order[v] for v in c)
        return tree.order[c[0]] if tree.children[c[0]] else -math.inf

    clusters: list[tuple[int, ...]] = [(tree.root,)]
    while len(clusters) < k:
        c = max(clusters, key=key)
        clusters.remove(c)
        if len(c) > 1:  # siblings of a multifurcation kept together so far
            parts = [c[:1], c[1:]]
        else:
            kids, room = tree.children[c[0]], k - len(clusters)
            if len(kids) <= room:
                parts = [(u,) for u in kids]
            else:
                parts = [(u,) for u in kids[:room - 1]] + [tuple(kids[room - 1:])]
        clusters.extend(parts)
    members = tree.clade_members()
    leaves = [np.any(members[list(c)], axis=0) for c in clusters]
    leaves.sort(key=lambda m: int(np.argmax(m)))
    labels = np.full(n, -1)
    for label, m in enumerate(leaves):
        labels[m] = label
    return labels


def plot_dendrogram(tree: Tree, *, groups=None, title: str | None = None, ax=None,
                    xlabel: str = "distance"):
    """Draw ``tree`` left to right (leaves on the right, labelled and coloured by
    ``groups``), supports in percent at internal nodes, inversions marked in red.
    Returns the matplotlib figure (without ``ax``, a new :class:`matplotlib.figure.Figure`,
    not registered with pyplot, so the caller's backend and figures are left alone)."""
    import matplotlib
    from matplotlib.figure import Figure
    from matplotlib.lines import Line2D

    order = tree.leaf_order()
    n = tree.n_leaves
    y = np.zeros(tree.n_nodes)
    y[order] = np.arange(n)[::-1]
    for v in tree._postorder():
        if tree.children[v]:
            y[v] = np.mean(y[list(tree.children[v])])
    h = tree.heights
    if ax is None:
        fig = Figure(figsize=(8, max(3.0, 0.28 * n + 1.2)))
        ax = fig.subplots()
    else:
        fig = ax.figure
    colors = {}
    if groups is not None:
        groups = [str(g) for g in groups]
        cmap = matplotlib.colormaps["tab10" if len(set(groups)) <= 10 else "tab20"]
        for i, g in enumerate(dict.fromkeys(groups)):
            colors[g] = cmap(i % cmap.N)
    inverted = set(tree.inversions)
    for v in order:  # phylograms (NJ): a dotted guide from each leaf to its label
        if h[v] > 0.0:
            ax.plot([h[v], 0.0], [y[v], y[v]], color="0.75", lw=0.6, ls=":")
    for v in tree.internal:
        kids = tree.children[v]
        ax.plot([h[v], h[v]], [min(y[list(kids)]), max(y[list(kids)])], color="k", lw=1)
        for c in kids:
            ax.plot([h[c], h[v]], [y[c], y[c]], color="k", lw=1)
        if v in inverted:
            ax.plot(h[v], y[v], "o", color="red", ms=4)
        if v != tree.root and np.isfinite(tree.support[v]):
            ax.annotate(f"{100 * tree.support[v]:.0f}", (h[v], y[v]), xytext=(-2, 2),
                        textcoords="offset points", ha="right", va="bottom", fontsize=7,
                        color="0.3")
    ax.yaxis.tick_right()
    ax.set_yticks(np.arange(n))
    ax.set_yticklabels([tree.names[v] for v in order[::-1]])
    if groups is not None:
        for label, v in zip(ax.get_yticklabels(), order[::-1]):
            label.set_color(colors[groups[v]])
        handles = [Line2D([], [], color=c, lw=4, label=g)
                   for g, c in colors.items()]
        ax.legend(handles=handles, loc="upper center", bbox_to_anchor=(0.5, -0.12),
                  ncol=min(len(handles), 5), fontsize=8, frameon=False)
    ax.invert_xaxis()
    ax.set_xlabel(xlabel)
    ax.set_ylim(-0.7, n - 0.3)
    for side in ("top", "left"):
        ax.spines[side].set_visible(False)
    if title:
        ax.set_title(title)
    if inverted:
        ax.text(0.01, 0.01, f"{len(inverted)} inversion(s) (red)", transform=ax.transAxes,
                fontsize=8, color="red")
    fig.tight_layout()
    return fig


def figure_png(fig, dpi: int = 100) -> bytes:
    """The figure as PNG bytes (for an atomic write)."""
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=dpi)
    return buffer.getvalue()
