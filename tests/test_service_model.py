"""The service with the real engine + vectoriser: TestClient and a real uvicorn process on
127.0.0.1 under concurrent clients."""
import json
import socket
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import httpx
import pytest
from fastapi.testclient import TestClient

from superfusion.datasets.nuscenes import NuScenesReader
from superfusion.postprocess.pipeline import MapPipeline
from superfusion.runtime.engine import Engine
from superfusion.service.app import create_app
from superfusion.service.main import wait_until_ready
from superfusion.service.settings import Settings


@pytest.fixture(scope="module")
def request_parts(sim_small):
    """(image bytes, pcd.bin bytes, calibration JSON) of a simulated key frame, as a client sends them."""
    r = NuScenesReader(sim_small, "v1.0-mini")
    tok = r.sample_tokens()[2]
    cam = r.key_sample_data(tok, "CAM_FRONT")
    lidar = r.key_sample_data(tok, "LIDAR_TOP")
    c = r.calibration(tok)
    calib = {**c.to_dict(), "ego_pose": r.ego_pose(lidar).tolist(), "token": tok}
    return r.path(cam).read_bytes(), r.path(lidar).read_bytes(), json.dumps(calib)


def _files(parts, n_points=None):
    img, pcd, calib = parts
    if n_points is not None:
        pcd = pcd[: 20 * n_points]
    return {"image": ("cam.jpg", img, "image/jpeg"), "points": ("lidar.pcd.bin", pcd, "application/octet-stream")}, \
        {"calibration": calib}


def test_real_model_round_trip(tiny_onnx, request_parts):
    _, path = tiny_onnx
    app = create_app(lambda: MapPipeline(Engine(path)), Settings())
    with TestClient(app) as c:
        for _ in range(200):
            if c.get("/readyz").status_code == 200:
                break
            time.sleep(0.05)
        files, data = _files(request_parts)
        r = c.post("/v1/map", files=files, data=data)
        assert r.status_code == 200, r.text
        body = r.json()
        assert set(body["timings_ms"]) >= {"preprocess", "inference", "vectorize"}
        assert isinstance(body["elements"], list)
        r = c.post("/v1/map", files=files, data=data, params={"format": "geojson"})
        assert r.status_code == 200 and r.json()["type"] == "FeatureCollection"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return 0.0


def test_uvicorn_process_under_concurrent_clients(tiny_onnx, request_parts):
    _, path = tiny_onnx
    port = _free_port()
    proc = subprocess.Popen([sys.executable, "-m", "superfusion.cli.main", "serve", "--model", str(path),
                             "--port", str(port), "--threads", "1", "--log-level", "warning"])
    base = f"http://127.0.0.1:{port}"
    try:
        if not wait_until_ready(base, timeout_s=120):
            pytest.fail("server never became ready")
        n_total = len(request_parts[1]) // 20
        counts = [0, 1, 1000, n_total]

        def client(k):
            codes = []
            with httpx.Client(base_url=base, timeout=60) as c:
                for i in range(25):
                    files, data = _files(request_parts, counts[(k + i) % len(counts)])
                    codes.append(c.post("/v1/map", files=files, data=data).status_code)
                codes.append(c.post("/v1/map", files={"image": ("x.jpg", b"junk", "image/jpeg")},
                                    data={"calibration": "{}"}).status_code)
            return codes

        with ThreadPoolExecutor(8) as ex:  # warm-up round, then measure memory over a second round
            first = [c for codes in ex.map(client, range(8)) for c in codes]
        rss0 = _rss_mb(proc.pid)
        with ThreadPoolExecutor(8) as ex:
            second = [c for codes in ex.map(client, range(8)) for c in codes]
        rss1 = _rss_mb(proc.pid)
        codes = first + second
        assert not [c for c in codes if c >= 500], sorted(set(codes))
        assert codes.count(200) == 2 * 8 * 25
        assert rss1 - rss0 < 100, f"RSS grew {rss1 - rss0:.0f} MB over 200 requests"
        m = httpx.get(f"{base}/metrics").text
        assert 'superfusion_requests_total{endpoint="/v1/map",status="200"}' in m
        assert httpx.get(f"{base}/v1/model").json()["sha256"]
    finally:
        proc.terminate()
        proc.wait(timeout=30)


def _model_body(client) -> dict:
    for _ in range(1200):
        r = client.get("/readyz")
        if r.status_code == 200:
            break
        assert r.json()["status"] == "loading", r.text
        time.sleep(0.05)
    r = client.get("/v1/model")
    assert r.status_code == 200, r.text
    return r.json()


def test_v1_model_says_what_auto_chose_and_why(tiny_onnx, tmp_path, monkeypatch):
    """``GET /v1/model`` with ``--backend auto``: the backend chosen, each candidate's median
    and argmax agreement, whether it came from the cache (the second start) - and no path
    of the server's."""
    from superfusion.runtime.engine import AUTO_MIN_AGREEMENT, choose_auto
    from superfusion.service.main import app_from_env

    _, path = tiny_onnx
    monkeypatch.setenv("SUPERFUSION_MODEL", str(path))
    monkeypatch.setenv("SUPERFUSION_BACKEND", "auto")
    monkeypatch.setenv("SUPERFUSION_CACHE_DIR", str(tmp_path / "cache"))
    bodies = []
    for _ in range(2):
        with TestClient(app_from_env()) as c:
            bodies.append(_model_body(c))
    first, second = bodies
    choice = first["backend_choice"]
    assert choice["chosen"] == first["backend"] and choice["from_cache"] is False and choice["cached"] is True
    assert {"ort", "openvino-fp32"} <= set(choice["candidates"]) and choice["frames"] == 1
    assert choice["min_agreement"] == AUTO_MIN_AGREEMENT and choice["cpu"]
    assert all(set(c) == {"median_ms", "argmax_agreement"} for c in choice["candidates"].values())
    assert choice["chosen"] == choose_auto(choice["candidates"], AUTO_MIN_AGREEMENT)
    assert second["backend_choice"] == {**choice, "from_cache": True} and second["backend"] == first["backend"]
    assert str(tmp_path) not in json.dumps(first) + json.dumps(second)
    monkeypatch.setenv("SUPERFUSION_CACHE_DIR", "off")  # (what `serve --backend-cache off` sets)
    with TestClient(app_from_env()) as c:
        off = _model_body(c)["backend_choice"]
    assert off["from_cache"] is False and off["cached"] is False
    monkeypatch.setenv("SUPERFUSION_BACKEND", "ort")
    with TestClient(app_from_env()) as c:
        forced = _model_body(c)
    assert forced["backend"] == "ort" and forced["backend_choice"] is None
