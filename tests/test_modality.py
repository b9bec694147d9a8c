"""Modality checks: predict --ablate, evaluate --model's table and its verdict."""
import json
import math

import numpy as np
import pytest

from superfusion.cli.main import main
from superfusion.evaluation.iou import IoUAccumulator
from superfusion.evaluation.modality import ALL_NOTE, UNUSED_SHARE, markdown, modality_check, verdict
from superfusion.runtime.errors import InputError
from superfusion.runtime.grid import BEVGrid
from superfusion.runtime.preprocess import ablate
from superfusion.runtime.types import Calibration, Frame


def _frame():
    return Frame(np.full((90, 160, 3), 128, np.uint8), np.ones((50, 5), np.float32),
                 Calibration(np.eye(3), np.eye(4), np.eye(4), (160, 90)))


def test_ablate_blacks_out_the_camera_or_drops_the_points():
    f = _frame()
    cam = ablate(f, "camera")
    assert cam.image.shape == f.image.shape and not cam.image.any() and cam.points is f.points
    lid = ablate(f, "lidar")
    assert lid.points.shape == (0, 5) and lid.image is f.image
    assert ablate(f, None) is f and f.image.any() and len(f.points) == 50  # the input is untouched
    with pytest.raises(InputError, match="ablate"):
        ablate(f, "radar")


def _res(both, cam, lid):
    mk = lambda v: {"mean": {"0-30": v[0], "30-60": v[1], "60-90": v[2], "all": v[3]}}  # noqa: E731
    r = {"both": mk(both), "no_camera": mk(cam), "no_lidar": mk(lid), "frames": 3}
    r["drop"] = {s: {k: (r["both"]["mean"][k] - r[m]["mean"][k]) / r["both"]["mean"][k] for k in r["both"]["mean"]}
                 for s, m in (("camera", "no_camera"), ("lidar", "no_lidar"))}
    return r


def test_verdict_flags_a_fusion_model_that_ignores_its_camera():
    lazy = _res((0.5, 0.3, 0.2, 0.33), (0.5, 0.3, 0.195, 0.33), (0.05, 0.02, 0.01, 0.03))
    lines = verdict(lazy)
    assert "WARNING: this model does not use its camera" in lines[0]
    assert "WARNING" not in lines[1] and "without lidar" in lines[1]
    good = _res((0.5, 0.3, 0.2, 0.33), (0.45, 0.2, 0.1, 0.25), (0.05, 0.02, 0.01, 0.03))
    assert not any("WARNING" in ln for ln in verdict(good))
    assert "-50 % at 60-90 m" in verdict(good)[0]
    assert len(verdict(good, uses_camera=False)) == 1  # a LiDAR-only model is not judged on its camera
    table = markdown(good)
    assert "| without camera (black image) | 45.0 | 20.0 | 10.0 | 25.0 |" in table
    assert "| change without camera | -10 % | -33 % | -50 % | -24 % |" in table


def test_no_warning_where_the_camera_matters_in_one_range():
    """The report's case: the pooled 0-90 m mean barely moves without the camera, the
    60-90 m range loses 57 %: the camera is used, and the line says where."""
    far = _res((0.45, 0.33, 0.28, 0.38), (0.46, 0.32, 0.12, 0.365), (0.05, 0.02, 0.01, 0.03))
    assert 0 < far["drop"]["camera"]["all"] < UNUSED_SHARE  # the old rule's "does not use its camera"
    line = verdict(far)[0]
    assert "WARNING" not in line
    assert line == "without camera: mean IoU -4 % over 0-90 m (pooled), +2 % at 0-30 m, -3 % at 30-60 m, " \
                   "-57 % at 60-90 m"
    # a camera whose removal improves one range by 20 % is used too (badly)
    better = _res((0.45, 0.33, 0.2, 0.38), (0.45, 0.33, 0.24, 0.38), (0.05, 0.02, 0.01, 0.03))
    assert "WARNING" not in verdict(better)[0] and "+20 % at 60-90 m" in verdict(better)[0]
    # under 5 % in every range: the warning, with its figure; a range without data is not judged
    lazy = _res((0.5, 0.3, float("nan"), 0.4), (0.49, 0.291, float("nan"), 0.39), (0.05, 0.02, 0.01, 0.03))
    line = verdict(lazy)[0]
    assert "n/a at 60-90 m" in line
    assert line.endswith("WARNING: this model does not use its camera: removing it changes the mean IoU by at most "
                         "3.0 % in any range (under 5 % in every range)")


def test_all_is_pooled_and_the_table_says_so():
    """'all' sums intersections and unions over 0-90 m before dividing: a range with a large
    union weighs most, so 'all' can lie below two of the three ranges, as the note says."""
    grid = BEVGrid(0.5)
    H, W = grid.shape
    third = W // 3
    gt = np.zeros((H, W), np.int64)
    pred = np.zeros((H, W), np.int64)
    gt[0, :10] = gt[0, third:third + 10] = 1  # 0-30, 30-60 m: 10 divider cells each, found exactly
    pred[0, :10] = pred[0, third:third + 10] = 1
    gt[0, 2 * third:2 * third + 10] = 1  # 60-90 m: 10 cells found among 100 predicted
    pred[:10, 2 * third:2 * third + 10] = 1
    acc = IoUAccumulator(grid)
    acc.add(pred, gt)
    div = acc.result()["divider"]
    assert div["0-30"] == div["30-60"] == 1.0 and div["60-90"] == pytest.approx(0.1)
    assert div["all"] == pytest.approx(30 / 120)  # pooled, not (1 + 1 + 0.1) / 3
    table = markdown(_res((0.5, 0.3, 0.2, 0.33), (0.45, 0.2, 0.1, 0.25), (0.05, 0.02, 0.01, 0.03)))
    assert table.splitlines()[-1] == ALL_NOTE
    assert "summed over all cells of 0-90 m before dividing" in ALL_NOTE and "below two of the three ranges" in ALL_NOTE


def test_predict_ablate_and_evaluate_modality_table(sim_small, tiny_onnx, tmp_path, capsys):
    _, model = tiny_onnx
    out = tmp_path / "nocam"
    assert main(["predict", "--dataroot", str(sim_small), "--model", str(model), "--out", str(out),
                 "--ablate", "camera", "--limit", "2"]) == 0
    sub = json.loads((out / "predictions.json").read_text())
    assert sub["meta"]["use_camera"] is False and sub["meta"]["ablate"] == "camera"
    assert json.loads((out / "summary.json").read_text())["ablate"] == "camera"
    capsys.readouterr()
    # no resuming into a folder written with another setting
    assert main(["predict", "--dataroot", str(sim_small), "--model", str(model), "--out", str(out), "--limit", "2"]) != 0
    assert "--ablate" in capsys.readouterr().err
    assert main(["evaluate", "--pred", str(out / "predictions.json"), "--dataroot", str(sim_small),
                 "--no-planning", "--model", str(model), "--resolution", "0.5"]) == 0
    text = capsys.readouterr().out
    assert "WITHOUT the camera" in text and "### Modality check" in text
    assert "| without LiDAR (no points) |" in text and "without camera: mean IoU" in text
    assert ALL_NOTE in text  # under the table, in the printed report
    res = json.loads((out / "eval" / "results.json").read_text())
    assert set(res["modality"]) >= {"both", "no_camera", "no_lidar", "drop", "verdict"}
    assert res["modality"]["frames"] == 2


def test_modality_check_runs_the_model_three_times_per_frame(sim_small, tiny_onnx):
    from superfusion.datasets.nuscenes import NuScenesReader
    from superfusion.runtime.engine import Engine

    _, model = tiny_onnx
    engine = Engine(model, threads=2)
    calls = []
    infer = engine.infer
    engine.infer = lambda f: (calls.append((bool(f.image.any()), len(f.points))), infer(f))[1]
    r = NuScenesReader(sim_small)
    res = modality_check(engine, r, r.sample_tokens()[:2])
    assert len(calls) == 6
    assert sorted(calls[:3], key=str) == sorted([(True, calls[0][1]), (False, calls[0][1]), (True, 0)], key=str)
    assert all(math.isnan(v) or 0 <= v <= 1 for v in res["both"]["mean"].values())
