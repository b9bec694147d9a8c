"""Physics 2, the simulator calibrated against real nuScenes: terrain that is not flat, a LiDAR
that stores every firing with integer intensities and loses far, dark and oblique surfaces,
a camera saved as real CAM_FRONT files are; version 1 stays as it was (benchmarks pin it).
Physics 3 corrects what physics 2 missed on held-out worlds: a smooth carriageway under the
car, gentler grades and roll, far ground detected a little more often, lit vehicles.
Physics 4 adds traffic on the main road (the far road of real images is full of cars).
Physics 7 writes the LiDAR's calibration 5 x more accurately than the cameras' (its error had
tilted every sweep's far ground out of the real sensor's band) and keeps fewer ground returns
at the shallowest grazing angles."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from superfusion.datasets.sim import rig
from superfusion.datasets.sim.camera import TextureMap, make_look, render_camera
from superfusion.datasets.sim.depth import depth_intrinsics, depth_size, render_depth
from superfusion.datasets.sim.ground import GroundMap
from superfusion.datasets.sim.lidar import MOUNT_BLOCKED, N_AZIMUTH, N_BEAMS, cast_sweep
from superfusion.datasets.sim.physics import PHYSICS, PHYSICS_MODELS, Physics
from superfusion.datasets.sim.simulate import _ego_matrix, simulate
from superfusion.datasets.sim.terrain import Terrain
from superfusion.datasets.sim.world import (
    add_open_lots,
    add_road_hatching,
    asphalt_tint,
    clutter_hedges,
    extra_traffic,
    generate_world,
)
from superfusion.runtime.geometry import invert_transform, transform_points

P2 = PHYSICS_MODELS[2]
P3 = PHYSICS_MODELS[3]
P4 = PHYSICS_MODELS[4]
P5 = PHYSICS_MODELS[5]
P6 = PHYSICS_MODELS[6]
P7 = PHYSICS_MODELS[7]
REAL = Path(__file__).resolve().parents[2] / "shared" / "real-nuscenes"


@pytest.fixture(scope="module")
def hilly():
    w = generate_world(7, 120.0)
    w.terrain = Terrain(w, np.random.default_rng(11))
    w.hedges = clutter_hedges(w, np.random.default_rng(12))
    return w, GroundMap(w)


def test_new_datasets_use_the_newest_physics_and_benchmarks_pin_theirs():
    from superfusion.jobs.demo import BUNDLED_PHYSICS

    assert PHYSICS == 13 and max(PHYSICS_MODELS) == 15  # physics 12, 14 and 15 are on trial (datasets/sim/physics.py)
    # the demo drive is made with the physics the bundled model was trained on
    model_card = (Path(__file__).resolve().parents[1] / "models" / "README.md").read_text()
    assert BUNDLED_PHYSICS == 2 and "sim-v2" in model_card
    v1 = json.loads((Path(__file__).resolve().parents[1] / "benchmarks" / "sim-v1.json").read_text())
    v2 = json.loads((Path(__file__).resolve().parents[1] / "benchmarks" / "sim-v2.json").read_text())
    assert {w["physics"] for w in v1["worlds"].values()} == {1}
    assert {w["physics"] for w in v2["worlds"].values()} == {2}


def test_terrain_has_grades_crown_and_bounded_slopes(hilly):
    w, _ = hilly
    T = w.terrain
    gy, gx = np.gradient(T.z.astype(np.float64), T.res)
    slope = np.hypot(gx, gy)
    assert 0.01 < np.median(slope) < 0.06 and slope.max() < 0.3  # a few per cent, no cliffs
    assert T.z.max() - T.z.min() > 0.5  # not a plane
    # the crown: the road's centre line stands above its edges (cross-fall)
    road = w.roads[0]
    s = np.linspace(road.s[0] + 20, road.s[-1] - 20, 40)
    mid = (road.left_edge + road.right_edge) / 2 if road.divider != "median" else road.left_edge / 2
    edge = road.left_edge - 0.3
    c = np.array([road.pose_at(si, mid)[:2] for si in s])
    e = np.array([road.pose_at(si, edge)[:2] for si in s])
    drop = T.height(c[:, 0], c[:, 1]) - T.height(e[:, 0], e[:, 1])
    assert np.median(drop) > 0.02


def test_rays_meet_the_terrain_where_a_fine_march_does(hilly):
    w, _ = hilly
    T = w.terrain
    rng = np.random.default_rng(0)
    x, y, _ = w.ego_pose(2.0)
    O = np.array([x, y, float(T.height(x, y)) + 1.84])
    D = rng.normal(size=(400, 3))
    D[:, 2] = -np.abs(D[:, 2]) * 0.15
    D /= np.linalg.norm(D, axis=1, keepdims=True)
    (t,) = T.first_crossing(O, D, 105.0)
    ts = np.linspace(0, 105, 8000)
    agree = 0
    for i in range(len(D)):
        P = O + ts[:, None] * D[i]
        below = P[:, 2] < T.height(P[:, 0], P[:, 1])
        ref = ts[np.argmax(below)] if below.any() else np.inf
        agree += (np.isinf(ref) and np.isinf(t[i])) or abs(ref - t[i]) < 0.1
    assert agree >= 0.98 * len(D)  # grazing rays may skim a bump between samples


def test_the_car_rides_on_the_terrain(hilly):
    w, _ = hilly
    T = _ego_matrix(w, 3.0)
    x, y = T[0, 3], T[1, 3]
    assert T[2, 3] == pytest.approx(float(w.terrain.height(x, y)), abs=1e-6)
    pitch = np.degrees(np.arcsin(-T[2, 0]))
    roll = np.degrees(np.arctan2(T[2, 1], T[2, 2]))
    assert abs(pitch) < 5 and abs(roll) < 5 and (abs(pitch) > 1e-3 or abs(roll) > 1e-3)


def _sweep(w, ground, t=1.0, physics=P2):
    T = _ego_matrix(w, t) @ rig.lidar_to_ego()
    return cast_sweep(w, ground, T, t, np.random.default_rng(3), physics=physics), T


def _changed_fields(a: Physics, b: Physics) -> list[str]:
    """The fields (sorted) in which two physics versions differ."""
    return sorted(f for f in vars(a) if getattr(a, f) != getattr(b, f))


def _attitudes(w: object, terrain: Terrain, seconds: float) -> np.ndarray:
    """(pitch, roll) of the car (deg) at each key frame (every 0.5 s) of ``seconds`` of its drive."""
    w.terrain = terrain  # type: ignore[attr-defined]
    att = []
    for t in np.arange(0.0, seconds, 0.5):
        T = _ego_matrix(w, float(t))
        att.append((np.degrees(np.arcsin(-T[2, 0])), np.degrees(np.arctan2(T[2, 1], T[2, 2]))))
    return np.array(att)


def _attitude_steps(w: object, terrain: Terrain) -> np.ndarray:
    """|change| of the car's pitch and roll (deg) from one key frame (0.5 s) to the next."""
    return np.abs(np.diff(_attitudes(w, terrain, 12.0), axis=0))


def test_physics_3_keeps_the_car_steady_on_a_smooth_carriageway():
    """Physics 2 let the verges' roughness reach metres onto the road, so the car's pitch and
    roll jumped by up to 1-2 degrees between key frames (real drives: smooth); physics 3 keeps
    the carriageway smooth and its grades and cross-fall gentler, with the same random draws."""
    w = generate_world(7, 120.0)
    kw = dict(roll_scale=P3.roll_scale, grade_scale=P3.grade_scale, verge_blur_m=P3.verge_blur_m)
    t2 = Terrain(w, np.random.default_rng(11))
    t3 = Terrain(w, np.random.default_rng(11), **kw)
    assert t3.cross_fall == pytest.approx(t2.cross_fall * P3.roll_scale)
    assert t3.grades == pytest.approx([g * P3.grade_scale for g in t2.grades])
    s2, s3 = _attitude_steps(w, t2), _attitude_steps(w, t3)
    assert s3.max() < 0.5 and np.percentile(s3, 90) < np.percentile(s2, 90)


def test_physics_3_detects_more_far_ground_and_lights_the_vehicles(hilly):
    w, ground = hilly
    (p2, st2), _ = _sweep(w, ground, physics=P2)
    (p3, st3), _ = _sweep(w, ground, physics=P3)

    def far_ground(p, st):
        e = transform_points(rig.lidar_to_ego(), p[:, :3].astype(np.float64))
        return int((st["ground"] & (e[:, 0] > 30) & (np.abs(e[:, 1]) < 15)).sum())

    assert far_ground(p3, st3) > far_ground(p2, st2)
    # lamps and plates at both ends of every vehicle, 2 cm proud of them; tail lights red
    from superfusion.datasets.sim.camera import vehicle_lights

    vb, _ = w.vehicle_boxes(1.0)
    boxes, cols, lit = vehicle_lights(vb, 0.32)
    V = len(vb)
    assert V and boxes.shape == (6 * V, 7) and cols.shape == (6 * V, 3) and lit.sum() == 4 * V
    heading = np.stack([np.cos(vb[:, 3]), np.sin(vb[:, 3])], 1)
    along = np.einsum("vk,vk->v", boxes[:V, :2] - vb[:, :2], heading)  # the first box of each: a head lamp
    assert np.allclose(along, vb[:, 4] / 2 + 0.01)
    rear = boxes[3 * V:4 * V]
    assert np.allclose(np.einsum("vk,vk->v", rear[:, :2] - vb[:, :2], heading), -(vb[:, 4] / 2 + 0.01))
    assert (cols[3 * V:4 * V, 0] > 3 * cols[3 * V:4 * V, 1]).all()  # red
    assert ((boxes[:, 2] > vb[:, 2].min()) & (boxes[:, 2] + boxes[:, 6] < (vb[:, 2] + vb[:, 6]).max())).all()


def test_lidar_stores_every_firing_with_integer_intensities(hilly):
    w, ground = hilly
    (pts, st), _ = _sweep(w, ground)
    assert pts.shape == (N_BEAMS * N_AZIMUTH, 5) and len(st["ground"]) == len(pts)
    r = np.linalg.norm(pts[:, :3], axis=1)
    near = r < 1.0
    assert 0.15 < near.mean() < 0.45  # real files: about 30 % of the firings within 1 m
    i = pts[:, 3]
    assert np.all(i == np.round(i)) and i.min() >= 0 and i.max() <= 255 and i.max() > 150  # retro-reflectors
    # the mount stops the lowest rings' firings as on the real sensor
    ring = pts[:, 4].astype(int)
    valid0 = ((ring == 0) & ~near).sum() / N_AZIMUTH
    assert valid0 <= 1.0 - MOUNT_BLOCKED[0] + 0.02
    assert not st["ground"][near].any()


def test_lidar_loses_far_and_oblique_surfaces_like_the_real_sensor(hilly):
    w, ground = hilly
    (p2, _), T = _sweep(w, ground)
    (p1, _), _ = _sweep(w, ground, physics=None)

    def far(p):
        p = p[np.linalg.norm(p[:, :3], axis=1) > 1.0]
        e = transform_points(rig.lidar_to_ego(), p[:, :3].astype(np.float64))
        return int(((e[:, 0] > 60) & (e[:, 0] < 90) & (np.abs(e[:, 1]) < 15)).sum())

    assert far(p2) < 0.6 * far(p1)
    r2 = np.linalg.norm(p2[:, :3], axis=1)
    assert (r2 > 1.0).sum() < 0.85 * (np.linalg.norm(p1[:, :3], axis=1) > 1.0).sum()
    # far returns are the bright ones (power ~ reflectivity / r^2): intensity rises with range
    med_far = np.median(p2[(r2 > 50) & (r2 < 100), 3])
    med_mid = np.median(p2[(r2 > 10) & (r2 < 20), 3])
    assert med_far > med_mid


def test_camera_depth_and_lidar_agree_on_the_terrain(hilly):
    """A ground point of the LiDAR projects into the true depth image at its own depth: the
    camera, its depth truth and the LiDAR see one and the same terrain."""
    w, ground = hilly
    (pts, st), T_l = _sweep(w, ground, t=2.0)
    T_c = _ego_matrix(w, 2.0) @ rig.camera_to_ego("CAM_FRONT")
    size = (480, 270)
    K = rig.intrinsics("CAM_FRONT") * np.array([[0.3], [0.3], [1.0]])
    dsize = depth_size(size)
    Kd = depth_intrinsics(K, size)
    depth = render_depth(w, ground, Kd, T_c, 2.0, dsize)
    g = pts[st["ground"], :3].astype(np.float64)
    pw = transform_points(T_l, g)
    pc = transform_points(invert_transform(T_c), pw)
    pc = pc[(pc[:, 2] > 4) & (pc[:, 2] < 40)]
    uv = pc @ Kd.T
    u = np.round(uv[:, 0] / uv[:, 2]).astype(int)
    v = np.round(uv[:, 1] / uv[:, 2]).astype(int)
    ok = (u >= 0) & (u < dsize[0]) & (v >= 0) & (v < dsize[1])
    assert ok.sum() > 100
    d = depth[v[ok], u[ok]]
    rel = np.abs(d - pc[ok, 2]) / pc[ok, 2]
    assert np.median(rel) < 0.03
    img = render_camera(w, make_look("clear", np.random.default_rng(1)), K, T_c, 2.0, np.random.default_rng(2),
                        TextureMap(w, np.random.default_rng(3)), size, physics=P2)
    assert img.shape == (270, 480, 3) and img.dtype == np.uint8 and img[200:].std() > 3


def test_simulate_physics_2_is_deterministic_and_saved_like_real_files(tmp_path):
    from superfusion.datasets.nuscenes import NuScenesReader
    from superfusion.evaluation.realism import jpeg_quality

    kw = dict(n_scenes=1, n_samples=2, seed=3, sweeps_per_sample=1, progress=False, image_size=(480, 270),
              physics=2)
    simulate(tmp_path / "a", **kw)
    simulate(tmp_path / "b", **kw)
    files = sorted(p.relative_to(tmp_path / "a") for p in (tmp_path / "a").rglob("*") if p.is_file())
    assert files and all((tmp_path / "a" / f).read_bytes() == (tmp_path / "b" / f).read_bytes() for f in files)
    r = NuScenesReader(tmp_path / "a", "v1.0-mini")
    tok = r.sample_tokens()[0]
    cam = r.key_sample_data(tok, "CAM_FRONT")
    assert jpeg_quality(r.path(cam).read_bytes()) == 80
    truth = json.loads((tmp_path / "a" / "sim" / "v1.0-mini" / "truth.json").read_text())
    assert truth["physics"] == 2


@pytest.mark.skipif(not (REAL / "v1.0-mini" / "sample.json").is_file(), reason="../shared/real-nuscenes absent")
def test_physics_2_and_3_are_closer_to_real_nuscenes_than_physics_1(tmp_path):
    """The realism report on small worlds of each version: physics 2 has more rows within
    their bands, and the rows it was built for (far points, intensities, JPEG) pass; so does
    physics 3, with the ground at 30-50 m."""
    from superfusion.evaluation.realism import compare, dataset_stats

    real = dataset_stats(REAL, max_frames=12)
    passed = {}
    for version in (1, 2, 3):
        root = tmp_path / f"p{version}"
        simulate(root, n_scenes=2, n_samples=4, seed=4242, sweeps_per_sample=1, progress=False, physics=version)
        rows = {r["key"]: r for r in compare(real, dataset_stats(root, max_frames=8))}
        passed[version] = rows
    ok = {v: sum(r["verdict"] == "ok" for r in rows.values()) for v, rows in passed.items()}
    assert ok[2] >= ok[1] + 4 and ok[2] >= 14
    for key in ("lidar_far_60_90", "intensity_integer", "intensity_max", "jpeg_quality", "noise_sigma"):
        assert passed[2][key]["verdict"] == "ok", passed[2][key]
    # physics 3 keeps that and adds the near-range ground that physics 2 thinned out too much
    assert ok[3] >= 15 and passed[3]["ground_30_50"]["verdict"] == "ok", passed[3]["ground_30_50"]


def test_physics_4_adds_traffic_that_never_overlaps_and_leaves_the_rest_alone():
    """Denser traffic on the main road, appended from its own stream: the world's own vehicles
    stay as they were, every added vehicle keeps >= 12 m to the others in its lane at every time (same
    speed per lane), and cars queue ahead of the one the ego follows."""
    added = 0
    for seed in (7, 21, 33):
        w = generate_world(seed, 150.0)
        before = list(w.vehicles)
        extra = extra_traffic(w, np.random.default_rng(np.random.SeedSequence([seed, 9])), P4.extra_traffic_per_100m)
        assert generate_world(seed, 150.0).vehicles == before  # no draw from the world's stream
        added += len(extra)
        w.vehicles = before + extra
        lead = [v for v in before if v.follow_gap is not None]
        queued = [v for v in extra if v.follow_gap is not None]
        assert bool(queued) == bool(lead)
        if lead:
            assert min(v.follow_gap for v in queued) >= lead[0].follow_gap + lead[0].size[0] + 12
        for t in np.arange(0.0, 20.0, 0.5):
            boxes, _, idx = w.vehicle_boxes(float(t), with_index=True)
            for k in range(len(idx)):
                for m in range(k + 1, len(idx)):
                    a, b = w.vehicles[idx[k]], w.vehicles[idx[m]]
                    if a.road or b.road or a.offset != b.offset or (idx[k] < len(before) and idx[m] < len(before)):
                        continue  # (the world's own parked cars stand closer)
                    gap = np.hypot(*(boxes[k, :2] - boxes[m, :2])) - (a.size[0] + b.size[0]) / 2
                    assert gap > 11.0, (seed, t, a, b)
    assert added >= 6


def test_physics_5_sharpens_the_processed_image_and_denoises_it_first(hilly):
    """Physics 5's image processor (denoise, then an unsharp mask on the luminance, less
    colour kept, less haze): the same
    world, look and draws as physics 4 give a crisper image of the same brightness, with more
    contrast on the far road (thin markings and cars at 60-90 m are where the real images had
    more)."""
    import cv2

    w, _ = hilly
    T_c = _ego_matrix(w, 2.0) @ rig.camera_to_ego("CAM_FRONT")
    size = (800, 450)
    K = rig.intrinsics("CAM_FRONT") * np.array([[0.5], [0.5], [1.0]])

    def render(physics):
        return render_camera(w, make_look("clear", np.random.default_rng(1)), K, T_c, 2.0, np.random.default_rng(2),
                             TextureMap(w, np.random.default_rng(3)), size, physics=physics)

    a, b = render(P4), render(P5)
    ya = cv2.cvtColor(a, cv2.COLOR_RGB2GRAY).astype(np.float64)
    yb = cv2.cvtColor(b, cv2.COLOR_RGB2GRAY).astype(np.float64)
    assert abs(ya.mean() - yb.mean()) < 2.0
    sobel = [np.abs(cv2.Sobel(y, cv2.CV_64F, 1, 0)).mean() + np.abs(cv2.Sobel(y, cv2.CV_64F, 0, 1)).mean()
             for y in (ya, yb)]
    assert sobel[1] > 1.05 * sobel[0]
    # the horizon band (the far road): a wider spread of grey levels
    band = slice(int(0.47 * size[1]), int(0.55 * size[1]))
    assert np.percentile(yb[band], 98) - np.percentile(yb[band], 50) > np.percentile(ya[band], 98) - np.percentile(ya[band], 50)
    # sharpened on the luminance only, with less colour kept: a less saturated image
    sat = [cv2.cvtColor(x, cv2.COLOR_RGB2HSV)[..., 1].mean() for x in (a, b)]
    assert sat[1] < 0.95 * sat[0]
    assert (P5.isp_sharpen, P4.isp_sharpen) == (1.0, 0.0) and P5.haze_scale < P4.haze_scale


def test_physics_5_lidar_returns_are_brighter_by_its_gain_and_otherwise_the_same(hilly):
    """Physics 5's LiDAR is physics 4's with the diffuse intensities x lidar_intensity_gain
    (the calibration world's median and p99 were ~0.84 x real): the same points, rings and
    draws; the diffuse returns brighter by about the gain (rounded to integers, capped at 255)."""
    w, ground = hilly
    (p4, st4), _ = _sweep(w, ground, physics=P4)
    (p5, st5), _ = _sweep(w, ground, physics=P5)
    assert np.array_equal(p4[:, [0, 1, 2, 4]], p5[:, [0, 1, 2, 4]]) and np.array_equal(st4["ground"], st5["ground"])
    far = np.linalg.norm(p4[:, :3], axis=1) > 1.0
    diffuse = far & (p4[:, 3] >= 10) & (p4[:, 3] < 100)
    ratio = p5[diffuse, 3] / p4[diffuse, 3]
    assert P5.lidar_intensity_gain == 1.2 and abs(np.median(ratio) - 1.2) < 0.05
    assert np.all(p5[:, 3] == np.round(p5[:, 3])) and p5[:, 3].max() <= 255
    assert np.median(p5[far, 3]) > np.median(p4[far, 3])


def test_physics_6_darkens_only_the_kerbs_in_the_camera(hilly):
    """Physics 6 is physics 5 with weathered kerbs (their camera albedo x 0.7; they were the
    brightest pixels of the road 10-30 m ahead): the same LiDAR sweep, and the same image
    except a few per cent of the pixels - the kerbs and the processor's halo around them -
    which are darker."""
    import cv2

    w, ground = hilly
    (p5, _), _ = _sweep(w, ground, physics=P5)
    (p6, _), _ = _sweep(w, ground, physics=P6)
    assert np.array_equal(p5, p6)
    T_c = _ego_matrix(w, 2.0) @ rig.camera_to_ego("CAM_FRONT")
    size = (800, 450)
    K = rig.intrinsics("CAM_FRONT") * np.array([[0.5], [0.5], [1.0]])

    def render(physics):
        img = render_camera(w, make_look("clear", np.random.default_rng(1)), K, T_c, 2.0, np.random.default_rng(2),
                            TextureMap(w, np.random.default_rng(3)), size, physics=physics)
        return cv2.cvtColor(img, cv2.COLOR_RGB2GRAY).astype(np.float64)

    y5, y6 = render(P5), render(P6)
    changed = np.abs(y6 - y5) > 2
    assert 0.001 < changed.mean() < 0.05
    assert (y6 - y5)[changed].mean() < -5  # darker where it changed
    assert P6.curb_albedo_scale == 0.7 and P5.curb_albedo_scale == 1.0


def _rotation_error_deg(T: np.ndarray, T_true: np.ndarray) -> float:
    R = T[:3, :3].T @ T_true[:3, :3]
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1.0, 1.0))))


def test_physics_7_calibrates_the_lidar_better_than_the_cameras(tmp_path):
    """Physics 7 writes the LiDAR's extrinsic with 0.2 x the cameras' calibration error (the
    same random draws, so every camera's written calibration is physics 6's); besides that it
    changes only the ground's grazing-angle sigmoid (the next test)."""
    kw = dict(n_scenes=2, n_samples=1, seed=5, sweeps_per_sample=1, progress=False, image_size=(320, 180),
              true_depth=False)
    truth = {}
    for p in (6, 7):
        simulate(tmp_path / f"p{p}", physics=p, **kw)
        truth[p] = json.loads((tmp_path / f"p{p}" / "sim" / "v1.0-mini" / "truth.json").read_text())["scenes"]
    assert truth[6].keys() == truth[7].keys() and len(truth[7]) == 2
    for name, sc7 in truth[7].items():
        w6, w7 = truth[6][name]["written_sensor_to_ego"], sc7["written_sensor_to_ego"]
        assert w6.keys() == w7.keys() == {"LIDAR_TOP", "CAM_FRONT"}
        assert w6["CAM_FRONT"] == w7["CAM_FRONT"]  # the cameras' errors are physics 6's
        T_true = np.array(sc7["true_sensor_to_ego"]["LIDAR_TOP"])
        T6, T7 = np.array(w6["LIDAR_TOP"]), np.array(w7["LIDAR_TOP"])
        e6, e7 = _rotation_error_deg(T6, T_true), _rotation_error_deg(T7, T_true)
        assert 0.25 - 1e-6 <= e6 <= 0.5 + 1e-6 and 0.05 - 1e-6 <= e7 <= 0.1 + 1e-6
        assert abs(e7 - 0.2 * e6) < 1e-6  # the same draw, scaled
        assert 0.005 - 1e-9 <= np.linalg.norm(T7[:3, 3] - T_true[:3, 3]) <= 0.01 + 1e-9
    assert _changed_fields(P6, P7) == ["ground_graze_width", "lidar_calib_scale", "version"]


def _flat_ground_counts(physics) -> dict[str, int]:
    """Ground returns of one sweep over the flat world of seed 7 by horizontal range:
    near (2-25 m), mid (30-50 m, the ring 2.67 degrees down) and far (60-100 m)."""
    w = generate_world(7, 120.0)
    (p, st), _ = _sweep(w, GroundMap(w), physics=physics)
    e = transform_points(rig.lidar_to_ego(), p[:, :3].astype(np.float64))
    r = np.hypot(e[:, 0], e[:, 1])
    return {k: int((st["ground"] & (r >= lo) & (r < hi)).sum())
            for k, (lo, hi) in {"near": (2, 25), "mid": (30, 50), "far": (60, 100)}.items()}


def test_physics_7_keeps_fewer_ground_returns_at_grazing_angles():
    """On flat ground each ring meets the road at one range: the ring 1.33 degrees below the
    horizon at 79 m loses most of its returns, the one at 2.67 degrees (39 m) keeps about as
    many, the steeper rings nearly all of theirs."""
    c6, c7 = _flat_ground_counts(P6), _flat_ground_counts(P7)
    assert c6["far"] > 20 and c7["far"] < 0.6 * c6["far"]
    assert 0.8 * c6["mid"] <= c7["mid"] <= 1.3 * c6["mid"]
    assert c7["near"] == pytest.approx(c6["near"], rel=0.02)


def test_physics_8_pitches_the_car_more_and_leaves_the_rest_alone():
    """Physics 8 scales the car's pitch sway (3 x the amplitude at 2 x the frequencies) with
    the same random draws: the terrain and the roll are physics 7's, the pitch changes more
    from one key frame to the next (real: a median 0.27 degrees; physics 7: 0.08-0.16)."""
    P8 = PHYSICS_MODELS[8]
    assert _changed_fields(P7, P8) == ["ground_graze_centre", "ground_graze_width", "pitch_sway_freq_scale",
                                       "pitch_sway_scale", "version"]
    w = generate_world(7, 120.0)
    kw = dict(roll_scale=P7.roll_scale, grade_scale=P7.grade_scale, verge_blur_m=P7.verge_blur_m)
    t7 = Terrain(w, np.random.default_rng(11), **kw)
    t8 = Terrain(w, np.random.default_rng(11), **kw, pitch_sway_scale=P8.pitch_sway_scale,
                 pitch_sway_freq_scale=P8.pitch_sway_freq_scale)
    assert np.array_equal(t7.z, t8.z) and t7.cross_fall == t8.cross_fall
    assert t8._sway[2:] == t7._sway[2:]  # roll
    for (a7, f7, p7), (a8, f8, p8) in zip(t7._sway[:2], t8._sway[:2]):
        assert a8 == pytest.approx(3 * a7) and f8 == pytest.approx(2 * f7) and p8 == p7
        assert 0.09 - 1e-9 <= a8 <= 0.3 + 1e-9 and 0.3 - 1e-9 <= f8 <= 1.2 + 1e-9
    s7, s8 = _attitude_steps(w, t7), _attitude_steps(w, t8)
    assert np.allclose(s7[:, 1], s8[:, 1], atol=1e-9)  # the roll steps
    assert np.median(s8[:, 0]) > 1.5 * np.median(s7[:, 0]) and s8[:, 0].max() < 1.0


def test_physics_8_detects_the_ground_ring_at_40_m_less_often():
    """Physics 8's grazing-angle sigmoid (half at 3.1 degrees, width 0.55): on flat ground the
    ring 2.67 degrees below the horizon (39 m) keeps under half of physics 7's returns (the
    real sweeps' ground at 30-50 m is about half of physics 7's), the ring at 79 m about as
    many, the steep rings within 25 m nearly all."""
    c7, c8 = _flat_ground_counts(P7), _flat_ground_counts(PHYSICS_MODELS[8])
    assert c7["mid"] > 100 and 0.25 * c7["mid"] <= c8["mid"] <= 0.6 * c7["mid"]
    assert 0.5 * c7["far"] <= c8["far"] <= 1.5 * c7["far"]
    assert c8["near"] == pytest.approx(c7["near"], rel=0.03)


def _roll_spread(w: object, P: Physics) -> float:
    """p90 - p10 of the car's roll (deg) over a 20 s drive on the terrain of physics ``P``."""
    roll = _attitudes(w, Terrain.for_physics(w, np.random.default_rng(11), P), 20.0)[:, 1]
    return float(np.percentile(roll, 90) - np.percentile(roll, 10))


def test_physics_9_narrows_the_roll_spread_between_scenes():
    """Physics 9 keeps physics 8 but for the roll: the verges' roughness reaches 0.8 m onto
    the road instead of 1.0, the cross-fall is 0.7 x and the roll sway 2 x, with the same
    random draws. In physics 8 a scene's roll spread depended on how close its drive ran to
    the rough verge (0.40-1.70 degrees over these eight drives); physics 9's spreads lie
    closer together, in a range half as wide in ratio."""
    P8, P9 = PHYSICS_MODELS[8], PHYSICS_MODELS[9]
    assert _changed_fields(P8, P9) == ["cross_fall_scale", "roll_sway_scale", "verge_blur_m", "version"]
    w = generate_world(3, 150.0)
    t8 = Terrain.for_physics(w, np.random.default_rng(11), P8)
    t9 = Terrain.for_physics(w, np.random.default_rng(11), P9)
    assert t9.cross_fall == pytest.approx(0.7 * t8.cross_fall) and t9._sway[:2] == t8._sway[:2]
    for (a8, f8, p8), (a9, f9, p9) in zip(t8._sway[2:], t9._sway[2:]):
        assert a9 == pytest.approx(2 * a8) and (f9, p9) == (f8, p8)
    s8, s9 = [], []
    for seed in range(8):
        w = generate_world(seed, 150.0)
        s8.append(_roll_spread(w, P8))
        s9.append(_roll_spread(w, P9))
    assert max(s8) / min(s8) > 3.5 and max(s9) / min(s9) < 0.6 * max(s8) / min(s8)
    assert 0.5 < min(s9) and max(s9) < 1.5


def test_physics_10_divided_carriageways_fall_to_their_outer_edges():
    """Physics 10 keeps physics 9 but for the cross-fall of a divided road: each carriageway
    falls from the median to its outer edge, where physics 9 crowned it in its middle. The
    cross-fall's own profile (the surface less the same terrain without cross-fall: the
    grades, undulation and verges are the same draws) across the forward carriageway falls
    steadily outwards with physics 10 and rises to a crown first with physics 9. A world
    without a divided road has the same surface with either."""
    from dataclasses import replace

    P9, P10 = PHYSICS_MODELS[9], PHYSICS_MODELS[10]
    assert _changed_fields(P9, P10) == ["outward_fall", "version"]
    worlds = [generate_world(seed, 150.0) for seed in range(12)]
    w = next(x for x in worlds if x.roads[0].divider == "median" and x.roads[0].n_fwd >= 2)
    r = w.roads[0]

    def terrain(P):
        return Terrain.for_physics(w, np.random.default_rng(11), P)

    t0, t9, t10 = terrain(replace(P9, cross_fall_scale=0.0)), terrain(P9), terrain(P10)
    assert t10.cross_fall == t9.cross_fall > 0 and t0.cross_fall == 0
    s_mid = float(r.s[len(r.s) // 2])
    ds = np.linspace(-r.half_median - 0.2, r.right_edge + 0.2, 15)  # median edge -> outer kerb
    xy = np.array([r.pose_at(s_mid, float(d))[:2] for d in ds])
    base = t0.height(xy[:, 0], xy[:, 1])
    c9, c10 = t9.height(xy[:, 0], xy[:, 1]) - base, t10.height(xy[:, 0], xy[:, 1]) - base
    cf, width = t9.cross_fall, -r.half_median - r.right_edge
    assert np.all(np.diff(c10) <= 1e-3)  # physics 10: one fall across the carriageway
    assert c10[0] - c10[-1] > 0.6 * cf * min(width, 9.0)
    k = int(np.argmin(np.abs(ds - (r.right_edge - r.half_median) / 2)))  # physics 9's crown line
    assert c9[k] - c9[0] > 0.6 * cf * width / 2 and c9[k] - c9[-1] > 0.6 * cf * width / 2
    plain = next(x for x in worlds if all(rr.divider != "median" for rr in x.roads))
    a = Terrain.for_physics(plain, np.random.default_rng(11), P9).z
    b = Terrain.for_physics(plain, np.random.default_rng(11), P10).z
    assert np.array_equal(a, b)


def test_physics_11_moves_the_road_intensity_noise_from_the_return_into_the_world(hilly):
    """Physics 11 keeps physics 10 but for the calibrated LiDAR's intensity: each return's own
    log-normal noise falls from 0.55 to 0.05, and the ground's returns take a factor fixed in
    the world (a 1.5 m lattice of normal values, log-sigma 0.7), the same in every sweep. The
    same points, rings and random draws; within a 0.5 m cell the road's intensity spread falls
    to about the real scene's (0.083, docs/realism.md) from physics 10's 0.45, while the
    spread over the whole road stays."""
    from superfusion.datasets.sim.lidar import ground_texture
    from superfusion.evaluation.realism import cell_spreads

    P10, P11 = PHYSICS_MODELS[10], PHYSICS_MODELS[11]
    assert _changed_fields(P10, P11) == ["lidar_ground_texture", "lidar_ground_texture_m", "lidar_return_noise",
                                         "version"]
    w, ground = hilly
    (p10, st10), _ = _sweep(w, ground, physics=P10)
    (p11, st11), _ = _sweep(w, ground, physics=P11)
    assert np.array_equal(p10[:, [0, 1, 2, 4]], p11[:, [0, 1, 2, 4]]) and np.array_equal(st10["ground"], st11["ground"])
    ego = transform_points(rig.lidar_to_ego(), p10[:, :3].astype(np.float64))
    s10, s11 = cell_spreads(ego, p10[:, 3]), cell_spreads(ego, p11[:, 3])
    assert len(s10) > 200 and np.median(s10) > 0.35 and np.median(s11) < 0.15
    g = st10["ground"] & (np.abs(ego[:, 0]) < 30) & (np.abs(ego[:, 1]) < 15)
    q10, q11 = np.percentile(p10[g, 3], [10, 90]), np.percentile(p11[g, 3], [10, 90])
    assert 0.5 < (q11[1] - q11[0]) / (q10[1] - q10[0]) < 2.0  # the road as a whole as varied
    # the texture belongs to the world: the same value wherever and whenever a point lands there
    x, y = np.array([3.2, 3.2, -40.7]), np.array([1.1, 1.1, 250.3])
    a = ground_texture(w.seed, x, y, 1.5)
    assert a[0] == a[1] and np.array_equal(a, ground_texture(w.seed, x, y, 1.5))
    assert not np.array_equal(a, ground_texture(w.seed + 1, x, y, 1.5))
    many = ground_texture(w.seed, *np.random.default_rng(0).uniform(-500, 500, (2, 20000)), 1.5)
    assert abs(many.mean()) < 0.05 and 0.6 < many.std() < 0.75  # bilinear between unit normals
    # physics 10 unchanged: its sweep does not depend on the new fields' code path
    (again, _), _ = _sweep(w, ground, physics=P10)
    assert np.array_equal(again, p10)


def test_physics_12_opens_paved_lots_at_road_level_beside_the_road_and_leaves_the_map_alone():
    """Physics 12 keeps physics 11 and turns about a third of the roadside frontage into open
    paved lots with parked cars (the real scene's LiDAR sees flat ground far to the sides,
    where the simulator had buildings and verges). A lot holds no building, tree or pole,
    touches no road or sidewalk, lies at road level (the LiDAR's ground there is asphalt, not
    raised by the kerb), its cars stand still on it; the map (every element the GT is drawn
    from) and the rest of the world stay as they were, and physics 11 draws no lot."""
    import shapely
    from shapely.ops import unary_union

    from superfusion.datasets.sim.ground import ASPHALT
    from superfusion.datasets.sim.shapes import as_polygons, building_corners
    from superfusion.datasets.sim.simulate import _scene_world, _SceneJob

    P11, P12 = PHYSICS_MODELS[11], PHYSICS_MODELS[12]
    assert _changed_fields(P11, P12) == ["open_lot_share", "version"] and P11.open_lot_share == 0
    for seed in (7, 21):
        w, plain = generate_world(seed, 150.0), generate_world(seed, 150.0)
        vehicles = list(w.vehicles)
        add_open_lots(w, np.random.default_rng(np.random.SeedSequence([seed, 10])), P12.open_lot_share)
        assert len(w.lots) >= 3 and sum(lot.area for lot in w.lots) > 2000
        area = unary_union(w.lots)
        road = unary_union(as_polygons(w.drivable) + as_polygons(w.sidewalks))
        assert area.intersection(road).area < 1.0
        assert not any(area.intersects(shapely.Polygon(c)) for c in building_corners(w.buildings))
        assert not shapely.contains_xy(area, w.trees[:, 0], w.trees[:, 1]).any()
        assert not shapely.contains_xy(area, w.poles[:, 0], w.poles[:, 1]).any()
        parked = w.vehicles[len(vehicles):]
        assert w.vehicles[:len(vehicles)] == vehicles and len(parked) >= 10 and all(v.v == 0 for v in parked)
        boxes, _ = w.vehicle_boxes(0.0)
        assert shapely.contains_xy(area, boxes[len(vehicles):, 0], boxes[len(vehicles):, 1]).all()
        # the map is the world's own: same crossings, lanes, dividers and road segments
        assert [p.wkb for p in w.ped_crossings] == [p.wkb for p in plain.ped_crossings]
        assert [ln.wkb for ln in w.lane_dividers + w.road_dividers] == [ln.wkb for ln in plain.lane_dividers
                                                                        + plain.road_dividers]
        assert w.drivable.equals(plain.drivable) and len(w.road_segments) == len(plain.road_segments)
        ground = GroundMap(w)
        pts = np.array([lot.representative_point().coords[0] for lot in w.lots])
        assert (ground.lookup(pts[:, 0], pts[:, 1])[0] == ASPHALT).all()  # road level: not raised by the kerb
    # through the simulator: physics 11 has no lot, physics 12 does, and its LiDAR sees the lots' flat ground
    job = dict(index=0, name="scene-0001", location="boston-seaport", seed=31, origin=np.zeros(2), dataroot=Path("."),
               version="v1.0-mini", n_samples=2, sweeps_per_sample=1, calib_error_deg=0.0, calib_error_m=0.0,
               channels=["CAM_FRONT"], weather="clear", image_size=(1600, 900))
    w11 = _scene_world(_SceneJob(**job, physics=11))[0]
    w12, phys, _rng, ground, _tex, _look = _scene_world(_SceneJob(**job, physics=12))
    assert w11.lots == [] and len(w12.lots) >= 3
    T = _ego_matrix(w12, 1.0) @ rig.lidar_to_ego()
    pts, st = cast_sweep(w12, ground, T, 1.0, np.random.default_rng(3), physics=phys)
    world_pts = transform_points(T, pts[:, :3].astype(np.float64))
    on_lot = shapely.contains_xy(unary_union(w12.lots), world_pts[:, 0], world_pts[:, 1]) & st["ground"]
    assert on_lot.sum() > 50
    lot_z = world_pts[on_lot, 2] - w12.ground_z(world_pts[on_lot, 0], world_pts[on_lot, 1])
    assert np.abs(np.median(lot_z)) < 0.05  # at road level, not the kerb's height above it


def test_physics_13_brightens_the_side_ground_in_long_stretches_and_leaves_the_road_alone(hilly):
    """Physics 13 is physics 11 (no lots) with a second intensity factor fixed in the world on
    the ground off the carriageway (an 8 m lattice, log-sigma 0.9) and sidewalks 1.3 x brighter:
    real sidewalks return whole ring arcs bright. The same points, rings and ground mask as
    physics 11; the road's returns keep their intensities; the bright side ground beside the
    road lies in arcs 2 m or longer (``side_bright_arcs``) much more often than on physics 11."""
    from superfusion.datasets.sim.ground import ASPHALT
    from superfusion.evaluation.realism import side_bright_arcs

    P11, P12, P13 = PHYSICS_MODELS[11], PHYSICS_MODELS[12], PHYSICS_MODELS[13]
    assert _changed_fields(P11, P13) == ["lidar_side_texture", "lidar_side_texture_m", "lidar_sidewalk_gain",
                                         "version"]
    assert P13.open_lot_share == 0 < P12.open_lot_share
    w, ground = hilly
    arcs, first = {}, None
    for t in (1.0, 6.0, 11.0):
        (p11, st11), T = _sweep(w, ground, t=t, physics=P11)
        first = p11 if first is None else first
        (p13, st13), _ = _sweep(w, ground, t=t, physics=P13)
        assert np.array_equal(p11[:, [0, 1, 2, 4]], p13[:, [0, 1, 2, 4]]) and np.array_equal(st11["ground"], st13["ground"])
        world_pts = transform_points(T, p11[:, :3].astype(np.float64))
        mat, cover = ground.lookup(world_pts[:, 0], world_pts[:, 1])
        road = st11["ground"] & (mat == ASPHALT)
        assert road.sum() > 1000 and np.mean(p11[road, 3] == p13[road, 3]) > 0.95  # the rest: hits at the kerbs
        side = st11["ground"] & (mat != ASPHALT) & (cover == 0)
        assert side.sum() > 200 and np.mean(p11[side, 3] != p13[side, 3]) > 0.5
        ego = transform_points(rig.lidar_to_ego(), p11[:, :3].astype(np.float64))
        az = np.arctan2(p11[:, 1], p11[:, 0])
        for v, p in ((11, p11), (13, p13)):
            arcs.setdefault(v, []).append(side_bright_arcs(ego, p[:, 3], p[:, 4].astype(np.int64), az))
    assert np.nanmean(arcs[13]) > np.nanmean(arcs[11]) + 0.1, arcs
    # physics 11 unchanged by the new fields' code path
    (again, _), _ = _sweep(w, ground, t=1.0, physics=P11)
    assert np.array_equal(again, first)


def test_physics_14_paints_hatched_islands_gores_and_arrows_that_are_no_map_element():
    """Physics 14 paints stripes that are no crossing on the main road (the real scene's hatched
    gore and yellow chevrons drew false crossings): hatched islands in place of a painted
    centre line, hatched gores along the kerb, lane arrows. Each lies on the carriageway, clear
    of the intersections and the crossings; the map (crossings, dividers, drivable area) stays
    the world's own; the island takes the centre line's paint along its core."""
    import shapely
    from shapely.ops import unary_union

    from superfusion.datasets.sim.world import YELLOW

    P13, P14 = PHYSICS_MODELS[13], PHYSICS_MODELS[14]
    assert _changed_fields(P13, P14) == ["asphalt_tint", "road_hatching_per_100m", "version"]
    assert P13.road_hatching_per_100m == 0 and P13.asphalt_tint == 0
    kinds: dict[str, int] = {}
    for seed in (1004, 1005, 1011):  # painted centres (double yellow) with islands among them
        w, plain = generate_world(seed, 120.0), generate_world(seed, 120.0)
        add_road_hatching(w, np.random.default_rng(np.random.SeedSequence([seed, 11])), P14.road_hatching_per_100m)
        assert w.hatched and plain.hatched == []
        for kind, area in w.hatched:
            kinds[kind] = kinds.get(kind, 0) + 1
            assert not area.intersects(w.clip_zone.buffer(3.9)), kind  # clear of the boxes and crossings
            assert area.difference(w.drivable.buffer(0.05)).area < 0.02 * area.area, kind
        assert [p.wkb for p in w.ped_crossings] == [p.wkb for p in plain.ped_crossings]
        assert [ln.wkb for ln in w.lane_dividers + w.road_dividers] == [ln.wkb for ln in plain.lane_dividers
                                                                        + plain.road_dividers]
        assert w.drivable.equals(plain.drivable)
        # every new stripe lies inside its hatched area
        n_old = sum(len(q) for q, _ in plain.paint)
        old_c = np.concatenate([q.mean(1) for q, _ in plain.paint])
        new_c = np.concatenate([q.mean(1) for q, _ in w.paint])
        assert len(new_c) > n_old - 200
        areas = unary_union([a.buffer(0.3) for _, a in w.hatched])
        kept = {tuple(np.round(c, 6)) for c in old_c}
        added = np.array([c for c in new_c if tuple(np.round(c, 6)) not in kept])
        assert len(added) > 20 and shapely.contains_xy(areas, added[:, 0], added[:, 1]).mean() > 0.97
        # the islands' cores have no centre line left
        for kind, area in w.hatched:
            if kind == "island":
                core = area.buffer(-0.4)
                yellow_old = np.concatenate([q.mean(1) for q, c in plain.paint if c == YELLOW])
                assert shapely.contains_xy(core, yellow_old[:, 0], yellow_old[:, 1]).any()  # it was there
                yellow_new = np.concatenate([q.mean(1) for q, c in w.paint[:2] if c == YELLOW])
                assert not shapely.contains_xy(core, yellow_new[:, 0], yellow_new[:, 1]).any()
    assert set(kinds) == {"island", "gore", "arrow"}, kinds
    # a median road has no island (nothing painted in its centre to replace)
    w = generate_world(1000, 120.0)
    assert w.roads[0].divider == "median"
    add_road_hatching(w, np.random.default_rng(np.random.SeedSequence([1000, 11])), 1.0)
    assert w.hatched and all(k != "island" for k, _ in w.hatched)


def test_physics_14_tints_the_asphalt_a_warm_grey_in_the_camera_only(hilly):
    """Physics 14's asphalt is a warm grey (red up, blue down: the real road's RGB 142/136/129,
    where the simulator's was colourless and a camera-trained network read the colour as a
    veto): through the simulator its worlds draw the tint and the hatching (physics 13's
    none); rendered, the road ahead is warmer and more saturated, the rest of the image and
    the LiDAR unchanged."""
    import cv2

    from superfusion.datasets.sim.simulate import _scene_world, _SceneJob

    P13, P14 = PHYSICS_MODELS[13], PHYSICS_MODELS[14]
    tints = np.array([asphalt_tint(np.random.default_rng(s), P14.asphalt_tint) for s in range(50)])
    assert (tints[:, 0] > 1.0).all() and (tints[:, 2] < 1.0).all() and (tints[:, 1] == 1.0).all()
    assert 0.04 < (tints[:, 0] - 1).min() and (tints[:, 0] - 1).max() < 0.26
    job = dict(index=0, name="scene-0001", location="boston-seaport", seed=1004, origin=np.zeros(2), dataroot=Path("."),
               version="v1.0-mini", n_samples=2, sweeps_per_sample=1, calib_error_deg=0.0, calib_error_m=0.0,
               channels=["CAM_FRONT"], weather="clear", image_size=(1600, 900))
    w13 = _scene_world(_SceneJob(**job, physics=13))[0]
    w14 = _scene_world(_SceneJob(**job, physics=14))[0]
    assert np.array_equal(w13.asphalt_rgb, np.ones(3)) and w13.hatched == []
    assert w14.asphalt_rgb[0] > 1.0 > w14.asphalt_rgb[2] and w14.hatched
    w, ground = hilly
    T_c = _ego_matrix(w, 2.0) @ rig.camera_to_ego("CAM_FRONT")
    size = (800, 450)
    K = rig.intrinsics("CAM_FRONT") * np.array([[0.5], [0.5], [1.0]])

    def render(rgb):
        w.asphalt_rgb = np.asarray(rgb, np.float64)
        try:
            return render_camera(w, make_look("clear", np.random.default_rng(1)), K, T_c, 2.0,
                                 np.random.default_rng(2), TextureMap(w, np.random.default_rng(3)), size,
                                 physics=P13).astype(np.float64)
        finally:
            w.asphalt_rgb = np.ones(3)

    grey, warm = render(np.ones(3)), render([1.17, 1.0, 0.83])
    road = (slice(300, 450), slice(300, 500))  # the carriageway 10-30 m ahead
    d = (warm - grey)[road]
    assert d[..., 0].mean() > 3 and d[..., 2].mean() < -3 and abs(d[..., 1].mean()) < 0.3 * d[..., 0].mean()
    sat = [cv2.cvtColor(im[road].astype(np.uint8), cv2.COLOR_RGB2HSV)[..., 1].mean() for im in (grey, warm)]
    assert sat[1] > sat[0] + 8
    assert np.abs(warm - grey)[:150].max() < 1  # the sky and what stands above the horizon: unchanged
    (p13, _), _ = _sweep(w, ground, physics=P13)
    (p14, _), _ = _sweep(w, ground, physics=P14)
    assert np.array_equal(p13, p14)  # the tint is the camera's; no hatching on this world (not added)


def test_physics_15_leaves_a_share_of_the_intersections_bare_of_zebras_in_the_paint_and_the_map():
    """Physics 15 leaves 40 % of the intersections without zebra crossings (in physics 2-14
    every intersection has them, so every training frame with a divider across the view shows
    a crossing too, and the camera learns lines across as one). A bare intersection loses its
    zebras' paint and their map polygons and nothing else; the scenes the simulator renders and
    the map it writes agree on which ones are bare."""
    import shapely
    from shapely.ops import unary_union

    from superfusion.datasets.sim.scenes import scene_plan
    from superfusion.datasets.sim.simulate import _place_worlds, _scene_world
    from superfusion.datasets.sim.world import WHITE

    P14, P15 = PHYSICS_MODELS[14], PHYSICS_MODELS[15]
    assert _changed_fields(P14, P15) == ["bare_intersection_share", "version"]
    assert P14.bare_intersection_share == 0 and P15.bare_intersection_share == 0.4
    n_inter = n_bare = 0
    for seed in range(20):
        plain, bare = generate_world(seed, 150.0), generate_world(seed, 150.0, bare_intersection_share=0.4)
        assert [p.wkb for p in generate_world(seed, 150.0).ped_crossings] == [p.wkb for p in plain.ped_crossings]
        kept = {p.wkb for p in bare.ped_crossings}
        assert kept <= {p.wkb for p in plain.ped_crossings}
        gone = [p for p in plain.ped_crossings if p.wkb not in kept]
        for box in plain.boxes:  # an intersection keeps all of its zebras or none
            near = [p for p in plain.ped_crossings if p.distance(box) < 8.0]
            lost = [p for p in near if p.wkb not in kept]
            assert lost in ([], near)
            n_inter += bool(near)
            n_bare += bool(near) and bool(lost)
        assert all(min(p.distance(b) for b in plain.boxes) < 8.0 for p in gone)  # mid-block ones stay
        # everything else as it was: lines and their gaps, stop lines, surfaces, objects, traffic
        assert [ln.wkb for ln in bare.lane_dividers + bare.road_dividers] == [
            ln.wkb for ln in plain.lane_dividers + plain.road_dividers]
        assert [p.wkb for p in bare.stop_lines] == [p.wkb for p in plain.stop_lines]
        assert bare.drivable.equals(plain.drivable) and bare.clip_zone.equals(plain.clip_zone)
        assert np.array_equal(bare.buildings, plain.buildings) and bare.vehicles == plain.vehicles
        # the white paint lost exactly the zebras' bars, all of them inside the lost crossings
        white = {c: q for q, c in plain.paint}[WHITE]
        white_b = {c: q for q, c in bare.paint}.get(WHITE, np.zeros((0, 4, 2)))
        left = {q.tobytes() for q in white_b}
        lost_q = np.array([q for q in white if q.tobytes() not in left]).reshape(-1, 4, 2)
        assert len(white_b) + len(lost_q) == len(white)
        if gone:
            c = lost_q.mean(1)
            assert len(c) >= 4 * len(gone) and shapely.contains_xy(unary_union(gone).buffer(0.05), c[:, 0], c[:, 1]).all()
        else:
            assert not len(lost_q)
    assert n_inter >= 15 and 0.2 < n_bare / n_inter < 0.6, (n_bare, n_inter)
    # through the simulator: the map written (the placed worlds) and the rendered scene agree
    plan = scene_plan(3, 4)
    args = dict(dataroot=Path("."), version="v1.0-mini", n_samples=4, sweeps_per_sample=1, calib_error_deg=0.0,
                calib_error_m=0.0, channels=["CAM_FRONT"], weather="clear", image_size=(1600, 900), true_depth=False,
                t0_us=0)
    counts = {}
    for physics in (14, 15):
        maps, jobs = _place_worlds(plan, 4, 4, 1, dict(args, physics=physics))
        mapped = sum(len(m.layers["ped_crossing"]) for m in maps.values())
        rendered = sum(len(_scene_world(j)[0].ped_crossings) for j in jobs)
        assert mapped == rendered
        counts[physics] = mapped
    assert counts[15] < counts[14]
