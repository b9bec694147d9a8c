"""Transport and decode limits (issue 31), the hostile requests that found them as bounded
tests: a header bomb, trickled headers and bodies, too many connections, a scan-bomb JPEG,
damaged inputs; and what is open with a token set, /metrics labels, /v1/model's metadata.

The transport tests run a real uvicorn on 127.0.0.1 with ``service.transport``'s protocol
(what ``superfusion serve`` runs) and small limits, so that each finishes in seconds."""
import json
import socket
import threading
import time

import cv2
import httpx
import numpy as np
import pytest
from fastapi.testclient import TestClient
from test_service import FakePipeline, _jpeg, _pcd, _post
from test_service_fuzz import LiveServer as _LiveServer

from superfusion.postprocess.pipeline import MapPipeline
from superfusion.runtime.errors import InputError, TooLargeError
from superfusion.runtime.grid import BEVGrid
from superfusion.runtime.images import MAX_JPEG_SCANS, check_image_data
from superfusion.service.app import EXAMPLE_CALIBRATION, create_app
from superfusion.service.inputs import decode_image
from superfusion.service.settings import Settings, TransportLimits
from superfusion.service.transport import LimitedH11Protocol

LIMITS = TransportLimits(max_header_bytes=16 * 2**10, header_timeout_s=1.0, body_min_bytes_per_s=2000,
                         body_grace_s=0.5, max_connections=64)


class _Protocol(LimitedH11Protocol):
    def __init__(self, *args, **kwargs):
        super().__init__(*args, limits=LIMITS, **kwargs)


class LiveServer(_LiveServer):
    """uvicorn with the limited h11 protocol (``LIMITS``) on 127.0.0.1 (a free port), in a thread."""

    def __init__(self, app):
        super().__init__(app, log_level="critical", http=_Protocol, timeout_keep_alive=5)

    def connections(self) -> int:
        return len(self.server.server_state.connections)


@pytest.fixture(scope="module")
def live():
    app = create_app(lambda: FakePipeline(), Settings(max_body_bytes=4 * 2**20), model_info=lambda: {"preset": "x"})
    with LiveServer(app) as s:
        yield s


def _connect(port: int) -> socket.socket:
    return socket.create_connection(("127.0.0.1", port), timeout=10)


def _read_all(s: socket.socket) -> bytes:
    """What the server sent until it closed the connection."""
    chunks = []
    try:
        while True:
            c = s.recv(65536)
            if not c:
                break
            chunks.append(c)
    except (ConnectionResetError, socket.timeout):
        pass
    return b"".join(chunks)


def _healthz_ms(url: str) -> float:
    t = time.perf_counter()
    assert httpx.get(url + "/healthz", timeout=5).status_code == 200
    return (time.perf_counter() - t) * 1e3


def _status(raw: bytes) -> int:
    return int(raw.split(b" ", 2)[1]) if raw.startswith(b"HTTP/1.1 ") else 0


def test_a_128_mb_header_is_refused_at_once_and_healthz_stays_fast(live):
    s = _connect(live.port)
    chunk = b"a" * 2**20
    t0 = time.perf_counter()

    def bomb():
        try:
            s.sendall(b"GET /healthz HTTP/1.1\r\nHost: x\r\nX-A: ")
            for _ in range(128):
                s.sendall(chunk)
        except OSError:
            pass  # the server closed the connection: the point

    sender = threading.Thread(target=bomb, daemon=True)
    sender.start()
    first = s.recv(65536)
    refused_ms = (time.perf_counter() - t0) * 1e3
    probe_ms = _healthz_ms(live.url)
    sender.join(10)
    s.close()
    print(json.dumps({"header_bomb_refused_ms": round(refused_ms, 1), "healthz_ms": round(probe_ms, 1)}))
    assert _status(first) == 431, first[:200]
    body = json.loads(first.split(b"\r\n\r\n", 1)[1])
    assert body["error"]["field"] == "headers" and str(LIMITS.max_header_bytes) in body["error"]["expected"]
    assert refused_ms < 1000 and probe_ms < 1000  # (~10 ms each on a quiet machine)
    # a request with headers just under the limit still works, several on one connection
    with httpx.Client(base_url=live.url) as c:
        for _ in range(3):
            assert c.get("/healthz", headers={"X-B": "b" * (LIMITS.max_header_bytes - 1024)}).status_code == 200


def test_too_many_header_fields_are_431():
    app = create_app(lambda: FakePipeline(), Settings(max_headers=20))
    with TestClient(app) as c:
        assert c.get("/healthz", headers={f"x-h{i}": "1" for i in range(10)}).status_code == 200
        r = c.get("/healthz", headers={f"x-h{i}": "1" for i in range(30)})
    assert r.status_code == 431 and r.json()["error"]["field"] == "headers"


def test_trickling_header_connections_are_closed_within_the_header_timeout(live):
    n = 40
    socks = [_connect(live.port) for _ in range(n)]
    for s in socks:
        s.sendall(b"GET /healthz HTTP/1.1\r\nHost: x\r\n")
    t0 = time.perf_counter()
    closed: dict[int, tuple[float, bytes]] = {}
    while len(closed) < n and time.perf_counter() - t0 < 4 + LIMITS.header_timeout_s:
        for i, s in enumerate(socks):
            if i in closed:
                continue
            try:
                s.sendall(b"X-Slow: 1\r\n")  # one header line at a time, never the end of the headers
            except OSError:
                closed[i] = (time.perf_counter() - t0, _read_all(s))
                continue
            s.settimeout(0.001)
            try:
                got = s.recv(65536)
                closed[i] = (time.perf_counter() - t0, got + _read_all(s))
            except (BlockingIOError, socket.timeout):
                pass
            except OSError:
                closed[i] = (time.perf_counter() - t0, b"")
        assert _healthz_ms(live.url) < 1000  # nobody else notices
        time.sleep(0.2)
    for s in socks:
        s.close()
    assert len(closed) == n  # every one closed
    assert max(t for t, _ in closed.values()) < LIMITS.header_timeout_s + 3  # (~0.2 s late on a quiet machine)
    statuses = {_status(raw) for _, raw in closed.values()}
    assert statuses <= {408, 0} and 408 in statuses  # 408, or just closed when the reset came first
    deadline = time.time() + 3
    while live.connections() > 0 and time.time() < deadline:
        time.sleep(0.05)
    assert live.connections() == 0


def test_a_trickled_body_gets_408_and_a_fast_one_goes_through(live):
    s = _connect(live.port)
    s.sendall(b"POST /v1/map/json HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
              b"Content-Length: 100000\r\n\r\n{")
    t0 = time.perf_counter()
    raw = b""
    s.settimeout(0.001)
    while time.perf_counter() - t0 < 5:
        try:
            s.sendall(b" " * 20)  # 100 bytes/s, under the 2000 bytes/s minimum
        except OSError:
            break
        try:
            raw = s.recv(65536)
            break
        except (BlockingIOError, socket.timeout):
            time.sleep(0.2)
    took = time.perf_counter() - t0
    s.settimeout(2)
    raw += _read_all(s)
    s.close()
    assert _status(raw) == 408, raw[:200]
    assert json.loads(raw.split(b"\r\n\r\n", 1)[1])["error"]["field"] == "body"
    assert took < LIMITS.body_grace_s + 2
    # a body that arrives at once: the request reaches the app (422: not a map request)
    r = httpx.post(live.url + "/v1/map/json", content=b"{" + b" " * 200_000 + b"}",
                   headers={"content-type": "application/json"}, timeout=10)
    assert r.status_code == 422
    # a real multipart map request through the same server
    files = {"image": ("cam.jpg", _jpeg(), "image/jpeg"), "points": ("l.pcd.bin", _pcd(), "x")}
    r = httpx.post(live.url + "/v1/map", files=files, data={"calibration": json.dumps(EXAMPLE_CALIBRATION)},
                   timeout=20)
    assert r.status_code == 200, r.text


def test_connections_over_the_limit_get_503():
    app = create_app(lambda: FakePipeline(), Settings())
    global LIMITS
    saved = LIMITS
    LIMITS = TransportLimits(max_connections=4, header_timeout_s=5)
    try:
        with LiveServer(app) as live:
            held = [_connect(live.port) for _ in range(4)]
            time.sleep(0.2)
            extra = _connect(live.port)
            raw = _read_all(extra)
            assert _status(raw) == 503 and b"too many open connections" in raw
            for s in held:
                s.close()
            time.sleep(0.2)
            assert _healthz_ms(live.url) < 1000  # room again
    finally:
        LIMITS = saved


# ---- decode limits -------------------------------------------------------------------

def _progressive(w=2400, h=2400) -> bytes:
    img = np.full((h, w, 3), 90, np.uint8)
    img[:, : w // 2] = 160
    return cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_PROGRESSIVE, 1])[1].tobytes()


def _scan_bomb(n: int) -> bytes:
    """A 2400 x 2400 progressive JPEG whose smallest scan (an AC scan of a few bytes: the
    picture is two flat halves) is repeated ``n`` times before the end of the image."""
    data = _progressive()
    starts = [i for i in range(len(data) - 1) if data[i] == 0xFF and data[i + 1] == 0xDA]
    scans = [data[a:b] for a, b in zip(starts, starts[1:] + [len(data) - 2])]
    scan = min(scans, key=len)
    return data[:-2] + scan * n + b"\xff\xd9"


def test_a_scan_bomb_jpeg_is_refused_before_decoding():
    bomb = _scan_bomb(12_000)
    t = time.perf_counter()
    with pytest.raises(TooLargeError, match="scans"):
        decode_image(bomb)
    assert (time.perf_counter() - t) < 0.1
    ok = _progressive()
    assert decode_image(ok).shape == (2400, 2400, 3)  # an ordinary progressive file (10 scans) decodes
    check_image_data(_scan_bomb(MAX_JPEG_SCANS - 12))
    app = create_app(lambda: FakePipeline(), Settings())
    with TestClient(app) as c:
        t = time.perf_counter()
        r = _post(c, image=bomb)
        took = time.perf_counter() - t
    assert r.status_code == 413 and r.json()["error"]["field"] == "image" and "scans" in r.json()["error"]["expected"]
    assert took < 1.0


def test_decoding_takes_a_concurrency_slot(monkeypatch):
    """At most ``max_concurrency`` decodes run at once: a costly image waits for a slot."""
    from concurrent.futures import ThreadPoolExecutor

    from superfusion.service import inputs

    running, peak, lock = [0], [0], threading.Lock()
    real = inputs.decode_image

    def slow_decode(*args, **kwargs):
        with lock:
            running[0] += 1
            peak[0] = max(peak[0], running[0])
        time.sleep(0.15)
        with lock:
            running[0] -= 1
        return real(*args, **kwargs)

    monkeypatch.setattr(inputs, "decode_image", slow_decode)  # (multipart parts decode there)
    app = create_app(lambda: FakePipeline(), Settings(max_concurrency=1, max_queue=8))
    with LiveServer(app) as live:
        files = {"image": ("cam.jpg", _jpeg(), "image/jpeg"), "points": ("l.pcd.bin", _pcd(), "x")}
        data = {"calibration": json.dumps(EXAMPLE_CALIBRATION)}
        with ThreadPoolExecutor(4) as ex:
            codes = list(ex.map(lambda _: httpx.post(live.url + "/v1/map", files=files, data=data,
                                                      timeout=20).status_code, range(4)))
    assert codes == [200] * 4 and peak[0] == 1


def _claims(w: int, h: int, data_w=16, data_h=16) -> bytes:
    """A complete JPEG of ``data_w x data_h`` pixels whose frame header claims ``w x h``."""
    small = cv2.imencode(".jpg", np.full((data_h, data_w, 3), 99, np.uint8))[1].tobytes()
    i = small.find(b"\xff\xc0")
    return small[:i + 5] + h.to_bytes(2, "big") + w.to_bytes(2, "big") + small[i + 9:]


def test_a_jpeg_whose_data_cannot_cover_its_frame_is_400():
    with pytest.raises(InputError, match="2400x2400") as e:
        decode_image(_claims(2400, 2400))
    assert e.type is InputError  # not "too large": the file is damaged
    app = create_app(lambda: FakePipeline(), Settings())
    with TestClient(app) as c:
        r = _post(c, image=_claims(2400, 2400))
        assert r.status_code == 400 and "every 8x8 block" in r.json()["error"]["expected"]
        assert _post(c, image=_claims(16000, 16000)).status_code == 413  # the pixel limit comes first
    for w, h in ((16, 16), (320, 180), (1600, 900)):  # whole files pass, grey, colour, optimised
        rng = np.random.default_rng(0)
        for img in (np.full((h, w), 7, np.uint8), rng.integers(0, 255, (h, w, 3), dtype=np.uint8)):
            for params in ([], [cv2.IMWRITE_JPEG_OPTIMIZE, 1], [cv2.IMWRITE_JPEG_PROGRESSIVE, 1]):
                check_image_data(cv2.imencode(".jpg", img, params)[1].tobytes())


class _ZeroEngine:
    """A network that sees nothing: what the pipeline does around it is under test."""

    sha256 = "0" * 64
    grid = BEVGrid(0.5)
    sweeps = None

    def infer(self, frame):
        h, w = self.grid.shape
        return ({"semantic": np.zeros((4, h, w), np.float32), "embedding": np.zeros((2, h, w), np.float32),
                 "direction": np.zeros((37, h, w), np.float32)}, {"inference": 1.0})


def test_an_empty_point_cloud_is_mapped_with_a_warning():
    app = create_app(lambda: MapPipeline(_ZeroEngine()), Settings())
    with TestClient(app) as c:
        for _ in range(100):
            if c.get("/readyz").status_code == 200:
                break
            time.sleep(0.02)
        r = _post(c, points=b"")
        assert r.status_code == 200, r.text
        assert any(w.startswith("lidar_points:") for w in r.json()["warnings"])
        r = _post(c)
        assert r.status_code == 200 and not r.json()["warnings"]


# ---- auth, metrics, model info -------------------------------------------------------

def test_what_is_open_with_a_token_set():
    from superfusion.service.middleware import OPEN_PATHS

    app = create_app(lambda: FakePipeline(), Settings(api_token="s3cret"), model_info=lambda: {"model": "m.onnx"})
    auth = {"Authorization": "Bearer s3cret"}
    with TestClient(app) as c:
        for path in sorted(OPEN_PATHS):
            assert c.get(path, follow_redirects=False).status_code in (200, 307, 308), path
        for path in ("/v1/model", "/metrics", "/viewer/example.json"):
            assert c.get(path).status_code == 401, path
            assert c.get(path, headers=auth).status_code == 200, path
        assert c.get("/redoc").status_code == 200 and c.get("/docs").status_code == 200
        assert _post(c).status_code == 401
        text = c.get("/metrics", headers=auth).text
    # 401s of real routes are labelled by their route template, not "unmatched"
    assert 'endpoint="/v1/model",status="401"' in text and 'endpoint="/v1/map",status="401"' in text
    assert 'endpoint="/viewer",status="401"' in text


def test_v1_model_shows_no_absolute_paths_of_the_build_machine():
    from superfusion.service.main import model_info, public_metadata

    training = {"dataroot": "/work/data/bench2/trainval", "checkpoint": "runs/s1/checkpoint.pt",
                "folders": ["C:\\data\\nuscenes", "~/x/y"], "epoch": 12}
    meta = {"superfusion.training_data": json.dumps(training), "superfusion.version": "0.1.0",
            "superfusion.config": '{"preset": "long"}'}
    out = public_metadata(meta)
    got = json.loads(out["superfusion.training_data"])
    assert got == {"dataroot": "trainval", "checkpoint": "runs/s1/checkpoint.pt", "folders": ["nuscenes", "y"],
                   "epoch": 12}
    assert out["superfusion.version"] == "0.1.0" and out["superfusion.config"] == meta["superfusion.config"]

    class E:
        sha256, backend, auto_trial, metadata = "ab" * 32, "ort", None, meta

    info = model_info(E(), "/srv/models/m.onnx")
    assert info["model"] == "m.onnx" and "/work/" not in json.dumps(info)


def test_serve_runs_uvicorn_with_the_limited_protocol(monkeypatch, tmp_path):
    import argparse

    import uvicorn
    from uvicorn.importer import import_from_string

    from superfusion.cli import serve

    model = tmp_path / "m.onnx"
    model.write_bytes(b"x")
    seen = {}
    monkeypatch.setattr(uvicorn, "run", lambda app, **kw: seen.update(kw, app=app))
    for name in ("SUPERFUSION_MAX_HEADER_BYTES", "SUPERFUSION_HEADER_TIMEOUT_S", "SUPERFUSION_MAX_CONNECTIONS",
                 "SUPERFUSION_MODEL", "SUPERFUSION_THREADS", "SUPERFUSION_BACKEND", "SUPERFUSION_MAX_CONCURRENCY"):
        monkeypatch.delenv(name, raising=False)
    p = argparse.ArgumentParser()
    serve.add_arguments(p)
    args = p.parse_args(["--model", str(model), "--max-header-bytes", "8192", "--header-timeout", "2.5",
                         "--max-connections", "9"])
    assert serve.run(args) == 0
    assert import_from_string(seen["http"]) is LimitedH11Protocol
    limits = TransportLimits.from_env()
    assert (limits.max_header_bytes, limits.header_timeout_s, limits.max_connections) == (8192, 2.5, 9)
    with pytest.raises(InputError, match="--header-timeout"):
        serve.run(p.parse_args(["--model", str(model), "--header-timeout", "0"]))
