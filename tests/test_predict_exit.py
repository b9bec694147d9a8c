"""``superfusion predict``'s exit status says when samples failed (issue 31), and damaged
sensor files are reported: skipped (a failure) where the frame cannot be mapped honestly,
a warning in the sample file where it can."""
import json
import shutil

import cv2
import numpy as np

from superfusion.cli.main import main
from superfusion.datasets.nuscenes import NuScenesReader


def _predict(capsys, data, model, out, *extra) -> tuple[int, list[str]]:
    rc = main(["predict", "--dataroot", str(data), "--model", str(model), "--out", str(out),
               "--backend", "ort", *extra])
    lines = [ln for ln in capsys.readouterr().out.splitlines() if ln.strip()]
    return rc, lines


def test_predict_exits_1_when_samples_fail_and_says_how_many(sim_small, tiny_onnx, tmp_path, capsys):
    _, model = tiny_onnx
    data = tmp_path / "data"
    shutil.copytree(sim_small, data)
    r = NuScenesReader(data)
    toks = r.sample_tokens()
    # damaged files: a LiDAR file cut inside a record, a JPEG whose data covers 16 x 16 of the
    # 480 x 270 frame its header claims, an empty key-frame point cloud (mapped, with a warning)
    lidar = r.path(r.key_sample_data(toks[1], "LIDAR_TOP"))
    lidar.write_bytes(lidar.read_bytes()[:-8])
    cam = r.path(r.key_sample_data(toks[2], "CAM_FRONT"))
    small = cv2.imencode(".jpg", np.full((16, 16, 3), 99, np.uint8))[1].tobytes()
    i = small.find(b"\xff\xc0")
    cam.write_bytes(small[:i + 5] + (270).to_bytes(2, "big") + (480).to_bytes(2, "big") + small[i + 9:])
    r.path(r.key_sample_data(toks[3], "LIDAR_TOP")).write_bytes(b"")
    out = tmp_path / "out"
    rc, lines = _predict(capsys, data, model, out)
    assert rc == 1
    assert lines[-1].startswith("predict: 2 of 6 samples FAILED") and "exit 1" in lines[-1]
    summary = json.loads((out / "summary.json").read_text())
    assert sorted(summary["failed"]) == sorted([toks[1], toks[2]]) and summary["samples"] == 4
    assert "16x16" not in summary["failed"][toks[2]] and "480x270" in summary["failed"][toks[2]]
    warned = json.loads((out / "samples" / f"{toks[3]}.json").read_text())
    assert any(w.startswith("lidar_points:") for w in warned["warnings"])
    # the same run resumed, two failures allowed: exit 0, and the last line still says so
    rc, lines = _predict(capsys, data, model, out, "--allow-failures", "2")
    assert rc == 0 and lines[-1].startswith("predict: 2 of 6 samples FAILED") and "--allow-failures 2" in lines[-1]
    rc, lines = _predict(capsys, data, model, out, "--allow-failures", "1")
    assert rc == 1


def test_predict_with_a_broken_table_fails_every_sample_and_exits_1(sim_small, tiny_onnx, tmp_path, capsys):
    _, model = tiny_onnx
    data = tmp_path / "data"
    shutil.copytree(sim_small, data)
    table = next(data.rglob("ego_pose.json"))
    table.write_bytes(table.read_bytes()[:200])  # truncated
    rc, lines = _predict(capsys, data, model, tmp_path / "out")
    assert rc == 1 and lines[-1].startswith("predict: 6 of 6 samples FAILED")
    assert sum(ln.startswith("predict: skipped sample") for ln in lines) == 6


def test_predict_exits_0_when_every_sample_is_mapped(sim_small, tiny_onnx, tmp_path, capsys):
    _, model = tiny_onnx
    rc, lines = _predict(capsys, sim_small, model, tmp_path / "out", "--limit", "2")
    assert rc == 0 and lines[-1] == "predict: all 2 samples mapped"
    assert json.loads((tmp_path / "out" / "summary.json").read_text())["failed"] == {}
