"""``superfusion request``: a dataset frame written as a ready ``POST /v1/map`` request.
The files it writes, sent exactly as its curl line sends them, get a 200 with map elements
from the bundled model, and the service builds from them the points the reader builds."""
from __future__ import annotations

import json
import os
import shlex
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import wait_ready
from fastapi.testclient import TestClient

from superfusion.cli.main import main
from superfusion.datasets.nuscenes import NuScenesReader
from superfusion.jobs.request import DEFAULT_SWEEPS, curl_line, model_sweeps, write_request
from superfusion.postprocess.pipeline import MapPipeline
from superfusion.runtime.engine import Engine
from superfusion.runtime.errors import InputError
from superfusion.service.app import create_app
from superfusion.service.inputs import build_frame, decode_image, decode_points, parse_calibration
from superfusion.service.main import wait_until_ready
from superfusion.service.settings import Settings

BUNDLED = Path(__file__).resolve().parents[1] / "models" / "superfusion-long.onnx"


def _curl_parts(curl_sh: Path) -> list[tuple[str, str]]:
    """The (form field, file) pairs of the curl command in ``curl.sh``."""
    (line,) = [ln for ln in curl_sh.read_text().splitlines() if ln.startswith("exec curl ")]
    words = shlex.split(line)
    return [tuple(w.split("=@", 1)) for prev, w in zip(words, words[1:]) if prev == "-F"]  # type: ignore[misc]


@pytest.fixture(scope="module")
def request_dir(sim_small, tmp_path_factory):
    out = tmp_path_factory.mktemp("request")
    return out, write_request(sim_small, out)


def test_command_writes_the_files_and_prints_the_curl_line(sim_small, tmp_path, capsys):
    out = tmp_path / "req"
    assert main(["request", "--dataroot", str(sim_small), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    expected = ("curl -s -F image=@cam.jpg -F points=@lidar.pcd.bin -F calibration=@calib.json "
                "-F sweeps=@sweep-1.pcd.bin -F sweeps=@sweep-2.pcd.bin http://127.0.0.1:8000/v1/map")
    assert expected in printed.splitlines()
    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text().splitlines()
    assert expected in readme, "the README's curl line is not the one `superfusion request` prints"
    assert sorted(p.name for p in out.iterdir()) == ["calib.json", "cam.jpg", "curl.sh", "lidar.pcd.bin",
                                                     "sweep-1.pcd.bin", "sweep-2.pcd.bin"]
    assert os.access(out / "curl.sh", os.X_OK)
    assert _curl_parts(out / "curl.sh") == [("image", "cam.jpg"), ("points", "lidar.pcd.bin"),
                                            ("calibration", "calib.json"), ("sweeps", "sweep-1.pcd.bin"),
                                            ("sweeps", "sweep-2.pcd.bin")]
    assert model_sweeps(BUNDLED) == DEFAULT_SWEEPS == 2  # the default is the bundled model's
    # a request with fewer sweeps into the same folder leaves none of the old ones behind
    assert main(["request", "--dataroot", str(sim_small), "--out", str(out), "--sweeps", "0"]) == 0
    assert not list(out.glob("sweep-*")) and "sweeps=@" not in (out / "curl.sh").read_text()


def test_bad_sample_and_sweeps_name_the_flag(sim_small, tmp_path, capsys):
    assert main(["request", "--dataroot", str(sim_small), "--out", str(tmp_path / "a"), "--sample", "nope"]) == 1
    assert "--sample: expected a sample token" in capsys.readouterr().err
    with pytest.raises(InputError, match="--sweeps"):
        write_request(sim_small, tmp_path / "b", sweeps=-1)
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()


def test_the_service_maps_the_request_sent_as_curl_sends_it(request_dir, sim_small):
    out, req = request_dir
    files = [(field, (name, (out / name).read_bytes(), "application/octet-stream"))
             for field, name in _curl_parts(out / "curl.sh")]
    app = create_app(lambda: MapPipeline(Engine(BUNDLED, backend="ort")), Settings())
    with TestClient(app) as c:
        wait_ready(c)
        r = c.post("/v1/map", files=files)
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["token"] == req["token"]
    assert len(body["elements"]) > 0
    assert not [w for w in body.get("warnings", []) if "lidar_sweeps" in w]  # as many sweeps as the model takes


def test_the_request_carries_the_readers_frame(request_dir, sim_small):
    """What the service builds from the files (service.inputs, as the route does) equals
    the reader's frame of that sample: image, calibration, points of the key frame and the
    sweeps in the key ego frame with their time lags."""
    out, req = request_dir
    image = decode_image((out / "cam.jpg").read_bytes())
    meta = parse_calibration((out / "calib.json").read_text(), (image.shape[1], image.shape[0]))
    sweeps = [decode_points((out / f"sweep-{i}.pcd.bin").read_bytes(), f"sweep-{i}.pcd.bin")
              for i in (1, 2)]
    frame = build_frame(image, decode_points((out / "lidar.pcd.bin").read_bytes(), "lidar.pcd.bin"), meta, sweeps)
    reader = NuScenesReader(sim_small, "v1.0-mini")
    want = reader.frame(req["token"], sweeps=2, min_distance=0)
    assert frame.sweeps == want.sweeps == 2 and frame.points_frame == want.points_frame == "ego"
    np.testing.assert_array_equal(frame.image, want.image)
    np.testing.assert_allclose(frame.calibration.intrinsics, want.calibration.intrinsics)
    np.testing.assert_allclose(frame.calibration.cam_to_ego, want.calibration.cam_to_ego, atol=1e-12)
    assert frame.ego_pose is not None and want.ego_pose is not None
    np.testing.assert_allclose(frame.ego_pose, want.ego_pose, atol=1e-9)
    np.testing.assert_allclose(frame.points[:, [0, 1, 2, 4]], want.points[:, [0, 1, 2, 4]], atol=1e-4)
    np.testing.assert_array_equal(frame.points[:, 3], want.points[:, 3])
    assert json.loads((out / "calib.json").read_text())["token"] == req["token"]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.skipif(shutil.which("curl") is None, reason="needs the curl program")
def test_curl_sh_against_superfusion_serve(request_dir):
    """The README's way: `superfusion serve` with the bundled model, then the curl command."""
    out, req = request_dir
    port = _free_port()
    proc = subprocess.Popen([sys.executable, "-m", "superfusion.cli.main", "serve", "--model", str(BUNDLED),
                             "--port", str(port), "--threads", "1", "--backend", "ort", "--log-level", "warning"])
    try:
        assert wait_until_ready(f"http://127.0.0.1:{port}", timeout_s=120), "server never became ready"
        r = subprocess.run(["sh", str(out / "curl.sh")], capture_output=True, text=True, timeout=120,
                           env={**os.environ, "SUPERFUSION_URL": f"http://127.0.0.1:{port}"})
        assert r.returncode == 0, r.stderr
        body = json.loads(r.stdout)
        assert body["token"] == req["token"] and len(body["elements"]) > 0
    finally:
        proc.terminate()
        proc.wait(timeout=30)


def test_curl_line_quotes_what_needs_it():
    assert curl_line([("image", "my cam.jpg")], "http://h:1/") == "curl -s -F 'image=@my cam.jpg' http://h:1/v1/map"
