"""Corrupt JPEG data (issue 31, item 5): OpenCV decodes a JPEG whose entropy-coded data is
damaged without a word; the REST response and predict's sample JSON carry an ``image:``
warning for it, and the pixels stay OpenCV's."""
import base64
import json
import random
import shutil
import time

import cv2
import numpy as np
import pytest
from conftest import wait_ready
from fastapi.testclient import TestClient

from superfusion.postprocess.pipeline import MapPipeline
from superfusion.runtime.grid import BEVGrid
from superfusion.runtime.images import image_warnings, jpeg_integrity
from superfusion.service.app import EXAMPLE_CALIBRATION, create_app
from superfusion.service.inputs import decode_image
from superfusion.service.settings import Settings


def _jpeg(w=320, h=180) -> bytes:
    img = cv2.GaussianBlur(np.random.default_rng(0).integers(0, 255, (h, w, 3), dtype=np.uint8), (0, 0), 3)
    return cv2.imencode(".jpg", img)[1].tobytes()


def _scan(data: bytes) -> tuple[int, int]:
    """[start, end) of the entropy-coded data of a one-scan JPEG."""
    sos = data.index(b"\xff\xda")
    return sos + 2 + int.from_bytes(data[sos + 2:sos + 4], "big"), len(data) - 2


def _flipped(data: bytes) -> bytes:
    """Two bytes in the middle of the scan flipped into a marker (0xFF 0xD5): libjpeg meets
    it before the last block ("premature end of data segment"); OpenCV fills the rest grey."""
    start, end = _scan(data)
    b = bytearray(data)
    mid = (start + end) // 2
    b[mid:mid + 2] = b"\xff\xd5"
    return bytes(b)


def _cv2(data: bytes) -> np.ndarray:
    bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    assert bgr is not None
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def test_corrupt_jpeg_data_is_named_and_clean_files_pass():
    clean = _jpeg()
    assert jpeg_integrity(clean) is None and image_warnings(clean) == []
    png = cv2.imencode(".png", np.zeros((16, 16, 3), np.uint8))[1].tobytes()
    assert jpeg_integrity(png) is None
    grey = cv2.imencode(".jpg", np.full((64, 64), 128, np.uint8))[1].tobytes()
    assert jpeg_integrity(grey) is None
    bad = _flipped(clean)
    assert cv2.imdecode(np.frombuffer(bad, np.uint8), cv2.IMREAD_COLOR) is not None  # OpenCV says nothing
    assert "Corrupt JPEG data" in (jpeg_integrity(bad) or "")
    (w,) = image_warnings(bad, "image_b64")
    assert w.startswith("image_b64: corrupt JPEG data (libjpeg: premature end of data segment)")
    assert "mapped from what decoded" in w
    # a scan cut short under a kept end-of-image marker
    start, end = _scan(clean)
    assert "premature end" in (jpeg_integrity(clean[:end - 3000] + b"\xff\xd9") or "")


def test_decode_image_reports_the_damage_and_keeps_opencvs_pixels():
    bad = _flipped(_jpeg())
    warns: list[str] = []
    img = decode_image(bad, warnings=warns)
    assert len(warns) == 1 and warns[0].startswith("image: corrupt JPEG data")
    assert np.array_equal(img, _cv2(bad))  # the same pixels as before the check
    assert np.array_equal(decode_image(bad), img)  # no list: no warning, same image
    warns = []
    decode_image(_jpeg(), warnings=warns)
    assert warns == []


def test_random_bit_flips_never_break_the_check():
    """Single-bit flips in the scan: the check answers (a message or None) for every one, in
    well under a millisecond each; libjpeg notices only some of them (the bit stream must
    lose its step), which the docstring of ``jpeg_integrity`` states."""
    data = _jpeg()
    start, end = _scan(data)
    rng = random.Random(0)
    seen, t0 = 0, time.perf_counter()
    for _ in range(100):
        b = bytearray(data)
        b[rng.randrange(start, end)] ^= 1 << rng.randrange(8)
        got = jpeg_integrity(bytes(b))
        assert got is None or (isinstance(got, str) and got)
        seen += got is not None
    assert 0 < seen < 100
    assert time.perf_counter() - t0 < 5.0


class _ZeroEngine:
    """Empty head rasters: the real MapPipeline (and its warnings) around no network."""

    grid = BEVGrid(0.5)
    sha256 = "0" * 64

    def infer(self, frame, prepared=None):
        h, w = self.grid.shape
        out: dict[str, np.ndarray] = {"semantic": np.zeros((4, h, w), np.float32),
                                      "embedding": np.zeros((16, h, w), np.float32),
                                      "direction": np.zeros((37, h, w), np.float32)}
        out["semantic"][0] = 1.0
        return out, {"inference": 0.1}


@pytest.fixture
def client():
    app = create_app(lambda: MapPipeline(_ZeroEngine()), Settings())
    with TestClient(app) as c:
        wait_ready(c)
        yield c


def _pcd(n=500):
    return np.random.default_rng(1).normal(size=(n, 5)).astype(np.float32).tobytes()


def test_rest_response_carries_the_image_warning(client):
    def multipart(image):
        files = {"image": ("cam.jpg", image, "image/jpeg"), "points": ("l.pcd.bin", _pcd(), "x")}
        return client.post("/v1/map", files=files, data={"calibration": json.dumps(EXAMPLE_CALIBRATION)})

    r = multipart(_flipped(_jpeg()))
    assert r.status_code == 200, r.text
    assert [w for w in r.json()["warnings"] if w.startswith("image: corrupt JPEG data")], r.json()["warnings"]
    r = multipart(_jpeg())
    assert r.status_code == 200 and not [w for w in r.json()["warnings"] if w.startswith("image")]
    j = {"image_b64": base64.b64encode(_flipped(_jpeg())).decode(), "points_b64": base64.b64encode(_pcd()).decode(),
         "calibration": EXAMPLE_CALIBRATION}
    r = client.post("/v1/map/json", json=j)
    assert r.status_code == 200, r.text
    assert [w for w in r.json()["warnings"] if w.startswith("image_b64: corrupt JPEG data")], r.json()["warnings"]


def test_predict_sample_json_carries_the_image_warning(sim_small, tiny_onnx, tmp_path):
    from superfusion.datasets.nuscenes import NuScenesReader, load_image
    from superfusion.jobs.batch import predict_dataset, safe_name

    _, model = tiny_onnx
    data = tmp_path / "data"
    shutil.copytree(sim_small, data)
    r = NuScenesReader(data)
    toks = r.sample_tokens()[:2]
    cam = r.path(r.key_sample_data(toks[0], "CAM_FRONT"))
    cam.write_bytes(_flipped(cam.read_bytes()))
    warns: list[str] = []
    assert np.array_equal(load_image(cam, warns), _cv2(cam.read_bytes())) and len(warns) == 1
    out = tmp_path / "out"
    s = predict_dataset(data, model, out, limit=2, progress=False, log=lambda *_: None, backend="ort")
    assert not s["failed"]
    damaged = json.loads((out / "samples" / f"{safe_name(toks[0])}.json").read_text())
    assert [w for w in damaged.get("warnings", []) if w.startswith("image: corrupt JPEG data")], damaged
    clean = json.loads((out / "samples" / f"{safe_name(toks[1])}.json").read_text())
    assert not [w for w in clean.get("warnings", []) if w.startswith("image")]
