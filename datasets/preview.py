"""Preview pictures of a nuScenes-format dataset, one PNG per sample, three panels side by
side: the camera image with the LiDAR projected (coloured by depth), the LiDAR in the BEV
grid and the ground-truth map in the BEV grid (both forward up, left to the left).

``python -m superfusion.datasets.preview DATAROOT OUT_DIR [--version V] [--max N]``
"""
from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np

from superfusion.runtime.grid import INTERVALS_M, BEVGrid, to_picture
from superfusion.runtime.preprocess import points_in_ego, project_to_image, resize_intrinsics
from superfusion.runtime.types import CLASS_COLOURS, LINE_CLASSES, Frame, MapElement
from superfusion.runtime.types import CLASS_LABELS as _LABELS

from .rasterize import rasterize

#: RGB colours of the classes in the GT panel.
CLASS_LABELS = {c: name.lower() for c, name in _LABELS.items()}
DEPTH_RANGE_M = (0.0, 60.0)
_HEADER = 34
_FONT = cv2.FONT_HERSHEY_SIMPLEX


def _depth_colours(depth: np.ndarray) -> np.ndarray:
    """(N,) metres -> (N, 3) uint8 RGB (turbo colour map, near red ... far blue)."""
    lo, hi = DEPTH_RANGE_M
    t = np.clip((depth - lo) / (hi - lo), 0, 1)
    idx = (255 * (1 - t)).astype(np.uint8)
    lut = cv2.applyColorMap(np.arange(256, dtype=np.uint8)[:, None], cv2.COLORMAP_TURBO)[:, 0, ::-1]
    return lut[idx]


def camera_panel(frame: Frame, height: int) -> np.ndarray:
    """The camera image scaled to ``height`` rows with the LiDAR points drawn on it (RGB)."""
    h0, w0 = frame.image.shape[:2]
    size = (int(round(w0 * height / h0)), height)
    img = cv2.resize(frame.image, size, interpolation=cv2.INTER_AREA).copy()
    pts = points_in_ego(frame)
    if len(pts):
        K = resize_intrinsics(frame.calibration.intrinsics, (w0, h0), size)
        uv, depth = project_to_image(pts, K, frame.calibration.cam_to_ego)
        ok = (depth > 0.5) & np.isfinite(uv).all(1)
        uv, depth = uv[ok], depth[ok]
        inside = (uv[:, 0] >= 0) & (uv[:, 0] < size[0]) & (uv[:, 1] >= 0) & (uv[:, 1] < size[1])
        uv, depth = uv[inside], depth[inside]
        order = np.argsort(-depth)  # far first, near drawn on top
        u = np.round(uv[order, 0]).astype(np.int64)
        v = np.round(uv[order, 1]).astype(np.int64)
        col = _depth_colours(depth[order])
        # 2x2 dots, vectorised (later writes, i.e. nearer points, win)
        for du in (0, 1):
            for dv in (0, 1):
                uu, vv = np.clip(u + du, 0, size[0] - 1), np.clip(v + dv, 0, size[1] - 1)
                img[vv, uu] = col
    return img


def draw_map_on_camera(img: np.ndarray, frame: Frame, elements: list[MapElement]) -> None:
    """Draw map elements (on the ground, z = 0 in the ego frame) into a camera picture
    ``img`` of any size (in place), through the frame's calibration: a check by eye of
    the calibration, the poses and the map."""
    h0, w0 = frame.image.shape[:2]
    K = resize_intrinsics(frame.calibration.intrinsics, (w0, h0), (img.shape[1], img.shape[0]))
    for e in elements:
        p = np.c_[e.points, np.zeros(len(e.points))]
        uv, depth = project_to_image(p, K, frame.calibration.cam_to_ego)
        ok = (depth[:-1] > 1.0) & (depth[1:] > 1.0)
        if not ok.any():
            continue
        a = np.round(uv[:-1][ok] * 16).astype(np.int32)
        b = np.round(uv[1:][ok] * 16).astype(np.int32)
        segs = [np.stack([x, y]) for x, y in zip(a, b)]
        cv2.polylines(img, segs, False, CLASS_COLOURS[e.cls], 2, cv2.LINE_AA, 4)


def lidar_bev_panel(frame: Frame, grid: BEVGrid) -> np.ndarray:
    """Points in the BEV grid, forward up (RGB; brightness = height above ground)."""
    pts = points_in_ego(frame)
    canvas = np.zeros((grid.H, grid.W, 3), np.uint8)
    canvas[:] = (18, 18, 24)
    if len(pts):
        row, col = grid.cell_index(pts[:, :2])
        ok = row >= 0
        z = pts[ok, 2]
        order = np.argsort(z)  # the highest point of a cell wins
        t = np.clip((z[order] + 0.3) / 2.5, 0, 1)
        lut = cv2.applyColorMap(np.arange(256, dtype=np.uint8)[:, None], cv2.COLORMAP_VIRIDIS)[:, 0, ::-1]
        c = lut[(110 + 145 * t).astype(np.uint8)]
        canvas[row[ok][order], col[ok][order]] = c
        canvas = cv2.dilate(canvas, np.ones((2, 2), np.uint8))  # 1-cell points are hard to see
    return to_picture(canvas)


def gt_bev_panel(elements: list[MapElement], grid: BEVGrid) -> np.ndarray:
    """Ground-truth classes in the BEV grid, forward up (RGB)."""
    sem = rasterize(elements, grid).semantic
    canvas = np.zeros((grid.H, grid.W, 3), np.uint8)
    canvas[:] = (30, 30, 30)
    for cls, colour in CLASS_COLOURS.items():
        canvas[sem == cls] = colour
    return to_picture(canvas)


def _distance_marks(panel: np.ndarray, grid: BEVGrid) -> None:
    """Thin lines and labels at the inner interval edges (30 m and 60 m ahead) on a
    forward-up BEV picture (in place)."""
    h = panel.shape[0]
    for x in INTERVALS_M[1:-1]:
        if grid.xmin < x < grid.xmax:
            r = int(round(h * (grid.xmax - x) / (grid.xmax - grid.xmin)))
            panel[r, ::4] = (120, 120, 120)
            cv2.putText(panel, f"{x:.0f} m", (4, r - 4), _FONT, 0.4, (170, 170, 170), 1, cv2.LINE_AA)


def _ego_marker(panel: np.ndarray, grid: BEVGrid) -> None:
    """A small white triangle at the ego origin (x = 0, y = 0) of a forward-up BEV picture."""
    h, w = panel.shape[:2]
    r = h * (grid.xmax - 0.0) / (grid.xmax - grid.xmin)
    c = w * (grid.ymax - 0.0) / (grid.ymax - grid.ymin)
    if 0 <= r <= h and 0 <= c <= w:
        tri = np.array([[c, r - 12], [c - 6, r], [c + 6, r]], np.int32)
        cv2.fillConvexPoly(panel, tri, (255, 255, 255), cv2.LINE_AA)


def _depth_bar(panel: np.ndarray) -> np.ndarray:
    """Draw a depth colour bar (0 .. 60 m) into the header of a camera panel (in place)."""
    x0, y0, bw, bh = 46, _HEADER + 8, 240, 12
    d = np.linspace(*DEPTH_RANGE_M, bw)
    panel[y0:y0 + bh, x0:x0 + bw] = _depth_colours(d)[None]
    lo, hi = DEPTH_RANGE_M
    cv2.putText(panel, f"{lo:.0f} m", (8, y0 + 11), _FONT, 0.42, (20, 20, 20), 1, cv2.LINE_AA)
    cv2.putText(panel, f"{hi:.0f} m", (x0 + bw + 6, y0 + 11), _FONT, 0.42, (20, 20, 20), 1, cv2.LINE_AA)
    return panel


def _with_header(panel: np.ndarray, title: str, legend: list[tuple[str, tuple]] | None = None,
                 rows: int | None = None) -> np.ndarray:
    h, w = panel.shape[:2]
    rows = rows or 1 + (1 if legend else 0)
    head = np.full((_HEADER * rows, w, 3), 245, np.uint8)
    cv2.putText(head, title, (6, 22), _FONT, 0.55, (20, 20, 20), 1, cv2.LINE_AA)
    if legend:
        x = 6
        for text, colour in legend:
            cv2.rectangle(head, (x, _HEADER + 8), (x + 12, _HEADER + 20), colour, -1)
            cv2.putText(head, text, (x + 16, _HEADER + 20), _FONT, 0.42, (20, 20, 20), 1, cv2.LINE_AA)
            x += 22 + int(cv2.getTextSize(text, _FONT, 0.42, 1)[0][0])
    return np.vstack([head, panel])


def preview_image(frame: Frame, elements: list[MapElement], grid: BEVGrid = BEVGrid(0.15),
                  height: int = 600, map_on_camera: bool = False) -> np.ndarray:
    """The three-panel preview of one frame as an RGB uint8 image (``map_on_camera``:
    also draw the GT map, on the ground, into the camera panel)."""
    cam = camera_panel(frame, height)
    if map_on_camera:
        draw_map_on_camera(cam, frame, elements)
    scale = height / grid.W  # BEV pictures are W (x) tall
    bw = max(1, int(round(grid.H * scale)))
    bev = cv2.resize(lidar_bev_panel(frame, grid), (bw, height), interpolation=cv2.INTER_NEAREST)
    gt = cv2.resize(gt_bev_panel(elements, grid), (bw, height), interpolation=cv2.INTER_NEAREST)
    for p in (bev, gt):
        _distance_marks(p, grid)
        _ego_marker(p, grid)
    legend = [(CLASS_LABELS[c], CLASS_COLOURS[c]) for c in LINE_CLASSES]
    counts = {c: sum(e.cls == c for e in elements) for c in LINE_CLASSES}
    panels = [
        _depth_bar(_with_header(cam, f"CAM_FRONT + LiDAR ({len(frame.points)} points, colour = depth)", rows=2)),
        _with_header(bev, "LiDAR BEV"),
        _with_header(gt, "GT map"),
    ]
    H = max(p.shape[0] for p in panels)
    panels = [np.vstack([p, np.full((H - p.shape[0], p.shape[1], 3), 245, np.uint8)]) for p in panels]
    sep = np.full((H, 6, 3), 245, np.uint8)
    out = np.hstack([panels[0], sep, panels[1], sep, panels[2]])
    # full legend under everything, so narrow BEV headers stay legible
    foot = np.full((26, out.shape[1], 3), 245, np.uint8)
    x = 6
    for text, colour in legend:
        cv2.rectangle(foot, (x, 7), (x + 12, 19), colour, -1)
        cv2.putText(foot, text, (x + 16, 19), _FONT, 0.45, (20, 20, 20), 1, cv2.LINE_AA)
        x += 26 + int(cv2.getTextSize(text, _FONT, 0.45, 1)[0][0])
    title = (f"{frame.scene or ''}  {frame.token}  t={frame.timestamp}   elements: "
             f"{counts[1]} dividers, {counts[2]} crossing edges, {counts[3]} boundaries")
    cv2.putText(foot, title, (x + 20, 19), _FONT, 0.45, (90, 90, 90), 1, cv2.LINE_AA)
    return np.vstack([out, foot])


def write_previews(dataroot, version: str, out_dir, grid: BEVGrid = BEVGrid(0.15),
                   max_samples: int | None = None, sweeps: int = 0, progress: bool = True,
                   map_on_camera: bool = False) -> list[Path]:
    """Write one preview PNG per sample (scene order) to ``out_dir``; returns the paths."""
    from tqdm import tqdm

    from .nuscenes import NuScenesReader

    reader = NuScenesReader(dataroot, version)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    tokens = reader.sample_tokens()
    if max_samples is not None:
        tokens = tokens[: max(0, int(max_samples))]
    paths = []
    patch = (grid.xmin, grid.xmax, grid.ymin, grid.ymax)
    for i, tok in enumerate(tqdm(tokens, desc="preview", unit="sample", disable=not progress)):
        frame = reader.frame(tok, sweeps=sweeps)
        img = preview_image(frame, reader.map_elements(tok, patch), grid, map_on_camera=map_on_camera)
        p = out / f"{i:04d}_{frame.scene or 'scene'}_{tok}.png"
        cv2.imwrite(str(p), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
        paths.append(p)
    return paths


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m superfusion.datasets.preview", description=(__doc__ or "").splitlines()[0])
    ap.add_argument("dataroot")
    ap.add_argument("out_dir")
    ap.add_argument("--version", default="v1.0-mini")
    ap.add_argument("--max", type=int, default=None, help="at most this many samples")
    ap.add_argument("--resolution", type=float, default=0.15, help="BEV cell size in metres")
    ap.add_argument("--sweeps", type=int, default=0, help="earlier LiDAR sweeps to add")
    ap.add_argument("--map-on-camera", action="store_true", help="also draw the GT map into the camera image")
    a = ap.parse_args(argv)
    paths = write_previews(a.dataroot, a.version, a.out_dir, BEVGrid(a.resolution), a.max, a.sweeps,
                           map_on_camera=a.map_on_camera)
    print(f"wrote {len(paths)} previews to {a.out_dir}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
