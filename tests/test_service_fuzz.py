"""Bounded fuzzing of the REST service, in CI: schema-driven cases (schemathesis, from the
service's own OpenAPI document) and mutations of valid requests (hostile values in the
calibration, damaged images and points, wrong content types, cut bodies), each through
FastAPI's TestClient AND a real uvicorn on 127.0.0.1. Every answer is below 500; every 4xx
has the documented {"error": {field, expected, message}} body; /healthz stays fast while
hostile requests are being decoded; the process's RSS stays bounded. The counts, statuses,
worst /healthz latency and RSS growth are printed (run with -s to read them)."""
from __future__ import annotations

import collections
import json
import random
import resource
import socket
import threading
import time

import cv2
import httpx
import numpy as np
import pytest
import schemathesis  # a dev dependency: the fuzz tests always run
from conftest import wait_ready
from hypothesis import HealthCheck, settings
from test_service import FakePipeline

from superfusion.service.app import EXAMPLE_CALIBRATION, create_app
from superfusion.service.settings import Settings

N_MUTATIONS = 120  # per transport
TIME_LIMIT_S = 60.0  # per transport, whatever the machine


def _app():
    return create_app(lambda: FakePipeline(), Settings(max_body_bytes=4 * 2**20, max_points=200_000,
                                                       max_image_pixels=4_000_000), model_info=lambda: {"preset": "fake"})


class LiveServer:
    """A real uvicorn serving ``app`` on 127.0.0.1 (a free port) in a thread; ``config``:
    more ``uvicorn.Config`` arguments (e.g. ``http=``, the protocol class)."""

    def __init__(self, app, **config):
        import uvicorn

        self.sock = socket.socket()
        self.sock.bind(("127.0.0.1", 0))
        self.port = self.sock.getsockname()[1]
        self.server = uvicorn.Server(uvicorn.Config(app, **{"log_level": "warning", "lifespan": "on", **config}))
        self.thread = threading.Thread(target=self.server.run, kwargs={"sockets": [self.sock]}, daemon=True)

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def __enter__(self):
        self.thread.start()
        deadline = time.time() + 20
        while time.time() < deadline:
            try:
                if httpx.get(self.url + "/readyz", timeout=1).status_code == 200:
                    return self
            except httpx.HTTPError:
                pass
            time.sleep(0.05)
        raise RuntimeError("uvicorn did not become ready")

    def __exit__(self, *exc):
        self.server.should_exit = True
        self.thread.join(10)
        self.sock.close()


@pytest.fixture(scope="module")
def live():
    with LiveServer(_app()) as srv:
        yield srv


@pytest.fixture(scope="module")
def asgi_schema():
    return schemathesis.openapi.from_asgi("/openapi.json", _app())


@pytest.fixture(scope="module")
def live_schema(live):
    return schemathesis.openapi.from_url(live.url + "/openapi.json")


def _check(status: int, body: bytes, what) -> None:
    assert status < 500, (what, status, body[:300])
    if 400 <= status < 500:
        err = json.loads(body)["error"]
        assert err["field"] and err["expected"] and err["message"], (what, err)


def _schema_cases(schema) -> dict:
    """Run every operation of ``schema`` on ``MAX_EXAMPLES`` generated cases, sent by the
    schema's own transport (ASGI or HTTP); returns the status counts per operation."""
    from hypothesis import given

    counts: dict = {}
    for res in schema.get_all_operations():
        op = res.ok()
        seen: collections.Counter = collections.Counter()

        @given(case=op.as_strategy())
        @settings(max_examples=MAX_EXAMPLES, deadline=None, suppress_health_check=list(HealthCheck),
                  database=None, derandomize=True)
        def run(case):
            r = case.call()
            _check(r.status_code, r.content, op.label)
            seen[r.status_code] += 1

        run()
        counts[op.label] = dict(seen)
    return counts


MAX_EXAMPLES = 15


def test_schema_cases_through_testclient(asgi_schema):
    counts = _schema_cases(asgi_schema)
    print(json.dumps({"schemathesis": "testclient", "cases": counts}))
    assert "POST /v1/map" in counts and sum(counts["POST /v1/map"].values()) >= 5


def test_schema_cases_through_uvicorn(live_schema):
    counts = _schema_cases(live_schema)
    print(json.dumps({"schemathesis": "uvicorn", "cases": counts}))
    assert "POST /v1/map/json" in counts and sum(counts["POST /v1/map/json"].values()) >= 5


# --- mutations of valid requests ------------------------------------------------------
HOSTILE = [float("nan"), float("inf"), -float("inf"), 1e308, -1e308, 10**400, -(10**30), 0, -1, "", "x" * 5000,
           None, True, [], {}, [[[[1]]]], "NaN", [1e308] * 3]


def _leaves(obj, path=()):
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield from _leaves(v, path + (k,))
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            yield from _leaves(v, path + (i,))
    yield path


def _set(obj, path, value):
    if not path:
        return value
    cur = obj
    for p in path[:-1]:
        cur = cur[p]
    cur[path[-1]] = value
    return obj


def _json_dumps(obj) -> str:
    try:
        return json.dumps(obj, allow_nan=True)
    except (ValueError, TypeError, OverflowError, RecursionError):
        return json.dumps(str(obj))


def _valid_parts():
    img = np.random.default_rng(0).integers(0, 255, (180, 320, 3), dtype=np.uint8)
    jpg = cv2.imencode(".jpg", img)[1].tobytes()
    pts = np.random.default_rng(1).normal(size=(500, 5)).astype(np.float32).tobytes()
    return jpg, pts


def _mutation(rng: random.Random, jpg: bytes, pts: bytes):
    """(kind, request kwargs for httpx / TestClient .request) of one hostile variation."""
    calib = json.loads(json.dumps(EXAMPLE_CALIBRATION))
    image, points, ctype_img = jpg, pts, "image/jpeg"
    kind = rng.choice(["calib_leaf", "calib_leaf", "calib_deep", "calib_text", "image_flip", "image_cut",
                       "image_header", "points_cut", "points_npz", "content_type", "body_cut", "json_route"])
    calib_text = None
    if kind == "calib_leaf":
        path = rng.choice(list(_leaves(calib)))
        calib = _set(calib, path, rng.choice(HOSTILE))
    elif kind == "calib_deep":  # nesting deeper than any JSON encoder would write: built as text
        depth = rng.choice([50, 3000, 20000])
        calib = _set(calib, rng.choice(list(_leaves(calib))[:-1]), "@DEEP@")
        calib_text = json.dumps(calib).replace('"@DEEP@"', "[" * depth + "1" + "]" * depth)
    elif kind == "calib_text":
        calib_text = rng.choice(["{", "[]", "null", '{"intrinsics": }', "\x00\xff", "1e999", '"' + "a" * 10000])
    elif kind == "image_flip":
        b = bytearray(jpg)
        for _ in range(rng.randint(1, 40)):
            b[rng.randrange(len(b))] = rng.randrange(256)
        image = bytes(b)
    elif kind == "image_cut":
        image = jpg[: rng.randrange(0, len(jpg))]
    elif kind == "image_header":  # a JPEG whose header claims a huge size
        i = jpg.find(b"\xff\xc0")
        b = bytearray(jpg)
        if i > 0:
            b[i + 5:i + 9] = bytes([0x7F, 0xFF, 0x7F, 0xFF])
        image, ctype_img = bytes(b), rng.choice(["image/jpeg", "image/png", "application/octet-stream"])
    elif kind == "points_cut":
        points = pts[: rng.randrange(0, len(pts))]
    elif kind == "points_npz":
        import io

        buf = io.BytesIO()
        np.savez(buf, a=np.zeros((3, 5), np.float32))
        points = buf.getvalue()
    text = calib_text if calib_text is not None else _json_dumps(calib)
    files = {"image": ("cam.jpg", image, ctype_img),
             "points": ("lidar.npy" if kind == "points_npz" else "lidar.pcd.bin", points, "application/octet-stream")}
    params = {"format": rng.choice(["json", "geojson", "json"])}
    if kind == "content_type":
        return kind, dict(method="POST", url="/v1/map", content=b"--zz\r\n\r\nnothing", params=params,
                          headers={"content-type": rng.choice(["multipart/form-data", "text/plain",
                                                               "multipart/form-data; boundary=zz"])})
    if kind == "body_cut":
        req = httpx.Request("POST", "http://x/v1/map", files=files, data={"calibration": text})
        body = req.read()
        return kind, dict(method="POST", url="/v1/map", content=body[: rng.randrange(len(body))], params=params,
                          headers={"content-type": req.headers["content-type"]})
    if kind == "json_route":
        import base64

        doc = {"image_b64": base64.b64encode(image).decode(), "points_b64": base64.b64encode(points).decode(),
               "calibration": calib}
        if rng.random() < 0.5:
            doc[rng.choice(list(doc))] = rng.choice(HOSTILE)
        return kind, dict(method="POST", url="/v1/map/json", content=_json_dumps(doc).encode(), params=params,
                          headers={"content-type": "application/json"})
    return kind, dict(method="POST", url="/v1/map", files=files, data={"calibration": text}, params=params)


def _rss_mb() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def _fuzz(send, healthz, label: str) -> dict:
    rng = random.Random(20261216)
    jpg, pts = _valid_parts()
    statuses: collections.Counter = collections.Counter()
    kinds: collections.Counter = collections.Counter()
    worst_health = 0.0
    rss0 = _rss_mb()
    rss_max = rss0
    t_end = time.time() + TIME_LIMIT_S
    n = 0
    while n < N_MUTATIONS and time.time() < t_end:
        kind, kw = _mutation(rng, jpg, pts)
        status, body = send(kw)
        _check(status, body, (label, kind))
        statuses[status] += 1
        kinds[kind] += 1
        n += 1
        if n % 10 == 0:
            t0 = time.perf_counter()
            assert healthz() == 200
            worst_health = max(worst_health, time.perf_counter() - t0)
            rss_max = max(rss_max, _rss_mb())
    report = {"transport": label, "cases": n, "statuses": dict(sorted(statuses.items())), "kinds": dict(kinds),
              "worst_healthz_ms": round(worst_health * 1000, 1), "rss_mb_start": round(rss0), "rss_mb_max": round(rss_max)}
    print(json.dumps(report))
    return report


def test_mutated_requests_through_testclient():
    from fastapi.testclient import TestClient

    with TestClient(_app()) as c:
        wait_ready(c)

        def send(kw):
            r = c.request(**kw)
            return r.status_code, r.content

        rep = _fuzz(send, lambda: c.get("/healthz").status_code, "testclient")
    assert rep["cases"] >= 30 and set(rep["statuses"]) - {200} and max(rep["statuses"]) < 500
    assert rep["rss_mb_max"] - rep["rss_mb_start"] < 400


def test_mutated_requests_through_uvicorn(live):
    with httpx.Client(base_url=live.url, timeout=30) as c:
        def send(kw):
            r = c.request(**kw)
            return r.status_code, r.content

        rep = _fuzz(send, lambda: c.get("/healthz").status_code, "uvicorn")
    assert rep["cases"] >= 30 and max(rep["statuses"]) < 500
    assert rep["worst_healthz_ms"] < 1000  # measured under a busy CI machine; ~ms when quiet


def test_healthz_stays_fast_during_an_image_bomb(live):
    """A JPEG header claiming 30000 x 30000 is refused from its header; /healthz, asked
    meanwhile, answers quickly."""
    jpg, pts = _valid_parts()
    i = jpg.find(b"\xff\xc0")
    bomb = bytearray(jpg)
    bomb[i + 5:i + 9] = (30000).to_bytes(2, "big") * 2
    files = {"image": ("cam.jpg", bytes(bomb), "image/jpeg"), "points": ("p.pcd.bin", pts, "application/octet-stream")}
    worst = []
    with httpx.Client(base_url=live.url, timeout=30) as c:
        def ping():
            for _ in range(10):
                t0 = time.perf_counter()
                c.get("/healthz")
                worst.append(time.perf_counter() - t0)

        th = threading.Thread(target=ping)
        th.start()
        for _ in range(5):
            r = c.post("/v1/map", files=files, data={"calibration": json.dumps(EXAMPLE_CALIBRATION)})
            assert r.status_code == 413 and r.json()["error"]["field"] == "image"
        th.join()
    assert max(worst) < 0.5, max(worst)


# --- the drive routes (service.drive_routes) ------------------------------------------
N_DRIVE_CASES = 80


def _drive_case(rng: random.Random, drive: str, jpg: bytes, pts: bytes):
    """(kind, request kwargs) of one hostile request on the drive routes."""
    calib = json.loads(json.dumps(EXAMPLE_CALIBRATION))
    calib["token"] = f"t{rng.randrange(10**6)}"
    ids = [drive, "../" * 5 + "etc", "x" * 5000, "%00", "A" * 8, "drive\u00e9\u4e2d", ".new-x", "lock", "-" * 10]
    kind = rng.choice(["bad_id", "bad_id", "bbox", "format", "timestamp", "pose", "token", "create_body",
                       "create_location", "delete_other", "frame_parts"])
    files = {"image": ("cam.jpg", jpg, "image/jpeg"), "points": ("lidar.pcd.bin", pts, "application/octet-stream")}
    if kind == "bad_id":
        path = rng.choice(["/v1/drives/{}/map", "/v1/drives/{}/frames", "/v1/drives/{}"])
        method = {"map": "GET", "frames": "POST"}.get(path.rsplit("/", 1)[-1], "DELETE")
        kw: dict = dict(method=method, url=path.format(rng.choice(ids[1:])))
        if method == "POST":
            kw.update(files=files, data={"calibration": json.dumps(calib)})
        return kind, kw
    if kind == "bbox":
        box = rng.choice(["", "1,2,3", "nan,0,1,1", "1,1,0,0", "1e309,0,1,1", "a,b,c,d", "0,0,1e9,1e9",
                          ",".join(["1"] * 400), "-1e7,-1e7,1e7,1e7"])
        return kind, dict(method="GET", url=f"/v1/drives/{drive}/map",
                          params={"bbox": box, "format": rng.choice(["json", "png", "geojson"])})
    if kind == "format":
        return kind, dict(method="GET", url=f"/v1/drives/{drive}/map",
                          params={"format": rng.choice(["svg", "", "PNG", "json;x"]), "crs": rng.choice(["x", "wgs84"])})
    data = {"calibration": json.dumps(calib)}
    if kind == "timestamp":
        data["timestamp"] = str(rng.choice([-1, 2**70, "1.5", "nan", "", "9" * 400]))
    elif kind == "pose":
        calib["ego_pose"] = rng.choice([None, {"rotation": [0, 0, 0, 0], "translation": [0, 0, 0]},
                                        {"rotation": [1, 0, 0, 0], "translation": [1e300, 0, 0]},
                                        {"rotation": [1, 0, 0, 0], "translation": [1e12, -1e12, 0]},
                                        [[1, 0, 0, 0]] * 4, "x"])
        data["calibration"] = _json_dumps(calib)
    elif kind == "token":
        calib["token"] = rng.choice(["", None, 5, ["a"], "x" * 100000])
        data["calibration"] = _json_dumps(calib)
    elif kind == "create_body":
        return kind, dict(method="POST", url="/v1/drives", content=rng.choice([b"{", b"[]", b"null", b'{"location": 5}',
                                                                              b'{"location": "mars"}', b"\xff" * 10]),
                          headers={"content-type": "application/json"})
    elif kind == "create_location":
        return kind, dict(method="POST", url="/v1/drives", params={"location": rng.choice(["", "mars", "x" * 300])})
    elif kind == "delete_other":
        return kind, dict(method="DELETE", url=f"/v1/drives/{rng.choice(ids[1:])}")
    elif kind == "frame_parts":
        files = {"image": ("cam.jpg", jpg[: rng.randrange(len(jpg))], "image/jpeg")}
    return kind, dict(method="POST", url=f"/v1/drives/{drive}/frames", files=files, data=data)


def test_hostile_requests_on_the_drive_routes_get_4xx(tmp_path):
    """Bad drive ids (path tricks, unicode, huge), bounding boxes, formats, timestamps,
    poses far out or singular, tokens, bodies: each a 4xx with the error body (or 200 where
    the request is valid after all); the drive stays readable and whole."""
    from fastapi.testclient import TestClient

    settings = Settings(max_body_bytes=4 * 2**20, max_points=200_000, drives_dir=str(tmp_path / "drives"))
    app = create_app(lambda: FakePipeline(), settings)  # type: ignore[arg-type]
    rng = random.Random(36)
    jpg, pts = _valid_parts()
    statuses: collections.Counter = collections.Counter()
    with TestClient(app) as c:
        wait_ready(c)
        drive = c.post("/v1/drives").json()["drive_id"]
        t_end = time.time() + TIME_LIMIT_S
        n = 0
        while n < N_DRIVE_CASES and time.time() < t_end:
            kind, kw = _drive_case(rng, drive, jpg, pts)
            r = c.request(**kw)
            _check(r.status_code, r.content, ("drives", kind))
            if kind == "delete_other":
                assert r.status_code == 404, r.text
            statuses[r.status_code] += 1
            n += 1
        body = c.get(f"/v1/drives/{drive}/map").json()
        assert body["frames"] == body["version"]
        assert sorted(p.name for p in (tmp_path / "drives").iterdir()) == [drive]  # nothing written elsewhere
    print(json.dumps({"drives": n, "statuses": dict(sorted(statuses.items()))}))
    assert n >= 30 and set(statuses) - {200}
