"""The map viewer: a static page (``service/static/viewer/``, shipped in the package: no
CDN, no build step) that draws vector maps in the browser.

Two servers serve it at ``/viewer``:
- the REST service (``superfusion serve``, ``mount_viewer(app, "service")``): upload a
  frame (camera image + LiDAR + calibration JSON), the page sends it to ``POST /v1/map/json``
  and draws the answer on the camera image and on the BEV with the LiDAR points. With
  ``--drives-dir`` it also shows a drive live (``/viewer/?drive=ID``, or a drive picked in
  its "Live drive" panel): it polls ``GET /v1/drives/ID/map`` every second with the ETag of
  the version it has (304 until a frame changes the map) and draws the map growing in
  global metres, the ego path, and the frame applied last (its BEV patch and its own lines
  highlighted);
- ``superfusion view OUT`` (``create_view_app``): a ``superfusion predict`` output folder,
  with its scene list, each frame's camera / BEV view and the stitched scene map on a
  pan / zoom canvas in global metres, under ``/api/batch/...``.
``/viewer/?demo=1`` opens the bundled example frame (``example.json``: inputs, the bundled
model's answer and the ground truth), so the page shows something with no input at all.

What the page draws comes as one "frame view" dict (``frame_view``): the calibration as
matrices, the LiDAR points in ego metres (x, y), the predicted elements and, where the
dataset has them, the GT elements, all in ego metres.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Callable, Protocol

import numpy as np

from superfusion.postprocess.formats import from_submission
from superfusion.runtime.errors import InputError
from superfusion.runtime.files import safe_name
from superfusion.runtime.geo import from_wgs84
from superfusion.runtime.grid import BEVGrid
from superfusion.runtime.preprocess import points_in_ego
from superfusion.runtime.types import CLASS_COLOURS, CLASS_LABELS, CLASSES, EGO_COLOUR, LINE_CLASSES, Frame, MapElement

STATIC = Path(__file__).resolve().parent / "static" / "viewer"
#: most LiDAR points a frame view carries to the browser (a random subset beyond that)
MAX_VIEW_POINTS = 20_000
#: how far around a stitched map's box the page draws the GT map (context; the scores count
#: only the GT lines in the area the frames saw)
SCENE_GT_MARGIN_M = 20.0


def element_dicts(elements: list[MapElement], with_confidence: bool = True) -> list[dict]:
    out = []
    for e in elements:
        d = {"type": CLASSES[e.cls], "cls": int(e.cls), "pts": np.round(np.asarray(e.points, float), 3).tolist()}
        if with_confidence:
            d["confidence_level"] = round(float(e.confidence), 4)
        out.append(d)
    return out


def frame_view(frame: Frame, grid: BEVGrid, max_points: int = MAX_VIEW_POINTS, margin_m: float = 5.0) -> dict:
    """The sensor side of what the page draws for one frame: {token, scene, grid,
    calibration {K, cam_to_ego, image_size}, points_dm [x0, y0, x1, y1, ...]} with the LiDAR
    points in ego DECIMETRES (whole numbers: a BEV picture needs no finer, and the list
    stays short), inside the grid plus ``margin_m``, at most ``max_points`` (a fixed random
    subset). The page adds "elements" (REST element dicts) and "gt" (or None)."""
    p = points_in_ego(frame)[:, :2] if len(frame.points) else np.zeros((0, 2))
    keep = ((p[:, 0] >= grid.xmin - margin_m) & (p[:, 0] <= grid.xmax + margin_m)
            & (p[:, 1] >= grid.ymin - margin_m) & (p[:, 1] <= grid.ymax + margin_m))
    p = p[keep]
    if len(p) > max_points:
        p = p[np.sort(np.random.default_rng(0).choice(len(p), max_points, replace=False))]
    c = frame.calibration
    return {"token": frame.token, "scene": frame.scene,
            "grid": [grid.resolution, grid.xmin, grid.xmax, grid.ymin, grid.ymax],
            "calibration": {"K": np.round(c.intrinsics, 4).tolist(), "cam_to_ego": np.round(c.cam_to_ego, 6).tolist(),
                            "image_size": list(c.image_size)},
            "points_dm": np.round(p * 10).astype(np.int32).ravel().tolist()}


def example_frame() -> Frame:
    """The bundled example frame (``example.json``'s request) decoded as the service
    decodes a request: a real simulated frame with its earlier sweeps."""
    import base64

    from .inputs import build_frame, decode_image, decode_points, parse_calibration

    req = json.loads((STATIC / "example.json").read_text())["request"]
    img = decode_image(base64.b64decode(req["image_b64"]))
    pts = decode_points(base64.b64decode(req["points_b64"]), "points.npy")
    meta = parse_calibration(req["calibration"], (img.shape[1], img.shape[0]))
    sweeps = [decode_points(base64.b64decode(s), "points.npy") for s in req["sweeps_b64"]]
    return build_frame(img, pts, meta, sweeps)


def _static_files():
    from starlette.staticfiles import StaticFiles

    return StaticFiles(directory=STATIC, html=True)


def mount_viewer(app, mode: str, extra: dict | None = None) -> None:
    """Serve the page at ``/viewer/`` (``/viewer`` redirects there) and its settings at
    ``GET /api/viewer``: {"mode": "service" | "batch", "classes": {id: {name, label,
    colour}} (the palette of every picture), "ego": {label, colour} (the ego car, path and
    poses: a colour of its own), ...``extra``}; in service mode also "drives" (whether the
    drive routes are on: the page shows its live-drive panel) and "auth" (whether a bearer
    token is needed: the page then lists the drives only once one is entered)."""
    from fastapi.responses import RedirectResponse

    classes = {str(c): {"name": CLASSES[c], "label": CLASS_LABELS[c], "colour": list(CLASS_COLOURS[c])}
               for c in LINE_CLASSES}
    ego = {"label": "Ego car and path", "colour": list(EGO_COLOUR)}

    @app.get("/api/viewer", include_in_schema=False)
    async def viewer_config():
        cfg = {"mode": mode, "classes": classes, "ego": ego, **(extra or {})}
        settings = getattr(app.state, "settings", None)  # (set by create_app after this call)
        if mode == "service" and settings is not None:
            cfg.update(drives=bool(settings.drives_dir), auth=bool(settings.tokens()))
        return cfg

    @app.get("/viewer", include_in_schema=False)
    async def viewer_root():
        return RedirectResponse("/viewer/")

    app.mount("/viewer/", _static_files(), name="viewer")


class FrameSource(Protocol):
    """What ``superfusion view`` reads from the dataset a predict run mapped (the camera
    file, the frame's sensors and calibration, the GT map); ``jobs/view.py`` implements it
    over the nuScenes reader."""

    def camera(self, token: str) -> tuple[bytes, str]: ...

    def frame(self, token: str) -> tuple[Frame, list[MapElement] | None]: ...

    def gt_global(self, location: str, box: tuple[float, float, float, float]) -> list[MapElement] | None: ...


class BatchOutput:
    """A ``superfusion predict`` output folder, read-only: its samples, scenes, stitched
    maps and scores (the layout of ``jobs/batch.py``)."""

    def __init__(self, out: str | Path):
        self.out = Path(out)
        if not (self.out / "samples").is_dir():
            raise InputError("OUT", "a `superfusion predict` output folder (with samples/)",
                             f"{str(self.out)!r} has no samples/ folder")
        self.summary = self._json(self.out / "summary.json") or {}
        self.records: dict[str, dict] = {}
        for p in sorted((self.out / "samples").glob("*.json")):
            r = self._json(p)
            if isinstance(r, dict) and isinstance(r.get("token"), str):
                self.records[r["token"]] = r
        self.scores = self._json(self.out / "stitched" / "scores.json") or {}

    @staticmethod
    def _json(p: Path):
        try:
            return json.loads(p.read_text())
        except (OSError, ValueError):
            return None

    def scenes(self) -> dict[str, list[str]]:
        """{scene: sample tokens}, frames in the order of their ego timestamps' files (the
        order ``summary.json`` and the stitched map's ego path give when present)."""
        by: dict[str, list[str]] = {}
        for tok, r in self.records.items():
            by.setdefault(str(r.get("scene")), []).append(tok)
        for scene, toks in by.items():
            order = self.stitched_order(scene)
            if order:
                rank = {t: i for i, t in enumerate(order)}
                toks.sort(key=lambda t: (rank.get(t, len(rank)), t))
        return dict(sorted(by.items()))

    def _stitched_file(self, scene: str) -> Path:
        return self.out / "stitched" / f"{safe_name(scene)}.geojson"

    def stitched_order(self, scene: str) -> list[str]:
        g = self._json(self._stitched_file(scene))
        for f in (g or {}).get("features", []):
            if f.get("properties", {}).get("kind") == "ego_path":
                return list(f["properties"].get("sample_tokens") or [])
        return []

    def stitched(self, scene: str) -> dict | None:
        """The stitched map of ``scene`` in global METRES (WGS84 files converted back):
        {elements, ego_path [[x, y]...], poses [{token, xy, yaw_deg}], box [x0, x1, y0, y1],
        location}, or None without a stitched file."""
        g = self._json(self._stitched_file(scene))
        if not g:
            return None
        elements, path, poses, location = [], [], [], None

        def metres(coords, props):
            xy = np.asarray(coords, float).reshape(-1, 2)
            if props.get("crs") == "EPSG:4326" and props.get("location"):
                xy = from_wgs84(props["location"], xy)
            return np.round(xy, 3)

        for f in g.get("features", []):
            props, geom = f.get("properties", {}), f.get("geometry", {})
            location = location or props.get("location")
            kind = props.get("kind")
            if kind == "ego_path":
                path = metres(geom["coordinates"], props).tolist()
            elif kind == "ego_pose":
                poses.append({"token": props.get("sample_token"), "xy": metres(geom["coordinates"], props)[0].tolist(),
                              "yaw_deg": props.get("yaw_deg")})
            elif geom.get("type") == "LineString":
                elements.append({"type": props.get("class"), "cls": props.get("class_id"),
                                 "confidence_level": props.get("confidence"),
                                 "pts": metres(geom["coordinates"], props).tolist()})
        allxy = np.array([p for e in elements for p in e["pts"]] + path + [p["xy"] for p in poses]).reshape(-1, 2)
        box = ([float(allxy[:, 0].min()), float(allxy[:, 0].max()), float(allxy[:, 1].min()), float(allxy[:, 1].max())]
               if len(allxy) else [0.0, 1.0, 0.0, 1.0])
        return {"scene": scene, "elements": elements, "ego_path": path, "poses": poses, "box": box,
                "location": location, "scores": self.scores.get(scene)}


def create_view_app(out: str | Path, source: FrameSource | None = None,
                    source_error: Callable[[], str | None] | None = None):
    """The viewer over a predict output folder: ``/viewer/`` plus read-only JSON routes
    ``/api/batch`` (scenes, frames, scores), ``/api/batch/frame/{token}`` (a frame view),
    ``/api/batch/camera/{token}`` (the camera file) and ``/api/batch/stitched/{scene}``.
    Without a ``source`` (the dataset moved) frames show their BEV map only."""
    from fastapi import FastAPI, HTTPException
    from fastapi.concurrency import run_in_threadpool
    from fastapi.responses import Response

    batch = BatchOutput(out)
    app = FastAPI(title="superfusion view", docs_url=None, redoc_url=None, openapi_url=None)

    def record(token: str) -> dict:
        r = batch.records.get(token)
        if r is None:
            raise HTTPException(404, f"no sample {token!r} in {batch.out}")
        return r

    @app.get("/api/batch")
    async def listing():
        return {"out": str(batch.out), "summary": batch.summary,
                "scenes": [{"name": s, "frames": toks, "stitched": batch._stitched_file(s).is_file(),
                            "scores": batch.scores.get(s)} for s, toks in batch.scenes().items()],
                "dataset": source is not None, "dataset_error": source_error() if source_error else None}

    @app.get("/api/batch/frame/{token}")
    async def frame(token: str):
        r = record(token)
        grid = BEVGrid(*r["grid"])
        elements = element_dicts(from_submission({"results": {token: r.get("results", [])}})[0].elements)
        if source is None:
            return {"token": token, "scene": r.get("scene"), "grid": r["grid"], "calibration": None, "points_dm": [],
                    "elements": elements, "gt": None, "camera": False, "warnings": r.get("warnings", [])}
        fr, gt = await run_in_threadpool(source.frame, token)
        view = frame_view(fr, grid)
        view.update(elements=elements, gt=None if gt is None else element_dicts(gt, with_confidence=False),
                    camera=True, warnings=r.get("warnings", []))
        return view

    @app.get("/api/batch/camera/{token}")
    async def camera(token: str):
        record(token)
        if source is None:
            raise HTTPException(404, "the dataset of this output is not available")
        data, media = await run_in_threadpool(source.camera, token)
        return Response(data, media_type=media)

    @app.get("/api/batch/stitched/{scene}")
    async def stitched(scene: str):
        m = batch.stitched(scene)
        if m is None:
            raise HTTPException(404, f"no stitched map of {scene!r} (run predict with --stitch)")
        m["gt_margin_m"] = pad = SCENE_GT_MARGIN_M
        if source is not None and m["location"]:
            b = m["box"]
            gt = await run_in_threadpool(source.gt_global, m["location"], (b[0] - pad, b[1] + pad, b[2] - pad, b[3] + pad))
            m["gt"] = None if gt is None else element_dicts(gt, with_confidence=False)
        else:
            m["gt"] = None
        return m

    mount_viewer(app, "batch", {"out": batch.out.name})
    return app
