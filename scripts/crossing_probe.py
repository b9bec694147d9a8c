"""What makes a model predict pedestrian crossings on a dataset: the crossing cells of its
raster output (argmax) with both sensors, without the camera, without the LiDAR, and with
the LiDAR intensity changed (set to 0, to the frame's median, halved, doubled; the road's
returns alone or the others alone set to their median; each laser's gain removed), on every
``--stride``-th key frame; and a picture of the near field (0-45 m, forward up) per chosen
frame: the ground points' intensity in grey, the predicted crossings in blue, boundaries
in red; and how smooth the road's intensity is in space (``ground_intensity_correlation``)
and within a 0.5 m cell (``ground_cell_spread``); every class's cells under the intensity
changes (``class_cells``); with ``--sides-from`` a simulated dataroot, the LiDAR beyond a
few metres to the sides swapped between real and simulated key frames (``lateral_swap``),
and the real side ground brought in flattened, jittered, thinned, dark, shuffled or with the simulated
side ground's intensities (``side_ground_variants``).

    python scripts/crossing_probe.py --model models/superfusion-long.onnx \
        --dataroot ../shared/real-nuscenes [--stride 4] [--picture out.jpg --frames 0,8,13,20,30] \
        [--sides-from SIMULATED_DATAROOT --half-width 4]

A research probe for issue 33 (crossings predicted on real frames where none are painted);
it prints a JSON line of counts and writes no other file.
"""
from __future__ import annotations

import argparse
import dataclasses
import json

import numpy as np

INTENSITY_VARIANTS = ("as_read", "zero", "median", "half", "double", "ground_median", "above_ground_median")
GROUND_Z = (-2.4, -1.3)  # sensor-frame heights of the road under a roof LiDAR (metres)


def rings_of(reader, token: str, sweeps: int, min_distance: float) -> np.ndarray:
    """The laser (ring) index of each point ``reader.points`` returns for ``token``: the
    files' fifth column, read in the same order with the same filter."""
    from superfusion.datasets.nuscenes import load_pcd_bin

    out = []
    for k, sd in enumerate(reader.lidar_sweeps(token, sweeps)):
        path = reader.path(sd)
        if k > 0 and not path.is_file():
            continue
        raw = load_pcd_bin(path)
        if min_distance > 0:
            raw = raw[~((np.abs(raw[:, 0]) < min_distance) & (np.abs(raw[:, 1]) < min_distance))]
        out.append(raw[:, 4].astype(np.int64))
    return np.concatenate(out)


def laser_gains(reader, tokens) -> dict:
    """Each laser's gain on the road as the key sweeps show it: the median intensity of its
    ground returns ahead (x 4-40 m, |y| < 4 m, ``GROUND_Z``) over ``tokens``, divided by the
    median of its two neighbours on each side (so the fall with range, which neighbours
    share, cancels). Returns ring -> {"median", "gain", "points"} for rings with 200+ points."""
    from superfusion.datasets.nuscenes import load_pcd_bin

    per: dict[int, list[np.ndarray]] = {}
    for tok in tokens:
        raw = load_pcd_bin(reader.path(reader.key_sample_data(tok, "LIDAR_TOP")))
        x, y, z, it, ring = raw.T
        m = (x > 4) & (x < 40) & (np.abs(y) < 4) & (z > GROUND_Z[0]) & (z < GROUND_Z[1])
        for r in np.unique(ring[m]).astype(int):
            per.setdefault(int(r), []).append(it[m & (ring == r)])
    med = {r: float(np.median(np.concatenate(v))) for r, v in per.items() if sum(map(len, v)) >= 200}
    rings = sorted(med)
    out = {}
    for i, r in enumerate(rings):
        nb = [med[q] for q in rings[max(0, i - 2):i] + rings[i + 1:i + 3]]
        out[r] = {"median": med[r], "gain": round(med[r] / max(float(np.median(nb)), 1.0), 3),
                  "points": sum(map(len, per[r]))}
    return out


def with_intensity(frame, kind: str, divide_by: np.ndarray | None = None):
    """``frame`` with its LiDAR intensity (column 3) changed as ``kind`` says
    (``"laser_gain_removed"``: divided by ``divide_by``, each point's laser gain)."""
    from superfusion.evaluation.realism import GROUND_Z_M

    p = frame.points.copy()
    if kind == "laser_gain_removed":
        assert divide_by is not None
        p[:, 3] = np.clip(np.round(p[:, 3] / divide_by), 0, 255)
    elif kind == "zero":
        p[:, 3] = 0
    elif kind == "median":
        p[:, 3] = np.median(p[:, 3]) if len(p) else 0
    elif kind in ("ground_median", "above_ground_median"):  # one part flattened, the other as read
        ground = np.abs(p[:, 2]) < GROUND_Z_M
        part = ground if kind == "ground_median" else ~ground
        if part.any():
            p[part, 3] = np.median(p[part, 3])
    elif kind == "half":
        p[:, 3] = p[:, 3] * 0.5
    elif kind == "double":
        p[:, 3] = np.clip(p[:, 3] * 2, 0, 255)
    return dataclasses.replace(frame, points=p)


def ground_intensity_correlation(frames, cell: float = 0.5, lags=(1, 2, 4)) -> dict[str, float]:
    """How smooth the road's LiDAR intensity is in space: the returns of
    ``evaluation.realism.road_ahead`` binned into ``cell`` cells, the mean log(1 + intensity)
    of cells with 3+ points, minus each range row's median (the range falloff), correlated
    with the cell ``lag`` cells away (along x and y pooled); the mean over frames per lag in metres."""
    from superfusion.evaluation.realism import ROAD_AHEAD_M, road_ahead

    x0, x1, half = ROAD_AHEAD_M
    out: dict[int, list[float]] = {lag: [] for lag in lags}
    H, W = int(round((x1 - x0) / cell)), int(round(2 * half / cell))
    for f in frames:
        p = f.points[road_ahead(f.points)]
        i, j = ((p[:, 0] - x0) / cell).astype(int), ((p[:, 1] + half) / cell).astype(int)
        s, n = np.zeros((H, W)), np.zeros((H, W))
        np.add.at(s, (i, j), np.log1p(p[:, 3]))
        np.add.at(n, (i, j), 1)
        v = np.where(n >= 3, s / np.maximum(n, 1), np.nan)
        rows = ~np.all(np.isnan(v), axis=1)
        v[rows] -= np.nanmedian(v[rows], axis=1, keepdims=True)
        for lag in lags:
            for a, b in ((v[:-lag], v[lag:]), (v[:, :-lag], v[:, lag:])):
                k = ~np.isnan(a) & ~np.isnan(b)
                if k.sum() > 30:
                    out[lag].append(float(np.corrcoef(a[k], b[k])[0, 1]))
    return {f"{lag * cell:g} m": round(float(np.mean(c)), 3) for lag, c in out.items() if c}


def ground_cell_spread(frames, cell: float = 0.5) -> dict[str, float]:
    """How much the road's intensity varies WITHIN a ``cell`` cell
    (``evaluation.realism.cell_spreads``: per cell the standard deviation of log(1 +
    intensity) of its ground returns), pooled over the cells of all ``frames``: the median,
    the 90th percentile, and the cells counted."""
    from superfusion.evaluation.realism import cell_spreads

    a = np.concatenate([cell_spreads(f.points[:, :3], f.points[:, 3], cell) for f in frames] or [np.zeros(0)])
    if not len(a):
        return {"cells": 0}
    return {"cells": int(len(a)), "median": round(float(np.median(a)), 3), "p90": round(float(np.percentile(a, 90)), 3)}


def near_field_picture(frame, sem: np.ndarray, grid, crossing: int, boundary: int, metres: float = 45.0):
    """BGR picture of x in [0, metres) (forward up) at 0.125 m: ground points' intensity in
    grey (x4), the predicted crossings in blue and boundaries in red over it."""
    import cv2

    px = 0.125
    H, W = int(round((grid.xmax - grid.xmin) / px)), int(round((grid.ymax - grid.ymin) / px))
    p = frame.points[frame.points[:, 2] < 0.5]
    u = ((grid.ymax - p[:, 1]) / px).astype(int)
    v = ((grid.xmax - p[:, 0]) / px).astype(int)
    k = (u >= 0) & (u < W) & (v >= 0) & (v < H)
    canvas = np.zeros((H, W), np.float32)
    np.maximum.at(canvas, (v[k], u[k]), p[k, 3])
    img = cv2.cvtColor(np.clip(canvas * 4, 0, 255).astype(np.uint8), cv2.COLOR_GRAY2BGR)
    up = np.flipud(np.fliplr(sem.T))  # rows: x from far to near; columns: y from left to right
    over = img.copy()
    for cls, colour in ((crossing, (255, 120, 0)), (boundary, (0, 0, 200))):
        mask = cv2.resize((up == cls).astype(np.uint8), (W, H), interpolation=cv2.INTER_NEAREST) > 0
        over[mask] = colour
    img = cv2.addWeighted(img, 0.6, over, 0.4, 0)
    return img[H - int(round(metres / px)):]


def lateral_swap(infer_cells, frames, others, half_width: float = 4.0, seed: int = 0) -> dict[str, int]:
    """Which part of the LiDAR sweep draws the crossings: crossing cells (``infer_cells(frame,
    points)``) over pairs of frames (``frames`` and ``others``, e.g. real and simulated key
    sweeps), with the points beyond ``half_width`` metres to either side (|y| in the ego frame)
    swapped between the two, and with them removed. ``ground`` / ``above``: only the other
    frame's ground returns (|z| < ``GROUND_Z_M``) or only the rest are brought in. The other
    frame's side ground is also brought in changed (``side_ground_variants``): ``flat``, each
    side's heights set to that side's median (no unevenness); ``jitter``, every point moved
    by N(0, 0.5 m) in x and y (no ring arcs); ``sparse``, every second point (half the
    density); ``dark``, intensity 0; ``shuffled``, the intensities permuted among the
    points; ``other_intensity``, each intensity replaced by the other frame's side-ground
    intensity of the same rank (its distribution, this arrangement)."""
    from superfusion.evaluation.realism import GROUND_Z_M

    out: dict[str, int] = dict.fromkeys(("as_read", "other_as_read", "own_centre_other_sides", "other_centre_own_sides",
                         "own_centre_only", "other_centre_only", "other_centre_own_ground_sides",
                         "other_centre_own_above_sides"), 0)
    rng = np.random.default_rng(seed)
    for f, g in zip(frames, others):
        a, b = f.points, g.points
        ca, cb = np.abs(a[:, 1]) <= half_width, np.abs(b[:, 1]) <= half_width
        ground = np.abs(a[:, 2]) < GROUND_Z_M
        out["as_read"] += infer_cells(f, a)
        out["other_as_read"] += infer_cells(g, b)
        out["own_centre_other_sides"] += infer_cells(f, np.concatenate([a[ca], b[~cb]]))
        out["other_centre_own_sides"] += infer_cells(g, np.concatenate([b[cb], a[~ca]]))
        out["own_centre_only"] += infer_cells(f, a[ca])
        out["other_centre_only"] += infer_cells(g, b[cb])
        out["other_centre_own_ground_sides"] += infer_cells(g, np.concatenate([b[cb], a[~ca & ground]]))
        out["other_centre_own_above_sides"] += infer_cells(g, np.concatenate([b[cb], a[~ca & ~ground]]))
        other_ground = np.abs(b[:, 2]) < GROUND_Z_M
        for name, side in side_ground_variants(a[~ca & ground], rng, b[~cb & other_ground]).items():
            out[f"other_centre_own_ground_sides_{name}"] = (out.get(f"other_centre_own_ground_sides_{name}", 0)
                                                          + infer_cells(g, np.concatenate([b[cb], side])))
    return out


def side_ground_variants(side: np.ndarray, rng: np.random.Generator,
                         other: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """The side ground points ``side`` (x, y, z, intensity, ...) changed one way each:
    ``flat`` (each side's z set to its median), ``jitter`` (x and y moved by N(0, 0.5 m)),
    ``sparse`` (every second point), ``dark`` (intensity 0), ``shuffled`` (the intensities
    permuted among the points: this distribution, no arrangement) and, given ``other`` (another
    frame's side ground), ``other_intensity``: each intensity replaced by the value of the
    same rank among ``other``'s (quantile matching: ``other``'s distribution, ``side``'s
    arrangement)."""
    flat = side.copy()
    for left in (True, False):
        m = (flat[:, 1] > 0) == left
        if m.any():
            flat[m, 2] = np.median(flat[m, 2])
    jitter = side.copy()
    jitter[:, :2] += rng.normal(0.0, 0.5, (len(side), 2)).astype(side.dtype)
    dark = side.copy()
    dark[:, 3] = 0
    shuffled = side.copy()
    shuffled[:, 3] = rng.permutation(side[:, 3])
    out = {"flat": flat, "jitter": jitter, "sparse": side[::2], "dark": dark, "shuffled": shuffled}
    if other is not None and len(other) and len(side):
        matched = side.copy()
        rank = np.argsort(np.argsort(side[:, 3], kind="stable"), kind="stable")
        q = (rank + 0.5) / len(side)
        matched[:, 3] = np.quantile(other[:, 3], q).astype(side.dtype)
        out["other_intensity"] = matched
    return out


CAMERA_VARIANTS = ("blur4", "blur12", "gray", "half_contrast", "denoised", "swap_rb", "cool", "warm")
#: the white balances of ``camera_variants``: gains on (R, G, B). ``cool`` turns the real scene's warm
#: grey asphalt (about 142 / 136 / 129) neutral; ``warm`` gives a colourless simulated road about that cast
WHITE_BALANCES = {"cool": (0.905, 0.95, 1.0), "warm": (1.05, 1.0, 0.9)}
#: the image bands of the occlusion probe: ground distance ahead (metres) of their lower and upper
#: rows; "above" is everything above the row of the ground 90 m ahead (sky, buildings, far cars)
CAMERA_BANDS = (("0-15 m", 0.0, 15.0), ("15-30 m", 15.0, 30.0), ("30-60 m", 30.0, 60.0),
                ("60-90 m", 60.0, 90.0), ("above", 90.0, None))


def camera_variants(image: np.ndarray, other: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """The RGB ``image`` changed one way each, at its own size: ``blur4`` / ``blur12`` (Gaussian,
    sigma 4 and 12 px: the fine texture gone, then the small structures too), ``gray`` (the
    luminance in all three channels), ``half_contrast`` (every pixel halfway to the image mean),
    ``denoised`` (a 7 px median filter: grain and fine texture gone, edges kept), ``swap_rb`` (red
    and blue exchanged), ``cool`` and ``warm`` (``WHITE_BALANCES``: the road's tint, docs/realism.md
    "The colour of the road"); given ``other``
    (another camera's image, e.g. a simulated one): ``other_colours``, each channel's values
    replaced by ``other``'s of the same rank (quantile matching: its distribution, this
    picture), and ``other_image``, ``other`` itself resized to this size."""
    import cv2

    from superfusion.export.augment import scale_channels

    img = image.astype(np.float32)
    out = {"blur4": cv2.GaussianBlur(image, (0, 0), 4), "blur12": cv2.GaussianBlur(image, (0, 0), 12)}
    lum = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    out["gray"] = np.repeat(lum[:, :, None], 3, axis=2)
    out["half_contrast"] = np.clip(0.5 * (img + img.mean(axis=(0, 1))), 0, 255).round().astype(np.uint8)
    out["denoised"] = cv2.medianBlur(image, 7)
    out["swap_rb"] = np.ascontiguousarray(image[:, :, ::-1])
    for name, gains in WHITE_BALANCES.items():
        out[name] = scale_channels(image, gains)
    if other is not None:
        matched = np.empty_like(image)
        for c in range(3):
            v = image[:, :, c].ravel()
            rank = np.empty(len(v), np.int64)
            rank[np.argsort(v, kind="stable")] = np.arange(len(v))
            pool = np.sort(other[:, :, c].ravel())  # the value of the same rank (nearest), not interpolated
            matched[:, :, c] = pool[(2 * rank + 1) * len(pool) // (2 * len(v))].reshape(image.shape[:2])
        out["other_colours"] = matched
        out["other_image"] = cv2.resize(other, (image.shape[1], image.shape[0]), interpolation=cv2.INTER_AREA)
    return out


def ground_row(calibration, distance_m: float) -> float:
    """The image row of the ground ``distance_m`` straight ahead (``runtime.preprocess.ground_row``)
    for a frame's ``calibration``."""
    from superfusion.runtime.preprocess import ground_row as row

    return row(calibration.intrinsics, calibration.cam_to_ego, distance_m)


def camera_tiles(calibration, shape: tuple[int, ...], columns: int = 3) -> list[tuple[str, slice, slice]]:
    """The occlusion probe's tiles of an image of ``shape``: each of ``CAMERA_BANDS`` (rows
    between the ground rows of its two distances; "above", rows above 90 m's) cut into
    ``columns`` equal columns, named "<band> <left|centre|right>" (three columns) or
    "<band> c<k>"; bands outside the image are left out."""
    H, W = shape[:2]
    names = ("left", "centre", "right") if columns == 3 else tuple(f"c{k}" for k in range(columns))
    out = []
    for band, near, far in CAMERA_BANDS:
        bottom = H if near == 0 else ground_row(calibration, near)
        top = 0.0 if far is None else ground_row(calibration, far)
        r0, r1 = int(np.clip(round(top), 0, H)), int(np.clip(round(bottom), 0, H))
        if r1 - r0 < 2:
            continue
        for k, name in enumerate(names):
            out.append((f"{band} {name}", slice(r0, r1), slice(k * W // columns, (k + 1) * W // columns)))
    return out


OCCLUSION_SIGMA = 25.0  # px of the camera image: the blur that takes a tile's structure away


def occluded(image: np.ndarray, rows: slice, cols: slice, blurred: np.ndarray | None = None) -> np.ndarray:
    """``image`` with one tile replaced by its heavy blur (``blurred``: the whole image's Gaussian
    blur, sigma ``OCCLUSION_SIGMA``, computed here when not given): the tile keeps its colours and
    its light, and loses its structure."""
    import cv2

    if blurred is None:
        blurred = cv2.GaussianBlur(image, (0, 0), OCCLUSION_SIGMA)
    out = image.copy()
    out[rows, cols] = blurred[rows, cols]
    return out


def horizon_variants(frame, other: np.ndarray | None = None, distance_m: float = 90.0) -> dict[str, np.ndarray]:
    """The image of ``frame`` cut at the row of the ground ``distance_m`` ahead (``ground_row``):
    ``above_blurred``, everything above it (sky, buildings, far traffic) heavily blurred
    (``runtime.preprocess.blur_above_ground_row``, sigma 25 px: what ``ModelConfig.horizon_blur``
    does to the network's image, at the camera's size), and given ``other`` (another
    camera's image, resized to this size): ``above_from_other``, the rows above the cut taken
    from ``other``, and ``below_from_other``, the rows below it; ``gray_above`` and
    ``gray_below``: the rows above or below the cut without their colour (the luminance)."""
    import cv2

    from superfusion.runtime.preprocess import blur_above_ground_row

    img, cal = frame.image, frame.calibration
    H, W = img.shape[:2]
    cut = int(np.clip(np.ceil(ground_row(cal, distance_m)), 0, H))
    out = {"above_blurred": blur_above_ground_row(img, cal.intrinsics, cal.cam_to_ego, distance_m, OCCLUSION_SIGMA)}
    gray = np.repeat(cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)[:, :, None], 3, axis=2)
    out["gray_above"], out["gray_below"] = img.copy(), img.copy()
    out["gray_above"][:cut], out["gray_below"][cut:] = gray[:cut], gray[cut:]
    if other is not None:
        o = cv2.resize(other, (W, H), interpolation=cv2.INTER_AREA)
        above, below = img.copy(), img.copy()
        above[:cut], below[cut:] = o[:cut], o[cut:]
        out["above_from_other"], out["below_from_other"] = above, below
    return out


def upward_rows(K: np.ndarray, cam_to_ego: np.ndarray, config) -> np.ndarray:
    """(D * h_f * w_f,) bool over the frustum points (``runtime.frustum`` order): those on image
    rows whose centre rays point upward (above the horizon), at every depth."""
    from superfusion.runtime.frustum import frustum_points_ego

    P = frustum_points_ego(K, cam_to_ego, config)  # (D, h_f, w_f, 3)
    up = P[-1, :, :, 2] > P[0, :, :, 2]
    return np.broadcast_to(up[None], P.shape[:3]).reshape(-1)


def lift_without(inputs: dict[str, np.ndarray], drop: np.ndarray) -> dict[str, np.ndarray]:
    """The network inputs of one frame with the frustum points ``drop`` (bool over the depth
    probabilities' flat index) left out of the lift: their features reach no BEV cell. The
    other points keep their cells and their order (``runtime.frustum``'s contract)."""
    di, fi = inputs["frustum_depth_index"], inputs["frustum_feature_index"]
    bounds, cell_map = inputs["frustum_bounds"], inputs["frustum_cell_map"]
    n_seg = len(bounds) - 1
    cell_of_seg = np.empty(n_seg, np.int64)
    used = np.flatnonzero(cell_map < n_seg)
    cell_of_seg[cell_map[used]] = used
    cell = np.repeat(cell_of_seg, np.diff(bounds))
    keep = ~drop[di]
    di, fi, cell = di[keep], fi[keep], cell[keep]
    starts = np.flatnonzero(np.r_[True, cell[1:] != cell[:-1]]) if len(cell) else np.zeros(0, np.int64)
    new_map = np.full(len(cell_map), len(starts), np.int64)
    new_map[cell[starts]] = np.arange(len(starts))
    return {**inputs, "frustum_depth_index": di, "frustum_feature_index": fi,
            "frustum_bounds": np.r_[starts, len(cell)].astype(np.int64), "frustum_cell_map": new_map}


def tile_crossings(class_cells, frame, columns: int = 3) -> dict[str, int]:
    """Crossing cells of ``frame`` (``class_cells``, the argmax raster's count per class) with each
    of ``camera_tiles`` occluded in turn."""
    import dataclasses

    import cv2

    from superfusion.runtime.types import CLASSES

    crossing = CLASSES.index("ped_crossing")
    blurred = cv2.GaussianBlur(frame.image, (0, 0), OCCLUSION_SIGMA)  # once for every tile
    return {name: int(class_cells(dataclasses.replace(frame, image=occluded(frame.image, rows, cols, blurred)))[crossing])
            for name, rows, cols in camera_tiles(frame.calibration, frame.image.shape, columns)}


def camera_probe(class_cells, frames, others=None, columns: int = 3) -> dict:
    """What in the image draws the crossings: over ``frames``, the cells of each class
    (``class_cells(frame)``, the argmax raster) with the image as read and with each of
    ``camera_variants`` and ``horizon_variants`` (``others``: a simulated frame per frame, for
    ``other_colours``, ``other_image`` and the halves from it), and the crossing cells with each
    of ``camera_tiles`` occluded (its structure blurred away), so the drop per tile says where in the picture the cue lies."""
    import dataclasses

    from superfusion.runtime.types import CLASSES

    crossing = CLASSES.index("ped_crossing")
    cells: dict[str, np.ndarray] = {}
    tiles: dict[str, int] = {}
    for k, f in enumerate(frames):
        other = None if others is None else others[k].image
        variants = {"as_read": f.image, **camera_variants(f.image, other), **horizon_variants(f, other)}
        for name, img in variants.items():
            cells[name] = cells.get(name, 0) + class_cells(dataclasses.replace(f, image=img))
        for name, n in tile_crossings(class_cells, f, columns).items():
            tiles[name] = tiles.get(name, 0) + n
    return {"frames": len(frames),
            "crossing_cells": {k: int(v[crossing]) for k, v in cells.items()},
            "class_cells": {k: dict(zip(CLASSES, map(int, v))) for k, v in cells.items()},
            "tile_occluded_crossing_cells": tiles}


def camera_picture(frame, sem: np.ndarray, grid, crossing: int, tiles: dict[str, int] | None = None,
                   base: int | None = None, width: int = 800) -> np.ndarray:
    """BGR camera view ``width`` px wide: the centres of the predicted crossing cells (``sem``,
    the argmax raster on ``grid``) projected onto the ground (ego z = 0) as blue dots, and, given
    ``tiles`` (crossing cells with each of ``camera_tiles`` occluded) and ``base`` (as read), each
    tile shaded red by the share of the crossing cells its occlusion removed."""
    import cv2

    from superfusion.runtime.preprocess import project_to_image

    img = cv2.cvtColor(frame.image, cv2.COLOR_RGB2BGR)
    if tiles and base:
        over = img.copy()
        for name, rows, cols in camera_tiles(frame.calibration, img.shape):
            share = float(np.clip((base - tiles.get(name, base)) / base, 0, 1))
            over[rows, cols] = (over[rows, cols] * (1 - share) + np.array([0, 0, 255]) * share).astype(np.uint8)
            cv2.rectangle(over, (cols.start, rows.start), (cols.stop - 1, rows.stop - 1), (255, 255, 255), 1)
            cv2.putText(over, f"{100 * share:.0f}%", (cols.start + 6, max(rows.start + 28, 28)),
                        cv2.FONT_HERSHEY_SIMPLEX, 0.9, (255, 255, 255), 2)
        img = cv2.addWeighted(img, 0.6, over, 0.4, 0)
    rows, cols = np.nonzero(sem == crossing)  # sem is (H, W): rows along y, columns along x
    if len(rows):
        xy = grid.pixel_to_ego(np.stack([cols, rows], 1))
        uv, depth = project_to_image(np.c_[xy, np.zeros(len(xy))], frame.calibration.intrinsics,
                                     frame.calibration.cam_to_ego)
        H, W = img.shape[:2]
        for (u, v), d in zip(uv, depth):
            if d > 1 and 0 <= u < W and 0 <= v < H:
                cv2.circle(img, (int(u), int(v)), 3, (255, 120, 0), -1)
    s = width / img.shape[1]
    return cv2.resize(img, (width, int(round(img.shape[0] * s))), interpolation=cv2.INTER_AREA)


def spaced_frames(reader, n: int, **options) -> list:
    """Up to ``n`` key frames of ``reader`` spread evenly over its samples (key sweep only)."""
    tokens = reader.sample_tokens()
    return [reader.frame(t, sweeps=0, skip_missing_sweeps=True, **options)
            for t in tokens[::max(1, len(tokens) // n)]][:n]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=(__doc__ or "").split("\n\n")[0])
    ap.add_argument("--model", required=True)
    ap.add_argument("--dataroot", required=True)
    ap.add_argument("--version", default="v1.0-mini")
    ap.add_argument("--stride", type=int, default=4, help="every n-th key frame")
    ap.add_argument("--picture", default=None, help="write the near-field pictures here (.jpg / .png)")
    ap.add_argument("--frames", default="0,8,13,20,30", help="key frame indices of the picture")
    ap.add_argument("--sides-from", default=None,
                    help="a simulated dataroot: also swap the LiDAR beyond --half-width m to the sides between "
                         "its key frames and these (``lateral_swap``)")
    ap.add_argument("--half-width", type=float, default=4.0)
    ap.add_argument("--sides-picture", default=None,
                    help="with --sides-from: write the near field of the first --frames pair here, as read and "
                         "with the sides swapped (real, real centre + simulated sides, simulated, simulated "
                         "centre + real sides)")
    ap.add_argument("--camera", action="store_true",
                    help="also probe the image (``camera_probe``: blur, grey, contrast, median filter, colour (red and "
                         "blue swapped, a cool and a warm white balance, grey above or below the 90 m row), and with "
                         "--sides-from the simulated frames' colours and images; each image tile occluded)")
    ap.add_argument("--camera-picture", default=None,
                    help="with --camera: write the camera views of --frames here, crossing cells projected onto "
                         "the ground and each tile shaded by the share of them its occlusion removes")
    ap.add_argument("--camera-only", action="store_true",
                    help="with --camera: leave the LiDAR probe out (its keys are empty or null)")
    args = ap.parse_args(argv)
    if args.camera_only and not args.camera:
        ap.error("--camera-only needs --camera")

    from superfusion.datasets.nuscenes import DEFAULT_MIN_DISTANCE, NuScenesReader
    from superfusion.runtime.engine import Engine
    from superfusion.runtime.preprocess import ablate
    from superfusion.runtime.types import CLASSES

    crossing, boundary = CLASSES.index("ped_crossing"), CLASSES.index("boundary")
    reader = NuScenesReader(args.dataroot, args.version)
    engine = Engine(args.model, threads=1)
    tokens = reader.sample_tokens()

    def read(tok):
        return reader.frame(tok, sweeps=engine.sweeps, skip_missing_sweeps=True, **engine.frame_options)

    def class_cells(frame) -> np.ndarray:
        """Cells of each class (CLASSES order, background first) in the argmax raster."""
        return np.bincount(engine.infer(frame)[0]["semantic"].argmax(0).ravel(), minlength=len(CLASSES))

    def crossing_cells(frame) -> int:
        return int(class_cells(frame)[crossing])

    picked = tokens[::args.stride]
    counts: dict = {}
    classes: dict = {}
    correlation = spread = swap = gains = None
    if not args.camera_only:
        gains = laser_gains(reader, tokens)
        counts = {k: 0 for k in ("both", "no_camera", "no_lidar", *(f"intensity_{v}" for v in INTENSITY_VARIANTS[1:]),
                                 "intensity_laser_gain_removed")}
        # every class's cells too: a change that only turns crossings into another class is no cue removed
        classes = {k: np.zeros(len(CLASSES), np.int64) for k in ("both", *(f"intensity_{v}" for v in INTENSITY_VARIANTS[1:]))}
        for tok in picked:
            f = read(tok)
            ring = rings_of(reader, tok, engine.sweeps, engine.frame_options.get("min_distance", DEFAULT_MIN_DISTANCE))
            assert len(ring) == len(f.points), (len(ring), len(f.points))
            table = np.ones(int(ring.max()) + 1 if len(ring) else 1)
            for r, g in gains.items():
                if r < len(table):
                    table[r] = g["gain"]
            counts["intensity_laser_gain_removed"] += crossing_cells(with_intensity(f, "laser_gain_removed", table[ring]))
            counts["both"] += crossing_cells(f)
            counts["no_camera"] += crossing_cells(ablate(f, "camera"))
            counts["no_lidar"] += crossing_cells(ablate(f, "lidar"))
            classes["both"] += class_cells(f)
            for kind in INTENSITY_VARIANTS[1:]:
                cells = class_cells(with_intensity(f, kind))
                classes[f"intensity_{kind}"] += cells
                counts[f"intensity_{kind}"] += int(cells[crossing])
        correlation = ground_intensity_correlation(reader.frame(t, sweeps=0, skip_missing_sweeps=True)
                                                   for t in tokens[::3])
        spread = ground_cell_spread(reader.frame(t, sweeps=0, skip_missing_sweeps=True) for t in tokens[::3])
        swap = None
        if args.sides_from:
            others = spaced_frames(NuScenesReader(args.sides_from, args.version), len(picked), **engine.frame_options)

            def infer_cells(frame, points) -> int:
                return crossing_cells(dataclasses.replace(frame, points=points))

            swap = {"half_width_m": args.half_width, "frames": len(others),
                    **lateral_swap(infer_cells, [read(t) for t in picked[:len(others)]], others, args.half_width)}
            if args.sides_picture:
                import cv2

                i = int(args.frames.split(",")[0])
                f, g = read(tokens[i]), others[min(i // args.stride, len(others) - 1)]
                ca, cb = np.abs(f.points[:, 1]) <= args.half_width, np.abs(g.points[:, 1]) <= args.half_width
                tiles = []
                for fr, pts in ((f, f.points), (f, np.concatenate([f.points[ca], g.points[~cb]])),
                                (g, g.points), (g, np.concatenate([g.points[cb], f.points[~ca]]))):
                    fr = dataclasses.replace(fr, points=pts)
                    tiles.append(near_field_picture(fr, engine.infer(fr)[0]["semantic"].argmax(0), engine.grid,
                                                    crossing, boundary))
                cv2.imwrite(args.sides_picture, np.concatenate(tiles, axis=1))
    camera = None
    if args.camera:
        sims = spaced_frames(NuScenesReader(args.sides_from, args.version), len(picked)) if args.sides_from else None
        real = [read(t) for t in picked]
        if sims is not None:
            real = real[:len(sims)]
        camera = camera_probe(class_cells, real, sims)
        from superfusion.runtime.preprocess import network_image

        lifted = 0  # the view above the horizon kept in the image and out of the lift
        for f in real:
            inputs = engine.prepare(f)
            _, K = network_image(f.image, f.calibration.intrinsics, engine.config.image_size,
                                 engine.config.image_crop, engine.config.preprocessing)
            sem = engine.run(lift_without(inputs, upward_rows(K, f.calibration.cam_to_ego, engine.config)))["semantic"]
            lifted += int((sem[0].argmax(0) == crossing).sum())
        camera["crossing_cells"]["upward_rows_not_lifted"] = lifted
        if args.camera_picture:
            import cv2

            tiles = []
            for i in (int(s) for s in args.frames.split(",")):
                f = read(tokens[i])
                sem = engine.infer(f)[0]["semantic"].argmax(0)
                tiles.append(camera_picture(f, sem, engine.grid, crossing, tile_crossings(class_cells, f),
                                            int((sem == crossing).sum())))
            cv2.imwrite(args.camera_picture, np.concatenate(tiles, axis=0))
    print(json.dumps({"frames": len(picked), "crossing_cells": counts, "camera": camera,
                      "class_cells": {k: dict(zip(CLASSES, map(int, v))) for k, v in classes.items()},
                      "lateral_swap": swap,
                      "ground_intensity_correlation": correlation, "ground_cell_spread": spread,
                      "laser_gains": None if gains is None else {r: g["gain"] for r, g in gains.items()}}))
    if args.picture:
        import cv2

        tiles = []
        for i in (int(s) for s in args.frames.split(",")):
            f = read(tokens[i])
            tiles.append(near_field_picture(f, engine.infer(f)[0]["semantic"].argmax(0), engine.grid,
                                            crossing, boundary))
        cv2.imwrite(args.picture, np.concatenate(tiles, axis=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
