"""Vector map output formats: the SuperFusion / HDMapNet submission JSON and GeoJSON.

Submission layout (one file for a whole split)::

    {"meta": {"use_camera": true, "use_lidar": true, "use_radar": false,
              "use_external": false, "vector": true, "frame": "ego",
              "classes": ["divider", "ped_crossing", "boundary"],   # CLASSES[1:]
              "ego_poses": {token: 4x4 ego -> global, ...}},      # when known
     "results": {token: [{"pts": [[x, y], ...], "pts_num": K,
                          "type": 0 | 1 | 2, "confidence_level": c}, ...]}}

``pts`` are ego metres (x forward, y left) ordered along the line; ``type`` uses
HDMapNet's vector class numbering (0 divider, 1 ped_crossing, 2 boundary), i.e. our
class id minus one; ``confidence_level`` is in [0, 1]. ``meta.ego_poses`` is our
addition (readers of the public layout ignore unknown meta keys).

REST (``to_rest``, the service's ``POST /v1/map`` body): {"token", "model_sha256",
"elements": [{"type", "cls", "pts" (ego metres, mm), "pts_global" (global metres, when
the ego pose is known), "confidence_level"}], "timings_ms", "rendering_png_b64"}.

GeoJSON: a FeatureCollection of LineString features; in the global frame (ego pose known)
coordinates are WGS84 [longitude, latitude] when the map location is known (``runtime.geo``),
else map metres; in the ego frame, ego metres. Properties ``class`` (name), ``class_id``,
``confidence``, ``token``, ``frame``, ``crs`` ("EPSG:4326" or "local") and ``location``.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from superfusion.runtime.errors import InputError
from superfusion.runtime.files import write_atomic
from superfusion.runtime.geo import from_wgs84, lonlat_list
from superfusion.runtime.geometry import ego_xy_to_global
from superfusion.runtime.types import CLASSES, MapElement, MapPrediction

SUBMISSION_CLASSES = CLASSES[1:]  # submission "type" k = class id k + 1
#: the valid submission types, for error messages: "0 (divider), 1 (ped_crossing) or 2 (boundary)"
_TYPES_TEXT = (", ".join(f"{k} ({n})" for k, n in enumerate(SUBMISSION_CLASSES[:-1]))
               + f" or {len(SUBMISSION_CLASSES) - 1} ({SUBMISSION_CLASSES[-1]})")


def submission_meta(use_camera: bool = True, use_lidar: bool = True, **extra) -> dict:
    """The submission's ``meta`` (the public layout's keys, then ``extra``, e.g. the model)."""
    return {"use_camera": use_camera, "use_lidar": use_lidar, "use_radar": False, "use_map": False,
            "use_external": False, "vector": True, "frame": "ego", "classes": list(SUBMISSION_CLASSES), **extra}


def submission_results(pred: MapPrediction) -> list[dict]:
    """One frame's entry of the submission's ``results``."""
    return [{"pts": np.asarray(e.points, float).round(4).tolist(), "pts_num": int(len(e.points)),
             "type": int(e.cls) - 1, "confidence_level": float(e.confidence)} for e in pred.elements]


def to_submission(preds: list[MapPrediction], use_camera: bool = True, use_lidar: bool = True, **meta_extra) -> dict:
    """Predictions of a split -> the submission dict (see the module docstring)."""
    meta = submission_meta(use_camera, use_lidar, **meta_extra)
    results: dict[str, list] = {}
    poses = {}
    for pred in preds:
        results[pred.token] = submission_results(pred)
        if pred.ego_pose is not None:
            poses[pred.token] = np.asarray(pred.ego_pose, float).tolist()
    if poses:
        meta["ego_poses"] = poses
    return {"meta": meta, "results": results}


def from_submission(obj: dict) -> list[MapPrediction]:
    """The submission dict -> predictions (tokens in the file's order). Raises
    ``InputError`` naming the entry that does not fit the layout."""
    if not isinstance(obj, dict) or not isinstance(obj.get("results"), dict):
        raise InputError("submission", 'a dict with a "results" dict of token -> list of vectors',
                         type(obj).__name__ if not isinstance(obj, dict) else f"keys {sorted(obj)}")
    poses = (obj.get("meta") or {}).get("ego_poses") or {}
    out = []
    for token, vectors in obj["results"].items():
        if not isinstance(vectors, list):
            raise InputError(f"results[{token!r}]", "a list of vectors", type(vectors).__name__)
        els = []
        for i, v in enumerate(vectors):
            where = f"results[{token!r}][{i}]"
            try:
                pts = np.asarray(v["pts"], dtype=np.float64).reshape(-1, 2)
                cls = int(v["type"]) + 1
                conf = float(v.get("confidence_level", 1.0))
            except (KeyError, TypeError, ValueError) as e:
                raise InputError(where, '{"pts": [[x, y], ...], "type": 0..%d, "confidence_level": c}'
                                 % (len(SUBMISSION_CLASSES) - 1), str(e)) from None
            if not 1 <= cls < len(CLASSES):
                raise InputError(f"{where}.type", _TYPES_TEXT, str(cls - 1))
            if not np.all(np.isfinite(pts)):
                raise InputError(f"{where}.pts", "finite coordinates", "NaN or inf")
            els.append(MapElement(cls, pts, conf))
        pose = poses.get(token)
        out.append(MapPrediction(token, els, None if pose is None else np.asarray(pose, float)))
    return out


def rest_element(e: MapElement, points=None) -> dict:
    """One element as the REST answers write it: class name and id, ``points`` (default its
    own) rounded to 1 mm, confidence to 4 digits."""
    pts = np.asarray(e.points if points is None else points, dtype=np.float64)
    return {"type": CLASSES[e.cls], "cls": int(e.cls), "pts": np.round(pts, 3).tolist(),
            "confidence_level": round(float(e.confidence), 4)}


def yaw_deg(T) -> float:
    """The heading of a 4x4 pose in degrees (about +z, from +x), rounded to 1e-3."""
    T = np.asarray(T, float)
    return round(float(np.degrees(np.arctan2(T[1, 0], T[0, 0]))), 3)


def to_rest(pred: MapPrediction, model_sha256: str = "", png: bytes | None = None) -> dict:
    """The REST response body of one frame (see the module docstring)."""
    import base64

    T = pred.ego_pose
    elements = []
    for e in pred.elements:
        pts = np.asarray(e.points, dtype=np.float64)
        item = rest_element(e)
        if T is not None:
            item["pts_global"] = np.round(ego_xy_to_global(T, pts), 3).tolist()
        elements.append(item)
    return {"token": pred.token, "model_sha256": model_sha256, "elements": elements,
            "timings_ms": {k: round(float(v), 3) for k, v in pred.timings_ms.items()},
            "warnings": list(pred.warnings),
            "rendering_png_b64": base64.b64encode(png).decode() if png is not None else None}


CRS_CHOICES = ("wgs84", "local")


def check_crs(crs: str) -> None:
    if crs not in CRS_CHOICES:
        raise InputError("crs", '"wgs84" or "local"', repr(crs))


def coordinate_writer(location: str | None, crs: str = "wgs84", georeferenced: bool = True):
    """(write, tag): ``write`` turns (N, 2) metres into GeoJSON coordinates, WGS84
    [longitude, latitude] when the points are georeferenced global metres, the ``location``
    is known and ``crs`` is "wgs84", else metres rounded to 0.1 mm; ``tag`` are the feature
    properties that say which (``crs``, and ``location`` when known)."""
    check_crs(crs)
    geo = georeferenced and crs == "wgs84" and location is not None

    def write(xy) -> list:
        xy = np.asarray(xy, float).reshape(-1, 2)
        return lonlat_list(location, xy) if geo and location is not None else xy.round(4).tolist()

    tag = {"crs": "EPSG:4326" if geo else "local", **({"location": location} if location is not None else {})}
    return write, tag


def to_geojson(pred: MapPrediction, frame: str = "ego", location: str | None = None, crs: str = "wgs84") -> dict:
    """One frame's elements as a GeoJSON FeatureCollection in the ``"ego"`` or the
    ``"global"`` frame (needs ``pred.ego_pose``, 4x4 ego -> global).

    Global coordinates are WGS84 [longitude, latitude] (RFC 7946) when the frame's map
    ``location`` is known and ``crs`` is ``"wgs84"``; with ``crs="local"``, or without a
    location, they stay nuScenes map metres and each feature says so (``crs: "local"``):
    GIS tools would misread them as degrees. Ego-frame coordinates are always metres."""
    if frame not in ("ego", "global"):
        raise InputError("frame", '"ego" or "global"', repr(frame))
    write, tag = coordinate_writer(location, crs, georeferenced=frame == "global")
    T = None
    if frame == "global":
        if pred.ego_pose is None:
            raise InputError("ego_pose", "a known 4x4 ego -> global pose for frame='global'", "None")
        T = np.asarray(pred.ego_pose, float)
    feats = []
    for e in pred.elements:
        xy = np.asarray(e.points, float)
        if T is not None:
            xy = ego_xy_to_global(T, xy)
        props = {"class": e.class_name, "class_id": e.cls, "confidence": float(e.confidence),
                 "token": pred.token, "frame": frame, **tag}
        feats.append({"type": "Feature", "geometry": {"type": "LineString", "coordinates": write(xy)},
                      "properties": props})
    return {"type": "FeatureCollection", "features": feats}


def from_geojson(obj: dict) -> list[MapElement]:
    """Elements of a FeatureCollection written by ``to_geojson``: map metres (converted back
    from longitude / latitude where the features are WGS84)."""
    try:
        out = []
        for f in obj["features"]:
            p = f["properties"]
            pts = f["geometry"]["coordinates"]
            if p.get("crs") == "EPSG:4326":
                pts = from_wgs84(p["location"], pts)
            out.append(MapElement(int(p["class_id"]), pts, float(p.get("confidence", 1.0))))
        return out
    except (KeyError, TypeError, ValueError) as e:
        raise InputError("geojson", "a FeatureCollection of LineStrings with class_id properties", str(e)) from None


def write_json(path, obj) -> Path:
    """Write ``obj`` as JSON atomically: a temporary file in the same folder, then
    ``os.replace`` (readers never see a half-written file)."""
    return write_atomic(path, json.dumps(obj), fsync=False)


def read_json(path) -> dict:
    """Read a JSON file (``InputError`` naming the path when it is not JSON)."""
    try:
        with open(path) as f:
            return json.load(f)
    except json.JSONDecodeError as e:
        raise InputError(str(path), "a JSON file", str(e)) from None
