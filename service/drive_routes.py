"""The drive routes: one global map that grows frame by frame (``service.drives``).

- ``POST /v1/drives`` (optional ``location``) -> {"drive_id"}
- ``POST /v1/drives/{drive_id}/frames``: the parts of ``POST /v1/map`` (``calibration`` with
  ``ego_pose`` and a ``token``), optional ``timestamp`` (microseconds) -> the frame's
  elements (as ``/v1/map``) and ``drive``: {applied, version, frames, extent}. A token sent
  again is applied once: it gets the answer its first send got (kept with the drive),
  without running the network again, and ``"applied": false, "replayed": true`` (whatever
  the parts sent again: the token names the frame, as an idempotency key). Frames may
  arrive out of order, up to the reorder window behind the newest timestamp (older: 409).
- ``GET /v1/drives/{drive_id}/map?format=json|geojson|png&bbox=xmin,ymin,xmax,ymax``: the
  map so far in global metres (GeoJSON: WGS84 with the drive's location, as
  ``predict --stitch`` writes it), the ego path; ``bbox`` CLIPS the elements to the box
  (a line crossing its edge is cut there, one leaving and coming back gives two parts) and
  frames the picture. The box is in the coordinates of the answer: longitude, latitude
  (west, south, east, north, degrees) for GeoJSON in WGS84 (``format=geojson``, ``crs=wgs84``
  and a drive with a location), else global metres (json, png, ``crs=local``, no
  location). Clipped rather than filtered: a map client asking for one tile gets what lies
  in it, not every long boundary that touches it whole. The ego path stays whole.
- ``DELETE /v1/drives/{drive_id}``.
- ``GET /v1/drives``: the open drives this token may see (a viewer's drive picker).

Polling a live drive (the map viewer's drive view, ``/viewer/?drive=ID``): every answer of
``/map`` carries ``ETag: W/"drive-<version>"`` and ``X-Drive-Version``; a request with that
tag in ``If-None-Match`` gets 304 and no body until a frame changes the map. The json
answer has ``latest``: the frame applied last, with its BEV patch (``footprint``) and its
own elements in global metres (null before the first frame).

The drives live under ``Settings.drives_dir`` (``serve --drives-dir``); without it these
routes answer 404 saying so.
"""
from __future__ import annotations

import json
import math

import numpy as np
from fastapi import APIRouter, Body, Depends, File, Form, Query, Request, UploadFile
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import JSONResponse, Response

from superfusion.postprocess.drive_map import clip_polyline
from superfusion.postprocess.formats import rest_element, to_rest, yaw_deg
from superfusion.postprocess.pipeline import MapPipeline
from superfusion.runtime.errors import InputError, TooLargeError
from superfusion.runtime.geo import MAP_ORIGINS, from_wgs84, to_wgs84
from superfusion.runtime.types import MapElement

from .drives import DriveError, DriveLimits, DriveStore, owner_of
from .inputs import MultipartFrame
from .middleware import bearer_token
from .schemas import ERROR_RESPONSES, EXAMPLE_CALIBRATION, error_body
from .state import ServiceState, get_pipeline, get_state

#: the drive routes: ``create_app`` includes them under ``/v1`` + ``DRIVES_PREFIX``
router = APIRouter()
DRIVES_PREFIX = "/drives"

DRIVE_ERRORS = {**ERROR_RESPONSES, **{code: ERROR_RESPONSES[400] for code in (404, 409, 429)}}
LOCATIONS = "^(" + "|".join(sorted(MAP_ORIGINS)) + ")$"
#: the most cells a PNG of a drive map covers (else 413: ask for a bbox)
MAX_PNG_CELLS = 16_000_000


def get_drives(request: Request, state: ServiceState = Depends(get_state),
               pipeline: MapPipeline = Depends(get_pipeline)) -> DriveStore:
    """The instance's drive store (made at the first drive request, once the model has
    given its grid); 404 when the server has no drives directory."""
    store = getattr(request.app.state, "drives", None)
    if store is None:
        s = state.settings
        if not s.drives_dir:
            raise DriveError(404, "drives_dir", "a server started with --drives-dir (SUPERFUSION_DRIVES_DIR)",
                             "drives are off on this server")
        store = DriveStore(s.drives_dir, pipeline.grid, DriveLimits(
            max_open=s.drive_max_open, max_frames=s.drive_max_frames, max_tiles=s.drive_max_tiles,
            idle_s=s.drive_idle_s, reorder_window_s=s.drive_reorder_window_s))
        request.app.state.drives = store
    store.sweep()
    return store


def _owner(request: Request, state: ServiceState) -> str | None:
    """The drive owner of this request: the sha256 of its bearer token when auth is on
    (the middleware has checked it is one of ``Settings.tokens()``: each client its own)."""
    if not state.settings.tokens():
        return None
    return owner_of(bearer_token(request.headers.get("authorization", "")))


@router.post("", responses=DRIVE_ERRORS, summary="open a drive: a global map that grows frame by frame")
async def create_drive(request: Request,
                       location: str | None = Query(None, pattern=LOCATIONS, description="the nuScenes map location "
                                                    "of the frames' global frame (GeoJSON in WGS84 with it)"),
                       body: dict | None = Body(None, examples=[{"location": "boston-seaport"}]),
                       state: ServiceState = Depends(get_state), store: DriveStore = Depends(get_drives)):
    if body is not None and location is None:
        loc = body.get("location") if isinstance(body, dict) else None
        if loc is not None and (not isinstance(loc, str) or loc not in MAP_ORIGINS):
            raise InputError("location", f"one of {sorted(MAP_ORIGINS)}", repr(loc)[:80])
        location = loc
    drive_id = await run_in_threadpool(store.create, location, _owner(request, state))
    return {"drive_id": drive_id, "location": location}


@router.get("", responses=DRIVE_ERRORS, summary="the open drives of this token")
async def list_drives(request: Request, state: ServiceState = Depends(get_state),
                      store: DriveStore = Depends(get_drives)):
    drives = await run_in_threadpool(store.open_drives, _owner(request, state))
    return {"drives": [{**d, "extent": None if d["extent"] is None else [round(float(x), 3) for x in d["extent"]]}
                       for d in drives]}


@router.post("/{drive_id}/frames", responses=DRIVE_ERRORS, summary="add one frame to a drive (multipart)")
async def drive_frame(
    drive_id: str, request: Request,
    image: UploadFile = File(..., description="CAM_FRONT image, JPEG or PNG"),
    points: UploadFile = File(..., description="LiDAR key frame: nuScenes .pcd.bin (float32 x5) or .npy (N, 4|5)"),
    calibration: UploadFile | str = Form(..., description="calibration JSON as for /v1/map; ego_pose and token required",
                                         examples=[json.dumps(EXAMPLE_CALIBRATION)]),
    sweeps: list[UploadFile] = File(default=[], description="previous sweeps, one per calibration.sweeps entry"),
    timestamp: int | None = Form(None, ge=0, le=2**62, description="the frame's time in microseconds (orders the "
                                 "ego path; frames older than the reorder window behind the newest are refused)"),
    state: ServiceState = Depends(get_state), pipeline: MapPipeline = Depends(get_pipeline),
    store: DriveStore = Depends(get_drives),
):
    state.admit()
    settings = state.settings
    owner = _owner(request, state)
    await run_in_threadpool(store.check, drive_id, owner)  # 404 before any decoding for an unknown drive
    parts = await MultipartFrame.read(image, points, calibration, sweeps)

    def placed(meta: dict) -> None:
        if meta["ego_pose"] is None:
            raise InputError("calibration.ego_pose", "the frame's ego -> global pose (a drive places frames by it)")
        if not meta["token"]:
            raise InputError("calibration.token", "a non-empty frame token (a drive applies each token once)", "''")

    def decode():
        return parts.decode(settings.max_image_pixels, settings.max_points, check_meta=placed)

    def work():
        frame = decode()
        # a token the drive has applied: its first answer, the network not run again
        stored = store.answer(drive_id, frame.token, owner)
        return frame, stored, (pipeline.predict(frame) if stored is None else None)

    frame, stored, pred = await state.held(work)
    if pred is not None:
        state.metrics.observe_stages(pred.timings_ms)
        body = to_rest(pred, getattr(pipeline.engine, "sha256", ""))
        summary = await run_in_threadpool(store.add_frame, drive_id, pred,
                                          None if timestamp is None else float(timestamp), owner, body)
        if not summary["applied"]:  # sent twice at once: both ran, the one applied first answers both
            stored = await run_in_threadpool(store.answer, drive_id, frame.token, owner)
    if stored is not None:
        body, summary = stored
        summary["replayed"] = True
    body["drive"] = summary
    return body


BBOX_HELP = ("xmin,ymin,xmax,ymax, in the answer's coordinates: lon,lat degrees (west,south,east,north) for "
             "format=geojson with crs=wgs84 on a drive with a location, else global metres; the elements are "
             "clipped to it")


def _bbox(text: str | None) -> tuple[float, float, float, float] | None:
    if text is None:
        return None
    try:
        v = [float(x) for x in text.split(",")]
    except ValueError:
        v = []
    if len(v) != 4 or not all(math.isfinite(x) and abs(x) < 1e8 for x in v) or not (v[0] < v[2] and v[1] < v[3]):
        raise InputError("bbox", "xmin,ymin,xmax,ymax with xmin < xmax and ymin < ymax (global metres, or lon,lat "
                                 "degrees for GeoJSON in WGS84)", text[:80])
    return v[0], v[1], v[2], v[3]


def _check_lonlat(box: tuple[float, float, float, float]) -> None:
    if not (-180 <= box[0] and box[2] <= 180 and -90 <= box[1] and box[3] <= 90):
        raise InputError("bbox", "west,south,east,north in degrees (longitude within +-180, latitude within +-90): "
                                 "the GeoJSON of a drive with a location is in WGS84 (crs=local for metres)",
                         ",".join(f"{x:g}" for x in box))


def clip_elements(elements: list[MapElement], box: tuple[float, float, float, float],
                  location: str | None = None) -> list[MapElement]:
    """``elements`` (global metres) clipped to ``box`` (xmin, ymin, xmax, ymax): in global
    metres, or with ``location`` in longitude / latitude degrees (the points are converted,
    clipped there, and the cut points converted back, so that the parts lie in the box as a
    GIS client draws it: its edges are meridians and parallels, not the map's grid lines).
    Each part keeps its element's class and confidence; parts of zero length are dropped."""
    if not elements:
        return []
    xy = np.concatenate([e.points for e in elements])
    if location is not None:
        xy = to_wgs84(location, xy)
    ends = np.cumsum([len(e.points) for e in elements])[:-1]
    out = []
    for e, pts in zip(elements, np.split(xy, ends)):
        for part, _ in clip_polyline(pts, (box[0], box[2], box[1], box[3]), ("west", "east", "south", "north")):
            out.append(MapElement(e.cls, part if location is None else from_wgs84(location, part), e.confidence))
    return out


@router.get("/{drive_id}/map", responses=DRIVE_ERRORS, summary="a drive's map so far")
async def drive_map(drive_id: str, request: Request,
                    format: str = Query("json", pattern="^(json|geojson|png)$"),
                    bbox: str | None = Query(None, description=BBOX_HELP),
                    crs: str = Query("wgs84", pattern="^(wgs84|local)$"),
                    state: ServiceState = Depends(get_state), store: DriveStore = Depends(get_drives)):
    box = _bbox(bbox)
    owner = _owner(request, state)
    index = await run_in_threadpool(store.check, drive_id, owner)
    if _etag(index["version"]) in _tags(request.headers.get("if-none-match", "")):
        return Response(status_code=304, headers=_version_headers(index["version"]))
    return await run_in_threadpool(_read_map, store, drive_id, owner, format, box, crs)


def _etag(version: int) -> str:
    return f'W/"drive-{int(version)}"'


def _tags(header: str) -> set[str]:
    """The entity tags of an If-None-Match header, each in its weak form (the comparison
    of RFC 9110 for If-None-Match ignores the W/ prefix)."""
    tags = set()
    for t in header.split(","):
        t = t.strip()
        if t:
            tags.add(t if t.startswith("W/") else f"W/{t}")
    return tags


def _version_headers(version: int) -> dict:
    return {"ETag": _etag(version), "X-Drive-Version": str(int(version)), "Cache-Control": "no-cache"}


def _read_map(store: DriveStore, drive_id: str, owner: str | None, fmt: str, box, crs: str):
    from superfusion.postprocess.stitch import StitchedMap
    from superfusion.runtime.grid import BEVGrid

    with store.reading(drive_id, owner) as (m, index):
        location = index.get("location")
        lonlat = fmt == "geojson" and crs == "wgs84" and location is not None  # the answer's coordinates
        elements = m.elements()
        if box is not None:
            if lonlat:
                _check_lonlat(box)
            elements = clip_elements(elements, box, location if lonlat else None)
        order = sorted(range(len(m.frames)), key=lambda i: (m.frames[i].timestamp is None,
                                                           m.frames[i].timestamp or 0.0, i))
        frames = [m.frames[i] for i in order]
        if fmt == "png":
            if not frames:
                raise DriveError(404, "frames", "a drive with at least one frame", "none yet")
            ext = box if box is not None else tuple(index["extent"])
            res = m.res
            r0, c0 = int(np.floor(ext[1] / res)) - 2, int(np.floor(ext[0] / res)) - 2
            r1, c1 = int(np.ceil(ext[3] / res)) + 2, int(np.ceil(ext[2] / res)) + 2
            if (r1 - r0) * (c1 - c0) > MAX_PNG_CELLS:
                raise TooLargeError("bbox", f"a box of at most {MAX_PNG_CELLS} cells of {res:g} m for a picture",
                                    f"{(r1 - r0) * (c1 - c0)} cells")
            obs, votes = m.box(r0, c0, r1, c1)
            g = BEVGrid(res, xmin=0.0, xmax=(c1 - c0) * res, ymin=0.0, ymax=(r1 - r0) * res)
            sm = StitchedMap(elements, np.array([c0 * res, r0 * res]), g, obs, votes,
                             [f.token for f in frames], [f.pose for f in frames])
        else:
            g = BEVGrid(m.res, xmin=0.0, xmax=m.res, ymin=0.0, ymax=m.res)
            sm = StitchedMap(elements, np.zeros(2), g, np.zeros((1, 1), np.uint16), np.zeros((3, 1, 1), np.uint16),
                             [f.token for f in frames], [f.pose for f in frames])
        version, n = index["version"], index["frames"]
        ext = index.get("extent")
        latest = store.latest(drive_id, index) if fmt == "json" else None
    if fmt == "png":
        from superfusion.postprocess.render import encode_png, render_stitched

        return Response(encode_png(render_stitched(sm, title=f"drive {drive_id}: {n} frames, version {version}")),
                        media_type="image/png", headers=_version_headers(version))
    if fmt == "geojson":
        doc = sm.to_geojson(name=drive_id, location=location, crs=crs)
        doc["properties"] = {"drive_id": drive_id, "version": version, "frames": n}
        if box is not None:
            doc["properties"]["bbox"] = list(box)
            doc["properties"]["bbox_crs"] = "EPSG:4326" if crs == "wgs84" and location else "global metres"
        return JSONResponse(doc, headers=_version_headers(version))
    body = {"drive_id": drive_id, "version": version, "frames": n, "location": location,
            "extent": None if ext is None else [round(float(x), 3) for x in ext],
            **({} if box is None else {"bbox": list(box), "bbox_crs": "global metres"}),
            "elements": [rest_element(e) for e in elements],
            "ego_path": [{"token": f.token, "timestamp": f.timestamp, "x": round(float(f.pose[0, 3]), 3),
                          "y": round(float(f.pose[1, 3]), 3), "yaw_deg": yaw_deg(f.pose)} for f in frames],
            "latest": latest}
    return JSONResponse(body, headers=_version_headers(version))


@router.delete("/{drive_id}", responses=DRIVE_ERRORS, summary="close a drive and delete its map")
async def delete_drive(drive_id: str, request: Request, state: ServiceState = Depends(get_state),
                       store: DriveStore = Depends(get_drives)):
    await run_in_threadpool(store.delete, drive_id, _owner(request, state))
    return {"deleted": drive_id}


def add_drive_error_handler(app) -> None:
    """``DriveError`` -> its status (404, 409, 429) with the documented error body."""

    @app.exception_handler(DriveError)
    async def drive_error(request, exc: DriveError):
        headers = {"Retry-After": "60"} if exc.status == 429 else None
        return JSONResponse(status_code=exc.status, headers=headers,
                            content=error_body(exc.field, exc.expected, str(exc)))
