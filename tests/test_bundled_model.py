"""The bundled model: loads torch-free with its whole config from the file, runs raw
simulated frames identically at 1 and 2 threads, and the same vector map comes out."""
from pathlib import Path

import numpy as np
import pytest

from superfusion.datasets.nuscenes import NuScenesReader
from superfusion.postprocess.formats import to_submission
from superfusion.postprocess.vectorize import vectorize
from superfusion.runtime.engine import Engine

MODELS = Path(__file__).resolve().parents[1] / "models"
BUNDLED = sorted(MODELS.glob("*.onnx"))


def test_a_model_is_bundled_and_small():
    assert BUNDLED, "no model under models/"
    for p in BUNDLED:
        assert p.stat().st_size < 25 * 2**20, p


@pytest.mark.parametrize("path", BUNDLED, ids=[p.name for p in BUNDLED])
def test_bundled_model_runs_identically_on_any_thread_count(path, sim_small):
    e1, e2 = Engine(path, threads=1), Engine(path, threads=2)
    assert e1.config.preset in ("small", "long")
    assert "superfusion.training_data" in e1.metadata and "superfusion.git_commit" in e1.metadata
    reader = NuScenesReader(sim_small)
    for tok in reader.sample_tokens()[:2]:
        frame = reader.frame(tok, sweeps=e1.sweeps)
        feed = e1.prepare(frame)
        a, b = e1.run(feed), e2.run(feed)
        assert all(np.array_equal(a[k], b[k]) for k in a)
        pa = vectorize(a["semantic"][0], a["embedding"][0], a["direction"][0], e1.grid, token=tok)
        pb = vectorize(b["semantic"][0], b["embedding"][0], b["direction"][0], e2.grid, token=tok)
        assert to_submission([pa]) == to_submission([pb])


def test_demo_maps_a_short_drive_with_the_bundled_model(tmp_path):
    """`superfusion demo` (what `make demo` runs) on a 3-frame drive: maps, pictures, the
    stitched scene map and the score tables land where it says."""
    import subprocess
    import sys

    out = tmp_path / "demo"
    r = subprocess.run([sys.executable, "-m", "superfusion.cli.main", "demo", "--out", str(out), "--samples", "3",
                        "--threads", "1"], capture_output=True, text=True, timeout=600, cwd=MODELS.parent)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "demo: done" in r.stdout
    maps = out / "maps"
    assert len(list((maps / "samples").glob("*.json"))) == 3
    assert len(list((maps / "render").glob("*.png"))) == 3
    assert len(list((maps / "stitched").glob("*.geojson"))) == 1 and (maps / "stitched" / "scores.json").is_file()
    assert (out / "eval" / "report.md").read_text().count("|") > 20
    # one frame as a ready REST request (superfusion request), and the curl line that sends it
    req = out / "request"
    assert {p.name for p in req.iterdir()} == {"cam.jpg", "lidar.pcd.bin", "sweep-1.pcd.bin", "sweep-2.pcd.bin",
                                              "calib.json", "curl.sh"}
    assert ("curl -s -F image=@cam.jpg -F points=@lidar.pcd.bin -F calibration=@calib.json "
            "-F sweeps=@sweep-1.pcd.bin -F sweeps=@sweep-2.pcd.bin http://127.0.0.1:8000/v1/map") in r.stdout
