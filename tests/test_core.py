"""Conventions of the core: BEV grid, geometry, rasterisation, preprocessing."""
import numpy as np
import pytest

from superfusion.datasets.rasterize import direction_labels, rasterize
from superfusion.runtime.errors import CalibrationError, InputError
from superfusion.runtime.geometry import (
    CAM_AXES,
    euler_to_rot,
    invert_transform,
    make_transform,
    quat_to_rot,
    rot_to_quat,
    transform_points,
)
from superfusion.runtime.grid import BEVGrid, to_picture
from superfusion.runtime.preprocess import resize_intrinsics, sparse_depth_image
from superfusion.runtime.types import Calibration, Frame, MapElement


def test_grid_shape_and_cell_centres():
    g = BEVGrid(0.15)
    assert g.shape == (200, 600)
    # row i covers y = -15 + (i + 0.5) r, column j covers x = (j + 0.5) r
    assert np.allclose(g.pixel_to_ego([[0, 0]]), [[0.075, -14.925]])
    xy = np.array([[12.3, -4.2], [89.9, 14.9]])
    assert np.allclose(g.pixel_to_ego(g.ego_to_pixel(xy)), xy)
    row, col = g.cell_index(np.array([[0.1, -14.99], [90.0, 0.0]]))
    assert (row[0], col[0]) == (0, 0) and col[1] == -1
    assert [s.stop - s.start for s in g.interval_slices()] == [200, 200, 200]


def test_picture_has_forward_up_and_left_left():
    g = BEVGrid(1.0)
    r = np.zeros(g.shape)
    r[29, 89] = 1  # far ahead (x large), on the left (y large)
    pic = to_picture(r)
    assert pic.shape == (90, 30) and pic[0, 0] == 1


def test_quaternion_round_trip_and_inverse():
    R = euler_to_rot(0.1, -0.2, 2.5)
    assert np.allclose(quat_to_rot(rot_to_quat(R)), R)
    T = make_transform(R, [1, 2, 3])
    p = np.random.default_rng(0).normal(size=(10, 3))
    assert np.allclose(transform_points(invert_transform(T), transform_points(T, p)), p)


def test_direction_labels_follow_design():
    # atan2(dy, dx): +x -> 0 deg -> label 1; +y -> 90 deg -> 10; -x -> 180 -> 19; 355 deg -> 0 -> 1
    lab = direction_labels(np.array([1.0, 0.0, -1.0, np.cos(np.radians(-5))]),
                           np.array([0.0, 1.0, 0.0, np.sin(np.radians(-5))]))
    assert lab.tolist() == [1, 10, 19, 1]


def test_rasterize_straight_line_both_directions_and_priority():
    g = BEVGrid(0.15)
    div = MapElement(1, [[0, 3.0], [90, 3.0]])
    bnd = MapElement(3, [[45, -15], [45, 15]])
    gt = rasterize([div, bnd], g)
    row = int(round(g.ego_to_pixel([[0, 3.0]])[0, 1]))
    assert gt.semantic[row, 10] == 1 and gt.semantic[row, 300] == 3  # boundary wins the crossing
    assert set(np.unique(gt.direction[:, row, 10])) == {1, 19}  # forward 0 deg, backward 180 deg
    assert (gt.semantic == 1).sum(axis=0)[10] == 5  # 0.75 m = 5 px at 0.15 m
    assert np.all(gt.instance[gt.semantic == 3] == 2)
    th = gt.direction_two_hot()
    assert th.shape == (37, 200, 600) and np.allclose(th.sum(0), 1)


def _calib():
    K = np.array([[1266.4, 0, 816.3], [0, 1266.4, 491.5], [0, 0, 1]])
    cam = make_transform(CAM_AXES, [1.7, 0, 1.5])
    return Calibration(K, cam, np.eye(4), (1600, 900))


def test_sparse_depth_projects_nearest_point():
    c = _calib()
    K = resize_intrinsics(c.intrinsics, (1600, 900), (704, 256))
    pts = np.array([[21.7, 0, 1.5, 0, 0], [11.7, 0, 1.5, 0, 0]], np.float32)  # both on the optical axis
    d = sparse_depth_image(pts, K, c.cam_to_ego, (704, 256))
    assert np.count_nonzero(d) == 1 and np.isclose(d.max(), 10.0)


def test_resize_intrinsics_keeps_the_principal_ray():
    K = _calib().intrinsics
    K2 = resize_intrinsics(K, (1600, 900), (800, 450))
    assert np.isclose(K2[0, 0], K[0, 0] / 2) and np.isclose(K2[0, 2], (K[0, 2] + 0.5) / 2 - 0.5)


def test_bad_inputs_name_the_field():
    c = _calib()
    c.cam_to_ego = np.diag([2.0, 1, 1, 1])
    with pytest.raises(CalibrationError, match="cam_to_ego"):
        c.validate()
    f = Frame(np.zeros((10, 10), np.uint8), np.zeros((0, 5), np.float32), _calib())
    with pytest.raises(InputError, match="image"):
        f.validate()
    f = Frame(np.zeros((10, 10, 3), np.uint8), np.full((3, 5), np.nan, np.float32), _calib())
    with pytest.raises(InputError, match="points"):
        f.validate()


def test_jsonable_turns_nan_into_null_and_numpy_into_numbers():
    import json

    from superfusion.runtime.jsonable import jsonable

    out = jsonable({"a": float("nan"), "b": [np.float32(0.5), (np.int64(3), float("inf"))], "c": "x"})
    assert json.dumps(out, allow_nan=False) == '{"a": null, "b": [0.5, [3, null]], "c": "x"}'


def test_line_widths_round_up_to_what_opencv_can_draw():
    for res, want in ((0.15, 5), (0.3, 3), (0.5, 3), (1.0, 1)):
        g = BEVGrid(res)
        gt = rasterize([MapElement(1, [[0, 0.1], [90, 0.1]])], g)
        assert (gt.semantic == 1).sum(axis=0)[g.W // 2] == want, res
