"""Instance clustering of line pixels by their embeddings (DBSCAN).

The embeddings are the instance head's 16-d vectors in its own (unitless) space; the
discriminative loss pulls an instance's pixels within ``delta_v`` = 0.5 of its mean and
pushes means ``2 delta_d`` = 6 apart, so DBSCAN's radius ``eps`` is in those units.

DBSCAN runs on at most ``max_points`` pixels, taken with a fixed stride along the
given pixel order (deterministic); every pixel then takes the cluster of its nearest
core sample when that is within ``eps`` (else it is noise, -1). Two backends compute
the same clustering of the samples: ``"numpy"`` (dense distances + scipy connected
components; about 0.3 ms for 400 samples) and ``"sklearn"`` (``sklearn.cluster.DBSCAN``;
a few ms of fixed overhead per call). Cluster ids are numbered by their first sample.
"""
from __future__ import annotations

import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial.distance import cdist

from superfusion.runtime.errors import ConfigError


def _sq_dists(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Squared Euclidean distances (len(a), len(b)) by scipy's C loop, not BLAS: the
    same bits whatever the machine's thread settings (a BLAS matmul may round
    differently with another thread count, flipping eps decisions), and no thread
    start-up for these small products."""
    return cdist(a, b, "sqeuclidean")


def dbscan_samples(X: np.ndarray, eps: float, min_samples: int, backend: str = "numpy"):
    """DBSCAN of the rows of ``X`` (N, D). Returns (labels (N,) int, -1 = noise;
    core (N,) bool). Border points join the cluster of their nearest core point."""
    n = len(X)
    if n == 0:
        return np.zeros(0, np.int64), np.zeros(0, bool)
    if backend == "sklearn":
        from sklearn.cluster import DBSCAN

        db = DBSCAN(eps=eps, min_samples=min_samples, algorithm="brute").fit(X)
        core = np.zeros(n, bool)
        core[db.core_sample_indices_] = True
        labels = db.labels_.astype(np.int64)
        # re-attach border points to their nearest core (sklearn: first core reached)
        lab = _relabel(labels)
        return _attach_borders(X, lab, core, eps), core
    if backend != "numpy":
        raise ConfigError(f"cluster backend: expected 'numpy' or 'sklearn', got {backend!r}")
    D2 = _sq_dists(X, X)
    adj = D2 <= eps * eps
    core = adj.sum(1) >= min_samples  # the point itself counts, as in sklearn
    labels = np.full(n, -1, np.int64)
    ci = np.flatnonzero(core)
    if ci.size:
        if ci.size < n:
            adj &= core[:, None] & core[None, :]  # only core points link clusters
            adj[np.arange(n), np.arange(n)] = True
        labels[ci] = _dense_components(adj)[ci]
        labels = _relabel(labels)
        labels = _attach_borders(X, labels, core, eps)
    return labels, core


def _dense_components(adj: np.ndarray) -> np.ndarray:
    """Connected components of a small dense symmetric boolean adjacency (k, k) with
    self loops: min-label propagation (iterations = the graph's diameter)."""
    k = len(adj)
    if k > 2000:  # large: sparse graph search instead
        a, b = np.nonzero(adj)
        g = csr_matrix((np.ones(len(a), np.int8), (a, b)), shape=(k, k))
        return connected_components(g, directed=False)[1]
    lab = np.arange(k)
    while True:
        new = np.where(adj, lab[None, :], k).min(axis=1)
        new = new[new]  # pointer jumping: halves the remaining distance to the minimum
        if np.array_equal(new, lab):
            return lab
        lab = new


def _relabel(labels: np.ndarray) -> np.ndarray:
    """Renumber clusters 0.. in order of their first member (deterministic ids)."""
    out = np.full_like(labels, -1)
    valid = labels >= 0
    if not valid.any():
        return out
    uniq, first = np.unique(labels[valid], return_index=True)
    order = np.argsort(first)
    remap = np.empty(uniq.max() + 1, np.int64)
    remap[uniq[order]] = np.arange(len(uniq))
    out[valid] = remap[labels[valid]]
    return out


def _attach_borders(X, labels, core, eps):
    ci = np.flatnonzero(core)
    nc = np.flatnonzero(~core)
    out = labels.copy()
    out[nc] = -1
    if ci.size and nc.size:
        d2 = _sq_dists(X[nc], X[ci])
        j = np.argmin(d2, axis=1)
        ok = d2[np.arange(len(nc)), j] <= eps * eps
        out[nc[ok]] = labels[ci[j[ok]]]
    return out


def cluster_embeddings(emb: np.ndarray, eps: float = 1.5, min_pixels: int = 10,
                       max_points: int = 200, backend: str = "numpy") -> np.ndarray:
    """Cluster ``emb`` (N, D) pixel embeddings into instances; returns labels (N,), -1 noise.

    DBSCAN on every ``s = ceil(N / max_points)``-th row with ``min_samples =
    max(2, round(min_pixels / s))`` (so an instance needs about ``min_pixels`` ridge
    pixels whatever the stride), then nearest-core assignment of all rows (within
    ``eps``)."""
    emb = np.asarray(emb, np.float64)
    n = len(emb)
    if n == 0:
        return np.zeros(0, np.int64)
    stride = max(1, -(-n // max_points))
    sample = emb[::stride]
    min_samples = max(2, int(round(min_pixels / stride)))
    labels_s, core_s = dbscan_samples(sample, eps, min_samples, backend)
    if stride == 1:
        return labels_s
    ci = np.flatnonzero(core_s)
    if ci.size == 0:
        return np.full(n, -1, np.int64)
    d2 = _sq_dists(emb, sample[ci])
    j = np.argmin(d2, axis=1)
    lab = labels_s[ci[j]]
    lab[d2[np.arange(n), j] > eps * eps] = -1
    return lab


def cluster_ridge(emb: np.ndarray, cls: np.ndarray, graph, valid: np.ndarray | None = None, eps: float = 1.5,
                  min_pixels: int = 10, max_points: int = 200, backend: str = "numpy",
                  comp: np.ndarray | None = None) -> np.ndarray:
    """Instance labels (N,) of the N ridge pixels (nodes of ``graph``, the sparse
    8-neighbour graph joining pixels of the same class), -1 = none; ids are unique
    across classes, numbered class by class.

    Per class, DBSCAN runs on the embeddings (N, D) of every ``s``-th valid pixel of
    each ridge piece of that class (``s = ceil(n / max_points)``, ``min_samples =
    max(2, round(min_pixels / s))``). Every other pixel takes the label of the nearest labelled sample ALONG THE
    RIDGE (one multi-source Dijkstra for all classes; the graph has no edges between
    classes); pixels on pieces holding no labelled sample get -1. Neighbouring ridge
    pixels thus share an instance unless their samples' embeddings disagree."""
    from scipy.sparse.csgraph import dijkstra

    n = len(cls)
    out = np.full(n, -1, np.int64)
    if n == 0:
        return out
    valid = np.ones(n, bool) if valid is None else np.asarray(valid, bool)
    if comp is None:
        _, comp = connected_components(graph, directed=False)
    comp = np.asarray(comp)
    src, labs = [], []
    offset = 0
    for c in np.unique(cls[valid]):
        sel = np.flatnonzero((cls == c) & valid)
        stride = max(1, -(-sel.size // max_points))
        # every stride-th pixel OF EACH RIDGE PIECE (a stride over the raster order would
        # alias with parallel lines: four vertical lines, stride 4, one line never sampled)
        cs = comp[sel]
        order = np.argsort(cs, kind="stable")
        first = np.searchsorted(cs[order], cs[order])
        rank = np.empty(sel.size, np.int64)
        rank[order] = np.arange(sel.size) - first
        sample = sel[rank % stride == 0]
        lab, _ = dbscan_samples(np.asarray(emb[sample], np.float64), eps,
                                max(2, int(round(min_pixels / stride))), backend)
        ok = lab >= 0
        if ok.any():
            src.append(sample[ok])
            labs.append(lab[ok] + offset)
            offset += int(lab.max()) + 1
    if not src:
        return out
    src = np.concatenate(src)
    lab_of = np.full(n, -1, np.int64)
    lab_of[src] = np.concatenate(labs)
    _, _, sources = dijkstra(graph, indices=src, min_only=True, return_predecessors=True)
    reach = sources >= 0
    out[reach] = lab_of[sources[reach]]
    return out
