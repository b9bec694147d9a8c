"""The superfusion-public AP protocol equals the authors' released evaluation code.

tests/fixtures/public_ap_reference.json holds, for two tiny simulated worlds, the bundled
model's predictions and what haomo-ai/SuperFusion's ``evaluate_json_split.py`` computed on
them (per frame and per cell; scripts/public_ap_reference.py ran it). The worlds are
rebuilt here from their seeds (small images: the map and poses do not depend on them).
"""
import json
from pathlib import Path

import numpy as np
import pytest

from superfusion.datasets.nuscenes import NuScenesReader
from superfusion.evaluation.ap import APAccumulator
from superfusion.evaluation.public_ap import RECALL_LEVELS_F32, PublicAP, public_canvases
from superfusion.runtime.grid import BEVGrid
from superfusion.runtime.types import MapElement

FIXTURE = Path(__file__).parent / "fixtures" / "public_ap_reference.json"
REF = json.loads(FIXTURE.read_text())
INTERVALS = ("0-30", "30-60", "60-90")
CLASSES = ("divider", "ped_crossing", "boundary")


@pytest.fixture(scope="module", params=sorted(REF["worlds"]))
def world(request, tmp_path_factory):
    from superfusion.datasets.sim.simulate import simulate

    name = request.param
    ref = REF["worlds"][name]
    sim = ref["simulate"]
    root = tmp_path_factory.mktemp(name)
    simulate(root, version=ref["version"], n_scenes=sim["scenes"], n_samples=sim["samples"], seed=sim["seed"],
             sweeps_per_sample=sim["sweeps"], image_size=(64, 36), true_depth=False, progress=False)
    pred = root / "predictions.json"
    pred.write_text(json.dumps(ref["predictions"]))
    return name, ref, root, pred


def test_fixture_is_small():
    assert FIXTURE.stat().st_size < 200_000


def test_recall_levels_are_torch_float32_linspace():
    torch = pytest.importorskip("torch")
    assert np.array_equal(RECALL_LEVELS_F32, torch.linspace(0.1, 1, 10).numpy())
    assert RECALL_LEVELS_F32[6] > np.float32(7) / np.float32(10)  # a recall of 7/10 misses the 0.7 level


def test_every_cell_equals_the_authors_code(world, tmp_path):
    """`superfusion evaluate`'s public protocol and the per-frame values, to 1e-6."""
    from superfusion.jobs.evaluate import evaluate_predictions
    from superfusion.postprocess.formats import from_submission

    name, ref, root, pred = world
    reader = NuScenesReader(root, ref["version"])
    preds = {p.token: p for p in from_submission(ref["predictions"])}
    assert sorted(preds) == sorted(ref["tokens"])
    acc = PublicAP()
    for tok in ref["tokens"]:
        acc.add(preds[tok].elements, reader.map_elements_public(tok))
    for k, tok in enumerate(ref["tokens"]):
        for iv in INTERVALS:
            theirs = ref["per_frame"][tok][iv]
            assert acc.per_frame[k][iv]["count"] == theirs["count"], (name, tok, iv)
            np.testing.assert_allclose(acc.per_frame[k][iv]["ap"], theirs["ap"], atol=1e-6, rtol=0)
    res = evaluate_predictions(pred, root, version=ref["version"], out=tmp_path, planning=False, log=lambda *a: None,
                               progress=False)["ap"]["superfusion-public"]
    thresholds = ("0.2", "0.5", "1")
    for iv in INTERVALS + ("all",):
        theirs = np.array(ref["ap"][iv], float)  # (class, threshold); NaN where no frame counted
        ours = np.array([[res[c][iv][t] for t in thresholds] for c in CLASSES])
        np.testing.assert_allclose(ours, theirs, atol=1e-6, rtol=0, equal_nan=True, err_msg=f"{name} {iv}")


def test_fixture_worlds_hold_the_cases(world):
    """no_gt_frames: a frame with predictions and no GT of a class counts (AP 0);
    ring_behind: a boundary ring closing behind the car is one GT instance in front."""
    name, ref, root, _ = world
    reader = NuScenesReader(root, ref["version"])
    from superfusion.postprocess.formats import from_submission

    preds = {p.token: p for p in from_submission(ref["predictions"])}
    pred_no_gt = ring = 0
    for tok in ref["tokens"]:
        gt = reader.map_elements_public(tok)
        pm, _ = public_canvases(preds[tok].elements)
        gm, _ = public_canvases(gt)
        for c in range(3):
            for k, iv in enumerate(INTERVALS):
                cols = slice(200 * k, 200 * (k + 1))
                if pm[c][:, cols].any() and not gm[c][:, cols].any():
                    pred_no_gt += 1
                    assert ref["per_frame"][tok][iv]["count"][c] == 1.0
                    assert ref["per_frame"][tok][iv]["ap"][c] == [0.0, 0.0, 0.0]
        for e in gt:
            front = e.points[e.points[:, 0] >= 0]
            if e.cls == 3 and e.points[:, 0].min() < 0 and (front[:, 1] > 3).any() and (front[:, 1] < -3).any():
                ring += 1
                # the project's GT (patch from x = 0) has the ring's two sides as two elements
                from scipy.spatial.distance import cdist

                near = [g for g in reader.map_elements(tok) if g.cls == 3 and cdist(g.points, front).min() < 1.0]
                assert len(near) >= 2
    assert pred_no_gt > 0
    if name == "ring_behind":
        assert ring > 0


def _line(cls, y, x0=5.0, x1=85.0, conf=1.0):
    return MapElement(cls, np.array([[x0, y], [x1, y]]), conf)


def test_lines_are_7_px_on_truncated_coordinates():
    m, conf = public_canvases([_line(1, 0.0, conf=0.25)])
    col = m[0][:, 100]
    assert np.count_nonzero(col) == 7 and np.flatnonzero(col).tolist() == list(range(97, 104))
    assert conf[1] == np.float32(0.25) and conf[0] == -1
    # (0.1 + 15) / 0.15 = 100.67 is truncated to row 100: the same line
    assert np.array_equal(public_canvases([_line(1, 0.1)])[0], m)


def test_a_failed_iou_gate_consumes_the_gt():
    """A short fragment lying on the GT (distance 0, IoU < 0.1) takes the only GT; the
    good prediction is then a false positive."""
    gt = [_line(1, 0.0, 5.0, 29.0)]
    frag, good = _line(1, 0.0, 10.0, 11.0, conf=0.9), _line(1, 0.3, 5.0, 29.0, conf=0.8)
    acc = PublicAP()
    acc.add([frag, good], gt)
    assert acc.per_frame[0]["0-30"]["ap"][0] == [0.0, 0.0, 0.0]
    alone = PublicAP()
    alone.add([good], gt)
    assert alone.per_frame[0]["0-30"]["ap"][0][1:] == [1.0, 1.0]


def test_frames_with_predictions_and_no_gt_count_and_all_is_count_weighted():
    acc = APAccumulator("superfusion-public", BEVGrid(0.15))
    gt = [_line(1, 0.0)]
    acc.add([_line(1, 0.0, conf=0.5)], gt)
    acc.add([_line(1, 0.0, conf=0.9)], [])  # a prediction, no GT: AP 0, counted
    acc.add([], [_line(1, 0.0, 62.0, 88.0)])  # GT at 60-90 only, no prediction: AP 0 there
    r = acc.result()["divider"]
    assert r["0-30"]["0.5"] == pytest.approx(0.5) and r["60-90"]["0.5"] == pytest.approx(1 / 3)
    # "all": (1 + 0 + 1 + 0 + 1 + 0 + 0) / 7 over the 7 counted (frame, interval) pairs
    assert r["all"]["0.5"] == pytest.approx(3 / 7, abs=1e-6)


def test_float32_recall_levels_miss_seven_of_ten():
    gts = [_line(1, y, 5.0, 25.0) for y in np.arange(10) * 2.9 - 13.0]
    acc = PublicAP()
    acc.add([MapElement(g.cls, g.points, 0.5) for g in gts[:7]], gts)
    # precision 1 up to recall 7/10 (float32 0.7 < level 0.70000005): 6 levels of 10, not 7
    assert acc.per_frame[0]["0-30"]["ap"][0][1] == pytest.approx(0.6, abs=1e-7)


def test_public_gt_patch_is_centred_and_drops_the_last_point(world):
    name, ref, root, _ = world
    reader = NuScenesReader(root, ref["version"])
    tok = ref["tokens"][0]
    gt = reader.map_elements_public(tok)
    xs = np.concatenate([e.points[:, 0] for e in gt])
    assert xs.min() < 0 and xs.max() <= 90  # the patch reaches behind the car
    for e in gt:  # sampled every 1 m from the start: consecutive points 1 m apart along straight runs
        assert np.all(np.hypot(*np.diff(e.points, axis=0).T) <= 1.0 + 1e-9)
    bnd = [e for e in gt if e.cls == 3]
    assert all(np.abs(e.points[:, 1]).max() <= 15 - 0.2 + 1e-9 for e in bnd)
