"""The report for frames without a ground-truth map (evaluation.unlabelled): the counts
per class and interval, the crossings, the raster share kept without a sensor, and a run on
the real nuScenes extract with the bundled model."""
import os
from pathlib import Path

import numpy as np
import pytest

from superfusion.evaluation.unlabelled import crosswalk_split, frame_record, load_crosswalk_views, markdown, summarise
from superfusion.runtime.grid import INTERVALS_M, BEVGrid
from superfusion.runtime.types import CLASSES, MapElement, MapPrediction

REPO = Path(__file__).resolve().parents[1]
REAL = Path(os.environ.get("SUPERFUSION_REAL_NUSCENES", REPO.parent / "shared" / "real-nuscenes"))
MODEL = REPO / "models" / "superfusion-long.onnx"
CROSSWALKS = REPO / "docs" / "results" / "real_scene_crosswalks.json"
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
                 "--limit", "2", "--threads", "2", "--sheet-frames", "2", "--crosswalks", str(CROSSWALKS)]) == 0
    rep = json.loads((out / "unlabelled.json").read_text())
    s = rep["summary"]
    assert s["frames"] == 2 and len(rep["frames"]) == 2 and rep["model"] == str(MODEL)
    # the first two key frames show the zebra crosswalk ahead
    split = s["crossings_by_crosswalk_view"]
    assert split["yes"]["frames"] == 2 and split["no"]["frames"] == 0
    assert split["yes"]["crossings_per_frame"] == s["crossings_per_frame"]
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


def test_crossings_are_split_by_whether_a_crosswalk_is_in_view(tmp_path):
    """``--crosswalks``: per view ("yes" / "no" / "unsure") the frames, crossings per frame and
    frames with one; a file that misses a frame, names a frame of another drive, or says
    something else than the three views is refused by the flag's name."""
    import json

    from superfusion.runtime.errors import InputError

    recs = [{"token": "a", "crossings": 2}, {"token": "b", "crossings": 0}, {"token": "c", "crossings": 1},
            {"token": "d", "crossings": 3}]
    views = {"a": "yes", "b": "yes", "c": "no", "d": "unsure"}
    split = crosswalk_split(recs, views)
    assert split["yes"] == {"frames": 2, "crossings_per_frame": 1.0, "frames_with_crossings": 1}
    assert split["no"] == {"frames": 1, "crossings_per_frame": 1.0, "frames_with_crossings": 1}
    assert split["unsure"]["frames"] == 1
    s = summarise([{**frame_record(r["token"], MapPrediction(r["token"], []),
                                   {m: np.zeros((4, 4), int) for m in ("both", "no_camera", "no_lidar")},
                                   [slice(0, 1), slice(1, 2), slice(2, 4)], INTERVALS_M), "crossings": r["crossings"]}
                   for r in recs], INTERVALS_M)
    s["crossings_by_crosswalk_view"] = split
    assert "| no | 1 | 1.00 | 1 |" in markdown(s)
    f = tmp_path / "cw.json"
    f.write_text(json.dumps({"frames": views}))
    assert load_crosswalk_views(f, ["a", "c"], ["a", "b", "c", "d"]) == {"a": "yes", "c": "no"}
    for frames, why in (({"a": "yes"}, "missing"), ({**views, "z": "no"}, "not in the dataset"),
                        ({**views, "a": "maybe"}, "maybe")):
        f.write_text(json.dumps({"frames": frames}))
        with pytest.raises(InputError, match=why) as e:
            load_crosswalk_views(f, ["a", "b", "c", "d"])
        assert "--crosswalks" in str(e.value)
    f.write_text("[1, 2]")
    with pytest.raises(InputError, match="frames"):
        load_crosswalk_views(f, ["a"])


@pytest.mark.skipif(not (REAL / "v1.0-mini" / "sample.json").is_file(), reason=f"no real extract at {REAL}")
def test_the_real_scene_crosswalk_file_judges_every_key_frame():
    from superfusion.datasets.nuscenes import NuScenesReader

    tokens = NuScenesReader(REAL, "v1.0-mini").sample_tokens()
    views = load_crosswalk_views(CROSSWALKS, tokens)
    assert len(views) == 40 and sum(v == "yes" for v in views.values()) == 26
    assert [views[tokens[i]] for i in (0, 10, 24, 36)] == ["yes", "no", "yes", "no"]
