"""The simulated world and sensors behave like the real ones where the project relies on it:
road layout ranges, HDL-32E ground coverage, paint in both sensors, far markings visible."""
from __future__ import annotations

import numpy as np
import pytest

from superfusion.datasets.sim import rig as sim_rig
from superfusion.datasets.sim.camera import TextureMap, make_look, render_camera
from superfusion.datasets.sim.ground import ASPHALT, GroundMap
from superfusion.datasets.sim.lidar import cast_sweep
from superfusion.datasets.sim.world import generate_world
from superfusion.runtime.geometry import invert_transform, transform_points


@pytest.fixture(scope="module")
def world():
    w = generate_world(7, 120.0)
    return w, GroundMap(w)


def test_world_layout_ranges():
    kinds, lanes, n_inter, n_cross = set(), set(), 0, 0
    for seed in range(8):
        w = generate_world(seed, 200.0)
        for r in w.roads:
            assert 3.0 <= r.lane_w <= 3.75 and 1 <= r.n_fwd <= 4 and 1 <= r.n_bwd <= 4
            kinds.add(r.divider)
            lanes.add(r.n_fwd)
        assert 0.10 <= w.curb_h <= 0.20
        n_inter += len(w.boxes)
        n_cross += len(w.ped_crossings)
        k = np.abs(np.diff(np.unwrap(w.roads[0].heading)))
        assert k.max() > 1e-3 or seed > 0  # curves exist
        assert len(w.buildings) and len(w.trees) and len(w.poles) and len(w.vehicles)
        v = np.diff(w.ego_s(np.arange(0, 20, 0.05))) / 0.05
        assert 5.0 <= v.min() and v.max() <= 15.0
    assert kinds == {"double_yellow", "solid_yellow", "median"}
    assert len(lanes) >= 3 and n_inter >= 4 and n_cross >= 8


def _sweep(w, ground, t, rng):
    x, y, yaw = w.ego_pose(t)
    T = sim_rig.ego_pose_matrix(x, y, yaw) @ sim_rig.lidar_to_ego()
    return cast_sweep(w, ground, T, t, rng)


def test_lidar_ground_coverage_thins_out_beyond_30m(world):
    w, ground = world
    rng = np.random.default_rng(0)
    pts, st = _sweep(w, ground, 1.0, rng)
    assert pts.dtype == np.float32 and pts.shape[1] == 5
    assert 20000 < len(pts) < 40000  # HDL-32E: about 34k points per sweep
    assert set(np.unique(pts[:, 4]).astype(int)) <= set(range(32))
    g = pts[st["ground"]]
    r = np.hypot(g[:, 0], g[:, 1])
    assert (r > 30).mean() < 0.06 and (r > 30).sum() > 10
    # dense ring coverage up to ~25 m: the -4 deg beam (26 m on flat ground) keeps most returns
    assert (r < 25).mean() > 0.85
    # sensor frame: ground about 1.84 m below the sensor, x right / y forward
    assert abs(np.median(g[r < 15, 2]) + 1.84) < 0.1


def test_lidar_intensity_paint_brighter_than_asphalt(world):
    w, ground = world
    rng = np.random.default_rng(1)
    x, y, yaw = w.ego_pose(1.0)
    T = sim_rig.ego_pose_matrix(x, y, yaw) @ sim_rig.lidar_to_ego()
    pts, st = cast_sweep(w, ground, T, 1.0, rng)
    gp = transform_points(T, pts[st["ground"], :3].astype(np.float64))
    mat, paint = ground.lookup(gp[:, 0], gp[:, 1])
    inten = pts[st["ground"], 3]
    asphalt = inten[(mat == ASPHALT) & (paint == 0)]
    painted = inten[paint > 200]
    assert len(painted) > 20
    assert np.median(painted) > 3 * np.median(asphalt)


def test_camera_markings_faintly_visible_to_90m():
    w = generate_world(1, 120.0)
    w.vehicles = []  # nothing in front of the markings
    rng = np.random.default_rng(0)
    look = make_look("clear", rng)
    K = sim_rig.intrinsics("CAM_FRONT")
    x, y, yaw = w.ego_pose(2.0)
    T = sim_rig.ego_pose_matrix(x, y, yaw) @ sim_rig.camera_to_ego("CAM_FRONT")
    img = render_camera(w, look, K, T, 2.0, rng, TextureMap(w, rng))
    assert img.shape == (900, 1600, 3) and img.dtype == np.uint8
    grey = img.astype(float).mean(2)
    q = np.concatenate([p[0] for p in w.paint])
    c = q.mean(1)
    ax = q[:, 1] - q[:, 0]
    along = (np.abs(np.cos(np.arctan2(ax[:, 1], ax[:, 0]) - yaw)) > 0.95) & (np.linalg.norm(q[:, 2] - q[:, 1], axis=1) < 0.3)
    ego = (c - [x, y]) @ np.array([[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]])
    Tcw = invert_transform(T)
    for lo, hi, need in ((20, 40, 15), (60, 90, 3)):
        m = (ego[:, 0] > lo) & (ego[:, 0] < hi) & along
        P = np.column_stack([c[m], np.zeros(m.sum())]) @ Tcw[:3, :3].T + Tcw[:3, 3]
        uv = P @ K.T
        uv = uv[:, :2] / uv[:, 2:3]
        ok = (uv[:, 0] > 10) & (uv[:, 0] < 1590) & (uv[:, 1] > 450) & (uv[:, 1] < 899)
        u, v = np.round(uv[ok]).astype(int).T
        assert len(u) > 10
        contrast = grey[v, u] - (grey[v, u + 6] + grey[v, u - 6]) / 2
        assert np.median(contrast) > need, (lo, hi, np.median(contrast))


def test_calibration_perturbation_bounds():
    rng = np.random.default_rng(0)
    T = sim_rig.camera_to_ego("CAM_FRONT")
    for _ in range(20):
        P = sim_rig.perturb(T, rng, 0.5, 0.05)
        R = T[:3, :3].T @ P[:3, :3]
        ang = np.rad2deg(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1)))
        assert 0.25 - 1e-9 <= ang <= 0.5 + 1e-9
        assert 0.025 - 1e-9 <= np.linalg.norm(P[:3, 3] - T[:3, 3]) <= 0.05 + 1e-9
    assert np.allclose(sim_rig.perturb(T, rng, 0.0, 0.0), T)
    # nominal mounting: camera looks along ego +x, LiDAR x axis points to ego -y
    assert np.allclose(T[:3, 2], [1, 0, 0]) and np.allclose(sim_rig.lidar_to_ego()[:3, 0], [0, -1, 0])


def test_lidar_sees_the_curb_step(world):
    """Sidewalk returns sit a curb height (0.10-0.20 m) above the road returns."""
    from superfusion.datasets.sim.ground import SIDEWALK

    w, ground = world
    rng = np.random.default_rng(2)
    x, y, yaw = w.ego_pose(1.0)
    T = sim_rig.ego_pose_matrix(x, y, yaw) @ sim_rig.lidar_to_ego()
    pts, st = cast_sweep(w, ground, T, 1.0, rng)
    gp = transform_points(T, pts[st["ground"], :3].astype(np.float64))
    mat, _ = ground.lookup(gp[:, 0], gp[:, 1])
    road_z = np.median(gp[mat == ASPHALT, 2])
    walk_z = np.median(gp[mat == SIDEWALK, 2])
    assert abs(road_z) < 0.03
    assert abs((walk_z - road_z) - w.curb_h) < 0.03
