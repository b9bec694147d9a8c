"""The report for frames without a ground-truth map (evaluation.unlabelled): the counts
per class and interval, the crossings, the raster share kept without a sensor, and a run on
the real nuScenes extract with the bundled model."""
import os
from pathlib import Path

import numpy as np
import pytest

from superfusion.evaluation.unlabelled import frame_record, markdown, summarise
from superfusion.runtime.grid import INTERVALS_M, BEVGrid
from superfusion.runtime.types import CLASSES, MapElement, MapPrediction

REPO = Path(__file__).resolve().parents[1]
REAL = Path(os.environ.get("SUPERFUSION_REAL_NUSCENES", REPO.parent / "shared" / "real-nuscenes"))
MODEL = REPO / "models" / "superfusion-long.onnx"
CROSS, BOUND = CLASSES.index("ped_crossing"), CLASSES.index("boundary")


def test_counts_elements_per_interval_they_reach_and_the_share_kept():
    grid = BEVGrid(1.0)
    slices = grid.interval_slices(INTERVALS_M)
    pred = MapPrediction("t", [MapElement(BOUND, [[5, 1], [45, 1]]),      # 0-30 and 30-60
                               MapElement(CROSS, [[70, -3], [70, 3]]),    # 60-90 only
                               MapElement(CROSS, [[10, -3], [10, 3]])])
    both = np.zeros(grid.shape, int)
    both[:, 70:80] = BOUND                  # 10 columns drawn in 60-90
    nocam = both.copy()
    nocam[:, 75:80] = 0                     # half of them lost without the camera
    rec = frame_record("t", pred, {"both": both, "no_camera": nocam, "no_lidar": np.zeros_like(both)},
                       slices, INTERVALS_M)
    assert rec["crossings"] == 2
    assert rec["elements"]["boundary"] == {"0-30": 1, "30-60": 1, "60-90": 0, "all": 1}
    assert rec["elements"]["ped_crossing"] == {"0-30": 1, "30-60": 0, "60-90": 1, "all": 2}
    assert rec["kept"]["no_camera"]["60-90"] == {"cells": 10 * grid.shape[0], "kept": 5 * grid.shape[0]}
    assert rec["kept"]["no_lidar"]["60-90"]["kept"] == 0 and rec["kept"]["no_camera"]["0-30"]["cells"] == 0
    s = summarise([rec, {**rec, "crossings": 0}], INTERVALS_M)
    assert s["crossings_per_frame"] == 1.0 and s["frames_with_crossings"] == 1
    assert s["kept_share"]["no_camera"]["60-90"] == pytest.approx(0.5)
    assert s["kept_share"]["no_camera"]["0-30"] is None  # nothing drawn there: no share
    md = markdown(s)
    assert "| camera | - | - | 50 % |" in md and "1.00 per frame" in md


@pytest.mark.skipif(not (REAL / "v1.0-mini" / "sample.json").is_file(), reason=f"no real extract at {REAL}")
def test_evaluate_unlabelled_on_real_frames_with_the_bundled_model(tmp_path, capsys):
    import json

    from superfusion.cli.main import main

    out = tmp_path / "real"
    assert main(["evaluate", "--unlabelled", "--model", str(MODEL), "--dataroot", str(REAL), "--out", str(out),
                 "--limit", "2", "--threads", "2", "--sheet-frames", "2"]) == 0
    rep = json.loads((out / "unlabelled.json").read_text())
    s = rep["summary"]
    assert s["frames"] == 2 and len(rep["frames"]) == 2 and rep["model"] == str(MODEL)
    assert sum(row["all"] for row in s["elements_per_frame"].values()) > 0  # it draws something
    for mode in ("no_camera", "no_lidar"):
        assert all(v is None or 0.0 <= v <= 1.0 for v in s["kept_share"][mode].values())
    assert (out / "unlabelled.md").read_text() in capsys.readouterr().out
    import cv2

    sheet = cv2.imread(str(out / "unlabelled.png"))
    assert sheet is not None and sheet.shape[0] > 200 and sheet.shape[1] > 480  # two rows: camera + two BEVs


def test_evaluate_says_what_each_mode_needs(capsys):
    from superfusion.cli.main import main

    assert main(["evaluate", "--unlabelled", "--dataroot", "x"]) != 0
    assert "--model" in capsys.readouterr().err
    assert main(["evaluate", "--dataroot", "x"]) != 0
    assert "--pred" in capsys.readouterr().err
    assert main(["evaluate", "--unlabelled", "--model", str(MODEL), "--pred", "p.json", "--dataroot", "x"]) != 0
    assert "no predictions file" in capsys.readouterr().err
