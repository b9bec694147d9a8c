"""A checkpoint in the authors' layout, imported, goes through the product's commands
unchanged: ``export`` (with its parity check), ``predict`` and ``serve`` (POST /v1/map,
GET /v1/model), the public conventions taken from the model file's metadata alone.

The network is the public architecture at the ``tiny`` preset's widths (the same 978 names
as the authors' file, smaller tensors) so that this runs in CI; the full-size import is in
tests/test_public_model.py, the full-size forward against their code in the opt-in tier
(tests/test_public_parity.py, ``-m public``).
"""
from __future__ import annotations

import json
import subprocess
import sys

import pytest
import torch
from conftest import wait_ready
from fastapi.testclient import TestClient

from superfusion.cli.main import main
from superfusion.datasets.nuscenes import NuScenesReader
from superfusion.export.public_import import import_checkpoint, their_random_state_dict
from superfusion.postprocess.pipeline import MapPipeline
from superfusion.runtime.config import preset
from superfusion.runtime.engine import Engine
from superfusion.service.app import create_app
from superfusion.service.settings import Settings


@pytest.fixture(scope="module")
def imported_onnx(tmp_path_factory):
    """(checkpoint, ONNX file) of a tiny public network imported from their file format."""
    tmp = tmp_path_factory.mktemp("public_serving")
    cfg = preset("tiny", "public")
    src = tmp / "their_model.pt"
    torch.save({"epoch": 7, "state_dict": their_random_state_dict(cfg, seed=2), "optimizer": {}}, src)
    ck = tmp / "runs" / "public-tiny" / "model.pt"
    import_checkpoint(src, ck, cfg)
    onnx_path = tmp / "public-tiny.onnx"
    # --tol 1e-3: the seeded weights' activations reach ~10 at these widths (1e-4 is the
    # default for the project's trained models); the argmax and repeat checks as always
    rc = main(["export", "--checkpoint", str(ck), "--out", str(onnx_path), "--report", str(tmp / "export.json"),
               "--tol", "1e-3"])
    assert rc == 0
    return ck, onnx_path, json.loads((tmp / "export.json").read_text())


def test_export_writes_the_public_conventions_into_the_file(imported_onnx):
    _, path, report = imported_onnx
    engine = Engine(path)
    cfg = engine.config
    assert cfg.architecture == cfg.preprocessing == "public" and cfg.max_points == 81920
    assert engine.frame_options == {"preprocessing": "public", "min_distance": 2.2}
    assert json.loads(engine.metadata["superfusion.training_data"])["imported_from"] == "superfusion-public"
    assert report["parity"]["pass"], report["parity"]
    # judged against torch's own noise too (1 vs 2 threads, oneDNN kernels on vs off): the
    # semantic argmax does not move on these frames at this size
    assert report["parity"]["torch_envelope"]["argmax_agreement"] == 1.0
    # the toy frame without points is reported, not judged (every unpooling window a tie)
    assert list(report["parity"]["not_judged"]) == ["toy-1/0pts"]


def test_predict_maps_a_drive_with_the_imported_model(imported_onnx, sim_small, tmp_path):
    _, path, _ = imported_onnx
    out = tmp_path / "maps"
    r = subprocess.run([sys.executable, "-m", "superfusion.cli.main", "predict", "--dataroot", str(sim_small),
                        "--model", str(path), "--out", str(out), "--backend", "ort"],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    sub = json.loads((out / "predictions.json").read_text())
    assert len(sub["results"]) == 6


def test_serve_answers_a_frame_with_the_imported_model(imported_onnx, sim_small):
    _, path, _ = imported_onnx
    r = NuScenesReader(sim_small, "v1.0-mini")
    tok = r.sample_tokens()[1]
    cam, lidar = r.key_sample_data(tok, "CAM_FRONT"), r.key_sample_data(tok, "LIDAR_TOP")
    calib = {**r.calibration(tok).to_dict(), "ego_pose": r.ego_pose(lidar).tolist(), "token": tok}
    files = {"image": ("cam.jpg", r.path(cam).read_bytes(), "image/jpeg"),
             "points": ("lidar.pcd.bin", r.path(lidar).read_bytes(), "application/octet-stream")}
    app = create_app(lambda: MapPipeline(Engine(path, backend="ort")), Settings())
    with TestClient(app) as c:
        wait_ready(c)
        resp = c.post("/v1/map", files=files, data={"calibration": json.dumps(calib)})
        assert resp.status_code == 200, resp.text
        body = resp.json()
        assert isinstance(body["elements"], list) and set(body["timings_ms"]) >= {"preprocess", "inference"}
