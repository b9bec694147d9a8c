"""evaluate_split / write_report and the ``superfusion evaluate`` command on synthetic frames."""
import json

import cv2
import pytest

from superfusion.evaluation.iou import ALL_NOTE
from superfusion.evaluation.report import evaluate_split, markdown_tables, write_report
from superfusion.evaluation.synthetic import LAYOUTS, perfect_outputs
from superfusion.postprocess.formats import to_submission, write_json
from superfusion.postprocess.vectorize import vectorize
from superfusion.runtime.grid import BEVGrid
from superfusion.runtime.types import MapPrediction

GRID = BEVGrid(0.15)


@pytest.fixture(scope="module")
def split():
    gts = {name: make() for name, make in LAYOUTS.items() if name in ("straight", "corner")}
    preds = [vectorize(*perfect_outputs(gt, GRID), GRID, token=name) for name, gt in gts.items()]
    preds.append(MapPrediction("corner-empty", []))  # nothing predicted for a frame
    gts["corner-empty"] = gts["corner"]
    return preds, gts


def test_evaluate_split_and_report_files(split, tmp_path):
    preds, gts = split
    res = evaluate_split(preds, gts.__getitem__, GRID, n_goals=3, progress=False)
    assert res["frames"] == 3
    assert 0.6 < res["iou"]["mean"]["all"] < 0.9  # the empty frame costs its recall
    assert res["ap"]["superfusion"]["boundary"]["all"]["mean"] < 1.0
    assert res["planning"]["n_goals"] == 9
    md = markdown_tables(res)
    assert "| Range | Divider | Ped crossing | Boundary | Mean |" in md and "MapTR protocol" in md
    # the IoU table's 0-90 m row is pooled, and the line under the table says so
    iou_table = md.split("### IoU (rasterised vectors)")[1].split("###")[0].strip().splitlines()
    assert iou_table[-2].startswith("| 0-90 m (all) |") and iou_table[-1] == ALL_NOTE
    assert "Planning success" in md
    paths = write_report(res, tmp_path / "eval")
    back = json.loads(paths["json"].read_text())  # strict JSON: NaN written as null
    assert back["frames"] == 3
    img = cv2.imread(str(paths["plot"]))
    assert img is not None and img.shape[2] == 3
    assert paths["markdown"].read_text().startswith("## Evaluation")


def test_evaluate_command(split, tmp_path, monkeypatch, capsys):
    preds, gts = split
    import superfusion.datasets.nuscenes as nus
    from superfusion.cli.main import main

    class FakeReader:
        def __init__(self, dataroot, version):
            self.version = version

        def map_elements(self, token):
            return gts[token]

    monkeypatch.setattr(nus, "NuScenesReader", FakeReader)
    pred_file = write_json(tmp_path / "predictions.json", to_submission(preds))
    rc = main(["evaluate", "--pred", str(pred_file), "--dataroot", str(tmp_path), "--goals", "2",
               "--out", str(tmp_path / "eval")])
    assert rc == 0
    out = capsys.readouterr().out
    assert "IoU (rasterised vectors)" in out and "SuperFusion protocol" in out
    assert (tmp_path / "eval" / "results.json").is_file() and (tmp_path / "eval" / "iou_vs_distance.png").is_file()
    assert main(["evaluate", "--pred", str(tmp_path / "missing.json"), "--dataroot", str(tmp_path)]) == 1
