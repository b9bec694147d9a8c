"""The drive API (service.drives, service.drive_routes): a drive replayed through the API
gives the offline stitcher's map; it survives a restart and a kill -9; two worker
processes posting at once keep it consistent; limits, expiry and per-token isolation.
A stand-in pipeline returns the test road of test_stitch as seen from each frame's pose."""
from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import cv2
import httpx
import numpy as np
from conftest import wait_ready
from fastapi.testclient import TestClient
from test_stitch import GRID, START, U, _global_map

from superfusion.postprocess.pipeline import MapPipeline
from superfusion.postprocess.stitch import stitch
from superfusion.runtime.types import MapElement, MapPrediction
from superfusion.service.app import EXAMPLE_CALIBRATION, create_app
from superfusion.service.drives import DriveLimits, DriveStore
from superfusion.service.inputs import parse_pose
from superfusion.service.settings import Settings

ROAD = _global_map()
YAW = np.radians(30.0)


def pose_json(s: float) -> dict:
    xy = START + s * U
    return {"rotation": [float(np.cos(YAW / 2)), 0.0, 0.0, float(np.sin(YAW / 2))],
            "translation": [float(xy[0]), float(xy[1]), 0.0]}


def frame_elements(token: str, T: np.ndarray) -> list[MapElement]:
    """The road inside the frame's patch, moved sideways by a little noise drawn from the
    token (the same for the API and the offline reference), plus one false divider piece."""
    rng = np.random.default_rng(sum(token.encode()) * 7919 + len(token))
    els = []
    for e in ROAD:
        xy = (e.points - T[:2, 3]) @ T[:2, :2]
        xy = xy[(xy[:, 0] >= 0) & (xy[:, 0] < 90) & (xy[:, 1] >= -15) & (xy[:, 1] < 15)]
        if len(xy) >= 4:
            els.append(MapElement(e.cls, xy[1:-1] + np.array([0.0, rng.normal(0, 0.15)]), 0.9))
    x0, y0 = rng.uniform(10, 80), rng.uniform(-12, 12)
    els.append(MapElement(1, np.array([[x0, y0], [x0 + 4, y0 + 0.5]]), 0.5))
    return els


class FakeEngine:
    sha256 = "0" * 64


class RoadPipeline(MapPipeline):
    """Stands in for the network: the road as seen from the frame's pose."""

    grid = GRID  # type: ignore[assignment]
    engine = FakeEngine()  # type: ignore[assignment]

    def __init__(self):
        pass

    def predict(self, frame, prepared=None):
        T = np.asarray(frame.ego_pose, float)
        return MapPrediction(frame.token, frame_elements(frame.token, T), T, {"inference": 1.0})


def app_factory():
    """For the subprocess servers (uvicorn --factory test_drives:app_factory): settings
    from the environment (SUPERFUSION_DRIVES_DIR ...)."""
    return create_app(lambda: RoadPipeline(), Settings(max_body_bytes=4 * 2**20))


def reference(tokens_s: list[tuple[str, float]]):
    preds = [MapPrediction(t, frame_elements(t, parse_pose(pose_json(s), "p")), parse_pose(pose_json(s), "p"))
             for t, s in tokens_s]
    return stitch(preds, GRID)


def _parts(token: str, s: float, timestamp: int | None = None):
    jpg = cv2.imencode(".jpg", np.full((90, 160, 3), 128, np.uint8))[1].tobytes()
    calib = {**EXAMPLE_CALIBRATION, "ego_pose": pose_json(s), "token": token}
    files = {"image": ("cam.jpg", jpg, "image/jpeg"),
             "points": ("lidar.pcd.bin", np.zeros((10, 5), np.float32).tobytes(), "application/octet-stream")}
    data = {"calibration": json.dumps(calib)}
    if timestamp is not None:
        data["timestamp"] = str(timestamp)
    return files, data


def _same_map(body: dict, ref) -> None:
    got = [(e["cls"], np.array(e["pts"])) for e in body["elements"]]
    want = [(e.cls, np.round(e.points, 3)) for e in ref.elements]
    assert len(got) == len(want)
    for (c1, p1), (c2, p2) in zip(got, want):
        assert c1 == c2 and np.array_equal(p1, p2)


def _client(tmp_path, **settings):
    app = create_app(lambda: RoadPipeline(), Settings(max_body_bytes=4 * 2**20, drives_dir=str(tmp_path), **settings))
    c = TestClient(app)
    c.__enter__()
    wait_ready(c)
    return c


FRAMES = [(f"tok{i:02d}", i * 8.0) for i in range(10)]


def test_replay_through_the_api_is_the_offline_stitch_and_survives_a_restart(tmp_path):
    c = _client(tmp_path)
    r = c.post("/v1/drives", json={"location": "boston-seaport"})
    assert r.status_code == 200, r.text
    drive = r.json()["drive_id"]
    order = [3, 0, 1, 2, 5, 4, 6, 7]  # out of order, within the window
    for i in order:
        tok, s = FRAMES[i]
        files, data = _parts(tok, s, timestamp=1_000_000 * i)
        r = c.post(f"/v1/drives/{drive}/frames", files=files, data=data)
        assert r.status_code == 200, r.text
        assert r.json()["drive"]["applied"] and r.json()["elements"]
    files, data = _parts(*FRAMES[2], timestamp=2_000_000)
    r = c.post(f"/v1/drives/{drive}/frames", files=files, data=data)  # the same token again: applied once
    assert r.status_code == 200 and not r.json()["drive"]["applied"] and r.json()["drive"]["frames"] == 8
    body = c.get(f"/v1/drives/{drive}/map").json()
    assert body["version"] == 8 and body["frames"] == 8
    _same_map(body, reference([FRAMES[i] for i in order]))
    assert [p["token"] for p in body["ego_path"]] == [FRAMES[i][0] for i in range(8)]  # by timestamp
    gj = c.get(f"/v1/drives/{drive}/map", params={"format": "geojson"}).json()
    assert gj["features"][0]["properties"]["crs"] == "EPSG:4326" and gj["properties"]["version"] == 8
    png = c.get(f"/v1/drives/{drive}/map", params={"format": "png"})
    assert png.status_code == 200 and png.content[:4] == b"\x89PNG"
    ext = body["extent"]
    half = f"{ext[0]},{ext[1]},{(ext[0] + ext[2]) / 2},{ext[3]}"
    part = c.get(f"/v1/drives/{drive}/map", params={"bbox": half}).json()
    assert part["elements"] and part["bbox"] == [float(x) for x in half.split(",")]
    assert max(max(p[0] for p in e["pts"]) for e in part["elements"]) <= (ext[0] + ext[2]) / 2 + 1e-3  # clipped
    c.__exit__(None, None, None)

    # a new server on the same directory resumes the drive, and goes on with it
    c = _client(tmp_path)
    again = c.get(f"/v1/drives/{drive}/map").json()
    assert again["elements"] == body["elements"] and again["version"] == 8
    for tok, s in FRAMES[8:]:
        files, data = _parts(tok, s, timestamp=1_000_000 * int(tok[3:]))
        assert c.post(f"/v1/drives/{drive}/frames", files=files, data=data).status_code == 200
    _same_map(c.get(f"/v1/drives/{drive}/map").json(), reference(FRAMES))
    assert c.delete(f"/v1/drives/{drive}").status_code == 200
    r = c.get(f"/v1/drives/{drive}/map")
    assert r.status_code == 404 and r.json()["error"]["field"] == "drive_id"
    c.__exit__(None, None, None)


def test_limits_window_expiry_and_tokens(tmp_path, monkeypatch):
    c = _client(tmp_path, drive_max_open=1, drive_max_frames=2, drive_reorder_window_s=5.0)
    drive = c.post("/v1/drives").json()["drive_id"]
    r = c.post("/v1/drives")
    assert r.status_code == 429 and r.json()["error"]["field"] == "drives"
    for i, ts in ((0, 10_000_000), (1, 20_000_000)):
        files, data = _parts(*FRAMES[i], timestamp=ts)
        assert c.post(f"/v1/drives/{drive}/frames", files=files, data=data).status_code == 200
    files, data = _parts(*FRAMES[2], timestamp=21_000_000)
    r = c.post(f"/v1/drives/{drive}/frames", files=files, data=data)
    assert r.status_code == 413 and r.json()["error"]["field"] == "frames"
    c.__exit__(None, None, None)
    c = _client(tmp_path, drive_reorder_window_s=5.0)
    files, data = _parts(*FRAMES[3], timestamp=14_000_000)  # 6 s before the newest
    r = c.post(f"/v1/drives/{drive}/frames", files=files, data=data)
    assert r.status_code == 409 and r.json()["error"]["field"] == "timestamp"
    calib = {**EXAMPLE_CALIBRATION, "token": "x"}
    calib.pop("ego_pose")
    r = c.post(f"/v1/drives/{drive}/frames", files=_parts("x", 0.0)[0], data={"calibration": json.dumps(calib)})
    assert r.status_code == 400 and r.json()["error"]["field"] == "calibration.ego_pose"
    c.__exit__(None, None, None)

    # a drive belongs to the token that opened it: another token does not see it
    monkeypatch.setenv("SUPERFUSION_API_TOKEN", "token-a")
    a = _client(tmp_path / "auth")
    h = {"Authorization": "Bearer token-a"}
    mine = a.post("/v1/drives", headers=h).json()["drive_id"]
    assert a.get(f"/v1/drives/{mine}/map", headers=h).status_code == 200
    assert a.get(f"/v1/drives/{mine}/map").status_code == 401
    a.__exit__(None, None, None)
    monkeypatch.setenv("SUPERFUSION_API_TOKEN", "token-b")
    b = _client(tmp_path / "auth")
    r = b.get(f"/v1/drives/{mine}/map", headers={"Authorization": "Bearer token-b"})
    assert r.status_code == 404
    assert b.delete(f"/v1/drives/{mine}", headers={"Authorization": "Bearer token-b"}).status_code == 404
    b.__exit__(None, None, None)
    monkeypatch.delenv("SUPERFUSION_API_TOKEN")

    # idle drives expire
    store = DriveStore(tmp_path / "idle", GRID, DriveLimits(idle_s=0.0))
    old = store.create()
    time.sleep(0.05)
    assert store.sweep(every_s=0.0) == [old]
    # without a drives directory the routes say so
    app = create_app(lambda: RoadPipeline(), Settings(drives_dir=None))
    with TestClient(app) as off:
        wait_ready(off)
        r = off.post("/v1/drives")
        assert r.status_code == 404 and r.json()["error"]["field"] == "drives_dir"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Server:
    """``uvicorn --factory test_drives:app_factory`` in a subprocess on a free port."""

    def __init__(self, drives: Path, workers: int = 1):
        self.port = _free_port()
        env = {**os.environ, "SUPERFUSION_DRIVES_DIR": str(drives), "OMP_NUM_THREADS": "1"}
        env.pop("SUPERFUSION_API_TOKEN", None)
        self.p = subprocess.Popen([sys.executable, "-m", "uvicorn", "--factory", "test_drives:app_factory",
                                   "--app-dir", str(Path(__file__).parent), "--port", str(self.port),
                                   "--workers", str(workers), "--log-level", "warning"], env=env,
                                  stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
        self.url = f"http://127.0.0.1:{self.port}"
        deadline = time.time() + 40
        while time.time() < deadline:
            try:
                if httpx.get(self.url + "/readyz", timeout=1).status_code == 200:
                    return
            except httpx.HTTPError:
                pass
            time.sleep(0.1)
        self.kill()
        raise RuntimeError("the server did not start")

    def kill(self) -> None:
        os.killpg(self.p.pid, signal.SIGKILL)  # the server and its workers, at once
        self.p.wait(10)


def _post(url: str, drive: str, tok: str, s: float, timeout: float = 30):
    files, data = _parts(tok, s)
    return httpx.post(f"{url}/v1/drives/{drive}/frames", files=files, data=data, timeout=timeout)


def test_kill_9_between_frames_loses_nothing_acknowledged(tmp_path):
    srv = Server(tmp_path)
    try:
        drive = httpx.post(srv.url + "/v1/drives").json()["drive_id"]
        for tok, s in FRAMES[:4]:
            assert _post(srv.url, drive, tok, s).status_code == 200
        # one more in flight when the server dies: it counts only if it was acknowledged
        def in_flight():
            try:
                _post(srv.url, drive, *FRAMES[4])
            except httpx.HTTPError:
                pass  # the server died under it: never acknowledged

        th = threading.Thread(target=in_flight, daemon=True)
        th.start()
        time.sleep(0.02)
    finally:
        srv.kill()
    srv = Server(tmp_path)
    try:
        body = httpx.get(f"{srv.url}/v1/drives/{drive}/map").json()
        assert body["frames"] in (4, 5)
        _same_map(body, reference(FRAMES[:body["frames"]]))
        for tok, s in FRAMES[body["frames"]:7]:
            assert _post(srv.url, drive, tok, s).status_code == 200
        _same_map(httpx.get(f"{srv.url}/v1/drives/{drive}/map").json(), reference(FRAMES[:7]))
    finally:
        srv.kill()


def test_two_workers_posting_at_once_keep_one_consistent_map(tmp_path):
    srv = Server(tmp_path, workers=2)
    try:
        drive = httpx.post(srv.url + "/v1/drives").json()["drive_id"]
        results: list[int] = []

        def send(chunk):
            for tok, s in chunk:
                results.append(_post(srv.url, drive, tok, s, timeout=60).status_code)

        chunks = [FRAMES[i::3] for i in range(3)] + [FRAMES[:2]]  # the last repeats two tokens
        ths = [threading.Thread(target=send, args=(ch,)) for ch in chunks]
        for t in ths:
            t.start()
        for t in ths:
            t.join(120)
        assert results == [200] * 12, results
        body = httpx.get(f"{srv.url}/v1/drives/{drive}/map").json()
        assert body["frames"] == 10 and body["version"] == 10
        _same_map(body, reference(FRAMES))
    finally:
        srv.kill()


def test_superfusion_drive_replays_a_scene_through_the_api(sim_small, tmp_path, capsys):
    import argparse

    from superfusion.cli import drive as drive_cli
    from superfusion.datasets.nuscenes import NuScenesReader

    scene = NuScenesReader(sim_small).scenes()[0]
    srv = Server(tmp_path / "drives")
    try:
        p = argparse.ArgumentParser()
        drive_cli.add_arguments(p)
        out = tmp_path / "map.geojson"
        args = p.parse_args(["--dataroot", str(sim_small), "--scene", scene, "--url", srv.url, "--out", str(out)])
        assert drive_cli.run(args) == 0
    finally:
        srv.kill()
    text = capsys.readouterr().out
    assert "6/6" in text and "from 6 frames (version 6)" in text and "deleted drive" in text
    gj = json.loads(out.read_text())
    assert gj["properties"]["frames"] == 6 and gj["features"][0]["properties"]["crs"] == "EPSG:4326"
    assert not [p for p in (tmp_path / "drives").iterdir() if not p.name.startswith(".")]  # deleted


def test_several_tokens_each_keep_their_own_drives(tmp_path, monkeypatch):
    """SUPERFUSION_API_TOKENS (comma-separated) and a tokens file, with the old single
    SUPERFUSION_API_TOKEN beside them: any of them opens the service, and one token cannot
    read, extend or delete another's drive (404, as for no drive at all)."""
    import pytest

    (tmp_path / "tokens.txt").write_text("# one client a line\ntoken-c\n\n  token-d  \n")
    monkeypatch.setenv("SUPERFUSION_API_TOKEN", "token-a")
    monkeypatch.setenv("SUPERFUSION_API_TOKENS", "token-a, token-b,")
    monkeypatch.setenv("SUPERFUSION_API_TOKENS_FILE", str(tmp_path / "tokens.txt"))
    assert Settings().tokens() == ("token-a", "token-b", "token-c", "token-d")
    c = _client(tmp_path / "drives")
    H = {k: {"Authorization": f"Bearer token-{k}"} for k in "abcd"}
    drive = c.post("/v1/drives", headers=H["a"]).json()["drive_id"]
    files, data = _parts(*FRAMES[0])
    assert c.post(f"/v1/drives/{drive}/frames", files=files, data=data, headers=H["a"]).status_code == 200
    for k in "bcd":
        for r in (c.get(f"/v1/drives/{drive}/map", headers=H[k]),
                  c.post(f"/v1/drives/{drive}/frames", files=files, data=_parts(*FRAMES[1])[1], headers=H[k]),
                  c.delete(f"/v1/drives/{drive}", headers=H[k])):
            assert r.status_code == 404 and r.json()["error"]["field"] == "drive_id", (k, r.text)
        # the rest of the service answers every token
        assert c.get("/metrics", headers=H[k]).status_code == 200
        assert c.get("/v1/model", headers=H[k]).status_code == 200
        assert c.post("/v1/map", files=files, data=data, headers=H[k]).status_code == 200
    for bad in ({}, {"Authorization": "Bearer token-e"}, {"Authorization": "Bearer token-a,token-b"},
                {"Authorization": "Basic token-a"}):
        assert c.get(f"/v1/drives/{drive}/map", headers=bad).status_code == 401
    body = c.get(f"/v1/drives/{drive}/map", headers=H["a"]).json()
    assert body["version"] == 1 and body["frames"] == 1  # untouched by the others
    other = c.post("/v1/drives", headers=H["c"]).json()["drive_id"]
    assert c.get(f"/v1/drives/{other}/map", headers=H["a"]).status_code == 404
    assert c.get(f"/v1/drives/{other}/map", headers=H["c"]).status_code == 200
    assert c.delete(f"/v1/drives/{drive}", headers=H["a"]).status_code == 200
    c.__exit__(None, None, None)

    # a tokens file that is named but missing or empty is an error, never "auth off"
    monkeypatch.setenv("SUPERFUSION_API_TOKENS_FILE", str(tmp_path / "missing.txt"))
    with pytest.raises(ValueError, match="SUPERFUSION_API_TOKENS_FILE"):
        Settings()
    (tmp_path / "empty.txt").write_text("# nobody\n")
    monkeypatch.setenv("SUPERFUSION_API_TOKENS_FILE", str(tmp_path / "empty.txt"))
    with pytest.raises(ValueError, match="holds no token"):
        Settings()
    monkeypatch.setenv("SUPERFUSION_API_TOKENS", "ok,has space")
    monkeypatch.delenv("SUPERFUSION_API_TOKENS_FILE")
    with pytest.raises(ValueError, match="SUPERFUSION_API_TOKENS: token 2"):
        Settings()


def _inside_length(elements: list, box, to=None) -> float:
    """The length (metres) of the elements' lines inside ``box`` (xmin, ymin, xmax, ymax),
    counted on 2 cm samples, each sample tested in ``to``'s coordinates (e.g. lon / lat)."""
    total = 0.0
    for pts in elements:
        pts = np.asarray(pts, float)
        for a, b in zip(pts[:-1], pts[1:]):
            n = max(1, int(np.ceil(np.hypot(*(b - a)) / 0.02)))
            mid = a + (b - a) * ((np.arange(n) + 0.5) / n)[:, None]
            q = mid if to is None else to(mid)
            inside = (q[:, 0] >= box[0]) & (q[:, 0] <= box[2]) & (q[:, 1] >= box[1]) & (q[:, 1] <= box[3])
            total += np.hypot(*(b - a)) * inside.mean()
    return total


def _length(elements: list) -> float:
    return sum(float(np.hypot(*np.diff(np.asarray(p, float), axis=0).T).sum()) for p in elements)


def test_bbox_clips_the_map_in_the_coordinates_of_the_answer(tmp_path):
    """``bbox`` cuts the lines at the box's edges (nothing outside it, every metre inside
    it kept); in global metres for json, png and crs=local, in longitude / latitude for
    GeoJSON in WGS84, where metres are refused (they are no degrees)."""
    from superfusion.runtime.geo import from_wgs84, to_wgs84

    c = _client(tmp_path)
    drive = c.post("/v1/drives", json={"location": "boston-seaport"}).json()["drive_id"]
    for i, (tok, s) in enumerate(FRAMES[:6]):
        files, data = _parts(tok, s, timestamp=1_000_000 * i)
        assert c.post(f"/v1/drives/{drive}/frames", files=files, data=data).status_code == 200
    full = c.get(f"/v1/drives/{drive}/map").json()
    whole = [e["pts"] for e in full["elements"]]
    ext = full["extent"]
    # the middle of the map, a box that cuts the road's lines
    box = (ext[0] + 0.35 * (ext[2] - ext[0]), ext[1] + 0.3 * (ext[3] - ext[1]),
           ext[0] + 0.65 * (ext[2] - ext[0]), ext[1] + 0.7 * (ext[3] - ext[1]))
    q = ",".join(f"{x:.3f}" for x in box)
    box = tuple(float(x) for x in q.split(","))

    part = c.get(f"/v1/drives/{drive}/map", params={"bbox": q}).json()
    got = [e["pts"] for e in part["elements"]]
    xy = np.concatenate([np.asarray(p) for p in got])
    assert (xy[:, 0] >= box[0] - 1e-3).all() and (xy[:, 0] <= box[2] + 1e-3).all()
    assert (xy[:, 1] >= box[1] - 1e-3).all() and (xy[:, 1] <= box[3] + 1e-3).all()
    want = _inside_length(whole, box)
    assert want > 50 and abs(_length(got) - want) < 0.01 * want, (_length(got), want)
    on_edge = np.isclose(xy[:, 0], box[0], atol=2e-3) | np.isclose(xy[:, 0], box[2], atol=2e-3) \
        | np.isclose(xy[:, 1], box[1], atol=2e-3) | np.isclose(xy[:, 1], box[3], atol=2e-3)
    assert on_edge.sum() >= 4  # cut at the edges, not whole lines dropped or kept
    assert {e["confidence_level"] for e in part["elements"]} <= {e["confidence_level"] for e in full["elements"]}

    # GeoJSON in WGS84: the box in degrees (its edges meridians and parallels)
    ll = to_wgs84("boston-seaport", np.array([[box[0], box[1]], [box[2], box[3]]]))
    deg = (ll[0, 0], ll[0, 1], ll[1, 0], ll[1, 1])
    gj = c.get(f"/v1/drives/{drive}/map", params={"format": "geojson", "bbox": ",".join(f"{x:.9f}" for x in deg)})
    assert gj.status_code == 200, gj.text
    doc = gj.json()
    assert doc["properties"]["bbox_crs"] == "EPSG:4326"
    lines = [f["geometry"]["coordinates"] for f in doc["features"]
             if f["geometry"]["type"] == "LineString" and "class" in f["properties"]]
    lonlat = np.concatenate([np.asarray(p) for p in lines])
    assert (lonlat[:, 0] >= deg[0] - 1e-8).all() and (lonlat[:, 0] <= deg[2] + 1e-8).all()
    assert (lonlat[:, 1] >= deg[1] - 1e-8).all() and (lonlat[:, 1] <= deg[3] + 1e-8).all()
    metres = [from_wgs84("boston-seaport", p) for p in lines]
    want = _inside_length(whole, deg, to=lambda p: to_wgs84("boston-seaport", p))
    assert abs(_length(metres) - want) < 0.01 * want, (_length(metres), want)
    ego = [f for f in doc["features"] if f["properties"].get("kind") == "ego_path"]
    assert len(ego[0]["geometry"]["coordinates"]) == 6  # the ego path stays whole
    # metres where degrees are expected: refused, naming the field
    r = c.get(f"/v1/drives/{drive}/map", params={"format": "geojson", "bbox": q})
    assert r.status_code == 400 and r.json()["error"]["field"] == "bbox" and "crs=local" in r.json()["error"]["expected"]
    # crs=local: metres again, the same lines as the json answer
    loc = c.get(f"/v1/drives/{drive}/map", params={"format": "geojson", "crs": "local", "bbox": q}).json()
    assert loc["properties"]["bbox_crs"] == "global metres"
    assert len([f for f in loc["features"] if "class" in f["properties"]]) == len(got)
    png = c.get(f"/v1/drives/{drive}/map", params={"format": "png", "bbox": q})
    assert png.status_code == 200 and png.content[:4] == b"\x89PNG"
    c.__exit__(None, None, None)


class CountingPipeline(RoadPipeline):
    """RoadPipeline that counts the frames it maps (the network's runs)."""

    runs = 0

    def predict(self, frame, prepared=None):
        CountingPipeline.runs += 1
        return super().predict(frame, prepared)


def test_a_frame_sent_again_is_answered_from_the_drive_without_the_network(tmp_path):
    """The second send of a token gets its first answer (kept on disk with the drive, so
    also after a restart), with "applied": false, "replayed": true, and no inference; even
    when the parts sent again differ (the token names the frame)."""
    def client():
        app = create_app(lambda: CountingPipeline(), Settings(max_body_bytes=4 * 2**20, drives_dir=str(tmp_path)))
        c = TestClient(app)
        c.__enter__()
        wait_ready(c)
        return c

    c = client()
    drive = c.post("/v1/drives").json()["drive_id"]
    first = {}
    for tok, s in FRAMES[:3]:
        files, data = _parts(tok, s)
        r = c.post(f"/v1/drives/{drive}/frames", files=files, data=data)
        assert r.status_code == 200 and r.json()["drive"]["applied"]
        first[tok] = r.json()
    runs = CountingPipeline.runs
    assert runs == 3
    files, data = _parts(FRAMES[1][0], 50.0)  # the token of frame 1, another pose
    again = c.post(f"/v1/drives/{drive}/frames", files=files, data=data).json()
    assert CountingPipeline.runs == runs  # the network did not run
    assert again["drive"] == {**first[FRAMES[2][0]]["drive"], "applied": False, "replayed": True}
    assert {k: v for k, v in again.items() if k != "drive"} == {k: v for k, v in first[FRAMES[1][0]].items() if k != "drive"}
    c.__exit__(None, None, None)

    c = client()  # a restarted server answers from the disk
    files, data = _parts(*FRAMES[0])
    again = c.post(f"/v1/drives/{drive}/frames", files=files, data=data).json()
    assert CountingPipeline.runs == runs and again["drive"]["replayed"] and again["drive"]["frames"] == 3
    assert again["elements"] == first[FRAMES[0][0]]["elements"]
    # a bad part is still refused before the stored answer is looked up
    files, data = _parts(*FRAMES[0])
    files["image"] = ("cam.jpg", b"not a jpeg", "image/jpeg")
    assert c.post(f"/v1/drives/{drive}/frames", files=files, data=data).status_code == 400
    files, data = _parts(*FRAMES[3])
    assert c.post(f"/v1/drives/{drive}/frames", files=files, data=data).json()["drive"]["applied"]
    assert CountingPipeline.runs == runs + 1
    body = c.get(f"/v1/drives/{drive}/map").json()
    assert body["frames"] == 4
    _same_map(body, reference(FRAMES[:4]))
    c.__exit__(None, None, None)
