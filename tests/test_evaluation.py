"""Metrics on hand-computed cases: IoU per interval, Chamfer distances, AP of both protocols."""
import math

import numpy as np
import pytest

from superfusion.evaluation.ap import APAccumulator, ap_area, ap_interpolated, chamfer
from superfusion.evaluation.iou import IoUAccumulator
from superfusion.runtime.errors import ConfigError, InputError
from superfusion.runtime.grid import BEVGrid
from superfusion.runtime.types import MapElement

G15 = BEVGrid(0.15)


def line(cls, y, x0=5.0, x1=85.0, conf=1.0):
    return MapElement(cls, [[x0, y], [x1, y]], conf)


def test_iou_per_interval_summed_over_frames():
    g = BEVGrid(1.0)  # 90 x 30 cells, intervals = columns 0-29, 30-59, 60-89
    acc = IoUAccumulator(g)
    pred = np.zeros(g.shape, np.uint8)
    gt = np.zeros(g.shape, np.uint8)
    pred[0:3, 0:10] = 1
    gt[0:3, 5:15] = 1
    acc.add(pred, gt)
    r = acc.result()
    assert r["divider"]["0-30"] == pytest.approx(15 / 45)
    assert math.isnan(r["divider"]["30-60"]) and math.isnan(r["ped_crossing"]["all"])
    assert r["mean"]["0-30"] == pytest.approx(1 / 3)
    p2 = np.zeros(g.shape, np.uint8)
    p2[10:13, 30:40] = 1
    acc.add(p2, p2.copy())  # a perfect frame in 30-60
    r = acc.result()
    assert r["divider"]["30-60"] == 1.0
    assert r["divider"]["all"] == pytest.approx((15 + 30) / (45 + 30))  # sums, not a mean of frames
    with pytest.raises(InputError, match="pred_semantic"):
        acc.add(np.zeros((3, 3)), gt)


def test_chamfer_hand_computed():
    a = np.array([[0.0, 0.0], [1.0, 0.0]])
    b = np.array([[0.0, 1.0], [1.0, 1.0], [2.0, 1.0]])
    assert chamfer(a, b, bidirectional=False) == pytest.approx(1.0)
    assert chamfer(b, a, bidirectional=False) == pytest.approx((2 + math.sqrt(2)) / 3)
    assert chamfer(a, b) == pytest.approx((1 + (2 + math.sqrt(2)) / 3) / 2)
    assert chamfer(a, np.zeros((0, 2))) == math.inf


def test_superfusion_chamfer_of_shifted_rasterised_line():
    # 5 px wide rasters (0.75 m at 0.15 m); shifted by s px, pred -> GT one-way CD is the
    # mean over the pred's 5 rows of their distance to the GT's rows: sum(max(0, k + s - 4)) / 5
    acc = APAccumulator("superfusion", G15)
    gt = [line(1, 0.0)]
    for s, want_px in ((2, 0.6), (4, 2.0), (10, 8.0)):
        cd, iou = acc.pair_matrices([line(1, s * 0.15)], gt)
        assert cd[0, 0] == pytest.approx(want_px * 0.15, abs=0.01), s
    cd, iou = acc.pair_matrices([line(1, 4 * 0.15)], gt)
    assert iou[0, 0] == pytest.approx(1 / 9, abs=0.01)  # one common row out of nine
    # with 1 px lines the CD is the offset itself
    thin_acc = APAccumulator("superfusion", G15, width_m=0.15)
    cd, _ = thin_acc.pair_matrices([line(1, 0.6)], gt)
    assert cd[0, 0] == pytest.approx(0.6, abs=0.01)


def test_superfusion_ap_thresholds_and_iou_gate():
    acc = APAccumulator("superfusion", G15)
    acc.add([line(1, 0.6)], [line(1, 0.0)])  # CD 0.3 m, IoU 1/9
    r = acc.result()["divider"]["all"]
    assert (r["0.2"], r["0.5"], r["1"]) == (0.0, 1.0, 1.0)
    far = APAccumulator("superfusion", G15)
    far.add([line(1, 1.5)], [line(1, 0.0)])  # CD 1.2 m but no overlap: the IoU gate fails
    assert far.result()["divider"]["all"]["mean"] == 0.0


def test_maptr_shifted_line_has_the_offset_as_chamfer():
    acc = APAccumulator("maptr", G15)
    cd, _ = acc.pair_matrices([line(1, 0.7)], [line(1, 0.0)])
    assert cd[0, 0] == pytest.approx(0.7, abs=1e-9)
    acc.add([line(1, 0.7)], [line(1, 0.0)])
    r = acc.result()["divider"]["all"]
    assert (r["0.5"], r["1"], r["1.5"]) == (0.0, 1.0, 1.0)


@pytest.mark.parametrize("protocol", ["superfusion", "superfusion-public", "maptr"])
def test_missed_instance_halves_recall(protocol):
    acc = APAccumulator(protocol, G15)
    acc.add([line(1, -3.0)], [line(1, -3.0), line(1, 3.0)])
    assert acc.result()["divider"]["all"]["mean"] == pytest.approx(0.5)
    assert acc.result()["n_gt"]["divider"]["all"] == 2


@pytest.mark.parametrize("protocol", ["superfusion", "maptr"])
def test_predictions_ranked_by_descending_confidence(protocol):
    gt = [line(1, 0.0)]
    good_first = APAccumulator(protocol, G15)
    good_first.add([line(1, 0.0, conf=0.9), line(1, 10.0, conf=0.8)], gt)
    assert good_first.result()["divider"]["all"]["mean"] == pytest.approx(1.0)
    false_first = APAccumulator(protocol, G15)
    false_first.add([line(1, 0.0, conf=0.8), line(1, 10.0, conf=0.9)], gt)
    assert false_first.result()["divider"]["all"]["mean"] == pytest.approx(0.5)


@pytest.mark.parametrize("protocol", ["superfusion", "maptr"])
def test_empty_frames(protocol):
    acc = APAccumulator(protocol, G15)
    acc.add([], [])
    r = acc.result()
    assert all(math.isnan(r[c][i]["mean"]) for c in ("divider", "ped_crossing", "boundary") for i in r["mean"])
    acc.add([], [line(3, 5.0)])  # GT but no prediction: AP 0
    assert acc.result()["boundary"]["all"]["mean"] == 0.0
    # a frame without GT contributes its predictions as false positives
    acc2 = APAccumulator(protocol, G15)
    acc2.add([line(1, 0.0, conf=0.5)], [line(1, 0.0)])
    acc2.add([line(1, 0.0, conf=0.9)], [])
    assert acc2.result()["divider"]["all"]["mean"] == pytest.approx(0.5)


@pytest.mark.parametrize("protocol", ["superfusion", "superfusion-public", "maptr"])
def test_instances_are_cut_into_distance_intervals(protocol):
    acc = APAccumulator(protocol, G15)
    acc.add([line(2, 0.0, 5.0, 25.0)], [line(2, 0.0, 5.0, 25.0)])
    r = acc.result()["ped_crossing"]
    assert r["0-30"]["mean"] == 1.0 and r["all"]["mean"] == 1.0
    assert math.isnan(r["30-60"]["mean"]) and math.isnan(r["60-90"]["mean"])
    # a long line cut in three: a prediction covering only the far third misses near and middle
    acc = APAccumulator(protocol, G15)
    acc.add([line(1, 0.0, 62.0, 88.0)], [line(1, 0.0, 2.0, 88.0)])
    r = acc.result()["divider"]
    assert r["60-90"]["mean"] == 1.0 and r["0-30"]["mean"] == 0.0


def test_public_code_protocol_averages_per_frame_ap_and_ranks_ascending():
    gt = [line(1, 0.0)]
    # a frame with one hit and a frame whose only prediction misses, split-wide vs per frame
    split = APAccumulator("superfusion", G15)
    public = APAccumulator("superfusion-public", G15)
    for acc in (split, public):
        acc.add([line(1, 0.0, conf=0.3)], gt)
        acc.add([line(1, 10.0, conf=0.9)], gt)
    # split-wide: the 0.9 false positive ranks first -> precision 1/2 at recall 1/2, recall 1 never
    assert split.result()["divider"]["all"]["mean"] == pytest.approx(0.25)
    assert public.result()["divider"]["all"]["mean"] == pytest.approx(0.5)  # (1 + 0) / 2
    # within a frame: ranked by ascending confidence, as the public code (a switch undoes it)
    asc, desc = APAccumulator("superfusion-public", G15), APAccumulator("superfusion-public", G15, ascending=False)
    for acc in (asc, desc):
        acc.add([line(1, 0.0, conf=0.9), line(1, 10.0, conf=0.8)], gt)
    assert asc.result()["divider"]["all"]["mean"] == pytest.approx(0.5)
    assert desc.result()["divider"]["all"]["mean"] == pytest.approx(1.0)
    # a frame with predictions and no GT of a class counts with AP 0 (the public code averages
    # over frames with a prediction OR a GT instance); tests/test_public_ap.py has the rest
    nogt = APAccumulator("superfusion-public", G15)
    nogt.add([line(1, 0.0, conf=0.5)], gt)
    nogt.add([line(1, 0.0, conf=0.9)], [])
    assert nogt.result()["divider"]["all"]["mean"] == pytest.approx(0.5)
    # matching by the smallest Chamfer distance, not by confidence: the nearer, less confident
    # prediction takes the GT
    greedy = APAccumulator("superfusion-public", G15, ascending=False)
    greedy.add([line(1, 0.6, conf=0.9), line(1, 0.0, conf=0.2)], gt)
    r = greedy.result()["divider"]["all"]
    assert r["0.2"] == pytest.approx(0.5)  # only the exact one passes 0.2 m, ranked second
    assert r["0.5"] == pytest.approx(0.5)  # both pass 0.5 m; the GT goes to the nearer one anyway
    conf_order = APAccumulator("superfusion", G15)
    conf_order.add([line(1, 0.6, conf=0.9), line(1, 0.0, conf=0.2)], gt)
    assert conf_order.result()["divider"]["all"]["0.5"] == pytest.approx(1.0)  # split-wide: by confidence


def test_ap_curves():
    assert ap_interpolated([1, 0, 1], 2) == pytest.approx((5 * 1.0 + 5 * 2 / 3) / 10)
    assert ap_area([1, 0, 1], 2) == pytest.approx(0.5 * 1.0 + 0.5 * 2 / 3)
    assert math.isnan(ap_area([], 0)) and ap_interpolated([], 3) == 0.0
    with pytest.raises(ConfigError):
        APAccumulator("hdmapnet")
