"""The global map of a drive kept as tiles, updated frame by frame (``DriveMap``).

The offline stitcher (``postprocess.stitch.stitch``) and the online drive API
(``service.drives``) both go through this class, so a drive replayed frame by frame gives
the same map as stitching all of its frames at once.

Raster. Cells of ``resolution`` metres on ONE lattice in global metres: cell (row, col)
covers x in [col r, (col + 1) r), y in [row r, (row + 1) r). The lattice is cut into
square tiles of ``tile`` x ``tile`` cells keyed by integer tile coordinates
(row // tile, col // tile). Per cell, as the stitcher has always counted them:
``observed`` = frames whose BEV footprint holds the cell, ``votes[c - 1]`` = frames that
drew an element of class c through it (lines ``width_m`` wide; a frame votes at most once
per cell and class). A frame is drawn on its own sub-raster, which depends on the frame
alone, and added to the tiles under it: votes are sums, so the order of the frames does
not change them, and ``add`` touches only the tiles under that frame's footprint.

Decision, as the stitcher: a cell holds class c if at least ``min_share`` of the frames
that saw it drew c there and at least ``min_votes`` did.

Vectors. Each tile is vectorised on its *window*, the tile plus ``margin`` cells on every
side (at least the vectoriser's gap-linking distance, so a line near a seam is traced with
its context on both sides), by the frame vectoriser, one class at a time as one instance;
the elements are clipped to the tile's own square ("pieces"). Pieces of neighbouring tiles
that end on their common seam within ``join_m`` of each other are joined into one
polyline when the map is read (``elements``). A tile's pieces are a pure function of the
decided cells in its window, so after a frame only the tiles whose window meets the
frame's sub-raster are looked at, and only those whose decided cells changed are traced
again (the others get their confidences refreshed).

What "equals" means here: the map after adding frames one by one (``refresh`` after each)
is EXACTLY (same classes, the same float64 vertices) the map built from all of them at
once, in any order (the test: tests/test_drive_map.py). Against one vectorisation of the
whole raster (the stitcher before tiles) the tiled map agrees within the vectoriser's own
tolerance: on the test drives every vertex of either map lies within 0.25 m of the other's
lines and the element counts are the same (tests/test_drive_map.py measures it).

Confidence of an element: the mean vote share at its vertices (as the stitcher did).
"""
from __future__ import annotations

import hashlib
from collections import OrderedDict
from dataclasses import dataclass
from typing import Protocol

import cv2
import numpy as np

from superfusion.runtime.errors import InputError, TooLargeError
from superfusion.runtime.geometry import ego_xy_to_global
from superfusion.runtime.grid import BEVGrid
from superfusion.runtime.types import CLASSES, LINE_CLASSES, MapElement, MapPrediction

from .polyline import length
from .vectorize import DEFAULTS as VECTORIZE_DEFAULTS
from .vectorize import vectorize

_SHIFT = 4  # cv2 fixed-point bits (sub-pixel polylines)
#: Default cell size of the merged raster when the model's grid is coarser: at 0.5 m a
#: 0.75 m line is 2 cells wide and thinning breaks diagonal lines into hooked pieces.
DEFAULT_RESOLUTION_M = 0.25
#: cells per tile side (64 m at 0.25 m; more where the window's margin is over a quarter of it)
DEFAULT_TILE = 256
#: extra cells around the window's crop to the decided cells (the vectoriser's border
#: rules reach a few cells in)
_PAD = 16

Key = tuple[int, int]  # (tile row, tile col)


@dataclass
class Piece:
    """A part of one traced element inside one tile: ``points`` (K, 2) global metres;
    ``ends`` per end (first, last) the seam it was clipped on, None for a true end: a seam
    is ("v", k), the vertical line x = k * tile * r, or ("h", k), y = k * tile * r."""

    cls: int
    points: np.ndarray
    ends: tuple[tuple[str, int] | None, tuple[str, int] | None]
    share_sum: float = 0.0
    share_n: int = 0


class TileStore(Protocol):
    """Where tiles not held in memory live (``service.drives``): ``load`` returns the
    (observed, votes) arrays of a tile saved before, or None."""

    def load_tile(self, key: Key) -> tuple[np.ndarray, np.ndarray] | None: ...


@dataclass
class FrameRecord:
    token: str
    pose: np.ndarray  # (4, 4) ego -> global
    timestamp: float | None = None


def footprint(ego_pose, grid: BEVGrid) -> np.ndarray:
    """The frame's BEV patch as a (4, 2) polygon in global metres."""
    corners = np.array([[grid.xmin, grid.ymin], [grid.xmax, grid.ymin], [grid.xmax, grid.ymax], [grid.xmin, grid.ymax]])
    return ego_xy_to_global(ego_pose, corners)


def check_pose(pred: MapPrediction) -> np.ndarray:
    T = None if pred.ego_pose is None else np.asarray(pred.ego_pose, float)
    if T is None or T.shape != (4, 4) or not np.isfinite(T).all():
        raise InputError("ego_pose", f"a finite 4x4 ego -> global pose for every frame (frame {pred.token!r})",
                         "None" if T is None else f"shape {T.shape}")
    if np.abs(T[:2, 3]).max() > 1e7:
        raise InputError("ego_pose", "a translation within 10000 km of the map origin",
                         f"{T[:2, 3].tolist()} m")
    return T


@dataclass
class FrameRaster:
    """One frame drawn on its own sub-raster: cell (r0 + i, c0 + j) of the lattice is
    ``observed[i, j]`` (0/1) and ``votes[c - 1, i, j]``."""

    r0: int
    c0: int
    observed: np.ndarray
    votes: np.ndarray


class DriveMap:
    """A drive's global map as tiles of votes (see the module docstring). ``grid`` is the
    model's BEV grid (the frames' footprint); ``vectorize_params`` override the frame
    vectoriser's defaults for the merged raster."""

    def __init__(self, grid: BEVGrid, resolution: float | None = None, width_m: float = 0.75,
                 min_share: float = 0.3, min_votes: int = 2, tile: int | None = None, margin_m: float | None = None,
                 join_m: float = 1.0, max_tiles: int | None = None, store: TileStore | None = None,
                 max_resident_tiles: int | None = None, **vectorize_params):
        res = float(resolution if resolution is not None else min(grid.resolution, DEFAULT_RESOLUTION_M))
        if not res > 0:
            raise InputError("resolution", "a cell size > 0 m", str(resolution))
        if not 0 < min_share <= 1:
            raise InputError("min_share", "a share in (0, 1]", str(min_share))
        if min_votes < 1:
            raise InputError("min_votes", "an integer >= 1", str(min_votes))
        unknown = set(vectorize_params) - set(VECTORIZE_DEFAULTS)
        if unknown:
            raise InputError("vectorize params", f"names among {sorted(VECTORIZE_DEFAULTS)}", ", ".join(sorted(unknown)))
        link = float({**VECTORIZE_DEFAULTS, **vectorize_params}["link_gap_m"])
        # the window reaches past gap linking and the line's smoothing on both sides of a seam
        self.margin = int(np.ceil((link + 4.5 if margin_m is None else margin_m) / res))
        if tile is None:  # DEFAULT_TILE, or larger where the margin would be a large part of it
            tile = max(DEFAULT_TILE, -(-4 * self.margin // 32) * 32)
        if tile < 32:
            raise InputError("tile", "at least 32 cells per tile side", str(tile))
        self.grid, self.res, self.width_m = grid, res, float(width_m)
        self.min_share, self.min_votes, self.tile = float(min_share), int(min_votes), int(tile)
        self.vectorize_params = dict(vectorize_params)
        if self.margin >= tile:
            raise InputError("margin_m", f"less than a tile side ({tile * res:g} m)", f"{self.margin * res:g} m")
        self.join_m, self.max_tiles = float(join_m), max_tiles
        self.store, self.max_resident = store, max_resident_tiles
        self.tiles: OrderedDict[Key, tuple[np.ndarray, np.ndarray]] = OrderedDict()
        self.known: set[Key] = set()  # every tile with data, in memory or in the store
        self.pieces: dict[Key, list[Piece]] = {}
        self.mask_hash: dict[Key, str] = {}
        self.frames: list[FrameRecord] = []
        self.tokens: set[str] = set()
        self.extent: np.ndarray | None = None  # (4,) xmin, ymin, xmax, ymax of the footprints (global m)
        self.version = 0
        self.stale: set[Key] = set()  # tiles whose window changed since their pieces were made
        self.changed_tiles: set[Key] = set()  # rasters changed since ``take_changes``
        self.changed_pieces: set[Key] = set()  # pieces changed since ``take_changes``

    # --- rasters -----------------------------------------------------------------------
    def rasterize(self, pred: MapPrediction) -> FrameRaster:
        """The frame drawn on its own sub-raster (a function of the frame alone)."""
        T = check_pose(pred)
        res = self.res
        poly = footprint(T, self.grid)
        thick = max(1, int(round(self.width_m / res)))
        uv = poly / res - 0.5  # continuous lattice pixel coords (col, row)
        c0, r0 = np.floor(uv.min(axis=0)).astype(np.int64) - thick - 1
        c1, r1 = np.ceil(uv.max(axis=0)).astype(np.int64) + thick + 2
        off = np.array([c0, r0], np.float64)

        def fixed(xy):
            return np.round((np.asarray(xy, np.float64) / res - 0.5 - off) * (1 << _SHIFT)).astype(np.int32)

        h, w = int(r1 - r0), int(c1 - c0)
        observed = np.zeros((h, w), np.uint8)
        cv2.fillConvexPoly(observed, fixed(poly), 1, cv2.LINE_8, _SHIFT)
        votes = np.zeros((3, h, w), np.uint8)
        for c in LINE_CLASSES:
            lines = [fixed(ego_xy_to_global(T, np.asarray(e.points, float))) for e in pred.elements
                     if e.cls == c and len(e.points) >= 2 and np.isfinite(np.asarray(e.points, float)).all()]
            if lines:
                cv2.polylines(votes[c - 1], lines, False, 1, thick, cv2.LINE_8, _SHIFT)
        return FrameRaster(int(r0), int(c0), observed, votes)

    def _keys_over(self, r0: int, c0: int, r1: int, c1: int) -> list[Key]:
        t = self.tile
        return [(i, j) for i in range(r0 // t, (r1 - 1) // t + 1) for j in range(c0 // t, (c1 - 1) // t + 1)]

    def tile_arrays(self, key: Key, create: bool = False) -> tuple[np.ndarray, np.ndarray] | None:
        """(observed (t, t) uint16, votes (3, t, t) uint16) of a tile, from memory or the
        store; a new zero tile with ``create``; None where there is none."""
        if key in self.tiles:
            self.tiles.move_to_end(key)
            return self.tiles[key]
        arrays = self.store.load_tile(key) if (self.store is not None and key in self.known) else None
        if arrays is None and create:
            t = self.tile
            arrays = (np.zeros((t, t), np.uint16), np.zeros((3, t, t), np.uint16))
        if arrays is not None:
            self.tiles[key] = arrays
            self.known.add(key)
        return arrays

    def _evict(self) -> None:
        """Drop the least recently used tiles from memory beyond ``max_resident_tiles``
        (not those changed since the last ``take_changes``: the store does not hold them yet)."""
        if self.store is None or self.max_resident is None:
            return
        for key in list(self.tiles):
            if len(self.tiles) <= self.max_resident:
                break
            if key not in self.changed_tiles:
                del self.tiles[key]

    def window(self, key: Key, margin: int | None = None) -> tuple[np.ndarray, np.ndarray, int, int]:
        """(observed (h, w), votes (3, h, w), row0, col0) of a tile and ``margin`` cells
        around it (default the vectoriser's window), as uint16 on the lattice."""
        m = self.margin if margin is None else margin
        t = self.tile
        r0, c0 = key[0] * t - m, key[1] * t - m
        return (*self.box(r0, c0, r0 + t + 2 * m, c0 + t + 2 * m), r0, c0)

    def box(self, r0: int, c0: int, r1: int, c1: int) -> tuple[np.ndarray, np.ndarray]:
        """(observed, votes) of the lattice cells [r0, r1) x [c0, c1) (zeros where no tile)."""
        t = self.tile
        obs = np.zeros((r1 - r0, c1 - c0), np.uint16)
        votes = np.zeros((3, r1 - r0, c1 - c0), np.uint16)
        for key in self._keys_over(r0, c0, r1, c1):
            if key not in self.known:
                continue
            arrays = self.tile_arrays(key)
            if arrays is None:
                continue
            o, v = arrays
            tr, tc = key[0] * t, key[1] * t
            a0, a1 = max(r0, tr), min(r1, tr + t)
            b0, b1 = max(c0, tc), min(c1, tc + t)
            obs[a0 - r0:a1 - r0, b0 - c0:b1 - c0] = o[a0 - tr:a1 - tr, b0 - tc:b1 - tc]
            votes[:, a0 - r0:a1 - r0, b0 - c0:b1 - c0] = v[:, a0 - tr:a1 - tr, b0 - tc:b1 - tc]
        return obs, votes

    def add(self, pred: MapPrediction, timestamp: float | None = None) -> bool:
        """Add one frame (ego-frame elements with its ``ego_pose``) to the votes, once per
        token: False (and nothing changes) for a token added before. The vectors follow at
        the next ``refresh``."""
        if pred.token in self.tokens:
            return False
        fr = self.rasterize(pred)
        h, w = fr.observed.shape
        keys = self._keys_over(fr.r0, fr.c0, fr.r0 + h, fr.c0 + w)
        new = [k for k in keys if k not in self.known]
        if self.max_tiles is not None and len(self.known) + len(new) > self.max_tiles:
            raise TooLargeError("tiles", f"a drive map of at most {self.max_tiles} tiles of "
                                         f"{self.tile * self.res:g} m", f"{len(self.known) + len(new)} tiles")
        if len(self.frames) >= 65535:
            raise TooLargeError("frames", "at most 65535 frames per map (16-bit vote counts)", str(len(self.frames) + 1))
        t = self.tile
        for key in keys:
            tr, tc = key[0] * t, key[1] * t
            a0, a1 = max(fr.r0, tr), min(fr.r0 + h, tr + t)
            b0, b1 = max(fr.c0, tc), min(fr.c0 + w, tc + t)
            sl = (slice(a0 - fr.r0, a1 - fr.r0), slice(b0 - fr.c0, b1 - fr.c0))
            if not fr.observed[sl].any():
                continue
            arrays = self.tile_arrays(key, create=True)
            assert arrays is not None
            o, v = arrays
            o[a0 - tr:a1 - tr, b0 - tc:b1 - tc] += fr.observed[sl]
            v[:, a0 - tr:a1 - tr, b0 - tc:b1 - tc] += fr.votes[(slice(None), *sl)]
            self.changed_tiles.add(key)
        # every tile whose window meets the frame's sub-raster may trace differently now
        m = self.margin
        self.stale.update(self._keys_over(fr.r0 - m, fr.c0 - m, fr.r0 + h + m, fr.c0 + w + m))
        poly = footprint(pred.ego_pose, self.grid)
        ext = np.concatenate([poly.min(axis=0), poly.max(axis=0)])
        self.extent = ext if self.extent is None else np.concatenate(
            [np.minimum(self.extent[:2], ext[:2]), np.maximum(self.extent[2:], ext[2:])])
        self.frames.append(FrameRecord(pred.token, np.asarray(pred.ego_pose, float), timestamp))
        self.tokens.add(pred.token)
        self.version += 1
        return True

    # --- vectors -----------------------------------------------------------------------
    def decided(self, obs: np.ndarray, votes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(share (3, h, w) float32 with the min_votes rule applied, masks (3, h, w) bool)."""
        share = votes / np.maximum(obs, 1)[None].astype(np.float32)
        share[votes < self.min_votes] = 0.0
        # as the stitcher's argmax against a background of min_share - 1e-6
        return share, share > np.float32(self.min_share - 1e-6)

    def refresh(self) -> list[Key]:
        """Bring the pieces of every stale tile up to date; returns the tiles traced again."""
        traced = []
        for key in sorted(self.stale):
            if self._refresh_tile(key):
                traced.append(key)
        self.stale.clear()
        return traced

    def _refresh_tile(self, key: Key) -> bool:
        obs, votes, r0, c0 = self.window(key)
        share, masks = self.decided(obs, votes)
        digest = hashlib.blake2b(np.packbits(masks).tobytes(), digest_size=16).hexdigest()
        traced = digest != self.mask_hash.get(key)
        if traced:
            pieces = []
            for c in LINE_CLASSES:
                if masks[c - 1].any():
                    pieces += self._trace(key, c, masks[c - 1], r0, c0)
            self.mask_hash[key] = digest
        else:
            pieces = self.pieces.get(key, [])
        # confidences follow the shares even where the decided cells did not change
        res = self.res
        for p in pieces:
            col = np.floor(p.points[:, 0] / res).astype(np.int64) - c0
            row = np.floor(p.points[:, 1] / res).astype(np.int64) - r0
            ok = (row >= 0) & (row < share.shape[1]) & (col >= 0) & (col < share.shape[2])
            p.share_sum = float(share[p.cls - 1, row[ok], col[ok]].astype(np.float64).sum())
            p.share_n = int(ok.sum())
        if pieces:
            self.pieces[key] = pieces
        else:
            self.pieces.pop(key, None)
        self.changed_pieces.add(key)
        return traced

    def _trace(self, key: Key, cls: int, mask: np.ndarray, r0: int, c0: int) -> list[Piece]:
        """Vectorise class ``cls`` of a tile's window (cropped to its decided cells plus a
        pad) and clip the elements to the tile's square."""
        rows, cols = np.nonzero(mask.any(axis=1))[0], np.nonzero(mask.any(axis=0))[0]
        h, w = mask.shape
        a0, a1 = max(0, int(rows[0]) - _PAD), min(h, int(rows[-1]) + 1 + _PAD)
        b0, b1 = max(0, int(cols[0]) - _PAD), min(w, int(cols[-1]) + 1 + _PAD)
        sub = mask[a0:a1, b0:b1]
        res = self.res
        g = BEVGrid(res, xmin=(c0 + b0) * res, xmax=(c0 + b1) * res, ymin=(r0 + a0) * res, ymax=(r0 + a1) * res)
        logits = np.zeros((len(CLASSES), a1 - a0, b1 - b0), np.float32)
        logits[0] = 0.5
        logits[cls] = sub
        embedding = np.zeros((1, a1 - a0, b1 - b0), np.float32)  # one instance per class: linking decides
        found = vectorize(logits, embedding, None, g, **self.vectorize_params).elements
        t = self.tile
        box = (key[1] * t * res, (key[1] + 1) * t * res, key[0] * t * res, (key[0] + 1) * t * res)
        seams = (("v", key[1]), ("v", key[1] + 1), ("h", key[0]), ("h", key[0] + 1))
        out = []
        for e in found:
            for pts, ends in clip_polyline(e.points, box, seams):
                out.append(Piece(cls, pts, ends))
        return out

    def elements(self) -> list[MapElement]:
        """The map: the tiles' pieces joined across seams, in global metres, ordered by
        class and then by the tile of their first piece (deterministic)."""
        return join_pieces([(key, self.pieces[key]) for key in sorted(self.pieces)], self.tile * self.res,
                           self.join_m, float({**VECTORIZE_DEFAULTS, **self.vectorize_params}["min_length_m"]))

    def take_changes(self) -> tuple[set[Key], set[Key]]:
        """(tiles whose rasters changed, tiles whose pieces changed) since the last call;
        the store writes those, then calls ``evict`` (before: they stay in memory)."""
        out = (self.changed_tiles, self.changed_pieces)
        self.changed_tiles, self.changed_pieces = set(), set()
        return out

    def evict(self) -> None:
        """Hand the least recently used tiles back to the store (``max_resident_tiles``)."""
        self._evict()

    def raster(self, margin_cells: int = 2) -> tuple[np.ndarray, BEVGrid, np.ndarray, np.ndarray]:
        """(origin (2,), grid, observed, votes): the whole map's rasters over the box of the
        frames' footprints plus ``margin_cells`` (as the stitcher's ``StitchedMap``)."""
        if self.extent is None:
            raise InputError("frames", "at least one frame", "none")
        res = self.res
        lo = np.floor(self.extent[:2] / res).astype(np.int64) - margin_cells
        hi = np.ceil(self.extent[2:] / res).astype(np.int64) + margin_cells
        obs, votes = self.box(int(lo[1]), int(lo[0]), int(hi[1]), int(hi[0]))
        g = BEVGrid(res, xmin=0.0, xmax=float((hi[0] - lo[0]) * res), ymin=0.0, ymax=float((hi[1] - lo[1]) * res))
        return lo * res, g, obs, votes


def clip_polyline(xy: np.ndarray, box: tuple[float, float, float, float], seams) -> list[tuple[np.ndarray, tuple]]:
    """The parts of polyline ``xy`` inside ``box`` (xmin, xmax, ymin, ymax), each with, per
    end, the seam (of ``seams``: left, right, bottom, top) it was cut on, or None for the
    line's own end. A ring cut by the box gives the parts on either side of its start as one."""
    x0, x1, y0, y1 = box
    xy = np.asarray(xy, np.float64)
    inside = (xy[:, 0] >= x0) & (xy[:, 0] <= x1) & (xy[:, 1] >= y0) & (xy[:, 1] <= y1)
    if inside.all():
        return [(xy, (None, None))]
    out: list[tuple[list, list]] = []  # (points, [start seam, end seam])
    run: list[np.ndarray] = []
    start = None

    def side(p):
        d = [abs(p[0] - x0), abs(p[0] - x1), abs(p[1] - y0), abs(p[1] - y1)]
        return seams[int(np.argmin(d))]

    for i in range(len(xy) - 1):
        p, q = xy[i], xy[i + 1]
        d = q - p
        ta, tb, ok = 0.0, 1.0, True
        for num, den in ((p[0] - x0, -d[0]), (x1 - p[0], d[0]), (p[1] - y0, -d[1]), (y1 - p[1], d[1])):
            if den == 0:
                ok = ok and num >= 0
                continue
            if den < 0:
                ta = max(ta, num / den)
            else:
                tb = min(tb, num / den)
        if not ok or ta > tb:
            if run:
                out.append((run, [start, side(run[-1])]))
                run = []
            continue
        a, b = p + ta * d, p + tb * d
        if run and ta > 0:
            out.append((run, [start, side(run[-1])]))
            run = []
        if not run:
            run, start = [a], (None if (i == 0 and ta == 0) else side(a))
        if not np.array_equal(run[-1], b):
            run.append(b)
        if tb < 1.0:
            out.append((run, [start, side(b)]))
            run = []
    if run:
        out.append((run, [start, None]))
    ring = len(xy) > 3 and np.array_equal(xy[0], xy[-1])
    if ring and len(out) > 1 and out[0][1][0] is None and out[-1][1][1] is None:
        last = out.pop()
        out[0] = (last[0] + out[0][0][1:], [last[1][0], out[0][1][1]])
    res = []
    for pts, ends in out:
        a = np.array(pts)
        if len(a) >= 2 and length(a) > 0:
            res.append((a, (ends[0], ends[1])))
    return res


def join_pieces(tiles: list[tuple[Key, list[Piece]]], tile_m: float, join_m: float,
                min_length_m: float) -> list[MapElement]:
    """Join pieces of neighbouring tiles whose ends were cut on the same seam within
    ``join_m`` of each other (closest pairs first), into elements in global metres."""
    pieces: list[tuple[Key, Piece]] = [(k, p) for k, ps in tiles for p in ps]
    # cut ends per (class, seam): (position along the seam, piece index, end 0/1, tile)
    by_seam: dict[tuple, list[tuple[float, int, int, Key]]] = {}
    for i, (k, p) in enumerate(pieces):
        for e, seam in enumerate(p.ends):
            if seam is None:
                continue
            pt = p.points[0 if e == 0 else -1]
            by_seam.setdefault((p.cls, seam), []).append((float(pt[1] if seam[0] == "v" else pt[0]), i, e, k))
    link: dict[tuple[int, int], tuple[int, int]] = {}
    for (cls, seam), ends in sorted(by_seam.items(), key=lambda kv: (kv[0][0], kv[0][1])):
        ends.sort()
        pairs = []
        for a in range(len(ends)):
            for b in range(a + 1, len(ends)):
                if ends[b][0] - ends[a][0] > join_m:
                    break
                ka, kb = ends[a][3], ends[b][3]
                across = (ka[1] != kb[1]) if seam[0] == "v" else (ka[0] != kb[0])
                if across:
                    pairs.append((ends[b][0] - ends[a][0], a, b))
        for _, a, b in sorted(pairs):
            ea, eb = (ends[a][1], ends[a][2]), (ends[b][1], ends[b][2])
            if ea in link or eb in link:
                continue
            link[ea], link[eb] = eb, ea
    done = [False] * len(pieces)
    chains: list[tuple[int, int, np.ndarray]] = []

    def walk(i: int, e: int) -> tuple[list[np.ndarray], bool]:
        """Chain from piece i entered at its end e; returns the oriented point runs and
        whether the chain closed on itself."""
        runs, first = [], i
        while True:
            done[i] = True
            pts = pieces[i][1].points
            runs.append(pts if e == 0 else pts[::-1])
            nxt = link.get((i, 1 - e))
            if nxt is None:
                return runs, False
            i, e = nxt
            if i == first:
                return runs, True
            if done[i]:
                return runs, False

    order = sorted(range(len(pieces)), key=lambda i: (pieces[i][1].cls, i))
    for pass_ in (0, 1):  # chains from a free end first, then rings
        for i in order:
            if done[i]:
                continue
            if pass_ == 0:
                if (i, 0) not in link:
                    runs, ring = walk(i, 0)
                elif (i, 1) not in link:
                    runs, ring = walk(i, 1)
                else:
                    continue
            else:
                runs, ring = walk(i, 0)
            pts = runs[0]
            for r in runs[1:]:
                mid = (pts[-1] + r[0]) / 2
                pts = np.vstack([pts[:-1], mid[None], r[1:]])
            if ring:
                mid = (pts[-1] + pts[0]) / 2
                pts = np.vstack([mid[None], pts[1:-1], mid[None]])
            if len(pts) < 2 or length(pts) < min_length_m:
                continue
            chains.append((pieces[i][1].cls, i, pts))
    return _with_confidence(chains, pieces, link)


def _with_confidence(chains, pieces, link) -> list[MapElement]:
    """Elements from the joined chains, confidence = the mean vote share over the vertices
    of the chain's pieces (union-find over the links gives each chain's members)."""
    parent = list(range(len(pieces)))

    def find(a):
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    for (i, _), (j, _) in link.items():
        ri, rj = find(i), find(j)
        if ri != rj:
            parent[max(ri, rj)] = min(ri, rj)
    sums: dict[int, list[float]] = {}
    for i, (_, p) in enumerate(pieces):
        s = sums.setdefault(find(i), [0.0, 0])
        s[0] += p.share_sum
        s[1] += p.share_n
    out = []
    for cls, i, pts in sorted(chains, key=lambda c: (c[0], c[1])):
        s = sums[find(i)]
        conf = float(s[0] / s[1]) if s[1] else 0.0
        out.append(MapElement(cls, pts, conf, len(out) + 1))
    return out
