"""How close a simulated dataset is to real sensor data: LiDAR, camera and terrain
statistics of two nuScenes-format dataroots side by side (``superfusion realism``).

Every statistic is computed per key frame (LIDAR_TOP key sweep, CAM_FRONT image) and
summarised by its median over the frames (spreads: p90 - p10 over the frames; the
within-scene spreads take p90 - p10 over each scene's frames, then the median over the
scenes, so that a one-scene real extract is compared with scenes, not with the differences
between scenes). Frames:
LiDAR counts use the raw file (sensor frame) for what is stored and the ego frame for
where points land; "ground" is |z| < 0.25 m in the ego frame (origin on the ground).
Each row of the table gets the ratio sim / real and a verdict: within 0.67-1.5 (0.5-2
for the sparse far-range counts), JPEG quality within 6, intensities integers. Works on
partial tables (no sweeps, no map) such as a one-scene extract.

One real scene pins each statistic only so far: ``bootstrap_intervals`` gives the real
value's 90 % interval by resampling its key frames in blocks of consecutive frames (a
moving-block bootstrap within each scene, since neighbouring frames are alike), and a row
out of its band is marked "within the real noise" when the simulated value lies inside
the band around that interval (band low x interval low .. band high x interval high).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from superfusion.runtime.geometry import transform_points

#: the camera road bands of the marking-contrast rows (metres ahead). Like the LiDAR rows'
#: 60-90 m and 50-90 m, these are the realism table's own measurement ranges, named in its
#: rows and in the real reference values (docs/realism.md), not the BEV extent: a model on
#: another extent leaves them as they are
BANDS_M = ((10.0, 30.0), (30.0, 60.0), (60.0, 90.0))
RANGE_BINS_M = tuple(range(0, 110, 10))
SCENE_MIN_FRAMES = 5  # a scene's within-scene spread needs this many of the compared frames
BOOT_REPS = 1000  # bootstrap resamples of the real frames
BOOT_BLOCK = 5  # key frames a bootstrap block (2.5 s at 2 Hz)
BOOT_LEVEL = 0.9  # the real value's interval: p5 - p95 of the resampled statistics

# IJG's quality-50 luminance quantisation table (ITU-T T.81 Annex K), natural order
_STD_LUMA = np.array([
    16, 11, 10, 16, 24, 40, 51, 61, 12, 12, 14, 19, 26, 58, 60, 55, 14, 13, 16, 24, 40, 57, 69, 56,
    14, 17, 22, 29, 51, 87, 80, 62, 18, 22, 37, 56, 68, 109, 103, 77, 24, 35, 55, 64, 81, 104, 113, 92,
    49, 64, 78, 87, 103, 121, 120, 101, 72, 92, 95, 98, 112, 100, 103, 99], np.float64)
_ZIGZAG = np.array([
    0, 1, 8, 16, 9, 2, 3, 10, 17, 24, 32, 25, 18, 11, 4, 5, 12, 19, 26, 33, 40, 48, 41, 34, 27, 20, 13, 6, 7, 14,
    21, 28, 35, 42, 49, 56, 57, 50, 43, 36, 29, 22, 15, 23, 30, 37, 44, 51, 58, 59, 52, 45, 38, 31, 39, 46, 53, 60,
    61, 54, 47, 55, 62, 63])


@dataclass(frozen=True)
class Row:
    """One statistic of the table: its key, what people read, and how it is judged."""

    key: str
    label: str
    kind: str = "ratio"  # ratio (0.67-1.5) | sparse (0.5-2) | jpeg (within 6) | flag (sim must be true) | info


ROWS = (
    Row("lidar_stored", "LiDAR points stored per file", "info"),
    Row("lidar_valid", "valid LiDAR points (outside the 1 m box)"),
    Row("lidar_far_60_90", "points at x 60-90 m, |y| < 15 m, any height", "sparse"),
    Row("ground_30_50", "ground points (|z| < 0.25 m) at x 30-50 m", "sparse"),
    Row("ground_50_90", "ground points (|z| < 0.25 m) at x 50-90 m", "sparse"),
    Row("pitch_spread_deg", "spread (p90-p10) of the near-ground pitch across frames (deg)"),
    Row("roll_spread_deg", "spread (p90-p10) of the near-ground roll across frames (deg)"),
    Row("pitch_scene_spread_deg", "within-scene pitch spread (median over scenes of p90-p10, deg)"),
    Row("roll_scene_spread_deg", "within-scene roll spread (median over scenes of p90-p10, deg)"),
    Row("intensity_p50", "intensity median"),
    Row("intensity_p99", "intensity p99"),
    Row("intensity_max", "intensity max"),
    Row("intensity_integer", "intensities are integers 0-255", "flag"),
    Row("road_cell_spread", "road intensity spread within a 0.5 m cell (median std of log(1 + i), x 3-30 m)"),
    Row("side_ground_intensity_4_8", "intensity median of the ground beside the road, |y| 4-8 m (x 3-30 m)"),
    Row("side_ground_intensity_8_16", "intensity median of the ground beside the road, |y| 8-16 m (x 3-30 m)"),
    Row("side_bright_arcs_2m", "share of the bright (>= 30) ground returns beside the road (|y| 4-16 m, x 3-30 m) "
        "in arcs along their ring 2 m or longer"),
    Row("jpeg_quality", "CAM_FRONT JPEG quality (IJG estimate)", "jpeg"),
    Row("saturation", "mean HSV saturation (0-255)"),
    Row("noise_sigma", "noise sigma (Immerkaer, grey levels)"),
    Row("luminance_mean", "luminance mean"),
    Row("luminance_std", "luminance std"),
    Row("gradient_energy", "gradient energy (mean |Sobel| of luminance)"),
    Row("marking_contrast_10_30", "marking contrast on the road 10-30 m (p98 - p50 luminance)"),
    Row("marking_contrast_30_60", "marking contrast on the road 30-60 m"),
    Row("marking_contrast_60_90", "marking contrast on the road 60-90 m"),
    Row("road_saturation_10_30", "colour of the road 10-30 m (median HSV saturation, 0-255)"),
)


def jpeg_quality(data: bytes) -> float:
    """IJG quality (1-100) whose luminance table best matches the first DQT of a JPEG
    file; NaN when the file holds none (e.g. a PNG)."""
    i = data.find(b"\xff\xdb")
    if i < 0 or len(data) < i + 5 + 64:
        return float("nan")
    pq_tq = data[i + 4]
    if pq_tq >> 4:  # 16-bit tables: not produced by common encoders
        return float("nan")
    table_zz = np.frombuffer(data[i + 5:i + 5 + 64], np.uint8).astype(np.float64)
    std_zz = _STD_LUMA[_ZIGZAG]
    best, err = 50, math.inf
    for q in range(1, 101):
        s = 5000.0 / q if q < 50 else 200.0 - 2.0 * q
        t = np.clip(np.floor((std_zz * s + 50.0) / 100.0), 1, 255)
        e = float(np.abs(t - table_zz).sum())
        if e < err:
            best, err = q, e
    return float(best)


def noise_sigma(grey: np.ndarray) -> float:
    """Immerkaer's fast noise estimate (grey levels) of a grey image."""
    g = grey.astype(np.float64)
    k = np.array([[1, -2, 1], [-2, 4, -2], [1, -2, 1]], np.float64)
    conv = cv2.filter2D(g, -1, k)[1:-1, 1:-1]
    H, W = g.shape
    return float(np.sqrt(np.pi / 2) * np.abs(conv).sum() / (6.0 * (W - 2) * (H - 2)))


def ground_plane(points_ego: np.ndarray, refits: int = 3) -> tuple[float, float]:
    """(pitch, roll) in degrees of the plane z = a + b x + c y fitted to the near ground
    (x 5-25 m, |y| < 10 m, |z| < 0.5 m); NaN with too few points. The least-squares plane is
    refitted ``refits`` times to the points within max(5 cm, 3 x the median |residual|) of it,
    so that kerbs, raised sidewalks, low objects and vegetation near the ground (about 15 %
    of those points, real or simulated) do not tilt it (``refits=0``: the plain fit, which
    the tables of physics 1-6 in docs/realism.md used)."""
    p = points_ego
    m = (p[:, 0] > 5) & (p[:, 0] < 25) & (np.abs(p[:, 1]) < 10) & (np.abs(p[:, 2]) < 0.5)
    if m.sum() < 50:
        return float("nan"), float("nan")
    A = np.c_[np.ones(int(m.sum())), p[m, 0], p[m, 1]]
    z = p[m, 2]
    keep = np.ones(len(z), bool)
    coef, *_ = np.linalg.lstsq(A, z, rcond=None)
    for _ in range(refits):
        res = np.abs(z - A @ coef)
        keep = res < max(0.05, 3.0 * float(np.median(res[keep])))
        if keep.sum() < 50:
            break
        coef, *_ = np.linalg.lstsq(A[keep], z[keep], rcond=None)
    return float(np.degrees(np.arctan(coef[1]))), float(np.degrees(np.arctan(coef[2])))


def road_rows(K: np.ndarray, cam_to_ego: np.ndarray, size: tuple[int, int], lo: float, hi: float,
              half_width: float = 6.0) -> np.ndarray | None:
    """A mask (H, W) of the image pixels that see flat ground lo..hi m ahead within
    ``half_width`` m of the car's axis (None when the band is not in view)."""
    W, H = size
    xs = np.linspace(lo, hi, 24)
    ys = np.linspace(-half_width, half_width, 13)
    g = np.array([[x, y, 0.0] for x in xs for y in ys])
    cam = transform_points(np.linalg.inv(cam_to_ego), g)
    ok = cam[:, 2] > 0.5
    if ok.sum() < 4:
        return None
    uv = cam[ok] @ np.asarray(K, np.float64).T
    uv = uv[:, :2] / uv[:, 2:3]
    hull = cv2.convexHull(np.round(uv).astype(np.int32))
    mask = np.zeros((H, W), np.uint8)
    cv2.fillConvexPoly(mask, hull, 1)
    return mask.astype(bool) if mask.any() else None


def marking_contrast(grey: np.ndarray, mask: np.ndarray) -> float:
    """p98 - p50 of the luminance inside a road band's mask (grey levels)."""
    return float(np.percentile(grey[mask], 98) - np.percentile(grey[mask], 50))


def road_saturation(hsv: np.ndarray, mask: np.ndarray) -> float:
    """Median HSV saturation (0-255) inside a road band's mask of an HSV image: 0 for a
    colourless grey, about 25 for the warm grey asphalt of the real scene."""
    return float(np.median(hsv[..., 1][mask]))


GROUND_Z_M = 0.25  # |z| under this in the ego frame: a return from the ground
ROAD_AHEAD_M = (3.0, 30.0, 8.0)  # the road ahead the intensity rows read: x from, x to, |y| under


def ground_ahead(ego: np.ndarray) -> np.ndarray:
    """Mask of the ground returns (``GROUND_Z_M``, ego frame) at the x of ``ROAD_AHEAD_M``, any |y|."""
    x0, x1, _ = ROAD_AHEAD_M
    return (np.abs(ego[:, 2]) < GROUND_Z_M) & (ego[:, 0] > x0) & (ego[:, 0] < x1)


def road_ahead(ego: np.ndarray) -> np.ndarray:
    """Mask of the ground returns (``GROUND_Z_M``, ego frame) on the road ahead (``ROAD_AHEAD_M``)."""
    return ground_ahead(ego) & (np.abs(ego[:, 1]) < ROAD_AHEAD_M[2])


SIDE_BANDS_M = ((4.0, 8.0), (8.0, 16.0))  # |y| bands of the ground beside the road ahead (x as ROAD_AHEAD_M)
SIDE_MIN_RETURNS = 20  # a frame with fewer ground returns in a band has no value for it
ARC_BAND_M = (4.0, 16.0)  # |y| of the side ground whose bright arcs ``side_bright_arcs`` measures
ARC_BRIGHT = 30  # intensity from which a ground return counts as bright
ARC_MIN_M = 2.0  # a run of bright returns along a ring this long (end to end) is an arc


def side_ground_intensity(ego: np.ndarray, inten: np.ndarray) -> dict[str, float]:
    """The median intensity of the ground returns (``GROUND_Z_M``) beside the road ahead,
    per |y| band of ``SIDE_BANDS_M`` (x as ``ROAD_AHEAD_M``): {"side_ground_intensity_4_8":
    ..., ...}; NaN for a band with under ``SIDE_MIN_RETURNS`` returns. The real scene's
    ground is brighter than its road next to the road and much darker beyond 8 m; a network
    trained on the simulator draws crossings from that ground (docs/realism.md, "What
    physics 12 changes")."""
    g = ground_ahead(ego)
    ay = np.abs(ego[:, 1])
    out = {}
    for lo, hi in SIDE_BANDS_M:
        m = g & (ay > lo) & (ay <= hi)
        out[f"side_ground_intensity_{lo:.0f}_{hi:.0f}"] = (float(np.median(np.asarray(inten)[m]))
                                                          if m.sum() >= SIDE_MIN_RETURNS else float("nan"))
    return out


def side_bright_arcs(ego: np.ndarray, inten: np.ndarray, ring: np.ndarray, azimuth: np.ndarray) -> float:
    """How much of the bright ground beside the road lies in long arcs: of the ground returns
    (``GROUND_Z_M``) at x as ``ROAD_AHEAD_M`` and |y| in ``ARC_BAND_M`` with intensity
    ``ARC_BRIGHT`` or more, the share in runs of consecutive bright returns along their ring
    (ordered by the sensor ``azimuth``; any darker return of the band ends a run) whose ends
    lie ``ARC_MIN_M`` or more apart. NaN under ``SIDE_MIN_RETURNS`` bright returns. Real
    sidewalks return whole arcs bright, ring after ring, like a zebra crossing's bars in a
    sweep; physics 11's bright side ground is patchy (docs/realism.md, "What physics 13
    changes")."""
    lo, hi = ARC_BAND_M
    ay = np.abs(ego[:, 1])
    m = ground_ahead(ego) & (ay > lo) & (ay <= hi)
    idx = np.nonzero(m)[0]
    idx = idx[np.lexsort((np.asarray(azimuth)[idx], np.asarray(ring)[idx]))]
    bright = np.asarray(inten)[idx] >= ARC_BRIGHT
    n_bright = int(bright.sum())
    if n_bright < SIDE_MIN_RETURNS:
        return float("nan")
    r = np.asarray(ring)[idx]
    joined = np.r_[False, bright[1:] & bright[:-1] & (r[1:] == r[:-1])]  # continues the run before it
    first = np.nonzero(bright & ~joined)[0]
    last = np.nonzero(bright & ~np.r_[joined[1:], False])[0]
    length = np.linalg.norm(ego[idx[last], :2] - ego[idx[first], :2], axis=1)
    sizes = last - first + 1
    return float(sizes[length >= ARC_MIN_M].sum() / n_bright)


def cell_spreads(ego: np.ndarray, inten: np.ndarray, cell: float = 0.5) -> np.ndarray:
    """How much the intensity of the ground varies within a ``cell`` cell: the returns of
    ``road_ahead`` binned into cells; per cell with 3+ returns the standard deviation of
    log(1 + intensity)."""
    x0, _, half = ROAD_AHEAD_M
    g = road_ahead(ego)
    key = ((ego[g, 0] - x0) / cell).astype(np.int64) * 1000 + ((ego[g, 1] + half) / cell).astype(np.int64)
    order = np.argsort(key, kind="stable")
    key, v = key[order], np.log1p(np.asarray(inten, np.float64)[g][order])
    _, start, count = np.unique(key, return_index=True, return_counts=True)
    return np.array([v[a:a + n].std() for a, n in zip(start, count) if n >= 3])


def frame_stats(reader, token: str) -> dict:
    """Every per-frame statistic of one sample (see the module docstring)."""
    from superfusion.datasets.nuscenes import load_pcd_bin

    out: dict = {}
    lidar = reader.key_sample_data(token, "LIDAR_TOP")
    raw = load_pcd_bin(reader.path(lidar))
    out["lidar_stored"] = len(raw)
    valid = ~((np.abs(raw[:, 0]) < 1.0) & (np.abs(raw[:, 1]) < 1.0))
    v = raw[valid]
    out["lidar_valid"] = int(valid.sum())
    ego = transform_points(reader.sensor_to_ego(lidar), v[:, :3].astype(np.float64))
    x, y, z = ego[:, 0], ego[:, 1], ego[:, 2]
    out["lidar_far_60_90"] = int(((x >= 60) & (x < 90) & (np.abs(y) < 15)).sum())
    ground = np.abs(z) < GROUND_Z_M
    out["ground_30_50"] = int((ground & (x >= 30) & (x < 50) & (np.abs(y) < 15)).sum())
    out["ground_50_90"] = int((ground & (x >= 50) & (x < 90) & (np.abs(y) < 15)).sum())
    out["pitch_deg"], out["roll_deg"] = ground_plane(ego)
    inten = v[:, 3]
    out["intensity_p50"] = float(np.percentile(inten, 50)) if len(inten) else float("nan")
    out["intensity_p99"] = float(np.percentile(inten, 99)) if len(inten) else float("nan")
    out["intensity_max"] = float(inten.max()) if len(inten) else float("nan")
    out["intensity_integer"] = bool(len(inten) and np.all(inten == np.round(inten)) and inten.min() >= 0
                                    and inten.max() <= 255)
    spreads = cell_spreads(ego, inten)
    out["road_cell_spread"] = float(np.median(spreads)) if len(spreads) else float("nan")
    out.update(side_ground_intensity(ego, inten))
    rings = raw[:, 4].astype(np.int64) if raw.shape[1] > 4 else np.zeros(len(raw), np.int64)
    out["side_bright_arcs_2m"] = side_bright_arcs(ego, inten, rings[valid], np.arctan2(v[:, 1], v[:, 0]))
    r = np.hypot(x, y)
    out["range_hist"] = np.histogram(r, bins=RANGE_BINS_M)[0].tolist()
    out["ring_counts"] = np.bincount(np.clip(rings, 0, 63)[valid], minlength=32)[:32].tolist()
    out["intensity_hist"] = np.histogram(np.clip(inten, 0, 255), bins=32, range=(0, 256))[0].tolist()
    # camera
    cam = reader.key_sample_data(token, "CAM_FRONT")
    data = reader.path(cam).read_bytes()
    out["jpeg_quality"] = jpeg_quality(data)
    bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if bgr is None:
        from superfusion.runtime.errors import DatasetError

        raise DatasetError(f"camera image {reader.path(cam)} could not be decoded")
    hsv = cv2.cvtColor(bgr, cv2.COLOR_BGR2HSV)
    grey = cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY)
    out["saturation"] = float(hsv[..., 1].mean())
    out["noise_sigma"] = noise_sigma(grey)
    out["luminance_mean"] = float(grey.mean())
    out["luminance_std"] = float(grey.std())
    gx = cv2.Sobel(grey, cv2.CV_32F, 1, 0)
    gy = cv2.Sobel(grey, cv2.CV_32F, 0, 1)
    out["gradient_energy"] = float(np.mean(np.abs(gx) + np.abs(gy)))
    calib = reader.calibration(token)
    size = (bgr.shape[1], bgr.shape[0])
    for lo, hi in BANDS_M:
        m = road_rows(calib.intrinsics, calib.cam_to_ego, size, lo, hi)
        out[f"marking_contrast_{lo:g}_{hi:g}"] = marking_contrast(grey, m) if m is not None else float("nan")
        if (lo, hi) == (10.0, 30.0):  # asphalt is a tinted grey, not a colourless one (docs/realism.md)
            out["road_saturation_10_30"] = road_saturation(hsv, m) if m is not None else float("nan")
    return out


def dataset_stats(dataroot, version: str = "v1.0-mini", max_frames: int = 40, progress: bool = False,
                  weather: list[str] | None = None, per_scene: bool = False, intervals: bool = False) -> dict:
    """Per-frame statistics of up to ``max_frames`` key frames spread over the dataroot,
    and their summary: medians, pitch / roll spreads, mean histograms. ``weather``: only
    the scenes whose description names one of these words (the simulator writes
    "simulated, <weather>, seed N"), to compare like with like against a real scene.
    ``per_scene``: also the summary of each scene's frames on its own (without the
    histograms), as ``scene_summaries`` [{"scene": name, ...}] for ``scene_table``.
    ``intervals``: also each scalar's bootstrap interval (``bootstrap_intervals``) as
    ``intervals`` {key: [low, high]}, for the real side of a comparison."""
    from tqdm import tqdm

    from superfusion.datasets.nuscenes import NuScenesReader
    from superfusion.runtime.errors import InputError

    reader = NuScenesReader(dataroot, version)
    tokens = reader.sample_tokens()
    if weather:
        words = {w.lower() for w in weather}

        def matches(t: str) -> bool:
            desc = str(reader.scene_of(t).get("description", "")).lower()
            return bool(words & set(desc.replace(",", " ").split()))

        tokens = [t for t in tokens if matches(t)]
        if not tokens:
            raise InputError("--sim-weather", f"weather words found in the scene descriptions of {dataroot}",
                             " ".join(sorted(words)))
    step = max(1, len(tokens) // max(1, max_frames))
    tokens = tokens[::step][:max_frames]
    frames = [frame_stats(reader, t) for t in tqdm(tokens, desc=f"realism {Path(dataroot).name}",
                                                      disable=not progress)]
    scenes = [reader.scene_of(t) for t in tokens]
    scene_of = [sc["token"] for sc in scenes]
    stamps = [reader.get("sample", t)["timestamp"] for t in tokens]
    summary: dict = {"frames": len(frames), "dataroot": str(dataroot), "scenes": len(set(scene_of))}
    if weather:
        summary["weather"] = sorted(words)
    summary.update(summarize(frames, scene_of, stamps))
    if intervals:
        summary["intervals"] = bootstrap_intervals(frames, scene_of, stamps)
    if per_scene:
        name = {sc["token"]: str(sc.get("name", sc["token"])) for sc in scenes}
        summary["scene_summaries"] = []
        for tok, idx in _scene_indices(scene_of).items():
            one = summarize([frames[i] for i in idx], [tok] * len(idx), [stamps[i] for i in idx], histograms=False)
            summary["scene_summaries"].append({"scene": name[tok], "dataroot": str(dataroot), "frames": len(idx), **one})
    return summary


def summarize(frames: list[dict], scene_of: list[str], stamps: list[int], histograms: bool = True) -> dict:
    """The summary of per-frame statistics (``frame_stats``) with their scene tokens and
    timestamps (us): the median of each scalar (flags: all true), the pitch / roll spreads
    over all frames and within the scenes, the seconds a scene spans, and (``histograms``)
    the median range / ring / intensity histograms."""
    summary: dict = {}
    scalar = [k for k, val in frames[0].items() if not isinstance(val, list)] if frames else []
    for k in scalar:
        vals = np.array([f[k] for f in frames], dtype=np.float64)
        summary[k] = bool(vals.all()) if isinstance(frames[0][k], bool) else float(np.nanmedian(vals))
    for k in ("pitch_deg", "roll_deg"):
        summary[k.replace("_deg", "_spread_deg")] = _spread([f[k] for f in frames], 3)
    per_scene = scene_spreads(scene_of, stamps, frames)
    summary["scene_seconds"] = float(np.median([d for d, _, _ in per_scene])) if per_scene else float("nan")
    for i, k in ((1, "pitch_scene_spread_deg"), (2, "roll_scene_spread_deg")):
        vals = np.array([x[i] for x in per_scene], np.float64)
        vals = vals[np.isfinite(vals)]
        summary[k] = float(np.median(vals)) if len(vals) else float("nan")
    if histograms:
        for k in ("range_hist", "ring_counts", "intensity_hist"):
            summary[k] = np.median(np.array([f[k] for f in frames], np.float64), axis=0).tolist() if frames else []
    return summary


def bootstrap_intervals(frames: list[dict], scene_of: list[str], stamps: list[int], reps: int = BOOT_REPS,
                        block: int = BOOT_BLOCK, level: float = BOOT_LEVEL, seed: int = 0) -> dict[str, list[float]]:
    """The ``level`` interval [low, high] of each scalar of ``summarize`` (flags left out)
    over ``reps`` moving-block bootstrap resamples of the frames: each scene's frames, in
    time order, are redrawn as runs of ``block`` consecutive frames (fewer when the scene
    has fewer) until the scene has as many frames as before, so a resample keeps the
    scenes and the frames' correlation in time. Same inputs and seed, same intervals."""
    if not frames:
        return {}
    rng = np.random.default_rng(seed)
    scenes = [sorted(idx, key=lambda i: stamps[i]) for idx in _scene_indices(scene_of).values()]
    full = summarize(frames, scene_of, stamps, histograms=False)
    # the summary's statistics: its floats (flags are bools) but the scenes' length, which is no statistic
    keys = [k for k, v in full.items() if isinstance(v, float) and k != "scene_seconds"]
    draws: dict[str, list[float]] = {k: [] for k in keys}
    for _ in range(reps):
        pick: list[int] = []
        for idx in scenes:
            b = min(block, len(idx))
            starts = rng.integers(0, len(idx) - b + 1, int(np.ceil(len(idx) / b)))
            pick += [idx[j] for st in starts for j in range(st, st + b)][:len(idx)]
        summ = summarize([frames[i] for i in pick], [scene_of[i] for i in pick], [stamps[i] for i in pick],
                         histograms=False)
        for k in keys:
            draws[k].append(float(summ.get(k, float("nan"))))
    tail = 100.0 * (1.0 - level) / 2.0
    out = {}
    for k, vals in draws.items():
        v = np.asarray(vals, np.float64)
        v = v[np.isfinite(v)]
        out[k] = [float(np.percentile(v, tail)), float(np.percentile(v, 100.0 - tail))] if len(v) else [float("nan")] * 2
    return out


def _spread(values, min_n: int) -> float:
    """p90 - p10 of the finite values; NaN with fewer than ``min_n`` of them."""
    v = np.asarray(values, np.float64)
    v = v[np.isfinite(v)]
    return float(np.percentile(v, 90) - np.percentile(v, 10)) if len(v) >= min_n else float("nan")


def _scene_indices(scene_of: list[str]) -> dict[str, list[int]]:
    """The frame indices of each scene, scenes in order of first appearance."""
    out: dict[str, list[int]] = {}
    for i, sc in enumerate(scene_of):
        out.setdefault(sc, []).append(i)
    return out


def scene_spreads(scene_of: list[str], stamps: list[int], frames: list[dict],
                  min_frames: int = SCENE_MIN_FRAMES) -> list[tuple[float, float, float]]:
    """(seconds spanned, pitch spread, roll spread) of each scene with two or more of the
    frames (spreads p90 - p10 in degrees; NaN with fewer than ``min_frames`` finite values)."""
    out = []
    for idx in _scene_indices(scene_of).values():
        if len(idx) < 2:
            continue
        span = (max(stamps[i] for i in idx) - min(stamps[i] for i in idx)) / 1e6
        out.append((span, _spread([frames[i]["pitch_deg"] for i in idx], min_frames),
                    _spread([frames[i]["roll_deg"] for i in idx], min_frames)))
    return out


def verdict(row: Row, real, sim) -> tuple[float, str]:
    """(ratio sim / real, verdict text) of one row."""
    if row.kind == "flag":
        return float("nan"), "ok" if bool(sim) == bool(real) else ("ok" if sim else "FAIL")
    try:
        real_f, sim_f = float(real), float(sim)
    except (TypeError, ValueError):
        return float("nan"), "n/a"
    if not (math.isfinite(real_f) and math.isfinite(sim_f)):
        return float("nan"), "n/a"
    ratio = sim_f / real_f if real_f else float("inf") if sim_f else 1.0
    if row.kind == "info":
        return ratio, "-"
    if row.kind == "jpeg":
        return ratio, "ok" if abs(sim_f - real_f) <= 6 else "FAIL"
    lo, hi = _band(row.kind)
    return ratio, "ok" if lo <= ratio <= hi else "FAIL"


def _band(kind: str) -> tuple[float, float]:
    """The (low, high) band of sim / real for a ratio or sparse row."""
    return (0.5, 2.0) if kind == "sparse" else (0.67, 1.5)


def within_noise(row: Row, interval, sim) -> bool:
    """Whether ``sim`` lies inside the row's band around the real value's interval [low,
    high]: band low x low .. band high x high (ratio and sparse rows only)."""
    if row.kind not in ("ratio", "sparse") or interval is None:
        return False
    lo, hi = (float(x) for x in interval)
    try:
        s = float(sim)
    except (TypeError, ValueError):
        return False
    if not all(math.isfinite(x) for x in (lo, hi, s)):
        return False
    b_lo, b_hi = _band(row.kind)
    return b_lo * lo <= s <= b_hi * hi


def compare(real: dict, sim: dict) -> list[dict]:
    """The table rows: {key, label, real, sim, ratio, verdict}; with the real value's
    bootstrap interval (``real["intervals"]``) also {real_interval: [low, high], noise}
    where ``noise`` says a FAIL lies within the band around that interval."""
    out = []
    intervals = real.get("intervals") or {}
    for row in ROWS:
        r, s = real.get(row.key), sim.get(row.key)
        ratio, v = verdict(row, r, s)
        entry = {"key": row.key, "label": row.label, "real": r, "sim": s, "ratio": ratio, "verdict": v}
        if row.kind in ("ratio", "sparse") and row.key in intervals:
            entry["real_interval"] = list(intervals[row.key])
            entry["noise"] = v == "FAIL" and within_noise(row, intervals[row.key], s)
        out.append(entry)
    return out


def scene_table(real: dict, scenes: list[dict]) -> list[dict]:
    """Where the real value of each judged row (ratio and sparse kinds) falls among the
    simulated scenes' own values (``dataset_stats(per_scene=True)["scene_summaries"]``, any
    number of dataroots pooled): {key, label, kind, real, n, min, median, max, rank, place}.
    ``rank`` is the share of the scenes below the real value (ties count half); ``place`` is
    "inside" when min <= real <= max, else "below" (under every scene) or "above"; "n/a"
    without a finite real value or scene values. Scenes whose value is not finite (a spread
    from too few frames) are left out of that row."""
    out = []
    for row in ROWS:
        if row.kind not in ("ratio", "sparse"):
            continue
        vals = np.array([float(sc.get(row.key, float("nan"))) for sc in scenes], np.float64)
        vals = vals[np.isfinite(vals)]
        r = float(real.get(row.key, float("nan")))
        entry = {"key": row.key, "label": row.label, "kind": row.kind, "real": r, "n": int(len(vals)),
                 "min": float("nan"), "median": float("nan"), "max": float("nan"), "rank": float("nan"), "place": "n/a"}
        if len(vals) and math.isfinite(r):
            entry.update(min=float(vals.min()), median=float(np.median(vals)), max=float(vals.max()),
                         rank=float(((vals < r).sum() + 0.5 * (vals == r).sum()) / len(vals)),
                         place="inside" if vals.min() <= r <= vals.max() else "below" if r < vals.min() else "above")
        out.append(entry)
    return out


def scene_markdown(rows: list[dict], n_scenes: int) -> str:
    """The ``scene_table`` rows as Markdown, with a closing count of the rows inside."""
    fmt = _fmt
    lines = ["| statistic | real | scenes | min | median | max | scenes below real | real is |",
             "|---|---:|---:|---:|---:|---:|---:|---|"]
    for r in rows:
        rank = f"{100 * r['rank']:.0f} %" if math.isfinite(r["rank"]) else "n/a"
        lines.append(f"| {_md(r['label'])} | {fmt(r['real'])} | {r['n']} | {fmt(r['min'])} | {fmt(r['median'])} | "
                     f"{fmt(r['max'])} | {rank} | {r['place']} |")
    judged = [r for r in rows if r["place"] != "n/a"]
    lines.append(f"| real inside the {n_scenes} simulated scenes' range | | | | | | | "
                 f"{sum(r['place'] == 'inside' for r in judged)} of {len(judged)} |")
    return "\n".join(lines)


def scene_picture(rows: list[dict], scenes: list[dict], width: int = 1100) -> np.ndarray:
    """BGR strip plot: per row, each simulated scene's value over the real one on a log
    axis (1/4 to 4), the row's band shaded, the real value as the line at 1."""
    row_h, left, right, top = 26, 470, 30, 40
    H = top + row_h * len(rows) + 40
    img = np.full((H, width, 3), 255, np.uint8)
    x0, x1 = left, width - right
    lo_l, hi_l = math.log(0.25), math.log(4.0)

    def px(ratio: float) -> int:
        return int(round(x0 + (min(max(math.log(ratio), lo_l), hi_l) - lo_l) / (hi_l - lo_l) * (x1 - x0)))

    black = (30, 30, 30)
    font = cv2.FONT_HERSHEY_SIMPLEX
    for i, r in enumerate(rows):
        y = top + row_h * i + row_h // 2
        band = _band(r["kind"])
        cv2.rectangle(img, (px(band[0]), y - row_h // 2 + 3), (px(band[1]), y + row_h // 2 - 3), (225, 245, 225), -1)
        label = r["label"] if len(r["label"]) <= 62 else r["label"][:60] + ".."
        cv2.putText(img, label, (8, y + 5), font, 0.42, black, 1, cv2.LINE_AA)
        real = r["real"]
        if not (math.isfinite(real) and real):
            continue
        for sc in scenes:
            v = float(sc.get(r["key"], float("nan")))
            if math.isfinite(v) and v > 0:
                cv2.circle(img, (px(v / real), y), 4, (200, 110, 30), -1, cv2.LINE_AA)
            elif math.isfinite(v):  # zero: drawn at the axis' left end
                cv2.circle(img, (x0, y), 4, (40, 40, 220), 1, cv2.LINE_AA)
    cv2.line(img, (px(1.0), top - 6), (px(1.0), top + row_h * len(rows)), black, 1, cv2.LINE_AA)
    for t in (0.25, 0.5, 0.67, 1.0, 1.5, 2.0, 4.0):
        cv2.line(img, (px(t), top + row_h * len(rows)), (px(t), top + row_h * len(rows) + 5), black, 1)
        cv2.putText(img, f"{t:g}", (px(t) - 10, H - 16), font, 0.42, black, 1, cv2.LINE_AA)
    cv2.putText(img, f"each simulated scene's value / the real scene's ({len(scenes)} scenes; green: the row's band)",
                (x0 - 120, 22), font, 0.45, black, 1, cv2.LINE_AA)
    return img


def _md(text: str) -> str:
    """Text for a Markdown table cell: its pipes escaped (labels such as "|y| < 15 m")."""
    return str(text).replace("|", "\\|")


def _fmt(v) -> str:
    if isinstance(v, bool):
        return "yes" if v else "no"
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "n/a"
    return f"{v:.3g}" if abs(v) < 100 else f"{v:.0f}"


def _verdict_cell(r: dict) -> str:
    return "FAIL (within the real noise)" if r.get("noise") else r["verdict"]


def _interval_cell(r: dict) -> str:
    iv = r.get("real_interval")
    return f"{_fmt(iv[0])}-{_fmt(iv[1])}" if iv else ""


def markdown(rows: list[dict], real_name: str = "real", sim_name: str = "simulated") -> str:
    """One simulated dataset's table; with the real bootstrap intervals, a column of them."""
    fmt = _fmt
    ivs = any("real_interval" in r for r in rows)
    iv_head, iv_rule = (" real 90 % interval |", "---:|") if ivs else ("", "")
    lines = [f"| statistic | {real_name} |{iv_head} {sim_name} | sim/real | verdict |", f"|---|---:|{iv_rule}---:|---:|---|"]
    for r in rows:
        iv = f" {_interval_cell(r)} |" if ivs else ""
        lines.append(f"| {_md(r['label'])} | {fmt(r['real'])} |{iv} {fmt(r['sim'])} | {fmt(r['ratio'])} | {_verdict_cell(r)} |")
    return "\n".join(lines)


def markdown_multi(tables: list[tuple[str, list[dict]]], real_name: str = "real") -> str:
    """One table with a column, ratio and verdict per simulated dataset: ``tables`` is
    [(name, ``compare`` rows)] with the same real data."""
    fmt = _fmt

    ivs = any("real_interval" in r for r in tables[0][1])
    iv_head, iv_rule, iv_pad = (" real 90 % interval |", "---:|", " |") if ivs else ("", "", "")
    head = f"| statistic | {real_name} |{iv_head} " + " | ".join(f"{n} | {n}/real | verdict" for n, _ in tables) + " |"
    lines = [head, f"|---|---:|{iv_rule}" + "---:|---:|---|" * len(tables)]
    for i, r in enumerate(tables[0][1]):
        cells = [fmt(t[i]["sim"]) + " | " + fmt(t[i]["ratio"]) + " | " + _verdict_cell(t[i]) for _, t in tables]
        iv = f" {_interval_cell(r)} |" if ivs else ""
        lines.append(f"| {_md(r['label'])} | {fmt(r['real'])} |{iv} " + " | ".join(cells) + " |")
    lines.append(f"| rows within their bands | |{iv_pad} " + " | ".join(
        f"{sum(x['verdict'] != 'FAIL' for x in t)} of {len(t)} | |" for _, t in tables) + " |")
    if ivs:
        lines.append(f"| the same, or within the real noise | |{iv_pad} " + " | ".join(
            f"{sum(x['verdict'] != 'FAIL' or bool(x.get('noise')) for x in t)} of {len(t)} | |" for _, t in tables) + " |")
    return "\n".join(lines)


def bev_picture(reader, token: str, size_px: int = 500, extent_m: float = 100.0) -> np.ndarray:
    """BGR top view (forward up) of one key sweep's valid points, coloured by height."""
    from superfusion.datasets.nuscenes import load_pcd_bin

    lidar = reader.key_sample_data(token, "LIDAR_TOP")
    raw = load_pcd_bin(reader.path(lidar))
    raw = raw[~((np.abs(raw[:, 0]) < 1.0) & (np.abs(raw[:, 1]) < 1.0))]
    ego = transform_points(reader.sensor_to_ego(lidar), raw[:, :3].astype(np.float64))
    img = np.full((size_px, size_px, 3), 18, np.uint8)
    s = size_px / (2 * extent_m)
    u = (size_px / 2 - ego[:, 1] * s).astype(np.int64)
    v = (size_px / 2 - ego[:, 0] * s).astype(np.int64)
    ok = (u >= 0) & (u < size_px) & (v >= 0) & (v < size_px)
    z = np.clip((ego[ok, 2] + 1.0) / 4.0, 0, 1)
    colours = cv2.applyColorMap((z * 255).astype(np.uint8).reshape(-1, 1), cv2.COLORMAP_TURBO).reshape(-1, 3)
    img[v[ok], u[ok]] = colours
    for r_m in (30, 60, 90):
        cv2.circle(img, (size_px // 2, size_px // 2), int(r_m * s), (90, 90, 90), 1, cv2.LINE_AA)
    return img


_BAND_COLOURS = ((80, 220, 80), (230, 160, 40), (60, 60, 235))  # BGR: 10-30, 30-60, 60-90 m


def _draw_road_bands(bgr: np.ndarray, calib) -> np.ndarray:
    """A copy of a camera image with the outlines of the road bands whose marking contrast
    the table measures (10-30 m green, 30-60 m blue, 60-90 m red) and each band's contrast
    in this frame written top left in its colour."""
    out = bgr.copy()
    grey = cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY)
    scale = bgr.shape[1] / 480.0
    x = int(8 * scale)
    for (lo, hi), col in zip(BANDS_M, _BAND_COLOURS):
        m = road_rows(calib.intrinsics, calib.cam_to_ego, (bgr.shape[1], bgr.shape[0]), lo, hi)
        if m is None:
            continue
        cnt, _ = cv2.findContours(m.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        cv2.drawContours(out, cnt, -1, col, max(1, int(round(1.5 * scale))), cv2.LINE_AA)
        text = f"{lo:g}-{hi:g} m: {marking_contrast(grey, m):.0f}"
        cv2.putText(out, text, (x, int(22 * scale)), cv2.FONT_HERSHEY_SIMPLEX, 0.5 * scale, (0, 0, 0),
                    max(2, int(3 * scale)), cv2.LINE_AA)
        cv2.putText(out, text, (x, int(22 * scale)), cv2.FONT_HERSHEY_SIMPLEX, 0.5 * scale, col,
                    max(1, int(1.2 * scale)), cv2.LINE_AA)
        x += int(150 * scale)
    return out


def pictures(real_root, sim_root, out_dir: Path, version: str = "v1.0-mini") -> dict[str, Path]:
    """Side-by-side pictures: BEV of a real and a simulated sweep, camera strips."""
    from superfusion.datasets.nuscenes import NuScenesReader
    from superfusion.runtime.files import write_atomic

    paths = {}
    readers = [NuScenesReader(real_root, version), NuScenesReader(sim_root, version)]
    toks = [r.sample_tokens()[len(r.sample_tokens()) // 2] for r in readers]
    bev = [bev_picture(r, t) for r, t in zip(readers, toks)]
    for img, name in zip(bev, ("real", "simulated")):
        cv2.putText(img, name, (10, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.7, (235, 235, 235), 2, cv2.LINE_AA)
    ok, buf = cv2.imencode(".png", np.hstack(bev))
    paths["bev"] = write_atomic(out_dir / "realism_bev.png", buf.tobytes(), fsync=False)
    strips = []
    for r in readers:
        tt = r.sample_tokens()
        row = []
        for t in tt[:: max(1, len(tt) // 3)][:3]:
            im = cv2.imread(str(r.path(r.key_sample_data(t, "CAM_FRONT"))))
            if im is not None:
                row.append(cv2.resize(_draw_road_bands(im, r.calibration(t)), (480, 270), interpolation=cv2.INTER_AREA))
        while len(row) < 3:
            row.append(np.zeros((270, 480, 3), np.uint8))
        strips.append(np.hstack(row))
    ok, buf = cv2.imencode(".jpg", np.vstack(strips), [cv2.IMWRITE_JPEG_QUALITY, 88])
    paths["camera"] = write_atomic(out_dir / "realism_camera.jpg", buf.tobytes(), fsync=False)
    return paths
