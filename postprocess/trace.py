"""Ridge pixels -> ordered polylines (pixel coordinates), deterministically.

Two stages, both in pixel units of the BEV raster ((u, v) = (column, row), docs/design.md):

1. ``skeleton_chains``: the ridge pixels of each instance form an 8-connected graph
   (edge weights 1 and sqrt 2). Per connected piece, a double sweep of Dijkstra (from
   the piece's first pixel in raster order to the farthest pixel ``e0``, an END point;
   then from ``e0`` to the farthest ``e1``) gives its longest path, ordered from ``e0``
   (read off the shortest-path tree by pointer doubling). Pixels farther than
   ``cover_px`` (along the graph) from that path, e.g. the other half of a closed ring
   or a long branch, are traced again in a later round; shorter spurs are dropped. All
   pieces of a round are swept together (multi-source Dijkstra in scipy), so the cost
   is a few C-level graph passes, not a loop over pixels.
2. ``link_chains``: greedy, direction-guided linking of the chains of one instance
   across gaps, starting from the chain end with the smallest (u, v) and extending the
   line BOTH ways: from a line's end the next chain is the one whose nearest end lies
   within ``max_gap_px`` inside a cone of ``max_angle_deg`` around the heading (the
   predicted direction at that end, signed to agree with the line's own tangent).
"""
from __future__ import annotations

import math

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components, dijkstra

# forward half of the 8-neighbourhood (drow, dcol, weight)
_FORWARD = ((0, 1, 1.0), (1, -1, np.sqrt(2.0)), (1, 0, 1.0), (1, 1, np.sqrt(2.0)))


def pixel_graph(rows: np.ndarray, cols: np.ndarray, group: np.ndarray, shape: tuple[int, int]):
    """Sparse symmetric graph (CSR) of 8-neighbouring pixels with equal ``group`` id
    (edge weights 1 and sqrt 2, in pixels)."""
    H, W = shape
    rows, cols, group = (np.asarray(x, np.int64) for x in (rows, cols, group))
    n = len(rows)
    index = np.full((H + 2, W + 2), -1, np.int32)
    index[rows + 1, cols + 1] = np.arange(n)
    src, dst, wts = [], [], []
    for dr, dc, w in _FORWARD:
        j = index[rows + 1 + dr, cols + 1 + dc]
        ok = j >= 0
        ok[ok] = group[j[ok]] == group[ok]
        src.append(np.flatnonzero(ok))
        dst.append(j[ok])
        wts.append(np.full(int(ok.sum()), w))
    s, d, w = np.concatenate(src), np.concatenate(dst), np.concatenate(wts)
    return coo_matrix((np.r_[w, w], (np.r_[s, d], np.r_[d, s])), shape=(n, n)).tocsr()


def restrict(graph, group: np.ndarray):
    """The edges of ``graph`` between nodes of equal ``group`` id >= 0."""
    g = graph.tocoo()
    group = np.asarray(group)
    keep = (group[g.row] == group[g.col]) & (group[g.row] >= 0)
    return coo_matrix((g.data[keep], (g.row[keep], g.col[keep])), shape=g.shape).tocsr()


def subgraph(graph, nodes: np.ndarray):
    """The graph induced by ``nodes`` (renumbered 0..len(nodes)-1 in that order)."""
    return graph[nodes][:, nodes]


def _farthest_per_component(dist: np.ndarray, comp: np.ndarray, ncomp: int, order: np.ndarray | None = None) -> np.ndarray:
    """Index of the node with the largest finite ``dist`` in each component (ties: lowest
    index). ``order``: a stable argsort of ``comp`` (computed when not given)."""
    d = np.where(np.isfinite(dist), dist, -1.0)
    if order is None:
        order = np.argsort(comp, kind="stable")
    cs, ds = comp[order], d[order]
    starts = np.searchsorted(cs, np.arange(ncomp))
    best = np.maximum.reduceat(ds, starts)
    hit = np.flatnonzero(ds == best[cs])
    return order[hit[np.searchsorted(cs[hit], np.arange(ncomp))]]


def _tree_path_mask(pred: np.ndarray, ends: np.ndarray) -> np.ndarray:
    """Bool (N,): nodes on the shortest-path-tree paths from ``ends`` back to their roots
    (``pred`` from scipy, < 0 at roots), by pointer doubling (log depth whole-array steps)."""
    n = len(pred)
    jump = np.where(pred >= 0, pred, np.arange(n))
    on = np.zeros(n, bool)
    on[ends] = True
    while True:
        idx = np.flatnonzero(on)
        before = idx.size
        on[jump[idx]] = True
        if np.count_nonzero(on) == before and np.array_equal(jump[jump], jump):
            return on
        jump = jump[jump]


def skeleton_chains(graph, group: np.ndarray, min_chain_px: float = 4.0, cover_px: float = 3.0,
                    max_rounds: int = 2) -> list[tuple[int, np.ndarray]]:
    """Ordered chains of ridge pixels, per ``group`` (instance) id.

    graph: (N, N) sparse ridge graph (``pixel_graph``) whose edges join only pixels of
    the same group (``restrict``); group: (N,) instance ids, -1 = ignore. Returns
    [(group id, node indices (K,) ordered along the line from an end point)], in a
    deterministic order; chains shorter than ``min_chain_px`` (pixels along the
    graph) are dropped.

    Per round, three multi-source Dijkstra calls (first pixel -> e0, e0 -> e1 with the
    shortest-path tree, and the distance to the traced paths) and pointer doubling on
    the tree pick every piece's path; nodes within ``cover_px`` of it (spurs) are done,
    the rest (a ring's other half, a long branch) is traced in the next round (two
    rounds by default: a third found nothing new on the simulator's maps).
    """
    group = np.asarray(group, np.int64)
    out: list[tuple[int, np.ndarray]] = []
    alive = np.arange(len(group))  # round 1 on the whole graph: ignored nodes are isolated
    for rnd in range(max_rounds):
        if alive.size < max(2, min_chain_px):
            break
        g = graph if rnd == 0 else subgraph(graph, alive)
        ncomp, comp = connected_components(g, directed=False)
        by_comp = np.argsort(comp, kind="stable")
        first = by_comp[np.searchsorted(comp[by_comp], np.arange(ncomp))]
        d0 = dijkstra(g, indices=first, min_only=True)
        e0 = _farthest_per_component(d0, comp, ncomp, by_comp)
        da, pred, _ = dijkstra(g, indices=e0, min_only=True, return_predecessors=True)
        e1 = _farthest_per_component(da, comp, ncomp, by_comp)
        Lc = da[e1]
        good = np.flatnonzero((Lc + 1.0 >= min_chain_px) & (group[alive[first]] >= 0))
        if good.size == 0:
            break
        on = _tree_path_mask(pred, e1[good])
        order = np.lexsort((da, comp))
        order = order[on[order]]
        starts = np.searchsorted(comp[order], np.arange(ncomp + 1))
        for c in good:
            nodes = order[starts[c]:starts[c + 1]]
            out.append((int(group[alive[nodes[0]]]), alive[nodes]))
        if rnd == max_rounds - 1:
            break
        near = dijkstra(g, indices=np.flatnonzero(on), min_only=True, limit=cover_px)
        covered = np.isfinite(near) | (group[alive] < 0)
        alive = alive[~covered]
    return out


def _ends(c: np.ndarray, k: int):
    """(first, first_in, last, last_in) of a chain as float tuples: its end points and the
    points ``k`` steps inside them."""
    K = len(c)
    pick = c[[0, min(k, K - 1), K - 1, max(0, K - 1 - k)]].tolist()
    return tuple(map(tuple, pick))


def _heading(tip, inner, axis):
    """Outward unit heading at ``tip``: the line axis from the direction head, signed to
    agree with the chain's own tangent (inner -> tip), or that tangent without an axis."""
    tx, ty = tip[0] - inner[0], tip[1] - inner[1]
    n = math.hypot(tx, ty)
    if axis is None:
        return (tx / n, ty / n) if n > 1e-9 else (0.0, 0.0)
    ax, ay = float(axis[0]), float(axis[1])
    if n <= 1e-9:
        return ax, ay
    return (ax, ay) if ax * tx + ay * ty >= 0 else (-ax, -ay)


def link_chains(chains: list[np.ndarray], end_axes: list[tuple], max_gap_px: float = 50.0,
                max_angle_deg: float = 45.0, tangent_px: int = 5) -> list[list[int]]:
    """Greedy direction-guided linking of the chains of ONE instance.

    chains: ordered (K, 2) pixel polylines; end_axes: per chain (axis at its first
    point, axis at its last point), each a unit (2,) line axis from the direction head
    or None. Returns the lines as lists of signed chain references: ``i`` means chain i
    as given, ``~i`` (= -i - 1) chain i reversed, in order along the line.
    """
    n = len(chains)
    ends = [_ends(c, tangent_px) for c in chains]
    unused = set(range(n))
    cos_min = math.cos(math.radians(max_angle_deg))
    lines: list[list[int]] = []

    def tail(ref):
        """(tip, inner, axis) at the far end of chain ``ref`` as oriented."""
        f, fi, l, li = ends[ref if ref >= 0 else ~ref]
        if ref >= 0:
            return l, li, end_axes[ref][1]
        return f, fi, end_axes[~ref][0]

    def extend(line: list[int]) -> list[int]:
        while unused:
            p, pin, ax = tail(line[-1])
            hx, hy = _heading(p, pin, ax)
            best = None
            for j in sorted(unused):
                f, fi, l, li = ends[j]
                for ref, q, nxt in ((j, f, fi), (~j, l, li)):
                    vx, vy = q[0] - p[0], q[1] - p[1]
                    d = math.hypot(vx, vy)
                    if d > max_gap_px:
                        continue
                    cos = 1.0 if d < 1.5 else (vx * hx + vy * hy) / d
                    if cos < cos_min or (nxt[0] - q[0]) * hx + (nxt[1] - q[1]) * hy < 0:
                        continue
                    score = d * (2.0 - cos)
                    if best is None or score < best[0]:
                        best = (score, ref)
            if best is None:
                return line
            line.append(best[1])
            unused.discard(best[1] if best[1] >= 0 else ~best[1])
        return line

    while unused:
        # deterministic start: the chain END with the smallest (u, v)
        cand = []
        for i in sorted(unused):
            f, _, l, _ = ends[i]
            cand.append((f[0], f[1], 2 * i, i))
            cand.append((l[0], l[1], 2 * i + 1, ~i))
        start = min(cand)[3]
        i0 = start if start >= 0 else ~start
        unused.discard(i0)
        # start end first: if the start is chain i's last point, run it reversed
        line = extend([start])
        # the other way: from the line's first point
        rev = [~r for r in line[::-1]]
        rev = extend(rev)
        lines.append([~r for r in rev[::-1]])
    return lines
