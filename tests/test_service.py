"""REST service: inputs, errors, auth, metrics (with a stand-in pipeline; the real model's
round trip is in test_service_model.py)."""
import base64
import io
import json
import time

import cv2
import numpy as np
import pytest
from conftest import wait_ready
from fastapi.testclient import TestClient

from superfusion.runtime.errors import InputError
from superfusion.runtime.grid import BEVGrid
from superfusion.runtime.types import MapElement, MapPrediction
from superfusion.service.app import EXAMPLE_CALIBRATION, create_app
from superfusion.service.settings import Settings


class FakeEngine:
    sha256 = "0" * 64


class FakePipeline:
    """Echoes the point count back in the element's confidence."""

    grid = BEVGrid(0.3)
    engine = FakeEngine()

    def predict(self, frame):
        e = MapElement(1, np.array([[5.0, 1.0], [40.0, 1.5]]), confidence=min(1.0, len(frame.points) / 1e6))
        return MapPrediction(frame.token, [e], frame.ego_pose, {"inference": 1.0, "vectorize": 0.5})


def _jpeg(w=320, h=180, channels=3):
    img = np.random.default_rng(0).integers(0, 255, (h, w, channels), dtype=np.uint8)
    return cv2.imencode(".png" if channels != 3 else ".jpg", img)[1].tobytes()


def _pcd(n=1000):
    pts = np.random.default_rng(1).normal(size=(n, 5)).astype(np.float32)
    return pts.tobytes()


@pytest.fixture
def client():
    app = create_app(lambda: FakePipeline(), Settings(max_body_bytes=4 * 2**20, max_points=200_000),
                     model_info=lambda: {"preset": "fake"})
    with TestClient(app) as c:
        wait_ready(c)
        yield c


def _post(client, image=None, points=None, calib=None, **params):
    files = {"image": ("cam.jpg", _jpeg() if image is None else image, "image/jpeg"),
             "points": ("lidar.pcd.bin", _pcd() if points is None else points, "application/octet-stream")}
    data = {"calibration": json.dumps(EXAMPLE_CALIBRATION) if calib is None else calib}
    return client.post("/v1/map", files=files, data=data, params=params)


def test_round_trip_multipart_and_json(client):
    r = _post(client)
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["token"] == "my-frame-0001" and body["elements"][0]["type"] == "divider"
    assert np.isclose(body["elements"][0]["confidence_level"], 1000 / 1e6)
    assert body["elements"][0]["pts_global"][0] == [605.0, 1601.0]  # identity rotation + translation
    assert set(body["timings_ms"]) >= {"inference", "vectorize"}
    j = {"image_b64": base64.b64encode(_jpeg()).decode(), "points_b64": base64.b64encode(_pcd(10)).decode(),
         "calibration": EXAMPLE_CALIBRATION}
    r = client.post("/v1/map/json", json=j, params={"render": "true"})
    assert r.status_code == 200 and r.json()["rendering_png_b64"]
    png = base64.b64decode(r.json()["rendering_png_b64"])
    assert cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR) is not None
    r = _post(client, format="png")
    assert r.status_code == 200 and r.headers["content-type"] == "image/png"
    files = {"image": ("cam.jpg", _jpeg(), "image/jpeg"), "points": ("l.pcd.bin", _pcd(), "x"),
             "calibration": ("calib.json", json.dumps(EXAMPLE_CALIBRATION).encode(), "application/json")}
    assert client.post("/v1/map", files=files).status_code == 200  # calibration sent as a file (curl -F c=@f)


def test_npy_points_and_zero_points(client):
    buf = io.BytesIO()
    np.save(buf, np.zeros((7, 4), np.float32))
    assert _post(client, points=buf.getvalue()).status_code == 200
    assert _post(client, points=b"").status_code == 200  # an empty sweep is valid


@pytest.mark.parametrize("kind,field", [
    ("empty_image", "image"), ("corrupt_image", "image"), ("bmp_image", "image"),
    ("ragged_points", "points"), ("nan_points", "points"), ("too_many_points", "points"),
    ("bad_json", "calibration"), ("missing_intrinsics", "calibration.intrinsics"),
    ("singular_intrinsics", "calibration.intrinsics"), ("non_rigid", "calibration.cam_to_ego"),
])
def test_bad_input_is_4xx_naming_the_field(client, kind, field):
    calib = dict(EXAMPLE_CALIBRATION)
    kw = {}
    if kind == "empty_image":
        kw["image"] = b""
    elif kind == "corrupt_image":
        kw["image"] = b"\xff\xd8not a jpeg at all"
    elif kind == "bmp_image":
        kw["image"] = cv2.imencode(".bmp", np.zeros((50, 50, 3), np.uint8))[1].tobytes()
    elif kind == "ragged_points":
        kw["points"] = _pcd(10)[:-3]
    elif kind == "nan_points":
        kw["points"] = np.full((4, 5), np.nan, np.float32).tobytes()
    elif kind == "too_many_points":
        kw["points"] = np.zeros((200_001, 5), np.float32).tobytes()
    elif kind == "bad_json":
        kw["calib"] = "{not json"
    elif kind == "missing_intrinsics":
        calib.pop("intrinsics")
    elif kind == "singular_intrinsics":
        calib["intrinsics"] = [[0, 0, 0], [0, 0, 0], [0, 0, 1]]
    elif kind == "non_rigid":
        calib["cam_to_ego"] = [[2, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]
    if "calib" not in kw:
        kw["calib"] = json.dumps(calib)
    r = _post(client, **kw)
    assert 400 <= r.status_code < 500, r.text
    err = r.json()["error"]
    assert err["field"] == field and err["expected"]


def test_missing_part_and_bad_base64_are_4xx(client):
    r = client.post("/v1/map", files={"image": ("a.jpg", _jpeg(), "image/jpeg")},
                    data={"calibration": json.dumps(EXAMPLE_CALIBRATION)})
    assert r.status_code == 422 and r.json()["error"]["field"] == "points"
    r = client.post("/v1/map/json", json={"image_b64": "***", "points_b64": "", "calibration": {}})
    assert r.status_code == 400 and r.json()["error"]["field"] == "image_b64"


def test_body_over_the_limit_is_413(client):
    r = _post(client, points=np.zeros((300_000, 5), np.float32).tobytes())  # 6 MB > 4 MiB
    assert r.status_code == 413 and r.json()["error"]["field"] == "body"


def test_health_ready_model_metrics(client):
    assert client.get("/healthz").json() == {"status": "ok"}
    assert client.get("/readyz").status_code == 200
    assert client.get("/v1/model").json() == {"preset": "fake"}
    _post(client)
    _post(client, image=b"")
    text = client.get("/metrics").text
    assert 'superfusion_requests_total{endpoint="/v1/map",status="200"}' in text
    assert 'status="400"' in text and "superfusion_stage_seconds_bucket" in text


def test_bearer_auth_when_token_set(monkeypatch):
    monkeypatch.setenv("SUPERFUSION_API_TOKEN", "s3cret")
    app = create_app(lambda: FakePipeline(), Settings())
    with TestClient(app) as c:
        time.sleep(0.05)
        assert _post(c).status_code == 401
        assert c.get("/healthz").status_code == 200
        files = {"image": ("cam.jpg", _jpeg(), "image/jpeg"), "points": ("l.pcd.bin", _pcd(), "x")}
        r = c.post("/v1/map", files=files, data={"calibration": json.dumps(EXAMPLE_CALIBRATION)},
                   headers={"Authorization": "Bearer s3cret"})
        assert r.status_code == 200


def test_not_ready_is_503_and_openapi_lists_both_endpoints():
    import threading

    gate = threading.Event()
    app = create_app(lambda: (gate.wait(5), FakePipeline())[1], Settings())
    with TestClient(app) as c:
        assert c.get("/readyz").status_code == 503
        assert _post(c).status_code == 503
        gate.set()
        paths = c.get("/openapi.json").json()["paths"]
        assert "/v1/map" in paths and "/v1/map/json" in paths


def _png_grey_alpha(grey):
    """A grey + alpha PNG (colour type 4), which OpenCV cannot write."""
    import struct
    import zlib

    h, w = grey.shape
    raw = b"".join(b"\x00" + np.dstack([grey, np.full_like(grey, 255)])[r].tobytes() for r in range(h))

    def chunk(kind, body):
        return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body) & 0xFFFFFFFF)
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 4, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(raw)) + chunk(b"IEND", b""))


def _bomb_jpeg(w, h):
    """A tiny valid-looking JPEG whose frame header claims w x h pixels."""
    small = cv2.imencode(".jpg", np.zeros((16, 16, 3), np.uint8))[1].tobytes()
    i = small.find(b"\xff\xc0")
    return small[:i + 5] + h.to_bytes(2, "big") + w.to_bytes(2, "big") + small[i + 9:]


def test_image_bombs_other_formats_and_truncation_are_refused_before_decoding():
    import tracemalloc

    from superfusion.runtime.errors import TooLargeError
    from superfusion.service.inputs import decode_image, image_header

    bomb = _bomb_jpeg(16000, 16000)
    assert len(bomb) < 1000 and image_header(bomb)[1:] == (16000, 16000)
    tracemalloc.start()
    with pytest.raises(TooLargeError, match="image"):
        decode_image(bomb)
    assert tracemalloc.get_traced_memory()[1] < 10 * 2**20  # nothing the size of the claim was allocated
    tracemalloc.stop()
    png_big = cv2.imencode(".png", np.zeros((8, 8), np.uint8))[1].tobytes()
    png_big = png_big[:16] + (32000).to_bytes(4, "big") + (32000).to_bytes(4, "big") + png_big[24:]
    with pytest.raises(TooLargeError):
        decode_image(png_big)
    img = np.random.default_rng(0).integers(0, 255, (40, 64, 3), np.uint8)
    for ext in (".bmp", ".tiff", ".webp", ".ppm"):
        ok, buf = cv2.imencode(ext, img)
        if ok:
            with pytest.raises(InputError, match="JPEG or PNG"):
                decode_image(buf.tobytes())
    jpg = cv2.imencode(".jpg", img)[1].tobytes()
    with pytest.raises(InputError, match="truncated JPEG"):
        decode_image(jpg[: len(jpg) // 2])
    png = cv2.imencode(".png", img)[1].tobytes()
    with pytest.raises(InputError, match="truncated PNG"):
        decode_image(png[:-20])
    # grey and grey + alpha come out as RGB like colour images
    grey = cv2.imencode(".png", img[..., 0])[1].tobytes()
    ga = _png_grey_alpha(img[..., 0])
    for data in (grey, ga):
        out = decode_image(data)
        assert out.shape == (40, 64, 3) and np.array_equal(out[..., 0], img[..., 0])


def test_image_bomb_is_a_413_naming_the_field(client):
    r = _post(client, image=_bomb_jpeg(8000, 8000))
    assert r.status_code == 413 and r.json()["error"]["field"] == "image"


HOSTILE_CALIBRATIONS = [
    ("image_size NaN", '"image_size": [NaN, 900]', "calibration.image_size"),
    ("image_size Infinity", '"image_size": [Infinity, 900]', "calibration.image_size"),
    ("image_size fraction", '"image_size": [1600.5, 900]', "calibration.image_size"),
    ("huge int in intrinsics", '"intrinsics": [[1' + "0" * 400 + ', 0, 816], [0, 1266, 491], [0, 0, 1]]',
     "calibration.intrinsics"),
    ("huge int in a rotation", '"cam_to_ego": {"rotation": [1' + "0" * 400 + ', 0, 0, 0], "translation": [0, 0, 1]}',
     "calibration.cam_to_ego.rotation"),
    ("sweep dt huge", '"sweeps": [{"dt": 1' + "0" * 400 + ', "sensor_to_key_ego": {"rotation": [1, 0, 0, 0], '
     '"translation": [0, 0, 0]}}]', "calibration.sweeps[0].dt"),
    ("ego_pose NaN", '"ego_pose": {"rotation": [1, 0, 0, 0], "translation": [NaN, 0, 0]}',
     "calibration.ego_pose.translation"),
    ("ego_pose 1e308", '"ego_pose": {"rotation": [1, 0, 0, 0], "translation": [1e308, 0, 0]}', "calibration.ego_pose"),
    ("ego_pose all zero", '"ego_pose": [[0, 0, 0, 0], [0, 0, 0, 0], [0, 0, 0, 0], [0, 0, 0, 0]]',
     "calibration.ego_pose"),
    ("matrix with NaN", '"lidar_to_ego": [[NaN, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]',
     "calibration.lidar_to_ego"),
]


@pytest.mark.parametrize("name,override,field", HOSTILE_CALIBRATIONS, ids=[h[0] for h in HOSTILE_CALIBRATIONS])
def test_hostile_calibration_values_are_4xx_naming_the_field(client, name, override, field):
    # raw JSON text: NaN / Infinity / 400-digit integers are what a client can send
    key = override.split(":")[0]
    text = "{" + override + ", " + ", ".join(
        f"{json.dumps(k)}: {json.dumps(v)}" for k, v in EXAMPLE_CALIBRATION.items() if json.dumps(k) != key) + "}"
    for fmt in ("json", "geojson"):
        r = _post(client, calib=text, format=fmt)
        assert 400 <= r.status_code < 500, (name, r.status_code, r.text)
        assert r.json()["error"]["field"] == field, (name, r.json())


def test_deep_nesting_and_npz_points_are_4xx(client):
    r = _post(client, calib="[" * 5000 + "]" * 5000)
    assert r.status_code == 400 and r.json()["error"]["field"] == "calibration"
    buf = io.BytesIO()
    np.savez(buf, a=np.zeros((10, 5), np.float32))
    files = {"image": ("cam.jpg", _jpeg(), "image/jpeg"), "points": ("p.npy", buf.getvalue(), "x")}
    r = client.post("/v1/map", files=files, data={"calibration": json.dumps(EXAMPLE_CALIBRATION)})
    assert r.status_code == 400 and r.json()["error"]["field"] == "points"


def test_metrics_are_labelled_by_route_and_auth_is_case_insensitive(monkeypatch):
    monkeypatch.setenv("SUPERFUSION_API_TOKEN", "s3cret")
    app = create_app(lambda: FakePipeline(), Settings())
    with TestClient(app) as c:
        wait_ready(c)
        for k in range(300):
            assert c.get(f"/no/such/path/{k}").status_code in (401, 404)
        assert c.get("/metrics").status_code == 401  # metrics need the token when auth is on
        for scheme in ("Bearer", "bearer", "BEARER"):
            m = c.get("/metrics", headers={"Authorization": f"{scheme} s3cret"})
            assert m.status_code == 200, scheme
        assert c.get("/metrics", headers={"Authorization": "Bearer wrong"}).status_code == 401
        assert c.get("/healthz").status_code == 200  # probes stay open
        files = {"image": ("cam.jpg", _jpeg(), "image/jpeg"), "points": ("l.pcd.bin", _pcd(), "x")}
        r = c.post("/v1/map", files=files, data={"calibration": json.dumps(EXAMPLE_CALIBRATION)},
                   headers={"Authorization": "bearer s3cret"})
        assert r.status_code == 200
        text = c.get("/metrics", headers={"Authorization": "Bearer s3cret"}).text
    assert "/no/such/path" not in text and 'endpoint="unmatched"' in text
    assert 'endpoint="/v1/map",status="200"' in text
    assert len(text) < 20_000  # 300 unknown paths add one label, not 300


def test_readyz_does_not_leak_the_load_error():
    def broken():
        raise FileNotFoundError("/secret/place/model.onnx")

    app = create_app(broken, Settings())
    with TestClient(app) as c:
        for _ in range(100):
            r = c.get("/readyz")
            if r.json()["status"] == "failed":
                break
            time.sleep(0.02)
        assert r.status_code == 503 and r.json()["status"] == "failed"
        assert "/secret" not in r.text and "FileNotFoundError" not in r.text


def test_serve_refuses_a_public_address_without_a_token(monkeypatch, tmp_path, capsys):
    from superfusion.cli.main import main

    monkeypatch.delenv("SUPERFUSION_API_TOKEN", raising=False)
    model = tmp_path / "m.onnx"
    model.write_bytes(b"x")
    assert main(["serve", "--model", str(model), "--host", "0.0.0.0"]) != 0
    assert "--allow-no-auth" in capsys.readouterr().err
    # a tokens file named but missing is an error naming it, never auth off
    monkeypatch.setenv("SUPERFUSION_API_TOKENS_FILE", str(tmp_path / "none.txt"))
    assert main(["serve", "--model", str(model), "--host", "0.0.0.0"]) != 0
    assert "SUPERFUSION_API_TOKENS_FILE" in capsys.readouterr().err
    # any of the token variables is auth on: serve goes on to uvicorn
    monkeypatch.delenv("SUPERFUSION_API_TOKENS_FILE")
    monkeypatch.setenv("SUPERFUSION_API_TOKENS", "a-client,another-client")
    import os

    import uvicorn

    started = []
    monkeypatch.setattr(uvicorn, "run", lambda *a, **k: started.append(k["host"]))
    monkeypatch.setattr(os, "environ", dict(os.environ))  # serve hands its flags to the workers here
    assert main(["serve", "--model", str(model), "--host", "0.0.0.0"]) == 0
    assert started == ["0.0.0.0"] and "WITHOUT authentication" not in capsys.readouterr().out


def test_openapi_declares_the_bearer_scheme(client):
    spec = client.get("/openapi.json").json()
    assert spec["components"]["securitySchemes"]["bearer"]["scheme"] == "bearer"
    assert spec["paths"]["/v1/map"]["post"]["security"] == [{"bearer": []}]
    assert "security" not in spec["paths"]["/healthz"]["get"]


def test_healthz_answers_while_requests_decode_and_infer(monkeypatch):
    import threading

    import superfusion.service.inputs as inputs

    real_decode = inputs.decode_image

    def slow_decode(*a, **k):  # a heavy decode (an image bomb's worth of CPU) in the worker thread
        time.sleep(1.0)
        return real_decode(*a, **k)

    monkeypatch.setattr(inputs, "decode_image", slow_decode)  # (multipart parts decode there)
    app = create_app(lambda: FakePipeline(), Settings(max_concurrency=1, max_queue=0))
    with TestClient(app) as c:
        wait_ready(c)
        results = []
        t = threading.Thread(target=lambda: results.append(_post(c).status_code))
        t.start()
        time.sleep(0.2)  # the first request is decoding now
        worst = 0.0
        for _ in range(5):
            t0 = time.perf_counter()
            assert c.get("/healthz").status_code == 200
            worst = max(worst, time.perf_counter() - t0)
        busy = _post(c)  # queue full (1 running, 0 waiting allowed): refused at once, before decoding
        t.join()
    assert worst < 0.1, worst
    assert busy.status_code == 503 and busy.elapsed.total_seconds() < 0.5
    assert results == [200]


def test_every_4xx_has_the_documented_body_chunked_over_limit_is_413():
    app = create_app(lambda: FakePipeline(), Settings(max_body_bytes=200_000))
    with TestClient(app) as c:
        def chunks():
            yield b'--xx\r\nContent-Disposition: form-data; name="image"; filename="a.jpg"\r\n\r\n'
            for _ in range(50):
                yield b"0" * 10_000

        cases = {
            "unknown route": (c.get("/no/such"), 404, "path"),
            "wrong method": (c.get("/v1/map"), 405, "method"),
            "chunked over the limit": (c.post("/v1/map", content=chunks(),
                                              headers={"content-type": "multipart/form-data; boundary=xx"}), 413, "body"),
            "broken JSON": (c.post("/v1/map/json", content=b"{not json",
                                   headers={"content-type": "application/json"}), 422, "body"),
            "missing part": (c.post("/v1/map", files={"image": ("a.jpg", _jpeg(), "image/jpeg")}), 422, "points"),
        }
    for name, (r, status, field) in cases.items():
        assert r.status_code == status, (name, r.status_code, r.text)
        err = r.json()["error"]
        assert err["field"] == field and err["expected"] and err["message"], (name, err)


def test_errors_inside_the_app_are_counted_and_the_server_uses_the_limited_h11_parser(monkeypatch):
    """The metrics middleware counts a request whose handler raised (500) and its status
    codes as sent; uvicorn picks the serve extra's C HTTP parser and event loop."""
    import uvicorn

    class Broken(FakePipeline):
        def predict(self, frame):
            raise RuntimeError("boom")

    app = create_app(lambda: Broken(), Settings())
    with TestClient(app, raise_server_exceptions=False) as c:
        wait_ready(c)
        files = {"image": ("cam.jpg", _jpeg(), "image/jpeg"), "points": ("l.pcd.bin", _pcd(), "x")}
        r = c.post("/v1/map", files=files, data={"calibration": json.dumps(EXAMPLE_CALIBRATION)})
        assert r.status_code == 500
        assert c.get("/nope").status_code == 404
        text = c.get("/metrics").text
    assert 'endpoint="/v1/map",status="500"' in text and 'endpoint="unmatched",status="404"' in text
    assert "superfusion_in_flight 1.0" in text  # the /metrics request itself: the 500 left none behind

    # what `superfusion serve` runs: uvicorn's h11 parser with limits (httptools bounds no header), on uvloop
    config = uvicorn.Config(app, http="superfusion.service.transport:LimitedH11Protocol")
    config.load()
    assert config.http_protocol_class.__name__ == "LimitedH11Protocol"
    assert config.loop == "auto" and __import__("importlib").util.find_spec("uvloop") is not None
