"""Real nuScenes frames (scene-0523 in ../shared/real-nuscenes: CAM_FRONT + LIDAR_TOP key
frames, no sweep files, no map): the reader, the engine, the service and `predict` run on
them and say what they lack instead of crashing. Skipped only where that folder is absent
(it is present under CI)."""
import json
import os
from pathlib import Path

import numpy as np
import pytest
from conftest import wait_ready

from superfusion.datasets.nuscenes import NuScenesReader
from superfusion.jobs.batch import predict_dataset
from superfusion.runtime.engine import Engine
from superfusion.runtime.errors import DatasetError

REPO = Path(__file__).resolve().parents[1]
REAL = Path(os.environ.get("SUPERFUSION_REAL_NUSCENES", REPO.parent / "shared" / "real-nuscenes"))
MODEL = REPO / "models" / "superfusion-long.onnx"
pytestmark = pytest.mark.skipif(not (REAL / "v1.0-mini" / "sample.json").is_file(),
                                reason=f"no real nuScenes extract at {REAL}")


@pytest.fixture(scope="module")
def reader():
    return NuScenesReader(REAL, "v1.0-mini")


def test_reader_reads_real_key_frames_and_drops_no_return_firings(reader):
    tokens = reader.sample_tokens()
    assert reader.scenes() == ["scene-0523"] and len(tokens) == 40
    f = reader.frame(tokens[5])
    assert f.image.shape == (900, 1600, 3) and f.sweeps == 0
    pts = f.points
    assert 15_000 < len(pts) < 40_000  # valid returns only (every firing is stored, ~9.6k at the origin)
    sensor = f.calibration.lidar_to_ego[:2, 3]  # points are in the ego frame; the firings sat at the sensor
    assert (np.hypot(pts[:, 0] - sensor[0], pts[:, 1] - sensor[1]) > 0.99).all()
    assert np.allclose(pts[:, 3], np.round(pts[:, 3])) and pts[:, 3].max() <= 255  # integer intensities
    with pytest.raises(DatasetError, match="not found"):  # sweeps are listed, their files absent
        reader.frame(tokens[5], sweeps=2)
    g = reader.frame(tokens[5], sweeps=2, skip_missing_sweeps=True)
    assert g.sweeps == 0 and len(g.points) == len(pts)
    with pytest.raises(DatasetError, match="map expansion"):
        reader.map_elements(tokens[5])


def test_engine_and_service_on_a_real_frame(reader):
    from fastapi.testclient import TestClient

    from superfusion.postprocess.pipeline import MapPipeline
    from superfusion.service.app import create_app
    from superfusion.service.settings import Settings

    engine = Engine(MODEL, threads=2)
    tok = reader.sample_tokens()[10]
    out, _ = engine.infer(reader.frame(tok))
    sem = out["semantic"].argmax(0)
    assert sem.shape == engine.grid.shape and (sem == 3).mean() > 0.01  # it sees road boundaries
    cam, lidar = reader.key_sample_data(tok, "CAM_FRONT"), reader.key_sample_data(tok, "LIDAR_TOP")
    calib = {**reader.calibration(tok).to_dict(), "ego_pose": reader.ego_pose(lidar).tolist(), "token": tok}
    app = create_app(lambda: MapPipeline(engine), Settings())
    with TestClient(app) as c:
        wait_ready(c)
        r = c.post("/v1/map", files={"image": ("cam.jpg", reader.path(cam).read_bytes(), "image/jpeg"),
                                     "points": ("k.pcd.bin", reader.path(lidar).read_bytes(), "application/octet-stream")},
                   data={"calibration": json.dumps(calib)})
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["elements"] and any(e["type"] == "boundary" for e in body["elements"])
    assert all(e["pts_global"] is not None for e in body["elements"])
    assert any("lidar_sweeps" in w for w in body["warnings"])  # no sweeps sent, the model wants 2


def test_predict_on_real_frames_says_what_is_missing_and_goes_on(tmp_path):
    logs = []
    s = predict_dataset(REAL, MODEL, tmp_path / "out", limit=4, render=True, stitch=True, progress=False,
                        log=logs.append)
    assert s["samples"] == 4
    text = "\n".join(logs)
    assert "no GT map" in text and "warning on 4 of 4 frames: lidar_sweeps" in text
    sub = json.loads((tmp_path / "out" / "predictions.json").read_text())
    assert len(sub["results"]) == 4 and all(len(v) > 0 for v in sub["results"].values())
    rec = json.loads(next((tmp_path / "out" / "samples").glob("*.json")).read_text())
    assert rec["warnings"] and len(list((tmp_path / "out" / "render").glob("*.png"))) == 4
    assert (tmp_path / "out" / "stitched" / "scene-0523.png").is_file()
