"""Pictures of a vector map for people: BEV with forward up, and the camera overlay."""
from __future__ import annotations

import cv2
import numpy as np

from superfusion.runtime.grid import BEVGrid
from superfusion.runtime.polyline import densify
from superfusion.runtime.preprocess import points_in_ego, project_to_image
from superfusion.runtime.types import CLASS_LABELS, EGO_COLOUR, LINE_CLASSES, Frame, MapElement, class_colour_bgr

#: BGR colours per line class (runtime.types.CLASS_TABLE).
COLORS_BGR = {c: class_colour_bgr(c) for c in LINE_CLASSES}
EGO_BGR = EGO_COLOUR[::-1]


def render_bev(elements: list[MapElement], grid: BEVGrid, scale: int = 4, frame: Frame | None = None,
               gt: list[MapElement] | None = None) -> np.ndarray:
    """BGR picture of the map, forward up, ``scale`` pixels per metre; LiDAR points in grey
    when ``frame`` is given, GT elements as thin white lines under the prediction."""
    W, H = int(round((grid.ymax - grid.ymin) * scale)), int(round((grid.xmax - grid.xmin) * scale))
    img = np.full((H, W, 3), 24, np.uint8)

    def to_px(xy):
        xy = np.asarray(xy, dtype=np.float64)
        u = (grid.ymax - xy[:, 1]) * scale
        v = (grid.xmax - xy[:, 0]) * scale
        return np.round(np.stack([u, v], 1) * 16).astype(np.int32)

    for x in range(10, int(grid.xmax), 10):  # 10 m range rings
        v = int((grid.xmax - x) * scale)
        cv2.line(img, (0, v), (W, v), (50, 50, 50), 1)
        cv2.putText(img, f"{x} m", (2, v - 2), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (110, 110, 110), 1, cv2.LINE_AA)
    if frame is not None and len(frame.points):
        p = points_in_ego(frame)
        uv = to_px(p[:, :2]) // 16
        ok = (uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H)
        img[uv[ok, 1], uv[ok, 0]] = (120, 120, 120)
    for e in gt or []:
        cv2.polylines(img, [to_px(e.points)], False, (235, 235, 235), 1, cv2.LINE_AA, 4)
    for e in elements:
        if len(e.points) >= 2:
            cv2.polylines(img, [to_px(e.points)], False, class_colour_bgr(e.cls), 2, cv2.LINE_AA, 4)
    return img


def render_camera(frame: Frame, elements: list[MapElement], width: int = 800) -> np.ndarray:
    """BGR camera image with the map elements drawn on the ground plane (z = 0)."""
    img = cv2.cvtColor(frame.image, cv2.COLOR_RGB2BGR)
    s = width / img.shape[1]
    img = cv2.resize(img, (width, int(round(img.shape[0] * s))), interpolation=cv2.INTER_AREA)
    calib = frame.calibration
    for e in elements:
        pts = np.asarray(e.points, dtype=np.float64)
        if len(pts) < 2:
            continue
        dense = densify(pts, 0.5)
        xyz = np.concatenate([dense, np.zeros((len(dense), 1))], 1)
        uv, depth = project_to_image(xyz, calib.intrinsics, calib.cam_to_ego)
        ok = depth > 1.0
        # draw runs of visible points only
        runs = np.split(np.arange(len(uv)), np.flatnonzero(np.diff(ok.astype(int)) != 0) + 1)
        for r in runs:
            if len(r) >= 2 and ok[r[0]]:
                cv2.polylines(img, [np.round(uv[r] * s * 16).astype(np.int32)], False,
                              class_colour_bgr(e.cls), 2, cv2.LINE_AA, 4)
    return img


def encode_png(img_bgr: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", img_bgr)
    return buf.tobytes()


def render_stitched(stitched, gt: list[MapElement] | None = None, max_side: int = 1600,
                    title: str = "") -> np.ndarray:
    """BGR picture of a stitched scene map (``postprocess.stitch.StitchedMap``), global
    north up: the area the frames saw in grey, GT elements (global metres) as thin white
    lines under the merged map, the ego positions as green dots."""
    g, o = stitched.grid, np.asarray(stitched.origin, float)
    scale = max(1.0, min(8.0, max_side / max(g.xmax, g.ymax)))  # pixels per metre
    W, H = int(round(g.xmax * scale)), int(round(g.ymax * scale))
    seen = cv2.resize((stitched.observed > 0).astype(np.uint8), (W, H), interpolation=cv2.INTER_NEAREST)
    img = np.full((H, W, 3), 18, np.uint8)
    img[seen[::-1] > 0] = (44, 44, 44)

    def to_px(xy):
        xy = np.asarray(xy, dtype=np.float64) - o
        return np.round(np.stack([xy[:, 0] * scale, (g.ymax - xy[:, 1]) * scale], 1) * 16).astype(np.int32)

    for e in gt or []:
        if len(e.points) >= 2:
            cv2.polylines(img, [to_px(e.points)], False, (235, 235, 235), 1, cv2.LINE_AA, 4)
    for e in stitched.elements:
        if len(e.points) >= 2:
            cv2.polylines(img, [to_px(e.points)], False, class_colour_bgr(e.cls), 2, cv2.LINE_AA, 4)
    for T in stitched.poses:
        u, v = (to_px(np.asarray(T, float)[None, :2, 3])[0] // 16).tolist()
        cv2.circle(img, (u, v), 2, EGO_BGR, -1, cv2.LINE_AA)
    y = 16
    legend = [(title, (220, 220, 220)), *((CLASS_LABELS[c].lower(), COLORS_BGR[c]) for c in LINE_CLASSES),
              ("GT" if gt else "", (235, 235, 235)), ("ego", EGO_BGR)]
    for text, colour in legend:
        if text:
            cv2.putText(img, text, (6, y), cv2.FONT_HERSHEY_SIMPLEX, 0.45, colour, 1, cv2.LINE_AA)
            y += 16
    return img
