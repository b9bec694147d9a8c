"""Network head rasters of one frame -> vector map elements (``MapPrediction``).

Inputs (numpy, no batch dimension, on the BEV grid of docs/design.md, rows along y, columns
along x): semantic logits (4, H, W), instance embedding (E, H, W) (E = 16), direction
logits (37, H, W) (channel 0 background, 1..36 the 10-degree bins).

Steps (lengths are given in metres and converted with the grid's resolution, so the
same defaults hold at 0.15 m and at 0.3 m):
1. argmax of the semantic logits; per class a 0.75 m closing (HDMapNet's 5 px at 0.15 m);
2. Zhang-Suen thinning to a one-pixel ridge (``ridge.thin``); ridge pieces shorter than
   3 m (HDMapNet's 100 px components: 2.25 m^2 / 0.75 m line width) are dropped;
3. instances: DBSCAN (eps 1.5 in embedding units) per class on a strided sample of at
   most 200 ridge pixels, labels spread to the other ridge pixels along the ridge
   (``cluster.cluster_ridge``);
4. per instance, longest paths through its ridge graph from an END point, then greedy
   linking of the pieces across gaps (up to 7.5 m) guided by the predicted direction,
   both ways (``trace``); rings are closed;
5. each point moved across the line to the centre of its class's pixels, a 0.75 m
   moving average, a 0.075 m Douglas-Peucker simplification, and both ends moved out by
   what thinning took off them ((0.75 m - cell) / 2 by default, not at the raster's
   border) (``refine``); lines shorter than 1 m are dropped;
6. confidence = mean softmax probability of the element's class over its ridge pixels.
Output polylines are in ego metres, ordered along the line. Deterministic: no random
state anywhere; ties are broken by pixel order.
"""
from __future__ import annotations

import time
from typing import Any, NamedTuple

import cv2
import numpy as np
from scipy.sparse.csgraph import connected_components

from superfusion.runtime.errors import InputError
from superfusion.runtime.grid import DEFAULT_LINE_WIDTH_M, BEVGrid, drawn_line_width_px
from superfusion.runtime.types import CLASSES, LINE_CLASSES, NUM_DIRECTIONS, MapElement, MapPrediction

from .cluster import cluster_ridge
from .polyline import extend_ends, length, simplify
from .refine import end_axes, recentre, smooth_lines
from .ridge import class_masks, odd_kernel, thin
from .trace import link_chains, pixel_graph, restrict, skeleton_chains

#: Default parameters (metres unless named otherwise).
DEFAULTS = dict(
    line_width_m=DEFAULT_LINE_WIDTH_M,  # the GT line width the model was trained on (its config)
    close_m=None,  # None: the width the rasteriser draws those lines on this grid
    min_area_m2=2.25,
    eps=1.5,
    min_cluster_m=1.5,
    max_points=200,
    cluster_backend="numpy",
    cover_m=0.45,
    link_gap_m=7.5,
    link_angle_deg=45.0,
    tangent_m=0.75,
    smooth_m=0.75,
    simplify_m=0.075,
    extend_m=None,
    min_length_m=1.0,
)


def _check(name: str, a, channels: int | None, shape: tuple[int, int]) -> np.ndarray:
    a = np.asarray(a)
    if a.ndim != 3 or a.shape[1:] != shape or (channels is not None and a.shape[0] != channels):
        want = f"({channels if channels is not None else 'C'}, {shape[0]}, {shape[1]})"
        raise InputError(name, f"an array of shape {want} on the BEV grid", f"shape {a.shape}")
    return a


def _argmax0(a: np.ndarray) -> np.ndarray:
    """argmax over axis 0 of a (C, H, W) array (first index on ties), as C - 1
    whole-raster comparisons (faster than ``np.argmax(axis=0)`` on the strided axis)."""
    best = a[0].copy()
    out = np.zeros(a.shape[1:], np.uint8)
    for c in range(1, a.shape[0]):
        m = a[c] > best
        out[m] = c
        np.maximum(best, a[c], out=best)
    return out


def _params(grid: BEVGrid, params: dict) -> tuple[dict, float]:
    """``DEFAULTS`` overridden by ``params`` (unknown names raise ``InputError``), and the
    drawn line width in metres. The drawn width (odd pixels) sets the closing kernel and how
    far thinning shortened each end: at 0.15 m 0.75 m lines are 5 px; at 0.5 m they are
    3 px = 1.5 m."""
    unknown = set(params) - set(DEFAULTS)
    if unknown:
        raise InputError("vectorize params", f"names among {sorted(DEFAULTS)}", ", ".join(sorted(unknown)))
    p = {**DEFAULTS, **params}
    drawn_m = drawn_line_width_px(grid, p["line_width_m"]) * grid.resolution
    if p["close_m"] is None:
        p["close_m"] = drawn_m
    return p, drawn_m


class _Ridge(NamedTuple):
    """The one-pixel ridge of a frame: its pixels (rows ``rr``, columns ``cc``, raster
    order) and their class, the closed class masks, the ridge graph, its components and
    which pixels lie on a piece long enough to keep."""

    masks: np.ndarray
    rr: np.ndarray
    cc: np.ndarray
    cls: np.ndarray
    graph: Any
    comp: np.ndarray
    big: np.ndarray


def _ridge(semantic: np.ndarray, p: dict, grid: BEVGrid) -> _Ridge:
    """Steps 1-2: argmax, per-class closing, thinning, and the ridge graph (8-neighbours of
    the same class) with its pieces too short to keep marked."""
    r = grid.resolution
    H, W = grid.shape
    labels = _argmax0(semantic)
    masks = class_masks(labels, LINE_CLASSES, odd_kernel(p["close_m"] / r))
    ridge = thin(masks)
    nz = cv2.findNonZero(ridge)  # raster order, like np.nonzero, ~8x faster
    nz = np.zeros((0, 2), np.int64) if nz is None else nz.reshape(-1, 2).astype(np.int64)
    rr, cc = nz[:, 1].copy(), nz[:, 0].copy()
    cls = ridge[rr, cc].astype(np.int64)
    # HDMapNet drops components of <= 100 px at 0.15 m (2.25 m^2); on the ridge that is a
    # piece shorter than area / line width. A piece touching the raster's border is a line
    # cut by the patch edge, not a speck: it only needs the minimum line length.
    graph = pixel_graph(rr, cc, cls, grid.shape)
    ncomp, comp = connected_components(graph, directed=False)
    min_px = int(round(p["min_area_m2"] / p["close_m"] / r)) + 1
    mg = odd_kernel(p["close_m"] / r) // 2 + 1  # thinning keeps a ridge about this far from the border
    edge = (rr <= mg) | (cc <= mg) | (rr >= H - 1 - mg) | (cc >= W - 1 - mg)
    at_border = np.bincount(comp[edge], minlength=ncomp) > 0
    size = np.bincount(comp, minlength=ncomp)
    big = ((size >= min_px) | (at_border & (size >= p["min_length_m"] / r)))[comp]
    return _Ridge(masks, rr, cc, cls, graph, comp, big)


def _class_probability(semantic: np.ndarray, rd: _Ridge) -> np.ndarray:
    """Softmax probability of each ridge pixel's own class (per-pixel features of the ridge
    only)."""
    logit = semantic[:, rd.rr, rd.cc].astype(np.float64)
    logit -= logit.max(axis=0, keepdims=True)
    prob = np.exp(logit)
    prob /= prob.sum(axis=0, keepdims=True)
    return prob[rd.cls, np.arange(len(rd.cls))]


def _direction_bins(direction: np.ndarray | None, rd: _Ridge, ordered: list[np.ndarray],
                    k_tan: int) -> np.ndarray:
    """The direction bin (1..36; 0 = background) of each ridge pixel, read only where it is
    used: the first / last ``k_tan`` pixels of every chain; 0 elsewhere."""
    bins = np.zeros(len(rd.rr), np.int64)
    if direction is not None and ordered:
        idx = np.unique(np.concatenate([c[:k_tan] for c in ordered] + [c[-k_tan:] for c in ordered]))
        d = direction[:, rd.rr[idx], rd.cc[idx]]
        b = np.argmax(d[1:], axis=0) + 1
        b[d[0] >= d[1:].max(axis=0)] = 0
        bins[idx] = b
    return bins


def _trace(rd: _Ridge, inst: np.ndarray, direction: np.ndarray | None, p: dict,
           r: float) -> tuple[list[np.ndarray], list[int], list[int]]:
    """Step 4: chains per instance, then direction-guided linking. Returns each line's ridge
    pixel indices (in order along it), its class and its instance."""
    chains = skeleton_chains(restrict(rd.graph, inst), inst,
                             min_chain_px=max(2.0, p["min_length_m"] / r / 2),
                             cover_px=max(1.5, p["cover_m"] / r))
    by_inst: dict[int, list[np.ndarray]] = {}
    for g, nodes in chains:
        by_inst.setdefault(g, []).append(nodes)
    k_tan = max(2, int(round(p["tangent_m"] / r)))
    order = sorted(range(len(chains)), key=lambda i: chains[i][0])  # by instance, stable
    ordered = [chains[i][1] for i in order]
    # the direction head as doubled angles (a line's axis has no sign)
    bins = _direction_bins(direction, rd, ordered, k_tan)
    ang2 = np.radians((bins - 1) * 20.0)
    cos2, sin2, dvalid = np.cos(ang2), np.sin(ang2), bins > 0
    line_nodes: list[np.ndarray] = []
    line_cls: list[int] = []
    line_inst: list[int] = []
    uv_all = np.stack([rd.cc, rd.rr], axis=1).astype(np.float64)
    axes_all = end_axes(cos2, sin2, dvalid, ordered, k_tan)
    j = 0
    for g in sorted(by_inst):
        node_lists = by_inst[g]
        axes = axes_all[j:j + len(node_lists)]
        j += len(node_lists)
        pts = [uv_all[n] for n in node_lists]
        lines = link_chains(pts, axes, max_gap_px=p["link_gap_m"] / r,
                            max_angle_deg=p["link_angle_deg"], tangent_px=k_tan)
        for refs in lines:
            line_nodes.append(np.concatenate([node_lists[i] if i >= 0 else node_lists[~i][::-1] for i in refs]))
            line_cls.append(int(rd.cls[node_lists[0][0]]))
            line_inst.append(g)
    return line_nodes, line_cls, line_inst


def _elements(rd: _Ridge, p_cls: np.ndarray, lines: tuple[list[np.ndarray], list[int], list[int]],
              p: dict, drawn_m: float, grid: BEVGrid) -> list[MapElement]:
    """Steps 5-6: each line's pixels recentred, smoothed, in ego metres, simplified; rings
    closed, other ends moved out by what thinning took off them; short lines dropped; the
    confidence is the mean class probability over the line's ridge pixels."""
    line_nodes, line_cls, line_inst = lines
    elements: list[MapElement] = []
    if not line_nodes:
        return elements
    r = grid.resolution
    # a line whose two ends are this close (pixels) is a ring
    close_px = 2.0 * max(1.5, p["cover_m"] / r) + 2.0
    # thinning leaves a line about half its width (less the centre pixel) short at each end
    ext_px = (max(0.0, drawn_m - r) / 2 if p["extend_m"] is None else p["extend_m"]) / r
    nodes = np.concatenate(line_nodes)
    starts = np.concatenate([[0], np.cumsum([len(n) for n in line_nodes])])
    uv = np.stack([rd.cc, rd.rr], axis=1).astype(np.float64)[nodes]
    # a window of half the line width plus one cell each side holds the whole run
    # even when the ridge is a cell off centre
    uv = recentre(uv, starts, rd.masks, rd.cls[nodes], odd_kernel(p["close_m"] / r) // 2 + 1)
    uv = smooth_lines(uv, starts, odd_kernel(p["smooth_m"] / r))
    conf = np.add.reduceat(p_cls[nodes], starts[:-1]) / np.diff(starts)
    xy_all = grid.pixel_to_ego(uv)  # metres from here on
    lo = np.array([grid.xmin, grid.ymin])
    hi = np.array([grid.xmax, grid.ymax])
    ring_m, ext_m, tol_m = close_px * r, ext_px * r, p["simplify_m"]
    for l in range(len(line_nodes)):
        xy = simplify(xy_all[starts[l]:starts[l + 1]], tol_m)
        if len(xy) > 3 and np.hypot(*(xy[0] - xy[-1])) <= ring_m and length(xy) > 4 * ring_m:
            xy = np.vstack([xy, xy[:1]])  # a ring (e.g. an island's boundary): close it
        elif ext_m > 0:
            # an end at the raster's border was cut by it, not shortened by thinning
            margin = (ext_px + 1.5) * r
            far = [x - grid.xmin > margin and grid.xmax - x > margin and y - grid.ymin > margin
                   and grid.ymax - y > margin for x, y in xy[[0, -1]].tolist()]
            xy = np.clip(extend_ends(xy, ext_m, ends=far), lo, hi)
        if length(xy) < p["min_length_m"]:
            continue
        elements.append(MapElement(line_cls[l], xy, float(conf[l]), instance_id=line_inst[l]))
    return elements


def vectorize(semantic: np.ndarray, embedding: np.ndarray, direction: np.ndarray | None,
              grid: BEVGrid, token: str = "", ego_pose: np.ndarray | None = None,
              **params) -> MapPrediction:
    """Vectorise one frame's head outputs into a ``MapPrediction`` in ego metres.

    ``direction`` may be None (then chains are linked by their own tangents only).
    ``params`` override ``DEFAULTS`` (unknown names raise ``InputError``); the
    prediction's ``timings_ms`` holds the time of each stage in milliseconds.
    """
    p, drawn_m = _params(grid, params)
    shape = grid.shape
    semantic = _check("semantic", semantic, len(CLASSES), shape)
    embedding = _check("embedding", embedding, None, shape)
    if direction is not None:
        direction = _check("direction", direction, NUM_DIRECTIONS + 1, shape)
    r = grid.resolution
    times: dict[str, float] = {}
    t0 = time.perf_counter()
    rd = _ridge(semantic, p, grid)  # 1-2: masks and ridge
    t1 = time.perf_counter()
    times["ridge"] = (t1 - t0) * 1e3

    p_cls = _class_probability(semantic, rd)
    # 3: instances per class: DBSCAN on a strided sample of the class's ridge pixels,
    # labels spread along the ridge graph
    inst = cluster_ridge(embedding[:, rd.rr, rd.cc].T, rd.cls, rd.graph, rd.big, p["eps"],
                         max(2, int(round(p["min_cluster_m"] / r))), p["max_points"], p["cluster_backend"],
                         rd.comp)
    t2 = time.perf_counter()
    times["cluster"] = (t2 - t1) * 1e3

    lines = _trace(rd, inst, direction, p, r)  # 4
    elements = _elements(rd, p_cls, lines, p, drawn_m, grid)  # 5-6
    t3 = time.perf_counter()
    times["trace"] = (t3 - t2) * 1e3
    times["total"] = (t3 - t0) * 1e3
    return MapPrediction(token=token, elements=elements, ego_pose=ego_pose, timings_ms=times)
